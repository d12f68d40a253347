"""The data tools (convert, doctor, the readers, synth) on captures that are valid but unusual or
slightly damaged, each case on a tiny synthetic capture:

* mattes stored at another resolution than the calibration: convert, evaluation and training
  from a root voxelise through the cameras of the stored mattes (references: the MCV of the
  reader's mattes through those cameras, the predictions and items of the unscaled root);
* a gap or a duplicate number in a PNG matte folder, an IMU frame missing a sensor line and a
  calibration header that under-counts its cameras are FormatErrors naming the file and place;
* doctor on a Human3.6M root, and a selection that matches nothing;
* an unreadable manifest (how to recover; ``overwrite=True`` starts over);
* synth into a folder holding another dataset, or one it did not write, and the options that
  do not apply to ``synth --dataset h36m``;
* a rerun of convert after the source changed length equals a fresh conversion.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from deepfuse import VoxelGrid, synth
from deepfuse.data import convert as cv
from deepfuse.data import doctor
from deepfuse.data.mattes import ImageFolderMattes, _check_numbering, find_matte_source
from deepfuse.data.shards import MANIFEST_NAME, ShardDataset
from deepfuse.data.totalcapture import TotalCapture, read_calibration
from deepfuse.errors import ArgumentError, FormatError
from deepfuse.volumes import multi_channel_volume
from reference import h36m_calibration_dir

SEQS = ["walking2", "acting1"]


def _generate(out: Path, fmt: str = "mp4", frames: int = 12) -> Path:
    synth.generate(out, subjects=(1,), sequences=SEQS, frames=frames, render_scale=0.1, matte_format=fmt,
                   progress=False, workers=1, frame_mismatch=False, seed=3)  # fmt: skip
    return out


@pytest.fixture(scope="module")
def tc_root(tmp_path_factory) -> Path:
    return _generate(tmp_path_factory.mktemp("edges_tc") / "tc")


@pytest.fixture(scope="module")
def png_root(tmp_path_factory) -> Path:
    return _generate(tmp_path_factory.mktemp("edges_png") / "png", fmt="png", frames=10)


def _copy(src: Path, tmp_path: Path, name: str = "root") -> Path:
    dst = tmp_path / name
    shutil.copytree(src, dst)
    return dst


def _cfg(**kw) -> cv.ConvertConfig:
    return cv.ConvertConfig(**dict(dict(frames_per_shard=4, batch=4), **kw))


def _scale_calibration(path: Path, factor: int) -> None:
    """Rewrite calibration.cal as if calibrated at ``factor`` x the mattes' resolution."""
    lines = path.read_text().splitlines()
    ncam, order = (int(v) for v in lines[0].split()[:2])
    i = 1
    for _ in range(ncam):
        r0, r1, c0, c1 = (float(v) for v in lines[i].split())
        lines[i] = f"0 {int((r1 + 1) * factor) - 1} 0 {int((c1 + 1) * factor) - 1}"
        fx, fy, cx, cy = (float(v) for v in lines[i + 1].split())
        lines[i + 1] = f"{fx * factor} {fy * factor} {(cx + 0.5) * factor - 0.5} {(cy + 0.5) * factor - 0.5}"
        i += 2 + max(order, 1) + 4
    path.write_text("\n".join(lines) + "\n")


def _sums(out: Path) -> dict[str, str]:
    return {k: v["sha256"] for k, v in json.loads((out / MANIFEST_NAME).read_text())["shards"].items()}


# --- mattes at another resolution than the calibration ----------------------------------------
def test_convert_uses_the_scaled_matte_cameras(tc_root, tmp_path):
    root = _copy(tc_root, tmp_path)
    _scale_calibration(root / "calibration.cal", 2)
    assert TotalCapture(root).cameras[0].width == 2 * TotalCapture(tc_root).cameras[0].width
    out = tmp_path / "out"
    rep = cv.convert(root, out, _cfg(), progress=False)
    assert rep["converted_frames"] == rep["frames"] > 0
    data = ShardDataset(out, float_dtype=np.float64)
    seq = TotalCapture(root).open(1, "walking2")
    want = seq.matte_cameras
    i = int(np.flatnonzero(data.column("sequence") == "walking2")[5])
    got = data.cameras_at(i)
    assert [c.image_size for c in got] == [c.image_size for c in want]
    row = data.row(i)
    grid = VoxelGrid(tuple(row["center"]), 0.0, 32, 70.0)
    ref = multi_channel_volume(list(seq.mattes(int(row["frame"]))), want, grid, 0.5)
    assert np.array_equal(data.volume(i, grid), ref)
    assert data[i].cameras[0].image_size == want[0].image_size


def test_convert_one_camera_video_at_another_resolution(png_root, tmp_path):
    from PIL import Image

    root = _copy(png_root, tmp_path)
    folder = root / "mattes" / "S1" / "walking2" / "TC_S1_walking2_cam2"
    for p in folder.iterdir():
        with Image.open(p) as im:
            im.resize((im.width // 2, im.height // 2)).save(p)
    out = tmp_path / "out"
    cv.convert(root, out, _cfg(), progress=False)
    data = ShardDataset(out)
    walk = int(np.flatnonzero(data.column("sequence") == "walking2")[0])
    act = int(np.flatnonzero(data.column("sequence") == "acting1")[0])
    full = TotalCapture(root).cameras[1].image_size
    assert data.cameras_at(walk)[1].image_size == (full[0] // 2, full[1] // 2)
    assert data.cameras_at(act)[1].image_size == full
    assert data[walk].mattes[1].shape == (full[1] // 2, full[0] // 2)


def test_convert_names_sequence_and_file_for_a_non_uniform_matte_size(png_root, tmp_path):
    from PIL import Image

    root = _copy(png_root, tmp_path)
    folder = root / "mattes" / "S1" / "walking2" / "TC_S1_walking2_cam3"
    for p in folder.iterdir():
        with Image.open(p) as im:
            im.resize((im.width, im.height // 2)).save(p)
    with pytest.raises(
        FormatError, match=r"S1 walking2: cam3 mattes .*TC_S1_walking2_cam3|TC_S1_walking2_cam3.*S1 walking2: cam3"
    ):
        cv.convert(root, tmp_path / "out", _cfg(), progress=False, sequences=["walking2"])


# --- a gap in a numbered PNG folder ------------------------------------------------------------
def test_png_folder_gap_is_an_error_naming_folder_and_frame(png_root, tmp_path):
    root = _copy(png_root, tmp_path)
    folder = root / "mattes" / "S1" / "walking2" / "TC_S1_walking2_cam3"
    (folder / "000007.png").unlink()
    with pytest.raises(FormatError, match=r"TC_S1_walking2_cam3.*frame number\(s\) 7 \(000007\.png\)"):
        _ = ImageFolderMattes(folder).num_frames
    with pytest.raises(FormatError, match="000007"):
        cv.convert(root, tmp_path / "out", _cfg(), progress=False, sequences=["walking2"])
    rep = doctor.diagnose(root, sequences=[(1, "walking2")], sample_frames=2)
    msgs = [i.message for i in rep.all_issues() if i.severity == "error"]
    assert any("000007.png" in m and "cam3" in m and "video" not in m for m in msgs), msgs


def test_png_folder_duplicate_frame_number(tmp_path):
    from PIL import Image

    for name in ("0.png", "1.png", "01.png"):
        Image.fromarray(np.zeros((4, 6), np.uint8)).save(tmp_path / name)
    with pytest.raises(FormatError, match="same frame number 1"):
        _ = ImageFolderMattes(tmp_path).num_frames


# --- doctor on a Human3.6M root ----------------------------------------------------------------
def test_doctor_checks_a_h36m_root(tmp_path):
    calib = h36m_calibration_dir()
    if not (calib / "camera-parameters.json").is_file():
        pytest.skip("real H36M cameras not found")
    from deepfuse.synth.h36m import generate_h36m

    root = generate_h36m(tmp_path / "h36", subjects=(1,), actions=("Directions", "Walking"), frames=3,
                         calibration=calib, progress=False)  # fmt: skip
    rep = doctor.diagnose(root, sample_frames=2)
    assert not any(i.code == "calibration" for i in rep.issues), rep.issues
    assert len(rep.sequences) == 4 and all(s.usable for s in rep.sequences), [s.issues for s in rep.sequences]
    assert all(s.num_frames == 3 for s in rep.sequences)
    mat = next((root / "S1" / "MySegmentsMat" / "ground_truth_bs").glob("Walking.*.mat"))
    mat.write_bytes(mat.read_bytes()[:2000])
    rep = doctor.diagnose(root, sequences=[(1, "walking")], sample_frames=2)
    (walk,) = rep.sequences
    assert walk.status == "error" and any(mat.name in i.message for i in walk.issues)


# --- an unreadable manifest --------------------------------------------------------------------
def test_corrupt_manifest_says_how_to_recover_and_overwrite_starts_over(tc_root, tmp_path):
    out = tmp_path / "out"
    cv.convert(tc_root, out, _cfg(), progress=False, sequences=["acting1"])
    want = _sums(out)
    for content in ("", "{not json"):
        (out / MANIFEST_NAME).write_text(content)
        with pytest.raises(cv.ConvertError, match=r"manifest\.json.*overwrite=True.*delete the file"):
            cv.convert(tc_root, out, _cfg(), progress=False, sequences=["acting1"])
        cv.convert(tc_root, out, _cfg(), progress=False, sequences=["acting1"], overwrite=True)
        assert _sums(out) == want
        assert len(ShardDataset(out)) > 0


# --- synth into a folder holding another dataset -----------------------------------------------
def test_synth_refuses_a_folder_with_another_dataset(tmp_path):
    out = tmp_path / "s"
    kw = dict(subjects=(1,), frames=4, render_scale=0.1, progress=False, workers=1, frame_mismatch=False)
    synth.generate(out, sequences=["walking2", "acting1"], **kw)
    synth.generate(out, sequences=["walking2", "acting1"], overwrite=False, **kw)  # the same request: fine
    (out / "notes.txt").write_text("mine")
    with pytest.raises(ArgumentError, match="another generated dataset"):
        synth.generate(out, sequences=["walking2"], matte_format="png", overwrite=False, **kw)
    synth.generate(out, sequences=["walking2"], matte_format="png", overwrite=True, **kw)
    assert sorted(p.name for p in (out / "mattes" / "S1").iterdir()) == ["walking2"]
    assert not list((out / "mattes" / "S1" / "walking2").glob("*.mp4"))
    assert (out / "notes.txt").read_text() == "mine"
    assert TotalCapture(out).sequences() == [(1, "walking2")]


def test_synth_cli_refuses_a_folder_with_another_dataset(tmp_path, capsys):
    from deepfuse.cli import main

    out = str(tmp_path / "s")
    base = [out, "--subjects", "1", "--frames", "4", "--render-scale", "0.1", "--workers", "1", "--no-progress"]
    assert main(["synth", *base, "--sequences", "walking2"]) == 0
    assert main(["synth", *base, "--sequences", "acting1"]) == 1  # a folder it may not write into: 1
    assert "another generated dataset" in capsys.readouterr().err
    # --overwrite deletes what the first run wrote: only acting1 is left
    assert main(["synth", *base, "--sequences", "acting1", "--overwrite"]) == 0
    assert [q for _, q in TotalCapture(out).sequences()] == ["acting1"]


def test_matte_reader_warns_about_a_video_and_a_folder(tmp_path, caplog):
    d = tmp_path / "S1" / "walking2"
    (d / "TC_S1_walking2_cam1").mkdir(parents=True)
    (d / "TC_S1_walking2_cam1.mp4").write_bytes(b"")
    with caplog.at_level(logging.WARNING, logger="deepfuse.data.mattes"):
        assert find_matte_source(d, 1, "walking2", 1).suffix == ".mp4"
    assert "several matte sources" in caplog.text and "TC_S1_walking2_cam1" in caplog.text


# --- synth --dataset h36m options --------------------------------------------------------------
def _synth_args(out: Path, **kw) -> argparse.Namespace:
    from deepfuse._cli_args import configure_synth

    p = argparse.ArgumentParser()
    configure_synth(p)
    argv = [str(out / "h36"), "--dataset", "h36m"] + [x for k, v in kw.items() for x in ([k] if v is True else [k, v])]
    return p.parse_args(argv)


@pytest.mark.parametrize(
    "flag",
    [
        {"--workers": "2"},
        {"--format": "png"},
        {"--crf": "30"},
        {"--no-frame-mismatch": True},
        {"--aux-fields": True},
        {"--aux-fields-layout": "beside"},
    ],
)
def test_synth_h36m_refuses_totalcapture_options(flag, tmp_path, monkeypatch):
    from deepfuse.synth import cli, h36m

    monkeypatch.setattr(h36m, "generate_h36m", lambda out, **kw: pytest.fail("generated despite the option"))
    with pytest.raises(ArgumentError, match=f"{next(iter(flag))}.*do not apply|do not apply.*{next(iter(flag))}"):
        cli.run_cli(_synth_args(tmp_path, **flag))


def test_synth_totalcapture_refuses_calibration_before_writing(tmp_path, monkeypatch, capsys):
    # --calibration names the Human3.6M calibration folder; the TotalCapture generator writes its
    # own calibration.cal, so the option would be ignored: a usage error (exit 2), nothing written
    from deepfuse.cli import main
    from deepfuse.synth import pipeline

    monkeypatch.setattr(pipeline, "generate", lambda *a, **k: pytest.fail("generated despite the option"))
    out = tmp_path / "tc"
    assert main(["synth", str(out), "--calibration", str(tmp_path), "--frames", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "deepfuse synth: error: --calibration needs --dataset h36m "
        "(the TotalCapture generator writes its own calibration.cal)"
    ], err
    assert not out.exists()


def test_synth_h36m_passes_sequences_as_actions(monkeypatch, capsys, tmp_path):
    from deepfuse.synth import cli, h36m

    seen = {}

    def fake(out, **kw):
        seen.update(kw)
        return Path(out)

    monkeypatch.setattr(h36m, "generate_h36m", fake)
    assert (
        cli.run_cli(_synth_args(tmp_path, **{"--sequences": "directions,walking", "--subjects": "1", "--json": True}))
        == 0
    )
    assert seen["actions"] == ["directions", "walking"]
    summary = json.loads(capsys.readouterr().out)
    assert sorted(summary["trials"]) == ["S1 Directions", "S1 Directions 1", "S1 Walking", "S1 Walking 1"]
    with pytest.raises(ArgumentError, match="presets"):
        cli.run_cli(_synth_args(tmp_path, **{"--sequences": "train"}))


# --- a calibration header that under-counts the cameras ----------------------------------------
def test_calibration_header_undercount_is_an_error(tc_root, tmp_path):
    p = tmp_path / "calibration.cal"
    lines = (tc_root / "calibration.cal").read_text().splitlines()
    lines[0] = "7 " + lines[0].split(maxsplit=1)[1]
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=r"calibration\.cal:\d+: the header \(line 1\) says 7 cameras.*8 cameras"):
        read_calibration(p)
    p.write_text("\n".join(lines[:1] + lines[1 : 1 + 7 * 7] + ["# trailing note"]) + "\n")
    assert len(read_calibration(p)) == 7  # a trailing line that is no camera block: still a warning


# --- reruns after the source changed length ----------------------------------------------------
def _cut_gt(root: Path, frames: int) -> None:
    for name in ("gt_skel_gbl_pos.txt", "gt_skel_gbl_ori.txt"):
        p = root / "vicon" / "S1" / "walking2" / name
        lines = p.read_text().splitlines()
        p.write_text("\n".join(lines[: 1 + frames]) + "\n")


@pytest.mark.parametrize("direction", ["shorter", "longer"])
def test_rerun_after_the_source_changed_length_equals_a_fresh_conversion(tc_root, tmp_path, direction):
    root = _copy(tc_root, tmp_path)
    keep = root / "vicon_full"
    shutil.copytree(root / "vicon", keep)
    out = tmp_path / "out"
    if direction == "longer":
        _cut_gt(root, 5)
    cv.convert(root, out, _cfg(), progress=False, sequences=["walking2"])
    if direction == "shorter":
        _cut_gt(root, 5)
    else:
        shutil.rmtree(root / "vicon")
        shutil.copytree(keep, root / "vicon")
    cv.convert(root, out, _cfg(), progress=False, sequences=["walking2"])
    fresh = tmp_path / "fresh"
    cv.convert(root, fresh, _cfg(), progress=False, sequences=["walking2"])
    assert _sums(out) == _sums(fresh)
    assert sorted(p.name for p in out.glob("*.h5")) == sorted(p.name for p in fresh.glob("*.h5"))
    data = ShardDataset(out)
    assert len(data) == len(ShardDataset(fresh))
    from deepfuse.data.shards import read_shard_attrs

    assert {read_shard_attrs(s.path)["num_parts"] for s in data.shards} == {len(data.shards)}


# --- other cases --------------------------------------------------------------------------------
def test_doctor_selection_matching_nothing_lists_what_exists(tc_root):
    rep = doctor.diagnose(tc_root, sequences=[])
    (issue,) = [i for i in rep.issues if i.code == "no_sequences"]
    assert "matches no sequence" in issue.message and "S1 walking2" in issue.message


def test_h36m_without_calibration_uses_the_bundled_one(tmp_path):
    from deepfuse.data.h36m import BUNDLED_CALIBRATION, H36M, load_cameras

    (tmp_path / "S1" / "MyPoseFeatures" / "D3_Positions").mkdir(parents=True)
    ds = H36M(tmp_path)
    want = load_cameras(BUNDLED_CALIBRATION)
    got = ds.calibration[1]
    assert list(got) == list(want[1]) and all(np.array_equal(got[c].K, want[1][c].K) for c in got)


def test_imu_frame_missing_a_sensor_line_names_frame_and_sensor(tc_root, tmp_path):
    from deepfuse.data.totalcapture import read_sensors

    src = tc_root / "imu" / "s1" / "s1_walking2_Xsens.sensors"
    lines = src.read_text().splitlines()
    start = 1 + 4 * 14  # frame 5's number line
    assert lines[start].strip() == "5"
    gone = lines[start + 3].split()[0]
    del lines[start + 3]
    p = tmp_path / src.name
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(FormatError, match=rf"frame 5: 12 of 13 sensor lines .*missing: {gone}"):
        read_sensors(p)


def test_convert_report_target_is_checked_before_converting(tc_root, tmp_path, capsys):
    from deepfuse.cli import main

    out = tmp_path / "out"
    report = tmp_path / "no_such_dir" / "report.json"
    assert main(["convert", str(tc_root), str(out), "--no-progress", "--report", str(report)]) != 0
    err = capsys.readouterr().err
    assert f"--report: {report}: the folder {report.parent} does not exist" in err
    assert not out.exists() or not list(out.glob("*.h5"))


def test_evaluation_uses_the_scaled_matte_cameras(tc_root, tmp_path):
    """Evaluating a root calibrated at twice the mattes' resolution, or its shards, gives the
    predictions of the unscaled root: the mattes are voxelised through the cameras they were
    stored for, not those of the calibration or of the subject."""
    from deepfuse.evaluation import evaluate_weights
    from test_predict import tiny_weights

    root = _copy(tc_root, tmp_path)
    _scale_calibration(root / "calibration.cal", 2)
    w = tiny_weights(tmp_path / "w.safetensors")
    kw = dict(split="all", center="hull,gt", max_frames=3, plots=False, baseline=False, device="cpu")
    ref = evaluate_weights(w, tc_root, out_dir=tmp_path / "ref", **kw)
    got = evaluate_weights(w, root, out_dir=tmp_path / "got", **kw)
    cv.convert(root, tmp_path / "shards", _cfg(), progress=False)
    shards = evaluate_weights(w, tmp_path / "shards", out_dir=tmp_path / "sh", **kw)
    a, b, c = (np.load(r.files["predictions"]) for r in (ref, got, shards))
    assert a["pred_stage2"].shape[0] == b["pred_stage2"].shape[0] == c["pred_stage2"].shape[0] > 0
    np.testing.assert_allclose(b["pred_stage2"], a["pred_stage2"], atol=1e-4)
    order = np.lexsort((c["frame"], c["sequence"], c["grid_centre"]))
    ref_order = np.lexsort((a["frame"], a["sequence"], a["grid_centre"]))
    np.testing.assert_allclose(c["pred_stage2"][order], a["pred_stage2"][ref_order], atol=1e-3)


@pytest.mark.parametrize("overwrite", [None, False, True])
def test_synth_never_touches_a_folder_it_did_not_write(tc_root, tmp_path, overwrite):
    """A TotalCapture-layout folder without synth's record (a real dataset, say) is refused
    whatever ``overwrite`` says, and nothing in it changes (--overwrite used to delete
    calibration.cal, imu/, vicon/, mattes/ and any LICENSE of such a folder)."""
    root = _copy(tc_root, tmp_path)
    shutil.rmtree(root / "_synth_truth")
    (root / "LICENSE").write_text("the user's own\n")
    before = sorted(str(p.relative_to(root)) for p in root.rglob("*"))
    with pytest.raises(ArgumentError, match="no record of deepfuse synth.*nothing was written or deleted"):
        synth.generate(root, subjects=(1,), sequences=["walking2"], frames=4, render_scale=0.1, progress=False,
                       workers=1, overwrite=overwrite)  # fmt: skip
    assert sorted(str(p.relative_to(root)) for p in root.rglob("*")) == before
    assert (root / "LICENSE").read_text() == "the user's own\n"


@pytest.mark.parametrize("center_mode", ["hull", "gt"])
def test_training_from_a_root_uses_the_scaled_matte_cameras(tc_root, tmp_path, center_mode):
    """TotalCaptureTorchDataset (training straight from a root) voxelises and hull-centres through
    the cameras of the stored mattes: a root calibrated at twice the mattes' size gives the items
    of the unscaled root (it voxelised the wrong pixels through the calibration's cameras)."""
    from deepfuse.data.torch_data import TotalCaptureTorchDataset

    root = _copy(tc_root, tmp_path)
    _scale_calibration(root / "calibration.cal", 2)
    kw = dict(sequences=[(1, "walking2")], resolution=16, voxel_size=140.0, train=False, center_mode=center_mode,
              max_frames_per_sequence=3)  # fmt: skip
    ref, got = TotalCaptureTorchDataset(tc_root, **kw), TotalCaptureTorchDataset(root, **kw)
    assert got.sample(0).cameras[0].image_size == ref.sample(0).cameras[0].image_size
    for i in range(len(ref)):
        a, b = ref[i], got[i]
        np.testing.assert_allclose(b["center"], a["center"], atol=1e-6)
        assert np.array_equal(np.asarray(b["mcv"]), np.asarray(a["mcv"])) and np.asarray(a["mcv"]).any()


# --- frame numbering of a matte image folder ------------------------------------------------------


def test_numbering_check_names_the_missing_image(tmp_path: Path):
    with pytest.raises(FormatError, match=r"lacks 2 numbered frame image\(s\).*frame number\(s\) 2, 4"):
        _check_numbering(["img_001.png", "img_003.png", "img_005.png"], tmp_path)
    with pytest.raises(FormatError, match="the same frame number 1"):
        _check_numbering(["img_1.png", "img_01.png"], tmp_path)
    # not one numbering pattern (a name without a number, two prefixes): not checked
    assert _check_numbering(["img_001.png", "cover.png", "img_009.png"], tmp_path) is None
    assert _check_numbering(["a_001.png", "b_009.png"], tmp_path) is None
    assert _check_numbering(["img_007.png"], tmp_path) is None


@pytest.mark.parametrize("fmt", ["rgb24", "bgr24"])
def test_colour_matte_frames_become_luma_with_the_bt601_weights(fmt):
    """A colour matte video frame is read as its BT.601 luma, 0.299 R + 0.587 G + 0.114 B
    (rounded): pure red 76, green 150, blue 29, whatever the channel order of the format."""
    import av

    from deepfuse.data.mattes import frame_to_gray

    rgb = np.zeros((2, 3, 3), np.uint8)
    rgb[0, 0] = (255, 0, 0)
    rgb[0, 1] = (0, 255, 0)
    rgb[0, 2] = (0, 0, 255)
    rgb[1] = (255, 255, 255)
    arr = rgb if fmt == "rgb24" else rgb[..., ::-1].copy()
    gray = frame_to_gray(av.VideoFrame.from_ndarray(arr, format=fmt))
    assert gray.tolist() == [[76, 150, 29], [255, 255, 255]]


def test_float_masks_in_0_1_scale_to_255():
    """Float masks up to 1.0 (1.0 included) are on the [0, 1] scale and scaled by 255; a float
    mask with larger values is taken on the 0..255 scale as it is."""
    from deepfuse.data.mattes import _to_matte_uint8

    where = Path("m.png")
    assert _to_matte_uint8(np.array([[0.0, 0.5, 1.0]]), False, where, 0).tolist() == [[0, 128, 255]]
    assert _to_matte_uint8(np.array([[0.0, 2.0, 255.0]]), False, where, 0).tolist() == [[0, 2, 255]]
