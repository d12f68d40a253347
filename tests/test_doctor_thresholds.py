"""deepfuse doctor: the camera, geometry, gravity, orientation, reprojection and usable-range
checks at their thresholds, on hand-built inputs.

Every expected value here is worked out from the documented rule (the module docstring and
:data:`deepfuse.data.doctor.THRESHOLDS`), not copied from the program's output.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepfuse import skeleton
from deepfuse.data import doctor
from deepfuse.data.totalcapture import IMUData
from deepfuse.geometry import Camera

_K = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]


def _looking_at(center, target=(0.0, 0.0, 1000.0), name="c") -> Camera:
    """A camera at ``center`` (world mm) whose optical axis points at ``target``."""
    c = np.asarray(center, float)
    f = np.asarray(target, float) - c
    f /= np.linalg.norm(f)
    x = np.cross(f, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(f, x)
    R = np.stack([x, y, f])
    return Camera(_K, R, -R @ c, image_size=(640, 480), name=name)


def _with_axis(center, R, name="c") -> Camera:
    R = np.asarray(R, float)
    return Camera(_K, R, -R @ np.asarray(center, float), image_size=(640, 480), name=name)


def _issues(issues) -> set[tuple[str, str, str | None]]:
    return {(i.severity, i.code, i.stream) for i in issues}


# --- check_cameras --------------------------------------------------------------------------------
def test_camera_checks_distance_height_and_axis():
    """check_cameras: a centre under 300 mm from the origin is a camera_position error; a height
    outside camera_z_min_mm .. camera_z_max_mm (100 .. 10000 mm) a camera_height error (even when
    the distance is within camera_dist_max_mm); an optical axis pointing up (z > 0.9) a
    camera_axis warning, one pointing down none; a plausible studio camera nothing."""
    good = _looking_at((4500.0, 0.0, 2000.0), name="good")
    issues, info = doctor.check_cameras([good], expected=None)
    assert issues == [] and info[0]["center_mm"] == [4500.0, 0.0, 2000.0]
    # 200 mm from the origin at a plausible height: only the distance rule can flag it
    near = _looking_at((0.0, 0.0, 200.0), target=(1000.0, 0.0, 200.0), name="near")
    issues, _ = doctor.check_cameras([near], expected=None)
    assert _issues(issues) == {("error", "camera_position", "near")}
    assert "only 200.0 mm from the origin" in issues[0].message
    # 12 m up, 13 m from the origin: inside camera_dist_max_mm (30 m), above camera_z_max_mm (10 m)
    high = _looking_at((5000.0, 0.0, 12000.0), name="high")
    issues, _ = doctor.check_cameras([high], expected=None)
    assert _issues(issues) == {("error", "camera_height", "high")}
    below = _looking_at((4500.0, 0.0, -500.0), name="below")
    issues, _ = doctor.check_cameras([below], expected=None)
    assert _issues(issues) == {("error", "camera_height", "below")} and "below the floor" in issues[0].message
    # R = I: the camera's z axis is the world's +z (looks straight up); R = diag(1, -1, -1) looks down
    up = _with_axis((4500.0, 0.0, 2000.0), np.eye(3), name="up")
    down = _with_axis((4500.0, 0.0, 2000.0), np.diag([1.0, -1.0, -1.0]), name="down")
    issues, _ = doctor.check_cameras([up, down], expected=None)
    assert _issues(issues) == {("warning", "camera_axis", "up")}


@pytest.mark.parametrize(("n", "expected", "warned"), [(2, 2, False), (2, 3, True), (2, 1, True), (2, None, False)])
def test_camera_count_warns_on_any_other_count(n, expected, warned):
    """camera_count: a warning when the calibration holds more or fewer cameras than expected."""
    cams = [_looking_at((4500.0 * math.cos(a), 4500.0 * math.sin(a), 2000.0), name=f"c{k}")
            for k, a in enumerate(np.linspace(0, 2, n))]  # fmt: skip
    issues, _ = doctor.check_cameras(cams, expected=expected)
    assert ("camera_count" in {i.code for i in issues}) is warned


# --- _check_units_axes: +z up, floor, capture area ------------------------------------------------
def _standing(n: int = 5, hips_xy=(0.0, 0.0), hips_z: float = 800.0) -> np.ndarray:
    """(n, 21, 3) TotalCapture joints of body size 1500 mm (head 700 above the hips, knees 400
    and feet 800 below them): feet on z = hips_z - 800."""
    J = skeleton.TC_INDEX
    j = np.zeros((n, 21, 3))
    j[:, :, :2] = hips_xy
    j[:, :, 2] = hips_z
    j[:, J["Head"], 2] += 700.0
    for side in ("Left", "Right"):
        j[:, J[f"{side}Leg"], 2] -= 400.0
        j[:, J[f"{side}Foot"], 2] -= 800.0
    return j


def test_upside_down_skeleton_is_an_axes_error():
    """Head below the hips in every frame (z pointing down): an ``axes`` error (head above hips in
    0 % < 80 % of frames), the body size still plausible."""
    j = _standing()
    j[..., 2] = 800.0 - j[..., 2]  # mirrored about z = 400: hips at 0, head at -700, feet at +800
    rep = doctor.SequenceReport(1, "x")
    doctor._check_units_axes(rep, j)
    assert rep.metrics["stature_mm"] == pytest.approx(1500.0)
    assert rep.metrics["head_above_hips"] == 0.0
    assert "axes" in rep.codes("error")
    rep = doctor.SequenceReport(1, "x")
    doctor._check_units_axes(rep, _standing())
    assert rep.metrics["head_above_hips"] == 1.0 and not rep.codes("info")


def test_feet_below_the_floor_are_flagged_too():
    """The floor check is on |floor|: feet 600 mm below z = 0 are as wrong as 600 mm above."""
    rep = doctor.SequenceReport(1, "x")
    doctor._check_units_axes(rep, _standing(hips_z=200.0))  # feet at -600
    assert rep.metrics["floor_mm"] == pytest.approx(-600.0)
    assert "floor" in rep.codes("warning")


def test_capture_area_is_the_largest_horizontal_distance_of_the_hips():
    """max_radius_mm: the largest |(x, y)| of the hips over the frames (z does not count); above
    area_half_mm (8 m) a capture_area warning, even for one frame."""
    j = _standing(n=5, hips_xy=(3000.0, 4000.0))  # 5 m from the origin, 0.8 m up
    rep = doctor.SequenceReport(1, "x")
    doctor._check_units_axes(rep, j)
    assert rep.metrics["max_radius_mm"] == pytest.approx(5000.0)
    assert "capture_area" not in rep.codes("info")
    j[2, :, 0] += 6000.0  # one frame at (9000, 4000): 9.85 m
    rep = doctor.SequenceReport(1, "x")
    doctor._check_units_axes(rep, j)
    assert rep.metrics["max_radius_mm"] == pytest.approx(math.hypot(9000.0, 4000.0))
    assert "capture_area" in rep.codes("warning")


# --- _check_gravity: units and a dead sensor -------------------------------------------------------
def _imu_at_rest(scale: float = 9.81) -> IMUData:
    q = np.zeros((4, 13, 4))
    q[..., 0] = 1.0
    acc = np.zeros((4, 13, 3))
    acc[..., 2] = scale
    return IMUData(q_imu=q, acc=acc)


@pytest.mark.parametrize(("scale", "error", "hint"), [(9.81, False, False), (1.0, True, True), (3.0, True, False),
                                                      (20.0, True, False)])  # fmt: skip
def test_acceleration_magnitude_is_checked_in_m_per_s2(scale, error, hint):
    """The median |acceleration| must lie in gravity_min .. gravity_max (7 .. 12.5 m/s^2); about 1
    (0.6 .. 1.4) gets the hint that the file is in g."""
    rep = doctor.SequenceReport(1, "x")
    ok = doctor._check_gravity(rep, _imu_at_rest(scale))
    assert ok is not error
    units = [i for i in rep.issues if i.code == "units"]
    assert len(units) == int(error)
    if error:
        assert units[0].severity == "error" and units[0].stream == "imu"
        assert ("in g instead of m/s^2" in units[0].message) is hint


def test_a_sensor_reading_zero_fails_the_gravity_check():
    """A sensor whose accelerations are all zero has no gravity direction (NaN angle): it is named
    by the gravity check (a warning: one sensor of 13), not passed."""
    imu = _imu_at_rest()
    imu.acc[:, 3] = 0.0
    rep = doctor.SequenceReport(1, "x")
    assert doctor._check_gravity(rep, imu) is False
    (g,) = [i for i in rep.issues if i.code == "gravity"]
    assert g.severity == "warning" and skeleton.IMU_NAMES[3] in g.message


# --- quaternion angle -------------------------------------------------------------------------------
def test_quat_angle_is_the_full_rotation_angle_and_sign_blind():
    """_quat_angle: the rotation angle between two orientations in degrees (2 acos|<a, b>|); q and
    -q are the same orientation."""
    ident = np.array([1.0, 0.0, 0.0, 0.0])
    rz90 = np.array([math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)])
    assert doctor._quat_angle(ident, rz90) == pytest.approx(90.0)
    assert doctor._quat_angle(rz90, -rz90) == pytest.approx(0.0, abs=1e-6)
    assert doctor._quat_angle(ident, -rz90) == pytest.approx(90.0)


# --- _check_orientations: thresholds and what follows ----------------------------------------------
def _orientation_case(monkeypatch, scores: dict, alternatives=None):
    """Run _check_orientations with _orientation_scores returning ``scores`` (and
    _reorder_alternatives ``alternatives``); returns (report, calls of _bone_direction_estimate)."""
    base = {"dir_spread_deg": {}, "dir_spread_median": 1.0, "dir_err_table_deg": {}, "dir_err_table_median": 1.0}
    sc = {**base, **scores}
    monkeypatch.setattr(doctor, "_orientation_scores", lambda bq, joints, jq: dict(sc))
    monkeypatch.setattr(doctor, "_reorder_alternatives", lambda seq, joints, jq, n: list(alternatives or []))
    calls = []
    monkeypatch.setattr(doctor, "_bone_direction_estimate", lambda rep, joints, bq: calls.append(rep))
    q = np.zeros((3, 13, 4))
    q[..., 0] = 1.0
    ident = np.tile([1.0, 0.0, 0.0, 0.0], (13, 1))
    imu = IMUData(q_imu=q, acc=np.zeros((3, 13, 3)), q_ref=ident, q_bone_calib=ident)
    joint_q = np.tile([1.0, 0.0, 0.0, 0.0], (3, 21, 1)) if "ori_err_median" in sc else None
    rep = doctor.SequenceReport(1, "x")
    doctor._check_orientations(rep, None, imu, np.zeros((3, 21, 3)), joint_q)
    return rep, calls


def test_orientation_errors_between_warn_and_fail_are_warnings(monkeypatch):
    """A bone-direction spread of 20 deg (<= dir_spread_deg 25) and a median IMU-vs-GT error of
    35 deg (<= ori_err_fail_deg 45) are no quaternion_order error; the sensors above
    ori_err_warn_deg (30) are named in an imu_gt_error warning, the others not."""
    per = {"Head": 35.0, "Pelvis": 10.0, "L_UpLeg": 31.0}
    rep, calls = _orientation_case(monkeypatch, {"dir_spread_median": 20.0, "ori_err_median": 35.0,
                                                 "ori_err_deg": per})  # fmt: skip
    assert _issues(rep.issues) == {("warning", "imu_gt_error", "imu")}
    msg = rep.issues[0].message
    assert "Head 35" in msg and "L_UpLeg 31" in msg and "Pelvis" not in msg
    assert len(calls) == 1  # the o_b estimate runs on a consistent sequence


@pytest.mark.parametrize(("spread", "ori", "bad"), [(26.0, 10.0, True), (24.0, 46.0, True), (24.0, 44.0, False)])
def test_quaternion_order_error_at_the_fail_thresholds(monkeypatch, spread, ori, bad):
    """quaternion_order is an error above dir_spread_deg (25) or above ori_err_fail_deg (45); such
    a sequence gets no o_b estimate (its bone orientations are wrong)."""
    rep, calls = _orientation_case(monkeypatch, {"dir_spread_median": spread, "ori_err_median": ori,
                                                 "ori_err_deg": {"Head": ori}},
                                   alternatives=[("as read", max(spread, ori))])  # fmt: skip
    assert ("quaternion_order" in rep.codes("error")) is bad
    assert len(calls) == (0 if bad else 1)


def test_without_gt_orientations_a_far_direction_table_is_a_warning(monkeypatch):
    """No gt_skel_gbl_ori.txt: the IMU bone directions more than ori_err_fail_deg (45) from the GT
    bones (median) are an imu_gt_error warning; 40 deg is not."""
    rep, _ = _orientation_case(monkeypatch, {"dir_err_table_median": 50.0})
    assert _issues(rep.issues) == {("warning", "imu_gt_error", "imu")}
    rep, _ = _orientation_case(monkeypatch, {"dir_err_table_median": 40.0})
    assert rep.issues == []


@pytest.mark.parametrize(("alts", "hint"), [
    ([("as read", 60.0), ("b", 50.0), (".sensors quaternions as x-y-z-w", 10.0)], ".sensors quaternions as x-y-z-w"),
    # 25 is not below half of 40: no variant is clearly better
    ([("as read", 40.0), ("calib_imu_ref as w-x-y-z", 25.0)], None),
    # 40 is below half of 100 but above ori_err_warn_deg (30): not consistent either
    ([("as read", 100.0), ("calib_imu_ref as w-x-y-z", 40.0)], None),
    ([("as read", 62.0), ("calib_imu_ref as w-x-y-z", 30.0)], "calib_imu_ref as w-x-y-z"),
])  # fmt: skip
def test_reorder_hint_needs_a_clearly_better_consistent_variant(monkeypatch, alts, hint):
    """The quaternion_order error names the re-read that fixes it only when its score is below
    half the as-read score and at most ori_err_warn_deg (30 deg); the best variant is the one of
    lowest score."""
    rep, _ = _orientation_case(monkeypatch, {"dir_spread_median": 60.0, "ori_err_median": 60.0,
                                             "ori_err_deg": {"Head": 60.0}}, alternatives=alts)  # fmt: skip
    (err,) = [i for i in rep.issues if i.code == "quaternion_order"]
    assert ("makes them consistent" in err.message) is (hint is not None)
    if hint:
        assert f"reading {hint} makes them consistent" in err.message


# --- reprojection at its bounds ------------------------------------------------------------------------
class _Cam:
    """Pixel (x, 0) for a joint at x, every joint in the image."""

    def pixels(self, joints):
        x = joints[:, 0].astype(int)
        return np.stack([x, np.zeros_like(x)], axis=-1), np.ones(len(x), bool)


class _Row:
    def __init__(self, row):
        self.row = np.asarray(row, np.uint8)[None]

    def read(self, i):
        return self.row


def test_reprojection_foreground_is_matte_at_least_128_and_the_bound_is_inclusive():
    """A matte value of 128 is foreground (matte >= 128), 127 is not; exactly reproj_min_fraction
    (3 of 5 joints = 0.6) on foreground passes, below it is an error."""
    joints = np.zeros((1, 5, 3))
    joints[0, :, 0] = [0, 1, 2, 3, 4]
    rep = doctor.SequenceReport(1, "x")
    doctor._reprojection(rep, [("cam1", _Cam(), _Row([128, 200, 255, 127, 0]))], joints, [0])
    assert rep.metrics["reprojection"]["cam1"]["on_foreground"] == pytest.approx(0.6)
    assert rep.issues == []
    rep = doctor.SequenceReport(1, "x")
    doctor._reprojection(rep, [("cam1", _Cam(), _Row([127, 200, 255, 127, 0]))], joints, [0])
    assert rep.metrics["reprojection"]["cam1"]["on_foreground"] == pytest.approx(0.4)
    assert _issues(rep.issues) == {("error", "reprojection", "cam1")}


# --- usable ranges and the o_b samples -------------------------------------------------------------------
def test_usable_ranges_skip_all_zero_and_non_finite_frames():
    """Usable frames: finite ground truth that is not all zero (a Vicon dropout); a joint at the
    origin (some zero coordinates) does not make a frame a dropout."""
    j = np.ones((8, 21, 3))
    j[2] = 0.0  # dropout
    j[3, 0] = 0.0  # the root at the origin: still a frame
    j[5, 4, 1] = np.nan
    j[6, :, 2] = 0.0  # every z zero: still a frame
    assert doctor._usable_ranges(j) == [(0, 2), (3, 5), (6, 8)]


def test_bone_samples_are_every_4th_good_frame_of_both_streams(monkeypatch):
    """The pooled o_b estimate samples every BONE_SAMPLE_STEP-th (4th) frame with ground truth and
    IMU data, the same frames of joints and bone orientations; dropouts (all-zero joints) are left
    out before the counting."""
    n = 11
    rng = np.random.default_rng(0)
    joints = rng.normal(0, 500, (n, 21, 3))
    joints[[1, 6]] = 0.0  # dropouts
    bq = rng.normal(size=(n, 13, 4))
    bq /= np.linalg.norm(bq, axis=-1, keepdims=True)
    bq[:, :, 0] = np.abs(bq[:, :, 0])
    seen = {}

    class _Est:
        def to_dict(self):
            return {}

    def est(j, q):
        seen["n"] = len(j)
        return _Est()

    monkeypatch.setattr(doctor.skeleton, "estimate_imu_bone_directions", est)
    rep = doctor.SequenceReport(1, "x")
    doctor._bone_direction_estimate(rep, joints, bq)
    good = [i for i in range(n) if i not in (1, 6)]  # 9 frames
    assert seen["n"] == 9
    assert good == [0, 2, 3, 4, 5, 7, 8, 9, 10]
    want = [0, 5, 10]  # good frames no. 0, 4 and 8
    js, qs = rep.bone_samples
    np.testing.assert_array_equal(js, joints[want])
    np.testing.assert_array_equal(qs, bq[want])


# --- the report: manifest summary and table -----------------------------------------------------------
def _report(global_error: bool = False) -> doctor.DoctorReport:
    """S1 a (ok, 10 usable frames, a NaN metric), S1 b (an error, though 8 frames have GT)."""
    rep = doctor.DoctorReport("root", cameras=[{"name": "c1", "center_mm": [4500.0, -3000.0, 2500.0],
                                                "image_size": [64, 48]}])  # fmt: skip
    a = doctor.SequenceReport(1, "a", frame_counts={"imu": 10, "gt_pos": 12}, num_frames=10, usable_ranges=[(0, 10)])
    a.metrics.update(reprojection_min=0.875, stature_mm=1500.0, ori_err_median=float("nan"))
    a.add("info", "frame_count_mismatch", "frame counts differ")
    b = doctor.SequenceReport(1, "b", frame_counts={"imu": 8}, num_frames=8, usable_ranges=[(0, 8)])
    b.add("error", "reprojection", "cam1: only 10 %", stream="cam1")
    b.add("warning", "imu_gt_error", "Head 40")
    rep.sequences += [a, b]
    if global_error:
        rep.issues.append(doctor.Issue("error", "camera_position", "c1: centre 0.1 mm from the origin"))
    return rep


def test_manifest_counts_only_usable_frames_and_sequences(tmp_path):
    """Summary: usable_frames counts the frames of usable sequences only (an erroneous sequence's
    ground-truth frames do not count), warnings exactly the warnings; an unusable sequence's entry
    has no usable frames; a global error makes every sequence unusable; NaN metrics are null."""
    import json

    m = json.loads(doctor.write_manifest(_report(), tmp_path / "m.json").read_text())
    assert m["summary"] == {"sequences": 2, "usable_sequences": 1, "usable_frames": 10, "errors": 1, "warnings": 1}
    a, b = m["sequences"]
    assert (a["usable"], a["num_usable_frames"], a["usable_frames"]) == (True, 10, [[0, 10]])
    assert (b["usable"], b["num_usable_frames"], b["usable_frames"], b["status"]) == (False, 0, [], "error")
    assert a["metrics"]["ori_err_median"] is None and a["metrics"]["reprojection_min"] == 0.875
    rep = _report(global_error=True)
    assert not rep.usable(rep.sequences[0]) and rep.sequences[0].usable
    m = json.loads(doctor.write_manifest(rep, tmp_path / "g.json").read_text())
    assert m["summary"]["usable_sequences"] == 0 and m["summary"]["usable_frames"] == 0


def test_report_table_values_and_summary_line():
    """The table: camera heights in metres (z / 1000), usable frames 0 for an unusable sequence,
    on-foreground in percent; info issues only with verbose; the summary line counts usable
    sequences after global errors."""
    text = doctor.format_report(_report())
    assert "cameras (1): c1 z=2.50m" in text
    row_a = next(ln for ln in text.splitlines() if ln.startswith("S1 a "))
    assert row_a.split()[2:] == ["OK", "10", "10", "10/12", "-", "-", "88", "1500"]
    row_b = next(ln for ln in text.splitlines() if ln.startswith("S1 b "))
    assert row_b.split()[2:5] == ["ERROR", "8", "0"]
    assert "frame_count_mismatch" not in text and "frame_count_mismatch" in doctor.format_report(
        _report(), verbose=True
    )
    assert text.endswith("2 sequences, 1 usable, 1 error, 1 warning")
    g = doctor.format_report(_report(global_error=True))
    assert g.endswith("2 sequences, 0 usable, 2 errors, 1 warning")
    row_a = next(ln for ln in g.splitlines() if ln.startswith("S1 a "))
    assert row_a.split()[2:5] == ["OK", "10", "0"]


# --- the o_b estimate without a training sequence; the re-read scores ------------------------------------
@pytest.fixture(scope="module")
def root_of_test_sequences(tmp_path_factory):
    """A synthetic tree of S1 walking2 only (a test sequence of TotalCapture's split)."""
    from deepfuse.synth import generate

    out = tmp_path_factory.mktemp("testonly") / "tc"
    generate(out, subjects=[1], sequences=["walking2"], frames=24, seed=3, render_scale=0.0625, progress=False,
             frame_mismatch=False)  # fmt: skip
    return out


def test_bone_directions_pool_every_sequence_when_none_is_for_training(root_of_test_sequences):
    """The o_b estimate pools the training sequences checked; with none among them (a test
    sequence selected), every checked sequence with samples, not nothing."""
    rep = doctor.diagnose(root_of_test_sequences, check_mattes=False)
    assert [(s.subject, s.sequence) for s in rep.sequences] == [(1, "walking2")]
    assert rep.sequences[0].bone_samples is not None
    est = rep.bone_directions
    assert est is not None and est["sequences"] == ["S1 walking2"]
    assert est["frame_step"] == doctor.BONE_SAMPLE_STEP


def test_reorder_score_is_the_worse_of_orientation_error_and_spread(monkeypatch):
    """_reorder_alternatives scores a re-read by the larger of its median IMU-vs-GT orientation
    error and its bone-direction spread: a variant with a small orientation error but bones that
    wander in their frame (spread 40 deg) scores 40, not its error."""
    q_imu = np.tile([1.0, 2.0, 3.0, 4.0], (2, 13, 1))
    q_cal = np.tile([1.0, 2.0, 3.0, 4.0], (13, 1))
    imu = IMUData(q_imu=q_imu, acc=np.zeros((2, 13, 3)), q_ref=q_cal, q_bone_calib=q_cal.copy())
    seq = type("Seq", (), {"_load_imu": lambda self: imu})()

    def canonical(qs, qr, qb):  # which of the three inputs were re-read
        return (bool(qs[0, 0, 0] == 4.0), bool(qr[0, 0] == 2.0), bool(qb[0, 0] == 2.0))

    scores = {(0, 0, 0): (60.0, 60.0), (1, 0, 0): (5.0, 40.0)}  # (orientation error, spread)

    def score(key, joints, joint_q):
        ori, spread = scores.get(tuple(map(int, key)), (90.0, 90.0))
        return {"ori_err_median": ori, "dir_spread_median": spread}

    monkeypatch.setattr(doctor, "bone_orientations_canonical", canonical)
    monkeypatch.setattr(doctor, "_orientation_scores", score)
    alts = dict(doctor._reorder_alternatives(seq, np.zeros((2, 21, 3)), np.zeros((2, 21, 4)), 2))
    assert alts["as read"] == 60.0
    assert alts[".sensors quaternions as x-y-z-w"] == 40.0
    assert alts["calib_imu_ref as w-x-y-z"] == 90.0


# --- GT self-consistency -------------------------------------------------------------------------------
def _qrot(q, v):
    """Rotate v by unit quaternions q (w-first, Hamilton), plain numpy."""
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _random_gt(n: int = 12, seed: int = 0):
    """Joints (n, 21, 3) and joint orientations (n, 21, 4) with every bone p_j - p_parent a fixed
    offset in the *parent's* frame, each joint's orientation random in every frame (so a bone is
    not fixed in its own joint's frame)."""
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 21, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    offsets = rng.normal(0, 200, (21, 3))
    p = np.zeros((n, 21, 3))
    for j, par in enumerate(skeleton.TC_PARENTS):
        if par >= 0:
            p[:, j] = p[:, par] + _qrot(q[:, par], np.broadcast_to(offsets[j], (n, 3)))
    return p, q


def test_gt_bones_are_checked_in_their_parents_frame():
    """gt_skel_gbl_ori.txt is consistent when every bone is constant in its parent joint's frame
    (TotalCapture's Vicon skeleton), however the joints themselves turn."""
    p, q = _random_gt()
    rep = doctor.SequenceReport(1, "x")
    assert doctor._gt_self_consistency(rep, p, q) is True
    assert rep.metrics["gt_dir_spread_median"] == pytest.approx(0.0, abs=1e-4)
    q2 = q.copy()
    q2[:, :, 1:] *= -1.0  # conjugated orientations: bones no longer fixed
    rep = doctor.SequenceReport(1, "x")
    assert doctor._gt_self_consistency(rep, p, q2) is False and "quaternion_order" in rep.codes("error")


@pytest.mark.parametrize(("spread", "ok"), [(14.0, True), (15.0, True), (15.5, False), (20.0, False)])
def test_gt_self_consistency_threshold_is_gt_dir_spread_deg(monkeypatch, spread, ok):
    """The GT check fails above gt_dir_spread_deg (15 deg), a tighter limit than the IMU one (25)."""
    monkeypatch.setattr(doctor, "_spread_deg", lambda local: spread)
    p, q = _random_gt(n=3)
    rep = doctor.SequenceReport(1, "x")
    assert doctor._gt_self_consistency(rep, p, q) is ok


def test_an_unreadable_matte_video_is_reported_once(root_of_test_sequences, tmp_path):
    """A matte video that cannot be opened is one ``unreadable`` error of its camera (from reading
    the streams); the reprojection check leaves that camera out instead of failing on it again,
    and still checks the others."""
    import shutil

    root = tmp_path / "tc"
    shutil.copytree(root_of_test_sequences, root)
    p = root / "mattes/S1/walking2/TC_S1_walking2_cam2.mp4"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 3])  # cut mid-file: the mp4 index is lost
    s = doctor.diagnose(root, sample_frames=2).sequence(1, "walking2")
    bad = [i for i in s.issues if i.code == "unreadable"]
    assert [(i.severity, i.stream) for i in bad] == [("error", "cam2")], bad
    assert "cam2" not in s.metrics["reprojection"] and "cam1" in s.metrics["reprojection"]
