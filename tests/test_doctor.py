"""deepfuse doctor: a clean small tree passes; planted faults (truncated matte video, swapped
quaternion order, metres instead of inches, missing camera) are each flagged.

The tree is built here (``build_tree``) in the exact TotalCapture formats: a 21-joint skeleton
with Vicon bone frames walking a circle, 8 studio cameras, capsule-ish mattes rendered at 96x72
and encoded with PyAV, and virtual IMUs consistent with the ground truth through random
``q_ref`` / ``q_bone_calib``. When the synthetic generator exists it is exercised too.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from deepfuse import skeleton
from deepfuse.data import doctor
from deepfuse.data.totalcapture import Q_VICON_TO_CANON, VICON_TO_CANON, TotalCapture
from deepfuse.geometry import Camera
from reference import hamilton

# Plain numpy quaternion helpers for building fixtures (w-first, Hamilton), independent of the library.
_qmul = hamilton


def _qconj(q):
    return np.asarray(q, dtype=np.float64) * np.array([1.0, -1.0, -1.0, -1.0])


def _qrotate(q, v):
    q = np.asarray(q, dtype=np.float64)
    v = np.asarray(v, dtype=np.float64)
    w, u = q[..., :1], q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


N_FRAMES = 60
W, H, F = 96, 72, 90.0

# joint offsets in the parent's frame (mm; Vicon bone frames: x right, y back, z down)
_OFFSETS = {
    "Spine": (0, 0, -90), "Spine1": (0, 0, -100), "Spine2": (0, 0, -100), "Spine3": (0, 0, -100),
    "Neck": (0, 0, -150), "Head": (0, 0, -110),
    "RightShoulder": (25, 0, -110), "RightArm": (150, 0, 0), "RightForeArm": (290, 0, 0), "RightHand": (250, 0, 0),
    "LeftShoulder": (-25, 0, -110), "LeftArm": (-150, 0, 0), "LeftForeArm": (-290, 0, 0), "LeftHand": (-250, 0, 0),
    "RightUpLeg": (90, 0, 70), "RightLeg": (0, 0, 420), "RightFoot": (0, 0, 405),
    "LeftUpLeg": (-90, 0, 70), "LeftLeg": (0, 0, 420), "LeftFoot": (0, 0, 405),
}  # fmt: skip
B0 = np.diag([1.0, -1.0, -1.0])  # rest joint frame in the canonical world: faces +y


def _qaxis(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    angle = np.asarray(angle, float)[..., None]
    return np.concatenate([np.cos(angle / 2), np.sin(angle / 2) * axis], axis=-1)


def _qfrom_matrix(m: np.ndarray) -> np.ndarray:
    w = math.sqrt(max(0.0, 1 + m[0, 0] + m[1, 1] + m[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + m[0, 0] - m[1, 1] - m[2, 2])) / 2, m[2, 1] - m[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] + m[1, 1] - m[2, 2])) / 2, m[0, 2] - m[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - m[0, 0] - m[1, 1] + m[2, 2])) / 2, m[1, 0] - m[0, 1])
    return np.array([w, x, y, z])


def _motion(n: int, phase: float) -> tuple[np.ndarray, np.ndarray]:
    """Canonical joints (n, 21, 3) mm and orientations (n, 21, 4): walking a circle, swinging limbs."""
    t = np.arange(n) / 60.0
    ang = phase + 0.9 * t
    J = skeleton.TC_INDEX
    local = np.tile(np.array([1.0, 0, 0, 0]), (n, 21, 1))
    yaw = ang + math.pi / 2  # face along the circle
    local[:, 0] = _qmul(_qaxis([0, 0, 1], yaw), np.tile(_qfrom_matrix(B0), (n, 1)))
    s = np.sin(2 * math.pi * 1.3 * t)
    for name, axis, amp in (
        ("RightUpLeg", [1, 0, 0], 0.5), ("LeftUpLeg", [1, 0, 0], -0.5), ("RightLeg", [1, 0, 0], -0.4),
        ("LeftLeg", [1, 0, 0], 0.4), ("RightArm", [0, 0, 1], 0.8), ("LeftArm", [0, 0, 1], 0.8),
        ("RightForeArm", [0, 1, 0], 0.6), ("LeftForeArm", [0, 1, 0], -0.6), ("Spine1", [0, 1, 0], 0.2),
        ("Head", [0, 0, 1], 0.4), ("RightFoot", [1, 0, 0], 0.3), ("LeftFoot", [1, 0, 0], -0.3),
    ):  # fmt: skip
        local[:, J[name]] = _qaxis(axis, amp * s + 0.3 * amp * np.cos(3.1 * t))
    q = np.zeros((n, 21, 4))
    p = np.zeros((n, 21, 3))
    p[:, 0] = np.stack([900 * np.cos(ang), 900 * np.sin(ang), np.full(n, 975.0)], axis=-1)
    for j, par in enumerate(skeleton.TC_PARENTS):
        if par < 0:
            q[:, j] = local[:, j]
            continue
        q[:, j] = _qmul(q[:, par], local[:, j])
        p[:, j] = p[:, par] + _qrotate(q[:, par], np.asarray(_OFFSETS[skeleton.TC_JOINTS[j]], float))
    return p, q


def _cameras() -> list[tuple[np.ndarray, np.ndarray]]:
    """8 canonical (R, t_mm) cameras on a 4.5 m circle at ~2 m looking at (0, 0, 1 m)."""
    out = []
    for k in range(8):
        a = 2 * math.pi * k / 8 + 0.2
        c = np.array([4500 * math.cos(a), 4500 * math.sin(a), 2000 + 150 * (k % 3)])
        f = np.array([0, 0, 1000.0]) - c
        f /= np.linalg.norm(f)
        x = np.cross(f, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        y = np.cross(f, x)
        R = np.stack([x, y, f])
        out.append((R, -R @ c))
    return out


def _render(p: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(n, H, W) uint8 mattes: thick lines along every bone."""
    n = p.shape[0]
    pts = [p]
    for j, par in enumerate(skeleton.TC_PARENTS):
        if par >= 0:
            for a in np.linspace(0.1, 0.9, 9):
                pts.append((p[:, par] + a * (p[:, j] - p[:, par]))[:, None])
    pts = np.concatenate(pts, axis=1)  # (n, P, 3)
    xc = pts @ R.T + t
    u = np.floor(F * xc[..., 0] / xc[..., 2] + (W - 1) / 2 + 0.5).astype(int)
    v = np.floor(F * xc[..., 1] / xc[..., 2] + (H - 1) / 2 + 0.5).astype(int)
    out = np.zeros((n, H + 8, W + 8), np.uint8)
    for du in range(-2, 3):
        for dv in range(-2, 3):
            uu, vv = np.clip(u + du + 4, 0, W + 7), np.clip(v + dv + 4, 0, H + 7)
            out[np.arange(n)[:, None], vv, uu] = 255
    return np.ascontiguousarray(out[:, 4:-4, 4:-4])


def make_video(path: Path, frames, rate: int = 60) -> None:
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w") as out:
        st = out.add_stream("libx264", rate=rate)
        st.options = {"crf": "12", "g": "12", "bf": "0"}
        st.width, st.height, st.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        for f in frames:
            for pkt in st.encode(av.VideoFrame.from_ndarray(np.repeat(f[:, :, None], 3, axis=2), format="rgb24")):
                out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)


def _write_sequence(root: Path, subj: int, seq: str, phase: float, rng: np.random.Generator, cams) -> None:
    p, q = _motion(N_FRAMES, phase)
    qM_inv = _qconj(Q_VICON_TO_CANON)
    # ground truth in the Vicon world, inches, x-y-z-w
    pv = (p @ VICON_TO_CANON) / 25.4  # M^T p
    qv = _qmul(qM_inv, q)
    vdir = root / "vicon" / f"S{subj}" / seq
    vdir.mkdir(parents=True)
    head = "\t".join(skeleton.TC_JOINTS) + "\t\n"
    with open(vdir / "gt_skel_gbl_pos.txt", "w") as f:
        f.write(head)
        for fr in pv:
            f.write("\t".join(" ".join(f"{v:.5f}" for v in jp) for jp in fr) + "\t\n")
    with open(vdir / "gt_skel_gbl_ori.txt", "w") as f:
        f.write(head)
        for fr in qv:
            f.write("\t".join(" ".join(f"{v:.6f}" for v in jq[[1, 2, 3, 0]]) for jq in fr) + "\t\n")
    # IMUs: q_ref maps the z-up Xsens world into the y-up Vicon world; random wear offsets
    q_ref = _qmul(qM_inv, _qaxis([0, 0, 1], rng.uniform(-math.pi, math.pi, 13)))
    q_cal = rng.normal(size=(13, 4))
    q_cal /= np.linalg.norm(q_cal, axis=-1, keepdims=True)
    q_bone_v = qv[:, list(skeleton.IMU_JOINT)]  # (n, 13, 4)
    q_imu = _qmul(_qmul(_qconj(q_ref), q_bone_v), q_cal)
    acc = _qrotate(_qconj(q_imu), np.array([0, 0, 9.81])) + rng.normal(0, 0.05, (N_FRAMES, 13, 3))
    idir = root / "imu" / f"s{subj}"
    idir.mkdir(parents=True, exist_ok=True)
    with open(idir / f"s{subj}_{seq}_Xsens.sensors", "w") as f:
        f.write(f"13\t{N_FRAMES}\n")
        for i in range(N_FRAMES):
            f.write(f"{i + 1}\n")
            for k, name in enumerate(skeleton.IMU_NAMES):
                vals = list(q_imu[i, k]) + list(acc[i, k])
                f.write(name + "\t" + "\t".join(f"{v:.6f}" for v in vals) + "\n")
    for fname, qq in (("calib_imu_ref", q_ref), ("calib_imu_bone", q_cal)):
        with open(idir / f"s{subj}_{seq}_{fname}.txt", "w") as f:
            f.write("13\n")
            for name, v in zip(skeleton.IMU_NAMES, qq):
                f.write(f"{name} {v[1]:.7f} {v[2]:.7f} {v[3]:.7f} {v[0]:.7f}\n")
    mdir = root / "mattes" / f"S{subj}" / seq
    for k, (R, t) in enumerate(cams, start=1):
        make_video(mdir / f"TC_S{subj}_{seq}_cam{k}.mp4", list(_render(p, R, t)))


def build_tree(root: Path, seed: int = 0) -> Path:
    """A small, clean TotalCapture-format tree: S1 acting1 and S4 walking2, 60 frames each."""
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    cams = _cameras()
    lines = ["8 1"]
    for R, t in cams:
        Rf = R @ VICON_TO_CANON  # R_canon = R_file M^T
        lines += [f"0 {H - 1} 0 {W - 1}", f"{F} {F} {(W - 1) / 2} {(H - 1) / 2}", "0.0"]
        lines += [" ".join(f"{v:.9f}" for v in row) for row in Rf]
        lines += [" ".join(f"{v / 1000:.9f}" for v in t)]
    (root / "calibration.cal").write_text("\n".join(lines) + "\n")
    _write_sequence(root, 1, "acting1", 0.0, rng, cams)
    _write_sequence(root, 4, "walking2", 2.0, rng, cams)
    return root


def build_synth_tree(root: Path) -> Path:
    """The same two sequences from the project's synthetic generator (real formats, noise,
    0-3 frame mismatches between streams)."""
    from deepfuse import synth

    synth.generate(
        root,
        subjects=(1, 4),
        sequences={1: ["acting1"], 4: ["walking2"]},
        frames=N_FRAMES,
        seed=3,
        render_scale=0.1,
        progress=False,
    )
    return root


@pytest.fixture(scope="module", params=["builder", "synth"])
def clean_tree(request, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp(f"doctor_{request.param}") / "tc"
    return build_tree(root) if request.param == "builder" else build_synth_tree(root)


@pytest.fixture()
def tree(clean_tree: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "tc"
    shutil.copytree(clean_tree, dst)
    return dst


def _rewrite_floats(path: Path, fn) -> None:
    """Apply fn(list_of_tokens, line_number) -> list to every line."""
    out = []
    for i, ln in enumerate(path.read_text().splitlines()):
        out.append(fn(ln, i + 1))
    path.write_text("\n".join(out) + "\n")


# --- clean tree -----------------------------------------------------------------------------
def test_clean_tree_passes(clean_tree: Path, tmp_path: Path):
    rep = doctor.diagnose(clean_tree)
    assert [(s.subject, s.sequence) for s in rep.sequences] == [(1, "acting1"), (4, "walking2")]
    bad = [i for i in rep.all_issues() if i.severity != "info"]
    assert not bad, doctor.format_report(rep, verbose=True)
    for s in rep.sequences:
        assert s.usable and s.num_usable_frames == s.num_frames >= N_FRAMES
        assert s.metrics["ori_err_median"] < 2.0
        assert s.metrics["dir_spread_median"] < 2.0
        # > 0.85, not 1: at render_scale 0.1 (192x108 px) a performer at the far edge of the studio
        # is ~30 px tall and a joint near a 1-2 px limb can round onto the background
        assert s.metrics["reprojection_min"] > 0.85
        assert 1200 < s.metrics["stature_mm"] < 1600
        # mean specific force vs gravity over one second: the body's own acceleration (a walk that
        # turns back at the edge of the studio) tilts it by a few degrees, the doctor's limit is 30
        assert max(s.metrics["gravity_angle_deg"].values()) < 10
    # the reader sees the same numbers
    seq = TotalCapture(clean_tree).open(1, "acting1")
    assert seq.num_frames == rep.sequence(1, "acting1").num_frames
    assert all("frame counts differ" in m or "fewer than the longest" in m for m in seq.mismatches)
    # CLI + manifest (atomic write, no temp file left behind)
    from deepfuse.cli import main

    out = tmp_path / "m" / "manifest.json"
    assert main(["doctor", str(clean_tree), "--manifest", str(out)]) == 0
    m = json.loads(out.read_text())
    n = [s.num_frames for s in rep.sequences]
    assert m["summary"]["usable_sequences"] == 2 and m["summary"]["usable_frames"] == sum(n)
    assert m["sequences"][0]["usable_frames"] == [[0, n[0]]]
    assert [p.name for p in out.parent.iterdir()] == ["manifest.json"]


# --- planted faults -------------------------------------------------------------------------
def test_truncated_matte_video(tree: Path):
    from deepfuse.data.mattes import VideoMattes

    p = tree / "mattes/S1/acting1/TC_S1_acting1_cam3.mp4"
    frames = list(VideoMattes(p).iter(0, N_FRAMES // 3))
    p.unlink()
    make_video(p, frames)
    rep = doctor.diagnose(tree, sequences=[(1, "acting1")])
    s = rep.sequence(1, "acting1")
    assert "truncated_stream" in s.codes()
    assert any(i.stream == "cam3" for i in s.issues if i.code == "truncated_stream")
    assert s.usable and s.num_usable_frames == N_FRAMES // 3
    assert s.frame_counts["cam3"] == N_FRAMES // 3 and s.frame_counts["cam1"] >= N_FRAMES


def test_swapped_quaternion_order(tree: Path):
    p = tree / "imu/s1/s1_acting1_Xsens.sensors"

    def swap(ln: str, _: int) -> str:  # write the .sensors quaternions as x y z w
        f = ln.split("\t")
        if len(f) == 8:
            f[1:5] = [f[2], f[3], f[4], f[1]]
        return "\t".join(f)

    _rewrite_floats(p, swap)
    rep = doctor.diagnose(tree, sequences=[(1, "acting1")])
    s = rep.sequence(1, "acting1")
    assert "quaternion_order" in s.codes("error"), doctor.format_report(rep)
    msg = next(i.message for i in s.issues if i.code == "quaternion_order")
    assert ".sensors quaternions as x-y-z-w" in msg
    assert not s.usable
    assert "gravity" in s.codes()


def test_swapped_order_in_calibration_file(tree: Path):
    p = tree / "imu/s1/s1_acting1_calib_imu_bone.txt"

    def swap(ln: str, i: int) -> str:  # w x y z instead of x y z w
        f = ln.split()
        return ln if i == 1 else " ".join([f[0], f[4], f[1], f[2], f[3]])

    _rewrite_floats(p, swap)
    s = doctor.diagnose(tree, sequences=[(1, "acting1")]).sequence(1, "acting1")
    assert "quaternion_order" in s.codes("error")
    assert "calib_imu_bone as w-x-y-z" in next(i.message for i in s.issues if i.code == "quaternion_order")


def test_positions_in_metres(tree: Path):
    p = tree / "vicon/S4/walking2/gt_skel_gbl_pos.txt"

    def metres(ln: str, i: int) -> str:
        if i == 1:
            return ln
        return "\t".join(" ".join(f"{float(v) * 0.0254:.6f}" for v in fld.split()) for fld in ln.split("\t"))

    _rewrite_floats(p, metres)
    rep = doctor.diagnose(tree)
    s = rep.sequence(4, "walking2")
    assert "units" in s.codes("error")
    assert "metres" in next(i.message for i in s.issues if i.code == "units")
    assert rep.sequence(1, "acting1").status == "ok"


def test_missing_camera(tree: Path, tmp_path: Path):
    (tree / "mattes/S4/walking2/TC_S4_walking2_cam5.mp4").unlink()
    rep = doctor.diagnose(tree)
    s = rep.sequence(4, "walking2")
    assert "missing_camera" in s.codes("error")
    assert any(i.stream == "cam5" for i in s.issues)
    assert not s.usable and rep.sequence(1, "acting1").usable
    from deepfuse.cli import main

    out = tmp_path / "manifest.json"
    assert main(["doctor", str(tree), "--manifest", str(out)]) == 1
    m = json.loads(out.read_text())
    bad = [q for q in m["sequences"] if q["sequence"] == "walking2"][0]
    assert bad["usable"] is False and bad["usable_frames"] == []


def test_wrong_calibration_is_caught_by_reprojection(tree: Path):
    p = tree / "calibration.cal"
    lines = p.read_text().splitlines()
    width = float(lines[1].split()[3]) + 1
    fx, fy, cx, cy = lines[2].split()
    # camera 1's principal point moved by 15 % of the image width: the joints still project into the
    # image (a larger shift can push a performer near the image edge out of it, which is only a
    # warning) but beside the silhouette
    lines[2] = f"{fx} {fy} {float(cx) + 0.15 * width} {cy}"
    p.write_text("\n".join(lines) + "\n")
    s = doctor.diagnose(tree, sequences=[(1, "acting1")]).sequence(1, "acting1")
    assert "reprojection" in s.codes("error")
    assert {i.stream for i in s.issues if i.code == "reprojection"} == {"cam1"}


def test_corrupt_video_is_reported_per_camera(tree: Path):
    p = tree / "mattes/S1/acting1/TC_S1_acting1_cam2.mp4"
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 3])  # cut mid-file: the mp4 index is lost
    s = doctor.diagnose(tree, sequences=[(1, "acting1")]).sequence(1, "acting1")
    assert any(i.code == "unreadable" and i.stream == "cam2" for i in s.issues), s.issues
    assert not s.usable
    # the other streams were still checked
    assert s.metrics["reprojection"]["cam1"]["on_foreground"] > 0.9
    assert s.metrics["ori_err_median"] < 2.0


def test_camera_translation_in_mm_is_flagged(tree: Path, tmp_path: Path):
    p = tree / "calibration.cal"
    lines = p.read_text().splitlines()
    for k in range(8):  # t is the 7th line of each camera block
        i = 1 + 7 * k + 6
        lines[i] = " ".join(f"{float(v) * 1000:.6f}" for v in lines[i].split())
    p.write_text("\n".join(lines) + "\n")
    out = tmp_path / "m.json"
    from deepfuse.cli import main

    assert main(["doctor", str(tree), "--no-mattes", "--manifest", str(out)]) == 1
    m = json.loads(out.read_text())
    assert {i["code"] for i in m["issues"]} == {"camera_position"}
    assert "mm instead of metres" in m["issues"][0]["message"]
    assert m["summary"]["usable_sequences"] == 0 and all(not q["usable"] for q in m["sequences"])


def test_cli_json_and_sequence_filter(clean_tree: Path, capsys):
    from deepfuse.cli import main

    assert (
        main(["doctor", str(clean_tree), "--json", "--no-mattes", "--sequences", "S4:walking2", "--manifest", "-"]) == 0
    )
    m = json.loads(capsys.readouterr().out)
    assert [(q["subject"], q["sequence"]) for q in m["sequences"]] == [(4, "walking2")]
    assert "reprojection" not in m["sequences"][0]["metrics"]
    assert not (clean_tree / doctor.MANIFEST_NAME).exists()


# --- Human3.6M: the TotalCapture checks, with their severities -----------------------------------
@pytest.fixture(scope="module")
def h36m_root(tmp_path_factory) -> Path:
    """A synthetic Human3.6M archive of S9 Greeting (the damaged trial: its pose file is 2 frames
    shorter than its 16 mask frames) and Greeting 1."""
    from reference import h36m_calibration_dir

    calib = h36m_calibration_dir()
    if not (calib / "camera-parameters.json").is_file():
        pytest.skip("real H36M cameras not found")
    from deepfuse.synth.h36m import generate_h36m

    return generate_h36m(tmp_path_factory.mktemp("h36m") / "h36", subjects=(9,), actions=("Greeting",), frames=16,
                         calibration=calib, progress=False)  # fmt: skip


def test_h36m_frame_counts_are_checked_as_on_totalcapture(h36m_root: Path):
    rep = doctor.diagnose(h36m_root, sample_frames=4)
    s = rep.sequence(9, "Greeting")
    assert s.frame_counts == {"poses": 14, "cam1": 16, "cam2": 16, "cam3": 16, "cam4": 16}
    (fc,) = [i for i in s.issues if i.code == "frame_count_mismatch"]
    # 2 frames short: information, as for a TotalCapture stream (both readers truncate to 14)
    assert fc.severity == "info" and fc.message.endswith("aligned at the start and truncated to 14")
    # the reader's finding about this trial is the trial's, not a global one
    assert [i.message for i in s.issues if i.code == "reader"] == ["S9/Greeting (Greeting-2): damaged ground truth"]
    assert s.status == "warning" and not any("Greeting" in i.message for i in rep.issues)
    assert rep.sequence(9, "Greeting 1").status == "ok"


@pytest.mark.parametrize(("counts", "want"), [
    ({"imu": 100, "gt_pos": 100, "cam1": 100}, set()),
    ({"imu": 100, "gt_pos": 95, "cam1": 100}, {("info", "frame_count_mismatch", None)}),
    # exactly 10 frames short (and exactly 90 %, not below it): still information only
    ({"imu": 100, "gt_pos": 90}, {("info", "frame_count_mismatch", None)}),
    # 11 frames short but 89 % of the longest: a mismatch and a truncated stream
    ({"poses": 89, "cam1": 100}, {("warning", "frame_count_mismatch", None), ("warning", "truncated_stream", "poses")}),
    # 11 frames short, 91 % of the longest: no truncated stream
    ({"poses": 111, "cam1": 122}, {("warning", "frame_count_mismatch", None)}),
])  # fmt: skip
def test_frame_count_check_grades_the_mismatch(counts, want):
    rep = doctor.SequenceReport(1, "x", frame_counts=dict(counts))
    doctor._check_frame_counts(rep)
    assert {(i.severity, i.code, i.stream) for i in rep.issues} == want


def test_h36m_reprojection_below_the_threshold_is_an_error_per_camera(h36m_root: Path, tmp_path: Path):
    from deepfuse.data.h36m import BUNDLED_CALIBRATION

    # camera 55011271 (cam2)'s principal point 150 px (15 % of the image) to the right: its joints
    # still project into the image but beside the silhouette (as the TotalCapture test above)
    d = json.loads(Path(BUNDLED_CALIBRATION).read_text())
    d["intrinsics"]["55011271"]["calibration_matrix"][0][2] += 150.0
    cal = tmp_path / "camera-parameters.json"
    cal.write_text(json.dumps(d))
    rep = doctor.diagnose_h36m(h36m_root, sequences=[(9, "Greeting 1")], sample_frames=8, calibration=cal)
    (s,) = rep.sequences
    rp = s.metrics["reprojection"]
    assert rp["cam2"]["on_foreground"] < 0.6 and rp["cam2"]["joints_in_image"] == 8 * 32 and rp["cam2"]["frames"] == 8
    assert all(rp[k]["on_foreground"] > 0.9 for k in ("cam1", "cam3", "cam4"))
    # the severity of the TotalCapture check: the mattes do not fit the poses, the trial is not usable
    assert [(i.severity, i.stream) for i in s.issues if i.code == "reprojection"] == [("error", "cam2")]
    assert not rep.usable(s) and s.metrics["reprojection_min"] == rp["cam2"]["on_foreground"]


class _Cam:
    """A camera stub: pixel (x, 0) for a joint at x, visible where x >= 0."""

    def pixels(self, joints):
        x = joints[:, 0].astype(int)
        return np.stack([np.maximum(x, 0), np.zeros_like(x)], axis=-1), x >= 0


class _Mattes:
    def __init__(self, row, broken_at=None):
        self.row, self.broken_at = np.asarray(row, np.uint8)[None], broken_at

    def read(self, i):
        if i == self.broken_at:
            raise doctor.FormatError("cannot decode frame 1")
        return self.row


def test_reprojection_check_counts_in_image_joints_on_foreground():
    joints = np.zeros((2, 4, 3))
    joints[:, :, 0] = [0, 1, 2, -1]  # the last joint is outside every image
    fg = [255, 255, 0]  # pixels 0 and 1 foreground
    rep = doctor.SequenceReport(1, "x")
    views = [("cam1", _Cam(), _Mattes(fg)), ("cam2", _Cam(), _Mattes([255, 0, 0])),
             ("cam3", _Cam(), _Mattes(fg, broken_at=1))]  # fmt: skip
    doctor._reprojection(rep, views, joints, [0, 1])
    rp = rep.metrics["reprojection"]
    # cam1: 2 of the 3 in-image joints on foreground per frame; cam2: 1 of 3
    assert rp["cam1"] == {"on_foreground": 4 / 6, "joints_in_image": 6, "frames": 2}
    assert rp["cam2"]["on_foreground"] == 2 / 6 and "cam3" not in rp
    assert rep.metrics["reprojection_min"] == 2 / 6
    got = {(i.severity, i.code, i.stream) for i in rep.issues}
    assert got == {("error", "reprojection", "cam2"), ("error", "unreadable", "cam3")}
    # no joint in the image: a warning
    rep = doctor.SequenceReport(1, "x")
    doctor._reprojection(rep, [("cam1", _Cam(), _Mattes(fg))], np.full((1, 4, 3), -5.0), [0])
    assert [(i.severity, i.code) for i in rep.issues] == [("warning", "reprojection")]
    assert math.isnan(rep.metrics["reprojection_min"])


def test_reprojection_of_a_damaged_trial_is_a_warning():
    """A trial whose ground truth is known to be damaged keeps its low fraction as a warning that
    says so (it stays usable: convert keeps such trials, evaluation decides); any other trial's is
    an error."""
    joints = np.zeros((1, 4, 3))
    joints[:, :, 0] = [0, 1, 2, 2]
    views = [("cam1", _Cam(), _Mattes([255, 0, 0]))]  # 1 of 4 on foreground
    for damaged, severity in ((False, "error"), (True, "warning")):
        rep = doctor.SequenceReport(9, "Greeting")
        doctor._reprojection(rep, views, joints, [0], damaged=damaged)
        (issue,) = rep.issues
        assert (issue.severity, issue.code, issue.stream) == (severity, "reprojection", "cam1")
        assert ("damaged ground truth" in issue.message) is damaged


def test_h36m_damaged_trial_at_the_demo_length_stays_usable(tmp_path):
    """S9 Greeting (Greeting-2, damaged ground truth) at the Human3.6M demo's 33 frames: two
    cameras fall below the reprojection threshold, which made the trial an error (exit 1,
    unusable) although convert and the demo use it; now warnings, exit 0."""
    from deepfuse.cli import main
    from deepfuse.synth.h36m import generate_h36m
    from reference import h36m_calibration_dir

    calib = h36m_calibration_dir()
    if not (calib / "camera-parameters.json").is_file():
        pytest.skip("real H36M cameras not found")
    root = generate_h36m(tmp_path / "h36", subjects=(9,), actions=("Greeting",), frames=33, calibration=calib,
                         progress=False)  # fmt: skip
    rep = doctor.diagnose(root)
    s = rep.sequence(9, "Greeting")
    low = [i for i in s.issues if i.code == "reprojection"]
    assert low and all(i.severity == "warning" and "damaged ground truth" in i.message for i in low)
    assert rep.usable(s) and s.metrics["reprojection_min"] < doctor.THRESHOLDS["reproj_min_fraction"]
    assert main(["doctor", str(root), "--manifest", "-"]) == 0


# --- units: one check (one measure, one threshold pair) on both layouts -------------------------
# Joints of the measure in each layout, by position: TotalCapture's gt_skel_gbl_pos.txt names its
# columns in its header; Human3.6M's D3_Positions order is that of metadata.xml (0 Hips, 1-3 right
# hip-knee-ankle, 6-8 left, 14 Head).
_H36M_MEASURE = {"Hips": 0, "Head": 14, "RightUpLeg": 1, "RightLeg": 2, "RightFoot": 3,
                 "LeftUpLeg": 6, "LeftLeg": 7, "LeftFoot": 8}  # fmt: skip


def _size_ref(p: np.ndarray, at: dict[str, int]) -> float:
    """Plain numpy: median over frames of |Head - Hips| + the mean of the two legs' lengths."""

    def seg(a, b):
        return np.sqrt(((p[:, at[a]] - p[:, at[b]]) ** 2).sum(-1))

    legs = [seg(f"{s}UpLeg", f"{s}Leg") + seg(f"{s}Leg", f"{s}Foot") for s in ("Left", "Right")]
    return float(np.median(seg("Head", "Hips") + (legs[0] + legs[1]) / 2))


def test_body_size_is_bone_lengths_in_both_skeletons():
    # hips at 1 m, head 600 mm above, thighs 450 mm, shins 430 mm: 600 + 880 = 1480 mm
    pts = {"Hips": (0, 0, 1000), "Head": (0, 0, 1600), "RightUpLeg": (90, 0, 950), "RightLeg": (90, 0, 500),
           "RightFoot": (90, 0, 70), "LeftUpLeg": (-90, 0, 950), "LeftLeg": (-90, 0, 500), "LeftFoot": (-90, 0, 70)}  # fmt: skip
    rng = np.random.default_rng(0)
    lying = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # 90 deg about x: the same bones
    tc_at = {n: skeleton.TC_JOINTS.index(n) for n in pts}
    for nj, at, index in ((21, tc_at, doctor._TC_SIZE_INDEX), (32, _H36M_MEASURE, doctor._H36M_SIZE_INDEX)):
        j = rng.normal(0, 500, (2, nj, 3))  # the other joints do not count
        for n, v in pts.items():
            j[0, at[n]] = v
            j[1, at[n]] = lying @ np.asarray(v, float)
        assert doctor.body_size_mm(j[:1], index) == pytest.approx(1480.0)
        assert doctor.body_size_mm(j[1:], index) == pytest.approx(1480.0)  # pose and axes do not matter
        assert doctor.body_size_mm(j, index) == pytest.approx(_size_ref(j, at))


def _tc_gt_mm(path: Path) -> np.ndarray:
    """gt_skel_gbl_pos.txt read with plain numpy: (N, 21, 3) mm in the header's joint order."""
    lines = path.read_text().splitlines()
    rows = [[float(v) for v in ln.split()] for ln in lines[1:] if ln.strip()]
    return np.asarray(rows).reshape(len(rows), -1, 3) * 25.4


def _scaled_tc(clean_tree: Path, tmp_path: Path, scale: float) -> tuple[doctor.SequenceReport, float]:
    root = tmp_path / "tc"
    shutil.copytree(clean_tree, root)
    p = root / "vicon/S4/walking2/gt_skel_gbl_pos.txt"
    names = p.read_text().splitlines()[0].split()
    clean = _tc_gt_mm(p)
    _rewrite_floats(p, lambda ln, i: ln if i == 1 else "\t".join(
        " ".join(f"{float(v) * scale:.9g}" for v in fld.split()) for fld in ln.split("\t")))  # fmt: skip
    s = doctor.diagnose(root, sequences=[(4, "walking2")], check_mattes=False).sequence(4, "walking2")
    return s, _size_ref(clean[: s.num_frames], {n: names.index(n) for n in _H36M_MEASURE})


def _scaled_h36m(h36m_root: Path, tmp_path: Path, scale: float) -> tuple[doctor.SequenceReport, float]:
    from deepfuse.data.h36m import load_poses
    from deepfuse.synth.h36m import write_pose_cdf

    root = tmp_path / "h36"
    shutil.copytree(h36m_root, root)
    p = root / "S9/MyPoseFeatures/D3_Positions/Greeting 1.cdf"
    clean = load_poses(p)
    write_pose_cdf(p, clean * scale)
    rep = doctor.diagnose(root, sequences=[(9, "Greeting 1")], check_mattes=False)
    s = rep.sequence(9, "Greeting 1")
    return s, _size_ref(clean[: s.num_frames], _H36M_MEASURE)


@pytest.mark.parametrize(("scale", "hint"), [
    (1.0, {}),
    # metres instead of millimetres: ~1.4 mm; Human3.6M files are in mm, so that is "metres"
    (0.001, {"h36m": "positions look like metres, not millimetres: x1000 off)"}),
    # 25.4x too large (mm read as inches on TotalCapture): ~37 m
    (25.4, {"totalcapture": "positions look like millimetres, not inches: x0.0394 off)"}),
])  # fmt: skip
@pytest.mark.parametrize("layout", ["totalcapture", "h36m"])
def test_units_check_is_the_same_on_both_layouts(layout, scale, hint, request, tmp_path):
    if layout == "totalcapture":
        s, ref = _scaled_tc(build_tree(tmp_path / "clean"), tmp_path, scale)
        stream = "gt_pos"
    else:
        s, ref = _scaled_h36m(request.getfixturevalue("h36m_root"), tmp_path, scale)
        stream = "poses"
    th = doctor.THRESHOLDS
    assert th["stature_min_mm"] <= ref <= th["stature_max_mm"]  # the clean data is plausible
    assert s.metrics["stature_mm"] == pytest.approx(scale * ref, rel=1e-6)
    units = [i for i in s.issues if i.code == "units"]
    if scale == 1.0:
        assert not units and s.status == "ok" and s.usable, s.issues
        return
    (u,) = units
    assert (u.severity, u.stream) == ("error", stream) and not s.usable
    assert u.message.startswith(f"ground-truth skeleton size {scale * ref:.0f} mm (Head-Hips + leg) is implausible")
    if layout in hint:
        assert u.message.endswith(hint[layout])
    else:
        assert "look like" not in u.message


def test_units_thresholds_are_those_of_thresholds(monkeypatch):
    """Both layouts read the same THRESHOLDS entries (no constant of their own)."""
    j = np.zeros((1, 32, 3))
    for n, z in (
        ("Head", 700.0),
        ("RightLeg", -400.0),
        ("LeftLeg", -400.0),
        ("RightFoot", -800.0),
        ("LeftFoot", -800.0),
    ):
        j[0, _H36M_MEASURE[n], 2] = z
    j[0, _H36M_MEASURE["RightUpLeg"], 2] = j[0, _H36M_MEASURE["LeftUpLeg"], 2] = 0.0  # size 700 + 800 = 1500
    tc = np.zeros((1, 21, 3))
    for n, i in _H36M_MEASURE.items():
        tc[0, skeleton.TC_JOINTS.index(n)] = j[0, i]
    for lo, hi, ok in ((700.0, 2800.0, True), (1600.0, 2800.0, False), (700.0, 1400.0, False)):
        monkeypatch.setitem(doctor.THRESHOLDS, "stature_min_mm", lo)
        monkeypatch.setitem(doctor.THRESHOLDS, "stature_max_mm", hi)
        for joints, index in ((j, doctor._H36M_SIZE_INDEX), (tc, doctor._TC_SIZE_INDEX)):
            rep = doctor.SequenceReport(1, "x")
            assert doctor._check_units(rep, joints, index, "millimetres", "poses") is ok
            assert rep.metrics["stature_mm"] == pytest.approx(1500.0)
            assert ("units" in rep.codes("error")) is not ok


# --- Human3.6M reader messages follow --subjects / --sequences -----------------------------------
@pytest.fixture()
def h36m_extra(h36m_root: Path, tmp_path: Path) -> Path:
    """h36m_root plus S9 Waiting (mattes, no pose file: the reader skips it) and S9 Posing (a pose
    file, no mattes: no camera left)."""
    root = tmp_path / "h36"
    shutil.copytree(h36m_root, root)
    mats = root / "S9/MySegmentsMat/ground_truth_bs"
    for f in mats.glob("Greeting 1.*.mat"):
        shutil.copy(f, mats / f.name.replace("Greeting 1", "Waiting"))
    poses = root / "S9/MyPoseFeatures/D3_Positions"
    shutil.copy(poses / "Greeting 1.cdf", poses / "Posing.cdf")
    return root


def _reader_msgs(issues) -> list[str]:
    return sorted(i.message.split(":")[0] for i in issues if i.code == "reader")


def test_h36m_reader_messages_follow_the_selection(h36m_extra: Path, capsys):
    rep = doctor.diagnose(h36m_extra, check_mattes=False)
    # no selection: the skipped trials are global warnings (Posing was dropped silently before)
    assert _reader_msgs(rep.issues) == ["S9/Posing", "S9/Waiting"]
    assert _reader_msgs(rep.sequence(9, "Greeting").issues) == ["S9/Greeting (Greeting-2)"]
    # one trial selected: nothing about the trials left out (a global Greeting-2 warning before)
    rep = doctor.diagnose(h36m_extra, sequences=[(9, "Greeting 1")], check_mattes=False)
    assert _reader_msgs(rep.all_issues()) == [] and rep.count("warning") == 0
    rep = doctor.diagnose(h36m_extra, sequences=[(9, "Greeting")], check_mattes=False)
    assert _reader_msgs(rep.issues) == [] and _reader_msgs(rep.sequences[0].issues) == ["S9/Greeting (Greeting-2)"]
    # a skipped trial named by the user: the reader's word on it goes with its report
    rep = doctor.diagnose(h36m_extra, sequences=[(9, "waiting")], check_mattes=False)
    (s,) = rep.sequences
    assert _reader_msgs(rep.issues) == [] and _reader_msgs(s.issues) == ["S9/Waiting"]
    assert "missing_file" in s.codes("error")
    # the CLI: --sequences selects the same way (S9 Waiting and Posing were global warnings)
    from deepfuse.cli import main

    argv = ["doctor", str(h36m_extra), "--sequences", "greeting", "--no-mattes", "--json", "--manifest", "-"]
    assert main(argv) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["issues"] == [] and [q["sequence"] for q in m["sequences"]] == ["Greeting"]


@pytest.mark.parametrize("typed", ["greeting-1", "Greeting_1", "GREETING-1"])
def test_h36m_sequence_names_on_the_command_line_match_as_convert_matches(h36m_extra: Path, typed, capsys):
    """``--sequences greeting-1`` selects "Greeting 1", as it does for convert (a name cannot
    hold a space on the command line); it matched nothing before (exit 1, no_sequences)."""
    from deepfuse.cli import main

    argv = ["doctor", str(h36m_extra), "--sequences", typed, "--no-mattes", "--json", "--manifest", "-"]
    assert main(argv) == 0
    m = json.loads(capsys.readouterr().out)
    assert [q["sequence"] for q in m["sequences"]] == ["Greeting 1"]
    assert doctor._selected_pairs(h36m_extra, None, [typed]) == [(9, "Greeting 1")]


@pytest.mark.parametrize(("message", "pairs", "kept"), [
    ("S9/Waiting: mattes without a D3_Positions pose file; skipped", [(9, "Greeting")], False),
    ("S9/Waiting: mattes without a D3_Positions pose file; skipped", [(9, "WAITING")], True),
    ("S9/Greeting (Greeting-2): damaged ground truth", [(9, "Greeting 1")], False),
    ("S9/Greeting (Greeting-2): damaged ground truth", [(9, "greeting")], True),
    ("S9/Greeting 1: frame counts differ", [(9, "Greeting")], False),
    ("S9 Greeting: x", [(9, "Greeting")], True),
    ("S11/Directions: x", [(1, "Directions")], False),  # S1 is not S11
    ("S2: calibration is unreliable (no public data for this subject)", [(2, "Walking")], True),
    ("S2: calibration is unreliable (no public data for this subject)", [(9, "Walking")], False),
    ("extra_exclude S9/'Greeting-2' matches no sequence on disk", [(1, "Walking")], True),  # about no trial
])  # fmt: skip
def test_reader_message_selection(message, pairs, kept):
    assert doctor._is_selected(message, pairs) is kept


# --- the reprojection check on mattes of another size than the calibration ------------------------


class _ForegroundMattes:
    """A matte source of ``size`` (W, H) whose frames are all foreground."""

    def __init__(self, size: tuple[int, int]) -> None:
        self.size = size

    def read(self, index: int) -> np.ndarray:
        return np.full((self.size[1], self.size[0]), 255, np.uint8)


class _Sequence:
    """The parts of a TCSequence the reprojection check uses: one camera of 64 x 48 px per matte
    size in ``sizes`` (the mattes of camera c have size ``sizes[c - 1]``)."""

    def __init__(self, sizes: list[tuple[int, int]]) -> None:
        k = [[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]]
        self.cameras = [Camera(k, np.eye(3), [0.0, 0.0, 3000.0], image_size=(64, 48)) for _ in sizes]
        self.root = Path("root")  # the doctor names files relative to it
        self.paths = {f"cam{c}": self.root / f"cam{c}.mp4" for c in range(1, len(sizes) + 1)}
        self.sources = {c: _ForegroundMattes(s) for c, s in enumerate(sizes, start=1)}
        self.closed = False

    def matte_source(self, camera: int) -> _ForegroundMattes:
        return self.sources[camera]

    def close(self) -> None:
        self.closed = True


def test_reprojection_check_scales_cameras_to_their_mattes():
    # cam1 as calibrated, cam2 half size (a uniform scale), cam3 squeezed (none), cam4 skipped
    seq = _Sequence([(64, 48), (32, 24), (50, 48), (64, 48)])
    rep = doctor.SequenceReport(1, "acting1")
    joints = np.zeros((4, 21, 3))  # every joint on the optical axis: pixel (32, 24) of 64 x 48
    doctor._check_reprojection(rep, seq, joints, 2, skip={4})
    assert seq.closed
    assert [(i.severity, i.code, i.stream) for i in rep.issues] == [
        ("info", "matte_size", "cam2"),
        ("error", "matte_size", "cam3"),
    ]
    assert rep.issues[0].message == "cam2: mattes are 32x24, calibration 64x48: using the scaled camera"
    assert (
        rep.issues[1].message == "cam3: mattes are 50x48 but the calibration says 64x48 (not a uniform scale): cam3.mp4"
    )
    per_cam = rep.metrics["reprojection"]
    assert sorted(per_cam) == ["cam1", "cam2"]
    for v in per_cam.values():
        assert v == {"on_foreground": 1.0, "joints_in_image": 2 * 21, "frames": 2}
    assert rep.metrics["reprojection_min"] == 1.0


# --- severity bounds of the gravity, floor and unit-hint checks (hand-built inputs) --------------
def _sized_joints(size_mm: float, layout: str = "h36m") -> tuple[np.ndarray, dict[str, int]]:
    """One frame whose body size (Head-Hips + leg) is ``size_mm``: hips and up-legs at z = 0,
    head at 7/15 of the size above, knees and feet 4/15 and 8/15 below (7 + 8 = 15 fifteenths)."""
    nj, index = (32, doctor._H36M_SIZE_INDEX) if layout == "h36m" else (21, doctor._TC_SIZE_INDEX)
    j = np.zeros((1, nj, 3))
    u = size_mm / 15.0
    for n, z in (
        ("Head", 7 * u),
        ("RightLeg", -4 * u),
        ("LeftLeg", -4 * u),
        ("RightFoot", -8 * u),
        ("LeftFoot", -8 * u),
    ):
        j[0, index[n], 2] = z
    return j, index


@pytest.mark.parametrize(("ratio", "unit", "factor"), [
    # a file in centimetres read as millimetres is 10x too small, one in inches 25.4x; their
    # windows (0.6 .. 1.6 of the factor) overlap on 15.24 .. 16, and the hint is the nearer unit
    # on a log scale: the crossover is sqrt(10 * 25.4) = 15.94
    (15.3, "centimetres", "10"),
    (15.99, "inches", "25.4"),
    (10.0, "centimetres", "10"),
    (1000.0, "metres", "1000"),
])  # fmt: skip
def test_unit_hint_is_the_nearest_unit_where_two_windows_overlap(ratio, unit, factor):
    size = doctor._NOMINAL_BODY_SIZE_MM / ratio
    j, index = _sized_joints(size)
    rep = doctor.SequenceReport(9, "x")
    assert doctor._check_units(rep, j, index, "millimetres", "poses") is False
    assert rep.metrics["stature_mm"] == pytest.approx(size)
    (u,) = rep.issues
    assert u.message.endswith(f"(positions look like {unit}, not millimetres: x{factor} off)"), u.message


def _imu_with_tilted(n_tilted: int):
    """13 sensors at rest, identity orientation, specific force +9.81 z (gravity along +z), except
    the first ``n_tilted`` whose force points along +x (90 deg off)."""
    from deepfuse.data.totalcapture import IMUData

    q = np.zeros((4, 13, 4))
    q[..., 0] = 1.0
    acc = np.zeros((4, 13, 3))
    acc[..., 2] = 9.81
    acc[:, :n_tilted] = [9.81, 0.0, 0.0]
    return IMUData(q_imu=q, acc=acc)


@pytest.mark.parametrize(
    ("n_tilted", "severity"), [(0, None), (1, "warning"), (6, "warning"), (7, "error"), (13, "error")]
)
def test_gravity_check_is_an_error_only_for_more_than_half_the_sensors(n_tilted, severity):
    """13 sensors: 6 off is a warning (a few badly mounted sensors), 7 (a majority) an error."""
    rep = doctor.SequenceReport(1, "x")
    ok = doctor._check_gravity(rep, _imu_with_tilted(n_tilted))
    grav = [i for i in rep.issues if i.code == "gravity"]
    assert ok is (severity is None)
    assert [i.severity for i in grav] == ([] if severity is None else [severity])
    if severity:
        assert ", ".join(skeleton.IMU_NAMES[:n_tilted]) in grav[0].message
        assert np.allclose(list(rep.metrics["gravity_angle_deg"].values())[:n_tilted], 90.0)
    assert not rep.codes("error") or severity == "error"  # |acc| = 9.81: no units error


@pytest.mark.parametrize("raised_mm", [0.0, 600.0])
def test_floor_is_the_lower_foot(raised_mm):
    """The floor estimate takes the lower of the two feet per frame: standing on one foot with the
    other raised 600 mm is on the floor (the raised foot would read 600 mm > 400 mm tolerance)."""
    j, _ = _sized_joints(1500.0, layout="tc")
    J = skeleton.TC_INDEX
    j = j + [0.0, 0.0, 800.0]  # feet at z = 0 (they were 8/15 * 1500 = 800 mm below the hips)
    j[0, J["LeftFoot"], 2] += raised_mm
    j = np.repeat(j, 5, axis=0)
    rep = doctor.SequenceReport(1, "x")
    doctor._check_units_axes(rep, j)
    assert rep.metrics["floor_mm"] == pytest.approx(0.0, abs=1e-9)
    assert "floor" not in rep.codes("info")
    # both feet lifted 600 mm (a jump held for every frame): a floor warning naming the height
    j[:, [J["LeftFoot"], J["RightFoot"]], 2] = 600.0
    rep = doctor.SequenceReport(1, "x")
    doctor._check_units_axes(rep, j)
    assert rep.metrics["floor_mm"] == pytest.approx(600.0) and "floor" in rep.codes("warning")
