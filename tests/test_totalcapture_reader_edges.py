"""TotalCapture reader edges: data past the ``.sensors`` header's frame count, an empty
``.sensors`` file, a space-separated ground-truth header, the case of the ``available`` pairs of
:func:`split_sequences`, held-out bounds, case-insensitive file lookup, clipped matte and bone
streams, cameras scaled to the stored mattes."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from deepfuse.data import totalcapture as tc

SENSORS = "imu/S1/s1_Acting1_Xsens.sensors"
GT_POS = "vicon/s1/Acting1/gt_skel_gbl_pos.txt"


def test_frames_past_the_header_count_are_ignored_with_a_warning(tc_mini: Path, caplog):
    """A ``.sensors`` file holding more frames than its header declares reads the declared
    frames (the fixture has 3; a header of ``13 2`` keeps the first 2, unchanged) and logs a
    warning naming the line where the extra data start (line 30 = 1 header + 2 x 14 lines + 1)."""
    p = tc_mini / SENSORS
    full = tc.read_sensors(p)
    lines = p.read_text().splitlines()
    assert lines[0].split() == ["13", "3"]
    lines[0] = "13\t2"
    p.write_text("\n".join(lines) + "\n")
    with caplog.at_level(logging.WARNING, logger="deepfuse.data.totalcapture"):
        imu = tc.read_sensors(p)
    assert imu.num_frames == 2
    np.testing.assert_array_equal(imu.q_imu, full.q_imu[:2])
    np.testing.assert_array_equal(imu.acc, full.acc[:2])
    assert any("data after the 2 frames of the header ignored" in r.getMessage() and ":30:" in r.getMessage()
               for r in caplog.records), [r.getMessage() for r in caplog.records]  # fmt: skip


def test_a_sensors_file_of_zero_frames_reads_as_empty(tc_mini: Path):
    """A header of ``13 0`` (a take with no IMU frames) is a valid, empty stream: (0, 13, 4)
    orientations and (0, 13, 3) accelerations, not a FormatError (only negative counts are)."""
    p = tc_mini / SENSORS
    p.write_text("13\t0\n")
    imu = tc.read_sensors(p)
    assert imu.num_frames == 0 and imu.q_imu.shape == (0, 13, 4) and imu.acc.shape == (0, 13, 3)
    p.write_text("13\t-1\n")
    with pytest.raises(tc.FormatError, match="bad counts"):
        tc.read_sensors(p)


def test_a_space_separated_ground_truth_header_reads_like_a_tab_separated_one(tc_mini: Path):
    """The joint-name header of ``gt_skel_gbl_pos.txt`` may be space-separated (the data lines
    keep their tab-separated ``x y z`` fields): the positions read the same as with tabs; the
    fixture's frame 1 Hips is (1, 2, 3) inches and frame 2 LeftFoot (20, 0.5, -4)."""
    p = tc_mini / GT_POS
    want = tc.read_gt_positions(p)
    lines = p.read_text().splitlines()
    lines[0] = " ".join(lines[0].split())
    assert "\t" not in lines[0]
    p.write_text("\n".join(lines) + "\n")
    got = tc.read_gt_positions(p)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got[0, 0], [1, 2, 3])
    np.testing.assert_array_equal(got[1, tc.skeleton.TC_INDEX["LeftFoot"]], [20, 0.5, -4])


def test_split_sequences_matches_available_pairs_in_any_case():
    """``available`` pairs are matched ignoring the case of the sequence name and with the
    subject as any integer-like value: ``(1, "Walking2")`` and ``("2", "ACTING3")`` are the test
    split's ``(1, "walking2")`` and ``(2, "acting3")``; a training sequence is not listed."""
    got = tc.split_sequences("test", available=[(1, "Walking2"), ("2", "ACTING3"), (1, "Acting1")])
    assert got == [(1, "walking2"), (2, "acting3")]


def _two_camera_sequence(tc_mini: Path):
    """S1 acting1 with camera 1 mattes of 5 frames and camera 2 of 6 (IMU 3, positions 3):
    the sequence has 3 frames, the videos hold more."""
    from test_totalcapture import bar_frames, make_video

    mdir = tc_mini / "mattes" / "S1" / "acting1"
    make_video(mdir / "TC_S1_acting1_cam1.mp4", bar_frames(5))
    make_video(mdir / "TC_S1_acting1_cam2.mp4", bar_frames(6))
    seq = tc.TotalCapture(tc_mini).open(1, "acting1")
    assert seq.num_frames == 3
    return seq


def test_iter_mattes_stops_at_the_sequence_end_where_the_videos_go_on(tc_mini: Path):
    """``iter_mattes(start, stop)`` clips ``stop`` to :attr:`num_frames` (3, the shortest
    stream), even though the videos hold 5 and 6 frames: ``stop=10`` yields frames 0, 1, 2 (the
    bar of frame i is at column 2i)."""
    from test_totalcapture import bar_index

    seq = _two_camera_sequence(tc_mini)
    got = list(seq.iter_mattes(0, 10))
    assert [bar_index(m[0]) for m in got] == [0, 1, 2]
    assert [bar_index(m[1]) for m in got] == [0, 1, 2]
    assert len(list(seq.iter_mattes(2, 10))) == 1


def test_imu_data_truncated_cuts_every_per_frame_stream():
    """``IMUData.truncated(n)`` cuts ``q_imu``, ``acc``, ``gyro`` and ``mag`` to their first
    ``n`` frames (the same values) and shares the per-sensor calibrations."""
    rng = np.random.default_rng(0)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (5, 13, 1))
    acc, gyro, mag = (rng.normal(size=(5, 13, 3)) for _ in range(3))
    ref = np.tile([1.0, 0.0, 0.0, 0.0], (13, 1))
    cut = tc.IMUData(q, acc, gyro, mag, ref, ref).truncated(2)
    assert cut.num_frames == 2
    for got, full in ((cut.q_imu, q), (cut.acc, acc), (cut.gyro, gyro), (cut.mag, mag)):
        np.testing.assert_array_equal(got, full[:2])
    assert cut.q_ref is ref and cut.q_bone_calib is ref


def test_a_longer_imu_stream_is_cut_to_the_sequence_length(tc_mini: Path):
    """With one ground-truth frame removed (positions 2 frames, IMU 3) the sequence has 2
    frames and its IMU-derived arrays, ``bone_quats`` and ``imu_raw``, have 2 rows: the first 2
    of the 3 the IMU file gives."""
    p = tc_mini / GT_POS
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:-1]) + "\n")
    seq = tc.TotalCapture(tc_mini).open(1, "acting1")
    assert seq.frame_counts["imu"] == 3 and seq.num_frames == 2
    full = tc.read_sensors(tc_mini / SENSORS)
    assert seq.bone_quats.shape == (2, 13, 4)
    assert seq.imu_raw.num_frames == 2
    np.testing.assert_array_equal(seq.imu_raw.q_imu, full.q_imu[:2])


def test_a_one_frame_sequence_has_an_empty_training_part_not_a_negative_stop():
    """``holdout_bounds`` never gives a negative stop: 1 frame holds out ceil(1 * 10 / 100) = 1
    frame and leaves (0, 0) (not -1 for the gap); 0 frames give (0, 0); 2 frames (0, 1)."""
    assert tc.holdout_bounds(1) == (0, 0)
    assert tc.holdout_bounds(0) == (0, 0)
    assert tc.holdout_bounds(2) == (0, 1)


def test_a_nearly_uniform_matte_size_scales_the_camera_by_the_width_ratio():
    """Mattes of 480x271 for a 1920x1080 camera (height ratio 0.2509, within 1% of 0.25) take
    the camera scaled by the width ratio 0.25, with the mattes' own size: fx' = 0.25 fx and
    cx' = 0.25 (cx + 0.5) - 0.5 (:meth:`Camera.scaled`)."""
    from deepfuse.geometry import Camera

    K = np.array([[1500.0, 0.0, 960.0], [0.0, 1500.0, 540.0], [0.0, 0.0, 1.0]])
    cam = Camera(K, np.eye(3), np.zeros(3), image_size=(1920, 1080))
    got = tc.camera_for_image_size(cam, (480, 271))
    assert got is not None and tuple(got.image_size) == (480, 271)
    np.testing.assert_allclose(got.K[0, 0], 375.0)
    np.testing.assert_allclose(got.K[1, 1], 375.0)
    np.testing.assert_allclose(got.K[:2, 2], [0.25 * 960.5 - 0.5, 0.25 * 540.5 - 0.5])
    assert tc.camera_for_image_size(cam, (480, 300)) is None  # 0.25 vs 0.278: not uniform


@pytest.mark.parametrize("listed_first", ["Calib.txt", "calib.txt"])
def test_find_ci_picks_the_first_name_in_sorted_order_among_case_variants(tmp_path: Path, monkeypatch, listed_first):
    """Where a case-sensitive file system holds both ``Calib.txt`` and ``calib.txt``,
    :func:`find_ci` returns the first in sorted order (``Calib.txt``: upper case sorts first),
    whichever order the folder lists them in (both listing orders are made here: a real folder's
    order depends on the file system)."""
    import os

    (tmp_path / "calib.txt").write_text("a")
    (tmp_path / "Calib.txt").write_text("b")
    if len(list(tmp_path.iterdir())) < 2:  # pragma: no cover - a case-insensitive file system
        pytest.skip("the file system folds case")
    real = os.scandir

    def listing(path):
        entries = list(real(path))
        return sorted(entries, key=lambda e: e.name != listed_first) if Path(path) == tmp_path else entries

    monkeypatch.setattr(tc.os, "scandir", listing)
    assert [e.name for e in tc.os.scandir(tmp_path)][0] == listed_first
    assert tc.find_ci(tmp_path, "CALIB.TXT", kind="file") == tmp_path / "Calib.txt"


def test_find_ci_of_a_folder_skips_a_file_of_that_name(tmp_path: Path):
    """``kind="dir"`` looks at folders only: a file ``Walking2`` is not the sequence folder
    ``walking2`` (None when only the file is there; the folder once it exists)."""
    (tmp_path / "Walking2").write_text("not a folder")
    assert tc.find_ci(tmp_path, "walking2", kind="dir") is None
    assert tc.find_ci(tmp_path, "walking2", kind="file") == tmp_path / "Walking2"
    (tmp_path / "walking2").mkdir()
    assert tc.find_ci(tmp_path, "WALKING2", kind="dir") == tmp_path / "walking2"


def test_holdout_bounds_refuses_a_negative_frame_count():
    """A negative ``num_frames`` is an ArgumentError naming ``num_frames`` (it would otherwise
    give a held-out start of -1)."""
    with pytest.raises(tc.ArgumentError, match=r"num_frames: expected an integer >= 0, got -1"):
        tc.holdout_bounds(-1)
