"""The synthetic MSRA generator: hand model, ray casting, statistics, determinism, resumable writing."""

import json

import numpy as np
import pytest

from fastv2c.synth import hand_model as hm
from fastv2c.datasets import msra_format as mf
from fastv2c.synth import render, generator as synth
from fastv2c.voxel.reference import depth_to_points, points_to_pixels, reference_point, segment_hand


# --- hand model ---------------------------------------------------------------------------------

def test_skeleton_follows_notes_section_6():
    shape = hm.HandShape()
    joints = hm.pose_hand(shape, hm.Pose()).joints
    assert joints.shape == (21, 3)
    np.testing.assert_allclose(joints[0], 0.0)
    for f, name in enumerate(hm.FINGERS):
        mcp, pip, dip, tip = joints[1 + 4 * f:5 + 4 * f]
        np.testing.assert_allclose(mcp[:2], hm.KNUCKLES[name])
        got = [np.linalg.norm(pip - mcp), np.linalg.norm(dip - pip), np.linalg.norm(tip - dip)]
        np.testing.assert_allclose(got, hm.BONES[name], atol=1e-9)
    thumb = joints[17:21]
    np.testing.assert_allclose(thumb[0, :2], hm.THUMB_BASE)
    np.testing.assert_allclose(np.linalg.norm(np.diff(thumb, axis=0), axis=1), hm.THUMB_BONES, atol=1e-9)
    assert 28 <= np.linalg.norm(thumb[0]) <= 36  # "base about 30 from the wrist"


def test_subjects_have_distinct_scales_within_range():
    scales = [hm.HandShape.for_subject(0, s).scale for s in range(9)]
    assert all(0.86 <= s <= 1.08 for s in scales)
    assert len(set(np.round(scales, 6))) == 9
    assert hm.HandShape.for_subject(0, 3) == hm.HandShape.for_subject(0, 3)
    assert hm.HandShape.for_subject(0, 3) != hm.HandShape.for_subject(1, 3)


def test_gestures_are_distinct_in_range_and_thumb_contacts_touch():
    shape = hm.HandShape()
    poses = {g: hm.gesture_pose(g, shape) for g in mf.GESTURES}
    assert set(poses) == set(hm.GESTURE_TARGETS)
    joints = {g: hm.pose_hand(shape, p).joints for g, p in poses.items()}
    names = list(joints)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert np.abs(joints[a] - joints[b]).max() > 15.0, (a, b)
    for g, p in poses.items():
        c = p.clipped()
        np.testing.assert_array_equal(c.fingers, p.fingers)
        np.testing.assert_array_equal(c.thumb, p.thumb)
    for s in (0, 4, 8):
        shape = hm.HandShape.for_subject(0, s)
        for g in ("6", "7", "8", "IP", "MP", "RP", "T", "TIP"):
            assert hm.contact_error(shape, hm.gesture_pose(g, shape), g) < 1.0, (s, g)
    # Y spreads thumb and little; L thumb and index; I the little finger only.
    y, l, i = joints["Y"], joints["L"], joints["I"]
    assert y[16, 1] > 120 and y[20, 0] > 80 and y[4, 1] < 100
    assert l[4, 1] > 120 and l[20, 0] > 80 and l[16, 1] < 100
    assert i[16, 1] > 120 and i[4, 1] < 100 and i[20, 0] < 40
    with pytest.raises(ValueError, match="gesture"):
        hm.gesture_pose("X", shape)


# --- ray casting --------------------------------------------------------------------------------

def _hull_distance(p, c: hm.Capsule, samples=1501):
    """min over the segment of |p - centre(s)| - radius(s): <= 0 inside the convex hull of the spheres."""
    s = np.linspace(0.0, 1.0, samples)
    centres = c.a[None] + s[:, None] * (c.b - c.a)[None]
    radii = c.ra + s * (c.rb - c.ra)
    d = np.linalg.norm(p[:, None, :] - centres[None], axis=2) - radii[None]
    return d.min(axis=1)


@pytest.mark.parametrize("ra, rb", [(9.0, 7.0), (8.0, 8.0), (6.0, 11.0)])
def test_capsule_hit_lies_on_the_hull_and_is_the_first_hit(ra, rb):
    rng = np.random.default_rng(7)
    a = np.array([5.0, -3.0, 300.0])
    b = a + rng.normal(0, 1, 3) * 25 + np.array([0, 0, 10.0])
    cap = hm.Capsule(a, b, ra, rb)
    box = render.project_boxes(*render.primitive_bounds(hm.HandGeometry(np.zeros((21, 3)), [cap], [])))[0]
    rays = render.RayGrid.for_box(box)
    t = render.capsule_hit(rays.X, rays.Y, rays.DD, cap)
    X, Y, t = rays.X.ravel(), rays.Y.ravel(), t.ravel()
    dirs = np.stack([X, Y, np.ones_like(X)], axis=1)
    hit = np.isfinite(t)
    assert 50 < hit.sum() < hit.size
    some = hit & (np.arange(hit.size) % 3 == 0)
    on = _hull_distance(dirs[some] * t[some, None], cap)
    assert np.abs(on).max() < 0.03  # on the surface (sampling error only)
    before = _hull_distance(dirs[some] * (t[some, None] - 0.3), cap)
    assert before.min() > 0  # nothing of the hull nearer along the ray
    # Missed rays stay outside all along.
    miss = np.flatnonzero(~hit)[::7]
    ts = np.linspace(250, 360, 400)
    for k in miss[:20]:
        assert _hull_distance(dirs[k][None] * ts[:, None], cap).min() > -0.03


def _plane_scene(depth_left: float, depth_right: float, size=(120, 160)) -> np.ndarray:
    """A frontal step: the left half at ``depth_left`` mm, the right half at ``depth_right``."""
    d = np.full(size, float(depth_left))
    d[:, size[1] // 2:] = depth_right
    return d


def test_sensor_noise_grows_with_depth_squared():
    rng = np.random.default_rng(0)
    sds = {}
    for z in (250.0, 450.0):
        exact = np.full((200, 200), z + 0.5)  # half-way between whole mm: rounding alone adds no bias
        img = render.sensor_effects(exact, rng, holes_per_kpixel=0.0)
        seen = img[img > 0]
        np.testing.assert_array_equal(seen, np.round(seen))
        sds[z] = float(np.std(seen - exact[0, 0]))
    # Rounding adds a uniform error of sd 0.29 mm; the rest grows as depth squared.
    ratio = np.sqrt(max(sds[450.0] ** 2 - 1 / 12, 0)) / np.sqrt(max(sds[250.0] ** 2 - 1 / 12, 0))
    assert abs(ratio - (450 / 250) ** 2) < 0.5, sds
    assert abs(np.sqrt(sds[450.0] ** 2 - 1 / 12) - render.NOISE_MM * (450 / 320) ** 2) < 0.2


def test_flying_pixels_lie_between_the_surfaces_of_a_depth_jump():
    rng = np.random.default_rng(1)
    img = render.sensor_effects(_plane_scene(300.0, 420.0), rng, noise_mm=0.0, holes_per_kpixel=0.0)
    between = (img > 305) & (img < 415)
    cols = np.flatnonzero(between.any(axis=0))
    assert set(cols) <= {79, 80}, cols  # only at the jump, on both sides of it
    frac = between[:, 79:81].mean()
    assert 0.05 < frac < 0.3, frac  # flying (0.3) x kept after the grazing-angle drop
    # A mix takes at most half of the other side's depth.
    assert img[:, 79][between[:, 79]].max() <= 360 and img[:, 80][between[:, 80]].min() >= 360
    none = render.sensor_effects(_plane_scene(300.0, 420.0), np.random.default_rng(1), noise_mm=0.0,
                                 holes_per_kpixel=0.0, flying=0.0)
    assert not ((none > 305) & (none < 415)).any()


def _component_sizes(mask: np.ndarray) -> list[int]:
    """Sizes of the 4-connected components of ``mask`` (a small flood fill)."""
    seen = np.zeros_like(mask)
    sizes = []
    for start in zip(*np.nonzero(mask)):
        if seen[start]:
            continue
        stack, n = [start], 0
        seen[start] = True
        while stack:
            y, x = stack.pop()
            n += 1
            for q in ((y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1)):
                if 0 <= q[0] < mask.shape[0] and 0 <= q[1] < mask.shape[1] and mask[q] and not seen[q]:
                    seen[q] = True
                    stack.append(q)
        sizes.append(n)
    return sizes


def test_small_holes_are_small_and_about_as_many_as_asked():
    rng = np.random.default_rng(2)
    img = render.sensor_effects(np.full((200, 200), 320.0), rng, holes_per_kpixel=0.5)
    sizes = _component_sizes(img[2:-2, 2:-2] == 0)
    assert 8 <= len(sizes) <= 35, sizes  # 0.5 per 1,000 of 40,000 pixels: about 20
    assert max(sizes) <= 25  # discs of radius <= 2.5 pixels (two may touch)
    assert not (render.sensor_effects(np.full((50, 50), 320.0), rng, holes_per_kpixel=0.0) == 0).any()


def test_silhouettes_against_nothing_lose_some_pixels():
    exact = np.full((100, 100), np.inf)
    exact[20:80, 20:80] = 320.0
    img = render.sensor_effects(exact, np.random.default_rng(3), holes_per_kpixel=0.0)
    assert not img[:20].any() and not img[80:].any()
    rim = np.concatenate([img[20, 21:79], img[79, 21:79], img[21:79, 20], img[21:79, 79]])
    assert 0.15 < np.mean(rim == 0) < 0.45  # drop_edge 0.3
    assert (img[22:78, 22:78] > 0).all()


def test_ellipsoid_hit_is_on_the_surface():
    R, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(3, 3)))
    e = hm.Ellipsoid(np.array([10.0, 20.0, 320.0]), R, np.array([40.0, 30.0, 14.0]))
    box = render.project_boxes(*render.primitive_bounds(hm.HandGeometry(np.zeros((21, 3)), [], [e])))[0]
    rays = render.RayGrid.for_box(box)
    t = render.ellipsoid_hit(rays.X, rays.Y, rays.DD, e)
    hit = np.isfinite(t)
    assert hit.sum() > 100 and not hit.all()  # the box is conservative
    p = np.stack([rays.X[hit], rays.Y[hit], np.ones(hit.sum())], axis=1) * t[hit, None]
    q = ((p - e.c) @ e.R) / e.s
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-9)
    p_before = np.stack([rays.X[hit], rays.Y[hit], np.ones(hit.sum())], axis=1) * (t[hit, None] - 0.05)
    assert np.all(np.linalg.norm(((p_before - e.c) @ e.R) / e.s, axis=1) > 1.0)  # the first hit


def test_strided_preview_samples_the_full_render():
    plan = synth.plan_sequence(0, 0, 4, 6)
    geom = synth._hand_geometry(plan, 0).transformed(synth._frame_rotation(plan, 0), np.array([0.0, 0.0, 320.0]))
    box = render.union_box([b for _, _, b in render.primitive_boxes(geom)])
    full, _ = render.render_depth(geom, box)
    coarse, _ = render.render_depth(geom, box, stride=4)
    np.testing.assert_array_equal(coarse, full[::4, ::4])


# --- frames and statistics ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def sample_frames():
    """Two frames from each of 17 gestures x 3 subjects (about 100 frames)."""
    out = []
    for s in (0, 4, 8):
        for g in range(17):
            plan = synth.plan_sequence(11, s, g, 20)
            for i in (0, 13):
                out.append(synth.render_frame(plan, 11, s, g, i))
    return out


def test_frames_are_whole_millimetre_crops_with_tight_boxes(sample_frames):
    for f in sample_frames:
        assert f.crop.dtype == np.float32 and f.crop.shape == (f.box[3] - f.box[1], f.box[2] - f.box[0])
        assert np.all(np.isfinite(f.crop)) and np.all(f.crop >= 0)
        np.testing.assert_array_equal(f.crop, np.round(f.crop))
        assert f.crop[0].any() and f.crop[-1].any() and f.crop[:, 0].any() and f.crop[:, -1].any()
        assert 0 <= f.box[0] and 0 <= f.box[1] and f.box[2] <= 320 and f.box[3] <= 240
        assert f.joints.shape == (21, 3) and f.joints.dtype == np.float32 and np.all(f.joints[:, 2] > 100)


def test_depth_statistics_match_msra(sample_frames):
    stats = [synth.frame_stats(f.crop, f.box) for f in sample_frames]
    pixels = np.array([s["pixels"] for s in stats])
    steps = np.concatenate([s["steps"] for s in stats])
    centres = np.array([reference_point(depth_to_points(f.crop, f.box))[2] for f in sample_frames])
    rows = np.array([points_to_pixels(reference_point(depth_to_points(f.crop, f.box))[None])[0, 1]
                     for f in sample_frames])
    # docs/design.md §4: 5,000-12,000 hand pixels; steps median 1 mm, p90 4 mm; centre median ~320 (5-95%: 236-426).
    inside = np.mean((pixels >= 5000) & (pixels <= 12000))
    assert inside >= 0.8, (inside, np.percentile(pixels, [5, 10, 50, 90, 95]))
    assert np.median(steps) == 1.0
    assert 3.0 <= np.percentile(steps, 90) <= 4.0
    assert 300 <= np.median(centres) <= 340
    assert np.mean((centres >= 220) & (centres <= 440)) >= 0.95
    # The hand centre's image row: about 135 (5-95%: 106-168) in the real set's centre files.
    assert 128 <= np.median(rows) <= 142 and np.percentile(rows, 5) >= 85 and np.percentile(rows, 95) <= 180


def test_viewpoint_distributions_follow_msra():
    plans = [synth.plan_sequence(5, s, g, 500) for s in range(9) for g in range(17)]
    yaw = np.concatenate([p.yaw for p in plans])
    pitch = np.concatenate([p.pitch for p in plans])
    depth = np.concatenate([p.depth for p in plans])
    assert abs(yaw.mean() - (-9)) < 8 and 22 < yaw.std() < 40
    assert abs(pitch.mean() - 36) < 7 and 15 < pitch.std() < 29
    lo, hi = synth.DEPTH_MM[2:]
    assert depth.min() >= lo and depth.max() <= hi and 300 <= np.median(depth) <= 345
    # Smooth sweep: consecutive frames differ by a fraction of a degree.
    assert max(np.abs(np.diff(p.yaw)).max() for p in plans) < 3.0


def test_joints_project_into_the_hand_one_radius_behind_the_skin(sample_frames):
    near, behind = [], []
    for f in sample_frames:
        uvz = points_to_pixels(f.joints.astype(np.float64))
        mask = f.crop > 0
        h, w = mask.shape
        for u, v, z in uvz:
            c, r = int(round(u)) - f.box[0], int(round(v)) - f.box[1]
            win = mask[max(r - 3, 0):max(r + 4, 0), max(c - 3, 0):max(c + 4, 0)]
            near.append(win.any())
            if 0 <= r < h and 0 <= c < w and f.crop[r, c] > 0:
                behind.append(z - f.crop[r, c])
    assert np.mean(near) >= 0.97
    # Visible joints sit a radius or so behind the surface; occluded ones further.
    assert 4.0 <= np.median(behind) <= 16.0 and np.percentile(behind, 5) > -3.0


def test_full_frame_images_segment_back_to_the_hand():
    for s, g in ((0, 0), (3, 11), (6, 16)):
        plan = synth.plan_sequence(2, s, g, 10)
        full = synth.render_frame(plan, 2, s, g, 4, full_frame=True)
        crop = synth.render_frame(plan, 2, s, g, 4)
        assert full.crop.shape == (240, 320) and list(full.box) == [0, 0, 320, 240]
        np.testing.assert_array_equal(full.joints, crop.joints)
        d0 = full.crop[full.crop > 0].min()
        assert (full.crop > d0 + 200).sum() > 5000  # a background the depth window must cut away
        _, box = segment_hand(full.crop)
        hb = crop.box
        inter = max(0, min(box[2], hb[2]) - max(box[0], hb[0])) * max(0, min(box[3], hb[3]) - max(box[1], hb[1]))
        assert inter >= 0.9 * (hb[2] - hb[0]) * (hb[3] - hb[1]), (box, hb)


# --- writing the tree ---------------------------------------------------------------------------

def test_full_sizes():
    lengths = synth.full_sequence_lengths()
    assert lengths.shape == (9, 17)
    assert list(lengths.sum(axis=1)) == list(synth.FULL_SUBJECT_FRAMES) and lengths.sum() == 76392
    assert lengths.min() >= 494 and lengths.max() <= 500
    np.testing.assert_array_equal(synth.SynthOptions(frames_per_sequence=None).sequence_lengths(), lengths)


SMALL = dict(subjects=["P0", "P5"], gestures=["1", "TIP", "Y"], progress=False)


def _tree_bytes(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_written_tree_round_trips_exactly(tmp_path):
    opts = synth.SynthOptions(seed=3, frames_per_sequence=3)
    summary = synth.generate(tmp_path, opts, workers=1, **SMALL)
    assert summary["frames_written"] == 18 and summary["sequences_written"] == 6
    manifest = json.loads((tmp_path / synth.MANIFEST).read_text())
    assert manifest["seed"] == 3 and manifest["frames_per_sequence"] == 3
    for s in (0, 5):
        for g in (mf.GESTURES.index("1"), mf.GESTURES.index("TIP"), mf.GESTURES.index("Y")):
            folder = mf.sequence_dir(tmp_path, mf.SUBJECTS[s], mf.GESTURES[g])
            assert sorted(p.name for p in folder.iterdir()) == [mf.depth_bin_name(i) for i in range(3)] + ["joint.txt"]
            joints = mf.read_joint_txt(folder / "joint.txt")
            for i, frame in enumerate(synth.render_sequence(3, s, g, 3)):
                crop, box, size = mf.read_depth_bin(folder / mf.depth_bin_name(i))
                assert crop.tobytes() == frame.crop.tobytes() and list(box) == list(frame.box) and size == (320, 240)
                assert joints[i].tobytes() == frame.joints.tobytes()
    assert not (tmp_path / "P1").exists()


def test_the_data_set_reader_reads_the_generated_tree(tmp_path):
    from fastv2c.datasets.msra import read_msra
    synth.generate(tmp_path, synth.SynthOptions(seed=6, frames_per_sequence=1), workers=2, progress=False)
    data = read_msra(tmp_path)
    assert len(data) == 153 and list(data.counts) == [1] * 153
    for i in (0, 40, 152):  # frame order: subject, then gesture, then frame number
        s, g = divmod(i, 17)
        assert (data.subject[i], data.gesture[i], data.frame[i]) == (s, g, 0)
        f = next(synth.render_sequence(6, s, g, 1))
        assert data.crop(i).tobytes() == f.crop.tobytes() and list(data.boxes[i]) == list(f.box)
        assert data.joints[i].tobytes() == f.joints.tobytes()


def test_same_seed_same_bytes_other_seed_differs_any_worker_count(tmp_path):
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    synth.generate(a, synth.SynthOptions(seed=1, frames_per_sequence=2), workers=1, **SMALL)
    synth.generate(b, synth.SynthOptions(seed=1, frames_per_sequence=2), workers=2, **SMALL)
    synth.generate(c, synth.SynthOptions(seed=2, frames_per_sequence=2), workers=1, **SMALL)
    ta, tb, tc = _tree_bytes(a), _tree_bytes(b), _tree_bytes(c)
    assert ta == tb
    assert ta.keys() == tc.keys()
    differ = [k for k in ta if k != synth.MANIFEST and ta[k] != tc[k]]
    assert len(differ) == len(ta) - 1


def test_partial_rerun_resumes_to_identical_bytes(tmp_path):
    opts = synth.SynthOptions(seed=4, frames_per_sequence=2)
    fresh, resumed = tmp_path / "fresh", tmp_path / "resumed"
    synth.generate(fresh, opts, workers=1, **SMALL)
    first = synth.generate(resumed, opts, workers=1, subjects=["P0"], gestures=["1"], progress=False)
    assert first["frames_written"] == 2
    # A killed run leaves a partial temp folder behind: it must be discarded, never renamed.
    junk = resumed / "P5" / ".Y.partial-999"
    junk.mkdir(parents=True)
    (junk / "000000_depth.bin").write_bytes(b"junk")
    second = synth.generate(resumed, opts, workers=1, **SMALL)
    assert second["frames_skipped"] == 2 and second["frames_written"] == 10
    assert not junk.exists()
    assert _tree_bytes(fresh) == _tree_bytes(resumed)
    with pytest.raises(ValueError, match="other settings"):
        synth.generate(resumed, synth.SynthOptions(seed=5, frames_per_sequence=2), **SMALL)


def test_bad_arguments(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(ValueError, match="not a folder"):
        synth.generate(f, synth.SynthOptions(frames_per_sequence=1), progress=False)
    with pytest.raises(ValueError, match="subjects"):
        synth.generate(tmp_path / "o", synth.SynthOptions(frames_per_sequence=1), subjects=["P9"], progress=False)
    with pytest.raises(ValueError, match="workers"):
        synth.generate(tmp_path / "o", synth.SynthOptions(frames_per_sequence=1), workers=0, **SMALL)
    with pytest.raises(ValueError, match="frames_per_sequence"):
        synth.generate(tmp_path / "p", synth.SynthOptions(frames_per_sequence=0), progress=False)


def test_cli(tmp_path, capsys):
    from fastv2c.cli import main
    out = tmp_path / "synth"
    rc = main(["synth", str(out), "--frames", "2", "--subjects", "P2", "--gestures", "L", "--full-frame",
               "--no-progress", "--seed", "9"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["frames_written"] == 2 and summary["full_frame"] is True
    crop, box, _ = mf.read_depth_bin(out / "P2" / "L" / "000001_depth.bin")
    assert crop.shape == (240, 320) and list(box) == [0, 0, 320, 240]
    assert mf.read_joint_txt(out / "P2" / "L" / "joint.txt").shape == (2, 21, 3)
    capsys.readouterr()
    assert main(["synth", str(out), "--frames", "3", "--no-progress"]) == 2  # the error form of every command
    err = capsys.readouterr().err
    assert err.startswith("fastv2c synth: error: ") and "other settings" in err
