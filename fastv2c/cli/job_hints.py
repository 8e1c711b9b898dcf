"""The command-line words for a resumable job's refusals (:mod:`fastv2c.jobs`).

The library names the job's arguments and settings (``frames_per_sequence=8``, ``overwrite is
False``); a command wraps its job in :func:`with_job_hints`, which re-raises each refusal with the
flag to pass or the path to change, so the one-line error says what to do on the command line.
"""

from __future__ import annotations

import contextlib

from fastv2c.jobs import ArgumentRefused, NotAnOutput, OutputExists, SettingsMismatch, UnreadableSettings


def flag_of(name: str, flags: dict[str, str]) -> str | None:
    """The flag of setting ``name`` (``grid.margin``: its own entry, else that of ``grid``), or ``None``."""
    while name:
        if name in flags:
            return flags[name]
        name = name.rpartition(".")[0]
    return None


def resume_hint(exc: SettingsMismatch, flags: dict[str, str], restart: str) -> str:
    """``rerun with the same --a and --b to resume it, or RESTART`` for the settings that differ."""
    named = list(dict.fromkeys(f for f in (flag_of(n, flags) for n in exc.names) if f is not None))
    same = " and ".join(named) if named else "arguments"
    return f"rerun with the same {same} to resume it, or {restart.format(folder=exc.folder)}"


@contextlib.contextmanager
def with_job_hints(command: str, flags: dict[str, str], out: str, *, restart: str = "delete {folder} to start over",
                   resume: str = "resume"):
    """Re-raise the refusals of ``command``'s job with their command-line hints.

    ``flags``: setting or argument name -> its flag (or positional name); ``out``: the positional
    name of the output folder (``STORE``); ``restart``: what to do instead of resuming (``{folder}``:
    the folder of the earlier run); ``resume``: the verb after "rerun the same COMMAND to".
    """
    from fastv2c.workers import WorkerDied

    try:
        yield
    except SettingsMismatch as exc:
        raise ValueError(f"{exc}; {resume_hint(exc, flags, restart)}") from None
    except OutputExists as exc:
        raise FileExistsError(f"{exc.noun} {exc.path} already exists; pass --overwrite to replace it") from None
    except NotAnOutput as exc:
        raise FileExistsError(f"{exc}; remove it or pick another {out} path") from None
    except UnreadableSettings as exc:
        raise ValueError(f"{exc}; remove it or use another {out}") from None
    except ArgumentRefused as exc:
        flag = flag_of(exc.argument, flags)
        if flag is None:
            raise
        raise ValueError(exc.worded(flag)) from None
    except WorkerDied as exc:
        raise WorkerDied(f"{exc}; rerun the same {command} to {resume}") from None
