"""Matte shards (python/deepfuse/data/shards.py) and the dataset that voxelises them on the fly
(python/deepfuse/data/torch_data.py: MatteShardTorchDataset).

References are independent of the shard code: the volumes are compared with
:func:`deepfuse.multi_channel_volume` on the *original* mattes as the TotalCapture reader decodes
them, the grid-local targets with scipy's rotation about +z, the hull errors with a plain loop.
"""

from __future__ import annotations

import functools
import gc
import json
import math
import os
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation
from torch.utils.data import DataLoader

import deepfuse as df
from deepfuse import synth
from deepfuse.data import convert as cv
from deepfuse.data import shards as sh
from deepfuse.data.torch_data import MatteShardTorchDataset, collate, hull_error_offsets, seed_worker
from deepfuse.data.totalcapture import TotalCapture
from deepfuse.errors import FormatError
from deepfuse.packed import pack_matte


@functools.cache
def _capture(base: str) -> tuple[str, str]:
    """(TotalCapture-format root, its shard folder): S1 walking2 + acting1, 6 frames, 192x108 mattes."""
    root, out = Path(base) / "root", Path(base) / "shards"
    if not (out / sh.MANIFEST_NAME).exists():
        synth.generate(root, subjects=(1,), sequences=["walking2", "acting1"], frames=6, render_scale=0.1,
                       progress=False, seed=3)  # fmt: skip
        cv.convert(root, out, cv.ConvertConfig(frames_per_shard=4, batch=2), progress=False)
    return str(root), str(out)


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> tuple[str, str]:
    return _capture(str(tmp_path_factory.getbasetemp() / "matte_shards"))


@functools.cache
def _original(root: str, subject: int, sequence: str, frame: int) -> np.ndarray:
    """The reader's (K, H, W) uint8 mattes of one frame (decoded once per test session)."""
    return np.asarray(TotalCapture(root).open(subject, sequence).mattes(frame))


def _local_reference(points: np.ndarray, center: np.ndarray, yaw: float) -> np.ndarray:
    """Grid-local mm by scipy: the inverse of the grid's rotation about +z, applied to p - c."""
    return Rotation.from_euler("z", yaw).inv().apply(np.asarray(points, dtype=np.float64) - center)


# ------------------------------------------------------------------------------------------------
# On-the-fly volumes equal the original mattes' volumes
# ------------------------------------------------------------------------------------------------


@settings(max_examples=15, deadline=None)
@given(
    index=st.integers(0, 11),
    yaw=st.floats(-math.pi, math.pi),
    offset=st.tuples(*[st.floats(-300.0, 300.0)] * 3),
    grid=st.sampled_from([(8, 280.0), (16, 140.0), (12, 150.0)]),
)
def test_volumes_from_shards_equal_the_original_mattes_volumes(capture, index, yaw, offset, grid):
    root, out = capture
    ds = sh.ShardDataset(out, float_dtype=np.float64)
    it = ds.row(index)
    g = df.VoxelGrid(tuple(np.asarray(it["center"]) + offset), yaw, *grid)
    want = df.multi_channel_volume(_original(root, it["subject"], it["sequence"], it["frame"]), ds.cameras, g)
    got = sh.voxelize_packed(it["mattes"], ds.cameras, g, 0.5)
    assert got.shape == want.shape == (8, grid[0], grid[0], grid[0]) and got.dtype == np.uint8 and want.any()
    np.testing.assert_array_equal(got, want)


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), epoch=st.integers(0, 50), index=st.integers(0, 11))
def test_training_items_are_the_original_mattes_on_a_random_grid(capture, seed, epoch, index):
    """A training item's grid is drawn per (seed, epoch, index): continuous yaw and centre offset;
    its volume, targets and bone directions are those of that grid on the original data."""
    root, out = capture
    ds = MatteShardTorchDataset(out, resolution=16, voxel_size=140.0, center_jitter=120.0, seed=seed)
    ds.set_epoch(epoch)
    item = ds[index]
    row = ds.shards.row(index)
    center, yaw = item["center"].numpy(), item["yaw"]
    assert -math.pi <= yaw <= math.pi and np.all(np.abs(center - row["center"]) <= 120.0 + 1e-9)
    g = df.VoxelGrid(tuple(center), yaw, 16, 140.0)
    assert ds.grid(index) == g
    want = df.multi_channel_volume(_original(root, row["subject"], row["sequence"], row["frame"]), ds.shards.cameras, g)
    assert want.any()
    np.testing.assert_array_equal(item["mcv"].numpy(), want)
    np.testing.assert_allclose(item["target"].numpy(), _local_reference(row["joints"], center, yaw), atol=1e-3)
    world_dirs = Rotation.from_quat(row["bone_quats"][:, [1, 2, 3, 0]]).apply(np.array(ds.bone_table))
    np.testing.assert_allclose(item["bone_dirs"].numpy(), Rotation.from_euler("z", yaw).inv().apply(world_dirs),
                               atol=1e-6)  # fmt: skip
    assert item["camera_mask"].dtype == torch.bool and item["camera_mask"].all()


def test_augmentation_is_a_function_of_seed_epoch_and_index(capture):
    _, out = capture
    kw = dict(resolution=8, voxel_size=280.0, center_jitter=80.0, max_shift=1, random_shut_p=0.5)
    a, b = MatteShardTorchDataset(out, seed=7, **kw), MatteShardTorchDataset(out, seed=7, **kw)
    b.set_epoch(0)
    for i in (5, 0, 11, 5):  # any order
        x, y = a[i], b[i]
        assert x["yaw"] == y["yaw"] and x["shut"] == y["shut"]
        assert torch.equal(x["mcv"], y["mcv"]) and torch.equal(x["center"], y["center"])
    a.set_epoch(1)
    yaws = {round(a[i]["yaw"], 9) for i in range(12)} | {round(b[i]["yaw"], 9) for i in range(12)}
    assert len(yaws) == 24  # continuous draws: every (epoch, index) its own yaw
    other = MatteShardTorchDataset(out, seed=8, **kw)
    assert other[5]["yaw"] != b[5]["yaw"]
    ev = MatteShardTorchDataset(out, train=False, **kw)  # evaluation: the stored hull centre, yaw 0
    for i in (0, 7):
        x = ev[i]
        assert x["yaw"] == 0.0 and x["shut"] == -1
        np.testing.assert_array_equal(x["center"].numpy(), ev.shards.row(i)["center"])


def test_random_shut_zeroes_the_channel_and_clears_its_mask(capture):
    _, out = capture
    ds = MatteShardTorchDataset(out, resolution=8, voxel_size=280.0, random_shut_p=1.0, seed=1, yaw_range=0.0)
    for i in range(4):
        x = ds[i]
        k = x["shut"]
        assert 0 <= k < 8 and not x["mcv"][k].any() and not x["camera_mask"][k]
        assert int(x["camera_mask"].sum()) == 7


def test_dataloader_with_forked_workers_gives_the_same_items(capture):
    _, out = capture
    ds = MatteShardTorchDataset(out, resolution=8, voxel_size=280.0, center_jitter=50.0, seed=3)
    ds.set_epoch(2)
    ds.shards.row(0)  # a file handle in the parent: must not travel
    clone = pickle.loads(pickle.dumps(ds))
    assert torch.equal(clone[4]["mcv"], ds[4]["mcv"])
    ctx = torch.multiprocessing.get_context("fork")
    loader = DataLoader(ds, batch_size=3, num_workers=2, collate_fn=collate, worker_init_fn=seed_worker,
                        multiprocessing_context=ctx)  # fmt: skip
    got = list(loader)
    assert sum(b["mcv"].shape[0] for b in got) == len(ds) >= 12
    mcv = torch.cat([b["mcv"] for b in got])
    yaw = torch.cat([b["yaw"] for b in got])
    for i in range(len(ds)):
        assert torch.equal(mcv[i], ds[i]["mcv"]) and yaw[i].item() == ds[i]["yaw"]
    assert got[0]["camera_mask"].shape == (3, 8)


def _open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc/self/fd (Linux)")
def test_an_open_shard_holds_two_file_descriptors_and_releases_them(capture):
    # h5py's handle plus one map of the file for all its per-frame arrays (a map per array held 14)
    _, out = capture
    ds = sh.ShardDataset(out)
    n = len({str(ds.locate(i)[0].path) for i in range(len(ds))})
    before = _open_fds()
    rows = [ds.row(i) for i in range(len(ds))]
    opened = _open_fds() - before
    assert n >= 2 and opened == 2 * n, (opened, n)
    assert rows[-1]["joints"].shape[-1] == 3
    del rows
    ds.close()
    gc.collect()
    assert _open_fds() == before


# ------------------------------------------------------------------------------------------------
# Centring
# ------------------------------------------------------------------------------------------------


def test_gt_hull_error_centres_are_the_root_plus_a_measured_hull_error(capture):
    _, out = capture
    shards = sh.ShardDataset(out, float_dtype=np.float64)
    idx = [0, 2, 3, 5, 9]
    want = []
    for i in idx:  # independent: row by row
        r = shards.row(i)
        if r["center_ok"]:
            want.append(r["center"] - r["joints"][0])
    np.testing.assert_allclose(hull_error_offsets(shards, idx), np.array(want), atol=1e-12)
    ds = MatteShardTorchDataset(shards, indices=idx, center_mode="gt_hull_error", resolution=8, voxel_size=280.0)
    for j in range(len(idx)):
        x = ds[j]
        off = x["center"].numpy() - shards.row(idx[j])["joints"][0]
        assert np.min(np.linalg.norm(np.array(want) - off, axis=1)) < 1e-9
    spec = ds.input_spec(num_joints=21)
    assert spec.center == "hull" and spec.resolution == 8 and spec.threshold == 0.5
    with pytest.raises(ValueError, match="training only"):
        MatteShardTorchDataset(shards, center_mode="gt_hull_error", train=False)
    with pytest.raises(ValueError, match="center_mode"):
        MatteShardTorchDataset(shards, center_mode="middle")


def test_train_config_centring_reaches_the_dataset(capture):
    from deepfuse.train import build_run_data, load_config

    _, out = capture
    micro = dict(preset=None, num_cameras=8, input_resolution=8, voxel_size=280.0, heatmap_resolution=4,
                 stem_channels=4, stem_stride=1, channels=8, channel_increase=4, depth=1, num_blocks=1)  # fmt: skip
    base = {"name": "c", "model": micro, "data": {"train": out, "val": out, "train_sequences": "train_all",
            "val_sequences": None, "mcv_resolution": 16, "mcv_voxel_size": 140.0}}  # fmt: skip
    cfg = load_config(base)
    assert cfg.data.center_mode == "hull"  # the default: the test-time centre
    d = build_run_data(cfg)
    assert d.train.center_mode == "hull" and d.train.resolution == 16 and d.train.voxel_size == 140.0
    d = build_run_data(cfg.with_overrides({"data.center_mode": "gt_hull_error"}))
    assert d.train.center_mode == "gt_hull_error" and d.train.hull_errors.shape[1] == 3
    with pytest.raises(sh.ThresholdMismatchError, match=r"packed at threshold 0.5.*threshold 0.6"):
        build_run_data(cfg.with_overrides({"data.threshold": 0.6}))


# ------------------------------------------------------------------------------------------------
# Absent cameras, thresholds, old shards
# ------------------------------------------------------------------------------------------------


def _write_shard(path: Path, cams: list, mattes: list, threshold: float = 0.5) -> None:
    n, k = len(mattes), len(cams)
    attrs = {"format": sh.FORMAT_NAME, "version": sh.FORMAT_VERSION, "subject": 11, "sequence": "Directions 1",
             "part": 0, "split": "test", "seen": False,
             "config": {"cameras": [c.to_dict() for c in cams], "threshold": threshold, "dataset": "h36m"}}  # fmt: skip
    rng = np.random.default_rng(0)
    with sh.ShardWriter(path, n, k, attrs, num_joints=17, num_bones=0, with_joint_quats=False) as w:
        packed = [[None if m is None else pack_matte(m, threshold, margin=2) for m in fr] for fr in mattes]
        w.write(packed, joints=rng.normal(0, 300, (n, 17, 3)) + [0, 0, 1000], center=np.tile([0.0, 0.0, 1000.0], (n, 1)),
                frame=np.arange(n), partial=np.zeros(n, bool), joint_visible=np.ones((n, k, 17), bool),
                center_ok=np.ones(n, bool), center_voxels=np.ones(n, np.int32))  # fmt: skip
        w.commit()


def _cameras(k: int) -> list:
    out = []
    for i in range(k):
        a = 2 * math.pi * i / k
        c = np.array([3000 * math.cos(a), 3000 * math.sin(a), 1000.0])
        z = -c / np.linalg.norm(c)
        z[2] = 0.0
        z /= np.linalg.norm(z)
        x = np.cross(z, [0, 0, 1.0])
        y = np.cross(z, x)
        r = np.stack([x, y, z])
        out.append(df.Camera(np.array([[60.0, 0, 32], [0, 60.0, 24], [0, 0, 1]]), r, -r @ c, image_size=(64, 48),
                             name=str(54138969 + i)))  # fmt: skip
    return out


def test_absent_cameras_round_trip_as_masked_zero_channels(tmp_path):
    cams = _cameras(4)
    rng = np.random.default_rng(5)
    frames, present = [], []
    for t in range(5):
        fr = [(rng.random((48, 64)) < 0.3).astype(np.uint8) * 255 for _ in cams]
        mask = rng.random(4) < 0.6
        mask[0] = True
        if t == 1:
            fr[2] = np.zeros((48, 64), np.uint8)  # present but empty: not absent
            mask[2] = True
        frames.append([m if on else None for m, on in zip(fr, mask)])
        present.append(mask)
    _write_shard(tmp_path / "s.h5", cams, frames)
    ds = sh.ShardDataset(tmp_path / "s.h5", float_dtype=np.float64)
    assert ds.dataset == "h36m" and len(ds) == 5 and ds.num_cameras == 4
    np.testing.assert_array_equal(ds.column("camera_present"), np.array(present))
    tds = MatteShardTorchDataset(ds, train=False, resolution=8, voxel_size=250.0)
    for t in range(5):
        s = ds[t]
        np.testing.assert_array_equal(s.camera_mask, present[t])
        item = tds[t]
        np.testing.assert_array_equal(item["camera_mask"].numpy(), present[t])
        assert item["mcv"].shape == (4, 8, 8, 8) and item["bone_dirs"].shape == (0, 3)
        g = tds.grid(t)
        full = [m if m is not None else np.zeros((48, 64), np.uint8) for m in frames[t]]
        np.testing.assert_array_equal(item["mcv"].numpy(), df.multi_channel_volume(full, cams, g))
        for k in np.flatnonzero(~present[t]):
            assert not item["mcv"][k].any() and ds.row(t)["matte_crop"][k].tolist() == [0, 0, 0, 0]
    assert ds.row(1)["camera_present"][2] and ds.packed(1)[2].w == 0  # empty, present


def test_threshold_is_recorded_and_another_is_refused(tmp_path, capture):
    cams = _cameras(2)
    gray = np.tile(np.linspace(0, 255, 64).astype(np.uint8), (48, 1))
    _write_shard(tmp_path / "t.h5", cams, [[gray, gray]], threshold=0.7)
    ds = sh.ShardDataset(tmp_path / "t.h5")
    assert ds.threshold == 0.7 and ds.check_threshold(None) == 0.7 and ds.check_threshold(0.7) == 0.7
    fg = ds[0].mattes[0]
    np.testing.assert_array_equal(fg, gray >= math.ceil(0.7 * 255 - 1e-9))
    g = df.VoxelGrid((0.0, 0.0, 1000.0), 0.4, 8, 250.0)
    with pytest.raises(sh.ThresholdMismatchError, match=r"packed at threshold 0.7.*threshold 0.5"):
        ds.volume(0, g, threshold=0.5)
    with pytest.raises(sh.ThresholdMismatchError) as ei:
        MatteShardTorchDataset(ds, threshold=0.5)
    assert isinstance(ei.value, ValueError) and isinstance(ei.value, df.DeepfuseError)
    _, out = capture
    assert MatteShardTorchDataset(out, threshold=0.5).threshold == 0.5


def test_version_1_shards_are_refused_with_a_clear_error(tmp_path):
    (tmp_path / sh.MANIFEST_NAME).write_text(json.dumps({"format": sh.FORMAT_NAME, "version": 1, "shards": {}}))
    with pytest.raises(FormatError, match="precomputed volumes.*convert the dataset again"):
        sh.ShardDataset(tmp_path)


def test_voxelize_packed_checks_its_arguments():
    cams = _cameras(2)
    p = pack_matte(np.ones((48, 64), bool))
    g = df.VoxelGrid((0.0, 0.0, 1000.0), 0.0, 8, 250.0)
    with pytest.raises(df.ShapeError, match="2 cameras"):
        sh.voxelize_packed([p], cams, g)
    with pytest.raises(df.ShapeError, match=r"packed\[1\]: packed matte of a 32x48 image"):
        sh.voxelize_packed([p, pack_matte(np.ones((48, 32), bool))], cams, g)
    with pytest.raises(df.DTypeError, match=r"packed\[1\].*PackedMatte"):
        sh.voxelize_packed([p, np.ones((48, 64))], cams, g)
    with pytest.raises(df.ArgumentError, match="already thresholded"):
        sh.voxelize_packed([p, p], cams, g, threshold=0.0)


# --- damaged shards: attributes that are no JSON strings, per-frame arrays of the wrong shape -------


def _damaged_copy(capture, tmp_path, mutate) -> tuple[Path, Path]:
    """(copy of the shard folder, its first shard) after ``mutate(h5py.File)`` of that shard."""
    import shutil

    import h5py

    out = tmp_path / "shards"
    shutil.copytree(capture[1], out)
    first = sorted(out.glob("*.h5"))[0]
    with h5py.File(first, "r+") as f:
        mutate(f)
    return out, first


def test_a_numeric_attribute_is_a_format_error_naming_it(capture, tmp_path):
    """verify() raised TypeError ("Object of type int64 is not JSON serializable") hashing an
    attribute stored as a number instead of a JSON string."""
    out, first = _damaged_copy(capture, tmp_path, lambda f: f.attrs.__setitem__("part", 5))
    with pytest.raises(FormatError) as info:
        sh.read_shard_attrs(first)
    assert str(info.value) == f"{first}: attribute 'part': expected a JSON string, got int64 5"
    with pytest.raises(FormatError, match=r"attribute 'part': expected a JSON string"):
        sh.shard_checksum(first)
    ds = sh.ShardDataset(out)
    assert ds.verify() == [first.name]  # the damaged shard is reported, the others check
    with pytest.raises(FormatError, match=r"attribute 'part'"):
        sh.ShardDataset(first)


@pytest.mark.parametrize("name, shape", [("center", "(N, 3)"), ("joints", "(N, J, 3)"), ("bone_quats", "(N, B, 4)")])
def test_a_per_frame_array_of_the_wrong_shape_is_a_format_error(capture, tmp_path, name, shape):
    """A shard ``center`` of shape (N, 2) raised a numpy broadcast ValueError in the torch dataset
    (joints (N, J, 2): a ShapeError about ``points``, joint_quats (N, J, 3) passed)."""

    def drop_last(f):
        a = f[name][()][..., :-1]
        del f[name]
        f.create_dataset(name, data=a)

    out, first = _damaged_copy(capture, tmp_path, drop_last)
    ds = sh.ShardDataset(out)
    with pytest.raises(FormatError) as info:
        ds.row(0)
    got = f"{sh.ShardDataset(capture[1]).shards[0].frames}, " + ", ".join(
        str(d) for d in np.asarray(sh.ShardDataset(capture[1]).row(0)[name]).shape[:-1] + (
            np.asarray(sh.ShardDataset(capture[1]).row(0)[name]).shape[-1] - 1,))  # fmt: skip
    assert str(info.value) == f"{first}: dataset {name!r}: expected shape {shape}, got ({got})"
    with pytest.raises(FormatError, match=rf"dataset '{name}': expected shape"):
        MatteShardTorchDataset(ds, resolution=16, voxel_size=140.0, train=False)[0]


def test_the_checksum_covers_the_attributes(capture, tmp_path):
    """A shard whose metadata was edited after writing (here its ``part`` number, still a valid
    JSON string) no longer matches its stored checksum: verify() reports it, the others check."""

    import h5py

    first = sorted(Path(capture[1]).glob("*.h5"))[0]
    with h5py.File(first, "r") as f:
        part = json.loads(f.attrs["part"])
    out, copy = _damaged_copy(capture, tmp_path, lambda f: f.attrs.__setitem__("part", json.dumps(part + 7)))
    assert sh.read_shard_attrs(copy)["part"] == part + 7  # still a readable shard
    assert sh.ShardDataset(out).verify() == [copy.name]


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_float_columns_come_in_the_dataset_float_dtype(capture, dtype):
    """``column()`` of a float array is in the dataset's ``float_dtype`` like its items; integer
    and bool columns keep their own type."""
    ds = sh.ShardDataset(capture[1], float_dtype=dtype)
    joints = ds.column("joints")
    assert joints.dtype == dtype and joints.shape == (len(ds), ds.row(0)["joints"].shape[0], 3)
    np.testing.assert_array_equal(joints[0], ds.row(0)["joints"].astype(dtype))
    assert ds.column("partial").dtype == bool


def test_negative_rows_report_their_dataset_index(capture):
    """``row(-1)`` is the last frame, as in a list, and says so: its ``index`` is ``len - 1``."""
    ds = sh.ShardDataset(capture[1])
    n = len(ds)
    assert ds.row(-1)["index"] == n - 1 and ds.row(-n)["index"] == 0
    np.testing.assert_array_equal(ds.row(-1)["joints"], ds.row(n - 1)["joints"])


def test_open_shard_files_are_bounded_and_reused(capture):
    """At most ``max_open_files`` HDF5 handles stay open (least recently used closed first), and
    up to that many are kept open between reads."""
    ds = sh.ShardDataset(capture[1], max_open_files=2)
    assert len(ds.shards) >= 3
    starts = np.cumsum([0] + [s.frames for s in ds.shards])
    for s in range(len(ds.shards)):
        ds.row(int(starts[s]))
        assert len(ds._files) == min(s + 1, 2)
    assert list(ds._files) == [len(ds.shards) - 2, len(ds.shards) - 1]
