"""deepfuse demo: what decides resuming (the settings' per-stage keys, the state file, read
leniently and re-claimed when missing), the refusal of an output folder where nothing can be
written, and the report numbers when a split has no frames; no pipeline runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from deepfuse import _atomic
from deepfuse import demo as D
from deepfuse.errors import ArgumentError, OutputPathError


def test_settings_dict_is_json_with_lists_for_tuples():
    d = D.DemoSettings(quick=False, seed=3).to_dict()
    assert d["quick"] is False and d["seed"] == 3
    assert d["subjects"] == [1, 2, 3, 4, 5] and isinstance(d["subjects"], list)
    assert json.loads(json.dumps(d)) == d
    q = D.DemoSettings(quick=True).to_dict()
    assert q["subjects"] == [1, 4] and q["frames"] < d["frames"]


def test_stage_keys_differ_by_stage_seed_and_mode_and_repeat_otherwise():
    a = D.DemoSettings(quick=True, seed=0)
    k = a.key("synth")
    assert len(k) == 16 and all(c in "0123456789abcdef" for c in k)
    assert k == D.DemoSettings(quick=True, seed=0).key("synth")
    assert k != a.key("train_vision")
    assert k != D.DemoSettings(quick=True, seed=1).key("synth")
    assert k != D.DemoSettings(quick=False, seed=0).key("synth")


@pytest.mark.parametrize("seed", [-1, 1.5, True, "3"])
def test_settings_refuse_a_seed_that_is_not_a_non_negative_integer(seed):
    with pytest.raises(ArgumentError, match="^seed: "):
        D.DemoSettings(seed=seed)


@pytest.mark.parametrize("text", ["{not json", "[1, 2]", '"x"'])
def test_state_file_that_is_not_a_json_object_reads_as_empty(tmp_path, text):
    p = tmp_path / D.STATE_FILE
    p.write_text(text)
    st = D._State(p)
    assert st.data == {} and st.done("synth", "k") is None


def test_state_claim_rewrites_a_deleted_state_file(tmp_path):
    p = tmp_path / D.STATE_FILE
    st = D._State(p)
    st.claim("totalcapture")
    p.unlink()
    st.claim("totalcapture")  # the same maker in memory, but the file is gone: written again
    assert json.loads(p.read_text())["_made_by"] == {"command": "deepfuse demo", "dataset": "totalcapture"}


def test_state_claim_records_the_maker_in_an_older_state_file(tmp_path):
    """A state file written before the demos recorded their maker gets one on the next claim."""
    p = tmp_path / D.STATE_FILE
    D._State(p).mark("synth", "k", frames=3)
    D._State(p).claim("totalcapture")
    data = json.loads(p.read_text())
    assert data["_made_by"] == {"command": "deepfuse demo", "dataset": "totalcapture"}
    assert data["synth"] == {"key": "k", "frames": 3}


def test_refusal_lists_five_entries_without_an_ellipsis(tmp_path):
    p = tmp_path / "five"
    p.mkdir()
    for name in "abcde":
        (p / name).write_text("")
    with pytest.raises(D.OutFolderError, match=r"is not empty \(a, b, c, d, e\) and holds no st\.json"):
        D.check_out_folder(p, "st.json", "cmd")


def test_out_folder_where_nothing_can_be_written_is_refused(tmp_path, monkeypatch):
    cause = PermissionError(13, "Permission denied")

    def unwritable(path, what="path"):
        raise OutputPathError(f"{what}: {path} cannot be written (Permission denied in {path})") from cause

    monkeypatch.setattr(_atomic, "check_writable", unwritable)
    out = tmp_path / "ro"
    with pytest.raises(D.OutFolderError, match="cannot be written .*; nothing was written or deleted$") as e:
        D.check_out_folder(out, "st.json", "cmd", "--out")
    assert e.value.__cause__ is cause
    assert not out.exists()


def test_tables_with_only_seen_frames_leave_the_unseen_cells_empty():
    gt = np.zeros((2, 21, 3))
    pred = gt.copy()
    pred[..., 0] += 3.0  # every joint 3 mm off
    npz = {"gt": gt, "subject": np.array(["S1", "S2"]), "partial": np.array([False, False]), "pred_stage2_fusion": pred}
    t = D._tables(npz, "hull")
    assert (t["n"], t["n_unseen"], t["n_seen"]) == (2, 0, 2)
    m = t["methods"]["stage2_fusion"]
    assert m["unseen_21"] is None and m["unseen_16"] is None and m["unseen_pa_21"] is None
    assert m["unseen_full_21"] is None and m["unseen_partial_21"] is None and m["all_partial_21"] is None
    assert m["seen_21"] == pytest.approx(3.0) and m["all_21"] == pytest.approx(3.0)
    assert m["all_full_21"] == pytest.approx(3.0)


def test_frame_errors_average_over_the_chosen_joints_only():
    gt = np.zeros((1, 4, 3))
    pred = gt.copy()
    pred[0, 0] = [3.0, 4.0, 0.0]  # 5 mm off; the other joints exact
    assert D._frame_errors(pred, gt).tolist() == pytest.approx([5.0 / 4.0])
    assert D._frame_errors(pred, gt, [0, 1]).tolist() == pytest.approx([2.5])
    assert D._frame_errors(pred, gt, (2, 3)).tolist() == pytest.approx([0.0])
