"""deepfuse.render crops and resampling at the image's edges: a scene near a corner gets a crop
shifted inside the image (flush with its edges, so the panel's outer rows and columns show the
matte's outer rows and columns, never pixels past them), a tall scene's crop is no narrower than
3:5, and a panel whose width rounds up (17.5 -> 18 px) samples the matte's last column for its
last one; columns are sampled at the nearest pixel and matte levels map linearly to grey.
Plain pinhole camera: R = I, the world origin 10 m in front, f = 1000 px."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import render
from deepfuse.geometry import Camera

W, H = 800, 300
CX, CY = 399.5, 149.5


def _camera(w=W, h=H, cx=CX, cy=CY):
    return Camera([[1000.0, 0.0, cx], [0.0, 1000.0, cy], [0.0, 0.0, 1.0]], np.eye(3), [0.0, 0.0, 10000.0],
                  image_size=(w, h), name="c")  # fmt: skip


def _point_at(u, v):
    """The world point (on the plane z = 0) that projects to pixel (u, v)."""
    return np.array([(u - CX) * 10.0, (v - CY) * 10.0, 0.0])


@pytest.mark.parametrize("corner", ["top left", "bottom right"])
def test_a_crop_near_a_corner_is_flush_with_the_image(corner):
    u, v = (5.0, 5.0) if corner == "top left" else (W - 5.0, H - 5.0)
    scene = _point_at(u, v)[None, None]
    # a minimum-size crop (H / 6 x H / 4 = 50 x 75 px), drawn 1:1 in a 75-row panel
    r = render.SkeletonRenderer([_camera()], (0,), parents=(-1,), panel_height=75, scene=scene, show_3d=False)
    pw, ph = r.panel_cameras[0].width, r.panel_cameras[0].height
    assert (pw, ph) == (50, 75)
    matte = np.zeros((H, W), np.uint8)
    edge_col, edge_row = (0, 0) if corner == "top left" else (W - 1, H - 1)
    matte[:, edge_col] = 255
    matte[edge_row, :] = 255
    panel = r._matte_panel(0, [matte])[..., 0]
    pc, pr = (0, 0) if corner == "top left" else (pw - 1, ph - 1)
    assert np.all(panel[:, pc] == 190) and np.all(panel[pr, :] == 190)  # white matte: 40 + 150
    # and the panel camera agrees: its image is the crop at the image's corner
    x0, y0 = (0, 0) if corner == "top left" else (W - pw, H - ph)
    np.testing.assert_allclose(r.panel_cameras[0].project(_point_at(u, v)), [u - x0, v - y0], atol=1e-6)


def test_a_tall_scene_gets_a_crop_no_narrower_than_three_to_five():
    """A vertical segment from row 50 to row 250: 1.5 x 200 = 300 rows, so 180 columns (3:5), not
    the 50-column minimum."""
    scene = np.stack([_point_at(400.0, 50.0), _point_at(400.0, 250.0)])[None]
    r = render.SkeletonRenderer([_camera()], (0,), parents=(-1, 0), panel_height=150, scene=scene, show_3d=False)
    assert (r.panel_cameras[0].width, r.panel_cameras[0].height) == (90, 150)


def test_a_rounded_up_panel_width_samples_the_last_matte_column():
    """A 35 x 32 image in a 16-row panel: width 17.5 rounds to 18; the last panel column shows
    matte column 34 (nearest pixel), not a column past the image."""
    cam = _camera(35, 32, 17.0, 15.5)
    r = render.SkeletonRenderer([cam], (0,), parents=(-1,), panel_height=16, crop=False, show_3d=False)
    assert r.panel_cameras[0].width == 18
    matte = np.zeros((32, 35), np.uint8)
    matte[:, 34] = 255
    panel = r._matte_panel(0, [matte])[..., 0]
    assert np.all(panel[:, 17] == 190) and np.all(panel[:, :17] == 40)


def test_panel_columns_sample_the_nearest_matte_column_and_grey_is_linear():
    """At a third of the size, panel column i shows matte column 3 i + 1 (the middle of its three
    columns); matte levels 0, 128, 255 are drawn as greys 40 + 150 * level // 255 = 40, 115, 190."""
    cam = Camera([[50.0, 0.0, 23.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]], np.eye(3), [0.0, 0.0, 3000.0],
                 image_size=(48, 48), name="c")  # fmt: skip
    r = render.SkeletonRenderer([cam], (0,), parents=(-1,), panel_height=16, crop=False, show_3d=False)
    matte = np.zeros((48, 48), np.uint8)
    matte[:, 1::3] = 255  # columns 1, 4, 7, ...
    assert np.all(r._matte_panel(0, [matte]) == 190)
    levels = np.zeros((48, 48), np.uint8)
    levels[:, 24:] = 128
    levels[24:, :] = 255
    panel = r._matte_panel(0, [levels])[..., 0]
    assert (panel[0, 0], panel[0, 15], panel[15, 0]) == (40, 115, 190)
