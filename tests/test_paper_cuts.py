"""Issue 14's paper-cuts, one test (or a few) each: progress bars and their one flag, plain-text help,
the evaluate hint on a fresh store, the demo's full-size comparison, predict --plot's PNGs.

(Resuming a finished run, and resume with a changed config, are in test_train.py.)
"""

import argparse
import ast
import importlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from tqdm import tqdm

from fastv2c import cli
from fastv2c.nn.weights import SHIPPED_MODEL, SHIPPED_WEIGHTS_DIR
from fastv2c.progress import LineWriter, bar_options

SOURCE = Path(__file__).resolve().parents[1] / "fastv2c"
#: The commands that draw progress bars, with the arguments each requires.
BAR_COMMANDS = {"synth": ["out"], "preprocess": ["data", "store"], "voxelize": ["store", "out"],
                "localize": ["store", "--test-subject", "0"], "train": ["store", "--test-subject", "0"],
                "evaluate": ["model", "store", "--test-subject", "0"], "demo": []}
#: reStructuredText markup that must not reach a terminal.
RST_MARKUP = ("``", ":func:", ":class:", ":mod:", ":meth:", ":data:", ":attr:")


class Terminal(io.StringIO):
    def isatty(self):
        return True


# ---- progress ------------------------------------------------------------------------------------

def test_a_bar_in_a_log_prints_whole_lines_not_carriage_returns():
    """Before: tqdm's carriage-return redraws flooded a log. Now, off a terminal, a line every few seconds."""
    log = io.StringIO()
    bar = tqdm(total=20000, desc="work", unit="frame", **bar_options(True, log))
    for _ in range(20000):
        bar.update(1)
    bar.close()
    text = log.getvalue()
    assert "\r" not in text
    lines = text.splitlines()
    assert 1 <= len(lines) <= 3 and lines[-1].startswith("work: 100%") and "20000/20000" in lines[-1]


def test_bar_options_on_a_terminal_and_switched_off():
    term = Terminal()
    options = bar_options(True, term)
    assert options["file"] is term and options["mininterval"] < 1 and not options["disable"]
    assert bar_options(False, term)["disable"]
    quiet = io.StringIO()
    with tqdm(total=3, **bar_options(False, quiet)) as bar:
        bar.update(3)
    assert quiet.getvalue() == ""


def test_line_writer_drops_blank_and_repeated_redraws():
    log = io.StringIO()
    writer = LineWriter(log)
    for text in ("\rstep 1   ", "\r", "", "\rstep 1", "\rstep 2\n", "\n", "\r          \r"):
        writer.write(text)
    assert log.getvalue() == "step 1\nstep 2\n"


def _tqdm_calls(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", None)) == "tqdm":
            yield node


def test_every_progress_bar_draws_through_bar_options():
    """One place says how bars draw: every tqdm(...) in the package passes **bar_options(...)."""
    calls, missing = 0, []
    for path in sorted(SOURCE.rglob("*.py")):
        for call in _tqdm_calls(ast.parse(path.read_text(encoding="utf-8"))):
            calls += 1
            spread = [k.value for k in call.keywords if k.arg is None]
            if not any(getattr(v.func, "id", None) == "bar_options" for v in spread if isinstance(v, ast.Call)):
                missing.append(f"{path.relative_to(SOURCE.parent)}:{call.lineno}")
    assert calls >= 7 and not missing, missing


@pytest.mark.parametrize("command", sorted(BAR_COMMANDS))
def test_one_progress_flag_for_every_command(command):
    """Before: --quiet on preprocess and voxelize, --no-progress elsewhere. Now --no-progress everywhere,
    --quiet a hidden alias so old scripts still work."""
    parser = argparse.ArgumentParser()
    importlib.import_module(cli.COMMANDS[command][0]).add_arguments(parser)
    required = BAR_COMMANDS[command]
    assert parser.parse_args(required + ["--no-progress"]).no_progress
    assert parser.parse_args(required + ["--quiet"]).no_progress
    assert not parser.parse_args(required).no_progress
    shown = parser.format_help()
    assert "--no-progress" in shown and "--quiet" not in shown


# ---- help ------------------------------------------------------------------------------------------

def _help(argv, capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        cli.main(argv + ["--help"])
    assert exc.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("command", list(cli.COMMANDS))
def test_command_help_is_plain_text(command, capsys):
    text = _help([command], capsys)
    assert not [m for m in RST_MARKUP if m in text], text


def test_top_level_help_is_plain_text(capsys):
    text = _help([], capsys)
    assert not [m for m in RST_MARKUP if m in text], text


# ---- evaluate on a fresh store -----------------------------------------------------------------------

def test_evaluate_on_a_fresh_store_says_what_to_run(tiny_store, tmp_path, capsys, monkeypatch):
    """Before: "store has no reference source 'loc-fold3'; it has ['com']" and nothing more."""
    monkeypatch.delenv("FASTV2C_DEBUG", raising=False)
    assert cli.main(["evaluate", str(SHIPPED_MODEL), str(tiny_store), "--test-subject", "3",
                     "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    weights = SHIPPED_WEIGHTS_DIR / "loc-fold3.safetensors"
    assert f"fastv2c localize {tiny_store} --test-subject 3 --weights {weights}" in err, err
    assert "--refs com" in err and "Traceback" not in err


def test_the_hint_without_saved_localizer_weights(tiny_store, tmp_path):
    from fastv2c.cli.evaluate import missing_refs_hint
    hint = missing_refs_hint(tiny_store, "loc-fold5", tmp_path / "model.safetensors")
    assert f"fastv2c localize {tiny_store} --test-subject 5`" in hint and "--weights" not in hint
    assert "--refs com (the network trained with 'loc-fold5' refs" in hint
    assert "expect larger" not in missing_refs_hint(tiny_store, "nope", tmp_path / "m.pt", chosen=True)
    assert missing_refs_hint(tiny_store, "com", tmp_path / "m.pt") is None


# ---- the demo's full-size comparison --------------------------------------------------------------------

def test_demo_evaluates_the_full_size_model_on_the_same_frames(tiny_store, tmp_path, monkeypatch, capsys):
    """Before: `make demo`'s one evaluation figure was the 24^3 toy's. Now the shipped 88^3 model is evaluated on
    the same held-out frames (its LocalizationNet's refs, added to the store as the evaluate hint says) and both
    success curves share one figure, whose path is printed. The shipped weights were trained on generator
    version 2, as these frames are: under 20 mm and far better than every joint at its reference point."""
    from fastv2c.cli import demo
    from fastv2c.store.frame_store import FrameStore
    store = shutil.copytree(tiny_store, tmp_path / "store")
    monkeypatch.setattr(demo, "EVAL_FRAMES", 3)
    full, note = demo.evaluate_full_size(SHIPPED_MODEL, store, 3, tmp_path / "full", progress=False)
    assert (full["grid"], full["ref_source"], full["frames_evaluated"]) == (88, "loc-fold3", 3)
    opened = FrameStore.open(store, refs="loc-fold3")
    test = np.flatnonzero(np.asarray(opened.subject) == 3)
    chosen = test[np.linspace(0, test.size - 1, 3).round().astype(np.int64)]
    baseline = float(np.linalg.norm(np.asarray(opened.refs)[chosen][:, None] - np.asarray(opened.joints)[chosen],
                                    axis=-1).mean())
    assert full["mean_error_mm"] < min(20.0, 0.3 * baseline) and "loc-fold3" in note, (full["mean_error_mm"], baseline)
    small = dict(full, mean_error_mm=44.0)
    args = argparse.Namespace(grid=24, test_subject=3)
    assert demo.compare_full_size(SHIPPED_MODEL, store, small, args, tmp_path / "eval")["grid"] == 88
    figure = tmp_path / "eval" / "success_compare.png"
    assert figure.read_bytes().startswith(b"\x89PNG")
    out = capsys.readouterr().out
    assert f"both success curves in {figure}" in out and "the same 3 frames" in out
    skipped, why = demo.evaluate_full_size(SHIPPED_MODEL, store, 2, tmp_path / "other", progress=False)
    assert skipped is None and "--test-subject 3" in why


# ---- predict --plot ----------------------------------------------------------------------------------

def test_plot_names_never_collide():
    from fastv2c.cli.predict import plot_paths
    files = [Path("P3/1/000000_depth.bin"), Path("P4/1/000000_depth.bin"), Path("P5/1/000000_depth.bin"),
             Path("P3/1/000001_depth.bin")]
    assert [p.name for p in plot_paths(files, Path("out"))] == [
        "000000_depth.png", "1_000000_depth.png", "1_000000_depth-2.png", "000001_depth.png"]


def test_predict_plot_refuses_to_overwrite_and_names_its_pngs(tiny_store, tmp_path, capsys, monkeypatch):
    """Before: a second `predict --plot` replaced the PNGs without a word and the JSON named none of them."""
    monkeypatch.delenv("FASTV2C_DEBUG", raising=False)
    msra = Path(tiny_store).parent / "msra"
    files = [str(msra / "P3" / "1" / "000000_depth.bin"), str(msra / "P4" / "1" / "000000_depth.bin")]
    out = tmp_path / "joints.json"
    argv = ["predict", str(SHIPPED_MODEL), *files, "--out", str(out), "--plot", "--fast"]
    assert cli.main(argv) == 0
    result = json.loads(out.read_text())
    pngs = [str(tmp_path / "000000_depth.png"), str(tmp_path / "1_000000_depth.png")]
    assert result["plots"] == pngs and [f["plot"] for f in result["frames"]] == pngs
    assert all(Path(p).read_bytes().startswith(b"\x89PNG") for p in pngs)
    capsys.readouterr()
    before = [Path(p).stat().st_mtime_ns for p in pngs]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "would overwrite 2 existing PNG(s)" in err and "--overwrite" in err
    assert [Path(p).stat().st_mtime_ns for p in pngs] == before
    assert cli.main(argv + ["--overwrite"]) == 0
