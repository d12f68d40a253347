"""Cameras and voxel grids against the literal formulas of docs/conventions.md (tests/reference.py)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import deepfuse as df
from deepfuse.geometry import Camera
from reference import grid_centers, project, random_camera

MODELS = ["none", "opencv", "h36m"]


@pytest.mark.parametrize("model", MODELS)
def test_projection_matches_reference(model):
    rng = np.random.default_rng(1)
    for _ in range(10):
        cam = random_camera(rng, model=model)
        pts = rng.normal([0, 0, 1000], [800, 800, 600], size=(500, 3))
        pts[:5] = cam.center + rng.normal(0, 1, (5, 3)) * 10  # some points around/behind the camera
        uv = cam.project(pts)
        u, v = project(cam.K, cam.R, cam.t, cam.dist, model, pts)
        np.testing.assert_array_equal(np.isnan(uv[:, 0]), np.isnan(u))
        ok = np.isfinite(u)
        np.testing.assert_allclose(uv[ok, 0], u[ok], rtol=1e-10, atol=1e-9)
        np.testing.assert_allclose(uv[ok, 1], v[ok], rtol=1e-10, atol=1e-9)


def test_projection_by_hand():
    cam = df.Camera([[1000, 0, 960], [0, 1000, 540], [0, 0, 1]], np.eye(3), [0, 0, 2000], image_size=(1920, 1080))
    uv = cam.project([[100.0, -50.0, 0.0], [0.0, 0.0, -2000.0], [0.0, 0.0, -2500.0]])
    np.testing.assert_allclose(uv[0], [1010.0, 515.0])
    assert np.isnan(uv[1]).all() and np.isnan(uv[2]).all()
    px, vis = cam.pixels([[100.0, -50.0, 0.0], [1e6, 0, 0]])
    assert px[0].tolist() == [1010, 515] and vis.tolist() == [True, False]


def test_h36m_model_differs_from_opencv():
    K = [[1145.0, 0, 512.5], [0, 1144.0, 515.4], [0, 0, 1]]
    k1, k2, k3, p1, p2 = -0.207, 0.247, -0.00307, -0.00142, -0.000976  # magnitudes of a real H36M camera
    a = df.Camera(K, np.eye(3), [0, 0, 3000], dist=(k1, k2, k3, p1, p2), dist_model="h36m", image_size=(1000, 1002))
    b = df.Camera(K, np.eye(3), [0, 0, 3000], dist=(k1, k2, p1, p2, k3), dist_model="opencv", image_size=(1000, 1002))
    pts = np.array([[x, y, 0.0] for x in (-1200, 0, 1200) for y in (-1200, 0, 1200)])
    d = np.abs(a.project(pts) - b.project(pts)).max()
    assert 0.1 < d < 5.0


def test_camera_validation_names_the_argument():
    good = dict(K=np.eye(3), R=np.eye(3), t=np.zeros(3))
    with pytest.raises(df.CameraError, match="R: not a rotation"):
        df.Camera(good["K"], np.diag([1.0, 1.0, -1.0]), good["t"], name="c1")
    with pytest.raises(df.CameraError, match="singular"):
        df.Camera(np.diag([0.0, 1.0, 1.0]), good["R"], good["t"])
    with pytest.raises(df.ShapeError, match="t: expected shape"):
        df.Camera(good["K"], good["R"], np.zeros(4))
    with pytest.raises(df.NonFiniteError):
        df.Camera(good["K"], good["R"], [0, np.nan, 0])
    with pytest.raises(df.CameraError, match="unknown model"):
        df.Camera(**good, dist_model="fisheye")
    with pytest.raises(df.CameraError, match="exactly 5"):
        df.Camera(**good, dist=(0.1,), dist_model="h36m")
    with pytest.raises(df.DTypeError):
        df.Camera("abc", good["R"], good["t"])
    with pytest.raises(ValueError):  # every error is also a builtin ValueError/TypeError
        df.Camera(**good, image_size=(0, 10))


def test_camera_dict_round_trip_and_scaling():
    rng = np.random.default_rng(3)
    cam = random_camera(rng, model="opencv", size=(1920, 1080), name="cam3")
    assert df.Camera.from_dict(cam.to_dict()) == cam
    small = cam.scaled(0.25)
    assert small.image_size == (480, 270)
    pts = rng.normal([0, 0, 1000], 300, (50, 3))
    # pixel-area scaling about the corner: u' + 0.5 = s (u + 0.5)
    np.testing.assert_allclose(small.project(pts) + 0.5, 0.25 * (cam.project(pts) + 0.5), rtol=1e-12, atol=1e-9)


def test_grid_centers_match_formula():
    g = df.VoxelGrid(center=(100.0, -200.0, 900.0), yaw=0.7, resolution=6, voxel_size=35.0)
    np.testing.assert_allclose(g.centers(), grid_centers(g.center, 0.7, 6, 35.0), atol=1e-9)
    # indexing is [i, j, k] = (x, y, z) in grid axes
    c = g.centers()
    np.testing.assert_allclose(c[1, 0, 0] - c[0, 0, 0], 35.0 * np.array([math.cos(0.7), math.sin(0.7), 0.0]), atol=1e-9)
    np.testing.assert_allclose(c[0, 0, 1] - c[0, 0, 0], [0, 0, 35.0], atol=1e-9)


@given(
    st.tuples(*[st.floats(-5e3, 5e3)] * 3),
    st.floats(-20, 20),
    st.integers(1, 80),
    st.floats(1.0, 100.0),
    st.lists(st.tuples(*[st.floats(-1e4, 1e4)] * 3), min_size=1, max_size=20),
)
def test_world_index_round_trip(center, yaw, res, size, pts):
    g = df.VoxelGrid(center=center, yaw=yaw, resolution=res, voxel_size=size)
    p = np.array(pts)
    np.testing.assert_allclose(g.to_world(g.to_index(p)), p, atol=1e-7 * (1 + np.abs(p).max()))
    idx = np.array([[0, 0, 0], [res - 1, res - 1, res - 1]], dtype=float)
    np.testing.assert_allclose(g.to_index(g.to_world(idx)), idx, atol=1e-8)


@pytest.mark.parametrize("turns", [1, -1, 3])
def test_yaw_full_turns_give_the_yaw_zero_grid(turns):
    """A yaw of 2 pi n is stored as exactly 0 and gives the literal yaw-0 centres of tests/reference.py
    (an independent formula, not a second VoxelGrid that would reduce the yaw the same way)."""
    center = (1.0, -2.0, 3.0)
    g = df.VoxelGrid(center=center, yaw=2 * math.pi * turns, resolution=8, voxel_size=35.0)
    assert g.yaw == 0.0
    np.testing.assert_array_equal(g.centers(), grid_centers(center, 0.0, 8, 35.0))
    # the reduction keeps a non-zero yaw's grid: 0.3 + 2 pi n is 0.3 (to rounding of the reduction)
    h = df.VoxelGrid(center=center, yaw=0.3 + 2 * math.pi * turns, resolution=8, voxel_size=35.0)
    assert abs(h.yaw - 0.3) < 1e-14
    np.testing.assert_allclose(h.centers(), grid_centers(center, 0.3, 8, 35.0), rtol=0, atol=1e-12)


def test_downsample_keeps_centre_and_yaw():
    g = df.VoxelGrid(center=(10, 20, 30), yaw=0.3, resolution=64, voxel_size=35.0)
    h = g.downsample(2)
    assert (h.resolution, h.voxel_size, h.center, h.yaw) == (32, 70.0, g.center, g.yaw)
    # a heatmap voxel centre is the mean of the 8 input voxel centres it covers
    np.testing.assert_allclose(h.centers()[3, 4, 5], g.centers()[6:8, 8:10, 10:12].reshape(-1, 3).mean(0), atol=1e-9)
    with pytest.raises(df.GridError):
        g.downsample(3)


@pytest.mark.parametrize(
    ("kwargs", "cls", "match"),
    [
        (dict(resolution=0), df.GridError, r"^VoxelGrid\.resolution: must be a positive integer"),
        (dict(resolution=2.5), df.GridError, r"^VoxelGrid\.resolution: must be a positive integer"),
        (dict(resolution=1025), df.GridError, r"^VoxelGrid\.resolution: 1025 is larger than the supported 1024"),
        (dict(voxel_size=-1.0), df.GridError, r"^VoxelGrid\.voxel_size: must be positive and finite"),
        (dict(voxel_size=0.0), df.GridError, r"^VoxelGrid\.voxel_size: must be positive and finite"),
        (dict(voxel_size=float("nan")), df.GridError, r"^VoxelGrid\.voxel_size: must be positive and finite"),
        (dict(yaw=float("inf")), df.GridError, r"^VoxelGrid\.yaw: must be finite"),
        (dict(center=(0, 0)), df.ShapeError, r"^VoxelGrid\.center: expected shape \(3,\)"),
        (dict(center=(0, 0, float("nan"))), df.NonFiniteError, r"^VoxelGrid\.center: holds a non-finite value"),
    ],
)
def test_grid_validation(kwargs, cls, match):
    with pytest.raises(cls, match=match) as info:
        df.VoxelGrid(**kwargs)
    assert type(info.value) is cls  # not a subclass raised for some other reason


def test_scaled_refuses_an_image_beyond_the_side_limit():
    """A factor whose image would exceed MAX_IMAGE_SIDE (or overflow to infinity: a raw
    OverflowError from int() before) is a CameraError naming the factor; the limit itself is fine."""
    from deepfuse.errors import CameraError
    from deepfuse.geometry import MAX_IMAGE_SIDE

    cam = df.Camera(np.eye(3), np.eye(3), [0, 0, 1.0], image_size=(1024, 512), name="c1")
    assert cam.scaled(MAX_IMAGE_SIDE / 1024).image_size == (MAX_IMAGE_SIDE, MAX_IMAGE_SIDE // 2)
    for f in (MAX_IMAGE_SIDE / 1000, 2.2e307, 1e308):
        with pytest.raises(CameraError, match=re.escape(f"Camera(c1).scaled: factor {f} gives an image of ")):
            cam.scaled(f)


# --- Camera distortion coefficients: array-like or None -------------------------------------------


@pytest.mark.parametrize("dist", [None, np.array([0.1, -0.05]), [0.1, -0.05]])
def test_camera_takes_array_like_or_none_distortion(dist):
    cam = Camera(np.diag([500.0, 500.0, 1.0]), np.eye(3), [0.0, 0.0, 1000.0], dist,
                 "opencv", (64, 48))  # fmt: skip
    want = [0.0] * 5 if dist is None else [0.1, -0.05, 0.0, 0.0, 0.0]
    assert cam.dist.tolist() == want
