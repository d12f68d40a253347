"""Small argument checks shared by the public API (messages name the argument), and the naming of
the Rust core's errors by the index in the caller's array (:func:`caller_named`)."""

from __future__ import annotations

import math
import numbers
import operator
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from .errors import (
    ArgumentError,
    DeepfuseError,
    DTypeError,
    MissingInputError,
    NonFiniteError,
    QuaternionError,
    ShapeError,
)

_T = TypeVar("_T")


def as_float_array(x: Any, name: str, *, dtype: Any = np.float64) -> np.ndarray:
    """Return ``x`` as a C-contiguous float array (0-d stays 0-d), rejecting non-numeric dtypes
    (complex, object, string, ...) with :class:`DTypeError` naming ``name``."""
    if type(x) is np.ndarray and x.dtype == dtype and x.flags.c_contiguous:
        return x  # the usual case on the hot paths: nothing to check or convert
    try:
        arr = np.asarray(x)
    except Exception as exc:  # ragged lists and the like
        raise DTypeError(f"{name}: cannot be converted to a numeric array ({exc})") from exc
    kind = arr.dtype.kind
    if kind == "c":
        raise DTypeError(f"{name}: expected a real numeric array, got complex dtype {arr.dtype}")
    if kind not in "biuf":
        raise DTypeError(f"{name}: expected a real numeric array, got dtype {arr.dtype}")
    return np.asarray(arr, dtype=dtype, order="C")


def check_last_dim(arr: np.ndarray, n: int, name: str) -> None:
    if arr.ndim < 1 or arr.shape[-1] != n:
        raise ShapeError(f"{name}: expected shape (..., {n}), got {arr.shape}")


def check_finite(arr: np.ndarray, name: str) -> None:
    """:class:`NonFiniteError` naming ``name`` unless every value of ``arr`` is finite: ``"x: holds
    a non-finite value at index (1, 2)"`` (the first, in C order), or for a 0-d array, which has
    no index, ``"x: holds a non-finite value (nan)"``."""
    if arr.size and not np.all(np.isfinite(arr)):
        if arr.ndim == 0:
            raise NonFiniteError(f"{name}: holds a non-finite value ({arr[()]})")
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise NonFiniteError(f"{name}: holds a non-finite value at index {tuple(int(i) for i in bad)}")


def float_vector(x: Any, n: int, name: str) -> np.ndarray:
    arr = as_float_array(x, name)
    if arr.shape != (n,):
        raise ShapeError(f"{name}: expected shape ({n},), got {arr.shape}")
    check_finite(arr, name)
    return arr


def is_bool(x: Any) -> bool:
    """Whether ``x`` is a bool: a Python or numpy bool, or a 0-d bool array (never a number here)."""
    return isinstance(x, (bool, np.bool_)) or (isinstance(x, np.ndarray) and x.ndim == 0 and x.dtype == np.bool_)


def int_value(x: Any) -> int | None:
    """``x`` as an int if it is an integer: a Python or numpy integer (any ``numbers.Integral``
    but a bool), or a real number with an integral value (``2.0``, a 0-d array); else None
    (bools, 0-d bool arrays included, strings, None, NaN, infinities, fractions, complex numbers,
    arrays of one or more dimensions, anything else)."""
    if isinstance(x, numbers.Integral) and not isinstance(x, (bool, np.bool_)):  # int, np.integer, ...
        return int(x)
    f = float_value(x)
    if f is None or is_bool(x) or not f.is_integer():
        return None
    return int(f)


def float_value(x: Any) -> float | None:
    """``x`` as a float if it is a real number (Python or numpy scalar, 0-d array, ...), else None
    (strings, None, complex numbers, arrays of one or more dimensions). NaN and infinities are
    returned as they are."""
    if isinstance(x, (str, bytes, complex, np.complexfloating)) or x is None:
        return None
    if isinstance(x, np.ndarray) and (x.ndim or not (np.issubdtype(x.dtype, np.number) or x.dtype == np.bool_)
                                      or np.iscomplexobj(x)):  # fmt: skip
        return None
    try:
        return float(x)
    except (TypeError, ValueError, OverflowError):
        return None


def check_int(
    x: Any,
    name: str,
    low: int | None = None,
    high: int | None = None,
    *,
    requirement: str | None = None,
    message: str | None = None,
) -> int:
    """``x`` as a Python int in ``low..high`` (a bound that is None: no limit on that side): the
    one integer check of the library's arguments, fields and options.

    Accepted: a Python or numpy integer, or a real number with an integral value (``2.0``,
    ``np.float32(3)``, a 0-d numeric array); see :func:`int_value`. Refused with
    :class:`DTypeError` (a ``TypeError``): a value that is no real number (None, a string or
    bytes, a complex number, a list, an array of one or more dimensions) and every bool (Python,
    numpy or a 0-d bool array: ``True`` is no count). Refused with :class:`ArgumentError` (a
    ``ValueError``): a fraction, NaN, an infinity, a number too large for a float that is no
    integer, or a value outside ``low..high``.

    Both read ``"<name>: <requirement>, got <x>"`` (``x`` by :func:`short_repr`), the requirement
    by default ``"expected an integer"``, ``"expected an integer >= <low>"``, ``"expected an
    integer <= <high>"`` or ``"expected an integer in <low>..<high>"``; pass ``requirement`` to
    word it otherwise (``"must be a positive integer"``), or ``message`` for the whole text (a
    message about more than this one value, such as a whole list)."""
    v = None if is_bool(x) else int_value(x)
    if v is not None and (low is None or v >= low) and (high is None or v <= high):
        return v
    if message is None:
        if requirement is None:
            if low is None and high is None:
                requirement = "expected an integer"
            elif high is None:
                requirement = f"expected an integer >= {low}"
            else:
                requirement = (
                    f"expected an integer <= {high}" if low is None else f"expected an integer in {low}..{high}"
                )
        message = f"{name}: {requirement}, got {short_repr(x)}"
    if v is None and (is_bool(x) or (float_value(x) is None and not isinstance(x, numbers.Real))):
        raise DTypeError(message)
    raise ArgumentError(message)


def as_int(x: Any, name: str, *, minimum: int | None = None, error: type[Exception] = ArgumentError) -> int:
    """``x`` as an int, at least ``minimum``, by :func:`check_int` (same values accepted, same
    message), but with every failure, a wrong type included, raised as ``error`` naming ``name``."""
    try:
        return check_int(x, name, minimum)
    except (ArgumentError, DTypeError) as exc:
        raise error(str(exc)) from None


def as_finite_float(x: Any, name: str, *, positive: bool = False, error: type[Exception] = ArgumentError) -> float:
    """``x`` as a finite float (``positive``: also > 0); else ``error`` naming ``name``."""
    v = float_value(x)
    if v is None or not math.isfinite(v) or (positive and v <= 0):
        raise error(f"{name}: expected a {'positive ' if positive else ''}finite number, got {x!r}")
    return v


def check_threshold(threshold: Any, name: str = "threshold") -> float:
    """A matte threshold as a float in [0, 1]; else :class:`ArgumentError` naming ``name``."""
    t = float_value(threshold)
    if t is None or not 0.0 <= t <= 1.0:
        raise ArgumentError(f"{name}: expected a float in [0, 1], got {threshold!r}")
    return t


def as_bool(x: Any, name: str) -> bool:
    """``x`` as a bool: a Python or numpy bool (or a 0-d bool array), or an integer-valued 0 or 1
    (``1``, ``0.0``, a 0-d numeric array); else :class:`ArgumentError` ``"<name>: expected True
    or False"``."""
    if is_bool(x):
        return bool(x)
    if int_value(x) in (0, 1):
        return bool(int_value(x))
    raise ArgumentError(f"{name}: expected True or False, got {x!r}")


def short_repr(value: Any, limit: int = 120) -> str:
    """``repr(value)`` for an error message: shortened past ``limit`` characters, and safe for
    integers too long to print (``repr`` of one past ``sys.get_int_max_str_digits()`` digits
    raises) and for objects whose ``repr`` fails."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 400:
        return f"an integer of about {int(value.bit_length() * math.log10(2)) + 1} digits"
    try:
        text = repr(value)
    except (ValueError, RecursionError):
        return f"a {type(value).__name__}"
    return text if len(text) <= limit else text[: limit - 5] + "[...]"


def as_path(x: Any, name: str, kind: str = "file") -> Path:
    """``Path(x)`` for a ``str`` or ``os.PathLike`` path (``kind``: ``"file"`` or ``"folder"``,
    for the message). A value that is no path (None, a number, bytes) is a :class:`DTypeError`
    ``"<name>: expected a file path (str or os.PathLike), got NoneType"``; a NUL character,
    which no file system takes, an :class:`ArgumentError`. Nothing is looked up on disk."""
    if not isinstance(x, (str, os.PathLike)) or not isinstance(os.fspath(x), str):
        raise DTypeError(f"{name}: expected a {kind} path (str or os.PathLike), got {type(x).__name__}")
    if "\x00" in os.fspath(x):
        raise ArgumentError(f"{name}: a {kind} path cannot hold a NUL character, got {os.fspath(x)!r}")
    return Path(x)


def existing_file(path: Any, what: str, name: str = "path") -> Path:
    """``path`` as a :class:`~pathlib.Path` once it names an existing file (``what`` words it:
    ``"results file"``): the check the readers of :mod:`deepfuse.outputs`, :mod:`deepfuse.metrics`
    and :mod:`deepfuse.plots` run before they open one. A value that is no path (an int or a bool, which
    ``open()`` would take for a file descriptor, None, bytes) is a
    :class:`~deepfuse.errors.DTypeError` and a path with a NUL character or an empty one an
    :class:`~deepfuse.errors.ArgumentError`, both naming ``name``; nothing there or a folder is a
    :class:`~deepfuse.errors.MissingInputError` (a ``FileNotFoundError``) naming ``name`` and the
    path: ``"path: runs/x.json: no such results file"``."""
    p = as_path(path, name)
    if not os.fspath(path):
        raise ArgumentError(f"{name}: expected a {what} path, got an empty string")
    if p.is_dir():
        raise MissingInputError(f"{name}: {p}: a folder, not a {what}")
    if not p.exists():
        raise MissingInputError(f"{name}: {p}: no such {what}")
    return p


def as_name(x: Any, name: str) -> str:
    """``x`` if it is a ``str`` (numpy's ``str_`` included); else :class:`ArgumentError` naming ``name``."""
    if not isinstance(x, str):
        raise ArgumentError(f"{name}: expected a name (str), got {x!r}")
    return x


def as_int_array(x: Any, name: str, minimum: int = 0) -> np.ndarray:
    """``x`` (any shape) flattened to a (N,) int64 array: integers, or finite floats with integral
    values, within int64 and all >= ``minimum``. Errors name ``name`` (and the flat index of the
    first bad value): :class:`DTypeError` for bools, complex, strings and ragged lists,
    :class:`NonFiniteError` for NaN or infinities, :class:`ArgumentError` for fractions, values
    beyond int64 and values below ``minimum``."""
    a = as_float_array(x, name, dtype=None)  # DTypeError for complex, strings, ragged lists
    if a.dtype.kind == "b":  # a mask passed for numbers
        raise DTypeError(f"{name}: expected integers, got a bool array")
    if a.dtype.kind == "f":
        check_finite(a, name)
        bad = np.flatnonzero((a != np.floor(a)).reshape(-1))
        if bad.size:
            raise ArgumentError(f"{name}[{int(bad[0])}]: expected an integer, got {float(a.reshape(-1)[bad[0]])!r}")
    if a.size and a.dtype.kind in "fu" and (a.max() >= 2**63 or (a.dtype.kind == "f" and a.min() < -(2**63))):
        raise ArgumentError(f"{name}: values beyond the int64 range ({float(a.min())!r} .. {float(a.max())!r})")
    out = np.asarray(a, dtype=np.int64).reshape(-1)
    low = np.flatnonzero(out < minimum)
    if low.size:
        raise ArgumentError(f"{name}[{int(low[0])}]: expected an integer >= {minimum}, got {int(out[low[0]])}")
    return out


#: ``(low, high)``: norms outside this range are computed after dividing by the largest
#: component (:func:`norm_rows`, :func:`stable_norm`; the Rust core's quaternion normalisation
#: uses the same range). Inside it a sum of squares of float64 components neither overflows nor
#: loses precision to subnormals.
SAFE_NORM_RANGE = (1e-150, 1e150)


def norm_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(xs, n)`` with ``xs / n`` the unit rows (last axis) of a float array.

    ``xs`` is ``x`` and ``n`` is ``np.linalg.norm(x, axis=-1, keepdims=True)`` for every row whose
    norm lies in [1e-150, 1e150], so ``xs / n`` there is exactly ``x / norm(x)``; a row whose sum
    of squares overflows (components above ~1e154) or loses precision to subnormals is first
    divided by its largest ``|component|``, as the Rust core's quaternion normalisation does.
    A zero row keeps ``n == 0``; a row with a NaN gives ``n == 0`` or NaN, one with an infinity
    ``n == 0`` or a non-finite ``n`` (callers check finiteness before, as every caller here does).
    """
    with np.errstate(over="ignore"):  # np.linalg.norm's own expression for a real axis norm, without its overhead
        n = np.sqrt(np.add.reduce(x * x, axis=-1, keepdims=True))
    lo, hi = SAFE_NORM_RANGE
    if not n.size or (n.min() >= lo and n.max() <= hi):  # the usual case
        return x, n
    odd = ~((n >= lo) & (n <= hi))[..., 0]
    m = np.max(np.abs(x[odd]), axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(m > 0, x[odd] / m, 0.0)
        x, n = x.copy(), n.copy()
        x[odd], n[odd] = s, np.linalg.norm(s, axis=-1, keepdims=True)
    return x, n


def unit_rows(x: np.ndarray) -> np.ndarray:
    """``x / |x|`` along the last axis of a finite float array with no zero row, exactly
    ``x / np.linalg.norm(x, ...)`` where that norm is in [1e-150, 1e150] (see :func:`norm_rows`)."""
    xs, n = norm_rows(x)
    return xs / n


def stable_norm(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` of a float array, exactly that where it lies in [1e-150,
    1e150]; elsewhere the rows are scaled by their largest ``|component|`` first, so the norm does
    not overflow or underflow before the result itself does. A row with a NaN gives NaN and one
    with an infinity (and no NaN) infinity, as ``np.linalg.norm`` does."""
    with np.errstate(over="ignore"):  # np.linalg.norm's own expression for a real axis norm
        n = np.sqrt(np.add.reduce(x * x, axis=-1))
    lo, hi = SAFE_NORM_RANGE
    if not n.size or (n.min() >= lo and n.max() <= hi):  # the usual case
        return n
    odd = ~((n >= lo) & (n <= hi))
    if np.any(odd):
        m = np.max(np.abs(x[odd]), axis=-1)  # NaN for a row with a NaN
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            scaled = np.where(m > 0, m * np.linalg.norm(x[odd] / m[:, None], axis=-1), 0.0)
        n[odd] = np.where(np.isfinite(m), scaled, m)  # m is NaN or inf there: the norm itself
    return n


#: Largest ``| |q| - 1 |`` of a quaternion taken for a unit one (and used normalised): 1e-3, the
#: Rust core's ``UNIT_TOLERANCE`` for :func:`deepfuse.quat.rotate` / :func:`~deepfuse.quat.to_matrix`.
#: Enough for values printed with 4 decimals (a norm off 1 by at most ~1e-4); a quaternion further
#: off is an error (:class:`~deepfuse.errors.QuaternionError`), never normalised: the dataset
#: readers, :func:`deepfuse.geometry.bone_directions_local` and :class:`deepfuse.Estimator` use it.
UNIT_QUAT_TOLERANCE = 1e-3

#: :func:`quat_faults` codes: a usable quaternion, one holding NaN or infinity, an all-zero one,
#: one whose norm is off 1 by more than :data:`UNIT_QUAT_TOLERANCE`.
QUAT_OK, QUAT_NON_FINITE, QUAT_ZERO, QUAT_NON_UNIT = 0, 1, 2, 3


def quat_faults(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(fault, norm)`` of float (..., 4) quaternions ``q``: int8 fault codes of shape
    ``q.shape[:-1]`` (:data:`QUAT_OK`, :data:`QUAT_NON_FINITE`, :data:`QUAT_ZERO` for four zero
    components, -0.0 included, or :data:`QUAT_NON_UNIT` for a norm off 1 by more than
    :data:`UNIT_QUAT_TOLERANCE`, a tiny or a huge one included) and the norms
    (:func:`stable_norm`: exactly ``np.linalg.norm(q, axis=-1)`` for the usable ones; 0 where
    non-finite)."""
    finite = np.isfinite(q).all(axis=-1)
    norm = stable_norm(np.where(finite[..., None], q, 0.0))
    fault = np.full(q.shape[:-1], QUAT_OK, dtype=np.int8)
    fault[np.abs(norm - 1.0) > UNIT_QUAT_TOLERANCE] = QUAT_NON_UNIT
    fault[finite & (norm == 0)] = QUAT_ZERO  # only four zero components give a norm of 0
    fault[~finite] = QUAT_NON_FINITE
    return fault, norm


def quat_fault_text(q: np.ndarray, fault: int, norm: float, zero: str = "zero") -> str:
    """What is wrong with the one quaternion ``q`` (4,) of :func:`quat_faults` code ``fault`` and
    norm ``norm``: ``"non-finite quaternion [nan, 0.0, 0.0, 1.0]"``, ``"zero quaternion [0.0,
    0.0, 0.0, 0.0]"`` (``zero`` names the zero kind: the readers say ``"zero-norm"``) or
    ``"quaternion [2.0, 0.0, 0.0, 0.0] has norm 2, expected a unit quaternion: norm 1 to within
    0.001"``."""
    values = np.asarray(q).tolist()
    if fault == QUAT_NON_FINITE:
        return f"non-finite quaternion {values}"
    if fault == QUAT_ZERO:
        return f"{zero} quaternion {values}"
    return (
        f"quaternion {values} has norm {float(norm):.6g}, expected a unit quaternion: "
        f"norm 1 to within {UNIT_QUAT_TOLERANCE:g}"
    )


def unit_bone_quats(q: np.ndarray, name: str = "bone_quats") -> np.ndarray:
    """Float (..., B, 4) IMU bone orientations ``q`` normalised (``q / |q|``), each checked to be a
    unit quaternion to within :data:`UNIT_QUAT_TOLERANCE`; else :class:`~deepfuse.errors.QuaternionError`
    naming the first bad one in C order by its index, its IMU bone (the last index) and, for a
    (N, B, 4) array, its frame, with the number of bad ones::

        bone_quats[2, 4]: zero quaternion [0.0, 0.0, 0.0, 0.0] (IMU bone 4, frame 2); 1 bad in all
        bone_quats[3]: quaternion [2.0, 0.0, 0.0, 0.0] has norm 2, expected a unit quaternion: norm 1 to
            within 0.001 (IMU bone 3); 1 bad in all

    The message of :func:`deepfuse.geometry.bone_directions_local` and :class:`deepfuse.Estimator`."""
    fault, norm = quat_faults(q)
    bad = fault != QUAT_OK
    if np.any(bad):
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        frame = f", frame {at[0]}" if len(at) == 2 else ""
        raise QuaternionError(
            f"{name}{_index_text(at)}: {quat_fault_text(q[at], int(fault[at]), float(norm[at]))} "
            f"(IMU bone {at[-1]}{frame}); {int(bad.sum())} bad in all"
        )
    return q / norm[..., None]


def as_index(index: Any, name: str = "index") -> int:
    """``index`` as an int: a Python or numpy integer (anything with ``__index__``, not a bool);
    else :class:`~deepfuse.errors.DTypeError` naming ``name`` (``int()`` would truncate 1.5 to 1
    and take ``True`` or ``"3"``). The range is the caller's to check."""
    if not isinstance(index, (bool, np.bool_)):
        try:
            return operator.index(index)
        except TypeError:
            pass
    raise DTypeError(f"{name}: expected an integer (int or numpy integer), got {short_repr(index)}")


# --- errors of the Rust core, named by the caller's index --------------------------------------
# The core sees its array arguments broadcast and flattened to (n, ...) rows, and its errors name
# a row of that flat array: the ``argument`` (``"q"``), the ``row`` and, for a NaN or infinity,
# the ``flat_index`` of the bad value (attributes of :class:`~deepfuse.errors.DeepfuseError`).
# These helpers turn that into the element's index in the array the caller passed: ``q[1, 2]``.

#: An argument's element shape -> the names of its components (others: ``element [i, j]``).
_COMPONENTS = {(4,): "wxyz", (3,): "xyz"}


def caller_index(row: int, lead: tuple[int, ...], own: tuple[int, ...]) -> tuple[int, ...]:
    """The index, into an argument of leading shape ``own``, of row ``row`` of the flat (n, ...)
    array the core saw: the argument broadcast to leading shape ``lead`` (``own`` itself where it
    was not broadcast) and flattened in C order. An axis of size 1 that was broadcast is index 0;
    leading axes the argument lacks are left out (a (4,) quaternion broadcast to (2, 4, 4) is
    ``()``). Example: row 5 of ``lead`` (2, 3) is ``(1, 2)`` for ``own`` (2, 3), ``(0, 2)`` for
    (1, 3) and ``(2,)`` for (3,)."""
    idx = np.unravel_index(row, lead) if lead else ()
    idx = idx[len(lead) - len(own) :]
    return tuple(0 if d == 1 else int(i) for i, d in zip(idx, own))


def _index_text(idx: tuple[int, ...]) -> str:
    """``"[1, 3]"`` for ``(1, 3)``; ``""`` for ``()`` (a single quaternion, vector or matrix)."""
    return f"[{', '.join(str(i) for i in idx)}]" if idx else ""


def caller_renamed(
    exc: DeepfuseError, args: dict[str, tuple[np.ndarray, tuple[int, ...], tuple[int, ...]]]
) -> DeepfuseError:
    """``exc`` (an error of the core, or one made like it, naming a row of a flattened argument by
    its ``argument``, ``row`` and ``flat_index`` attributes) as a new error of the same class that
    names the element by its index in the caller's array (:func:`caller_index`): ``"q[1, 2]: is
    a zero quaternion"``, or ``"q: ..."`` for an argument of one element. A non-finite value
    (``flat_index`` set) also names its component: ``"q[1, 1]: holds a non-finite value
    (component y is nan)"`` (``wxyz`` for a (4,) element, ``xyz`` for (3,), ``element [2, 1]``
    for others, such as a (3, 3) matrix). ``exc`` itself for an error about an argument not in
    ``args``, or about no row.

    args : name -> ``(a, lead, item)``: the argument as the caller gave it (after conversion to
    float64, before broadcasting), the leading shape it was broadcast to before flattening and
    the shape of one element (``(4,)`` a quaternion, ``(3,)`` a vector, ``(3, 3)`` a matrix).
    The new error has the same ``argument``, ``row`` and ``flat_index`` as ``exc`` (positions in
    the flat array the core saw) and the ``detail`` of its own message."""
    name = getattr(exc, "argument", None)
    if name not in args:
        return exc
    a, lead, item = args[name]
    own = a.shape[: a.ndim - len(item)]
    flat, row, detail = (getattr(exc, attr, None) for attr in ("flat_index", "row", "detail"))
    if isinstance(exc, NonFiniteError) and flat is not None:
        flat_row, within = divmod(int(flat), math.prod(item))
        idx = caller_index(flat_row, lead, own)
        comp = tuple(int(i) for i in np.unravel_index(within, item))
        which = f"component {_COMPONENTS[item][comp[0]]}" if item in _COMPONENTS else f"element {list(comp)}"
        detail = f"holds a non-finite value ({which} is {float(a[idx + comp])})"
    elif row is not None and detail is not None:
        idx = caller_index(int(row), lead, own)
    else:
        return exc
    new = type(exc)(f"{name}{_index_text(idx)}: {detail}")
    for attr, value in (("argument", name), ("row", row), ("flat_index", flat), ("detail", detail)):
        setattr(new, attr, value)
    return new


def caller_named(call: Callable[[], _T], **args: tuple[np.ndarray, tuple[int, ...], tuple[int, ...]]) -> _T:
    """``call()`` (a call of the Rust core on broadcast, flattened arguments), its errors naming
    the bad element by its index in the caller's arrays: a :class:`~deepfuse.errors.DeepfuseError`
    about one of ``args`` is raised as :func:`caller_renamed` makes it (``from None``: the core's
    flat-row message is not shown), any other as it is. ``args``: the arguments' layouts, as for
    :func:`caller_renamed` (``q=(q, q.shape[:-1], (4,))``)."""
    try:
        return call()
    except DeepfuseError as exc:
        new = caller_renamed(exc, args)
        if new is exc:
            raise
        raise new from None
