#!/usr/bin/env bash
# The accuracy run on the GPU machine: LocalizationNet for fold K, then FastV2CNet (--fast, 3 epochs)
# with the LocalizationNet reference points, then evaluation of every held-out frame.
# Usage: bash bench/gpu_train.sh OUT_DIR [K] [HEAD]
set -euo pipefail
out=$1; k=${2:-3}; head=${3:-dense}
root=/tmp/fastv2c-data
bash bench/gpu_prepare.sh "$root"
mkdir -p "$out"
if [ ! -f "$root/store/refs_loc-fold$k.npy" ] && ! python3 -c "import sys; from fastv2c.data.store import FrameStore; s = FrameStore.open('$root/store', refs='loc-fold$k')" 2>/dev/null; then
  /usr/bin/time -f "localize_s %e" python3 -m fastv2c localize "$root/store" --test-subject "$k" 2>&1 | tail -4 | tee "$out/localize.log"
fi
run=$root/runs/fold$k-$head
/usr/bin/time -f "train_s %e" python3 -m fastv2c train "$root/store" --test-subject "$k" --fast --head "$head" \
  --refs "loc-fold$k" --out "$run" --no-progress 2>&1 | tail -15 | tee "$out/train-$head.log"
python3 -m fastv2c evaluate "$run/model.safetensors" "$root/store" --test-subject "$k" --out "$out/eval-$head" --no-progress \
  2>&1 | tail -8 | tee "$out/eval-$head.log"
cp "$run/model.safetensors" "$out/model-$head.safetensors"
cp "$run"/*.jsonl "$out/" 2>/dev/null || true
