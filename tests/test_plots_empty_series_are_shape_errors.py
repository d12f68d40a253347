"""deepfuse.plots: empty inputs are refused before any file is written, as the module docstring
promises (a ShapeError "for wrong or empty shapes", naming the argument): an empty error series
(it was drawn as an empty plot with a "mean nan" legend), per-joint errors of no joints (an empty
bar chart), and poses of no frames (blamed on ``frames``, which the caller did not pass)."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import plots as P
from deepfuse.errors import ShapeError

DPI = 20


@pytest.mark.parametrize("errors", [[], np.zeros(0), {"a": [], "b": []}])
def test_an_empty_error_series_is_a_shape_error(tmp_path, errors):
    with pytest.raises(ShapeError, match=r"errors"):
        P.plot_sequence_errors(errors, tmp_path / "s.png", dpi=DPI)
    assert list(tmp_path.iterdir()) == []


def test_per_joint_errors_of_no_joints_are_a_shape_error(tmp_path):
    with pytest.raises(ShapeError, match=r"errors\['a'\]"):
        P.plot_per_joint_errors({"a": []}, tmp_path / "pj.png", dpi=DPI)
    assert list(tmp_path.iterdir()) == []


def test_poses_of_no_frames_are_a_shape_error_naming_gt(tmp_path):
    with pytest.raises(ShapeError, match=r"^gt: "):
        P.plot_skeletons(np.zeros((0, 3, 3)), None, tmp_path / "s.png", parents=[-1, 0, 1], dpi=DPI)
    assert list(tmp_path.iterdir()) == []
