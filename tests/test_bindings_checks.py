"""The raw bindings' own checks of packed crops and thresholds (``deepfuse._ext``): which matte of
a batch an error names, and the refusals the core alone would word differently or not make."""

import numpy as np
import pytest

from deepfuse import _ext
from deepfuse.errors import ShapeError


def _camera(width: int = 4, height: int = 4) -> np.ndarray:
    """A packed pinhole camera record (25 values) 3 m in front of the origin, looking along +z."""
    rec = [100.0, 100.0, (width - 1) / 2, (height - 1) / 2, 0.0]
    rec += [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    rec += [0.0, 0.0, 3000.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(width), float(height)]
    return np.array(rec, dtype=np.float64)


GRID = np.array([[0.0, 0.0, 0.0, 0.0, 10.0, 2.0]])


def _empty_bits() -> np.ndarray:
    return np.zeros((0, 0), np.uint8)


def test_a_bad_crop_is_named_by_frame_then_camera():
    """Packed matte 1 of a 2-camera batch is frame 0, camera 1."""
    cams = np.stack([_camera(), _camera()])
    crops = np.array([[0, 0, 0, 0, 4, 4], [-1, 0, 0, 0, 4, 4]], dtype=np.int64)
    with pytest.raises(ShapeError) as info:
        _ext.mcv_packed_batch([_empty_bits(), _empty_bits()], crops, cams, GRID)
    assert info.value.argument == "packed[0][1]"
    assert str(info.value) == "packed[0][1]: crop [-1, 0, 0, 0, 4, 4] must be non-negative with a non-empty image"


@pytest.mark.parametrize("image", [(4, 0), (0, 4)], ids=["zero-height", "zero-width"])
def test_an_empty_image_is_refused_as_such(image):
    """A crop of an image with no rows or no columns is refused as such (not in the core's words
    about the bits)."""
    crop = np.array([[0, 0, 0, 0, *image]], dtype=np.int64)
    with pytest.raises(ShapeError) as info:
        _ext.mcv_packed_batch([_empty_bits()], crop, _camera().reshape(1, -1), GRID)
    assert info.value.argument == "packed[0][0]"
    assert info.value.detail == f"crop {crop[0].tolist()} must be non-negative with a non-empty image"


@pytest.mark.parametrize("n", [0, 2])
def test_one_threshold_per_matte(n):
    """Extra thresholds are refused, not dropped (a list built for other mattes)."""
    m = np.zeros((4, 4), np.uint8)
    with pytest.raises(ShapeError) as info:
        _ext.mcv_batch([m], [128] * n, _camera().reshape(1, -1), GRID)
    assert info.value.argument == "thresholds"
    assert info.value.detail == f"{n} thresholds for 1 mattes"
    # one threshold per matte: a volume (the camera sees the grid; the matte is background)
    out = _ext.mcv_batch([m], [128], _camera().reshape(1, -1), GRID)
    np.testing.assert_array_equal(out, np.zeros((1, 1, 2, 2, 2), np.uint8))
