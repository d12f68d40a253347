"""How a training run resumes, stops and fails (python/deepfuse/train.py, train_config.py).

* Resuming with a changed config is refused naming each changed key (the keys that extend or
  observe a run may change), and a stopped and resumed run writes the metrics, history and best
  weights of the uninterrupted one; ``config_key`` is what a resume compares.
* Validation shards packed at another threshold are refused; shards whose hull centres are
  mostly fallbacks are warned about.
* A diverged run stops naming the step and writes no NaN (strict JSON, finite checkpoints).
* Config values are range-checked naming the key (the model section, the device, AMP), and the
  command line exits 2 for a bad value, 1 for bad data or files, in one line without traceback;
  a checkpoint that cannot be written names the file and leaves no half file.
* Log lines do not glue to the progress bar, a grid mismatch names the config keys, and weights
  are written with the permissions of the other outputs.

Tiny networks and data (those of tests/test_train.py), CPU.
"""

from __future__ import annotations

import functools
import json
import math
import os
import re
import resource
import shutil
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse import train as T
from deepfuse.data.torch_data import MemoryShards, ShardTorchDataset
from deepfuse.train import (
    ConfigError,
    TrainState,
    apply_overrides,
    find_latest_checkpoint,
    load_checkpoint,
    load_config,
    load_weights,
    train,
)
from test_train import _cli, _tiny_checkpoint, _user_config, four_camera_shards, micro_config, tiny_capture


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """(train: 16 augmented samples = 4 steps/epoch at batch 4, val: 8 samples)."""
    _, tr, va = tiny_capture(str(tmp_path_factory.getbasetemp() / "tiny_capture"))
    train_ds = ShardTorchDataset(MemoryShards(tr.items[:16], tr.meta), random_shut_p=0.5, max_shift=2, seed=2)
    return train_ds, ShardTorchDataset(MemoryShards(va.items[:8], va.meta), train=False)


@pytest.fixture(scope="module")
def shards4(tmp_path_factory):
    return four_camera_shards(str(tmp_path_factory.getbasetemp()))


def _strict_json(text: str):
    """json.loads that refuses the NaN / Infinity tokens (not JSON)."""
    return json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON token {c} in the output"))


def _records(run: Path) -> list[dict]:
    recs = [_strict_json(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    return [{k: v for k, v in r.items() if k != "samples_per_s"} for r in recs]  # a timing


def _val_config(**train_kw) -> dict:
    kw = {"epochs": 3, "max_steps": None, "validate_at_start": True, "checkpoint_every": 2}
    return micro_config(**{**kw, **train_kw})


# ------------------------------------------------------------------------------------------------
# resuming with a changed config
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def stopped(data, tmp_path_factory):
    """A run stopped at train.max_steps=5 (checkpoints at 4 and 5), to be copied and resumed."""
    out = tmp_path_factory.mktemp("stopped") / "run"
    train(micro_config(max_steps=5), out_dir=out, datasets=(data[0], None), resume=False)
    return out


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ({"optim.lr": 0.5}, "optim.lr: 0.002 in the checkpoint, 0.5 now"),
        ({"train.batch_size": 8}, "train.batch_size: 4 in the checkpoint, 8 now"),
        ({"seed": 6}, "seed: 5 in the checkpoint, 6 now"),
        ({"data.max_shift": 1}, "data.max_shift: 0 in the checkpoint, 1 now"),
        ({"model.theta": 2.0}, "model.theta: 3.0 in the checkpoint, 2.0 now"),
    ],
)
def test_resume_with_a_changed_config_is_refused_naming_each_key(data, stopped, tmp_path, override, needle):
    run = tmp_path / "run"
    shutil.copytree(stopped, run)
    cfg = apply_overrides(load_config(micro_config(max_steps=8)), override)
    with pytest.raises(ConfigError, match=re.escape(needle)) as exc:
        train(cfg, out_dir=run, datasets=(data[0], None), resume="auto")
    msg = str(exc.value)
    assert "--fresh" in msg and "--out" in msg and "train.max_steps" in msg  # how to go on, what may change
    assert load_checkpoint(find_latest_checkpoint(run))["state"]["global_step"] == 5  # nothing touched
    # two differences: both listed
    with pytest.raises(ConfigError, match=r"seed: 5 .*optim\.lr: 0\.002 in the checkpoint, 0\.5 now"):
        train(apply_overrides(cfg, {"optim.lr": 0.5, "seed": 6}), out_dir=run, datasets=(data[0], None))


def test_resume_accepts_the_keys_that_extend_or_observe_the_run(data, stopped, tmp_path):
    run = tmp_path / "run"
    shutil.copytree(stopped, run)
    changed = {"name": "other", "train.max_steps": 7, "train.epochs": 50, "train.log_every": 2,
               "train.checkpoint_every": 3, "train.keep_checkpoints": 1, "train.progress": False,
               "train.device": "cpu", "train.threads": torch.get_num_threads(), "data.num_workers": 0,
               "train.calibrate_confidence": False}  # fmt: skip
    assert set(changed) <= set(T.RESUME_MAY_CHANGE)
    lines: list[str] = []
    s = train(apply_overrides(load_config(micro_config()), changed), out_dir=run, datasets=(data[0], None),
              log=lines.append)  # fmt: skip
    assert s["global_step"] == 7 and any("resumed from" in x for x in lines)


def test_cli_resume_with_a_changed_value_exits_2_in_one_line(shards4, tmp_path, capsys):
    cfg = str(_user_config(tmp_path, shards4))
    out = str(tmp_path / "run")
    rc, _, err = _cli(capsys, cfg, "--out", out, "--no-progress", "--set", "model.num_cameras=4")
    assert rc == 0, err
    rc, _, err = _cli(capsys, cfg, "--out", out, "--no-progress", "--set", "model.num_cameras=4",
                      "--set", "train.max_steps=2", "--set", "optim.lr=0.5")  # fmt: skip
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 2 and len(lines) == 1 and "optim.lr: 0.002 in the checkpoint, 0.5 now" in lines[0], err
    assert json.loads((tmp_path / "run" / "config.json").read_text())["optim"]["lr"] == 0.002  # not rewritten


# ------------------------------------------------------------------------------------------------
# metrics and history across a resume
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def uninterrupted(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("uninterrupted") / "run"
    return train(_val_config(), out_dir=out, datasets=data, resume=False), out


def _same_best(a: Path, b: Path) -> None:
    wa, ia = load_weights(a / "best.safetensors")
    wb, ib = load_weights(b / "best.safetensors")
    assert ia.extra["global_step"] == ib.extra["global_step"]
    for (ka, va), (kb, vb) in zip(wa.state_dict().items(), wb.state_dict().items()):
        assert ka == kb and torch.equal(va, vb), ka


@pytest.mark.parametrize("stop_at", [6, 8])  # mid-epoch (a final validation at the stop) and an epoch end
def test_stop_and_resume_write_the_metrics_and_history_of_the_uninterrupted_run(data, uninterrupted, tmp_path,
                                                                                stop_at):  # fmt: skip
    ref_summary, ref = uninterrupted
    out = tmp_path / "run"
    first = train(_val_config(max_steps=stop_at), out_dir=out, datasets=data, resume=False)
    assert first["stopped_at_max_steps"] and first["history"][-1]["step"] == stop_at
    s = train(_val_config(), out_dir=out, datasets=data, resume="auto")
    assert s["global_step"] == ref_summary["global_step"] == 12
    a, b = _records(ref), _records(out)
    assert len(a) == len(b)
    for ra, rb in zip(a, b):  # record by record
        assert ra == rb
    assert s["history"] == ref_summary["history"] and len(s["history"]) == 4  # the start and 3 epochs, no more
    assert s["best"]["global_step"] == ref_summary["best"]["global_step"]
    assert s["best"]["val_mpjpe_stage2"] == ref_summary["best"]["val_mpjpe_stage2"]
    _same_best(ref, out)
    # running the finished run again adds nothing
    again = train(_val_config(), out_dir=out, datasets=data, resume="auto")
    assert _records(out) == b and again["history"] == ref_summary["history"]
    assert json.loads((out / "summary.json").read_text())["history"] == ref_summary["history"]


def test_rerunning_a_run_stopped_at_max_steps_writes_its_final_validation_once(data, tmp_path):
    cfg = _val_config(max_steps=6)
    first = train(cfg, out_dir=tmp_path, datasets=data, resume=False)
    recs = _records(tmp_path)
    again = train(cfg, out_dir=tmp_path, datasets=data, resume="auto")
    assert _records(tmp_path) == recs
    assert again["history"] == first["history"] and sum(r["step"] == 6 for r in again["history"]) == 1


# ------------------------------------------------------------------------------------------------
# validation shards packed at another threshold
# ------------------------------------------------------------------------------------------------


@functools.cache
def _shards_at_06(base: str) -> str:
    from deepfuse.data.convert import ConvertConfig, convert

    root, _, _ = tiny_capture(str(Path(base) / "tiny_capture"))
    out = Path(base) / "shards_4cam_t06"
    if not (out / "manifest.json").exists():
        convert(root, out, ConvertConfig(cameras=(1, 2, 3, 4), threshold=0.6), split="test", progress=False)
    return str(out)


def test_validation_shards_at_another_threshold_are_refused(shards4, tmp_path_factory, tmp_path):
    from deepfuse.data.shards import ThresholdMismatchError

    other = _shards_at_06(str(tmp_path_factory.getbasetemp()))
    base = {"allow_test_validation": True, "val_sequences": "test"}
    cfg = load_config(_user_config(tmp_path, shards4, val=other, **base))
    with pytest.raises(ThresholdMismatchError, match=r"data\.val .*packed at threshold 0\.6.*0\.5"):
        T.build_run_data(cfg)
    # the training data's own threshold set explicitly: the same refusal
    with pytest.raises(ThresholdMismatchError, match=r"data\.val"):
        T.build_run_data(apply_overrides(cfg, {"data.threshold": 0.5}))
    ok = T.build_run_data(load_config(_user_config(tmp_path, shards4, val=shards4, **base)))
    assert ok.val is not None and T.base_dataset(ok.val).threshold == 0.5


# ------------------------------------------------------------------------------------------------
# a diverged run
# ------------------------------------------------------------------------------------------------


def test_a_diverged_run_stops_naming_the_step_and_writes_no_nan(data, tmp_path):
    cfg = apply_overrides(load_config(_val_config(checkpoint_every=1)), {"optim.lr": 1e8})
    with pytest.raises(df.NonFiniteError, match=r"training diverged at global step (\d+)") as exc:
        train(cfg, out_dir=tmp_path, datasets=data, resume=False)
    step = int(re.search(r"global step (\d+)", str(exc.value)).group(1))
    assert "optim.lr" in str(exc.value) and "\n" not in str(exc.value)
    assert not (tmp_path / "model.safetensors").exists() and not (tmp_path / "summary.json").exists()
    recs = _records(tmp_path)  # strict JSON: no NaN token
    assert all(r["step"] <= step for r in recs if "loss" in r)
    assert all(math.isfinite(r["loss"]) for r in recs if "loss" in r)
    last = find_latest_checkpoint(tmp_path)
    if last is not None:  # the last finite step, loadable and finite
        ck = load_checkpoint(last)
        assert ck["state"]["global_step"] < step
        assert all(torch.isfinite(t).all() for t in ck["model"].values() if t.is_floating_point())
    best = tmp_path / "best.safetensors"
    if best.exists():
        assert math.isfinite(load_weights(best)[1].extra["val"]["mpjpe_stage2"])


def test_cli_diverged_run_exits_1_in_one_line(shards4, tmp_path, capsys):
    cfg = str(_user_config(tmp_path, shards4))
    rc, _, err = _cli(capsys, cfg, "--out", str(tmp_path / "run"), "--no-progress", "--set", "model.num_cameras=4",
                      "--set", "optim.lr=1e8", "--set", "train.max_steps=6")  # fmt: skip
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 1 and "training diverged at global step" in lines[-1] and "Traceback" not in err, err


def test_keep_best_never_picks_a_non_finite_validation(tmp_path):
    run = SimpleNamespace(state=TrainState(), data=SimpleNamespace(selects_best=True), is_main=False)
    T._keep_best(run, {"mpjpe_stage2": float("nan")})
    assert run.state.best_val is None
    T._keep_best(run, {"mpjpe_stage2": 50.0})
    T._keep_best(run, {"mpjpe_stage2": float("nan")})
    T._keep_best(run, {"mpjpe_stage2": float("-inf")})
    assert run.state.best_val == 50.0


def test_json_outputs_write_null_for_nan(tmp_path):
    log = T._JsonlLog(tmp_path / "m.jsonl", True)
    log.write({"step": 1, "loss": float("nan"), "v": [float("inf"), 1.0], "d": {"x": np.float64("nan")}})
    assert _strict_json((tmp_path / "m.jsonl").read_text()) == {"step": 1, "loss": None, "v": [None, 1.0],
                                                                "d": {"x": None}}  # fmt: skip
    assert log.count == 1


# ------------------------------------------------------------------------------------------------
# ranges of the model section; the device; AMP
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "override",
    ["model.loss_scale=-1", "model.loss_scale=0", "model.theta=0", "model.channels=0", "model.depth=-1",
     "model.num_blocks=-1", "model.channel_increase=-2", "model.random_shut_p=1.5", "model.stem_stride=3",
     "model.bone_radius=-1", "model.bone_max_length=0", "model.heatmap_sigma=0", "model.bone_temperature=-1",
     "model.voxel_size=0", "model.num_cameras=0", "model.head=softer", "seed=18446744073709551616"],
)  # fmt: skip
def test_model_fields_are_range_checked_naming_the_key(override):
    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: expected"):
        load_config("demo_small_fusion", [override])
    text = override.split("=", 1)[1]
    value = text if text == "softer" else json.loads(text)
    d = {"seed": value} if key == "seed" else {"model": {"preset": "small", key.split(".", 1)[1]: value}}
    with pytest.raises(ConfigError, match=rf"^{re.escape(key)}: expected"):  # in a file or dict: the same
        load_config(d)


def test_deepfuse_config_refuses_a_non_positive_loss_scale():
    from deepfuse.model import DeepFuseConfig

    for bad in (-1.0, 0.0, float("nan")):
        with pytest.raises(ValueError, match="loss_scale"):
            DeepFuseConfig.small(loss_scale=bad)
    with pytest.raises(ValueError, match="bone_max_length"):
        DeepFuseConfig.small(bone_max_length=-5.0)
    assert DeepFuseConfig.small(loss_scale=2e-6).loss_scale == 2e-6


@pytest.mark.parametrize("device", ["mps", "xpu", "cuda:x", "gpu"])
def test_unsupported_devices_are_refused_in_one_line(capsys, device):
    with pytest.raises(ConfigError, match=r"^train\.device: expected \"auto\", \"cpu\", \"cuda\" or \"cuda:N\""):
        load_config("demo_small_fusion", [f"train.device={device}"])
    rc, out, err = _cli(capsys, "demo_small_fusion", "--set", f"train.device={device}", "--print-config")
    assert rc == 2 and out == "" and err.count("\n") == 1 and "train.device" in err
    for ok in ("cpu", "auto", "cuda", "CUDA:1"):
        assert load_config("demo_small_fusion", [f"train.device={ok}"]).train.device == ok.lower()


@pytest.mark.parametrize(
    ("text", "value"),
    [("yes", True), ("True", True), ("true", True), ("1", True), ("no", False), ("False", False), ("0", False),
     ("auto", "auto"), ("AUTO", "auto"), ('"yes"', True)],
)  # fmt: skip
def test_amp_reads_the_same_on_the_command_line_and_in_files(tmp_path, text, value):
    got = load_config("demo_small_fusion", [f"train.amp={text}"]).train.amp
    assert got == value and type(got) is type(value)
    word = json.loads(text) if text.startswith('"') else text
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"extends": "demo_small_fusion", "train": {"amp": word}}))
    got = load_config(p).train.amp
    assert got == value and type(got) is type(value)
    for bad in ("maybe", "2", "on-ish"):
        with pytest.raises(ConfigError, match=r"^train\.amp: expected"):
            load_config("demo_small_fusion", [f"train.amp={bad}"])


# ------------------------------------------------------------------------------------------------
# exit codes; a checkpoint that cannot be written
# ------------------------------------------------------------------------------------------------


def test_cli_exits_1_for_bad_data_and_files(shards4, tmp_path, capsys):
    cfg = str(_user_config(tmp_path, shards4))
    empty = tmp_path / "empty"
    empty.mkdir()
    afile = tmp_path / "afile"
    afile.write_text("x")
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(_tiny_checkpoint(tmp_path / "good.pt").read_bytes()[:3000])
    run = ["--out", str(tmp_path / "run")]
    cases = [
        ([*run, "--train-data", str(tmp_path / "missing")], "no such shard folder", 1),
        ([*run, "--train-data", str(empty)], "manifest.json", 1),
        ([*run, "--train-data", cfg], "cannot open shard", 1),
        ([*run, "--set", "model.num_cameras=4", "--resume", str(trunc)], "not a readable training checkpoint", 1),
        (["--out", str(afile), "--set", "model.num_cameras=4"], f"{afile}: the run folder (--out / out_dir) is a file", 1),
        ([*run, "--set", "train.epochs=0"], "train.epochs: expected", 2),
    ]  # fmt: skip
    for extra, needle, code in cases:
        rc, _, err = _cli(capsys, cfg, "--no-progress", *extra)
        lines = [x for x in err.splitlines() if x.strip()]
        assert rc == code and len(lines) == 1 and needle in lines[0], (extra, err)
        assert "Traceback" not in err and (str(afile) not in extra or "Errno" not in err), (extra, err)
    assert afile.read_text() == "x"


def test_cli_names_a_plain_os_error_without_errno(monkeypatch, capsys, tmp_path):
    def fail(*a, **k):
        raise PermissionError(13, "Permission denied", str(tmp_path / "x"))

    from deepfuse import cli

    monkeypatch.setattr(T, "run_cli", fail)
    rc = cli.main(["train", "config.json"])
    err = capsys.readouterr().err
    assert rc == 1 and err == f"deepfuse train: error: {tmp_path / 'x'}: Permission denied\n"


def test_a_checkpoint_that_cannot_be_written_names_the_file(tmp_path):
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (20_000, hard))  # like `ulimit -f`; Python ignores SIGXFSZ
    try:
        with pytest.raises(T.CheckpointWriteError) as exc:
            _tiny_checkpoint(tmp_path / "step_1.pt")
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    msg = str(exc.value)
    assert msg.startswith(f"{tmp_path / 'step_1.pt'}: cannot write the checkpoint") and "ulimit -f" in msg, msg
    assert isinstance(exc.value, OSError) and isinstance(exc.value, df.DeepfuseError) and "\n" not in msg
    assert os.listdir(tmp_path) == []  # no temporary left, no half file


def test_cli_checkpoint_write_failure_exits_1_in_one_line(shards4, tmp_path, capsys, monkeypatch):
    def short_write(obj, f, *a, **k):
        raise RuntimeError("[enforce fail at inline_container.cc:671] . unexpected pos 206336 vs 206228")

    monkeypatch.setattr(torch, "save", short_write)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: SimpleNamespace(free=0))  # as on a full disk
    cfg = str(_user_config(tmp_path, shards4))
    rc, _, err = _cli(capsys, cfg, "--out", str(tmp_path / "run"), "--no-progress", "--set", "model.num_cameras=4")
    lines = [x for x in err.splitlines() if x.strip()]
    assert rc == 1 and "Traceback" not in err, err
    assert re.search(r"step_\d+\.pt: cannot write the checkpoint: ", lines[-1]) and "disk is full" in lines[-1], err


# ------------------------------------------------------------------------------------------------
# the progress bar; the grid message, permissions
# ------------------------------------------------------------------------------------------------


def test_log_lines_do_not_glue_to_the_progress_bar(data, tmp_path, capsys, monkeypatch):
    import tqdm

    calls: list[str] = []
    update, set_postfix = tqdm.tqdm.update, tqdm.tqdm.set_postfix

    def rec_update(self, n=1):
        calls.append("update")
        return update(self, n)

    def rec_postfix(self, *a, **k):
        calls.append(f"postfix ep={k.get('ep')}")
        return set_postfix(self, *a, **k)

    monkeypatch.setattr(tqdm.tqdm, "update", rec_update)
    monkeypatch.setattr(tqdm.tqdm, "set_postfix", rec_postfix)
    train(_val_config(epochs=2, progress=True), out_dir=tmp_path, datasets=data, resume=False)
    err = capsys.readouterr().err
    steps = [c for c in calls if c == "update"]
    assert len(steps) == 8
    # the postfix of a step is set before the bar is drawn for it; epochs counted from 1 as in the log
    assert calls[:2] == ["postfix ep=1/2", "update"] and calls[-2:] == ["postfix ep=2/2", "update"]
    assert "epoch 1/2: train loss" in err and "ep=2/2" in err
    for needle in ("before training:", "epoch 1/2: train loss", "epoch 2/2: train loss", "done:"):
        for m in re.finditer(re.escape(needle), err):
            assert m.start() == 0 or err[m.start() - 1] in "\r\n", (
                needle,
                err[max(m.start() - 80, 0) : m.start() + 20],
            )


def test_grid_mismatch_names_the_config_keys(shards4, tmp_path):
    cfg = _user_config(tmp_path, shards4, mcv_voxel_size=70.0)
    with pytest.raises(ConfigError) as exc:
        train(cfg, overrides=["model.num_cameras=4"], out_dir=tmp_path / "r", resume=False)
    msg = str(exc.value)
    for key in ("data.mcv_resolution", "data.mcv_voxel_size=70", "model.input_resolution=8", "model.voxel_size=280"):
        assert key in msg, msg


def test_weights_are_written_with_the_permissions_of_the_other_outputs(uninterrupted):
    _, out = uninterrupted
    mask = os.umask(0o022)
    os.umask(mask)
    want = 0o666 & ~mask
    for name in ("model.safetensors", "best.safetensors", "summary.json", "metrics.jsonl"):
        assert (out / name).stat().st_mode & 0o777 == want, name
    # deepfuse calibrate's writer too (add_calibration wrote 0600 files)
    from deepfuse.weights import _umask, add_calibration, read_weights_info

    assert _umask() == mask
    cal = read_weights_info(out / "model.safetensors").confidence_calibration
    assert cal is not None
    dest = add_calibration(out / "model.safetensors", cal, out=out.parent / "recalibrated.safetensors")
    assert dest.stat().st_mode & 0o777 == want


def test_a_run_warns_when_most_hull_centres_are_fallbacks(shards4, tmp_path_factory, tmp_path):
    """Shards whose hulls were empty at conversion (a capture area far too small) centre their
    grids on fallbacks: the run says so at its start, naming the key, the folder and the count
    (it validated on them silently); shards with real hull centres give no warning."""
    from deepfuse.data.convert import ConvertConfig, convert
    from deepfuse.data.shards import ShardDataset

    root, _, _ = tiny_capture(str(tmp_path_factory.getbasetemp() / "tiny_capture"))
    bad = tmp_path / "shards_tiny_area"
    convert(root, bad, ConvertConfig(cameras=(1, 2, 3, 4), hull_side=300.0), split="test", progress=False)
    n = len(ShardDataset(bad))
    fallbacks = int((~ShardDataset(bad).column("center_ok")).sum())
    assert fallbacks > 0.1 * n
    base = {"allow_test_validation": True, "val_sequences": "test"}
    data = T.build_run_data(load_config(_user_config(tmp_path, shards4, val=str(bad), **base)))
    assert len(data.warnings) == 1
    assert (
        data.warnings[0].startswith(f"data.val ({bad}): {fallbacks} of {n} frames")
        and "--hull-side" in data.warnings[0]
    )
    assert T.build_run_data(load_config(_user_config(tmp_path, shards4, val=shards4, **base))).warnings == []


def test_a_loss_turning_nan_at_step_3_keeps_the_step_2_checkpoint_and_best(data, tmp_path, monkeypatch):
    """Deterministic divergence (the loss reported NaN at global step 3): the run stops naming
    step 3, the checkpoints of steps 1 and 2 stay loadable and finite, metrics hold no NaN."""
    orig = T._StepHook.__call__

    def nan_at_3(self, s):
        if self.run.state.global_step == 2:  # about to become step 3
            s = {**s, "loss": float("nan")}
        return orig(self, s)

    monkeypatch.setattr(T._StepHook, "__call__", nan_at_3)
    cfg = load_config(_val_config(checkpoint_every=1))
    with pytest.raises(df.NonFiniteError, match=r"training diverged at global step 3 \(epoch 1\): the loss is nan"):
        train(cfg, out_dir=tmp_path, datasets=data, resume=False)
    last = find_latest_checkpoint(tmp_path)
    assert last is not None and load_checkpoint(last)["state"]["global_step"] == 2
    assert all(torch.isfinite(t).all() for t in load_checkpoint(last)["model"].values() if t.is_floating_point())
    recs = _records(tmp_path)
    assert [r["step"] for r in recs if "loss" in r] == [1, 2] and all(
        math.isfinite(r["loss"]) for r in recs if "loss" in r
    )
    assert not (tmp_path / "model.safetensors").exists()


def test_config_key_is_what_a_resume_compares(shards4, tmp_path, monkeypatch):
    """The demo and the reproduction key their run folders with config_key: the same for two
    configs a resume accepts (another spelling of the data path, more epochs, progress off), and
    another for a config a resume refuses (the learning rate)."""
    cfg = _user_config(tmp_path, shards4)
    base = T.config_key(cfg, None)
    monkeypatch.chdir(Path(shards4).parent)
    same = [{"data.train": f"./{Path(shards4).name}/"}, {"train.epochs": 9, "train.progress": False}]
    for ov in same:
        assert T.config_key(cfg, ov) == base, ov
    assert T.config_key(cfg, {"optim.lr": 0.5}) != base


def test_keep_best_keeps_the_earlier_epoch_on_a_tie(tmp_path):
    """best.safetensors is replaced only on a strict improvement: a later epoch that ties keeps the
    earlier one (fewer steps, the same score); a better one replaces it; test-split runs never pick."""
    run = SimpleNamespace(state=TrainState(), data=SimpleNamespace(selects_best=True), is_main=False)
    for epoch, step, mpjpe in ((1, 10, 50.0), (2, 20, 50.0), (3, 30, 49.5), (4, 40, 49.5), (5, 50, 60.0)):
        run.state.epoch, run.state.global_step = epoch, step
        T._keep_best(run, {"mpjpe_stage2": mpjpe})
        if epoch == 2:
            assert (run.state.best_val, run.state.best_epoch, run.state.best_step) == (50.0, 1, 10)
    assert (run.state.best_val, run.state.best_epoch, run.state.best_step) == (49.5, 3, 30)
    test_run = SimpleNamespace(state=TrainState(), data=SimpleNamespace(selects_best=False), is_main=False)
    T._keep_best(test_run, {"mpjpe_stage2": 10.0})
    assert test_run.state.best_val is None and test_run.state.best_epoch is None
