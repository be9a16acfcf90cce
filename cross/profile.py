"""aarch64 instructions per inference by function, from two runs of
cross/tbprof.c (cross/insns.sh with PROFILE=1):

    python3 cross/profile.py BINARY FEW.txt MORE.txt EXTRA [TOP]

FEW and MORE are the plugin's block counts of BINARY with 1 and 1 + EXTRA
timed runs; each function's difference divided by EXTRA is its share of
one inference. qemu-user loads a position-independent aarch64 binary at
0x5500000000; blocks elsewhere (the C library) are grouped by megabyte.
Local labels of assembly kernels (".name") are prefixed with the global
symbol before them.
"""
import bisect
import collections
import subprocess
import sys

LOAD_BASE = 0x5500000000


def symbols(binary):
    table, owner = [], ""
    listing = subprocess.run(["nm", "-C", "--defined-only", "-n", binary],
                             capture_output=True, text=True, check=True).stdout
    for line in listing.splitlines():
        parts = line.split(" ", 2)
        if len(parts) != 3 or parts[1] not in "tTwW" or parts[2].startswith("$"):
            continue
        name = parts[2]
        if name.startswith("."):
            name = owner + name
        else:
            owner = name[:60]
        table.append((int(parts[0], 16), name))
    return table


def by_function(path, table):
    starts = [address for address, _ in table]
    counts = collections.Counter()
    for line in open(path):
        _, pc, insns = line.split()
        offset = int(pc, 16) - LOAD_BASE
        i = bisect.bisect_right(starts, offset) - 1
        if offset < 0 or i < 0 or offset - starts[i] > 1 << 20:
            name = "<outside the binary, %x MB>" % (int(pc, 16) >> 20)
        else:
            name = table[i][1]
        counts[name[:150]] += int(insns)
    return counts


def main():
    binary, few, more, extra = sys.argv[1:5]
    top = int(sys.argv[5]) if len(sys.argv) > 5 else 15
    table = symbols(binary)
    a, b = by_function(few, table), by_function(more, table)
    share = {name: (b[name] - a.get(name, 0)) / int(extra) for name in b}
    total = sum(share.values())
    print("%.1f M instructions per inference, by function:" % (total / 1e6))
    for name, insns in sorted(share.items(), key=lambda kv: -kv[1])[:top]:
        print("%8.2f M %5.1f %%  %s" % (insns / 1e6, 100 * insns / total, name))


if __name__ == "__main__":
    main()
