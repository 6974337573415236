#!/usr/bin/env bash
# The test suite (arguments are passed on to pytest).
SSPN_EXTRA="pytest>=7 pytest-benchmark>=4 opencv-python-headless matplotlib h5py warp-lang==1.19.0" source "$(dirname "$0")/_env.sh"
cd "$ROOT"
exec "$VENV/bin/python" -m pytest tests "$@"
