"""deepfuse convert and ShardDataset on a tiny synthetic TotalCapture-format dataset.

Shards must voxelise to exactly the MCV the library computes from the reader's mattes (on any
grid: the packed mattes are the original mattes at the packing threshold); metadata
must round trip; interrupted runs must resume to byte-identical (by checksum) output; malformed
input must fail naming the file and leave nothing behind; ``--shard i/n`` partitions sequences.
"""

from __future__ import annotations

import json
import pickle
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import deepfuse as df
from deepfuse import synth
from deepfuse.centering import HullCenterer
from deepfuse.data import convert as cv
from deepfuse.data.convert import _parse_list
from deepfuse.data.shards import MANIFEST_NAME, ShardDataset, shard_checksum
from deepfuse.data.totalcapture import TotalCapture
from deepfuse.errors import ArgumentError, FormatError
from deepfuse.packed import unpack_matte

REPO = Path(__file__).resolve().parents[1]
SEQS = ["walking2", "acting1"]  # a test and a train sequence
SUBJECTS = (1, 4)  # a seen and an unseen subject


def make_root(tmp_path_factory) -> Path:
    """A tiny synthetic TotalCapture-format tree: S1 and S4, walking2 and acting1, 9-11 frames."""
    r = tmp_path_factory.mktemp("tc_synth")
    synth.generate(r, subjects=SUBJECTS, sequences=SEQS, frames=9, render_scale=0.1, progress=False, seed=5)
    return r


def make_reference(root: Path, tmp_path_factory, **selection) -> Path:
    """An uninterrupted hull-centred conversion of ``root`` (``selection``: subjects=...)."""
    out = tmp_path_factory.mktemp("ref") / "out"
    rep = cv.convert(root, out, cfg(), progress=False, **selection)
    assert rep["converted_frames"] == rep["frames"] > 0
    return out


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return make_root(tmp_path_factory)


def cfg(**kw) -> cv.ConvertConfig:
    base = dict(frames_per_shard=4, batch=3)
    base.update(kw)
    return cv.ConvertConfig(**base)


def sums(out: Path) -> dict[str, str]:
    m = json.loads((out / MANIFEST_NAME).read_text())
    return {k: v["sha256"] for k, v in m["shards"].items()}


def hidden(out: Path) -> list[str]:
    return sorted(p.name for p in out.iterdir() if p.name.startswith(".") and not p.name.endswith(".lock"))


@pytest.fixture(scope="module")
def reference(root, tmp_path_factory) -> Path:
    """An uninterrupted hull-centred conversion of everything."""
    return make_reference(root, tmp_path_factory)


def test_shards_voxelise_to_the_library_mcv(root, reference):
    ds = TotalCapture(root)
    cams = ds.cameras
    data = ShardDataset(reference, float_dtype=np.float64)
    assert len(data) == sum(ds.open(s, q).num_frames for s, q in ds.sequences())
    seqs = {}
    for i in range(len(data)):
        it = data.row(i)
        key = (it["subject"], it["sequence"])
        if key not in seqs:
            seqs[key] = ds.open(*key)
        seq = seqs[key]
        f = it["frame"]
        grid = df.VoxelGrid(tuple(it["center"]), 0.3 * i, 32, 70.0)
        expect = df.multi_channel_volume(seq.mattes(f), cams, grid)
        got = data.volume(i, grid)
        assert got.dtype == np.uint8 and got.shape == (8, 32, 32, 32) and expect.any()
        np.testing.assert_array_equal(got, expect)
        # the crop holds every foreground pixel of the original, plus the 8-pixel margin where it fits
        for k, p in enumerate(it["mattes"]):
            fg = np.asarray(seq.mattes(f)[k]) >= 128
            np.testing.assert_array_equal(unpack_matte(p), fg)
            ys, xs = np.nonzero(fg)
            assert p.x0 == max(xs.min() - 8, 0) and p.y0 == max(ys.min() - 8, 0)
        assert it["camera_present"].all() and it["matte_crop"].shape == (8, 4)
        np.testing.assert_array_equal(it["joints"], seq.joints[f])
        np.testing.assert_array_equal(it["bone_quats"], seq.bone_quats[f])
        np.testing.assert_array_equal(it["joint_quats"], seq.joint_quats[f])
        vis = np.stack([c.pixels(seq.joints[f])[1] for c in cams])
        np.testing.assert_array_equal(it["joint_visible"], vis)
        assert it["partial"] == (not vis.all())
        assert it["seen"] == (it["subject"] in (1, 2, 3))
        assert it["split"] == ("test" if it["sequence"] == "walking2" else "train" if it["subject"] <= 3 else "other")
        assert it["center_ok"] and "yaw" not in it
    # frames of each sequence are consecutive, in order, complete
    for (s, q), seq in seqs.items():
        rows = [
            data.row(i)["frame"]
            for i in range(len(data))
            if (data.row(i)["subject"], data.row(i)["sequence"]) == (s, q)
        ]
        assert rows == list(range(seq.num_frames))


def test_hull_centres_match_the_centerer(root, reference):
    ds = TotalCapture(root)
    data = ShardDataset(reference, sequences="walking2", subjects=1, float_dtype=np.float64)
    seq = ds.open(1, "walking2")
    hc = HullCenterer(ds.cameras)
    expect = np.stack([r.center for r in hc.batch(list(seq.iter_mattes()))])
    got = data.column("center")
    np.testing.assert_allclose(got, expect, atol=1e-9)
    np.testing.assert_array_equal(data.column("frame"), np.arange(seq.num_frames))


def test_manifest_config_and_checksums(root, reference):
    m = json.loads((reference / MANIFEST_NAME).read_text())
    c = m["config"]
    assert "grid" not in c and c["margin"] == 8 and c["matte_codec"] == "zlib" and m["version"] == 2
    assert c["center"] == "hull" and c["threshold"] == 0.5 and c["dataset_root"] == str(Path(root).resolve())
    assert len(c["cameras"]) == 8 and c["camera_numbers"] == list(range(1, 9))
    for name, e in m["shards"].items():
        assert (reference / name).is_file()
        assert shard_checksum(reference / name) == e["sha256"]
        assert e["frames"] <= 4 and e["mismatches"] is not None
    # each sequence is split into parts of 4 frames
    assert sorted(n for n in m["shards"] if n.startswith("S1_walking2_")) == [
        f"S1_walking2_{p:04d}.h5" for p in range(m["shards"]["S1_walking2_0000.h5"]["num_parts"])
    ]
    assert hidden(reference) == []


def test_gt_default_centre_stride_max_frames(root, tmp_path):
    out = tmp_path / "gt"
    rep = cv.convert(
        root, out, cfg(center="gt", stride=2, max_frames=3, compression="none"), subjects="1", sequences=["walking2"],
        progress=False,
    )  # fmt: skip
    assert rep["frames"] == 3 and rep["sequences"] == ["S1 walking2"]
    ds = TotalCapture(root)
    seq = ds.open(1, "walking2")
    hc = HullCenterer(ds.cameras)
    data = ShardDataset(out, float_dtype=np.float64)
    assert len(data) == 3 and data.center_mode == "gt"  # the default the conversion recorded
    hull = ShardDataset(out, center_mode="hull", float_dtype=np.float64)
    for i, f in enumerate([0, 2, 4]):
        it = data.row(i)
        assert it["frame"] == f
        np.testing.assert_allclose(it["center"], hc(seq.mattes(f)).center, atol=1e-9)  # the hull, always
        np.testing.assert_array_equal(data[i].center, seq.joints[f, 0])
        np.testing.assert_array_equal(hull[i].center, it["center"])
        s = data[i]
        assert s.center_mode == "gt" and s.camera_mask.all() and len(s.mattes) == 8
        grid = df.VoxelGrid(tuple(seq.joints[f, 0]), -1.1, 24, 90.0)
        np.testing.assert_array_equal(data.volume(i, grid), df.multi_channel_volume(seq.mattes(f), ds.cameras, grid))
        np.testing.assert_array_equal(df.multi_channel_volume(s.mattes, ds.cameras, grid), data.volume(i, grid))


def test_dataset_splits_pickle_and_fork(reference):
    full = ShardDataset(reference)
    train = ShardDataset(reference, "train")
    test = ShardDataset(reference, "test")
    assert len(train) + len(test) + len(ShardDataset(reference, "other")) == len(full)
    assert {s.sequence for s in test.shards} == {"walking2"} and {s.subject for s in train.shards} == {1}
    assert {s.subject for s in ShardDataset(reference, "test_unseen").shards} == {4}
    # every split filter against its definition (split of the shard, subject seen in training)
    want = {
        "all": lambda s: True,
        "train": lambda s: s.split == "train",
        "test": lambda s: s.split == "test",
        "other": lambda s: s.split == "other",
        "test_seen": lambda s: s.split == "test" and s.seen,
        "test_unseen": lambda s: s.split == "test" and not s.seen,
        "seen": lambda s: s.seen,
        "unseen": lambda s: not s.seen,
    }
    for name, keep in want.items():
        got = [(s.subject, s.sequence) for s in ShardDataset(reference, name).shards]
        assert got == [(s.subject, s.sequence) for s in full.shards if keep(s)], name
    # the fixture tells the filters apart: seen shards outside the test split, and test shards of both kinds
    assert ShardDataset(reference, "test_seen").shards and ShardDataset(reference, "test_unseen").shards
    assert len(ShardDataset(reference, "seen")) > len(ShardDataset(reference, "test_seen"))
    assert full.row(0)["joints"].dtype == np.float32 and full[0].joints.dtype == np.float64  # Samples are float64
    full[0]  # opens a file handle ...
    clone = pickle.loads(pickle.dumps(full))  # ... which does not travel
    for a, b in zip(clone.packed(-1), full.packed(len(full) - 1)):
        assert (a.x0, a.y0, a.w, a.h) == (b.x0, b.y0, b.w, b.h)
        np.testing.assert_array_equal(a.bits, b.bits)
    with pytest.raises(IndexError):
        full[len(full)]
    # a forked worker reads through its own handles
    import multiprocessing as mp

    with mp.get_context("fork").Pool(2) as pool:
        frames = pool.map(_frame_of, [(full, i) for i in range(len(full))])
    assert frames == [full[i].frame for i in range(len(full))]
    # a single shard file works as a dataset too
    one = ShardDataset(full.shards[0].path)
    assert len(one) == full.shards[0].frames


def _frame_of(args):
    ds, i = args
    return ds[i].frame


def test_rerun_skips_and_corrupt_shard_is_redone(root, reference, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("*.h5")}
    rep = cv.convert(root, out, cfg(), progress=False)
    assert rep["converted_frames"] == 0 and {e["status"] for e in rep["shards"]} == {"skipped"}
    assert before == {p.name: p.stat().st_mtime_ns for p in out.glob("*.h5")}
    # damage one shard's data: the checksum no longer matches, so it is converted again
    victim = out / "S4_acting1_0001.h5"
    import h5py

    with h5py.File(victim, "r+") as f:
        f["joints"][0, 0, 0] += 1.0
    rep = cv.convert(root, out, cfg(), progress=False)
    assert [e["name"] for e in rep["shards"] if e["status"] == "converted"] == [victim.name]
    assert sums(out) == sums(reference)


def test_progress_bar_counts_frames_and_sequences(root, reference, tmp_path, capsys):
    # the frame total grows as workers open sequences, so the bar also says how many of all the
    # sequences are finished; at the end every frame and every sequence is accounted for
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    rep = cv.convert(root, out, cfg(), progress=True)
    n_seq, n_frames = len(rep["sequences"]), rep["frames"]
    assert n_seq == len(SUBJECTS) * len(SEQS)
    last = capsys.readouterr().err.replace("\r", "\n").strip().splitlines()[-1]
    assert f"{n_frames}/{n_frames}" in last, last
    assert f"sequences {n_seq}/{n_seq} finished, 0 running" in last, last


def test_killed_run_resumes_to_identical_shards(root, reference, tmp_path):
    out = tmp_path / "killed"
    script = textwrap.dedent(
        f"""
        import os, signal
        from deepfuse.data import convert as cv
        def hook(name, rows):
            if name == "S1_acting1_0001.h5":   # the second shard, half written
                os.kill(os.getpid(), signal.SIGKILL)
        cv._after_batch_hook = hook
        cv.convert({str(root)!r}, {str(out)!r}, cv.ConvertConfig(frames_per_shard=4, batch=3), progress=False)
        """
    )
    p = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert p.returncode == -9, p.stderr
    assert list(sums(out)) == ["S1_acting1_0000.h5"]
    assert len(hidden(out)) == 1 and hidden(out)[0].startswith(".S1_acting1_0001.h5.tmp-")  # the half-written one
    assert len(ShardDataset(out)) == 4  # only the complete shard is visible
    rep = cv.convert(root, out, cfg(), progress=False)
    assert [e["status"] for e in rep["shards"]][0] == "skipped"
    assert sums(out) == sums(reference)
    assert hidden(out) == []
    assert sorted(p.name for p in out.glob("*.h5")) == sorted(sums(reference))


def test_complete_but_unlisted_shard_is_adopted(root, reference, tmp_path):
    out = tmp_path / "adopt"
    shutil.copytree(reference, out)
    m = json.loads((out / MANIFEST_NAME).read_text())
    del m["shards"]["S4_walking2_0002.h5"]  # killed between the rename and the manifest update
    (out / MANIFEST_NAME).write_text(json.dumps(m))
    rep = cv.convert(root, out, cfg(), progress=False)
    st = {e["name"]: e["status"] for e in rep["shards"]}
    assert st["S4_walking2_0002.h5"] == "adopted" and rep["converted_frames"] == 0
    assert sums(out) == sums(reference)


def test_interrupt_inside_leaves_no_partial_shard(root, tmp_path, monkeypatch):
    out = tmp_path / "intr"
    calls = []

    def hook(name, rows):
        calls.append(name)
        if len(calls) == 3:  # second batch of the second shard
            raise KeyboardInterrupt

    monkeypatch.setattr(cv, "_after_batch_hook", hook)
    with pytest.raises(KeyboardInterrupt):
        cv.convert(root, out, cfg(), progress=False)
    assert hidden(out) == []
    assert list(sums(out)) == ["S1_acting1_0000.h5"]
    assert sorted(p.name for p in out.glob("*.h5")) == ["S1_acting1_0000.h5"]


def test_truncated_sensors_file_names_it_and_writes_nothing(root, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    sensors = bad / "imu" / "s4" / "s4_walking2_Xsens.sensors"
    if not sensors.exists():
        sensors = next((bad / "imu").glob("*4/*walking2*_Xsens.sensors"))
    lines = sensors.read_text().splitlines(keepends=True)
    sensors.write_text("".join(lines[: len(lines) // 2]))
    out = tmp_path / "out"
    with pytest.raises(FormatError, match=sensors.name):
        cv.convert(bad, out, cfg(), sequences="walking2", subjects=4, progress=False)
    assert not out.exists()  # the run wrote no shard: it leaves no OUT (nor a manifest or lock files)
    # with keep_going the other sequences are converted and the failure is reported
    rep = cv.convert(bad, out, cfg(), subjects="4", progress=False, keep_going=True)
    assert len(rep["failures"]) == 1 and sensors.name in rep["failures"][0]
    assert {n.split("_")[1] for n in sums(out)} == {"acting1"}
    # and through the CLI: exit status 1, the file named on stderr
    p = subprocess.run(
        [sys.executable, "-m", "deepfuse", "convert", str(bad), str(tmp_path / "cli"), "--subjects", "4", "--sequences", "walking2", "--no-progress"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 1 and sensors.name in p.stderr
    assert not list((tmp_path / "cli").glob("*.h5"))


def test_missing_camera_mattes_name_the_file(root, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    victim = next((bad / "mattes").glob("S1/acting1/*cam3*"))
    if victim.is_dir():
        shutil.rmtree(victim)
    else:
        victim.unlink()
    with pytest.raises(FormatError, match="cam3"):
        cv.convert(bad, tmp_path / "o", cfg(center="gt"), subjects=1, sequences="acting1", progress=False)
    assert not (tmp_path / "o").exists()


def test_shard_i_of_n_partitions_sequences(root, reference, tmp_path):
    avail = TotalCapture(root).sequences()
    parts = [cv.select_sequences(avail, shard=(i, 3)) for i in range(3)]
    assert sorted(sum(parts, [])) == sorted(avail)
    assert sum(len(p) for p in parts) == len(set(sum(parts, [])))
    out = tmp_path / "jobs"
    for i in range(2):  # two array jobs filling one folder
        rc = df_cli(
            [
                "convert",
                str(root),
                str(out),
                "--shard",
                f"{i}/2",
                "--frames-per-shard",
                "4",
                "--batch",
                "3",
                "--no-progress",
            ]
        )
        assert rc == 0
    assert sums(out) == sums(reference)
    with pytest.raises(ValueError, match="shard"):
        cv.select_sequences(avail, shard=(2, 2))


def test_other_configuration_is_refused_unless_overwrite(root, reference, tmp_path):
    out = tmp_path / "cfg"
    shutil.copytree(reference, out)
    with pytest.raises(cv.ConvertError, match="another configuration"):
        cv.convert(root, out, cfg(center="gt"), progress=False)
    rep = cv.convert(root, out, cfg(center="gt"), subjects=1, sequences="walking2", progress=False, overwrite=True)
    assert rep["converted_frames"] == rep["frames"]
    assert all(n.startswith("S1_walking2_") for n in sums(out))
    assert sorted(p.name for p in out.glob("*.h5")) == sorted(sums(out))


def test_workers_give_the_same_shards(root, reference, tmp_path):
    out = tmp_path / "w2"
    rep = cv.convert(root, out, cfg(), workers=2, threads=1, progress=False)
    assert rep["converted_frames"] == rep["frames"]
    assert sums(out) == sums(reference)
    assert hidden(out) == []


def test_cli_split_and_report(root, tmp_path):
    out = tmp_path / "cli"
    rc = df_cli(
        [
            "convert",
            str(root),
            str(out),
            "--split",
            "test",
            "--center",
            "gt",
            "--max-frames",
            "2",
            "--no-progress",
            "--report",
            str(tmp_path / "r.json"),
        ]
    )
    assert rc == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    assert sorted(rep["sequences"]) == ["S1 walking2", "S4 walking2"] and rep["frames"] == 4
    assert set(rep["timings"]) >= {"decode", "center", "pack", "write"}
    assert df_cli(["convert", str(root), str(tmp_path / "none"), "--subjects", "9", "--no-progress"]) == 1


def df_cli(argv: list[str]) -> int:
    from deepfuse.cli import main

    return main(argv)


def test_camera_subset(root, tmp_path):
    out = tmp_path / "sub"
    cv.convert(
        root, out, cfg(center="gt", cameras=(1, 3, 5, 7), max_frames=2), subjects=4, sequences="acting1", progress=False
    )
    ds = TotalCapture(root)
    seq = ds.open(4, "acting1")
    data = ShardDataset(out, float_dtype=np.float64)
    assert len(data.cameras) == 4 and [c.name for c in data.cameras] == ["cam1", "cam3", "cam5", "cam7"]
    for i in range(2):
        it = data.row(i)
        assert len(it["mattes"]) == 4 and it["joint_visible"].shape == (4, 21)
        cams = [ds.cameras[k] for k in (0, 2, 4, 6)]
        grid = df.VoxelGrid(tuple(it["center"]), 0.0, 16, 140.0)
        expect = df.multi_channel_volume(seq.mattes(i)[[0, 2, 4, 6]], cams, grid)
        np.testing.assert_array_equal(data.volume(i, grid), expect)


def test_bound_of_the_time_split():
    # decoding overlaps the main thread: it bounds the run only when it takes longer than all the rest
    t = {"decode": 0.5, "decode_busy": 9.0, "center": 1.0, "pack": 4.0, "write": 1.0, "commit": 0.5}
    bound, split = cv.bound_of(t)
    assert bound == "decode" and split["decode"] == 9.0 and split["waited"] == 0.5 and split["write"] == 1.5
    t["decode_busy"] = 6.0  # < 1 + 4 + 1.5
    assert cv.bound_of(t)[0] == "pack"
    t.update(center=5.0)
    assert cv.bound_of(t)[0] == "center"
    assert cv.bound_of({})[0] == "-"


def test_report_times_only_this_runs_shards(root, reference, tmp_path):
    out = tmp_path / "again"
    shutil.copytree(reference, out)
    rep = cv.convert(root, out, cfg(), progress=False)
    assert rep["converted_frames"] == 0 and rep["timings"] == {}
    assert cv.bound_of(rep["timings"])[0] == "-"


@pytest.mark.parametrize("kw", [dict(subjects=[7]), dict(sequences=["nosuch1"]), dict(shard=(9, 10))])
def test_an_empty_selection_writes_nothing(root, tmp_path, kw):
    # OUT was created with a manifest and lock files although nothing was selected
    out = tmp_path / "o"
    rep = cv.convert(root, out, cv.ConvertConfig(center="gt"), progress=False, **kw)
    assert rep["sequences"] == [] and rep["shards"] == [] and rep["frames"] == 0 and rep["failures"] == []
    assert not out.exists()


def test_the_cli_says_an_empty_selection_wrote_nothing(root, tmp_path, capsys):
    from deepfuse.cli import main

    out = tmp_path / "o"
    assert main(["convert", str(root), str(out), "--subjects", "7", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "deepfuse convert: error: no sequence of" in err and "nothing was written" in err
    assert not out.exists()


# --- the subject and sequence lists of a selection ------------------------------------------------


def test_parse_list_subjects_and_names():
    assert _parse_list(None, int) is None
    assert _parse_list("S1, s2;3", int) == [1, 2, 3]
    assert _parse_list(np.int64(4), int) == [4]
    assert _parse_list(["s5", 6], int) == [5, 6]
    assert _parse_list("Acting1,WALKING2,", str) == ["acting1", "walking2"]
    with pytest.raises(ArgumentError, match="expected subject numbers like 1,2 or S1,S2, got 'x'"):
        _parse_list("1,x", int)


def test_an_empty_frame_at_the_start_of_a_batch_takes_the_last_centre_of_the_batch_before():
    """convert's centring carries the hull centre from one decoded batch to the next: a frame
    without a hull that opens a batch falls back to the last frame of the previous batch (the
    nearest in time), as a dropout inside a batch falls back to the frame before it."""
    from types import SimpleNamespace

    from test_centering import render_spheres, ring_cameras

    cams = ring_cameras()
    job = SimpleNamespace(cfg=cv.ConvertConfig().validate(), cams=cams, seq=SimpleNamespace())
    hc = HullCenterer(cams)
    state = {"prev": None, "fallbacks": 0, "partial": 0}
    tm = dict.fromkeys(cv.STAGES, 0.0)
    walk = [np.array([x, 0.0, 900.0]) for x in (-600.0, 600.0)]
    first = cv._packed_batch(job, hc, [list(render_spheres(cams, [(c, 300.0)])) for c in walk], state, tm)
    assert first["center_ok"].tolist() == [True, True]
    np.testing.assert_allclose(first["center"], np.stack(walk), atol=60.0)  # one 100 mm hull voxel or so
    empty = [np.zeros((c.height, c.width), np.uint8) for c in cams]
    second = cv._packed_batch(job, hc, [empty, empty], state, tm)
    assert second["center_ok"].tolist() == [False, False] and state["fallbacks"] == 2
    np.testing.assert_array_equal(second["center"], np.stack([first["center"][1]] * 2))
    assert second["center_voxels"].tolist() == [0, 0]
    assert all(m is not None for fr in second["mattes"] for m in fr)  # empty mattes are views that see nothing
