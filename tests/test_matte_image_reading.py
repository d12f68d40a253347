"""How ``ImageFolderMattes`` reads the pixel values of each kind of image (docs/data.md,
"TotalCapture reader", the bullet on matte images): a 16-bit PGM (which Pillow opens as a 32-bit
integer image) like the same 16-bit PNG, 32-bit integer images as 16-bit ones, 0/1 integer images
as masks, floating-point images like float ``.mat`` masks, out-of-range integers and undecodable
files refused with a FormatError naming the file. Expected values are hand-computed from those
rules.
"""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from deepfuse.data.mattes import ImageFolderMattes
from deepfuse.errors import FormatError


def _one(tmp_path, arr, name="000000.tif"):
    im = Image.fromarray(arr)
    im.save(tmp_path / name)
    with Image.open(tmp_path / name) as back:
        mode = back.mode
    return ImageFolderMattes(tmp_path).read(0), mode


def test_a_32_bit_integer_image_is_read_as_16_bit(tmp_path):
    """Mode "I": 0, 257, 32768, 65535 -> round(v * 255 / 65535) = 0, 1, 128, 255."""
    got, mode = _one(tmp_path, np.array([[0, 257, 32768, 65535]], np.int32))
    assert mode == "I" and got.tolist() == [[0, 1, 128, 255]]


@pytest.mark.parametrize(("arr", "mode"), [(np.array([[0, 1, 1, 0]], np.int32), "I"),
                                           (np.array([[0, 1, 1, 0]], np.uint16), "I;16")])  # fmt: skip
def test_an_integer_image_of_zeros_and_ones_is_a_mask(tmp_path, arr, mode):
    """Only 0 and 1 in a 32-bit or 16-bit image: a 0/1 mask, foreground 255 (scaled as 16-bit
    values it would be all 0, background)."""
    got, m = _one(tmp_path, arr, "000000.tif" if mode == "I" else "000000.png")
    assert m == mode and got.tolist() == [[0, 255, 255, 0]]


@pytest.mark.parametrize("bad", [-5, 70000])
def test_integer_image_values_outside_16_bit_are_a_format_error(tmp_path, bad):
    """-5 or 70000 in a 32-bit image cannot be a 16-bit value: a FormatError naming the file,
    the frame and the range, not a wrapped value."""
    Image.fromarray(np.array([[0, bad, 300]], np.int32)).save(tmp_path / "000000.tif")
    with pytest.raises(FormatError, match=r"000000\.tif.*frame 0.*outside 0\.\.65535"):
        ImageFolderMattes(tmp_path).read(0)


def test_a_float_image_in_0_1_is_scaled_by_255(tmp_path):
    """Mode "F" with values in [0, 1]: rint(v * 255): 0, 0.25 -> 64 (63.75), 0.75 -> 191 (191.25),
    1 -> 255 (a plain conversion to 8 bits would read them all as 0 or 1, background)."""
    got, mode = _one(tmp_path, np.array([[0.0, 0.25, 0.75, 1.0]], np.float32))
    assert mode == "F" and got.tolist() == [[0, 64, 191, 255]]


def test_a_float_image_above_1_is_taken_as_0_255_and_clipped(tmp_path):
    """Mode "F" with a value above 1: the values are 0..255 already (rounded), 300 clipped to 255."""
    got, _ = _one(tmp_path, np.array([[0.0, 100.4, 300.0]], np.float32))
    assert got.tolist() == [[0, 100, 255]]


def _write_pgm16(path, values):
    """A binary 16-bit PGM (P5, maxval 65535, big-endian samples) of one row."""
    row = np.asarray(values, dtype=">u2")
    path.write_bytes(b"P5\n%d 1\n65535\n" % row.size + row.tobytes())


def test_a_16_bit_pgm_frame_reads_like_the_same_16_bit_png(tmp_path):
    """0, 129, 32768, 65280 -> 0, 1 (0.502 rounded), 128, 254 (254.008) in both formats."""
    values = [0, 129, 32768, 65280]
    (tmp_path / "pgm").mkdir()
    (tmp_path / "png").mkdir()
    _write_pgm16(tmp_path / "pgm" / "000000.pgm", values)
    Image.fromarray(np.array([values], dtype=np.uint16)).save(tmp_path / "png" / "000000.png")
    assert ImageFolderMattes(tmp_path / "pgm").read(0).tolist() == [[0, 1, 128, 254]]
    assert ImageFolderMattes(tmp_path / "png").read(0).tolist() == [[0, 1, 128, 254]]


def test_a_dim_16_bit_pgm_frame_stays_background(tmp_path):
    """16384 / 65535 is a quarter grey: 64 after scaling, below the 128 foreground threshold; a
    scale by the frame's own maximum would turn it into 255 (foreground)."""
    _write_pgm16(tmp_path / "000000.pgm", [0, 16384])
    got = ImageFolderMattes(tmp_path).read(0)
    assert got.dtype == np.uint8 and got.tolist() == [[0, 64]]


def test_size_of_a_folder_whose_first_image_is_corrupt_names_the_file(tmp_path):
    """``size`` opens the first image: one that does not decode is a FormatError naming it, like
    ``read(0)``; not a bare ``PIL.UnidentifiedImageError``."""
    (tmp_path / "000000.png").write_bytes(b"not a png")
    Image.fromarray(np.zeros((2, 3), np.uint8)).save(tmp_path / "000001.png")
    with pytest.raises(FormatError, match=r"000000\.png"):
        ImageFolderMattes(tmp_path).read(0)
    with pytest.raises(FormatError, match=r"000000\.png"):
        _ = ImageFolderMattes(tmp_path).size


def test_a_pgm_of_another_maxval_is_read_on_its_own_scale(tmp_path):
    """A 16-bit PGM with maxval 1023: Pillow rescales it to 0..65535 (512 -> 32800, 1023 ->
    65535), so it reads 0, round(32800 * 255 / 65535) = 128, 255: its full scale is foreground."""
    row = np.array([0, 512, 1023], dtype=">u2")
    (tmp_path / "000000.pgm").write_bytes(b"P5\n3 1\n1023\n" + row.tobytes())
    assert ImageFolderMattes(tmp_path).read(0).tolist() == [[0, 128, 255]]
