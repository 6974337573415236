#!/usr/bin/env bash
# The main job: `sspn-ops demo` (arguments are passed on; see `--help`). `sspn-ops bench` and the
# other subcommands are in the same venv: .venv/bin/sspn-ops bench.
SSPN_EXTRA="warp-lang==1.19.0 opencv-python-headless matplotlib scipy>=1.10" source "$(dirname "$0")/_env.sh"
exec "$VENV/bin/sspn-ops" demo "$@"
