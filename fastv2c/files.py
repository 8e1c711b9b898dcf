"""File safety: atomic writes, and the folder locks that keep two jobs from writing one folder.

Each writer fills a temp file beside the target, fsyncs it, then renames it over the target, so a
killed job leaves either the old file or the new one, never half of one. :func:`folder_lock` takes
an OS lock (``fcntl.flock``) on a folder: exclusive for the job that writes it, shared for readers;
a second job is refused at once with the holder's pid, host, command line and start time.

Writers here fail in one way on a full or read-only disk: an :class:`OSError` with its ``errno``
(``ENOSPC``, ``EDQUOT``, ``EROFS``, ``EACCES``, ...) and the path it could not write
(:data:`WRITE_ERRNOS`). They write with ``write()``, never through a memory map past the end of
the space (that is a SIGBUS, not an error), and :func:`check_writable` asks a folder before long work.

Reading a file a user names: :func:`read_regular_file` (and :func:`open_regular_file`,
:func:`read_up_to`) open only a regular file of at most a given size, never block on a FIFO or
device, and raise one error naming the file and what is wrong with it.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import re
import shlex
import shutil
import socket
import stat
import sys
import tempfile
import threading
import time
import weakref
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

try:
    import fcntl
except ImportError:  # no flock on this OS (Windows): folders go unlocked
    fcntl = None

import numpy as np


def atomic_write(path, write: Callable[[str], object]) -> Path:
    """Call ``write(tmp_path)`` on a temp file beside ``path``, fsync it, ``os.replace`` it onto ``path``.

    The file gets the mode the umask gives a new file (0644 under umask 022), whatever ``write`` made.

    The folder is created when missing; on any error the temp file is removed and the error re-raised.
    IsADirectoryError when ``path`` is a folder. Returns ``path``.
    """
    path = check_file_target(path)
    with writing(path, rename=True):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        with writing(path, rename=True):
            write(tmp)
            with open(tmp, "rb+") as fh:
                # mkstemp (and some writers, safetensors among them) make 0600 files: an output gets the
                # mode a plain open() would give it, so colleagues can read what the umask lets them.
                os.fchmod(fh.fileno(), 0o666 & ~current_umask())
                os.fsync(fh.fileno())
            os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    _fsync_dir(path.parent)
    return path


def check_file_target(path) -> Path:
    """``path`` as a Path, or IsADirectoryError naming it when it is a folder: a writer that renames its
    temp file onto a folder fails naming the temp file, and only after all its work."""
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path} is a folder; give the name of a file to write")
    return path


def write_bytes_atomic(path, data) -> Path:
    """``data`` (bytes or a buffer) to ``path``, atomically, with ``write()`` (errors keep their ``errno``)."""
    def write(tmp):
        with open(tmp, "wb") as fh:
            write_all(fh, data)
    return atomic_write(path, write)


#: errno values that mean "this place cannot take the file": no space, quota, size limit, read-only, permission.
WRITE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EACCES, errno.EPERM})


@contextmanager
def writing(path, *, rename: bool = False):
    """Name ``path`` in an OSError raised inside that names no file (``write()`` on a full disk names none).

    ``rename``: also when it names another file, for a :data:`WRITE_ERRNOS` error (a temp file's name
    means nothing to the user; the file it was to become does). The error keeps its class and ``errno``.
    """
    try:
        yield
    except OSError as exc:
        if exc.errno is None or (exc.filename is not None and not (rename and exc.errno in WRITE_ERRNOS)):
            raise
        raise OSError(exc.errno, exc.strerror or os.strerror(exc.errno), str(path)) from exc


def write_all(fh, data) -> None:
    """Write ``data`` (bytes or any buffer) to the binary file ``fh``; the one write call of this module's writers."""
    fh.write(data)


#: The name prefix of :func:`check_writable`'s one-byte probe file (removed at once; left only by a kill).
WRITE_PROBE_PREFIX = ".fastv2c-write-test."


def check_writable(folder) -> Path:
    """OSError (``EROFS``, ``EACCES``, ``ENOSPC``, ...) naming the place, unless a file can be made in ``folder``.

    A folder that does not exist yet is asked through its nearest existing parent, where it would be
    made; the test file (one byte) is removed at once. For jobs that write their results only at the
    end: ask before the long work, not after.
    Returns the folder that was asked.
    """
    probe = Path(folder).absolute()
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise NotADirectoryError(f"{probe} is a file, not a folder")
    with writing(probe, rename=True):
        fd, name = tempfile.mkstemp(prefix=WRITE_PROBE_PREFIX, dir=probe)
        try:
            os.write(fd, b"\0")  # one byte, kept to the disk: a full disk says so here too
            os.fsync(fd)
        finally:
            os.close(fd)
            os.unlink(name)
    return probe


# --- reading a user's file -----------------------------------------------------------------------

# A path a user gives may be a directory, a FIFO (a read blocks forever), a device (/dev/zero never
# ends) or a huge file: these readers open only a regular file of a bounded size, and never block.

_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO (named pipe)"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def _kind(mode: int) -> str:
    return next((kind for test, kind in _KINDS if test(mode)), "not a regular file")


def _named(path: str) -> str:
    """``path``, followed by its target when it is a symbolic link (so an error names both)."""
    return f"{path} (a link to {os.path.realpath(path)})" if os.path.islink(path) else path


def read_error(path: str, exc: OSError, what: str) -> Exception:
    """One clear error naming the file: FileNotFoundError when it is missing, ValueError otherwise."""
    if exc.errno == errno.ENOENT:
        dangling = " (a link to a file that does not exist)" if os.path.islink(path) else ""
        return FileNotFoundError(f"{path}: missing {what}{dangling}")
    if exc.errno == errno.ELOOP:
        return ValueError(f"{path}: cannot read the {what}: a loop of symbolic links")
    return ValueError(f"{path}: cannot read the {what}: {exc.strerror or exc}")


def _check_regular(path: str, st: os.stat_result, max_bytes: int, what: str, why: str) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise ValueError(f"{_named(path)}: the {what} is {_kind(st.st_mode)}, not a regular file")
    if st.st_size > max_bytes:
        raise ValueError(f"{_named(path)}: the {what} is {st.st_size:,} bytes, more than the {max_bytes:,} "
                         f"it may have{f' ({why})' if why else ''}")


def open_regular_file(path, max_bytes: int, what: str = "file", why: str = "") -> tuple[int, int]:
    """Open ``path`` to read, only if it (or the file its links lead to) is a regular file of at most ``max_bytes``.

    Returns ``(fd, size in bytes)``; the caller closes ``fd``. It never blocks: a FIFO is refused
    before it is opened, and the open is non-blocking in case one is swapped in meanwhile (the
    type and size are checked again on the open file). Links are followed; a loop is an error.
    Raises FileNotFoundError for a missing file or a dangling link, and ValueError naming the
    file (and ``what`` it should be; ``why`` explains the limit) for a directory, FIFO, device or
    socket, a link loop, a file over ``max_bytes``, or any other OS error (permission, I/O).
    """
    path = os.fspath(path)
    try:
        _check_regular(path, os.stat(path), max_bytes, what, why)
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise read_error(path, exc, what) from None
    try:
        st = os.fstat(fd)
        _check_regular(path, st, max_bytes, what, why)
    except BaseException:
        os.close(fd)
        raise
    return fd, int(st.st_size)


def read_up_to(fd: int, n: int) -> bytes:
    """Up to ``n`` bytes from ``fd``, a regular file: fewer only at its end.

    A read that returns less than asked ends it (for a regular file that is the end of the file;
    a read cut short otherwise shows up in the callers' length checks, never as silent data).
    """
    parts, left = [], n
    while left > 0:
        asked = min(left, 1 << 30)  # os.read takes at most about 2 GiB at once
        part = os.read(fd, asked)
        parts.append(part)
        left -= len(part)
        if len(part) < asked:
            break
    return parts[0] if len(parts) == 1 else b"".join(parts)


def read_regular_file(path, max_bytes: int, what: str = "file", why: str = "") -> bytes:
    """The bytes of a regular file of at most ``max_bytes`` (see :func:`open_regular_file` for the errors)."""
    fd, size = open_regular_file(path, max_bytes, what, why)
    try:
        data = read_up_to(fd, size + 1)  # one byte more: a file that grew meanwhile is caught
    except OSError as exc:
        raise read_error(os.fspath(path), exc, what) from None
    finally:
        os.close(fd)
    if len(data) != size:
        raise ValueError(f"{os.fspath(path)}: the {what} changed size while it was read")
    return data


# --- .npy files written with write() --------------------------------------------------------------

class _Sink:
    """A file seen through its ``write`` method only, so numpy writes in chunks through :func:`write_all`
    (a real file makes numpy use ``tofile``, whose error on a full disk has no ``errno``)."""

    def __init__(self, fh):
        self._fh = fh

    def write(self, data):
        write_all(self._fh, data)


def save_npy(path, array: np.ndarray) -> Path:
    """``array`` as a ``.npy`` file at ``path`` (not atomic), byte for byte what ``np.save`` writes;
    a full disk is an OSError with ``errno`` naming ``path``."""
    path = Path(path)
    with writing(path), open(path, "wb") as fh:
        np.lib.format.write_array(_Sink(fh), np.asarray(array), allow_pickle=False)
    return path


class NpyWriter:
    """Write a 1-D ``.npy`` file of ``length`` items of ``dtype`` piece by piece, in order, with ``write()``.

    For arrays built from parts (a store's depth): no memory map, so a full disk is an OSError
    naming the file, never a SIGBUS. ``append`` casts each piece to ``dtype``; ``close`` checks
    that exactly ``length`` items came. The header is the one ``np.save`` writes for that array.
    """

    def __init__(self, path, dtype, length: int):
        self.path, self.dtype, self.length, self.written = Path(path), np.dtype(dtype), int(length), 0
        header = {"descr": np.lib.format.dtype_to_descr(self.dtype), "fortran_order": False, "shape": (self.length,)}
        with writing(self.path):
            self._fh = open(self.path, "wb")
            buffer = io.BytesIO()
            np.lib.format.write_array_header_1_0(buffer, header)
            write_all(self._fh, buffer.getvalue())

    def append(self, piece) -> None:
        piece = np.ascontiguousarray(piece, dtype=self.dtype).reshape(-1)
        if self.written + piece.size > self.length:
            raise ValueError(f"{self.path}: {self.written + piece.size} items for an array of {self.length}")
        with writing(self.path):
            write_all(self._fh, memoryview(piece).cast("B"))
        self.written += piece.size

    def close(self) -> Path:
        with writing(self.path):
            self._fh.close()
        if self.written != self.length:
            raise ValueError(f"{self.path}: {self.written} items written for an array of {self.length}")
        return self.path

    def __enter__(self) -> NpyWriter:
        return self

    def __exit__(self, kind, *exc) -> None:
        if kind is None:
            self.close()
            return
        try:
            self._fh.close()
        except OSError:
            pass  # the error already on its way says what went wrong


def reserve(path, size: int) -> None:
    """Make sure the file at ``path`` owns ``size`` bytes of disk before it is written through a memory map.

    A write through a map into space the disk does not have kills the process with SIGBUS; reserved
    space cannot run out. OSError (``ENOSPC``, ...) naming ``path`` when the disk lacks it. File
    systems without ``fallocate`` get glibc's fallback, which writes the blocks.
    """
    if not hasattr(os, "posix_fallocate") or size <= 0:
        return
    with writing(path):
        fd = os.open(path, os.O_RDWR)
        try:
            os.posix_fallocate(fd, 0, int(size))
        except OSError as exc:
            if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                raise
        finally:
            os.close(fd)


# --- replacing a folder ---------------------------------------------------------------------------

def replaced_path(folder) -> Path:
    """``<parent>/.<name>.replaced``: where :func:`replace_folder` keeps the old ``folder`` until the new one is in place."""
    folder = Path(folder)
    return folder.with_name(f".{folder.name}.replaced")


def replace_folder(new, target) -> Path:
    """Rename the complete folder ``new`` to ``target``; an existing ``target`` is moved aside first
    (:func:`replaced_path`) and deleted only once ``new`` has taken its place.

    So ``target`` is the old folder or the new one, never a mix, and a crash between the two
    renames leaves the old one aside and the new one complete under its own name (a rerun finishes).
    An earlier replacement's leftover aside is deleted: ``target`` or ``new`` supersedes it.
    Returns ``target``. For the job that holds ``target``'s exclusive lock.
    """
    new, target = Path(new), Path(target)
    aside = replaced_path(target)
    with writing(target):
        _remove(aside)
        if os.path.lexists(target):
            os.rename(target, aside)
        os.rename(new, target)
        _fsync_dir(target.parent)
        _remove(aside)
    return target


def _remove(path: Path) -> None:
    """Delete a folder, or only the link where ``path`` is a symbolic link (never what it points at)."""
    if path.is_symlink():
        path.unlink()
    elif path.exists():
        shutil.rmtree(path)


#: The names :func:`atomic_write` gives its temp files: ``.<target name>.<8 characters of mkstemp>.tmp``.
_TEMP_NAME = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp$")


def is_atomic_temp(name: str) -> bool:
    """Whether a file name is that of an :func:`atomic_write` temp file (``.<name>.<random>.tmp``)."""
    return bool(_TEMP_NAME.match(name))


def remove_stale_temps(folder) -> list[Path]:
    """Delete the temp files a killed :func:`atomic_write` left in ``folder`` (not below it); returns them.

    A kill between the temp file and its rename leaves ``.<name>.<random>.tmp`` beside the target, which
    no later run would take for the target, but which would pile up. Only for a job holding
    ``folder``'s exclusive :func:`folder_lock`: then no other writer can be filling one of them.
    """
    folder = Path(folder)
    removed = []
    try:
        entries = list(os.scandir(folder))
    except (FileNotFoundError, NotADirectoryError):
        return removed
    for entry in entries:
        if is_atomic_temp(entry.name) and entry.is_file(follow_symlinks=False):
            try:
                os.unlink(entry.path)
            except FileNotFoundError:
                continue
            removed.append(Path(entry.path))
    return removed


_UMASK_LOCK = threading.Lock()


def current_umask() -> int:
    """The process's umask, read without changing it where the OS allows (``/proc/self/status``)."""
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    with _UMASK_LOCK:  # os.umask can only be read by setting it: set it back at once
        mask = os.umask(0o022)
        os.umask(mask)
    return mask


def _fsync_dir(folder: Path) -> None:
    """Make the rename itself durable (a no-op where folders cannot be opened, as on Windows)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_text_atomic(path, text: str) -> Path:
    """``text`` (UTF-8) to ``path``, atomically."""
    return write_bytes_atomic(path, text.encode("utf-8"))


def write_json_atomic(path, obj, *, indent: int = 2, sort_keys: bool = True) -> Path:
    """``obj`` as indented JSON (one trailing newline) to ``path``, atomically."""
    return write_text_atomic(path, json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n")


def save_npy_atomic(path, array: np.ndarray) -> Path:
    """``array`` as a ``.npy`` file at ``path``, atomically (through a file object, so no suffix is added)."""
    return atomic_write(path, lambda tmp: save_npy(tmp, array))


# --- folder locks ---------------------------------------------------------------------------------
#
# One ``fcntl.flock`` per folder, on ``<parent>/.<name>.lock`` beside it: exclusive for a job that
# writes the folder, shared for readers, never waited for (a second job is refused and told who holds
# it). The kernel drops a flock when its holder dies, so a killed job never leaves a stale lock; the
# lock file itself stays and only describes its holders (pid, host, command line, start time).

#: Tests only: called with the lock file's path once when a lock must be waited for.
WAITING_HOOK: Callable[[Path], object] | None = None

_POLL_S = 0.05
_MAX_RECORDS_BYTES = 1 << 16  # readers append themselves; a writer empties the file when it takes it


class FolderLocked(RuntimeError):
    """A folder is locked by another job (another process, or another thread of this one); the message
    says who holds it: pid, host, what it does, since when and its command line."""


def lock_file_for(folder, kind: str | None = None) -> Path:
    """``<parent>/.<name>.lock`` (``.<name>.lock.<kind>`` for a second lock of the folder), beside
    ``folder`` with symlinks resolved, so every path to the folder meets the same lock.

    Beside rather than inside, so the folder can be built under another name and renamed, or deleted,
    while the lock stays; the kind goes last, so no other folder's lock file can have its name.
    ValueError for a path without a name (``/``).
    """
    folder = Path(folder).resolve()
    if not folder.name:
        raise ValueError(f"cannot lock {folder}: it has no name to put a lock file beside")
    return folder.parent / (f".{folder.name}.lock" + (f".{kind}" if kind else ""))


@dataclass
class _Held:
    """One flock this process holds, shared by every :class:`FolderLock` of this process on that file."""

    fd: int | None  # None: a reader where no lock file can exist (read-only place)
    shared: bool
    count: int
    thread: int


_HELD: dict[Path, _Held] = {}
_HELD_GUARD = threading.RLock()  # re-entrant: a finalizer may release a lock while this thread holds the guard


class FolderLock:
    """A lock this process holds (from :func:`folder_lock` or :func:`file_lock`).

    ``release()``, the end of a ``with`` block or garbage collection let it go; ``path`` is the lock
    file, ``held`` whether this object still holds it. Not picklable (a lock belongs to its process).
    """

    def __init__(self, lock_path: Path, held: _Held, shared: bool):
        self.path = lock_path
        self.shared = shared
        self._finalizer = weakref.finalize(self, _release, lock_path, held)

    @property
    def held(self) -> bool:
        return self._finalizer.alive

    def release(self) -> None:
        """Let go (idempotent)."""
        self._finalizer()

    def __enter__(self) -> FolderLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def __reduce__(self):
        raise TypeError("a FolderLock belongs to the process that took it and cannot be pickled")

    def __repr__(self) -> str:
        return f"FolderLock({str(self.path)!r}, {'shared' if self.shared else 'exclusive'}, held={self.held})"


def folder_lock(path, *, shared: bool = False, what: str = "use", wait: float = 0.0) -> FolderLock:
    """Lock folder ``path`` (which need not exist yet): exclusive for a job that writes it, ``shared`` to read.

    ``what`` names the job ("preprocess", "train", ...) in the lock file and in refusals. Raises
    :class:`FolderLocked` at once (or after ``wait`` seconds of retrying) when another process holds
    it in a conflicting mode. Inside this process a lock is re-entrant: the thread holding it
    exclusive may take it again in any mode, and shared holds share one flock; a shared hold here
    refuses an exclusive one (it would pull the folder from under a reader). Returns the held
    :class:`FolderLock`, a context manager::

        with folder_lock(store, what="preprocess"):
            ...
    """
    return file_lock(lock_file_for(path), shared=shared, what=what, folder=Path(path), wait=wait)


def file_lock(lock_path, *, shared: bool = False, what: str = "use", folder=None, wait: float = 0.0) -> FolderLock:
    """:func:`folder_lock` on an explicit lock file ``lock_path``; ``folder`` is what refusals name."""
    lock_path = Path(lock_path)
    folder = Path(folder) if folder is not None else lock_path
    deadline = time.monotonic() + max(0.0, float(wait))
    told = False
    while True:
        try:
            return _try_lock(lock_path, shared, what, folder)
        except FolderLocked:
            if time.monotonic() >= deadline:
                raise
        if WAITING_HOOK is not None and not told:
            WAITING_HOOK(lock_path)
            told = True
        time.sleep(_POLL_S)


def _try_lock(lock_path: Path, shared: bool, what: str, folder: Path) -> FolderLock:
    with _HELD_GUARD:
        held = _HELD.get(lock_path)
        if held is None:
            held = _flock_new(lock_path, shared, what, folder)
            _HELD[lock_path] = held
        elif (held.shared and shared) or (not held.shared and held.thread == threading.get_ident()):
            held.count += 1
        else:
            raise FolderLocked(refusal_message(folder, lock_path, what))
        return FolderLock(lock_path, held, shared)


#: How often a lock file that is replaced between our open() and flock() is opened again.
_REOPEN_TRIES = 100


def _flock_new(lock_path: Path, shared: bool, what: str, folder: Path) -> _Held:
    fd = _flock_file_at(lock_path, shared, what, folder) if fcntl is not None else None
    if fd is not None:
        try:
            _refuse_holders_of_deleted_copies(lock_path, shared, what, folder)
        except BaseException:
            os.close(fd)
            raise
        _record_holder(fd, shared, what)
    return _Held(fd, shared, 1, threading.get_ident())


def _flock_file_at(lock_path: Path, shared: bool, what: str, folder: Path) -> int | None:
    """An fd, flocked, on the file that is at ``lock_path`` once the flock is held (``None``: no lock file).

    A file deleted or replaced between ``open`` and ``flock`` locks nothing any more (the next job
    opens the new one): such an fd is closed and the path opened again.
    """
    for _ in range(_REOPEN_TRIES):
        fd = _open_lock_file(lock_path, shared)
        if fd is None:
            return None
        try:
            fcntl.flock(fd, (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise FolderLocked(refusal_message(folder, lock_path, what)) from None
        except BaseException:
            os.close(fd)
            raise
        if _same_file(fd, lock_path):
            return fd
        os.close(fd)
    raise FolderLocked(f"cannot {what}: {folder}'s lock file {lock_path} was replaced {_REOPEN_TRIES} times while "
                       "this job took it; something keeps deleting it")


def _same_file(fd: int, path: Path) -> bool:
    """Whether ``fd`` is open on the file now at ``path`` (same device and inode)."""
    try:
        at_path = os.stat(path)
    except FileNotFoundError:
        return False
    mine = os.fstat(fd)
    return (mine.st_dev, mine.st_ino) == (at_path.st_dev, at_path.st_ino)


def _refuse_holders_of_deleted_copies(lock_path: Path, shared: bool, what: str, folder: Path) -> None:
    """FolderLocked when a live process holds a conflicting flock on a deleted earlier file of ``lock_path``.

    Deleting a held lock file does not end its flock, but the next job would create a fresh file
    and lock that: two writers. Linux lists every flock in ``/proc/locks`` and every process's open
    files in ``/proc/PID/fd`` (a deleted one as ``PATH (deleted)``), so such a holder can still be
    found. Elsewhere (no ``/proc``) nothing is found.
    """
    for pid, link in _deleted_copy_holders(lock_path, exclusive_only=shared):
        records = [r for r in read_holders(link) if r.get("pid") == pid] or [{"pid": pid}]
        raise FolderLocked(f"cannot {what}: {folder} is locked by {_describe(records[-1])}, whose lock file "
                           f"{lock_path} was deleted while it held it. Wait for that job to end, or stop it")


def _deleted_copy_holders(lock_path: Path, exclusive_only: bool) -> list[tuple[int, str]]:
    """``(pid, /proc/PID/fd/N)`` of each other process holding a flock on a deleted file once at ``lock_path``
    (only exclusive holders with ``exclusive_only``)."""
    try:
        with open("/proc/locks", encoding="ascii", errors="replace") as fh:
            table = fh.read().splitlines()
    except OSError:
        return []
    pids = set()
    for line in table:
        fields = line.split()  # "1: FLOCK  ADVISORY  WRITE 4242 00:2d:1234 0 EOF"; "1: -> FLOCK ..." waits
        if len(fields) >= 5 and fields[1] == "FLOCK" and fields[4].isdigit():
            pids.add(int(fields[4]))
    pids.discard(os.getpid())
    found = []
    for pid in sorted(p for p in pids if p > 0):
        link = _deleted_copy_flocked_by(pid, lock_path, exclusive_only)
        if link is not None:
            found.append((pid, link))
    return found


def _deleted_copy_flocked_by(pid: int, lock_path: Path, exclusive_only: bool) -> str | None:
    """``/proc/PID/fd/N`` when process ``pid`` holds a flock through an fd on the deleted file ``lock_path``."""
    folder = f"/proc/{pid}/fd"
    try:
        names = os.listdir(folder)
    except OSError:  # gone, or another user's process
        return None
    for name in names:
        try:
            if os.readlink(f"{folder}/{name}") != f"{lock_path} (deleted)":
                continue
            with open(f"/proc/{pid}/fdinfo/{name}", encoding="ascii", errors="replace") as fh:
                locks = [line.split() for line in fh if line.startswith("lock:")]
        except OSError:
            continue
        # "lock:	1: FLOCK  ADVISORY  WRITE 4242 00:2d:1234 0 EOF": the locks on the file this fd is open on
        if any(len(f) >= 5 and f[2] == "FLOCK" and (f[4] == "WRITE" or not exclusive_only) for f in locks):
            return f"{folder}/{name}"
    return None


def _open_lock_file(lock_path: Path, shared: bool) -> int | None:
    """An fd on the lock file, created when missing (with its folder, for a writer).

    A reader where the lock file cannot be created gets a read-only fd on an existing one, or
    ``None`` (no lock): reading must work from read-only media.
    """
    cloexec = getattr(os, "O_CLOEXEC", 0)
    try:
        if not shared:
            lock_path.parent.mkdir(parents=True, exist_ok=True)
        return os.open(lock_path, os.O_RDWR | os.O_CREAT | os.O_APPEND | cloexec, 0o666)
    except OSError as exc:
        if not shared or exc.errno not in (errno.EACCES, errno.EPERM, errno.EROFS):
            raise
    try:
        return os.open(lock_path, os.O_RDONLY | cloexec)
    except OSError:
        return None


def _record_holder(fd: int, shared: bool, what: str) -> None:
    """Write who holds the lock into its file (after taking it), for the refusal another job prints."""
    argv = getattr(sys, "orig_argv", None) or sys.argv
    record = {"pid": os.getpid(), "host": socket.gethostname(), "mode": "shared" if shared else "exclusive",
              "what": str(what), "since": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
              "command": _printable(shlex.join(str(a) for a in argv))[:500]}
    try:
        if not shared:
            os.ftruncate(fd, 0)  # the sole holder: earlier records are of jobs that have ended
        elif os.fstat(fd).st_size > _MAX_RECORDS_BYTES:
            return
        os.write(fd, (json.dumps(record) + "\n").encode("utf-8"))  # O_APPEND: readers never interleave
    except OSError:
        pass  # a read-only lock file still locks; only the description is lost


def _printable(text: str) -> str:
    """``text`` with control characters escaped, so a refusal stays one line."""
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _release(lock_path: Path, held: _Held) -> None:
    with _HELD_GUARD:
        if _HELD.get(lock_path) is not held:  # released already, or inherited by a fork
            return
        held.count -= 1
        if held.count > 0:
            return
        del _HELD[lock_path]
        if held.fd is None:
            return
        try:
            if not held.shared:
                os.ftruncate(held.fd, 0)  # still exclusive here: no later refusal should name this job
        except OSError:
            pass
        os.close(held.fd)  # closing drops the flock; never LOCK_UN, which would also unlock a fork's copy


def _forget_locks_after_fork() -> None:
    """In a forked child: close the inherited lock fds, so a child that outlives its parent holds nothing.

    The parent's flocks live on through the parent's own fds.
    """
    global _HELD_GUARD
    _HELD_GUARD = threading.RLock()
    for held in _HELD.values():
        if held.fd is not None:
            try:
                os.close(held.fd)
            except OSError:
                pass
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_locks_after_fork)


def read_holders(lock_path) -> list[dict]:
    """The holder records in a lock file, oldest first (unreadable lines skipped); ``[]`` when absent."""
    try:
        text = Path(lock_path).read_text(encoding="utf-8", errors="replace")
    except OSError:
        return []
    records = []
    for line in text.splitlines():
        try:
            record = json.loads(line)
        except ValueError:
            continue
        if isinstance(record, dict) and isinstance(record.get("pid"), int) and not isinstance(record["pid"], bool):
            records.append(record)
    return records


def _alive(record: dict) -> bool:
    """False only for a holder on this host whose process is gone (its record outlived a kill)."""
    if record.get("host") != socket.gethostname():
        return True
    pid = record["pid"]
    if pid <= 0:  # kill() would address a process group
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # exists, but belongs to another user
        return True
    return True


def _describe(record: dict) -> str:
    me = " (this process)" if record["pid"] == os.getpid() and record.get("host") == socket.gethostname() else ""
    return (f"pid {record['pid']}{me} on host {record.get('host', '?')} ({record.get('what', '?')}, "
            f"{record.get('mode', '?')}, since {record.get('since', '?')}; command: {record.get('command', '?')})")


def refusal_message(folder, lock_path, what: str) -> str:
    """``cannot WHAT: FOLDER is locked by pid ... on host ... (JOB, MODE, since T; command: ...). ...``"""
    # One entry a process: a reader that opened the folder six times left six records, not six processes.
    latest = {(r.get("host"), r["pid"]): r for r in read_holders(lock_path)}
    live = [r for r in latest.values() if _alive(r)]
    if not live:
        who = "another process (it has not recorded who it is yet)"
    elif len(live) == 1:
        who = _describe(live[0])
    else:
        who = f"{len(live)} processes: " + "; ".join(_describe(r) for r in live[-5:])
    return (f"cannot {what}: {folder} is locked by {who}. Wait for that job to end, or stop it "
            f"(lock file {lock_path})")


# --- checksums ------------------------------------------------------------------------------------

CHECKSUM_ALGORITHM = "sha256"


def file_checksum(path, chunk_bytes: int = 1 << 22) -> str:
    """``"sha256:<64 hex digits>"`` of the file at ``path``, read ``chunk_bytes`` at a time (any size, flat memory)."""
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(chunk_bytes), b""):
            digest.update(block)
    return f"{CHECKSUM_ALGORITHM}:{digest.hexdigest()}"
