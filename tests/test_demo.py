"""Smoke test of ``deepfuse demo --quick`` (the README's main command, tiny version).

Runs the whole pipeline (synthetic data -> doctor -> convert -> train vision-only and fusion ->
evaluate -> report) on a few dozen frames; part of the normal test run (about a minute on two
cores), so CI exercises the demo end to end.
"""

from __future__ import annotations

import json
import re

from deepfuse.cli import main as cli_main


def test_demo_quick_runs_end_to_end(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli_main(["demo", "--quick", "--out", str(out), "--no-progress", "--seed", "1"]) == 0
    printed = capsys.readouterr().out
    for n in range(1, 7):
        assert f"[{n}/6]" in printed
    report = (out / "report.md").read_text()
    for heading in (
        "MPJPE on unseen subjects",
        "Full vs partial frames",
        "visual hull vs ground-truth root",
        "Training",
        "Per-joint confidence",
    ):
        assert heading in report, heading
    # Both models were calibrated on the validation split; the report shows it and the plot.
    assert re.search(r"^\| fusion \| -?[0-9.]+ \| -?[0-9.]+ \| -?[0-9.]+ \|", report, re.M), report
    assert "eval_hull/expected_vs_error_fusion.png" in report
    rows = {m.group(1): float(m.group(2)) for m in re.finditer(r"^\| ([^|]+?) \| ([0-9.]+) \|", report, re.M)}
    base = rows["grid centre (baseline: every joint at the grid centre)"]
    assert 100 < base < 1000
    assert rows["stage 2, fusion model (vision + IMU)"] > 0 and rows["stage 2, vision-only model"] > 0
    for p in ("eval_hull/metrics.json", "eval_hull/metrics.csv", "eval_hull/per_joint_tc21.png", "eval_hull/skeletons.png",
              "eval_hull/mcv_slices.png", "eval_gt/metrics.json", "train_fusion/model.safetensors",
              "train_vision/model.safetensors", "train_fusion/training_curves.png", "data/doctor_manifest.json"):  # fmt: skip
        assert (out / p).is_file(), p
    for img in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", report):
        assert (out / img).is_file(), img
    summary = json.loads((out / "demo_summary.json").read_text())
    assert set(summary["timings"]) == {"synth", "doctor", "convert", "train", "evaluate", "report"}
    # a second run resumes: every stage is found done (no new training)
    assert cli_main(["demo", "--quick", "--out", str(out), "--no-progress", "--seed", "1"]) == 0
    again = capsys.readouterr().out
    assert "already generated" in again and "already trained" in again
