"""Grid centring: hand-made sphere mattes (known centroid), fallbacks, gt/previous modes, and the
hull against ground truth on the synthetic generator's data."""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

import deepfuse as df
from deepfuse.centering import (
    CaptureArea,
    CenterTracker,
    HullCenterer,
    capture_area_center,
    grid_center,
    grid_centers,
    gt_center,
)
from deepfuse.errors import ArgumentError


def ring_cameras(
    n: int = 8, radius: float = 4500.0, height: float = 2500.0, target=(0.0, 0.0, 900.0), size=(240, 136), f=135.0
):
    """n pinhole cameras on a circle looking at ``target`` (world z up, mm)."""
    cams = []
    w, h = size
    for k in range(n):
        a = 2 * math.pi * k / n + 0.1
        c = np.array([radius * math.cos(a), radius * math.sin(a), height])
        z = np.asarray(target) - c
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        R = np.stack([x, y, z])
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
        cams.append(df.Camera(K, R, -R @ c, image_size=size, name=f"cam{k + 1}"))
    return cams


def render_spheres(cams, spheres) -> np.ndarray:
    """(K, H, W) uint8 mattes (0/255) of spheres [(centre (3,), radius mm)]: a pixel is
    foreground iff its viewing ray passes within the sphere (exact for pinhole cameras)."""
    out = []
    for c in cams:
        w, h = c.image_size
        u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        rays = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(c.K).T @ c.R  # world directions
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        m = np.zeros((h, w), dtype=bool)
        for p, r in spheres:
            d = np.asarray(p, dtype=float) - c.center
            dist = np.linalg.norm(d)
            m |= rays @ (d / dist) >= math.sqrt(max(0.0, 1 - (r / dist) ** 2))
        out.append(m.astype(np.uint8) * 255)
    return np.stack(out)


@pytest.fixture(scope="module")
def cams():
    return ring_cameras()


def test_capture_area_center_is_where_the_cameras_look(cams):
    c = capture_area_center(cams)
    np.testing.assert_allclose(c, [0.0, 0.0, 900.0], atol=1e-6)
    area = CaptureArea.from_cameras(cams)
    assert area.resolution == 48
    # side = 1.6 x median horizontal distance (4.5 m) = 7.2 m
    assert area.voxel_size * 48 == pytest.approx(7200.0)
    assert CaptureArea.from_cameras(cams, 64, side=5120.0).voxel_size == pytest.approx(80.0)


@pytest.mark.parametrize("root", [-1, 21, 100])
def test_gt_center_root_must_be_a_joint_index(root):
    """A root outside 0..J-1 is refused, a negative one included (numpy would take it from the
    end and centre on the wrong joint)."""
    joints = np.arange(2 * 21 * 3, dtype=float).reshape(2, 21, 3)
    with pytest.raises(ArgumentError, match=f"root: joint index {root} out of range for 21 joints"):
        gt_center(joints, "root", root)
    np.testing.assert_array_equal(gt_center(joints, "root", 20), joints[:, 20])


@pytest.mark.parametrize("statistic", ["bbox", "centroid"])
def test_coarse_centre_statistics_against_numpy(cams, statistic):
    """Without refinement or the component step, the centre is the statistic of the coarse hull's
    voxel indices, mapped to the world: "centroid" the mean index, "bbox" the middle of the 2nd
    and 98th percentiles per axis (a robust bounding box: a small ghost blob far away moves the
    centre less than the full bounding box would). Checked against numpy on the same hull."""
    mattes = render_spheres(cams, [((300.0, -200.0, 1000.0), 450.0), ((-1900.0, 1600.0, 400.0), 120.0)])
    hc = HullCenterer(cams, refine=False, largest_component=False, statistic=statistic, matte_step=1)
    idx = np.nonzero(hc.hull(mattes))
    if statistic == "bbox":
        want = np.array([0.5 * (np.percentile(a, 2.0) + np.percentile(a, 98.0)) for a in idx])
        full_box = np.array([0.5 * (a.min() + a.max()) for a in idx])
        assert np.abs(want - full_box).max() > 0.5  # the ghost blob matters for this case
    else:
        want = np.array([a.mean() for a in idx])
    np.testing.assert_allclose(hc(mattes).center, hc.area.grid.to_world(want), atol=1e-9)


def test_capture_area_side_uses_the_median_distance():
    """Three cameras 3 m from the target and one 9 m away: the median distance is 3 m (side
    1.6 x 3 m = 4.8 m), where a mean (4.5 m) would give 7.2 m."""
    ring = ring_cameras(4, radius=3000.0)
    far = ring_cameras(4, radius=9000.0)[3]
    cams4 = ring[:3] + [far]
    np.testing.assert_allclose(capture_area_center(cams4), [0.0, 0.0, 900.0], atol=1e-6)
    assert CaptureArea.from_cameras(cams4, 48).voxel_size * 48 == pytest.approx(4800.0)
    # the 2.5 m floor of the side
    assert CaptureArea.from_cameras(ring_cameras(4, radius=1000.0), 50).voxel_size == pytest.approx(50.0)


def test_capture_area_center_of_one_camera_is_in_front_of_it():
    """With a single optical axis (no intersection) the centre is 3 m in front of the camera,
    on its axis: camera coordinates (0, 0, 3000)."""
    cam = ring_cameras(1)[0]
    c = capture_area_center([cam])
    np.testing.assert_allclose(cam.R @ c + cam.t, [0.0, 0.0, 3000.0], atol=1e-6)


@pytest.mark.parametrize("step", [2, 3, 4, 7])
def test_decimated_camera_sees_every_step_th_pixel(step):
    """Pixel (u', v') of ``matte[o::step, o::step]`` is pixel (o + step u', o + step v') of the full
    image (o = step // 2): the decimated camera projects every point there (hand formula)."""
    from deepfuse.centering import _decimated_camera

    cam = ring_cameras(1, size=(241, 137), f=150.0)[0]
    small = _decimated_camera(cam, step)
    rng = np.random.default_rng(step)
    pts = rng.normal(size=(50, 3)) * 400.0 + np.array([0.0, 0.0, 900.0])
    o = step // 2
    np.testing.assert_allclose(o + step * small.project(pts), cam.project(pts), atol=1e-9)
    assert small.image_size == (len(range(o, 241, step)), len(range(o, 137, step)))


def test_all_foreground_mattes_are_no_hull():
    """Mattes that are foreground everywhere (a camera covered, a broken matting model) carve a
    hull that fills every voxel the cameras see: that is no evidence of a person, so the centre
    falls back instead of landing in the middle of the capture area's visible part."""
    cams = ring_cameras()
    full = np.full((len(cams), cams[0].height, cams[0].width), 255, dtype=np.uint8)
    hc = HullCenterer(cams)
    r = hc(full, previous=(10.0, 20.0, 30.0))
    assert not r.ok and r.source == "fallback_previous"
    np.testing.assert_allclose(r.center, [10.0, 20.0, 30.0])


def test_a_voxel_centred_on_the_floor_is_kept():
    """``floor``: voxels whose centre lies *below* it are never occupied; a centre exactly at the
    floor height is not below it. Grid of 4 voxels of 100 mm per side centred at z = 50 mm: its
    voxel centres are at z = -100, 0, 100, 200 mm."""
    cams = ring_cameras()
    full = np.full((len(cams), cams[0].height, cams[0].width), 255, dtype=np.uint8)
    grid = df.VoxelGrid((0.0, 0.0, 50.0), 0.0, 4, 100.0)
    occ = HullCenterer(cams, floor=0.0).hull(full, grid)
    by_z = occ.any(axis=(0, 1))
    assert by_z.tolist() == [False, True, True, True]
    assert HullCenterer(cams, floor=None).hull(full, grid).any(axis=(0, 1)).all()


@pytest.mark.parametrize("centre", [(0.0, 0.0, 1000.0), (1200.0, -700.0, 800.0), (-1500.0, 900.0, 1300.0)])
def test_sphere_centroid_recovered(cams, centre):
    mattes = render_spheres(cams, [(centre, 300.0)])
    hc = HullCenterer(cams)
    r = hc(mattes)
    assert r.ok and r.source == "hull_refined" and r.num_voxels > 100
    # the visual hull of a sphere seen from a ring of cameras is symmetric about it up to the
    # voxel sampling; a 70 mm refinement grid recovers the centre to well under a voxel
    err = np.linalg.norm(r.center - centre)
    assert err < 25.0, err
    coarse = HullCenterer(cams, refine=False)(mattes)
    assert coarse.source == "hull" and np.linalg.norm(coarse.center - centre) < 60.0


def test_sphere_partly_outside_some_cameras(cams):
    # far out along +x: outside the images of some cameras (a "partial frame")
    centre = np.array([3300.0, 300.0, 900.0])
    hc = HullCenterer(cams)
    seen = [bool(c.pixels(centre[None])[1][0]) for c in cams]
    assert not all(seen) and sum(seen) >= 3
    r = hc(render_spheres(cams, [(centre, 300.0)]))
    assert r.ok
    # fewer, one-sided views elongate the hull: measured 55 mm off (2-9 mm in the middle)
    assert np.linalg.norm(r.center - centre) < 80.0


def test_hole_in_one_matte_and_ghost_blob_tolerated(cams):
    centre = np.array([400.0, 200.0, 1000.0])
    mattes = render_spheres(cams, [(centre, 300.0)])
    mattes[2] = 0  # camera 3 misses the performer entirely: tolerated (miss_tolerance=1)
    # a blob of matte noise in camera 5 only: cannot be carved, it is seen by one camera
    mattes[4, 5:20, 5:25] = 255
    r = HullCenterer(cams)(mattes)
    assert r.ok and np.linalg.norm(r.center - centre) < 40.0
    strict = HullCenterer(cams, miss_tolerance=0)(mattes)  # every seeing camera required: empty
    assert not strict.ok


def test_largest_component_drops_a_second_small_object(cams):
    big, small = np.array([0.0, 0.0, 1000.0]), np.array([1800.0, 1800.0, 300.0])
    mattes = render_spheres(cams, [(big, 300.0), (small, 120.0)])
    r = HullCenterer(cams)(mattes)
    assert np.linalg.norm(r.center - big) < 30.0
    both = HullCenterer(cams, largest_component=False, refine=False)(mattes)
    assert np.linalg.norm(both.center - big) > np.linalg.norm(r.center - big)


def test_empty_hull_falls_back_and_reports(cams):
    empty = np.zeros((len(cams), cams[0].height, cams[0].width), dtype=np.uint8)
    hc = HullCenterer(cams)
    r = hc(empty)
    assert not r.ok and r.source == "fallback_area"
    np.testing.assert_allclose(r.center, hc.area.center)
    r = hc(empty, previous=(10.0, 20.0, 30.0))
    assert not r.ok and r.source == "fallback_previous"
    np.testing.assert_allclose(r.center, [10, 20, 30])
    # in a batch, a dropout falls back to the previous frame's centre
    centre = np.array([500.0, 0.0, 900.0])
    full = render_spheres(cams, [(centre, 300.0)])
    res = hc.batch(np.stack([full, empty, empty]))
    assert [x.ok for x in res] == [True, False, False]
    np.testing.assert_allclose(res[1].center, res[0].center)
    np.testing.assert_allclose(res[2].center, res[0].center)


def test_batch_equals_single_frames_and_pickles(cams):
    cs = [np.array([x, 0.0, 1000.0]) for x in (-800.0, 0.0, 800.0)]
    frames = np.stack([render_spheres(cams, [(c, 250.0)]) for c in cs])
    hc = HullCenterer(cams)
    batch = grid_centers("hull", mattes=frames, centerer=hc)
    single = np.stack([grid_center("hull", mattes=f, centerer=hc) for f in frames])
    np.testing.assert_array_equal(batch, single)
    hc2 = pickle.loads(pickle.dumps(hc))
    np.testing.assert_array_equal(hc2(frames[0]).center, single[0])
    # the one-call API without a centerer builds one from the cameras
    np.testing.assert_allclose(grid_center("hull", mattes=frames[1], cameras=cams), single[1])


def test_gt_and_previous_modes():
    rng = np.random.default_rng(0)
    joints = rng.normal(size=(5, 21, 3)) * 300 + [0, 0, 1000]
    np.testing.assert_array_equal(grid_center("gt", joints=joints[0]), joints[0, 0])
    bb = 0.5 * (joints[0].min(0) + joints[0].max(0))
    np.testing.assert_allclose(grid_center("gt-bbox", joints=joints[0]), bb)
    np.testing.assert_array_equal(grid_centers("gt", joints=joints), joints[:, 0])
    np.testing.assert_array_equal(gt_center(joints, "bbox"), 0.5 * (joints.min(1) + joints.max(1)))
    # previous: frame t uses the estimate of frame t-1
    est = joints + 5.0
    cs, info = grid_centers("previous", estimates=est, previous=(1.0, 2.0, 3.0), return_info=True)
    np.testing.assert_array_equal(cs[0], [1, 2, 3])
    np.testing.assert_array_equal(cs[1:], est[:-1, 0])
    assert {r.source for r in info} == {"previous"}
    np.testing.assert_array_equal(grid_center("previous", previous=est[2]), est[2, 0])
    with pytest.raises(ArgumentError, match="joints"):
        grid_center("gt")
    with pytest.raises(ArgumentError, match="mode"):
        grid_center("median", joints=joints[0])
    with pytest.raises(ArgumentError, match="previous"):
        grid_centers("previous", estimates=est)


def test_tracker_uses_previous_estimate_then_reseeds(cams):
    centre = np.array([300.0, -200.0, 950.0])
    mattes = render_spheres(cams, [(centre, 300.0)])
    tr = CenterTracker(HullCenterer(cams), reseed_every=2)
    c0 = tr.center(mattes)
    assert tr.last.source == "hull_refined"
    tr.update(np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(tr.center(mattes), [1, 2, 3])
    assert tr.last.source == "previous"
    tr.update(np.array([1.0, 2.0, 3.0]))
    tr.center(mattes)
    tr.update(np.array([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(tr.center(mattes), c0)  # re-seeded from the hull after 2 frames
    assert tr.last.source == "hull_refined"


# --- against ground truth on the synthetic generator's data --------------------------------------
@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    from deepfuse import synth  # the project's own module: a broken import must fail, not skip

    root = tmp_path_factory.mktemp("synth_centering")
    synth.generate(
        root, subjects=(1, 4), sequences=["walking2", "acting3"], frames=10, render_scale=0.25, progress=False, seed=3
    )
    return root


def test_hull_close_to_ground_truth_on_synthetic_data(synth_root):
    from deepfuse.data.totalcapture import TotalCapture

    ds = TotalCapture(synth_root)
    hc = HullCenterer(ds.cameras)
    dists = []
    for s, q in ds.sequences():
        seq = ds.open(s, q)
        res = hc.batch(list(seq.iter_mattes()))
        assert all(r.ok for r in res)
        c = np.stack([r.center for r in res])
        dists.append(np.linalg.norm(c - seq.joints[:, 0], axis=1))
    d = np.concatenate(dists)
    # Measured (seed 3, 480x270 mattes): mean 47 mm, max 117 mm; the hull centroid sits above
    # the Hips joint, at the body's centre of volume. A 2.24 m grid keeps the whole body inside with either centre.
    print(f"hull vs gt root over {d.size} frames: mean {d.mean():.1f} mm, max {d.max():.1f} mm")
    assert d.mean() < 150.0 and d.max() < 250.0
