"""deepfuse convert does not turn visibly wrong IMU data into shards silently, and says clearly
where it stopped and what failed.

* A sequence whose ``.sensors`` quaternions are stored x-y-z-w (``deepfuse doctor``'s
  quaternion-order error) or whose accelerations point down (its gravity error) is a failed
  sequence: :class:`~deepfuse.data.convert.IMUCheckError` naming the file and the doctor's hint;
  ``--keep-going`` converts the others and prints the failure once; ``--no-imu-check`` converts
  it anyway (its bone orientations as the files say); a clean copy converts without a warning.
* A run stopped by a failing sequence says what it kept in OUT on the line before its one error
  line (nothing when it kept nothing).
* The summary's counts take the singular for 1; the progress bar is drawn only on a terminal,
  and log lines printed while it is drawn start on a line of their own.

The damaged copies are made here by hand from the synthetic generator's files.
"""

from __future__ import annotations

import logging
import re
import shutil
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from deepfuse import synth
from deepfuse.cli import main
from deepfuse.data import convert as cv
from deepfuse.data.doctor import diagnose
from deepfuse.data.shards import MANIFEST_NAME, read_manifest
from deepfuse.errors import FormatError

#: the order of a sensor line's fields: Name qw qx qy qz ax ay az [gx gy gz mx my mz]
Q, A = slice(1, 5), slice(5, 8)


def cfg(**kw) -> cv.ConvertConfig:
    return cv.ConvertConfig(**dict(dict(frames_per_shard=4, batch=4, center="gt"), **kw))


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """S1 acting1 and walking2, 8 frames each (acting1 is converted first)."""
    r = tmp_path_factory.mktemp("tc_checks")
    synth.generate(r, subjects=(1,), sequences=["walking2", "acting1"], frames=8, render_scale=0.125,
                   progress=False, seed=5)  # fmt: skip
    return r


def sensors_of(root: Path, seq: str = "walking2") -> Path:
    return root / "imu" / "s1" / f"s1_{seq}_Xsens.sensors"


def rewrite_sensor_lines(path: Path, change) -> None:
    """Apply ``change(fields)`` to every sensor line (``Name qw qx ...``) of a .sensors file; the
    header and frame-number lines (one or two fields) stay as they are."""
    out = []
    for line in path.read_text().splitlines():
        fields = line.split("\t") if "\t" in line else line.split()
        if len(fields) >= 8:
            line = "\t".join(change(fields))
        out.append(line)
    path.write_text("\n".join(out) + "\n")


def xyzw(fields: list[str]) -> list[str]:
    """Store the quaternion x-y-z-w instead of w-x-y-z."""
    qw, qx, qy, qz = fields[Q]
    return [fields[0], qx, qy, qz, qw, *fields[5:]]


def upside_down(fields: list[str]) -> list[str]:
    """Negate the accelerations (gravity then points along -z in the Xsens world)."""
    return [*fields[:5], *(repr(-float(v)) for v in fields[A]), *fields[8:]]


def damaged(root: Path, tmp_path: Path, change=xyzw, seq: str = "walking2") -> Path:
    b = tmp_path / "bad"
    shutil.copytree(root, b)
    rewrite_sensor_lines(sensors_of(b, seq), change)
    return b


def shard_bone_quats(out: Path, seq: str) -> np.ndarray:
    names = sorted(n for n in read_manifest(out)["shards"] if n.startswith(f"S1_{seq}_"))
    parts = []
    for n in names:
        with h5py.File(out / n, "r") as f:
            parts.append(f["bone_quats"][()])
    return np.concatenate(parts)


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rotation angle between unit quaternions (either sign), degrees."""
    dot = np.abs(np.sum(a * b, axis=-1)).clip(0.0, 1.0)
    return np.degrees(2.0 * np.arccos(dot))


def listed(out: Path) -> list[str]:
    m = read_manifest(out)
    return [] if m is None else sorted(m["shards"])


# --- the damaged copies are what the doctor calls wrong ---------------------------------------------
def test_the_damaged_copies_fail_the_doctor_and_the_clean_one_passes(root, tmp_path):
    codes = {r.sequence: r.codes("error") for r in diagnose(root, check_mattes=False).sequences}
    assert codes == {"acting1": set(), "walking2": set()}, codes
    rep = diagnose(damaged(root, tmp_path / "a"), check_mattes=False).sequence(1, "walking2")
    assert {"quaternion_order", "gravity"} <= rep.codes("error")
    rep = diagnose(damaged(root, tmp_path / "b", upside_down), check_mattes=False).sequence(1, "walking2")
    assert "gravity" in rep.codes("error") and "quaternion_order" not in rep.codes("error")


# --- 1: the IMU check -------------------------------------------------------------------------------
def test_swapped_quaternions_fail_naming_the_file_and_the_hint(root, tmp_path):
    bad = damaged(root, tmp_path)
    out = tmp_path / "out"
    with pytest.raises(cv.IMUCheckError) as ei:
        cv.convert(bad, out, cfg(), sequences="walking2", progress=False)
    msg = str(ei.value)
    assert isinstance(ei.value, FormatError) and msg.startswith(f"{sensors_of(bad)}: "), msg
    assert "reading .sensors quaternions as x-y-z-w makes them consistent" in msg, msg
    assert "the gravity check fails too" in msg and "imu_check=False converts anyway" in msg, msg
    assert f"deepfuse doctor {bad.resolve()} --subjects 1 --sequences walking2" in msg, msg
    assert not out.exists()  # nothing was written, and the run's own OUT is gone again


def test_accelerations_upside_down_fail_on_gravity(root, tmp_path):
    bad = damaged(root, tmp_path, upside_down)
    with pytest.raises(cv.IMUCheckError, match=r"gravity \(acceleration rotated by q_imu\) is not along \+z") as ei:
        cv.convert(bad, tmp_path / "out", cfg(), sequences="walking2", progress=False)
    assert "IMU bone orientations are inconsistent" not in str(ei.value)


def test_keep_going_converts_the_others_and_prints_each_failure_once(root, tmp_path, capsys, caplog):
    bad = damaged(root, tmp_path)
    out = tmp_path / "out"
    argv = ["convert", str(bad), str(out), "--center", "gt", "--frames-per-shard", "4", "--no-progress", "--keep-going"]
    assert main(argv) == 1
    captured = capsys.readouterr()
    assert "2 sequences (1 converted, 0 already done, 1 failed)" in captured.out, captured.out
    lines = [ln for ln in captured.err.splitlines() if "s1_walking2_Xsens.sensors" in ln]
    assert len(lines) == 1 and captured.err.count("x-y-z-w") == 1, captured.err
    assert lines[0].startswith("deepfuse convert: failed: S1 walking2: IMUCheckError: "), lines[0]
    assert "--no-imu-check converts anyway" in lines[0] and "imu_check=False" not in lines[0], lines[0]
    assert not [r for r in caplog.records if r.name == "deepfuse.data.convert"], caplog.records
    assert listed(out) == ["S1_acting1_0000.h5", "S1_acting1_0001.h5"]
    # the Python API logs the failure (once) as it happens and lists it in the report
    caplog.clear()
    rep = cv.convert(bad, tmp_path / "api", cfg(), progress=False, keep_going=True)
    assert rep["failed_sequences"] == ["S1 walking2"] and rep["imu_check"] is True
    assert len(rep["failures"]) == 1 and rep["failures"][0].startswith("S1 walking2: IMUCheckError: ")
    errors = [r for r in caplog.records if r.name == "deepfuse.data.convert" and r.levelno >= logging.ERROR]
    assert [r.getMessage() for r in errors] == rep["failures"]


def test_no_imu_check_converts_the_files_as_they_are(root, tmp_path, capsys):
    good = tmp_path / "good"
    cv.convert(root, good, cfg(), sequences="walking2", progress=False)
    bad = damaged(root, tmp_path)
    out = tmp_path / "out"
    rep = cv.convert(bad, out, cfg(), sequences="walking2", progress=False, imu_check=False)
    assert rep["failures"] == [] and rep["imu_check"] is False and rep["timings"]["imu_check"] == 0.0
    right, wrong = shard_bone_quats(good, "walking2"), shard_bone_quats(out, "walking2")
    assert right.shape == wrong.shape == (8, 13, 4)
    assert np.median(angle_deg(right, wrong)) > 90.0  # the walk-through's copy: 143 deg
    # the command line: --no-imu-check converts it too (exit 0)
    argv = ["convert", str(bad), str(tmp_path / "cli"), "--center", "gt", "--sequences", "walking2", "--no-progress",
            "--no-imu-check"]  # fmt: skip
    assert main(argv) == 0
    np.testing.assert_array_equal(shard_bone_quats(tmp_path / "cli", "walking2"), wrong)


def test_a_clean_copy_converts_without_a_warning(root, tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger="deepfuse.data.convert")
    rep = cv.convert(root, tmp_path / "out", cfg(), progress=False)
    assert rep["failures"] == [] and rep["converted_sequences"] == ["S1 acting1", "S1 walking2"]
    assert not [r for r in caplog.records if r.name == "deepfuse.data.convert"], caplog.records
    assert rep["timings"]["imu_check"] > 0.0  # it ran, once per sequence, in its first shard
    firsts = [e for e in rep["shards"] if e["part"] == 0]
    assert all(e["timings"]["imu_check"] > 0.0 for e in firsts)
    assert all(e["timings"]["imu_check"] == 0.0 for e in rep["shards"] if e["part"] > 0)


def test_the_help_lists_no_imu_check(capsys):
    assert main(["convert", "--help"]) == 0
    assert "--no-imu-check" in capsys.readouterr().out


# --- 2: a stopped run says what it kept -------------------------------------------------------------
def test_a_stopped_run_says_what_it_kept_on_the_line_before_the_error(root, tmp_path, capsys):
    bad = damaged(root, tmp_path)
    out = tmp_path / "out"
    argv = ["convert", str(bad), str(out), "--center", "gt", "--frames-per-shard", "4", "--no-progress"]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith(f"deepfuse convert: error: {sensors_of(bad)}: deepfuse doctor's IMU check"), err
    assert err[-2] == (
        f"deepfuse convert: stopped at S1 walking2: 1 of 2 sequences converted, kept in {out} (a rerun resumes; "
        "--keep-going converts the others and lists the failures)"
    ), err
    assert listed(out) == ["S1_acting1_0000.h5", "S1_acting1_0001.h5"]
    # the rerun finds acting1 complete and stops at walking2 again
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-2] == (
        f"deepfuse convert: stopped at S1 walking2: 1 of 2 sequences done (0 converted, 1 already complete), kept "
        f"in {out} (a rerun resumes; --keep-going converts the others and lists the failures)"
    ), err
    # and it resumes there: only walking2 is converted
    assert main([*argv, "--no-imu-check"]) == 0
    assert "2 sequences (1 converted, 1 already done, 0 failed)" in capsys.readouterr().out
    assert len(listed(out)) == 4


def test_the_python_api_notes_what_was_kept(root, tmp_path):
    bad = damaged(root, tmp_path)
    out = tmp_path / "out"
    with pytest.raises(cv.IMUCheckError) as ei:
        cv.convert(bad, out, cfg(), progress=False)
    assert ei.value.__notes__ == [
        f"stopped at S1 walking2: 1 of 2 sequences converted, kept in {out} (a rerun resumes; keep_going=True "
        "converts the others and lists the failures)"
    ]


def test_a_stop_that_keeps_nothing_is_one_error_line(root, tmp_path, capsys):
    bad = damaged(root, tmp_path)
    out = tmp_path / "out"
    assert main(["convert", str(bad), str(out), "--sequences", "walking2", "--no-progress"]) == 1
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.startswith("deepfuse ")]
    assert len(err) == 1 and err[0].startswith("deepfuse convert: error: "), err
    assert not out.exists()


def test_a_stop_inside_a_sequence_counts_its_kept_shards(root, tmp_path, monkeypatch):
    """A matte file that ends early: the sequence's first shard is complete and kept."""
    out = tmp_path / "out"
    real = cv._camera_frames

    def short(src, frames, stride, where):
        for i, m in zip(frames, real(src, frames, stride, where)):
            if i >= 4 and "walking2" in str(where):
                raise FormatError(f"{where}: mattes end before frame {i}", src.path)
            yield m

    monkeypatch.setattr(cv, "_camera_frames", short)
    with pytest.raises(FormatError) as ei:
        cv.convert(root, out, cfg(), progress=False)
    assert ei.value.__notes__[0].startswith(
        f"stopped at S1 walking2: 1 of 2 sequences converted and 1 shard of S1 walking2, kept in {out} "
    ), ei.value.__notes__
    assert listed(out) == ["S1_acting1_0000.h5", "S1_acting1_0001.h5", "S1_walking2_0000.h5"]


# --- 4: plurals -------------------------------------------------------------------------------------
def _rep(n: int) -> dict:
    return {"shards": [{"status": "converted"}] * n, "sequences": ["S1 a"] * n, "converted_sequences": ["S1 a"] * n,
            "skipped_sequences": [], "failed_sequences": [], "timings": {}, "frames": n, "converted_frames": 0,
            "seconds": 1.0, "frames_per_s": 0.0, "center_fallbacks": n, "partial_frames": n}  # fmt: skip


@pytest.mark.parametrize("n, s", [(1, ""), (2, "s"), (0, "s")])
def test_the_summary_counts_in_the_singular_for_one(n, s):
    line = cv._summary(_rep(n), cv.ConvertConfig(), "o")
    assert line == (
        f"deepfuse convert: {n} sequence{s} ({n} converted, 0 already done, 0 failed), {n} frame{s} -> o ({n} "
        f"shard{s} converted, 0 already complete; 0 frames in 1.0 s = 0.0 frames/s; centre hull, {n} hull "
        f"fallback{s}, {n} partial frame{s})"
    )


def test_one_sequence_is_a_sequence_on_the_command_line(root, tmp_path, capsys):
    argv = ["convert", str(root), str(tmp_path / "o"), "--center", "gt", "--sequences", "acting1",
            "--frames-per-shard", "8", "--no-progress"]  # fmt: skip
    assert main(argv) == 0
    assert (
        "deepfuse convert: 1 sequence (1 converted, 0 already done, 0 failed), 8 frames -> "
        in (out := capsys.readouterr().out)
        and "(1 shard converted, 0 already complete;" in out
    ), out


# --- 5: the progress bar ----------------------------------------------------------------------------
def test_the_bar_is_drawn_only_on_a_terminal(root, tmp_path, capsys, monkeypatch):
    argv = ["convert", str(root), str(tmp_path / "o"), "--center", "gt", "--sequences", "acting1"]
    assert main(argv) == 0
    assert "frame/s" not in capsys.readouterr().err  # stderr is no terminal: no bar text
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert main([*argv[:2], str(tmp_path / "o2"), *argv[3:]]) == 0
    assert "frame/s" in capsys.readouterr().err  # a terminal: the bar


def test_log_lines_start_on_their_own_line_under_the_bar(root, tmp_path, capsys, monkeypatch):
    handler = logging.StreamHandler(sys.stderr)  # what deepfuse.cli sets up (logging.basicConfig)
    handler.setFormatter(logging.Formatter("%(message)s"))
    monkeypatch.setattr(logging.root, "handlers", [handler])
    monkeypatch.setattr(cv, "_after_batch_hook", lambda name, rows: cv.log.warning("a line logged at %s", name))
    cv.convert(root, tmp_path / "o", cfg(), sequences="acting1", progress=True)  # the bar forced on
    err = capsys.readouterr().err
    assert "frame/s" in err and err.count("a line logged at") == 2, err
    before = [err[m.start() - 1] for m in re.finditer("a line logged at", err)]
    assert all(c in "\r\n" for c in before), (before, err)
    assert MANIFEST_NAME in {p.name for p in (tmp_path / "o").iterdir()}


def test_an_interrupted_run_says_what_it_kept(root, tmp_path, capsys, monkeypatch):
    """Ctrl-C (SIGTERM) after some shards: the line before ``interrupted`` says what OUT keeps,
    and the rerun resumes there; an interrupt before any shard is the one line alone."""
    out = tmp_path / "out"
    argv = ["convert", str(root), str(out), "--center", "gt", "--frames-per-shard", "4", "--no-progress"]

    def interrupt(entry):
        if entry["sequence"] == "walking2":
            raise KeyboardInterrupt

    monkeypatch.setattr(cv, "_after_shard_hook", interrupt)
    assert main(argv) == 130
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.startswith("deepfuse ")]
    assert err == [
        f"deepfuse convert: interrupted: 1 of 2 sequences done and 3 shards in all kept in {out} (a rerun resumes)",
        "deepfuse convert: interrupted",
    ], err
    assert listed(out) == ["S1_acting1_0000.h5", "S1_acting1_0001.h5", "S1_walking2_0000.h5"]
    monkeypatch.setattr(cv, "_after_shard_hook", None)
    assert main(argv) == 0
    assert "2 sequences (1 converted, 1 already done, 0 failed)" in capsys.readouterr().out

    def at_once(name, rows):
        raise KeyboardInterrupt

    monkeypatch.setattr(cv, "_after_batch_hook", at_once)
    fresh = tmp_path / "fresh"
    assert main(["convert", str(root), str(fresh), "--center", "gt", "--no-progress"]) == 130
    err = [ln for ln in capsys.readouterr().err.strip().splitlines() if ln.startswith("deepfuse ")]
    assert err == ["deepfuse convert: interrupted"], err
