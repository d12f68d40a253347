"""Quaternions against scipy.spatial.transform.Rotation (which is x-y-z-w, scalar last)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

import deepfuse as df
from deepfuse import quat


def to_scipy(q):
    return Rotation.from_quat(np.roll(q, -1, axis=-1))


def from_scipy(r):
    return np.roll(r.as_quat(), 1, axis=-1)


def canon(q):
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


def random_q(rng, n):
    return from_scipy(Rotation.random(n, random_state=int(rng.integers(1 << 31))))


def test_multiply_matches_scipy_composition():
    rng = np.random.default_rng(0)
    a, b = random_q(rng, 200), random_q(rng, 200)
    ab = quat.multiply(a, b)
    np.testing.assert_allclose(canon(ab), canon(from_scipy(to_scipy(a) * to_scipy(b))), atol=1e-12)
    # Hamilton product by hand: i * j = k
    np.testing.assert_allclose(quat.multiply([0, 1, 0, 0], [0, 0, 1, 0]), [0, 0, 0, 1])


def test_rotate_and_matrix_match_scipy():
    rng = np.random.default_rng(1)
    q = random_q(rng, 300)
    v = rng.normal(size=(300, 3)) * 1000
    np.testing.assert_allclose(quat.rotate(q, v), to_scipy(q).apply(v), atol=1e-9)
    np.testing.assert_allclose(quat.to_matrix(q), to_scipy(q).as_matrix(), atol=1e-12)
    m = to_scipy(q).as_matrix()
    np.testing.assert_allclose(canon(quat.from_matrix(m)), canon(q), atol=1e-12)


@given(arrays(np.float64, (4,), elements=st.floats(-10, 10)).filter(lambda q: np.linalg.norm(q) > 1e-3))
def test_quaternion_matrix_round_trip(q):
    q = quat.normalize(q)
    back = quat.from_matrix(quat.to_matrix(q))
    assert back[0] >= 0
    # q and -q are the same rotation: equal up to sign
    assert abs(abs(float(back @ q)) - 1.0) < 1e-9
    np.testing.assert_allclose(quat.to_matrix(back), quat.to_matrix(q), atol=1e-9)
    assert abs(np.linalg.norm(back) - 1) < 1e-12


def test_conjugate_is_inverse_and_broadcasting():
    rng = np.random.default_rng(2)
    q = random_q(rng, 12).reshape(3, 4, 4)
    ident = quat.multiply(q, quat.conjugate(q))
    np.testing.assert_allclose(ident, np.broadcast_to([1, 0, 0, 0], ident.shape), atol=1e-12)
    one = random_q(rng, 1)[0]
    np.testing.assert_allclose(quat.multiply(one, q), quat.multiply(np.broadcast_to(one, q.shape), q))
    assert quat.rotate(q, [1.0, 0, 0]).shape == (3, 4, 3)


def test_bone_orientation_product_order():
    rng = np.random.default_rng(3)
    q_imu, q_ref, q_calib = random_q(rng, 13), random_q(rng, 1)[0], random_q(rng, 13)
    got = df.imu.bone_orientation(q_imu, q_ref, q_calib)
    expect = to_scipy(np.broadcast_to(q_ref, (13, 4))) * to_scipy(q_imu) * to_scipy(q_calib).inv()
    np.testing.assert_allclose(canon(got), canon(from_scipy(expect)), atol=1e-12)


def test_invalid_quaternions_raise():
    with pytest.raises(df.QuaternionError, match=r"q\[1\]: is a zero quaternion"):
        quat.normalize([[1, 0, 0, 0], [0, 0, 0, 0]])
    with pytest.raises(df.NonFiniteError):
        quat.multiply([np.nan, 0, 0, 1], [1, 0, 0, 0])
    with pytest.raises(df.QuaternionError, match="unit"):
        quat.rotate([2.0, 0, 0, 0], [1, 0, 0])
    with pytest.raises(df.ShapeError):
        quat.conjugate([1, 0, 0])
    with pytest.raises(df.ShapeError):
        quat.multiply(np.ones((2, 4)), np.ones((3, 4)))
    with pytest.raises(df.ArgumentError, match="not a rotation"):
        quat.from_matrix(np.diag([1.0, 1.0, -1.0]))
    assert quat.normalize(np.zeros((0, 4))).shape == (0, 4)
