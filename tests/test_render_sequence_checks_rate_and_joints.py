"""deepfuse.render.render_sequence input checks: a frame rate outside 1e-3..1e4 Hz, a bool or a
non-number is an ArgumentError naming ``fps``; a rate is kept as an exact fraction (60 Hz at
stride 7 is 60/7 Hz, not 8.57 rounded), the limits included; a one-frame sequence is a
one-frame video; joints_pred that is not a non-empty (N, J, 3) array is a
ShapeError naming it; no video is left behind."""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np
import pytest

from deepfuse import render
from deepfuse.errors import ArgumentError, ShapeError
from deepfuse.geometry import Camera


def _cameras():
    return [Camera([[50.0, 0.0, 23.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]], np.eye(3), [0.0, 0.0, 3000.0],
                   image_size=(48, 48), name="c")]  # fmt: skip


@pytest.mark.parametrize("fps", [0, -25.0, 5e-4, 2e4, float("nan"), float("inf"), True, "fast", None])
def test_a_bad_frame_rate_is_an_argument_error(tmp_path, fps):
    pose = np.zeros((2, 1, 3))
    with pytest.raises(ArgumentError, match="fps: "):
        render.render_sequence(tmp_path / "a.mp4", None, _cameras(), pose, parents=(-1,), cameras_to_show=(0,),
                               fps=fps, panel_height=16, show_3d=False, crop=False)  # fmt: skip
    assert list(tmp_path.iterdir()) == []


def test_the_frame_rate_is_kept_as_an_exact_fraction_and_one_frame_is_a_video(tmp_path):
    pose = np.zeros((1, 1, 3))
    out = render.render_sequence(tmp_path / "a.mp4", None, _cameras(), pose, parents=(-1,), cameras_to_show=(0,),
                                 fps=60 / 7, panel_height=16, show_3d=False, crop=False)  # fmt: skip
    with av.open(str(out)) as c:
        assert c.streams.video[0].average_rate == Fraction(60, 7)
        assert len(list(c.decode(video=0))) == 1


def test_the_limits_of_the_frame_rate_are_accepted():
    """1e-3 Hz and 1e4 Hz themselves are valid rates (the range is inclusive)."""
    assert render._video_rate(1e-3) == Fraction(1, 1000)
    assert render._video_rate(1e4) == 10000


@pytest.mark.parametrize("shape", [(2, 1, 2), (2, 1, 4), (2, 3), (0, 1, 3)])
def test_joints_pred_of_the_wrong_shape_is_a_shape_error(tmp_path, shape):
    with pytest.raises(ShapeError, match="joints_pred: "):
        render.render_sequence(tmp_path / "a.mp4", None, _cameras(), np.zeros(shape), parents=(-1,),
                               cameras_to_show=(0,), panel_height=16, show_3d=False, crop=False)  # fmt: skip
    assert list(tmp_path.iterdir()) == []
