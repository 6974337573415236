#!/usr/bin/env bash
# The test suite (arguments are passed on to pytest), after the style checks: ruff (lint and
# format, configured in pyproject.toml) and clang-format (.clang-format) on the C++ sources.
# A style failure is reported and fails the command, but the tests still run.
# The suite runs on every core with pytest-xdist, a test file per worker (so that a file's
# module fixtures, an SfM run or a build, are made once), each worker on one torch thread:
# two workers of two OpenMP threads on two cores took twice as long as one. SSPN_TEST_WORKERS=0
# runs it in one process; tests that measure threads set their own counts.
SSPN_EXTRA="pytest>=7 pytest-xdist>=3.8 pytest-benchmark>=4 opencv-python-headless matplotlib h5py warp-lang==1.19.0 pycolmap>=4.0 plyfile>=1.0 scipy>=1.10 ruff==0.17.7 clang-format==19.1.7" source "$(dirname "$0")/_env.sh"
cd "$ROOT"
style=0
"$VENV/bin/ruff" check --quiet . || style=1
"$VENV/bin/ruff" format --check --quiet . || style=1
find csrc python tests/cpp -name '*.cpp' -o -name '*.h' | LC_ALL=C sort | xargs "$VENV/bin/clang-format" --dry-run --Werror || style=1
[ "$style" = 0 ] || echo "[sspn_ops] style checks failed (fix: .venv/bin/ruff format . && .venv/bin/ruff check --fix .; clang-format -i on the C++ files)" >&2
workers="${SSPN_TEST_WORKERS:-auto}"
if [ "$workers" = 0 ]; then
  "$VENV/bin/python" -m pytest tests "$@" || exit $?
else
  OMP_NUM_THREADS=1 "$VENV/bin/python" -m pytest tests -n "$workers" --dist loadfile --no-loadscope-reorder "$@" || exit $?
fi
exit "$style"
