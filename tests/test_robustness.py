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
from hypothesis import event, example, given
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
from reference import bone_cylinder, grid_centers, hamilton, mcv, project, random_camera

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
    # only an all-zero quaternion is a zero one (a tiny one whose norm underflows is scaled first)
    if np.any(~x.any(axis=-1)) or (unit and np.any(np.abs(n - 1.0) > 1e-3)):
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


# (.5, .5, .5, .5) turns 120 degrees about (1, 1, 1): x -> y -> z -> x, so (1, 2, 3) -> (3, 1, 2); the
# second example has a component 2^53 times the others (the check's error bound scales with it)
@example(np.array([[0.5, 0.5, 0.5, 0.5]]), np.array([[1.0, 2.0, 3.0]]))
@example(np.array([[0.5, 0.5, 0.5, 0.5]]), np.array([[2.0**53, 1.0, 1.0]]))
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
        # q v q* with v a pure quaternion, from the Hamilton product written out above; v is
        # scaled to a largest component of 1 first, so the products neither overflow nor lose
        # the small components of a huge v (the error bound is then relative to that component)
        qn = x / _norms(x)[..., None]
        scale = np.abs(y).max(axis=-1, keepdims=True)
        scale = np.where(scale > 0, scale, 1.0)
        pure = np.concatenate([np.zeros(y.shape[:-1] + (1,)), y / scale], axis=-1)
        rotated = scale * hamilton(hamilton(qn, pure), qn * [1, -1, -1, -1])[..., 1:]
        close = (np.abs(out - rotated) <= 1e-12 * scale + 1e-300) | (out == rotated)
        assert close.all(), f"q v q*: {rotated[~close.all(-1)]}, rotate gave {out[~close.all(-1)]}"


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
_WIDTH = {np.float64: 64, np.float32: 32, np.float16: 16}
MATTES = st.one_of(
    any_array(max_dims=3, max_side=6),
    st.sampled_from([np.uint8, np.bool_, np.float64, np.float32, np.float16, np.int8]).flatmap(
        lambda dt: arrays(dt, (1, 6, 6), elements=st.floats(0, 1, width=_WIDTH[dt]) if dt in _WIDTH else None)
    ),
    arrays(np.int8, (1, 6, 6), elements=st.integers(0, 1)),  # a 0/1 integer mask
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
    """The documented threshold rule: uint8 / 255, bool as it is, floats compared exactly (in
    float64, whatever their precision), other ints only as 0/1 masks (see test_mcv)."""
    if m.dtype == np.uint8:
        return m >= math.ceil(thr * 255.0 - 1e-9)
    if m.dtype == np.bool_:
        return m if thr > 0 else np.ones_like(m)
    return m.astype(np.float64) >= thr


@given(MATTES, st.one_of(st.floats(0, 1), FLOATS))
def test_mcv(mattes, threshold):
    err = matte_error(mattes, threshold)
    if err is None and mattes.dtype.kind == "f" and not np.all(np.isfinite(mattes)):
        err = NonFiniteError
    if err is None and mattes.dtype.kind in "iu" and mattes.dtype != np.uint8 and not np.isin(mattes, (0, 1)).all():
        err = ArgumentError  # an integer matte other than uint8 has no scale unless it is a 0/1 mask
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


def packed_camera_check(p):
    """(error class, branch) of a packed camera record: the core's checks, in its order."""
    if len(p) != 25:
        return ShapeError, "length"
    if not np.all(np.isfinite(p)):
        return NonFiniteError, "non-finite"
    if p[0] == 0 or p[1] == 0:
        return CameraError, "zero focal length"
    r = p[5:14].reshape(3, 3)
    with np.errstate(all="ignore"):
        ortho = np.abs(r @ r.T - np.eye(3)).max()
        det = np.linalg.det(r)
    if not (ortho <= 1e-6) or not (det > 0):
        return CameraError, "not a rotation"
    if p[17] not in (0, 1, 2):  # a whole number 0, 1 or 2: 1.5 is refused, not truncated
        return CameraError, "model code"
    if p[17] == 0 and np.any(p[18:23] != 0):  # coefficients under model "none" would be ignored
        return CameraError, "coefficients"
    if not all(1 <= v <= 2**20 and v == int(v) for v in (p[23], p[24])):
        return CameraError, "image size"
    return None, "valid"


def packed_grid_check(g):
    """(error class, branch) of a packed grid record."""
    if len(g) != 6:
        return ShapeError, "length"
    if not np.all(np.isfinite(g)):
        return NonFiniteError, "non-finite"
    if not g[4] > 0:
        return GridError, "voxel size"
    if not (1 <= g[5] <= 1024 and g[5] == int(g[5])):
        return GridError, "resolution"
    return None, "valid"


CAMERA_BRANCHES = ("length", "non-finite", "zero focal length", "not a rotation", "model code", "coefficients",
                   "image size", "valid")  # fmt: skip
GRID_BRANCHES = ("length", "non-finite", "voxel size", "resolution", "valid")
NON_FINITE = st.sampled_from([math.nan, math.inf, -math.inf])


def _valid_camera_values(seed):
    return list(random_camera(np.random.default_rng(seed), size=(4, 4)).packed())


def _with(values, index, value):
    """``values`` with the one field ``index`` replaced by ``value``."""
    out = list(values)
    out[index] = value
    return out


#: Ways to spoil R (p[5:14]) in a valid record, each with an amount e in [1e-5, 10].
ROTATION_FAULTS = {
    "reflection": lambda r, e: r @ np.diag([-1.0, 1.0, 1.0]),
    "scale": lambda r, e: r * (1.0 + e),
    "shear": lambda r, e: r @ (np.eye(3) + e * np.eye(3, k=1)),
}


def _with_rotation(values, fault, e):
    out = list(values)
    out[5:14] = ROTATION_FAULTS[fault](np.reshape(values[5:14], (3, 3)), e).ravel().tolist()
    return out


VALID_CAMERA = st.integers(0, 2**32 - 1).map(_valid_camera_values)
#: (index, value) faults, each aimed at one check of the oracle; the last, an arbitrary float at
#: any index, mostly leaves the camera valid or spoils R.
CAMERA_FAULTS = st.one_of(
    st.tuples(st.integers(0, 24), NON_FINITE),
    st.tuples(st.integers(0, 1), st.sampled_from([0.0, -0.0])),
    st.tuples(st.just(17), st.sampled_from([3.0, 1.5, -1.0, 0.5, 2.9, -0.5, 1e9]) | FLOATS),
    st.tuples(
        st.integers(23, 24),
        st.sampled_from([0.0, 64.5, 2.0**20 + 1, 2.0**21, -4.0]) | st.integers(-2, 2**21).map(float),
    ),
    st.tuples(st.integers(0, 24), FLOATS),
)
CAMERA_VALUES = st.one_of(
    st.lists(FLOATS, min_size=0, max_size=30),  # almost always the wrong length
    VALID_CAMERA,
    st.tuples(VALID_CAMERA, CAMERA_FAULTS).map(lambda t: _with(t[0], *t[1])),
    st.tuples(VALID_CAMERA, st.sampled_from(sorted(ROTATION_FAULTS)), st.floats(1e-5, 10)).map(
        lambda t: _with_rotation(*t)
    ),
)
VALID_GRID = st.tuples(*[st.floats(-1e3, 1e3)] * 4, st.floats(1, 50), st.integers(1, 4)).map(list)
#: Only invalid resolutions and small valid ones: a valid 1024 would allocate a 1 GB volume.
GRID_FAULTS = st.one_of(
    st.tuples(st.integers(0, 5), NON_FINITE),
    st.tuples(st.just(4), st.sampled_from([0.0, -0.0, -1.0, -1e-300]) | FLOATS),
    st.tuples(
        st.just(5),
        st.sampled_from([0.0, 2.5, 1025.0, -1.0, 0.5, 1024.5, 2.0**53])
        | st.floats(max_value=1.0, exclude_max=True)
        | st.floats(min_value=1024.0, exclude_min=True)
        | st.floats(1, 8).filter(lambda v: v != int(v))
        | st.integers(1, 8).map(float),
    ),
    st.tuples(st.integers(0, 3), FLOATS),  # centre and yaw: wrong only when non-finite
)
GRID_VALUES = st.one_of(
    st.lists(FLOATS, min_size=0, max_size=8),
    VALID_GRID,
    st.tuples(VALID_GRID, GRID_FAULTS).map(lambda t: _with(t[0], *t[1])),
)

# Records for every branch of the oracles, each a valid record with one thing spoilt, with the
# message the core gives for it (the class alone does not tell the four CameraError checks apart).
_CAM = _valid_camera_values(0)
_GRID = [10.0, -20.0, 1000.0, 0.3, 10.0, 2.0]
CAMERA_CASES = [
    ("length", _CAM[:24], "must have 25 values"),
    ("length", _CAM + [4.0], "must have 25 values"),
    ("non-finite", _with(_CAM, 14, math.nan), "non-finite value at flat index 14"),
    ("non-finite", _with(_CAM, 24, math.inf), "non-finite value at flat index 24"),
    ("zero focal length", _with(_CAM, 0, 0.0), "singular intrinsics"),
    ("zero focal length", _with(_CAM, 1, -0.0), "singular intrinsics"),
    ("not a rotation", _with_rotation(_CAM, "reflection", 0.0), "R is not a rotation"),
    ("not a rotation", _with_rotation(_CAM, "scale", 0.01), "R is not a rotation"),
    ("not a rotation", _with_rotation(_CAM, "shear", 1e-4), "R is not a rotation"),
    ("model code", _with(_CAM, 17, 3.0), "unknown distortion model code 3"),
    ("model code", _with(_CAM, 17, 1.5), "unknown distortion model code 1.5"),
    ("model code", _with(_CAM, 17, -1.0), "unknown distortion model code -1"),
    ("coefficients", _with(_with(_CAM, 17, 0.0), 22, 1e-9), "model code 0 (none) with non-zero coefficients"),
    ("image size", _with(_CAM, 23, 0.0), "image size must be positive integers"),
    ("image size", _with(_CAM, 24, 64.5), "image size must be positive integers"),
    ("image size", _with(_CAM, 23, 2.0**20 + 1), "image size must be positive integers"),
    ("valid", _CAM, None),
]
GRID_CASES = [
    ("length", _GRID[:5], "must have 6 values"),
    ("non-finite", _with(_GRID, 3, math.nan), "non-finite value at flat index 3"),
    ("non-finite", _with(_GRID, 4, math.inf), "non-finite value at flat index 4"),
    ("voxel size", _with(_GRID, 4, 0.0), "voxel_size must be positive"),
    ("voxel size", _with(_GRID, 4, -1.0), "voxel_size must be positive"),
    ("resolution", _with(_GRID, 5, 0.0), "resolution must be an integer"),
    ("resolution", _with(_GRID, 5, 2.5), "resolution must be an integer"),
    ("resolution", _with(_GRID, 5, 1025.0), "resolution must be an integer"),
    ("valid", _GRID, None),
]


def _every_branch(test):
    """``@example``s: every camera case with a valid grid, every grid case with a valid camera
    (so each branch of both oracles is reached in every run, whatever the profile)."""
    cases = [(c, _GRID) for _, c, _ in CAMERA_CASES] + [(_CAM, g) for _, g, _ in GRID_CASES]
    for cam, grid in reversed(cases):
        test = example(cam, grid)(test)
    return test


@_every_branch
@given(CAMERA_VALUES, GRID_VALUES)
def test_raw_bindings_validate_packed_records(cam_values, grid_values):
    """The private bindings check their own inputs too (no reliance on the Python layer).
    ``event`` labels each example with the oracles' branches (``--hypothesis-show-statistics``)."""
    cam = np.array(cam_values, dtype=np.float64)
    grid = np.array(grid_values, dtype=np.float64)
    m = np.zeros((4, 4), np.uint8)
    (cam_err, cam_branch), (grid_err, grid_branch) = packed_camera_check(cam), packed_grid_check(grid)
    event(f"camera: {cam_branch}")
    event(f"grid: {grid_branch}")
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


def test_the_cases_cover_every_branch_of_the_oracles():
    assert sorted({b for b, _, _ in CAMERA_CASES}) == sorted(CAMERA_BRANCHES)
    assert sorted({b for b, _, _ in GRID_CASES}) == sorted(GRID_BRANCHES)


@pytest.mark.parametrize(
    ("branch", "values", "match"), CAMERA_CASES, ids=[f"{b}-{i}" for i, (b, _, _) in enumerate(CAMERA_CASES)]
)
def test_raw_bindings_name_each_bad_camera_record(branch, values, match):
    """Each camera case takes the oracle branch it is meant for (so the ``@example`` above reaches
    it), and the core refuses it with that check's message."""
    cam = np.array(values, dtype=np.float64)
    err, got = packed_camera_check(cam)
    assert got == branch
    if err is None:
        assert _ext.project_points(cam, np.zeros((2, 3))).shape == (2, 2)
        return
    with pytest.raises(err, match=re.escape(match)):
        _ext.project_points(cam, np.zeros((2, 3)))


@pytest.mark.parametrize(
    ("branch", "values", "match"), GRID_CASES, ids=[f"{b}-{i}" for i, (b, _, _) in enumerate(GRID_CASES)]
)
def test_raw_bindings_name_each_bad_grid_record(branch, values, match):
    grid = np.array(values, dtype=np.float64)
    err, got = packed_grid_check(grid)
    assert got == branch
    if err is None:
        assert _ext.bone_cylinders(np.zeros((1, 3)), np.ones((1, 3)), grid, 1.0).shape == (1, 2, 2, 2)
        return
    with pytest.raises(err, match=re.escape(match)):
        _ext.bone_cylinders(np.zeros((1, 3)), np.ones((1, 3)), grid, 1.0)


def test_huge_values_are_handled():
    cam = df.Camera(np.diag([5.0, 5.0, 1.0]), np.eye(3), [0, 0, 1e300], image_size=(4, 4))
    grid = df.VoxelGrid(center=(1e15, -1e15, 0), resolution=2, voxel_size=1e10)
    # The voxel centres are (1e15 +- 5e9, -1e15 +- 5e9, +-5e9) and the camera sits 1e300 mm
    # behind them on its axis, so each projects to u = 5 x / (z + 1e300) ~ +-5e-285, v likewise:
    # pixel (floor(u + 0.5), floor(v + 0.5)) = (0, 0) for all eight. Every voxel takes pixel
    # (0, 0)'s value, and no other pixel counts.
    full = np.full((4, 4), 255, np.uint8)
    np.testing.assert_array_equal(df.multi_channel_volume([full], [cam], grid), np.ones((1, 2, 2, 2), np.uint8))
    hole = full.copy()
    hole[0, 0] = 0
    np.testing.assert_array_equal(df.multi_channel_volume([hole], [cam], grid), np.zeros((1, 2, 2, 2), np.uint8))
    dot = np.zeros((4, 4), np.uint8)
    dot[0, 0] = 255
    np.testing.assert_array_equal(df.multi_channel_volume([dot], [cam], grid), np.ones((1, 2, 2, 2), np.uint8))
    # The bone starts at x = 1e300 and points along +x, away from the grid: each centre's nearest
    # point is the start, at distance sqrt((1e300 - 1e15)^2 + ...) = 1e300 in float64, well inside
    # a radius of 2e300 (a tiny direction is normalised without underflow).
    bones = df.bone_cylinders([[1e300, 0, 0]], [[1e-300, 0, 0]], grid, 2e300)
    np.testing.assert_array_equal(bones, np.ones((1, 2, 2, 2), np.uint8))
    # ... and outside half that radius: the squared distance and radius (1e600, 2.5e599) are beyond
    # float64, which once read inf <= inf, inside
    for start, radius in [(1e300, 5e299), (1e160, 5e159)]:
        bones = df.bone_cylinders([[start, 0, 0]], [[1, 0, 0]], grid, radius)
        np.testing.assert_array_equal(bones, np.zeros((1, 2, 2, 2), np.uint8))
    # u = v = 5 * 1e308 / (1e308 + 1e300) = 5 / (1 + 1e-8) = 4.99999995 (5 * 1e308 alone would
    # overflow: the division by z comes first).
    uv = cam.project([[1e308, 1e308, 1e308]])
    np.testing.assert_allclose(uv, [[5 / (1 + 1e-8)] * 2], rtol=1e-12)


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
