#!/usr/bin/env bash
# The GPU machine's runs, one phase per device call (each well under the 10-minute limit).
# Run from the repo root after `bash .device/install.sh stash` (see ../shared/device/README.md):
#   bash bench/gpu_suite.sh train   # full synthetic set, LocalizationNet fold 3, FastV2CNet --fast, evaluation
#   bash bench/gpu_suite.sh bench   # GPU tests, voxelizer and inference benchmarks
#   bash bench/gpu_suite.sh more    # integral head, training-step throughput, CPU voxelizer on 16 cores, e2e
# Results land in /tmp/fastv2c-results/<phase> and are packed into $OUT/<phase>.tgz.
set -uo pipefail
phase=$1
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 FASTV2C_CACHE=/tmp/fastv2c-cache
# "train-loader" needs no Warp (C++ voxelization in the loader), so it can share the stash call.
if [ "$phase" != train-loader ]; then bash .device/install.sh finish >/dev/null || exit $?; fi
if ! python3 -c "import fastv2c._core" 2>/dev/null; then
  python3 -m pip install -q --no-build-isolation --no-deps -e . 2>&1 | tail -3
fi
res=/tmp/fastv2c-results/$phase
mkdir -p "$res"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$res/gpu.txt"
python3 -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)" | tee -a "$res/gpu.txt"
python3 -c "import warp; print('warp', warp.__version__)" 2>/dev/null | tee -a "$res/gpu.txt"
t0=$(date +%s)
step() {  # step NAME SECONDS CMD...: time-boxed, logged, never stops the phase
  local name=$1 limit=$2; shift 2
  echo "=== $name (limit ${limit}s, at $(( $(date +%s) - t0 ))s)"
  timeout "$limit" "$@" > "$res/$name.log" 2>&1; local rc=$?
  tail -n 12 "$res/$name.log"; echo "=== $name rc=$rc"
}
case "$phase" in
  train|train-loader)
    [ "$phase" = train-loader ] && export FASTV2C_VOXELIZE=loader
    step prepare 200 bash bench/gpu_prepare.sh
    cp /tmp/fastv2c-data/prepare.json "$res/" 2>/dev/null
    step train_dense 470 bash bench/gpu_train.sh "$res" 3 dense
    ;;
  bench)
    step tests_gpu 200 python3 -m pytest -q -x -rs tests/test_warp.py tests/test_torch_ops.py tests/test_compact.py \
      tests/test_inference.py tests/test_estimator.py tests/test_train.py tests/test_realtime.py -k "cuda or gpu or warp or compact or torch_ops"
    step bench_voxelize_gpu 150 python3 bench/bench_voxelize_gpu.py --out "$res"
    step bench_inference 180 python3 bench/bench_inference.py --out "$res" --no-compile
    ;;
  more)
    step train_integral 330 bash bench/gpu_train.sh "$res" 3 integral
    step bench_train 150 python3 bench/bench_train.py --out "$res" --store /tmp/fastv2c-data/store --no-inference
    step bench_voxelize_cpu 90 python3 bench/bench_voxelize_cpu.py --out "$res"
    ck=/tmp/fastv2c-data/runs/fold3-dense/model.safetensors; ckarg=""; [ -f "$ck" ] && ckarg="--checkpoint $ck"
    step bench_e2e 150 python3 bench/bench_e2e.py --out "$res" $ckarg
    # Issue 7 without a multi-GPU machine: the distributed path through torchrun with N = 1.
    step torchrun_n1 120 python3 -m torch.distributed.run --standalone --nproc_per_node 1 -m fastv2c train \
      /tmp/fastv2c-data/store --test-subject 3 --fast --max-steps 300 --eval-frames 0 --out /tmp/fastv2c-data/runs/ddp1 --no-progress
    cp /tmp/fastv2c-data/runs/ddp1/metrics.jsonl "$res/ddp1_metrics.jsonl" 2>/dev/null
    ;;
  compile)
    step bench_compile 400 python3 bench/bench_inference.py --out "$res" --batches 64
    ;;
  *) echo "unknown phase $phase" >&2; exit 2 ;;
esac
tar czf "$OUT/$phase.tgz" -C /tmp/fastv2c-results "$phase"
ls -la "$OUT"
