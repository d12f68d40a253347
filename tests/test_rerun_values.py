"""Tests of deepfuse.rerun_log: the grid box's orientation quaternion, a
probabilistic hull's 0.5 threshold and the frame-number check of record_rerun. Recordings are read
back with rerun's chunk reader (tests/test_rerun.py's ``_read``)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import deepfuse as df
from deepfuse import rerun_log
from deepfuse.errors import ShapeError
from deepfuse.synth.studio import make_cameras
from test_rerun import _by_frame, _read


def test_grid_box_is_rotated_by_the_grid_yaw_about_z(tmp_path):
    """The grid's box carries the grid's yaw as an x-y-z-w quaternion about +z:
    (0, 0, sin(yaw / 2), cos(yaw / 2)), for a yaw of 0.8 rad."""
    cams = [c.scaled(0.1) for c in make_cameras(0, 2)]
    yaw = 0.8
    grid = df.VoxelGrid((0.0, 0.0, 1000.0), yaw, 4, 250.0)
    path = rerun_log.record_rerun(tmp_path / "g.rrd", cams, grids=[grid], hull=np.ones((1, 4, 4, 4), np.float32))
    rec = _read(path)
    q = np.array(_by_frame(rec["/world/grid"], "Boxes3D:quaternions")[0][0])
    np.testing.assert_allclose(q, [0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)], atol=1e-6)
    # each hull voxel box turns with the grid too
    qh = np.array(_by_frame(rec["/world/hull"], "Boxes3D:quaternions")[0])
    np.testing.assert_allclose(qh, np.tile(q, (64, 1)), atol=1e-6)


def test_probabilistic_hull_voxels_at_one_half_are_drawn(tmp_path):
    """log_frame's hull may be probabilistic: voxels of probability >= 0.5 are drawn (0.5
    included), those below are not."""
    cams = [c.scaled(0.1) for c in make_cameras(0, 2)]
    grid = df.VoxelGrid((0.0, 0.0, 1000.0), 0.0, 4, 250.0)
    hull = np.zeros((4, 4, 4), np.float32)
    hull[0, 0, 0] = 0.5
    hull[1, 2, 3] = 0.9
    hull[3, 3, 3] = 0.49
    path = rerun_log.record_rerun(tmp_path / "h.rrd", cams, grids=[grid], hull=hull[None])
    centers = np.array(_by_frame(_read(path)["/world/hull"], "Boxes3D:centers")[0])
    want = np.stack([grid.centers()[0, 0, 0], grid.centers()[1, 2, 3]])  # (R, R, R, 3) centres
    np.testing.assert_allclose(centers, want, atol=1e-3)


def test_frame_numbers_must_match_the_series_length(tmp_path):
    """record_rerun: ``frames`` must hold one frame number per item of the series (N); another
    count is a ShapeError naming frames, and no recording is left."""
    cams = make_cameras(0, 2)
    j = np.zeros((3, 21, 3))
    with pytest.raises(ShapeError, match="frames"):
        rerun_log.record_rerun(tmp_path / "a.rrd", cams, frames=[5, 6], stage2=j)
    with pytest.raises(ShapeError, match="frames"):
        rerun_log.record_rerun(tmp_path / "a.rrd", cams, frames=[5, 6, 7, 8], stage2=j)
    assert list(tmp_path.iterdir()) == []
