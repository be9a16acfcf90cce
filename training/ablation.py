"""`python -m training.ablation --data DIR --recording DIR --out DIR`: the
paper's E1-E5 ablation on the edge config, one run per loss set of the same
budget, each scored on the recording with `istnet eval`; prints the table.

    E1 main              no IST supervision
    E2 main,qo           IST (world coordinates supervised)
    E3 main,qo,cam       IST + camera-space enhancer
    E4 main,qo,world     IST + world-space enhancer
    E5 main,qo,cam,world all three

Runs resume where they stopped (each keeps OUT/EK/last.pt).
"""

import argparse
import json
import subprocess
from pathlib import Path

from . import predict, train

RUNS = {"E1": "main", "E2": "main,qo", "E3": "main,qo,cam", "E4": "main,qo,world",
        "E5": "main,qo,cam,world"}
COLUMNS = ("3D25", "3D50", "3D75", "5°2cm", "5°5cm", "10°2cm", "10°5cm", "10°10cm")


def score(istnet, recording, results, out):
    """The mean row of `istnet eval --iou legacy` as eight numbers."""
    subprocess.run([istnet, "eval", "--gt", str(recording), "--results", str(results),
                    "--json", str(out)], check=True, capture_output=True)
    table = json.loads(Path(out).read_text())["evaluations"][0]["mean"]["table"]
    return [100 * table[c] for c in COLUMNS]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--recording", required=True, help="scored on its ground-truth masks")
    p.add_argument("--out", required=True)
    p.add_argument("--iterations", type=int, default=1000)
    p.add_argument("--batch", type=int, default=12)
    p.add_argument("--istnet", default="target/release/istnet")
    p.add_argument("--runs", default=",".join(RUNS))
    args = p.parse_args(argv)
    rows = {}
    for name in args.runs.split(","):
        out = Path(args.out) / name
        ckpt = out / "last.pt"
        common = ["--data", args.data, "--out", str(out), "--iterations", str(args.iterations),
                  "--batch", str(args.batch), "--terms", RUNS[name]]
        train.main(common + (["--resume", str(ckpt)] if ckpt.exists() else []))
        results = out / "results.jsonl"
        predict.main(["--checkpoint", str(ckpt), "--recording", args.recording,
                      "--out", str(results)])
        rows[name] = score(args.istnet, args.recording, results, out / "ap.json")
    print("| run | terms | " + " | ".join(COLUMNS) + " |")
    print("|---|---|" + "---:|" * len(COLUMNS))
    for name, row in rows.items():
        print(f"| {name} | {RUNS[name]} | " + " | ".join(f"{v:.1f}" for v in row) + " |")


if __name__ == "__main__":
    main()
