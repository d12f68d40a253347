"""A micro network and samples to match, for tests of training steps and model inputs.

An 8^3 grid of 280 mm voxels (the 2.24 m cube) with 4^3 heatmaps: a forward and backward pass
takes milliseconds on a CPU.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.sample import InputSpec, Sample

#: :class:`DeepFuseConfig` keyword arguments of the micro network
MICRO = dict(num_cameras=8, input_resolution=8, voxel_size=280.0, heatmap_resolution=4, stem_channels=4,
             stem_stride=1, channels=8, channel_increase=4, depth=1, num_blocks=1)  # fmt: skip
#: the input its samples are made for
SPEC = InputSpec(resolution=8, voxel_size=280.0)
CPU = torch.device("cpu")


def micro_net() -> DeepFuse:
    """The micro network, with the same weights on every call (seed 0)."""
    torch.manual_seed(0)
    return DeepFuse(DeepFuseConfig(**MICRO))


def micro_samples(n: int = 3, joints: bool = True, **fields: Any) -> list[Sample]:
    """``n`` samples of subject 1, ``walking2``, frames 0..n-1: random (8, 8, 8, 8) uint8 volumes
    (40 % occupied), identity bone orientations (13, 4), grid centres 100 mm apart along x and,
    with ``joints``, 21 joints (mm) scattered 200 mm (sd) about the centre; ``fields`` replace any
    of these (``mcv``, ``bone_quats``, ``joints``, ``center``, ...). The same values on every call."""
    rng = np.random.default_rng(1)
    q = np.tile([1.0, 0.0, 0.0, 0.0], (13, 1))
    out = []
    for t in range(n):
        c = np.array([100.0 * t, -50.0, 900.0])
        mcv = (rng.random((8, 8, 8, 8)) > 0.6).astype(np.uint8)
        j = c + rng.normal(size=(21, 3)) * 200
        out.append(
            Sample(
                1,
                "walking2",
                t,
                **{"mcv": mcv, "bone_quats": q, "joints": j if joints else None, "center": c, **fields},
            )
        )
    return out
