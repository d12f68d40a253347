"""A command whose optional dependency is not installed says which extra to install, in one line
(exit 1), and writes nothing: ``deepfuse synth`` without SciPy used to end in a traceback,
``deepfuse doctor`` without PyAV reported an "internal error" per sequence and wrote its manifest,
and ``deepfuse reproduce`` wrote its state file before failing.

Each case runs the command line in a fresh interpreter in which the module is made unimportable
(``sys.modules[name] = None``: ``import name`` raises ModuleNotFoundError, ``find_spec`` finds
nothing), as on a machine where it was never installed."""

from __future__ import annotations

import subprocess
import sys

import pytest

from deepfuse.cli import CHECKED_UP_FRONT, COMMAND_EXTRAS, DISTRIBUTIONS, EXTRAS, missing_extra_message, missing_modules

RUN = "import sys; sys.modules[{name!r}] = None; from deepfuse.cli import main; sys.exit(main({argv!r}))"


def _run_without(module: str, argv: list[str]) -> subprocess.CompletedProcess:
    code = RUN.format(name=module, argv=[str(a) for a in argv])
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)


def _one_line(proc: subprocess.CompletedProcess) -> str:
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert "Traceback" not in proc.stderr, proc.stderr
    assert len(lines) == 1, proc.stderr
    return lines[0]


def test_synth_without_scipy_names_the_data_extra(tmp_path):
    out = tmp_path / "tc"
    proc = _run_without("scipy", ["synth", out, "--frames", "4"])
    assert proc.returncode == 1, proc.stderr
    assert _one_line(proc) == "deepfuse synth needs SciPy, which is not installed: pip install 'deepfuse[data]'"
    assert not out.exists()


def test_doctor_without_pyav_names_the_extra_and_writes_no_manifest(tmp_path):
    from deepfuse.synth import generate

    root = tmp_path / "tc"
    generate(root, subjects=(4,), sequences={4: ["walking2"]}, frames=4, seed=1, render_scale=0.125, progress=False)
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    proc = _run_without("av", ["doctor", root])
    assert proc.returncode == 1, proc.stderr
    assert _one_line(proc) == (
        "deepfuse doctor needs PyAV (video decoding), which is not installed: pip install 'deepfuse[data]'"
    )
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before  # no doctor_manifest.json


@pytest.mark.parametrize(("command", "module"), [("demo", "onnx"), ("reproduce", "rerun"), ("demo", "scipy")])
def test_whole_pipeline_commands_check_every_extra_before_writing(tmp_path, command, module):
    out = tmp_path / "run"
    argv = ["demo", "--quick", "--out", out] if command == "demo" else ["reproduce", out, "--tiny"]
    proc = _run_without(module, argv)
    assert proc.returncode == 1, proc.stderr
    assert _one_line(proc) == (
        f"deepfuse {command} needs {EXTRAS[module][0]}, which is not installed: pip install 'deepfuse[all]'"
    )
    assert not out.exists()


def test_export_hint_names_both_extras_it_needs():
    exc = ModuleNotFoundError("No module named 'onnxscript'", name="onnxscript")
    assert missing_extra_message("export", exc) == (
        "deepfuse export needs onnxscript (the ONNX exporter), which is not installed: pip install 'deepfuse[train,onnx]'"
    )
    exc = ModuleNotFoundError("No module named 'torch.nn'", name="torch.nn")
    assert missing_extra_message("train", exc) == (
        "deepfuse train needs PyTorch, which is not installed: pip install 'deepfuse[train]'"
    )
    assert missing_extra_message("train", ModuleNotFoundError("x", name="deepfuse.nothing")) is None


def test_every_extra_module_is_declared_in_pyproject():
    """Every module :data:`EXTRAS` maps to an extra is in that extra of ``pyproject.toml`` (by its
    distribution name), and the up-front check finds them all installed in the test environment."""
    import tomllib
    from pathlib import Path

    extras = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"][
        "optional-dependencies"
    ]
    for module, (_, extra) in EXTRAS.items():
        names = {req.split(">")[0].split("<")[0].split("=")[0].strip() for req in extras[extra]}
        assert DISTRIBUTIONS.get(module, module) in names, (module, extra, names)
    assert set(COMMAND_EXTRAS) >= set(CHECKED_UP_FRONT)
    assert missing_modules() == []
    assert missing_modules(["torch", "scipy"]) == []


def test_info_reports_versions_kernel_threads_and_missing_extras():
    """``deepfuse --info`` (for a bug report): one line per item, the optional dependencies that
    are missing named with the extra that installs them, exit 0 even then."""
    import importlib.metadata as md

    import numpy as np

    import deepfuse
    from deepfuse import _ext

    proc = _run_without("scipy", ["--info"])
    assert proc.returncode == 0 and proc.stderr == "", proc.stderr
    lines = dict(line.split(": ", 1) for line in proc.stdout.splitlines())
    assert lines["deepfuse"].startswith(f"{deepfuse.__version__} (")
    assert lines["core kernel"].startswith(f"{_ext.selected_kernel()} (supported here: ")
    assert lines["threads"].split(" ")[0].isdigit()
    assert lines["numpy"] == np.__version__
    assert lines["scipy"] == "not installed (pip install 'deepfuse[data]')"
    assert lines["torch"] == md.version("torch") and lines["rerun-sdk"] == md.version("rerun-sdk")
    assert lines["torch CUDA"]  # a CPU build or the CUDA version, and the devices


def test_info_names_the_thread_variable_when_set(monkeypatch, capsys):
    from deepfuse.cli import main

    monkeypatch.setenv("DEEPFUSE_NUM_THREADS", "3")
    assert main(["--info"]) == 0
    out = capsys.readouterr().out
    assert "\nthreads: 3 (DEEPFUSE_NUM_THREADS=3; " in out
