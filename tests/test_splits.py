"""Held-out validation (docs/model.md, "Training"): the validation frames are the end of each
training sequence, disjoint from the training frames and from the test split, for both the
on-the-fly TotalCapture source and shards; the validation pass is centred as the test is; no
preset validates on the test split."""

from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from deepfuse.centering import grid_centers
from deepfuse.data import totalcapture as tc
from deepfuse.data.shards import split_indices
from deepfuse.data.totalcapture import TotalCapture, holdout_bounds
from deepfuse.sample import subject_id
from deepfuse.train import ConfigError, build_run_data, list_presets, load_config, train
from deepfuse.weights import read_weights_info

FRAMES = 40
SEQS = {1: ["walking1", "acting1", "walking2"], 4: ["walking2"]}  # S1: 2 training + 1 test, S4: test
#: Network small enough for a one-step run: 8^3 input of 280 mm (pooled from 32^3 of 70 mm).
MICRO = dict(
    preset=None, num_cameras=8, input_resolution=8, voxel_size=280.0, heatmap_resolution=4, stem_channels=4,
    stem_stride=1, channels=8, channel_increase=4, depth=1, num_blocks=1,
)  # fmt: skip


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> str:
    from deepfuse.synth import generate

    root = tmp_path_factory.mktemp("splits") / "tc"
    generate(root, subjects=(1, 4), sequences=SEQS, frames=FRAMES, seed=4, render_scale=0.125, progress=False)
    return str(root)


@pytest.fixture(scope="module")
def shards(capture, tmp_path_factory) -> dict[str, str]:
    """The training split and the test split converted to matte shards (any centring can be read)."""
    from deepfuse.data.convert import ConvertConfig, convert

    out = tmp_path_factory.mktemp("split_shards")
    paths = {}
    for name, split in (("train", "train"), ("test", "test")):
        convert(capture, out / name, ConvertConfig(), split=split, progress=False)
        paths[name] = str(out / name)
    return paths


def _config(**data) -> dict:
    t = {"epochs": 1, "batch_size": 4, "max_steps": 1, "checkpoint_every": 0, "validate_at_start": False,
         "progress": False, "device": "cpu"}  # fmt: skip
    d = {"mcv_resolution": 32, "mcv_voxel_size": 70.0, "bone_directions": "default", **data}
    return {"name": "splits", "seed": 1, "model": dict(MICRO), "data": d, "train": t}


def _tc_frames(ds) -> set[tuple[int, str, int]]:
    """(subject, sequence, frame) of every sample of a (Subset of a) TotalCaptureTorchDataset."""
    base = getattr(ds, "dataset", ds)
    rows = base.index if base is ds else base.index[np.asarray(ds.indices)]
    return {(base.pairs[si][0], base.pairs[si][1], int(f)) for si, f in rows}


def _shard_frames(ds) -> set[tuple[int, str, int]]:
    """(subject, sequence, frame) of every sample of a MatteShardTorchDataset."""
    sd = ds.shards
    s, q, f = sd.column("subject"), sd.column("sequence"), sd.column("frame")
    idx = np.arange(len(sd)) if ds.indices is None else ds.indices
    return {(int(s[i]), str(q[i]).lower(), int(f[i])) for i in idx}


def _expected_val(num_frames: int) -> set[int]:
    n_val = math.ceil(Fraction(num_frames * tc.VAL_PERCENT, 100))
    return set(range(num_frames - n_val, num_frames))


# ------------------------------------------------------------------------------------------------
# The split itself
# ------------------------------------------------------------------------------------------------


@given(st.integers(0, 20000))
def test_holdout_bounds_leave_a_gap_and_hold_out_the_last_tenth(n):
    fit_stop, val_start = holdout_bounds(n)
    n_val = math.ceil(Fraction(n * tc.VAL_PERCENT, 100))
    assert val_start == n - n_val
    assert fit_stop == max(0, val_start - min(tc.VAL_GAP_FRAMES, n_val))
    frames = np.arange(n)
    fit, val = tc.split_frame_mask("train", frames, n), tc.split_frame_mask("val", frames, n)
    assert not np.any(fit & val) and val.sum() == n_val
    if fit.any() and val.any():  # no training frame within the gap of a validation frame
        assert frames[val].min() - frames[fit].max() > min(tc.VAL_GAP_FRAMES, n_val)
    assert tc.split_frame_mask("train_all", frames, n).all()


def test_on_the_fly_validation_is_held_out_of_training_and_test(capture):
    cfg = load_config(_config(source="totalcapture", train=capture, train_sequences="train", val_sequences="val"))
    d = build_run_data(cfg)
    tr, va = _tc_frames(d.train), _tc_frames(d.val)
    test = {(s, q, f) for s, q in TotalCapture(capture).split("test") for f in range(FRAMES)}
    assert tr and va and not tr & va and not va & test and not tr & test
    for s, q in TotalCapture(capture).split("train"):  # exactly the last 10 % of each training sequence
        assert {f for s2, q2, f in va if (s2, q2) == (s, q)} == _expected_val(FRAMES)
        fit = {f for s2, q2, f in tr if (s2, q2) == (s, q)}
        assert max(fit) < min(_expected_val(FRAMES)) - min(tc.VAL_GAP_FRAMES, len(_expected_val(FRAMES)))
    # the samples are the frames the index says
    item = d.val[0]
    assert (subject_id(item["subject"]), item["sequence"], item["frame"]) in va  # items hold the id
    assert d.val_centre == "hull" and d.selects_best


def test_shard_validation_is_the_same_held_out_frames(capture, shards):
    cfg = load_config(_config(train=shards["train"], val=shards["train"], val_sequences="val"))
    d = build_run_data(cfg)
    tr, va = _shard_frames(d.train), _shard_frames(d.val)
    test = _shard_frames(build_run_data(load_config(_config(train=shards["test"], train_sequences="test"))).train)
    assert tr and va and not tr & va and not va & test
    on_the_fly = build_run_data(load_config(_config(source="totalcapture", train=capture)))
    assert va == _tc_frames(on_the_fly.val) and tr == _tc_frames(on_the_fly.train)
    assert d.val_centre == "hull"


@pytest.mark.parametrize("mode", ["hull", "gt"])
def test_shard_validation_is_centred_as_the_test_whatever_training_uses(capture, shards, mode):
    """Training centred on the GT root with augmentation; validation on test_center_mode, yaw 0."""
    cfg = load_config(_config(train=shards["train"], val=shards["train"], val_sequences="val", center_mode="gt",
                              test_center_mode=mode, center_jitter=50.0))  # fmt: skip
    d = build_run_data(cfg)
    assert d.val_centre == mode and d.val.center_mode == mode and d.train.center_mode == "gt"
    tc_ds = TotalCapture(capture)
    for i in (0, len(d.val) - 1):
        item = d.val[i]
        seq = tc_ds.open(item["subject"], item["sequence"])
        want = _truth_centres(capture, {"subject": [f"S{item['subject']}"], "sequence": [item["sequence"]],
                                        "frame": [item["frame"]]}, mode)[0]  # fmt: skip
        np.testing.assert_allclose(item["center"].numpy(), want, atol=1e-6)
        assert item["yaw"] == 0.0 and item["shut"] == -1
        np.testing.assert_allclose(item["target"].numpy(), seq.joints[item["frame"]] - want, atol=1e-3)
    item = d.train[0]  # training: GT root + at most 50 mm per axis, any yaw
    seq = tc_ds.open(item["subject"], item["sequence"])
    off = item["center"].numpy() - seq.joints[item["frame"], 0]
    assert np.abs(off).max() <= 50.0 + 1e-9 and np.abs(off).max() > 0.0 and item["yaw"] != 0.0


# ------------------------------------------------------------------------------------------------
# What the validation pass used
# ------------------------------------------------------------------------------------------------


def _validated(capture: str, out: Path, **data) -> tuple[dict, dict]:
    cfg = _config(source="totalcapture", train=capture, **data)
    s = train(cfg, out_dir=out, resume=False)
    z = np.load(out / "validation_frames.npz")
    return s, {k: z[k] for k in z.files}


def _truth_centres(capture: str, v: dict, mode: str) -> np.ndarray:
    """Grid centres of the validated frames computed as the test does (evaluation's grid_centers)."""
    ds = TotalCapture(capture)
    out = []
    for s, q, f in zip(v["subject"], v["sequence"], v["frame"]):
        seq = ds.open(int(str(s)[1:]), str(q))
        if mode == "gt":
            out.append(grid_centers("gt", joints=seq.joints[f : f + 1])[0])
        else:
            out.append(grid_centers("hull", mattes=seq.mattes(int(f))[None], cameras=ds.cameras)[0])
    return np.asarray(out)


@pytest.mark.parametrize("mode", ["hull", "gt"])
def test_validation_pass_uses_the_configured_test_time_centring(capture, tmp_path, mode):
    s, v = _validated(capture, tmp_path / mode, test_center_mode=mode)
    assert str(v["center_mode"]) == mode and s["validation"]["center_mode"] == mode
    assert s["validation"]["split"] == "val" and s["validation"]["num_samples"] == v["frame"].size > 0
    np.testing.assert_allclose(v["center"], _truth_centres(capture, v, mode), atol=1e-6)
    other = _truth_centres(capture, v, "gt" if mode == "hull" else "hull")
    assert np.linalg.norm(v["center"] - other, axis=-1).mean() > 5.0  # the two modes differ here
    # best is chosen on that split, and the summary says which weights are which
    assert s["weights_kind"] == "final" and s["weights"].endswith("model.safetensors")
    assert s["best"]["split"] == "val" and s["best"]["center_mode"] == mode
    assert Path(s["best"]["weights"]).name == "best.safetensors" and Path(s["best"]["weights"]).is_file()
    # Both weights carry a confidence calibration fitted on every validation joint.
    pairs = v["frame"].size * 21
    assert s["confidence_calibration"] == {"final": pairs, "best": pairs}
    for w in (s["weights"], s["best"]["weights"]):
        cal = read_weights_info(w).confidence_calibration
        assert cal is not None and cal.pairs == pairs and "'val'" in cal.source and mode in cal.source


def test_monitoring_on_the_test_split_needs_the_flag_and_writes_no_best(capture, tmp_path):
    with pytest.raises(ConfigError, match=r"^data\.val_sequences: 'test_seen' holds test-split frames"):
        load_config(_config(source="totalcapture", train=capture, val_sequences="test_seen"))
    s, v = _validated(capture, tmp_path / "monitor", val_sequences="test_seen", allow_test_validation=True)
    assert set(map(str, v["sequence"])) == {"walking2"}
    assert s["best"] is None and s["best_weights"] is None and not (tmp_path / "monitor" / "best.safetensors").exists()
    assert s["validation"]["selects_best"] is False
    # Nor a confidence calibration: fitting it on test frames would leak them into the weights.
    assert s["confidence_calibration"] == {"final": None}
    assert read_weights_info(s["weights"]).confidence_calibration is None


# ------------------------------------------------------------------------------------------------
# Presets
# ------------------------------------------------------------------------------------------------


def test_presets_load_and_none_validates_on_the_test_split():
    names = list_presets()
    assert len(names) >= 6
    for n in names:
        d = load_config(n).data
        h36m = n.startswith("paper_h36m_p")  # Human3.6M: the protocol's own splits
        p = n[-2:] + "_" if h36m else ""
        assert d.val_sequences == p + "val" and not d.allow_test_validation, n
        assert d.test_center_mode == "hull", n
        assert d.train_sequences == p + "train", n
        for bad in ("test", "test_seen", "test_unseen", "all", '[[4, "walking2"]]', "p1_test", "p2_test"):
            with pytest.raises(ConfigError, match="holds test-split frames"):
                load_config(n, [f"data.val_sequences={bad}"])
        with pytest.raises(ConfigError, match="overlaps the training frames"):
            load_config(n, ["data.val_sequences=train"])


def test_val_split_is_documented_as_in_the_code():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "model.md").read_text(encoding="utf-8")
    assert f"last {tc.VAL_PERCENT} %" in doc and f"{tc.VAL_GAP_FRAMES} frames" in doc


def test_estimated_bone_table_comes_from_the_training_frames_only(capture, shards):
    from deepfuse import skeleton

    ds = TotalCapture(capture)
    joints, quats = [], []
    for s, q in ds.split("train"):  # independent: the fit part of each training sequence
        seq = ds.open(s, q)
        stop = holdout_bounds(seq.num_frames)[0]
        joints.append(seq.joints[:stop])
        quats.append(seq.bone_quats[:stop])
    want = skeleton.estimate_imu_bone_directions(np.concatenate(joints), np.concatenate(quats))
    fly = build_run_data(load_config(_config(source="totalcapture", train=capture, bone_directions="estimate")))
    sh = build_run_data(load_config(_config(train=shards["train"], val=shards["train"], bone_directions="estimate")))
    for d in (fly, sh):
        base = getattr(d.train, "dataset", d.train)
        np.testing.assert_allclose(base.bone_table, want.table, atol=1e-9)
        val_base = getattr(d.val, "dataset", d.val)
        np.testing.assert_allclose(val_base.bone_table, want.table, atol=1e-9)
        assert d.bones["source"] == "estimate" and d.bones["num_frames"] == want.num_frames
        got = d.bones["bones"]["L_UpArm"]["residual_mean_deg"]
        assert got == pytest.approx(want.residual_mean_deg[skeleton.IMU_NAMES.index("L_UpArm")], abs=1e-3)


# --- split_indices: no protocol split, and the frame-level split ----------------------------------


def test_split_indices_without_a_protocol_split():
    subj = np.array([1, 1, 1, 2, 2])
    seq = np.array(["acting1"] * 3 + ["walking2"] * 2)
    frame = np.array([0, 1, 2, 0, 1])
    keys = (subj, seq, frame)
    lengths = {(1, "acting1"): 3, (2, "walking2"): 2}
    np.testing.assert_array_equal(split_indices(keys, None, lengths), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(split_indices(keys, "all", lengths), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(split_indices(keys, "TRAIN_ALL", lengths), [0, 1, 2, 3, 4])


def test_split_indices_frame_level_split():
    # 100 frames: 10 held out (ceil 10 %), a gap of min(60, 10) frames before them -> fit [0, 80)
    frame = np.arange(100)
    keys = (np.ones(100, np.int64), np.array(["acting1"] * 100), frame)
    idx = split_indices(keys, "train", {(1, "acting1"): 100})
    np.testing.assert_array_equal(idx, np.arange(80))
    np.testing.assert_array_equal(split_indices(keys, "val", {(1, "acting1"): 100}), np.arange(90, 100))
