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


# --- the structured attributes of the core's errors (what quat.py names elements from) ------------


def _raised(call, *args):
    with pytest.raises(df.errors.DeepfuseError) as info:
        call(*args)
    e = info.value
    return type(e), e.argument, e.row, e.flat_index, e.detail, str(e)


def test_core_errors_carry_argument_row_and_flat_index():
    from deepfuse import _ext

    q = np.tile([1.0, 0.0, 0.0, 0.0], (5, 1))
    q[3] = 0.0
    assert _raised(_ext.quat_normalize, q) == (
        df.QuaternionError, "q", 3, None, "is a zero quaternion", "q[3]: is a zero quaternion"
    )  # fmt: skip
    q[3] = [2.0, 0.0, 0.0, 0.0]
    cls, arg, row, flat, detail, _ = _raised(_ext.quat_to_matrix, q)
    assert (cls, arg, row, flat) == (df.QuaternionError, "q", 3, None)
    assert detail.startswith("has norm 2.0")
    b = np.tile([1.0, 0.0, 0.0, 0.0], (4, 1))
    b[2] = 0.0
    assert _raised(_ext.quat_multiply, b[:1].repeat(4, 0), b, 1)[:3] == (df.QuaternionError, "b", 2)
    # non-finite: the flat index into the (n, k) data, and no row
    q[3] = [1.0, 0.0, 0.0, 0.0]
    q[2, 1] = np.nan  # element 2 * 4 + 1
    assert _raised(_ext.quat_conjugate, q)[:4] == (df.NonFiniteError, "q", None, 9)
    v = np.zeros((5, 3))
    v[4, 2] = -np.inf  # element 4 * 3 + 2
    assert _raised(_ext.quat_rotate, np.tile([1.0, 0.0, 0.0, 0.0], (5, 1)), v, 1)[:4] == (
        df.NonFiniteError, "v", None, 14
    )  # fmt: skip
    # a matrix that is no rotation: ArgumentError with the row of the (n, 3, 3) array
    m = np.tile(np.eye(3), (3, 1, 1))
    m[1] = np.diag([1.0, 1.0, -1.0])
    assert _raised(_ext.quat_from_matrix, m)[:4] == (df.ArgumentError, "m", 1, None)
    # errors about a whole argument, or about none
    assert _raised(_ext.quat_conjugate, np.ones((2, 3)))[:4] == (df.ShapeError, "q", None, None)
    assert _raised(_ext.quat_multiply, b, b, 0)[:4] == (df.ArgumentError, "num_threads", None, None)
    cls, arg, row, flat, detail, text = _raised(_ext._panic_for_tests, 1)
    assert (cls, arg, row, flat) == (df.errors.InternalError, None, None, None)
    assert detail == text and "panicked" in text


def test_quat_names_elements_from_the_attributes_not_the_message(monkeypatch):
    """The index into the caller's array comes from ``argument``/``row``/``flat_index``: a
    different wording of the core's message changes nothing."""

    def core(flat):
        exc = df.QuaternionError("some other wording of the core's message")
        exc.argument, exc.row, exc.flat_index, exc.detail = "q", 7, None, "is a zero quaternion"
        raise exc

    monkeypatch.setattr(quat._ext, "quat_normalize", core)
    with pytest.raises(df.QuaternionError) as info:
        quat.normalize(np.ones((2, 4, 4)))  # flat row 7 is q[1, 3]
    assert str(info.value) == "q[1, 3]: is a zero quaternion"
    assert (info.value.argument, info.value.row, info.value.detail) == ("q", 7, "is a zero quaternion")

    def nonfinite(flat):
        exc = df.NonFiniteError("reworded")
        exc.argument, exc.row, exc.flat_index, exc.detail = "q", None, 30, "reworded"
        raise exc

    monkeypatch.setattr(quat._ext, "quat_normalize", nonfinite)
    q = np.ones((2, 4, 4))
    q[1, 3, 2] = 5.0  # the value the message reports is read from the caller's array
    with pytest.raises(df.NonFiniteError) as info:
        quat.normalize(q)
    assert str(info.value) == "q[1, 3]: holds a non-finite value (component y is 5.0)"
    assert (info.value.flat_index, info.value.detail) == (30, "holds a non-finite value (component y is 5.0)")


def test_errors_of_the_wrappers_keep_the_core_attributes():
    q = np.tile([1.0, 0.0, 0.0, 0.0], (2, 4, 1))
    q[1, 3] = 0.0
    with pytest.raises(df.QuaternionError) as info:
        quat.normalize(q)
    e = info.value
    assert (str(e), e.argument, e.row, e.flat_index, e.detail) == (
        "q[1, 3]: is a zero quaternion", "q", 7, None, "is a zero quaternion"
    )  # fmt: skip
    q[1, 3] = [1e-200, 0.0, 0.0, 0.0]  # refused by quat.py itself (tiny, not unit): same attributes
    with pytest.raises(df.QuaternionError) as info:
        quat.to_matrix(q)
    e = info.value
    assert (str(e), e.argument, e.row, e.flat_index) == (
        "q[1, 3]: has norm 1e-200, expected a unit quaternion (normalize it first)", "q", 7, None
    )  # fmt: skip
