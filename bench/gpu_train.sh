#!/usr/bin/env bash
# The accuracy run on the GPU machine: LocalizationNet for fold K, then FastV2CNet (--fast, 3 epochs)
# with the LocalizationNet reference points, then evaluation of every held-out frame.
# Usage: bash bench/gpu_train.sh OUT_DIR [K] [HEAD]
set -euo pipefail
out=$1; k=${2:-3}; head=${3:-dense}
root=/tmp/fastv2c-data
bash bench/gpu_prepare.sh "$root"
mkdir -p "$out"
if ! python3 -c "from fastv2c.data.store import FrameStore; FrameStore.open('$root/store', refs='loc-fold$k')" 2>/dev/null; then
  t=$SECONDS
  python3 -m fastv2c localize "$root/store" --test-subject "$k" 2>&1 | tail -4 | tee "$out/localize.log"
  echo "localize_s $((SECONDS - t))" | tee -a "$out/localize.log"
fi
run=$root/runs/fold$k-$head
# FASTV2C_VOXELIZE=loader: C++ voxelization in loader workers instead of Warp in the step.
vox=""; evb=""
if [ "${FASTV2C_VOXELIZE:-step}" = loader ]; then vox="--voxelize loader --workers 12"; evb="--backend cpp"; fi
t=$SECONDS
resume=""; [ -f "$run/checkpoint.pt" ] && resume="--resume"
python3 -m fastv2c train "$root/store" --test-subject "$k" --fast --head "$head" --refs "loc-fold$k" --out "$run" \
  --checkpoint-every 500 --no-progress $resume $vox 2>&1 | tail -15 | tee "$out/train-$head.log"
echo "train_s $((SECONDS - t))" | tee -a "$out/train-$head.log"
python3 -m fastv2c evaluate "$run/model.safetensors" "$root/store" --test-subject "$k" --out "$out/eval-$head" --no-progress $evb \
  2>&1 | tail -8 | tee "$out/eval-$head.log"
cp "$run/model.safetensors" "$out/model-$head.safetensors"
cp "$run"/*.jsonl "$out/" 2>/dev/null || true
cp "$root/store/loc-fold$k.safetensors" "$out/" 2>/dev/null || true
