"""``deepfuse --info`` on a machine without PyTorch (python/deepfuse/cli.py, environment_report):
run in-process with ``torch`` made unimportable (``sys.modules["torch"] = None``, as
tests/test_cli_missing_extras.py does in a subprocess), the report says PyTorch is not installed
and which extra installs it, and has no ``torch CUDA`` line at all (no attempt to import it, no
error line), while the always-present entries are still there. Exit status 0.
"""

from __future__ import annotations

import sys

import numpy as np

from deepfuse.cli import main


def test_info_without_torch_names_the_extra_and_has_no_cuda_line(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "torch", None)
    assert main(["--info"]) == 0
    out = capsys.readouterr().out
    lines = dict(line.split(": ", 1) for line in out.splitlines())
    assert lines["torch"] == "not installed (pip install 'deepfuse[train]')"
    assert "torch CUDA" not in lines, out
    assert lines["numpy"] == np.__version__
