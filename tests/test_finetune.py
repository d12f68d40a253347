"""Fine-tuning (``train.init_weights`` / ``deepfuse train --init``, python/deepfuse/train.py): a run
that starts from trained weights with a fresh optimiser. Tiny networks and data (those of
tests/test_train.py), CPU."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest
import torch

import test_train_resume_and_failures
from deepfuse import train as T
from deepfuse.errors import FormatError
from deepfuse.train import CheckpointNotFoundError, ConfigError, load_weights, train
from test_train import _cli, micro_config

#: the fixture (train: 16 augmented samples = 4 steps/epoch at batch 4, val: 8 samples)
data = test_train_resume_and_failures.data


@pytest.fixture(scope="module")
def source(data, tmp_path_factory):
    """A 4-step run (seed 5) with its final validation: the weights fine-tuning starts from."""
    out = tmp_path_factory.mktemp("source") / "run"
    summary = train(micro_config(max_steps=4), out_dir=out, datasets=data, resume=False)
    return out, summary


def _params(path: Path) -> dict[str, torch.Tensor]:
    return load_weights(path)[0].state_dict()


def test_a_fine_tuning_run_starts_from_the_weights_with_a_fresh_optimiser(data, source, tmp_path):
    """The first validation of the fine-tuning run (before any step) is the source run's final
    one, value for value; a run of the same config without init_weights starts elsewhere; the
    step count and the learning-rate schedule start at 0."""
    src, src_summary = source
    lines: list[str] = []
    cfg = micro_config(max_steps=2, validate_at_start=True, init_weights=str(src / "model.safetensors"))
    cfg["seed"] = 11  # another seed: without the init the weights would differ from the source's
    summary = train(cfg, out_dir=tmp_path / "ft", datasets=data, resume=False, log=lines.append)
    assert summary["val_initial"] == src_summary["val"]
    assert summary["global_step"] == 2
    assert any(f"initialised the model from {src / 'model.safetensors'}" in x and "global step 4" in x for x in lines)
    scratch = train(micro_config(max_steps=2, validate_at_start=True) | {"seed": 11}, out_dir=tmp_path / "scratch",
                    datasets=data, resume=False)  # fmt: skip
    assert scratch["val_initial"]["mpjpe_stage2"] != src_summary["val"]["mpjpe_stage2"]
    ck = T.load_checkpoint(tmp_path / "ft" / "checkpoints" / "step_00000002.pt")
    assert ck["scheduler"]["last_epoch"] == 0 and ck["optimizer"]["param_groups"][0]["lr"] == pytest.approx(2e-3)
    # the source's weights are where fine-tuning started: two steps moved them, not a reinitialisation
    a, ft, sc = (_params(p / "model.safetensors") for p in (src, tmp_path / "ft", tmp_path / "scratch"))

    def dist(x: dict, y: dict) -> float:
        return sum(float((x[k] - y[k]).double().norm() ** 2) for k in x if x[k].is_floating_point()) ** 0.5

    assert 0 < dist(a, ft) < 0.5 * dist(a, sc)


def test_a_training_checkpoint_initialises_as_its_weights_do(data, source, tmp_path):
    src, src_summary = source
    ckpt = T.find_latest_checkpoint(src)
    assert ckpt is not None and ckpt.name == "step_00000004.pt"
    cfg = micro_config(max_steps=1, validate_at_start=True, init_weights=str(ckpt))
    assert train(cfg, out_dir=tmp_path / "ft", datasets=data, resume=False)["val_initial"] == src_summary["val"]


def test_another_architecture_is_refused_naming_each_key(data, source, tmp_path):
    src, _ = source
    cfg = micro_config(max_steps=1, init_weights=str(src / "model.safetensors"))
    cfg["model"] = {**cfg["model"], "channels": 12, "stem_channels": 6}
    with pytest.raises(
        ConfigError, match=r"model\.stem_channels: 4 in the weights, 6 now; model\.channels: 8 in the weights, 12 now"
    ):
        train(cfg, out_dir=tmp_path / "ft", datasets=data, resume=False)
    assert not (tmp_path / "ft" / "checkpoints").exists() or not any((tmp_path / "ft" / "checkpoints").iterdir())


def test_settings_that_shape_no_parameter_may_change(data, source, tmp_path):
    src, _ = source
    cfg = micro_config(max_steps=1, init_weights=str(src / "model.safetensors"))
    cfg["model"] = {**cfg["model"], "random_shut_p": 0.0, "loss_scale": 1e-5}
    assert train(cfg, out_dir=tmp_path / "ft", datasets=data, resume=False)["global_step"] == 1


def test_missing_and_bad_weights_files_are_named(data, tmp_path):
    missing = tmp_path / "nope.safetensors"
    with pytest.raises(
        CheckpointNotFoundError, match=rf"^train\.init_weights: {re.escape(str(missing))}: no such weights file$"
    ):  # named once (it read "train.init_weights: weights: ...")
        train(micro_config(init_weights=str(missing)), out_dir=tmp_path / "a", datasets=data, resume=False)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a safetensors file")
    with pytest.raises(FormatError, match="junk.safetensors"):
        train(micro_config(init_weights=str(junk)), out_dir=tmp_path / "b", datasets=data, resume=False)


def test_a_resume_continues_the_fine_tuning_run_and_refuses_another_init(data, source, tmp_path, monkeypatch):
    """A fine-tuning run resumes from its own checkpoint (the init is not applied again: the
    resumed run equals the uninterrupted one); the same weights under another spelling of the
    path resume, other weights are refused as any changed key is."""
    src, _ = source
    init = str(src / "model.safetensors")
    whole = train(micro_config(max_steps=4, init_weights=init), out_dir=tmp_path / "whole", datasets=data, resume=False)
    train(micro_config(max_steps=2, init_weights=init), out_dir=tmp_path / "part", datasets=data, resume=False)
    monkeypatch.chdir(src.parent)
    again = micro_config(max_steps=4, init_weights=f"./{src.name}/model.safetensors")
    resumed = train(again, out_dir=tmp_path / "part", datasets=data, resume=True)
    assert resumed["global_step"] == whole["global_step"] == 4
    a, b = _params(tmp_path / "whole" / "model.safetensors"), _params(tmp_path / "part" / "model.safetensors")
    assert all(torch.equal(a[k], b[k]) for k in a)
    other = micro_config(max_steps=6, init_weights=str(src / "best.safetensors"))
    with pytest.raises(ConfigError, match=r"train\.init_weights: .*model\.safetensors.* in the checkpoint"):
        train(other, out_dir=tmp_path / "part", datasets=data, resume=True)
    assert T.config_key(again) == T.config_key(micro_config(max_steps=4, init_weights=init))
    assert T.config_key(other) != T.config_key(again)


def test_cli_init_is_the_config_key_and_a_missing_file_exits_1(source, tmp_path, capsys):
    src, _ = source
    rc, out, _ = _cli(capsys, "demo_small_fusion", "--init", str(src / "model.safetensors"), "--print-config")
    assert rc == 0 and json.loads(out)["train"]["init_weights"] == str(src / "model.safetensors")
    # refused before any data is read (data.train names no folder here)
    rc, _, err = _cli(capsys, "demo_small_fusion", "--init", str(tmp_path / "none.safetensors"), "--out",
                      str(tmp_path / "r"), "--train-data", str(tmp_path / "no_data"))  # fmt: skip
    assert rc == 1 and err.count("\n") == 1 and "none.safetensors: no such weights file" in err
    assert not (tmp_path / "r").exists()


def test_configs_without_init_weights_keep_their_config_key():
    """The demo and the reproduction name (and clear) run folders by config_key: adding the
    option must not change the key of a config that does not use it. The values below are the
    keys of these presets before train.init_weights existed (commit a3e7556), with absolute data
    paths (relative ones are resolved against the working folder)."""
    data = ["data.train=/nonexistent/shards", "data.val=/nonexistent/val"]
    assert T.config_key("demo_small_vision", data) == "3c090a6e467e62b8"
    assert T.config_key("paper_totalcapture", data) == "005a4f3a4097ab83"
    assert T.config_key("paper_totalcapture", [*data, "train.init_weights=/w.safetensors"]) != "005a4f3a4097ab83"


def test_fresh_with_a_checkpoint_of_the_same_folder_as_init(data, tmp_path):
    """``--fresh --init OUT/checkpoints/step_N.pt``: the weights are read before --fresh removes
    the folder's checkpoints (it used to delete the file and then fail)."""
    out = tmp_path / "run"
    first = train(micro_config(max_steps=4), out_dir=out, datasets=data, resume=False)
    ckpt = out / "checkpoints" / "step_00000004.pt"
    assert ckpt.is_file()
    cfg = micro_config(max_steps=1, validate_at_start=True, init_weights=str(ckpt))
    again = train(cfg, out_dir=out, datasets=data, resume=False)
    assert again["val_initial"] == first["val"] and again["global_step"] == 1
    assert [p.name for p in T.list_checkpoints(out)] == ["step_00000001.pt"]


def test_a_fine_tuning_run_resumes_after_its_init_file_moved(data, source, tmp_path):
    src, _ = source
    init = tmp_path / "init.safetensors"
    init.write_bytes((src / "model.safetensors").read_bytes())
    train(micro_config(max_steps=2, init_weights=str(init)), out_dir=tmp_path / "ft", datasets=data, resume=False)
    init.rename(tmp_path / "moved.safetensors")
    resumed = train(micro_config(max_steps=3, init_weights=str(init)), out_dir=tmp_path / "ft", datasets=data)
    assert resumed["global_step"] == 3
    # a fresh start needs the file, and says so before reading any data
    with pytest.raises(CheckpointNotFoundError, match="init.safetensors: no such weights file"):
        train(micro_config(max_steps=3, init_weights=str(init)), out_dir=tmp_path / "ft", datasets=data, resume=False)


def test_soft_bones_and_the_head_between_soft_and_hard_may_change(data, source, tmp_path):
    src, _ = source
    cfg = micro_config(max_steps=1, init_weights=str(src / "model.safetensors"))
    cfg["model"] = {**cfg["model"], "soft_bones": True, "head": "hard"}
    assert train(cfg, out_dir=tmp_path / "ft", datasets=data, resume=False)["global_step"] == 1
