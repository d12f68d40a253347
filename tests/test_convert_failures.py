"""deepfuse convert on corrupt input and interrupted reruns: nothing half-written is left.

* A run that writes no shard (every sequence fails, TotalCapture-format or Human3.6M) leaves no
  OUT behind when it created OUT, and an existing OUT keeps exactly what it held.
* ``--keep-going`` reports how many sequences were converted, already done and failed, and exits 1
  when one failed.
* The manifest never lists a shard whose file is missing or another file than it describes: a
  listed shard that is converted again leaves the manifest before its file is deleted, and
  ``overwrite`` deletes another configuration's shards only once the new manifest is written.

The invariant is checked independently of the converter: every listed file exists, its content
checksum (recomputed from the file) is the listed one and it holds the listed number of frames.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import shutil
from pathlib import Path

import h5py
import pytest

from deepfuse import synth
from deepfuse.cli import main
from deepfuse.data import convert as cv
from deepfuse.data import shards as sh
from deepfuse.data.shards import MANIFEST_NAME, ShardDataset, shard_checksum
from deepfuse.errors import FormatError
from reference import h36m_calibration_dir


def cfg(**kw) -> cv.ConvertConfig:
    return cv.ConvertConfig(**dict(dict(frames_per_shard=4, batch=3, center="gt"), **kw))


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    """S1 walking2 and acting1, 9-11 frames (3 shards of at most 4 frames each)."""
    r = tmp_path_factory.mktemp("tc_fail")
    synth.generate(r, subjects=(1,), sequences=["walking2", "acting1"], frames=9, render_scale=0.1, progress=False,
                   seed=5)  # fmt: skip
    return r


@pytest.fixture(scope="module")
def reference(root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tc_ref") / "out"
    cv.convert(root, out, cfg(), progress=False)
    return out


def truncate(path: Path, keep: float = 0.5) -> Path:
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    return path


@pytest.fixture
def bad(root, tmp_path) -> Path:
    """A copy of ``root`` whose S1 walking2 IMU file is cut in half (acting1 is intact)."""
    b = tmp_path / "bad"
    shutil.copytree(root, b)
    truncate(b / "imu" / "s1" / "s1_walking2_Xsens.sensors")
    return b


def listed(out: Path) -> dict:
    return json.loads((out / MANIFEST_NAME).read_text())["shards"]


def manifest_matches_files(out: Path) -> dict:
    """Every listed shard exists with the listed checksum and frame count; returns the listing."""
    entries = listed(out)
    for name, e in entries.items():
        assert (out / name).is_file(), f"{name} is listed but missing"
        assert shard_checksum(out / name) == e["sha256"], f"{name} is not the file its entry describes"
        with h5py.File(out / name, "r") as f:
            assert f["frame"].shape[0] == e["frames"], name
    assert len(ShardDataset(out)) == sum(e["frames"] for e in entries.values())
    return entries


def snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


# --- 1: a run that writes no shard leaves no OUT ---------------------------------------------------
def test_every_sequence_failing_leaves_no_out(bad, tmp_path, capsys):
    out = tmp_path / "new" / "out"  # the parent is created by the run too
    with pytest.raises(FormatError, match="s1_walking2_Xsens.sensors"):
        cv.convert(bad, out, cfg(), sequences="walking2", progress=False)
    assert not (tmp_path / "new").exists()
    rep = cv.convert(bad, out, cfg(), sequences="walking2", progress=False, keep_going=True)
    assert rep["failed_sequences"] == ["S1 walking2"] and rep["converted_sequences"] == [] and rep["shards"] == []
    assert not (tmp_path / "new").exists()
    assert main(["convert", str(bad), str(out), "--sequences", "walking2", "--no-progress", "--keep-going"]) == 1
    captured = capsys.readouterr()
    assert "1 sequence (0 converted, 0 already done, 1 failed)" in captured.out, captured.out
    assert f"no shard was written; {out} was not kept" in captured.err
    assert not (tmp_path / "new").exists()


def test_a_truncated_matte_video_leaves_no_out(root, tmp_path):
    b = tmp_path / "bad"
    shutil.copytree(root, b)
    video = truncate(next((b / "mattes" / "S1" / "acting1").glob("*cam3.mp4")))
    out = tmp_path / "out"
    assert main(["convert", str(b), str(out), "--sequences", "acting1", "--center", "gt", "--no-progress"]) == 1
    assert not out.exists()
    with pytest.raises(FormatError, match=video.name):
        cv.convert(b, out, cfg(), sequences="acting1", progress=False)
    assert not out.exists()


def test_an_existing_out_keeps_what_it_held(bad, tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("the user's own file\n")
    rep = cv.convert(bad, out, cfg(), sequences="walking2", progress=False, keep_going=True)
    assert rep["failed_sequences"] == ["S1 walking2"]
    assert snapshot(out) == {"notes.txt": b"the user's own file\n"}  # no manifest, no lock files added


def test_an_out_with_shards_loses_nothing_when_a_new_sequence_fails(bad, root, reference, tmp_path):
    out = tmp_path / "out"
    cv.convert(root, out, cfg(), sequences="acting1", progress=False)
    shards = {p.name: p.read_bytes() for p in out.glob("*.h5")}
    before = sorted(p.name for p in out.iterdir())
    rep = cv.convert(bad, out, cfg(), progress=False, keep_going=True)
    assert rep["failed_sequences"] == ["S1 walking2"] and rep["skipped_sequences"] == ["S1 acting1"]
    assert {p.name: p.read_bytes() for p in out.glob("*.h5")} == shards
    assert set(before) <= {p.name for p in out.iterdir()}
    assert {k: v["sha256"] for k, v in manifest_matches_files(out).items()} == {
        k: v["sha256"] for k, v in listed(reference).items() if "acting1" in k
    }


def test_out_is_kept_while_another_run_is_live(bad, tmp_path, monkeypatch):
    """A run that wrote nothing never removes a folder another run is converting into."""
    out = tmp_path / "shared"
    held = []
    real = cv._prepare_output

    def prepare_and_join_another_run(path: Path) -> None:
        real(path)
        if not held:  # another convert starts on the folder this run made, and stays live
            fd = os.open(path / cv.RUN_LOCK, os.O_RDWR | os.O_CREAT)
            fcntl.flock(fd, fcntl.LOCK_SH)
            held.append(fd)

    monkeypatch.setattr(cv, "_prepare_output", prepare_and_join_another_run)
    try:
        cv.convert(bad, out, cfg(), sequences="walking2", progress=False, keep_going=True)
        assert (out / MANIFEST_NAME).is_file() and listed(out) == {}
    finally:
        os.close(held[0])


# --- 2: --keep-going counts sequences ---------------------------------------------------------------
def test_keep_going_counts_converted_skipped_and_failed_sequences(bad, tmp_path, capsys):
    out = tmp_path / "out"
    argv = ["convert", str(bad), str(out), "--center", "gt", "--frames-per-shard", "4", "--no-progress", "--keep-going"]
    assert main(argv) == 1
    captured = capsys.readouterr()
    assert "2 sequences (1 converted, 0 already done, 1 failed)" in captured.out, captured.out
    assert "failed: S1 walking2: FormatError" in captured.err and "s1_walking2_Xsens.sensors" in captured.err
    assert sorted(listed(out)) == ["S1_acting1_0000.h5", "S1_acting1_0001.h5", "S1_acting1_0002.h5"]
    assert main(argv) == 1  # the rerun: acting1 is already done, walking2 still fails
    assert "2 sequences (0 converted, 1 already done, 1 failed)" in capsys.readouterr().out


# --- 3: Human3.6M ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def h36m(tmp_path_factory) -> Path:
    """S1: Directions, Directions 1, Greeting, Greeting 1; 6 frames (frames 0 and 5 converted)."""
    calib = h36m_calibration_dir()
    if not (calib / "camera-parameters.json").is_file():
        pytest.skip("no Human3.6M calibration")
    from deepfuse.synth.h36m import generate_h36m

    r = tmp_path_factory.mktemp("h36m_fail")
    return generate_h36m(r, subjects=(1,), actions=("Directions", "Greeting"), frames=6, seed=5, render_scale=0.125,
                         calibration=calib, progress=False)  # fmt: skip


def damage_mask_header(path: Path) -> None:
    """Make the object header of the mask file's ``Masks`` dataset unreadable (h5py: KeyError)."""
    with h5py.File(path, "r") as f:
        addr = f.id.links.get_info(b"Masks").u + f.id.get_create_plist().get_userblock()
    data = bytearray(path.read_bytes())
    data[addr] = 0x7F  # the header's version byte
    path.write_bytes(bytes(data))


def test_h36m_every_trial_failing_leaves_no_out(h36m, tmp_path):
    b = tmp_path / "bad"
    shutil.copytree(h36m, b)
    pose = truncate(b / "S1" / "MyPoseFeatures" / "D3_Positions" / "Directions.cdf")
    out = tmp_path / "out"
    with pytest.raises(FormatError, match=pose.name):
        cv.convert(b, out, cfg(), sequences="Directions", progress=False)
    assert not out.exists()
    rep = cv.convert(b, out, cfg(), sequences="Directions", progress=False, keep_going=True)
    assert rep["failed_sequences"] == ["S1 Directions"] and pose.name in rep["failures"][0]
    assert not out.exists()


def test_h36m_keep_going_counts_and_a_damaged_mask_header_is_a_format_error(h36m, tmp_path, capsys):
    b = tmp_path / "bad"
    shutil.copytree(h36m, b)
    truncate(b / "S1" / "MyPoseFeatures" / "D3_Positions" / "Directions.cdf")
    mask = b / "S1" / "MySegmentsMat" / "ground_truth_bs" / "Greeting.55011271.mat"
    damage_mask_header(mask)
    with pytest.raises(FormatError, match=mask.name) as ei:  # it was h5py's KeyError, which stopped the run
        cv.convert(b, tmp_path / "one", cfg(), sequences="Greeting", progress=False)
    assert isinstance(ei.value, ValueError) and not (tmp_path / "one").exists()
    out = tmp_path / "out"
    argv = ["convert", str(b), str(out), "--center", "gt", "--no-progress", "--keep-going"]
    assert main(argv) == 1
    captured = capsys.readouterr()
    assert "4 sequences (2 converted, 0 already done, 2 failed)" in captured.out, captured.out
    assert "failed: S1 Greeting: FormatError" in captured.err and mask.name in captured.err
    assert sorted(listed(out)) == ["S1_Directions-1_0000.h5", "S1_Greeting-1_0000.h5"]
    manifest_matches_files(out)


# --- 4: the manifest never lists a missing or another file ------------------------------------------
def test_interrupted_rewrite_of_a_corrupt_listed_shard(root, reference, tmp_path, monkeypatch):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    victim = "S1_walking2_0001.h5"
    with h5py.File(out / victim, "r+") as f:
        f["joints"][0, 0, 0] += 1.0  # no longer verifies: converted again by the next run

    def interrupt(name, rows):
        if name == victim:
            raise KeyboardInterrupt

    monkeypatch.setattr(cv, "_after_batch_hook", interrupt)
    with pytest.raises(KeyboardInterrupt):
        cv.convert(root, out, cfg(), progress=False)
    entries = manifest_matches_files(out)  # it listed the deleted file
    assert victim not in entries and not (out / victim).exists()
    monkeypatch.setattr(cv, "_after_batch_hook", None)
    cv.convert(root, out, cfg(), progress=False)
    assert {k: v["sha256"] for k, v in manifest_matches_files(out).items()} == {
        k: v["sha256"] for k, v in listed(reference).items()
    }


def _cut_gt(root: Path, frames: int) -> None:
    for name in ("gt_skel_gbl_pos.txt", "gt_skel_gbl_ori.txt"):
        p = root / "vicon" / "S1" / "walking2" / name
        lines = p.read_text().splitlines()
        p.write_text("\n".join(lines[: 1 + frames]) + "\n")


def test_interrupted_rerun_after_the_source_got_longer(root, tmp_path, monkeypatch):
    src = tmp_path / "src"
    shutil.copytree(root, src)
    keep = tmp_path / "vicon_full"
    shutil.copytree(src / "vicon", keep)
    _cut_gt(src, 5)  # 5 frames: parts 0 (4 frames) and 1 (1 frame)
    out = tmp_path / "out"
    cv.convert(src, out, cfg(), sequences="walking2", progress=False)
    assert {k: v["frames"] for k, v in listed(out).items()} == {"S1_walking2_0000.h5": 4, "S1_walking2_0001.h5": 1}
    shutil.rmtree(src / "vicon")
    shutil.copytree(keep, src / "vicon")  # 9 frames now: every part changes (3 parts)

    def interrupt(name, rows):
        if name == "S1_walking2_0001.h5":  # after part 0 is rewritten and listed
            raise KeyboardInterrupt

    monkeypatch.setattr(cv, "_after_batch_hook", interrupt)
    with pytest.raises(KeyboardInterrupt):
        cv.convert(src, out, cfg(), sequences="walking2", progress=False)
    # part 1 stayed listed with its old 1-frame entry although its file was deleted
    assert sorted(manifest_matches_files(out)) == ["S1_walking2_0000.h5"]
    monkeypatch.setattr(cv, "_after_batch_hook", None)
    cv.convert(src, out, cfg(), sequences="walking2", progress=False)
    fresh = tmp_path / "fresh"
    cv.convert(src, fresh, cfg(), sequences="walking2", progress=False)
    assert {k: v["sha256"] for k, v in manifest_matches_files(out).items()} == {
        k: v["sha256"] for k, v in listed(fresh).items()
    }


def test_a_failed_overwrite_deletes_nothing_the_manifest_lists(root, reference, tmp_path, monkeypatch):
    out = tmp_path / "out"
    shutil.copytree(reference, out)
    before = listed(out)
    real = sh.atomic_write_json

    def full_disk(path, obj, **kw):
        if Path(path).name == MANIFEST_NAME:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
        return real(path, obj, **kw)

    monkeypatch.setattr(sh, "atomic_write_json", full_disk)
    with pytest.raises(sh.ShardWriteError, match="no space left"):
        cv.convert(root, out, cfg(center="hull"), progress=False, overwrite=True)
    # the old manifest is still there: its shards must be too (they were deleted first)
    assert listed(out) == before
    manifest_matches_files(out)
    monkeypatch.setattr(sh, "atomic_write_json", real)
    rep = cv.convert(root, out, cfg(center="hull", max_frames=2), sequences="acting1", progress=False, overwrite=True)
    assert rep["converted_frames"] == 2
    assert sorted(manifest_matches_files(out)) == ["S1_acting1_0000.h5"]
    assert sorted(p.name for p in out.glob("*.h5")) == ["S1_acting1_0000.h5"]  # the old shards are gone


def test_a_run_that_waited_while_out_was_removed_starts_again(root, reference, tmp_path, monkeypatch):
    """A run that waits for the run lock while a run that wrote nothing removes OUT holds the lock
    of a deleted file: it makes OUT again instead of failing on the missing folder."""
    out = tmp_path / "out"
    real = cv._run_lock
    calls = []

    @contextlib.contextmanager
    def lock_then_lose_the_folder(path, overwrite):
        with real(path, overwrite):
            calls.append(path)
            if len(calls) == 1:  # what the other run's cleanup did while this one waited
                shutil.rmtree(path)
            yield

    monkeypatch.setattr(cv, "_run_lock", lock_then_lose_the_folder)
    rep = cv.convert(root, out, cfg(), sequences="acting1", progress=False)
    assert len(calls) == 2 and rep["converted_sequences"] == ["S1 acting1"]
    assert {k: v["sha256"] for k, v in manifest_matches_files(out).items()} == {
        k: v["sha256"] for k, v in listed(reference).items() if "acting1" in k
    }
