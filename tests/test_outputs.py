"""Per-sequence writers: npz / csv / C3D round trips, C3D read by a second package, bad input."""

from __future__ import annotations

import csv
import zipfile

import c3d
import ezc3d
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from deepfuse import outputs
from deepfuse.errors import ArgumentError, DeepfuseError, NonFiniteError, ShapeError
from deepfuse.skeleton import H36M_17_NAMES, TC_JOINTS


def _one_entry(fill, value, shape=(6, 21)):
    """A (6, 21) array of ``fill`` with ``value`` at [2, 3]."""
    a = np.full(shape, fill)
    a[2, 3] = value
    return a


def _track(n=6, names=TC_JOINTS, seed=0, first=3, scale=3000.0):
    rng = np.random.default_rng(seed)
    nj = len(names)
    return outputs.PoseTrack(
        joints=rng.uniform(-scale, scale, (n, nj, 3)),
        names=names,
        frames=np.arange(first, first + n) * 2,
        centers=rng.uniform(-1000, 1000, (n, 3)),
        confidence=rng.uniform(0, 1, (n, nj)),
    )


def test_write_outputs_writes_all_three_and_npz_round_trips_exactly(tmp_path):
    t = _track()
    paths = outputs.write_outputs(tmp_path / "out", "S4_walking2", t, frame_rate=60.0)
    assert set(paths) == {"npz", "csv", "c3d"}
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "S4_walking2.c3d",
        "S4_walking2.csv",
        "S4_walking2.npz",
    ]
    back = outputs.read_npz(paths["npz"])
    assert back.names == TC_JOINTS
    np.testing.assert_array_equal(back.joints, t.joints)
    np.testing.assert_array_equal(back.frames, t.frames)
    np.testing.assert_array_equal(back.centers, t.centers)
    np.testing.assert_array_equal(back.confidence, t.confidence)
    with np.load(paths["npz"]) as z:  # the documented array names, readable without deepfuse
        assert z["joints"].shape == (6, 21, 3) and z["names"].dtype.kind == "U"


def test_csv_columns_and_values_with_the_stdlib_reader(tmp_path):
    t = _track(names=H36M_17_NAMES, n=4)
    p = outputs.write_csv(tmp_path / "a.csv", t)
    with open(p, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 4
    assert list(rows[0])[:5] == ["frame", "Hip_x", "Hip_y", "Hip_z", "Hip_conf"]
    assert len(rows[0]) == 1 + 4 * 17
    for i, r in enumerate(rows):
        assert int(r["frame"]) == t.frames[i]
        assert float(r["LWrist_y"]) == pytest.approx(t.joints[i, H36M_17_NAMES.index("LWrist"), 1], abs=1e-6)
        assert float(r["Head_conf"]) == pytest.approx(t.confidence[i, H36M_17_NAMES.index("Head")], abs=1e-6)
    back = outputs.read_csv(p, centers=t.centers)
    assert back.names == H36M_17_NAMES
    np.testing.assert_allclose(back.joints, t.joints, atol=5.1e-7, rtol=0)
    np.testing.assert_array_equal(back.frames, t.frames)


def _ezc3d_points(path):
    f = ezc3d.c3d(str(path))
    pts = np.asarray(f["data"]["points"])  # (4, M, N): x, y, z, 1
    labels = [str(s) for s in f["parameters"]["POINT"]["LABELS"]["value"]]
    return f, labels, np.transpose(pts[:3], (2, 1, 0))


def test_c3d_read_back_by_two_packages_to_1e3_mm(tmp_path):
    t = _track(n=7, scale=8000.0)
    p = outputs.write_c3d(tmp_path / "m.c3d", t, frame_rate=50.0)
    labels, pts, rate, first = outputs.read_c3d(p)
    assert labels == TC_JOINTS and rate == 50.0 and first == t.frames[0] + 1
    assert np.abs(pts - t.joints).max() <= 1e-3
    f, labels2, pts2 = _ezc3d_points(p)  # a second, independent C3D implementation
    assert tuple(labels2) == TC_JOINTS
    assert np.abs(pts2 - t.joints).max() <= 1e-3
    assert [u.strip() for u in f["parameters"]["POINT"]["UNITS"]["value"]] == ["mm"]
    assert float(f["parameters"]["POINT"]["RATE"]["value"][0]) == 50.0
    assert f["header"]["points"]["frame_rate"] == 50.0


@given(st.integers(1, 5), st.integers(1, 30), st.floats(1.0, 500.0), st.integers(0, 1000))
def test_c3d_round_trip_property(tmp_path_factory, n, nj, rate, seed):
    names = tuple(f"m{i}" for i in range(nj))
    t = _track(n=n, names=names, seed=seed, first=0, scale=9000.0)
    p = outputs.write_c3d(tmp_path_factory.mktemp("c3d") / "p.c3d", t, frame_rate=rate)
    labels, pts, got_rate, _ = outputs.read_c3d(p)
    assert labels == names
    assert got_rate == pytest.approx(rate, rel=1e-6)
    assert pts.shape == (n, nj, 3)
    assert np.abs(pts - t.joints).max() <= 1e-3


def test_a_failing_write_leaves_no_file(tmp_path, monkeypatch):
    def boom(self, handle):
        handle.write(b"partial")
        raise OSError("disk full")

    monkeypatch.setattr(c3d.Writer, "write", boom)
    with pytest.raises(OSError, match="disk full"):
        outputs.write_c3d(tmp_path / "x.c3d", _track(), frame_rate=25)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "change, err, match",
    [
        (dict(joints=np.zeros((6, 21, 2))), ShapeError, "joints"),
        (dict(frames=np.arange(5)), ShapeError, "frames"),
        (dict(frames=np.array([0, 1, 1, 2, 3, 4])), ArgumentError, "increasing"),
        # increasing and in range, but not integers: refused, not truncated to 0, 1, 2, ...
        (dict(frames=np.array([0, 1.5, 2, 3, 4, 5])), ArgumentError, r"^frames: expected integer frame indices$"),
        (dict(centers=np.zeros((6, 2))), ShapeError, "centers"),
        (dict(confidence=np.zeros((6, 20))), ShapeError, "confidence"),
        (dict(confidence=np.full((6, 21), 1.5)), ArgumentError, r"\[0, 1\]"),
        # one value below 0, all others in range: the lower bound is checked too
        (
            dict(confidence=_one_entry(0.5, -0.25)),
            ArgumentError,
            r"^confidence: expected values in \[0, 1\], got \[-0\.25, 0\.5\]$",
        ),
        (
            dict(expected_error=_one_entry(10.0, -1.0)),
            ArgumentError,
            r"^expected_error: expected mm >= 0, got a minimum of -1$",
        ),
        (dict(names=TC_JOINTS[:-1]), ShapeError, "names"),
        (dict(names=("a,b",) + TC_JOINTS[1:]), ArgumentError, "names"),
        (dict(names=("Hips",) + TC_JOINTS[:-1]), ArgumentError, "unique"),
    ],
)
def test_bad_input_is_a_clear_error(change, err, match):
    t = _track()
    kw = dict(joints=t.joints, names=t.names, frames=t.frames, centers=t.centers, confidence=t.confidence)
    kw.update(change)
    with pytest.raises(err, match=match):
        outputs.PoseTrack(**kw)


def test_arrays_are_read_only_copies():
    """The docstring's promise: the arrays are copied and read-only (expected_error included)."""
    rng = np.random.default_rng(3)
    src = dict(joints=rng.uniform(-1, 1, (4, 2, 3)), frames=np.array([0, 2, 3, 7]), centers=rng.uniform(-1, 1, (4, 3)),
               confidence=rng.uniform(0, 1, (4, 2)), expected_error=rng.uniform(0, 50, (4, 2)))  # fmt: skip
    keep = {k: v.copy() for k, v in src.items()}
    t = outputs.PoseTrack(names=("a", "b"), **src)
    for name in src:
        arr = getattr(t, name)
        assert not arr.flags.writeable, name
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 0
        assert not np.shares_memory(arr, src[name]), name
        src[name][0] = 99  # the caller's array changing later does not change the track
        np.testing.assert_array_equal(arr, keep[name])
    assert t.frames.dtype == np.int64 and t.joints.dtype == np.float64


@pytest.mark.parametrize("field", ["joints", "centers", "confidence"])
def test_non_finite_is_rejected(field):
    t = _track()
    kw = dict(joints=t.joints, names=t.names, frames=t.frames, centers=t.centers, confidence=t.confidence)
    bad = np.array(kw[field], dtype=float)
    bad.reshape(-1)[3] = np.nan
    kw[field] = bad
    with pytest.raises(NonFiniteError, match=field):
        outputs.PoseTrack(**kw)


def test_bad_arguments_of_the_writers(tmp_path):
    t = _track()
    with pytest.raises(ArgumentError, match="frame_rate"):
        outputs.write_c3d(tmp_path / "a.c3d", t, frame_rate=0)
    with pytest.raises(ArgumentError, match="formats"):
        outputs.write_outputs(tmp_path, "a", t, frame_rate=25, formats=("bvh",))
    with pytest.raises(ArgumentError, match="name"):
        outputs.write_outputs(tmp_path, "../a", t, frame_rate=25)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DeepfuseError, match="bad.npz"):
        outputs.read_npz(tmp_path / "bad.npz")
    (tmp_path / "bad.csv").write_text("time,a\n1,2\n")
    with pytest.raises(DeepfuseError, match="bad.csv"):
        outputs.read_csv(tmp_path / "bad.csv")


# --- npz: the optional expected-error entry -------------------------------------------------------


def test_write_npz_optional_expected_error_entry(tmp_path):
    from deepfuse.outputs import PoseTrack, write_npz

    joints = np.arange(2 * 3 * 3, dtype=np.float64).reshape(2, 3, 3)
    base = dict(names=("a", "b", "c"), frames=np.array([0, 1]), joints=joints,
                centers=np.zeros((2, 3)), confidence=np.ones((2, 3)))  # fmt: skip
    plain, with_err = PoseTrack(**base), PoseTrack(**base, expected_error=np.full((2, 3), 7.0))
    for track, keys in ((plain, []), (with_err, ["expected_error_mm"])):
        p = write_npz(tmp_path / f"t{len(keys)}.npz", track)
        with zipfile.ZipFile(p) as z:
            names = [n.removesuffix(".npy") for n in z.namelist()]
        assert names == ["names", "frames", "joints", "centers", "confidence", *keys]
        with np.load(p) as f:
            np.testing.assert_array_equal(f["joints"], joints)
            if keys:
                np.testing.assert_array_equal(f["expected_error_mm"], np.full((2, 3), 7.0))


def test_expected_errors_survive_the_npz_and_csv_round_trips(tmp_path):
    """A track with calibrated expected errors reads back with them from the .npz and from the
    .csv (its 5th value per joint; the 4th is the confidence), also when the CSV reader is given
    the grid centres; a track without them reads back with None."""
    rng = np.random.default_rng(5)
    base = _track(n=5)
    err = rng.uniform(0.0, 80.0, base.confidence.shape)
    t = outputs.PoseTrack(base.joints, base.names, base.frames, base.centers, base.confidence, err)
    back_npz = outputs.read_npz(outputs.write_npz(tmp_path / "t.npz", t))
    np.testing.assert_array_equal(back_npz.expected_error, err)
    csv_path = outputs.write_csv(tmp_path / "t.csv", t)
    for back in (outputs.read_csv(csv_path), outputs.read_csv(csv_path, centers=t.centers)):
        assert back.expected_error is not None
        # 6 decimals in the file: within half a unit of the 6th
        np.testing.assert_allclose(back.expected_error, err, rtol=0, atol=5.01e-7)
        np.testing.assert_allclose(back.confidence, t.confidence, rtol=0, atol=5.01e-7)
        np.testing.assert_allclose(back.joints, t.joints, rtol=0, atol=5.01e-7)
    np.testing.assert_array_equal(outputs.read_csv(csv_path, centers=t.centers).centers, t.centers)
    assert outputs.read_npz(outputs.write_npz(tmp_path / "plain.npz", base)).expected_error is None
    assert outputs.read_csv(outputs.write_csv(tmp_path / "plain.csv", base)).expected_error is None


def test_one_joint_tracks_zero_errors_and_the_last_c3d_start_frame(tmp_path):
    """Edge cases at the writers' limits: a one-joint track with expected errors (its CSV has
    exactly 5 columns after ``frame``) round-trips with them; an expected error of exactly 0 mm
    is allowed; a C3D may start at frame number ``_C3D_MAX_FIRST_FRAME`` (frames[0] one less)
    but not one later."""
    t = outputs.PoseTrack(np.array([[[1.0, 2.0, 3.0]], [[4.0, 5.0, 6.0]]]), ("root",), np.array([0, 1]),
                          np.zeros((2, 3)), np.array([[0.5], [1.0]]), np.array([[0.0], [12.5]]))  # fmt: skip
    back = outputs.read_csv(outputs.write_csv(tmp_path / "one.csv", t))
    assert back.names == ("root",) and back.expected_error is not None
    np.testing.assert_array_equal(back.expected_error, [[0.0], [12.5]])
    np.testing.assert_array_equal(back.joints, t.joints)
    last = outputs._C3D_MAX_FIRST_FRAME - 1
    ok = outputs.PoseTrack(t.joints, t.names, np.array([last, last + 1]), t.centers, t.confidence)
    outputs.write_c3d(tmp_path / "ok.c3d", ok, frame_rate=50.0)
    late = outputs.PoseTrack(t.joints, t.names, np.array([last + 1, last + 2]), t.centers, t.confidence)
    with pytest.raises(ArgumentError, match=r"frames: a C3D file's frame numbers start at frames\[0\] \+ 1"):
        outputs.write_c3d(tmp_path / "late.c3d", late, frame_rate=50.0)
    assert not (tmp_path / "late.c3d").exists()
