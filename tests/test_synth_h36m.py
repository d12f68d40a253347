"""Synthetic Human3.6M archive (deepfuse.synth.h36m) against the Human3.6M reader, independent
writers (h5py, cdflib) and an independent projection (tests/reference.py)."""

from __future__ import annotations

import filecmp
import json
import os
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from deepfuse.data.h36m import H36M, MatMattes, load_poses
from deepfuse.errors import ArgumentError, FormatError
from deepfuse.skeleton import H36M_17, H36M_ACTIONS, TC_INDEX, action_of, h36m_from_studio
from deepfuse.synth import h36m as sh
from reference import h36m_calibration_dir, running_in_ci
from reference import project as ref_project

SHARED = h36m_calibration_dir()
_HAVE_CAMERAS = (SHARED / "camera-parameters.json").is_file() and (SHARED / "cameras.h5").is_file()
if not _HAVE_CAMERAS and running_in_ci():  # in CI the files must be there: fail, never skip
    raise FileNotFoundError(f"real Human3.6M cameras not found in {SHARED} (set DEEPFUSE_H36M_CALIBRATION)")
pytestmark = pytest.mark.skipif(not _HAVE_CAMERAS, reason="real H36M cameras not found")

CAMS = ("54138969", "55011271", "58860488", "60457274")
SIZES_HW = {"54138969": (1002, 1000), "55011271": (1000, 1000), "58860488": (1000, 1000), "60457274": (1002, 1000)}
SUBJECTS = (1, 9, 11)
ACTIONS = ("Directions", "Greeting", "SittingDown", "TakingPhoto", "WalkingDog")
FRAMES = 3
# The file names Human3.6M uses for these actions (metadata.xml <mapping>), written out by hand.
EXPECTED = {
    1: {"Directions 1", "Directions", "Greeting 1", "Greeting", "SittingDown 2", "SittingDown",
        "TakingPhoto 1", "TakingPhoto", "WalkingDog 1", "WalkingDog"},
    9: {"Directions 1", "Directions", "Greeting 1", "Greeting", "SittingDown", "SittingDown 1",
        "Photo 1", "Photo", "WalkDog 1", "WalkDog"},
    11: {"Directions 1", "Directions", "Greeting 2", "Greeting", "SittingDown", "SittingDown 1",
         "Photo 1", "Photo", "WalkDog 1", "WalkDog"},
}  # fmt: skip
DAMAGED = {(9, "Greeting"), (9, "SittingDown 1")}  # among the trials above


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("h36m_synth")
    return sh.generate_h36m(
        root, subjects=SUBJECTS, actions=ACTIONS, frames=FRAMES, seed=3, calibration=SHARED, progress=False
    )


@pytest.fixture(scope="module")
def truth(archive) -> dict:
    return json.loads((archive / sh.TRUTH_FILE).read_text())


# --- layout ------------------------------------------------------------------------------------------
def test_layout_file_names_and_calibration(archive):
    for s in SUBJECTS:
        poses = {p.stem for p in (archive / f"S{s}" / "MyPoseFeatures" / "D3_Positions").iterdir()}
        assert poses == EXPECTED[s]
        mats = sorted(p.name for p in (archive / f"S{s}" / "MySegmentsMat" / "ground_truth_bs").iterdir())
        want = sorted(f"{n}.{c}.mat" for n in EXPECTED[s] for c in CAMS if (s, n, c) != (11, "Directions", CAMS[0]))
        assert mats == want
    assert not (archive / "S11" / "MySegmentsMat" / "ground_truth_bs" / "Directions.54138969.mat").exists()
    for name in ("camera-parameters.json", "cameras.h5"):
        assert filecmp.cmp(archive / name, SHARED / name, shallow=False)


def test_sequence_table_has_both_subactions_of_every_action():
    for s, pairs in sh.SEQUENCE_NAMES.items():
        names = [n for pair in pairs for n in pair]
        assert len(names) == 30 and len(set(names)) == 30, s
        for action, pair in zip(H36M_ACTIONS, pairs):
            assert [action_of(n, "h36m") for n in pair] == [action, action], (s, pair)
    # a few quirks spelled out
    assert sh.SEQUENCE_NAMES[5][1] == ("Discussion 2", "Discussion 3")
    assert sh.SEQUENCE_NAMES[11][4] == ("Phoning 3", "Phoning 2")
    assert sh.SEQUENCE_NAMES[1][10][0] == "TakingPhoto 1" and sh.SEQUENCE_NAMES[6][10] == ("Photo", "Photo 1")


# --- the reader ----------------------------------------------------------------------------------------
def test_archive_passes_the_reader(archive, truth):
    ds = H36M(archive)  # calibration found in the root
    assert ds.subjects == SUBJECTS
    assert {(q.subject, q.name) for q in ds.sequences} == {(s, n) for s in SUBJECTS for n in EXPECTED[s]}
    assert {(q.subject, q.name) for q in ds.sequences if q.damaged} == DAMAGED
    short = {(r["subject"], r["name"]): r["pose_frames"] for r in truth["sequences"]}
    for q in ds.sequences:
        want = FRAMES - 1 if (q.subject, q.name) == (9, "Greeting") else FRAMES  # S9 Greeting: short pose file
        assert ds.num_frames(q.subject, q.name) == want == short[(q.subject, q.name)]
    assert any("S11/Directions" in i and "54138969" in i for i in ds.issues)
    assert any("S9/Greeting" in i and "frame counts differ" in i for i in ds.issues)
    # protocol 2 test split: S9 and S11, damaged S9 trials kept by default (the paper's table has them)
    test = ds.frames(2, "test", stride=1, exclude_damaged=True)
    assert {(s, n) for s, n, _ in test} == {(s, n) for s in (9, 11) for n in EXPECTED[s]} - DAMAGED
    assert len(ds.frames(2, "test", stride=1)) == len(test) + (FRAMES - 1) + FRAMES


def test_samples_have_the_documented_shapes(archive):
    ds = H36M(archive)
    smp = ds.record(1, "TakingPhoto 1", FRAMES - 1)
    assert smp.subject == 1 and smp.action == "TakingPhoto" and smp.dataset == "h36m"
    assert smp.joints.shape == (17, 3) and smp.joints_raw.shape == (32, 3)
    np.testing.assert_array_equal(smp.joints, smp.joints_raw[list(H36M_17)])
    assert [c.name for c in smp.cameras] == list(CAMS) and smp.camera_mask is None
    for cam, m in zip(CAMS, smp.mattes):
        assert m.shape == SIZES_HW[cam] and m.dtype == np.uint8
        assert set(np.unique(m)) == {0, 255}
        assert 2000 < int((m > 0).sum()) < 200000  # a person, not an empty or full frame
    # S11 Directions: four channels, camera 54138969 masked with a blank matte
    s11 = ds.record(11, "Directions", 0)
    np.testing.assert_array_equal(s11.camera_mask, [False, True, True, True])
    assert not s11.mattes[0].any() and s11.mattes[1].any()
    assert [c.name for c in H36M(archive, missing_camera="skip_camera").record(11, "Directions", 0).cameras] == list(
        CAMS[1:]
    )
    # the body stands on the floor of Human3.6M's z-up millimetre world, in the cameras' view
    j = ds.poses(9, "Photo")
    assert j.shape == (FRAMES, 32, 3)
    assert 600 < float(j[:, 0, 2].mean()) < 1200 and float(j[..., 2].min()) > -50
    assert not smp.partial


def test_mat_files_are_matlab_v73(archive):
    path = archive / "S1" / "MySegmentsMat" / "ground_truth_bs" / "Greeting 1.54138969.mat"
    head = path.read_bytes()[:512]
    assert head.startswith(b"MATLAB 7.3 MAT-file") and head[124:128] == b"\x00\x02IM"
    reader = MatMattes(path)
    with h5py.File(path, "r") as f:
        assert f.userblock_size == 512
        cell = f["Masks"]
        assert cell.shape == (FRAMES, 1) and h5py.check_dtype(ref=cell.dtype) is h5py.Reference
        assert cell.attrs["MATLAB_class"] == b"cell"
        for i in range(FRAMES):
            raw = f[cell[i, 0]]
            assert raw.shape == (1000, 1002) and raw.dtype == np.uint8  # (W, H): stored transposed
            assert raw.attrs["MATLAB_class"] == b"logical"
            arr = raw[()]
            assert set(np.unique(arr)) <= {0, 1}
            np.testing.assert_array_equal(reader[i], arr.T * 255)
    reader.close()


# --- independent writers -------------------------------------------------------------------------------
def _h5py_mat(path: Path, masks: list[np.ndarray]) -> None:
    """A MATLAB v7.3 cell of logical masks written with h5py directly."""
    with h5py.File(path, "w", userblock_size=512) as f:
        g = f.create_group("#refs#")
        cell = f.create_dataset("Masks", shape=(len(masks), 1), dtype=h5py.ref_dtype)
        for i, m in enumerate(masks):
            ds = g.create_dataset(f"m{i}", data=np.ascontiguousarray((m > 0).astype(np.uint8).T))
            ds.attrs["MATLAB_class"] = np.bytes_(b"logical")
            cell[i, 0] = ds.ref
        cell.attrs["MATLAB_class"] = np.bytes_(b"cell")
    with open(path, "r+b") as fh:
        fh.write(b"MATLAB 7.3 MAT-file, Platform: GLNXA64, HDF5 schema 1.00 .".ljust(116) + bytes(8) + b"\x00\x02IM")


def _cdflib_pose(path: Path, joints: np.ndarray, data_type: int) -> None:
    from cdflib.cdfwrite import CDF

    n = joints.shape[0]
    w = CDF(path)
    w.write_var(
        {"Variable": "Pose", "Var_Type": "zVariable", "Data_Type": data_type, "Num_Elements": 1, "Rec_Vary": True,
         "Dim_Sizes": [n, 96]},
        var_data=joints.reshape(1, n, 96),
    )  # fmt: skip
    w.close()


def _mini_root(tmp: Path, name: str) -> tuple[Path, Path, Path]:
    root = tmp / name
    pose_dir = root / "S1" / "MyPoseFeatures" / "D3_Positions"
    mask_dir = root / "S1" / "MySegmentsMat" / "ground_truth_bs"
    pose_dir.mkdir(parents=True)
    mask_dir.mkdir(parents=True)
    shutil.copyfile(SHARED / "camera-parameters.json", root / "camera-parameters.json")
    return root, pose_dir, mask_dir


def test_independent_writers_read_back_identically(tmp_path):
    from cdflib.cdfwrite import CDF

    rng = np.random.default_rng(7)
    n = 2
    joints = np.round(rng.normal(0, 500, (n, 32, 3)), 3)
    masks = {c: [rng.random(SIZES_HW[c]) < 0.3 for _ in range(n)] for c in CAMS}
    # the same content through the library's writers and through h5py / cdflib directly
    ours, p_ours, m_ours = _mini_root(tmp_path, "ours")
    theirs, p_theirs, m_theirs = _mini_root(tmp_path, "theirs")
    sh.write_pose_cdf(p_ours / "Posing 1.cdf", joints)
    _cdflib_pose(p_theirs / "Posing 1.cdf", joints, CDF.CDF_DOUBLE)
    for c in CAMS:
        assert sh.write_mat_masks(m_ours / f"Posing 1.{c}.mat", masks[c]) == n
        _h5py_mat(m_theirs / f"Posing 1.{c}.mat", masks[c])
    a, b = H36M(ours), H36M(theirs)
    for f in range(n):
        ra, rb = a.record(1, "Posing 1", f), b.record(1, "Posing 1", f)
        np.testing.assert_array_equal(ra.joints_raw, joints[f])
        np.testing.assert_array_equal(ra.joints_raw, rb.joints_raw)
        for c, ma, mb in zip(CAMS, ra.mattes, rb.mattes):
            np.testing.assert_array_equal(ma, masks[c][f].astype(np.uint8) * 255)
            np.testing.assert_array_equal(ma, mb)
    # float32 poses (cdflib CDF_FLOAT) read back as the same numbers
    _cdflib_pose(tmp_path / "f32.cdf", joints, CDF.CDF_FLOAT)
    np.testing.assert_array_equal(load_poses(tmp_path / "f32.cdf"), joints.astype(np.float32).astype(np.float64))


@settings(max_examples=25, deadline=None)
@given(
    masks=hnp.arrays(np.bool_, st.tuples(st.integers(1, 4), st.integers(1, 9), st.integers(1, 9))),
    level=st.integers(0, 9),
)
def test_mat_writer_round_trips_through_h5py(tmp_path_factory, masks, level):
    path = tmp_path_factory.mktemp("mat") / "x.mat"
    assert sh.write_mat_masks(path, masks, compression=level) == masks.shape[0]
    with h5py.File(path, "r") as f:  # read back the MATLAB way: dereference, transpose
        cell = f["Masks"]
        assert cell.shape == (masks.shape[0], 1)
        got = np.stack([f[cell[i, 0]][()].T for i in range(masks.shape[0])])
    np.testing.assert_array_equal(got, masks.astype(np.uint8))
    with MatMattes(path) as src:
        np.testing.assert_array_equal(np.stack(list(src)), masks.astype(np.uint8) * 255)


# --- geometry: poses inside the masks ----------------------------------------------------------------
def _inside_fraction(ds: H36M, subject: int, name: str, frames) -> tuple[int, int]:
    """(joints inside a mask, joints inside an image) over the present cameras, projecting with the
    independent reference implementation of the Human3.6M lens model."""
    inside = total = 0
    for f in frames:
        smp = ds.record(subject, name, f)
        present = smp.camera_mask if smp.camera_mask is not None else [True] * len(smp.cameras)
        for cam, m, on in zip(smp.cameras, smp.mattes, present):
            if not on:
                continue
            u, v = ref_project(cam.K, cam.R, cam.t, cam.dist, cam.dist_model, smp.joints_raw)
            col, row = np.floor(u + 0.5).astype(int), np.floor(v + 0.5).astype(int)
            vis = (col >= 0) & (col < m.shape[1]) & (row >= 0) & (row < m.shape[0])
            total += int(vis.sum())
            inside += int((m[row[vis], col[vis]] >= 128).sum())
    return inside, total


def test_projected_poses_land_inside_the_masks(archive, truth):
    ds = H36M(archive, exclude_damaged=False)
    inside = total = 0
    for q in ds.sequences:
        if q.damaged:
            continue
        i, t = _inside_fraction(ds, q.subject, q.name, range(ds.num_frames(q.subject, q.name)))
        assert i >= 0.9 * t, q.label
        inside, total = inside + i, total + t
    assert total > 0.95 * 32 * FRAMES * (4 * 27 + 3)  # nearly every joint is in every image
    assert inside >= 0.95 * total
    # the damaged S9 trials: ground truth shifted away from the body from the recorded frame on
    for s, name in DAMAGED:
        rec = next(r for r in truth["sequences"] if (r["subject"], r["name"]) == (s, name))
        assert "shifted_gt" in rec["defects"]
        n = ds.num_frames(s, name)
        good = _inside_fraction(ds, s, name, range(rec["shifted_from_frame"]))
        bad = _inside_fraction(ds, s, name, range(rec["shifted_from_frame"], n))
        assert good[0] >= 0.9 * good[1] and bad[0] < 0.8 * bad[1], (name, good, bad)


def test_lens_map_matches_the_reference_projection():
    from deepfuse.data.h36m import load_cameras

    cam = load_cameras(SHARED / "camera-parameters.json", [5])[5]["55011271"]
    scale = 0.5
    lens = sh.LensMap(cam, scale)
    h, w = SIZES_HW["55011271"]
    assert lens.index.shape == (h, w)
    rng = np.random.default_rng(0)
    rows, cols = rng.integers(0, h, 500), rng.integers(0, w, 500)
    flat = lens.index[rows, cols]
    cu, cv = flat % lens.canvas_size[0], flat // lens.canvas_size[0]
    Kc = lens.canvas.K
    # canvas pixel centre -> undistorted normalized coordinates -> distorted full-resolution pixel
    x = (cu - Kc[0, 2]) / Kc[0, 0]
    y = (cv - Kc[1, 2]) / Kc[1, 1]
    u, v = ref_project(cam.K, np.eye(3), np.zeros(3), cam.dist, "h36m", np.stack([x, y, np.ones_like(x)], -1))
    err = np.hypot(u - cols, v - rows)
    assert err.max() <= 0.5 / scale * np.sqrt(2) + 0.05
    # ignoring the distortion would be off by several pixels near the corners
    assert np.hypot(x * cam.K[0, 0] + cam.K[0, 2] - cols, y * cam.K[1, 1] + cam.K[1, 2] - rows).max() > 5


# --- determinism, arguments --------------------------------------------------------------------------
def test_same_seed_same_bytes_other_seed_other_bytes(archive, tmp_path):
    again = sh.generate_h36m(
        tmp_path / "again", subjects=(9,), actions=("Greeting",), frames=FRAMES, seed=3, calibration=SHARED,
        progress=False,
    )  # fmt: skip
    other = sh.generate_h36m(
        tmp_path / "other", subjects=(9,), actions=("Greeting",), frames=FRAMES, seed=4, calibration=SHARED,
        progress=False,
    )  # fmt: skip
    files = sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file() and "_synth_truth" not in p.parts)
    assert len(files) == 2 + 2 * 4 + 4  # 2 poses, 8 mask files, calibration and licence files
    for rel in files:  # the same trials inside the bigger archive are the same bytes
        assert (again / rel).read_bytes() == (archive / rel).read_bytes(), rel
    for rel in files:
        if rel.suffix in (".cdf", ".mat"):
            assert (other / rel).read_bytes() != (again / rel).read_bytes(), rel


def test_bad_arguments(tmp_path):
    kw = {"calibration": SHARED, "progress": False}
    with pytest.raises(ArgumentError, match="subjects"):
        sh.generate_h36m(tmp_path, subjects=(2,), **kw)
    with pytest.raises(ArgumentError, match="frames"):
        sh.generate_h36m(tmp_path, subjects=(1,), frames=1, **kw)
    with pytest.raises(ArgumentError, match="Dancing"):
        sh.generate_h36m(tmp_path, subjects=(1,), actions=("Dancing",), **kw)
    with pytest.raises(ArgumentError, match="render_scale"):
        sh.generate_h36m(tmp_path, subjects=(1,), render_scale=0, **kw)
    with pytest.raises(FormatError, match="camera-parameters.json"):
        sh.generate_h36m(tmp_path, subjects=(1,), calibration=tmp_path, progress=False)
    with pytest.raises(ArgumentError, match="masks"):
        sh.write_mat_masks(tmp_path / "x.mat", [np.zeros((4, 4)), np.zeros((4, 5))])
    with pytest.raises(ArgumentError, match="joints"):
        sh.write_pose_cdf(tmp_path / "x.cdf", np.zeros((3, 17, 3)))
    assert [n for _, _, n in sh.sequence_names(9, ["Photo", "walkdog"])] == ["Photo 1", "Photo", "WalkDog 1", "WalkDog"]


def test_h36m_from_studio_is_a_rigid_point_per_joint():
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation

    pos = rng.normal(0, 300, (2, 21, 3))
    rot = Rotation.random(42, random_state=2).as_matrix().reshape(2, 21, 3, 3)
    out = h36m_from_studio(pos, rot, scale=1.1)
    assert out.shape == (2, 32, 3)
    # by hand: left hand tip 23 = LeftHand + R_LeftHand @ (1.1 * (-85, 0, 0)); Hips 0 = Hips; thorax 13 = Neck
    lh = TC_INDEX["LeftHand"]
    np.testing.assert_allclose(out[:, 23], pos[:, lh] + 1.1 * -85.0 * rot[:, lh, :, 0])
    np.testing.assert_allclose(out[:, 0], pos[:, 0])
    np.testing.assert_allclose(out[:, 13], pos[:, TC_INDEX["Neck"]])


@pytest.mark.skipif(not os.environ.get("DEEPFUSE_H36M_FULL"), reason="full archive: set DEEPFUSE_H36M_FULL=1")
def test_full_default_archive(tmp_path):
    root = sh.generate_h36m(tmp_path / "full", calibration=SHARED, progress=False)
    ds = H36M(root, exclude_damaged=False)
    assert len(ds.sequences) == 7 * 30
    assert len(ds.frames(1, "train", stride=1)) + len(ds.frames(1, "test", stride=1)) == 7 * 30 * 8 - 1


ALL_SUBJECTS = (1, 5, 6, 7, 8, 9, 11)


def test_whole_default_archive_at_two_frames(tmp_path):
    """What test_full_default_archive checks, at the smallest size (2 frames a trial): the
    default arguments write every subject and both sub-actions of all 15 actions, with the
    known defects, and the reader takes the whole archive (about half a minute on 2 cores)."""
    frames = 2
    root = sh.generate_h36m(tmp_path / "all", frames=frames, calibration=SHARED, progress=False)
    ds = H36M(root, exclude_damaged=False)
    assert ds.subjects == ALL_SUBJECTS
    assert len(ds.sequences) == 7 * 30
    want = {(s, n) for s in ALL_SUBJECTS for pair in sh.SEQUENCE_NAMES[s] for n in pair}
    assert {(q.subject, q.name) for q in ds.sequences} == want
    for s in ALL_SUBJECTS:
        acts = [action_of(q.name, "h36m") for q in ds.sequences if q.subject == s]
        assert sorted(acts) == sorted(H36M_ACTIONS * 2), s
        names = {n for t, n in want if t == s}
        poses = {p.name for p in (root / f"S{s}" / "MyPoseFeatures" / "D3_Positions").iterdir()}
        assert poses == {f"{n}.cdf" for n in names}, s
        mats = {p.name for p in (root / f"S{s}" / "MySegmentsMat" / "ground_truth_bs").iterdir()}
        assert mats == {f"{n}.{c}.mat" for n in names for c in CAMS if (s, n, c) != (11, "Directions", CAMS[0])}, s
    top = sorted(p.name for p in root.iterdir() if p.is_file())
    assert top == ["LICENSE-camera-parameters.txt", "LICENSE-cameras-h5.txt", "camera-parameters.json", "cameras.h5"]
    assert {(q.subject, q.name) for q in ds.sequences if q.damaged} == {(9, "Greeting"), (9, "SittingDown 1"),
                                                                         (9, "Waiting 1")}  # fmt: skip
    for q in ds.sequences:  # S9 Greeting: the pose file is one frame short
        assert ds.num_frames(q.subject, q.name) == (frames - 1 if (q.subject, q.name) == (9, "Greeting") else frames)
    # the generator wrote the defects the module docstring lists, and nothing else
    truth = json.loads((root / sh.TRUTH_FILE).read_text())
    defects = {(r["subject"], r["name"]): tuple(r["defects"]) for r in truth["sequences"] if r["defects"]}
    assert defects == {(9, "Greeting"): ("shifted_gt", "short_poses"), (9, "SittingDown 1"): ("shifted_gt",),
                       (9, "Waiting 1"): ("shifted_gt",), (11, "Directions"): ("no_camera:54138969",)}  # fmt: skip
    for r in truth["sequences"]:
        shifted = "shifted_gt" in r["defects"]
        assert r["shift_mm"] == (list(sh.DAMAGE_SHIFT_MM) if shifted else None), (r["subject"], r["name"])
        assert r["mask_frames"] == frames and r["pose_frames"] == (1 if "short_poses" in r["defects"] else frames)
    # the splits over the whole archive: protocol 1 trains on S1, S5-S9 and tests on S11,
    # protocol 2 trains on S1, S5-S8 and tests on S9 and S11 (S9 Greeting short by one)
    counts = [len(ds.frames(p, part, stride=1)) for p in (1, 2) for part in ("train", "test")]
    assert counts == [6 * 30 * frames - 1, 30 * frames, 5 * 30 * frames, 2 * 30 * frames - 1]
    assert counts[0] + counts[1] == 7 * 30 * frames - 1


def test_cli_writes_an_archive_the_reader_accepts(tmp_path):
    from deepfuse.cli import main

    out = tmp_path / "h36m"
    argv = ["synth", str(out), "--dataset", "h36m", "--subjects", "11", "--frames", "2", "--no-progress"]
    argv += ["--calibration", str(h36m_calibration_dir())]
    assert main(argv) == 0
    ds = H36M(out)
    seqs = [q for q in ds.sequences if q.subject == 11]
    assert len(seqs) == 30  # 15 actions x 2 sub-actions
    assert {q.action for q in seqs} == set(H36M_ACTIONS)
    assert all(ds.num_frames(q.subject, q.name) == 2 for q in seqs)
