"""bench/bench_realism.py: its math (viewpoint angles, steps, centre pixel) and the shape of its report.

The generator's realism numbers are not asserted here: they change with the generator.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from fastv2c.synth import hand_model as hm
from fastv2c.synth import generator as synth

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_realism", ROOT / "bench" / "bench_realism.py")
br = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(br)

# |roll| <= 90 (the branch the bench reports), pitch past 90 either way, yaw all round.
ANGLES = [(0, 0, 0), (30, 20, 10), (-45, 36, -20), (-9, -30, 5), (120, 60, -85), (-170, -75, 80), (80, 95, 10),
          (-100, 100, -30), (10, -120, 45)]


def rotation(yaw, pitch, roll):
    """R = Rz(roll) @ Rx(pitch) @ Ry(yaw), built here independently of the bench and the generator."""
    y, p, r = np.deg2rad([yaw, pitch, roll])
    Ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    Rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return Rz @ Rx @ Ry


def test_rotation_angles_recover_the_angles_of_a_built_rotation():
    Rs = np.stack([rotation(*a) for a in ANGLES])
    np.testing.assert_allclose(br.rotation_angles(Rs), np.array(ANGLES, dtype=float), atol=1e-9)
    # Any rotation: the angles rebuild it, on the |roll| <= 90 branch.
    rng = np.random.default_rng(0)
    Rs = np.stack([rotation(*a) for a in rng.uniform(-180, 180, (200, 3))])
    got = br.rotation_angles(Rs)
    assert np.all(np.abs(got[:, 2]) <= 90 + 1e-9) and np.all(np.abs(got) <= 180)
    np.testing.assert_allclose(np.stack([rotation(*a) for a in got]), Rs, atol=1e-9)


def test_hand_angles_of_posed_rotated_and_moved_joints():
    rest = hm.pose_hand(hm.HandShape(), hm.Pose()).joints
    # The hand frame of the rest pose is the identity: the angles read from joints are the generator's.
    np.testing.assert_allclose(br.hand_frame(rest[None])[0], np.eye(3), atol=1e-9)
    bent = hm.Pose(fingers=np.tile([40.0, 5.0, 60.0, 30.0], (4, 1)), thumb=np.array([20.0, 30.0, 10.0, 15.0]))
    for pose in (hm.Pose(), bent):
        joints = hm.pose_hand(hm.HandShape(scale=0.9), pose).joints
        moved = np.stack([joints @ rotation(*a).T + np.array([12.0, -30.0, 320.0 + 10 * k])
                          for k, a in enumerate(ANGLES)])
        np.testing.assert_allclose(br.hand_angles(moved), np.array(ANGLES, dtype=float), atol=1e-6)
        # Each frame is a rotation, and it turns with the hand.
        frames = br.hand_frame(moved)
        np.testing.assert_allclose(frames @ frames.transpose(0, 2, 1), np.broadcast_to(np.eye(3), frames.shape),
                                   atol=1e-9)
        np.testing.assert_allclose(np.linalg.det(frames), 1.0, atol=1e-9)


def test_frame_statistics_on_a_small_crop():
    crop = np.array([[0, 300, 301, 0],
                     [305, 300, 0, 0],
                     [305, 309, 300.5, 0]], dtype=np.float32)
    assert br.hand_pixels(crop) == 7
    # Pairs with both pixels non-zero: rows (300,301) (305,300) (305,309) (309,300.5); columns (300,300) (305,305)
    # (301 over 0: no) (300 over 309).
    assert sorted(br.depth_steps(crop).tolist()) == sorted([1, 5, 4, 8.5, 0, 0, 9])
    steps = br.depth_steps(crop)
    hist = br.step_histogram(steps)
    assert hist.sum() == steps.size
    for q in (0.05, 0.5, 0.9, 0.95):
        assert br.histogram_quantile(hist, q) == pytest.approx(np.quantile(steps, q, method="inverted_cdf"))
    assert br.whole_mm(crop) == (6, 7)
    assert br.box_size((10, 20, 14, 23)) == (4, 3)
    u, v = br.centre_pixel(np.array([0.0, 0.0, 300.0]))
    assert (u, v) == pytest.approx((160.0, 120.0))
    u, v = br.centre_pixel(np.array([241.42, 241.42, 482.84]))  # half a focal length right and up
    assert (u, v) == pytest.approx((160.0 + 120.71, 120.0 - 120.71))


def test_viewpoint_sweep_and_sequence_lengths():
    angles = np.array([[0, 10, 0], [2, 11, 0], [4, 13, 0], [179, 0, 0], [-179, 0, 0]], dtype=float)
    sweep = br.viewpoint_sweep(angles, np.array([0, 0, 0, 1, 1]))
    assert sweep["sequences"] == 2
    assert sweep["yaw_range_median"] == pytest.approx(3.0)  # ranges 4 and 2 (179 -> -179 is 2 deg, unwrapped)
    assert sweep["yaw_step_median"] == pytest.approx(2.0)
    lengths = br.sequence_lengths({(0, 0): 5, (0, 1): 7, (2, 0): 6})
    assert (lengths["min"], lengths["median"], lengths["max"], lengths["total"]) == (5, 6.0, 7, 18)
    assert lengths["per_subject"] == {"P0": 12, "P2": 6}


KEYS = {"hand_pixels", "centre_depth_mm", "depth_steps_mm", "whole_mm", "centre_u_px", "centre_v_px", "box_width_px",
        "box_height_px", "yaw_deg", "pitch_deg", "roll_deg", "viewpoint_sweep", "sequence_lengths"}


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """main --generate 2 --subjects P0: its JSON and printed table."""
    out = tmp_path_factory.mktemp("realism")
    import contextlib
    import io
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert br.main(["--generate", "2", "--subjects", "P0", "--workers", "1", "--seed", "3",
                        "--label", "before", "--out", str(out)]) == 0
    return out / "bench_realism.json", buf.getvalue()


def test_generated_report_has_every_statistic(generated):
    path, printed = generated
    report = json.loads(path.read_text())
    stats = report["stats"]
    assert set(stats) == KEYS
    for key, stat in stats.items():
        assert "real" in stat and "source" in stat, key
    assert report["label"] == "before" and report["fastv2c_version"]
    assert report["synth_manifest"]["seed"] == 3 and report["synth_manifest"]["frames_per_sequence"] == 2
    assert report["frames"] == report["frames_measured"] == 34 and report["empty_frames"] == 0
    lengths = stats["sequence_lengths"]
    assert (lengths["sequences"], lengths["min"], lengths["max"], lengths["total"]) == (17, 2, 2, 34)
    assert lengths["per_subject"] == {"P0": 34}
    assert stats["whole_mm"]["fraction"] == 1.0
    assert stats["hand_pixels"]["n"] == 34 and stats["hand_pixels"]["p5"] > 0
    assert 0.0 <= stats["hand_pixels"]["fraction_in_range"] <= 1.0
    assert stats["centre_depth_mm"]["n"] == 34 and stats["centre_depth_mm"]["median"] > 0
    assert stats["yaw_deg"]["n"] == stats["pitch_deg"]["n"] == 34
    assert stats["viewpoint_sweep"]["sequences"] == 17
    steps = stats["depth_steps_mm"]
    assert steps["n"] > 0 and steps["median"] <= steps["p90"] <= steps["p95"]
    assert "| quantity | synthetic (before) | real MSRA (docs/design.md §4) |" in printed
    assert printed.count("\n|") == len(br.ROWS) + 2  # header, rule, one line per quantity


def test_max_frames_and_an_existing_tree(tmp_path, capsys):
    tree = tmp_path / "tree"
    synth.generate(tree, synth.SynthOptions(seed=1, frames_per_sequence=2), progress=False, subjects=["P1"],
                   gestures=["1", "2", "Y"], workers=1)
    assert br.main([str(tree), "--max-frames", "4", "--out", str(tmp_path)]) == 0
    report = json.loads((tmp_path / "bench_realism.json").read_text())
    assert (report["frames"], report["frames_measured"]) == (6, 4)
    assert report["stats"]["hand_pixels"]["n"] == 4
    assert report["stats"]["yaw_deg"]["n"] == 6  # the viewpoint uses every frame's joints
    assert report["label"] == "tree" and "synthetic (tree)" in capsys.readouterr().out


def test_compare_prints_both_labels(generated, tmp_path, capsys):
    path, _ = generated
    after = json.loads(path.read_text())
    after["label"] = "after"
    (tmp_path / "new.json").write_text(json.dumps(after))
    assert br.main(["--compare", str(path), str(tmp_path / "new.json")]) == 0
    out = capsys.readouterr().out
    assert "| quantity | synthetic (before) | synthetic (after) | real MSRA (docs/design.md §4) |" in out
    assert all(line.count("|") == 5 for line in out.splitlines() if line.startswith("|"))
    # The same label twice gets told apart.
    assert br.main(["--compare", str(path), str(path)]) == 0
    assert "synthetic (before, before) | synthetic (before, after)" in capsys.readouterr().out


def test_needs_exactly_one_source():
    with pytest.raises(SystemExit):
        br.main([])
    with pytest.raises(SystemExit):
        br.main(["some_tree", "--generate", "2"])
