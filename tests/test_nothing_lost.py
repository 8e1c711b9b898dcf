"""Nothing lost, round two (issue 24, items 1, 2, 4, 6, 8 and 13), with real processes and real file systems.

- ``--overwrite`` builds the new store (voxel output, training run) first and replaces the old one
  only once the new one is complete; a refused run leaves the old one as it was.
- A held lock file that is deleted, or replaced while it is taken, lets no second writer in.
- A full or read-only disk is a one-line error naming the path (rc 2), never a SIGBUS or a traceback.
  Real bounded file systems come from a private mount namespace (``unshare --user --mount`` and a
  tmpfs of a few MB, or a read-only bind mount), so nothing is mounted for anyone else and nothing
  outlives the test; where the machine cannot do that those tests skip with the reason, and the
  variants that inject the errno at the one write call (``fastv2c.files.write_all``) always run.
- ``train``'s loader workers die with it on a ``kill -9``; ``--max-steps`` and Ctrl-C leave a
  checkpoint that ``--resume`` continues to the very weights of a straight run; every printed path
  names a current file.

Waits on child processes poll with a generous deadline (:data:`CHILD_WAIT_S`) that only guards
against a hang; no result depends on how fast anything runs.
"""

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from fastv2c.cli import main
from fastv2c.store.frame_store import FrameStore, partial_path, read_manifest
from fastv2c.files import FolderLocked, file_checksum, folder_lock, lock_file_for
from fastv2c.nn.weights import load_checkpoint

CHILD_WAIT_S = 600  # only a safety net against a hung child: no result depends on it
TRAIN = ["--grid", "16", "--batch-size", "4", "--eval-frames", "0", "--threads", "2", "--no-progress"]


# --- helpers --------------------------------------------------------------------------------------

def replaced_path(folder: Path) -> Path:
    """Where an overwrite keeps the old folder until the new one is in place (fastv2c.files.replaced_path)."""
    return folder.with_name(f".{folder.name}.replaced")


def msra_tree(tiny_store) -> Path:
    return Path(tiny_store).parent / "msra"


@pytest.fixture
def store(tiny_store, tmp_path):
    """A private copy of the session's tiny store (tests change it)."""
    return Path(shutil.copytree(tiny_store, tmp_path / "S"))


def run_cli(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "fastv2c", *map(str, args)], capture_output=True, text=True,
                          timeout=CHILD_WAIT_S, **kw)


def snapshot(folder: Path) -> dict:
    """relative name -> checksum of every file under ``folder``."""
    return {str(p.relative_to(folder)): file_checksum(p) for p in sorted(folder.rglob("*")) if p.is_file()}


def one_line_error(stderr: str, command: str) -> str:
    """The single line of a refusal (no traceback, nothing else), checked and returned."""
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"fastv2c {command}: error: "), stderr
    return lines[0]


def weights_of(path: Path) -> dict:
    from safetensors.torch import load_file
    return load_file(str(path))


def assert_same_weights(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        assert torch.equal(a[name], b[name]), name  # bit for bit, not within a tolerance


def printed_paths(stdout: str) -> dict:
    """``{"checkpoint": Path, "weights": Path, "log": Path}`` from train's summary lines."""
    found = {}
    for line in stdout.splitlines():
        key, _, value = line.partition(":")
        if key in ("checkpoint", "weights", "log") and value.strip():
            found[key] = Path(value.strip())
    return found


def _namespace_skip_reason() -> str | None:
    if shutil.which("unshare") is None:
        return "no unshare(1) on this machine"
    probe = subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "true"], capture_output=True, text=True)
    if probe.returncode != 0:
        return f"no private mount namespace here (unshare --user --mount: {probe.stderr.strip()})"
    return None


NAMESPACE_SKIP = _namespace_skip_reason()
bounded_fs = pytest.mark.skipif(NAMESPACE_SKIP is not None, reason=str(NAMESPACE_SKIP))


def run_on_mount(mount: str, where: Path, argv: list, *, source: Path | None = None) -> subprocess.CompletedProcess:
    """Run ``argv`` in a private mount namespace where ``where`` is a real bounded file system.

    ``mount``: ``"tmpfs:SIZE"`` (an empty tmpfs of SIZE, e.g. ``2m``) or ``"ro"`` (``source`` bind-mounted
    read-only). Afterwards the namespace's listing of ``where`` (``find -printf '%P'``) goes to stdout
    after a ``--- listing`` line, since the mount ends with the namespace.
    """
    where.mkdir(parents=True, exist_ok=True)
    if mount == "ro":
        setup = 'mount --bind "$SRC" "$DST" && mount -o remount,bind,ro "$DST"'
    else:
        setup = f'mount -t tmpfs -o size={mount.split(":")[1]} tmpfs "$DST"'
    script = f'{setup} || exit 99; "$@"; rc=$?; echo "--- listing"; find "$DST" -printf "%P\\n"; exit $rc'
    env = dict(os.environ, SRC=str(source or ""), DST=str(where))
    return subprocess.run(["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", script, "sh",
                           *map(str, argv)], capture_output=True, text=True, env=env, timeout=CHILD_WAIT_S)


def split_listing(stdout: str) -> tuple[str, set]:
    out, _, listing = stdout.partition("--- listing\n")
    return out, {line for line in listing.splitlines() if line}


# --- item 1: --overwrite replaces only once the new one is complete -------------------------------

def _bad_file_tree(tiny_store, tmp_path) -> Path:
    tree = Path(shutil.copytree(msra_tree(tiny_store), tmp_path / "bad_tree"))
    victim = sorted(tree.rglob("*_depth.bin"))[5]
    victim.write_bytes(victim.read_bytes()[:10])  # truncated: its header promises more pixels
    return tree


def _other_partial(tiny_store, tmp_path, store) -> Path:
    partial = partial_path(store)
    partial.mkdir()
    (partial / "job.json").write_text(json.dumps({"spec": {"format": "fastv2c-store", "cube_mm": 150.0}}))
    return msra_tree(tiny_store)


@pytest.mark.parametrize("cause", ["no such tree", "a bad file", "a .partial of other settings"])
def test_a_refused_overwrite_leaves_the_old_store_as_it_was(cause, store, tiny_store, tmp_path):
    """Before: --overwrite deleted STORE first, so each of these left no store at all."""
    tree = {"no such tree": lambda: tmp_path / "no" / "such" / "tree",
            "a bad file": lambda: _bad_file_tree(tiny_store, tmp_path),
            "a .partial of other settings": lambda: _other_partial(tiny_store, tmp_path, store)}[cause]()
    before = snapshot(store)
    result = run_cli("preprocess", tree, store, "--overwrite", "--workers", "1", "--no-progress")
    assert result.returncode == 2
    one_line_error(result.stderr, "preprocess")
    assert snapshot(store) == before
    with FrameStore.open(store, verify=True) as opened:
        assert len(opened) == 153
    assert not replaced_path(store).exists()


def test_overwrite_replaces_the_store_whole(store, tiny_store, tmp_path):
    tree = Path(shutil.copytree(msra_tree(tiny_store), tmp_path / "moved_tree"))
    assert read_manifest(store)["source"] != str(tree.resolve())
    result = run_cli("preprocess", tree, store, "--overwrite", "--workers", "1", "--no-progress")
    assert result.returncode == 0, result.stderr
    assert read_manifest(store)["source"] == str(tree.resolve())  # the new store, all of it
    with FrameStore.open(store, verify=True) as opened:
        assert len(opened) == 153
    assert not replaced_path(store).exists() and not partial_path(store).exists()


def test_a_replacement_killed_between_its_renames_is_finished_by_a_rerun(store, tiny_store, tmp_path, monkeypatch):
    """Killed after the old store went aside but before the new one took its name: the old store is
    kept aside (and named by the error), the new one complete in STORE.partial; a rerun finishes."""
    import fastv2c.files as files

    real_rename = os.rename

    def killed_after_the_first_rename(src, dst):
        if (Path(src), Path(dst)) == (partial_path(store), store):
            assert replaced_path(store).is_dir()  # the old store went aside first
            raise KeyboardInterrupt  # as a kill would stop it here
        real_rename(src, dst)

    monkeypatch.setattr(files.os, "rename", killed_after_the_first_rename)
    old_created = read_manifest(store)["created"]
    with pytest.raises(KeyboardInterrupt):
        from fastv2c.store.build import preprocess
        preprocess(msra_tree(tiny_store), store, overwrite=True, workers=1, progress=False)
    monkeypatch.setattr(files.os, "rename", real_rename)
    assert not store.exists()
    assert read_manifest(replaced_path(store))["created"] == old_created
    with pytest.raises(FileNotFoundError, match=r"\.S\.replaced holds the store an interrupted rebuild"):
        read_manifest(store)
    result = run_cli("preprocess", msra_tree(tiny_store), store, "--overwrite", "--workers", "1", "--no-progress")
    assert result.returncode == 0, result.stderr
    with FrameStore.open(store, verify=True):
        pass
    assert not replaced_path(store).exists() and not partial_path(store).exists()


def test_a_refused_voxelize_overwrite_keeps_the_old_output(store, tmp_path):
    """Before: voxelize --overwrite deleted OUT, then found the NaN reference points and stopped."""
    out = tmp_path / "vox"
    assert run_cli("voxelize", store, out, "--grid", "16", "--no-progress").returncode == 0
    with FrameStore.open(store) as opened:
        holes = np.array(opened.refs)
        holes[3] = np.nan
        opened.save_refs("holes", holes)
    before = snapshot(out)
    result = run_cli("voxelize", store, out, "--grid", "16", "--refs", "holes", "--overwrite", "--no-progress")
    assert result.returncode == 2
    assert "invalid (NaN)" in one_line_error(result.stderr, "voxelize")
    assert snapshot(out) == before
    again = run_cli("voxelize", store, out, "--grid", "16", "--augment", "--overwrite", "--no-progress")
    assert again.returncode == 0, again.stderr
    assert json.loads((out / "manifest.json").read_text())["augment"] is not None  # replaced whole
    assert not replaced_path(out).exists()


def test_voxelize_overwrite_replaces_only_its_own_output(store, tmp_path):
    """Before: --overwrite deleted whatever folder OUT named, a user's own files included."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    result = run_cli("voxelize", store, mine, "--grid", "16", "--overwrite", "--no-progress")
    assert result.returncode == 2
    assert "is not a voxel output" in one_line_error(result.stderr, "voxelize")
    assert (mine / "notes.txt").read_text() == "keep me"


# --- item 2: a run folder that holds a run ---------------------------------------------------------

def _train_cli(store, out, *extra) -> tuple[int, str, str]:
    """In-process ``fastv2c train`` (captured): (rc, stdout, stderr)."""
    import contextlib
    import io
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = main(["train", str(store), "--test-subject", "4", "--out", str(out), *TRAIN, *map(str, extra)])
    return rc, stdout.getvalue(), stderr.getvalue()


def _run_state(out: Path) -> dict:
    return {name: file_checksum(out / name) for name in ("metrics.jsonl", "checkpoint.pt", "model.safetensors")}


def test_train_into_a_run_folder_is_refused_and_overwrite_replaces_it_whole(tiny_store, tmp_path):
    """Before: the second run silently replaced the log and the weights and kept the old checkpoint."""
    out = tmp_path / "run"
    assert _train_cli(tiny_store, out, "--epochs", "1")[0] == 0  # a finished run: 34 steps, all three files
    before = _run_state(out)
    rc, _, err = _train_cli(tiny_store, out, "--max-steps", "3")
    assert rc == 2
    line = one_line_error(err, "train")
    assert "holds a run" in line and "--resume" in line and "--overwrite" in line
    assert _run_state(out) == before
    rc, _, err = _train_cli(tiny_store, out, "--max-steps", "3", "--resume", "--overwrite")
    assert rc == 2 and "pass one of them" in one_line_error(err, "train")
    rc, stdout, err = _train_cli(tiny_store, out, "--max-steps", "3", "--overwrite")
    assert rc == 0, err
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["event"] for r in records if "event" in r] == ["start", "final"]  # the new run's log only
    assert max(r["step"] for r in records) == 3
    state = load_checkpoint(out / "checkpoint.pt")
    assert state["position"]["step"] == 3
    assert_same_weights(weights_of(out / "model.safetensors"), {k: v for k, v in state["model"].items()})
    assert not replaced_path(out).exists()
    assert set(printed_paths(stdout)) == {"checkpoint", "weights", "log"}


def test_an_overwrite_keeps_the_old_run_until_the_new_one_has_a_checkpoint(tiny_store, tmp_path, monkeypatch):
    import fastv2c.train.checkpoint as ckpt
    out = tmp_path / "run"
    assert _train_cli(tiny_store, out, "--epochs", "1")[0] == 0
    before = _run_state(out)

    def disk_full(path, state):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(ckpt, "save_checkpoint", disk_full)
    rc, _, err = _train_cli(tiny_store, out, "--max-steps", "2", "--overwrite")
    assert rc == 2 and "No space left on device" in one_line_error(err, "train")
    assert _run_state(replaced_path(out)) == before  # the old run, whole, aside
    rc, _, err = _train_cli(tiny_store, out, "--max-steps", "2", "--overwrite")  # the same failure again ...
    assert rc == 2 and _run_state(replaced_path(out)) == before  # ... still keeps the first run, not its leftovers
    monkeypatch.undo()
    assert _train_cli(tiny_store, out, "--max-steps", "2", "--overwrite")[0] == 0
    assert load_checkpoint(out / "checkpoint.pt")["position"]["step"] == 2
    assert not replaced_path(out).exists()

def test_an_overwrite_keeps_the_folds_localizer_weights(tiny_store, tmp_path, monkeypatch):
    """evaluate's protocol trains loc-foldK.safetensors into the run folder; replacing the run whole
    used to delete it with the old run, even when the replacement failed twice."""
    import fastv2c.train.checkpoint as ckpt
    out = tmp_path / "run"
    assert _train_cli(tiny_store, out, "--max-steps", "2")[0] == 0
    (out / "loc-fold4.safetensors").write_bytes(b"localizer")

    def disk_full(path, state):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))

    monkeypatch.setattr(ckpt, "save_checkpoint", disk_full)
    for _ in range(2):
        assert _train_cli(tiny_store, out, "--max-steps", "2", "--overwrite")[0] == 2
        assert b"localizer" in [(folder / "loc-fold4.safetensors").read_bytes() for folder in (out, replaced_path(out))
                                if (folder / "loc-fold4.safetensors").exists()]
    monkeypatch.undo()
    assert _train_cli(tiny_store, out, "--max-steps", "2", "--overwrite")[0] == 0
    assert (out / "loc-fold4.safetensors").read_bytes() == b"localizer" and not replaced_path(out).exists()


@pytest.mark.parametrize("overwrite", [False, True])
def test_train_refuses_a_folder_that_holds_a_users_files(overwrite, tiny_store, tmp_path):
    """Before: a new run was written beside the user's files, and --overwrite then deleted them all."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("precious\n")
    if overwrite:  # a run already there too: --overwrite used to replace the folder whole
        assert _train_cli(tiny_store, tmp_path / "run", "--max-steps", "2")[0] == 0
        for name in ("metrics.jsonl", "checkpoint.pt", "model.safetensors"):
            os.replace(tmp_path / "run" / name, out / name)
    before = sorted(os.listdir(out))
    rc, _, err = _train_cli(tiny_store, out, "--max-steps", "2", *(["--overwrite"] if overwrite else []))
    assert rc == 2
    line = one_line_error(err, "train")
    assert "notes.txt" in line and "not a training run's" in line and "new or empty --out" in line
    assert sorted(os.listdir(out)) == before and (out / "notes.txt").read_text() == "precious\n"
    assert not replaced_path(out).exists()


def test_train_into_the_store_itself_is_refused(tiny_store, tmp_path):
    """Before: --out STORE trained beside the arrays, and a second call with --overwrite deleted the store."""
    store = tmp_path / "store"
    shutil.copytree(tiny_store, store)
    for extra in ([], ["--overwrite"]):
        rc, _, err = _train_cli(store, store, "--max-steps", "2", *extra)
        assert rc == 2 and "depth.npy" in one_line_error(err, "train")
    assert run_cli("check", store).returncode == 0


def test_resume_into_a_missing_folder_makes_no_folder(tiny_store, tmp_path):
    """Before: the refusal ('no checkpoint') came after the run folder had been made, empty."""
    out = tmp_path / "runs" / "nothere"
    rc, _, err = _train_cli(tiny_store, out, "--max-steps", "2", "--resume")
    assert rc == 2 and f"no checkpoint at {out / 'checkpoint.pt'}" in one_line_error(err, "train")
    assert not out.exists()


def test_a_prefix_of_overwrite_is_not_taken_for_it(tiny_store, tmp_path, capsys):
    """Before: argparse took --over for --overwrite and replaced the run."""
    out = tmp_path / "run"
    assert _train_cli(tiny_store, out, "--max-steps", "2")[0] == 0
    before = _run_state(out)
    with pytest.raises(SystemExit) as stop:
        main(["train", str(tiny_store), "--test-subject", "4", "--out", str(out), *TRAIN, "--max-steps", "3", "--over"])
    assert stop.value.code == 2 and "unrecognized arguments: --over" in capsys.readouterr().err
    assert _run_state(out) == before


def test_train_into_a_file_is_a_one_line_error(tiny_store, tmp_path):
    target = tmp_path / "lib.py"
    target.write_text("x = 1\n")
    rc, _, err = _train_cli(tiny_store, target, "--max-steps", "2")
    assert rc == 2 and "is a file, not a run folder" in one_line_error(err, "train")
    assert ".fastv2c-write-test" not in err and target.read_text() == "x = 1\n"



# --- item 4: a deleted or replaced lock file -------------------------------------------------------

HOLDER = """
import sys
from fastv2c.files import folder_lock
lock = folder_lock(sys.argv[1], what="long preprocess")
print("locked", flush=True)
sys.stdin.read()
"""


def _start_holder(folder: Path) -> subprocess.Popen:
    child = subprocess.Popen([sys.executable, "-c", HOLDER, str(folder)], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    assert child.stdout.readline().strip() == "locked"
    return child


def _stop(child: subprocess.Popen) -> None:
    child.stdin.close()
    assert child.wait(CHILD_WAIT_S) == 0


def test_deleting_a_held_lock_file_lets_no_second_writer_in(tiny_store, tmp_path):
    """Before: the second preprocess made a fresh lock file, locked it and wrote the store the first
    job was writing ("wrote S", then `fastv2c check` found it DAMAGED)."""
    target = tmp_path / "S"
    child = _start_holder(target)
    try:
        lock_file_for(target).unlink()
        result = run_cli("preprocess", msra_tree(tiny_store), target, "--workers", "1", "--no-progress")
        reader = subprocess.run([sys.executable, "-c", "import sys; from fastv2c.files import folder_lock; "
                                 "folder_lock(sys.argv[1], shared=True, what='read')", str(target)],
                                capture_output=True, text=True, timeout=CHILD_WAIT_S)
    finally:
        _stop(child)
    assert result.returncode == 2
    line = one_line_error(result.stderr, "preprocess")
    assert f"locked by pid {child.pid} on host" in line and "long preprocess, exclusive" in line
    assert "was deleted while it held it" in line
    assert reader.returncode != 0 and f"locked by pid {child.pid}" in reader.stderr  # readers are kept off too
    assert not target.exists() and not partial_path(target).exists()
    with folder_lock(target, what="after the holder"):  # the holder gone: free again
        pass


def test_a_lock_file_replaced_while_it_is_taken_is_taken_again(tmp_path, monkeypatch):
    """Between our open() and our flock() another job deletes the file, makes a new one and locks it.
    Before: we locked the orphaned file and went on beside that job; now the lock is taken again on the
    file at the path, and refused."""
    import fastv2c.files as files

    target = tmp_path / "S"
    lock_file = lock_file_for(target)
    lock_file.write_text("")
    real_flock, children = files.fcntl.flock, []

    def flock_after_a_swap(fd, operation):
        if not children:
            lock_file.unlink()
            children.append(_start_holder(target))  # makes and locks a new file at the path
        return real_flock(fd, operation)

    monkeypatch.setattr(files.fcntl, "flock", flock_after_a_swap)
    try:
        with pytest.raises(FolderLocked, match=f"locked by pid {children[0].pid if children else '[0-9]+'} on host"):
            folder_lock(target, what="second writer")
    finally:
        monkeypatch.undo()
        for child in children:
            _stop(child)
    assert len(children) == 1


# --- item 6: full and read-only disks --------------------------------------------------------------

def _tmpfs_size(tiny_store, phase: str) -> str:
    """A tmpfs size that fills up in phase 1 (the chunks: about the store's bytes plus a page per small
    file, six files a sequence) or in phase 2 (the chunks fit, the store's depth.npy beside them does not)."""
    store_bytes = sum(p.stat().st_size for p in Path(tiny_store).iterdir())
    chunk_bytes = store_bytes + 6 * 4096 * len(list(msra_tree(tiny_store).glob("P*/*")))
    size = 0.3 * store_bytes if phase == "chunks" else chunk_bytes + 0.5 * store_bytes
    return f"{int(size) // 1024}k"


@bounded_fs
@pytest.mark.parametrize("phase", ["chunks", "assembly"])
def test_preprocess_into_a_full_tmpfs_is_a_named_error(phase, tiny_store, tmp_path):
    """A tmpfs too small for the chunks (phase 1), or for chunks plus store (phase 2). Before: an
    OSError traceback ("N requested and M written") in phase 1, SIGBUS (rc 135, no message) in phase 2."""
    where = tmp_path / "small"
    size = _tmpfs_size(tiny_store, phase)
    result = run_on_mount(f"tmpfs:{size}", where, [sys.executable, "-m", "fastv2c", "preprocess",
                                                     msra_tree(tiny_store), where / "S", "--workers", "1",
                                                     "--no-progress"])
    _, listing = split_listing(result.stdout)
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    line = one_line_error(result.stderr, "preprocess")
    assert f"{where}/S.partial/" in line and "No space left on device (ENOSPC)" in line
    if phase == "assembly":
        assert "S.partial/depth.npy" in line  # the chunks fitted: it failed writing the store's arrays
    assert "S/manifest.json" not in listing and "S.partial/manifest.json" not in listing  # nothing looks complete


@bounded_fs
def test_voxelize_dense_into_a_full_tmpfs_is_a_named_error(store, tmp_path):
    """Dense grids are written through a memory map. Before: SIGBUS once the tmpfs was full."""
    where = tmp_path / "small"
    result = run_on_mount("tmpfs:4m", where, [sys.executable, "-m", "fastv2c", "voxelize", store, where / "V",
                                              "--format", "dense", "--grid", "32", "--no-progress"])
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    line = one_line_error(result.stderr, "voxelize")
    assert f"{where}/V.partial/voxels.npy" in line and "ENOSPC" in line


@bounded_fs
def test_train_checkpoint_on_a_full_tmpfs_is_a_named_error(tiny_store, tmp_path):
    """Before: RuntimeError: [enforce fail at inline_container.cc:672] . unexpected pos ..., a traceback."""
    where = tmp_path / "small"
    result = run_on_mount("tmpfs:1m", where, [sys.executable, "-m", "fastv2c", "train", tiny_store, "--test-subject",
                                              "4", "--out", where / "run", "--max-steps", "2", *TRAIN])
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    line = one_line_error(result.stderr, "train")
    assert f"{where}/run/checkpoint.pt: No space left on device (ENOSPC)" in line
    _, listing = split_listing(result.stdout)
    assert "run/checkpoint.pt" not in listing and "run/model.safetensors" not in listing


RO_JOBS = {
    "preprocess": lambda t, ro: ["preprocess", msra_tree(t), ro / "S2", "--workers", "1", "--no-progress"],
    "train": lambda t, ro: ["train", ro / "S", "--test-subject", "4", "--out", ro / "run", "--max-steps", "1", *TRAIN],
    "voxelize": lambda t, ro: ["voxelize", ro / "S", ro / "V", "--grid", "16", "--no-progress"],
    "synth": lambda t, ro: ["synth", ro / "synth", "--frames", "1", "--subjects", "P0", "--gestures", "1",
                            "--no-progress"],
    "evaluate": lambda t, ro: ["evaluate", "MODEL", ro / "S", "--test-subject", "4", "--out", ro / "eval",
                               "--max-frames", "4", "--no-progress"],
    "export-centers": lambda t, ro: ["export-centers", ro / "S", ro / "centers", "--refs", "com"],
    "predict": lambda t, ro: ["predict", "MODEL", sorted(msra_tree(t).rglob("*_depth.bin"))[0], "--out", ro / "j.json"],
    "export": lambda t, ro: ["export", "MODEL", ro / "model.onnx", "--no-verify"],
}


@bounded_fs
@pytest.mark.parametrize("command", sorted(RO_JOBS))
def test_writers_on_a_read_only_mount_give_a_named_error(command, store, tiny_store, tmp_path):
    """Before: an OSError traceback from each (Read-only file system)."""
    model = tmp_path / "model.safetensors"
    if command in ("evaluate", "predict", "export"):
        assert _train_cli(store, tmp_path / "run", "--max-steps", "1")[0] == 0
        shutil.copy(tmp_path / "run" / "model.safetensors", model)
    src = tmp_path / "src"
    src.mkdir()
    shutil.copytree(store, src / "S")
    where = tmp_path / "ro"
    argv = [str(model) if a == "MODEL" else a for a in RO_JOBS[command](tiny_store, where)]
    result = run_on_mount("ro", where, [sys.executable, "-m", "fastv2c", *argv], source=src)
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    line = one_line_error(result.stderr, command)
    assert f": {str(where)}" in line or f"error: {where}" in line, line
    assert "Read-only file system (EROFS)" in line


LOCALIZE_ON_RO = """
import sys
import fastv2c.train.localizer as localizer
def never(*args, **kwargs):
    raise SystemExit("trained before finding the store read-only")
localizer.fit_localizer = never
from fastv2c.cli import main
sys.exit(main(["localize", sys.argv[1], "--test-subject", "4", "--epochs", "1", "--no-progress"]))
"""


@bounded_fs
def test_localize_finds_a_read_only_store_before_it_trains(store, tmp_path):
    """Before: LocalizationNet trained for all its epochs, then save_refs failed (a traceback)."""
    src = tmp_path / "src"
    src.mkdir()
    shutil.copytree(store, src / "S")
    where = tmp_path / "ro"
    result = run_on_mount("ro", where, [sys.executable, "-c", LOCALIZE_ON_RO, where / "S"], source=src)
    assert result.returncode == 2, (result.returncode, result.stderr[-2000:])
    line = one_line_error(result.stderr, "localize")
    assert f"{where}/S" in line and "EROFS" in line


# The injected variants: always run, wherever a mount is impossible. The errno comes from the one
# write call every fastv2c writer goes through (fastv2c.files.write_all), after some bytes went through.

def _fail_writes_after(monkeypatch, code: int, budget: int, only=None):
    import fastv2c.files as files
    real, left = files.write_all, [budget]

    def write_all(fh, data):
        size = memoryview(data).nbytes
        if (only is None or only in str(getattr(fh, "name", ""))) and size > left[0]:
            raise OSError(code, os.strerror(code))
        left[0] -= size
        real(fh, data)

    monkeypatch.setattr(files, "write_all", write_all)


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES])
def test_preprocess_write_errors_are_one_line_naming_the_file(code, tiny_store, tmp_path, monkeypatch, capsys):
    """Injected at the write call (in-process, --workers 1): ENOSPC, EDQUOT, EROFS, EACCES."""
    _fail_writes_after(monkeypatch, code, budget=200_000)
    target = tmp_path / "S"
    assert main(["preprocess", str(msra_tree(tiny_store)), str(target), "--workers", "1", "--no-progress"]) == 2
    line = one_line_error(capsys.readouterr().err, "preprocess")
    assert f"{target}.partial/" in line and f"({errno.errorcode[code]})" in line
    assert not target.exists()  # nothing that a later run takes for complete


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EDQUOT])
def test_train_checkpoint_write_errors_are_one_line_naming_the_file(code, tiny_store, tmp_path, monkeypatch):
    """Injected at the write call of checkpoint.pt (torch's own writer reported "enforce fail")."""
    _fail_writes_after(monkeypatch, code, budget=0, only="checkpoint.pt")
    rc, _, err = _train_cli(tiny_store, tmp_path / "run", "--max-steps", "2")
    assert rc == 2
    assert f"{tmp_path / 'run' / 'checkpoint.pt'}: " in one_line_error(err, "train")
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.mark.parametrize("code", [errno.EROFS, errno.EACCES])
def test_localize_asks_its_folders_before_it_trains(code, store, monkeypatch, capsys):
    """Injected where a file is made in the store (root ignores permission bits, so EACCES is injected)."""
    import tempfile

    import fastv2c.files as files
    import fastv2c.train.localizer as localizer

    real_mkstemp = tempfile.mkstemp

    def mkstemp(*args, dir=None, **kwargs):
        if dir is not None and Path(dir).resolve() == store.resolve():
            raise OSError(code, os.strerror(code), os.path.join(dir, "x.tmp"))
        return real_mkstemp(*args, dir=dir, **kwargs)

    def never(*args, **kwargs):
        raise AssertionError("trained before finding the store unwritable")

    monkeypatch.setattr(files.tempfile, "mkstemp", mkstemp)
    monkeypatch.setattr(localizer, "fit_localizer", never)
    assert main(["localize", str(store), "--test-subject", "4", "--epochs", "1", "--no-progress"]) == 2
    line = one_line_error(capsys.readouterr().err, "localize")
    assert f"error: {store}: " in line and f"({errno.errorcode[code]})" in line


def test_localize_never_replaces_a_folds_refs_unasked(store, monkeypatch, capsys):
    """Before: a second `fastv2c localize` (a 1-epoch try, say) silently replaced a trained fold's refs
    and weights."""
    from fastv2c.train import localizer

    assert main(["localize", str(store), "--test-subject", "4", "--epochs", "1", "--no-progress"]) == 0
    capsys.readouterr()
    manifest, weights = store / "manifest.json", store / "loc-fold4.safetensors"
    before = (manifest.read_bytes(), file_checksum(weights))

    def never(*args, **kwargs):
        raise AssertionError("trained before refusing to replace the refs")

    monkeypatch.setattr(localizer, "fit_localizer", never)
    for extra in ([], ["--weights", str(weights)]):
        assert main(["localize", str(store), "--test-subject", "4", "--epochs", "1", "--no-progress", *extra]) == 2
        line = one_line_error(capsys.readouterr().err, "localize")
        assert "already holds reference source 'loc-fold4'" in line and "--overwrite replaces them" in line
    assert (manifest.read_bytes(), file_checksum(weights)) == before
    monkeypatch.undo()
    assert main(["localize", str(store), "--test-subject", "4", "--epochs", "1", "--seed", "1", "--no-progress",
                 "--overwrite"]) == 0
    assert file_checksum(weights) != before[1]


def test_localize_points_at_weights_it_would_replace(store, capsys):
    """Weights at the default path but no refs from them: applying them is offered before retraining."""
    weights = store / "loc-fold4.safetensors"
    weights.write_bytes(b"someone's trained localizer")
    assert main(["localize", str(store), "--test-subject", "4", "--epochs", "1", "--no-progress"]) == 2
    line = one_line_error(capsys.readouterr().err, "localize")
    assert f"apply them with --weights {weights}" in line and "replace them with --overwrite" in line
    assert weights.read_bytes() == b"someone's trained localizer"


# --- item 8: loader workers die with train --------------------------------------------------------

def _children(pid: int) -> set:
    found = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            found |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:
            pass
    return found


def _alive(pid: int) -> bool:
    """Running or stopped, not gone and not a zombie."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs Linux /proc")
def test_loader_workers_die_with_a_killed_train(tiny_store, tmp_path):
    """kill -9 of `fastv2c train --workers 2`. The workers are stopped first (SIGSTOP), as a worker busy
    in a long C call would be: torch's own between-batches check of the parent then never runs, so only
    the kernel's parent-death signal can end them. Before: they stayed, orphaned, for good."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "fastv2c", "train", str(tiny_store), "--test-subject", "4",
                             "--out", str(out), "--epochs", "50", "--workers", "2", "--log-every", "1", *TRAIN],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    workers = set()
    try:
        deadline = time.monotonic() + CHILD_WAIT_S
        while len(workers) < 2 and proc.poll() is None and time.monotonic() < deadline:
            workers = {pid for pid in _children(proc.pid) if _alive(pid)}
            time.sleep(0.05)
        assert len(workers) == 2, f"train (rc {proc.poll()}) never started its two loader workers"
        for pid in workers:
            try:
                os.kill(pid, signal.SIGSTOP)
            except ProcessLookupError:  # it ended with its epoch just now: nothing left to outlive anyone
                pass
        proc.kill()
        proc.wait(CHILD_WAIT_S)
        while any(_alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.05)
        left = {pid for pid in workers if _alive(pid)}
        assert not left, f"loader workers {left} outlived their killed parent"
    finally:
        if proc.poll() is None:
            proc.kill()
        for pid in workers:  # ours to clean up if they did outlive it
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


_INIT_RAN = []  # in a worker: the caller's worker_init_fn ran there


def _caller_init(worker_id: int) -> None:
    _INIT_RAN.append(worker_id)


def test_loader_workers_are_armed_with_the_parent_death_signal(tiny_store):
    """The workers' own view: parent-death signal SIGKILL, Ctrl-C ignored (the parent stops the run),
    and a worker_init_fn of the caller still runs. Before: no signal armed, Ctrl-C ended the worker."""
    from fastv2c.store.torch_dataset import StoreBatches, make_loader
    from fastv2c.workers import parent_death_signal
    from fastv2c.spec import VoxelGrid

    class Probe(StoreBatches):
        def make_batch(self, idx):
            batch = super().make_batch(idx)
            ignores_ctrl_c = signal.getsignal(signal.SIGINT) == signal.SIG_IGN
            batch["probe"] = torch.tensor([parent_death_signal(), int(ignores_ctrl_c), len(_INIT_RAN)])
            return batch

    with FrameStore.open(tiny_store) as opened:
        batches = Probe(opened, np.arange(8), 4, grid=VoxelGrid(grid=16), voxelize="none")
        seen = [b["probe"].tolist() for b in make_loader(batches, num_workers=2, worker_init_fn=_caller_init)]
    assert seen == [[int(signal.SIGKILL), 1, 1]] * 2
    assert _INIT_RAN == []  # ran in the workers, not here


# --- item 13: a stopped run resumes to the straight run's weights; printed paths are current ------

def test_max_steps_mid_epoch_leaves_a_checkpoint_that_resumes_bit_identically(tiny_store, tmp_path):
    """34 steps an epoch; a stop at step 5 with checkpoints every 1000. Before: no checkpoint.pt, so
    --resume said "no checkpoint"."""
    assert _train_cli(tiny_store, tmp_path / "straight", "--max-steps", "9", "--checkpoint-every", "1000")[0] == 0
    stopped = tmp_path / "stopped"
    rc, stdout, _ = _train_cli(tiny_store, stopped, "--max-steps", "5", "--checkpoint-every", "1000")
    assert rc == 0
    assert load_checkpoint(stopped / "checkpoint.pt")["position"]["step"] == 5
    assert printed_paths(stdout)["checkpoint"] == stopped / "checkpoint.pt"
    rc, _, err = _train_cli(tiny_store, stopped, "--max-steps", "9", "--checkpoint-every", "1000", "--resume")
    assert rc == 0 and "resumed at step 5" in err
    assert_same_weights(weights_of(tmp_path / "straight" / "model.safetensors"),
                        weights_of(stopped / "model.safetensors"))


def test_ctrl_c_leaves_a_checkpoint_that_resumes_bit_identically(tiny_store, tmp_path):
    """SIGINT to the whole process group, as Ctrl-C in a terminal sends it (the loader workers get it
    too). Before: "interrupted", rc 130, and no checkpoint (none was due)."""
    common = ["--test-subject", "4", "--max-steps", "14", "--checkpoint-every", "1000", "--log-every", "1",
              "--workers", "2", *TRAIN]
    assert main(["train", str(tiny_store), "--out", str(tmp_path / "straight"), *common]) == 0
    out = tmp_path / "stopped"
    proc = subprocess.Popen([sys.executable, "-m", "fastv2c", "train", str(tiny_store), "--out", str(out), *common],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    deadline = time.monotonic() + CHILD_WAIT_S
    while proc.poll() is None and time.monotonic() < deadline:
        log = out / "metrics.jsonl"
        if log.is_file() and any('"loss"' in line for line in log.read_text().splitlines()[1:]):
            break
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=CHILD_WAIT_S)
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr
    step = int(stderr.split("interrupted at step ")[1].split(";")[0])
    assert 1 <= step < 14
    paths = printed_paths(stdout)
    assert paths["checkpoint"] == out / "checkpoint.pt"
    assert load_checkpoint(paths["checkpoint"])["position"]["step"] == step
    assert_same_weights(weights_of(paths["weights"]), load_checkpoint(paths["checkpoint"])["model"])
    rc, _, err = _train_cli(tiny_store, out, *common[2:], "--resume")
    assert rc == 0 and f"resumed at step {step}" in err, err
    assert_same_weights(weights_of(tmp_path / "straight" / "model.safetensors"), weights_of(out / "model.safetensors"))


def test_the_printed_checkpoint_after_a_resume_is_the_current_one(tiny_store, tmp_path):
    """One epoch (34 steps, a checkpoint at its end), then --resume --epochs 2 --max-steps 40.
    Before: `checkpoint:` named the step-34 file while the weights were of step 40."""
    out = tmp_path / "run"
    assert _train_cli(tiny_store, out, "--epochs", "1")[0] == 0
    rc, stdout, _ = _train_cli(tiny_store, out, "--epochs", "2", "--max-steps", "40", "--resume")
    assert rc == 0
    paths = printed_paths(stdout)
    assert all(path.is_file() for path in paths.values())
    state = load_checkpoint(paths["checkpoint"])
    assert state["position"]["step"] == 40
    assert_same_weights(weights_of(paths["weights"]), state["model"])


def test_a_resume_that_finds_older_weights_than_its_checkpoint_writes_them(tiny_store, tmp_path):
    """A kill between the checkpoint and the weights leaves model.safetensors a step behind. Before:
    "already finished", and the printed weights were the older step's."""
    out = tmp_path / "run"
    assert _train_cli(tiny_store, out, "--max-steps", "3")[0] == 0
    older = (out / "model.safetensors").read_bytes()
    assert _train_cli(tiny_store, out, "--max-steps", "6", "--resume")[0] == 0
    (out / "model.safetensors").write_bytes(older)
    rc, stdout, err = _train_cli(tiny_store, out, "--max-steps", "6", "--resume")
    assert rc == 0
    assert_same_weights(weights_of(printed_paths(stdout)["weights"]), load_checkpoint(out / "checkpoint.pt")["model"])
