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
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from fastv2c.spec import MARGIN, GRID, PAPER_AUGMENTATION, VoxelGrid, augmentation_params
from fastv2c.files import NpyWriter, check_writable, folder_lock, replace_folder, reserve, save_npy
from fastv2c.store.frame_store import FrameStore, partial_path, write_json_atomic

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
    with folder_lock(out, what="voxelize"):
        return _voxelize_locked(store, out, fmt=fmt, grid=grid, augment=augment, seed=seed, epoch=epoch, refs=refs,
                                chunk=chunk, threads=threads, overwrite=overwrite, max_chunks=max_chunks,
                                progress=progress)


def _voxelize_locked(store, out, *, fmt, grid, augment, seed, epoch, refs, chunk, threads, overwrite, max_chunks,
                     progress):
    """:func:`voxelize_store` once ``out``'s lock is held."""
    from tqdm import tqdm

    from fastv2c.progress import bar_options
    from fastv2c.voxel import occupied_indices, voxelize_depth

    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {FORMATS}, got {fmt!r}")
    if isinstance(chunk, bool) or not isinstance(chunk, int) or chunk < 1:
        raise ValueError(f"chunk must be a positive integer, got {chunk!r}")
    if not isinstance(store, FrameStore):
        store = FrameStore.open(store, refs=refs)
    grid = grid or VoxelGrid(cube_mm=store.cube_mm, grid=GRID, margin=MARGIN)
    out = Path(out)
    _check_out(out, overwrite)  # an old output stays until the new one is complete (replace_folder)
    check_writable(out.parent)
    n = len(store)
    valid = store.valid()
    if not valid.all():
        raise ValueError(f"store {store.path}: {int((~valid).sum())} frame(s) have an invalid (NaN) "
                         f"{store.ref_source!r} reference point; choose another --refs source")
    partial = partial_path(out)
    spec = json.loads(json.dumps(_spec(store, fmt, grid, augment, seed, epoch, chunk)))  # as JSON gives it back
    job_path = partial / "job.json"
    if job_path.is_file():
        if json.loads(job_path.read_text(encoding="utf-8")) != spec:
            raise ValueError(f"{partial} holds an unfinished run with different settings; delete it or rerun "
                             "with the same arguments")
    else:
        partial.mkdir(parents=True, exist_ok=True)
        write_json_atomic(job_path, spec)
    chunks = partial / "chunks"
    chunks.mkdir(exist_ok=True)
    aug = augmentation_params(seed, epoch, np.arange(n), PAPER_AUGMENTATION if augment else None)
    g = grid.grid
    dense = None
    if fmt == "dense":
        ready = partial / "voxels.ready"
        if not ready.exists():  # creating the file and reserving its space is one step; the marker says it is done
            np.lib.format.open_memmap(partial / "voxels.npy", mode="w+", dtype=np.uint8, shape=(n, 1, g, g, g)).flush()
            # Written through a map: space the disk lacks would be a SIGBUS mid-run, so it is taken now.
            reserve(partial / "voxels.npy", (partial / "voxels.npy").stat().st_size)
            ready.touch()
        dense = np.lib.format.open_memmap(partial / "voxels.npy", mode="r+")
    starts = list(range(0, n, chunk))
    todo = [k for k, _ in enumerate(starts) if not (chunks / f"{k:06d}").exists()]
    stop = max_chunks is not None and max_chunks < len(todo)
    if max_chunks is not None:
        todo = todo[:max(0, int(max_chunks))]
    bar = tqdm(total=sum(min(chunk, n - starts[k]) for k in todo), desc=f"voxelize ({fmt})", unit="frame",
               **bar_options(progress))
    for k in todo:
        a, b = starts[k], min(starts[k] + chunk, n)
        batch = store.gather(np.arange(a, b))
        args = (batch["depth"], batch["boxes"], batch["offsets"], batch["refs"], aug[a:b])
        final, tmp = chunks / f"{k:06d}", chunks / f"{k:06d}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        if dense is not None:
            voxelize_depth(*args, out=dense[a:b], grid=grid, intrinsics=store.intrinsics, backend="cpp", threads=threads)
            dense.flush()
        else:
            idx, offs = occupied_indices(*args, grid=grid, intrinsics=store.intrinsics, backend="cpp", threads=threads)
            save_npy(tmp / "indices.npy", idx)
            save_npy(tmp / "counts.npy", np.diff(offs))
        os.rename(tmp, final)
        bar.update(b - a)
    bar.close()
    if stop:
        return None
    total = 0
    if dense is None:
        counts = [np.load(chunks / f"{k:06d}" / "counts.npy") for k in range(len(starts))]
        offsets = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.concatenate(counts) if counts else np.zeros(0, np.int64), out=offsets[1:])
        total = int(offsets[-1])
        with NpyWriter(partial / "indices.npy", np.int32, total) as indices:  # write(), in order: no map
            for k in range(len(starts)):
                indices.append(np.load(chunks / f"{k:06d}" / "indices.npy"))
        save_npy(partial / "offsets.npy", offsets)
    else:
        del dense
        (partial / "voxels.ready").unlink()
    save_npy(partial / "aug.npy", aug)
    manifest = dict(spec, created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), occupied=total if fmt == "compact" else None)
    shutil.rmtree(chunks)
    write_json_atomic(partial / "manifest.json", manifest)
    job_path.unlink()
    return replace_folder(partial, out)


def _check_out(out: Path, overwrite: bool) -> None:
    """FileExistsError unless ``out`` is free, or ``overwrite`` and it is a voxel output (or an empty folder)."""
    if not os.path.lexists(out):
        return
    if not overwrite:
        raise FileExistsError(f"{out} already exists; pass --overwrite to replace it")
    try:
        is_output = json.loads((out / "manifest.json").read_text(encoding="utf-8")).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        is_output = False
    if not (is_output or (out.is_dir() and not any(out.iterdir()))):
        raise FileExistsError(f"{out} exists and is not a voxel output (no manifest.json of {FORMAT!r}); "
                              "overwrite replaces only those: remove it or pick another OUT path")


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
