"""Human3.6M protocol splits and per-action tables (h36m_protocols.py).

Every expected value is counted or computed by hand from the module docstring (docs/data.md):
protocol 1 tests S11 with PA-MPJPE, protocol 2 tests S9 + S11 with MPJPE, test frames every 64th.
"""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import h36m_protocols as H


def _poses(n: int, offset=(3.0, 4.0, 0.0)):
    """(gt, pred) of n random (17, 3) poses, pred = gt shifted by ``offset`` mm: MPJPE |offset|
    (5 mm for (3, 4, 0)) on every frame, PA-MPJPE 0 (the alignment removes a translation)."""
    gt = np.random.default_rng(7).normal(0.0, 300.0, (n, 17, 3))
    return gt, gt + np.asarray(offset)


def test_convert_frames_with_a_stride_stops_before_the_trials_end():
    """``stride`` keeps frames 0, s, 2s, ... below num_frames (0-based): a 10-frame trial has no frame 10."""
    np.testing.assert_array_equal(H.convert_frames(1, 10, stride=5), [0, 5])
    np.testing.assert_array_equal(H.convert_frames(1, 11, stride=5), [0, 5, 10])
    np.testing.assert_array_equal(H.convert_frames(11, 3, stride=1), [0, 1, 2])


def test_only_the_test_splits_are_test_splits():
    """``is_test_split`` is true for p1_test / p2_test only: the ``*_val`` splits are carved from the
    training subjects (training may validate on them), ``*_train`` are training frames."""
    assert H.is_test_split("p1_test") and H.is_test_split("protocol2-test")
    for name in ("p1_val", "p2_val", "p1_train", "p2_train"):
        assert not H.is_test_split(name), name


def test_subject_labels_in_an_object_array_are_read():
    """Subject labels held in an object array (a pandas column, a list-of-str loaded with
    allow_pickle) are read as ``"S11"`` labels, as are unicode arrays."""
    subj = np.array(["S11", "S9", "S11"], dtype=object)
    got = H.split_frame_mask("p1_test", subj, [0, 0, 64], 100)
    np.testing.assert_array_equal(got, [True, False, True])
    got2 = H.split_frame_mask("p2_test", subj, [0, 0, 63], 100)
    np.testing.assert_array_equal(got2, [True, True, False])


def _s9_photo_s11_walking():
    """Two test frames (frame 0): S9 "Photo 1" (tested in protocol 2 only) and S11 "Walking 1"
    (tested in both); pred = gt + (3, 4, 0) mm."""
    gt, pred = _poses(2)
    meta = {"subject": [9, 11], "sequence": ["Photo 1", "Walking 1"], "frame": [0, 0]}
    return pred, gt, meta


def test_protocol_tables_leave_out_protocols_without_test_frames():
    """Frames of S9 alone: protocol 1 (tests S11) has none, so only the p2 tables are returned."""
    gt, pred = _poses(2)
    meta = {"subject": [9, 9], "sequence": ["Photo 1", "Walking 1"], "frame": [0, 64]}
    tabs = H.protocol_tables({"stage2": pred}, gt, meta)["stage2"]
    assert sorted(tabs) == ["p2/h36m14", "p2/h36m17"]
    assert tabs["p2/h36m17"].num_frames == 2
    assert tabs["p2/h36m17"].all_frames == pytest.approx(5.0, rel=1e-12)


def test_format_tables_keeps_an_action_only_one_protocol_has():
    """An action with test frames in one column only (TakingPhoto: S9, which protocol 1 does not
    test) still gets its row, with "-" where a column has no frame; values one decimal, mm."""
    pred, gt, meta = _s9_photo_s11_walking()
    tables = H.protocol_tables({"stage2": pred}, gt, meta)
    text = H.format_tables(tables, "h36m17")
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]] for line in text.splitlines()
            if line.startswith("| ") and not line.startswith("| action")}  # fmt: skip
    # columns: P1 PA-MPJPE stage2 (a translation aligns away: 0), P2 MPJPE stage2 (|(3, 4, 0)| = 5)
    assert rows["TakingPhoto"] == ["-", "5.0"]
    assert rows["Walking"] == ["0.0", "5.0"]
    assert rows["frames"] == ["1", "2"]


@pytest.mark.parametrize("exclude", [False, True])
def test_format_tables_note_says_whether_damaged_trials_are_excluded(exclude):
    """The note under a table says what the table holds: damaged S9 trials included (default) or
    excluded (``exclude_damaged=True``), absolute or root-relative positions."""
    pred, gt, meta = _s9_photo_s11_walking()
    text = H.format_tables(H.protocol_tables({"stage2": pred}, gt, meta, exclude_damaged=exclude), "h36m17")
    assert f"damaged S9 trials {'excluded' if exclude else 'included'}" in text
    assert "absolute (world) positions" in text
    rel = H.format_tables(H.protocol_tables({"stage2": pred}, gt, meta, root_relative=True), "h36m17")
    assert "root-relative positions" in rel
