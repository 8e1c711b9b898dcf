#!/usr/bin/env bash
# Once per GPU machine: the full-size synthetic MSRA set (76,392 frames, all cores) and its store.
# Usage: bash bench/gpu_prepare.sh [DATA_ROOT]   (default /tmp/fastv2c-data); idempotent and resumable.
set -euo pipefail
root=${1:-/tmp/fastv2c-data}
mkdir -p "$root"
if [ ! -d "$root/store" ]; then
  start=$(date +%s)
  python3 -m fastv2c synth "$root/msra" --full --no-progress > "$root/synth.log"
  mid=$(date +%s)
  python3 -m fastv2c preprocess "$root/msra" "$root/store" --no-progress
  end=$(date +%s)
  echo "{\"synth_s\": $((mid - start)), \"preprocess_s\": $((end - mid)), \"cores\": $(nproc)}" > "$root/prepare.json"
fi
cat "$root/prepare.json"
