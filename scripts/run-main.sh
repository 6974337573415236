#!/usr/bin/env bash
# The main job: `sspn-ops bench` (arguments are passed on; see `--help`).
source "$(dirname "$0")/_env.sh"
exec "$VENV/bin/sspn-ops" bench "$@"
