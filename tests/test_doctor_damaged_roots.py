"""``deepfuse doctor`` on damaged copies of a tiny synthetic TotalCapture root:

* every issue about a missing or unreadable file names it by its path below ROOT (the path the
  reader's own error gives, less the root), and a missing mattes folder names the sequence's;
* subject folders that give no sequence (``imu/s2`` emptied, or holding other files) and matte
  videos of cameras the calibration does not hold are reported, not skipped as the readers skip
  them;
* the summary line counts in the singular for one (``1 sequence``, ``1 warning``).

Expected messages are written out by hand from the damage each test does.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from deepfuse.cli import main as cli_main
from deepfuse.data import doctor
from deepfuse.data.totalcapture import TotalCapture
from deepfuse.errors import FormatError

SEQS = {1: ["walking2"], 2: ["acting1"], 4: ["walking1"]}


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    from deepfuse import synth

    root = tmp_path_factory.mktemp("doctor_roots") / "tc"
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


# --- issues name the file -------------------------------------------------------------------------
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
    assert got == [(severity, stream, f"{rel} not found ({what})")]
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
        ("error", "mattes/S4/walking1 not found (the mattes folder)")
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


# --- data the readers skip ------------------------------------------------------------------------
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


# --- the summary in the singular ------------------------------------------------------------------
def test_the_doctor_summary_counts_in_the_singular_for_one():
    def report(*issues: tuple[str, str]) -> doctor.DoctorReport:
        s = doctor.SequenceReport(1, "walking2", num_frames=5, usable_ranges=[(0, 5)])
        for sev, code in issues:
            s.add(sev, code, "m")
        return doctor.DoctorReport("r", sequences=[s])

    last = doctor.format_report(report(("error", "a"), ("warning", "b"))).splitlines()[-1]
    assert last == "1 sequence, 0 usable, 1 error, 1 warning"
    last = doctor.format_report(report(("error", "a"), ("error", "b"), ("info", "c"))).splitlines()[-1]
    assert last == "1 sequence, 0 usable, 2 errors, 0 warnings"
    two = report()
    two.sequences.append(doctor.SequenceReport(2, "acting1", num_frames=5, usable_ranges=[(0, 1)]))
    assert doctor.format_report(two).splitlines()[-1] == "2 sequences, 2 usable, 0 errors, 0 warnings"
