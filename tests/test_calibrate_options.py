"""``deepfuse calibrate`` passes its options through (calibrate.py): ``bins``, and the check of
the weights file it replaces when there is no ``out``."""

from __future__ import annotations

import pytest

import deepfuse as df
from deepfuse import calibrate as calib
from deepfuse.errors import OutputPathError


def test_calibrate_fits_with_the_bins_it_is_given(tmp_path, tiny_capture_gt):
    """``bins`` reaches the fit: the capture's 4 frames give each joint 4 (confidence, error)
    pairs, so ``bins=1`` makes one knot per joint, where the default (10, capped at 4 // 2 = 2
    groups) makes two (ConfidenceCalibration.fit: groups of equal size, at most pairs // 2)."""
    root, weights = tiny_capture_gt
    calib.calibrate_weights(weights, root, out=tmp_path / "b1.safetensors", split="all", bins=1, progress=False)
    one = df.load_model(tmp_path / "b1.safetensors", "cpu").confidence_calibration
    assert len(one.knots) == 21 and all(len(k) == 1 for k in one.knots)
    calib.calibrate_weights(weights, root, out=tmp_path / "b10.safetensors", split="all", progress=False)
    ten = df.load_model(tmp_path / "b10.safetensors", "cpu").confidence_calibration
    assert all(len(k) == 2 for k in ten.knots)


def test_without_out_the_weights_file_itself_is_checked_before_loading(tmp_path, monkeypatch):
    """With no ``out`` the calibrated weights replace WEIGHTS, so WEIGHTS must be a file that can be
    replaced: a folder named ``w.safetensors`` is an OutputPathError naming ``weights``, raised
    before the weights load (not after predicting every frame)."""

    def loaded(*a, **k):
        raise AssertionError("the weights were loaded")

    monkeypatch.setattr(calib, "load_models", loaded)
    (tmp_path / "w.safetensors").mkdir()
    (tmp_path / "data").mkdir()
    with pytest.raises(OutputPathError, match=r"^weights: .*w\.safetensors is a folder, not a file"):
        calib.calibrate_weights(tmp_path / "w.safetensors", tmp_path / "data")
