"""Augmentation draws and item metadata of the training datasets (python/deepfuse/data/torch_data.py)
that the consistency tests cannot see: those check that an item's targets agree with its own grid,
whatever grid was drawn; these pin *which* grids are drawn (whole-voxel shifts along the grid axes,
both signs, every quarter turn) and what an item says about where it came from.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from deepfuse.data.torch_data import MatteShardTorchDataset, MemoryShards, ShardTorchDataset, pool_mcv
from deepfuse.sample import Sample
from test_training_consistency import (
    BALL,
    BALL_RADIUS,
    CAMS,
    PICKS,
    _ball_mattes,
    _check_ball_item,
    _FakeShards,
    _shard_rows,
    _voxel_sample,
)


def _rz(yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_whole_voxel_shifts_are_along_the_grid_axes_and_take_both_signs():
    """max_shift=1 (no jitter, no hull-error pick): the centre moves by ``Rz(yaw) n s`` with every
    component of ``n`` in {-1, 0, 1}, so ``Rz(yaw)^T (centre - hull) / s`` is a whole-voxel vector,
    and over a few dozen draws each of -1, 0 and +1 occurs (``integers(-m, m + 1)``: +m included)."""
    rows, _ = _shard_rows(3)
    s = 100.0
    ds = MatteShardTorchDataset(_FakeShards(rows), resolution=8, voxel_size=s, max_shift=1, seed=4)
    seen = set()
    for epoch in range(6):
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            item = ds[i]
            yaw = item["yaw"]
            d = item["center"].numpy() - np.asarray(rows[i]["center"], dtype=np.float64)
            n = _rz(yaw).T @ d / s  # the shift in grid voxels
            np.testing.assert_allclose(n, np.round(n), atol=1e-9)
            assert np.all(np.abs(np.round(n)) <= 1)
            seen |= {int(v) for v in np.round(n)}
    assert seen == {-1, 0, 1}


def test_random_quarter_turns_reach_all_four_orientations():
    """quarter_turns="random": each sample's grid turns by a uniform multiple of pi/2, so over 40
    epochs the item yaw takes all four values ``yaw0 + m pi/2`` (m = 0..3), never another."""
    sample, _ = _voxel_sample(np.random.default_rng(2), 8, 100.0, 0.3, PICKS)
    meta = {"resolution": 8, "voxel_size": 100.0, "grid_centre": "gt", "num_cameras": len(PICKS)}
    ds = ShardTorchDataset(MemoryShards([sample], meta), quarter_turns="random", seed=9)
    turns = set()
    for epoch in range(40):
        ds.set_epoch(epoch)
        m = (ds[0]["yaw"] - 0.3) / (math.pi / 2)
        assert abs(m - round(m)) < 1e-9
        turns.add(round(m) % 4)
    assert turns == {0, 1, 2, 3}


def test_items_of_an_index_subset_name_their_shard_frame():
    """With ``indices``, item ``j`` is frame ``indices[j]`` of the shards: its ``index`` is that
    shard-dataset index (what evaluation maps results back with), not the position ``j``."""
    rows, _ = _shard_rows(3)
    for r, f in zip(rows, (10, 11, 12)):
        r["frame"] = f
    ds = MatteShardTorchDataset(_FakeShards(rows), indices=[2, 0], train=False, resolution=8, voxel_size=100.0)
    a, b = ds[0], ds[1]
    assert (a["index"], a["frame"]) == (2, 12)
    assert (b["index"], b["frame"]) == (0, 10)


def test_pool_mcv_clamps_integer_occupancy_to_one():
    """An integer volume stored as 0/255 (a mask image's convention) is occupancy 0/1: the network
    input is clamped into [0, 1], so a mean-pooled block of 255s is 1.0, not 255.0."""
    mcv = torch.zeros((1, 1, 2, 2, 2), dtype=torch.uint8)
    mcv[0, 0, 0] = 255  # half of the 2x2x2 block
    assert torch.equal(pool_mcv(mcv, 1), (mcv > 0).float())
    assert pool_mcv(mcv, 2, "mean").item() == 0.5
    assert pool_mcv(mcv, 2, "max").item() == 1.0


def test_a_sample_without_a_seen_flag_counts_as_seen():
    """A source item with ``seen`` None (unknown) is reported seen (True), not unseen."""
    sample, _ = _voxel_sample(np.random.default_rng(1), 8, 100.0, 0.0, PICKS)
    assert sample.seen is None
    meta = {"resolution": 8, "voxel_size": 100.0, "grid_centre": "gt", "num_cameras": len(PICKS)}
    item = ShardTorchDataset(MemoryShards([sample], meta), train=False)[0]
    assert item["seen"] is True
    other = Sample(1, "walking1", 0, mcv=sample.mcv, joints=sample.joints, center=sample.center,
                   bone_quats=sample.bone_quats, camera_mask=[True] * len(PICKS), seen=False)  # fmt: skip
    assert ShardTorchDataset(MemoryShards([other], meta), train=False)[0]["seen"] is False


class _CamerasPerFrame(_FakeShards):
    """Fake shards whose frames were packed for different cameras (as Human3.6M's subjects are):
    frame 2 through the scene's cameras, frames 0 and 1 through the same cameras in another order."""

    def cameras_at(self, index: int) -> tuple:
        return tuple(CAMS) if int(index) == 2 else tuple(CAMS[1:4] + CAMS[:1] + CAMS[4:])


def test_an_index_subset_voxelises_through_its_own_frames_cameras():
    """Item ``j`` of a dataset with ``indices`` is voxelised through the cameras of shard frame
    ``indices[j]`` (``cameras_at(indices[j])``), not those of frame ``j``: its volume is the
    scene's ball seen on the item's grid by the scene's cameras (a plain-numpy projection)."""
    rows, _ = _shard_rows(3)
    ds = MatteShardTorchDataset(_CamerasPerFrame(rows), indices=[2], train=False, resolution=16, voxel_size=100.0)
    item = ds[0]
    assert item["mcv"].numpy().any()
    _check_ball_item(item, 16, 100.0, _ball_mattes(BALL, BALL_RADIUS))


def test_partial_flags_mark_a_frame_with_any_joint_outside_an_image():
    """``partial_flags``: a frame is partial when *some* joint falls outside *some* camera's image
    (hand-placed joints in front of a 100 x 100 pinhole looking down +z: f = 100, centre 50, 50)."""
    import deepfuse as df
    from deepfuse.data.torch_data import partial_flags

    cam = df.Camera([[100.0, 0, 50.0], [0, 100.0, 50.0], [0, 0, 1]], np.eye(3), np.zeros(3), image_size=(100, 100))
    inside, outside = [0.0, 0.0, 1000.0], [1000.0, 0.0, 1000.0]  # pixel (50, 50) and (150, 50)
    joints = np.array([[inside, inside], [inside, outside], [outside, outside]])
    assert partial_flags(joints, [cam]).tolist() == [False, True, True]


def test_a_totalcapture_camera_without_mattes_is_masked_out():
    """A TotalCapture sequence missing one camera's mattes (``TCSequence.camera_mask`` False, its
    mattes read as zeros): every item's ``camera_mask`` is False there and True elsewhere, so a
    probabilistic visual hull leaves that camera out instead of multiplying by its empty view."""
    from deepfuse.data.torch_data import TotalCaptureTorchDataset
    from test_training_consistency import K, _FakeSequence, _FakeTotalCapture, _frames

    mattes, joints, quats = _frames(2)
    mattes = [[np.zeros_like(m) if c == 2 else m for c, m in enumerate(fr)] for fr in mattes]
    seq = _FakeSequence(mattes, joints, quats)
    seq.camera_mask = np.arange(K) != 2
    ds = TotalCaptureTorchDataset(_FakeTotalCapture(seq), resolution=8, voxel_size=100.0, train=False)
    for i in range(len(ds)):
        item = ds[i]
        assert item["camera_mask"].tolist() == [c != 2 for c in range(K)]
        assert not item["mcv"][2].any()
