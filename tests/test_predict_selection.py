"""deepfuse predict: which cameras render, which trials and frames it reads, and scoring with a stride."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from deepfuse.errors import ArgumentError
from deepfuse.predict import H36MSequenceView, render_cameras


def test_render_cameras_turns_one_based_numbers_into_indices():
    """--render-cameras takes 1-based camera numbers and returns 0-based indices (camera 1 is
    index 0; camera K, the last, is index K - 1, and K + 1 is out of range)."""
    assert render_cameras([1, 3], 4) == [0, 2]
    assert render_cameras([4], 4) == [3]
    with pytest.raises(ArgumentError, match="1..4"):
        render_cameras([5], 4)
    with pytest.raises(ArgumentError):
        render_cameras([0], 4)
    # the default: up to 4 cameras spread evenly over the K, first and last included
    assert render_cameras(None, 8) == [0, 2, 5, 7]
    assert render_cameras(None, 2) == [0, 1]


def _h36m_view(num_frames: int):
    """A Human3.6M trial view over a fake dataset whose record(f) exists for f < num_frames only."""
    reads: list[int] = []

    def record(subject, name, f):
        if not 0 <= f < num_frames:
            raise IndexError(f"frame {f} of {num_frames}")
        reads.append(f)
        return SimpleNamespace(mattes=np.full((1, 2, 2), f, np.uint8))

    ds = SimpleNamespace(calibration={1: {"c0": "cam0"}}, _channels=lambda seq: ["c0"],
                         num_frames=lambda s, n: num_frames, record=record, issues=[])  # fmt: skip
    seq = SimpleNamespace(subject=1, name="Walking 1", label="S1/Walking 1", pose_path=None)
    return H36MSequenceView(ds, seq), reads


def test_h36m_view_iterates_at_most_the_frames_the_trial_has():
    """H36MSequenceView.iter_mattes(start, stop) stops at the trial's last frame when ``stop`` is
    past it (as TCSequence.iter_mattes does), rather than reading frames that do not exist."""
    view, reads = _h36m_view(3)
    assert view.sequence == "Walking_1" and view.matte_cameras == ["cam0"]
    frames = [int(m[0, 0, 0]) for m in view.iter_mattes(0, 10)]
    assert frames == [0, 1, 2] and reads == [0, 1, 2]
    assert [int(m[0, 0, 0]) for m in view.iter_mattes(1, 2)] == [1]
    assert [int(m[0, 0, 0]) for m in view.iter_mattes()] == [0, 1, 2]


def test_select_sequences_matches_sequence_names_in_any_case():
    """Sequence names given by the user are matched case-insensitively against the reader's
    lower-case names (``Walking2`` selects ``walking2``); subjects are matched as integers."""
    from deepfuse.predict import select_sequences

    tc = SimpleNamespace(root="root", sequences=lambda: [(1, "walking2"), (2, "walking2"), (2, "acting1")])
    assert select_sequences(tc, sequences=["Walking2"]) == [(1, "walking2"), (2, "walking2")]
    assert select_sequences(tc, subjects=["2"], sequences=("ACTING1",)) == [(2, "acting1")]


def test_score_with_a_stride_compares_each_predicted_frame_with_its_own_ground_truth(tmp_path):
    """predict_capture(stride=2, score=True) scores the prediction of frame f against the ground
    truth of frame f (frames 0, 2, 4, 6), not against the first N ground-truth frames: the
    reported MPJPE is the mean joint distance between the written track and the Vicon joints of
    the written frame indices."""
    from deepfuse.data import TotalCapture
    from deepfuse.outputs import read_npz
    from deepfuse.predict import predict_capture
    from test_predict import tiny_root, tiny_weights

    root = tiny_root(tmp_path, keep_vicon=True)
    weights = tiny_weights(tmp_path / "w.safetensors")
    s = predict_capture(weights, root, tmp_path / "out", stride=2, score=True)
    t = read_npz(tmp_path / "out" / "S4_walking2.npz")
    assert t.frames.tolist() == [0, 2, 4, 6]
    gt = TotalCapture(root).open(4, "walking2").joints
    err = np.linalg.norm(t.joints - gt[t.frames], axis=-1)
    assert s["score"]["stats"]["mpjpe_mm"] == pytest.approx(err.mean(), rel=1e-9)
    # the reference is sensitive to the frame pairing: the first four frames give another mean
    assert abs(np.linalg.norm(t.joints - gt[:4], axis=-1).mean() - err.mean()) > 1e-3
