"""Tests of ``deepfuse evaluate`` (python/deepfuse/evaluation.py) and of estimation from mattes
(python/deepfuse/inference.py) on a tiny synthetic capture and two tiny trained models; the
refusals of a data folder given twice and of a bad ``--mattes-root``, before any evaluation, on
an untrained tiny model."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

import deepfuse as df
from console import one_error_line
from deepfuse.cli import main as cli_main
from deepfuse.data.torch_data import ShardTorchDataset
from deepfuse.errors import ArgumentError, DeepfuseError, FormatError, MissingInputError
from deepfuse.evaluation import evaluate_weights
from deepfuse.inference import predict_world
from deepfuse.metrics import read_csv, read_json
from deepfuse.train import train
from test_train import TINY, tiny_capture  # shared, cached tiny capture


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """(TotalCapture root, converted shard folder, fusion weights, vision weights)."""
    from deepfuse.data.convert import ConvertConfig, convert

    base = tmp_path_factory.getbasetemp()
    root, tr, va = tiny_capture(str(base / "tiny_capture"))
    shards = base / "eval_shards"
    if not shards.exists():
        convert(root, shards, ConvertConfig(center="gt"), progress=False)
    out = {}
    for lab, vision in (("fusion", False), ("vision", True)):
        cfg = {"name": lab, "seed": 0, "model": dict(TINY, vision_only=vision), "optim": {"lr": 2e-3},
               "train": {"epochs": 100, "max_steps": 20, "batch_size": 8, "log_every": 5, "checkpoint_every": 10,
                         "validate_at_start": False, "progress": False}}  # fmt: skip
        s = train(cfg, out_dir=base / f"run_{lab}", datasets=(ShardTorchDataset(tr, max_shift=1), None), resume=False)
        out[lab] = s["weights"]
    return root, shards, out["fusion"], out["vision"]


def test_predictions_are_the_local_output_mapped_to_the_world(tiny_run):
    """predict_world() returns the network's grid-local output mapped by the grid's own
    transform: checked against a hand-built forward pass and VoxelGrid.to_world."""
    root, shards, fusion, _ = tiny_run
    from deepfuse.data.shards import ShardDataset

    model = df.load_model(fusion, "cpu")
    assert model.spec.resolution == 32 and model.spec.voxel_size == 70.0 and model.spec.center == "gt"
    ds = ShardDataset(shards, float_dtype=np.float64)
    s = ds[3]
    p = predict_world(model, [s])
    table = np.asarray(model.spec.bone_directions)
    mcv = ds.volume(3, model.spec.grid(s.center, 0.0))
    with torch.no_grad():
        x = torch.nn.functional.avg_pool3d(torch.as_tensor(mcv[None]).float(), 2)
        d = torch.as_tensor(df.geometry.bone_directions_local(s.bone_quats[None], 0.0, table), dtype=torch.float32)
        out = model.model(x, d)
    grid = df.VoxelGrid(tuple(s.center), 0.0, 8, 280.0)  # the heatmap grid of the tiny model
    idx = out["j2"][0].double().numpy() / 280.0 + 3.5
    np.testing.assert_allclose(p["stage2"][0], grid.to_world(idx), atol=1e-3)
    assert p["stage1"].shape == (1, 21, 3)


def test_estimator_from_mattes_matches_the_shard_path(tiny_run):
    """Voxelising mattes in the Estimator around the same centres gives exactly the predictions
    of the converted shards: one input path; tracking centres frame t on frame t-1's root."""
    root, shards, fusion, _ = tiny_run
    from deepfuse.data import TotalCapture
    from deepfuse.data.shards import ShardDataset

    tc = TotalCapture(root)
    seq = tc.open(4, "walking2")
    mattes = [seq.mattes(i) for i in range(3)]
    bq = seq.bone_quats[:3]
    est = df.Estimator(fusion, tc.cameras, center="hull", device="cpu")
    p = est.predict_batch(mattes, bq, centers=seq.joints[:3, 0])
    ds = ShardDataset(shards, subjects=[4], sequences=["walking2"], float_dtype=np.float64)
    ref = predict_world(est.loaded, [ds[i] for i in range(3)])
    np.testing.assert_allclose(p["centers"], seq.joints[:3, 0], atol=1e-9)
    np.testing.assert_allclose(p["stage2"], ref["stage2"], atol=1e-4)
    live = df.Estimator(est.loaded, tc.cameras, center="previous", device="cpu")
    outs = [live(m, q) for m, q in zip(mattes, bq)]
    assert all(o["stage2"].shape == (21, 3) for o in outs)
    np.testing.assert_allclose(outs[1]["center"], outs[0]["stage2"][0], atol=1e-9)
    np.testing.assert_allclose(outs[2]["center"], outs[1]["stage2"][0], atol=1e-9)
    live.reset()
    again = live(mattes[0], bq[0])
    np.testing.assert_allclose(again["center"], outs[0]["center"], atol=1e-9)  # the hull again
    with pytest.raises(df.ArgumentError, match="center"):
        df.Estimator(est.loaded, tc.cameras, center="gt")
    with pytest.raises(df.ArgumentError, match="cameras"):
        df.Estimator(est.loaded, tc.cameras[:4])


def test_evaluate_cli_writes_json_csv_and_plots(tiny_run, tmp_path, capsys):
    """Two camera subsets (all 8 cameras, and camera 8 left out): two conditions, each scored on
    its own frames in every output (numpy on predictions.npz is the reference); no overall
    figure pools them."""
    import json

    from deepfuse.confidence import confidence_error_correlation
    from deepfuse.evaluation import read_conditions

    root, shards, fusion, vision = tiny_run
    out = tmp_path / "ev"
    rc = cli_main(["evaluate", str(fusion), str(shards), "--out", str(out), "--compare", f"vision={vision}",
                   "--split", "all", "--stride", "2", "--camera-subset", "no_cam8=1,2,3,4,5,6,7", "--no-progress"])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    names = ["gt, cameras all", "gt, cameras no_cam8"]
    assert "stage2_fusion" in printed and "## Grid centre gt, cameras no_cam8 (1,2,3,4,5,6,7)" in printed
    assert printed.count("### Overall\n") == 2 and f"x 2 conditions ({'; '.join(names)})" in printed
    res = read_json(out / "metrics.json")  # the rows comparing the conditions
    meta = res.meta
    assert meta["grid_centre"] == "gt" and meta["stride"] == 2
    assert set(res.stages) == {"stage1_fusion", "stage2_fusion", "stage1_vision", "stage2_vision", "grid_centre"}
    assert meta["camera_subsets"] == ["all", "no_cam8"] and list(meta["conditions"]) == names
    assert res.breakdowns() == ["camera_subset"] and res.joint_sets == ["tc21", "tc16"]
    assert meta["models"]["fusion"]["input_spec"]["resolution"] == 32
    npz = np.load(out / "predictions.npz")
    assert npz["pred_stage2_fusion"].shape == npz["gt"].shape and np.all(npz["frame"] % 2 == 0)
    err = np.linalg.norm(npz["pred_stage2_fusion"] - npz["gt"], axis=-1)
    pooled = err.mean()
    by = read_conditions(out / "metrics.json")
    assert list(by) == names
    conf = json.loads((out / "confidence.json").read_text())
    assert list(conf) == names
    for name, sub in zip(names, ("all", "no_cam8")):
        rows = npz["camera_subset"] == sub
        r = by[name]
        want = err[rows].mean()
        assert math.isclose(r.value("stage2_fusion", "tc21", "mpjpe"), want, rel_tol=1e-9)
        assert math.isclose(res.value("stage2_fusion", "tc21", "mpjpe", "camera_subset", sub), want, rel_tol=1e-9)
        assert r.meta["num_frames"] == rows.sum() == npz["gt"].shape[0] // 2 and r.meta["camera_subsets"] == [sub]
        for kind in ("sequence", "subject", "seen", "partial"):
            assert r.groups(kind, "stage2_fusion", "tc21"), kind
        assert set(r.groups("seen", "stage2_fusion")) == {"seen", "unseen"}
        assert len(r.groups("joint", "stage2_fusion", "tc21")) == 21
        assert len(r.groups("joint", "stage2_fusion", "tc16")) == 16
        assert 100 < r.value("grid_centre", "tc21") < 1000
        assert f"| stage2_fusion | {want:.1f} |" in printed
        # confidence statistics of this condition's frames alone
        st = conf[name]["fusion"]
        ref = confidence_error_correlation(npz["conf_stage2_fusion"][rows], err[rows])
        assert st["n"] == err[rows].size and st["spearman"] == pytest.approx(ref["spearman"], abs=1e-12)
    if not math.isclose(err[npz["camera_subset"] == "all"].mean(), pooled, rel_tol=1e-3):
        assert f"| stage2_fusion | {pooled:.1f} |" not in printed
    with pytest.raises(KeyError, match="overall"):
        res.value("stage2_fusion")  # no pooled overall figure in metrics.json
    rows = read_csv(out / "metrics.csv")
    assert {row["condition"] for row in rows} == {"", *names}
    assert {row["breakdown"] for row in rows if row["condition"] == ""} == {"camera_subset"}
    for name in names:
        for tag in ("tc21", "tc16"):
            assert (out / f"per_joint_{tag}_gt_{name.split()[-1]}.png").is_file()
    for name in ("skeletons.png", "mcv_slices.png", "report.md", "predictions.npz"):
        assert (out / name).is_file(), name
    assert not (out / "per_joint_tc21.png").exists()
    assert list(out.glob("sequence_*.png"))


def test_evaluate_on_a_totalcapture_root_with_two_centring_modes(tiny_run, tmp_path):
    root, _, fusion, _ = tiny_run
    rep = evaluate_weights(fusion, root, out_dir=tmp_path / "ev", split="test", center="gt,hull,previous",
                           max_frames=6, plots=False, batch_size=4)  # fmt: skip
    res = rep.results
    assert res.meta["grid_centre_modes"] == ["gt", "hull", "previous"]
    groups = res.groups("grid_centre", "stage2", "tc21")
    assert groups["gt"].count == groups["hull"].count == groups["previous"].count == 6
    assert (tmp_path / "ev" / "metrics.json").is_file() and (tmp_path / "ev" / "metrics.csv").is_file()
    npz = np.load(tmp_path / "ev" / "predictions.npz")
    gt_rows = npz["grid_centre"] == "gt"
    np.testing.assert_allclose(npz["center"][gt_rows], npz["gt"][gt_rows][:, 0], atol=1e-9)  # root-centred
    prev = np.flatnonzero(npz["grid_centre"] == "previous")
    # tracking: frame t is centred on the stage-2 root predicted for frame t-1
    np.testing.assert_allclose(npz["center"][prev[1:]], npz["pred_stage2"][prev[:-1], 0], atol=1e-9)
    # each centring scored on its own frames (the report's blocks), never pooled
    assert list(rep.by_centre) == ["gt", "hull", "previous"] and rep.frames_per_centre == 6
    for mode, r in rep.by_centre.items():
        rows = npz["grid_centre"] == mode
        want = np.linalg.norm(npz["pred_stage2"][rows] - npz["gt"][rows], axis=-1).mean()
        assert r.meta["num_frames"] == 6 and math.isclose(r.value("stage2", "tc21"), want, rel_tol=1e-9)
    text = (tmp_path / "ev" / "report.md").read_text()
    assert "mixed(" not in text and text.count("### Overall\n") == 3 and "frames: 18" not in text


# ------------------------------------------------------------------------------------------------
# Bad input: one-line errors, no traceback, exit code 2 for a bad option value and 1 for a
# command that failed on its files or data (each of these used to be accepted or to end in a
# traceback)
# ------------------------------------------------------------------------------------------------


def _fails(capsys, argv, *needles, rc=2):
    got = cli_main(["evaluate", *map(str, argv), "--no-progress"])
    err = capsys.readouterr().err
    assert got == rc, err
    last = err.strip().splitlines()[-1]  # argparse may print its usage above the one-line error
    assert "Traceback" not in err and last.startswith("deepfuse evaluate"), err
    for n in needles:
        assert n in last, (n, err)
    return err


def test_shard_evaluation_voxelises_the_mattes_on_the_models_grid(tiny_run, tmp_path):
    """Shards carry no grid: evaluation voxelises their packed mattes on the weights' grid (32^3 of
    70 mm), yaw 0, around the stored hull centre: the volume of the original mattes exactly."""
    root, shards, fusion, _ = tiny_run
    from deepfuse.data import TotalCapture
    from deepfuse.data.shards import ShardDataset
    from deepfuse.evaluation import Selection, ShardSource, load_models

    models = load_models(fusion, None, None, "cpu")
    src = ShardSource(shards, Selection(split="test", subjects=(4,), max_frames=3, batch_size=2), models, ["hull"])
    batches = list(src)
    samples = [x for b, mode in batches for x in b]
    assert len(samples) == 3 and {mode for _, mode in batches} == {"hull"}
    tc = TotalCapture(root)
    stored = ShardDataset(shards, subjects=[4], split="test", float_dtype=np.float64)
    for x in samples:
        seq = tc.open(x.subject, x.sequence)
        i = next(
            i
            for i in range(len(stored))
            if (stored.row(i)["sequence"], stored.row(i)["frame"]) == (x.sequence, x.frame)
        )
        np.testing.assert_array_equal(x.center, stored.row(i)["center"])  # the hull centre of the conversion
        assert x.yaw == 0.0 and x.center_mode == "hull" and x.camera_mask.all()
        grid = df.VoxelGrid(tuple(x.center), 0.0, 32, 70.0)
        np.testing.assert_array_equal(x.mcv, df.multi_channel_volume(seq.mattes(x.frame), tc.cameras, grid))


def test_evaluate_refuses_shards_packed_at_another_threshold(tiny_run, tmp_path, capsys):
    root, _, fusion, _ = tiny_run
    from deepfuse.data.convert import ConvertConfig, convert

    other = tmp_path / "shards_t06"
    convert(root, other, ConvertConfig(threshold=0.6, max_frames=2), subjects="4", progress=False)
    _fails(
        capsys,
        [fusion, other, "--out", tmp_path / "ev", "--no-plots"],
        "threshold 0.6",
        "threshold 0.5",
        str(other),
        rc=1,
    )
    assert not (tmp_path / "ev").exists()


def test_evaluate_recentres_shards_on_the_stored_hull_or_the_ground_truth(tiny_run, tmp_path, capsys):
    _, shards, fusion, _ = tiny_run
    from deepfuse.data.shards import ShardDataset

    out = tmp_path / "ok"
    assert cli_main(["evaluate", str(fusion), str(shards), "--grid-centre", "hull,gt", "--out", str(out),
                     "--no-plots", "--no-progress", "--max-frames", "2"]) == 0  # fmt: skip
    npz = np.load(out / "predictions.npz")
    assert set(npz["grid_centre"]) == {"hull", "gt"}
    gt_rows = npz["grid_centre"] == "gt"
    np.testing.assert_allclose(npz["center"][gt_rows], npz["gt"][gt_rows][:, 0], atol=1e-9)
    hull = ShardDataset(shards, split="test", center_mode="hull", float_dtype=np.float64)
    stored = {(f"S{r['subject']}", r["sequence"], r["frame"]): r["center"] for r in map(hull.row, range(len(hull)))}
    hull_rows = np.flatnonzero(~gt_rows)
    assert hull_rows.size == gt_rows.sum() > 0
    for i in hull_rows:
        key = (str(npz["subject"][i]), str(npz["sequence"][i]), int(npz["frame"][i]))
        np.testing.assert_allclose(npz["center"][i], stored[key], atol=1e-9)
    assert np.linalg.norm(npz["center"][hull_rows] - npz["center"][gt_rows], axis=-1).mean() > 5.0
    _fails(capsys, [fusion, shards, "--grid-centre", "previous", "--out", tmp_path / "ev"], "previous", "shards")


def test_evaluate_cli_reports_bad_arguments(tiny_run, tmp_path, capsys, monkeypatch):
    root, shards, fusion, _ = tiny_run
    assert cli_main(["evaluate", str(tmp_path / "missing.safetensors"), str(tmp_path)]) == 1
    assert "missing.safetensors" in capsys.readouterr().err
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"\x01\x02")
    _fails(capsys, [junk, shards], str(junk), "safetensors", rc=1)
    a_file = tmp_path / "taken"
    a_file.write_text("x")
    _fails(capsys, [fusion, shards, "--out", a_file], "out", str(a_file), "not a folder", rc=1)  # an output path: 1
    _fails(capsys, [fusion, shards, "--out", a_file / "sub"], str(a_file), "not a folder", rc=1)
    _fails(capsys, [fusion, root, "--grid-centre", "bogus"], "bogus", "gt_bbox")
    _fails(capsys, [fusion, shards, "--batch-size", "0"], "batch-size")
    _fails(capsys, [fusion, shards, "--stride", "-1"], "stride")
    _fails(capsys, [fusion, shards, "--device", "tpu"], "device", "tpu")
    # the same checks in the Python API, whatever the command line validates first
    for kw, needle in (({"center": "bogus"}, "bogus"), ({"batch_size": 0}, "batch-size"), ({"stride": 1.5}, "stride"),
                       ({"max_frames": 0}, "max-frames")):  # fmt: skip
        with pytest.raises(df.ArgumentError, match=needle):
            evaluate_weights(fusion, shards, out_dir=tmp_path / "api", **kw)
    assert not (tmp_path / "api").exists()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    _fails(capsys, [fusion, shards, "--device", "cuda"], "CUDA is not available")


@pytest.fixture(scope="module")
def eval_inputs(tmp_path_factory):
    """(TotalCapture root: S4 walking2, 4 frames at 1/8 scale; untrained tiny fusion weights)."""
    from deepfuse.inference import as_loaded
    from deepfuse.model import DeepFuse, DeepFuseConfig
    from deepfuse.synth import generate
    from deepfuse.weights import save_weights

    base = tmp_path_factory.mktemp("eval_inputs")
    generate(base / "tc", subjects=(4,), sequences=["walking2"], frames=4, render_scale=0.125, progress=False, seed=2)
    torch.manual_seed(0)
    model = DeepFuse(DeepFuseConfig(num_cameras=8, input_resolution=16, voxel_size=140.0, heatmap_resolution=8,
                                    stem_channels=8, channels=16, channel_increase=8, depth=1))  # fmt: skip
    weights = save_weights(model, base / "w.safetensors", as_loaded(model).spec)
    return base / "tc", weights


def test_evaluate_refuses_the_same_folder_twice(eval_inputs, tmp_path, capsys):
    root, weights = eval_inputs
    out = tmp_path / "ev"
    twice = f"data: '{root}' is given twice; every frame of it would be evaluated and counted twice"
    with pytest.raises(ArgumentError, match=re.escape(twice)):
        evaluate_weights(weights, [root, root], out_dir=out, device="cpu", plots=False)
    # however spelled: another spelling, a link to it
    (tmp_path / "link").symlink_to(root)
    for other in (root.parent / ".." / root.parent.name / "tc", tmp_path / "link"):
        with pytest.raises(ArgumentError, match=re.escape(f"data: '{root}' and '{other}' are the same folder")):
            evaluate_weights(weights, [str(root), other], out_dir=out, device="cpu", plots=False)
    assert not out.exists()
    assert cli_main(["evaluate", str(weights), str(root), str(root), "--out", str(out), "--no-progress"]) == 2
    one_error_line(capsys, "deepfuse evaluate: error: data: ", f"'{root}' is given twice")
    assert not out.exists()


@pytest.mark.parametrize("kind", ["missing", "file", "empty folder"])
def test_evaluate_refuses_a_bad_mattes_root_before_evaluating(eval_inputs, tmp_path, capsys, kind):
    root, weights = eval_inputs
    bad = tmp_path / "nope"
    if kind == "file":
        bad.write_text("x")
    elif kind == "empty folder":
        bad.mkdir()
    want = {"missing": "no such folder", "file": "a file, not a folder",
            "empty folder": "not a TotalCapture root (no calibration.cal or mattes/)"}[kind]  # fmt: skip
    out = tmp_path / "ev"
    assert cli_main(["evaluate", str(weights), str(root), "--out", str(out), "--mattes-root", str(bad),
                     "--no-progress", "--device", "cpu"]) == 1  # fmt: skip
    one_error_line(capsys, f"deepfuse evaluate: error: --mattes-root {bad}: {want}")
    # the documented classes (evaluation._check_mattes_root): MissingInputError (a
    # FileNotFoundError) for a missing root, FormatError for a file or a folder without the layout
    error = MissingInputError if kind == "missing" else FormatError
    with pytest.raises(error, match=re.escape(f"--mattes-root {bad}: {want}")) as info:
        evaluate_weights(weights, root, out_dir=out, device="cpu", mattes_root=bad)
    assert type(info.value) is error and isinstance(info.value, DeepfuseError)
    assert not out.exists()  # nothing evaluated, no report written


def test_evaluate_with_a_good_mattes_root_still_runs(eval_inputs, tmp_path):
    root, weights = eval_inputs
    rep = evaluate_weights(weights, root, out_dir=tmp_path / "ok", device="cpu", mattes_root=str(root), plots=False)
    assert rep.num_frames > 0 and (tmp_path / "ok" / "metrics.json").is_file()
    assert not any(k.endswith("_error") for k in rep.files), rep.files


def test_calibrate_then_evaluate_reports_the_expected_error(tiny_run, tmp_path, capsys):
    """``deepfuse calibrate`` fits the calibration on the held-out validation frames of the shards
    and writes new weights; ``evaluate`` then reports expected-error statistics on the test split
    (and only the raw-confidence ones for the uncalibrated original)."""
    import json

    from deepfuse.data.shards import ShardDataset
    from deepfuse.data.totalcapture import holdout_bounds
    from deepfuse.weights import read_weights_info

    _, shards, fusion, _ = tiny_run
    out = tmp_path / "cal.safetensors"
    assert cli_main(["calibrate", str(fusion), str(shards), "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    # The held-out end of each training sequence, counted by hand from holdout_bounds.
    tr = ShardDataset(shards, split="train")
    subj, seq, frame = (tr.column(k) for k in ("subject", "sequence", "frame"))
    n_val = 0
    for key in set(zip(subj.tolist(), seq.tolist())):
        f = frame[(subj == key[0]) & (seq == key[1])]
        n_val += int((f >= holdout_bounds(int(f.max()) + 1)[1]).sum())
    cal = read_weights_info(out).confidence_calibration
    assert n_val > 0 and cal.pairs == n_val * 21 and "split 'val'" in cal.source
    assert f"fitted on {n_val * 21} joints" in printed and "in sample" in printed
    assert read_weights_info(fusion).confidence_calibration is None  # the original is untouched
    for w, calibrated in ((out, True), (fusion, False)):
        ev = tmp_path / f"eval_{calibrated}"
        assert cli_main(["evaluate", str(w), str(shards), "--out", str(ev), "--no-plots", "--no-progress"]) == 0
        printed = capsys.readouterr().out
        st = json.loads((ev / "confidence.json").read_text())["fusion"]
        assert st["calibrated"] is calibrated and ("expected_error" in st) is calibrated
        assert ("expected error vs error Spearman" in printed) is calibrated
        z = np.load(ev / "predictions.npz")
        err = np.linalg.norm(z["pred_stage2"] - z["gt"], axis=-1)
        assert st["n"] == err.size and z["conf_stage2"].shape == err.shape
        if calibrated:
            x = cal.expected_error(z["conf_stage2"])
            assert st["expected_error"]["mean_abs_diff_mm"] == pytest.approx(np.abs(x - err).mean())


def test_calibrate_on_a_capture_root_uses_the_same_validation_frames(tiny_run, tmp_path, capsys):
    """On the TotalCapture root the ``val`` split is the same held-out frames as on its shards:
    the same pair count and, with the same (hull) centring, the same calibration."""
    from deepfuse.weights import read_weights_info

    root, shards, fusion, _ = tiny_run
    cals = []
    for name, data in (("shards", shards), ("root", root)):
        out = tmp_path / f"{name}.safetensors"
        argv = ["calibrate", str(fusion), str(data), "--out", str(out), "--center", "hull", "--no-progress"]
        assert cli_main(argv) == 0, capsys.readouterr().err
        cals.append(read_weights_info(out).confidence_calibration)
    capsys.readouterr()
    a, b = cals
    assert a.pairs == b.pairs > 0
    for ka, kb, ea, eb in zip(a.knots, b.knots, a.errors, b.errors):
        np.testing.assert_allclose(ka, kb, atol=1e-5)
        np.testing.assert_allclose(ea, eb, atol=1e-3)


def test_calibrate_reports_bad_arguments(tiny_run, tmp_path, capsys):
    root, shards, fusion, _ = tiny_run
    cases = [  # a bad value is 2; a selection that leaves no frame is 1, as for predict and convert (it was 2)
        ([str(tmp_path / "w.pt"), str(shards)], "expected released weights (.safetensors)", 2),
        ([str(fusion), str(shards), "--subjects", "9"], "no frames to calibrate on", 1),
    ]
    for argv, needle, code in cases:
        assert cli_main(["calibrate", *argv, "--no-progress"]) == code
        err = capsys.readouterr().err
        assert err.startswith("deepfuse calibrate: error:") and needle in err, err
    # a command that fails on its files exits 1, as every other command does (it used to be 2)
    missing = tmp_path / "missing.safetensors"
    assert cli_main(["calibrate", str(missing), str(shards), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("deepfuse calibrate: error:") and str(missing) in err, err
