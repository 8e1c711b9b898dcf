"""The packed, memory-mappable frame store that ``fastv2c preprocess`` writes.

Layout: a folder of ``.npy`` files plus ``manifest.json`` (written last)::

    depth.npy     (P,)       uint16 mm when every depth is a whole millimetre, else float32
    offsets.npy   (N + 1,)   int64, crop i is depth[offsets[i]:offsets[i + 1]]
    boxes.npy     (N, 4)     int64 (left, top, right, bottom), half-open
    joints.npy    (N, J, 3)  float32 mm, camera coordinates (x right, y up, z positive), the data
                             set's J joints in its order (:mod:`fastv2c.datasets`)
    subject.npy   (N,)       int16 group: MSRA's subject 0..8, or 0 train / 1 test
    gesture.npy   (N,)       int16 sequence: index into the manifest's ``gestures`` names
    frame.npy     (N,)       int32 frame number within its sequence
    refs_<name>.npy (N, 3)   float64 mm, one file per reference source ("com", "centers", ...);
                             NaN rows mark frames a source calls invalid

The manifest's ``dataset`` names the data set (``"msra"`` when absent: stores written before other
data sets existed), whose :class:`~fastv2c.datasets.DatasetInfo` gives the joints, the groups and
the split rule. Frames are in the data set's order (group, sequence, frame number). A store is written to
``STORE.partial/`` and renamed to ``STORE`` at the end, so a folder without a manifest is never
taken for a complete store. Opening maps the files read-only: reading a frame copies nothing.

The manifest's ``checksums`` maps each array file to ``"sha256:<hex>"`` (stores written before
checksums existed have none); ``FrameStore.open(path, verify=True)`` (what ``train``, ``evaluate``
and ``localize`` do unless told not to) and ``fastv2c check STORE`` compare them, and a store
without them is unverifiable, never taken as good. Jobs that write a store hold an exclusive
:func:`fastv2c.files.folder_lock` on it, and an open :class:`FrameStore` a shared one, so
``preprocess --overwrite`` cannot delete a store in use.
"""

from __future__ import annotations

import hashlib
import json
import mmap
import re
from pathlib import Path

import numpy as np

from fastv2c import files
from fastv2c.crops import CropBatch
from fastv2c.files import file_checksum, file_lock, folder_lock, lock_file_for, save_npy_atomic
from fastv2c.datasets import GESTURES, SUBJECTS, DatasetInfo, dataset_of, geometry_of
from fastv2c.errors import Hint, with_hints

FORMAT = "fastv2c-store"
VERSION = 1
MANIFEST = "manifest.json"
ARRAYS = ("depth", "offsets", "boxes", "joints", "subject", "gesture", "frame")
_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
#: What rebuilds a damaged or unverifiable store, named in those errors.
REBUILD = Hint(job="preprocess", overwrite=True)
#: How long ``save_refs`` waits for another ``save_refs`` on the same store (they take milliseconds).
MANIFEST_LOCK_WAIT_S = 120.0


def partial_path(path) -> Path:
    """Where a store is built before its final rename."""
    path = Path(path)
    return path.with_name(path.name + ".partial")


def write_json_atomic(path: Path, obj) -> None:
    """A store's JSON files (indent 1, sorted keys), atomically."""
    files.write_json_atomic(path, obj, indent=1)


def refs_file(name: str) -> str:
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ValueError(f"reference source name must be 1-64 characters of letters, digits, '_', '-', '.', "
                         f"starting with a letter or digit; got {name!r}")
    return f"refs_{name}.npy"


def read_manifest(path) -> dict:
    """The manifest of the complete store at ``path``, checked for format and version.

    FileNotFoundError for a missing or unfinished store (naming ``STORE.partial`` when one exists),
    ValueError for a manifest that is not JSON, not a store's or of another format version.
    """
    path = Path(path)
    manifest_path = path / MANIFEST
    if not manifest_path.is_file():
        hint, rerun = "", Hint(job="preprocess")
        if partial_path(path).exists():
            hint = f"; {partial_path(path)} is an unfinished run: rerun {rerun} to finish it"
        if files.replaced_path(path).exists():
            hint += f"; {files.replaced_path(path)} holds the store an interrupted rebuild was replacing"
        if path.is_dir():
            raise with_hints(FileNotFoundError(f"{path} is not a complete store: no {MANIFEST}{hint}"), rerun)
        if path.exists():
            raise NotADirectoryError(f"{path} is a file, not a store (a store is a folder that `preprocess` writes)")
        raise with_hints(FileNotFoundError(f"store {path} not found{hint}"), rerun)
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise ValueError(f"{manifest_path}: not valid JSON: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise ValueError(f"{manifest_path}: not a fastv2c store (format "
                         f"{manifest.get('format') if isinstance(manifest, dict) else None!r})")
    if manifest.get("version") != VERSION:
        rerun = Hint(job="preprocess")
        raise with_hints(ValueError(f"{manifest_path}: store format version {manifest.get('version')!r}, this "
                                    f"fastv2c reads version {VERSION}; rerun {rerun}"), rerun)
    return manifest


def store_files(manifest: dict) -> list[str]:
    """Every array file the manifest lists: the fixed arrays, then each reference source's file (sorted)."""
    refs = sorted({str(source["file"]) for source in manifest.get("ref_sources", {}).values()})
    return [f"{name}.npy" for name in ARRAYS] + refs


def record_checksums(path) -> Path:
    """Write the checksum of every array file into the manifest of the store at ``path`` (atomically).

    For the job that has just written the store and still holds its exclusive lock; returns ``path``.
    """
    path = Path(path)
    manifest = read_manifest(path)
    manifest["checksums"] = {name: file_checksum(path / name) for name in store_files(manifest)}
    write_json_atomic(path / MANIFEST, manifest)
    return path


#: verify_checksums statuses; the first two fail a check.
MISMATCH, MISSING, OK, UNRECORDED = "MISMATCH", "MISSING", "OK", "UNRECORDED"


def verify_checksums(path, manifest: dict, names=None) -> list[tuple[str, str, str]]:
    """``(file, status, detail)`` for each array file of the store at ``path``, in :func:`store_files` order
    (or ``names``' order: only those files).

    Status ``OK``; ``MISMATCH`` (detail: recorded vs actual checksum); ``MISSING`` (the file is gone);
    ``UNRECORDED`` (the manifest holds no checksum for it: a store written before checksums existed,
    or one whose ``checksums`` were removed). Reads every file once, start to end.
    """
    path = Path(path)
    recorded = manifest.get("checksums")
    recorded = recorded if isinstance(recorded, dict) else {}
    results = []
    for name in (store_files(manifest) if names is None else names):
        want = recorded.get(name)
        if not (path / name).is_file():
            results.append((name, MISSING, "the manifest lists it but the file is gone"))
        elif not isinstance(want, str) or not want.startswith(f"{files.CHECKSUM_ALGORITHM}:"):
            results.append((name, UNRECORDED, "no checksum recorded"))
        else:
            have = file_checksum(path / name)
            results.append((name, OK, want) if have == want else
                           (name, MISMATCH, f"manifest {want}, file {have}"))
    return results


class StoreDamaged(ValueError):
    """A store's array file differs from the checksum its manifest records (or is gone)."""


class StoreUnverifiable(ValueError):
    """A store's manifest records no checksum for an array file that was to be verified."""


def store_identity(manifest: dict, refs: str = "com") -> str | None:
    """``"sha256:<hex>"`` naming the data a reader of ``refs`` sees: a digest of the recorded checksums
    of the fixed arrays and of that reference source's file (``None`` when one is not recorded).

    Two stores of the same size but other frames or labels differ in it; adding another reference
    source (``save_refs``) leaves it as it was, and so does moving or copying the store.
    """
    recorded = manifest.get("checksums")
    names = reader_files(manifest, refs)
    if not isinstance(recorded, dict) or not all(isinstance(recorded.get(n), str) for n in names):
        return None
    text = json.dumps({name: recorded[name] for name in names}, sort_keys=True)
    return f"{files.CHECKSUM_ALGORITHM}:{hashlib.sha256(text.encode('utf-8')).hexdigest()}"


def reader_files(manifest: dict, refs: str = "com") -> list[str]:
    """The array files a store opened with reference source ``refs`` reads: the fixed arrays and its refs file."""
    source = manifest.get("ref_sources", {}).get(refs)
    refs_name = [str(source["file"])] if isinstance(source, dict) and "file" in source else []
    return [f"{name}.npy" for name in ARRAYS] + refs_name


def manifest_lock_file(path) -> Path:
    """The lock that orders manifest updates of an existing store (``<parent>/.<name>.lock.manifest``)."""
    return lock_file_for(path, "manifest")


def _load(path: Path, name: str, shape: tuple, dtype) -> np.ndarray:
    file = path / f"{name}.npy" if not name.endswith(".npy") else path / name
    if not file.is_file():
        raise FileNotFoundError(f"store {path}: missing {file.name} (the manifest lists it)")
    try:
        arr = np.load(file, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:  # EOFError: a file cut to 0 bytes
        size = file.stat().st_size
        why = "empty (0 bytes)" if size == 0 else f"{size:,} bytes: {exc}"
        raise with_hints(ValueError(f"store {path}: {file.name} is unreadable or truncated ({why}); rebuild the "
                                    f"store with {REBUILD}"), REBUILD) from None
    if arr.shape != tuple(shape) or arr.dtype != np.dtype(dtype):
        raise ValueError(f"store {path}: {file.name} has shape {arr.shape} dtype {arr.dtype}, "
                         f"the manifest says {tuple(shape)} {np.dtype(dtype)}")
    return arr


def check_files(path, manifest: dict, names) -> list[tuple[str, str, str]]:
    """:func:`verify_checksums` of ``names``, raising on the first file that is not ``OK``.

    FileNotFoundError for a vanished file, :class:`StoreDamaged` for one that differs (the subject
    and gesture arrays swapped, a flipped byte, a file cut short), :class:`StoreUnverifiable` naming
    the files whose checksum the manifest does not record.
    """
    path = Path(path)
    results = verify_checksums(path, manifest, names)
    for name, status, detail in results:
        if status == MISSING:
            raise FileNotFoundError(f"store {path}: missing {name} (the manifest lists it)")
        if status == MISMATCH:
            raise with_hints(StoreDamaged(f"store {path}: {name} differs from its checksum in the manifest "
                                          f"({detail}): the file is damaged; rebuild the store with {REBUILD}"),
                             REBUILD)
    unrecorded = [name for name, status, _ in results if status == UNRECORDED]
    if unrecorded:
        raise with_hints(StoreUnverifiable(f"store {path}: the manifest records no checksum for "
                                           f"{', '.join(unrecorded)}, so it cannot be verified (a store written "
                                           "before fastv2c recorded checksums, or its checksums removed); rebuild "
                                           f"it with {REBUILD}"), REBUILD)
    return results


class FrameStore:
    """Read-only, memory-mapped view of a preprocessed store. Open with :meth:`open`.

    Attributes: ``depth`` (P,) uint16 or float32, ``offsets`` (N+1,) int64, ``boxes`` (N, 4) int64,
    ``joints`` (N, J, 3) float32, ``dataset`` (:class:`~fastv2c.datasets.DatasetInfo`), ``refs`` (N, 3) float64 (the chosen ``ref_source``),
    ``subject``/``gesture`` (N,) int16, ``frame`` (N,) int32, ``intrinsics``, ``cube_mm``, ``geometry`` (both as one
    :class:`~fastv2c.spec.Geometry`),
    ``manifest`` (dict), ``path``.

    An opened store holds a shared folder lock until :meth:`close` (or ``with``, or garbage
    collection), so no job rebuilds or deletes it meanwhile.
    """

    def __init__(self, path: Path, manifest: dict, refs: str, lock=None):
        self._lock = lock  # first: close() and __del__ paths must find it even if loading fails
        self.path = path
        self.manifest = manifest
        n, p = int(manifest["frames"]), int(manifest["pixels"])
        self.dataset: DatasetInfo = dataset_of(manifest)
        shapes = {"depth": ((p,), manifest["depth_dtype"]), "offsets": ((n + 1,), np.int64),
                  "boxes": ((n, 4), np.int64), "joints": ((n, self.dataset.joints, 3), np.float32),
                  "subject": ((n,), np.int16), "gesture": ((n,), np.int16), "frame": ((n,), np.int32)}
        for name, (shape, dtype) in shapes.items():
            setattr(self, name, _load(path, name, shape, dtype))
        if self.offsets[0] != 0 or self.offsets[-1] != p:
            raise ValueError(f"store {path}: offsets.npy must run from 0 to {p} (the pixel count), "
                             f"got {int(self.offsets[0])} .. {int(self.offsets[-1])}")
        # The camera and cube the crops were cut with (the grid side is a training run's choice).
        self.geometry = geometry_of(manifest)
        self.intrinsics, self.cube_mm = self.geometry.intrinsics, self.geometry.cube_mm
        sources = manifest["ref_sources"]
        if refs not in sources:
            raise ValueError(f"store {path} has no reference source {refs!r}; it has {sorted(sources)}")
        self.ref_source = refs
        self.refs = _load(path, sources[refs]["file"], (n, 3), np.float64)
        # The depth map's mmap and where the array starts in it, for per-frame WILLNEED hints.
        self._mm = getattr(self.depth, "_mmap", None)
        if self._mm is not None and not hasattr(self._mm, "madvise"):
            self._mm = None
        self._base = int(getattr(self.depth, "offset", 0)) % mmap.ALLOCATIONGRANULARITY

    def _prefetch(self, starts, ends) -> None:
        """Ask the kernel for exactly these frames' pages in one go (no copy).

        Without it a cold page fault reads around the fault by the device's readahead window
        (8 MB on some disks) and a random frame costs milliseconds instead of one small read.
        """
        if self._mm is None:
            return
        size = self.depth.itemsize
        for a, b in zip(np.asarray(starts).tolist(), np.asarray(ends).tolist()):
            if b > a:
                lo = self._base + a * size
                lo -= lo % mmap.PAGESIZE
                self._mm.madvise(mmap.MADV_WILLNEED, lo, self._base + b * size - lo)

    @classmethod
    def open(cls, path, refs: str = "com", *, verify: bool = False, lock: bool = True) -> "FrameStore":
        """Open a complete store; FileNotFoundError/ValueError say what is missing or wrong.

        ``lock`` (default): hold a shared lock on the store while this object lives
        (:class:`fastv2c.files.FolderLocked` when a job is rewriting it). ``verify``: first compare
        every array file this object reads (the fixed arrays and the ``refs`` source's file) with its
        checksum in the manifest (reads them whole: about 1 s a GB): :class:`StoreDamaged` naming the
        file that differs, :class:`StoreUnverifiable` when the manifest records no checksum for one.
        """
        path = Path(path)
        read_manifest(path)  # a missing store is named before any lock file is made beside it
        held = folder_lock(path, shared=True, what="read the store") if lock else None
        try:
            manifest = read_manifest(path)  # read again under the lock
            if verify:  # before the arrays are mapped: a file cut to 0 bytes is named as damaged
                check_files(path, manifest, reader_files(manifest, refs))
            return cls(path, manifest, refs, lock=held)
        except BaseException:
            if held is not None:
                held.release()
            raise

    def verify(self) -> list[tuple[str, str, str]]:
        """Check every array file of the store (every reference source's too) against the manifest's
        checksums; returns :func:`verify_checksums`' rows, or raises as :func:`check_files` does."""
        return check_files(self.path, self.manifest, store_files(self.manifest))

    @property
    def identity(self) -> str | None:
        """:func:`store_identity` of this store and its reference source (``None`` without checksums)."""
        return store_identity(self.manifest, self.ref_source)

    def close(self) -> None:
        """Let go of the shared lock (idempotent). The arrays stay readable, but a job may now rebuild the store."""
        if self._lock is not None:
            self._lock.release()

    def __enter__(self) -> FrameStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # Pickled (e.g. into DataLoader workers) as a path, re-mapped on the other side without a lock of
    # its own: the process that opened the store holds it for them.
    def __getstate__(self):
        return {"path": str(self.path), "refs": self.ref_source}

    def __setstate__(self, state):
        other = FrameStore.open(state["path"], refs=state["refs"], lock=False)
        self.__dict__.update(other.__dict__)

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def __repr__(self) -> str:
        return (f"FrameStore({str(self.path)!r}, frames={len(self)}, depth={self.depth.dtype}, "
                f"refs={self.ref_source!r})")

    @property
    def ref_sources(self) -> list[str]:
        return sorted(self.manifest["ref_sources"])

    def crop(self, i: int) -> np.ndarray:
        """Frame ``i``'s depth crop, ``(bottom - top, right - left)``: a read-only view, no copy."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame index {i} out of range for a store of {n} frames")
        i = int(i) % n
        left, top, right, bottom = self.boxes[i]
        a, b = int(self.offsets[i]), int(self.offsets[i + 1])
        self._prefetch((a,), (b,))
        return self.depth[a:b].reshape(bottom - top, right - left)

    def check_indices(self, indices) -> np.ndarray:
        idx = np.asarray(indices)
        if idx.ndim != 1 or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
            raise TypeError(f"indices must be a 1-D integer array, got shape {idx.shape} dtype {idx.dtype}")
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"indices must lie in [0, {len(self)}), got {int(idx.min())} .. {int(idx.max())}")
        return idx

    def gather(self, indices) -> dict:
        """A ragged batch of frames ``indices`` (copied out of the map, in the given order).

        Returns numpy arrays: ``index`` (B,) int64, ``depth`` (P_b,) store dtype (crops concatenated),
        ``offsets`` (B + 1,) int64, ``boxes`` (B, 4) int64, ``refs`` (B, 3) float64, ``joints``
        (B, J, 3) float32.
        """
        idx = self.check_indices(indices)
        starts, ends = self.offsets[idx], self.offsets[idx + 1]
        offsets = np.zeros(idx.size + 1, dtype=np.int64)
        np.cumsum(ends - starts, out=offsets[1:])
        depth = np.empty(int(offsets[-1]), dtype=self.depth.dtype)
        self._prefetch(starts, ends)
        for k in range(idx.size):  # one memcpy per frame, never per pixel
            depth[offsets[k]:offsets[k + 1]] = self.depth[starts[k]:ends[k]]
        return {"index": idx, "depth": depth, "offsets": offsets, "boxes": np.array(self.boxes[idx]),
                "refs": np.array(self.refs[idx]), "joints": np.array(self.joints[idx])}

    def crops(self, indices) -> CropBatch:
        """Frames ``indices`` as one :class:`fastv2c.CropBatch` (copied out of the map, in the given order),
        of the store's camera, this reference source's points in its ``refs``; checked once, here."""
        b = self.gather(indices)
        return CropBatch(b["depth"], b["boxes"], b["offsets"], self.intrinsics, refs=b["refs"])

    def split(self, test_subject: int) -> tuple[np.ndarray, np.ndarray]:
        """``(train_indices, test_indices)`` int64, each in store order, holding out group ``test_subject``.

        MSRA: leave one subject out. NYU, ICVL, HANDS2017: the data set's fixed split, so the held-out
        group must be 1 (its test or held-out part); ValueError otherwise.
        """
        return splits(self, test_subject=test_subject)

    def valid(self) -> np.ndarray:
        """(N,) bool: frames whose reference point (of this source) is not NaN ('invalid')."""
        return np.all(np.isfinite(self.refs), axis=1)

    def save_refs(self, name: str, refs, note: str = "") -> None:
        """Store an alternative reference-point array (e.g. LocalizationNet refs of one fold).

        ``refs`` (N, 3) float64 mm, NaN rows allowed (invalid frames). Written atomically (temp +
        rename), the manifest updated last with the file's checksum, so a reader sees the old or
        the new state, never half. Concurrent ``save_refs`` on one store, from any processes, take
        turns on the store's manifest lock (waiting up to :data:`MANIFEST_LOCK_WAIT_S`) and each
        re-reads the manifest inside it, so none loses another's source; readers are not blocked.
        FolderLocked when a job such as ``preprocess`` holds the store exclusively.
        """
        file = refs_file(name)
        arr = np.asarray(refs, dtype=np.float64)
        if arr.shape != (len(self), 3):
            raise ValueError(f"refs must have shape ({len(self)}, 3), got {arr.shape}")
        rows_nan = np.isnan(arr).any(axis=1)
        if np.any(np.isnan(arr[rows_nan]).sum(axis=1) != 3) or np.any(np.isinf(arr)):
            raise ValueError("refs must be finite (a frame may be all NaN to mark it invalid)")
        what = f"add reference points {name!r}"
        # A shared hold keeps preprocess --overwrite off the store; an open store already has one.
        reading = None if self._lock is not None and self._lock.held else \
            folder_lock(self.path, shared=True, what=what)
        try:
            with file_lock(manifest_lock_file(self.path), what=what, folder=self.path, wait=MANIFEST_LOCK_WAIT_S):
                self.manifest = self._add_ref_source(name, file, arr, note, int(rows_nan.sum()))
        finally:
            if reading is not None:
                reading.release()

    def _add_ref_source(self, name: str, file: str, arr: np.ndarray, note: str, invalid: int) -> dict:
        """Under the manifest lock: write the refs file, then the manifest re-read from disk plus this source."""
        save_npy_atomic(self.path / file, arr)
        manifest = read_manifest(self.path)  # not self.manifest: another job may have added a source since
        manifest["ref_sources"][name] = {"file": file, "note": str(note), "invalid": invalid}
        checksums = manifest.get("checksums")
        manifest["checksums"] = dict(checksums) if isinstance(checksums, dict) else {}
        manifest["checksums"][file] = file_checksum(self.path / file)
        write_json_atomic(self.path / MANIFEST, manifest)
        return manifest


def splits(store_or_n_subjects, test_subject: int | None = None, valid_only: bool = False):
    """Train/test splits by group.

    Given a :class:`FrameStore`: ``(train_indices, test_indices)`` int64 arrays for ``test_subject``
    (``valid_only`` drops frames whose reference point is NaN); the data set's split rule says which
    groups may be held out (every subject of MSRA; only group 1 of a fixed or hold-out split). Given a
    number of subjects: ``(train_subjects, [test_subject])``. With ``test_subject=None``: the list of
    all folds.
    """
    if isinstance(store_or_n_subjects, (int, np.integer)) and not isinstance(store_or_n_subjects, bool):
        n = int(store_or_n_subjects)
        if n < 2:
            raise ValueError(f"leave-one-subject-out needs at least 2 subjects, got {n}")
        subjects = np.arange(n)
        keep = None
        folds = tuple(range(n))
    elif isinstance(store_or_n_subjects, FrameStore):
        subjects = np.asarray(store_or_n_subjects.subject)
        keep = store_or_n_subjects.valid() if valid_only else None
        folds = store_or_n_subjects.dataset.test_groups
        if test_subject is not None and not isinstance(test_subject, bool) and isinstance(test_subject, (int, np.integer)):
            store_or_n_subjects.dataset.check_test_group(test_subject)
        n = len(store_or_n_subjects.dataset.groups)
    else:
        raise TypeError(f"splits takes a FrameStore or a number of subjects, got {type(store_or_n_subjects).__name__}")
    if test_subject is None:
        return [splits(store_or_n_subjects, k, valid_only) for k in folds]
    if isinstance(test_subject, bool) or not isinstance(test_subject, (int, np.integer)) or not 0 <= test_subject < n:
        raise ValueError(f"test_subject must be an integer in [0, {n}), got {test_subject!r}")
    is_test = subjects == test_subject
    if keep is None:
        keep = np.ones(subjects.shape, dtype=bool)
    return np.flatnonzero(~is_test & keep).astype(np.int64), np.flatnonzero(is_test & keep).astype(np.int64)


__all__ = ["FrameStore", "splits", "partial_path", "read_manifest", "record_checksums", "verify_checksums",
           "check_files", "reader_files", "store_identity", "StoreDamaged", "StoreUnverifiable",
           "GESTURES", "SUBJECTS", "FORMAT", "VERSION"]
