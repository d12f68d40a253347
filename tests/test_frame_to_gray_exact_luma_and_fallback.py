"""``frame_to_gray`` (docs: "RGB frames use BT.601 luma; other formats fall back to PyAV's
conversion"): an RGB frame is its exact BT.601 luma ``round(0.299 R + 0.587 G + 0.114 B)``, not
libswscale's integer approximation (which is one lower for some colours), and a frame of a format
that is neither luma-planar nor 8-bit RGB (16-bit gray) reads as PyAV's own gray conversion. A YUV
frame flagged full range (``color_range`` 2, JPEG) keeps its luma as it is; one flagged limited
or unspecified is expanded from 16..235 to 0..255.
"""

from __future__ import annotations

import numpy as np
import pytest

av = pytest.importorskip("av")

from deepfuse.data.mattes import frame_to_gray  # noqa: E402


@pytest.mark.parametrize("fmt", ["rgb24", "bgr24"])
def test_rgb_frames_are_the_exact_bt601_luma_rounded(fmt):
    # hand-computed: 0.299*12 + 0.587*145 + 0.114*7 = 89.501 -> 90 (swscale gives 89);
    # 0.299*183 + 0.587*155 + 0.114*86 = 155.526 -> 156; 0.299*25 + 0.587*70 + 0.114*210 = 72.505 -> 73
    rgb = np.array([[[12, 145, 7], [183, 155, 86], [25, 70, 210], [255, 255, 255]]], dtype=np.uint8)
    rgb = np.repeat(rgb, 2, axis=0)
    arr = rgb if fmt == "rgb24" else np.ascontiguousarray(rgb[..., ::-1])
    gray = frame_to_gray(av.VideoFrame.from_ndarray(arr, format=fmt))
    assert gray.dtype == np.uint8 and gray.tolist() == [[90, 156, 73, 255]] * 2


def test_a_16_bit_gray_frame_reads_as_pyavs_gray_conversion():
    values = np.array([[0, 0x8000, 0xFFFF, 0x7FFF]], dtype=np.uint16)
    frame = av.VideoFrame.from_ndarray(np.repeat(np.repeat(values, 2, 0), 2, 1), format="gray16le")
    gray = frame_to_gray(frame)
    ref = frame.to_ndarray(format="gray")
    assert gray.dtype == np.uint8 and gray.shape == (2, 8)
    assert np.array_equal(gray, ref)
    assert gray[0, 0] == 0 and gray[0, 4] == 255  # black stays black, white stays white


def _yuv420p(luma_row, color_range):
    """A 2 x 4 yuv420p frame whose two luma rows are ``luma_row`` (chroma neutral)."""
    a = np.full((3, 4), 128, np.uint8)  # rows 0-1: Y; row 2: U and V (2 x 2 each, packed)
    a[0] = a[1] = luma_row
    frame = av.VideoFrame.from_ndarray(a, format="yuv420p")
    frame.color_range = color_range
    return frame


@pytest.mark.parametrize(
    "color_range,expected",
    [
        (2, [16, 128, 235, 0]),  # full range (JPEG): the luma as stored
        (1, [0, 130, 255, 0]),  # limited (MPEG): (y - 16) * 255 / 219 rounded, clipped to 0..255
        (0, [0, 130, 255, 0]),  # unspecified: taken as limited
    ],
)
def test_yuv_frames_follow_their_colour_range_flag(color_range, expected):
    frame = _yuv420p([16, 128, 235, 0], color_range)
    gray = frame_to_gray(frame)
    assert gray.tolist() == [expected, expected]
    assert np.array_equal(gray, frame.to_ndarray(format="gray"))  # as libswscale converts it
