"""deepfuse.volumes: behaviours of the Python wrappers of the Rust kernels (the threshold of a
single frame, float ranges, bool arguments, empty batches, capsule lengths). Expected values
are hand-computed from the values the tests plant."""

from __future__ import annotations

import numpy as np
import pytest

import deepfuse as df
from deepfuse.errors import ArgumentError, DTypeError
from deepfuse.volumes import _binary_frame
from test_matte_rule import CAMS, GRID


def test_binary_frame_thresholds_float_mattes_at_the_threshold_passed():
    """``_binary_frame`` (the Estimator's one read of a frame, for the hull and the voxeliser) turns a
    float matte into its foreground at the threshold it is given, ``value >= threshold``: a block of
    0.3 is foreground at 0.25 (and background at 0.5), a block of 0.2 is not; uint8 and bool
    mattes pass through as they are (the kernel thresholds uint8)."""
    h, w = CAMS[0].height, CAMS[0].width
    m = np.zeros((h, w), np.float32)
    m[10:20, 30:40] = 0.3
    m[40:50, 50:60] = 0.2
    u8 = np.full((h, w), 77, np.uint8)
    b = np.zeros((h, w), np.bool_)
    b[5, 6] = True
    out = _binary_frame([m, u8, b], "mattes", CAMS, 0.25)
    expected = np.zeros((h, w), np.bool_)
    expected[10:20, 30:40] = True  # 0.3 >= 0.25; 0.2 < 0.25
    assert out[0].dtype == np.bool_
    np.testing.assert_array_equal(out[0], expected)
    assert out[1] is u8 or np.array_equal(out[1], u8)
    np.testing.assert_array_equal(out[2], b)
    # at 0.5 neither block is foreground
    assert not _binary_frame([m, u8, b], "mattes", CAMS, 0.5)[0].any()


def test_probabilistic_visual_hull_refuses_a_float_matte_outside_the_unit_range():
    """A float matte with a value above 1 (a 0-255 matte stored as floats) is refused by the
    probabilistic visual hull with ArgumentError naming the camera's matte, as by the voxeliser;
    it must not be multiplied in as a "probability" of 255."""
    mattes = [np.zeros((c.height, c.width), np.float64) for c in CAMS]
    mattes[1][3, 4] = 255.0
    with pytest.raises(ArgumentError, match=r"mattes\[1\]: a floating-point matte must lie on \[0, 1\]"):
        df.probabilistic_visual_hull(mattes, CAMS, GRID)


@pytest.mark.parametrize("name", ["radius", "max_length"])
def test_bone_cylinders_refuses_a_bool_length(name):
    """``radius`` / ``max_length`` of :func:`deepfuse.bone_cylinders` take a number of mm; a bool
    (``True`` would be read as 1 mm) is a DTypeError naming the argument."""
    kw = {"radius": 10.0, "max_length": None, name: True}
    with pytest.raises(DTypeError, match=rf"^{name}: expected a number of mm, got True"):
        df.bone_cylinders(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), GRID, **kw)


def test_bone_cylinders_max_length_ends_the_capsule():
    """A bone from the corner voxel centre (-35, -35, -35) along +z in a grid of 8 voxels of 10 mm
    (centres -35, -25, ..., 35 mm), radius 1 mm: as a half-line it covers the 8 voxels of that
    column; with ``max_length`` 25 mm it ends at z = -10, so only the centres at z = -35, -25 and
    -15 are within 1 mm (the one at -5 is 5 mm past the end)."""
    g = df.VoxelGrid(center=(0.0, 0.0, 0.0), voxel_size=10.0, resolution=8)
    start, up = np.array([[-35.0, -35.0, -35.0]]), np.array([[0.0, 0.0, 1.0]])
    line = df.bone_cylinders(start, up, g, 1.0)
    capsule = df.bone_cylinders(start, up, g, 1.0, 25.0)
    assert np.argwhere(line[0]).tolist() == [[0, 0, k] for k in range(8)]
    assert np.argwhere(capsule[0]).tolist() == [[0, 0, 0], [0, 0, 1], [0, 0, 2]]


def test_an_empty_batch_is_uint8_of_the_grid_resolution():
    """A batch of no frames gives (0, K, R, R, R) volumes of the same dtype as any other batch,
    uint8 (K = 3 cameras, R = 16), for full and for packed mattes."""
    empty = np.zeros((0, len(CAMS), CAMS[0].height, CAMS[0].width), np.uint8)
    out = df.multi_channel_volume_batch(empty, CAMS, GRID)
    assert out.shape == (0, 3, 16, 16, 16) and out.dtype == np.uint8
    packed = df.multi_channel_volume_packed_batch([], CAMS, GRID)
    assert packed.shape == (0, 3, 16, 16, 16) and packed.dtype == np.uint8
