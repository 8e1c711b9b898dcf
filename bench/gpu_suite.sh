#!/usr/bin/env bash
# The GPU machine's runs, one phase per device call (each well under the 10-minute limit).
# Run from the repo root on a GPU box (Warp and Eigen installed; on a machine reached through a tool that packs
# them into .device/, after `bash .device/install.sh stash`):
#   FOLD=K bash bench/gpu_suite.sh fold     # (no Warp) one fold of the protocol, every part timed (FOLD_ARGS, FOLD_TAG;
#                                           # FOLDS="K L": several, each while 240 s of the call are left)
#   bash bench/gpu_suite.sh train-integral  # (with the stash call) full synthetic set, fold-3 refs, integral head, eval
#   bash bench/gpu_suite.sh bench           # GPU tests, Warp voxelizer, layer profile, inference, e2e, training step
#   bash bench/gpu_suite.sh torch           # gather-stem tests, layer profile, inference incl. compile (no Warp, no C++)
#   bash bench/gpu_suite.sh train-dense     # the dense head (dropout 0), Warp in the step if the tests passed
#   bash bench/gpu_suite.sh train-e2e       # `fastv2c train --fast` timed and evaluated, then e2e latency (needs Warp)
#   bash bench/gpu_suite.sh more            # training step under torch.compile, inference max-autotune (incl. gather stem)
#   bash bench/gpu_suite.sh profile-train   # (no Warp) localizer phases, the --fast step's kernel tables
#   bash bench/gpu_suite.sh localize-graph  # (no Warp) the localizer's step eager and graphed; conv1 as a matmul
#   bash bench/gpu_suite.sh train-fixed     # (no Warp, no data set) the --fast step profiled, conv1 as conv and matmul
#   bash bench/gpu_suite.sh train-graphs    # (no Warp, no data set) the --fast step compiled, and from CUDA graphs
#   bash bench/gpu_suite.sh dgrad           # (no Warp, no C++) the trunk's convolutions, input gradient as a forward conv
#   bash bench/gpu_suite.sh e2e-gather      # the one-frame path: defaults, device centre of mass, gather stem
#   bash bench/gpu_suite.sh e2e-compiled    # the one-frame path with the network compiled; batch 64 compiled
#   bash bench/gpu_suite.sh front           # (no Warp, no C++) batch 64 with and without the gather front
#   bash bench/gpu_suite.sh e2e-front       # the one-frame path compiled, with and without the gather front
#   bash bench/gpu_suite.sh train-front     # (no Warp, no data set) the --fast step without and with --gather-front
#   bash bench/gpu_suite.sh train-batch     # (no Warp, no data set) the --fast step at batch 64 and at 128;
#                                           # the evaluation's loop against the serial one
#   bash bench/gpu_suite.sh cpu             # CPU voxelizer and preprocessing (against the NumPy loader) on all cores
#   bash bench/gpu_suite.sh realism-integral  # (with the stash call) the full v2 set, old shipped pair on it, new
#                                           # LocalizationNet, integral head; then realism-dense (the finish call)
#   MACHINE=h100 bash bench/gpu_suite.sh all  # a GPU box without a per-call time limit (warp installed):
#                                           # torch, train-e2e, more, cpu in turn, then bench/collect.py into
#                                           # docs/results/$MACHINE and bench/report.py (the one command)
# Results land in /tmp/fastv2c-results/<phase> and, when $OUT is set (a remote runner's return folder), are packed into
# $OUT/<phase>.tgz. The `all` phase leaves out `bench` (Warp GPU tests, bench_voxelize_gpu.json): run it too.
set -uo pipefail
phase=$1
export PYTHONPATH=/tmp/site PYTHONUNBUFFERED=1 FASTV2C_CACHE=/tmp/fastv2c-cache
# torch and train-integral need no Warp, so they can share the stash call (torch needs no C++ core either).
# train-dense too when FASTV2C_VOXELIZE=loader (C++ voxels in the loader workers).
needs_warp=1
case "$phase" in torch|front|dgrad|train-front|train-batch|fold|train-integral|realism-integral|profile-train|localize-graph|train-fixed|train-graphs) needs_warp=0 ;; train-dense) case "${FASTV2C_VOXELIZE:-}" in loader|compact) needs_warp=0 ;; esac ;; esac
if [ "$phase" = all ]; then
  : "${MACHINE:?set MACHINE, the docs/results folder name, e.g. MACHINE=h100}"
  # Each phase in its own process, with no per-call budget, from a clean results folder (a failed
  # phase must not hand on an older run's files); later phases' files replace earlier ones (more's
  # inference_compile.json over torch's); the exit status names the phases with a failed step.
  failed=""
  for p in torch train-e2e more cpu; do
    rm -rf "/tmp/fastv2c-results/$p"
    # A phase that fails still has its finished steps' files (fresh: the folder was cleared), so they
    # are collected; the failure is reported at the end.
    CALL_START=$(date +%s) CALL_BUDGET=${CALL_BUDGET:-100000} bash "$0" "$p" || failed="$failed $p"
    [ -d "/tmp/fastv2c-results/$p" ] || continue
    python3 bench/collect.py "/tmp/fastv2c-results/$p" --machine "$MACHINE" --force || failed="$failed $p(collect)"
  done
  python3 bench/report.py || failed="$failed report"
  [ -z "$failed" ] || { echo "failed:$failed" >&2; exit 1; }
  exit 0
fi
# Warp: already importable (a warm device machine, or a GPU box with warp-lang installed), else the
# second call of a remote runner unpacks it.
[ "$needs_warp" = 1 ] && ! python3 -c "import warp" 2>/dev/null && { bash .device/install.sh finish >/dev/null || exit $?; }
if [ "$phase" != torch ] && [ "$phase" != front ] && [ "$phase" != dgrad ] && ! python3 -c "import fastv2c.voxel._core" 2>/dev/null; then
  # Eigen for the C++ build (install.sh finish does this too; the stash call must do it itself).
  ls .device/wheels/*.whl >/dev/null 2>&1 && python3 -m pip install -q --no-index --no-deps .device/wheels/*.whl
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
  [ "$rc" = 0 ] || failed_steps="${failed_steps:-} $name"
  tail -n 12 "$res/$name.log"; echo "=== $name rc=$rc"
  # Packed after every step: a call cut short at its time limit still returns what finished.
  [ -n "${OUT:-}" ] && tar czf "$OUT/$phase.tgz" -C /tmp/fastv2c-results "$phase"
}
# Each call may run 600 s: a step gets what is left of the call's budget (CALL_START = the call's start).
call_start=${CALL_START:-$t0}
left() {  # never below 1 s: `timeout 0` would mean no limit at all
  local v=$(( ${CALL_BUDGET:-585} - ($(date +%s) - call_start) - ${1:-0} ))
  echo $(( v < 1 ? 1 : v ))
}
fast_step_beside() {  # fast_step_beside ROW [FRAMES_PER_SEQUENCE]: the --fast step (fixed tiles, conv1 as a
  # matmul) and bench_train's ROW, each pre-made and on the real data path, on a synthetic store
  step bench_train "$(left 5)" python3 bench/bench_train.py --out "$res" --frames-per-sequence "${2:-30}" \
    --no-inference --steps 30 --workers 12 --voxelize loader --rows "premade_compiled_gather_fixed_matmul,$1"
}
case "$phase" in
  torch)
    # Needs neither Warp nor the C++ core, so it can share a fresh machine's stash call: the gather
    # stem timed, eager and compiled.
    # The gather stem/block tests and the fast inference paths against eager fp32 in mm (61 tests
    # took 148 s on an H100; 60 s was too short).
    step tests_gather 200 python3 -m pytest -q -rs -p no:cacheprovider tests/test_gather_stem.py \
      tests/test_gather_block.py tests/test_inference.py -k "gather or cuda"
    step profile_forward 100 python3 bench/profile_forward.py --out "$res"
    step bench_inference 200 python3 bench/bench_inference.py --out "$res" --no-compile --repeats 20
    step bench_compile "$(left 5)" python3 bench/bench_inference.py --out "$res" --only-compile
    ;;
  train-front)
    # No Warp, no data set: the training front's CUDA test (bf16, compiled, against the dense step), then
    # the --fast step (fixed tiles, conv1 as a matmul) without and with the gather front in training
    # (`--gather-front`), each on pre-made input and on the real data path.
    step tests_front 150 python3 -m pytest -q -rs -p no:cacheprovider tests/test_gather_front_train.py -k cuda
    fast_step_beside premade_compiled_gather_fixed_matmul_front
    ;;
  train-batch)
    # No Warp, no data set: the --fast step (fixed tiles, conv1 as a matmul) at batch 64 and at twice
    # that, each on pre-made input and on the real data path: do larger steps move more frames a second?
    # (60 frames a sequence: the real-data-path rows need 54 batches of 128, 24 of them warm-up.)
    # First the evaluation's loop (C++ voxels, as the folds evaluate) against the serial loop it replaced.
    step bench_predict_crops 120 python3 bench/bench_predict_crops.py --out "$res"
    fast_step_beside premade_compiled_gather_fixed_matmul_b2x 60
    ;;
  front)
    # No Warp, no C++ core: the gather front's CUDA test, then batch 64 with the fixed-tile gather stem
    # compiled into the predictor's CUDA graph, without and with the gather front (the first residual
    # block and its pool on the tiles the hand changes), beside the eager fp32 baseline.
    step tests_front 150 python3 -m pytest -q -rs -p no:cacheprovider tests/test_gather_front.py -k cuda
    step bench_front "$(left 5)" python3 bench/bench_inference.py --out "$res" --only-compile --batches 64 \
      --repeats 20 --workload generator --match "cudnn.benchmark,fixed tiles" --out-name inference_front.json
    ;;
  profile-train)
    # No Warp: the device crops of the localizer checked on CUDA, its phases timed, then the --fast
    # training step (C++ voxels in the loader workers, as the folds run) profiled eager and compiled,
    # and compiled with cudnn.benchmark, each row's kernel table in profile_<row>.txt.
    step prepare 250 bash bench/gpu_prepare.sh
    step tests_localization 90 python3 -m pytest -q -rs -p no:cacheprovider tests/test_localization.py
    step bench_localize 150 python3 bench/bench_localize.py --store /tmp/fastv2c-data/store --fold 8 --out "$res"
    step bench_train "$(left 5)" python3 bench/bench_train.py --out "$res" --store /tmp/fastv2c-data/store \
      --no-inference --steps 20 --workers 12 --voxelize loader --profile \
      --rows premade_gather_block,premade_compiled_gather_block,premade_compiled_gather_block_autotune
    ;;
  localize-graph)
    # No Warp. First the gather block's CUDA tests (the default --fast path's block, listed and on a
    # fixed capacity), then the compiled --fast step with the block listed (outside the graph) and
    # on a fixed tile capacity (traced with the network), kernel tables; then the localizer's CUDA
    # tests and fold 8's LocalizationNet (10 epochs) with the eager step and the step in a CUDA graph.
    step tests_gather_block 120 python3 -m pytest -q -rs -p no:cacheprovider tests/test_gather_block.py -k cuda
    step prepare 250 bash bench/gpu_prepare.sh
    step bench_train 280 python3 bench/bench_train.py --out "$res" --store /tmp/fastv2c-data/store \
      --no-inference --steps 30 --workers 12 --voxelize loader --profile \
      --rows premade_compiled_gather_block,premade_compiled_gather_fixed
    step tests_localization 90 python3 -m pytest -q -rs -p no:cacheprovider tests/test_localization.py
    step bench_localize "$(left 5)" python3 bench/bench_localize.py --store /tmp/fastv2c-data/store --fold 8 \
      --cuda-graph --out "$res"
    ;;
  train-fixed)
    # No Warp, no data set: the gather block's CUDA training-step tests, then the compiled --fast step
    # (the block on a fixed tile capacity, conv1 as a matmul) sized from the loader's tile counts and
    # from a count on the device (a host sync a step), each row's kernel table in profile_<row>.txt, on
    # a small synthetic store of its own.
    step tests_gather_block 60 python3 -m pytest -q -rs -p no:cacheprovider tests/test_gather_block.py \
      -k cuda_training_step
    step bench_train "$(left 5)" python3 bench/bench_train.py --out "$res" --frames-per-sequence 30 \
      --no-inference --steps 20 --workers 12 --voxelize loader --profile \
      --rows premade_compiled_gather_fixed_matmul,premade_compiled_gather_fixed_matmul_sync
    # The same step fed the occupied voxels' indices instead of dense grids (`--voxelize compact`).
    step bench_train_compact "$(left 5)" python3 bench/bench_train.py --out "$res/compact" --frames-per-sequence 30 \
      --no-inference --steps 20 --workers 12 --voxelize compact --rows premade_compiled_gather_fixed_matmul
    ;;
  dgrad)
    # No Warp, no C++, no data set: the trunk's 3^3 convolutions with their input gradient computed as a
    # forward convolution (bench/experiments/fprop_dgrad), checked against F.conv3d in bf16 on CUDA, then
    # timed layer by layer at the --fast step's shapes beside nn.Conv3d (the forms take turns).
    step tests_dgrad 120 python3 -m pytest -q -rs -p no:cacheprovider bench/experiments/fprop_dgrad
    step bench_dgrad "$(left 5)" python3 bench/experiments/fprop_dgrad/bench_fprop_dgrad.py --out "$res"
    ;;
  train-graphs)
    # No Warp, no data set: the --fast step (fixed tile capacity, conv1 as a matmul) compiled in inductor's
    # default mode and with its forward and backward replayed from CUDA graphs (`--compile-mode
    # reduce-overhead`), each on pre-made input and on the real data path, after the mode's CUDA test.
    step tests_graphed 150 python3 -m pytest -q -rs -p no:cacheprovider tests/test_train.py -k cuda_graphed
    fast_step_beside premade_compiled_gather_fixed_matmul_graphs
    ;;
  e2e-gather)
    # The one-frame path side by side in one process (bench_e2e_variants: the variants take turns): the
    # centre of mass on the host and on the device, each with the fixed-tile gather stem in the graph; the
    # batch-1 and batch-64 inference rows. Then e2e-compiled (a warm machine: no Warp parts needed).
    # The one-frame path's CUDA tests (the inference paths' are the torch phase's: 150 s did not cover
    # both, and these alone took over 150 s on an H200).
    step tests_cuda 240 python3 -m pytest -q -rs -p no:cacheprovider tests/test_realtime.py tests/test_warp.py \
      tests/test_spec.py -k "cuda or gpu or identity_inverse"
    step host_stages 60 python3 bench/bench_host_stages.py
    step bench_e2e_variants 200 python3 bench/bench_e2e_variants.py --checkpoint fastv2c/weights/model.safetensors \
      --variants host-centre,device-centre,gather-host-centre,gather-device-centre --out "$res"
    # The centre-of-mass kernel per block size (batch 1 in a CUDA graph, batch 64), against the C++ core.
    step bench_refine 90 python3 bench/bench_refine.py --out "$res"
    step bench_inference "$(left 5)" python3 bench/bench_inference.py --out "$res" --no-compile --batches 1,64 \
      --repeats 20 --workload generator
    ;;
  e2e-compiled)
    # The network (fixed-tile stem included) compiled into the stages' graphs, beside the defaults; then
    # batch 64 compiled: the listing stem with the tail compiled, and the fixed-tile stem compiled whole.
    # First the host stages alone (hosts differ: the host's share of a frame is measured with it). After
    # the timing, the one-frame path's CUDA test (graphs, compiled stages, the inverse to mm in the graph)
    # and the inverse's bits on CUDA: on a fresh machine its compiles took over 180 s, with the
    # inductor cache the timing leaves about 70.
    step host_stages 60 python3 bench/bench_host_stages.py
    step bench_e2e_compiled 330 python3 bench/bench_e2e_variants.py --checkpoint fastv2c/weights/model.safetensors \
      --variants host-centre,compiled-device-centre,gather-compiled-device-centre --out "$res"
    step tests_cuda 150 python3 -m pytest -q -rs -p no:cacheprovider tests/test_realtime.py tests/test_spec.py \
      -k "cuda_graph_path or identity_inverse"
    step bench_compile "$(left 5)" python3 bench/bench_inference.py --out "$res" --only-compile --batches 64 \
      --repeats 20 --workload generator
    ;;
  e2e-front)
    # The one-frame path with the gather stem compiled, without and with the gather front, side by side;
    # then the front's CUDA tests (in the stages' graphs; batch 64 compiled in the predictor's graph).
    step bench_e2e_front 400 python3 bench/bench_e2e_variants.py --checkpoint fastv2c/weights/model.safetensors \
      --variants gather-compiled-device-centre,front-compiled-device-centre --out "$res"
    step tests_front "$(left 5)" python3 -m pytest -q -rs -p no:cacheprovider tests/test_realtime.py \
      tests/test_gather_front.py -k "cuda_gather_front or cuda_compiled_fixed_front"
    ;;
  fold)
    # One fold of the protocol (FOLD=K, default 0): LocalizationNet, 3 epochs of `fastv2c train --fast`
    # (integral head), every held-out frame evaluated, each part timed; C++ voxels in the loader workers
    # unless FASTV2C_VOXELIZE says compact; FOLD_ARGS: more `fastv2c train` flags (e.g. "--compile-mode
    # reduce-overhead"), FOLD_TAG: the run's name. A warm machine's next call keeps the data set.
    # Other flags need their own run folder: gpu_train.sh resumes a run folder that holds a checkpoint.
    # FOLDS="K L ...": those folds one after the other in the call, each started only while at least
    # FOLD_MIN_S seconds (default 240, a warm fold on an H200 took 155-197) of the call are left, so
    # that no fold's timing is split over two calls.
    [ -n "${FOLD_ARGS:-}" ] && [ -z "${FOLD_TAG:-}" ] && { echo "FOLD_ARGS needs a FOLD_TAG of its own" >&2; exit 2; }
    export FASTV2C_VOXELIZE=${FASTV2C_VOXELIZE:-loader}
    step prepare 250 bash bench/gpu_prepare.sh
    cp /tmp/fastv2c-data/prepare.json "$res/" 2>/dev/null
    for k in ${FOLDS:-${FOLD:-0}}; do
      if [ "$(left)" -lt "${FOLD_MIN_S:-240}" ]; then echo "=== fold$k not started: $(left) s of the call left"; break; fi
      # shellcheck disable=SC2086  # FOLD_ARGS is a list of flags
      step "fold$k" "$(left 5)" bash bench/gpu_train.sh "$res" "$k" integral "${FOLD_TAG:-fast}" ${FOLD_ARGS:-}
    done
    ;;
  train-integral)
    # C++ voxelization in the loader (the Warp kernels are tested on CUDA in the bench phase).
    export FASTV2C_VOXELIZE=loader
    step prepare 200 bash bench/gpu_prepare.sh
    cp /tmp/fastv2c-data/prepare.json "$res/" 2>/dev/null
    step train_integral "$(left 5)" bash bench/gpu_train.sh "$res" 3 integral integral
    ;;
  realism-integral)
    # A fresh machine with the stash call (no Warp; C++ voxels in the loader): the new
    # synthetic set, a LocalizationNet trained on it for fold 3, the integral head. (The old shipped
    # pair is scored on the new set on the CPU: it needs no GPU.)
    export FASTV2C_VOXELIZE=loader
    step prepare 250 bash bench/gpu_prepare.sh
    cp /tmp/fastv2c-data/prepare.json /tmp/fastv2c-data/msra/synth.json "$res/" 2>/dev/null
    st=/tmp/fastv2c-data/store
    step localize 200 python3 -m fastv2c localize "$st" --test-subject 3 --no-progress --overwrite  # retrain it here
    cp "$st/loc-fold3.safetensors" "$res/" 2>/dev/null
    step train_integral "$(left 5)" bash bench/gpu_train.sh "$res" 3 integral integral
    ;;
  realism-dense)
    # The finish call (Warp): the Warp/CUDA tests, then the dense head (dropout 0) with Warp in the
    # step on the new set, refs from the LocalizationNet the integral call trained; then the old
    # shipped model with those refs.
    step tests_gpu 170 python3 -m pytest -q -rs -p no:cacheprovider tests/test_warp.py tests/test_torch_ops.py \
      tests/test_compact.py tests/test_estimator.py tests/test_realtime.py tests/test_train.py \
      -k "(cuda or gpu or warp or compact or torch_ops) and not autotune"
    grep -q "passed" "$res/tests_gpu.log" && ! grep -q "failed\|error" "$res/tests_gpu.log" || export FASTV2C_VOXELIZE=loader
    echo "voxelize: ${FASTV2C_VOXELIZE:-step}" | tee "$res/voxelize_mode.txt"
    step prepare 250 bash bench/gpu_prepare.sh
    step eval_old_newrefs 90 python3 -m fastv2c evaluate fastv2c/weights/model.safetensors /tmp/fastv2c-data/store \
      --test-subject 3 --out "$res/eval-old-newrefs" --no-progress
    step train_dense_d0 "$(left 5)" bash bench/gpu_train.sh "$res" 3 dense dense-d0 --dropout 0
    ;;
  train-dense)
    # The paper's head layers with dropout 0 (dropout 0.5 gave 20.7 mm); Warp in the
    # step when the GPU tests of the bench phase passed on this machine, else the C++ loader.
    [ -f /tmp/fastv2c-results/bench/warp_ok ] || export FASTV2C_VOXELIZE=loader
    step prepare 200 bash bench/gpu_prepare.sh
    echo "voxelize: ${FASTV2C_VOXELIZE:-step}" | tee "$res/voxelize_mode.txt"
    step train_dense_d0 "$(left 5)" bash bench/gpu_train.sh "$res" 3 dense dense-d0 --dropout 0
    ;;
  train-e2e)
    # A fresh machine after the stash call (needs Warp: the finish call): the full
    # `fastv2c train --fast` (dense head, dropout 0, torch.compile, Warp voxelization in the step),
    # timed from the run's log, evaluated on every held-out frame; then end-to-end latency with the
    # shipped model (segmentation and host stages as they are now).
    step prepare 200 bash bench/gpu_prepare.sh
    cp /tmp/fastv2c-data/prepare.json "$res/" 2>/dev/null
    # TRAIN_ARGS (e.g. "--no-gather-block") go to `fastv2c train`, and name the run. `--fast` on a GPU
    # includes the gather block.
    tag=fast$(echo "${TRAIN_ARGS:-}" | tr -c 'a-z0-9' '-' | tr -s '-' | sed 's/-$//')
    step train_fast "$(left 150)" bash bench/gpu_train.sh "$res" 3 dense "$tag" ${TRAIN_ARGS:-}
    step bench_e2e "$(left 5)" python3 bench/bench_e2e.py --out "$res" --frames 1000 --checkpoint fastv2c/weights/model.safetensors
    ;;
  bench)
    step tests_gpu 200 python3 -m pytest -q -x -rs tests/test_warp.py tests/test_torch_ops.py tests/test_compact.py \
      tests/test_inference.py tests/test_estimator.py tests/test_train.py tests/test_realtime.py -k "cuda or gpu or warp or compact or torch_ops"
    grep -q "passed" "$res/tests_gpu.log" && ! grep -q "failed\|error" "$res/tests_gpu.log" && touch "$res/warp_ok"
    step bench_voxelize_gpu 120 python3 bench/bench_voxelize_gpu.py --out "$res"
    step profile_forward 100 python3 bench/profile_forward.py --out "$res"
    step bench_inference 180 python3 bench/bench_inference.py --out "$res" --no-compile
    ck=/tmp/fastv2c-data/runs/fold3-integral/model.safetensors; ckarg=""; [ -f "$ck" ] && ckarg="--checkpoint $ck"
    step bench_e2e 90 python3 bench/bench_e2e.py --out "$res" $ckarg
    [ -d /tmp/fastv2c-data/store ] || step prepare 200 bash bench/gpu_prepare.sh
    step bench_train "$(left 5)" python3 bench/bench_train.py --out "$res" --store /tmp/fastv2c-data/store --no-inference
    ;;
  final)
    # After the stash call on a fresh machine, lean (little device time left): GPU tests (no -x: one
    # failure must not hide the rest; the slow torch.compile test left out) with the Warp sparse stem
    # experiment's, the gather stems against the dense first block, inference rows, the Warp stem
    # experiment (bench/experiments/warp_stem: its JSON stays in this phase's folder, not collected),
    # e2e with the shipped model.
    step tests_gpu 150 python3 -m pytest -q -rs -p no:cacheprovider tests/test_warp.py tests/test_torch_ops.py \
      tests/test_compact.py tests/test_inference.py tests/test_estimator.py tests/test_realtime.py tests/test_gather_stem.py \
      bench/experiments/warp_stem/test_sparse_stem.py \
      -k "(cuda or gpu or warp or compact or torch_ops or sparse or gather) and not autotune"
    step profile_stem 60 python3 bench/profile_forward.py --out "$res" --stem-only
    step bench_inference 60 python3 bench/bench_inference.py --out "$res" --no-compile --batches 64,1 --repeats 20
    step warp_stem 90 python3 bench/experiments/warp_stem/bench_warp_stem.py --out "$res" --no-compile --batches 64,1 \
      --repeats 20
    step bench_e2e "$(left 3)" python3 bench/bench_e2e.py --out "$res" --frames 1000 --checkpoint fastv2c/weights/model.safetensors
    ;;
  more)
    [ -d /tmp/fastv2c-data/store ] || step prepare 200 bash bench/gpu_prepare.sh
    # The --fast profile (compile + gather block + Warp in the step) trains and resumes on CUDA.
    step tests_train_cuda 150 python3 -m pytest -q -rs -p no:cacheprovider tests/test_train.py -k cuda
    step bench_train_compiled 300 python3 bench/bench_train.py --out "$res" --store /tmp/fastv2c-data/store --no-inference --compiled
    step bench_compile "$(left 5)" python3 bench/bench_inference.py --out "$res" --only-compile
    ;;
  cpu)
    # On this machine's cores: the CPU voxelizer back ends, and the full set
    # through `fastv2c preprocess` against the NumPy loader.
    [ -d /tmp/fastv2c-data/msra ] || step prepare 200 bash bench/gpu_prepare.sh
    step bench_voxelize_cpu 90 python3 bench/bench_voxelize_cpu.py --out "$res"
    step bench_preprocess "$(left 5)" python3 bench/bench_preprocess.py --data /tmp/fastv2c-data/msra --out "$res" \
      --work /tmp/fastv2c-prep
    ;;
  *) echo "unknown phase $phase" >&2; exit 2 ;;
esac
if [ -n "${OUT:-}" ]; then  # a remote runner's return folder
  tar czf "$OUT/$phase.tgz" -C /tmp/fastv2c-results "$phase"
  ls -la "$OUT"
fi
[ -z "${failed_steps:-}" ] || { echo "phase $phase: failed steps:$failed_steps" >&2; exit 1; }
