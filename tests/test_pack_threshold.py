"""pack_matte at the ends of the threshold range: threshold 0 makes every pixel foreground
(``value >= 0`` on the [0, 1] scale, whatever the dtype, a bool matte included), threshold 1
keeps only full-scale pixels; checked by hand and against the voxeliser on the unpacked mattes."""

from __future__ import annotations

import numpy as np
import pytest

import deepfuse as df
from deepfuse.packed import pack_matte, unpack_matte

H, W = 7, 19


def _bool_matte() -> np.ndarray:
    m = np.zeros((H, W), dtype=bool)
    m[2, 3] = m[4, 11] = True  # two foreground pixels, far from the borders
    return m


def _all_dtypes(m: np.ndarray) -> dict[str, np.ndarray]:
    """The same 0/1 matte as bool, uint8 (0 / 255), float32 (0 / 1) and an int64 0/1 mask."""
    return {"bool": m, "uint8": m.astype(np.uint8) * 255, "float32": m.astype(np.float32), "int64": m.astype(np.int64)}


@pytest.mark.parametrize("dtype", ["bool", "uint8", "float32", "int64"])
def test_threshold_zero_makes_every_pixel_foreground(dtype):
    m = _all_dtypes(_bool_matte())[dtype]
    p = pack_matte(m, threshold=0.0, margin=0)
    # the whole image: no crop, every bit set (19 columns -> 3 bytes, the last 5 bits padding)
    assert (p.x0, p.y0, p.w, p.h, p.width, p.height) == (0, 0, W, H, W, H)
    assert unpack_matte(p).all()
    assert p.bits.shape == (H, 3) and p.bits[:, :2].tolist() == [[255, 255]] * H
    assert p.bits[:, 2].tolist() == [0b1110_0000] * H


@pytest.mark.parametrize("dtype", ["bool", "uint8", "float32", "int64"])
@pytest.mark.parametrize("threshold", [1e-9, 0.5, 1.0])
def test_thresholds_above_zero_keep_exactly_the_foreground(dtype, threshold):
    m = _bool_matte()
    p = pack_matte(_all_dtypes(m)[dtype], threshold=threshold, margin=0)
    assert (p.x0, p.y0, p.w, p.h) == (3, 2, 9, 3)  # the bounding box of (2, 3) and (4, 11)
    np.testing.assert_array_equal(unpack_matte(p), m)


def test_threshold_zero_voxelises_like_the_voxeliser_on_the_original():
    """The unpacked matte at threshold 0 carves what multi_channel_volume carves from the bool
    matte itself at threshold 0 (the kernel's rule): the whole view, not the two pixels."""
    cam = df.Camera(name="c", K=[[20.0, 0, W / 2], [0, 20.0, H / 2], [0, 0, 1]], R=np.eye(3), t=[0.0, 0.0, 3000.0],
                    image_size=(W, H))  # fmt: skip
    grid = df.VoxelGrid(center=[0.0, 0.0, 0.0], resolution=8, voxel_size=100.0)
    m = _bool_matte()
    want = df.multi_channel_volume([m], [cam], grid, threshold=0.0)
    got = df.multi_channel_volume([unpack_matte(pack_matte(m, threshold=0.0))], [cam], grid, threshold=0.5)
    assert want.all()  # every voxel projects into the image, and every pixel is foreground
    np.testing.assert_array_equal(got, want)
    two = df.multi_channel_volume([m], [cam], grid, threshold=0.5)
    assert not two.all()  # threshold 0.5: only the two pixels' rays
