"""Weights files: a pvh spec, legacy pooling, a spec that disagrees with its config, custom bone
tables, optional run information, a folder named as weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.sample import InputSpec
from deepfuse.weights import load_weights, save_weights
from test_pvh_input import TINY


def test_a_pvh_model_saves_and_loads_with_its_many_camera_spec(tmp_path):
    """A probabilistic-visual-hull model has one input channel whatever the camera count: its
    weights save and load with a 4-camera ``volume="pvh"`` spec (channels checked as
    spec.input_channels = 1), while a 4-camera MCV spec for the same 1-channel network is refused
    naming the input channels."""
    torch.manual_seed(0)
    net = DeepFuse(DeepFuseConfig(**TINY))  # num_cameras=1: one input channel
    spec = InputSpec(resolution=32, voxel_size=50.0, num_cameras=4, volume="pvh", center="gt")
    path = save_weights(net, tmp_path / "pvh.safetensors", spec)
    model, info = load_weights(path)
    assert info.spec == spec and info.spec.input_channels == 1
    for k, v in net.state_dict().items():
        np.testing.assert_array_equal(model.state_dict()[k].numpy(), v.numpy())
    with pytest.raises(df.ArgumentError, match="4 input channels, the model takes 1"):
        save_weights(net, tmp_path / "mcv.safetensors", InputSpec(resolution=32, voxel_size=50.0, num_cameras=4))


def test_legacy_files_pool_by_the_mean_unless_they_say_otherwise():
    """A file from before the input spec that names no pooling was trained on mean-pooled
    volumes (the only pooling then): spec_from_legacy gives "mean", and keeps a named one."""
    from deepfuse.weights import spec_from_legacy

    cfg = {"input_resolution": 16, "voxel_size": 140.0, "num_cameras": 8, "num_joints": 21}
    assert spec_from_legacy({}, cfg).pooling == "mean"
    assert spec_from_legacy({"pooling": "max"}, cfg).pooling == "max"


def test_load_weights_refuses_a_stored_spec_that_disagrees_with_the_config(tmp_path):
    """load_weights checks the stored input description against the model config it builds: a
    file whose spec says 17 joints for a 21-joint network is a FormatError naming the file (even
    though the tensors themselves fit the config)."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    torch.manual_seed(0)
    net = DeepFuse(DeepFuseConfig(**TINY))
    good = save_weights(net, tmp_path / "good.safetensors", InputSpec(resolution=16, voxel_size=100.0, num_cameras=1))
    with safe_open(str(good), framework="pt") as f:
        md = dict(f.metadata())
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    md["deepfuse_input_spec"] = InputSpec(resolution=16, voxel_size=100.0, num_cameras=1, num_joints=17,
                                          joint_set="h36m17").to_json()  # fmt: skip
    bad = tmp_path / "bad.safetensors"
    save_file(tensors, str(bad), metadata=md)
    with pytest.raises(df.FormatError, match="input description disagrees with the model config") as e:
        load_weights(bad)
    assert "bad.safetensors" in str(e.value)
    load_weights(good)  # the untouched file loads


def test_bone_table_or_default_keeps_the_specs_own_table():
    """bone_table_or_default returns the spec's own bone table when it carries one (a custom
    table is what the model was trained with), and the TotalCapture default only without one."""
    from deepfuse.skeleton import IMU_BONE_DIRECTION
    from deepfuse.weights import bone_table_or_default

    table = [[0.0, 0.0, 1.0]] * 12 + [[1.0, 0.0, 0.0]]
    got = bone_table_or_default(InputSpec(bone_directions=table))
    np.testing.assert_array_equal(got, np.array(table))
    assert not np.array_equal(got, IMU_BONE_DIRECTION)
    np.testing.assert_array_equal(bone_table_or_default(InputSpec()), np.asarray(IMU_BONE_DIRECTION, float))


def test_a_file_without_run_information_loads_with_empty_extra(tmp_path):
    """``deepfuse_extra`` is optional metadata: a weights file without it (older writers, other
    tools) loads, with ``extra == {}``."""
    from safetensors import safe_open
    from safetensors.torch import save_file

    from deepfuse.weights import read_weights_info

    torch.manual_seed(0)
    net = DeepFuse(DeepFuseConfig(**TINY))
    good = save_weights(net, tmp_path / "good.safetensors", InputSpec(resolution=16, voxel_size=100.0, num_cameras=1),
                        extra={"name": "run"})  # fmt: skip
    assert read_weights_info(good).extra == {"name": "run"}
    with safe_open(str(good), framework="pt") as f:
        md = {k: v for k, v in f.metadata().items() if k != "deepfuse_extra"}
        tensors = {k: f.get_tensor(k) for k in f.keys()}
    bare = tmp_path / "bare.safetensors"
    save_file(tensors, str(bare), metadata=md)
    assert read_weights_info(bare).extra == {}
    assert load_weights(bare)[1].extra == {}


def test_a_folder_given_as_weights_is_named_as_a_folder(tmp_path):
    """A folder where a weights file is expected is a FormatError that says it is a folder
    (naming the path), for .safetensors and .pt names alike, before anything tries to read it."""
    from deepfuse.weights import existing_weights_file, read_weights_info

    for name in ("w.safetensors", "w.pt"):
        d = tmp_path / name
        d.mkdir()
        with pytest.raises(df.FormatError, match="got a folder") as e:
            existing_weights_file(d)
        assert name in str(e.value)
        with pytest.raises(df.FormatError, match="got a folder"):
            read_weights_info(d)
