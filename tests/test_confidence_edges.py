"""deepfuse.confidence at its edges: argument and shape checks of the heatmap scores, the ball
tolerance on a flat float32 grid, the pair counts and quarters of the correlation, ranks within
joints, the calibration's knots, non-finite confidences, expected-error statistics worked by
hand, and ``collect_confidence``'s batch limit and model mode.

Expected values are hand-computed (worked out in each docstring) or follow from the documented
contract of deepfuse.confidence.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from deepfuse import confidence as cf
from deepfuse.errors import ArgumentError, ShapeError

# -- heatmap scores -------------------------------------------------------------------------------


def test_infinite_theta_or_radius_is_an_argument_error():
    """theta and radius are positive *finite* numbers: an infinite radius (every voxel inside) or
    theta (an argmax in disguise) is refused with an ArgumentError naming the argument."""
    h = torch.zeros(1, 1, 3, 3, 3)
    with pytest.raises(ArgumentError, match="theta"):
        cf.heatmap_confidence(h, theta=math.inf)
    with pytest.raises(ArgumentError, match="radius"):
        cf.heatmap_confidence(h, radius=math.inf)


def test_heatmaps_with_an_empty_axis_are_a_shape_error():
    """A (1, 1, 0, 4, 4) heatmap has no voxel to score: ShapeError naming the shape, for both
    scores (not a zero confidence from a sum over nothing)."""
    h = torch.zeros(1, 1, 0, 4, 4)
    with pytest.raises(ShapeError, match=r"non-empty shape .*\(1, 1, 0, 4, 4\)"):
        cf.heatmap_confidence(h)
    with pytest.raises(ShapeError, match="non-empty shape"):
        cf.heatmap_spread(h)


def test_flat_127_grid_in_float32_still_counts_the_six_neighbours():
    """The docstring's largest case: a flat 127^3 float32 heatmap has its soft-argmax on the centre
    voxel up to the rounding of 2M-term sums; the centre and its 6 face neighbours (at exactly 1
    voxel) count, so the confidence is 7 / 127^3 (a ball tolerance of a few ulps drops one)."""
    d = 127
    c = cf.heatmap_confidence(torch.zeros(1, 1, d, d, d, dtype=torch.float32))
    assert c.item() == pytest.approx(7 / d**3, rel=1e-5)


# -- confidence_error_correlation / binned_errors -------------------------------------------------


def test_correlation_needs_three_finite_pairs():
    """Two finite pairs (a third has a NaN error) are too few for a rank correlation: an
    ArgumentError saying 3 are needed and 2 were given."""
    with pytest.raises(ArgumentError, match="need at least 3 finite pairs, got 2"):
        cf.confidence_error_correlation([0.2, 0.8, 0.5], [10.0, 5.0, float("nan")])


def test_three_pairs_have_one_pair_in_each_quarter():
    """With 3 pairs a quarter is max(1, 3 // 4) = 1 pair: mean_error_top is the error of the most
    confident pair (0.9 -> 10 mm), mean_error_bottom that of the least confident (0.2 -> 30 mm)."""
    got = cf.confidence_error_correlation([0.2, 0.9, 0.5], [30.0, 10.0, 20.0])
    assert got["mean_error_top"] == 10.0 and got["mean_error_bottom"] == 30.0
    assert got["n"] == 3 and got["spearman"] == pytest.approx(-1.0)


def test_a_dropped_pair_may_hold_any_confidence():
    """Only *finite* pairs must have confidences in [0, 1]: a confidence 1.5 whose error is NaN
    is dropped like any non-finite pair. The rest, 0.05/0.15 -> 1, 3 mm and 0.95 -> 5 mm, give in
    2 bins: [0, 0.5) n=2 mean 2 median 2, [0.5, 1] n=1 mean 5."""
    rows = cf.binned_errors([1.5, 0.05, 0.15, 0.95], [float("nan"), 1.0, 3.0, 5.0], bins=2)
    assert rows == [
        {"lo": 0.0, "hi": 0.5, "n": 2, "mean_mm": 2.0, "median_mm": 2.0},
        {"lo": 0.5, "hi": 1.0, "n": 1, "mean_mm": 5.0, "median_mm": 5.0},
    ]


def test_within_joint_ranks_are_fractions_of_each_joints_own_frames():
    """spearman_within_joint replaces a joint's scores by rank / (that joint's finite frames).
    Joint 0 has 3 finite frames (ranks 1/3, 2/3, 1), joint 1 has 6 (1/6 .. 1); each error is
    exactly 1 - (rank fraction), so pooled over both joints the error is a decreasing function of
    the rank fraction: rho = -1 exactly. (Raw ranks 1..3 and 1..6 would not be: raw rank 3 has
    error 0 in joint 0 and 0.5 in joint 1.)"""
    nan = float("nan")
    conf = np.array([[0.7, 0.1], [0.8, 0.2], [0.9, 0.3], [nan, 0.4], [nan, 0.5], [nan, 0.6]])
    err = np.empty_like(conf)
    err[:3, 0] = 1.0 - np.array([1.0, 2.0, 3.0]) / 3.0
    err[3:, 0] = 7.0  # dropped with its NaN confidence
    err[:, 1] = 1.0 - np.arange(1.0, 7.0) / 6.0
    got = cf.confidence_error_correlation(conf, err)
    assert got["spearman_within_joint"] == pytest.approx(-1.0, abs=1e-12)
    assert got["spearman_per_joint"] == pytest.approx(-1.0, abs=1e-12)


def test_per_joint_statistics_need_three_frames():
    """The per-joint keys are only there for (N, J) inputs with N >= 3 frames: two frames of two
    joints (4 pairs, enough for the pooled statistics) give neither key; three frames give both
    (each joint's errors are 9, 5, 1 mm at its lowest, middle and highest confidence, so both are
    -1)."""
    two = cf.confidence_error_correlation([[0.1, 0.6], [0.9, 0.2]], [[9.0, 2.0], [1.0, 8.0]])
    assert two["n"] == 4 and two["spearman"] == pytest.approx(-1.0)
    assert "spearman_per_joint" not in two and "spearman_within_joint" not in two
    three = cf.confidence_error_correlation([[0.1, 0.6], [0.9, 0.2], [0.5, 0.4]], [[9.0, 1.0], [1.0, 9.0], [5.0, 5.0]])
    assert three["spearman_per_joint"] == pytest.approx(-1.0)
    assert three["spearman_within_joint"] == pytest.approx(-1.0)


# -- ConfidenceCalibration ------------------------------------------------------------------------


def test_calibration_refuses_repeated_knots_and_negative_errors():
    """Knots must strictly increase (np.interp is undefined on a repeated knot) and expected
    errors are distances (>= 0 mm): both are ArgumentErrors naming the joint."""
    with pytest.raises(ArgumentError, match="joint 0: knots must increase"):
        cf.ConfidenceCalibration(((0.2, 0.2),), ((5.0, 4.0),))
    with pytest.raises(ArgumentError, match=r"joint 1: .*\(>= 0 mm\)"):
        cf.ConfidenceCalibration(((0.1, 0.9), (0.2, 0.5)), ((4.0, 2.0), (3.0, -1.0)))


def test_expected_error_is_nan_for_every_non_finite_confidence():
    """NaN, +inf and -inf confidences give NaN expected errors (np.interp alone would hold +-inf at
    the end values); a finite 0.5 on knots (0, 1) with errors (10, 0) interpolates to 5 mm."""
    cal = cf.ConfidenceCalibration(((0.0, 1.0), (0.0, 1.0)), ((10.0, 0.0), (10.0, 0.0)))
    out = cal.expected_error([[math.inf, math.nan], [-math.inf, 0.5]])
    assert np.isnan(out[0, 0]) and np.isnan(out[0, 1]) and np.isnan(out[1, 0])
    assert out[1, 1] == 5.0


# -- expected_error_stats -------------------------------------------------------------------------


def test_expected_error_stats_by_hand_on_three_frames():
    """expected (3 frames, 2 joints) [[1, 10], [2, 20], [3, 30]], errors [[1, 12], [3, 9], [2, 15]]:
    * mean_abs_diff_mm = mean |x - y| = (0 + 2 + 1 + 11 + 1 + 15) / 6 = 5 (signed: -5 / 6);
    * spearman_joint_level: joint means 2 and 12 mm against the errors. Ranks: levels 2,5,2,5,2,5
      (ties), errors 1,5,3,4,2,6; rho = 13.5 / sqrt(13.5 * 17.5) = sqrt(27 / 35);
    * spearman_per_joint: both joints rank (1, 3, 2) / (2, 1, 3): rho = 1 - 6 * 2 / 24 = 0.5.
    Three frames are enough for the per-joint references (N >= 3)."""
    x = [[1.0, 10.0], [2.0, 20.0], [3.0, 30.0]]
    y = [[1.0, 12.0], [3.0, 9.0], [2.0, 15.0]]
    st = cf.expected_error_stats(x, y)
    assert st["mean_abs_diff_mm"] == pytest.approx(5.0, rel=1e-12)
    assert st["spearman_joint_level"] == pytest.approx(math.sqrt(27 / 35), rel=1e-12)
    assert st["spearman_per_joint"] == pytest.approx(0.5, rel=1e-12)


# -- collect_confidence ---------------------------------------------------------------------------


class _Net(torch.nn.Module):
    """A stand-in network: 2 joints, a one-voxel heatmap peak (confidence 1) and j2 at the origin."""

    def __init__(self) -> None:
        super().__init__()
        self.config = SimpleNamespace(num_joints=2, theta=3.0)
        self.modes: list[bool] = []

    def forward(self, mcv, bone_dirs):
        self.modes.append(self.training)
        b = mcv.shape[0]
        h = torch.zeros(b, 2, 4, 4, 4)
        h[:, :, 1, 2, 3] = 100.0
        return {"heatmaps2": h, "j2": torch.zeros(b, 2, 3)}


@pytest.fixture
def fake_input(monkeypatch):
    """model_input replaced: a batch is its (B, 2, 3) ground-truth tensor."""
    import deepfuse.inference

    def model_input(batch, spec, config, device):
        return SimpleNamespace(mcv=torch.zeros(batch.shape[0], 1), bone_dirs=None, target=batch)

    monkeypatch.setattr(deepfuse.inference, "model_input", model_input)


@pytest.mark.parametrize("training", [True, False])
def test_collect_confidence_stops_after_max_batches_and_restores_the_mode(fake_input, training):
    """Three batches of 2 frames whose ground truth is (3, 4, 0) mm from the prediction: with
    max_batches=2 exactly 4 frames are collected (2 x 2), each joint with confidence 1 and error
    5 mm; max_batches=0 collects nothing ((0, 2) arrays). The network runs in eval mode and is
    put back in the mode it was in (train or eval)."""
    net = _Net()
    net.train(training)
    loader = [torch.tensor([3.0, 4.0, 0.0]).expand(2, 2, 3).clone() for _ in range(3)]
    conf, err = cf.collect_confidence(net, loader, None, "cpu", max_batches=2)
    assert conf.shape == err.shape == (4, 2)
    np.testing.assert_allclose(conf, 1.0, atol=1e-6)
    np.testing.assert_allclose(err, 5.0, rtol=1e-12)
    assert net.modes == [False, False] and net.training is training
    none_c, none_e = cf.collect_confidence(net, loader, None, "cpu", max_batches=0)
    assert none_c.shape == none_e.shape == (0, 2)
    assert net.training is training
