"""What a new user's walkthrough found in the reports (README, "From the command line, step by
step"): evaluation tables that pooled two grid centrings, an MCV figure without scale or title,
training curves on separate scales with a unit-less loss, a final line printed twice, epochs
counted from 0, a warning per stream for an expected mismatch, binned curves drawn at the bin
centres, invisible legend markers, a silent export that created folders, options named twice in
one message, a Table 2 report that described TotalCapture, and a progress bar that disagreed with
the summary.

Every number is checked against an independent reference: numpy on the predictions themselves,
the seeded generator's own draws, onnxruntime run here against PyTorch, matplotlib's artists.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
from types import SimpleNamespace

import numpy as np
import pytest

from deepfuse import plots as P
from deepfuse.errors import ArgumentError
from deepfuse.sample import Sample

DPI = 40


# ------------------------------------------------------------------------------------------------
# 1. evaluation: one block per grid-centring mode
# ------------------------------------------------------------------------------------------------

MODES = ("hull", "gt")
N_FRAMES = 6  # per mode: S1 walking2 frames 0-2 and S4 walking2 frames 0-2


def _predictions():
    """Hand-made :class:`Predictions` of 6 frames x 2 centrings: the ``gt`` centring's stage 2
    is 10x further off than the ``hull`` one's, so a pooled figure is far from either."""
    from deepfuse.evaluation import Predictions

    rng = np.random.default_rng(7)
    preds = Predictions({"fusion": ("stage1", "stage2")})
    frames = [(s, f) for s in (1, 4) for f in range(3)]
    gt = rng.normal(0.0, 300.0, (len(frames), 21, 3)) + [0.0, 0.0, 1000.0]
    offsets = {"hull": 5.0, "gt": 50.0}
    for mode in MODES:
        samples = [
            Sample(s, "walking2", f, joints=gt[i], partial=f == 0, seen=s == 1) for i, (s, f) in enumerate(frames)
        ]
        noise = rng.normal(0.0, offsets[mode], gt.shape)
        out = {"stage1": gt + 2 * noise, "stage2": gt + noise, "grid_centre": np.repeat(gt[:, :1], 21, axis=1)}
        preds.add(out, samples, gt[:, 0], mode, "all", "src", {"stage2": np.full((len(frames), 21), 0.5)})
        preds.num_frames += len(frames)
    preds.data.append({"path": "src"})
    return preds


def _mpjpe(p, g):
    return float(np.linalg.norm(p - g, axis=-1).mean())


def test_each_centring_is_scored_on_its_own_frames():
    from deepfuse.evaluation import centre_modes, score, score_by_centre

    preds = _predictions()
    arr = preds.arrays()
    by = score_by_centre(preds)
    assert list(by) == centre_modes(preds) == ["hull", "gt"]  # the order given, not sorted
    for mode, res in by.items():
        rows = arr["grid_centre"] == mode
        assert res.meta["num_frames"] == N_FRAMES and res.meta["grid_centre"] == mode
        for method in ("stage1", "stage2"):
            want = _mpjpe(arr[f"pred_{method}"][rows], arr["gt"][rows])
            assert res.value(method, "tc21", "mpjpe") == pytest.approx(want, rel=1e-12)
            assert res.get(method, "tc21", "mpjpe").count == N_FRAMES
        s1 = rows & (arr["subject"] == "S1")
        assert res.groups("subject", "stage2", "tc21")["S1"].value == pytest.approx(
            _mpjpe(arr["pred_stage2"][s1], arr["gt"][s1]), rel=1e-12
        )
        assert res.groups("subject", "stage2", "tc21")["S1"].count == 3
    # the pooled table (metrics.json) mixes them: neither mode's figure, twice the frames
    pooled = score(preds)
    assert pooled.meta["grid_centre"] == "mixed(gt,hull)" and pooled.meta["num_frames"] == 2 * N_FRAMES
    assert by["hull"].value("stage2") < pooled.value("stage2") < by["gt"].value("stage2")


def test_one_centring_keeps_the_report_it_had():
    from deepfuse.evaluation import Predictions, format_results, score, score_by_centre
    from deepfuse.metrics import format_table

    both = _predictions()
    keep = np.asarray(both.meta["grid_centre"]) == "hull"
    one = Predictions(both.methods)
    idx = np.flatnonzero(keep)
    samples = [Sample(both.meta["subject"][i], both.meta["sequence"][i], both.meta["frame"][i],
                      joints=np.concatenate(both.gt)[i], partial=both.meta["partial"][i], seen=both.meta["seen"][i])
               for i in idx]  # fmt: skip
    one.add({k: np.concatenate(v)[idx] for k, v in both.pred.items()}, samples, np.zeros((idx.size, 3)), "hull",
            "all", "src")  # fmt: skip
    one.num_frames = idx.size
    res = score(one)
    by = score_by_centre(one)
    assert list(by) == ["hull"] and by["hull"] == res
    assert format_results(res, by) == format_table(res, per_joint=False)
    assert format_results(res, by, groups=False) == format_table(res, groups=False)
    # and the per-mode block of two modes is the one-mode table of the same frames
    assert score_by_centre(both)["hull"].rows == res.rows


def test_the_report_has_one_block_per_centring(tmp_path):
    from deepfuse.evaluation import score, score_by_centre, write_reports

    preds = _predictions()
    res = score(preds)
    models = [SimpleNamespace(label="fusion", path="w.safetensors")]
    files = write_reports(res, preds, models, tmp_path, plots=True)
    text = (tmp_path / "report.md").read_text()
    by = score_by_centre(preds)
    assert "mixed(" not in text and f"(n={2 * N_FRAMES})" not in text
    assert text.count("### Overall\n") == 2 and "## Grid centre hull" in text and "## Grid centre gt" in text
    assert text.index("## Grid centre hull") < text.index("## Grid centre gt")
    for mode in MODES:
        block = text.split(f"## Grid centre {mode}\n")[1].split("## Grid centre")[0]
        assert f"Grid centre: **{mode}** · stride: 1 · frames: {N_FRAMES} ·" in block
        row = next(ln for ln in block.splitlines() if ln.startswith("| stage2 |"))
        assert row.split("|")[2].strip() == f"{by[mode].value('stage2'):.1f}"
        assert "S1 (n=3)" in block  # breakdowns of this mode's frames alone
    side = text.split("### Overall by grid centre")[1].split("##")[0]
    assert f"hull (n={N_FRAMES})" in side and f"gt (n={N_FRAMES})" in side
    # per-joint figures per mode, no pooled one
    for js in ("tc21", "tc16"):
        assert not (tmp_path / f"per_joint_{js}.png").exists()
        for mode in MODES:
            assert files[f"per_joint_{js}_{mode}"] == str(tmp_path / f"per_joint_{js}_{mode}.png")
            assert (tmp_path / f"per_joint_{js}_{mode}.png").is_file()
    assert "plots_error" not in files


def test_per_joint_figures_show_each_modes_errors(tmp_path, figures):
    from deepfuse.evaluation import score, write_reports

    preds = _predictions()
    arr = preds.arrays()
    write_reports(score(preds), preds, [SimpleNamespace(label="fusion", path="w")], tmp_path, plots=True)
    # the first figures are per_joint_tc21_hull, per_joint_tc21_gt: bars of stage 2 = numpy's per-joint mean
    for fig, mode in zip(figures[:2], MODES):
        ax = fig.axes[0]
        assert ax.get_title().endswith(f"grid centre: {mode}")
        rows = arr["grid_centre"] == mode
        want = np.linalg.norm(arr["pred_stage2"][rows] - arr["gt"][rows], axis=-1).mean(axis=0)
        stage2 = [c for c in ax.containers if c.get_label().startswith("stage2")][0]
        np.testing.assert_allclose([b.get_height() for b in stage2], want, rtol=1e-12)


def test_evaluate_cli_prints_one_block_per_centring_and_the_real_frame_count(monkeypatch, capsys):
    import deepfuse.evaluation as E
    from deepfuse.cli import main

    preds = _predictions()
    res = E.score(preds)
    rep = E.EvalReport(res, {"json": "ev/metrics.json"}, preds.num_frames, 1.0, by_centre=E.score_by_centre(preds))
    seen = {}

    def fake(*a, **k):
        seen.update(k)
        return rep

    monkeypatch.setattr(E, "evaluate_weights", fake)
    assert main(["evaluate", "w.safetensors", "data", "--center", "hull,gt", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert seen["center"] == "hull,gt"
    assert "mixed(" not in out and out.count("### Overall\n") == 2
    assert f"frames: {N_FRAMES} ·" in out and f"frames: {2 * N_FRAMES}" not in out
    assert out.strip().splitlines()[-1] == f"{N_FRAMES} frames x 2 grid centrings (hull, gt) in 1.0 s; files in ev"
    assert rep.frames_per_centre == N_FRAMES and rep.centre_modes == ["hull", "gt"]


# ------------------------------------------------------------------------------------------------
# 2. the MCV figure; repeated reader notes
# ------------------------------------------------------------------------------------------------


def test_mcv_figure_has_mm_axes_and_says_what_it_shows(tmp_path, figures):
    from deepfuse.evaluation import _plot_mcv

    r, vs = 8, 35.0
    mcv = np.zeros((2, r, r, r), dtype=np.float32)
    mcv[:, 2:5, 3:6, :] = 1.0
    s = Sample(4, "walking2", 17, mattes=np.zeros((2, 6, 8), np.uint8), mcv=mcv, center=[100.4, -250.0, 900.0],
               center_mode="hull")  # fmt: skip
    files = _plot_mcv({"sample": s, "voxel_size": vs}, None, tmp_path)
    assert files == {"mcv_slices": str(tmp_path / "mcv_slices.png")}
    fig = figures[-1]
    assert fig.get_suptitle() == "S4 walking2 frame 17: 8^3 voxels of 35 mm, hull centre at (100, -250, 900) mm"
    half = 0.5 * r * vs  # the slices' axes in grid-local mm, 0 at the grid centre
    extents = {tuple(im.get_extent()) for ax in fig.axes for im in ax.images if im.get_extent()[1] > 10}
    assert extents == {(-half, half, -half, half)}
    assert any(ax.get_xlabel() == "grid x (mm)" for ax in fig.axes)


def test_repeated_reader_notes_are_logged_once(caplog):
    from deepfuse.evaluation import _READER_LOGGERS, _repeats_silenced

    lg = logging.getLogger("deepfuse.data.totalcapture")
    with caplog.at_level(logging.DEBUG, logger="deepfuse"):
        with _repeats_silenced(_READER_LOGGERS):
            for _ in range(3):
                lg.warning("S1 walking2: frame counts differ (imu=6, cam1=5); truncated to 5")
            lg.warning("S4 walking2: frame counts differ (imu=6, cam1=5); truncated to 5")
        lg.warning("S1 walking2: frame counts differ (imu=6, cam1=5); truncated to 5")  # outside: logged again
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs.count("S1 walking2: frame counts differ (imu=6, cam1=5); truncated to 5") == 2
    assert len(msgs) == 3 and not lg.filters


# ------------------------------------------------------------------------------------------------
# 4. and 9.: a tiny synthetic capture with the deliberate frame-count mismatch
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mismatch_capture(tmp_path_factory):
    """S1 walking1, 4 frames, seed 0: the seeded mismatch gives vicon +2, IMU +2, mattes +1 frames.
    Returns (root, summary, the progress bar's total, the bar's updates)."""
    import tqdm.auto

    from deepfuse.synth import generate

    bars = []

    class Bar:
        def __init__(self, total=None, **kw):
            self.total, self.n = total, 0
            bars.append(self)

        def update(self, n=1):
            self.n += n

        def close(self):
            pass

    root = tmp_path_factory.mktemp("mismatch") / "tc"
    mp = pytest.MonkeyPatch()
    mp.setattr(tqdm.auto, "tqdm", Bar)
    try:
        summary = generate(root, subjects=(1,), sequences={1: ["walking1"]}, frames=4, seed=0, render_scale=0.0625,
                           progress=True, workers=1)  # fmt: skip
    finally:
        mp.undo()
    (bar,) = bars
    return root, summary, bar.total, bar.n


def test_synth_progress_counts_the_frames_the_summary_counts(mismatch_capture):
    root, summary, total, done = mismatch_capture
    truth = np.load(root / "_synth_truth" / "S1" / "walking1.npz")
    counts = dict(zip(truth["num_frames_names"].tolist(), truth["num_frames"].tolist()))
    assert counts["mattes"] != 4  # the mismatch is there: the frames written are not --frames
    assert total == done == summary["frames"] == counts["mattes"]


def test_expected_mismatch_logs_one_warning_and_the_streams_at_debug(mismatch_capture, caplog):
    from deepfuse.data import TotalCapture

    root, *_ = mismatch_capture
    with caplog.at_level(logging.DEBUG, logger="deepfuse.data.totalcapture"):
        seq = TotalCapture(root).open(1, "walking1")
        n = seq.num_frames
    counts = seq.frame_counts
    assert n == min(counts.values()) < max(counts.values())
    recs = [r for r in caplog.records if r.name == "deepfuse.data.totalcapture"]
    warn = [r.getMessage() for r in recs if r.levelno == logging.WARNING]
    debug = [r.getMessage() for r in recs if r.levelno == logging.DEBUG]
    assert warn == [f"S1 walking1: frame counts differ ({', '.join(f'{k}={v}' for k, v in counts.items())}); "
                    f"truncated to {n}"]  # fmt: skip
    short = [k for k, v in counts.items() if v < max(counts.values())]
    assert len(debug) == len(short) > 1 and all("fewer than the longest stream" in m for m in debug)
    assert len(seq.mismatches) == 1 + len(short)  # the record keeps every note


def test_a_stream_that_looks_truncated_is_still_a_warning(mismatch_capture, tmp_path, caplog):
    """A stream far shorter than the others (under 90 %, more than 10 frames) may be a cut file:
    its line stays a warning."""
    import shutil

    from deepfuse.data import TotalCapture

    root, *_ = mismatch_capture
    copy = tmp_path / "tc"
    shutil.copytree(root, copy)
    gt = next(copy.glob("**/gt_skel_gbl_pos.txt"))
    lines = gt.read_text().splitlines()
    extra = "\n".join([lines[-1]] * 20)  # the ground truth 20 frames longer than the rest
    gt.write_text("\n".join(lines) + "\n" + extra + "\n")
    with caplog.at_level(logging.DEBUG, logger="deepfuse.data.totalcapture"):
        TotalCapture(copy).open(1, "walking1").num_frames  # noqa: B018
    warn = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("truncated file?" in m for m in warn) and any("frame counts differ" in m for m in warn)


# ------------------------------------------------------------------------------------------------
# 3. training: curves, the last line, epochs counted from 1
# ------------------------------------------------------------------------------------------------


def test_curve_panels_put_the_mpjpe_on_one_scale():
    from deepfuse.train import _curve_keys

    recs = [{"step": 1, "loss": 2.0, "train_mpjpe_stage2": 300.0, "lr": 1e-3, "samples_per_s": 5.0},
            {"step": 2, "val_mpjpe_stage1": 350.0, "val_mpjpe_stage2": 290.0}]  # fmt: skip
    assert _curve_keys(recs) == ["loss", ("train_mpjpe_stage2", "val_mpjpe_stage1", "val_mpjpe_stage2"), "lr",
                                 "samples_per_s"]  # fmt: skip
    assert _curve_keys([{"step": 1, "loss": 1.0, "train_mpjpe_stage2": 3.0}]) == ["loss", "train_mpjpe_stage2"]


@pytest.mark.parametrize(
    ("kw", "label"),
    [({}, "loss (m², sum of squared joint errors)"), ({"loss_scale": 1.0}, "loss (mm², sum of squared joint errors)"),
     ({"loss_scale": 1e-3}, "loss (0.001 mm², sum of squared joint errors)"),
     ({"head": "hard"}, "loss (heatmap MSE, both stages)")],
)  # fmt: skip
def test_loss_label_states_its_unit(kw, label):
    from deepfuse.model import DeepFuseConfig
    from deepfuse.train import _loss_label

    assert _loss_label(DeepFuseConfig(**kw)) == label


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """A micro run stopped by train.max_steps=3 inside its first epoch (4 steps/epoch), with
    validation: (summary, log lines, the figures saved)."""
    from deepfuse.data.torch_data import MemoryShards, ShardTorchDataset
    from deepfuse.train import train
    from test_train import micro_config, tiny_capture

    _, tr, va = tiny_capture(str(tmp_path_factory.getbasetemp() / "tiny_capture"))
    data = (ShardTorchDataset(MemoryShards(tr.items[:16], tr.meta), seed=2),
            ShardTorchDataset(MemoryShards(va.items[:4], va.meta), train=False))  # fmt: skip
    lines, kept = [], []
    mp = pytest.MonkeyPatch()
    save = P._save
    mp.setattr(P, "_save", lambda fig, path, dpi: (kept.append(fig), save(fig, path, dpi))[1])
    try:
        out = tmp_path_factory.mktemp("stopped") / "run"
        summary = train(micro_config(max_steps=3, epochs=2), out_dir=out, datasets=data, resume=False, log=lines.append)
    finally:
        mp.undo()
    return summary, lines, kept


def test_a_stop_inside_the_first_epoch_is_epoch_1(stopped_run):
    from deepfuse.weights import load_weights

    summary, lines, _ = stopped_run
    assert summary["global_step"] == 3 and summary["epochs_done"] == 0  # 3 of the first epoch's 4 steps
    assert summary["best"]["epoch"] == 1 and summary["best"]["global_step"] == 3
    for name in ("best", "model"):
        assert load_weights(f"{summary['out_dir']}/{name}.safetensors")[1].extra["epoch"] == 1
    (done,) = [ln for ln in lines if ln.startswith("done: ")]
    assert "(epoch 1, chosen on split" in done and "(epoch 0" not in done


def test_the_last_line_says_everything_once(stopped_run):
    summary, lines, _ = stopped_run
    v = summary["val"]
    assert lines[-1].startswith("done: 3 steps in ")
    assert (f"val MPJPE stage 1 {v['mpjpe_stage1']:.1f} mm, stage 2 {v['mpjpe_stage2']:.1f} mm "
            f"(grid-centre baseline {v['baseline_grid_centre']:.1f} mm)") in lines[-1]  # fmt: skip
    assert f"final weights {summary['weights']}; best weights {summary['best']['weights']}" in lines[-1]
    assert sum(f"final weights {summary['weights']}" in ln for ln in lines) == 1


def test_training_curves_share_the_mpjpe_panel_and_label_the_loss(stopped_run):
    summary, _, kept = stopped_run
    fig = kept[-1]
    recs = [json.loads(x) for x in open(f"{summary['out_dir']}/metrics.jsonl") if x.strip()]
    panels = {ax.get_ylabel(): ax for ax in fig.axes}
    assert "loss (m², sum of squared joint errors)" in panels
    mp = panels["MPJPE (mm)"]
    labels = [ln.get_label().split(" (last")[0] for ln in mp.get_lines()]
    assert labels == ["train_mpjpe_stage2", "val_mpjpe_stage1", "val_mpjpe_stage2"]
    val = [r["val_mpjpe_stage2"] for r in recs if "val_mpjpe_stage2" in r]
    np.testing.assert_allclose(mp.get_lines()[2].get_ydata(), val)
    assert sum("mpjpe" in ax.get_ylabel().lower() for ax in fig.axes) == 1


def test_train_cli_prints_the_last_line_once_on_stdout(monkeypatch, capsys):
    import deepfuse.train as T
    from deepfuse.cli import main

    def fake(cfg, *, resume, progress, log):
        log("epoch 1/1: train loss 1; val MPJPE stage 1 2.0 mm, stage 2 1.0 mm (grid-centre baseline 3.0 mm)")
        log("done: 4 steps in 1 s (2.0 samples/s); val MPJPE ...; final weights runs/x/model.safetensors")
        return {"weights": "runs/x/model.safetensors", "val": {"mpjpe_stage2": 1.0}}

    monkeypatch.setattr(T, "train", fake)
    assert main(["train", "demo_small_fusion", "--out", "runs/x"]) == 0
    out, err = capsys.readouterr()
    assert out.splitlines() == [
        "done: 4 steps in 1 s (2.0 samples/s); val MPJPE ...; final weights runs/x/model.safetensors"
    ]
    assert "epoch 1/1" in err and "done:" not in err and "final weights" not in err


# ------------------------------------------------------------------------------------------------
# 5. confidence plots
# ------------------------------------------------------------------------------------------------


def test_bin_markers_sit_at_their_points_and_the_legend_is_opaque(tmp_path, figures):
    from deepfuse.confidence import plot_confidence_vs_error

    rng = np.random.default_rng(3)
    # two bins of ten (0.0-0.1, 0.9-1.0), their points crowded at one end of each
    c = np.concatenate([rng.uniform(0.0, 0.02, 3000), rng.uniform(0.97, 1.0, 3000)])
    e = np.concatenate([rng.uniform(100, 200, 3000), rng.uniform(10, 20, 3000)])
    plot_confidence_vs_error(c, e, tmp_path / "c.png", dpi=DPI)
    ax = figures[-1].axes[0]
    lines = {ln.get_label(): ln for ln in ax.get_lines()}
    lo, hi = c < 0.5, c >= 0.5
    np.testing.assert_allclose(lines["mean per bin"].get_xdata(), [c[lo].mean(), c[hi].mean()], rtol=1e-12)
    np.testing.assert_allclose(lines["mean per bin"].get_ydata(), [e[lo].mean(), e[hi].mean()], rtol=1e-12)
    np.testing.assert_allclose(lines["median per bin"].get_ydata(), [np.median(e[lo]), np.median(e[hi])])
    assert ax.collections[0].get_alpha() == pytest.approx(0.05)  # 300 / 6000: the points stay faint
    handles = {t.get_text(): h for t, h in zip(ax.get_legend().get_texts(), ax.get_legend().legend_handles)}
    assert handles["joints (n=6000)"].get_alpha() in (None, 1.0)


def test_expected_error_plot_legend_marker_is_opaque(tmp_path, figures):
    from deepfuse.confidence import plot_expected_error

    rng = np.random.default_rng(4)
    x = rng.uniform(10, 100, 5000)
    plot_expected_error(x, x + rng.normal(0, 5, x.size), tmp_path / "e.png", dpi=DPI)
    ax = figures[-1].axes[0]
    assert ax.collections[0].get_alpha() == pytest.approx(0.06)
    leg = ax.get_legend()
    handles = {t.get_text(): h for t, h in zip(leg.get_texts(), leg.legend_handles)}
    assert set(handles) == {"joints (n=5000)", "mean error per bin", "calibrated"}
    assert handles["joints (n=5000)"].get_alpha() in (None, 1.0)


# ------------------------------------------------------------------------------------------------
# 6. export
# ------------------------------------------------------------------------------------------------


def test_export_refuses_a_missing_folder_before_any_work(tmp_path, capsys, monkeypatch):
    import deepfuse.weights
    from deepfuse.cli import main

    def no_work(*a, **k):
        raise AssertionError("the weights were loaded")

    monkeypatch.setattr(deepfuse.weights, "load_weights", no_work)
    target = tmp_path / "nope" / "deeper" / "x.onnx"
    assert main(["export", str(tmp_path / "w.safetensors"), "--onnx", str(target)]) == 1  # the file system: 1
    err = capsys.readouterr().err
    assert err.strip().splitlines() == [
        f"deepfuse export: error: --onnx: {target}: the folder {target.parent} does not exist (create it first)"
    ]
    assert not (tmp_path / "nope").exists()


def test_export_says_it_starts_and_reports_the_measured_difference(tmp_path, capsys):
    import torch

    from deepfuse.cli import main
    from deepfuse.onnx_export import OnnxDeepFuse, _example_inputs
    from test_onnx_export import tiny_weights

    net, weights = tiny_weights(tmp_path / "model.safetensors")
    cfg = net.config
    out = tmp_path / "model.onnx"
    assert main(["export", str(weights), "--onnx", str(out)]) == 0
    printed, err = capsys.readouterr()
    assert err.startswith(f"deepfuse export: exporting {weights} to {out}, then checking the graph against PyTorch")
    line = printed.strip().splitlines()[-1]
    m = re.fullmatch(rf"wrote {re.escape(str(out))} \(fusion, 21 joints, from {re.escape(str(weights))}; checked: max "
                     r"\|difference\| to PyTorch (\S+) mm on the joints, (\S+) on the heatmaps\)", line)  # fmt: skip
    assert m, line
    # the check's own inputs (batches 1 and 3, seeds 1 and 2), run here through onnxruntime and PyTorch
    ref = net.float().eval()
    runner = OnnxDeepFuse(out, threads=None)  # as the check runs it
    joints = heat = 0.0
    for i, b in enumerate((1, 3)):
        args = _example_inputs(cfg, b, 1 + i)
        with torch.no_grad():
            want = ref(*args)
        got = runner(*(a.numpy() for a in args))
        joints = max(joints, *(float(np.abs(got[k] - want[k].numpy()).max()) for k in ("j1", "j2")))
        heat = max(heat, *(float(np.abs(got[k] - want[k].numpy()).max()) for k in ("heatmaps1", "heatmaps2")))
    assert float(m.group(1)) == pytest.approx(joints, rel=0.06, abs=1e-12)
    assert float(m.group(2)) == pytest.approx(heat, rel=0.06, abs=1e-15)


# ------------------------------------------------------------------------------------------------
# 7. options that need another one: each named once
# ------------------------------------------------------------------------------------------------

_DOUBLE = re.compile(r"^([a-z][a-z_-]*): --\1\b")


@pytest.mark.parametrize(
    ("given", "message"),
    [
        ({"onnx": "m.onnx"}, "--onnx needs --backend onnx (the torch backend reads no ONNX graph)"),
        ({"render_cameras": [1, 2]}, "--render-cameras needs --render (it picks the cameras of the mp4)"),
        ({"render": True, "out": None}, "--render needs --out DIR (the folder of the mp4)"),
        ({"fps": 5.0, "no_throttle": True},
         "--fps sets the replay rate and --no-throttle replays as fast as possible: give one of them"),
    ],
)  # fmt: skip
def test_option_dependencies_name_each_option_once(given, message):
    from deepfuse.predict import _check_cli_options

    args = argparse.Namespace(**{"onnx": None, "backend": "torch", "render_cameras": None, "render": False, **given})
    with pytest.raises(ArgumentError) as exc:
        _check_cli_options(args)
    assert str(exc.value) == message and not _DOUBLE.match(str(exc.value))
    # predict's --out is required: --render alone is fine there
    _check_cli_options(argparse.Namespace(onnx=None, backend="torch", render_cameras=None, render=True, out="o"))


def test_onnx_device_message_names_the_option_once():
    from deepfuse.predict import _onnx_device

    with pytest.raises(ArgumentError) as exc:
        _onnx_device("cuda")
    assert str(exc.value).startswith("--device cuda cannot be used with --backend onnx")


# ------------------------------------------------------------------------------------------------
# 8. reproduce: a Table 2 report describes Table 2
# ------------------------------------------------------------------------------------------------


def _rep(rows, orderings=(), comparisons=(), data=None, h36m=None):
    settings = {"mode": "tiny", "preset": "demo_small_fusion", "seeds": [0], "eval_stride": 6, "variant_stride": 12}
    return {"settings": settings, "machine": "m", "seconds": 3.0, "data": data or {}, "h36m": h36m, "rows": list(rows),
            "orderings": list(orderings), "comparisons": list(comparisons), "precision": "fp32",
            "centring": "hull", "metric": "stage-2 MPJPE, mm, 21 TotalCapture joints"}  # fmt: skip


def _row(table, key, arm, per_seed, preset=None):
    vals = np.asarray(per_seed, dtype=float)
    return {"table": table, "key": key, "label": key, "paper": 13.4, "arm": arm, "status": "run",
            "seeds": list(range(len(per_seed))), "per_seed": list(per_seed), "mean": float(vals.mean()),
            "spread": float(np.ptp(vals)), "weights": ["best"], "seconds": 5.0,
            "config": {"preset": preset} if preset else {"model.vision_only": True}}  # fmt: skip


def test_table2_report_describes_human36m_and_leaves_empty_sections_out():
    from deepfuse.reproduce import format_report

    rows = [_row("Table 2", "h36m_p1", None, [260.2], "paper_h36m_p1"),
            _row("Table 2", "h36m_p2", None, [394.1], "paper_h36m_p2")]  # fmt: skip
    text = format_report(_rep(rows))
    head = text.split("## Table 2")[0]
    assert "demo_small_fusion" not in head and "TotalCapture" not in head
    assert "Human3.6M (presets `paper_h36m_p1` / `paper_h36m_p2`)" in head and "mean over actions" in head
    assert "orderings" not in text and "Differences" not in text
    cells = [c.strip() for c in next(ln for ln in text.splitlines() if ln.startswith("| h36m_p1 |")).split("|")]
    assert cells[3:6] == ["260.2", "-", "s0: 260.2"]  # one seed: no spread


def test_totalcapture_report_keeps_its_header_sections_and_spreads():
    from deepfuse.reproduce import _less, format_report

    rows = [_row("Table 3", "t3_fusion", "fusion", [30.0, 32.0]), _row("Table 3", "t3_vision", "vision", [40.0, 41.0])]
    by = {r["key"]: r for r in rows}
    comp = _less(by, "t3_fusion", "t3_vision")
    order = {"claim": "fusion < vision-only (Table 3)", "checks": [comp], "reproduced": True, "beyond_spread": True}
    text = format_report(_rep(rows, [order], [comp]))
    assert "TotalCapture rows: preset `demo_small_fusion`. Metric: stage-2 MPJPE, mm, 21 TotalCapture joints" in text
    assert "Table 2 rows" not in text
    assert "## The paper's orderings" in text and "## Differences against the seed spread" in text
    cells = [c.strip() for c in next(ln for ln in text.splitlines() if ln.startswith("| t3_fusion |")).split("|")]
    assert cells[4] == "2.0"  # two seeds: max - min
    assert "| t3_fusion | t3_vision | +9.5 | 2.0 | yes | yes |" in text
    # one seed: the differences table and the orderings say "-" / nothing for the spread
    one = [_row("Table 3", "t3_fusion", "fusion", [30.0]), _row("Table 3", "t3_vision", "vision", [40.0])]
    c1 = _less({r["key"]: r for r in one}, "t3_fusion", "t3_vision")
    o1 = {"claim": "fusion < vision-only (Table 3)", "checks": [c1], "reproduced": True, "beyond_spread": None}
    text1 = format_report(_rep(one, [o1], [c1]))
    assert "| t3_fusion | t3_vision | +10.0 | - | yes | n/a (one seed) |" in text1
    assert "gap +10.0 mm)" in text1 and "vs spread" not in text1
