"""Human3.6M protocol tables per evaluation condition (python/deepfuse/h36m_protocols.py):
``deepfuse evaluate`` predicts every frame once per grid-centring mode and camera subset, and the
protocol tables (``protocols.json``, ``protocols.md``, the printed tables) are each of one
condition's frames, never pooled over two.

Hand-made predictions with a known error scale per condition; the references are numpy on that
condition's protocol test frames alone: MPJPE directly, PA-MPJPE after an independent
similarity Procrustes (scipy's ``Rotation.align_vectors`` for the rotation, the least-squares
scale and translation written out here).
"""

from __future__ import annotations

import json
import re
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from deepfuse import skeleton as S
from deepfuse.sample import Sample

#: test frames of both protocols' subjects (S9: protocol 2, S11: both), and two frames no
#: protocol tests (S1 trains both; frame 5 is no multiple of 64)
ROWS = [(s, q, f) for s in (9, 11) for q in ("Walking 1", "Photo 1") for f in (0, 64, 128)] + [
    (1, "Walking 1", 0),
    (11, "Walking 1", 5),
]
ACTION = {"Walking 1": "Walking", "Photo 1": "TakingPhoto"}
TEST_SUBJECTS = {1: (11,), 2: (9, 11)}
JOINT_COLS = {"h36m17": list(range(17)), "h36m14": [S.H36M_17.index(k) for k in S.H36M_14]}
#: stage-2 noise (mm) per (mode, camera subset): far apart, so a pooled figure is neither
NOISE = {("gt", "all"): 4.0, ("gt", "odd"): 25.0, ("hull", "all"): 60.0, ("hull", "odd"): 150.0}


def _predictions(modes, subsets=("all",)):
    """Predictions of ROWS x ``modes`` x ``subsets`` in the order ``collect_predictions`` records
    them; each condition's prediction is the ground truth rotated, scaled and shifted per frame
    plus its own noise (so PA-MPJPE and MPJPE differ)."""
    from deepfuse.evaluation import Predictions

    rng = np.random.default_rng(5)
    n = len(ROWS)
    gt = rng.normal(0.0, 300.0, (n, 17, 3)) + [0.0, 0.0, 900.0]
    samples = [Sample(s, q, f, joints=gt[i]) for i, (s, q, f) in enumerate(ROWS)]
    preds = Predictions({"fusion": ("stage1", "stage2")})
    for mode in modes:
        for sub in subsets:
            sd = NOISE[(mode, sub)]
            rot = Rotation.from_rotvec(rng.normal(0.0, 0.1, (n, 3))).as_matrix()
            scale = rng.uniform(0.9, 1.1, (n, 1, 1))
            moved = scale * np.einsum("nab,njb->nja", rot, gt) + rng.normal(0.0, sd, (n, 1, 3))
            noise = rng.normal(0.0, sd, gt.shape)
            out = {"stage1": moved + 2 * noise, "stage2": moved + noise, "grid_centre": np.repeat(gt[:, :1], 17, 1)}
            preds.add(out, samples, gt[:, 0], mode, sub, "src")
        preds.num_frames += n
    preds.data.append({"path": "src"})
    preds.subsets = {"all": None, "odd": (1, 3)}
    return preds


def _procrustes_error(p, g):
    """Mean joint error (mm) of ``p`` after the similarity transform that best fits it to ``g``."""
    pc, gc = p - p.mean(0), g - g.mean(0)
    rot, _ = Rotation.align_vectors(gc, pc)  # gc ~ rot(pc)
    r = rot.apply(pc)
    s = (gc * r).sum() / (pc * pc).sum()
    return float(np.linalg.norm(s * r + g.mean(0) - g, axis=-1).mean())


def _reference(arr, rows, method, protocol, joints):
    """``(per-action means, mean over actions, mean over frames, frames)`` of the protocol's test
    frames among ``rows`` (a boolean row mask), numpy only."""
    subj = np.array([int(s[1:]) for s in arr["subject"]])
    test = rows & np.isin(subj, TEST_SUBJECTS[protocol]) & (arr["frame"] % 64 == 0)
    cols = JOINT_COLS[joints]
    errs, acts = [], []
    for i in np.flatnonzero(test):
        p, g = arr[f"pred_{method}"][i][cols], arr["gt"][i][cols]
        errs.append(_procrustes_error(p, g) if protocol == 1 else float(np.linalg.norm(p - g, axis=-1).mean()))
        acts.append(ACTION[str(arr["sequence"][i])])
    errs, acts = np.array(errs), np.array(acts)
    per_action = {a: float(errs[acts == a].mean()) for a in S.H36M_ACTIONS if (acts == a).any()}
    return per_action, float(np.mean(list(per_action.values()))), float(errs.mean()), int(test.sum())


def _cells(text):
    """Every one-decimal number in the Markdown table rows of ``text``."""
    return {c.strip() for ln in text.splitlines() if ln.startswith("| ") for c in ln.split("|")[2:-1]} - {"-"}


CASES = {
    "one condition": (("hull",), ("all",)),
    "two centrings": (("gt", "hull"), ("all",)),
    "two centrings x two camera subsets": (("gt", "hull"), ("all", "odd")),
}


@pytest.mark.parametrize("case", list(CASES))
def test_each_condition_has_its_own_protocol_tables(case):
    from deepfuse.evaluation import conditions
    from deepfuse.h36m_protocols import tables_by_condition, tables_from_predictions

    modes, subsets = CASES[case]
    preds = _predictions(modes, subsets)
    arr = preds.arrays()
    conds = conditions(preds)
    tables = tables_from_predictions(preds)
    assert list(tables) == ["stage1", "stage2"]  # the grid-centre baseline is no method of the tables
    keys = [f"p{p}/{js}" for p in (1, 2) for js in ("h36m17", "h36m14")]
    if len(conds) == 1:
        assert list(tables["stage2"]) == keys  # the layout it always had
        assert all(t.condition is None for t in tables["stage2"].values())
        assert "condition" not in tables["stage2"]["p1/h36m17"].to_dict()
    else:
        assert list(tables["stage2"]) == [f"{c}/{k}" for c in conds for k in keys]
    by = tables_by_condition(tables)
    assert list(by) == ([None] if len(conds) == 1 else list(conds))
    for (name, (mode, sub)), tabs in zip(conds.items(), by.values()):
        rows = (arr["grid_centre"] == mode) & (arr["camera_subset"] == sub)
        assert rows.sum() == len(ROWS)
        for method in ("stage1", "stage2"):
            assert list(tabs[method]) == keys
            for k, t in tabs[method].items():
                p, js = int(k[1]), k.split("/")[1]
                acts, mean_acts, frames_mean, n = _reference(arr, rows, method, p, js)
                assert (t.protocol, t.joints, t.metric) == (p, js, "pa_mpjpe" if p == 1 else "mpjpe")
                assert t.num_frames == n == (6 if p == 1 else 12)
                assert list(t.actions) == list(acts)
                for a, v in acts.items():
                    assert t.actions[a] == (pytest.approx(v, rel=1e-9), n // 2)
                assert t.mean_of_actions == pytest.approx(mean_acts, rel=1e-9)
                assert t.all_frames == pytest.approx(frames_mean, rel=1e-9)
                if len(conds) > 1:
                    cams = "all" if sub == "all" else [1, 3]
                    assert (t.condition, t.grid_centre, t.camera_subset, t.subset_cameras) == (name, mode, sub, cams)
                    d = t.to_dict()
                    assert (d["condition"], d["grid_centre"], d["camera_subset"]) == (name, mode, sub)
    if len(conds) > 1:
        names = {"two centrings": ["gt", "hull"],
                 "two centrings x two camera subsets": [f"{m}, cameras {s}" for m in modes for s in subsets]}[case]  # fmt: skip
        assert list(conds) == names


def test_one_condition_prints_and_writes_what_it_always_did(tmp_path):
    """One condition: the tables, their Markdown and ``protocols.json`` are those of
    :func:`protocol_tables` on the same arrays (no condition block, no extra keys)."""
    from deepfuse.evaluation import _write_protocols
    from deepfuse.h36m_protocols import format_tables, protocol_tables, tables_from_predictions

    preds = _predictions(("hull",))
    arr = preds.arrays()
    meta = {"subject": arr["subject"], "sequence": arr["sequence"], "frame": arr["frame"]}
    plain = protocol_tables({m: arr[f"pred_{m}"] for m in ("stage1", "stage2")}, arr["gt"], meta)
    tables = tables_from_predictions(preds)
    assert {m: {k: t.to_dict() for k, t in tabs.items()} for m, tabs in tables.items()} == {
        m: {k: t.to_dict() for k, t in tabs.items()} for m, tabs in plain.items()
    }
    for js in ("h36m17", "h36m14"):
        assert format_tables(tables, js) == format_tables(plain, js)
        assert "###" not in format_tables(tables, js) and format_tables(tables, js).startswith("| action |")
    _write_protocols(tables, tmp_path)
    d = json.loads((tmp_path / "protocols.json").read_text())
    assert list(d["stage2"]) == ["p1/h36m17", "p1/h36m14", "p2/h36m17", "p2/h36m14"]
    assert "condition" not in d["stage2"]["p2/h36m17"]


@pytest.mark.parametrize("case", ["two centrings", "two centrings x two camera subsets"])
def test_no_printed_or_written_protocol_figure_pools_conditions(tmp_path, case, monkeypatch, capsys):
    import deepfuse.evaluation as E
    from deepfuse.cli import main
    from deepfuse.h36m_protocols import format_tables, tables_from_predictions

    modes, subsets = CASES[case]
    preds = _predictions(modes, subsets)
    arr = preds.arrays()
    conds = E.conditions(preds)
    tables = tables_from_predictions(preds)
    everything = np.ones(len(arr["gt"]), dtype=bool)
    pooled = {(m, p): _reference(arr, everything, m, p, "h36m17") for m in ("stage1", "stage2") for p in (1, 2)}
    assert pooled[("stage2", 2)][3] == 12 * len(conds)  # every condition's test frames, once per condition

    def check_blocks(text, methods):
        """One block per condition, in order, holding that condition's figures; no pooled one anywhere."""
        heads = re.findall(r"^### (.*)$", text, re.M)
        want = {"gt": "Grid centre gt", "hull": "Grid centre hull", "gt, cameras all": "Grid centre gt, cameras all",
                "gt, cameras odd": "Grid centre gt, cameras odd (1,3)",
                "hull, cameras all": "Grid centre hull, cameras all",
                "hull, cameras odd": "Grid centre hull, cameras odd (1,3)"}  # fmt: skip
        assert heads == [want[c] for c in conds]
        assert f"**{'; '.join(conds)}**" in text
        for (mode, sub), block in zip(conds.values(), text.split("\n### ")[1:]):
            rows = (arr["grid_centre"] == mode) & (arr["camera_subset"] == sub)
            head = next(ln for ln in block.splitlines() if ln.startswith("| action |"))
            assert head == "| action | " + " | ".join(f"P1 PA-MPJPE {m} | P2 MPJPE {m}" for m in methods) + " |"
            for label, i in (("| **mean over actions** |", 1), ("| all frames |", 2), ("| frames |", 3)):
                row = next(ln for ln in block.splitlines() if ln.startswith(label))
                cells = [c.strip() for c in row.split("|")[2:-1]]
                ref = [_reference(arr, rows, m, p, "h36m17")[i] for m in methods for p in (1, 2)]
                assert cells == [str(v) if i == 3 else f"{v:.1f}" for v in ref]
        shown = _cells(text)
        for m in methods:
            for p in (1, 2):
                _, mean_acts, frames_mean, _ = pooled[(m, p)]
                assert f"{mean_acts:.1f}" not in shown and f"{frames_mean:.1f}" not in shown

    check_blocks(format_tables(tables), ("stage1", "stage2"))
    # protocols.md / protocols.json, as deepfuse evaluate writes them
    files = E._write_protocols(tables, tmp_path)
    md = (tmp_path / "protocols.md").read_text()
    assert files["protocols_md"] == str(tmp_path / "protocols.md")
    for js_block in md.split("## Human3.6M protocols, ")[1:]:
        assert js_block.startswith(("h36m17", "h36m14"))
    check_blocks(md.split("## Human3.6M protocols, h36m14")[0], ("stage1", "stage2"))
    d = json.loads((tmp_path / "protocols.json").read_text())
    for name, (mode, sub) in conds.items():
        rows = (arr["grid_centre"] == mode) & (arr["camera_subset"] == sub)
        for p in (1, 2):
            t = d["stage2"][f"{name}/p{p}/h36m14"]
            assert (t["condition"], t["grid_centre"], t["camera_subset"]) == (name, mode, sub)
            assert t["all_frames"] == pytest.approx(_reference(arr, rows, "stage2", p, "h36m14")[2], rel=1e-9)
    assert not any(k.startswith("p") for k in d["stage2"])  # no unprefixed (pooled) table
    # the printed tables of deepfuse evaluate (stage 2 only)
    by = E.score_by_condition(preds, dataset=None)
    rep = E.EvalReport(E.comparison_table(E.score(preds, dataset=None), conds), {"json": "ev/metrics.json"},
                       preds.num_frames, 1.0, protocols=tables, by_centre=E.score_by_centre(preds, dataset=None),
                       by_condition=by)  # fmt: skip
    monkeypatch.setattr(E, "evaluate_weights", lambda *a, **k: rep)
    assert main(["evaluate", "w.safetensors", "data", "--no-progress"]) == 0
    out = capsys.readouterr().out
    check_blocks(out[out.index("Human3.6M protocol tables per condition") :], ("stage2",))


def test_tables_by_condition_and_format_tables_refuse_junk():
    from deepfuse.errors import ArgumentError
    from deepfuse.h36m_protocols import format_tables, tables_by_condition, tables_from_predictions

    with pytest.raises(ArgumentError, match=r"^tables\['a'\]\['gt/p1/h36m17'\]: expected a ProtocolTable"):
        tables_by_condition({"a": {"gt/p1/h36m17": {"value": 1.0}}})
    with pytest.raises(ArgumentError, match=r"^tables: expected"):
        format_tables([("gt", {})])
    preds = SimpleNamespace(meta={"camera_subset": ["all"], "subject": [11], "frame": [0]}, gt=[np.zeros((1, 17, 3))],
                            pred={"stage2": [np.zeros((1, 17, 3))]})  # fmt: skip
    with pytest.raises(ArgumentError, match=r"^preds\.meta: missing column 'sequence'"):
        tables_from_predictions(preds)
