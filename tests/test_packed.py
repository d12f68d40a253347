"""Bit-packed cropped mattes (deepfuse.packed) against a plain numpy threshold and the voxeliser."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import deepfuse as df
from deepfuse.errors import ArgumentError, ShapeError
from deepfuse.packed import PackedMatte, pack_matte, unpack_matte


@st.composite
def mattes(draw):
    h = draw(st.integers(1, 40))
    w = draw(st.integers(1, 53))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    kind = draw(st.sampled_from(["noise", "blob", "empty", "full", "pixel"]))
    m = np.zeros((h, w), np.uint8)
    if kind == "noise":
        m = rng.integers(0, 256, (h, w), dtype=np.uint8)
    elif kind == "blob":
        y, x = rng.integers(0, h), rng.integers(0, w)
        m[y : y + rng.integers(1, 9), x : x + rng.integers(1, 9)] = 200
    elif kind == "full":
        m[:] = 255
    elif kind == "pixel":
        m[rng.integers(0, h), rng.integers(0, w)] = 128
    return m


@given(mattes(), st.sampled_from([0.0, 0.3, 0.5, 1.0]), st.integers(0, 5))
def test_unpack_is_the_thresholded_matte(m, threshold, margin):
    p = pack_matte(m, threshold, margin)
    want = m >= np.ceil(threshold * 255 - 1e-9)
    np.testing.assert_array_equal(unpack_matte(p), want)
    assert p.image_size == (m.shape[1], m.shape[0])
    if want.any():
        ys, xs = np.nonzero(want)
        # the crop is the bounding box plus the margin, clipped to the image
        assert p.x0 == max(xs.min() - margin, 0) and p.y0 == max(ys.min() - margin, 0)
        assert p.x0 + p.w == min(xs.max() + 1 + margin, m.shape[1])
        assert p.y0 + p.h == min(ys.max() + 1 + margin, m.shape[0])
    else:
        assert p.w == p.h == 0


def test_bit_layout_is_big_endian_along_rows():
    m = np.zeros((3, 20), np.uint8)
    m[1, 5] = m[1, 14] = 255
    p = pack_matte(m, 0.5, margin=0)
    assert (p.x0, p.y0, p.w, p.h) == (5, 1, 10, 1)
    # column 5 -> crop column 0 -> bit 7 of byte 0; column 14 -> crop column 9 -> bit 6 of byte 1
    assert p.bits.tolist() == [[0b1000_0000, 0b0100_0000]]


def test_voxelising_the_unpacked_matte_matches_the_original():
    cam = df.Camera(
        name="c",
        K=[[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]],
        R=np.eye(3),
        t=[0.0, 0.0, 3000.0],
        image_size=(160, 120),
    )
    rng = np.random.default_rng(3)
    m = np.zeros((120, 160), np.uint8)
    m[30:90, 50:110] = rng.integers(0, 256, (60, 60), dtype=np.uint8)
    grid = df.VoxelGrid(center=[0.0, 0.0, 0.0], resolution=16, voxel_size=40.0)
    want = df.multi_channel_volume([m], [cam], grid, threshold=0.5)
    got = df.multi_channel_volume([unpack_matte(pack_matte(m, 0.5))], [cam], grid, threshold=0.5)
    assert want.any()
    np.testing.assert_array_equal(got, want)


def test_bad_inputs_are_named():
    with pytest.raises(ShapeError, match="2-D"):
        pack_matte(np.zeros(5, np.uint8))
    with pytest.raises(ArgumentError, match="margin"):
        pack_matte(np.zeros((2, 2), np.uint8), margin=-1)
    with pytest.raises(ArgumentError, match="threshold"):
        pack_matte(np.zeros((2, 2), np.uint8), threshold=2)
    with pytest.raises(ArgumentError, match="outside the image"):
        PackedMatte(np.zeros((1, 1), np.uint8), 5, 0, 4, 1, 8, 8)
    with pytest.raises(ShapeError, match="does not match the crop"):
        PackedMatte(np.zeros((1, 2), np.uint8), 0, 0, 4, 1, 8, 8)
