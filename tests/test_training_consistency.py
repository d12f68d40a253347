"""Training data and model targets agree with each other (python/deepfuse/data/torch_data.py,
python/deepfuse/model.py): a label/input mismatch in augmentation would silently hurt training.

Every dataset class (ShardTorchDataset, MatteShardTorchDataset, TotalCaptureTorchDataset) is run on
a tiny synthetic input whose answer is known by construction: occupied voxels placed at the
joints, or mattes that are the projected disks of a small ball around one joint. After any
augmentation (quarter turns, whole-voxel shifts, a random yaw, centre jitter, Random Shut) the
joint's grid-local target must still sit on the occupied voxels, and each bone direction must
still point from its start joint's target to its end joint's. References are independent of the
library: voxel centres from the documented formula, a plain pinhole projection, scipy rotations,
numpy sums for the losses and the Gaussian targets.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from torch.utils.data import DataLoader

import deepfuse as df
from deepfuse import skeleton
from deepfuse.data import shards as sh
from deepfuse.data.torch_data import (
    MatteShardTorchDataset,
    MemoryShards,
    ShardTorchDataset,
    TotalCaptureTorchDataset,
    collate,
    pool_mcv,
    random_shut,
    seed_worker,
    shift_voxels,
)
from deepfuse.data.totalcapture import TotalCapture
from deepfuse.errors import ArgumentError, DTypeError
from deepfuse.inference import model_input
from deepfuse.model import (
    DeepFuse,
    DeepFuseConfig,
    bone_volumes,
    gaussian_heatmaps,
    heatmap_mse_loss,
    index_to_local,
    local_to_index,
    pose_loss,
)
from deepfuse.packed import pack_matte
from deepfuse.sample import Sample

J, B = len(skeleton.TC_JOINTS), len(skeleton.IMU_NAMES)
START, END = np.array(skeleton.IMU_BONE_START), np.array(skeleton.IMU_BONE_END)
O_B = np.asarray(skeleton.IMU_BONE_DIRECTION, dtype=np.float64)
HEAD = skeleton.TC_JOINTS.index("Head")


# ------------------------------------------------------------------------------------------------
# Independent references
# ------------------------------------------------------------------------------------------------


def _rz(yaw: float) -> Rotation:
    return Rotation.from_euler("z", yaw)


def _voxel_world(center, yaw: float, resolution: int, voxel_size: float) -> np.ndarray:
    """(R, R, R, 3) world mm voxel centres: ``center + Rz(yaw) ((ijk - (R-1)/2) s)`` (conventions.md)."""
    idx = np.stack(np.meshgrid(*[np.arange(resolution)] * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    local = (idx - (resolution - 1) / 2) * voxel_size
    return (np.asarray(center, dtype=np.float64) + _rz(yaw).apply(local)).reshape((resolution,) * 3 + (3,))


def _local(points, center, yaw: float) -> np.ndarray:
    """Grid-local mm ``Rz(yaw)^T (p - c)`` by scipy."""
    return _rz(yaw).inv().apply(np.asarray(points, dtype=np.float64) - np.asarray(center, dtype=np.float64))


def _index(local, resolution: int, voxel_size: float) -> np.ndarray:
    """Continuous voxel index of grid-local mm (the inverse of the voxel-centre formula)."""
    return np.asarray(local, dtype=np.float64) / voxel_size + (resolution - 1) / 2


def _quat_taking(o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """w-first unit quaternion of the smallest rotation taking unit ``o`` onto unit ``d`` (scipy)."""
    axis = np.cross(o, d)
    n = np.linalg.norm(axis)
    angle = math.atan2(n, float(o @ d))
    if n < 1e-12:
        if o @ d > 0:
            return np.array([1.0, 0.0, 0.0, 0.0])
        axis = np.cross(o, [1.0, 0.0, 0.0] if abs(o[0]) < 0.9 else [0.0, 1.0, 0.0])  # half a turn about any normal
        n, angle = np.linalg.norm(axis), math.pi
    x, y, z, w = Rotation.from_rotvec(axis / n * angle).as_quat()
    return np.array([w, x, y, z])


def _bone_quats(joints: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(13, 4) IMU bone orientations whose rays ``R(q_b) o_b`` point from each bone's start joint to
    its end joint (a random orientation for the three bones without an end joint)."""
    q = np.zeros((B, 4))
    for b in range(B):
        if END[b] < 0:
            x, y, z, w = Rotation.random(random_state=int(rng.integers(2**31))).as_quat()
            q[b] = [w, x, y, z]
        else:
            d = joints[END[b]] - joints[START[b]]
            q[b] = _quat_taking(O_B[b], d / np.linalg.norm(d))
    return q


def _world_rays(bone_quats: np.ndarray) -> np.ndarray:
    """(13, 3) world bone rays ``R(q_b) o_b`` by scipy (quaternions w-first)."""
    return np.stack([Rotation.from_quat(np.roll(q, -1)).apply(o.copy()) for q, o in zip(bone_quats, O_B)])


def _check_bones(item: dict, bone_quats: np.ndarray) -> None:
    """Each bone direction is the grid-local ray ``Rz(yaw)^T R(q_b) o_b`` and, where the bone has an
    end joint, points from the start joint's target to the end joint's (the same rotation as the
    targets)."""
    dirs = item["bone_dirs"].numpy().astype(np.float64)
    target = item["target"].numpy().astype(np.float64)
    np.testing.assert_allclose(dirs, _rz(item["yaw"]).inv().apply(_world_rays(bone_quats)), atol=1e-6)
    for b in np.flatnonzero(END >= 0):
        v = target[END[b]] - target[START[b]]
        assert np.dot(v, dirs[b]) / np.linalg.norm(v) == pytest.approx(1.0, abs=1e-5), b


# ------------------------------------------------------------------------------------------------
# A tiny capture: five cameras round a ball around one joint
# ------------------------------------------------------------------------------------------------


def _look_at(eye, target, name: str, f: float = 120.0, size=(96, 72)) -> df.Camera:
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x)
    r = np.stack([x, np.cross(z, x), z])  # world -> camera, rows the camera axes
    k = [[f, 0.0, (size[0] - 1) / 2], [0.0, f, (size[1] - 1) / 2], [0.0, 0.0, 1.0]]
    return df.Camera(k, r, -r @ eye, image_size=size, name=name)


CAMS = [
    _look_at((4000 * math.cos(a), 4000 * math.sin(a), 1600.0), (0.0, 0.0, 1000.0), f"cam{i + 1}")
    for i, a in enumerate(np.arange(4) * math.pi / 2 + 0.4)
] + [_look_at((300.0, 200.0, 6000.0), (0.0, 0.0, 1000.0), "cam5")]
K = len(CAMS)


def _project(cam: df.Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 2) pixel coordinates and (...,) depths of world points: a plain pinhole, no library code."""
    xc = np.asarray(points, dtype=np.float64) @ np.asarray(cam.R).T + np.asarray(cam.t)
    uvw = xc @ np.asarray(cam.K).T
    return uvw[..., :2] / uvw[..., 2:3], xc[..., 2]


def _ball_mattes(p: np.ndarray, radius: float) -> list[np.ndarray]:
    """uint8 mattes: 255 on the pixels within the projected disk of a ball of ``radius`` mm at ``p``."""
    out = []
    for cam in CAMS:
        (u, v), depth = _project(cam, p)
        r = float(np.asarray(cam.K)[0, 0]) * radius / depth
        cols, rows = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
        out.append((((cols - u) ** 2 + (rows - v) ** 2) <= r * r).astype(np.uint8) * 255)
    return out


def _reference_volume(mattes, center, yaw: float, resolution: int, voxel_size: float):
    """(K, R, R, R) occupancy by projecting the voxel centres of the grid and reading the matte
    pixel ``floor(uv + 0.5)`` (conventions.md), and a mask of the voxels that project within 1e-6
    pixel of a pixel border (left out of the comparison)."""
    centres = _voxel_world(center, yaw, resolution, voxel_size)
    vol = np.zeros((K,) + centres.shape[:3], dtype=np.uint8)
    sure = np.ones(centres.shape[:3], dtype=bool)
    for c, (cam, m) in enumerate(zip(CAMS, mattes)):
        uv, depth = _project(cam, centres)
        px = np.floor(uv + 0.5)
        frac = np.abs(uv + 0.5 - px)
        sure &= (np.minimum(frac, 1 - frac) > 1e-6).all(axis=-1)
        ok = (depth > 0) & (px[..., 0] >= 0) & (px[..., 0] < cam.width) & (px[..., 1] >= 0) & (px[..., 1] < cam.height)
        col, row = px[..., 0].astype(int).clip(0, cam.width - 1), px[..., 1].astype(int).clip(0, cam.height - 1)
        vol[c] = np.where(ok, m[row, col] >= 128, False)
    return vol, sure


#: The scene: the root at the capture centre, the Head (the one joint the mattes show) off-centre,
#: so that a target rotated or shifted differently from the volume would leave the ball.
ROOT = np.array([0.0, 0.0, 1000.0])
BALL = np.array([450.0, -300.0, 1250.0])
BALL_RADIUS = 120.0


def _scene_joints(rng: np.random.Generator) -> np.ndarray:
    joints = ROOT + rng.uniform(-500.0, 500.0, size=(J, 3))
    joints[0], joints[HEAD] = ROOT, BALL
    return joints


class _FakeShards(sh.ShardDataset):
    """A :class:`~deepfuse.data.shards.ShardDataset` of in-memory rows (no file): what
    MatteShardTorchDataset reads (rows with packed mattes, cameras, threshold, centres)."""

    def __init__(self, rows: list[dict]) -> None:
        self.config = {"cameras": [c.to_dict() for c in CAMS], "threshold": 0.5, "num_imus": B}
        self.root, self.center_mode, self._rows = "fake-shards", "hull", rows

    def __len__(self) -> int:
        return len(self._rows)

    def row(self, index: int) -> dict:
        return dict(self._rows[index])

    def cameras_at(self, index: int) -> tuple:
        return tuple(CAMS)

    def column(self, name: str) -> np.ndarray:
        return np.stack([np.asarray(r[name]) for r in self._rows])


class _FakeSequence:
    """The parts of a TCSequence that TotalCaptureTorchDataset reads."""

    def __init__(self, mattes: list, joints: np.ndarray, bone_quats: np.ndarray) -> None:
        self.matte_cameras, self.num_frames, self.joint_quats = list(CAMS), len(mattes), None
        self.joints, self.bone_quats, self._mattes = joints, bone_quats, mattes
        self.camera_mask = np.ones(K, dtype=bool)

    def mattes(self, f: int) -> np.ndarray:
        return np.stack(self._mattes[f])


class _FakeTotalCapture(TotalCapture):
    """A TotalCapture root of one sequence held in memory."""

    def __init__(self, seq: _FakeSequence) -> None:
        self.root, self._seq = "fake-totalcapture", seq

    @property
    def cameras(self) -> list:
        return list(CAMS)

    def sequences(self) -> list:
        return [(1, "walking1")]

    def open(self, subject: int, sequence: str) -> _FakeSequence:
        return self._seq


def _frames(n: int = 3, seed: int = 0) -> tuple[list[list[np.ndarray]], np.ndarray, np.ndarray]:
    """n frames of the scene: (mattes per frame, joints (n, J, 3), bone quats (n, 13, 4))."""
    rng = np.random.default_rng(seed)
    mattes = _ball_mattes(BALL, BALL_RADIUS)
    joints = np.stack([_scene_joints(rng) for _ in range(n)])
    return [mattes] * n, joints, np.stack([_bone_quats(j, rng) for j in joints])


def _shard_rows(n: int = 3) -> tuple[list[dict], np.ndarray]:
    mattes, joints, quats = _frames(n)
    rows = [
        {"mattes": [pack_matte(m) for m in mattes[t]], "camera_present": np.ones(K, dtype=bool),
         "bone_quats": quats[t], "joints": joints[t], "center": BALL + [40.0, -30.0, 20.0], "subject": 1,
         "sequence": "walking1", "frame": t, "partial": False, "seen": True, "center_ok": True}
        for t in range(n)
    ]  # fmt: skip
    return rows, quats


def _tc(n: int = 3) -> tuple[_FakeTotalCapture, np.ndarray]:
    mattes, joints, quats = _frames(n)
    return _FakeTotalCapture(_FakeSequence(mattes, joints, quats)), quats


def _check_ball_item(item: dict, resolution: int, voxel_size: float, mattes: list) -> None:
    """The item's volume is the scene seen on the item's own grid, and the Head's target sits in
    the ball the volume shows (the shut channel, if any, left out)."""
    center, yaw = item["center"].numpy(), float(item["yaw"])
    # the target: the world joints in the item's grid frame
    np.testing.assert_allclose(item["target"].numpy(), _local(item["joints"].numpy(), center, yaw), atol=1e-3)
    mcv = item["mcv"].numpy()
    want, sure = _reference_volume(mattes, center, yaw, resolution, voxel_size)
    if item["shut"] >= 0:
        want[item["shut"]] = 0
    np.testing.assert_array_equal(mcv[:, sure], want[:, sure])
    mask = item["camera_mask"].numpy()
    assert mask.tolist() == [c != item["shut"] for c in range(K)]
    hull = mcv[mask].min(axis=0)  # occupied in every camera used
    idx = _index(item["target"][HEAD].numpy(), resolution, voxel_size)
    inside = np.all((idx > -0.5) & (idx < resolution - 0.5))
    if inside:
        assert hull[tuple(np.round(idx).astype(int))] == 1, (idx, np.argwhere(hull).tolist())
    occupied = np.argwhere(hull)
    if inside and occupied.shape[0] and np.all((occupied > 0) & (occupied < resolution - 1)):  # ball not cut
        assert np.abs(occupied.mean(axis=0) - idx).max() < 0.6, (occupied.mean(axis=0), idx)


# ------------------------------------------------------------------------------------------------
# ShardTorchDataset: exact quarter turns and whole-voxel shifts of stored volumes
# ------------------------------------------------------------------------------------------------


def _voxel_sample(rng: np.random.Generator, resolution: int, voxel_size: float, yaw0: float, picks: list[int]):
    """A Sample whose channel c holds one occupied voxel, at the voxel centre of joint picks[c];
    every joint sits on a voxel centre of the stored grid (yaw ``yaw0``)."""
    center = np.array([100.0, -50.0, 900.0])
    ijk = rng.integers(0, resolution, size=(J, 3))
    while np.any(np.all(ijk[END[END >= 0]] == ijk[START[END >= 0]], axis=1)):  # no zero-length bone
        ijk = rng.integers(0, resolution, size=(J, 3))
    joints = center + _rz(yaw0).apply((ijk - (resolution - 1) / 2) * voxel_size)
    mcv = np.zeros((len(picks), resolution, resolution, resolution), dtype=np.uint8)
    for c, j in enumerate(picks):
        mcv[c][tuple(ijk[j])] = 1
    quats = _bone_quats(joints, rng)
    s = Sample(1, "walking1", 0, mcv=mcv, joints=joints, center=center, bone_quats=quats, yaw=yaw0,
               camera_mask=[True] * len(picks))  # fmt: skip
    return s, quats


R_UPARM = skeleton.IMU_NAMES.index("R_UpArm")
PICKS = [HEAD, START[R_UPARM], END[R_UPARM]]  # Head, RightArm, RightForeArm


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    yaw0=st.sampled_from([0.0, 0.3, -2.0]),
    turns=st.sampled_from(["random", 0, 1, 2, 3, -1, 5]),
    max_shift=st.integers(0, 3),
    epoch=st.integers(0, 5),
)
def test_shard_dataset_quarter_turns_and_shifts_keep_joints_on_their_voxels(seed, yaw0, turns, max_shift, epoch):
    resolution, s = 8, 100.0
    rng = np.random.default_rng(seed)
    sample, quats = _voxel_sample(rng, resolution, s, yaw0, PICKS)
    meta = {"resolution": resolution, "voxel_size": s, "grid_centre": "gt", "num_cameras": len(PICKS)}
    ds = ShardTorchDataset(MemoryShards([sample], meta), quarter_turns=turns, max_shift=max_shift, seed=seed)
    ds.set_epoch(epoch)
    item = ds[0]
    mcv = item["mcv"].numpy()
    for c, j in enumerate(PICKS):
        idx = _index(item["target"][j].numpy(), resolution, s)
        np.testing.assert_allclose(idx, np.round(idx), atol=1e-4)  # still on a voxel centre
        if np.all((np.round(idx) >= 0) & (np.round(idx) < resolution)):
            assert np.argwhere(mcv[c]).tolist() == [np.round(idx).astype(int).tolist()]
        else:  # shifted out of the cube: the voxel is gone (outside is unknown, assumed empty)
            assert not mcv[c].any()
    # the item's grid (centre, yaw) puts the world joints at these targets
    np.testing.assert_allclose(item["target"].numpy(), _local(sample.joints, item["center"].numpy(), item["yaw"]),
                               atol=1e-3)  # fmt: skip
    assert item["yaw"] == pytest.approx(math.remainder(yaw0 + round((item["yaw"] - yaw0) / (math.pi / 2)) * math.pi / 2,
                                                       2 * math.pi))  # fmt: skip
    _check_bones(item, quats)
    # the arm bone points from the RightArm voxel towards the RightForeArm voxel, in index space
    a, b = (_index(item["target"][j].numpy(), resolution, s) for j in PICKS[1:])
    d = item["bone_dirs"][R_UPARM].numpy()
    assert np.dot(b - a, d) / np.linalg.norm(b - a) == pytest.approx(1.0, abs=1e-5)
    assert item["camera_mask"].numpy().tolist() == [True] * len(PICKS)


def test_shift_voxels_borders_drop_what_leaves_the_cube():
    mcv = np.arange(2 * 4**3, dtype=np.uint8).reshape(2, 4, 4, 4)
    out, v = shift_voxels(mcv, [1, -2, 0], 10.0, np.array([[5.0, 5.0, 5.0]]))
    want = np.zeros_like(mcv)
    want[:, 0:3, 2:4, :] = mcv[:, 1:4, 0:2, :]  # new[i, j] = old[i + 1, j - 2]
    np.testing.assert_array_equal(out, want)
    np.testing.assert_allclose(v, [[-5.0, 25.0, 5.0]])
    (out,) = shift_voxels(mcv, [0, 4, 0], 10.0)
    assert not out.any()


def test_random_shut_zeroes_one_channel_and_leaves_the_rest():
    mcv = np.ones((4, 3, 3, 3), dtype=np.uint8)
    shut_seen = set()
    for seed in range(40):
        out, k = random_shut(mcv, np.random.default_rng(seed), 0.5)
        if k < 0:
            np.testing.assert_array_equal(out, mcv)
            continue
        shut_seen.add(k)
        assert not out[k].any() and all(out[c].all() for c in range(4) if c != k)
    assert shut_seen == {0, 1, 2, 3} and mcv.all()  # every channel can be shut; the input is untouched


def test_shard_dataset_random_shut_leaves_the_label_and_masks_the_shut_camera():
    resolution, s = 8, 100.0
    sample, quats = _voxel_sample(np.random.default_rng(4), resolution, s, 0.0, PICKS)
    meta = {"resolution": resolution, "voxel_size": s, "grid_centre": "gt", "num_cameras": len(PICKS)}
    plain = ShardTorchDataset(MemoryShards([sample], meta), quarter_turns="none", seed=1)[0]
    shut = ShardTorchDataset(MemoryShards([sample], meta), quarter_turns="none", random_shut_p=1.0, seed=1)[0]
    k = shut["shut"]
    assert 0 <= k < len(PICKS)
    for key in ("target", "bone_dirs", "center", "joints"):
        assert torch.equal(plain[key], shut[key])
    others = torch.arange(len(PICKS)) != k
    assert not shut["mcv"][k].any() and torch.equal(shut["mcv"][others], plain["mcv"][others])
    assert shut["camera_mask"].tolist() == [c != k for c in range(len(PICKS))]


# ------------------------------------------------------------------------------------------------
# MatteShardTorchDataset and TotalCaptureTorchDataset: volumes made on the fly on a drawn grid
# ------------------------------------------------------------------------------------------------


@settings(max_examples=20, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    epoch=st.integers(0, 9),
    mode=st.sampled_from(["hull", "gt", "gt_bbox", "gt_hull_error"]),
    jitter=st.sampled_from([0.0, 150.0]),
    max_shift=st.integers(0, 2),
    shut=st.sampled_from([0.0, 0.5]),
)
def test_matte_shard_dataset_targets_sit_in_the_voxelised_ball(seed, epoch, mode, jitter, max_shift, shut):
    rows, quats = _shard_rows()
    resolution, s = 16, 100.0
    ds = MatteShardTorchDataset(_FakeShards(rows), resolution=resolution, voxel_size=s, center_mode=mode,
                                center_jitter=jitter, max_shift=max_shift, random_shut_p=shut, seed=seed)  # fmt: skip
    ds.set_epoch(epoch)
    mattes = _ball_mattes(BALL, BALL_RADIUS)
    for i in range(len(ds)):
        item = ds[i]
        _check_ball_item(item, resolution, s, mattes)
        _check_bones(item, quats[i])
        assert ds.grid(i).center == tuple(item["center"].tolist()) and ds.grid(i).yaw == item["yaw"]


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), epoch=st.integers(0, 9), mode=st.sampled_from(["hull", "gt", "gt_bbox"]))
def test_totalcapture_dataset_targets_sit_in_the_voxelised_ball(seed, epoch, mode):
    tc, quats = _tc()
    resolution, s = 16, 100.0
    ds = TotalCaptureTorchDataset(tc, resolution=resolution, voxel_size=s, center_mode=mode, random_shut_p=0.5,
                                  seed=seed)  # fmt: skip
    ds.set_epoch(epoch)
    mattes = _ball_mattes(BALL, BALL_RADIUS)
    yaws = []
    for i in range(len(ds)):
        item = ds[i]
        _check_ball_item(item, resolution, s, mattes)
        _check_bones(item, quats[i])
        yaws.append(item["yaw"])
    assert len(set(yaws)) == len(yaws)  # the yaw is drawn per sample


def test_totalcapture_dataset_estimates_bone_directions_from_the_imu_orientations():
    # The Vicon joint frames (gt_skel_gbl_ori.txt) sit turned 20 degrees from the IMU bone frames (a
    # constant wear offset). The table estimated in the Vicon frames, applied to the IMU orientations
    # as R(q_b) o_b, turned the legs' and the trunk's rays 20 degrees off their bones; the IMU
    # estimate (the quantity the bone layer uses, docs/model.md) absorbs the offset.
    tc, quats = _tc(4)
    offset = Rotation.from_euler("x", 20.0, degrees=True)
    jq = np.tile([1.0, 0.0, 0.0, 0.0], (4, J, 1))
    for b, j in enumerate(skeleton.IMU_JOINT):
        x, y, z, w = (Rotation.from_quat(np.roll(quats[:, b], -1, axis=-1)) * offset).as_quat().T
        jq[:, j] = np.stack([w, x, y, z], axis=-1)
    tc._seq.joint_quats = jq
    ds = TotalCaptureTorchDataset(
        tc, resolution=16, voxel_size=100.0, bone_directions="estimate", max_frames_per_sequence=3
    )
    # the reference: o_b = normalize(mean_t R(q_b(t))^T (p_end(t) - p_start(t))) over the 3 frames used
    joints = tc._seq.joints[:3]
    for b in np.flatnonzero(END >= 0):
        v = Rotation.from_quat(np.roll(quats[:3, b], -1, axis=-1)).inv().apply(joints[:, END[b]] - joints[:, START[b]])
        want = v.mean(axis=0) / np.linalg.norm(v.mean(axis=0))
        np.testing.assert_allclose(ds.bone_table[b], want, atol=1e-12)
    np.testing.assert_array_equal(ds.bone_table[END < 0], O_B[END < 0])  # no end joint: the default
    for epoch in range(3):
        ds.set_epoch(epoch)
        _check_bones(ds[epoch], quats[epoch])


# ------------------------------------------------------------------------------------------------
# Random Shut under the probabilistic visual hull (data.volume=pvh)
# ------------------------------------------------------------------------------------------------


def _pvh_voxels(ds, item: dict) -> np.ndarray:
    """The one-channel PVH input the model gets for ``item`` (model_input, as training feeds it)."""
    cfg = DeepFuseConfig(num_cameras=1, input_resolution=16, voxel_size=100.0, heatmap_resolution=8, channels=8,
                         stem_channels=4, channel_increase=4, depth=1)  # fmt: skip
    spec = dataclasses.replace(ds.input_spec(num_joints=J), volume="pvh")
    return model_input(collate([item]), spec, cfg, "cpu").mcv[0, 0].numpy()


@pytest.mark.parametrize("kind", ["shard", "matte_shard", "totalcapture"])
def test_random_shut_camera_leaves_the_pvh_product(kind):
    # Without the item's camera_mask, the shut camera's empty channel zeroed the whole hull:
    # p = 0.2 trained on one in five samples with no input at all (ShardTorchDataset and
    # TotalCaptureTorchDataset; MatteShardTorchDataset had the mask).
    resolution, s = 16, 100.0
    mattes = _ball_mattes(BALL, BALL_RADIUS)
    if kind == "shard":
        vol, _ = _reference_volume(mattes, BALL, 0.0, resolution, s)
        sample = Sample(1, "walking1", 0, mcv=vol, joints=_frames(1)[1][0], center=BALL, bone_quats=_frames(1)[2][0])
        meta = {"resolution": resolution, "voxel_size": s, "grid_centre": "hull", "num_cameras": K}

        def make(p):
            return ShardTorchDataset(MemoryShards([sample], meta), quarter_turns="none", random_shut_p=p)
    elif kind == "matte_shard":

        def make(p):
            return MatteShardTorchDataset(_FakeShards(_shard_rows(1)[0]), resolution=resolution, voxel_size=s,
                                          yaw_range=0.0, random_shut_p=p)  # fmt: skip
    else:

        def make(p):
            return TotalCaptureTorchDataset(_tc(1)[0], resolution=resolution, voxel_size=s, center_mode="hull",
                                            yaw_range=0.0, random_shut_p=p)  # fmt: skip

    full = make(0.0)
    shut = make(1.0)
    a, b = full[0], shut[0]
    assert a["shut"] == -1 and b["shut"] >= 0
    hull_all, hull_shut = _pvh_voxels(full, a), _pvh_voxels(shut, b)
    assert hull_all.sum() > 0
    # the reference: the product over the cameras that are left (one fewer: a hull at least as big)
    keep = [c for c in range(K) if c != b["shut"]]
    want = pool_mcv(torch.from_numpy(b["mcv"].numpy()[keep].min(axis=0)[None, None]), 1).numpy()[0, 0]
    np.testing.assert_array_equal(hull_shut, want)
    assert hull_shut.sum() >= hull_all.sum() and np.all(hull_shut >= hull_all)


def test_totalcapture_dataset_refuses_bad_augmentation_settings():
    tc, _ = _tc(1)
    with pytest.raises(ArgumentError, match=r"^random_shut_p: must be in \[0, 1\], got 1.5"):
        TotalCaptureTorchDataset(tc, random_shut_p=1.5)
    with pytest.raises(ArgumentError, match="^yaw_range: must be a finite number >= 0"):
        TotalCaptureTorchDataset(tc, yaw_range=-1.0)
    with pytest.raises(ArgumentError, match="^yaw_range"):
        TotalCaptureTorchDataset(tc, yaw_range=math.inf)


# ------------------------------------------------------------------------------------------------
# Determinism: a sample depends on (seed, epoch, index) only, whatever the worker count
# ------------------------------------------------------------------------------------------------


def _all_items(ds, workers: int) -> list[dict]:
    loader = DataLoader(ds, batch_size=2, num_workers=workers, collate_fn=collate, worker_init_fn=seed_worker)
    return list(loader)


def test_samples_are_the_same_whatever_the_worker_count():
    rows, _ = _shard_rows(4)
    resolution, s = 8, 200.0
    sample, _ = _voxel_sample(np.random.default_rng(2), resolution, s, 0.0, PICKS)
    meta = {"resolution": resolution, "voxel_size": s, "grid_centre": "gt", "num_cameras": len(PICKS)}
    datasets = [
        ShardTorchDataset(MemoryShards([sample] * 4, meta), max_shift=2, random_shut_p=0.5, seed=7),
        MatteShardTorchDataset(_FakeShards(rows), resolution=resolution, voxel_size=s, center_jitter=100.0,
                               max_shift=1, random_shut_p=0.5, seed=7),
        TotalCaptureTorchDataset(_tc(4)[0], resolution=resolution, voxel_size=s, random_shut_p=0.5, seed=7),
    ]  # fmt: skip
    for ds in datasets:
        ds.set_epoch(3)
        ref = _all_items(ds, 0)
        got = _all_items(ds, 2)
        assert len(ref) == len(got) == 2
        for x, y in zip(ref, got):
            assert x.keys() == y.keys()
            for key in ("mcv", "target", "bone_dirs", "center", "yaw", "shut", "camera_mask"):
                assert torch.equal(x[key], y[key]), (type(ds).__name__, key)
        ds.set_epoch(4)  # another epoch draws other grids
        other = _all_items(ds, 0)
        assert any(not torch.equal(x["yaw"], y["yaw"]) or not torch.equal(x["center"], y["center"])
                   for x, y in zip(ref, other))  # fmt: skip


# ------------------------------------------------------------------------------------------------
# Targets: the heatmap grid, Gaussian heatmaps, losses
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("resolution, factor", [(16, 2), (32, 4), (8, 1)])
def test_a_joint_on_an_input_voxel_maps_to_the_heatmap_voxel_that_pools_it(resolution, factor):
    s = 35.0
    d, hv = resolution // factor, s * factor
    rng = np.random.default_rng(resolution)
    for _ in range(10):
        i = rng.integers(0, resolution, size=3)
        local = (i - (resolution - 1) / 2) * s  # the input voxel's centre
        h = local_to_index(torch.tensor(local), d, hv).numpy()
        np.testing.assert_allclose(h, (i + 0.5) / factor - 0.5)  # hand-derived
        np.testing.assert_allclose(index_to_local(torch.tensor(h), d, hv).numpy(), local)
        one = torch.zeros(1, 1, resolution, resolution, resolution, dtype=torch.uint8)
        one[0, 0, i[0], i[1], i[2]] = 1
        for mode in ("mean", "max"):
            pooled = pool_mcv(one, factor, mode)[0, 0]
            # the coarse voxel holding the input voxel is the nearest to the joint's continuous index
            assert torch.nonzero(pooled).tolist() == [list(i // factor)] == [np.round(h).astype(int).tolist()]


@settings(max_examples=25, deadline=None)
@given(
    t=st.lists(st.tuples(*[st.floats(-400.0, 400.0)] * 3), min_size=1, max_size=3),
    sigma=st.floats(20.0, 300.0),
    res=st.sampled_from([4, 7, 8]),
)
def test_gaussian_heatmaps_equal_the_numpy_definition(t, sigma, res):
    hv = 100.0
    tt = np.asarray(t, dtype=np.float64)[None]  # (1, J, 3)
    got = gaussian_heatmaps(torch.tensor(tt), res, hv, sigma).numpy()
    c = (np.arange(res) - (res - 1) / 2) * hv
    grid = np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1)  # (D, D, D, 3) voxel centres, mm
    want = np.exp(-((grid[None, None] - tt[:, :, None, None, None]) ** 2).sum(-1) / (2 * sigma**2))
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-300)
    # the peak is a voxel nearest to the target's continuous index (clipped to the cube)
    idx = np.clip(tt[0] / hv + (res - 1) / 2, 0, res - 1)
    for j in range(tt.shape[1]):
        peak = np.array(np.unravel_index(np.argmax(got[0, j]), got.shape[2:]))
        assert np.all(np.abs(peak - idx[j]) <= 0.5 + 1e-9), (peak, idx[j])


def test_gaussian_heatmap_of_a_joint_on_a_voxel_centre_is_one_there_and_one_sigma_away_exp_minus_half():
    hv, res = 70.0, 8
    target = torch.tensor([[[(2 - 3.5) * hv, (5 - 3.5) * hv, (6 - 3.5) * hv]]], dtype=torch.float64)
    g = gaussian_heatmaps(target, res, hv, sigma=hv)[0, 0]  # sigma = one heatmap voxel (the default)
    assert g[2, 5, 6] == 1.0
    assert g[3, 5, 6] == pytest.approx(math.exp(-0.5)) and g[2, 5, 7] == pytest.approx(math.exp(-0.5))
    assert g[3, 6, 6] == pytest.approx(math.exp(-1.0))


@pytest.mark.parametrize(
    "kwargs, where",
    [(dict(sigma=0.0), "sigma"), (dict(sigma=-5.0), "sigma"), (dict(sigma=math.nan), "sigma"),
     (dict(sigma=math.inf), "sigma"), (dict(resolution=0), "resolution"), (dict(resolution=2.5), "resolution"),
     (dict(voxel_size=0.0), "voxel_size"), (dict(voxel_size=True), "voxel_size")],
)  # fmt: skip
def test_gaussian_heatmaps_refuse_bad_grids_and_sigmas(kwargs, where):
    # sigma = 0 gave NaN at a target on a voxel centre (0 / 0) and 0 elsewhere, silently
    args = {"resolution": 4, "voxel_size": 70.0, "sigma": 70.0, **kwargs}
    with pytest.raises(ArgumentError, match=rf"^gaussian_heatmaps: {where} must be"):
        gaussian_heatmaps(torch.zeros(1, 2, 3), **args)
    with pytest.raises(DTypeError, match="^gaussian_heatmaps: targets_local"):
        gaussian_heatmaps(np.zeros((1, 2, 3)), 4, 70.0, 70.0)


def test_losses_equal_their_numpy_definitions():
    rng = np.random.default_rng(5)
    pred, tgt = rng.normal(size=(3, 4, 3)) * 100, rng.normal(size=(3, 4, 3)) * 100
    want = ((pred - tgt) ** 2).sum(axis=(1, 2)).mean()  # sum over joints and axes, mean over the batch
    assert pose_loss(torch.tensor(pred), torch.tensor(tgt)).item() == pytest.approx(want, rel=1e-12)
    hp, ht = rng.normal(size=(2, 3, 4, 4, 4)), rng.normal(size=(2, 3, 4, 4, 4))
    want = ((hp - ht) ** 2).mean(axis=(2, 3, 4)).sum(axis=1).mean()  # mean voxels, sum joints, mean batch
    assert heatmap_mse_loss(torch.tensor(hp), torch.tensor(ht)).item() == pytest.approx(want, rel=1e-12)


def _tiny_config(**kw) -> DeepFuseConfig:
    return DeepFuseConfig(input_resolution=16, voxel_size=140.0, heatmap_resolution=8, stem_channels=4, channels=8,
                          channel_increase=4, depth=1, num_cameras=3, **kw)  # fmt: skip


@pytest.mark.parametrize("head", ["soft", "hard"])
def test_model_loss_is_the_documented_sum_of_both_stages(head):
    torch.manual_seed(0)
    net = DeepFuse(_tiny_config(head=head)).eval()
    mcv = (torch.rand(2, 3, 16, 16, 16) > 0.7).to(torch.uint8)
    dirs = torch.nn.functional.normalize(torch.randn(2, B, 3), dim=-1)
    tgt = torch.randn(2, J, 3, dtype=torch.float64) * 300
    with torch.no_grad():
        out = net(mcv, dirs)
        loss = net.loss(out, tgt.float()).item()
    cfg = net.config
    if head == "soft":
        j1, j2, t = out["j1"].double().numpy(), out["j2"].double().numpy(), tgt.float().double().numpy()
        want = cfg.loss_scale * (((j1 - t) ** 2).sum(axis=(1, 2)).mean() + ((j2 - t) ** 2).sum(axis=(1, 2)).mean())
    else:  # Gaussian targets of heatmap_sigma = one heatmap voxel (280 mm here)
        assert cfg.heatmap_sigma == cfg.heatmap_voxel_size == 280.0
        c = (np.arange(8) - 3.5) * 280.0
        grid = np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1)
        t = tgt.float().double().numpy()
        g = np.exp(-((grid[None, None] - t[:, :, None, None, None]) ** 2).sum(-1) / (2 * 280.0**2))
        want = sum(((out[k].double().numpy() - g) ** 2).mean(axis=(2, 3, 4)).sum(axis=1).mean()
                   for k in ("heatmaps1", "heatmaps2"))  # fmt: skip
    assert loss == pytest.approx(want, rel=1e-4)


# ------------------------------------------------------------------------------------------------
# IMU bone volumes: the grid-local frame of the input volume
# ------------------------------------------------------------------------------------------------


def _reference_cylinder(start, direction, resolution: int, voxel_size: float, radius: float) -> np.ndarray:
    """(D, D, D) bool: voxel centres within ``radius`` of the half-line ``start + t d, t >= 0``."""
    c = (np.arange(resolution) - (resolution - 1) / 2) * voxel_size
    p = np.stack(np.meshgrid(c, c, c, indexing="ij"), axis=-1) - np.asarray(start, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64) / np.linalg.norm(direction)
    t = np.clip(p @ d, 0.0, None)
    return np.linalg.norm(p - t[..., None] * d, axis=-1) <= radius + 1e-9


def test_a_bone_along_local_x_occupies_voxels_along_x_from_its_start():
    d, hv = 8, 100.0
    start = np.array([(2 - 3.5) * hv, (4 - 3.5) * hv, (5 - 3.5) * hv])  # the centre of voxel (2, 4, 5)
    vol = bone_volumes(torch.tensor(start)[None], torch.tensor([[1.0, 0.0, 0.0]]), d, hv, radius=hv * 0.9)[0]
    occ = torch.nonzero(vol).tolist()
    assert occ == [[i, 4, 5] for i in range(2, 8)]  # from the start voxel to the +x face, nothing behind
    vol = bone_volumes(torch.tensor(start)[None], torch.tensor([[0.0, -1.0, 0.0]]), d, hv, radius=hv * 0.9)[0]
    assert torch.nonzero(vol).tolist() == [[2, j, 5] for j in range(0, 5)]


def test_forward_bone_volumes_start_at_the_stage1_joints_in_the_input_frame():
    torch.manual_seed(1)
    net = DeepFuse(_tiny_config()).eval()
    mcv = (torch.rand(1, 3, 16, 16, 16) > 0.7).to(torch.uint8)
    dirs = torch.nn.functional.normalize(torch.randn(1, B, 3), dim=-1)
    dirs[0, 3] = 0.0  # no IMU: an empty volume
    with torch.no_grad():
        out = net(mcv, dirs)
    cfg = net.config
    j1 = out["j1"][0].double().numpy()
    for b in range(B):
        want = np.zeros((8,) * 3, bool)
        if b != 3:
            want = _reference_cylinder(j1[START[b]], dirs[0, b].numpy(), 8, cfg.heatmap_voxel_size, cfg.bone_radius)
        got = out["bones"][0, b].numpy() > 0.5
        assert (got != want).sum() <= 1, b  # a voxel within rounding of the radius may differ


@pytest.mark.parametrize("kind", ["shard", "matte_shard", "totalcapture"])
def test_bone_volumes_of_a_training_item_run_through_its_end_joint(kind):
    # The model's bone layer on the item's own targets and directions, on the heatmap grid: each
    # ray from the start joint's target passes through the end joint's heatmap voxel.
    resolution, s = 16, 100.0
    if kind == "shard":
        sample, _ = _voxel_sample(np.random.default_rng(3), resolution, s, 0.4, PICKS)
        meta = {"resolution": resolution, "voxel_size": s, "grid_centre": "gt", "num_cameras": len(PICKS)}
        ds = ShardTorchDataset(MemoryShards([sample], meta), max_shift=1, seed=3)
    elif kind == "matte_shard":
        ds = MatteShardTorchDataset(_FakeShards(_shard_rows(1)[0]), resolution=resolution, voxel_size=s, seed=3)
    else:
        ds = TotalCaptureTorchDataset(_tc(1)[0], resolution=resolution, voxel_size=s, seed=3)
    d, hv = resolution // 2, 2 * s
    for epoch in range(4):
        ds.set_epoch(epoch)
        item = ds[0]
        has_end = np.flatnonzero(END >= 0)
        vols = bone_volumes(item["target"][START[has_end]], item["bone_dirs"][has_end], d, hv, radius=hv)
        for v, b in zip(vols, has_end):
            idx = np.round(_index(item["target"][END[b]].numpy(), d, hv)).astype(int)
            if np.all((idx >= 0) & (idx < d)):
                assert v[tuple(idx)] == 1, (kind, epoch, b)
