"""The heads run in float32 under autocast: for the same input features, the heatmap layer and the
soft-argmax / FC head under bf16 autocast give the joints of the float32 head within 0.05 mm."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from deepfuse.model import DeepFuse, DeepFuseConfig


def _net(head: str) -> DeepFuse:
    torch.manual_seed(0)
    cfg = DeepFuseConfig.small(head=head, fc_pool=2)
    net = DeepFuse(cfg).eval()
    with torch.no_grad():  # peaky heatmaps, as after training (bf16 errors matter most there)
        for st in (net.stage1, net.stage2):
            st.heatmap.weight.mul_(8.0)
            st.bn.running_mean.uniform_(-0.5, 0.5)
    return net


def _features(net: DeepFuse) -> torch.Tensor:
    g = torch.Generator().manual_seed(1)
    d = net.config.heatmap_resolution
    return torch.randn(3, net.config.channels, d, d, d, generator=g) * 2.0


@pytest.mark.parametrize("head", ["soft", "fc", "hard"])
def test_head_under_bf16_autocast_matches_float32(head):
    net = _net(head)
    feat = _features(net)
    for st, fc in ((net.stage1, getattr(net, "fc1", None)), (net.stage2, getattr(net, "fc2", None))):
        with torch.no_grad():
            ref = net._decode(st.head(feat), fc)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                h = st.head(feat)
                got = net._decode(h, fc)
        assert h.dtype == torch.float32 and got.dtype == torch.float32
        assert (got - ref).norm(dim=-1).max() <= 0.05


def test_the_same_layer_in_bf16_would_be_off_by_more():
    # the check above can fail: the heatmap layer left to autocast moves the soft-argmax joints
    net = _net("soft")
    feat = _features(net)
    st = net.stage1

    def joints(f: torch.Tensor) -> torch.Tensor:
        return net._decode(st.heatmap(F.relu(st.bn(f))), None)

    with torch.no_grad():
        ref = joints(feat)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = joints(feat)
    assert (low - ref).norm(dim=-1).mean() > 0.5
