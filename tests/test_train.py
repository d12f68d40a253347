"""Tests of the training stack: torch datasets and augmentation (python/deepfuse/data/torch_data.py)
and the trainer (python/deepfuse/train.py). Small synthetic data, tiny networks, CPU."""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import deepfuse as df
from deepfuse import quat, skeleton
from deepfuse.data.torch_data import (
    MemoryShards,
    ResumableSampler,
    ShardTorchDataset,
    bone_directions_local,
    local_to_world,
    pool_mcv,
    random_shut,
    rotate_quarter_turns,
    sample_rng,
    shift_voxels,
    world_to_local,
)
from deepfuse.errors import DTypeError
from deepfuse.sample import Sample
from deepfuse.train import (
    CheckpointError,
    ConfigError,
    TrainConfig,
    apply_overrides,
    find_latest_checkpoint,
    list_presets,
    load_checkpoint,
    load_config,
    load_weights,
    model_config,
    save_weights,
    train,
)

#: A tiny network for tests: 16^3 input of 140 mm (pooled from 32^3 of 70 mm), 8^3 heatmaps.
TINY = dict(
    preset=None, num_cameras=8, input_resolution=16, voxel_size=140.0, heatmap_resolution=8,
    stem_channels=8, stem_stride=1, channels=16, channel_increase=8, depth=1, num_blocks=1,
)  # fmt: skip
TRAIN_SEQS = [(1, "walking1"), (1, "acting1"), (1, "freestyle1")]
VAL_SEQS = [(4, "walking2")]


@functools.cache
def tiny_capture(base: str) -> tuple[str, MemoryShards, MemoryShards]:
    """A synthetic TotalCapture-format capture (S1: 3 training sequences, S4: 1 test sequence,
    64 frames each, 240x135 mattes) and its volumes (32^3 of 70 mm, gt centring) in memory.
    Cached per base folder so test modules share one copy."""
    from deepfuse.synth import generate

    root = Path(base) / "tc"
    if not (root / "calibration.cal").exists():
        generate(root, subjects=(1, 4), sequences={1: [q for _, q in TRAIN_SEQS], 4: [q for _, q in VAL_SEQS]},
                 frames=64, seed=1, render_scale=0.125, progress=False)  # fmt: skip
    logging.getLogger("deepfuse").setLevel(logging.ERROR)
    tr = MemoryShards.from_totalcapture(root, TRAIN_SEQS, resolution=32, voxel_size=70.0)
    va = MemoryShards.from_totalcapture(root, VAL_SEQS, resolution=32, voxel_size=70.0, frame_stride=2)
    return str(root), tr, va


@pytest.fixture(scope="session")
def capture(tmp_path_factory):
    return tiny_capture(str(tmp_path_factory.getbasetemp() / "tiny_capture"))


def tiny_config(**train_kw) -> dict:
    t = {
        "epochs": 100,
        "batch_size": 8,
        "log_every": 1,
        "checkpoint_every": 0,
        "validate_at_start": False,
        "progress": False,
    }
    t.update(train_kw)
    return {"name": "tiny", "seed": 3, "model": dict(TINY), "optim": {"lr": 2e-3, "lr_step_epochs": 100}, "train": t}


# ------------------------------------------------------------------------------------------------
# Frames and exact augmentation
# ------------------------------------------------------------------------------------------------


def test_world_local_round_trip_matches_voxel_grid():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(5, 21, 3)) * 500
    c = rng.normal(size=(5, 3)) * 1000
    y = rng.uniform(-math.pi, math.pi, 5)
    loc = world_to_local(p, c, y)
    np.testing.assert_allclose(local_to_world(loc, c, y), p, atol=1e-9)
    for n in range(5):
        g = df.VoxelGrid(tuple(c[n]), y[n], 64, 35.0)
        idx = loc[n] / 35.0 + 31.5
        np.testing.assert_allclose(g.to_world(idx), p[n], atol=1e-9)


def test_bone_directions_local_is_rz_transpose_of_rotated_table():
    rng = np.random.default_rng(1)
    q = quat.normalize(rng.normal(size=(4, 13, 4)))
    y = rng.uniform(-3, 3, 4)
    got = bone_directions_local(q, y)
    world = quat.rotate(q, np.broadcast_to(skeleton.IMU_BONE_DIRECTION, (4, 13, 3)))
    for n in range(4):
        g = df.VoxelGrid((0, 0, 0), y[n], 8, 1.0)
        np.testing.assert_allclose(got[n], g.to_grid_frame(world[n]), atol=1e-12)
    with pytest.raises(ValueError):
        bone_directions_local(np.zeros((13, 4)), 0.0)


def _xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def _bone_case(n: int, noise_deg: float, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Joints whose IMU bones follow known directions: bone b's vector is ``L_b R_b(t) o_b`` with a
    random bone rotation ``R_b(t)``; the IMU reads ``R_b(t) C_b`` with a random constant
    IMU-to-bone offset ``C_b``; ``noise_deg`` turns each bone vector by a random rotation of that
    size. Returns (joints, IMU quaternions w-first, true o_b, offsets C_b as Rotations)."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    o_true = rng.normal(size=(13, 3))
    o_true /= np.linalg.norm(o_true, axis=-1, keepdims=True)
    offsets = Rotation.random(13, random_state=seed + 1)
    joints = rng.normal(size=(n, 21, 3)) * 300.0
    q_imu = np.zeros((n, 13, 4))
    for b, (s, e) in enumerate(zip(skeleton.IMU_BONE_START, skeleton.IMU_BONE_END)):
        r_bone = Rotation.random(n, random_state=seed + 10 + b)
        q_imu[:, b] = _xyzw_to_wxyz((r_bone * offsets[b]).as_quat())
        if e < 0:
            continue
        v = r_bone.apply(o_true[b]) * rng.uniform(100, 400)
        if noise_deg:
            axis = rng.normal(size=(n, 3))
            axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
            v = Rotation.from_rotvec(axis * np.radians(noise_deg)).apply(v)
        joints[:, e] = joints[:, s] + v  # bones are taken in order: a start is set before its use
    return joints, q_imu, o_true, offsets


def test_bone_direction_estimator_absorbs_a_constant_imu_offset():
    joints, q, o_true, offsets = _bone_case(200, 0.0, seed=3)
    est = skeleton.estimate_imu_bone_directions(joints, q)
    for b, e in enumerate(skeleton.IMU_BONE_END):
        if e < 0:  # head (to the head top) and feet (to the toes): no end joint, the default stays
            assert not est.estimated[b] and np.isnan(est.residual_mean_deg[b])
            np.testing.assert_array_equal(est.table[b], skeleton.IMU_BONE_DIRECTION[b])
            continue
        # R(q_imu)^T v = C^T R^T (L R o) = L C^T o: the offset-absorbed direction, exactly
        np.testing.assert_allclose(est.table[b], offsets[b].inv().apply(o_true[b]), atol=1e-12)
        assert est.residual_mean_deg[b] < 1e-4 and est.residual_p95_deg[b] < 1e-4
    assert est.num_frames == 200
    d = est.to_dict()
    assert d["bones"]["Head"]["residual_mean_deg"] is None and d["bones"]["Sternum"]["estimated"] is True
    with pytest.raises(ValueError, match="bone_quats"):
        skeleton.estimate_imu_bone_directions(joints, q[:, :12])


def test_bone_direction_residual_grows_with_injected_noise():
    means = []
    for noise in (1.0, 4.0, 16.0):
        joints, q, o_true, offsets = _bone_case(400, noise, seed=5)
        est = skeleton.estimate_imu_bone_directions(joints, q)
        m, p95 = est.residual_mean_deg[est.estimated], est.residual_p95_deg[est.estimated]
        # each vector is turned by exactly `noise` degrees about a random axis: the residual to
        # the (slightly shrunk) mean direction is close to it, never above it by much
        assert np.all(m > 0.5 * noise) and np.all(m < 1.2 * noise) and np.all(p95 >= m)
        for b in np.flatnonzero(est.estimated):  # the direction is still found, to within the noise
            true = offsets[b].inv().apply(o_true[b])
            assert np.degrees(np.arccos(np.clip(est.table[b] @ true, -1, 1))) < 0.3 * noise
        means.append(m)
    assert np.all(means[0] < means[1]) and np.all(means[1] < means[2])


def test_head_ray_starts_at_the_head_joint():
    head = skeleton.IMU_NAMES.index("Head")
    assert skeleton.IMU_JOINT[head] == skeleton.IMU_BONE_START[head] == skeleton.TC_INDEX["Head"]
    assert skeleton.IMU_BONE_END[head] == -1
    # every ray starts at the joint its IMU turns with and, where it has an end joint, runs along
    # a bone that joint carries (the end joint's parent is the start)
    for j, s, e in zip(skeleton.IMU_JOINT, skeleton.IMU_BONE_START, skeleton.IMU_BONE_END):
        assert s == j and (e < 0 or skeleton.TC_PARENTS[e] == s)


def _blob(points: np.ndarray) -> np.ndarray:
    """An asymmetric solid in world mm (so every rotation of it is distinct)."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    return (((x - 300) ** 2 / 4 + (y + 200) ** 2 + (z - 1000) ** 2 < 500**2) & (x > 0.3 * y)).astype(np.uint8)


@pytest.mark.parametrize("turns", [1, 2, 3, -1, 5])
def test_quarter_turn_of_the_sampling_grid_is_exactly_rot90(turns):
    g0 = df.VoxelGrid((100.0, -50.0, 900.0), 0.3, 16, 100.0)
    a = _blob(g0.centers())[None]
    g1 = g0.with_yaw(0.3 + turns * math.pi / 2)
    b = _blob(g1.centers())[None]
    vec = np.array([[120.0, -40.0, 7.0]])
    rot, vec1, yaw1 = rotate_quarter_turns(a, turns, vec, yaw=0.3)
    np.testing.assert_array_equal(rot, b)
    np.testing.assert_array_equal(rot, np.rot90(a, -turns, axes=(1, 2)))
    assert math.isclose(yaw1, g1.yaw, abs_tol=1e-12)
    # the rotated vector is the same world vector seen from the new grid
    np.testing.assert_allclose(g1.to_world(vec1 / 100.0 + 7.5), g0.to_world(vec / 100.0 + 7.5), atol=1e-9)


def test_quarter_turn_matches_the_voxeliser_for_a_cube_grid():
    """A yaw of +pi/2 on the grid gives exactly np.rot90 (clockwise on (i, j)) of the yaw-0 MCV."""
    k = np.array([[510.3, 0, 161.27], [0, 507.9, 118.61], [0, 0, 1.0]])

    def look(c, tgt=(13.1, -7.3, 905.2)):
        c = np.asarray(c, float)
        z = (np.asarray(tgt) - c) / np.linalg.norm(np.asarray(tgt) - c)
        x = np.cross(z, [0, 0, 1.0])
        x /= np.linalg.norm(x)
        r = np.stack([x, np.cross(z, x), z])
        return df.Camera(k, r, -r @ c, image_size=(320, 240))

    cams = [look([3012.7, 101.3, 1003.1]), look([-57.1, 2987.3, 1511.9]), look([-2003.3, -1998.1, 801.7])]
    yy, xx = np.mgrid[:240, :320]
    mattes = (
        np.stack([(((xx - 150 - 10 * c) / 60.0) ** 2 + ((yy - 120) / 100.0) ** 2 < 1) for c in range(3)]).astype(
            np.uint8
        )
        * 255
    )
    g0 = df.VoxelGrid((10.37, 20.11, 900.53), 0.0, 64, 35.0)
    a = df.multi_channel_volume(mattes, cams, g0)
    b = df.multi_channel_volume(mattes, cams, g0.with_yaw(math.pi / 2))
    assert a.sum() > 1000
    np.testing.assert_array_equal(b, np.rot90(a, -1, axes=(1, 2)))
    np.testing.assert_array_equal(rotate_quarter_turns(a, 1)[0], b)


def test_shift_by_whole_voxels_is_exact():
    g0 = df.VoxelGrid((100.0, -50.0, 900.0), 0.7, 16, 100.0)
    a = _blob(g0.centers())[None]
    n = np.array([2, -1, 3])
    g1 = g0.with_center(np.asarray(g0.center) + g0.rotation @ (n * 100.0))
    b = _blob(g1.centers())[None]
    v = np.array([[10.0, 20.0, 30.0]])
    s, v1 = shift_voxels(a, n, 100.0, v)
    # inside the overlap the shifted volume is exact; voxels from outside are zero
    keep = np.zeros_like(b, dtype=bool)
    keep[:, : 16 - 2, 1:, : 16 - 3] = True
    np.testing.assert_array_equal(s[keep], b[keep])
    assert not s[~keep].any()
    np.testing.assert_allclose(g1.to_world(v1 / 100.0 + 7.5), g0.to_world(v / 100.0 + 7.5), atol=1e-9)


def test_random_shut_zeroes_exactly_one_channel_with_probability_p():
    mcv = np.ones((8, 4, 4, 4), dtype=np.uint8)
    n, p = 4000, 0.2
    shut = []
    for i in range(n):
        out, k = random_shut(mcv, sample_rng(7, 0, i), p)
        zero = [c for c in range(8) if not out[c].any()]
        assert zero == ([] if k < 0 else [k])
        assert mcv.all()  # input untouched
        shut.append(k)
    shut = np.array(shut)
    frac = (shut >= 0).mean()
    assert abs(frac - p) < 4 * math.sqrt(p * (1 - p) / n)  # within 4 sigma
    counts = np.bincount(shut[shut >= 0], minlength=8)
    assert counts.min() > 0.5 * counts.mean()  # roughly uniform over cameras
    # seeded: the same draws again
    again = [random_shut(mcv, sample_rng(7, 0, i), p)[1] for i in range(50)]
    assert again == shut[:50].tolist()
    assert random_shut(mcv, sample_rng(7, 0, 0), 0.0)[1] == -1


def test_shard_dataset_augmentation_is_seeded_and_consistent(capture):
    _, tr, _ = capture
    ds = ShardTorchDataset(tr, random_shut_p=0.5, max_shift=2, seed=11)
    s1, s2 = ds[5], ds[5]
    assert torch.equal(s1["mcv"], s2["mcv"]) and torch.equal(s1["target"], s2["target"])
    ds.set_epoch(1)
    assert not torch.equal(ds[5]["target"], s1["target"]) or ds[5]["yaw"] != s1["yaw"]
    # the target is the world joints seen from the sample's (shifted, turned) grid
    s = ds[7]
    loc = world_to_local(s["joints"].numpy(), s["center"].numpy(), s["yaw"])
    np.testing.assert_allclose(s["target"].numpy(), loc, atol=1e-3)
    # eval mode returns the stored sample untouched
    ev = ShardTorchDataset(tr, train=False, random_shut_p=0.5, max_shift=2)
    e = ev[7]
    np.testing.assert_array_equal(e["mcv"].numpy(), tr[7].mcv)
    assert e["shut"] == -1 and e["yaw"] == 0.0


def test_pool_mcv_mean_and_max():
    x = torch.zeros(1, 1, 4, 4, 4, dtype=torch.uint8)
    x[0, 0, 0, 0, 0] = 1
    assert pool_mcv(x, 2, "mean")[0, 0, 0, 0, 0] == pytest.approx(1 / 8)
    assert pool_mcv(x, 2, "max")[0, 0, 0, 0, 0] == 1
    assert pool_mcv(x, 1).dtype == torch.float32


def test_resumable_sampler_partitions_and_skips():
    full = ResumableSampler(10, seed=4)
    full.set_epoch(2)
    order = list(full)
    assert sorted(order) == list(range(10))
    full.set_start(4)
    assert list(full) == order[4:] and len(full) == 6
    parts = [ResumableSampler(10, seed=4, num_replicas=3, rank=r) for r in range(3)]
    for p in parts:
        p.set_epoch(2)
    got = [list(p) for p in parts]
    assert all(len(g) == 4 for g in got)  # padded to 12 like DistributedSampler
    assert set(sum(got, [])) == set(range(10))
    other = ResumableSampler(10, seed=4)
    other.set_epoch(3)
    assert list(other) != order


def test_every_bit_of_a_64_bit_seed_counts_and_small_seeds_keep_their_streams():
    """``seed`` may be up to 2**64 - 1 (train_config): seeds 2**32 apart used to give the same
    sampler order and augmentations (only the low 32 bits were used). A seed below 2**32 keeps
    the stream it always had (numpy's generator seeded with the same words)."""
    from deepfuse.data.torch_data import sample_rng

    def order(seed: int) -> list[int]:
        s = ResumableSampler(50, seed=seed)
        s.set_epoch(1)
        return list(s)

    big = 2**32 + 7
    assert order(big) != order(7) and order(2**64 - 1) != order(2**32 - 1)
    assert sample_rng(big, 1, 3).random() != sample_rng(7, 1, 3).random()
    assert order(7) == list(np.random.default_rng([7, 1, 0x5A3]).permutation(50))
    assert sample_rng(7, 1, 3).random() == np.random.default_rng([7, 1, 3, 0x5EED]).random()


@given(n=st.integers(1, 60), world=st.integers(1, 9), shuffle=st.booleans(), epoch=st.integers(0, 5))
def test_unpadded_sampler_takes_every_sample_exactly_once(n, world, shuffle, epoch):
    # what validation under DDP uses: the shares are disjoint and cover the set, sizes differ by <= 1
    parts = [ResumableSampler(n, shuffle=shuffle, seed=7, num_replicas=world, rank=r, pad=False) for r in range(world)]
    for p in parts:
        p.set_epoch(epoch)
    got = [list(p) for p in parts]
    assert sorted(sum(got, [])) == list(range(n))
    assert [len(p) for p in parts] == [len(g) for g in got]
    assert max(map(len, got)) - min(map(len, got)) <= 1
    padded = ResumableSampler(n, shuffle=shuffle, seed=7, num_replicas=world, rank=0)
    padded.set_epoch(epoch)
    assert got[0] == list(padded)  # the same order as the padded sampler, less the wrapped tail


# ------------------------------------------------------------------------------------------------
# Configs
# ------------------------------------------------------------------------------------------------


def test_presets_load_and_extend():
    names = list_presets()
    for n in ("demo_small_fusion", "demo_small_vision", "paper_totalcapture"):
        assert n in names
    for n in names:  # every shipped preset passes the checks
        assert isinstance(load_config(n), TrainConfig) and load_config(n).name == n
    fusion, vision = load_config("demo_small_fusion"), load_config("demo_small_vision")
    assert not model_config(fusion).vision_only and model_config(vision).vision_only
    assert vision.optim == fusion.optim and vision.out_dir != fusion.out_dir
    paper = load_config("paper_totalcapture")
    assert paper.optim.lr == 1e-5 and paper.optim.lr_decay == 0.2 and paper.optim.lr_step_epochs == 5
    assert load_config("paper_totalcapture_authors_lr").optim.lr == 5e-5
    assert model_config(paper).input_resolution == 64
    c = load_config("demo_small_fusion", ["train.epochs=2", "optim.lr=1e-4", 'data.train="x"'])
    assert c.train.epochs == 2 and c.optim.lr == 1e-4 and c.data.train == "x"
    assert apply_overrides({"a": {"b": 1}}, {"a.c": 2}) == {"a": {"b": 1, "c": 2}}
    with pytest.raises(ValueError, match="unknown key"):
        load_config({"train": {"epoch": 3}})
    with pytest.raises(FileNotFoundError):
        load_config("no_such_preset")


def test_toml_config(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('extends = "demo_small_fusion"\nname = "t"\n[train]\nepochs = 1\n')
    c = load_config(p)
    assert c.name == "t" and c.train.epochs == 1 and c.model.preset == "small"


# ------------------------------------------------------------------------------------------------
# Training
# ------------------------------------------------------------------------------------------------


def _losses(run: Path) -> list[tuple[int, float]]:
    recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    return [(r["step"], r["loss"]) for r in recs if "loss" in r]


def test_short_training_beats_the_grid_centre_baseline(capture, tmp_path):
    _, tr, va = capture
    cfg = tiny_config(max_steps=80, log_every=10, val_every=100)
    cfg["train"]["validate_at_start"] = True
    s = train(cfg, out_dir=tmp_path / "run", resume=False,
              datasets=(ShardTorchDataset(tr, random_shut_p=0.2, max_shift=2), ShardTorchDataset(va, train=False)))  # fmt: skip
    before, after = s["val_initial"], s["val"]
    base = after["baseline_grid_centre"]
    print(f"grid-centre baseline {base:.1f} mm; val MPJPE stage 2 before {before['mpjpe_stage2']:.1f} mm, "
          f"after 80 steps {after['mpjpe_stage2']:.1f} mm (stage 1 {after['mpjpe_stage1']:.1f} mm)")  # fmt: skip
    assert before["mpjpe_stage2"] > 0.8 * base  # untrained: no better than the centre
    assert after["mpjpe_stage2"] < 0.5 * base
    assert after["mpjpe_stage1"] < 0.6 * base
    out = tmp_path / "run"
    for name in ("model.safetensors", "metrics.jsonl", "config.json", "summary.json", "training_curves.png"):
        assert (out / name).is_file(), name


def test_resume_reproduces_the_uninterrupted_losses(capture, tmp_path):
    _, tr, _ = capture
    ds = ShardTorchDataset(MemoryShards(tr.items[:36], tr.meta), random_shut_p=0.3, max_shift=2)  # 5 steps/epoch
    cfg = tiny_config(max_steps=12, checkpoint_every=3)
    cfg["optim"].update(lr_step_epochs=1, lr_decay=0.5)  # the scheduler changes the lr every epoch
    train(cfg, out_dir=tmp_path / "a", datasets=(ds, None), resume=False)
    half = apply_overrides(cfg, {"train.max_steps": 7})  # stops mid-epoch 1 (step 2 of 5)
    b1 = train(half, out_dir=tmp_path / "b", datasets=(ds, None), resume=False)
    assert b1["global_step"] == 7 and b1["stopped_at_max_steps"]
    ck = load_checkpoint(find_latest_checkpoint(tmp_path / "b"))
    assert ck["state"]["global_step"] == 7 and ck["state"]["epoch"] == 1 and ck["state"]["step_in_epoch"] == 2
    b2 = train(cfg, out_dir=tmp_path / "b", datasets=(ds, None), resume="auto")
    assert b2["global_step"] == 12
    la, lb = _losses(tmp_path / "a"), _losses(tmp_path / "b")
    assert [s for s, _ in la] == list(range(1, 13))
    assert la == lb  # identical loss sequence, bit for bit
    wa, _ = load_weights(tmp_path / "a" / "model.safetensors")
    wb, _ = load_weights(tmp_path / "b" / "model.safetensors")
    for (ka, va), (kb, vb) in zip(wa.state_dict().items(), wb.state_dict().items()):
        assert ka == kb and torch.equal(va, vb), ka


def test_checkpoints_load_with_weights_only(capture, tmp_path):
    _, tr, _ = capture
    ds = ShardTorchDataset(MemoryShards(tr.items[:16], tr.meta))
    train(tiny_config(max_steps=2, checkpoint_every=1), out_dir=tmp_path / "r", datasets=(ds, None), resume=False)
    p = find_latest_checkpoint(tmp_path / "r")
    obj = torch.load(p, weights_only=True)
    assert obj["state"]["global_step"] == 2 and "optimizer" in obj and "rng" in obj
    assert len(list((tmp_path / "r" / "checkpoints").glob("step_*.pt"))) <= 2  # keep_checkpoints
    m, meta = load_weights(p)
    assert meta.config["input_resolution"] == 16 and meta.spec.resolution == 32 and meta.spec.pool_factor(m.config) == 2


def test_safetensors_round_trip_with_config_metadata(tmp_path):
    from safetensors import safe_open

    from deepfuse.model import DeepFuse, DeepFuseConfig

    torch.manual_seed(0)
    cfg = DeepFuseConfig(**{k: v for k, v in TINY.items() if k != "preset"}, vision_only=False, theta=2.5)
    m = DeepFuse(cfg)
    with torch.no_grad():  # non-trivial BN statistics
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm3d):
                mod.running_mean.uniform_(-1, 1)
                mod.running_var.uniform_(0.5, 2)
    info = df.InputSpec(resolution=32, voxel_size=70.0, bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())
    p = save_weights(m, tmp_path / "w.safetensors", info, extra={"name": "t", "step": 3})
    with safe_open(str(p), framework="pt") as f:
        md = f.metadata()
    assert json.loads(md["deepfuse_config"]) == cfg.to_dict()
    m2, meta = load_weights(p)
    assert meta.config == cfg.to_dict() and meta.spec == info and meta.extra["step"] == 3
    assert m2.config == cfg and not m2.training
    for (k, v), (k2, v2) in zip(m.state_dict().items(), m2.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    x = (torch.rand(2, 8, 16, 16, 16) > 0.5).float()
    d = torch.nn.functional.normalize(torch.randn(2, 13, 3), dim=-1)
    m.eval()
    with torch.no_grad():
        torch.testing.assert_close(m(x, d)["j2"], m2(x, d)["j2"], rtol=0, atol=0)


# ------------------------------------------------------------------------------------------------
# Config dataclasses: types, ranges, --set, printing
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "override, key",
    [
        ("train.epochs=two", "train.epochs"),
        ("train.epochs=abc", "train.epochs"),
        ("train.epochs=0", "train.epochs"),
        ("train.epochs=-1", "train.epochs"),
        ("train.epochs=1.5", "train.epochs"),
        ("optim.lr=abc", "optim.lr"),
        ("optim.lr=-1", "optim.lr"),
        ("optim.lr=0", "optim.lr"),
        ("optim.lr=nan", "optim.lr"),
        ("optim.lr=inf", "optim.lr"),
        ("train.batch_size=true", "train.batch_size"),
        ("train.amp=maybe", "train.amp"),
        ("data.random_shut_p=1.5", "data.random_shut_p"),
        ("data.source=folder", "data.source"),
        ("model.vision_only=perhaps", "model.vision_only"),
        ("seed=-3", "seed"),
    ],
)
def test_set_values_are_parsed_and_checked_against_the_field(override, key):
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: expected") as exc:
        load_config("demo_small_fusion", [override])
    assert isinstance(exc.value, df.DeepfuseError) and isinstance(exc.value, ValueError)


@pytest.mark.parametrize("epochs", [0, -1, 1.5, "2", True, None])
def test_bad_values_in_a_config_dict_or_file_name_the_key(tmp_path, epochs):
    with pytest.raises(ConfigError, match=r"^train\.epochs: expected an integer >= 1"):
        load_config({"train": {"epochs": epochs}})
    with pytest.raises(ConfigError, match=r"^train\.epochs: expected an integer >= 1"):
        load_config("demo_small_fusion", {"train.epochs": epochs})
    p = tmp_path / "user.json"
    p.write_text(json.dumps({"extends": "demo_small_fusion", "train": {"epochs": epochs}}))
    with pytest.raises(ConfigError, match=r"^train\.epochs: expected an integer >= 1"):
        load_config(p)


def test_set_text_is_parsed_for_the_field_type():
    c = load_config(
        "demo_small_fusion",
        ["train.epochs=4", "optim.lr=2.5e-4", "train.amp=false", "data.val=null", "train.max_steps=1e3",
         'data.train_sequences=[[1, "walking1"], [3, "acting2"]]', "name=123", "data.train=runs/x=y",
         "model.vision_only=true", "model.imu_bone_start=[0,1,2,3,4,5,6,7,8,9,10,11,12]", "train.amp_dtype=fp16"],
    )  # fmt: skip
    assert c.train.epochs == 4 and type(c.train.epochs) is int
    assert c.optim.lr == 2.5e-4 and c.train.amp is False and c.data.val is None and c.train.max_steps == 1000
    assert c.data.train_sequences == ((1, "walking1"), (3, "acting2"))
    assert c.name == "123" and c.data.train == "runs/x=y" and c.train.amp_dtype == "float16"
    assert c.network().vision_only is True and c.network().imu_bone_start == tuple(range(13))
    # the Python form takes values as they are, and the result is a new frozen config
    base = load_config("demo_small_fusion")
    assert apply_overrides(base, {"train.epochs": 7}).train.epochs == 7 and base.train.epochs == 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        base.train.epochs = 5  # type: ignore[misc]


def test_unknown_keys_list_the_valid_ones():
    with pytest.raises(ConfigError, match="unknown key 'train.epoch'") as exc:
        load_config("demo_small_fusion", ["train.epoch=3"])
    assert all(k in str(exc.value) for k in ("epochs", "batch_size", "checkpoint_every"))
    with pytest.raises(ConfigError, match="unknown key 'optimiser.lr'") as exc:
        load_config("demo_small_fusion", ["optimiser.lr=1"])
    assert "optim.lr" in str(exc.value) and "train.epochs" in str(exc.value)
    with pytest.raises(ConfigError, match="unknown key 'model.layers'") as exc:
        load_config({"model": {"layers": 3}})
    assert "input_resolution" in str(exc.value) and "preset" in str(exc.value)
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        load_config("demo_small_fusion", ["train.epochs"])


def test_config_prints_as_json_that_loads_back_equal(tmp_path):
    c = load_config("paper_totalcapture_shards", ["train.epochs=3", 'data.train_sequences=[[1, "walking1"]]'])
    d = json.loads(str(c))
    assert d["train"]["epochs"] == 3 and d["optim"]["lr"] == 1e-5 and d["data"]["train_sequences"] == [[1, "walking1"]]
    assert TrainConfig.from_dict(d) == c
    p = tmp_path / "again.json"
    p.write_text(str(c))
    assert load_config(p) == c
    text = c.describe()
    assert "train.epochs = 3  # passes over the training set" in text and "optim.lr = 1e-05  # learning rate" in text
    assert 'data.train_sequences = [[1, "walking1"]]' in text and 'model.preset = "paper"' in text
    # every key of the printed config is a key --set accepts
    keys = [f"{s}.{k}" if isinstance(v, dict) else s for s, v in d.items() for k in (v if isinstance(v, dict) else [s])]
    assert set(keys) <= set(TrainConfig.all_keys())


def _cli(capsys, *argv: str) -> tuple[int, str, str]:
    from deepfuse.cli import main

    rc = main(["train", *argv])
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.mark.parametrize(
    ("env", "needle"),
    [
        ({"WORLD_SIZE": "2", "RANK": "0"}, "WORLD_SIZE=2 but MASTER_ADDR and MASTER_PORT are not set: start"),
        ({"WORLD_SIZE": "2", "RANK": "1", "MASTER_ADDR": "127.0.0.1"}, "WORLD_SIZE=2 but MASTER_PORT is not set"),
        ({"WORLD_SIZE": "2", "RANK": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "1"}, "0 <= RANK < WORLD_SIZE"),
        ({"WORLD_SIZE": "0"}, "need WORLD_SIZE >= 1"),
        ({"WORLD_SIZE": "two"}, "environment variables are not integers"),
    ],
)
def test_cli_names_a_bad_distributed_environment_in_one_line(capsys, monkeypatch, shards4, tmp_path, env, needle):
    # a world of several processes set by hand, without torchrun's rendezvous address: torch
    # would raise from deep inside init_process_group (or wait for peers that never come)
    for k in ("WORLD_SIZE", "RANK", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT"):
        monkeypatch.delenv(k, raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    cfg = str(_user_config(tmp_path, shards4))
    rc, _, err = _cli(capsys, cfg, "--out", str(tmp_path / "run"), "--no-progress", "--set", "model.num_cameras=4")
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 2 and len(lines) == 1 and needle in lines[0], err  # 2: a configuration error
    assert "Traceback" not in err and not (tmp_path / "run").exists()


@pytest.mark.parametrize("override", ["train.epochs=two", "train.epochs=abc", "optim.lr=abc", "optim.lr=-1",
                                      "train.epochs=0", "train.epochs=1.5", "train.epoch=3"])  # fmt: skip
def test_cli_rejects_bad_set_values_in_one_line(capsys, override):
    rc, out, err = _cli(capsys, "demo_small_fusion", "--set", override, "--print-config")
    key = override.split("=")[0]
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("deepfuse train: ") and key in err and "Traceback" not in err


def test_cli_prints_the_checked_config(capsys):
    rc, out, err = _cli(capsys, "demo_small_fusion", "--set", "train.epochs=2", "--set", "optim.lr=1e-4",
                        "--train-data", "some/folder", "--print-config")  # fmt: skip
    assert rc == 0
    d = json.loads(out)
    assert d["train"]["epochs"] == 2 and d["optim"]["lr"] == 1e-4 and d["data"]["train"] == "some/folder"
    assert d["train"]["device"] == "auto"


@pytest.mark.parametrize("device", ["cpu", "cuda:1", "auto"])
def test_cli_device_is_a_shorthand_for_train_device(capsys, device):
    rc, out, _ = _cli(capsys, "demo_small_fusion", "--device", device, "--print-config")
    assert rc == 0 and json.loads(out)["train"]["device"] == device


def test_cli_bad_device_is_a_usage_error_naming_the_key(capsys):
    rc, out, err = _cli(capsys, "demo_small_fusion", "--device", "tpu", "--print-config")
    assert rc == 2 and out == "" and err.count("\n") == 1 and "train.device" in err and "'tpu'" in err


# ------------------------------------------------------------------------------------------------
# Reliability: clean errors, damaged checkpoints, exact resume after Ctrl-C
# ------------------------------------------------------------------------------------------------

#: An even smaller network for the resume tests: 8^3 input of 280 mm (pooled from 32^3 of 70 mm).
MICRO = dict(
    preset=None, num_cameras=8, input_resolution=8, voxel_size=280.0, heatmap_resolution=4, stem_channels=4,
    stem_stride=1, channels=8, channel_increase=4, depth=1, num_blocks=1,
)  # fmt: skip


def micro_config(**train_kw) -> dict:
    t = {"epochs": 100, "batch_size": 4, "log_every": 1, "checkpoint_every": 2, "validate_at_start": False,
         "progress": False, "max_steps": 6}  # fmt: skip
    t.update(train_kw)
    return {"name": "micro", "seed": 5, "model": dict(MICRO), "optim": {"lr": 2e-3, "lr_step_epochs": 1, "lr_decay": 0.5},
            "train": t}  # fmt: skip


@pytest.fixture(scope="module")
def micro_reference(capture, tmp_path_factory):
    """(dataset of 16 augmented samples = 4 steps/epoch, config, folder of an uninterrupted 6-step run)."""
    _, tr, _ = capture
    ds = ShardTorchDataset(MemoryShards(tr.items[:16], tr.meta), random_shut_p=0.5, max_shift=2, seed=2)
    out = tmp_path_factory.mktemp("micro_reference")
    train(micro_config(), out_dir=out, datasets=(ds, None), resume=False)
    return ds, micro_config(), out


def _same_run(a: Path, b: Path) -> None:
    """Identical loss sequences and final weights, BatchNorm running statistics included."""
    assert _losses(a) == _losses(b) and [s for s, _ in _losses(a)] == list(range(1, 7))
    wa, wb = (
        load_weights(a / "model.safetensors")[0].state_dict(),
        load_weights(b / "model.safetensors")[0].state_dict(),
    )
    assert list(wa) == list(wb) and any("running_mean" in k for k in wa)
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


@pytest.mark.parametrize("signals", [1, 2])
def test_ctrl_c_mid_step_then_resume_equals_the_uninterrupted_run(micro_reference, tmp_path, monkeypatch, signals):
    """SIGINT arrives during the forward pass of step 5 (after BatchNorm updated its statistics).
    One Ctrl-C: step 5 finishes and is checkpointed. Two: the run stops at once without a
    checkpoint, the step-4 one is resumed. Either way the resumed run equals the uninterrupted one."""
    import signal

    from deepfuse.model import DeepFuse

    ds, cfg, ref = micro_reference
    forward, calls = DeepFuse.forward, []

    def interrupting_forward(self, *args, **kw):
        out = forward(self, *args, **kw)
        calls.append(1)
        if len(calls) == 5:
            for _ in range(signals):
                signal.raise_signal(signal.SIGINT)
        return out

    monkeypatch.setattr(DeepFuse, "forward", interrupting_forward)
    # Ctrl-C as in an interactive shell: a suite started as a background job of a shell without
    # job control (as some CI runners start it) inherits SIGINT ignored, which a run puts back too
    started_with = signal.signal(signal.SIGINT, signal.default_int_handler)
    lines: list[str] = []
    try:
        with pytest.raises(KeyboardInterrupt):
            train(cfg, out_dir=tmp_path, datasets=(ds, None), resume=False, log=lines.append)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler is put back
    finally:
        signal.signal(signal.SIGINT, started_with)
    monkeypatch.setattr(DeepFuse, "forward", forward)
    last = load_checkpoint(find_latest_checkpoint(tmp_path))
    assert last["state"]["global_step"] == (5 if signals == 1 else 4)
    s = train(cfg, out_dir=tmp_path, datasets=(ds, None), resume="auto", log=lines.append)
    assert s["global_step"] == 6
    _same_run(ref, tmp_path)


def _tiny_checkpoint(path: Path) -> Path:
    from deepfuse.model import DeepFuse, DeepFuseConfig
    from deepfuse.train import save_checkpoint

    m = DeepFuse(DeepFuseConfig(**{k: v for k, v in MICRO.items() if k != "preset"}))
    opt = torch.optim.RMSprop(m.parameters(), lr=1e-3)
    return save_checkpoint(path, model=m, optimizer=opt, scheduler=None, scaler=None, state={"global_step": 1},
                           config={"name": "x"}, info={})  # fmt: skip


def test_load_checkpoint_names_the_path_of_a_damaged_file(tmp_path):
    good = _tiny_checkpoint(tmp_path / "good.pt")
    assert load_checkpoint(good)["state"] == {"global_step": 1}
    data = good.read_bytes()
    cases = {
        "empty.pt": b"",
        "truncated.pt": data[: len(data) // 2],
        "text.pt": b"not a checkpoint at all\n",
        "flipped.pt": data[:100] + bytes(b ^ 0xFF for b in data[100:400]) + data[400:],
    }
    for name, content in cases.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(CheckpointError, match=re.escape(str(tmp_path / name))) as exc:
            load_checkpoint(tmp_path / name)
        assert isinstance(exc.value, df.DeepfuseError) and "\n" not in str(exc.value), name
    torch.save({"format": "something-else", "model": {}}, tmp_path / "foreign.pt")
    with pytest.raises(CheckpointError, match="not a deepfuse training checkpoint"):
        load_checkpoint(tmp_path / "foreign.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "plain.pt")
    with pytest.raises(CheckpointError, match=re.escape(str(tmp_path / "plain.pt"))):
        load_checkpoint(tmp_path / "plain.pt")
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")


def test_auto_resume_skips_a_damaged_latest_checkpoint(micro_reference, tmp_path):
    ds, cfg, ref = micro_reference
    train(apply_overrides(cfg, {"train.max_steps": 5}), out_dir=tmp_path, datasets=(ds, None), resume=False)
    latest = find_latest_checkpoint(tmp_path)
    assert latest.name == "step_00000005.pt"
    latest.write_bytes(latest.read_bytes()[:1000])  # a torn write
    lines: list[str] = []
    s = train(cfg, out_dir=tmp_path, datasets=(ds, None), resume="auto", log=lines.append)
    assert any(x.startswith("warning: skipping a damaged checkpoint") and str(latest) in x for x in lines)
    assert any("resumed from" in x and "step_00000004.pt" in x for x in lines)
    assert s["global_step"] == 6
    _same_run(ref, tmp_path)
    # nothing readable left: a clear error, not a silent fresh start
    for p in (tmp_path / "checkpoints").glob("step_*.pt"):
        p.write_bytes(b"")
    with pytest.raises(CheckpointError, match="no readable checkpoint"):
        train(cfg, out_dir=tmp_path, datasets=(ds, None), resume="auto")


@functools.cache
def four_camera_shards(base: str) -> str:
    """The test split of the tiny capture converted with cameras 1-4 only (64 frames)."""
    from deepfuse.data.convert import ConvertConfig, convert

    root, _, _ = tiny_capture(str(Path(base) / "tiny_capture"))
    out = Path(base) / "shards_4cam"
    if not (out / "manifest.json").exists():
        convert(root, out, ConvertConfig(cameras=(1, 2, 3, 4)), split="test", progress=False)
    return str(out)


@pytest.fixture(scope="module")
def shards4(tmp_path_factory):
    return four_camera_shards(str(tmp_path_factory.getbasetemp()))


def _user_config(tmp_path: Path, shards: str, **data) -> Path:
    cfg = micro_config(max_steps=1, device="cpu")
    cfg["data"] = {"source": "shards", "train": shards, "train_sequences": "test", "mcv_resolution": 16,
                   "mcv_voxel_size": 140.0, **data}  # fmt: skip
    p = tmp_path / "user.json"
    p.write_text(json.dumps(cfg))
    return p


def test_train_errors_are_deepfuse_errors_naming_the_cause(shards4, tmp_path):
    cfg = _user_config(tmp_path, shards4)
    with pytest.raises(ConfigError, match=r"4 camera channels but the model takes 8 \(model.num_cameras\)"):
        train(cfg, out_dir=tmp_path / "r", resume=False)
    with pytest.raises(ConfigError, match=r"^data\.train_sequences: 'train' selects no frame in .*shards_4cam"):
        train(cfg, overrides=["data.train_sequences=train"], out_dir=tmp_path / "r", resume=False)
    with pytest.raises(ConfigError, match=r"^data\.train_sequences: \[subject, sequence\] pairs only apply"):
        train(cfg, overrides=['data.train_sequences=[[4, "walking2"]]'], out_dir=tmp_path / "r", resume=False)
    with pytest.raises(ConfigError, match=r"^data\.train: the training data path is not set"):
        train(cfg, overrides=["data.train=null"], out_dir=tmp_path / "r", resume=False)
    # with a matching model the same shards train
    s = train(cfg, overrides=["model.num_cameras=4"], out_dir=tmp_path / "ok", resume=False)
    assert s["global_step"] == 1


def test_cli_turns_train_errors_into_one_line(shards4, tmp_path, capsys):
    cfg = str(_user_config(tmp_path, shards4))
    bad = tmp_path / "bad_shards"
    shutil.copytree(shards4, bad)
    h5 = next(bad.glob("*.h5"))
    h5.write_bytes(h5.read_bytes()[: h5.stat().st_size // 2])
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00" * 64)
    eight = str(_tiny_checkpoint(tmp_path / "8cam.pt"))
    # exit 2: a config value (the data or the checkpoint do not fit it); 1: bad data or files, or a
    # selection that leaves no frame (as for evaluate and calibrate)
    cases = [
        ([], "4 camera channels", 2),
        (["--set", "data.train_sequences=train"], "selects no frame", 1),
        (["--set", f"data.train={bad}"], str(h5), 1),
        (["--set", "model.num_cameras=4", "--resume", str(junk)], str(junk), 1),
        (["--set", "model.num_cameras=4", "--resume", str(tmp_path / "none.pt")], "no such checkpoint", 1),
        (["--set", "model.num_cameras=4", "--resume", eight], "model.num_cameras: 8 in the checkpoint, 4 now", 2),
    ]
    for extra, needle, code in cases:
        rc, _, err = _cli(capsys, cfg, "--out", str(tmp_path / "run"), "--no-progress", *extra)
        lines = [x for x in err.splitlines() if x.strip()]
        assert rc == code and len(lines) == 1 and lines[0].startswith("deepfuse train: "), (extra, err)
        assert needle in lines[0] and "Traceback" not in err, (extra, err)


def test_the_demo_presets_point_at_the_shards_the_demo_writes():
    # the presets named the format-1 folders shards/train_gt and shards/train_hull, which the demo
    # no longer writes (one folder of matte shards per split serves every centring): a
    # `deepfuse train demo_small_fusion` after the demo found no data
    import inspect

    from deepfuse import demo

    out = Path(inspect.signature(demo.run_demo).parameters["out"].default)
    for name in ("demo_small_fusion", "demo_small_vision"):
        c = load_config(name)
        assert Path(c.data.train) == Path(c.data.val) == out / "shards" / "train", name
    # the synthetic and TotalCapture paper presets name one folder per split as well
    assert load_config("paper_synthetic").data.train.endswith("shards/train")
    assert load_config("paper_totalcapture_shards").data.train == "data/totalcapture_shards/train"


# --- MemoryShards.resolution ----------------------------------------------------------------------


def test_memory_shards_resolution_without_volumes_is_a_dtype_error():
    src = MemoryShards([Sample(1, "acting1", 0)])
    with pytest.raises(DTypeError, match=r"MemoryShards: item 0 has no mcv and meta has no 'resolution'"):
        _ = src.resolution
    # the dataset over such shards refuses them with the same error (a TypeError as well)
    with pytest.raises(DTypeError, match="MemoryShards: item 0 has no mcv"):
        ShardTorchDataset(src)


def test_memory_shards_resolution_from_meta_or_volume():
    vol = np.zeros((2, 8, 8, 8), np.uint8)
    assert MemoryShards([Sample(1, "acting1", 0)], {"resolution": 32}).resolution == 32
    assert MemoryShards([Sample(1, "acting1", 0, mcv=vol)]).resolution == 8
    assert MemoryShards([Sample(1, "acting1", 0, mcv=vol)], {"resolution": 0}).resolution == 8  # 0: unset


def test_epoch_bookkeeping_lr_schedule_and_last_epoch_validation(capture, tmp_path):
    """3 whole epochs of 4 steps (no max_steps): 12 steps; the learning rate halves at each epoch
    (lr_step_epochs 1, lr_decay 0.5: 2e-3, 1e-3, 5e-4 by the step's epoch); validation runs every
    2nd epoch *and* after the last one (epoch 3); the best weights' epoch is the validated epoch
    whose MPJPE was lowest (the epoch just finished, not the next one)."""
    _, tr, va = capture
    ds = ShardTorchDataset(MemoryShards(tr.items[:16], tr.meta))
    val = ShardTorchDataset(MemoryShards(va.items[:8], va.meta))
    cfg = micro_config(epochs=3, max_steps=None, val_every=2, checkpoint_every=100)
    out = train(cfg, out_dir=tmp_path / "r", datasets=(ds, val), resume=False)
    recs = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines() if x.strip()]
    steps = [r for r in recs if "loss" in r]
    assert [r["step"] for r in steps] == list(range(1, 13)) and out["global_step"] == 12
    for r in steps:
        assert r["lr"] == pytest.approx(2e-3 * 0.5 ** ((r["step"] - 1) // 4), rel=1e-12), r["step"]
    vals = [r for r in recs if "val_mpjpe_stage2" in r]
    assert [r["epoch"] for r in vals] == [2, 3]
    best = min(vals, key=lambda r: r["val_mpjpe_stage2"])
    assert out["best"]["epoch"] == best["epoch"] and out["best"]["global_step"] == best["step"]
