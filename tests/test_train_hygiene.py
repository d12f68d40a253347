"""Tests of the trainer's housekeeping (python/deepfuse/train.py, python/deepfuse/weights.py): the
one check of a weights or checkpoint path, ``checkpoints/best_before_stop.safetensors`` after a
stop at ``train.max_steps``, and what the processes of a DDP run other than the main one print.
Tiny networks and data (those of tests/test_train.py), CPU; the DDP test runs two processes under
``torchrun`` (gloo), as tests/test_distributed.py does."""

from __future__ import annotations

import ast
import json
import re
import shutil
from pathlib import Path

import pytest
import torch

from deepfuse import train as T
from deepfuse import weights
from deepfuse.data.torch_data import MemoryShards, ShardTorchDataset
from deepfuse.errors import FormatError
from deepfuse.train import find_latest_checkpoint, train
from deepfuse.weights import existing_weights_file, read_weights_info
from test_distributed import _config, _torchrun, train_shards  # noqa: F401 (train_shards: a fixture)
from test_train import micro_config, tiny_capture


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """(train: 16 augmented samples = 4 steps/epoch at batch 4, val: 8 samples)."""
    _, tr, va = tiny_capture(str(tmp_path_factory.getbasetemp() / "tiny_capture"))
    train_ds = ShardTorchDataset(MemoryShards(tr.items[:16], tr.meta), random_shut_p=0.5, max_shift=2, seed=2)
    return train_ds, ShardTorchDataset(MemoryShards(va.items[:8], va.meta), train=False)


def _val_config(**train_kw) -> dict:
    """2 epochs of 4 steps, validated at each epoch end (steps 4 and 8), no confidence calibration."""
    kw = {"epochs": 2, "max_steps": None, "checkpoint_every": 2, "calibrate_confidence": False}
    return micro_config(**{**kw, **train_kw})


# ------------------------------------------------------------------------------------------------
# 1. one check of a weights path, shared by weights.py and train.py
# ------------------------------------------------------------------------------------------------


def test_existing_weights_file_names_a_missing_path_or_a_folder(tmp_path):
    f = tmp_path / "w.safetensors"
    f.write_bytes(b"not read")
    assert existing_weights_file(str(f)) == f  # a Path; the content is not looked at
    gone = tmp_path / "none.pt"
    with pytest.raises(FileNotFoundError, match=f"^weights: {re.escape(str(gone))}: no such weights file$"):
        existing_weights_file(gone)
    with pytest.raises(FormatError, match="got a folder") as exc:
        existing_weights_file(tmp_path)
    assert str(tmp_path) in str(exc.value)
    assert "existing_weights_file" in weights.__all__


def test_train_imports_no_private_name_of_the_weights_module():
    tree = ast.parse(Path(T.__file__).read_text(encoding="utf-8"))
    private = [a.name for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.level == 1
               and n.module == "weights" for a in n.names if a.name.startswith("_")]  # fmt: skip
    assert private == []


def test_an_init_checkpoint_that_is_a_folder_is_refused_before_the_data_are_read(tmp_path):
    (tmp_path / "init.pt").mkdir()
    cfg = micro_config(init_weights=str(tmp_path / "init.pt"))  # no data.train: reading data would fail otherwise
    with pytest.raises(FormatError, match=r"init\.pt.*got a folder|got a folder.*init\.pt"):
        train(cfg, out_dir=tmp_path / "run", resume=False)


# ------------------------------------------------------------------------------------------------
# 2. checkpoints/best_before_stop.safetensors
# ------------------------------------------------------------------------------------------------


@pytest.fixture()
def improving(monkeypatch):
    """Every validation pass runs, but reports a stage-2 MPJPE of 1000 - global step mm, so each one
    chooses new best weights (a stop's final validation included)."""
    real = T._validate

    def validate(run):
        v = {**real(run), "mpjpe_stage2": 1000.0 - run.state.global_step}
        run.last_val = v
        return v

    monkeypatch.setattr(T, "_validate", validate)


def test_a_stop_names_best_before_stop_and_resuming_to_the_end_removes_it(data, tmp_path, improving):
    out, lines = tmp_path / "run", []
    prev = out / "checkpoints" / "best_before_stop.safetensors"
    s = train(_val_config(max_steps=6), out_dir=out, datasets=data, resume=False, log=lines.append)
    # the final validation (step 6) chose new best weights: best.safetensors holds them, the
    # step-4 ones they replaced wait in the checkpoints folder for a resume
    assert s["stopped_at_max_steps"] and s["global_step"] == 6
    assert s["best_weights"] == str(out / "best.safetensors")
    assert read_weights_info(out / "best.safetensors").extra["global_step"] == 6
    assert read_weights_info(prev).extra["global_step"] == 4
    assert s["best_before_stop"] == str(prev)
    assert json.loads((out / "summary.json").read_text())["best_before_stop"] == str(prev)
    (said,) = [x for x in lines if str(prev) in x]
    assert "step 6" in said and "resume" in said
    # the resume puts them back (the uninterrupted run never validated at step 6), the run then
    # goes on to its end: nothing is left
    s = train(_val_config(), out_dir=out, datasets=data, resume="auto", log=lines.append)
    assert s["global_step"] == 8 and not s["stopped_at_max_steps"]
    assert any("back to the best weights of step 4" in x for x in lines)
    assert not prev.exists() and s["best_before_stop"] is None
    assert read_weights_info(out / "best.safetensors").extra["global_step"] == 8


def test_a_run_that_finishes_removes_a_leftover_best_before_stop(data, tmp_path):
    out = tmp_path / "run"
    prev = out / "checkpoints" / "best_before_stop.safetensors"
    first = train(_val_config(max_steps=4), out_dir=out, datasets=data, resume=False)
    # a stop at an epoch end: its validation is the epoch's, written before the checkpoint
    assert first["stopped_at_max_steps"] and first["best_before_stop"] is None and not prev.exists()
    shutil.copyfile(out / "model.safetensors", prev)  # left over: the step-4 checkpoint does not need it
    s = train(_val_config(), out_dir=out, datasets=data, resume="auto")
    assert s["global_step"] == 8 and s["best_before_stop"] is None
    assert not prev.exists()


# ------------------------------------------------------------------------------------------------
# 3. the other processes of a DDP run
# ------------------------------------------------------------------------------------------------


def test_other_processes_print_their_warnings_and_errors_only(capsys):
    other, main = T._default_log(1), T._default_log(0)
    other("epoch 1/3: train loss 0.5; val MPJPE stage 1 90.0 mm")
    other("warning: skipping a damaged checkpoint: x.pt")
    other("error: y")
    main("epoch 1/3: train loss 0.5")
    main("warning: z")
    assert capsys.readouterr().err.splitlines() == [
        "[rank 1] warning: skipping a damaged checkpoint: x.pt",
        "[rank 1] error: y",
        "epoch 1/3: train loss 0.5",
        "warning: z",
    ]


@pytest.mark.skipif(not (torch.distributed.is_available() and torch.distributed.is_gloo_available()),
                    reason="needs torch.distributed with the gloo backend")  # fmt: skip
def test_a_warning_of_the_second_process_is_printed_with_its_rank(train_shards, tmp_path):  # noqa: F811
    cfg = _config(tmp_path, train_shards, checkpoint_every=1, max_steps=1)
    out = tmp_path / "run"
    threads = torch.get_num_threads()
    try:  # the step-1 checkpoint, from one process here
        train(cfg, out_dir=out, resume=False, progress=False, log=lambda s: None)
    finally:
        torch.set_num_threads(threads)
    assert find_latest_checkpoint(out).name == "step_00000001.pt"
    (out / "checkpoints" / "step_00000002.pt").write_bytes(b"\0" * 64)  # a newer, damaged one
    p = _torchrun(cfg, out, 2, "--set", "train.max_steps=2")
    assert p.returncode == 0, p.stderr[-3000:]
    err = p.stderr
    # each process skips the damaged checkpoint and says so; the second one with its rank
    assert re.search(r"^\[rank 1\] warning: skipping a damaged checkpoint: .*step_00000002\.pt", err, re.M), err
    assert re.search(r"^warning: skipping a damaged checkpoint: .*step_00000002\.pt", err, re.M), err
    # the progress of the run: once, from the main process
    assert err.count("resumed from") == 1 and "[rank 1] resumed" not in err, err
    assert json.loads((out / "summary.json").read_text())["global_step"] == 2
