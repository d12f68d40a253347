"""deepfuse demo: the text of ``report.md`` (``_write_report``) and its small formatters
(durations, strides, table cells, markdown tables), checked against hand-written expected lines
on hand-made numbers, without running the pipeline."""

from __future__ import annotations

import math

import pytest

from deepfuse import demo as D


@pytest.mark.parametrize(
    ("seconds", "text"),
    [
        (0.0, "0 s"),
        (59.4, "59 s"),
        (119.4, "119 s"),
        (119.6, "2.0 min"),
        (120.0, "2.0 min"),
        (150.0, "2.5 min"),
        (3600.0, "60.0 min"),
    ],  # fmt: skip
)
def test_durations_are_seconds_below_two_minutes_else_minutes(seconds, text):
    assert D._fmt_s(seconds) == text


@pytest.mark.parametrize(
    ("n", "text"),
    [
        (1, "every frame"),
        (2, "every 2nd frame"),
        (3, "every 3rd frame"),
        (4, "every 4th frame"),
        (12, "every 12th frame"),
        (21, "every 21st frame"),
        (22, "every 22nd frame"),
        (23, "every 23rd frame"),
        (111, "every 111th frame"),
        (113, "every 113th frame"),
    ],
)
def test_evaluation_stride_in_words(n, text):
    assert D._ordinal(n) == text


@pytest.mark.parametrize(
    ("v", "text"), [(None, "-"), (math.nan, "-"), (math.inf, "-"), (-math.inf, "-"), (12.34, "12.3"), (0.0, "0.0")]
)
def test_table_cell_is_one_decimal_or_a_dash(v, text):
    assert D._cell(v) == text


@pytest.mark.parametrize(("ks", "text"), [([1, 2, 3], "S1-S3"), ([4, 5], "S4-S5"), ([4], "S4"), ([1, 4], "S1, S4")])
def test_subjects_in_headings_are_a_range_when_consecutive(ks, text):
    assert D._subject_names(ks) == text


def test_full_demo_report_names_s1_s3_seen_and_s4_s5_unseen(tmp_path):
    """The full demo's subjects (S1-S5): seen S1-S3 and unseen S4-S5 in the headings."""
    s = D.DemoSettings(quick=False)
    lines = D._report_results(s, _info(tmp_path, 10))
    assert "## MPJPE on unseen subjects (S4-S5), grid centred on the visual hull" in lines
    assert any(ln.startswith("| method | seen S1-S3 (") and "| unseen S4-S5 (" in ln for ln in lines)


def test_markdown_table_left_aligns_the_first_column_and_right_aligns_the_rest():
    assert D._table(["a", "b", "c"], [["x", "1", "2"], ["y", "3", "4"]]) == (
        "| a | b | c |\n|---|---:|---:|\n| x | 1 | 2 |\n| y | 3 | 4 |"
    )
    assert D._table(["only"], []) == "| only |\n|---|"


def _info(out, n_unseen_partial):
    """Hand-made evaluation, training and confidence numbers for a quick demo (S1 seen, S4 unseen)."""
    grid = {"unseen_21": 200.04, "unseen_16": 190.0, "unseen_pa_21": 150.0, "seen_21": 210.0,
            "unseen_full_21": 201.0, "unseen_partial_21": None}  # fmt: skip
    fusion = {"unseen_21": 12.34, "unseen_16": 11.0, "unseen_pa_21": 9.96, "seen_21": 8.0,
              "unseen_full_21": 12.0, "unseen_partial_21": 13.0}  # fmt: skip
    hull = {"n": 10, "n_unseen": 4, "n_seen": 6, "n_unseen_partial": n_unseen_partial, "n_unseen_full": 3,
            "methods": {"grid_centre": grid, "stage2_fusion": fusion}}  # fmt: skip
    gt = {"methods": {"stage2_fusion": {"unseen_21": 33.33}}}
    train = {
        "vision": {"global_step": 24, "samples_per_s": None, "seconds": 130.0, "val_initial": None,
                   "val": {"mpjpe_stage1": 50.0, "mpjpe_stage2": 40.04, "baseline_grid_centre": math.nan},
                   "curves": str(out / "train_vision" / "curves.png")},
        "fusion": {"global_step": 25, "samples_per_s": 3.26, "seconds": 30.0, "val_initial": {"mpjpe_stage2": 99.0},
                   "val": None, "curves": None},
    }  # fmt: skip
    confidence = {
        "vision": {"spearman": -0.1},
        "fusion": {"spearman": -0.5, "spearman_within_joint": 0.25,
                   "expected_error": {"spearman": 0.6, "spearman_joint_level": 0.4, "mean_abs_diff_mm": 3.21}},
    }  # fmt: skip
    files = {"per_joint_tc21": str(out / "eval_hull" / "pj.png"), "skeletons": "",
             "sequence_S4_walking2": str(out / "eval_hull" / "seq.png"),
             "expected_vs_error_fusion": str(out / "eval_hull" / "x.png")}  # fmt: skip
    data = {"frames": 100, "subjects": 2, "image": "480x270", "doctor_errors": 0, "doctor_warnings": 1,
            "train_frames": 60, "test_frames": 40}  # fmt: skip
    return {"machine": "m", "data": data, "tables": {"hull": hull, "gt": gt}, "train": train,
            "confidence": confidence, "eval_files": files}  # fmt: skip


def _report(tmp_path, n_unseen_partial=1):
    s = D.DemoSettings(quick=True, seed=7)
    path = D._write_report(tmp_path, s, {"synth": 30.0, "train": 150.0}, _info(tmp_path, n_unseen_partial))
    assert path == tmp_path / "report.md"
    return path.read_text()


def test_report_intro_states_settings_times_and_subjects(tmp_path):
    lines = _report(tmp_path).splitlines()
    assert lines[0] == "# deepfuse demo report (quick smoke run: tiny data, not a result)"
    text = "\n".join(lines)
    assert "seed 7)" in text
    assert "Total time: 3.0 min (synth 30 s, train 2.5 min)." in text
    assert "(S1: training sequences)" in text and "test sequences of S1, S4;" in text
    assert "every 2nd frame evaluated: 10 frames, 4 of the unseen subjects S4)." in text


def test_report_result_tables_hold_each_present_method_in_order(tmp_path):
    lines = _report(tmp_path).splitlines()
    grid = "| grid centre (baseline: every joint at the grid centre) "
    fusion = "| stage 2, fusion model (vision + IMU) "
    # MPJPE 21 / 16 / PA, then full / partial, then hull / gt centring, then seen / unseen
    for row in (grid + "| 200.0 | 190.0 | 150.0 |", fusion + "| 12.3 | 11.0 | 10.0 |", grid + "| 201.0 | - |",
                fusion + "| 12.0 | 13.0 |", grid + "| 200.0 | - |", fusion + "| 12.3 | 33.3 |",
                grid + "| 210.0 | 200.0 |", fusion + "| 8.0 | 12.3 |"):  # fmt: skip
        assert row in lines
    first = lines.index("| method | MPJPE 21 | MPJPE 16 | PA-MPJPE 21 |")
    assert lines[first + 1] == "|---|---:|---:|---:|"
    assert lines[first + 2].startswith(grid) and lines[first + 3].startswith(fusion)
    assert not any(ln.startswith("| stage 1,") or ln.startswith("| stage 2, vision") for ln in lines)
    # the quick demo's subjects (S1 seen, S4 unseen), not the full demo's S1-S3 / S4-S5
    assert "| method | seen S1 (6 frames) | unseen S4 (4 frames) |" in lines
    assert "## MPJPE on unseen subjects (S4), grid centred on the visual hull" in lines
    assert "over 4 frames; 21 and 16 joints" in "\n".join(lines)
    assert "(1 partial, 3 full frames)" in "\n".join(lines)


def test_report_warns_of_too_few_partial_frames_below_fifty_only(tmp_path):
    assert "Only 49 partial frames: too few" in _report(tmp_path, 49)
    assert "too few for a reliable comparison" not in _report(tmp_path, 50)


def test_report_training_table_and_curves(tmp_path):
    lines = _report(tmp_path).splitlines()
    assert "| vision | 24 | 0.0 | 2.2 min | - | 50.0 | 40.0 | - |" in lines
    assert "| fusion | 25 | 3.3 | 30 s | 99.0 | - | - | - |" in lines
    assert "up to 16 frames held out" in "\n".join(lines)
    assert "![training curves, vision](train_vision/curves.png)" in lines
    assert not any(ln.startswith("![training curves, fusion]") for ln in lines)


def test_report_confidence_table_and_plot(tmp_path):
    lines = _report(tmp_path).splitlines()
    assert "| vision | -0.100 | nan | - | - | - |" in lines
    assert "| fusion | -0.500 | 0.250 | 0.600 | 0.400 | 3.2 |" in lines
    assert "![error vs expected error, fusion](eval_hull/x.png)" in lines


def test_report_without_confidence_has_no_confidence_section(tmp_path):
    info = _info(tmp_path, 1)
    info["confidence"] = {}
    text = D._write_report(tmp_path, D.DemoSettings(quick=False), {"synth": 1.0}, info).read_text()
    assert "Per-joint confidence" not in text and "expected error" not in text
    assert text.startswith("# deepfuse demo report\n")


def test_report_plots_link_only_the_files_there_relative_to_out(tmp_path):
    lines = _report(tmp_path).splitlines()
    assert "![per-joint error, 21 joints](eval_hull/pj.png)" in lines
    assert not any(ln.startswith("![3D skeletons") or ln.startswith("![MCV slices") for ln in lines)
    assert "![per-frame error along S4 walking2 (partial frames shaded)](eval_hull/seq.png)" in lines
    assert lines[-2] == "- data: `data/` (TotalCapture layout), `data/doctor_manifest.json`, shards in `shards/`"
