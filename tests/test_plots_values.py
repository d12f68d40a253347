"""deepfuse.plots: the values each plot draws (bar heights and positions, curve data, shaded
frames, axis limits, slices and scales), read back from the saved figure's artists (the
``figures`` fixture of conftest.py) and compared with hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepfuse import metrics as M
from deepfuse import plots as P

DPI = 20


def _bars(ax):
    return [p for p in ax.patches if type(p).__name__ == "Rectangle"]


def test_per_joint_bars_heights_positions_and_legend(tmp_path, figures):
    """Mapping input: each method's bars are its errors, side by side around each joint's tick
    (two methods: centres at x - 0.2 and x + 0.2, width 0.4); the legend gives the mean."""
    errs = {"a": [1.0, 2.0, 6.0], "b": [4.0, 4.0, 4.0]}
    P.plot_per_joint_errors(errs, tmp_path / "pj.png", joint_names=["x", "y", "z"], figsize=(4, 2), dpi=DPI)
    (fig,) = figures
    ax = fig.axes[0]
    bars = _bars(ax)
    assert len(bars) == 6
    got = [(round(b.get_x() + b.get_width() / 2, 6), b.get_height(), round(b.get_width(), 6)) for b in bars]
    assert got == [
        (-0.2, 1.0, 0.4),
        (0.8, 2.0, 0.4),
        (1.8, 6.0, 0.4),
        (0.2, 4.0, 0.4),
        (1.2, 4.0, 0.4),
        (2.2, 4.0, 0.4),
    ]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["a (mean 3.0)", "b (mean 4.0)"]  # the mean of 1, 2, 6 is 3 (its median 2)
    assert ax.get_ylabel() == "MPJPE (mm)"


def test_per_joint_bars_of_results_are_each_methods_own_errors(tmp_path, figures):
    """Results input: the default joint set is the first of the results (tc21: 21 bars per
    method), and each method's bars are its own mean per-joint errors (plain numpy reference)."""
    rng = np.random.default_rng(0)
    gt = rng.normal(0, 500, (6, 21, 3))
    preds = {"a": gt + rng.normal(0, 30, gt.shape), "b": gt + 5.0}
    r = M.evaluate_predictions(preds, gt, {"partial": np.zeros(6, bool)})
    assert r.joint_sets[0] == "tc21"
    P.plot_per_joint_errors(r, tmp_path / "pj.png", figsize=(6, 3), dpi=DPI)
    ax = figures[0].axes[0]
    h = np.array([b.get_height() for b in _bars(ax)])
    assert h.shape == (42,)
    ref_a = np.sqrt(((preds["a"] - gt) ** 2).sum(-1)).mean(axis=0)
    np.testing.assert_allclose(h[:21], ref_a, rtol=1e-9)
    np.testing.assert_allclose(h[21:], 5.0 * math.sqrt(3.0), rtol=1e-9)
    assert "(tc21)" in ax.get_title()


def test_sequence_errors_curves_use_the_frames_and_shade_partial_runs(tmp_path, figures):
    """Curves are drawn against ``frames`` (default 0..N-1); each run of partial frames is a band
    from half a frame step before its first to half a step after its last frame; the band's
    legend entry counts the partial frames."""
    err = np.array([5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0])
    partial = np.array([0, 1, 1, 0, 0, 1, 1, 1], bool)  # runs 1-2 and 5-7: 5 frames
    frames = np.arange(8) * 64
    P.plot_sequence_errors({"m": err}, tmp_path / "s.png", partial=partial, frames=frames, figsize=(4, 2), dpi=DPI)
    P.plot_sequence_errors(err, tmp_path / "d.png", figsize=(4, 2), dpi=DPI)
    ax, ax_default = figures[0].axes[0], figures[1].axes[0]
    (line,) = ax.lines
    np.testing.assert_array_equal(line.get_xdata(), frames)
    np.testing.assert_array_equal(line.get_ydata(), err)
    np.testing.assert_array_equal(ax_default.lines[0].get_xdata(), np.arange(8))
    spans = sorted(_xrange(p) for p in ax.patches)
    assert spans == [(64 - 32, 128 + 32), (320 - 32, 448 + 32)]
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels[0] == "partial frames (5)"


def _xrange(patch) -> tuple[float, float]:
    """(x min, x max) in data coordinates of an axvspan patch (a Rectangle, x in data units)."""
    return (round(patch.get_x(), 6), round(patch.get_x() + patch.get_width(), 6))


def test_skeleton_panels_have_equal_scales_around_the_poses_and_per_frame_errors(tmp_path, figures):
    """Each panel spans the poses' largest extent (x 1.05) on every axis around their middle; the
    title gives each prediction's mean joint error on that panel's frame."""
    gt = np.zeros((3, 3, 3))
    gt[:, 1] = [1000.0, 100.0, 0.0]
    gt[:, 2] = [0.0, 0.0, 2000.0]
    gt[1] += [500.0, 0.0, 0.0]
    gt[2] += [0.0, 3000.0, 0.0]  # frames differ: an error against another frame would be large
    pred = gt + [0.0, 0.0, 10.0]  # 10 mm off on every joint of every frame
    P.plot_skeletons(gt[:1], {"p": pred[:1]}, tmp_path / "one.png", parents=(-1, 0, 0), panel_size=2.0, dpi=DPI)
    ax = figures[0].axes[0]
    # x 0..1000 (mid 500), y 0..100 (mid 50), z 0..2010 (pred 10 mm up, mid 1005); half = 0.5 * 2010 * 1.05
    half = 0.5 * 2010.0 * 1.05
    for got, mid in ((ax.get_xlim(), 500.0), (ax.get_ylim(), 50.0), (ax.get_zlim(), 1005.0)):
        assert got == pytest.approx((mid - half, mid + half))
    P.plot_skeletons(gt, {"p": pred}, tmp_path / "all.png", frames=[1, 2], parents=(-1, 0, 0), panel_size=2.0,
                     dpi=DPI)  # fmt: skip
    titles = [a.get_title() for a in figures[1].axes]
    assert titles == ["frame 1\np: 10 mm", "frame 2\np: 10 mm"]


def _mcv_case():
    rng = np.random.default_rng(1)
    mcv = rng.random((2, 4, 4, 4)).astype(np.float32)
    mattes = [np.eye(6, 8, dtype=bool), np.ones((5, 7), bool)]
    return mattes, mcv


def test_mcv_slices_show_the_mid_slice_and_the_max_over_z(tmp_path, figures):
    """Row 1: the matte; row 2: the z-slice R // 2 of each channel; row 3: the maximum over z;
    each drawn transposed with origin lower (grid x to the right, grid y up) over the voxel edges
    in grid-local mm; a bool matte is drawn on a 0..1 grey scale; the z-slice names its height."""
    mattes, mcv = _mcv_case()
    P.plot_mcv_slices(mattes, mcv, tmp_path / "m.png", voxel_size=10.0, panel_size=1.0, dpi=DPI)
    axes = figures[0].axes
    k = 2
    for c in range(k):
        top, mid, mx = axes[c], axes[k + c], axes[2 * k + c]
        assert top.images[0].get_clim() == (0.0, 1.0)
        np.testing.assert_array_equal(mid.images[0].get_array(), mcv[c][:, :, 2].T)
        np.testing.assert_array_equal(mx.images[0].get_array(), mcv[c].max(axis=2).T)
        assert mid.images[0].origin == "lower"
        assert mid.images[0].get_extent() == pytest.approx([-20.0, 20.0, -20.0, 20.0])
        # slice 2 of 4 has its centre (2 - 1.5) * 10 = +5 mm from the grid centre
        assert mid.get_title() == f"cam{c + 1}: z = +5 mm"


def test_training_curves_data_scales_and_labels(tmp_path, figures):
    """Curves are drawn against each record's ``x`` (a record without it at its position), NaN
    values left out; ``x`` is no panel; auto log scale for loss and lr, never with a value <= 0,
    a shared panel only when all its keys are; a panel's title gives the last value."""
    recs = [{"step": 0, "loss": 8.0, "lr": 1e-3, "val_mpjpe": 50.0, "gap": 0.0},
            {"step": 10, "loss": float("nan"), "lr": 1e-3, "gap": 1.0},
            {"step": 20, "loss": 2.0, "lr": 1e-4, "val_mpjpe": 40.0, "gap": 2.0},
            {"loss": 1.0}]  # fmt: skip
    P.plot_training_curves(recs, tmp_path / "t.png", panel_size=(2, 2), dpi=DPI)
    axes = figures[0].axes
    assert [a.get_xlabel() for a in axes] == ["step"] * 4  # loss, lr, val_mpjpe, gap: no "step" panel
    loss, lr, val, gap = axes
    np.testing.assert_array_equal(loss.lines[0].get_xdata(), [0.0, 20.0, 3.0])  # no step: position 3
    np.testing.assert_array_equal(loss.lines[0].get_ydata(), [8.0, 2.0, 1.0])
    assert loss.get_title() == "loss (last 1)"
    assert [a.get_yscale() for a in axes] == ["log", "log", "linear", "linear"]
    # a loss that reaches 0 cannot be drawn on a log axis; a shared panel of loss and val_mpjpe is linear
    recs0 = [{"step": 0, "loss": 1.0}, {"step": 1, "loss": 0.0}]
    P.plot_training_curves(recs0, tmp_path / "z.png", panel_size=(2, 2), dpi=DPI)
    P.plot_training_curves(recs, tmp_path / "s.png", keys=[("loss", "val_mpjpe")], panel_size=(2, 2), dpi=DPI)
    assert figures[1].axes[0].get_yscale() == "linear"
    assert figures[2].axes[0].get_yscale() == "linear"
    # logy as one key's name: that key only
    P.plot_training_curves(recs, tmp_path / "k.png", keys=["loss", "gap"], logy="loss", panel_size=(2, 2), dpi=DPI)
    assert [a.get_yscale() for a in figures[3].axes] == ["log", "linear"]


@pytest.mark.parametrize(("key", "label"), [("latency_ms", "latency (ms)"), ("depth_mm", "depth (mm)"),
                                            ("frames_per_s", "frames (per second)"), ("lr", "learning rate"),
                                            ("val_pa_mpjpe", "PA-MPJPE (mm)"), ("other", "other")])  # fmt: skip
def test_quantity_labels_carry_the_unit_of_the_name(key, label):
    """The y label of a logged quantity gives the unit its name's suffix says."""
    assert P._quantity_label(key) == label
