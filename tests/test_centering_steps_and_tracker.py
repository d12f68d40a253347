"""deepfuse.centering, hand-computed: the automatic matte decimation step (the smaller focal
length and the farthest camera decide), the decimated camera with skew, ``min_views`` at and above
the number of cameras, an empty refine pass, the trackers' fallbacks, reset and joint roots, and
the capture area's refusal of a turned grid."""

from __future__ import annotations

import numpy as np
import pytest

import deepfuse as df
from deepfuse.centering import CaptureArea, HullCenterer


def look_at(position, target=(0.0, 0.0, 1000.0), fx=600.0, fy=600.0, skew=0.0, size=(640, 480), name="cam"):
    """A pinhole camera at ``position`` (world mm) whose optical axis passes through ``target``."""
    c = np.asarray(position, dtype=float)
    z = np.asarray(target, dtype=float) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    w, h = size
    K = np.array([[fx, skew, (w - 1) / 2], [0.0, fy, (h - 1) / 2], [0.0, 0.0, 1.0]])
    return df.Camera(K, R, -R @ c, image_size=size, name=name)


def test_auto_matte_step_is_the_hand_computed_one():
    """``matte_step="auto"``: step = int(min over cameras of min(fx, fy) * voxel / d / 3), with d
    the camera's distance to the area centre plus half the area's side. Area: 10 voxels of 100 mm
    (half side 500 mm) at (0, 0, 1000).

    * one camera 4 m away, fx 600, fy 900: 600 * 100 / 4500 = 13.3 px -> step 4 (coarse);
      600 * 70 / 4500 = 9.3 px -> 3 (refine, 70 mm voxels). fy (20 px -> 6), or no half side
      (15 px -> 5) would give another step;
    * with a second camera 8.5 m away (600 * 100 / 9000 = 6.7 px) the farthest camera decides:
      step 2 (the nearest camera would give 4)."""
    area = CaptureArea((0.0, 0.0, 1000.0), 10, 100.0)
    near = look_at((4000.0, 0.0, 1000.0), fx=600.0, fy=900.0, name="near")
    far = look_at((-8500.0, 0.0, 1000.0), fx=600.0, fy=600.0, name="far")
    assert HullCenterer([near], area, min_views=1).steps == (4, 3)
    assert HullCenterer([near, far], area, min_views=1).steps == (2, 1)
    # fy the smaller focal length: the same step (min of the two)
    near_y = look_at((4000.0, 0.0, 1000.0), fx=900.0, fy=600.0, name="near_y")
    assert HullCenterer([near_y], area, min_views=1).steps == (4, 3)


@pytest.mark.parametrize("step", [2, 3])
def test_decimated_camera_keeps_skew_and_distinct_focal_lengths(step):
    """Pixel (u', v') of ``matte[o::step, o::step]`` (o = step // 2) is pixel (o + step u',
    o + step v') of the full image, for a camera with skew and fx != fy too: the skew scales with
    1/step like fx (u = fx x + skew y + cx)."""
    from deepfuse.centering import _decimated_camera

    cam = look_at((3000.0, 2000.0, 2500.0), fx=500.0, fy=650.0, skew=40.0, size=(301, 203))
    small = _decimated_camera(cam, step)
    pts = np.random.default_rng(step).normal(size=(40, 3)) * 300.0 + np.array([0.0, 0.0, 1000.0])
    o = step // 2
    np.testing.assert_allclose(o + step * small.project(pts), cam.project(pts), atol=1e-9)


# --- visibility counts: min_views at and above the number of cameras -------------------------------
def _ring_and_sphere(n: int, centre=(200.0, -100.0, 1000.0), radius=300.0):
    from test_centering import render_spheres, ring_cameras

    cams = ring_cameras(n)
    return cams, render_spheres(cams, [(centre, radius)])


def test_min_views_equal_to_the_camera_count_carves_a_hull():
    """Three cameras, ``min_views=3``: a voxel seen by all three and foreground in at least
    max(3 - 1, min(3, 3)) = 3 of them is occupied (``n_seen >= min_views`` includes equality), so a
    sphere in the middle gives a hull and a centre near it, not a fallback."""
    cams, mattes = _ring_and_sphere(3)
    r = HullCenterer(cams, min_views=3)(mattes)
    assert r.ok and r.source == "hull_refined" and r.num_voxels > 0
    assert np.linalg.norm(r.center - np.array([200.0, -100.0, 1000.0])) < 150.0


def test_min_views_above_the_camera_count_occupies_no_voxel():
    """``min_views`` larger than the number of cameras: no voxel can be seen by that many, so every
    frame falls back (the constructor warns), even with a perfect sphere in view of all of them."""
    cams, mattes = _ring_and_sphere(3)
    r = HullCenterer(cams, min_views=4)(mattes, previous=(1.0, 2.0, 3.0))
    assert not r.ok and r.source == "fallback_previous" and r.num_voxels == 0
    np.testing.assert_array_equal(r.center, [1.0, 2.0, 3.0])


# --- the refine passes ------------------------------------------------------------------------------
def test_an_empty_refine_pass_keeps_the_coarse_centre():
    """Two equal spheres 2.4 m apart, no component step: the coarse centroid lies between them,
    in empty space. A one-voxel refine grid there is empty, so the coarse result stands (source
    ``hull``, its centre and voxel count), not a zero centre from the empty pass."""
    from test_centering import render_spheres, ring_cameras

    cams = ring_cameras(8)
    a, b = np.array([-1200.0, 0.0, 1000.0]), np.array([1200.0, 0.0, 1000.0])
    mattes = render_spheres(cams, [(a, 300.0), (b, 300.0)])
    coarse = HullCenterer(cams, largest_component=False, refine=False)(mattes)
    assert coarse.ok and abs(coarse.center[0]) < 300.0  # between the spheres
    r = HullCenterer(cams, largest_component=False, refine_resolution=1, refine_voxel_size=70.0)(mattes)
    assert r.ok and r.source == "hull"
    np.testing.assert_allclose(r.center, coarse.center)
    assert r.num_voxels == coarse.num_voxels


# --- CenterTracker ------------------------------------------------------------------------------------
def test_tracker_in_hull_mode_falls_back_to_its_previous_centre():
    """``mode="hull"``: the hull every frame, with the previous frame's centre as the fallback of an
    empty hull (a dropout keeps the last centre, not the capture-area centre)."""
    from deepfuse.centering import CenterTracker

    cams, mattes = _ring_and_sphere(8)
    empty = np.zeros_like(mattes)
    tr = CenterTracker(HullCenterer(cams), mode="hull")
    c0 = tr.center(mattes).copy()
    c1 = tr.center(empty)
    assert tr.last.source == "fallback_previous" and not tr.last.ok
    np.testing.assert_array_equal(c1, c0)


def test_tracker_reset_forgets_the_fallback_centre():
    """After :meth:`reset` there is no previous centre: an empty hull gives the capture-area centre
    (``fallback_area``), not the centre of the sequence before."""
    from deepfuse.centering import CenterTracker

    cams, mattes = _ring_and_sphere(8)
    hc = HullCenterer(cams)
    tr = CenterTracker(hc, mode="hull")
    tr.center(mattes)
    tr.reset()
    c = tr.center(np.zeros_like(mattes))
    assert tr.last.source == "fallback_area"
    np.testing.assert_array_equal(c, np.asarray(hc.area.center))


def test_tracker_takes_the_root_of_a_joint_estimate_and_forgets_a_partly_nan_root():
    """:meth:`CenterTracker.update` with (J, 3) joints keeps joint 0 (the root); a root with one
    NaN coordinate is a failed prediction: forgotten, so the next frame uses the hull again."""
    from deepfuse.centering import CenterTracker

    cams, mattes = _ring_and_sphere(8)
    tr = CenterTracker(HullCenterer(cams))
    c0 = tr.center(mattes).copy()
    joints = np.arange(21 * 3, dtype=float).reshape(21, 3) + 100.0
    tr.update(joints)
    np.testing.assert_array_equal(tr.center(mattes), joints[0])
    assert tr.last.source == "previous"
    tr.update(np.array([[np.nan, 5.0, 6.0]] + [[1.0, 2.0, 3.0]] * 20))
    np.testing.assert_allclose(tr.center(mattes), c0)
    assert tr.last.source == "hull_refined"


def test_a_turned_voxel_grid_is_refused_as_the_capture_area():
    """The capture area is axis-aligned: a :class:`~deepfuse.VoxelGrid` with a yaw is refused by
    name (its voxels would otherwise be carved as if unturned), one with yaw 0 is taken as the
    same cube (centre, resolution, voxel size)."""
    from deepfuse.errors import ArgumentError
    from test_centering import ring_cameras

    cams = ring_cameras()
    with pytest.raises(ArgumentError, match=r"^area: the capture-area grid must have yaw 0$"):
        HullCenterer(cams, df.VoxelGrid((0.0, 0.0, 900.0), 0.3, 32, 150.0))
    hc = HullCenterer(cams, df.VoxelGrid((0.0, 0.0, 900.0), 0.0, 32, 150.0))
    assert hc.area == CaptureArea((0.0, 0.0, 900.0), 32, 150.0)
