"""`python -m training.onnxruntime_peer MODEL.onnx VECTORS --threads T`: ONNX
Runtime as a timing peer driven over stdin, so that a Rust benchmark
(benches/pipeline.rs) interleaves its rounds with this runtime's in one
run. Each line `BATCH RUNS` runs the vectors' first BATCH objects RUNS
times and answers the median milliseconds per run; end of input ends it.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import onnxruntime

from .export import read_vectors


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("model")
    parser.add_argument("vectors")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = args.threads
    options.inter_op_num_threads = 1
    session = onnxruntime.InferenceSession(args.model, options,
                                           providers=["CPUExecutionProvider"])
    inputs, _ = read_vectors(Path(args.vectors))
    print("ready", flush=True)
    for line in sys.stdin:
        batch, runs = (int(v) for v in line.split())
        feeds = {name: a[:batch] for name, a in inputs.items()}
        session.run(None, feeds)
        times = []
        for _ in range(runs):
            t = time.perf_counter()
            session.run(None, feeds)
            times.append(time.perf_counter() - t)
        print(f"{float(np.median(times)) * 1e3:.4f}", flush=True)


if __name__ == "__main__":
    main()
