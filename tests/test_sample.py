"""Tests of the sample contract (python/deepfuse/sample.py) and of the grid-local frame
(python/deepfuse/geometry.py), against scipy rotations and hand-computed cases."""

from __future__ import annotations

import dataclasses
import json
import math
import re

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

import deepfuse as df
from deepfuse import geometry as G
from deepfuse import skeleton
from deepfuse.errors import ArgumentError, GridError, QuaternionError, ShapeError
from deepfuse.model import DeepFuseConfig
from deepfuse.sample import InputSpec, Sample, subject_id, subject_label

# ------------------------------------------------------------------------------------------------
# Subjects
# ------------------------------------------------------------------------------------------------


@given(st.integers(0, 10_000))
def test_every_spelling_of_a_subject_is_one_integer(n):
    for spelling in (n, np.int64(n), str(n), f"S{n}", f"s{n}", f" S{n} "):
        assert subject_id(spelling) == n
    assert subject_label(f"s{n}") == subject_label(n) == f"S{n}"


@pytest.mark.parametrize("bad", ["S", "x1", "S1a", "", -1, True, 1.5, None])
def test_bad_subjects_are_rejected(bad):
    with pytest.raises(ArgumentError, match="subject"):
        subject_id(bad)


# ------------------------------------------------------------------------------------------------
# Sample
# ------------------------------------------------------------------------------------------------


def test_sample_normalises_and_validates():
    s = Sample("s3", "walking2", np.int64(7), joints=np.zeros((21, 3), np.float32), center=[1, 2, 3], yaw=0.5)
    assert s.subject == 3 and isinstance(s.subject, int) and s.frame == 7 and s.label == "S3/walking2#7"
    assert s.joints.dtype == np.float64 and not s.joints.flags.writeable
    np.testing.assert_array_equal(s.center, [1.0, 2.0, 3.0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        s.subject = 4
    moved = s.replace(center=[0, 0, 0])
    assert moved.subject == 3 and np.all(moved.center == 0) and np.all(s.center == [1, 2, 3])
    with pytest.raises(ShapeError, match="center"):
        s.replace(center=[0, 0])
    with pytest.raises(ShapeError, match="joints"):
        Sample(1, "a", 0, joints=np.zeros((21, 2)))
    with pytest.raises(ShapeError, match="mcv"):
        Sample(1, "a", 0, mcv=np.zeros((8, 4, 4, 2), np.uint8))
    with pytest.raises(ShapeError, match="camera counts"):
        Sample(1, "a", 0, mcv=np.zeros((8, 4, 4, 4), np.uint8), camera_mask=np.ones(7, bool))
    with pytest.raises(ArgumentError, match="center_mode"):
        Sample(1, "a", 0, center_mode="middle")
    assert Sample(1, "a", 0, center_mode="gt_bbox").center_mode == "gt_bbox"
    with pytest.raises(ArgumentError, match="dataset"):
        Sample(1, "a", 0, dataset="mpii")
    assert Sample(1, "a", 0, mcv=np.zeros((8, 4, 4, 4), np.uint8)).num_cameras == 8


# ------------------------------------------------------------------------------------------------
# InputSpec
# ------------------------------------------------------------------------------------------------


def test_input_spec_round_trips_through_json():
    spec = InputSpec(resolution=32, voxel_size=70.0, num_cameras=4, camera_names=("a", "b", "c", "d"),
                     center="gt", pooling="max", bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())  # fmt: skip
    back = InputSpec.from_json(spec.to_json())
    assert back == spec and back.bone_directions == spec.bone_directions
    np.testing.assert_array_equal(back.bone_table, skeleton.IMU_BONE_DIRECTION)
    assert json.loads(spec.to_json())["camera_names"] == ["a", "b", "c", "d"]
    with pytest.raises(ArgumentError, match="unknown"):
        InputSpec.from_dict({**spec.to_dict(), "mcv_resolution": 64})
    for bad in ({"resolution": 0}, {"voxel_size": -1.0}, {"threshold": 0.0}, {"center": "x"}, {"pooling": "sum"},
                {"num_cameras": 2, "camera_names": ("a",)}):  # fmt: skip
        with pytest.raises(ArgumentError):
            InputSpec(**bad)


def test_pool_factor_and_grid_checks():
    small = DeepFuseConfig.small()  # 32^3 input of 70 mm
    assert InputSpec(resolution=64, voxel_size=35.0).pool_factor(small) == 2
    assert InputSpec(resolution=32, voxel_size=70.0).pool_factor(small) == 1
    assert InputSpec(resolution=128, voxel_size=17.5).pool_factor(small) == 4
    with pytest.raises(GridError, match="power of two"):
        InputSpec(resolution=96, voxel_size=2240 / 96).pool_factor(small)
    with pytest.raises(GridError, match="cube"):
        InputSpec(resolution=64, voxel_size=30.0).pool_factor(small)
    spec = InputSpec(resolution=64, voxel_size=35.0)
    spec.check_grid(64, 35.0, "shards")
    with pytest.raises(GridError, match=r"shards: volumes of 32\^3 x 35 mm.*64\^3 x 35 mm"):
        spec.check_grid(32, 35.0, "shards")
    with pytest.raises(GridError, match=r"shards: volumes of 64\^3 x 36 mm.*64\^3 x 35 mm"):
        spec.check_grid(64, 36.0, "shards")  # the right resolution, another voxel size
    g = spec.grid((1.0, 2.0, 3.0), 0.25)
    assert g == df.VoxelGrid((1.0, 2.0, 3.0), 0.25, 64, 35.0)


# ------------------------------------------------------------------------------------------------
# The grid-local frame
# ------------------------------------------------------------------------------------------------

finite = st.floats(-3000, 3000, allow_nan=False)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(finite, finite, finite), min_size=1, max_size=6), st.tuples(finite, finite, finite),
       st.floats(-10, 10))  # fmt: skip
def test_world_to_local_matches_scipy_and_inverts(points, center, yaw):
    p = np.asarray(points)
    rot = Rotation.from_euler("z", yaw)  # grid -> world
    expect = rot.inv().apply(p - np.asarray(center))
    local = G.world_to_local(p, center, yaw)
    np.testing.assert_allclose(local, expect, atol=1e-8)
    np.testing.assert_allclose(G.local_to_world(local, center, yaw), p, atol=1e-8)
    np.testing.assert_allclose(G.rz(yaw), rot.as_matrix(), atol=1e-12)


def test_frame_functions_broadcast_over_batches():
    rng = np.random.default_rng(0)
    p, c, y = rng.normal(size=(5, 21, 3)) * 500, rng.normal(size=(5, 3)) * 500, rng.uniform(-3, 3, 5)
    batched = G.world_to_local(p, c, y)
    for n in range(5):
        np.testing.assert_allclose(batched[n], G.world_to_local(p[n], c[n], y[n]), atol=1e-9)
    grid = df.VoxelGrid(tuple(c[2]), y[2], 64, 35.0)
    idx = grid.to_index(p[2])
    np.testing.assert_allclose(G.index_to_local(idx, 64, 35.0), batched[2], atol=1e-9)  # same frame as VoxelGrid


def test_bone_directions_local_matches_scipy():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(4, 13, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    yaw = rng.uniform(-3, 3, 4)
    table = np.array(skeleton.IMU_BONE_DIRECTION)
    got = G.bone_directions_local(q * 1.0009, yaw, table)  # within 1e-3 of unit: normalised
    for n in range(4):
        world = Rotation.from_quat(q[n][:, [1, 2, 3, 0]]).apply(table)  # scipy is x, y, z, w
        np.testing.assert_allclose(got[n], Rotation.from_euler("z", yaw[n]).inv().apply(world), atol=1e-9)
    np.testing.assert_allclose(G.bone_directions_local(q[0], 0.0), G.bone_directions_local(q[0], 0.0, table))
    with pytest.raises(QuaternionError, match=r"bone_quats\[0\]: zero quaternion .*IMU bone 0\)"):
        G.bone_directions_local(np.zeros((13, 4)), 0.0)
    bad = q.copy()
    bad[2, 5, 1] = np.nan
    with pytest.raises(QuaternionError, match=r"bone_quats\[2, 5\]: non-finite .*IMU bone 5, frame 2\); 1 bad"):
        G.bone_directions_local(bad, yaw)
    with pytest.raises(ShapeError, match="table"):
        G.bone_directions_local(q[0], 0.0, table[:5])


def test_index_to_local_is_one_formula_for_numpy_and_torch():
    idx = np.array([[0.0, 15.5, 31.0], [3.25, 7.0, 30.0]])
    expect = (idx - 15.5) * 70.0  # hand-computed voxel centres of a 32 x 70 mm grid
    np.testing.assert_allclose(G.index_to_local(idx, 32, 70.0), expect)
    t = torch.tensor(idx, requires_grad=True)
    out = G.index_to_local(t, 32, 70.0)
    torch.testing.assert_close(out, torch.tensor(expect))
    out.sum().backward()
    torch.testing.assert_close(t.grad, torch.full_like(t, 70.0))
    np.testing.assert_allclose(G.local_to_index(expect, 32, 70.0), idx)
    assert math.isclose(G.index_to_local(0, 32, 70.0), -1085.0)


# --- fuzz audit: sequence names and joint counts are not cast ---------------------------------


@pytest.mark.parametrize("bad", [None, math.nan, 3, b"walking2"])
def test_sample_sequence_must_be_a_string(bad):
    """``Sample(sequence=None)`` became the sequence "None" (the docstring: nothing is silently cast)."""
    from deepfuse.errors import DTypeError

    with pytest.raises(
        DTypeError, match=rf"^Sample.sequence: expected a sequence name \(str\), got {re.escape(repr(bad))}$"
    ):
        Sample(1, bad, 0)
    s = Sample(1, np.str_("walking2"), 0)
    assert s.sequence == "walking2" and type(s.sequence) is str


@pytest.mark.parametrize(("bad", "cls"), [(21.7, ArgumentError), (math.nan, ArgumentError), (None, "DTypeError"),
                                          (True, "DTypeError"), (0, ArgumentError)])  # fmt: skip
def test_joint_set_for_refuses_what_is_no_joint_count(bad, cls):
    """``joint_set_for(21.7)`` was 'tc21' (truncated), None / nan raised bare TypeError / ValueError."""
    from deepfuse import errors
    from deepfuse.sample import joint_set_for

    cls = getattr(errors, cls) if isinstance(cls, str) else cls
    with pytest.raises(cls, match=r"^num_joints: expected an integer >= 1, got "):
        joint_set_for(bad)
    assert (joint_set_for(21), joint_set_for(21.0), joint_set_for(np.int64(17))) == ("tc21", "tc21", "h36m17")
