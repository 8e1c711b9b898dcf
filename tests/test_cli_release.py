"""The command line as a user meets it: --version, help with defaults, one error form, errors that
name the real cause (a network of another data set, a bad frame and --skip-bad), and predict saying
when a frame has no hand."""

from __future__ import annotations

import argparse
import json
import shutil

import numpy as np
import pytest
import torch

import fastv2c
from fastv2c import cli
from fastv2c.synth import generator as synth, layout_writers as synth_layouts
from fastv2c.datasets.msra_format import write_depth_bin
from fastv2c.datasets import HANDS2017, MSRA, NYU
from fastv2c.nn.weights import SHIPPED_MODEL

torch.set_num_threads(2)

#: A command line each command accepts up to its options (the files need not exist: argparse runs first).
MINIMAL_ARGS = {
    "synth": ["OUT"], "preprocess": ["DATA", "STORE"], "voxelize": ["STORE", "OUT"],
    "localize": ["STORE", "--test-subject", "0"], "train": ["STORE", "--test-subject", "0"],
    "evaluate": ["CKPT", "STORE", "--test-subject", "0"], "score": ["R", "--dataset", "msra", "--gt", "G"],
    "export-centers": ["STORE", "OUT", "--refs", "com"], "predict": ["CKPT", "F"], "export": ["CKPT", "OUT"],
    "live": [], "check": ["STORE"], "demo": [],
}


def _options(command: str):
    """``(parser, formatter, actions)`` of one sub-command as ``fastv2c COMMAND --help`` shows it (its
    own formatter), its help and hidden flags left out."""
    top = cli.build_parser(command)
    parser = top._subparsers._group_actions[0].choices[command]
    formatter = parser._get_formatter()
    actions = [a for a in parser._actions if not isinstance(a, argparse._HelpAction) and a.help != argparse.SUPPRESS]
    return parser, formatter, actions


def _in_a_required_group(parser, action) -> bool:
    return any(g.required and action in g._group_actions for g in parser._mutually_exclusive_groups)


# --- item 6: --version, help, usage, one error form ----------------------------------------------

def test_version_prints_the_package_version(capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"fastv2c {fastv2c.__version__}"


def test_minimal_args_cover_every_command():
    assert set(MINIMAL_ARGS) == set(cli.COMMANDS)


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_option_has_help_that_shows_its_default(command):
    parser, formatter, actions = _options(command)
    problems = []
    for a in actions:
        text = formatter._expand_help(a) if a.help else ""
        name = a.option_strings[0] if a.option_strings else a.dest
        if not text.strip():
            problems.append(f"{name}: no help")
        takes_value = a.nargs != 0 or isinstance(a, argparse.BooleanOptionalAction)
        if a.option_strings and takes_value and not a.required and not _in_a_required_group(parser, a) \
                and "default" not in text.lower():
            problems.append(f"{name}: help does not show the default {a.default!r}: {text!r}")
    assert not problems, problems


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_numbers_the_help_shows_are_the_real_defaults(command):
    _, formatter, actions = _options(command)
    for a in actions:
        values = a.default if isinstance(a.default, (list, tuple)) else [a.default]
        if not a.option_strings or not a.help or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                         for v in values):
            continue
        text = formatter._expand_help(a)
        for v in values:
            assert str(v) in text or f"{v:g}" in text, (a.option_strings[0], v, text)


def test_the_options_the_issue_named_now_say_their_default():
    named = {"localize": ("--epochs", "--batch-size", "--lr", "--seed"), "voxelize": ("--seed", "--epoch"),
             "train": ("--epochs", "--schedule", "--warmup-steps")}
    for command, flags in named.items():
        _, formatter, actions = _options(command)
        by_flag = {a.option_strings[0]: a for a in actions if a.option_strings}
        for flag in flags:
            assert "default" in formatter._expand_help(by_flag[flag]), (command, flag)


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_an_unknown_flag_prints_the_sub_commands_usage(command, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main([command, *MINIMAL_ARGS[command], "--no-such-flag"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: fastv2c {command} ")
    assert f"fastv2c {command}: error: unrecognized arguments: --no-such-flag" in err


@pytest.mark.parametrize("argv", [["synth", "OUT", "--frames", "0"], ["synth", "OUT", "--noise-mm", "-1"],
                                  ["localize", "STORE", "--test-subject", "0", "--epochs", "x"]])
def test_a_bad_value_prints_the_sub_commands_usage(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: fastv2c {argv[0]} ") and f"fastv2c {argv[0]}: error: argument {argv[-2]}" in err


def _bad_input(command: str, tmp) -> list[str]:
    """A command line of ``command`` with input it must refuse (nothing here exists)."""
    missing = str(tmp / "missing")
    return {
        "synth": [str(tmp / "out"), "--format", "nyu", "--full-frame"],
        "preprocess": [missing, str(tmp / "store")], "voxelize": [missing, str(tmp / "vox")],
        "localize": [missing, "--test-subject", "0"], "train": [missing, "--test-subject", "0", "--out", str(tmp / "r")],
        "evaluate": [str(SHIPPED_MODEL), missing, "--test-subject", "3", "--out", str(tmp / "e")],
        "score": [missing, "--dataset", "msra", "--gt", missing, "--out", str(tmp / "s")],
        "export-centers": [missing, str(tmp / "c"), "--refs", "com"],
        "predict": [str(SHIPPED_MODEL), str(tmp / "000000_depth.bin"), "--out", str(tmp / "j.json")],
        "export": [str(tmp / "m.safetensors"), str(tmp / "m.onnx")], "live": ["--source", "bogus"],
        "check": [missing], "demo": ["--frames", "0", "--out", str(tmp / "demo")],
    }[command]


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_command_fails_in_one_form(command, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("FASTV2C_DEBUG", raising=False)
    assert cli.main([command, *_bad_input(command, tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1].startswith(f"fastv2c {command}: error: "), err
    if command == "synth":
        assert not (tmp_path / "out").exists()  # refused before anything was written


@pytest.mark.parametrize("device, message", [("cuda:99", "--device cuda:99"), ("mps", "runs on cpu, cuda or cuda:N")])
def test_a_device_this_machine_lacks_is_one_line(device, message, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("FASTV2C_DEBUG", raising=False)
    np.save(tmp_path / "f.npy", np.zeros((240, 320), np.float32))
    assert cli.main(["predict", str(SHIPPED_MODEL), str(tmp_path / "f.npy"), "--device", device,
                     "--out", str(tmp_path / "j.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("fastv2c predict: error: ") and message in err and "Traceback" not in err


# --- item 7: errors that point at the cause -------------------------------------------------------

OPTIONS = synth.SynthOptions(frames_per_sequence=3)


@pytest.fixture(scope="module")
def layout_stores(tmp_path_factory):
    """Tiny synthetic NYU and HANDS2017 trees and their stores (24 frames each)."""
    pytest.importorskip("scipy", reason="NYU's joint_data.mat needs SciPy (the test extra has it)")
    from fastv2c.store.build import preprocess
    out = {}
    for fmt in ("nyu", "hands2017"):
        root = tmp_path_factory.mktemp(fmt) / "tree"
        synth_layouts.generate_layout(root, fmt, OPTIONS, workers=1, progress=False, subjects=[0, 1],
                                      gestures=[0, 1, 2, 3])
        out[fmt] = (root, preprocess(root, root.parent / "store", dataset=fmt, workers=1, progress=False,
                                     backend="numpy"))
    return out


def test_check_model_fits_compares_data_set_joints_and_cube():
    from fastv2c.datasets import ModelDataMismatch, check_model_fits
    msra = {"dataset": "msra", "joints": 21, "cube_mm": 200.0}
    check_model_fits(msra, MSRA, 200.0, model="m", data="d")
    check_model_fits({"joints": 21, "cube_mm": 200.0}, MSRA, 200.0, model="m", data="d")  # no key: MSRA's
    with pytest.raises(ModelDataMismatch, match=r"m is a network for MSRA .*\(21 joints, 200 mm cube\) but d holds "
                                                r"NYU Hand Pose \(14 joints, 300 mm cube\)") as exc:
        check_model_fits(msra, NYU, 300.0, model="m", data="d")
    assert exc.value.trained is MSRA and exc.value.dataset is NYU and isinstance(exc.value, ValueError)
    with pytest.raises(ModelDataMismatch):  # same joint count and cube, another data set: other joints
        check_model_fits(msra, HANDS2017, 200.0, model="m", data="d")
    with pytest.raises(ModelDataMismatch, match="250 mm cube"):
        check_model_fits(msra, MSRA, 250.0, model="m", data="d")


def test_evaluate_names_the_data_set_mismatch_before_the_fold(layout_stores, tmp_path, capsys, monkeypatch):
    """The MSRA model on an NYU store: 21 joints against 14 is the error, not --test-subject 3 or localize."""
    monkeypatch.delenv("FASTV2C_DEBUG", raising=False)
    _, store = layout_stores["nyu"]
    for extra in ([], ["--allow-fold-mismatch", "--refs", "com"]):
        assert cli.main(["evaluate", str(SHIPPED_MODEL), str(store), "--test-subject", "1", "--out",
                         str(tmp_path / "eval"), "--no-progress", *extra]) == 2
        err = capsys.readouterr().err
        assert err.startswith("fastv2c evaluate: error: ") and len(err.strip().splitlines()) == 1
        for part in ("MSRA Hand Gesture", "21 joints, 200 mm cube", "NYU Hand Pose", "14 joints, 300 mm cube",
                     f"fastv2c train {store} --test-subject 1"):
            assert part in err, (part, err)
        assert "--test-subject 3" not in err and "localize" not in err
    assert not (tmp_path / "eval").exists()


def test_evaluate_refuses_another_data_set_of_the_same_joint_count(layout_stores, tmp_path, capsys):
    """HANDS2017 has 21 joints in a 200 mm cube like MSRA, in another order: it used to be scored silently."""
    _, store = layout_stores["hands2017"]
    assert cli.main(["evaluate", str(SHIPPED_MODEL), str(store), "--test-subject", "1", "--allow-fold-mismatch",
                     "--refs", "com", "--out", str(tmp_path / "eval"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "network for MSRA" in err and "HANDS 2017" in err
    assert not (tmp_path / "eval").exists()


def test_predict_names_the_network_when_the_image_is_of_another_camera(layout_stores, tmp_path, capsys):
    from fastv2c.datasets import layouts
    root, _ = layout_stores["nyu"]
    png = root / "test" / layouts.nyu_image_name(0)
    assert cli.main(["predict", str(SHIPPED_MODEL), str(png), "--out", str(tmp_path / "j.json")]) == 2
    err = capsys.readouterr().err
    for part in (str(png), "640 x 480", "network for MSRA Hand Gesture", "21 joints, 200 mm cube", "320 x 240"):
        assert part in err, (part, err)
    assert not (tmp_path / "j.json").exists()


def _damage(path) -> None:
    path.write_bytes(path.read_bytes()[:40])


def test_preprocess_first_bad_file_error_mentions_skip_bad(layout_stores, tmp_path, capsys, monkeypatch):
    from fastv2c.datasets import layouts
    from fastv2c.datasets.msra import SkippableError
    from fastv2c.store.build import preprocess
    monkeypatch.delenv("FASTV2C_DEBUG", raising=False)
    root, _ = layout_stores["nyu"]
    tree = tmp_path / "tree"
    shutil.copytree(root, tree)
    bad = tree / "test" / layouts.nyu_image_name(1)
    _damage(bad)
    assert cli.main(["preprocess", str(tree), str(tmp_path / "store"), "--dataset", "nyu", "--workers", "1",
                     "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"fastv2c preprocess: error: {bad}") and "rerun with --skip-bad" in err
    # the library names the file in its own words; the flag is the command line's
    with pytest.raises(SkippableError, match=str(bad)) as exc:
        preprocess(tree, tmp_path / "store", dataset="nyu", workers=1, progress=False)
    assert isinstance(exc.value, ValueError) and "--skip-bad" not in str(exc.value)
    # what --skip-bad cannot fix gets no such hint
    assert cli.main(["preprocess", str(tmp_path / "nowhere"), str(tmp_path / "store2"), "--dataset", "nyu"]) == 2
    assert "--skip-bad" not in capsys.readouterr().err
    # and the hint works: the rerun with --skip-bad resumes the stopped run, keeping the parts it finished
    from fastv2c.store import build as preprocess_module
    from fastv2c.datasets.full_frames import parts
    from fastv2c.store.frame_store import FrameStore
    done = len(list((tmp_path / "store.partial" / "chunks").iterdir()))
    assert done >= 1, "the stopped run finished no part: nothing to keep"
    calls = []
    real = preprocess_module.process_sequence
    monkeypatch.setattr(preprocess_module, "process_sequence", lambda *a, **k: calls.append(1) or real(*a, **k))
    assert cli.main(["preprocess", str(tree), str(tmp_path / "store"), "--dataset", "nyu", "--workers", "1",
                     "--skip-bad", "--no-progress"]) == 0
    assert len(calls) == len(parts("nyu", tree)[0]) - done
    with FrameStore.open(tmp_path / "store") as s:
        assert len(s) == 23 and s.manifest["skip_bad"] is True and s.manifest["skipped"] == 1


def test_a_skip_bad_run_is_not_resumed_without_it(layout_stores, tmp_path):
    """Chunks written with skip_bad may lack frames: a resume without it would hide them, so it is refused."""
    from fastv2c.store.build import preprocess
    root, _ = layout_stores["nyu"]
    assert preprocess(root, tmp_path / "store", dataset="nyu", workers=1, progress=False, skip_bad=True,
                      max_sequences=1) is None
    with pytest.raises(ValueError, match="unfinished run with different settings"):
        preprocess(root, tmp_path / "store", dataset="nyu", workers=1, progress=False)


def test_msra_bad_frames_raise_skippable_errors(tmp_path):
    from test_msra_reader import write_tree

    from fastv2c.datasets import msra
    root = write_tree(tmp_path / "msra", frames=2)
    seq = msra.Sequence(0, 0, root / "P0" / "1")
    _damage(seq.path / "000001_depth.bin")
    with pytest.raises(msra.BadFrameError, match="000001_depth.bin.*truncated"):
        msra.read_sequence(seq)
    (seq.path / "000001_depth.bin").unlink()
    with pytest.raises(msra.MissingFrameError, match="000001_depth.bin: missing depth file"):
        msra.read_sequence(seq)
    assert issubclass(msra.MissingFrameError, FileNotFoundError) and issubclass(msra.BadFrameError, ValueError)
    assert list(msra.read_sequence(seq, skip_bad=True).frame) == [0]


# --- item 8: predict says when there is no hand ----------------------------------------------------

@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A hand crop (.bin), a whole frame with a hand, a flat wall and an empty frame (.npy, MSRA camera)."""
    folder = tmp_path_factory.mktemp("predict_inputs")
    crop_frame = next(synth.render_sequence(0, 3, 2, 2))
    write_depth_bin(folder / "000000_depth.bin", crop_frame.crop, crop_frame.box)
    whole = next(synth.render_sequence(0, 3, 5, 2, True))
    np.save(folder / "hand.npy", np.nan_to_num(whole.crop, nan=0.0).astype(np.float32))
    np.save(folder / "wall.npy", np.full((240, 320), 600.0, np.float32))
    np.save(folder / "empty.npy", np.zeros((240, 320), np.float32))
    return [folder / n for n in ("000000_depth.bin", "hand.npy", "wall.npy", "empty.npy")]


@pytest.fixture(scope="module")
def predicted(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("predict_out") / "joints.json"
    import contextlib
    import io
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        rc = cli.main(["predict", str(SHIPPED_MODEL), *map(str, inputs), "--out", str(out), "--plot", "--device", "cpu"])
    return rc, json.loads(out.read_text()), printed.getvalue(), out


def test_predict_gives_found_status_and_confidence_per_frame(predicted):
    rc, data, _, _ = predicted
    assert rc == 0
    frames = data["frames"]
    assert [f["found"] for f in frames] == [True, True, False, False]
    assert [f["status"] for f in frames] == ["found", "found", "too large", "no depth"]
    assert all(f["confidence"] > 0.5 for f in frames[:2]) and [f["confidence"] for f in frames[2:]] == [0.0, 0.0]
    assert data["frames_with_hand"] == 2 and "below 0.15" in data["confidence_note"]
    for f in frames[2:]:  # no invented joints
        assert f["joints_mm"] is None and f["box"] is None and f["ref_mm"] is None
    for f in frames[:2]:
        assert np.array(f["joints_mm"]).shape == (21, 3) and np.isfinite(f["joints_mm"]).all()


def test_predicts_the_hands_as_if_the_frames_without_one_were_not_there(predicted, inputs):
    from fastv2c.runtime.estimator import HandPoseEstimator
    _, data, _, _ = predicted
    est = HandPoseEstimator.from_checkpoint(SHIPPED_MODEL, device="cpu")
    crop, box, _ = est.read_file(inputs[0])
    np.testing.assert_allclose(data["frames"][0]["joints_mm"], est.predict(crop, box)[0], atol=2e-3)
    np.testing.assert_allclose(data["frames"][1]["joints_mm"], est.predict(np.load(inputs[1]))[0], atol=2e-3)


def test_predict_prints_the_verdict_of_every_frame(predicted):
    _, _, printed, _ = predicted
    rows = {line.split()[0]: line.split()[1:] for line in printed.splitlines()[1:5]}
    assert printed.splitlines()[0].split() == ["file", "found", "status", "confidence"]
    assert rows["000000_depth.bin"][:2] == ["yes", "found"] and rows["hand.npy"][:2] == ["yes", "found"]
    assert rows["wall.npy"] == ["no", "too", "large", "0.00"] and rows["empty.npy"] == ["no", "no", "depth", "0.00"]
    assert "4 frame(s), 2 with a hand" in printed


def test_predict_plots_only_the_frames_with_a_hand(predicted):
    _, data, _, out = predicted
    assert [f["plot"] is None for f in data["frames"]] == [False, False, True, True]
    assert data["plots"] == [data["frames"][0]["plot"], data["frames"][1]["plot"]]
    assert sorted(p.name for p in out.parent.glob("*.png")) == sorted(
        p.split("/")[-1] for p in data["plots"])


def test_predicts_verdict_is_the_live_loops(predicted, inputs):
    """found, status and confidence are what the live loop reports for the same frame seen first."""
    from fastv2c.live.loop import LivePipeline
    from fastv2c.live.sources import Frame
    _, data, _, _ = predicted
    pipeline = LivePipeline.from_checkpoint(SHIPPED_MODEL, device="cpu", network="torch")
    for path, record in zip(inputs[1:], data["frames"][1:]):
        pipeline.reset()
        image = np.load(path)
        live = pipeline.process(Frame(image.astype(np.uint16), 1.0, MSRA.intrinsics, 0.0, 0))
        assert (live.found, live.status, round(float(live.confidence), 4)) == \
            (record["found"], record["status"], record["confidence"]), path.name


@pytest.mark.parametrize("depth_mm", [300.0, 600.0, 1000.0])
def test_the_tracker_calls_a_flat_wall_too_large(depth_mm):
    from fastv2c.live.tracking import HandTracker
    for info in (MSRA, NYU, HANDS2017):
        c = info.intrinsics
        wall = np.full((c.height, c.width), depth_mm, np.float32)
        sighting = HandTracker(info.cube_mm).look(wall, c)
        assert (sighting.found, sighting.status, sighting.confidence) == (False, "too large", 0.0), info.name


def test_the_tracker_still_finds_every_generated_hand_with_its_forearm():
    from fastv2c.live.tracking import HandTracker
    for info in (MSRA, NYU, HANDS2017):
        for subject, gesture in ((0, 0), (4, 8), (8, 16)):
            for f in synth.render_sequence(0, subject, gesture, 2, True, intrinsics=info.intrinsics,
                                           background_gap_mm=info.cube_mm):
                image = np.nan_to_num(f.crop, nan=0.0).astype(np.float32)
                assert HandTracker(info.cube_mm).look(image, info.intrinsics).found, (info.name, subject, gesture)
