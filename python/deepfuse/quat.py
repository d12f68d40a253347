"""Batched quaternion algebra (Rust core).

Arrays are ``(..., 4)`` **w-first** ``(w, x, y, z)``, Hamilton product, rotating column vectors
(``v' = q v q*``). Leading dimensions broadcast. Zero-norm or non-finite quaternions raise
:class:`~deepfuse.errors.QuaternionError` / :class:`~deepfuse.errors.NonFiniteError`; functions that
treat a quaternion as a rotation (:func:`rotate`, :func:`to_matrix`) also require unit norm to
within 1e-3 and use the normalised value.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np

from . import _ext
from ._threads import resolve
from ._validate import as_float_array, check_finite, check_last_dim, norm_rows
from .errors import AllocationError, ArgumentError, ShapeError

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


def identity(shape: int | tuple[int, ...] = ()) -> np.ndarray:
    """Identity quaternions of the given leading shape (an int n is ``(n,)``) -> (*shape, 4)."""

    def is_int(d: Any) -> bool:
        return isinstance(d, (int, np.integer)) and not isinstance(d, (bool, np.bool_))

    items: list[Any]  # the dimensions as given (anything for a bad shape), checked below
    if is_int(shape):
        items = [shape]
    elif isinstance(shape, (str, bytes)) or not isinstance(shape, (Iterable, np.ndarray)):
        items = [None]
    else:  # a tuple, list, range or 1-d integer array, as numpy takes shapes
        items = list(np.asarray(shape).reshape(-1)) if isinstance(shape, np.ndarray) else list(shape)
    if not all(is_int(d) and d >= 0 for d in items):
        raise ArgumentError(f"shape: expected a tuple of non-negative integers, got {shape!r}")
    dims = [int(d) for d in items]
    try:
        out = np.zeros(tuple(dims) + (4,))
    except (ValueError, MemoryError) as exc:
        raise AllocationError(f"shape: {tuple(dims)} identity quaternions do not fit in memory ({exc})") from exc
    out[..., 0] = 1.0
    return out


def from_axis_angle(axis: Any, angle: Any) -> np.ndarray:
    """Quaternion of a rotation by ``angle`` radians about ``axis`` (..., 3) -> (..., 4).

    ``axis`` need not be unit (it is normalised, scaled first where its norm would overflow or
    underflow); the leading shapes of ``axis`` and ``angle`` broadcast. A zero axis raises
    :class:`~deepfuse.errors.ArgumentError`, non-finite input :class:`~deepfuse.errors.NonFiniteError`.
    """
    axis = as_float_array(axis, "axis")
    check_last_dim(axis, 3, "axis")
    check_finite(axis, "axis")
    angle = as_float_array(angle, "angle")
    check_finite(angle, "angle")
    try:
        shape = np.broadcast_shapes(axis.shape[:-1], angle.shape)
    except ValueError as exc:
        raise ShapeError(f"axis, angle: leading shapes {axis.shape[:-1]} and {angle.shape} do not broadcast") from exc
    zero = np.all(axis == 0, axis=-1)
    if np.any(zero):
        at = ", ".join(str(int(i)) for i in np.argwhere(zero)[0]) if zero.ndim else ""
        raise ArgumentError(f"axis{f'[{at}]' if at else ''}: must be non-zero")
    axis, n = norm_rows(axis)
    half = angle[..., None] / 2.0
    v = np.broadcast_to(np.sin(half) * axis / n, shape + (3,))
    return np.concatenate([np.broadcast_to(np.cos(half), shape + (1,)), v], axis=-1)
