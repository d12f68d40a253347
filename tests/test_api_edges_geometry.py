"""Edges of the geometry, quaternion, VoxelGrid and Camera helpers: each refuses what it cannot
take with a deepfuse error naming the argument (and the row), and keeps its result for valid input.

* ``bone_directions_local`` refuses a non-finite, zero or boolean table row, and ``bone_quats``
  and ``yaw`` whose leading shapes do not broadcast (a ShapeError naming both); a valid table (a
  list too) and a broadcasting yaw give scipy's directions;
* ``world_to_local`` and ``local_to_world`` take a single (3,) point as the (1, 3) batch, bit for
  bit, give (N, 1, 3) both ways against N centres, and refuse a scalar alike;
* ``VoxelGrid`` takes only real numbers as ``yaw`` and ``voxel_size`` (no strings, booleans, None
  or one-element arrays), stored as floats;
* a tiny quaternion (1e-170 and below, scaled before its norm) is no zero one: ``quat.normalize``,
  ``multiply``, ``conjugate`` and ``imu.bone_orientation`` take it, ``rotate`` and ``to_matrix``
  call it non-unit with its norm; an exact zero is refused, naming its row, and so is a product
  that underflows to subnormal values;
* ``Camera.scaled`` takes only a positive finite real factor, named as given, and names the factor
  that gives an image under one pixel; valid factors scale K about the pixel centres.

References are independent of deepfuse: scipy.spatial.transform.Rotation (x-y-z-w, scalar last)
and the Hamilton product and pinhole scaling written out in plain numpy.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import deepfuse as df
from deepfuse import geometry, imu, quat, skeleton
from deepfuse.errors import (
    ArgumentError,
    CameraError,
    DTypeError,
    GridError,
    NonFiniteError,
    QuaternionError,
    ShapeError,
)
from reference import hamilton


def to_scipy(q):
    return Rotation.from_quat(np.roll(np.asarray(q, dtype=float), -1, axis=-1))


def canon(q):
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def random_unit(rng, n):
    return np.roll(Rotation.random(n, random_state=int(rng.integers(1 << 31))).as_quat(), 1, axis=-1)


def local_reference(q, yaw, table):
    """Rz(yaw)^T R(q_b) o_b for (B, 4) q and a scalar yaw, by scipy."""
    world = to_scipy(q).apply(np.array(table, dtype=float))
    return Rotation.from_euler("z", yaw).inv().apply(world)


# --- bone_directions_local checks its table --------------------------------------------------


def test_bone_directions_local_refuses_a_non_finite_or_zero_table_row():
    q = np.tile([1.0, 0, 0, 0], (13, 1))
    table = np.array(skeleton.IMU_BONE_DIRECTION, dtype=float)
    for bad in (np.nan, np.inf):
        t = table.copy()
        t[0, 1] = bad
        with pytest.raises(NonFiniteError, match=r"^table\[0\]: non-finite direction"):  # not NaN out
            geometry.bone_directions_local(q, 0.0, t)
    t = table.copy()
    t[5] = 0.0
    with pytest.raises(ArgumentError, match=r"^table\[5\]: zero direction"):  # not a (0, 0, 0) direction
        geometry.bone_directions_local(q, 0.0, t)
    with pytest.raises(DTypeError, match=r"^table: .*booleans"):  # not read as 0.0 / 1.0
        geometry.bone_directions_local(q, 0.0, table != 0)


def test_bone_directions_local_with_a_valid_table_matches_scipy():
    rng = np.random.default_rng(7)
    q = random_unit(rng, 13) * rng.uniform(0.9991, 1.0009, (13, 1))  # within 1e-3 of unit: normalised inside
    table = rng.normal(size=(13, 3))
    table /= np.linalg.norm(table, axis=1, keepdims=True)
    got = geometry.bone_directions_local(q, 0.4, table.tolist())  # a list table too
    np.testing.assert_allclose(got, local_reference(q, 0.4, table), atol=1e-12)


# --- bone_quats and yaw that do not broadcast -------------------------------------------------


def test_bone_directions_local_shape_mismatch_is_a_shape_error():
    with pytest.raises(ShapeError, match=r"^bone_quats, yaw: leading shapes \(4,\) and \(3,\) do not broadcast"):
        geometry.bone_directions_local(np.full((4, 13, 4), 0.5), np.zeros(3))  # not numpy's einsum ValueError


def test_bone_directions_local_broadcasting_yaw_still_works():
    rng = np.random.default_rng(8)
    q = random_unit(rng, 3 * 13).reshape(3, 13, 4)
    yaw = np.array([[0.1], [-0.7]])  # (2, 1) against (3,): a (2, 3) batch
    got = geometry.bone_directions_local(q, yaw)
    assert got.shape == (2, 3, 13, 3)
    for i in range(2):
        for n in range(3):
            want = local_reference(q[n], yaw[i, 0], skeleton.IMU_BONE_DIRECTION)
            np.testing.assert_allclose(got[i, n], want, atol=1e-12)


# --- world_to_local and local_to_world agree on a single point ---------------------------------


def test_single_point_works_for_both_frame_functions():
    p, c, yaw = np.array([1.0, 2.0, 3.0]), np.array([10.0, -20.0, 30.0]), 0.8
    rot = Rotation.from_euler("z", yaw)  # grid -> world
    local = geometry.world_to_local(p, c, yaw)
    assert local.shape == (1, 3)  # one point: a batch of one
    np.testing.assert_allclose(local[0], rot.inv().apply(p - c), atol=1e-12)
    back = geometry.local_to_world(local[0], c, yaw)  # not a ShapeError "do not broadcast"
    assert back.shape == (1, 3)
    np.testing.assert_allclose(back[0], p, atol=1e-12)
    np.testing.assert_allclose(geometry.local_to_world([1.0, 2.0, 3.0], [0, 0, 0], 0.0), [[1.0, 2.0, 3.0]])
    # bit for bit what the (1, 3) form gives, for both functions
    assert geometry.local_to_world(p, c, yaw).tobytes() == geometry.local_to_world(p[None], c, yaw).tobytes()
    assert geometry.world_to_local(p, c, yaw).tobytes() == geometry.world_to_local(p[None], c, yaw).tobytes()


def test_single_point_against_a_batch_of_centres_gives_one_shape_both_ways():
    rng = np.random.default_rng(9)
    p, c, y = rng.normal(size=3) * 500, rng.normal(size=(4, 3)) * 500, rng.uniform(-3, 3, 4)
    local = geometry.world_to_local(p, c, y)
    world = geometry.local_to_world(p, c, y)
    assert local.shape == world.shape == (4, 1, 3)
    for n in range(4):
        rot = Rotation.from_euler("z", y[n])
        np.testing.assert_allclose(local[n, 0], rot.inv().apply(p - c[n]), atol=1e-9)
        np.testing.assert_allclose(world[n, 0], rot.apply(p) + c[n], atol=1e-9)
    np.testing.assert_allclose(geometry.local_to_world(local, c, y)[:, 0], np.broadcast_to(p, (4, 3)), atol=1e-9)


def test_frame_functions_still_refuse_a_scalar_the_same_way():
    for fn, name in ((geometry.world_to_local, "points"), (geometry.local_to_world, "local")):
        with pytest.raises(ShapeError, match=rf"^{name}: expected shape \(\.\.\., 3\), got \(\)"):
            fn(1.0, np.zeros(3), 0.0)


# --- VoxelGrid: yaw and voxel_size are real numbers ---------------------------------------------


@pytest.mark.parametrize("yaw", ["0.3", b"0.3", True, np.True_, np.array(False), None, [0.3], np.array([0.3])])
def test_voxel_grid_refuses_a_yaw_that_is_no_real_number(yaw):
    with pytest.raises(GridError, match=r"^VoxelGrid\.yaw: expected a real number \(radians\), got "):
        df.VoxelGrid(yaw=yaw)  # "0.3" and True are not read as 0.3 and 1.0
    with pytest.raises(GridError, match=r"^VoxelGrid\.yaw: "):
        df.VoxelGrid().with_yaw(yaw)


@pytest.mark.parametrize("size", [True, np.True_, "70", None, np.array([35.0])])
def test_voxel_grid_refuses_a_voxel_size_that_is_no_real_number(size):
    with pytest.raises(GridError, match=r"^VoxelGrid\.voxel_size: must be positive and finite"):
        df.VoxelGrid(voxel_size=size)  # True is no 1 mm voxel


def test_voxel_grid_real_numbers_of_any_kind_are_unchanged():
    for yaw, want in ((0.3, 0.3), (np.float64(0.3), 0.3), (np.float32(0.5), float(np.float32(0.5))),
                      (np.array(0.3), 0.3), (1, 1.0), (np.int64(-2), -2.0)):  # fmt: skip
        g = df.VoxelGrid(yaw=yaw)
        assert type(g.yaw) is float and g.yaw == want
        np.testing.assert_allclose(g.rotation, Rotation.from_euler("z", want).as_matrix(), atol=1e-15)
    for size, want in ((35, 35.0), (np.float32(12.5), 12.5), (np.array(70.0), 70.0)):
        g = df.VoxelGrid(voxel_size=size)
        assert type(g.voxel_size) is float and g.voxel_size == want


# --- tiny quaternions are not zero ones -------------------------------------------------------


@pytest.mark.parametrize("scale", [1e-200, 1e-300, 5e-324 * 2**20])
def test_normalize_takes_a_tiny_quaternion(scale):
    q = np.array([[1.0, -2.0, 0.5, 3.0], [0.0, 0.0, 0.0, 1.0]]) * scale
    got = quat.normalize(q)  # not "q[0]: is a zero quaternion"
    ref = q / np.abs(q).max(axis=-1, keepdims=True)
    ref /= np.linalg.norm(ref, axis=-1, keepdims=True)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, atol=1e-15)
    np.testing.assert_allclose(quat.normalize(q[0]), ref[0], atol=1e-15)


def test_normalize_mixed_rows_keep_their_values_and_zeros_still_raise():
    rng = np.random.default_rng(10)
    q = rng.normal(size=(6, 4))
    plain = quat.normalize(q)
    q_mixed = q.copy()
    q_mixed[2] = [0.0, 1e-200, 0.0, 0.0]
    got = quat.normalize(q_mixed)
    assert got[[0, 1, 3, 4, 5]].tobytes() == plain[[0, 1, 3, 4, 5]].tobytes()
    np.testing.assert_array_equal(got[2], [0.0, 1.0, 0.0, 0.0])
    q_mixed[4] = 0.0
    with pytest.raises(QuaternionError, match=r"^q\[4\]: is a zero quaternion"):  # the zero one, not the tiny one
        quat.normalize(q_mixed)


def test_multiply_and_conjugate_take_tiny_quaternions():
    rng = np.random.default_rng(11)
    a, b = random_unit(rng, 5), random_unit(rng, 5)
    a[1] *= 1e-200
    b[3] *= 1e-170
    got = quat.multiply(a, b)  # not "a[1]: is a zero quaternion"
    want = hamilton(a, b)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_allclose(canon(got[1] / 1e-200), canon(np.roll((to_scipy(a[1] / 1e-200) * to_scipy(b[1])).as_quat(), 1)),
                               atol=1e-12)  # fmt: skip
    normal = [0, 2, 4]
    assert got[normal].tobytes() == quat.multiply(a[normal], b[normal]).tobytes()
    np.testing.assert_array_equal(quat.multiply([1e-200, 0, 0, 0], [1.0, 0, 0, 0]), [1e-200, 0, 0, 0])
    np.testing.assert_array_equal(quat.conjugate(a), a * [1.0, -1, -1, -1])  # not "q[1]: is a zero quaternion"
    b[0] = 0.0
    with pytest.raises(QuaternionError, match=r"^b\[0\]: is a zero quaternion"):
        quat.multiply(a, b)
    with pytest.raises(QuaternionError, match=r"^q\[0\]: is a zero quaternion"):
        quat.conjugate(b)


def test_rotate_and_to_matrix_call_a_tiny_quaternion_non_unit_not_zero():
    tiny = [1e-200, 0.0, 0.0, 0.0]
    for call in (lambda q: quat.rotate(q, [1.0, 0, 0]), quat.to_matrix):
        with pytest.raises(QuaternionError, match=r"^q\[1\]: has norm 1e-200, expected a unit quaternion"):
            call([[1.0, 0, 0, 0], tiny])  # not "q[1]: is a zero quaternion"
        with pytest.raises(QuaternionError, match=r"^q\[0\]: has norm 2\.0+, expected a unit quaternion"):
            call([[2.0, 0, 0, 0], tiny])  # the first bad row is the one named
        with pytest.raises(QuaternionError, match=r"^q\[0\]: is a zero quaternion"):
            call([[0.0, 0, 0, 0], tiny])
        with pytest.raises(NonFiniteError):
            call([[np.nan, 0, 0, 0], tiny])


def test_bone_orientation_takes_tiny_imu_quaternions():
    rng = np.random.default_rng(12)
    q_imu, q_ref, q_calib = random_unit(rng, 13), random_unit(rng, 1)[0], random_unit(rng, 13)
    tiny = q_imu * 1e-170
    got = imu.bone_orientation(tiny, q_ref, q_calib)  # not "q_imu: is a zero quaternion (or ...)"
    want = to_scipy(np.broadcast_to(q_ref, (13, 4))) * to_scipy(q_imu) * to_scipy(q_calib).inv()
    np.testing.assert_allclose(canon(got / 1e-170), canon(np.roll(want.as_quat(), 1, axis=-1)), atol=1e-12)
    np.testing.assert_allclose(geometry.bone_directions_local(quat.normalize(got), 0.2),  # got is no unit quaternion
                               geometry.bone_directions_local(imu.bone_orientation(q_imu, q_ref, q_calib), 0.2),
                               atol=1e-12)  # fmt: skip
    with pytest.raises(QuaternionError, match=r"^q_imu\[3\]: is a zero quaternion, not an orientation"):
        imu.bone_orientation(np.where(np.arange(13)[:, None] == 3, 0.0, q_imu), q_ref, q_calib)
    tiny1 = np.array([1e-160, 0, 0, 0])
    with pytest.raises(QuaternionError, match=r"the product underflows to zero or to subnormal values"):
        imu.bone_orientation(tiny1, tiny1, [1.0, 0, 0, 0])  # 1e-320: subnormal, refused


# --- Camera.scaled names its factor ----------------------------------------------------------


def _camera():
    return df.Camera([[200.0, 0, 120.0], [0, 210.0, 67.0], [0, 0, 1]], np.eye(3), [0, 0, 1000.0],
                     image_size=(240, 135), name="c0")  # fmt: skip


@pytest.mark.parametrize("factor", ["0.5", b"0.5", True, np.True_, None, [0.5], 0.0, -0.5, np.nan, np.inf])
def test_scaled_refuses_a_factor_that_is_no_positive_real_number(factor):
    with pytest.raises(CameraError, match=r"^Camera\(c0\)\.scaled: factor must be a positive finite real number, got "):
        _camera().scaled(factor)  # neither "0.5" read as a number nor True as 1.0
    with pytest.raises(CameraError, match=re.escape(f"got {factor!r}")):
        _camera().scaled(factor)


@pytest.mark.parametrize("factor", [1e-6, 1e-3, 0.5 / 135 * 0.99])
def test_scaled_to_under_a_pixel_names_the_factor(factor):
    msg = rf"^Camera\(c0\)\.scaled: factor {re.escape(str(factor))} gives an image of .* pixels \(rounded to \d+ x 0\)"
    with pytest.raises(CameraError, match=msg):  # not "Camera(c0).image_size: must be positive"
        _camera().scaled(factor)


def test_scaled_valid_factors_unchanged():
    cam = _camera()
    for f in (0.5, np.float64(0.25), 2, np.array(0.5), 1.5 / 135):  # the last: 2.67 x 1.5 -> 3 x 2 pixels
        s = cam.scaled(f)
        fv = float(f)
        K = np.array([[200.0 * fv, 0, fv * 120.5 - 0.5], [0, 210.0 * fv, fv * 67.5 - 0.5], [0, 0, 1]])
        np.testing.assert_array_equal(s.K, K)
        assert s.image_size == (int(round(240 * fv)), int(round(135 * fv)))
