"""deepfuse.metrics at its edges: Procrustes alignment at extreme magnitudes, joint-set and
root-joint checks, batches and records of different joint counts, the spellings of the
``seen``/``partial`` metadata, the fixed order of report groups, and what the tables hold.

Every expected value is hand-computed (worked out in the docstrings) or follows from the
documented contract of deepfuse.metrics.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deepfuse import metrics as M
from deepfuse.errors import ArgumentError, ShapeError


def _gt(n=4, j=5, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, j, 3)) * 300.0 + np.array([100.0, -200.0, 900.0])


# -- procrustes_align ------------------------------------------------------------------------------


@pytest.mark.parametrize("size", [1e-160, 1e170])
def test_pa_recovers_a_similarity_of_poses_at_extreme_magnitudes(size):
    """Both poses ``size`` x a real pose: the products of the fit would underflow (1e-160:
    ~1e-315, the variance then reads as degenerate and s = 0) or overflow (1e170: ~1e340), so the
    fit runs on both poses divided by one factor. The similarity pred = 0.7 R gt + t must still be
    undone exactly: s = 1 / 0.7 and the aligned prediction is gt (error ~0 relative to size)."""
    rng = np.random.default_rng(3)
    g = rng.normal(size=(2, 6, 3)) * 400.0
    rot = Rotation.random(2, random_state=4).as_matrix()
    p = 0.7 * np.einsum("nik,njk->nji", rot, g) + np.array([30.0, -40.0, 50.0])
    aligned, s, r_hat, _ = M.procrustes_align(p * size, g * size, return_transform=True)
    np.testing.assert_allclose(s, 1 / 0.7, rtol=1e-9)
    np.testing.assert_allclose(r_hat, np.transpose(rot, (0, 2, 1)), atol=1e-9)
    np.testing.assert_allclose(aligned / size, g, atol=1e-8)
    assert float(M.pa_mpjpe(p * size, g * size).max()) / size < 1e-8


def test_pa_of_poses_without_joints_is_a_shape_error():
    """(N, 0, 3) poses have no centroid to align: a ShapeError naming the joint count, not NaNs
    from a mean over nothing."""
    empty = np.zeros((2, 0, 3))
    with pytest.raises(ShapeError, match="at least one joint"):
        M.procrustes_align(empty, empty)


# -- JointSet and joint-set resolution ------------------------------------------------------------


def test_joint_set_refuses_negative_indices_and_repeated_names():
    """A negative index would silently pick a joint from the end (numpy indexing) and repeated
    names would merge two joints' per-joint rows: both are ArgumentErrors at construction."""
    with pytest.raises(ArgumentError, match=">= 0"):
        M.JointSet("x", (-1, 0), ("a", "b"))
    with pytest.raises(ArgumentError, match="names must be distinct"):
        M.JointSet("x", (0, 1), ("a", "a"))


def test_joint_set_index_equal_to_the_joint_count_is_a_shape_error():
    """Arrays of 5 joints have indices 0..4: a JointSet holding index 5 is a ShapeError naming the
    set and the index (not a numpy IndexError from the selection)."""
    gt = _gt(j=5)
    with pytest.raises(ShapeError, match=r"joint set 'x': index 5 out of range for arrays with 5 joints"):
        M.evaluate_predictions({"m": gt}, gt, None, joint_sets=[M.JointSet("x", (0, 5), ("a", "b"))])


# -- Evaluator inputs -----------------------------------------------------------------------------


def test_root_joint_other_than_zero_is_the_root_of_both_poses():
    """root_joint=2: both poses are translated so that joint 2 is at the origin. A prediction
    equal to gt except that joint 2 alone is moved by (30, 40, 0) (|d| = 50 mm) has, root-relative,
    every *other* joint off by -d: per-joint MPJPE 50 mm on the 4 other joints and 0 on joint 2,
    mean 4 * 50 / 5 = 40 mm (absolute MPJPE would be 50 / 5 = 10 mm)."""
    gt = _gt(j=5)
    pred = gt.copy()
    pred[:, 2] += np.array([30.0, 40.0, 0.0])
    r = M.evaluate_predictions({"m": pred}, gt, None, root_joint=2)
    assert r.value("m", "all") == pytest.approx(40.0, rel=1e-12)
    assert r.value("m", "all", "mpjpe", "joint", "j2") == pytest.approx(0.0, abs=1e-9)
    assert r.value("m", "all", "mpjpe", "joint", "j0") == pytest.approx(50.0, rel=1e-12)
    assert M.evaluate_predictions({"m": pred}, gt, None).value("m", "all") == pytest.approx(10.0, rel=1e-12)


def test_root_joint_equal_to_the_joint_count_is_a_shape_error():
    """root_joint is a joint index: with 5 joints, 5 is out of range (ShapeError naming it)."""
    gt = _gt(j=5)
    with pytest.raises(ShapeError, match="root_joint: 5 out of range for 5 joints"):
        M.evaluate_predictions({"m": gt}, gt, None, root_joint=5)


def test_later_batches_must_keep_the_joint_count():
    """An Evaluator fixed to 5 joints by its first batch refuses a batch of 6 (the joint sets
    would silently evaluate the first 5) with a ShapeError naming both counts."""
    ev = M.Evaluator()
    ev.add({"m": _gt(j=5)}, _gt(j=5))
    wider = _gt(j=6)
    with pytest.raises(ShapeError, match="gt: 6 joints, earlier batches had 5"):
        ev.add({"m": wider}, wider)


def test_records_of_different_joint_counts_are_a_shape_error():
    """add_records with one 5-joint and one 4-joint record: a ShapeError naming both shapes
    (not numpy's bare ValueError from stacking)."""
    g5, g4 = _gt(n=1, j=5)[0], _gt(n=1, j=4)[0]
    recs = [{"gt": g5, "predictions": {"m": g5}}, {"gt": g4, "predictions": {"m": g4}}]
    with pytest.raises(ShapeError, match=r"ground-truth shapes differ: \[\(4, 3\), \(5, 3\)\]"):
        M.Evaluator().add_records(recs)


# -- metadata spellings and group order -----------------------------------------------------------


def test_seen_and_partial_as_words_and_yes_no():
    """``seen`` may be given as the words "seen"/"unseen" and ``partial`` as "full"/"partial" or
    "yes"/"no" (any case): 3 frames "seen", 1 "unseen" and partial yes, no, YES, no must give
    groups seen 3 / unseen 1 and partial 2 / full 2; an integer other than 0/1 is no boolean."""
    gt = _gt(n=4)
    meta = {"seen": ["seen", "unseen", "Seen", "seen"], "partial": ["yes", "no", "YES", "no"]}
    r = M.evaluate_predictions({"m": gt}, gt, meta)
    assert {g: row.count for g, row in r.groups("seen", "m").items()} == {"seen": 3, "unseen": 1}
    assert {g: row.count for g, row in r.groups("partial", "m").items()} == {"full": 2, "partial": 2}
    with pytest.raises(ArgumentError, match=r"meta\['partial'\]: expected a boolean, got 2"):
        M.evaluate_predictions({"m": gt}, gt, {"partial": 2})


def test_totalcapture_default_seen_subjects_are_s1_to_s3():
    """TotalCapture trains on S1, S2 and S3: with dataset="totalcapture" and no ``seen`` field,
    frames of S1, S2, S3 are seen and S4, S5 unseen (3 seen frames, 2 unseen)."""
    meta = {"subject": ["S1", "S2", "S3", "S4", "S5"]}
    tc = _gt(n=5, j=21)
    r = M.evaluate_predictions({"m": tc}, tc, meta, dataset="totalcapture")
    assert {g: row.count for g, row in r.groups("seen", "m").items()} == {"seen": 3, "unseen": 2}


def test_group_report_order_full_before_partial_and_seen_before_unseen():
    """Report order is fixed: ``full`` before ``partial`` whatever comes first in the data, and in
    ``seen_action`` every seen action before every unseen one (then natural order)."""
    gt = _gt(n=4, j=21)
    meta = {"partial": [True, False, True, False], "seen": [False, True, False, True],
            "sequence": ["acting1", "walking2", "acting1", "acting1"]}  # fmt: skip
    r = M.evaluate_predictions({"m": gt}, gt, meta)
    assert list(r.groups("partial", "m")) == ["full", "partial"]
    assert list(r.groups("seen", "m")) == ["seen", "unseen"]
    assert list(r.groups("seen_action", "m")) == ["seen/acting", "seen/walking", "unseen/acting"]


def test_camera_subsets_are_listed_in_natural_order():
    """meta["camera_subsets"] sorts names with numbers by value: cam1, cam2, cam10 (plain string
    order would put cam10 before cam2)."""
    gt = _gt(n=4)
    r = M.evaluate_predictions({"m": gt}, gt, {"camera_subset": ["cam10", "cam2", "cam1", "cam2"]})
    assert r.meta["camera_subsets"] == ["cam1", "cam2", "cam10"]


def test_a_row_with_count_zero_reads_back():
    """``count`` is a non-negative integer (a group with no finite value may have 0 frames):
    a table holding count 0 reads back with count 0."""
    d = {"columns": list(M.RESULT_COLUMNS), "rows": [["m", "all", "mpjpe", "overall", "all", None, 0]]}
    (row,) = M.Results.from_dict(d).rows
    assert row.count == 0 and row.value is None


def test_table_has_no_mean_over_actions_section_without_actions():
    """The "Mean over actions" table is only written where actions are known: frames with no
    sequence or action give the overall table alone, with actions the section appears."""
    gt = _gt(n=4)
    plain = M.format_table(M.evaluate_predictions({"m": gt + 1.0}, gt, None))
    assert "### Overall" in plain and "Mean over actions" not in plain
    acted = M.format_table(M.evaluate_predictions({"m": gt + 1.0}, gt, {"sequence": "walking1"}))
    assert "### Mean over actions (unweighted)" in acted
