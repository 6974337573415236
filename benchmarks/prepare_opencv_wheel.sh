#!/usr/bin/env bash
# Packs an opencv-python-headless wheel for the GPU machine (no index there) into .w4/ and .w5/,
# each under the 64 MiB a device call carries, the way ../shared/device/prepare_warp_wheel.sh
# packs Warp. On the GPU machine, after Warp's three calls (same warm machine):
#   carry [".w4"]: mkdir -p /tmp/cv && cp .w4/* /tmp/cv/
#   carry [".w5"]: cp .w5/* /tmp/cv/ && cat /tmp/cv/cv_0* > /tmp/cv/$(cat .w5/CVNAME) &&
#                  python3 -m pip install -q --no-index --no-deps --target /tmp/site /tmp/cv/*.whl
# Needed by the completion and model stages of device_run.sh (SIFT, colour conversion).
set -euo pipefail
cd "$(dirname "$0")/.."
tmp="$(mktemp -d)"
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 \
  --platform manylinux_2_28_x86_64 --platform manylinux2014_x86_64 opencv-python-headless -d "$tmp"
wheel="$(ls "$tmp"/*.whl)"
rm -rf .w4 .w5 && mkdir -p .w4 .w5
split -b 32M -d -a 2 "$wheel" "$tmp/cv_"
mv "$tmp/cv_00" .w4/ && mv "$tmp"/cv_0[1-9] .w5/
basename "$wheel" > .w5/CVNAME
grep -qx ".w4" .git/info/exclude 2>/dev/null || printf '.w4\n.w5\n' >> .git/info/exclude
ls -la .w4 .w5
