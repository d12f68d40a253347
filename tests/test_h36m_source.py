"""Human3.6M as a convert source (python/deepfuse/data/h36m_convert.py): root detection, the
``--split`` subject sets, the per-shard ``seen`` flag and the all-zero source of a camera without
recordings. A tiny synthetic archive (S1, S9, S11; Directions, both sub-actions; 12 frames).
"""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse.data import convert as cv
from deepfuse.data.h36m_convert import H36MSource, detect_dataset, is_h36m_root
from deepfuse.data.shards import ShardDataset
from deepfuse.synth.h36m import generate_h36m
from reference import h36m_calibration_dir

CALIB = h36m_calibration_dir()
pytestmark = pytest.mark.skipif(not (CALIB / "camera-parameters.json").is_file(), reason="no Human3.6M calibration")


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    root = tmp_path_factory.mktemp("h36m_source_arch")
    return generate_h36m(root, subjects=(1, 9, 11), actions=("Directions",), frames=12, seed=5, render_scale=0.125,
                         calibration=CALIB, progress=False)  # fmt: skip


@pytest.fixture(scope="module")
def shards(archive, tmp_path_factory):
    """The "Directions" trials of S1, S9 and S11 converted (gt centring, the protocols' frames)."""
    out = tmp_path_factory.mktemp("h36m_source_shards")
    cv.convert(archive, out, cv.ConvertConfig(center="gt"), sequences=["Directions"], progress=False)
    return out


@pytest.mark.parametrize("folder", ["MyPoseFeatures", "MySegmentsMat"])
def test_a_subject_folder_with_either_poses_or_masks_is_a_h36m_root(tmp_path, folder):
    """``S{n}/MyPoseFeatures`` *or* ``S{n}/MySegmentsMat`` makes a Human3.6M root (a copy with only
    the poses, or only the masks, is still recognised, not mistaken for TotalCapture)."""
    (tmp_path / "S5" / folder).mkdir(parents=True)
    assert is_h36m_root(tmp_path) and detect_dataset(tmp_path) == "h36m"
    assert not is_h36m_root(tmp_path / "S5")


def test_convert_splits_select_the_protocols_subjects(archive):
    """``--split`` for Human3.6M keeps the subjects of the named protocol split: protocol 1 trains
    on S1, S5-S9 and tests on S11; protocol 2 (also ``train`` / ``test``) trains on S1, S5-S8 and
    tests on S9, S11 (of this archive's S1, S9, S11)."""
    src = H36MSource(archive, quiet=True)
    pairs = src.sequences()
    want = {"all": {1, 9, 11}, "train": {1}, "test": {9, 11}, "p1_train": {1, 9}, "p1_test": {11},
            "p2_train": {1}, "p2_test": {9, 11}}  # fmt: skip
    for split, subjects in want.items():
        assert {s for s, _ in src.select(split, pairs)} == subjects, split
        assert {s for s, _ in cv.select_sequences(pairs, split, source=src)} == subjects, split


def test_shards_of_training_subjects_are_seen_and_test_subjects_unseen(shards):
    """Each Human3.6M shard says ``seen`` for a protocol-2 training subject (S1) and not for a test
    subject (S9, S11): the ``seen`` / ``unseen`` shard splits follow the subjects."""
    out = shards
    ds = ShardDataset(out)
    assert {(s.subject, s.seen, s.split) for s in ds.shards} == {(1, True, "train"), (9, False, "test"),
                                                                 (11, False, "test")}  # fmt: skip
    assert {s.subject for s in ShardDataset(out, split="seen").shards} == {1}
    assert {s.subject for s in ShardDataset(out, split="unseen").shards} == {9, 11}
    assert [ds.row(i)["seen"] for i in range(len(ds))] == (ds.column("subject") == 1).tolist()


def test_a_camera_without_recordings_reads_as_every_frame_all_zero(archive):
    """S11 "Directions" has no masks of camera 54138969 (number 1): its source yields the trial's
    ``num_frames`` all-zero (H, W) frames of the calibration's image size, by index and iterating."""
    src = H36MSource(archive, quiet=True)
    seq = src.open(11, "Directions", [1, 2, 3, 4])
    try:
        assert seq.camera_present.tolist() == [False, True, True, True]
        m = seq.matte_source(1)
        w, h = src.cameras_of(11)[0].image_size
        frames = list(m.iter())
        assert len(frames) == seq.num_frames == len(m) > 0
        assert all(f.shape == (h, w) and f.dtype == np.uint8 and not f.any() for f in frames)
        assert len(list(m.iter(2, 5))) == 3 and m.read(seq.num_frames - 1).shape == (h, w)
    finally:
        seq.close()


def test_each_frame_of_a_mixed_subject_dataset_gets_its_own_subjects_cameras(archive, shards):
    """One ShardDataset over S1, S9 and S11: ``cameras_at(i)`` (what volumes and training items use)
    is frame i's subject's calibration, whichever subject was asked for first (per-subject cache),
    checked against the reader's calibration of that subject."""
    ds = ShardDataset(shards)
    src = H36MSource(archive, quiet=True)
    subjects = ds.column("subject").tolist()
    order = sorted(range(len(ds)), key=lambda i: -subjects[i])  # S11 first, S1 last
    assert [subjects[i] for i in order][0] == 11 and {1, 9, 11} <= set(subjects)
    for i in order:
        want = src.cameras_of(subjects[i])
        got = ds.cameras_at(i)
        assert [c.name for c in got] == [c.name for c in want]
        for a, b in zip(got, want):
            np.testing.assert_allclose(a.t, b.t, atol=1e-9)
            np.testing.assert_allclose(a.R, b.R, atol=1e-12)
    assert not np.allclose(src.cameras_of(1)[0].t, src.cameras_of(11)[0].t)  # the subjects do differ
