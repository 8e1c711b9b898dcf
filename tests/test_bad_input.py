"""Bad input to every back end (conftest's ``backend``: numpy, cpp, warp-cpu, warp-cuda): a
ValueError/TypeError naming the argument, never a crash.

The last tests fuzz: hypothesis feeds malformed arguments (wrong dtypes, shapes, NaNs, junk
objects) to both back ends and to the raw native module; only ValueError/TypeError may come
out, and when both back ends accept an input they must agree.
"""

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fastv2c.voxel import _core
from fastv2c.voxel import cpp as _cpp
from fastv2c.voxel import reference
from fastv2c.spec import MSRA_INTRINSICS, VoxelGrid
from fastv2c.testing import msra_like_batch

GRID = VoxelGrid(grid=8)
CAMERA = tuple(float(c) for c in MSRA_INTRINSICS.pixel_constants())


def _batch():
    b = msra_like_batch(3, seed=77)
    return dict(depth=b.depth, boxes=b.boxes, offsets=b.offsets, refs=b.refs, aug=None)


def _voxelize(backend, args, out=None):
    depth = args["depth"]
    if backend.device is not None and isinstance(depth, np.ndarray) and depth.dtype in (np.float32, np.uint16):
        depth = backend.depth(depth)  # Warp takes tensors on its device; other types test its own conversion
    return backend.module.voxelize_depth(depth, args["boxes"], args["offsets"], args["refs"], args["aug"], out,
                                         grid=GRID)


def _with(**changes):
    args = _batch()
    args.update(changes)
    return args


def _depth_with(index, value):
    d = _batch()["depth"].copy()
    d[index] = value
    return d


B = _batch()
CASES = [
    # (argument changes, exception, words the message must hold)
    (dict(depth=B["depth"].astype(np.int32)), TypeError, "depth must be float32 or uint16"),
    (dict(depth=B["depth"].astype(np.float64) + 0.1), TypeError, "depth has float64 values"),
    (dict(depth=B["depth"].reshape(1, -1)), ValueError, "depth must be the flat"),
    (dict(depth=_depth_with(5000, np.nan)), ValueError, "frame 0, pixel 5000"),
    (dict(depth=_depth_with(int(B["offsets"][2]) + 3, np.inf)), ValueError, "frame 2, pixel 3"),
    (dict(depth=_depth_with(int(B["offsets"][1]), -2.0)), ValueError, "found -2.0 at frame 1, pixel 0"),
    (dict(depth=B["depth"][:-1]), ValueError, "offsets[-1] must equal depth.size"),
    (dict(boxes=B["boxes"][:, :3]), ValueError, "boxes must have shape"),
    (dict(boxes=B["boxes"] + 0.5), TypeError, "boxes must hold integers"),
    (dict(boxes=B["boxes"] + [[300, 0, 300, 0], [0, 0, 0, 0], [0, 0, 0, 0]]), ValueError, "boxes[0]"),
    (dict(boxes=B["boxes"] * [[1, 1, 1, 1], [1, 1, 1, 1], [-1, 1, 1, 1]]), ValueError, "boxes[2]"),
    (dict(boxes=B["boxes"][:, [2, 1, 0, 3]]), ValueError, "boxes[0]"),
    (dict(boxes=B["boxes"] + [[0, 0, 1, 0], [0, 0, 0, 0], [0, 0, 0, 0]]), ValueError, "frame 0: offsets give"),
    (dict(offsets=B["offsets"][:-1]), ValueError, "offsets must have shape (N + 1,)"),
    (dict(offsets=B["offsets"] + 1), ValueError, "offsets[0] must be 0"),
    (dict(offsets=B["offsets"][[0, 2, 1, 3]]), ValueError, "offsets must be non-decreasing"),
    (dict(offsets=B["offsets"].astype(np.float64) + 0.5), TypeError, "offsets must hold integers"),
    (dict(refs=B["refs"][:2]), ValueError, "refs must have shape (3, 3)"),
    (dict(refs=np.where(np.eye(3, dtype=bool), np.nan, B["refs"])), ValueError, "refs must be finite"),
    (dict(refs="junk"), TypeError, "refs must be numeric"),
    (dict(aug=np.ones((3, 4))), ValueError, "aug must have shape (3, 5)"),
    (dict(aug=np.array([[1, 0, 0, 0, 0], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0]], float)), ValueError, "aug[1, 0] (scale)"),
    (dict(aug=np.array([[1, np.inf, 0, 0, 0]] * 3)), ValueError, "aug must be finite"),
    (dict(depth=None), TypeError, "depth"),
    (dict(boxes=None), TypeError, "boxes is required"),
]


@pytest.mark.parametrize("changes,exc,words", CASES, ids=[c[2][:30] for c in CASES])
def test_bad_arguments_named(backend, changes, exc, words):
    with pytest.raises(exc) as info:
        _voxelize(backend, _with(**changes))
    assert words in str(info.value)


OUT_CASES = [
    (np.zeros((3, 1, 8, 8, 7), np.uint8), ValueError, "out must have shape (3, 1, 8, 8, 8)"),
    (np.zeros((2, 1, 8, 8, 8), np.uint8), ValueError, "out must have shape"),
    (np.zeros((3, 1, 8, 8, 8), np.int16), TypeError, "out must be uint8 or float32"),
    (np.zeros((3, 1, 8, 8, 8), np.float64), TypeError, "out must be uint8 or float32"),
    (np.zeros((3, 1, 8, 8, 16), np.uint8)[..., ::2], ValueError, "C-contiguous"),
    (np.zeros((8, 8, 8, 1, 3), np.uint8).T, ValueError, "C-contiguous"),
    ([[0]], TypeError, "out must be a numpy.ndarray"),
]


@pytest.mark.parametrize("out,exc,words", OUT_CASES, ids=[f"out{i}" for i in range(len(OUT_CASES))])
def test_bad_out(host_backend, out, exc, words):
    with pytest.raises(exc) as info:
        _voxelize(host_backend, _batch(), out)
    assert words in str(info.value)


def test_read_only_out(host_backend):
    out = np.zeros((3, 1, 8, 8, 8), np.uint8)
    out.flags.writeable = False
    with pytest.raises(ValueError, match="writeable"):
        _voxelize(host_backend, _batch(), out)


@pytest.mark.parametrize("threads", [0, -1, 1.5, True, "2"])
def test_bad_threads(threads):
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        _cpp.voxelize_depth(B["depth"], B["boxes"], B["offsets"], B["refs"], threads=threads)


def test_empty_frame_reference_point_named(backend):
    d = _batch()["depth"].copy()
    d[B["offsets"][1]:B["offsets"][2]] = 0
    with pytest.raises(ValueError, match="frame 1 has no valid"):
        backend.module.reference_points(backend.depth(d), B["boxes"], B["offsets"])


@pytest.mark.parametrize("cube", [0.0, -5.0, np.nan, "x"])
def test_bad_cube(cube):
    with pytest.raises((ValueError, TypeError), match="cube_mm"):
        _cpp.reference_points(B["depth"], B["boxes"], B["offsets"], cube_mm=cube)


def test_native_module_guards_itself():
    """Direct calls that skip the Python checks still get ValueError/TypeError from the C++ side."""
    depth, boxes, offsets = B["depth"], B["boxes"], B["offsets"]
    affine = np.zeros((3, 12), np.float32)
    out = np.zeros((3, 8, 8, 8), np.uint8)
    bad_off = offsets.copy()
    bad_off[1] += 1
    with pytest.raises(ValueError, match="offsets do not match"):
        _core.voxelize(depth, boxes, bad_off, affine, out, 8, CAMERA, 1)
    with pytest.raises(ValueError, match="out has"):
        _core.voxelize(depth, boxes, offsets, affine, out[:2], 8, CAMERA, 1)
    with pytest.raises(TypeError, match="affine must have dtype float32"):
        _core.voxelize(depth, boxes, offsets, affine.astype(np.float64), out, 8, CAMERA, 1)
    with pytest.raises(ValueError, match="affine has the wrong shape"):
        _core.voxelize(depth, boxes, offsets, affine[:2], out, 8, CAMERA, 1)
    with pytest.raises(TypeError, match="boxes must have dtype int64"):
        _core.occupied_indices(depth, boxes.astype(np.int32), offsets, affine, 8, CAMERA, 1)
    with pytest.raises(ValueError, match="C-contiguous"):
        _core.voxelize(depth, boxes, offsets, affine, np.zeros((3, 8, 8, 16), np.uint8)[..., ::2], 8, CAMERA, 1)
    with pytest.raises(ValueError, match="grid"):
        _core.voxelize(depth, boxes, offsets, affine, out, 0, CAMERA, 1)
    huge = boxes.copy()
    huge[0] = [0, 0, 2 ** 32, 2 ** 32]  # area overflows int64 to 0: must not be believed
    with pytest.raises(ValueError, match="boxes\\[0\\]"):
        _core.reference_points(depth, huge, offsets, CAMERA, 200.0, 1)
    with pytest.raises(TypeError):
        _core.segment_hands(np.zeros((1, 4, 4), np.float64), 200.0, 1)


# ---- fuzz ----------------------------------------------------------------------------------------

JUNK = st.one_of(
    st.none(), st.integers(-5, 5), st.floats(allow_nan=True), st.text(max_size=3), st.just([[1, 2], [3]]),
    st.just(object()), st.lists(st.floats(-1e3, 1e3), max_size=6),
)


@st.composite
def arrays(draw):
    dtype = draw(st.sampled_from([np.float32, np.float64, np.uint16, np.int64, np.int32, np.int8, np.bool_,
                                  np.complex64, np.uint8]))
    shape = tuple(draw(st.lists(st.integers(0, 5), min_size=0, max_size=3)))
    values = draw(st.sampled_from(["zeros", "small", "huge", "nan", "neg"]))
    rng = np.random.default_rng(draw(st.integers(0, 1000)))
    base = {"zeros": np.zeros(shape), "small": rng.integers(0, 6, shape), "huge": rng.uniform(-1e30, 1e30, shape),
            "nan": np.full(shape, np.nan), "neg": -rng.integers(0, 6, shape)}[values]
    with np.errstate(all="ignore"):
        arr = np.asarray(base).astype(dtype)
    if arr.ndim >= 1 and arr.shape[-1] > 1 and draw(st.booleans()):
        arr = arr[..., ::2]  # non-contiguous
    return arr


def _mutate(draw, key, value):
    """A perturbation of one valid argument: junk, a random array, or a small edit of the real one."""
    kind = draw(st.sampled_from(["junk", "array", "edit", "keep"]))
    if kind == "junk":
        return draw(JUNK)
    if kind == "array":
        return draw(arrays())
    if kind == "edit" and value is not None:
        v = np.array(value, copy=True)
        if v.size:
            i = draw(st.integers(0, v.size - 1))
            flat = v.reshape(-1)
            new = draw(st.sampled_from([np.nan, np.inf, -1, 0, 10 ** 6, 2 ** 40, -(2 ** 40), 0.5]))
            with np.errstate(all="ignore"):
                try:
                    flat[i] = new
                except (OverflowError, ValueError):
                    flat[i] = 0
        return v
    return value


@st.composite
def malformed(draw):
    args = _batch()
    args["aug"] = np.array([[1.0, 0.1, 0, 0, 0]] * 3)
    keys = draw(st.lists(st.sampled_from(sorted(args)), min_size=1, max_size=3, unique=True))
    for k in keys:
        args[k] = _mutate(draw, k, args[k])
    return args


def _call(mod, fn, args):
    with np.errstate(all="ignore"):
        if fn == "voxelize_depth":
            return mod.voxelize_depth(args["depth"], args["boxes"], args["offsets"], args["refs"], args["aug"], grid=GRID)
        if fn == "occupied_indices":
            return mod.occupied_indices(args["depth"], args["boxes"], args["offsets"], args["refs"], args["aug"], grid=GRID)
        return mod.reference_points(args["depth"], args["boxes"], args["offsets"])


def _outcome(mod, fn, args):
    try:
        return "ok", _call(mod, fn, args)
    except (ValueError, TypeError) as exc:
        assert str(exc), "an error must say what was wrong"
        return "error", type(exc)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(args=malformed(), fn=st.sampled_from(["voxelize_depth", "occupied_indices", "reference_points"]))
def test_fuzz_only_value_or_type_errors(args, fn):
    ref_kind, ref_val = _outcome(reference, fn, args)
    cpp_kind, cpp_val = _outcome(_cpp, fn, args)
    assert ref_kind == cpp_kind, (ref_val, cpp_val)
    if ref_kind == "ok":  # accepted by both: no silent disagreement
        if fn == "occupied_indices":
            assert all(np.array_equal(a, b) for a, b in zip(ref_val, cpp_val))
        elif fn == "voxelize_depth":
            assert np.array_equal(ref_val, cpp_val)
        else:
            assert np.allclose(ref_val, cpp_val, atol=1e-6, rtol=0)


@settings(max_examples=150, deadline=None)
@given(depth=arrays(), boxes=arrays(), offsets=arrays(), affine=arrays(), out=arrays(),
       grid=st.integers(-2, 9), threads=st.integers(-1, 4))
def test_fuzz_native_module(depth, boxes, offsets, affine, out, grid, threads):
    """Random arrays straight into the native functions: errors only, no crash, no hang."""
    for call in (lambda: _core.voxelize(depth, boxes, offsets, affine, out, grid, CAMERA, threads),
                 lambda: _core.occupied_indices(depth, boxes, offsets, affine, grid, CAMERA, threads),
                 lambda: _core.reference_points(depth, boxes, offsets, CAMERA, 200.0, threads),
                 lambda: _core.segment_hands(depth, 200.0, threads)):
        try:
            call()
        except (ValueError, TypeError):
            pass
