"""File-format fidelity: the readers (and the synthetic writers) against the dataset descriptions.

The readers are otherwise exercised mostly on deepfuse's own synthetic data, written by the same
people, so a shared misreading of a format would pass everywhere. Every file here is written by
hand, as a literal, from the format descriptions (DESIGN.md "Data" for TotalCapture, the project's
Human3.6M layout notes for Human3.6M: folder layout, header lines, column order, units,
quaternion order, frame numbering, per-subject file names, .cdf / .mat layouts), never with the
generator; expected values are worked out by hand or with plain numpy.

TotalCapture (DESIGN.md, "Real TotalCapture"): Vicon world +y up, joint positions in inches,
camera translations in metres, ``x_cam = R p + t``; canonical = ``(x, -z, y)`` scaled to mm.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from deepfuse import skeleton
from deepfuse.data import h36m
from deepfuse.data import totalcapture as tc
from deepfuse.data.mattes import MatMattes, find_matte_source
from deepfuse.errors import ArgumentError, DeepfuseError, FormatError
from deepfuse.geometry import Camera
from reference import h36m_calibration_dir, hamilton, project

#: Vicon (x, y, z) -> canonical (x, -z, y), written out (DESIGN.md, "Units and world frame").
M = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def qmat(q) -> np.ndarray:
    """(..., 4) w-first unit quaternions -> (..., 3, 3) rotation matrices (the textbook formula)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def unit(*v: float) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


def write(path: Path, text: str, newline: str = "\n") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        f.write(text.replace("\n", newline))
    return path


# =================================================================================================
# TotalCapture
# =================================================================================================
# calibration.cal: "line 1 <num_cameras> <distortion_order>; per camera: image bounds min_row max_row
# min_col max_col, fx fy cx cy, the distortion coefficients (one radial value, negligible), 3 lines of
# R (row-major), 1 line t in metres, with x_cam = R p + t". Tabs, CRLF and %g-style numbers on purpose.
CAL = """2\t1
0\t1079\t0\t1919
1.0805e+03\t1079.5\t959.5\t539.5
-1.5e-08
0\t-1\t0
0\t0\t-1
1\t0\t0
0.25\t1.5e-01\t4.2
0 539 0 959
600 610 479.5 269.5
0
1 0 0
0 1 0
0 0 1
-0.5 -1 3
"""
R1 = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T1 = np.array([0.25, 0.15, 4.2])


def test_calibration_layout_units_and_rotation_convention(tmp_path):
    path = write(tmp_path / "calibration.cal", CAL, "\r\n")
    c1, c2 = tc.read_calibration(path, distortion="ignore")
    # bounds are rows then columns: (W, H) = (max_col - min_col + 1, max_row - min_row + 1)
    assert c1.image_size == (1920, 1080) and c2.image_size == (960, 540)
    np.testing.assert_array_equal(c1.K, [[1080.5, 0, 959.5], [0, 1079.5, 539.5], [0, 0, 1]])
    np.testing.assert_array_equal(c2.K, [[600, 0, 479.5], [0, 610, 269.5], [0, 0, 1]])
    # x_cam = R p + t with p in Vicon metres: the Vicon point (0.3, 1.2, -0.5) m, by hand:
    # R p = (-1.2, 0.5, 0.3); + t = (-0.95, 0.65, 4.5) -> u = fx * -0.95 / 4.5 + cx, v = fy * 0.65 / 4.5 + cy
    u, v = 1080.5 * -0.95 / 4.5 + 959.5, 1079.5 * 0.65 / 4.5 + 539.5
    p_canon_mm = 1000.0 * np.array([0.3, 0.5, 1.2])  # (x, -z, y) of the Vicon point, in mm
    np.testing.assert_allclose(c1.project(p_canon_mm[None])[0], [u, v], rtol=0, atol=1e-9)
    # world -> camera (not camera -> world): the centre is -R^T t, in canonical mm
    np.testing.assert_allclose(c1.center, 1000.0 * M @ (-R1.T @ T1), atol=1e-9)
    np.testing.assert_allclose(c1.t, 1000.0 * T1)  # metres -> mm
    np.testing.assert_allclose(c2.center, 1000.0 * M @ np.array([0.5, 1.0, -3.0]), atol=1e-9)
    # the one radial coefficient is the first of the opencv model when applied (absent: no model)
    a1, a2 = tc.read_calibration(path)
    assert a1.dist_model == "opencv" and a1.dist[0] == -1.5e-08 and not any(a1.dist[1:])
    assert a2.dist_model == "none"


# .sensors: "header <num_sensors> <num_frames>; per frame a line with the 1-based frame number, then
# one line per sensor Name qw qx qy qz ax ay az (tab separated ...). Real files write numbers in %g
# style (up to 6 significant digits, exponents such as -9.55448e-05 occur)."
def q_imu_of(k: int) -> np.ndarray:
    """Sensor k's w-first orientation: no two components alike, so any reordering shows."""
    return unit(0.9, 0.2 + 0.01 * k, -0.3, 0.1)


def q_ref_of(k: int) -> np.ndarray:
    return unit(0.8, 0.1, 0.2 + 0.02 * k, 0.3)


def q_bone_of(k: int) -> np.ndarray:
    return unit(0.7, -0.3, 0.1, 0.2 - 0.03 * k)


def sensor_line(name: str, q: np.ndarray, acc, extra=()) -> str:
    return "\t".join([name, *(f"{v:g}" for v in q), *(f"{v:g}" for v in acc), *(f"{v:g}" for v in extra)])


def sensors_text(frames: int, order: list[int], aux: bool = False) -> str:
    lines = [f"13\t{frames}"]
    for f in range(frames):
        lines.append(str(f + 1))  # 1-based
        for k in order:
            extra = (0.01 * k, -2.5e-05, 0.3, 0.4, -0.5, 0.6 + k) if aux else ()
            lines.append(sensor_line(skeleton.IMU_NAMES[k], q_imu_of(k), (-9.55448e-05, 0.5 * k + f, 9.81), extra))
    return "\n".join(lines) + "\n"


def calib_text(qfun, sep: str) -> str:
    # "first line 13, then Name x y z w per sensor (x-y-z-w, unlike .sensors)"
    rows = ["13"]
    for k, name in enumerate(skeleton.IMU_NAMES):
        w, x, y, z = qfun(k)
        rows.append(sep.join([name, *(f"{v:.9f}" for v in (x, y, z, w))]))
    return "\n".join(rows) + "\n"


def joint_pos_in(f: int, j: int) -> tuple[float, float, float]:
    """Vicon inches of joint j in frame f (y up)."""
    return (j + 0.25, 40.0 + f, -j / 2)


def joint_ori_in(f: int, j: int) -> np.ndarray:
    """w-first joint-local -> Vicon world: about Vicon +y (up) by 5 deg x (j + 1) + 1 deg x f, tilted."""
    a = math.radians(5 * (j + 1) + f)
    return unit(math.cos(a / 2), 0.05, math.sin(a / 2), -0.02)


def gt_text(frames: int, ori: bool) -> str:
    rows = ["\t".join(skeleton.TC_JOINTS) + "\t"]  # header of the 21 names, trailing tab
    for f in range(frames):
        fields = []
        for j in range(21):
            if ori:
                w, x, y, z = joint_ori_in(f, j)
                fields.append(" ".join(f"{v:.8f}" for v in (x, y, z, w)))  # x y z w
            else:
                fields.append(" ".join(f"{v:g}" for v in joint_pos_in(f, j)))
        rows.append("\t".join(fields) + "\t")
    return "\n".join(rows) + "\n"


@pytest.fixture()
def tc_root(tmp_path: Path) -> Path:
    """A one-sequence TotalCapture tree in the official layout: imu/s1 (IMU 2 frames), the
    AuxFields file in gyro_mag/s1/{Seq}_Xsens_AuxFields.sensors, vicon/S1/acting1 (3 frames)."""
    root = tmp_path / "tc"
    write(root / "calibration.cal", CAL)
    order = list(range(13))[::-1]  # sensors in another order than deepfuse's
    write(root / "imu/s1/s1_acting1_Xsens.sensors", sensors_text(2, order), "\r\n")
    write(root / "gyro_mag/s1/Acting1_Xsens_AuxFields.sensors", sensors_text(2, order, aux=True))
    write(root / "imu/s1/s1_acting1_calib_imu_ref.txt", calib_text(q_ref_of, "\t"))
    write(root / "imu/s1/s1_acting1_calib_imu_bone.txt", calib_text(q_bone_of, " "))
    write(root / "vicon/S1/acting1/gt_skel_gbl_pos.txt", gt_text(3, ori=False))
    write(root / "vicon/S1/acting1/gt_skel_gbl_ori.txt", gt_text(3, ori=True))
    return root


def test_sensors_wxyz_one_based_g_style(tc_root):
    imu = tc.read_sensors(tc_root / "imu/s1/s1_acting1_Xsens.sensors")
    assert imu.q_imu.shape == (2, 13, 4) and imu.gyro is None
    for k in range(13):  # back in deepfuse.skeleton.IMU_NAMES order, w first
        np.testing.assert_allclose(imu.q_imu[1, k], q_imu_of(k), atol=2e-6)
        np.testing.assert_array_equal(imu.acc[1, k], [-9.55448e-05, 0.5 * k + 1, 9.81])
    aux = tc.read_sensors(tc_root / "gyro_mag/s1/Acting1_Xsens_AuxFields.sensors")
    np.testing.assert_array_equal(aux.gyro[0, 3], [0.03, -2.5e-05, 0.3])  # after the acceleration
    np.testing.assert_array_equal(aux.mag[0, 3], [0.4, -0.5, 3.6])


def test_sensors_frame_numbers_are_one_based(tmp_path):
    text = sensors_text(1, list(range(13))).replace("\n1\n", "\n0\n", 1)
    with pytest.raises(FormatError, match=r"expected frame number 1, got 0") as err:
        tc.read_sensors(write(tmp_path / "zero_based.sensors", text))
    assert "zero_based.sensors:2:" in str(err.value)  # the file and the 1-based line


def test_imu_calibration_files_are_xyzw(tc_root):
    ref = tc.read_imu_calibration(tc_root / "imu/s1/s1_acting1_calib_imu_ref.txt")
    bone = tc.read_imu_calibration(tc_root / "imu/s1/s1_acting1_calib_imu_bone.txt")
    for k in range(13):
        np.testing.assert_allclose(ref[k], q_ref_of(k), atol=1e-9)  # returned w-first
        np.testing.assert_allclose(bone[k], q_bone_of(k), atol=1e-9)


def test_official_layout_inches_y_up_and_start_alignment(tc_root):
    seq = tc.TotalCapture(tc_root).open("S1", "Acting1")
    # IMU 2 frames, Vicon 3: aligned at the start, truncated to the shortest, reported
    assert seq.num_frames == 2 and seq.frame_counts == {"imu": 2, "gt_pos": 3, "gt_ori": 3}
    assert any("truncated to 2" in m for m in seq.mismatches)
    # positions: inches, Vicon +y up -> canonical mm (x, -z, y) * 25.4; frame 0 is the first data line
    want = np.array([[joint_pos_in(f, j) for j in range(21)] for f in range(2)]) @ M.T * 25.4
    np.testing.assert_allclose(seq.joints, want, rtol=0, atol=1e-9)
    assert seq.joints[0, 0, 2] == pytest.approx(40.0 * 25.4)  # Vicon y (up) is canonical z
    # orientations: x y z w joint-local -> Vicon world; canonical R = M R_vicon
    R_v = qmat([[joint_ori_in(f, j) for j in range(21)] for f in range(2)])
    np.testing.assert_allclose(qmat(seq.joint_quats), M @ R_v, atol=1e-7)
    # bone orientations: q_M ⊗ q_ref ⊗ q_imu ⊗ conj(q_bone_calib), as matrices
    for k in range(13):
        R_bone = M @ qmat(q_ref_of(k)) @ qmat(q_imu_of(k)) @ qmat(q_bone_of(k)).T
        np.testing.assert_allclose(qmat(seq.bone_quats[1, k]), R_bone, atol=1e-5)
    assert tc.TotalCapture(tc_root).sequences() == [(1, "acting1")]


def test_aux_fields_from_the_official_gyro_mag_folder(tc_root):
    """DESIGN.md: the official archive keeps the AuxFields variant "under gyro_mag/s{N}/", named
    {Seq}_Xsens_AuxFields.sensors; the plain file wins unless prefer_aux."""
    plain = tc.TotalCapture(tc_root).open(1, "acting1")
    assert plain.paths["sensors"].name == "s1_acting1_Xsens.sensors" and plain.imu_raw.gyro is None
    aux = tc.TotalCapture(tc_root, prefer_aux=True).open(1, "acting1")
    assert aux.paths["sensors"] == tc_root / "gyro_mag/s1/Acting1_Xsens_AuxFields.sensors"
    np.testing.assert_array_equal(aux.imu_raw.gyro[1, 12], [0.12, -2.5e-05, 0.3])
    (tc_root / "imu/s1/s1_acting1_Xsens.sensors").unlink()  # only the official AuxFields file left
    only = tc.TotalCapture(tc_root).open(1, "acting1")
    assert only.paths["sensors"].parent == tc_root / "gyro_mag/s1" and only.num_frames == 2


def test_matte_video_names_in_either_case(tmp_path):
    # "mattes/S{N}/{seq}/TC_S{N}_{seq}_cam{K}.mp4 ... Folder and file case varies between copies"
    d = tmp_path / "mattes/s1/Acting1"
    d.mkdir(parents=True)
    (d / "TC_S1_Acting1_cam3.mp4").write_bytes(b"")
    (d / "tc_s1_acting1_cam4.MP4").write_bytes(b"")
    assert find_matte_source(d, 1, "acting1", 3) == d / "TC_S1_Acting1_cam3.mp4"
    assert find_matte_source(d, 1, "acting1", 4) == d / "tc_s1_acting1_cam4.MP4"
    assert find_matte_source(d, 1, "acting1", 5) is None


# --- the synthetic writers, against the same descriptions ----------------------------------------
def test_synth_sensors_are_written_in_g_style(tmp_path):
    """The real .sensors files are %g style (up to 6 significant digits, exponents for small
    values); the generator used fixed %.6f, which never shows a reader an exponent."""
    from deepfuse.synth.writers import write_sensors

    q = np.tile(unit(0.9, 0.2, -0.3, 0.1), (1, 13, 1))
    acc = np.tile([-9.55448e-05, 9.812345678, -0.0], (1, 13, 1))
    gyro = np.tile([1.25e-07, 0.5, -3.0], (1, 13, 1))
    path = tmp_path / "s1_x_Xsens_AuxFields.sensors"
    write_sensors(path, q, acc, gyro)
    lines = path.read_text().split("\n")
    assert lines[:2] == ["13\t1", "1"]  # header, then the 1-based frame number
    head = lines[2].split("\t")
    assert head[0] == "Head" and len(head) == 14
    assert head[1:5] == [f"{v:g}" for v in q[0, 0]]
    assert head[5:8] == ["-9.55448e-05", "9.81235", "0"]  # 6 significant digits, exponent, no "-0"
    assert head[8:14] == ["1.25e-07", "0.5", "-3", "0", "0", "0"]
    imu = tc.read_sensors(path)
    np.testing.assert_allclose(imu.acc[0, 0], [-9.55448e-05, 9.81235, 0.0], rtol=0, atol=1e-12)


def test_synth_gt_orientations_x_y_z_w_with_w_non_negative(tmp_path):
    """gt_skel_gbl_ori.txt is x y z w; the writer meant to keep w >= 0 but flipped on z (index 3
    of its w-first array), so quaternions with w > 0 > z were written with w < 0."""
    from deepfuse.synth.writers import write_gt_orientations

    q_c2v = np.array([math.sqrt(0.5), -math.sqrt(0.5), 0.0, 0.0])  # canonical -> Vicon: -90 deg about x
    wanted_v = np.array([unit(0.8, 0.0, 0.0, -0.6), unit(-0.6, 0.1, 0.0, 0.7)])  # w > 0 > z; w < 0 < z
    conj = q_c2v * [1, -1, -1, -1]
    q_canon = hamilton(conj, wanted_v)  # joint-local -> canonical giving those Vicon quaternions
    joint_quats = np.tile(q_canon[None, :1], (1, 21, 1))
    joint_quats[0, 5] = q_canon[1]
    write_gt_orientations(tmp_path / "gt_skel_gbl_ori.txt", joint_quats)
    rows = (tmp_path / "gt_skel_gbl_ori.txt").read_text().split("\n")
    assert rows[0] == "\t".join(skeleton.TC_JOINTS) + "\t"
    fields = [[float(v) for v in fld.split(" ")] for fld in rows[1].rstrip("\t").split("\t")]
    xyzw = np.array(fields)
    assert xyzw.shape == (21, 4) and np.all(xyzw[:, 3] >= 0)
    np.testing.assert_allclose(xyzw[0], [0.0, 0.0, -0.6, 0.8], atol=1e-8)
    np.testing.assert_allclose(xyzw[5], -unit(-0.6, 0.1, 0.0, 0.7)[[1, 2, 3, 0]], atol=1e-8)
    # and the file still means the rotation given: R_vicon = M^T R_canon
    np.testing.assert_allclose(qmat(xyzw[:, [3, 0, 1, 2]]), M.T @ qmat(joint_quats[0]), atol=1e-7)


def test_synth_calibration_layout(tmp_path):
    from deepfuse.synth.writers import write_calibration

    R = qmat(unit(0.9, 0.1, -0.3, 0.2))
    cam = Camera(np.array([[500.0, 0, 239.5], [0, 505.0, 134.5], [0, 0, 1]]), R, np.array([120.0, -80.0, 4000.0]),
                 image_size=(480, 270), name="c")  # fmt: skip
    write_calibration(tmp_path / "calibration.cal", [cam])
    rows = [ln.split() for ln in (tmp_path / "calibration.cal").read_text().splitlines()]
    assert rows[0] == ["1", "1"] and rows[1] == ["0", "269", "0", "479"]  # min_row max_row min_col max_col
    assert [float(v) for v in rows[2]] == [500.0, 505.0, 239.5, 134.5] and len(rows[3]) == 1
    R_file = np.array([[float(v) for v in r] for r in rows[4:7]])
    t_file = np.array([float(v) for v in rows[7]])
    np.testing.assert_allclose(t_file, [0.12, -0.08, 4.0])  # metres
    p_c = np.array([300.0, -200.0, 1500.0])  # canonical mm = Vicon (0.3, 1.5, 0.2) m
    np.testing.assert_allclose(R_file @ np.array([0.3, 1.5, 0.2]) + t_file, (R @ p_c + cam.t) / 1000, atol=1e-9)


# =================================================================================================
# Human3.6M
# =================================================================================================
CAMS = ("54138969", "55011271", "58860488", "60457274")

#: metadata.xml <mapping>, as the layout notes give it: action (id) | S1 | S5 | S6 | S7 | S8 | S9 | S11,
#: each cell "sub-action 1 / sub-action 2" file prefixes.
MAPPING = """
Directions | Directions 1 / Directions | Directions 1 / Directions 2 | Directions 1 / Directions | Directions 1 / Directions | Directions 1 / Directions | Directions 1 / Directions | Directions 1 / Directions
Discussion | Discussion 1 / Discussion | Discussion 2 / Discussion 3 | Discussion 1 / Discussion | Discussion 1 / Discussion | Discussion 1 / Discussion | Discussion 1 / Discussion 2 | Discussion 1 / Discussion 2
Eating | Eating 2 / Eating | Eating 1 / Eating | Eating 1 / Eating 2 | Eating 1 / Eating | Eating 1 / Eating | Eating 1 / Eating | Eating 1 / Eating
Greeting | Greeting 1 / Greeting | Greeting 1 / Greeting 2 | Greeting 1 / Greeting | Greeting 1 / Greeting | Greeting 1 / Greeting | Greeting 1 / Greeting | Greeting 2 / Greeting
Phoning | Phoning 1 / Phoning | Phoning 1 / Phoning | Phoning 1 / Phoning | Phoning 2 / Phoning | Phoning 1 / Phoning | Phoning 1 / Phoning | Phoning 3 / Phoning 2
Posing | Posing 1 / Posing | Posing 1 / Posing | Posing 2 / Posing | Posing 1 / Posing | Posing 1 / Posing | Posing 1 / Posing | Posing 1 / Posing
Purchases | Purchases 1 / Purchases | Purchases 1 / Purchases | Purchases 1 / Purchases | Purchases 1 / Purchases | Purchases 1 / Purchases | Purchases 1 / Purchases | Purchases 1 / Purchases
Sitting | Sitting 1 / Sitting 2 | Sitting 1 / Sitting | Sitting 1 / Sitting 2 | Sitting 1 / Sitting | Sitting 1 / Sitting | Sitting 1 / Sitting | Sitting 1 / Sitting
SittingDown | SittingDown 2 / SittingDown | SittingDown / SittingDown 1 | SittingDown 1 / SittingDown | SittingDown / SittingDown 1 | SittingDown / SittingDown 1 | SittingDown / SittingDown 1 | SittingDown / SittingDown 1
Smoking | Smoking 1 / Smoking | Smoking 1 / Smoking | Smoking 1 / Smoking | Smoking 1 / Smoking | Smoking 1 / Smoking | Smoking 1 / Smoking | Smoking 2 / Smoking
TakingPhoto | TakingPhoto 1 / TakingPhoto | Photo / Photo 2 | Photo / Photo 1 | Photo / Photo 1 | Photo 1 / Photo | Photo 1 / Photo | Photo 1 / Photo
Waiting | Waiting 1 / Waiting | Waiting 1 / Waiting 2 | Waiting 3 / Waiting | Waiting 1 / Waiting 2 | Waiting 1 / Waiting | Waiting 1 / Waiting | Waiting 1 / Waiting
Walking | Walking 1 / Walking | Walking 1 / Walking | Walking 1 / Walking | Walking 1 / Walking 2 | Walking 1 / Walking | Walking 1 / Walking | Walking 1 / Walking
WalkingDog | WalkingDog 1 / WalkingDog | WalkDog 1 / WalkDog | WalkDog 1 / WalkDog | WalkDog 1 / WalkDog | WalkDog 1 / WalkDog | WalkDog 1 / WalkDog | WalkDog 1 / WalkDog
WalkTogether | WalkTogether 1 / WalkTogether | WalkTogether 1 / WalkTogether | WalkTogether 1 / WalkTogether | WalkTogether 1 / WalkTogether | WalkTogether 1 / WalkTogether 2 | WalkTogether 1 / WalkTogether | WalkTogether 1 / WalkTogether
"""
SUBJECTS = (1, 5, 6, 7, 8, 9, 11)


def mapping() -> dict[tuple[int, str, int], str]:
    """(subject, canonical action, sub-action 1 or 2) -> file prefix."""
    out = {}
    for row in MAPPING.strip().splitlines():
        action, *cells = (c.strip() for c in row.split("|"))
        for s, cell in zip(SUBJECTS, cells, strict=True):
            a, b = (x.strip() for x in cell.split("/"))
            out[(s, action, 1)], out[(s, action, 2)] = a, b
    return out


def test_per_subject_file_names_actions_and_known_defects():
    table = mapping()
    assert len(table) == 7 * 15 * 2 and set(a for _, a, _ in table) == set(skeleton.H36M_ACTIONS)
    for (_s, action, _sub), name in table.items():  # "Photo" / "TakingPhoto", "WalkDog" / "WalkingDog"
        assert skeleton.action_of(name, "h36m") == action, name
    # the synthetic archive uses the same names (deepfuse.synth.h36m.SEQUENCE_NAMES)
    from deepfuse.synth.h36m import SEQUENCE_NAMES

    for s in SUBJECTS:
        assert SEQUENCE_NAMES[s] == tuple((table[(s, a, 1)], table[(s, a, 2)]) for a in skeleton.H36M_ACTIONS)
    # damaged ground truth "S9 Greeting-2, SittingDown-2, Waiting-1" and "S11 Directions-2 lacks
    # camera 54138969", named by metadata.xml's sub-action: the files they are
    assert h36m.DAMAGED_SEQUENCES == {
        9: {
            table[(9, "Greeting", 2)]: "Greeting-2",
            table[(9, "SittingDown", 2)]: "SittingDown-2",
            table[(9, "Waiting", 1)]: "Waiting-1",
        }
    }
    assert h36m.KNOWN_MISSING_CAMERAS == {(11, table[(11, "Directions", 2)]): ("54138969",)}
    assert h36m.CAMERA_IDS == CAMS
    assert h36m.IMAGE_SIZES == {
        CAMS[0]: (1000, 1002),
        CAMS[1]: (1000, 1000),
        CAMS[2]: (1000, 1000),
        CAMS[3]: (1000, 1002),
    }


def write_masks_v73(path: Path, masks: list[np.ndarray]) -> None:
    """MATLAB v7.3 as described: HDF5, "Masks" an array of object references, one per frame, each
    array the transpose of the (H, W) 0/1 mask (column-major MATLAB data)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w", userblock_size=512) as f:
        refs = []
        for i, m in enumerate(masks):
            ds = f.create_dataset(f"#refs#/{i}", data=np.ascontiguousarray(m.T.astype(np.uint8)), compression="gzip")
            ds.attrs["MATLAB_class"] = np.bytes_("logical")
            refs.append(ds.ref)
        cell = f.create_dataset("Masks", shape=(len(refs), 1), dtype=h5py.ref_dtype)
        for i, r in enumerate(refs):
            cell[i, 0] = r
        cell.attrs["MATLAB_class"] = np.bytes_("cell")
    with open(path, "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file".ljust(116, b" ") + b"\0" * 8 + b"\x00\x02IM")


def pose_value(f: int, j: int, c: int) -> float:
    return 1000.0 * f + 10.0 * j + c


def write_pose_cdf(path: Path, frames: int) -> None:
    """D3_Positions: CDF variable "Pose" of shape (1, N, 96) = 32 joints x xyz, world mm."""
    from cdflib.cdfwrite import CDF

    path.parent.mkdir(parents=True, exist_ok=True)
    data = np.array([[[pose_value(f, j, c) for j in range(32) for c in range(3)] for f in range(frames)]])
    assert data.shape == (1, frames, 96)
    w = CDF(str(path), cdf_spec={"Majority": "Row_major"}, delete=True)
    w.write_var({"Variable": "Pose", "Data_Type": CDF.CDF_FLOAT, "Num_Elements": 1, "Rec_Vary": True,
                 "Dim_Sizes": [frames, 96]}, var_data=data.astype(np.float32))  # fmt: skip
    w.close()


#: A few trials of each naming quirk: S1's "TakingPhoto"/"WalkingDog", S5's "Photo 2"/"Discussion 3",
#: S9's damaged three, S11's "Directions" without camera 54138969 and "Phoning 3".
TRIALS = {
    1: ("TakingPhoto 1", "WalkingDog"),
    5: ("Photo 2", "Discussion 3"),
    9: ("Greeting", "SittingDown 1", "Waiting 1", "Photo 1"),
    11: ("Directions", "Phoning 3", "WalkDog 1"),
}


@pytest.fixture(scope="module")
def h36m_tree(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("h36m")
    for s, names in TRIALS.items():
        for name in names:
            write_pose_cdf(root / f"S{s}/MyPoseFeatures/D3_Positions/{name}.cdf", 3)
            for ci, cam in enumerate(CAMS):
                if (s, name, cam) == (11, "Directions", "54138969"):
                    continue
                masks = [np.zeros((3, 4), bool) for _ in range(3)]
                for f, m in enumerate(masks):
                    m[f % 3, ci] = True  # row f, column = camera index: the transpose shows
                write_masks_v73(root / f"S{s}/MySegmentsMat/ground_truth_bs/{name}.{cam}.mat", masks)
    return root


def test_layout_naming_quirks_and_lookups(h36m_tree):
    ds = h36m.H36M(h36m_tree, check_shapes=False)
    found = {(q.subject, q.name): q for q in ds.sequences}
    assert set(found) == {(s, n) for s, names in TRIALS.items() for n in names}
    assert found[(1, "TakingPhoto 1")].action == found[(5, "Photo 2")].action == "TakingPhoto"
    assert found[(1, "WalkingDog")].action == found[(11, "WalkDog 1")].action == "WalkingDog"
    assert {k for k, q in found.items() if q.damaged} == {(9, "Greeting"), (9, "SittingDown 1"), (9, "Waiting 1")}
    # literature (metadata.xml) names and the other spelling of the action resolve to the files
    assert ds.sequence("S9", "Greeting-2").name == "Greeting"
    assert ds.sequence(9, "SittingDown-2").name == "SittingDown 1"
    assert ds.sequence(11, "Directions-2").name == "Directions"
    assert ds.sequence(5, "TakingPhoto 2").name == "Photo 2"
    assert ds.sequence(11, "WalkingDog 1").name == "WalkDog 1"
    # S11 Directions: camera 54138969 absent, masked (channels in camera-id order)
    rec = ds.record(11, "Directions", 2)
    assert [c.name for c in rec.cameras] == list(CAMS)
    np.testing.assert_array_equal(rec.camera_mask, [False, True, True, True])
    assert not rec.mattes[0].any()
    for ci in range(1, 4):  # row 2 (frame 2 % 3), column ci: transposed back to (H, W)
        assert rec.mattes[ci].shape == (3, 4) and np.argwhere(rec.mattes[ci] == 255).tolist() == [[2, ci]]
    # protocol 2 test (S9, S11), every 64th frame from 0; the damaged trials only on request
    test = ds.frames(2, "test")
    assert test == [(9, n, 0) for n in sorted(TRIALS[9])] + [(11, n, 0) for n in sorted(TRIALS[11])]
    kept = ds.frames(2, "test", exclude_damaged=True)
    assert [(s, n) for s, n, _ in kept] == [(9, "Photo 1"), (11, "Directions"), (11, "Phoning 3"), (11, "WalkDog 1")]
    assert h36m.PROTOCOLS[1].train == (1, 5, 6, 7, 8, 9) and h36m.PROTOCOLS[1].test == (11,)
    assert h36m.PROTOCOLS[1].metric == "pa_mpjpe" and h36m.PROTOCOLS[2].metric == "mpjpe"
    assert h36m.PROTOCOLS[2].train == (1, 5, 6, 7, 8) and h36m.PROTOCOLS[2].test == (9, 11)
    assert (h36m.FPS, h36m.TRAIN_STRIDE, h36m.TEST_STRIDE) == (50, 5, 64)


def test_pose_cdf_columns_are_joint_major_xyz(h36m_tree):
    raw = h36m.load_poses(h36m_tree / "S1/MyPoseFeatures/D3_Positions/TakingPhoto 1.cdf")
    assert raw.shape == (3, 32, 3)
    want = np.array([[[pose_value(f, j, c) for c in range(3)] for j in range(32)] for f in range(3)])
    np.testing.assert_array_equal(raw, want)
    rec = h36m.H36M(h36m_tree, check_shapes=False, subjects=[1]).record(1, "TakingPhoto 1", 1)
    sub17 = [0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27]  # the layout notes' 17 joints
    np.testing.assert_array_equal(rec.joints_raw, want[1])
    np.testing.assert_array_equal(rec.joints, want[1, sub17])
    sub14 = [1, 2, 3, 6, 7, 8, 14, 15, 17, 18, 19, 25, 26, 27]
    np.testing.assert_array_equal(h36m.select_joints(raw, 14), want[:, sub14])


def test_mat_masks_at_the_real_image_sizes(tmp_path):
    """A 54138969 mask is 1002 rows x 1000 columns (W x H = 1000 x 1002); the file stores it
    transposed, HDF5 shape (1000, 1002)."""
    mask = np.zeros((1002, 1000), bool)
    mask[1001, 999] = mask[0, 3] = True
    p = tmp_path / "S1/MySegmentsMat/ground_truth_bs/Directions 1.54138969.mat"
    write_masks_v73(p, [mask])
    with h5py.File(p, "r") as f:
        assert f[f["Masks"][0, 0]].shape == (1000, 1002)
    w, h = h36m.IMAGE_SIZES["54138969"]
    m = MatMattes(p, expected_shape=(h, w))
    assert m.size == (1000, 1002) and np.argwhere(m[0] == 255).tolist() == [[0, 3], [1001, 999]]
    square = np.zeros((1002, 1000), bool)  # a 55011271 file of the other camera's size is refused
    q = tmp_path / "wrong.55011271.mat"
    write_masks_v73(q, [square])
    with pytest.raises(FormatError, match=r"1002x1000 \(HxW\).*expected 1000x1000"):
        MatMattes(q, expected_shape=(1000, 1000))[0]


CAL_DIR = h36m_calibration_dir()


@pytest.mark.skipif(not (CAL_DIR / "cameras.h5").is_file(), reason="real Human3.6M calibration not found")
def test_real_calibration_encodings_as_described():
    """camera-parameters.json: K, distortion [k1, k2, p1, p2, k3], R world -> camera, t = -R C (mm);
    cameras.h5: R stored transposed, T the centre (mm), k = (k1, k2, k3), p = (p1, p2), Name the id;
    the reader: dist = (k1, k2, k3, p1, p2), x_cam = R X + t."""
    doc = json.loads((CAL_DIR / "camera-parameters.json").read_text())
    cams = h36m.load_cameras(CAL_DIR / "camera-parameters.json")
    with h5py.File(CAL_DIR / "cameras.h5", "r") as f:
        for s in SUBJECTS:
            for i, cam in enumerate(CAMS, start=1):
                g = f[f"subject{s}/camera{i}"]
                assert "".join(chr(int(v)) for v in g["Name"][()].ravel()) == cam  # camera{1..4} = the ids in order
                R_h5, T = g["R"][()], g["T"][()].ravel()
                k, p = g["k"][()].ravel(), g["p"][()].ravel()
                e = doc["extrinsics"][f"S{s}"][cam]
                R_js, t_js = np.array(e["R"]), np.array(e["t"]).ravel()
                np.testing.assert_allclose(R_js, R_h5.T, rtol=0, atol=1e-15)
                np.testing.assert_allclose(t_js, -R_js @ T, rtol=0, atol=1e-8)
                np.testing.assert_array_equal(doc["intrinsics"][cam]["distortion"], [k[0], k[1], p[0], p[1], k[2]])
                c = cams[s][cam]
                np.testing.assert_array_equal(c.dist, [k[0], k[1], k[2], p[0], p[1]])
                np.testing.assert_allclose(c.center, T, atol=1e-8)
                X = np.array([[0.0, 0.0, 1000.0], [400.0, -300.0, 1600.0]])
                u, v = project(c.K, R_h5.T, -R_h5.T @ T, c.dist, "h36m", X)
                np.testing.assert_allclose(c.project(X), np.stack([u, v], -1), rtol=0, atol=1e-6)


def test_errors_are_library_errors(tmp_path):
    bad = write(tmp_path / "calibration.cal", CAL.replace("0\t1079\t0\t1919", "0\t1079\t0"))
    with pytest.raises(FormatError) as err:
        tc.read_calibration(bad)
    assert isinstance(err.value, DeepfuseError) and isinstance(err.value, ValueError)
    assert "calibration.cal:2: camera 1 image bounds" in str(err.value)


# --- calibration.cal carries no distortion: the writer refuses distorted cameras ------------------


def test_write_calibration_refuses_distorted_cameras_with_an_argument_error(tmp_path):
    from deepfuse.geometry import Camera
    from deepfuse.synth.writers import write_calibration

    k = np.array([[500.0, 0.0, 32.0], [0.0, 500.0, 24.0], [0.0, 0.0, 1.0]])
    cam = Camera(k, np.eye(3), [0.0, 0.0, 3000.0], dist=(0.1,), dist_model="opencv", image_size=(64, 48), name="c1")
    with pytest.raises(ArgumentError, match=r"^write_calibration: camera c1 must be distortion- and skew-free$"):
        write_calibration(tmp_path / "calibration.cal", [cam])
    assert not (tmp_path / "calibration.cal").exists()
