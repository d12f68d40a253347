"""Human3.6M reader: real cameras, fixtures written in the exact on-disk formats.

Fixtures: MATLAB v7.3 ``.mat`` (HDF5 with a 512-byte userblock holding a MATLAB header, ``Masks``
a cell array of object references to transposed logical arrays) written with h5py; ``.cdf``
written with cdflib's writer; gray ``.mp4`` written with PyAV. Cameras are the real ones, the
copy bundled in the package (checked here against the project's shared originals).
"""

from __future__ import annotations

import json
import pickle
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest

from deepfuse import Camera
from deepfuse.data import h36m
from deepfuse.data.h36m import (
    CAMERA_IDS,
    H36M,
    MatMattes,
    UnreliableCalibrationWarning,
    VideoMattes,
    load_cameras,
    load_poses,
    open_mattes,
    select_joints,
)
from deepfuse.errors import FormatError
from deepfuse.sample import Sample, subject_id
from deepfuse.skeleton import H36M_14, H36M_17, h36m_joints14
from reference import h36m_calibration_dir, running_in_ci

SHARED = h36m_calibration_dir()  # the bundled copy, or $DEEPFUSE_H36M_CALIBRATION
JSON = SHARED / "camera-parameters.json"
H5 = SHARED / "cameras.h5"
PUBLIC = (1, 5, 6, 7, 8, 9, 11)  # S1, S5-S9, S11: subjects are ints

_HAVE_CAMERAS = JSON.is_file() and H5.is_file()
if not _HAVE_CAMERAS and running_in_ci():  # in CI the files must be there: fail, never skip
    raise FileNotFoundError(f"real Human3.6M cameras not found in {SHARED} (set DEEPFUSE_H36M_CALIBRATION)")
pytestmark = pytest.mark.skipif(not _HAVE_CAMERAS, reason="real H36M cameras not found")


def test_the_bundled_calibration_is_the_shared_original():
    """The package's copy of the real calibration (what H36M and synth use by default) is byte
    for byte the project's shared original, with both MIT licences; the reader takes it when no
    calibration is given or found in the root."""
    from deepfuse.data.h36m import BUNDLED_CALIBRATION, BUNDLED_CALIBRATION_DIR
    from reference import BUNDLED_H36M_CALIBRATION, SHARED_H36M_CALIBRATION

    assert BUNDLED_CALIBRATION_DIR == BUNDLED_H36M_CALIBRATION
    names = ("camera-parameters.json", "cameras.h5", "LICENSE-camera-parameters.txt", "LICENSE-cameras-h5.txt")
    for name in names:
        assert (BUNDLED_CALIBRATION_DIR / name).is_file(), name
    if SHARED_H36M_CALIBRATION.is_dir():
        for name in names:
            assert (BUNDLED_CALIBRATION_DIR / name).read_bytes() == (SHARED_H36M_CALIBRATION / name).read_bytes(), name
    elif running_in_ci():
        raise FileNotFoundError(f"CI is set but the shared originals are not at {SHARED_H36M_CALIBRATION}")
    a = load_cameras(BUNDLED_CALIBRATION)
    b = load_cameras(BUNDLED_CALIBRATION_DIR / "cameras.h5")
    for s in PUBLIC:
        for cam in a[s]:
            np.testing.assert_allclose(a[s][cam].R, b[s][cam].R, atol=1e-9)


# --- fixture writers (the real formats) ------------------------------------------------------------
def _matlab_header() -> bytes:
    text = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Thu Jan  1 00:00:00 2015 HDF5 schema 1.00 ."
    head = text.ljust(116, b" ") + b" " * 8 + b"\x00\x02" + b"IM"
    assert len(head) == 128
    return head


def write_v73_masks(
    path: Path, masks: list[np.ndarray], *, frame_of=None, logical: bool = True, compress: bool = False
) -> None:
    """Write ``masks`` ((H, W) each) as MATLAB v7.3 does: a 512-byte userblock with the MATLAB
    header, ``#refs#/<name>`` datasets holding each mask transposed (HDF5 shape (W, H)), and
    ``Masks`` a (N, 1) cell array of object references. ``frame_of``: optional list mapping each
    frame to an index into ``masks`` (frames may share arrays)."""
    frame_of = list(range(len(masks))) if frame_of is None else list(frame_of)
    with h5py.File(path, "w", userblock_size=512) as f:
        refs_group = f.create_group("#refs#")
        refs = []
        for k, m in enumerate(masks):
            data = (np.asarray(m) != 0).astype(np.uint8) if logical else np.asarray(m, dtype=np.uint8)
            kw = {"compression": "gzip", "compression_opts": 1} if compress else {}
            ds = refs_group.create_dataset(f"r{k}", data=np.ascontiguousarray(data.T), **kw)
            ds.attrs["MATLAB_class"] = np.bytes_(b"logical" if logical else b"uint8")
            if logical:
                ds.attrs["MATLAB_int_decode"] = np.uint8(1)
            refs.append(ds.ref)
        cell = f.create_dataset("Masks", shape=(len(frame_of), 1), dtype=h5py.ref_dtype)
        for i, k in enumerate(frame_of):
            cell[i, 0] = refs[k]
        cell.attrs["MATLAB_class"] = np.bytes_(b"cell")
    with open(path, "r+b") as fh:
        fh.write(_matlab_header())


def write_pose_cdf(path: Path, poses: np.ndarray) -> None:
    """(N, 32, 3) -> D3_Positions-style CDF: zVariable ``Pose``, one record of N x 96 floats."""
    from cdflib.cdfwrite import CDF

    n = poses.shape[0]
    data = poses.reshape(1, n, 96).astype(np.float32)
    cdf = CDF(str(path), cdf_spec={"Majority": "Row_major"}, delete=True)
    cdf.write_var(
        {"Variable": "Pose", "Data_Type": CDF.CDF_FLOAT, "Num_Elements": 1, "Rec_Vary": True, "Dim_Sizes": [n, 96]},
        var_data=data,
    )
    cdf.close()


def write_gray_mp4(path: Path, frames: list[np.ndarray], fps: int = 50, gop: int = 4) -> None:
    import av

    h, w = frames[0].shape
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.codec_context.gop_size = gop
        s.options = {"preset": "ultrafast", "crf": "10", "bf": "0"}
        for img in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(img, dtype=np.uint8), format="gray")
            for pkt in s.encode(vf.reformat(format="yuv420p")):
                c.mux(pkt)
        for pkt in s.encode():
            c.mux(pkt)


def pose_values(n: int, seed: int) -> np.ndarray:
    """(n, 32, 3): joint j of frame f at (f, j, seed) + 1000 (exact in float32)."""
    f, j = np.meshgrid(np.arange(n), np.arange(32), indexing="ij")
    return np.stack([f + 1000.0, j + 2000.0, np.full(f.shape, 3000.0 + seed)], axis=-1)


def frame_mask(cam: str, k: int) -> np.ndarray:
    """Full-size (H, W) mask of camera ``cam``, pattern ``k``: an off-diagonal block plus a band at
    row 100 + k, so transposition and frame order are both visible."""
    w, h = h36m.IMAGE_SIZES[cam]
    m = np.zeros((h, w), dtype=bool)
    m[10:40, 700:990] = True  # top-right block: transposed it would fall outside a 1000x1002 image's content
    m[100 + k, :50] = True
    return m


# sequence layout of the fixture dataset: subject -> {file name: (pose frames, {cam: matte frames})}
LAYOUT = {
    "S1": {"Directions 1": (130, {c: (131 if c == "55011271" else 130) for c in CAMERA_IDS}), "Sitting 2": (64, None)},
    "S9": {"Greeting": (70, None), "Greeting 1": (65, None), "SittingDown 1": (10, None), "Waiting 1": (5, None)},
    "S11": {"Directions": (129, {c: 129 for c in CAMERA_IDS if c != "54138969"}), "Phoning 2": (64, None)},
}


@pytest.fixture(scope="module")
def h36m_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("h36m")
    for si, (subj, seqs) in enumerate(LAYOUT.items()):
        pdir = root / subj / "MyPoseFeatures" / "D3_Positions"
        mdir = root / subj / "MySegmentsMat" / "ground_truth_bs"
        pdir.mkdir(parents=True)
        mdir.mkdir(parents=True)
        for qi, (name, (n, cams)) in enumerate(seqs.items()):
            write_pose_cdf(pdir / f"{name}.cdf", pose_values(n, 10 * si + qi))
            cams = cams or {c: n for c in CAMERA_IDS}
            for cam, nm in cams.items():
                masks = [frame_mask(cam, k) for k in range(4)]
                write_v73_masks(mdir / f"{name}.{cam}.mat", masks, frame_of=[i % 4 for i in range(nm)], compress=True)
    (root / "S1" / "MySegmentsMat" / "ground_truth_bs" / "Orphan.54138969.mat").write_bytes(b"")  # mattes, no poses
    return root


@pytest.fixture(scope="module")
def ds(h36m_root) -> H36M:
    return H36M(h36m_root, JSON)


# --- cameras ---------------------------------------------------------------------------------------
def test_json_and_h5_cameras_agree_for_public_subjects():
    a = load_cameras(JSON)
    b = load_cameras(H5)
    assert tuple(a) == PUBLIC and tuple(b) == PUBLIC
    for s in PUBLIC:
        assert tuple(a[s]) == CAMERA_IDS == tuple(b[s])
        for c in CAMERA_IDS:
            ca, cb = a[s][c], b[s][c]
            assert ca.isclose(cb), (s, c)
            assert ca.dist_model == "h36m" and ca.name == c == cb.name
            assert ca.image_size == h36m.IMAGE_SIZES[c]
    assert a[1]["54138969"].image_size == (1000, 1002)
    assert a[1]["55011271"].image_size == (1000, 1000)


def test_distortion_reordered_from_json():
    doc = json.loads(JSON.read_text())
    k1, k2, p1, p2, k3 = doc["intrinsics"]["58860488"]["distortion"]
    cam = load_cameras(JSON, ["S5"])[5]["58860488"]
    np.testing.assert_array_equal(cam.dist, [k1, k2, k3, p1, p2])
    with h5py.File(H5, "r") as f:
        g = f["subject5/camera3"]
        np.testing.assert_allclose(cam.dist, np.r_[g["k"][()].ravel(), g["p"][()].ravel()], rtol=0, atol=1e-15)


def test_unreliable_subjects_warn_and_differ():
    with pytest.warns(UnreliableCalibrationWarning, match="S2"):
        a = load_cameras(JSON, ["S2", "s1"])
    with pytest.warns(UnreliableCalibrationWarning):
        b = load_cameras(H5, [2])
    assert set(a) == {1, 2}
    assert not a[2]["54138969"].isclose(b[2]["54138969"])  # the two encodings disagree for S2
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert 2 not in load_cameras(JSON)  # default: public subjects only, no warning
    with pytest.warns(UnreliableCalibrationWarning):
        assert {2, 3, 4, 10} <= set(load_cameras(JSON, include_unreliable=True))


def _h36m_project_reference(X, R, T, f, c, k, p):
    """Independent numpy implementation of the Human3.6M projection (docs/conventions.md), from the
    raw cameras.h5 fields: R stored transposed, T the camera centre."""
    Xc = (X - T.reshape(1, 3)) @ R  # == (R.T @ (X - T).T).T, R.T being the world-to-camera rotation
    x = Xc[:, 0] / Xc[:, 2]
    y = Xc[:, 1] / Xc[:, 2]
    r2 = x * x + y * y
    radial = 1 + k[0] * r2 + k[1] * r2**2 + k[2] * r2**3
    tan = p[0] * y + p[1] * x
    xd = x * (radial + tan) + p[1] * r2
    yd = y * (radial + tan) + p[0] * r2
    return np.stack([f[0] * xd + c[0], f[1] * yd + c[1]], axis=-1)


def test_projection_matches_independent_h36m_formula():
    cams = load_cameras(JSON)
    rng = np.random.default_rng(0)
    pts = np.r_[
        [[0.0, 0.0, 1000.0], [300.0, -200.0, 1700.0]], rng.uniform([-1500, -1500, 0], [1500, 1500, 2000], (50, 3))
    ]
    with h5py.File(H5, "r") as f:
        for s in (1, 9, 11):
            for ci, cam in enumerate(CAMERA_IDS, start=1):
                g = f[f"subject{s}/camera{ci}"]
                raw = {n: g[n][()].ravel() for n in ("T", "f", "c", "k", "p")}
                ref = _h36m_project_reference(pts, g["R"][()], raw["T"], raw["f"], raw["c"], raw["k"], raw["p"])
                uv = cams[s][cam].project(pts)
                np.testing.assert_allclose(uv, ref, rtol=0, atol=1e-6)
                # the centre of the capture area is seen by every camera
                assert 0 <= uv[0, 0] < 1000 and 0 <= uv[0, 1] < 1000


def test_h36m_model_is_not_opencv():
    cam = load_cameras(JSON, ["S1"])[1]["54138969"]
    k1, k2, k3, p1, p2 = cam.dist
    ocv = Camera(cam.K, cam.R, cam.t, (k1, k2, p1, p2, k3), "opencv", cam.image_size, cam.name)
    pts = np.array([[-800.0, 900.0, 200.0], [700.0, -600.0, 1800.0]])
    d = np.abs(cam.project(pts) - ocv.project(pts)).max()
    assert 1e-3 < d < 5.0


def test_camera_file_errors(tmp_path):
    with pytest.raises(FormatError, match="not found"):
        load_cameras(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"intrinsics": {')
    with pytest.raises(FormatError, match="bad.json"):
        load_cameras(bad)
    doc = json.loads(JSON.read_text())
    doc["intrinsics"]["54138969"]["distortion"] = [0.1, 0.2]
    short = tmp_path / "short.json"
    short.write_text(json.dumps(doc))
    with pytest.raises(FormatError, match=r"short.json.*distortion"):
        load_cameras(short)
    with pytest.raises(FormatError, match="no calibration for subject S12"):
        load_cameras(JSON, ["S12"])
    h5 = tmp_path / "cams.h5"
    with h5py.File(h5, "w") as f:
        f.create_dataset("subject1/camera1/R", data=np.eye(3))
    with pytest.raises(FormatError, match=r"cams.h5.*subject1/camera1.*missing"):
        load_cameras(h5)


# --- mattes: .mat ----------------------------------------------------------------------------------
def test_v73_mat_userblock_header_and_transposition(tmp_path):
    rng = np.random.default_rng(1)
    masks = [rng.random((5, 7)) > 0.5 for _ in range(3)]
    masks[0][:] = False
    masks[0][1, 5] = True  # asymmetric, non-square: row 1, column 5
    p = tmp_path / "Walking 1.54138969.mat"
    write_v73_masks(p, masks)
    raw = p.read_bytes()
    assert raw.startswith(b"MATLAB 7.3 MAT-file") and raw[126:128] == b"IM"
    assert raw[512:520] == b"\x89HDF\r\n\x1a\n"  # the HDF5 superblock follows the userblock
    with h5py.File(p, "r") as f:
        assert f.userblock_size == 512
        assert f[f["Masks"][0, 0]].shape == (7, 5)  # stored transposed
    m = MatMattes(p, expected_shape=(5, 7))
    assert len(m) == 3
    first = m[0]
    assert first.shape == (5, 7) and first.dtype == np.uint8
    assert first[1, 5] == 255 and first.sum() == 255  # logical 0/1 -> 0/255
    for i in (2, 0, 1, -1):  # random access, backwards included
        np.testing.assert_array_equal(m[i], masks[i].astype(np.uint8) * 255)
    assert [x.shape for x in m] == [(5, 7)] * 3
    np.testing.assert_array_equal(list(m.frames(1, 3))[1], masks[2].astype(np.uint8) * 255)
    with pytest.raises(IndexError):
        m[3]
    m2 = pickle.loads(pickle.dumps(m))  # DataLoader workers get a closed copy that reopens
    np.testing.assert_array_equal(m2[1], m[1])
    m.close()
    np.testing.assert_array_equal(m[2], m2[2])  # reopens after close


def test_mat_uint8_masks_kept(tmp_path):
    img = np.arange(12, dtype=np.uint8).reshape(3, 4) * 20
    p = tmp_path / "gray.mat"
    write_v73_masks(p, [img], logical=False)
    np.testing.assert_array_equal(open_mattes(p)[0], img)


def test_mat_errors(tmp_path):
    with pytest.raises(FormatError, match="missing.mat"):
        MatMattes(tmp_path / "missing.mat")
    v5 = tmp_path / "v5.mat"
    v5.write_bytes(b"MATLAB 5.0 MAT-file, Platform: GLNXA64" + b"\0" * 200)
    with pytest.raises(FormatError, match=r"v5.mat.*v7.3"):
        MatMattes(v5)
    nomasks = tmp_path / "nomasks.mat"
    with h5py.File(nomasks, "w", userblock_size=512) as f:
        f["Other"] = np.zeros(3)
    with pytest.raises(FormatError, match=r"nomasks.mat.*'Masks'"):
        MatMattes(nomasks)
    wrong = tmp_path / "wrongdtype.mat"
    with h5py.File(wrong, "w", userblock_size=512) as f:
        f["Masks"] = np.zeros((4, 2))
    with pytest.raises(FormatError, match="wrongdtype.mat"):
        MatMattes(wrong)
    p = tmp_path / "size.mat"
    write_v73_masks(p, [np.zeros((4, 6), bool)])
    with pytest.raises(FormatError, match=r"size.mat.*expected 6x4"):
        MatMattes(p, expected_shape=(6, 4))[0]
    three_d = tmp_path / "3d.mat"
    with h5py.File(three_d, "w", userblock_size=512) as f:
        r = f.create_dataset("#refs#/a", data=np.zeros((2, 2, 2), np.uint8))
        c = f.create_dataset("Masks", shape=(1, 1), dtype=h5py.ref_dtype)
        c[0, 0] = r.ref
    with pytest.raises(FormatError, match=r"3d.mat.*2-D"):
        MatMattes(three_d)[0]


# --- mattes: .mp4 ----------------------------------------------------------------------------------
def _code_frame(i: int, h: int = 48, w: int = 64) -> np.ndarray:
    """Gray frame whose 7 blocks of 8x8 spell frame number ``i`` in binary (robust to lossy coding)."""
    img = np.zeros((h, w), np.uint8)
    for b in range(7):
        if (i >> b) & 1:
            img[8:16, 8 * b : 8 * b + 8] = 255
    img[30:40, 2:6] = 255  # always-on block low left: non-square, asymmetric
    return img


def test_mp4_mattes_gray_seekable(tmp_path):
    h, w = 48, 64  # non-square
    frames = [_code_frame(i, h, w) for i in range(90)]
    p = tmp_path / "Walking 1.60457274.mp4"
    write_gray_mp4(p, frames, gop=10)
    v = open_mattes(p, expected_shape=(h, w))
    assert isinstance(v, VideoMattes) and len(v) == 90
    # forward, far forward (seek), backward (seek), repeated, across keyframes, last
    for i in (0, 1, 2, 9, 3, 11, 75, 5, 5, 0, 10, 40, 41, 89, 88, 20):
        got = v[i]
        assert got.shape == (h, w) and got.dtype == np.uint8
        np.testing.assert_array_equal(got >= 128, frames[i] >= 128, err_msg=f"frame {i}")
    assert len(list(v.frames(80))) == 10
    v2 = pickle.loads(pickle.dumps(v))
    np.testing.assert_array_equal(v2[57] >= 128, frames[57] >= 128)
    with pytest.raises(FormatError, match="expected 10x10"):
        VideoMattes(p, expected_shape=(10, 10))[0]
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 10)
    with pytest.raises(FormatError, match="junk.mp4"):
        VideoMattes(junk)


# --- poses -----------------------------------------------------------------------------------------
def test_cdf_poses_and_joint_subsets(tmp_path):
    poses = pose_values(9, 3)
    p = tmp_path / "Eating 1.cdf"
    write_pose_cdf(p, poses)
    got = load_poses(p)
    assert got.shape == (9, 32, 3) and got.dtype == np.float64
    np.testing.assert_array_equal(got, poses)
    assert h36m.count_pose_frames(p) == 9
    j17, j14 = select_joints(got, 17), select_joints(got, 14)
    assert j17.shape == (9, 17, 3) and j14.shape == (9, 14, 3)
    # joint j of the fixture has y = 2000 + j: the subset's y values are the index lists
    assert (
        tuple(int(v) - 2000 for v in j17[0, :, 1])
        == H36M_17
        == (0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27)
    )
    assert tuple(int(v) - 2000 for v in j14[4, :, 1]) == H36M_14 == (1, 2, 3, 6, 7, 8, 14, 15, 17, 18, 19, 25, 26, 27)
    with pytest.raises(ValueError):
        select_joints(got[:, :17], 17)


def test_cdf_errors(tmp_path):
    from cdflib.cdfwrite import CDF

    with pytest.raises(FormatError, match="none.cdf"):
        load_poses(tmp_path / "none.cdf")
    junk = tmp_path / "junk.cdf"
    junk.write_bytes(b"\x00" * 64)
    with pytest.raises(FormatError, match="junk.cdf"):
        load_poses(junk)
    other = tmp_path / "other.cdf"
    c = CDF(str(other), delete=True)
    c.write_var({"Variable": "Angles", "Data_Type": CDF.CDF_DOUBLE, "Num_Elements": 1, "Rec_Vary": True, "Dim_Sizes": [3]},
                var_data=np.zeros((2, 3)))  # fmt: skip
    c.close()
    with pytest.raises(FormatError, match=r"other.cdf.*no variable 'Pose'"):
        load_poses(other)
    short = tmp_path / "short.cdf"
    c = CDF(str(short), delete=True)
    c.write_var({"Variable": "Pose", "Data_Type": CDF.CDF_FLOAT, "Num_Elements": 1, "Rec_Vary": True, "Dim_Sizes": [4, 95]},
                var_data=np.zeros((1, 4, 95), np.float32))  # fmt: skip
    c.close()
    with pytest.raises(FormatError, match=r"short.cdf.*\(1, N, 96\)"):
        load_poses(short)
    nan = tmp_path / "nan.cdf"
    bad = pose_values(3, 0)
    bad[2, 5, 1] = np.nan
    write_pose_cdf(nan, bad)
    with pytest.raises(FormatError, match=r"nan.cdf.*frame 2"):
        load_poses(nan)


# --- the dataset -----------------------------------------------------------------------------------
def test_sequences_listed_and_issues_reported(ds):
    names = {(q.subject, q.name) for q in ds.sequences}
    assert names == {(subject_id(s), n) for s, seqs in LAYOUT.items() for n in seqs}
    assert ds.subjects == (1, 9, 11) and all(type(q.subject) is int for q in ds.sequences)
    d2 = ds.sequence("S11", "Directions")
    assert d2.cameras == ("55011271", "58860488", "60457274") and set(d2.missing_cameras) == {"54138969"}
    assert ds.sequence("S11", "Directions-2") is d2  # metadata.xml numbering resolves to the file
    assert ds.sequence(11, "Directions") is d2
    assert ds.sequence("s9", "greeting-2").name == "Greeting"
    assert ds.sequence("S1", "Directions-1").name == "Directions 1"
    assert {q.name for q in ds.sequences if q.damaged} == {"Greeting", "SittingDown 1", "Waiting 1"}
    assert ds.sequence("S9", "Greeting").canonical_name == "Greeting-2"
    assert ds.sequence("S1", "Sitting 2").action == "Sitting"
    text = "\n".join(ds.issues)
    assert "S11/Directions: missing camera(s) (54138969" in text
    assert "S1/Orphan: mattes without" in text
    assert "S9/Greeting (Greeting-2): damaged" in text


def _count(lengths, stride):
    return sum(-(-n // stride) for n in lengths)  # ceil(n / stride) frames from 0


def test_protocol_frames_hand_counted(h36m_root, ds):
    # protocol 1 train = S1, S5-S9 (only S1, S9 on disk), every 5th frame, damaged S9 excluded:
    #   S1 Directions 1: min(130 poses, 131/130 mattes) = 130 -> 26, Sitting 2: 64 -> 13; S9 Greeting 1: 65 -> 13
    p1_train = ds.frames(1, "train", exclude_damaged=True)
    assert len(p1_train) == 26 + 13 + 13 == _count([130, 64, 65], 5)
    assert p1_train[:3] == [(1, "Directions 1", 0), (1, "Directions 1", 5), (1, "Directions 1", 10)]
    assert p1_train[25] == (1, "Directions 1", 125)
    assert {s for s, _, _ in p1_train} == {1, 9}
    assert all(f % 5 == 0 for _, _, f in p1_train)
    # with the damaged S9 sequences (the default): + Greeting 70 -> 14, SittingDown 1 10 -> 2, Waiting 1 5 -> 1
    assert len(ds.frames(1, "train")) == len(ds.frames(1, "train", exclude_damaged=False)) == 52 + 14 + 2 + 1
    # protocol 1 test = S11, every 64th: Directions 129 -> 0, 64, 128; Phoning 2 64 -> 0
    p1_test = ds.frames("p1", "test")
    assert p1_test == [
        (11, "Directions", 0),
        (11, "Directions", 64),
        (11, "Directions", 128),
        (11, "Phoning 2", 0),
    ]
    # protocol 2 test = S9 + S11: Greeting 1 65 -> 0, 64 (+ S11's 4)
    p2_test = ds.frames(2, "test", exclude_damaged=True)
    assert len(p2_test) == 2 + 4 and p2_test[:2] == [(9, "Greeting 1", 0), (9, "Greeting 1", 64)]
    assert len(ds.frames(2, "test")) == 6 + 2 + 1 + 1  # + Greeting 70, SittingDown 1 10, Waiting 1 5
    # protocol 2 train = S1, S5-S8: S1 only
    assert len(ds.frames("protocol2", "train")) == 26 + 13
    assert len(ds.frames(2, "train", stride=1)) == 130 + 64
    assert "S1/Directions 1: frame counts differ" in "\n".join(ds.issues)
    assert any("subject S5 not present" in m for m in ds.issues)
    # S11 Directions-2 policies
    skip_seq = H36M(h36m_root, JSON, missing_camera="skip_sequence")
    assert skip_seq.frames(1, "test") == [(11, "Phoning 2", 0)]
    with pytest.raises(FormatError, match="S11/Directions: missing camera"):
        H36M(h36m_root, JSON, missing_camera="error")
    # user exclusions, tolerant names
    ex = H36M(h36m_root, JSON, extra_exclude=["S11/Directions-2", ("S1", "sitting_2")])
    assert ex.frames(1, "test") == [(11, "Phoning 2", 0)]
    assert len(ex.frames(1, "train", exclude_damaged=True)) == 26 + 13
    assert len(ex.frames(1, "train")) == 26 + 13 + 14 + 2 + 1  # the damaged S9 trials are kept by default
    assert not any("matches no sequence" in m for m in ex.issues)
    assert any(
        "S9/'waiting 2' matches no sequence" in m for m in H36M(h36m_root, JSON, extra_exclude=["S9/Waiting-2"]).issues
    )
    with pytest.raises(ValueError):
        ds.frames(3, "test")
    with pytest.raises(ValueError):
        ds.frames(1, "dev")


def test_record(ds):
    r = ds.record("S1", "Directions 1", 6)
    assert r.camera_names == CAMERA_IDS and [c.name for c in r.cameras] == list(CAMERA_IDS)
    assert len(r.mattes) == 4
    for cam, m in zip(r.cameras, r.mattes):
        w, h = cam.image_size
        assert m.shape == (h, w) and m.dtype == np.uint8
        np.testing.assert_array_equal(m, frame_mask(cam.name, 6 % 4).astype(np.uint8) * 255)
    assert {m.shape for m in r.mattes} == {(1002, 1000), (1000, 1000)}
    j32 = pose_values(130, 0)[6]
    np.testing.assert_array_equal(r.joints_raw, j32)
    np.testing.assert_array_equal(r.joints, j32[list(H36M_17)])
    np.testing.assert_array_equal(h36m_joints14(r.joints), j32[list(H36M_14)])
    assert r.joints.shape == (17, 3) and r.action == "Directions"
    cams = load_cameras(H5, ["S1"])[1]
    assert all(c.isclose(cams[c.name]) for c in r.cameras)
    # the missing-camera sequence, with missing_camera="skip_camera", has 3 cameras; indexing
    # with a frames() triple works
    r2 = H36M(ds.root, JSON, missing_camera="skip_camera")[(11, "Directions", 128)]
    assert r2.camera_names == ("55011271", "58860488", "60457274") and len(r2.mattes) == 3
    assert r2.camera_mask is None
    with pytest.raises(IndexError):
        ds.record("S1", "Directions 1", 130)  # truncated to the shorter pose file
    with pytest.raises(KeyError):
        ds.record("S1", "Nope", 0)
    clone = pickle.loads(pickle.dumps(ds))
    np.testing.assert_array_equal(
        clone.record("S9", "Greeting 1", 3).mattes[1], ds.record("S9", "Greeting 1", 3).mattes[1]
    )


def test_dataset_with_mp4_mattes(tmp_path):
    pdir = tmp_path / "S5" / "MyPoseFeatures" / "D3_Positions"
    mdir = tmp_path / "S5" / "MySegmentsMat" / "ground_truth_bs"
    pdir.mkdir(parents=True)
    mdir.mkdir(parents=True)
    write_pose_cdf(pdir / "Walking 1.cdf", pose_values(6, 0))
    for cam in CAMERA_IDS:
        write_gray_mp4(mdir / f"Walking 1.{cam}.mp4", [frame_mask(cam, k % 4).astype(np.uint8) * 255 for k in range(6)])
    d = H36M(tmp_path, H5, matte_format="mp4")
    assert d.frames(2, "train", stride=2) == [(5, "Walking 1", f) for f in (0, 2, 4)]
    r = d.record("S5", "Walking 1", 5)
    for cam, m in zip(r.cameras, r.mattes):
        assert m.shape == (cam.height, cam.width)
        np.testing.assert_array_equal(m >= 128, frame_mask(cam.name, 1))


def test_dataset_errors(tmp_path, h36m_root):
    with pytest.raises(FormatError, match="root folder not found"):
        H36M(tmp_path / "none", JSON)
    # no calibration given or in the root: the bundled real one, the same as passing it
    assert (
        H36M(h36m_root).calibration[1]["54138969"].K.tolist()
        == H36M(h36m_root, JSON).calibration[1]["54138969"].K.tolist()
    )
    # a matte of the wrong size names the file
    pdir = tmp_path / "S6" / "MyPoseFeatures" / "D3_Positions"
    mdir = tmp_path / "S6" / "MySegmentsMat" / "ground_truth_bs"
    pdir.mkdir(parents=True)
    mdir.mkdir(parents=True)
    write_pose_cdf(pdir / "Posing.cdf", pose_values(3, 0))
    for cam in CAMERA_IDS:
        w, h = h36m.IMAGE_SIZES[cam]
        write_v73_masks(mdir / f"Posing.{cam}.mat", [np.zeros((w, h) if cam == "54138969" else (h, w), bool)] * 3)
    d = H36M(tmp_path, JSON)
    with pytest.raises(FormatError, match=r"Posing.54138969.mat.*expected 1002x1000"):
        d.record("S6", "Posing", 0)


# --- samples -----------------------------------------------------------------------------------------
def _independent_partial(joints: np.ndarray, cams, present) -> bool:
    """Some joint outside some present camera's image: straight from Camera.project and the sizes."""
    for cam, on in zip(cams, present):
        if not on:
            continue
        uv = cam.project(joints)
        px = np.floor(uv + 0.5)
        inside = (px[:, 0] >= 0) & (px[:, 0] < cam.width) & (px[:, 1] >= 0) & (px[:, 1] < cam.height)
        if not inside.all():
            return True
    return False


def test_record_is_a_sample_with_documented_fields(ds):
    r = ds.record("S9", "Greeting 1", 7)
    assert isinstance(r, Sample)
    assert type(r.subject) is int and r.subject == 9 and r.label == "S9/Greeting 1#7"
    assert r.dataset == "h36m" and r.sequence == "Greeting 1" and r.frame == 7 and r.action == "Greeting"
    assert isinstance(r.cameras, tuple) and r.num_cameras == 4 and r.camera_mask is None
    assert r.present.tolist() == [True] * 4
    assert isinstance(r.mattes, tuple) and all(m.dtype == np.uint8 for m in r.mattes)
    assert [m.shape for m in r.mattes] == [(c.height, c.width) for c in r.cameras]
    assert r.joints.shape == (17, 3) and r.joints.dtype == np.float64 and not r.joints.flags.writeable
    assert r.joints_raw.shape == (32, 3) and r.joints_raw.dtype == np.float64
    np.testing.assert_array_equal(r.joints_raw, pose_values(65, 10 * 1 + 1)[7])  # S9 is LAYOUT's 2nd subject
    assert r.bone_quats is None and r.joint_quats is None and r.seen is None
    assert r.partial is _independent_partial(r.joints, r.cameras, r.present)


def test_partial_flag_follows_the_joints(ds):
    from deepfuse.sample import partial_flags

    r = ds.record("S1", "Directions 1", 0)
    assert r.partial is _independent_partial(r.joints, r.cameras, r.present)
    centre = np.array([0.0, 0.0, 1000.0]) + np.linspace(-100, 100, 51).reshape(17, 3)  # seen by every camera
    assert _independent_partial(centre, r.cameras, r.present) is False
    assert bool(partial_flags(centre, r.cameras)) is False
    far = centre + np.array([[1e6, 0.0, 0.0]] + [[0.0, 0.0, 0.0]] * 16)  # one joint a kilometre away
    assert bool(partial_flags(far, r.cameras)) is True
    assert bool(partial_flags(far, r.cameras, [False] * 4)) is False  # no present camera: nothing outside
    both = partial_flags(np.stack([centre, far]), r.cameras)
    assert both.shape == (2,) and both.tolist() == [False, True]


def test_missing_camera_is_masked_not_dropped(ds):
    r = ds.record("S11", "Directions", 64)
    assert r.camera_names == CAMERA_IDS  # all four channels, in the usual order
    assert r.camera_mask is not None and r.camera_mask.tolist() == [False, True, True, True]
    assert r.present.tolist() == [False, True, True, True]
    w, h = h36m.IMAGE_SIZES["54138969"]
    assert r.mattes[0].shape == (h, w) and not r.mattes[0].any()  # a blank, flagged by the mask
    for cam, m in zip(r.cameras[1:], r.mattes[1:]):
        np.testing.assert_array_equal(m, frame_mask(cam.name, 64 % 4).astype(np.uint8) * 255)
    assert "S11/Directions: missing camera(s) (54138969" in "\n".join(ds.issues)
    assert "camera(s) masked" in "\n".join(ds.issues)
    # the absent camera does not count for the partial flag
    assert r.partial is _independent_partial(r.joints, r.cameras, [False, True, True, True])


def test_action_of_one_canonical_name_for_both_spellings():
    from deepfuse.skeleton import H36M_ACTIONS, action_of

    # file spelling and metadata.xml spelling give the same canonical name
    assert action_of("Photo 1") == action_of("TakingPhoto 1") == action_of("TakingPhoto-2") == "TakingPhoto"
    assert action_of("Photo") == action_of("takingphoto_1") == "TakingPhoto"
    assert action_of("WalkDog 1") == action_of("WalkingDog") == "WalkingDog"
    assert action_of("WalkTogether 2") == action_of("Walking Together-1") == "WalkTogether"
    assert action_of("SittingDown 2") == "SittingDown" and action_of("Directions") == "Directions"
    # TotalCapture names keep their own spelling
    assert [action_of(s) for s in ("walking2", "rom1", "freestyle3", "acting1")] == [
        "walking", "rom", "freestyle", "acting",
    ]  # fmt: skip
    assert action_of("walking2", "h36m") == "Walking" and action_of("Walking 1", "totalcapture") == "Walking"
    assert "Photo" not in H36M_ACTIONS and "TakingPhoto" in H36M_ACTIONS and len(H36M_ACTIONS) == 15
    assert h36m.action_of is action_of  # the reader uses the one definition
    with pytest.raises(ValueError):
        action_of("x1", "nope")


@pytest.mark.parametrize("action", ["Directions", "TakingPhoto", "WalkingDog", "WalkTogether", "SittingDown"])
def test_action_of_take_numbers_and_separators(action):
    from hypothesis import given
    from hypothesis import strategies as st

    from deepfuse.skeleton import action_of

    spellings = {"TakingPhoto": ["Photo", "TakingPhoto"], "WalkingDog": ["WalkDog", "WalkingDog"],
                 "WalkTogether": ["WalkTogether", "WalkingTogether"]}.get(action, [action])  # fmt: skip

    @given(st.sampled_from(spellings), st.sampled_from(["", " ", "-", "_"]), st.integers(0, 99))
    def check(spelling, sep, take):
        name = spelling + (f"{sep}{take}" if sep or take else "")
        assert action_of(name) == action
        assert action_of(name, "h36m") == action

    check()


def test_sequence_action_canonical_from_file_name(tmp_path):
    pdir = tmp_path / "S7" / "MyPoseFeatures" / "D3_Positions"
    mdir = tmp_path / "S7" / "MySegmentsMat" / "ground_truth_bs"
    pdir.mkdir(parents=True)
    mdir.mkdir(parents=True)
    for name in ("Photo 1", "WalkDog"):
        write_pose_cdf(pdir / f"{name}.cdf", pose_values(2, 0))
        for cam in CAMERA_IDS:
            write_v73_masks(mdir / f"{name}.{cam}.mat", [frame_mask(cam, 0)] * 2)
    d = H36M(tmp_path, JSON)
    assert d.sequence(7, "Photo 1").action == "TakingPhoto" == d.record(7, "Photo 1", 1).action
    assert d.record("S7", "WalkDog", 0).action == "WalkingDog"
    assert d.sequence(7, "TakingPhoto-1").name == "Photo 1"  # either spelling finds the file


def test_video_mattes_decode_like_the_mat_files(tmp_path):
    """The reader's video path (through deepfuse.data.mattes) gives the frames the .mat path gives
    and the frames PyAV's own gray conversion gives (what the former private decoder returned)."""
    import av

    pdir = tmp_path / "S8" / "MyPoseFeatures" / "D3_Positions"
    mdir = tmp_path / "S8" / "MySegmentsMat" / "ground_truth_bs"
    pdir.mkdir(parents=True)
    mdir.mkdir(parents=True)
    n = 8
    write_pose_cdf(pdir / "Eating 1.cdf", pose_values(n, 0))
    for cam in CAMERA_IDS:
        masks = [frame_mask(cam, k) for k in range(n)]
        write_v73_masks(mdir / f"Eating 1.{cam}.mat", masks)
        write_gray_mp4(mdir / f"Eating 1.{cam}.mp4", [m.astype(np.uint8) * 255 for m in masks], gop=3)
    via_mat = H36M(tmp_path, JSON, matte_format="mat")
    via_mp4 = H36M(tmp_path, JSON, matte_format="mp4")
    assert via_mp4.num_frames(8, "Eating 1") == via_mat.num_frames(8, "Eating 1") == n
    reference = {}
    for cam in CAMERA_IDS:
        with av.open(str(mdir / f"Eating 1.{cam}.mp4")) as c:
            reference[cam] = [f.to_ndarray(format="gray") for f in c.decode(video=0)]
    for f in (0, 2, 4, 5, 1, 7, 6, 3):  # strided, forward, backward
        a, b = via_mat.record(8, "Eating 1", f), via_mp4.record(8, "Eating 1", f)
        assert a.camera_names == b.camera_names == CAMERA_IDS
        for cam, ma, mb in zip(CAMERA_IDS, a.mattes, b.mattes):
            assert mb.shape == ma.shape and mb.dtype == np.uint8
            np.testing.assert_array_equal(mb >= 128, ma >= 128, err_msg=f"{cam} frame {f}")
            assert np.abs(mb.astype(int) - reference[cam][f]).max() <= 1, (cam, f)
    assert isinstance(via_mp4.mattes(8, "Eating 1", CAMERA_IDS[0]), VideoMattes)
    assert isinstance(via_mat.mattes(8, "Eating 1", CAMERA_IDS[0]), MatMattes)


def test_partial_flag_counts_the_17_joints_not_only_the_14(tmp_path):
    """``record().partial`` looks at all 17 evaluated joints: a pose whose only joint outside the
    images is the hip, spine or thorax (among H36M_17, not among the authors' H36M_14) is partial;
    one whose only such joint is outside the 17 (raw joint 4, a toe) is not, nor is a pose inside."""
    extra = sorted(set(H36M_17) - set(H36M_14))
    assert extra == [0, 12, 13]  # Hip, Spine, Thorax
    outside_17 = 4
    assert outside_17 not in H36M_17
    centre = np.array([0.0, 0.0, 1000.0]) + np.linspace(-100, 100, 96).reshape(32, 3)  # seen by every camera
    far = np.array([1e6, 0.0, 0.0])  # a kilometre away
    poses = [centre]
    for j in [*extra, outside_17]:
        p = centre.copy()
        p[j] += far
        poses.append(p)
    poses = np.stack(poses)
    pdir = tmp_path / "S5" / "MyPoseFeatures" / "D3_Positions"
    mdir = tmp_path / "S5" / "MySegmentsMat" / "ground_truth_bs"
    pdir.mkdir(parents=True)
    mdir.mkdir(parents=True)
    write_pose_cdf(pdir / "Walking 1.cdf", poses)
    for cam in CAMERA_IDS:
        w, h = h36m.IMAGE_SIZES[cam]
        write_v73_masks(
            mdir / f"Walking 1.{cam}.mat", [np.zeros((h, w), bool)], frame_of=[0] * len(poses), compress=True
        )
    d = H36M(tmp_path, JSON)
    records = [d.record("S5", "Walking 1", f) for f in range(len(poses))]
    for r, p in zip(records, poses):
        np.testing.assert_array_equal(r.joints_raw, p.astype(np.float32))
        # the independent check agrees on the 17 and shows the 14 alone would miss the extra joints
        assert r.partial is _independent_partial(p[list(H36M_17)], r.cameras, r.present)
    assert _independent_partial(poses[1][list(H36M_14)], records[1].cameras, records[1].present) is False
    assert [r.partial for r in records] == [False, True, True, True, False]
