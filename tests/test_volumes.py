"""Multi-channel volumes and the probabilistic visual hull against tests/reference.py."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import deepfuse as df
from deepfuse import _ext
from reference import grid_centers, h36m_calibration_dir, look_at, mcv, project, random_camera

H36M = h36m_calibration_dir()


def blob_matte(rng, w, h):
    """A random smooth-ish foreground blob plus speckle, as uint8 0/255."""
    yy, xx = np.mgrid[0:h, 0:w]
    m = np.zeros((h, w), bool)
    for _ in range(4):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        rx, ry = rng.uniform(0.05, 0.4) * w, rng.uniform(0.05, 0.4) * h
        m |= ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 < 1
    m ^= rng.random((h, w)) < 0.05
    return m.astype(np.uint8) * 255


def check_against_reference(mattes, cams, grid, vol, threshold=0.5):
    centers = grid_centers(grid.center, grid.yaw, grid.resolution, grid.voxel_size)
    fg = []
    for m in mattes:
        m = np.asarray(m)
        fg.append(m.astype(np.float64) / 255.0 >= threshold if m.dtype == np.uint8 else m >= threshold)
    ref, amb = mcv(fg, cams, centers)
    assert vol.shape == ref.shape and vol.dtype == np.uint8
    diff = (vol != ref) & ~amb
    assert not diff.any(), f"{diff.sum()} voxels differ away from pixel boundaries"
    assert amb.mean() < 0.01  # the exclusion is rare, so the comparison is meaningful
    return ref


@pytest.mark.parametrize("seed", range(6))
def test_mcv_matches_reference_random_cameras_and_grids(seed):
    rng = np.random.default_rng(seed)
    cams = [
        random_camera(rng, model=m, name=f"c{i}")
        for i, m in enumerate(["none", "opencv", "h36m", rng.choice(["none", "opencv", "h36m"])])
    ]
    mattes = [blob_matte(rng, c.width, c.height) for c in cams]  # several sizes in one call
    grid = df.VoxelGrid(
        center=tuple(rng.normal([0, 0, 1000], 300)),
        yaw=rng.uniform(-7, 7),
        resolution=int(rng.integers(4, 24)),
        voxel_size=rng.uniform(20, 120),
    )
    vol = df.multi_channel_volume(mattes, cams, grid)
    ref = check_against_reference(mattes, cams, grid, vol)
    assert 0 < ref.sum() < ref.size  # not trivially all 0 or all 1


@pytest.mark.skipif(not (H36M / "camera-parameters.json").is_file(), reason="real H36M calibration not found")
def test_mcv_real_h36m_cameras():
    calib = json.loads((H36M / "camera-parameters.json").read_text())
    sizes = {"54138969": (1000, 1002), "60457274": (1000, 1002), "55011271": (1000, 1000), "58860488": (1000, 1000)}
    cams = []
    for cid, (w, h) in sizes.items():
        intr = calib["intrinsics"][cid]
        ext = calib["extrinsics"]["S9"][cid]
        k1, k2, p1, p2, k3 = np.ravel(intr["distortion"])
        cams.append(
            df.Camera(
                intr["calibration_matrix"], ext["R"], np.ravel(ext["t"]), (k1, k2, k3, p1, p2), "h36m", (w, h), cid
            )
        )
    # mattes: the silhouette of a vertical 1.7 m capsule standing in the middle of the room
    grid = df.VoxelGrid(center=(0.0, 0.0, 900.0), yaw=0.4, resolution=32, voxel_size=70.0)
    mattes = []
    for c in cams:
        pts = np.array([[0, 0, z] for z in np.linspace(100, 1800, 60)])
        uv = np.stack([c.project(p + d) for p in pts for d in np.random.default_rng(0).normal(0, 150, (20, 3))])
        m = np.zeros((c.height, c.width), np.uint8)
        px = np.clip(np.floor(uv + 0.5).astype(int), 0, [c.width - 1, c.height - 1])
        for x, y in px:
            m[max(0, y - 25) : y + 25, max(0, x - 25) : x + 25] = 255
        mattes.append(m)
    vol = df.multi_channel_volume(mattes, cams, grid)
    ref = check_against_reference(mattes, cams, grid, vol)
    assert ref.sum() > 100


def test_batch_equals_single_frames_with_different_grids():
    rng = np.random.default_rng(7)
    cams = [random_camera(rng, size=(64, 48), name=str(i)) for i in range(3)]
    mattes = np.stack([[blob_matte(rng, 64, 48) for _ in cams] for _ in range(5)])
    grids = [
        df.VoxelGrid(
            center=tuple(rng.normal([0, 0, 1000], 200)), yaw=rng.uniform(-3, 3), resolution=10, voxel_size=60.0
        )
        for _ in range(5)
    ]
    batch = df.multi_channel_volume_batch(mattes, cams, grids)
    assert batch.shape == (5, 3, 10, 10, 10)
    for f in range(5):
        np.testing.assert_array_equal(batch[f], df.multi_channel_volume(mattes[f], cams, grids[f]))
    # threads do not change the result
    np.testing.assert_array_equal(batch, df.multi_channel_volume_batch(mattes, cams, grids, num_threads=1))


def test_threshold_and_dtypes():
    cam = df.Camera(
        [[50, 0, 15.5], [0, 50, 11.5], [0, 0, 1]], *look_at([0, 0, 3000], [0, 0, 0], up=(0, 1, 0)), image_size=(32, 24)
    )
    grid = df.VoxelGrid(resolution=8, voxel_size=40.0)
    for value, expect in [(127, 0), (128, 1)]:
        m = np.full((24, 32), value, np.uint8)
        assert df.multi_channel_volume([m], [cam], grid).max() == expect
    f = np.full((24, 32), 0.5)
    assert df.multi_channel_volume([f], [cam], grid).max() == 1
    assert df.multi_channel_volume([f - 1e-9], [cam], grid).max() == 0
    b = np.ones((24, 32), bool)
    i16 = np.ones((24, 32), np.int16)
    assert df.multi_channel_volume([b], [cam], grid).sum() == df.multi_channel_volume([i16], [cam], grid).sum() > 0
    # non-contiguous input and inputs never modified
    big = np.full((48, 64), 200, np.uint8)
    view = big[::2, ::2]
    before = big.copy()
    assert df.multi_channel_volume([view], [cam], grid).sum() > 0
    np.testing.assert_array_equal(big, before)
    assert df.multi_channel_volume([f], [cam], grid, threshold=0.6).max() == 0


def test_yaw_is_an_angle_in_the_python_layer_and_in_the_core():
    """VoxelGrid reduces the yaw; the core must also treat an unreduced yaw as the same angle."""
    assert df.VoxelGrid(yaw=2 * math.pi).yaw == 0.0
    assert df.VoxelGrid(yaw=0.3 - 4 * math.pi) == df.VoxelGrid(yaw=0.3 - 4 * math.pi + 4 * math.pi)
    rng = np.random.default_rng(2)
    cams = [random_camera(rng, name=str(i)) for i in range(2)]
    mattes = [blob_matte(rng, c.width, c.height) for c in cams]
    grid = df.VoxelGrid(center=(0, 0, 1000), yaw=0.3, resolution=16, voxel_size=50)
    for turns in (1, -3, 10):
        packed = grid.packed()
        packed[3] = 0.3 + 2 * math.pi * turns  # bypasses VoxelGrid's reduction
        vol = _ext.mcv_batch(mattes, [128, 128], df.volumes.pack_cameras(cams), packed[None], None)[0]
        ref = check_against_reference(mattes, cams, grid, vol)  # the reference of yaw 0.3
        assert 0 < ref.sum() < ref.size


def test_pvh_matches_reference_product():
    rng = np.random.default_rng(5)
    cams = [random_camera(rng, name=str(i)) for i in range(3)]
    probs = [rng.random((c.height, c.width)).astype(np.float32) for c in cams]
    grid = df.VoxelGrid(center=(0, 0, 1000), yaw=0.2, resolution=12, voxel_size=80.0)
    pvh = df.probabilistic_visual_hull(probs, cams, grid)
    assert pvh.shape == (12, 12, 12) and pvh.dtype == np.float32
    centers = grid_centers(grid.center, grid.yaw, 12, 80.0)
    ref = np.ones((12, 12, 12))
    amb = np.zeros((12, 12, 12), bool)
    for c, p in zip(cams, probs):
        u, v = project(c.K, c.R, c.t, c.dist, c.dist_model, centers)
        ok = np.isfinite(u)
        uu, vv = np.where(ok, u + 0.5, -1), np.where(ok, v + 0.5, -1)
        amb |= ok & ((np.abs(uu - np.round(uu)) < 1e-6) | (np.abs(vv - np.round(vv)) < 1e-6))
        inside = ok & (uu >= 0) & (uu < c.width) & (vv >= 0) & (vv < c.height)
        val = np.where(
            inside, p[np.where(inside, np.floor(vv), 0).astype(int), np.where(inside, np.floor(uu), 0).astype(int)], 0.0
        )
        ref *= val
    np.testing.assert_allclose(pvh[~amb], ref[~amb], rtol=1e-5, atol=1e-7)
    # uint8 mattes are read on the [0, 1] scale
    u8 = [np.full((c.height, c.width), 255, np.uint8) for c in cams]
    assert df.probabilistic_visual_hull(u8, cams, grid).max() == 1.0


def test_volume_errors_name_the_argument():
    rng = np.random.default_rng(0)
    cam = random_camera(rng, size=(40, 30), name="left")
    grid = df.VoxelGrid(resolution=4, voxel_size=100.0)
    good = np.zeros((30, 40), np.uint8)
    with pytest.raises(df.ShapeError, match=r"^mattes\[0\]: .*left"):
        df.multi_channel_volume([np.zeros((31, 40), np.uint8)], [cam], grid)
    with pytest.raises(df.ShapeError, match="2 mattes for 1 camera$"):
        df.multi_channel_volume([good, good], [cam], grid)
    with pytest.raises(df.DTypeError):
        df.multi_channel_volume([good.astype(complex)], [cam], grid)
    with pytest.raises(df.NonFiniteError):
        df.multi_channel_volume([np.full((30, 40), np.nan)], [cam], grid)
    with pytest.raises(df.ArgumentError, match="threshold"):
        df.multi_channel_volume([good], [cam], grid, threshold=2.0)
    with pytest.raises(df.DTypeError, match="grid"):
        df.multi_channel_volume([good], [cam], "grid")
    with pytest.raises(df.GridError):
        df.multi_channel_volume_batch([[good], [good]], [cam], [grid, df.VoxelGrid(resolution=5)])
    with pytest.raises(df.ArgumentError, match=r"^mattes\[0\]: a floating-point matte must lie on \[0, 1\]"):
        df.probabilistic_visual_hull([np.full((30, 40), 2.0)], [cam], grid)
    with pytest.raises(df.ArgumentError, match="num_threads"):
        df.multi_channel_volume([good], [cam], grid, num_threads=0)


@pytest.mark.parametrize(
    "model,dist", [("opencv", (-0.08,)), ("h36m", (-0.2, 0.05, -0.01, 0.0, 0.0)), ("opencv", (0, 0, 0, 0, 0))]
)
def test_mcv_radial_only_and_zero_coefficients(model, dist):
    """Zero tangential (or all-zero) coefficients take specialised kernels: same volumes."""
    rng = np.random.default_rng(11)
    base = [random_camera(rng, model="none", name=str(i)) for i in range(3)]
    cams = [df.Camera(c.K, c.R, c.t, dist=dist, dist_model=model, image_size=c.image_size, name=c.name) for c in base]
    mattes = [blob_matte(rng, c.width, c.height) for c in cams]
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.9, resolution=20, voxel_size=60.0)
    ref = check_against_reference(mattes, cams, grid, df.multi_channel_volume(mattes, cams, grid))
    assert 0 < ref.sum() < ref.size
