"""The contract of the numpy-facing core API (volumes, packed mattes, cameras, grids, quaternions):
what it accepts as a matte, what an empty batch gives, how its messages count, and that the
errors its docstrings name are the ones it raises.

* A floating matte must lie on [0, 1] (docs/conventions.md): every float-matte entry point
  (``multi_channel_volume`` and its batch form, ``probabilistic_visual_hull``, ``pack_matte``, the
  Estimator, the PyTorch voxeliser) refuses a 0-255 matte stored as floats with one
  :class:`ArgumentError`, and NaN / infinity with :class:`NonFiniteError`, naming the matte and
  the pixel. The accepted values are checked against the plain predicate ``0 <= v <= 1``
  (hypothesis), the volumes against tests/reference.py.
* An empty batch with a sequence of (no) grids has no resolution: ArgumentError; with one
  VoxelGrid it is ``(0, K, R, R, R)``.
* A path, None or a dict given as a matte says so (and to load the image), not "shape ()".
* Counts read "1 camera", "2 cameras"; a scalar has no index.
* Every error class a public function's docstring names is raised by a wrong call, and the class
  a wrong call raises is named in the docstring; the defaults are the documented ones, and the
  modules document parameters in one style.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import deepfuse as df
from deepfuse import geometry, quat
from deepfuse.errors import (
    ArgumentError,
    CameraError,
    DTypeError,
    GridError,
    NonFiniteError,
    QuaternionError,
    ShapeError,
)
from deepfuse.packed import check_unit_matte, foreground, pack_matte, unpack_matte
from reference import grid_centers, mcv

W, H = 16, 12


def _cam(name="c", x=0.0):
    """A camera at (x, 0, -1000) mm looking along +z at the origin, (16, 12) pixels."""
    return df.Camera([[40.0, 0, 7.5], [0, 40.0, 5.5], [0, 0, 1]], np.eye(3), [-x, 0, 1000.0], image_size=(W, H),
                     name=name)  # fmt: skip


CAMS = [_cam("a", -50.0), _cam("b"), _cam("c", 50.0)]
GRID = df.VoxelGrid(center=(0.0, 0.0, 0.0), resolution=8, voxel_size=40.0)


def _blob(value=1.0, dtype=np.float32):
    """A (12, 16) matte: ``value`` on rows 3..8, columns 4..11, 0 elsewhere."""
    m = np.zeros((H, W), dtype)
    m[3:9, 4:12] = value
    return m


# ------------------------------------------------------------------------------------------------
# float mattes on [0, 1]
# ------------------------------------------------------------------------------------------------

_RANGE = r"a floating-point matte must lie on \[0, 1\], got values in \[0, 100\] \(dtype float32\); divide a 0-255 matte by 255, or pass it as uint8"  # noqa: E501


def test_float_matte_on_0_255_is_refused_naming_the_matte():
    good = [_blob() for _ in CAMS]
    bad = _blob(100.0)
    with pytest.raises(ArgumentError, match=rf"^mattes\[2\]: {_RANGE}$"):
        df.multi_channel_volume([good[0], good[1], bad], CAMS, GRID)
    with pytest.raises(ArgumentError, match=rf"^mattes\[1\]\[2\]: {_RANGE}$"):
        df.multi_channel_volume_batch([good, [good[0], good[1], bad]], CAMS, GRID)
    with pytest.raises(ArgumentError, match=rf"^mattes\[2\]: {_RANGE}$"):  # the same check, the same words
        df.probabilistic_visual_hull([good[0], good[1], bad], CAMS, GRID)
    with pytest.raises(ArgumentError, match=rf"^matte: {_RANGE}$"):
        pack_matte(bad)
    # the same matte as uint8 or divided by 255 is fine, and both give the same volume
    as_u8 = df.multi_channel_volume([good[0], good[1], bad.astype(np.uint8)], CAMS, GRID)
    as_unit = df.multi_channel_volume([good[0], good[1], bad / np.float32(255)], CAMS, GRID)
    assert not as_u8[2].any() and not as_unit[2].any()  # 100 / 255 < 0.5: background
    assert np.array_equal(as_u8, as_unit)


def test_out_of_range_float_values_are_refused_whatever_the_side():
    for value, lo, hi in ((-0.25, "-0.25", "0"), (1.0000001, "0", "1"), (np.float32(2.0), "0", "2")):
        m = _blob(value, np.float64)
        with pytest.raises(ArgumentError, match=rf"^matte: .*got values in \[{lo}, {hi}\] \(dtype float64\)"):
            pack_matte(m)
    # float16 too, where 1.0 is 0x3C00: the next value up is refused, 1.0 itself taken
    m16 = _blob(1.0, np.float16)
    assert pack_matte(m16, margin=0).w == 8
    m16[0, 0] = np.nextafter(np.float16(1), np.float16(2))
    with pytest.raises(ArgumentError, match=r"\(dtype float16\)"):
        pack_matte(m16)


def test_non_finite_float_matte_names_the_pixel():
    m = _blob()
    m[4, 7] = np.nan
    m[5, 1] = np.inf
    with pytest.raises(NonFiniteError, match=r"^mattes\[1\]: holds NaN or infinity \(nan at row 4, column 7\)$"):
        df.multi_channel_volume([_blob(), m, _blob()], CAMS, GRID)
    m[4, 7] = 0.5
    with pytest.raises(NonFiniteError, match=r"^mattes\[1\]: holds NaN or infinity \(inf at row 5, column 1\)$"):
        df.probabilistic_visual_hull([_blob(), m, _blob()], CAMS, GRID)
    m[5, 1] = -np.inf  # below 0 and non-finite: the non-finite error
    with pytest.raises(NonFiniteError, match=r"^matte: .*-inf at row 5, column 1"):
        pack_matte(m)


def test_negative_zero_is_zero():
    """-0.0 has the sign bit set (the fast bit test fails on it), but it is 0: on [0, 1]."""
    m = _blob()
    m[m == 0] = -0.0
    assert np.signbit(m).sum() == H * W - 48
    packed = pack_matte(m, margin=0)
    assert (packed.x0, packed.y0, packed.w, packed.h) == (4, 3, 8, 6)
    at_zero = df.multi_channel_volume([m] * 3, CAMS, GRID, threshold=0.0)
    ones = df.multi_channel_volume([np.ones((H, W), np.float32)] * 3, CAMS, GRID, threshold=0.0)
    assert at_zero.any() and np.array_equal(at_zero, ones)  # -0.0 >= 0: every pixel is foreground
    half = df.multi_channel_volume([m] * 3, CAMS, GRID)
    assert half.any() and np.array_equal(half, df.multi_channel_volume([np.abs(m)] * 3, CAMS, GRID))
    pvh = df.probabilistic_visual_hull([m] * 3, CAMS, GRID)
    assert np.array_equal(pvh, df.probabilistic_visual_hull([np.abs(m)] * 3, CAMS, GRID))


def test_float_volume_matches_the_reference():
    rng = np.random.default_rng(5)
    mattes = [rng.random((H, W)).astype(np.float32) for _ in CAMS]
    vol = df.multi_channel_volume(mattes, CAMS, GRID, threshold=0.4)
    centers = grid_centers(GRID.center, GRID.yaw, GRID.resolution, GRID.voxel_size)
    ref, amb = mcv([m >= np.float32(0.4) for m in mattes], CAMS, centers)
    assert 0 < ref.sum() < ref.size
    assert not ((vol != ref) & ~amb).any() and amb.mean() < 0.05


_FLOATS = st.sampled_from([np.dtype(np.float16), np.dtype(np.float32), np.dtype(np.float64), np.dtype(">f4")])


@given(
    a=_FLOATS.flatmap(lambda dt: hnp.arrays(dt, st.tuples(st.integers(1, 5), st.integers(1, 6)))),
    step=st.integers(1, 2),
)
def test_float_check_is_the_plain_predicate(a, step):
    """Accepted iff every value satisfies ``0 <= v <= 1`` (NaN fails it), for native and
    byte-swapped dtypes and strided views; the foreground is then ``v >= t`` in float64."""
    a = a[:, ::step]
    finite = bool(np.isfinite(a).all())
    on_unit = bool(((a >= 0) & (a <= 1)).all())
    if on_unit:
        check_unit_matte(a, "m")
        for t in (0.0, 0.3, 0.5, 1.0):
            assert np.array_equal(foreground(a, t, "m"), a.astype(np.float64) >= t)
    else:
        with pytest.raises(ArgumentError if finite else NonFiniteError, match="^m: "):
            check_unit_matte(a, "m")


def test_estimator_refuses_a_float_matte_on_0_255():
    from deepfuse import skeleton
    from deepfuse.inference import Estimator, LoadedModel
    from deepfuse.model import DeepFuse, DeepFuseConfig

    torch.manual_seed(0)
    net = DeepFuse(DeepFuseConfig.small(num_cameras=2)).eval()
    spec = df.InputSpec(resolution=32, voxel_size=70.0, num_cameras=2,
                        bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())  # fmt: skip
    est = Estimator(LoadedModel(net, spec), CAMS[:2], center="previous", device="cpu", voxeliser="rust")
    with pytest.raises(ArgumentError, match=r"mattes(\[0\])?\[0\]: a floating-point matte must lie on \[0, 1\]"):
        est([_blob(255.0), _blob(255.0)], np.tile([1.0, 0, 0, 0], (13, 1)))


def test_torch_voxeliser_refuses_the_same_float_mattes():
    """The PyTorch path (the Estimator's on a GPU, ``voxeliser="torch"``) applies the rule of the
    numpy/Rust path: a 0-255 float matte is refused with the same words, NaN names the matte, and
    a valid float matte gives the reference volume."""
    from deepfuse.torch_volumes import multi_channel_volume_batch_torch, multi_channel_volume_torch

    good = [_blob() for _ in CAMS]
    bad = _blob(100.0)
    single = torch.from_numpy(np.stack([good[0], good[1], bad]))
    with pytest.raises(ArgumentError, match=rf"^mattes\[2\]: {_RANGE}$"):
        multi_channel_volume_torch(single, CAMS, GRID)
    batch = torch.from_numpy(np.stack([np.stack(good), np.stack([good[0], good[1], bad])]))
    with pytest.raises(ArgumentError, match=rf"^mattes\[1\]\[2\]: {_RANGE}$"):
        multi_channel_volume_batch_torch(batch, CAMS, GRID)
    low = batch.clone()
    low[0, 1, 0, 0] = -0.25
    with pytest.raises(ArgumentError, match=r"^mattes\[0\]\[1\]: .*got values in \[-0\.25, 1\]"):
        multi_channel_volume_batch_torch(low, CAMS, GRID)
    nan = batch.clone()
    nan[1, 0, 5, 5] = float("nan")
    with pytest.raises(NonFiniteError, match=r"^mattes\[1\]\[0\]: holds NaN or infinity \(nan at row 5, column 5\)$"):
        multi_channel_volume_batch_torch(nan, CAMS, GRID)
    vol = multi_channel_volume_torch(torch.from_numpy(np.stack(good)), CAMS, GRID).numpy()
    assert np.array_equal(vol, df.multi_channel_volume(good, CAMS, GRID))
    assert vol.any()


# ------------------------------------------------------------------------------------------------
# empty batches
# ------------------------------------------------------------------------------------------------


def test_empty_batch_without_a_grid_is_refused():
    with pytest.raises(ArgumentError, match=r"^mattes: no frames, and no grids .*pass one VoxelGrid as grids$"):
        df.multi_channel_volume_batch([], CAMS[:1], [])
    with pytest.raises(ArgumentError, match=r"^mattes: no frames"):
        df.multi_channel_volume_batch(np.zeros((0, 1, H, W), np.uint8), CAMS[:1], ())
    with pytest.raises(ArgumentError, match=r"^frames: no frames"):
        df.multi_channel_volume_packed_batch([], CAMS[:1], [])
    # one grid gives R: the (0, K, R, R, R) result
    for out in (
        df.multi_channel_volume_batch([], CAMS, GRID),
        df.multi_channel_volume_batch(np.zeros((0, 3, H, W), np.uint8), CAMS, GRID),
        df.multi_channel_volume_packed_batch([], CAMS, GRID),
    ):
        assert out.shape == (0, 3, 8, 8, 8) and out.dtype == np.uint8
    with pytest.raises(ShapeError, match=r"^grids: 1 grid for 0 frames$"):
        df.multi_channel_volume_batch([], CAMS, [GRID])


# ------------------------------------------------------------------------------------------------
# objects that are no image
# ------------------------------------------------------------------------------------------------

_PATH = type(Path("x.png")).__name__  # PosixPath here, WindowsPath there


@pytest.mark.parametrize(
    ("bad", "what"),
    [
        (Path("x.png"), f"{_PATH} (load the image first)"),
        ("x.png", "str (load the image first)"),
        (b"x.png", "bytes (load the image first)"),
        (None, "NoneType"),
        ({"matte": 1}, "dict"),
        (object(), "object"),
    ],
)
def test_a_matte_that_is_no_array_says_so(bad, what):
    msg = re.escape(f"expected an image array (H, W), got {what}")
    good = _blob()
    with pytest.raises(DTypeError, match=rf"^mattes\[0\]: {msg}$"):
        df.multi_channel_volume([bad, good, good], CAMS, GRID)
    with pytest.raises(DTypeError, match=rf"^mattes\[1\]\[2\]: {msg}$"):
        df.multi_channel_volume_batch([[good] * 3, [good, good, bad]], CAMS, GRID)
    with pytest.raises(DTypeError, match=rf"^mattes\[0\]: {msg}$"):
        df.probabilistic_visual_hull([bad, good, good], CAMS, GRID)
    with pytest.raises(DTypeError, match=rf"^matte: {msg}$"):
        pack_matte(bad)


def test_a_path_for_all_mattes_says_to_load_them():
    with pytest.raises(
        DTypeError, match=rf"^mattes: expected an array or a list of arrays, got {_PATH} \(load the images first\)$"
    ):  # noqa: E501
        df.multi_channel_volume(Path("frame.png"), CAMS, GRID)
    with pytest.raises(
        DTypeError, match=r"^mattes: expected an array or a list of frames, got str \(load the images first\)$"
    ):  # noqa: E501
        df.multi_channel_volume_batch("frames/", CAMS, GRID)
    # a number is still an array, of the wrong shape
    with pytest.raises(ShapeError, match=r"^mattes\[0\]: expected a 2-D \(H, W\) matte, got shape \(\)$"):
        df.multi_channel_volume([0.5, _blob(), _blob()], CAMS, GRID)


# ------------------------------------------------------------------------------------------------
# wording
# ------------------------------------------------------------------------------------------------


def test_counts_are_singular_for_one():
    m = _blob()
    with pytest.raises(ShapeError, match=r"^mattes: 2 mattes for 1 camera$"):
        df.multi_channel_volume([m, m], CAMS[:1], GRID)
    with pytest.raises(ShapeError, match=r"^mattes: 1 matte for 3 cameras$"):
        df.multi_channel_volume([m], CAMS, GRID)
    with pytest.raises(ShapeError, match=r"^grids: 2 grids for 1 frame$"):
        df.multi_channel_volume_batch([[m]], CAMS[:1], [GRID, GRID])
    with pytest.raises(ShapeError, match=r"^grids: 1 grid for 2 frames$"):
        df.multi_channel_volume_batch([[m], [m]], CAMS[:1], [GRID])
    p = pack_matte(m)
    with pytest.raises(ShapeError, match=r"^packed: 1 packed matte for 3 cameras$"):
        df.multi_channel_volume_packed([p], CAMS, GRID)
    with pytest.raises(ShapeError, match=r"^frames\[0\]: 2 packed mattes for 1 camera$"):
        df.multi_channel_volume_packed_batch([[p, p]], CAMS[:1], GRID)
    with pytest.raises(ShapeError, match=r"^table: expected shape \(1, 3\) for 1 bone, got \(2, 3\)$"):
        geometry.bone_directions_local(np.array([[1.0, 0, 0, 0]]), 0.0, np.eye(3)[:2])
    # no camera at all is said as such, before the mattes are counted against none
    with pytest.raises(ShapeError, match=r"^cameras: at least one camera is required$"):
        df.multi_channel_volume([m], [], GRID)


def test_a_scalar_has_no_index():
    with pytest.raises(NonFiniteError, match=r"^angle: holds a non-finite value \(nan\)$"):
        quat.from_axis_angle([1.0, 0, 0], np.nan)
    with pytest.raises(NonFiniteError, match=r"^angle: holds a non-finite value \(-inf\)$"):
        quat.from_axis_angle([1.0, 0, 0], np.array(-np.inf))
    with pytest.raises(NonFiniteError, match=r"^angle: holds a non-finite value at index \(1,\)$"):
        quat.from_axis_angle([1.0, 0, 0], [0.0, np.inf])


# ------------------------------------------------------------------------------------------------
# the documented errors
# ------------------------------------------------------------------------------------------------

_K = [[40.0, 0, 7.5], [0, 40.0, 5.5], [0, 0, 1]]
_Z = [[0.0, 0.0, 0.0]]
_UP = [[0.0, 0.0, 1.0]]
_PM = pack_matte(_blob())

# (function whose docstring is checked, wrong call, error class)
WRONG_CALLS = [
    (df.Camera, lambda: df.Camera(_K, np.eye(3), [0, 0]), ShapeError),
    (df.Camera, lambda: df.Camera(_K, np.eye(3), [0, 0, np.nan]), NonFiniteError),
    (df.Camera, lambda: df.Camera("K", np.eye(3), [0, 0, 0]), DTypeError),
    (df.Camera, lambda: df.Camera(_K, 2 * np.eye(3), [0, 0, 0]), CameraError),
    (df.Camera, lambda: df.Camera(_K, np.eye(3), [0, 0, 0], image_size=(0, 5)), CameraError),
    (df.VoxelGrid, lambda: df.VoxelGrid(resolution=1025), GridError),
    (df.VoxelGrid, lambda: df.VoxelGrid(voxel_size=0), GridError),
    (df.VoxelGrid, lambda: df.VoxelGrid(yaw="0.3"), GridError),
    (df.VoxelGrid, lambda: df.VoxelGrid(center=(0, 0)), ShapeError),
    (df.VoxelGrid, lambda: df.VoxelGrid(center=(0, 0, np.inf)), NonFiniteError),
    (df.VoxelGrid, lambda: df.VoxelGrid(center="abc"), DTypeError),
    (df.multi_channel_volume_batch, lambda: df.multi_channel_volume_batch([[_blob()]], CAMS, GRID), ShapeError),
    (df.multi_channel_volume_batch, lambda: df.multi_channel_volume_batch([[None]], CAMS[:1], GRID), DTypeError),
    (
        df.multi_channel_volume_batch,
        lambda: df.multi_channel_volume_batch([[_blob()]], CAMS[:1], GRID, 1.5),
        ArgumentError,
    ),  # fmt: skip
    (
        df.multi_channel_volume_batch,
        lambda: df.multi_channel_volume_batch([[_blob(np.nan)]], CAMS[:1], GRID),
        NonFiniteError,
    ),  # fmt: skip
    (
        df.multi_channel_volume_batch,
        lambda: df.multi_channel_volume_batch([[_blob()]] * 2, CAMS[:1], [GRID, df.VoxelGrid(resolution=4)]),
        GridError,
    ),  # fmt: skip
    (df.multi_channel_volume, lambda: df.multi_channel_volume([_blob()], CAMS[:1], "grid"), DTypeError),
    (
        df.multi_channel_volume,
        lambda: df.multi_channel_volume([_blob()], CAMS[:1], GRID, num_threads=0),
        ArgumentError,
    ),  # fmt: skip
    (df.multi_channel_volume, lambda: df.multi_channel_volume([_blob(2.0)], CAMS[:1], GRID), ArgumentError),
    (df.multi_channel_volume, lambda: df.multi_channel_volume([_blob()], CAMS[:2], GRID), ShapeError),
    (df.multi_channel_volume, lambda: df.multi_channel_volume([_blob(np.inf)], CAMS[:1], GRID), NonFiniteError),
    (
        df.multi_channel_volume_packed_batch,
        lambda: df.multi_channel_volume_packed_batch([_PM], CAMS[:1], GRID),
        DTypeError,
    ),  # fmt: skip
    (
        df.multi_channel_volume_packed_batch,
        lambda: df.multi_channel_volume_packed_batch([[_PM]], CAMS, GRID),
        ShapeError,
    ),  # fmt: skip
    (
        df.multi_channel_volume_packed_batch,
        lambda: df.multi_channel_volume_packed_batch([[_PM]], CAMS[:1], GRID, method="fast"),
        ArgumentError,
    ),  # fmt: skip
    (
        df.multi_channel_volume_packed_batch,
        lambda: df.multi_channel_volume_packed_batch([[_PM]] * 2, CAMS[:1], [GRID, df.VoxelGrid(resolution=4)]),
        GridError,
    ),  # fmt: skip
    (df.multi_channel_volume_packed, lambda: df.multi_channel_volume_packed(_PM, CAMS[:1], GRID), DTypeError),
    (df.multi_channel_volume_packed, lambda: df.multi_channel_volume_packed([_PM], CAMS, GRID), ShapeError),
    (
        df.multi_channel_volume_packed,
        lambda: df.multi_channel_volume_packed([_PM], CAMS[:1], GRID, method="x"),
        ArgumentError,
    ),  # fmt: skip
    (
        df.probabilistic_visual_hull,
        lambda: df.probabilistic_visual_hull([_blob(1.5)], CAMS[:1], GRID),
        ArgumentError,
    ),  # fmt: skip
    (
        df.probabilistic_visual_hull,
        lambda: df.probabilistic_visual_hull([_blob(np.nan)], CAMS[:1], GRID),
        NonFiniteError,
    ),  # fmt: skip
    (df.probabilistic_visual_hull, lambda: df.probabilistic_visual_hull([_blob()], CAMS, GRID), ShapeError),
    (df.probabilistic_visual_hull, lambda: df.probabilistic_visual_hull([{}], CAMS[:1], GRID), DTypeError),
    (df.bone_cylinders, lambda: df.bone_cylinders(_Z, _Z, GRID, 10.0), ArgumentError),
    (df.bone_cylinders, lambda: df.bone_cylinders(_Z, _UP, GRID, -1.0), ArgumentError),
    (df.bone_cylinders, lambda: df.bone_cylinders(_Z, _UP, GRID, 1.0, np.inf), ArgumentError),
    (df.bone_cylinders, lambda: df.bone_cylinders([[0, 0, np.nan]], _UP, GRID, 1.0), NonFiniteError),
    (df.bone_cylinders, lambda: df.bone_cylinders(_Z, [[0, 0, 1, 0]], GRID, 1.0), ShapeError),
    (df.bone_cylinders, lambda: df.bone_cylinders(_Z, _UP, GRID, "1"), DTypeError),
    (quat.conjugate, lambda: quat.conjugate([0.0, 0, 0, 0]), QuaternionError),
    (quat.conjugate, lambda: quat.conjugate([np.nan, 0, 0, 1]), NonFiniteError),
    (quat.conjugate, lambda: quat.conjugate([1.0, 0, 0]), ShapeError),
    (quat.conjugate, lambda: quat.conjugate("wxyz"), DTypeError),
    (quat.rotate, lambda: quat.rotate([2.0, 0, 0, 0], [1.0, 0, 0]), QuaternionError),
    (quat.rotate, lambda: quat.rotate([1.0, 0, 0, 0], [np.inf, 0, 0]), NonFiniteError),
    (quat.rotate, lambda: quat.rotate(np.eye(4)[:2], np.eye(3)), ShapeError),
    (quat.rotate, lambda: quat.rotate([1.0, 0, 0, 0], [1.0, 0, 0], num_threads=0), ArgumentError),
    (quat.to_matrix, lambda: quat.to_matrix([1.01, 0, 0, 0]), QuaternionError),
    (quat.rotate, lambda: quat.rotate("q", [1.0, 0, 0]), DTypeError),
    (quat.to_matrix, lambda: quat.to_matrix([1.0, 0, 0, np.nan]), NonFiniteError),
    (quat.to_matrix, lambda: quat.to_matrix(np.eye(3)), ShapeError),
    (quat.to_matrix, lambda: quat.to_matrix([None] * 4), DTypeError),
    (quat.from_matrix, lambda: quat.from_matrix(np.full((3, 3), np.nan)), NonFiniteError),
    (quat.from_matrix, lambda: quat.from_matrix([["a"] * 3] * 3), DTypeError),
    (quat.from_matrix, lambda: quat.from_matrix(-np.eye(3)), ArgumentError),
    (quat.from_matrix, lambda: quat.from_matrix(np.eye(3) * (1 + 2e-5)), ArgumentError),
    (quat.from_matrix, lambda: quat.from_matrix(np.eye(4)), ShapeError),
    (df.PackedMatte, lambda: df.PackedMatte(np.zeros((1, 1), np.uint8), 0.5, 0, 1, 1, 4, 4), ArgumentError),
    (df.PackedMatte, lambda: df.PackedMatte(np.zeros((1, 1), np.uint8), 0, 0, 1, 1, 0, 0), ArgumentError),
    (df.PackedMatte, lambda: df.PackedMatte(np.zeros((1, 1), np.float32), 0, 0, 1, 1, 4, 4), ShapeError),
    (pack_matte, lambda: pack_matte(_blob(), margin=-1), ArgumentError),
    (pack_matte, lambda: pack_matte(np.zeros((0, 4))), ShapeError),
    (pack_matte, lambda: pack_matte(_blob(np.nan)), NonFiniteError),
    (pack_matte, lambda: pack_matte(_blob().astype(complex)), DTypeError),
    (unpack_matte, lambda: unpack_matte(_blob()), DTypeError),
    (df.set_num_threads, lambda: df.set_num_threads(0), ArgumentError),
    (df.set_num_threads, lambda: df.set_num_threads(2.0), ArgumentError),
]


@pytest.mark.parametrize(("func", "call", "cls"), WRONG_CALLS, ids=lambda x: getattr(x, "__qualname__", None))
def test_documented_errors_are_raised(func, call, cls):
    with pytest.raises(cls):
        call()
    assert cls.__name__ in (func.__doc__ or ""), f"{func.__qualname__}'s docstring does not name {cls.__name__}"


def test_every_documented_raise_is_exercised():
    """The other direction: every error class a checked docstring's Raises part names is raised
    by one of the wrong calls above (AllocationError, for an output too large, excepted)."""
    classes = {c.__name__ for c in (ArgumentError, CameraError, DTypeError, GridError, NonFiniteError,
                                    QuaternionError, ShapeError)}  # fmt: skip
    raised: dict[object, set[str]] = {}
    for func, _, cls in WRONG_CALLS:
        raised.setdefault(func, set()).add(cls.__name__)
    for func, got in raised.items():
        doc = func.__doc__ or ""
        assert "Raises" in doc, f"{func.__qualname__}'s docstring has no Raises part"
        named = {c for c in classes if re.search(rf"\b{c}\b", doc[doc.find("Raises") :])}
        assert named <= got, f"{func.__qualname__}: documented but never raised here: {sorted(named - got)}"


def test_one_docstring_style():
    """These modules document parameters as ``name : ...`` lines (no numpydoc or Google sections)."""
    import deepfuse._threads as threads
    import deepfuse.packed as packed
    import deepfuse.volumes as volumes

    for mod in (volumes, packed, geometry, quat, threads):
        src = Path(mod.__file__).read_text(encoding="utf-8")
        for section in ("Parameters\n    ----------", "    Args:\n", "    Returns:\n", "    Attributes:\n"):
            assert section not in src, f"{mod.__name__} has a {section.strip()!r} docstring section"


def test_defaults_are_as_documented():
    cam = df.Camera(_K, np.eye(3), [0, 0, 0])
    assert (cam.image_size, cam.name, cam.dist_model) == ((1920, 1080), "cam", "none")
    assert "(1920, 1080)" in df.Camera.__doc__ and '``"cam"``' in df.Camera.__doc__
    g = df.VoxelGrid()
    assert (g.center, g.yaw, g.resolution, g.voxel_size) == ((0.0, 0.0, 0.0), 0.0, 64, 35.0)
    assert df.VoxelGrid(resolution=1024).resolution == 1024 and "1..1024" in df.VoxelGrid.__doc__
    assert np.allclose(quat.from_matrix(np.eye(3) * (1 + 4e-6)), [1.0, 0.0, 0.0, 0.0])  # within 1e-5
