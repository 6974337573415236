# Sourced by run-main.sh and run-tests.sh: creates or reuses .venv and installs what is needed.
#
#   PYTHON            interpreter for a new venv (default python3; 3.9+)
#   SSPN_VENV         venv path (default .venv in the checkout)
#   SSPN_TORCH        torch requirement installed when the venv has no torch (default torch==2.13.0)
#   SSPN_TORCH_INDEX  index URL for it, e.g. https://download.pytorch.org/whl/cpu or .../cu128
#
# A torch already in the venv (any build, >= 2.4) is kept: a GPU user installs the CUDA build
# of their choice into .venv first, and nothing here replaces it.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${SSPN_VENV:-$ROOT/.venv}"
if [ ! -x "$VENV/bin/python" ]; then
  echo "[sspn_ops] creating $VENV" >&2
  "${PYTHON:-python3}" -m venv "$VENV"
fi
PY="$VENV/bin/python"
pip_install() { "$PY" -m pip install -q --disable-pip-version-check "$@"; }
if ! "$PY" -c "import torch" 2>/dev/null; then
  echo "[sspn_ops] installing ${SSPN_TORCH:-torch==2.13.0}" >&2
  if [ -n "${SSPN_TORCH_INDEX:-}" ]; then
    pip_install "${SSPN_TORCH:-torch==2.13.0}" --index-url "$SSPN_TORCH_INDEX"
  else
    pip_install "${SSPN_TORCH:-torch==2.13.0}"
  fi
fi
# Build tools and runtime needs, then the package itself without touching torch (--no-deps).
# shellcheck disable=SC2086  # SSPN_EXTRA is a list of requirements
pip_install setuptools wheel "pybind11>=2.12" "numpy>=1.22" "tqdm>=4.60" ${SSPN_EXTRA:-}
stamp="$VENV/.sspn_ops_build"
# Everything the build reads: every file under csrc/ and python/, by path in a fixed (C-locale)
# order, each name hashed with its contents so that a move or rename rebuilds too.
sources="$(cd "$ROOT" && {
  cat setup.py pyproject.toml
  find csrc python -type f | LC_ALL=C sort | while IFS= read -r f; do echo "$f"; cat "$f"; done
} | cksum)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$sources" ] || ! "$PY" -c "import sspn_ops.backends.cpu._C" 2>/dev/null; then
  echo "[sspn_ops] building the extension" >&2
  (cd "$ROOT" && pip_install --no-build-isolation --no-deps -e .)
  echo "$sources" > "$stamp"
fi
