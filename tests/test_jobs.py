"""The resumable job (fastv2c.jobs) under each of the five jobs: preprocess, voxelize, synth (MSRA and
another layout) and evaluate --all-folds.

* A run to resume with other settings is refused by one exception naming each setting that differs,
  in library words; the command line adds its flags.
* A refused run leaves nothing behind: the folder listed before and after is the same (no run
  folder, no settings file, no lock file), and so does a new run that fails before any work.
* A run killed in a chunk, or between its last two renames, is finished by a rerun, byte for byte.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fastv2c import jobs
from fastv2c.cli import main
from fastv2c.store import FrameStore, partial_path, preprocess, voxelize_store
from fastv2c.synth import generator as synth, layout_writers as synth_layouts
from fastv2c.eval.folds import evaluate_all_folds
from fastv2c.files import file_checksum
from fastv2c.spec import VoxelGrid
from test_msra_reader import write_tree

REPO = Path(__file__).resolve().parents[1]
WAIT_S = 600  # a safety net against a hung child only: no result depends on it
QUIET = dict(progress=False)


def listing(folder: Path) -> dict:
    """relative name -> checksum (files) or "dir" of everything under ``folder``, hidden names included."""
    return {str(p.relative_to(folder)): (file_checksum(p) if p.is_file() else "dir") for p in sorted(folder.rglob("*"))}


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return write_tree(tmp_path_factory.mktemp("jobs") / "MSRA", frames=1, seed=31)


@pytest.fixture(scope="module")
def store(tree):
    return preprocess(tree, tree.parent / "store", workers=1, **QUIET)


def one_error(capsys, argv: list, command: str) -> str:
    """Run ``fastv2c ARGV``: rc 2 and one line ``fastv2c COMMAND: error: ...``; returns that line."""
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"fastv2c {command}: error: "), err
    return lines[0]


# --- the named diff -------------------------------------------------------------------------------

def test_named_diff_names_nested_and_missing_settings():
    have = {"seed": 0, "grid": {"grid": 16, "margin": 4}, "old": 1}
    want = {"seed": 1, "grid": {"grid": 16, "margin": 6}, "new": True}
    assert jobs.named_diff(have, want) == [("seed", 0, 1), ("grid.margin", 4, 6), ("new", jobs._UNSET, True),
                                           ("old", 1, jobs._UNSET)]
    exc = jobs.SettingsMismatch(Path("/x/OUT.partial"), jobs.named_diff(have, want), "an unfinished run")
    assert str(exc) == ("/x/OUT.partial holds an unfinished run: it used seed=0, grid.margin=4, new=unset, old=1; "
                        "this one seed=1, grid.margin=6, new=True, old=unset")
    assert exc.names == ["seed", "grid.margin", "new", "old"] and isinstance(exc, ValueError)


def test_preprocess_names_the_setting_that_differs(tree, tmp_path, capsys):
    """Before: the whole settings dict and "delete it or rerun with the same arguments"."""
    out = tmp_path / "S"
    assert preprocess(tree, out, workers=1, max_sequences=2, **QUIET) is None
    before = listing(tmp_path)
    with pytest.raises(jobs.SettingsMismatch) as exc:
        preprocess(tree, out, workers=1, segment=True, **QUIET)
    assert exc.value.names == ["segment"]
    assert "it used segment=False; this one segment=True" in str(exc.value) and "--" not in str(exc.value)
    line = one_error(capsys, ["preprocess", tree, out, "--segment", "--workers", "1", "--no-progress"], "preprocess")
    assert "segment=False; this one segment=True" in line
    assert line.endswith(f"rerun with the same --segment to resume it, or delete {partial_path(out)} to start over")
    assert listing(tmp_path) == before


def test_voxelize_names_the_settings_that_differ(store, tmp_path, capsys):
    out = tmp_path / "V"
    assert voxelize_store(store, out, grid=VoxelGrid(grid=16), augment=True, seed=4, chunk=64, max_chunks=1,
                          **QUIET) is None
    before = listing(tmp_path)
    with pytest.raises(jobs.SettingsMismatch) as exc:
        voxelize_store(store, out, grid=VoxelGrid(grid=8), augment=True, seed=5, chunk=64, **QUIET)
    assert exc.value.names == ["grid.grid", "seed"]
    assert "it used grid.grid=16, seed=4; this one grid.grid=8, seed=5" in str(exc.value)
    line = one_error(capsys, ["voxelize", store, out, "--grid", "8", "--augment", "--seed", "5", "--chunk", "64",
                              "--no-progress"], "voxelize")
    assert "rerun with the same --grid and --seed to resume it" in line
    assert listing(tmp_path) == before
    assert voxelize_store(store, out, grid=VoxelGrid(grid=16), augment=True, seed=4, chunk=64, **QUIET) == out


def test_synth_names_the_option_that_differs(tmp_path, capsys):
    """Before: "other settings {'frames_per_sequence': (2, 3)} (have, want)"."""
    out = tmp_path / "T"
    synth.generate(out, synth.SynthOptions(frames_per_sequence=2), workers=1, subjects=[0], gestures=[0], **QUIET)
    before = listing(tmp_path)
    with pytest.raises(jobs.SettingsMismatch) as exc:
        synth.generate(out, synth.SynthOptions(frames_per_sequence=3), workers=1, subjects=[0], gestures=[0], **QUIET)
    assert exc.value.names == ["frames_per_sequence"]
    assert "it used frames_per_sequence=2; this one frames_per_sequence=3" in str(exc.value)
    line = one_error(capsys, ["synth", out, "--frames", "3", "--subjects", "P0", "--gestures", "1", "--no-progress"],
                     "synth")
    assert line.endswith("rerun with the same --frames (or --full) to resume it, or use another OUT_DIR")
    assert listing(tmp_path) == before


def test_synth_layout_names_the_option_that_differs(tmp_path, capsys):
    out = tmp_path / "N"
    subjects, gestures = [0, 1], [0]
    synth_layouts.generate_layout(out, "nyu", synth.SynthOptions(seed=1, frames_per_sequence=1), workers=1,
                                  subjects=subjects, gestures=gestures, **QUIET)
    before = listing(tmp_path)
    with pytest.raises(jobs.SettingsMismatch) as exc:
        synth_layouts.generate_layout(out, "nyu", synth.SynthOptions(seed=2, frames_per_sequence=1), workers=1,
                                      subjects=subjects, gestures=[0, 1], **QUIET)
    assert exc.value.names == ["seed", "gestures"]
    assert "it used seed=1, gestures=[0]; this one seed=2, gestures=[0, 1]" in str(exc.value)
    line = one_error(capsys, ["synth", out, "--format", "nyu", "--frames", "1", "--seed", "2", "--subjects", "P0",
                              "P1", "--gestures", "1", "--no-progress"], "synth")
    assert "rerun with the same --seed to resume it" in line
    assert listing(tmp_path) == before


def test_all_folds_names_the_setting_that_differs(store, tmp_path, capsys):
    """Before: a rerun with other settings took the folds evaluated earlier into its table unasked."""
    out, pattern = tmp_path / "eval", str(tmp_path / "none{k}" / "model.safetensors")
    assert evaluate_all_folds(pattern, store, out_dir=out, folds=[0], max_frames=3, **QUIET)["missing_folds"] == [0]
    assert json.loads((out / "all_folds.job.json").read_text())["max_frames"] == 3
    before = listing(tmp_path)
    with pytest.raises(jobs.SettingsMismatch) as exc:
        evaluate_all_folds(pattern, store, out_dir=out, folds=[0], max_frames=4, **QUIET)
    assert exc.value.names == ["max_frames"] and "it used max_frames=3; this one max_frames=4" in str(exc.value)
    line = one_error(capsys, ["evaluate", pattern, store, "--all-folds", "--out", out, "--max-frames", "4",
                              "--no-progress"], "evaluate")
    assert line.endswith("rerun with the same --max-frames to resume it, or evaluate into another --out")
    assert listing(tmp_path) == before
    # A copy of the store is the same store: the folds it holds are resumed, not refused.
    copy = Path(shutil.copytree(store, tmp_path / "copy"))
    again = evaluate_all_folds(pattern, copy, out_dir=out, folds=[0], max_frames=3, **QUIET)
    assert again["missing_folds"] == [0]


# --- nothing left behind on a refusal -------------------------------------------------------------

def _refusals(tree, store, tmp_path):
    """name -> (call that is refused, the exception it raises)."""
    nyu_opts = synth.SynthOptions(frames_per_sequence=1)
    junk = tmp_path / "junk0.safetensors"
    junk.write_bytes(b"not a model")
    return {
        "preprocess: no such tree": (lambda: preprocess(tmp_path / "nowhere", tmp_path / "a" / "b" / "S", **QUIET),
                                     FileNotFoundError),
        "preprocess: workers 0": (lambda: preprocess(tree, tmp_path / "S", workers=0, **QUIET), ValueError),
        "preprocess: an NYU tree with centers": (
            lambda: preprocess(tree, tmp_path / "S", dataset="nyu", centers=tree, **QUIET), ValueError),
        "voxelize: a folder that is no output": (
            lambda: voxelize_store(store, tmp_path / "mine", grid=VoxelGrid(grid=8), overwrite=True, **QUIET),
            FileExistsError),
        "voxelize: a bad format": (lambda: voxelize_store(store, tmp_path / "V", fmt="sparse", **QUIET), ValueError),
        "synth: workers 0": (lambda: synth.generate(tmp_path / "T", nyu_opts, workers=0, **QUIET), ValueError),
        "synth: no such subject": (lambda: synth.generate(tmp_path / "T", nyu_opts, subjects=["P9"], **QUIET),
                                   ValueError),
        "synth nyu: workers 0": (lambda: synth_layouts.generate_layout(tmp_path / "N", "nyu", nyu_opts, workers=0,
                                                                       subjects=[0, 1], gestures=[0], **QUIET),
                                 ValueError),
        "synth icvl: one gesture": (lambda: synth_layouts.generate_layout(tmp_path / "I", "icvl", nyu_opts,
                                                                          subjects=[0, 1], gestures=[0], **QUIET),
                                    ValueError),
        "all folds: a pattern without {k}": (
            lambda: evaluate_all_folds(str(junk), store, out_dir=tmp_path / "E", folds=[0], **QUIET), ValueError),
        "all folds: the first fold fails": (
            lambda: evaluate_all_folds(str(tmp_path / "junk{k}.safetensors"), store, out_dir=tmp_path / "E",
                                       folds=[0], **QUIET), Exception),
    }


REFUSALS = ["preprocess: no such tree", "preprocess: workers 0", "preprocess: an NYU tree with centers",
            "voxelize: a folder that is no output", "voxelize: a bad format", "synth: workers 0",
            "synth: no such subject", "synth nyu: workers 0", "synth icvl: one gesture",
            "all folds: a pattern without {k}", "all folds: the first fold fails"]


@pytest.mark.parametrize("case", REFUSALS)
def test_a_refused_run_leaves_nothing_behind(case, tree, store, tmp_path):
    """Before: each left a lock file beside its output, and the synth refusals a folder with a
    synth.json (preprocess into a/b/S the folders a/b as well)."""
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    call, kind = _refusals(tree, store, tmp_path)[case]
    before = listing(tmp_path)
    with pytest.raises(kind):
        call()
    assert listing(tmp_path) == before


def test_a_refused_resume_keeps_the_run_it_refused(tree, tmp_path):
    """Its lock file was there before (the first run made it): it stays, as does the unfinished run."""
    out = tmp_path / "S"
    assert preprocess(tree, out, workers=1, max_sequences=1, **QUIET) is None
    before = listing(tmp_path)
    assert ".S.lock" in before
    with pytest.raises(ValueError, match="different settings: it used ref_backend="):
        preprocess(tree, out, workers=1, backend="numpy", **QUIET)
    assert listing(tmp_path) == before


def test_library_refusals_are_in_argument_words(tree, store, tmp_path, capsys):
    """The flags are the command line's: the library names its arguments, the command adds the flag."""
    store = Path(shutil.copytree(store, tmp_path / "store"))
    with pytest.raises(jobs.OutputExists, match=r"already exists \(overwrite=True replaces it\)") as exc:
        preprocess(tree, store, **QUIET)
    assert "--" not in str(exc.value)
    assert one_error(capsys, ["preprocess", tree, store], "preprocess").endswith("pass --overwrite to replace it")
    with pytest.raises(jobs.ArgumentRefused, match="^centers reads MSRA's per-fold center files") as exc:
        preprocess(tree, tmp_path / "S", dataset="nyu", centers=tree, **QUIET)
    assert "--" not in str(exc.value)
    line = one_error(capsys, ["preprocess", tree, tmp_path / "S", "--dataset", "nyu", "--centers", tree], "preprocess")
    assert "error: --centers reads MSRA's per-fold center files" in line
    with FrameStore.open(store) as opened:
        holes = np.array(opened.refs)
        holes[2] = np.nan
        opened.save_refs("holes", holes)
    with pytest.raises(jobs.ArgumentRefused, match=r"^refs 'holes' gives 1 frame\(s\)") as exc:
        voxelize_store(store, tmp_path / "V", refs="holes", **QUIET)
    line = one_error(capsys, ["voxelize", store, tmp_path / "V", "--refs", "holes", "--grid", "8"], "voxelize")
    assert "error: --refs 'holes' gives 1 frame(s)" in line
    with pytest.raises(jobs.ArgumentRefused, match=r"^pattern must contain \{k\}"):
        evaluate_all_folds("model.safetensors", store, out_dir=tmp_path / "E", folds=[0], **QUIET)
    line = one_error(capsys, ["evaluate", "model.safetensors", store, "--all-folds", "--out", tmp_path / "E"],
                     "evaluate")
    assert "error: with --all-folds, CHECKPOINT must contain {k}" in line


def test_worker_count():
    assert jobs.worker_count(None) == jobs.usable_cores() and jobs.worker_count(None, per_core=2) == 2 * jobs.usable_cores()
    assert jobs.worker_count(np.int64(3)) == 3
    for bad in (0, -1, True, 2.0, "2"):
        with pytest.raises(ValueError, match="workers must be a positive integer"):
            jobs.worker_count(bad)


# --- resume ---------------------------------------------------------------------------------------

def test_a_store_killed_between_its_last_two_renames_is_finished(tree, store, tmp_path):
    """Killed once job.json is job.done.json but before STORE.partial became STORE. Before: the rerun
    wrote a fresh job.json into the finished store, and a rerun of other settings took it as its own."""
    out = tmp_path / "S"
    shutil.copytree(store, partial_path(out))  # a finished store under its .partial name
    with pytest.raises(jobs.SettingsMismatch, match="segment=False; this one segment=True"):
        preprocess(tree, out, workers=1, segment=True, **QUIET)
    assert not out.exists()
    assert preprocess(tree, out, workers=1, **QUIET) == out
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in store.iterdir())
    assert not (out / "job.json").exists() and (out / "job.done.json").is_file()
    with FrameStore.open(out, verify=True) as opened:
        assert opened.manifest["created"] == json.loads((store / "manifest.json").read_text())["created"]


KILL_IN_CHUNK = """
import os, signal, sys
import fastv2c.store.voxelize as v
real, seen = v.save_npy, [0]
def save_npy(path, array):
    if os.path.basename(path) == "counts.npy":
        seen[0] += 1
        if seen[0] == 3:  # the third chunk: its indices are in its temp folder, its counts not yet
            os.kill(os.getpid(), signal.SIGKILL)
    return real(path, array)
v.save_npy = save_npy
from fastv2c.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_voxelize_killed_in_a_chunk_resumes_byte_for_byte(store, tmp_path):
    full = voxelize_store(store, tmp_path / "full", grid=VoxelGrid(grid=16), augment=True, seed=2, chunk=32, **QUIET)
    out = tmp_path / "V"
    argv = ["voxelize", str(store), str(out), "--grid", "16", "--augment", "--seed", "2", "--chunk", "32",
            "--no-progress"]
    killed = subprocess.run([sys.executable, "-c", KILL_IN_CHUNK, *argv], cwd=REPO, capture_output=True, text=True,
                            timeout=WAIT_S)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    chunks = partial_path(out) / "chunks"
    assert sorted(p.name for p in chunks.iterdir() if "tmp" not in p.name) == ["000000", "000001"]
    assert [p.name for p in chunks.iterdir() if "tmp" in p.name], "the kill left no temp folder"
    assert voxelize_store(store, out, grid=VoxelGrid(grid=16), augment=True, seed=2, chunk=32, **QUIET) == out
    assert listing(out).keys() == listing(full).keys()
    for name in ("indices.npy", "offsets.npy", "aug.npy"):
        assert (out / name).read_bytes() == (full / name).read_bytes(), name
    assert not partial_path(out).exists()


def test_a_chunk_is_whole_or_absent(tmp_path):
    final = tmp_path / "chunks" / "000007"
    with pytest.raises(RuntimeError):
        with jobs.chunk_folder(final) as tmp:
            (tmp / "part.npy").write_bytes(b"half")
            raise RuntimeError("stopped mid-chunk")
    assert not final.exists() and list((tmp_path / "chunks").iterdir()) == []
    with jobs.chunk_folder(final) as tmp:
        (tmp / "part.npy").write_bytes(b"whole")
    assert (final / "part.npy").read_bytes() == b"whole"
    with jobs.chunk_folder(final) as tmp:  # another writer's copy of the same chunk: the first is kept
        (tmp / "part.npy").write_bytes(b"second")
    assert (final / "part.npy").read_bytes() == b"whole" and sorted(os.listdir(final.parent)) == ["000007"]
