"""Training under DDP on the CPU: two processes started by ``torchrun`` (gloo), as a user runs
``torchrun --nproc_per_node N -m deepfuse.cli train ...`` on a multi-GPU machine.

Checks what only a multi-process run can get wrong: the run finishes in every process, the
validation pass counts each held-out sample exactly once over the processes (no padding), and
the confidence calibration stored with the weights is fitted on every process's share of the
validation split, not only the main process's.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from deepfuse.data.convert import ConvertConfig, convert
from deepfuse.weights import read_weights_info
from test_train import _losses, micro_config, tiny_capture

pytestmark = pytest.mark.skipif(
    not (torch.distributed.is_available() and torch.distributed.is_gloo_available()),
    reason="needs torch.distributed with the gloo backend",
)

VAL_SAMPLES = 7  # odd: two processes cannot split it evenly, a padded share would count one twice


@pytest.fixture(scope="module")
def train_shards(tmp_path_factory) -> str:
    """The training split of the tiny capture (S1: 3 sequences of 64 frames) as matte shards."""
    base = tmp_path_factory.getbasetemp()
    root, _, _ = tiny_capture(str(base / "tiny_capture"))
    out = base / "shards_train"
    if not (out / "manifest.json").exists():
        convert(root, out, ConvertConfig(), split="train", progress=False)
    return str(out)


def _config(tmp_path: Path, shards: str, checkpoint_every: int = 0, max_steps: int = 6) -> Path:
    cfg = micro_config(max_steps=max_steps, device="cpu", threads=1, checkpoint_every=checkpoint_every)
    cfg["data"] = {"source": "shards", "train": shards, "val": shards, "train_sequences": "train",
                   "val_sequences": "val", "val_max_samples": VAL_SAMPLES, "center_mode": "gt",
                   "test_center_mode": "gt", "mcv_resolution": 16, "mcv_voxel_size": 140.0}  # fmt: skip
    p = tmp_path / "ddp.json"
    p.write_text(json.dumps(cfg))
    return p


ENV = dict(os.environ, OMP_NUM_THREADS="1", DEEPFUSE_NUM_THREADS="1")


def torchrun_env(base: Path) -> dict[str, str]:
    """:data:`ENV` with ``TMPDIR`` in ``base/tmp``: torchrun leaves its ``torchelastic_*`` folder
    behind in the temporary directory, which is then inside the test's own folder."""
    tmp = base / "tmp"
    tmp.mkdir(parents=True, exist_ok=True)
    return dict(ENV, TMPDIR=str(tmp))


def _command(cfg: Path, out: Path, nproc: int, *extra: str) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
            "-m", "deepfuse.cli", "train", str(cfg), "--out", str(out), "--no-progress", *extra]  # fmt: skip


def _torchrun(cfg: Path, out: Path, nproc: int, *extra: str) -> subprocess.CompletedProcess:
    env = torchrun_env(out.parent)
    return subprocess.run(_command(cfg, out, nproc, *extra), capture_output=True, text=True, timeout=600, env=env)


@pytest.fixture(scope="module")
def reference(train_shards, tmp_path_factory) -> Path:
    """The run folder of one uninterrupted 2-process, 6-step run of the default test config (the
    run the tests below compare with)."""
    base = tmp_path_factory.mktemp("ddp_reference")
    p = _torchrun(_config(base, train_shards), base / "run", 2)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    # torchrun's own temporary folder went into the test's folder, not the system's
    assert list((base / "tmp").glob("torchelastic_*"))
    return base / "run"


def test_two_process_training_validates_and_calibrates_on_the_whole_split(reference):
    s = json.loads((reference / "summary.json").read_text())
    assert s["world_size"] == 2 and s["global_step"] == 6
    # each validation sample once: the all-reduced count is the split's size, not a padded 8
    assert s["validation"]["num_samples"] == VAL_SAMPLES
    assert s["val"]["num_samples"] == VAL_SAMPLES
    info = read_weights_info(reference / "model.safetensors")
    pairs = VAL_SAMPLES * info.config["num_joints"]  # every joint of every validation sample
    assert s["confidence_calibration"]["final"] == pairs
    assert info.confidence_calibration is not None and info.confidence_calibration.pairs == pairs
    assert s["best_weights"] and s["confidence_calibration"]["best"] == pairs
    best = read_weights_info(s["best_weights"])
    assert best.confidence_calibration is not None and best.confidence_calibration.pairs == pairs


def test_one_process_sees_the_same_validation_numbers(train_shards, reference, tmp_path):
    # the grid-centre baseline of a validation pass depends on the samples only (not on the
    # weights, which differ: two processes train on twice the batch), so split over two
    # processes it is the one-process value when both cover the same samples once each
    cfg = _config(tmp_path, train_shards)
    one = _torchrun(cfg, tmp_path / "one", 1)
    assert one.returncode == 0, one.stderr[-2000:]

    def first_val(run: Path) -> dict:
        recs = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
        return next(r for r in recs if "val_mpjpe_stage2" in r)

    a, b = first_val(tmp_path / "one"), first_val(reference)
    np.testing.assert_allclose(a["val_baseline_grid_centre"], b["val_baseline_grid_centre"], rtol=1e-12)


def test_two_process_run_stopped_and_resumed_equals_the_uninterrupted_one(train_shards, reference, tmp_path):
    # exact resume under DDP: each process's sampler position, the RNGs and the optimiser state
    # come back from the main process's checkpoint, so the loss sequence and the final weights
    # are those of the run that was never stopped, bit for bit
    # (checkpoints do not change a run: the reference writes none)
    cfg = _config(tmp_path, train_shards, checkpoint_every=3)
    first = _torchrun(cfg, tmp_path / "split", 2, "--set", "train.max_steps=3")
    assert first.returncode == 0, first.stderr[-2000:]
    assert json.loads((tmp_path / "split" / "summary.json").read_text())["global_step"] == 3
    second = _torchrun(cfg, tmp_path / "split", 2)  # resume="auto": the step-3 checkpoint
    assert second.returncode == 0, second.stderr[-3000:]
    assert "resum" in (second.stdout + second.stderr).lower()
    la, lb = _losses(reference), _losses(tmp_path / "split")
    assert [s for s, _ in la] == list(range(1, 7))
    assert la == lb
    _same_weights(reference, tmp_path / "split")


def _same_weights(a: Path, b: Path) -> None:
    from safetensors.numpy import load_file

    wa, wb = load_file(a / "model.safetensors"), load_file(b / "model.safetensors")
    assert sorted(wa) == sorted(wb) and any("running_mean" in k for k in wa)
    for k in wa:
        np.testing.assert_array_equal(wa[k], wb[k], err_msg=k)


def _children(pid: int) -> list[int]:
    """Every descendant process of ``pid`` (from /proc)."""
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids + [g for k in kids for g in _children(k)]


def _steps_logged(metrics: Path) -> int:
    """The training steps in ``metrics.jsonl`` while a run appends to it: complete lines only (a
    read may catch the last one half-written)."""
    lines = [x for x in metrics.read_text().splitlines(keepends=True) if x.endswith("\n") and x.strip()]
    return sum("loss" in json.loads(x) for x in lines)


def _rank_of(pid: int) -> int | None:
    try:
        env = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    except OSError:
        return None
    ranks = [int(e.split(b"=", 1)[1]) for e in env if e.startswith(b"RANK=")]
    return ranks[0] if ranks else None


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="finds the worker processes through /proc")
def test_ctrl_c_on_one_process_stops_all_at_one_step_and_resumes_exactly(train_shards, tmp_path):
    # SIGINT reaches the rank-1 worker only (as when a user interrupts one node's job): both
    # processes stop at the same step boundary, the main one writes the checkpoint of that step,
    # and resuming from it gives the uninterrupted run's losses and weights
    steps = 150
    cfg = _config(tmp_path, train_shards, max_steps=steps)
    whole = _torchrun(cfg, tmp_path / "whole", 2)
    assert whole.returncode == 0, whole.stderr[-3000:]
    out = tmp_path / "split"
    proc = subprocess.Popen(_command(cfg, out, 2), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=torchrun_env(tmp_path))  # fmt: skip
    try:
        deadline, worker = time.monotonic() + 300, None
        while time.monotonic() < deadline and proc.poll() is None:
            metrics = out / "metrics.jsonl"
            if worker is None:
                worker = next((p for p in _children(proc.pid) if _rank_of(p) == 1), None)
            if worker is not None and metrics.exists() and _steps_logged(metrics) >= 3:
                os.kill(worker, signal.SIGINT)
                break
            time.sleep(0.01)
        else:
            pytest.fail(f"the run ended or stalled before it could be interrupted: {proc.poll()}")
        log, _ = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    # the workers exit as `deepfuse train` does after Ctrl-C (130), so torchrun reports failure
    # (and stops whichever worker is still shutting down: its code may then be -15 instead)
    assert proc.returncode != 0 and "exitcode  : 130" in log, log[-3000:]
    m = re.search(r"interrupted after global step (\d+): (\S+) written", log)
    assert m, log[-3000:]
    stopped = int(m.group(1))
    assert 3 <= stopped < steps and Path(m.group(2)).is_file()
    assert not (out / "model.safetensors").exists()
    again = _torchrun(cfg, out, 2)  # resume="auto": the checkpoint of the interrupted step
    assert again.returncode == 0, again.stderr[-3000:]
    assert _losses(out) == _losses(tmp_path / "whole")
    assert [s for s, _ in _losses(out)] == list(range(1, steps + 1))
    _same_weights(tmp_path / "whole", out)


#: ``train()`` in each process of a torchrun, then the threads of the process group's backend
#: (gloo's name theirs so: from /proc) while the run logs, and once it returned or raised.
GLOO_THREADS = """\
import os, sys
from pathlib import Path
from deepfuse import train as T

def gloo_threads():
    names = []
    for t in Path("/proc/self/task").iterdir():
        try:
            names.append((t / "comm").read_text())
        except OSError:  # a thread that ended meanwhile
            pass
    return sum("gloo" in n for n in names)

cfg, out, how = sys.argv[1:]
if how == "fails":
    def failing(*args, **kwargs):
        raise RuntimeError("a failure inside the epoch")
    T.train_one_epoch = failing
seen = []
try:
    T.train(cfg, out_dir=out, resume=False, progress=False, log=lambda line: seen.append(gloo_threads()))
except RuntimeError:
    assert how == "fails"
# one write per line: the processes share stdout, which torchrun leaves unbuffered
sys.stdout.write(f"rank {os.environ['RANK']} during {max(seen)} after {gloo_threads()}\\n")
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts the threads of a process through /proc")
@pytest.mark.parametrize("how", ["finishes", "fails"])
def test_the_process_group_ends_its_threads_before_train_returns(train_shards, tmp_path, how):
    # Before, the group outlived train() (the DDP wrapper's import of torch.distributed.nn kept
    # it; an error did not even destroy it) and each process exited with gloo's threads running:
    # the setting of the C++ abort at exit "terminate called without an active exception" seen
    # once at the end of a two-process test. train() ends the group and its threads on every way
    # out, the caller's handling of an exception included (the wrapper goes with the traceback).
    script = tmp_path / "threads.py"
    script.write_text(GLOO_THREADS)
    cfg = _config(tmp_path, train_shards, max_steps=2)
    p = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                        str(script), str(cfg), str(tmp_path / "run"), how],
                       capture_output=True, text=True, timeout=600, env=torchrun_env(tmp_path))  # fmt: skip
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    counts = sorted(re.findall(r"^rank (\d) during (\d+) after (\d+)$", p.stdout, re.M))
    assert [r for r, _, _ in counts] == ["0", "1"], p.stdout
    for _, during, after in counts:
        assert int(during) > 0 and int(after) == 0, p.stdout


def test_sync_bn_on_the_cpu_is_one_line_naming_the_key(train_shards, tmp_path):
    # SyncBatchNorm needs CUDA; under torchrun on the CPU each worker says so in one line (the
    # traceback torch would raise from inside DistributedDataParallel is not shown)
    p = _torchrun(_config(tmp_path, train_shards), tmp_path / "r", 2, "--set", "train.sync_bn=true")
    assert p.returncode != 0
    err = p.stderr
    # (torchrun stops the other worker once the first exits, so it may not get to print its line)
    assert "train.sync_bn: SyncBatchNorm works on CUDA devices only" in err, err[-3000:]
    assert "[rank0]: Traceback" not in err and "[rank1]: Traceback" not in err


def test_dataloader_workers_do_not_change_a_two_process_run(train_shards, reference, tmp_path):
    # each sample's augmentation is seeded by the sample, not by the process that loads it, and
    # forked workers voxelise with their own Rust thread pool: two workers per process give the
    # same losses and weights as loading in the training processes themselves
    workers = _torchrun(_config(tmp_path, train_shards), tmp_path / "workers", 2, "--set", "data.num_workers=2")
    assert workers.returncode == 0, workers.stderr[-2000:]
    assert _losses(reference) == _losses(tmp_path / "workers")
    assert [s for s, _ in _losses(tmp_path / "workers")] == list(range(1, 7))
    _same_weights(reference, tmp_path / "workers")
