"""Batched quaternion algebra (Rust core).

Arrays are ``(..., 4)`` **w-first** ``(w, x, y, z)``, Hamilton product, rotating column vectors
(``v' = q v q*``). Leading dimensions broadcast. Zero-norm or non-finite quaternions raise
:class:`~deepfuse.errors.QuaternionError` / :class:`~deepfuse.errors.NonFiniteError`; functions that
treat a quaternion as a rotation (:func:`rotate`, :func:`to_matrix`) also require unit norm to
within 1e-3 and use the normalised value.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from . import _ext
from ._threads import resolve
from ._validate import as_float_array, check_last_dim
from .errors import ShapeError

__all__ = ["multiply", "conjugate", "normalize", "rotate", "to_matrix", "from_matrix", "identity", "from_axis_angle"]


def _quat(q: Any, name: str) -> np.ndarray:
    arr = as_float_array(q, name)
    check_last_dim(arr, 4, name)
    return arr


def multiply(a: Any, b: Any, *, num_threads: int | None = None) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of (..., 4) arrays (broadcasting) -> (..., 4)."""
    a, b = _quat(a, "a"), _quat(b, "b")
    try:
        a, b = np.broadcast_arrays(a, b)
    except ValueError as exc:
        raise ShapeError(f"a, b: shapes {a.shape} and {b.shape} do not broadcast") from exc
    shape = a.shape
    out = _ext.quat_multiply(
        np.ascontiguousarray(a).reshape(-1, 4), np.ascontiguousarray(b).reshape(-1, 4), resolve(num_threads)
    )
    return out.reshape(shape)


def conjugate(q: Any) -> np.ndarray:
    """Conjugate ``(w, -x, -y, -z)``; the inverse of a unit quaternion. (..., 4) -> (..., 4)."""
    q = _quat(q, "q")
    return _ext.quat_conjugate(q.reshape(-1, 4)).reshape(q.shape)


def normalize(q: Any) -> np.ndarray:
    """Unit-norm copy of (..., 4) quaternions (zero or non-finite ones raise)."""
    q = _quat(q, "q")
    return _ext.quat_normalize(q.reshape(-1, 4)).reshape(q.shape)


def rotate(q: Any, v: Any, *, num_threads: int | None = None) -> np.ndarray:
    """Rotate vectors: q (..., 4) unit, v (..., 3), broadcasting -> (..., 3) = ``q v q*``."""
    q = _quat(q, "q")
    v = as_float_array(v, "v")
    check_last_dim(v, 3, "v")
    try:
        shape = np.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    except ValueError as exc:
        raise ShapeError(f"q, v: leading shapes {q.shape[:-1]} and {v.shape[:-1]} do not broadcast") from exc
    qb = np.ascontiguousarray(np.broadcast_to(q, shape + (4,))).reshape(-1, 4)
    vb = np.ascontiguousarray(np.broadcast_to(v, shape + (3,))).reshape(-1, 3)
    return _ext.quat_rotate(qb, vb, resolve(num_threads)).reshape(shape + (3,))


def to_matrix(q: Any) -> np.ndarray:
    """(..., 4) unit quaternions -> (..., 3, 3) rotation matrices."""
    q = _quat(q, "q")
    return _ext.quat_to_matrix(q.reshape(-1, 4)).reshape(q.shape[:-1] + (3, 3))


def from_matrix(m: Any) -> np.ndarray:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions with ``w >= 0``."""
    m = as_float_array(m, "m")
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ShapeError(f"m: expected shape (..., 3, 3), got {m.shape}")
    return _ext.quat_from_matrix(m.reshape(-1, 3, 3)).reshape(m.shape[:-2] + (4,))


def identity(shape: tuple[int, ...] = ()) -> np.ndarray:
    """Identity quaternions of the given leading shape -> (*shape, 4)."""
    out = np.zeros(tuple(shape) + (4,))
    out[..., 0] = 1.0
    return out


def from_axis_angle(axis: Any, angle: Any) -> np.ndarray:
    """Quaternion of a rotation by ``angle`` radians about ``axis`` (..., 3) -> (..., 4)."""
    axis = as_float_array(axis, "axis")
    check_last_dim(axis, 3, "axis")
    angle = np.asarray(angle, dtype=np.float64)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    if np.any(n == 0):
        raise ShapeError("axis: must be non-zero")
    half = angle[..., None] / 2.0
    return np.concatenate([np.cos(half), np.sin(half) * axis / n], axis=-1)
