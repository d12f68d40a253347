"""deepfuse.packed: the checks of :class:`PackedMatte` and of integer mattes,
on hand-made crops."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse.errors import ArgumentError
from deepfuse.packed import PackedMatte, pack_matte


def test_a_negative_crop_size_is_refused():
    """``w`` or ``h`` below 0 is a negative crop (ArgumentError), even where the bits' shape
    happens to match: ``w = -1`` gives ``(w + 7) // 8 == 0`` columns, like an empty crop."""
    with pytest.raises(ArgumentError, match=r"^PackedMatte: negative crop \(crop x0=5 y0=0 w=-1 h=0"):
        PackedMatte(np.zeros((0, 0), np.uint8), 5, 0, -1, 0, 10, 10)
    with pytest.raises(ArgumentError, match=r"^PackedMatte: negative crop"):
        PackedMatte(np.zeros((0, 0), np.uint8), 0, 5, 0, -1, 10, 10)


@pytest.mark.parametrize(("width", "height"), [(0, 10), (10, 0), (0, 0)])
def test_an_empty_image_is_refused(width, height):
    """A packed matte of an image with no pixel (width or height 0) is an ArgumentError."""
    with pytest.raises(ArgumentError, match=r"^PackedMatte: empty image, width and height must be positive"):
        PackedMatte(np.zeros((0, 0), np.uint8), 0, 0, 0, 0, width, height)


def test_an_integer_matte_with_a_negative_value_is_no_mask():
    """An integer (not uint8) matte must hold only 0 and 1: one holding -1 is refused with its
    range, -1..1, as one holding 2 is."""
    with pytest.raises(
        ArgumentError, match=r"^matte: an integer matte of dtype int64 must hold only 0 and 1 .* -1\.\.1;"
    ):
        pack_matte(np.array([[-1, 0], [1, 0]], dtype=np.int64))
    p = pack_matte(np.array([[0, 0], [1, 0]], dtype=np.int64), margin=0)
    assert (p.x0, p.y0, p.w, p.h) == (0, 1, 1, 1)


def test_a_negative_float_matte_value_is_refused_but_minus_zero_is_not():
    """Float mattes must lie on [0, 1]: -0.5 is refused with the range found; -0.0 (which fails
    the sign-bit fast check) equals 0 and is taken, as background."""
    with pytest.raises(
        ArgumentError, match=r"^matte: a floating-point matte must lie on \[0, 1\], got values in \[-0\.5, 1\]"
    ):
        pack_matte(np.array([[-0.5, 1.0]]))
    p = pack_matte(np.array([[-0.0, 1.0]]), margin=0)
    assert (p.x0, p.y0, p.w, p.h) == (1, 0, 1, 1)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
def test_the_least_float_above_one_is_refused(dtype):
    """The float just above 1 of each precision (1 + 2**-10 for float16, 2**-23 for float32,
    2**-52 for float64) is outside [0, 1]: ArgumentError, whatever the bit-pattern fast path says."""
    above = np.nextafter(dtype(1.0), dtype(2.0), dtype=dtype)
    assert float(above) == 1.0 + 2.0 ** -{np.float16: 10, np.float32: 23, np.float64: 52}[dtype]
    with pytest.raises(ArgumentError, match=r"^matte: a floating-point matte must lie on \[0, 1\]"):
        pack_matte(np.array([[0.0, above]], dtype=dtype))
