"""Human3.6M through deepfuse convert, the bone-less presets and the protocol tables.

A tiny synthetic archive (S1, S9, S11; Directions and Greeting, both sub-actions; 12 frames) in
the real layout is converted; the volumes made on the fly from the shards' packed mattes must be
the reference MCV of the reader's mattes through each subject's own cameras, the shards must hold
the 17 / 32 joints of the pose files at the protocol frames, no IMU array, and S11 Directions'
missing camera must be absent (``camera_present`` False, a zero channel), never a silent empty
view. The protocol tables are checked against straightforward numpy on hand-made poses.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse.data import convert as cv
from deepfuse.data.h36m import H36M, load_poses, select_joints
from deepfuse.data.h36m_convert import detect_dataset, is_h36m_root
from deepfuse.data.shards import ShardDataset
from deepfuse.errors import ArgumentError, FormatError
from deepfuse.h36m_protocols import convert_frames, protocol_table, split_frame_mask
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.synth.h36m import generate_h36m
from deepfuse.train_config import load_config
from reference import h36m_calibration_dir, mcv

CALIB = h36m_calibration_dir()
pytestmark = pytest.mark.skipif(not (CALIB / "camera-parameters.json").is_file(), reason="no Human3.6M calibration")
FRAMES = 12
RES, VOX = 16, 140.0  # the grid of the volumes made from the shards (not a conversion option)


@pytest.fixture(scope="module")
def archive(tmp_path_factory):
    root = tmp_path_factory.mktemp("h36m_arch")
    return generate_h36m(root, subjects=(1, 9, 11), actions=("Directions", "Greeting"), frames=FRAMES, seed=5,
                         render_scale=0.125, calibration=CALIB, progress=False)  # fmt: skip


@pytest.fixture(scope="module")
def shards(archive, tmp_path_factory):
    out = tmp_path_factory.mktemp("h36m_shards")
    cfg = cv.ConvertConfig(center="gt")
    rep = cv.convert(archive, out, cfg, progress=False)
    return out, rep


def test_root_detection(archive, tmp_path):
    assert is_h36m_root(archive) and detect_dataset(archive) == "h36m"
    tc = tmp_path / "tc"
    tc.mkdir()
    (tc / "calibration.cal").write_text("8 0\n")
    assert not is_h36m_root(tc) and detect_dataset(tc) == "totalcapture"
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError, match="neither a Human3.6M root"):
        detect_dataset(tmp_path / "empty")
    with pytest.raises(FormatError, match="not found"):
        detect_dataset(tmp_path / "missing")


def test_protocol_frames_and_splits():
    # S1 trains in both protocols (every 5th), S11 is tested in both (every 64th), S9 both
    assert convert_frames(1, 130).tolist() == list(range(0, 130, 5))
    assert convert_frames(11, 130).tolist() == [0, 64, 128]
    assert convert_frames(9, 130).tolist() == sorted(set(range(0, 130, 5)) | {0, 64, 128})
    assert convert_frames(9, 130, protocols=(1,)).tolist() == list(range(0, 130, 5))
    assert convert_frames(11, 10, stride=3).tolist() == [0, 3, 6, 9]
    subj = np.array([1, 1, 9, 9, 9, 11, 11, 11])
    fr = np.array([0, 95, 64, 65, 95, 0, 5, 64])
    n = np.full(8, 100)  # held out: frames >= 90 (10 %), training stops 10 frames earlier
    assert split_frame_mask("p1_train", subj, fr, n).tolist() == [1, 0, 0, 1, 0, 0, 0, 0]
    assert split_frame_mask("p1_val", subj, fr, n).tolist() == [0, 1, 0, 0, 1, 0, 0, 0]
    assert split_frame_mask("p1_test", subj, fr, n).tolist() == [0, 0, 0, 0, 0, 1, 0, 1]
    assert split_frame_mask("p2_train", subj, fr, n).tolist() == [1, 0, 0, 0, 0, 0, 0, 0]
    assert split_frame_mask("p2_test", subj, fr, n).tolist() == [0, 0, 1, 0, 0, 1, 0, 1]
    # the boundaries, for 100 frames: training is [0, 80), validation [90, 100) (holdout_bounds),
    # both at the training stride of 5 (79 and 89 are off it); the gap [80, 90) is in neither
    edge = np.array([75, 79, 80, 85, 89, 90, 95])
    s1 = np.ones(edge.size, dtype=int)
    for p in (1, 2):
        assert split_frame_mask(f"p{p}_train", s1, edge, 100).tolist() == [1, 0, 0, 0, 0, 0, 0]
        assert split_frame_mask(f"p{p}_val", s1, edge, 100).tolist() == [0, 0, 0, 0, 0, 1, 1]
        assert not split_frame_mask(f"p{p}_test", s1, edge, 100).any()  # S1 is never tested
    with pytest.raises(ArgumentError, match="split"):
        split_frame_mask("p3_test", subj, fr, n)


def test_conversion_layout_joints_and_frames(archive, shards):
    out, rep = shards
    ds = ShardDataset(out, float_dtype=np.float64)
    cfg = ds.config
    assert cfg["dataset"] == "h36m" and cfg["num_imus"] == 0 and ds.num_cameras == 4 and not ds.has_imus
    assert sorted(cfg["cameras_by_subject"]) == ["S1", "S11", "S9"]
    assert len(rep["sequences"]) == 12 and not rep["failures"]
    reader = H36M(archive)
    for info in ds.shards:
        frames = np.array(ds._file(ds.shards.index(info)).small["frame"])
        want = {1: list(range(0, FRAMES, 5)), 9: list(range(0, FRAMES, 5)), 11: [0]}[info.subject]
        assert frames.tolist() == want, info.name
        raw = load_poses(reader.sequence(info.subject, info.sequence).pose_path)[frames]
        f = ds._file(ds.shards.index(info)).small
        np.testing.assert_array_equal(f["joints_raw"], raw)
        np.testing.assert_array_equal(f["joints"], select_joints(raw, 17))
        assert "bone_quats" not in f
        assert info.split == ("test" if info.subject in (9, 11) else "train")
    s = ds[0]
    assert s.dataset == "h36m" and s.bone_quats is None and s.joints.shape == (17, 3) and s.joints_raw.shape == (32, 3)


def test_missing_camera_is_absent_not_silently_zero(archive, shards):
    out, _ = shards
    ds = ShardDataset(out, sequences=["Directions"], subjects=[11], float_dtype=np.float64)
    assert len(ds) == 1
    row = ds.row(0)
    assert row["camera_present"].tolist() == [False, True, True, True]
    assert row["matte_crop"][0].tolist() == [0, 0, 0, 0] and "camera_mask" not in row
    s = ds[0]
    assert s.camera_mask.tolist() == [False, True, True, True]
    assert s.camera_names == ("54138969", "55011271", "58860488", "60457274")
    assert not s.mattes[0].any() and all(s.mattes[k].any() for k in (1, 2, 3))
    # every other trial has all four cameras
    other = ShardDataset(out, sequences=["Directions 1"], float_dtype=np.float64)
    assert all(other.row(i)["camera_present"].all() for i in range(len(other)))
    assert not np.allclose(ds.cameras_of(11)[1].t, ShardDataset(out).cameras_of(1)[1].t)  # per-subject extrinsics


@pytest.mark.parametrize(("subject", "trial"), [(11, "Directions"), (9, "Greeting 1")])
def test_on_the_fly_volume_is_the_reference_mcv_through_the_subjects_cameras(archive, shards, subject, trial):
    out, _ = shards
    ds = ShardDataset(out, sequences=[trial], subjects=[subject], float_dtype=np.float64)
    s = ds[0]
    rec = H36M(archive)[(subject, trial, int(ds.row(0)["frame"]))]
    cams = ds.cameras_of(subject)
    assert [c.name for c in cams] == [c.name for c in rec.cameras]
    np.testing.assert_allclose(cams[2].t, rec.cameras[2].t)
    rng = np.random.default_rng(subject)
    for _ in range(2):  # a continuous yaw and centre offset: the grid is the reader's choice
        grid = df.VoxelGrid(tuple(s.center + rng.uniform(-100, 100, 3)), float(rng.uniform(-np.pi, np.pi)), RES, VOX)
        vol = ds.volume(0, grid)
        ref, amb = mcv([m >= 128 for m in rec.mattes], list(rec.cameras), grid.centers())
        np.testing.assert_array_equal(np.where(amb, 0, vol), np.where(amb, 0, ref))
        assert all(vol[k].any() for k in (1, 2, 3))
        if subject == 11:  # the missing camera: a zero channel (the reader's blank matte agrees)
            assert rec.camera_mask.tolist() == [False, True, True, True] and not vol[0].any()
        # the same as multi_channel_volume on the reader's mattes, and not what S1's cameras give
        np.testing.assert_array_equal(vol, df.multi_channel_volume(list(rec.mattes), list(rec.cameras), grid, 0.5))
        wrong = df.multi_channel_volume(list(rec.mattes), ShardDataset(out).cameras_of(1), grid, 0.5)
        assert not np.array_equal(vol, wrong)


def test_torch_items_use_the_subjects_cameras_and_mask_the_missing_one(shards):
    from deepfuse.data.torch_data import MatteShardTorchDataset

    out, _ = shards
    ds = ShardDataset(out, float_dtype=np.float64)
    td = MatteShardTorchDataset(ds, train=False, resolution=RES, voxel_size=VOX, center_mode="gt")
    assert td.bone_table is None and td.input_spec(num_joints=17).bone_directions is None
    subjects = ds.column("subject")
    present = ds.column("camera_present")
    for i in (int(np.flatnonzero(subjects == 11)[0]), int(np.flatnonzero(subjects == 1)[0])):
        item = td[i]
        np.testing.assert_array_equal(item["camera_mask"].numpy(), present[i])
        assert tuple(item["bone_dirs"].shape) == (0, 3)
        grid = df.VoxelGrid(tuple(item["center"].tolist()), 0.0, RES, VOX)
        np.testing.assert_array_equal(item["mcv"].numpy(), ds.volume(i, grid))
        if not present[i].all():
            assert not item["mcv"][~torch.from_numpy(present[i])].any()
    assert (~present).any(axis=0).tolist() == [True, False, False, False]


def test_stride_option(archive, tmp_path):
    cfg = cv.ConvertConfig(center="gt", stride=4)
    cv.convert(archive, tmp_path / "s4", cfg, subjects=[11], sequences=["directions-1"], progress=False)
    ds = ShardDataset(tmp_path / "s4")
    assert ds.column("frame").tolist() == [0, 4, 8]
    assert json.loads((tmp_path / "s4" / "manifest.json").read_text())["config"]["frame_selection"]["stride"] == 4
    with pytest.raises(ArgumentError, match="split"):
        cv.convert(archive, tmp_path / "bad", cfg, split="test_seen", progress=False)


def test_presets_build_a_bone_less_model_that_trains():
    for name, train, val in (("paper_h36m_p1", "p1_train", "p1_val"), ("paper_h36m_p2", "p2_train", "p2_val")):
        c = load_config(name)
        net = c.network()
        assert (net.num_cameras, net.num_joints, net.num_imus, net.vision_only) == (4, 17, 0, True)
        assert (c.data.train_sequences, c.data.val_sequences) == (train, val)
        assert c.optim.name == "rmsprop" and c.optim.lr == 1e-5 and c.data.random_shut_p == 0.2
    small = load_config("paper_h36m_p2", ["model.preset=small"]).network()
    torch.manual_seed(0)
    model = DeepFuse(small)
    x = (torch.rand(2, 4, 32, 32, 32) > 0.7).to(torch.uint8)
    out = model(x)
    assert out["j2"].shape == (2, 17, 3) and out["bones"].shape[1] == 0
    loss = model.loss(out, torch.zeros(2, 17, 3))
    loss.backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters() if p.requires_grad)
    with pytest.raises(ValueError, match="imu_bone_start"):
        DeepFuseConfig(num_joints=17)  # fusion with 17 joints has no default bone table
    with pytest.raises(ValueError, match="imu_bone_start"):
        DeepFuseConfig(num_joints=17, num_imus=0, imu_bone_start=(1,))


def _table_inputs():
    """Poses of S1 (ignored), S9 and S11 with known errors: a constant offset per trial."""
    rng = np.random.default_rng(0)
    rows = [  # subject, trial, frame, offset (mm)
        (1, "Directions 1", 0, 99.0), (9, "Directions 1", 0, 10.0), (9, "Directions 1", 64, 20.0),
        (9, "Directions 1", 5, 500.0), (9, "Greeting", 0, 40.0), (11, "Directions", 0, 30.0),
        (11, "Photo 1", 64, 7.0), (11, "Greeting 2", 128, 3.0),
    ]  # fmt: skip
    gt = rng.normal(0, 300, (len(rows), 17, 3))
    pred = gt.copy()
    for i, (*_, off) in enumerate(rows):
        pred[i] += np.array([0.6, 0.8, 0.0]) * off  # every joint `off` mm away
    pred[5, 3, 0] += 50.0  # one joint of S11 Directions further off (in x)
    s, q, f = zip(*[(r[0], r[1], r[2]) for r in rows])
    return pred, gt, np.array(s), list(q), np.array(f)


def _umeyama_error(p: np.ndarray, g: np.ndarray) -> float:
    """Mean joint error after the least-squares similarity p -> g (Umeyama 1991), written out."""
    mp, mg = p.mean(0), g.mean(0)
    a, b = p - mp, g - mg
    u, d, vt = np.linalg.svd(b.T @ a)
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rot = u @ sign @ vt
    scale = np.trace(np.diag(d) @ sign) / (a**2).sum()
    return float(np.linalg.norm(scale * a @ rot.T + mg - g, axis=1).mean())


def test_protocol_tables_against_numpy():
    pred, gt, s, q, f = _table_inputs()
    d5 = float(np.mean([30.0] * 16 + [np.linalg.norm(np.array([0.6, 0.8, 0]) * 30 + [50.0, 0, 0])]))
    p2 = protocol_table(pred, gt, s, q, f, 2)
    assert p2.metric == "mpjpe" and p2.subjects == (9, 11) and p2.num_frames == 6  # S1 and frame 5 left out
    assert p2.actions["Directions"][1] == 3 and p2.actions["Directions"][0] == pytest.approx((10 + 20 + d5) / 3)
    assert p2.actions["Greeting"] == (pytest.approx((40 + 3) / 2), 2)
    assert p2.actions["TakingPhoto"] == (pytest.approx(7.0), 1)
    assert p2.mean_of_actions == pytest.approx(((10 + 20 + d5) / 3 + 21.5 + 7.0) / 3)
    assert p2.all_frames == pytest.approx((10 + 20 + d5 + 40 + 7 + 3) / 6)
    # the damaged S9 "Greeting" (Greeting-2) is in by default and left out on request
    p2x = protocol_table(pred, gt, s, q, f, 2, exclude_damaged=True)
    assert p2x.actions["Greeting"] == (pytest.approx(3.0), 1) and p2x.num_frames == 5
    # root-relative: constant offsets vanish, only the one displaced joint is left
    rr = protocol_table(pred, gt, s, q, f, 2, root_relative=True)
    assert rr.actions["TakingPhoto"][0] == pytest.approx(0.0, abs=1e-9)
    assert rr.actions["Directions"][0] == pytest.approx(50.0 / 17 / 3)
    # protocol 1: S11 only, PA-MPJPE (translation removed by the alignment)
    p1 = protocol_table(pred, gt, s, q, f, 1)
    assert (
        p1.metric == "pa_mpjpe" and p1.num_frames == 3 and set(p1.actions) == {"Directions", "TakingPhoto", "Greeting"}
    )
    assert p1.actions["TakingPhoto"][0] == pytest.approx(0.0, abs=1e-6)
    assert p1.actions["Directions"][0] == pytest.approx(_umeyama_error(pred[5], gt[5]))
    assert 0 < p1.actions["Directions"][0] < 50.0
    # a known similarity transform is undone exactly
    theta = 0.3
    R = np.array([[math.cos(theta), -math.sin(theta), 0], [math.sin(theta), math.cos(theta), 0], [0, 0, 1]])
    sim = 1.2 * gt @ R.T + np.array([100.0, -50.0, 20.0])
    assert protocol_table(sim, gt, s, q, f, 1).mean_of_actions == pytest.approx(0.0, abs=1e-6)
    assert protocol_table(sim, gt, s, q, f, 2).mean_of_actions > 10.0
    # the 14-joint set of the authors' script
    p14 = protocol_table(pred, gt, s, q, f, 2, joints="h36m14")
    assert p14.actions["TakingPhoto"][0] == pytest.approx(7.0)


def test_closing_one_trial_leaves_the_other_trials_files_open(archive):
    # the converter's trial sequences share one reader: closing a trial closed every trial's files
    from deepfuse.data.h36m_convert import H36MSource

    src = H36MSource(archive, quiet=True)
    a = src.open(1, "Directions", [1, 2, 3, 4])
    b = src.open(1, "Greeting", [1, 2, 3, 4])
    first, own = b.matte_source(2).read(0).copy(), a.matte_source(1).read(0).copy()
    a_paths, b_paths = set(a.seq.matte_paths.values()), set(b.seq.matte_paths.values())
    assert a_paths and b_paths and not a_paths & b_paths
    assert a_paths | b_paths <= set(src.ds._readers)  # both trials' files are open
    a.close()
    assert not a_paths & set(src.ds._readers) and b_paths <= set(src.ds._readers)
    assert np.array_equal(b.matte_source(2).read(0), first)
    assert np.array_equal(a.matte_source(1).read(0), own)  # reopened on demand
    src.ds.close()
    assert not src.ds._readers


def test_s9_shard_stride_is_the_smallest_gap_between_its_frames(tmp_path):
    """S9 is in protocol 1's training set (every 5th frame) and protocol 2's test set (every
    64th), so a 66-frame trial stores 0, 5, ..., 60, 64, 65: the shard's ``stride`` is the
    smallest gap (1, from 64 to 65), not the common 5, and the ``frame`` column lists them all."""
    root = generate_h36m(tmp_path / "a", subjects=(9,), actions=("Greeting",), frames=66, seed=5,
                         render_scale=0.125, calibration=CALIB, progress=False)  # fmt: skip
    out = tmp_path / "o"
    cv.convert(root, out, cv.ConvertConfig(center="gt"), sequences=["greeting-1"], progress=False)
    want = sorted(set(range(0, 66, 5)) | {0, 64})
    assert ShardDataset(out).column("frame").tolist() == want
    (entry,) = json.loads((out / "manifest.json").read_text())["shards"].values()
    assert (entry["stride"], entry["first_frame"], entry["last_frame"], entry["frames"]) == (1, 0, 65, len(want))


def test_a_rerun_on_mat_masks_skips_the_complete_shards(archive, tmp_path, caplog):
    """A second ``convert`` into the same OUT skips every complete shard on Human3.6M's .mat masks
    too: they are read by seeking (decoding step 16), while the shard records the frame stride
    (5), and the rerun compares the recorded one (it compared the step and converted all again)."""
    out, cfg = tmp_path / "out", cv.ConvertConfig(center="gt")
    first = cv.convert(archive, out, cfg, subjects=[1], progress=False)
    assert first["converted_frames"] == 4 * 3  # frames 0, 5, 10 of 2 actions x 2 sub-actions
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*.h5")}
    again = cv.convert(archive, out, cfg, subjects=[1], progress=False)
    assert sorted(e["status"] for e in again["shards"]) == ["skipped"] * 4
    assert again["converted_frames"] == 0 and "converting it again" not in caplog.text
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.h5")} == before
    (entry, *_) = json.loads((out / "manifest.json").read_text())["shards"].values()
    assert entry["stride"] == 5
