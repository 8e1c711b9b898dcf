"""StoreBatches / make_loader: deterministic order, DDP shards, exact resume, targets that agree with the voxels."""

import numpy as np
import pytest
import torch

from fastv2c.store.torch_dataset import StoreBatches, make_loader
from fastv2c.datasets.msra_format import GESTURES, SUBJECTS, write_depth_bin, write_joint_txt
from fastv2c.store.build import preprocess
from fastv2c.store.frame_store import FrameStore
from fastv2c.voxel.reference import depth_to_points, joints_to_target, voxelize_depth
from fastv2c.spec import AugmentRanges, VoxelGrid, augmentation_params
from test_msra_reader import write_tree

GRID = VoxelGrid(grid=16, margin=2)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    base = tmp_path_factory.mktemp("ds")
    return FrameStore.open(preprocess(write_tree(base / "MSRA", frames=2, seed=7), base / "store", workers=1,
                                      progress=False))


def indices_of(batches, loader=None):
    return [b["index"].tolist() for b in (loader if loader is not None else batches)]


def test_batch_contents(store):
    sb = StoreBatches(store, np.arange(len(store)), 5, seed=3, grid=GRID)
    sb.set_epoch(2)
    batch = next(iter(sb))
    idx = batch["index"].numpy()
    assert idx.shape == (5,) and batch["index"].dtype == torch.int64
    assert batch["depth"].dtype == torch.int32  # uint16 store -> int32 tensor
    assert batch["offsets"].shape == (6,) and batch["boxes"].shape == (5, 4)
    assert batch["refs"].dtype == torch.float64 and batch["aug"].dtype == torch.float64
    assert batch["joints"].dtype == torch.float32 and batch["target"].dtype == torch.float32
    aug = augmentation_params(3, 2, idx)
    np.testing.assert_array_equal(batch["aug"].numpy(), aug)
    np.testing.assert_array_equal(batch["target"].numpy(),
                                  joints_to_target(store.joints[idx], store.refs[idx], aug, grid=GRID).astype(np.float32))
    g = store.gather(idx)
    expect = voxelize_depth(g["depth"], g["boxes"], g["offsets"], g["refs"], aug, grid=GRID, dtype=np.float32)
    assert batch["voxels"].shape == (5, 1, 16, 16, 16) and batch["voxels"].dtype == torch.float32
    np.testing.assert_array_equal(batch["voxels"].numpy(), expect)  # C++ in the worker == the NumPy reference
    assert batch["voxels"].sum() > 0


def test_order_is_a_function_of_seed_and_epoch(store):
    make = lambda seed: StoreBatches(store, np.arange(len(store)), 8, seed=seed, voxelize="none", grid=GRID)
    a, b = make(1), make(1)
    a.set_epoch(4)
    b.set_epoch(4)
    assert indices_of(a) == indices_of(b)
    b.set_epoch(5)
    assert indices_of(a) != indices_of(b)
    assert indices_of(a) != indices_of(make(2))
    flat = np.concatenate(indices_of(a))
    assert len(a) == len(store) // 8 and flat.size == len(a) * 8 and np.unique(flat).size == flat.size


@pytest.mark.filterwarnings("ignore:This DataLoader will create")
def test_order_independent_of_workers(store):
    sb = StoreBatches(store, store.split(0)[0], 7, seed=9, grid=GRID, dtype=torch.uint8)
    sb.set_epoch(1)
    ref = list(iter(sb))
    for workers in (2, 3):
        got = list(make_loader(sb, num_workers=workers))
        assert [b["index"].tolist() for b in got] == [b["index"].tolist() for b in ref]
        for x, y in zip(got, ref):
            assert torch.equal(x["voxels"], y["voxels"]) and torch.equal(x["target"], y["target"])
    assert ref[0]["voxels"].dtype == torch.uint8


@pytest.mark.parametrize("drop_last", [True, False])
def test_ddp_shards_are_disjoint_and_cover(store, drop_last):
    idx = np.arange(len(store) - 3)  # not a multiple of anything convenient
    world = [StoreBatches(store, idx, 4, seed=5, voxelize="none", grid=GRID, drop_last=drop_last, rank=r,
                          world_size=2) for r in range(2)]
    for sb in world:
        sb.set_epoch(3)
    shards = [np.concatenate(indices_of(sb)) for sb in world]
    assert len(world[0]) == len(world[1]) == len(indices_of(world[0]))
    if drop_last:
        assert np.intersect1d(*shards).size == 0
        assert shards[0].size + shards[1].size == (idx.size // 8) * 8
    else:
        assert np.array_equal(np.union1d(*shards), idx)  # every frame, the one wrap-around pad aside
        assert shards[0].size == shards[1].size == -(-idx.size // 2)


def test_set_start_batch_yields_the_tail(store):
    sb = StoreBatches(store, np.arange(len(store)), 6, seed=2, grid=GRID)
    sb.set_epoch(7)
    full = list(iter(sb))
    sb.set_start_batch(5)
    tail = list(make_loader(sb, num_workers=2))
    assert [b["index"].tolist() for b in tail] == [b["index"].tolist() for b in full[5:]]
    assert all(torch.equal(a["voxels"], b["voxels"]) for a, b in zip(tail, full[5:]))
    sb.set_epoch(7)  # resets the start
    assert len(list(iter(sb))) == len(sb)
    with pytest.raises(ValueError, match="start batch"):
        sb.set_start_batch(len(sb) + 1)


def test_invalid_refs_are_left_out(store, tmp_path):
    import shutil
    shutil.copytree(store.path, tmp_path / "s")
    s = FrameStore.open(tmp_path / "s")
    refs = np.array(s.refs)
    refs[[0, 3]] = np.nan
    s.save_refs("centers", refs)
    sb = StoreBatches(FrameStore.open(tmp_path / "s", refs="centers"), np.arange(len(s)), 4, voxelize="none",
                      grid=GRID, shuffle=False, drop_last=False)
    assert sb.dropped == 2 and 0 not in np.concatenate(indices_of(sb))


def test_bad_arguments(store):
    with pytest.raises(ValueError, match="rank"):
        StoreBatches(store, [0, 1], 1, rank=2, world_size=2)
    with pytest.raises(ValueError, match="voxelize"):
        StoreBatches(store, [0, 1], 1, voxelize="gpu")
    with pytest.raises(IndexError):
        StoreBatches(store, [len(store)], 1)
    with pytest.raises(TypeError, match="dtype"):
        StoreBatches(store, [0], 1, dtype="int7")


def test_joint_as_a_single_pixel_lands_in_the_target_voxel(tmp_path):
    """A frame whose only pixel is at a joint: the one occupied voxel is where the target points."""
    rng = np.random.default_rng(4)
    root = tmp_path / "MSRA"
    for subject in SUBJECTS:
        for gesture in GESTURES:
            folder = root / subject / gesture
            folder.mkdir(parents=True)
            joints = np.zeros((2, 21, 3), np.float32)
            for k in range(2):
                u, v, d = int(rng.integers(40, 280)), int(rng.integers(40, 200)), float(rng.integers(250, 450))
                box = np.array([u, v, u + 1, v + 1])
                crop = np.array([[d]], np.float32)
                write_depth_bin(folder / f"{k:06d}_depth.bin", crop, box)
                joints[k] = depth_to_points(crop, box)[0] + rng.normal(0, 20, (21, 3)).astype(np.float32)
                joints[k, 0] = depth_to_points(crop, box)[0]
            write_joint_txt(folder / "joint.txt", joints)
    s = FrameStore.open(preprocess(root, tmp_path / "store", workers=1, progress=False))
    # refs away from the pixel, so scale and rotation move it
    s.save_refs("off", np.array(s.refs) + rng.uniform(-50, 50, (len(s), 3)))
    s = FrameStore.open(tmp_path / "store", refs="off")
    grid = VoxelGrid(grid=32, margin=4)
    sb = StoreBatches(s, np.arange(len(s)), 16, seed=1, grid=grid, augment=AugmentRanges(), drop_last=False)
    checked = 0
    for batch in sb:
        w = batch["target"].numpy()[:, 0].astype(np.float64) * 16 + 16  # y = (w - G/2) / (G/2)
        vox = batch["voxels"].numpy()[:, 0]
        for i in range(w.shape[0]):
            if np.any(np.abs(w[i] - np.round(w[i])) < 1e-3):
                continue  # on a voxel face: float32 vs float64 may round either way
            f = np.floor(w[i]).astype(int)
            inside = np.all((f >= 0) & (f < 32))
            assert vox[i].sum() == (1 if inside else 0)
            if inside:
                assert vox[i][f[2], f[1], f[0]] == 1
                checked += 1
    assert checked > 200
