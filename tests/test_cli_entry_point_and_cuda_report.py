"""The ``deepfuse`` entry point and the CUDA line of ``deepfuse --info`` (python/deepfuse/cli.py).

``main()`` without arguments reads the command line from ``sys.argv[1:]`` (what the console
script calls): ``deepfuse --version`` prints the version and exits 0. The ``torch CUDA`` line
names the CUDA version of the PyTorch build, or "none (a CPU build)" where it has none, and the
CUDA devices by name, or "none available" (PyTorch's CUDA queries are replaced by fakes here).
"""

from __future__ import annotations

import sys

import pytest

import deepfuse
from deepfuse.cli import main

torch = pytest.importorskip("torch")


def test_main_without_arguments_reads_sys_argv(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["deepfuse", "--version"])
    assert main() == 0
    assert capsys.readouterr().out.strip() == deepfuse.__version__


def _cuda_line(capsys) -> str:
    assert main(["--info"]) == 0
    return next(line for line in capsys.readouterr().out.splitlines() if line.startswith("torch CUDA: "))


def test_a_cpu_build_says_so_and_lists_no_device(monkeypatch, capsys):
    monkeypatch.setattr(torch.version, "cuda", None)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert _cuda_line(capsys) == "torch CUDA: none (a CPU build); devices: none available"


def test_a_cuda_build_names_its_version_and_devices(monkeypatch, capsys):
    monkeypatch.setattr(torch.version, "cuda", "12.4")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda i: f"GPU{i}")
    assert _cuda_line(capsys) == "torch CUDA: 12.4; devices: GPU0, GPU1"
