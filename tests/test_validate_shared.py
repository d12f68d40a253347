"""The argument checks shared through ``deepfuse._validate`` and ``deepfuse._atomic.check_target``.

``as_bool``, ``as_int_array`` (formerly private to ``h36m_protocols``), ``as_name`` (formerly
``skeleton._text``) and ``SAFE_NORM_RANGE`` (formerly ``_validate._SAFE_NORM``): good and bad
inputs, the error class and that the message names the argument, directly and through the
public functions that use them. ``confidence`` and ``calibrate`` check their output paths with
``check_target`` itself (``confidence._file_path`` was a wrapper of it): the same messages.
References are hand-computed values.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from deepfuse import calibrate, h36m_protocols, skeleton
from deepfuse import confidence as cf
from deepfuse._atomic import check_target
from deepfuse._validate import SAFE_NORM_RANGE, as_bool, as_int_array, as_name, stable_norm
from deepfuse.errors import ArgumentError, DeepfuseError, DTypeError, NonFiniteError

# --- as_bool ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("value", "want"),
    [(True, True), (False, False), (np.bool_(True), True), (1, True), (0, False), (1.0, True),
     (np.int64(0), False), (np.array(1), True), (np.float32(0.0), False)],
)  # fmt: skip
def test_as_bool_takes_bools_and_integral_zero_or_one(value, want):
    got = as_bool(value, "flag")
    assert type(got) is bool and got is want


@pytest.mark.parametrize("bad", [2, -1, 0.5, "yes", "True", None, np.array([1]), float("nan"), 1j, [True]])
def test_as_bool_names_the_argument(bad):
    with pytest.raises(ArgumentError) as info:
        as_bool(bad, "my_flag")
    assert isinstance(info.value, (DeepfuseError, ValueError))
    assert str(info.value) == f"my_flag: expected True or False, got {bad!r}"


def test_protocol_flags_use_as_bool():
    for name in ("root_relative", "exclude_damaged"):
        with pytest.raises(ArgumentError, match=f"^{name}: expected True or False, got 'yes'$"):
            h36m_protocols.protocol_table(None, None, None, None, None, 1, **{name: "yes"})


# --- as_name ------------------------------------------------------------------------------------


def test_as_name_returns_strings_unchanged():
    for s in ("Walking 1", "", np.str_("S11")):
        assert as_name(s, "name") is s


@pytest.mark.parametrize("bad", [3, None, b"walk", 1.5, ["a"], np.array("a", dtype=object)])
def test_as_name_names_the_argument(bad):
    with pytest.raises(ArgumentError) as info:
        as_name(bad, "sequence")
    assert str(info.value) == f"sequence: expected a name (str), got {bad!r}"


def test_skeleton_names_use_as_name():
    assert skeleton.action_key("Walk_Dog") == "walkdog" and skeleton.action_of("Photo 1") == "TakingPhoto"
    with pytest.raises(ArgumentError, match=r"^name: expected a name \(str\), got 3$"):
        skeleton.action_key(3)
    with pytest.raises(ArgumentError, match=r"^sequence: expected a name \(str\), got None$"):
        skeleton.action_of(None)
    with pytest.raises(ArgumentError, match=r"^name: expected a name \(str\), got b'x'$"):
        skeleton.natural_key(b"x")


# --- as_int_array -------------------------------------------------------------------------------


def test_as_int_array_flattens_integral_values_to_int64():
    for value, want in [([3, 1, 2], [3, 1, 2]), ([[1.0, 2.0], [0.0, 7.0]], [1, 2, 0, 7]),
                        (np.array([5, 250], dtype=np.uint8), [5, 250]), (4, [4]), (2.0**62, [2**62])]:  # fmt: skip
        got = as_int_array(value, "x")
        assert got.dtype == np.int64 and got.ndim == 1
        assert got.tolist() == want
    assert as_int_array([], "x").shape == (0,)
    assert as_int_array([-3, 0], "x", minimum=-5).tolist() == [-3, 0]


@pytest.mark.parametrize(
    ("bad", "cls", "message"),
    [
        ([True, False], DTypeError, "frames: expected integers, got a bool array"),
        ([1 + 1j], DTypeError, "frames: expected a real numeric array, got complex dtype complex128"),
        (["a"], DTypeError, "frames: expected a real numeric array, got dtype <U1"),
        ([[1], [1, 2]], DTypeError, "frames: cannot be converted to a numeric array"),
        ([0.0, np.nan], NonFiniteError, "frames: holds a non-finite value at index (1,)"),
        ([[0.0, 1.0], [2.5, 3.0]], ArgumentError, "frames[2]: expected an integer, got 2.5"),
        ([2.0**63], ArgumentError, "frames: values beyond the int64 range (9.223372036854776e+18 .."),
        ([-(2.0**64)], ArgumentError, "frames: values beyond the int64 range (-1.8446744073709552e+19 .."),
        (np.array([2**63], dtype=np.uint64), ArgumentError, "frames: values beyond the int64 range"),
        ([[4, 0], [-1, 2]], ArgumentError, "frames[2]: expected an integer >= 0, got -1"),
    ],
)
def test_as_int_array_names_the_argument(bad, cls, message):
    with pytest.raises(cls) as info:
        as_int_array(bad, "frames")
    assert isinstance(info.value, DeepfuseError)
    assert str(info.value).startswith(message)


def test_as_int_array_minimum_is_named():
    with pytest.raises(ArgumentError, match=r"^n\[1\]: expected an integer >= 1, got 0$"):
        as_int_array([3, 0], "n", minimum=1)


def test_split_frames_use_as_int_array():
    # S11 is protocol 1's test subject: every 64th frame, counted from 0
    keep = h36m_protocols.split_frame_mask("p1_test", [11, 11, 11], [0.0, 64, 65], 100)
    assert keep.tolist() == [True, True, False]
    with pytest.raises(ArgumentError, match=r"^frames\[1\]: expected an integer, got 1\.5$"):
        h36m_protocols.split_frame_mask("p1_test", [11, 11], [0, 1.5], 100)
    with pytest.raises(DTypeError, match="^num_frames: expected integers, got a bool array$"):
        h36m_protocols.split_frame_mask("p1_test", [11], [0], True)
    with pytest.raises(ArgumentError, match=r"^subjects\[0\]: expected an integer >= 0, got -11$"):
        h36m_protocols.split_frame_mask("p1_test", [-11], [0], 100)


# --- SAFE_NORM_RANGE ----------------------------------------------------------------------------


def test_safe_norm_range_bounds_the_exact_numpy_path():
    assert SAFE_NORM_RANGE == (1e-150, 1e150)
    lo, hi = SAFE_NORM_RANGE
    x = np.array([[lo, 0.0, 0.0], [hi, 0.0, 0.0], [3.0, 4.0, 12.0]])
    np.testing.assert_array_equal(stable_norm(x), np.linalg.norm(x, axis=-1))  # [lo, hi, 13]
    # outside it the rows are scaled first: 3-4-5 triangles far beyond float64's squares
    np.testing.assert_allclose(stable_norm(np.array([[3e200, 4e200, 0], [3e-200, 0, 4e-200]])), [5e200, 5e-200])


def test_skeleton_scaling_uses_safe_norm_range():
    j = np.zeros((1, len(skeleton.TC_JOINTS), 3))
    j[0, 1] = [3e200, 0.0, -4e200]  # outside the range: divided by the largest |component|
    np.testing.assert_array_equal(skeleton._bone_vectors(j, 0, 1), [[0.75, 0.0, -1.0]])
    j[0, 1] = [3e-160, 4e-160, 0.0]
    np.testing.assert_array_equal(skeleton._bone_vectors(j, 0, 1), [[0.75, 1.0, 0.0]])
    j[0, 1] = [3.0, -4.0, 0.0]  # inside: as it is
    np.testing.assert_array_equal(skeleton._bone_vectors(j, 0, 1), [[3.0, -4.0, 0.0]])
    assert skeleton._norm(np.array([3.0, 4.0, 12.0])) == 13.0
    with np.errstate(over="ignore"):  # np.linalg.norm's own try overflows before the scaled one
        assert skeleton._norm(np.array([3e200, 4e200, 0.0])) == pytest.approx(5e200, rel=1e-15)
    assert skeleton._norm(np.array([0.0, 3e-200, 4e-200])) == pytest.approx(5e-200, rel=1e-15)


# --- output paths: check_target itself ----------------------------------------------------------


def _message(fn, *args, **kw) -> str:
    with pytest.raises(DeepfuseError) as info:
        fn(*args, **kw)
    return f"{type(info.value).__name__}: {info.value}"


def test_confidence_plots_check_the_path_with_check_target(tmp_path):
    assert not hasattr(cf, "_file_path")  # one path check, not a wrapper per module
    (tmp_path / "f").write_text("x")
    c, e = np.array([0.1, 0.9]), np.array([3.0, 1.0])
    for bad in (tmp_path, tmp_path / "f" / "x.png", None, str(tmp_path / "a\x00.png")):
        want = _message(check_target, bad)
        assert want.split(": ", 2)[1] == "path"  # the message names the argument
        assert _message(cf.plot_confidence_vs_error, c, e, bad) == want
        assert _message(cf.plot_expected_error, c, e, bad) == want


def test_calibrate_checks_out_and_weights_with_check_target(tmp_path):
    (tmp_path / "f").write_text("x")
    below_a_file = tmp_path / "f" / "w.safetensors"
    want = _message(check_target, tmp_path, "out", writable=True)
    assert want == f"OutputPathError: out: {tmp_path} is a folder, not a file"
    assert _message(calibrate.calibrate_weights, tmp_path / "w.safetensors", tmp_path, out=tmp_path) == want
    want = f"OutputPathError: weights: {tmp_path / 'f'} is a file, not a folder"
    assert _message(calibrate.calibrate_weights, below_a_file, tmp_path) == want  # out=None: weights is replaced
    assert _message(check_target, below_a_file, "weights", writable=True) == want
    assert re.fullmatch(r"OutputPathError: out: .* is a file, not a folder",
                        _message(calibrate.calibrate_weights, tmp_path / "w.safetensors", tmp_path, out=below_a_file))  # fmt: skip


# ------------------------------------------------------------------------------------------------
# as_path: the one check of a path argument's type
# ------------------------------------------------------------------------------------------------


def test_as_path_takes_str_and_pathlike_and_names_the_argument(tmp_path):
    from pathlib import Path

    from deepfuse._validate import as_path

    assert as_path("a/b.txt", "out") == Path("a/b.txt")
    assert as_path(tmp_path, "root", "folder") == tmp_path
    for bad, cls in ((None, "NoneType"), (3, "int"), (b"x", "bytes"), (["a"], "list")):
        with pytest.raises(DTypeError, match=rf"^out: expected a file path \(str or os.PathLike\), got {cls}$"):
            as_path(bad, "out")
    with pytest.raises(DTypeError, match=r"^root: expected a folder path"):
        as_path(None, "root", "folder")
    with pytest.raises(ArgumentError, match=r"^root: a folder path cannot hold a NUL character"):
        as_path("a\x00b", "root", "folder")


@pytest.mark.parametrize("bad", [None, 3.5, b"capture"])
def test_dataset_readers_name_a_root_that_is_no_path(bad):
    """TotalCapture / H36M roots used to fail in pathlib with a bare TypeError."""
    from deepfuse.data import TotalCapture
    from deepfuse.data.h36m import H36M
    from deepfuse.data.totalcapture import TCSequence

    with pytest.raises(DTypeError, match=r"^root: expected a folder path"):
        TotalCapture(bad)
    with pytest.raises(DTypeError, match=r"^root: expected a folder path"):
        H36M(bad)
    with pytest.raises(DTypeError, match=r"^root: expected a folder path"):
        TCSequence(bad, 1, "walking1", [])


def test_tc_sequence_missing_camera_policy_is_an_argument_error(tmp_path):
    from deepfuse.data.totalcapture import TCSequence

    with pytest.raises(ArgumentError, match=r"^missing_camera: expected one of \('error', 'mask'\), got 'skip'"):
        TCSequence(tmp_path, 1, "walking1", [], missing_camera="skip")


def test_shared_checks_at_their_bounds():
    """The shared argument checks at exactly their bounds (each is inclusive or strict as its
    message says): integers in low..high, positive floats > 0, thresholds in [0, 1], and a repr
    of exactly ``limit`` characters kept whole."""
    from deepfuse import _validate as V

    assert V.check_int(3, "n", 3, 7) == 3 and V.check_int(7, "n", 3, 7) == 7
    for bad in (2, 8):
        with pytest.raises(ArgumentError, match=r"^n: expected an integer in 3\.\.7, got " + str(bad)):
            V.check_int(bad, "n", 3, 7)
    assert V.as_finite_float(5e-324, "s", positive=True) == 5e-324
    with pytest.raises(ArgumentError, match=r"^s: expected a positive finite number, got 0\.0"):
        V.as_finite_float(0.0, "s", positive=True)
    assert V.as_finite_float(0.0, "s") == 0.0
    assert V.check_threshold(0.0) == 0.0 and V.check_threshold(1.0) == 1.0
    for bad in (-5e-324, 1.0000000000000002):
        with pytest.raises(ArgumentError, match=r"^threshold: expected a float in \[0, 1\]"):
            V.check_threshold(bad)
    assert V.short_repr("a" * 8, limit=10) == "'aaaaaaaa'"  # 10 characters: whole
    assert V.short_repr("a" * 9, limit=10) == "'aaaa[...]"  # 11: cut to 10
