"""IMU orientation helpers."""

from __future__ import annotations

from typing import Any

import numpy as np

from . import quat
from ._validate import as_float_array, check_finite, check_last_dim
from .errors import QuaternionError, ShapeError

__all__ = ["bone_orientation"]


def _orientation(q: Any, name: str) -> np.ndarray:
    """(..., 4) finite float64 quaternions, none zero; errors name ``name`` and the index.

    Only a quaternion with four zero components is zero: a tiny one (a sum of squares that
    underflows, components below ~1e-162) is an orientation like any other, as
    :func:`deepfuse.quat.multiply` and :func:`deepfuse.geometry.bone_directions_local` take it."""
    a = as_float_array(q, name)
    check_last_dim(a, 4, name)
    check_finite(a, name)
    zero = ~a.any(axis=-1)
    if zero.any():
        bad = tuple(int(i) for i in np.argwhere(zero)[0])
        raise QuaternionError(f"{name}{list(bad) if bad else ''}: is a zero quaternion, not an orientation")
    return a


def bone_orientation(q_imu: Any, q_ref: Any, q_bone_calib: Any) -> np.ndarray:
    """Global bone orientation ``q_ref ⊗ q_imu ⊗ conj(q_bone_calib)``.

    q_imu : (..., 4) w-first sensor-to-IMU-world orientations (one per frame and sensor);
    q_ref : (..., 4) IMU world to Vicon world; q_bone_calib : (..., 4) sensor-to-bone offset.
    All broadcast (typically (N, 13, 4), (13, 4), (13, 4)). Returns (..., 4) bone-to-world (the
    product as it is: unit when the inputs are).

    Raises :class:`~deepfuse.errors.DTypeError`, :class:`~deepfuse.errors.ShapeError` (not
    (..., 4), shapes that do not broadcast), :class:`~deepfuse.errors.NonFiniteError` and
    :class:`~deepfuse.errors.QuaternionError` (a zero quaternion; a product that overflows or
    underflows to zero or to subnormal values, from inputs far from unit norm), each naming the
    argument. Tiny non-zero inputs are fine while their products stay normal float64 values.
    """
    a = _orientation(q_imu, "q_imu")
    r = _orientation(q_ref, "q_ref")
    c = _orientation(q_bone_calib, "q_bone_calib")
    try:
        np.broadcast_shapes(a.shape, r.shape, c.shape)
    except ValueError:
        raise ShapeError(
            f"q_imu, q_ref, q_bone_calib: shapes {a.shape}, {r.shape} and {c.shape} do not broadcast"
        ) from None
    out = _product(quat.multiply(_product(quat.multiply(r, a)), quat.conjugate(c)))
    return out


def _product(q: np.ndarray) -> np.ndarray:
    """``q`` (a product of valid quaternions) if no row of it overflowed or underflowed (to zero,
    or to subnormal values that have lost precision: every ``|component|`` below the smallest
    normal float64); else QuaternionError."""
    fin = np.isfinite(q).all(axis=-1)
    bad = ~fin | (np.abs(q).max(axis=-1, initial=0.0) < np.finfo(np.float64).tiny)
    if bad.any():
        i = tuple(int(k) for k in np.argwhere(bad)[0])
        raise QuaternionError(
            f"q_ref ⊗ q_imu ⊗ conj(q_bone_calib){list(i) if i else ''}: the product "
            f"{'overflows' if not fin[i] else 'underflows to zero or to subnormal values'}; the inputs should be "
            "unit quaternions"
        )
    return q
