"""deepfuse.evaluation's option parsing, frame capping and report helpers,
on hand-made inputs (expected values worked out by hand from the docstrings)."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from deepfuse import evaluation as E
from deepfuse.errors import ArgumentError


def test_centre_modes_are_canonical_and_listed_once():
    """``gt-bbox`` is ``gt_bbox``, ``tracked`` is ``previous``, a mode given twice (also under its
    other name) is evaluated once, in the order first given."""
    assert E.parse_center_modes("gt, hull,GT,tracked,gt-bbox,previous") == ["gt", "hull", "previous", "gt_bbox"]
    assert E.parse_center_modes(["hull", "hull"]) == ["hull"]
    assert E.parse_center_modes(None) == []


def test_camera_subsets_take_cameras_1_to_k_and_an_empty_list_is_every_camera():
    """Camera numbers are 1-based, 1..k inclusive (camera k is the last one); ``name=`` (as the
    command line adds ``all=``) is every camera (None)."""
    got = E._parse_subsets(["all=", "ends=1,8"], 8)
    assert got["all"] is None
    np.testing.assert_array_equal(got["ends"], [1, 0, 0, 0, 0, 0, 0, 1])
    for bad in ("x=0", "x=9"):
        with pytest.raises(ArgumentError, match=r"camera numbers must be in 1\.\.8"):
            E._parse_subsets([bad], 8)


def test_csv_lists_and_compare_arguments():
    """Empty items of a comma-separated list are dropped; ``--compare`` needs LABEL=CHECKPOINT with
    both parts."""
    assert E.parse_csv_list(" a, b,,c ,") == ["a", "b", "c"]
    assert E.parse_csv_list(None) is None
    assert E._compare_arg(["v=x.safetensors"]) == {"v": "x.safetensors"}
    for bad in ("v=", "=x.safetensors", "v"):
        with pytest.raises(ArgumentError, match="LABEL=CHECKPOINT"):
            E._compare_arg([bad])


def test_selection_sequences_are_lower_case_and_stride_may_be_the_largest_int32():
    """Sequence names are compared in lower case (``"Walking2"`` selects ``walking2``); a stride of
    2**31 - 1 is allowed, 2**31 is not."""
    assert E.Selection(sequences="Walking2,ACTING3").sequences == ("walking2", "acting3")
    assert E.Selection(stride=2**31 - 1).stride == 2**31 - 1
    with pytest.raises(ArgumentError, match="<= 2147483647"):
        E.Selection(stride=2**31)


def test_max_frames_keeps_the_first_frames_of_each_sequence():
    """``max_frames`` caps each (subject, sequence) on its own: with 2, the first two rows of each."""
    keys = [(1, "a"), (1, "a"), (1, "b"), (1, "a"), (1, "b"), (1, "b"), (2, "a")]
    np.testing.assert_array_equal(E._capped(keys, 2), [0, 1, 2, 4, 6])
    np.testing.assert_array_equal(E._capped(keys, 1), [0, 2, 6])
    np.testing.assert_array_equal(E._capped(keys, None), np.arange(7))


def test_frames_per_second_needs_a_measured_time():
    """``frames_per_s`` is frames over seconds, None when no time was measured (0 s)."""
    assert E.EvalReport(None, {}, 10, 0.0).frames_per_s is None
    assert E.EvalReport(None, {}, 10, 4.0).frames_per_s == 2.5


def test_condition_file_names_that_clash_get_2_then_3():
    """Per-condition file-name parts are distinct: a clash gets ``_2``, ``_3`` (not ``_1``)."""
    by = {f"hull, cameras {s}": SimpleNamespace(meta={"grid_centre": "hull", "camera_subsets": [s]})
          for s in ("a b", "a_b", "a+b")}  # fmt: skip
    assert list(E._slugs(by).values()) == ["hull_a_b", "hull_a_b_2", "hull_a_b_3"]


def _arrays():
    """``predictions.npz``-style arrays: S1 walking2 (1 partial frame of 3) and S4 walking2 (2
    partial of 3), each frame once per camera subset (``all``, ``odd``), rows out of frame order;
    stage 2 is off by 10 mm (subset all) or 40 mm (subset odd) along x."""
    rows = [(s, f, sub) for sub in ("all", "odd") for s in ("S1", "S4") for f in (2, 0, 1)]
    partial = {("S1", 0): True, ("S4", 0): True, ("S4", 1): True}
    gt = np.zeros((len(rows), 21, 3))
    err = np.array([10.0 if sub == "all" else 40.0 for _, _, sub in rows])
    pred = gt.copy()
    pred[:, :, 0] = err[:, None]
    return {"subject": np.array([r[0] for r in rows]), "sequence": np.array(["walking2"] * len(rows)),
            "frame": np.array([r[1] for r in rows]), "camera_subset": np.array([r[2] for r in rows]),
            "grid_centre": np.array(["hull"] * len(rows)),
            "partial": np.array([partial.get((r[0], r[1]), False) for r in rows]), "gt": gt, "pred_stage2": pred}  # fmt: skip


def test_sequence_plots_show_the_most_partial_sequence_first_and_one_condition(tmp_path, monkeypatch):
    """The per-frame error figures: sequences with the most partial frames first (S4: 2, then S1: 1),
    frames in order, and only the first condition's rows (camera subset ``all``: 10 mm on every
    frame), never the frames of another subset again."""
    import deepfuse.plots as P

    calls = []

    def record(errs, path, *, partial, frames, title):
        calls.append((path.name, {k: v.tolist() for k, v in errs.items()}, partial.tolist(), frames.tolist()))
        return path

    monkeypatch.setattr(P, "plot_sequence_errors", record)
    files, seqs = E._plot_sequences(_arrays(), ["stage2"], tmp_path, 1)
    assert seqs == [("S4", "walking2"), ("S1", "walking2")]
    assert list(files) == ["sequence_S4_walking2"]
    ((name, errs, partial, frames),) = calls
    assert name == "sequence_S4_walking2.png"
    assert frames == [0.0, 1.0, 2.0] and partial == [True, True, False]
    assert errs["stage2"] == pytest.approx([10.0, 10.0, 10.0])


def test_frames_per_centre_divides_by_the_centring_modes_not_the_conditions():
    """12 frames predicted over 2 grid-centring modes (each also with 2 camera subsets, which are
    not counted again) are 6 frames per centring, whatever the number of conditions (4)."""
    rep = E.EvalReport(None, {}, 12, 1.0, by_centre={"hull": None, "gt": None},
                       by_condition={f"{m}, cameras {s}": None for m in ("hull", "gt") for s in ("all", "odd")})  # fmt: skip
    assert rep.centre_modes == ["hull", "gt"] and len(rep.conditions) == 4
    assert rep.frames_per_centre == 6


class _Source:
    """A source of 2 batches of one frame each (S4 walking2 frames 0, 1) in ``previous`` mode that
    records what :func:`collect_predictions` feeds back to its tracker."""

    def __init__(self):
        from deepfuse.sample import Sample

        self.info, self.path, self.num_cameras, self.fed = {"num_frames": 2}, "src", 4, []
        self.batches = [[Sample(4, "walking2", f, joints=np.zeros((21, 3)))] for f in (0, 1)]

    def __iter__(self):
        for b in self.batches:
            yield b, "previous"

    def feedback(self, mode, roots):
        self.fed.append((mode, np.asarray(roots).tolist()))


def test_collect_predictions_tracks_on_the_first_camera_subset_and_records_1_based_cameras(monkeypatch):
    """With camera subsets, the ``previous`` centring follows the first subset's stage-2 root (the
    full system, ``all``), fed back once per batch, never a later subset's; ``Predictions.subsets``
    records each subset's camera numbers 1-based (``odd=1,3`` -> (1, 3)), None for every camera.
    The fake network puts every joint at x = the number of cameras left on (4 or 2)."""

    def fake_batch(models, names, samples, mask, baseline):
        on = 4.0 if mask is None else float(np.sum(mask))
        p = np.zeros((len(samples), 21, 3))
        p[..., 0] = on
        return {"stage1": p, "stage2": p}, np.zeros((len(samples), 3)), {"stage2": np.ones((len(samples), 21))}

    monkeypatch.setattr(E, "_predict_batch", fake_batch)
    src = _Source()
    model = SimpleNamespace(label="fusion", spec=SimpleNamespace(num_cameras=4, num_joints=21))
    preds = E.collect_predictions([model], [src], camera_subsets=["all=", "odd=1,3"], baseline=False)
    assert preds.subsets == {"all": None, "odd": (1, 3)}
    assert src.fed == [("previous", [[4.0, 0.0, 0.0]]), ("previous", [[4.0, 0.0, 0.0]])]
    assert preds.num_frames == 2 and preds.meta["camera_subset"] == ["all", "odd", "all", "odd"]


def test_one_condition_is_scored_as_the_pooled_results_themselves():
    """With one condition (one mode, one camera subset) ``score_by_condition`` is ``{mode:
    score(preds)}``: the same rows and the same meta, with no ``condition`` / ``subset_cameras``
    added (those mark one of several conditions)."""
    from deepfuse.sample import Sample

    rng = np.random.default_rng(3)
    gt = rng.normal(0.0, 300.0, (4, 21, 3))
    samples = [Sample(1, "walking2", f, joints=gt[f], seen=True) for f in range(4)]
    preds = E.Predictions({"fusion": ("stage1", "stage2")})
    preds.add({"stage1": gt + 5.0, "stage2": gt + 1.0}, samples, gt[:, 0], "hull", "all", "src")
    preds.num_frames = 4
    preds.subsets = {"all": None}
    by = E.score_by_condition(preds)
    pooled = E.score(preds)
    assert list(by) == ["hull"]
    assert "condition" not in by["hull"].meta and "subset_cameras" not in by["hull"].meta
    assert by["hull"].meta == pooled.meta
    assert by["hull"].value("stage2", "tc21") == pytest.approx(3.0**0.5)


def _two_mode_predictions(err=(1.0, 2.34), joints=21, subject=1, sequence="walking2", conf=True):
    """4 frames predicted in modes ``hull`` and ``gt``: stage 2 off by ``err[k]`` mm along x in
    mode k (stage 1 by twice that), random confidences."""
    from deepfuse.sample import Sample

    rng = np.random.default_rng(5)
    gt = rng.normal(0.0, 300.0, (4, joints, 3))
    samples = [Sample(subject, sequence, 64 * f, joints=gt[f], seen=True) for f in range(4)]
    preds = E.Predictions({"fusion": ("stage1", "stage2")})
    for mode, d in zip(("hull", "gt"), err):
        shift = np.array([d, 0.0, 0.0])
        c = {"stage2": rng.uniform(0, 1, (4, joints))} if conf else None
        preds.add({"stage1": gt + 2 * shift, "stage2": gt + shift}, samples, gt[:, 0], mode, "all", "src", c)
        preds.num_frames += 4
    preds.subsets = {"all": None}
    return preds


def test_overall_by_condition_table_has_one_decimal():
    """The side-by-side table of several conditions gives mm with one decimal (1.0 and 2.34 -> 2.3),
    a column per condition with its frame count."""
    by = E.score_by_condition(_two_mode_predictions())
    text = E._centre_table(by)
    assert "| method | metric | joints | hull (n=4) | gt (n=4) |" in text
    assert "| stage2 | MPJPE | tc21 | 1.0 | 2.3 |" in text
    assert "| stage1 | MPJPE | tc21 | 2.0 | 4.7 |" in text


def test_protocol_tables_default_to_both_protocols():
    """Human3.6M predictions get both protocols' tables unless ``protocols`` says otherwise (S11,
    tested in both, frames 0, 64, 128, 192; two grid-centring modes, so each table twice)."""
    preds = _two_mode_predictions(err=(5.0, 5.0), joints=17, subject=11, sequence="Walking 1", conf=False)
    tabs = E._protocol_tables(preds, None, False, False)
    keys = sorted(k.split("/", 1)[1] for k in tabs["stage2"])
    assert keys == ["p1/h36m14", "p1/h36m14", "p1/h36m17", "p1/h36m17", "p2/h36m14", "p2/h36m14", "p2/h36m17",
                    "p2/h36m17"]  # fmt: skip
    assert E._protocol_tables(preds, (), False, False) is None
    only2 = E._protocol_tables(preds, [2], False, False)
    assert {k.split("/", 1)[1] for k in only2["stage2"]} == {"p2/h36m17", "p2/h36m14"}


def test_confidence_statistics_need_three_frames():
    """A model with fewer than 3 frames of a condition is left out of the confidence statistics
    (2 frames: none), with 3 it is in."""
    preds = _two_mode_predictions()
    model = SimpleNamespace(label="fusion", confidence_calibration=None)
    for n, present in ((2, False), (3, True)):
        cut = E.Predictions(preds.methods)
        noise = np.random.default_rng(n).normal(0.0, 10.0, preds.pred["stage2"][0][:n].shape)  # errors that vary
        cut.pred = {k: [v[0][:n] + noise] for k, v in preds.pred.items()}
        cut.conf = {k: [v[0][:n]] for k, v in preds.conf.items()}
        cut.gt = [preds.gt[0][:n]]
        cut.meta = {k: v[:n] for k, v in preds.meta.items()}
        rep = E.confidence_report(cut, [model], grid_centre="hull", camera_subset="all")
        assert ("fusion" in rep) is present, n


def test_by_centre_holds_the_first_camera_subset(tmp_path, tiny_capture_gt):
    """With several camera subsets ``EvalReport.by_centre`` is each mode's results on the first
    subset's frames (``all``), the same table as that condition's in ``by_condition``, never
    another subset's."""
    root, weights = tiny_capture_gt
    rep = E.evaluate_weights(weights, root, out_dir=tmp_path / "eval", split="all", plots=False,
                             camera_subsets={"all": None, "half": [1, 2, 3, 4]})  # fmt: skip
    assert list(rep.by_condition) == ["hull, cameras all", "hull, cameras half"]
    assert list(rep.by_centre) == ["hull"]
    hull = rep.by_centre["hull"]
    assert hull.meta.get("camera_subsets") == ["all"]
    want = rep.by_condition["hull, cameras all"]
    assert hull.value("stage2", "tc21") == want.value("stage2", "tc21")
    assert hull.value("stage2", "tc21") != rep.by_condition["hull, cameras half"].value("stage2", "tc21")


def test_one_condition_writes_the_plain_per_joint_figure_names(tmp_path, monkeypatch):
    """One condition, even when passed as ``by_condition={mode: results}`` (as evaluate_weights
    does): the per-joint figures keep their plain names ``per_joint_<joint set>.png``, drawn from
    the results themselves; the per-condition names are for several conditions only."""
    import deepfuse.plots as P

    drawn = []

    def rec(*a, **k):  # every figure function takes its output path as a Path argument
        (path,) = [x for x in (*a, *k.values()) if isinstance(x, Path)]
        drawn.append(path.name)
        return path

    for name in ("plot_per_joint_errors", "plot_sequence_errors", "plot_skeletons"):
        monkeypatch.setattr(P, name, rec)
    preds = _two_mode_predictions()
    keep = np.asarray(preds.meta["grid_centre"]) == "hull"
    one = E.Predictions(preds.methods)
    from deepfuse.sample import Sample

    gt = preds.gt[0]
    one.add({k: v[0] for k, v in preds.pred.items()}, [Sample(1, "walking2", 64 * f, joints=gt[f]) for f in range(4)],
            gt[:, 0], "hull", "all", "src")  # fmt: skip
    one.num_frames = int(keep.sum())
    one.data.append({"path": "src"})
    res = E.score(one)
    files = E.write_reports(res, one, [SimpleNamespace(label="fusion", path="w")], tmp_path, by_condition={"hull": res})
    assert "per_joint_tc21" in files and "per_joint_tc21_hull" not in files
    assert "per_joint_tc21.png" in drawn and not any(n.startswith("per_joint_tc21_") for n in drawn)


def test_expected_error_figures_need_three_frames(tmp_path, monkeypatch):
    """As for the statistics, a condition with fewer than 3 frames draws no expected-vs-error
    figure (2 frames: none; 3 frames, the fewest: one, named after the model)."""
    import deepfuse.confidence as cf

    drawn = []
    monkeypatch.setattr(cf, "plot_expected_error", lambda exp, err, path, title: drawn.append(path.name) or path)
    cal = SimpleNamespace(expected_error=lambda c: np.asarray(c) * 10.0)
    model = SimpleNamespace(label="fusion", confidence_calibration=cal)
    full = _two_mode_predictions()
    for n, want in ((2, []), (3, ["expected_vs_error_fusion.png"])):
        drawn.clear()
        cut = E.Predictions(full.methods)
        cut.pred = {k: [v[0][:n]] for k, v in full.pred.items()}
        cut.conf = {k: [v[0][:n]] for k, v in full.conf.items()}
        cut.gt = [full.gt[0][:n]]
        cut.meta = {k: v[:n] for k, v in full.meta.items()}
        files = E._confidence_plots(cut, [model], tmp_path)
        assert drawn == want and list(files) == [w.removesuffix(".png") for w in want], n
