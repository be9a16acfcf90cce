"""`python -m training.profile_onnxruntime MODEL.onnx`: ONNX Runtime's own
per-node profile of an exported graph (one thread, the vectors' first
object), each node's fastest of the runs: the totals per operator and
the slowest nodes, the peer of `tract_check MODEL --runs N --profile`."""

import argparse
import json
import tempfile
from collections import Counter, defaultdict
from pathlib import Path

import onnxruntime

from .bench_onnxruntime import inputs_of


def profile(onnx, runs, threads=1):
    """{(node name, operator): fastest kernel time in µs} over `runs` runs."""
    with tempfile.TemporaryDirectory() as tmp:
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.enable_profiling = True
        options.profile_file_prefix = str(Path(tmp) / "profile")
        session = onnxruntime.InferenceSession(str(onnx), options, providers=["CPUExecutionProvider"])
        feeds = inputs_of(Path(onnx).with_suffix(".vectors"), 1)
        for _ in range(runs):
            session.run(None, feeds)
        events = json.loads(Path(session.end_profiling()).read_text())
    times = defaultdict(list)
    for event in events:
        name = event.get("name", "")
        if event.get("cat") == "Node" and name.endswith("_kernel_time"):
            times[(name[: -len("_kernel_time")], event["args"]["op_name"])].append(event["dur"])
    return {node: min(durations) for node, durations in times.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("onnx")
    parser.add_argument("--runs", type=int, default=40)
    parser.add_argument("--slowest", type=int, default=25)
    args = parser.parse_args()
    best = profile(args.onnx, args.runs)
    operators = Counter()
    for (_, op), time in best.items():
        operators[op] += time
    print(f"per node, fastest of {args.runs} runs: {sum(best.values()) / 1e3:.2f} ms in all")
    for op, time in operators.most_common():
        print(f"  {time / 1e3:8.3f} ms {op}")
    print(f"the {args.slowest} slowest nodes:")
    for (name, op), time in sorted(best.items(), key=lambda kv: -kv[1])[: args.slowest]:
        print(f"  {time / 1e3:8.3f} ms {op} {name}")


if __name__ == "__main__":
    main()
