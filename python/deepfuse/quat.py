"""Batched quaternion algebra (Rust core).

Arrays are ``(..., 4)`` **w-first** ``(w, x, y, z)``, Hamilton product, rotating column vectors
(``v' = q v q*``). Leading dimensions broadcast. Zero or non-finite quaternions raise
:class:`~deepfuse.errors.QuaternionError` / :class:`~deepfuse.errors.NonFiniteError`; functions that
treat a quaternion as a rotation (:func:`rotate`, :func:`to_matrix`) also require unit norm to
within 1e-3 and use the normalised value. A non-zero quaternion is never taken for a zero one,
however small: one whose sum of squares underflows to 0 (components below ~1e-162) is normalised
after scaling by its largest component (:data:`~deepfuse._validate.SAFE_NORM_RANGE`), as the
core does for norms outside that range, and is multiplied and conjugated as it is.

Errors name the bad element by its index in the caller's array: a zero quaternion at ``q[1, 3]``
of an (N, 4, 4) input is ``q[1, 3]`` (a single (4,) quaternion has no index: ``q``), whatever the
core saw after broadcasting and flattening (read from the ``argument``, ``row`` and ``flat_index``
attributes of the core's errors, never from their messages); a NaN or infinity also says which
component holds it.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any, TypeVar

import numpy as np

from . import _ext
from ._threads import resolve
from ._validate import (
    UNIT_QUAT_TOLERANCE,
    as_float_array,
    caller_named,
    check_finite,
    check_last_dim,
    norm_rows,
    stable_norm,
)
from .errors import AllocationError, ArgumentError, DeepfuseError, QuaternionError, ShapeError

__all__ = ["multiply", "conjugate", "normalize", "rotate", "to_matrix", "from_matrix", "identity", "from_axis_angle"]


_E = TypeVar("_E", bound=DeepfuseError)


def _core_error(cls: type[_E], argument: str, row: int | None, detail: str) -> _E:
    """An error of class ``cls`` for row ``row`` of the flat argument ``argument``, with the
    attributes the core's errors carry (see :class:`~deepfuse.errors.DeepfuseError`)."""
    exc = cls(f"{argument}{'' if row is None else f'[{row}]'}: {detail}")
    for attr, value in (("argument", argument), ("row", row), ("flat_index", None), ("detail", detail)):
        setattr(exc, attr, value)
    return exc


def _quat(q: Any, name: str) -> np.ndarray:
    arr = as_float_array(q, name)
    check_last_dim(arr, 4, name)
    return arr


def _underflowing(flat: np.ndarray) -> np.ndarray:
    """(n,) bool: the rows of finite (n, 4) ``flat`` that are non-zero but whose sum of squares
    underflows to 0, which the core's check (``|q| == 0``) takes for zero quaternions.

    Only called once the core has refused an array with a QuaternionError, so valid input pays
    nothing for it."""
    with np.errstate(under="ignore", over="ignore"):
        zero_norm = np.add.reduce(flat * flat, axis=-1) == 0
    return zero_norm & flat.any(axis=-1)


def _scaled(flat: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """A copy of (n, 4) ``flat`` with ``rows`` divided by their largest ``|component|``: the
    scaling the core's normalisation applies to a norm outside SAFE_NORM_RANGE, here so that the
    core's zero check sees the non-zero quaternion it is."""
    out = flat.copy()
    out[rows] = flat[rows] / np.abs(flat[rows]).max(axis=-1, keepdims=True)
    return out


def hamilton_raw(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products ``a ⊗ b`` of float64 (..., 4) w-first quaternions of the same shape, not
    checked (any norm, zero included), term for term in the Rust core's order (so the same
    float64 values as :func:`multiply`, bit for bit, where that accepts them); underflow is
    silent."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    with np.errstate(under="ignore"):
        return np.stack(
            [
                aw * bw - ax * bx - ay * by - az * bz,
                aw * bx + ax * bw + ay * bz - az * by,
                aw * by - ax * bz + ay * bw + az * bx,
                aw * bz + ax * by - ay * bx + az * bw,
            ],
            axis=-1,
        )


def multiply(a: Any, b: Any, *, num_threads: int | None = None) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of (..., 4) arrays (broadcasting) -> (..., 4).

    Zero quaternions raise :class:`~deepfuse.errors.QuaternionError` naming ``a[i, j]`` or
    ``b[i, j]`` (the index into that argument as given, before broadcasting); tiny non-zero ones
    are multiplied as they are."""
    a0, b0 = _quat(a, "a"), _quat(b, "b")
    try:
        a, b = np.broadcast_arrays(a0, b0)
    except ValueError as exc:
        raise ShapeError(f"a, b: shapes {a0.shape} and {b0.shape} do not broadcast") from exc
    lead = a.shape[:-1]
    return caller_named(lambda: _multiply(a, b, num_threads), a=(a0, lead, (4,)), b=(b0, lead, (4,)))


def _multiply(a: np.ndarray, b: np.ndarray, num_threads: int | None) -> np.ndarray:
    """:func:`multiply` of broadcast (..., 4) float64 ``a``, ``b`` (errors name flat rows)."""
    shape = a.shape
    fa, fb = np.ascontiguousarray(a).reshape(-1, 4), np.ascontiguousarray(b).reshape(-1, 4)
    threads = resolve(num_threads)
    try:
        return _ext.quat_multiply(fa, fb, threads).reshape(shape)
    except QuaternionError:
        tiny_a, tiny_b = _underflowing(fa), _underflowing(fb)
        if not (tiny_a.any() or tiny_b.any()):
            raise  # a zero quaternion: the core's message
    # Checked again with the tiny rows scaled up (a zero one still raises, named as before); the
    # products of the rows with a tiny factor are then computed here, as the core would have.
    out = _ext.quat_multiply(_scaled(fa, tiny_a), _scaled(fb, tiny_b), threads)
    rows = tiny_a | tiny_b
    out[rows] = hamilton_raw(fa[rows], fb[rows])
    return out.reshape(shape)


def conjugate(q: Any) -> np.ndarray:
    """Conjugate ``(w, -x, -y, -z)``; the inverse of a unit quaternion.

    q : (..., 4) w-first ``(w, x, y, z)`` quaternions, any non-zero norm (kept: not normalised).
    Returns (..., 4) float64, w-first.
    Raises (:mod:`deepfuse.errors`): QuaternionError for a zero quaternion, NonFiniteError for
        NaN or infinity (each naming ``q[i, j]``, its index in ``q``); ShapeError for a last axis
        other than 4; DTypeError for a non-numeric array.
    """
    q = _quat(q, "q")
    return caller_named(lambda: _conjugate(q), q=(q, q.shape[:-1], (4,)))


def _conjugate(q: np.ndarray) -> np.ndarray:
    """:func:`conjugate` of (..., 4) float64 ``q`` (errors name flat rows)."""
    flat = q.reshape(-1, 4)
    try:
        return _ext.quat_conjugate(flat).reshape(q.shape)
    except QuaternionError:
        tiny = _underflowing(flat)
        if not tiny.any():
            raise
    out = _ext.quat_conjugate(_scaled(flat, tiny))  # a zero quaternion still raises
    out[tiny] = flat[tiny] * np.array([1.0, -1.0, -1.0, -1.0])  # exact, as the core's negation
    return out.reshape(q.shape)


def normalize(q: Any) -> np.ndarray:
    """Unit-norm copy of (..., 4) quaternions (zero or non-finite ones raise).

    Tiny non-zero quaternions, whose sum of squares underflows, are divided by their largest
    component first, as the core does for any norm outside ``SAFE_NORM_RANGE``."""
    q = _quat(q, "q")
    return caller_named(lambda: _normalize(q), q=(q, q.shape[:-1], (4,)))


def _normalize(q: np.ndarray) -> np.ndarray:
    """:func:`normalize` of (..., 4) float64 ``q`` (errors name flat rows)."""
    flat = q.reshape(-1, 4)
    try:
        return _ext.quat_normalize(flat).reshape(q.shape)
    except QuaternionError:
        tiny = _underflowing(flat)
        if not tiny.any():
            raise
    # q / max|q| is the first step of the core's own scaled normalisation, so the result is the
    # one the core gives every other norm outside SAFE_NORM_RANGE (a zero quaternion still raises)
    return _ext.quat_normalize(_scaled(flat, tiny)).reshape(q.shape)


def _unit_checked(flat: np.ndarray, name: str, call: Any) -> np.ndarray:
    """``call(flat)`` (a core function that takes (n, 4) unit quaternions); where the core refuses
    a tiny non-zero quaternion as a zero one, a QuaternionError saying it is not unit instead,
    with its norm (the core's other errors as they are)."""
    try:
        return call(flat)
    except QuaternionError:
        tiny = _underflowing(flat)
        if not tiny.any():
            raise
        # the core reports the first row that fails its check (zero, or | |q| - 1 | > its
        # UNIT_TOLERANCE, 1e-3 = UNIT_QUAT_TOLERANCE), summing squares in its order; tiny rows
        # fail it, so it is this row or an earlier one
        with np.errstate(under="ignore", over="ignore", invalid="ignore"):
            x = flat
            n = np.sqrt(((x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1]) + x[:, 2] * x[:, 2]) + x[:, 3] * x[:, 3])
            fail = (n == 0) | (np.abs(n - 1.0) > UNIT_QUAT_TOLERANCE)
        i = int(np.argmax(fail))
        if not tiny[i]:
            raise
        norm = float(stable_norm(flat[i : i + 1])[0])
    raise _core_error(QuaternionError, name, i, f"has norm {norm:.6g}, expected a unit quaternion (normalize it first)")


def rotate(q: Any, v: Any, *, num_threads: int | None = None) -> np.ndarray:
    """Rotate vectors by unit quaternions: ``q v q*``.

    q : (..., 4) w-first ``(w, x, y, z)`` unit quaternions (norm 1 to within 1e-3; the
        normalised value is used).
    v : (..., 3) vectors (any unit: the result has the same); the leading shapes of ``q`` and
        ``v`` broadcast.
    num_threads : 1..1024 or None (default: the process default, ``DEEPFUSE_NUM_THREADS``).
    Returns (..., 3) float64, the broadcast leading shape.
    Raises (:mod:`deepfuse.errors`): QuaternionError for a zero quaternion or one whose norm is
        off 1 by more than 1e-3 (normalize it first); NonFiniteError for NaN or infinity in q or
        v (each naming ``q[i]`` / ``v[i]``); ShapeError for a wrong last axis or leading shapes
        that do not broadcast; DTypeError for a non-numeric array; ArgumentError for a bad
        num_threads.
    """
    q = _quat(q, "q")
    v = as_float_array(v, "v")
    check_last_dim(v, 3, "v")
    try:
        shape = np.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    except ValueError as exc:
        raise ShapeError(f"q, v: leading shapes {q.shape[:-1]} and {v.shape[:-1]} do not broadcast") from exc
    qb = np.ascontiguousarray(np.broadcast_to(q, shape + (4,))).reshape(-1, 4)
    vb = np.ascontiguousarray(np.broadcast_to(v, shape + (3,))).reshape(-1, 3)
    threads = resolve(num_threads)

    def core(f: np.ndarray) -> np.ndarray:
        return _ext.quat_rotate(f, vb, threads)

    out = caller_named(lambda: _unit_checked(qb, "q", core), q=(q, shape, (4,)), v=(v, shape, (3,)))
    return out.reshape(shape + (3,))


def to_matrix(q: Any) -> np.ndarray:
    """Rotation matrices of unit quaternions.

    q : (..., 4) w-first ``(w, x, y, z)`` unit quaternions (norm 1 to within 1e-3; the
        normalised value is used).
    Returns (..., 3, 3) float64 rotation matrices: ``M @ v`` is ``rotate(q, v)`` up to rounding.
    Raises (:mod:`deepfuse.errors`): QuaternionError for a zero quaternion or one whose norm is
        off 1 by more than 1e-3; NonFiniteError for NaN or infinity (naming ``q[i]``);
        ShapeError for a last axis other than 4; DTypeError for a non-numeric array.
    """
    q = _quat(q, "q")
    out = caller_named(lambda: _unit_checked(q.reshape(-1, 4), "q", _ext.quat_to_matrix), q=(q, q.shape[:-1], (4,)))
    return out.reshape(q.shape[:-1] + (3, 3))


def from_matrix(m: Any) -> np.ndarray:
    """Unit quaternions of rotation matrices.

    m : (..., 3, 3) rotation matrices: orthonormal with determinant +1 to within 1e-5
        (``max |M M^T - I| <= 1e-5`` and ``det M > 0``).
    Returns (..., 4) float64 w-first ``(w, x, y, z)`` unit quaternions with ``w >= 0`` (``q`` and
        ``-q`` are the same rotation).
    Raises (:mod:`deepfuse.errors`): ArgumentError for a matrix that is no rotation within that
        tolerance (a reflection, a scaled matrix; naming ``m[i]`` and giving ``|M M^T - I|`` and
        ``det``); NonFiniteError for NaN or infinity; ShapeError for a shape other than
        (..., 3, 3); DTypeError for a non-numeric array.
    """
    m = as_float_array(m, "m")
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ShapeError(f"m: expected shape (..., 3, 3), got {m.shape}")
    out = caller_named(lambda: _ext.quat_from_matrix(m.reshape(-1, 3, 3)), m=(m, m.shape[:-2], (3, 3)))
    return out.reshape(m.shape[:-2] + (4,))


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
