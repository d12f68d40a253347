"""Resuming under DDP when the processes do not see the same run folder (python/deepfuse/train.py),
and the lines of the Ctrl-C stops that every process prints.

Only the main process writes checkpoints, but every process resumes from the run folder as it
sees it. On several nodes without a shared file system, rank 1 finds no checkpoint while rank 0
finds one: the processes must not then train from different states (DDP syncs the gradients, not
the step count, the schedule or the data order); every one stops with one line saying what each
found (a file of the same name with other contents counts as another checkpoint). The
two-process tests start ``torchrun`` (gloo, CPU) on a small script that gives each
rank its own working directory, so that the same relative ``--out`` is a different folder on
each rank, as on two nodes.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from deepfuse import train as T
from deepfuse.data.torch_data import MemoryShards, ShardTorchDataset
from deepfuse.train import RunFolderNotSharedError, find_latest_checkpoint, train
from test_distributed import _config, torchrun_env, train_shards  # noqa: F401 (train_shards: a fixture)
from test_train import micro_config, tiny_capture

gloo = pytest.mark.skipif(
    not (torch.distributed.is_available() and torch.distributed.is_gloo_available()),
    reason="needs torch.distributed with the gloo backend",
)

#: Runs ``deepfuse ARGS...`` in ``BASE/node<RANK>``: each rank its own working directory.
WORKER = """\
import os, sys
from deepfuse.cli import main
os.chdir(os.path.join(sys.argv[1], "node" + os.environ["RANK"]))
sys.exit(main(sys.argv[2:]))
"""


def _two_nodes(tmp_path: Path, cfg: Path, *extra: str) -> subprocess.CompletedProcess:
    """``deepfuse train CFG --out run`` under torchrun, two processes, rank r in ``tmp_path/node<r>``."""
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script),
           str(tmp_path), "train", str(cfg), "--out", "run", "--no-progress", *extra]  # fmt: skip
    return subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=torchrun_env(tmp_path))


@pytest.fixture()
def node0_checkpoint(train_shards, tmp_path) -> tuple[Path, Path]:  # noqa: F811
    """(config, checkpoint): ``node0/run`` holds the step-1 checkpoint of a one-process run of the
    config; ``node1`` is empty."""
    cfg = _config(tmp_path, train_shards, checkpoint_every=1, max_steps=1)
    threads = torch.get_num_threads()
    try:
        train(cfg, out_dir=tmp_path / "node0" / "run", resume=False, progress=False, log=lambda s: None)
    finally:
        torch.set_num_threads(threads)
    (tmp_path / "node1").mkdir()
    ck = find_latest_checkpoint(tmp_path / "node0" / "run")
    assert ck is not None and ck.name == "step_00000001.pt"
    return cfg, ck


# ------------------------------------------------------------------------------------------------
# 1. every process must find the same checkpoint
# ------------------------------------------------------------------------------------------------

SHA = "ab" * 32
RESUME = ("resume", "run/checkpoints/step_00000003.pt", 3, SHA)


def test_processes_that_found_the_same_agree():
    assert T._checkpoint_disagreement([RESUME, RESUME]) is None
    # the same file and step, the folder spelled otherwise (another mount point): the same
    assert T._checkpoint_disagreement([RESUME, ("resume", "/mnt/b/run/checkpoints/step_00000003.pt", 3, SHA)]) is None
    assert (
        T._checkpoint_disagreement([("none", "a/checkpoints", None, None), ("none", "b/checkpoints", None, None)])
        is None
    )
    # every process failed: each raises its own error
    assert (
        T._checkpoint_disagreement([("error", "x: damaged", None, None), ("error", "y: damaged", None, None)]) is None
    )
    assert T._checkpoint_disagreement([RESUME]) is None


def test_processes_that_found_different_checkpoints_are_named():
    tail = (". Every process resumes from the run folder as it sees it, but only rank 0 writes checkpoints there: "
            "the run folder (--out) must be on a file system every process sees (across nodes, a shared one). "
            "Nothing was resumed")  # fmt: skip
    head = "resume: the processes of this run do not see the same checkpoints: "
    none = ("none", "run/checkpoints", None, None)
    assert T._checkpoint_disagreement([RESUME, none]) == (
        head + "rank 0 found run/checkpoints/step_00000003.pt (global step 3); "
        "rank 1 found no checkpoint in run/checkpoints" + tail
    )
    older = ("resume", "run/checkpoints/step_00000002.pt", 2, "cd" * 32)
    bad = ("error", "run/checkpoints/step_00000003.pt: not a readable training checkpoint", None, None)
    assert T._checkpoint_disagreement([RESUME, older, RESUME, none, bad, none]) == (
        head + "ranks 0, 2 found run/checkpoints/step_00000003.pt (global step 3); "
        "rank 1 found run/checkpoints/step_00000002.pt (global step 2); "
        "ranks 3, 5 found no checkpoint in run/checkpoints; "
        "rank 4 could not read a checkpoint (run/checkpoints/step_00000003.pt: not a readable training checkpoint)"
        + tail
    )


def test_checkpoints_of_the_same_name_and_step_with_other_contents_disagree():
    # e.g. a copy of another run's checkpoint on a node: same name and step, other weights.
    # Before, only the names and steps were compared, and the processes resumed from different states.
    other = ("resume", "run/checkpoints/step_00000003.pt", 3, "0f" * 32)
    assert T._checkpoint_disagreement([RESUME, other, RESUME]) == (
        "resume: the processes of this run do not see the same checkpoints: "
        "ranks 0, 2 found run/checkpoints/step_00000003.pt (global step 3, contents sha256 abababababab...); "
        "rank 1 found run/checkpoints/step_00000003.pt (global step 3, contents sha256 0f0f0f0f0f0f...). Every "
        "process resumes from the run folder as it sees it, but only rank 0 writes checkpoints there: the run "
        "folder (--out) must be on a file system every process sees (across nodes, a shared one). Nothing was resumed"
    )


def test_the_checkpoint_digest_is_the_sha256_of_the_file(tmp_path):
    import hashlib

    f = tmp_path / "ck.pt"
    data = bytes(range(256)) * 9000  # over one 1 MiB piece
    f.write_bytes(data)
    assert T._file_sha256(f) == hashlib.sha256(data).hexdigest()
    f.write_bytes(b"")
    assert T._file_sha256(f) == hashlib.sha256(b"").hexdigest()


def test_the_error_is_an_os_error_of_deepfuse():
    from deepfuse.errors import DeepfuseError

    assert issubclass(RunFolderNotSharedError, DeepfuseError) and issubclass(RunFolderNotSharedError, OSError)


@gloo
def test_rank_1_without_the_checkpoint_of_rank_0_stops_both(node0_checkpoint, tmp_path):
    # the same --out ("run"), a different folder on each rank: rank 0 holds the step-1
    # checkpoint, rank 1 none. Before, rank 1 started afresh while rank 0 resumed.
    cfg, ck = node0_checkpoint
    weights = tmp_path / "node0" / "run" / "model.safetensors"  # of the one-process run
    before = weights.read_bytes()
    p = _two_nodes(tmp_path, cfg, "--set", "train.max_steps=2")
    assert p.returncode != 0
    err = p.stderr
    # (torchrun stops the other worker once the first exits: it may not get to print its line)
    assert ("deepfuse train: error: resume: the processes of this run do not see the same checkpoints: rank 0 found "
            "run/checkpoints/step_00000001.pt (global step 1); rank 1 found no checkpoint in run/checkpoints. Every "
            "process resumes from the run folder as it sees it") in err, err[-3000:]  # fmt: skip
    assert "[rank0]: Traceback" not in err and "[rank1]: Traceback" not in err, err[-3000:]
    assert "resumed from" not in err, err[-3000:]
    # nothing was trained or written: rank 0's checkpoint is the only one, its weights unchanged
    assert sorted(p.name for p in (tmp_path / "node0" / "run" / "checkpoints").iterdir()) == [ck.name]
    assert weights.read_bytes() == before
    assert not (tmp_path / "node1" / "run" / "model.safetensors").exists()


@gloo
def test_rank_1_with_other_contents_under_the_same_name_stops_both(node0_checkpoint, tmp_path):
    # rank 1's folder holds a checkpoint of the same name and step whose weights differ (a stale
    # copy from another run): before, both resumed, each from its own state.
    cfg, ck = node0_checkpoint
    obj = torch.load(ck, weights_only=True)
    name = next(iter(obj["model"]))
    obj["model"][name] = obj["model"][name] + 1.0
    (tmp_path / "node1" / "run" / "checkpoints").mkdir(parents=True)
    torch.save(obj, tmp_path / "node1" / "run" / "checkpoints" / ck.name)
    p = _two_nodes(tmp_path, cfg, "--set", "train.max_steps=2")
    assert p.returncode != 0
    err = p.stderr
    assert ("resume: the processes of this run do not see the same checkpoints: rank 0 found "
            "run/checkpoints/step_00000001.pt (global step 1, contents sha256 ") in err, err[-3000:]  # fmt: skip
    assert "rank 1 found run/checkpoints/step_00000001.pt (global step 1, contents sha256 " in err, err[-3000:]
    assert "resumed from" not in err, err[-3000:]
    assert sorted(p.name for p in (tmp_path / "node0" / "run" / "checkpoints").iterdir()) == [ck.name]


# ------------------------------------------------------------------------------------------------
# 2. the Ctrl-C lines that concern one process are warnings (every process prints those)
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """(train: 16 augmented samples, val: None)."""
    _, tr, _ = tiny_capture(str(tmp_path_factory.getbasetemp() / "tiny_capture"))
    return ShardTorchDataset(MemoryShards(tr.items[:16], tr.meta), random_shut_p=0.5, max_shift=2, seed=2), None


def _shown_on_rank_1(lines: list[str], capsys) -> list[str]:
    capsys.readouterr()
    emit = T._default_log(1)
    for line in lines:
        emit(line)
    return capsys.readouterr().err.splitlines()


def test_the_data_loader_stopping_after_ctrl_c_is_a_warning(data, tmp_path, monkeypatch, capsys):
    def loader_dies(*args, **kwargs):
        signal.raise_signal(signal.SIGINT)  # a first Ctrl-C: the run stops at the step boundary
        raise RuntimeError("DataLoader worker (pid 7) is killed by signal: Interrupt")

    monkeypatch.setattr(T, "train_one_epoch", loader_dies)
    lines: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        train(micro_config(), out_dir=tmp_path / "run", datasets=data, resume=False, log=lines.append)
    line = "warning: the data loader stopped after Ctrl-C (RuntimeError: DataLoader worker (pid 7) is killed by signal: Interrupt)"
    assert line in lines
    assert f"[rank 1] {line}" in _shown_on_rank_1(lines, capsys)
    assert any(x.startswith("interrupted after global step 0: ") for x in lines)  # the checkpoint of step 0


def test_a_stop_at_once_is_a_warning(data, tmp_path, monkeypatch, capsys):
    def second_ctrl_c(*args, **kwargs):
        raise KeyboardInterrupt  # what a second Ctrl-C raises mid-step

    monkeypatch.setattr(T, "train_one_epoch", second_ctrl_c)
    lines: list[str] = []
    with pytest.raises(KeyboardInterrupt):
        train(micro_config(), out_dir=tmp_path / "run", datasets=data, resume=False, log=lines.append)
    line = "warning: stopped at once after global step 0: no checkpoint written"
    assert line in lines
    assert f"[rank 1] {line}" in _shown_on_rank_1(lines, capsys)
    assert not (tmp_path / "run" / "checkpoints").exists() or not os.listdir(tmp_path / "run" / "checkpoints")
