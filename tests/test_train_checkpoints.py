"""The trainer's checkpoints and run-folder housekeeping (python/deepfuse/train.py): which
``checkpoints/step_*.pt`` a run writes (``train.checkpoint_every``, epoch ends, the stop) and keeps
(``train.keep_checkpoints``), the ``epoch`` of the step and final-validation records, what a fresh
start removes from an earlier run's folder, the metrics log's truncation on resume and the JSON
clean-up of non-finite values. Tiny networks and data (those of tests/test_train.py), CPU."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from types import SimpleNamespace

import pytest

from deepfuse import train as T
from deepfuse.data.torch_data import MemoryShards, ShardTorchDataset
from deepfuse.train import list_checkpoints, load_checkpoint, train
from test_train import micro_config, tiny_capture


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """(train: 16 augmented samples = 4 steps/epoch at batch 4, val: 8 samples)."""
    _, tr, va = tiny_capture(str(tmp_path_factory.getbasetemp() / "tiny_capture"))
    train_ds = ShardTorchDataset(MemoryShards(tr.items[:16], tr.meta), random_shut_p=0.5, max_shift=2, seed=2)
    return train_ds, ShardTorchDataset(MemoryShards(va.items[:8], va.meta), train=False)


def _records(run: Path) -> list[dict]:
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]


def _steps(run: Path) -> list[int]:
    return [int(p.stem.split("_")[1]) for p in list_checkpoints(run)]


def test_checkpoints_are_written_every_n_steps_at_epoch_ends_and_the_stop_and_the_newest_kept(data, tmp_path):
    """7 steps of 4 an epoch with train.checkpoint_every=3: checkpoints at steps 3 and 6
    (g % 3 == 0), step 4 (the end of epoch 1) and step 7 (the stop at train.max_steps), none at
    1, 2 or 5; train.keep_checkpoints=3 keeps exactly the 3 newest (steps 7, 6, 4). The step
    records' ``epoch`` is the 0-based epoch of the step: 0 for steps 1-4, 1 for steps 5-7
    (docs/model.md)."""
    out = tmp_path / "r"
    cfg = micro_config(max_steps=7, checkpoint_every=3, keep_checkpoints=3)
    train(cfg, out_dir=out, datasets=(data[0], None), resume=False)
    assert _steps(out) == [7, 6, 4]
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [f"step_{s:08d}.pt" for s in (4, 6, 7)]
    assert [(r["step"], r["epoch"]) for r in _records(out) if "loss" in r] == [(s, (s - 1) // 4) for s in range(1, 8)]


def test_a_fresh_start_removes_the_checkpoints_metrics_and_best_before_stop_of_an_earlier_run(data, tmp_path):
    """resume=False (``--fresh``) in the folder of an earlier run stopped at step 3: its
    checkpoints (steps 3 and 2), its metrics records, its ``best.safetensors`` and a
    ``best_before_stop.safetensors`` go, so
    the new 2-step run's folder holds only its own checkpoints (steps 2 and 1) and its own two step
    records, and an auto-resume finds its step-2 checkpoint, not the old step-3 one."""
    out = tmp_path / "r"
    train(micro_config(max_steps=3, checkpoint_every=1), out_dir=out, datasets=(data[0], None), resume=False)
    assert _steps(out) == [3, 2]
    prev = out / "checkpoints" / "best_before_stop.safetensors"
    shutil.copyfile(out / "model.safetensors", prev)  # as a stop whose final validation chose new best weights
    shutil.copyfile(out / "model.safetensors", out / "best.safetensors")  # the earlier run's best weights
    s = train(micro_config(max_steps=2, checkpoint_every=1), out_dir=out, datasets=(data[0], None), resume=False)
    assert _steps(out) == [2, 1]
    assert not prev.exists()
    assert not (out / "best.safetensors").exists() and s["best"] is None  # this run selected none
    assert [r["step"] for r in _records(out)] == [1, 2]
    assert load_checkpoint(T.find_latest_checkpoint(out))["state"]["global_step"] == 2


def test_the_final_validation_of_a_stop_mid_epoch_counts_the_epochs_finished(data, tmp_path):
    """A stop at step 6 (4 steps an epoch, 1 epoch finished): the epoch-end record of step 4 has
    ``epoch`` 1 (epochs finished) and the final validation record of step 6, which has only
    ``val_*`` values, has ``epoch`` 1 too (still one epoch finished), in metrics.jsonl and in the
    summary's history."""
    kw = {"epochs": 3, "max_steps": 6, "validate_at_start": False, "checkpoint_every": 2, "calibrate_confidence": False}
    s = train(micro_config(**kw), out_dir=tmp_path, datasets=data, resume=False)
    hist = [(r["step"], r["epoch"], "train_loss_epoch" in r) for r in s["history"]]
    assert hist == [(4, 1, True), (6, 1, False)]
    recs = [(r["step"], r["epoch"]) for r in _records(tmp_path) if "val_mpjpe_stage2" in r]
    assert recs == [(4, 1), (6, 1)]


def test_the_metrics_log_is_cut_back_to_a_record_count_or_to_a_step(tmp_path):
    """_JsonlLog: truncate_to(n) keeps the first n records (a negative n none), truncate_after(s)
    (checkpoints without a record count) keeps the records whose step is <= s, the step-s
    record included, and both rewrite the file and reset ``count``."""
    log = T._JsonlLog(tmp_path / "metrics.jsonl", enabled=True)
    for step in (1, 2, 3, 3, 4, 5):  # step 3: a step record and an epoch-end record
        log.write({"step": step, "x": step * 10})
    assert log.count == 6
    kept = log.truncate_after(3)
    assert [r["step"] for r in kept] == [1, 2, 3, 3] and log.count == 4
    assert [r["step"] for r in _records(tmp_path)] == [1, 2, 3, 3]
    kept = log.truncate_to(3)
    assert [r["step"] for r in kept] == [1, 2, 3] and log.count == 3
    assert [r["step"] for r in _records(tmp_path)] == [1, 2, 3]
    assert log.truncate_to(-1) == [] and log.count == 0 and _records(tmp_path) == []


def test_json_safe_replaces_non_finite_floats_inside_tuples_too():
    """_json_safe maps NaN/inf to None at any depth, in tuples as in lists and dicts (a tuple
    comes out as a list), so json.dumps(..., allow_nan=False) can write it."""
    nan, inf = float("nan"), float("inf")
    got = T._json_safe({"a": (1.0, nan), "b": [inf, (2, -inf)], "c": "x"})
    assert got == {"a": [1.0, None], "b": [None, [2, None]], "c": "x"}
    json.dumps(got, allow_nan=False)


def test_a_rank_equal_to_the_world_size_is_refused_before_any_rendezvous(monkeypatch):
    """_dist_env: ranks are 0..WORLD_SIZE-1, so RANK=2 of WORLD_SIZE=2 is a ConfigError naming the
    variables (with the rendezvous address set, torch would otherwise wait for peers), while
    RANK=1 of 2 is the second process."""
    for k, v in {"WORLD_SIZE": "2", "RANK": "2", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500"}.items():
        monkeypatch.setenv(k, v)
    monkeypatch.delenv("LOCAL_RANK", raising=False)
    with pytest.raises(T.ConfigError, match=r"RANK=2, LOCAL_RANK=2, WORLD_SIZE=2: .*0 <= RANK < WORLD_SIZE"):
        T._dist_env()
    monkeypatch.setenv("RANK", "1")
    assert T._dist_env() == (1, 1, 2)


def test_given_datasets_with_the_default_bone_table_report_the_default_source(data):
    """_given_data (datasets handed to train()): a dataset whose bone table is the default one
    (ShardTorchDataset without bone_directions holds skeleton.IMU_BONE_DIRECTION) is reported as
    ``{"source": "default"}``, one with another table as ``"given"``."""
    from deepfuse import skeleton

    tr = data[0]
    assert tr.bone_table is not None and T._given_data(tr, data[1]).bones == {"source": "default"}
    other = ShardTorchDataset(tr.shards, bone_directions=-skeleton.IMU_BONE_DIRECTION)
    assert T._given_data(other, None).bones == {"source": "given"}


def test_restore_best_puts_back_or_removes_what_a_stops_final_validation_chose(tmp_path):
    """_restore_best after a resume: best.safetensors of the checkpoint's best step stays; best
    weights of a later step (a stop's final validation) are replaced by best_before_stop of the
    checkpoint's best step; and where the checkpoint knew no best weights at all (best_step None:
    the stop's final validation was the first), best.safetensors goes."""
    from deepfuse.weights import read_weights_info, save_weights
    from micro import SPEC, micro_net

    net, lines = micro_net(), []
    best, prev = tmp_path / "best.safetensors", tmp_path / "checkpoints" / "best_before_stop.safetensors"
    prev.parent.mkdir()

    def run(best_step):
        return SimpleNamespace(out=tmp_path, state=T.TrainState(best_step=best_step), is_main=True, log=lines.append)

    save_weights(net, best, SPEC, extra={"global_step": 6})
    T._restore_best(run(6))  # the checkpoint's own best: untouched
    assert read_weights_info(best).extra["global_step"] == 6
    save_weights(net, prev, SPEC, extra={"global_step": 4})
    T._restore_best(run(4))  # the stop chose step 6 over step 4: step 4 comes back
    assert read_weights_info(best).extra["global_step"] == 4 and not prev.exists()
    assert any("back to the best weights of step 4" in x for x in lines)
    T._restore_best(run(None))  # no best before the stop: none after the resume
    assert not best.exists()


def test_a_stops_first_best_weights_remove_a_stale_best_before_stop(tmp_path):
    """_keep_best with before_stop (the final validation of a stop at train.max_steps) when there
    are no best weights yet: it writes best.safetensors (global_step of the state) and removes a
    best_before_stop.safetensors left from before, which no resume may put back; with best weights
    already there it moves them to best_before_stop instead."""
    from deepfuse.weights import read_weights_info, save_weights
    from micro import SPEC, micro_net

    net = micro_net()
    run = SimpleNamespace(out=tmp_path, state=T.TrainState(epoch=1, step_in_epoch=2, global_step=6), is_main=True,
                          log=lambda s: None, model=net, info=SPEC, cfg=SimpleNamespace(name="x"),
                          data=SimpleNamespace(selects_best=True, val_split="given", val_centre=None))  # fmt: skip
    best, prev = tmp_path / "best.safetensors", tmp_path / "checkpoints" / "best_before_stop.safetensors"
    prev.parent.mkdir()
    save_weights(net, prev, SPEC, extra={"global_step": 99})  # stale: of no step of this run
    T._keep_best(run, {"mpjpe_stage2": 50.0}, before_stop=True)
    assert read_weights_info(best).extra["global_step"] == 6 and not prev.exists()
    assert (run.state.best_val, run.state.best_epoch, run.state.best_step) == (50.0, 2, 6)
    run.state.global_step = 7
    T._keep_best(run, {"mpjpe_stage2": 40.0}, before_stop=True)
    assert read_weights_info(best).extra["global_step"] == 7 and read_weights_info(prev).extra["global_step"] == 6


def test_a_resume_continues_the_learning_rate_schedule_of_its_checkpoint(data, tmp_path):
    """optim.lr_step_epochs=2, lr_decay=0.5, 4 steps an epoch: the lr is 2e-3 for epochs 1-2
    (steps 1-8) and 1e-3 from epoch 3 (steps 9-): a run stopped at step 5 and resumed to step 10
    keeps that schedule (the scheduler's epoch count comes from the checkpoint; a fresh one would
    restart its count at the resume and halve the lr an epoch late, at step 13)."""
    cfg = micro_config(max_steps=5)
    cfg["optim"].update(lr_step_epochs=2, lr_decay=0.5)
    out = tmp_path / "r"
    train(cfg, out_dir=out, datasets=(data[0], None), resume=False)
    cfg["train"]["max_steps"] = 10
    train(cfg, out_dir=out, datasets=(data[0], None), resume="auto")
    lrs = [(r["step"], r["lr"]) for r in _records(out) if "loss" in r]
    assert lrs == [(s, pytest.approx(2e-3 if s <= 8 else 1e-3, rel=1e-12)) for s in range(1, 11)]
