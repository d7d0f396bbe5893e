"""onnxruntime baseline for ``hvs bench dlbvs``: runs an ONNX model on one thread with a fixed
random input and prints per-run latency percentiles as JSON on stdout.

    python -m hvs_tools.bench_ort --onnx MODEL --shape 1,6,112,112 --runs 1000
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--onnx", required=True)
    p.add_argument("--shape", required=True)
    p.add_argument("--runs", type=int, default=1000)
    p.add_argument("--warmup", type=int, default=50)
    args = p.parse_args(argv)
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    sess = ort.InferenceSession(args.onnx, opts, providers=["CPUExecutionProvider"])
    shape = [int(v) for v in args.shape.split(",")]
    x = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    name = sess.get_inputs()[0].name
    for _ in range(args.warmup):
        sess.run(None, {name: x})
    t = np.empty(args.runs)
    for i in range(args.runs):
        t0 = time.perf_counter_ns()
        sess.run(None, {name: x})
        t[i] = (time.perf_counter_ns() - t0) / 1e3
    print(json.dumps({"runtime": f"onnxruntime {ort.__version__}", "runs": args.runs,
                      "p50_us": float(np.percentile(t, 50)), "p99_us": float(np.percentile(t, 99)),
                      "max_us": float(t.max()), "mean_us": float(t.mean())}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
