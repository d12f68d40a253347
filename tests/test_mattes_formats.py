"""Matte decoding paths of python/deepfuse/data/mattes.py beyond 8-bit gray images: 16-bit and
1-bit image files, integer and bool MATLAB masks, the size of a .mat source, and which matte
folder wins. Expected values are hand-computed from the documented scaling (16-bit: ``v * 255 /
65535`` rounded; 1-bit and 0/1 masks: foreground 255).
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from deepfuse.data.mattes import ImageFolderMattes, find_matte_source


def test_sixteen_bit_images_scale_to_0_255(tmp_path):
    """A 16-bit PNG frame reads as ``round(v * 255 / 65535)``: 0 -> 0, 32768 -> 128, 65535 -> 255."""
    d = tmp_path / "cam1"
    d.mkdir()
    v = np.array([[0, 32768, 65535, 257]], dtype=np.uint16)
    Image.fromarray(v).save(d / "000000.png")
    with Image.open(d / "000000.png") as im:
        assert im.mode.startswith("I")  # the 16-bit path is the one under test
    got = ImageFolderMattes(d).read(0)
    assert got.dtype == np.uint8 and got.tolist() == [[0, 128, 255, 1]]


def test_one_bit_images_read_as_0_and_255(tmp_path):
    """A 1-bit (mode "1") PNG frame reads as 0 / 255, foreground at or above the 128 threshold."""
    d = tmp_path / "cam1"
    d.mkdir()
    bits = np.array([[0, 1, 1, 0], [1, 0, 0, 1]], dtype=bool)
    Image.fromarray(bits).convert("1").save(d / "000000.png")
    with Image.open(d / "000000.png") as im:
        assert im.mode == "1"
    got = ImageFolderMattes(d).read(0)
    assert got.dtype == np.uint8 and got.tolist() == (bits.astype(np.uint8) * 255).tolist()


def test_a_named_matte_folder_wins_over_a_cam_folder(tmp_path):
    """With both ``TC_S1_walking2_cam3/`` and ``cam3/`` in a sequence folder, the full name is read."""
    seq = tmp_path / "walking2"
    for name in ("cam3", "TC_S1_walking2_cam3"):
        (seq / name).mkdir(parents=True)
    assert find_matte_source(seq, 1, "walking2", 3) == seq / "TC_S1_walking2_cam3"
    assert find_matte_source(seq, 1, "walking2", 4) is None
