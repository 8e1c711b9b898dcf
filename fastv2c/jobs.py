"""The resumable job: the steps every long fastv2c job that writes a folder takes, written once.

A job (``preprocess``, ``voxelize``, ``synth``, ``evaluate --all-folds``) holds an exclusive lock
on its output folder from start to end, records its settings before its first chunk, writes its
work in chunks that are each complete or absent, and, killed at any point, is resumed by the same
call. :class:`ResumableJob` is that skeleton::

    with ResumableJob(out, what="voxelize", noun="voxel output", is_output=..., overwrite=False) as job:
        ...                       # checks that need the lock: a refusal here leaves nothing behind
        job.start(settings)       # create or resume: a resumed run of other settings is refused by name
        for name in todo:
            with chunk_folder(job.chunk_path(name)) as tmp:
                ...               # fill tmp; renamed to the chunk once complete
        ...                       # the job's manifest, written last
        return job.finish()       # the finished folder renamed into place

Two kinds of job:

* **staged** (default): built in ``OUT.partial`` beside ``OUT`` and renamed to ``OUT`` at the end;
  an existing ``OUT`` is replaced only with ``overwrite`` and only once the new one is complete
  (:func:`fastv2c.files.replace_folder`), so a refused or stopped run leaves it as it was.
* **in place** (``staged=False``): the job fills ``OUT`` itself (a synthetic tree, a folder of fold
  results) and its settings file stays there.

A refusal, anything raised before :meth:`ResumableJob.start` has recorded the settings, leaves
nothing behind: no folder, no settings file and no lock file that this run made; so does a new run
that fails before it has written any work. A run stopped later keeps what it finished for the next
one to resume, and a resumed run of other settings is refused with :class:`SettingsMismatch`, which
names each setting that differs in the library's words (a command maps them to its flags).
"""

from __future__ import annotations

import json
import numbers
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

from fastv2c.checks import usable_cores
from fastv2c.files import check_writable, folder_lock, lock_file_for, replace_folder, write_json_atomic

#: The settings file of a job (in ``OUT.partial`` for a staged job).
JOB_FILE = "job.json"
#: The folder of a staged job's chunks, inside ``OUT.partial``.
CHUNKS = "chunks"
#: How a chunk's temp folder is named beside the chunk: ``.<name>.partial-<pid>.tmp``.
_TEMP_INFIX = ".partial-"


class OutputExists(FileExistsError):
    """The output folder is there already, complete, and ``overwrite`` is False (``path``, ``noun``)."""

    def __init__(self, path: Path, noun: str):
        self.path, self.noun = Path(path), noun
        super().__init__(f"{noun} {path} already exists (overwrite=True replaces it)")


class NotAnOutput(FileExistsError):
    """The output path holds something that is not this job's output, which no run replaces."""

    def __init__(self, path: Path, noun: str, marker: str):
        self.path, self.noun = Path(path), noun
        super().__init__(f"{path} exists and is not a {noun} (no {marker}); overwrite replaces only a {noun}")


class SettingsMismatch(ValueError):
    """A run to resume was made with other settings than this one.

    ``folder``: where that run is; ``differences``: ``(name, theirs, ours)`` for each setting that
    differs (nested settings named with dots, ``grid.grid``); the message names each of them.
    """

    def __init__(self, folder: Path, differences: list[tuple[str, object, object]], holding: str):
        self.folder, self.differences = Path(folder), differences
        theirs = ", ".join(f"{name}={_shown(have)}" for name, have, _ in differences)
        ours = ", ".join(f"{name}={_shown(want)}" for name, _, want in differences)
        super().__init__(f"{folder} holds {holding}: it used {theirs}; this one {ours}")

    @property
    def names(self) -> list[str]:
        """The names of the settings that differ."""
        return [name for name, _, _ in self.differences]


class UnreadableSettings(ValueError):
    """A job's settings file exists but cannot be read as JSON (``path``)."""

    def __init__(self, path: Path, reason: str):
        self.path = Path(path)
        super().__init__(f"{path}: unreadable settings file ({reason})")


class ArgumentRefused(ValueError):
    """A job's argument refused: the message is ``"<argument> <reason>"``.

    A front end with its own name for the argument (a command-line flag) words it with
    :meth:`worded`, so the reason is written once, in the library.
    """

    def __init__(self, argument: str, reason: str):
        self.argument, self.reason = argument, reason
        super().__init__(f"{argument} {reason}")

    def worded(self, name: str) -> str:
        """The message with ``name`` in the argument's place."""
        return f"{name} {self.reason}"


_UNSET = object()


def _shown(value) -> str:
    return "unset" if value is _UNSET else repr(value)


def _flat(settings: dict, prefix: str = "") -> dict:
    """Nested dicts flattened to dotted names (``{"grid": {"grid": 88}}`` -> ``{"grid.grid": 88}``)."""
    out = {}
    for key, value in settings.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out.update(_flat(value, f"{name}."))
        else:
            out[name] = value
    return out


def named_diff(have, want) -> list[tuple[str, object, object]]:
    """``(name, have, want)`` for each setting that differs between two settings dicts, in ``want``'s
    order (then ``have``'s extra names); a setting one side lacks shows as ``unset``."""
    if not isinstance(have, dict):
        return [("settings", have, want)]
    a, b = _flat(have), _flat(want)
    names = list(b) + [name for name in a if name not in b]
    return [(name, a.get(name, _UNSET), b.get(name, _UNSET)) for name in names
            if a.get(name, _UNSET) != b.get(name, _UNSET)]


def as_json(value):
    """``value`` as JSON gives it back (tuples become lists): what a settings file compares with."""
    return json.loads(json.dumps(value))


def worker_count(workers, *, per_core: int = 1) -> int:
    """Worker processes of a job: ``None`` gives ``per_core`` a core (:func:`fastv2c.checks.usable_cores`);
    otherwise ``workers`` must be a positive integer (ValueError naming ``workers``)."""
    if workers is None:
        return per_core * usable_cores()
    if isinstance(workers, bool) or not isinstance(workers, numbers.Integral) or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    return int(workers)


# --- chunks ---------------------------------------------------------------------------------------

def temp_folder(final) -> Path:
    """The hidden temp folder beside ``final`` in which this process builds it."""
    final = Path(final)
    return final.with_name(f".{final.name}{_TEMP_INFIX}{os.getpid()}.tmp")


def remove_chunk_temps(folder) -> None:
    """Delete the chunk temp folders a killed run left directly in ``folder`` (for the lock holder only)."""
    folder = Path(folder)
    if folder.is_dir():
        for path in folder.glob(f".*{_TEMP_INFIX}*"):
            shutil.rmtree(path, ignore_errors=True)


def _is_temp(name: str) -> bool:
    return (name.startswith(".") and _TEMP_INFIX in name) or (name.startswith(".") and name.endswith(".tmp"))


@contextmanager
def chunk_folder(final):
    """Build the folder ``final`` whole or not at all: yields a fresh temp folder beside it, renamed to
    ``final`` when the block ends without an error (removed when it raises).

    Where another writer put ``final`` in place first (the same chunk, the same bytes), theirs is kept.
    """
    final = Path(final)
    tmp = temp_folder(final)
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        os.rename(tmp, final)
    except OSError:
        if not final.is_dir():
            raise
        shutil.rmtree(tmp, ignore_errors=True)


def has_work(folder, settings_file: str = JOB_FILE) -> bool:
    """Whether ``folder`` holds any file but its settings file and temp files: work a run would lose."""
    folder = Path(folder)
    for root, dirs, names in os.walk(folder):
        dirs[:] = [d for d in dirs if not _is_temp(d)]
        top = Path(root) == folder
        if any(not _is_temp(n) and not (top and n == settings_file) for n in names):
            return True
    return False


def _first_missing(folder: Path) -> Path | None:
    """The topmost folder of ``folder``'s path that does not exist yet (``None``: it exists)."""
    missing = None
    for path in [folder, *folder.parents]:
        if path.exists():
            break
        missing = path
    return missing


def _remove_tree(path: Path | None) -> None:
    if path is not None and path.exists():
        shutil.rmtree(path, ignore_errors=True)


# --- the job --------------------------------------------------------------------------------------

class ResumableJob:
    """One run of a resumable job that writes the folder ``out``; a context manager (see the module).

    Args:
        out: the output folder.
        what: the job's name in the lock file and in a second run's refusal (``"preprocess"``).
        noun: what the output is called in refusals (``"store"``).
        overwrite: a staged job may replace a complete ``out`` (once the new one is complete).
        is_output: whether a folder is a complete output of this job (default: it has ``marker``).
        marker: the file a complete output has, named in refusals.
        replaces_empty: a staged job may also replace an empty folder (with ``overwrite``).
        staged: build in ``OUT.partial`` and rename (default), or fill ``out`` in place.
        settings_file: the name of the settings record in the job's folder.
        kept_as: a staged job renames its settings record to this name in the finished output
            (default: it is deleted).
        finished_record: where a finished staged folder keeps its settings once the record is gone
            (default ``kept_as``): a run killed between its last two renames is then still checked.
        holding: how a refusal of other settings describes the earlier run.
        write_settings: the writer of the settings record (``write(path, obj)``), atomic.
        argument: the argument name of ``out`` in refusals (``"out_dir"``).
    """

    def __init__(self, out, *, what: str, noun: str = "output", overwrite: bool = False,
                 is_output: Callable[[Path], bool] | None = None, marker: str = "manifest.json",
                 replaces_empty: bool = False, staged: bool = True, settings_file: str = JOB_FILE,
                 kept_as: str | None = None, finished_record: str | None = None,
                 holding: str = "an unfinished run with different settings",
                 write_settings: Callable = write_json_atomic, argument: str = "out"):
        self.out, self.what, self.noun, self.overwrite = Path(out), what, noun, bool(overwrite)
        self.marker, self.replaces_empty, self.staged = marker, replaces_empty, staged
        self.is_output = is_output or (lambda path: (path / marker).is_file())
        self.folder = self.out.with_name(self.out.name + ".partial") if staged else self.out
        self.settings_file, self.kept_as = settings_file, kept_as
        self.finished_record = finished_record or kept_as
        self.holding, self.write_settings, self.argument = holding, write_settings, argument
        self.record: dict | None = None
        self.started = self._fresh = self._done = False
        self._made: Path | None = None
        self._lock = None
        self._lock_was_there, self._lock_made = True, None

    @property
    def chunks(self) -> Path:
        """A staged job's chunk folder, ``OUT.partial/chunks``."""
        return self.folder / CHUNKS

    def chunk_path(self, name: str) -> Path:
        """Where chunk ``name`` of a staged job goes (a folder, built with :func:`chunk_folder`)."""
        return self.chunks / name

    def chunk_done(self, name: str) -> bool:
        """Whether chunk ``name`` is complete."""
        return self.chunk_path(name).is_dir()

    @property
    def finished(self) -> bool:
        """A staged job's folder is a complete output, only its rename was missing (a kill at the very end)."""
        return self.staged and self.started and self.is_output(self.folder)

    def __enter__(self) -> ResumableJob:
        self._lock_was_there = os.path.lexists(lock_file_for(self.out))
        self._lock_made = _first_missing(self.out.absolute().parent)  # folders the lock file's creation makes
        self._lock = folder_lock(self.out, what=self.what)
        try:
            self._check_out()
        except BaseException:
            self._let_go(undo=True)
            raise
        return self

    def __exit__(self, kind, exc, tb) -> None:
        undo = kind is not None and not self._done and (
            not self.started or (self._fresh and not has_work(self.folder, self.settings_file)))
        self._let_go(undo=undo)

    def _check_out(self) -> None:
        """Refuse an ``out`` this run may not write, before anything is written."""
        out = self.out
        if not self.staged:
            if out.exists() and not out.is_dir():
                raise ArgumentRefused(self.argument, f"{out} exists and is not a folder")
            check_writable(out)
            return
        if os.path.lexists(out):
            empty = self.replaces_empty and out.is_dir() and not any(out.iterdir())
            if not (empty or self.is_output(out)):
                raise NotAnOutput(out, self.noun, self.marker)
            if not self.overwrite:
                raise OutputExists(out, self.noun)
            # The old output stays until the new one is complete (finish: replace_folder).
        check_writable(out.parent)

    def _let_go(self, undo: bool) -> None:
        """Release the lock; after a refusal (or a run that did nothing) remove what this run made first:
        its folder and its lock file, never anything that was there before."""
        try:
            if undo:
                if self._made is not None:
                    _remove_tree(self._made)
                elif self._fresh:
                    (self.folder / self.settings_file).unlink(missing_ok=True)
                if not self._lock_was_there:  # still held: no other job can be using the file
                    self._lock.path.unlink(missing_ok=True)
                    if self._lock_made is not None and not has_work(self._lock_made, ""):
                        _remove_tree(self._lock_made)
        except OSError:
            pass  # a refusal is on its way: it says what went wrong
        finally:
            self._lock.release()

    def start(self, settings: dict, *, record: dict | None = None, key: str | None = None,
              accept: Callable[[dict, dict], bool] | None = None) -> dict:
        """Record ``settings`` in a new run, or check them against the run there to resume; returns the record.

        ``record``: what the settings file holds (default: ``settings`` itself), with the settings
        under ``key`` when given. A run there with other settings is resumed only when
        ``accept(theirs, ours)`` says so (its record then takes ours); otherwise
        :class:`SettingsMismatch` names each setting that differs.
        """
        want = as_json(settings)
        theirs = self._recorded(key, want)
        if theirs is not None:
            have_record, have = theirs
            if have == want:
                return self._started(have_record, fresh=False)
            if accept is not None and accept(have, want):
                if key is None:
                    have_record = want
                else:
                    have_record[key] = want
                self.write_settings(self.folder / self.settings_file, have_record)
                return self._started(have_record, fresh=False)
            raise SettingsMismatch(self.folder, named_diff(have, want), self.holding)
        return self._start_fresh(as_json(record if record is not None else settings))

    def _recorded(self, key: str | None, want: dict):
        """``(record, settings)`` of the run in the job's folder, or ``None`` when there is none."""
        path = self.folder / self.settings_file
        finished = self.staged and self.finished_record and not path.exists() and self.is_output(self.folder)
        if finished:
            path = self.folder / self.finished_record
        if not path.is_file():
            return None
        try:
            record = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(record, dict):
                raise ValueError(f"a JSON {type(record).__name__}, not an object")
        except (ValueError, UnicodeDecodeError) as exc:
            raise UnreadableSettings(path, str(exc)) from None
        if key is not None:
            return record, record.get(key)
        if finished:  # a finished output records more than the settings (its manifest): compare those
            return record, {name: record.get(name, _UNSET) for name in want}
        return record, record

    def _start_fresh(self, record: dict) -> dict:
        made = _first_missing(self.folder.absolute())
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            self.write_settings(self.folder / self.settings_file, record)
        except BaseException:
            _remove_tree(made)
            raise
        self._made = made
        return self._started(record, fresh=True)

    def _started(self, record: dict, fresh: bool) -> dict:
        self.record, self.started, self._fresh = record, True, fresh
        if self.staged:
            self.chunks.mkdir(exist_ok=True)
            remove_chunk_temps(self.chunks)
        return record

    def finish(self) -> Path:
        """A staged job's last step, once its manifest is written: drop the chunks, keep the settings
        record as ``kept_as`` (or drop it), and rename the folder to ``out``, replacing an old output
        only now. Returns ``out``. An in-place job's folder is its output already: returns ``out``."""
        if self.staged:
            shutil.rmtree(self.chunks, ignore_errors=True)
            settings = self.folder / self.settings_file
            if settings.exists():
                if self.kept_as:
                    os.replace(settings, self.folder / self.kept_as)
                else:
                    settings.unlink()
            replace_folder(self.folder, self.out)
        self._done = True
        return self.out
