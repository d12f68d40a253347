"""The PyTorch multi-channel volume (CPU tensors here) against the Rust kernel and the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import deepfuse as df
from deepfuse.errors import DTypeError, ShapeError
from deepfuse.torch_volumes import multi_channel_volume_batch_torch, multi_channel_volume_torch
from reference import grid_centers, mcv
from test_culling import make_camera, make_matte


def assert_matches_rust(vol_t, mattes, cams, grids, threshold=0.5):
    """Equal to the Rust kernel except where the numpy reference flags a projection within
    1e-6 px of a pixel boundary (rounding of the affine coefficients may differ there)."""
    rust = df.multi_channel_volume_batch(mattes, cams, grids, threshold)
    got = vol_t.cpu().numpy()
    assert got.dtype == np.uint8 and got.shape == rust.shape
    for f, g in enumerate(grids):
        diff = got[f] != rust[f]
        if diff.any():
            centers = grid_centers(g.center, g.yaw, g.resolution, g.voxel_size)
            _, amb = mcv([np.zeros((c.height, c.width), bool) for c in cams], cams, centers)
            assert not (diff & ~amb).any(), f"{(diff & ~amb).sum()} voxels differ away from pixel boundaries"
    return rust


@given(
    seed=st.integers(0, 2**32 - 1),
    model=st.sampled_from(["none", "opencv", "h36m"]),
    strength=st.sampled_from([0.0, 1.0, 10.0]),
    kind=st.sampled_from(["blobs", "noise", "lines", "threshold"]),
    placement=st.sampled_from(["centre", "around_camera"]),
)
def test_torch_equals_rust(seed, model, strength, kind, placement):
    rng = np.random.default_rng(seed)
    size = (int(rng.integers(20, 90)), int(rng.integers(16, 70)))
    cams = [make_camera(rng, m, strength, size=size) for m in (model, "none", "opencv")]
    centre = rng.normal(0, 300, 3) + [0, 0, 1000]
    if placement == "around_camera":
        centre = cams[0].center
    grids = [df.VoxelGrid(center=centre, yaw=y, resolution=10, voxel_size=rng.uniform(20, 150)) for y in (0.0, 1.3)]
    mattes = np.stack([np.stack([make_matte(rng, kind, *size) for _ in cams]) for _ in grids])
    vol = multi_channel_volume_batch_torch(torch.from_numpy(mattes), cams, grids)
    assert_matches_rust(vol, mattes, cams, grids)


def test_dtypes_and_thresholds():
    rng = np.random.default_rng(1)
    cams = [make_camera(rng, "opencv", 1.0, size=(60, 40)) for _ in range(2)]
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.2, resolution=12, voxel_size=60.0)
    m = np.stack([make_matte(rng, "blobs", 60, 40) for _ in cams])
    probs = (m / 255.0).astype(np.float32)
    ref = assert_matches_rust(multi_channel_volume_torch(torch.from_numpy(m), cams, grid)[None], [m], cams, [grid])
    for t in (torch.from_numpy(probs), torch.from_numpy(m > 0)):
        np.testing.assert_array_equal(multi_channel_volume_torch(t, cams, grid).numpy(), ref[0])
    assert 0.01 < ref.mean() < 0.9
    # threshold 0.75 on the [0, 1] scale: uint8 values >= 192
    m2 = np.where(m > 0, 200, 150).astype(np.uint8)
    assert_matches_rust(
        multi_channel_volume_torch(torch.from_numpy(m2), cams, grid, 0.75)[None], [m2], cams, [grid], 0.75
    )


def test_against_numpy_reference_with_distortion():
    rng = np.random.default_rng(4)
    cams = [make_camera(rng, model, 1.0, size=(80, 60)) for model in ("none", "opencv", "h36m")]
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.7, resolution=14, voxel_size=70.0)
    m = np.stack([make_matte(rng, "blobs", 80, 60) for _ in cams])
    vol = multi_channel_volume_torch(torch.from_numpy(m), cams, grid).numpy()
    ref, amb = mcv([x >= 128 for x in m], cams, grid_centers(grid.center, grid.yaw, 14, 70.0))
    assert not ((vol != ref) & ~amb).any()


@pytest.mark.parametrize(
    ("cx", "cy", "inside"),
    [(39.5, 10.0, False), (-0.5, 10.0, True), (20.0, 29.5, False), (20.0, -0.5, True), (38.5, 28.5, True)],
)
def test_a_voxel_on_the_image_edge_exactly(cx, cy, inside):
    """Hand-made boundary cases: the middle voxel of a 3^3 grid is at camera coordinates (0, 0,
    1000) exactly, so its pixel coordinates are ``(cx + 0.5, cy + 0.5)`` exactly (then floored).
    Column 40 of a 40-pixel-wide image (cx = 39.5) is outside, column 0 (cx = -0.5) inside; the
    same for rows. Both kernels on an all-foreground matte."""
    w, h = 40, 30
    K = np.array([[50.0, 0.0, cx], [0.0, 50.0, cy], [0.0, 0.0, 1.0]])
    cam = df.Camera(K, np.eye(3), np.zeros(3), image_size=(w, h))
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.0, resolution=3, voxel_size=100.0)
    matte = np.full((1, h, w), 255, dtype=np.uint8)
    rust = df.multi_channel_volume(matte, [cam], grid)
    torch_vol = multi_channel_volume_torch(torch.from_numpy(matte), [cam], grid).numpy()
    assert rust[0, 1, 1, 1] == torch_vol[0, 1, 1, 1] == int(inside)
    np.testing.assert_array_equal(torch_vol, rust)


def test_threshold_zero_makes_every_matte_foreground():
    """Threshold 0: every value is >= 0, so every pixel is foreground whatever the dtype -- an
    all-False bool matte included (bool is not compared numerically) -- and both kernels give 1
    wherever a voxel projects into the image."""
    rng = np.random.default_rng(3)
    cams = [make_camera(rng, "opencv", 1.0, size=(50, 40)) for _ in range(2)]
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.4, resolution=8, voxel_size=120.0)
    ones = np.full((2, 40, 50), 255, dtype=np.uint8)
    seen = df.multi_channel_volume(ones, cams, grid)
    assert 0 < seen.mean() < 1  # some voxels project outside an image
    for m in (
        np.zeros((2, 40, 50), dtype=bool),
        np.zeros((2, 40, 50), dtype=np.uint8),
        np.zeros((2, 40, 50), np.float32),
    ):
        np.testing.assert_array_equal(multi_channel_volume_torch(torch.from_numpy(m), cams, grid, 0.0).numpy(), seen)
        np.testing.assert_array_equal(df.multi_channel_volume(m, cams, grid, 0.0), seen)


def test_bad_input_is_rejected():
    cam = make_camera(np.random.default_rng(0), "none", 0.0, size=(8, 6))
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.0, resolution=2, voxel_size=10.0)
    with pytest.raises(ShapeError, match="mattes"):
        multi_channel_volume_torch(torch.zeros((1, 5, 8)), [cam], grid)
    with pytest.raises(ShapeError, match="mattes"):
        multi_channel_volume_torch(torch.zeros((6, 8)), [cam], grid)
    with pytest.raises(DTypeError, match="mattes"):
        multi_channel_volume_torch(np.zeros((1, 6, 8)), [cam], grid)
    with pytest.raises(ShapeError, match="grids"):
        multi_channel_volume_batch_torch(torch.zeros((2, 1, 6, 8)), [cam], [grid])
