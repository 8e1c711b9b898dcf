"""NYU, ICVL and HANDS2017: the descriptors, their file formats, and the whole pipeline on each layout.

Synthetic trees of each layout (fastv2c synth --format) go through preprocess, a tiny training run,
evaluation with a results file and fastv2c score; every store must hold the data set's joints in
its order, and the stored joints must equal what the generator rendered.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from fastv2c.cli import main
from fastv2c.datasets import layouts
from fastv2c.synth import generator as synth, layout_writers as synth_layouts
from fastv2c.datasets.depth_png import decode_depth_png, encode_depth_png, read_depth_png, write_depth_png
from fastv2c.datasets.full_frames import PART_FRAMES, crop_around_joints, parts
from fastv2c.store.build import preprocess
from fastv2c.store.frame_store import FrameStore, splits
from fastv2c.datasets import DATASETS, HANDS2017, ICVL, MSRA, NYU, NYU_EVAL_JOINTS, DatasetInfo, get_dataset

pytest.importorskip("scipy", reason="NYU's joint_data.mat needs SciPy (the test extra has it)")

FORMATS = ("nyu", "icvl", "hands2017")
OPTIONS = synth.SynthOptions(frames_per_sequence=3)
SUBJECTS, GESTURES = [0, 1], [0, 1, 2, 3]


# --- descriptors ---------------------------------------------------------------------------------

def test_descriptors_hold_each_data_sets_facts():
    assert [d.joints for d in (MSRA, NYU, ICVL, HANDS2017)] == [21, 14, 16, 21]
    assert (NYU.intrinsics.width, NYU.intrinsics.height, NYU.intrinsics.fx) == (640, 480, 588.036865)
    assert (HANDS2017.intrinsics.cx, HANDS2017.intrinsics.cy) == (315.944855, 245.287079)
    assert ICVL.intrinsics.fx != MSRA.intrinsics.fx  # ICVL's own camera, not MSRA's
    assert NYU.results_camera == (588.03, -587.07, 320.0, 240.0)
    assert ICVL.results_camera[:2] == (240.99, 240.96)
    assert len(NYU_EVAL_JOINTS) == 14 and NYU_EVAL_JOINTS[-3:] == (30, 31, 32)
    assert MSRA.test_groups == tuple(range(9)) and NYU.test_groups == ICVL.test_groups == HANDS2017.test_groups == (1,)
    for d in DATASETS.values():
        assert get_dataset(d.name) is d and get_dataset(d.name.upper()) is d
        # every joint is on the skeleton, and the skeleton is a tree (J - 1 bones) or close to it
        touched = {j for e in d.edges for j in e}
        assert touched == set(range(d.joints)), d.name


def test_descriptor_refuses_bad_facts_and_bad_folds():
    with pytest.raises(ValueError, match="unknown data set 'kinect'"):
        get_dataset("kinect")
    with pytest.raises(ValueError, match="edges"):
        DatasetInfo(name="x", title="x", intrinsics=MSRA.intrinsics, depth_unit_mm=1.0, joint_names=("a", "b"),
                    edges=((0, 2),), groups=("train", "test"), split="fixed", default_test_group=1, cube_mm=200.0,
                    segmentation="none", results_camera=(1.0, 1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="must be 1"):
        NYU.check_test_group(0)
    with pytest.raises(ValueError, match="0..8"):
        MSRA.check_test_group(9)


# --- file formats --------------------------------------------------------------------------------

@pytest.mark.parametrize("encoding", ["gray16", "nyu"])
def test_depth_png_round_trip_is_exact(encoding, tmp_path):
    rng = np.random.default_rng(0)
    depth = rng.integers(0, 65536, size=(37, 53)).astype(np.uint16)
    depth[0, 0], depth[-1, -1] = 0, 65535
    path = write_depth_png(tmp_path / "d.png", depth, encoding)
    assert np.array_equal(read_depth_png(path, encoding), depth)


def test_depth_png_refuses_the_wrong_kind_of_image(tmp_path):
    from PIL import Image

    depth = np.full((8, 8), 500, np.uint16)
    with pytest.raises(ValueError, match="RGB PNG; depth PNGs of this data set are 16-bit"):
        decode_depth_png(encode_depth_png(depth, "nyu"), "gray16", "x.png")
    with pytest.raises(ValueError, match="16-bit greyscale PNG; NYU depth PNGs are 8-bit RGB"):
        decode_depth_png(encode_depth_png(depth, "gray16"), "nyu", "x.png")
    Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / "eight.png")
    with pytest.raises(ValueError, match="eight.png: an 8-bit greyscale PNG"):
        read_depth_png(tmp_path / "eight.png", "gray16")
    good = encode_depth_png(depth, "gray16")
    (tmp_path / "cut.png").write_bytes(good[: len(good) // 2])
    with pytest.raises(ValueError, match="cut.png: cannot decode the PNG"):
        read_depth_png(tmp_path / "cut.png", "gray16")
    (tmp_path / "text.png").write_text("not an image")
    with pytest.raises(ValueError, match="not a PNG file"):
        read_depth_png(tmp_path / "text.png", "gray16")
    (tmp_path / "dir.png").mkdir()
    with pytest.raises(ValueError, match="a directory, not a regular file"):
        read_depth_png(tmp_path / "dir.png", "gray16")


def test_label_files_name_the_bad_line(tmp_path):
    good = b"a.png 1 2 3\nb.png 4 5 6\n"
    names, rows = layouts.parse_labels(good, "f.txt", 3)
    assert names == ["a.png", "b.png"] and rows.tolist() == [[1, 2, 3], [4, 5, 6]]
    # CRLF, tabs and trailing spaces as the public files have them
    assert layouts.parse_labels(b"a.png\t1\t2\t3 \r\nb.png 4 5 6\r\n", "f.txt", 3)[1].shape == (2, 3)
    for data, message in [(b"a 1 2 3\nb 4 5\n", "f.txt, line 2: 2 values after the image name, expected 3"),
                          (b"a 1 2 3\nb 4 x 6\n", "f.txt, line 2: 'x' is not a number"),
                          (b"a 1 2 3\nb 4 nan 6\n", "f.txt, line 2: a value is not finite"),
                          (b"\n\n", "f.txt: the label file is empty"),
                          (b"a 1 2 \xff\n", "not a text label file")]:
        with pytest.raises(ValueError, match=message):
            layouts.parse_labels(data, "f.txt", 3)


def test_uvd_and_xyz_are_inverse_with_y_up():
    rng = np.random.default_rng(1)
    xyz = rng.uniform([-100, -100, 200], [100, 100, 600], size=(50, 3))
    for d in (NYU, ICVL, HANDS2017):
        uvd = layouts.xyz_to_uvd(xyz, d)
        assert np.allclose(layouts.uvd_to_xyz(uvd, d), xyz)
        above = xyz[:, 1] > 0  # y up: points above the optical axis land above the principal point
        assert np.all(uvd[above, 1] < d.intrinsics.cy)


def test_hands2017_file_has_y_down_and_reads_back_y_up(tmp_path):
    joints = np.tile(np.array([10.0, 20.0, 400.0]), (1, 21, 1))
    (tmp_path / layouts.HANDS2017_LABELS).write_text(layouts.hands2017_label_text(["image_D00000001.png"], joints))
    first_y = float((tmp_path / layouts.HANDS2017_LABELS).read_text().split()[2])
    assert first_y == -20.0
    _, back = layouts.read_hands2017_labels(tmp_path / layouts.HANDS2017_LABELS)
    assert np.allclose(back, joints)


def test_joint_maps_take_the_generators_joints_to_each_data_set():
    for d in (NYU, ICVL, HANDS2017):
        w = synth_layouts.joint_map(d)
        assert w.shape == (d.joints, 21) and np.allclose(w.sum(axis=1), 1.0)
    hands = synth_layouts.joint_map(HANDS2017)
    assert hands[0, 0] == 1 and hands[1, 17] == 1 and hands[2, 1] == 1  # wrist, thumb mcp, index mcp
    all36 = synth_layouts.nyu_all_joints(np.arange(14 * 3, dtype=float).reshape(1, 14, 3))
    assert np.array_equal(all36[0, list(NYU_EVAL_JOINTS)], np.arange(42.0).reshape(14, 3))


def test_crop_around_joints_keeps_only_the_cube():
    c = NYU.intrinsics
    image = np.full((c.height, c.width), 900, np.uint16)          # a wall far behind
    image[200:260, 300:360] = 500                                   # the hand
    centre_uv = (330, 230)
    z = 500.0
    centre = np.array([(centre_uv[0] - c.cx) * z / c.fx, (c.cy - centre_uv[1]) * z / c.fy, z])
    crop, box = crop_around_joints(image, centre[None] + np.zeros((2, 3)), NYU, 300.0)
    assert set(np.unique(crop)) <= {0, 500} and (crop == 500).sum() == 60 * 60
    assert box.tolist() == [300, 200, 360, 260]
    assert crop_around_joints(np.zeros_like(image), centre[None], NYU, 300.0) is None


# --- the pipeline on each layout -----------------------------------------------------------------

@pytest.fixture(scope="module", params=FORMATS)
def tree(request, tmp_path_factory):
    fmt = request.param
    root = tmp_path_factory.mktemp(fmt) / "tree"
    summary = synth_layouts.generate_layout(root, fmt, OPTIONS, workers=1, progress=False, subjects=SUBJECTS,
                                            gestures=GESTURES)
    assert summary["frames"] == len(SUBJECTS) * len(GESTURES) * 3
    return fmt, root


@pytest.fixture(scope="module")
def store(tree):
    fmt, root = tree
    return fmt, root, preprocess(root, root.parent / "store", dataset=fmt, workers=1, progress=False, backend="numpy")


def _rendered_joints(fmt: str) -> np.ndarray:
    """What the generator rendered, mapped to the data set's joints, in the tree's frame order."""
    info = get_dataset(fmt)
    w = synth_layouts.joint_map(info)
    lengths = OPTIONS.sequence_lengths()
    tasks = synth_layouts.plan_layout(fmt, lengths, SUBJECTS, GESTURES)
    out = {}
    for t in tasks:
        frames = synth.render_sequence(OPTIONS.seed, t["subject"], t["gesture"], t["n"], True, OPTIONS.noise_mm,
                                       intrinsics=info.intrinsics, background_gap_mm=info.cube_mm)
        out.setdefault(t["group"], []).extend(w @ f.joints.astype(np.float64) for f in frames)
    return np.concatenate([np.stack(out[g]) for g in sorted(out)])


def test_each_layout_preprocesses_into_a_store_of_its_own_joints(store):
    fmt, root, path = store
    info = get_dataset(fmt)
    with FrameStore.open(path) as s:
        assert s.dataset is info and s.joints.shape == (24, info.joints, 3)
        assert s.manifest["joint_names"] == list(info.joint_names) and s.manifest["subjects"] == list(info.groups)
        assert s.intrinsics == info.intrinsics and s.cube_mm == info.cube_mm
        # the stored joints are the rendered ones (text and .mat round trips keep them to 1e-3 mm)
        assert np.abs(s.joints - _rendered_joints(fmt)).max() < 2e-3
        train, test = s.split(1)
        assert train.size and test.size and train.size + test.size == len(s)
        if fmt == "hands2017":  # the held-out part is the annotation's last 5%: one frame of 24 here
            assert test.tolist() == [23]
        else:  # the last subject written is the test set
            assert test.size == 12
        with pytest.raises(ValueError, match="must be 1"):
            s.split(0)
        assert len(splits(s)) == 1
        # every crop is a hand: its reference point lies near the joints (forearm pulls it a little)
        centre = (s.joints.min(axis=1) + s.joints.max(axis=1)) / 2
        assert np.median(np.linalg.norm(s.refs - centre, axis=1)) < 120.0
        assert np.all(np.diff(s.offsets) > 500)


def test_the_pipeline_runs_on_each_layout(store, tmp_path):
    """preprocess -> train (tiny) -> evaluate --results-out -> fastv2c score, end to end on the CLI."""
    fmt, root, path = store
    info = get_dataset(fmt)
    run = tmp_path / "run"
    assert main(["train", str(path), "--test-subject", "1", "--out", str(run), "--grid", "16", "--epochs", "1",
                 "--batch-size", "4", "--no-progress", "--eval-frames", "0", "--device", "cpu"]) == 0
    assert main(["localize", str(path), "--test-subject", "1", "--epochs", "1", "--batch-size", "8", "--crop", "32",
                 "--no-progress", "--device", "cpu"]) == 0
    with FrameStore.open(path, refs="loc-fold1") as s:
        assert s.valid().all()
    from fastv2c.nn.weights import load_model
    model, cfg = load_model(run / "model.safetensors")
    assert model.joints == info.joints and cfg["dataset"] == fmt and cfg["joint_names"] == list(info.joint_names)
    results = tmp_path / "results.txt"
    assert main(["evaluate", str(run / "model.safetensors"), str(path), "--test-subject", "1", "--out",
                 str(tmp_path / "eval"), "--backend", "numpy", "--results-out", str(results), "--no-progress"]) == 0
    fold = json.loads((tmp_path / "eval" / "fold1.json").read_text())
    lines = results.read_text().splitlines()
    assert len(lines[0].split()) == 3 * info.joints
    assert main(["score", str(results), "--dataset", fmt, "--gt", str(tmp_path / "results_gt.txt"),
                 "--out", str(tmp_path / "score")]) == 0
    scored = json.loads((tmp_path / "score" / "score.json").read_text())
    assert abs(scored["files"][0]["mean_error_mm"] - fold["mean_error_mm"]) < 0.01
    png = {"nyu": root / "test" / layouts.nyu_image_name(0),
           "icvl": root / "Testing" / "Depth" / layouts.icvl_image_name("test_seq_1", 0),
           "hands2017": root / "images" / layouts.hands2017_image_name(23)}[fmt]
    assert main(["predict", str(run / "model.safetensors"), str(png), "--out", str(tmp_path / "joints.json"),
                 "--plot"]) == 0
    predicted = json.loads((tmp_path / "joints.json").read_text())
    assert predicted["dataset"] == fmt and predicted["joint_names"] == list(info.joint_names)
    assert np.array(predicted["frames"][0]["joints_mm"]).shape == (info.joints, 3)
    assert (tmp_path / f"{png.stem}.png").is_file()


def test_a_wrong_or_damaged_layout_gets_one_clear_error(tree, tmp_path):
    fmt, root = tree
    other = {"nyu": "icvl", "icvl": "hands2017", "hands2017": "nyu"}[fmt]
    with pytest.raises(FileNotFoundError, match=f"use dataset='{fmt}'"):
        parts(other, root)
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    if fmt == "nyu":  # one image too few for joint_data.mat
        (bad / "test" / layouts.nyu_image_name(0)).unlink()
        with pytest.raises(ValueError, match="lists 12 frames but .* holds 11 depth_1_"):
            parts(fmt, bad)
        assert len(parts(fmt, bad, skip_bad=True)[0]) == 2
    elif fmt == "icvl":  # a label line with a joint missing
        labels = bad / "Training" / "labels.txt"
        text = labels.read_text().splitlines()
        text[4] = " ".join(text[4].split()[:-3])
        labels.write_text("\n".join(text) + "\n")
        with pytest.raises(ValueError, match=r"labels.txt, line 5: 45 values after the image name, expected 48"):
            parts(fmt, bad)
    else:  # an 8-bit image in place of a 16-bit one
        from PIL import Image
        Image.fromarray(np.zeros((480, 640), np.uint8)).save(bad / "images" / layouts.hands2017_image_name(3))
        with pytest.raises(ValueError, match="image_D00000004.png: an 8-bit greyscale PNG"):
            preprocess(bad, tmp_path / "store", dataset=fmt, workers=1, progress=False)
        assert not (tmp_path / "store").exists()  # nothing written half (STORE.partial resumes that run)
        out = preprocess(bad, tmp_path / "store2", dataset=fmt, workers=1, progress=False, skip_bad=True)
        with FrameStore.open(out) as s:
            assert len(s) == 23 and s.manifest["skipped"] == 1


def test_parts_split_long_sequences(monkeypatch, tree):
    fmt, root = tree
    import fastv2c.datasets.full_frames as ff
    monkeypatch.setattr(ff, "PART_FRAMES", 5)
    ps, _ = parts(fmt, root)
    assert all(p.count <= 5 for p in ps) and sum(p.count for p in ps) == 24
    assert len({p.chunk for p in ps}) == len(ps)
    assert PART_FRAMES == 250


def test_icvl_rotated_copies_only_when_asked(tmp_path):
    fmt, bad = "icvl", tmp_path / "icvl"
    synth_layouts.generate_layout(bad, fmt, synth.SynthOptions(frames_per_sequence=2), workers=1, progress=False,
                                  subjects=[0, 1], gestures=[0, 1])
    labels = bad / "Training" / "labels.txt"
    first = labels.read_text().splitlines()[0]
    name, rest = first.split(None, 1)
    rotated = f"45/{name}"  # ICVL's rotated copies: <rotation>/<sequence>/image_NNNN.png
    (bad / "Training" / "Depth" / rotated).parent.mkdir(parents=True)
    shutil.copy(bad / "Training" / "Depth" / name, bad / "Training" / "Depth" / rotated)
    labels.write_text(labels.read_text() + f"{rotated} {rest}\n")
    count = lambda ps: sum(p.count for p in ps)  # noqa: E731
    plain, _ = parts(fmt, bad)
    with_rotated, names = parts(fmt, bad, icvl_rotated=True)
    assert count(with_rotated) == count(plain) + 1 and "45/" + name.split("/")[0] in names
    with pytest.raises(ValueError, match="an ICVL option"):
        parts("nyu", bad, icvl_rotated=True)
    out = preprocess(bad, tmp_path / "store", dataset=fmt, workers=1, progress=False, icvl_rotated=True)
    with FrameStore.open(out) as s:
        assert len(s) == count(plain) + 1


def test_an_icvl_layout_too_small_for_its_two_test_files_is_refused_before_any_work(tmp_path):
    with pytest.raises(ValueError, match="at least two gestures"):
        synth_layouts.generate_layout(tmp_path / "icvl", "icvl", OPTIONS, workers=1, progress=False,
                                      subjects=[0, 1], gestures=[0])
    assert not (tmp_path / "icvl" / "Training").exists()
