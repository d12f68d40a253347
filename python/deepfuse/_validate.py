"""Small argument checks shared by the public API (messages name the argument)."""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import DTypeError, NonFiniteError, ShapeError


def as_float_array(x: Any, name: str, *, dtype: Any = np.float64) -> np.ndarray:
    """Return ``x`` as a C-contiguous float array, rejecting non-numeric dtypes."""
    try:
        arr = np.asarray(x)
    except Exception as exc:  # ragged lists and the like
        raise DTypeError(f"{name}: cannot be converted to a numeric array ({exc})") from exc
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == np.bool_):
        raise DTypeError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.complexfloating):
        raise DTypeError(f"{name}: expected a real numeric array, got complex dtype {arr.dtype}")
    return np.ascontiguousarray(arr, dtype=dtype)


def check_last_dim(arr: np.ndarray, n: int, name: str) -> None:
    if arr.ndim < 1 or arr.shape[-1] != n:
        raise ShapeError(f"{name}: expected shape (..., {n}), got {arr.shape}")


def check_finite(arr: np.ndarray, name: str) -> None:
    if arr.size and not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise NonFiniteError(f"{name}: holds a non-finite value at index {tuple(int(i) for i in bad)}")


def float_vector(x: Any, n: int, name: str) -> np.ndarray:
    arr = as_float_array(x, name)
    if arr.shape != (n,):
        raise ShapeError(f"{name}: expected shape ({n},), got {arr.shape}")
    check_finite(arr, name)
    return arr
