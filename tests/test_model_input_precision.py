"""ModelInput.to_world keeps float64 precision."""

from __future__ import annotations

import numpy as np
import torch

from deepfuse.geometry import local_to_world
from deepfuse.inference import ModelInput


def test_to_world_keeps_the_float64_precision_of_a_double_tensor():
    """``ModelInput.to_world`` takes a float64 tensor at full precision (it goes to numpy as
    float64, not through float32): 0.1 mm offsets from a 1234.5678901 mm grid-local point land at
    exactly the world point numpy computes from the same float64 values."""
    local = np.array([[[1234.5678901234, -0.1, 0.3], [7.000000001, 2.5e-7, -999.999999]]], dtype=np.float64)
    inp = ModelInput(
        mcv=torch.zeros(1, 1, 1, 1, 1),
        bone_dirs=None,
        target=None,
        centers=np.array([[100.0, -200.0, 900.0]]),
        yaws=np.array([0.25]),
    )
    want = local_to_world(local, inp.centers, inp.yaws)
    got = inp.to_world(torch.from_numpy(local.copy()))
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, want)
    # a float32 round trip would move these points by ~1e-5 mm or more
    assert not np.array_equal(local.astype(np.float32).astype(np.float64), local)
