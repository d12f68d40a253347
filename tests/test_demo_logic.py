"""deepfuse demo: the numbers its report is built from (``_tables``), what the report says about
the subjects, and the stop on a doctor error, without running the pipeline."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from deepfuse import demo as D
from deepfuse import skeleton


def _npz():
    """5 frames: S1, S1 (seen), S4, S4, S5 (unseen); frames 1 and 3 partial. stage2_fusion is off
    by d = 1, 2, 4, 8, 16 mm (along x) on the 16 evaluation joints of each frame and exact on the
    other 5 (powers of two: every subset below has its own mean, so a wrong mask shows);
    stage1_vision is off by random noise on the seen frames only (no similarity fixes it) and by a
    pure translation on the unseen ones (PA-MPJPE 0 there)."""
    rng = np.random.default_rng(0)
    gt = rng.normal(0, 400, (5, 21, 3))
    fusion = gt.copy()
    ev = list(skeleton.TC_EVAL16)
    for i, d in enumerate([1.0, 2.0, 4.0, 8.0, 16.0]):
        fusion[i, ev, 0] += d
    vision = gt + [30.0, -20.0, 10.0]
    vision[:2] += rng.normal(0, 50, (2, 21, 3))
    return {"gt": gt, "subject": np.array(["S1", "S1", "S4", "S4", "S5"]),
            "partial": np.array([0, 1, 0, 1, 0], bool), "pred_stage2_fusion": fusion, "pred_stage1_vision": vision}  # fmt: skip


def test_tables_split_seen_unseen_full_and_partial_frames():
    """_tables: counts and MPJPE means (mm) per subset, hand-computed: on frame i the 16-joint
    error is d_i and the 21-joint one 16 d_i / 21."""
    t = D._tables(_npz(), "hull")
    assert (t["n"], t["n_unseen"], t["n_seen"], t["n_unseen_partial"], t["n_unseen_full"]) == (5, 3, 2, 1, 2)
    m = t["methods"]["stage2_fusion"]
    f = 16.0 / 21.0
    assert m["unseen_16"] == pytest.approx(28.0 / 3.0)  # frames 2-4: d = 4, 8, 16
    assert m["unseen_21"] == pytest.approx(28.0 / 3.0 * f)
    assert m["seen_21"] == pytest.approx(1.5 * f)  # frames 0, 1
    assert m["all_21"] == pytest.approx(31.0 / 5.0 * f)
    assert m["unseen_full_21"] == pytest.approx(10.0 * f)  # frames 2 and 4: (4 + 16) / 2
    assert m["unseen_partial_21"] == pytest.approx(8.0 * f)  # frame 3
    assert m["all_full_21"] == pytest.approx(7.0 * f)  # frames 0, 2, 4: (1 + 4 + 16) / 3
    assert m["all_partial_21"] == pytest.approx(5.0 * f)  # frames 1, 3: (2 + 8) / 2
    assert set(t["methods"]) == {"stage2_fusion", "stage1_vision"}
    # PA-MPJPE over the unseen frames only: a translation is aligned away
    assert t["methods"]["stage1_vision"]["unseen_pa_21"] == pytest.approx(0.0, abs=1e-6)


def test_report_intro_names_seen_and_unseen_subjects():
    """Subjects 1-3 are the seen (training) ones, 4 and 5 the unseen ones."""
    s = D.DemoSettings(quick=False, seed=0)
    info = {"tables": {"hull": {"n": 10, "n_unseen": 4}}, "machine": "m",
            "data": {"frames": 100, "subjects": 5, "image": "480x270", "doctor_errors": 0, "doctor_warnings": 0,
                     "train_frames": 60, "test_frames": 40}}  # fmt: skip
    text = "\n".join(D._report_intro(s, {"synth": 1.0}, info))
    assert "(S1, S2, S3: training sequences)" in text
    assert "test sequences of S1, S2, S3, S4, S5" in text and "the unseen subjects S4, S5" in text


def test_doctor_stage_stops_the_demo_on_an_error(tmp_path):
    """Stage 2 writes the manifest and raises RuntimeError naming the error count when the doctor
    finds an error (here: a calibration file that cannot be read)."""
    data = tmp_path / "data"
    for sub in ("vicon", "imu", "mattes"):
        (data / sub).mkdir(parents=True)
    (data / "calibration.cal").write_text("not a calibration\n")
    said: list[str] = []
    run = SimpleNamespace(data=data, progress=False, info={}, say=said.append)
    with pytest.raises(RuntimeError, match="the doctor found 1 errors"):
        D._doctor(run)
    assert (data / "doctor_manifest.json").is_file() and run.info["doctor"][0] == 1
    assert any(m.startswith("      error: ") for m in said)


def test_state_resumes_only_a_stage_of_the_same_key(tmp_path):
    """_State.done: the record of a stage only when its key matches (other settings: not done)."""
    st = D._State(tmp_path / D.STATE_FILE)
    st.mark("synth", "k1", frames=3)
    again = D._State(tmp_path / D.STATE_FILE)
    assert again.done("synth", "k1") == {"key": "k1", "frames": 3}
    assert again.done("synth", "k2") is None and again.done("train_fusion", "k1") is None


def _fake_run(tmp_path, quick=True):
    out = tmp_path / "demo"
    out.mkdir()
    said: list[str] = []
    s = D.DemoSettings(quick=quick, seed=0)
    run = SimpleNamespace(s=s, out=out, data=out / "data", shards=out / "shards", progress=False, workers=None,
                          info={}, state=D._State(out / D.STATE_FILE), say=said.append)  # fmt: skip
    return run, said


def test_synth_is_redone_when_its_data_is_gone(tmp_path, monkeypatch):
    """A synth stage recorded as done is skipped only while its data (calibration.cal) is there."""
    import deepfuse.synth

    calls = []

    def generate(root, **kw):
        calls.append(root)
        root.mkdir(parents=True, exist_ok=True)
        (root / "calibration.cal").write_text("x")
        return {"frames": 3, "seconds": 0.0}

    monkeypatch.setattr(deepfuse.synth, "generate", generate)
    run, said = _fake_run(tmp_path)
    D._synth(run)
    D._synth(run)  # done, data there: resumed
    assert len(calls) == 1 and "      (already generated)" in said
    (run.data / "calibration.cal").unlink()
    D._synth(run)
    assert len(calls) == 2


def test_training_is_redone_when_its_weights_are_gone(tmp_path, monkeypatch):
    """A training stage recorded as done is skipped only while its model.safetensors is there."""
    import deepfuse.train

    calls = []

    def train(preset, overrides, out_dir, **kw):
        calls.append(preset)
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / "model.safetensors").write_text("w")
        return {"global_step": 1}

    monkeypatch.setattr(deepfuse.train, "train", train)
    monkeypatch.setattr(deepfuse.train, "config_key", lambda preset, ov: "c")
    monkeypatch.setattr(D, "keyed_folder", lambda folder, key: None)
    run, said = _fake_run(tmp_path)
    D._train(run)
    assert calls == ["demo_small_vision", "demo_small_fusion"]
    D._train(run)
    assert len(calls) == 2 and said.count("      fusion: already trained") == 1
    (run.out / "train_fusion" / "model.safetensors").unlink()
    D._train(run)
    assert calls[2:] == ["demo_small_fusion"]


def test_h36m_demo_checks_its_own_default_folder_and_exits_1_on_failure(tmp_path, monkeypatch, capsys):
    """``deepfuse demo --dataset h36m`` without --out checks runs/demo_h36m (a foreign runs/demo
    beside it is no reason to refuse); a RuntimeError of the run is exit 1 with its message."""
    import deepfuse.demo_h36m as H

    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs" / "demo").mkdir(parents=True)
    (tmp_path / "runs" / "demo" / "precious.txt").write_text("keep")
    calls = []

    def fake(out, **kw):
        calls.append(str(out))
        raise RuntimeError("deepfuse demo: stage 3 failed")

    monkeypatch.setattr(H, "run_h36m_demo", fake)
    args = SimpleNamespace(dataset="h36m", workers=None, out=None, fresh=False, quick=True, seed=0, no_progress=True)
    assert D.run_cli(args) == 1
    assert calls == ["runs/demo_h36m"]
    assert capsys.readouterr().err.strip() == "deepfuse demo: stage 3 failed"


def test_h36m_stages_are_redone_when_their_outputs_are_gone(tmp_path, monkeypatch):
    """The Human3.6M demo skips a recorded synth stage only while data/camera-parameters.json is
    there, and a recorded training only while its model.safetensors is."""
    import deepfuse.demo_h36m as H

    calls: list[str] = []

    def synth(root, s, progress=False):
        calls.append("synth")
        root.mkdir(parents=True, exist_ok=True)
        (root / "camera-parameters.json").write_text("{}")
        return 0.0

    def train(p, run_dir, overrides, **kw):
        calls.append(f"train_p{p}")
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "model.safetensors").write_text("w")
        return {"global_step": 1}

    monkeypatch.setattr(H, "synth_archive", synth)
    monkeypatch.setattr(H, "train_protocol", train)
    out = tmp_path / "h"
    out.mkdir()
    state = D._State(out / D.STATE_FILE)
    s = H.H36MDemoSettings(quick=True)
    said: list[str] = []
    for _ in range(2):
        H._synth(out, s, state, False, said.append)
        H._train(out, s, state, 1, False, said.append)
    assert calls == ["synth", "train_p1"]
    (out / "data" / "camera-parameters.json").unlink()
    (out / "train_p1" / "model.safetensors").unlink()
    H._synth(out, s, state, False, said.append)
    H._train(out, s, state, 1, False, said.append)
    assert calls == ["synth", "train_p1", "synth", "train_p1"]


def test_h36m_settings_replace_refuses_unknown_names():
    import deepfuse.demo_h36m as H
    from deepfuse.errors import ArgumentError

    s = H.H36MDemoSettings(quick=True)
    assert s.replace(frames=10, subjects=[1, 9]).to_dict()["subjects"] == [1, 9]
    with pytest.raises(ArgumentError, match=r"unknown setting\(s\) \['frame'\]"):
        s.replace(frame=10)


def test_out_folder_of_the_other_demo_needs_fresh_and_an_older_state_is_ours(tmp_path):
    """_check_demo_out: a folder the Human3.6M demo made is refused to the TotalCapture demo
    without --fresh and accepted with it (it will be replaced); a state file that records no maker
    (written before the demos recorded one) is the demo's own folder."""
    h = tmp_path / "h"
    h.mkdir()
    D._State(h / D.STATE_FILE).claim("h36m")
    with pytest.raises(D.OutFolderError, match="holds the demo of --dataset h36m, not totalcapture"):
        D._check_demo_out(h, "totalcapture", fresh=False)
    assert D._check_demo_out(h, "totalcapture", fresh=True) == h
    old = tmp_path / "old"
    old.mkdir()
    D._State(old / D.STATE_FILE).mark("synth", "k", frames=3)  # no "_made_by"
    assert D._check_demo_out(old, "totalcapture", fresh=False) == old
    assert D._check_demo_out(old, "h36m", fresh=False) == old
