"""Tests of ``deepfuse evaluate`` and the prediction API (python/deepfuse/evaluation.py) on a tiny
synthetic capture and a tiny checkpoint."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse.cli import main as cli_main
from deepfuse.data.torch_data import ShardTorchDataset
from deepfuse.evaluation import Predictor, evaluate_checkpoint, predict, predict_mattes
from deepfuse.metrics import read_csv, read_json
from deepfuse.train import load_weights, train
from test_train import TINY, tiny_capture  # shared, cached tiny capture


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """(TotalCapture root, converted shard folder, fusion weights, vision weights)."""
    from deepfuse.data.convert import ConvertConfig, convert

    base = tmp_path_factory.getbasetemp()
    root, tr, va = tiny_capture(str(base / "tiny_capture"))
    shards = base / "eval_shards"
    convert(root, shards, ConvertConfig(center="gt", resolution=32, voxel_size=70.0), progress=False)
    out = {}
    for lab, vision in (("fusion", False), ("vision", True)):
        cfg = {"name": lab, "seed": 0, "model": dict(TINY, vision_only=vision), "optim": {"lr": 2e-3},
               "train": {"epochs": 100, "max_steps": 20, "batch_size": 8, "log_every": 5, "checkpoint_every": 10,
                         "validate_at_start": False, "progress": False}}  # fmt: skip
        s = train(cfg, out_dir=base / f"run_{lab}", datasets=(ShardTorchDataset(tr, max_shift=1), None), resume=False)
        out[lab] = s["weights"]
    return root, shards, out["fusion"], out["vision"]


def test_predict_maps_local_predictions_back_to_world(tiny_run):
    """predict() on a grid of any centre/yaw returns world coordinates: checked against the
    model's own local output mapped by hand."""
    root, shards, fusion, _ = tiny_run
    model, meta = load_weights(fusion)
    from deepfuse.data.shards import ShardDataset

    ds = ShardDataset(shards, float_dtype=np.float64)
    it = ds[3]
    yaw = 0.0
    p = predict((model, meta), it["mcv"][None], it["bone_quats"][None], it["center"][None], yaw)
    from deepfuse.data.torch_data import bone_directions_local, pool_mcv

    with torch.no_grad():
        x = pool_mcv(torch.as_tensor(it["mcv"][None]), 2)
        d = torch.as_tensor(
            bone_directions_local(it["bone_quats"][None], 0.0, meta["input"]["bone_directions"]), dtype=torch.float32
        )
        out = model(x, d)
    grid = df.VoxelGrid(tuple(it["center"]), yaw, 8, 280.0)  # the heatmap grid of the tiny model
    idx = out["j2"][0].double().numpy() / 280.0 + 3.5
    np.testing.assert_allclose(p["stage2"][0], grid.to_world(idx), atol=1e-3)
    assert p["stage1"].shape == (1, 21, 3)


def test_predict_mattes_and_predictor_agree_with_volumes(tiny_run):
    root, _, fusion, _ = tiny_run
    from deepfuse.data import TotalCapture

    tc = TotalCapture(root)
    seq = tc.open(4, "walking2")
    mattes = [seq.mattes(i) for i in range(3)]
    bq = seq.bone_quats[:3]
    p = predict_mattes(fusion, mattes, tc.cameras, bq, center_mode="gt", joints=seq.joints[:3])
    np.testing.assert_allclose(p["centers"], seq.joints[:3, 0], atol=1e-9)
    err_gt = np.linalg.norm(p["stage2"] - seq.joints[:3], axis=-1).mean()
    live = Predictor(fusion, tc.cameras, center_mode="previous", device="cpu")
    outs = [live(m, q) for m, q in zip(mattes, bq)]
    assert all(o["stage2"].shape == (21, 3) for o in outs)
    # the second frame is centred on the first frame's stage-2 root
    np.testing.assert_allclose(outs[1]["center"], outs[0]["stage2"][0], atol=1e-9)
    err_live = np.mean([np.linalg.norm(o["stage2"] - j, axis=-1).mean() for o, j in zip(outs, seq.joints[:3])])
    assert err_gt < 600 and err_live < 600  # a 20-step model: sanity only


def test_evaluate_cli_writes_json_csv_and_plots(tiny_run, tmp_path, capsys):
    root, shards, fusion, vision = tiny_run
    out = tmp_path / "ev"
    rc = cli_main(["evaluate", str(fusion), str(shards), "--out", str(out), "--compare", f"vision={vision}",
                   "--split", "all", "--stride", "2", "--camera-subset", "no_cam8=1,2,3,4,5,6,7", "--no-progress"])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "stage2_fusion" in printed and "grid_centre" in printed
    res = read_json(out / "metrics.json")
    meta = res["meta"]
    assert meta["grid_centre"] == "gt" and meta["stride"] == 2
    assert set(meta["methods"]) == {"stage1_fusion", "stage2_fusion", "stage1_vision", "stage2_vision", "grid_centre"}
    assert meta["camera_subsets"] == ["all", "no_cam8"]
    r = res["results"]["stage2_fusion"]
    assert set(r) == {"tc21", "tc16"}
    block = r["tc21"]["mpjpe"]
    for kind in ("sequence", "subject", "seen", "partial", "camera_subset", "grid_centre"):
        assert kind in block["groups"], kind
    assert set(block["groups"]["seen"]) == {"seen", "unseen"}
    assert len(block["per_joint"]) == 21 and len(r["tc16"]["mpjpe"]["per_joint"]) == 16
    base = res["results"]["grid_centre"]["tc21"]["mpjpe"]["overall"]["value"]
    assert 100 < base < 1000
    rows = read_csv(out / "metrics.csv")
    assert {row["method"] for row in rows} >= {"stage2_fusion", "grid_centre"}
    for name in (
        "per_joint_tc21.png",
        "per_joint_tc16.png",
        "skeletons.png",
        "mcv_slices.png",
        "report.md",
        "predictions.npz",
    ):
        assert (out / name).is_file(), name
    assert list(out.glob("sequence_*.png"))
    npz = np.load(out / "predictions.npz")
    assert npz["pred_stage2_fusion"].shape == npz["gt"].shape
    # the world-frame predictions reproduce the reported overall error
    all_cams = npz["camera_subset"] == "all"
    e = np.linalg.norm(npz["pred_stage2_fusion"][all_cams] - npz["gt"][all_cams], axis=-1).mean()
    assert math.isclose(e, block["groups"]["camera_subset"]["all"]["value"], rel_tol=1e-9)


def test_evaluate_on_a_totalcapture_root_with_two_centring_modes(tiny_run, tmp_path):
    root, _, fusion, _ = tiny_run
    res = evaluate_checkpoint(fusion, root, out_dir=tmp_path / "ev", split="test", grid_centre="gt,hull", max_frames=6,
                              plots=False)  # fmt: skip
    meta = res["result"]["meta"]
    assert meta["grid_centre_modes"] == ["gt", "hull"]
    groups = res["result"]["results"]["stage2"]["tc21"]["mpjpe"]["groups"]["grid_centre"]
    assert groups["gt"]["count"] == groups["hull"]["count"] == 6
    assert (tmp_path / "ev" / "metrics.json").is_file() and (tmp_path / "ev" / "metrics.csv").is_file()


def test_evaluate_cli_reports_bad_input(tmp_path, capsys):
    assert cli_main(["evaluate", str(tmp_path / "missing.safetensors"), str(tmp_path)]) == 2
    assert "missing.safetensors" in capsys.readouterr().err
