"""The smaller findings of issue 24's probe (item 12), each with a real process where a kill is involved.

* One preprocess worker killed alone (as the out-of-memory killer would) gave a ``BrokenProcessPool``
  traceback, one synth worker a hang: now one line saying a worker died and how to resume, and the rerun
  resumes.
* ``predict`` said "depth file not found" for a FIFO, a link to /dev/zero and a directory.
* A refusal counted one reader pid, which had opened the store six times, as "6 processes".
* ``synth`` wrote P0..P8 into an existing store folder.
* A kill of ``evaluate --all-folds`` (or ``train``) between a temp file and its rename left
  ``.NAME.XXXXXXXX.tmp`` files that no later run removed.
* ``threads`` = 0, -1 or 10**6: the C++ back end refused them, NumPy and Warp took them silently.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fastv2c.cli import main
from fastv2c.store.build import preprocess
from fastv2c.store.frame_store import FrameStore, partial_path
from fastv2c.files import FolderLocked, file_checksum, folder_lock
from fastv2c.nn.weights import SHIPPED_MODEL
from test_hostile_files import _children, _cmdline, _survivors, reaped, start_slow_preprocess
from test_msra_reader import write_tree

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="FIFOs, /dev/zero and /proc are Linux's")

REPO = Path(__file__).resolve().parents[1]
FRAMES = 2
WAIT_S = 300  # a safety net against a hung child only: no result depends on it

# The real command line, with a hook: os.replace kills this very process (SIGKILL) when it would put
# a file named sys.argv[1] in place for the sys.argv[2]-th time, i.e. between the temp file and its rename.
KILL_AT_RENAME = """
import os, signal, sys
name, nth = sys.argv[1], int(sys.argv[2])
real, seen = os.replace, [0]
def replace(src, dst, *a, **k):
    if os.path.basename(os.fspath(dst)) == name:
        seen[0] += 1
        if seen[0] == nth:
            os.kill(os.getpid(), signal.SIGKILL)
    return real(src, dst, *a, **k)
os.replace = replace
from fastv2c.cli import main
sys.exit(main(sys.argv[3:]))
"""


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return write_tree(tmp_path_factory.mktemp("small") / "MSRA", frames=FRAMES, seed=12)


def assert_one_line_error(child: subprocess.Popen, err: str, *phrases: str) -> None:
    """``child`` ended with rc 2 and one line of stderr, no traceback, holding every one of ``phrases``."""
    assert child.returncode == 2, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert all(phrase in err for phrase in phrases), err


def temps(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


# --- a worker killed alone ------------------------------------------------------------------------

def test_a_preprocess_worker_killed_alone_is_one_line_and_the_rerun_resumes(tree, tmp_path):
    store = tmp_path / "store"
    chunks = partial_path(store) / "chunks"
    with reaped(start_slow_preprocess(tree, store, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)) as child:
        deadline = time.monotonic() + WAIT_S
        while not (len(_children(child.pid)) >= 2 and chunks.is_dir() and any(chunks.iterdir())):
            assert child.poll() is None and time.monotonic() < deadline, "the workers never started"
            time.sleep(0.02)
        workers = _children(child.pid)
        os.kill(min(workers), signal.SIGKILL)  # one worker only, as the OOM killer picks one
        _, err = child.communicate(timeout=WAIT_S)
    assert_one_line_error(child, err, "a worker process died", "rerun the same preprocess to resume")
    assert not _survivors(workers)
    done = [c for c in chunks.iterdir() if "tmp" not in c.name]
    assert len(done) < 9 * 17, "phase 1 had finished: the kill did not land while the workers ran"
    assert FrameStore.open(preprocess(tree, store, progress=False)).manifest["frames"] == 9 * 17 * FRAMES


def test_a_synth_worker_killed_alone_is_one_line_not_a_hang(tmp_path):
    """multiprocessing.Pool replaced the killed worker and waited for its lost sequence forever."""
    out = tmp_path / "synth"
    argv = [sys.executable, "-m", "fastv2c", "synth", str(out), "--frames", "150", "--workers", "2", "--subjects",
            "P0", "--gestures", "1", "2", "3", "--quiet"]
    with reaped(subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)) as child:
        deadline = time.monotonic() + WAIT_S
        while True:  # both workers writing their hidden '.<gesture>.partial-<pid>' folders
            workers = {pid: t for pid, t in _children(child.pid).items() if b"spawn_main" in _cmdline(pid)}
            partials = list(out.glob("P0/.*.partial-*"))
            if len(workers) >= 2 and len(partials) >= 2:
                break
            assert child.poll() is None and time.monotonic() < deadline, "the workers never started"
            time.sleep(0.02)
        os.kill(min(workers), signal.SIGKILL)
        _, err = child.communicate(timeout=WAIT_S)
    assert_one_line_error(child, err, "a worker process died", "rerun the same synth to finish")
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=WAIT_S)
    assert done.returncode == 0, done.stderr[-3000:]
    assert sorted(p.name for p in (out / "P0").iterdir()) == ["1", "2", "3"]  # no partial folder left


# --- predict on special files ---------------------------------------------------------------------

@pytest.mark.parametrize("kind, message", [("fifo", "is a FIFO (named pipe), not a regular file"),
                                           ("dev-zero", "(a link to /dev/zero): the depth file is a character device"),
                                           ("directory", "is a directory, not a regular file")])
@pytest.mark.parametrize("suffix", ["_depth.bin", ".npy"])
def test_predict_says_what_a_special_file_is(tmp_path, capsys, kind, message, suffix):
    path = tmp_path / f"000000{suffix}"
    {"fifo": os.mkfifo, "dev-zero": lambda p: os.symlink("/dev/zero", p), "directory": os.mkdir}[kind](path)
    assert main(["predict", str(SHIPPED_MODEL), str(path), "--out", str(tmp_path / "j.json"),
                 "--localizer", "none"]) == 2
    err = capsys.readouterr().err
    assert f"{path}" in err and message in err and "not found" not in err, err
    assert not (tmp_path / "j.json").exists()


# --- who holds a lock -----------------------------------------------------------------------------

def test_a_reader_that_opened_a_store_six_times_is_one_process(tiny_store, tmp_path):
    store = Path(shutil.copytree(tiny_store, tmp_path / "S"))
    code = ("import sys\n"
            "from fastv2c.store.frame_store import FrameStore\n"
            "for _ in range(5):\n"
            "    FrameStore.open(sys.argv[1]).close()\n"
            "held = FrameStore.open(sys.argv[1])\n"
            "print('ready', flush=True)\n"
            "sys.stdin.readline()\n")
    child = subprocess.Popen([sys.executable, "-c", code, str(store)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        with pytest.raises(FolderLocked) as refused:
            folder_lock(store, what="rebuild")
        text = str(refused.value)
        assert f"is locked by pid {child.pid} on host" in text and "processes" not in text, text
    finally:
        child.stdin.close()
        child.wait(WAIT_S)
    folder_lock(store, what="rebuild").release()


# --- synth into a store ---------------------------------------------------------------------------

def test_synth_refuses_to_write_into_a_store_folder(tiny_store, tmp_path):
    from fastv2c.synth.generator import SynthOptions, generate
    store = Path(shutil.copytree(tiny_store, tmp_path / "S"))
    before = {p.name: file_checksum(p) for p in store.iterdir()}
    with pytest.raises(ValueError, match=f"out_dir {store} holds a fastv2c store \\(manifest.json\\)"):
        generate(store, SynthOptions(frames_per_sequence=1), workers=1, progress=False)
    done = subprocess.run([sys.executable, "-m", "fastv2c", "synth", str(store), "--frames", "1", "--format", "nyu",
                           "--quiet"], capture_output=True, text=True, timeout=WAIT_S)
    assert done.returncode != 0 and "holds a fastv2c store" in done.stderr and "Traceback" not in done.stderr
    assert {p.name: file_checksum(p) for p in store.iterdir()} == before  # no P0..P8, no synth.json


# --- temp files a kill left -----------------------------------------------------------------------

def kill_at_rename(name: str, nth: int, *argv) -> None:
    done = subprocess.run([sys.executable, "-c", KILL_AT_RENAME, name, str(nth), *map(str, argv)], cwd=REPO,
                          capture_output=True, text=True, timeout=WAIT_S)
    assert done.returncode == -signal.SIGKILL, done.stderr[-3000:]


TRAIN = ["--grid", "16", "--epochs", "1", "--batch-size", "4", "--eval-frames", "0", "--threads", "2",
         "--no-progress"]


def test_evaluate_all_folds_after_a_kill_leaves_no_temp_file(tiny_store, tmp_path, capsys):
    run = tmp_path / "fold0"
    assert main(["train", str(tiny_store), "--test-subject", "0", "--out", str(run), "--max-steps", "1", *TRAIN]) == 0
    out = tmp_path / "eval"
    args = ["evaluate", str(tmp_path / "fold{k}" / "model.safetensors"), str(tiny_store), "--all-folds",
            "--out", str(out), "--no-progress"]
    kill_at_rename("fold0.json", 1, *args)  # killed with fold 0's results written to their temp file
    assert temps(out) and not (out / "fold0.json").exists()
    assert main(args) == 1  # folds 1..8 have no checkpoint
    assert temps(out) == [] and (out / "fold0.json").is_file() and (out / "all_folds.json").is_file()
    assert "removed 1 temp file(s) a killed run left" in capsys.readouterr().out


def test_train_after_a_kill_mid_checkpoint_leaves_no_temp_file(tiny_store, tmp_path):
    run = tmp_path / "run"
    args = ["train", str(tiny_store), "--test-subject", "0", "--out", str(run), "--max-steps", "4",
            "--checkpoint-every", "2", *TRAIN]
    kill_at_rename("checkpoint.pt", 2, *args)  # the step-2 checkpoint is in place, step 4's is a temp file
    assert [name for name in temps(run) if name.startswith(".checkpoint.pt.")]
    assert main(args + ["--resume"]) == 0
    assert temps(run) == [] and (run / "model.safetensors").is_file()


# --- one rule for threads -------------------------------------------------------------------------

@pytest.mark.parametrize("threads", [0, -1, 10**6, 2.0, True])
@pytest.mark.parametrize("backend", ["numpy", "cpp", "warp"])
def test_every_back_end_refuses_the_same_thread_counts(backend, threads):
    from fastv2c import voxel
    from fastv2c.testing import msra_like_batch
    if backend not in voxel.available_backends():
        pytest.skip(f"{backend} is not available here")
    b = msra_like_batch(2, seed=1)
    message = "threads must be a positive integer of at most 1024, or None for all cores"
    calls = [lambda: voxel.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, backend=backend, threads=threads),
             lambda: voxel.reference_points(b.depth, b.boxes, b.offsets, backend=backend, threads=threads),
             lambda: voxel.occupied_indices(b.depth, b.boxes, b.offsets, b.refs, backend=backend, threads=threads)]
    if backend != "warp":
        image = np.zeros((1, 8, 8), np.float32)
        image[0, 3:5, 3:5] = 300.0
        calls.append(lambda: voxel.segment_hands(image, backend=backend, threads=threads))
    for call in calls:
        with pytest.raises(ValueError, match=message):
            call()


@pytest.mark.parametrize("backend", ["numpy", "cpp", "warp"])
def test_a_good_thread_count_changes_nothing(backend):
    from fastv2c import voxel
    from fastv2c.testing import msra_like_batch
    if backend not in voxel.available_backends():
        pytest.skip(f"{backend} is not available here")
    b = msra_like_batch(3, seed=2)
    one = voxel.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, backend=backend, threads=1)
    default = voxel.voxelize_depth(b.depth, b.boxes, b.offsets, b.refs, backend=backend)
    assert np.array_equal(np.asarray(one), np.asarray(default))
