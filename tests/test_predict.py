"""``deepfuse predict`` on a tiny synthetic capture whose ``vicon/`` folder is removed.

The capture (1 sequence, 8 frames, 240x135 mattes) and the random-initialised tiny model (16^3
input of 140 mm) are made once per module; a whole predict run takes a second or two.
"""

from __future__ import annotations

import json
import shutil

import av
import ezc3d
import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse.cli import main as cli_main
from deepfuse.data import TotalCapture
from deepfuse.errors import FormatError
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.outputs import read_c3d, read_csv, read_npz
from deepfuse.sample import InputSpec
from deepfuse.skeleton import IMU_BONE_DIRECTION, TC_JOINTS
from deepfuse.weights import save_weights

FRAMES = 8
TINY = dict(input_resolution=16, voxel_size=140.0, heatmap_resolution=8, stem_channels=4, stem_stride=1, channels=8,
            channel_increase=4, depth=1, num_blocks=1)  # fmt: skip


def tiny_weights(path, num_cameras: int = 8, seed: int = 0, **kw):
    torch.manual_seed(seed)
    net = DeepFuse(DeepFuseConfig(num_cameras=num_cameras, **TINY, **kw))
    spec = InputSpec(resolution=16, voxel_size=140.0, num_cameras=num_cameras,
                     bone_directions=None if kw.get("vision_only") else IMU_BONE_DIRECTION.tolist())  # fmt: skip
    return save_weights(net, path, spec)


def tiny_root(base, frames: int = FRAMES, keep_vicon: bool = False):
    """A TotalCapture-layout capture of S4 walking2 (``vicon/`` removed unless ``keep_vicon``)."""
    from deepfuse.synth import generate

    root = base / ("tc_gt" if keep_vicon else "tc")
    generate(root, subjects=(4,), sequences={4: ["walking2"]}, frames=frames, seed=2, render_scale=0.125,
             progress=False, frame_mismatch=False)  # fmt: skip
    if not keep_vicon:
        shutil.rmtree(root / "vicon")
    return root


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    base = tmp_path_factory.mktemp("predict")
    return tiny_root(base), tiny_weights(base / "w.safetensors"), base


def _run(argv):
    return cli_main([str(a) for a in argv])


def _fails(capsys, argv, *needles, rc=None):
    code = _run(["predict", *argv, "--no-progress"])
    err = capsys.readouterr().err
    assert code != 0 and (rc is None or code == rc), (code, err)
    lines = [ln for ln in err.strip().splitlines() if ln.startswith("deepfuse predict")]
    assert "Traceback" not in err and lines, err
    for n in needles:
        assert n in lines[-1], (n, err)
    return lines[-1]


def test_reader_without_vicon_gives_samples_without_ground_truth(setup):
    root, _, _ = setup
    seq = TotalCapture(root).open(4, "walking2")
    assert not seq.has_ground_truth and seq.num_frames == FRAMES
    s = seq.frame(3)
    assert s.joints is None and s.joint_quats is None and s.partial is None
    assert s.bone_quats.shape == (13, 4) and np.shape(s.mattes)[0] == 8
    with pytest.raises(FormatError, match="gt_skel_gbl_pos.txt"):
        seq.joints  # noqa: B018 -- ground truth is needed here: a clear error naming the file


def test_predict_writes_every_output(setup, tmp_path, capsys):
    root, weights, _ = setup
    out = tmp_path / "out"
    rrd = tmp_path / "rec.rrd"
    assert _run(["predict", weights, root, "--out", out, "--batch-size", "3", "--render", "--render-cameras", "1,5",
                 "--rerun", rrd, "--no-progress", "--log-level", "error"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "S4_walking2: 8 frames" in printed and "stage 1" in printed
    names = {p.name for p in out.iterdir()}
    assert {"S4_walking2.npz", "S4_walking2.csv", "S4_walking2.c3d", "S4_walking2.mp4", "summary.json"} <= names
    assert rrd.is_file() and rrd.stat().st_size > 1000
    track = read_npz(out / "S4_walking2.npz")
    assert track.names == TC_JOINTS and track.frames.tolist() == list(range(FRAMES))
    assert track.joints.shape == (FRAMES, 21, 3) and track.centers.shape == (FRAMES, 3)
    assert track.confidence.shape == (FRAMES, 21) and 0 <= track.confidence.min() <= track.confidence.max() <= 1
    # the same frames through the public Estimator (hull centring, one batch) give the same joints
    seq = TotalCapture(root).open(4, "walking2")
    est = df.Estimator(weights, seq.matte_cameras, center="hull", device="cpu")
    ref = est.predict_batch(list(seq.iter_mattes()), seq.bone_quats)
    np.testing.assert_allclose(track.centers, ref["centers"], atol=1e-9)
    np.testing.assert_allclose(track.joints, ref["stage2"], atol=1e-3)
    # C3D read back by an independent reader (ezc3d) and by ours: the joints to 1e-3 mm
    c = ezc3d.c3d(str(out / "S4_walking2.c3d"))
    pts = np.transpose(c["data"]["points"][:3], (2, 1, 0))  # (N, M, 3)
    assert c["parameters"]["POINT"]["LABELS"]["value"] == list(TC_JOINTS)
    assert c["parameters"]["POINT"]["UNITS"]["value"][0].strip() == "mm"
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(60.0)
    np.testing.assert_allclose(pts, track.joints, atol=1e-3, rtol=0)
    labels, pts2, rate, first = read_c3d(out / "S4_walking2.c3d")
    assert labels == TC_JOINTS and rate == pytest.approx(60.0) and first == 1
    np.testing.assert_allclose(pts2, track.joints, atol=1e-3, rtol=0)
    csv = read_csv(out / "S4_walking2.csv")
    np.testing.assert_allclose(csv.joints, track.joints, atol=1e-6)
    np.testing.assert_allclose(csv.confidence, track.confidence, atol=1e-6)
    with av.open(str(out / "S4_walking2.mp4")) as v:
        frames = [f.to_ndarray(format="rgb24") for f in v.decode(video=0)]
    assert len(frames) == FRAMES and frames[0].ndim == 3
    summary = json.loads((out / "summary.json").read_text())
    assert summary["center"] == "hull" and summary["backend"] == "torch" and summary["num_frames"] == FRAMES
    assert summary["stages"]["voxelise"]["n"] == 3  # 8 frames in batches of 3


def test_tracked_centring_follows_the_last_estimate(setup, tmp_path):
    root, weights, _ = setup
    assert _run(["predict", weights, root, "--out", tmp_path, "--centre", "tracked", "--max-frames", "5",
                 "--stride", "2", "--no-progress"]) == 0  # fmt: skip
    t = read_npz(tmp_path / "S4_walking2.npz")
    assert t.frames.tolist() == [0, 2, 4, 6]
    np.testing.assert_allclose(t.centers[1:], t.joints[:-1, 0], atol=1e-9)  # root of the previous frame
    c3d_labels, pts, rate, _ = read_c3d(tmp_path / "S4_walking2.c3d")
    assert rate == pytest.approx(30.0)  # every 2nd frame of 60 Hz


def test_score_needs_ground_truth_and_reports_the_correlation(setup, tmp_path, capsys):
    root, weights, base = setup
    _fails(capsys, [weights, root, "--out", tmp_path / "a", "--score"], "needs ground truth", "gt_skel_gbl_pos.txt")
    gt_root = tiny_root(base, keep_vicon=True)
    assert _run(["predict", weights, gt_root, "--out", tmp_path / "b", "--score", "--no-progress"]) == 0
    stats = json.loads((tmp_path / "b" / "confidence_vs_error.json").read_text())
    t = read_npz(tmp_path / "b" / "S4_walking2.npz")
    err = np.linalg.norm(t.joints - TotalCapture(gt_root).open(4, "walking2").joints, axis=-1)
    from scipy import stats as st

    assert stats["n"] == err.size
    assert stats["spearman"] == pytest.approx(st.spearmanr(t.confidence.ravel(), err.ravel()).statistic, abs=1e-9)
    assert stats["mpjpe_mm"] == pytest.approx(err.mean())
    assert sum(b["n"] for b in stats["bins"]) == err.size
    assert (tmp_path / "b" / "confidence_vs_error.png").stat().st_size > 1000


def test_calibrated_weights_give_expected_errors_everywhere(setup, tmp_path, capsys):
    """Weights with a confidence calibration: predict writes the expected errors it gives for the
    written confidences, --score compares them with the actual errors, the Estimator returns them."""
    from scipy import stats as st

    from deepfuse.confidence import ConfidenceCalibration
    from deepfuse.weights import add_calibration

    root, weights, base = setup
    rng = np.random.default_rng(1)
    c = rng.uniform(0, 0.2, size=(40, 21))
    cal = ConfidenceCalibration.fit(c, 50 + 400 * (0.2 - c) + np.arange(21), source="test")
    w = add_calibration(weights, cal, out=tmp_path / "cal.safetensors")
    gt_root = base / "tc_gt" if (base / "tc_gt").exists() else tiny_root(base, keep_vicon=True)
    assert _run(["predict", w, gt_root, "--out", tmp_path / "p", "--score", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    t = read_npz(tmp_path / "p" / "S4_walking2.npz")
    np.testing.assert_allclose(t.expected_error, cal.expected_error(t.confidence), rtol=1e-12)
    rows = read_csv(tmp_path / "p" / "S4_walking2.csv")
    np.testing.assert_allclose(rows.expected_error, t.expected_error, atol=1e-6)
    x = json.loads((tmp_path / "p" / "confidence_vs_error.json").read_text())["expected_error"]
    err = np.linalg.norm(t.joints - TotalCapture(gt_root).open(4, "walking2").joints, axis=-1)
    assert x["n"] == err.size and sum(b["n"] for b in x["bins"]) == err.size
    assert x["spearman"] == pytest.approx(st.spearmanr(t.expected_error.ravel(), err.ravel()).statistic, abs=1e-9)
    assert x["mean_abs_diff_mm"] == pytest.approx(np.abs(t.expected_error - err).mean())
    assert (tmp_path / "p" / "expected_vs_error.png").stat().st_size > 1000
    assert "expected error (the weights' calibration) vs error" in printed
    # Uncalibrated weights write no expected errors.
    assert _run(["predict", weights, root, "--out", tmp_path / "u", "--no-progress"]) == 0
    assert read_npz(tmp_path / "u" / "S4_walking2.npz").expected_error is None
    # The Estimator: confidence always, expected errors for calibrated weights.
    ds = TotalCapture(gt_root)
    seq = ds.open(4, "walking2")
    mattes = [seq.mattes(f) for f in range(2)]
    for path, calibrated in ((w, True), (weights, False)):
        est = df.Estimator(path, seq.matte_cameras, center="hull", device="cpu")
        one = est(mattes[0], seq.bone_quats[0])
        many = est.predict_batch(mattes, seq.bone_quats[:2])
        assert one["confidence"].shape == (21,) and many["confidence"].shape == (2, 21)
        assert ("expected_error" in one) == calibrated == ("expected_error" in many)
        if calibrated:
            np.testing.assert_allclose(one["expected_error"], cal.expected_error(one["confidence"]))
            np.testing.assert_allclose(many["expected_error"], cal.expected_error(many["confidence"]))


def test_bad_input_ends_in_one_line_errors(setup, tmp_path, capsys):
    root, weights, base = setup
    out = tmp_path / "o"
    _fails(capsys, [tmp_path / "none.safetensors", root, "--out", out], "none.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"nope")
    _fails(capsys, [junk, root, "--out", out], "junk.safetensors")
    _fails(capsys, [weights, tmp_path / "missing_root", "--out", out], "missing_root")
    empty = tmp_path / "empty"
    (empty / "imu").mkdir(parents=True)
    shutil.copy(root / "calibration.cal", empty / "calibration.cal")
    _fails(capsys, [weights, empty, "--out", out], "no sequence to predict")
    _fails(capsys, [weights, root, "--out", out, "--render", "--render-cameras", "1,9"], "render-cameras", "1..8",
           rc=2)  # fmt: skip
    _fails(capsys, [weights, root, "--out", out, "--sequences", "acting9"], "no sequence")
    a_file = tmp_path / "file"
    a_file.write_text("x")
    _fails(capsys, [weights, root, "--out", a_file / "sub"], "not a folder", rc=1)  # an unusable output path
    four = tiny_weights(base / "w4.safetensors", num_cameras=4)
    _fails(capsys, [four, root, "--out", out], "8 cameras", "takes 4", rc=2)
    _fails(capsys, [weights, root, "--out", out, "--backend", "onnx", "--onnx", tmp_path / "no.onnx"], "no.onnx", rc=1)
    # argparse errors are one line too (exit 2)
    _fails(capsys, [weights, root, "--out", out, "--center", "gt"], "expected one of tracked, hull", rc=2)
    _fails(capsys, [weights, root, "--out", out, "--batch-size", "0"], "batch-size", rc=2)
    assert not out.exists()


def test_unwritable_outputs_are_refused_before_predicting(setup, tmp_path, capsys):
    """--rerun DIR used to run the whole prediction, then fail naming a temporary file, leave that
    file beside DIR and the npz/csv/c3d without summary.json; now refused up front, naming it
    (exit 1, as every unusable output path: it was 2)."""
    root, weights, _ = setup
    folder = tmp_path / "wdir"
    folder.mkdir()
    out = tmp_path / "p2"
    last = _fails(capsys, [weights, root, "--out", out, "--rerun", folder], "rerun:", f"{folder} is a folder", rc=1)
    assert ".tmp-" not in last
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["wdir"]
    (out / "S4_walking2.c3d").mkdir(parents=True)  # an output file that is a folder
    _fails(capsys, [weights, root, "--out", out], "out:", "S4_walking2.c3d is a folder", rc=1)
    assert [p.name for p in out.iterdir()] == ["S4_walking2.c3d"]


def test_the_scored_outputs_are_checked_up_front(tmp_path):
    """With score, predict_capture also writes confidence_vs_error.* and expected_vs_error.png:
    each is checked before any frame is predicted."""
    from deepfuse.errors import ArgumentError
    from deepfuse.predict import _check_targets

    for name in ("confidence_vs_error.json", "confidence_vs_error.png", "expected_vs_error.png"):
        out = tmp_path / name.replace(".", "_")
        (out / name).mkdir(parents=True)
        _check_targets(out, ["S4_walking2"], rerun=None, render=False, score=False)
        with pytest.raises(ArgumentError, match=f"out: .*{name} is a folder"):
            _check_targets(out, ["S4_walking2"], rerun=None, render=False, score=True)


def test_predict_onnx_backend_checks_its_export_target(setup, tmp_path, capsys):
    """The call site's condition: --backend onnx without --onnx refuses a model.onnx folder in
    --out before exporting or predicting (exit 1: an unusable output path)."""
    root, weights, _ = setup
    out = tmp_path / "onnx_out"
    (out / "model.onnx").mkdir(parents=True)
    _fails(capsys, [weights, root, "--out", out, "--backend", "onnx"], "--out:", "model.onnx is a folder", rc=1)
    assert [p.name for p in out.iterdir()] == ["model.onnx"]


def test_the_onnx_export_and_the_folder_are_checked_up_front(tmp_path, monkeypatch):
    """The ONNX backend without --onnx exports model.onnx into --out: a folder of that name is
    refused before any frame (it used to fail after loading, from the exporter); and --out's
    nearest existing folder must accept a new file (one probe, as live does)."""
    from deepfuse import _atomic
    from deepfuse.errors import ArgumentError
    from deepfuse.predict import _check_targets

    out = tmp_path / "o"
    (out / "model.onnx").mkdir(parents=True)
    _check_targets(out, ["S4_walking2"], rerun=None, render=False, score=False)  # torch, or --onnx given
    with pytest.raises(ArgumentError, match=r"out: .*model\.onnx is a folder"):
        _check_targets(out, ["S4_walking2"], rerun=None, render=False, score=False, export_onnx=True)
    probed = []

    def refuse(folder, name=""):
        probed.append(str(folder))
        raise PermissionError(13, "Permission denied", str(folder))

    monkeypatch.setattr(_atomic, "probe_write", refuse)
    with pytest.raises(ArgumentError, match=r"out: .*summary\.json cannot be written \(Permission denied in "):
        _check_targets(tmp_path / "new" / "p", ["S4_walking2"], rerun=None, render=False, score=False)
    assert probed == [str(tmp_path)]  # the nearest existing folder, probed once


def _near(img, color, tol=60):
    return int((np.abs(img.astype(int) - np.array(color)).max(axis=-1) < tol).sum())


def test_evaluate_render_draws_ground_truth_beside_the_prediction(setup, tmp_path, capsys):
    from deepfuse.render import GT_COLOR, PRED_COLOR

    _, weights, base = setup
    gt_root = tiny_root(base, keep_vicon=True)
    out = tmp_path / "ev"
    rc = _run(["evaluate", weights, gt_root, "--out", out, "--split", "all", "--no-plots", "--render",
               "--render-cameras", "2,6", "--no-progress", "--device", "cpu"])  # fmt: skip
    assert rc == 0, capsys.readouterr().err
    with av.open(str(out / "video_S4_walking2.mp4")) as v:
        frames = [f.to_ndarray(format="rgb24") for f in v.decode(video=0)]
    assert len(frames) == FRAMES
    assert _near(frames[0], GT_COLOR) > 50 and _near(frames[0], PRED_COLOR) > 50  # both skeletons drawn
    # a bad camera number is a usage error before anything is evaluated
    assert _run(["evaluate", weights, gt_root, "--out", tmp_path / "x", "--render", "--render-cameras", "9"]) == 2
    assert "render-cameras" in capsys.readouterr().err and not (tmp_path / "x").exists()


def test_predict_on_a_human36m_root_without_poses(tmp_path, capsys):
    """Human3.6M layout, poses removed, a vision-only 4-camera 17-joint model: every output."""
    from deepfuse.predict import skeleton_parents
    from deepfuse.skeleton import H36M_17_NAMES
    from deepfuse.synth import h36m as sh
    from reference import h36m_calibration_dir

    calib = h36m_calibration_dir()
    if not (calib / "camera-parameters.json").is_file():
        pytest.skip("no Human3.6M calibration (see tests/reference.py)")
    root = sh.generate_h36m(tmp_path / "h36m", subjects=(9,), actions=("Greeting",), frames=3, seed=3,
                            calibration=calib, progress=False)  # fmt: skip
    for p in root.glob("S*/MyPoseFeatures"):
        shutil.rmtree(p)
    torch.manual_seed(0)
    cfg = DeepFuseConfig(num_cameras=4, num_joints=17, vision_only=True, imu_bone_start=(0,) * 13, **TINY)
    spec = InputSpec(resolution=16, voxel_size=140.0, num_cameras=4, num_joints=17, joint_set="h36m17")
    weights = save_weights(DeepFuse(cfg), tmp_path / "v.safetensors", spec)
    out = tmp_path / "out"
    assert _run(["predict", weights, root, "--out", out, "--sequences", "greeting_1", "--render", "--no-progress"]) == 0
    t = read_npz(out / "S9_Greeting_1.npz")
    assert t.names == H36M_17_NAMES and t.joints.shape == (3, 17, 3) and t.frames.tolist() == [0, 1, 2]
    labels, pts, rate, _ = read_c3d(out / "S9_Greeting_1.c3d")
    assert labels == H36M_17_NAMES and rate == pytest.approx(50.0)
    np.testing.assert_allclose(pts, t.joints, atol=1e-3, rtol=0)
    assert (out / "S9_Greeting_1.mp4").is_file()
    # the drawing tree: each joint's nearest ancestor among the 17 in Human3.6M's 32-joint tree
    assert skeleton_parents(17) == (-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 9, 7, 11, 12, 7, 14, 15)
    capsys.readouterr()
    _fails(capsys, [tiny_weights(tmp_path / "w.safetensors", num_cameras=4), root, "--out", out], "no IMUs", rc=2)
    _fails(capsys, [weights, root, "--out", tmp_path / "s", "--score"], "needs ground truth", "D3_Positions")
    # a TotalCapture split on a Human3.6M root is refused (it was ignored: every trial predicted)
    _fails(capsys, [weights, root, "--out", tmp_path / "t", "--split", "test"], "--split: 'test' is a TotalCapture split",
           rc=2)  # fmt: skip
    from deepfuse.errors import ArgumentError
    from deepfuse.predict import predict_capture

    with pytest.raises(ArgumentError, match=r"^split: 'train' is a TotalCapture split; a Human3\.6M root takes none"):
        predict_capture(weights, root, tmp_path / "u", split="train", device="cpu")
    assert not (tmp_path / "t").exists() and not (tmp_path / "u").exists()


@pytest.fixture(scope="module")
def exported(setup):
    _, weights, base = setup
    path = base / "w.onnx"
    assert _run(["export", weights, "--onnx", path]) == 0
    return path


def test_onnx_backend_gives_the_pytorch_joints(setup, exported, tmp_path, capsys):
    root, weights, base = setup
    assert _run(["predict", weights, root, "--out", tmp_path / "pt", "--no-progress"]) == 0
    assert _run(["predict", weights, root, "--out", tmp_path / "ox", "--backend", "onnx", "--onnx", exported,
                 "--no-progress"]) == 0  # fmt: skip
    a, b = read_npz(tmp_path / "pt" / "S4_walking2.npz"), read_npz(tmp_path / "ox" / "S4_walking2.npz")
    np.testing.assert_allclose(b.joints, a.joints, atol=1e-3, rtol=0)
    np.testing.assert_allclose(b.confidence, a.confidence, atol=1e-4)
    summary = json.loads((tmp_path / "ox" / "summary.json").read_text())
    assert summary["backend"] == "onnx" and "network" in summary["stages"] and "stage1" not in summary["stages"]
    capsys.readouterr()
    assert _run(["live", root, "--weights", weights, "--backend", "onnx", "--onnx", exported, "--max-frames", "3",
                 "--no-throttle", "--warmup", "1"]) == 0  # fmt: skip
    assert "network (ONNX graph)" in capsys.readouterr().out
    # a graph exported from other weights is refused, not silently used
    other = tiny_weights(base / "other.safetensors", seed=5)
    _fails(capsys, [other, root, "--out", tmp_path / "bad", "--backend", "onnx", "--onnx", exported],
           "does not reproduce", rc=2)  # fmt: skip


def test_predict_capture_names_every_split_and_takes_previous_for_tracked(setup, tmp_path):
    from deepfuse.predict import predict_capture

    root, weights, _ = setup
    with pytest.raises(df.ArgumentError, match=r"split: unknown split 'bogus'; expected one of all, train, test"):
        predict_capture(weights, root, tmp_path / "a", split="bogus", progress=False)
    with pytest.raises(df.ArgumentError, match=r"center: expected one of tracked, hull \(or previous\)"):
        predict_capture(weights, root, tmp_path / "b", center="gt", progress=False)
    s = predict_capture(weights, root, tmp_path / "c", center="previous", max_frames=2, progress=False)
    assert s["center"] == "tracked" and s["num_frames"] == 2


@pytest.mark.parametrize("bad", [0, -3, 2.5, True, "16"])
def test_api_batch_size_errors_name_the_parameter(setup, tmp_path, bad):
    """The Python API's error names ``batch_size`` (the command line says ``--batch-size``, which
    argparse checks first); nothing is written."""
    from deepfuse.errors import ArgumentError
    from deepfuse.predict import predict_capture

    root, weights, _ = setup
    with pytest.raises(ArgumentError, match=r"^batch_size: expected a positive integer, got "):
        predict_capture(weights, root, tmp_path / "out", batch_size=bad)
    assert not (tmp_path / "out").exists()


def test_api_frame_and_camera_errors_name_the_parameters(setup, tmp_path):
    """``predict_capture``'s errors name its parameters (``cameras_to_render``, ``max_frames``,
    ``stride``), the command line's name the options (``--render-cameras``, ...); the shared
    :func:`~deepfuse.predict.render_cameras` names ``render_cameras`` by default."""
    from deepfuse.errors import ArgumentError
    from deepfuse.predict import frame_indices, predict_capture, render_cameras

    root, weights, _ = setup
    with pytest.raises(
        ArgumentError, match=r"^cameras_to_render: expected 1-4 distinct camera numbers in 1\.\.8, got \[9\]"
    ):
        predict_capture(weights, root, tmp_path / "out", render=True, cameras_to_render=[9], device="cpu")
    assert not (tmp_path / "out").exists()
    with pytest.raises(ArgumentError, match=r"^render_cameras: expected 1-4 distinct"):
        render_cameras([1, 1], 8)
    with pytest.raises(ArgumentError, match=r"^max_frames: expected a positive integer, got 0$"):
        frame_indices(10, 1, 0)
    with pytest.raises(ArgumentError, match=r"^stride: expected a positive integer, got -1$"):
        frame_indices(10, -1)
    assert frame_indices(10, 3, 2).tolist() == [0, 3]
