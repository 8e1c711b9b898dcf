"""``fastv2c train STORE --test-subject K``: train FastV2CNet on one leave-one-subject-out fold.

Targets are the data set's ``"target"``: joints relative to the reference point, normalised and
passed through the same augmentation as the voxels (docs/design.md §3 step 6); the loss is MSE on them.
The paper's recipe is the default (Adam 3e-4, batch 4, 3 epochs, constant LR). ``--fast`` is the
GPU profile: batch 64 with the LR scaled by sqrt(global batch / 4), warm-up + cosine decay, bf16
autocast, channels_last_3d, voxelization on the GPU inside the step (Warp) from compact depth
crops sent in pinned memory with non-blocking copies, dropout 0 in the dense head, the gather block
(the first block only near the hand) at the paper's grid side and above and, on a GPU, ``torch.compile``
(all measured: docs/benchmarks.md).

Checkpoints (``OUT/checkpoint.pt``) are written atomically every ``--checkpoint-every`` steps, at
each epoch end and where the run stops (``--max-steps``, Ctrl-C) with model, optimizer, scaler,
scheduler, every rank's RNG state and the data position; ``--resume`` continues exactly. A resume that asks for another setting which alters the run
(batch size, LR, schedule, augmentation, ...) is refused with the flags that continue it exactly,
unless ``--allow-change`` names the setting: then the change is applied and recorded in the config
(``"changes"``) and the log (:data:`fastv2c.train.config.RESUME_FREE` lists the settings that may
change freely). The final weights also go to ``OUT/model.safetensors``.
Metrics go to ``OUT/metrics.jsonl`` (and TensorBoard when installed). Under
``torchrun --nproc_per_node N`` the same command trains with DistributedDataParallel, each rank
reading its own shard of every epoch's batches.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import shutil
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.profiler import record_function

from fastv2c.files import (WRITE_PROBE_PREFIX, check_writable, is_atomic_temp, remove_stale_temps, replaced_path,
                           write_text_atomic, writing)
from fastv2c.train import checkpoint as ckpt
from fastv2c.train import distributed as dd
from fastv2c.nn.gather import listing_every_tile
from fastv2c.nn.model import FRONT_TILE, GATHER_TILE, FastV2CNet, compile_static, parameter_count, upgrade_state_dict
from fastv2c.nn.weights import load_checkpoint, save_safetensors
from fastv2c.errors import Hint, with_hints
from fastv2c.train.config import NEW_RUN, ResumeMismatch, TrainConfig, amp_dtype, model_config, resume_changes
from fastv2c.datasets import MSRA, DatasetInfo
from fastv2c.spec import Geometry, Intrinsics, VoxelGrid


class LossNotFinite(ValueError):
    """The training loss became NaN or infinite (a label beyond range, or a diverging recipe); the run stops."""


@dataclass
class TrainResult:
    """What a run produced: file paths, final step, the last logged losses and held-out errors."""

    out: Path
    checkpoint: Path
    weights: Path
    steps: int
    epoch: int
    start_step: int = 0                              # where this process began (the checkpoint's step on --resume)
    finished: bool = False                           # the run had reached its last step before this process
    losses: list = field(default_factory=list)       # (step, loss) of every step on this rank
    eval_mm: list = field(default_factory=list)      # (epoch, mean joint error mm) per epoch end
    digest: str = ""                                 # sha256 of the final state_dict
    parameters: int = 0


class StepRNG:
    """A private CPU RNG stream for the training step (dropout), swapped in around each step.

    Data loaders and evaluation draw from torch's global generator too; keeping the step's stream
    apart makes a resumed run see exactly the dropout masks the uninterrupted run saw.
    """

    def __init__(self, seed: int):
        gen = torch.Generator().manual_seed(int(seed))
        self.state = gen.get_state()

    def __enter__(self):
        self._outside = torch.get_rng_state()
        torch.set_rng_state(self.state)
        return self

    def __exit__(self, *exc):
        self.state = torch.get_rng_state()
        torch.set_rng_state(self._outside)
        return False


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped a run after a whole step; ``checkpoint`` (at ``step``) continues it with ``resume``,
    ``weights`` holds that step's weights."""

    def __init__(self, step: int, checkpoint: Path, weights: Path):
        self.step, self.checkpoint, self.weights = int(step), Path(checkpoint), Path(weights)
        super().__init__(f"interrupted at step {self.step}; {self.checkpoint} holds that step "
                         "(resume=True continues the run exactly)")


class StopOnInterrupt:
    """While active, a first SIGINT (Ctrl-C) only sets ``requested``; the loop stops after the step it
    came in, with the whole state checkpointed. A second one raises KeyboardInterrupt at once.

    Only in the main thread of a single-process run (``enabled``): signal handlers belong to the main
    thread, and under DDP every rank must stop at the same step.
    """

    def __init__(self, enabled: bool = True):
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.requested = False
        self._previous = None

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self) -> StopOnInterrupt:
        if self.enabled:
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        if self.enabled:
            signal.signal(signal.SIGINT, self._previous if self._previous is not None else signal.default_int_handler)


def _lr_lambda(cfg: TrainConfig, total_steps: int):
    warm = max(0, int(cfg.warmup_steps))

    def factor(step: int) -> float:
        if warm and step < warm:
            return (step + 1) / warm
        if cfg.schedule == "constant":
            return 1.0
        progress = min(1.0, (step - warm) / max(1, total_steps - warm))
        return 0.5 * (1.0 + math.cos(math.pi * progress))
    return factor


class StepVoxelizer:
    """Voxelizes a batch's compact depth crops on the training device (:func:`fastv2c.voxel.voxelize_depth`:
    Warp on CUDA, the C++ or NumPy back end on the CPU; ``backend`` overrides)."""

    def __init__(self, grid: VoxelGrid, intrinsics: Intrinsics, device: torch.device, dtype: torch.dtype = torch.float32,
                 backend: str | None = None):
        from fastv2c.voxel import BACKENDS, default_backend
        if backend is not None and backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.grid, self.intrinsics, self.device = grid, intrinsics, device
        self.backend = backend or default_backend(device)
        # bfloat16 grids (exact 0/1) halve the memory traffic under bf16 autocast; Warp writes them directly.
        self.dtype = dtype if self.backend == "warp" else torch.float32
        self._out = None

    def __call__(self, batch: dict) -> torch.Tensor:
        from fastv2c.voxel import voxelize_depth
        n = batch["boxes"].shape[0]
        g = self.grid.grid
        if self._out is None or self._out.shape[0] != n:
            self._out = torch.zeros((n, 1, g, g, g), dtype=self.dtype, device=self.device)
        args = (_np(batch["boxes"]), _np(batch["offsets"]), _np(batch["refs"]), _np(batch["aug"]))
        if self.backend == "warp":
            # Only the depth pixels travel (pinned, async); the small per-frame arrays stay on the host,
            # where the exact float32 maps are computed. The store's values were checked at preprocessing,
            # so skip the value check that would sync the GPU every step.
            depth = batch["depth"].to(self.device, non_blocking=True)
            if depth.dtype != torch.float32:
                depth = depth.float()  # the store's whole-millimetre depths arrive as int32
            return voxelize_depth(depth, *args, self._out, grid=self.grid, intrinsics=self.intrinsics,
                                  backend="warp", check_values=False)
        depth = _np(batch["depth"])
        if depth.dtype != np.float32:
            depth = depth.astype(np.float32)  # int32 from a uint16 store: exact
        voxelize_depth(depth, *args, self._out.numpy(), grid=self.grid, intrinsics=self.intrinsics, backend=self.backend)
        return self._out


def _np(x):
    return x.numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def joint_error_mm(pred: torch.Tensor, batch: dict, grid: VoxelGrid) -> np.ndarray:
    """Per-frame mean joint error (mm) of normalised predictions against the batch's world joints."""
    from fastv2c.voxel.reference import target_to_joints
    mm = target_to_joints(pred.detach().float().cpu().numpy(), _np(batch["refs"]), _np(batch["aug"]), grid=grid)
    return np.linalg.norm(mm - _np(batch["joints"]).astype(np.float64), axis=-1).mean(axis=-1)


def run_geometry(cfg: TrainConfig, dataset: DatasetInfo, geometry: Geometry | None = None, *,
                 intrinsics: Intrinsics | None = None, cube_mm: float | None = None) -> Geometry:
    """The geometry a run trains with: ``geometry``'s camera and cube (``dataset``'s when ``None``) at
    ``cfg``'s grid side and margin. ``intrinsics`` and ``cube_mm`` (the keywords :class:`Trainer` took
    before :class:`~fastv2c.spec.Geometry`) replace the camera and the cube."""
    geometry = geometry or dataset.geometry()
    if intrinsics is not None:
        geometry = Geometry(intrinsics, geometry.grid)
    if cube_mm is not None:
        geometry = Geometry(geometry.intrinsics, VoxelGrid(float(cube_mm), geometry.grid.grid, geometry.grid.margin))
    return geometry.with_grid(cfg.grid, cfg.margin)


class Trainer:
    """One training run; :func:`train` is the entry point. Separate so tests can feed in-memory batches.

    ``geometry``: the data's camera and cube (a store's :attr:`~fastv2c.store.FrameStore.geometry`;
    ``dataset``'s when ``None``); the grid side and margin are ``cfg``'s (:func:`run_geometry`).
    """

    def __init__(self, cfg: TrainConfig, train_batches, eval_batches=None, *, geometry: Geometry | None = None,
                 make_loader=None, info: dd.DistInfo | None = None, dataset: DatasetInfo = MSRA,
                 store_identity: str | None = None, intrinsics: Intrinsics | None = None, cube_mm: float | None = None):
        self.cfg = cfg
        self.dataset = dataset
        self.info = info or dd.DistInfo(0, 1, 0, dd.resolve_device(cfg.device))
        self.device = self.info.device
        self.geometry = run_geometry(cfg, dataset, geometry, intrinsics=intrinsics, cube_mm=cube_mm)
        self.grid, self.intrinsics = self.geometry.grid, self.geometry.intrinsics
        self.train_batches, self.eval_batches = train_batches, eval_batches
        self.make_loader = make_loader or (lambda batches, workers, pin: batches)
        self.out = Path(cfg.out)
        self.ckpt_path = self.out / "checkpoint.pt"
        self.weights_path = self.out / "model.safetensors"
        self.log_path = self.out / "metrics.jsonl"
        self.config = model_config(cfg, self.geometry, dataset)
        if store_identity is not None:  # what --resume compares: the store's arrays, not its path
            self.config["store_identity"] = str(store_identity)
        if self.device.type == "cuda" and cfg.profile == "fast":
            torch.backends.cudnn.benchmark = True  # fixed input shapes (the gather block buckets its own): let cuDNN pick
        self.steps_per_epoch = len(train_batches)  # checked before DDP holds the process group
        if self.steps_per_epoch < 1:
            raise ValueError(f"no training batches: the training split has fewer frames than one batch "
                             f"({cfg.batch_size} per rank x {self.info.world_size} ranks)")
        torch.manual_seed(cfg.seed)  # identical init on every rank
        model = FastV2CNet(grid=cfg.grid, joints=dataset.joints, head=cfg.head, dropout=cfg.dropout,
                           gather_block=cfg.gather_block, gather_front=cfg.gather_front).to(self.device)
        if cfg.gather_block:
            model.stem.first = cfg.gather_first
        if cfg.channels_last:
            model = model.to(memory_format=torch.channels_last_3d)
        self._fit_tiles = self._tile_fitter(model, train_batches)
        self.model = self.net = model
        if self.info.distributed and cfg.compile_mode == "reduce-overhead":  # DDP's hooks untried inside the graphs
            raise ValueError("compile_mode='reduce-overhead' runs in one process only; leave it out under torchrun")
        if self.info.distributed:
            ids = [self.device.index] if self.device.type == "cuda" else None
            self.net = nn.parallel.DistributedDataParallel(model, device_ids=ids)
        if cfg.compile:  # the wrapper only: state_dict, checkpoints and weights stay those of `model`
            self.net = compile_static(self.net, cfg.compile_mode)
        self.optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
        self.total_steps = cfg.epochs * self.steps_per_epoch
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, _lr_lambda(cfg, self.total_steps))
        self.amp_dtype = amp_dtype(cfg.amp, self.device, cfg.grid)
        # its name in checkpoints: the same --amp can mean bf16 on one CPU and float32 on another
        self.autocast = str(self.amp_dtype).replace("torch.", "") if self.amp_dtype else "float32"
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp_dtype is torch.float16)
        self.step_rng = StepRNG(cfg.seed * 1000003 + 7919 * self.info.rank + 1)
        self.voxelizer = None
        if cfg.voxelize == "step":
            self.voxelizer = StepVoxelizer(self.grid, self.intrinsics, self.device,
                                           torch.bfloat16 if self.amp_dtype is torch.bfloat16 else torch.float32)
        self.step, self.epoch, self.batch = 0, 0, 0
        self._saved_step = None  # the step checkpoint.pt holds (None: none written by this run yet)
        self.replaced_run = None  # the earlier run an overwrite moved aside, deleted at the first checkpoint
        self._new_changes = []  # accepted config changes of this resume, logged once training starts
        self.result = TrainResult(out=self.out, checkpoint=self.ckpt_path, weights=self.weights_path, steps=0, epoch=0,
                                  parameters=parameter_count(model))
        self._tb = None
        self._startup = None  # the first step's wait for its batch and its own seconds, for its log record

    # ---- state -------------------------------------------------------------------------------
    def _rng_state(self) -> dict:
        state = ckpt.rng_state()
        state["step"] = self.step_rng.state
        return state

    def save(self) -> None:
        """Checkpoint the run (rank 0 writes; every rank's RNG state is gathered into it)."""
        rngs = dd.all_gather_object(self._rng_state())
        if self.info.is_main:
            state = {
                "config": self.config, "model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scaler": self.scaler.state_dict(), "scheduler": self.scheduler.state_dict(), "rng": rngs,
                "position": {"epoch": self.epoch, "batch": self.batch, "step": self.step,
                             "world_size": self.info.world_size, "steps_per_epoch": self.steps_per_epoch},
                "autocast": self.autocast,  # --resume keeps it
            }
            ckpt.save_checkpoint(self.ckpt_path, state)
            self._drop_replaced_run()
        self._saved_step = self.step
        dd.barrier()

    def _drop_replaced_run(self) -> None:
        """The new run has a checkpoint to show: the run it replaces (moved aside) can go."""
        if self.replaced_run is not None and self.replaced_run.exists():
            shutil.rmtree(self.replaced_run)
        self.replaced_run = None

    def restore(self) -> None:
        """Load the checkpoint into this trainer; refuses a config that would make it another run.

        Fields are compared one by one (:func:`fastv2c.train.config.resume_changes`): speed and
        logging settings may change, the run's identity never, and any other change only when
        ``cfg.allow_change`` names it; accepted changes are applied here and recorded.
        """
        state = load_checkpoint(self.ckpt_path, map_location="cpu")
        saved, pos = state["config"], state["position"]
        self._check_store(saved)
        accepted = self._check_config(saved)
        self._check_autocast(state, accepted)
        self._check_position(pos, accepted, saved)
        self.model.load_state_dict(upgrade_state_dict(state["model"], int(saved.get("layout", 1))))
        self.optimizer.load_state_dict(state["optimizer"])
        if state["scaler"]:  # empty from a run without fp16: one that turns fp16 on starts a fresh scaler
            self.scaler.load_state_dict(state["scaler"])
        if state.get("scheduler") is not None:
            self.scheduler.load_state_dict(state["scheduler"])
        rng = state["rng"][self.info.rank]
        ckpt.set_rng_state(rng)
        self.step_rng.state = rng["step"]
        self.step, self.epoch, self.batch = int(pos["step"]), int(pos["epoch"]), int(pos["batch"])
        self._saved_step = self.step
        fields = {c.field for c in accepted}
        if "batch_size" in fields:
            self._rescale_position(int(saved["train"]["batch_size"]))
        planned = self._steps_planned()
        if planned != self.total_steps or fields & {"lr", "schedule", "warmup_steps"}:
            self.total_steps = planned
            self._reset_schedule()
        if self.info.is_main and self.log_path.exists():
            self._truncate_log(self.step)
        self._record_changes(saved, accepted)

    def _check_config(self, saved: dict) -> list:
        """The accepted :class:`~fastv2c.train.config.ConfigChange` list; raises ResumeMismatch on the rest."""
        changes = resume_changes(saved, self.config)
        refused = [c for c in changes if c.kind == "fixed"]
        if not refused:
            refused = [c for c in changes if c.kind == "alters" and c.field not in self.cfg.allow_change]
        if refused:
            raise ResumeMismatch(self.ckpt_path, refused, saved.get("train", {}).get("profile"))
        return changes

    def _check_store(self, saved: dict) -> None:
        """The store must hold the frames and labels the checkpoint trained on: the same identity
        (:func:`fastv2c.store.store_identity`), wherever it lies. A checkpoint that predates the
        record is not compared."""
        was, now = saved.get("store_identity"), self.config.get("store_identity")
        if was is None or was == now:
            return
        now_text = now or "none: the store records no checksums"
        raise ValueError(f"resume: checkpoint {self.ckpt_path} was trained on store {saved.get('store')!r} "
                         f"(identity {was}), but store {self.cfg.store!r} has identity {now_text}: other frames or "
                         f"labels, even at the same size. Resume with the store it was trained on, or {NEW_RUN}")

    def _check_autocast(self, state: dict, accepted: list) -> None:
        """The same ``amp`` can mean bf16 on one CPU and float32 on another: refuse a silent precision change."""
        if "amp" in {c.field for c in accepted}:
            return
        now_autocast = self.autocast
        # Checkpoints from before the key never autocast on a CPU (amp was CUDA-only then).
        was_autocast = state.get("autocast", now_autocast if self.device.type == "cuda" else "float32")
        if was_autocast != now_autocast:
            same = Hint(amp={"float32": "none", "bfloat16": "bf16"}.get(was_autocast, "fp16"))
            accept = Hint(allow_change="amp")
            raise with_hints(ValueError(
                f"resume: checkpoint {self.ckpt_path} trained with {was_autocast} autocast, this run would use "
                f"{now_autocast} (the amp setting {self.cfg.amp!r} on {self.device}); pass {same} to continue it "
                f"exactly, or {accept} to accept the change"), same, accept)

    def _check_position(self, pos: dict, accepted: list, saved: dict) -> None:
        """The data position must mean the same frames: same process count and the same epoch length."""
        if pos.get("world_size", 1) != self.info.world_size:
            raise ValueError(f"resume: checkpoint {self.ckpt_path} was written by {pos.get('world_size')} processes, "
                             f"this run has {self.info.world_size}; the data position would not match")
        was = pos.get("steps_per_epoch")  # absent in checkpoints written before it was saved
        if was is None or "batch_size" in {c.field for c in accepted} or int(was) == self.steps_per_epoch:
            return
        raise ValueError(f"resume: checkpoint {self.ckpt_path} had {was} batches an epoch, this run's data has "
                         f"{self.steps_per_epoch}: the store {saved.get('store')!r} -> {self.cfg.store!r} or its "
                         "training split changed, so the data position would not mean the same frames")

    def _reset_schedule(self) -> None:
        """Apply an accepted change of lr or schedule: the optimizer state kept the checkpoint's LR."""
        step = self.scheduler.last_epoch
        self.scheduler.lr_lambdas = [_lr_lambda(self.cfg, self.total_steps)] * len(self.optimizer.param_groups)
        self.scheduler.base_lrs = [float(self.cfg.lr)] * len(self.optimizer.param_groups)
        for group, factor in zip(self.optimizer.param_groups, self.scheduler.lr_lambdas):
            group["initial_lr"] = float(self.cfg.lr)
            group["lr"] = float(self.cfg.lr) * factor(step)

    def _rescale_position(self, saved_batch_size: int) -> None:
        """An accepted batch-size change keeps the epoch's position in frames, rounded down to a whole batch."""
        frames_done = self.batch * saved_batch_size
        self.batch = frames_done // int(self.cfg.batch_size)
        if self.batch >= self.steps_per_epoch:
            self.epoch, self.batch = self.epoch + 1, 0

    def _steps_planned(self) -> int:
        """The run's last step: the steps taken plus the batches left in its epochs.

        ``epochs x steps_per_epoch`` for a run that kept its batch size; after an accepted batch-size
        change the steps before it were of another size, so the rest is counted from the position.
        """
        left = max(0, self.cfg.epochs - self.epoch) * self.steps_per_epoch - self.batch
        return self.step + max(0, left)

    def _record_changes(self, saved: dict, accepted: list) -> None:
        """Keep the run's history of accepted changes in the config (checkpoint and weights); run() logs the new."""
        history = list(saved.get("changes", []))
        self._new_changes = [c.record(self.step) for c in accepted]
        if history or self._new_changes:
            self.config["changes"] = history + self._new_changes

    def _truncate_log(self, step: int) -> None:
        """Drop log records of steps after the checkpoint (a killed run logged them, they will be redone)."""
        keep = []
        for line in self.log_path.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut short by the kill
            if rec.get("step", 0) <= step:
                keep.append(line)
        write_text_atomic(self.log_path, "".join(k + "\n" for k in keep))

    # ---- logging -----------------------------------------------------------------------------
    def log(self, record: dict) -> None:
        if not self.info.is_main:
            return
        record = dict(record, time=time.time())
        with writing(self.log_path), open(self.log_path, "a") as fh:
            fh.write(json.dumps(record) + "\n")
        if self._tb is not None and "loss" in record:
            for key in ("loss", "train_mm", "lr", "frames_per_s", "eval_mm"):
                if record.get(key) is not None:
                    self._tb.add_scalar(key, record[key], record["step"])

    def _open_tensorboard(self) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except Exception:  # tensorboard is optional
            return
        self._tb = SummaryWriter(str(self.out / "tb"))

    # ---- the step ----------------------------------------------------------------------------
    def _tile_fitter(self, model: FastV2CNet, train_batches):
        """``gather_tiles="fixed"``: the block's ``fit_capacity``, called before each forward (with the
        loader's count when the batches carry one, else it counts on the device: one host sync)."""
        if not (self.cfg.gather_block and self.cfg.gather_tiles == "fixed"):
            return None
        counted = getattr(train_batches, "near_tiles", None)
        if counted is not None and counted != model.stem.tile:
            raise ValueError(f"the batches count tiles of side {counted}, the model's gather block has {model.stem.tile}")
        front = model.front
        if front is None:
            return lambda x, needed, front_needed: model.stem.fit_capacity(x, needed)
        counted = getattr(train_batches, "front_tiles", None)
        if counted is not None and counted != front.tile:
            raise ValueError(f"the batches count front tiles of side {counted}, the model's front has {front.tile}")

        def fit_both(x: torch.Tensor, needed: int | None, front_needed: int | None) -> None:
            model.stem.fit_capacity(x, needed)
            front.fit_capacity(x, front_needed)
        return fit_both

    def inputs(self, batch: dict) -> torch.Tensor:
        if self.voxelizer is not None:
            x = self.voxelizer(batch)
        elif "voxels" in batch:
            x = batch["voxels"].to(self.device, non_blocking=True)
        elif "occupied" in batch:  # the loader's flat indices of the occupied voxels
            g = self.grid.grid
            x = torch.zeros((batch["target"].shape[0], 1, g, g, g), dtype=torch.uint8, device=self.device)
            x.view(-1)[batch["occupied"].to(self.device, non_blocking=True).long()] = 1
        else:
            raise ValueError("batch has no 'voxels'; build the batches with voxelize='cpu' or 'compact', or train "
                             "with voxelize='step'")
        if not (x.dtype == torch.bfloat16 and self.amp_dtype is torch.bfloat16):
            x = x.float()
        if self.cfg.channels_last:
            x = x.contiguous(memory_format=torch.channels_last_3d)
        return x

    def train_step(self, batch: dict) -> tuple[torch.Tensor, torch.Tensor]:
        if self.cfg.compile_mode == "reduce-overhead":  # (TrainConfig allows it only with compile)
            torch.compiler.cudagraph_mark_step_begin()  # a new step: the last step's graph outputs are done with
        x = self.inputs(batch)
        if self._fit_tiles is not None:  # the loader's counts when it made them: no host sync
            counted, front = batch.get("near_tiles"), batch.get("near_front_tiles")
            self._fit_tiles(x, None if counted is None else int(counted.sum()), None if front is None else int(front.sum()))
        target = batch["target"].to(self.device, non_blocking=True).float()
        self.net.train()
        # The named ranges cost nothing without a profiler; under one they split the step's time.
        with self.step_rng, torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32,
                                           enabled=self.amp_dtype is not None), record_function("fastv2c.forward"):
            pred = self.net(x)
            loss = torch.nn.functional.mse_loss(pred.float(), target)
        self.optimizer.zero_grad(set_to_none=True)
        with record_function("fastv2c.backward"):
            self.scaler.scale(loss).backward()
        with record_function("fastv2c.optimizer"):
            self.scaler.step(self.optimizer)
            self.scaler.update()
            self.scheduler.step()
        return loss.detach(), pred.detach()

    @torch.no_grad()
    def evaluate(self) -> float | None:
        """Mean joint error (mm) over the held-out batches, on rank 0 with the unwrapped model."""
        if self.eval_batches is None or not self.info.is_main:
            return None
        self.model.eval()
        errors = []
        # The eager model lists its tiles: a capacity fitted to the held-out batches would stay for training.
        with contextlib.ExitStack() as listing:
            if self._fit_tiles is not None:
                for module in (self.model.stem, self.model.front):
                    if module is not None:
                        listing.enter_context(listing_every_tile(module))
            for batch in self.make_loader(self.eval_batches, 0, False):
                with torch.autocast(self.device.type, dtype=self.amp_dtype or torch.float32,
                                    enabled=self.amp_dtype is not None):
                    pred = self.model(self.inputs(batch))
                errors.append(joint_error_mm(pred, batch, self.grid))
        return float(np.concatenate(errors).mean()) if errors else None

    # ---- the loop ----------------------------------------------------------------------------
    def run(self) -> TrainResult:
        cfg = self.cfg
        if self.info.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        dd.barrier()
        if cfg.resume:
            if not self.ckpt_path.is_file():
                raise FileNotFoundError(f"resume: no checkpoint at {self.ckpt_path}")
            self.restore()
        elif self.info.is_main and self.log_path.exists():
            self.log_path.unlink()  # a fresh run starts a fresh log
        limit = min(self.total_steps, cfg.max_steps or self.total_steps)
        self.result.start_step = self.step
        if self.step >= limit and self._weights_are_the_checkpoints():
            return self._already_finished()
        if self.info.is_main:
            self._open_tensorboard()
            self.log({"event": "start", "step": self.step, "epoch": self.epoch, "batch": self.batch,
                      "parameters": self.result.parameters, "world_size": self.info.world_size,
                      "device": str(self.device), "config": self.config})
            if self._new_changes:
                self.log({"event": "config_change", "step": self.step, "changes": self._new_changes})
        bar = None
        if self.info.is_main and cfg.progress:
            from tqdm import tqdm

            from fastv2c.progress import bar_options
            bar = tqdm(total=limit, initial=min(self.step, limit), desc="train", unit="step", dynamic_ncols=True,
                       **bar_options())
        with StopOnInterrupt(enabled=self.info.world_size == 1) as interrupt:
            self._train_until(limit, bar, interrupt)
        if bar is not None:
            bar.close()
        if self._saved_step != self.step:  # stopped mid-epoch (max_steps, Ctrl-C): --resume continues from here
            self.save()
        result = self._finish()  # the weights of the step reached, so no file names an older step
        if interrupt.requested and self.step < limit:
            raise TrainingInterrupted(self.step, self.ckpt_path, self.weights_path)
        return result

    def _weights_are_the_checkpoints(self) -> bool:
        """Whether ``model.safetensors`` holds the restored checkpoint's weights (a killed run's may be older)."""
        from safetensors.torch import load_file
        try:
            saved = load_file(str(self.weights_path))
        except Exception:  # missing or unreadable: write it again
            return False
        state = self.model.state_dict()
        return saved.keys() == state.keys() and all(torch.equal(saved[k], state[k].detach().cpu()) for k in state)

    def _train_until(self, limit: int, bar, interrupt: StopOnInterrupt) -> None:
        """The epochs' steps up to step ``limit``, or until a Ctrl-C (after the step it came in)."""
        cfg = self.cfg
        frames, t0, window, self._data_wait_s = 0, time.perf_counter(), [], 0.0
        stop = self.step >= limit
        while self.epoch < cfg.epochs and not stop:
            self.train_batches.set_epoch(self.epoch)
            self.train_batches.set_start_batch(self.batch)
            pin = cfg.pin_memory and self.device.type == "cuda"
            asked = time.perf_counter()
            for batch in self._waited(self.make_loader(self.train_batches, cfg.num_workers, pin)):
                loss, pred = self.train_step(batch) if self._startup is not None else self._timed_step(batch, asked)
                self.step += 1
                self.batch += 1
                frames += int(batch["target"].shape[0]) * self.info.world_size
                window.append(loss)
                at_end = self.batch >= self.steps_per_epoch
                if at_end:
                    self.epoch, self.batch = self.epoch + 1, 0
                stopping = self.step >= limit or interrupt.requested
                if self.step % cfg.log_every == 0 or stopping or at_end:
                    losses = torch.stack(window).float().cpu()
                    mean_loss = float(dd.all_reduce_mean(losses.mean().to(self.device)))
                    if not math.isfinite(mean_loss):  # the same reduced value on every rank: all stop
                        self._stop_not_finite(losses)
                    self.result.losses.extend((self.step - len(window) + i + 1, float(v)) for i, v in enumerate(losses))
                    window = []
                    rec = self._step_record(mean_loss, pred, batch, frames, time.perf_counter() - t0)
                    self.log(rec)
                    if bar is not None:
                        # drawn with the next update, so a log gets no line per record
                        bar.set_postfix(loss=f"{mean_loss:.4g}", mm=f"{rec['train_mm']:.1f}",
                                        fps=f"{rec['frames_per_s'] or 0:.1f}", refresh=False)
                    frames, t0, self._data_wait_s = 0, time.perf_counter(), 0.0
                if bar is not None:
                    bar.update(1)
                if at_end:
                    self._end_epoch()
                elif self.step % cfg.checkpoint_every == 0:
                    self._check_finite(window)  # never checkpoint weights a non-finite loss has spoilt
                    self.save()
                if stopping or interrupt.requested:
                    stop = True
                    break
                if at_end:
                    break
            else:
                if not stop:
                    raise RuntimeError(f"the training batches of epoch {self.epoch} ended after batch {self.batch}, "
                                       f"but len() promised {self.steps_per_epoch}")

    def _waited(self, loader):
        """``loader``'s batches, adding the seconds spent waiting for each to ``_data_wait_s`` (the host
        waited for the data, not for the device)."""
        batches = iter(loader)
        while True:
            asked = time.perf_counter()
            try:
                batch = next(batches)
            except StopIteration:
                return
            self._data_wait_s += time.perf_counter() - asked
            yield batch

    def _step_record(self, mean_loss: float, pred: torch.Tensor, batch: dict, frames: int, dt: float) -> dict:
        """The log record of the steps since the last one: ``frames`` frames in ``dt`` seconds, of which
        ``data_wait_s`` were spent waiting for the loader."""
        rec = {"step": self.step, "epoch": self.epoch, "batch": self.batch, "loss": mean_loss,
               "train_mm": float(joint_error_mm(pred, batch, self.grid).mean()),
               "lr": self.scheduler.get_last_lr()[0], "frames_per_s": frames / dt if dt > 0 else None,
               "data_wait_s": self._data_wait_s}
        if self._fit_tiles is not None:  # a new capacity is a new shape: when it grew shows here
            rec["tile_capacity"] = self.model.stem.capacity
            if self.model.front is not None:
                rec["front_capacity"] = self.model.front.capacity
        if self._startup:
            rec.update(self._startup)
            self._startup = {}
        return rec

    def _timed_step(self, batch: dict, asked: float) -> tuple[torch.Tensor, torch.Tensor]:
        """The run's first step in this process, timed into ``_startup``: the seconds since the loader was
        asked for its first batch (its workers starting) and those of the step (compiling; synchronised)."""
        came = time.perf_counter()
        out = self.train_step(batch)
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self._startup = {"first_batch_s": came - asked, "first_step_s": time.perf_counter() - came}
        return out

    def _check_finite(self, window: list) -> None:
        """Stop (on every rank alike) when a loss of the steps not yet logged is not finite."""
        if not window:
            return
        losses = torch.stack(window).float().cpu()
        spoilt = float(dd.all_reduce_mean(torch.tensor(float(not torch.isfinite(losses).all())).to(self.device)))
        if spoilt > 0:
            self._stop_not_finite(losses)

    def _stop_not_finite(self, losses: torch.Tensor) -> None:
        """Raise :class:`LossNotFinite` naming the first step of ``losses`` (the last ``len(losses)`` steps)
        whose loss is not finite on this rank (or the window's last step, when another rank's was)."""
        bad = torch.nonzero(~torch.isfinite(losses)).flatten()
        index = int(bad[0]) if len(bad) else len(losses) - 1
        step = self.step - len(losses) + index + 1
        value = float(losses[index])
        self.log({"event": "loss_not_finite", "step": step, "loss": str(value)})
        kept = f"; {self.ckpt_path} holds the last checkpoint before it" if self.ckpt_path.is_file() else ""
        raise LossNotFinite(f"training loss is {value} at step {step} (epoch {self.epoch}): the run stopped, no "
                            "weights written. Check the store's joints (a label far out of range) or lower the "
                            f"learning rate{kept}")

    def close(self) -> None:
        """Drop this trainer's references to the DDP wrapper and the compiled one around it; :attr:`model`
        stays usable, but the trainer is not to be run again.

        DDP's reducer holds the process group. A reducer freed after the group is destroyed destroys
        the group itself, joining gloo's threads while it holds the GIL; a gloo thread still dropping a
        finished collective's tensors waits for the GIL, and the process hangs at exit. :func:`train`
        calls this before :func:`fastv2c.train.distributed.teardown`.
        """
        self.net = self.model

    def _already_finished(self) -> TrainResult:
        """A resumed run that had reached its last step: nothing to train, so nothing is written either."""
        self.result.finished = True
        self.result.steps, self.result.epoch = self.step, self.epoch
        self.result.digest = dd.state_digest(self.model)
        return self.result

    def _end_epoch(self) -> None:
        self.save()
        mm = self.evaluate()
        if mm is not None:
            self.result.eval_mm.append((self.epoch, mm))
            self.log({"event": "epoch_end", "step": self.step, "epoch": self.epoch, "eval_mm": mm})
        dd.barrier()

    def _finish(self) -> TrainResult:
        # Parameters agree across ranks by DDP's gradient averaging (checked here, before any copying);
        # BatchNorm running statistics are per rank, so rank 0's are broadcast before saving.
        param_digests = dd.all_gather_object(dd.parameter_digest(self.model))
        dd.broadcast_buffers(self.model)
        digest = dd.state_digest(self.model)
        digests = dd.all_gather_object(digest)
        if self.info.is_main:
            save_safetensors(self.weights_path, self.model.state_dict(), self.config)
            self.log({"event": "final", "step": self.step, "epoch": self.epoch, "digests": digests,
                      "param_digests": param_digests, "ranks_agree": len(set(param_digests)) == 1,
                      "weights": str(self.weights_path)})
            if self._tb is not None:
                self._tb.close()
        dd.barrier()
        self.result.steps, self.result.epoch, self.result.digest = self.step, self.epoch, digest
        return self.result


def open_data(cfg: TrainConfig, info: dd.DistInfo):
    """``(store, train_batches, eval_batches, make_loader)`` from the data path for this rank."""
    from fastv2c.store import FrameStore, StoreBatches, make_loader
    path = Path(cfg.store)
    if not path.exists():
        raise FileNotFoundError(f"store {path} does not exist (make one with `fastv2c preprocess DATA STORE`)")
    store = FrameStore.open(path, refs=cfg.ref_source, verify=cfg.verify)
    train_idx, test_idx = store.split(cfg.test_subject)
    if len(train_idx) == 0:
        raise ValueError(f"store {path}: no training frames when subject {cfg.test_subject} is held out")
    grid = store.geometry.with_grid(cfg.grid, cfg.margin).grid
    mode = {"step": "none", "loader": "cpu", "compact": "compact"}[cfg.voxelize]
    # Loader grids travel as uint8 (a quarter of float32 through worker IPC and PCIe); inputs() casts on the device.
    # A fixed-capacity gather block is sized from the workers' tile counts (no host sync a step).
    counted = GATHER_TILE if mode != "none" and cfg.gather_block and cfg.gather_tiles == "fixed" else None
    front = FRONT_TILE if counted is not None and cfg.gather_front else None
    train_batches = StoreBatches(store, train_idx, cfg.batch_size, seed=cfg.seed, augment=cfg.augment, grid=grid,
                                 voxelize=mode, dtype=np.uint8, shuffle=True, drop_last=True, rank=info.rank,
                                 world_size=info.world_size, near_tiles=counted, front_tiles=front)
    eval_batches = None
    if cfg.eval_frames and len(test_idx):
        # An evenly spaced subset, so a short evaluation still covers every gesture.
        pick = np.asarray(test_idx)[np.linspace(0, len(test_idx) - 1, min(cfg.eval_frames, len(test_idx))).astype(np.int64)]
        eval_batches = StoreBatches(store, np.unique(pick), max(cfg.batch_size, 8), seed=cfg.seed, augment=None, grid=grid,
                                    voxelize=mode, dtype=np.uint8, shuffle=False, drop_last=False, rank=0, world_size=1)
    return store, train_batches, eval_batches, make_loader


def train(config: TrainConfig, *, overwrite: bool = False) -> TrainResult:
    """Train one fold from ``config.store``; returns a :class:`TrainResult` (see the module docstring).

    Rank 0 holds an exclusive lock on the run folder ``config.out`` for the whole run, and the store
    stays open (a shared lock) throughout: a second run into the same folder raises
    :class:`fastv2c.files.FolderLocked` on every rank, naming the holder.

    A folder that holds a run (:data:`RUN_FILES`) is continued with ``config.resume``, replaced
    whole with ``overwrite`` (the old run is moved aside at once and deleted when the new one writes
    its first checkpoint), and otherwise refused (:class:`RunFolderInUse`) before anything is read.
    A folder that holds files no run writes is refused either way (:class:`RunFolderNotEmpty`).
    A stop before the end (``max_steps``, Ctrl-C) leaves ``checkpoint.pt`` at the step reached; a
    Ctrl-C then raises :class:`TrainingInterrupted` (a KeyboardInterrupt) naming it.

    Under torchrun, an exception leaves with its frames' local variables cleared (a post-mortem
    debugger sees none), and a rank that failed leaves the process group without waiting for the others.
    """
    if config.threads:
        torch.set_num_threads(int(config.threads))
    info = dd.setup(config.device)
    trainer, failed = None, False
    try:
        lock, replaced = _lock_run_folder(config, info, overwrite)
        with lock:
            if info.is_main:  # under the run folder's lock: a killed run's temp files (a checkpoint, a log)
                remove_stale_temps(config.out)
            store, train_batches, eval_batches, make_loader = open_data(config, info)
            trainer = Trainer(config, train_batches, eval_batches, geometry=store.geometry, make_loader=make_loader,
                              info=info, dataset=store.dataset, store_identity=store.identity)
            trainer.replaced_run = replaced
            return trainer.run()
    except BaseException as exc:
        failed = True
        if info.distributed:  # an eager step that failed inside DDP keeps the wrapper in its frames' locals
            traceback.clear_frames(exc.__traceback__)
        raise
    finally:
        if trainer is not None:
            trainer.close()  # before the process group goes: see Trainer.close
        dd.teardown(wait=not failed)


#: Files that make a folder a training run's.
RUN_FILES = ("metrics.jsonl", "checkpoint.pt", "model.safetensors")
#: All that a run writes in its folder (besides the temp files of a killed write): its files and TensorBoard's.
RUN_CONTENTS = RUN_FILES + ("tb",)
#: What else belongs in a run folder: the fold's LocalizationNet weights, which evaluate's protocol
#: trains there and the estimator looks for beside the checkpoint. An overwrite keeps them.
RUN_COMPANIONS = re.compile(r"^loc-fold\d+\.safetensors$")


class RunFolderInUse(FileExistsError):
    """The run folder ``out`` holds a run (``found``: its :data:`RUN_FILES`) and neither resume nor overwrite was asked."""

    def __init__(self, out: Path, found: list):
        self.out, self.found = Path(out), list(found)
        super().__init__(f"{self.out} holds a training run ({', '.join(self.found)}); continue it with resume=True, "
                         "replace it with overwrite=True, or train into another out folder")


class RunFolderNotEmpty(FileExistsError):
    """The run folder ``out`` holds files that are not a training run's (``foreign``: their names), so a new
    run, or an overwrite (which replaces the folder whole), could mix with or delete them."""

    def __init__(self, out: Path, foreign: list):
        self.out, self.foreign = Path(out), list(foreign)
        #: the first few names, for a message
        self.shown = ", ".join(self.foreign[:5]) + (f" and {len(self.foreign) - 5} more" if len(self.foreign) > 5 else "")
        super().__init__(f"{self.out} holds files that are not a training run's ({self.shown}); train into a new or "
                         "empty folder")


def foreign_entries(out) -> list[str]:
    """The names in the folder ``out`` that no training run writes (sorted; [] for a missing folder).

    NotADirectoryError when ``out`` is a file."""
    out = Path(out)
    if not out.exists():
        return []
    if not out.is_dir():
        raise NotADirectoryError(f"{out} is a file, not a run folder")
    return sorted(name for name in os.listdir(out) if not (
        name in RUN_CONTENTS or RUN_COMPANIONS.match(name) or is_atomic_temp(name) or name.startswith(WRITE_PROBE_PREFIX)))


def prepare_run_folder(out, *, resume: bool, overwrite: bool) -> Path | None:
    """Check the run folder ``out`` before training; returns where an overwritten run was moved (else None).

    A new or empty folder is used as it is; ``resume`` continues what is there. A folder holding
    anything a run does not write (:data:`RUN_CONTENTS`, beside the fold's localizer weights
    :data:`RUN_COMPANIONS`, which an overwrite keeps) is refused for a new run and for an overwrite
    (:class:`RunFolderNotEmpty`): a user's files are never trained over or deleted.
    A run without either flag: :class:`RunFolderInUse`. With ``overwrite`` the folder is renamed to
    :func:`fastv2c.files.replaced_path` (atomic; the new run then starts in an empty folder) and
    :meth:`Trainer.save` deletes it with the first checkpoint. If an earlier overwrite left a moved run
    whose successor never got to a checkpoint, that moved run is kept and the successor's leftovers go.
    Also checks that ``out`` can be written (OSError naming it).
    """
    out = Path(out).resolve()
    if resume and overwrite:
        raise ValueError("resume and overwrite exclude each other: resume continues the run in out, "
                         "overwrite replaces it")
    foreign = foreign_entries(out)
    if resume and not (out / "checkpoint.pt").is_file():  # before the data opens, and no folder made
        raise FileNotFoundError(f"resume: no checkpoint at {out / 'checkpoint.pt'}")
    check_writable(out)
    if foreign and not resume:
        raise RunFolderNotEmpty(out, foreign)
    found = [name for name in RUN_FILES if (out / name).exists()]
    if resume or not found:
        return None
    if not overwrite:
        raise RunFolderInUse(out, found)
    aside = replaced_path(out)
    with writing(out):
        if aside.exists() and not ({"checkpoint.pt", "model.safetensors"} & set(found)):
            # the leftovers of a replacement that never checkpointed: keep the run it replaced (and
            # give it back the localizer weights that replacement took over)
            _move_companions(out, aside)
            shutil.rmtree(out)
        else:
            if aside.exists():
                _move_companions(aside, out)  # an older replaced run's localizer, unless out has its own
                shutil.rmtree(aside)
            os.rename(out, aside)
        out.mkdir(parents=True)
        _move_companions(aside, out)  # the fold's localizer is not the run's to delete with it
    return aside


def _move_companions(source: Path, target: Path) -> None:
    """Rename the :data:`RUN_COMPANIONS` of folder ``source`` into ``target`` (one already there stays)."""
    for name in os.listdir(source):
        if RUN_COMPANIONS.match(name) and not (target / name).exists():
            os.rename(source / name, target / name)


def _lock_run_folder(config: TrainConfig, info: dd.DistInfo, overwrite: bool = False):
    """Rank 0's exclusive :func:`~fastv2c.files.folder_lock` on ``config.out`` (a null context elsewhere),
    and :func:`prepare_run_folder`'s result: ``(lock, moved-aside run or None)``.

    Rank 0's outcome is shared with every rank before anyone goes on: a rank that went ahead alone
    would wait forever in a collective that rank 0 never joins.
    """
    import contextlib

    from fastv2c.files import FolderLocked, folder_lock

    lock, replaced, error = contextlib.nullcontext(), None, None
    if info.is_main:
        try:
            lock = folder_lock(config.out, what="train")
            replaced = prepare_run_folder(config.out, resume=config.resume, overwrite=overwrite)
        except Exception as exc:  # any failure: the other ranks must hear of it too
            error = exc
            if not isinstance(lock, contextlib.nullcontext):
                lock.release()
    message = dd.all_gather_object(None if error is None else str(error))[0]
    if error is not None:
        raise error
    if message is not None:
        raise FolderLocked(f"rank 0: {message}")
    return lock, replaced


# ---- command line ------------------------------------------------------------------------------
