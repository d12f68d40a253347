"""``read(i)`` of every matte source takes a 0-based index in ``[0, num_frames)``: a negative index
or one past the end is a FrameIndexError (an IndexError) naming the source, never the last frame
read silently (Python's negative list indexing) nor a bare IndexError. Indexing (``src[i]``) is
where negative indices count from the end."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from deepfuse.data.mattes import ImageFolderMattes, MatMattes
from deepfuse.errors import FrameIndexError
from test_h36m import write_v73_masks


def _frames():
    out = []
    for k in range(3):
        a = np.zeros((2, 3), np.uint8)
        a[0, k] = 255  # frame k: foreground at column k
        out.append(a)
    return out


def test_image_folder_read_refuses_indices_outside_the_frames(tmp_path):
    for k, a in enumerate(_frames()):
        Image.fromarray(a).save(tmp_path / f"{k:06d}.png")
    src = ImageFolderMattes(tmp_path)
    assert src.read(2).tolist() == _frames()[2].tolist()
    assert src[-1].tolist() == _frames()[2].tolist()  # indexing counts from the end
    for bad in (-1, -3, 3, 4):
        with pytest.raises(FrameIndexError, match=str(tmp_path.name)):
            src.read(bad)


def test_mat_read_refuses_indices_outside_the_frames(tmp_path):
    p = tmp_path / "m.mat"
    write_v73_masks(p, _frames())
    src = MatMattes(p)
    assert src.read(2).tolist() == _frames()[2].tolist()
    for bad in (-1, 3):
        with pytest.raises(FrameIndexError, match=r"m\.mat"):
            src.read(bad)
