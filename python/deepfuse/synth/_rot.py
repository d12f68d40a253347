"""Small vectorised rotation helpers for the generator (numpy only, no validation).

Quaternions are ``(..., 4)`` w-first Hamilton quaternions rotating column vectors
(``v' = q v q*``), the project convention. Quaternion algebra goes through
:mod:`deepfuse.quat`; the axis rotations, continuity and random draws here are the generator's
own (the tests check them against :mod:`scipy.spatial.transform`).
"""

from __future__ import annotations

import numpy as np

from .. import quat as _q

__all__ = [
    "rx",
    "ry",
    "rz",
    "qmul",
    "qconj",
    "qrotate",
    "quat_to_matrix",
    "matrix_to_quat",
    "quat_from_axis_angle",
    "make_continuous",
    "random_rotation_quat",
    "CANON_TO_VICON",
    "Q_CANON_TO_VICON",
]


def _axis_rot(angle: np.ndarray, i: int, j: int) -> np.ndarray:
    a = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    k = 3 - i - j
    out[..., k, k] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def rx(angle) -> np.ndarray:
    """(...,) radians -> (..., 3, 3) rotation about +x."""
    return _axis_rot(angle, 1, 2)


def ry(angle) -> np.ndarray:
    """(...,) radians -> (..., 3, 3) rotation about +y."""
    return _axis_rot(angle, 2, 0)


def rz(angle) -> np.ndarray:
    """(...,) radians -> (..., 3, 3) rotation about +z."""
    return _axis_rot(angle, 0, 1)


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of (..., 4) w-first quaternions (broadcasting): ``deepfuse.quat.multiply``."""
    return _q.multiply(a, b)


def qmul_raw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of arbitrary (not necessarily unit, possibly zero) (..., 4) quaternions,
    e.g. with a time derivative; no validation."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64))
    return _q.hamilton_raw(a, b)


def qconj(q: np.ndarray) -> np.ndarray:
    """Conjugate of (..., 4) w-first quaternions: ``deepfuse.quat.conjugate``."""
    return _q.conjugate(q)


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit w-first quaternions -> (..., 3, 3) rotation matrices: ``deepfuse.quat.to_matrix``."""
    return _q.to_matrix(q)


def qrotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by (..., 4) unit quaternions (broadcasting): ``deepfuse.quat.rotate``."""
    return _q.rotate(q, v)


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit w-first quaternions with ``w >= 0``:
    ``deepfuse.quat.from_matrix``."""
    return _q.from_matrix(m)


def quat_from_axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """(..., 3) unit axes and (...,) radians -> (..., 4) w-first quaternions."""
    axis = np.asarray(axis, dtype=np.float64)
    half = 0.5 * np.asarray(angle, dtype=np.float64)
    return np.concatenate([np.cos(half)[..., None], np.sin(half)[..., None] * axis], axis=-1)


def quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    """(..., 3) rotation vectors (axis * radians) -> (..., 4) w-first quaternions."""
    v = np.asarray(v, dtype=np.float64)
    ang = np.linalg.norm(v, axis=-1)
    safe = np.where(ang > 1e-12, ang, 1.0)
    axis = np.where((ang > 1e-12)[..., None], v / safe[..., None], np.array([1.0, 0.0, 0.0]))
    return quat_from_axis_angle(axis, ang)


def make_continuous(q: np.ndarray, axis: int = 0) -> np.ndarray:
    """Flip signs along ``axis`` (time) so consecutive quaternions have a non-negative dot product."""
    q = np.moveaxis(np.array(q, dtype=np.float64), axis, 0)
    if q.shape[0] > 1:
        dots = np.sum(q[1:] * q[:-1], axis=-1)
        flips = np.cumsum(dots < 0, axis=0) % 2
        sign = np.ones(q.shape[:-1])
        sign[1:] = np.where(flips == 1, -1.0, 1.0)
        q = q * sign[..., None]
    return np.moveaxis(q, 0, axis)


def random_rotation_quat(rng: np.random.Generator, size: int) -> np.ndarray:
    """(size, 4) uniformly distributed random unit quaternions (w >= 0)."""
    q = rng.standard_normal((size, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q


#: Canonical (z-up) to Vicon (y-up) world rotation: ``vicon = M @ canonical = (x, z, -y)``
#: (a rotation of -90 degrees about +x).
CANON_TO_VICON: np.ndarray = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
CANON_TO_VICON.setflags(write=False)
#: The same rotation as a w-first quaternion.
Q_CANON_TO_VICON: np.ndarray = np.array([np.sqrt(0.5), -np.sqrt(0.5), 0.0, 0.0])
Q_CANON_TO_VICON.setflags(write=False)
