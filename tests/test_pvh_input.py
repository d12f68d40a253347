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


def _scene(seed: int, k: int = 4, resolution: int = R, voxel_size: float = 100.0):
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
    grid = df.VoxelGrid((0.0, 0.0, 1000.0), rng.uniform(-np.pi, np.pi), resolution, voxel_size)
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


def _mean_pool(v: np.ndarray, f: int) -> np.ndarray:
    """(..., R, R, R) -> (..., R/f, R/f, R/f): the mean of each f^3 block (numpy, not torch)."""
    r = v.shape[-1] // f
    blocks = v.reshape(*v.shape[:-3], r, f, r, f, r, f).astype(np.float64)
    return blocks.mean(axis=(-5, -3, -1))


def test_model_input_feeds_one_pooled_hull_channel_and_honours_the_camera_masks():
    # computed on 32^3 voxels of 50 mm, fed to the 16^3 x 100 mm model: each input voxel pools 2^3
    cams, mattes, grid = _scene(3, resolution=2 * R, voxel_size=50.0)
    spec = InputSpec(resolution=2 * R, voxel_size=50.0, num_cameras=4, volume="pvh", center="gt")
    assert spec.input_channels == 1 and InputSpec(num_cameras=4).input_channels == 4
    cfg = DeepFuseConfig(**TINY)
    assert spec.pool_factor(cfg) == 2
    s = Sample(1, "walking2", 0, cameras=tuple(cams), mattes=mattes, center=np.asarray(grid.center), yaw=grid.yaw)
    x = model_input([s], spec, cfg, "cpu").mcv
    mcv = df.multi_channel_volume(mattes, cams, grid, 0.5)
    assert mcv.shape == (4, 2 * R, 2 * R, 2 * R) and set(np.unique(mcv)) == {0, 1}
    assert x.shape == (1, 1, R, R, R) and x.dtype == torch.float32
    # the product over the cameras (of 0/1 values: their minimum) first, then the mean of each 2^3 block
    want = _mean_pool(mcv.prod(axis=0), 2)
    np.testing.assert_allclose(x[0, 0].numpy(), want, rtol=0, atol=1e-7)
    # the order matters in this scene: the product of the pooled channels (and their minimum)
    # differ, and some input voxels are partly inside the hull
    pooled_first = _mean_pool(mcv, 2)
    assert np.abs(pooled_first.prod(axis=0) - want).max() > 0.1
    assert np.abs(pooled_first.min(axis=0) - want).max() > 0.1
    assert ((want > 0) & (want < 1)).sum() > 10 and (want == 1).sum() > 0
    # the sample's own mask and the caller's mask both take cameras out of the product
    masked = model_input([s.replace(camera_mask=np.array([1, 1, 0, 1], bool))], spec, cfg, "cpu").mcv
    want3 = _mean_pool(mcv[[0, 1, 3]].prod(axis=0), 2)
    np.testing.assert_allclose(masked[0, 0].numpy(), want3, rtol=0, atol=1e-7)
    assert np.abs(_mean_pool(mcv[[0, 1, 3]], 2).prod(axis=0) - want3).max() > 0.1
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
