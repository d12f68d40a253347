"""Tests of deepfuse.render (skeleton videos): the joint dot's size and centre, the
prediction drawn over the ground truth, the 3D view's orientation, the crop's margin, the panels'
nearest-pixel resampling and a matte stream longer than the joints."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import render
from deepfuse.errors import ShapeError
from deepfuse.geometry import Camera
from deepfuse.synth.studio import make_cameras


def _cameras(scale=0.1):
    return [c.scaled(scale) for c in make_cameras(0, 4)]  # 192 x 108, looking at the stage centre


def _painted(img, color):
    return np.all(img == np.array(color, np.uint8), axis=-1)


def test_joint_dot_is_a_7_pixel_square_centred_on_the_projection():
    """A joint is drawn as the (2 * 3 + 1)-pixel square around its nearest pixel (half-side 3:
    the line half-width 1 plus 2), symmetric about the projected point."""
    cams = _cameras()
    joint = np.array([[0.0, 0.0, 900.0]])
    r = render.SkeletonRenderer(cams, (0,), parents=(-1,), panel_height=108, crop=False, show_3d=False)
    img = r.frame(None, joint)[r.top :]
    ys, xs = np.nonzero(_painted(img, render.PRED_COLOR))
    u, v = np.floor(cams[0].project(joint[0]) + 0.5).astype(int)
    assert 3 <= u < 192 - 3 and 3 <= v < 108 - 3
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (u - 3, u + 3, v - 3, v + 3)
    assert len(xs) == 49


def test_prediction_is_drawn_over_the_ground_truth():
    """Where the prediction and the ground truth overlap, the prediction's colour shows (the
    ground truth is drawn first, module docstring), in the camera panels and the 3D view."""
    cams = _cameras()
    pose = np.array([0.0, 0.0, 900.0]) + np.random.default_rng(0).uniform(-300, 300, (21, 3))
    r = render.SkeletonRenderer(cams, (0,), panel_height=108, crop=False, scene=pose[None], with_gt=True)
    img = r.frame(None, pose, pose)[r.top :]
    assert _painted(img, render.PRED_COLOR).sum() > 200
    assert not _painted(img, render.GT_COLOR).any()


def test_3d_view_shows_up_as_up():
    """The 3D panel's virtual camera looks from above and in front with the world's +z up: a point
    above another is drawn higher in the panel (smaller row), at about the same column."""
    cams = _cameras()
    scene = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1800.0]])
    r = render.SkeletonRenderer(cams, (0,), panel_height=100, scene=scene[None])
    (u0, v0), (u1, v1) = r.view.project(scene)
    assert v1 < v0 - 20
    assert abs(u1 - u0) < 0.25 * (v0 - v1)


def test_crop_keeps_a_quarter_margin_around_the_scene():
    """crop: the box around the scene's projection is 1.5 times its extent (a 25 % margin on each
    side, SkeletonRenderer docstring): a standing person 1.8 m tall, filling more than the minimum
    box, spans two thirds of the panel's height."""
    cams = [c.scaled(0.25) for c in make_cameras(0, 4)]  # 480 x 270
    z = np.linspace(0.0, 1800.0, 10)
    scene = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    r = render.SkeletonRenderer(cams, (0,), panel_height=120, scene=scene, show_3d=False)
    uv = r.panel_cameras[0].project(scene)
    full = cams[0].project(scene)
    assert 1.5 * np.ptp(full[:, 1]) > 270 / 4  # the 1.5 x extent, not the minimum box, sets the size
    assert np.ptp(uv[:, 1]) / r.panel_cameras[0].height == pytest.approx(1 / 1.5, abs=0.02)


def test_panels_sample_the_nearest_matte_pixel():
    """Camera panels resample the matte by nearest pixel (consistent with Camera.scaled): at a
    third of the size, panel row i shows matte row 3 i + 1 (the middle of its three rows)."""
    cam = Camera([[50.0, 0.0, 23.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]], np.eye(3), [0.0, 0.0, 3000.0],
                 image_size=(48, 48), name="c")  # fmt: skip
    matte = np.zeros((48, 48), np.uint8)
    matte[1::3, :] = 255  # rows 1, 4, 7, ...
    r = render.SkeletonRenderer([cam], (0,), panel_height=16, crop=False, show_3d=False)
    assert r.panel_cameras[0].height == 16 and r.panel_cameras[0].width == 16
    panel = r._matte_panel(0, [matte])
    assert np.all(panel == 40 + 150)  # every panel pixel shows a white matte row (grey 190)


def test_more_matte_frames_than_joints_is_a_shape_error(tmp_path):
    """render_sequence: a matte stream longer than joints_pred is a ShapeError naming
    mattes_per_frame, and no video is left."""
    cams = _cameras()
    pose = np.zeros((2, 21, 3)) + [0.0, 0.0, 900.0]
    with pytest.raises(ShapeError, match="mattes_per_frame"):
        render.render_sequence(tmp_path / "a.mp4", [None] * 3, cams, pose, panel_height=108, crop=False)
    assert list(tmp_path.iterdir()) == []
