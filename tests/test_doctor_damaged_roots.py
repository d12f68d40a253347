"""Review of ``deepfuse doctor`` and ``deepfuse live`` from a user walk-through on damaged copies
of a tiny synthetic TotalCapture root:

1. every finding about a missing or unreadable file names it, relative to ROOT (a missing IMU
   file said ``IMU .sensors not found``, an emptied ``mattes/S4`` ``no mattes folder``);
2. subject folders that give no sequence (``imu/s2`` emptied) and matte videos of cameras the
   calibration does not hold are reported, no longer silently skipped;
3. console lines say ``1 sequence``, ``1 warning``, ``1 timed frame``;
4. ``live --out`` writes the calibrated expected error of every joint, as ``predict`` does, with
   both backends;
5. ``live --backend onnx`` without ``--onnx`` says on stderr that it exports first.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from deepfuse import outputs
from deepfuse.cli import main as cli_main
from deepfuse.data import doctor
from deepfuse.data.totalcapture import TotalCapture
from deepfuse.errors import ArgumentError, FormatError
from test_predict import tiny_root, tiny_weights

SEQS = {1: ["walking2"], 2: ["acting1"], 4: ["walking1"]}


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    from deepfuse import synth

    root = tmp_path_factory.mktemp("doctor_review") / "tc"
    synth.generate(root, subjects=tuple(SEQS), sequences=SEQS, frames=8, seed=1, render_scale=0.125, progress=False)
    return root


@pytest.fixture()
def root(clean: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "tc"
    shutil.copytree(clean, dst)
    return dst


def _issues(rep: doctor.DoctorReport, code: str) -> list[doctor.Issue]:
    return [i for i in rep.all_issues() if i.code == code]


def _doctor_cli(root: Path, capsys, *extra: str) -> tuple[int, str]:
    rc = cli_main(["doctor", str(root), "--manifest", "-", "--no-mattes", "--no-progress", *extra])
    return rc, capsys.readouterr().out


# --- 1: findings name the file -------------------------------------------------------------------
@pytest.mark.parametrize(
    ("rel", "severity", "stream", "what"),
    [
        ("imu/s1/s1_walking2_Xsens.sensors", "error", "sensors", "IMU .sensors file"),
        ("imu/s1/s1_walking2_calib_imu_ref.txt", "error", "imu_ref", "calib_imu_ref.txt"),
        ("imu/s1/s1_walking2_calib_imu_bone.txt", "error", "imu_bone", "calib_imu_bone.txt"),
        ("vicon/S1/walking2/gt_skel_gbl_pos.txt", "error", "gt_pos", "gt_skel_gbl_pos.txt"),
        ("vicon/S1/walking2/gt_skel_gbl_ori.txt", "warning", "gt_ori", "no orientation checks"),
    ],
)
def test_a_missing_file_is_named_by_its_path_below_root(root, capsys, rel, severity, stream, what):
    (root / rel).unlink()
    rep = doctor.diagnose(root, check_mattes=False)
    got = [(i.severity, i.stream, i.message) for i in _issues(rep, "missing_file")]
    assert got == [(severity, stream, f"{rel} not found ({what})")]  # was: "IMU .sensors not found"
    assert (rep.sequence(1, "walking2").status, rep.sequence(2, "acting1").status) == (severity, "ok")
    rc, out = _doctor_cli(root, capsys)
    assert f"S1 walking2: {rel} not found" in out and rc == (1 if severity == "error" else 0)
    if stream != "gt_ori":  # the reader names the same file when asked for the stream
        seq = TotalCapture(root).open(1, "walking2")
        with pytest.raises(FormatError) as e:
            seq._load_pos() if stream == "gt_pos" else seq._load_imu()
        assert Path(e.value.path) == root / rel


def test_a_missing_mattes_folder_names_the_sequence_folder(root, capsys):
    shutil.rmtree(root / "mattes/S4/walking1")  # mattes/S4 stays, empty
    rep = doctor.diagnose(root, check_mattes=False)
    s4 = rep.sequence(4, "walking1")
    assert [(i.severity, i.message) for i in s4.issues if i.code == "missing_file"] == [
        ("error", "mattes/S4/walking1 not found (the mattes folder)")  # was: "no mattes folder"
    ]
    assert [(i.subject, i.message) for i in _issues(rep, "empty_folder")] == [
        (4, "mattes/S4 is empty: no sequence found")
    ]
    rc, out = _doctor_cli(root, capsys)
    assert rc == 1 and "S4 walking1: mattes/S4/walking1 not found" in out
    assert "S4: mattes/S4 is empty: no sequence found" in out


def test_a_missing_camera_names_the_file_it_expected(root):
    (root / "mattes/S2/acting1/TC_S2_acting1_cam3.mp4").unlink()
    rep = doctor.diagnose(root, check_mattes=False)
    assert [(i.stream, i.message) for i in _issues(rep, "missing_camera")] == [
        (
            "cam3",
            "mattes of camera 3 missing (expected mattes/S2/acting1/TC_S2_acting1_cam3.mp4 or a folder "
            "mattes/S2/acting1/cam3)",
        )  # fmt: skip
    ]


def test_unreadable_files_are_named_relative_to_root(root, capsys):
    sensors = root / "imu/s4/s4_walking1_Xsens.sensors"
    sensors.write_text("\n".join(sensors.read_text().splitlines()[:6] + ["Head 0.5"]) + "\n")
    video = root / "mattes/S1/walking2/TC_S1_walking2_cam2.mp4"
    video.write_bytes(video.read_bytes()[:500])
    rep = doctor.diagnose(root, check_mattes=False)
    bad = {i.stream: i.message for i in _issues(rep, "unreadable")}
    assert sorted(bad) == ["cam2", "imu"]
    assert bad["imu"].startswith("imu/s4/s4_walking1_Xsens.sensors:7: "), bad
    assert bad["cam2"].startswith("cam2: mattes/S1/walking2/TC_S1_walking2_cam2.mp4: "), bad
    assert all(str(root) not in i.message for i in rep.all_issues())
    # the same file names as the reader's own errors give, less the root
    with pytest.raises(FormatError) as e:
        TotalCapture(root).open(4, "walking1")._load_imu()
    assert str(e.value) == f"{root}/{bad['imu']}"
    _, out = _doctor_cli(root, capsys)
    assert str(root) not in out.split("\n", 1)[1] and "S4 walking1: imu/s4/s4_walking1_Xsens.sensors:7: " in out


def test_relative_messages_leave_other_paths_alone():
    issues = [doctor.Issue("error", "x", "/data/tc/imu/s1/a.sensors:3: bad; /data/tc2/b; /other/data/tc/c; /data/tc")]
    doctor._relative_messages(issues, "/data/tc")
    assert issues[0].message == "imu/s1/a.sensors:3: bad; /data/tc2/b; /other/data/tc/c; /data/tc"
    rel = [doctor.Issue("error", "x", "tc/imu/s1/a.sensors: bad (in etc/tc/x)")]
    doctor._relative_messages(rel, Path("tc"))
    assert rel[0].message == "imu/s1/a.sensors: bad (in etc/tc/x)"


# --- 2: data the readers skip ------------------------------------------------------------------
def test_empty_subject_folders_are_reported(root, capsys):
    for stream in ("mattes/S2", "imu/s2", "vicon/S2"):
        shutil.rmtree(root / stream)
        (root / stream).mkdir()
    (root / "vicon/S2/.DS_Store").write_text("")  # hidden entries do not count
    rep = doctor.diagnose(root, check_mattes=False)
    assert [(s.subject, s.sequence) for s in rep.sequences] == [(1, "walking2"), (4, "walking1")]
    got = sorted((i.severity, i.subject, i.stream, i.message) for i in _issues(rep, "empty_folder"))
    assert got == [
        ("warning", 2, "imu", "imu/s2 is empty: no sequence found"),
        ("warning", 2, "mattes", "mattes/S2 is empty: no sequence found"),
        ("warning", 2, "vicon", "vicon/S2 is empty: no sequence found"),
    ]
    assert not rep.global_error and all(rep.usable(s) for s in rep.sequences)
    rc, out = _doctor_cli(root, capsys)
    assert rc == 0 and "[WARNING] empty_folder         S2: imu/s2 is empty: no sequence found" in out
    assert "S2 None" not in out
    assert _doctor_cli(root, capsys, "--strict")[0] == 1
    # a selection leaves the other subjects' folders out
    assert not _issues(doctor.diagnose(root, sequences=[(1, "walking2")], check_mattes=False), "empty_folder")


def test_a_subject_folder_of_other_files_says_what_it_holds(root):
    (root / "imu/s3").mkdir()
    for name in ("README.txt", "notes.md", "s3_walking1_Xsens.txt", "x.sensors"):
        (root / "imu/s3" / name).write_text("")
    (root / "vicon/S3/walking1").mkdir(parents=True)  # a sequence folder without gt_skel_gbl_pos.txt
    rep = doctor.diagnose(root, check_mattes=False)
    assert sorted(i.message for i in _issues(rep, "empty_folder")) == [
        "imu/s3 holds no sequence (no s3_<sequence>_Xsens.sensors file): 4 entries ignored (README.txt, "
        "notes.md, s3_walking1_Xsens.txt, ...)",
        "vicon/S3 holds no sequence (no <sequence>/gt_skel_gbl_pos.txt): 1 entry ignored (walking1)",
    ]
    assert (3, "walking1") not in TotalCapture(root).sequences()  # what the reader skips, the doctor says


def test_a_clean_tree_has_no_empty_folder(clean):
    rep = doctor.diagnose(clean, check_mattes=False)
    assert not _issues(rep, "empty_folder") and not _issues(rep, "unused_mattes")
    assert [i for i in rep.all_issues() if i.severity != "info"] == []


def _seven_cameras(root: Path) -> None:
    """calibration.cal cut to its first 7 cameras (a header line, then 7 lines per camera)."""
    lines = (root / "calibration.cal").read_text().splitlines()
    assert lines[0].split()[0] == "8" and len(lines) == 1 + 8 * 7
    (root / "calibration.cal").write_text("\n".join(["7 " + lines[0].split()[1], *lines[1 : 1 + 7 * 7]]) + "\n")


def test_mattes_of_cameras_the_calibration_lacks_are_named(root, capsys):
    _seven_cameras(root)
    (root / "mattes/S2/acting1/cam9").mkdir()  # a PNG folder of a ninth camera
    rep = doctor.diagnose(root, check_mattes=False)
    assert len(TotalCapture(root).cameras) == 7
    got = sorted((i.subject, i.stream, i.message) for i in _issues(rep, "unused_mattes"))
    want = [(s, "cam8", f"mattes of camera 8 ignored (mattes/S{s}/{q[0]}/TC_S{s}_{q[0]}_cam8.mp4): the calibration "
             "holds 7 cameras") for s, q in SEQS.items()]  # fmt: skip
    want.insert(2, (2, "cam9", "mattes of camera 9 ignored (mattes/S2/acting1/cam9): the calibration holds 7 cameras"))
    assert got == want
    assert {i.severity for i in _issues(rep, "unused_mattes")} == {"warning"}
    assert all(rep.usable(s) for s in rep.sequences)  # cameras 1-7 are read as before
    assert [s.frame_counts.keys() - {"imu", "gt_pos", "gt_ori"} for s in rep.sequences] == [
        {f"cam{k}" for k in range(1, 8)}
    ] * 3
    _, out = _doctor_cli(root, capsys)
    assert "S1 walking2: mattes of camera 8 ignored (mattes/S1/walking2/TC_S1_walking2_cam8.mp4)" in out


# --- 3: plurals ---------------------------------------------------------------------------------
def test_the_doctor_summary_counts_in_the_singular_for_one():
    def report(*issues: tuple[str, str]) -> doctor.DoctorReport:
        s = doctor.SequenceReport(1, "walking2", num_frames=5, usable_ranges=[(0, 5)])
        for sev, code in issues:
            s.add(sev, code, "m")
        return doctor.DoctorReport("r", sequences=[s])

    last = doctor.format_report(report(("error", "a"), ("warning", "b"))).splitlines()[-1]
    assert last == "1 sequence, 0 usable, 1 error, 1 warning"  # was "1 sequences, ..., 1 errors, 1 warnings"
    last = doctor.format_report(report(("error", "a"), ("error", "b"), ("info", "c"))).splitlines()[-1]
    assert last == "1 sequence, 0 usable, 2 errors, 0 warnings"
    two = report()
    two.sequences.append(doctor.SequenceReport(2, "acting1", num_frames=5, usable_ranges=[(0, 1)]))
    assert doctor.format_report(two).splitlines()[-1] == "2 sequences, 2 usable, 0 errors, 0 warnings"


def test_live_lines_count_in_the_singular_for_one():
    from deepfuse.live import _frames_to_replay, format_replay

    stages = {"total": {"n": 1, "mean_ms": 20.0, "p50_ms": 20.0, "p90_ms": 20.0, "p99_ms": 20.0}}
    res = {"hz": 50.0, "throttled": False, "fps": 60.0, "timed_frames": 1, "frames": 2, "late_frames": 1,
           "stages": stages}  # fmt: skip
    head = format_replay(res).splitlines()[0]
    assert head == ("achieved 50.0 Hz over 1 timed frame (no throttle; 1 warm-up frame not timed); capacity 50.0 Hz "
                    "(1 / mean latency); 1 frame finished after the next one arrived")  # fmt: skip
    res.update(timed_frames=3, frames=3, late_frames=0)
    assert "over 3 timed frames (no throttle; 0 warm-up frames not timed)" in format_replay(res)
    assert "0 frames finished" in format_replay(res)
    with pytest.raises(
        ArgumentError, match=r"^warmup: 1 must be less than the 1 frame replayed \(the whole sequence\)"
    ):
        _frames_to_replay(1, None, 1)
    with pytest.raises(ArgumentError, match=r"^num_frames: the sequence has 1 frame, nothing to replay$"):
        _frames_to_replay(1, 0, 0)


# --- 4, 5: live --out carries the calibration's expected errors; the ONNX export is announced -----
@pytest.fixture(scope="module")
def live_setup(tmp_path_factory):
    from deepfuse.confidence import ConfidenceCalibration
    from deepfuse.onnx_export import export_onnx
    from deepfuse.weights import add_calibration, load_weights

    base = tmp_path_factory.mktemp("live_review")
    root = tiny_root(base, frames=5)
    plain = tiny_weights(base / "w.safetensors")
    rng = np.random.default_rng(1)
    c = rng.uniform(0, 0.2, size=(40, 21))
    cal = ConfidenceCalibration.fit(c, 50 + 400 * (0.2 - c) + np.arange(21), source="test")
    calibrated = add_calibration(plain, cal, out=base / "cal.safetensors")
    onnx = export_onnx(load_weights(calibrated)[0], base / "cal.onnx", verify=False)  # make_backend checks it
    return root, plain, calibrated, cal, onnx, base


LIVE = ("--max-frames", "3", "--warmup", "1", "--no-throttle", "--log-level", "error")


def test_live_out_writes_the_expected_errors_predict_writes(live_setup, tmp_path, capsys):
    root, plain, calibrated, cal, onnx, _ = live_setup
    assert cli_main(["predict", str(calibrated), str(root), "--out", str(tmp_path / "p"), "--max-frames", "3",
                     "--center", "tracked", "--no-progress"]) == 0  # fmt: skip
    want = outputs.read_npz(tmp_path / "p" / "S4_walking2.npz")
    assert want.expected_error is not None and want.expected_error.shape == (3, 21)
    for backend, extra, atol in (("torch", [], 1e-6), ("onnx", ["--onnx", str(onnx)], 0.01)):
        out = tmp_path / backend
        assert cli_main(["live", str(root), "--weights", str(calibrated), "--backend", backend, *extra,
                         "--out", str(out), *LIVE]) == 0  # fmt: skip
        got = outputs.read_npz(out / "S4_walking2.npz")
        with np.load(out / "S4_walking2.npz") as z, np.load(tmp_path / "p" / "S4_walking2.npz") as p:
            assert sorted(z.files) == sorted(p.files)  # expected_error_mm included (was left out)
        # the calibration's expected error of the written confidence, and what predict writes
        np.testing.assert_allclose(got.expected_error, cal.expected_error(got.confidence), rtol=1e-12)
        np.testing.assert_allclose(got.expected_error, want.expected_error, atol=atol * 100)
        np.testing.assert_allclose(got.joints, want.joints, atol=atol)
        rows = outputs.read_csv(out / "S4_walking2.csv")
        np.testing.assert_allclose(rows.expected_error, got.expected_error, atol=1e-6)
        head = (out / "S4_walking2.csv").read_text().splitlines()[0]
        assert head == (tmp_path / "p" / "S4_walking2.csv").read_text().splitlines()[0]
        assert "Hips_err_mm" in head, backend
    # weights without a calibration: no expected errors, as predict
    assert cli_main(["live", str(root), "--weights", str(plain), "--out", str(tmp_path / "u"), *LIVE]) == 0
    assert outputs.read_npz(tmp_path / "u" / "S4_walking2.npz").expected_error is None
    assert "_err_mm" not in (tmp_path / "u" / "S4_walking2.csv").read_text().splitlines()[0]
    capsys.readouterr()


def test_live_replay_returns_the_expected_errors(live_setup):
    import deepfuse as df
    from deepfuse.live import replay
    from deepfuse.predict import make_backend

    root, plain, calibrated, cal, _, _ = live_setup
    seq = TotalCapture(root).open(4, "walking2")
    for weights, calibrated_ in ((calibrated, True), (plain, False)):
        loaded = df.load_model(weights, "cpu")
        res = replay(loaded, make_backend(loaded), seq, num_frames=2, throttle=False, warmup=0)
        assert res["expected_error"].shape == (2, 21)
        if calibrated_:
            np.testing.assert_allclose(res["expected_error"], cal.expected_error(res["confidence"]), rtol=1e-12)
        else:
            assert np.isnan(res["expected_error"]).all()


def test_live_onnx_says_it_exports_first(live_setup, tmp_path, capsys, monkeypatch):
    from deepfuse import onnx_export

    root, _, calibrated, _, onnx, _ = live_setup
    seen = []

    def fake_export(model, path, **kw):  # the real one takes ~20 s: copy the one exported already
        seen.append((Path(path), capsys.readouterr().err))
        shutil.copyfile(onnx, path)
        return Path(path)

    monkeypatch.setattr(onnx_export, "export_onnx", fake_export)
    out = tmp_path / "o"
    assert cli_main(["live", str(root), "--weights", str(calibrated), "--backend", "onnx", "--out", str(out),
                     *LIVE]) == 0  # fmt: skip
    line = f"deepfuse live: exporting the network to ONNX first (about 20 s), into {out / 'model.onnx'} ...\n"
    assert seen == [(out / "model.onnx", line)]  # said on stderr before the export began
    assert "exporting" not in capsys.readouterr().err
    # without --out the graph goes to a temporary folder; with --onnx nothing is exported or said
    assert cli_main(["live", str(root), "--weights", str(calibrated), "--backend", "onnx", "--json", *LIVE]) == 0
    assert (
        seen[1][1] == "deepfuse live: exporting the network to ONNX first (about 20 s), into a temporary folder ...\n"
    )
    assert cli_main(["live", str(root), "--weights", str(calibrated), "--backend", "onnx", "--onnx", str(onnx),
                     *LIVE]) == 0  # fmt: skip
    assert len(seen) == 2 and "exporting" not in capsys.readouterr().err
