"""deepfuse.plots details the value tests leave open: a skeleton panel draws one line per bone
(bones to the root included) per layer; the default grid has at most 4 columns; a ``parents``
entry equal to the joint count and a frame index equal to N are out of range; the per-frame
error axis starts at 0; a training curve over fractional x (epochs) keeps fractional ticks,
one over whole steps only whole ones."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import plots as P
from deepfuse.errors import ArgumentError, ShapeError

DPI = 20


def _pose(n=1, j=3):
    return np.arange(n * j * 3, dtype=float).reshape(n, j, 3) * [1.0, 2.0, 3.0]


def test_every_bone_is_a_line_including_those_to_the_root(tmp_path, figures):
    """A star: joints 1, 2 and 3 all hang from the root 0, so 3 bones per layer (gt + 1 prediction)."""
    g = _pose(j=4)
    P.plot_skeletons(g, {"p": g + 5.0}, tmp_path / "s.png", parents=[-1, 0, 0, 0], panel_size=2.0, dpi=DPI)
    assert len(figures[0].axes[0].lines) == 2 * 3


def test_the_default_grid_has_at_most_four_columns(tmp_path, figures):
    P.plot_skeletons(_pose(n=5), None, tmp_path / "s.png", parents=[-1, 0, 1], max_frames=5, panel_size=1.0, dpi=DPI)
    fig = figures[0]
    assert len(fig.axes) == 5
    # 4 columns of 1-inch panels, 2 rows of (1 + 0.5) inches
    assert tuple(fig.get_size_inches()) == pytest.approx((4.0, 3.0))


def test_a_parent_or_frame_index_one_past_the_end_is_out_of_range(tmp_path):
    with pytest.raises(ArgumentError, match="parents: entry 2 is 3"):
        P.plot_skeletons(_pose(), None, tmp_path / "s.png", parents=[-1, 0, 3], dpi=DPI)
    with pytest.raises(ShapeError, match="frames: index 2 out of range for 2 frames"):
        P.plot_skeletons(_pose(n=2), None, tmp_path / "s.png", parents=[-1, 0, 1], frames=[2], dpi=DPI)
    assert list(tmp_path.iterdir()) == []


def test_the_sequence_error_axis_starts_at_zero(tmp_path, figures):
    P.plot_sequence_errors([50.0, 60.0, 55.0], tmp_path / "s.png", figsize=(4, 2), dpi=DPI)
    assert figures[0].axes[0].get_ylim()[0] == 0.0


def test_fractional_x_keeps_fractional_ticks_whole_steps_only_whole_ones(tmp_path, figures):
    frac = [{"epoch": e, "loss": 1.0 + e} for e in (0.0, 0.25, 0.5, 0.75, 1.0)]
    whole = [{"step": s, "loss": 1.0 + s} for s in (0, 1, 2)]
    P.plot_training_curves(frac, tmp_path / "f.png", x="epoch", logy=False, panel_size=(2, 2), dpi=DPI)
    P.plot_training_curves(whole, tmp_path / "w.png", logy=False, panel_size=(2, 2), dpi=DPI)
    frac_ticks = [t for t in figures[0].axes[0].get_xticks() if 0.0 <= t <= 1.0]
    whole_ticks = figures[1].axes[0].get_xticks()
    assert any(not float(t).is_integer() for t in frac_ticks)
    assert all(float(t).is_integer() for t in whole_ticks)
