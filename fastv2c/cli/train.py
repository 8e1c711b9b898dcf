"""``fastv2c train STORE --test-subject K``: the command line of :mod:`fastv2c.train`."""

from __future__ import annotations
import argparse
import os
import sys
from fastv2c.nn.model import HEADS
from fastv2c.spec import GRID, PAPER_AUGMENTATION, AugmentRanges

from fastv2c.cli.flag_hints import in_flags
from fastv2c.cli.progress import add_progress_flag
from fastv2c.cli.store_flags import add_no_verify_flag, unverifiable_hint
from fastv2c.nn.gather import GatherStem
from fastv2c.store import StoreUnverifiable
from fastv2c.train.config import (AMP_MODES, COMPILE_MODES, GATHER_TILES, NEW_RUN, RESUME_FIXED,
                                  RESUME_FREE, SAME_VALUES, VOXELIZE_MODES, ResumeMismatch, TrainConfig, fast_profile)
from fastv2c.train.trainer import RunFolderInUse, RunFolderNotEmpty, TrainingInterrupted, train


def add_arguments(parser) -> None:
    """``fastv2c train``'s flags, in the order --help lists them."""
    _add_fold_and_network(parser)
    _add_recipe(parser)
    _add_speed(parser)
    _add_data(parser)
    _add_run_control(parser)


def _add_fold_and_network(parser) -> None:
    """The store, the held-out fold, the run folder and the network's shape."""
    parser.add_argument("store", help="preprocessed store (from `fastv2c preprocess`)")
    parser.add_argument("--test-subject", type=int, required=True, help="held-out group: MSRA subject 0..8; 1 (the test set) for NYU, ICVL, HANDS2017")
    parser.add_argument("--out", default=None, help="output folder (default: runs/fold<K>)")
    parser.add_argument("--fast", action="store_true",
                        help="GPU profile: batch 64, sqrt-scaled LR with warm-up + cosine, bf16, channels_last_3d, "
                             "voxelization on the GPU in the step, dropout 0, the gather block; on a GPU also "
                             "torch.compile")
    parser.add_argument("--grid", type=int, default=GRID, help=f"grid side G, a multiple of 8 (default {GRID})")
    parser.add_argument("--head", choices=HEADS, default="dense", help="dense (the paper's) or integral (soft-argmax)")
    parser.add_argument("--dropout", type=float, default=None,
                        help="dropout of the dense head (default: the paper's 0.5; 0 with --fast)")


def _add_recipe(parser) -> None:
    """The optimisation: epochs, batch size, learning rate and its schedule."""
    parser.add_argument("--epochs", type=int, default=3, help="passes over the training frames")
    parser.add_argument("--batch-size", type=int, default=None,
                        help="frames per process per step (default: the paper's 4; 64 with --fast)")
    parser.add_argument("--lr", type=float, default=None,
                        help="Adam learning rate (default: the paper's 3e-4; with --fast 3e-4 x sqrt(global batch / 4))")
    parser.add_argument("--schedule", choices=("constant", "cosine"), default=None,
                        help="learning rate over the run: constant, or linear warm-up then cosine decay to 0 "
                             "(default: constant; cosine with --fast)")
    parser.add_argument("--warmup-steps", type=int, default=None,
                        help="steps of linear warm-up of the cosine schedule (default: 0; 200 with --fast)")


def _add_speed(parser) -> None:
    """Settings of speed (precision, memory layout, the gather block, compile, where voxels are made)."""
    parser.add_argument("--amp", choices=AMP_MODES, default=None,
                        help="autocast: bf16/fp16 on CUDA, bf16 on CPUs with bf16 instructions (AMX/AVX512-BF16) "
                             "(default: none, float32; bf16 with --fast)")
    parser.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=None,
                        help="the channels_last_3d memory layout (default: off; on with --fast)")
    parser.add_argument("--gather-block", action=argparse.BooleanOptionalAction, default=None,
                        help="compute the first block (convs, BatchNorms, pool) only on the tiles near the hand "
                             f"(same function and weights) (default: off; on with --fast at grids of {GRID} and above)")
    parser.add_argument("--gather-tiles", choices=GATHER_TILES, default=None,
                        help="the gather block's tiles: listed (each batch's own count; the block runs outside "
                             "torch.compile) or fixed (a capacity sized from the batches, compiled with the "
                             "network) (default: listed; fixed with --fast on a GPU)")
    parser.add_argument("--gather-first", choices=GatherStem.FIRST, default=None,
                        help="the gather block's first convolution on the tiles: conv (F.conv3d) or matmul (the "
                             "voxels' 27-tap patches times one matrix; the same function) (default: conv; matmul "
                             "with --fast on a GPU)")
    parser.add_argument("--gather-front", action=argparse.BooleanOptionalAction, default=None,
                        help="with --gather-block, also compute the first residual block and its pool only on the "
                             "tiles the hand changes (same function and weights) (default: off)")
    parser.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                        help="torch.compile the network (fuses the BatchNorm/ReLU passes; the first steps compile) "
                             "(default: off; on with --fast on a GPU)")
    parser.add_argument("--compile-mode", choices=COMPILE_MODES, default=None,
                        help="torch.compile's mode: default, or reduce-overhead (the same kernels, the forward "
                             "and backward replayed from CUDA graphs; for a host slower than its GPU) "
                             "(default: default)")
    parser.add_argument("--voxelize", choices=VOXELIZE_MODES, default=None,
                        help="loader: dense grids built on the CPU; compact: their occupied voxels listed on the "
                             "CPU, set in a grid on the device; step: compact crops voxelized on the device "
                             "(default: loader; step with --fast)")
    parser.add_argument("--workers", type=int, default=None,
                        help="data loader worker processes (default: 0, loading in the training process; 4 with --fast)")


def _add_data(parser) -> None:
    """The seed, the augmentation's ranges and the reference points."""
    parser.add_argument("--seed", type=int, default=0, help="seed of the initialisation, frame order and augmentation")
    parser.add_argument("--no-augment", action="store_true", help="train without augmentation")
    parser.add_argument("--scale-range", type=float, nargs=2, default=PAPER_AUGMENTATION.scale, metavar=("LO", "HI"),
                        help="augmentation: range of the scale factor (the paper's)")
    parser.add_argument("--rotation-deg", type=float, nargs=2, default=PAPER_AUGMENTATION.rotation_deg,
                        metavar=("LO", "HI"), help="augmentation: range of the in-plane rotation, degrees (the paper's)")
    parser.add_argument("--translation-vox", type=float, nargs=2, default=PAPER_AUGMENTATION.translation_vox,
                        metavar=("LO", "HI"), help="augmentation: range of the shift per axis, voxels (the paper's)")
    parser.add_argument("--refs", default="com", help="reference-point source in the store (default: com)")


def _add_run_control(parser) -> None:
    """The device, checkpoints and logs, where to stop, resuming or replacing a run, threads, verify, progress."""
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N")
    parser.add_argument("--checkpoint-every", type=int, default=1000, help="steps between checkpoints")
    parser.add_argument("--log-every", type=int, default=20, help="steps between log records")
    parser.add_argument("--eval-frames", type=int, default=256, help="held-out frames evaluated at each epoch end (0: none)")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="stop after this many steps in total (default: no limit, the full --epochs)")
    parser.add_argument("--resume", action="store_true",
                        help="continue from OUT/checkpoint.pt exactly; a setting that would alter the run is refused "
                             "(the error names the flags that continue it) unless --allow-change names it")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the run OUT holds, whole (without it, or --resume, such a folder is refused); "
                             "the old run is moved aside and deleted once the new one writes its first checkpoint")
    parser.add_argument("--allow-change", default="", metavar="FIELDS",
                        help="with --resume: accept these changed settings, comma-separated (e.g. lr,batch_size); "
                             "recorded in the checkpoint's config and metrics.jsonl. Free to change without it: "
                             f"{', '.join(sorted(RESUME_FREE - {'resume', 'allow_change', 'profile'}))}, and "
                             "--epochs under a constant schedule (the run's length; recorded); never: "
                             f"{', '.join(sorted(RESUME_FIXED))} (default: none)")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's own choice; the weights depend on it, so "
                             "--resume keeps it unless --allow-change threads)")
    add_no_verify_flag(parser)
    add_progress_flag(parser)


def config_from_args(args) -> TrainConfig:
    """The :class:`TrainConfig` the command line asks for: ``--fast``'s profile, then every flag given."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    chosen = {"batch_size": args.batch_size, "lr": args.lr, "schedule": args.schedule, "warmup_steps": args.warmup_steps,
              "amp": args.amp, "channels_last": args.channels_last, "voxelize": args.voxelize,
              "num_workers": args.workers, "dropout": args.dropout, "compile": args.compile,
              "compile_mode": args.compile_mode,
              "gather_block": args.gather_block, "gather_tiles": args.gather_tiles, "gather_first": args.gather_first,
              "gather_front": args.gather_front}
    settings = fast_profile(world, args.batch_size, device=args.device, grid=args.grid) if args.fast else {}
    settings.update({k: v for k, v in chosen.items() if v is not None})
    for name in ("gather_tiles", "gather_first"):  # the profile's block choices go with its gather block
        if not settings.get("gather_block") and getattr(args, name) is None:
            settings.pop(name, None)
    augment = None if args.no_augment else AugmentRanges(scale=tuple(args.scale_range),
                                                          rotation_deg=tuple(args.rotation_deg),
                                                          translation_vox=tuple(args.translation_vox))
    return TrainConfig(store=args.store, test_subject=args.test_subject,
                       out=args.out or f"runs/fold{args.test_subject}", grid=args.grid, head=args.head,
                       epochs=args.epochs, seed=args.seed, augment=augment, ref_source=args.refs, device=args.device,
                       checkpoint_every=args.checkpoint_every, log_every=args.log_every, eval_frames=args.eval_frames,
                       max_steps=args.max_steps, resume=args.resume, allow_change=args.allow_change,
                       threads=args.threads, verify=not args.no_verify, progress=not args.no_progress, **settings)


#: Flags whose name is not the field's (``--batch-size`` is ``batch_size``).
_FLAGS = {"ref_source": "--refs", "num_workers": "--workers"}
#: The flags of the augmentation's ranges, by :class:`~fastv2c.spec.AugmentRanges` field.
_AUGMENT_FLAGS = (("scale", "--scale-range"), ("rotation_deg", "--rotation-deg"),
                  ("translation_vox", "--translation-vox"))


def flag_for(name: str, value) -> str:
    """The flag that asks for ``value`` of :class:`TrainConfig` field ``name`` (``--batch-size 4``,
    ``--no-compile``)."""
    if name == "augment":
        if value is None:
            return "--no-augment"
        return " ".join(f"{flag} {value[key][0]!r} {value[key][1]!r}" for key, flag in _AUGMENT_FLAGS)
    if name in ("margin", "cube_mm", "intrinsics"):
        return f"{name}={value!r} (set by the store or the library, not a flag)"
    flag = _FLAGS.get(name, "--" + name.replace("_", "-"))
    if isinstance(value, bool):
        return flag if value else "--no-" + flag[2:]
    return f"{flag} {value!r}" if isinstance(value, float) else f"{flag} {value}"


def error_text(exc: BaseException) -> str:
    """A library error of training in ``fastv2c train``'s flags: the hints it records, the flags that
    continue a refused resume (``--batch-size 4``), ``--resume``, ``--fast`` and ``--out``."""
    from fastv2c.cli import command_options

    text = in_flags(exc, "train", command_options)
    if isinstance(exc, ResumeMismatch):
        text = text.replace(SAME_VALUES, " ".join(flag_for(c.field, c.was) for c in exc.changes))
        text = text.replace("profile='fast'", "--fast")
    if text.startswith("resume: "):
        text = "--resume: " + text[len("resume: "):]
    return text.replace(NEW_RUN, NEW_RUN.replace("another out folder", "another --out"))


def summary_line(result, cfg: TrainConfig) -> str:
    """What the run did, in one line: the steps trained now and the last loss, or that it had finished."""
    if result.finished:
        flag = "--max-steps" if cfg.max_steps and result.steps >= cfg.max_steps else "--epochs"
        return f"already finished at step {result.steps} (epoch {result.epoch}); nothing to do (a larger {flag} continues it)"
    resumed = f" (resumed at step {result.start_step})" if result.start_step else ""
    done = result.steps - result.start_step
    last = f", last loss {result.losses[-1][1]:.5g}" if result.losses else ""
    return f"trained {done} steps to step {result.steps}{resumed} ({result.parameters:,} parameters){last}"


def run(args) -> int:
    try:
        cfg = config_from_args(args)
        if cfg.resume and args.overwrite:
            raise ValueError("--resume continues the run in --out, --overwrite replaces it: pass one of them")
        result = train(cfg, overwrite=args.overwrite)
    except RunFolderInUse as exc:
        print(f"fastv2c train: error: --out {exc.out} holds a run ({', '.join(exc.found)}); pass --resume to "
              "continue it, --overwrite to replace it, or another --out", file=sys.stderr)
        return 2
    except RunFolderNotEmpty as exc:
        print(f"fastv2c train: error: --out {exc.out} holds files that are not a training run's ({exc.shown}); "
              "train into a new or empty --out", file=sys.stderr)
        return 2
    except TrainingInterrupted as exc:
        print(f"fastv2c train: interrupted at step {exc.step}; rerun with --resume to continue exactly",
              file=sys.stderr)
        print(f"checkpoint: {exc.checkpoint}\nweights:    {exc.weights}")
        return 130
    except (FileNotFoundError, ValueError, TypeError) as exc:
        message = unverifiable_hint(exc) if isinstance(exc, StoreUnverifiable) else error_text(exc)
        print(f"fastv2c train: error: {message}", file=sys.stderr)
        return 2
    if int(os.environ.get("RANK", "0")) == 0:
        print(summary_line(result, cfg), file=sys.stderr)
        for epoch, mm in result.eval_mm:
            print(f"  held-out mean joint error after epoch {epoch}: {mm:.2f} mm", file=sys.stderr)
        print(f"checkpoint: {result.checkpoint}\nweights:    {result.weights}\nlog:        {result.out / 'metrics.jsonl'}")
    return 0
