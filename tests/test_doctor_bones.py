"""``deepfuse doctor`` reports the o_b estimate (skeleton.estimate_imu_bone_directions) with the
residual angle per bone, pooled over the training sequences; checked against scipy here."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deepfuse import skeleton
from deepfuse.cli import main as cli_main
from deepfuse.data import doctor
from deepfuse.data.totalcapture import TotalCapture


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    from deepfuse.synth import generate

    out = tmp_path_factory.mktemp("bones") / "tc"
    generate(out, subjects=[1], sequences=["walking1", "acting1", "walking2"], frames=40, seed=3,
             render_scale=0.0625, progress=False, frame_mismatch=False)  # fmt: skip
    return out


def _reference(joints: np.ndarray, bone_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """o_b (B, 3) and the mean residual (B,) in degrees, with scipy rotations (x-y-z-w)."""
    o, res = [], []
    for b, (s, e) in enumerate(zip(skeleton.IMU_BONE_START, skeleton.IMU_BONE_END)):
        if e < 0:
            o.append(np.full(3, np.nan))
            res.append(np.nan)
            continue
        rot = Rotation.from_quat(bone_q[:, b][:, [1, 2, 3, 0]])
        v = joints[:, e] - joints[:, s]
        m = rot.inv().apply(v).mean(axis=0)
        ob = m / np.linalg.norm(m)
        ray = rot.apply(np.tile(ob, (v.shape[0], 1)))
        cos = np.sum(ray * v, axis=1) / np.linalg.norm(v, axis=1)
        o.append(ob)
        res.append(np.degrees(np.arccos(np.clip(cos, -1, 1))).mean())
    return np.array(o), np.array(res)


def test_doctor_reports_the_residual_per_bone(root, tmp_path, capsys):
    rep = doctor.diagnose(root, check_mattes=False)
    est = rep.bone_directions
    assert est is not None and est["sequences"] == ["S1 acting1", "S1 walking1"]  # the training split only
    tc = TotalCapture(root)
    js, qs = [], []
    for q in ("acting1", "walking1"):
        seq = tc.open(1, q)
        n = seq.num_frames
        js.append(np.asarray(seq.joints)[:n][:: doctor.BONE_SAMPLE_STEP])
        qs.append(np.asarray(seq.bone_quats)[:n][:: doctor.BONE_SAMPLE_STEP])
    o_ref, res_ref = _reference(np.concatenate(js), np.concatenate(qs))
    for b, name in enumerate(skeleton.IMU_NAMES):
        got = est["bones"][name]
        if skeleton.IMU_BONE_END[b] < 0:
            assert not got["estimated"] and got["residual_mean_deg"] is None
            continue
        assert got["estimated"]
        np.testing.assert_allclose(got["o_b"], o_ref[b], atol=1e-9)
        assert got["residual_mean_deg"] == pytest.approx(res_ref[b], abs=1e-3)
        assert 0 <= got["residual_mean_deg"] <= got["residual_p95_deg"] < 30
    # per sequence too
    assert set(rep.sequence(1, "walking2").metrics["bone_directions"]["bones"]) == set(skeleton.IMU_NAMES)
    # in the manifest and in the printed report
    man = tmp_path / "m.json"
    assert cli_main(["doctor", str(root), "--no-mattes", "--manifest", str(man)]) in (0, 1)
    text = capsys.readouterr().out
    assert "IMU bone directions o_b" in text and "residual" in text
    line = next(ln for ln in text.splitlines() if ln.strip().startswith("L_LowArm"))
    assert f"{est['bones']['L_LowArm']['residual_mean_deg']:.2f} mean" in line
    assert json.loads(man.read_text())["bone_directions"]["bones"]["R_UpLeg"]["estimated"] is True


def test_a_loose_imu_shows_a_larger_residual(root):
    seq = TotalCapture(root).open(1, "walking1")
    n = seq.num_frames
    joints, bq = np.asarray(seq.joints)[:n], np.asarray(seq.bone_quats)[:n].copy()
    rep0, rep1 = doctor.SequenceReport(1, "a"), doctor.SequenceReport(1, "b")
    doctor._bone_direction_estimate(rep0, joints, bq)
    b = skeleton.IMU_NAMES.index("R_LowArm")
    wobble = Rotation.from_rotvec(np.random.default_rng(0).normal(0, np.radians(12), (n, 3)))
    bq[:, b] = (wobble * Rotation.from_quat(bq[:, b][:, [1, 2, 3, 0]])).as_quat()[:, [3, 0, 1, 2]]
    doctor._bone_direction_estimate(rep1, joints, bq)
    r0, r1 = rep0.metrics["bone_directions"]["bones"], rep1.metrics["bone_directions"]["bones"]
    assert r1["R_LowArm"]["residual_mean_deg"] > r0["R_LowArm"]["residual_mean_deg"] + 5
    assert r1["L_LowArm"]["residual_mean_deg"] == pytest.approx(r0["L_LowArm"]["residual_mean_deg"], abs=1e-9)


# --- pooled_bone_directions over a chosen set of sequences ----------------------------------------


def _bone_samples(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    joints = rng.normal(scale=300.0, size=(n, 21, 3))
    q = rng.normal(size=(n, 13, 4))
    return joints, q / np.linalg.norm(q, axis=-1, keepdims=True)


def test_pooled_bone_directions_concatenates_the_chosen_sequences():
    a, b = doctor.SequenceReport(1, "acting1"), doctor.SequenceReport(2, "walking2")
    a.bone_samples, b.bone_samples = _bone_samples(0, 5), _bone_samples(1, 3)
    report = doctor.DoctorReport("root", sequences=[a, doctor.SequenceReport(3, "freestyle1"), b])

    got = doctor.pooled_bone_directions(report)
    want = skeleton.estimate_imu_bone_directions(
        np.concatenate([a.bone_samples[0], b.bone_samples[0]]), np.concatenate([a.bone_samples[1], b.bone_samples[1]])
    ).to_dict()
    assert got == {**want, "sequences": ["S1 acting1", "S2 walking2"], "frame_step": doctor.BONE_SAMPLE_STEP}

    only_b = doctor.pooled_bone_directions(report, [("2", "WALKING2")])
    want_b = skeleton.estimate_imu_bone_directions(*b.bone_samples).to_dict()
    assert only_b == {**want_b, "sequences": ["S2 walking2"], "frame_step": doctor.BONE_SAMPLE_STEP}
    assert doctor.pooled_bone_directions(report, [(3, "freestyle1")]) is None
