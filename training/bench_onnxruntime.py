"""`python -m training.bench_onnxruntime DIR`: ONNX Runtime's per-object
latency on the exported graphs in DIR (float and int8; one and two
threads, batch 1 and 5, the vectors' first object repeated), the peer of
`cargo bench --bench tract`."""

import argparse
import time
from pathlib import Path

import numpy as np
import onnxruntime

from .export import read_vectors


def inputs_of(vectors, batch):
    inputs, _ = read_vectors(vectors)
    return {name: np.repeat(a[:1], batch, axis=0) for name, a in inputs.items()}


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("dir")
    parser.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    parser.add_argument("--seconds", type=float, default=5.0)
    args = parser.parse_args()
    for threads in [int(t) for t in args.threads.split(",")]:
        for onnx in sorted(Path(args.dir).glob("*.onnx")):
            bench(onnx, threads, args.seconds)


def bench(onnx, threads, seconds):
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    session = onnxruntime.InferenceSession(str(onnx), options, providers=["CPUExecutionProvider"])
    for batch in (1, 5):
        feeds = inputs_of(onnx.with_suffix(".vectors"), batch)
        session.run(None, feeds)
        times = []
        end = time.perf_counter() + seconds
        while time.perf_counter() < end or len(times) < 5:
            t = time.perf_counter()
            session.run(None, feeds)
            times.append(time.perf_counter() - t)
        median = float(np.median(times))
        print(f"onnxruntime {onnx.stem} batch{batch}: median {median * 1e3:.2f} ms per run, "
              f"{median * 1e3 / batch:.2f} ms per object ({len(times)} runs, "
              f"{threads} thread)")


if __name__ == "__main__":
    main()
