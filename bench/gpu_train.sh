#!/usr/bin/env bash
# The accuracy run on the GPU machine: reference points from LocalizationNet for fold K, then
# FastV2CNet (--fast, 3 epochs) with those refs, then evaluation of every held-out frame.
# Usage: bash bench/gpu_train.sh OUT_DIR K HEAD TAG [extra `fastv2c train` args...]
#   e.g. bash bench/gpu_train.sh /tmp/res 3 dense d0 --dropout 0
# The shipped fold-3 LocalizationNet (fastv2c/weights/loc-fold3.safetensors, trained on this same
# deterministic synthetic set) is applied instead of retrained when it exists: saves ~100 s.
# FASTV2C_VOXELIZE=loader: C++ voxelization in loader workers instead of Warp in the step; =compact: the
# workers list the occupied voxels and the step sets them in a grid.
# LOCALIZE_ARGS: more `fastv2c localize` options (e.g. "--no-cuda-graph").
# Every file it leaves in OUT_DIR starts with foldK- (evaluations go to OUT_DIR/eval-TAG/foldK.json), so
# several folds can share one OUT_DIR.
set -euo pipefail
out=$1; k=${2:-3}; head=${3:-dense}; tag=${4:-$head}; shift 4 || true
root=/tmp/fastv2c-data
bash bench/gpu_prepare.sh "$root"
mkdir -p "$out"
if ! python3 -c "from fastv2c.store.frame_store import FrameStore; FrameStore.open('$root/store', refs='loc-fold$k')" 2>/dev/null; then
  t=$SECONDS
  shipped=fastv2c/weights/loc-fold$k.safetensors; wts=""; [ -f "$shipped" ] && wts="--weights $shipped"
  python3 -m fastv2c localize "$root/store" --test-subject "$k" $wts ${LOCALIZE_ARGS:-} 2>&1 | tail -5 | tee "$out/fold$k-localize.log"
  echo "localize_s $((SECONDS - t))" | tee -a "$out/fold$k-localize.log"
fi
run=$root/runs/fold$k-$tag
vox=""; evb=""
case "${FASTV2C_VOXELIZE:-step}" in
  loader|compact) vox="--voxelize $FASTV2C_VOXELIZE --workers 12"; evb="--backend cpp" ;;
esac
t=$SECONDS
# The card's clocks, power and temperature each second while it trains (a step rate that falls after a
# while may be the card throttling, not the code).
smi=""
if command -v nvidia-smi >/dev/null; then
  nvidia-smi --query-gpu=timestamp,clocks.sm,clocks.mem,power.draw,temperature.gpu,utilization.gpu \
    --format=csv -l 1 > "$out/fold$k-gpu-$tag.csv" 2>/dev/null & smi=$!
  # (a field name that this driver lacks empties only this second file)
  nvidia-smi --query-gpu=timestamp,clocks_throttle_reasons.active --format=csv -l 1 > "$out/fold$k-gpu-$tag-reasons.csv" \
    2>/dev/null & smi="$smi $!"
fi
resume=""; [ -f "$run/checkpoint.pt" ] && resume="--resume"
began=$(date +%s.%N)
python3 -m fastv2c train "$root/store" --test-subject "$k" --fast --head "$head" --refs "loc-fold$k" --out "$run" \
  --checkpoint-every 500 --no-progress $resume $vox "$@" 2>&1 | tail -15 | tee "$out/fold$k-train-$tag.log"
echo "train_s $((SECONDS - t))" | tee -a "$out/fold$k-train-$tag.log"
# The command's time outside the log's start-to-final span: start-up before it, saving and exit after.
python3 - "$run/metrics.jsonl" "$began" "$(date +%s.%N)" <<'PY' 2>/dev/null | tee -a "$out/fold$k-train-$tag.log" || true
import json, sys
began, ended = float(sys.argv[2]), float(sys.argv[3])
# This command's own events only: a run that had already finished logs none, and the log's are an earlier command's.
events = {r["event"]: float(r["time"]) for r in map(json.loads, open(sys.argv[1]))
          if r.get("event") in ("start", "final") and float(r["time"]) >= began}
if len(events) == 2:
    print(f"train_setup_s {events['start'] - began:.1f} train_teardown_s {ended - events['final']:.1f}")
PY
if [ -n "$smi" ]; then kill $smi 2>/dev/null || true; fi
t=$SECONDS
python3 -m fastv2c evaluate "$run/model.safetensors" "$root/store" --test-subject "$k" --out "$out/eval-$tag" --no-progress $evb \
  2>&1 | tail -8 | tee "$out/fold$k-eval-$tag.log"
echo "eval_s $((SECONDS - t))" | tee -a "$out/fold$k-eval-$tag.log"
python3 -c "import json, sys; d = json.load(open(sys.argv[1])); print(' '.join(f'eval_{k} {d[k]:.1f}' for k in ('load_s', 'seconds', 'write_s') if k in d))" \
  "$out/eval-$tag/fold$k.json" 2>/dev/null | tee -a "$out/fold$k-eval-$tag.log" || true
cp "$run/model.safetensors" "$out/fold$k-model-$tag.safetensors"
cp "$run/metrics.jsonl" "$out/fold$k-train-$tag-metrics.jsonl" 2>/dev/null || true
