"""Small vectorised rotation helpers for the generator (numpy only, no validation).

Quaternions are ``(..., 4)`` w-first Hamilton quaternions rotating column vectors
(``v' = q v q*``), the project convention. These helpers skip the public API's input checks
because the generator only feeds them its own finite, unit-norm values; the tests check them
against :mod:`scipy.spatial.transform`.
"""

from __future__ import annotations

import numpy as np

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
    """Hamilton product ``a ⊗ b`` of (..., 4) w-first quaternions (broadcasting)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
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


def qconj(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse for unit quaternions) of (..., 4) w-first quaternions."""
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) unit w-first quaternions -> (..., 3, 3) rotation matrices."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q, -1, 0)
    out = np.empty(q.shape[:-1] + (3, 3))
    out[..., 0, 0] = 1 - 2 * (y * y + z * z)
    out[..., 0, 1] = 2 * (x * y - w * z)
    out[..., 0, 2] = 2 * (x * z + w * y)
    out[..., 1, 0] = 2 * (x * y + w * z)
    out[..., 1, 1] = 1 - 2 * (x * x + z * z)
    out[..., 1, 2] = 2 * (y * z - w * x)
    out[..., 2, 0] = 2 * (x * z - w * y)
    out[..., 2, 1] = 2 * (y * z + w * x)
    out[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return out


def qrotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by (..., 4) unit quaternions (broadcasting)."""
    return np.einsum("...ij,...j->...i", quat_to_matrix(q), np.asarray(v, dtype=np.float64))


def matrix_to_quat(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit w-first quaternions with ``w >= 0``.

    Uses the largest-diagonal branch per element (numerically stable for every rotation).
    """
    m = np.asarray(m, dtype=np.float64)
    shape = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    n = m.shape[0]
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    branch = np.argmax(diag, axis=1)
    q = np.empty((n, 4))
    # branch 0: w largest
    b = branch == 0
    s = np.sqrt(np.maximum(1.0 + tr[b], 1e-300)) * 2
    q[b, 0] = 0.25 * s
    q[b, 1] = (m[b, 2, 1] - m[b, 1, 2]) / s
    q[b, 2] = (m[b, 0, 2] - m[b, 2, 0]) / s
    q[b, 3] = (m[b, 1, 0] - m[b, 0, 1]) / s
    # branch 1: x largest
    b = branch == 1
    s = np.sqrt(np.maximum(1.0 + m[b, 0, 0] - m[b, 1, 1] - m[b, 2, 2], 1e-300)) * 2
    q[b, 0] = (m[b, 2, 1] - m[b, 1, 2]) / s
    q[b, 1] = 0.25 * s
    q[b, 2] = (m[b, 0, 1] + m[b, 1, 0]) / s
    q[b, 3] = (m[b, 0, 2] + m[b, 2, 0]) / s
    # branch 2: y largest
    b = branch == 2
    s = np.sqrt(np.maximum(1.0 + m[b, 1, 1] - m[b, 0, 0] - m[b, 2, 2], 1e-300)) * 2
    q[b, 0] = (m[b, 0, 2] - m[b, 2, 0]) / s
    q[b, 1] = (m[b, 0, 1] + m[b, 1, 0]) / s
    q[b, 2] = 0.25 * s
    q[b, 3] = (m[b, 1, 2] + m[b, 2, 1]) / s
    # branch 3: z largest
    b = branch == 3
    s = np.sqrt(np.maximum(1.0 + m[b, 2, 2] - m[b, 0, 0] - m[b, 1, 1], 1e-300)) * 2
    q[b, 0] = (m[b, 1, 0] - m[b, 0, 1]) / s
    q[b, 1] = (m[b, 0, 2] + m[b, 2, 0]) / s
    q[b, 2] = (m[b, 1, 2] + m[b, 2, 1]) / s
    q[b, 3] = 0.25 * s
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q.reshape(shape + (4,))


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
