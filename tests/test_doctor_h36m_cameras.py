"""deepfuse doctor on a Human3.6M root: missing cameras (known ones are information, others a
warning, each reported once) and the usable frames of a clean trial."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from deepfuse.data import doctor


@pytest.fixture(scope="module")
def s11_root(tmp_path_factory) -> Path:
    """A synthetic archive of S11 Directions (both sub-actions, 8 frames)."""
    from deepfuse.synth.h36m import generate_h36m
    from reference import h36m_calibration_dir

    calib = h36m_calibration_dir()
    if not (calib / "camera-parameters.json").is_file():
        pytest.skip("real H36M cameras not found")
    return generate_h36m(tmp_path_factory.mktemp("h36m_s11") / "h36", subjects=(11,), actions=("Directions",),
                         frames=8, calibration=calib, progress=False)  # fmt: skip


def test_a_clean_trial_is_usable_on_every_frame(s11_root):
    """A Human3.6M trial with finite poses in mm has every frame usable: [0, num_frames)."""
    rep = doctor.diagnose(s11_root, check_mattes=False)
    s = rep.sequence(11, "Directions 1")
    assert s.status == "ok", s.issues
    for s in rep.sequences:
        assert s.usable_ranges == [(0, s.num_frames)] and s.num_usable_frames == s.num_frames == 8


def test_missing_cameras_known_ones_are_information_others_a_warning(s11_root, tmp_path):
    """S11 Directions lacks camera 54138969 in the real archive (KNOWN_MISSING_CAMERAS, and so in
    the synthetic one): that trial gets an info ``missing_camera``; the same camera missing from Directions 1
    is a warning. Each is reported once, as missing_camera of its trial (the reader's own
    missing-camera message is not repeated as a ``reader`` warning)."""
    root = tmp_path / "h36"
    shutil.copytree(s11_root, root)
    mats = root / "S11/MySegmentsMat/ground_truth_bs"
    assert not (mats / "Directions.54138969.mat").exists()  # the generator leaves it out, as the real archive
    (mats / "Directions 1.54138969.mat").unlink()
    rep = doctor.diagnose(root, check_mattes=False)
    known, other = rep.sequence(11, "Directions"), rep.sequence(11, "Directions 1")
    assert [(i.severity, i.code, i.stream) for i in known.issues] == [("info", "missing_camera", "cam1")]
    assert [(i.severity, i.code, i.stream) for i in other.issues] == [("warning", "missing_camera", "cam1")]
    assert not any("missing camera" in i.message for i in rep.issues)
    assert known.usable and other.usable


def test_a_trial_with_an_unreadable_stream_stops_before_the_pose_checks(s11_root, tmp_path):
    """A trial whose camera cannot be read is reported for that, and only that: the units and
    reprojection checks, which would compare the poses with streams already known to be broken,
    are not run (here the poses are also in metres, which alone is a ``units`` error)."""
    from deepfuse.data.h36m import load_poses
    from deepfuse.synth.h36m import write_pose_cdf

    root = tmp_path / "h36"
    shutil.copytree(s11_root, root)
    poses = root / "S11/MyPoseFeatures/D3_Positions/Directions 1.cdf"
    write_pose_cdf(poses, load_poses(poses) * 0.001)
    # the same poses alone: a units error
    alone = doctor.diagnose(root, sequences=[(11, "Directions 1")], check_mattes=False).sequence(11, "Directions 1")
    assert [(i.severity, i.code) for i in alone.issues] == [("error", "units")], alone.issues
    (root / "S11/MySegmentsMat/ground_truth_bs/Directions 1.55011271.mat").write_bytes(b"not a MATLAB file")
    s = doctor.diagnose(root, sequences=[(11, "Directions 1")], check_mattes=True).sequence(11, "Directions 1")
    assert [(i.severity, i.code, i.stream) for i in s.issues] == [("error", "unreadable", "cam2")], s.issues
    assert not s.usable and s.usable_ranges == []
