#!/usr/bin/env bash
# One call on the GPU machine (see README, "GPU"): builds the extension in place, then runs the
# stages named as arguments, logs under $OUT. Stages: tests, bench-sspn, bench-train, bench-cspn.
set -uo pipefail
OUT="${OUT:-/tmp/out}"
mkdir -p "$OUT"
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,clocks.sm,clocks.max.sm --format=csv,noheader
python3 -c "import torch, warp; print('torch', torch.__version__, 'warp', warp.__version__)"
python3 setup.py -q build_ext --inplace > "$OUT/build.log" 2>&1 || { tail -20 "$OUT/build.log"; exit 1; }
for stage in "$@"; do
  echo "== $stage"
  case "$stage" in
    tests)
      python3 -m pytest -q -x tests/test_cuda.py \
        -p no:cacheprovider 2>&1 | tee "$OUT/tests.log" | tail -4 ;;
    bench-sspn)
      python3 -m sspn_ops bench --device cuda --workloads sspn --repeat 100 --warmup 5 --quiet \
        --json "$OUT/bench_sspn.json" 2>&1 | tee "$OUT/bench_sspn.txt" ;;
    bench-train)
      python3 -m sspn_ops bench --device cuda --workloads sspn --batch 6 --height 448 --width 608 --repeat 50 \
        --warmup 5 --quiet --json "$OUT/bench_train.json" 2>&1 | tee "$OUT/bench_train.txt" ;;
    bench-cspn)
      python3 -m sspn_ops bench --device cuda --workloads cspn --repeat 100 --warmup 5 --quiet \
        --json "$OUT/bench_cspn.json" 2>&1 | tee "$OUT/bench_cspn.txt" ;;
    *) echo "unknown stage $stage"; exit 2 ;;
  esac
done
