"""Skeleton plots: one colour per finger with a legend, the ground truth overlaid when known (and only
then), titles with subject, gesture and frame, for every data set, from predict and evaluate."""

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from fastv2c.datasets import DATASETS, HANDS2017, ICVL, MSRA, NYU
from fastv2c.eval import frame_info, plots


def _hand(info, z=350.0):
    """A (J, 3) hand of ``info``'s joints spread over a few cm in front of the camera."""
    j = np.zeros((info.joints, 3))
    j[:, 0] = np.linspace(-40, 40, info.joints)
    j[:, 1] = np.cos(np.arange(info.joints)) * 30
    j[:, 2] = z
    return j


def _image(info):
    img = np.zeros((info.intrinsics.height, info.intrinsics.width), np.float32)
    h, w = img.shape
    img[h // 4: 3 * h // 4, w // 4: 3 * w // 4] = 350.0
    return img


def _legend(fig):
    return [t.get_text() for t in fig.axes[0].get_legend().get_texts()]


def _close(fig):
    import matplotlib.pyplot as plt
    plt.close(fig)


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_truth_is_overlaid_only_when_given(name):
    info = DATASETS[name]
    joints = _hand(info)
    kwargs = dict(intrinsics=info.intrinsics, edges=info.edges, joint_names=info.joint_names)
    alone = plots.skeleton_figure(_image(info), joints, **kwargs)
    both = plots.skeleton_figure(_image(info), joints, gt_mm=joints + 5.0, **kwargs)
    try:
        assert len(alone.axes[0].lines) == len(info.edges)  # one line per bone
        assert len(both.axes[0].lines) == 2 * len(info.edges)  # the truth's bones too
        assert len(alone.axes[0].collections) == 1 and len(both.axes[0].collections) == 2  # joint markers
        assert plots.TRUTH_LABEL not in _legend(alone) and plots.PREDICTION_LABEL not in _legend(alone)
        assert _legend(both)[-2:] == [plots.PREDICTION_LABEL, plots.TRUTH_LABEL]
        dashed = [ln for ln in both.axes[0].lines if ln.get_linestyle() == "--"]
        assert len(dashed) == len(info.edges)
        assert {ln.get_color() for ln in dashed} == {plots.TRUTH_COLOUR}
    finally:
        _close(alone)
        _close(both)


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_one_colour_per_finger_from_the_joint_names(name):
    info = DATASETS[name]
    fig = plots.skeleton_figure(_image(info), _hand(info), intrinsics=info.intrinsics, edges=info.edges,
                                joint_names=info.joint_names)
    try:
        legend = _legend(fig)
        # every data set has the five fingers, in hand order; NYU's wrist and palm joints add palm bones
        assert legend[:5] == ["thumb", "index", "middle", "ring", "little"]
        assert legend[5:] == (["palm"] if name == "nyu" else [])
        entry = {t.get_text(): h.get_color() for t, h in zip(fig.axes[0].get_legend().get_texts(),
                                                             fig.axes[0].get_legend().legend_handles)}
        for (a, b), line in zip(info.edges, fig.axes[0].lines):
            finger = plots.finger_of(info.joint_names[b]) or plots.finger_of(info.joint_names[a]) or "palm"
            assert line.get_color() == plots.FINGER_COLOURS[finger] == entry[finger]
    finally:
        _close(fig)
    assert len(set(plots.FINGER_COLOURS.values())) == len(plots.FINGER_COLOURS)


def test_fingers_are_read_from_the_names():
    assert plots.finger_of("index_tip") == "index" and plots.finger_of("Thumb_mcp") == "thumb"
    assert plots.finger_of("wrist") is None and plots.finger_of("palm") is None
    assert [g for g, _ in plots.bone_groups(MSRA.edges, MSRA.joint_names)][:4] == ["index"] * 4
    # HANDS2017's wrist -> thumb_mcp bone belongs to the thumb (the child's finger)
    assert plots.bone_groups(HANDS2017.edges, HANDS2017.joint_names)[0][0] == "thumb"
    # names without fingers: one colour per chain, labelled in order
    groups = plots.bone_groups(MSRA.edges, [f"joint{j}" for j in range(21)])
    assert len({c for _, c in groups}) == 5 and groups[0][0] == "bones 1"


def test_titles_name_subject_gesture_and_frame():
    assert plots.frame_title(MSRA, subject="P3", gesture="TIP", frame=12) == \
        "MSRA Hand Gesture (2015): subject P3, gesture TIP, frame 12"
    assert plots.frame_title(ICVL, subject="test", gesture="test_seq_1", frame=4, note="refs com") == \
        "ICVL Hand Posture: group test, sequence test_seq_1, frame 4\nrefs com"
    assert plots.frame_title(NYU, subject="test", gesture="test", frame=7) == "NYU Hand Pose: group test, frame 7"
    assert plots.frame_title(None, frame=3) == "frame 3"
    fig = plots.skeleton_figure(_image(MSRA), _hand(MSRA), title=plots.frame_title(MSRA, subject="P0", frame=1))
    try:
        assert fig.axes[0].get_title() == "MSRA Hand Gesture (2015): subject P0, frame 1"
    finally:
        _close(fig)


@pytest.mark.parametrize("name", sorted(DATASETS))
def test_every_data_set_writes_its_skeleton_png(name, tmp_path):
    info = DATASETS[name]
    img, joints = _image(info), _hand(info)
    h, w = img.shape
    box = (w // 4, h // 4, 3 * w // 4, 3 * h // 4)
    crop = img[box[1]:box[3], box[0]:box[2]]
    title = plots.frame_title(info, subject=info.groups[-1], gesture="s", frame=0)
    for path, depth, b in ((tmp_path / "full.png", img, None), (tmp_path / "crop.png", crop, box)):
        png = plots.plot_skeleton(depth, joints, path, box=b, gt_mm=joints - 4.0, intrinsics=info.intrinsics,
                                  title=title, edges=info.edges, joint_names=info.joint_names)
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 5000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["crop.png", "full.png"]  # no temp files left


def test_bad_joint_names_are_named(tmp_path):
    with pytest.raises(ValueError, match="joint_names must have one entry per joint"):
        plots.plot_skeleton(_image(MSRA), _hand(MSRA), tmp_path / "x.png", joint_names=["a"])
    assert not (tmp_path / "x.png").exists()


# --- what a file's path says ---------------------------------------------------------------------

def test_frames_are_described_from_their_paths():
    d = frame_info.describe_depth_file
    assert d("data/P3/TIP/000012_depth.bin", "msra") == frame_info.FrameLabel("P3", "TIP", 12)
    assert d("elsewhere/000012_depth.bin", "msra") == frame_info.FrameLabel(None, None, 12)
    assert d("nyu/test/depth_1_0000013.png", "nyu") == frame_info.FrameLabel("test", None, 12)
    assert d("icvl/Testing/Depth/test_seq_1/image_0004.png", "icvl") == frame_info.FrameLabel("test", "test_seq_1", 4)
    assert d("icvl/Training/Depth/201403121135/image_0004.png", "icvl").subject == "train"
    assert d("h/images/image_D00000010.png", "hands2017") == frame_info.FrameLabel(None, None, 9)
    assert d("frame.npy", "msra") == frame_info.FrameLabel()


def _msra_sequence(folder: Path, frames=3):
    from fastv2c.datasets.msra_format import write_joint_txt
    folder.mkdir(parents=True)
    joints = np.stack([_hand(MSRA) + k for k in range(frames)]).astype(np.float32)
    write_joint_txt(folder / "joint.txt", joints)
    return joints


def test_msra_truth_comes_from_joint_txt_beside(tmp_path):
    joints = _msra_sequence(tmp_path / "P1" / "5")
    got = frame_info.truth_beside(tmp_path / "P1" / "5" / "000002_depth.bin", MSRA)
    np.testing.assert_allclose(got, joints[2], atol=1e-3)
    assert frame_info.truth_beside(tmp_path / "P1" / "5" / "frame.npy", MSRA) is None
    assert frame_info.truth_beside(tmp_path / "000000_depth.bin", MSRA) is None  # no joint.txt here
    with pytest.warns(UserWarning, match="lists 3 frames, not frame 7"):
        assert frame_info.truth_beside(tmp_path / "P1" / "5" / "000007_depth.bin", MSRA) is None
    (tmp_path / "P1" / "5" / "joint.txt").write_text("2\n1 2 3\n")
    with pytest.warns(UserWarning, match="joint.txt: not used as the ground truth"):
        assert frame_info.truth_beside(tmp_path / "P1" / "5" / "000001_depth.bin", MSRA) is None


# --- from the commands ---------------------------------------------------------------------------

@pytest.fixture
def recorded(monkeypatch):
    """The figures plot_skeleton draws, as (title, legend texts, number of lines)."""
    seen = []
    original = plots.skeleton_figure

    def spy(*args, **kwargs):
        fig = original(*args, **kwargs)
        seen.append((fig.axes[0].get_title(), _legend(fig), len(fig.axes[0].lines)))
        return fig

    monkeypatch.setattr(plots, "skeleton_figure", spy)
    return seen


def test_predict_plot_overlays_msra_truth_and_titles_the_frame(tmp_path, recorded):
    from fastv2c.cli import main
    from fastv2c.datasets.msra_format import write_depth_bin
    from fastv2c.synth.generator import SynthOptions, generate
    from fastv2c.nn.weights import save_safetensors
    from test_evaluate import tiny_config, tiny_model
    from test_msra_reader import write_tree

    # Generator frames: predict plots only frames the live tracker's first look calls a hand.
    root = tmp_path / "MSRA"
    generate(root, SynthOptions(seed=1, frames_per_sequence=2), workers=1, progress=False, subjects=["P3"],
             gestures=["TIP"])
    ckpt = tmp_path / "model.safetensors"
    save_safetensors(ckpt, tiny_model().state_dict(), tiny_config(3))
    from fastv2c.datasets.msra_format import read_depth_bin
    crop, box, _ = read_depth_bin(root / "P3" / "TIP" / "000001_depth.bin")
    image = np.zeros((240, 320), np.float32)
    left, top, right, bottom = box
    image[top:bottom, left:right] = crop
    np.save(tmp_path / "full.npy", image)
    write_depth_bin(tmp_path / "000000_depth.bin", crop, box)  # an MSRA file with no joint.txt beside
    out = tmp_path / "out" / "joints.json"
    files = [root / "P3" / "TIP" / "000001_depth.bin", tmp_path / "full.npy", tmp_path / "000000_depth.bin"]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing to warn about here
        assert main(["predict", str(ckpt), *map(str, files), "--out", str(out), "--plot"]) == 0
    frames = json.loads(out.read_text())["frames"]
    assert frames[0]["plot_ground_truth"] == str(root / "P3" / "TIP" / "joint.txt")
    assert "plot_ground_truth" not in frames[1] and "plot_ground_truth" not in frames[2]
    (t0, legend0, lines0), (t1, legend1, lines1), (t2, legend2, lines2) = recorded
    assert t0.startswith("MSRA Hand Gesture (2015): subject P3, gesture TIP, frame 1\n000001_depth.bin, refs com, "
                         "max joint error ")
    assert t1 == "MSRA Hand Gesture (2015)\nfull.npy, refs com"
    assert t2 == "MSRA Hand Gesture (2015): frame 0\n000000_depth.bin, refs com"
    assert plots.TRUTH_LABEL in legend0 and lines0 == 40
    assert plots.TRUTH_LABEL not in legend1 + legend2 and lines1 == lines2 == 20


def test_evaluate_plots_best_median_worst_over_the_truth(tmp_path, recorded):
    from fastv2c.store.build import preprocess
    from fastv2c.eval.evaluate import evaluate_fold
    from fastv2c.nn.weights import save_safetensors
    from test_evaluate import tiny_config, tiny_model
    from test_msra_reader import write_tree

    store = preprocess(write_tree(tmp_path / "MSRA", frames=2, seed=3), tmp_path / "store", workers=1, progress=False)
    ckpt = tmp_path / "model.safetensors"
    save_safetensors(ckpt, tiny_model().state_dict(), tiny_config(2))
    r = evaluate_fold(ckpt, store, 2, out_dir=tmp_path / "e", backend="numpy", progress=False)
    shown = r["skeleton_frames"]
    assert [f["plot"] for f in shown] == [str(tmp_path / "e" / f"fold2_skeleton{i}.png") for i in range(3)]
    assert [r["files"][f"skeleton{i}_png"] for i in range(3)] == [f["plot"] for f in shown]
    errors = [f["max_error_mm"] for f in shown]
    assert errors == sorted(errors) and errors[0] < errors[-1]
    assert all(Path(f["plot"]).read_bytes()[:4] == b"\x89PNG" for f in shown)
    assert len(recorded) == 3
    for (title, legend, lines), f, word in zip(recorded, shown, ("best", "median", "worst")):
        assert title.startswith(f"MSRA Hand Gesture (2015): subject P2, gesture {f['gesture']}, frame {f['frame']}\n"
                                f"max joint error {f['max_error_mm']:.1f} mm ({word} of 34 frames)")
        assert f["subject"] == "P2" and legend[-1] == plots.TRUTH_LABEL and lines == 40
    saved = json.loads((tmp_path / "e" / "fold2.json").read_text())
    assert saved["skeleton_frames"] == shown
    none = evaluate_fold(ckpt, store, 2, out_dir=tmp_path / "none", backend="numpy", progress=False, skeletons=0)
    assert none["skeleton_frames"] == [] and not list((tmp_path / "none").glob("*skeleton*"))
    with pytest.raises(ValueError, match="skeletons must be a whole number >= 0"):
        evaluate_fold(ckpt, store, 2, out_dir=tmp_path / "bad", skeletons=-1)
    assert not (tmp_path / "bad").exists()
