"""deepfuse.render drawing: a joint projected off the image paints nothing (no wrap-around of
negative indices), a NaN joint and its bones are skipped while the rest of the skeleton is drawn,
a bone to a point near the camera plane (projecting far off the image) is left out, the 3D view
draws bones as well as joints, and a 1-px segment is unbroken (also one entering from outside). Plain pinhole camera (R = I, the
world origin 3 m in front of it, 48 x 48 px, principal point at the centre)."""

from __future__ import annotations

import numpy as np

from deepfuse import render
from deepfuse.geometry import Camera


def _camera():
    return Camera([[50.0, 0.0, 23.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]], np.eye(3), [0.0, 0.0, 3000.0],
                  image_size=(48, 48), name="c")  # fmt: skip


def _pred_mask(img):
    return np.all(img == np.array(render.PRED_COLOR, np.uint8), axis=-1)


def _panel(r, pose):
    return r.frame(None, pose)[r.top : r.top + 48, :48]


def test_a_joint_left_of_or_above_the_image_paints_nothing():
    """A joint 20 px left of the image (row inside) or 20 px above it (column inside): no pixel
    of the prediction's colour, not a stripe from the wrapped-around index."""
    r = render.SkeletonRenderer([_camera()], (0,), parents=(-1,), panel_height=48, crop=False, show_3d=False)
    # u = 50 * X / 3000 + 23.5: X = -2610 mm gives u = -20
    for joint in ([-2610.0, 0.0, 0.0], [0.0, -2610.0, 0.0]):
        assert not _pred_mask(_panel(r, np.array([joint]))).any(), joint


def test_a_nan_joint_and_its_bones_are_skipped():
    """Chain 0 - 1 - 2 with joint 2 NaN: the bone 0 - 1 is drawn (its midpoint painted), nothing
    is drawn towards joint 2, and no error is raised."""
    pose = np.array([[-600.0, 0.0, 0.0], [600.0, 0.0, 0.0], [np.nan, 0.0, 0.0]])  # u 13.5 and 33.5, row 23.5
    r = render.SkeletonRenderer([_camera()], (0,), parents=(-1, 0, 1), panel_height=48, crop=False, show_3d=False)
    m = _pred_mask(_panel(r, pose))
    assert m[24, 24]  # the middle of bone 0 - 1
    # only the 3-px-thick bone and the two 7-px dots: rows 21..27 around row 24, columns 11..37
    ys, xs = np.nonzero(m)
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (21, 27, 11, 37)


def test_a_bone_to_a_point_near_the_camera_plane_is_left_out():
    """Joint 1 is 0.1 mm in front of the camera plane, 100 mm off axis: it projects 50 000 px
    away; the bone to it is not drawn (only joint 0's dot is), rather than a streak to the edge."""
    pose = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, -2999.9]])
    r = render.SkeletonRenderer([_camera()], (0,), parents=(-1, 0), panel_height=48, crop=False, show_3d=False)
    ys, xs = np.nonzero(_pred_mask(_panel(r, pose)))
    assert (ys.min(), ys.max(), xs.min(), xs.max()) == (21, 27, 21, 27)  # the dot around (24, 24)


def test_the_3d_view_draws_the_bones():
    """The (square) 3D panel paints the midpoint of every bone, not only the joint dots."""
    pose = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1000.0], [800.0, 0.0, 1000.0], [-800.0, 300.0, 1000.0]])
    parents = (-1, 0, 1, 1)
    r = render.SkeletonRenderer([_camera()], (0,), parents=parents, panel_height=120, crop=False, scene=pose[None])
    img = r.frame(None, pose)
    view = img[r.top : r.top + 120, r.panel_x[-1] : r.panel_x[-1] + 120]
    uv = r.view.project(pose)
    for j, p in enumerate(parents):
        if p >= 0:
            mx, my = np.floor(0.5 * (uv[j] + uv[p]) + 0.5).astype(int)
            assert _pred_mask(view)[my, mx], (j, p)


def test_a_thin_segment_has_no_gaps():
    """A 1-px segment (half-width 0, as the floor grid) from (2, 5) to (30, 5) paints exactly
    columns 2..30 of row 5; a diagonal one each row 3..20 of its column once."""
    img = np.zeros((32, 40, 3), np.uint8)
    render._draw_line(img, (2.0, 5.0), (30.0, 5.0), 0, (255, 0, 0))
    ys, xs = np.nonzero(img[..., 0])
    assert set(ys.tolist()) == {5} and sorted(xs.tolist()) == list(range(2, 31))
    img[:] = 0
    render._draw_line(img, (3.0, 3.0), (20.0, 20.0), 0, (255, 0, 0))
    ys, xs = np.nonzero(img[..., 0])
    assert sorted(zip(ys.tolist(), xs.tolist())) == [(i, i) for i in range(3, 21)]


def test_a_thin_segment_entering_from_outside_has_no_gaps():
    """From 10 px left of (above) the image to column (row) 30: every column (row) 0..30 painted."""
    img = np.zeros((40, 40, 3), np.uint8)
    render._draw_line(img, (-10.0, 5.0), (30.0, 5.0), 0, (255, 0, 0))
    assert np.all(img[5, :31, 0] == 255) and not img[5, 31:, 0].any()
    img[:] = 0
    render._draw_line(img, (5.0, -10.0), (5.0, 30.0), 0, (255, 0, 0))
    assert np.all(img[:31, 5, 0] == 255) and not img[31:, 5, 0].any()
