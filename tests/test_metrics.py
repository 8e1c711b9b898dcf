"""Metrics on hand-built cases with known errors, and the plots written as real PNGs."""

import numpy as np
import pytest

from fastv2c.eval import metrics
from fastv2c.eval import plots


def _offsets_case():
    """3 frames x 21 joints: frame f has every joint off by a known vector, joint 0 extra."""
    gt = np.zeros((3, 21, 3))
    gt[..., 2] = 300.0
    pred = gt.copy()
    pred[0, :, 0] += 3.0            # every joint 3 mm off along x
    pred[1, :, 1] -= 4.0            # 4 mm off along y
    pred[2, :, :2] += (6.0, 8.0)    # 10 mm off (6-8-10 triangle)
    pred[2, 5] += (0.0, 0.0, 30.0)  # one joint of frame 2 far off: sqrt(36 + 64 + 900)
    return pred, gt


def test_joint_errors_known_values():
    pred, gt = _offsets_case()
    err = metrics.joint_errors(pred, gt)
    assert err.shape == (3, 21)
    np.testing.assert_allclose(err[0], 3.0)
    np.testing.assert_allclose(err[1], 4.0)
    np.testing.assert_allclose(err[2, 5], np.sqrt(1000.0))
    np.testing.assert_allclose(np.delete(err[2], 5), 10.0)


def test_mean_and_per_joint_error():
    pred, gt = _offsets_case()
    expected_mean = (3.0 * 21 + 4.0 * 21 + 10.0 * 20 + np.sqrt(1000.0)) / 63
    assert metrics.mean_joint_error(pred, gt) == pytest.approx(expected_mean)
    per_joint = metrics.per_joint_error(pred, gt)
    assert per_joint.shape == (21,)
    np.testing.assert_allclose(np.delete(per_joint, 5), (3 + 4 + 10) / 3)
    assert per_joint[5] == pytest.approx((3 + 4 + np.sqrt(1000.0)) / 3)


def test_success_fraction_uses_the_maximum_joint_error():
    pred, gt = _offsets_case()
    d, frac = metrics.success_fraction(pred, gt)
    np.testing.assert_array_equal(d, np.arange(81.0))
    worst = [3.0, 4.0, np.sqrt(1000.0)]  # 31.6 mm: the far joint decides frame 2
    np.testing.assert_allclose(frac, [np.mean([w <= t for w in worst]) for t in d])
    assert frac[2] == 0.0
    assert frac[3] == pytest.approx(1 / 3)  # the field's "<=": an error of exactly 3 mm counts at D = 3
    assert frac[4] == pytest.approx(2 / 3)  # and exactly 4 mm at D = 4
    assert frac[31] == pytest.approx(2 / 3) and frac[32] == 1.0
    assert np.all(np.diff(frac) >= 0)


def test_exact_prediction():
    gt = np.random.default_rng(0).normal(size=(4, 21, 3)) * 50 + [0, 0, 300]
    assert metrics.mean_joint_error(gt, gt) == 0.0
    d, frac = metrics.success_fraction(gt, gt, thresholds=[0.0, 1.0])
    np.testing.assert_array_equal(frac, [1.0, 1.0])  # every error is 0 <= 0


def test_single_frame_accepted():
    gt = np.zeros((21, 3))
    pred = gt + [0, 0, 2.0]
    assert metrics.mean_joint_error(pred, gt) == pytest.approx(2.0)


def test_summary_is_json_ready():
    import json
    pred, gt = _offsets_case()
    s = metrics.summary(pred, gt)
    json.dumps(s)
    assert s["frames"] == 3
    assert set(s["per_joint_error_mm"]) == set(metrics.JOINT_NAMES)
    assert s["mean_error_mm"] == pytest.approx(metrics.mean_joint_error(pred, gt))
    assert len(s["success_fraction"]) == 81
    assert s["success_definition"] == "fraction of frames whose maximum joint error is <= D mm"


def test_summary_takes_the_data_sets_joint_names():
    from fastv2c.datasets import NYU
    gt = np.zeros((2, NYU.joints, 3)) + [0, 0, 500.0]
    pred = gt + [1.0, 0, 0]
    s = metrics.summary(pred, gt, names=NYU.joint_names)
    assert list(s["per_joint_error_mm"]) == list(NYU.joint_names)
    assert list(metrics.summary(pred, gt)["per_joint_error_mm"]) == [f"joint{j}" for j in range(NYU.joints)]
    with pytest.raises(ValueError, match="one entry per joint"):
        metrics.summary(pred, gt, names=NYU.joint_names[:3])
    assert metrics.success_at(pred, gt, (0, 1, 2)) == {"0": 0.0, "1": 1.0, "2": 1.0}


@pytest.mark.parametrize("pred, gt, match", [
    (np.zeros((2, 21, 3)), np.zeros((3, 21, 3)), "same shape"),
    (np.zeros((2, 21, 2)), np.zeros((2, 21, 2)), r"\(N, J, 3\)"),
    (np.zeros((0, 21, 3)), np.zeros((0, 21, 3)), "at least one frame"),
    (np.full((1, 21, 3), np.nan), np.zeros((1, 21, 3)), "pred must be finite"),
    (np.zeros((1, 21, 3)), np.full((1, 21, 3), np.inf), "gt must be finite"),
])
def test_bad_inputs(pred, gt, match):
    with pytest.raises(ValueError, match=match):
        metrics.mean_joint_error(pred, gt)


def test_bad_thresholds():
    with pytest.raises(ValueError, match="thresholds"):
        metrics.success_fraction(np.zeros((1, 21, 3)), np.zeros((1, 21, 3)), thresholds=[])


def _is_png(path):
    data = path.read_bytes()
    return len(data) > 1000 and data[:8] == b"\x89PNG\r\n\x1a\n"


def test_plots_written(tmp_path):
    pred, gt = _offsets_case()
    p1 = plots.plot_per_joint_error(metrics.per_joint_error(pred, gt), tmp_path / "a" / "per_joint.png")
    p2 = plots.plot_success_curve(*metrics.success_fraction(pred, gt), tmp_path / "success.png", label="test")
    assert _is_png(p1) and _is_png(p2)
    assert not list(tmp_path.rglob("*.tmp"))


def test_skeleton_plot_full_image_and_crop(tmp_path):
    img = np.zeros((240, 320), np.float32)
    img[100:140, 150:190] = 300.0
    joints = np.zeros((21, 3))
    joints[:, 0] = np.linspace(-20, 20, 21)
    joints[:, 2] = 300.0
    assert _is_png(plots.plot_skeleton(img, joints, tmp_path / "full.png", gt_mm=joints + 2.0, title="t"))
    crop = img[100:140, 150:190]
    assert _is_png(plots.plot_skeleton(crop, joints, tmp_path / "crop.png", box=(150, 100, 190, 140)))
    with pytest.raises(ValueError, match="for box"):
        plots.plot_skeleton(crop, joints, tmp_path / "bad.png", box=(150, 100, 191, 140))
    with pytest.raises(ValueError, match=r"\(21, 3\)"):
        plots.plot_skeleton(img, joints[:5], tmp_path / "bad.png")


def test_projection_matches_the_camera_model():
    from fastv2c.voxel.reference import points_to_pixels
    pts = np.array([[10.0, -20.0, 300.0], [-50.0, 40.0, 410.0]])
    np.testing.assert_allclose(plots.project_joints(pts), points_to_pixels(pts)[:, :2])
    with pytest.raises(ValueError, match="in front of the camera"):
        plots.project_joints([[0.0, 0.0, -1.0]])


def test_skeleton_of_any_data_set(tmp_path):
    from fastv2c.datasets import DATASETS
    img = np.zeros((240, 320), np.float32)
    for info in DATASETS.values():
        joints = np.zeros((info.joints, 3))
        joints[:, 0] = np.linspace(-20, 20, info.joints)
        joints[:, 2] = 300.0
        assert _is_png(plots.plot_skeleton(img, joints, tmp_path / f"{info.name}.png", edges=info.edges,
                                           gt_mm=joints + 1.0))
        colours = plots.edge_colours(info.edges)
        assert len(colours) == len(info.edges)
        # the bones of one chain share a colour: an edge whose parent has one child takes its parent edge's
        into = {b: i for i, (_, b) in enumerate(info.edges)}
        for i, (a, _) in enumerate(info.edges):
            if a in into and sum(p == a for p, _ in info.edges) == 1:
                assert colours[i] == colours[into[a]]
    assert len(set(plots.edge_colours(plots.SKELETON_EDGES))) == 5  # MSRA: one colour per finger


def test_grouped_per_joint_plot(tmp_path):
    from fastv2c.datasets import ICVL
    a, b = np.linspace(5, 20, ICVL.joints), np.linspace(8, 12, ICVL.joints)
    assert _is_png(plots.plot_per_joint_errors([("a", a), ("b", b)], tmp_path / "pj.png", names=ICVL.joint_names))
    with pytest.raises(ValueError, match="same number of joints"):
        plots.plot_per_joint_errors([("a", a), ("b", b[:3])], tmp_path / "bad.png")
    with pytest.raises(ValueError, match="one entry per joint"):
        plots.plot_per_joint_errors([("a", a)], tmp_path / "bad.png", names=["x"])


def test_skeleton_edges_form_a_tree():
    assert len(plots.SKELETON_EDGES) == 20
    children = [c for _, c in plots.SKELETON_EDGES]
    assert sorted(children) == list(range(1, 21))
