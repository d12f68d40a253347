"""benchmarks/gpu_check.py, the first script to run when a GPU is lent, runs as a whole on the
CPU (``--quick``), and without a GPU its full mode stops at once with exit status 2.

It had failed at its training step in every mode (validation on the test shards without saying
so) and again at its inference step (a 5-tuple unpacked into 4), unnoticed because nothing ran it.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
GPU_CHECK = ROOT / "benchmarks" / "gpu_check.py"


def _run(*args: str, timeout: float = 900) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(GPU_CHECK), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=ROOT)  # fmt: skip


@pytest.mark.skipif(torch.cuda.is_available(), reason="the full check would run on the GPU")
def test_gpu_check_without_a_gpu_says_so_and_exits_2():
    r = _run()
    assert r.returncode == 2, r.stdout + r.stderr
    assert "no CUDA GPU present" in r.stdout and "--quick" in r.stdout


def test_gpu_check_quick_runs_every_step(tmp_path):
    r = _run("--quick", "--model", "small", "--out", str(tmp_path / "out"))
    out = r.stdout
    assert r.returncode == 0, out + r.stderr
    for line in ("machine:", "[1] ", "[2] shards:", "[3] training:", "val MPJPE (hull-centred test frames)",
                 "[4] inference input:", "end to end", "done in"):  # fmt: skip
        assert line in out, (line, out)
    assert (tmp_path / "out" / "train" / "model.safetensors").is_file()
