"""Edge cases of deepfuse.sample's public API (Sample, partial_flags, InputSpec.grid): wrong
types and values raise a DeepfuseError naming the argument instead of being silently cast or
failing inside int() / float() / len(); the valid values every data source passes keep their
exact field values."""

from __future__ import annotations

import math

import numpy as np
import pytest

import deepfuse as df
from deepfuse.errors import ArgumentError, DeepfuseError, DTypeError, NonFiniteError, ShapeError
from deepfuse.sample import InputSpec, Sample, partial_flags


def _cam(name: str = "c") -> df.Camera:
    """A pinhole at the world origin looking down +z (R = I, t = 0): a point (x, y, z) lands on
    pixel (10 x / z + 3.5, 10 y / z + 3.5) of an 8 x 8 image."""
    return df.Camera([[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]], np.eye(3), [0, 0, 0.0], image_size=(8, 8), name=name)


# Joints 3 m in front of the camera: (0, 0) lands on pixel (3.5, 3.5), inside the image;
# x = 3000 on pixel (13.5, 3.5), outside it (hand-computed from _cam's intrinsics).
INSIDE = np.array([[0.0, 0, 3000], [0, 0, 3000]])
OUTSIDE = np.array([[0.0, 0, 3000], [3000, 0, 3000]])


# ------------------------------------------------------------------------------------------------
# Sample.frame
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [1.7, -0.5, float("nan"), float("inf"), np.float64(2.5), np.array(3.25)])
def test_sample_frame_refuses_fractions(bad):
    with pytest.raises(ArgumentError, match=r"Sample\.frame"):
        Sample(1, "w", bad)


@pytest.mark.parametrize("bad", [None, "3", b"3", True, np.bool_(False), 1j, [3], np.array([3]), object()])
def test_sample_frame_refuses_non_numbers(bad):
    with pytest.raises(DTypeError, match=r"Sample\.frame"):
        Sample(1, "w", bad)


@pytest.mark.parametrize(
    ("frame", "want"), [(7, 7), (np.int64(7), 7), (np.int32(5), 5), (np.uint16(9), 9), (2.0, 2), (np.array(4), 4)]
)
def test_sample_frame_takes_integers(frame, want):
    s = Sample(1, "w", frame)
    assert s.frame == want and type(s.frame) is int
    assert s.replace().frame == want


# ------------------------------------------------------------------------------------------------
# Sample.partial / Sample.seen
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("field", ["partial", "seen"])
@pytest.mark.parametrize("bad", ["no", "yes", "", 2, -1, 0.5, float("nan"), [True], np.array([True, False]), 1j])
def test_sample_flags_refuse_non_bools(field, bad):
    with pytest.raises(ArgumentError, match=rf"Sample\.{field}"):
        Sample(1, "w", 0, **{field: bad})


@pytest.mark.parametrize("field", ["partial", "seen"])
@pytest.mark.parametrize(
    ("value", "want"),
    [(True, True), (False, False), (np.bool_(True), True), (np.bool_(False), False), (1, True), (0, False),
     (np.array(True), True), (np.int64(0), False), (None, None)],
)  # fmt: skip
def test_sample_flags_take_bools(field, value, want):
    v = getattr(Sample(1, "w", 0, **{field: value}), field)
    assert v is want  # a Python bool (or None), not a numpy one


# ------------------------------------------------------------------------------------------------
# Sample.yaw
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -math.inf, np.float32("nan")])
def test_sample_yaw_must_be_finite(bad):
    with pytest.raises(NonFiniteError, match=r"Sample\.yaw"):
        Sample(1, "w", 0, yaw=bad)


@pytest.mark.parametrize("bad", [None, "0.5", b"0.5", True, np.bool_(True), 1j, [0.5], np.array([0.5]), object()])
def test_sample_yaw_refuses_non_numbers(bad):
    with pytest.raises(DTypeError, match=r"Sample\.yaw"):
        Sample(1, "w", 0, yaw=bad)


@pytest.mark.parametrize("yaw", [0.5, -3, np.float64(0.3), np.float32(0.3), np.array(1.25)])
def test_sample_yaw_takes_real_numbers(yaw):
    s = Sample(1, "w", 0, yaw=yaw)
    assert type(s.yaw) is float and s.yaw == float(yaw)  # no reduction, no rounding


# ------------------------------------------------------------------------------------------------
# Sample.camera_mask
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("bad", "where"),
    [([0.5, 0, 2, 1], r"\[0\]: .* got 0\.5"), ([1, 0, 2], r"\[2\]: .* got 2"), (np.array([1, -1], np.int8), r"\[1\]"),
     ([1.0, float("nan")], r"\[1\]: .* got nan"), (np.array([0, 255], np.uint8), r"\[1\]: .* got 255")],
)  # fmt: skip
def test_sample_camera_mask_refuses_values_other_than_0_1(bad, where):
    with pytest.raises(ArgumentError, match=rf"Sample\.camera_mask{where}"):
        Sample(1, "w", 0, camera_mask=bad)


@pytest.mark.parametrize("bad", [["a", "b"], [1j, 0], [True, None], [[1, 0], [1]], np.array([object()])])
def test_sample_camera_mask_refuses_non_numbers(bad):
    with pytest.raises(DTypeError, match=r"Sample\.camera_mask"):
        Sample(1, "w", 0, camera_mask=bad)


@pytest.mark.parametrize(
    "mask",
    [np.array([True, False, True]), [True, False, True], [1, 0, 1], np.array([1, 0, 1], np.uint8),
     np.array([1.0, 0.0, 1.0], np.float32)],
)  # fmt: skip
def test_sample_camera_mask_takes_bools_and_0_1(mask):
    s = Sample(1, "w", 0, camera_mask=mask)
    assert s.camera_mask.dtype == np.bool_ and not s.camera_mask.flags.writeable
    assert s.camera_mask.tolist() == [True, False, True]
    np.testing.assert_array_equal(s.present, [True, False, True])


def test_sample_camera_mask_shape_is_still_checked():
    with pytest.raises(ShapeError, match=r"Sample\.camera_mask"):
        Sample(1, "w", 0, camera_mask=[[1, 0]])


# ------------------------------------------------------------------------------------------------
# Sample.cameras / Sample.mattes
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [None, 3, "cam1", b"c", object()])
def test_sample_cameras_refuse_non_cameras(bad):
    with pytest.raises(DTypeError, match=r"Sample\.cameras"):
        Sample(1, "w", 0, cameras=bad)


def test_sample_cameras_name_the_bad_entry():
    with pytest.raises(DTypeError, match=r"Sample\.cameras\[1\]: .*str"):
        Sample(1, "w", 0, cameras=[_cam(), "cam2"])


def test_sample_takes_one_camera_as_a_tuple_of_one():
    cam = _cam()
    s = Sample(1, "w", 0, cameras=cam, mattes=np.zeros((1, 8, 8), np.uint8))
    assert s.cameras == (cam,) and s.cameras[0] is cam and s.num_cameras == 1 and s.camera_names == ("c",)


def test_sample_cameras_sequences_become_the_same_tuple():
    a, b = _cam("a"), _cam("b")
    for cams in ([a, b], (a, b), iter([a, b])):
        s = Sample(1, "w", 0, cameras=cams)
        assert type(s.cameras) is tuple and len(s.cameras) == 2 and s.cameras[0] is a and s.cameras[1] is b


@pytest.mark.parametrize(
    "bad",
    [(np.zeros((8, 8)) for _ in range(2)), iter([np.zeros((8, 8))]), "ab", b"ab", {0: np.zeros((8, 8))},
     np.array(0), 3],
)  # fmt: skip
def test_sample_mattes_refuse_non_sequences(bad):
    with pytest.raises(DTypeError, match=r"Sample\.mattes"):
        Sample(1, "w", 0, mattes=bad)


def test_sample_mattes_are_kept_as_passed():
    ms = [np.zeros((8, 8), np.uint8), np.ones((8, 8), np.uint8)]
    for mattes in (ms, tuple(ms), np.stack(ms)):
        s = Sample(1, "w", 0, cameras=[_cam("a"), _cam("b")], mattes=mattes)
        assert s.mattes is mattes and s.num_cameras == 2


def test_sample_field_errors_are_deepfuse_errors():
    for kw in ({"frame": None}, {"yaw": None}, {"cameras": None}, {"mattes": (m for m in ())}):
        with pytest.raises(DeepfuseError):
            Sample(**{"subject": 1, "sequence": "w", "frame": 0, **kw})


# ------------------------------------------------------------------------------------------------
# partial_flags
# ------------------------------------------------------------------------------------------------


def test_partial_flags_hand_computed():
    cams = [_cam("a"), _cam("b")]
    assert partial_flags(INSIDE, cams).tolist() is False
    assert partial_flags(OUTSIDE, cams).tolist() is True
    assert partial_flags(np.stack([INSIDE, OUTSIDE, INSIDE]), cams).tolist() == [False, True, False]
    assert partial_flags(OUTSIDE, cams, [False, False]).tolist() is False  # no camera looked at
    assert partial_flags(OUTSIDE, cams, [0, 1]).tolist() is True


def test_partial_flags_refuses_complex_joints():
    with pytest.raises(DTypeError, match="joints: .*complex"):
        partial_flags(OUTSIDE + 1j, [_cam()])


@pytest.mark.parametrize("bad", ["abc", [[1, 2, "x"]], None, [[1, 2], [3]], np.array([[object()] * 3])])
def test_partial_flags_refuses_non_numeric_joints(bad):
    with pytest.raises(DTypeError, match="joints"):
        partial_flags(bad, [_cam()])


def test_partial_flags_takes_one_camera_as_a_list_of_one():
    cam = _cam()
    assert partial_flags(OUTSIDE, cam).tolist() is True
    assert partial_flags(INSIDE, cam).tolist() is False
    assert partial_flags(OUTSIDE, cam, [False]).tolist() is False


@pytest.mark.parametrize("bad", [None, "cams", 3, [_cam(), 5]])
def test_partial_flags_refuses_non_cameras(bad):
    with pytest.raises(DTypeError, match="cameras"):
        partial_flags(INSIDE, bad)


def test_partial_flags_present_must_be_bools_or_0_1():
    with pytest.raises(ArgumentError, match=r"present\[1\]: .* got 0\.5"):
        partial_flags(OUTSIDE, [_cam(), _cam()], [1, 0.5])
    with pytest.raises(DTypeError, match="present"):
        partial_flags(OUTSIDE, [_cam(), _cam()], ["a", "b"])
    with pytest.raises(ShapeError, match=r"present: expected shape \(2,\)"):
        partial_flags(OUTSIDE, [_cam(), _cam()], [True])


# ------------------------------------------------------------------------------------------------
# InputSpec.grid
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", [[0, 0], [0, 0, 0, 0], [[0, 0, 0], [0, 0, 0]], 0.0, []])
def test_input_spec_grid_refuses_wrong_sizes(bad):
    with pytest.raises(ShapeError, match=r"center: expected 3 coordinates"):
        InputSpec().grid(bad)


@pytest.mark.parametrize("bad", ["abc", None, [1j, 0, 0], [0, [0], 0]])
def test_input_spec_grid_refuses_non_numbers(bad):
    with pytest.raises(DTypeError, match="center"):
        InputSpec().grid(bad)


def test_input_spec_grid_refuses_non_finite_centres():
    with pytest.raises(NonFiniteError, match="center"):
        InputSpec().grid([0.0, float("nan"), 0.0])


def test_input_spec_grid_of_a_valid_centre():
    g = InputSpec(resolution=32, voxel_size=70.0).grid(np.array([1, 2, 3], np.int64), 0.5)
    assert g.center == (1.0, 2.0, 3.0) and g.yaw == 0.5 and g.resolution == 32 and g.voxel_size == 70.0
    assert InputSpec().grid((1.5, -2.0, 900.0)).center == (1.5, -2.0, 900.0)
    assert InputSpec().grid([[1.5, -2.0, 900.0]]).center == (1.5, -2.0, 900.0)  # any shape of 3 values


# --- InputSpec.grid: the centre as three floats ---------------------------------------------------


def test_input_spec_grid_centre_is_three_floats():
    grid = InputSpec(resolution=16, voxel_size=20.0).grid(np.array([[1], [2], [3]], np.int32), 0.5)
    assert grid.center == (1.0, 2.0, 3.0) and all(type(v) is float for v in grid.center)
    assert (grid.resolution, grid.voxel_size) == (16, 20.0)
