"""The probabilistic-visual-hull model input (``InputSpec.volume = "pvh"``, ``data.volume``): one
channel, the product over the cameras present of the thresholded mattes, checked against the Rust
``probabilistic_visual_hull`` (an independent kernel) and a numpy product."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse.inference import model_input, pvh_from_mcv
from deepfuse.model import DeepFuseConfig
from deepfuse.sample import InputSpec, Sample
from deepfuse.train_config import ConfigError, TrainConfig
from reference import random_camera

R = 16
TINY = dict(num_cameras=1, input_resolution=16, voxel_size=100.0, heatmap_resolution=8, stem_channels=8,
            channels=16, channel_increase=8, depth=1, num_blocks=1, vision_only=True)  # fmt: skip


def _scene(seed: int, k: int = 4):
    rng = np.random.default_rng(seed)
    cams = [random_camera(rng, size=(64, 48), name=f"c{i}") for i in range(k)]
    mattes = []
    for c in cams:
        w, h = c.image_size
        yy, xx = np.mgrid[:h, :w]
        cx, cy, rad = rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h, rng.uniform(0.2, 0.45) * h
        blob = (xx - cx) ** 2 + (yy - cy) ** 2 < rad**2
        noise = rng.random((h, w)) < 0.05
        mattes.append(np.where(blob ^ noise, 255, 0).astype(np.uint8))
    grid = df.VoxelGrid((0.0, 0.0, 1000.0), rng.uniform(-np.pi, np.pi), R, 100.0)
    return cams, mattes, grid


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pvh_from_the_mcv_is_the_rust_probabilistic_hull_of_the_thresholded_mattes(seed):
    cams, mattes, grid = _scene(seed)
    mcv = df.multi_channel_volume(mattes, cams, grid, 0.5)
    binary = [(m >= 128).astype(np.uint8) * 255 for m in mattes]
    want = df.probabilistic_visual_hull(binary, cams, grid)
    got = pvh_from_mcv(torch.from_numpy(mcv[None]))[0, 0].numpy()
    np.testing.assert_array_equal(got.astype(np.float32), want)
    # a camera left out leaves the product: the hull of the other three
    present = torch.tensor([[True, False, True, True]])
    want3 = df.probabilistic_visual_hull([binary[i] for i in (0, 2, 3)], [cams[i] for i in (0, 2, 3)], grid)
    got3 = pvh_from_mcv(torch.from_numpy(mcv[None]), present)[0, 0].numpy()
    np.testing.assert_array_equal(got3.astype(np.float32), want3)
    assert want3.sum() >= want.sum()  # fewer cameras carve less
    assert want.sum() > 0  # the scene is not trivially empty


def test_pvh_with_no_camera_present_is_empty_and_shapes_are_checked():
    mcv = torch.ones(2, 3, 4, 4, 4, dtype=torch.uint8)
    out = pvh_from_mcv(mcv, torch.tensor([[False] * 3, [True, False, False]]))
    assert out.shape == (2, 1, 4, 4, 4) and out.dtype == torch.uint8
    assert out[0].sum() == 0 and out[1].sum() == 64
    with pytest.raises(df.ShapeError, match="present"):
        pvh_from_mcv(mcv, torch.ones(2, 2, dtype=torch.bool))
    with pytest.raises(df.ShapeError, match="mcv"):
        pvh_from_mcv(mcv[0])


def test_model_input_feeds_one_pooled_hull_channel_and_honours_the_camera_masks():
    cams, mattes, grid = _scene(3)
    spec = InputSpec(resolution=R, voxel_size=100.0, num_cameras=4, volume="pvh", center="gt")
    assert spec.input_channels == 1 and InputSpec(num_cameras=4).input_channels == 4
    cfg = DeepFuseConfig(**TINY)
    s = Sample(1, "walking2", 0, cameras=tuple(cams), mattes=mattes, center=np.asarray(grid.center), yaw=grid.yaw)
    x = model_input([s], spec, cfg, "cpu").mcv
    mcv = df.multi_channel_volume(mattes, cams, grid, 0.5)
    assert x.shape == (1, 1, R, R, R)
    np.testing.assert_array_equal(x[0, 0].numpy(), mcv.min(axis=0).astype(np.float32))
    # the sample's own mask and the caller's mask both take cameras out of the product
    masked = model_input([s.replace(camera_mask=np.array([1, 1, 0, 1], bool))], spec, cfg, "cpu").mcv
    np.testing.assert_array_equal(masked[0, 0].numpy(), mcv[[0, 1, 3]].min(axis=0).astype(np.float32))
    shut = model_input([s], spec, cfg, "cpu", camera_mask=[1, 1, 0, 1]).mcv
    torch.testing.assert_close(shut, masked, rtol=0, atol=0)
    assert not torch.equal(masked, x)


def test_the_volume_is_a_checked_field_of_the_spec_and_the_config():
    spec = InputSpec(num_cameras=4, volume="pvh")
    assert InputSpec.from_json(spec.to_json()) == spec
    old = spec.to_dict()
    del old["volume"]  # weights written before the field: the MCV
    assert InputSpec.from_dict(old).volume == "mcv"
    with pytest.raises(df.ArgumentError, match="volume"):
        InputSpec(volume="hull")
    assert TrainConfig().with_overrides(["data.volume=pvh"]).data.volume == "pvh"
    with pytest.raises(ConfigError, match="volume"):
        TrainConfig().with_overrides(["data.volume=voxels"])
