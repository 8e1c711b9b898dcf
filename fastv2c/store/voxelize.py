"""``fastv2c voxelize STORE OUT``: a store's occupancy grids on disk, compact or dense.

``--format compact`` (default) writes, per frame, the sorted int32 linear voxel indices
``(iz*G + iy)*G + ix`` (:func:`fastv2c.voxel.occupied_indices`), ragged: ``indices.npy`` (K,)
int32 and ``offsets.npy`` (N+1,) int64. ``--format dense`` writes ``voxels.npy``, a
memory-mappable uint8 ``(N, 1, G, G, G)`` array (G**3 bytes a frame: 681 KB at G = 88).
Both also write ``aug.npy`` (N, 5), the augmentation rows used (identity without ``--augment``),
and ``manifest.json`` last.

Built in ``OUT.partial`` chunk by chunk (each chunk's result committed atomically), so a killed
run resumes where it stopped, and renamed to ``OUT`` at the end; the result is byte-identical to
an uninterrupted run. A run holds an exclusive lock on ``OUT`` throughout, so two never share it.
``--overwrite`` replaces an earlier output only once the new one is complete.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from fastv2c.spec import MARGIN, GRID, PAPER_AUGMENTATION, VoxelGrid, augmentation_params
from fastv2c.files import NpyWriter, reserve, save_npy
from fastv2c.jobs import ArgumentRefused, ResumableJob, chunk_folder
from fastv2c.store.frame_store import FrameStore, write_json_atomic

FORMAT = "fastv2c-voxels"
VERSION = 1
FORMATS = ("compact", "dense")


def _spec(store: FrameStore, fmt: str, grid: VoxelGrid, augment: bool, seed: int, epoch: int, chunk: int) -> dict:
    return {"format": FORMAT, "version": VERSION, "kind": fmt, "store": str(Path(store.path).resolve()),
            "store_created": store.manifest.get("created"), "ref_source": store.ref_source, "frames": len(store),
            "grid": asdict(grid), "augment": asdict(PAPER_AUGMENTATION) if augment else None,
            "seed": int(seed), "epoch": int(epoch), "chunk": int(chunk)}


def voxelize_store(store, out, *, fmt: str = "compact", grid: VoxelGrid | None = None, augment: bool = False,
                   seed: int = 0, epoch: int = 0, refs: str = "com", chunk: int = 512, threads: int | None = None,
                   overwrite: bool = False, max_chunks: int | None = None, progress: bool = True):
    """Write the grids of every frame of ``store`` to ``out``; returns ``out`` (``None`` if stopped early).

    ``grid`` defaults to G = 88, margin 4 with the store's cube; ``augment`` uses the paper's ranges
    with :func:`fastv2c.spec.augmentation_params` of ``(seed, epoch, frame index)``;
    ``max_chunks`` stops after that many chunks (a rerun resumes).

    The run holds an exclusive lock on ``out`` (:func:`fastv2c.files.folder_lock`; a second run into
    it raises :class:`fastv2c.files.FolderLocked` naming the holder) and a shared one on the store.
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    job = ResumableJob(out, what="voxelize", noun="voxel output", overwrite=overwrite, is_output=_is_voxel_output,
                       marker=f"manifest.json of {FORMAT!r}", replaces_empty=True, finished_record="manifest.json",
                       write_settings=write_json_atomic)
    with job:
        return _voxelize_locked(job, store, fmt=fmt, grid=grid, augment=augment, seed=seed, epoch=epoch, refs=refs,
                                chunk=chunk, threads=threads, max_chunks=max_chunks, progress=progress)


def _voxelize_locked(job: ResumableJob, store, *, fmt, grid, augment, seed, epoch, refs, chunk, threads, max_chunks,
                     progress):
    """:func:`voxelize_store` once ``out``'s lock is held: the job's steps in order."""
    if not isinstance(store, FrameStore):
        store = FrameStore.open(store, refs=refs)
    grid = grid or VoxelGrid(cube_mm=store.cube_mm, grid=GRID, margin=MARGIN)
    _check_refs(store)
    spec = job.start(_spec(store, fmt, grid, augment, seed, epoch, chunk))
    if job.finished:  # killed between the manifest and the rename
        return job.finish()
    n = len(store)
    aug = augmentation_params(seed, epoch, np.arange(n), PAPER_AUGMENTATION if augment else None)
    dense = _open_dense(job.folder, n, grid.grid) if fmt == "dense" else None
    starts = list(range(0, n, chunk))
    if not _voxelize_chunks(job, store, starts, chunk, aug, dense, grid, threads, max_chunks, progress, fmt):
        return None
    total = 0
    if dense is None:
        total = _join_indices(job, n, len(starts))
    else:
        del dense
        (job.folder / "voxels.ready").unlink()
    save_npy(job.folder / "aug.npy", aug)
    manifest = dict(spec, created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                    occupied=total if fmt == "compact" else None)
    write_json_atomic(job.folder / "manifest.json", manifest)
    return job.finish()


def _check_refs(store: FrameStore) -> None:
    """Every frame needs a reference point of the store's source."""
    valid = store.valid()
    if not valid.all():
        raise ArgumentRefused("refs", f"{store.ref_source!r} gives {int((~valid).sum())} frame(s) of store "
                                      f"{store.path} an invalid (NaN) reference point; choose another source")


def _open_dense(folder: Path, n: int, g: int) -> np.ndarray:
    """``voxels.npy`` (N, 1, G, G, G) uint8, created with its disk space reserved, mapped for writing."""
    path, ready = folder / "voxels.npy", folder / "voxels.ready"
    if not ready.exists():  # creating the file and reserving its space is one step; the marker says it is done
        np.lib.format.open_memmap(path, mode="w+", dtype=np.uint8, shape=(n, 1, g, g, g)).flush()
        # Written through a map: space the disk lacks would be a SIGBUS mid-run, so it is taken now.
        reserve(path, path.stat().st_size)
        ready.touch()
    return np.lib.format.open_memmap(path, mode="r+")


def _voxelize_chunks(job: ResumableJob, store: FrameStore, starts: list, chunk: int, aug, dense, grid: VoxelGrid,
                     threads, max_chunks, progress: bool, fmt: str) -> bool:
    """Each chunk not done yet (at most ``max_chunks``), committed whole; False when stopped early."""
    from tqdm import tqdm

    from fastv2c.progress import bar_options

    n = len(store)
    todo = [k for k in range(len(starts)) if not job.chunk_done(f"{k:06d}")]
    stop = max_chunks is not None and max_chunks < len(todo)
    if max_chunks is not None:
        todo = todo[:max(0, int(max_chunks))]
    bar = tqdm(total=sum(min(chunk, n - starts[k]) for k in todo), desc=f"voxelize ({fmt})", unit="frame",
               **bar_options(progress))
    for k in todo:
        a, b = starts[k], min(starts[k] + chunk, n)
        with chunk_folder(job.chunk_path(f"{k:06d}")) as tmp:
            _voxelize_chunk(store, a, b, aug, dense, tmp, grid, threads)
        bar.update(b - a)
    bar.close()
    return not stop


def _voxelize_chunk(store: FrameStore, a: int, b: int, aug, dense, tmp: Path, grid: VoxelGrid, threads) -> None:
    """Frames ``a:b``: into the dense map (flushed), or their voxel indices and counts into ``tmp``."""
    from fastv2c.voxel import occupied_indices, voxelize_depth

    batch = store.gather(np.arange(a, b))
    args = (batch["depth"], batch["boxes"], batch["offsets"], batch["refs"], aug[a:b])
    if dense is not None:
        voxelize_depth(*args, out=dense[a:b], grid=grid, intrinsics=store.intrinsics, backend="cpp", threads=threads)
        dense.flush()
        return
    idx, offs = occupied_indices(*args, grid=grid, intrinsics=store.intrinsics, backend="cpp", threads=threads)
    save_npy(tmp / "indices.npy", idx)
    save_npy(tmp / "counts.npy", np.diff(offs))


def _join_indices(job: ResumableJob, n: int, chunks: int) -> int:
    """The chunks' indices joined into ``indices.npy`` and ``offsets.npy``; returns the occupied voxels."""
    counts = [np.load(job.chunk_path(f"{k:06d}") / "counts.npy") for k in range(chunks)]
    offsets = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.concatenate(counts) if counts else np.zeros(0, np.int64), out=offsets[1:])
    total = int(offsets[-1])
    with NpyWriter(job.folder / "indices.npy", np.int32, total) as indices:  # write(), in order: no map
        for k in range(chunks):
            indices.append(np.load(job.chunk_path(f"{k:06d}") / "indices.npy"))
    save_npy(job.folder / "offsets.npy", offsets)
    return total


def _is_voxel_output(path: Path) -> bool:
    """Whether ``path`` holds a complete voxel output (a ``manifest.json`` of this format)."""
    try:
        return json.loads((path / "manifest.json").read_text(encoding="utf-8")).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


class VoxelFile:
    """Read side of ``fastv2c voxelize`` output: ``grid(i)`` -> ``(1, G, G, G)`` uint8 of frame ``i``."""

    def __init__(self, path):
        self.path = Path(path)
        mpath = self.path / "manifest.json"
        if not mpath.is_file():
            raise FileNotFoundError(f"{self.path} is not a complete voxel output (no manifest.json)")
        self.manifest = json.loads(mpath.read_text(encoding="utf-8"))
        if self.manifest.get("format") != FORMAT:
            raise ValueError(f"{mpath}: not a fastv2c voxel output")
        self.kind, self.g = self.manifest["kind"], int(self.manifest["grid"]["grid"])
        self.aug = np.load(self.path / "aug.npy", mmap_mode="r")
        if self.kind == "dense":
            self.voxels = np.load(self.path / "voxels.npy", mmap_mode="r")
        else:
            self.indices = np.load(self.path / "indices.npy", mmap_mode="r")
            self.offsets = np.load(self.path / "offsets.npy", mmap_mode="r")

    def __len__(self) -> int:
        return int(self.manifest["frames"])

    def grid(self, i: int) -> np.ndarray:
        if self.kind == "dense":
            return np.asarray(self.voxels[i])
        out = np.zeros(self.g ** 3, dtype=np.uint8)
        out[self.indices[self.offsets[i]:self.offsets[i + 1]]] = 1
        return out.reshape(1, self.g, self.g, self.g)
