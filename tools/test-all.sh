#!/usr/bin/env bash
# The whole test suite, on a fresh machine: installs what the tests need, then checks format,
# lints every target (clippy -D warnings), builds and runs every test. Usage:
# bash tools/test-all.sh. Each phase is printed with the seconds since the start.
set -euo pipefail
cd "$(dirname "$0")/.."
t0=$(date +%s)
phase() { printf '== %5d s  %s\n' "$(($(date +%s) - t0))" "$*"; }

# Debian packages (libclang, a font, stress-ng): tools/setup.sh.
phase "Debian packages"
bash tools/setup.sh

# The Python packages of tools/ (training, export, onnxruntime baseline, the ROBOTIS SDK) and
# their tests download and unpack while Rust compiles; the Python tests wait for them.
phase "Python packages (in the background)"
mkdir -p target
python3 -m pip install -q --disable-pip-version-check -r tools/requirements.txt \
  >target/pip-install.log 2>&1 &
pip_pid=$!

phase "cargo fmt --check"
cargo fmt --check

# Clippy is the compiler of this crate's targets in the test build (as `cargo clippy` runs it,
# with its warnings denied), so the dependencies are compiled once: every target linted and
# built in one pass, the benches and the example included, with the default features (the V4L2
# source among them).
# A fresh build gains nothing from the incremental cache and pays for writing it: this crate's
# targets compiled in 90 s instead of 112 s without it (docs/measurements.md).
export CARGO_INCREMENTAL=0
driver=$(command -v clippy-driver) || {
  echo "clippy is not installed: rustup component add clippy" >&2
  exit 1
}
export RUSTC_WORKSPACE_WRAPPER=$driver
export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
phase "clippy -D warnings and build: every target"
cargo test --all-targets --no-run

# cargo-nextest runs each test in its own process, the real-time ones one at a time
# (.config/nextest.toml); plain cargo test runs the same tests where nextest is missing.
phase "tests"
if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run
else
  cargo test
fi

phase "Python packages: waiting for the install"
if ! wait "$pip_pid"; then
  cat target/pip-install.log >&2
  exit 1
fi
# The DLBVS pipeline smoke test (tiny dataset, training, export, tract parity) uses target/debug/hvs.
phase "Python tests"
(cd tools && python3 -m pytest -q)
phase "done: every check passed"
