"""Quaternions far from unit norm are an error, and lookups raise deepfuse errors.

1. The design's rule (public quaternions are unit norm; non-unit or zero ones are an error, never
   silently normalised): a norm within 1e-3 of 1 is accepted and used normalised, one further off
   raises :class:`~deepfuse.errors.QuaternionError` saying the norm. The TotalCapture readers
   (``QuaternionFormatError`` naming the file and line), ``geometry.bone_directions_local`` and
   ``Estimator`` (naming ``bone_quats[t, b]``) took any non-zero norm and normalised it: a
   calibration line with w = 7.5 or w = 1e-5 read as a unit quaternion. One tolerance, the one
   :func:`deepfuse.quat.rotate` has always had.
2. A missing sequence, camera or report raises :class:`~deepfuse.errors.UnknownKeyError` (also a
   ``KeyError``), a frame out of range :class:`~deepfuse.errors.FrameIndexError` (also an
   ``IndexError``); they were bare builtins, which ``except DeepfuseError`` missed.

Expected messages are written out by hand from the values the tests plant.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

import deepfuse as df
from deepfuse import geometry, quat, skeleton
from deepfuse.data import shards as sh
from deepfuse.data import totalcapture as tc
from deepfuse.data.doctor import DoctorReport
from deepfuse.data.h36m import H36M
from deepfuse.data.mattes import ImageFolderMattes
from deepfuse.errors import DeepfuseError, FormatError, FrameIndexError, QuaternionError, UnknownKeyError
from deepfuse.inference import LoadedModel
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.packed import pack_matte
from deepfuse.sample import InputSpec
from deepfuse.synth.body import make_subjects
from reference import h36m_calibration_dir, random_camera

FIXTURE = Path(__file__).parent / "fixtures" / "tc_mini"
TABLE = skeleton.IMU_BONE_DIRECTION  # (13, 3) unit o_b
Q = np.tile([1.0, 0.0, 0.0, 0.0], (13, 1))  # identity bone orientations, w-first
UNIT = "expected a unit quaternion: norm 1 to within 0.001"


@pytest.fixture()
def tree(tc_mini: Path) -> Path:
    """A writable copy of the miniature TotalCapture tree."""
    return tc_mini  # conftest: a writable copy of tests/fixtures/tc_mini


def _edit(path: Path, line: int, new: str) -> None:
    lines = path.read_text().splitlines()
    lines[line - 1] = new
    path.write_text("\n".join(lines) + "\n")


def _file_error(call, path: Path, line: int) -> str:
    """The message of the QuaternionFormatError ``call()`` raises, checked to name ``path:line``."""
    with pytest.raises(tc.QuaternionFormatError) as info:
        call()
    e = info.value
    assert isinstance(e, FormatError) and isinstance(e, QuaternionError) and isinstance(e, ValueError)
    assert (Path(e.path), e.line) == (path, line)
    assert str(e).startswith(f"{path}:{line}: ")
    return str(e)[len(f"{path}:{line}: ") :]


# --- 1. the readers -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "w, norm",
    [("7.5", "7.5"), ("1e-5", "1e-05"), ("1.0011", "1.0011"), ("0.9989", "0.9989"), ("-2", "2")],
)
def test_a_calibration_line_far_from_unit_norm_names_file_line_and_norm(tree: Path, w: str, norm: str):
    """Files are x-y-z-w: ``Pelvis 0 0 0 7.5`` is w = 7.5 (w-first [7.5, 0, 0, 0]); it used to read
    as the identity, as did w = 1e-5 (anything from 1e-6 up)."""
    p = tree / "imu/S1/s1_Acting1_calib_imu_ref.txt"
    _edit(p, 4, f"Pelvis 0 0 0 {w}")
    got = _file_error(lambda: tc.read_imu_calibration(p), p, 4)
    assert got == f"calibration quaternion: quaternion [{float(w)}, 0.0, 0.0, 0.0] has norm {norm}, {UNIT}"


@pytest.mark.parametrize("w", ["1.0009", "0.9991", "1.0001", "1"])
def test_a_calibration_norm_within_1e_3_of_one_is_taken_normalised(tree: Path, w: str):
    p = tree / "imu/S1/s1_Acting1_calib_imu_ref.txt"
    _edit(p, 4, f"Pelvis 0 0 0 {w}")
    q = tc.read_imu_calibration(p)
    np.testing.assert_array_equal(q[2], [1.0, 0.0, 0.0, 0.0])  # Pelvis, w-first: w / |w| exactly 1
    np.testing.assert_array_equal(q[0], [1.0, 0.0, 0.0, 0.0])  # Head, as the fixture has it


def test_the_sensors_and_orientation_files_refuse_non_unit_quaternions(tree: Path):
    s = tree / "imu/S1/s1_Acting1_Xsens.sensors"  # w-x-y-z, then acceleration
    _edit(s, 20, "L_LowLeg\t2\t0\t0\t0\t0\t0\t9.81")
    assert (
        _file_error(lambda: tc.read_sensors(s), s, 20)
        == f"IMU orientation: quaternion [2.0, 0.0, 0.0, 0.0] has norm 2, {UNIT}"
    )
    o = tree / "vicon/s1/Acting1/gt_skel_gbl_ori.txt"  # x-y-z-w per joint; Head (7th) is "1 0 0 0"
    lines = o.read_text().splitlines()
    lines[2] = lines[2].replace("1 0 0 0", "0.6 0 0 0", 1)  # x = 0.6: w-first [0, 0.6, 0, 0]
    o.write_text("\n".join(lines) + "\n")
    got = _file_error(lambda: tc.read_gt_orientations(o), o, 3)
    assert got == f"joint orientation: quaternion [0.0, 0.6, 0.0, 0.0] has norm 0.6, {UNIT}"


def test_zero_and_non_finite_lines_keep_their_messages(tree: Path):
    p = tree / "imu/S1/s1_Acting1_calib_imu_ref.txt"
    _edit(p, 4, "Pelvis 0 0 0 0")
    assert (
        _file_error(lambda: tc.read_imu_calibration(p), p, 4)
        == "calibration quaternion: zero-norm quaternion [0.0, 0.0, 0.0, 0.0]"
    )
    _edit(p, 4, "Pelvis 0 nan 0 1")
    assert (
        _file_error(lambda: tc.read_imu_calibration(p), p, 4)
        == "calibration quaternion: non-finite quaternion [1.0, 0.0, nan, 0.0]"
    )


def test_the_fixture_tree_reads_whole():
    """Real-format values (0.7071068 twice: norm 1 + 1.7e-7) pass; the bone orientations are unit."""
    seq = tc.TotalCapture(FIXTURE).open(1, "acting1")
    bq = seq.bone_quats
    assert bq.shape == (3, 13, 4)
    np.testing.assert_allclose(np.linalg.norm(bq, axis=-1), 1.0, atol=1e-15)


def test_bone_orientations_canonical_refuses_a_non_unit_input():
    """It normalised the product of whatever it was given."""
    q_imu, q_ref = np.tile(Q, (2, 1, 1)), Q.copy()
    q_ref[5] *= 3.0
    with pytest.raises(QuaternionError) as info:
        tc.bone_orientations_canonical(q_imu, q_ref, Q)
    assert str(info.value) == f"q_ref[5]: quaternion [3.0, 0.0, 0.0, 0.0] has norm 3, {UNIT}"
    got = tc.bone_orientations_canonical(q_imu * 1.0009, Q, Q)  # within 1e-3: unit, normalised
    want = tc._canonical_sign(np.broadcast_to(tc.Q_VICON_TO_CANON, got.shape))  # q_M of identities
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


# --- 1. bone_directions_local and the Estimator -------------------------------------------------
def _q_error(call, *args) -> str:
    with pytest.raises(QuaternionError) as info:
        call(*args)
    assert isinstance(info.value, DeepfuseError) and isinstance(info.value, ValueError)
    return str(info.value)


def test_bone_directions_local_refuses_a_non_unit_quaternion_naming_it():
    q = Q.copy()
    q[3] = [2.0, 0.0, 0.0, 0.0]
    want = f"bone_quats[3]: quaternion [2.0, 0.0, 0.0, 0.0] has norm 2, {UNIT} (IMU bone 3); 1 bad in all"
    assert _q_error(geometry.bone_directions_local, q, 0.0) == want
    qs = np.stack([Q, Q])
    qs[1, 4] = [2.0, 0.0, 0.0, 0.0]
    qs[1, 9] = [0.0, 0.0, 0.0, 1e-170]  # tiny: not a unit quaternion either (its norm is said)
    want = f"bone_quats[1, 4]: quaternion [2.0, 0.0, 0.0, 0.0] has norm 2, {UNIT} (IMU bone 4, frame 1); 2 bad in all"
    assert _q_error(geometry.bone_directions_local, qs, [0.0, 0.5]) == want
    qs[1, 4] = Q[0]
    tiny = "bone_quats[1, 9]: quaternion [0.0, 0.0, 0.0, 1e-170] has norm 1e-170"
    want = f"{tiny}, {UNIT} (IMU bone 9, frame 1); 1 bad in all"
    assert _q_error(geometry.bone_directions_local, qs, [0.0, 0.5]) == want
    qs[0, 2] = 0.0  # the first bad one in C order is named, whatever its kind
    want = "bone_quats[0, 2]: zero quaternion [0.0, 0.0, 0.0, 0.0] (IMU bone 2, frame 0); 2 bad in all"
    assert _q_error(geometry.bone_directions_local, qs, [0.0, 0.5]) == want


@pytest.mark.parametrize("scale", [1.0009, 0.9991, 1.0])
def test_bone_directions_local_takes_a_norm_within_1e_3_normalised(scale):
    """The identity scaled by ``scale`` normalises to the identity exactly: R(q) o_b = o_b."""
    np.testing.assert_array_equal(geometry.bone_directions_local(Q * scale, 0.0), TABLE)


@pytest.mark.parametrize("scale", [1.0011, 0.9989])
def test_the_tolerance_is_the_one_of_quat_rotate(scale):
    """Just outside 1e-3 both refuse the same quaternion; just inside (above) both take it."""
    q = np.array([scale, 0.0, 0.0, 0.0])
    with pytest.raises(QuaternionError, match=r"^q: .*expected a unit quaternion"):
        quat.rotate(q, [1.0, 0.0, 0.0])
    assert "has norm" in _q_error(geometry.bone_directions_local, q[None], 0.0, TABLE[:1])


def _random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), decimals=st.integers(4, 8))
def test_unit_quaternions_printed_with_4_or_more_decimals_pass(seed, decimals):
    """What files hold (4 to 8 decimals): norms off 1 by at most ~1e-4. They are taken and used
    normalised: the same directions as the exact unit quaternions, to the rounding."""
    rng = np.random.default_rng(seed)
    q = _random_unit(rng, 13)
    printed = np.round(q, decimals)
    assert np.abs(np.linalg.norm(printed, axis=-1) - 1).max() <= 1e-4
    got = geometry.bone_directions_local(printed, 0.3)
    want = quat.rotate(printed / np.linalg.norm(printed, axis=-1, keepdims=True), TABLE)  # independent of the layer
    c, s = math.cos(0.3), math.sin(0.3)
    want = want @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])  # Rz(yaw)^T applied to rows
    np.testing.assert_allclose(got, want, atol=1e-12)


TINY = dict(num_cameras=8, input_resolution=16, voxel_size=140.0, heatmap_resolution=8, stem_channels=4, stem_stride=1,
            channels=8, channel_increase=4, depth=1, num_blocks=1)  # fmt: skip
W, H = 120, 68


@pytest.fixture(scope="module")
def estimator():
    torch.manual_seed(0)
    spec = InputSpec(resolution=16, voxel_size=140.0, bone_directions=TABLE.tolist())
    rng = np.random.default_rng(0)
    cams = [random_camera(rng, size=(W, H), name=f"cam{k}") for k in range(8)]
    return df.Estimator(LoadedModel(DeepFuse(DeepFuseConfig(**TINY)).eval(), spec), cams, center="hull", device="cpu")


def _mattes() -> np.ndarray:
    m = np.zeros((8, H, W), np.uint8)
    m[:, 10:58, 40:80] = 255
    return m


def test_the_estimator_refuses_a_non_unit_quaternion_with_the_layer_s_message(estimator):
    q = Q.copy()
    q[4] = [2.0, 0.0, 0.0, 0.0]
    want = f"bone_quats[4]: quaternion [2.0, 0.0, 0.0, 0.0] has norm 2, {UNIT} (IMU bone 4); 1 bad in all"
    assert _q_error(estimator, _mattes(), q) == want
    qs = np.stack([Q, Q, Q])
    qs[2, 4] = [2.0, 0.0, 0.0, 0.0]
    want = f"bone_quats[2, 4]: quaternion [2.0, 0.0, 0.0, 0.0] has norm 2, {UNIT} (IMU bone 4, frame 2); 1 bad in all"
    assert _q_error(estimator.predict_batch, [_mattes()] * 3, qs) == want
    assert _q_error(geometry.bone_directions_local, qs, np.zeros(3)) == want  # one message, one helper


def test_the_estimator_takes_a_norm_within_1e_3_as_the_unit_one(estimator):
    q = Q.copy()
    q[5] = [0.0, 0.0, 1.0009, 0.0]
    got = estimator(_mattes(), q)["stage2"]
    want = estimator(_mattes(), np.where(np.arange(13)[:, None] == 5, [0.0, 0.0, 1.0, 0.0], Q))["stage2"]
    np.testing.assert_array_equal(got, want)


# --- 2. lookups -------------------------------------------------------------------------------
def test_a_missing_h36m_sequence_is_an_unknown_key_error(tmp_path: Path):
    ds = H36M(tmp_path, h36m_calibration_dir() / "camera-parameters.json")
    for call in (lambda: ds.sequence(1, "Nope"), lambda: ds.mattes("S1", "Nope", "54138969"),
                 lambda: ds.record(1, "Nope", 0)):  # fmt: skip
        with pytest.raises(UnknownKeyError) as info:
            call()
        assert isinstance(info.value, KeyError) and isinstance(info.value, DeepfuseError)
        assert str(info.value) == f"no sequence S1/Nope under {tmp_path}"  # the message, not its repr


def test_a_missing_doctor_report_and_synth_group_are_unknown_key_errors():
    rep = DoctorReport(root="somewhere")
    with pytest.raises(UnknownKeyError) as info:
        rep.sequence(1, "walking2")
    assert isinstance(info.value, KeyError) and info.value.args == ((1, "walking2"),)
    with pytest.raises(KeyError) as info2:
        make_subjects(0, (1,))[1].group_factor("tail")
    assert type(info2.value) is UnknownKeyError and str(info2.value) == "tail"


def _frame_error(call, match: str) -> FrameIndexError:
    with pytest.raises(FrameIndexError, match=match) as info:
        call()
    assert isinstance(info.value, IndexError) and isinstance(info.value, DeepfuseError)
    return info.value


def test_a_frame_out_of_range_of_a_totalcapture_sequence_is_a_frame_index_error():
    seq = tc.TotalCapture(FIXTURE).open(1, "acting1")  # 3 frames
    for bad in (3, -4):
        _frame_error(lambda bad=bad: seq.frame(bad), rf"frame {bad} out of range \[0, 3\)$")
        _frame_error(lambda bad=bad: seq.mattes(bad), rf"frame {bad} out of range \[0, 3\)$")
    _frame_error(lambda: next(seq.iter_mattes(-1)), r"start must be >= 0, got -1$")
    with pytest.raises(FormatError, match="mattes of camera 1 not found"):  # -3: frame 0, in range (no mattes here)
        seq.frame(-3)


def test_a_frame_out_of_range_of_a_matte_folder_is_a_frame_index_error(tmp_path: Path):
    from PIL import Image

    d = tmp_path / "imgs"
    d.mkdir()
    for i in range(3):
        Image.fromarray(np.full((4, 6), 255 * (i % 2), np.uint8)).save(d / f"{i}.png")
    m = ImageFolderMattes(d)
    _frame_error(lambda: m.read(3), rf"{d}: frame 3 out of range \[0, 3\)$")
    _frame_error(lambda: m[-4], rf"{d}: frame -4 out of range \[0, 3\)$")
    _frame_error(lambda: list(m.iter(-1)), rf"{d}: start frame must be >= 0, got -1$")
    assert [int(f.max()) for f in m] == [0, 255, 0]  # iteration still ends at the last frame
    # a stop past the end is clipped to the frames there are (documented), not an error mid-way
    assert [int(f.max()) for f in m.iter(1, 10**6)] == [255, 0]


def test_a_shard_index_out_of_range_is_a_frame_index_error(tmp_path: Path):
    rng = np.random.default_rng(3)
    cams = [random_camera(rng, size=(8, 6), name=f"cam{k}") for k in range(2)]
    path = tmp_path / "s.h5"
    attrs = {"format": sh.FORMAT_NAME, "version": sh.FORMAT_VERSION, "subject": 11, "sequence": "Directions 1",
             "part": 0, "split": "test", "seen": False,
             "config": {"cameras": [c.to_dict() for c in cams], "threshold": 0.5, "dataset": "h36m"}}  # fmt: skip
    n, k = 2, len(cams)
    with sh.ShardWriter(path, n, k, attrs, num_joints=17, num_bones=0, with_joint_quats=False) as w:
        w.write([[pack_matte(np.full((6, 8), 255, np.uint8)) for _ in cams] for _ in range(n)],
                joints=np.zeros((n, 17, 3)) + [0, 0, 1000], center=np.tile([0.0, 0.0, 1000.0], (n, 1)),
                frame=np.arange(n), partial=np.zeros(n, bool), joint_visible=np.ones((n, k, 17), bool),
                center_ok=np.ones(n, bool), center_voxels=np.ones(n, np.int32))  # fmt: skip
        w.commit()
    ds = sh.ShardDataset(path)
    for bad in (2, -3):
        _frame_error(lambda bad=bad: ds[bad], rf"^ShardDataset index {bad} out of range \[0, 2\)$")
    assert ds[-1].frame == 1
