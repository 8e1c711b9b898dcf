"""Hostile files and killed jobs (issue 14, items 2-4).

A ``_depth.bin``, ``joint.txt`` or center file that is a link to /dev/zero, a FIFO, a directory,
a link loop or far too large, a bad count line and an empty gesture folder each give one error
naming the file, or with ``skip_bad`` a skip counted in frames and listed by file; nothing hangs
or reads without limit. A ``kill -9`` of ``preprocess`` or ``synth`` leaves no worker running.

The old readers hung on a FIFO: every FIFO here is watched by :func:`unblocking`, which ends such
a wait (the test then fails instead of hanging). They read a link to /dev/zero until the kernel
killed them: those cases run in a child process with a capped address space (:func:`run_capped`).
"""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from fastv2c.cli import main
from fastv2c.datasets import msra
from fastv2c.store.centers import read_center_dir, read_centers
from fastv2c.datasets import msra_format as mf
from fastv2c.datasets.msra_format import GESTURES, SUBJECTS
from fastv2c.store.build import preprocess
from fastv2c.store.frame_store import FrameStore, partial_path
from test_msra_reader import write_tree

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="FIFOs, /dev/zero and /proc are Linux's")

REPO = Path(__file__).resolve().parents[1]
FRAMES = 3  # per sequence of the test tree
#: Address space of a child that reads a link to /dev/zero: far above the ~300 MB a run needs.
CAP_BYTES = 2 << 30
#: Generous bound on how long killed workers may take to go (they get SIGKILL at once).
KILL_WAIT_S = 120


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return write_tree(tmp_path_factory.mktemp("hostile") / "MSRA", frames=FRAMES, seed=14)


def copy_sequence(tree: Path, tmp_path: Path, subject: int = 3, gesture: int = 10) -> msra.Sequence:
    """A copy of one gesture folder of ``tree`` under ``tmp_path``, as a :class:`~fastv2c.datasets.msra.Sequence`."""
    folder = tmp_path / "seq"
    shutil.copytree(tree / SUBJECTS[subject] / GESTURES[gesture], folder)
    return msra.Sequence(subject, gesture, folder)


def copy_tree(tree: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(tree, tmp_path / "MSRA"))


@contextmanager
def unblocking(*fifos):
    """Should anything open one of ``fifos`` to read (the old readers did, and hung), open it to write
    and close it again, so that the reader sees end-of-file and the test fails instead of hanging."""
    stop = threading.Event()

    def release():
        while not stop.is_set():
            for fifo in fifos:
                try:
                    os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))  # ENXIO while no reader waits
                except OSError:
                    pass
            time.sleep(0.01)

    thread = threading.Thread(target=release, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


_CAPPED = f"""
import resource, runpy, sys
resource.setrlimit(resource.RLIMIT_AS, ({CAP_BYTES}, {CAP_BYTES}))
args = sys.argv[1:]
if args[0] == "-m":
    sys.argv = args[1:]
    runpy.run_module(args[1], run_name="__main__", alter_sys=True)
else:
    sys.argv = args
    runpy.run_path(args[0], run_name="__main__")
"""


def run_capped(args: list[str]) -> subprocess.CompletedProcess:
    """``python args...`` (a script, or ``-m module ...``) in a child whose address space is capped at
    :data:`CAP_BYTES`, so that an unbounded read ends in MemoryError, not in the kernel's OOM killer."""
    return subprocess.run([sys.executable, "-c", _CAPPED, *args], cwd=REPO, capture_output=True, text=True)


# ---------------------------------------------------------------------------------------------
# What each hostile file is, and the error that must name it

def make_link_loop(path: Path) -> None:
    partner = path.with_name(path.name + ".loop")
    os.symlink(partner.name, path)
    os.symlink(path.name, partner)


def make_sparse(path: Path, size: int, head: bytes = b"") -> None:
    """A file of ``size`` bytes that costs no disk (a hole after ``head``)."""
    with open(path, "wb") as f:
        f.write(head)
        f.truncate(size)


HOSTILE = {  # case -> (make it in place of a file, the error's type, what the error must say)
    "dev-zero": (lambda p: os.symlink("/dev/zero", p), ValueError, "a link to /dev/zero.*character device"),
    "fifo": (os.mkfifo, ValueError, r"FIFO \(named pipe\), not a regular file"),
    "directory": (lambda p: p.mkdir(), ValueError, "is a directory, not a regular file"),
    "link-loop": (make_link_loop, ValueError, "a loop of symbolic links"),
}


def replace_with(path: Path, case: str) -> None:
    """Put the hostile thing ``case`` where the file ``path`` was."""
    path.unlink()
    if case == "oversized-bin":
        make_sparse(path, mf.MAX_DEPTH_BIN_BYTES + 1)
    else:
        HOSTILE[case][0](path)


def error_for(case: str) -> tuple[type, str]:
    if case == "oversized-bin":
        return ValueError, "bytes, more than the .* it may have"
    return HOSTILE[case][1:]


BIN_CASES = ["fifo", "directory", "link-loop", "oversized-bin"]  # dev-zero: test_depth_file_linked_to_dev_zero


# ---------------------------------------------------------------------------------------------
# Item 2 and 4: depth files

@pytest.mark.parametrize("case", BIN_CASES)
def test_hostile_depth_file_is_named_or_skipped(tree, tmp_path, case):
    seq = copy_sequence(tree, tmp_path)
    path = seq.path / "000001_depth.bin"
    replace_with(path, case)
    kind, message = error_for(case)
    with unblocking(path):
        with pytest.raises(kind, match=re.escape(str(path)) + ".*" + message):
            mf.read_depth_bin(path)
        with pytest.raises(kind, match=re.escape(str(path)) + ".*" + message):
            msra.read_sequence(seq)
        data = msra.read_sequence(seq, skip_bad=True)
    assert list(data.frame) == [0, 2] and data.count == FRAMES
    assert [(s.files, s.frames) for s in data.skipped] == [((str(path),), 1)]


def test_depth_file_linked_to_dev_zero(tree, tmp_path):
    """Read in a capped child: the old reader read /dev/zero until memory ran out."""
    seq = copy_sequence(tree, tmp_path)
    path = seq.path / "000001_depth.bin"
    replace_with(path, "dev-zero")
    code = f"""
import json
from pathlib import Path
from fastv2c.datasets import msra, msra_format as mf
seq = msra.Sequence(3, 10, Path({str(seq.path)!r}))
out = {{}}
for name, call in [("bin", lambda: mf.read_depth_bin({str(path)!r})), ("seq", lambda: msra.read_sequence(seq))]:
    try:
        call()
        out[name] = "no error"
    except Exception as exc:
        kind = "ValueError" if isinstance(exc, ValueError) else type(exc).__name__  # or its skippable subclass
        out[name] = f"{{kind}}: {{exc}}"
data = msra.read_sequence(seq, skip_bad=True)
out["skip"] = [list(data.frame.tolist()), [[list(s.files), s.frames] for s in data.skipped]]
print(json.dumps(out))
"""
    script = tmp_path / "zero.py"
    script.write_text(code)
    done = run_capped([str(script)])
    assert done.returncode == 0, done.stderr[-2000:]
    out = json.loads(done.stdout.splitlines()[-1])
    for name in ("bin", "seq"):
        assert re.match(r"ValueError: " + re.escape(str(path)) + ".*" + HOSTILE["dev-zero"][2], out[name]), out[name]
    assert out["skip"] == [[0, 2], [[[str(path)], 1]]]


def test_header_claiming_a_huge_image_is_refused(tmp_path):
    path = tmp_path / "000000_depth.bin"
    path.write_bytes(np.array([65536, 65536, 0, 0, 1, 1], "<u4").tobytes() + np.float32(300).tobytes())
    with pytest.raises(ValueError, match=re.escape(str(path)) + r": header gives a 65536 x 65536 image, more than"):
        mf.read_depth_bin(path)
    with pytest.raises(ValueError, match="MAX_IMAGE_PIXELS"):  # and it is never written
        mf.encode_depth_bin(np.ones((1, 1), np.float32), np.array([0, 0, 1, 1]), width=8192, height=4096)


def test_symlinked_trees_and_files_keep_working(tree, tmp_path):
    """Links are normal in data trees: a linked root, gesture folder, depth file and joint.txt all read."""
    seq = copy_sequence(tree, tmp_path)
    linked = tmp_path / "linked"
    linked.mkdir()
    for name in os.listdir(seq.path):
        os.symlink(seq.path / name, linked / name)
    want = msra.read_sequence(seq)
    got = msra.read_sequence(msra.Sequence(seq.subject, seq.gesture, linked))
    assert got.depth.tobytes() == want.depth.tobytes() and np.array_equal(got.joints, want.joints)
    assert not got.skipped
    root_link = tmp_path / "root-link"
    os.symlink(tree, root_link)
    assert len(msra.read_msra(root_link)) == 9 * 17 * FRAMES


# ---------------------------------------------------------------------------------------------
# Item 2 and 4: joint.txt

def _rows(path: Path) -> str:
    return "".join(path.read_text().splitlines(keepends=True)[1:])


JOINT_CASES = {  # case -> (write it over joint.txt given its rows, what the error must say)
    "no-count-line": (lambda p, rows: p.write_text(rows), "line 1 must be the frame count"),
    "empty-file": (lambda p, rows: p.write_bytes(b""), "empty file"),
    "blank-count-line": (lambda p, rows: p.write_text("\n" + rows), r"line 1 must be the frame count .*got ''"),
    "float-count": (lambda p, rows: p.write_text(f"{FRAMES}.0\n" + rows), "digits only.*'3.0'"),
    "negative-count": (lambda p, rows: p.write_text("-1\n" + rows), "negative frame count -1"),
    "bom": (lambda p, rows: p.write_bytes(b"\xef\xbb\xbf" + f"{FRAMES}\n{rows}".encode()), "byte-order mark"),
    "binary": (lambda p, rows: p.write_bytes(bytes(np.random.default_rng(3).integers(128, 256, 300, np.uint8))),
               "non-ASCII bytes"),
    "overflow-count": (lambda p, rows: p.write_text("9" * 25 + "\n" + rows), "more than the 1,000,000"),
    "oversized": (lambda p, rows: make_sparse(p, 1 << 20, f"{FRAMES}\n{rows}".encode()),
                  "bytes is more than a joint.txt of 3 frames may have"),
    "dev-zero": (lambda p, rows: os.symlink("/dev/zero", p), HOSTILE["dev-zero"][2]),
    "fifo": (lambda p, rows: os.mkfifo(p), HOSTILE["fifo"][2]),
    "directory": (lambda p, rows: p.mkdir(), HOSTILE["directory"][2]),
    "link-loop": (lambda p, rows: make_link_loop(p), HOSTILE["link-loop"][2]),
}


def spoil_joint_txt(folder: Path, case: str) -> Path:
    path = folder / mf.JOINT_FILE
    rows = _rows(path)
    path.unlink()
    JOINT_CASES[case][0](path, rows)
    return path


@pytest.mark.parametrize("case", sorted(JOINT_CASES))
def test_hostile_joint_txt_is_named_or_skips_its_sequence(tree, tmp_path, case):
    seq = copy_sequence(tree, tmp_path)
    path = spoil_joint_txt(seq.path, case)
    named = re.escape(str(path)) + ".*" + JOINT_CASES[case][1]
    with unblocking(path):
        with pytest.raises(ValueError, match=named):
            msra.joint_count(seq)  # what preprocess reads first, for every sequence
        with pytest.raises(ValueError, match=named):
            msra.read_sequence(seq)
        data = msra.read_sequence(seq, skip_bad=True)
    assert len(data) == 0
    assert [(s.files, s.frames) for s in data.skipped] == [((str(path),), FRAMES)]
    assert "whole sequence skipped, 3 frame(s)" in data.skipped[0].message


def test_missing_joint_txt_and_empty_gesture_folder(tree, tmp_path):
    seq = copy_sequence(tree, tmp_path)
    (seq.path / mf.JOINT_FILE).unlink()
    with pytest.raises(FileNotFoundError, match=re.escape(str(seq.path / mf.JOINT_FILE)) + ": missing joint.txt"):
        msra.read_sequence(seq)
    data = msra.read_sequence(seq, skip_bad=True)
    assert len(data) == 0 and [(s.files, s.frames) for s in data.skipped] == [((str(seq.path / "joint.txt"),), 3)]
    for name in os.listdir(seq.path):
        (seq.path / name).unlink()
    for call in (msra.joint_count, msra.read_sequence):
        with pytest.raises(FileNotFoundError, match=re.escape(str(seq.path)) + ": empty gesture folder"):
            call(seq)
    data = msra.read_sequence(seq, skip_bad=True)
    assert len(data) == 0 and [(s.files, s.frames) for s in data.skipped] == [((str(seq.path),), 0)]


def test_a_bad_joint_line_costs_one_frame_and_one_record(tree, tmp_path):
    """The old reader recorded a frame with a NaN joint line twice (the line, then 'no valid joints')."""
    seq = copy_sequence(tree, tmp_path)
    path = seq.path / mf.JOINT_FILE
    lines = path.read_text().splitlines()
    lines[2] = " ".join(["nan"] * 63)
    path.write_text("\n".join(lines) + "\n")
    data = msra.read_sequence(seq, skip_bad=True)
    assert list(data.frame) == [0, 2]
    assert [(s.files, s.frames) for s in data.skipped] == [((str(path),), 1)]


# ---------------------------------------------------------------------------------------------
# Item 2: center files

CENTER_CASES = {**{k: (v[0], v[2]) for k, v in HOSTILE.items() if k != "dev-zero"},
                "oversized": (lambda p: make_sparse(p, 1 << 20, b"1 2 300\n1 2 300\n"), "more than the .* it may have")}


@pytest.mark.parametrize("case", sorted(CENTER_CASES))
def test_hostile_center_file_is_named(tmp_path, case):
    path = tmp_path / "centers.txt"
    CENTER_CASES[case][0](path)
    with unblocking(path):
        with pytest.raises(ValueError, match=re.escape(str(path)) + ".*" + CENTER_CASES[case][1]):
            read_centers(path, expected=2)
        with pytest.raises(ValueError, match=re.escape(str(path)) + ".*" + CENTER_CASES[case][1]):
            read_center_dir(tmp_path, [1, 1])  # the folder's centers.txt


def test_center_file_linked_to_dev_zero(tmp_path):
    path = tmp_path / "centers.txt"
    os.symlink("/dev/zero", path)
    with pytest.raises(ValueError, match=re.escape(str(path)) + ".*" + HOSTILE["dev-zero"][2]):
        read_centers(path)


# ---------------------------------------------------------------------------------------------
# Item 4 through the command line: one line naming the file, or a skip the manifest counts in frames

def _cli_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err


@pytest.mark.parametrize("case", BIN_CASES)
def test_preprocess_names_a_hostile_depth_file(tree, tmp_path, capsys, case):
    root = copy_tree(tree, tmp_path)
    path = root / "P0" / "1" / "000001_depth.bin"
    replace_with(path, case)
    with unblocking(path):
        err = _cli_error(capsys, ["preprocess", str(root), str(tmp_path / "store"), "--workers", "2", "--quiet"])
    assert re.search(re.escape(str(path)) + ".*" + error_for(case)[1], err), err


# dev-zero: in the skip-bad run below (the old reader's own error was "missing"); no-count-line,
# blank-count-line and negative-count: the old preprocess named those already.
STRICT_JOINT_CASES = sorted(set(JOINT_CASES) - {"dev-zero", "no-count-line", "blank-count-line", "negative-count"})


@pytest.mark.parametrize("case", STRICT_JOINT_CASES + ["empty-folder"])
def test_preprocess_names_a_hostile_joint_txt(tree, tmp_path, capsys, case):
    root = copy_tree(tree, tmp_path)
    folder = root / "P4" / "5"
    if case == "empty-folder":
        shutil.rmtree(folder)
        folder.mkdir()
        path, message = folder, "empty gesture folder"
    else:
        path, message = spoil_joint_txt(folder, case), JOINT_CASES[case][1]
    with unblocking(path):
        err = _cli_error(capsys, ["preprocess", str(root), str(tmp_path / "store"), "--workers", "2", "--quiet"])
    assert re.search(re.escape(str(path)) + ".*" + message, err), err


def test_preprocess_skip_bad_counts_frames_and_lists_files(tree, tmp_path):
    """Every hostile case at once, through ``python -m fastv2c preprocess --skip-bad`` in a capped child."""
    root = copy_tree(tree, tmp_path)
    bins = {case: root / "P0" / GESTURES[g] / "000001_depth.bin" for g, case in enumerate(["dev-zero", *BIN_CASES])}
    for case, path in bins.items():
        replace_with(path, case)
    joints = {case: spoil_joint_txt(root / "P1" / GESTURES[g], case) for g, case in enumerate(sorted(JOINT_CASES))}
    (root / "P2" / "1" / mf.JOINT_FILE).unlink()
    empty = root / "P2" / "2"
    shutil.rmtree(empty)
    empty.mkdir()
    store = tmp_path / "store"
    fifos = [p for p in [*bins.values(), *joints.values()] if p.is_fifo()]
    with unblocking(*fifos):
        done = run_capped(["-m", "fastv2c", "preprocess", str(root), str(store), "--skip-bad", "--workers", "2",
                           "--quiet"])
    assert done.returncode == 0, done.stderr[-3000:]
    manifest = FrameStore.open(store).manifest
    lost = len(bins) + FRAMES * (len(joints) + 1)  # one frame a bad depth file, a whole sequence a bad joint.txt
    assert manifest["frames"] == 9 * 17 * FRAMES - lost - FRAMES  # the emptied folder's frames are gone, not skipped
    assert manifest["skipped"] == lost
    listed = set(manifest["skipped_files"])
    want = {str(p) for p in [*bins.values(), *joints.values(), root / "P2" / "1" / mf.JOINT_FILE, empty]}
    assert listed == want and manifest["skipped_files_total"] == len(want)
    assert f"{lost} skipped" in done.stdout


# ---------------------------------------------------------------------------------------------
# Item 3: pool workers end with their parent

def test_pool_workers_get_the_parent_death_signal():
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from fastv2c.workers import dies_with_parent, parent_death_signal

    with ProcessPoolExecutor(max_workers=1, **dies_with_parent()) as pool:  # preprocess's pool (fork)
        assert pool.submit(parent_death_signal).result() == signal.SIGKILL
    with mp.get_context("spawn").Pool(1, **dies_with_parent()) as pool:  # synth's pool
        assert pool.apply(parent_death_signal) == signal.SIGKILL
    # a fork server in between (Python 3.14's default): the worker's parent is the server, not us
    with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("forkserver"), **dies_with_parent()) as pool:
        assert pool.submit(parent_death_signal).result() == signal.SIGKILL


def test_a_worker_whose_parent_is_already_gone_exits():
    from fastv2c.workers import end_with_parent

    gone = subprocess.Popen(["true"])
    gone.wait()  # a parent that has died (and been reaped) before its worker started
    code = f"from fastv2c.workers import end_with_parent; end_with_parent({gone.pid}); print('still running')"
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert done.returncode == 1 and "still running" not in done.stdout
    end_with_parent(os.getppid())  # the right parent: returns (and arms the signal here, harmlessly)


def _proc_stat(pid: int) -> tuple[str, int, int] | None:
    """``(state, parent pid, start time)`` of a live process, None once it is gone or a zombie."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # after "pid (comm) "
    if fields[0] in ("Z", "X"):
        return None
    return fields[0], int(fields[1]), int(fields[19])


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ")
    except OSError:
        return b""


def _children(pid: int) -> dict[int, int]:
    """``{child pid: start time}`` of the live children of ``pid``."""
    out = {}
    for name in os.listdir("/proc"):
        if name.isdigit() and (st := _proc_stat(int(name))) is not None and st[1] == pid:
            out[int(name)] = st[2]
    return out


def _survivors(children: dict[int, int]) -> list[str]:
    """The processes of ``children`` still running (same pid and start time), with their command lines."""
    out = []
    for pid, start in children.items():
        st = _proc_stat(pid)
        if st is not None and st[2] == start:
            out.append(f"{pid} ({st[0]}, parent {st[1]}): {_cmdline(pid)[:200].decode(errors='replace')}")
    return out


#: The real command line, its preprocess workers slowed to 0.2 s a sequence so that phase 1 is still
#: running when a test kills something.
SLOW_PREPROCESS = ("import sys, time\n"
                   "import fastv2c.store.build as p\n"
                   "real = p.process_sequence\n"
                   "def slow(*args):\n"
                   "    time.sleep(0.2)\n"
                   "    return real(*args)\n"
                   "p.process_sequence = slow\n"
                   "from fastv2c.cli import main\n"
                   "sys.exit(main(sys.argv[1:]))\n")


def start_slow_preprocess(tree, store, **streams) -> subprocess.Popen:
    """``fastv2c preprocess TREE STORE --workers 2`` in a child process, with :data:`SLOW_PREPROCESS`'s workers."""
    return subprocess.Popen([sys.executable, "-c", SLOW_PREPROCESS, "preprocess", str(tree), str(store), "--workers",
                             "2", "--quiet"], cwd=REPO, **streams)


@contextmanager
def reaped(child: subprocess.Popen):
    """``child`` for the ``with`` block; killed and waited for if it still runs when the block ends."""
    try:
        yield child
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()


def kill_parent_and_check_workers(child: subprocess.Popen, workers: int, ready) -> None:
    """Wait for ``workers`` children of ``child`` and ``ready()``, ``kill -9`` it, and see every child end."""
    deadline = time.monotonic() + KILL_WAIT_S
    while True:
        assert child.poll() is None, f"the job ended (status {child.returncode}) before it could be killed"
        assert time.monotonic() < deadline, "the job's workers never all started"
        kids = _children(child.pid)
        if len(kids) >= workers and ready():
            break
        time.sleep(0.02)
    os.kill(child.pid, signal.SIGKILL)
    child.wait()
    assert child.returncode == -signal.SIGKILL
    try:
        while _survivors(kids) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = _survivors(kids)
        assert not left, "workers outlived their killed parent:\n" + "\n".join(left)
    finally:
        for pid in kids:  # ours: started by the job this test started
            if _survivors({pid: kids[pid]}):
                os.kill(pid, signal.SIGKILL)


def test_kill_9_of_preprocess_leaves_no_worker(tree, tmp_path):
    store = tmp_path / "store"
    chunks = partial_path(store) / "chunks"
    with reaped(start_slow_preprocess(tree, store, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)) as child:
        kill_parent_and_check_workers(child, 2, lambda: chunks.is_dir() and any(chunks.iterdir()))
    done = [c for c in chunks.iterdir() if "tmp" not in c.name]
    assert len(done) < 9 * 17, "phase 1 had finished: the kill did not land while the workers ran"
    # Nothing of the killed run holds on: a rerun resumes and finishes.
    assert FrameStore.open(preprocess(tree, store, progress=False)).manifest["frames"] == 9 * 17 * FRAMES


def test_kill_9_of_synth_leaves_no_worker(tmp_path):
    """Killed mid-sequence: a sequence of 5,000 frames takes each worker minutes, far past the wait.

    (The old synth workers did end, but only once their sequence was done and they found no one to
    give it to; with the full set's ~500 frames a sequence that is minutes of CPU each.)"""
    out = tmp_path / "synth"
    child = subprocess.Popen([sys.executable, "-m", "fastv2c", "synth", str(out), "--frames", "5000", "--workers",
                              "2", "--quiet"], cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def both_workers_writing() -> bool:  # each worker fills a hidden '.<gesture>.partial-<pid>' folder
        partials = list(out.glob("P*/.*.partial-*"))
        return len(partials) >= 2 and all(any(p.iterdir()) for p in partials)

    with reaped(child):
        kill_parent_and_check_workers(child, 2, both_workers_writing)
