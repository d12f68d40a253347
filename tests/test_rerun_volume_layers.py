"""The volume layers of a Rerun recording (python/deepfuse/rerun_log.py), read back from the
``.rrd``: the grid's box has half sizes of half the grid's side on each axis; each MCV point is
coloured by the fraction f of the cameras that see it as (255 f, 80, 255 (1 - f)) (hand-computed
for K = 2: a voxel seen by both is (255, 80, 0), one seen by one camera (127, 80, 127); for K = 1
a seen voxel is (255, 80, 0)); an MCV
whose camera count or grid size is wrong, and a hull of the wrong size, are ShapeErrors naming the
layer, leaving no file.
"""

from __future__ import annotations

import numpy as np
import pytest

import deepfuse as df
from deepfuse import rerun_log
from deepfuse.errors import ShapeError
from deepfuse.synth.studio import make_cameras
from test_rerun import _read


def _cams(k: int = 2):
    return [c.scaled(0.05) for c in make_cameras(0, k)]


def _rgba(packed: int) -> tuple[int, int, int, int]:
    return tuple(int(packed) >> s & 0xFF for s in (24, 16, 8, 0))


def test_grid_box_half_sizes_and_mcv_colours_by_fraction_of_cameras(tmp_path):
    grid = df.VoxelGrid((0.0, 0.0, 1000.0), 0.0, 2, 300.0)  # 2^3 voxels of 300 mm: a 600 mm cube
    mcv = np.zeros((1, 2, 2, 2, 2), np.float32)
    mcv[0, :, 0, 0, 0] = 1.0  # seen by both cameras
    mcv[0, 0, 1, 1, 1] = 1.0  # seen by camera 0 only
    path = rerun_log.record_rerun(tmp_path / "v.rrd", _cams(2), grids=[grid], mcv=mcv, min_views=1)
    rec = _read(path)
    np.testing.assert_allclose(rec["/world/grid"]["Boxes3D:half_sizes"], [[[300.0, 300.0, 300.0]]])
    pts = np.array(rec["/world/mcv"]["Points3D:positions"][0])
    np.testing.assert_allclose(pts, [[-150.0, -150.0, 850.0], [150.0, 150.0, 1150.0]], atol=1e-3)
    colours = [_rgba(c) for c in rec["/world/mcv"]["Points3D:colors"][0]]
    assert colours == [(255, 80, 0, 255), (127, 80, 127, 255)]


def test_hull_voxels_are_boxes_of_the_voxel_size(tmp_path):
    grid = df.VoxelGrid((0.0, 0.0, 1000.0), 0.0, 2, 300.0)
    hull = np.zeros((1, 2, 2, 2), np.float32)
    hull[0, 0, 1, 1] = 1.0
    rec = _read(rerun_log.record_rerun(tmp_path / "h.rrd", _cams(2), grids=[grid], hull=hull))
    np.testing.assert_allclose(rec["/world/hull"]["Boxes3D:centers"][0], [[-150.0, 150.0, 1150.0]], atol=1e-3)
    np.testing.assert_allclose(rec["/world/hull"]["Boxes3D:half_sizes"][0], [[150.0, 150.0, 150.0]])


def test_with_one_camera_a_seen_voxel_has_the_full_fraction_colour(tmp_path):
    grid = df.VoxelGrid((0.0, 0.0, 1000.0), 0.0, 2, 300.0)
    mcv = np.zeros((1, 1, 2, 2, 2), np.float32)
    mcv[0, 0, 1, 0, 1] = 1.0
    path = rerun_log.record_rerun(tmp_path / "one.rrd", _cams(1), grids=[grid], mcv=mcv)  # min_views 1
    rec = _read(path)
    np.testing.assert_allclose(rec["/world/mcv"]["Points3D:positions"][0], [[150.0, -150.0, 1150.0]], atol=1e-3)
    assert [_rgba(c) for c in rec["/world/mcv"]["Points3D:colors"][0]] == [(255, 80, 0, 255)]


@pytest.mark.parametrize(
    ("layer", "shape"),
    [("mcv", (3, 2, 2, 2)), ("mcv", (2, 2, 2, 3)), ("mcv", (2, 2, 2)), ("hull", (2, 2, 3)), ("hull", (2, 2, 2, 2))],
)
def test_a_volume_of_the_wrong_shape_is_a_shape_error(tmp_path, layer, shape):
    """With 2 cameras and a 2^3 grid the MCV must be (2, 2, 2, 2) and the hull (2, 2, 2): any other
    shape is a ShapeError naming the layer, and nothing is written."""
    grid = df.VoxelGrid((0.0, 0.0, 1000.0), 0.0, 2, 300.0)
    with pytest.raises(ShapeError, match=layer):
        with rerun_log.RerunRecorder(tmp_path / "x.rrd", _cams(2)) as rec:
            rec.log_frame(0, grid=grid, **{layer: np.ones(shape, np.float32)})
    assert list(tmp_path.iterdir()) == []
