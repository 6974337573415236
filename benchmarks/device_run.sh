#!/usr/bin/env bash
# One call on the GPU machine (see docs/gpu.md, "Tests and benchmarks"): builds the extension in place, then runs the
# stages named as arguments, logs under $OUT. Stages: tests, profile, levels, bench-sspn,
# bench-train, bench-cspn, deformable, deformable-compiled, completion, models, models-configs, models-profile, model-parts, pytest-bench. The GPU machine has torch, torchvision and Triton
# but not OpenCV or h5py: the completion stage needs an opencv-python-headless wheel
# carried over and installed into the same --target as Warp (docs/gpu.md, "Tests and benchmarks").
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
    profile)
      for mode in forward forward+backward; do
        python3 benchmarks/profile_gpu.py --impl warp+graph --mode $mode 2>&1 \
          | grep -v Warning | grep -v _warn_once | tee -a "$OUT/profile.txt" | head -12
      done ;;
    levels)
      python3 benchmarks/step_levels.py --compiled 2>&1 | tee "$OUT/levels.txt" ;;
    deformable)
      # torch.compile of the 18-step reference takes minutes (forward+backward): its own stage.
      python3 benchmarks/deformable_gpu.py --repeat 20 --impls torchvision,reference,warp,warp+graph,warp-det,warp-det+graph 2>&1 \
        | tee "$OUT/deformable.txt" ;;
    deformable-compiled)
      python3 benchmarks/deformable_gpu.py --repeat 10 2>&1 | tee "$OUT/deformable_all.txt" ;;
    completion)
      python3 benchmarks/completion_speed.py --device cuda 2>&1 | tee "$OUT/completion.txt" ;;
    models)
      python3 benchmarks/model_speed.py --device cuda 2>&1 | tee "$OUT/models.txt" ;;
    models-configs)
      python3 benchmarks/model_speed.py --device cuda --no-train --configs eager-fp32,eager-tf32,graph-fp32,graph-tf32 \
        --json "$OUT/models_configs.json" 2>&1 | tee "$OUT/models_configs.txt" ;;
    model-parts)
      python3 benchmarks/model_parts.py --layouts 2>&1 | tee "$OUT/model_parts.txt" ;;
    pytest-bench)
      python3 -m pytest -q benchmarks/test_bench_ops.py benchmarks/test_bench_models.py --benchmark-only \
        --bench-device cuda -p no:cacheprovider 2>&1 | tee "$OUT/pytest_bench.txt" | tail -40 ;;
    models-profile)
      python3 benchmarks/model_speed.py --device cuda --models sspn,cspn --configs eager-tf32 --profile 2>&1 \
        | grep -v USDT | tee "$OUT/models_profile.txt" ;;
    *) echo "unknown stage $stage"; exit 2 ;;
  esac
done
