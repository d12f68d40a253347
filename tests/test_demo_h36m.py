"""Smoke test of ``deepfuse demo --dataset h36m --quick`` and of ``deepfuse evaluate``'s
Human3.6M options on its output (synthetic archive -> convert -> train p1/p2 -> evaluate)."""

from __future__ import annotations

import json

import pytest

from deepfuse.cli import main as cli_main
from deepfuse.h36m_protocols import evaluate_protocols, format_tables
from deepfuse.skeleton import H36M_ACTIONS
from reference import h36m_calibration_dir

CALIB = h36m_calibration_dir()
pytestmark = pytest.mark.skipif(not (CALIB / "camera-parameters.json").is_file(), reason="no Human3.6M calibration")


def test_h36m_demo_quick_and_protocol_evaluation(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("DEEPFUSE_H36M_CALIBRATION", str(CALIB))
    out = tmp_path / "demo"
    assert cli_main(["demo", "--dataset", "h36m", "--quick", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    for n in range(1, 6):
        assert f"[{n}/5]" in printed
    report = (out / "report.md").read_text()
    assert "## Protocol 1" in report and "## Protocol 2" in report
    assert "| Directions |" in report and "| Walking |" in report and "mean over actions" in report
    p1 = json.loads((out / "eval_p1" / "protocols.json").read_text())["stage2"]
    assert set(p1) == {"p1/h36m17", "p1/h36m14"} and p1["p1/h36m17"]["subjects"] == ["S11"]
    assert p1["p1/h36m17"]["metric"] == "pa_mpjpe" and p1["p1/h36m17"]["num_frames"] == 4  # frame 0 of 4 trials
    # the same weights through the command line: protocol 2 only, damaged S9 trials excluded
    cmd = ["evaluate", str(out / "train_p2" / "model.safetensors"), str(out / "shards"), "--protocols", "2",
           "--exclude-damaged", "--root-relative", "--no-plots", "--no-progress", "--device", "cpu",
           "--out", str(tmp_path / "ev")]  # fmt: skip
    assert cli_main(cmd) == 0
    assert "P2 MPJPE stage2" in capsys.readouterr().out
    p2 = json.loads((tmp_path / "ev" / "protocols.json").read_text())["stage2"]
    assert set(p2) == {"p2/h36m17", "p2/h36m14"}
    t = p2["p2/h36m17"]
    assert t["exclude_damaged"] and t["root_relative"] and t["subjects"] == ["S9", "S11"] and t["num_frames"] == 8
    assert set(t["actions"]) <= set(H36M_ACTIONS)
    # the function the reproduction command calls
    tabs = evaluate_protocols(out / "train_p1" / "model.safetensors", out / "shards", device="cpu")
    assert set(tabs) == {"stage1", "stage2"} and set(tabs["stage2"]) == {
        "p1/h36m17",
        "p1/h36m14",
        "p2/h36m17",
        "p2/h36m14",
    }
    assert tabs["stage2"]["p1/h36m17"].mean_of_actions == pytest.approx(p1["p1/h36m17"]["mean_of_actions"], rel=1e-9)
    assert "| Directions |" in format_tables(tabs)
    weights = str(out / "train_p1" / "model.safetensors")
    assert cli_main(["evaluate", weights, str(out / "shards"), "--protocols", "3"]) != 0
    capsys.readouterr()
    assert cli_main(["evaluate", weights, str(out / "data"), "--no-plots", "--device", "cpu"]) != 0
    assert "a Human3.6M root: convert it first" in capsys.readouterr().err
