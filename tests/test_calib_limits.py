"""Junk and edge cases at the public API and CLI of ``deepfuse.confidence``, ``deepfuse calibrate``
(python/deepfuse/calibrate.py) and ``deepfuse export`` / ``deepfuse.onnx_export``.

Each case is one that gave a raw builtin exception, a traceback, a message naming nothing or a
silently wrong result; references are hand-computed values or plain numpy. A hypothesis property
feeds junk into every argument: a :class:`~deepfuse.errors.DeepfuseError`, never another
exception. One tiny fusion graph (module-scoped, ~7 s) serves the ONNX runner cases.
"""

from __future__ import annotations

import json
import warnings
from contextlib import contextmanager
from unittest import mock

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays

import deepfuse.onnx_export as ox
from deepfuse import calibrate as calib
from deepfuse import confidence as cf
from deepfuse.cli import main as cli_main
from deepfuse.confidence import CALIBRATION_FORMAT, ConfidenceCalibration, collect_confidence
from deepfuse.errors import (
    AllocationError,
    ArgumentError,
    DeepfuseError,
    DTypeError,
    EmptySelectionError,
    FormatError,
    NonFiniteError,
    ShapeError,
)
from test_onnx_export import inputs, tiny_model, torch_forward

CC = cf.ConfidenceCalibration


@contextmanager
def no_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        yield


def _delta(d: int = 4, at=(1, 2, 3), value: float = 1.0, dtype=torch.float32) -> torch.Tensor:
    h = torch.zeros(1, 1, d, d, d, dtype=dtype)
    h[(0, 0, *at)] = value
    return h


# ------------------------------------------------------------------------------------------------
# heatmap_confidence / heatmap_spread
# ------------------------------------------------------------------------------------------------


def test_huge_finite_scores_give_the_peak_not_nan():
    """theta * h beyond float32 (a 2e38 peak, theta 3) made softmax NaN; the distribution is the
    same one-voxel peak as for a moderate peak: confidence 1, spread 0 (hand values)."""
    h = torch.cat([_delta(value=2e38), _delta(value=50.0)], dim=1)  # (1, 2, 4, 4, 4)
    c, s = cf.heatmap_confidence(h), cf.heatmap_spread(h)
    assert c.dtype == torch.float32
    np.testing.assert_array_equal(c.numpy(), [[1.0, 1.0]])
    np.testing.assert_array_equal(s.numpy(), [[0.0, 0.0]])
    # the joint that does not overflow keeps its value bit for bit (computed on its own)
    mild = torch.randn(1, 1, 4, 4, 4, generator=torch.Generator().manual_seed(0))
    both = torch.cat([_delta(value=3e38), mild], dim=1)
    assert torch.equal(cf.heatmap_confidence(both)[:, 1], cf.heatmap_confidence(mild)[:, 0])
    assert torch.equal(cf.heatmap_spread(both)[:, 1], cf.heatmap_spread(mild)[:, 0])
    # scores spanning the whole float32 range, and a float64 peak of 1e308
    wide = torch.full((1, 1, 4, 4, 4), -3e38)
    wide[0, 0, 1, 2, 3] = 3e38
    assert cf.heatmap_confidence(wide).item() == 1.0 and cf.heatmap_spread(wide).item() == 0.0
    assert cf.heatmap_confidence(_delta(value=1e308, dtype=torch.float64)).item() == 1.0


@pytest.mark.parametrize("value", [0.0, -1e30, 1e38, 3e38])
def test_flat_heatmaps_of_any_level_score_the_flat_value(value):
    """softmax is shift-invariant: a constant heatmap is flat whatever its level (3e38 * theta
    overflows float32 and was NaN). Flat 8^3: the mean is (3.5, 3.5, 3.5), the 8 voxels around
    it lie at sqrt(3)/2 < 1 and the next ones beyond 1: confidence 8 / 512."""
    c = cf.heatmap_confidence(torch.full((1, 1, 8, 8, 8), value))
    assert c.item() == pytest.approx(8 / 512, abs=1e-7)
    assert cf.heatmap_spread(torch.full((1, 1, 8, 8, 8), value)).item() == pytest.approx(np.sqrt(3 * 63 / 12), 1e-6)


def test_huge_theta_is_the_argmax():
    """theta beyond float32 (1e300) made every score inf or NaN; the limit is the argmax voxel."""
    h = torch.randn(2, 3, 5, 4, 3, generator=torch.Generator().manual_seed(1))
    np.testing.assert_array_equal(cf.heatmap_confidence(h, theta=1e300).numpy(), np.ones((2, 3)))
    np.testing.assert_array_equal(cf.heatmap_spread(h, theta=1e300).numpy(), np.zeros((2, 3)))
    # all equal: the flat value, 8 / 64 on a 4^3 grid (not 0 * inf = NaN)
    assert cf.heatmap_confidence(torch.zeros(1, 1, 4, 4, 4), theta=1e300).item() == pytest.approx(8 / 64, abs=1e-7)


def test_non_finite_heatmaps_give_nan_as_documented():
    for v in (float("nan"), float("inf")):
        h = torch.zeros(1, 2, 4, 4, 4)
        h[0, 0, 1, 1, 1] = v
        c = cf.heatmap_confidence(h)
        assert np.isnan(c[0, 0].item()) and c[0, 1].item() == pytest.approx(8 / 64, abs=1e-7)


@pytest.mark.parametrize("bad", ["3", None, 1j, True, [1.0], np.array([1.0, 2.0]), torch.tensor([1.0, 2.0]), 0, -2])
def test_theta_and_radius_junk_is_an_argument_error(bad):
    """float(theta) / float(radius) used to raise raw ValueError / TypeError (or accept "3")."""
    h = torch.zeros(1, 1, 3, 3, 3)
    with pytest.raises(ArgumentError, match="theta"):
        cf.heatmap_confidence(h, theta=bad)
    with pytest.raises(ArgumentError, match="theta"):
        cf.heatmap_spread(h, theta=bad)
    with pytest.raises(ArgumentError, match="radius"):
        cf.heatmap_confidence(h, radius=bad)


def test_a_radius_wider_than_any_grid_takes_every_voxel():
    """radius 1e200 squared overflowed (OverflowError); every voxel is inside: confidence 1."""
    h = torch.randn(1, 2, 4, 4, 4, generator=torch.Generator().manual_seed(2))
    np.testing.assert_allclose(cf.heatmap_confidence(h, radius=1e200).numpy(), 1.0, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# correlation, bins, isotonic fit
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [["a", "b", "c"], np.ones(3) * 1j, [[1.0], [1.0, 2.0]], None, np.array([object()] * 3)])
def test_non_numeric_pairs_are_dtype_errors(bad):
    """Strings, ragged lists and objects raised raw ValueError / TypeError; complex input was cast
    to real with only a ComplexWarning."""
    good = [1.0, 2.0, 3.0]
    for f in (cf.confidence_error_correlation, cf.binned_errors, cf.expected_error_stats):
        with pytest.raises(DTypeError):
            f(bad, good)
        with pytest.raises(DTypeError):
            f(good, bad)


def test_constant_scores_give_nan_without_a_warning():
    """Per joint constant scores: the within-joint rank correlation is NaN (documented), without
    scipy's ConstantInputWarning leaking out."""
    c = np.ones((5, 2))
    e = np.arange(10.0).reshape(5, 2)
    with no_warnings():
        st_ = cf.confidence_error_correlation(c, e)
    assert np.isnan(st_["spearman"]) and np.isnan(st_["spearman_within_joint"])
    assert st_["mean_error_top"] == pytest.approx(np.sort(e.ravel())[-2:].mean())  # the stable order's last quarter


@pytest.mark.parametrize("bad", [0, -1, 2.5, "3", None, float("nan"), float("inf"), True, [2], 10**12])
def test_bins_must_be_a_positive_integer(bad):
    """2.5 was silently 2, "3" was 3, 0 gave one bin in expected_error_stats, None / NaN raised raw
    errors and 10**12 equal-width bins a MemoryError."""
    c, e = np.array([0.1, 0.5, 1.0, 0.3]), np.array([1.0, 2.0, 3.0, 4.0])
    with pytest.raises(ArgumentError, match="bins"):
        cf.binned_errors(c, e, bins=bad)
    if bad != 10**12:  # equal-count bins: any count is fine (capped by the pairs)
        with pytest.raises(ArgumentError, match="bins"):
            cf.expected_error_stats(c, e, bins=bad)
        with pytest.raises(ArgumentError, match="bins"):
            CC.fit(c.reshape(2, 2), e.reshape(2, 2), bins=bad)


def test_binned_errors_by_hand_and_integral_bins():
    got = cf.binned_errors([0.1, 0.5, 1.0], [1.0, 2.0, 3.0], bins=2)
    assert got == [{"lo": 0.0, "hi": 0.5, "n": 1, "mean_mm": 1.0, "median_mm": 1.0},
                   {"lo": 0.5, "hi": 1.0, "n": 2, "mean_mm": 2.5, "median_mm": 2.5}]  # fmt: skip
    # a skewed bin: median 2, mean 4 (the two statistics differ)
    skew = cf.binned_errors([0.6, 0.7, 0.9, 0.2], [1.0, 9.0, 2.0, 5.0], bins=2)
    assert skew == [{"lo": 0.0, "hi": 0.5, "n": 1, "mean_mm": 5.0, "median_mm": 5.0},
                    {"lo": 0.5, "hi": 1.0, "n": 3, "mean_mm": 4.0, "median_mm": 2.0}]  # fmt: skip
    assert cf.binned_errors([0.1, 0.5, 1.0], [1.0, 2.0, 3.0], bins=np.int64(2)) == got
    assert cf.binned_errors([0.1, 0.5, 1.0], [1.0, 2.0, 3.0], bins=2.0) == got
    top = cf.binned_errors([0.1, 0.5, 1.0], [1.0, 2.0, 3.0], bins=cf.MAX_BINS)  # fast: only non-empty bins
    assert [b["n"] for b in top] == [1, 1, 1] and top[-1]["hi"] == 1.0


def test_confidences_outside_the_bins_are_refused():
    """-1 and 2 were counted in the [0, 0.5] and [0.5, 1] bins (np.clip of the bin index)."""
    with pytest.raises(ArgumentError, match=r"\[0, 1\].*-1.0 at index \(0,\)"):
        cf.binned_errors([-1.0, 0.5, 0.7], [1.0, 2.0, 3.0], bins=2)
    with pytest.raises(ArgumentError, match=r"2.0 at index \(1, 0\)"):
        cf.binned_errors([[0.2], [2.0], [0.5]], [[1.0], [2.0], [3.0]])
    # non-finite pairs are still dropped, not refused
    assert cf.binned_errors([0.2, np.inf, 0.5, 0.6], [1.0, 2.0, 3.0, 4.0], bins=1)[0]["n"] == 3


def test_isotonic_junk_and_overflow():
    # anchored: every message names the argument first ("y" alone would match "array" anywhere)
    with pytest.raises(ShapeError, match=r"^y: expected a \(n,\) sequence, got shape \(2, 2\)$"):
        cf.isotonic_decreasing(np.ones((2, 2)))  # was flattened silently
    with pytest.raises(ShapeError, match=r"^w: expected a \(n,\) sequence like y, got shape \(1, 2\)$"):
        cf.isotonic_decreasing([1.0, 2.0], np.ones((1, 2)))
    with pytest.raises(ShapeError, match=r"^w: expected shape \(2,\) like y, got \(1,\)$"):
        cf.isotonic_decreasing([1.0, 2.0], [1.0])
    with pytest.raises(DTypeError, match=r"^y: "):
        cf.isotonic_decreasing(["a"])
    with pytest.raises(DTypeError, match=r"^w: "):
        cf.isotonic_decreasing([1.0, 2.0], ["a", "b"])
    with pytest.raises(ArgumentError, match=r"^isotonic_decreasing: y: expected finite values, got inf at index 1$"):
        cf.isotonic_decreasing([1.0, np.inf])
    with pytest.raises(ArgumentError, match=r"^isotonic_decreasing: w: .*got -1.0 at index 0$"):
        cf.isotonic_decreasing([1.0, 2.0], [-1.0, 1.0])
    with pytest.raises(ArgumentError, match=r"^isotonic_decreasing: w: the weights sum to more than float64 holds$"):
        cf.isotonic_decreasing([1.0, 2.0], [1e308, 1.7e308])
    # pooling 1e308 and 1.5e308 overflowed m * w to inf; their mean is 1.25e308
    np.testing.assert_allclose(cf.isotonic_decreasing([1e308, 1.5e308]), [1.25e308, 1.25e308], rtol=1e-15)
    np.testing.assert_allclose(cf.isotonic_decreasing([1e308, 1.5e308], [3.0, 1.0]), [1.125e308] * 2, rtol=1e-15)


# ------------------------------------------------------------------------------------------------
# ConfidenceCalibration
# ------------------------------------------------------------------------------------------------


def test_fit_by_hand():
    """Two confidence levels, one group each (bins=2): knots are the group means; rising errors
    are pooled into their mean, falling ones kept."""
    c = np.array([[0.1], [0.1], [0.9], [0.9]])
    up = CC.fit(c, np.array([[10.0], [20.0], [30.0], [40.0]]), bins=2)
    assert up.knots == ((0.1, 0.9),) and up.errors == ((25.0, 25.0),)
    down = CC.fit(c, np.array([[40.0], [30.0], [20.0], [10.0]]), bins=2.0)  # an integral float is fine
    assert down.knots == ((0.1, 0.9),) and down.errors == ((35.0, 15.0),)
    # constant confidence and constant errors: one knot, the mean error
    flat = CC.fit(np.full((4, 1), 0.3), np.full((4, 1), 7.0))
    assert flat.knots == ((0.3,),) and flat.errors == ((7.0,),)
    np.testing.assert_array_equal(flat.expected_error([[0.0], [0.3], [1.0]]), [[7.0], [7.0], [7.0]])


def test_fit_refuses_what_it_cannot_fit():
    c = np.random.default_rng(0).uniform(size=(6, 2))
    with pytest.raises(ShapeError, match="J >= 1"):
        CC.fit(np.ones((5, 0)), np.ones((5, 0)))  # said "0 knot rows and 0 error rows"
    with pytest.raises(ArgumentError, match="joint 0 has 1 finite"):
        CC.fit(np.ones((1, 2)), np.ones((1, 2)))  # a single frame
    with pytest.raises(ArgumentError, match="joint 0 has 0 finite"):
        CC.fit(np.ones((0, 2)), np.ones((0, 2)))  # no frames
    with pytest.raises(
        ArgumentError, match=r"errors: expected distances >= 0 mm, got -3.0 at \(frame, joint\) \(4, 1\)"
    ):
        e = np.ones((6, 2))
        e[4, 1] = -3.0
        CC.fit(c, e)  # negative errors were clamped to 0 mm silently
    with pytest.raises(DTypeError, match="confidence"):
        CC.fit(c * 1j, np.ones((6, 2)))  # complex was cast to real (knots at 0)
    with pytest.raises(DTypeError, match="errors"):
        CC.fit(c, np.full((6, 2), "a"))
    with pytest.raises(ArgumentError, match="overflows"):
        CC.fit(np.full((6, 2), 1.5e308), np.ones((6, 2)))  # a group's mean confidence is inf
    # non-finite pairs are dropped, as documented (a -inf error is not a negative distance)
    e = np.ones((6, 2))
    e[0, 0] = -np.inf
    assert CC.fit(c, e).pairs == 11


@pytest.mark.parametrize(
    "knots, errors, pairs",
    [(5, ((1.0,),), 0), (None, None, 0), ((("a",),), ((1.0,),), 0), ((((1.0,),),), ((1.0,),), 0),
     (("12",), ((1.0, 2.0),), 0), ({"a": 1}, ((1.0,),), 0), (((0.5,),), ((1.0,),), "x"),
     (((0.5,),), ((1.0,),), -4), (((0.5,),), ((1.0,),), 2.5), (((0.5,),), ((1.0,),), None)],
)  # fmt: skip
def test_calibration_construction_junk_is_an_argument_error(knots, errors, pairs):
    """Raw TypeError / ValueError before; the string row "12" was read as (1.0, 2.0), pairs 2.5
    as 2 and -4 kept."""
    with pytest.raises(ArgumentError, match="calibration"):
        CC(knots, errors, pairs)
    d = {"format": cf.CALIBRATION_FORMAT, "knots": knots, "errors": errors, "pairs": pairs}
    with pytest.raises(ArgumentError, match="calibration"):
        CC.from_dict(d)


def test_from_dict_names_a_missing_entry():
    with pytest.raises(ArgumentError, match="no 'knots' entry"):
        CC.from_dict({"format": cf.CALIBRATION_FORMAT, "errors": [[1.0]]})  # was a raw KeyError
    cal = CC(((0.2, 0.6),), ((30.0, 10.0),), pairs=8, source="s")
    assert CC.from_dict(json.loads(json.dumps(cal.to_dict()))) == cal
    assert CC(np.array([[0.2, 0.6]]), np.array([[30.0, 10.0]]), np.int64(8), "s") == cal


def test_expected_error_by_hand_and_junk():
    cal = CC(((0.2, 0.6),), ((30.0, 10.0),))
    np.testing.assert_allclose(cal.expected_error([[0.0], [0.4], [0.5], [1.0]]), [[30.0], [20.0], [15.0], [10.0]])
    with pytest.raises(DTypeError, match="confidence"):
        cal.expected_error([["a"]])
    with pytest.raises(DTypeError, match="confidence"):
        cal.expected_error(np.array([[0.3 + 1j]]))  # was cast to real


# ------------------------------------------------------------------------------------------------
# plots and collect_confidence: checked before any work
# ------------------------------------------------------------------------------------------------


def test_plot_arguments_are_checked_before_drawing(tmp_path, monkeypatch):
    import deepfuse.plots

    def no_figure(*a, **k):
        raise AssertionError("a figure was drawn")

    monkeypatch.setattr(deepfuse.plots, "_new_figure", no_figure)
    c, e = np.array([0.1, 0.5, 0.9, 0.3]), np.array([4.0, 3.0, 1.0, 2.0])
    (tmp_path / "f").write_text("x")
    for plot in (cf.plot_confidence_vs_error, cf.plot_expected_error):
        with pytest.raises(DTypeError, match="path"):
            plot(c, e, None)  # was a raw TypeError from Path(None), after drawing
        with pytest.raises(ArgumentError, match="NUL"):
            plot(c, e, str(tmp_path / "a\x00.png"))
        with pytest.raises(ArgumentError, match="is a folder"):
            plot(c, e, tmp_path)
        with pytest.raises(ArgumentError, match="is a file, not a folder"):
            plot(c, e, tmp_path / "f" / "x.png")
        with pytest.raises(ArgumentError, match="bins"):
            plot(c, e, tmp_path / "x.png", bins=2.5)
    with pytest.raises(ArgumentError, match=r"\[0, 1\]"):
        cf.plot_confidence_vs_error(c * 10, e, tmp_path / "x.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_reliability_plot_of_zero_errors_has_a_range(tmp_path):
    """All expected and actual errors 0 mm: the axes were set to (0, 0) with a UserWarning."""
    with no_warnings():
        p = cf.plot_expected_error(np.zeros(5), np.zeros(5), tmp_path / "z.png", dpi=20)
    assert p.read_bytes()[:4] == b"\x89PNG"


def test_collect_confidence_checks_max_batches():
    for bad in (-1, "2", 1.5, True):
        with pytest.raises(ArgumentError, match="max_batches"):
            cf.collect_confidence(None, [], None, "cpu", max_batches=bad)


# ------------------------------------------------------------------------------------------------
# deepfuse calibrate: checked before the weights load; too few frames
# ------------------------------------------------------------------------------------------------


@pytest.fixture
def no_loading(monkeypatch):
    def loaded(*a, **k):
        raise AssertionError("the weights were loaded")

    monkeypatch.setattr(calib, "load_models", loaded)


def test_calibrate_output_is_checked_before_the_weights_load(tmp_path, capsys, no_loading):
    """``--out`` a folder or below a file was found by the final write, after predicting every
    frame; ``--out x.pt`` wrote safetensors bytes that load_weights then reads as a checkpoint."""
    data = tmp_path / "shards"
    data.mkdir()
    (tmp_path / "f").write_text("x")
    w = str(tmp_path / "w.safetensors")
    cases = [  # an unusable output path is 1, a bad value 2
        (["--out", str(data)], f"--out: {data} is a folder, not a file", 1),
        (["--out", str(tmp_path / "f" / "c.safetensors")], f"--out: {tmp_path / 'f'} is a file, not a folder", 1),
        (["--out", str(tmp_path / "c.pt")], "--out: expected released weights (.safetensors), got 'c.pt'", 2),
    ]
    for extra, msg, code in cases:
        assert cli_main(["calibrate", w, str(data), *extra, "--no-progress"]) == code
        err = capsys.readouterr().err
        assert err.strip() == f"deepfuse calibrate: error: {msg}", err
    # a missing data folder is named before the weights load (exit 1: a missing file)
    assert cli_main(["calibrate", w, str(tmp_path / "nodata"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    want = f"DATA: {tmp_path / 'nodata'}: no such shard folder or TotalCapture root"
    assert err.strip() == f"deepfuse calibrate: error: {want}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f", "shards"]


def test_calibrate_api_arguments_are_checked_first(tmp_path, no_loading):
    w = tmp_path / "w.safetensors"
    for bad in (0, 2.5, "3", None):
        with pytest.raises(ArgumentError, match="bins"):
            calib.calibrate_weights(w, tmp_path, bins=bad)
    with pytest.raises(ArgumentError, match="unknown selection field.*splitt"):
        calib.calibrate_weights(w, tmp_path, splitt="val")  # was a raw TypeError from Selection
    # Selection's own errors come through as they are, naming the field (not re-wrapped)
    with pytest.raises(DTypeError, match=r"^stride: must be a positive integer, got None$"):
        calib.calibrate_weights(w, tmp_path, stride=None)
    with pytest.raises(ArgumentError, match=r"^stride: must be a positive integer, got 0$"):
        calib.calibrate_weights(w, tmp_path, stride=0)
    with pytest.raises(DTypeError, match=r"^split: expected a split name \(str\) or None, got int$"):
        calib.calibrate_weights(w, tmp_path, split=3)
    with pytest.raises(DTypeError, match="weights"):
        calib.calibrate_weights(None, tmp_path)
    with pytest.raises(DTypeError, match="out"):
        calib.calibrate_weights(w, tmp_path, out=5)
    with pytest.raises(ArgumentError, match="data"):
        calib.calibrate_weights(w, [])
    with pytest.raises(DTypeError, match="data"):
        calib.calibrate_weights(w, [tmp_path, 3])


class _Preds:
    """What calibrate_weights reads of evaluation.Predictions."""

    def __init__(self, c, e):
        self.c, self.e = c, e
        self.num_frames = len(c)
        self.methods = {"m": ("stage1", "stage2")}

    def stage2_confidence(self, method):
        assert method == "stage2"
        return self.c, self.e


def _fake_pipeline(monkeypatch, c, e):
    class Model:
        label = "m"

    class Source:
        info = {"grid_centre": "gt"}

    monkeypatch.setattr(calib, "load_models", lambda *a, **k: [Model()])
    monkeypatch.setattr(calib, "open_source", lambda *a, **k: Source())
    monkeypatch.setattr(calib, "collect_predictions", lambda *a, **k: _Preds(c, e))


def test_calibrate_needs_two_frames(tmp_path, monkeypatch):
    """One frame: "calibration: joint 0 has 1 finite pairs"; now the frame count and the options
    that select frames. Two frames fit (one group per joint: mean confidence, mean error)."""
    from deepfuse.weights import read_weights_info, save_weights

    net, spec = _tiny_weights()
    w = save_weights(net, tmp_path / "w.safetensors", spec)
    _fake_pipeline(monkeypatch, np.full((1, 21), 0.5), np.full((1, 21), 10.0))
    from deepfuse.evaluation import EmptySelectionError  # a ValueError, exit 1 (it was an ArgumentError, 2)

    with pytest.raises(EmptySelectionError, match="1 frame to calibrate on .*need at least 2.*max-frames"):
        calib.calibrate_weights(w, tmp_path)
    c = np.tile([[0.2], [0.8]], (1, 21))
    e = np.tile([[30.0], [10.0]], (1, 21))
    _fake_pipeline(monkeypatch, c, e)
    r = calib.calibrate_weights(w, tmp_path, out=tmp_path / "new" / "c.safetensors")
    cal = read_weights_info(r["weights"]).confidence_calibration
    assert cal.pairs == 42 and cal.knots == ((0.5,),) * 21 and cal.errors == ((20.0,),) * 21
    assert read_weights_info(w).confidence_calibration is None


def _tiny_weights():
    from deepfuse.sample import InputSpec
    from deepfuse.skeleton import IMU_BONE_DIRECTION

    net = tiny_model(3)
    cfg = net.config
    spec = InputSpec(resolution=cfg.input_resolution, voxel_size=cfg.voxel_size, num_cameras=cfg.num_cameras,
                     bone_directions=IMU_BONE_DIRECTION.tolist())  # fmt: skip
    return net, spec


@pytest.mark.parametrize("kind", ["text", "truncated", "empty", "other_model"])
def test_files_that_are_not_weights_are_named(tmp_path, capsys, kind):
    """A text file, a truncated safetensors and a torch checkpoint of another network: one line
    naming the file (exit 1), no traceback, nothing written."""
    from deepfuse.weights import save_weights

    net, spec = _tiny_weights()
    good = save_weights(net, tmp_path / "good.safetensors", spec).read_bytes()
    name = "w.pt" if kind == "other_model" else "w.safetensors"
    path = tmp_path / name
    if kind == "text":
        path.write_text("these are not weights\n")
    elif kind == "truncated":
        path.write_bytes(good[: len(good) // 2])
    elif kind == "empty":
        path.write_bytes(b"")
    else:
        torch.save(torch.nn.Linear(3, 2).state_dict(), path)
    commands = [["export", str(path), "--onnx", str(tmp_path / "o.onnx")]]
    if kind != "other_model":  # calibrate takes released weights only (a .pt is refused by name)
        commands.append(["calibrate", str(path), str(tmp_path), "--out", str(tmp_path / "c.safetensors")])
    for argv in commands:
        assert cli_main(argv) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"deepfuse {argv[0]}: error: {path}: ") and "\n" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["good.safetensors", name])


# ------------------------------------------------------------------------------------------------
# export_onnx arguments and the export command
# ------------------------------------------------------------------------------------------------


class _Reached(Exception):
    """Raised in place of the export: every argument check passed."""


def _reached(*a, **k):
    raise _Reached


@pytest.fixture(scope="module")
def net():
    return tiny_model(0)


@pytest.mark.parametrize(
    "kw, err, msg",
    [(dict(batch_size=ox.MAX_BATCH + 1), ArgumentError, "batch_size"), (dict(batch_size=2.0), ArgumentError, "batch_size"),
     (dict(batch_size="2"), ArgumentError, "batch_size"), (dict(opset=18.0), ArgumentError, "opset"),
     (dict(atol=float("inf")), ArgumentError, "atol"), (dict(atol=True), ArgumentError, "atol"),
     (dict(atol="0.1"), ArgumentError, "atol"), (dict(heatmaps="no"), ArgumentError, "heatmaps"),
     (dict(verify=None), ArgumentError, "verify"), (dict(dynamic_batch=1), ArgumentError, "dynamic_batch"),
     (dict(path=None), DTypeError, "path"), (dict(path=b"m.onnx"), DTypeError, "path"),
     (dict(path="m\x00.onnx"), ArgumentError, "NUL")],
)  # fmt: skip
def test_export_arguments_are_checked_before_any_work(net, tmp_path, monkeypatch, kw, err, msg):
    """np.float32 atol and np.int64 sizes were refused as "not a number"; a string "no" for
    heatmaps was truthy; atol=inf checked nothing; path None raised a raw TypeError."""
    monkeypatch.setattr(ox, "_torch_export", _reached)
    kw = dict(kw)
    path = kw.pop("path", tmp_path / "m.onnx")
    with pytest.raises(err, match=msg):
        ox.export_onnx(net, path, **kw)
    for ok in (
        dict(atol=np.float32(0.01)),
        dict(batch_size=np.int64(2), opset=np.int64(18)),
        dict(heatmaps=np.bool_(False)),
    ):
        with pytest.raises(_Reached):
            ox.export_onnx(net, tmp_path / "m.onnx", **ok)
    assert list(tmp_path.iterdir()) == []


def test_export_refuses_nan_weights(tmp_path, monkeypatch):
    """A diverged model was exported and then failed the check as "disagrees: max |difference| nan"."""
    monkeypatch.setattr(ox, "_torch_export", _reached)
    bad = tiny_model(0)
    with torch.no_grad():
        bad.stage2.heatmap.bias[3] = float("nan")
    with pytest.raises(NonFiniteError, match=r"'stage2\.heatmap\.bias'"):
        ox.export_onnx(bad, tmp_path / "m.onnx")


def test_example_inputs_that_do_not_fit_in_memory(net, tmp_path, monkeypatch):
    """torch's allocator failure was a raw RuntimeError (the CLI printed a traceback)."""

    def no_memory(*a, **k):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:127] DefaultCPUAllocator: can't allocate memory")

    monkeypatch.setattr(torch, "rand", no_memory)
    with pytest.raises(AllocationError, match="batch_size: example inputs of batch 40000"):
        ox.export_onnx(net, tmp_path / "m.onnx", batch_size=40000, dynamic_batch=False)
    assert list(tmp_path.iterdir()) == []


def test_check_names_a_pytorch_network_that_is_not_finite(graph):
    """The check compared NaN with NaN and blamed the graph ("disagrees ... nan > atol")."""
    net, path = graph
    ref = tiny_model(0).eval()
    with torch.no_grad():
        ref.stage2.heatmap.bias.fill_(float("inf"))
    with pytest.raises(ox.OnnxExportError, match="PyTorch network itself gives a non-finite 'j2'"):
        ox._verify(ref, path, ("j1", "j2"), (1,), 1e-2)


def test_export_command_refuses_to_overwrite_its_weights(tmp_path, capsys, monkeypatch):
    import deepfuse.weights
    from deepfuse.weights import save_weights

    net, spec = _tiny_weights()
    w = save_weights(net, tmp_path / "w.safetensors", spec)
    before = w.read_bytes()

    def no_load(*a, **k):
        raise AssertionError("the weights were loaded")

    monkeypatch.setattr(deepfuse.weights, "load_weights", no_load)
    monkeypatch.chdir(tmp_path)
    for onnx, msg in [("w.safetensors", "--onnx: w.safetensors is the weights file itself"),
                      (str(tmp_path / "o.onnx"), "--batch-size: expected an integer 1..65536, got 70000")]:  # fmt: skip
        argv = ["export", str(w), "--onnx", onnx] + (["--batch-size", "70000"] if "batch" in msg else [])
        assert cli_main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"deepfuse export: error: {msg}"), err
    assert w.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["w.safetensors"]


# ------------------------------------------------------------------------------------------------
# One exported graph: written below missing folders, exported twice, the runner's inputs
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def graph(tmp_path_factory):
    """Tiny fusion graph (dynamic batch, joints only), written where two parent folders are missing."""
    net = tiny_model(0)
    path = tmp_path_factory.mktemp("graph") / "a" / "b" / "m.onnx"
    return net, ox.export_onnx(net, path, heatmaps=False)


def test_export_below_missing_folders_and_twice_to_one_file(graph, tmp_path):
    net, path = graph
    assert path.is_file() and sorted(p.name for p in path.parent.iterdir()) == ["m.onnx"]
    again = tmp_path / "m.onnx"
    again.write_bytes(path.read_bytes())
    assert ox.export_onnx(net, again, heatmaps=False, dynamic_batch=False) == again  # over an earlier export
    runner = ox.OnnxDeepFuse(again)
    assert runner.batch == 1 and sorted(p.name for p in tmp_path.iterdir()) == ["m.onnx"]
    mcv, dirs = inputs(net.config, 1, 7)
    np.testing.assert_allclose(runner(mcv, dirs)["j2"], torch_forward(net, mcv, dirs)["j2"], atol=1e-3, rtol=0)


def test_runner_refuses_junk_inputs(graph):
    net, path = graph
    runner = ox.OnnxDeepFuse(path, threads=np.int64(1))  # a numpy integer was "not a positive integer"
    mcv, dirs = (a.numpy() for a in inputs(net.config, 2, 3))
    bad = mcv.copy()
    bad[1, 0, 2, 3, 4] = np.nan
    with pytest.raises(NonFiniteError, match=r"mcv: .*nan.* at index \(1, 0, 2, 3, 4\)"):
        runner(bad, dirs)  # NaN joints came back
    bad = dirs.copy()
    bad[0, 5, 1] = np.inf
    with pytest.raises(NonFiniteError, match=r"bone_dirs: .*\(0, 5, 1\)"):
        runner(mcv, bad)  # finite joints came back, as if the IMU were missing
    for junk, name in [(mcv.astype(str), "mcv"), (mcv.astype(complex), "mcv"), (mcv.astype(object), "mcv")]:
        with pytest.raises(DTypeError, match=name):
            runner(junk, dirs)  # str: raw UFuncTypeError; complex / object: cast silently
    with pytest.raises(DTypeError, match="bone_dirs"):
        runner(mcv, dirs.astype(str))
    with pytest.raises(ShapeError, match="at least one frame"):
        runner(mcv[:0], dirs[:0])
    # bfloat16 tensors (numpy has none) run as their float32 values
    t = torch.from_numpy(dirs).bfloat16()
    np.testing.assert_array_equal(runner(mcv, t)["j2"], runner(mcv, t.float().numpy())["j2"])


def test_runner_construction_junk(graph, tmp_path):
    _, path = graph
    for providers in (["Bogus"], "CPUExecutionProvider", [3]):
        with pytest.raises(ArgumentError, match="providers"):  # onnxruntime printed a warning and used the CPU
            ox.OnnxDeepFuse(path, providers=providers)
    assert ox.OnnxDeepFuse(path, providers=["CPUExecutionProvider"]).session.get_providers() == ["CPUExecutionProvider"]
    with pytest.raises(DTypeError, match="path"):
        ox.OnnxDeepFuse(None)
    with pytest.raises(FormatError, match="got a folder"):
        ox.OnnxDeepFuse(tmp_path)  # said "no ONNX file at" a folder that exists


@pytest.mark.parametrize(
    "meta, msg",
    [("{not json", "JSONDecodeError"), ("[1, 2]", "JSON object"), ('{"num_cameras": "x"}', "invalid 'deepfuse.config'"),
     ("{}", "do not match"), ("vision", "do not match"), ("cameras", "do not match")],
)  # fmt: skip
def test_runner_names_a_file_whose_metadata_is_not_its_graph(graph, tmp_path, meta, msg):
    """Bad JSON raised a raw JSONDecodeError; ``{}`` gave the default 8-camera config to a
    2-camera graph, and a flipped vision_only a raw onnxruntime error at the first call."""
    import onnx

    net, path = graph
    cfg = net.config.to_dict()
    if meta == "vision":
        meta = json.dumps({**cfg, "vision_only": True})
    elif meta == "cameras":
        meta = json.dumps({**cfg, "num_cameras": 3})
    model = onnx.load(str(path))
    for prop in model.metadata_props:
        if prop.key == "deepfuse.config":
            prop.value = meta
    out = tmp_path / "edited.onnx"
    onnx.save(model, str(out))
    with pytest.raises(FormatError, match=msg) as exc:
        ox.OnnxDeepFuse(out)
    assert str(out) in str(exc.value)


# ------------------------------------------------------------------------------------------------
# Property: junk in -> a DeepfuseError, never another exception
# ------------------------------------------------------------------------------------------------

_DTYPES = st.sampled_from([np.float64, np.float32, np.int64, np.uint8, np.bool_, np.complex128, np.dtype("U2")])
JUNK = st.one_of(
    st.none(),
    st.booleans(),
    st.text(max_size=4),
    st.binary(max_size=4),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.complex_numbers(allow_nan=True, allow_infinity=True),
    st.lists(st.one_of(st.floats(), st.text(max_size=2), st.none()), max_size=4),
    st.lists(st.lists(st.floats(-1e3, 1e3), max_size=3), max_size=4),  # often ragged
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
    arrays(_DTYPES, array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=4)),
    arrays(np.float64, st.sampled_from([(5,), (5, 2), (0, 2), (4, 2)]), elements=st.floats(allow_nan=True, allow_infinity=True)),
    arrays(np.float32, st.sampled_from([(1, 1, 2, 2, 2), (2, 1, 3, 1, 2)])).map(torch.from_numpy),
    st.builds(object),
)  # fmt: skip

_C = np.array([[0.1, 0.4], [0.5, 0.2], [0.9, 0.7], [0.3, 0.8]])
_E = np.array([[40.0, 30.0], [20.0, 35.0], [5.0, 10.0], [30.0, 12.0]])
_H = torch.randn(1, 2, 3, 3, 3, generator=torch.Generator().manual_seed(0))
_CAL = CC.fit(_C, _E, bins=2)
_NET = tiny_model(5)
_FMT = cf.CALIBRATION_FORMAT
CALLS = {
    "heatmap_confidence": lambda x: cf.heatmap_confidence(x),
    "heatmap_confidence theta": lambda x: cf.heatmap_confidence(_H, theta=x),
    "heatmap_confidence radius": lambda x: cf.heatmap_confidence(_H, radius=x),
    "heatmap_spread": lambda x: cf.heatmap_spread(x),
    "heatmap_spread theta": lambda x: cf.heatmap_spread(_H, theta=x),
    "correlation": lambda x: cf.confidence_error_correlation(x, x),
    "correlation errors": lambda x: cf.confidence_error_correlation(_C, x),
    "binned": lambda x: cf.binned_errors(x, x),
    "binned bins": lambda x: cf.binned_errors(_C, _E, bins=x),
    "stats": lambda x: cf.expected_error_stats(x, x),
    "stats bins": lambda x: cf.expected_error_stats(_E, _E, bins=x),
    "isotonic": lambda x: cf.isotonic_decreasing(x),
    "isotonic w": lambda x: cf.isotonic_decreasing([3.0, 1.0, 2.0, 0.5, 4.0], x),
    "fit": lambda x: CC.fit(x, x),
    "fit errors": lambda x: CC.fit(_C, x),
    "fit bins": lambda x: CC.fit(_C, _E, bins=x),
    "expected_error": lambda x: _CAL.expected_error(x),
    "construct": lambda x: CC(x, x),
    "construct pairs": lambda x: CC(((0.5,),), ((1.0,),), pairs=x),
    "from_dict": lambda x: CC.from_dict(x),
    "from_dict fields": lambda x: CC.from_dict({"format": _FMT, "knots": x, "errors": x, "pairs": 1}),
    "collect max_batches": lambda x: cf.collect_confidence(_NET, [], None, "cpu", max_batches=x),
}


@pytest.mark.parametrize("call", sorted(CALLS))
@settings(deadline=None)
@given(x=JUNK)
def test_junk_gives_a_deepfuse_error(call, x):
    try:
        CALLS[call](x)
    except DeepfuseError:
        pass


EXPORT_ARGS = ("batch_size", "opset", "atol", "heatmaps", "verify", "dynamic_batch", "path")


@pytest.mark.parametrize("arg", EXPORT_ARGS)
@settings(deadline=None, max_examples=25)
@given(x=JUNK)
def test_export_junk_gives_a_deepfuse_error(net, tmp_path_factory, arg, x):
    folder = tmp_path_factory.mktemp("junk")
    kw = {"path": folder / "m.onnx", arg: x}
    with mock.patch.object(ox, "_torch_export", _reached):
        try:
            ox.export_onnx(net, **kw)
        except (DeepfuseError, _Reached):
            pass
    assert not (folder / "m.onnx").exists()


@settings(deadline=None, max_examples=25)
@given(mcv=JUNK, dirs=JUNK)
def test_runner_junk_gives_a_deepfuse_error(graph, mcv, dirs):
    runner = _runner(graph)
    try:
        runner(mcv, dirs)
    except DeepfuseError:
        pass


_RUNNERS: dict = {}


def _runner(graph):
    if graph[1] not in _RUNNERS:
        _RUNNERS[graph[1]] = ox.OnnxDeepFuse(graph[1], threads=1)
    return _RUNNERS[graph[1]]


# --- calibration rows from a dict, collect_confidence's max_batches -------------------------------


def test_calibration_rows_are_float_tuples_and_a_bad_row_is_named():
    fmt = CALIBRATION_FORMAT
    cal = ConfidenceCalibration.from_dict(
        {"format": fmt, "knots": [[0.1, np.float32(0.5), 1]], "errors": [(50, 20.0, 5)]}
    )
    assert cal.knots == ((0.1, 0.5, 1.0),) and all(type(v) is float for v in cal.knots[0])
    assert cal.errors == ((50.0, 20.0, 5.0),)
    for bad in ([[0.1, 0.5], [0.2, None]], [[0.1, 0.5], "ab"], [[0.1, 0.5], 3]):
        with pytest.raises(ArgumentError, match=r"^calibration: knots: joint 1: expected a sequence of numbers"):
            ConfidenceCalibration.from_dict({"format": fmt, "knots": bad, "errors": [[1.0, 2.0], [1.0, 2.0]]})


@pytest.mark.parametrize("bad", [-1, 2.5, "3", True])
def test_collect_confidence_max_batches_is_checked_first(bad):
    with pytest.raises(ArgumentError, match=r"^max_batches: expected None or an integer >= 0"):
        collect_confidence(None, [], None, "cpu", max_batches=bad)


def test_calibration_defaults_to_the_held_out_frames(tmp_path, tiny_capture_gt):
    """The default split is ``val`` (the held-out ends of the training sequences, which training
    never fitted): a capture of one test sequence (S4 walking2) has none, so the default refuses
    instead of fitting on whatever frames there are; ``split="all"`` calibrates on its 4 frames
    and says so in the calibration's source."""
    root, weights = tiny_capture_gt
    with pytest.raises(EmptySelectionError, match=r"no frames to calibrate on \(split 'val'"):
        calib.calibrate_weights(weights, root, out=tmp_path / "default.safetensors", progress=False)
    assert not (tmp_path / "default.safetensors").exists()
    res = calib.calibrate_weights(weights, root, out=tmp_path / "all.safetensors", split="all", progress=False)
    assert "split 'all'" in res["source"] and res["pairs"] == 4 * 21
