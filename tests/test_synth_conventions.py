"""Tests of the synthetic TotalCapture generator (deepfuse.synth): the body's
proportions and kinematics, the motion's conventions (heading, gait, arms, knees), the virtual
IMUs' accelerometer / gyro / drift / bias against hand-computed references, the frame-partial
flags at the image border and the renderer's last pixel column.

References are independent of the generator: scipy rotations, closed-form kinematics
(a body translated with constant acceleration, a body spinning at a constant rate), or
properties stated in the module docstrings.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deepfuse import skeleton
from deepfuse.geometry import Camera
from deepfuse.synth import MatteNoise, _rot, body, imus, make_cameras, make_subjects, motion, pipeline, render

J = skeleton.TC_INDEX
#: canonical (z up) -> Vicon (y up): vicon = (x, z, -y)
M_C2V = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def sp(q_wxyz) -> Rotation:
    """scipy Rotation from w-first quaternions (any leading shape, flattened)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    return Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]])


def nominal(**kw) -> body.Subject:
    """The nominal 1.75 m subject (every factor 1), with some fields replaced."""
    base = dict(index=1, scale=1.0, torso_ratio=1.0, arm_ratio=1.0, leg_ratio=1.0, width=1.0, stride=1.0,
                arm_swing=1.0, speed=1.0)  # fmt: skip
    base.update(kw)
    return body.Subject(**base)


def rest_pose(subject: body.Subject, n: int = 1, root=(0.0, 0.0, 1000.0)):
    """Forward kinematics of the rest pose (every local rotation identity) for n frames."""
    loc = np.broadcast_to(np.eye(3), (n, 21, 3, 3)).copy()
    return body.forward_kinematics(subject, np.tile(root, (n, 1)), np.tile(body.REST_FRAME, (n, 1, 1)), loc)


# --- _rot ------------------------------------------------------------------------------------------
def test_random_rotation_quats_are_unit_with_non_negative_w():
    """random_rotation_quat's documented form: unit quaternions with w >= 0 (the wear offsets
    written to the calibration files come from it)."""
    q = _rot.random_rotation_quat(np.random.default_rng(3), 2000)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert (q[:, 0] >= 0).all()


# --- body ------------------------------------------------------------------------------------------
def test_proportion_factors_scale_the_documented_lengths():
    """torso_ratio lengthens the trunk (Hips -> Head), arm_ratio the arm (RightArm -> RightHand),
    leg_ratio the leg (RightUpLeg -> RightFoot), each by exactly its factor; width spreads the hips
    (hip joints) and the shoulders (shoulder -> arm joint) by its square root (Subject docstring)."""

    def dist(pos, a, b):
        return float(np.linalg.norm(pos[0, J[a]] - pos[0, J[b]]))

    p0, _ = rest_pose(nominal())
    for field, factor, (a, b) in (
        ("torso_ratio", 1.1, ("Hips", "Head")),
        ("arm_ratio", 1.07, ("RightArm", "RightHand")),
        ("leg_ratio", 0.94, ("RightUpLeg", "RightFoot")),
    ):
        p1, _ = rest_pose(nominal(**{field: factor}))
        assert dist(p1, a, b) == pytest.approx(factor * dist(p0, a, b), rel=1e-12), field
    p1, _ = rest_pose(nominal(width=1.21))
    for a, b in (("RightUpLeg", "LeftUpLeg"), ("RightArm", "RightShoulder"), ("LeftArm", "LeftShoulder")):
        lateral0 = abs(p0[0, J[a], 0] - p0[0, J[b], 0])
        lateral1 = abs(p1[0, J[a], 0] - p1[0, J[b], 0])
        assert lateral1 == pytest.approx(1.1 * lateral0, rel=1e-12), (a, b)


def test_forward_kinematics_composes_local_rotations_in_the_parent_frame():
    """forward_kinematics: rot_child = rot_parent @ local_child (a local rotation is relative to
    the parent's frame) and p_child = p_parent + rot_parent @ offset_child, checked against random
    scipy rotations for every joint."""
    s = make_subjects(0)[2]
    n = 3
    rng = np.random.default_rng(1)
    root_rot = Rotation.random(n, random_state=rng).as_matrix()
    local = Rotation.random(n * 21, random_state=rng).as_matrix().reshape(n, 21, 3, 3)
    root = rng.normal(0, 500, (n, 3))
    pos, rot = body.forward_kinematics(s, root, root_rot, local)
    off = body.joint_offsets(s)
    np.testing.assert_allclose(rot[:, 0], root_rot, atol=1e-12)
    for j in range(1, 21):
        par = skeleton.TC_PARENTS[j]
        np.testing.assert_allclose(np.transpose(rot[:, par], (0, 2, 1)) @ rot[:, j], local[:, j], atol=1e-9)
        np.testing.assert_allclose(pos[:, j], pos[:, par] + rot[:, par] @ off[j], atol=1e-9)


def test_standing_height_is_sole_to_top_of_head():
    """standing_height (docstring: sole to top of head, approximate) agrees within 3 % with the
    rest pose's extent from the lowest sole point to the top of the head capsule."""
    s = nominal()
    pos, rot = rest_pose(s)
    sole = body.sole_points(s, pos, rot)[0, :, 2].min()
    a, b, r = body.capsules(s, pos, rot)
    head = body.CAPSULE_NAMES.index("head")
    top = max(a[0, head, 2] + r[head, 0], b[0, head, 2] + r[head, 1])
    assert body.standing_height(s) == pytest.approx(top - sole, rel=0.03)


def test_capsule_radii_scale_with_width_and_size():
    """capsules: radii scale with the subject's size times its width (``Subject`` docstring:
    width multiplies body radii), every capsule by the same factor 1.21 * 1.05."""
    pos0, rot0 = rest_pose(nominal())
    _, _, r0 = body.capsules(nominal(), pos0, rot0)
    s = nominal(width=1.21, scale=1.05)
    pos1, rot1 = rest_pose(s)
    _, _, r1 = body.capsules(s, pos1, rot1)
    np.testing.assert_allclose(r1, 1.21 * 1.05 * r0, rtol=1e-12)


@pytest.mark.parametrize("name", ["L_UpArm", "R_UpArm", "L_LowArm", "R_LowArm", "L_UpLeg", "R_UpLeg", "L_LowLeg",
                                  "R_LowLeg"])  # fmt: skip
def test_limb_sensors_sit_along_their_bone(name):
    """sensor_mounts: a limb IMU lies between its joint and the child joint (a fraction of the
    joint -> child offset, plus a strap offset sideways): its position along the bone is 20-80 %
    of the bone's length and it is at most 100 mm from the bone's axis."""
    s = make_subjects(0)[1]
    i = skeleton.IMU_NAMES.index(name)
    joint = skeleton.IMU_JOINT[i]
    child = [j for j, p in enumerate(skeleton.TC_PARENTS) if p == joint]
    assert len(child) == 1
    bone = body.joint_offsets(s)[child[0]]  # in the joint's frame, as the mount
    m = body.sensor_mounts(s)[i]
    along = float(m @ bone) / float(bone @ bone)
    assert 0.2 <= along <= 0.8, along
    assert np.linalg.norm(m - along * bone) <= 100.0


# --- motion ----------------------------------------------------------------------------------------
def test_smooth_noise_has_unit_standard_deviation():
    """smooth_noise: Gaussian-filtered white noise of unit standard deviation (docstring), for
    short and long timescales."""
    rng = np.random.default_rng(0)
    for timescale in (0.1, 0.5):
        x = motion.smooth_noise(rng, 400_000, timescale)
        assert abs(float(x.mean())) < 0.05
        assert float(x.std()) == pytest.approx(1.0, abs=0.06), timescale


def test_sequence_kind_from_the_name():
    """sequence_kind: the style is the name's prefix (any case); anything else is freestyle."""
    assert motion.sequence_kind("rom1") == "rom"
    assert motion.sequence_kind("ROM3") == "rom"
    assert motion.sequence_kind("Walking2") == "walking"
    assert motion.sequence_kind("acting3") == "acting"
    assert motion.sequence_kind("freestyle1") == "freestyle"
    assert motion.sequence_kind("dance1") == "freestyle"
    s = make_subjects(0)[1]
    assert motion.generate_motion(s, "rom2", 10, np.random.default_rng(0)).kind == "rom"


@pytest.fixture(scope="module")
def walk():
    """(subject, motion) of 20 s of walking."""
    s = make_subjects(0)[1]
    return s, motion.generate_motion(s, "walking1", 1200, np.random.default_rng(4))


def _forward(m: motion.Motion) -> np.ndarray:
    """(N, 2) unit horizontal facing direction of the Hips frame (forward = -y of a joint frame)."""
    f = -m.rotations[:, J["Hips"], :2, 1]
    return f / np.linalg.norm(f, axis=1, keepdims=True)


def test_root_yaw_is_the_hips_facing_direction(walk):
    """Motion.root_yaw is the heading with facing direction (-sin, cos, 0) (Motion docstring):
    the Hips frame's horizontal forward axis points there (within the pelvis' own sway)."""
    _, m = walk
    want = np.stack([-np.sin(m.root_yaw), np.cos(m.root_yaw)], axis=1)
    cos = np.sum(_forward(m) * want, axis=1)
    assert np.ptp(np.unwrap(m.root_yaw)) > 1.0  # the walk turns, so a sign error shows
    assert cos.min() > math.cos(math.radians(20))


def test_speed_is_the_hips_horizontal_speed_in_m_per_s(walk):
    """Motion.speed (m/s) is the Hips' horizontal speed: |d(xy)/dt| of the positions (mm at
    60 Hz) / 1000, within 0.05 m/s away from the ends."""
    _, m = walk
    v = np.linalg.norm(np.gradient(m.positions[:, J["Hips"], :2], 1.0 / motion.FPS, axis=0), axis=1) / 1000.0
    assert v.max() > 0.8  # it walks
    np.testing.assert_allclose(m.speed[10:-10], v[10:-10], atol=0.05)


def test_walking_legs_swing_in_anti_phase(walk):
    """Gait: while walking, the right foot is ahead of the hips when the left one is behind
    (their forward offsets are strongly anti-correlated)."""
    _, m = walk
    f = _forward(m)
    walking = m.speed > 0.8
    assert walking.sum() > 300
    ahead = {}
    for side in ("Right", "Left"):
        d = m.positions[:, J[f"{side}Foot"], :2] - m.positions[:, J["Hips"], :2]
        ahead[side] = np.sum(d * f, axis=1)[walking]
    assert np.corrcoef(ahead["Right"], ahead["Left"])[0, 1] < -0.5


def test_relaxed_arms_hang_down(walk):
    """Base pose and gait: the arms hang beside the body (arm abduction about 8 degrees), so
    both hands are well below their shoulders (median over a walk more than 400 mm lower)."""
    _, m = walk
    for side in ("Right", "Left"):
        drop = m.positions[:, J[f"{side}Arm"], 2] - m.positions[:, J[f"{side}Hand"], 2]
        assert np.median(drop) > 400.0, side


def test_knees_flex_forward_while_walking(walk):
    """Knees bend (the shank folds behind the thigh) by more than 30 degrees in the swing phase
    of walking, and only in the anatomical direction."""
    _, m = walk
    f = _forward(m)
    for side in ("Right", "Left"):
        hip, knee, foot = (m.positions[:, J[f"{side}{n}"]] for n in ("UpLeg", "Leg", "Foot"))
        thigh, shank = knee - hip, foot - knee
        cos = np.sum(thigh * shank, axis=1) / np.linalg.norm(thigh, axis=1) / np.linalg.norm(shank, axis=1)
        flex = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        assert flex.max() > 30.0, side
        bent = flex > 20.0
        fwd_thigh = np.sum(thigh[:, :2] * f, axis=1) / np.linalg.norm(thigh, axis=1)
        fwd_shank = np.sum(shank[:, :2] * f, axis=1) / np.linalg.norm(shank, axis=1)
        assert (fwd_shank[bent] < fwd_thigh[bent]).all(), side


# --- IMUs ------------------------------------------------------------------------------------------
def _xsens_to_canonical(cal: imus.ImuCalibration) -> Rotation:
    """(13,) Xsens world -> canonical world: q_ref is Xsens -> Vicon, M_C2V^T Vicon -> canonical."""
    return Rotation.from_matrix(np.tile(M_C2V.T, (13, 1, 1))) * sp(cal.q_ref)


def test_accelerometer_of_a_body_under_constant_acceleration():
    """Noise-free accelerometer of a rigid body translated with a constant acceleration a (no
    rotation): in the Xsens world (through q_imu) every sensor reads a - g, i.e. the canonical
    (a_x, a_y, a_z + 9.81) m/s^2 rotated by the calibration's heading, at every frame: the
    second-order finite differences are exact for a quadratic path, the first and last frame
    included (first-order ones there read a / 2)."""
    s = make_subjects(0)[1]
    n = 40
    a = np.array([1.5, -0.8, 0.3])  # m/s^2, canonical
    t = np.arange(n) / motion.FPS
    root = np.array([100.0, -200.0, 1000.0]) + 1000.0 * 0.5 * a * t[:, None] ** 2
    loc = np.broadcast_to(np.eye(3), (n, 21, 3, 3)).copy()
    yaw = _rot.rz(np.full(n, 0.7))
    pos, rot = body.forward_kinematics(s, root, yaw @ body.REST_FRAME, loc)
    cal = imus.make_calibration(np.random.default_rng(5))
    d = imus.simulate_imus(s, pos, rot, cal, np.random.default_rng(1), imus.ImuNoise.none())
    f_xs = sp(d.q_imu).apply(d.acc.reshape(-1, 3)).reshape(n, 13, 3)
    want = _xsens_to_canonical(cal).inv().apply(a + [0.0, 0.0, imus.GRAVITY])  # (13, 3)
    np.testing.assert_allclose(f_xs, np.broadcast_to(want, (n, 13, 3)), atol=1e-6)


def test_gyro_of_a_body_spinning_about_the_vertical():
    """Noise-free gyro of a rigid body turning about the vertical at a rate that grows steadily,
    w(t) = 1.2 + 3 t rad/s: the angular velocity (0, 0, w(t)) of the Xsens world (its z is up like
    the canonical one) seen in each sensor's frame, R(q_imu)^T (0, 0, w(t)) rad/s, at every frame.
    The ends take second-order one-sided differences; first-order ones are off there by about
    3 rad/s^2 x dt / 4 = 0.0125 rad/s."""
    s = make_subjects(0)[1]
    n = 40
    w, alpha = 1.2, 3.0
    t = np.arange(n) / motion.FPS
    yaw = _rot.rz(w * t + 0.5 * alpha * t**2)
    loc = np.broadcast_to(np.eye(3), (n, 21, 3, 3)).copy()
    pos, rot = body.forward_kinematics(s, np.tile([0.0, 0.0, 1000.0], (n, 1)), yaw @ body.REST_FRAME, loc)
    cal = imus.make_calibration(np.random.default_rng(2))
    d = imus.simulate_imus(s, pos, rot, cal, np.random.default_rng(1), imus.ImuNoise.none())
    rate = np.repeat(w + alpha * t, 13)
    want = sp(d.q_imu).inv().apply(np.stack([0 * rate, 0 * rate, rate], axis=1)).reshape(n, 13, 3)
    np.testing.assert_allclose(d.gyro, want, atol=2e-3)


def _static(n: int = 120):
    s = make_subjects(0)[1]
    pos, rot = rest_pose(s, n)
    return s, pos, rot


def test_heading_drift_starts_at_zero_and_turns_about_the_vertical():
    """With heading drift as the only error: the calibration chain q_ref ⊗ q_imu ⊗ conj(q_bone_calib)
    is exact at the first frame (the drift is zero at the start), the reported orientation drifts
    later, and gravity read through it stays vertical at +9.81 (the drift is about the Xsens up
    axis, ImuNoise docstring)."""
    s, pos, rot = _static()
    cal = imus.make_calibration(np.random.default_rng(0))
    nz = dataclasses.replace(imus.ImuNoise.none(), drift_deg=20.0, drift_timescale_s=0.3)
    d = imus.simulate_imus(s, pos, rot, cal, np.random.default_rng(7), nz)
    n = pos.shape[0]
    chain = sp(np.repeat(cal.q_ref[None], n, 0)) * sp(d.q_imu) * sp(np.repeat(cal.q_bone_calib[None], n, 0)).inv()
    err = np.degrees((chain * sp(d.q_bone_true_vicon).inv()).magnitude()).reshape(n, 13)
    assert err[0].max() < 1e-6
    assert err.max() > 1.0  # it drifts
    f = sp(d.q_imu).apply(d.acc.reshape(-1, 3))
    np.testing.assert_allclose(f, np.tile([0.0, 0.0, imus.GRAVITY], (n * 13, 1)), atol=1e-6)


def test_accelerometer_bias_is_constant_per_sensor():
    """ImuNoise.accel_bias: a constant per-sensor bias: with it as the only error, the readings
    differ from the noise-free ones by the same nonzero vector in every frame."""
    s, pos, rot = _static(30)
    cal = imus.make_calibration(np.random.default_rng(0))
    clean = imus.simulate_imus(s, pos, rot, cal, np.random.default_rng(3), imus.ImuNoise.none())
    nz = dataclasses.replace(imus.ImuNoise.none(), accel_bias=0.5)
    biased = imus.simulate_imus(s, pos, rot, cal, np.random.default_rng(3), nz)
    diff = biased.acc - clean.acc
    np.testing.assert_allclose(diff, np.broadcast_to(diff[0], diff.shape), atol=1e-12)
    assert np.abs(diff[0]).max() > 0.05


# --- frame-partial flags and the renderer at the image border ----------------------------------------
def _point_at(cam: Camera, u: float, v: float, depth: float = 3000.0) -> np.ndarray:
    """World point (mm) that ``cam`` (no distortion) projects to pixel coordinates (u, v)."""
    ray = np.linalg.solve(cam.K, [u, v, 1.0])
    return cam.R.T @ (depth * ray - cam.t)


def test_partial_counts_joints_whose_pixel_is_outside_the_image():
    """_partial: a joint is out of a camera's image when its nearest pixel, floor(u + 0.5), is not
    in 0..W-1 x 0..H-1: u = W - 0.6 is in (pixel W - 1), u = W - 0.4 is out (pixel W), likewise
    for v and H, and -0.4 is in, -0.6 out."""
    cam = make_cameras(0, 1)[0].scaled(0.25)
    w, h = cam.image_size
    uv = [(w - 0.6, 10.0), (w - 0.4, 10.0), (10.0, h - 0.6), (10.0, h - 0.4), (-0.4, 10.0), (-0.6, 10.0)]
    joints = np.stack([_point_at(cam, u, v) for u, v in uv])[:, None, :]  # (6 frames, 1 joint, 3)
    got = pipeline._partial([cam], joints)  # (N, K)
    assert got[:, 0].tolist() == [0, 1, 0, 1, 0, 1]


def test_renderer_fills_the_last_column_and_row():
    """MatteRenderer: a clean disc centred on the image's last pixel column (and one on its last
    row) is foreground up to that column (row): the clipping to the image keeps the border pixels."""
    cam = make_cameras(0, 1)[0].scaled(0.25)
    w, h = cam.image_size
    rend = render.MatteRenderer([cam], np.random.default_rng(0), MatteNoise.none(), 0.25)
    depth = 4000.0
    rad_px = 6.0
    r = np.array([[rad_px * depth / cam.K[0, 0]] * 2])
    for u, v in ((w - 1.0, h / 2.0), (w / 2.0, h - 1.0)):
        p = _point_at(cam, u, v, depth)[None, None, :]
        img = rend.render(p, p, r)[0, 0]
        iu, iv = int(u), int(v)
        assert img[iv, iu] == 255
        assert img[iv, iu - 3] == 255 and img[iv - 3, iu] == 255


# --- writers and argument checks -------------------------------------------------------------------
@pytest.mark.parametrize("which", ["gyro", "mag"])
def test_write_sensors_refuses_an_aux_column_of_another_shape(tmp_path, which):
    """write_sensors: a gyro / mag array of another shape than acc (here 4 columns instead of 3,
    which would otherwise be written as an extra column) is an ArgumentError naming it, and no
    file is written."""
    from deepfuse.errors import ArgumentError
    from deepfuse.synth import writers

    n = 2
    q = np.tile([1.0, 0.0, 0.0, 0.0], (n, 13, 1))
    acc = np.zeros((n, 13, 3))
    ok = np.zeros((n, 13, 3))
    bad = np.zeros((n, 13, 4))
    kw = {"gyro": bad, "mag": ok} if which == "gyro" else {"gyro": ok, "mag": bad}
    path = tmp_path / "s1_x_Xsens_AuxFields.sensors"
    with pytest.raises(ArgumentError, match=which):
        writers.write_sensors(path, q, acc, **kw)
    assert not path.exists()


def test_render_scale_one_is_the_full_resolution():
    """check_render_scale takes (0, 1]: 1.0 (full 1920x1080 mattes) is valid, 0 and 1.01 are not."""
    from deepfuse.errors import ArgumentError

    assert pipeline.check_render_scale(1.0) == 1.0
    assert pipeline.check_render_scale(0.25) == 0.25
    for bad in (0.0, 1.01):
        with pytest.raises(ArgumentError, match="render_scale"):
            pipeline.check_render_scale(bad)


def test_matte_noise_fields_follow_the_frame_index_not_the_batch(tmp_path):
    """The noise fields of the mattes drift with the frame's index in the sequence (MatteRenderer
    ``frame0``): without the per-batch false-positive blobs, mattes rendered one frame per batch
    equal those rendered in one batch, frame by frame (lossless PNG)."""
    from PIL import Image

    from deepfuse.synth import generate

    noise = MatteNoise(blob_rate=0.0, drift_px=6.0)
    kw = dict(subjects=(4,), sequences=["walking2"], frames=4, render_scale=0.125, progress=False,
              matte_format="png", imu_noise=None, frame_mismatch=False, matte_noise=noise)  # fmt: skip
    generate(tmp_path / "a", chunk=4, **kw)
    generate(tmp_path / "b", chunk=1, **kw)
    folder = "mattes/S4/walking2/TC_S4_walking2_cam1"
    for i in range(4):
        a = np.asarray(Image.open(tmp_path / "a" / folder / f"{i:06d}.png"))
        b = np.asarray(Image.open(tmp_path / "b" / folder / f"{i:06d}.png"))
        assert a.max() == 255
        np.testing.assert_array_equal(a, b, err_msg=f"frame {i}")


def test_capsules_crossing_the_near_plane_are_skipped():
    """MatteRenderer: a capsule with an end closer than 100 mm to a camera's plane (here 50 mm in
    front, the other end 3 m away) is not drawn in that camera (the projection of a point near the
    camera plane is meaningless); the same capsule moved back is drawn."""
    cam = make_cameras(0, 1)[0].scaled(0.25)
    w, h = cam.image_size
    rend = render.MatteRenderer([cam], np.random.default_rng(0), MatteNoise.none(), 0.25)
    r = np.array([[40.0, 40.0]])
    far = _point_at(cam, w / 2, h / 2, 3000.0)
    near = _point_at(cam, w / 2 + 20, h / 2, 50.0)
    img = rend.render(near[None, None], far[None, None], r)[0, 0]
    assert img.max() == 0
    near_ok = _point_at(cam, w / 2 + 20, h / 2, 1500.0)
    assert rend.render(near_ok[None, None], far[None, None], r)[0, 0].max() == 255
