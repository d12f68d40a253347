"""The output-folder guard of ``deepfuse demo`` and ``deepfuse reproduce``, ``demo --dataset h36m
--workers`` and ``reproduce --rows`` with an empty list.

OUT may be missing, empty, or a folder the command made before (its state file present); anything
else is refused (exit 1, one line) before anything is deleted or written, ``--fresh`` included.
No demo or training runs here: the stages are replaced by tiny fakes where a flow is checked.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import SimpleNamespace

import pytest

from deepfuse import demo as D
from deepfuse import demo_h36m as H
from deepfuse import reproduce as R
from deepfuse.cli import main as cli_main
from deepfuse.errors import ArgumentError, DeepfuseError


class _StageRan(BaseException):
    """A real stage was reached (no command catches a BaseException: the test fails at once)."""


@pytest.fixture(autouse=True)
def _no_real_stages(monkeypatch):
    """Every heavy stage of the demos and the reproduction raises :class:`_StageRan` unless a test
    puts a fake in its place: a refusal that did not happen never runs a demo or deletes anything
    further."""

    def stage(*args, **kwargs):
        raise _StageRan("a stage ran")

    monkeypatch.setattr(D, "_machine", lambda: "test machine")
    for mod, names in ((D, ("_synth", "_doctor", "_convert", "_train", "_evaluate", "_report")),
                       (H, ("_synth", "_convert", "_train", "_evaluate")),
                       (R, ("prepare_data", "run_arm", "_h36m_part"))):  # fmt: skip
        for name in names:
            monkeypatch.setattr(mod, name, stage)


def _tree(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> bytes): to check that nothing changed."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture
def precious(tmp_path: Path) -> Path:
    """A folder that no deepfuse command made: one file of someone's work, one sub-folder."""
    p = tmp_path / "precious"
    (p / "chapter").mkdir(parents=True)
    (p / "thesis.txt").write_text("years of work\n")
    (p / "chapter" / "one.tex").write_text("\\section{One}\n")
    return p


# ------------------------------------------------------------------------------------------------
# the guard itself
# ------------------------------------------------------------------------------------------------


def test_guard_allows_missing_empty_and_own_folders(tmp_path):
    missing = tmp_path / "a" / "b"
    assert D.check_out_folder(missing, "st.json", "cmd") == missing
    assert not (tmp_path / "a").exists()  # looks only
    empty = tmp_path / "empty"
    empty.mkdir()
    assert D.check_out_folder(empty, "st.json", "cmd") == empty
    own = tmp_path / "own"
    own.mkdir()
    (own / "st.json").write_text("{}")
    (own / "data.bin").write_bytes(b"x")
    assert D.check_out_folder(own, "st.json", "cmd") == own
    assert sorted(os.listdir(own)) == ["data.bin", "st.json"]


def test_guard_refuses_a_foreign_folder_a_file_and_a_path_below_a_file(tmp_path, precious):
    before = _tree(precious)
    with pytest.raises(D.OutFolderError) as e:
        D.check_out_folder(precious, "st.json", "deepfuse demo", "--out")
    msg = str(e.value)
    assert isinstance(e.value, DeepfuseError) and isinstance(e.value, FileExistsError)
    assert msg.startswith(f"--out: {precious} is not empty (chapter, thesis.txt)") and "holds no st.json" in msg
    assert "nothing was written or deleted" in msg and "\n" not in msg
    # a folder holding only the state file's name as a folder is not the command's either
    (precious / "st.json").mkdir()
    with pytest.raises(D.OutFolderError):
        D.check_out_folder(precious, "st.json", "cmd")
    (precious / "st.json").rmdir()
    assert _tree(precious) == before
    f = tmp_path / "afile"
    f.write_text("x")
    with pytest.raises(D.OutFolderError, match=f"^OUT: {f} is a file, not a folder"):
        D.check_out_folder(f, "st.json", "cmd", "OUT")
    with pytest.raises(D.OutFolderError, match=f"{f} is a file, not a folder"):
        D.check_out_folder(f / "sub" / "x", "st.json", "cmd")
    link = tmp_path / "link"
    link.symlink_to(tmp_path / "nowhere")
    with pytest.raises(D.OutFolderError, match="dangling link"):
        D.check_out_folder(link, "st.json", "cmd")
    assert f.read_text() == "x"


def test_guard_lists_at_most_five_entries(tmp_path):
    p = tmp_path / "many"
    p.mkdir()
    for i in range(7):
        (p / f"f{i}").write_text("")
    with pytest.raises(D.OutFolderError, match=r"\(f0, f1, f2, f3, f4, \.\.\.\)"):
        D.check_out_folder(p, "st.json", "cmd")


# ------------------------------------------------------------------------------------------------
# deepfuse demo
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dataset", ["totalcapture", "h36m"])
@pytest.mark.parametrize("fresh", [False, True])
def test_demo_refuses_a_foreign_folder_and_keeps_it(precious, capsys, dataset, fresh):
    before = _tree(precious)
    argv = ["demo", "--dataset", dataset, "--quick", "--out", str(precious), "--no-progress"]
    assert cli_main(argv + (["--fresh"] if fresh else [])) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"deepfuse demo: error: --out: {precious} is not empty")
    assert "demo_state.json" in err
    assert _tree(precious) == before  # nothing deleted, nothing written (no demo_state.json either)


@pytest.mark.parametrize("dataset", ["totalcapture", "h36m"])
def test_demo_out_a_file_is_one_line(tmp_path, capsys, dataset):
    f = tmp_path / "afile"
    f.write_text("keep")
    assert cli_main(["demo", "--dataset", dataset, "--quick", "--out", str(f), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (
        f"deepfuse demo: error: --out: {f} is a file, not a folder; deepfuse demo writes a folder there: nothing "
        "was written or deleted (--fresh deletes only a folder that deepfuse demo made)"
    )
    assert f.read_text() == "keep"


def test_demo_api_refuses_before_deleting(precious):
    before = _tree(precious)
    with pytest.raises(D.OutFolderError, match=r"^out: .*precious is not empty"):
        D.run_demo(precious, quick=True, fresh=True, progress=False)
    with pytest.raises(D.OutFolderError, match=r"^out: .*precious is not empty"):
        H.run_h36m_demo(precious, quick=True, fresh=True, progress=False)
    assert _tree(precious) == before


def test_h36m_demo_refuses_workers(tmp_path, capsys):
    out = tmp_path / "h"
    argv = ["demo", "--dataset", "h36m", "--quick", "--out", str(out), "--workers", "2", "--no-progress"]
    assert cli_main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("deepfuse demo: error: --workers: applies to --dataset totalcapture only") and "\n" not in err
    assert not out.exists()
    with pytest.raises(ArgumentError, match="--workers"):
        D.run_cli(SimpleNamespace(dataset="h36m", workers=1, out=str(out), fresh=False))


def _fake_tc_stages(monkeypatch, calls: list[str], fail_synth: bool = False) -> None:
    """Replace the demo's stages by fakes that follow the real ones' use of the state file."""

    def synth(run):
        key = run.s.key("synth")
        if run.state.done("synth", key) is not None and (run.data / "calibration.cal").exists():
            calls.append("resumed")
            return
        run.data.mkdir(parents=True, exist_ok=True)
        (run.data / "calibration.cal").write_text("cal")
        if fail_synth:
            raise KeyboardInterrupt  # interrupted before the stage was recorded
        run.state.mark("synth", key, frames=3)
        calls.append("generated")

    def evaluate(run):
        run.info["tables"] = {"hull": {"methods": {}}}
        run.info["train"] = {}

    def write_report(out, s, timings, info):
        (out / "report.md").write_text("report\n")
        return out / "report.md"

    monkeypatch.setattr(D, "_machine", lambda: "test machine")
    monkeypatch.setattr(D, "_synth", synth)
    for name in ("_doctor", "_convert", "_train", "_report"):
        monkeypatch.setattr(D, name, lambda run: None)
    monkeypatch.setattr(D, "_evaluate", evaluate)
    monkeypatch.setattr(D, "_write_report", write_report)


def test_demo_flows_first_run_resume_fresh_and_interrupted(tmp_path, monkeypatch, capsys):
    calls: list[str] = []
    _fake_tc_stages(monkeypatch, calls)
    out = tmp_path / "demo"
    argv = ["demo", "--quick", "--out", str(out), "--no-progress"]
    assert cli_main(argv) == 0
    state = json.loads((out / "demo_state.json").read_text())
    assert state["_made_by"] == {"command": "deepfuse demo", "dataset": "totalcapture"} and "synth" in state
    assert cli_main(argv) == 0  # the second run resumes: its state file is there
    assert calls == ["generated", "resumed"]
    (out / "stale.txt").write_text("old")
    assert cli_main(argv + ["--fresh"]) == 0  # --fresh on the demo's own folder restarts
    assert calls[-1] == "generated" and not (out / "stale.txt").exists()
    # the Human3.6M demo does not write into (or, without --fresh, replace) the TotalCapture demo's folder
    before = _tree(out)
    assert cli_main(["demo", "--dataset", "h36m", "--quick", "--out", str(out), "--no-progress"]) == 1
    assert "holds the demo of --dataset totalcapture, not h36m" in capsys.readouterr().err
    assert _tree(out) == before
    # a run interrupted in its first stage left data but no finished stage: the rerun still goes on
    calls.clear()
    _fake_tc_stages(monkeypatch, calls, fail_synth=True)
    out2 = tmp_path / "demo2"
    assert cli_main(argv[:3] + [str(out2), "--no-progress"]) == 130
    assert json.loads((out2 / "demo_state.json").read_text()) == {
        "_made_by": {"command": "deepfuse demo", "dataset": "totalcapture"}
    }
    _fake_tc_stages(monkeypatch, calls)
    (out2 / "data" / "calibration.cal").unlink()
    assert cli_main(argv[:3] + [str(out2), "--no-progress"]) == 0 and calls == ["generated"]


def test_h36m_demo_claims_its_folder_before_the_first_stage(tmp_path, monkeypatch, capsys):
    def synth(out, s, state, progress, say):
        (out / "data").mkdir(exist_ok=True)
        raise KeyboardInterrupt

    monkeypatch.setattr(D, "_machine", lambda: "test machine")
    monkeypatch.setattr(H, "_synth", synth)
    out = tmp_path / "h"
    argv = ["demo", "--dataset", "h36m", "--quick", "--out", str(out), "--no-progress"]
    assert cli_main(argv) == 130
    state = json.loads((out / "demo_state.json").read_text())
    assert state == {"_made_by": {"command": "deepfuse demo", "dataset": "h36m"}}
    assert cli_main(argv) == 130  # accepted again (reached the stage), not refused
    assert cli_main(["demo", "--quick", "--out", str(out), "--no-progress"]) == 1
    assert "holds the demo of --dataset h36m, not totalcapture" in capsys.readouterr().err


# ------------------------------------------------------------------------------------------------
# deepfuse reproduce
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("rows", [",", "", " , ,"])
def test_reproduce_empty_rows_is_a_usage_error(tmp_path, capsys, rows):
    out = tmp_path / "rp"
    assert cli_main(["reproduce", str(out), "--tiny", "--rows", rows]) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]  # argparse's usage, then the error line
    assert last.startswith("deepfuse reproduce: error: argument --rows:"), last
    assert not out.exists()
    # run_cli refuses an empty list however it was parsed, before OUT is made
    ns = SimpleNamespace(rows=[], data=None, h36m=None, tiny=True, seeds=None, out=str(out))
    with pytest.raises(ArgumentError, match="^--rows: an empty list"):
        R.run_cli(ns)
    assert not out.exists()
    with pytest.raises(ArgumentError, match="rows: an empty list"):
        R.select_rows([])
    assert len(R.select_rows(None)) == len(R.ROWS)


def test_reproduce_refuses_a_foreign_folder_a_demo_folder_and_a_file(tmp_path, precious, capsys):
    before = _tree(precious)
    assert cli_main(["reproduce", str(precious), "--tiny", "--rows", "t3_fusion"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"deepfuse reproduce: error: OUT: {precious} is not empty (chapter, thesis.txt)")
    assert "reproduce_state.json" in err and "\n" not in err
    assert _tree(precious) == before
    # a folder holding a data/seed0 that the reproduction did not make is not cleared
    (precious / "data" / "seed0").mkdir(parents=True)
    (precious / "data" / "seed0" / "mine.txt").write_text("mine")
    with pytest.raises(D.OutFolderError, match="^out: "):
        R.reproduce(precious, R.Settings.tiny(), rows=["t3_fusion"])
    assert (precious / "data" / "seed0" / "mine.txt").read_text() == "mine"
    demo = tmp_path / "demo"
    demo.mkdir()
    (demo / "demo_state.json").write_text("{}")
    assert cli_main(["reproduce", str(demo), "--tiny", "--rows", "t3_fusion"]) == 1
    capsys.readouterr()
    f = tmp_path / "afile"
    f.write_text("x")
    assert cli_main(["reproduce", str(f), "--tiny"]) == 1
    assert capsys.readouterr().err.strip() == (
        f"deepfuse reproduce: error: OUT: {f} is a file, not a folder; deepfuse reproduce writes a folder there: "
        "nothing was written or deleted"
    )
    assert f.read_text() == "x"


def test_reproduce_flow_new_resumed_and_older_folders(tmp_path, monkeypatch):
    seen: list[str] = []

    def prepare_data(s, out, seed, say):
        seen.append(f"data {seed}")
        return {"shards": str(out / "data"), "train_frames": 4, "test_frames": 2, "test_partial": 1,
                "test_partial_share": 0.5, "evaluated_frames": 2, "evaluated_partial": 1}  # fmt: skip

    def run_arm(s, out, arm, seed, d, say, groups=()):
        seen.append(f"{arm.key} {seed}")
        return {"seed": seed, "weights_kind": "best", "weights": "w", "train_seconds": 1.0, "eval_seconds": 1.0,
                "result": {"hull": {"stage2_tc21": 30.5}}}  # fmt: skip

    monkeypatch.setattr(D, "_machine", lambda: "test machine")
    monkeypatch.setattr(R, "prepare_data", prepare_data)
    monkeypatch.setattr(R, "run_arm", run_arm)
    out = tmp_path / "rp"
    rep = R.reproduce(out, R.Settings.tiny(), rows=["t3_fusion"], print_fn=lambda m: None)
    assert json.loads((out / "reproduce_state.json").read_text()) == {"command": "deepfuse reproduce"}
    assert [r["mean"] for r in rep["rows"]] == [30.5] and seen == ["data 0", "fusion 0"]
    assert cli_main(["reproduce", str(out), "--tiny", "--rows", "t3_fusion"]) == 0  # resumed in its own folder
    assert seen[2:] == ["data 0", "fusion 0"]
    # a folder of an older reproduction (report.json, no state file) is still resumed, and marked
    old = tmp_path / "old"
    old.mkdir()
    (old / "report.json").write_text(json.dumps({"settings": {}, "rows": []}))
    R.reproduce(old, R.Settings.tiny(), rows=["t3_fusion"], print_fn=lambda m: None)
    assert (old / "reproduce_state.json").is_file()
    # an empty folder is taken
    empty = tmp_path / "empty"
    empty.mkdir()
    R.reproduce(empty, R.Settings.tiny(), rows=["t3_fusion"], print_fn=lambda m: None)
    assert (empty / "report.md").is_file()
