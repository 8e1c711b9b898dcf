"""Folder locks and store checksums (issue 14, item 1), with real second processes.

Every conflict here is between two processes: the test process and a child (a ``python -m fastv2c``
subprocess, a ``python -c`` holder, or a forked :mod:`multiprocessing` child). They synchronise
through pipes, events and the lock itself, never through sleeps.
"""

import json
import multiprocessing as mp
import os
import shutil
import signal
import subprocess
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from fastv2c.cli import main
from fastv2c.store.frame_store import FrameStore, partial_path
from fastv2c.files import FolderLocked, file_checksum, folder_lock, lock_file_for

FORK = mp.get_context("fork")
CHILD_WAIT_S = 300  # only a safety net against a hung child: no result depends on it


@pytest.fixture
def store(tiny_store, tmp_path):
    """A private copy of the session's tiny store (tests change it)."""
    return Path(shutil.copytree(tiny_store, tmp_path / "S"))


def msra_tree(tiny_store) -> Path:
    return Path(tiny_store).parent / "msra"


def run_cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fastv2c", *map(str, args)], capture_output=True, text=True)


def snapshot(folder: Path) -> dict:
    """name -> (checksum, mtime) of every file in ``folder``."""
    return {p.name: (file_checksum(p), p.stat().st_mtime_ns) for p in sorted(folder.iterdir())}


def flip_last_byte(file: Path) -> None:
    raw = bytearray(file.read_bytes())
    raw[-1] ^= 0xFF  # the last byte is array data, never the .npy header
    file.write_bytes(bytes(raw))


def _hold(path: str, shared: bool, conn) -> None:
    """Child: take the lock, report the pid, keep it until told (or until the test process goes away)."""
    lock = folder_lock(path, shared=shared, what="test holder")
    conn.send(os.getpid())
    try:
        conn.recv()
    except EOFError:
        pass
    lock.release()


@contextmanager
def held_in_child(path, shared: bool = False):
    """A forked child holding ``path``'s lock for the duration of the block; yields its pid."""
    mine, theirs = FORK.Pipe()
    proc = FORK.Process(target=_hold, args=(str(path), shared, theirs), daemon=True)
    proc.start()
    theirs.close()  # so a child that dies before sending gives EOFError here, not a hang
    pid = mine.recv()
    try:
        yield pid
    finally:
        mine.send("release")
        proc.join(CHILD_WAIT_S)
        assert proc.exitcode == 0


# --- preprocess refuses ---------------------------------------------------------------------------

def test_preprocess_refuses_a_store_another_process_holds(store, tiny_store, tmp_path):
    """Without the lock the second run rebuilt S (exit 0) or wrote a new store beside the holder."""
    before = snapshot(store)
    fresh = tmp_path / "T"
    with held_in_child(store) as pid:
        over = run_cli("preprocess", msra_tree(tiny_store), store, "--overwrite")
    with held_in_child(fresh) as pid2:
        new = run_cli("preprocess", msra_tree(tiny_store), fresh)
    for result, holder in ((over, pid), (new, pid2)):
        assert result.returncode == 2, result.stderr
        assert f"is locked by pid {holder} on host" in result.stderr and "test holder, exclusive" in result.stderr
        assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1
    assert snapshot(store) == before and not partial_path(store).exists()
    assert not fresh.exists() and not partial_path(fresh).exists()


def test_an_open_store_keeps_overwrite_away(store, tiny_store):
    """A training run memory-maps its store: preprocess --overwrite must not delete it under the run."""
    before = snapshot(store)
    reader = FrameStore.open(store)
    result = run_cli("preprocess", msra_tree(tiny_store), store, "--overwrite")
    assert result.returncode == 2, result.stderr
    assert f"pid {os.getpid()} on host" in result.stderr and "read the store, shared" in result.stderr
    assert snapshot(store) == before
    assert reader.crop(0).size > 0
    reader.close()
    with folder_lock(store, what="rebuild"):  # closed: nothing holds it any more
        pass


# --- locks die with their holder ------------------------------------------------------------------

HOLDER = """
import sys
from fastv2c.files import folder_lock
lock = folder_lock(sys.argv[1], what="doomed job")
print("locked", flush=True)
sys.stdin.read()
"""


def test_a_killed_holder_leaves_no_lock(store):
    child = subprocess.Popen([sys.executable, "-c", HOLDER, str(store)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "locked"
        with pytest.raises(FolderLocked, match=f"pid {child.pid} on host .*doomed job, exclusive"):
            folder_lock(store, what="second job")
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL
    lock_file = lock_file_for(store)
    assert json.loads(lock_file.read_text())["pid"] == child.pid  # its record stays behind ...
    with folder_lock(store, what="after the kill"):  # ... but the lock went with the process
        assert json.loads(lock_file.read_text())["what"] == "after the kill"
    with FrameStore.open(store) as reopened:
        assert len(reopened) == 153


def _wait_holding_fork(conn) -> None:
    conn.send("ready")
    try:
        conn.recv()
    except EOFError:
        pass


def test_a_forked_child_does_not_keep_the_lock(store):
    """Pool and DataLoader workers are forks: one that outlives its parent must not hold the store."""
    reader = FrameStore.open(store)
    mine, theirs = FORK.Pipe()
    proc = FORK.Process(target=_wait_holding_fork, args=(theirs,), daemon=True)
    proc.start()
    theirs.close()
    try:
        assert mine.recv() == "ready"
        reader.close()
        with folder_lock(store, what="writer"):  # the child still lives, with a copy of every fd
            pass
    finally:
        mine.send("done")
        proc.join(CHILD_WAIT_S)


# --- concurrent save_refs -------------------------------------------------------------------------

def _save_refs_child(path: str, name: str, first: bool, events: dict) -> None:
    """Child: add reference source ``name``. The first pauses between reading the manifest and
    writing it until the second has either finished or queued for the manifest lock."""
    import fastv2c.store.frame_store as store_module
    from fastv2c import files

    store = store_module.FrameStore.open(path)
    refs = np.array(store.refs) + (1.0 if first else 2.0)
    if first:
        write = store_module.write_json_atomic

        def paused_write(target, obj):
            if Path(target).name == store_module.MANIFEST:
                events["first_has_read"].set()
                assert events["second_moved"].wait(CHILD_WAIT_S)
            write(target, obj)

        store_module.write_json_atomic = paused_write
    else:
        assert events["first_has_read"].wait(CHILD_WAIT_S)
        files.WAITING_HOOK = lambda lock_path: events["second_moved"].set()
    store.save_refs(name, refs, note=f"from child {name}")
    events["second_moved"].set()


def test_two_processes_saving_refs_both_land(store):
    """Without the manifest lock the second source is written while the first job holds a stale manifest,
    which it then writes back: one source is lost."""
    events = {"first_has_read": FORK.Event(), "second_moved": FORK.Event()}
    procs = [FORK.Process(target=_save_refs_child, args=(str(store), name, name == "first", events))
             for name in ("first", "second")]
    for proc in procs:
        proc.start()
    for proc in procs:
        proc.join(CHILD_WAIT_S)
    assert [proc.exitcode for proc in procs] == [0, 0]
    manifest = json.loads((store / "manifest.json").read_text())
    assert sorted(manifest["ref_sources"]) == ["com", "first", "second"]
    com = np.array(FrameStore.open(store).refs)
    for name, shift in (("first", 1.0), ("second", 2.0)):
        np.testing.assert_array_equal(FrameStore.open(store, refs=name).refs, com + shift)
        assert manifest["checksums"][f"refs_{name}.npy"] == file_checksum(store / f"refs_{name}.npy")
    FrameStore.open(store, verify=True)


# --- in-process semantics -------------------------------------------------------------------------

def test_locks_are_reentrant_in_a_thread_and_refused_across_threads(store):
    with folder_lock(store, what="outer"):
        with folder_lock(store, what="inner"), FrameStore.open(store) as s:  # same thread: fine
            assert len(s) == 153
        refused = []

        def other_thread():
            try:
                folder_lock(store, shared=True, what="other thread")
            except FolderLocked as exc:
                refused.append(str(exc))

        t = threading.Thread(target=other_thread)
        t.start()
        t.join()
        assert refused and "(this process)" in refused[0] and "outer, exclusive" in refused[0]
    with FrameStore.open(store):
        with pytest.raises(FolderLocked, match="read the store, shared"):  # a reader here keeps writers out
            folder_lock(store, what="writer")
    with folder_lock(store, what="writer"):
        pass


# --- every writing job refuses a folder another process holds -------------------------------------

def _voxelize(tiny_store, out):
    from fastv2c.store.voxelize import voxelize_store
    from fastv2c.spec import VoxelGrid
    voxelize_store(tiny_store, out, grid=VoxelGrid(grid=16), progress=False)


def _synth(tiny_store, out):
    from fastv2c.synth.generator import SynthOptions, generate
    generate(out, SynthOptions(frames_per_sequence=1), workers=1, progress=False, subjects=[0], gestures=[0])


def _evaluate_all_folds(tiny_store, out):
    from fastv2c.eval.folds import evaluate_all_folds
    evaluate_all_folds(str(out.parent / "none{k}" / "model.safetensors"), tiny_store, out_dir=out, folds=[0])


def _train(tiny_store, out):
    from fastv2c.train.trainer import TrainConfig, train
    train(TrainConfig(store=str(tiny_store), test_subject=0, out=str(out), grid=16, epochs=1, max_steps=1,
                      eval_frames=0, device="cpu", progress=False))


@pytest.mark.parametrize("job, what", [(_voxelize, "voxelize"), (_synth, "synth"),
                                       (_evaluate_all_folds, "evaluate_all_folds"), (_train, "train")])
def test_writing_jobs_refuse_a_folder_another_process_holds(job, what, tiny_store, tmp_path):
    """Without the lock each of these ran and wrote into the folder the other process holds."""
    out = tmp_path / "out"
    with held_in_child(out) as pid:
        with pytest.raises(FolderLocked, match=f"cannot {what}: .* is locked by pid {pid} "):
            job(tiny_store, out)
    assert not out.exists() and not partial_path(out).exists()


# --- checksums ------------------------------------------------------------------------------------

def test_check_finds_a_flipped_byte(store, capsys):
    assert main(["check", str(store)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert any(line.split() == ["depth.npy", "OK"] for line in lines)
    flip_last_byte(store / "depth.npy")
    assert main(["check", str(store)]) == 1
    out = capsys.readouterr().out
    depth_line = next(line for line in out.splitlines() if line.startswith("depth.npy"))
    assert "MISMATCH" in depth_line and "DAMAGED (depth.npy)" in out
    assert all(line.split()[1] == "OK" for line in out.splitlines() if line.startswith(("joints.npy", "refs_com")))


def test_open_verify_finds_a_flipped_byte(store):
    FrameStore.open(store, verify=True).close()
    flip_last_byte(store / "depth.npy")
    with pytest.raises(ValueError, match=r"depth\.npy differs from its checksum"):
        FrameStore.open(store, verify=True)
    with FrameStore.open(store) as s:  # without verify nothing reads the whole file
        assert len(s) == 153
    with folder_lock(store, what="writer"):  # the refused open let its lock go
        pass


def test_a_store_without_checksums_says_so_and_is_not_passed(store, capsys):
    """Issue 24 item 5: such a store is unverifiable (rc 1), not good (it passed with rc 0)."""
    from fastv2c.store.frame_store import StoreUnverifiable
    manifest = json.loads((store / "manifest.json").read_text())
    del manifest["checksums"]
    (store / "manifest.json").write_text(json.dumps(manifest))
    assert main(["check", str(store)]) == 1
    out = capsys.readouterr().out
    assert "records no checksums" in out and "UNRECORDED" in out and "UNVERIFIABLE" in out
    with pytest.raises(StoreUnverifiable, match="records no checksum for depth.npy"):
        FrameStore.open(store, verify=True)
    FrameStore.open(store).close()  # unverified, it still opens


def test_check_names_a_missing_store(tmp_path, capsys):
    assert main(["check", str(tmp_path / "nothing")]) == 2
    assert "not found" in capsys.readouterr().err
    assert not lock_file_for(tmp_path / "nothing").exists()
