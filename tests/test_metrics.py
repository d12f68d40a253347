"""Tests of deepfuse.metrics against hand-computed cases and independent references."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import least_squares
from scipy.spatial import procrustes as scipy_procrustes
from scipy.spatial.transform import Rotation

from deepfuse import metrics, skeleton
from deepfuse import metrics as M
from deepfuse.errors import ArgumentError, NonFiniteError, ShapeError
from deepfuse.metrics import ResultRow, Results, procrustes_align


def _poses(rng, n=5, j=21, spread=400.0):
    return rng.normal(size=(n, j, 3)) * spread + np.array([100.0, -2000.0, 900.0])


def _similar(gt, s, rot, t):
    """s * R @ gt_j + t for every frame (rot: (3, 3) or (N, 3, 3))."""
    return s * np.einsum("...ik,...jk->...ji", rot, gt) + t


def _reference_scipy(pred, gt):
    """Per-joint PA error rebuilt from scipy.spatial.procrustes (standardised -> gt units)."""
    out = []
    for p, g in zip(pred, gt):
        mtx1, mtx2, _ = scipy_procrustes(g, p)  # mtx2 = aligned p, in g's standardised frame
        g_c = g - g.mean(axis=0)
        norm = np.linalg.norm(g_c)
        aligned = mtx2 * norm + g.mean(axis=0)
        np.testing.assert_allclose(mtx1 * norm + g.mean(axis=0), g, atol=1e-9)
        out.append(np.linalg.norm(aligned - g, axis=-1))
    return np.array(out)


def _reference_lsq(p, g):
    """Independent least-squares fit of (rotation vector, log scale, translation) for one frame."""

    def resid(x):
        rot = Rotation.from_rotvec(x[:3]).as_matrix()
        return (np.exp(x[3]) * p @ rot.T + x[4:] - g).ravel()

    x0 = np.zeros(7)
    x0[4:] = g.mean(0) - p.mean(0)
    best = None
    for start in Rotation.random(8, random_state=1).as_rotvec():  # several starts: global optimum
        x0[:3] = start
        r = least_squares(resid, x0, xtol=1e-14, ftol=1e-14, gtol=1e-14)
        if best is None or r.cost < best.cost:
            best = r
    x = best.x
    rot = Rotation.from_rotvec(x[:3]).as_matrix()
    aligned = np.exp(x[3]) * p @ rot.T + x[4:]
    return np.linalg.norm(aligned - g, axis=-1)


# ------------------------------------------------------------------------------------------------
# mpjpe / procrustes / pa_mpjpe
# ------------------------------------------------------------------------------------------------


def test_mpjpe_hand_computed():
    gt = np.zeros((2, 3, 3))
    pred = np.array([[[0, 0, 0], [3, 4, 0], [0, 0, -2]], [[1, 2, 2], [0, 0, 0], [6, 0, 8]]], float)
    e = M.mpjpe(pred, gt)
    assert e.shape == (2, 3)
    np.testing.assert_allclose(e, [[0, 5, 2], [3, 0, 10]])
    assert M.mpjpe(gt + 7.0, gt + 7.0).max() == 0.0


def test_mpjpe_bad_input():
    with pytest.raises(ShapeError, match="same shape"):
        M.mpjpe(np.zeros((2, 21, 3)), np.zeros((2, 17, 3)))
    with pytest.raises(ShapeError, match="pred"):
        M.mpjpe(np.zeros((2, 21, 2)), np.zeros((2, 21, 2)))
    bad = np.zeros((2, 4, 3))
    bad[1, 2, 0] = np.nan
    with pytest.raises(NonFiniteError, match="gt"):
        M.mpjpe(np.zeros((2, 4, 3)), bad)


def test_pa_identity_is_zero():
    rng = np.random.default_rng(0)
    gt = _poses(rng)
    np.testing.assert_allclose(M.pa_mpjpe(gt, gt), 0.0, atol=1e-9)
    np.testing.assert_allclose(M.procrustes_align(gt, gt), gt, atol=1e-9)


@pytest.mark.parametrize("shrink", [1e-4, 1e-20, 1e-90])
def test_a_tiny_but_not_degenerate_prediction_is_still_scaled(shrink):
    """Only a prediction without spread (variance ~0) is treated as degenerate (scale 0): one the
    size of a grain of sand, ``shrink`` x a real pose, still has its shape, so the similarity fit
    scales it up exactly (a degeneracy threshold of, say, 1e-3 mm^2 would give the gt mean)."""
    rng = np.random.default_rng(7)
    gt = _poses(rng, n=3)
    rots = Rotation.random(3, random_state=8).as_matrix()
    pred = _similar(gt, shrink, rots, shrink * np.array([10.0, -5.0, 3.0]))
    aligned, s_hat, _, _ = M.procrustes_align(pred, gt, return_transform=True)
    np.testing.assert_allclose(s_hat, 1 / shrink, rtol=1e-6)
    np.testing.assert_allclose(aligned, gt, atol=1e-6)
    assert float(M.pa_mpjpe(pred, gt).max()) < 1e-6


def test_known_similarity_recovered_exactly():
    rng = np.random.default_rng(1)
    gt = _poses(rng, n=4)
    rots = Rotation.random(4, random_state=2).as_matrix()
    s, t = 1.7, np.array([250.0, -40.0, 1300.0])
    pred = _similar(gt, s, rots, t)
    aligned, s_hat, r_hat, t_hat = M.procrustes_align(pred, gt, return_transform=True)
    np.testing.assert_allclose(aligned, gt, atol=1e-8)
    np.testing.assert_allclose(s_hat, 1 / s, rtol=1e-12)
    np.testing.assert_allclose(r_hat, np.transpose(rots, (0, 2, 1)), atol=1e-12)
    np.testing.assert_allclose(t_hat, -np.einsum("nki,k->ni", rots, t) / s, atol=1e-8)
    np.testing.assert_allclose(
        s_hat[:, None, None] * pred @ np.transpose(r_hat, (0, 2, 1)) + t_hat[:, None], gt, atol=1e-8
    )
    np.testing.assert_allclose(M.pa_mpjpe(pred, gt), 0.0, atol=1e-8)
    # MPJPE of the same prediction is large: PA really did the work.
    assert M.mpjpe(pred, gt).mean() > 100


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    njoints=st.integers(3, 32),
    log_scale=st.floats(-3.0, 3.0),
    trans=st.lists(st.floats(-1e4, 1e4), min_size=3, max_size=3),
)
def test_pa_of_similarity_transform_is_zero(seed, njoints, log_scale, trans):
    rng = np.random.default_rng(seed)
    gt = _poses(rng, n=2, j=njoints)
    rot = Rotation.random(random_state=seed).as_matrix()
    s = float(np.exp(log_scale))
    pred = _similar(gt, s, rot, np.array(trans))
    e = M.pa_mpjpe(pred, gt)
    assert e.shape == (2, njoints)
    assert e.max() < 1e-6 * (1 + np.abs(gt).max())


def test_pa_non_similar_matches_independent_references():
    rng = np.random.default_rng(3)
    gt = _poses(rng, n=3, j=17)
    rot = Rotation.random(random_state=4).as_matrix()
    pred = _similar(gt, 0.8, rot, np.array([10.0, 20.0, 30.0])) + rng.normal(size=gt.shape) * 40.0
    e = M.pa_mpjpe(pred, gt)
    # Not the authors' bug (the aligned prediction compared with itself gives 0 everywhere): the
    # error against the ground truth is the residual of the best similarity fit, here ~ the noise.
    assert e.mean() > 5.0
    np.testing.assert_allclose(e, np.linalg.norm(M.procrustes_align(pred, gt) - gt, axis=-1), atol=1e-9)
    # The aligned prediction itself against scipy.spatial.procrustes, mapped back to gt's units
    # (scipy standardises both poses: centred, unit Frobenius norm), and the error is its distance to gt.
    ref_aligned = []
    for p, g in zip(pred, gt):
        _, mtx2, _ = scipy_procrustes(g, p)
        g_mean = g.mean(axis=0)
        ref_aligned.append(mtx2 * np.linalg.norm(g - g_mean) + g_mean)
    ref_aligned = np.array(ref_aligned)
    np.testing.assert_allclose(M.procrustes_align(pred, gt), ref_aligned, rtol=1e-9, atol=1e-7)
    np.testing.assert_allclose(e, _reference_scipy(pred, gt), rtol=1e-7, atol=1e-7)
    for f in range(3):
        np.testing.assert_allclose(e[f], _reference_lsq(pred[f], gt[f]), rtol=1e-5, atol=1e-5)


def test_pa_never_uses_a_reflection():
    rng = np.random.default_rng(5)
    gt = _poses(rng, n=1, j=12)
    mirrored = gt * np.array([-1.0, 1.0, 1.0])  # a reflection is not a similarity transform
    aligned, s, rot, _ = M.procrustes_align(mirrored, gt, return_transform=True)
    assert np.linalg.det(rot[0]) == pytest.approx(1.0)
    assert s[0] > 0
    e = M.pa_mpjpe(mirrored, gt)
    assert e.mean() > 10.0  # an unconstrained orthogonal Procrustes fit would give 0
    np.testing.assert_allclose(e[0], _reference_lsq(mirrored[0], gt[0]), rtol=1e-5, atol=1e-5)


def test_pa_rms_not_above_mpjpe_rms():
    rng = np.random.default_rng(6)
    gt = _poses(rng, n=20)
    pred = gt + rng.normal(size=gt.shape) * 30 + 15
    rms = lambda e: np.sqrt((e**2).mean(axis=1))  # noqa: E731
    assert np.all(rms(M.pa_mpjpe(pred, gt)) <= rms(M.mpjpe(pred, gt)) + 1e-9)


def test_pa_without_scale_is_rigid():
    rng = np.random.default_rng(7)
    gt = _poses(rng, n=2)
    rot = Rotation.random(random_state=8).as_matrix()
    np.testing.assert_allclose(M.pa_mpjpe(_similar(gt, 1.0, rot, 5.0), gt, scale=False), 0, atol=1e-8)
    assert M.pa_mpjpe(_similar(gt, 2.0, rot, 5.0), gt, scale=False).mean() > 50
    np.testing.assert_allclose(M.pa_mpjpe(_similar(gt, 2.0, rot, 5.0), gt), 0, atol=1e-8)


def test_pa_degenerate_and_leading_dims():
    rng = np.random.default_rng(9)
    gt = _poses(rng, n=2, j=6)
    collapsed = np.zeros_like(gt)
    aligned = M.procrustes_align(collapsed, gt)
    assert np.all(np.isfinite(aligned))
    np.testing.assert_allclose(aligned, np.broadcast_to(gt.mean(axis=1, keepdims=True), gt.shape), atol=1e-9)
    # collapsed at a point away from the origin (frame 0) next to an ordinary frame (frame 1):
    # the documented s = 0 for the collapsed frame, so t is the gt centroid and the transform
    # reproduces the aligned joints; the ordinary frame keeps its own s > 0
    point = np.array([250.0, -40.0, 1300.0])
    pred = np.stack([np.broadcast_to(point, gt[0].shape), gt[1] * 0.5 + 7.0])
    al, s_, rot, t = M.procrustes_align(pred, gt, return_transform=True)
    assert s_.shape == (2,) and s_[0] == 0.0
    assert s_[1] == pytest.approx(2.0, rel=1e-12)
    np.testing.assert_allclose(t[0], gt[0].mean(axis=0), atol=1e-9)
    np.testing.assert_allclose(al[0], np.broadcast_to(gt[0].mean(axis=0), gt[0].shape), atol=1e-9)
    np.testing.assert_allclose(al, s_[:, None, None] * pred @ np.swapaxes(rot, -1, -2) + t[:, None], atol=1e-9)
    np.testing.assert_allclose(al[1], gt[1], atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    g4 = _poses(rng, n=6, j=5).reshape(2, 3, 5, 3)
    p4 = g4 + rng.normal(size=g4.shape) * 10
    e4 = M.pa_mpjpe(p4, g4)
    assert e4.shape == (2, 3, 5)
    np.testing.assert_allclose(e4.reshape(6, 5), M.pa_mpjpe(p4.reshape(6, 5, 3), g4.reshape(6, 5, 3)))


# ------------------------------------------------------------------------------------------------
# Joint sets
# ------------------------------------------------------------------------------------------------


def test_default_joint_sets():
    tc = M.default_joint_sets(21)
    assert [s.name for s in tc] == ["tc21", "tc16"]
    assert tc[1].indices == skeleton.TC_EVAL16
    assert tc[1].names[1] == "RightUpLeg" and tc[0].names == skeleton.TC_JOINTS
    h17 = M.default_joint_sets(17)
    assert [s.name for s in h17] == ["h36m17", "h36m14"]
    # H36M_14 are indices into the 32 joints; within the 17 they are positions.
    assert [skeleton.H36M_17[i] for i in h17[1].indices] == list(skeleton.H36M_14)
    assert len(h17[1].indices) == 14 and 0 not in h17[1].indices
    h32 = M.default_joint_sets(32)
    assert h32[0].indices == skeleton.H36M_17 and h32[1].indices == skeleton.H36M_14
    assert h32[1].names == h17[1].names
    assert M.default_joint_sets(5)[0].name == "all"
    with pytest.raises(ShapeError):
        M.default_joint_sets(17, "totalcapture")


# ------------------------------------------------------------------------------------------------
# Evaluator
# ------------------------------------------------------------------------------------------------


def _tc_case(n=30, seed=10):
    rng = np.random.default_rng(seed)
    gt = _poses(rng, n=n)
    preds = {
        "stage1": gt + rng.normal(size=gt.shape) * 40,
        "stage2_vision": gt + rng.normal(size=gt.shape) * 30,
        "stage2_fusion": gt + rng.normal(size=gt.shape) * 20,
    }
    subjects = (["S1"] * 12) + (["s2"] * 6) + (["S4"] * 8) + ([5] * 4)
    sequences = (["walking2"] * 5 + ["acting3"] * 7) + (["freestyle3"] * 6) + (["walking2"] * 8) + (["acting3"] * 4)
    partial = [i % 3 == 0 for i in range(n)]
    meta = {
        "subject": subjects,
        "sequence": sequences,
        "partial": partial,
        "frame": np.arange(n),
        "camera_subset": "all8",
        "grid_centre": "hull",
    }
    return preds, gt, meta


def _counts(rows):
    return {g: r.count for g, r in rows.items()}


def test_evaluator_groups_counts_and_values():
    preds, gt, meta = _tc_case()
    r = M.evaluate_predictions(preds, gt, meta, dataset="totalcapture")
    assert r.meta["methods"] == r.stages == ["stage1", "stage2_vision", "stage2_fusion"]
    assert r.meta["grid_centre"] == "hull" and r.meta["stride"] == 1
    assert r.meta["num_frames"] == 30
    e = M.mpjpe(preds["stage2_fusion"], gt)
    fm = e.mean(axis=1)
    over = r.get("stage2_fusion", "tc21", "mpjpe")
    assert over.count == 30 and over.value == pytest.approx(e.mean())
    assert r.value("stage2_fusion", "tc21", "mpjpe", "frame_stats", "median") == pytest.approx(np.median(fm))
    assert r.value("stage2_fusion", "tc21", "mpjpe", "frame_stats", "max") == pytest.approx(fm.max())

    def g(kind):
        return r.groups(kind, "stage2_fusion", "tc21", "mpjpe")

    assert _counts(g("subject")) == {"S1": 12, "S2": 6, "S4": 8, "S5": 4}  # "s2" and 5: one spelling
    assert list(g("subject")) == ["S1", "S2", "S4", "S5"]
    assert _counts(g("sequence")) == {"acting3": 11, "freestyle3": 6, "walking2": 13}
    assert _counts(g("action")) == {"acting": 11, "freestyle": 6, "walking": 13}
    assert _counts(g("seen")) == {"seen": 18, "unseen": 12}
    assert _counts(g("partial")) == {"full": 20, "partial": 10}
    assert g("seen_action")["unseen/acting"].count == 4
    assert g("seen_action")["seen/walking"].count == 5
    seqs = np.array(meta["sequence"])
    assert g("sequence")["walking2"].value == pytest.approx(fm[seqs == "walking2"].mean())
    part = np.array(meta["partial"])
    assert g("partial")["partial"].value == pytest.approx(fm[part].mean())
    assert g("seen")["unseen"].value == pytest.approx(fm[18:].mean())
    means = [fm[seqs == s].mean() for s in ("acting3", "freestyle3", "walking2")]
    moa = r.get("stage2_fusion", "tc21", "mpjpe", "mean_of_actions")
    assert moa.value == pytest.approx(np.mean(means)) and moa.count == 3
    pj = g("joint")
    assert list(pj) == list(skeleton.TC_JOINTS)
    assert pj["LeftHand"].value == pytest.approx(e[:, 14].mean()) and pj["LeftHand"].count == 30
    assert r.breakdowns() == ["sequence", "action", "subject", "seen", "seen_action", "partial", "camera_subset",
                              "grid_centre"]  # fmt: skip


def test_evaluator_joint_subsets_align_on_the_subset():
    preds, gt, meta = _tc_case()
    r = M.evaluate_predictions(preds, gt, meta)
    idx = list(skeleton.TC_EVAL16)
    p = preds["stage1"]
    assert r.value("stage1", "tc16", "mpjpe") == pytest.approx(M.mpjpe(p[:, idx], gt[:, idx]).mean())
    assert r.value("stage1", "tc16", "pa_mpjpe") == pytest.approx(M.pa_mpjpe(p[:, idx], gt[:, idx]).mean())
    assert r.value("stage1", "tc21", "pa_mpjpe") == pytest.approx(M.pa_mpjpe(p, gt).mean())
    assert list(r.groups("joint", "stage1", "tc16")) == [skeleton.TC_JOINTS[i] for i in idx]
    with pytest.raises(KeyError, match="tc99"):
        r.value("stage1", "tc99")


def test_evaluator_h36m_32_and_17_agree():
    rng = np.random.default_rng(11)
    gt32 = _poses(rng, n=8, j=32)
    p32 = gt32 + rng.normal(size=gt32.shape) * 25
    meta = {"subject": "S11", "sequence": ["Walking 1"] * 4 + ["Directions"] * 4}
    r32 = M.evaluate_predictions({"m": p32}, gt32, meta)
    h17 = list(skeleton.H36M_17)
    r17 = M.evaluate_predictions({"m": p32[:, h17]}, gt32[:, h17], meta)
    for js in ("h36m17", "h36m14"):
        for mt in M.METRICS:
            assert r32.value("m", js, mt) == pytest.approx(r17.value("m", js, mt))
            assert r32.groups("joint", "m", js, mt).keys() == r17.groups("joint", "m", js, mt).keys()
    assert r17.meta["joint_sets"]["h36m14"]["names"] == r32.meta["joint_sets"]["h36m14"]["names"]
    assert set(r32.groups("action", "m", "h36m14")) == {"Walking", "Directions"}
    assert r32.groups("seen", "m", "h36m14") == {}  # unknown for H36M


def test_stride_and_recorded_settings():
    rng = np.random.default_rng(12)
    gt = _poses(rng, n=130, j=17)
    pred = gt + 3.0
    meta = {"subject": "S9", "sequence": "Eating 1", "grid_centre": "gt"}
    ev = M.Evaluator(stride=64)
    assert ev.add({"a": pred}, gt, meta) == 3  # frames 0, 64, 128 (running count)
    r = ev.result()
    assert r.meta["stride"] == 64 and r.meta["num_frames_input"] == 130 and r.meta["num_frames"] == 3
    assert r.meta["grid_centre"] == "gt"
    assert list(ev.frame_meta()["frame"]) == [0, 64, 128]
    assert all(row.count == 3 for row in r.select(breakdown="overall"))
    # Frame indices from the metadata drive the stride.
    ev2 = M.Evaluator(stride=2)
    assert ev2.add({"a": pred[:4]}, gt[:4], {"frame": [3, 4, 5, 6]}) == 2
    with pytest.raises(ValueError, match="stride"):
        M.Evaluator(stride=0)


def test_mixed_grid_centre_and_defaults():
    preds, gt, meta = _tc_case()
    meta = dict(meta, grid_centre=["gt"] * 10 + ["hull"] * 20)
    r = M.evaluate_predictions(preds, gt, meta)
    assert r.meta["grid_centre"] == "mixed(gt,hull)"
    assert r.groups("grid_centre", "stage1", "tc21")["gt"].count == 10
    r2 = M.evaluate_predictions({"x": gt}, gt, None)
    assert r2.meta["grid_centre"] == "unspecified"
    assert r2.breakdowns() == ["grid_centre"]
    assert r2.groups("grid_centre", "x", "tc21") == {
        "unspecified": M.ResultRow("x", "tc21", "mpjpe", "grid_centre", "unspecified", 0.0, 30)
    }
    r3 = M.evaluate_predictions({"x": gt}, gt, None, grid_centre="previous")
    assert r3.meta["grid_centre_modes"] == ["previous"]


def test_seen_explicit_overrides_subject_table():
    preds, gt, meta = _tc_case()
    r = M.evaluate_predictions(preds, gt, dict(meta, seen=False), dataset="totalcapture")
    seen = r.groups("seen", "stage1", "tc21")
    assert list(seen) == ["unseen"] and seen["unseen"].count == 30
    assert seen["unseen"].value == pytest.approx(M.mpjpe(preds["stage1"], gt).mean())
    r2 = M.evaluate_predictions(preds, gt, meta, seen_subjects=["s4"])  # any spelling of S4
    assert r2.groups("seen", "stage1", "tc21")["seen"].count == 8


def test_incremental_and_records_equal_one_shot():
    preds, gt, meta = _tc_case()
    one = M.evaluate_predictions(preds, gt, meta)
    ev = M.Evaluator()
    for sl in (slice(0, 7), slice(7, 19), slice(19, 30)):
        ev.add(
            {k: v[sl] for k, v in preds.items()},
            gt[sl],
            {k: (v[sl] if not isinstance(v, str) else v) for k, v in meta.items()},
        )
    assert _close(ev.result(), one)
    ev2 = M.Evaluator()
    records = [
        {"gt": gt[i], "predictions": {k: v[i] for k, v in preds.items()},
         **{k: (v if isinstance(v, str) else v[i]) for k, v in meta.items()}}
        for i in range(30)
    ]  # fmt: skip
    ev2.add_records(records)
    assert _close(ev2.result(), one)
    np.testing.assert_allclose(ev2.frame_errors("stage1"), M.mpjpe(preds["stage1"], gt).mean(axis=1))
    assert ev2.joint_errors("stage1", "pa_mpjpe", "tc16").shape == (30, 16)


def _close(a, b):
    """Same keys and counts, values equal to 1e-12 (summation order may differ)."""
    if a.meta != b.meta or [r.key() for r in a.rows] != [r.key() for r in b.rows]:
        return False
    return all(x.count == y.count and x.value == pytest.approx(y.value, rel=1e-12, abs=1e-12)
               for x, y in zip(a.rows, b.rows))  # fmt: skip


def test_root_relative_option():
    preds, gt, meta = _tc_case()
    shifted = {"m": gt + np.array([50.0, 0.0, 0.0])}
    r = M.evaluate_predictions(shifted, gt, meta, root_joint=0)
    assert r.meta["root_joint"] == 0
    assert r.value("m", "tc21") == pytest.approx(0.0, abs=1e-9)
    r_abs = M.evaluate_predictions(shifted, gt, meta)
    assert r_abs.value("m", "tc21") == pytest.approx(50.0)


def test_custom_joint_sets():
    preds, gt, meta = _tc_case()
    r = M.evaluate_predictions(preds, gt, meta, joint_sets={"legs": [15, 16, 17]})
    assert r.joint_sets == ["legs"]
    assert list(r.groups("joint", "stage1", "legs")) == ["RightUpLeg", "RightLeg", "RightFoot"]
    js = M.JointSet("two", (0, 1), ("a", "b"))
    r2 = M.evaluate_predictions(preds, gt, meta, joint_sets=[js])
    assert list(r2.groups("joint", "stage1", "two")) == ["a", "b"]
    with pytest.raises(ShapeError, match="out of range"):
        M.evaluate_predictions(preds, gt, meta, joint_sets={"bad": [0, 21]})
    # a negative index would silently pick a joint from the end (numpy indexing): refused too
    with pytest.raises(ShapeError, match="index -1 out of range"):
        M.evaluate_predictions(preds, gt, meta, joint_sets={"bad": [0, -1]})


def test_evaluator_bad_input():
    preds, gt, meta = _tc_case()
    with pytest.raises(ValueError, match="unknown field 'subjet'"):
        M.evaluate_predictions(preds, gt, {"subjet": "S1"})
    with pytest.raises(ShapeError, match="meta\\['sequence'\\]"):
        M.evaluate_predictions(preds, gt, {"sequence": ["a", "b"]})
    with pytest.raises(ShapeError, match="stage1"):
        M.evaluate_predictions(dict(preds, stage1=preds["stage1"][:, :5]), gt, meta)
    bad = preds["stage1"].copy()
    bad[3, 4, 1] = np.inf
    with pytest.raises(NonFiniteError, match="stage1"):
        M.evaluate_predictions(dict(preds, stage1=bad), gt, meta)
    with pytest.raises(ValueError, match="subject"):
        M.evaluate_predictions(preds, gt, dict(meta, subject="walker"))
    ev = M.Evaluator()
    ev.add(preds, gt, meta)
    with pytest.raises(ValueError, match="methods"):
        ev.add({"stage1": gt}, gt, meta)
    with pytest.raises(ValueError, match="no frames"):
        M.Evaluator().result()


# ------------------------------------------------------------------------------------------------
# Files and tables
# ------------------------------------------------------------------------------------------------


def test_json_round_trip_and_atomic(tmp_path):
    preds, gt, meta = _tc_case()
    r = M.evaluate_predictions(preds, gt, meta)
    path = M.write_json(r, tmp_path / "sub" / "eval.json")
    assert path == tmp_path / "sub" / "eval.json"
    back = M.read_json(path)
    assert back == r and back.value("stage2_fusion", "tc16", "pa_mpjpe") == r.value("stage2_fusion", "tc16", "pa_mpjpe")
    d = json.loads(path.read_text())
    assert d["meta"]["grid_centre"] == "hull" and d["columns"] == list(M.RESULT_COLUMNS)
    assert d["rows"][0] == ["stage1", "tc21", "mpjpe", "overall", "all", r.value("stage1", "tc21"), 30]
    # A failing write leaves the previous file intact and no temp file behind.
    with pytest.raises(TypeError):
        M.write_json(r.with_meta(x=object()), path)
    assert M.read_json(path) == r
    assert os.listdir(tmp_path / "sub") == ["eval.json"]
    with pytest.raises(ValueError, match="results table"):
        M.Results.from_dict({"meta": {}, "results": {}})


def test_atomic_write_cleans_up_when_rename_fails(tmp_path, monkeypatch):
    path = M.write_json(M.Results(()), tmp_path / "eval.json")
    before = path.read_bytes()

    def boom(src, dst):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError, match="disk full"):
        M.write_json(M.Results((), {"x": 1}), path)
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["eval.json"]


def test_csv_round_trip(tmp_path):
    preds, gt, meta = _tc_case()
    meta = dict(meta, sequence=["walk, fast"] * 30)  # a comma needs quoting
    r = M.evaluate_predictions(preds, gt, meta)
    path = M.write_csv(r, tmp_path / "eval.csv")
    rows = M.read_csv(path)
    assert rows == M.result_rows(r)
    assert path.read_text().splitlines()[0] == ",".join(M.RESULT_COLUMNS)
    kinds = {row["breakdown"] for row in rows}
    assert {"overall", "mean_of_actions", "joint", "sequence", "subject", "partial"} <= kinds
    over = [x for x in rows if x["breakdown"] == "overall"]
    assert len(over) == 3 * 2 * 2  # methods x metrics x joint sets
    one = next(x for x in rows if x["stage"] == "stage2_fusion" and x["metric"] == "pa_mpjpe"
               and x["breakdown"] == "joint" and x["group"] == "Head" and x["joint_set"] == "tc16")  # fmt: skip
    head = skeleton.TC_JOINTS.index("Head")
    expect = M.pa_mpjpe(preds["stage2_fusion"][:, list(skeleton.TC_EVAL16)], gt[:, list(skeleton.TC_EVAL16)])
    assert one["value"] == pytest.approx(expect[:, list(skeleton.TC_EVAL16).index(head)].mean())
    assert one["count"] == 30
    assert os.listdir(tmp_path) == ["eval.csv"]


def test_format_table():
    preds, gt, meta = _tc_case()
    r = M.evaluate_predictions(preds, gt, meta)
    text = M.format_table(r, per_joint=True)
    assert "Grid centre: **hull**" in text and "stride: 1" in text
    v = r.value("stage2_fusion", "tc16", "pa_mpjpe")
    assert f"{v:.1f}" in text
    assert "| method | MPJPE tc21 | PA-MPJPE tc21 | MPJPE tc16 | PA-MPJPE tc16 |" in text
    assert "### By partial" in text and "full (n=20)" in text and "### Per joint, tc16" in text
    assert "### By camera subset" not in text  # a single group adds nothing to the overall table
    small = M.format_table(r, joint_sets=["tc16"], metrics=["mpjpe"], groups=False)
    assert "### By" not in small and "stage1" in small


def test_camera_subsets_on_the_same_frames():
    rng = np.random.default_rng(13)
    gt = _poses(rng, n=10)
    ev = M.Evaluator(stride=3)
    for name, noise in (("all8", 10.0), ("cams1-4", 30.0)):
        kept = ev.add({"fusion": gt + rng.normal(size=gt.shape) * noise}, gt,
                      {"subject": "S1", "sequence": "walking2", "camera_subset": name})  # fmt: skip
        assert kept == 4  # frames 0, 3, 6, 9 for each subset
    r = ev.result()
    groups = r.groups("camera_subset", "fusion", "tc21")
    assert list(groups) == ["all8", "cams1-4"] and groups["all8"].count == 4
    assert groups["all8"].value < groups["cams1-4"].value
    assert r.meta["camera_subsets"] == ["all8", "cams1-4"]
    assert list(ev.frame_meta()["frame"]) == [0, 3, 6, 9] * 2


# --- procrustes_align's return forms, joint indices, Results lookups ------------------------------


def test_procrustes_align_return_forms():
    pred = np.array([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])
    gt = 2.0 * pred + np.array([10.0, 20.0, 30.0])  # scale 2, no rotation, a shift
    aligned = procrustes_align(pred, gt)
    assert isinstance(aligned, np.ndarray) and aligned.shape == (1, 3, 3)
    np.testing.assert_allclose(aligned, gt, atol=1e-12)
    al, s, rot, t = procrustes_align(pred, gt, return_transform=True)
    np.testing.assert_allclose(al, gt, atol=1e-12)
    np.testing.assert_allclose(s, [2.0], atol=1e-12)
    np.testing.assert_allclose(rot, np.eye(3)[None], atol=1e-12)
    np.testing.assert_allclose(t, [[10.0, 20.0, 30.0]], atol=1e-12)


def test_joint_indices_are_ints_and_the_first_bad_one_is_named():
    assert metrics._indices([1, 2.0, np.int64(3)], "js") == (1, 2, 3)
    assert all(type(i) is int for i in metrics._indices([np.int32(4), 5.0], "js"))
    with pytest.raises(ArgumentError, match=r"^js: indices\[1\]: expected an integer joint index, got 2.5$"):
        metrics._indices([0, 2.5, "x"], "js")


def test_results_lookup_index_is_no_argument_nor_in_repr():
    rows = (ResultRow("s2", "tc21", "mpjpe", "overall", "all", 12.5, 3),)
    res = Results(rows, {"a": 1})
    assert res.get("s2") is rows[0] and res.value("s2") == 12.5
    assert res.get("s2", "tc16") is None
    assert Results(()).get("s2") is None  # no rows: no joint set to default to
    assert "_index" not in repr(res)
    with pytest.raises(TypeError):
        Results(rows, {}, {})  # _index is not an argument
    again = Results.from_dict(res.to_dict())
    assert again == res and again.get("s2") == rows[0]
