"""deepfuse.plots: the shape checks and drawn extents the existing value tests leave open: poses
must be (N, J, 3), an MCV cubic (K, R, R, R), ``titles`` one per shown frame and used as the
panel heads; a results-like object (duck-typed ``groups``/``stages``) is drawn like
:class:`~deepfuse.metrics.Results`; the per-joint bars' x axis is the bars' span plus 0.2 either
side; a band of partial frames for one or two frames; infinite sizes are refused; a skeleton
that is a single point gets a +-1 mm box; ``logy`` True, False or a list of
keys. Values are read back from the figures' artists (the ``figures`` fixture of conftest.py)."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import metrics as M
from deepfuse import plots as P
from deepfuse.errors import ArgumentError, ShapeError

DPI = 20


def _bars(ax):
    return [p for p in ax.patches if type(p).__name__ == "Rectangle"]


@pytest.mark.parametrize(
    "call",
    [
        lambda p: P.plot_sequence_errors([1.0, 2.0], p, dpi=float("inf")),
        lambda p: P.plot_sequence_errors([1.0, 2.0], p, figsize=(float("inf"), 2.0), dpi=20),
    ],
)
def test_an_infinite_size_or_resolution_is_an_argument_error(tmp_path, call):
    with pytest.raises(ArgumentError, match=r"^(dpi|figsize): expected"):
        call(tmp_path / "x.png")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("frames", "partial", "band"),
    [([7.0], [True], (6.5, 7.5)), ([0.0, 64.0], [False, True], (32.0, 96.0))],
)
def test_partial_bands_of_one_or_two_frames(tmp_path, figures, frames, partial, band):
    """One frame: a band one frame unit wide; two frames: half their spacing either side."""
    P.plot_sequence_errors(np.ones(len(frames)), tmp_path / "s.png", frames=frames, partial=partial, figsize=(4, 2),
                           dpi=DPI)  # fmt: skip
    (patch,) = figures[0].axes[0].patches
    assert (patch.get_x(), patch.get_x() + patch.get_width()) == pytest.approx(band)


@pytest.mark.parametrize("shape", [(2, 3, 2), (2, 3, 4)])
def test_poses_without_three_coordinates_are_shape_errors(tmp_path, shape):
    with pytest.raises(ShapeError, match=r"gt: expected shape \(N, J, 3\)"):
        P.plot_skeletons(np.zeros(shape), None, tmp_path / "s.png", parents=[-1, 0, 1], dpi=DPI)
    assert list(tmp_path.iterdir()) == []


def test_a_non_cubic_mcv_is_a_shape_error(tmp_path):
    for mcv in (np.zeros((1, 4, 4, 5)), np.zeros((1, 4, 5, 4)), np.zeros((1, 5, 4, 4)), np.zeros((1, 4, 4))):
        with pytest.raises(ShapeError, match=r"mcv: expected shape \(K, R, R, R\)"):
            P.plot_mcv_slices([np.zeros((4, 4))], mcv, tmp_path / "m.png", dpi=DPI)
    assert list(tmp_path.iterdir()) == []


def test_titles_head_the_panels_one_per_frame(tmp_path, figures):
    g = np.arange(2 * 3 * 3, dtype=float).reshape(2, 3, 3)
    P.plot_skeletons(g, None, tmp_path / "s.png", parents=[-1, 0, 1], titles=["first", "second"], panel_size=2.0,
                     dpi=DPI)  # fmt: skip
    assert [a.get_title() for a in figures[0].axes] == ["first", "second"]
    with pytest.raises(ShapeError, match="titles: expected 2 titles, got 1"):
        P.plot_skeletons(g, None, tmp_path / "t.png", parents=[-1, 0, 1], titles=["only"], dpi=DPI)
    assert not (tmp_path / "t.png").exists()


def test_a_single_point_skeleton_gets_a_one_mm_box(tmp_path, figures):
    g = np.full((1, 2, 3), 100.0)  # both joints at (100, 100, 100): no extent
    P.plot_skeletons(g, None, tmp_path / "s.png", parents=[-1, 0], panel_size=2.0, dpi=DPI)
    ax = figures[0].axes[0]
    for lim in (ax.get_xlim(), ax.get_ylim(), ax.get_zlim()):
        assert lim == pytest.approx((99.0, 101.0))


class _LikeResults:
    """Not a Results: only the attributes plot_per_joint_errors reads, forwarded."""

    def __init__(self, r):
        self._r = r
        self.stages, self.joint_sets, self.meta = r.stages, r.joint_sets, r.meta

    def groups(self, *args):
        return self._r.groups(*args)


def test_a_results_like_object_is_drawn_like_results(tmp_path, figures):
    rng = np.random.default_rng(0)
    gt = rng.normal(0, 500, (4, 21, 3))
    pred = gt + rng.normal(0, 30, gt.shape)
    r = M.evaluate_predictions({"a": pred}, gt, {"partial": np.zeros(4, bool)})
    P.plot_per_joint_errors(_LikeResults(r), tmp_path / "pj.png", figsize=(6, 3), dpi=DPI)
    ax = figures[0].axes[0]
    ref = np.sqrt(((pred - gt) ** 2).sum(-1)).mean(axis=0)
    np.testing.assert_allclose([b.get_height() for b in _bars(ax)], ref, rtol=1e-9)
    assert "(tc21)" in ax.get_title()


def test_per_joint_x_axis_spans_the_bars_with_a_fifth_of_a_slot_either_side(tmp_path, figures):
    """3 joints, 2 methods: the bars cover x -0.4 .. 2.4, the axis -0.6 .. 2.6."""
    P.plot_per_joint_errors({"a": [1.0, 2.0, 3.0], "b": [3.0, 2.0, 1.0]}, tmp_path / "pj.png", figsize=(4, 2), dpi=DPI)
    ax = figures[0].axes[0]
    bars = _bars(ax)
    assert min(b.get_x() for b in bars) == pytest.approx(-0.4)
    assert max(b.get_x() + b.get_width() for b in bars) == pytest.approx(2.4)
    assert ax.get_xlim() == pytest.approx((-0.6, 2.6))


_RECS = [
    {"step": 0, "loss": 8.0, "val_mpjpe": 50.0, "gap": 0.0},
    {"step": 1, "loss": 2.0, "val_mpjpe": 40.0, "gap": 2.0},
]


def test_logy_true_or_false_sets_every_panel(tmp_path, figures):
    """True: a log axis for every panel whose values are all positive ("gap" reaches 0); False:
    linear everywhere, even for a loss (which "auto" draws on a log axis)."""
    for logy in (True, False):
        P.plot_training_curves(
            _RECS, tmp_path / "t.png", keys=["loss", "gap"], logy=logy, panel_size=(1.5, 1.5), dpi=10
        )
    assert [[a.get_yscale() for a in f.axes] for f in figures] == [["log", "linear"], ["linear", "linear"]]


def test_logy_as_a_list_of_keys_takes_only_those(tmp_path, figures):
    P.plot_training_curves(_RECS, tmp_path / "t.png", keys=["loss", "val_mpjpe"], logy=["val_mpjpe"],
                           panel_size=(1.5, 1.5), dpi=10)  # fmt: skip
    assert [a.get_yscale() for a in figures[0].axes] == ["linear", "log"]
