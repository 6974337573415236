#!/usr/bin/env bash
# The main job: `sspn-ops bench` (arguments are passed on; see `--help`).
SSPN_EXTRA="warp-lang==1.19.0" source "$(dirname "$0")/_env.sh"
exec "$VENV/bin/sspn-ops" bench "$@"
