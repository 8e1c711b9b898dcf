"""The library API: :class:`HandPoseEstimator`, 21 hand joints in millimetres from depth.

The full pipeline of one frame::

    full 320 x 240 image -> segment the hand (docs/design.md §3) -> crop + box
    crop -> centre of mass -> [LocalizationNet] -> reference point
    reference point + crop -> 88^3 occupancy (identity augmentation) -> FastV2CNet
    normalised output -> world mm by the exact inverse transform (fastv2c.voxel.reference.target_to_joints)

The reference point comes from the source the network was trained with (its config's
``ref_source``): ``"com"`` (centre of mass), ``"loc-fold{k}"`` (LocalizationNet, whose weights
must be found), or user centres passed as ``refs=`` to :meth:`HandPoseEstimator.predict`.
:attr:`HandPoseEstimator.ref_source` always says which one is used.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

from fastv2c import checks as check
from fastv2c.crops import CropBatch, bind_crops
from fastv2c.runtime import pipeline
from fastv2c.runtime.depth_files import read_depth_file
from fastv2c.runtime.pipeline import grid_from_config, intrinsics_from_config
from fastv2c.voxel import default_backend
from fastv2c.spec import VoxelGrid


def _voxelize(crops: CropBatch, refs, grid: VoxelGrid, device: torch.device, backend: str) -> torch.Tensor:
    """Identity-augmentation occupancy ``(B, 1, G, G, G)`` float32 on ``device``."""
    from fastv2c.voxel import voxelize_depth

    if backend == "warp":
        return voxelize_depth(crops.to(device), refs, None, grid=grid, dtype=torch.float32, backend="warp")
    if device.type == "cpu":
        return torch.from_numpy(voxelize_depth(crops, refs, None, grid=grid, dtype=np.float32, backend=backend))
    # To another device as uint8, a quarter of float32's bytes; the 0/1 values convert there exactly.
    out = voxelize_depth(crops, refs, None, grid=grid, dtype=np.uint8, backend=backend)
    return torch.from_numpy(out).to(device).float()


@torch.no_grad()
def predict_crops(model: torch.nn.Module, depth, *args, grid: VoxelGrid, intrinsics=None, device="cpu",
                  backend: str | None = None, batch_size: int = 32, progress: bool = False, predictor=None,
                  **named) -> np.ndarray:
    """Joints ``(N, J, 3)`` float64 mm of a batch of crops, every frame (the last partial batch too).

    ``predict_crops(model, crops, refs, ...)`` of a :class:`fastv2c.CropBatch`, or
    ``predict_crops(model, depth, boxes, offsets, refs, intrinsics=..., ...)`` of its arrays.

    Args:
        model: FastV2CNet (put in eval mode here).
        crops, or depth, boxes, offsets: the crops, as for :func:`fastv2c.voxel.voxelize_depth`.
        refs: ``(N, 3)`` reference points (mm) the network's cube is centred on.
        backend: voxelizer (``"cpp"``, ``"numpy"``, ``"warp"``); default ``"warp"`` on CUDA, else
            :func:`default_backend`.
        predictor: a :class:`~fastv2c.runtime.predictor.FastPredictor` of ``model`` to run instead of the model
            itself, e.g. ``FastPredictor.fastest(model, device)`` (bf16: joints move by a fraction of a
            mm); callers that predict in chunks build and warm it once. Default: the model in float32.
    """
    from tqdm.auto import tqdm

    from fastv2c.progress import bar_options

    device = torch.device(device)
    if backend is None:
        backend = default_backend(device)
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive integer, got {batch_size!r}")
    crops, (refs,) = bind_crops("predict_crops", depth, args, named, ("refs",), intrinsics)
    n = len(crops)
    refs = check.check_refs(refs, n)
    model = model.eval().to(device)
    forward = model if predictor is None else predictor
    out = np.empty((n, int(getattr(model, "joints", 21)), 3), dtype=np.float64)
    pending = None  # (start, end, output on the device) of the batch the device may still be computing

    def collect():
        s, e, y = pending
        out[s:e] = pipeline.to_millimetres(y.double().cpu().numpy(), refs[s:e], grid)

    for s in tqdm(range(0, n, batch_size), desc="predict", unit="batch", dynamic_ncols=True,
                  **bar_options(progress)):
        e = min(s + batch_size, n)
        # This batch is voxelized on the host while the device runs the one before: its result is
        # collected (a sync) only after.
        x = _voxelize(crops[s:e], refs[s:e], grid, device, backend)
        if pending is not None:
            collect()
        pending = (s, e, forward(x))
    if pending is not None:
        collect()
    return out


#: No depth camera sees a hand nearer than this (mm): a frame whose every depth lies below it is in metres.
NEAREST_HAND_MM = 10.0


def _in_millimetres(crops: CropBatch) -> CropBatch:
    """``crops``, or ValueError naming the first frame whose depths all lie below :data:`NEAREST_HAND_MM`
    (an all-zero frame is left to the check that names it)."""
    if len(crops) == 0:
        return crops
    depth = crops.depth
    if isinstance(depth, np.ndarray):
        largest = np.maximum.reduceat(depth, crops.offsets[:-1]).astype(np.float64)  # CropBatch: no empty crop
    else:  # a batch on a device: each frame's largest depth there, one small copy back
        sizes = torch.as_tensor(np.diff(crops.offsets), device=depth.device)
        frame_of = torch.repeat_interleave(torch.arange(len(crops), device=depth.device), sizes)
        largest = torch.zeros(len(crops), device=depth.device).scatter_reduce_(
            0, frame_of, depth.float(), "amax", include_self=False).double().cpu().numpy()
    low = np.flatnonzero((largest > 0) & (largest < NEAREST_HAND_MM))
    if low.size:
        raise ValueError(f"depth frame {int(low[0])}: its largest depth is {largest[low[0]]:g}, under "
                         f"{NEAREST_HAND_MM:g} mm: depth must be in millimetres (metres x 1000)")
    return crops


class HandPoseEstimator:
    """21 hand joints (mm, camera coordinates) from depth images with a trained FastV2CNet.

    Build with :meth:`from_pretrained` (the pair shipped in the package) or :meth:`from_checkpoint`
    (a trained ``.safetensors`` / ``.pt``). :meth:`predict` accepts one full ``(H, W)`` image, an
    ``(N, H, W)`` batch of full images, an MSRA crop with its ``box``, a list of crops with
    ``(N, 4)`` boxes, or a :class:`fastv2c.CropBatch`; it returns ``(N, 21, 3)`` float32 mm (N = 1 for a
    single frame). Every form becomes one CropBatch (:meth:`crop_batch`), checked once; the centre of
    mass, LocalizationNet and the voxelizer take it as it is. :meth:`predict_file` reads a depth file.

    Attributes:
        config: the checkpoint's config dict (grid, cube_mm, intrinsics, ref_source, test_subject, ...).
        grid: the network's :class:`fastv2c.spec.VoxelGrid` (side G, cube edge in mm).
        intrinsics: the camera the network was trained for (:class:`fastv2c.spec.Intrinsics`); full
            images must be of its ``width`` x ``height``.
        ref_source: where reference points come from: ``"com"`` (centre of mass) or the localizer's
            ``"loc-fold{k}"``.
        device, backend, batch_size, fast: as given to the constructor.
    """

    def __init__(self, model: torch.nn.Module, config: dict, *, device=None, localizer=None,
                 backend: str | None = None, batch_size: int = 32, fast: bool = False):
        self.device = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model = model.eval().to(self.device)
        # fast: the network through FastPredictor.fastest (bf16 where it pays; a fraction of a mm),
        # built on the first predict and kept.
        self.fast = bool(fast)
        self._predictor = None
        self.config = dict(config)
        self.grid = grid_from_config(config)
        self.intrinsics = intrinsics_from_config(config)
        self.localizer = localizer.eval().to(self.device) if localizer is not None else None
        self.backend = backend or default_backend(self.device)
        self.batch_size = batch_size
        trained = str(config.get("ref_source", "com"))
        self.ref_source = trained if (trained == "com" or self.localizer is not None) else "com"
        if trained.startswith("loc-") and self.localizer is None:
            warnings.warn(f"the network was trained with reference points {trained!r} (LocalizationNet) but no "
                          "localizer was given: using the centre of mass, which may cost accuracy", stacklevel=2)

    @classmethod
    def from_checkpoint(cls, path, device=None, *, localizer="auto", backend: str | None = None,
                        batch_size: int = 32, fast: bool = False) -> "HandPoseEstimator":
        """Load a trained network (``.pt`` or ``.safetensors``; see :func:`fastv2c.nn.weights.load_model`).

        ``device``: ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or a :class:`torch.device` (default: CUDA when
        available). ``backend``: the voxelizer (``"cpp"``, ``"numpy"``, ``"warp"``; default: Warp on
        CUDA, else the fastest installed). ``batch_size``: frames per network call.

        ``fast``: run the network through :meth:`fastv2c.runtime.predictor.FastPredictor.fastest` without
        torch.compile (bf16 on CUDA and on CPUs with bf16 instructions, the gather stem; joints move
        by a fraction of a mm). For large batches on a GPU, ``FastPredictor.fastest`` itself compiles.

        ``localizer``: a LocalizationNet weights file, ``None`` (centre of mass), or ``"auto"``: when
        the network was trained with ``"loc-fold{k}"`` refs, look for ``loc-fold{k}.safetensors`` at the
        config's ``localizer`` path, beside the checkpoint, or in the training store's folder.

        Raises FileNotFoundError (no such file), IsADirectoryError (a folder), ValueError (not a
        readable checkpoint, or one without the config a prediction needs).
        """
        model, config, loc = pipeline.load_trained(path, localizer)
        return cls(model, config, device=device, localizer=loc, backend=backend, batch_size=batch_size, fast=fast)

    @classmethod
    def from_pretrained(cls, device=None, *, backend: str | None = None, batch_size: int = 32,
                        fast: bool = False) -> "HandPoseEstimator":
        """The pretrained pair shipped in the package: FastV2CNet (88^3, integral head) and its
        LocalizationNet, trained on the package's synthetic MSRA-format hands (subject 3 held out).

        The files are found in the installed package, whatever the working directory, and checked
        against their sha256 (:func:`fastv2c.nn.weights.shipped_weights`; a damaged file is a
        :class:`~fastv2c.nn.weights.DamagedWeights` error). Arguments as :meth:`from_checkpoint`.
        """
        from fastv2c.nn.weights import shipped_weights

        model, localizer = shipped_weights()
        return cls.from_checkpoint(model, device=device, localizer=localizer, backend=backend,
                                   batch_size=batch_size, fast=fast)

    # ---- input forms -> one batch of crops ----

    def _full_images(self, images: np.ndarray) -> CropBatch:
        """Full images -> their hands, segmented; the segmentation checks every pixel's value (once)."""
        h, w = self.intrinsics.height, self.intrinsics.width
        if images.shape[1:] != (h, w):
            raise ValueError(f"depth must be a full {h} x {w} image (or (N, {h}, {w})), or a crop with box=, "
                             f"got shape {images.shape[1:] if images.shape[0] > 1 else images.shape[1:]}")
        return pipeline.segment_crops(images, self.intrinsics, self.grid.cube_mm, name="depth")

    @staticmethod
    def _check_frame(name: str, frame: np.ndarray) -> None:
        """A caller's crop holds depths (finite, non-negative) and at least one valid pixel."""
        if frame.size == 0:
            raise ValueError(f"{name} is empty (shape {frame.shape})")
        if frame.dtype == np.float32 and not np.all(np.isfinite(frame)):
            raise ValueError(f"{name} must be finite; it holds NaN or inf")
        if frame.dtype == np.float32 and np.any(frame < 0):
            raise ValueError(f"{name} must hold non-negative depths in mm (0 = no data)")
        if not np.any(frame > 0):
            raise ValueError(f"{name} has no valid depth: every pixel is 0")

    def _crops(self, crops, boxes) -> CropBatch:
        boxes = check.as_array("box", boxes, dtype=np.int64)
        single = boxes.ndim == 1
        if single:
            if boxes.shape != (4,):
                raise ValueError(f"box must be (left, top, right, bottom), got shape {boxes.shape}")
            boxes, crops = boxes[None], [crops]
        batch = CropBatch.from_crops(crops, boxes, self.intrinsics, name="depth")
        for i in range(len(batch)):
            self._check_frame("depth" if single else f"depth[{i}]", batch.crop(i))
        return batch

    def _own_camera(self, crops: CropBatch) -> CropBatch:
        if crops.intrinsics != self.intrinsics:
            raise ValueError(f"the CropBatch's camera {crops.intrinsics!r} is not the model's {self.intrinsics!r}")
        return crops

    def crop_batch(self, depth, box=None) -> CropBatch:
        """Any accepted input form of :meth:`predict` -> one :class:`fastv2c.CropBatch` of segmented
        crops, checked once (a CropBatch itself is taken as it is, if of the model's camera).

        ValueError for a frame whose every depth lies below :data:`NEAREST_HAND_MM` (metres, not mm)."""
        return _in_millimetres(self._crop_batch(depth, box))

    def _crop_batch(self, depth, box=None) -> CropBatch:
        if isinstance(depth, CropBatch):
            if box is not None:
                raise ValueError("box= goes with crops given as arrays; a CropBatch holds its own boxes")
            return self._own_camera(depth)
        if box is not None:
            return self._crops(depth, box)
        if isinstance(depth, (list, tuple)):
            depth = [check.check_depth(f"depth[{i}]", d) for i, d in enumerate(depth)]
            if not depth:
                raise ValueError("depth is an empty list of frames")
            depth = np.stack(depth) if all(d.shape == depth[0].shape for d in depth) else depth
            if isinstance(depth, list):
                raise ValueError("frames of different sizes need their boxes: pass box= (N, 4)")
        images = check.check_depth("depth", depth)
        if images.ndim == 2:
            images = images[None]
        if images.ndim != 3:
            raise ValueError(f"depth must be (H, W) or (N, H, W), got shape {images.shape}")
        if images.shape[0] == 0:
            raise ValueError("depth holds no frames (N = 0)")
        return self._full_images(np.ascontiguousarray(images))

    def to_crops(self, depth, box=None):
        """Any accepted input form -> ``(depth (P,), boxes (N, 4), offsets (N + 1,))`` segmented crops
        (the arrays of :meth:`crop_batch`)."""
        crops = self.crop_batch(depth, box)
        return crops.depth, crops.boxes, crops.offsets

    def reference_points(self, depth, boxes=None, offsets=None) -> np.ndarray:
        """Reference points ``(N, 3)`` mm of a :class:`fastv2c.CropBatch` (or its three arrays): centre of
        mass, refined by LocalizationNet when present."""
        crops = self._own_camera(depth) if isinstance(depth, CropBatch) else \
            CropBatch(depth, boxes, offsets, self.intrinsics)
        com = pipeline.centre_of_mass(crops, self.grid.cube_mm)
        return pipeline.localize(self.localizer, crops, com, self.grid.cube_mm, self.device)

    def predict(self, depth, box=None, *, refs=None) -> np.ndarray:
        """Joints ``(N, 21, 3)`` float32 mm.

        Args:
            depth: a full ``(H, W)`` image or ``(N, H, W)`` batch (segmented here), or, with ``box``,
                an MSRA crop ``(bottom - top, right - left)`` / a list of crops, or a
                :class:`fastv2c.CropBatch` of the model's camera. float32 or uint16 mm, 0 = no data;
                NaN, negative and all-zero frames are errors.
            box: ``(4,)`` or ``(N, 4)`` ``(left, top, right, bottom)`` of the crop(s), half-open.
            refs: optional ``(N, 3)`` user reference points (mm, e.g. from center files) instead of
                the centre of mass / LocalizationNet.

        Every frame gets joints: nothing here decides whether a frame shows a hand at all (a wall
        gets 21 joints too). ``fastv2c predict`` and the live loop look first
        (:meth:`fastv2c.live.tracking.HandTracker.look`) and report frames without one.

        Raises TypeError (a dtype other than float32 / uint16, or float64 that float32 cannot hold),
        ValueError (a wrong shape or image size, NaN, negative or all-zero frames, depths that are
        all under :data:`NEAREST_HAND_MM`, i.e. metres).
        """
        crops = self.crop_batch(depth, box)
        if refs is None:
            refs = self.reference_points(crops)
        else:
            refs = check.check_refs(np.asarray(refs, dtype=np.float64).reshape(-1, 3), len(crops))
        if self.fast and self._predictor is None:
            from fastv2c.runtime.predictor import FastPredictor
            # no torch.compile: a one-off call on a few frames would wait ~8 s for it
            self._predictor = FastPredictor.fastest(self.model, self.device, compile=False)
        joints = predict_crops(self.model, crops, refs, grid=self.grid, device=self.device, backend=self.backend,
                               batch_size=self.batch_size, predictor=self._predictor)
        return joints.astype(np.float32)

    def predict_file(self, path) -> np.ndarray:
        """Joints ``(1, 21, 3)`` float32 mm of one depth file, as ``fastv2c predict`` reads it: an MSRA
        ``*_depth.bin`` crop, or a full ``.npy`` or ``.png`` depth image (segmented here), each checked
        against this network's camera (:func:`fastv2c.runtime.depth_files.read_depth_file`).
        Like :meth:`predict`, it looks for no hand: a frame without one still gets joints."""
        frame = read_depth_file(self, path)
        return self.predict(frame.crop, frame.box) if frame.crop is not None else self.predict(frame.image)

    def read_file(self, bin_path):
        """``(crop, box, (width, height))`` of an MSRA ``*_depth.bin``, checked against this camera."""
        path = Path(bin_path)
        if path.suffix.lower() in (".npy", ".png"):
            raise ValueError(f"{path}: read_file reads MSRA *_depth.bin crops; predict_file takes .npy and .png too")
        frame = read_depth_file(self, path)
        return frame.crop, frame.box, (frame.image.shape[1], frame.image.shape[0])
