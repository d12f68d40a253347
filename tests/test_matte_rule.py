"""One foreground rule for every matte dtype (docs/conventions.md): ``value >= threshold`` on the
[0, 1] scale, the same answer for the same values whatever their dtype or container.

Before: float16 / float32 mattes were compared with the threshold rounded to their precision
(float16 0.5 >= 0.5002 was foreground, the same value as float64 was not), and a 0-255 matte
given as a Python list (int64) was compared unscaled (100 foreground at 0.5, while the uint8
array said background). Now floats compare exactly, and integer mattes other than uint8 must be
0/1 masks. The reference is a float64 comparison turned into a bool matte.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse.errors import ArgumentError, DeepfuseError
from deepfuse.packed import pack_matte, unpack_matte
from deepfuse.torch_volumes import multi_channel_volume_torch


def _look_at(pos, w=96, h=64, name="c"):
    pos = np.asarray(pos, float)
    f = -pos / np.linalg.norm(pos)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    K = np.array([[80.0, 0, w / 2], [0, 80.0, h / 2], [0, 0, 1]])
    return df.Camera(K, R, -R @ pos, image_size=(w, h), name=name)


CAMS = [_look_at([3000.0, 0, 500]), _look_at([0, 3000.0, 800]), _look_at([-2500.0, -1000, 300])]
GRID = df.VoxelGrid(center=(0.0, 0.0, 0.0), voxel_size=60.0, resolution=16)


def _soft_mattes(dtype, seed=0):
    """Per camera a smooth blob of values in [0, 1] (many distinct values near any threshold)."""
    rng = np.random.default_rng(seed)
    out = []
    for c in CAMS:
        y, x = np.mgrid[0 : c.height, 0 : c.width]
        blob = np.exp(-(((x - c.width / 2) / 25.0) ** 2 + ((y - c.height / 2) / 18.0) ** 2))
        out.append((blob * rng.uniform(0.9, 1.0, blob.shape)).astype(dtype))
    return out


def _reference(mattes, threshold):
    masks = [np.asarray(m).astype(np.float64) >= threshold for m in mattes]
    return df.multi_channel_volume(masks, CAMS, GRID, 0.5)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64])
@pytest.mark.parametrize("threshold", [0.5, 0.5002, 0.7, 0.8765432])
def test_float_mattes_compare_exactly_whatever_their_precision(dtype, threshold):
    m = _soft_mattes(dtype)
    want = _reference(m, threshold)
    assert want.any() and not want.all()
    assert np.array_equal(df.multi_channel_volume(m, CAMS, GRID, threshold), want)
    # the float64 copy of the same values gives the same volume (it did not for float16 / 32)
    assert np.array_equal(df.multi_channel_volume([x.astype(np.float64) for x in m], CAMS, GRID, threshold), want)
    for x in m:
        assert np.array_equal(unpack_matte(pack_matte(x, threshold)), x.astype(np.float64) >= threshold)
    t = torch.from_numpy(np.stack(m))
    assert np.array_equal(multi_channel_volume_torch(t, CAMS, GRID, threshold).numpy(), want)


def test_float16_half_against_a_threshold_just_above_it():
    m = [np.full((c.height, c.width), 0.5, np.float16) for c in CAMS]  # exactly 0.5
    assert not df.multi_channel_volume(m, CAMS, GRID, 0.5002).any()  # was all foreground
    assert df.multi_channel_volume(m, CAMS, GRID, 0.5).any()
    bf = torch.full((1, len(CAMS), CAMS[0].height, CAMS[0].width), 0.5, dtype=torch.bfloat16)
    assert not multi_channel_volume_torch(bf[0], CAMS, GRID, 0.5002).any()


def test_a_list_of_a_uint8_matte_is_refused_not_read_unscaled():
    u8 = [(x * 255).astype(np.uint8) for x in _soft_mattes(np.float64)]
    soft = [np.where(x > 0, 100, 0).astype(np.uint8) for x in u8]  # 100/255 < 0.5: background
    assert not df.multi_channel_volume(soft, CAMS, GRID, 0.5).any()
    with pytest.raises(ArgumentError, match=r"mattes\[0\]: an integer matte of dtype int64 must hold only 0 "
                                            r"and 1 \(a mask\), got values 0\.\.100") as e:  # fmt: skip
        df.multi_channel_volume([x.tolist() for x in soft], CAMS, GRID, 0.5)  # was all foreground
    assert isinstance(e.value, DeepfuseError)
    with pytest.raises(ArgumentError, match=r"matte: an integer matte of dtype int64"):
        pack_matte(soft[0].tolist(), 0.5)
    with pytest.raises(ArgumentError, match=r"mattes\[0\]: an integer matte of dtype int64 must hold only 0 and 1 "
                                            r"\(a mask\), got values 0\.\.100"):  # fmt: skip
        multi_channel_volume_torch(torch.tensor(np.stack(soft), dtype=torch.int64), CAMS, GRID, 0.5)


def test_integer_masks_of_0_and_1_still_work():
    masks = [x >= 0.5 for x in _soft_mattes(np.float64)]
    want = df.multi_channel_volume(masks, CAMS, GRID, 0.5)
    assert want.any()
    for conv in (lambda b: b.astype(np.int64), lambda b: b.astype(np.int16).tolist(), lambda b: b.astype(np.uint16)):
        assert np.array_equal(df.multi_channel_volume([conv(b) for b in masks], CAMS, GRID, 0.5), want)
    t = torch.from_numpy(np.stack(masks).astype(np.int32))
    assert np.array_equal(multi_channel_volume_torch(t, CAMS, GRID, 0.5).numpy(), want)
