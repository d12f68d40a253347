"""Limits of the grid centring (deepfuse.centering), the Human3.6M protocol tables and splits
(deepfuse.h36m_protocols), the IMU bone orientation (deepfuse.imu) and the skeleton helpers
(deepfuse.skeleton): junk arguments, empty and degenerate inputs, extreme magnitudes.

References are hand-computed values and plain numpy; every bad input raises a
:class:`~deepfuse.errors.DeepfuseError` subclass whose message names the argument.
"""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deepfuse import centering as C
from deepfuse import h36m_protocols as H
from deepfuse import imu, skeleton
from deepfuse.errors import (
    AllocationError,
    ArgumentError,
    DeepfuseError,
    DTypeError,
    GridError,
    NonFiniteError,
    QuaternionError,
    ShapeError,
)
from test_centering import render_spheres, ring_cameras

# ------------------------------------------------------------------------------------------------
# centering: degenerate mattes and capture areas
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cams():
    return ring_cameras()  # 8 cameras on a 4.5 m circle looking at (0, 0, 900) mm


@pytest.fixture(scope="module")
def hc(cams):
    return C.HullCenterer(cams)


def _mattes(cams, value):
    return np.full((len(cams), cams[0].height, cams[0].width), value, dtype=np.uint8)


def test_all_foreground_mattes_fall_back_instead_of_a_hull_that_is_the_whole_area(cams, hc):
    full = _mattes(cams, 255)
    r = hc(full)
    # before: ok=True, "hull_refined", the centroid of everything the cameras see (z ~ 1630 mm)
    assert (r.ok, r.source, r.num_voxels) == (False, "fallback_area", 0)
    np.testing.assert_allclose(r.center, [0.0, 0.0, 900.0], atol=1e-6)  # where the cameras look
    r = hc(full, previous=(10.0, 20.0, 30.0))
    assert (r.ok, r.source) == (False, "fallback_previous")
    np.testing.assert_array_equal(r.center, [10.0, 20.0, 30.0])
    # in a batch, the frame after a good one falls back to that one's centre
    person = render_spheres(cams, [((400.0, -300.0, 1000.0), 300.0)])
    res = hc.batch([person, full])
    assert [x.ok for x in res] == [True, False]
    np.testing.assert_array_equal(res[1].center, res[0].center)


def test_all_background_mattes_and_an_area_without_the_person_fall_back(cams, hc):
    r = hc(_mattes(cams, 0))
    assert (r.ok, r.source) == (False, "fallback_area")
    person = render_spheres(cams, [((0.0, 0.0, 1000.0), 300.0)])
    far = C.CaptureArea((20000.0, 20000.0, 1000.0), 16, 100.0)  # 1.6 m cube 28 m away
    r = C.HullCenterer(cams, area=far)(person)
    assert (r.ok, r.source, r.num_voxels) == (False, "fallback_area", 0)
    np.testing.assert_array_equal(r.center, [20000.0, 20000.0, 1000.0])


@pytest.mark.parametrize(
    "previous, error, match",
    [
        ((np.nan, 0.0, 0.0), NonFiniteError, r"^previous: .*index \(0,\)"),
        ((1.0, np.inf, 0.0), NonFiniteError, r"^previous: .*index \(1,\)"),
        ((1.0, 2.0), ShapeError, r"^previous: expected a \(3,\) point"),
        ("abc", DTypeError, r"^previous: "),
        ((1j, 2.0, 3.0), DTypeError, r"^previous: .*complex"),
    ],
)
def test_bad_previous_centre_is_refused_not_returned(cams, hc, previous, error, match):
    empty = _mattes(cams, 0)
    with pytest.raises(error, match=match):  # before: NaN centres with ok=False, or raw errors
        hc(empty, previous=previous)
    with pytest.raises(error, match=match):
        C.grid_center("hull", mattes=empty, centerer=hc, previous=previous)
    with pytest.raises(error, match=match):
        C.grid_centers("previous", estimates=np.zeros((2, 3)), previous=previous)
    if error is not ShapeError:  # a (2,) "previous" is read as joints in this mode
        with pytest.raises(error, match=match):
            C.grid_center("previous", previous=previous)
    # a (1, 3) point still reads as the point
    np.testing.assert_array_equal(hc(empty, previous=[[4.0, 5.0, 6.0]]).center, [4.0, 5.0, 6.0])


@pytest.mark.parametrize("mattes", [None, 5, 2.5, "abc"])
def test_batch_of_junk_mattes_names_the_argument(hc, mattes):
    with pytest.raises(DTypeError, match=r"^mattes: expected \(N, K, H, W\)"):
        hc.batch(mattes)
    assert hc.batch([]) == [] and hc.batch(np.zeros((0, 8, 136, 240), np.uint8)) == []


@pytest.mark.parametrize(
    "kw, error, match",
    [
        ({"threshold": 2.0}, ArgumentError, r"^threshold: expected a float in \[0, 1\]"),
        ({"threshold": math.nan}, ArgumentError, r"^threshold: "),
        ({"threshold": "x"}, ArgumentError, r"^threshold: "),
        ({"min_views": 1.5}, ArgumentError, r"^min_views: expected an integer >= 1, got 1.5"),
        ({"min_views": "x"}, ArgumentError, r"^min_views: "),
        ({"miss_tolerance": 0.5}, ArgumentError, r"^miss_tolerance: expected an integer >= 0"),
        ({"refine_resolution": 0}, ArgumentError, r"^refine_resolution: "),
        ({"refine_resolution": 2.5}, ArgumentError, r"^refine_resolution: "),
        ({"refine_resolution": 5000}, GridError, r"^refine_resolution, refine_voxel_size: .*1024"),
        ({"refine_voxel_size": 0}, ArgumentError, r"^refine_voxel_size: "),
        ({"refine_voxel_size": -70.0}, ArgumentError, r"^refine_voxel_size: "),
        ({"refine_voxel_size": math.nan}, ArgumentError, r"^refine_voxel_size: "),
        ({"refine_iterations": 1.5}, ArgumentError, r"^refine_iterations: "),
        ({"refine_iterations": "x"}, ArgumentError, r"^refine_iterations: "),
        ({"matte_step": 2.5}, ArgumentError, r"^matte_step: expected 'auto' or a positive integer"),
        ({"matte_step": "x"}, ArgumentError, r"^matte_step: "),
        ({"matte_step": True}, ArgumentError, r"^matte_step: "),
        ({"matte_step": 272}, ArgumentError, r"^matte_step: 272 leaves no pixel of camera 'cam1' \(240 x 136\)"),
        ({"floor": math.nan}, ArgumentError, r"^floor: expected a finite number"),
        ({"floor": math.inf}, ArgumentError, r"^floor: "),
        ({"floor": "x"}, ArgumentError, r"^floor: "),
        ({"area": "x"}, ArgumentError, r"^area: "),
    ],
)
def test_hull_centerer_settings_are_checked_at_construction(cams, kw, error, match):
    with pytest.raises(error, match=match):  # before: truncated (1.5 -> 1), NaN kept, raw errors
        C.HullCenterer(cams, **kw)


def test_hull_centerer_accepts_integral_floats_and_any_case_auto(cams):
    a = C.HullCenterer(cams, min_views=3.0, matte_step="AUTO", refine_iterations=np.int64(2))
    b = C.HullCenterer(cams)
    assert (a.min_views, a.matte_step, a.steps, a.refine_iterations) == (3, "auto", b.steps, 2)
    assert C.HullCenterer(cams, matte_step=271).steps == (271, 271)  # 271 // 2 < 136 rows


@pytest.mark.parametrize("cameras", [5, "abc", None, []])
def test_hull_centerer_junk_cameras(cameras):
    with pytest.raises((ArgumentError, ShapeError), match=r"^cameras"):
        C.HullCenterer(cameras)


def test_auto_matte_step_never_leaves_an_empty_image():
    # an 8 x 6 px camera with a long lens: the voxel spans ~90 px, the old auto step (30) left
    # no pixel after decimation (CameraError "image_size (0, 0)" at the first frame)
    small = ring_cameras(n=4, size=(8, 6), f=5000.0)
    h = C.HullCenterer(small)
    assert max(h.steps) <= 6
    r = h(np.zeros((4, 6, 8), np.uint8))
    assert (r.ok, r.source) == (False, "fallback_area")


@pytest.mark.parametrize(
    "args, error, match",
    [
        (((np.nan, 0, 0),), NonFiniteError, r"^CaptureArea.center: "),
        (((1.0, 2.0),), ShapeError, r"^CaptureArea.center: "),
        (("abc",), DTypeError, r"^CaptureArea.center: "),
        (((1j, 0, 0),), DTypeError, r"^CaptureArea.center: "),
        (((0, 0, 0), 2.5), ArgumentError, r"^CaptureArea.resolution: expected an integer >= 2, got 2.5"),
        (((0, 0, 0), "x"), ArgumentError, r"^CaptureArea.resolution: "),
        (((0, 0, 0), math.inf), ArgumentError, r"^CaptureArea.resolution: "),
        (((0, 0, 0), 10**9), GridError, r"^CaptureArea: .*1024"),
        (((0, 0, 0), 8, "x"), ArgumentError, r"^CaptureArea.voxel_size: "),
        (((0, 0, 0), 8, 1j), ArgumentError, r"^CaptureArea.voxel_size: "),
        (((0, 0, 0), 8, 1e308), GridError, r"^CaptureArea: side 8 x 1e\+308 mm is not finite"),
    ],
)
def test_capture_area_junk(args, error, match):
    with pytest.raises(error, match=match):
        C.CaptureArea(*args)


@pytest.mark.parametrize(
    "kw, match",
    [({"resolution": 0}, r"^resolution: "), ({"resolution": 2.5}, r"^resolution: "),
     ({"side": 0}, r"^side: "), ({"side": -1.0}, r"^side: "), ({"side": "x"}, r"^side: "),
     ({"side": math.nan}, r"^side: ")],
)  # fmt: skip
def test_capture_area_from_cameras_junk(cams, kw, match):
    with pytest.raises(ArgumentError, match=match):  # before: ZeroDivisionError, "voxel_size: -0.02"
        C.CaptureArea.from_cameras(cams, **kw)


# ------------------------------------------------------------------------------------------------
# centering: ground-truth and previous-estimate modes
# ------------------------------------------------------------------------------------------------


def test_gt_center_junk_roots_and_empty_joint_sets():
    j = np.arange(21 * 3, dtype=float).reshape(21, 3)
    np.testing.assert_array_equal(C.gt_center(j, root=2.0), [6.0, 7.0, 8.0])
    for root in (1.5, True, "x"):  # before: IndexError, a bool index (a (21, 1, 3) "centre"), TypeError
        with pytest.raises(ArgumentError, match=r"^root: expected an integer"):
            C.gt_center(j, root=root)
    for how in ("root", "bbox"):  # before (bbox): numpy's "zero-size array to reduction operation"
        with pytest.raises(ShapeError, match=r"^joints: expected at least one joint, got shape \(0, 3\)"):
            C.gt_center(np.zeros((0, 3)), how)
    assert C.gt_center(np.zeros((0, 21, 3)), "bbox").shape == (0, 3)  # no frames is fine
    with pytest.raises(DTypeError, match=r"^joints: .*complex"):  # before: imaginary part dropped
        C.gt_center(j + 1j)
    with pytest.raises(NonFiniteError, match=r"^joints: .*index \(4, 1\)"):
        bad = j.copy()
        bad[4, 1] = np.nan
        C.gt_center(bad)
    with pytest.raises(ShapeError, match=r"^joints: expected at least one joint"):
        C.grid_centers("gt", joints=np.zeros((4, 0, 3)))


def test_gt_bbox_of_coordinates_near_the_float_limit():
    j = np.array([[1e308, 2.0, -1.7e308], [1.7e308, 4.0, -1e308]])
    # (lo + hi) overflows; the centre itself does not: 1.35e308, 3, -1.35e308
    np.testing.assert_allclose(C.gt_center(j, "bbox"), [1.35e308, 3.0, -1.35e308], rtol=1e-15)
    small = np.array([[1.0, 2.0, 3.0], [3.0, 6.0, 5.0]])
    np.testing.assert_array_equal(C.gt_center(small, "bbox"), [2.0, 4.0, 4.0])


def test_previous_mode_refuses_non_finite_estimates_and_empty_mattes(cams):
    est = np.array([[0.0, 0.0, 900.0], [np.nan, 0.0, 900.0], [0.0, 0.0, 900.0]])
    with pytest.raises(NonFiniteError, match=r"^estimates: .*index \(1, 0\)"):  # before: NaN centre for frame 2
        C.grid_centers("previous", estimates=est, previous=(0, 0, 0))
    with pytest.raises(ShapeError, match=r"^mattes: no frame"):  # before: IndexError
        C.grid_centers("previous", estimates=est[:1], mattes=[], cameras=cams)
    with pytest.raises(DTypeError, match=r"^mattes: "):
        C.grid_centers("previous", estimates=est[:1], mattes=5, cameras=cams)
    with pytest.raises(ShapeError, match=r"^estimates: expected at least one joint"):
        C.grid_centers("previous", estimates=np.zeros((2, 0, 3)), previous=(0, 0, 0))
    with pytest.raises(ArgumentError, match=r"^centerer: expected a HullCenterer"):
        C.grid_center("hull", mattes=_mattes(cams, 0), centerer=5)


def test_center_tracker_junk_settings_and_estimates(hc):
    for reseed in (-1, 1.5, "x"):  # before: -1 re-seeded every frame, "x" failed at the first frame
        with pytest.raises(ArgumentError, match=r"^CenterTracker.reseed_every: "):
            C.CenterTracker(hc, reseed_every=reseed)
    with pytest.raises(ArgumentError, match=r"^CenterTracker.centerer: "):
        C.CenterTracker(5)
    tr = C.CenterTracker(hc)
    with pytest.raises(DTypeError, match=r"^estimate: "):
        tr.update("abc")
    with pytest.raises(ShapeError, match=r"^estimate: "):  # before: a (2, 3) "centre" was stored
        tr.update(np.zeros((2, 21, 3)))
    joints = np.full((21, 3), np.nan)
    joints[0] = (1.0, 2.0, 3.0)
    tr.update(joints)  # only the root is used: a NaN elsewhere does not matter
    est = np.array([7.0, 8.0, 9.0])
    tr.update(est)
    est[:] = 0.0  # the tracker keeps its own copy
    np.testing.assert_array_equal(tr.center(None), [7.0, 8.0, 9.0])
    tr.update([np.nan, 0.0, 0.0])  # a failed prediction is forgotten, as before
    assert tr._estimate is None


# ------------------------------------------------------------------------------------------------
# imu.bone_orientation
# ------------------------------------------------------------------------------------------------

ID = np.array([1.0, 0.0, 0.0, 0.0])


def test_bone_orientation_hand_computed():
    c = math.sqrt(0.5)
    q_ref, q_imu = np.array([c, 0, 0, c]), np.array([c, c, 0, 0])  # 90 deg about z, then about x
    # (c, 0, 0, c) ⊗ (c, c, 0, 0) = (c², c², c², c²) by the Hamilton product
    np.testing.assert_allclose(imu.bone_orientation(q_imu, q_ref, ID), [0.5, 0.5, 0.5, 0.5], atol=1e-15)
    assert imu.bone_orientation(np.zeros((0, 13, 4)), np.ones((13, 4)), np.ones((13, 4))).shape == (0, 13, 4)


@pytest.mark.parametrize("arg", ["q_imu", "q_ref", "q_bone_calib"])
def test_bone_orientation_zero_quaternions_name_the_argument(arg):
    calib = np.ones((13, 4))
    calib[5] = 0.0
    args = {"q_imu": np.ones((3, 13, 4)), "q_ref": np.ones((13, 4)), "q_bone_calib": np.ones((13, 4))}
    args[arg] = np.ones((3, 13, 4)) if arg == "q_imu" else calib
    if arg == "q_imu":
        args[arg][2, 7] = 0.0
    where = r"\[2, 7\]" if arg == "q_imu" else r"\[5\]"
    # before: "a[0]" / "b[0]" (the quaternion core's names), or no error for q_bone_calib
    with pytest.raises(QuaternionError, match=rf"^{arg}{where}: is a zero quaternion"):
        imu.bone_orientation(**args)
    # a tiny quaternion whose sum of squares underflows is not a zero one: it was refused as
    # "a zero quaternion"; its product is 1e-170 times the product with the unit one
    args[arg] = np.array([1e-170, 0.0, 0.0, 0.0])
    tiny = imu.bone_orientation(**args)
    args[arg] = np.array([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(tiny, 1e-170 * imu.bone_orientation(**args), rtol=1e-12, atol=0)


def test_bone_orientation_junk_names_the_argument():
    with pytest.raises(NonFiniteError, match=r"^q_ref: "):
        imu.bone_orientation(ID, [np.nan, 0, 0, 0], ID)
    with pytest.raises(DTypeError, match=r"^q_bone_calib: .*complex"):
        imu.bone_orientation(ID, ID, ID + 1j)
    with pytest.raises(ShapeError, match=r"^q_imu: expected shape \(\.\.\., 4\)"):
        imu.bone_orientation(np.zeros(3), ID, ID)
    with pytest.raises(ShapeError, match=r"^q_imu, q_ref, q_bone_calib: shapes \(5, 4\), \(3, 4\) and \(4,\)"):
        imu.bone_orientation(np.ones((5, 4)), np.ones((3, 4)), ID)
    big, tiny = np.array([1e200, 0, 0, 0]), np.array([1e-160, 0, 0, 0])
    with pytest.raises(QuaternionError, match=r"the product overflows"):  # before: inf
        imu.bone_orientation(big, big, ID)
    with pytest.raises(QuaternionError, match=r"the product underflows to zero"):  # before: "a[0]"
        imu.bone_orientation(tiny, tiny, ID)
    np.testing.assert_array_equal(imu.bone_orientation(big, ID, ID), big)  # a finite product is as it is


# ------------------------------------------------------------------------------------------------
# skeleton helpers
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("junk", [None, 5, 1.5, b"Photo 1", ["Photo"]])
def test_name_helpers_refuse_non_strings(junk):
    # before: str(junk) was used: action_of(1.5) -> "1", natural_key(b"img10") -> ("b'img", 10, "'")
    with pytest.raises(ArgumentError, match=r"^sequence: expected a name \(str\)"):
        skeleton.action_of(junk)
    for f in (skeleton.h36m_action, skeleton.action_key, skeleton.natural_key):
        with pytest.raises(ArgumentError, match=r"^name: expected a name \(str\)"):
            f(junk)


def test_name_helpers_odd_spellings():
    assert skeleton.action_of("walking 1", " H36M ") == "Walking"
    assert skeleton.action_of("walking1", "TotalCapture") == "walking"
    assert skeleton.h36m_action(np.str_("Photo")) == "TakingPhoto"
    assert skeleton.natural_key(Path("img10")) == ("img", 10, "")
    assert skeleton.natural_key("²") == ("²",)  # before: ValueError from int("²")
    assert skeleton.natural_key("S11_img09x") == ("s", 11, "_img", 9, "x")
    with pytest.raises(ArgumentError, match=r"^dataset: "):
        skeleton.action_of("walking1", "coco")
    # dataset None: a spaced spelling with the canonical capitalisation is canonical, a lower-case
    # one keeps its spelling (TotalCapture's style), the take number dropped either way
    assert skeleton.action_of("Sitting Down 1") == "SittingDown"
    assert skeleton.action_of("Walking Dog 2") == "WalkingDog"
    assert skeleton.action_of("sitting down 1") == "sitting down"


def test_h36m_joints14_junk_dtypes_and_kept_dtype():
    j = np.arange(17 * 3).reshape(17, 3)
    got = skeleton.h36m_joints14(j)
    assert got.dtype == j.dtype
    np.testing.assert_array_equal(got, j[[1, 2, 3, 4, 5, 6, 9, 10, 11, 12, 13, 14, 15, 16]])
    with pytest.raises(DTypeError, match=r"^joints: .*complex"):  # before: returned complex joints
        skeleton.h36m_joints14(np.zeros((17, 3)) + 1j)
    with pytest.raises(DTypeError, match=r"^joints: "):  # before: returned the strings
        skeleton.h36m_joints14(np.full((17, 3), "a"))
    with pytest.raises(DTypeError, match=r"^joints: cannot be converted"):  # before: raw ValueError
        skeleton.h36m_joints14([[1.0, 2.0], [3.0]])


def _studio_joints(scale: float) -> np.ndarray:
    rng = np.random.default_rng(4)
    return rng.normal(size=(3, 21, 3)) * 300.0 * scale


def _plain_mean_direction(j: np.ndarray, b: int) -> np.ndarray:
    """o_b of bone b with identity orientations: the normalised mean bone vector (plain numpy,
    with the vectors scaled to unit size first so any magnitude works)."""
    d = j[:, skeleton.IMU_BONE_END[b]] - j[:, skeleton.IMU_BONE_START[b]]
    d = d / np.abs(d).max()
    m = d.mean(axis=0)
    return m / np.linalg.norm(m)


@pytest.mark.parametrize("scale", [1.0, 1e200, 1e-200])
def test_bone_direction_estimates_at_extreme_magnitudes(scale):
    j = _studio_joints(scale)
    jq = np.tile(ID, (3, 21, 1))
    bq = np.tile(ID, (3, 13, 1))
    old_table = skeleton.estimate_bone_directions(j, jq)
    est = skeleton.estimate_imu_bone_directions(j, bq)
    for b in range(13):
        if skeleton.IMU_BONE_END[b] < 0:
            continue
        ref = _plain_mean_direction(j, b)
        # before: at 1e200 the norm overflowed and o_b became (0, 0, 0); at 1e-200 it underflowed
        # and the default stayed (estimated=False)
        np.testing.assert_allclose(old_table[b], ref, atol=1e-12)
        np.testing.assert_allclose(est.table[b], ref, atol=1e-12)
        assert est.estimated[b]
        d = j[:, skeleton.IMU_BONE_END[b]] - j[:, skeleton.IMU_BONE_START[b]]
        d = d / np.abs(d).max()
        cos = d @ ref / np.linalg.norm(d, axis=1)
        ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        np.testing.assert_allclose(est.residual_mean_deg[b], ang.mean(), atol=1e-6)


#: The joint whose orientation each IMU's o_b is taken in (skeleton.IMU_JOINT's documented
#: meaning, spelled out here by name so a wrong table or index is caught too).
_IMU_FRAME_JOINT = ("Head", "Spine3", "Hips", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm",
                    "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg", "LeftFoot", "RightFoot")  # fmt: skip


def _scipy_rotations(q_wxyz: np.ndarray):
    """scipy Rotations of w-first quaternions (scipy wants x, y, z, w)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(q_wxyz)[..., [1, 2, 3, 0]])


def _random_unit_quats(rng, shape):
    q = rng.normal(size=(*shape, 4))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def test_bone_direction_estimates_with_random_rotations_against_scipy():
    """Both estimators with a different random orientation per frame and per joint / IMU, against
    scipy: ``o_b = normalize(mean_t R(q(t))^T (p_end(t) - p_start(t)))`` (the docstrings), with
    q the IMU's joint (estimate_bone_directions) or the IMU's bone (estimate_imu_bone_directions)."""
    rng = np.random.default_rng(11)
    n = 7
    j = rng.normal(size=(n, 21, 3)) * 300.0
    jq = _random_unit_quats(rng, (n, 21))
    bq = _random_unit_quats(rng, (n, 13))
    old_table = skeleton.estimate_bone_directions(j, jq)
    est = skeleton.estimate_imu_bone_directions(j, bq)
    assert sum(e >= 0 for e in skeleton.IMU_BONE_END) == 10  # head and feet have no end joint
    for b in range(13):
        s, e = skeleton.IMU_BONE_START[b], skeleton.IMU_BONE_END[b]
        if e < 0:  # the default entry is kept
            np.testing.assert_array_equal(old_table[b], skeleton.IMU_BONE_DIRECTION[b])
            np.testing.assert_array_equal(est.table[b], skeleton.IMU_BONE_DIRECTION[b])
            assert not est.estimated[b] and np.isnan(est.residual_mean_deg[b]) and np.isnan(est.residual_p95_deg[b])
            continue
        d = j[:, e] - j[:, s]
        jr = _scipy_rotations(jq[:, skeleton.TC_INDEX[_IMU_FRAME_JOINT[b]]])
        m = jr.inv().apply(d).mean(axis=0)
        np.testing.assert_allclose(old_table[b], m / np.linalg.norm(m), atol=1e-12, err_msg=f"bone {b}")
        br = _scipy_rotations(bq[:, b])
        m = br.inv().apply(d).mean(axis=0)
        ref = m / np.linalg.norm(m)
        np.testing.assert_allclose(est.table[b], ref, atol=1e-12, err_msg=f"bone {b}")
        assert est.estimated[b]
        ray = br.apply(np.tile(ref, (n, 1)))
        cos = np.sum(ray * d, axis=1) / np.linalg.norm(d, axis=1)
        ang = np.degrees(np.arccos(np.clip(cos, -1, 1)))
        assert ang.std() > 1.0  # random orientations: the residuals differ, so mean != p95 != median
        np.testing.assert_allclose(est.residual_mean_deg[b], ang.mean(), atol=1e-6)
        np.testing.assert_allclose(est.residual_p95_deg[b], np.percentile(ang, 95), atol=1e-6)
    assert est.num_frames == n


def test_bone_direction_estimates_name_bad_quaternions_and_frames():
    j = _studio_joints(1.0)
    jq = np.tile(ID, (3, 21, 1))
    with pytest.raises(ShapeError, match=r"^joints: expected \(N >= 1, 21, 3\), got \(0, 21, 3\)"):
        skeleton.estimate_bone_directions(j[:0], jq[:0])  # before: the default table, silently
    with pytest.raises(NonFiniteError, match=r"^joint_quats: "):  # before: "q: ..."
        skeleton.estimate_bone_directions(j, jq * np.nan)
    bad = jq.copy()
    bad[1, 12] = 0.0
    with pytest.raises(QuaternionError, match=r"^joint_quats\[1, 12\] \(LeftArm\): is a zero quaternion"):
        skeleton.estimate_bone_directions(j, bad)
    with pytest.raises(QuaternionError, match=r"^joint_quats\[0, \d+\] \(\w+\): has norm 2\.0+, expected a unit"):
        skeleton.estimate_bone_directions(j, jq * 2.0)
    bq = np.tile(ID, (3, 13, 1))
    bq[2, 4] = 0.0
    with pytest.raises(QuaternionError, match=r"^bone_quats\[2, 4\] \(R_UpArm\): is a zero quaternion"):
        skeleton.estimate_imu_bone_directions(j, bq)
    with pytest.raises(NonFiniteError, match=r"^bone_quats: "):
        skeleton.estimate_imu_bone_directions(j, np.full((3, 13, 4), np.inf))
    over = j.copy()
    over[1, 5], over[1, 4] = 1.7e308, -1.7e308
    with pytest.raises(NonFiniteError, match=r"^joints\[:, 5\] - joints\[:, 4\] \(Spine3 -> Neck\): "):
        skeleton.estimate_imu_bone_directions(over, np.tile(ID, (3, 13, 1)))


def test_bone_direction_default_with_a_zero_row_for_a_bone_it_cannot_estimate():
    j = _studio_joints(1.0)
    bq = np.tile(ID, (3, 13, 1))
    with pytest.raises(ArgumentError, match=r"^default\[0\] \(Head\): is a zero vector.*no end joint"):
        skeleton.estimate_imu_bone_directions(j, bq, default=np.zeros((13, 3)))  # before: o_b = 0
    # zero rows only where the bone is estimated anyway are fine
    default = np.zeros((13, 3))
    default[[0, 11, 12]] = skeleton.IMU_BONE_DIRECTION[[0, 11, 12]]
    est = skeleton.estimate_imu_bone_directions(j, bq, default=default)
    np.testing.assert_array_equal(est.table[[0, 11, 12]], skeleton.IMU_BONE_DIRECTION[[0, 11, 12]])


@pytest.mark.parametrize("scale", ["abc", math.nan, -1.0, 0.0, 1j, np.ones(3), None])
def test_h36m_from_studio_junk_scale(scale):
    p, r = np.zeros((21, 3)), np.tile(np.eye(3), (21, 1, 1))
    with pytest.raises(ArgumentError, match=r"^scale: expected a positive finite number"):
        skeleton.h36m_from_studio(p, r, scale)  # before: raw errors, NaN joints or mirrored offsets


def test_h36m_from_studio_non_finite_and_hand_computed():
    p, r = np.zeros((21, 3)), np.tile(np.eye(3), (21, 1, 1))
    with pytest.raises(NonFiniteError, match=r"^positions: "):
        skeleton.h36m_from_studio(p * np.nan, r)
    with pytest.raises(NonFiniteError, match=r"^rotations: "):
        skeleton.h36m_from_studio(p, np.full_like(r, np.inf))
    with pytest.raises(NonFiniteError, match=r"^h36m_from_studio: the joints .*overflow"):
        skeleton.h36m_from_studio(p, r, 1e308)  # before: inf joints
    # identity rotations at the origin: joint 4 (right toe) is the foot's offset x scale
    np.testing.assert_allclose(skeleton.h36m_from_studio(p, r, 2.0)[4], [0.0, -220.0, 100.0])


# ------------------------------------------------------------------------------------------------
# h36m_protocols: split names, frames of a split, converted frames
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name, want",
    [("P1_TEST", (1, "test")), (" protocol2-val ", (2, "val")), ("Protocol 1 Train", (1, "train")),
     ("p2 test", (2, "test")), (np.str_("p1_val"), (1, "val"))],
)  # fmt: skip
def test_split_names_in_odd_case_and_spelling(name, want):
    assert H.parse_split(name) == want and H.is_split(name)


@pytest.mark.parametrize("name", ["p1test", "p3_test", "p1_valid", "p1__test", "", b"p1_test", None, 1, "p１_test"])
def test_unknown_split_names(name):
    assert not H.is_split(name) and not H.is_test_split(name)
    with pytest.raises(ArgumentError, match=r"^split: expected one of p1_train, p1_val, p1_test"):
        H.parse_split(name)


@pytest.mark.parametrize(
    "kw, error, match",
    [
        ({"num_frames": -5}, ArgumentError, r"^num_frames: expected an integer >= 0, got -5"),
        ({"num_frames": 20.7}, ArgumentError, r"^num_frames: "),  # before: 20
        ({"num_frames": "20"}, ArgumentError, r"^num_frames: "),
        ({"num_frames": math.nan}, ArgumentError, r"^num_frames: "),
        ({"num_frames": 1e200}, AllocationError, r"^num_frames: 1e\+200 frames do not fit"),
        ({"stride": 0}, ArgumentError, r"^stride: expected an integer >= 1"),  # before: ZeroDivisionError
        ({"stride": -1}, ArgumentError, r"^stride: "),  # before: no frames
        ({"stride": 2.5}, ArgumentError, r"^stride: "),  # before: every 2nd
        ({"protocols": (3,)}, ArgumentError, r"^protocols\[0\]: expected 1 or 2, got 3"),  # before: KeyError
        ({"protocols": (1.5,)}, ArgumentError, r"^protocols\[0\]: "),
        ({"protocols": "12"}, ArgumentError, r"^protocols: expected a sequence"),
        ({"protocols": None}, ArgumentError, r"^protocols: "),
        ({"subject": "x"}, ArgumentError, r"^subject: "),
    ],
)
def test_convert_frames_junk(kw, error, match):
    args = {"subject": 1, "num_frames": 20, "stride": None, "protocols": (1, 2)} | kw
    with pytest.raises(error, match=match):
        H.convert_frames(**args)


def test_convert_frames_hand_counted():
    np.testing.assert_array_equal(H.convert_frames(9, 200, protocols=2), [0, 64, 128, 192])  # a lone protocol
    np.testing.assert_array_equal(H.convert_frames(9, 12, protocols=(1,)), [0, 5, 10])
    np.testing.assert_array_equal(H.convert_frames("S2", 10.0), [0, 5])  # S2 is in no protocol: every 5th
    np.testing.assert_array_equal(H.convert_frames("S11", 130.0), [0, 64, 128])  # tested in both
    assert H.convert_frames(1, 0).size == 0


def test_split_frame_mask_junk():
    ok = H.split_frame_mask("p1_test", [11, 11, 1], [0, 64, 0], 100)
    np.testing.assert_array_equal(ok, [True, True, False])
    labels = H.split_frame_mask("p1_test", ["S11", "s11", "S1"], [0, 64, 0], 100)  # predictions.npz labels
    np.testing.assert_array_equal(labels, ok)
    with pytest.raises(ArgumentError, match=r"^subjects\[1\]: expected a subject id"):
        H.split_frame_mask("p1_test", ["S11", "Sx"], [0, 64], 100)
    with pytest.raises(ArgumentError, match=r"^frames\[0\]: expected an integer, got 64.5"):  # before: frame 64
        H.split_frame_mask("p1_test", [11], [64.5], 100)
    with pytest.raises(ArgumentError, match=r"^frames\[0\]: expected an integer >= 0, got -64"):  # before: kept
        H.split_frame_mask("p1_test", [11], [-64], 100)
    with pytest.raises(NonFiniteError, match=r"^frames: "):
        H.split_frame_mask("p1_test", [11], [np.nan], 100)
    with pytest.raises(DTypeError, match=r"^frames: expected integers, got a bool array"):
        H.split_frame_mask("p1_test", [11], [True], 100)
    with pytest.raises(ArgumentError, match=r"^frames: values beyond the int64 range"):
        H.split_frame_mask("p1_test", [11], [1e200], 100)
    with pytest.raises(ShapeError, match=r"^subjects, frames, num_frames: "):  # before: broadcast silently
        H.split_frame_mask("p1_test", [11, 11], [0], 100)
    with pytest.raises(ShapeError, match=r"^subjects, frames, num_frames: "):
        H.split_frame_mask("p1_train", [1], [0], [100, 100, 100])
    with pytest.raises(ArgumentError, match=r"^num_frames\[0\]: expected an integer >= 0"):  # before: raw ValueError
        H.split_frame_mask("p1_train", [1], [0], -5)
    # before: a frame past its trial's end landed in the validation split
    with pytest.raises(ArgumentError, match=r"^frames\[0\]: frame 500 is past the end of its trial \(100 frames\)"):
        H.split_frame_mask("p1_val", [1], [500], 100)
    # frames are 0-based: frame 100 of a 100-frame trial is already past its end, frame 99 is its last
    with pytest.raises(ArgumentError, match=r"^frames\[1\]: frame 100 is past the end of its trial \(100 frames\)"):
        H.split_frame_mask("p1_val", [1, 1], [99, 100], 100)
    assert H.split_frame_mask("p1_val", [1], [99], 100).shape == (1,)  # no error for the last frame
    assert H.split_frame_mask("p1_train", [], [], []).shape == (0,)


# ------------------------------------------------------------------------------------------------
# h36m_protocols: the per-action tables
# ------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def poses():
    rng = np.random.default_rng(0)
    pred, gt = rng.normal(size=(6, 17, 3)) * 100, rng.normal(size=(6, 17, 3)) * 100
    subj = [11, 11, 11, 11, 9, 1]
    seqs = ["Directions 1", "Directions 2", "Photo 1", "Photo 1", "Photo 1", "Eating 1"]
    frames = [0, 64, 0, 128, 64, 0]
    return pred, gt, subj, seqs, frames


def test_protocol_table_hand_computed_with_missing_actions(poses):
    pred, gt, subj, seqs, frames = poses
    t = H.protocol_table(pred, gt, subj, seqs, frames, 2)  # test S9, S11; S1 ignored
    e = np.linalg.norm(pred - gt, axis=-1).mean(axis=1)  # per-frame MPJPE, plain numpy
    assert list(t.actions) == ["Directions", "TakingPhoto"]  # the other 13 actions have no frames
    assert t.actions["Directions"] == (pytest.approx(e[:2].mean(), rel=1e-12), 2)
    assert t.actions["TakingPhoto"] == (pytest.approx(e[2:5].mean(), rel=1e-12), 3)
    assert t.mean_of_actions == pytest.approx((e[:2].mean() + e[2:5].mean()) / 2, rel=1e-12)
    assert t.all_frames == pytest.approx(e[:5].mean(), rel=1e-12) and t.num_frames == 5
    same = H.protocol_table(pred, gt, [f"S{s}" for s in subj], seqs, np.asarray(frames, float), 2)
    assert same.to_dict() == t.to_dict()  # subject labels and integral floats read the same
    empty = H.protocol_table(np.zeros((0, 17, 3)), np.zeros((0, 17, 3)), [], [], [], 1)
    assert empty.num_frames == 0 and not empty.actions and math.isnan(empty.mean_of_actions)
    none = H.protocol_table(pred, gt, [1] * 6, seqs, frames, 1)  # no test subject
    assert none.num_frames == 0 and math.isnan(none.all_frames)


@pytest.mark.parametrize("protocol", [1.5, True, "p1", "2", None, 3, 0])
def test_protocol_table_junk_protocol(poses, protocol):
    with pytest.raises(ArgumentError, match=r"^protocol: expected 1 or 2"):  # before: 1.5 and True -> protocol 1
        H.protocol_table(*poses, protocol)


def test_protocol_table_junk(poses):
    pred, gt, subj, seqs, frames = poses
    with pytest.raises(ArgumentError, match=r"^sequences\[2\]: 'Foo 1' \(a test frame of S11\) names no Human3.6M"):
        # before: its frames counted in all_frames but in no action (and no action at all: NaN mean)
        H.protocol_table(pred, gt, subj, seqs[:2] + ["Foo 1"] + seqs[3:], frames, 2)
    ignored = H.protocol_table(pred, gt, subj, seqs[:5] + ["Foo"], frames, 2)  # S1: not a test frame
    assert ignored.num_frames == 5
    nan = pred.copy()
    nan[3, 7, 1] = np.nan
    with pytest.raises(NonFiniteError, match=r"^pred\[3\] \(S11 'Photo 1' frame 128\): .*index \(7, 1\)"):
        H.protocol_table(nan, gt, subj, seqs, frames, 2)
    nan = pred.copy()
    nan[5] = np.nan  # not a test frame: ignored
    assert H.protocol_table(nan, gt, subj, seqs, frames, 2).num_frames == 5
    with pytest.raises(ArgumentError, match=r"^sequences: expected N trial names"):
        H.protocol_table(pred, gt, subj, "abcdef", frames, 2)
    with pytest.raises(ArgumentError, match=r"^frames\[1\]: expected an integer, got 64.9"):  # before: frame 64
        H.protocol_table(pred, gt, subj, seqs, [0, 64.9, 0, 128, 64, 0], 2)
    with pytest.raises(DTypeError, match=r"^pred: .*complex"):  # before: ComplexWarning, real part used
        H.protocol_table(pred + 1j, gt, subj, seqs, frames, 2)
    with pytest.raises(ArgumentError, match=r"^root_relative: expected True or False, got 'no'"):  # before: True
        H.protocol_table(pred, gt, subj, seqs, frames, 2, root_relative="no")
    with pytest.raises(ArgumentError, match=r"^joints: expected 'h36m17' or 'h36m14', got 'h36m15'"):
        H.protocol_table(pred, gt, subj, seqs, frames, 2, joints="h36m15")
    assert H.protocol_table(pred, gt, subj, seqs, frames, 2, joints=" H36M14 ").joints == "h36m14"


def test_protocol_tables_and_format_tables_junk(poses):
    pred, gt, subj, seqs, frames = poses
    meta = {"subject": subj, "sequence": seqs, "frame": frames}
    with pytest.raises(ArgumentError, match=r"^meta: missing column 'sequence'"):  # before: KeyError
        H.protocol_tables({"m": pred}, gt, {"subject": subj, "frame": frames})
    with pytest.raises(ArgumentError, match=r"^predictions: "):  # before: AttributeError
        H.protocol_tables([pred], gt, meta)
    # a generator of protocols served only the first method before
    tabs = H.protocol_tables({"a": pred, "b": gt}, gt, meta, protocols=(p for p in (1, 2)), joints="h36m17")
    assert {m: list(t) for m, t in tabs.items()} == {"a": ["p1/h36m17", "p2/h36m17"], "b": ["p1/h36m17", "p2/h36m17"]}
    assert list(H.protocol_tables({"a": pred}, gt, meta, protocols=2)["a"]) == ["p2/h36m17", "p2/h36m14"]
    text = H.format_tables(tabs, "H36M17")
    assert text.startswith("| action | P1 PA-MPJPE a | P2 MPJPE a | P1 PA-MPJPE b | P2 MPJPE b |")
    with pytest.raises(ArgumentError, match=r"^joints: "):  # before: "(no Human3.6M protocol test frames)"
        H.format_tables(tabs, "h36m15")
    with pytest.raises(ArgumentError, match=r"^tables: "):
        H.format_tables([1, 2])
    with pytest.raises(ArgumentError, match=r"^tables\['a'\]\['p1'\]: expected a ProtocolTable"):
        H.format_tables({"a": {"p1": 5}})


def test_tables_from_empty_or_junk_predictions():
    empty = SimpleNamespace(meta={"camera_subset": []}, gt=[], pred={"stage1": [], "grid_centre": []})
    assert H.tables_from_predictions(empty) == {"stage1": {}}  # before: numpy's "need at least one array"
    with pytest.raises(ArgumentError, match=r"^preds: expected a deepfuse.evaluation.Predictions"):
        H.tables_from_predictions(5)
    with pytest.raises(ArgumentError, match=r"^protocols\[0\]: expected 1 or 2, got 3"):
        H.evaluate_protocols("no-such-weights.safetensors", "no-such-shards", protocols=(3,))  # before the model load


# ------------------------------------------------------------------------------------------------
# property: junk in -> a DeepfuseError, never another exception
# ------------------------------------------------------------------------------------------------

# counts stay small or absurd (a frame count of 1e9 would allocate gigabytes before any error)
_junk_scalars = st.one_of(
    st.none(), st.booleans(), st.integers(-1000, 1000), st.floats(-1e3, 1e3),
    st.complex_numbers(max_magnitude=1e3), st.text(max_size=6), st.binary(max_size=4),
    st.sampled_from([math.nan, math.inf, -math.inf, 1e200, -1e200, 1e-200, 1e308, 2**63, -(2**70), 0.5, 2.5,
                     "p1_test", "S11", "h36m17", "gt", "hull", "auto"]),
)  # fmt: skip


def _array(shape: tuple, kind: str, fill: float) -> np.ndarray:
    if kind == "U":
        return np.full(shape, "x")
    with np.errstate(invalid="ignore"):  # NaN / inf cast to int
        return np.full(shape, fill).astype(kind)


_junk_arrays = st.builds(
    _array,
    st.sampled_from([(), (0,), (3,), (4,), (0, 3), (2, 3), (17, 3), (21, 3), (2, 21, 3), (13, 4), (2, 13, 4), (1, 17, 3)]),
    st.sampled_from(["f8", "i8", "c16", "U", "?", "O"]),
    st.sampled_from([0.0, 1.0, np.nan, np.inf, -1e200, 1e-300]),
)  # fmt: skip
_junk = st.one_of(_junk_scalars, _junk_arrays, st.lists(_junk_scalars, max_size=4))


@pytest.fixture(scope="module")
def small_cams():
    return ring_cameras(n=4, size=(24, 16), f=14.0)


def _calls(cams):
    j21 = np.zeros((2, 21, 3))
    q = np.tile(ID, (2, 13, 1))
    hc = C.HullCenterer(cams, refine=False)
    return [
        lambda x: C.gt_center(x),
        lambda x: C.gt_center(np.ones((3, 3)), "root", x),
        lambda x: C.gt_center(np.ones((3, 3)), x),
        lambda x: C.grid_center(x, joints=np.ones((3, 3))),
        lambda x: C.grid_center("gt_bbox", joints=x),
        lambda x: C.grid_center("previous", previous=x),
        lambda x: C.grid_centers("previous", estimates=x, previous=(0, 0, 0)),
        lambda x: C.grid_centers("previous", estimates=np.ones((2, 3)), previous=x),
        lambda x: C.CaptureArea(x),
        lambda x: C.CaptureArea((0, 0, 0), x),
        lambda x: C.CaptureArea((0, 0, 0), 8, x),
        lambda x: C.CaptureArea.from_cameras(cams, 8, x),
        lambda x: C.HullCenterer(cams, threshold=x),
        lambda x: C.HullCenterer(cams, min_views=x),
        lambda x: C.HullCenterer(cams, matte_step=x),
        lambda x: C.HullCenterer(cams, floor=x),
        lambda x: C.HullCenterer(cams, refine_voxel_size=x),
        lambda x: C.HullCenterer(cams, statistic=x),
        lambda x: C.HullCenterer(cams, refine_resolution=x, refine=True),
        lambda x: C.HullCenterer(x),
        lambda x: hc.batch(x),
        lambda x: hc(np.zeros((4, 16, 24), np.uint8), previous=x),
        lambda x: C.CenterTracker(hc, reseed_every=x),
        lambda x: C.CenterTracker(hc, mode=x),
        lambda x: C.CenterTracker(hc).update(x),
        lambda x: imu.bone_orientation(x, ID, ID),
        lambda x: imu.bone_orientation(ID, ID, x),
        lambda x: skeleton.action_of(x),
        lambda x: skeleton.action_of("Photo 1", x),
        lambda x: skeleton.natural_key(x),
        lambda x: skeleton.h36m_joints14(x),
        lambda x: skeleton.estimate_bone_directions(x, np.tile(ID, (2, 21, 1))),
        lambda x: skeleton.estimate_imu_bone_directions(j21, x),
        lambda x: skeleton.estimate_imu_bone_directions(j21, q, default=x),
        lambda x: skeleton.h36m_from_studio(np.zeros((21, 3)), np.tile(np.eye(3), (21, 1, 1)), x),
        lambda x: H.parse_split(x),
        lambda x: H.convert_frames(x, 10),
        lambda x: H.convert_frames(1, x),
        lambda x: H.convert_frames(1, 10, x),
        lambda x: H.convert_frames(1, 10, None, x),
        lambda x: H.split_frame_mask(x, [11], [0], 10),
        lambda x: H.split_frame_mask("p1_train", x, [0], 10),
        lambda x: H.split_frame_mask("p1_test", [11], x, 10),
        lambda x: H.split_frame_mask("p1_val", [1], [0], x),
        lambda x: H.protocol_table(np.zeros((1, 17, 3)), np.zeros((1, 17, 3)), [11], ["Photo 1"], [0], x),
        lambda x: H.protocol_table(x, np.zeros((1, 17, 3)), [11], ["Photo 1"], [0], 2),
        lambda x: H.protocol_table(np.zeros((1, 17, 3)), np.zeros((1, 17, 3)), x, ["Photo 1"], [0], 2),
        lambda x: H.protocol_table(np.zeros((1, 17, 3)), np.zeros((1, 17, 3)), [11], x, [0], 2),
        lambda x: H.protocol_table(np.zeros((1, 17, 3)), np.zeros((1, 17, 3)), [11], ["Photo 1"], x, 2),
        lambda x: H.protocol_tables({"m": np.zeros((1, 17, 3))}, np.zeros((1, 17, 3)),
                                    {"subject": [11], "sequence": ["Photo 1"], "frame": [0]}, joints=x),
        lambda x: H.format_tables(x),
        lambda x: H.format_tables({}, x),
    ]  # fmt: skip


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_junk_raises_only_deepfuse_errors(small_cams, data):
    calls = _calls(small_cams)
    call = calls[data.draw(st.integers(0, len(calls) - 1), label="call")]
    x = data.draw(_junk, label="junk")
    assert H.is_split(x) in (True, False)  # never raises
    try:
        call(x)
    except DeepfuseError:
        pass


# --- h36m_protocols: the shards of evaluate_protocols ---------------------------------------------


def test_evaluate_protocols_rejects_shards_that_are_no_path_before_the_model_load():
    from deepfuse.h36m_protocols import evaluate_protocols

    # the weights do not exist: reaching the model load would be a FileNotFoundError
    with pytest.raises(DTypeError, match=r"^shards: expected a folder path \(str or os.PathLike\), got bytes$") as ei:
        evaluate_protocols("no-such-weights.safetensors", b"shards")
    assert isinstance(ei.value, TypeError)
    with pytest.raises(DTypeError, match=r"^shards\[1\]: expected a folder path \(str or os.PathLike\), got NoneType"):
        evaluate_protocols("no-such-weights.safetensors", ["a", None])
    with pytest.raises(FileNotFoundError):  # valid shard paths still get to the model load
        evaluate_protocols("no-such-weights.safetensors", ["a", "b"])
