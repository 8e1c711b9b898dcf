"""One type for a batch of depth crops: :class:`CropBatch`, N hand crops of one camera as one flat array.

A ragged batch in the packed form of PyTorch3D's ``Pointclouds``: the crops row-major and
concatenated in one ``(P,)`` depth array, their ``(N, 4)`` boxes in the image and ``(N + 1,)``
offsets (crop ``i`` is ``depth[offsets[i]:offsets[i + 1]]``), and the camera. It is checked once,
when it is built (:func:`fastv2c.checks.check_crops`: dtype, shapes, boxes inside the image,
offsets from 0 to P that match the boxes); the voxelizers, the reference points, the estimators
and the store take it as it is, without checking it again. Depth *values* are read, and checked,
by each back end as it reads them (see :mod:`fastv2c.checks`).

Built from::

    CropBatch(depth, boxes, offsets, intrinsics)          # the arrays fastv2c.voxel has always taken
    CropBatch.from_crops([crop0, crop1], boxes, intrinsics)  # a list of 2-D crops
    CropBatch(*fastv2c.voxel.segment_hands(images), intrinsics)   # segmented full images
    store.crops(indices)                                  # a slice of a FrameStore

``len(batch)``, ``batch[i]`` (one :class:`Crop`), ``batch[a:b]`` or ``batch[index_array]`` (a
sub-batch), ``batch.to(device)`` (depth as a torch tensor, for the Warp back end) and
``batch.padded()`` (a dense ``(N, Hmax, Wmax)`` array and its mask).
"""

from __future__ import annotations

import operator
from typing import NamedTuple

import numpy as np

from fastv2c import checks as check
from fastv2c.spec import MSRA_INTRINSICS, Intrinsics

__all__ = ["Crop", "CropBatch", "bind_crops"]


class Crop(NamedTuple):
    """One crop of a :class:`CropBatch`: ``depth`` ``(bottom - top, right - left)`` (a view) and its
    ``box`` ``(left, top, right, bottom)``; unpacks as ``crop, box = batch[i]``."""

    depth: object
    box: np.ndarray


def _is_tensor(value) -> bool:
    """A torch tensor, recognised without importing torch (``import fastv2c`` stays torch-free)."""
    return type(value).__module__.startswith("torch") and hasattr(value, "detach") and hasattr(value, "device")


def _frozen(arr: np.ndarray) -> np.ndarray:
    """A read-only copy: a batch's boxes and offsets cannot change under it after the check."""
    arr = np.array(arr, copy=True)
    arr.flags.writeable = False
    return arr


def _check_tensor_crops(depth, boxes, offsets, intrinsics: Intrinsics):
    """:func:`fastv2c.checks.check_crops` for a torch ``depth`` tensor: its metadata only (no copy, no
    sync), the boxes and offsets as host arrays, all tensors on its device."""
    import torch

    check.check_tensor("depth", depth, dtypes=(torch.float32, torch.uint16))
    if depth.dim() != 1:
        raise ValueError(f"depth must be the flat concatenation of the crops (1-D), got shape {tuple(depth.shape)}; "
                         "use voxelize_depth_padded for an (N, H, W) batch")
    for name, value in (("boxes", boxes), ("offsets", offsets)):
        if _is_tensor(value) and value.device != depth.device:
            raise ValueError(f"{name} is on {value.device} but depth is on {depth.device}; put all inputs on one device")
    boxes = check.check_boxes(boxes, None, intrinsics)
    return depth, boxes, check.check_offsets(offsets, boxes, depth.numel())


def _check_refs(refs, n: int):
    """Optional ``(N, 3)`` float64 reference points that travel with the crops, a copy (NaN rows
    allowed: a store marks invalid frames so; whoever uses them checks them finite). Not part of the
    checked structure, so not read-only (torch warns on read-only arrays)."""
    if refs is None:
        return None
    if _is_tensor(refs):
        refs = refs.detach().cpu().numpy()
    return np.array(check.as_array("refs", refs, dtype=np.float64, shape=(n, 3)), copy=True)


class CropBatch:
    """N depth crops of one camera as one ragged batch, checked once when built.

    Args:
        depth: ``(P,)`` float32 or uint16 depths in mm, the crops row-major and concatenated (0 = no
            data); a NumPy array or a torch tensor (on any device; see :meth:`to`).
        boxes: ``(N, 4)`` integer ``(left, top, right, bottom)`` of each crop in the image, half-open.
        offsets: ``(N + 1,)`` integers, crop ``i`` is ``depth[offsets[i]:offsets[i + 1]]``.
        intrinsics: the camera, an :class:`~fastv2c.spec.Intrinsics` (default MSRA's).
        refs: optional ``(N, 3)`` reference points in mm that travel with the crops (a store slice
            carries its reference source's; NaN rows mark invalid frames). Functions take their
            ``refs`` argument explicitly; this is for the caller's convenience.

    Raises:
        TypeError / ValueError of :func:`fastv2c.checks.check_crops`, naming ``depth``, ``boxes`` or
        ``offsets`` and the first entry that is wrong.

    Attributes ``depth``, ``boxes`` (read-only int64), ``offsets`` (read-only int64), ``intrinsics``
    and ``refs`` (float64 or ``None``); a batch is not rebuilt or re-checked once made, and its boxes
    and offsets cannot change (copy them for ``torch.from_numpy``, which warns on read-only arrays).
    """

    __slots__ = ("depth", "boxes", "offsets", "intrinsics", "refs")

    def __init__(self, depth, boxes, offsets, intrinsics: Intrinsics = MSRA_INTRINSICS, *, refs=None):
        if _is_tensor(depth):
            depth, boxes, offsets = _check_tensor_crops(depth, boxes, offsets, intrinsics)
        else:
            depth, boxes, offsets = check.check_crops(depth, boxes, offsets, intrinsics)
        self._set(depth, _frozen(boxes), _frozen(offsets), intrinsics, _check_refs(refs, boxes.shape[0]))

    def _set(self, depth, boxes, offsets, intrinsics, refs) -> None:
        for name, value in zip(self.__slots__, (depth, boxes, offsets, intrinsics, refs)):
            object.__setattr__(self, name, value)

    @classmethod
    def _of_checked(cls, depth, boxes, offsets, intrinsics, refs) -> CropBatch:
        """A batch of parts that come from a checked batch (a slice, a move): not checked again."""
        batch = object.__new__(cls)
        batch._set(depth, boxes, offsets, intrinsics, refs)
        return batch

    def __setattr__(self, name, value):
        raise AttributeError(f"a CropBatch does not change once built (it was checked then); "
                             f"build a new one instead of setting {name!r}")

    def __reduce__(self):  # pickled (DataLoader workers, copies) as its checked parts, not checked again
        return _rebuild, (self.depth, self.boxes, self.offsets, self.intrinsics, self.refs)

    # ---- construction ------------------------------------------------------------------------

    @classmethod
    def from_crops(cls, crops, boxes, intrinsics: Intrinsics = MSRA_INTRINSICS, *, refs=None,
                   name: str = "crops") -> CropBatch:
        """A batch of a list of 2-D crops, ``crops[i]`` of shape ``(bottom - top, right - left)`` of
        ``boxes[i]``; float32 or uint16 (a mix becomes float32, exactly). ``name`` is what errors call
        the list (``"crops[2] must have shape ..."``)."""
        boxes = check.check_boxes(boxes, None, intrinsics)
        if isinstance(crops, np.ndarray) and crops.ndim != 3:
            raise ValueError(f"{name} must be a list of 2-D crops (or an (N, h, w) array), got shape {crops.shape}")
        crops = list(crops)
        if len(crops) != boxes.shape[0]:
            raise ValueError(f"got {len(crops)} crops but {boxes.shape[0]} boxes")
        flat = []
        for i, (crop, box) in enumerate(zip(crops, boxes)):
            c = check.check_depth(f"{name}[{i}]", crop)
            want = (int(box[3] - box[1]), int(box[2] - box[0]))
            if c.shape != want:
                raise ValueError(f"{name}[{i}] must have shape {want} for box {tuple(int(x) for x in box)}, "
                                 f"got {c.shape}")
            flat.append(c.reshape(-1))
        dtype = np.uint16 if flat and all(f.dtype == np.uint16 for f in flat) else np.float32
        depth = np.concatenate(flat).astype(dtype, copy=False) if flat else np.zeros(0, dtype)
        offsets = np.zeros(len(flat) + 1, np.int64)
        np.cumsum([f.size for f in flat], out=offsets[1:])
        return cls._of_checked(depth, _frozen(boxes), _frozen(offsets), intrinsics, _check_refs(refs, len(flat)))

    # ---- what it holds -----------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    @property
    def n(self) -> int:
        """The number of crops, ``len(batch)``."""
        return len(self)

    @property
    def pixels(self) -> int:
        """P, the pixels of all crops together."""
        return int(self.offsets[-1])

    @property
    def shapes(self) -> np.ndarray:
        """``(N, 2)`` int64 ``(height, width)`` of each crop."""
        return np.stack([self.boxes[:, 3] - self.boxes[:, 1], self.boxes[:, 2] - self.boxes[:, 0]], axis=1)

    @property
    def device(self):
        """The torch device of a tensor ``depth``; ``None`` for a NumPy one."""
        return self.depth.device if _is_tensor(self.depth) else None

    @property
    def dtype(self):
        """The depth's dtype (NumPy's, or torch's for a tensor)."""
        return self.depth.dtype

    def crop(self, i: int):
        """Crop ``i`` as a 2-D ``(bottom - top, right - left)`` view of ``depth``."""
        i = self._index(i)
        left, top, right, bottom = (int(x) for x in self.boxes[i])
        return self.depth[int(self.offsets[i]):int(self.offsets[i + 1])].reshape(bottom - top, right - left)

    def _index(self, i) -> int:
        n = len(self)
        if isinstance(i, (bool, np.bool_)):
            raise TypeError("a crop index must be an integer, got bool")
        try:
            i = operator.index(i)
        except TypeError:
            raise TypeError(f"a crop index must be an integer, got {type(i).__name__}") from None
        if not -n <= i < n:
            raise IndexError(f"crop index {i} out of range for a batch of {n} crops")
        return i % n

    def __getitem__(self, key):
        """``batch[i]``: one :class:`Crop`; ``batch[a:b]``: a sub-batch of views; ``batch[indices]`` (an
        integer or boolean array, a list, a stepped slice): a sub-batch, copied, in that order."""
        if isinstance(key, slice) and key.step in (None, 1):
            start, stop, _ = key.indices(len(self))
            return self._range(start, max(start, stop))
        if isinstance(key, (slice, list, tuple, np.ndarray)) or _is_tensor(key):
            return self._gather(self._indices(key))
        i = self._index(key)
        return Crop(self.crop(i), self.boxes[i])

    def __iter__(self):
        """The crops in order, each a :class:`Crop` ``(depth, box)``."""
        return (self[i] for i in range(len(self)))

    def _range(self, start: int, stop: int) -> CropBatch:
        lo, hi = int(self.offsets[start]), int(self.offsets[stop])
        offsets = self.offsets[start:stop + 1] - lo
        offsets.flags.writeable = False
        refs = None if self.refs is None else self.refs[start:stop]
        return self._of_checked(self.depth[lo:hi], self.boxes[start:stop], offsets, self.intrinsics, refs)

    def _indices(self, key) -> np.ndarray:
        if isinstance(key, slice):
            return np.arange(len(self))[key]
        idx = np.asarray(key.detach().cpu().numpy() if _is_tensor(key) else key)
        if idx.dtype == np.bool_:
            if idx.shape != (len(self),):
                raise IndexError(f"a boolean index must have shape ({len(self)},), got {idx.shape}")
            return np.flatnonzero(idx)
        if idx.ndim != 1 or not (np.issubdtype(idx.dtype, np.integer) or idx.size == 0):
            raise TypeError(f"crop indices must be a 1-D integer array, got shape {idx.shape} dtype {idx.dtype}")
        n = len(self)
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < -n or idx.max() >= n):
            raise IndexError(f"crop indices must lie in [-{n}, {n}), got {int(idx.min())} .. {int(idx.max())}")
        return idx % max(n, 1)

    def _gather(self, idx: np.ndarray) -> CropBatch:
        starts, ends = self.offsets[idx], self.offsets[idx + 1]
        offsets = np.zeros(idx.size + 1, np.int64)
        np.cumsum(ends - starts, out=offsets[1:])
        parts = [self.depth[int(a):int(b)] for a, b in zip(starts, ends)]
        if _is_tensor(self.depth):
            import torch
            depth = torch.cat(parts) if parts else self.depth[:0].clone()
        else:
            depth = np.concatenate(parts) if parts else self.depth[:0].copy()
        offsets.flags.writeable = False
        refs = None if self.refs is None else self.refs[idx]
        return self._of_checked(depth, _frozen(self.boxes[idx]), offsets, self.intrinsics, refs)

    # ---- where it lives ----------------------------------------------------------------------

    def to(self, device) -> CropBatch:
        """The batch with ``depth`` a torch tensor on ``device`` (``"cpu"`` for Warp's CPU device,
        ``"cuda"``), in its dtype; ``self`` when it is there already. ``boxes``, ``offsets`` and ``refs``
        stay NumPy arrays on the host: they are small, every back end reads them there, and errors
        name frames from them."""
        import torch

        device = torch.device(device)
        if _is_tensor(self.depth):
            if self.depth.device == device:
                return self
            depth = self.depth.to(device)
        else:
            host = self.depth if self.depth.flags.writeable else np.array(self.depth)  # torch wants writeable
            depth = torch.from_numpy(np.ascontiguousarray(host)).to(device)
        return self._of_checked(depth, self.boxes, self.offsets, self.intrinsics, self.refs)

    def numpy(self) -> CropBatch:
        """The batch with ``depth`` a NumPy array on the host (a copy from a GPU); ``self`` when it is one."""
        if not _is_tensor(self.depth):
            return self
        return self._of_checked(self.depth.detach().cpu().numpy(), self.boxes, self.offsets, self.intrinsics,
                                self.refs)

    def padded(self, fill=0):
        """``(depth (N, Hmax, Wmax), mask (N, Hmax, Wmax) bool)``: crop ``i`` in ``depth[i, :h_i, :w_i]``
        (the layout of :func:`fastv2c.voxel.voxelize_depth_padded` and the torch custom op), ``fill``
        elsewhere, ``mask`` true on the crop's pixels. Tensors on the batch's device for a tensor batch."""
        shapes = self.shapes
        h, w = (int(shapes[:, k].max()) if len(self) else 0 for k in (0, 1))
        if _is_tensor(self.depth):
            import torch
            out = torch.full((len(self), h, w), fill, dtype=self.depth.dtype, device=self.depth.device)
            mask = torch.zeros((len(self), h, w), dtype=torch.bool, device=self.depth.device)
        else:
            out = np.full((len(self), h, w), fill, dtype=self.depth.dtype)
            mask = np.zeros((len(self), h, w), dtype=bool)
        for i, (ch, cw) in enumerate(shapes.tolist()):
            out[i, :ch, :cw] = self.crop(i)
            mask[i, :ch, :cw] = True
        return out, mask

    def __repr__(self) -> str:
        where = "NumPy" if self.device is None else f"torch, {self.device}"
        dtype = str(self.dtype).replace("torch.", "")
        cam = f"{self.intrinsics.width} x {self.intrinsics.height}"
        refs = "" if self.refs is None else ", with refs"
        return f"CropBatch({len(self)} crops, {self.pixels} pixels {dtype} ({where}), camera {cam}{refs})"


def _rebuild(depth, boxes, offsets, intrinsics, refs) -> CropBatch:
    """A pickled batch back (its parts were checked when it was first built)."""
    return CropBatch._of_checked(depth, _frozen(boxes), _frozen(offsets), intrinsics, refs)


def bind_crops(func: str, first, args: tuple, named: dict, names: tuple[str, ...], intrinsics=None):
    """One call of ``func`` in either of its spellings, as ``(crops, [the values of names])``.

    * ``func(crops, *names)``: ``first`` is a :class:`CropBatch` (``intrinsics``, when given, must be
      its camera);
    * ``func(depth, boxes, offsets, *names)``: the arrays, made here into one :class:`CropBatch`
      (checked once) with ``intrinsics`` (MSRA's camera when ``None``).

    The ``names`` arguments come by position or keyword; one not given is ``None``. TypeError for
    too many, unknown or repeated arguments, as Python words them.
    """
    batch = isinstance(first, CropBatch)
    slots = names if batch else ("boxes", "offsets") + tuple(names)
    if len(args) > len(slots):
        spelled = "crops" if batch else "depth, boxes, offsets"
        raise TypeError(f"{func}({spelled}, {', '.join(names)}) takes at most {len(slots) + 1} positional "
                        f"arguments, got {len(args) + 1}")
    values = dict(zip(slots, args))
    for key, value in named.items():
        if key not in slots:
            hint = " (a CropBatch holds its own boxes and offsets)" if batch and key in ("boxes", "offsets") else ""
            raise TypeError(f"{func}() got an unexpected keyword argument {key!r}{hint}")
        if key in values:
            raise TypeError(f"{func}() got multiple values for argument {key!r}")
        values[key] = value
    if batch:
        crops = first
        if intrinsics is not None and check.check_intrinsics(intrinsics) != crops.intrinsics:
            raise ValueError(f"intrinsics={intrinsics!r} differs from the CropBatch's camera {crops.intrinsics!r}; "
                             "a batch carries its camera: leave intrinsics out")
    else:
        crops = CropBatch(first, values.get("boxes"), values.get("offsets"),
                          MSRA_INTRINSICS if intrinsics is None else intrinsics)
    return crops, [values.get(name) for name in names]
