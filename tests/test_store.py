"""The packed store: zero-copy reads, gather, splits, alternative reference sources, refusing bad stores,
checksums and the shared lock an open store holds (the cross-process cases are in test_locks.py)."""

import gc
import json
import pickle
import shutil

import numpy as np
import pytest

from fastv2c.datasets.msra import read_msra
from fastv2c.store.build import preprocess
from fastv2c.store.frame_store import FrameStore, partial_path, splits
from fastv2c.files import FolderLocked, file_checksum, folder_lock
from test_msra_reader import write_tree


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    base = tmp_path_factory.mktemp("store")
    root = write_tree(base / "MSRA", frames=2, seed=3)
    store = preprocess(root, base / "store", workers=1, progress=False)
    return root, store


@pytest.fixture
def store_copy(built, tmp_path):
    dst = tmp_path / "store"
    shutil.copytree(built[1], dst)
    return dst


def test_arrays_match_the_tree(built):
    root, path = built
    data = read_msra(root)
    s = FrameStore.open(path)
    n = len(data)
    assert len(s) == n and s.depth.dtype == np.uint16
    assert s.offsets.dtype == np.int64 and s.offsets.shape == (n + 1,)
    assert s.boxes.shape == (n, 4) and s.joints.shape == (n, 21, 3) and s.joints.dtype == np.float32
    assert s.subject.dtype == np.int16 and s.gesture.dtype == np.int16 and s.frame.dtype == np.int32
    assert s.refs.shape == (n, 3) and s.refs.dtype == np.float64 and s.ref_source == "com"
    np.testing.assert_array_equal(s.depth, data.depth)  # uint16 holds the whole-mm float32 exactly
    np.testing.assert_array_equal(s.joints, data.joints)
    np.testing.assert_array_equal(s.subject, data.subject)
    np.testing.assert_array_equal(s.frame, data.frame)
    assert s.intrinsics.fx == 241.42 and s.cube_mm == 200.0
    assert s.manifest["frames"] == n and s.manifest["depth_dtype"] == "uint16"


def test_crop_is_a_read_only_view(built):
    s = FrameStore.open(built[1])
    crop = s.crop(7)
    left, top, right, bottom = s.boxes[7]
    assert crop.shape == (bottom - top, right - left)
    assert np.shares_memory(crop, s.depth)
    with pytest.raises(ValueError):
        crop[0, 0] = 1
    with pytest.raises(IndexError):
        s.crop(len(s))


def test_gather(built):
    s = FrameStore.open(built[1])
    idx = np.array([5, 0, 5, len(s) - 1])
    b = s.gather(idx)
    assert set(b) == {"index", "depth", "offsets", "boxes", "refs", "joints"}
    for k, i in enumerate(idx):
        np.testing.assert_array_equal(b["depth"][b["offsets"][k]:b["offsets"][k + 1]], s.crop(i).reshape(-1))
    np.testing.assert_array_equal(b["boxes"], s.boxes[idx])
    np.testing.assert_array_equal(b["refs"], s.refs[idx])
    assert b["depth"].dtype == np.uint16 and b["offsets"][0] == 0
    empty = s.gather(np.zeros(0, np.int64))
    assert empty["depth"].size == 0 and empty["offsets"].tolist() == [0]
    with pytest.raises(IndexError, match="indices must lie in"):
        s.gather([len(s)])
    with pytest.raises(TypeError, match="1-D integer"):
        s.gather([0.5])


def test_splits(built):
    s = FrameStore.open(built[1])
    seen = np.zeros(len(s), int)
    for k in range(9):
        train, test = s.split(k)
        assert train.dtype == np.int64 and np.all(s.subject[test] == k) and np.all(s.subject[train] != k)
        assert np.intersect1d(train, test).size == 0 and train.size + test.size == len(s)
        seen[test] += 1
    assert np.all(seen == 1)  # each frame is tested exactly once over the 9 folds
    assert len(splits(s)) == 9
    tr, te = splits(9, test_subject=3)
    assert te.tolist() == [3] and 3 not in tr and tr.size == 8
    with pytest.raises(ValueError, match="test_subject"):
        s.split(9)


def test_save_refs(store_copy):
    s = FrameStore.open(store_copy)
    refs = np.array(s.refs) + 1.5
    refs[2] = np.nan
    s.save_refs("loc-fold3", refs, note="LocalizationNet fold 3")
    again = FrameStore.open(store_copy, refs="loc-fold3")
    np.testing.assert_array_equal(again.refs, refs)
    assert again.manifest["ref_sources"]["loc-fold3"]["invalid"] == 1
    assert not again.valid()[2] and again.valid().sum() == len(s) - 1
    train, test = splits(again, test_subject=0, valid_only=True)
    assert 2 not in train and 2 not in test
    assert not list(store_copy.glob("*.tmp"))
    assert again.manifest["checksums"]["refs_loc-fold3.npy"] == file_checksum(store_copy / "refs_loc-fold3.npy")
    FrameStore.open(store_copy, refs="loc-fold3", verify=True)
    np.testing.assert_array_equal(FrameStore.open(store_copy).refs, s.refs)  # "com" untouched
    with pytest.raises(ValueError, match="shape"):
        s.save_refs("x", refs[:3])
    with pytest.raises(ValueError, match="name"):
        s.save_refs("../evil", refs)
    with pytest.raises(ValueError, match="no reference source 'nope'"):
        FrameStore.open(store_copy, refs="nope")


def test_pickle_reopens(store_copy):
    s = FrameStore.open(store_copy)
    blob = pickle.dumps(s)
    assert len(blob) < 10_000  # the path, not the arrays
    t = pickle.loads(blob)
    np.testing.assert_array_equal(t.crop(4), s.crop(4))
    s.close()
    with folder_lock(store_copy, what="writer"):  # the copy (a DataLoader worker's) takes no lock of its own
        np.testing.assert_array_equal(t.crop(4), np.asarray(s.crop(4)))


def test_an_open_store_holds_a_shared_lock_until_closed(store_copy):
    s = FrameStore.open(store_copy)
    other = FrameStore.open(store_copy)  # readers share
    with pytest.raises(FolderLocked, match="read the store, shared"):
        folder_lock(store_copy, what="writer")
    s.close()
    s.close()  # idempotent
    with pytest.raises(FolderLocked):
        folder_lock(store_copy, what="writer")  # `other` still reads it
    del other
    gc.collect()  # garbage collection lets go too
    with folder_lock(store_copy, what="writer"):
        pass
    with FrameStore.open(store_copy) as third:
        assert len(third) == len(s)
    with folder_lock(store_copy, what="writer"):
        pass
    unlocked = FrameStore.open(store_copy, lock=False)
    with folder_lock(store_copy, what="writer"):
        assert len(unlocked) == len(s)


def test_incomplete_or_damaged_store(store_copy, tmp_path):
    partial = partial_path(tmp_path / "half")
    partial.mkdir()
    with pytest.raises(FileNotFoundError, match="unfinished run"):
        FrameStore.open(tmp_path / "half")
    with pytest.raises(FileNotFoundError, match="not found"):
        FrameStore.open(tmp_path / "nothing")
    raw = (store_copy / "joints.npy").read_bytes()
    (store_copy / "joints.npy").write_bytes(raw[:-100])
    with pytest.raises(ValueError, match="joints.npy"):
        FrameStore.open(store_copy)
    (store_copy / "joints.npy").unlink()
    with pytest.raises(FileNotFoundError, match="missing joints.npy"):
        FrameStore.open(store_copy)
    manifest = json.loads((store_copy / "manifest.json").read_text())
    manifest["version"] = 99
    (store_copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="version 99"):
        FrameStore.open(store_copy)


def test_fractional_depth_is_float32(tmp_path):
    root = write_tree(tmp_path / "MSRA", frames=1, seed=5, fractional=True)
    s = FrameStore.open(preprocess(root, tmp_path / "store", workers=1, progress=False))
    assert s.depth.dtype == np.float32
    np.testing.assert_array_equal(s.depth, read_msra(root).depth)  # never rounded
