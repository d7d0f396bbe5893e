#!/usr/bin/env bash
# Full DLBVS retraining on the CPU: dataset (rt-config/dataset.toml), training, ONNX export into
# models/. Usage: bash tools/train-dlbvs.sh [WORK_DIR] (default /tmp/hvs-dlbvs). The committed
# model's recipe is RECIPE (hvs_tools.train's defaults otherwise); extra training options via
# TRAIN_ARGS, e.g. TRAIN_ARGS="--epochs 60" (the later of a repeated option wins).
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-/tmp/hvs-dlbvs}
# A 4x4 patch embedding (tract runs it as fast as onnxruntime), training seed 1 (models/dlbvs.md).
RECIPE="--patch 4 --stem-channels 96 --seed 1"
python3 -m pip install -q -r tools/requirements.txt
cargo build --release
./target/release/hvs dataset --config rt-config/dataset.toml --out "$work/data"
(cd tools && python3 -m hvs_tools.train --data "$work/data" --out "$work/train" $RECIPE ${TRAIN_ARGS:-})
(cd tools && python3 -m hvs_tools.export --train "$work/train" --data "$work/data" --models ../models)
# The committed model's training record beside its card (models/README.md).
mkdir -p models/dlbvs-training
cp "$work/train/metrics.json" "$work/train/curves.png" models/dlbvs-training/
./target/release/hvs model-check --card models/dlbvs.json
