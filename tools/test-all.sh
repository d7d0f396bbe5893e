#!/usr/bin/env bash
# The whole test suite, on a fresh machine: installs what the tests need, then checks format,
# lints and runs every test. Usage: bash tools/test-all.sh
set -euo pipefail
cd "$(dirname "$0")/.."

# Debian packages the tests need: a TrueType font for the plots; libclang for the v4l crate's
# bindgen (feature v4l2).
need=()
dpkg -s fonts-dejavu-core >/dev/null 2>&1 || need+=(fonts-dejavu-core)
dpkg -s libclang1-14 >/dev/null 2>&1 || need+=(libclang1-14)
# stress-ng: the CPU-load fault plan and the latency bench's loaded phase.
dpkg -s stress-ng >/dev/null 2>&1 || need+=(stress-ng)
if [ ${#need[@]} -gt 0 ]; then
  sudo_cmd=()
  [ "$(id -u)" -eq 0 ] || sudo_cmd=(sudo)
  "${sudo_cmd[@]}" apt-get update
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y --no-install-recommends "${need[@]}"
fi

# Python packages of tools/ (training, export, onnxruntime baseline) and their tests.
python3 -m pip install -q --disable-pip-version-check -r tools/requirements.txt

cargo fmt --check
cargo clippy --all-targets -- -D warnings
cargo clippy --all-targets --features v4l2 -- -D warnings   # the V4L2 camera source compiles
cargo bench --no-run          # benchmarks must keep compiling
cargo test
cargo test --features v4l2 --lib io::v4l2   # the V4L2 source's tests (no camera needed)
# The DLBVS pipeline smoke test (tiny dataset, training, export, tract parity) uses target/debug/hvs.
(cd tools && python3 -m pytest -q)
