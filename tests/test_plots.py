"""Tests of deepfuse.plots: every plot writes a non-blank PNG of the expected pixel size."""

from __future__ import annotations

import json
import os

import matplotlib
import matplotlib.image as mpimg
import numpy as np
import pytest

from deepfuse import metrics as M
from deepfuse import plots as P
from deepfuse import skeleton
from deepfuse.errors import FormatError, ShapeError

DPI = 40  # small images keep the tests fast


def _check_png(path, width_in, height_in, dpi=DPI):
    assert path.exists() and path.stat().st_size > 1000
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    assert img.shape[:2] == (round(height_in * dpi), round(width_in * dpi))
    assert img[..., :3].var() > 1e-3  # not blank
    assert not [f for f in os.listdir(path.parent) if f.endswith(".tmp")]
    return img


def _tpose(root):
    off = {1: (0, 0, 100), 2: (0, 0, 100), 3: (0, 0, 100), 4: (0, 0, 100), 5: (0, 0, 80), 6: (0, 0, 120),
           7: (-40, 0, 0), 8: (-120, 0, -20), 9: (-280, 0, 0), 10: (-250, 0, 0), 11: (40, 0, 0),
           12: (120, 0, -20), 13: (280, 0, 0), 14: (250, 0, 0), 15: (-100, 0, -20), 16: (0, 0, -420),
           17: (0, 0, -400), 18: (100, 0, -20), 19: (0, 0, -420), 20: (0, 0, -400)}  # fmt: skip
    p = np.zeros((21, 3))
    p[0] = root
    for j in range(1, 21):
        p[j] = p[skeleton.TC_PARENTS[j]] + np.array(off[j], float)
    return p


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(0)
    n = 40
    gt = np.stack([_tpose((np.sin(t / 10) * 800, 20.0 * t, 950)) for t in range(n)])
    preds = {"vision only": gt + rng.normal(size=gt.shape) * 30, "fusion": gt + rng.normal(size=gt.shape) * 20}
    partial = np.zeros(n, bool)
    partial[10:18] = True
    partial[30:33] = True
    return gt, preds, partial


def test_per_joint_bars_from_result_and_mapping(tmp_path, case):
    gt, preds, partial = case
    r = M.evaluate_predictions(preds, gt, {"partial": partial, "grid_centre": "hull"})
    p = P.plot_per_joint_errors(r, tmp_path / "pj.png", joint_set="tc16", figsize=(10, 4), dpi=DPI)
    assert p == tmp_path / "pj.png"
    _check_png(p, 10, 4)
    errs = {m: M.mpjpe(v, gt).mean(axis=0) for m, v in preds.items()}
    p2 = P.plot_per_joint_errors(errs, tmp_path / "pj2.png", joint_names=skeleton.TC_JOINTS, figsize=(8, 3), dpi=DPI)
    _check_png(p2, 8, 3)
    with pytest.raises(ShapeError, match="joint_names"):
        P.plot_per_joint_errors(errs, tmp_path / "bad.png", joint_names=["a", "b"])


def test_sequence_errors_shade_partial_frames(tmp_path, case):
    gt, preds, partial = case
    errs = {m: M.mpjpe(v, gt).mean(axis=1) for m, v in preds.items()}
    a = _check_png(P.plot_sequence_errors(errs, tmp_path / "a.png", partial=partial, figsize=(8, 3), dpi=DPI), 8, 3)
    b = _check_png(P.plot_sequence_errors(errs, tmp_path / "b.png", figsize=(8, 3), dpi=DPI), 8, 3)
    assert not np.array_equal(a, b)  # the bands are drawn
    single = P.plot_sequence_errors(errs["fusion"], tmp_path / "c.png", frames=np.arange(40) * 64, dpi=DPI)
    _check_png(single, 11, 4)
    with pytest.raises(ShapeError, match="partial"):
        P.plot_sequence_errors(errs, tmp_path / "d.png", partial=partial[:5])


def test_runs():
    assert P._runs(np.array([0, 1, 1, 0, 1], bool)) == [(1, 2), (4, 4)]
    assert P._runs(np.zeros(3, bool)) == []


def test_skeleton_overlays(tmp_path, case):
    gt, preds, _ = case
    p = P.plot_skeletons(gt, preds, tmp_path / "sk.png", frames=[0, 20, 39], panel_size=3.0, dpi=DPI)
    _check_png(p, 3.0 * 3, 3.5)
    # Other skeletons: a parents argument (a 3-joint chain) and GT alone.
    chain = np.cumsum(np.ones((2, 3, 3)) * [[0, 0, 300]], axis=1)
    p2 = P.plot_skeletons(chain, None, tmp_path / "chain.png", parents=(-1, 0, 1), ncols=1, panel_size=3.0, dpi=DPI)
    _check_png(p2, 3.0, 3.5 * 2)
    with pytest.raises(ShapeError, match="parents"):
        P.plot_skeletons(gt, preds, tmp_path / "x.png", parents=(-1, 0, 1))
    with pytest.raises(ShapeError, match="out of range"):
        P.plot_skeletons(gt, preds, tmp_path / "x.png", frames=[99])


def test_mcv_slices_beside_mattes(tmp_path):
    k, r = 4, 32
    ii, jj, kk = np.meshgrid(*[np.arange(r)] * 3, indexing="ij")
    body = ((ii - 16) ** 2 / 30 + (jj - 16) ** 2 / 20 + (kk - 16) ** 2 / 150) < 1
    mcv = np.stack([(body | (np.abs(ii - 12 - 2 * c) < 2)).astype(np.uint8) for c in range(k)])
    mattes = np.zeros((k, 120, 160), np.uint8)
    for c in range(k):
        mattes[c, 20:100, 50 + 10 * c : 90 + 10 * c] = 255
    hull = mcv.astype(float).mean(axis=0)
    p = P.plot_mcv_slices(mattes, mcv, tmp_path / "mcv.png", hull=hull, panel_size=2.0, dpi=DPI)
    _check_png(p, 2.0 * (k + 1), 2.0 * 3 * 0.95 + 0.3)
    p2 = P.plot_mcv_slices(list(mattes.astype(bool)), mcv, tmp_path / "mcv2.png", mode="max", panel_size=2.0, dpi=DPI)
    _check_png(p2, 2.0 * k, 2.0 * 2 * 0.95 + 0.3)
    with pytest.raises(ShapeError, match="mattes"):
        P.plot_mcv_slices(mattes[:2], mcv, tmp_path / "x.png")
    with pytest.raises(ShapeError, match="hull"):
        P.plot_mcv_slices(mattes, mcv, tmp_path / "x.png", hull=np.zeros((8, 8, 8)))
    with pytest.raises(ValueError, match="mode"):
        P.plot_mcv_slices(mattes, mcv, tmp_path / "x.png", mode="side")


def test_training_curves_from_records_and_jsonl(tmp_path):
    recs = [
        {"step": s, "loss": 1e5 * np.exp(-s / 300) + 50, "lr": 5e-5 * 0.2 ** (s // 500)} for s in range(0, 2000, 20)
    ]
    recs += [{"step": s, "val_mpjpe": 80 * np.exp(-s / 700) + 30} for s in range(0, 2000, 200)]
    p = P.plot_training_curves(recs, tmp_path / "tc.png", panel_size=(4, 3), dpi=DPI)
    _check_png(p, 12, 3)
    log = tmp_path / "train.jsonl"
    log.write_text("\n".join(json.dumps(r) for r in recs) + "\n\n")
    assert P.load_jsonl(log) == json.loads("[" + ",".join(json.dumps(r) for r in recs) + "]")
    p2 = P.plot_training_curves(log, tmp_path / "tc2.png", keys=["loss", "val_mpjpe"], title="run", dpi=DPI)
    _check_png(p2, 8, 3.3)
    log.write_text('{"step": 1, "loss": 2}\n{"step": 2, "loss"\n')
    with pytest.raises(FormatError, match="train.jsonl:2"):
        P.plot_training_curves(log, tmp_path / "x.png")
    with pytest.raises(ValueError, match="no training records"):
        P.plot_training_curves([], tmp_path / "x.png")


def test_plots_leave_pyplot_state_alone(tmp_path, case):
    import matplotlib.pyplot as plt

    backend = matplotlib.get_backend()
    before = plt.get_fignums()
    gt, preds, partial = case
    P.plot_sequence_errors(M.mpjpe(preds["fusion"], gt).mean(axis=1), tmp_path / "s.png", dpi=DPI)
    assert plt.get_fignums() == before
    assert matplotlib.get_backend() == backend
