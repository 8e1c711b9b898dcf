"""What one training run depends on: :class:`TrainConfig`, the ``--fast`` profile and the autocast policy.

Saved in every checkpoint (:func:`model_config`), so a run can be resumed, evaluated and reproduced.
:func:`resume_changes` compares a checkpoint's config with a resumed run's, field by field:
:data:`RESUME_FREE` fields may change, :data:`RESUME_FIXED` ones never, any other change must be
accepted by name (``allow_change``, ``--allow-change``) and is then recorded in the config.
"""

from __future__ import annotations

import dataclasses
import json
import math
import warnings
from dataclasses import dataclass

import torch

from fastv2c.checks import check_threads
from fastv2c.datasets import MSRA, DatasetInfo
from fastv2c.errors import Hint, with_hints
from fastv2c.nn.model import HEADS, LAYOUT
from fastv2c.spec import GRID, MARGIN, PAPER_AUGMENTATION, AugmentRanges, Geometry

PAPER_LR = 3e-4
PAPER_BATCH = 4
AMP_MODES = ("none", "bf16", "fp16")
VOXELIZE_MODES = ("loader", "compact", "step")
GATHER_TILES = ("listed", "fixed")
#: ``torch.compile`` modes a run may ask for: inductor's own (``"default"``), or the same kernels with the
#: forward and backward replayed from CUDA graphs (``"reduce-overhead"``: the host launches one graph
#: a pass instead of each kernel; on a CPU it is the default mode).
COMPILE_MODES = ("default", "reduce-overhead")


@dataclass
class TrainConfig:
    """Everything one training run depends on (saved in the checkpoint).

    ``voxelize``: ``"loader"`` builds dense grids in the data loader on the CPU (the C++ back end);
    ``"compact"`` has the loader list each grid's occupied voxels (the C++ back end) and the step set
    them in a zeroed grid on the device (the same grids, a few MB less a batch to carry);
    ``"step"`` ships compact depth crops and voxelizes on the training device inside the step
    (Warp on CUDA, the C++ or NumPy back end on the CPU). ``max_steps`` stops the run after that
    many optimizer steps in total (the schedule still spans the full epochs).
    """

    store: str
    test_subject: int
    out: str = "runs/train"
    grid: int = GRID
    margin: int = MARGIN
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
    compile_mode: str = "default"       # its mode, one of COMPILE_MODES
    gather_block: bool = False          # first block on the tiles near the hand only (gather_first_block; same function)
    gather_tiles: str = "listed"        # "listed" (each batch's own count, a host sync, not compiled) or "fixed" (a
                                        # capacity sized from the batches: one small sync a step, compiled with the model)
    gather_first: str = "conv"          # the gather block's first conv: "conv" (F.conv3d) or "matmul" (same function)
    gather_front: bool = False          # the first residual block on its tiles too (gather_front_block; same function)
    voxelize: str = "loader"
    num_workers: int = 0
    pin_memory: bool = False
    checkpoint_every: int = 1000
    log_every: int = 20
    eval_frames: int = 256              # held-out frames evaluated (mm error) at each epoch end; 0 = none
    max_steps: int | None = None
    resume: bool = False
    allow_change: tuple = ()           # fields --resume may change (recorded); see resume_changes
    threads: int | None = None         # torch CPU threads (None: torch's default); the weights depend on it
    verify: bool = True                 # check the store's arrays against their checksums before training
    progress: bool = True
    profile: str = "paper"

    def __post_init__(self):
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if self.amp not in AMP_MODES:
            raise ValueError(f"amp must be one of {AMP_MODES}, got {self.amp!r}")
        if self.voxelize not in VOXELIZE_MODES:
            raise ValueError(f"voxelize must be one of {VOXELIZE_MODES}, got {self.voxelize!r}")
        if self.gather_tiles not in GATHER_TILES:
            raise ValueError(f"gather_tiles must be one of {GATHER_TILES}, got {self.gather_tiles!r}")
        if self.compile_mode not in COMPILE_MODES:
            raise ValueError(f"compile_mode must be one of {COMPILE_MODES}, got {self.compile_mode!r}")
        if self.compile_mode != "default" and not self.compile:
            raise ValueError(f"compile_mode={self.compile_mode!r} is torch.compile's: train with compile=True too")
        # GatherStem.FIRST: how the gather block computes its first convolution on the tiles (F.conv3d,
        # or one matmul of the 27-voxel patches). Imported here: the module brings torch.compile's machinery.
        from fastv2c.nn.gather import GatherStem

        if self.gather_first not in GatherStem.FIRST:
            raise ValueError(f"gather_first must be one of {GatherStem.FIRST}, got {self.gather_first!r}")
        if self.gather_first == "matmul" and not self.gather_block:
            raise ValueError("gather_first='matmul' is the gather block's: train with gather_block=True too, or "
                             "pass gather_first='conv' (fast_profile() on a GPU sets 'matmul' with its gather block)")
        if self.gather_tiles == "fixed" and not self.gather_block:
            raise ValueError("gather_tiles='fixed' is the gather block's: train with gather_block=True too, or "
                             "pass gather_tiles='listed' (fast_profile() on a GPU sets 'fixed' with its gather block)")
        if self.gather_front and not self.gather_block:
            raise ValueError("gather_front=True reads the gather block's tiles: train with gather_block=True too")
        if self.gather_front and self.grid < 16:
            raise ValueError(f"gather_front=True needs a grid of at least 16, got {self.grid}")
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
        if self.threads is not None:
            check_threads(self.threads)  # the one rule of every back end: 1 .. MAX_THREADS
        self.allow_change = check_allow_change(self.allow_change)


def fast_profile(world_size: int = 1, batch_size: int | None = None, *, device: str = "auto",
                 grid: int = GRID) -> dict:
    """``--fast``: the GPU profile's settings, as :class:`TrainConfig` keyword arguments.

    Batch 64 a rank by default with the LR scaled by sqrt(global batch / 4) from the paper's
    recipe, warm-up + cosine decay, bf16 autocast, channels_last_3d, voxelization in the step, dense
    dropout 0, ``torch.compile`` on a GPU only (on the CPU it mostly costs start-up) and the gather
    block at the paper's grid side (:data:`fastv2c.spec.GRID`) and above (on small grids the hand fills too much of the grid for gathering
    to pay), on a GPU on a fixed tile capacity (compiled with the network) with its first convolution
    as a matmul. The measured reasons for each choice are in docs/benchmarks.md.
    """
    batch = 64 if batch_size is None else int(batch_size)
    on_cuda = str(device).startswith("cuda") or (device == "auto" and torch.cuda.is_available())
    return dict(batch_size=batch, lr=PAPER_LR * math.sqrt(batch * world_size / PAPER_BATCH), schedule="cosine",
                warmup_steps=200, amp="bf16", channels_last=True, voxelize="step", num_workers=4, pin_memory=True,
                dropout=0.0, compile=on_cuda, gather_block=grid >= GRID,
                gather_tiles="fixed" if on_cuda and grid >= GRID else "listed",
                gather_first="matmul" if on_cuda and grid >= GRID else "conv", profile="fast")


def amp_dtype(amp: str, device: torch.device, grid: int | None = None) -> torch.dtype | None:
    """The autocast dtype of ``amp`` on ``device`` for FastV2CNet at ``grid`` (``None``: float32).

    CUDA: bf16 or fp16. CPU: bf16 where the CPU has bf16 instructions (AVX512-BF16/AMX; measured
    speed-ups in docs/benchmarks.md) and the grid is at least :data:`MIN_CPU_BF16_GRID`; elsewhere, and
    fp16 on a CPU, float32, with a warning once a process.
    """
    if amp == "none":
        return None
    if device.type == "cuda":
        return {"bf16": torch.bfloat16, "fp16": torch.float16}[amp]
    from fastv2c.runtime.predictor import cpu_has_bf16
    small = grid is not None and grid < MIN_CPU_BF16_GRID
    if amp == "bf16" and device.type == "cpu" and cpu_has_bf16() and not small:
        return torch.bfloat16
    if amp != "bf16":
        why = f"{amp} autocast is for CUDA"
    elif device.type != "cpu":
        why = f"no autocast on {device.type}"
    elif small and cpu_has_bf16():
        why = (f"grid {grid} < {MIN_CPU_BF16_GRID}: torch's CPU bf16 convolution gives NaN weight gradients on "
               "the 2 x 2 x 2 maps of such grids")
    else:
        why = "this CPU has no bf16 instructions"
    if (amp, device.type, why) not in _AMP_NOTED:
        _AMP_NOTED.add((amp, device.type, why))
        warnings.warn(f"amp={amp!r} on {device}: float32 instead ({why})", stacklevel=2)
    return None


#: The smallest grid trained in bf16 on a CPU: at grids 8 and 16 the trunk's 3 x 3 x 3 convolutions run on
#: 2 x 2 x 2 maps, where torch's CPU bf16 weight gradient (oneDNN) can read memory it never wrote and
#: give NaN (tests/test_train.py shows it on a CPU with bf16 instructions).
MIN_CPU_BF16_GRID = 24

_AMP_NOTED: set = set()  # (amp, device type, reason) already reported by amp_dtype


def model_config(cfg: TrainConfig, geometry: Geometry, dataset: DatasetInfo = MSRA) -> dict:
    """The JSON config stored with the weights (what :func:`fastv2c.nn.weights.load_model` returns).

    It names the data set and its joints, so a checkpoint says which joints it predicts, in what order,
    and holds the run's geometry (:meth:`fastv2c.spec.Geometry.to_config`): ``geometry``'s camera and cube
    at ``cfg``'s grid side and margin.
    """
    aug = None if cfg.augment is None else dataclasses.asdict(cfg.augment)
    train = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("augment", "store", "out")}
    geo = geometry.with_grid(cfg.grid, cfg.margin).to_config()
    config = dict(layout=LAYOUT, grid=geo["grid"], cube_mm=geo["cube_mm"], margin=geo["margin"], joints=dataset.joints,
                  head=cfg.head, dropout=cfg.dropout, intrinsics=geo["intrinsics"], ref_source=cfg.ref_source,
                  test_subject=int(cfg.test_subject), augment=aug, seed=int(cfg.seed), store=str(cfg.store),
                  train=train, dataset=dataset.name, joint_names=list(dataset.joint_names))
    return json.loads(json.dumps(config))  # plain JSON types, so .pt and .safetensors give the same dict




# ---- what a resume may change -------------------------------------------------------------------

#: Fields that change only speed, logging, bookkeeping or the machine a run is on: a resume takes a
#: new value without a word. (``device``: a run moved to another machine is the same run, rounded by
#: that machine; its autocast dtype is still checked. ``threads`` is not free: torch's CPU reductions
#: round by the thread count, so ``threads=1`` and ``threads=2`` give other weights (64 of 99
#: tensors differed after 4 steps, by up to 1.4e-7); a change must be accepted by name. ``max_steps``
#: only says where to stop; ``eval_frames`` only what is reported; ``verify`` only whether the store
#: is checked first; ``store`` is a path, and a moved store is the same store: its identity (the
#: checksums of the arrays read) is recorded in the checkpoint and compared on resume; ``compile_mode``
#: replays the same kernels from CUDA graphs.)
RESUME_FREE = frozenset({"num_workers", "pin_memory", "progress", "log_every", "checkpoint_every", "device",
                         "compile_mode", "eval_frames", "max_steps", "resume", "allow_change", "profile", "store",
                         "out", "verify"})
#: Fields that make a run the run it is (network shape, held-out fold, initialisation, the store's
#: geometry): never changed on resume, ``allow_change`` or not. A different value is a new run.
RESUME_FIXED = frozenset({"grid", "head", "margin", "test_subject", "seed", "cube_mm", "intrinsics"})
#: Config keys compared on resume that live at the config's top level, not in its ``train`` dict.
_TOP_LEVEL = ("augment", "cube_mm", "intrinsics")
#: ``allow_change`` names that spell a field as the command line does (``refs`` is ``ref_source``).
_ALIASES = {"refs": "ref_source", "workers": "num_workers", "scale_range": "augment", "rotation_deg": "augment",
            "translation_vox": "augment", "no_augment": "augment"}
#: The words of a resume refusal that stand for the checkpoint's values of the refused fields (the
#: command line puts the flags that ask for them in their place).
SAME_VALUES = "the checkpoint's values"
#: How a refusal says to start over rather than resume (the command line names its flag).
NEW_RUN = "train a new run in another out folder"


@dataclass(frozen=True)
class ConfigChange:
    """One field a resumed run asks to change: its checkpoint value ``was``, the asked value ``now``.

    ``kind``: ``"fixed"`` (never allowed), ``"length"`` (``epochs`` under a constant schedule: the steps
    taken are those of a run of the new length, so it is accepted and recorded) or ``"alters"``.
    """

    field: str
    was: object
    now: object
    kind: str

    def record(self, step: int) -> dict:
        """The JSON record kept in the config's ``"changes"`` list and the metrics log."""
        return {"step": int(step), "field": self.field, "was": self.was, "now": self.now}


class ResumeMismatch(ValueError):
    """A resumed run asked for a run other than the checkpoint's: ``checkpoint`` is its path,
    ``changes`` the refused :class:`ConfigChange` list, ``profile_was`` the checkpoint's profile."""

    def __init__(self, checkpoint, changes: list, profile_was: str | None = None):
        self.checkpoint, self.changes, self.profile_was = checkpoint, list(changes), profile_was
        super().__init__(_mismatch_message(checkpoint, self.changes, profile_was))
        with_hints(self, *_mismatch_hints(self.changes, profile_was))


def check_allow_change(names) -> tuple:
    """``allow_change`` as a tuple of field names; unknown names and :data:`RESUME_FIXED` fields refused."""
    if isinstance(names, str):
        names = [n for n in names.split(",") if n.strip()]
    known = {f.name for f in dataclasses.fields(TrainConfig)}
    out = []
    for raw in names:
        name = str(raw).strip().lstrip("-").replace("-", "_")
        name = _ALIASES.get(name, name)
        if name in RESUME_FIXED:
            raise ValueError(f"allow_change: {name} cannot change on resume (it makes the run what it is); "
                             f"{NEW_RUN} instead")
        if name not in known:
            raise ValueError(f"allow_change: unknown field {raw!r}; choose from "
                             f"{sorted(known - RESUME_FREE - RESUME_FIXED)}")
        if name not in out:
            out.append(name)
    return tuple(out)


def run_settings(config: dict) -> dict:
    """What of a model config (:func:`model_config`) a resume compares: every field outside
    :data:`RESUME_FREE`; a field a checkpoint predates reads as its :class:`TrainConfig` default."""
    defaults = {f.name: f.default for f in dataclasses.fields(TrainConfig) if f.default is not dataclasses.MISSING}
    defaults["augment"] = dataclasses.asdict(PAPER_AUGMENTATION)
    settings = {k: v for k, v in defaults.items() if k not in RESUME_FREE}
    settings.update({k: v for k, v in config.get("train", {}).items() if k not in RESUME_FREE})
    settings.update({k: config[k] for k in _TOP_LEVEL if k in config})
    return json.loads(json.dumps(settings))  # tuples -> lists, as a saved config has them


def resume_changes(saved: dict, now: dict) -> list:
    """The :class:`ConfigChange` of every compared field where the config ``now`` differs from ``saved``."""
    was, asked = run_settings(saved), run_settings(now)
    constant = was.get("schedule") == asked.get("schedule") == "constant"
    changes = []
    for name in sorted(set(was) | set(asked)):
        if was.get(name) == asked.get(name):
            continue
        kind = "fixed" if name in RESUME_FIXED else ("length" if name == "epochs" and constant else "alters")
        changes.append(ConfigChange(name, was.get(name), asked.get(name), kind))
    return changes


def _mismatch_hints(changes: list, profile_was: str | None) -> list:
    """The arguments a resume refusal names: the ``allow_change`` that accepts the changes, the profile."""
    hints = [] if any(c.kind == "fixed" for c in changes) else [Hint(allow_change=",".join(c.field for c in changes))]
    return hints + ([Hint(profile=profile_was)] if profile_was == "fast" else [])


def _mismatch_message(checkpoint, changes: list, profile_was: str | None) -> str:
    """One paragraph: what differs, that the checkpoint's values continue the run, how to accept the change."""
    was = ", ".join(f"{c.field}={c.was!r}" for c in changes)
    now = ", ".join(f"{c.field}={c.now!r}" for c in changes)
    text = f"resume: checkpoint {checkpoint} was trained with {was}; this run asks for {now}. "
    fixed = [c.field for c in changes if c.kind == "fixed"]
    hints = _mismatch_hints(changes, profile_was)
    if fixed:
        verb = "makes" if len(fixed) == 1 else "make"
        text += f"{', '.join(fixed)} {verb} the run what it is: pass {SAME_VALUES} to continue it, or {NEW_RUN}"
    else:
        text += (f"Pass {SAME_VALUES} to continue it exactly, or {hints[0]} to accept the change "
                 "(recorded in the checkpoint's config and metrics.jsonl)")
    if profile_was == "fast":
        text += f"; the checkpoint's run used {hints[-1]}"
    return text + "."
