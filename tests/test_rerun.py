"""Rerun recordings: write a tiny scene, read the .rrd back with rerun's chunk reader, check its content."""

from __future__ import annotations

import errno
import os
from pathlib import Path

import numpy as np
import pytest
import rerun.chunk as rrc

import deepfuse as df
from deepfuse import rerun_log
from deepfuse.errors import ArgumentError, OutputPathError, ShapeError
from deepfuse.skeleton import IMU_BONE_START, TC_PARENTS
from deepfuse.synth.studio import make_cameras

N = 4
FRAMES = np.arange(N) + 10


def _read(path):
    """{entity path: {column: [values per row]}} of every chunk in the recording (rows concatenated)."""
    out: dict[str, dict[str, list]] = {}
    for ch in rrc.RrdReader(str(path)).store().stream().to_chunks():
        rb = ch.to_record_batch()
        cols = out.setdefault(ch.entity_path, {})
        for name in rb.schema.names:
            if name not in ("rerun.controls.RowId", "log_time", "RecordingInfo:start_time"):
                cols.setdefault(name, []).extend(rb.column(name).to_pylist())
    return out


def _by_frame(cols, component):
    return dict(zip(cols["frame"], cols[component]))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    cams = [c.scaled(0.1) for c in make_cameras(0, 3)]  # 192 x 108
    rng = np.random.default_rng(0)
    gt = np.array([0.0, 0.0, 1000.0]) + rng.uniform(-400, 400, (N, 21, 3))
    mattes = np.zeros((N, 3, 108, 192), np.uint8)
    mattes[:, :, 30:80, 80:110] = 255
    grids = [df.VoxelGrid((10.0 * i, 0.0, 1000.0), 0.3, 8, 250.0) for i in range(N)]
    mcv = np.stack([df.multi_channel_volume(mattes[i], cams, grids[i]) for i in range(N)])
    hull = mcv.min(axis=1).astype(np.float32)
    dirs = rng.normal(size=(N, 13, 3))
    dirs[:, 4] = 0.0  # a missing IMU: no ray
    series = dict(mattes=mattes, grids=grids, mcv=mcv, hull=hull, bone_starts=gt[:, list(IMU_BONE_START)],
                  bone_dirs=dirs, stage1=gt + 30.0, stage2=gt + 3.0, gt=gt)  # fmt: skip
    path = tmp_path_factory.mktemp("rrd") / "scene.rrd"
    out = rerun_log.record_rerun(path, cams, frames=FRAMES, fps=50.0, matte_scale=0.25, **series)
    return cams, series, out, _read(out)


def test_entities_and_frame_count(scene):
    cams, _, path, rec = scene
    assert [p.name for p in path.parent.iterdir()] == ["scene.rrd"]
    want = {"/world", "/world/grid", "/world/mcv", "/world/hull", "/world/imu_bones"}
    want |= {f"/world/cameras/{c.name}" for c in cams} | {f"/world/cameras/{c.name}/matte" for c in cams}
    want |= {f"/world/skeleton/{s}{j}" for s in ("stage1", "stage2", "gt") for j in ("", "/joints")}
    assert want <= set(rec)
    for ent in want - {"/world"} - {f"/world/cameras/{c.name}" for c in cams}:
        assert sorted(rec[ent]["frame"]) == FRAMES.tolist(), ent
    times = sorted(t.total_seconds() for t in rec["/world/skeleton/gt"]["time"])
    np.testing.assert_allclose(times, FRAMES / 50.0)


def test_skeleton_coordinates(scene):
    _, s, _, rec = scene
    for layer in ("stage1", "stage2", "gt"):
        joints = _by_frame(rec[f"/world/skeleton/{layer}/joints"], "Points3D:positions")
        strips = _by_frame(rec[f"/world/skeleton/{layer}"], "LineStrips3D:strips")
        for i, f in enumerate(FRAMES):
            np.testing.assert_allclose(np.array(joints[f]), s[layer][i], atol=1e-3)
            bones = np.array(strips[f])  # (20, 2, 3): parent -> child
            want = np.stack([s[layer][i][[p, j]] for j, p in enumerate(TC_PARENTS) if p >= 0])
            np.testing.assert_allclose(bones, want, atol=1e-3)


def test_cameras_volumes_and_rays(scene):
    cams, s, _, rec = scene
    for cam in cams:
        ent = rec[f"/world/cameras/{cam.name}"]
        small = cam.scaled(0.25)
        k = np.array(ent["Pinhole:image_from_camera"][0]).reshape(3, 3).T  # stored column-major
        np.testing.assert_allclose(k, small.K, rtol=1e-6)
        assert ent["Pinhole:resolution"][0][0] == pytest.approx([small.width, small.height])
        np.testing.assert_allclose(ent["Transform3D:translation"][0][0], cam.center, atol=1e-3)
        rot = np.array(ent["Transform3D:mat3x3"][0]).reshape(3, 3).T
        np.testing.assert_allclose(rot, cam.R.T, atol=1e-6)  # camera -> world
        fmt = rec[f"/world/cameras/{cam.name}/matte"]["Image:format"][0][0]
        assert (fmt["width"], fmt["height"]) == (small.width, small.height)
        img = np.array(_by_frame(rec[f"/world/cameras/{cam.name}/matte"], "Image:buffer")[FRAMES[1]][0], np.uint8)
        img = img.reshape(small.height, small.width)
        # the matte's 255 box (rows 30-79, cols 80-109 at full size) seen at a quarter of the size
        rows, cols = np.nonzero(img == 255)
        assert set(np.unique(img)) == {0, 255}
        assert (rows.min(), rows.max(), cols.min(), cols.max()) == (7, 19, 20, 26)  # floor(4 i + 2) in the box
    mcv_pts = _by_frame(rec["/world/mcv"], "Points3D:positions")
    hull_c = _by_frame(rec["/world/hull"], "Boxes3D:centers")
    rays = _by_frame(rec["/world/imu_bones"], "LineStrips3D:strips")
    for i, f in enumerate(FRAMES):
        g = s["grids"][i]
        seen = (s["mcv"][i] > 0).sum(axis=0) >= 2  # default min_views = K - 1
        np.testing.assert_allclose(np.array(mcv_pts[f]), g.centers()[seen], atol=1e-3)
        np.testing.assert_allclose(np.array(hull_c[f]), g.centers()[s["hull"][i] >= 0.5], atol=1e-3)
        r = np.array(rays[f])
        assert r.shape == (12, 2, 3)  # 13 IMUs, one without a direction
        np.testing.assert_allclose(r[:, 0], np.delete(s["bone_starts"][i], 4, axis=0), atol=1e-3)
        d = np.delete(s["bone_dirs"][i], 4, axis=0)
        np.testing.assert_allclose(r[:, 1] - r[:, 0], 400.0 * d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-3)


def test_failed_recording_leaves_no_file(tmp_path):
    cams = make_cameras(0, 2)
    with pytest.raises(ShapeError, match="stage2"):
        with rerun_log.RerunRecorder(tmp_path / "x.rrd", cams) as rec:
            rec.log_frame(0, stage2=np.zeros((21, 3)))
            rec.log_frame(1, stage2=np.zeros((20, 3)))
    assert list(tmp_path.iterdir()) == []


def test_bad_input(tmp_path):
    cams = make_cameras(0, 2)
    j = np.zeros((3, 21, 3))
    with pytest.raises(ShapeError, match="lengths"):
        rerun_log.record_rerun(tmp_path / "a.rrd", cams, stage2=j, gt=j[:2])
    with pytest.raises(ArgumentError, match="unknown series"):
        rerun_log.record_rerun(tmp_path / "a.rrd", cams, joints=j)
    with pytest.raises(ArgumentError, match="nothing to record"):
        rerun_log.record_rerun(tmp_path / "a.rrd", cams)
    with pytest.raises(ArgumentError, match="grid"):
        rerun_log.record_rerun(tmp_path / "a.rrd", cams, hull=np.zeros((3, 4, 4, 4)))
    with pytest.raises(ArgumentError, match="unique"):
        rerun_log.RerunRecorder(tmp_path / "a.rrd", [cams[0], cams[0]])
    with pytest.raises(ShapeError, match="mattes"):
        rerun_log.record_rerun(tmp_path / "a.rrd", cams, mattes=[np.zeros((2, 10, 10), np.uint8)])
    assert list(tmp_path.iterdir()) == []


def test_a_folder_as_the_recording_is_refused_up_front(tmp_path):
    """It used to record the whole sequence, then fail naming the temporary file, and leave it."""
    folder = tmp_path / "w"
    folder.mkdir()
    with pytest.raises(ArgumentError, match=r"path: .*w is a folder, not a file") as exc:
        rerun_log.RerunRecorder(folder, make_cameras(0, 2))
    assert ".tmp-" not in str(exc.value)
    with pytest.raises(ArgumentError, match="is a folder"):
        rerun_log.record_rerun(folder, make_cameras(0, 2), stage2=np.zeros((2, 21, 3)))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w"] and list(folder.iterdir()) == []


def test_a_path_below_a_file_names_the_file(tmp_path):
    a_file = tmp_path / "a_file"
    a_file.write_text("mine")
    with pytest.raises(OutputPathError, match=f"^path: {a_file} is a file, not a folder$"):
        rerun_log.RerunRecorder(a_file / "sub" / "x.rrd", make_cameras(0, 2))
    with pytest.raises(OutputPathError, match=f"^path_rrd: {a_file} is a file, not a folder$"):
        rerun_log.record_rerun(a_file / "x.rrd", make_cameras(0, 2), stage2=np.zeros((2, 21, 3)))
    assert [p.name for p in tmp_path.iterdir()] == ["a_file"] and a_file.read_text() == "mine"


def test_a_folder_that_takes_no_file_is_refused_up_front(tmp_path, monkeypatch):
    """The shared write probe refusing (as a read-only folder does for anyone but root) is an
    OutputPathError naming the argument, the path and the folder, before any folder is made."""
    from deepfuse import _atomic

    real = _atomic.probe_write

    def probe(folder, name=""):
        if Path(folder) == tmp_path:
            raise PermissionError(errno.EACCES, "Permission denied", str(folder))
        return real(folder, name)

    monkeypatch.setattr(_atomic, "probe_write", probe)
    target = tmp_path / "new" / "x.rrd"
    with pytest.raises(OutputPathError) as exc:
        rerun_log.RerunRecorder(target, make_cameras(0, 2))
    assert str(exc.value) == f"path: {target} cannot be written (Permission denied in {tmp_path})"
    assert isinstance(exc.value, OSError) and isinstance(exc.value, ArgumentError)
    with pytest.raises(OutputPathError, match=f"^path_rrd: {target} cannot be written"):
        rerun_log.record_rerun(target, make_cameras(0, 2), stage2=np.zeros((2, 21, 3)))
    assert list(tmp_path.iterdir()) == []  # no parent folder, no temporary file


def _a_folder_that_takes_no_file(tmp_path) -> Path:
    """A real folder where no file can be made: a read-only one, or (root ignores permissions)
    sysfs; skips where there is none."""
    if not (hasattr(os, "geteuid") and os.geteuid() == 0):
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        return ro
    sys_fs = Path("/sys")
    try:
        from deepfuse import _atomic

        _atomic.probe_write(sys_fs, "x.rrd")
    except OSError:
        return sys_fs
    pytest.skip("no folder that refuses a file here")


def test_a_real_folder_that_takes_no_file_is_an_output_path_error(tmp_path):
    """The rerun SDK's own error would be a bare RuntimeError ("Failed to create file")."""
    folder = _a_folder_that_takes_no_file(tmp_path)
    target = folder / "x.rrd"
    try:
        with pytest.raises(OutputPathError, match=rf"^path: {target} cannot be written \(.+ in {folder}\)$"):
            rerun_log.RerunRecorder(target, make_cameras(0, 2))
    finally:
        if folder != Path("/sys"):
            folder.chmod(0o700)
    assert not target.exists()


def test_a_failed_rename_on_close_removes_the_temporary_file(tmp_path):
    rec = rerun_log.RerunRecorder(tmp_path / "x.rrd", make_cameras(0, 2))
    rec.log_frame(0, stage2=np.zeros((21, 3)))
    (tmp_path / "x.rrd").mkdir()  # appears while recording: the final rename fails
    with pytest.raises(IsADirectoryError) as exc:
        rec.close()
    assert ".tmp-" not in str(exc.value) and "x.rrd" in str(exc.value)
    assert [p.name for p in tmp_path.iterdir()] == ["x.rrd"]


def test_a_failure_while_opening_leaves_no_temporary_file(tmp_path):
    tiny = df.Camera([[10.0, 0, 0.5], [0, 10.0, 0.5], [0, 0, 1]], np.eye(3), [0, 0, 3000.0], image_size=(1, 1),
                     name="tiny")  # fmt: skip
    with pytest.raises(df.errors.CameraError, match="tiny"):
        rerun_log.RerunRecorder(tmp_path / "x.rrd", [tiny], matte_scale=0.25)  # a 0 x 0 matte
    assert list(tmp_path.iterdir()) == []
