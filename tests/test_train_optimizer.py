"""Training-step details the end-to-end runs cannot see: gradient-norm clipping on the plain
(no GradScaler) path of :func:`deepfuse.train.train_one_epoch`, and the ``optim`` section's
values reaching the optimiser that training builds (``_setup_model``)."""

from __future__ import annotations

import pytest
import torch

from deepfuse import train as T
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
