"""RerunRecorder refuses unusable settings and mismatched per-frame inputs with the library's own
errors (python/deepfuse/rerun_log.py): a frame rate that is not a positive finite number, a matte
scale outside (0, 1], a ``min_views`` outside 1..K, a number of mattes other than K, and only one
of ``bone_starts`` / ``bone_dirs``. The limits themselves (a rate of None, a scale of exactly 1,
``min_views`` 1 and K, a slow rate of 0.5 frames/s) are accepted. Nothing is left in the target folder after a refusal.
``close`` makes missing parent folders, returns the path, and ``frames`` counts logged frames.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepfuse import rerun_log
from deepfuse.errors import ArgumentError, ShapeError
from deepfuse.synth.studio import make_cameras
from test_rerun import _read


def _cams(k: int = 2):
    return [c.scaled(0.05) for c in make_cameras(0, k)]  # 96 x 54


@pytest.mark.parametrize("fps", [0.0, -25.0, math.nan, math.inf])
def test_a_frame_rate_that_is_not_positive_and_finite_is_refused(tmp_path, fps):
    with pytest.raises(ArgumentError, match="fps"):
        rerun_log.RerunRecorder(tmp_path / "x.rrd", _cams(), fps=fps)
    assert list(tmp_path.iterdir()) == []


def test_a_slow_frame_rate_is_accepted_and_times_frames_by_it(tmp_path):
    path = rerun_log.record_rerun(tmp_path / "slow.rrd", _cams(), frames=[0, 3], fps=0.5, gt=np.zeros((2, 21, 3)))
    times = sorted(t.total_seconds() for t in _read(path)["/world/skeleton/gt"]["time"])
    np.testing.assert_allclose(times, [0.0, 6.0])  # frame / fps


@pytest.mark.parametrize("scale", [0.0, -0.5, 1.5])
def test_a_matte_scale_outside_zero_to_one_is_refused(tmp_path, scale):
    with pytest.raises(ArgumentError, match="matte_scale"):
        rerun_log.RerunRecorder(tmp_path / "x.rrd", _cams(), matte_scale=scale)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(("k", "min_views"), [(2, 0), (2, 3), (2, -1), (1, 2)])
def test_min_views_outside_one_to_the_camera_count_is_refused(tmp_path, k, min_views):
    with pytest.raises(ArgumentError, match="min_views"):
        rerun_log.RerunRecorder(tmp_path / "x.rrd", _cams(k), min_views=min_views)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("min_views", [1, 2])
def test_min_views_at_either_limit_and_a_full_scale_are_accepted(tmp_path, min_views):
    path = tmp_path / f"m{min_views}.rrd"
    with rerun_log.RerunRecorder(path, _cams(2), min_views=min_views, matte_scale=1.0, fps=None) as rec:
        rec.log_frame(0, gt=np.zeros((21, 3)))
    assert path.is_file() and rec.min_views == min_views


@pytest.mark.parametrize("count", [1, 3])
def test_a_matte_count_other_than_the_camera_count_is_a_shape_error(tmp_path, count):
    cams = _cams(2)
    mattes = [np.zeros((cams[0].height, cams[0].width), np.uint8)] * count
    with pytest.raises(ShapeError, match="mattes"):
        with rerun_log.RerunRecorder(tmp_path / "x.rrd", cams) as rec:
            rec.log_frame(0, mattes=mattes)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("given", ["bone_starts", "bone_dirs"])
def test_ray_starts_without_directions_or_the_reverse_is_an_argument_error(tmp_path, given):
    with pytest.raises(ArgumentError, match="bone_starts, bone_dirs"):
        with rerun_log.RerunRecorder(tmp_path / "x.rrd", _cams()) as rec:
            rec.log_frame(0, **{given: np.ones((13, 3))})
    assert list(tmp_path.iterdir()) == []


def test_close_returns_the_recording_path_and_frames_counts_the_logged_frames(tmp_path):
    path = tmp_path / "a" / "b" / "x.rrd"  # two missing parent folders are made
    rec = rerun_log.RerunRecorder(path, _cams())
    assert rec.frames == 0
    for f in (7, 8, 9):
        rec.log_frame(f, gt=np.zeros((21, 3)))
    assert rec.frames == 3
    assert rec.close() == path and path.is_file()
