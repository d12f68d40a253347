"""``deepfuse live`` and the per-stage timing it shares with benchmarks/inference.py: the replay
against the Estimator, its rate checks and messages, and its outputs, which carry a calibrated
model's expected error per joint exactly as ``deepfuse predict`` writes them (both backends)."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse import outputs
from deepfuse.cli import main as cli_main
from deepfuse.data import TotalCapture
from deepfuse.live import replay
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.predict import make_backend
from deepfuse.timing import StageTimer, format_stage_table, staged_forward
from test_predict import TINY, tiny_root, tiny_weights

STAGE_ROWS = ("decode", "centre", "voxelise", "stage 1", "IMU-bone layer", "stage 2", "total per frame")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    base = tmp_path_factory.mktemp("live")
    return tiny_root(base, frames=6), tiny_weights(base / "w.safetensors"), base


def _table_rows(text):
    """{stage label: (n, mean, p50, p90, p99)} parsed from the printed table."""
    rows = {}
    for line in text.splitlines():
        m = re.match(r"^(.+?)\s+(\d+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)\s+([\d.]+)$", line)
        if m:
            rows[m.group(1).strip()] = (int(m.group(2)), *map(float, m.group(3, 4, 5, 6)))
    return rows


def test_live_prints_hz_and_the_stage_table(setup, capsys, tmp_path):
    root, weights, _ = setup
    rc = cli_main(["live", str(root), "--weights", str(weights), "--max-frames", "5", "--warmup", "1",
                   "--no-throttle", "--out", str(tmp_path), "--log-level", "error"])  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    hz = float(re.search(r"achieved ([\d.]+) Hz over 4 timed frames", text).group(1))
    assert hz > 0
    rows = _table_rows(text)
    for label in STAGE_ROWS:
        n, mean, p50, p90, p99 = rows[label]
        assert n == 4 and 0 <= p50 <= p90 <= p99, label
    # the stages of a frame add up to no more than the frame's total
    parts = sum(rows[k][1] for k in STAGE_ROWS[:-1])
    assert parts <= rows["total per frame"][1] * 1.001 + 0.01
    rec = json.loads((tmp_path / "live.json").read_text())
    assert rec["timed_frames"] == 4 and rec["frames"] == 5
    assert rec["hz"] == pytest.approx(hz, rel=0.05)
    assert (tmp_path / "S4_walking2.c3d").is_file()


def test_replay_matches_the_estimator_frame_by_frame(setup):
    """The timed path is the Estimator's computation: tracked centres, same joints."""
    root, weights, _ = setup
    seq = TotalCapture(root).open(4, "walking2")
    loaded = df.load_model(weights, "cpu")
    res = replay(loaded, make_backend(loaded), seq, num_frames=4, throttle=False, warmup=0)
    est = df.Estimator(loaded, seq.matte_cameras, center="previous", device="cpu")
    outs = [est(m, q) for m, q in zip(seq.iter_mattes(0, 4), seq.bone_quats[:4])]
    np.testing.assert_allclose(res["stage2"], np.stack([o["stage2"] for o in outs]), atol=1e-4)
    np.testing.assert_allclose(res["centers"], np.stack([o["center"] for o in outs]), atol=1e-9)
    np.testing.assert_allclose(res["centers"][1:], res["stage2"][:-1, 0], atol=1e-9)


def test_throttled_replay_keeps_to_the_frame_rate(setup):
    root, weights, _ = setup
    seq = TotalCapture(root).open(4, "walking2")
    loaded = df.load_model(weights, "cpu")
    res = replay(loaded, make_backend(loaded), seq, num_frames=5, fps=10.0, throttle=True, warmup=1)
    # frame i (of 4 timed) starts no earlier than i / 10 s after the first: at most 4 / 0.3 s
    assert res["throttled"] and res["timed_frames"] == 4
    assert res["hz"] <= 4 / 0.3 + 1e-6


def test_the_track_files_keep_the_capture_rate_whatever_the_replay_rate(setup, tmp_path):
    """``--fps`` sets when frames arrive, not when they were captured: a replay at 200 Hz of a
    60 Hz sequence wrote C3D files at 200 Hz, so every time stamp was off by 200 / 60."""
    from deepfuse import outputs

    root, weights, _ = setup
    rc = cli_main(["live", str(root), "--weights", str(weights), "--max-frames", "3", "--warmup", "1",
                   "--fps", "200", "--out", str(tmp_path), "--log-level", "error"])  # fmt: skip
    assert rc == 0
    rec = json.loads((tmp_path / "live.json").read_text())
    assert (rec["fps"], rec["capture_fps"]) == (200.0, 60.0)
    _, pts, rate, first = outputs.read_c3d(tmp_path / "S4_walking2.c3d")
    assert rate == 60.0 and first == 1 and pts.shape[0] == 3


@pytest.mark.parametrize("kw", [{}, {"vision_only": True}, {"head": "fc", "fc_pool": 2}])
def test_staged_forward_is_the_model_forward(kw):
    torch.manual_seed(1)
    net = DeepFuse(DeepFuseConfig(num_cameras=3, **TINY, **kw)).eval()
    for m in net.modules():  # non-trivial BatchNorm statistics
        if isinstance(m, torch.nn.BatchNorm3d):
            m.running_mean.uniform_(-0.2, 0.2)
    mcv = (torch.rand(2, 3, 16, 16, 16) < 0.3).to(torch.uint8)
    dirs = torch.nn.functional.normalize(torch.randn(2, 13, 3), dim=-1)
    timer = StageTimer()
    with torch.no_grad():
        want = net(mcv, dirs)
        got = staged_forward(net, mcv, dirs, timer)
    for k in want:
        assert torch.equal(want[k], got[k]), k
    assert sorted(timer.samples) == ["imu_bones", "stage1", "stage2"]


def test_stage_timer_percentiles_and_cuda_sync(monkeypatch):
    t = StageTimer()
    for ms in range(1, 101):
        t.add("voxelise", ms / 1e3)
    s = t.summary()["voxelise"]
    # numpy's linear interpolation on 1..100 ms, by hand: p50 = 50.5, p90 = 90.1, p99 = 99.01
    assert (s["n"], s["mean_ms"]) == (100, pytest.approx(50.5))
    assert (s["p50_ms"], s["p90_ms"], s["p99_ms"]) == (pytest.approx(50.5), pytest.approx(90.1), pytest.approx(99.01))
    assert "IMU-bone layer" in format_stage_table({"imu_bones": s})
    calls = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda *a: calls.append(1))
    cuda = StageTimer("cuda")
    cuda.start_frame()
    with cuda("stage1"):
        pass
    cuda.end_frame()
    assert len(calls) == 4  # before and after the stage, at the frame's start and end
    with pytest.raises(df.ArgumentError, match="start_frame"):
        cuda.end_frame()


def test_live_bad_input_is_one_line(setup, capsys, tmp_path):
    root, weights, _ = setup
    for argv, needle in (
        (["live", str(root), "--weights", str(tmp_path / "x.safetensors")], "x.safetensors"),
        (["live", str(root), "--weights", str(weights), "--sequence", "acting9"], "no sequence"),
        (["live", str(root), "--weights", str(weights), "--render"], "--out"),
        (["live", str(tmp_path / "nothing"), "--weights", str(weights)], "nothing"),
        (["live", str(root), "--weights", str(weights), "--fps", "0"], "positive"),
    ):
        assert cli_main(argv) != 0
        err = capsys.readouterr().err
        assert "Traceback" not in err and needle in err.strip().splitlines()[-1], (argv, err)


def test_the_torch_voxeliser_gives_the_rust_kernels_volumes_and_joints(setup):
    """The PyTorch voxeliser (issue: a CUDA path for live use), run here on CPU tensors, makes the
    Rust kernel's volumes bit for bit, so the Estimator and the live replay give the same joints."""
    root, weights, _ = setup
    seq = TotalCapture(root).open(4, "walking2")
    loaded = df.load_model(weights, "cpu")
    frames = list(seq.iter_mattes(0, 3))
    rust = df.Estimator(loaded, seq.matte_cameras, center="hull", device="cpu", voxeliser="rust")
    tv = df.Estimator(loaded, seq.matte_cameras, center="hull", device="cpu", voxeliser="torch")
    samples = rust._samples(frames, seq.bone_quats[:3], np.stack([rust.tracker.center(m) for m in frames]))
    a, b = rust.make_volumes(samples), tv.make_volumes(samples)
    assert isinstance(a, np.ndarray) and isinstance(b, torch.Tensor) and a.sum() > 0
    np.testing.assert_array_equal(b.numpy(), a)
    pa = rust.predict_batch(frames, seq.bone_quats[:3])
    pb = tv.predict_batch(frames, seq.bone_quats[:3])
    np.testing.assert_array_equal(pa["stage2"], pb["stage2"])
    res = replay(loaded, make_backend(loaded), seq, num_frames=3, throttle=False, warmup=0, voxeliser="torch")
    ref = replay(loaded, make_backend(loaded), seq, num_frames=3, throttle=False, warmup=0, voxeliser="rust")
    assert res["voxeliser"] == "torch" and ref["voxeliser"] == "rust"
    np.testing.assert_array_equal(res["stage2"], ref["stage2"])


def test_auto_voxeliser_is_rust_on_the_cpu_and_the_faster_one_elsewhere():
    from deepfuse.inference import pick_voxeliser

    calls = []
    assert pick_voxeliser("cpu", calls.append) == "rust" and calls == []
    slow = {"rust": 0.02, "torch": 0.0}

    def trial(name):
        calls.append(name)
        import time

        time.sleep(slow[name])

    assert pick_voxeliser("meta", trial, repeats=2) == "torch"
    assert calls == ["rust"] * 3 + ["torch"] * 3  # one warm-up + 2 timed each
    slow.update(rust=0.0, torch=0.02)
    assert pick_voxeliser("meta", trial, repeats=2) == "rust"
    with pytest.raises(df.ArgumentError, match="voxeliser"):
        df.Estimator(None, [], voxeliser="gpu")


def test_warmup_not_below_the_frames_replayed_is_refused(setup, capsys):
    """--warmup 1 with --max-frames 1 used to be lowered to 0 in silence, reporting the cold first
    frame as the achieved rate; it is an ArgumentError giving both numbers, raised before the
    weights are even loaded (here they do not exist)."""
    root, weights, base = setup
    argv = ["live", str(root), "--weights", str(base / "absent.safetensors"), "--max-frames", "1", "--warmup", "1"]
    assert cli_main(argv) == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last.startswith("deepfuse live: error: --warmup: 1 must be less than the 1 frame replayed"), last
    assert "(--max-frames 1)" in last and "absent" not in last, last
    # the sequence's own length counts too (6 frames here), and the Python API refuses the same
    assert cli_main(["live", str(root), "--weights", str(weights), "--warmup", "6", "--log-level", "error"]) == 2
    assert "--warmup: 6 must be less than the 6 frames replayed (the whole sequence)" in capsys.readouterr().err
    loaded = df.load_model(weights, "cpu")
    seq = TotalCapture(root).open(4, "walking2")
    with pytest.raises(
        df.errors.ArgumentError, match=r"^warmup: 2 must be less than the 2 frames replayed \(num_frames 2\)"
    ):
        replay(loaded, make_backend(loaded), seq, num_frames=2, throttle=False, warmup=2)
    with pytest.raises(df.errors.ArgumentError, match="warmup"):
        replay(loaded, make_backend(loaded), seq, num_frames=2, throttle=False, warmup=-1)


@pytest.mark.parametrize("command", ["predict", "live"])
def test_onnx_backend_refuses_a_cuda_device(setup, capsys, tmp_path, command):
    """The ONNX backend runs on the CPU only: --device cuda with it is refused (naming --device),
    whether or not CUDA is available, instead of running on the CPU in silence."""
    root, weights, _ = setup
    if command == "predict":
        argv = ["predict", str(weights), str(root), "--out", str(tmp_path / "p"), "--no-progress"]
    else:
        argv = ["live", str(root), "--weights", str(weights), "--out", str(tmp_path / "p")]
    assert cli_main([*argv, "--backend", "onnx", "--device", "cuda", "--max-frames", "3"]) == 2
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert "Traceback" not in err and "--device cuda" in last and "--backend onnx" in last, err
    assert not (tmp_path / "p").exists()  # refused before any output or export


@pytest.mark.parametrize("fps", ["1e-300", "1e-9", "0.0009", "1e10"])
def test_an_fps_outside_the_sane_range_is_a_usage_error_before_loading(setup, capsys, fps):
    """--fps 1e-300 ended in an OverflowError traceback from time.sleep and --fps 1e-9 slept for
    31 years; the rate must be 0.001 Hz (a frame every 1000 s) to 1e9 Hz, checked before the
    weights are loaded (here they do not exist)."""
    root, _, base = setup
    argv = ["live", str(root), "--weights", str(base / "absent.safetensors"), "--fps", fps, "--max-frames", "3",
            "--warmup", "0"]  # fmt: skip
    assert cli_main(argv) == 2
    err = capsys.readouterr().err
    last = err.strip().splitlines()[-1]
    assert "Traceback" not in err and "--fps" in last and "0.001" in last and "absent" not in last, err


def test_replay_refuses_an_fps_outside_the_range(setup):
    root, weights, _ = setup
    seq = TotalCapture(root).open(4, "walking2")
    loaded = df.load_model(weights, "cpu")
    for fps in (1e-300, 0.0, -5.0, float("inf"), float("nan"), "x", 1e10):
        with pytest.raises(df.errors.ArgumentError, match=r"fps: .*0\.001 to 1e\+09 Hz"):
            replay(loaded, make_backend(loaded), seq, num_frames=2, fps=fps, throttle=True, warmup=0)
    res = replay(loaded, make_backend(loaded), seq, num_frames=2, fps=1e9, throttle=True, warmup=0)
    assert res["fps"] == 1e9 and res["timed_frames"] == 2


def test_live_lines_count_in_the_singular_for_one():
    from deepfuse.live import _frames_to_replay, format_replay

    stages = {"total": {"n": 1, "mean_ms": 20.0, "p50_ms": 20.0, "p90_ms": 20.0, "p99_ms": 20.0}}
    res = {"hz": 50.0, "throttled": False, "fps": 60.0, "timed_frames": 1, "frames": 2, "late_frames": 1,
           "stages": stages}  # fmt: skip
    head = format_replay(res).splitlines()[0]
    assert head == ("achieved 50.0 Hz over 1 timed frame (no throttle; 1 warm-up frame not timed); capacity 50.0 Hz "
                    "(1 / mean latency); 1 frame finished after the next one arrived")  # fmt: skip
    res.update(timed_frames=3, frames=3, late_frames=0)
    assert "over 3 timed frames (no throttle; 0 warm-up frames not timed)" in format_replay(res)
    assert "0 frames finished" in format_replay(res)
    with pytest.raises(
        df.errors.ArgumentError, match=r"^warmup: 1 must be less than the 1 frame replayed \(the whole sequence\)"
    ):
        _frames_to_replay(1, None, 1)
    with pytest.raises(df.errors.ArgumentError, match=r"^num_frames: the sequence has 1 frame, nothing to replay$"):
        _frames_to_replay(1, 0, 0)


@pytest.fixture(scope="module")
def live_setup(tmp_path_factory):
    """(root: 5 frames, plain weights, the same weights with a confidence calibration, that
    calibration, their ONNX export, the folder)."""
    from deepfuse.confidence import ConfidenceCalibration
    from deepfuse.onnx_export import export_onnx
    from deepfuse.weights import add_calibration, load_weights

    base = tmp_path_factory.mktemp("live_calibrated")
    root = tiny_root(base, frames=5)
    plain = tiny_weights(base / "w.safetensors")
    rng = np.random.default_rng(1)
    c = rng.uniform(0, 0.2, size=(40, 21))
    cal = ConfidenceCalibration.fit(c, 50 + 400 * (0.2 - c) + np.arange(21), source="test")
    calibrated = add_calibration(plain, cal, out=base / "cal.safetensors")
    onnx = export_onnx(load_weights(calibrated)[0], base / "cal.onnx", verify=False)  # make_backend checks it
    return root, plain, calibrated, cal, onnx, base


LIVE = ("--max-frames", "3", "--warmup", "1", "--no-throttle", "--log-level", "error")


def test_live_out_writes_the_expected_errors_predict_writes(live_setup, tmp_path, capsys):
    root, plain, calibrated, cal, onnx, _ = live_setup
    assert cli_main(["predict", str(calibrated), str(root), "--out", str(tmp_path / "p"), "--max-frames", "3",
                     "--center", "tracked", "--no-progress"]) == 0  # fmt: skip
    want = outputs.read_npz(tmp_path / "p" / "S4_walking2.npz")
    assert want.expected_error is not None and want.expected_error.shape == (3, 21)
    for backend, extra, atol in (("torch", [], 1e-6), ("onnx", ["--onnx", str(onnx)], 0.01)):
        out = tmp_path / backend
        assert cli_main(["live", str(root), "--weights", str(calibrated), "--backend", backend, *extra,
                         "--out", str(out), *LIVE]) == 0  # fmt: skip
        got = outputs.read_npz(out / "S4_walking2.npz")
        with np.load(out / "S4_walking2.npz") as z, np.load(tmp_path / "p" / "S4_walking2.npz") as p:
            assert sorted(z.files) == sorted(p.files)  # expected_error_mm included
        # the calibration's expected error of the written confidence, and what predict writes
        np.testing.assert_allclose(got.expected_error, cal.expected_error(got.confidence), rtol=1e-12)
        np.testing.assert_allclose(got.expected_error, want.expected_error, atol=atol * 100)
        np.testing.assert_allclose(got.joints, want.joints, atol=atol)
        rows = outputs.read_csv(out / "S4_walking2.csv")
        np.testing.assert_allclose(rows.expected_error, got.expected_error, atol=1e-6)
        head = (out / "S4_walking2.csv").read_text().splitlines()[0]
        assert head == (tmp_path / "p" / "S4_walking2.csv").read_text().splitlines()[0]
        assert "Hips_err_mm" in head, backend
    # weights without a calibration: no expected errors, as predict
    assert cli_main(["live", str(root), "--weights", str(plain), "--out", str(tmp_path / "u"), *LIVE]) == 0
    assert outputs.read_npz(tmp_path / "u" / "S4_walking2.npz").expected_error is None
    assert "_err_mm" not in (tmp_path / "u" / "S4_walking2.csv").read_text().splitlines()[0]
    capsys.readouterr()


def test_live_replay_returns_the_expected_errors(live_setup):
    root, plain, calibrated, cal, _, _ = live_setup
    seq = TotalCapture(root).open(4, "walking2")
    for weights, calibrated_ in ((calibrated, True), (plain, False)):
        loaded = df.load_model(weights, "cpu")
        res = replay(loaded, make_backend(loaded), seq, num_frames=2, throttle=False, warmup=0)
        assert res["expected_error"].shape == (2, 21)
        if calibrated_:
            np.testing.assert_allclose(res["expected_error"], cal.expected_error(res["confidence"]), rtol=1e-12)
        else:
            assert np.isnan(res["expected_error"]).all()


def test_live_onnx_says_it_exports_first(live_setup, tmp_path, capsys, monkeypatch):
    from deepfuse import onnx_export

    root, _, calibrated, _, onnx, _ = live_setup
    seen = []

    def fake_export(model, path, **kw):  # the real one takes ~20 s: copy the one exported already
        seen.append((Path(path), capsys.readouterr().err))
        shutil.copyfile(onnx, path)
        return Path(path)

    monkeypatch.setattr(onnx_export, "export_onnx", fake_export)
    out = tmp_path / "o"
    assert cli_main(["live", str(root), "--weights", str(calibrated), "--backend", "onnx", "--out", str(out),
                     *LIVE]) == 0  # fmt: skip
    line = f"deepfuse live: exporting the network to ONNX first (about 20 s), into {out / 'model.onnx'} ...\n"
    assert seen == [(out / "model.onnx", line)]  # said on stderr before the export began
    assert "exporting" not in capsys.readouterr().err
    # without --out the graph goes to a temporary folder; with --onnx nothing is exported or said
    assert cli_main(["live", str(root), "--weights", str(calibrated), "--backend", "onnx", "--json", *LIVE]) == 0
    assert (
        seen[1][1] == "deepfuse live: exporting the network to ONNX first (about 20 s), into a temporary folder ...\n"
    )
    assert cli_main(["live", str(root), "--weights", str(calibrated), "--backend", "onnx", "--onnx", str(onnx),
                     *LIVE]) == 0  # fmt: skip
    assert len(seen) == 2 and "exporting" not in capsys.readouterr().err


def test_the_temporary_onnx_folder_is_removed_with_its_backend(live_setup, tmp_path, monkeypatch):
    """make_backend without ``onnx`` or ``workdir`` exports into a temporary folder of its own;
    the folder lives as long as the backend and goes when the export or its check fails."""
    import gc
    import tempfile

    from deepfuse import onnx_export

    _, _, calibrated, _, onnx, _ = live_setup
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))

    def copy_export(model, path, **kw):  # the real export takes ~20 s
        shutil.copyfile(onnx, path)
        return Path(path)

    monkeypatch.setattr(onnx_export, "export_onnx", copy_export)
    loaded = df.load_model(calibrated, "cpu")
    backend = make_backend(loaded, "onnx")
    folder = backend.path.parent
    assert folder.parent == scratch and folder.name.startswith("deepfuse-onnx-")
    assert (folder / "model.onnx").is_file()
    del backend
    gc.collect()
    assert list(scratch.iterdir()) == []

    def failing_export(model, path, **kw):  # half-written, then the export fails
        Path(path).write_bytes(b"partial")
        raise RuntimeError("export failed")

    monkeypatch.setattr(onnx_export, "export_onnx", failing_export)
    with pytest.raises(RuntimeError, match="export failed"):
        make_backend(loaded, "onnx")
    assert list(scratch.iterdir()) == []
    # an export into a workdir the caller chose stays there
    monkeypatch.setattr(onnx_export, "export_onnx", copy_export)
    backend = make_backend(loaded, "onnx", workdir=tmp_path / "kept")
    del backend
    gc.collect()
    assert (tmp_path / "kept" / "model.onnx").is_file()


def test_stage_summary_statistics_by_hand():
    """``summary()`` of three samples 1, 2 and 6 ms: mean 3 ms, median 2 ms, and numpy's linear
    percentiles (p90 = 2 + 0.8 x 4 = 5.2 ms, p99 = 2 + 0.98 x 4 = 5.92 ms); stages in pipeline
    order with ``total`` last."""
    t = StageTimer()
    for s in (0.001, 0.002, 0.006):
        t.add("total", s)
        t.add("decode", s / 2)
    row = t.summary()["total"]
    assert row["n"] == 3
    assert row["mean_ms"] == pytest.approx(3.0) and row["p50_ms"] == pytest.approx(2.0)
    assert row["p90_ms"] == pytest.approx(5.2) and row["p99_ms"] == pytest.approx(5.92)
    assert list(t.summary()) == ["decode", "total"] and t.summary()["decode"]["mean_ms"] == pytest.approx(1.5)


def test_replay_asks_for_at_most_the_frames_the_sequence_has():
    from deepfuse.live import _frames_to_replay

    assert _frames_to_replay(10, 50, 2) == (10, 2)  # 50 asked of 10: all 10 replayed
    assert _frames_to_replay(10, 4, 0) == (4, 0)
    assert _frames_to_replay(10, None, 3) == (10, 3)


def test_replay_schedule_and_late_frames_on_a_fake_clock(monkeypatch):
    """replay on a fake clock (every cost a power of two of seconds, so the sums are exact): at
    8 Hz frame i arrives at i/8 s; a frame is late when it finishes strictly after the next one
    arrives, and a late frame delays the next one's start (throttle waits only for arrivals)."""
    from types import SimpleNamespace

    import deepfuse.inference
    import deepfuse.live
    import deepfuse.predict
    from deepfuse.live import replay

    now = [100.0]
    monkeypatch.setattr(deepfuse.live, "time", SimpleNamespace(perf_counter=lambda: now[0],
                        sleep=lambda s: now.__setitem__(0, now[0] + s)))  # fmt: skip
    cost = [0.0625, 0.1875, 0.0625, 0.0625, 0.125]  # frame 1 overruns; frame 2 ends exactly at 3/8 s
    starts: list[float] = []

    def fake_run(loaded, backend, cams, mattes, bq, centers, tm, **kw):
        starts.append(now[0] - 100.0)
        now[0] += cost[(len(starts) - 1) % len(cost)]
        z = np.zeros((1, 21, 3))
        return {"stage1": z, "stage2": z, "centers": centers, "confidence": z[..., 0], "expected_error": z[..., 0]}

    class FakeEstimator:
        voxeliser = "rust"

        def __init__(self, *a, **kw):
            self.tracker = SimpleNamespace(center=lambda m: np.zeros(3), update=lambda c: None)

    monkeypatch.setattr(deepfuse.predict, "run_frames", fake_run)
    monkeypatch.setattr(deepfuse.inference, "Estimator", FakeEstimator)
    seq = SimpleNamespace(frame_rate=8.0, num_frames=5, matte_cameras=[], bone_quats=np.zeros((5, 13, 4)),
                          iter_mattes=lambda a, b: iter([np.zeros((1, 2, 2), np.uint8)] * (b - a)))  # fmt: skip
    loaded = SimpleNamespace(device="cpu", config=SimpleNamespace(vision_only=True))
    res = replay(loaded, None, seq, warmup=0)
    # arrivals 0, .125, .25, .375, .5; frame 2 starts when frame 1 ends (.3125), frame 3 on arrival
    assert starts == [0.0, 0.125, 0.3125, 0.375, 0.5]
    assert res["late_frames"] == 1 and res["frames"] == res["timed_frames"] == 5
    assert res["hz"] == pytest.approx(5 / 0.625) and res["fps"] == res["capture_fps"] == 8.0
    # back to back: each frame starts when the one before ends; frame 1 ends at exactly 2/8 s
    # after the start, when frame 2 would have arrived: not late
    res = replay(loaded, None, seq, warmup=0, throttle=False)
    assert starts[5:] == [0.625 + s for s in (0.0, 0.0625, 0.25, 0.3125, 0.375)]
    assert res["late_frames"] == 0 and res["hz"] == pytest.approx(5 / 0.5) and not res["throttled"]
