"""Resumption paths and per-frame flags of ``deepfuse convert`` (python/deepfuse/data/convert.py)
that the main conversion tests leave open: shards a killed run left unlisted (adopted when they
match the plan, redone when the source changed since), ``verify="size"``, the report's frame
accounting, and the ``partial`` flag, which only counts the cameras present in the frame.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from deepfuse import synth
from deepfuse.data import convert as cv
from deepfuse.data.shards import MANIFEST_NAME, ShardDataset

SEQ = "walking2"


@pytest.fixture(scope="module")
def tc_root(tmp_path_factory) -> Path:
    """S1 walking2, 12 frames (3 shards of 4 frames with :func:`_cfg`)."""
    out = tmp_path_factory.mktemp("convert_resume") / "tc"
    synth.generate(out, subjects=(1,), sequences=[SEQ], frames=12, render_scale=0.1, progress=False, workers=1,
                   frame_mismatch=False, seed=3)  # fmt: skip
    return out


def _cfg() -> cv.ConvertConfig:
    return cv.ConvertConfig(frames_per_shard=4, batch=4)


def _sums(out: Path) -> dict[str, str]:
    return {k: v["sha256"] for k, v in json.loads((out / MANIFEST_NAME).read_text())["shards"].items()}


def _cut_gt(root: Path, frames: int) -> None:
    """Shorten the sequence to ``frames`` frames (its ground truth, which sets the aligned length)."""
    for name in ("gt_skel_gbl_pos.txt", "gt_skel_gbl_ori.txt"):
        p = root / "vicon" / "S1" / SEQ / name
        lines = p.read_text().splitlines()
        p.write_text("\n".join(lines[: 1 + frames]) + "\n")


def test_unlisted_complete_shards_are_adopted_and_counted_as_skipped_frames(tc_root, tmp_path):
    """A killed run can leave complete shards that the manifest does not list: the rerun adopts
    them (status ``adopted``, nothing converted) and its report counts their frames as skipped,
    so ``frames`` = ``converted_frames`` + ``skipped_frames`` = the 12 selected frames."""
    out = tmp_path / "out"
    first = cv.convert(tc_root, out, _cfg(), progress=False)
    assert first["converted_frames"] == 12
    sums = _sums(out)
    (out / MANIFEST_NAME).unlink()
    rep = cv.convert(tc_root, out, _cfg(), progress=False)
    assert sorted(e["status"] for e in rep["shards"]) == ["adopted"] * 3
    assert (rep["frames"], rep["converted_frames"], rep["skipped_frames"]) == (12, 0, 12)
    assert _sums(out) == sums


def test_an_unlisted_shard_of_an_older_plan_is_converted_again(tc_root, tmp_path):
    """An unlisted shard whose frames no longer match the sequence's plan (the source got shorter:
    part 2 now holds frames 8, 9, not 8..11) is not adopted: the folder ends equal to a fresh
    conversion of the shortened source."""
    root = tmp_path / "root"
    shutil.copytree(tc_root, root)
    out = tmp_path / "out"
    cv.convert(root, out, _cfg(), progress=False)
    (out / MANIFEST_NAME).unlink()  # all three shards complete but unlisted
    _cut_gt(root, 10)
    rep = cv.convert(root, out, _cfg(), progress=False)
    status = {e["part"]: e["status"] for e in rep["shards"]}
    assert status == {0: "adopted", 1: "adopted", 2: "converted"}
    fresh = tmp_path / "fresh"
    cv.convert(root, fresh, _cfg(), progress=False)
    assert _sums(out) == _sums(fresh)
    assert ShardDataset(out).column("frame").tolist() == list(range(10))


def test_verify_size_redoes_a_shard_whose_size_changed(tc_root, tmp_path):
    """``verify="size"`` compares each listed shard's file size with the manifest's ``bytes``: a
    shard that grew by one byte is converted again (and ends identical to the original), the
    others are skipped."""
    out = tmp_path / "out"
    cv.convert(tc_root, out, _cfg(), progress=False)
    sums = _sums(out)
    name = sorted(sums)[1]
    with open(out / name, "ab") as f:
        f.write(b"\0")
    rep = cv.convert(tc_root, out, _cfg(), progress=False, verify="size")
    status = {e["name"]: e["status"] for e in rep["shards"]}
    assert status[name] == "converted" and sorted(status.values()) == ["converted", "skipped", "skipped"]
    assert _sums(out) == sums
    assert ShardDataset(out).verify() == []


def test_partial_counts_only_the_cameras_present_in_the_frame(monkeypatch, tmp_path):
    """``partial`` is "some joint projects outside some *present* camera": with a visibility in
    which camera 1 sees no joint and the others every joint, S11 "Directions" (no masks of camera
    1, stored absent) is not partial, while S11 "Directions 1" (all four cameras) is partial in
    every frame; ``joint_visible`` keeps the visibility as computed."""
    from deepfuse.synth.h36m import generate_h36m
    from reference import h36m_calibration_dir

    calib = h36m_calibration_dir()
    if not (calib / "camera-parameters.json").is_file():
        pytest.skip("no Human3.6M calibration")
    root = generate_h36m(tmp_path / "arch", subjects=(11,), actions=("Directions",), frames=12, seed=5,
                         render_scale=0.125, calibration=calib, progress=False)  # fmt: skip

    def blind_first_camera(cams, joints):
        vis = np.ones((joints.shape[0], len(cams), joints.shape[1]), dtype=bool)
        vis[:, 0] = False
        return vis

    monkeypatch.setattr(cv, "_visibility", blind_first_camera)
    out = tmp_path / "out"
    rep = cv.convert(root, out, cv.ConvertConfig(center="gt", stride=4), progress=False)
    for seq, want in (("Directions", False), ("Directions 1", True)):
        ds = ShardDataset(out, sequences=[seq])
        assert len(ds) == 3
        assert ds.column("partial").tolist() == [want] * 3, seq
        assert not ds.column("joint_visible")[:, 0].any() and ds.column("joint_visible")[:, 1:].all()
    assert ShardDataset(out, sequences=["Directions"]).column("camera_present")[:, 0].tolist() == [False] * 3
    assert rep["partial_frames"] == 3


def test_accelerations_in_g_are_logged_and_the_sequence_converted(tc_root, tmp_path, caplog):
    """Only the doctor's ``gravity`` and ``quaternion_order`` errors (IMU_CHECK_CODES) fail a
    sequence: accelerations stored in g (the doctor's ``units`` error; the shards store no
    accelerations) are logged as a warning and the sequence is converted, its bone orientations
    those of the clean copy."""
    import logging

    from deepfuse.data.doctor import diagnose
    from test_convert_checks import A, rewrite_sensor_lines, sensors_of

    bad = tmp_path / "in_g"
    shutil.copytree(tc_root, bad)
    rewrite_sensor_lines(sensors_of(bad), lambda f: [*f[:5], *(repr(float(v) / 9.81) for v in f[A]), *f[8:]])
    (seq,) = diagnose(bad, check_mattes=False).sequences
    assert seq.codes("error") == {"units"}, seq.issues  # the condition this test is about
    caplog.set_level(logging.WARNING, logger="deepfuse.data.convert")
    rep = cv.convert(bad, tmp_path / "out", _cfg(), progress=False)
    assert rep["converted_sequences"] == ["S1 walking2"] and not rep["failures"] and rep["converted_frames"] == 12
    assert any("IMU check" in r.getMessage() and "converted anyway" in r.getMessage() for r in caplog.records)
    clean = cv.convert(tc_root, tmp_path / "clean", _cfg(), progress=False)
    assert clean["converted_frames"] == 12
    np.testing.assert_array_equal(ShardDataset(tmp_path / "out").column("bone_quats"),
                                  ShardDataset(tmp_path / "clean").column("bone_quats"))  # fmt: skip


def test_hull_min_views_may_equal_the_number_of_cameras_converted(tc_root, tmp_path):
    """Hull centring needs ``hull_min_views`` <= the cameras converted: 3 of cameras (1, 2, 3) is
    accepted (a voxel seen by all three is in the hull), 4 is refused before anything is written."""
    from deepfuse.errors import ArgumentError

    cfg = cv.ConvertConfig(cameras=(1, 2, 3), hull_min_views=3, max_frames=2, frames_per_shard=4)
    rep = cv.convert(tc_root, tmp_path / "ok", cfg, progress=False)
    assert rep["converted_frames"] == 2 and ShardDataset(tmp_path / "ok").num_cameras == 3
    bad = cv.ConvertConfig(cameras=(1, 2, 3), hull_min_views=4, max_frames=2)
    with pytest.raises(ArgumentError, match="hull_min_views: 4 is more than the 3 cameras converted"):
        cv.convert(tc_root, tmp_path / "bad", bad, progress=False)
    assert not (tmp_path / "bad").exists()


def test_hull_fallbacks_are_the_frames_without_a_hull(tc_root, tmp_path, monkeypatch):
    """``center_fallbacks`` counts the frames whose hull was empty (``center_ok`` False): one of
    three in a batch where the middle frame's mattes are blank, none in a clean conversion; with
    the hull of frame 1 of every 4-frame batch made a fallback, 3 (the report's and each shard
    entry's count equal the shards' ``center_ok`` column, for converted and adopted shards)."""
    import dataclasses
    from types import SimpleNamespace

    from deepfuse.centering import HullCenterer
    from test_centering import render_spheres, ring_cameras

    cams = ring_cameras()
    job = SimpleNamespace(cfg=cv.ConvertConfig().validate(), cams=cams, seq=SimpleNamespace())
    state = {"prev": None, "fallbacks": 0, "partial": 0}
    ball = list(render_spheres(cams, [(np.array([0.0, 0.0, 900.0]), 300.0)]))
    empty = [np.zeros((c.height, c.width), np.uint8) for c in cams]
    got = cv._packed_batch(job, HullCenterer(cams), [ball, empty, ball], state, dict.fromkeys(cv.STAGES, 0.0))
    assert got["center_ok"].tolist() == [True, False, True] and state["fallbacks"] == 1

    out = tmp_path / "out"
    rep = cv.convert(tc_root, out, _cfg(), progress=False)
    ok = ShardDataset(out).column("center_ok")
    assert ok.all() and rep["center_fallbacks"] == 0
    assert all(e["center_fallbacks"] == 0 for e in rep["shards"])

    real = HullCenterer.batch

    def second_falls_back(self, mattes, previous=None):
        res = list(real(self, mattes, previous=previous))
        res[1] = dataclasses.replace(res[1], ok=False)
        return res

    monkeypatch.setattr(HullCenterer, "batch", second_falls_back)
    out = tmp_path / "fallbacks"
    rep = cv.convert(tc_root, out, _cfg(), progress=False)
    assert ShardDataset(out).column("center_ok").tolist() == [f % 4 != 1 for f in range(12)]
    assert rep["center_fallbacks"] == 3 and [e["center_fallbacks"] for e in rep["shards"]] == [1, 1, 1]
    (out / MANIFEST_NAME).unlink()  # the same shards adopted: their counts are read back from the files
    rep = cv.convert(tc_root, out, _cfg(), progress=False)
    assert [e["status"] for e in rep["shards"]] == ["adopted"] * 3
    assert rep["center_fallbacks"] == 3 and [e["center_fallbacks"] for e in rep["shards"]] == [1, 1, 1]
