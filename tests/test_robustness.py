"""Property tests on every Rust entry point: arbitrary shapes, dtypes, NaN/inf, empty and huge
values. Each input is first classified by an independent oracle written here from the documented
rules (which argument is checked first, which class it raises); the call must then raise exactly
that class, or, for valid input, succeed with a result checked against a numpy reference. So a
kernel that rejects valid input fails these tests as surely as one that accepts invalid input."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays

import deepfuse as df
from deepfuse import _ext
from deepfuse.errors import (
    ArgumentError,
    CameraError,
    DTypeError,
    GridError,
    NonFiniteError,
    QuaternionError,
    ShapeError,
)
from reference import bone_cylinder, grid_centers, mcv, project, random_camera

pytestmark = pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")

DTYPES = st.sampled_from([np.float64, np.float32, np.int64, np.int8, np.uint8, np.bool_, np.complex128])
FLOATS = st.floats(allow_nan=True, allow_infinity=True, width=64)


def any_array(max_dims=4, max_side=5):
    return DTYPES.flatmap(
        lambda dt: arrays(
            dt,
            array_shapes(min_dims=0, max_dims=max_dims, min_side=0, max_side=max_side),
            elements=FLOATS if np.dtype(dt).kind in "fc" else None,
        )
    )


def outcome(expected, fn, *args, **kwargs):
    """Call ``fn``; assert it raises exactly ``expected`` (a class) or, for None, that it succeeds."""
    try:
        out = fn(*args, **kwargs)
    except df.DeepfuseError as exc:
        assert expected is not None, f"valid input rejected: {type(exc).__name__}: {exc}"
        assert type(exc) is expected, f"expected {expected.__name__}, got {type(exc).__name__}: {exc}"
        return None
    assert expected is None, f"expected {expected.__name__}, the call returned"
    return out


# --- quaternions -----------------------------------------------------------------------------


def _norms(x):
    """Quaternion norms summed in the core's order (so over/underflow agree)."""
    return np.sqrt(((x[..., 0] * x[..., 0] + x[..., 1] * x[..., 1]) + x[..., 2] * x[..., 2]) + x[..., 3] * x[..., 3])


def _as_real(a, width):
    """(error, float64 array) after the Python layer's dtype and last-dimension checks."""
    if a.dtype.kind == "c":
        return DTypeError, None
    x = a.astype(np.float64)
    if x.ndim < 1 or x.shape[-1] != width:
        return ShapeError, None
    return None, x


def _quat_values_error(x, unit):
    if not np.all(np.isfinite(x)):
        return NonFiniteError
    with np.errstate(over="ignore", under="ignore"):
        n = _norms(x)
    if np.any(n == 0) or (unit and np.any(np.abs(n - 1.0) > 1e-3)):
        return QuaternionError
    return None


def quat_error(a, unit=False):
    err, x = _as_real(a, 4)
    return err or _quat_values_error(x, unit)


def unit_quats():
    return (
        arrays(np.float64, st.tuples(st.integers(0, 4), st.just(4)), elements=st.floats(-1, 1))
        .filter(lambda q: np.all(_norms(q) > 0.1))
        .map(lambda q: q / _norms(q)[:, None])
    )


QUATS = st.one_of(any_array(), unit_quats())


def hamilton(a, b):
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


@given(QUATS)
def test_single_quaternion_functions(a):
    err = quat_error(a)
    out = outcome(err, df.quat.conjugate, a)
    if out is not None:
        np.testing.assert_array_equal(out, a * np.array([1.0, -1, -1, -1]))
    out = outcome(err, df.quat.normalize, a)
    if out is not None:
        assert np.all(np.isfinite(out))
        np.testing.assert_allclose(_norms(out), 1.0, atol=1e-12)
    out = outcome(quat_error(a, unit=True), df.quat.to_matrix, a)
    if out is not None:
        q = a.astype(np.float64)
        v = np.broadcast_to([0.3, -0.5, 0.8], q.shape[:-1] + (3,))
        pure = np.concatenate([np.zeros(q.shape[:-1] + (1,)), v], axis=-1)
        qn = q / _norms(q)[..., None]
        rotated = hamilton(hamilton(qn, pure), qn * [1, -1, -1, -1])[..., 1:]
        np.testing.assert_allclose(np.einsum("...ij,...j->...i", out, v), rotated, atol=1e-9)


@given(QUATS, QUATS)
def test_quaternion_products(a, b):
    err, x = _as_real(a, 4)
    if err is None:
        err, y = _as_real(b, 4)
    if err is None:
        try:
            x, y = np.broadcast_arrays(x, y)
        except ValueError:
            err = ShapeError
    if err is None:
        err = _quat_values_error(x, False) or _quat_values_error(y, False)
    out = outcome(err, df.quat.multiply, a, b)
    if out is not None:
        np.testing.assert_allclose(out, hamilton(x, y), rtol=1e-12, atol=1e-300)


@given(QUATS, st.one_of(any_array(), arrays(np.float64, st.tuples(st.integers(0, 4), st.just(3)))))
def test_quaternion_rotation(q, v):
    err, x = _as_real(q, 4)
    if err is None:
        err, y = _as_real(v, 3)
    if err is None:
        try:
            shape = np.broadcast_shapes(x.shape[:-1], y.shape[:-1])
            x = np.broadcast_to(x, shape + (4,))
            y = np.broadcast_to(y, shape + (3,))
        except ValueError:
            err = ShapeError
    if err is None:
        err = _quat_values_error(x, True) or (None if np.all(np.isfinite(y)) else NonFiniteError)
    out = outcome(err, df.quat.rotate, q, v)
    if out is not None:
        mats = df.quat.to_matrix(x)
        np.testing.assert_allclose(out, np.einsum("...ij,...j->...i", mats, y), rtol=1e-12, atol=1e-9)


def rotations():
    return unit_quats().map(lambda q: df.quat.to_matrix(q) if len(q) else np.zeros((0, 3, 3)))


@given(st.one_of(any_array(), rotations()))
def test_quaternion_from_matrix(m):
    err = DTypeError if m.dtype.kind == "c" else None
    x = None if err else m.astype(np.float64)
    if err is None and (x.ndim < 2 or x.shape[-2:] != (3, 3)):
        err = ShapeError
    if err is None and not np.all(np.isfinite(x)):
        err = NonFiniteError
    if err is None:
        flat = x.reshape(-1, 3, 3)
        with np.errstate(all="ignore"):
            ortho = [np.abs(r @ r.T - np.eye(3)).max() for r in flat]
            det = [np.linalg.det(r) for r in flat]
        if any(not (o <= 1e-5) or not (d > 0) for o, d in zip(ortho, det)):
            err = ArgumentError
    out = outcome(err, df.quat.from_matrix, m)
    if out is not None:
        assert np.all(out[..., 0] >= 0)
        np.testing.assert_allclose(df.quat.to_matrix(out), x, atol=1e-6)


# --- bone cylinders --------------------------------------------------------------------------

BONE_GRID = df.VoxelGrid(resolution=3, voxel_size=10.0)


def bone_error(starts, dirs, radius, max_length):
    for a in (starts, dirs):
        if a.dtype.kind == "c":
            return DTypeError, None
    s, d = starts.astype(np.float64), dirs.astype(np.float64)
    if s.ndim < 1 or s.shape[-1] != 3 or d.ndim < 1 or d.shape[-1] != 3:
        return ShapeError, None
    try:
        shape = np.broadcast_shapes(s.shape, d.shape)
    except ValueError:
        return ShapeError, None
    s, d = np.broadcast_to(s, shape), np.broadcast_to(d, shape)
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(d))):
        return NonFiniteError, None
    if not (math.isfinite(radius) and radius >= 0):
        return ArgumentError, None
    if max_length is not None and not (math.isfinite(max_length) and max_length >= 0):
        return ArgumentError, None
    if np.any(np.all(d == 0, axis=-1)):
        return ArgumentError, None
    return None, (s, d)


VECS = arrays(np.float64, st.tuples(st.integers(0, 3), st.just(3)), elements=st.floats(-40, 40))


@given(
    st.one_of(any_array(max_dims=3), VECS),
    st.one_of(any_array(max_dims=3), VECS),
    st.one_of(st.floats(0, 30), st.floats(allow_nan=True, allow_infinity=True)),
    st.one_of(st.none(), st.floats(0, 30), FLOATS),
)
def test_bone_cylinders(starts, dirs, radius, max_length):
    err, valid = bone_error(starts, dirs, radius, max_length)
    out = outcome(err, df.bone_cylinders, starts, dirs, BONE_GRID, radius, max_length)
    if out is None:
        return
    s, d = valid
    assert out.dtype == np.uint8 and out.shape == s.shape[:-1] + (3, 3, 3)
    centers = grid_centers(BONE_GRID.center, BONE_GRID.yaw, 3, BONE_GRID.voxel_size)
    for idx in np.ndindex(s.shape[:-1]):
        with np.errstate(all="ignore"):
            ref, dist = bone_cylinder(s[idx], d[idx], centers, radius, max_length)
        clear = np.isfinite(dist) & (np.abs(dist - radius) > 1e-9 * max(1.0, radius))
        np.testing.assert_array_equal(out[idx][clear], ref[clear])


# --- volumes ---------------------------------------------------------------------------------

MCV_CAM = df.Camera(
    np.diag([5.0, 5.0, 1.0]) + [[0, 0, 2.5], [0, 0, 2.5], [0, 0, 0]], np.eye(3), [0, 0, 100.0], image_size=(6, 6)
)
MCV_GRID = df.VoxelGrid(resolution=2, voxel_size=5.0)
MATTES = st.one_of(
    any_array(max_dims=3, max_side=6),
    st.sampled_from([np.uint8, np.bool_, np.float64, np.int8]).flatmap(
        lambda dt: arrays(dt, (1, 6, 6), elements=st.floats(0, 1) if dt == np.float64 else None)
    ),
)


def matte_error(m, threshold=0.5):
    """The Python layer's checks of one frame of K = 1 mattes, in its order."""
    if m.ndim != 3 or m.shape[0] != 1:
        return ShapeError
    if not (0.0 <= threshold <= 1.0):
        return ArgumentError
    if m.shape[1:] != (6, 6):
        return ShapeError
    if m.dtype.kind == "c":
        return DTypeError
    return None


def foreground(m, thr):
    """The documented threshold rule: uint8 / 255, bool and floats as they are, other ints raw."""
    if m.dtype == np.uint8:
        return m >= math.ceil(thr * 255.0 - 1e-9)
    if m.dtype == np.bool_:
        return m if thr > 0 else np.ones_like(m)
    return m >= thr


@given(MATTES, st.one_of(st.floats(0, 1), FLOATS))
def test_mcv(mattes, threshold):
    err = matte_error(mattes, threshold)
    if err is None and mattes.dtype.kind == "f" and not np.all(np.isfinite(mattes)):
        err = NonFiniteError
    out = outcome(err, df.multi_channel_volume, mattes, [MCV_CAM], MCV_GRID, threshold)
    if out is not None:
        centers = grid_centers(MCV_GRID.center, MCV_GRID.yaw, 2, MCV_GRID.voxel_size)
        ref, amb = mcv([foreground(mattes[0], threshold)], [MCV_CAM], centers)
        np.testing.assert_array_equal(out[~amb], ref[~amb])


@given(MATTES)
def test_pvh(mattes):
    err = matte_error(mattes)
    p = None
    if err is None:
        with np.errstate(all="ignore"):
            p = mattes[0].astype(np.float32) / (np.float32(255) if mattes.dtype == np.uint8 else 1)
        if not np.all(np.isfinite(p)):
            err = NonFiniteError
        elif p.size and (p.min() < 0 or p.max() > 1):
            err = ArgumentError
    out = outcome(err, df.probabilistic_visual_hull, mattes, [MCV_CAM], MCV_GRID)
    if out is not None:
        centers = grid_centers(MCV_GRID.center, MCV_GRID.yaw, 2, MCV_GRID.voxel_size)
        u, v = project(MCV_CAM.K, MCV_CAM.R, MCV_CAM.t, MCV_CAM.dist, MCV_CAM.dist_model, centers)
        col, row = np.floor(u + 0.5).astype(int), np.floor(v + 0.5).astype(int)
        inside = (col >= 0) & (col < 6) & (row >= 0) & (row < 6)
        expect = np.where(inside, p[row.clip(0, 5), col.clip(0, 5)], 0.0)
        np.testing.assert_array_equal(out, expect.astype(np.float32))


# --- the raw bindings ------------------------------------------------------------------------


def packed_camera_error(p):
    """The core's checks of a packed camera record, in its order."""
    if len(p) != 25:
        return ShapeError
    if not np.all(np.isfinite(p)):
        return NonFiniteError
    if p[0] == 0 or p[1] == 0:
        return CameraError
    r = p[5:14].reshape(3, 3)
    with np.errstate(all="ignore"):
        ortho = np.abs(r @ r.T - np.eye(3)).max()
        det = np.linalg.det(r)
    if not (ortho <= 1e-6) or not (det > 0):
        return CameraError
    if math.trunc(p[17]) not in (0, 1, 2):
        return CameraError
    if not all(1 <= v <= 2**20 and v == int(v) for v in (p[23], p[24])):
        return CameraError
    return None


def packed_grid_error(g):
    if len(g) != 6:
        return ShapeError
    if not np.all(np.isfinite(g)):
        return NonFiniteError
    if not g[4] > 0 or not (1 <= g[5] <= 1024 and g[5] == int(g[5])):
        return GridError
    return None


def _valid_camera_values(seed):
    return list(random_camera(np.random.default_rng(seed), size=(4, 4)).packed())


CAMERA_VALUES = st.one_of(
    st.lists(FLOATS, min_size=0, max_size=30), st.integers(0, 2**32 - 1).map(_valid_camera_values)
)
GRID_VALUES = st.one_of(
    st.lists(FLOATS, min_size=0, max_size=8),
    st.tuples(*[st.floats(-1e3, 1e3)] * 4, st.floats(1, 50), st.integers(1, 4)).map(list),
)


@given(CAMERA_VALUES, GRID_VALUES)
def test_raw_bindings_validate_packed_records(cam_values, grid_values):
    """The private bindings check their own inputs too (no reliance on the Python layer)."""
    cam = np.array(cam_values, dtype=np.float64)
    grid = np.array(grid_values, dtype=np.float64)
    m = np.zeros((4, 4), np.uint8)
    cam_err, grid_err = packed_camera_error(cam), packed_grid_error(grid)
    mcv_err = cam_err or grid_err
    if mcv_err is None and (cam[23], cam[24]) != (4, 4):
        mcv_err = ShapeError
    out = outcome(
        mcv_err,
        _ext.mcv_batch,
        [m],
        [128],
        cam.reshape(1, -1) if cam.size else np.zeros((1, 0)),
        grid.reshape(1, -1) if grid.size else np.zeros((1, 0)),
    )
    if out is not None:
        r = int(grid[5])
        np.testing.assert_array_equal(out, np.zeros((1, 1, r, r, r), np.uint8))
    uv = outcome(cam_err, _ext.project_points, cam, np.zeros((2, 3)))
    if uv is not None:
        assert uv.shape == (2, 2)
    out = outcome(grid_err, _ext.bone_cylinders, np.zeros((1, 3)), np.ones((1, 3)), grid, 1.0)
    if out is not None:
        r = int(grid[5])
        assert out.shape == (1, r, r, r)


def test_huge_values_are_handled():
    cam = df.Camera(np.diag([5.0, 5.0, 1.0]), np.eye(3), [0, 0, 1e300], image_size=(4, 4))
    grid = df.VoxelGrid(center=(1e15, -1e15, 0), resolution=2, voxel_size=1e10)
    assert df.multi_channel_volume([np.full((4, 4), 255, np.uint8)], [cam], grid).shape == (1, 2, 2, 2)
    assert df.bone_cylinders([[1e300, 0, 0]], [[1e-300, 0, 0]], grid, 1e300).shape == (1, 2, 2, 2)
    uv = cam.project([[1e308, 1e308, 1e308]])
    assert uv.shape == (1, 2)


def test_raw_bindings_refuse_fortran_order_and_wrong_trailing_shapes():
    """The bindings read inputs flat in C order: a Fortran-ordered array (contiguous, but
    column-major) or a wrong trailing shape raises ShapeError naming the argument instead of
    being reinterpreted silently."""
    camera = random_camera(np.random.default_rng(3), size=(8, 6))
    cam = camera.packed()
    grid = df.VoxelGrid(center=(0, 0, 0), resolution=2, voxel_size=10.0).packed()
    pts = np.array([[10.0, 20, 30], [400, -100, 5], [0, 0, 0]])
    q = np.array([[1.0, 0, 0, 0], [0.5, 0.5, 0.5, 0.5]])
    fortran = {
        "points": lambda: _ext.project_points(cam, np.asfortranarray(pts)),
        "q": lambda: _ext.quat_conjugate(np.asfortranarray(q)),
        "starts": lambda: _ext.bone_cylinders(np.asfortranarray(pts), np.ones((3, 3)), grid, 1.0),
        "mattes[0]": lambda: _ext.mcv_batch(
            [np.asfortranarray(np.zeros((6, 8), np.uint8))], [128], cam.reshape(1, -1), grid.reshape(1, -1)
        ),
    }
    for arg, call in fortran.items():
        with pytest.raises(ShapeError, match=re.escape(arg) + ".*C-contiguous"):
            call()
    wrong = {
        "points": lambda: _ext.project_points(cam, np.ones((1, 6))),
        "starts": lambda: _ext.bone_cylinders(np.zeros((3, 1)), np.ones((3, 1)), grid, 1.0),
        "a": lambda: _ext.quat_multiply(np.ones((2, 2)), np.ones((1, 4))),
        "v": lambda: _ext.quat_rotate(np.ones((1, 4)), np.ones((4, 1))),
        "q": lambda: _ext.quat_conjugate(np.ones((2, 2))),
        "m": lambda: _ext.quat_from_matrix(np.ones((1, 9))),
    }
    for arg, call in wrong.items():
        with pytest.raises(ShapeError, match=rf"^{arg}\b.*expected shape"):
            call()
    # the C-ordered inputs give the public functions' answers
    np.testing.assert_array_equal(_ext.project_points(cam, pts), camera.project(pts))
    np.testing.assert_array_equal(
        _ext.quat_from_matrix(df.quat.to_matrix(q)), df.quat.from_matrix(df.quat.to_matrix(q))
    )


@pytest.mark.parametrize("code", [1.5, 2.9, -0.5])
def test_raw_bindings_refuse_a_fractional_distortion_code(code):
    cam = random_camera(np.random.default_rng(4), size=(4, 4)).packed()
    cam[17] = code
    with pytest.raises(CameraError, match="distortion model code"):
        _ext.project_points(cam, np.zeros((1, 3)))


def test_whole_numbers_only_for_pixel_counts():
    with pytest.raises(CameraError, match=r"image_size: must be whole pixels"):
        df.Camera(np.eye(3), np.eye(3), np.zeros(3), image_size=(64.9, 48.2))
    assert df.Camera(np.eye(3), np.eye(3), np.zeros(3), image_size=(64.0, np.int64(48))).image_size == (64, 48)
    bits = np.full((10, 2), 255, np.uint8)
    with pytest.raises(ArgumentError, match=r"PackedMatte\.x0: expected an integer"):
        df.PackedMatte(bits, 5.5, 5, 16, 10, 70, 50)
    with pytest.raises(ArgumentError, match=r"PackedMatte\.w: expected an integer"):
        df.PackedMatte(bits, 5, 5, 15.5, 10, 70, 50)
    p = df.PackedMatte(bits, np.int64(5), 5, 16, 10, 70, np.int32(50))
    assert (type(p.x0), type(p.height)) == (int, int)
    # numpy integers are thread counts; bools and floats are not
    assert df.quat.multiply(q := np.array([1.0, 0, 0, 0]), q, num_threads=np.int64(2)).tolist() == [1, 0, 0, 0]
    for bad in (True, 2.0, np.bool_(True)):
        with pytest.raises(ArgumentError, match="num_threads"):
            df.quat.multiply(q, q, num_threads=bad)
