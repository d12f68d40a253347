"""Metrics, Human3.6M protocol tables, soft-argmax, heatmap confidence and calibration, and the
joint tables, against independent references.

Every expected value here is written from the definitions (docs/conventions.md, docs/model.md,
docs/data.md) in plain numpy or scipy, or computed by hand; nothing is taken from the library.
Procrustes alignment is Umeyama's SVD with the determinant correction, written out here; the
isotonic fit is scipy's ``isotonic_regression``; rotations are scipy's ``Rotation``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from scipy.optimize import isotonic_regression
from scipy.spatial.transform import Rotation

import deepfuse as df
from deepfuse import confidence as cf
from deepfuse import metrics as M
from deepfuse import skeleton as S
from deepfuse.h36m_protocols import protocol_table
from deepfuse.model import DeepFuse, DeepFuseConfig, index_to_local, soft_argmax_3d
from reference import grid_centers


# ------------------------------------------------------------------------------------------------
# Plain-numpy references
# ------------------------------------------------------------------------------------------------
def umeyama(p: np.ndarray, g: np.ndarray, scale: bool = True, proper: bool = True):
    """Least-squares ``s R p + t ~ g`` for one (J, 3) pose pair (Umeyama 1991): the SVD of the
    cross-covariance with the determinant sign correction (``proper=False`` drops it and lets a
    reflection in). Returns ``(aligned (J, 3), s, R (3, 3))``."""
    mp, mg = p.mean(axis=0), g.mean(axis=0)
    x, y = p - mp, g - mg
    u, d, vt = np.linalg.svd(y.T @ x / len(p))
    fix = np.eye(3)
    if proper and np.linalg.det(u) * np.linalg.det(vt) < 0:
        fix[2, 2] = -1.0
    r = u @ fix @ vt
    s = float(np.trace(np.diag(d) @ fix) / (x**2).sum(axis=1).mean()) if scale else 1.0
    return s * x @ r.T + mg, s, r


def ball_mass(h: np.ndarray, theta: float, radius: float, mu: np.ndarray | None = None) -> float:
    """Mass of ``softmax(theta h)`` (float64) whose voxel index lies within ``radius`` of ``mu``
    (default: the softmax mean), boundary included, for one (D1, D2, D3) heatmap."""
    x = theta * h.astype(np.float64).ravel()
    p = np.exp(x - x.max())
    p = (p / p.sum()).reshape(h.shape)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in h.shape], indexing="ij"), axis=-1).astype(np.float64)
    if mu is None:
        mu = (p[..., None] * idx).sum(axis=(0, 1, 2))
    d2 = ((idx - mu) ** 2).sum(axis=-1)
    return float(p[d2 <= radius**2].sum())


# ------------------------------------------------------------------------------------------------
# MPJPE, PA-MPJPE
# ------------------------------------------------------------------------------------------------
def test_mpjpe_hand_case():
    gt = np.zeros((2, 3, 3))
    pred = gt.copy()
    pred[0, 0] = (3.0, 4.0, 0.0)  # 5 mm
    pred[1, 2] = (1.0, 2.0, 2.0)  # 3 mm
    np.testing.assert_array_equal(M.mpjpe(pred, gt), [[5.0, 0.0, 0.0], [0.0, 0.0, 3.0]])


@given(st.integers(0, 2**31 - 1), st.integers(3, 21), st.booleans(), st.booleans())
def test_procrustes_matches_umeyama_with_the_determinant_correction(seed, nj, mirrored, scale):
    rng = np.random.default_rng(seed)
    g = rng.normal(0, 300, (nj, 3))
    rot = Rotation.random(random_state=seed).as_matrix()
    p = rng.uniform(0.5, 2.0) * g @ rot.T + rng.normal(0, 500, 3) + rng.normal(0, 30, (nj, 3))
    if mirrored:  # a prediction that only a reflection would fit exactly
        p = p * np.array([1.0, -1.0, 1.0])
    ref, s_ref, r_ref = umeyama(p, g, scale)
    aligned, s, r, t = M.procrustes_align(p[None], g[None], scale=scale, return_transform=True)
    np.testing.assert_allclose(aligned[0], ref, rtol=0, atol=1e-7)
    assert s[0] == pytest.approx(s_ref, rel=1e-9)
    assert np.linalg.det(r[0]) == pytest.approx(1.0, abs=1e-9)
    np.testing.assert_allclose(s[0] * p @ r[0].T + t[0], aligned[0], atol=1e-7)
    np.testing.assert_allclose(M.pa_mpjpe(p[None], g[None], scale=scale)[0], np.linalg.norm(ref - g, axis=-1),
                               atol=1e-7)  # fmt: skip


def test_pa_mpjpe_never_uses_a_reflection():
    # a tetrahedron and its mirror image: a reflection maps one onto the other exactly (error 0);
    # a proper rotation cannot, so the PA error must be the determinant-corrected fit's, > 0
    g = np.array([[0.0, 0.0, 0.0], [300.0, 0.0, 0.0], [0.0, 200.0, 0.0], [0.0, 0.0, 100.0]])
    p = g * np.array([-1.0, 1.0, 1.0])
    proper, _, _ = umeyama(p, g)
    improper, _, r_improper = umeyama(p, g, proper=False)
    assert np.linalg.det(r_improper) < 0 and np.abs(improper - g).max() < 1e-9
    e = M.pa_mpjpe(p[None], g[None])[0]
    np.testing.assert_allclose(e, np.linalg.norm(proper - g, axis=-1), atol=1e-9)
    assert e.mean() > 10.0


def test_pa_mpjpe_removes_an_exact_similarity_and_nothing_else():
    rng = np.random.default_rng(3)
    g = rng.normal(0, 300, (5, 17, 3))
    rot = Rotation.from_rotvec([0.3, -1.2, 0.5]).as_matrix()
    p = 0.8 * g @ rot.T + np.array([10.0, -20.0, 30.0])
    assert M.pa_mpjpe(p, g).max() < 1e-9
    assert M.mpjpe(p, g).min() > 1.0  # MPJPE sees the transform


# ------------------------------------------------------------------------------------------------
# Evaluator aggregation
# ------------------------------------------------------------------------------------------------
def test_evaluator_overall_per_joint_and_per_action_against_numpy():
    rng = np.random.default_rng(5)
    n, nj = 12, 21
    gt = rng.normal(0, 300, (n, nj, 3))
    pred = gt + rng.normal(0, 40, gt.shape)
    seqs = ["walking2"] * 3 + ["walking3"] * 2 + ["acting1"] * 6 + ["rom3"]
    res = M.evaluate_predictions({"m": pred}, gt, {"sequence": seqs, "subject": [4] * n}, dataset="totalcapture")
    e = np.linalg.norm(pred - gt, axis=-1)  # (N, J)
    assert res.value("m", "tc21") == pytest.approx(e.mean(), rel=1e-12)
    assert res.value("m", "tc16") == pytest.approx(e[:, list(S.TC_EVAL16)].mean(), rel=1e-12)
    for j, name in enumerate(S.TC_JOINTS):
        assert res.value("m", "tc21", "mpjpe", "joint", name) == pytest.approx(e[:, j].mean(), rel=1e-12)
    acts = {"walking": slice(0, 5), "acting": slice(5, 11), "rom": slice(11, 12)}
    per_action = {a: e[s].mean() for a, s in acts.items()}  # frames pooled within an action
    for a, v in per_action.items():
        assert res.value("m", "tc21", "mpjpe", "action", a) == pytest.approx(v, rel=1e-12)
    assert res.value("m", "tc21", "mpjpe", "mean_of_actions") == pytest.approx(np.mean(list(per_action.values())))
    pa = np.array([np.linalg.norm(umeyama(pred[i], gt[i])[0] - gt[i], axis=-1).mean() for i in range(n)])
    assert res.value("m", "tc21", "pa_mpjpe") == pytest.approx(pa.mean(), rel=1e-9)


def test_evaluator_root_relative_and_stride():
    rng = np.random.default_rng(6)
    gt = rng.normal(0, 300, (10, 17, 3))
    pred = gt + rng.normal(0, 40, gt.shape)
    res = M.evaluate_predictions({"m": pred}, gt, {"frame": np.arange(10)}, root_joint=0, stride=4)
    keep = [0, 4, 8]
    rel = np.linalg.norm((pred - pred[:, :1]) - (gt - gt[:, :1]), axis=-1)[keep]
    assert res.value("m", "h36m17") == pytest.approx(rel.mean(), rel=1e-12)
    # the 14 do not hold the hip, but are still relative to it
    assert res.value("m", "h36m14") == pytest.approx(rel[:, list(S.H36M_14_IN_17)].mean(), rel=1e-12)


def test_evaluator_h36m_actions_are_canonical():
    # Human3.6M spells two actions two ways across subjects; the mean over actions must count
    # each action once ("Photo 1" and "TakingPhoto" are both TakingPhoto)
    gt = np.zeros((4, 17, 3))
    pred = gt.copy()
    pred[:, :, 0] = [[10.0], [20.0], [30.0], [50.0]]  # every joint 10, 20, 30, 50 mm off
    meta = {"sequence": ["Photo 1", "TakingPhoto", "WalkDog 1", "WalkingDog"], "subject": [9, 1, 9, 1]}
    res = M.evaluate_predictions({"m": pred}, gt, meta, dataset="h36m")
    groups = {g: r.value for g, r in res.groups("action", "m", "h36m17").items()}
    assert groups == pytest.approx({"TakingPhoto": 15.0, "WalkingDog": 40.0})
    assert res.value("m", "h36m17", "mpjpe", "mean_of_actions") == pytest.approx(27.5)


# ------------------------------------------------------------------------------------------------
# Human3.6M protocols (docs/data.md): P1 = train S1, S5-S9, test S11, PA-MPJPE;
# P2 = train S1, S5-S8, test S9 + S11, MPJPE; test frames 0, 64, 128, ... of each trial
# ------------------------------------------------------------------------------------------------
def _protocol_data():
    rng = np.random.default_rng(8)
    rows = [  # (subject, trial, frame)
        (11, "Walking 1", 0), (11, "Walking 1", 64), (11, "Walking", 128), (11, "Walking 1", 5),
        (9, "Walking 1", 0), (9, "Photo 1", 64), (11, "Photo", 0), (9, "Greeting", 0),
        (1, "Walking 1", 0), (5, "Photo", 64), (9, "Waiting 1", 128),
    ]  # fmt: skip
    gt = rng.normal(0, 300, (len(rows), 17, 3))
    rot = Rotation.from_rotvec(rng.normal(0, 0.2, (len(rows), 3))).as_matrix()
    pred = np.einsum("nab,njb->nja", rot, gt) + rng.normal(0, 20, gt.shape) + rng.normal(0, 50, (len(rows), 1, 3))
    subj, seqs, frames = (list(c) for c in zip(*rows))
    return pred, gt, subj, seqs, frames


def _action(seq: str) -> str:
    return {"Walking": "Walking", "Photo": "TakingPhoto", "Greeting": "Greeting", "Waiting": "Waiting"}[seq.split()[0]]


@pytest.mark.parametrize("joints", ["h36m17", "h36m14"])
@pytest.mark.parametrize("protocol", [1, 2])
@pytest.mark.parametrize("root_relative", [False, True])
@pytest.mark.parametrize("exclude_damaged", [False, True])
def test_protocol_tables_against_numpy(protocol, joints, root_relative, exclude_damaged):
    pred, gt, subj, seqs, frames = _protocol_data()
    test_subjects = {1: (11,), 2: (9, 11)}[protocol]
    damaged = {(9, "Greeting"), (9, "Waiting 1"), (9, "SittingDown 1")}
    keep = [
        i for i in range(len(subj))
        if subj[i] in test_subjects and frames[i] % 64 == 0 and not (exclude_damaged and (subj[i], seqs[i]) in damaged)
    ]  # fmt: skip
    cols = list(range(17)) if joints == "h36m17" else [S.H36M_17.index(k) for k in S.H36M_14]
    per_frame = []
    for i in keep:
        p, g = pred[i], gt[i]
        if root_relative:  # the hip, joint 0 of the 17, also for the 14 (which do not hold it)
            p, g = p - p[0], g - g[0]
        p, g = p[cols], g[cols]
        if protocol == 1:
            p = umeyama(p, g)[0]
        per_frame.append(np.linalg.norm(p - g, axis=-1).mean())
    per_frame = np.array(per_frame)
    acts = np.array([_action(seqs[i]) for i in keep])
    expected = {a: per_frame[acts == a].mean() for a in S.H36M_ACTIONS if (acts == a).any()}

    t = protocol_table(pred, gt, subj, seqs, frames, protocol, joints=joints, root_relative=root_relative,
                       exclude_damaged=exclude_damaged)  # fmt: skip
    assert t.metric == ("pa_mpjpe" if protocol == 1 else "mpjpe") and t.subjects == test_subjects
    assert t.num_frames == len(keep)
    assert list(t.actions) == list(expected)
    for a, v in expected.items():
        assert t.actions[a][0] == pytest.approx(v, rel=1e-9)
        assert t.actions[a][1] == int((acts == a).sum())
    assert t.mean_of_actions == pytest.approx(np.mean(list(expected.values())), rel=1e-9)
    assert t.all_frames == pytest.approx(per_frame.mean(), rel=1e-9)


def test_protocol_root_relative_14_subtracts_the_hip_not_the_right_hip():
    # hand case: the prediction is the ground truth with only the hip moved by (0, 0, 70) mm and the
    # whole pose shifted by (30, 40, 0). Root-relative, each of the 14 is off by the hip's -70 mm
    # in z plus nothing else: |(0, 0, -70)| = 70 mm (relative to the right hip it would be 0)
    gt = np.random.default_rng(0).normal(0, 300, (1, 17, 3))
    pred = gt + np.array([30.0, 40.0, 0.0])
    pred[0, 0] += (0.0, 0.0, 70.0)
    t = protocol_table(pred, gt, [11], ["Walking 1"], [0], 2, root_relative=True, joints="h36m14")
    assert t.all_frames == pytest.approx(70.0, rel=1e-12)
    t_abs = protocol_table(pred, gt, [11], ["Walking 1"], [0], 2, joints="h36m14")
    assert t_abs.all_frames == pytest.approx(50.0, rel=1e-12)


# ------------------------------------------------------------------------------------------------
# soft-argmax (model.py) in the documented units and frame
# ------------------------------------------------------------------------------------------------
def test_soft_argmax_one_hot_is_the_voxel_centre_and_two_peaks_the_midpoint():
    d = 16
    h = torch.full((1, 2, d, d, d), -math.inf)
    h[0, 0, 3, 7, 12] = 0.0  # one-hot: all the mass on one voxel
    h[0, 1, 2, 5, 9] = 1.0
    h[0, 1, 6, 5, 13] = 1.0  # two equal peaks
    idx = soft_argmax_3d(h, 3.0).double()
    np.testing.assert_allclose(idx[0].numpy(), [[3, 7, 12], [4, 5, 11]], atol=1e-6)
    # grid-local mm: index i of R voxels of s mm sits at (i - (R - 1) / 2) s
    cfg = DeepFuseConfig.small()
    r, s = cfg.heatmap_resolution, cfg.heatmap_voxel_size
    assert (r, s) == (16, 140.0)  # 2.24 m cube, 16^3 heatmap voxels of 140 mm (docs/model.md)
    local = DeepFuse(cfg)._decode(h, None)  # the model's own heatmaps -> joints step
    np.testing.assert_allclose(local[0].double().numpy(), (np.array([[3, 7, 12], [4, 5, 11]]) - 7.5) * 140.0,
                               atol=1e-3)  # fmt: skip
    np.testing.assert_allclose(index_to_local(idx, r, s)[0].numpy(), local[0].double().numpy(), atol=1e-3)
    # world mm through the heatmap grid (input grid downsampled by 2), against the literal formula
    grid = df.VoxelGrid(center=(100.0, -50.0, 900.0), yaw=math.pi / 6, resolution=32, voxel_size=70.0)
    heat = grid.downsample(2)
    centres = grid_centers(heat.center, heat.yaw, heat.resolution, heat.voxel_size)
    np.testing.assert_allclose(heat.to_world(idx[0, 0].numpy()), centres[3, 7, 12], atol=1e-6)
    np.testing.assert_allclose(heat.to_world(idx[0, 1].numpy()), (centres[2, 5, 9] + centres[6, 5, 13]) / 2, atol=1e-6)


# ------------------------------------------------------------------------------------------------
# Confidence: the ball at exact boundaries
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("d", [3, 5, 7, 9, 11, 15, 17, 31, 33])
def test_flat_odd_grid_counts_the_centre_and_its_six_neighbours(d, dtype):
    # flat heatmap, odd size: the mean is the centre voxel; its 6 face neighbours lie at exactly
    # 1 voxel, on the sphere, and count (the sphere is part of the ball), however the mean is
    # rounded (a rounded mean gave 5/27 at D = 3, 4/343 at D = 7 in float32).
    c = cf.heatmap_confidence(torch.zeros(1, 1, d, d, d, dtype=dtype))
    assert c.item() == pytest.approx(7 / d**3, rel=1e-5)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_mass_split_across_the_sphere_counts_on_both_sides(dtype):
    # half the mass 1 voxel before the centre, half 1 voxel after, on each axis in turn: the
    # soft-argmax is the centre and both halves lie on the sphere of radius 1: confidence 1
    for axis in range(3):
        for d in (5, 7, 9, 17, 33):
            h = torch.full((1, 1, d, d, d), -1e4, dtype=dtype)
            lo, hi = [d // 2] * 3, [d // 2] * 3
            lo[axis] -= 1
            hi[axis] += 1
            h[(0, 0, *lo)] = 0.0
            h[(0, 0, *hi)] = 0.0
            assert cf.heatmap_confidence(h).item() == pytest.approx(1.0, abs=1e-6), (axis, d, dtype)


@given(st.integers(0, 2**31 - 1), st.sampled_from([3, 5, 7, 9, 11]), st.sampled_from([1.0, math.sqrt(2.0), 2.0]))
def test_symmetric_heatmaps_match_the_exact_ball_in_both_dtypes(seed, d, radius):
    # a heatmap symmetric under the flip of each axis has its mean exactly at the centre; the
    # reference uses that exact mean, the library its rounded soft-argmax. Radii 1, sqrt 2 and 2
    # put whole shells of voxels on the sphere.
    a = np.random.default_rng(seed).normal(0, 1, (d, d, d))
    a = a + a[::-1]
    a = a + a[:, ::-1]
    a = a + a[:, :, ::-1]
    ref = ball_mass(a, 3.0, radius, mu=np.full(3, (d - 1) / 2))
    for dtype in (torch.float32, torch.float64):
        h = torch.tensor(a.copy(), dtype=dtype)[None, None]
        got = cf.heatmap_confidence(h, 3.0, radius).item()
        assert got == pytest.approx(ref, abs=1e-5), dtype
        flipped = cf.heatmap_confidence(torch.flip(h, dims=(2,)), 3.0, radius).item()
        assert flipped == pytest.approx(got, abs=1e-6)


@given(st.integers(0, 2**31 - 1))
def test_confidence_and_spread_of_random_heatmaps_against_numpy(seed):
    rng = np.random.default_rng(seed)
    shape = tuple(int(n) for n in rng.integers(2, 9, 3))
    a = rng.normal(0, 2, shape)
    h = torch.tensor(a)[None, None]
    assert cf.heatmap_confidence(h, 3.0, 1.5).item() == pytest.approx(ball_mass(a, 3.0, 1.5), abs=1e-9)
    x = 3.0 * a.ravel()
    p = np.exp(x - x.max())
    p = (p / p.sum()).reshape(shape)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    mu = (p[..., None] * idx).sum(axis=(0, 1, 2))
    spread = math.sqrt((p * ((idx - mu) ** 2).sum(axis=-1)).sum())
    assert cf.heatmap_spread(h, 3.0).item() == pytest.approx(spread, rel=1e-9)


def test_huge_radius_takes_every_voxel():
    h = torch.randn(2, 3, 4, 5, 6)
    for radius in (9.0, 1e30, 1e200):  # 1e200 squared overflows a float
        np.testing.assert_allclose(cf.heatmap_confidence(h, 3.0, radius).numpy(), 1.0, atol=1e-6)
    with pytest.raises(df.errors.ArgumentError, match="radius"):
        cf.heatmap_confidence(h, 3.0, math.inf)


# ------------------------------------------------------------------------------------------------
# Calibration and correlation statistics
# ------------------------------------------------------------------------------------------------
@given(st.integers(0, 2**31 - 1), st.integers(1, 30))
def test_isotonic_decreasing_matches_scipy(seed, n):
    rng = np.random.default_rng(seed)
    y = rng.normal(0, 10, n)
    w = rng.uniform(0.1, 5.0, n)
    ref = isotonic_regression(y, weights=w, increasing=False).x
    np.testing.assert_allclose(cf.isotonic_decreasing(y, w), ref, rtol=1e-9, atol=1e-9)


def test_calibration_fit_hand_case():
    # one joint, 4 pairs, 2 groups of 2 by confidence: knots (0.15, 0.75), group errors (40, 60)
    # violate "non-increasing", so isotonic regression pools them to 50 and 50
    conf = np.array([[0.7], [0.1], [0.8], [0.2]])
    err = np.array([[50.0], [30.0], [70.0], [50.0]])
    cal = cf.ConfidenceCalibration.fit(conf, err, bins=2)
    assert cal.knots[0] == pytest.approx((0.15, 0.75))
    assert cal.errors[0] == pytest.approx((50.0, 50.0))
    # decreasing errors keep their group means; linear in between, held beyond
    cal2 = cf.ConfidenceCalibration.fit(conf, np.array([[20.0], [80.0], [10.0], [60.0]]), bins=2)
    assert cal2.errors[0] == pytest.approx((70.0, 15.0))
    got = cal2.expected_error(np.array([[0.0], [0.15], [0.45], [0.75], [1.0]]))[:, 0]
    np.testing.assert_allclose(got, [70.0, 70.0, 42.5, 15.0, 15.0], rtol=1e-12)


def test_confidence_error_correlation_against_numpy():
    rng = np.random.default_rng(11)
    c = rng.uniform(0, 1, (40, 3))
    e = 100.0 * (1.2 - c) + rng.normal(0, 10, c.shape)
    out = cf.confidence_error_correlation(c, e)
    cc, ee = c.ravel(), e.ravel()
    rank = lambda x: np.argsort(np.argsort(x)).astype(float)  # noqa: E731 (continuous: no ties)
    assert out["spearman"] == pytest.approx(np.corrcoef(rank(cc), rank(ee))[0, 1], rel=1e-9)
    assert out["pearson"] == pytest.approx(np.corrcoef(cc, ee)[0, 1], rel=1e-9)
    order = np.argsort(cc)
    assert out["mean_error_top"] == pytest.approx(ee[order[-30:]].mean())
    assert out["mean_error_bottom"] == pytest.approx(ee[order[:30]].mean())
    per = [np.corrcoef(rank(c[:, j]), rank(e[:, j]))[0, 1] for j in range(3)]
    assert out["spearman_per_joint"] == pytest.approx(np.median(per), rel=1e-9)


# ------------------------------------------------------------------------------------------------
# Joint tables
# ------------------------------------------------------------------------------------------------
def test_h36m_tables_against_metadata():
    # the parent table of Human3.6M's metadata.xml (as the literature reproduces it)
    parents32 = [-1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 0, 11, 12, 13, 14, 12, 16, 17, 18, 19, 20, 19, 22, 12, 24, 25, 26,
                 27, 28, 27, 30]  # fmt: skip
    assert list(S.H36M_PARENTS32) == parents32
    assert len(S.H36M_JOINTS32) == S.H36M_NUM_JOINTS_RAW == 32
    raw = dict(enumerate(S.H36M_JOINTS32))
    # the 17 by their raw (metadata.xml) names, docs/conventions.md order
    assert [raw[i] for i in S.H36M_17] == [
        "Hips", "RightUpLeg", "RightLeg", "RightFoot", "LeftUpLeg", "LeftLeg", "LeftFoot", "Spine1", "Neck",
        "Head", "Site", "LeftArm", "LeftForeArm", "LeftHand", "RightArm", "RightForeArm", "RightHand",
    ]  # fmt: skip
    assert S.H36M_17_NAMES[:4] == ("Hip", "RHip", "RKnee", "RFoot") and S.H36M_17_NAMES[11] == "LShoulder"
    # the 14: the 17 without Hip, Spine and Thorax (raw 0, 12, 13), positions within the 17
    assert [S.H36M_17_NAMES[k] for k in S.H36M_14_IN_17] == [
        n for n in S.H36M_17_NAMES if n not in ("Hip", "Spine", "Thorax")
    ]
    np.testing.assert_array_equal(S.h36m_joints14(np.arange(17 * 3.0).reshape(17, 3))[:, 0],
                                  [3 * k for k in S.H36M_14_IN_17])  # fmt: skip


def test_tc_parent_table_is_a_tree_with_the_documented_bones():
    # every joint reaches the root through parents listed before it
    for j, p in enumerate(S.TC_PARENTS):
        assert (p == -1) == (j == 0) and p < j
    bones = {(S.TC_JOINTS[p], S.TC_JOINTS[j]) for j, p in enumerate(S.TC_PARENTS) if p >= 0}
    assert ("Spine3", "RightShoulder") in bones and ("Spine3", "LeftShoulder") in bones
    assert ("Hips", "RightUpLeg") in bones and ("Hips", "LeftUpLeg") in bones and ("Neck", "Head") in bones
    # bone lengths of a hand-made pose: every bone from its parent along +z by 10 * j mm
    pose = np.zeros((21, 3))
    for j in range(1, 21):
        pose[j] = pose[S.TC_PARENTS[j]] + (0.0, 0.0, 10.0 * j)
    lengths = np.linalg.norm(pose[1:] - pose[list(S.TC_PARENTS[1:])], axis=-1)
    np.testing.assert_allclose(lengths, 10.0 * np.arange(1, 21))


def test_h36m_from_studio_offsets_are_bone_lengths_in_the_joint_frame():
    # identity joint frames at the origin: each H36M joint sits at its offset (x right, y back,
    # z down) times the subject's scale; the head top 160 mm above, 8 mm in front of the Head joint
    pos = np.zeros((21, 3))
    rot = np.broadcast_to(np.eye(3), (21, 3, 3))
    out = S.h36m_from_studio(pos, rot, scale=1.1)
    assert out.shape == (32, 3)
    np.testing.assert_allclose(out[15], 1.1 * np.array([0.0, -8.0, -160.0]))
    assert np.linalg.norm(out[15] - out[14]) == pytest.approx(1.1 * math.hypot(8.0, 160.0))
    # a joint frame rotated +90 degrees about z carries its offsets with it
    rz90 = Rotation.from_rotvec([0.0, 0.0, math.pi / 2]).as_matrix()
    rot2 = np.array(rot)
    rot2[S.TC_INDEX["RightFoot"]] = rz90
    out2 = S.h36m_from_studio(pos, rot2)
    np.testing.assert_allclose(out2[4], rz90 @ np.array([0.0, -110.0, 50.0]), atol=1e-9)
