#!/usr/bin/env bash
# Checks a bundle of cross/build.sh --board before it goes to the board:
# installs it into a scratch root (install.sh --files-only), checks the
# systemd unit with systemd-analyze, and runs the installed binary (under
# qemu-user for an ARM bundle, on the emulated CPU given) with the board
# profile, its camera replaced by the fixture recording: the board's
# model, found beside the binary, must give the fixture's poses.
#
#   cross/check_bundle.sh dist/NAME [QEMU_CPU]     (QEMU_CPU: cortex-a76, ...)
set -euo pipefail
cd "$(dirname "$0")/.."
bundle=${1:?usage: cross/check_bundle.sh dist/NAME [QEMU_CPU]}
cpu=${2:-}
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT

DESTDIR=$root bash "$bundle/install.sh" --files-only
bin=$root/opt/istnet/bin/istnet
board=$root/opt/istnet/board.toml

if command -v systemd-analyze >/dev/null; then
    # The unit's dependencies come from the host's systemd.
    mkdir -p "$root/usr/lib/systemd"
    cp -r /lib/systemd/system "$root/usr/lib/systemd/"
    verdict=$(systemd-analyze verify --root="$root" istnet.service 2>&1)
    [ -z "$verdict" ] || { echo "$bundle: istnet.service: $verdict" >&2; exit 1; }
    echo "$bundle: istnet.service verified (systemd-analyze)"
fi

# cross/config.toml's qemu runner for the binary's target (the ELF
# header's machine field: 0xb7 aarch64, 0x28 32-bit ARM), its core
# replaced by QEMU_CPU where given.
case "$(od -An -tx1 -j18 -N1 "$bin" | tr -d ' ')" in
    b7) t=aarch64-unknown-linux-gnu ;;
    28) t=armv7-unknown-linux-gnueabihf ;;
    *) t= ;;
esac
runner=()
if [ -n "$t" ]; then
    read -r -a runner <<< "$(bash cross/runner.sh "$t" "$cpu")"
fi
fixture=$PWD/tests/fixtures/sim_test_8
# From the scratch root: the models must be the bundle's, not a
# working directory's models/.
(cd "$root" && "${runner[@]}" "$bin" run --board "$board" --source "replay:$fixture" \
    --max-frames 2 --output "jsonl:$root/poses.jsonl" 2> "$root/stderr") \
    || { cat "$root/stderr" >&2; exit 1; }
model=$(sed -n 's/^file = "\(.*\)"$/\1/p' "$board")
grep -q "istnet run: $root/opt/istnet/models/$model " "$root/stderr" \
    || { echo "$bundle: the run did not load the bundle's $model:" >&2; cat "$root/stderr" >&2; exit 1; }
# The fixture's first two frames hold 6 and 1 objects.
poses=$(wc -l < "$root/poses.jsonl")
[ "$poses" -eq 7 ] || { echo "$bundle: $poses poses from the fixture's first two frames, expected 7" >&2; exit 1; }
echo "$bundle: installed, and its binary${runner:+ (under ${runner[*]:0:3})} gave the fixture's 7 poses with the board's $model"
