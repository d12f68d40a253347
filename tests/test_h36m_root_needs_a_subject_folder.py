"""Human3.6M root detection (python/deepfuse/data/h36m_convert.py, ``is_h36m_root``): only a
folder ``S{n}`` (S followed by digits) holding ``MyPoseFeatures`` or ``MySegmentsMat`` makes a
root. A path that is not a folder, a subject-like folder with another name (``T1``, ``Sx``,
``S``), an ``S{n}`` *file* or an ``S{n}`` folder without either sub-folder is not a root, and
``detect_dataset`` then falls through to its "neither" error (or to TotalCapture when a
``calibration.cal`` is there).
"""

from __future__ import annotations

import pytest

from deepfuse.data.h36m_convert import detect_dataset, is_h36m_root
from deepfuse.errors import FormatError


def test_a_path_that_is_not_a_folder_is_not_a_root(tmp_path):
    a_file = tmp_path / "f"
    a_file.write_text("x")
    assert is_h36m_root(tmp_path / "missing") is False
    assert is_h36m_root(a_file) is False


@pytest.mark.parametrize("name", ["T1", "Sx", "S", "s1x"])
def test_a_folder_not_named_s_and_digits_does_not_make_a_root(tmp_path, name):
    (tmp_path / name / "MyPoseFeatures").mkdir(parents=True)
    assert is_h36m_root(tmp_path) is False
    with pytest.raises(FormatError, match="neither a Human3.6M root"):
        detect_dataset(tmp_path)


def test_a_subject_folder_without_poses_or_masks_is_not_a_root(tmp_path):
    (tmp_path / "S1" / "Videos").mkdir(parents=True)
    (tmp_path / "S5").write_text("a file, not a subject folder")
    assert is_h36m_root(tmp_path) is False
    (tmp_path / "calibration.cal").write_text("8 0\n")
    assert detect_dataset(tmp_path) == "totalcapture"


def test_the_first_matching_subject_folder_makes_a_root(tmp_path):
    (tmp_path / "notes").mkdir()
    (tmp_path / "S11" / "MySegmentsMat").mkdir(parents=True)
    assert is_h36m_root(tmp_path) is True
    assert detect_dataset(tmp_path) == "h36m"
