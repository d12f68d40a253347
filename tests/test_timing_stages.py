"""deepfuse.timing: the stage timer's summary order and the staged forward pass
on integer volumes, against hand-made expectations and :meth:`DeepFuse.forward` itself."""

from __future__ import annotations

import torch

from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.timing import StageTimer, staged_forward
from test_predict import TINY


def test_summary_puts_total_last_even_when_recorded_first():
    """``summary()`` lists the stages in pipeline order, stages not in :data:`STAGES` next and
    ``total`` last, whatever order the samples came in: a ``total`` recorded before a custom stage
    ``my_stage`` still comes after it (and only once)."""
    t = StageTimer()
    t.add("total", 0.004)
    t.add("my_stage", 0.001)
    t.add("stage2", 0.002)
    assert list(t.summary()) == ["stage2", "my_stage", "total"]


def test_staged_forward_clamps_integer_volumes_as_forward_does():
    """An integer (uint8) network input holding values above 1 (255 for an occupied voxel) is
    clamped to 0/1 by :meth:`DeepFuse.forward`; :func:`staged_forward` must do the same, so both
    give the same outputs, and the same as the 0/1 volume itself."""
    torch.manual_seed(3)
    net = DeepFuse(DeepFuseConfig(num_cameras=3, **TINY)).eval()
    occ = torch.rand(1, 3, 16, 16, 16) < 0.3
    mcv255 = occ.to(torch.uint8) * 255
    dirs = torch.nn.functional.normalize(torch.randn(1, 13, 3), dim=-1)
    with torch.no_grad():
        want = net(occ.to(torch.uint8), dirs)
        got = staged_forward(net, mcv255, dirs, StageTimer())
    for k in ("j1", "j2", "heatmaps1", "heatmaps2", "bones"):
        assert torch.equal(want[k], got[k]), k
