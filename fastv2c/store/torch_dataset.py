"""Training batches from a :class:`~fastv2c.store.frame_store.FrameStore`: a torch IterableDataset of whole batches.

The frame order of an epoch is a pure function of ``(seed, epoch)``: a permutation of the given
indices, cut to a multiple of ``world_size * batch_size`` (``drop_last``) or padded by wrapping
to a multiple of ``world_size`` (otherwise), then dealt to the ranks as ``order[rank::world_size]``
and cut into batches. So DDP ranks see disjoint frames that together cover the epoch, every rank
gets the same number of batches, and the order never depends on worker count.

Each batch holds what the voxelizer needs (ragged crops, boxes, refs), the spec's augmentation
rows for ``(seed, epoch, frame index)``, the normalised targets under exactly that augmentation,
and, with ``voxelize="cpu"``, the occupancy grids made in the loader worker by the C++ core.
"""

from __future__ import annotations

import functools
import logging
import os
import signal

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from fastv2c import checks as check
from fastv2c.voxel.reference import joints_to_target
from fastv2c.spec import DEFAULT_GRID, PAPER_AUGMENTATION, AugmentRanges, VoxelGrid, augmentation_params
from fastv2c.store.frame_store import FrameStore
from fastv2c.workers import end_with_parent

log = logging.getLogger(__name__)

_TORCH_DTYPES = {np.dtype(np.float32): torch.float32, np.dtype(np.float16): torch.float16,
                 np.dtype(np.uint8): torch.uint8}


def _torch_dtype(dtype) -> torch.dtype:
    if isinstance(dtype, torch.dtype):
        return dtype
    try:
        return _TORCH_DTYPES[np.dtype(dtype)]
    except (TypeError, KeyError):
        raise TypeError(f"dtype must be a torch dtype (e.g. torch.float32) or float32/float16/uint8, got {dtype!r}") from None


def _key(x: int) -> int:
    return int(x) & 0xFFFFFFFFFFFFFFFF


def epoch_order(indices: np.ndarray, seed: int, epoch: int, shuffle: bool) -> np.ndarray:
    """The frames of one epoch in order (before sharding): a pure function of (seed, epoch)."""
    if not shuffle:
        return indices.copy()
    rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([_key(seed), _key(epoch), 0x53746F72])))
    return indices[rng.permutation(indices.size)]


class StoreBatches(IterableDataset):
    """Batches of frames ``indices`` of ``store`` for one rank; iterate once per epoch.

    Args:
        store: a :class:`FrameStore` (or its path, opened with ``refs="com"``).
        indices: frame indices (e.g. ``store.split(k)[0]``); frames whose reference point is NaN
            ('invalid' in a center file) are left out, with a logged warning.
        batch_size: frames per batch on this rank.
        seed: seeds the order and the augmentation.
        augment: :class:`~fastv2c.spec.AugmentRanges`, or ``None`` for identity.
        grid: voxel grid (cube, side, margin) of the targets and voxels.
        voxelize: ``"cpu"`` adds ``"voxels"`` (B, 1, G, G, G) made in the worker by the C++ core;
            ``"compact"`` adds ``"occupied"`` (K,) int32 instead, the batch's occupied voxels as flat
            indices into ``(B, 1, G, G, G)`` (a few thousand a frame where a grid is ``G**3`` bytes: what
            travels through the workers' IPC and PCIe; the step sets them in a zeroed grid);
            ``"none"`` leaves voxelization to the training step (e.g. Warp on the GPU).
        dtype: torch dtype of ``"voxels"`` (float32, float16, bfloat16 or uint8).
        near_tiles: a tile side: with ``voxelize="cpu"`` or ``"compact"`` each batch also holds ``"near_tiles"`` (B,)
            int64, the tiles of that side that FastV2CNet's gather block computes for each grid
            (:func:`fastv2c.voxel.near_tile_counts`), counted in the worker; ``None``: not counted.
        front_tiles: a tile side of FastV2CNet's gather front (``gather_front=True``): each batch also holds
            ``"near_front_tiles"`` (B,) int64, the front's tiles the hand changes in each grid; ``None``: not counted.
        shuffle, drop_last: as for a DataLoader; DDP needs ``drop_last=True`` or the wrap padding.
        rank, world_size: this process's shard.
        threads: C++ threads per batch (default: 1 inside a loader worker, all cores otherwise).

    A batch is a dict of tensors: ``index`` (B,) int64, ``depth`` (P,) int32 when the store holds
    uint16 mm, else float32, ``offsets`` (B+1,) int64, ``boxes`` (B, 4) int64, ``refs`` (B, 3)
    float64, ``aug`` (B, 5) float64, ``joints`` (B, 21, 3) float32 mm, ``target`` (B, 21, 3)
    float32, and ``voxels`` (``occupied`` for ``"compact"``; with ``near_tiles`` when asked for) when
    the worker voxelizes.
    """

    def __init__(self, store, indices, batch_size: int, *, seed: int = 0,
                 augment: AugmentRanges | None = PAPER_AUGMENTATION, grid: VoxelGrid = DEFAULT_GRID,
                 voxelize: str = "cpu", dtype=torch.float32, shuffle: bool = True, drop_last: bool = True,
                 rank: int = 0, world_size: int = 1, threads: int | None = None, near_tiles: int | None = None,
                 front_tiles: int | None = None):
        super().__init__()
        if not isinstance(store, FrameStore):
            store = FrameStore.open(store)
        self.store = store
        idx = store.check_indices(indices)
        valid = store.valid()[idx]
        if not valid.all():
            log.warning("StoreBatches: leaving out %d frame(s) whose %r reference point is invalid (NaN)",
                        int((~valid).sum()), store.ref_source)
        self.indices = idx[valid]
        self.dropped = int((~valid).sum())
        for name, value, low in (("batch_size", batch_size, 1), ("world_size", world_size, 1), ("rank", rank, 0)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        if rank >= world_size:
            raise ValueError(f"rank must be in [0, world_size={world_size}), got {rank}")
        if voxelize not in ("cpu", "compact", "none"):
            raise ValueError(f"voxelize must be 'cpu', 'compact' or 'none', got {voxelize!r}")
        if voxelize == "compact" and batch_size * grid.voxels > np.iinfo(np.int32).max:
            raise ValueError(f"voxelize='compact' indexes a batch's grids with int32: batch_size * G^3 = "
                             f"{batch_size * grid.voxels:,} is too many voxels; use voxelize='cpu' or a smaller batch")
        if augment is not None and not isinstance(augment, AugmentRanges):
            raise TypeError(f"augment must be an AugmentRanges or None, got {type(augment).__name__}")
        if not isinstance(grid, VoxelGrid):
            raise TypeError(f"grid must be a VoxelGrid, got {type(grid).__name__}")
        self.batch_size, self.rank, self.world_size = int(batch_size), int(rank), int(world_size)
        self.seed, self.augment, self.grid, self.voxelize = int(seed), augment, grid, voxelize
        self.dtype = _torch_dtype(dtype)
        self.near_tiles, self.front_tiles = _checked_counts(near_tiles, front_tiles, grid, voxelize)
        self.shuffle, self.drop_last, self.threads = bool(shuffle), bool(drop_last), threads
        self.epoch, self.start_batch = 0, 0

    def set_epoch(self, epoch: int) -> None:
        """Choose the epoch (its order and augmentation); also resets the start batch to 0."""
        self.epoch, self.start_batch = int(epoch), 0

    def set_start_batch(self, k: int) -> None:
        """Begin the next iteration at batch ``k`` of this epoch (exact mid-epoch resume)."""
        if not 0 <= int(k) <= len(self):
            raise ValueError(f"start batch must be in [0, {len(self)}], got {k!r}")
        self.start_batch = int(k)

    def shard(self, epoch: int | None = None) -> np.ndarray:
        """This rank's frames of the epoch, in order."""
        order = epoch_order(self.indices, self.seed, self.epoch if epoch is None else epoch, self.shuffle)
        w, b = self.world_size, self.batch_size
        if self.drop_last:
            order = order[:(order.size // (w * b)) * w * b]
        elif order.size % w:
            order = np.resize(order, order.size + (-order.size) % w)  # wrap-around padding
        return order[self.rank::w]

    def __len__(self) -> int:
        n = self.indices.size
        w, b = self.world_size, self.batch_size
        if self.drop_last:
            return n // (w * b)
        per_rank = -(-n // w)
        return -(-per_rank // b)

    def make_batch(self, idx: np.ndarray, epoch: int | None = None) -> dict:
        """The batch dict of frames ``idx`` (see the class docstring)."""
        epoch = self.epoch if epoch is None else epoch
        b = self.store.gather(idx)
        aug = augmentation_params(self.seed, epoch, b["index"], self.augment)
        target = joints_to_target(b["joints"], b["refs"], aug, grid=self.grid).astype(np.float32)
        depth = b["depth"].astype(np.int32) if b["depth"].dtype == np.uint16 else b["depth"]
        out = {"index": torch.from_numpy(b["index"]), "depth": torch.from_numpy(depth),
               "offsets": torch.from_numpy(b["offsets"]), "boxes": torch.from_numpy(b["boxes"]),
               "refs": torch.from_numpy(b["refs"]), "aug": torch.from_numpy(aug),
               "joints": torch.from_numpy(b["joints"]), "target": torch.from_numpy(target)}
        if self.voxelize == "cpu":
            out.update(self._voxels(b, aug))
        elif self.voxelize == "compact":
            out.update(self._occupied(b, aug))
        return out

    def _worker_threads(self):
        if self.threads is None and get_worker_info() is not None:
            return 1  # the loader's worker processes already share the cores
        return self.threads

    def _occupied(self, b: dict, aug: np.ndarray) -> dict:
        """``{"occupied": ...}`` (flat int32 indices into the batch's grids), and ``"near_tiles"`` when asked for."""
        from fastv2c.voxel import near_tile_counts_compact, occupied_indices
        threads = self._worker_threads()
        indices, offsets = occupied_indices(b["depth"], b["boxes"], b["offsets"], b["refs"], aug, grid=self.grid,
                                            intrinsics=self.store.intrinsics, backend="cpp", threads=threads)
        frame = np.repeat(np.arange(offsets.size - 1, dtype=np.int64), np.diff(offsets))
        out = {"occupied": torch.from_numpy((frame * self.grid.voxels + indices).astype(np.int32))}
        if self.near_tiles is not None:
            out["near_tiles"] = torch.from_numpy(near_tile_counts_compact(
                indices, offsets, self.grid.grid, self.near_tiles, backend="cpp", threads=threads))
        if self.front_tiles is not None:  # the front's t-sided tiles: 2t stem outputs, the stem's reach and two convs'
            out["near_front_tiles"] = torch.from_numpy(near_tile_counts_compact(
                indices, offsets, self.grid.grid, 2 * self.front_tiles, reach=3, backend="cpp", threads=threads))
        return out

    def _voxels(self, b: dict, aug: np.ndarray) -> dict:
        """``{"voxels": ...}``, and ``"near_tiles"`` when asked for."""
        from fastv2c.voxel import near_tile_counts, voxelize_depth
        threads = self._worker_threads()
        # uint8 then one cast: 3-4x faster here than filling float32 grids natively, same 0/1 values.
        grids = voxelize_depth(b["depth"], b["boxes"], b["offsets"], b["refs"], aug, grid=self.grid,
                               intrinsics=self.store.intrinsics, dtype=np.uint8, backend="cpp", threads=threads)
        t = torch.from_numpy(grids)
        out = {"voxels": t if t.dtype == self.dtype else t.to(self.dtype)}
        if self.near_tiles is not None:
            out["near_tiles"] = torch.from_numpy(near_tile_counts(grids, self.near_tiles, backend="cpp", threads=threads))
        if self.front_tiles is not None:
            out["near_front_tiles"] = torch.from_numpy(near_tile_counts(grids, 2 * self.front_tiles, reach=3,
                                                                        backend="cpp", threads=threads))
        return out

    def __iter__(self):
        info = get_worker_info()
        wid, nw = (0, 1) if info is None else (info.id, info.num_workers)
        mine = self.shard()
        b = self.batch_size
        # Worker w makes batches start + w, start + w + nw, ...; the DataLoader takes them round-robin.
        for k in range(self.start_batch + wid, len(self), nw):
            yield self.make_batch(mine[k * b:(k + 1) * b])


def _checked_counts(near_tiles, front_tiles, grid: VoxelGrid, voxelize: str) -> tuple[int | None, int | None]:
    """``(near_tiles, front_tiles)`` checked: tile sides that divide the grid's, counted by a worker that voxelizes."""
    if near_tiles is not None:
        near_tiles = check.check_tile(near_tiles, grid.grid, "near_tiles")
    if front_tiles is not None:
        quarter = grid.grid // 4
        if isinstance(front_tiles, bool) or not isinstance(front_tiles, (int, np.integer)) or front_tiles < 1 \
                or quarter % front_tiles:
            raise ValueError(f"front_tiles must be a positive divisor of G / 4 = {quarter}, got {front_tiles!r}")
        front_tiles = int(front_tiles)
    for name, value in (("near_tiles", near_tiles), ("front_tiles", front_tiles)):
        if value is not None and voxelize == "none":
            raise ValueError(f"{name} counts the worker's grids: it needs voxelize='cpu' or 'compact'")
    return near_tiles, front_tiles


def make_loader(batches: StoreBatches, num_workers: int = 0, pin_memory: bool = False, **kwargs) -> DataLoader:
    """A DataLoader over ``batches`` (``batch_size=None``): worker w makes every num_workers-th batch.

    The output order is identical to ``num_workers=0``. Workers are not persistent, so
    :meth:`StoreBatches.set_epoch` / ``set_start_batch`` before each ``iter(loader)`` take effect.
    Each worker ends with the process that made the loader, even on a ``kill -9``
    (:func:`fastv2c.workers.end_with_parent`), and ignores Ctrl-C, which the parent handles
    (a ``worker_init_fn`` given here runs after that).
    """
    if not isinstance(batches, StoreBatches):
        raise TypeError(f"make_loader needs a StoreBatches, got {type(batches).__name__}")
    if isinstance(num_workers, bool) or not isinstance(num_workers, (int, np.integer)) or num_workers < 0:
        raise ValueError(f"num_workers must be a non-negative integer, got {num_workers!r}")
    if num_workers:
        kwargs.setdefault("prefetch_factor", 2)
        kwargs["worker_init_fn"] = functools.partial(_init_worker, os.getpid(), kwargs.get("worker_init_fn"))
    return DataLoader(batches, batch_size=None, num_workers=int(num_workers), pin_memory=bool(pin_memory),
                      persistent_workers=False, **kwargs)


def _init_worker(parent_pid: int, then, worker_id: int) -> None:
    """A loader worker's start: die with ``parent_pid``, leave Ctrl-C to it, then the caller's own init.

    Without the first a ``kill -9`` of ``train`` left its workers running on for seconds (torch's
    own check of the parent runs only between batches); without the second a Ctrl-C in the terminal
    also reached the workers, which quit mid-epoch while the parent was stopping cleanly.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    end_with_parent(parent_pid)
    if then is not None:
        then(worker_id)
