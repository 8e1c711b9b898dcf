"""Low-latency single-frame inference: :class:`RealtimeEstimator`, one full depth image -> 21 joints in mm.

The same pipeline as :meth:`fastv2c.runtime.estimator.HandPoseEstimator.predict` (segmentation, centre of
mass, optional LocalizationNet, identity-augmentation voxelization, FastV2CNet, exact inverse
transform), laid out for one frame at a time with everything preallocated::

    host   segment (C++ core, full image) [-> centre of mass (C++), ``centre="host"``, the CPU's default]
           -> one staging buffer (pinned on CUDA): com | boxes | offsets | depth crop
    upload one asynchronous copy of the used bytes of the staging buffer
    device [centre of mass (one Warp launch), ``centre="device"``, CUDA's default]
           [LocalizationNet's input crop from the uploaded depth -> LocalizationNet -> refs]
           -> Warp voxelization into the (1, 1, G, G, G) input tensor
           -> FastV2CNet (folded BN, bf16, channels_last_3d) -> (21, 3) output
           -> exact inverse transform to mm (float64, the reference formula to the bit, unfused)
    host   one copy back, one sync -> the joints as float32 (on the CPU the inverse runs here)

On CUDA each device stage is captured once in a CUDA graph (shapes never change: the Warp kernel
runs over the whole staging depth area, a dummy empty second frame owns the unused tail), so a
frame costs one copy up, a few graph launches, one copy down and one synchronisation.
On the CPU the same stages run eagerly (the C++ voxelizer by default, or ``voxelizer="warp"``,
which runs the exact device code path on Warp's CPU device); the torch network there is the
package's CPU fast path (:meth:`FastPredictor.fastest`: the gather stem on the tiles near the hand,
channels_last_3d), and a caller that has segmented the frame already (the live tracker) passes
its crop to :meth:`RealtimeEstimator.predict` so the frame is segmented once.

Depth values (NaN, inf, negative, all zero) are checked by the native segmentation, which every
frame passes through first, so the device stages need no value checks (and no syncs).
"""

from __future__ import annotations

import copy
import time
import warnings

import numpy as np
import torch

from fastv2c import checks as check
from fastv2c.nn.gather import default_capacity
from fastv2c.nn.localization import localization_crops_unchecked
from fastv2c.nn.model import compile_static
from fastv2c.runtime import pipeline
from fastv2c.runtime.pipeline import grid_from_config, intrinsics_from_config
from fastv2c.runtime.predictor import cudnn_autotune
from fastv2c.voxel import default_backend
from fastv2c.voxel.torch_spec import identity_inverse_torch

__all__ = ["RealtimeEstimator", "STAGES"]

#: Stage names of :meth:`RealtimeEstimator.predict`'s ``timings`` (milliseconds each).
STAGES = ("segment", "com", "upload", "localize", "voxelize", "network", "download", "inverse")

_HEADER = 80  # bytes: com f64[3] @0 | boxes i32[2, 4] @32 | offsets i32[3] @64 | pad to 80


def _checked_device(device) -> torch.device:
    """``device`` as a torch device (CUDA with its index); ValueError unless it is the CPU or a visible CUDA device."""
    dev = torch.device(device)
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {device!r}")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("device='cuda' but torch sees no CUDA device; pass device='cpu'")
        if dev.index is None:
            dev = torch.device("cuda", torch.cuda.current_device())
    return dev


def _checked_voxelizer(voxelizer: str | None, on_cuda: bool) -> str:
    """``voxelizer``, or the default (Warp on CUDA or without the C++ core, else C++), checked to run there."""
    if voxelizer is None:
        voxelizer = "warp" if (on_cuda or default_backend() != "cpp") else "cpp"
    if voxelizer not in ("warp", "cpp"):
        raise ValueError(f"voxelizer must be 'warp' or 'cpp', got {voxelizer!r}")
    if voxelizer == "cpp" and on_cuda:
        raise ValueError("voxelizer='cpp' runs on the host; on CUDA the grid is made on the device with 'warp'")
    return voxelizer


def _checked_centre(centre: str | None, voxelizer: str, on_cuda: bool) -> str:
    """``centre`` (default: ``"device"`` on CUDA, else ``"host"``), checked: ``"device"`` needs the Warp
    voxelizer's device stages."""
    if centre is None:
        centre = "device" if on_cuda else "host"
    if centre not in ("host", "device"):
        raise ValueError(f"centre must be 'host' or 'device', got {centre!r}")
    if centre == "device" and voxelizer != "warp":
        raise ValueError("centre='device' computes the centre of mass in the Warp stages; pass voxelizer='warp'")
    return centre


def _checked_network(network: str, network_threads, voxelizer: str, on_cuda: bool):
    """ValueError for a ``network`` engine that cannot run here; the CPU engine's thread count
    (``network_threads``, default torch's intra-op count), None on CUDA."""
    if on_cuda:
        if network not in ("torch", "auto"):
            raise ValueError(f"network={network!r} is a CPU engine; on CUDA the network runs in torch")
        return network_threads
    if network != "torch" and voxelizer != "cpp":
        raise ValueError(f"network={network!r} takes the C++ voxelizer's host grid; pass voxelizer='cpp'")
    if network_threads is None:
        return max(1, torch.get_num_threads())
    if isinstance(network_threads, bool) or not isinstance(network_threads, int) or network_threads < 1:
        raise ValueError(f"network_threads must be a positive integer or None, got {network_threads!r}")
    return network_threads


class RealtimeEstimator:
    """Joints of one full depth image at a time, with the fewest copies and synchronisations.

    Args:
        model: a trained :class:`~fastv2c.nn.model.FastV2CNet` (a folded copy is made; it is untouched).
        config: its checkpoint config (grid, cube_mm, margin, intrinsics, ref_source, ...).
        localizer: a :class:`~fastv2c.nn.localization.LocalizationNet` when the network was trained with
            ``"loc-fold{k}"`` refs (run in float32), else ``None`` (centre of mass).
        device: ``"cuda"`` (default) or ``"cpu"``.
        dtype: network precision, ``torch.bfloat16`` or ``torch.float32``; ``None``: bf16 on CUDA; on
            the CPU bf16 where it has bf16 instructions (as :meth:`FastPredictor.fastest`), else float32.
        cuda_graph: capture the device stages in CUDA graphs (CUDA only; ignored on the CPU). If the
            capture fails the stages run eagerly, with a warning; :attr:`graphs` says which.
        voxelizer: ``"warp"`` (required on CUDA) or ``"cpp"`` (default on the CPU when built).
        channels_last: ``channels_last_3d`` activations; ``None``: on CUDA and with the gather stem.
        gather_stem: the torch network's first block only on the tiles near the hand
            (:class:`fastv2c.nn.gather.GatherStem`; the same joints up to float rounding); ``None``: on
            the CPU. With CUDA graphs the stem computes a fixed number of tiles (``tile_capacity``); a
            frame with more tiles near the hand runs its network stage again without the graph (its
            time within the ``"network"`` timing). One estimator serves one thread at a time.
        tile_capacity: that number, for ``gather_stem`` with CUDA graphs; ``None``: a fifth of the
            grid's tiles (a hand inside its cube is near far fewer).
        gather_front: after the gather stem, the first residual block and its pool only on the tiles
            the hand changes (:class:`fastv2c.nn.gather_front.GatherFront`); needs ``gather_stem``. With
            CUDA graphs it computes half of the grid's front tiles (a frame changes about a third);
            a frame that needs more runs its network stage again, as for the stem.
        compile_mode: ``None`` (the torch network eager) or a ``torch.compile`` mode for it (compiled
            during the warm-up; inductor makes no CUDA graphs of its own inside the stages' graphs); on
            CUDA LocalizationNet's stage (crop and network) is compiled too, its point then equal to the
            eager one up to float rounding. A frame whose tiles overflow runs its network stage again eagerly.
        centre: where the centre of mass is computed: ``"host"`` (the C++ core; the CPU's default) or
            ``"device"`` (CUDA's default: one Warp launch in the device stages, inside their CUDA graphs,
            from the uploaded crop; needs ``voxelizer="warp"``; on Warp's CPU device the C++ core's bits,
            on CUDA the same point up to the float64 summation order).
        threads: threads of the native segmentation and centre of mass (1 is fastest for one image).
        network_threads: threads of a CPU ``network`` engine; ``None``: torch's intra-op thread count.
        calibration_frames: generator frames (rendered at this camera, through this estimator's own
            stages) that calibrate an int8 engine's activation ranges (``"openvino-sparse-int8"``,
            asked for by name only; quantizing takes seconds to a minute, once per estimator).
        network: the CPU's network engine: ``"torch"`` (default), one of
            :data:`fastv2c.runtime.cpu_engines.ENGINES` (``"openvino-sparse"``: the first block over the
            occupied tiles, the tail in OpenVINO; ``"openvino-sparse-int8"``: its tail partly int8) or
            ``"auto"`` (the fastest installed float32 engine); CUDA always runs torch.

    :meth:`predict` takes a ``(H, W)`` float32 or uint16 image in host memory (mm, 0 = no data) and
    returns ``(21, 3)`` float32 joints in mm on the host, the same as
    ``HandPoseEstimator.predict(image)[0]`` up to the rounding of ``dtype``.
    """

    def __init__(self, model: torch.nn.Module, config: dict, localizer=None, device="cuda", dtype=None,
                 cuda_graph: bool = True, *, voxelizer: str | None = None, channels_last: bool | None = None,
                 threads: int = 1, network: str = "torch", gather_stem: bool | None = None,
                 network_threads: int | None = None, calibration_frames: int = 64, tile_capacity: int | None = None,
                 compile_mode: str | None = None, centre: str | None = None, gather_front: bool = False):
        self.device = _checked_device(device)
        on_cuda = self.device.type == "cuda"
        self.config = dict(config)
        self.grid = grid_from_config(config)
        self.intrinsics = intrinsics_from_config(config)
        if dtype is None:
            from fastv2c.runtime.predictor import cpu_has_bf16
            dtype = torch.bfloat16 if (on_cuda or cpu_has_bf16()) else torch.float32
        self.dtype = dtype
        self.voxelizer = _checked_voxelizer(voxelizer, on_cuda)
        self.centre = _checked_centre(centre, self.voxelizer, on_cuda)
        self.threads = check.check_threads(threads)
        self._set_localizer(config, localizer)
        if compile_mode and network != "torch" and not on_cuda:
            raise ValueError(f"compile_mode is the torch network's: pass network='torch' with it, not {network!r}")
        self._make_predictor(model, on_cuda, cuda_graph, gather_stem, channels_last, tile_capacity, compile_mode,
                             gather_front)
        # With compile_mode, LocalizationNet's stage is compiled on CUDA too (its crop and small network
        # are dozens of short kernels at one frame).
        self._localize_refs = self._localizer_refs
        if compile_mode and on_cuda and self.localizer is not None:
            self._localize_refs = compile_static(self._localizer_refs, self.predictor.compile_mode)
        self.joints = int(getattr(model, "joints", 21))
        self.engine = None
        network_threads = _checked_network(network, network_threads, self.voxelizer, on_cuda)
        self._allocate()
        if not on_cuda:
            self._make_engine(network, model, network_threads, calibration_frames)
        self.network = "torch" if self.engine is None else self.engine.name
        #: The network's arithmetic in words: "float32", "bfloat16" or an engine's ("int8 tail ...", ...).
        self.precision = str(self.dtype).removeprefix("torch.") if self.engine is None else self.engine.precision
        self.graphs = False
        self._events = None
        self._rerun_ms = 0.0
        if on_cuda:
            self._events = [torch.cuda.Event(enable_timing=True) for _ in range(len(self._device_stages()) + 3)]
            self._warm_up()
            if cuda_graph:
                self._capture()

    def _set_localizer(self, config: dict, localizer) -> None:
        """The reference source, a private copy of ``localizer`` and its crop; a warning when the network
        was trained with LocalizationNet refs but none is given."""
        trained = str(config.get("ref_source", "com"))
        if trained.startswith("loc-") and localizer is None:
            warnings.warn(f"the network was trained with reference points {trained!r} (LocalizationNet) but no "
                          "localizer was given: using the centre of mass, which may cost accuracy", stacklevel=3)
        self.ref_source = trained if (trained == "com" or localizer is not None) else "com"
        # A private copy: the CUDA graphs hold its weights' addresses, which must not move.
        self.localizer = None if localizer is None else copy.deepcopy(localizer).eval().to(self.device, torch.float32)
        self.crop = 0 if localizer is None else int(localizer.crop)

    def _make_predictor(self, model, on_cuda: bool, cuda_graph: bool, gather_stem, channels_last,
                        tile_capacity, compile_mode, gather_front: bool = False) -> None:
        """The torch network (:class:`FastPredictor`, folded BatchNorm) with the constructor's stem and layout."""
        from fastv2c.nn.gather_front import default_front_capacity
        from fastv2c.runtime.predictor import FastPredictor, graph_safe_compile_mode

        if gather_stem is None:
            gather_stem = not on_cuda
        if tile_capacity is not None and not gather_stem:
            raise ValueError("tile_capacity is the gather stem's: pass gather_stem=True with it")
        if gather_stem and on_cuda and cuda_graph and tile_capacity is None:
            tile_capacity = default_capacity(self.grid.grid)
        if channels_last is None:
            channels_last = on_cuda or bool(gather_stem)
        if on_cuda and cuda_graph:
            compile_mode = graph_safe_compile_mode(compile_mode)
        front_capacity = default_front_capacity(self.grid.grid, 1, eighths=4) \
            if gather_front and tile_capacity is not None else None
        self.predictor = FastPredictor(model, device=self.device, dtype=self.dtype, channels_last=channels_last,
                                       fold_bn=True, cudnn_benchmark=on_cuda, gather_stem=bool(gather_stem),
                                       tile_capacity=tile_capacity, compile_mode=compile_mode,
                                       gather_front=bool(gather_front), front_capacity=front_capacity)

    # ------------------------------------------------------------------------------ construction

    @classmethod
    def from_checkpoint(cls, path, device="cuda", *, localizer="auto", **kwargs) -> "RealtimeEstimator":
        """Load a trained network as :meth:`HandPoseEstimator.from_checkpoint` does (same localizer
        search for ``localizer="auto"``); ``kwargs`` go to the constructor."""
        model, config, loc = pipeline.load_trained(path, localizer)
        return cls(model, config, localizer=loc, device=device, **kwargs)

    @classmethod
    def from_pretrained(cls, device="cuda", **kwargs) -> "RealtimeEstimator":
        """The pretrained pair shipped in the package, checked as :meth:`HandPoseEstimator.from_pretrained`
        checks it; ``kwargs`` go to the constructor."""
        from fastv2c.nn.weights import shipped_weights

        model, localizer = shipped_weights()
        return cls.from_checkpoint(model, device=device, localizer=localizer, **kwargs)

    def _allocate(self) -> None:
        h, w, s, g = self.intrinsics.height, self.intrinsics.width, self.crop, self.grid.grid
        self._depth_at = _HEADER
        nbytes = self._depth_at + 4 * h * w
        pin = self.device.type == "cuda"
        self._stage = torch.zeros(nbytes, dtype=torch.uint8, pin_memory=pin)
        self._dev = torch.zeros(nbytes, dtype=torch.uint8, device=self.device) if pin else self._stage
        host = self._stage.numpy()
        self._h_com = host[0:24].view(np.float64)
        self._h_boxes = host[32:64].view(np.int32).reshape(2, 4)
        self._h_offsets = host[64:76].view(np.int32)
        self._h_depth = host[self._depth_at:].view(np.float32)
        # Frame 1 is empty (zero width) and owns the depth area after the crop, so the kernel can
        # always run over the whole area: no shape depends on the frame.
        self._h_boxes[1] = 0
        self._h_offsets[2] = h * w
        d = self._dev
        self._com = d[0:24].view(torch.float64).view(1, 3)
        self._boxes = d[32:64].view(torch.int32).view(2, 4)
        self._offsets = d[64:76].view(torch.int32)
        # LocalizationNet's input on the CPU (CUDA's stage makes its crop inside _localizer_refs).
        self._loc_in = None if pin else torch.zeros((1, 1, s, s), dtype=torch.float32)
        self._depth = d[self._depth_at:].view(torch.float32)
        fmt = self.predictor.memory_format
        if self.voxelizer == "cpp":  # the C++ core writes uint8/float32 NumPy arrays
            self._vox_np = np.zeros((1, 1, g, g, g), np.float32)
            self._vox = torch.from_numpy(self._vox_np)
        else:
            self._vox = torch.zeros((1, 1, g, g, g), dtype=self.dtype, device=self.device).to(memory_format=fmt)
        self._refs = torch.zeros((1, 3), dtype=torch.float64, device=self.device)
        self._flag = torch.zeros(1, dtype=torch.int32, device=self.device)
        self._empty = torch.zeros(1, dtype=torch.int32, device=self.device)  # never read: the crop has a pixel
        # joints (mm on CUDA, normalised on the CPU), refs, and the tiles near the hand a fixed-capacity
        # gather stem left out
        self._result = torch.zeros(self.joints * 3 + 4, dtype=torch.float64, device=self.device)
        j = self.joints * 3
        self._res_joints, self._res_refs, self._res_left_out = self._result[:j], self._result[j:j + 3], \
            self._result[j + 3:]
        self._h_result = (torch.zeros(self._result.numel(), dtype=torch.float64, pin_memory=True)
                          if pin else self._result)

    def _make_engine(self, network: str, model, threads: int, calibration_frames: int) -> None:
        from fastv2c.runtime.cpu_engines import make_engine, needs_calibration, resolve

        calibration = None
        if needs_calibration(resolve(network)):
            if isinstance(calibration_frames, bool) or not isinstance(calibration_frames, int) \
                    or calibration_frames < 1:
                raise ValueError(f"calibration_frames must be a positive integer, got {calibration_frames!r}")
            calibration = self.calibration_grids(calibration_frames)
        self.engine = make_engine(network, model, self.grid.grid, threads=threads, calibration=calibration)

    @torch.no_grad()
    def calibration_grids(self, frames: int, seed: int = 1) -> list:
        """``frames`` occupancy grids ``(1, 1, G, G, G)`` float32 of whole generator frames at this
        camera (subjects and gestures in turn), made by this estimator's segmentation, reference point
        and voxelizer: the network's inputs as the live loop gives them. ``seed`` 1 keeps them apart
        from the seed-0 streams of the synthetic source (``fastv2c live``, ``bench/bench_live.py``)."""
        from fastv2c import synth
        from fastv2c.datasets import msra_format

        grids = []
        for k in range(frames):
            subject, gesture = k % len(msra_format.SUBJECTS), k % len(msra_format.GESTURES)
            plan = synth.plan_sequence(seed, subject, gesture, 30)
            image = synth.render_frame(plan, seed, subject, gesture, (7 * k) % 30, full_frame=True,
                                       intrinsics=self.intrinsics).crop
            self._stage_host(*self._segment(self._check_image(np.asarray(image, np.float32))))
            for stage in list(self._device_stages().values())[:-1]:  # up to the grid
                stage()
            grids.append(self._vox_np.copy())
        return grids

    # ----------------------------------------------------------------------------- device stages

    def _centre_on_device(self) -> None:
        from fastv2c.voxel.warp import launch_refine
        launch_refine(self._depth, self._offsets[:2], self._boxes[:1], self.intrinsics, self.grid.cube_mm, self._com,
                      self._empty)

    def _localize(self) -> None:
        if self.localizer is None:
            self._refs.copy_(self._com)
            return
        # The crop as localization_crops makes it: on CUDA from the uploaded depth (so a graph holds it),
        # on the CPU from the staging arrays in NumPy (torch's per-op cost is larger there, at this size).
        if self.device.type == "cuda":
            self._refs.copy_(self._localize_refs(self._depth, self._boxes[:1], self._offsets[:1], self._com))
            return
        self._loc_in[:, 0] = torch.from_numpy(localization_crops_unchecked(
            self._h_depth, self._h_boxes[:1].astype(np.int64), self._h_offsets[:1].astype(np.int64),
            self._h_com[None], self.crop, self.grid.cube_mm, self.intrinsics))
        self._refs.copy_(self._refs_from(self._loc_in, self._com))

    def _localizer_refs(self, depth, boxes, offsets, com):
        """LocalizationNet's reference point ``(1, 3)`` float64 of the frame staged in the tensors
        ``depth``, ``boxes`` and ``offsets`` (int32) around the centre ``com``: the crop of
        localization_crops, in torch (the form ``compile_mode`` compiles on CUDA)."""
        crop = localization_crops_unchecked(depth, boxes.long(), offsets.long(), com, self.crop, self.grid.cube_mm,
                                            self.intrinsics)
        return self._refs_from(crop.to(torch.float32).reshape(1, 1, self.crop, self.crop), com)

    def _refs_from(self, crop, com):
        offset = self.localizer(crop)  # float32 (1, 3), as refine_refs computes it
        return com + offset.double() * (self.grid.cube_mm / 2.0)  # offsets_to_refs, in float64

    def _voxelize(self) -> None:
        if self.voxelizer == "cpp":
            from fastv2c.voxel.cpp import voxelize_depth
            n = int(self._h_offsets[1])
            voxelize_depth(self._h_depth[:n], self._h_boxes[:1], self._h_offsets[:2], self._refs.numpy(), None,
                           out=self._vox_np, grid=self.grid, intrinsics=self.intrinsics, threads=self.threads)
            return
        from fastv2c.voxel.warp import launch_ragged
        from fastv2c.voxel.torch_spec import affine_maps_torch, pack_affine_torch
        affine = pack_affine_torch(*affine_maps_torch(self._refs, None, self.grid))
        launch_ragged(self._depth, self._offsets, self._boxes, affine, self._vox, self.grid.grid, self.intrinsics,
                      self._flag)

    def _network(self, eager: bool = False) -> None:
        if self.engine is not None:
            self._res_joints.copy_(torch.from_numpy(self.engine(self._vox_np)).reshape(-1))
            self._res_refs.copy_(self._refs.reshape(-1))
            return
        if self.predictor.gather_stem:  # the stem reads the float32/uint8 occupancy as it is
            x = self.predictor._prepare(self._vox)
        else:
            x = self._vox.to(self.dtype).contiguous(memory_format=self.predictor.memory_format)
        with cudnn_autotune(self.predictor.cudnn_benchmark):
            y = (self.predictor.net if eager else self.predictor.forward)(x)
        if self.device.type == "cuda":  # the exact inverse in the graph: the host only reads mm back
            y = identity_inverse_torch(y.reshape(1, -1, 3), self._refs, self.grid)
        self._res_joints.copy_(y.reshape(-1))
        self._res_refs.copy_(self._refs.reshape(-1))
        gathers = self.predictor._gathers()
        fixed = [m.overflow for m in gathers if m.capacity is not None]
        if fixed:  # a device sum: no host sync inside the graph
            self._res_left_out.copy_(torch.stack(fixed).sum(0))
        elif gathers:  # listing every tile (a re-run): none left out
            self._res_left_out.zero_()

    def _device_stages(self) -> dict:
        """The stages after the upload, in order, by their names in :data:`STAGES`."""
        first = {"com": self._centre_on_device} if self.centre == "device" else {}
        return {**first, "localize": self._localize, "voxelize": self._voxelize, "network": self._network}

    def _warm_up(self) -> None:
        """Run the device stages on a side stream (Warp loads its module, cuDNN picks algorithms)."""
        # One valid pixel (a device centre of mass needs one; it then becomes the com, one voxel set; the
        # staged host com puts it far outside the cube).
        self._h_com[:] = (0.0, 0.0, 400.0)
        self._h_boxes[0] = (0, 0, 1, 1)
        self._h_offsets[:2] = (0, 1)
        self._h_depth[0] = 400.0
        self._dev.copy_(self._stage)
        self._side = torch.cuda.Stream(self.device)
        self._side.wait_stream(torch.cuda.current_stream(self.device))
        with torch.no_grad(), torch.cuda.stream(self._side):
            for _ in range(3):
                for stage in self._device_stages().values():
                    stage()
        torch.cuda.current_stream(self.device).wait_stream(self._side)
        torch.cuda.synchronize(self.device)

    def _capture(self) -> None:
        """One CUDA graph per device stage (a timed frame records events between them), and one of all
        of them with the copy back (an untimed frame: one launch)."""
        graphs = []
        try:
            with torch.no_grad():
                for stage in self._device_stages().values():
                    g = torch.cuda.CUDAGraph()
                    with torch.cuda.graph(g, stream=self._side):
                        stage()
                    graphs.append(g)
        except Exception as exc:  # a stage that cannot be captured: run eagerly, and say so
            warnings.warn(f"CUDA graph capture failed ({type(exc).__name__}: {exc}); running the device stages "
                          "eagerly", stacklevel=3)
            torch.cuda.synchronize(self.device)
            return
        self._graph_list, self._whole = graphs, self._capture_whole()
        self.graphs = True

    def _capture_whole(self):
        """The graph of every device stage and the copy back, or ``None`` (with a warning) if it cannot be
        captured (the per-stage graphs then serve untimed frames too)."""
        whole = torch.cuda.CUDAGraph()
        try:
            with torch.no_grad(), torch.cuda.graph(whole, stream=self._side):
                for stage in self._device_stages().values():
                    stage()
                self._h_result.copy_(self._result, non_blocking=True)
        except Exception as exc:
            warnings.warn(f"CUDA graph capture of the whole frame failed ({type(exc).__name__}: {exc}); replaying "
                          "the stages' graphs one by one", stacklevel=4)
            torch.cuda.synchronize(self.device)
            return None
        return whole

    # ------------------------------------------------------------------------------- host stages

    def _check_image(self, image) -> np.ndarray:
        img = check.check_depth("depth", image)
        h, w = self.intrinsics.height, self.intrinsics.width
        if img.shape != (h, w):
            raise ValueError(f"depth must be one full {h} x {w} image (H, W) = ({h}, {w}), got shape {img.shape}")
        return img

    def _segment(self, img: np.ndarray):
        """``(flat crop, box (4,) int64)`` of the hand; depth values checked there."""
        flat, boxes, _ = pipeline.segment(img[None], self.grid.cube_mm, threads=self.threads)
        return flat, boxes[0]

    def _centre(self, flat: np.ndarray, box: np.ndarray) -> np.ndarray:
        offsets = np.array([0, flat.size], np.int64)
        return pipeline.centre_of_mass(flat, box[None], offsets, self.intrinsics, self.grid.cube_mm, threads=1)[0]

    def _stage_host(self, flat: np.ndarray, box: np.ndarray) -> float:
        """Centre of mass (unless the device computes it) and the staging buffer (com, box, depth crop)
        of one segmented hand; returns the ``perf_counter`` time after the centre of mass."""
        if self.centre == "host":
            self._h_com[:] = self._centre(flat, box)
        t = time.perf_counter()
        n = flat.size
        self._h_boxes[0] = box
        self._h_offsets[1] = n
        self._h_depth[:n] = flat  # uint16 widens exactly to float32
        return t

    # ----------------------------------------------------------------------------------- predict

    def _check_segmented(self, segmented):
        """``(flat crop, box)`` a caller segmented (the live tracker, with the same segmentation), checked."""
        try:
            flat, box = segmented
        except (TypeError, ValueError):
            raise ValueError("segmented must be a (crop, box) pair as fastv2c.voxel.segment_hands gives one frame's "
                             f"crop and box; got {type(segmented).__name__}") from None
        flat = check.check_depth("segmented crop", flat).reshape(-1)
        box = np.asarray(box, np.int64).reshape(-1)
        h, w = self.intrinsics.height, self.intrinsics.width
        if box.size != 4 or not (0 <= box[0] < box[2] <= w and 0 <= box[1] < box[3] <= h):
            raise ValueError(f"segmented box must be (left, top, right, bottom) inside the {w} x {h} image, got "
                             f"{box.tolist()}")
        if flat.size != (box[2] - box[0]) * (box[3] - box[1]):
            raise ValueError(f"segmented crop has {flat.size} pixels but its box {box.tolist()} holds "
                             f"{(box[2] - box[0]) * (box[3] - box[1])}")
        check.check_depth_values("segmented crop", flat)
        if not np.any(flat > 0):
            raise ValueError("segmented crop has no valid (non-zero) depth pixel")
        return flat, box

    @torch.no_grad()
    def predict(self, image, timings: dict | None = None, *, segmented=None) -> np.ndarray:
        """Joints ``(21, 3)`` float32 mm (camera coordinates) of one full depth image.

        Args:
            image: ``(H, W)`` float32 or uint16 depth in mm in host memory (0 = no data), H x W the
                model's camera (320 x 240 for MSRA). NaN, inf, negative or all-zero images are errors.
            timings: optional dict, filled with the milliseconds of each of :data:`STAGES` and
                ``"total"`` (on CUDA the device stages are timed with CUDA events, which adds a
                little host work; leave it ``None`` when timing the total).
            segmented: ``(crop, box)``: the hand already segmented from this frame by
                :func:`fastv2c.voxel.segment_hands` (``crop`` the box's pixels, 0 off the hand), so
                the frame is not segmented twice; ``image`` is then not read (pass ``None``).
        """
        t0 = time.perf_counter()
        if segmented is None:
            flat, box = self._segment(self._check_image(image))
        else:
            flat, box = self._check_segmented(segmented)
        t1 = time.perf_counter()
        t2 = self._stage_host(flat, box)
        n = flat.size
        t3 = time.perf_counter()
        if self.device.type == "cuda":
            mm, marks = self._run_cuda(n, timings is not None)
            t4 = time.perf_counter()
            check.check_finite("network output", mm)  # (mm is finite exactly where the output is)
            joints = mm.astype(np.float32)
        else:
            marks = []
            for stage in self._device_stages().values():
                stage()
                if stage == self._network:  # a fixed-capacity gather stem (asked for on the CPU too)
                    self._all_tiles_if_left_out(self._res_left_out.item())
                marks.append(time.perf_counter())
            y, ref = self._res_joints.numpy().reshape(-1, 3), self._res_refs.numpy()
            t4 = time.perf_counter()
            joints = pipeline.to_millimetres(y[None], ref[None], self.grid)[0].astype(np.float32)
        t5 = time.perf_counter()
        if timings is not None:
            self._fill_timings(timings, (t0, t1, t2, t3, t4, t5), marks)
        return joints

    def _fill_timings(self, timings: dict, t: tuple, marks) -> None:
        """:meth:`predict`'s ``timings`` (ms) from its host times ``t`` and the device stages' ``marks``
        (CUDA events around the upload, each stage and the download; on the CPU, host times after each stage)."""
        t0, t1, t2, t3, t4, t5 = t
        ms = 1e3
        names = tuple(self._device_stages()) + ("download",)
        if self.device.type == "cuda":  # host staging counts as upload
            upload = (t3 - t2) * ms + marks[0].elapsed_time(marks[1])
            device = {name: marks[a].elapsed_time(marks[a + 1]) for a, name in enumerate(names, 1)}
            device["network"] += self._rerun_ms  # a network stage run again with every tile (host-timed)
        else:
            upload = (t3 - t2) * ms
            times = (t3,) + tuple(marks) + (t4,)  # (a re-run of the network stage falls inside its marks)
            device = {name: (b - a) * ms for name, a, b in zip(names, times, times[1:])}
        # A device centre of mass adds its stage to the host's part of "com".
        timings.update(device, segment=(t1 - t0) * ms, com=(t2 - t1) * ms + device.get("com", 0.0), upload=upload,
                       inverse=(t5 - t4) * ms, total=(t5 - t0) * ms)
        # A split engine's parts (the torch first block, the engine's tail), within "network".
        timings.update({f"network_{k}": v for k, v in getattr(self.engine, "last_ms", {}).items()})

    def _run_cuda(self, n: int, timed: bool):
        stream = torch.cuda.current_stream(self.device)
        ev = self._events if timed else None
        if ev:
            ev[0].record(stream)
        used = self._depth_at + 4 * n
        self._dev[:used].copy_(self._stage[:used], non_blocking=True)
        if ev:
            ev[1].record(stream)
        if self.graphs and not ev and self._whole is not None:
            self._whole.replay()  # the stages and the copy back
        else:
            runs = [g.replay for g in self._graph_list] if self.graphs else self._device_stages().values()
            for i, run in enumerate(runs):
                run()
                if ev:
                    ev[2 + i].record(stream)
            self._h_result.copy_(self._result, non_blocking=True)
        if ev:
            ev[-1].record(stream)
        stream.synchronize()
        res = self._h_result.numpy()
        j = self.joints * 3
        if self._all_tiles_if_left_out(res[j + 3]):
            self._h_result.copy_(self._result)
            res = self._h_result.numpy()
        return res[:j].reshape(-1, 3), ev

    def _all_tiles_if_left_out(self, left_out) -> bool:
        """Run the network stage again, eagerly with every tile, when the fixed-capacity gather stem left
        ``left_out`` tiles near the hand out (its output is then wrong); its milliseconds in ``_rerun_ms``."""
        self._rerun_ms = 0.0
        if not left_out > 0:
            return False
        t = time.perf_counter()
        with self.predictor.all_tiles():
            self._network(eager=True)  # compiled code would recompile for the listing stem
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        self._rerun_ms = (time.perf_counter() - t) * 1e3
        return True
