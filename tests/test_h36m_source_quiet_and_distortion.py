"""H36MSource settings (python/deepfuse/data/h36m_convert.py) on a hand-made Human3.6M root (the
calibration file and an ``S11/MyPoseFeatures`` folder, no recordings): ``quiet=True`` keeps the
reader's findings out of the log (they stay in ``ds.issues``) and puts the logger's level back,
``quiet=False`` logs them as warnings; ``distortion="ignore"`` gives plain pinhole cameras with
the same intrinsics, pose, size and name, ``"apply"`` keeps the ``h36m`` lens model; there are 4
cameras per subject, in CAMERA_IDS order. An unknown ``distortion`` or ``--split`` name is an
ArgumentError (split names are case-insensitive); the cameras of a subject the calibration lacks
(S12) are a FormatError naming it.
"""

from __future__ import annotations

import logging
import shutil

import numpy as np
import pytest

from deepfuse.data.h36m import CAMERA_IDS
from deepfuse.data.h36m_convert import H36MSource
from deepfuse.errors import ArgumentError, FormatError
from reference import h36m_calibration_dir

CALIB = h36m_calibration_dir() / "camera-parameters.json"
pytestmark = pytest.mark.skipif(not CALIB.is_file(), reason="no Human3.6M calibration")
LOGGER = "deepfuse.data.h36m"


@pytest.fixture
def root(tmp_path):
    (tmp_path / "S11" / "MyPoseFeatures" / "D3_Positions").mkdir(parents=True)
    shutil.copy(CALIB, tmp_path)
    return tmp_path


@pytest.mark.parametrize("quiet", [True, False])
def test_quiet_keeps_the_readers_findings_out_of_the_log_only(root, caplog, quiet):
    caplog.set_level(logging.WARNING, logger=LOGGER)
    src = H36MSource(root, quiet=quiet)
    assert src.ds.issues  # S11 has no masks folder: a finding either way
    logged = [r for r in caplog.records if r.name == LOGGER and r.levelno == logging.WARNING]
    assert bool(logged) is (not quiet)
    assert logging.getLogger(LOGGER).level == logging.WARNING  # restored


def test_an_unknown_distortion_or_split_is_an_argument_error(root):
    with pytest.raises(ArgumentError, match="distortion"):
        H36MSource(root, distortion="undistort", quiet=True)
    src = H36MSource(root, quiet=True)
    pairs = [(1, "Directions"), (9, "Directions"), (11, "Directions")]
    with pytest.raises(ArgumentError, match="split"):
        src.select("p3_train", pairs)
    assert src.select("P1_Test", pairs) == [(11, "Directions")]  # names are case-insensitive


def test_cameras_of_a_subject_without_calibration_is_a_format_error(root):
    src = H36MSource(root, quiet=True)
    with pytest.raises(FormatError, match="no calibration for subject S12"):
        src.cameras_of(12)


def test_ignoring_distortion_gives_pinholes_of_the_same_cameras(root):
    apply = H36MSource(root, quiet=True).cameras_of(11)
    plain = H36MSource(root, distortion="ignore", quiet=True).cameras_of(11)
    assert [c.name for c in apply] == [c.name for c in plain] == list(CAMERA_IDS)
    assert H36MSource(root, quiet=True).num_cameras == len(CAMERA_IDS) == 4
    for a, p in zip(apply, plain):
        assert a.dist_model == "h36m" and np.any(a.dist != 0)
        assert p.dist_model == "none"
        np.testing.assert_array_equal(a.K, p.K)
        np.testing.assert_array_equal(a.R, p.R)
        np.testing.assert_array_equal(a.t, p.t)
        assert tuple(a.image_size) == tuple(p.image_size)
