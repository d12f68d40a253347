"""deepfuse predict: a stride below 1 refused; tracked centring predicts in batches of one frame."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse.errors import ArgumentError
from deepfuse.predict import frame_indices


@pytest.mark.parametrize("stride", [0, -1])
def test_frame_indices_refuses_a_zero_or_negative_stride(stride):
    """A stride below 1 is an ArgumentError naming ``stride`` (0 would otherwise reach
    ``np.arange`` and fail with a bare ZeroDivisionError); 1 is the smallest valid stride."""
    with pytest.raises(ArgumentError, match="stride"):
        frame_indices(10, stride)
    np.testing.assert_array_equal(frame_indices(3, 1), [0, 1, 2])


def test_tracked_prediction_records_its_one_frame_batches(tmp_path):
    """Tracked centring predicts frame by frame (each centre is the previous estimate), so the
    summary records ``batch_size`` 1 whatever ``batch_size`` was asked for, and the voxeliser
    runs once per frame; hull centring keeps the batch size it was given."""
    from deepfuse.predict import predict_capture
    from test_predict import tiny_root, tiny_weights

    root, weights = tiny_root(tmp_path, frames=2), tiny_weights(tmp_path / "w.safetensors")
    s = predict_capture(weights, root, tmp_path / "t", center="tracked", batch_size=4, max_frames=2, progress=False)
    assert s["center"] == "tracked" and s["num_frames"] == 2
    assert s["batch_size"] == 1
    assert s["stages"]["voxelise"]["n"] == 2  # one batch per frame
    h = predict_capture(weights, root, tmp_path / "h", center="hull", batch_size=4, max_frames=2, progress=False)
    assert h["batch_size"] == 4 and h["stages"]["voxelise"]["n"] == 1
