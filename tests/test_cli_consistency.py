"""One grammar across the commands: option names, hidden aliases, help texts and ``--rows``.

* ``reproduce --rows``: every unknown name, even among good ones, is a usage error (exit 2) naming
  it and ``--rows`` (``rows`` from Python), listing the tables as the help spells them, with a
  suggestion for a near miss; it is refused before anything runs or is written, and before a
  missing ``--data`` folder (exit 1); lenient spellings of a table select the same rows;
* ``doctor`` takes ``--no-progress``, and its expected camera count is ``--expect-cameras N``
  (``convert --cameras`` is a list), ``--cameras N`` a hidden alias for older command lines;
* tracking has one name on every command: evaluate reads ``tracked`` as ``previous``, predict and
  live ``previous`` as ``tracked``, and each help gives the alias once; ``--centre``, ``--grid-centre``
  and ``--grid-center`` are hidden aliases wherever ``--center`` is, ``convert --batch-size`` one
  of ``--batch``;
* ``--threads`` help states the default (``DEEPFUSE_NUM_THREADS``, else all cores) and
  ``convert`` honours the variable, divided among its workers; ``evaluate`` and ``calibrate`` set
  the deepfuse and PyTorch thread counts from ``--threads`` as predict and live do; ``--device``
  help says what ``auto`` does;
* convert's config errors name the option typed on the command line, the field from Python;
* help texts: synth's usage shows one list per list option and its ``--frames`` help the presets'
  numbers; live speaks of its one sequence, predict of each; doctor's ``--sample-frames`` says
  what 0 does, predict's ``--split`` that Human3.6M roots take none;
* ``__all__``: skeleton lists exactly its public names, synth.pipeline leaves out the
  argument-name helpers, ``_cli_args`` lists every ``configure_*``;
* missing inputs of doctor and evaluate are MissingInputErrors naming the argument (exit 1 from
  doctor).

No test here runs ``deepfuse reproduce``: :func:`deepfuse.reproduce.reproduce` is replaced by a
function that fails the test should the checks let a bad ``--rows`` through.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import io
import math
import os
import sys
from pathlib import Path

import pytest

import deepfuse.reproduce as R
from deepfuse import _cli_args as A
from deepfuse._argnames import argument_names
from deepfuse.cli import command_parser
from deepfuse.cli import main as cli_main
from deepfuse.errors import ArgumentError, MissingInputError

_REQUIRED = {"evaluate": ["w", "d"], "calibrate": ["w", "d"], "convert": ["r", "o"],
             "predict": ["w", "r", "--out", "o"], "live": ["r", "--weights", "w"], "doctor": ["r"],
             "synth": ["o"], "reproduce": ["o"]}  # fmt: skip


def _parse(command: str, *argv: str) -> argparse.Namespace:
    return command_parser(command).parse_args([*_REQUIRED[command], *argv])


def _action(command: str, option: str) -> argparse.Action:
    (action,) = [a for a in command_parser(command)._actions if option in a.option_strings]
    return action


def _last_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return err.strip().splitlines()[-1]


# ------------------------------------------------------------------------------------------------
# reproduce --rows: every name must select something
# ------------------------------------------------------------------------------------------------


@pytest.fixture
def no_reproduction(monkeypatch):
    """deepfuse.reproduce.reproduce replaced: reaching it means a bad --rows got through."""

    def ran(*args, **kw):
        raise AssertionError(f"reproduce started with rows={kw.get('rows')!r}")

    monkeypatch.setattr(R, "reproduce", ran)


def test_one_unknown_row_among_good_ones_is_refused_naming_it():
    with pytest.raises(ArgumentError) as exc:
        R.select_rows(["cameras_shut", "nope"])
    msg = str(exc.value)
    assert msg.startswith("rows: unknown row key or table 'nope'; tables: "), msg
    assert "'cameras_shut'" not in msg  # the good name is not reported as unknown
    # the tables as --rows spells them, not squashed (camerasshut)
    assert "tables: table2, table3, table4, table5, table6, input, cameras_shut, imu_at_test_time, " in msg, msg
    assert "camerasshut" not in msg and "gridcentre" not in msg and "bf16vsfp32" not in msg, msg
    assert all(r.key in msg for r in R.ROWS)  # and every row key
    with pytest.raises(ArgumentError, match=r"^rows: unknown row keys or tables 'nope', 'imu_zz\*'"):
        R.select_rows(["nope", "t3_fusion", "imu_zz*"])  # a pattern that matches no key is unknown too


def test_a_near_miss_gets_a_suggestion():
    with pytest.raises(ArgumentError, match=r"'camera_shut' \(did you mean cameras_shut\?\)"):
        R.select_rows(["camera_shut"])
    with pytest.raises(ArgumentError, match=r"did you mean t3_fusion"):
        R.select_rows(["t3_fusoin"])


def test_the_help_lists_the_tables_select_rows_takes():
    assert tuple(R.table_keys()) == A.REPRODUCE_TABLES
    text = _action("reproduce", "--rows").help
    assert ", ".join(A.REPRODUCE_TABLES) in text, text
    tables = {R.table_key(r.table) for r in R.ROWS}
    for key in A.REPRODUCE_TABLES:  # each spelling selects exactly its table's rows
        assert R.select_rows([key]) == [r for r in R.ROWS if R.table_key(r.table) == key], key
    assert tables == set(A.REPRODUCE_TABLES)
    # lenient spellings (older command lines) select the same rows, in report order
    shut = [r for r in R.ROWS if r.table == "Cameras shut"]
    assert len(shut) == 10
    for spelling in ("cameras_shut", "Cameras shut", "camerasshut", "CAMERAS-SHUT"):
        assert R.select_rows([spelling]) == shut, spelling
    assert R.select_rows(["t3_fusion", "table3"]) == [r for r in R.ROWS if r.table == "Table 3"]


def test_table_key_spells_tables_as_the_help(monkeypatch):
    assert R.table_key("Table 3") == "table3" and R.table_key("Cameras shut") == "cameras_shut"
    assert R.table_key("bf16 vs fp32") == "bf16_vs_fp32" and R.table_key("IMU at test time") == "imu_at_test_time"


def test_cli_unknown_row_is_a_usage_error_before_anything_runs(tmp_path, capsys, no_reproduction):
    out = tmp_path / "rp"
    assert cli_main(["reproduce", str(out), "--tiny", "--rows", "cameras_shut,nope"]) == 2
    line = _last_line(capsys)
    assert line.startswith("deepfuse reproduce: error: --rows: unknown row key or table 'nope'; tables: table2, "), line
    assert " rows:" not in line.removeprefix("deepfuse reproduce: error: --rows:"), line
    assert not out.exists()


def test_run_cli_reports_the_bad_row_before_a_missing_data_folder(tmp_path, no_reproduction):
    ns = command_parser("reproduce").parse_args([str(tmp_path / "o"), "--data", str(tmp_path / "missing"),
                                                 "--rows", "t3_fusion,table9"])  # fmt: skip
    with pytest.raises(ArgumentError, match=r"^--rows: unknown row key or table 'table9'") as exc:
        R.run_cli(ns)
    assert not isinstance(exc.value, OSError)  # exit 2, not the missing --data's 1
    assert list(tmp_path.iterdir()) == []
    # outside run_cli the Python name again
    with pytest.raises(ArgumentError, match=r"^rows: unknown"):
        R.select_rows(["table9"])


# ------------------------------------------------------------------------------------------------
# doctor: --no-progress and --expect-cameras (--cameras hidden)
# ------------------------------------------------------------------------------------------------


class _TTY(io.StringIO):
    def isatty(self) -> bool:
        return True


class _Stop(Exception):
    pass


def _doctor_kwargs(monkeypatch, tmp_path, *argv: str) -> dict:
    """The keyword arguments ``deepfuse doctor`` hands :func:`diagnose` (stderr a terminal)."""
    from deepfuse.data import doctor

    seen: dict = {}

    def diagnose(root, **kw):
        seen.update(kw)
        raise _Stop

    monkeypatch.setattr(doctor, "diagnose", diagnose)
    monkeypatch.setattr(sys, "stderr", _TTY())
    ns = command_parser("doctor").parse_args([str(tmp_path), "--manifest", "-", *argv])
    with pytest.raises(_Stop):
        doctor.run_cli(ns)
    return seen


def test_doctor_no_progress(monkeypatch, tmp_path):
    assert _doctor_kwargs(monkeypatch, tmp_path)["progress"] is True  # a terminal: a bar by default
    assert _doctor_kwargs(monkeypatch, tmp_path, "--no-progress")["progress"] is False
    assert _action("doctor", "--no-progress").help == _action("convert", "--no-progress").help == "no progress bar"


def test_doctor_expect_cameras_and_the_old_spelling(monkeypatch, tmp_path):
    assert _doctor_kwargs(monkeypatch, tmp_path, "--expect-cameras", "4")["expected_cameras"] == 4
    assert _doctor_kwargs(monkeypatch, tmp_path, "--cameras", "6")["expected_cameras"] == 6  # old command lines
    assert _doctor_kwargs(monkeypatch, tmp_path)["expected_cameras"] == "layout"
    text = command_parser("doctor").format_help()
    assert "--expect-cameras N" in text and "--cameras" not in text, text
    assert _action("doctor", "--cameras").help == argparse.SUPPRESS
    with pytest.raises(SystemExit) as exc:
        _parse("doctor", "--expect-cameras", "0")
    assert exc.value.code == 2


def test_doctor_missing_root_is_a_missing_input_naming_root(tmp_path, capsys):
    from deepfuse.data import doctor

    missing, a_file = tmp_path / "nope", tmp_path / "f.txt"
    a_file.write_text("x")
    for root, why in ((missing, "dataset root folder not found"), (a_file, "a file, not a dataset root folder")):
        ns = command_parser("doctor").parse_args([str(root), "--manifest", "-"])
        with pytest.raises(MissingInputError, match=rf"^ROOT: {root}: {why}$"):
            doctor.run_cli(ns)
        assert cli_main(["doctor", str(root)]) == 1
        assert _last_line(capsys) == f"deepfuse doctor: error: ROOT: {root}: {why}"


# ------------------------------------------------------------------------------------------------
# One name for tracking, --centre everywhere, convert --batch-size
# ------------------------------------------------------------------------------------------------


def test_evaluate_takes_tracked_as_previous():
    assert _parse("evaluate", "--center", "tracked").grid_centre == "previous"
    assert _parse("evaluate", "--center", "hull,Tracked").grid_centre == "hull,previous"
    assert _parse("evaluate", "--center", "previous").grid_centre == "previous"
    assert _parse("predict", "--center", "previous").center == "tracked"  # the reverse
    assert _parse("live", "--center", "previous").center == "tracked"
    from deepfuse.evaluation import parse_center_modes

    assert parse_center_modes("tracked") == ["previous"]  # evaluate_weights(center="tracked") too
    assert parse_center_modes("hull,tracked,previous") == ["hull", "previous"]
    with pytest.raises(ArgumentError, match=r"expected one of gt, gt_bbox, hull, previous, tracked \(= previous\)"):
        parse_center_modes("nope")


def test_bad_centre_mode_names_the_other_names(capsys):
    with pytest.raises(SystemExit):
        _parse("evaluate", "--center", "nope")
    assert _last_line(capsys).endswith(
        "argument --center: expected one of hull, gt, gt_bbox, previous, tracked (= previous), got 'nope'"
    )
    with pytest.raises(SystemExit):
        _parse("predict", "--center", "gt")
    assert _last_line(capsys).endswith(
        "argument --center: expected one of tracked, hull, previous (= tracked), got 'gt'"
    )


def test_the_centre_help_says_both_names_once():
    ev = _action("evaluate", "--center").help
    assert ev.count("tracked") == 1 and ev.count("previous") >= 1, ev
    for command in ("predict", "live"):
        text = _action(command, "--center").help
        assert text.count("previous") == 1 and text.count("tracked") >= 1, (command, text)


@pytest.mark.parametrize(
    "command, dest, value, stored",
    [("evaluate", "grid_centre", "gt", "gt"), ("calibrate", "grid_centre", "gt", "gt"), ("convert", "center", "gt", "gt"),
     ("predict", "center", "tracked", "tracked"), ("live", "center", "hull", "hull")],
)  # fmt: skip
def test_centre_is_a_hidden_alias_wherever_center_is(command, dest, value, stored):
    for option in ("--center", "--centre", "--grid-centre", "--grid-center"):
        assert getattr(_parse(command, option, value), dest) == stored, (command, option)
    text = command_parser(command).format_help()
    assert "--center" in text and "--centre" not in text and "--grid-cent" not in text, text


def test_convert_batch_size_is_a_hidden_alias_of_batch():
    assert _parse("convert", "--batch-size", "7").batch == 7
    assert _parse("convert", "--batch", "5").batch == 5 and _parse("convert").batch == 16
    assert "--batch-size" not in command_parser("convert").format_help()
    with pytest.raises(SystemExit):
        _parse("convert", "--batch-size", "0")


# ------------------------------------------------------------------------------------------------
# --threads defaults (convert honours DEEPFUSE_NUM_THREADS) and --device auto
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("command", ["convert", "predict", "live"])
def test_threads_help_states_the_default(command):
    text = _action(command, "--threads").help
    assert "DEEPFUSE_NUM_THREADS" in text and "all cores" in text and "1..1024" in text, text
    assert ("--workers" in text) == (command == "convert"), text


@pytest.mark.parametrize("command", ["evaluate", "calibrate", "predict", "live"])
def test_device_help_says_what_auto_does(command):
    text = _action(command, "--device").help
    assert "auto" in text and "CUDA when available, else the CPU" in text and "cuda:N" in text, text


@pytest.fixture(scope="module")
def studio(tmp_path_factory) -> Path:
    """A tiny synthetic TotalCapture capture: S4 walking2 and acting3, 4 frames of 120x68 mattes."""
    from deepfuse.synth import generate

    root = tmp_path_factory.mktemp("consistency") / "studio"
    generate(root, subjects=(4,), sequences={4: ["walking2", "acting3"]}, frames=4, render_scale=0.0625,
             progress=False, frame_mismatch=False)  # fmt: skip
    return root


def test_convert_threads_default_is_deepfuse_num_threads_divided_among_workers(studio, tmp_path, monkeypatch):
    """The task's thread count without ``threads``: the variable (a count no machine's core count
    equals here), divided among the processes working at once; the tasks are recorded, not run."""
    from deepfuse import _pool
    from deepfuse.data import convert as cv

    seen: list[int] = []
    monkeypatch.setattr(_pool, "run_tasks", lambda fn, tasks, **kw: seen.extend(t["threads"] for t in tasks))
    n = (os.cpu_count() or 1) + 5
    monkeypatch.setenv("DEEPFUSE_NUM_THREADS", str(n))
    rep = cv.convert(studio, tmp_path / "a", progress=False)
    assert rep["threads"] == n and seen == [n, n], (rep["threads"], seen)
    seen.clear()
    rep = cv.convert(studio, tmp_path / "b", workers=2, progress=False)
    assert rep["threads"] == n // 2 and seen == [n // 2] * 2, (rep["threads"], seen)
    seen.clear()
    assert cv.convert(studio, tmp_path / "c", threads=3, progress=False)["threads"] == 3  # given: as given
    monkeypatch.setenv("DEEPFUSE_NUM_THREADS", "0")
    with pytest.raises(ArgumentError, match="DEEPFUSE_NUM_THREADS"):
        cv.convert(studio, tmp_path / "d", progress=False)
    assert not (tmp_path / "d").exists()


# ------------------------------------------------------------------------------------------------
# convert's config errors name the option typed
# ------------------------------------------------------------------------------------------------


def test_convert_threshold_names_the_option(tmp_path, capsys):
    from deepfuse.data.convert import ConvertConfig

    argv = ["convert", str(tmp_path / "root"), str(tmp_path / "out"), "--no-progress", "--threshold", "2"]
    assert cli_main(argv) == 2
    assert _last_line(capsys) == "deepfuse convert: error: --threshold: must be in [0, 1], got 2.0"
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(ArgumentError, match=r"^threshold: must be in \[0, 1\], got 2"):  # the Python API
        ConvertConfig(threshold=2).validate()


@pytest.mark.parametrize(
    "field, value, option",
    [("hull_floor", math.nan, "--hull-floor"), ("margin", -1, "--margin"), ("hull_min_views", 0, "--hull-min-views"),
     ("hull_side", 5.0, "--hull-side"), ("batch", 0, "--batch"), ("distortion", "x", "--distortion")],
)  # fmt: skip
def test_convert_config_errors_name_the_option_on_the_command_line(field, value, option):
    from deepfuse.data import convert as cv

    with argument_names(cv.CLI_NAMES), pytest.raises(ArgumentError, match=rf"^{option}: "):
        cv.ConvertConfig(**{field: value}).validate()
    with pytest.raises(ArgumentError, match=rf"^{field}: "):
        cv.ConvertConfig(**{field: value}).validate()


def test_convert_cli_names_map_each_config_field_to_its_option():
    from deepfuse.data import convert as cv

    options = {s for a in command_parser("convert")._actions for s in a.option_strings}
    for f in dataclasses.fields(cv.ConvertConfig):
        option = "--" + f.name.replace("_", "-")
        if option in options and f.name not in ("compression", "compression_level"):  # parser choices/range
            assert cv.CLI_NAMES.get(f.name) == option, f.name
    assert all(v in options for v in cv.CLI_NAMES.values() if v.startswith("--"))


# ------------------------------------------------------------------------------------------------
# help texts
# ------------------------------------------------------------------------------------------------


def test_synth_usage_shows_one_list_and_still_reads_the_old_form(capsys):
    parser = command_parser("synth")
    usage = parser.format_usage()
    assert "[--subjects 1,2,...]" in usage and "[--sequences NAME,...]" in usage, usage
    assert "..." + " [" not in usage and "...]]" not in usage, usage  # no "1,2,... [1,2,... ...]"
    assert "  --subjects 1,2,...  " in parser.format_help() or "  --subjects 1,2,...\n" in parser.format_help()
    assert parser.parse_args(["o", "--subjects", "1", "2"]).subjects == [1, 2]  # deprecated, still read
    assert "space-separated --subjects values are deprecated" in capsys.readouterr().err


def test_synth_frames_help_gives_the_presets_numbers():
    from deepfuse.synth.pipeline import PRESETS, resolve_jobs

    for name in ("demo", "full", "train", "test"):
        assert A.SYNTH_DEFAULT_FRAMES[name] == PRESETS[name]["frames"], name
    assert {j.frames for j in resolve_jobs([1], ["walking1"])} == {A.SYNTH_DEFAULT_FRAMES["list"]}
    text = _action("synth", "--frames").help
    assert f"default {PRESETS['demo']['frames']} for the demo preset" in text, text
    assert f"{PRESETS['full']['frames']} for full, train and test" in text and "preset's" not in text, text


def test_live_speaks_of_one_sequence_predict_of_each():
    for option in ("--render", "--max-frames"):
        assert "per sequence" in _action("predict", option).help
        live = _action("live", option).help
        assert "per sequence" not in live and "of the sequence" in live, live


def test_doctor_sample_frames_help_says_what_zero_does():
    text = _action("doctor", "--sample-frames").help
    assert "0: no reprojection check" in text, text


def test_predict_split_help_says_human36m_roots_take_none():
    action = _action("predict", "--split")
    assert "p1_train" not in action.choices  # predict selects no Human3.6M protocol split
    assert "Human3.6M" in action.help and "--subjects" in action.help, action.help


# ------------------------------------------------------------------------------------------------
# __all__ hygiene; MissingInputError
# ------------------------------------------------------------------------------------------------


def test_skeleton_all_lists_its_public_names():
    from deepfuse import skeleton

    tree = ast.parse(Path(skeleton.__file__).read_text(encoding="utf-8"))
    defined = set()
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            defined.add(node.name)
        elif isinstance(node, ast.Assign):
            defined |= {t.id for t in node.targets if isinstance(t, ast.Name)}
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            defined.add(node.target.id)
    public = {n for n in defined if not n.startswith("_")}
    assert set(skeleton.__all__) == public and len(skeleton.__all__) == len(public)


def test_pipeline_no_longer_exports_the_argument_name_helpers():
    from deepfuse import _argnames
    from deepfuse.synth import pipeline

    assert "argument_names" not in pipeline.__all__ and "argument_name" not in pipeline.__all__
    assert pipeline.argument_name is _argnames.argument_name  # in-repo imports keep working
    ns: dict = {}
    exec("from deepfuse.synth.pipeline import *", ns)
    assert "argument_names" not in ns and "generate" in ns


def test_cli_args_all_lists_every_configure_function():
    configure = {n for n in vars(A) if n.startswith("configure_") and callable(getattr(A, n))}
    assert {"configure_calibrate", "configure_reproduce"} <= configure
    assert configure <= set(A.__all__), configure - set(A.__all__)


def test_evaluate_missing_inputs_are_missing_input_errors(tmp_path):
    from deepfuse import evaluation as ev

    missing = tmp_path / "nope"
    with pytest.raises(MissingInputError, match=rf"^data: {missing}: no such shard folder or TotalCapture root$"):
        ev.open_source(missing, ev.Selection(), [], [])
    with argument_names(ev.CLI_NAMES), pytest.raises(MissingInputError, match=rf"^DATA: {missing}: no such"):
        ev.open_source(missing, ev.Selection(), [], [])
    with pytest.raises(MissingInputError, match=rf"^--mattes-root {missing}: no such folder"):
        ev._check_mattes_root(missing)


class _Stop(Exception):
    pass


@pytest.mark.parametrize(("command", "module", "target"), [
    ("evaluate", "deepfuse.evaluation", "evaluate_weights"),
    ("calibrate", "deepfuse.calibrate", "calibrate_weights"),
])  # fmt: skip
def test_threads_option_sets_the_voxeliser_and_torch_defaults(monkeypatch, tmp_path, command, module, target):
    """``evaluate`` and ``calibrate`` take ``--threads`` as predict and live do: the deepfuse
    default (DEEPFUSE_NUM_THREADS) and PyTorch's intra-op threads, set before the work."""
    import importlib

    import torch

    import deepfuse as df
    from deepfuse.cli import command_parser

    mod = importlib.import_module(module)
    seen = {}

    def record(*args, **kwargs):
        seen.update(deepfuse=df.get_num_threads(), torch=torch.get_num_threads())
        raise _Stop

    monkeypatch.setattr(mod, target, record)
    before = torch.get_num_threads()
    args = command_parser(command).parse_args(["w.safetensors", str(tmp_path), "--threads", "3"])
    try:
        with pytest.raises(_Stop):
            mod.run_cli(args)
    finally:
        df.set_num_threads(None)
        torch.set_num_threads(before)
    assert seen == {"deepfuse": 3, "torch": 3}
    with pytest.raises(SystemExit) as info:
        command_parser(command).parse_args(["w.safetensors", str(tmp_path), "--threads", "0"])
    assert info.value.code == 2
