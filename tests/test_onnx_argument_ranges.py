"""deepfuse.onnx_export's argument ranges, checked before any export or onnxruntime work (no
graph is exported here): the runner's thread count and ``deepfuse export --batch-size`` at its
largest value."""

from __future__ import annotations

import pytest

import deepfuse.onnx_export as ox
from deepfuse.cli import main as cli_main
from deepfuse.errors import ArgumentError


@pytest.mark.parametrize("threads", [0, -1])
def test_runner_refuses_zero_or_negative_threads(tmp_path, threads):
    """``threads``: None or a positive integer; 0 (onnxruntime's "default") and negative counts are
    refused by name before the file is even loaded (here it is no graph at all)."""
    path = tmp_path / "m.onnx"
    path.write_bytes(b"not a graph")
    with pytest.raises(
        ArgumentError, match=rf"^OnnxDeepFuse: threads must be None or a positive integer, got {threads}$"
    ):
        ox.OnnxDeepFuse(path, threads=threads)


def test_export_command_takes_max_batch_itself(tmp_path, capsys):
    """``deepfuse export --batch-size`` takes 1..MAX_BATCH, both ends: MAX_BATCH passes the option
    checks and the command goes on to the weights (missing here: exit 1 naming WEIGHTS), while
    MAX_BATCH + 1 is a usage error (exit 2) naming --batch-size."""
    weights = tmp_path / "missing.safetensors"
    out = tmp_path / "m.onnx"
    assert cli_main(["export", str(weights), "--onnx", str(out), "--batch-size", str(ox.MAX_BATCH)]) == 1
    err = capsys.readouterr().err
    assert "WEIGHTS" in err and "--batch-size" not in err, err
    assert cli_main(["export", str(weights), "--onnx", str(out), "--batch-size", str(ox.MAX_BATCH + 1)]) == 2
    assert f"--batch-size: expected an integer 1..{ox.MAX_BATCH}, got {ox.MAX_BATCH + 1}" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []
