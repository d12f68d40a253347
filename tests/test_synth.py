"""Tests of the synthetic capture-studio generator (deepfuse.synth).

The written files are parsed back with small parsers written here (independent of the library's
reader), quaternion math is checked against scipy (x-y-z-w!), unit and axis conversions against
hand-computed numbers. A round trip through deepfuse.data.totalcapture runs where it exists.
"""

from __future__ import annotations

import filecmp
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deepfuse import skeleton
from deepfuse.geometry import Camera
from deepfuse.synth import MatteNoise, _rot, body, generate, make_cameras, make_subjects, motion, render, resolve_jobs

SUBJECTS = (1, 4)
SEQS = ("walking1", "acting3")
FRAMES = 40
M_C2V = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # vicon = (x, z, -y)


# --- independent parsers ------------------------------------------------------------------------
def parse_calibration(path: Path) -> list[dict]:
    lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    ncam, order = int(lines[0][0]), int(lines[0][1])
    cams, i = [], 1
    for _ in range(ncam):
        bounds = [int(v) for v in lines[i]]
        fx, fy, cx, cy = (float(v) for v in lines[i + 1])
        dist = [float(v) for v in lines[i + 2]]
        assert len(dist) == order
        R = np.array([[float(v) for v in lines[i + 3 + r]] for r in range(3)])
        t = np.array([float(v) for v in lines[i + 6]])
        cams.append({"bounds": bounds, "f": (fx, fy), "c": (cx, cy), "dist": dist, "R": R, "t": t})
        i += 7
    assert i == len(lines)
    return cams


def parse_gt(path: Path, width: int) -> np.ndarray:
    text = path.read_text()
    lines = text.split("\n")
    assert lines[0] == "\t".join(skeleton.TC_JOINTS) + "\t"
    assert lines[-1] == ""
    rows = []
    for ln in lines[1:-1]:
        assert ln.endswith("\t")
        fields = ln[:-1].split("\t")
        assert len(fields) == 21
        rows.append([[float(v) for v in f.split(" ")] for f in fields])
    arr = np.array(rows)
    assert arr.shape[1:] == (21, width)
    return arr


def parse_sensors(path: Path) -> np.ndarray:
    """-> (N, 13, 7) qw qx qy qz ax ay az in IMU_NAMES order."""
    lines = path.read_text().split("\n")
    ns, nf = (int(v) for v in lines[0].split("\t"))
    assert ns == 13
    out = np.zeros((nf, ns, 7))
    i = 1
    for f in range(nf):
        assert lines[i] == str(f + 1)
        i += 1
        for s in range(ns):
            tok = lines[i].split("\t")
            assert tok[0] == skeleton.IMU_NAMES[s] and len(tok) == 8
            out[f, s] = [float(v) for v in tok[1:]]
            i += 1
    assert lines[i:] == [""]
    return out


def parse_imu_calib(path: Path) -> np.ndarray:
    """-> (13, 4) x y z w, in file order (checked to be IMU_NAMES)."""
    lines = [ln for ln in path.read_text().split("\n") if ln]
    assert lines[0] == "13"
    out = []
    for name, ln in zip(skeleton.IMU_NAMES, lines[1:]):
        tok = ln.split()
        assert tok[0] == name and len(tok) == 5
        out.append([float(v) for v in tok[1:]])
    return np.array(out)


def decode_video(path: Path) -> np.ndarray:
    import av

    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="gray") for f in c.decode(video=0)])


def sp(q_wxyz: np.ndarray) -> Rotation:
    """scipy Rotation from w-first quaternions."""
    q = np.asarray(q_wxyz)
    return Rotation.from_quat(q.reshape(-1, 4)[:, [1, 2, 3, 0]])


# --- fixtures ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "tc"
    summary = generate(out, subjects=SUBJECTS, sequences=list(SEQS), frames=FRAMES, seed=7, progress=False, workers=1)
    assert len(summary["sequences"]) == 4
    return out


def truth(root: Path, s: int, seq: str) -> dict:
    with np.load(root / "_synth_truth" / f"S{s}" / f"{seq}.npz") as d:
        return {k: d[k] for k in d.files}


# --- pure parts ------------------------------------------------------------------------------------------
def test_rotation_helpers_match_scipy():
    rng = np.random.default_rng(0)
    ang = rng.uniform(-3, 3, 50)
    for f, ax in ((_rot.rx, "x"), (_rot.ry, "y"), (_rot.rz, "z")):
        np.testing.assert_allclose(f(ang), Rotation.from_euler(ax, ang[:, None]).as_matrix(), atol=1e-12)
    rv = rng.normal(size=(50, 3))
    q = _rot.quat_from_rotvec(rv)
    np.testing.assert_allclose(sp(q).as_matrix(), Rotation.from_rotvec(rv).as_matrix(), atol=1e-12)
    # canonical -> vicon: (x, y, z) -> (x, z, -y); its quaternion agrees
    np.testing.assert_allclose(_rot.CANON_TO_VICON @ [1.0, 2.0, 3.0], [1.0, 3.0, -2.0])
    np.testing.assert_allclose(sp(_rot.Q_CANON_TO_VICON).as_matrix()[0], _rot.CANON_TO_VICON, atol=1e-15)
    # continuity: sign flips removed
    qs = _rot.random_rotation_quat(rng, 1)[0] * np.array([[1], [-1], [1], [-1]])
    c = _rot.make_continuous(qs)
    assert np.all(np.sum(c[1:] * c[:-1], axis=-1) > 0)


def test_subject_table_deterministic_and_varied():
    a = make_subjects(0)
    b = make_subjects(0)
    assert a == b and sorted(a) == [1, 2, 3, 4, 5]
    assert make_subjects(0, [4])[4] == a[4]  # a subject does not depend on the others requested
    assert make_subjects(1)[1] != a[1]
    heights = [body.standing_height(s) for s in a.values()]
    assert all(1450 < h < 2050 for h in heights)
    assert max(heights) - min(heights) > 50
    widths = [s.width for s in a.values()]
    assert max(widths) - min(widths) > 0.05


def test_rest_pose_frame_convention():
    """Rest pose: facing +y, x = subject's right, y = back, z = down in every joint frame."""
    s = make_subjects(0)[1]
    n = 1
    loc = np.broadcast_to(np.eye(3), (n, 21, 3, 3)).copy()
    pos, rot = body.forward_kinematics(s, np.zeros((n, 3)), body.REST_FRAME[None], loc)
    J = skeleton.TC_INDEX
    assert pos[0, J["RightHand"], 0] > 500 and pos[0, J["LeftHand"], 0] < -500  # T-pose, right = +x
    assert pos[0, J["Head"], 2] > 400 and pos[0, J["RightFoot"], 2] < -700  # up = +z
    np.testing.assert_allclose(rot[0, 5], np.diag([1.0, -1.0, -1.0]))
    facing = -rot[0, 0][:, 1]  # forward = -y of the body frame
    np.testing.assert_allclose(facing, [0.0, 1.0, 0.0])


@pytest.mark.parametrize("seq", ["rom1", "walking2", "freestyle1", "acting2"])
def test_motion_bone_directions_constant(seq):
    s = make_subjects(3)[2]
    m = motion.generate_motion(s, seq, 240, np.random.default_rng(5))
    p, R = m.positions, m.rotations
    off = body.joint_offsets(s)
    for j in range(1, 21):
        par = skeleton.TC_PARENTS[j]
        local = np.einsum("nji,nj->ni", R[:, par], p[:, j] - p[:, par])
        np.testing.assert_allclose(local, np.broadcast_to(off[j], local.shape), atol=1e-6)
    # the IMU bones' directions equal the shared table (docs/conventions.md); the head ray
    # (Neck -> Head) is seen in the Head's frame, which nods relative to the neck: approximate
    for b, (st, en, jt) in enumerate(zip(skeleton.IMU_BONE_START, skeleton.IMU_BONE_END, skeleton.IMU_JOINT)):
        if en < 0:
            continue
        d = np.einsum("nji,nj->ni", R[:, jt], p[:, en] - p[:, st])
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        if skeleton.IMU_NAMES[b] == "Head":
            assert np.degrees(np.arccos(np.clip(d @ skeleton.IMU_BONE_DIRECTION[b], -1, 1))).max() < 25
        else:
            np.testing.assert_allclose(d, np.broadcast_to(skeleton.IMU_BONE_DIRECTION[b], d.shape), atol=1e-9)
    # rotations are proper
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)


def test_motion_smooth_plausible_and_seeded():
    s = make_subjects(0)[1]
    m = motion.generate_motion(s, "freestyle2", 900, np.random.default_rng(1))
    p = m.positions
    v = np.linalg.norm(np.diff(p, axis=0), axis=-1) * motion.FPS / 1000.0
    assert v.max() < 12.0  # m/s, no jumps
    assert np.abs(p[..., :2]).max() < 3200 and p[..., 2].min() > 0
    soles = body.sole_points(s, p, m.rotations)[..., 2].min(axis=1)
    assert np.abs(soles).max() < 40  # a foot stays on the floor
    assert p[:, 0, 2].max() - p[:, 0, 2].min() > 50  # hips move up and down (crouch / gait)
    m2 = motion.generate_motion(s, "freestyle2", 900, np.random.default_rng(1))
    assert np.array_equal(m2.positions, p)
    w = motion.generate_motion(s, "walking1", 900, np.random.default_rng(2))
    path = w.positions[:, 0, :2]
    assert np.ptp(path[:, 0]) + np.ptp(path[:, 1]) > 1500  # walks across the area
    assert np.ptp(np.unwrap(w.root_yaw)) > 1.0  # and turns


def test_renderer_sphere_area_and_centre():
    cam = make_cameras(0)[0].scaled(0.25)
    centre = cam.center + 4000.0 * cam.R[2]  # 4 m straight ahead
    a = centre[None, None, :]
    r = np.array([[150.0, 150.0]])
    rend = render.MatteRenderer([cam], np.random.default_rng(0), MatteNoise.none(), 0.25)
    img = rend.render(a, a, r)[0, 0]
    rho = cam.K[0, 0] * 150.0 / 4000.0
    area = (img > 0).sum()
    assert abs(area - math.pi * rho * rho) / (math.pi * rho * rho) < 0.1
    (px, vis) = cam.pixels(centre[None])
    assert vis[0] and img[px[0, 1], px[0, 0]] == 255
    assert set(np.unique(img)) <= {0, 255}


def test_resolve_jobs_presets():
    jobs = resolve_jobs((1, 2, 3, 4, 5), "demo")
    by = {}
    for j in jobs:
        by.setdefault(j.subject, []).append(j.sequence)
    assert set(by[4]) == set(by[5]) == {"walking2", "freestyle3", "acting3"}
    assert {"rom1", "walking1", "walking2"} <= set(by[1])
    assert all(j.split == ("test" if j.sequence in ("walking2", "freestyle3", "acting3") else "train") for j in jobs)
    full = resolve_jobs((1, 4), "full", frames=10)
    assert len(full) == 9 + 3 + 3 and all(j.frames == 10 for j in full)
    with pytest.raises(ValueError):
        resolve_jobs((), "demo")
    with pytest.raises(ValueError):
        resolve_jobs((1,), ["bad/name"])


# --- the written files ------------------------------------------------------------------------------------
def test_layout(dataset):
    assert (dataset / "calibration.cal").is_file()
    for s in SUBJECTS:
        for q in SEQS:
            assert (dataset / "imu" / f"s{s}" / f"s{s}_{q}_Xsens.sensors").is_file()
            assert (dataset / "imu" / f"s{s}" / f"s{s}_{q}_calib_imu_ref.txt").is_file()
            assert (dataset / "imu" / f"s{s}" / f"s{s}_{q}_calib_imu_bone.txt").is_file()
            assert (dataset / "vicon" / f"S{s}" / q / "gt_skel_gbl_pos.txt").is_file()
            assert (dataset / "vicon" / f"S{s}" / q / "gt_skel_gbl_ori.txt").is_file()
            for k in range(1, 9):
                assert (dataset / "mattes" / f"S{s}" / q / f"TC_S{s}_{q}_cam{k}.mp4").is_file()
    info = json.loads((dataset / "_synth_truth" / "generation.json").read_text())
    assert info["seed"] == 7 and len(info["sequences"]) == 4
    assert not list(dataset.rglob("*.tmp*"))


def test_calibration_file(dataset):
    cams = parse_calibration(dataset / "calibration.cal")
    assert len(cams) == 8
    tr = truth(dataset, 1, "walking1")
    ref = [Camera.from_dict(d) for d in json.loads(str(tr["cameras"]))]
    full = make_cameras(7)
    for c, cam, cf in zip(cams, ref, full):
        assert c["bounds"] == [0, 269, 0, 479]
        assert 240 <= c["f"][0] <= 280  # fx 1000-1100 at 1920 wide, scaled by 0.25
        np.testing.assert_allclose(c["f"], [cf.K[0, 0] * 0.25, cf.K[1, 1] * 0.25], atol=1e-5)
        np.testing.assert_allclose(
            c["c"], [0.25 * (cf.K[0, 2] + 0.5) - 0.5, 0.25 * (cf.K[1, 2] + 0.5) - 0.5], atol=1e-5
        )
        # hand-computed: canonical point (100, 200, 300) mm is Vicon (0.1, 0.3, -0.2) m
        pc = np.array([100.0, 200.0, 300.0])
        pv_m = np.array([0.1, 0.3, -0.2])
        x_file = c["R"] @ pv_m + c["t"]  # metres
        np.testing.assert_allclose(x_file * 1000.0, cam.R @ pc + cam.t, atol=1e-3)
        # the camera sits ~2.3-2.7 m high: Vicon y of the centre
        centre_v = -c["R"].T @ c["t"]
        assert 2.2 < centre_v[1] < 2.8
        assert np.linalg.norm(centre_v[[0, 2]]) > 3.5


@pytest.mark.parametrize("s,seq", [(1, "walking1"), (4, "acting3")])
def test_vicon_files_units_and_axes(dataset, s, seq):
    tr = truth(dataset, s, seq)
    pos = parse_gt(dataset / "vicon" / f"S{s}" / seq / "gt_skel_gbl_pos.txt", 3)
    ori = parse_gt(dataset / "vicon" / f"S{s}" / seq / "gt_skel_gbl_ori.txt", 4)
    nv = int(tr["num_frames"][0])
    assert pos.shape[0] == ori.shape[0] == nv and FRAMES <= nv <= FRAMES + 3
    # hand conversion of one joint: canonical mm (x, y, z) -> vicon inches (x, z, -y) / 25.4
    x, y, z = tr["joints"][3, 0]
    np.testing.assert_allclose(pos[3, 0], [x / 25.4, z / 25.4, -y / 25.4], atol=2e-6)
    np.testing.assert_allclose(pos @ M_C2V * 25.4, tr["joints"][:nv], atol=1e-4)  # M^T undoes it
    # Vicon y is up: heads are above feet by > 1 m
    assert np.all(pos[:, 6, 1] - pos[:, 20, 1] > 1000 / 25.4)
    # orientations: x y z w, joint-local to Vicon world
    q_v = sp(ori[..., [3, 0, 1, 2]])
    q_c = Rotation.from_matrix(M_C2V.T) * q_v
    np.testing.assert_allclose(q_c.as_matrix(), sp(tr["joint_quats"][:nv]).as_matrix(), atol=1e-6)
    # bone-direction property from the files alone: R^T (p_child - p_parent) constant
    Rv = q_v.as_matrix().reshape(nv, 21, 3, 3)
    for j in range(1, 21):
        par = skeleton.TC_PARENTS[j]
        local = np.einsum("nji,nj->ni", Rv[:, par], pos[:, j] - pos[:, par])
        assert np.abs(local - local.mean(axis=0)).max() < 1e-3  # inches (file rounding)
    np.testing.assert_allclose(np.linalg.norm(ori, axis=-1), 1.0, atol=1e-6)


@pytest.mark.parametrize("s,seq", [(1, "walking1"), (4, "acting3")])
def test_imu_files_chain_matches_truth(dataset, s, seq):
    tr = truth(dataset, s, seq)
    d = dataset / "imu" / f"s{s}"
    sens = parse_sensors(d / f"s{s}_{seq}_Xsens.sensors")
    ref = parse_imu_calib(d / f"s{s}_{seq}_calib_imu_ref.txt")  # x y z w
    bone = parse_imu_calib(d / f"s{s}_{seq}_calib_imu_bone.txt")
    ni = int(tr["num_frames"][1])
    assert sens.shape[0] == ni
    np.testing.assert_allclose(ref[:, [3, 0, 1, 2]], tr["q_ref"], atol=1e-7)
    np.testing.assert_allclose(bone[:, [3, 0, 1, 2]], tr["q_bone_calib"], atol=1e-7)
    q_imu = sens[..., :4]
    np.testing.assert_allclose(np.linalg.norm(q_imu, axis=-1), 1.0, atol=1e-5)
    # q_bone_world = q_ref ⊗ q_imu ⊗ conj(q_bone_calib) in scipy (x-y-z-w) algebra
    r_ref = Rotation.from_quat(np.tile(ref, (ni, 1)))
    r_imu = Rotation.from_quat(q_imu.reshape(-1, 4)[:, [1, 2, 3, 0]])
    r_cal = Rotation.from_quat(np.tile(bone, (ni, 1)))
    r_bone = r_ref * r_imu * r_cal.inv()
    r_true = sp(tr["bone_quats_vicon"][:ni])
    err = np.degrees((r_bone * r_true.inv()).magnitude())
    assert np.median(err) < 3.0 and err.max() < 10.0
    assert err.max() > 0.05  # there is noise
    # Vicon -> canonical agrees with the canonical truth
    r_canon = Rotation.from_matrix(np.tile(M_C2V.T, (ni * 13, 1, 1))) * r_true
    np.testing.assert_allclose(r_canon.as_matrix(), sp(tr["bone_quats"][:ni]).as_matrix(), atol=1e-9)
    # accelerometer: specific force, gravity along +z (up) of the z-up Xsens world
    f_world = r_imu.apply(sens[..., 4:].reshape(-1, 3)).reshape(ni, 13, 3)
    g = f_world.mean(axis=0)
    np.testing.assert_allclose(g[:, 2], 9.81, atol=0.6)
    # horizontal: the mean specific force is the mean acceleration, |v_end - v_start| / T of the
    # body (the Xsens heading differs from Vicon's, norms do not); pelvis sensor vs hips joint
    hips = tr["joints"][:ni, 0, :2] / 1000.0
    v = np.gradient(hips, 1 / 60.0, axis=0)
    dv = np.linalg.norm(v[-3] - v[2]) / ((ni - 5) / 60.0)
    pelvis = skeleton.IMU_NAMES.index("Pelvis")
    f_h = f_world[2:-3, pelvis, :2].mean(axis=0)
    assert abs(np.linalg.norm(f_h) - dv) < 0.35


def test_imu_gravity_direction_with_truth(dataset):
    """acc = R_sensor^T (a - g) with g = (0, 0, -9.81) in the Xsens world; check one static-ish case by hand."""
    from deepfuse.synth import imus

    s = make_subjects(0)[1]
    n = 5
    loc = np.broadcast_to(np.eye(3), (n, 21, 3, 3)).copy()
    pos, rot = body.forward_kinematics(s, np.tile([0.0, 0.0, 1000.0], (n, 1)), np.tile(body.REST_FRAME, (n, 1, 1)), loc)
    cal = imus.make_calibration(np.random.default_rng(0))
    data = imus.simulate_imus(s, pos, rot, cal, np.random.default_rng(1), imus.ImuNoise.none())
    # sensor frame -> Xsens world with the (noise-free) q_imu gives exactly +9.81 up
    f = sp(data.q_imu).apply(data.acc.reshape(-1, 3))
    np.testing.assert_allclose(f, np.tile([0.0, 0.0, 9.81], (n * 13, 1)), atol=1e-9)
    # the noise-free chain is exact
    qb = sp(cal.q_ref[None].repeat(n, 0)) * sp(data.q_imu) * sp(cal.q_bone_calib[None].repeat(n, 0)).inv()
    np.testing.assert_allclose(qb.as_matrix(), sp(data.q_bone_true_vicon).as_matrix(), atol=1e-9)


def test_mattes_foreground_at_joints(dataset):
    hits = total = 0
    fg_frac = []
    for s in SUBJECTS:
        for seq in SEQS:
            tr = truth(dataset, s, seq)
            cams = [Camera.from_dict(c) for c in json.loads(str(tr["cameras"]))]
            nm = int(tr["num_frames"][2])
            for k, cam in enumerate(cams):
                m = decode_video(dataset / "mattes" / f"S{s}" / seq / f"TC_S{s}_{seq}_cam{k + 1}.mp4")
                assert m.shape == (nm, 270, 480) and m.dtype == np.uint8
                px, vis = cam.pixels(tr["joints"][:nm])
                val = m[np.arange(nm)[:, None], px[..., 1], px[..., 0]]
                hits += int(((val >= 128) & vis).sum())
                total += int(vis.sum())
                fg_frac.append(float((m >= 128).mean()))
                # partial flags agree with the projection
                np.testing.assert_array_equal((~vis).sum(axis=1), tr["joints_out"][:nm, k])
    assert total > 1000
    assert hits / total >= 0.95, hits / total
    assert 0.002 < np.mean(fg_frac) < 0.1


def test_determinism_and_independence(dataset, tmp_path):
    """Same seed -> byte-identical text files, whatever else is generated alongside."""
    out = tmp_path / "again"
    generate(out, subjects=(4,), sequences=["acting3"], frames=FRAMES, seed=7, progress=False)
    rels = [
        "calibration.cal",
        "imu/s4/s4_acting3_Xsens.sensors",
        "imu/s4/s4_acting3_calib_imu_ref.txt",
        "imu/s4/s4_acting3_calib_imu_bone.txt",
        "vicon/S4/acting3/gt_skel_gbl_pos.txt",
        "vicon/S4/acting3/gt_skel_gbl_ori.txt",
    ]
    for r in rels:
        assert filecmp.cmp(dataset / r, out / r, shallow=False), r
    other = tmp_path / "other"
    generate(other, subjects=(4,), sequences=["acting3"], frames=FRAMES, seed=8, progress=False, matte_format="png")
    assert not filecmp.cmp(dataset / rels[1], other / rels[1], shallow=False)


def test_png_mattes_and_clean_option(tmp_path):
    out = tmp_path / "png"
    summary = generate(out, subjects=(2,), sequences=["rom1"], frames=6, seed=1, progress=False, matte_format="png",
                       matte_noise=None, imu_noise=None, frame_mismatch=False)  # fmt: skip
    assert summary["frames"] == 6 and summary["images"] == 48
    from PIL import Image

    for k in range(1, 9):
        folder = out / "mattes" / "S2" / "rom1" / f"TC_S2_rom1_cam{k}"
        files = sorted(folder.iterdir())
        assert [f.name for f in files] == [f"{i:06d}.png" for i in range(6)]
        img = np.asarray(Image.open(files[0]))
        assert img.shape == (270, 480) and set(np.unique(img)) <= {0, 255} and img.max() == 255
    tr = truth(out, 2, "rom1")
    assert list(tr["num_frames"]) == [6, 6, 6]
    sens = parse_sensors(out / "imu" / "s2" / "s2_rom1_Xsens.sensors")
    r = Rotation.from_quat(np.tile(parse_imu_calib(out / "imu/s2/s2_rom1_calib_imu_ref.txt"), (6, 1)))
    rb = Rotation.from_quat(np.tile(parse_imu_calib(out / "imu/s2/s2_rom1_calib_imu_bone.txt"), (6, 1)))
    est = r * Rotation.from_quat(sens[..., :4].reshape(-1, 4)[:, [1, 2, 3, 0]]) * rb.inv()
    err = np.degrees((est * sp(tr["bone_quats_vicon"]).inv()).magnitude())
    assert err.max() < 0.01  # clean: exact up to file rounding


def test_cli(tmp_path, capsys):
    import argparse

    from deepfuse.synth import cli

    p = argparse.ArgumentParser()
    cli.configure_parser(p)
    args = p.parse_args([str(tmp_path / "c"), "--subjects", "5", "--sequences", "walking2", "--frames", "4", "--format", "png", "--no-progress", "--workers", "1"])  # fmt: skip
    assert cli.run_cli(args) == 0
    assert re.search(r"^wrote 1 sequence, \d+ frames, 48 mattes to .*, 1 worker; ", capsys.readouterr().out)
    assert (tmp_path / "c" / "vicon" / "S5" / "walking2" / "gt_skel_gbl_pos.txt").is_file()
    bad = p.parse_args([str(tmp_path / "d"), "--frames", "0", "--no-progress"])
    assert cli.run_cli(bad) == 2


def test_reader_round_trip(dataset):
    from deepfuse.data import totalcapture as tc

    ds = tc.TotalCapture(dataset)
    assert set(ds.sequences()) >= {(s, q) for s in SUBJECTS for q in SEQS}
    cams = ds.cameras
    tr = truth(dataset, 1, "walking1")
    ref = [Camera.from_dict(c) for c in json.loads(str(tr["cameras"]))]
    for a, b in zip(cams, ref):
        assert a.image_size == b.image_size
        np.testing.assert_allclose(a.K, b.K, atol=1e-5)
        np.testing.assert_allclose(a.R, b.R, atol=1e-8)
        np.testing.assert_allclose(a.t, b.t, atol=1e-4)
    seq = ds.open(1, "walking1")
    n = len(seq)
    assert n == int(tr["num_frames"].min())
    np.testing.assert_allclose(seq.joints, tr["joints"][:n], atol=1e-3)
    bq = seq.bone_quats
    err = np.degrees((sp(bq) * sp(tr["bone_quats"][:n]).inv()).magnitude())
    assert np.median(err) < 3.0 and err.max() < 10.0  # the reader's chain agrees with the truth
    np.testing.assert_allclose(sp(seq.joint_quats).as_matrix(), sp(tr["joint_quats"][:n]).as_matrix(), atol=1e-6)
    m = seq.mattes(5)
    assert len(m) == 8 and all(np.asarray(x).shape == (270, 480) for x in m)


def test_aux_fields_gyro(tmp_path):
    """AuxFields: name + q(4) + acc(3) + gyro(3) + mag(3); gyro = body-frame angular velocity;
    clean magnetometer = the Earth field seen through the written orientation (file rounding)."""
    out = tmp_path / "aux"
    generate(out, subjects=(3,), sequences=["freestyle1"], frames=30, seed=2, progress=False, matte_format="png",
             imu_noise=None, aux_fields=True, frame_mismatch=False)  # fmt: skip
    # the official archive's place and name (gyro_mag/s{N}/{Seq}_...), not beside the plain file
    assert not (out / "imu/s3/s3_freestyle1_Xsens_AuxFields.sensors").exists()
    lines = (out / "gyro_mag/s3/Freestyle1_Xsens_AuxFields.sensors").read_text().split("\n")
    assert lines[0] == "13\t30" and lines[1] == "1"
    rows = np.array([[float(v) for v in ln.split("\t")[1:]] for ln in lines[2:] if "\t" in ln]).reshape(30, 13, 13)
    q = rows[..., :4]
    gyro = rows[..., 7:10]
    # independent: relative rotation between frames i-1 and i+1 in the body frame / (2 dt)
    r = sp(q)
    r = (
        Rotation.from_quat(r.as_quat().reshape(30, 13, 4)[1:].reshape(-1, 4)),
        Rotation.from_quat(r.as_quat().reshape(30, 13, 4)[:-1].reshape(-1, 4)),
    )
    w = (r[1].inv() * r[0]).as_rotvec().reshape(29, 13, 3) * 60.0  # between consecutive frames
    mid = 0.5 * (gyro[1:] + gyro[:-1])
    # the clip turns slowly (median |w| ~0.02 rad/s), so the bound must be far below |w| to tell a
    # gyro in the world frame or of the opposite sign from the right one (measured: ~8e-5 rad/s)
    assert np.median(np.linalg.norm(w, axis=-1)) > 0.01
    assert np.median(np.linalg.norm(mid[2:-2] - w[2:-2], axis=-1)) < 1e-3 * max(
        1.0, np.median(np.linalg.norm(w, axis=-1))
    )
    # unit field, 66.5 degrees below the horizontal, towards Xsens +x (north): R(q)^T m_world
    m_world = np.array([math.cos(math.radians(66.5)), 0.0, -math.sin(math.radians(66.5))])
    want = sp(q).inv().apply(m_world).reshape(30, 13, 3)
    np.testing.assert_allclose(rows[..., 10:], want, atol=2e-5)


def test_generate_rejects_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="matte_format"):
        generate(tmp_path / "x", subjects=(1,), sequences=["rom1"], frames=2, matte_format="avi", progress=False)
    with pytest.raises(ValueError, match="render_scale"):
        generate(tmp_path / "x", subjects=(1,), sequences=["rom1"], frames=2, render_scale=0, progress=False)
    with pytest.raises(ValueError, match="subject"):
        generate(tmp_path / "x", subjects=(0,), sequences=["rom1"], frames=2, progress=False)
