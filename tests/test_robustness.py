"""Property tests on every Rust entry point: arbitrary shapes, dtypes, NaN/inf, empty and huge
values give either a correct-looking result or a clean deepfuse exception, never a crash."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays

import deepfuse as df
from deepfuse import _ext

pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")

DTYPES = st.sampled_from([np.float64, np.float32, np.int64, np.int8, np.uint8, np.bool_, np.complex128])
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


def any_array(max_dims=4, max_side=5):
    return DTYPES.flatmap(
        lambda dt: arrays(
            dt,
            array_shapes(min_dims=0, max_dims=max_dims, min_side=0, max_side=max_side),
            elements=FLOATS.map(lambda x: x) if np.dtype(dt).kind in "fc" else None,
        )
    )


def call(fn, *args, **kwargs):
    try:
        return fn(*args, **kwargs)
    except df.DeepfuseError:
        return None


@given(any_array(), any_array())
def test_quaternion_functions_never_crash(a, b):
    for fn in (df.quat.conjugate, df.quat.normalize, df.quat.to_matrix):
        out = call(fn, a)
        if out is not None:
            assert np.all(np.isfinite(out))
    call(df.quat.multiply, a, b)
    call(df.quat.rotate, a, b)
    call(df.quat.from_matrix, a)


@given(
    any_array(max_dims=3),
    any_array(max_dims=3),
    st.floats(allow_nan=True, allow_infinity=True),
    st.one_of(st.none(), FLOATS),
)
def test_bone_cylinders_never_crash(starts, dirs, radius, max_length):
    grid = df.VoxelGrid(resolution=3, voxel_size=10.0)
    out = call(df.bone_cylinders, starts, dirs, grid, radius, max_length)
    if out is not None:
        assert out.dtype == np.uint8 and set(np.unique(out)) <= {0, 1}


@given(any_array(max_dims=3, max_side=6), st.floats(allow_nan=True, allow_infinity=True))
def test_mcv_never_crashes(mattes, threshold):
    cam = df.Camera(
        np.diag([5.0, 5.0, 1.0]) + [[0, 0, 2.5], [0, 0, 2.5], [0, 0, 0]], np.eye(3), [0, 0, 100.0], image_size=(6, 6)
    )
    grid = df.VoxelGrid(resolution=2, voxel_size=5.0)
    out = call(df.multi_channel_volume, mattes, [cam], grid, threshold)
    if out is not None:
        assert out.shape == (1, 2, 2, 2)
    call(df.probabilistic_visual_hull, mattes, [cam], grid)


@given(
    st.lists(FLOATS, min_size=0, max_size=30),
    st.lists(FLOATS, min_size=0, max_size=8),
)
def test_raw_bindings_validate_packed_records(cam_values, grid_values):
    """The private bindings check their own inputs too (no reliance on the Python layer)."""
    cam = np.array(cam_values, dtype=np.float64)
    grid = np.array(grid_values, dtype=np.float64)
    m = np.zeros((4, 4), np.uint8)
    call(
        _ext.mcv_batch,
        [m],
        [128],
        cam.reshape(1, -1) if cam.size else np.zeros((1, 0)),
        grid.reshape(1, -1) if grid.size else np.zeros((1, 0)),
    )
    call(_ext.project_points, cam, np.zeros((2, 3)))
    call(_ext.bone_cylinders, np.zeros((1, 3)), np.ones((1, 3)), grid, 1.0)


def test_huge_values_are_handled():
    cam = df.Camera(np.diag([5.0, 5.0, 1.0]), np.eye(3), [0, 0, 1e300], image_size=(4, 4))
    grid = df.VoxelGrid(center=(1e15, -1e15, 0), resolution=2, voxel_size=1e10)
    assert df.multi_channel_volume([np.full((4, 4), 255, np.uint8)], [cam], grid).shape == (1, 2, 2, 2)
    assert df.bone_cylinders([[1e300, 0, 0]], [[1e-300, 0, 0]], grid, 1e300).shape == (1, 2, 2, 2)
    uv = cam.project([[1e308, 1e308, 1e308]])
    assert uv.shape == (1, 2)
