"""Limits of the dataset readers and of convert's and synth's options: malformed dataset files
(calibration.cal image bounds that are non-finite or over 1048576 pixels, a negative IMU sensor
count, Human3.6M camera JSON of the wrong types) are FormatErrors that name the file (and line),
one line and exit 1 from the command line; impossible options are usage errors (exit 2) naming the
option typed, refused before the output folder is written; non-integer frame indices are refused
instead of truncated. Values at the limits and valid files read as they are."""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from deepfuse import cli
from deepfuse.data import totalcapture as tc
from deepfuse.data.convert import ConvertConfig
from deepfuse.data.h36m import load_cameras
from deepfuse.errors import ArgumentError, DTypeError, FormatError

TC_FIXTURE = Path(__file__).parent / "fixtures" / "tc_mini"
H36M_JSON = Path(__file__).resolve().parents[1] / "python/deepfuse/data/h36m_calibration/camera-parameters.json"


@pytest.fixture(scope="module")
def studio(tmp_path_factory) -> Path:
    """A tiny synthetic TotalCapture capture: S4 walking2, 8 cameras, 4 frames of 120x68 mattes."""
    from deepfuse.synth import generate

    root = tmp_path_factory.mktemp("limits") / "studio"
    generate(root, subjects=(4,), sequences={4: ["walking2"]}, frames=4, render_scale=0.0625, progress=False,
             frame_mismatch=False)  # fmt: skip
    return root


def _one_cam_cal(path: Path, bounds: str) -> Path:
    path.write_text(f"1 1\n{bounds}\n65 65 59 32\n0\n1 0 0\n0 1 0\n0 0 1\n0 0 5\n")
    return path


# --- calibration.cal image bounds ------------------------------------------------------------
@pytest.mark.parametrize(
    "bounds, match",
    [
        ("0 inf 0 119", "non-finite image bounds"),
        ("0 nan 0 119", "non-finite image bounds"),
        ("-1e308 1e308 0 119", "non-finite image bounds"),  # the size overflows
        ("0 1e300 0 119", "at most 1048576 pixels"),
        ("0 4000000 0 119", "120 x 4000001 pixel image; at most 1048576"),
        ("0 67 0 1048576", "1048577 x 68 pixel image"),
    ],
)
def test_calibration_bounds_non_finite_or_too_large(tmp_path, bounds, match):
    p = _one_cam_cal(tmp_path / "calibration.cal", bounds)
    with pytest.raises(FormatError, match=match) as ei:
        tc.read_calibration(p)
    assert Path(ei.value.path) == p and ei.value.line == 2
    assert f"{p}:2: camera 1:" in str(ei.value)


def test_calibration_bounds_at_the_core_limit_still_read(tmp_path):
    cam = tc.read_calibration(_one_cam_cal(tmp_path / "calibration.cal", "0 1048575 0 1048575"))[0]
    assert cam.image_size == (1 << 20, 1 << 20) and all(type(v) is int for v in cam.image_size)
    cams = tc.read_calibration(TC_FIXTURE / "calibration.cal")  # the fixture's own sizes
    assert [c.image_size for c in cams] == [(64, 48), (1920, 1080)]


def test_calibration_bounds_error_is_one_cli_line(studio, tmp_path, capsys):
    root = tmp_path / "root"
    shutil.copytree(studio, root)
    cal = root / "calibration.cal"
    lines = cal.read_text().splitlines()
    lines[1] = "0 inf 0 119"
    cal.write_text("\n".join(lines) + "\n")
    assert cli.main(["convert", str(root), str(tmp_path / "out"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"{cal}:2: camera 1: non-finite image bounds" in err[0], err


# --- IMU calibration sensor count -------------------------------------------------------------
@pytest.mark.parametrize("count", ["-100", "-1"])
def test_imu_calibration_negative_sensor_count(tmp_path, count):
    p = tmp_path / "s1_acting1_calib_imu_ref.txt"
    p.write_text(f"{count}\nHead 0 0 0 1\n")
    with pytest.raises(FormatError, match=f"negative sensor count {count}") as ei:
        tc.read_imu_calibration(p)
    assert Path(ei.value.path) == p and ei.value.line == 1


# --- Human3.6M camera-parameters.json entries of the wrong JSON type --------------------------
def _cid() -> str:
    return next(iter(json.loads(H36M_JSON.read_text())["intrinsics"]))


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda c: c["extrinsics"].__setitem__("S1", 5), r"extrinsics\['S1'\]: expected an object"),
        (lambda c: c.__setitem__("intrinsics", 1e308), "intrinsics: expected an object, got a number"),
        (lambda c: c.__setitem__("extrinsics", [1, 2]), "extrinsics: expected an object, got an array"),
        (lambda c: c["intrinsics"].__setitem__(_cid(), [1, 2]), "intrinsics.*: expected an object"),
        (lambda c: c["extrinsics"]["S1"].__setitem__(_cid(), "x"), "extrinsics.*: expected an object, got a string"),
        (lambda c: c["intrinsics"][_cid()].__setitem__("distortion", 10**400), "distortion: expected numbers"),
        (lambda c: c["extrinsics"]["S1"][_cid()]["t"].__setitem__(0, 10**400), r"\.t: expected numbers"),
    ],
)
def test_h36m_camera_json_wrong_types_are_format_errors(tmp_path, mutate, match):
    doc = copy.deepcopy(json.loads(H36M_JSON.read_text()))
    mutate(doc)
    p = tmp_path / "camera-parameters.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=match) as ei:
        load_cameras(p)
    assert Path(ei.value.path) == p


def test_h36m_bundled_calibration_reads_as_before(tmp_path):
    cams = load_cameras(H36M_JSON)
    p = tmp_path / "camera-parameters.json"
    p.write_text(H36M_JSON.read_text())
    again = load_cameras(p)
    assert sorted(cams) == sorted(again) and len(cams) >= 7
    for s in cams:
        for cid, cam in cams[s].items():
            assert cam.isclose(again[s][cid], rtol=0, atol=0)


# --- non-integer TotalCapture frame indices ---------------------------------------------------
@pytest.mark.parametrize(
    "call",
    [
        lambda seq: seq.frame(1.5),
        lambda seq: seq[1.5],
        lambda seq: seq.frame(True),
        lambda seq: seq.frame(np.float64(1.0)),
        lambda seq: seq.frame("1"),
        lambda seq: seq.mattes(1.5),
        lambda seq: seq.iter_mattes(0.5, 2),
        lambda seq: seq.iter_mattes(0, 2.5),
        lambda seq: seq.matte_source(1.5),
    ],
)
def test_totalcapture_non_integer_index_is_refused(studio, call):
    seq = tc.TotalCapture(studio).open(4, "walking2")
    with pytest.raises(DTypeError, match="expected an integer"):  # a TypeError, as for ShardDataset
        call(seq)  # iter_mattes refuses at the call, before the first frame is asked for


def test_totalcapture_integer_indices_still_work(studio):
    seq = tc.TotalCapture(studio).open(4, "walking2")
    a, b = seq.frame(1), seq.frame(np.int64(1))
    assert a.frame == b.frame == 1 and seq.frame(-1).frame == seq.num_frames - 1
    np.testing.assert_array_equal(seq.mattes(np.int32(2)), seq.mattes(2))
    frames = list(seq.iter_mattes(np.int64(1), 3))
    assert len(frames) == 2
    np.testing.assert_array_equal(frames[0], seq.mattes(1))
    with pytest.raises(IndexError):
        seq.frame(seq.num_frames)


# --- impossible convert hull settings ----------------------------------------------------------
@pytest.mark.parametrize(
    "extra, option",
    [
        (["--hull-floor", "nan"], "--hull-floor"),
        (["--hull-floor", "inf"], "--hull-floor"),
        (["--hull-floor=-inf"], "--hull-floor"),
        (["--hull-side", "1e-300"], "--hull-side"),
        (["--hull-side", "1e300"], "--hull-side"),
    ],
)
def test_convert_bad_hull_options_are_usage_errors(tmp_path, capsys, extra, option):
    out = tmp_path / "out"
    assert cli.main(["convert", str(tmp_path / "root"), str(out), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err
    assert f"error: argument {option}:" in err and "Traceback" not in err, err
    assert not out.exists()


@pytest.mark.parametrize("extra", [["--hull-min-views", "9"], ["--hull-min-views", "3", "--cameras", "1,2"]])
def test_convert_hull_min_views_above_the_cameras_is_a_usage_error(studio, tmp_path, capsys, extra):
    out = tmp_path / "out"
    assert cli.main(["convert", str(studio), str(out), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("deepfuse convert: error: --hull-min-views: "), err
    assert "hull_min_views" not in err[0], err  # the option typed, not the ConvertConfig field
    assert not (out / "manifest.json").exists()


def test_convert_two_cameras_with_gt_centring_still_converts(studio, tmp_path, capsys):
    """The camera-count check applies to hull centring only: with --center gt two cameras convert
    (their hull centres are all fallbacks, as the report counts)."""
    out = tmp_path / "out"
    rc = cli.main(["convert", str(studio), str(out), "--no-progress", "--cameras", "1,2", "--center", "gt"])
    assert rc == 0, capsys.readouterr().err
    assert (out / "manifest.json").is_file()


@pytest.mark.parametrize(
    "kw, name",
    [
        ({"hull_floor": float("nan")}, "hull_floor"),
        ({"hull_floor": float("-inf")}, "hull_floor"),
        ({"hull_side": 1e-300}, "hull_side"),
        ({"hull_side": float("nan")}, "hull_side"),
        ({"hull_side": "x"}, "hull_side"),
        ({"hull_min_views": 0}, "hull_min_views"),
        ({"hull_min_views": 2.5}, "hull_min_views"),
        ({"hull_miss_tolerance": -1}, "hull_miss_tolerance"),
    ],
)
def test_convert_config_rejects_impossible_hull_settings(kw, name):
    with pytest.raises(ArgumentError, match=f"^{name}:"):
        ConvertConfig(**kw).validate()


def test_convert_config_keeps_valid_hull_settings():
    c = ConvertConfig(hull_side=300, hull_floor=None, hull_min_views=np.int64(4)).validate()
    assert c.hull_side == 300.0 and c.hull_floor is None and c.hull_min_views == 4
    assert type(c.hull_min_views) is int and ConvertConfig().validate().hull_floor == 0.0


# --- synth option messages ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "extra, option",
    [
        (["--seed", "-1"], "argument --seed: expected an integer 0..18446744073709551615, got -1"),
        (["--seed", "1.5"], "argument --seed: expected an integer"),
        (["--render-scale", "1e-9"], "--render-scale 1e-09 gives 0 x 0 pixel mattes"),
        (["--render-scale", "2"], "--render-scale must be in (0, 1]"),
        (["--dataset", "h36m", "--render-scale", "1e-9"], "--render-scale: expected a number in [0.05, 1]"),
    ],
)
def test_synth_bad_options_name_the_option(tmp_path, capsys, extra, option):
    out = tmp_path / "out"
    argv = ["synth", str(out), "--subjects", "4" if "h36m" not in extra else "1", "--frames", "2", "--no-progress"]
    assert cli.main([*argv, *extra]) == 2
    err = capsys.readouterr().err
    assert option in err and "Traceback" not in err, err
    assert not out.exists()  # refused before OUT is created


def test_synth_generate_checks_seed_and_scale_before_writing(tmp_path):
    from deepfuse.synth import generate, generate_h36m

    out = tmp_path / "out"
    kw = dict(subjects=(4,), sequences=["walking2"], frames=2, progress=False)
    with pytest.raises(ArgumentError, match="seed: expected a non-negative integer, got -1"):
        generate(out, seed=-1, **kw)
    with pytest.raises(ArgumentError, match="seed: expected a non-negative integer, got 1.5"):
        generate(out, seed=1.5, **kw)
    with pytest.raises(ArgumentError, match="render_scale 0.0004 gives 1 x 0 pixel mattes"):
        generate(out, render_scale=0.0004, **kw)
    with pytest.raises(ArgumentError, match="seed: expected a non-negative integer"):
        generate_h36m(out, subjects=(1,), frames=2, seed=-3, progress=False)
    assert not out.exists()
