"""Center files both ways: a store's refs written as V2V-PoseNet's files and read back, both MSRA releases,
the count errors, refusing to overwrite, the gaps --skip-bad leaves, other data sets' files, the command."""

import json
import re
import shutil

import numpy as np
import pytest

from fastv2c.cli import main
from fastv2c.store.centers import (FIXED_SPLIT_FILES, MSRA_SUBJECT_FRAMES_76391, MSRA_SUBJECT_FRAMES_76392,
                                  format_centers, read_center_dir, read_centers, write_center_dir)
from fastv2c.store.build import preprocess
from fastv2c.store.frame_store import FrameStore
from test_msra_reader import write_tree

FOLD_FILES = sorted(f"center_{kind}_{k}_refined.txt" for kind in ("train", "test") for k in range(9))


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(tree, store path): 9 x 17 x 2 frames, plus a source "mixed" of float64 refs with two invalid frames."""
    base = tmp_path_factory.mktemp("centers")
    tree = write_tree(base / "MSRA", frames=2, seed=5)
    path = preprocess(tree, base / "store", workers=1, progress=False)
    with FrameStore.open(path) as store:
        rng = np.random.default_rng(3)
        refs = np.column_stack([rng.uniform(-80, 80, (len(store), 2)), rng.uniform(150, 600, len(store))])
        refs[[0, 123]] = np.nan
        store.save_refs("mixed", refs, note="test refs")
    return tree, path


def as_f32(a):
    return np.asarray(a).astype(np.float32)


def test_round_trip(built, tmp_path):
    _, path = built
    out = tmp_path / "out" / "centers"  # parents created
    with FrameStore.open(path, refs="mixed") as store:
        written = write_center_dir(store, "mixed", out)
        refs = np.array(store.refs)
        counts = store.manifest["frames_per_subject"]
        subject = np.array(store.subject)
    assert sorted(p.name for p in written) == FOLD_FILES == sorted(p.name for p in out.iterdir())
    centers, folds = read_center_dir(out, counts)
    np.testing.assert_array_equal(as_f32(centers), as_f32(refs))  # NaN rows compare equal
    assert sorted(folds) == list(range(9))
    for k in range(9):
        np.testing.assert_array_equal(as_f32(folds[k]), as_f32(refs))
    # V2V's text: float32 at %.14g, 'invalid' for NaN, one line per frame, the last ending in a newline
    text = (out / "center_test_0_refined.txt").read_text()
    lines = text.split("\n")
    assert text.endswith("\n") and len(lines) - 1 == counts[0]
    assert lines[0] == "invalid"
    x, y, z = (float(np.float32(v)) for v in refs[1])
    assert lines[1] == f"{x:.14g} {y:.14g} {z:.14g}"
    train3 = read_centers(out / "center_train_3_refined.txt")
    np.testing.assert_array_equal(as_f32(train3), as_f32(refs[subject != 3]))
    # another source of the same open store; and a store given by its path
    with FrameStore.open(path) as store:
        write_center_dir(store, "mixed", tmp_path / "again")
        write_center_dir(path, "com", tmp_path / "com")
        com = np.array(store.refs)
    assert (tmp_path / "again" / "center_train_8_refined.txt").read_bytes() == \
        (out / "center_train_8_refined.txt").read_bytes()
    np.testing.assert_array_equal(as_f32(read_center_dir(tmp_path / "com", counts)[0]), as_f32(com))


def test_format_refuses_what_the_reader_would():
    assert format_centers([[1.0, -2.5, 300.0], [np.nan] * 3]) == "1 -2.5 300\ninvalid\n"
    assert format_centers([[1.0, 2.5, 300.0]], y_down=True) == "1 -2.5 300\n"
    with pytest.raises(ValueError, match=r"frame 1: .*z > 0"):
        format_centers([[1.0, 2.0, 300.0], [1.0, 2.0, -300.0]])
    with pytest.raises(ValueError, match="frame 0"):
        format_centers([[np.inf, 2.0, 300.0]])


def write_release(folder, counts, train=()):
    """Test files of the given per-subject counts (and train files for the folds in ``train``)."""
    folder.mkdir(parents=True, exist_ok=True)
    for k, n in enumerate(counts):
        (folder / f"center_test_{k}_refined.txt").write_text("1.5 -2.25 300\n" * n)
    for k in train:
        (folder / f"center_train_{k}_refined.txt").write_text("1.5 -2.25 300\n" * (sum(counts) - counts[k]))
    return folder


@pytest.mark.parametrize("release", [MSRA_SUBJECT_FRAMES_76392, MSRA_SUBJECT_FRAMES_76391])
def test_both_msra_releases_read(tmp_path, release):
    folder = write_release(tmp_path / "c", release, train=(7,))
    centers, folds = read_center_dir(folder, release)
    assert centers.shape == (sum(release), 3) and list(folds) == [7]
    assert sum(release) in (76392, 76391)


def test_crossed_releases_name_the_subject_and_both_counts(tmp_path):
    v2v = write_release(tmp_path / "v2v", MSRA_SUBJECT_FRAMES_76391)
    with pytest.raises(ValueError) as info:
        read_center_dir(v2v, MSRA_SUBJECT_FRAMES_76392)
    message = str(info.value)
    assert "center_test_7_refined.txt: center file has 8498 lines but the data set has 8499" in message
    assert ("center_test_7_refined.txt has 8,498 lines, subject P7 of this tree has 8,499 frames "
            "(the 76,391-frame release of MSRA has 8,498 for P7: ") in message
    new = write_release(tmp_path / "new", MSRA_SUBJECT_FRAMES_76392)
    with pytest.raises(ValueError, match=re.escape("center_test_7_refined.txt has 8,499 lines, subject P7 of this "
                                                   "tree has 8,498 frames (the 76,392-frame release of MSRA has "
                                                   "8,499 for P7: ")):
        read_center_dir(new, MSRA_SUBJECT_FRAMES_76391)


def test_train_file_mismatch_names_the_subjects_it_sums(tmp_path):
    folder = write_release(tmp_path / "c", MSRA_SUBJECT_FRAMES_76392)
    (folder / "center_train_3_refined.txt").write_text("1 2 300\n" * (76391 - 8498))  # V2V's train file of fold 3
    with pytest.raises(ValueError) as info:
        read_center_dir(folder, MSRA_SUBJECT_FRAMES_76392)
    message = str(info.value)
    assert ("center_train_3_refined.txt has 67,893 lines, the other subjects of this tree (all but P3) have 67,894 "
            "frames: 8,499 (P0) + 8,499 (P1) + 8,406 (P2) + 8,500 (P4) + 8,497 (P5) + 8,498 (P6) + 8,499 (P7) + "
            "8,496 (P8) (the 76,391-frame release of MSRA has 8,498 for P7: ") in message
    # one file for every frame: the total and the release
    (tmp_path / "centers.txt").write_text("1 2 300\n" * 76391)
    with pytest.raises(ValueError, match=re.escape("centers.txt has 76,391 lines, this tree has 76,392 frames "
                                                   "(the 76,391-frame release")):
        read_center_dir(tmp_path / "centers.txt", MSRA_SUBJECT_FRAMES_76392)


def test_other_mismatches_name_the_counts_without_a_release(tmp_path):
    counts = [3] * 9
    folder = write_release(tmp_path / "c", [3, 3, 3, 3, 2, 3, 3, 3, 3])
    with pytest.raises(ValueError) as info:
        read_center_dir(folder, counts)
    message = str(info.value)
    assert message.endswith("center_test_4_refined.txt has 2 lines, subject P4 of this tree has 3 frames")
    assert "release" not in message


def test_refuses_to_overwrite(built, tmp_path):
    _, path = built
    out = tmp_path / "out"
    write_center_dir(path, "com", out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    with pytest.raises(FileExistsError, match=r"already holds center_train_0_refined.txt.* and 15 more; pass overwrite=True"):
        write_center_dir(path, "mixed", out)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    write_center_dir(path, "mixed", out, overwrite=True)
    assert (out / "center_test_0_refined.txt").read_text().startswith("invalid\n")
    assert sorted(p.name for p in out.iterdir()) == FOLD_FILES  # no temp files left
    (tmp_path / "cx").mkdir()
    (tmp_path / "cx" / "centers.txt").write_text("1 2 300\n")
    with pytest.raises(FileExistsError, match="centers.txt"):
        write_center_dir(path, "com", tmp_path / "cx", overwrite=True)
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError):
        write_center_dir(path, "com", tmp_path / "file")


def test_skipped_frames_refused_or_written_as_invalid(tmp_path):
    tree = write_tree(tmp_path / "MSRA", frames=1, seed=9)
    (tree / "P2" / "5" / "000000_depth.bin").unlink()
    path = preprocess(tree, tmp_path / "store", skip_bad=True, workers=1, progress=False)
    with pytest.raises(ValueError, match=r"holds 152 frames but the tree it was built from had 153: 1 were left "
                                         r"out .*allow_gaps=True"):
        write_center_dir(path, "com", tmp_path / "out")
    assert not (tmp_path / "out").exists()  # nothing made before the refusal
    write_center_dir(path, "com", tmp_path / "out", allow_gaps=True)
    centers, _ = read_center_dir(tmp_path / "out", [17] * 9)
    gone = 2 * 17 + 4  # P2, gesture "5" (the fifth)
    assert np.isnan(centers[gone]).all()
    with FrameStore.open(path) as store:
        np.testing.assert_array_equal(as_f32(np.delete(centers, gone, axis=0)), as_f32(store.refs))
    # the counts given, and a tree that no longer matches them
    write_center_dir(path, "com", tmp_path / "given", allow_gaps=True, sequence_counts=np.ones((9, 17)))
    assert (tmp_path / "given" / "center_test_2_refined.txt").read_bytes() == \
        (tmp_path / "out" / "center_test_2_refined.txt").read_bytes()
    with pytest.raises(ValueError, match="has changed"):
        write_center_dir(path, "com", tmp_path / "x", allow_gaps=True, sequence_counts=np.full((9, 17), 2))
    shutil.rmtree(tree)
    with pytest.raises(ValueError, match="source tree cannot give them"):
        write_center_dir(path, "com", tmp_path / "y", allow_gaps=True)


def fixed_split_store(src, dst, name, joints):
    """A copy of store ``src`` relabelled as data set ``name``: frames of subjects 0..4 group 0, the rest group 1."""
    shutil.copytree(src, dst)
    subject = np.load(dst / "subject.npy")
    np.save(dst / "subject.npy", (subject >= 5).astype(np.int16))
    np.save(dst / "joints.npy", np.zeros((subject.size, joints, 3), np.float32))
    manifest = json.loads((dst / "manifest.json").read_text())
    manifest["dataset"] = name
    manifest.pop("checksums", None)
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


@pytest.mark.parametrize("name,joints,y_sign", [("nyu", 14, 1.0), ("icvl", 16, -1.0)])
def test_fixed_split_data_sets_get_one_train_and_one_test_file(built, tmp_path, name, joints, y_sign):
    _, path = built
    store_path = fixed_split_store(path, tmp_path / "store", name, joints)
    with FrameStore.open(store_path, refs="mixed") as store:
        refs, group = np.array(store.refs), np.array(store.subject)
        assert store.dataset.split == "fixed"
        written = write_center_dir(store, "mixed", tmp_path / "out")
    assert [p.name for p in written] == list(FIXED_SPLIT_FILES) == ["center_train_refined.txt", "center_test_refined.txt"]
    for g, file in enumerate(written):
        back = read_centers(file)
        back[:, 1] *= y_sign  # ICVL's files have y down
        np.testing.assert_array_equal(as_f32(back), as_f32(refs[group == g]))


def test_command_end_to_end(built, tmp_path, capsys):
    tree, path = built
    out = tmp_path / "centers"
    assert main(["export-centers", str(path), "--refs", "mixed", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"wrote {out / 'center_test_0_refined.txt'}: 34 lines, 1 invalid" in printed
    assert f"wrote {out / 'center_train_0_refined.txt'}: 272 lines, 1 invalid" in printed
    assert "18 center files from reference source 'mixed'" in printed
    assert main(["export-centers", str(path), "--refs", "mixed", str(out)]) == 2
    assert "already holds" in capsys.readouterr().err
    assert main(["export-centers", str(path), "--refs", "nope", str(tmp_path / "n")]) == 2
    assert "no reference source 'nope'" in capsys.readouterr().err
    assert main(["export-centers", str(path), "--refs", "mixed", str(out), "--overwrite"]) == 0
    # and back in: preprocess --centers reads the files it wrote
    assert main(["preprocess", str(tree), str(tmp_path / "again"), "--centers", str(out), "--workers", "1",
                 "--no-progress"]) == 0
    with FrameStore.open(tmp_path / "again", refs="centers") as again, FrameStore.open(path, refs="mixed") as store:
        np.testing.assert_array_equal(as_f32(again.refs), as_f32(store.refs))
        assert sorted(again.ref_sources) == ["centers"] + [f"centers_fold{k}" for k in range(9)] + ["com"]
