"""The CPU engines' sparse first blocks: the C++ kernel ``sparse_conv`` and its row helpers against
NumPy on random inputs (hypothesis) and every bad input, and :class:`SparseFront` against the dense
folded layers on sparse, face-touching, empty and dense grids, over sequences of calls (each call
must restore what the previous one wrote)."""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from fastv2c.voxel.sparse_conv import (conv_taps, conv_weight, copy_rows, dilate, flat_nonzero, max_rows,
                                         sparse_conv, vectorized)
from fastv2c.runtime.sparse_front import SparseFront
from fastv2c.testing import random_folded_net


def _reference(volume, rows, taps, weight, bias, start=None, relu=False):
    flat = volume.reshape(-1, volume.shape[-1]).astype(np.float64)
    out = np.einsum("mti,tio->mo", flat[rows[:, None] + taps[None, :]], weight.astype(np.float64))
    if bias is not None:
        out += bias
    if start is not None:
        out += start
    return np.maximum(out, 0) if relu else out


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2 ** 31), side=st.integers(3, 9), cin=st.sampled_from([1, 3, 16, 32]),
       cout=st.sampled_from([5, 8, 16, 32, 48]), one_tap=st.booleans(), bias=st.booleans(), relu=st.booleans(),
       accumulate=st.booleans(), scatter=st.booleans(), threads=st.sampled_from([1, 2, 3]))
def test_sparse_conv_is_the_convolution_at_the_listed_rows(seed, side, cin, cout, one_tap, bias, relu, accumulate,
                                                          scatter, threads):
    rng = np.random.default_rng(seed)
    p = side + 2
    volume = np.zeros((p, p, p, cin), np.float32)
    volume[1:-1, 1:-1, 1:-1] = rng.normal(size=(side, side, side, cin)) * (rng.random((side, side, side, 1)) < 0.6)
    inner = np.stack(np.meshgrid(*[np.arange(1, p - 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    pick = inner[rng.random(len(inner)) < 0.5]
    rows = (pick[:, 0] * p * p + pick[:, 1] * p + pick[:, 2]).astype(np.int64)
    taps = np.zeros(1, np.int64) if one_tap else conv_taps((p, p, p))
    weight = rng.normal(size=(taps.size, cin, cout)).astype(np.float32)
    b = rng.normal(size=cout).astype(np.float32) if bias else None
    start = rng.normal(size=(rows.size, cout)).astype(np.float32)
    want = _reference(volume, rows, taps, weight, b, start if accumulate else None, relu)
    if scatter:  # outputs written at rows of a volume instead of one after another
        out = np.full((p ** 3, cout), 7.0, np.float32)
        out[rows] = start
        sparse_conv(volume, rows, taps, weight, b, out, out_rows=rows, accumulate=accumulate, relu=relu,
                    threads=threads)
        got = out[rows]
        untouched = np.setdiff1d(np.arange(p ** 3), rows)
        assert np.all(out[untouched] == 7.0)
    else:
        got = sparse_conv(volume, rows, taps, weight, b, start.copy(), accumulate=accumulate, relu=relu,
                          threads=threads)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * max(1.0, float(np.abs(want).max(initial=0))))
    again = sparse_conv(volume, rows, taps, weight, b, start.copy(), accumulate=accumulate, relu=relu, threads=1)
    if not scatter:
        assert np.array_equal(got, again)  # one order of summation whatever the threads


def test_sparse_conv_equals_torchs_convolution():
    rng = np.random.default_rng(0)
    conv = torch.nn.Conv3d(16, 32, 3, padding=1)
    x = torch.from_numpy(rng.normal(size=(1, 16, 7, 7, 7)).astype(np.float32))
    with torch.no_grad():
        want = conv(x)[0].permute(1, 2, 3, 0).reshape(-1, 32).numpy()
    volume = np.zeros((9, 9, 9, 16), np.float32)
    volume[1:-1, 1:-1, 1:-1] = x[0].permute(1, 2, 3, 0).numpy()
    inner = np.stack(np.meshgrid(*[np.arange(1, 8)] * 3, indexing="ij"), -1).reshape(-1, 3)
    rows = (inner[:, 0] * 81 + inner[:, 1] * 9 + inner[:, 2]).astype(np.int64)
    weight, bias = conv_weight(conv)
    got = sparse_conv(volume, rows, conv_taps((9, 9, 9)), weight, bias, np.empty((rows.size, 32), np.float32))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def _good():
    volume = np.zeros((5, 5, 5, 4), np.float32)
    return dict(volume=volume, rows=np.array([31, 62], np.int64), taps=conv_taps((5, 5, 5)),
                weight=np.zeros((27, 4, 8), np.float32), bias=np.zeros(8, np.float32),
                out=np.zeros((2, 8), np.float32))


@pytest.mark.parametrize("change,error,match", [
    (dict(volume=np.zeros((5, 5, 5, 4))), TypeError, "in must have dtype float32"),
    (dict(volume=np.zeros((5, 5, 5, 8), np.float32)[..., ::2]), ValueError, "in must be C-contiguous"),
    (dict(rows=np.array([0, 62], np.int64)), ValueError, "rows \\+ taps reach row -31"),
    (dict(rows=np.array([31, 124], np.int64)), ValueError, "rows \\+ taps reach row 155, outside in's 125 rows"),
    (dict(rows=np.array([31, 62], np.int32)), TypeError, "rows must have dtype int64"),
    (dict(weight=np.zeros((27, 3, 8), np.float32)), ValueError, "weight has the wrong shape"),
    (dict(weight=np.zeros((9, 4, 8), np.float32)), ValueError, "weight has the wrong shape"),
    (dict(bias=np.zeros(7, np.float32)), ValueError, "bias has the wrong shape"),
    (dict(out=np.zeros((3, 8), np.float32)), ValueError, "out has the wrong shape"),
    (dict(out=np.zeros((2, 8))), TypeError, "out must be float32"),
    (dict(threads=0), ValueError, "threads must be a positive integer"),
    (dict(out_rows=np.array([0, 2], np.int64)), ValueError, "out_rows reach row 2, outside out's 2 rows"),
    (dict(out_rows=np.array([0], np.int64)), ValueError, "out_rows has the wrong shape"),
])
def test_sparse_conv_refuses_bad_input_by_name(change, error, match):
    args = {**_good(), **change}
    kwargs = {k: args.pop(k) for k in ("out_rows", "threads") if k in args}
    with pytest.raises(error, match=match):
        sparse_conv(**args, **kwargs)


def test_sparse_conv_refuses_a_read_only_out():
    args = _good()
    args["out"].setflags(write=False)
    with pytest.raises(ValueError, match="out must be writeable"):
        sparse_conv(**args)


def test_row_helpers_match_numpy_and_check_their_rows():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(40, 6)).astype(np.float32)
    rows = rng.integers(0, 40, 24).astype(np.int64)
    dst = np.zeros((10, 6), np.float32)
    dst_rows = np.array([9, 0, 4], np.int64)
    max_rows(src, rows, 8, dst, dst_rows)
    np.testing.assert_array_equal(dst[dst_rows], src[rows].reshape(3, 8, 6).max(axis=1))
    assert np.all(dst[[1, 2, 3, 5, 6, 7, 8]] == 0)
    with pytest.raises(ValueError, match="rows must hold group"):
        max_rows(src, rows[:-1], 8, dst, dst_rows)
    with pytest.raises(ValueError, match="outside dst's 10 rows"):
        max_rows(src, rows, 8, dst, np.array([9, 0, 10], np.int64))
    copy = np.zeros_like(src)
    copy_rows(src, copy, np.array([3, 7], np.int64))
    assert np.array_equal(copy[[3, 7]], src[[3, 7]]) and np.count_nonzero(np.delete(copy, [3, 7], 0)) == 0
    with pytest.raises(ValueError, match="outside src's 40 rows"):
        copy_rows(src, copy, np.array([40], np.int64))
    with pytest.raises(ValueError, match="same shape"):
        copy_rows(src, np.zeros((39, 6), np.float32), np.array([0], np.int64))
    for x in (np.zeros(1000, np.float32), (rng.random(1003) < 0.02).astype(np.uint8),
              rng.normal(size=(7, 11, 13)).astype(np.float32) * (rng.random((7, 11, 13)) < 0.1)):
        assert np.array_equal(flat_nonzero(x), np.flatnonzero(x))
    with pytest.raises(TypeError, match="x must be float32 or uint8"):
        flat_nonzero(np.zeros(4, np.int16))


def test_dilate_grows_by_the_cube():
    m = np.zeros((6, 6, 6), bool)
    m[0, 0, 0] = m[3, 4, 5] = True
    want = np.zeros_like(m)
    for z, y, x in np.argwhere(m):
        want[max(z - 2, 0):z + 3, max(y - 2, 0):y + 3, max(x - 2, 0):x + 3] = True
    assert np.array_equal(dilate(m, 2), want)


def _grids(grid, seed):
    rng = np.random.default_rng(seed)
    faces = np.zeros((grid,) * 3, np.float32)
    faces[0, 0, 0] = faces[-1, -1, -1] = faces[0, grid // 2, -1] = faces[grid // 3, -1, 2] = 1
    blob = np.zeros((grid,) * 3, np.float32)
    c = grid // 2
    blob[c - 3:c + 2, c - 4:c + 3, c - 1:c + 1] = 1
    return {"sparse": (rng.random((grid,) * 3) < 0.01).astype(np.float32), "faces": faces, "blob": blob,
            "empty": np.zeros((grid,) * 3, np.float32), "dense": (rng.random((grid,) * 3) < 0.5).astype(np.float32)}


def _dense_front(net, x):
    with torch.no_grad():
        y = net.trunk[1](net.trunk[0](net.stem(torch.from_numpy(x).double()[None, None])))
    return y[0].permute(1, 2, 3, 0).numpy()


@pytest.mark.parametrize("grid,threads", [(8, 1), (16, 2), (24, 3), (40, 2)])
def test_sparse_front_is_the_dense_layers_over_a_sequence_of_grids(grid, threads):
    net = random_folded_net(grid)
    front = SparseFront(net.stem, net.trunk[0], grid, threads=threads)
    net = net.double()
    grids = _grids(grid, grid)
    # Each order repeats grids, so every call starts from what another call left behind.
    for name in ["sparse", "faces", "blob", "sparse", "empty", "dense", "faces", "blob", "empty"]:
        got = front(grids[name])
        want = _dense_front(net, grids[name])
        assert got.shape == (grid // 4,) * 3 + (32,) and got.dtype == np.float32, name
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * float(np.abs(want).max()), err_msg=name)
        assert (front.changed == 0.0) == (name == "empty") and front.changed <= 1.0, name


def test_sparse_front_on_the_papers_grid_and_uint8_occupancy():
    grid = 88
    net = random_folded_net(grid, seed=3)
    front = SparseFront(net.stem, net.trunk[0], grid, threads=2)
    x = _grids(grid, 5)["blob"]
    want = _dense_front(net.double(), x)
    for occupancy in (x, x.astype(np.uint8), x[None, None]):
        got = front(occupancy)
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4 * float(np.abs(want).max()))
    assert 0.0 < front.changed < 0.1


def test_sparse_front_checks_its_input():
    net = random_folded_net(16)
    front = SparseFront(net.stem, net.trunk[0], 16)
    with pytest.raises(ValueError, match=r"x must have shape \(16, 16, 16\) or \(1, 1, 16, 16, 16\)"):
        front(np.zeros((1, 16, 16, 16), np.float32))
    with pytest.raises(ValueError, match="grid must be a multiple of 4"):
        SparseFront(net.stem, net.trunk[0], 18)


def test_the_kernel_reports_its_instruction_set():
    assert isinstance(vectorized(), bool)
