"""The sample contract's checks: joints for partial_flags, Sample.present, InputSpec.voxel_size."""

from __future__ import annotations

import numpy as np
import pytest

import deepfuse as df
from deepfuse.sample import Sample, partial_flags
from reference import random_camera


def test_partial_flags_refuses_joints_that_are_not_3d_points():
    """partial_flags takes (..., J, 3) points: (J, 2) pixel-like input is a ShapeError naming
    ``joints`` and the expected shape, not whatever the projection would make of it."""
    cam = random_camera(np.random.default_rng(0), size=(64, 48), name="c0")
    with pytest.raises(df.ShapeError, match=r"^joints: expected shape \(\.\.\., J, 3\)"):
        partial_flags(np.zeros((5, 2)), [cam])
    with pytest.raises(df.ShapeError, match=r"^joints: expected shape"):
        partial_flags(np.zeros((2, 5, 4)), [cam])


def test_present_is_every_camera_without_a_mask():
    """Sample.present is all True (one per camera) when the sample carries no camera_mask, and
    the mask itself when it does."""
    rng = np.random.default_rng(0)
    cams = tuple(random_camera(rng, size=(64, 48), name=f"c{i}") for i in range(3))
    s = Sample(1, "walking2", 0, cameras=cams)
    assert s.present.dtype == bool and s.present.tolist() == [True, True, True]
    m = s.replace(camera_mask=[1, 0, 1])
    assert m.present.tolist() == [True, False, True]


def test_a_zero_voxel_size_is_refused():
    """InputSpec.voxel_size must be strictly positive: 0 mm is an ArgumentError naming the field
    (a grid of zero extent), as a negative size is; a tiny positive one is taken."""
    from deepfuse.sample import InputSpec

    for bad in (0, 0.0, -1.0):
        with pytest.raises(df.ArgumentError, match=r"^InputSpec\.voxel_size: must be a positive number"):
            InputSpec(voxel_size=bad)
    assert InputSpec(voxel_size=1e-6).voxel_size == 1e-6
