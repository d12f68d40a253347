"""Confidence calibration: isotonic fit against a brute-force reference, the fit on synthetic
(confidence, error) pairs with known per-joint levels, storage with the weights, and its use by
``deepfuse.Estimator`` and the per-sequence outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from matplotlib.colors import to_rgb
from matplotlib.image import imread
from scipy import stats

from deepfuse import confidence as cf
from deepfuse.errors import ArgumentError, FormatError, ShapeError
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.outputs import PoseTrack, read_csv, read_npz, write_csv, write_npz
from deepfuse.sample import InputSpec
from deepfuse.weights import CALIBRATION_KEY, add_calibration, load_weights, read_weights_info, save_weights


def _isotonic_reference(y, w):
    """The non-increasing least-squares fit by its min-max formula:
    fit_i = min_{j <= i} max_{k >= i} mean(y[j..k]) (weighted), evaluated by brute force."""
    n = len(y)
    out = np.empty(n)
    for i in range(n):
        best = np.inf
        for j in range(i + 1):
            worst = -np.inf
            for k in range(i, n):
                worst = max(worst, np.dot(y[j : k + 1], w[j : k + 1]) / w[j : k + 1].sum())
            best = min(best, worst)
        out[i] = best
    return out


finite = st.floats(-1e3, 1e3, allow_nan=False)


@settings(deadline=None)
@given(st.lists(st.tuples(finite, st.floats(0.1, 10.0)), min_size=1, max_size=12))
def test_isotonic_fit_equals_the_min_max_formula(pairs):
    y = np.array([p[0] for p in pairs])
    w = np.array([p[1] for p in pairs])
    got = cf.isotonic_decreasing(y, w)
    np.testing.assert_allclose(got, _isotonic_reference(y, w), rtol=1e-9, atol=1e-9)
    assert np.all(np.diff(got) <= 1e-9)
    assert np.dot(got, w) == pytest.approx(np.dot(y, w), rel=1e-9, abs=1e-6)  # weighted mean kept


def test_isotonic_hand_cases_and_bad_input():
    np.testing.assert_array_equal(cf.isotonic_decreasing([3.0, 2.0, 1.0]), [3.0, 2.0, 1.0])
    np.testing.assert_allclose(cf.isotonic_decreasing([1.0, 3.0]), [2.0, 2.0])
    np.testing.assert_allclose(cf.isotonic_decreasing([1.0, 3.0], [3.0, 1.0]), [1.5, 1.5])
    assert cf.isotonic_decreasing([]).shape == (0,)
    with pytest.raises(ArgumentError):
        cf.isotonic_decreasing([1.0, np.nan])
    with pytest.raises(ArgumentError):
        cf.isotonic_decreasing([1.0, 2.0], [1.0, 0.0])
    with pytest.raises(ShapeError):
        cf.isotonic_decreasing([1.0, 2.0], [1.0])


def test_fit_pools_merged_knots_by_their_pair_counts():
    """Hand case: 6 pairs in 3 groups of 2; the two low groups share one confidence (0.1), so they
    become one knot of 4 pairs with mean error 10 mm, the high group (0.9) one of 2 pairs at
    40 mm. Errors must not increase with confidence, so the two knots are pooled with weights
    4 and 2: (4 x 10 + 2 x 40) / 6 = 20 mm (an unweighted pool would give 25 mm)."""
    c = np.array([[0.1], [0.1], [0.1], [0.1], [0.9], [0.9]])
    e = np.array([[5.0], [15.0], [10.0], [10.0], [30.0], [50.0]])
    cal = cf.ConfidenceCalibration.fit(c, e, bins=3)
    np.testing.assert_allclose(cal.knots[0], [0.1, 0.9])
    np.testing.assert_allclose(cal.errors[0], [20.0, 20.0])


def _pairs(n=4000, seed=0):
    """(N, 3) confidences and errors: joint j has error level 20 + 40 j mm, and within a joint
    the error falls linearly with the confidence (plus noise); the joints' confidence levels
    are unrelated to their error levels (joint 2, the worst, is the most confident)."""
    rng = np.random.default_rng(seed)
    c = np.clip(rng.normal([0.3, 0.5, 0.7], 0.12, size=(n, 3)), 0.0, 1.0)
    mean = (20.0 + 40.0 * np.arange(3)) * (1.6 - c)
    return c, np.abs(mean + rng.normal(0, 5.0, size=(n, 3))), lambda x: (20.0 + 40.0 * np.arange(3)) * (1.6 - x)


def test_fit_recovers_the_per_joint_error_curves():
    c, e, truth = _pairs()
    cal = cf.ConfidenceCalibration.fit(c, e, bins=10, source="synthetic")
    assert cal.num_joints == 3 and cal.pairs == c.size and cal.source == "synthetic"
    for j in range(3):
        assert len(cal.knots[j]) == 10 and np.all(np.diff(cal.errors[j]) <= 0)
    # Inside the fitted range the expected error follows the true conditional mean.
    probe = np.stack([np.quantile(c[:, j], [0.2, 0.5, 0.8]) for j in range(3)], axis=1)  # (3, 3)
    np.testing.assert_allclose(cal.expected_error(probe), truth(probe), rtol=0.06)
    # Pooled, the raw score ranks errors the wrong way (the worst joint is the most confident);
    # the expected error ranks them right, and beyond the joint identity alone.
    raw = stats.spearmanr(c.ravel(), e.ravel()).statistic
    x = cal.expected_error(c)
    s = cf.expected_error_stats(x, e)
    assert raw > 0.2 and s["spearman"] > 0.85
    assert s["spearman"] > s["spearman_joint_level"] and s["spearman_per_joint"] > 0.8
    assert s["mean_abs_diff_mm"] < 10.0
    assert sum(b["n"] for b in s["bins"]) == c.size
    for b in s["bins"]:
        assert b["actual_mm"] == pytest.approx(b["expected_mm"], rel=0.1)
    # Outside the knots the ends are held; non-finite confidence gives NaN.
    ends = cal.expected_error(np.array([[-1.0, -1.0, -1.0], [2.0, 2.0, 2.0], [np.nan, 0.5, 0.5]]))
    np.testing.assert_allclose(ends[0], [cal.errors[j][0] for j in range(3)])
    np.testing.assert_allclose(ends[1], [cal.errors[j][-1] for j in range(3)])
    assert np.isnan(ends[2, 0]) and np.isfinite(ends[2, 1:]).all()


def test_fit_edge_cases_and_errors():
    c = np.full((6, 2), 0.5)
    e = np.arange(12.0).reshape(6, 2)
    cal = cf.ConfidenceCalibration.fit(c, e)  # one confidence value: one knot, the mean error
    assert cal.knots == ((0.5,), (0.5,))
    np.testing.assert_allclose(cal.expected_error(np.array([[0.1, 0.9]])), [[e[:, 0].mean(), e[:, 1].mean()]])
    two = cf.ConfidenceCalibration.fit(np.array([[0.1], [0.9], [0.5]]), np.array([[10.0], [30.0], [np.nan]]))
    assert two.errors == ((20.0,),)  # the increasing pair is pooled; the NaN pair dropped
    with pytest.raises(ArgumentError, match="joint 1 has 1 finite"):
        cf.ConfidenceCalibration.fit(np.array([[0.1, 0.2], [0.3, np.nan]]), np.ones((2, 2)))
    with pytest.raises(ShapeError):
        cf.ConfidenceCalibration.fit(np.ones(4), np.ones(4))
    with pytest.raises(ArgumentError, match="bins"):
        cf.ConfidenceCalibration.fit(c, e, bins=0)
    with pytest.raises(ArgumentError, match="must not increase"):
        cf.ConfidenceCalibration(((0.1, 0.2),), ((1.0, 2.0),))
    with pytest.raises(ArgumentError, match="knots must increase"):
        cf.ConfidenceCalibration(((0.2, 0.1),), ((2.0, 1.0),))
    with pytest.raises(ShapeError):
        cal.expected_error(np.ones((4, 3)))
    with pytest.raises(ArgumentError, match="format"):
        cf.ConfidenceCalibration.from_dict({"knots": [[0.1]], "errors": [[1.0]]})
    assert cf.ConfidenceCalibration.from_dict(cal.to_dict()) == cal


def _tiny_model(num_joints=21):
    torch.manual_seed(0)
    cfg = DeepFuseConfig(num_cameras=2, num_joints=num_joints, input_resolution=16, voxel_size=140.0,
                         heatmap_resolution=8, stem_channels=4, stem_stride=1, channels=8, channel_increase=4, depth=1,
                         num_blocks=1, vision_only=True)  # fmt: skip
    spec = InputSpec(resolution=16, voxel_size=140.0, num_cameras=2, num_joints=num_joints,
                     joint_set="tc21" if num_joints == 21 else "h36m17", bone_directions=None)  # fmt: skip
    return DeepFuse(cfg), spec


def _calibration(j, seed=0):
    rng = np.random.default_rng(seed)
    c = rng.uniform(0, 1, size=(50, j))
    return cf.ConfidenceCalibration.fit(c, 100 * (1 - c) + rng.uniform(0, 5, size=c.shape), source="test")


def test_weights_store_the_calibration_and_add_calibration_replaces_it(tmp_path):
    net, spec = _tiny_model()
    plain = save_weights(net, tmp_path / "a.safetensors", spec)
    assert read_weights_info(plain).confidence_calibration is None
    cal = _calibration(21)
    p = save_weights(net, tmp_path / "b.safetensors", spec, calibration=cal)
    assert read_weights_info(p).confidence_calibration == cal
    other = _calibration(21, seed=1)
    add_calibration(p, other)
    model, info = load_weights(p)
    assert info.confidence_calibration == other
    for (k, v), (k2, v2) in zip(net.state_dict().items(), model.state_dict().items()):
        assert k == k2 and torch.equal(v, v2), k
    copy = add_calibration(plain, cal, out=tmp_path / "c.safetensors")
    assert read_weights_info(copy).confidence_calibration == cal
    assert read_weights_info(plain).confidence_calibration is None  # the source is left alone
    with pytest.raises(ValueError, match="17 joints"):
        save_weights(net, tmp_path / "d.safetensors", spec, calibration=_calibration(17))
    with pytest.raises(ValueError, match="17 joints"):
        add_calibration(plain, _calibration(17))


def test_a_damaged_calibration_entry_names_the_file(tmp_path):
    from safetensors.torch import load_file, save_file

    net, spec = _tiny_model()
    p = save_weights(net, tmp_path / "w.safetensors", spec, calibration=_calibration(21))
    from safetensors import safe_open

    with safe_open(str(p), framework="pt") as f:
        md = dict(f.metadata())
    md[CALIBRATION_KEY] = json.dumps({"format": cf.CALIBRATION_FORMAT, "knots": [[0.2, 0.1]], "errors": [[1.0, 0.5]]})
    save_file(load_file(str(p)), str(p), metadata=md)
    with pytest.raises(FormatError, match="confidence calibration") as exc:
        read_weights_info(p)
    assert "w.safetensors" in str(exc.value)


def test_pose_track_writes_expected_errors_when_given(tmp_path):
    rng = np.random.default_rng(0)
    names = ("Hips", "Head")
    j, f, c, q = rng.normal(size=(3, 2, 3)), np.arange(3), rng.normal(size=(3, 3)), rng.uniform(size=(3, 2))
    x = rng.uniform(10, 90, size=(3, 2))
    t = PoseTrack(j, names, f, c, q, x)
    back = read_npz(write_npz(tmp_path / "t.npz", t))
    np.testing.assert_array_equal(back.expected_error, x)
    rows = read_csv(write_csv(tmp_path / "t.csv", t))
    np.testing.assert_allclose(rows.expected_error, x, atol=1e-6)
    plain = PoseTrack(j, names, f, c, q)
    assert read_npz(write_npz(tmp_path / "p.npz", plain)).expected_error is None
    assert read_csv(write_csv(tmp_path / "p.csv", plain)).expected_error is None
    with pytest.raises(ShapeError, match="expected_error"):
        PoseTrack(j, names, f, c, q, x[:, :1])
    with pytest.raises(ArgumentError, match="expected_error"):
        PoseTrack(j, names, f, c, q, -x)


def test_plot_expected_error_writes_a_png(tmp_path):
    c, e, _ = _pairs(500)
    cal = cf.ConfidenceCalibration.fit(c, e)
    p = cf.plot_expected_error(cal.expected_error(c), e, tmp_path / "sub" / "x.png", dpi=40)
    assert p == tmp_path / "sub" / "x.png" and p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = imread(p)
    assert img.shape[:2] == (180, 240)  # the 6 x 4.5 in figure at 40 dpi
    assert img[..., :3].var() > 1e-3  # not blank
    red = np.abs(img[..., :3] - to_rgb("tab:red")).max(axis=-1) < 0.1
    assert red.sum() > 20, red.sum()  # the per-bin curve is drawn
    assert not [f for f in p.parent.iterdir() if f.name != "x.png"]  # no temporary file left
