"""Bad input to :mod:`deepfuse.outputs` found by fuzzing: C3D's limits (16-bit frame numbers, 255
markers, 32-bit floats) are checked before any file is written, :func:`write_outputs` writes
nothing when one of its files cannot be written, the readers report malformed files as a
:class:`FormatError` naming the file (never a raw c3d, csv, numpy or codec error, never a
silently truncated frame number), and wrong Python types are DTypeErrors naming the argument."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from deepfuse import outputs
from deepfuse.errors import ArgumentError, DTypeError, FormatError
from deepfuse.skeleton import TC_JOINTS


def _track(frames=(0, 1, 2), nj=2, joints=None, names=None):
    n = len(frames)
    j = np.arange(n * nj * 3, dtype=float).reshape(n, nj, 3) if joints is None else joints
    names = tuple(f"j{i}" for i in range(nj)) if names is None else names
    return outputs.PoseTrack(j, names, list(frames), np.zeros((n, 3)), np.full((n, nj), 0.5))


# --------------------------------------------------------------------------------------------------
# C3D limits (A2, D5)
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("first", [65535, 70000, 2**31, 2**40])
def test_c3d_frame_numbers_past_16_bits_are_refused_before_writing(tmp_path, first):
    """The c3d package stored frame numbers from 65536 on wrongly (a phantom frame, a wrong
    first frame, an unreadable file or a raw struct.error): refused up front instead."""
    with pytest.raises(ArgumentError, match=r"frames: .*65535.*" + str(first)):
        outputs.write_c3d(tmp_path / "f.c3d", _track([first, first + 1]), 60.0)
    assert list(tmp_path.iterdir()) == []


def test_the_last_c3d_frame_number_within_16_bits_round_trips(tmp_path):
    path = outputs.write_c3d(tmp_path / "f.c3d", _track([65533, 65534]), 60.0)
    labels, pts, rate, first = outputs.read_c3d(path)
    assert first == 65534 and pts.shape == (2, 2, 3) and rate == 60.0


def test_a_long_track_from_frame_0_is_still_written(tmp_path):
    """More than 65535 frames (18 min at 60 Hz) from frame 0 are fine: only the first frame
    number is limited."""
    n = 70000
    tr = _track(range(n), nj=1, joints=np.zeros((n, 1, 3)))
    _, pts, _, first = outputs.read_c3d(outputs.write_c3d(tmp_path / "long.c3d", tr, 60.0))
    assert first == 1 and pts.shape == (n, 1, 3)


@pytest.mark.parametrize("nj", [0, 256])
def test_c3d_marker_count_is_1_to_255(tmp_path, nj):
    with pytest.raises(ArgumentError, match=rf"names: .*1 to 255 markers.*{nj} joints"):
        outputs.write_c3d(tmp_path / "f.c3d", _track(nj=nj, joints=np.zeros((3, nj, 3))), 60.0)
    assert list(tmp_path.iterdir()) == []
    outputs.write_c3d(tmp_path / "ok.c3d", _track(nj=255, joints=np.zeros((3, 255, 3))), 60.0)


def test_c3d_labels_are_at_most_255_characters(tmp_path):
    with pytest.raises(ArgumentError, match="names: .*255 characters"):
        outputs.write_c3d(tmp_path / "f.c3d", _track(nj=1, names=("a" * 256,)), 60.0)
    assert list(tmp_path.iterdir()) == []
    assert outputs.read_c3d(outputs.write_c3d(tmp_path / "ok.c3d", _track(nj=1, names=("a" * 255,)), 60.0))[0] == (
        "a" * 255,
    )


def test_coordinates_beyond_float32_are_refused_not_zeroed(tmp_path):
    j = np.zeros((3, 2, 3))
    j[1, 1, 2] = 1e39
    with pytest.raises(ArgumentError, match=r"joints: 1e\+39 mm at index \(1, 1, 2\) is beyond the 32-bit float range"):
        outputs.write_c3d(tmp_path / "f.c3d", _track(joints=j), 60.0)
    assert list(tmp_path.iterdir()) == []
    j[1, 1, 2] = 3.0e38  # the largest magnitudes float32 holds are kept
    _, pts, _, _ = outputs.read_c3d(outputs.write_c3d(tmp_path / "ok.c3d", _track(joints=j), 60.0))
    assert pts[1, 1, 2] == pytest.approx(3.0e38, rel=1e-6)


@pytest.mark.parametrize("rate", ["x", None, 1e300, 1e-300, -1.0, float("nan"), float("inf"), 0.0])
def test_bad_c3d_frame_rates_are_argument_errors(tmp_path, rate):
    with pytest.raises(ArgumentError, match="frame_rate: expected a positive number of Hz"):
        outputs.write_c3d(tmp_path / "f.c3d", _track(), rate)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("writer", ["npz", "csv", "c3d", "outputs"])
def test_a_track_that_is_not_a_pose_track_is_a_dtype_error(tmp_path, writer):
    with pytest.raises(DTypeError, match="track: expected a deepfuse.outputs.PoseTrack, got NoneType"):
        if writer == "outputs":
            outputs.write_outputs(tmp_path, "a", None, frame_rate=60.0)
        elif writer == "c3d":
            outputs.write_c3d(tmp_path / "a.c3d", None, 60.0)
        else:
            getattr(outputs, f"write_{writer}")(tmp_path / f"a.{writer}", None)
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------
# write_outputs writes all or nothing (B1)
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "case, match",
    [
        ("rate", "frame_rate"),
        ("joints256", "255 markers"),
        ("joints0", "255 markers"),
        ("frame2**32", "frames: "),
        ("float32", "32-bit float"),
        ("empty", "at least one frame"),
    ],
)
def test_write_outputs_checks_the_c3d_before_writing_any_file(tmp_path, case, match):
    rate = -1.0 if case == "rate" else 60.0
    tr = {
        "rate": lambda: _track(),
        "joints256": lambda: _track(nj=256, joints=np.zeros((3, 256, 3))),
        "joints0": lambda: _track(nj=0, joints=np.zeros((3, 0, 3))),
        "frame2**32": lambda: _track([2**32, 2**32 + 1]),
        "float32": lambda: _track(joints=np.full((3, 2, 3), 1e39)),
        "empty": lambda: _track([], joints=np.zeros((0, 2, 3))),
    }[case]()
    with pytest.raises(ArgumentError, match=match):
        outputs.write_outputs(tmp_path / "o", "rb", tr, frame_rate=rate)
    assert not (tmp_path / "o").exists() or list((tmp_path / "o").iterdir()) == []


def test_write_outputs_without_c3d_does_not_need_a_frame_rate(tmp_path):
    """The frame rate and C3D's limits only matter when a C3D file is written."""
    paths = outputs.write_outputs(tmp_path, "a", _track([70000, 70001]), frame_rate=-1, formats=("npz", "csv"))
    assert sorted(paths) == ["csv", "npz"]
    assert outputs.read_npz(paths["npz"]).frames.tolist() == [70000, 70001]


def test_write_outputs_refuses_formats_that_are_not_a_collection(tmp_path):
    with pytest.raises(ArgumentError, match="formats: expected a non-empty subset"):
        outputs.write_outputs(tmp_path, "a", _track(), frame_rate=60.0, formats=None)


# --------------------------------------------------------------------------------------------------
# Readers (A3, C5, D5)
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("value", "line"), [("0.9", 2), ("1.5", 3), ("-0.5", 3), ("nan", 2), ("1e300", 3)])
def test_read_csv_refuses_fractional_frame_numbers_naming_the_line(tmp_path, value, line):
    rows = ["0", "1"]
    rows[line - 2] = value
    path = tmp_path / "f.csv"
    path.write_text("frame,a_x,a_y,a_z,a_conf\n" + "".join(f"{r},1,2,3,.5\n" for r in rows))
    with pytest.raises(FormatError, match=rf"f\.csv:{line}: frame: expected an integer frame number, got"):
        outputs.read_csv(path)


@pytest.mark.parametrize(
    ("rows", "match"),
    [
        ("0,1,2,3,.5\n0,1,2,3,.5\n", r"f\.csv:3: frame: 0 does not follow 0"),
        ("-1,1,2,3,.5\n", r"f\.csv:2: frame: -1 is negative"),
        ("0,nan,2,3,.5\n", r"f\.csv: joints: .*non-finite"),
        ("0,1,2,3,1.5\n", r"f\.csv: confidence"),
        ("0,1,2,3,.5\n1,1,2,3\n", r"f\.csv:3: expected 5 fields, got 4"),
        ("0,1,2,x,.5\n", r"f\.csv:2: bad value"),
    ],
)
def test_read_csv_names_the_file_and_line_of_a_bad_value(tmp_path, rows, match):
    path = tmp_path / "f.csv"
    path.write_text("frame,a_x,a_y,a_z,a_conf\n" + rows)
    with pytest.raises(FormatError, match=match):
        outputs.read_csv(path)


def test_read_csv_keeps_the_callers_centers_errors_as_they_are(tmp_path):
    path = tmp_path / "f.csv"
    path.write_text("frame,a_x,a_y,a_z,a_conf\n0,1,2,3,.5\n")
    assert outputs.read_csv(path).frames.tolist() == [0]
    # the caller's own argument is not the file's fault
    with pytest.raises(ValueError, match="centers") as exc:
        outputs.read_csv(path, centers=np.zeros((2, 3)))
    assert not isinstance(exc.value, FormatError)


def test_read_csv_on_binary_or_huge_fields_is_a_format_error(tmp_path):
    path = tmp_path / "bin.csv"
    path.write_bytes(b"frame,a_x,a_y,a_z,a_conf\n0,1,2,3,\xff\xfe\n")
    with pytest.raises(FormatError, match=r"bin\.csv: not UTF-8 text"):
        outputs.read_csv(path)
    path = tmp_path / "wide.csv"
    path.write_text("frame,a_x,a_y,a_z,a_conf\n0,1,2,3," + "9" * 200_000 + "\n")
    with pytest.raises(FormatError, match=r"wide\.csv:2: not a readable CSV"):
        outputs.read_csv(path)


def test_read_npz_on_a_npy_or_bad_names_is_a_format_error(tmp_path):
    npy = tmp_path / "x.npy"
    np.save(npy, np.zeros(3))
    with pytest.raises(FormatError, match=r"x\.npy: not an \.npz archive"):
        outputs.read_npz(npy)
    tr = _track()
    base = {"frames": tr.frames, "joints": tr.joints, "centers": tr.centers, "confidence": tr.confidence}
    for names in (np.array(5), np.array("ab"), np.array([1, 2])):
        np.savez(tmp_path / "n.npz", names=names, **base)
        with pytest.raises(FormatError, match=r"n\.npz: names: expected a 1-D array of joint name strings"):
            outputs.read_npz(tmp_path / "n.npz")
    np.savez(tmp_path / "s.npz", **{**base, "names": np.array(["a", "b", "c"])})
    with pytest.raises(FormatError, match=r"s\.npz: names: 3 joint names for 2 joints"):
        outputs.read_npz(tmp_path / "s.npz")
    np.savez(tmp_path / "o.npz", **{**base, "names": np.array(tr.names), "frames": np.array([2, 1, 3])})
    with pytest.raises(FormatError, match=r"o\.npz: frames: .*strictly increasing"):
        outputs.read_npz(tmp_path / "o.npz")
    np.savez(tmp_path / "c.npz", **{**base, "names": np.array(tr.names), "frames": tr.frames + 0.5j})
    with pytest.raises(FormatError, match=r"c\.npz: frames: expected integer frame indices"):
        outputs.read_npz(tmp_path / "c.npz")


def test_pose_track_rejects_wrong_types_naming_the_argument():
    j = np.zeros((2, 2, 3))
    args = (np.zeros((2, 3)), np.full((2, 2), 0.5))
    with pytest.raises(DTypeError, match="names: expected a sequence of 2 joint names, got NoneType"):
        outputs.PoseTrack(j, None, [0, 1], *args)
    with pytest.raises(DTypeError, match="names: expected a sequence of 2 joint names, got str"):
        outputs.PoseTrack(j, "ab", [0, 1], *args)
    for frames in (np.array([0, 1]) + 1j, np.array(["0", "1"]), np.array([0, 1], dtype=object), [True, False]):
        with pytest.raises(DTypeError, match="frames: expected integer frame indices"):
            outputs.PoseTrack(j, ("a", "b"), frames, *args)
    with pytest.raises(ArgumentError, match="frames: .*int64"):
        outputs.PoseTrack(j, ("a", "b"), [0.0, 1e300], *args)
    with pytest.raises(ArgumentError, match="frames: .*int64"):
        outputs.PoseTrack(j, ("a", "b"), [-1e300, 0.0], *args)
    with pytest.raises(ArgumentError, match="frames: .*int64"):
        outputs.PoseTrack(j, ("a", "b"), np.array([0, 2**63], dtype=np.uint64), *args)
    assert outputs.PoseTrack(j, ["a", "b"], np.array([0.0, 5.0]), *args).frames.tolist() == [0, 5]


def _c3d_bytes(tmp_path):
    nj = len(TC_JOINTS)
    rng = np.random.default_rng(0)
    tr = outputs.PoseTrack(rng.uniform(-3000, 3000, (3, nj, 3)), TC_JOINTS, [0, 1, 2], np.zeros((3, 3)),
                           np.full((3, nj), 0.5))  # fmt: skip
    return outputs.write_c3d(tmp_path / "t.c3d", tr, 60.0).read_bytes()


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize(("offset", "value"), [(514, 0), (515, 0), (0, 0)])
def test_read_c3d_on_corrupted_headers_is_a_format_error(tmp_path, offset, value):
    b = bytearray(_c3d_bytes(tmp_path))
    b[offset] = value
    (tmp_path / "bad.c3d").write_bytes(bytes(b))
    with pytest.raises(FormatError, match=r"bad\.c3d: not a readable C3D file"):
        outputs.read_c3d(tmp_path / "bad.c3d")


def test_read_c3d_on_random_byte_flips_reads_or_is_a_format_error(tmp_path):
    """Fuzzing found 90 of 1500 flipped files escaping as TypeError, OverflowError, ...;
    here 300 seeded flips of the header and parameter blocks."""
    good = _c3d_bytes(tmp_path)
    rng = np.random.default_rng(1)
    path = tmp_path / "flip.c3d"
    for _ in range(300):
        b = bytearray(good)
        for i in rng.integers(0, 1536, size=int(rng.integers(1, 4))):
            b[int(i)] = int(rng.integers(0, 256))
        path.write_bytes(bytes(b))
        try:
            with np.errstate(all="ignore"), warnings.catch_warnings():
                warnings.simplefilter("ignore")
                outputs.read_c3d(path)
        except FormatError as exc:
            assert "flip.c3d" in str(exc)


# --- fuzz audit: readers take paths only; PoseTrack refuses junk with the library's errors ------


@pytest.mark.parametrize(("reader", "what"), [(outputs.read_npz, ".npz pose file"), (outputs.read_csv, "CSV pose file"),
                                              (outputs.read_c3d, "C3D file")])  # fmt: skip
def test_readers_take_no_file_descriptor_and_name_a_missing_file(tmp_path, reader, what, capsys):
    """An int or bool was taken for a file descriptor (``True``: stdout read, then closed);
    a missing file or a folder raised the builtin FileNotFoundError / IsADirectoryError."""
    import os

    from deepfuse.errors import MissingInputError

    fd = os.open(__file__, os.O_RDONLY)
    try:
        for bad in (fd, True, False, None):
            with pytest.raises(DTypeError, match=r"^path: expected a file path \(str or os.PathLike\), got "):
                reader(bad)
        os.fstat(fd)  # still open: not read, not closed
    finally:
        os.close(fd)
    print("stdout alive")
    assert capsys.readouterr().out == "stdout alive\n"
    with pytest.raises(MissingInputError) as exc:
        reader(tmp_path / "nope")
    assert str(exc.value) == f"path: {tmp_path / 'nope'}: no such {what}" and isinstance(exc.value, FileNotFoundError)
    with pytest.raises(MissingInputError, match=rf"^path: .*: a folder, not a {what}$"):
        reader(tmp_path)


def test_pose_track_refuses_junk_with_library_errors():
    """A 0-d ``names`` array raised TypeError, ragged ``frames`` ValueError, a tensor that
    requires grad (as frames) RuntimeError."""
    torch = pytest.importorskip("torch")
    j, names = np.zeros((2, 3, 3)), ("a", "b", "c")
    c, q = np.zeros((2, 3)), np.ones((2, 3))
    with pytest.raises(DTypeError, match=r"^names: expected a sequence of 3 joint names, got ndarray$"):
        outputs.PoseTrack(j, np.array("x"), [0, 1], c, q)
    with pytest.raises(DTypeError, match=r"^frames: cannot be converted to an array of frame indices \("):
        outputs.PoseTrack(j, names, [[0], [1, 2]], c, q)
    with pytest.raises(
        DTypeError, match=r"^frames: cannot be converted to an array of frame indices \(.*requires grad"
    ):
        outputs.PoseTrack(j, names, torch.arange(2.0, requires_grad=True), c, q)
    with pytest.raises(DTypeError, match=r"^joints: cannot be converted to a numeric array \(.*requires grad"):
        outputs.PoseTrack(torch.zeros((2, 3, 3), requires_grad=True), names, [0, 1], c, q)
    t = outputs.PoseTrack(j, np.array(names), torch.arange(2), c, q)  # 1-d arrays and plain tensors still work
    assert t.names == names and t.frames.tolist() == [0, 1]
