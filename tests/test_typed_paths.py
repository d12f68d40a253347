"""Paths the type check (mypy) brought out in training, evaluation, inference, the reproduction
report and the ONNX export: samples without ground truth, a report row with neither an arm nor a
``run``, the exportable "fc" head, and the batch layout :func:`model_input` builds from samples."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from deepfuse import reproduce as R
from deepfuse.errors import ArgumentError, DeepfuseError
from deepfuse.evaluation import Predictions
from deepfuse.inference import model_input
from deepfuse.model import DeepFuseConfig, FCHead
from deepfuse.onnx_export import _PooledLinearHead
from deepfuse.sample import Sample
from deepfuse.train import train_one_epoch, validate
from micro import CPU, MICRO, SPEC, micro_net, micro_samples


def _params(net: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


# --- training: a batch without ground truth ------------------------------------------------------


def test_train_one_epoch_refuses_a_batch_without_ground_truth_before_any_step():
    net = micro_net()
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    before = _params(net)
    with pytest.raises(ArgumentError, match="train_one_epoch: a batch carries no ground-truth joints") as exc:
        train_one_epoch(net, [micro_samples(joints=False)], opt, device=CPU, spec=SPEC)
    assert isinstance(exc.value, DeepfuseError) and isinstance(exc.value, ValueError)
    assert all(torch.equal(a, b) for a, b in zip(before, net.parameters()))


def test_train_one_epoch_with_ground_truth_still_steps():
    net = micro_net()
    opt = torch.optim.SGD(net.parameters(), lr=0.1)
    before = _params(net)
    res = train_one_epoch(net, [micro_samples(2)], opt, device=CPU, spec=SPEC)
    assert (res["steps"], res["samples"]) == (1, 2)
    assert any(not torch.equal(a, b) for a, b in zip(before, net.parameters()))


def test_validate_refuses_a_batch_without_ground_truth_and_scores_one_with_it():
    net = micro_net()
    net.train()
    with pytest.raises(ArgumentError, match="validate: a batch carries no ground-truth joints"):
        validate(net, [micro_samples(joints=False)], device=CPU, spec=SPEC)
    assert net.training  # back in training mode after the failed pass
    s = micro_samples()
    res = validate(net, [s], device=CPU, spec=SPEC)
    # the grid-centre baseline: every joint at the centre, the mean joint distance to it (yaw 0)
    want = np.mean([np.linalg.norm(x.joints - x.center, axis=-1).mean() for x in s])
    assert res["num_samples"] == 3
    assert res["baseline_grid_centre"] == pytest.approx(want, rel=1e-6)


# --- evaluation: a sample without ground truth ---------------------------------------------------


def test_predictions_add_refuses_a_sample_without_ground_truth_and_records_nothing():
    s = micro_samples(2)
    p = Predictions({"m": ("m_s1", "m_s2")})
    preds = {"m_s2": np.zeros((2, 21, 3))}
    p.add(preds, s, np.stack([x.center for x in s]), "hull", "all", "here")
    np.testing.assert_array_equal(p.gt[0], np.stack([s[0].joints, s[1].joints]))
    bad = [s[0], Sample(1, "walking2", 7, center=np.zeros(3))]
    with pytest.raises(ArgumentError, match=r"Predictions.add: sample S1/walking2#7 has no ground-truth joints"):
        p.add(preds, bad, np.zeros((2, 3)), "hull", "all", "here")
    assert len(p.gt) == len(p.pred["m_s2"]) == 1 and len(p.meta["frame"]) == 2


# --- reproduction report: a row that reads nothing -----------------------------------------------


def test_register_row_refuses_a_row_with_neither_an_arm_nor_a_run(monkeypatch):
    monkeypatch.setattr(R, "ROWS", list(R.ROWS))
    n = len(R.ROWS)
    with pytest.raises(ArgumentError, match="register_row: row 'extra' needs an arm"):
        R.register_row(R.Row("Extra", "extra", "a row that reads nothing"))
    assert len(R.ROWS) == n
    R.register_row(R.Row("Extra", "extra", "status row", run=lambda ctx: {"status": "skipped"}))
    R.register_row(R.Row("Extra", "extra_arm", "arm row", "vision"))
    assert [r.key for r in R.ROWS[n:]] == ["extra", "extra_arm"]
    row = R._aggregate(R.ROWS[n], {}, {})
    assert row["status"] == "skipped" and row["key"] == "extra"


def test_h36m_rows_report_not_run_without_their_data():
    rows = {r.key: r for r in R.ROWS}
    for p in (1, 2):
        assert rows[f"h36m_p{p}"].run({}) == {"status": "not run"}


# --- ONNX export: the fixed-window "fc" head ------------------------------------------------------


def test_pooled_linear_head_is_the_fc_head_with_a_fixed_window():
    cfg = DeepFuseConfig(**{**MICRO, "head": "fc", "fc_pool": 2})
    torch.manual_seed(0)
    head = FCHead(cfg).eval()
    pooled = _PooledLinearHead(head, cfg.heatmap_resolution)
    assert isinstance(pooled, FCHead) and pooled.linear is head.linear
    assert [k for k, _ in pooled.named_parameters()] == ["linear.weight", "linear.bias"]
    h = torch.randn(3, cfg.num_joints, 4, 4, 4)
    # reference: the mean of each 2^3 block, by hand, through the same linear layer
    blocks = h.reshape(3, cfg.num_joints, 2, 2, 2, 2, 2, 2).mean(dim=(3, 5, 7)).flatten(1)
    want = F.linear(blocks, head.linear.weight, head.linear.bias).reshape(-1, cfg.num_joints, 3) * head.scale
    torch.testing.assert_close(pooled(h), want, rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(pooled(h), head(h), rtol=1e-5, atol=1e-4)


# --- model_input from samples ---------------------------------------------------------------------


def test_model_input_names_a_sample_without_a_centre():
    s = micro_samples(2)
    s[1] = s[1].replace(center=None)
    with pytest.raises(ArgumentError, match=r"model_input: sample S1/walking2#1 has no grid center"):
        model_input(s, SPEC, DeepFuseConfig(**MICRO), CPU)


def test_model_input_needs_bone_quats_on_every_sample_of_a_fusion_model_only():
    s = micro_samples(2)
    s[0] = s[0].replace(bone_quats=None)
    with pytest.raises(ArgumentError, match="the fusion model needs bone_quats on every sample"):
        model_input(s, SPEC, DeepFuseConfig(**MICRO), CPU)
    inp = model_input(s, SPEC, DeepFuseConfig(**MICRO, vision_only=True), CPU)
    assert inp.bone_dirs is None


def test_model_input_stacks_device_volumes_and_targets_only_with_every_sample_s_joints():
    s = micro_samples(3)
    vols = [torch.from_numpy(x.mcv.copy()) for x in s]
    t = [x.replace(mcv=v) for x, v in zip(s, vols)]
    inp = model_input(t, SPEC, DeepFuseConfig(**MICRO), CPU)
    torch.testing.assert_close(inp.mcv, torch.stack(vols).float(), rtol=0, atol=0)
    # yaw 0: grid-local = world - centre, in float32
    want = np.stack([x.joints - x.center for x in s]).astype(np.float32)
    np.testing.assert_allclose(inp.target.numpy(), want, rtol=0, atol=1e-3)
    part = [s[0], s[1].replace(joints=None), s[2]]
    assert model_input(part, SPEC, DeepFuseConfig(**MICRO), CPU).target is None
