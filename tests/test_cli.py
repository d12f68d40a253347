"""The ``deepfuse`` command line: one grammar for every subcommand, help for every option, fast
``--help``, one error path (one line, exit 1 or 2, 130 on Ctrl-C) and an install hint when an
optional dependency is missing."""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from deepfuse import cli

REPO = Path(__file__).resolve().parents[1]


def py(code: str, *args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, env=dict(os.environ))  # fmt: skip


def parse(command: str, *argv: str) -> argparse.Namespace:
    return cli.command_parser(command).parse_args(list(argv))


@pytest.mark.parametrize("command", sorted(cli.COMMANDS))
def test_every_option_has_help_and_a_log_level(command):
    parser = cli.command_parser(command)
    for action in parser._actions:
        if action.help == argparse.SUPPRESS:
            continue
        assert action.help and action.help.strip(), (command, action.option_strings or action.dest)
        if action.choices is not None and not isinstance(action.choices, dict):
            assert len(set(action.choices)) == len(list(action.choices)), (command, action.choices)
    assert parse(command, *_required(command), "--log-level", "ERROR").log_level == "error"
    text = parser.format_help()
    assert "--grid-centre" not in text and "--grid-center" not in text  # hidden aliases


def _required(command: str) -> list[str]:
    return {
        "synth": ["o"],
        "doctor": ["r"],
        "convert": ["r", "o"],
        "train": ["c"],
        "evaluate": ["w", "d"],
        "calibrate": ["w", "d"],
        "export": ["w", "--onnx", "o.onnx"],
        "predict": ["w", "r", "--out", "o"],
        "live": ["r", "--weights", "w"],
        "reproduce": ["o"],
    }.get(command, [])


def test_help_is_fast_and_imports_no_torch():
    code = (
        "import sys\nfrom deepfuse.cli import main\n"
        "for c in ('train', 'evaluate', 'export', 'demo', 'convert', 'doctor', 'synth'):\n"
        "    assert main([c, '--help']) == 0\n"
        "heavy = sorted(m for m in ('torch', 'safetensors', 'matplotlib', 'h5py', 'av') if m in sys.modules)\n"
        "assert not heavy, heavy\n"
    )
    p = py(code)
    assert p.returncode == 0, p.stderr
    assert "usage: deepfuse train" in p.stdout and "usage: deepfuse evaluate" in p.stdout


def test_lists_are_comma_separated_everywhere():
    want = [1, 2, 3]
    assert parse("convert", "r", "o", "--subjects", "1,2,3").subjects == want
    assert parse("convert", "r", "o", "--subjects", "S1,s2,3").subjects == want
    assert parse("synth", "o", "--subjects", "1,2,3").subjects == want
    assert parse("doctor", "r", "--subjects", "1,2,3").subjects == want
    assert parse("evaluate", "w", "d", "--subjects", "S1,2,3").subjects == "1,2,3"  # the text evaluate reads
    seqs = ["walking2", "acting3"]
    assert parse("convert", "r", "o", "--sequences", "Walking2,acting3").sequences == seqs
    assert parse("synth", "o", "--sequences", "walking2,acting3").sequences == seqs
    assert parse("doctor", "r", "--sequences", "walking2,acting3").sequences == seqs
    assert parse("convert", "r", "o", "--cameras", "1,3,5").cameras == [1, 3, 5]


def test_deprecated_forms_still_work(capsys):
    assert parse("synth", "o", "--subjects", "1", "2", "3").subjects == [1, 2, 3]
    assert "deprecated" in capsys.readouterr().err
    assert parse("doctor", "r", "--sequences", "S4:walking2").sequences == [(4, "walking2")]
    ns = parse("evaluate", "w", "d", "--grid-centre", "hull,GT")
    assert ns.grid_centre == "hull,gt" == parse("evaluate", "w", "d", "--center", "hull,gt").grid_centre
    assert parse("convert", "r", "o", "--grid-centre", "gt-bbox").center == "gt_bbox"


@pytest.mark.parametrize(
    "argv",
    [
        ["convert", "r", "o", "--subjects", "1,x"],
        ["convert", "r", "o", "--cameras", "2,2"],
        ["convert", "r", "o", "--center", "middle"],
        ["convert", "r", "o", "--compression-level", "10"],
        ["synth", "o", "--subjects", "0"],
        ["evaluate", "w", "d", "--center", "bogus"],
        ["evaluate", "w", "d", "--batch-size", "0"],
        ["evaluate", "w", "d", "--camera-subset", "x="],
        ["doctor", "r", "--sequences", "S1:"],
    ],
)
def test_bad_values_are_usage_errors(argv, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "usage: deepfuse" in err and "error: argument" in err and "Traceback" not in err


def test_errors_are_one_line_with_the_file(tmp_path, capsys):
    missing = tmp_path / "nothing"
    assert cli.main(["convert", str(missing), str(tmp_path / "o"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("deepfuse convert: error: ") and str(missing) in err[0]
    assert cli.main(["doctor", str(missing)]) == 1  # a missing input is 1 on every command (it was 2 here)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("deepfuse doctor: error: ") and str(missing) in err[0]


def test_log_level_is_set_once_for_the_command_and_restored(monkeypatch):
    import deepfuse.data.convert as cv

    logger = logging.getLogger("deepfuse")
    before = logger.level
    seen = {}

    def fake_run_cli(args):
        seen["level"] = logging.getLogger("deepfuse.data.convert").getEffectiveLevel()
        return 0

    monkeypatch.setattr(cv, "run_cli", fake_run_cli)
    assert cli.main(["convert", "r", "o", "--log-level", "error"]) == 0
    assert seen["level"] == logging.ERROR
    assert cli.main(["convert", "r", "o", "--log-level", "debug"]) == 0
    assert seen["level"] == logging.DEBUG
    assert logger.level == before


def test_warnings_are_shown_by_default_and_hidden_at_error(tmp_path):
    from deepfuse import synth

    root = tmp_path / "root"
    synth.generate(root, subjects=(1,), sequences=["walking2"], frames=2, render_scale=0.1, progress=False, seed=3)
    code = "import sys\nfrom deepfuse.cli import main\nsys.exit(main(sys.argv[1:]))\n"
    base = ["convert", str(root), str(tmp_path / "o"), "--center", "gt", "--no-progress"]
    shown = py(code, *base)
    assert shown.returncode == 0 and "WARNING deepfuse.data.totalcapture" in shown.stderr, shown.stderr
    hidden = py(code, *base, "--log-level", "error")
    assert hidden.returncode == 0 and "WARNING" not in hidden.stderr, hidden.stderr


@pytest.mark.parametrize(
    "blocked, argv, extra",
    [
        ("torch", ["train", "tiny"], "deepfuse[train]"),
        ("h5py", ["convert", "ROOT", "OUT", "--no-progress"], "deepfuse[data]"),
        ("torch", ["evaluate", "w.safetensors", "d"], "deepfuse[train]"),
    ],
)
def test_missing_optional_dependency_names_the_extra(blocked, argv, extra, tmp_path):
    code = (
        "import sys\n"
        f"sys.modules[{blocked!r}] = None  # as if it were not installed\n"
        "from deepfuse.cli import main\n"
        "sys.exit(main(sys.argv[1:]))\n"
    )
    argv = [str(tmp_path / "root") if a == "ROOT" else str(tmp_path / "out") if a == "OUT" else a for a in argv]
    if blocked == "h5py":  # a real tree, so that the run gets as far as writing a shard
        from deepfuse import synth

        synth.generate(tmp_path / "root", subjects=(1,), sequences=["walking2"], frames=2, render_scale=0.1,
                       progress=False, frame_mismatch=False)  # fmt: skip
    p = py(code, *argv)
    assert p.returncode == 1, p.stderr
    assert extra in p.stderr and "Traceback" not in p.stderr, p.stderr


def test_keyboard_interrupt_is_130(monkeypatch, capsys):
    import deepfuse.synth.cli as scli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(scli, "run_cli", interrupted)
    assert cli.main(["synth", "out"]) == 130
    assert "interrupted" in capsys.readouterr().err
