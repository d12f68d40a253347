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
from reference import grid_centers, look_at, project, random_camera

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


@pytest.mark.parametrize(("i", "j"), [(1, 0), (2, 0), (2, 1)])
def test_intrinsics_below_the_diagonal_are_refused(i, j):
    """K is upper triangular with K[2, 2] = 1: a non-zero entry below the diagonal (a transposed K,
    or a skew written in the wrong place) is a CameraError, not a silently different camera."""
    K = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
    K[i, j] = 0.5
    with pytest.raises(
        df.errors.CameraError, match=r"Camera\(cam\)\.K: last row must be \(0, 0, 1\) and K\[1,0\] zero"
    ):
        Camera(K, np.eye(3), np.zeros(3), image_size=(640, 480))


def test_camera_center_is_where_it_was_placed():
    """``Camera.center`` = ``-R^T t``: a camera placed at ``pos`` looking at a target (world to
    camera ``x_c = R (x - pos)``, so ``t = -R pos``) reports ``pos``, and projects the target onto
    its principal point; R random, not symmetric, so ``-R t`` would be elsewhere."""
    rng = np.random.default_rng(11)
    for _ in range(5):
        pos = rng.normal(0.0, 3000.0, 3)
        target = rng.normal(0.0, 500.0, 3)
        R, t = look_at(pos, target)
        cam = df.Camera([[800.0, 0, 320], [0, 800.0, 240], [0, 0, 1]], R, t, image_size=(640, 480))
        np.testing.assert_allclose(cam.center, pos, atol=1e-9)
        np.testing.assert_allclose(cam.project(target[None])[0], [320.0, 240.0], atol=1e-9)
        assert not np.allclose(-R @ t, pos)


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
        (
            dict(resolution=32, voxel_size=1e308),
            df.GridError,
            r"^VoxelGrid: voxel centres overflow float64: center \(0\.0, 0\.0, 0\.0\) mm, side 32 x 1e\+308 mm$",
        ),
        (
            dict(center=(0, -1.7e308, 0), resolution=2, voxel_size=1e307),
            df.GridError,
            r"^VoxelGrid: voxel centres overflow float64",
        ),
    ],
)
def test_grid_validation(kwargs, cls, match):
    with pytest.raises(cls, match=match) as info:
        df.VoxelGrid(**kwargs)
    assert type(info.value) is cls  # not a subclass raised for some other reason


def test_grid_of_large_but_representable_extent_has_finite_centres():
    g = df.VoxelGrid((1e300, 0.0, -1e300), 0.3, 8, 1e306)
    assert np.isfinite(g.centers()).all()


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


# --- Camera image_size and isclose tolerances: junk refused by name --------------------------------

_K = [[60.0, 0.0, 47.5], [0.0, 60.0, 26.5], [0.0, 0.0, 1.0]]
_SIZE_HEAD = "Camera(c).image_size: expected (W, H), a pair of numbers of pixels, got "


@pytest.mark.parametrize(
    "size, cls, tail",
    [
        ("96", "ShapeError", "'96'"),  # from_dict made it tuple("96"): a 9 x 6 camera
        (96, "ShapeError", "96"),  # from_dict raised a bare TypeError
        ([96], "ShapeError", "1 value [96]"),
        ((96, 54, 1), "ShapeError", "3 values (96, 54, 1)"),
        ([96] * 10**6, "ShapeError", "1000000 values"),  # counted, not printed (it took a minute)
        (np.zeros((10**5, 2)), "ShapeError", "an array of shape (100000, 2)"),
        (["96", "54"], "DTypeError", "['96', '54'] (an entry '96' is no number)"),
        ([True, True], "DTypeError", "[True, True] (an entry True is no number)"),  # was a 1 x 1 camera
        ([96 + 0j, 54], "DTypeError", "[(96+0j), 54] (an entry (96+0j) is no number)"),
        (np.array([96, 54], complex), "DTypeError", "an array of dtype complex128"),
        (np.array([96, 54], object), "DTypeError", "an array of dtype object"),
        (np.array(["96", "54"]), "DTypeError", "an array of dtype <U2"),
    ],
)
def test_camera_image_size_must_be_a_pair_of_numbers(size, cls, tail):
    for make in (
        lambda: Camera(_K, np.eye(3), [0, 0, 0], image_size=size, name="c"),
        lambda: Camera.from_dict({"K": _K, "R": np.eye(3).tolist(), "t": [0, 0, 0], "image_size": size, "name": "c"}),
    ):
        with pytest.raises(getattr(df.errors, cls)) as info:
            make()
        assert str(info.value) == _SIZE_HEAD + tail


def test_camera_image_size_takes_pairs_of_numbers_as_before():
    for size in ([96, 54], (96.0, 54.0), np.array([96, 54]), np.array([96, 54], np.float32),
                 (np.int64(96), np.uint16(54)), iter([96, 54]), range(96, 152, 42)):  # fmt: skip
        assert Camera(_K, np.eye(3), [0, 0, 0], image_size=size).image_size in ((96, 54), (96, 138))
    d = Camera(_K, np.eye(3), [0, 0, 0], image_size=(96, 54), name="c").to_dict()
    assert Camera.from_dict(d).image_size == (96, 54) and Camera.from_dict(d).to_dict() == d


def test_camera_isclose_refuses_junk_tolerances():
    cam = Camera(_K, np.eye(3), [0, 0, 0], image_size=(96, 54), name="c")
    for kw, cls, text in (
        (dict(rtol=None), "DTypeError", "rtol must be a real number, got None"),  # a numpy TypeError before
        (dict(atol="1e-3"), "DTypeError", "atol must be a real number, got '1e-3'"),
        (dict(atol=True), "DTypeError", "atol must be a real number, got True"),
        (dict(rtol=-1.0), "ArgumentError", "rtol must be >= 0, got -1.0"),
        (dict(atol=math.nan), "ArgumentError", "atol must be >= 0, got nan"),
    ):
        with pytest.raises(getattr(df.errors, cls)) as info:
            cam.isclose(cam, **kw)
        assert str(info.value) == f"Camera(c).isclose: {text}"
    moved = Camera(_K, np.eye(3), [0, 0, 1e-3], image_size=(96, 54))
    assert cam.isclose(moved, atol=np.float32(1e-2)) and not cam.isclose(moved, atol=0, rtol=0)


# --- VoxelGrid.centers: an AllocationError, not a bare MemoryError ---------------------------------


def test_voxel_grid_centers_unchanged_for_normal_sizes():
    g = df.VoxelGrid((10.0, -20.0, 900.0), 0.7, 5, 35.0)
    np.testing.assert_allclose(g.centers(), grid_centers(g.center, g.yaw, 5, 35.0), rtol=0, atol=1e-9)
    ax = np.arange(5.0)  # bit for bit what the unwrapped code computed
    np.testing.assert_array_equal(g.centers(), g.to_world(np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1)))


def test_voxel_grid_centers_too_large_raise_allocation_error():
    """At the documented largest resolution, 1024, the centres take 25.8 GB (about three times
    that while computed). In a child process whose address space is capped 2 GiB above what it
    uses, numpy's bare MemoryError must come out as AllocationError giving the bytes."""
    import subprocess
    import sys
    from pathlib import Path

    if not Path("/proc/self/statm").exists():
        pytest.skip("needs /proc (Linux) to cap the child's memory")
    code = (
        "import resource\n"
        "import deepfuse as df\n"
        "with open('/proc/self/statm') as f: pages = int(f.read().split()[0])\n"
        "cap = pages * resource.getpagesize() + 2**31\n"
        "resource.setrlimit(resource.RLIMIT_AS, (cap, resource.getrlimit(resource.RLIMIT_AS)[1]))\n"
        "try:\n"
        "    df.VoxelGrid(resolution=1024).centers()\n"
        "    print('no error')\n"
        "except BaseException as exc:\n"
        "    print(type(exc).__name__, isinstance(exc, MemoryError), exc)\n"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == (
        "AllocationError True VoxelGrid.centers: the (1024, 1024, 1024, 3) float64 voxel centres take 25769803776 "
        "bytes (and about 3 times that while computed), which do not fit in memory"
    )
