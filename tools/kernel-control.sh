#!/usr/bin/env bash
# Control experiment for the tract / onnxruntime inference ratio: `hvs bench dlbvs` on the
# committed model and on control graphs of the same input (the strided network before it, its first
# layer and first two layers, one square matrix product: `tools/hvs_tools/kernel_control.py`),
# each interleaved run by run.
# Usage: bash tools/kernel-control.sh [OUT_DIR] (default /tmp/hvs-kernel-control); RUNS=1000.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-/tmp/hvs-kernel-control}
runs=${RUNS:-1000}
cargo build --release
(cd tools && python3 -m hvs_tools.kernel_control --card ../models/dlbvs.json --out "$out")
for card in models/dlbvs.json "$out/stem.json" "$out/stem-conv2.json" "$out/gemm.json" "$out/strided-net.json"; do
  echo "== $card"
  ./target/release/hvs bench dlbvs --card "$card" --runs "$runs" | grep -v "^pre-processing"
done
