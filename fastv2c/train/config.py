"""What one training run depends on: :class:`TrainConfig`, the ``--fast`` profile and the autocast policy.

Saved in every checkpoint (:func:`model_config`), so a run can be resumed, evaluated and reproduced.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from dataclasses import dataclass

import torch

from fastv2c.nn.model import HEADS, JOINTS, LAYOUT
from fastv2c.spec import PAPER_AUGMENTATION, AugmentRanges, Intrinsics

PAPER_LR = 3e-4
PAPER_BATCH = 4
AMP_MODES = ("none", "bf16", "fp16")
VOXELIZE_MODES = ("loader", "step")


@dataclass
class TrainConfig:
    """Everything one training run depends on (saved in the checkpoint).

    ``voxelize``: ``"loader"`` builds dense grids in the data loader on the CPU (the C++ back end);
    ``"step"`` ships compact depth crops and voxelizes on the training device inside the step
    (Warp on CUDA, the C++ or NumPy back end on the CPU). ``max_steps`` stops the run after that
    many optimizer steps in total (the schedule still spans the full epochs).
    """

    store: str
    test_subject: int
    out: str = "runs/train"
    grid: int = 88
    margin: int = 4
    head: str = "dense"
    dropout: float = 0.5
    epochs: int = 3
    batch_size: int = PAPER_BATCH
    lr: float = PAPER_LR
    schedule: str = "constant"          # or "cosine" (linear warm-up then cosine to 0)
    warmup_steps: int = 0
    seed: int = 0
    augment: AugmentRanges | None = PAPER_AUGMENTATION
    ref_source: str = "com"
    device: str = "auto"
    amp: str = "none"
    channels_last: bool = False
    compile: bool = False               # torch.compile the model (fuses BatchNorm/ReLU passes; first steps compile)
    gather_block: bool = False          # first block on the tiles near the hand only (gather_first_block; same function)
    voxelize: str = "loader"
    num_workers: int = 0
    pin_memory: bool = False
    checkpoint_every: int = 1000
    log_every: int = 20
    eval_frames: int = 256              # held-out frames evaluated (mm error) at each epoch end; 0 = none
    max_steps: int | None = None
    resume: bool = False
    threads: int | None = None
    progress: bool = True
    profile: str = "paper"

    def __post_init__(self):
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if self.amp not in AMP_MODES:
            raise ValueError(f"amp must be one of {AMP_MODES}, got {self.amp!r}")
        if self.voxelize not in VOXELIZE_MODES:
            raise ValueError(f"voxelize must be one of {VOXELIZE_MODES}, got {self.voxelize!r}")
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"schedule must be 'constant' or 'cosine', got {self.schedule!r}")
        for name in ("epochs", "batch_size", "checkpoint_every", "log_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.grid < 8 or self.grid % 8:
            raise ValueError(f"grid must be a positive multiple of 8, got {self.grid!r}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive number, got {self.lr!r}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be positive or None, got {self.max_steps!r}")


def fast_profile(world_size: int = 1, batch_size: int | None = None, *, device: str = "auto",
                 grid: int = 88) -> dict:
    """``--fast``: the GPU profile's settings, as :class:`TrainConfig` keyword arguments.

    Batch 64 a rank by default with the LR scaled by sqrt(global batch / 4) from the paper's
    recipe, warm-up + cosine decay, bf16 autocast, channels_last_3d, voxelization in the step, dense
    dropout 0, ``torch.compile`` on a GPU only (on the CPU it mostly costs start-up) and the gather
    block at grids of 88 and above (on small grids the hand fills too much of the grid for gathering
    to pay). The measured reasons for each choice are in docs/benchmarks.md.
    """
    batch = 64 if batch_size is None else int(batch_size)
    on_cuda = str(device).startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    return dict(batch_size=batch, lr=PAPER_LR * math.sqrt(batch * world_size / PAPER_BATCH), schedule="cosine",
                warmup_steps=200, amp="bf16", channels_last=True, voxelize="step", num_workers=4, pin_memory=True,
                dropout=0.0, compile=on_cuda, gather_block=grid >= 88, profile="fast")


def amp_dtype(amp: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype of ``amp`` on ``device`` (``None``: float32).

    CUDA: bf16 or fp16. CPU: bf16 where the CPU has bf16 instructions (AVX512-BF16/AMX; measured
    speed-ups in docs/benchmarks.md); elsewhere, and fp16 on a CPU, float32, said once a process on stderr.
    """
    if amp == "none":
        return None
    if device.type == "cuda":
        return {"bf16": torch.bfloat16, "fp16": torch.float16}[amp]
    from fastv2c.runtime.predictor import cpu_has_bf16
    if amp == "bf16" and device.type == "cpu" and cpu_has_bf16():
        return torch.bfloat16
    why = ("this CPU has no bf16 instructions" if device.type == "cpu" else f"no autocast on {device.type}") \
        if amp == "bf16" else f"{amp} autocast is for CUDA"
    if (amp, device.type) not in _AMP_NOTED:
        _AMP_NOTED.add((amp, device.type))
        print(f"fastv2c train: amp={amp!r} on {device}: float32 instead ({why})", file=sys.stderr)
    return None


_AMP_NOTED: set = set()  # (amp, device type) pairs already reported by amp_dtype


def model_config(cfg: TrainConfig, intrinsics: Intrinsics, cube_mm: float) -> dict:
    """The JSON config stored with the weights (what :func:`fastv2c.nn.weights.load_model` returns)."""
    aug = None if cfg.augment is None else dataclasses.asdict(cfg.augment)
    train = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("augment", "store", "out")}
    config = dict(layout=LAYOUT, grid=cfg.grid, cube_mm=float(cube_mm), margin=cfg.margin, joints=JOINTS, head=cfg.head,
                  dropout=cfg.dropout, intrinsics=dataclasses.asdict(intrinsics), ref_source=cfg.ref_source,
                  test_subject=int(cfg.test_subject), augment=aug, seed=int(cfg.seed), store=str(cfg.store),
                  train=train)
    return json.loads(json.dumps(config))  # plain JSON types, so .pt and .safetensors give the same dict


