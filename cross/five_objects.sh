#!/usr/bin/env bash
# Writes a recording of 8 simulated test-split frames that hold exactly
# five objects each (from `istnet sim --frames 60 --seed 2000 --split
# test`, renumbered), the input of cross/insns.sh's per-frame counts and
# cross/bench_binaries.sh. Needs the host's target/release/istnet.
#
#   cross/five_objects.sh DIR      (nothing to do where DIR is complete)
set -euo pipefail
cd "$(dirname "$0")/.."
rec=${1:?usage: cross/five_objects.sh DIR}
[ -f "$rec/recording.json" ] && exit 0
[ -x target/release/istnet ] || { echo "cross/five_objects.sh: build the host's istnet first (cargo build --release)" >&2; exit 1; }
all=$(mktemp -d)
./target/release/istnet sim --out "$all" --frames 60 --seed 2000 --split test >/dev/null
python3 - "$all" "$rec" 8 <<'PY'
import json, pathlib, shutil, sys
src, dst, want = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), int(sys.argv[3])
dst.mkdir(parents=True, exist_ok=True)
kept = 0
for meta in sorted(src.glob("*_meta.txt")):
    if kept == want:
        break
    # meta lines: instance id, class id (0: not a category), model name.
    if sum(1 for line in meta.read_text().splitlines() if line.split()[1] != "0") != 5:
        continue
    stem = meta.name[:-len("_meta.txt")]
    for f in src.glob(stem + "_*"):
        shutil.copy(f, dst / f.name.replace(stem, f"{kept:04}", 1))
    kept += 1
assert kept == want, f"{kept} frames of five objects, {want} wanted"
info = json.loads((src / "recording.json").read_text())
info["frames"] = kept
info["provenance"]["details"] += f"; the first {kept} frames of five objects, renumbered"
(dst / "recording.json").write_text(json.dumps(info, indent=2))
PY
rm -r "$all"
echo "cross/five_objects.sh: $rec"
