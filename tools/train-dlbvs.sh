#!/usr/bin/env bash
# Full DLBVS retraining on the CPU: dataset (rt-config/dataset.toml), training, ONNX export into
# models/. Usage: bash tools/train-dlbvs.sh [WORK_DIR] (default /tmp/hvs-dlbvs); extra training
# options via TRAIN_ARGS, e.g. TRAIN_ARGS="--epochs 60".
set -euo pipefail
cd "$(dirname "$0")/.."
work=${1:-/tmp/hvs-dlbvs}
python3 -m pip install -q -r tools/requirements.txt
cargo build --release
./target/release/hvs dataset --config rt-config/dataset.toml --out "$work/data"
(cd tools && python3 -m hvs_tools.train --data "$work/data" --out "$work/train" ${TRAIN_ARGS:-})
(cd tools && python3 -m hvs_tools.export --train "$work/train" --data "$work/data" --models ../models)
# The committed model's training record beside its card (models/README.md).
mkdir -p models/dlbvs-training
cp "$work/train/metrics.json" "$work/train/curves.png" models/dlbvs-training/
./target/release/hvs model-check --card models/dlbvs.json
