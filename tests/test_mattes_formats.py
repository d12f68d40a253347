"""Matte decoding paths of python/deepfuse/data/mattes.py beyond 8-bit gray images: 16-bit and
1-bit image files, integer and bool MATLAB masks, the size of a .mat source, and which matte
folder wins. Expected values are hand-computed from the documented scaling (16-bit: ``v * 255 /
65535`` rounded; 1-bit and 0/1 masks: foreground 255).
"""

from __future__ import annotations

import h5py
import numpy as np
import pytest
from PIL import Image

from deepfuse.data.mattes import ImageFolderMattes, MatMattes, find_matte_source
from deepfuse.errors import FormatError
from test_h36m import write_v73_masks


def test_sixteen_bit_images_scale_to_0_255(tmp_path):
    """A 16-bit PNG frame reads as ``round(v * 255 / 65535)``, whatever the frame's own maximum:
    0 -> 0, 129 -> 1 (0.502 rounded, not truncated; ``v >> 8`` would give 0), 32768 -> 128,
    65280 -> 254 (254.008; ``v >> 8`` or a scale by the frame's maximum would give 255), and in a
    second frame 65535 -> 255, 257 -> 1."""
    d = tmp_path / "cam1"
    d.mkdir()
    frames = [[[0, 129, 32768, 65280]], [[65535, 257, 0, 0]]]
    for i, v in enumerate(frames):
        Image.fromarray(np.array(v, dtype=np.uint16)).save(d / f"{i:06d}.png")
    with Image.open(d / "000000.png") as im:
        assert im.mode.startswith("I;16")  # the 16-bit path is the one under test
    src = ImageFolderMattes(d)
    got = src.read(0)
    assert got.dtype == np.uint8 and got.tolist() == [[0, 1, 128, 254]]
    assert src.read(1).tolist() == [[255, 1, 0, 0]]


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


def test_integer_zero_one_masks_are_foreground_255_even_when_not_logical(tmp_path):
    """A uint8 mask holding only 0 and 1 (MATLAB class uint8, not logical) is a 0/1 mask: it reads
    as 0/255, like a logical one; a mask with larger values keeps them."""
    m = np.array([[0, 1, 1], [1, 0, 0]], dtype=np.uint8)
    p = tmp_path / "zero_one.mat"
    write_v73_masks(p, [m, m * 200], logical=False)
    with h5py.File(p, "r") as f:  # stored as plain uint8, not as a MATLAB logical
        assert f[f["Masks"][0, 0]].attrs["MATLAB_class"] == b"uint8"
    src = MatMattes(p)
    assert src[0].tolist() == [[0, 255, 255], [255, 0, 0]]
    assert src[1].tolist() == (m * 200).tolist()


def test_numeric_bool_masks_read_as_0_and_255(tmp_path):
    """A plain numeric ``Masks`` of HDF5 shape (N, W, H) and bool dtype (an H x W x N logical array
    saved without a cell) reads as N (H, W) masks, foreground 255."""
    masks = np.zeros((2, 3, 4), dtype=bool)  # (N, H, W)
    masks[0, 0, 3] = masks[1, 2, 0] = True
    p = tmp_path / "numeric.mat"
    with h5py.File(p, "w", userblock_size=512) as f:
        f["Masks"] = masks.transpose(0, 2, 1)  # MATLAB column-major: (N, W, H)
    with h5py.File(p, "r") as f:
        assert f["Masks"].dtype == np.bool_
    src = MatMattes(p)
    assert len(src) == 2 and src.size == (4, 3)
    for i in range(2):
        assert src[i].dtype == np.uint8 and src[i].tolist() == (masks[i].astype(np.uint8) * 255).tolist()


def test_a_cell_array_of_references_that_is_not_one_column_is_refused(tmp_path):
    """``Masks`` must be an (N, 1) or (1, N) cell array: a (2, 2) one is a FormatError naming the
    file and the shape, not four frames read in some order."""
    p = tmp_path / "grid.mat"
    with h5py.File(p, "w", userblock_size=512) as f:
        refs = [f.create_dataset(f"#refs#/r{k}", data=np.zeros((3, 2), np.uint8)).ref for k in range(4)]
        cell = f.create_dataset("Masks", shape=(2, 2), dtype=h5py.ref_dtype)
        for k, r in enumerate(refs):
            cell[k // 2, k % 2] = r
    with pytest.raises(FormatError, match=r"grid\.mat.*\(N, 1\) cell array.*\(2, 2\)"):
        MatMattes(p)
