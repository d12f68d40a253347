"""Evaluation conditions (python/deepfuse/evaluation.py): every (grid-centring mode, camera
subset) pair is scored on its own frames; no printed, Markdown or JSON overall figure pools two
camera subsets (an 8-camera and a 4-camera system) or two centrings, and neither do the
confidence statistics (``confidence.json``).

Hand-made predictions with a known spread per condition: the reference for every figure is
numpy (or, for the rank correlations, numpy ranks) on the rows of that condition alone.
"""

from __future__ import annotations

import json
import re
from types import SimpleNamespace

import numpy as np
import pytest

from deepfuse.errors import ArgumentError
from deepfuse.evaluation import Predictions
from deepfuse.sample import Sample
from micro import micro_samples

N = 6  # frames: S1 walking2 0-2 and S4 walking2 0-2
#: stage-2 noise (mm) per camera subset: the 4-camera subset is 10x worse, so a pooled figure
#: lies far from both
NOISE = {"all": 5.0, "odd": 50.0}


def _predictions(modes=("hull",)):
    """Predictions of N frames x ``modes`` x the two camera subsets, in the order
    ``collect_predictions`` records them (per batch: each mode, within it each subset), with
    random confidences in [0, 1] for the stage-2 method."""
    from deepfuse.evaluation import Predictions

    rng = np.random.default_rng(11)
    preds = Predictions({"fusion": ("stage1", "stage2")})
    frames = [(s, f) for s in (1, 4) for f in range(3)]
    gt = rng.normal(0.0, 300.0, (N, 21, 3)) + [0.0, 0.0, 1000.0]
    samples = [Sample(s, "walking2", f, joints=gt[i], partial=f == 0, seen=s == 1) for i, (s, f) in enumerate(frames)]
    for k, mode in enumerate(modes):
        for sub, sd in NOISE.items():
            noise = rng.normal(0.0, sd * (1 + k), gt.shape)
            out = {"stage1": gt + 2 * noise, "stage2": gt + noise, "grid_centre": np.repeat(gt[:, :1], 21, axis=1)}
            conf = rng.uniform(0.0, 1.0, (N, 21))
            preds.add(out, samples, gt[:, 0], mode, sub, "src", {"stage2": conf})
        preds.num_frames += N
    preds.data.append({"path": "src"})
    preds.subsets = {"all": None, "odd": (1, 3, 5, 7)}
    return preds


def _mpjpe(arr, rows, method="stage2"):
    return float(np.linalg.norm(arr[f"pred_{method}"][rows] - arr["gt"][rows], axis=-1).mean())


def _rows(arr, mode, sub):
    return (arr["grid_centre"] == mode) & (arr["camera_subset"] == sub)


def _ranks(x):
    """Ranks 0..n-1 (the values here are continuous: no ties)."""
    r = np.empty(x.size)
    r[np.argsort(x, kind="stable")] = np.arange(x.size)
    return r


def _spearman(c, e):
    return float(np.corrcoef(_ranks(c.ravel()), _ranks(e.ravel()))[0, 1])


@pytest.mark.parametrize("modes", [("hull",), ("hull", "gt")])
def test_each_condition_is_scored_on_its_own_frames(modes):
    from deepfuse.evaluation import conditions, score, score_by_centre, score_by_condition

    preds = _predictions(modes)
    arr = preds.arrays()
    conds = conditions(preds)
    assert conds == {f"{m}, cameras {s}": (m, s) for m in modes for s in NOISE}  # the order evaluated
    by = score_by_condition(preds)
    assert list(by) == list(conds)
    pooled = score(preds).value("stage2")
    assert pooled == pytest.approx(_mpjpe(arr, np.ones(len(arr["gt"]), bool)), rel=1e-12)
    for name, (mode, sub) in conds.items():
        res, rows = by[name], _rows(arr, mode, sub)
        assert rows.sum() == N and res.meta["num_frames"] == N
        assert res.meta["grid_centre"] == mode and res.meta["camera_subsets"] == [sub]
        assert res.meta["condition"] == name
        assert res.meta["subset_cameras"] == ("all" if sub == "all" else [1, 3, 5, 7])
        for method in ("stage1", "stage2", "grid_centre"):
            assert res.value(method, "tc21", "mpjpe") == pytest.approx(_mpjpe(arr, rows, method), rel=1e-12)
            assert res.get(method, "tc21", "mpjpe").count == N
        s4 = rows & (arr["subject"] == "S4")
        assert res.groups("subject", "stage2")["S4"].value == pytest.approx(_mpjpe(arr, s4), rel=1e-12)
        assert abs(res.value("stage2") - pooled) > 5.0  # the pooled figure is neither
    # by_centre: per mode, the first camera subset's frames (all), or the one asked for
    for sub in (None, "odd"):
        per_mode = score_by_centre(preds, camera_subset=sub)
        assert list(per_mode) == list(modes)
        for mode, res in per_mode.items():
            want = _mpjpe(arr, _rows(arr, mode, sub or "all"))
            assert res.value("stage2") == pytest.approx(want, rel=1e-12) and res.meta["num_frames"] == N
    with pytest.raises(ArgumentError, match=r"camera_subset: 'even' was not evaluated \(have: all, odd\)"):
        score_by_centre(preds, camera_subset="even")


def _overall_values(text):
    """Every number of the ``### Overall`` tables and the side-by-side one, as printed."""
    out = []
    for block in re.split(r"\n(?=###? )", text):
        if block.startswith("### Overall"):
            out += [c.strip() for ln in block.splitlines() if ln.startswith("| stage") for c in ln.split("|")[2:]]
    return {c for c in out if re.fullmatch(r"-?\d+\.\d", c)}


@pytest.mark.parametrize("modes", [("hull",), ("hull", "gt")])
def test_reports_have_one_block_per_condition_and_no_pooled_figure(tmp_path, modes, figures):
    from deepfuse.evaluation import conditions, read_conditions, score, write_reports
    from deepfuse.metrics import read_csv, read_json

    preds = _predictions(modes)
    arr = preds.arrays()
    conds = conditions(preds)
    pooled = score(preds)
    plots = len(modes) > 1  # the figures once (they cost seconds)
    files = write_reports(pooled, preds, [SimpleNamespace(label="fusion", path="w")], tmp_path, plots=plots)
    assert "plots_error" not in files
    text = (tmp_path / "report.md").read_text()
    # one block per condition, in order, each with its frames, centring and cameras
    heads = re.findall(r"^## (.*)$", text, re.M)
    assert heads == [f"Grid centre {m}, cameras {s}{' (1,3,5,7)' if s == 'odd' else ''}" for m, s in conds.values()]
    assert text.count("### Overall\n") == len(conds) and "### Overall by condition" in text
    for (mode, sub), block in zip(conds.values(), text.split("\n## ")[1:]):
        assert f"Grid centre: **{mode}** · stride: 1 · frames: {N} · errors in mm · cameras: {sub}" in block
        row = next(ln for ln in block.splitlines() if ln.startswith("| stage2 |"))
        assert row.split("|")[2].strip() == f"{_mpjpe(arr, _rows(arr, mode, sub)):.1f}"
    assert "mixed(" not in text and f"frames: {N * len(conds)}" not in text
    shown = _overall_values(text)
    for method in ("stage1", "stage2"):
        assert f"{pooled.value(method):.1f}" not in shown
        for mode, sub in conds.values():
            assert f"{_mpjpe(arr, _rows(arr, mode, sub), method):.1f}" in shown
    # metrics.json: each condition's own table; the pooled rows only where they compare conditions
    d = json.loads((tmp_path / "metrics.json").read_text())
    assert list(d["conditions"]) == list(conds)
    assert {r[3] for r in d["rows"]} == ({"camera_subset"} if len(modes) == 1 else {"camera_subset", "grid_centre"})
    top = read_json(tmp_path / "metrics.json")
    assert top.meta["conditions"] == {n: {"grid_centre": m, "camera_subset": s} for n, (m, s) in conds.items()}
    assert top.value("stage2", "tc21", "mpjpe", "camera_subset", "odd") == pytest.approx(
        _mpjpe(arr, arr["camera_subset"] == "odd"), rel=1e-12
    )
    with pytest.raises(KeyError, match="unknown breakdown 'overall'"):
        top.value("stage2")
    back = read_conditions(tmp_path / "metrics.json")
    assert list(back) == list(conds)
    for name, (mode, sub) in conds.items():
        assert back[name].value("stage2") == pytest.approx(_mpjpe(arr, _rows(arr, mode, sub)), rel=1e-12)
    # metrics.csv: a condition column; every overall row belongs to one condition and is its figure
    rows = read_csv(tmp_path / "metrics.csv")
    overall = [r for r in rows if r["breakdown"] == "overall" and r["metric"] == "mpjpe" and r["joint_set"] == "tc21"]
    assert {(r["condition"], r["stage"]) for r in overall} == {(n, m) for n in conds for m in pooled.stages}
    for r in overall:
        mode, sub = conds[r["condition"]]
        assert r["value"] == pytest.approx(_mpjpe(arr, _rows(arr, mode, sub), r["stage"]), rel=1e-12)
        assert r["count"] == N
    assert {r["breakdown"] for r in rows if r["condition"] == ""} == {r[3] for r in d["rows"]}
    if not plots:
        return
    # per-joint figures per condition, none pooled; the first ones (tc21) show each condition's
    # per-joint means
    for js in ("tc21", "tc16"):
        assert not (tmp_path / f"per_joint_{js}.png").exists()
        for mode, sub in conds.values():
            assert files[f"per_joint_{js}_{mode}_{sub}"] == str(tmp_path / f"per_joint_{js}_{mode}_{sub}.png")
    for fig, (mode, sub) in zip(figures, conds.values()):
        ax = fig.axes[0]
        assert ax.get_title() == f"MPJPE per joint (tc21), grid centre: {mode}, cameras {sub}" + (
            " (1,3,5,7)" if sub == "odd" else ""
        )
        rows = _rows(arr, mode, sub)
        want = np.linalg.norm(arr["pred_stage2"][rows] - arr["gt"][rows], axis=-1).mean(axis=0)
        bars = next(c for c in ax.containers if c.get_label().startswith("stage2"))
        np.testing.assert_allclose([b.get_height() for b in bars], want, rtol=1e-12)


def test_one_camera_subset_keeps_the_layout_it_had(tmp_path):
    """Several centrings, one camera subset: the condition names are the modes, the files the
    per-mode ones, and a single condition still writes one plain results table."""
    from deepfuse.evaluation import Predictions, conditions, score, score_by_centre, score_by_condition, write_reports
    from deepfuse.metrics import read_json

    both = _predictions(("hull", "gt"))
    keep = np.flatnonzero(np.asarray(both.meta["camera_subset"]) == "all")
    one = Predictions(both.methods)
    gt = np.concatenate(both.gt)
    for mode in ("hull", "gt"):
        idx = keep[np.asarray(both.meta["grid_centre"])[keep] == mode]
        samples = [Sample(both.meta["subject"][i], both.meta["sequence"][i], both.meta["frame"][i], joints=gt[i],
                          partial=both.meta["partial"][i], seen=both.meta["seen"][i]) for i in idx]  # fmt: skip
        one.add({k: np.concatenate(v)[idx] for k, v in both.pred.items()}, samples, gt[idx, 0], mode, "all", "src")
        one.num_frames += idx.size
    one.data.append({"path": "src"})
    assert conditions(one) == {"hull": ("hull", "all"), "gt": ("gt", "all")}
    by, per_mode = score_by_condition(one), score_by_centre(one)
    assert list(by) == list(per_mode) == ["hull", "gt"]
    assert all(by[m].rows == per_mode[m].rows for m in by)
    write_reports(score(one), one, [SimpleNamespace(label="fusion", path="w")], tmp_path, plots=False)
    text = (tmp_path / "report.md").read_text()
    assert re.findall(r"^## (.*)$", text, re.M) == ["Grid centre hull", "Grid centre gt"]
    assert "### Overall by grid centre" in text
    # a single condition: metrics.json is the whole table, as before
    hull = Predictions(one.methods)
    idx = np.flatnonzero(np.asarray(one.meta["grid_centre"]) == "hull")
    hull.add({k: np.concatenate(v)[idx] for k, v in one.pred.items()},
             [Sample(1, "walking2", i, joints=np.concatenate(one.gt)[j]) for i, j in enumerate(idx)], gt[idx, 0],
             "hull", "all", "src")  # fmt: skip
    hull.num_frames = idx.size
    hull.data.append({"path": "src"})
    write_reports(score(hull), hull, [SimpleNamespace(label="fusion", path="w")], tmp_path / "one", plots=False)
    d = json.loads((tmp_path / "one" / "metrics.json").read_text())
    assert "conditions" not in d and read_json(tmp_path / "one" / "metrics.json") == score(hull)
    assert (tmp_path / "one" / "metrics.csv").read_text().startswith("stage,joint_set,metric,breakdown,group,")


@pytest.mark.parametrize("modes", [("hull",), ("hull", "gt")])
def test_confidence_statistics_are_per_condition(modes):
    from deepfuse.evaluation import _confidence_file, conditions, confidence_by_condition

    preds = _predictions(modes)
    arr = preds.arrays()
    err = np.linalg.norm(arr["pred_stage2"] - arr["gt"], axis=-1)
    conf = arr["conf_stage2"]
    model = SimpleNamespace(label="fusion", confidence_calibration=None)
    by = confidence_by_condition(preds, [model])
    conds = conditions(preds)
    assert list(by) == list(conds)
    pooled = _spearman(conf, err)
    for name, (mode, sub) in conds.items():
        rows = _rows(arr, mode, sub)
        st = by[name]["fusion"]
        assert st["n"] == N * 21 and st["calibrated"] is False
        assert st["spearman"] == pytest.approx(_spearman(conf[rows], err[rows]), abs=1e-12)
        assert st["spearman"] != pytest.approx(pooled, abs=1e-3)
        order = np.argsort(conf[rows].ravel())
        assert st["mean_error_top"] == pytest.approx(err[rows].ravel()[order[-(N * 21 // 4) :]].mean(), rel=1e-12)
    # confidence.json: keyed by condition (several), never one pooled block
    assert _confidence_file(by) == by and "fusion" not in _confidence_file(by)
    one = {"hull": by[next(iter(by))]}
    assert _confidence_file(one) == one["hull"]  # one condition: {label: statistics}, as before


class _Calibration:
    """A stand-in calibration: expected error 100 - 80 c mm."""

    source = "by hand"

    @staticmethod
    def expected_error(c):
        return 100.0 - 80.0 * np.asarray(c)


def test_expected_error_statistics_and_figures_are_per_condition(tmp_path):
    from deepfuse.evaluation import _confidence_plots, conditions, confidence_by_condition

    preds = _predictions(("hull",))
    arr = preds.arrays()
    err = np.linalg.norm(arr["pred_stage2"] - arr["gt"], axis=-1)
    model = SimpleNamespace(label="fusion", confidence_calibration=_Calibration())
    by = confidence_by_condition(preds, [model])
    conds = conditions(preds)
    expected = 100.0 - 80.0 * arr["conf_stage2"]
    for name, (mode, sub) in conds.items():
        rows = _rows(arr, mode, sub)
        x = by[name]["fusion"]["expected_error"]
        assert by[name]["fusion"]["calibrated"] is True and x["n"] == N * 21
        assert x["mean_abs_diff_mm"] == pytest.approx(np.abs(expected[rows] - err[rows]).mean(), rel=1e-12)
        assert x["spearman"] == pytest.approx(_spearman(expected[rows], err[rows]), abs=1e-12)
    assert (
        abs(np.abs(expected - err).mean() - by["hull, cameras all"]["fusion"]["expected_error"]["mean_abs_diff_mm"]) > 1
    )
    files = _confidence_plots(preds, [model], tmp_path)
    assert files == {f"expected_vs_error_fusion_hull_{s}": str(tmp_path / f"expected_vs_error_fusion_hull_{s}.png")
                     for s in NOISE}  # fmt: skip


def test_evaluate_cli_prints_one_block_per_condition(monkeypatch, capsys):
    import deepfuse.evaluation as E
    from deepfuse.cli import main

    preds = _predictions(("hull",))
    arr = preds.arrays()
    conds = E.conditions(preds)
    by = E.score_by_condition(preds)
    conf_by = E.confidence_by_condition(preds, [SimpleNamespace(label="fusion", confidence_calibration=None)])
    rep = E.EvalReport(E.comparison_table(E.score(preds), conds), {"json": "ev/metrics.json"}, preds.num_frames, 1.0,
                       confidence=E._confidence_file(conf_by), by_centre=E.score_by_centre(preds), by_condition=by,
                       confidence_by_condition=conf_by)  # fmt: skip
    monkeypatch.setattr(E, "evaluate_weights", lambda *a, **k: rep)
    assert main(["evaluate", "w.safetensors", "data", "--camera-subset", "odd=1,3,5,7", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert out.count("### Overall\n") == 2 and "## Grid centre hull, cameras odd" in out
    pooled = E.score(preds).value("stage2")
    assert f"| stage2 | {pooled:.1f} |" not in out
    for name, (mode, sub) in conds.items():
        assert f"| stage2 | {_mpjpe(arr, _rows(arr, mode, sub)):.1f} |" in out
        assert f"fusion ({name}): confidence vs error Spearman {conf_by[name]['fusion']['spearman']:.3f}" in out
    assert out.strip().splitlines()[-1] == (
        f"{N} frames x 2 conditions (hull, cameras all; hull, cameras odd) in 1.0 s; files in ev"
    )
    assert rep.conditions == list(conds) and rep.centre_modes == ["hull"] and rep.frames_per_centre == N


# --- Predictions.add: a sample without ground truth -----------------------------------------------


def test_predictions_add_refuses_a_sample_without_ground_truth_and_records_nothing():
    s = micro_samples(2)
    p = Predictions({"m": ("m_s1", "m_s2")})
    preds = {"m_s2": np.zeros((2, 21, 3))}
    p.add(preds, s, np.stack([x.center for x in s]), "hull", "all", "here")
    np.testing.assert_array_equal(p.gt[0], np.stack([s[0].joints, s[1].joints]))
    bad = [s[0], Sample(1, "walking2", 7, center=np.zeros(3))]
    with pytest.raises(ArgumentError, match=r"Predictions.add: sample S1/walking2#7 has no ground-truth joints"):
        p.add(preds, bad, np.zeros((2, 3)), "hull", "all", "here")
    assert len(p.gt) == len(p.pred["m_s2"]) == 1 and len(p.meta["frame"]) == 2


def test_read_conditions_takes_paths_only(tmp_path, capsys):
    """``read_conditions(True)`` read fd 1 and closed it; a missing file raised the builtin error."""
    from deepfuse.errors import DTypeError, MissingInputError
    from deepfuse.evaluation import read_conditions

    for bad in (True, False, 0, None):
        with pytest.raises(DTypeError, match=r"^path: expected a file path \(str or os.PathLike\), got "):
            read_conditions(bad)
    print("stdout alive")
    assert capsys.readouterr().out == "stdout alive\n"
    with pytest.raises(MissingInputError, match=r"^path: .*metrics.json: no such results file$"):
        read_conditions(tmp_path / "metrics.json")
    with pytest.raises(MissingInputError, match=r"^path: .*: a folder, not a results file$"):
        read_conditions(tmp_path)


def test_previous_centring_starts_each_sequence_from_the_hull(tmp_path, tiny_weights_file):
    """``previous`` centring carries the last stage-2 root from frame to frame *within* a
    sequence; a new sequence starts from its own hull, never from the last root of the one before
    (the tracker is reset per sequence). A far-away root fed back after every frame shows which
    frames used it."""
    from deepfuse import evaluation as ev
    from deepfuse.synth import generate

    root = tmp_path / "tc"
    generate(root, subjects=(4,), sequences={4: ["walking2", "acting3"]}, frames=3, seed=2, render_scale=0.125,
             progress=False, frame_mismatch=False)  # fmt: skip
    models = ev.load_models(tiny_weights_file, None, None, "cpu")
    src = ev.CaptureSource(root, ev.Selection(split=None, batch_size=1), models, ["previous"])
    assert len(src.pairs) == 2
    far = np.array([9000.0, -9000.0, 500.0])
    seen = []
    for batch, mode in src:
        assert mode == "previous" and len(batch) == 1
        seen.append((batch[0].sequence, batch[0].frame, np.asarray(batch[0].center)))
        src.feedback(mode, far[None])
    order = [q for _, q in src.pairs]
    assert [(q, f) for q, f, _ in seen] == [(q, f) for q in order for f in range(3)]
    for q, f, c in seen:
        if f == 0:  # the hull: near the subject, far from the fed-back root
            assert np.linalg.norm(c - far) > 5000.0, (q, f, c)
        else:
            np.testing.assert_allclose(c, far)
