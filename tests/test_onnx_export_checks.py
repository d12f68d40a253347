"""Tests of deepfuse.onnx_export: the batch-size limit's upper end, and the
export's check (two batch sizes for a dynamic batch, inputs with a missing IMU, a NaN output
refused)."""

from __future__ import annotations

import numpy as np
import pytest

import deepfuse.onnx_export as ox
from deepfuse.errors import ArgumentError
from test_onnx_export import tiny_model


class _Reached(Exception):
    """Raised in place of the export work: the arguments passed the checks."""


def test_batch_size_limit_includes_max_batch(tmp_path, monkeypatch):
    """export_onnx: batch_size 1..MAX_BATCH, both ends included (MAX_BATCH + 1 is an
    ArgumentError); the export work itself is replaced, the limit alone is checked."""

    def reached(model):
        raise _Reached

    monkeypatch.setattr(ox, "_exportable_copy", reached)
    net = tiny_model(0)
    for b in (1, ox.MAX_BATCH):
        with pytest.raises(_Reached):
            ox.export_onnx(net, tmp_path / "m.onnx", batch_size=b, dynamic_batch=False)
    with pytest.raises(ArgumentError, match="batch_size"):
        ox.export_onnx(net, tmp_path / "m.onnx", batch_size=ox.MAX_BATCH + 1, dynamic_batch=False)


def test_check_runs_two_batches_with_a_missing_imu_and_refuses_nan(tmp_path, monkeypatch):
    """export_onnx's check (module docstring): with a dynamic batch it runs onnxruntime at two
    batch sizes (batch_size and batch_size + 2), on inputs whose first sample misses its last IMU
    (a zero direction row); a NaN in an output at the second batch fails it ("NaN fails too"),
    and no file is written."""
    seen: list[tuple[int, np.ndarray]] = []
    real_inputs = ox._example_inputs

    def recording(cfg, batch, seed):
        args = real_inputs(cfg, batch, seed)
        if seed >= 1:  # the check's inputs (seed 0 is the trace's)
            seen.append((batch, args[1].numpy().copy()))
        return args

    real_call = ox.OnnxDeepFuse.__call__

    def nan_at_batch_3(self, mcv, bone_dirs=None):
        out = real_call(self, mcv, bone_dirs)
        if np.shape(mcv)[0] == 3:
            out["j2"] = out["j2"].copy()
            out["j2"][0, 0, 0] = np.nan
        return out

    monkeypatch.setattr(ox, "_example_inputs", recording)
    monkeypatch.setattr(ox.OnnxDeepFuse, "__call__", nan_at_batch_3)
    out = tmp_path / "m.onnx"
    with pytest.raises(ox.OnnxExportError, match="'j2' at batch 3"):
        ox.export_onnx(tiny_model(1), out, batch_size=1, heatmaps=False)
    assert not out.exists()
    assert [b for b, _ in seen] == [1, 3]
    for _, dirs in seen:
        norms = np.linalg.norm(dirs, axis=-1)
        assert norms[0, -1] == 0.0
        np.testing.assert_allclose(np.delete(norms.reshape(-1), dirs.shape[1] - 1), 1.0, atol=1e-6)
