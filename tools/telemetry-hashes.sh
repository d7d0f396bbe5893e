#!/usr/bin/env bash
# SHA-256 of telemetry.csv of every lockstep scenario in rt-config/scenarios/ (sweep aside).
# Usage: bash tools/telemetry-hashes.sh OUT_DIR > hashes.txt   (needs a release build of hvs)
# Used to show that a refactoring leaves every decision and telemetry row as it was.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: telemetry-hashes.sh OUT_DIR}
hvs=${HVS:-target/release/hvs}
mkdir -p "$out"
for f in rt-config/scenarios/*.toml; do
  name=$(basename "$f" .toml)
  [ "$name" = sweep ] && continue
  "$hvs" sim --scenario "$f" --out "$out/$name" --jobs 2 >"$out/$name.log" 2>&1
done
(cd "$out" && find . -name telemetry.csv | sort | xargs sha256sum)
