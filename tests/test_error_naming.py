"""Errors name the bad element as the caller passed it.

1. :class:`~deepfuse.Estimator` names a frame's mattes ``mattes`` / ``mattes[c]`` (one frame) and
   ``mattes[t]`` / ``mattes[t][c]`` (frame t of :meth:`~deepfuse.Estimator.predict_batch`), on
   every path that checks their values: the hull that centres the grid, the Rust voxeliser and
   the torch one. The frame is passed on as a batch of one, whose checks used to say
   ``mattes[0][c]`` until a rewrite of the message afterwards; the name is now passed down.
2. It names a zero, non-finite or non-unit IMU quaternion ``bone_quats[b]`` / ``bone_quats[t, b]`` (the
   message of :func:`deepfuse.geometry.bone_directions_local`, which it used to call only for
   that error), with the number of bad ones.
3. The helpers that rename an error of the Rust core, which names a row of the flat array it
   saw, into the caller's index (``q[1, 2]``), shared by :mod:`deepfuse.quat` and
   :mod:`deepfuse.volumes` from :mod:`deepfuse._validate`.

Expected messages are written out by hand from the values the tests plant.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse import skeleton
from deepfuse.errors import ArgumentError, NonFiniteError, QuaternionError
from deepfuse.inference import LoadedModel
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.sample import InputSpec
from reference import random_camera

TINY = dict(num_cameras=8, input_resolution=16, voxel_size=140.0, heatmap_resolution=8, stem_channels=4, stem_stride=1,
            channels=8, channel_increase=4, depth=1, num_blocks=1)  # fmt: skip
SPEC = InputSpec(resolution=16, voxel_size=140.0, bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())
W, H = 120, 68  # every camera's image size (W, H)
Q = np.tile([1.0, 0.0, 0.0, 0.0], (13, 1))  # identity bone orientations, w-first
MODES = [("hull", "rust"), ("previous", "rust"), ("hull", "torch"), ("previous", "torch")]


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return LoadedModel(DeepFuse(DeepFuseConfig(**TINY)).eval(), SPEC)


@pytest.fixture(scope="module")
def cams():
    rng = np.random.default_rng(0)
    return [random_camera(rng, size=(W, H), name=f"cam{k}") for k in range(8)]


def _mattes() -> np.ndarray:
    """(8, H, W) uint8 mattes: a filled box in the middle of each image (a hull that is not empty)."""
    m = np.zeros((8, H, W), np.uint8)
    m[:, 10:58, 40:80] = 255
    return m


def _error(call, *args) -> tuple[type, str]:
    """The class and message of the deepfuse error ``call(*args)`` raises."""
    with pytest.raises(df.DeepfuseError) as info:
        call(*args)
    return type(info.value), str(info.value)


RANGE = ("a floating-point matte must lie on [0, 1], got values in [0, 1.5] (dtype float32); divide a 0-255 matte by "
         "255, or pass it as uint8")  # fmt: skip
MASK = ("an integer matte of dtype int64 must hold only 0 and 1 (a mask), got values 0..7; pass uint8 for a 0-255 "
        "matte (np.asarray(m, dtype=np.uint8)) or floats on [0, 1]")  # fmt: skip


def _bad_frames() -> dict[str, np.ndarray]:
    m = _mattes()
    above = m.astype(np.float32) / 255
    above[3, 5, 7] = 1.5  # camera 3: a value above 1
    nan = m.astype(np.float32) / 255
    nan[2, 30, 50] = np.nan  # camera 2, row 30, column 50
    mask = m.astype(np.int64) // 255
    mask[1, 0, 0] = 7  # camera 1: an integer matte that is no 0/1 mask
    return {"above": above, "nan": nan, "mask": mask}


@pytest.mark.parametrize("center, voxeliser", MODES)
def test_one_frame_names_the_camera_s_matte_on_every_path(model, cams, center, voxeliser):
    """``center="hull"``: the hull meets the bad matte first; ``"previous"`` (once tracking) does
    not carve it, and the voxeliser does."""
    est = df.Estimator(model, cams, center=center, device="cpu", voxeliser=voxeliser)
    est(_mattes(), Q)  # "previous" tracks from here on
    bad = _bad_frames()
    torch_volume = (center, voxeliser) == ("previous", "torch")  # the torch voxeliser's own wording
    nan = "mattes[2]: holds NaN or infinity (nan at row 30, column 50)"  # one wording on every path
    for frame in (bad["above"], list(bad["above"])):  # a (K, H, W) array or K (H, W) arrays
        assert _error(est, frame, Q) == (ArgumentError, "mattes[3]: " + RANGE)
    assert _error(lambda: est(bad["nan"], Q)) == (NonFiniteError, nan)
    if not torch_volume:
        assert _error(lambda: est(bad["mask"], Q)) == (ArgumentError, "mattes[1]: " + MASK)
    assert est(_mattes(), Q)["stage2"].shape == (21, 3)  # still usable


@pytest.mark.parametrize("center, voxeliser", MODES)
def test_a_batch_names_frame_t_s_camera_on_every_path(model, cams, center, voxeliser):
    """Tracking (``"previous"``) runs the frames one by one, each passed on as a batch of one;
    ``"hull"`` carves and voxelises the whole batch at once."""
    est = df.Estimator(model, cams, center=center, device="cpu", voxeliser=voxeliser)
    m, bad = _mattes(), _bad_frames()
    qs = np.stack([Q, Q, Q])
    torch_volume = (center, voxeliser) == ("previous", "torch")
    nan = "mattes[2][2]: holds NaN or infinity (nan at row 30, column 50)"
    assert _error(lambda: est.predict_batch([m, bad["above"], m], qs)) == (ArgumentError, "mattes[1][3]: " + RANGE)
    assert _error(lambda: est.predict_batch([m, list(m), bad["nan"]], qs)) == (NonFiniteError, nan)
    if not torch_volume:
        assert _error(lambda: est.predict_batch([bad["mask"], m, m], qs)) == (ArgumentError, "mattes[0][1]: " + MASK)
    assert est.predict_batch([m, m], qs[:2])["stage2"].shape == (2, 21, 3)


def test_a_bad_quaternion_of_one_frame_is_named_by_its_bone(model, cams):
    est = df.Estimator(model, cams, device="cpu")
    m = _mattes()
    q = Q.copy()
    q[4] = [np.nan, 0.0, 0.0, 1.0]
    want = "bone_quats[4]: non-finite quaternion [nan, 0.0, 0.0, 1.0] (IMU bone 4); 1 bad in all"
    assert _error(est, m, q) == (QuaternionError, want)
    q = Q.copy()
    q[12] = 0.0
    q[7] = [1.0, np.inf, 0.0, 0.0]  # the first bad one in C order is named; both are counted
    want = "bone_quats[7]: non-finite quaternion [1.0, inf, 0.0, 0.0] (IMU bone 7); 2 bad in all"
    assert _error(est, m, q) == (QuaternionError, want)


def test_a_bad_quaternion_of_a_batch_is_named_by_frame_and_bone(model, cams):
    est = df.Estimator(model, cams, device="cpu")
    m = _mattes()
    qs = np.stack([Q, Q, Q])
    qs[2, 4] = 0.0
    want = "bone_quats[2, 4]: zero quaternion [0.0, 0.0, 0.0, 0.0] (IMU bone 4, frame 2); 1 bad in all"
    assert _error(est.predict_batch, [m, m, m], qs) == (QuaternionError, want)
    qs[2, 9] = [-0.0, 0.0, 0.0, 0.0]  # -0.0 is zero too
    qs[1, 0] = [np.inf, 0.0, 0.0, 0.0]
    want = "bone_quats[1, 0]: non-finite quaternion [inf, 0.0, 0.0, 0.0] (IMU bone 0, frame 1); 3 bad in all"
    assert _error(est.predict_batch, [m, m, m], qs) == (QuaternionError, want)
    qs = np.stack([Q, Q])
    qs[0, 3] = [0.0, 0.0, -0.0, 0.0]
    want = "bone_quats[0, 3]: zero quaternion [0.0, 0.0, -0.0, 0.0] (IMU bone 3, frame 0); 1 bad in all"
    assert _error(est.predict_batch, [m, m], qs) == (QuaternionError, want)


def test_tiny_and_unnormalised_quaternions_are_refused_naming_their_norm(model, cams):
    """A tiny quaternion (sum of squares underflowing to 0) or one far from unit norm is no unit
    quaternion: refused with its norm, as :func:`bone_directions_local` refuses it (they were
    taken, normalised, until the design's unit-norm rule was applied; tests/test_quat_norm_rule.py)."""
    est = df.Estimator(model, cams, center="hull", device="cpu")
    m = _mattes()
    q = Q.copy()
    q[4] = [1e-170, 0.0, 0.0, 0.0]
    q[5] = [0.0, 0.0, 3e5, 0.0]
    want = ("bone_quats[4]: quaternion [1e-170, 0.0, 0.0, 0.0] has norm 1e-170, expected a unit quaternion: norm 1 "
            "to within 0.001 (IMU bone 4); 2 bad in all")  # fmt: skip
    assert _error(est, m, q) == (QuaternionError, want)


def test_the_hull_and_the_voxelisers_take_the_frames_names():
    """What the Estimator passes down: the frames' names, formed into each message once."""
    from deepfuse.centering import CenterTracker, HullCenterer
    from deepfuse.torch_volumes import mcv_batch_torch_named
    from deepfuse.volumes import mcv_batch_named

    rng = np.random.default_rng(0)
    cams = [random_camera(rng, size=(W, H), name=f"cam{k}") for k in range(8)]
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), resolution=8, voxel_size=200.0)
    nan = _bad_frames()["nan"]  # camera 2, row 30, column 50
    where = "holds NaN or infinity (nan at row 30, column 50)"
    m = _mattes()
    for names, want in ((None, f"mattes[1][2]: {where}"), (["a", "b"], f"b[2]: {where}")):
        assert _error(mcv_batch_named, [m, nan], cams, grid, 0.5, names) == (NonFiniteError, want)
    assert _error(lambda: mcv_batch_named([m, nan], cams, grid, 0.5, ["a"])) == (
        ArgumentError, "names: 1 name for 2 frames of mattes")  # fmt: skip
    mt, nant = torch.from_numpy(m), torch.from_numpy(nan)
    for names, want in ((None, f"mattes[1][2]: {where}"), (["a", "b"], f"b[2]: {where}")):
        assert _error(mcv_batch_torch_named, torch.stack([mt, nant]), cams, grid, 0.5, names) == (
            NonFiniteError, want)  # fmt: skip
    assert _error(lambda: mcv_batch_torch_named(torch.stack([mt, nant]), cams, grid, 0.5, ["a", "b", "c"])) == (
        ArgumentError, "names: 3 names for 2 frames of mattes")  # fmt: skip
    hull = HullCenterer(cams)
    assert _error(lambda: hull(nan)) == (NonFiniteError, f"mattes[0][2]: {where}")  # a batch of one, as before
    assert _error(lambda: hull(nan, name="mattes")) == (NonFiniteError, f"mattes[2]: {where}")
    assert _error(lambda: hull.batch([m, nan], names=["x", "mattes[7]"])) == (NonFiniteError, f"mattes[7][2]: {where}")
    tracker = CenterTracker(hull)
    assert _error(lambda: tracker.center(nan, name="frame")) == (NonFiniteError, f"frame[2]: {where}")
    assert _error(lambda: tracker.center(nan)) == (NonFiniteError, f"mattes[0][2]: {where}")
    # a centerer of another kind is not given a name it may not take
    calls = []
    other = CenterTracker(lambda mattes, previous=None: calls.append(mattes) or hull(m))
    np.testing.assert_array_equal(other.center(nan), hull(m).center)
    assert len(calls) == 1 and calls[0] is nan


# ------------------------------------------------------------------------------------------------
# 3. The Rust core's errors named by the caller's index
# ------------------------------------------------------------------------------------------------


def test_caller_index_of_a_flat_row():
    from deepfuse._validate import caller_index

    assert caller_index(5, (2, 3), (2, 3)) == (1, 2)  # 5 = 1 * 3 + 2
    assert caller_index(5, (2, 3), (1, 3)) == (0, 2)  # a broadcast axis of size 1: index 0
    assert caller_index(5, (2, 3), (3,)) == (2,)  # a leading axis the argument lacks is left out
    assert caller_index(5, (2, 3), (2, 1)) == (1, 0)
    assert caller_index(3, (4,), ()) == ()  # one element, broadcast to four
    assert caller_index(0, (), ()) == ()
    assert caller_index(23, (2, 3, 4), (2, 3, 4)) == (1, 2, 3)


def _core_like(cls, argument, row, flat_index, detail):
    exc = cls(f"{argument}[{row if flat_index is None else flat_index}]: {detail}")  # the core's flat wording
    exc.argument, exc.row, exc.flat_index, exc.detail = argument, row, flat_index, detail
    return exc


def test_caller_renamed_names_the_element_and_its_component():
    from deepfuse._validate import caller_renamed

    a = np.ones((2, 1, 4))
    a[1, 0, 2] = np.inf
    # flat index 18 of the (6, 4) rows of a broadcast to (2, 3): row 4 = (1, 1), component 2 (y)
    exc = _core_like(NonFiniteError, "q", None, 18, "holds a non-finite value")
    new = caller_renamed(exc, {"q": (a, (2, 3), (4,))})
    assert type(new) is NonFiniteError and str(new) == "q[1, 0]: holds a non-finite value (component y is inf)"
    assert (new.argument, new.row, new.flat_index) == ("q", None, 18)  # positions in the flat array the core saw
    assert new.detail == "holds a non-finite value (component y is inf)"
    m = np.eye(3)
    m[2, 1] = np.nan
    new = caller_renamed(_core_like(NonFiniteError, "m", None, 7, "x"), {"m": (m, (), (3, 3))})
    assert str(new) == "m: holds a non-finite value (element [2, 1] is nan)"  # flat 7 = row 2, column 1
    v = np.ones((3, 3))
    v[0] = [1.0, 2.0, -np.inf]
    new = caller_renamed(_core_like(NonFiniteError, "v", None, 2, "x"), {"v": (v, (3,), (3,))})
    assert str(new) == "v[0]: holds a non-finite value (component z is -inf)"
    b = np.ones((3, 4))
    exc = _core_like(QuaternionError, "b", 5, None, "is a zero quaternion")
    new = caller_renamed(exc, {"b": (b, (2, 3), (4,))})
    assert type(new) is QuaternionError and str(new) == "b[2]: is a zero quaternion"
    assert (new.argument, new.row, new.flat_index, new.detail) == ("b", 5, None, "is a zero quaternion")
    # another argument, or an error about no row: the error itself
    assert caller_renamed(exc, {"a": (b, (2, 3), (4,))}) is exc
    whole = _core_like(QuaternionError, "b", None, None, "wrong")
    assert caller_renamed(whole, {"b": (b, (3,), (4,))}) is whole


def test_caller_named_raises_the_renamed_error_alone():
    from deepfuse._validate import caller_named

    b = np.ones((2, 4))
    assert caller_named(lambda: 7, b=(b, (2,), (4,))) == 7

    def refused():
        raise _core_like(QuaternionError, "b", 1, None, "is a zero quaternion")

    with pytest.raises(QuaternionError) as info:
        caller_named(refused, b=(b, (3, 2), (4,)))  # row 1 of (3, 2) is (0, 1): b[1]
    assert str(info.value) == "b[1]: is a zero quaternion" and info.value.__suppress_context__
    other = ArgumentError("radius: must be >= 0")

    def unrelated():
        raise other

    with pytest.raises(ArgumentError) as info:
        caller_named(unrelated, b=(b, (2,), (4,)))
    assert info.value is other


def test_quat_and_bone_cylinders_name_the_caller_s_element():
    """The two users of the shared helpers, end to end through the Rust core."""
    from deepfuse import quat

    q = np.tile([1.0, 0.0, 0.0, 0.0], (2, 3, 1))
    q[1, 2] = 0.0
    for f in (quat.normalize, quat.conjugate):
        assert _error(f, q) == (QuaternionError, "q[1, 2]: is a zero quaternion")
    a = np.tile([1.0, 0.0, 0.0, 0.0], (2, 1, 1))
    a[1, 0] = 0.0  # (2, 1, 4) broadcast against (3, 4)
    assert _error(lambda: quat.multiply(a, np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)))) == (
        QuaternionError, "a[1, 0]: is a zero quaternion")  # fmt: skip
    q = np.tile([1.0, 0.0, 0.0, 0.0], (2, 3, 1))
    q[1, 1, 2] = np.nan
    assert _error(lambda: quat.normalize(q)) == (
        NonFiniteError, "q[1, 1]: holds a non-finite value (component y is nan)")  # fmt: skip
    grid = df.VoxelGrid(center=(0, 0, 0), resolution=4, voxel_size=10.0)
    d = np.ones((2, 3, 3))
    d[1, 2] = 0.0
    assert _error(lambda: df.bone_cylinders(np.zeros((3, 3)), d, grid, 5.0)) == (
        ArgumentError, "directions[1, 2]: is a zero vector; a bone direction must be non-zero")  # fmt: skip
