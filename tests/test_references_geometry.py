"""Camera projection and pixel rounding, the voxel grid, IMU bone orientations, hull centring and
bone cylinders, against independent references.

Every expected value is written here from the formulas of docs/conventions.md (and the design
document's conventions), in plain numpy, with scipy's ``Rotation`` for rotations, a hand-written
flood fill for connected components, or by hand; nothing is taken from the library. The real
Human3.6M calibration is read with h5py / json directly and projected with the formula of the
Human3.6M code package (``project_point_radial``).
"""

from __future__ import annotations

import collections
import json
import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import deepfuse as df
from deepfuse import geometry as G
from deepfuse import skeleton as S
from deepfuse.centering import CaptureArea, HullCenterer, _largest_component
from deepfuse.data import h36m
from deepfuse.model import bone_volumes
from reference import h36m_calibration_dir

MODELS = ("none", "opencv", "h36m")


# ------------------------------------------------------------------------------------------------
# Plain-numpy references
# ------------------------------------------------------------------------------------------------
def ref_project(K, R, t, model, dist, X) -> np.ndarray:
    """(N, 2) pixel ``(u, v)`` of world points (N, 3) mm, NaN behind the camera: docs/conventions.md,
    "Cameras", written out literally (``dist`` in the model's own order)."""
    K, R, t, X = (np.asarray(a, dtype=np.float64) for a in (K, R, t, X))
    xc = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = xc[:, 0] / xc[:, 2], xc[:, 1] / xc[:, 2]
    r2 = x * x + y * y
    d = list(dist) + [0.0] * (5 - len(dist))
    if model == "none":
        xd, yd = x, y
    elif model == "opencv":
        k1, k2, p1, p2, k3 = d
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    else:
        k1, k2, k3, p1, p2 = d
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        tan = p1 * y + p2 * x
        xd = x * (radial + tan) + p2 * r2
        yd = y * (radial + tan) + p1 * r2
    uv = np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=-1)
    uv[~(xc[:, 2] > 0)] = np.nan
    return uv


def ref_pixels(uv: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Pixel ``(floor(u + 0.5), floor(v + 0.5))`` and whether it lies in the ``width x height`` image."""
    f = np.floor(np.nan_to_num(uv, nan=-1.0) + 0.5)
    ok = np.isfinite(uv).all(axis=-1) & (f[:, 0] >= 0) & (f[:, 0] < width) & (f[:, 1] >= 0) & (f[:, 1] < height)
    px = np.zeros(uv.shape, dtype=np.int64)
    px[ok] = f[ok]
    return px, ok


def near_pixel_edge(uv: np.ndarray, eps: float = 1e-7) -> np.ndarray:
    """(N,) True where ``u + 0.5`` or ``v + 0.5`` is within ``eps`` of an integer: a voxel there may
    round either way between two correct evaluations of the same formula."""
    frac = np.abs((uv + 0.5) - np.round(uv + 0.5))
    return (np.nan_to_num(frac, nan=1.0) < eps).any(axis=-1)


def ref_grid_centres(center, yaw, res, size) -> np.ndarray:
    """(res^3, 3) world voxel centres, ``[i, j, k]`` order, with scipy's rotation about +z."""
    idx = np.stack(np.meshgrid(*[np.arange(res)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    rot = Rotation.from_rotvec([0.0, 0.0, yaw]).as_matrix()
    return np.asarray(center, dtype=np.float64) + ((idx - (res - 1) / 2.0) * size) @ rot.T


def look_at(eye, target) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera ``R``, ``t`` (mm) of a camera at ``eye`` looking at ``target``, image y down."""
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ eye


def ring(n=6, radius=4500.0, height=2200.0, size=(200, 120), f=120.0) -> list[df.Camera]:
    """n pinhole cameras on a circle, all looking at (0, 0, 900) mm."""
    cams = []
    for k in range(n):
        a = 2 * math.pi * k / n + 0.3
        R, t = look_at(np.array([radius * math.cos(a), radius * math.sin(a), height]), [0.0, 0.0, 900.0])
        K = [[f, 0.0, (size[0] - 1) / 2], [0.0, f, (size[1] - 1) / 2], [0.0, 0.0, 1.0]]
        cams.append(df.Camera(K, R, t, image_size=size, name=f"c{k}"))
    return cams


def sphere_mattes(cams, spheres) -> list[np.ndarray]:
    """uint8 mattes (0/255): a pixel is foreground iff its viewing ray passes within a sphere."""
    out = []
    for c in cams:
        w, h = c.image_size
        u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        rays = np.stack([(u - c.K[0, 2]) / c.K[0, 0], (v - c.K[1, 2]) / c.K[1, 1], np.ones_like(u)], axis=-1) @ c.R
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        eye = -c.R.T @ c.t
        m = np.zeros((h, w), dtype=bool)
        for p, r in spheres:
            d = np.asarray(p, dtype=float) - eye
            dist = np.linalg.norm(d)
            m |= rays @ (d / dist) >= math.sqrt(1 - (r / dist) ** 2)
        out.append(m.astype(np.uint8) * 255)
    return out


def flood_components(mask: np.ndarray) -> tuple[np.ndarray, list[int]]:
    """26-connected labels of a 3-D bool mask by breadth-first search (labels in scan order, from 1)
    and the size of each label (index 0 unused)."""
    lab = np.zeros(mask.shape, dtype=np.int64)
    sizes = [0]
    steps = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1) if (a, b, c) != (0, 0, 0)]
    for start in map(tuple, np.argwhere(mask)):
        if lab[start]:
            continue
        n = len(sizes)
        lab[start] = n
        queue, count = collections.deque([start]), 0
        while queue:
            p = queue.popleft()
            count += 1
            for s in steps:
                q = (p[0] + s[0], p[1] + s[1], p[2] + s[2])
                if all(0 <= q[i] < mask.shape[i] for i in range(3)) and mask[q] and not lab[q]:
                    lab[q] = n
                    queue.append(q)
        sizes.append(count)
    return lab, sizes


def ref_hull(cams, mattes, center, res, size, *, min_views=3, tol=1, floor=0.0):
    """The documented hull rule on an axis-aligned grid: (res, res, res) occupied voxels, their
    centres (res^3, 3) mm. Occupied iff n_seen >= min_views and n_fg >= max(n_seen - tol,
    min(n_seen, min_views)), centre z >= floor."""
    X = ref_grid_centres(center, 0.0, res, size)
    seen = np.zeros(len(X), dtype=np.int64)
    fg = np.zeros(len(X), dtype=np.int64)
    for c, m in zip(cams, mattes):
        px, ok = ref_pixels(ref_project(c.K, c.R, c.t, c.dist_model, c.dist, X), c.width, c.height)
        seen += ok
        fg[ok] += m[px[ok, 1], px[ok, 0]] >= 128
    occ = (seen >= min_views) & (fg >= np.maximum(seen - float(tol), np.minimum(seen, min_views)))
    if floor is not None:
        occ &= X[:, 2] >= floor
    return occ.reshape((res,) * 3), X


def ref_hull_centre(cams, mattes, center, res, size, **kw) -> tuple[np.ndarray | None, int]:
    """Centroid (mm) of the largest 26-connected component of :func:`ref_hull` and its size."""
    occ, X = ref_hull(cams, mattes, center, res, size, **kw)
    lab, sizes = flood_components(occ)
    if len(sizes) == 1:
        return None, 0
    keep = (lab == int(np.argmax(sizes))).reshape(-1)
    return X[keep].mean(axis=0), int(keep.sum())


def ref_segment_distance(a, d, X, length=None) -> np.ndarray:
    """Distance of points X (N, 3) from the half-line ``a + t d, t >= 0`` (or ``0 <= t <= length``)."""
    d = np.asarray(d, dtype=np.float64) / np.linalg.norm(d)
    w = X - a
    t = np.clip(w @ d, 0.0, np.inf if length is None else length)
    return np.linalg.norm(w - t[:, None] * d, axis=-1)


def wxyz(r: Rotation) -> np.ndarray:
    """scipy rotation(s) as w-first quaternions."""
    q = r.as_quat()
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def random_camera(rng, model, size=(160, 120)):
    """A camera 3-4 m from the origin looking at it, with a small skew and random distortion."""
    eye = rng.normal(0.0, 1.0, 3)
    eye *= rng.uniform(3000.0, 4000.0) / np.linalg.norm(eye)
    R, t = look_at(eye, rng.normal(0.0, 50.0, 3))
    w, h = size
    K = [[rng.uniform(0.8, 1.2) * w, rng.normal(0.0, 2.0), w / 2 + rng.normal()], [0.0, w, h / 2 + rng.normal()]]
    K.append([0.0, 0.0, 1.0])
    dist = () if model == "none" else tuple(rng.normal(0.0, 0.05, 5))
    return df.Camera(K, R, t, dist, model, size)


# ------------------------------------------------------------------------------------------------
# Camera projection and pixel rounding
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("model", MODELS)
def test_projection_matches_the_documented_formulas(model):
    rng = np.random.default_rng(MODELS.index(model))
    for _ in range(10):
        cam = random_camera(rng, model)
        X = np.concatenate([rng.normal(0.0, 800.0, (500, 3)), cam.center + rng.normal(0.0, 500.0, (20, 3))])
        ref = ref_project(cam.K, cam.R, cam.t, model, cam.dist, X)
        uv = cam.project(X)
        assert np.array_equal(np.isnan(uv), np.isnan(ref))  # behind the camera exactly where z_cam <= 0
        ok = np.isfinite(ref).all(axis=-1)
        ok[500:] = False  # near the camera plane the values are huge: only their NaN pattern counts
        np.testing.assert_allclose(uv[ok], ref[ok], rtol=1e-12, atol=1e-6)
        px, vis = cam.pixels(X)
        rpx, rvis = ref_pixels(ref, cam.width, cam.height)
        keep = ~near_pixel_edge(ref)
        assert np.array_equal(vis[keep], rvis[keep])
        assert np.array_equal(px[keep & rvis], rpx[keep & rvis])
        assert not px[~vis].any()  # 0 where not visible


def test_opencv_coefficient_order_and_radial_specialisation():
    """(k1, k2, p1, p2, k3) for opencv, (k1, k2, k3, p1, p2) for h36m: the same lens in both orders
    projects identically when the tangential terms vanish, and a lone k1 (TotalCapture) too."""
    K, R, t = [[1000.0, 0.0, 500.0], [0.0, 1000.0, 400.0], [0.0, 0.0, 1.0]], np.eye(3), [0.0, 0.0, 2000.0]
    X = np.array([[300.0, -200.0, 0.0], [-700.0, 500.0, 100.0]])
    x, y = X[:, 0] / (X[:, 2] + 2000.0), X[:, 1] / (X[:, 2] + 2000.0)
    r2 = x * x + y * y
    radial = 1 - 0.2 * r2 + 0.05 * r2**2 + 0.01 * r2**3
    want = np.stack([1000.0 * x * radial + 500.0, 1000.0 * y * radial + 400.0], axis=-1)
    a = df.Camera(K, R, t, (-0.2, 0.05, 0.0, 0.0, 0.01), "opencv").project(X)
    b = df.Camera(K, R, t, (-0.2, 0.05, 0.01, 0.0, 0.0), "h36m").project(X)
    np.testing.assert_allclose(a, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b, want, rtol=0, atol=1e-9)
    lone = 1 - 0.2 * r2
    np.testing.assert_allclose(
        df.Camera(K, R, t, (-0.2,), "opencv").project(X),
        np.stack([1000.0 * x * lone + 500.0, 1000.0 * y * lone + 400.0], axis=-1),
        rtol=0,
        atol=1e-9,
    )


def test_pixel_centres_are_integers_and_rounding_is_floor_u_plus_half():
    """Pixel (0, 0) is centred on u = v = 0: u in [-0.5, 0.5) is column 0, u = W - 0.5 is outside."""
    W, H = 64, 48
    K = [[128.0, 0.0, 10.0], [0.0, 128.0, 20.0], [0.0, 0.0, 1.0]]
    cam = df.Camera(K, np.eye(3), [0.0, 0.0, 1024.0], (), "none", (W, H))

    def at(u, v):  # a world point projecting to (u, v): x = (u - cx) z / f, every step exact in binary
        return [(u - 10.0) * 8.0, (v - 20.0) * 8.0, 0.0]

    pts = [
        at(0.0, 0.0),
        at(-0.5, 0.25),
        at(-0.5 - 2**-20, 0.0),
        at(0.4375, -0.5),
        at(W - 0.5, 1.0),
        at(W - 0.5 - 2**-20, H - 0.5 - 2**-20),
    ]
    np.testing.assert_array_equal(cam.project(pts)[:3], [[0.0, 0.0], [-0.5, 0.25], [-0.5 - 2**-20, 0.0]])
    px, vis = cam.pixels(pts)
    assert vis.tolist() == [True, True, False, True, False, True]
    assert px.tolist() == [[0, 0], [0, 0], [0, 0], [0, 0], [0, 0], [W - 1, H - 1]]
    # the voxeliser rounds the same way: one voxel per point, a matte with a single foreground pixel
    for (u, v), lit in (((3.0, 5.0), True), ((2.5, 4.5), True), ((3.5, 5.0), False), ((2.5 - 2**-20, 5.0), False)):
        m = np.zeros((H, W), np.uint8)
        m[5, 3] = 255
        grid = df.VoxelGrid(tuple(at(u, v)), 0.0, 1, 1.0)
        assert df.multi_channel_volume([m], [cam], grid)[0, 0, 0, 0] == lit, (u, v)


def test_uint8_threshold_half_is_128():
    cam = df.Camera(
        [[10.0, 0.0, 0.0], [0.0, 10.0, 0.0], [0.0, 0.0, 1.0]], np.eye(3), [0.0, 0.0, 100.0], (), "none", (1, 1)
    )
    grid = df.VoxelGrid((0.0, 0.0, 0.0), 0.0, 1, 1.0)
    vals = [int(df.multi_channel_volume([np.full((1, 1), v, np.uint8)], [cam], grid)[0, 0, 0, 0]) for v in (127, 128)]
    assert vals == [0, 1]


def test_pixels_of_a_point_just_in_front_of_the_camera_plane():
    """z_cam = 1e-300 puts u near 1e303: outside the image, with no int64 overflow on the way."""
    cam = df.Camera([[1000.0, 0.0, 960.0], [0.0, 1000.0, 540.0], [0.0, 0.0, 1.0]], np.eye(3), np.zeros(3))
    pts = [[1.0, 0.0, 1e-300], [0.0, -1.0, 1e-300], [1e300, 1e300, 1e-10], [0.0, 0.0, 1000.0]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the int64 cast of 1e303 used to warn "invalid value encountered in cast"
        px, vis = cam.pixels(pts)
    assert vis.tolist() == [False, False, False, True]
    assert px.tolist() == [[0, 0], [0, 0], [0, 0], [960, 540]]


def _h36m_raw(folder):
    """Per (subject, camera id): the raw cameras.h5 fields, read with h5py (no deepfuse)."""
    import h5py

    out = {}
    with h5py.File(folder / "cameras.h5", "r") as f:
        for key in f:
            if not key.startswith("subject"):
                continue
            for ck in f[key]:
                g = f[key][ck]
                name = "".join(chr(int(v)) for v in np.asarray(g["Name"]).reshape(-1))
                out[int(key[7:]), name] = {n: np.asarray(g[n][()], dtype=np.float64).reshape(-1) for n in "RTfckp"}
                out[int(key[7:]), name]["R"] = np.asarray(g["R"][()], dtype=np.float64)
    return out


def _project_point_radial(raw, P):
    """Human3.6M's own projection (``project_point_radial`` of the Human3.6M code package, as in
    Martinez et al.'s cameras.py): R stored transposed, T the camera centre."""
    X = raw["R"].T @ (P.T - raw["T"][:, None])
    XX = X[:2] / X[2]
    r2 = XX[0] ** 2 + XX[1] ** 2
    k, p = raw["k"], raw["p"]
    radial = 1 + k[0] * r2 + k[1] * r2**2 + k[2] * r2**3
    tan = p[0] * XX[1] + p[1] * XX[0]
    XXX = XX * (radial + tan) + np.outer([p[1], p[0]], r2)
    return (raw["f"][:, None] * XXX + raw["c"][:, None]).T


def test_real_h36m_cameras_project_like_the_h36m_code_package():
    folder = h36m_calibration_dir()
    if not (folder / "cameras.h5").is_file() or not (folder / "camera-parameters.json").is_file():
        pytest.skip("real Human3.6M calibration not found")
    raw = _h36m_raw(folder)
    doc = json.loads((folder / "camera-parameters.json").read_text())
    rng = np.random.default_rng(7)
    for fname in ("camera-parameters.json", "cameras.h5"):
        cams = h36m.load_cameras(folder / fname)
        assert sorted(cams) == [1, 5, 6, 7, 8, 9, 11]
        for s, by_id in cams.items():
            for cid, cam in by_id.items():
                r = raw[s, cid]
                # points 0.5-1.5 m around the capture-volume centre, 1 m up: in front of every camera
                P = np.array([0.0, 0.0, 1000.0]) + rng.uniform(-1000.0, 1000.0, (40, 3)) * [1, 1, 0.5]
                P = np.concatenate([P, (r["T"] + 4000.0 * r["R"][:, 2])[None]])  # on the optical axis
                want = _project_point_radial(r, P)
                np.testing.assert_allclose(cam.project(P), want, rtol=0, atol=1e-8)
                px, vis = cam.pixels(P)
                W, H = (1000, 1002) if cid in ("54138969", "60457274") else (1000, 1000)
                assert cam.image_size == (W, H)
                rpx, rvis = ref_pixels(want, W, H)
                assert vis[-1] and rvis.sum() >= 30  # the test sees most points
                assert np.array_equal(vis, rvis) and np.array_equal(px[vis], rpx[vis])
                # the json's own numbers ([k1, k2, p1, p2, k3], R, t) through the documented opencv
                # field order -> the same lens as the h5 file's k and p
                j = doc["intrinsics"][cid]
                k1, k2, p1, p2, k3 = j["distortion"]
                np.testing.assert_allclose([k1, k2, k3, p1, p2], [*r["k"], *r["p"]], rtol=0, atol=1e-15)
                e = doc["extrinsics"][f"S{s}"][cid]
                ref_json = ref_project(
                    j["calibration_matrix"], e["R"], np.reshape(e["t"], 3), "h36m", (k1, k2, k3, p1, p2), P
                )
                np.testing.assert_allclose(ref_json, want, rtol=0, atol=1e-6)


@pytest.mark.parametrize("model", MODELS + ("radial",))
def test_multi_channel_volume_matches_a_numpy_voxeliser(model):
    """Every voxel of culled and plain volumes against the formula (random yaw, skew, distortion,
    mattes with uniform blocks and noise); voxels within 1e-7 px of a pixel edge are skipped."""
    rng = np.random.default_rng(11 + len(model))
    for _ in range(3):
        cams, mattes = [], []
        for _ in range(3):
            if model == "radial":  # one radial coefficient, p1 = p2 = 0: the kernels' radial-only path
                c = random_camera(rng, "none", (int(rng.integers(60, 160)), int(rng.integers(60, 160))))
                c = df.Camera(c.K, c.R, c.t, (rng.normal(0.0, 0.1),), "opencv", c.image_size)
            else:
                c = random_camera(rng, model, (int(rng.integers(60, 160)), int(rng.integers(60, 160))))
            w, h = c.image_size
            m = np.zeros((h, w), np.uint8)
            y0, x0 = rng.integers(0, h // 2), rng.integers(0, w // 2)
            m[y0 : y0 + h // 2, x0 : x0 + w // 2] = 255
            noise = rng.random((h, w)) < 0.05
            m[noise] = rng.integers(0, 256, int(noise.sum()))
            cams.append(c)
            mattes.append(m)
        grid = df.VoxelGrid(tuple(rng.normal(0.0, 100.0, 3)), rng.uniform(-4.0, 4.0), 18, 70.0)
        X = ref_grid_centres(grid.center, grid.yaw, 18, 70.0)
        for method in ("culled", "plain"):
            vol = df.multi_channel_volume(mattes, cams, grid, method=method)
            for k, (c, m) in enumerate(zip(cams, mattes)):
                uv = ref_project(c.K, c.R, c.t, c.dist_model, c.dist, X)
                px, ok = ref_pixels(uv, c.width, c.height)
                want = np.zeros(len(X), np.uint8)
                want[ok] = m[px[ok, 1], px[ok, 0]] >= 128
                keep = ~near_pixel_edge(uv)
                assert np.array_equal(vol[k].reshape(-1)[keep], want[keep]), (method, k)
                assert 0 < want.sum() < want.size  # the case is not trivial


# ------------------------------------------------------------------------------------------------
# The voxel grid and the grid-local frame
# ------------------------------------------------------------------------------------------------
@given(
    res=st.integers(1, 9),
    size=st.floats(1.0, 100.0),
    yaw=st.floats(-10.0, 10.0),
    center=st.tuples(*[st.floats(-3000.0, 3000.0)] * 3),
)
def test_voxel_centres_yaw_and_index_round_trip(res, size, yaw, center):
    g = df.VoxelGrid(center, yaw, res, size)
    want = ref_grid_centres(center, yaw, res, size).reshape(res, res, res, 3)
    np.testing.assert_allclose(g.centers(), want, rtol=0, atol=1e-9)
    assert g.yaw == pytest.approx(math.remainder(yaw, 2 * math.pi), abs=1e-12) and abs(g.yaw) <= math.pi
    # +yaw turns the grid's i axis from +x towards +y (counter-clockwise seen from +z)
    np.testing.assert_allclose(
        g.to_world([1.0, 0.0, 0.0]) - g.to_world([0.0, 0.0, 0.0]),
        size * np.array([math.cos(yaw), math.sin(yaw), 0.0]),
        atol=1e-9,
    )
    np.testing.assert_allclose(
        g.to_world([0.0, 1.0, 0.0]) - g.to_world([0.0, 0.0, 0.0]),
        size * np.array([-math.sin(yaw), math.cos(yaw), 0.0]),
        atol=1e-9,
    )
    p = np.array(center) + np.array([[123.0, -456.0, 789.0], [-1.5, 2.25, -3.0]])
    rot = Rotation.from_rotvec([0.0, 0.0, yaw]).as_matrix()
    np.testing.assert_allclose(g.to_index(p), (p - center) @ rot / size + (res - 1) / 2.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(g.to_world(g.to_index(p)), p, rtol=0, atol=1e-9)
    np.testing.assert_allclose(g.to_index(want[res // 2, 0, res - 1]), [res // 2, 0, res - 1], atol=1e-9)


@pytest.mark.parametrize("res,factor", [(64, 2), (12, 3), (8, 4), (5, 1)])
def test_downsample_keeps_centre_and_yaw_and_averages_the_fine_centres(res, factor):
    g = df.VoxelGrid((100.0, -50.0, 900.0), 0.7, res, 35.0)
    h = g.downsample(factor)
    assert (h.resolution, h.voxel_size, h.center, h.yaw) == (res // factor, 35.0 * factor, g.center, g.yaw)
    n = res // factor
    fine = ref_grid_centres(g.center, g.yaw, res, 35.0).reshape(n, factor, n, factor, n, factor, 3)
    np.testing.assert_allclose(h.centers(), fine.mean(axis=(1, 3, 5)), rtol=0, atol=1e-9)
    if (res, factor) == (64, 2):  # the heatmap grid of the default input: 32^3 x 70 mm
        assert (h.resolution, h.voxel_size, h.side) == (32, 70.0, 2240.0)


def test_world_to_local_and_back_against_scipy_batched():
    rng = np.random.default_rng(3)
    p, c, yaw = rng.normal(0.0, 1000.0, (5, 7, 3)), rng.normal(0.0, 300.0, (5, 3)), rng.uniform(-7.0, 7.0, 5)
    want = np.stack([(p[n] - c[n]) @ Rotation.from_rotvec([0.0, 0.0, yaw[n]]).as_matrix() for n in range(5)])
    loc = G.world_to_local(p, c, yaw)
    np.testing.assert_allclose(loc, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(G.local_to_world(loc, c, yaw), p, rtol=0, atol=1e-9)
    # the grid-local frame is the grid's own index formula with centre 0 and yaw 0
    g = df.VoxelGrid(tuple(c[0]), float(yaw[0]), 64, 35.0)
    idx = np.array([[0.0, 31.5, 63.0], [10.0, 20.0, 30.0]])
    np.testing.assert_allclose(G.world_to_local(g.to_world(idx), c[0], yaw[0]), (idx - 31.5) * 35.0, atol=1e-9)
    np.testing.assert_allclose(G.local_to_index(G.index_to_local(idx, 64, 35.0), 64, 35.0), idx, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        g.to_grid_frame(p[0]), (p[0]) @ Rotation.from_rotvec([0, 0, g.yaw]).as_matrix(), atol=1e-9
    )


# ------------------------------------------------------------------------------------------------
# IMU bone orientations and bone directions
# ------------------------------------------------------------------------------------------------
def test_bone_orientation_is_q_ref_q_imu_conj_q_bone_calib():
    n = 6
    r_imu = Rotation.random(n * 13, random_state=1)
    r_ref, r_cal = Rotation.random(13, random_state=2), Rotation.random(13, random_state=3)
    q = df.imu.bone_orientation(wxyz(r_imu).reshape(n, 13, 4), wxyz(r_ref), wxyz(r_cal))
    assert q.shape == (n, 13, 4)
    want = Rotation.concatenate([r_ref] * n) * r_imu * Rotation.concatenate([r_cal] * n).inv()
    got = Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]])
    np.testing.assert_allclose(got.as_matrix(), want.as_matrix(), rtol=0, atol=1e-12)
    # as matrices: R_ref R_imu R_calib^T, and the other orders differ
    m = r_ref.as_matrix()[None] @ r_imu.as_matrix().reshape(n, 13, 3, 3) @ np.swapaxes(r_cal.as_matrix(), -1, -2)[None]
    np.testing.assert_allclose(got.as_matrix().reshape(n, 13, 3, 3), m, rtol=0, atol=1e-12)
    other = r_imu[:13] * r_ref * r_cal.inv()
    assert np.abs(got.as_matrix()[:13] - other.as_matrix()).max() > 0.1
    # a sensor worn with offset q_bone_calib, read through q_ref, gives back the bone: the chain that
    # TotalCapture's calibration defines (q_imu = conj(q_ref) q_bone q_bone_calib)
    r_bone = Rotation.random(13, random_state=4)
    q_imu = wxyz(r_ref.inv() * r_bone * r_cal)
    back = Rotation.from_quat(df.imu.bone_orientation(q_imu, wxyz(r_ref), wxyz(r_cal))[:, [1, 2, 3, 0]])
    np.testing.assert_allclose(back.as_matrix(), r_bone.as_matrix(), rtol=0, atol=1e-12)


def test_bone_directions_local_against_scipy():
    n = 5
    r_b = Rotation.random(n * 13, random_state=5)
    yaw = np.random.default_rng(5).uniform(-4.0, 4.0, n)
    got = G.bone_directions_local(wxyz(r_b).reshape(n, 13, 4), yaw)
    world = np.einsum("nbij,bj->nbi", r_b.as_matrix().reshape(n, 13, 3, 3), S.IMU_BONE_DIRECTION)
    want = np.stack([world[i] @ Rotation.from_rotvec([0.0, 0.0, yaw[i]]).as_matrix() for i in range(n)])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(got, axis=-1), 1.0, atol=1e-12)
    # a world direction and a world point turn into the grid-local frame alike
    g = df.VoxelGrid((10.0, 20.0, 30.0), float(yaw[0]), 8, 10.0)
    np.testing.assert_allclose(got[0], g.to_grid_frame(world[0]), rtol=0, atol=1e-12)


def test_bone_direction_table_follows_the_vicon_bone_frames():
    """x = subject's right, y = back, z = down: legs +z, right arm +x, left arm -x, feet forward
    (-y), head / sternum / pelvis up (-z); rays start at the documented joints."""
    o = dict(zip(S.IMU_NAMES, S.IMU_BONE_DIRECTION.tolist()))
    for name in ("Head", "Sternum", "Pelvis"):
        assert o[name] == [0, 0, -1]
    for side, sign in (("L", -1), ("R", 1)):
        assert o[f"{side}_UpArm"] == o[f"{side}_LowArm"] == [sign, 0, 0]
        assert o[f"{side}_UpLeg"] == o[f"{side}_LowLeg"] == [0, 0, 1]
        assert o[f"{side}_Foot"] == [0, -1, 0]
    start = [S.TC_JOINTS[i] for i in S.IMU_BONE_START]
    end = [S.TC_JOINTS[i] if i >= 0 else None for i in S.IMU_BONE_END]
    assert start == ["Head", "Spine3", "Hips", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm",
                     "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg", "LeftFoot", "RightFoot"]  # fmt: skip
    assert end == [None, "Neck", "Spine", "LeftForeArm", "RightForeArm", "LeftHand", "RightHand",
                   "LeftLeg", "RightLeg", "LeftFoot", "RightFoot", None, None]  # fmt: skip
    assert [S.TC_JOINTS[i] for i in S.IMU_JOINT] == start


# ------------------------------------------------------------------------------------------------
# Hull centring
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cams():
    return ring()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_coarse_hull_centre_matches_the_documented_procedure(cams, seed):
    """Two spheres of different sizes (the larger one is kept), matte noise in one camera, a hole in
    another: the coarse centre and voxel count equal a numpy carving + flood fill + centroid."""
    rng = np.random.default_rng(seed)
    a = np.array([*rng.uniform(-600.0, 600.0, 2), rng.uniform(500.0, 1300.0)])
    turn = rng.uniform(0.0, 2 * math.pi)
    b = a + [1700.0 * math.cos(turn), 1700.0 * math.sin(turn), rng.uniform(-300.0, 300.0)]
    spheres = [(tuple(a), 450.0), (tuple(b), 250.0)]
    mattes = sphere_mattes(cams, spheres)
    mattes[0][rng.random(mattes[0].shape) < 0.03] = 255
    mattes[1][40:60, 90:110] = 0
    area = CaptureArea((0.0, 0.0, 900.0), 36, 130.0)
    r = HullCenterer(cams, area, refine=False, matte_step=1)(mattes)
    want, n = ref_hull_centre(cams, mattes, area.center, 36, 130.0)
    assert r.ok and r.source == "hull" and r.num_voxels == n > 0
    np.testing.assert_allclose(r.center, want, rtol=0, atol=1e-9)
    assert np.linalg.norm(want - a) < 200.0  # the larger sphere (its hull), not the pair's middle


def test_refined_centre_matches_the_procedure_on_the_fine_grid(cams):
    mattes = sphere_mattes(cams, [((300.0, -200.0, 1000.0), 400.0)])
    area = CaptureArea((0.0, 0.0, 900.0), 30, 160.0)
    r = HullCenterer(cams, area, matte_step=1, refine_iterations=1)(mattes)
    coarse, _ = ref_hull_centre(cams, mattes, area.center, 30, 160.0)
    fine, n = ref_hull_centre(cams, mattes, coarse, 32, 70.0)
    assert r.source == "hull_refined" and r.num_voxels == n
    np.testing.assert_allclose(r.center, fine, rtol=0, atol=1e-9)


def test_largest_component_is_26_connected_and_ties_take_the_first():
    m = np.zeros((6, 6, 6), bool)
    m[0, 0, 0] = m[1, 1, 1] = m[2, 2, 2] = True  # a diagonal chain: corners touch -> one component
    m[4:6, 4:6, 0] = True  # four voxels, face-connected: the largest
    assert _largest_component(m).sum() == 4 and _largest_component(m)[4:6, 4:6, 0].all()
    m[3, 3, 3] = True  # the chain grows to 4 voxels: a tie, the first in scan order wins
    lab, sizes = flood_components(m)
    assert sizes[1:] == [4, 4]
    np.testing.assert_array_equal(_largest_component(m), lab == 1)
    assert _largest_component(m)[0, 0, 0] and not _largest_component(m)[5, 5, 0]


def test_floor_and_area_edges(cams):
    """Voxels below z = 0 never count; a sphere cut by the capture area's edge gives a coarse
    centroid pulled inside, which the refinement (a new grid around it) moves back."""
    area = CaptureArea((0.0, 0.0, 900.0), 36, 130.0)  # x in [-2340, 2340] mm
    low = sphere_mattes(cams, [((0.0, 0.0, 150.0), 300.0)])
    occ, X = ref_hull(cams, low, area.center, 36, 130.0)
    hull = HullCenterer(cams, area, matte_step=1).hull(low)
    np.testing.assert_array_equal(hull, occ)
    assert hull.any() and X[hull.reshape(-1), 2].min() >= 0.0
    assert ref_hull(cams, low, area.center, 36, 130.0, floor=None)[0].sum() > hull.sum()  # the floor cut some
    edge = (2300.0, 0.0, 1000.0)
    mattes = sphere_mattes(cams, [(edge, 300.0)])
    coarse = HullCenterer(cams, area, refine=False, matte_step=1)(mattes)
    want, _ = ref_hull_centre(cams, mattes, area.center, 36, 130.0)
    np.testing.assert_allclose(coarse.center, want, atol=1e-9)
    assert coarse.center[0] < edge[0] - 40.0  # truncated at the area's last voxel centre, 2275 mm
    refined = HullCenterer(cams, area, matte_step=1)(mattes)
    assert refined.source == "hull_refined" and abs(refined.center[0] - edge[0]) < 20.0


def test_huge_min_views_and_miss_tolerance_act_as_the_camera_count(cams):
    """A tolerance of at least K (every camera may miss) and min_views above K (nothing occupied)
    are valid settings; they used to overflow the int16 counts (OverflowError) at the first call."""
    mattes = sphere_mattes(cams, [((0.0, 0.0, 1000.0), 350.0)])
    area = CaptureArea((0.0, 0.0, 900.0), 24, 200.0)
    for big in (len(cams), 40_000, 2**70):
        hc = HullCenterer(cams, area, refine=False, matte_step=1, miss_tolerance=big)
        want, n = ref_hull_centre(cams, mattes, area.center, 24, 200.0, tol=big)
        r = hc(mattes)
        assert r.num_voxels == n > 0
        np.testing.assert_allclose(r.center, want, atol=1e-9)
    r = HullCenterer(cams, area, matte_step=1, min_views=40_000)(mattes, previous=(1.0, 2.0, 3.0))
    assert not r.ok and r.source == "fallback_previous" and r.center.tolist() == [1.0, 2.0, 3.0]


# ------------------------------------------------------------------------------------------------
# Bone cylinders
# ------------------------------------------------------------------------------------------------
def test_bone_cylinders_against_numpy_distances():
    """Rust (world grid, any yaw) and torch (grid-local) volumes: 1 iff the distance from the voxel
    centre to the half-line (or capsule segment) is <= r; voxels within 1e-6 mm of r are skipped."""
    rng = np.random.default_rng(9)
    for trial in range(12):
        res, size, yaw = int(rng.integers(4, 16)), rng.uniform(10.0, 80.0), rng.uniform(-4.0, 4.0)
        g = df.VoxelGrid(tuple(rng.normal(0.0, 100.0, 3)), yaw, res, size)
        a = np.asarray(g.center) + rng.normal(0.0, res * size / 4, (3, 3))
        d = rng.normal(size=(3, 3))
        radius = rng.uniform(size / 2, 3 * size)
        length = None if trial % 2 else rng.uniform(0.0, res * size)
        vol = df.bone_cylinders(a, d, g, radius, length)
        tv = bone_volumes(
            torch.from_numpy(G.world_to_local(a, g.center, g.yaw)),
            torch.from_numpy(g.to_grid_frame(d)),
            res,
            size,
            radius,
            length,
        ).numpy()
        X = ref_grid_centres(g.center, g.yaw, res, size)
        for b in range(3):
            dist = ref_segment_distance(a[b], d[b], X, length)
            keep = np.abs(dist - radius) > 1e-6
            want = dist <= radius
            assert np.array_equal(vol[b].reshape(-1).astype(bool)[keep], want[keep])
            assert np.array_equal((tv[b].reshape(-1) > 0.5)[keep], want[keep])


def test_bone_cylinder_boundary_and_caps_by_hand():
    """Unit voxels on a 9^3 grid, ray from the centre voxel along +x (a direction of length 2)."""
    g = df.VoxelGrid((0.0, 0.0, 0.0), 0.0, 9, 1.0)
    ray = df.bone_cylinders([[0.0, 0.0, 0.0]], [[2.0, 0.0, 0.0]], g, 1.0)[0]
    assert ray[8, 5, 4] == 1  # distance exactly r: inside
    assert ray[8, 5, 5] == 0  # sqrt(2)
    assert ray[3, 4, 4] == 1 and ray[2, 4, 4] == 0  # round cap: 1 behind the start is in, 2 is not
    assert ray[3, 5, 4] == 0  # sqrt(2) from the start, behind it
    assert ray.sum() == 5 * 5 + 1  # 5 in-line voxels x (centre + 4 neighbours at distance 1) + the cap
    cap = df.bone_cylinders([[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], g, 1.0, max_length=2.0)[0]
    assert cap[6, 5, 4] == 1 and cap[7, 4, 4] == 1  # beside the end, and 1 beyond it
    assert cap[7, 5, 4] == 0 and cap[8, 4, 4] == 0  # sqrt(2) and 2 from the end
    assert cap.sum() == 3 * 5 + 2  # t in [0, 2] x 5, plus both round caps
    line = df.bone_cylinders([[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]], g, 0.0)[0]
    assert np.argwhere(line).tolist() == [[i, 4, 4] for i in range(4, 9)]
    torch_cap = bone_volumes(
        torch.zeros(1, 3, dtype=torch.float64), torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64), 9, 1.0, 1.0, 2.0
    )
    np.testing.assert_array_equal(torch_cap[0].numpy().astype(np.uint8), cap)
