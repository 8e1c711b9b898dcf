"""The ``fastv2c`` command line: one sub-command per job, each living in its own module.

Each command module defines ``add_arguments(parser)`` and ``run(args) -> int``; only the
chosen command's module is imported, so ``fastv2c --help`` stays fast.

Every command fails the same way: ``fastv2c CMD: error: ...`` on stderr and exit status 2, with
the command's own usage above the line when argparse rejects a flag or a value.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import errno
import importlib
import os
import sys
import warnings

from fastv2c.cli.flag_hints import in_flags
from fastv2c.workers import WorkerDied
from fastv2c.errors import Unavailable
from fastv2c.files import WRITE_ERRNOS, FolderLocked

DESCRIPTION = "fastv2c: 3D hand pose from one depth image; one sub-command per job"

#: name -> (module, one-line help)
COMMANDS = {
    "synth": ("fastv2c.cli.synth", "write a synthetic data set in MSRA's, NYU's, ICVL's or HANDS2017's layout"),
    "preprocess": ("fastv2c.cli.preprocess", "pack an MSRA, NYU, ICVL or HANDS2017 tree into a memory-mappable store"),
    "voxelize": ("fastv2c.cli.voxelize", "write a store's voxel grids to disk (compact or dense)"),
    "localize": ("fastv2c.cli.localize", "train LocalizationNet for one fold and store its reference points"),
    "train": ("fastv2c.cli.train", "train FastV2CNet on a store (leave-one-subject-out)"),
    "evaluate": ("fastv2c.cli.evaluate", "mean joint error, per-joint error and success-frame curves"),
    "score": ("fastv2c.cli.score", "score results files of the field's (u, v, d) format against ground truth"),
    "export-centers": ("fastv2c.cli.export_centers", "write a store's reference points as V2V-PoseNet center files"),
    "predict": ("fastv2c.cli.predict", "predict hand joints (mm) for depth files"),
    "export": ("fastv2c.cli.export", "export the network to ONNX"),
    "live": ("fastv2c.cli.live", "the pipeline on a live or recorded depth stream (RealSense, PNGs, synthetic)"),
    "check": ("fastv2c.cli.check", "verify a store's array files against the checksums in its manifest"),
    "demo": ("fastv2c.cli.demo", "the whole pipeline end to end on a small built-in default"),
}

#: What the commands' own code raises for bad input, a busy folder or a missing camera or display:
#: one line, exit status 2.
USER_ERRORS = (OSError, ValueError, TypeError, ImportError, FolderLocked, WorkerDied, Unavailable)


class HelpWithDefaults(argparse.HelpFormatter):
    """Help text that ends with ``(default: X)`` for every option whose default is a value.

    Left alone: help that already speaks of its default (in words or with ``%(default)s``), flags
    without a value, required options, and defaults of ``None`` (their help says what happens).
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text.lower() or action.default in (None, argparse.SUPPRESS) or action.required:
            return text
        if action.nargs == 0 or (not action.option_strings and action.nargs not in ("?", "*")):
            return text
        return f"{text} (default: %(default)s)"

    def _expand_help(self, action: argparse.Action) -> str:
        if isinstance(action.default, (list, tuple)):  # LO HI pairs read as typed: "0.7 1.1", not "(0.7, 1.1)"
            action = copy.copy(action)
            action.default = " ".join(str(v) for v in action.default)
        return super()._expand_help(action)


def _build(command: str | None) -> tuple[argparse.ArgumentParser, dict]:
    """The top-level parser and its sub-parsers by name (only ``command``'s options are added)."""
    from fastv2c import __version__

    # allow_abbrev=False: a prefix such as --over must not be taken for --overwrite (it replaces a user's run).
    parser = argparse.ArgumentParser(prog="fastv2c", description=DESCRIPTION, formatter_class=HelpWithDefaults,
                                     allow_abbrev=False)
    parser.add_argument("--version", action="version", version=f"fastv2c {__version__}",
                        help="print the package version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    parsers = {}
    for name, (module, help_text) in COMMANDS.items():
        parsers[name] = p = sub.add_parser(name, help=help_text, description=help_text,
                                           formatter_class=HelpWithDefaults, allow_abbrev=False)
        if name == command:
            importlib.import_module(module).add_arguments(p)
    return parser, parsers


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``fastv2c`` parser, with the options of ``command`` (the others' are not imported)."""
    return _build(command)[0]


def command_parser(command: str) -> argparse.ArgumentParser:
    """The parser of one sub-command, its options added (its ``prog`` is ``fastv2c COMMAND``)."""
    return _build(command)[1][command]


def command_options(command: str) -> set[str] | None:
    """Every option string of ``command`` (``--overwrite``, ...), or None for a name that is no command."""
    if command not in COMMANDS:
        return None
    return {option for action in command_parser(command)._actions for option in action.option_strings}


def check_device(device) -> None:
    """ValueError naming ``--device`` unless it is ``auto``, ``cpu`` or a CUDA device this machine has
    (torch would otherwise stop with an assertion deep inside the job)."""
    if device is None or str(device) in ("auto", "cpu"):
        return
    import torch

    try:
        dev = torch.device(str(device))
    except (RuntimeError, ValueError):
        dev = None
    if dev is not None and dev.type == "cpu":
        return
    if dev is None or dev.type != "cuda":
        raise ValueError(f"--device {device!r}: fastv2c runs on cpu, cuda or cuda:N")
    if not torch.cuda.is_available():
        why = "torch was built without CUDA" if torch.version.cuda is None else "no CUDA device is visible"
        raise ValueError(f"--device {device}: {why}; use --device cpu")
    if dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ValueError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s), "
                         f"cuda:0..cuda:{torch.cuda.device_count() - 1}")


@contextlib.contextmanager
def warnings_as_lines(command: str):
    """Show the warnings that fastv2c's own code issues as ``fastv2c COMMAND: warning: ...`` lines on
    stderr (other packages' warnings as Python shows them); ``warnings`` filters still decide which
    are shown (by default each once per place)."""
    package = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    shown = warnings.showwarning

    def show(message, category, filename, lineno, file=None, line=None):
        if os.path.abspath(filename).startswith(package + os.sep):
            print(f"fastv2c {command}: warning: {message}", file=sys.stderr if file is None else file)
        else:
            shown(message, category, filename, lineno, file, line)

    warnings.showwarning = show
    try:
        yield
    finally:
        warnings.showwarning = shown


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    if command is not None and command not in COMMANDS:
        build_parser().error(f"unknown command {command!r}; choose from {', '.join(COMMANDS)}")
    parser, parsers = _build(command)
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # the sub-command's usage, not the top level's: that is the parser the flag was meant for
        (parsers[args.command] if args.command else parser).error(f"unrecognized arguments: {' '.join(unknown)}")
    if args.command is None:
        parser.print_help()
        return 2
    try:
        check_device(getattr(args, "device", None))
        with warnings_as_lines(args.command):
            return int(importlib.import_module(COMMANDS[args.command][0]).run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except USER_ERRORS as exc:
        # Bad input, a locked folder, a killed worker, or a full, read-only or forbidden place: one
        # line naming the problem (and the file); FASTV2C_DEBUG=1 shows the traceback.
        if os.environ.get("FASTV2C_DEBUG"):
            raise
        if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:
            message = write_error(exc)
        else:  # the library names arguments; the command line names its flags
            message = in_flags(exc, args.command, command_options)
        print(f"fastv2c {args.command}: error: {message}", file=sys.stderr)
        return 2


#: What to do about each errno of fastv2c.files.WRITE_ERRNOS.
_WRITE_HINTS = {
    errno.ENOSPC: "the disk is full: free some space or write elsewhere",
    errno.EDQUOT: "the disk quota is used up: free some space or write elsewhere",
    errno.EFBIG: "the file is larger than this file system or the process's file size limit allows: write elsewhere",
    errno.EROFS: "the file system is mounted read-only: write elsewhere",
    errno.EACCES: "no permission: use another path or change the permissions",
    errno.EPERM: "not permitted: use another path or change the permissions",
}


def write_error(exc: OSError) -> str:
    """``PATH: STRERROR (ENAME); HINT`` for an OSError of :data:`fastv2c.files.WRITE_ERRNOS`."""
    where = str(exc.filename) if exc.filename is not None else "a write failed"
    name = errno.errorcode.get(exc.errno, str(exc.errno))
    return f"{where}: {exc.strerror or os.strerror(exc.errno)} ({name}); {_WRITE_HINTS[exc.errno]}"
