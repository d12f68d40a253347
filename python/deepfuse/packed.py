"""Bit-packed, cropped mattes: the compact form in which shards keep a camera's silhouette.

A full-HD matte is 2 MB as ``uint8``; the silhouette of one person covers a few percent of it.
:func:`pack_matte` thresholds the matte (the same ``>= threshold`` rule as
:func:`deepfuse.multi_channel_volume`, docs/conventions.md), crops it to the bounding box of its
foreground pixels plus a margin, and packs eight pixels per byte. Every pixel outside the crop
is background, so voxelising the packed matte gives exactly the volume of the original matte at
that threshold (a voxel whose centre rounds to a pixel outside the crop gets 0, as one outside
the image does).

Bit layout (what the Rust kernel reads): ``bits`` has shape ``(h, ceil(w / 8))``; pixel
``(x, y)`` of the full image, with ``x0 <= x < x0 + w`` and ``y0 <= y < y0 + h``, is foreground iff
bit ``7 - (c % 8)`` of ``bits[y - y0, c // 8]`` is set, with ``c = x - x0`` (``numpy.packbits``
with ``bitorder="big"`` along rows). Padding bits at the end of a row are 0.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._validate import check_threshold, int_value
from .errors import ArgumentError, DTypeError, NonFiniteError, ShapeError

__all__ = ["PackedMatte", "pack_matte", "unpack_matte"]


@dataclass(frozen=True)
class PackedMatte:
    """One camera's thresholded matte, cropped and bit-packed (what :func:`pack_matte` returns).

    bits : ``(h, ceil(w / 8))`` uint8, the crop's rows packed eight pixels per byte (bit layout:
        the module docstring); ``(0, 0)`` for a matte with no foreground pixel.
    x0, y0 : crop origin in full-image pixels (column, row), ``>= 0``.
    w, h : crop size in pixels, ``>= 0`` with ``x0 + w <= width`` and ``y0 + h <= height``;
        ``0`` for a matte with no foreground pixel.
    width, height : the full image size in pixels (the camera's ``image_size``), ``> 0``.
    The six sizes are integers (Python or numpy; a bool or a float is refused), stored as int.
    Raises (:mod:`deepfuse.errors`): ArgumentError for a size that is no integer, an empty image,
        a negative crop or one reaching outside the image; ShapeError for ``bits`` that is not a
        2-D uint8 array of the crop's ``(h, ceil(w / 8))``.
    """

    bits: np.ndarray
    x0: int
    y0: int
    w: int
    h: int
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("x0", "y0", "w", "h", "width", "height"):
            v = getattr(self, name)
            if type(v) is int:  # the shard reader's case, once per camera and frame: nothing to do
                continue
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
                raise ArgumentError(f"PackedMatte.{name}: expected an integer number of pixels, got {v!r}")
            object.__setattr__(self, name, int(v))
        b = self.bits
        if not isinstance(b, np.ndarray) or b.dtype != np.uint8 or b.ndim != 2:
            raise ShapeError("PackedMatte.bits: expected a 2-D uint8 array")
        if self.width <= 0 or self.height <= 0:
            raise ArgumentError(f"PackedMatte: empty image, width and height must be positive ({self._where()})")
        if min(self.x0, self.y0, self.w, self.h) < 0:
            raise ArgumentError(f"PackedMatte: negative crop ({self._where()})")
        if self.x0 + self.w > self.width or self.y0 + self.h > self.height:
            raise ArgumentError(f"PackedMatte: crop reaches outside the image ({self._where()})")
        if b.shape != (self.h, (self.w + 7) // 8):
            raise ShapeError(f"PackedMatte.bits: shape {b.shape} does not match the crop ({self._where()})")

    def _where(self) -> str:
        return f"crop x0={self.x0} y0={self.y0} w={self.w} h={self.h} in image {self.width}x{self.height}"

    @property
    def image_size(self) -> tuple[int, int]:
        """``(width, height)`` of the full image, as :attr:`deepfuse.Camera.image_size`."""
        return (self.width, self.height)

    @property
    def nbytes(self) -> int:
        """Bytes of packed pixel data (before any compression)."""
        return int(self.bits.nbytes)


def uint8_threshold(threshold: float) -> int:
    """The uint8 value a threshold on the [0, 1] scale means: ``v / 255 >= threshold`` iff
    ``v >= uint8_threshold(threshold)`` (0.5 -> 128)."""
    return math.ceil(threshold * 255.0 - 1e-9)


def float_threshold(threshold: float, dtype: Any) -> Any:
    """The least value of the floating ``dtype`` that is ``>= threshold`` (a float64), so that
    ``a >= float_threshold(t, a.dtype)`` computed in ``a``'s own precision is exactly ``value >=
    t`` of the values themselves: comparing float16 or float32 mattes with the threshold rounded
    to their precision (0.5002 -> 0.5 in float16) gave another answer than the same values as
    float64."""
    t = np.asarray(threshold, dtype=dtype)[()]
    return np.nextafter(t, np.inf, dtype=dtype) if float(t) < threshold else t


def check_mask_values(a: np.ndarray, name: str) -> None:
    """ArgumentError unless the integer (not uint8, not bool) matte ``a`` holds only 0 and 1:
    such a matte is a 0/1 mask (compared with the threshold as it is); other values have no
    scale (a 0-255 matte turned into a list or int64 array read 100 as foreground at 0.5)."""
    if a.size:
        lo, hi = int(a.min()), int(a.max())
        if lo < 0 or hi > 1:
            raise ArgumentError(
                f"{name}: an integer matte of dtype {a.dtype} must hold only 0 and 1 (a mask), got values "
                f"{lo}..{hi}; pass uint8 for a 0-255 matte (np.asarray(m, dtype=np.uint8)) or floats on [0, 1]"
            )


#: The bits of 1.0 of each native floating dtype, as the unsigned integer of its width: a value of
#: that dtype lies in [+0, 1] iff its bits, read as that unsigned integer, are at most these
#: (negative values, -0.0 included, have the sign bit set; infinities and NaN lie above 1.0).
_ONE_BITS: dict[type, tuple[type, int]] = {
    np.float16: (np.uint16, 0x3C00),
    np.float32: (np.uint32, 0x3F800000),
    np.float64: (np.uint64, 0x3FF0000000000000),
}


def check_unit_matte(a: np.ndarray, name: str) -> None:
    """Refuse a floating matte ``a`` (any shape) whose values are not all finite and on [0, 1]:
    :class:`NonFiniteError` for NaN or infinity (naming the first such pixel), else
    :class:`ArgumentError` with the range found and the usual cause (a 0-255 matte stored as
    floats: divide it by 255 or pass it as uint8). Messages start with ``name``.

    The one check of every float-matte entry point (:func:`foreground`, so
    :func:`deepfuse.multi_channel_volume` and :func:`pack_matte`, and
    :func:`deepfuse.probabilistic_visual_hull`). Valid float16/32/64 mattes cost one integer
    ``max`` over their bits (cheaper than ``isfinite``); the search for what is wrong runs only
    when that fails."""
    if not a.size:
        return
    bits = _ONE_BITS.get(a.dtype.type) if a.dtype.isnative else None
    if bits is not None and int(a.view(bits[0]).max()) <= bits[1]:
        return  # the usual case: every value in [+0, 1]
    bad = ~np.isfinite(a)
    if bad.any():
        at = tuple(int(i) for i in np.argwhere(bad)[0])
        where = f"row {at[0]}, column {at[1]}" if len(at) == 2 else f"index {at}"
        raise NonFiniteError(f"{name}: holds NaN or infinity ({a[at]} at {where})")
    lo, hi = float(a.min()), float(a.max())
    if lo < 0 or hi > 1:  # (else only -0.0 failed the bit test: it is 0, on [0, 1])
        raise ArgumentError(
            f"{name}: a floating-point matte must lie on [0, 1], got values in [{lo:g}, {hi:g}] "
            f"(dtype {a.dtype}); divide a 0-255 matte by 255, or pass it as uint8"
        )


def matte_array(m: Any, name: str) -> np.ndarray:
    """``np.asarray(m)``, or a :class:`DTypeError` naming ``name`` for an object that is no image
    array at all (a path or file name, None, a dict, ...): ``"mattes[0]: expected an image array
    (H, W), got PosixPath (load the image first)"``; its number of dimensions is the caller's to
    check."""
    if not isinstance(m, np.ndarray):
        is_path = isinstance(m, (str, bytes, os.PathLike))
        try:
            a = None if is_path else np.asarray(m)
        except Exception as exc:  # ragged lists and the like
            raise DTypeError(f"{name}: cannot be converted to an array ({exc})") from exc
        if a is None or (a.ndim == 0 and a.dtype.kind in "OUSV"):
            hint = " (load the image first)" if is_path else ""
            raise DTypeError(f"{name}: expected an image array (H, W), got {type(m).__name__}{hint}")
        return a
    return m


def foreground(a: np.ndarray, threshold: float, name: str) -> np.ndarray:
    """The bool foreground (``value >= threshold`` on the [0, 1] scale, docs/conventions.md) of a
    matte array of any shape: ``uint8`` divided by 255, ``bool`` as it is (True is foreground at
    any threshold in (0, 1]), floats compared exactly whatever their precision (values outside
    [0, 1]: ArgumentError, NaN / infinity: NonFiniteError, :func:`check_unit_matte`), other
    integers only as 0/1 masks (:func:`check_mask_values`); complex, string or object mattes raise
    DTypeError. ``threshold`` is already checked; errors name ``name``."""
    if a.dtype == np.uint8:
        return a >= uint8_threshold(threshold)
    if a.dtype == np.bool_:
        return a if threshold > 0 else np.ones_like(a)
    if np.issubdtype(a.dtype, np.floating):
        check_unit_matte(a, name)
        return a >= float_threshold(threshold, a.dtype)
    if not np.issubdtype(a.dtype, np.integer):
        raise DTypeError(f"{name}: expected a numeric or bool matte, got dtype {a.dtype}")
    check_mask_values(a, name)
    return a >= threshold


def _foreground(matte: Any, threshold: float) -> np.ndarray:
    """The bool foreground of one 2-D matte (:func:`foreground`, errors naming ``matte``)."""
    a = matte_array(matte, "matte")
    if a.ndim != 2:
        raise ShapeError(f"matte: expected a 2-D (H, W) array, got shape {a.shape}")
    if a.size == 0:
        raise ShapeError(f"matte: is empty, shape {a.shape} (H, W); a matte needs at least one pixel")
    return foreground(a, check_threshold(threshold), "matte")


def pack_matte(matte: Any, threshold: float = 0.5, margin: int = 8) -> PackedMatte:
    """Threshold, crop and bit-pack one matte.

    matte : ``(H, W)`` array, at least one pixel: uint8 on 0..255, bool, floats on [0, 1] or a
        0/1 integer mask, thresholded as by :func:`deepfuse.multi_channel_volume_batch`
        (docs/conventions.md).
    threshold : float in [0, 1], default 0.5; foreground iff ``value >= threshold`` on the
        [0, 1] scale (0.5 -> 128 for uint8).
    margin : non-negative integer, default 8; pixels added around the foreground's bounding box
        (clipped to the image).
    Returns a :class:`PackedMatte`; ``w == h == 0`` when no pixel is foreground.
    Raises (:mod:`deepfuse.errors`): ArgumentError for a negative or non-integer margin, a
        threshold outside [0, 1], float values outside [0, 1] (a 0-255 matte stored as floats:
        divide it by 255 or pass uint8) or an integer matte with values other than 0 and 1;
        NonFiniteError for NaN or infinity; ShapeError for a matte that is not 2-D or is empty
        (``H == 0`` or ``W == 0``); DTypeError for a matte that is no array (a path: load the
        image first) or of a complex, string or object dtype. Errors name ``matte``.
    """
    m = int_value(margin)
    if m is None or m < 0:
        raise ArgumentError(f"margin: expected a non-negative integer, got {margin!r}")
    margin = m
    fg = _foreground(matte, threshold)
    height, width = fg.shape
    rows = np.flatnonzero(fg.any(axis=1))
    if rows.size == 0:
        return PackedMatte(np.zeros((0, 0), np.uint8), 0, 0, 0, 0, width, height)
    cols = np.flatnonzero(fg.any(axis=0))
    y0, y1 = max(int(rows[0]) - margin, 0), min(int(rows[-1]) + 1 + margin, height)
    x0, x1 = max(int(cols[0]) - margin, 0), min(int(cols[-1]) + 1 + margin, width)
    bits = np.packbits(fg[y0:y1, x0:x1], axis=1, bitorder="big")
    return PackedMatte(np.ascontiguousarray(bits), x0, y0, x1 - x0, y1 - y0, width, height)


def unpack_matte(p: PackedMatte) -> np.ndarray:
    """The full ``(height, width)`` bool mask of a :class:`PackedMatte` (background outside the crop).

    A bool matte is foreground where True at any threshold in (0, 1], so it voxelises as the original.
    Raises :class:`~deepfuse.errors.DTypeError` for ``p`` that is not a PackedMatte.
    """
    if not isinstance(p, PackedMatte):
        raise DTypeError(f"p: expected a deepfuse.packed.PackedMatte, got {type(p).__name__}")
    out = np.zeros((p.height, p.width), np.bool_)
    if p.w and p.h:
        crop = np.unpackbits(p.bits, axis=1, count=p.w, bitorder="big")
        out[p.y0 : p.y0 + p.h, p.x0 : p.x0 + p.w] = crop.view(np.bool_)
    return out
