"""Readers of python/deepfuse/data/shards.py: the cameras of each shard of a folder whose shards
were packed for different cameras, frame-level splits of several sequences of one subject, and
:meth:`ShardDataset.verify` on an entry without a checksum.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np

import deepfuse as df
from deepfuse.data import shards as sh
from deepfuse.data.totalcapture import VAL_GAP_FRAMES, VAL_PERCENT
from deepfuse.packed import pack_matte
from test_matte_shards import _cameras, capture  # noqa: F401 (capture: a fixture)


def _square(cam) -> np.ndarray:
    """(H, W) uint8 matte of a camera: 255 on the middle half of the image in each direction."""
    m = np.zeros((cam.height, cam.width), np.uint8)
    m[cam.height // 4 : 3 * cam.height // 4, cam.width // 4 : 3 * cam.width // 4] = 255
    return m


def _write(path: Path, cams: list, n: int, sequence: str) -> dict:
    """A shard of ``n`` frames whose mattes (a filled square) were packed for ``cams``; returns
    its manifest entry (with the shard's own ``cameras``)."""
    k = len(cams)
    attrs = {"format": sh.FORMAT_NAME, "version": sh.FORMAT_VERSION, "subject": 1, "sequence": sequence, "part": 0,
             "split": "train", "seen": True, "cameras": [c.to_dict() for c in cams]}  # fmt: skip
    mattes = [pack_matte(_square(c), 0.5, margin=1) for c in cams]
    with sh.ShardWriter(path, n, k, attrs, num_joints=3, num_bones=0, with_joint_quats=False) as w:
        w.write([mattes] * n, joints=np.zeros((n, 3, 3)) + [0.0, 0.0, 1000.0], center=np.tile([0.0, 0.0, 1000.0], (n, 1)),
                frame=np.arange(n), partial=np.zeros(n, bool), joint_visible=np.ones((n, k, 3), bool),
                center_ok=np.ones(n, bool), center_voxels=np.ones(n, np.int32))  # fmt: skip
        sha, nbytes = w.commit()
    return {"subject": 1, "sequence": sequence, "part": 0, "frames": n, "split": "train", "seen": True,
            "sha256": sha, "bytes": nbytes, "cameras": attrs["cameras"]}  # fmt: skip


def test_each_shard_uses_its_own_packing_cameras(tmp_path):
    """Two shards whose mattes were stored at different resolutions (full-size cameras for one
    sequence, half-size for the other, each recorded in its manifest entry): ``cameras_at`` gives
    every frame its own shard's cameras, whichever shard is read first, and ``volume`` voxelises
    each frame through them (the half-size mattes do not fit the full-size cameras)."""
    full = _cameras(3)
    half = [c.scaled(0.5) for c in full]
    entries = {"S1_acting1_0000.h5": _write(tmp_path / "S1_acting1_0000.h5", full, 2, "acting1"),
               "S1_walking2_0000.h5": _write(tmp_path / "S1_walking2_0000.h5", half, 3, "walking2")}  # fmt: skip
    manifest = {"format": sh.FORMAT_NAME, "version": sh.FORMAT_VERSION, "shards": entries,
                "config": {"cameras": [c.to_dict() for c in full], "threshold": 0.5}}  # fmt: skip
    (tmp_path / sh.MANIFEST_NAME).write_text(json.dumps(manifest))
    ds = sh.ShardDataset(tmp_path)
    assert len(ds) == 5 and [s.sequence for s in ds.shards] == ["acting1", "walking2"]
    grid = df.VoxelGrid((0.0, 0.0, 1000.0), 0.0, 8, 200.0)
    for i in (4, 0, 3, 1):  # walking2 first, then acting1, then back
        want = half if i >= 2 else full
        got = ds.cameras_at(i)
        assert [c.image_size for c in got] == [c.image_size for c in want]
        for a, b in zip(got, want):
            np.testing.assert_allclose(a.K, b.K, atol=1e-12)
        vol = ds.volume(i, grid)
        assert vol.any()
        np.testing.assert_array_equal(vol, df.multi_channel_volume([_square(c) for c in want], list(want), grid))


def test_frame_splits_hold_out_the_end_of_each_sequence_of_a_subject(tmp_path):
    """``split_indices`` with a frame-level split takes each (subject, sequence) on its own: two
    sequences of subject 1 of 100 and 20 frames hold out their last ``ceil(10 %)`` frames (90..99
    and 18, 19) for ``val`` and train on the frames before the gap of ``min(60, held out)``
    (0..79 and 0..15)."""
    assert (VAL_PERCENT, VAL_GAP_FRAMES) == (10, 60)  # the numbers worked out below
    subj = np.ones(120, np.int64)
    seq = np.array(["walking1"] * 100 + ["acting1"] * 20)
    frame = np.concatenate([np.arange(100), np.arange(20)])
    lengths = sh.sequence_lengths((subj, seq, frame))
    assert lengths == {(1, "walking1"): 100, (1, "acting1"): 20}
    val = sh.split_indices((subj, seq, frame), "val", lengths)
    assert val.tolist() == list(range(90, 100)) + [100 + 18, 100 + 19]
    train = sh.split_indices((subj, seq, frame), "train", lengths)
    assert train.tolist() == list(range(0, 80)) + [100 + f for f in range(16)]


def test_verify_reports_a_listed_shard_without_a_checksum(capture, tmp_path):  # noqa: F811
    """``verify()`` cannot vouch for a shard whose manifest entry has no ``sha256``: it is listed
    as failing with the ones whose checksum differs (here: another shard's recorded checksum
    replaced); the intact ones are not."""
    _, out = capture
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    m = json.loads((copy / sh.MANIFEST_NAME).read_text())
    names = sorted(m["shards"])
    assert len(names) >= 3  # one without a checksum, one with a wrong one, at least one intact
    del m["shards"][names[0]]["sha256"]
    m["shards"][names[-1]]["sha256"] = "0" * 64
    (copy / sh.MANIFEST_NAME).write_text(json.dumps(m))
    assert sh.ShardDataset(out).verify() == []
    assert sorted(sh.ShardDataset(copy).verify()) == [names[0], names[-1]]
