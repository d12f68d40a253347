"""``deepfuse reproduce``: a drastically reduced end-to-end run (report contents, resume) and the
report logic (seed spread, the paper's orderings) on hand-made numbers."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deepfuse import reproduce as R
from deepfuse.cli import main as cli_main
from deepfuse.errors import ArgumentError
from deepfuse.sample import Sample
from deepfuse.train_config import load_config
from reference import h36m_calibration_dir

ROWS = "t3_fusion,imu_*,pvh"
CALIB = h36m_calibration_dir()


def _md_row(report: str, label: str) -> list[str]:
    line = next(ln for ln in report.splitlines() if ln.startswith(f"| {label} |"))
    return [c.strip() for c in line.strip("|").split("|")]


def test_tiny_run_writes_the_report_and_resumes(tmp_path, capsys):
    out = tmp_path / "rep"
    assert cli_main(["reproduce", str(out), "--tiny", "--rows", ROWS]) == 0
    first = capsys.readouterr().out
    assert "fusion seed 0: training" in first
    rep = json.loads((out / "report.json").read_text())
    rows = {r["key"]: r for r in rep["rows"]}
    assert set(rows) == {"t3_fusion", "imu_clean", "imu_dropout30", "imu_noise5", "imu_drift2", "pvh"}
    t3 = rows["t3_fusion"]
    assert t3["paper"] == 28.9 and t3["seeds"] == [0] and len(t3["per_seed"]) == 1
    assert 0 < t3["mean"] < 2000 and t3["spread"] == 0.0 and t3["seconds"] > 0
    assert t3["weights"][0] in ("best", "final") and t3["config"]["model.vision_only"] is False
    # the row's number is the stage-2 MPJPE of the run's own evaluation files
    metrics = json.loads((out / "runs/fusion/seed0/eval_hull/metrics.json").read_text())
    mp = next(r for r in metrics["rows"] if r[:5] == ["stage2", "tc21", "mpjpe", "overall", "all"])
    assert math.isclose(mp[5], t3["mean"], rel_tol=1e-9)
    pvh = rows["pvh"]  # its own arm: one hull channel, the model's stem takes one channel
    assert pvh["config"]["data.volume"] == "pvh" and pvh["config"]["model.num_cameras"] == 1
    assert 0 < pvh["mean"] < 2000 and pvh["mean"] != t3["mean"]
    spec = json.loads((out / "runs/vision_pvh/seed0/result.json").read_text())
    assert spec["arm"] == "vision_pvh"
    d = rep["data"]["seed0"]
    assert d["test_frames"] > 0 and 0 <= d["test_partial"] <= d["test_frames"]
    md = (out / "report.md").read_text()
    cells = _md_row(md, "fusion, Random Shut")
    assert cells[1] == "28.9" and cells[2] == f"{t3['mean']:.1f}" and "s0:" in cells[4]
    assert "## Data" in md and "partial test frames" in md and "## Table 2" not in md
    done = out / "runs/fusion/seed0/result.json"
    stamp = done.stat().st_mtime_ns

    # a second run skips the finished run and writes the same numbers
    assert cli_main(["reproduce", str(out), "--tiny", "--rows", ROWS]) == 0
    assert "fusion seed 0: finished before, skipped" in capsys.readouterr().out
    assert done.stat().st_mtime_ns == stamp
    again = {r["key"]: r for r in json.loads((out / "report.json").read_text())["rows"]}
    assert again["t3_fusion"]["per_seed"] == t3["per_seed"]

    # an interrupted run (no result.json yet) is run again: training resumes, evaluation is redone
    done.unlink()
    assert cli_main(["reproduce", str(out), "--tiny", "--rows", "t3_fusion"]) == 0
    assert "fusion seed 0: training" in capsys.readouterr().out
    rec = json.loads(done.read_text())
    assert rec["result"]["hull"]["stage2_tc21"] == pytest.approx(t3["mean"], abs=1e-6)


def test_cli_errors_are_one_line(tmp_path, capsys):
    assert cli_main(["reproduce", str(tmp_path / "o"), "--data", str(tmp_path / "missing")]) == 1  # a missing input
    err = capsys.readouterr().err.strip()
    assert "--data" in err and "\n" not in err
    assert cli_main(["reproduce", str(tmp_path / "o"), "--tiny", "--rows", "nothing_like_this"]) == 2
    assert "rows" in capsys.readouterr().err
    assert cli_main(["reproduce", str(tmp_path / "o"), "--quick", "--data", str(tmp_path)]) == 2  # exclusive
    capsys.readouterr()
    assert cli_main(["reproduce", str(tmp_path / "o"), "--tiny", "--h36m", str(tmp_path / "nope")]) == 1
    err = capsys.readouterr().err.strip()
    assert "--h36m" in err and "Human3.6M archive root" in err and "\n" not in err


def _rec(seed: int, value: float) -> dict:
    return {"seed": seed, "weights_kind": "best", "weights": f"w{seed}", "train_seconds": 1.0, "eval_seconds": 1.0,
            "result": {"hull": {"stage2_tc21": value}}}  # fmt: skip


def test_spread_and_orderings_on_hand_made_numbers():
    runs = {"fusion": {0: _rec(0, 30.0), 1: _rec(1, 32.0)}, "vision": {0: _rec(0, 40.0), 1: _rec(1, 41.0)},
            "fusion_no_rs": {0: _rec(0, 31.0), 1: _rec(1, 33.5)}}  # fmt: skip
    rows = [r for r in R.ROWS if r.key in ("t3_fusion", "t3_vision", "t3_fusion_no_rs")]
    agg = {r.key: R._aggregate(r, runs, {}) for r in rows}
    assert agg["t3_fusion"]["mean"] == 31.0 and agg["t3_fusion"]["spread"] == 2.0
    assert agg["t3_fusion"]["std"] == pytest.approx(np.std([30.0, 32.0], ddof=1))
    orders = {o["claim"]: o for o in R._orderings(agg)}
    fv = orders["fusion < vision-only (Table 3)"]
    assert fv["reproduced"] and fv["beyond_spread"]  # gap 9.5 mm > spread 2 mm
    rs = orders["Random Shut helps (Table 3, fusion)"]
    assert rs["reproduced"] and rs["beyond_spread"] is False  # gap 1.25 mm < spread 2.5 mm
    assert rs["checks"][0]["diff"] == pytest.approx(1.25) and rs["checks"][0]["spread"] == pytest.approx(2.5)
    text = R._md_checks({"orderings": list(orders.values()), "comparisons": []})
    assert any("reproduced, but within the seed spread" in ln for ln in text)
    # a single seed has no spread: no claim about it
    one = {k: {0: v[0]} for k, v in runs.items()}
    agg1 = {r.key: R._aggregate(r, one, {}) for r in rows}
    assert R._less(agg1, "t3_fusion", "t3_vision")["beyond_spread"] is None


def test_a_claim_of_several_orderings_is_beyond_the_spread_only_if_each_is():
    """ "soft < hard < FC" holds when both orderings hold; it is beyond the seed spread only when
    *each* gap exceeds its spread (all, not any), and a gap equal to the spread is not beyond it.
    Hand-made numbers (seed values of the vision_* arms, mm): soft 30/31, hard 40/41 (gap 10 >
    spread 1), FC 40.5/42.5 (gap 1 mm from hard, spread 2)."""
    runs = {"vision": {0: _rec(0, 30.0), 1: _rec(1, 31.0)}, "vision_hard": {0: _rec(0, 40.0), 1: _rec(1, 41.0)},
            "vision_fc": {0: _rec(0, 40.5), 1: _rec(1, 42.5)}}  # fmt: skip
    rows = [r for r in R.ROWS if r.key in ("t5_soft", "t5_hard", "t5_fc")]
    agg = {r.key: R._aggregate(r, runs, {}) for r in rows}
    (t5,) = [o for o in R._orderings(agg) if o["claim"] == "soft < hard < FC (Table 5)"]
    assert [c["beyond_spread"] for c in t5["checks"]] == [True, False]
    assert t5["reproduced"] is True and t5["beyond_spread"] is False
    # a gap of exactly the spread: hard 40/41 against soft 39/40 is 1 mm apart with spread 1 mm
    runs["vision"] = {0: _rec(0, 39.0), 1: _rec(1, 40.0)}
    agg = {r.key: R._aggregate(r, runs, {}) for r in rows}
    check = R._less(agg, "t5_soft", "t5_hard")
    assert check["diff"] == 1.0 and check["spread"] == 1.0 and check["beyond_spread"] is False


def test_rows_cover_the_papers_tables():
    keys = {r.key for r in R.ROWS}
    assert {f"t6_theta{t:g}" for t in R.THETAS} <= keys
    assert {"t5_hard", "t5_soft", "t5_fc", "t3_vision", "t3_fusion", "t3_vision_no_rs", "t3_fusion_no_rs"} <= keys
    assert {
        f"t4_{a}_{p}" for a in ("vision", "fusion", "vision_no_rs", "fusion_no_rs") for p in ("full", "partial")
    } <= keys
    paper = {r.key: r.paper for r in R.ROWS}
    assert [paper[f"t6_theta{t:g}"] for t in R.THETAS] == [33.8, 33.4, 32.7, 34.2, 38.9, 41.0]
    assert (paper["t5_hard"], paper["t5_soft"], paper["t5_fc"]) == (39.7, 32.7, 45.2)
    for r in R.ROWS:
        assert r.run is not None or r.arm in R.ARMS
    assert [r.key for r in R.select_rows(["table6"])] == [f"t6_theta{t:g}" for t in R.THETAS]
    with pytest.raises(ArgumentError, match="rows"):
        R.select_rows(["table9"])
    with pytest.raises(ArgumentError, match="arm"):
        R.register_row(R.Row("Table 2", "h36m_x", "x", arm="no_such_arm"))


def test_shut_subsets_spread_the_cameras():
    sub = R._shut_subsets(8)
    assert sub["0"] == list(range(1, 9))
    assert sorted(set(range(1, 9)) - set(sub["4"])) == [1, 3, 5, 7]
    assert set(range(1, 9)) - set(sub["1"]) == {1} and set(range(1, 9)) - set(sub["2"]) == {1, 5}
    assert [len(sub[str(n)]) for n in range(5)] == [8, 7, 6, 5, 4]


def test_imu_drift_and_noise_rotate_the_bone_orientations():
    q = Rotation.random(13, random_state=4).as_quat()[:, [3, 0, 1, 2]]  # w-first
    s = Sample(2, "walking2", 90, bone_quats=q)

    class Src:
        info, num_cameras, path = {}, 8, "p"

        def __iter__(self):
            yield [s], "hull"

    (drifted,), _ = next(iter(R._ImuPerturbed(Src(), "drift2", 0)))
    want = Rotation.from_euler("z", 2.0 * 90 / 60, degrees=True) * Rotation.from_quat(q[:, [1, 2, 3, 0]])
    got = Rotation.from_quat(np.asarray(drifted.bone_quats)[:, [1, 2, 3, 0]])
    assert np.allclose((want.inv() * got).magnitude(), 0.0, atol=1e-9)
    (noisy,), _ = next(iter(R._ImuPerturbed(Src(), "noise5", 0)))
    ang = np.degrees((Rotation.from_quat(q[:, [1, 2, 3, 0]]).inv() * Rotation.from_quat(
        np.asarray(noisy.bone_quats)[:, [1, 2, 3, 0]])).magnitude())  # fmt: skip
    assert 0 < ang.mean() < 15 and np.all(ang < 25)
    (again,), _ = next(iter(R._ImuPerturbed(Src(), "noise5", 0)))
    assert np.array_equal(np.asarray(again.bone_quats), np.asarray(noisy.bone_quats))  # deterministic


def test_report_table_rows_parse():
    rep = {"rows": [{"table": "Table 3", "key": "k", "label": "lab", "paper": 28.9, "status": "run", "mean": 30.04,
                     "spread": 1.0, "seeds": [0, 1], "per_seed": [29.54, 30.54], "weights": ["best"], "seconds": 12.0,
                     "config": {"model.vision_only": False}}]}  # fmt: skip
    line = R._md_rows(rep["rows"])[2]
    assert re.search(r"\| lab \| 28\.9 \| 30\.0 \| 1\.0 \| s0: 29\.5, s1: 30\.5 \| best \| 12 s \|", line)


def test_measures_with_decimal_keys_are_found():
    # the bone-radius rows index results by "0.5", "1", "2": paths are "/"-separated
    rec = {"seed": 0, "weights_kind": "best", "weights": "w", "train_seconds": 1.0, "eval_seconds": 1.0,
           "variant_seconds": {"radius": 3.0},
           "result": {"radius": {"0.5": {"stage2_tc21": 50.0}, "1": {"stage2_tc21": 40.0}}}}  # fmt: skip
    rows = {r.key: r for r in R.ROWS}
    agg = R._aggregate(rows["radius0.5"], {"fusion": {0: rec}}, {})
    assert agg["mean"] == 50.0 and agg["seconds"] == 3.0
    assert R._aggregate(rows["radius1"], {"fusion": {0: rec}}, {})["mean"] == 40.0


def test_training_centring_rows_read_validation_and_test():
    # "val/..." rows read the run's own validation record, the test rows its test results
    rec = {"seed": 0, "weights_kind": "best", "weights": "w", "train_seconds": 2.0, "eval_seconds": 1.0,
           "val": {"mpjpe_stage2": 61.5}, "result": {"hull": {"stage2_tc21": 70.25}}}  # fmt: skip
    rows = {r.key: r for r in R.ROWS}
    val = R._aggregate(rows["tc_gt_err_val"], {"fusion_gt_err": {0: rec}}, {})
    test = R._aggregate(rows["tc_gt_err_test"], {"fusion_gt_err": {0: rec}}, {})
    assert (val["mean"], test["mean"]) == (61.5, 70.25)
    assert val["seconds"] == test["seconds"] == 3.0
    assert dict(R.ARMS["fusion_gt_err"].overrides)["data.center_mode"] == "gt_hull_error"
    assert ("tc_hull_val", "tc_gt_err_val") in R.COMPARISONS


def _pa_mpjpe(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(N,) mean joint error (mm) after the least-squares similarity alignment of each predicted
    pose to its ground truth (Umeyama, written here from the SVD)."""
    out = []
    for x, y in zip(pred.astype(np.float64), gt.astype(np.float64)):
        xc, yc = x - x.mean(0), y - y.mean(0)
        u, sig, vt = np.linalg.svd(yc.T @ xc)
        d = np.sign(np.linalg.det(u @ vt))
        rot = u @ np.diag([1.0, 1.0, d]) @ vt
        scale = (sig * [1.0, 1.0, d]).sum() / (xc**2).sum()
        out.append(np.linalg.norm(scale * xc @ rot.T + y.mean(0) - y, axis=-1).mean())
    return np.asarray(out)


@pytest.mark.skipif(not (CALIB / "camera-parameters.json").is_file(), reason="no Human3.6M calibration")
def test_tiny_table2_runs_both_protocols_and_resumes(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DEEPFUSE_H36M_CALIBRATION", str(CALIB))
    out = tmp_path / "rep"
    assert cli_main(["reproduce", str(out), "--tiny", "--rows", "table2"]) == 0
    first = capsys.readouterr().out
    assert "h36m_p1 seed 0: training (paper_h36m_p1" in first and "h36m_p2 seed 0: training" in first
    rep = json.loads((out / "report.json").read_text())
    rows = {r["key"]: r for r in rep["rows"]}
    assert set(rows) == {"h36m_p1", "h36m_p2"}
    md = (out / "report.md").read_text()
    per_action = {}
    for p, paper, subjects in ((1, 13.4, {"S11"}), (2, 37.5, {"S9", "S11"})):
        r = rows[f"h36m_p{p}"]
        assert r["paper"] == paper and r["seeds"] == [0] and r["spread"] == 0.0 and r["seconds"] > 0
        assert r["config"]["preset"] == f"paper_h36m_p{p}" and r["config"]["model.preset"] == "small"
        # recompute the per-action errors from the run's own predictions, independently of the library
        z = np.load(out / f"runs/h36m_p{p}/seed0/eval/predictions.npz")
        test = np.isin(z["subject"].astype(str), sorted(subjects)) & (z["frame"] % 64 == 0)
        assert test.sum() == 4 * len(subjects)  # frame 0 of 2 actions x 2 sub-actions per subject
        pred, gt = z["pred_stage2"][test], z["gt"][test]
        err = _pa_mpjpe(pred, gt) if p == 1 else np.linalg.norm(pred - gt, axis=-1).mean(-1)
        seqs = np.array([str(q).split(" ")[0] for q in z["sequence"][test]])
        want = {a: float(err[seqs == a].mean()) for a in ("Directions", "Walking")}
        assert r["mean"] == pytest.approx(np.mean(list(want.values())), rel=1e-6)
        acts = rep["h36m"]["protocols"][f"p{p}"]["actions"]
        assert set(acts) == set(want)
        for a, v in want.items():
            assert acts[a]["mean"] == pytest.approx(v, rel=1e-6) and acts[a]["per_seed"] == [acts[a]["mean"]]
        cells = _md_row(md, r["label"])
        assert cells[1] == f"{paper}" and cells[2] == f"{r['mean']:.1f}" and cells[5] in ("best", "final")
        per_action[p] = want
    for a in ("Directions", "Walking"):
        cells = _md_row(md, a)
        assert cells[1] == "-" and cells[2] == f"{per_action[1][a]:.1f}" and cells[5] == f"{per_action[2][a]:.1f}"
    assert "P1 PA-MPJPE (S11): mean" in md and "P2 MPJPE (S9 + S11): mean" in md
    stamps = {p: (out / f"runs/h36m_p{p}/seed0/result.json").stat().st_mtime_ns for p in (1, 2)}
    data_stamp = (out / "data/h36m_seed0/done.json").stat().st_mtime_ns

    # a second run skips both protocols and the data, and reports the same numbers
    assert cli_main(["reproduce", str(out), "--tiny", "--rows", "h36m_*"]) == 0
    again = capsys.readouterr().out
    assert "h36m_p1 seed 0: finished before, skipped" in again and "h36m_p2 seed 0: finished before, skipped" in again
    assert ": training" not in again and "generating" not in again
    assert {p: (out / f"runs/h36m_p{p}/seed0/result.json").stat().st_mtime_ns for p in (1, 2)} == stamps
    assert (out / "data/h36m_seed0/done.json").stat().st_mtime_ns == data_stamp
    rows2 = {r["key"]: r for r in json.loads((out / "report.json").read_text())["rows"]}
    assert [rows2[k]["per_seed"] for k in ("h36m_p1", "h36m_p2")] == [
        rows[k]["per_seed"] for k in ("h36m_p1", "h36m_p2")
    ]

    # --h36m ROOT: the archive is converted once into OUT/data/h36m/shards and the paper presets
    # train unchanged (only the seed and the shard folder are set)
    real = R.Settings.real(str(tmp_path), seeds=1)
    d = R.prepare_h36m(real, tmp_path / "r", 0, str(out / "data/h36m_seed0/archive"), print)
    assert d["shards"] == str(tmp_path / "r/data/h36m/shards") and d["root"].endswith("archive")
    assert (d["frames"], d["trials"]) == (rep["h36m"]["data"]["seed0"]["frames"], 12)  # 3 subjects x 2 x 2
    ov = R._h36m_overrides(real, 1, Path(d["shards"]), synth=False)
    assert ov == {"seed": 1, "data.train": d["shards"], "data.val": d["shards"], "train.progress": False}
    for p in (1, 2):
        cfg, preset = load_config(f"paper_h36m_p{p}", ov).to_dict(), load_config(f"paper_h36m_p{p}").to_dict()
        for k in ("model", "optim"):
            assert cfg[k] == preset[k]
        assert cfg["data"]["train"] == d["shards"] and cfg["data"]["train_sequences"] == f"p{p}_train"
        assert {k: v for k, v in cfg["data"].items() if k not in ("train", "val")} == {
            k: v for k, v in preset["data"].items() if k not in ("train", "val")
        }
        assert {k: v for k, v in cfg["train"].items() if k != "progress"} == {
            k: v for k, v in preset["train"].items() if k != "progress"
        }


def test_table2_without_an_archive_says_why(tmp_path):
    part = R._h36m_part(R.Settings.real(str(tmp_path)), tmp_path, None, print, lambda p: None)
    assert part["status"] == "not run: needs a Human3.6M archive (pass --h36m ROOT)"
    assert R._h36m_row({"h36m": part}, 1) == {"status": part["status"]}
    assert not (tmp_path / "runs").exists()
    rows = {r.key: r for r in R.ROWS}
    assert (rows["h36m_p1"].paper, rows["h36m_p2"].paper) == (13.4, 37.5)
    assert [r.key for r in R.select_rows(["table2"])] == ["h36m_p1", "h36m_p2"]


def test_h36m_sizes_change_only_known_settings():
    from deepfuse.demo_h36m import H36MDemoSettings

    base = H36MDemoSettings(quick=True, seed=3)
    s = base.replace(**R.H36M_SIZES["quick"])
    assert (s.seed, s.frames, s.max_steps, s.actions) == (3, 24, 30, ("Directions", "Photo", "Walking"))
    assert base.max_steps == 6 and base.key("synth") != s.key("synth")  # a copy; the sizes enter the key
    with pytest.raises(ArgumentError, match="max_step"):
        base.replace(max_step=3)


# --- report rows: a row that reads nothing, the Human3.6M rows without data -----------------------


def test_register_row_refuses_a_row_with_neither_an_arm_nor_a_run(monkeypatch):
    monkeypatch.setattr(R, "ROWS", list(R.ROWS))
    n = len(R.ROWS)
    with pytest.raises(ArgumentError, match="register_row: row 'extra' needs an arm"):
        R.register_row(R.Row("Extra", "extra", "a row that reads nothing"))
    assert len(R.ROWS) == n
    R.register_row(R.Row("Extra", "extra", "status row", run=lambda ctx: {"status": "skipped"}))
    R.register_row(R.Row("Extra", "extra_arm", "arm row", "vision"))
    assert [r.key for r in R.ROWS[n:]] == ["extra", "extra_arm"]
    row = R._aggregate(R.ROWS[n], {}, {})
    assert row["status"] == "skipped" and row["key"] == "extra"


def test_h36m_rows_report_not_run_without_their_data():
    rows = {r.key: r for r in R.ROWS}
    for p in (1, 2):
        assert rows[f"h36m_p{p}"].run({}) == {"status": "not run"}
