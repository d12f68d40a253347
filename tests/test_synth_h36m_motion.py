"""Tests of the synthetic Human3.6M archive (deepfuse.synth.h36m): the 60 Hz -> 50 Hz
resampling, the end of a trial, and the damaged S9 trials' horizontal ground-truth shift.

The pose files are read with cdflib (not deepfuse's reader); expected values are hand-computed
from the module docstring (linear interpolation at 50 Hz, a shift of DAMAGE_SHIFT_MM in world x
and y from the middle frame on).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deepfuse.synth import h36m as sh
from reference import h36m_calibration_dir

SHARED = h36m_calibration_dir()
pytestmark = pytest.mark.skipif(
    not ((SHARED / "camera-parameters.json").is_file() and (SHARED / "cameras.h5").is_file()),
    reason="real H36M cameras not found",
)


def _poses(path: Path) -> np.ndarray:
    """(N, 32, 3) world mm from a D3_Positions .cdf, read with cdflib."""
    import cdflib

    pose = np.asarray(cdflib.CDF(str(path)).varget("Pose"))
    return pose.reshape(-1, 32, 3)


def test_resampling_is_linear_interpolation_from_60_to_50_hz():
    """_resample: (M, ...) samples at the studio's 60 Hz -> n samples at Human3.6M's 50 Hz by
    linear interpolation in time: 50 Hz frame k is at 60 Hz frame 1.2 k, so a ramp of 10 per
    60 Hz frame becomes 12 per 50 Hz frame (any trailing shape)."""
    assert sh.FPS == 50.0
    ramp = 10.0 * np.arange(13)
    np.testing.assert_allclose(sh._resample(ramp, 11), 12.0 * np.arange(11), atol=1e-12)
    arr = np.stack([ramp, -ramp], axis=1)[:, None, :]  # (13, 1, 2)
    out = sh._resample(arr, 11)
    assert out.shape == (11, 1, 2)
    np.testing.assert_allclose(out[:, 0, 0], 12.0 * np.arange(11), atol=1e-12)
    np.testing.assert_allclose(out[:, 0, 1], -12.0 * np.arange(11), atol=1e-12)


def test_a_walking_trial_keeps_its_pace_to_the_last_frame(tmp_path):
    """The studio motion covers the whole trial: in a walking trial, the hips' last 50 Hz step is
    about as long as the ones before it (the motion is not clamped at its last studio frame)."""
    n = 11
    root = sh.generate_h36m(tmp_path / "a", subjects=(1,), actions=("Walking",), frames=n, seed=0,
                            render_scale=0.05, calibration=SHARED, progress=False)  # fmt: skip
    for name in ("Walking 1", "Walking"):
        hips = _poses(root / "S1" / "MyPoseFeatures" / "D3_Positions" / f"{name}.cdf")[:, 0, :2]
        assert hips.shape == (n, 2)
        steps = np.linalg.norm(np.diff(hips, axis=0), axis=1)
        assert steps[-2] > 1.0, name  # it moves
        assert 0.7 < steps[-1] / steps[-2] < 1.4, (name, steps)


def test_damaged_trial_is_shifted_horizontally_from_the_middle_frame(tmp_path, monkeypatch):
    """S9 "SittingDown 1" (KNOWN_DEFECTS "shifted_gt"): its pose file is the undamaged trial's
    joints moved by DAMAGE_SHIFT_MM in world x and y (not z) from frame n // 2 on, and unchanged
    before (the undamaged trial: the same archive with the defect removed)."""
    n = 6
    kw = dict(subjects=(9,), actions=("SittingDown",), frames=n, seed=1, render_scale=0.05, calibration=SHARED,
              progress=False)  # fmt: skip
    damaged = sh.generate_h36m(tmp_path / "damaged", **kw)
    monkeypatch.setitem(sh.KNOWN_DEFECTS, (9, "SittingDown 1"), ())
    clean = sh.generate_h36m(tmp_path / "clean", **kw)
    rel = Path("S9") / "MyPoseFeatures" / "D3_Positions" / "SittingDown 1.cdf"
    d, c = _poses(damaged / rel), _poses(clean / rel)
    assert d.shape == c.shape == (n, 32, 3)
    want = np.zeros((n, 32, 3))
    want[n // 2 :, :, 0] = sh.DAMAGE_SHIFT_MM[0]
    want[n // 2 :, :, 1] = sh.DAMAGE_SHIFT_MM[1]
    np.testing.assert_allclose(d - c, want, atol=1e-9)
