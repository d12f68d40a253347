"""Human3.6M reader edges: zero-padded take numbers, unknown camera names, known-bad cameras kept
on request, upper-case file suffixes, trials without mattes, multi-record pose files, frame
indices and strides out of range, a calibration in the root's metadata folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from deepfuse.data.h36m import CAMERA_IDS, H36M, normalize_sequence_name
from test_h36m import _HAVE_CAMERAS, JSON, frame_mask, pose_values, write_pose_cdf, write_v73_masks

pytestmark = pytest.mark.skipif(not _HAVE_CAMERAS, reason="real H36M cameras not found")


def _trial(root: Path, subject: str, name: str, cams=CAMERA_IDS, suffix: str = "mat", frames: int = 2) -> None:
    """Poses of ``frames`` frames and (for ``cams``) .mat mattes of one trial."""
    pdir = root / subject / "MyPoseFeatures" / "D3_Positions"
    mdir = root / subject / "MySegmentsMat" / "ground_truth_bs"
    pdir.mkdir(parents=True, exist_ok=True)
    mdir.mkdir(parents=True, exist_ok=True)
    write_pose_cdf(pdir / f"{name}.cdf", pose_values(frames, 0))
    for cam in cams:
        write_v73_masks(mdir / f"{name}.{cam}.{suffix}", [frame_mask(cam, 0)] * frames)


def test_take_numbers_compare_as_numbers():
    """A take number compares as a number: ``"Greeting-02"``, ``"greeting_2"`` and
    ``"Greeting 2"`` are all ``"greeting 2"``; aliases of an action are unified
    (``"Photo 01"`` is ``"takingphoto 1"``) and a name without a number has none."""
    for name in ("Greeting-02", "greeting_2", "Greeting 2", "GREETING 002"):
        assert normalize_sequence_name(name) == "greeting 2", name
    assert normalize_sequence_name("Photo 01") == normalize_sequence_name("TakingPhoto-1") == "takingphoto 1"
    assert normalize_sequence_name("WalkDog") == "walkingdog"


def test_the_known_bad_camera_is_kept_when_asked(tmp_path):
    """S11 ``Directions`` camera 54138969 is known to be corrupt: by default it is left out
    (missing ``known to be missing/corrupt``) even where its file exists; with
    ``drop_known_bad_cameras=False`` all four cameras are read."""
    _trial(tmp_path, "S11", "Directions")
    d = H36M(tmp_path, JSON)
    seq = d.sequence(11, "Directions")
    assert seq.cameras == CAMERA_IDS[1:]
    assert "known to be missing" in seq.missing_cameras["54138969"]
    keep = H36M(tmp_path, JSON, drop_known_bad_cameras=False).sequence(11, "Directions")
    assert keep.cameras == CAMERA_IDS and keep.missing_cameras == {}


def test_upper_case_matte_suffixes_are_found(tmp_path):
    """Matte files are matched ignoring the case of their suffix: ``Eating 1.54138969.MAT`` is
    camera 54138969's ``.mat`` file, and the trial has all four cameras."""
    _trial(tmp_path, "S1", "Eating 1", cams=CAMERA_IDS[:1], suffix="MAT")
    _trial(tmp_path, "S1", "Eating 1", cams=CAMERA_IDS[1:])
    seq = H36M(tmp_path, JSON).sequence(1, "Eating 1")
    assert seq.cameras == CAMERA_IDS and seq.missing_cameras == {}
    assert seq.matte_paths["54138969"].name == "Eating 1.54138969.MAT"


def test_a_trial_without_any_mattes_is_left_out_of_the_protocol_frames(tmp_path):
    """A trial with poses but no matte file of any camera is excluded (even under the default
    ``missing_camera="mask"``, which masks single cameras): protocol 1's training frames of S1
    are those of the trial with mattes only (2 frames at stride 1)."""
    _trial(tmp_path, "S1", "Eating 1")
    _trial(tmp_path, "S1", "Walking 1", cams=())
    d = H36M(tmp_path, JSON)
    assert d.sequence(1, "Walking 1").cameras == ()
    assert d.is_excluded(d.sequence(1, "Walking 1"))
    assert d.frames(1, "train", stride=1) == [(1, "Eating 1", 0), (1, "Eating 1", 1)]


def test_upper_case_pose_suffixes_are_found(tmp_path):
    """Pose files are matched ignoring the case of their suffix: ``Eating 1.CDF`` is the poses
    of trial ``Eating 1`` (2 frames, joint j of frame f at (1000 + f, 2000 + j, 3000))."""
    _trial(tmp_path, "S1", "Eating 1")
    pdir = tmp_path / "S1" / "MyPoseFeatures" / "D3_Positions"
    (pdir / "Eating 1.cdf").rename(pdir / "Eating 1.CDF")
    d = H36M(tmp_path, JSON)
    assert d.sequence(1, "Eating 1").pose_path.name == "Eating 1.CDF"
    assert d.poses(1, "Eating 1")[1, 5].tolist() == [1001.0, 2005.0, 3000.0]


def test_a_camera_without_calibration_is_left_out_of_the_trial(tmp_path):
    """A calibration mapping that lacks a camera leaves that camera out of every trial (its
    mattes are listed as missing, ``no calibration``), whatever files are on disk."""
    from deepfuse.data.h36m import load_cameras

    _trial(tmp_path, "S1", "Eating 1")
    cams = load_cameras(JSON, [1])
    partial = {1: {c: cam for c, cam in cams[1].items() if c != "58860488"}}
    seq = H36M(tmp_path, partial, missing_camera="skip_camera").sequence(1, "Eating 1")
    assert seq.cameras == ("54138969", "55011271", "60457274")
    assert seq.missing_cameras == {"58860488": "no calibration"}


def test_an_unknown_camera_name_in_cameras_h5_is_a_format_error(tmp_path):
    """A ``cameras.h5`` camera whose ``Name`` (character codes) is not one of the four
    Human3.6M ids is a FormatError naming the group and the id, not a KeyError."""
    import h5py
    import numpy as np

    from deepfuse.data.h36m import load_cameras
    from deepfuse.errors import FormatError

    p = tmp_path / "cams.h5"
    with h5py.File(p, "w") as f:
        g = f.create_group("subject1/camera1")
        for k, v in {"R": np.eye(3), "T": np.zeros(3), "f": [1000.0, 1000.0], "c": [500.0, 500.0],
                     "k": np.zeros(3), "p": np.zeros(2)}.items():  # fmt: skip
            g.create_dataset(k, data=np.asarray(v, dtype=np.float64))
        g.create_dataset("Name", data=np.array([ord(ch) for ch in "12345678"], dtype=np.uint16))
    with pytest.raises(FormatError, match=r"subject1/camera1/Name: unknown camera id '12345678'"):
        load_cameras(p, [1])


def test_record_past_the_last_frame_is_a_frame_index_error(tmp_path):
    """``record`` takes frames 0 .. n-1 of a trial of n = 2 frames: frame 2 (one past the end)
    and -1 are FrameIndexErrors naming the range ``0..1``, not an IndexError of the arrays."""
    from deepfuse.errors import FrameIndexError

    _trial(tmp_path, "S1", "Eating 1")
    d = H36M(tmp_path, JSON)
    assert d.num_frames(1, "Eating 1") == 2 and d.record(1, "Eating 1", 1).frame == 1
    for bad in (2, -1):
        with pytest.raises(FrameIndexError, match=rf"S1/Eating 1: frame {bad} out of range \(0\.\.1\)"):
            d.record(1, "Eating 1", bad)


def test_a_pose_cdf_of_several_records_is_refused_by_the_frame_count_too(tmp_path):
    """The frame count is read from the CDF header only for the usual single record of N x 96;
    a ``Pose`` of 2 records of 3 x 96 is not a D3_Positions file, and ``count_pose_frames``
    refuses it like ``load_poses`` does (FormatError), instead of answering 3."""
    import numpy as np
    from cdflib.cdfwrite import CDF

    from deepfuse.data.h36m import count_pose_frames, load_poses
    from deepfuse.errors import FormatError

    p = tmp_path / "two.cdf"
    cdf = CDF(str(p), cdf_spec={"Majority": "Row_major"}, delete=True)
    cdf.write_var(
        {"Variable": "Pose", "Data_Type": CDF.CDF_FLOAT, "Num_Elements": 1, "Rec_Vary": True, "Dim_Sizes": [3, 96]},
        var_data=np.zeros((2, 3, 96), np.float32),
    )
    cdf.close()
    with pytest.raises(FormatError, match=r"expected shape \(1, N, 96\), got \(2, 3, 96\)"):
        load_poses(p)
    with pytest.raises(FormatError, match=r"expected shape \(1, N, 96\), got \(2, 3, 96\)"):
        count_pose_frames(p)


def test_protocol_frames_refuse_a_zero_stride(tmp_path):
    """``frames(stride=0)`` is an ArgumentError naming ``stride`` (not a bare ValueError of
    ``range``); stride 1 lists every frame."""
    from deepfuse.errors import ArgumentError

    _trial(tmp_path, "S1", "Eating 1")
    d = H36M(tmp_path, JSON)
    for bad in (0, -5):
        with pytest.raises(ArgumentError, match=rf"stride: must be a positive integer, got {bad}"):
            d.frames(1, "train", stride=bad)
    assert len(d.frames(1, "train", stride=1)) == 2


def test_a_calibration_in_the_metadata_folder_of_the_root_is_used(tmp_path):
    """Without a ``cameras`` argument the reader takes ``metadata/camera-parameters.json`` of
    the root (before the bundled file): a copy whose S1 camera 54138969 translation is moved by
    +10 mm in x gives that camera's ``t`` moved by exactly 10 mm."""
    import json

    import numpy as np

    from deepfuse.data.h36m import load_cameras

    doc = json.loads(JSON.read_text())
    t = doc["extrinsics"]["S1"]["54138969"]["t"]
    t[0] = [t[0][0] + 10.0] if isinstance(t[0], list) else t[0] + 10.0
    (tmp_path / "metadata").mkdir()
    (tmp_path / "metadata" / "camera-parameters.json").write_text(json.dumps(doc))
    _trial(tmp_path, "S1", "Eating 1")
    got = H36M(tmp_path).calibration[1]["54138969"].t
    want = load_cameras(JSON, [1])[1]["54138969"].t
    np.testing.assert_allclose(got - want, [10.0, 0.0, 0.0], atol=1e-9)


def test_record_takes_only_integer_frame_indices(tmp_path):
    """``record`` refuses a frame that is not an integer (1.7 would have read frame 1, ``True``
    and ``"1"`` frame 1 too) with a DTypeError naming the trial's frame, as the TotalCapture
    reader does; a numpy integer is an integer."""
    import numpy as np

    from deepfuse.errors import DTypeError

    _trial(tmp_path, "S1", "Eating 1")
    d = H36M(tmp_path, JSON)
    assert d.record(1, "Eating 1", np.int64(1)).frame == 1
    for bad in (1.7, 1.0, True, "1"):
        with pytest.raises(DTypeError, match=r"^S1/Eating 1: frame: expected an integer"):
            d.record(1, "Eating 1", bad)
