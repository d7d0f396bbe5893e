"""onnxruntime baseline for ``hvs bench dlbvs``: runs an ONNX model on one thread with a fixed
random input.

Block mode prints per-run latency percentiles as JSON on stdout:

    python -m hvs_tools.bench_ort --onnx MODEL --shape 1,6,112,112 --runs 1000

Serve mode (``--serve``) lets the caller interleave its own runs with ours, so that a noisy
machine's stalls hit both alike: after the warm-up it prints one JSON line (``{"ready": ...}``),
then for every line ``run`` on stdin runs the model once and prints the inference time in
microseconds; it ends at end of input.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def session(onnx: str):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    return ort, ort.InferenceSession(onnx, opts, providers=["CPUExecutionProvider"])


def time_once(sess, name: str, x) -> float:
    """One inference, in microseconds."""
    t0 = time.perf_counter_ns()
    sess.run(None, {name: x})
    return (time.perf_counter_ns() - t0) / 1e3


def serve(sess, name: str, x, version: str, stdin=sys.stdin, stdout=sys.stdout) -> int:
    print(json.dumps({"ready": True, "runtime": f"onnxruntime {version}"}), file=stdout, flush=True)
    for line in stdin:
        if line.strip() != "run":
            print(f"bench_ort: unknown request {line.strip()!r} (expected 'run')", file=sys.stderr)
            return 2
        print(f"{time_once(sess, name, x):.3f}", file=stdout, flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--onnx", required=True)
    p.add_argument("--shape", required=True)
    p.add_argument("--runs", type=int, default=1000)
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--serve", action="store_true", help="one run per 'run' line on stdin")
    args = p.parse_args(argv)
    ort, sess = session(args.onnx)
    shape = [int(v) for v in args.shape.split(",")]
    x = np.random.default_rng(0).standard_normal(shape).astype(np.float32)
    name = sess.get_inputs()[0].name
    for _ in range(args.warmup):
        sess.run(None, {name: x})
    if args.serve:
        return serve(sess, name, x, ort.__version__)
    t = np.array([time_once(sess, name, x) for _ in range(args.runs)])
    print(json.dumps({"runtime": f"onnxruntime {ort.__version__}", "runs": args.runs,
                      "p50_us": float(np.percentile(t, 50)), "p99_us": float(np.percentile(t, 99)),
                      "max_us": float(t.max()), "mean_us": float(t.mean())}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
