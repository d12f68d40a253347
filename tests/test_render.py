"""Skeleton videos: decode them back with PyAV and find the skeleton where the cameras project it."""

from __future__ import annotations

import av
import numpy as np
import pytest

from deepfuse import render
from deepfuse.errors import ArgumentError, ShapeError
from deepfuse.skeleton import TC_PARENTS
from deepfuse.synth.studio import make_cameras


def _cameras(scale=0.1):
    return [c.scaled(scale) for c in make_cameras(0, 4)]  # 192 x 108, looking at the stage centre


def _decode(path):
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def _blob_centre(img, color, tol=60):
    """Mean (x, y) of the pixels within ``tol`` of ``color`` (per channel)."""
    near = np.all(np.abs(img.astype(int) - np.array(color)) <= tol, axis=-1)
    ys, xs = np.nonzero(near)
    assert len(xs) > 0, f"no pixel of colour {color}"
    return np.array([xs.mean(), ys.mean()])


def test_video_frames_size_and_the_dot_at_the_projected_joint(tmp_path):
    cams = _cameras()
    n = 5
    t = np.arange(n)[:, None]
    pred = np.array([[0.0, 0.0, 900.0]]) + t * np.array([[60.0, -40.0, 20.0]])  # one joint moving
    gt = pred + np.array([[250.0, 150.0, -300.0]])
    pred, gt = pred[:, None, :], gt[:, None, :]
    mattes = [np.zeros((4, 108, 192), np.uint8) for _ in range(n)]
    out = render.render_sequence(tmp_path / "v" / "seq.mp4", mattes, cams, pred, gt, parents=(-1,),
                                 cameras_to_show=(1, 3), panel_height=108, crop=False, fps=30)  # fmt: skip
    assert [p.name for p in (tmp_path / "v").iterdir()] == ["seq.mp4"]
    frames = _decode(out)
    assert len(frames) == n
    with av.open(str(out)) as c:
        assert c.streams.video[0].average_rate == 30
    # panels: cam2 at x 0, cam4 at x 192, then the 108 x 108 3D view; a legend strip on top
    w = 192 * 2 + 108
    assert frames[0].shape == (render._HEADER + 108, w, 3)
    for f in (0, n - 1):
        img = frames[f][render._HEADER :]
        for panel, k in enumerate((1, 3)):
            x0 = 192 * panel
            sub = img[:, x0 : x0 + 192]
            for pose, col in ((pred, render.PRED_COLOR), (gt, render.GT_COLOR)):
                want = cams[k].project(pose[f, 0])  # the full camera: no panel scaling here
                got = _blob_centre(sub, col)
                assert np.abs(got - want).max() <= 1.0, (f, k, col, got, want)


def test_crop_and_scale_keep_mattes_under_the_skeleton():
    """Mattes white in a disc around each full-resolution projection; after the crop and the
    resampling to the panel, every drawn joint must sit on white matte."""
    cams = [c.scaled(0.25) for c in make_cameras(0, 3)]  # 480 x 270
    rng = np.random.default_rng(0)
    pose = np.array([0.0, 0.0, 1000.0]) + rng.uniform(-300, 300, (21, 3))
    mattes = np.zeros((3, 270, 480), np.uint8)
    yy, xx = np.mgrid[:270, :480]
    for k, cam in enumerate(cams):
        for u, v in cam.project(pose):
            mattes[k][(xx - u) ** 2 + (yy - v) ** 2 <= 12**2] = 255
    r = render.SkeletonRenderer(cams, (0, 2), panel_height=160, scene=pose[None], show_3d=False)
    assert all(c.height == 160 for c in r.panel_cameras)
    assert r.panel_cameras[0].width < 480 * 160 / 270  # cropped
    img = r.frame(mattes, pose)
    for panel in range(2):
        uv = r.panel_cameras[panel].project(pose) + np.array([r.panel_x[panel], r.top])
        px = np.floor(uv + 0.5).astype(int)
        assert np.all(img[px[:, 1], px[:, 0]] == render.PRED_COLOR)
        # just beside a joint's dot (4 px away, outside its 7 x 7 square) the matte shows white,
        # unless a bone passes there
        beside = img[px[:, 1], px[:, 0] + 4]
        white = np.all(beside == beside[:, :1], axis=1) & (beside[:, 0] >= 180)
        assert white.mean() > 0.5
    assert r.size[0] % 2 == 0 and r.size[1] % 2 == 0


def test_frame_draws_bones_between_joints():
    cams = _cameras(0.25)
    rng = np.random.default_rng(1)
    pose = np.array([0.0, 0.0, 1000.0]) + rng.uniform(-400, 400, (21, 3))
    r = render.SkeletonRenderer(cams, (0,), panel_height=270, crop=False, show_3d=False)
    img = r.frame(None, pose)[r.top :]
    uv = cams[0].project(pose)
    for j, p in enumerate(TC_PARENTS):
        if p >= 0:  # the midpoint of every bone is painted
            m = np.floor(0.5 * (uv[j] + uv[p]) + 0.5).astype(int)
            if 0 <= m[0] < 480 and 0 <= m[1] < 270:
                assert np.all(img[m[1], m[0]] == render.PRED_COLOR)
    # the background is dark grey where nothing is drawn
    assert np.all(img[0, 0] == 0)


def test_3d_view_shows_the_skeleton():
    cams = _cameras()
    pose = np.array([0.0, 0.0, 1000.0]) + np.random.default_rng(2).uniform(-300, 300, (21, 3))
    r = render.SkeletonRenderer(cams, (0,), panel_height=100, scene=pose[None])
    img = r.frame(None, pose)
    view = img[r.top : r.top + 100, r.panel_x[-1] : r.panel_x[-1] + 100]
    painted = np.all(view == render.PRED_COLOR, axis=-1)
    assert painted.sum() > 100
    uv = r.view.project(pose)
    assert np.all((uv > 0) & (uv < 100))  # the view frames the scene


def test_bad_input(tmp_path):
    cams = _cameras()
    pose = np.zeros((3, 21, 3))
    with pytest.raises(ArgumentError, match="cameras_to_show"):
        render.SkeletonRenderer(cams, (0, 0))
    with pytest.raises(ArgumentError, match="cameras_to_show"):
        render.SkeletonRenderer(cams, (0, 1, 2, 3, 4))
    with pytest.raises(ShapeError, match="joints_gt"):
        render.render_sequence(tmp_path / "a.mp4", None, cams, pose, pose[:2])
    with pytest.raises(ShapeError, match="mattes_per_frame"):
        render.render_sequence(tmp_path / "a.mp4", [None] * 2, cams, pose)
    with pytest.raises(ShapeError, match="mattes"):
        render.render_sequence(tmp_path / "a.mp4", [np.zeros((4, 10, 10), np.uint8)] * 3, cams, pose)
    with pytest.raises(ShapeError, match="joints_pred"):
        render.SkeletonRenderer(cams, (0,)).frame(None, np.zeros((20, 3)))
    assert list(tmp_path.iterdir()) == []  # no partial video left behind
