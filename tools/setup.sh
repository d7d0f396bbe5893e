#!/usr/bin/env bash
# The Debian packages hvs needs to build and run, installed if missing (apt-get, as root or
# through sudo): libclang for the bindgen of iceoryx2 and the v4l crate, libjpeg-turbo's
# TurboJPEG library for MJPEG cameras, a TrueType font for the plots' text, stress-ng for the
# CPU-load fault plan and the latency bench.
# Usage: bash tools/setup.sh (tools/test-all.sh calls it; nothing to do on a second run).
set -euo pipefail
need=()
for p in fonts-dejavu-core libclang1-14 libturbojpeg0-dev pkg-config stress-ng; do
  dpkg -s "$p" >/dev/null 2>&1 || need+=("$p")
done
if [ ${#need[@]} -gt 0 ]; then
  sudo_cmd=()
  [ "$(id -u)" -eq 0 ] || sudo_cmd=(sudo)
  "${sudo_cmd[@]}" apt-get update -qq
  DEBIAN_FRONTEND=noninteractive "${sudo_cmd[@]}" apt-get install -y -qq --no-install-recommends "${need[@]}"
fi
