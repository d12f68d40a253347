"""What a new user's walkthrough found in the pictures: videos at the wrong frame rate, crops that
cut the body off, legends over the data, clipped axis labels, axes without units.

Each test checks a figure or video against an independent reference: the camera projection of
known points, the exact frame rate asked for, the pixel boxes of matplotlib's own layout.
"""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np
import pytest

from deepfuse import plots as P
from deepfuse import render
from deepfuse.errors import ArgumentError, DTypeError
from deepfuse.synth.studio import make_cameras

DPI = 40


def _box(artist, fig):
    return artist.get_window_extent(fig.canvas.get_renderer())


# --- videos --------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("fps", "rate"), [(60 / 7, Fraction(60, 7)), (0.4, Fraction(2, 5)), (50 / 64, Fraction(25, 32))]
)
def test_video_keeps_the_exact_frame_rate(tmp_path, fps, rate):
    # `deepfuse predict --stride 7 --render` on a 60 Hz capture: 8.571 Hz, which was written as 9;
    # below 0.5 Hz (Human3.6M's 50 Hz at a stride of 128) the stream got 0 and the encoder's 24.
    cams = [c.scaled(0.05) for c in make_cameras(0, 2)]
    pose = np.zeros((3, 21, 3)) + [0.0, 0.0, 1000.0]
    out = render.render_sequence(tmp_path / "v.mp4", None, cams, pose, cameras_to_show=(0,), fps=fps, panel_height=32)
    with av.open(str(out)) as c:
        st = c.streams.video[0]
        assert st.average_rate == rate
        assert len(list(c.decode(video=0))) == 3


@pytest.mark.parametrize("fps", [0.0, -1.0, 1e12, float("nan"), "fast", True])
def test_video_frame_rate_out_of_range_is_an_argument_error(tmp_path, fps):
    # 1e12 used to end in "no usable video encoder", a RuntimeError that blamed the PyAV build
    cams = [c.scaled(0.05) for c in make_cameras(0, 2)]
    with pytest.raises(ArgumentError, match="fps"):
        render.render_sequence(tmp_path / "v.mp4", None, cams, np.zeros((2, 21, 3)), fps=fps)
    assert list(tmp_path.iterdir()) == []


def test_crop_shows_the_silhouette_around_a_prediction_off_the_body(tmp_path):
    """An untrained model's joints collapse to a point near the hips: the crop of `deepfuse
    predict --render` (no ground truth) used to frame that point alone (H/4 rows), cutting off the
    head and the feet of the matte under it. The crop must hold the whole standing body,
    0.5 x 0.4 x 1.8 m around the prediction."""
    cams = [c.scaled(0.25) for c in make_cameras(0, 4)]  # 480 x 270, ~5 m from the stage centre
    centre = np.array([300.0, -200.0, 900.0])
    pred = np.repeat((centre + np.random.default_rng(0).uniform(-30, 30, (21, 3)))[None], 5, axis=0)
    r = render.SkeletonRenderer(cams, (0, 1, 2, 3), scene=pred, body_box=True)
    lo, hi = centre + [-250.0, -200.0, -900.0], centre + [250.0, 200.0, 900.0]
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    for cam, (x0, y0, w, h) in zip(cams, r._crops):
        uv = cam.project(corners)
        assert np.all((uv[:, 0] >= x0) & (uv[:, 0] <= x0 + w - 1)), (cam.name, uv[:, 0], x0, w)
        assert np.all((uv[:, 1] >= y0) & (uv[:, 1] <= y0 + h - 1)), (cam.name, uv[:, 1], y0, h)
    # the videos are laid out so: frames of the size of that renderer
    out = render.render_sequence(tmp_path / "v.mp4", None, cams, pred, fps=60)
    with av.open(str(out)) as c:
        frame = next(iter(c.decode(video=0))).to_ndarray(format="rgb24")
    assert (frame.shape[1], frame.shape[0]) == r.size


# --- figures -------------------------------------------------------------------------------------


def _errors(n=40):
    t = np.arange(n)
    return {"stage 1": 60 + 5 * np.sin(t / 3), "stage 2": 40 + 5 * np.cos(t / 3), "grid centre": 190 + 0 * t}


def test_sequence_legend_does_not_cover_the_curves(tmp_path, figures):
    # the highest curve ran under the legend in the upper right corner of the axes
    partial = np.zeros(40, bool)
    partial[15:30] = True
    P.plot_sequence_errors(_errors(), tmp_path / "s.png", partial=partial, dpi=DPI)
    (fig,) = figures
    ax = fig.axes[0]
    assert _box(ax.get_legend(), fig).x0 >= _box(ax, fig).x1


def test_per_joint_legend_does_not_cover_the_bars(tmp_path, figures):
    errs = {"vision": np.full(21, 80.0), "fusion": np.full(21, 75.0)}  # every bar reaches the top
    P.plot_per_joint_errors(errs, tmp_path / "pj.png", dpi=DPI)
    (fig,) = figures
    ax = fig.axes[0]
    assert _box(ax.get_legend(), fig).x0 >= _box(ax, fig).x1
    assert ax.get_ylabel() == "MPJPE (mm)"


def test_skeleton_panels_keep_their_labels_and_give_errors_under_custom_titles(tmp_path, figures):
    rng = np.random.default_rng(0)
    gt = np.array([0.0, 0.0, 900.0]) + rng.uniform(-300, 300, (3, 21, 3))
    pred = gt + [30.0, 40.0, 0.0]  # every joint 50 mm off
    P.plot_skeletons(gt, {"fusion": pred}, tmp_path / "sk.png", titles=["a", "b", "c"], dpi=DPI)
    (fig,) = figures
    renderer = fig.canvas.get_renderer()
    width = fig.bbox.width
    cells = [ax.get_position().x1 * width for ax in fig.axes]
    for ax, right in zip(fig.axes, cells):
        # the z label, right of the box, ran under the next panel (and off the last one)
        assert ax.zaxis.label.get_window_extent(renderer).x1 <= right + 1
        assert ax.get_title().splitlines()[1] == "fusion: 50 mm"
    assert [ax.get_title().splitlines()[0] for ax in fig.axes] == ["a", "b", "c"]
    (legend,) = fig.legends  # one legend for the figure, above the panels, none inside one
    assert [t.get_text() for t in legend.get_texts()] == ["ground truth", "fusion"]
    assert all(ax.get_legend() is None for ax in fig.axes)


def test_skeleton_error_lines_wrap_between_entries():
    assert P._pack(["vision only: 59", "fusion: 43", "fusion (no Random Shut): 54"], " mm", 30) == [
        "vision only: 59  fusion: 43",
        "fusion (no Random Shut): 54 mm",
    ]
    assert P._pack(["stage 1: 59", "stage 2: 43"], " mm", 54) == ["stage 1: 59  stage 2: 43 mm"]


def _records():
    recs = [{"step": s, "loss": 5.0 / (1 + s), "train_mpjpe_stage2": 300.0 - s, "lr": 1e-3, "samples_per_s": 12.0}
            for s in range(1, 25, 3)]  # fmt: skip
    recs += [{"step": s, "epoch": s // 12, "val_mpjpe_stage1": 400.0 - 3 * s, "val_mpjpe_stage2": 400.0 - 5 * s}
             for s in (0, 12, 24)]  # fmt: skip
    return recs


def test_training_curves_have_units_and_shared_panels(tmp_path, figures):
    keys = ["loss", ("train_mpjpe_stage2", "val_mpjpe_stage1", "val_mpjpe_stage2"), "lr", "samples_per_s"]
    P.plot_training_curves(_records(), tmp_path / "t.png", keys=keys, dpi=DPI)
    (fig,) = figures
    assert [ax.get_ylabel() for ax in fig.axes] == ["loss", "MPJPE (mm)", "learning rate", "samples/s"]
    shared = fig.axes[1]
    assert [line.get_label() for line in shared.get_lines()] == [
        "train_mpjpe_stage2 (last 278)",  # 300 - 22 at the last step, 22
        "val_mpjpe_stage1 (last 328)",
        "val_mpjpe_stage2 (last 280)",
    ]
    assert len(shared.get_legend().get_texts()) == 3
    assert [ax.get_yscale() for ax in fig.axes] == ["log", "linear", "log", "linear"]


def test_training_curves_log_keys_from_an_iterator_apply_to_every_panel(tmp_path, figures):
    # the key collection was read once per panel: a generator was spent after the first
    P.plot_training_curves(_records(), tmp_path / "t.png", keys=["loss", "train_mpjpe_stage2", "lr"],
                           logy=(k for k in ("train_mpjpe_stage2", "lr")), dpi=DPI)  # fmt: skip
    P.plot_training_curves(_records(), tmp_path / "u.png", keys=["loss", "lr"], logy="lr", dpi=DPI)
    assert [ax.get_yscale() for ax in figures[0].axes] == ["linear", "log", "log"]
    assert [ax.get_yscale() for ax in figures[1].axes] == ["linear", "log"]  # one key, not its letters


def test_training_curve_labels_from_the_key_names(tmp_path):
    assert P._quantity_label("val_pa_mpjpe_stage2") == "PA-MPJPE (mm)"
    assert P._quantity_label("val_baseline_grid_centre") == "MPJPE (mm)"
    assert P._quantity_label("decode_ms") == "decode (ms)"
    assert P._quantity_label("frames_per_s") == "frames (per second)"
    assert P._quantity_label("grad_norm") == "grad_norm"
    with pytest.raises(ArgumentError, match=r"keys\[1\]"):
        P.plot_training_curves(_records(), tmp_path / "never.png", keys=["loss", ()])
    with pytest.raises(DTypeError, match="ylabels"):
        P.plot_training_curves(_records(), tmp_path / "never.png", ylabels=["mm"])


def test_training_curves_take_one_key_and_own_labels(tmp_path, figures):
    P.plot_training_curves(_records(), tmp_path / "t.png", keys="loss", ylabels={"loss": "loss (m^2)"}, dpi=DPI)
    (fig,) = figures
    assert len(fig.axes) == 1 and fig.axes[0].get_ylabel() == "loss (m^2)"  # not a panel per letter


def test_mcv_slices_in_grid_millimetres_with_the_hull_scale(tmp_path, figures):
    k, r, s = 2, 16, 35.0
    mcv = np.zeros((k, r, r, r), np.uint8)
    mcv[:, 4:12, 6:10, :] = 1
    mattes = np.zeros((k, 30, 40), np.uint8)
    mattes[:, 5:25, 15:25] = 255
    P.plot_mcv_slices(mattes, mcv, tmp_path / "m.png", hull=mcv.min(axis=0), voxel_size=s, title="S1 walking2 frame 0",
                      dpi=DPI)  # fmt: skip
    (fig,) = figures
    slices = [ax for ax in fig.axes if ax.get_images() and ax.get_title().endswith("mm")]
    assert len(slices) == k + 1  # the z-slice row of both cameras and the hull
    # voxel i spans (i - R/2) s .. (i + 1 - R/2) s: the grid is 560 mm a side, centred on 0
    assert all(ax.get_images()[0].get_extent() == [-280.0, 280.0, -280.0, 280.0] for ax in slices)
    assert slices[0].get_title() == "cam1: z = +18 mm"  # slice 8 of 16: (8 - 7.5) * 35 mm
    assert fig.axes[0].get_ylabel() == "" and slices[0].get_ylabel() == "grid y (mm)"
    colorbars = [ax for ax in fig.axes if ax.get_label() == "<colorbar>"]
    assert len(colorbars) == 1 and "hull" in colorbars[0].get_ylabel()
    assert fig.get_suptitle() == "S1 walking2 frame 0"


def test_training_curves_tick_whole_steps(tmp_path, figures):
    # two validations, at steps 0 and 2 (a --tiny run): the axis was ticked at 0.25, 0.5, ...
    P.plot_training_curves([{"step": 0, "val_mpjpe_stage2": 445.0}, {"step": 2, "val_mpjpe_stage2": 407.0}],
                           tmp_path / "t.png", dpi=DPI)  # fmt: skip
    ticks = figures[0].axes[0].get_xticks()
    assert len(ticks) >= 2 and all(float(t).is_integer() for t in ticks)
    P.plot_training_curves([{"t": 0.5, "loss": 1.0}, {"t": 0.75, "loss": 0.5}], tmp_path / "u.png", x="t", dpi=DPI)
    assert not all(float(t).is_integer() for t in figures[1].axes[0].get_xticks())  # fractional x keeps its ticks
