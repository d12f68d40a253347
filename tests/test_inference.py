"""Tests of inference (python/deepfuse/inference.py) and weights I/O (python/deepfuse/weights.py):
the one samples -> model-input path, loading errors that name the file, import hygiene, and the
docs/model.md snippets."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse import skeleton
from deepfuse.data.torch_data import MemoryShards, ShardTorchDataset, collate
from deepfuse.errors import ArgumentError, FormatError, GridError
from deepfuse.inference import LoadedModel, autocast, model_input, predict_world
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.sample import InputSpec, Sample
from deepfuse.weights import load_weights, read_weights_info, save_weights
from micro import CPU, MICRO, micro_samples
from micro import SPEC as MICRO_SPEC

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(num_cameras=8, input_resolution=16, voxel_size=140.0, heatmap_resolution=8, stem_channels=8, stem_stride=1,
            channels=16, channel_increase=8, depth=1, num_blocks=1)  # fmt: skip
SPEC = InputSpec(resolution=32, voxel_size=70.0, center="gt", bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())


def _python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)


def test_import_hygiene():
    """``import deepfuse`` stays torch-free; evaluation and inference never import training."""
    r = _python("import sys, deepfuse as df; assert 'torch' not in sys.modules; df.load_model; df.Estimator; "
                "assert 'torch' in sys.modules")  # fmt: skip
    assert r.returncode == 0, r.stderr
    r = _python("import deepfuse.evaluation, deepfuse.inference, sys; assert 'deepfuse.train' not in sys.modules")
    assert r.returncode == 0, r.stderr
    r = _python("import deepfuse.data.torch_data, deepfuse.data.shards, sys; "
                "assert not {'deepfuse.train', 'deepfuse.evaluation'} & set(sys.modules)")  # fmt: skip
    assert r.returncode == 0, r.stderr
    with pytest.raises(AttributeError, match="no_such_name"):
        df.no_such_name  # noqa: B018


def _unit(q: np.ndarray) -> np.ndarray:
    """``q`` normalised along the last axis: unit quaternions, as the model input requires."""
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _samples(n: int = 5, seed: int = 0) -> list[Sample]:
    rng = np.random.default_rng(seed)
    out = []
    for t in range(n):
        centre = rng.normal(size=3) * 300 + [0, 0, 900]
        out.append(Sample(1 + t % 2, "walking2", t, mcv=(rng.random((8, 32, 32, 32)) > 0.7).astype(np.uint8),
                          bone_quats=_unit(rng.normal(size=(13, 4))), joints=centre + rng.normal(size=(21, 3)) * 300,
                          center=centre, yaw=[0.0, np.pi / 2, np.pi, -np.pi / 2, 0.0][t % 5], partial=t == 3,
                          seen=True))  # fmt: skip
    return out


def test_collated_batches_and_samples_give_the_same_model_input():
    """The training path (torch dataset -> collate) and the inference path (Samples) agree, and
    both match a hand computation: mean-pooled volume, Rz(yaw)^T (p - c), Rz(yaw)^T R(q) o_b."""
    samples = _samples()
    src = MemoryShards(samples, {"resolution": 32, "voxel_size": 70.0, "grid_centre": "gt"})
    ds = ShardTorchDataset(src, train=False)
    cfg = DeepFuseConfig(**TINY)
    a = model_input(collate([ds[i] for i in range(len(ds))]), SPEC, cfg, "cpu")
    b = model_input(samples, SPEC, cfg, "cpu")
    for x, y in ((a.mcv, b.mcv), (a.bone_dirs, b.bone_dirs), (a.target, b.target)):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-4)
    np.testing.assert_allclose(a.centers, b.centers)
    np.testing.assert_allclose(a.yaws, b.yaws)
    s = samples[1]
    c, sn = np.cos(s.yaw), np.sin(s.yaw)
    r = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])  # Rz(yaw), grid -> world
    np.testing.assert_allclose(b.target[1].numpy(), (s.joints - s.center) @ r, atol=1e-3)
    pooled = s.mcv.reshape(8, 16, 2, 16, 2, 16, 2).mean(axis=(2, 4, 6))
    np.testing.assert_allclose(b.mcv[1].numpy(), pooled, atol=1e-6)
    q = s.bone_quats / np.linalg.norm(s.bone_quats, axis=-1, keepdims=True)
    w, v = q[:, :1], q[:, 1:]
    o = skeleton.IMU_BONE_DIRECTION
    world = o + 2 * w * np.cross(v, o) + 2 * np.cross(v, np.cross(v, o))
    np.testing.assert_allclose(b.bone_dirs[1].numpy(), world @ r, atol=1e-5)
    np.testing.assert_allclose(b.to_world(b.target.double()), np.stack([x.joints for x in samples]), atol=0.05)
    assert [g.yaw for g in b.grids(SPEC)][1] == pytest.approx(np.pi / 2)


def test_model_input_refuses_volumes_on_another_grid():
    cfg = DeepFuseConfig(**TINY)
    s = _samples(1)[0].replace(mcv=np.zeros((8, 16, 16, 16), np.uint8))
    with pytest.raises(GridError, match=r"16\^3.*32\^3"):
        model_input([s], SPEC, cfg, "cpu")
    with pytest.raises(df.ArgumentError, match="center"):
        model_input([_samples(1)[0].replace(center=None)], SPEC, cfg, "cpu")
    with pytest.raises(df.ArgumentError, match="mattes, cameras"):
        model_input([_samples(1)[0].replace(center=[0, 0, 0], mcv=None)], SPEC, cfg, "cpu")


def test_autocast_is_off_on_cpu_and_the_heads_stay_float32():
    net = DeepFuse(DeepFuseConfig(**TINY)).eval()
    ctx = autocast(torch.device("cpu"), torch.bfloat16)
    assert not torch.is_autocast_enabled("cpu")
    with ctx:
        assert not torch.is_autocast_enabled("cpu")
    # under a real bfloat16 autocast (CPU here) the soft-argmax still returns float32 joints
    x = (torch.rand(1, 8, 16, 16, 16) > 0.5).float()
    d = torch.nn.functional.normalize(torch.randn(1, 13, 3), dim=-1)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(x, d)
    assert out["j1"].dtype == torch.float32 and out["j2"].dtype == torch.float32


# ------------------------------------------------------------------------------------------------
# Weights files
# ------------------------------------------------------------------------------------------------


@pytest.fixture
def weights(tmp_path):
    torch.manual_seed(0)
    net = DeepFuse(DeepFuseConfig(**TINY))
    with torch.no_grad():  # non-trivial BN statistics
        for mod in net.modules():
            if isinstance(mod, torch.nn.BatchNorm3d):
                mod.running_mean.uniform_(-1, 1)
    return net, save_weights(net, tmp_path / "w.safetensors", SPEC, extra={"name": "t"})


def test_weights_round_trip_with_the_spec(weights):
    net, path = weights
    model, info = load_weights(path)
    assert info.spec == SPEC and info.extra == {"name": "t"} and info.config == net.config.to_dict()
    assert read_weights_info(path).spec == SPEC and not model.training
    for (k, v), (k2, v2) in zip(net.state_dict().items(), model.state_dict().items()):
        assert k == k2 and torch.equal(v, v2)
    loaded = df.load_model(path, "cpu")
    assert isinstance(loaded, LoadedModel) and loaded.label == "fusion" and loaded.spec == SPEC
    s = _samples(2)
    p = predict_world(loaded, s)
    net.eval()
    with torch.no_grad():
        inp = model_input(s, SPEC, net.config, "cpu")
        j2 = net(inp.mcv, inp.bone_dirs)["j2"]
    np.testing.assert_allclose(p["stage2"], inp.to_world(j2), atol=1e-9)
    with pytest.raises(TypeError, match="InputSpec"):
        save_weights(net, path, {"mcv_resolution": 32})


def test_weights_errors_name_the_file(weights, tmp_path):
    net, path = weights
    with pytest.raises(FileNotFoundError, match="nope.safetensors"):
        df.load_model(tmp_path / "nope.safetensors", "cpu")
    cases = {
        "empty.safetensors": b"",
        "short.safetensors": b"\x01\x02",
        "truncated.safetensors": path.read_bytes()[: len(path.read_bytes()) // 2],
        "junk.pt": b"not a zip",
    }
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
        with pytest.raises(FormatError, match=re.escape(str(tmp_path / name))):
            df.load_model(tmp_path / name, "cpu")
    from safetensors.torch import save_file

    save_file({"x": torch.zeros(2)}, str(tmp_path / "foreign.safetensors"))
    with pytest.raises(FormatError, match="not a deepfuse weights file"):
        df.load_model(tmp_path / "foreign.safetensors", "cpu")
    torch.save({"format": "something else"}, tmp_path / "foreign.pt")
    with pytest.raises(FormatError, match="not a deepfuse training checkpoint"):
        df.load_model(tmp_path / "foreign.pt", "cpu")
    with pytest.raises(FormatError, match="folder"):
        df.load_model(tmp_path, "cpu")


def test_files_from_before_the_input_spec_still_load(tmp_path):
    """The ``deepfuse_input`` dict older files carry becomes an InputSpec."""
    from safetensors.torch import save_file

    net = DeepFuse(DeepFuseConfig(**TINY))
    info = {"mcv_resolution": 32, "mcv_voxel_size": 70.0, "pool_factor": 2, "pooling": "max", "threshold": 0.5,
            "bone_directions": skeleton.IMU_BONE_DIRECTION.tolist(), "train_center_mode": "gt"}  # fmt: skip
    meta = {"format": "deepfuse-weights-1", "deepfuse_config": json.dumps(net.config.to_dict()),
            "deepfuse_input": json.dumps(info), "deepfuse_extra": "{}"}  # fmt: skip
    save_file(
        {k: v.contiguous() for k, v in net.state_dict().items()}, str(tmp_path / "old.safetensors"), metadata=meta
    )
    spec = df.load_model(tmp_path / "old.safetensors", "cpu").spec
    assert (spec.resolution, spec.voxel_size, spec.pooling, spec.center) == (32, 70.0, "max", "gt")
    assert spec.num_cameras == 8 and spec.num_joints == 21 and spec.joint_set == "tc21"


def test_docs_snippets_run_as_written(tmp_path, monkeypatch):
    """Every python block of docs/model.md runs, in order, in a fresh folder."""
    doc = ROOT / "docs" / "model.md"
    blocks = re.findall(r"```python\n(.*?)```", doc.read_text(), re.S)
    assert len(blocks) >= 2
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    for code in blocks:
        exec(compile(textwrap.dedent(code), str(doc), "exec"), scope)  # blocks inside list items are indented
    assert (tmp_path / "eval" / "metrics.json").is_file()


def _estimator(path, **kw):
    from reference import random_camera

    rng = np.random.default_rng(0)
    cams = [random_camera(rng, size=(40, 30), name=f"cam{k}") for k in range(8)]
    frames = [(rng.random((8, 30, 40)) > 0.5).astype(np.uint8) for _ in range(3)]
    q = rng.normal(size=(3, 13, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)  # unit quaternions (the design's rule)
    centers = rng.normal(size=(3, 3)) * 100 + [0, 0, 1000]
    return df.Estimator(path, cams, device="cpu", **kw), frames, q, centers


def test_estimator_checks_frame_counts_and_returns_empty_batches(weights):
    """Mattes, bone_quats and centers of different frame counts are refused naming the argument
    (they used to raise IndexError or be cut silently); no frame gives empty arrays (hull mode
    used to fail in np.stack)."""
    _, path = weights
    for center in ("hull", "previous"):
        est, frames, q, centers = _estimator(path, center=center)
        for out in (est.predict_batch([], None), est.predict_batch([], np.zeros((0, 13, 4)))):
            assert {k: v.shape for k, v in out.items()} == {
                "stage1": (0, 21, 3), "stage2": (0, 21, 3), "centers": (0, 3), "confidence": (0, 21)}  # fmt: skip
        with pytest.raises(
            df.ShapeError, match=r"bone_quats: expected shape \(3, 13, 4\) \(13 IMU bones for 3 frames\)"
        ):
            est.predict_batch(frames, q[:2], centers)
        with pytest.raises(df.ShapeError, match=r"bone_quats: expected shape \(2, 13, 4\)"):
            est.predict_batch(frames[:2], q, centers[:2])
        with pytest.raises(df.ShapeError, match=r"centers: expected shape \(3, 3\) for 3 frames"):
            est.predict_batch(frames, q, centers[:2])
        with pytest.raises(df.ArgumentError, match="bone_quats: the fusion model needs"):
            est.predict_batch(frames, None, centers)
        with pytest.raises(
            df.ShapeError, match=r"bone_quats: expected shape \(13, 4\) \(13 IMU bones\), got \(12, 4\)"
        ):
            est(frames[0], q[0][:12])


def test_estimator_quaternions_are_normalised_and_bad_ones_named(weights):
    _, path = weights
    est, frames, q, centers = _estimator(path, center="hull")
    a = est.predict_batch(frames, q, centers)
    b = est.predict_batch(frames, q * 1.0009, centers)  # within 1e-3 of unit norm: normalised
    np.testing.assert_allclose(a["stage2"], b["stage2"], atol=1e-4)
    with pytest.raises(df.QuaternionError, match=r"^bone_quats\[0, 0\]: quaternion .* has norm 5, expected a unit"):
        est.predict_batch(frames, q * 5.0, centers)  # further off: refused, not normalised
    bad = q.copy()
    bad[2, 4] = 0.0
    with pytest.raises(df.QuaternionError, match=r"bone_quats\[2, 4\]: zero quaternion .*IMU bone 4, frame 2"):
        est.predict_batch(frames, bad, centers)
    bad[2, 4] = [np.nan, 0, 0, 1]
    with pytest.raises(df.QuaternionError, match=r"non-finite .*IMU bone 4, frame 2"):
        est.predict_batch(frames, bad, centers)


def test_estimator_options_are_checked_at_construction(weights):
    _, path = weights
    est, *_ = _estimator(path, center="tracked")  # the CLI's name for tracking
    assert est.center == "previous"
    for bad in (0, -1, 1.5):
        with pytest.raises(df.ArgumentError, match="num_threads"):
            _estimator(path, num_threads=bad)
    loaded = df.load_model(path, "cpu")
    for dev in ("meta", "mps"):
        with pytest.raises(df.ArgumentError, match=rf"device: expected cpu, cuda or cuda:N, got '{dev}'"):
            df.Estimator(loaded, est.cameras, device=dev)
    assert loaded.device.type == "cpu"  # not moved by the refused call


def test_save_weights_refuses_a_spec_load_would_refuse(weights, tmp_path):
    net, _ = weights
    for spec, needle in (
        (InputSpec(resolution=32, voxel_size=70.0, num_cameras=4), "4 input channels, the model takes 8 cameras"),
        (InputSpec(resolution=32, voxel_size=70.0, num_joints=17), "17 joints, the model has 21"),
        (InputSpec(resolution=24, voxel_size=70.0), "cannot be pooled"),
    ):
        with pytest.raises(df.ArgumentError, match=needle):
            save_weights(net, tmp_path / "bad.safetensors", spec)
    assert not (tmp_path / "bad.safetensors").exists()


def test_a_non_finite_prediction_names_the_network_not_an_argument():
    """Diverged or damaged weights: the error names the network's output and the first bad frame
    and joint (it said ``local: holds a non-finite value``, an internal parameter); finite
    predictions map to the world as local_to_world does."""
    from deepfuse.errors import NonFiniteError
    from deepfuse.geometry import local_to_world
    from deepfuse.inference import ModelInput

    inp = ModelInput(mcv=torch.zeros(2, 1, 2, 2, 2), bone_dirs=None, target=None,
                     centers=np.array([[10.0, 20.0, 30.0], [0.0, 0.0, 900.0]]), yaws=np.array([0.3, -1.2]))  # fmt: skip
    out = torch.arange(2 * 21 * 3, dtype=torch.float32).reshape(2, 21, 3)
    np.testing.assert_array_equal(inp.to_world(out), local_to_world(out.double().numpy(), inp.centers, inp.yaws))
    out[1, 3, 1] = float("nan")
    out[1, 7, 0] = float("inf")
    with pytest.raises(
        NonFiniteError, match=r"^the network predicted NaN or infinity \(frame 1 of the batch, joint 3\)"
    ):
        inp.to_world(out)


@pytest.mark.parametrize("bad", [None, "abcdefgh", b"12345678"])
def test_estimator_names_a_frame_of_mattes_that_is_none_or_text(weights, bad):
    """A string used to be read as one matte per character (then a camera-count mismatch), None
    as a sample without mattes; both now name the argument (and the frame in a batch)."""
    _, path = weights
    est, frames, q, centers = _estimator(path, center="hull")
    with pytest.raises(df.DTypeError, match=r"^mattes: expected the 8 mattes of one frame .* got (NoneType|str|bytes)"):
        est(bad, q[0])
    with pytest.raises(df.DTypeError, match=r"^mattes\[1\]: expected the 8 mattes of one frame"):
        est.predict_batch([frames[0], bad, frames[2]], q, centers)
    assert est(frames[0], q[0])["stage2"].shape == (21, 3)  # the estimator is still usable


# --- model_input from micro samples ---------------------------------------------------------------


def test_model_input_names_a_sample_without_a_centre():
    s = micro_samples(2)
    s[1] = s[1].replace(center=None)
    with pytest.raises(ArgumentError, match=r"model_input: sample S1/walking2#1 has no grid center"):
        model_input(s, MICRO_SPEC, DeepFuseConfig(**MICRO), CPU)


def test_model_input_needs_bone_quats_on_every_sample_of_a_fusion_model_only():
    s = micro_samples(2)
    s[0] = s[0].replace(bone_quats=None)
    with pytest.raises(ArgumentError, match="the fusion model needs bone_quats on every sample"):
        model_input(s, MICRO_SPEC, DeepFuseConfig(**MICRO), CPU)
    inp = model_input(s, MICRO_SPEC, DeepFuseConfig(**MICRO, vision_only=True), CPU)
    assert inp.bone_dirs is None


def test_model_input_stacks_device_volumes_and_targets_only_with_every_sample_s_joints():
    s = micro_samples(3)
    vols = [torch.from_numpy(x.mcv.copy()) for x in s]
    t = [x.replace(mcv=v) for x, v in zip(s, vols)]
    inp = model_input(t, MICRO_SPEC, DeepFuseConfig(**MICRO), CPU)
    torch.testing.assert_close(inp.mcv, torch.stack(vols).float(), rtol=0, atol=0)
    # yaw 0: grid-local = world - centre, in float32
    want = np.stack([x.joints - x.center for x in s]).astype(np.float32)
    np.testing.assert_allclose(inp.target.numpy(), want, rtol=0, atol=1e-3)
    part = [s[0], s[1].replace(joints=None), s[2]]
    assert model_input(part, MICRO_SPEC, DeepFuseConfig(**MICRO), CPU).target is None
