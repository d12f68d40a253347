"""Exit codes of the command line, every command alike (python/deepfuse/cli.py, README "Command
line"): 1 when the command fails (a missing input path, bad data, a selection that leaves no
frame), 2 for a usage error found before anything runs (a bad option value, no command).

* a missing input path is 1 on every command (doctor's ROOT, train's config or its ``extends``,
  convert's root), one line naming the path, nothing written; a config that does not parse is 1,
  a bad value in it 2;
* an empty selection is 1 on evaluate, calibrate, predict and convert, nothing written; from
  Python it is an EmptySelectionError, a ValueError;
* a ``doctor --manifest`` that cannot be a file (a folder, a path under a file, the default
  target a folder) is refused with 1 before anything is printed and before ROOT is looked at, as
  every unusable output path is (tests/test_exit_paths.py); a write that still fails after the
  table is 1 too, and so is a report with errors;
* ``deepfuse`` alone follows argparse's convention for a missing subcommand (usage and one error
  line on stderr, exit 2); help and version are 0 on stdout, an unknown command or option 2;
* ``doctor --cameras N`` other than the layout's count (4 per Human3.6M trial) is a warning (1
  with ``--strict``); ``diagnose(expected_cameras=...)`` checks its argument.
"""

from __future__ import annotations

import errno
import json
import shutil
from pathlib import Path

import pytest

from deepfuse import cli
from deepfuse.cli import main as cli_main
from deepfuse.errors import ArgumentError, DeepfuseError, FormatError

#: the four cameras of every Human3.6M trial (the dataset's camera ids, in its order)
H36M_CAMERAS = ("54138969", "55011271", "58860488", "60457274")


def _outcome(capsys, argv: list[str]) -> tuple[int, str, list[str]]:
    """(exit status, stdout, stderr lines) of ``deepfuse argv``; never a traceback."""
    rc = cli_main([str(a) for a in argv])
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err, cap.err
    return rc, cap.out, cap.err.strip().splitlines()


@pytest.fixture(scope="module")
def h36m_root(tmp_path_factory) -> Path:
    """A synthetic Human3.6M root: S1 Walking, 2 frames (the real 4 cameras)."""
    from reference import h36m_calibration_dir

    calib = h36m_calibration_dir()
    if not (calib / "camera-parameters.json").is_file():
        pytest.skip("real H36M cameras not found")
    from deepfuse.synth.h36m import generate_h36m

    return generate_h36m(tmp_path_factory.mktemp("h36m") / "h36", subjects=(1,), actions=("Walking",), frames=2,
                         calibration=calib, progress=False)  # fmt: skip


# --------------------------------------------------------------------------------------------------
# the rule itself
# --------------------------------------------------------------------------------------------------


def test_exit_status_of_each_error_class():
    """2 only for a bad value (an ArgumentError); a missing file is 1 even where it is raised as an
    ArgumentError, as a missing training config is (ConfigNotFoundError: a ConfigError)."""
    from deepfuse.errors import MissingInputError
    from deepfuse.evaluation import EmptySelectionError
    from deepfuse.train import EmptySplitError
    from deepfuse.train_config import ConfigError, ConfigNotFoundError

    cases = [
        (ArgumentError("x"), 2),
        (ConfigError("train.epochs: bad"), 2),
        (ConfigNotFoundError("config 'nope.json': no such file"), 1),
        (FormatError("bad", "f.txt", 3), 1),
        (FileNotFoundError("gone"), 1),
        (PermissionError(errno.EACCES, "Permission denied", "f"), 1),
        (EmptySelectionError("no frames"), 1),
        (MissingInputError("onnx: no ONNX file at x.onnx"), 1),
        (EmptySplitError("data.train_sequences: 'train' selects no frame in shards"), 1),  # a ConfigError too
    ]
    assert issubclass(EmptySplitError, ConfigError) and issubclass(MissingInputError, FileNotFoundError)
    for exc, code in cases:
        assert cli.exit_status(exc) == code, exc
    # an empty selection is a ValueError (callers catching ValueError keep working) and a DeepfuseError
    assert issubclass(EmptySelectionError, ValueError) and issubclass(EmptySelectionError, DeepfuseError)
    assert not issubclass(EmptySelectionError, ArgumentError)


# --------------------------------------------------------------------------------------------------
# a missing input path is 1, on every command
# --------------------------------------------------------------------------------------------------


def test_missing_input_paths_exit_1_naming_the_path(tmp_path, capsys):
    missing = tmp_path / "nope"
    a_file = tmp_path / "f.txt"
    a_file.write_text("x")
    cases = [
        (["doctor", missing], f"deepfuse doctor: error: ROOT: {missing}: dataset root folder not found"),
        (["doctor", a_file], f"deepfuse doctor: error: ROOT: {a_file}: a file, not a dataset root folder"),
        (["train", tmp_path / "nope.json"], f"deepfuse train: error: config '{tmp_path / 'nope.json'}': no such file"),
        (["train", tmp_path], f"deepfuse train: error: config '{tmp_path}': a folder, not a config file"),
        (["convert", missing, tmp_path / "o", "--no-progress"], f"deepfuse convert: error: {missing}: "),
    ]
    for argv, start in cases:
        rc, out, err = _outcome(capsys, argv)
        assert (rc, out, len(err)) == (1, "", 1), (argv, rc, out, err)
        assert err[0].startswith(start), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt"]  # nothing written anywhere
    # a config that exists but does not parse is 1; a bad value in it is 2
    bad = tmp_path / "bad.json"
    bad.write_text("{bad")
    assert _outcome(capsys, ["train", bad])[0] == 1
    bad.write_text('{"train": {"epochs": 0}}')
    rc, _, err = _outcome(capsys, ["train", bad, "--print-config"])
    assert rc == 2 and err[-1].startswith("deepfuse train: error: train.epochs: "), err


def test_missing_extends_of_a_config_is_a_missing_file(tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"extends": str(tmp_path / "base.json")}))
    rc, out, err = _outcome(capsys, ["train", cfg, "--print-config"])
    assert (rc, out, len(err)) == (1, "", 1) and "extends" in err[0] and "base.json" in err[0], err


# --------------------------------------------------------------------------------------------------
# an empty selection is 1, on every command
# --------------------------------------------------------------------------------------------------


def test_empty_selection_exits_1_on_every_command(tiny_capture_gt, tmp_path, capsys):
    root, weights = tiny_capture_gt
    cases = [
        (["evaluate", weights, root, "--subjects", "9", "--out", tmp_path / "e", "--device", "cpu"],
         "deepfuse evaluate: error: no frames to evaluate"),
        (["evaluate", weights, root, "--sequences", "acting3", "--out", tmp_path / "e", "--device", "cpu"],
         "deepfuse evaluate: error: no frames to evaluate"),
        (["calibrate", weights, root, "--subjects", "9", "--out", tmp_path / "c.safetensors", "--device", "cpu"],
         "deepfuse calibrate: error: no frames to calibrate on"),
        (["calibrate", weights, root, "--split", "all", "--max-frames", "1", "--out", tmp_path / "c.safetensors",
          "--device", "cpu"], "deepfuse calibrate: error: 1 frame to calibrate on"),
        (["predict", weights, root, "--subjects", "9", "--out", tmp_path / "p", "--device", "cpu"],
         "deepfuse predict: error: "),
        (["convert", root, tmp_path / "s", "--subjects", "9"], "deepfuse convert: error: no sequence"),
    ]  # fmt: skip
    for argv, start in cases:
        rc, out, err = _outcome(capsys, [*argv, "--no-progress"])
        assert (rc, out) == (1, ""), (argv, rc, err)
        assert err[-1].startswith(start), err
    assert list(tmp_path.iterdir()) == []  # nothing written: no report folder, no weights file


def test_empty_selection_through_the_api_is_a_value_error(tiny_capture_gt, tmp_path):
    from deepfuse.calibrate import calibrate_weights
    from deepfuse.evaluation import EmptySelectionError, evaluate_weights

    root, weights = tiny_capture_gt
    with pytest.raises(EmptySelectionError, match="no frames to evaluate"):
        evaluate_weights(weights, root, out_dir=tmp_path / "e", device="cpu", subjects=[9])
    with pytest.raises(ValueError, match="no frames to calibrate on"):
        calibrate_weights(weights, root, out=tmp_path / "c.safetensors", device="cpu", subjects=[9])
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------
# doctor --manifest
# --------------------------------------------------------------------------------------------------


def test_doctor_manifest_that_cannot_be_a_file_is_refused_before_any_output(tiny_capture_gt, tmp_path, capsys):
    root, _ = tiny_capture_gt
    folder = tmp_path / "m"
    folder.mkdir()
    a_file = tmp_path / "f.txt"
    a_file.write_text("x")
    cases = [
        (folder, f"deepfuse doctor: error: --manifest: {folder} is a folder, not a file"),
        (a_file / "m.json", f"deepfuse doctor: error: --manifest: {a_file} is a file, not a folder"),
    ]
    for manifest, line in cases:
        rc, out, err = _outcome(capsys, ["doctor", root, "--no-mattes", "--manifest", manifest])
        assert (rc, out, err) == (1, "", [line])  # an unusable output path: 1, before any output
    # before the ROOT is looked at
    rc, out, err = _outcome(capsys, ["doctor", tmp_path / "nope", "--manifest", folder])
    assert (rc, out, len(err)) == (1, "", 1) and "--manifest" in err[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.txt", "m"] and list(folder.iterdir()) == []
    assert not (root / "doctor_manifest.json").exists()
    # the default target, ROOT/doctor_manifest.json, is checked as well, with the way out
    copy = tmp_path / "root"
    shutil.copytree(root, copy)
    (copy / "doctor_manifest.json").mkdir()
    rc, out, err = _outcome(capsys, ["doctor", copy, "--no-mattes"])
    assert (rc, out) == (1, "") and err == [
        f"deepfuse doctor: error: {copy / 'doctor_manifest.json'} is a folder, not a file: pass --manifest PATH to "
        "write the manifest elsewhere, or --manifest - for none"
    ]


def test_doctor_manifest_write_failing_after_the_table_is_1(tiny_capture_gt, tmp_path, capsys, monkeypatch):
    """The target is checked up front; should the write fail anyway (a full disk), the table is
    out already: the command failed (1), it is no usage error (2)."""
    from deepfuse.data import doctor

    root, _ = tiny_capture_gt

    def full(report, path):
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(doctor, "write_manifest", full)
    target = tmp_path / "m.json"
    rc, out, err = _outcome(capsys, ["doctor", root, "--no-mattes", "--manifest", target])
    assert rc == 1 and out.startswith(f"deepfuse doctor: {root}\n") and "S4 walking2" in out, out
    assert err == [f"deepfuse doctor: error: cannot write the manifest {target}: No space left on device"]
    monkeypatch.undo()
    rc, out, _ = _outcome(capsys, ["doctor", root, "--no-mattes", "--manifest", target])  # the same run, writable
    assert rc == 0 and out.endswith(f"manifest: {target}\n")
    assert json.loads(target.read_text())["summary"]["errors"] == 0


def test_doctor_report_with_errors_is_1(tiny_capture_gt, capsys):
    root, _ = tiny_capture_gt
    rc, out, _ = _outcome(capsys, ["doctor", root, "--no-mattes", "--subjects", "9", "--manifest", "-"])
    assert rc == 1 and "matches no sequence" in out


# --------------------------------------------------------------------------------------------------
# no command
# --------------------------------------------------------------------------------------------------


def test_no_command_is_a_usage_error_on_stderr(capsys):
    rc, out, err = _outcome(capsys, [])
    assert (rc, out, len(err)) == (2, "", 2), (rc, out, err)  # not the help on stdout
    assert err[0].startswith("usage: deepfuse ")
    assert err[1].startswith("deepfuse: error: a command is required, one of synth, doctor, convert, ")
    # help and version stay on stdout with 0; an unknown command or option is 2 (returned, not raised)
    rc, out, err = _outcome(capsys, ["--help"])
    assert rc == 0 and out.startswith("usage: deepfuse ") and "reproduce" in out and err == []
    rc, out, err = _outcome(capsys, ["--version"])
    from deepfuse import __version__

    assert (rc, out, err) == (0, f"{__version__}\n", [])
    for argv, needle in ((["bogus"], "invalid choice: 'bogus'"), (["--bogus"], "unrecognized arguments: --bogus")):
        rc, out, err = _outcome(capsys, argv)
        assert (rc, out, len(err)) == (2, "", 2) and needle in err[1], err


# --------------------------------------------------------------------------------------------------
# doctor --cameras on a Human3.6M root
# --------------------------------------------------------------------------------------------------


def test_doctor_cameras_on_a_human36m_root(h36m_root, capsys):
    warning = f"a Human3.6M root has 4 cameras per trial ({', '.join(H36M_CAMERAS)}), expected 8"
    rc, out, _ = _outcome(capsys, ["doctor", h36m_root, "--cameras", "8", "--manifest", "-"])
    assert rc == 0 and f"[WARNING] camera_count         {warning}" in out, out
    assert "0 errors, 1 warning\n" in out  # singular for one
    rc, out, _ = _outcome(capsys, ["doctor", h36m_root, "--cameras", "8", "--manifest", "-", "--strict"])
    assert rc == 1
    for extra in ([], ["--cameras", "4"]):  # the layout's own count: nothing to say
        rc, out, _ = _outcome(capsys, ["doctor", h36m_root, *extra, "--manifest", "-"])
        assert rc == 0 and "camera_count" not in out and "0 errors, 0 warnings" in out, out


def test_diagnose_expected_cameras(h36m_root, tiny_capture_gt):
    from deepfuse.data import doctor
    from deepfuse.errors import DTypeError

    def counts(rep):
        return [(i.severity, i.message) for i in rep.issues if i.code == "camera_count"]

    assert counts(doctor.diagnose(h36m_root, check_mattes=False)) == []  # default: the layout's 4
    assert counts(doctor.diagnose(h36m_root, check_mattes=False, expected_cameras=None)) == []
    assert counts(doctor.diagnose(h36m_root, check_mattes=False, expected_cameras=4)) == []
    assert counts(doctor.diagnose(h36m_root, check_mattes=False, expected_cameras=2)) == [
        ("warning", f"a Human3.6M root has 4 cameras per trial ({', '.join(H36M_CAMERAS)}), expected 2")
    ]
    root, _ = tiny_capture_gt  # TotalCapture: 8 by default; None: no count check
    assert counts(doctor.diagnose(root, check_mattes=False)) == []
    assert counts(doctor.diagnose(root, check_mattes=False, expected_cameras=None)) == []
    assert counts(doctor.diagnose(root, check_mattes=False, expected_cameras=6)) == [
        ("warning", "calibration holds 8 cameras, expected 6")
    ]
    for bad, cls in (("eight", ArgumentError), (0, ArgumentError), (1.5, ArgumentError), (True, DTypeError)):
        with pytest.raises(cls, match="^expected_cameras: "):
            doctor.diagnose(root, check_mattes=False, expected_cameras=bad)
