"""The culled volume kernels (the default) against the plain ones, bit for bit.

The plain kernels project every voxel and are themselves checked against the numpy reference
(tests/test_volumes.py, and once more here); the culled kernels decide whole blocks of voxels
from uniform matte regions, so the cases that matter are the ones where a bound could be wrong:
strong distortion, grids behind or around a camera, grids partly outside an image, and mattes
whose structure is finer than a block (noise, 1-pixel lines, near-threshold values).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.ndimage import maximum_filter

import deepfuse as df
from deepfuse.errors import ArgumentError
from deepfuse.synth import body, motion, render, studio
from reference import grid_centers, h36m_calibration_dir, look_at, mcv

H36M = h36m_calibration_dir()
MODELS = ("none", "opencv", "h36m")


def make_camera(rng, model, strength, size=None, position=None, target=None):
    """A camera looking at ``target`` with random intrinsics; distortion coefficients of typical
    size times ``strength`` (10 gives strongly folding lenses)."""
    w, h = size or (int(rng.integers(24, 160)), int(rng.integers(20, 120)))
    if position is None:
        ang = rng.uniform(0, 2 * np.pi)
        d = rng.uniform(1500, 5000)
        position = np.array([d * np.cos(ang), d * np.sin(ang), rng.uniform(200, 3000)])
    if target is None:
        target = rng.normal(0, 300, 3) + [0, 0, 1000]
    R, t = look_at(position, target)
    f = rng.uniform(0.4, 1.6) * w
    K = [
        [f, rng.uniform(-2, 2), (w - 1) / 2 + rng.normal(0, 5)],
        [0, f * rng.uniform(0.9, 1.1), (h - 1) / 2],
        [0, 0, 1],
    ]
    dist = () if model == "none" else tuple(strength * rng.normal(0, [0.1, 0.02, 0.002, 0.002, 0.002]))
    return df.Camera(K, R, t, dist=dist, dist_model=model, image_size=(w, h))


def make_matte(rng, kind, w, h):
    """(h, w) uint8 matte of one of the structures the culling must get right."""
    yy, xx = np.mgrid[0:h, 0:w]
    if kind == "background":
        return np.zeros((h, w), np.uint8)
    if kind == "foreground":
        return np.full((h, w), 255, np.uint8)
    if kind == "noise":
        return (rng.random((h, w)) < rng.uniform(0.01, 0.99)).astype(np.uint8) * 255
    if kind == "lines":  # 1-pixel rows and columns of foreground
        m = np.zeros((h, w), np.uint8)
        m[rng.integers(0, h, 3), :] = 255
        m[:, rng.integers(0, w, 3)] = 255
        m[rng.integers(0, h), rng.integers(0, w)] = 255
        return m
    if kind == "threshold":  # values 127 / 128 either side of the default threshold
        m = np.where(((xx - w / 2) ** 2 + (yy - h / 2) ** 2) < (min(w, h) / 3) ** 2, 128, 127)
        m[rng.random((h, w)) < 0.02] = 127
        return m.astype(np.uint8)
    # "blobs": ellipses with holes, like a background subtractor's silhouette
    m = np.zeros((h, w), bool)
    for _ in range(3):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        rx, ry = rng.uniform(0.05, 0.5) * w, rng.uniform(0.05, 0.5) * h
        m |= ((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 < 1
    m &= rng.random((h, w)) > 0.01
    return m.astype(np.uint8) * 255


def assert_same(cams, mattes, grid, threshold=0.5):
    """Culled == plain for the MCV (bit for bit) and for the probabilistic hull (bitwise floats)."""
    plain = df.multi_channel_volume(mattes, cams, grid, threshold, method="plain")
    culled = df.multi_channel_volume(mattes, cams, grid, threshold)
    assert plain.dtype == culled.dtype == np.uint8
    np.testing.assert_array_equal(culled, plain)
    probs = [np.asarray(m, np.float32) / np.float32(255) for m in mattes]
    pp = df.probabilistic_visual_hull(probs, cams, grid, method="plain")
    pc = df.probabilistic_visual_hull(probs, cams, grid, method="culled")
    np.testing.assert_array_equal(pc.view(np.uint32), pp.view(np.uint32))
    return plain


scenes = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 2**32 - 1),
        "models": st.lists(st.sampled_from(MODELS), min_size=1, max_size=3),
        "strength": st.sampled_from([0.0, 1.0, 3.0, 10.0]),
        "kind": st.sampled_from(["background", "foreground", "noise", "lines", "threshold", "blobs"]),
        "resolution": st.sampled_from([1, 5, 8, 17, 24]),
        "voxel": st.floats(5.0, 150.0),
        "placement": st.sampled_from(["centre", "around_camera", "off_image", "far"]),
        "threshold": st.sampled_from([0.5, 0.01, 1.0]),
    }
)


@given(scenes)
def test_culled_equals_plain_on_random_scenes(s):
    rng = np.random.default_rng(s["seed"])
    cams = [make_camera(rng, m, s["strength"]) for m in s["models"]]
    centre = rng.normal(0, 300, 3) + [0, 0, 1000]
    if s["placement"] == "around_camera":  # the camera sits inside the grid: part of it is behind
        centre = cams[0].center + rng.normal(0, 0.3 * s["voxel"], 3)
    elif s["placement"] == "off_image":  # beside the view: partly or wholly outside the image
        centre = centre + cams[0].R[0] * rng.uniform(500, 3000)
    elif s["placement"] == "far":  # small in the image: blocks cover few pixels
        centre = centre - cams[0].R[2] * 20000
    grid = df.VoxelGrid(center=centre, yaw=rng.uniform(-3, 3), resolution=s["resolution"], voxel_size=s["voxel"])
    mattes = [make_matte(rng, s["kind"], c.width, c.height) for c in cams]
    assert_same(cams, mattes, grid, s["threshold"])


def test_default_kernel_matches_numpy_reference():
    """The default (culled) kernel against the independent numpy reference, distortion included."""
    rng = np.random.default_rng(5)
    cams = [make_camera(rng, m, 1.0, size=(160, 120)) for m in MODELS]
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.3, resolution=24, voxel_size=40.0)
    mattes = [make_matte(rng, "blobs", 160, 120) for _ in cams]
    vol = df.multi_channel_volume(mattes, cams, grid)
    centers = grid_centers(grid.center, grid.yaw, grid.resolution, grid.voxel_size)
    ref, amb = mcv([m >= 128 for m in mattes], cams, centers)
    assert not ((vol != ref) & ~amb).any()
    assert amb.mean() < 0.01 and 0.01 < ref.mean() < 0.9


def test_fractional_probabilities_are_exact():
    """Probabilities strictly between 0 and 1 are multiplied in camera order, as in the plain kernel."""
    rng = np.random.default_rng(9)
    cams = [make_camera(rng, m, 1.0, size=(90, 70)) for m in MODELS]
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.0, resolution=16, voxel_size=60.0)
    probs = []
    for c in cams:
        p = (make_matte(rng, "blobs", c.width, c.height) > 0).astype(np.float32)
        sel = rng.random(p.shape) < 0.3
        p[sel] *= rng.uniform(0.1, 0.9, sel.sum()).astype(np.float32)
        probs.append(p)
    plain = df.probabilistic_visual_hull(probs, cams, grid, method="plain")
    culled = df.probabilistic_visual_hull(probs, cams, grid)
    np.testing.assert_array_equal(culled.view(np.uint32), plain.view(np.uint32))
    assert ((plain > 0) & (plain < 1)).any() and (plain == 0).any()


def h36m_cameras(subject):
    """The 4 real Human3.6M cameras of ``subject`` (distortion model "h36m")."""
    calib = json.loads((H36M / "camera-parameters.json").read_text())
    sizes = {"54138969": (1000, 1002), "60457274": (1000, 1002), "55011271": (1000, 1000), "58860488": (1000, 1000)}
    cams = []
    for cid, (w, h) in sizes.items():
        intr = calib["intrinsics"][cid]
        ext = calib["extrinsics"][subject][cid]
        k1, k2, p1, p2, k3 = np.ravel(intr["distortion"])
        cams.append(
            df.Camera(
                intr["calibration_matrix"], ext["R"], np.ravel(ext["t"]), (k1, k2, k3, p1, p2), "h36m", (w, h), cid
            )
        )
    return cams


def person_matte(rng, cam, centre):
    """The silhouette of a point-cloud body standing at ``centre``, with a few holes."""
    pts = centre + rng.normal(0, [150, 150, 450], (400, 3))
    px, vis = cam.pixels(pts)
    m = np.zeros((cam.height, cam.width), np.uint8)
    m[px[vis, 1], px[vis, 0]] = 255
    m = maximum_filter(m, size=(41, 25))
    m[rng.random(m.shape) < 0.002] = 0
    return m


@pytest.mark.skipif(not (H36M / "camera-parameters.json").is_file(), reason="real H36M calibration not found")
@settings(max_examples=12)  # megapixel mattes: each example costs ~0.3 s
@given(
    seed=st.integers(0, 2**32 - 1),
    subject=st.sampled_from(["S1", "S5", "S9", "S11"]),
    kind=st.sampled_from(["blobs", "noise", "lines", "person"]),
)
def test_culled_equals_plain_on_real_h36m_cameras(seed, subject, kind):
    rng = np.random.default_rng(seed)
    cams = h36m_cameras(subject)
    centre = np.array([rng.uniform(-1500, 1500), rng.uniform(-1500, 1500), rng.uniform(500, 1500)])
    grid = df.VoxelGrid(center=centre, yaw=rng.uniform(-3, 3), resolution=16, voxel_size=rng.uniform(30, 200))
    if kind == "person":
        mattes = [person_matte(rng, c, centre) for c in cams]
    else:
        mattes = [make_matte(rng, kind, c.width, c.height) for c in cams]
    assert_same(cams, mattes, grid)


def test_culled_equals_plain_on_synthetic_studio_people():
    """Rendered person silhouettes (ragged edges, holes, false-positive blobs) at 480x270, in a
    grid around the person, through the studio cameras with and without a radial coefficient."""
    rng = np.random.default_rng(3)
    cams = [c.scaled(0.25) for c in studio.make_cameras(0, 4)]
    subject = body.make_subjects(0, [1])[1]
    mot = motion.generate_motion(subject, "walking1", 30, rng)
    frames = [0, 29]
    a, b, r = body.capsules(subject, mot.positions[frames], mot.rotations[frames])
    mattes = render.MatteRenderer(cams, rng, render_scale=0.25).render(a, b, r)
    distorted = [
        df.Camera(c.K, c.R, c.t, dist=(-0.02,), dist_model="opencv", image_size=c.image_size, name=c.name) for c in cams
    ]
    for f in range(len(frames)):
        grid = df.VoxelGrid(center=mot.positions[frames[f], 0], yaw=0.5 * f, resolution=32, voxel_size=70.0)
        for cs in (cams, distorted):
            vol = assert_same(cs, list(mattes[f]), grid)
            assert 0.005 < vol.mean() < 0.5  # the person is in the grid
        grids = [grid, grid.with_yaw(1.0)]
        batch = [list(mattes[f])] * 2
        np.testing.assert_array_equal(
            df.multi_channel_volume_batch(batch, cams, grids),
            df.multi_channel_volume_batch(batch, cams, grids, method="plain"),
        )


def test_unknown_method_is_an_error():
    cam = make_camera(np.random.default_rng(0), "none", 0.0, size=(8, 6))
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.0, resolution=2, voxel_size=10.0)
    m = np.zeros((6, 8), np.uint8)
    with pytest.raises(ArgumentError, match="method"):
        df.multi_channel_volume([m], [cam], grid, method="fast")
    with pytest.raises(ArgumentError, match="method"):
        df.probabilistic_visual_hull([m], [cam], grid, method="fast")
