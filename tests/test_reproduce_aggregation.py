"""The reproduce command's Table 2 aggregation and report helpers
(reproduce.py), on hand-made run records; every expected number is worked out by hand."""

from __future__ import annotations

import json

import pytest

from deepfuse import reproduce as R
from deepfuse.errors import ArgumentError


def _table(p: int, actions: dict[str, tuple[float, int]], mean_of_actions: float, all_frames: float) -> dict:
    """A ``ProtocolTable.to_dict()`` as ``run_h36m`` stores it in ``result.json``."""
    return {"protocol": p, "metric": "pa_mpjpe" if p == 1 else "mpjpe", "subjects": ["S11"] if p == 1 else ["S9", "S11"],
            "actions": {a: {"value": v, "count": n} for a, (v, n) in actions.items()},
            "mean_of_actions": mean_of_actions, "all_frames": all_frames, "num_frames": sum(n for _, n in actions.values()),
            "root_relative": False, "exclude_damaged": False, "joints": "h36m17"}  # fmt: skip


def _h36m_rec(p: int, seed: int, actions, mean_of_actions, all_frames) -> dict:
    return {"protocol": p, "seed": seed, "weights": f"runs/h36m_p{p}/seed{seed}/w", "weights_kind": "best",
            "train_seconds": 10.0, "eval_seconds": 2.0, "steps": 3, "preset": f"paper_h36m_p{p}",
            "config": {"train.max_steps": 3}, "table": _table(p, actions, mean_of_actions, all_frames)}  # fmt: skip


def _part():
    """Protocol 2 run with seeds 1, 0, 2 (recorded out of order). Walking: 13, 10, 22 mm; TakingPhoto
    (seed 1 only): 7 mm. The rows' value is each seed's mean over actions (14, 10, 36), never its
    mean over all frames (25, 12, 33). The values are skewed so that a mean and a median differ."""
    runs = {1: _h36m_rec(2, 1, {"Walking": (13.0, 2), "TakingPhoto": (7.0, 1)}, 14.0, 25.0),
            0: _h36m_rec(2, 0, {"Walking": (10.0, 3)}, 10.0, 12.0),
            2: _h36m_rec(2, 2, {"Walking": (22.0, 4)}, 36.0, 33.0)}  # fmt: skip
    return {"runs": {1: {}, 2: runs}, "data": {}, "source": "synthetic"}


def test_table2_row_is_the_seeds_mean_over_actions_in_seed_order():
    """A Table 2 row aggregates each seed's ``mean_of_actions`` (the paper's "Average"), seeds in
    order: mean 20 (the median would be 14), spread 36 - 10 = 26, sample std 14 (deviations -10, -6,
    16: sqrt((100 + 36 + 256) / 2))."""
    row = R._h36m_row({"h36m": _part()}, 2)
    assert row["status"] == "run"
    assert row["seeds"] == [0, 1, 2] and row["per_seed"] == [10.0, 14.0, 36.0]
    assert row["mean"] == pytest.approx(20.0) and row["spread"] == pytest.approx(26.0)
    assert row["std"] == pytest.approx(14.0)
    assert row["seconds"] == pytest.approx(3 * 12.0)
    assert R._h36m_row({"h36m": _part()}, 1) == {"status": "not run"}  # protocol 1 has no run


def test_table2_per_action_mean_spread_and_seed_order():
    """Per action: mean over the seeds that have it (15, the median would be 13), spread = max - min
    (22 - 10 = 12, not a standard deviation), seeds in order with their values and frame counts; an
    action of one seed has spread 0."""
    acts = R._h36m_actions(_part())["p2"]["actions"]
    w = acts["Walking"]
    assert w["seeds"] == [0, 1, 2] and w["per_seed"] == [10.0, 13.0, 22.0] and w["frames"] == [3, 2, 4]
    assert w["mean"] == pytest.approx(15.0) and w["spread"] == pytest.approx(12.0)
    ph = acts["TakingPhoto"]
    assert ph["seeds"] == [1] and ph["per_seed"] == [7.0] and ph["spread"] == 0.0
    assert list(acts) == ["TakingPhoto", "Walking"]  # H36M_ACTIONS order, not the order first seen


def test_seeds_must_be_at_least_one():
    """``seeds`` counts the seeds: 0 (no run at all) and negative counts are ArgumentErrors."""
    assert R._seed_range(1) == (0,) and R._seed_range(3) == (0, 1, 2)
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ArgumentError, match="seeds"):
            R._seed_range(bad)


def _agg(mean, spread, seeds):
    return {"mean": mean, "spread": spread, "seeds": list(range(seeds))}


def test_seed_stats_leave_out_non_finite_values():
    """A seed whose value is missing or not finite (a diverged run) is listed but left out of the
    mean, spread and std: values 10, NaN, None, 14, 36 give mean 20 (not the median 14), spread 26,
    std 14 (ddof 1: sqrt((100 + 36 + 256) / 2))."""
    recs = [{"seed": k, "weights_kind": "final", "weights": f"w{k}"} for k in range(5)]
    st = R._seed_stats(recs, [10.0, float("nan"), None, 14.0, 36.0])
    assert st["seeds"] == [0, 1, 2, 3, 4] and st["per_seed"][0] == 10.0 and st["per_seed"][2] is None
    assert st["mean"] == pytest.approx(20.0) and st["spread"] == pytest.approx(26.0)
    assert st["std"] == pytest.approx(14.0)


def test_an_ordering_needs_a_strict_gap_and_two_seeds_on_both_sides():
    """``a < b`` holds only for a strictly lower mean (equal means do not hold); a row with one seed
    on either side leaves "beyond the spread" undecided (None), whatever the other row has."""
    rows = {"a": _agg(30.0, 1.0, 2), "b": _agg(30.0, 1.0, 2), "c": _agg(35.0, 0.0, 1)}
    tie = R._less(rows, "a", "b")
    assert tie["diff"] == 0.0 and tie["holds"] is False and tie["beyond_spread"] is False
    mixed = R._less(rows, "a", "c")
    assert mixed["holds"] is True and mixed["seeds"] == 1 and mixed["beyond_spread"] is None


def test_a_claim_is_reproduced_only_if_every_ordering_holds():
    """The claim "soft < hard < FC" with soft < hard holding (30 < 40) but hard < FC failing (40 > 35) is not
    reproduced; with one ordering undecided (FC run with one seed) the whole claim's
    beyond-the-spread verdict is undecided (None), not the other ordering's."""
    rows = {"t5_soft": _agg(30.0, 1.0, 2), "t5_hard": _agg(40.0, 1.0, 2), "t5_fc": _agg(35.0, 1.0, 2)}
    (claim,) = [o for o in R._orderings(rows) if o["claim"].startswith("soft < hard")]
    assert [c["holds"] for c in claim["checks"]] == [True, False]
    assert claim["reproduced"] is False and claim["beyond_spread"] is False
    rows["t5_fc"] = _agg(50.0, 0.0, 1)
    (claim,) = [o for o in R._orderings(rows) if o["claim"].startswith("soft < hard")]
    assert [c["beyond_spread"] for c in claim["checks"]] == [True, None]
    assert claim["reproduced"] is True and claim["beyond_spread"] is None


def _rec(seed: int, value: float) -> dict:
    return {"seed": seed, "weights_kind": "best", "weights": f"w{seed}", "train_seconds": 1.0, "eval_seconds": 1.0,
            "result": {"hull": {"stage2_tc21": value}}}  # fmt: skip


def test_report_compares_each_pair_of_table_rows_once_and_never_a_row_with_itself():
    """Within Tables 3, 5, 6 every pair of rows with a value is compared once, in report order
    (t3_vision before t3_fusion): 2 rows give exactly one comparison, t3_fusion 31 vs t3_vision 40.5."""
    rows = [r for r in R.ROWS if r.key in ("t3_vision", "t3_fusion")]
    runs = {"fusion": {0: _rec(0, 30.0), 1: _rec(1, 32.0)}, "vision": {0: _rec(0, 40.0), 1: _rec(1, 41.0)}}
    rep = R.build_report(R.Settings.tiny(), rows, runs, {}, {"h36m": None}, 0.0)
    pairs = [(c["a"], c["b"]) for c in rep["comparisons"]]
    assert pairs == [("t3_vision", "t3_fusion")]
    (c,) = rep["comparisons"]
    # diff = b's mean - a's; spread = the larger seed spread of the two rows (fusion 32 - 30, vision 41 - 40)
    assert c["diff"] == pytest.approx(31.0 - 40.5) and c["holds"] is False and c["spread"] == pytest.approx(2.0)


@pytest.mark.parametrize("keys", [("settings",), ("rows",), ()])
def test_a_folder_with_some_other_report_json_is_not_written_into(tmp_path, keys):
    """OUT made before the state file existed counts as a reproduction's only when its
    ``report.json`` has both ``settings`` and ``rows``; a report.json with one of them (another
    tool's report) is someone's folder: check_out refuses it and leaves it as it was."""
    from deepfuse.demo import OutFolderError

    out = tmp_path / "out"
    out.mkdir()
    (out / "report.json").write_text(json.dumps({k: [] for k in keys}))
    with pytest.raises(OutFolderError, match="not empty"):
        R.check_out(out)
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]
    (out / "report.json").write_text('{"settings": {}, "rows": []}')
    assert R.check_out(out) == out


def test_numbers_give_mm_per_stage_and_frame_counts_per_part():
    """``_numbers``: MPJPE (mm) per stage and joint set, per full/partial part for tc21, and the
    stage-2 frame count of each part (a count, not an error); a missing row is None / 0 frames."""
    from types import SimpleNamespace as NS

    vals = {("stage1", "tc21"): 40.0, ("stage2", "tc21"): 30.0, ("stage2", "tc16"): 28.0}
    parts = {"stage2": {"full": NS(value=25.0, count=7), "partial": NS(value=45.0, count=3)},
             "stage1": {"full": NS(value=35.0, count=7)}}  # fmt: skip
    res = NS(get=lambda st, js: NS(value=vals[(st, js)]) if (st, js) in vals else None,
             groups=lambda kind, st, js: parts.get(st, {}) if kind == "partial" and js == "tc21" else {})  # fmt: skip
    got = R._numbers(res)
    assert got["stage2_tc21"] == 30.0 and got["stage2_tc16"] == 28.0 and got["stage1_tc16"] is None
    assert got["stage2_full_tc21"] == 25.0 and got["stage2_partial_tc21"] == 45.0
    assert got["stage1_partial_tc21"] is None and got["grid_centre_tc21"] is None
    assert got["frames_full"] == 7 and got["frames_partial"] == 3


def test_prepare_data_counts_the_test_frames_the_evaluation_takes(tmp_path, monkeypatch):
    """``evaluated_frames`` / ``evaluated_partial`` count the test frames the tables are computed
    on, every ``eval_stride``-th frame (6 in the tiny settings), not the ``variant_stride``-th
    (12) of the cheaper variant rows: frames 0..23 with every odd frame partial give frames 0, 6,
    12, 18 evaluated (4), of which none is partial; frames 0..23 with every third frame partial
    give 4 evaluated, all partial (0, 6, 12, 18 are multiples of 3)."""
    import numpy as np

    from deepfuse import synth

    s = R.Settings.tiny()
    assert (s.eval_stride, s.variant_stride) == (6, 12)
    frames = np.arange(24)
    monkeypatch.setattr(synth, "generate", lambda *a, **k: None)  # no data is made or converted here
    monkeypatch.setattr(R, "_convert_all", lambda root, shards: None)
    for partial, want_partial in ((frames % 2 == 1, 0), (frames % 3 == 0, 4)):
        counts = {"train_frames": 10, "test_frames": 24, "test_partial": int(partial.sum()),
                  "test_partial_share": float(partial.mean()), "frames": frames, "partial": partial}  # fmt: skip
        monkeypatch.setattr(R, "_data_counts", lambda shards, c=counts: c)
        out = tmp_path / f"out{want_partial}"
        rec = R.prepare_data(s, out, 0, lambda msg: None)
        assert rec["evaluated_frames"] == 4 and rec["evaluated_partial"] == want_partial
        assert rec["shards"] == str(out / "data" / "seed0" / "shards")
