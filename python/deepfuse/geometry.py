"""Cameras and voxel grids: the geometric conventions every module shares.

Conventions (see ``docs/conventions.md``):

* World frame right-handed, +z up, millimetres.
* ``x_cam = R @ X + t`` with ``R`` world-to-camera and ``t`` in mm; pinhole division, then an
  optional distortion model, then ``u = fx*x' + skew*y' + cx``, ``v = fy*y' + cy``.
* Pixel centres are at integer coordinates; a point falls in pixel ``(floor(u+0.5), floor(v+0.5))``.
* Voxel ``(i, j, k)`` of a grid has world centre
  ``center + Rz(yaw) @ ((i-(R-1)/2)*s, (j-(R-1)/2)*s, (k-(R-1)/2)*s)``.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sized
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ._validate import (
    as_float_array,
    check_finite,
    check_last_dim,
    float_value,
    float_vector,
    int_value,
    short_repr,
    unit_bone_quats,
)
from ._words import count as _count
from .errors import AllocationError, ArgumentError, CameraError, DTypeError, GridError, NonFiniteError, ShapeError

__all__ = [
    "Camera",
    "VoxelGrid",
    "DISTORTION_MODELS",
    "rz",
    "world_to_local",
    "local_to_world",
    "bone_directions_local",
    "index_to_local",
    "local_to_index",
]

#: Distortion models and the number of coefficients each takes.
DISTORTION_MODELS = {"none": 0, "opencv": 5, "h36m": 5}
_MODEL_CODE = {"none": 0, "opencv": 1, "h36m": 2}
#: Length of the flat float64 record a camera is handed to the Rust core as.
PACKED_CAMERA_LEN = 25
#: Largest image width or height (pixels) the Rust core takes.
MAX_IMAGE_SIDE = 1 << 20


class Camera:
    """A calibrated pinhole camera with optional lens distortion (docs/conventions.md).

    K : (3, 3) real array, intrinsics in pixels ``[[fx, skew, cx], [0, fy, cy], [0, 0, 1]]``,
        ``fx`` and ``fy`` non-zero.
    R : (3, 3) real array, world-to-camera rotation: a proper rotation to 1e-6
        (``max |R R^T - I| <= 1e-6``, ``det R > 0``).
    t : (3,) translation in mm, ``x_cam = R @ X + t``.
    dist : (D,) array-like of floats, or None (the same as the default ``()``): ``()`` (or all
        zeros) for ``"none"``; up to 5 ``(k1, k2, p1, p2, k3)`` for ``"opencv"`` (zero-padded);
        exactly 5 ``(k1, k2, k3, p1, p2)`` for ``"h36m"``.
    dist_model : ``"none"`` (default), ``"opencv"`` or ``"h36m"`` (:data:`DISTORTION_MODELS`).
    image_size : (W, H) image width and height in whole pixels, each in 1..2**20
        (:data:`MAX_IMAGE_SIDE`); default (1920, 1080).
    name : str, default ``"cam"``; errors call the camera ``Camera(<name>)``.
    The arrays are stored as read-only float64 (``dist`` padded to its model's length).
    Raises (:mod:`deepfuse.errors`): ShapeError for K, R or t of the wrong shape or an
        image_size that is no (W, H) pair; DTypeError for a non-numeric array or an image_size
        entry that is no real number (``"96"``, ``True``, a complex number); NonFiniteError
        for NaN or infinity in K, R, t or dist; CameraError for a K whose last row is not
        (0, 0, 1) or with a zero focal length, an R that is no rotation, an unknown dist_model,
        the wrong number of coefficients, or an image_size that is not whole, positive pixels
        within :data:`MAX_IMAGE_SIDE`.
    """

    __slots__ = ("K", "R", "t", "dist", "dist_model", "image_size", "name")

    def __init__(
        self,
        K: Any,
        R: Any,
        t: Any,
        dist: ArrayLike | None = (),
        dist_model: str = "none",
        image_size: tuple[int, int] = (1920, 1080),
        name: str = "cam",
    ) -> None:
        K = as_float_array(K, f"Camera({name}).K")
        if K.shape != (3, 3):
            raise ShapeError(f"Camera({name}).K: expected shape (3, 3), got {K.shape}")
        check_finite(K, f"Camera({name}).K")
        if K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise CameraError(f"Camera({name}).K: last row must be (0, 0, 1) and K[1,0] zero, got {K.tolist()}")
        if K[0, 0] == 0 or K[1, 1] == 0:
            raise CameraError(f"Camera({name}).K: singular intrinsics (fx={K[0, 0]}, fy={K[1, 1]})")
        R = as_float_array(R, f"Camera({name}).R")
        if R.shape != (3, 3):
            raise ShapeError(f"Camera({name}).R: expected shape (3, 3), got {R.shape}")
        check_finite(R, f"Camera({name}).R")
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        det = float(np.linalg.det(R))
        if err > 1e-6 or det < 0:
            raise CameraError(f"Camera({name}).R: not a rotation matrix (|R R^T - I| = {err:.2e}, det = {det:.6f})")
        t = float_vector(t, 3, f"Camera({name}).t")
        if not isinstance(dist_model, str) or dist_model not in DISTORTION_MODELS:
            raise CameraError(
                f"Camera({name}).dist_model: unknown model {dist_model!r}; expected one of {sorted(DISTORTION_MODELS)}"
            )
        d = as_float_array(dist if dist is not None else (), f"Camera({name}).dist").reshape(-1)
        check_finite(d, f"Camera({name}).dist")
        n = DISTORTION_MODELS[dist_model]
        if dist_model == "none":
            if d.size and np.any(d != 0):
                raise CameraError(f"Camera({name}).dist: model 'none' takes no coefficients, got {d.tolist()}")
            d = np.zeros(0)
        elif dist_model == "opencv":
            if d.size > n:
                raise CameraError(
                    f"Camera({name}).dist: opencv takes at most 5 coefficients (k1,k2,p1,p2,k3), got {d.size}"
                )
            d = np.concatenate([d, np.zeros(n - d.size)])
        elif d.size != n:
            raise CameraError(f"Camera({name}).dist: h36m takes exactly 5 coefficients (k1,k2,k3,p1,p2), got {d.size}")
        wf, hf = _image_size_pair(image_size, f"Camera({name}).image_size")
        if not (wf.is_integer() and hf.is_integer()):
            raise CameraError(f"Camera({name}).image_size: must be whole pixels, got {(wf, hf)}")
        w, h = int(wf), int(hf)
        if w <= 0 or h <= 0:
            raise CameraError(f"Camera({name}).image_size: must be positive, got {(w, h)}")
        if w > MAX_IMAGE_SIDE or h > MAX_IMAGE_SIDE:  # the Rust core's limit, named here rather than at first use
            size = f"{w} x {h}" if max(w, h) < 10**15 else f"{wf:.3g} x {hf:.3g}"
            raise CameraError(f"Camera({name}).image_size: {size} pixels, at most {MAX_IMAGE_SIDE} a side")
        for arr in (K, R, t, d):
            arr.setflags(write=False)
        self.K, self.R, self.t, self.dist = K, R, t, d
        self.dist_model = dist_model
        self.image_size = (w, h)
        self.name = str(name)

    # --- derived quantities -------------------------------------------------------------
    @property
    def width(self) -> int:
        """Image width W in pixels (``image_size[0]``)."""
        return self.image_size[0]

    @property
    def height(self) -> int:
        """Image height H in pixels (``image_size[1]``)."""
        return self.image_size[1]

    @property
    def center(self) -> np.ndarray:
        """(3,) camera centre in world mm: ``-R.T @ t``."""
        return -self.R.T @ self.t

    def packed(self) -> np.ndarray:
        """Flat float64 record handed to the Rust core (layout private to deepfuse)."""
        K = self.K
        d = np.zeros(5)
        d[: self.dist.size] = self.dist
        return np.concatenate(
            [
                [K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]],
                self.R.reshape(-1),
                self.t,
                [_MODEL_CODE[self.dist_model]],
                d,
                [self.image_size[0], self.image_size[1]],
            ]
        )

    # --- projection ---------------------------------------------------------------------
    def project(self, points: Any, *, num_threads: int | None = None) -> np.ndarray:
        """Project world points to pixel coordinates.

        points : (..., 3) world mm. Returns (..., 2) float64 ``(u, v)``; NaN for points behind the
        camera (``x_cam[2] <= 0``). Points outside the image keep their coordinates; see
        :meth:`pixels` for the visible-pixel lookup.
        """
        from . import _ext
        from ._threads import resolve

        threads = resolve(num_threads)
        pts = as_float_array(points, "points")
        check_last_dim(pts, 3, "points")
        flat = pts.reshape(-1, 3)
        uv = _ext.project_points(self.packed(), flat, threads)
        return uv.reshape(pts.shape[:-1] + (2,))

    def pixels(self, points: Any) -> tuple[np.ndarray, np.ndarray]:
        """Pixel indices ``(col, row)`` of world points and a mask of those that see the image.

        Returns ``(px, visible)`` with ``px`` (..., 2) int64 = ``floor(uv + 0.5)`` (0 where not
        visible) and ``visible`` (...,) bool: in front of the camera and inside ``image_size``.
        """
        uv = self.project(points)
        # The image test runs on the rounded floats, before any cast: a point just in front of the
        # camera plane projects to |u| ~ 1e300, which no int64 holds (the cast would warn and give
        # a platform-dependent value). NaN (behind the camera) fails every comparison.
        f = np.floor(uv + 0.5)
        ok = (f[..., 0] >= 0) & (f[..., 0] < self.width) & (f[..., 1] >= 0) & (f[..., 1] < self.height)
        px = np.zeros(uv.shape, dtype=np.int64)
        px[ok] = f[ok].astype(np.int64)
        return px, ok

    def scaled(self, factor: float) -> Camera:
        """The same camera for an image resampled by ``factor`` (e.g. 0.25 for 1920x1080 -> 480x270).

        Pixel areas scale about the image corner, so with pixel centres at integers
        ``u' = factor*(u + 0.5) - 0.5``. ``image_size`` is rounded to the nearest integer.

        factor : a positive finite real number (not a string or a bool). A factor that is none, or
        whose image would be under 1 or over :data:`MAX_IMAGE_SIDE` pixels a side, raises
        :class:`~deepfuse.errors.CameraError` naming ``factor``.
        """
        f = _real_number(factor)
        if f is None or not (f > 0 and math.isfinite(f)):
            raise CameraError(
                f"Camera({self.name}).scaled: factor must be a positive finite real number, got {short_repr(factor)}"
            )
        w, h = self.width * f, self.height * f
        if max(w, h) > MAX_IMAGE_SIDE:  # also a product that overflowed to infinity
            raise CameraError(
                f"Camera({self.name}).scaled: factor {factor} gives an image of {w:.6g} x {h:.6g} pixels, at most "
                f"{MAX_IMAGE_SIDE} a side"
            )
        size = (int(round(w)), int(round(h)))
        if min(size) < 1:  # named here: Camera() would blame image_size, which the caller never passed
            raise CameraError(
                f"Camera({self.name}).scaled: factor {factor} gives an image of {w:.6g} x {h:.6g} pixels "
                f"(rounded to {size[0]} x {size[1]}), at least 1 a side"
            )
        K = self.K.copy()
        K[0, 0] *= f
        K[1, 1] *= f
        K[0, 1] *= f
        K[0, 2] = f * (K[0, 2] + 0.5) - 0.5
        K[1, 2] = f * (K[1, 2] + 0.5) - 0.5
        return Camera(K, self.R, self.t, self.dist, self.dist_model, size, self.name)

    def isclose(self, other: Camera, *, rtol: float = 1e-9, atol: float = 1e-9) -> bool:
        """True if both cameras have the same model, size and parameters to the given tolerance.

        rtol, atol : non-negative real numbers (as :func:`numpy.allclose` takes them); a value that
        is no real number (None, a string, a bool) raises :class:`~deepfuse.errors.DTypeError`, a
        negative or NaN one :class:`~deepfuse.errors.ArgumentError`, naming it."""
        for tol, tname in ((rtol, "rtol"), (atol, "atol")):
            v = _real_number(tol)
            if v is None:
                raise DTypeError(f"Camera({self.name}).isclose: {tname} must be a real number, got {short_repr(tol)}")
            if not v >= 0:  # NaN too
                raise ArgumentError(f"Camera({self.name}).isclose: {tname} must be >= 0, got {short_repr(tol)}")
        return (
            isinstance(other, Camera)
            and self.dist_model == other.dist_model
            and self.image_size == other.image_size
            and np.allclose(self.K, other.K, rtol=rtol, atol=atol)
            and np.allclose(self.R, other.R, rtol=rtol, atol=atol)
            and np.allclose(self.t, other.t, rtol=rtol, atol=atol)
            and self.dist.shape == other.dist.shape
            and np.allclose(self.dist, other.dist, rtol=rtol, atol=atol)
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Camera) and self.isclose(other, rtol=0.0, atol=0.0) and self.name == other.name

    __hash__ = None  # type: ignore[assignment]  # unhashable (value equality); typeshed declares a method

    def to_dict(self) -> dict:
        """JSON-serialisable description; ``Camera.from_dict`` inverts it exactly."""
        return {
            "name": self.name,
            "K": self.K.tolist(),
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "dist": self.dist.tolist(),
            "dist_model": self.dist_model,
            "image_size": list(self.image_size),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Camera:
        """The camera of a :meth:`to_dict` description (``K``, ``R``, ``t``, ``image_size`` required)."""
        if not isinstance(d, Mapping):
            raise DTypeError(f"Camera.from_dict: expected a mapping, got {type(d).__name__}")
        missing = [k for k in ("K", "R", "t", "image_size") if k not in d]
        if missing:
            raise ArgumentError(
                f"Camera.from_dict: missing {', '.join(map(repr, missing))} (have {sorted(map(str, d))})"
            )
        return cls(
            d["K"],
            d["R"],
            d["t"],
            d.get("dist", ()),
            d.get("dist_model", "none"),
            d["image_size"],  # as given: the constructor checks it (tuple("96") made a 9 x 6 camera)
            d.get("name", "cam"),
        )

    def __repr__(self) -> str:
        return (
            f"Camera(name={self.name!r}, f=({self.K[0, 0]:.1f}, {self.K[1, 1]:.1f}), "
            f"c=({self.K[0, 2]:.1f}, {self.K[1, 2]:.1f}), dist_model={self.dist_model!r}, "
            f"image_size={self.image_size}, center_mm={np.round(self.center, 1).tolist()})"
        )


def _image_size_pair(image_size: Any, name: str) -> tuple[float, float]:
    """``(W, H)`` of an ``image_size`` as two floats, not yet checked to be whole or in range.

    Taken: a pair of real numbers (a tuple, list, other iterable, or a (2,) integer or float
    array). Refused, naming ``name``: anything that is no pair (a string, a number, None, one or
    three or a million values: counted before anything is read or printed) with
    :class:`~deepfuse.errors.ShapeError`; an entry that is no real number (a string such as
    ``"96"``, a bool, a complex number, an array; a bool, complex, string or object array) with
    :class:`~deepfuse.errors.DTypeError`."""
    expected = f"{name}: expected (W, H), a pair of numbers of pixels"
    if isinstance(image_size, np.ndarray):
        if image_size.shape != (2,):
            raise ShapeError(f"{expected}, got an array of shape {image_size.shape}")
        if image_size.dtype.kind not in "iuf":
            raise DTypeError(f"{expected}, got an array of dtype {image_size.dtype}")
        items = image_size.tolist()
    elif isinstance(image_size, (str, bytes)):
        raise ShapeError(f"{expected}, got {short_repr(image_size)}")
    else:
        try:
            items = list(itertools.islice(iter(image_size), 3))  # a third value is enough to refuse it
        except TypeError:
            raise ShapeError(f"{expected}, got {short_repr(image_size)}") from None
        if len(items) != 2:
            size = len(image_size) if isinstance(image_size, Sized) else None
            if size is None:
                got = "more than 2 values" if len(items) > 2 else _count(len(items), "value")
            else:  # a long one is not printed (repr of a million values takes a while)
                got = _count(size, "value") + (f" {short_repr(image_size)}" if size <= 16 else "")
            raise ShapeError(f"{expected}, got {got}")
    out = []
    for v in items:
        f = _real_number(v)
        if f is None:
            raise DTypeError(f"{expected}, got {short_repr(image_size)} (an entry {short_repr(v)} is no number)")
        out.append(f)
    return out[0], out[1]


def camera_list(cameras: Any, name: str = "cameras") -> list[Camera]:
    """``cameras`` (one :class:`Camera` or an iterable of them, used once) as a list;
    :class:`~deepfuse.errors.DTypeError` naming ``name`` (and the index) for anything else."""
    if isinstance(cameras, Camera):
        return [cameras]
    if cameras is None or isinstance(cameras, (str, bytes)):
        raise DTypeError(f"{name}: expected a deepfuse.Camera or a sequence of them, got {type(cameras).__name__}")
    try:
        cams = list(cameras)
    except TypeError as exc:
        raise DTypeError(
            f"{name}: expected a deepfuse.Camera or a sequence of them, got {type(cameras).__name__}"
        ) from exc
    for i, c in enumerate(cams):
        if not isinstance(c, Camera):
            raise DTypeError(f"{name}[{i}]: expected a deepfuse.Camera, got {type(c).__name__}")
    return cams


def _real_number(x: Any) -> float | None:
    """``x`` as a float if it is a real number (see :func:`~deepfuse._validate.float_value`) and
    not a bool (``True`` is no yaw, voxel size or scale factor); else None. NaN and infinities are
    returned as they are."""
    if isinstance(x, (bool, np.bool_)) or (isinstance(x, np.ndarray) and x.dtype == np.bool_):
        return None
    return float_value(x)


def _rz(yaw: float) -> np.ndarray:
    return rz(float(yaw))


# ------------------------------------------------------------------------------------------------
# The grid-local frame (docs/conventions.md): the frame the network sees, ``local = Rz(yaw)^T (p - c)``
# ------------------------------------------------------------------------------------------------


def _finite_result(out: np.ndarray, *inputs: tuple[np.ndarray, str]) -> np.ndarray:
    """``out``, after making sure no non-finite input value reached it.

    One ``isfinite`` pass over the (small) result instead of one per input (these run once per
    training sample): NaN and infinity propagate through the products and sums of the
    transforms, so a non-finite input always shows in the result. Only then are the inputs
    checked one by one, raising :class:`~deepfuse.errors.NonFiniteError` naming the first bad
    one; a result that merely overflowed from finite inputs (coordinates near 1e308 mm) is
    returned as it is.
    """
    if not np.isfinite(out).all():
        for arr, name in inputs:
            check_finite(arr, name)
    return out


def rz(yaw: Any) -> np.ndarray:
    """(..., 3, 3) float64 rotation(s) about +z by ``yaw`` radians (grid-to-world); yaw : (...) radians.

    A NaN or infinite yaw raises :class:`~deepfuse.errors.NonFiniteError` naming ``yaw``."""
    y = as_float_array(yaw, "yaw")
    if not (math.isfinite(y) if y.ndim == 0 else np.isfinite(y).all()):
        check_finite(y, "yaw")
    c, s = np.cos(y), np.sin(y)
    # Filled in place: the same values, bit for bit, as stacking [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    # with np.stack, at a fifth of the cost (this runs once per training sample).
    out = np.zeros(y.shape + (3, 3))
    out[..., 0, 0] = c
    out[..., 0, 1] = -s
    out[..., 1, 0] = s
    out[..., 1, 1] = c
    out[..., 2, 2] = 1.0
    return out


def world_to_local(points: Any, center: Any, yaw: Any) -> np.ndarray:
    """World mm -> grid-local mm: ``Rz(yaw)^T (p - center)``.

    points : (..., J, 3) world mm; center : (..., 3) mm; yaw : (...) radians (leading shapes
    broadcast, e.g. (N, J, 3), (N, 3), (N,)). Returns (..., J, 3) float64. A single point (3,) is
    one joint, (1, 3), as in :func:`local_to_world`: it gives (..., 1, 3). A NaN or infinity in
    any argument raises :class:`~deepfuse.errors.NonFiniteError` naming it.
    """
    p = as_float_array(points, "points")
    c = as_float_array(center, "center")
    check_last_dim(p, 3, "points")
    check_last_dim(c, 3, "center")
    r = rz(yaw)
    try:  # row vectors: v @ R == R^T v
        out = np.einsum("...jc,...cd->...jd", p - c[..., None, :], r)
    except ValueError as exc:
        raise ShapeError(
            f"points, center, yaw: shapes {p.shape}, {c.shape} and {r.shape[:-2]} do not broadcast"
        ) from exc
    return _finite_result(out, (p, "points"), (c, "center"))


def local_to_world(local: Any, center: Any, yaw: Any) -> np.ndarray:
    """Grid-local mm -> world mm: ``center + Rz(yaw) local``; the inverse of :func:`world_to_local`.

    local : (..., J, 3) mm; center : (..., 3) mm; yaw : (...) radians. Returns (..., J, 3) float64.
    A single point (3,) is one joint, (1, 3), as in :func:`world_to_local`: it gives (..., 1, 3),
    so ``local_to_world(world_to_local(p, c, y), c, y)`` has one shape for any ``p``. A NaN or
    infinity in any argument raises :class:`~deepfuse.errors.NonFiniteError` naming it.
    """
    v = as_float_array(local, "local")
    c = as_float_array(center, "center")
    check_last_dim(v, 3, "local")
    if v.ndim == 1:  # one point: J = 1, the shape world_to_local gives it (its p - c[..., None, :])
        v = v[None, :]
    check_last_dim(c, 3, "center")
    r = rz(yaw)
    try:
        out = np.einsum("...jd,...cd->...jc", v, r) + c[..., None, :]
    except ValueError as exc:
        raise ShapeError(
            f"local, center, yaw: shapes {v.shape}, {c.shape} and {r.shape[:-2]} do not broadcast"
        ) from exc
    return _finite_result(out, (v, "local"), (c, "center"))


def bone_directions_local(bone_quats: Any, yaw: Any, table: Any = None) -> np.ndarray:
    """Unit bone directions in the grid-local frame: ``Rz(yaw)^T R(q_b) o_b``.

    bone_quats : (..., B, 4) w-first global bone orientations (bone frame -> world).
    yaw : (...) radians, the grid's yaw. table : (B, 3) unit ``o_b`` in each bone's own frame
    (default :data:`deepfuse.skeleton.IMU_BONE_DIRECTION`). Returns (..., B, 3) float64.
    Quaternions must be unit to within :data:`~deepfuse._validate.UNIT_QUAT_TOLERANCE` (1e-3:
    4-decimal file values pass) and are used normalised; a zero, non-finite or non-unit one raises
    :class:`~deepfuse.errors.QuaternionError` (a ``ValueError``) naming its index (``bone_quats[t, b]``);
    wrong shapes (also leading shapes of ``bone_quats`` and ``yaw`` that do not broadcast)
    :class:`ShapeError`. A ``table`` row that is non-finite raises
    :class:`~deepfuse.errors.NonFiniteError`, a zero row :class:`~deepfuse.errors.ArgumentError`,
    a boolean table :class:`~deepfuse.errors.DTypeError`, each naming ``table[b]`` (the checks
    :class:`~deepfuse.InputSpec` makes of its ``bone_directions``).
    """
    q = as_float_array(bone_quats, "bone_quats")
    if q.ndim < 2 or q.shape[-1] != 4:
        raise ShapeError(f"bone_quats: expected shape (..., B, 4), got {q.shape}")
    if table is None:
        from .skeleton import IMU_BONE_DIRECTION as table
    o = as_float_array(table, "table")
    if o.shape != (q.shape[-2], 3):
        b = q.shape[-2]
        raise ShapeError(f"table: expected shape ({b}, 3) for {b} bone{'' if b == 1 else 's'}, got {o.shape}")
    _check_table(table, o)
    q = unit_bone_quats(q)  # refuses zero, non-finite and non-unit ones, naming bone_quats[t, b]
    w, v = q[..., :1], q[..., 1:]
    # rotate o_b by q: o + 2w (v x o) + 2 v x (v x o)
    t = 2.0 * np.cross(v, o)
    world = o + w * t + np.cross(v, t)
    r = rz(yaw)
    try:
        return np.einsum("...bc,...cd->...bd", world, r)
    except ValueError as exc:
        raise ShapeError(
            f"bone_quats, yaw: leading shapes {q.shape[:-2]} and {r.shape[:-2]} do not broadcast "
            f"(bone_quats is (..., B, 4), yaw (...))"
        ) from exc


def _check_table(table: Any, o: np.ndarray) -> None:
    """Refuse a bone-direction ``table`` (its float64 copy ``o``, (B, 3)) of booleans, or with a
    non-finite or zero row, naming ``table[b]``."""
    if np.asarray(table).dtype == np.bool_:  # as_float_array took it as 0.0 / 1.0
        raise DTypeError("table: expected real numbers (unit directions), got booleans")
    if not np.isfinite(o).all():
        b = int(np.argwhere(~np.isfinite(o))[0, 0])
        raise NonFiniteError(f"table[{b}]: non-finite direction {o[b].tolist()}")
    zero = ~o.any(axis=1)
    if zero.any():
        b = int(np.argmax(zero))
        raise ArgumentError(f"table[{b}]: zero direction (the table holds unit directions o_b)")


def index_to_local(idx: Any, resolution: int, voxel_size: float) -> Any:
    """Continuous voxel indices -> grid-local mm: ``(idx - (resolution - 1) / 2) * voxel_size``.

    idx : (..., 3) numpy array or torch tensor of ``(i, j, k)``. Returns the same shape and type
    (plain arithmetic, so it runs on torch tensors, keeping device, dtype and gradient).
    """
    return (idx - (resolution - 1) / 2.0) * voxel_size


def local_to_index(local: Any, resolution: int, voxel_size: float) -> Any:
    """Grid-local mm -> continuous voxel indices; exact inverse of :func:`index_to_local`.

    local : (..., 3) numpy array or torch tensor in mm. Returns (..., 3) continuous ``(i, j, k)``.
    """
    return local / voxel_size + (resolution - 1) / 2.0


@dataclass(frozen=True)
class VoxelGrid:
    """A cube of ``resolution**3`` voxels of ``voxel_size`` mm, centred at ``center``, rotated by
    ``yaw`` about +z (docs/conventions.md gives the voxel centres).

    center : (3,) world mm of the cube's centre, finite; default (0, 0, 0). Stored as a tuple of
        floats.
    yaw : radians about +z (grid-to-world), finite; default 0. Stored reduced to ``[-pi, pi]``
        (``math.remainder``), so a yaw of ``2*pi`` gives exactly the grid of yaw 0.
    resolution : voxels a side R, an integer in 1..1024; default 64.
    voxel_size : edge of one voxel in mm, positive and finite; default 35.0 (a 2.24 m cube at 64).
    ``yaw`` and ``voxel_size`` must be real numbers (Python or numpy scalars, 0-d arrays), not
    strings or bools.
    Raises (:mod:`deepfuse.errors`): GridError naming the field for a yaw, resolution or
        voxel_size that is none of these, and for a grid whose voxel centres overflow float64
        (``voxel_size=1e308``); ShapeError for a center that is not 3 numbers,
        NonFiniteError for a non-finite one, DTypeError for a non-numeric one (naming
        ``VoxelGrid.center``).
    """

    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    resolution: int = 64
    voxel_size: float = 35.0
    _rot: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        c = float_vector(self.center, 3, "VoxelGrid.center")
        yaw = _real_number(self.yaw)
        if yaw is None:  # a string, a bool, None, an array, ...: float() took "0.3" and True
            raise GridError(f"VoxelGrid.yaw: expected a real number (radians), got {short_repr(self.yaw)}")
        if not math.isfinite(yaw):
            raise GridError(f"VoxelGrid.yaw: must be finite, got {yaw}")
        res = int_value(self.resolution)
        if res is None or res <= 0:
            raise GridError(f"VoxelGrid.resolution: must be a positive integer, got {self.resolution!r}")
        if res > 1024:
            raise GridError(f"VoxelGrid.resolution: {self.resolution!r} is larger than the supported 1024")
        s = _real_number(self.voxel_size)
        if s is None or not (s > 0 and math.isfinite(s)):
            raise GridError(
                f"VoxelGrid.voxel_size: must be positive and finite (a real number in mm), got {short_repr(self.voxel_size)}"
            )
        side = res * s  # every voxel centre lies within it of the centre on each axis
        if not math.isfinite(side) or not all(math.isfinite(abs(float(v)) + side) for v in c):
            raise GridError(
                f"VoxelGrid: voxel centres overflow float64: center {tuple(float(v) for v in c)} mm, "
                f"side {res} x {s!r} mm"
            )
        object.__setattr__(self, "center", tuple(float(v) for v in c))
        object.__setattr__(self, "yaw", math.remainder(yaw, 2 * math.pi))
        object.__setattr__(self, "resolution", res)
        object.__setattr__(self, "voxel_size", s)
        object.__setattr__(self, "_rot", _rz(self.yaw))

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) grid-to-world rotation ``Rz(yaw)``."""
        return self._rot.copy()

    @property
    def side(self) -> float:
        """Edge length of the cube in mm (``resolution * voxel_size``)."""
        return self.resolution * self.voxel_size

    def packed(self) -> np.ndarray:
        """Flat float64 record ``(cx, cy, cz, yaw, voxel_size, resolution)`` for the Rust core."""
        return np.array([*self.center, self.yaw, self.voxel_size, float(self.resolution)])

    def centers(self) -> np.ndarray:
        """(R, R, R, 3) float64 world centres of the voxels, indexed ``[i, j, k]``: ``24 R^3``
        bytes (25.8 GB at the largest resolution, 1024), and about three times that while they
        are computed. :class:`~deepfuse.errors.AllocationError` when that does not fit in memory."""
        r = self.resolution
        try:
            ax = np.arange(r, dtype=np.float64)
            idx = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1)
            return self.to_world(idx)
        except MemoryError:
            raise AllocationError(
                f"VoxelGrid.centers: the ({r}, {r}, {r}, 3) float64 voxel centres take {24 * r**3} bytes "
                f"(and about 3 times that while computed), which do not fit in memory"
            ) from None

    def to_world(self, indices: Any) -> np.ndarray:
        """(..., 3) continuous voxel indices ``(i, j, k)`` -> (..., 3) world mm."""
        idx = as_float_array(indices, "indices")
        check_last_dim(idx, 3, "indices")
        return index_to_local(idx, self.resolution, self.voxel_size) @ self._rot.T + np.asarray(self.center)

    def to_index(self, points: Any) -> np.ndarray:
        """(..., 3) world mm -> (..., 3) continuous voxel indices (inverse of :meth:`to_world`)."""
        pts = as_float_array(points, "points")
        check_last_dim(pts, 3, "points")
        return local_to_index((pts - np.asarray(self.center)) @ self._rot, self.resolution, self.voxel_size)

    def to_grid_frame(self, vectors: Any) -> np.ndarray:
        """Rotate (..., 3) world direction vectors into the grid's axes (``Rz(yaw)^T v``)."""
        v = as_float_array(vectors, "vectors")
        check_last_dim(v, 3, "vectors")
        return v @ self._rot

    def downsample(self, factor: int = 2) -> VoxelGrid:
        """The grid with ``resolution // factor`` voxels of ``factor * voxel_size``: same centre and yaw."""
        f = int_value(factor)
        if f is None or f <= 0 or self.resolution % f:
            raise GridError(
                f"VoxelGrid.downsample: factor must be a positive integer dividing the resolution {self.resolution}, got {factor!r}"
            )
        return VoxelGrid(self.center, self.yaw, self.resolution // f, self.voxel_size * f)

    def with_center(self, center: Any) -> VoxelGrid:
        """The grid moved to ``center`` (3,) mm: same yaw, resolution and voxel size."""
        return VoxelGrid(tuple(float_vector(center, 3, "center")), self.yaw, self.resolution, self.voxel_size)

    def with_yaw(self, yaw: float) -> VoxelGrid:
        """The grid turned to ``yaw`` (radians about +z, reduced to ``[-pi, pi]``): same centre,
        resolution and voxel size. GridError for a yaw that is not a finite number."""
        return VoxelGrid(self.center, yaw, self.resolution, self.voxel_size)

    def to_dict(self) -> dict:
        """JSON-ready dict ``{"center": [x, y, z] (mm), "yaw": float (radians), "resolution": int,
        "voxel_size": float (mm)}``; ``VoxelGrid(**d)`` rebuilds an equal grid (there is no
        ``from_dict``)."""
        return {
            "center": list(self.center),
            "yaw": self.yaw,
            "resolution": self.resolution,
            "voxel_size": self.voxel_size,
        }
