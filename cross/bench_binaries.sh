#!/usr/bin/env bash
# Two istnet binaries of one target on the same frames, in interleaved
# rounds (the order alternating): `istnet run` on the five-object frames
# of cross/five_objects.sh, one thread, a model (default the float edge
# model). Prints each run's frames a second and median estimate time,
# then the medians and their ratio, B over A. docs/BOARDS.md, "The
# dist profile".
#
#   cross/bench_binaries.sh BIN_A BIN_B [MODEL] [ROUNDS]
set -euo pipefail
cd "$(dirname "$0")/.."
a=${1:?usage: cross/bench_binaries.sh BIN_A BIN_B [MODEL] [ROUNDS]}
b=${2:?usage: cross/bench_binaries.sh BIN_A BIN_B [MODEL] [ROUNDS]}
model=${3:-models/istnet-edge.onnx}
rounds=${4:-5}
rec=target/five-objects
bash cross/five_objects.sh "$rec"

once() {  # binary -> "fps estimate_p50_ms"
    "$1" run --source "replay:$rec" --model "$model" --threads 1 --output file:/dev/null 2>&1 \
        | sed -n 's/.* out (\([0-9.]*\) per second).*/\1/p; s/.*; estimate p50 \([0-9.]*\) ms.*/\1/p' \
        | paste -sd' '
}

results=$(mktemp)
for round in $(seq "$rounds"); do
    order=(a b)
    [ $((round % 2)) -eq 0 ] && order=(b a)
    for which in "${order[@]}"; do
        bin=$a
        [ "$which" = b ] && bin=$b
        line=$(once "$bin")
        echo "round $round $which: $line (frames/s, estimate p50 ms)"
        echo "$which $line" >> "$results"
    done
done
python3 - "$results" "$a" "$b" <<'PY'
import statistics, sys
rows = [line.split() for line in open(sys.argv[1])]
med = {w: [statistics.median(float(r[i]) for r in rows if r[0] == w) for i in (1, 2)] for w in "ab"}
print(f"A {sys.argv[2]}: {med['a'][0]:.2f} frames/s, estimate p50 {med['a'][1]:.1f} ms")
print(f"B {sys.argv[3]}: {med['b'][0]:.2f} frames/s, estimate p50 {med['b'][1]:.1f} ms")
print(f"B / A: frames/s {med['b'][0] / med['a'][0]:.3f}, estimate time {med['b'][1] / med['a'][1]:.3f}")
PY
rm -f "$results"
