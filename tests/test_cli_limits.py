"""Option limits and up-front output checks of the command line (and the writers behind them).

* ``convert --hull-resolution`` beyond the voxel grid's limit is a usage error naming the option;
* ``demo --seed -1`` names ``--seed`` (not the internal ``generate``) and deletes nothing;
* ``live --out`` checks every file it will write before the replay, as ``predict`` does;
* the pose writers refuse a track without joints instead of writing a file no reader takes;
* the one write probe (:func:`deepfuse._atomic.probe_write`) behind ``live --out`` and
  ``convert --report`` leaves nothing behind, and ``convert --report``'s messages name the option.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from deepfuse import _atomic, outputs
from deepfuse._cli_args import HULL_RESOLUTION_RANGE
from deepfuse.centering import CaptureArea
from deepfuse.cli import command_parser
from deepfuse.cli import main as cli_main
from deepfuse.data import convert as cv
from deepfuse.errors import ArgumentError, GridError
from deepfuse.geometry import VoxelGrid

ROOT_USER = hasattr(os, "geteuid") and os.geteuid() == 0


def _last_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return err.strip().splitlines()[-1]


# --------------------------------------------------------------------------------------------------
# convert --hull-resolution
# --------------------------------------------------------------------------------------------------


def test_hull_resolution_range_is_the_grid_limits():
    """The range the CLI accepts is exactly what CaptureArea and VoxelGrid accept."""
    lo, hi = HULL_RESOLUTION_RANGE
    assert (lo, hi) == (2, 1024)
    assert VoxelGrid((0.0, 0.0, 0.0), 0.0, hi, 10.0).resolution == hi
    with pytest.raises(GridError, match="1024"):
        VoxelGrid((0.0, 0.0, 0.0), 0.0, hi + 1, 10.0)
    assert CaptureArea((0.0, 0.0, 0.0), lo, 10.0).resolution == lo
    with pytest.raises(ArgumentError):
        CaptureArea((0.0, 0.0, 0.0), lo - 1, 10.0)


@pytest.mark.parametrize("value", ["5000", "1025", "1"])
def test_convert_hull_resolution_out_of_range_is_a_usage_error(tmp_path, capsys, value):
    out = tmp_path / "out"
    assert cli_main(["convert", str(tmp_path / "root"), str(out), "--hull-resolution", value]) == 2
    line = _last_line(capsys)
    assert "--hull-resolution" in line and "2..1024" in line and value in line, line
    assert not out.exists()


@pytest.mark.parametrize("value", [2, 48, 1024])
def test_convert_hull_resolution_in_range_is_accepted(tmp_path, value):
    args = command_parser("convert").parse_args(["r", "o", "--hull-resolution", str(value)])
    assert args.hull_resolution == value
    assert cv.config_from_args(args).hull_resolution == value


def test_convert_config_refuses_a_hull_resolution_above_the_grid_limit():
    assert cv.ConvertConfig(hull_resolution=1024).validate().hull_resolution == 1024
    with pytest.raises(ArgumentError, match=r"hull_resolution: must be 2 to 1024 voxels per side, got 1025"):
        cv.ConvertConfig(hull_resolution=1025).validate()


def test_convert_report_messages_name_the_option(tmp_path, capsys, monkeypatch):
    """--report names the option and the path, exit 1 (ConvertOutputError, an OutputPathError and
    a ConvertError), checked before any conversion (the ROOT here does not even exist)."""
    folder = tmp_path / "r.json"
    folder.mkdir()
    argv = ["convert", str(tmp_path / "no_root"), str(tmp_path / "out"), "--no-progress", "--report"]
    assert cli_main([*argv, str(folder)]) == 1
    assert _last_line(capsys) == f"deepfuse convert: error: --report: {folder} is a folder, not a file"

    def refuse(folder, name=""):
        raise PermissionError(13, "Permission denied", str(folder))

    monkeypatch.setattr(_atomic, "probe_write", refuse)
    report = tmp_path / "rep.json"
    assert cli_main([*argv, str(report)]) == 1
    want = f"deepfuse convert: error: --report: {report} cannot be written (Permission denied in {tmp_path})"
    assert _last_line(capsys) == want
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------------------------------
# demo --seed
# --------------------------------------------------------------------------------------------------


def test_demo_negative_seed_names_the_option(tmp_path, capsys):
    out = tmp_path / "demo"
    assert cli_main(["demo", "--quick", "--out", str(out), "--no-progress", "--seed", "-1"]) == 2
    line = _last_line(capsys)
    assert "--seed" in line and "-1" in line and "generate" not in line, line
    assert not out.exists()
    assert command_parser("demo").parse_args(["--seed", "0"]).seed == 0


@pytest.mark.parametrize("which", ["totalcapture", "h36m"])
def test_run_demo_refuses_a_negative_seed_before_deleting_anything(tmp_path, which):
    """Both demos' Python entry points (the Human3.6M one used to fail deep inside, after
    --fresh had deleted the folder)."""
    if which == "h36m":
        from deepfuse.demo_h36m import H36MDemoSettings as Settings
        from deepfuse.demo_h36m import run_h36m_demo as run

        quiet = {"say": lambda m: None}
    else:
        from deepfuse.demo import DemoSettings as Settings
        from deepfuse.demo import run_demo as run

        quiet = {"print_fn": lambda m: None}

    out = tmp_path / "demo"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(ArgumentError, match=r"^seed: expected a non-negative integer, got -1$"):
        run(out, quick=True, seed=-1, fresh=True, progress=False, **quiet)
    assert (out / "keep.txt").read_text() == "x"
    assert Settings(True, 7).seed == 7
    for bad in (1.5, "3", None, True):
        with pytest.raises(ArgumentError, match="^seed: "):
            Settings(True, bad)


# --------------------------------------------------------------------------------------------------
# live --out
# --------------------------------------------------------------------------------------------------


@pytest.fixture
def no_replay(monkeypatch):
    """deepfuse.live.replay replaced by a recorder: the checks must fail before it is called."""
    import deepfuse.live

    calls = []
    monkeypatch.setattr(deepfuse.live, "replay", lambda *a, **k: calls.append(1) or {})
    return calls


def _live(root, weights, out, *extra):
    return cli_main(["live", str(root), "--weights", str(weights), "--out", str(out), "--max-frames", "2",
                     "--warmup", "0", "--no-throttle", *extra])  # fmt: skip


@pytest.mark.parametrize("target", ["S4_walking2.csv", "S4_walking2.npz", "S4_walking2.c3d", "live.json"])
def test_live_refuses_an_output_file_that_is_a_folder_before_the_replay(tiny_capture, tmp_path, capsys, no_replay,
                                                                        target):  # fmt: skip
    root, weights = tiny_capture
    out = tmp_path / "out"
    (out / target).mkdir(parents=True)
    assert _live(root, weights, out) == 1  # an unusable output path (was 2)
    assert _last_line(capsys) == f"deepfuse live: error: --out: {out / target} is a folder, not a file"
    assert no_replay == []
    assert sorted(p.name for p in out.iterdir()) == [target]


def test_live_refuses_a_render_target_that_is_a_folder(tiny_capture, tmp_path, capsys, no_replay):
    root, weights = tiny_capture
    out = tmp_path / "out"
    (out / "S4_walking2.mp4").mkdir(parents=True)
    assert _live(root, weights, out, "--render") == 1  # an unusable output path (was 2)
    assert "S4_walking2.mp4 is a folder" in _last_line(capsys)
    assert no_replay == []


def test_live_onnx_backend_checks_its_export_target(tiny_capture, tmp_path, capsys, no_replay):
    """--backend onnx without --onnx exports model.onnx into --out: a folder of that name is
    refused before the export and the replay (the call site's condition, not only the helper)."""
    root, weights = tiny_capture
    out = tmp_path / "out"
    (out / "model.onnx").mkdir(parents=True)
    assert _live(root, weights, out, "--backend", "onnx") == 1  # an unusable output path (was 2)
    assert "model.onnx is a folder" in _last_line(capsys)
    assert no_replay == [] and [p.name for p in out.iterdir()] == ["model.onnx"]


def test_live_refuses_a_folder_that_takes_no_file(tiny_capture, tmp_path, capsys, monkeypatch, no_replay):
    """The write probe's failure (permission denied, read-only file system) is one line naming
    --out, before the replay. (As root a chmod cannot make a folder unwritable: the probe fails
    by replacement here; the real probe is tested below where the user is not root.)"""
    root, weights = tiny_capture
    out = tmp_path / "out"
    out.mkdir()
    probed = []

    def refuse(folder, name=""):
        probed.append(str(folder))
        raise PermissionError(13, "Permission denied", str(folder))

    monkeypatch.setattr(_atomic, "probe_write", refuse)
    assert _live(root, weights, out) == 1  # an unusable output path (was 2)
    line = _last_line(capsys)
    assert (
        line == f"deepfuse live: error: --out: {out / 'S4_walking2.npz'} cannot be written (Permission denied in {out})"
    )
    assert probed == [str(out)] and no_replay == []
    assert list(out.iterdir()) == []


@pytest.mark.skipif(ROOT_USER or os.name != "posix", reason="root writes into read-only folders")
def test_live_refuses_a_read_only_folder(tiny_capture, tmp_path, capsys, no_replay):
    root, weights = tiny_capture
    out = tmp_path / "out"
    out.mkdir()
    out.chmod(0o500)
    try:
        assert _live(root, weights, out) == 1  # an unusable output path (was 2)
        assert "cannot be written (Permission denied" in _last_line(capsys)
        assert no_replay == []
    finally:
        out.chmod(0o700)


def test_live_writes_its_outputs_when_the_checks_pass(tiny_capture, tmp_path, capsys):
    """The checks leave no probe file and change nothing about what a run writes."""
    root, weights = tiny_capture
    out = tmp_path / "new" / "out"
    assert _live(root, weights, out, "--log-level", "error") == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["S4_walking2.c3d", "S4_walking2.csv", "S4_walking2.npz", "live.json"]
    assert outputs.read_npz(out / "S4_walking2.npz").frames.tolist() == [0, 1]
    assert sorted(p.name for p in tmp_path.rglob("*.check")) == []


# --------------------------------------------------------------------------------------------------
# The write probe and check_target(writable=True)
# --------------------------------------------------------------------------------------------------


def test_probe_write_leaves_nothing_and_raises_the_oserror(tmp_path):
    _atomic.probe_write(tmp_path, "x.json")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(FileNotFoundError):
        _atomic.probe_write(tmp_path / "missing", "x.json")


def test_check_target_probes_the_nearest_existing_folder(tmp_path, monkeypatch):
    seen = []
    real = _atomic.probe_write
    monkeypatch.setattr(
        _atomic, "probe_write", lambda folder, name="": seen.append((folder, name)) or real(folder, name)
    )
    p = tmp_path / "a" / "b" / "f.csv"
    assert _atomic.check_target(p, "out", writable=True) == p
    assert seen == [(tmp_path, "f.csv")]
    assert list(tmp_path.iterdir()) == []  # nothing made: neither the folders nor the probe
    assert _atomic.check_target(p, "out") == p and len(seen) == 1  # without writable: no probe


@pytest.mark.skipif(ROOT_USER or os.name != "posix", reason="root writes into read-only folders")
def test_check_target_refuses_a_read_only_folder(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(ArgumentError, match=r"out: .*f\.npz cannot be written \(Permission denied in "):
            _atomic.check_target(ro / "sub" / "f.npz", "out", writable=True)
        _atomic.check_target(ro / "f.npz", "out")  # the default does not probe
    finally:
        ro.chmod(0o700)


# --------------------------------------------------------------------------------------------------
# Pose writers and tracks without joints
# --------------------------------------------------------------------------------------------------


def _no_joints() -> outputs.PoseTrack:
    return outputs.PoseTrack(np.zeros((2, 0, 3)), (), [0, 1], np.zeros((2, 3)), np.zeros((2, 0)))


@pytest.mark.parametrize(("writer", "fmt"), [(outputs.write_csv, "CSV"), (outputs.write_npz, ".npz")])
def test_writers_refuse_a_track_without_joints_before_writing(tmp_path, writer, fmt):
    with pytest.raises(ArgumentError, match=rf"^names: a {fmt} file needs at least one joint, the track has 0 joints$"):
        writer(tmp_path / "t.out", _no_joints())
    assert list(tmp_path.iterdir()) == []


def test_write_c3d_refuses_a_track_without_joints_too(tmp_path):
    with pytest.raises(ArgumentError, match="names: a C3D file holds 1 to 255 markers, the track has 0 joints"):
        outputs.write_c3d(tmp_path / "t.c3d", _no_joints(), 60.0)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("formats", [("csv",), ("npz",), ("npz", "csv")])
def test_write_outputs_refuses_a_track_without_joints_writing_nothing(tmp_path, formats):
    with pytest.raises(ArgumentError, match="needs at least one joint"):
        outputs.write_outputs(tmp_path / "o", "t", _no_joints(), frame_rate=60.0, formats=formats)
    assert not (tmp_path / "o").exists()


def test_one_joint_csv_still_round_trips(tmp_path):
    """The smallest track the CSV takes: its text and values, by hand."""
    tr = outputs.PoseTrack([[[1.5, -2.0, 3.25]], [[4.0, 5.0, 6.0]]], ("root",), [3, 7], np.zeros((2, 3)),
                           [[0.5], [1.0]])  # fmt: skip
    path = outputs.write_csv(tmp_path / "t.csv", tr)
    assert path.read_text() == (
        "frame,root_x,root_y,root_z,root_conf\n"
        "3,1.500000,-2.000000,3.250000,0.500000\n"
        "7,4.000000,5.000000,6.000000,1.000000\n"
    )
    back = outputs.read_csv(path)
    assert back.names == ("root",) and back.frames.tolist() == [3, 7]
    np.testing.assert_array_equal(back.joints, [[[1.5, -2.0, 3.25]], [[4.0, 5.0, 6.0]]])
    np.testing.assert_array_equal(back.confidence, [[0.5], [1.0]])


@pytest.mark.parametrize(("bad", "cls", "message"), [
    (None, "DTypeError", "out: expected a file path (str or os.PathLike), got NoneType"),
    (5, "DTypeError", "out: expected a file path (str or os.PathLike), got int"),
    (b"f.npz", "DTypeError", "out: expected a file path (str or os.PathLike), got bytes"),
    ("a\0b.npz", "ArgumentError", "out: a file path cannot hold a NUL character, got 'a\\x00b.npz'"),
])  # fmt: skip
def test_check_target_names_a_value_that_is_no_path(bad, cls, message):
    """The one place every up-front output check goes through (it gave a raw TypeError for None
    and a raw ValueError from the probe for a NUL; confidence and onnx_export guarded it each)."""
    import deepfuse.errors as errors

    with pytest.raises(getattr(errors, cls)) as info:
        _atomic.check_target(bad, "out", writable=True)
    assert str(info.value) == message


@pytest.mark.parametrize(
    ("argv", "option", "limit"),
    [(["evaluate", "W", "D"], "--max-frames", "1..2147483647"), (["evaluate", "W", "D"], "--batch-size", "1..2147483647"),
     (["convert", "R", "O"], "--frames-per-shard", "1..2147483647"), (["convert", "R", "O"], "--workers", "1..2147483647"),
     (["predict", "W", "R", "--out", "O"], "--stride", "1..2147483647"), (["demo", "--quick"], "--seed", "0..18446744073709551615")],
)  # fmt: skip
def test_integer_options_have_an_upper_bound(tmp_path, capsys, monkeypatch, argv, option, limit):
    """An integer option without a limit took 99999999999999999999999 into the command (an OverflowError
    traceback in evaluate's frame arithmetic); every one is now a usage error past its bound."""
    monkeypatch.chdir(tmp_path)
    value = "9" * 23
    assert cli_main([*argv, option, value]) == 2
    assert _last_line(capsys).endswith(f"error: argument {option}: expected an integer {limit}, got {value}")
    assert list(tmp_path.iterdir()) == []
    assert command_parser("demo").parse_args(["--seed", str(2**64 - 1)]).seed == 2**64 - 1


def test_subject_camera_and_shard_numbers_have_an_upper_bound(capsys):
    parser = command_parser("convert")
    for argv in (["R", "O", "--subjects", "9" * 30], ["R", "O", "--cameras", "1," + "9" * 30],
                 ["R", "O", "--shard", "0/" + "9" * 30]):  # fmt: skip
        with pytest.raises(SystemExit) as exc:
            parser.parse_args(argv)
        assert exc.value.code == 2
    assert parser.parse_args(["R", "O", "--subjects", "2147483647"]).subjects == [2147483647]
