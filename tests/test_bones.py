"""Bone cylinders against the literal distance-to-half-line definition."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import deepfuse as df
from reference import bone_cylinder, grid_centers


@given(st.integers(0, 2**31 - 1), st.booleans())
def test_cylinders_match_reference(seed, capped):
    rng = np.random.default_rng(seed)
    grid = df.VoxelGrid(
        center=tuple(rng.normal(0, 300, 3)),
        yaw=rng.uniform(-4, 4),
        resolution=int(rng.integers(2, 14)),
        voxel_size=rng.uniform(30, 120),
    )
    b = int(rng.integers(1, 5))
    starts = rng.normal(grid.center, 300, (2, b, 3))
    dirs = rng.normal(size=(2, b, 3))
    radius = rng.uniform(10, 200)
    max_length = rng.uniform(0, 600) if capped else None
    vol = df.bone_cylinders(starts, dirs, grid, radius, max_length)
    assert vol.shape == (2, b) + (grid.resolution,) * 3 and vol.dtype == np.uint8
    centers = grid_centers(grid.center, grid.yaw, grid.resolution, grid.voxel_size)
    for f in range(2):
        for i in range(b):
            ref, dist = bone_cylinder(starts[f, i], dirs[f, i], centers, radius, max_length)
            ok = np.abs(dist - radius) > 1e-6
            np.testing.assert_array_equal(vol[f, i][ok], ref[ok])


def test_cylinder_by_hand():
    grid = df.VoxelGrid(resolution=32, voxel_size=70.0)  # heatmap grid: voxel centres at +-35 + 70 n
    v = df.bone_cylinders([[35.0, 35.0, 35.0]], [[0, 0, 5.0]], grid, radius=70.0)[0]
    i = 16  # index of the voxel whose centre is +35
    assert v[i, i, i:].all()  # along the ray
    assert v[i + 1, i, i + 5] and not v[i + 1, i + 1, i + 5]  # distance 70 is in, 99 is out
    assert v[i, i, i - 1] and not v[i, i, i - 2]  # round cap of radius 70 behind the start
    assert v.sum() == (32 - i) * 5 + 1  # a 5-voxel cross along the 16 voxels k >= 16, plus the cap voxel
    seg = df.bone_cylinders([[35.0, 35.0, 35.0]], [[0, 0, 1.0]], grid, radius=70.0, max_length=140.0)[0]
    assert seg[i, i, i + 3] and not seg[i, i, i + 4]


def test_bone_errors():
    grid = df.VoxelGrid(resolution=4)
    with pytest.raises(df.ArgumentError, match=r"directions\[1\].*zero"):
        df.bone_cylinders(np.zeros((2, 3)), [[1, 0, 0], [0, 0, 0]], grid, 10.0)
    with pytest.raises(df.ArgumentError, match="radius"):
        df.bone_cylinders(np.zeros((1, 3)), [[1, 0, 0]], grid, -1.0)
    with pytest.raises(df.NonFiniteError, match="starts"):
        df.bone_cylinders([[np.inf, 0, 0]], [[1, 0, 0]], grid, 1.0)
    with pytest.raises(df.ShapeError):
        df.bone_cylinders(np.zeros((2, 3)), np.ones((3, 3)), grid, 1.0)
    assert df.bone_cylinders(np.zeros((0, 3)), np.ones((0, 3)), grid, 1.0).shape == (0, 4, 4, 4)


@pytest.mark.parametrize("kw", [{"radius": "70"}, {"radius": True}, {"radius": None}, {"radius": 70.0, "max_length": "140"},
                                {"radius": 70.0, "max_length": False}])  # fmt: skip
def test_bone_cylinder_lengths_must_be_numbers(kw):
    """``float()`` took the string "70" as 70 mm and True as 1 mm."""
    grid = df.VoxelGrid(center=(0, 0, 0), resolution=4, voxel_size=50.0)
    name = "max_length" if "max_length" in kw else "radius"
    with pytest.raises(df.DTypeError, match=rf"^{name}: expected a number of mm, got "):
        df.bone_cylinders([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]], grid, **kw)
    # numpy and integer lengths are still numbers
    ok = df.bone_cylinders([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]], grid, radius=np.float32(70), max_length=np.int64(140))
    assert ok.sum() > 0


@given(lead=st.sampled_from([(3,), (2, 3), (4, 1), (2, 2, 3)]), which=st.integers(0, 10**6), comp=st.integers(0, 2),
       broadcast_starts=st.booleans())  # fmt: skip
def test_errors_name_the_element_in_the_callers_array(lead, which, comp, broadcast_starts):
    """A NaN in ``starts`` or a zero direction is named by its index in the array the caller
    passed (before broadcasting), not by its row of the flat array the core saw ("flat index
    14", "directions[5]")."""
    grid = df.VoxelGrid(resolution=4)
    idx = np.unravel_index(which % int(np.prod(lead)), lead)
    starts = np.zeros(lead[-1:] + (3,) if broadcast_starts else lead + (3,))
    dirs = np.ones((*lead, 3))
    dirs[idx] = 0.0
    with pytest.raises(df.ArgumentError) as info:
        df.bone_cylinders(starts, dirs, grid, 10.0)
    want = ", ".join(map(str, idx))
    assert str(info.value) == f"directions[{want}]: is a zero vector; a bone direction must be non-zero"
    bad = np.zeros((*lead, 3))
    bad[(*idx, comp)] = np.nan
    with pytest.raises(df.NonFiniteError) as info:
        df.bone_cylinders(bad, np.ones(3), grid, 10.0)
    assert str(info.value) == f"starts[{want}]: holds a non-finite value (component {'xyz'[comp]} is nan)"
