"""deepfuse.render: with ``body_box`` the camera crop also holds a standing person's extent
(0.8 x 0.8 x 2 m, centred on each frame's mean joint), with the usual 25 % margin; a scene that
projects nowhere leaves the whole image. Checked through a plain pinhole camera (R = I, the world
origin 10 m in front of it) and the public ``panel_cameras``."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from deepfuse import render
from deepfuse.geometry import Camera


def _camera():
    # 800 x 300 px, f = 1000 px: wide enough that no crop below is clipped by the image
    k = [[1000.0, 0.0, 399.5], [0.0, 1000.0, 149.5], [0.0, 0.0, 1.0]]
    return Camera(k, np.eye(3), [0.0, 0.0, 10000.0], image_size=(800, 300), name="c")


def _body_corners(mean):
    return np.array(
        [mean + [sx * 400.0, sy * 400.0, sz * 1000.0] for sx, sy, sz in itertools.product((-1, 1), repeat=3)]
    )


def _extent_in_panel(r, pts):
    """(min u, max u, min v, max v) of ``pts`` in the panel, and the panel's (width, height)."""
    cam = r.panel_cameras[0]
    lo, hi = cam.project(pts).min(axis=0), cam.project(pts).max(axis=0)
    return lo[0], hi[0], lo[1], hi[1], cam.width, cam.height


@pytest.mark.parametrize(
    "scene",
    [
        np.array([[[0.0, 0.0, 0.0], [600.0, 0.0, 0.0]]]),  # one frame, mean joint (300, 0, 0)
        np.array([[[300.0, 0.0, 0.0]]]),  # one frame of one joint
    ],
)
def test_the_crop_frames_a_standing_person_around_the_mean_joint(scene):
    mean = np.array([300.0, 0.0, 0.0])
    corners = _body_corners(mean)
    r = render.SkeletonRenderer([_camera()], (0,), parents=(-1,) * scene.shape[1], panel_height=120, scene=scene,
                                show_3d=False, body_box=True)  # fmt: skip
    u0, u1, v0, v1, w, h = _extent_in_panel(r, corners)
    # every corner of the body box is inside the panel ...
    assert 0 <= u0 and u1 <= w - 1 and 0 <= v0 and v1 <= h - 1
    # ... and the box (the largest thing in the crop) spans 1 / 1.5 of the panel each way (25 % margins)
    assert (v1 - v0) / h == pytest.approx(1 / 1.5, abs=0.02)
    assert (u1 - u0) / w == pytest.approx(1 / 1.5, abs=0.02)
    # without the body box the crop is much tighter around the joints: the box no longer fits
    tight = render.SkeletonRenderer([_camera()], (0,), parents=(-1,) * scene.shape[1], panel_height=120, scene=scene,
                                    show_3d=False)  # fmt: skip
    t0, t1, _, _, tw, _ = _extent_in_panel(tight, corners)
    assert t0 < 0 or t1 > tw


def test_each_frame_gets_its_own_body_box():
    """Two frames 2 m apart: the crop holds both frames' boxes (its left and right edges are the
    outer sides of the two boxes, with the margin)."""
    scene = np.array([[[-1000.0, 0.0, 0.0]], [[1000.0, 0.0, 0.0]]])
    r = render.SkeletonRenderer([_camera()], (0,), parents=(-1,), panel_height=120, scene=scene, show_3d=False,
                                body_box=True)  # fmt: skip
    both = np.concatenate([_body_corners(np.array([-1000.0, 0, 0])), _body_corners(np.array([1000.0, 0, 0]))])
    u0, u1, v0, v1, w, h = _extent_in_panel(r, both)
    assert 0 <= u0 and u1 <= w - 1 and 0 <= v0 and v1 <= h - 1
    assert (u1 - u0) / w == pytest.approx(1 / 1.5, abs=0.02)


def test_a_scene_that_projects_nowhere_keeps_the_whole_image():
    """crop=True with a scene of NaN points only: the panel is the whole camera image, rescaled."""
    scene = np.full((1, 2, 3), np.nan)
    r = render.SkeletonRenderer([_camera()], (0,), parents=(-1, 0), panel_height=150, scene=scene, show_3d=False)
    assert (r.panel_cameras[0].width, r.panel_cameras[0].height) == (400, 150)
    # the world origin (the image centre, 399.5, 149.5) is at the panel centre: half size
    np.testing.assert_allclose(r.panel_cameras[0].project(np.zeros(3)), [199.5, 74.5], atol=1e-9)
