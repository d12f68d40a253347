"""Training-step details the end-to-end runs cannot see: gradient-norm clipping on the plain
(no GradScaler) path of :func:`deepfuse.train.train_one_epoch`, the ``optim`` section's values
reaching the optimiser that training builds (``_setup_model``), and a batch without ground-truth
joints, which ``train_one_epoch`` and ``validate`` refuse before any step (``validate`` scores
one with them against the grid-centre baseline)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepfuse import train as T
from deepfuse.errors import ArgumentError, DeepfuseError
from deepfuse.train import train_one_epoch, validate
from deepfuse.train_config import load_config
from micro import CPU, MICRO, SPEC, micro_net, micro_samples


def _one_sgd_step(grad_clip: float | None) -> torch.Tensor:
    """The parameter change (flattened) of one plain-SGD step (lr 1, no momentum: the change is
    minus the gradient that reached ``optimizer.step``) from the same seeded network and batch."""
    net = micro_net()
    before = torch.cat([p.detach().reshape(-1).clone() for p in net.parameters()])
    opt = torch.optim.SGD(net.parameters(), lr=1.0)
    res = T.train_one_epoch(net, [micro_samples(2)], opt, device=CPU, spec=SPEC, grad_clip=grad_clip)
    assert res["steps"] == 1
    return torch.cat([p.detach().reshape(-1) for p in net.parameters()]) - before


def test_grad_clip_on_the_plain_path_clips_the_gradient_norm():
    free = _one_sgd_step(None).double()
    norm = float(free.norm())
    clip = norm / 50.0  # well below the gradient's norm
    assert norm > 1e-3 and clip > 0
    clipped = _one_sgd_step(clip).double()
    # clip_grad_norm_ scales every gradient by clip / (norm + 1e-6): the same direction, norm ~ clip
    assert float(clipped.norm()) == pytest.approx(clip, rel=1e-4)
    torch.testing.assert_close(clipped, free * (clip / norm), rtol=1e-4, atol=1e-7 * norm)
    # a clip above the gradient's norm changes nothing
    torch.testing.assert_close(_one_sgd_step(norm * 10.0).double(), free, rtol=1e-5, atol=1e-9 * norm)


def _optimizer(optim: dict) -> torch.optim.Optimizer:
    cfg = load_config({"model": {"preset": None, **MICRO}, "optim": optim})
    model, optimizer, scheduler, scaler = T._setup_model(cfg, CPU, distributed=False)
    assert scaler is None and list(optimizer.param_groups[0]["params"]) == list(model.parameters())
    return optimizer


@pytest.mark.parametrize("name, cls", [("rmsprop", torch.optim.RMSprop), ("adam", torch.optim.Adam),
                                       ("adamw", torch.optim.AdamW)])  # fmt: skip
def test_the_optim_section_reaches_the_optimiser(name, cls):
    opt = _optimizer({"name": name, "lr": 3e-4, "eps": 1e-6, "weight_decay": 0.125})
    assert type(opt) is cls
    group = opt.param_groups[0]
    assert (group["lr"], group["eps"], group["weight_decay"]) == (3e-4, 1e-6, 0.125)


def test_rmsprop_gets_weight_decay_alpha_and_momentum_from_the_config():
    group = _optimizer({"name": "rmsprop", "weight_decay": 0.25, "alpha": 0.9, "momentum": 0.5}).param_groups[0]
    assert (group["weight_decay"], group["alpha"], group["momentum"]) == (0.25, 0.9, 0.5)
    # and the defaults: no decay unless asked for
    group = _optimizer({"name": "rmsprop"}).param_groups[0]
    assert (group["weight_decay"], group["alpha"], group["momentum"]) == (0.0, 0.99, 0.0)


# --- a batch without ground-truth joints: train_one_epoch and validate ----------------------------


def _params(net: torch.nn.Module) -> list[torch.Tensor]:
    return [p.detach().clone() for p in net.parameters()]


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
