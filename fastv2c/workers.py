"""Worker processes that end when the process that started them dies.

A ``kill -9`` of ``fastv2c preprocess`` (or ``synth``) gives its pool no chance to stop its
workers: without help they are re-parented to PID 1 and run on forever. Every process pool in
fastv2c therefore starts its workers with :func:`end_with_parent` as initializer::

    ProcessPoolExecutor(max_workers=n, **dies_with_parent())
    multiprocessing.get_context("spawn").Pool(n, **dies_with_parent())

On Linux the kernel sends the worker SIGKILL when its parent dies (``PR_SET_PDEATHSIG``), and
the worker then checks that the process that asked for it is still there (it may have died
before the signal was armed). Elsewhere a daemon thread polls the parent pid. Under a fork
server (Python 3.14's default start method on Linux) the worker's parent is the server, which
ends when the process that started it dies, so the signal still follows.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time

class WorkerDied(RuntimeError):
    """A worker process of a pool died without finishing its task (killed by a signal: the out-of-memory
    killer, ``kill -9``); the message says what was kept and how to go on."""


#: prctl option of <linux/prctl.h>: the signal the calling process gets when its parent dies.
PR_SET_PDEATHSIG = 1
PR_GET_PDEATHSIG = 2

#: Seconds between two looks at the parent pid where the parent-death signal is unavailable.
WATCHDOG_PERIOD_S = 1.0


def results_of_workers(fn, tasks, workers: int, what: str, resume: str):
    """Yield ``fn(*task)`` for every task as it completes, run by ``workers`` spawned processes that die
    with this one (:func:`dies_with_parent`), in submission order.

    A worker killed mid-task (the out-of-memory killer, ``kill -9``) raises :class:`WorkerDied`
    naming ``what`` and saying ``resume``; ``multiprocessing.Pool`` would start a new worker and wait
    for the lost task forever.
    """
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                             **dies_with_parent()) as pool:
        futures = [pool.submit(fn, *task) for task in tasks]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        except BrokenProcessPool:
            raise WorkerDied(f"{what}: a worker process died (killed by a signal, as the out-of-memory killer or "
                             f"kill -9 would); {resume}") from None
        finally:
            for fut in futures:
                fut.cancel()


def dies_with_parent() -> dict:
    """``initializer`` and ``initargs`` keywords for ``ProcessPoolExecutor`` or ``multiprocessing.Pool``
    that make each worker end when the calling process dies."""
    return {"initializer": end_with_parent, "initargs": (os.getpid(),)}


def end_with_parent(parent_pid: int) -> None:
    """Pool initializer: make this worker end when ``parent_pid``, the process that started it, dies.

    Exits at once (status 1) if that process is already gone (it died before the signal was armed).
    """
    armed = set_parent_death_signal(signal.SIGKILL)
    if not _still_there(parent_pid):
        os._exit(1)
    if not armed:
        _start_watchdog(os.getppid())


def _still_there(parent_pid: int) -> bool:
    """Whether ``parent_pid`` still runs: it is our parent (fork, spawn), or, with a fork server
    between us, it exists (a pid is not reused within the moments a worker takes to start)."""
    if os.getppid() == parent_pid:
        return True
    try:
        os.kill(parent_pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, another user's: not ours to judge
        return True
    return True


def set_parent_death_signal(sig: int) -> bool:
    """Ask Linux to send ``sig`` to this process when its parent dies; False where that is unavailable.

    The kernel ties this to the parent *thread* that forked the worker: pools fork from the thread
    that submits work (or creates the pool), which outlives the pool.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def parent_death_signal() -> int:
    """The signal this process gets when its parent dies (0: none; also 0 off Linux)."""
    if not sys.platform.startswith("linux"):
        return 0
    value = ctypes.c_int(0)
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(PR_GET_PDEATHSIG, ctypes.byref(value), 0, 0, 0) != 0:
        return 0
    return int(value.value)


def _start_watchdog(ppid: int) -> None:
    """A daemon thread that ends this process once its parent pid is no longer ``ppid`` (it died)."""

    def watch() -> None:
        while os.getppid() == ppid:
            time.sleep(WATCHDOG_PERIOD_S)
        os._exit(1)

    threading.Thread(target=watch, name="fastv2c-parent-watchdog", daemon=True).start()
