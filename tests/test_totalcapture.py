"""TotalCapture-format reader: hand-written miniature files (tests/fixtures/tc_mini) and tiny videos.

Expected values are computed by hand from the fixture files: Vicon (x, y, z) inches map to
canonical (x, -z, y) * 25.4 mm; quaternions are left-multiplied by q_M = (c, c, 0, 0), c = sqrt(1/2).
"""

from __future__ import annotations

import math
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest

from deepfuse import imu as dimu
from deepfuse.data import totalcapture as tc
from deepfuse.data.mattes import ImageFolderMattes, VideoMattes, count_video_frames, find_matte_source, open_mattes
from deepfuse.errors import FormatError, QuaternionError
from deepfuse.sample import Sample

FIXTURE = Path(__file__).parent / "fixtures" / "tc_mini"
C = math.sqrt(0.5)
IMU = {n: i for i, n in enumerate(tc.skeleton.IMU_NAMES)}
J = tc.skeleton.TC_INDEX


@pytest.fixture()
def tree(tc_mini: Path) -> Path:
    """A writable copy of the miniature tree."""
    return tc_mini  # conftest: a writable copy of tests/fixtures/tc_mini


def make_video(path: Path, frames: list[np.ndarray], rate: int = 60, gop: int = 4) -> None:
    """Write gray uint8 (H, W) frames as an H.264 (or MPEG-4) video with PyAV."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape
    with av.open(str(path), "w") as out:
        try:
            st = out.add_stream("libx264", rate=rate)
            st.options = {"crf": "10", "g": str(gop), "bf": "0"}
        except Exception:  # pragma: no cover - fall back where libx264 is missing
            st = out.add_stream("mpeg4", rate=rate)
        st.width, st.height, st.pix_fmt = w, h, "yuv420p"
        for f in frames:
            vf = __import__("av").VideoFrame.from_ndarray(np.repeat(f[:, :, None], 3, axis=2), format="rgb24")
            for pkt in st.encode(vf):
                out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)


def bar_frames(n: int, h: int = 48, w: int = 64) -> list[np.ndarray]:
    """Frame i: white vertical bar at columns [2i, 2i + 8)."""
    out = []
    for i in range(n):
        a = np.zeros((h, w), np.uint8)
        a[:, 2 * i : 2 * i + 8] = 255
        out.append(a)
    return out


def bar_index(frame: np.ndarray) -> int:
    """Recover i from a decoded bar frame (first foreground column / 2)."""
    cols = np.flatnonzero((frame >= 128).mean(axis=0) > 0.5)
    return int(cols[0]) // 2


# --- calibration ------------------------------------------------------------------------
def test_calibration_cameras_canonical():
    cams = tc.read_calibration(FIXTURE / "calibration.cal")
    assert [c.name for c in cams] == ["cam1", "cam2"]
    c1, c2 = cams
    assert c1.image_size == (64, 48) and c2.image_size == (1920, 1080)
    np.testing.assert_allclose(c1.K, [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    np.testing.assert_allclose(c2.K, [[1000, 0, 959.5], [0, 1010, 539.5], [0, 0, 1]])
    # cam1 file R equals M -> canonical R = M M^T = I; t metres -> mm
    np.testing.assert_allclose(c1.R, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(c1.t, [0, -1000, 5000])
    assert c1.dist_model == "none"
    # cam2 file R = I -> canonical R = M^T
    np.testing.assert_allclose(c2.R, [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=1e-12)
    np.testing.assert_allclose(c2.t, [500, 1500, 4000])
    assert c2.dist_model == "opencv"
    np.testing.assert_allclose(c2.dist, [0.001, 0, 0, 0, 0])
    # centre = -R^T t
    np.testing.assert_allclose(c2.center, [-500, 4000, -1500], atol=1e-9)
    assert tc.read_calibration(FIXTURE / "calibration.cal", distortion="ignore")[1].dist_model == "none"


def test_calibration_projection_matches_vicon_convention():
    """x_cam of a Vicon point (metres, +y up) equals the canonical camera's x_cam in mm."""
    cams = tc.read_calibration(FIXTURE / "calibration.cal")
    R_file = [np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float), np.eye(3)]
    t_file = [np.array([0, -1, 5.0]), np.array([0.5, 1.5, 4.0])]
    p_m = np.array([0.3, 1.2, -0.4])  # Vicon world, metres
    p_c = tc.vicon_to_canonical_points(p_m, scale=1000.0)
    np.testing.assert_allclose(p_c, [300, 400, 1200])
    for cam, R, t in zip(cams, R_file, t_file):
        np.testing.assert_allclose(cam.R @ p_c + cam.t, 1000 * (R @ p_m + t), atol=1e-9)


# --- ground truth -----------------------------------------------------------------------
def test_gt_positions_inches_to_canonical_mm():
    raw = tc.read_gt_positions(FIXTURE / "vicon/s1/Acting1/gt_skel_gbl_pos.txt")
    assert raw.shape == (3, 21, 3)
    np.testing.assert_allclose(raw[0, 0], [1, 2, 3])
    seq = tc.TotalCapture(FIXTURE).open(1, "acting1")
    j = seq.joints
    assert j.shape == (3, 21, 3) and j.dtype == np.float64
    np.testing.assert_allclose(j[0, J["Hips"]], [25.4, -76.2, 50.8])
    # LeftFoot (last column, before the trailing tab) of frame 2 is "20 0.5 -4"
    np.testing.assert_allclose(j[1, J["LeftFoot"]], [508.0, 101.6, 12.7])
    # Spine1 (index 2) is "2 40 0" every frame
    np.testing.assert_allclose(j[2, 2], [50.8, 0.0, 1016.0])


def test_gt_orientations_reordered_and_canonical():
    raw = tc.read_gt_orientations(FIXTURE / "vicon/s1/Acting1/gt_skel_gbl_ori.txt")
    assert raw.shape == (4, 21, 4)
    np.testing.assert_allclose(raw[0, J["Head"]], [0, 1, 0, 0])  # "1 0 0 0" is x y z w
    seq = tc.TotalCapture(FIXTURE).open(1, "acting1")
    q = seq.joint_quats
    assert q.shape == (3, 21, 4)
    np.testing.assert_allclose(q[0, J["Hips"]], [C, C, 0, 0], atol=1e-12)
    # q_M (x) (0, 1, 0, 0) = (-c, c, 0, 0) ~ (c, -c, 0, 0)
    np.testing.assert_allclose(q[2, J["Head"]], [C, -C, 0, 0], atol=1e-12)


def test_gt_header_with_joints_in_other_order(tree: Path):
    p = tree / "vicon/s1/Acting1/gt_skel_gbl_pos.txt"
    lines = p.read_text().splitlines()
    head = lines[0].rstrip("\t").split("\t")
    perm = list(range(21))[::-1]
    out = ["\t".join(head[k] for k in perm) + "\t"]
    for ln in lines[1:]:
        f = ln.rstrip("\t").split("\t")
        out.append("\t".join(f[k] for k in perm) + "\t")
    p.write_text("\n".join(out) + "\n")
    raw = tc.read_gt_positions(p)
    np.testing.assert_allclose(raw[0, 0], [1, 2, 3])
    np.testing.assert_allclose(raw[1, 20], [20, 0.5, -4])


# --- IMU ----------------------------------------------------------------------------------
def test_sensors_parsed_by_name():
    imu = tc.read_sensors(FIXTURE / "imu/S1/s1_Acting1_Xsens.sensors")
    assert imu.q_imu.shape == (3, 13, 4) and imu.acc.shape == (3, 13, 3)
    assert imu.gyro is None and imu.mag is None
    # frame 2 lists the sensors in reverse order
    np.testing.assert_allclose(imu.q_imu[1, IMU["Head"]], [0.5, 0.5, 0.5, 0.5])
    np.testing.assert_allclose(imu.acc[1, IMU["Head"]], [0.1, 0.2, 9.81])
    np.testing.assert_allclose(imu.q_imu[1, IMU["R_Foot"]], [1, 0, 0, 0])
    np.testing.assert_allclose(imu.acc[2, IMU["R_Foot"]], [-1.5, 2.5, 9.5])


def test_aux_fields_variant(tree: Path):
    src = tree / "imu/S1/s1_Acting1_Xsens.sensors"
    out = []
    for ln in src.read_text().splitlines():
        parts = ln.split("\t")
        out.append(ln + ("\t0.1\t0.2\t0.3\t40\t-3\t12" if len(parts) == 8 else ""))
    (tree / "imu/S1/s1_Acting1_Xsens_AuxFields.sensors").write_text("\n".join(out) + "\n")
    assert tc.TotalCapture(tree).open(1, "acting1").imu_raw.gyro is None  # plain file wins
    np.testing.assert_allclose(
        tc.TotalCapture(tree, prefer_aux=True).open(1, "acting1").imu_raw.gyro[0, 0], [0.1, 0.2, 0.3]
    )
    src.unlink()
    imu = tc.TotalCapture(tree).open(1, "Acting1").imu_raw
    np.testing.assert_allclose(imu.gyro[0, 0], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(imu.mag[2, 12], [40, -3, 12])
    np.testing.assert_allclose(imu.q_imu[1, IMU["Head"]], [0.5, 0.5, 0.5, 0.5])


def test_imu_calibration_xyzw_to_wxyz():
    ref = tc.read_imu_calibration(FIXTURE / "imu/S1/s1_Acting1_calib_imu_ref.txt")
    bone = tc.read_imu_calibration(FIXTURE / "imu/S1/s1_Acting1_calib_imu_bone.txt")
    assert ref.shape == (13, 4)
    np.testing.assert_allclose(ref[IMU["Pelvis"]], [C, 0, 0, C], atol=1e-7)
    np.testing.assert_allclose(ref[IMU["Head"]], [1, 0, 0, 0])
    np.testing.assert_allclose(bone[IMU["L_Foot"]], [0, 1, 0, 0])


def test_bone_quats_hand_computed():
    seq = tc.TotalCapture(FIXTURE).open(1, "acting1")
    b = seq.bone_quats
    assert b.shape == (3, 13, 4)
    # q_M (x) q_ref(Pelvis) = (c,c,0,0) (x) (c,0,0,c) = (.5, .5, -.5, .5)
    np.testing.assert_allclose(b[0, IMU["Pelvis"]], [0.5, 0.5, -0.5, 0.5], atol=1e-7)
    # q_M (x) conj(0,1,0,0) = (c,c,0,0) (x) (0,-1,0,0) = (c, -c, 0, 0)
    np.testing.assert_allclose(b[0, IMU["L_Foot"]], [C, -C, 0, 0], atol=1e-12)
    # frame 2 Head: q_M (x) (.5,.5,.5,.5) = (0, c, 0, c)
    np.testing.assert_allclose(b[1, IMU["Head"]], [0, C, 0, C], atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(b, axis=-1), 1.0)
    # matches the library's bone_orientation (the project's own module: a broken import must fail, not skip)
    imu = seq.imu_raw
    ref = tc.vicon_to_canonical_quats(dimu.bone_orientation(imu.q_imu, imu.q_ref, imu.q_bone_calib))
    np.testing.assert_allclose(ref, b, atol=1e-12)


# --- sequences, alignment, split ---------------------------------------------------------
def test_sequences_and_mismatches():
    ds = tc.TotalCapture(FIXTURE)
    assert ds.sequences() == [(1, "acting1"), (2, "walking2")]
    seq = ds.open(1, "ACTING1")
    assert seq.num_frames == 3 and len(seq) == 3
    assert seq.frame_counts == {"imu": 3, "gt_pos": 3, "gt_ori": 4}
    text = "\n".join(seq.mismatches)
    assert "gt_ori=4" in text and "truncated to 3" in text and "no mattes" in text
    assert ds.split("train") == [(1, "acting1")]
    assert ds.split("test") == [(2, "walking2")]
    assert ds.split("test_unseen") == []
    assert len(tc.split_sequences("train")) == 27 and len(tc.split_sequences("test")) == 15
    assert tc.joint_subset(16) == tc.skeleton.TC_EVAL16 and len(tc.joint_subset("21")) == 21


def test_missing_imu_file_names_expected_path():
    seq = tc.TotalCapture(FIXTURE).open(2, "walking2")
    with pytest.raises(FormatError) as ei:
        _ = seq.num_frames
    assert "s2_walking2_Xsens.sensors" in str(ei.value)
    with pytest.raises(FormatError):
        tc.TotalCapture(FIXTURE).open(3, "acting1")


def test_missing_calibration(tmp_path: Path):
    with pytest.raises(FormatError, match="calibration.cal"):
        _ = tc.TotalCapture(tmp_path).cameras


# --- malformed input: FormatError names file and line --------------------------------------
def _edit(path: Path, line: int, new: str | None) -> None:
    lines = path.read_text().splitlines()
    if new is None:
        del lines[line - 1]
    else:
        lines[line - 1] = new
    path.write_text("\n".join(lines) + "\n")


def _expect(fn, path: Path, line: int | None, match: str, exc=FormatError):
    with pytest.raises(exc, match=match) as ei:
        fn()
    assert Path(ei.value.path) == path
    if line is not None:
        assert ei.value.line == line, str(ei.value)
        assert f"{path.name}:{line}" in str(ei.value)
    return ei.value


def test_truncated_sensors_file(tree: Path):
    p = tree / "imu/S1/s1_Acting1_Xsens.sensors"
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:-3]) + "\n")  # 43 lines -> 40: frame 3 has 10 of 13 sensors
    _expect(lambda: tc.read_sensors(p), p, 41, "truncated")
    p.write_text("\n".join(lines[:29]) + "\n")  # ends exactly after frame 2
    _expect(lambda: tc.read_sensors(p), p, 30, "header declares 3 frames")


def test_sensor_wrong_columns_non_numeric_missing(tree: Path):
    p = tree / "imu/S1/s1_Acting1_Xsens.sensors"
    orig = p.read_text()
    _edit(p, 5, "Pelvis\t1\t0\t0\t0\t0\t9.81")
    _expect(lambda: tc.read_sensors(p), p, 5, "expected 8 fields")
    p.write_text(orig)
    _edit(p, 5, "Pelvis\t1\t0\tabc\t0\t0\t0\t9.81")
    _expect(lambda: tc.read_sensors(p), p, 5, "non-numeric field 'abc'")
    p.write_text(orig)
    _edit(p, 5, "Pelvis2\t1\t0\t0\t0\t0\t0\t9.81")
    _expect(lambda: tc.read_sensors(p), p, 5, "unknown sensor name")
    p.write_text(orig)
    _edit(p, 5, None)  # frame 1 loses Pelvis: the frame-2 number line is read as a sensor line
    _expect(lambda: tc.read_sensors(p), p, 15, "fields|missing")
    p.write_text(orig)
    _edit(p, 16, "3")  # the second frame-number line says 3
    _expect(lambda: tc.read_sensors(p), p, 16, "expected frame number 2")


def test_duplicate_sensor_reports_missing(tree: Path):
    p = tree / "imu/S1/s1_Acting1_Xsens.sensors"
    _edit(p, 5, "Head\t1\t0\t0\t0\t0\t0\t9.81")
    _expect(lambda: tc.read_sensors(p), p, 5, "appears twice")


def test_zero_and_nan_quaternions(tree: Path):
    p = tree / "imu/S1/s1_Acting1_calib_imu_ref.txt"
    _edit(p, 4, "Pelvis 0 0 0 0")
    e = _expect(lambda: tc.read_imu_calibration(p), p, 4, "zero-norm quaternion", QuaternionError)
    assert isinstance(e, FormatError)
    s = tree / "imu/S1/s1_Acting1_Xsens.sensors"
    _edit(s, 20, "L_LowLeg\tnan\t0\t0\t0\t0\t0\t9.81")
    _expect(lambda: tc.read_sensors(s), s, 20, "non-finite quaternion")
    o = tree / "vicon/s1/Acting1/gt_skel_gbl_ori.txt"
    lines = o.read_text().splitlines()
    lines[2] = lines[2].replace("1 0 0 0", "0 0 0 0", 1)
    o.write_text("\n".join(lines) + "\n")
    _expect(lambda: tc.read_gt_orientations(o), o, 3, "zero-norm")


def test_imu_calibration_missing_and_truncated(tree: Path):
    p = tree / "imu/S1/s1_Acting1_calib_imu_bone.txt"
    orig = p.read_text()
    _edit(p, 14, None)
    _expect(lambda: tc.read_imu_calibration(p), p, None, "truncated")
    p.write_text(orig)
    _edit(p, 3, "Sternum 0 0 0")
    _expect(lambda: tc.read_imu_calibration(p), p, 3, "expected 5 fields")
    p.write_text(orig.replace("Head", "Sternum", 1))
    _expect(lambda: tc.read_imu_calibration(p), p, 3, "appears twice")


def test_gt_wrong_columns_and_non_numeric(tree: Path):
    p = tree / "vicon/s1/Acting1/gt_skel_gbl_pos.txt"
    orig = p.read_text()
    lines = orig.splitlines()
    _edit(p, 3, lines[2].rsplit("\t", 2)[0] + "\t")  # frame 2 loses its last joint
    _expect(lambda: tc.read_gt_positions(p), p, 3, "expected 21 tab-separated")
    p.write_text(orig)
    _edit(p, 4, lines[3].replace("1 5 3", "1 five 3"))
    _expect(lambda: tc.read_gt_positions(p), p, 4, "non-numeric field 'five'")
    p.write_text(orig)
    _edit(p, 1, lines[0].replace("LeftFoot", "LeftToe"))
    _expect(lambda: tc.read_gt_positions(p), p, 1, "unknown joint name 'LeftToe'")
    p.write_text(orig)
    _edit(p, 1, lines[0].replace("LeftFoot\t", ""))
    _expect(lambda: tc.read_gt_positions(p), p, 1, "missing \\['LeftFoot'\\]")


def test_calibration_malformed(tree: Path):
    p = tree / "calibration.cal"
    orig = p.read_text()
    _edit(p, 6, "0.0 x -1.0")
    _expect(lambda: tc.read_calibration(p), p, 6, "non-numeric field 'x'")
    p.write_text(orig)
    _edit(p, 3, "50.0 50.0 31.5")
    _expect(lambda: tc.read_calibration(p), p, 3, "expected 4 values")
    p.write_text("\n".join(orig.splitlines()[:12]) + "\n")
    _expect(lambda: tc.read_calibration(p), p, 13, "truncated")
    p.write_text(orig)
    _edit(p, 7, "0.0 2.0 0.0")
    _expect(lambda: tc.read_calibration(p), p, 5, "not a rotation")


# --- mattes ---------------------------------------------------------------------------------
def test_video_mattes_stream_seek_and_count(tmp_path: Path):
    p = tmp_path / "v.mp4"
    make_video(p, bar_frames(20), gop=5)
    assert count_video_frames(p) == 20 and count_video_frames(p, exact=True) == 20
    v = VideoMattes(p)
    assert v.num_frames == 20 and v.size == (64, 48)
    seqd = [bar_index(f) for f in v.iter()]
    assert seqd == list(range(20))
    for i in (13, 7, 0, 19, 8, 9, 10):
        f = v.read(i)
        assert f.dtype == np.uint8 and f.shape == (48, 64)
        assert bar_index(f) == i
    assert [bar_index(f) for f in v.iter(start=11, stop=14)] == [11, 12, 13]
    v2 = pickle.loads(pickle.dumps(v))  # open decoder is dropped, reopened on use
    assert bar_index(v2.read(5)) == 5
    with pytest.raises(IndexError):
        v.read(20)


def test_bad_video_raises_format_error(tmp_path: Path):
    p = tmp_path / "TC_S1_acting1_cam1.mp4"
    p.write_bytes(b"\x00\x00\x00\x18ftypmp42 this is not a video")
    with pytest.raises(FormatError, match="TC_S1_acting1_cam1.mp4"):
        count_video_frames(p)


def test_image_folder_mattes_natural_order(tmp_path: Path):
    from PIL import Image

    d = tmp_path / "TC_S1_acting1_cam1"
    d.mkdir()
    for i, f in enumerate(bar_frames(12)):
        Image.fromarray(f).save(d / f"img{i}.png")  # img10 must come after img9
    (d / "notes.txt").write_text("ignored")
    m = open_mattes(d)
    assert isinstance(m, ImageFolderMattes) and m.num_frames == 12 and m.size == (64, 48)
    assert [bar_index(f) for f in m.iter(8)] == [8, 9, 10, 11]
    assert find_matte_source(tmp_path, 1, "acting1", 1) == d


def test_sequence_mattes_from_videos(tree: Path):
    mdir = tree / "mattes" / "s1" / "ACTING1"
    make_video(mdir / "TC_S1_acting1_cam1.mp4", bar_frames(5))
    make_video(mdir / "tc_s1_Acting1_CAM2.MP4", [255 - f for f in bar_frames(6)])
    seq = tc.TotalCapture(tree).open(1, "acting1")
    assert seq.frame_counts == {"imu": 3, "gt_pos": 3, "gt_ori": 4, "cam1": 5, "cam2": 6}
    assert seq.num_frames == 3
    assert not any("no mattes" in m for m in seq.mismatches)
    stack = list(seq.iter_mattes(start=1))
    assert len(stack) == 2 and stack[0].shape == (2, 48, 64) and stack[0].dtype == np.uint8
    assert bar_index(stack[1][0]) == 2 and bar_index(255 - stack[1][1]) == 2
    rec = seq.frame(2)
    assert isinstance(rec, Sample)
    assert rec.mattes.shape == (2, 48, 64) and rec.frame == 2 and rec.subject == 1 and rec.sequence == "acting1"
    assert rec.bone_quats.shape == (13, 4) and rec.joints.shape == (21, 3) and rec.joint_quats.shape == (21, 4)
    assert len(rec.cameras) == 2
    np.testing.assert_allclose(rec.joints, seq.joints[2])
    assert bar_index(seq[0].mattes[0]) == 0 and bar_index(seq[-1].mattes[0]) == 2
    with pytest.raises(IndexError):
        seq.frame(3)
    # picklable with open decoders (DataLoader workers)
    seq2 = pickle.loads(pickle.dumps(seq))
    assert bar_index(seq2.frame(1).mattes[0]) == 1


def test_missing_camera_reported_and_raises_on_read(tree: Path):
    mdir = tree / "mattes" / "S1" / "acting1"
    make_video(mdir / "TC_S1_acting1_cam1.mp4", bar_frames(3))
    seq = tc.TotalCapture(tree).open(1, "acting1")
    assert seq.num_frames == 3
    assert any("camera 2 missing" in m for m in seq.mismatches)
    with pytest.raises(FormatError, match="TC_S1_acting1_cam2"):
        seq.frame(0)
    with pytest.raises(FormatError, match="cam2"):
        tc.TotalCapture(tree, require_mattes=True).open(1, "acting1")


def test_truncated_video_is_reported(tree: Path):
    mdir = tree / "mattes" / "S1" / "acting1"
    for k in (1, 2):
        make_video(mdir / f"TC_S1_acting1_cam{k}.mp4", bar_frames(3 if k == 1 else 2))
    seq = tc.TotalCapture(tree).open(1, "acting1")
    assert seq.num_frames == 2
    assert any("cam2 has 2 frames" in m for m in seq.mismatches)
    assert len(list(seq.iter_mattes())) == 2


def test_downscaled_mattes_get_scaled_cameras(tree: Path):
    mdir = tree / "mattes" / "S1" / "acting1"
    make_video(mdir / "TC_S1_acting1_cam1.mp4", bar_frames(3, h=24, w=32))  # half of 64x48
    make_video(mdir / "TC_S1_acting1_cam2.mp4", bar_frames(3, h=24, w=32))  # not 1920x1080 / k
    seq = tc.TotalCapture(tree).open(1, "acting1")
    cams = seq.matte_cameras
    assert cams[0].image_size == (32, 24)
    np.testing.assert_allclose(cams[0].K[0], [25.0, 0.0, 15.5])  # f/2, (31.5 + .5)/2 - .5
    assert cams[1].image_size == (1920, 1080)
    text = "\n".join(seq.mismatches)
    assert "camera scaled by 0.5" in text and "not a uniform scale" in text
    assert seq.frame(0).cameras[0].image_size == (32, 24)


def test_torch_dataloader_workers(tree: Path):
    import torch
    from torch.utils.data import ConcatDataset, DataLoader

    mdir = tree / "mattes" / "S1" / "acting1"
    for k in (1, 2):
        make_video(mdir / f"TC_S1_acting1_cam{k}.mp4", bar_frames(3))
    seq = tc.TotalCapture(tree).open(1, "acting1")
    seq.frame(0)  # an open decoder in the parent must not break the workers
    dl = DataLoader(ConcatDataset([seq]), batch_size=2, num_workers=2, collate_fn=tc.collate_frames, timeout=60)
    batches = list(dl)
    assert [b["frame"].tolist() for b in batches] == [[0, 1], [2]]
    b = batches[0]
    assert b["mattes"].shape == (2, 2, 48, 64) and b["mattes"].dtype == torch.uint8
    assert b["bone_quats"].shape == (2, 13, 4) and b["joints"].dtype == torch.float32
    assert [bar_index(m) for m in b["mattes"][:, 0].numpy()] == [0, 1]
    np.testing.assert_allclose(b["joints"][0].numpy(), seq.joints[0], rtol=1e-6)


@pytest.mark.parametrize(
    "codec,pix_fmt", [("libx264", "yuv420p"), ("mjpeg", "yuvj420p"), ("ffv1", "gray"), ("png", "rgb24")]
)
def test_frame_to_gray_matches_pyav(tmp_path: Path, codec: str, pix_fmt: str):
    import av

    from deepfuse.data.mattes import frame_to_gray

    p = tmp_path / ("g.mov" if codec == "png" else "g.mkv")
    ramp = np.tile((np.arange(64) * 4).astype(np.uint8), (48, 1))
    with av.open(str(p), "w") as out:
        st = out.add_stream(codec, rate=60)
        st.width, st.height, st.pix_fmt = 64, 48, pix_fmt
        if codec == "libx264":
            st.options = {"crf": "0"}
        for pkt in st.encode(av.VideoFrame.from_ndarray(ramp, format="gray").reformat(format=pix_fmt)):
            out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)
    with av.open(str(p)) as c:
        frame = next(c.decode(video=0))
        ours = frame_to_gray(frame)
        ref = frame.to_ndarray(format="gray")
    assert ours.shape == (48, 64) and ours.dtype == np.uint8
    assert np.abs(ours.astype(int) - ref).max() <= 1
    assert np.abs(ours.astype(int) - ramp).max() <= 3


# --- samples ----------------------------------------------------------------------------------
def _independent_partial(joints: np.ndarray, cams, present) -> bool:
    """Some joint outside some present camera's image, from Camera.project and the image sizes."""
    for cam, on in zip(cams, present):
        if on:
            px = np.floor(cam.project(joints) + 0.5)
            inside = (px[:, 0] >= 0) & (px[:, 0] < cam.width) & (px[:, 1] >= 0) & (px[:, 1] < cam.height)
            if not inside.all():
                return True
    return False


def test_frame_is_a_sample_with_documented_fields(tree: Path):
    from deepfuse import skeleton

    mdir = tree / "mattes" / "S1" / "acting1"
    for k in (1, 2):
        make_video(mdir / f"TC_S1_acting1_cam{k}.mp4", bar_frames(3))
    seq = tc.TotalCapture(tree).open("S1", "acting1")  # any subject spelling opens it
    rec = seq[1]
    assert isinstance(rec, Sample) and type(rec.subject) is int and rec.subject == 1
    assert rec.dataset == "totalcapture" and rec.sequence == "acting1" and rec.frame == 1
    assert rec.action == "acting" and rec.label == "S1/acting1#1"
    assert rec.seen is True and tc.SEEN_SUBJECTS is skeleton.SEEN_SUBJECTS == (1, 2, 3)
    assert isinstance(rec.cameras, tuple) and rec.camera_names == ("cam1", "cam2")
    assert rec.camera_mask is None and rec.present.tolist() == [True, True]
    assert rec.mattes.shape == (2, 48, 64) and rec.mattes.dtype == np.uint8
    for name, shape in (("bone_quats", (13, 4)), ("joints", (21, 3)), ("joint_quats", (21, 4))):
        arr = getattr(rec, name)
        assert arr.shape == shape and arr.dtype == np.float64 and not arr.flags.writeable, name
    np.testing.assert_array_equal(rec.joints, seq.joints[1])
    np.testing.assert_array_equal(rec.bone_quats, seq.bone_quats[1])
    np.testing.assert_array_equal(rec.joint_quats, seq.joint_quats[1])
    assert rec.joints_raw is None and rec.mcv is None
    assert rec.partial is _independent_partial(rec.joints, rec.cameras, rec.present)
    # the fixture's 64x48 camera does not see every joint: a partial frame
    assert rec.partial is True
    seq.joints[1, 0, 0] += 1.0  # the sample holds its own copy
    assert rec.joints[0, 0] == seq.joints[1, 0, 0] - 1.0


def test_missing_camera_masked_when_asked(tree: Path):
    mdir = tree / "mattes" / "S1" / "acting1"
    make_video(mdir / "TC_S1_acting1_cam1.mp4", bar_frames(3))
    seq = tc.TotalCapture(tree, missing_camera="mask").open(1, "acting1")
    assert any("camera 2 missing" in m for m in seq.mismatches)
    rec = seq.frame(2)
    assert rec.camera_mask is not None and rec.camera_mask.tolist() == [True, False]
    assert rec.camera_names == ("cam1", "cam2")
    assert isinstance(rec.mattes, tuple) and len(rec.mattes) == 2  # sizes differ: one array per camera
    assert bar_index(rec.mattes[0]) == 2
    assert rec.mattes[1].shape == (1080, 1920) and rec.mattes[1].dtype == np.uint8 and not rec.mattes[1].any()
    assert rec.partial is _independent_partial(rec.joints, rec.cameras, [True, False])
    frames = list(seq.iter_mattes(1))
    assert len(frames) == 2 and [bar_index(f[0]) for f in frames] == [1, 2] and not frames[0][1].any()
    with pytest.raises(ValueError, match="missing_camera"):
        tc.TotalCapture(tree, missing_camera="zero")


def test_collate_frames_batches_samples(tree: Path):
    import torch

    mdir = tree / "mattes" / "S1" / "acting1"
    for k in (1, 2):
        make_video(mdir / f"TC_S1_acting1_cam{k}.mp4", bar_frames(3, h=24, w=32))
    seq = tc.TotalCapture(tree).open(1, "acting1")
    recs = [seq[0], seq[2]]
    masked = recs[1].replace(camera_mask=[True, False])
    b = tc.collate_frames([recs[0], masked])
    assert b["mattes"].shape == (2, 2, 24, 32) and b["mattes"].dtype == torch.uint8
    assert b["camera_mask"].dtype == torch.bool and b["camera_mask"].tolist() == [[True, True], [True, False]]
    assert b["joints"].shape == (2, 21, 3) and b["joints"].dtype == torch.float32
    np.testing.assert_allclose(b["joints"].numpy(), np.stack([r.joints for r in recs]), rtol=1e-6)
    np.testing.assert_allclose(b["bone_quats"].numpy(), np.stack([r.bone_quats for r in recs]), rtol=1e-6)
    assert b["joint_quats"].shape == (2, 21, 4) and b["joints_raw"] is None
    assert b["subject"].tolist() == [1, 1] and b["subject"].dtype == torch.int64 and b["frame"].tolist() == [0, 2]
    assert b["sequence"] == ["acting1"] * 2 and b["dataset"] == ["totalcapture"] * 2 and b["action"] == ["acting"] * 2
    assert b["seen"] == [True, True] and b["cameras"][0] == recs[0].cameras
    # a sample without joint orientations makes the batch's joint_quats None
    assert tc.collate_frames([recs[0], recs[1].replace(joint_quats=None)])["joint_quats"] is None


def test_matte_sources_index_check_shape_and_stride(tmp_path: Path):
    from PIL import Image

    p = tmp_path / "v.mp4"
    make_video(p, bar_frames(24), gop=12)
    strided = VideoMattes(p)
    got = [bar_index(strided[i]) for i in (0, 5, 10, 15, 20, 23)]  # forward gaps: decoded through
    assert got == [0, 5, 10, 15, 20, 23]
    assert [bar_index(VideoMattes(p)[i]) for i in (20, 3)] == [20, 3]  # fresh sources: seek
    assert bar_index(strided[-1]) == 23 and len(strided) == 24
    assert [bar_index(f) for f in strided.frames(2, 12, 4)] == [2, 6, 10]
    with pytest.raises(TypeError):
        strided[1.0]
    with pytest.raises(IndexError):
        strided[24]
    with pytest.raises(FormatError, match=r"v.mp4.*expected 10x20"):
        VideoMattes(p, expected_shape=(10, 20)).read(0)
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"junk" * 50)
    with pytest.raises(FormatError, match="junk.mp4"):
        VideoMattes(junk)  # counted when made: a broken file fails at once
    d = tmp_path / "imgs"
    d.mkdir()
    for i, f in enumerate(bar_frames(3)):
        Image.fromarray(f).save(d / f"{i}.png")
    assert open_mattes(d, (48, 64))[2].shape == (48, 64)
    with pytest.raises(FormatError, match=r"2.png|imgs"):
        open_mattes(d, (64, 48))[2]


# --- values that overflow in the unit conversion; a file that cannot be looked at -----------------


def test_a_position_infinite_in_mm_is_a_format_error(tree: Path):
    """1e308 inches is finite, but 25.4 x 1e308 mm is not: it came out as inf joints with only a
    numpy RuntimeWarning (a literal inf was refused)."""
    p = tree / "vicon/s1/Acting1/gt_skel_gbl_pos.txt"
    lines = p.read_text().splitlines()
    fields = lines[2].split("\t")  # frame 2; the file's first column is Hips
    fields[0] = "1e308 " + " ".join(fields[0].split()[1:])
    _edit(p, 3, "\t".join(fields))
    want = r"frame 2, joint Hips: overflowing \(infinite in mm\) joint position \[1e\+308, .*\] \(inches\)$"
    _expect(lambda: tc.read_gt_positions(p), p, 3, want)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no RuntimeWarning on the way
        _expect(lambda: tc.TotalCapture(tree).open(1, "acting1").joints, p, 3, want)
    fields[0] = "7.0e306 " + " ".join(fields[0].split()[1:])  # 1.78e308 mm: still finite, taken
    _edit(p, 3, "\t".join(fields))
    assert tc.vicon_to_canonical_points(tc.read_gt_positions(p))[1, 0, 0] == 25.4 * 7.0e306
    _edit(p, 3, lines[2].replace(lines[2].split("\t")[0], "1 nan 3", 1))
    _expect(lambda: tc.read_gt_positions(p), p, 3, r"frame 2, joint Hips: non-finite joint position \[1.0, nan, 3.0\]")


def test_a_translation_infinite_in_mm_is_a_format_error(tree: Path):
    p = tree / "calibration.cal"
    assert p.read_text().splitlines()[7] == "0.0 -1.0 5.0"  # camera 1's t (metres), line 8
    _edit(p, 8, "0.0 1e306 2.0")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _expect(lambda: tc.read_calibration(p), p, 8,
                r"camera 1: translation \[0.0, 1e\+306, 2.0\] m overflows to infinity in mm$")  # fmt: skip
    _edit(p, 8, "0.0 1e305 2.0")  # 1e308 mm: finite, taken
    assert tc.read_calibration(p)[0].t[1] == 1e308


def test_a_symlink_loop_is_a_format_error_naming_it(tree: Path):
    """is_file() of a symlink loop raised a bare OSError (ELOOP) from the folder scan."""
    p = tree / "vicon/s1/Acting1/gt_skel_gbl_pos.txt"
    p.unlink()
    p.symlink_to(p.name)
    with pytest.raises(FormatError) as info:
        tc.TotalCapture(tree).open(1, "acting1").joints  # noqa: B018
    assert Path(info.value.path) == p and str(info.value) == f"{p}: cannot read (Too many levels of symbolic links)"
    assert tc.find_ci(p.parent, "gt_skel_gbl_ori.txt", kind="file") is not None  # other names: looked up as before


@pytest.mark.parametrize(
    ("coeffs", "expected"),
    [
        ((-0.25, 0.125, 0.0625), (-0.25, 0.125, 0.0, 0.0, 0.0625)),  # order 3: k3 goes last, after p1, p2
        ((-0.25, 0.125), (-0.25, 0.125, 0.0, 0.0, 0.0)),  # order 2: no k3
    ],
)
def test_calibration_higher_distortion_orders_in_opencv_order(tmp_path: Path, coeffs, expected):
    """A calibration.cal whose header gives distortion order 3 (or 2): the radial coefficients
    k1, k2 (, k3) land in OpenCV order (k1, k2, p1, p2, k3) with no tangential terms, and the
    projection is the radial polynomial computed here by hand."""
    order = len(coeffs)
    text = "\n".join(
        [
            f"1 {order}",
            "0 999 0 999",  # 1000 x 1000 pixels
            "800.0 820.0 500.0 480.0",
            " ".join(repr(k) for k in coeffs),
            "1.0 0.0 0.0",
            "0.0 1.0 0.0",
            "0.0 0.0 1.0",
            "0.0 0.0 4.0",  # metres
        ]
    )
    path = tmp_path / "calibration.cal"
    path.write_text(text + "\n")
    (cam,) = tc.read_calibration(path)
    assert cam.dist_model == "opencv"
    assert cam.dist.tolist() == list(expected)
    # a Vicon point (metres) with file R = I: x_cam = p + t = (0.8, -0.6, 4.0) m
    p_m = np.array([0.8, -0.6, 0.0])
    x, y = 0.8 / 4.0, -0.6 / 4.0
    r2 = x * x + y * y  # 0.0625
    k = list(coeffs) + [0.0] * (3 - order)
    s = 1 + k[0] * r2 + k[1] * r2**2 + k[2] * r2**3
    uv = cam.project(tc.vicon_to_canonical_points(p_m, scale=1000.0))
    np.testing.assert_allclose(uv, [800.0 * x * s + 500.0, 820.0 * y * s + 480.0], rtol=0, atol=1e-9)
    # ignoring distortion: the pinhole image of the same point
    (pin,) = tc.read_calibration(path, distortion="ignore")
    assert pin.dist_model == "none"
    np.testing.assert_allclose(
        pin.project(tc.vicon_to_canonical_points(p_m, scale=1000.0)), [660.0, 357.0], rtol=0, atol=1e-9
    )


@pytest.mark.parametrize(("coeffs", "ok"), [((-0.25, 0.125, 0.0625, 0.0), True), ((-0.25, 0.125, 0.0625, 0.01), False)])
def test_calibration_beyond_three_radial_coefficients(tmp_path: Path, coeffs, ok):
    """Order 4: a zero 4th coefficient reads as order 3; a non-zero one cannot be represented by
    the OpenCV model (k1, k2, k3) and is a FormatError naming the camera and the line, instead of
    being dropped."""
    lines = ["1 4", "0 999 0 999", "800.0 820.0 500.0 480.0", " ".join(repr(k) for k in coeffs)]
    lines += ["1.0 0.0 0.0", "0.0 1.0 0.0", "0.0 0.0 1.0", "0.0 0.0 4.0"]
    path = tmp_path / "calibration.cal"
    path.write_text("\n".join(lines) + "\n")
    if ok:
        (cam,) = tc.read_calibration(path)
        assert cam.dist.tolist() == [-0.25, 0.125, 0.0, 0.0, 0.0625]
    else:
        with pytest.raises(FormatError, match=r"camera 1: 4 radial distortion coefficients .* at most 3") as info:
            tc.read_calibration(path)
        assert ":4" in str(info.value) or "line 4" in str(info.value)
        # ignoring distortion, the file is still a pinhole camera
        assert tc.read_calibration(path, distortion="ignore")[0].dist_model == "none"
