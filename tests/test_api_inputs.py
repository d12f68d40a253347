"""Bad input to the Python-side public API: every junk value raises a
:class:`~deepfuse.errors.DeepfuseError` that names the argument (and the frame or IMU where there
is one), never a raw Python or numpy exception, a silently dropped imaginary part or a silently
wrong result; valid input keeps its exact result (the torch voxeliser against the Rust kernel,
quaternions and bone directions against the computation written out in numpy)."""

from __future__ import annotations

import json
import re
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

import deepfuse as df
from deepfuse import geometry, metrics, packed, quat, skeleton
from deepfuse.errors import (
    ArgumentError,
    CameraError,
    DTypeError,
    FormatError,
    GridError,
    NonFiniteError,
    QuaternionError,
    ShapeError,
)
from deepfuse.inference import Estimator, LoadedModel
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.torch_volumes import multi_channel_volume_batch_torch, multi_channel_volume_torch

pytestmark = pytest.mark.filterwarnings("error::numpy.exceptions.ComplexWarning")

Q_ID = np.tile([1.0, 0, 0, 0], (13, 1))
JUNK = [None, "abc", b"x", 1j, [1, [2]], object(), float("nan"), float("inf"), np.array([1.0, 2.0])]


def _cams(n=2, size=(8, 8)):
    return [df.Camera([[10.0, 0, 3.5], [0, 10.0, 3.5], [0, 0, 1]], np.eye(3), [0, 0, 3000.0], image_size=size,
                      name=c) for c in "abcdefgh"[:n]]  # fmt: skip


def _matte():
    m = np.zeros((8, 8))
    m[2:6, 2:6] = 1.0
    return m


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return DeepFuse(DeepFuseConfig.small(num_cameras=2)).eval()


@pytest.fixture(scope="module")
def spec():
    return df.InputSpec(resolution=32, voxel_size=70.0, num_cameras=2,
                        bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())  # fmt: skip


def _raises_deepfuse(fn, *args, **kwargs):
    """Call ``fn``: it must raise a DeepfuseError (or succeed); anything else fails the test."""
    try:
        fn(*args, **kwargs)
    except df.DeepfuseError as exc:
        return exc
    return None


# --- the torch voxeliser rejects NaN / inf mattes as the Rust one does ------------------------


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_torch_voxeliser_rejects_non_finite_mattes(bad):
    cams, grid = _cams(2), df.VoxelGrid(center=(0, 0, 0), resolution=4, voxel_size=50.0)
    m = np.stack([_matte(), _matte()])
    m[1, 3, 4] = bad
    with pytest.raises(NonFiniteError, match=r"^mattes\[1\]: holds NaN or infinity"):
        df.multi_channel_volume(m, cams, grid)  # the Rust path: the message the torch path copies
    with pytest.raises(NonFiniteError, match=r"^mattes\[1\]: holds NaN or infinity"):
        multi_channel_volume_torch(torch.from_numpy(m), cams, grid)
    batch = torch.from_numpy(np.stack([np.stack([_matte(), _matte()]), m])).float()
    with pytest.raises(NonFiniteError, match=r"^mattes\[1\]\[1\]: holds NaN or infinity"):
        multi_channel_volume_batch_torch(batch, cams, grid)
    # valid float, uint8 and bool mattes: equal to the Rust kernel
    ok = np.stack([_matte(), _matte()])
    for t in (torch.from_numpy(ok), torch.from_numpy((ok * 255).astype(np.uint8)), torch.from_numpy(ok > 0)):
        np.testing.assert_array_equal(multi_channel_volume_torch(t, cams, grid).numpy(),
                                      df.multi_channel_volume(ok, cams, grid))  # fmt: skip


def test_torch_voxeliser_single_frame_names_its_own_shape():
    """A single frame's call names its own (K, H, W) shape, not the batch's (N, K, H, W)."""
    cams, grid = _cams(2), df.VoxelGrid(center=(0, 0, 0), resolution=4, voxel_size=50.0)
    with pytest.raises(ShapeError, match=r"^mattes: expected \(2, H, W\), got shape \(3, 8, 8\)$"):
        multi_channel_volume_torch(torch.zeros((3, 8, 8)), cams, grid)
    with pytest.raises(ShapeError, match=r"^mattes: expected \(N, 2, H, W\), got shape \(1, 3, 8, 8\)$"):
        multi_channel_volume_batch_torch(torch.zeros((1, 3, 8, 8)), cams, grid)


def test_torch_voxeliser_threshold_and_cameras_junk():
    cams, grid = _cams(1), df.VoxelGrid(center=(0, 0, 0), resolution=4, voxel_size=50.0)
    m = torch.zeros((1, 8, 8))
    for thr in ("a", None, float("nan"), 2.0):
        with pytest.raises(ArgumentError, match="^threshold"):
            multi_channel_volume_torch(m, cams, grid, thr)
    for c in (None, 5):
        with pytest.raises(DTypeError, match="^cameras"):
            multi_channel_volume_torch(m, c, grid)


def test_estimator_torch_voxeliser_rejects_non_finite_mattes(net, spec):
    est = Estimator(LoadedModel(net, spec), _cams(2), center="previous", device="cpu", voxeliser="torch")
    est([_matte(), _matte()], Q_ID)  # the next frame is centred on this one's root: no hull
    with pytest.raises(NonFiniteError, match=r"^mattes\[0\]: holds NaN or infinity"):  # camera 0 of the one frame
        est([np.full((8, 8), np.nan)] * 2, Q_ID)


# --- complex input is refused, not cast to its real part -------------------------------------


def test_estimator_refuses_complex_bone_quats_and_centers(net, spec):
    est = Estimator(LoadedModel(net, spec), _cams(2), center="hull", device="cpu")
    m = [_matte(), _matte()]
    with pytest.raises(DTypeError, match="^bone_quats: .*complex"):
        est(m, Q_ID + 1j)
    with pytest.raises(DTypeError, match="^bone_quats: .*complex"):
        est.predict_batch([m], (Q_ID + 1j)[None])
    with pytest.raises(DTypeError, match="^centers: .*complex"):
        est.predict_batch([m], Q_ID[None], np.zeros((1, 3)) + 1j)


def test_sample_refuses_complex_arrays():
    from deepfuse.sample import Sample

    for field in ("bone_quats", "joint_quats"):
        with pytest.raises(DTypeError, match=f"^Sample.{field}: .*complex"):
            Sample(1, "x", 0, **{field: Q_ID + 1j})
    with pytest.raises(DTypeError, match="^Sample.joints: .*complex"):
        Sample(1, "x", 0, joints=np.zeros((21, 3)) + 1j)
    with pytest.raises(DTypeError, match="^Sample.center: .*complex"):
        Sample(1, "x", 0, center=np.zeros(3) + 1j)
    s = Sample(1, "x", 0, bone_quats=Q_ID.tolist(), center=[1, 2, 3])
    assert s.bone_quats.dtype == np.float64 and not s.bone_quats.flags.writeable
    np.testing.assert_array_equal(s.center, [1.0, 2.0, 3.0])


def test_geometry_helpers_refuse_complex():
    p = np.zeros((2, 3)) + 1j
    with pytest.raises(DTypeError, match="^points"):
        geometry.world_to_local(p, np.zeros(3), 0.0)
    with pytest.raises(DTypeError, match="^center"):
        geometry.world_to_local(np.zeros((2, 3)), np.zeros(3) + 1j, 0.0)
    with pytest.raises(DTypeError, match="^local"):
        geometry.local_to_world(p, np.zeros(3), 0.0)
    with pytest.raises(DTypeError, match="^yaw"):
        geometry.local_to_world(np.zeros((2, 3)), np.zeros(3), 1j)
    with pytest.raises(DTypeError, match="^bone_quats"):
        geometry.bone_directions_local(Q_ID + 1j, 0.0)
    with pytest.raises(DTypeError, match="^table"):
        geometry.bone_directions_local(Q_ID, 0.0, skeleton.IMU_BONE_DIRECTION + 1j)
    with pytest.raises(DTypeError, match="^yaw"):
        geometry.rz(1j)


def test_estimate_imu_bone_directions_refuses_complex_and_bad_default():
    rng = np.random.default_rng(0)
    j, q = rng.normal(size=(3, 21, 3)) * 100, quat.normalize(rng.normal(size=(3, 13, 4)))
    ref = skeleton.estimate_imu_bone_directions(j, q)
    with pytest.raises(DTypeError, match="^joints"):
        skeleton.estimate_imu_bone_directions(j + 1j, q)
    with pytest.raises(DTypeError, match="^bone_quats"):
        skeleton.estimate_imu_bone_directions(j, q + 1j)
    with pytest.raises(ShapeError, match="^default"):
        skeleton.estimate_imu_bone_directions(j, q, default=np.zeros(5))
    with pytest.raises(NonFiniteError, match="^default"):
        skeleton.estimate_imu_bone_directions(j, q, default=np.full((13, 3), np.nan))
    with pytest.raises(DTypeError, match="^default"):
        skeleton.estimate_imu_bone_directions(j, q, default="abc")
    again = skeleton.estimate_imu_bone_directions(j, q, default=skeleton.IMU_BONE_DIRECTION)
    np.testing.assert_array_equal(again.table, ref.table)


@pytest.mark.parametrize("bad, cls", [(np.full((4, 4), 0.6 + 5j), DTypeError), (np.full((4, 4), np.nan), NonFiniteError),
                                      (np.full((4, 4), -np.inf), NonFiniteError), (np.full((8, 8), "a"), DTypeError),
                                      (np.full((4, 4), None), DTypeError)])  # fmt: skip
def test_pack_matte_refuses_what_the_kernel_refuses(bad, cls):
    with pytest.raises(cls, match="^matte"):
        packed.pack_matte(bad)
    cam = _cams(1, size=bad.shape[::-1])
    grid = df.VoxelGrid(center=(0, 0, 0), resolution=2, voxel_size=50.0)
    with pytest.raises(cls):
        df.multi_channel_volume([bad], cam, grid)


# --- quaternions with huge or tiny components -------------------------------------------------


@pytest.mark.parametrize("scale", [1e155, 1e300, 1e-170, 1e-300, 5e-324 * 1e10])
def test_bone_directions_local_scales_before_the_norm(scale):
    """Huge and tiny quaternions are no unit quaternions (the design's unit-norm rule): refused
    with their norm, computed scaled first (not inf or 0)."""
    q = np.tile([1.0, 1.0, 0, 0], (13, 1)) / np.sqrt(2.0)
    np.testing.assert_allclose(geometry.bone_directions_local(q, 0.0)[0], [0, 1, 0], atol=1e-15)
    with pytest.raises(QuaternionError, match=r"^bone_quats\[0\]: quaternion .* has norm (\S+), expected a unit") as e:
        geometry.bone_directions_local(q * scale, 0.3)
    norm = float(re.search(r"has norm (\S+),", str(e.value)).group(1))
    assert abs(norm - scale) <= 1e-5 * scale and str(e.value).endswith("; 13 bad in all")


def test_bone_directions_local_normal_values_bit_identical():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(50, 13, 4))
    q *= rng.uniform(0.9991, 1.0009, size=(50, 13, 1)) / np.linalg.norm(q, axis=-1, keepdims=True)  # unit to 1e-3
    yaw = rng.uniform(-3, 3, 50)
    o = skeleton.IMU_BONE_DIRECTION
    qn = q / np.linalg.norm(q, axis=-1, keepdims=True)  # the plain-numpy reference
    w, v = qn[..., :1], qn[..., 1:]
    t = 2.0 * np.cross(v, o)
    want = np.einsum("...bc,...cd->...bd", o + w * t + np.cross(v, t), geometry.rz(yaw))
    np.testing.assert_array_equal(geometry.bone_directions_local(q, yaw), want)


def test_bone_directions_local_messages():
    q = Q_ID.copy()
    q[4] = [1e-170, 1e-170, 0, 0]  # tiny but finite: no unit quaternion
    with pytest.raises(
        QuaternionError, match=r"^bone_quats\[4\]: quaternion .* has norm 1.41421e-170, expected a unit"
    ):
        geometry.bone_directions_local(q, 0.0)
    q[4] = 0.0
    with pytest.raises(QuaternionError, match=r"^bone_quats\[4\]: zero quaternion"):
        geometry.bone_directions_local(q, 0.0)
    q[4] = [np.inf, 0, 0, 0]
    with pytest.raises(QuaternionError, match=r"^bone_quats\[4\]: non-finite quaternion"):
        geometry.bone_directions_local(q, 0.0)


def test_estimator_huge_quaternions_are_not_the_identity(net, spec):
    """Huge quaternions are refused with their norm (not taken for the identity, nor normalised)."""
    est = Estimator(LoadedModel(net, spec), _cams(2), center="hull", device="cpu")
    m = [_matte(), _matte()]
    q = np.tile([1.0, 1.0, 0, 0], (13, 1)) / np.sqrt(2.0)
    ref = est(m, q)["stage2"]
    with pytest.raises(QuaternionError, match=r"^bone_quats\[0\]: quaternion .* has norm 1e\+300, expected a unit"):
        est(m, q * 1e300)
    assert not np.allclose(est(m, Q_ID)["stage2"], ref, atol=1e-3)


def test_unit_rows_and_stable_norm():
    from deepfuse._validate import stable_norm, unit_rows

    x = np.random.default_rng(0).normal(size=(40, 4))
    np.testing.assert_array_equal(unit_rows(x), x / np.linalg.norm(x, axis=-1, keepdims=True))
    np.testing.assert_array_equal(stable_norm(x), np.linalg.norm(x, axis=-1))
    np.testing.assert_allclose(unit_rows(np.array([3e200, 4e200])), [0.6, 0.8])
    np.testing.assert_allclose(stable_norm(np.array([[3e200, 4e200], [3e-200, 4e-200], [0, 0]])), [5e200, 5e-200, 0])


# --- from_axis_angle ----------------------------------------------------------------------


def test_from_axis_angle_bad_input():
    with pytest.raises(DTypeError, match="^angle"):
        quat.from_axis_angle([1, 0, 0], None)
    with pytest.raises(DTypeError, match="^angle"):
        quat.from_axis_angle([1, 0, 0], "a")
    with pytest.raises(DTypeError, match="^angle"):
        quat.from_axis_angle([1, 0, 0], 1j)
    with pytest.raises(NonFiniteError, match="^axis"):
        quat.from_axis_angle([np.nan, 0, 0], 1.0)
    with pytest.raises(NonFiniteError, match="^axis"):
        quat.from_axis_angle([np.inf, 0, 0], 1.0)
    with pytest.raises(NonFiniteError, match="^angle"):
        quat.from_axis_angle([1, 0, 0], np.inf)
    with pytest.raises(ShapeError, match="^axis, angle"):
        quat.from_axis_angle(np.ones((2, 3)), np.ones(3))
    with pytest.raises(ArgumentError, match=r"^axis\[1\]: must be non-zero"):
        quat.from_axis_angle([[1, 0, 0], [0, 0, 0]], 1.0)


def test_from_axis_angle_values():
    got = quat.from_axis_angle([[0, 0, 2.0], [1e300, 0, 0], [1e-300, 0, 0]], np.pi / 2)
    c = np.cos(np.pi / 4)
    np.testing.assert_allclose(got, [[c, 0, 0, c], [c, c, 0, 0], [c, c, 0, 0]], atol=1e-15)
    axis = np.random.default_rng(0).normal(size=(5, 3))
    ang = np.linspace(-3, 3, 5)
    half = ang[:, None] / 2.0
    want = np.concatenate([np.cos(half), np.sin(half) * axis / np.linalg.norm(axis, axis=-1, keepdims=True)], -1)
    np.testing.assert_array_equal(quat.from_axis_angle(axis, ang), want)
    assert quat.from_axis_angle(np.ones((2, 1, 3)), np.ones(4)).shape == (2, 4, 4)  # broadcasting


@pytest.mark.parametrize("shape", ["ab", (-1,), (2.5,), None, 2.0, True])
def test_identity_bad_shape(shape):
    with pytest.raises(ArgumentError, match="^shape"):
        quat.identity(shape)


def test_identity_int_shape():
    np.testing.assert_array_equal(quat.identity(3), np.tile([1.0, 0, 0, 0], (3, 1)))
    np.testing.assert_array_equal(quat.identity(), [1.0, 0, 0, 0])


def test_identity_takes_shapes_as_numpy_does():
    """Shapes given as an integer array or a range, as np.zeros takes them."""
    for shape in (np.array([2, 3]), range(2), [np.int64(2)], np.int32(4)):
        np.testing.assert_array_equal(quat.identity(shape)[..., 0], np.ones(np.zeros(shape).shape))
    with pytest.raises(ArgumentError, match="shape"):
        quat.identity(np.array([1.5]))


# --- metrics -------------------------------------------------------------------------------


def _poses(n=4, j=3, seed=0):
    rng = np.random.default_rng(seed)
    g = rng.normal(size=(n, j, 3)) * 100
    return g + rng.normal(size=g.shape), g


def test_float_joint_indices_are_refused():
    p, g = _poses()
    with pytest.raises(ArgumentError, match=r"joint set 's'.*0\.5"):
        metrics.Evaluator({"s": [0.5, 1.9]}).add(p, g)
    with pytest.raises(ArgumentError, match=r"JointSet 's'.*0\.5"):
        metrics.JointSet("s", (0.5, 1), ("a", "b"))
    with pytest.raises(ArgumentError, match="^root_joint"):
        metrics.Evaluator(root_joint=1.5)
    with pytest.raises(ArgumentError, match="^root_joint"):
        metrics.Evaluator(root_joint="a")
    ev = metrics.Evaluator({"s": [0.0, 1.0]}, root_joint=1.0)  # integral floats keep working
    ev.add(p, g)
    assert ev.joint_sets[0].indices == (0, 1) and ev.root_joint == 1


@pytest.mark.parametrize("stride", [0, "a", None, 1.5, True])
def test_evaluator_stride(stride):
    with pytest.raises(ArgumentError, match="^stride"):
        metrics.Evaluator(stride=stride)


def test_evaluator_state_errors():
    p, g = _poses()
    with pytest.raises(ArgumentError, match="no frames"):
        metrics.Evaluator().result()
    with pytest.raises(ArgumentError, match="^predictions"):
        metrics.Evaluator().add({}, g)


def test_evaluator_records_refuse_complex():
    p, g = _poses()
    with pytest.raises(DTypeError, match=r"^records\[0\]\['gt'\]: .*complex"):
        metrics.Evaluator().add_records([{"gt": g[0] + 1j, "predictions": {"m": p[0]}}])
    with pytest.raises(DTypeError, match=r"^records\[1\]\['predictions'\]\['m'\]: .*complex"):
        metrics.Evaluator().add_records([{"gt": g[i], "predictions": {"m": p[i] + (1j if i else 0)}} for i in range(2)])


def test_pa_mpjpe_huge_and_tiny_coordinates():
    p, g = _poses(j=5)
    ref = metrics.pa_mpjpe(p, g)
    for s in (1e200, 1e-200):
        np.testing.assert_allclose(metrics.pa_mpjpe(p * s, g * s), ref * s, rtol=1e-9)
    np.testing.assert_array_equal(metrics.pa_mpjpe(p, g), ref)  # normal values: the same result


def test_metrics_readers_name_the_file(tmp_path):
    f = tmp_path / "foreign.csv"
    f.write_text("a,b\n1,2\n")
    with pytest.raises(FormatError, match="foreign.csv"):
        metrics.read_csv(f)
    for i, content in enumerate((b"{", b"\xff\xfe\x00", b"[1, 2]", b'{"columns": 5}')):
        j = tmp_path / f"junk{i}.json"
        j.write_bytes(content)
        with pytest.raises(FormatError, match=f"junk{i}.json"):
            metrics.read_json(j)


def test_format_table_precision():
    p, g = _poses()
    res = metrics.evaluate_predictions({"m": p}, g)
    for bad in (-1, "a", None, 1.5):
        with pytest.raises(ArgumentError, match="^precision"):
            metrics.format_table(res, precision=bad)
    assert metrics.format_table(res, precision=2.0) == metrics.format_table(res, precision=2)


# --- LoadedModel against model.config; zero bone directions ----------------------------------


def test_loaded_model_checks_spec_against_config(net, spec):
    import dataclasses

    LoadedModel(net, spec)
    for change, what in ((dict(num_joints=17, joint_set="h36m17"), "joints"), (dict(num_cameras=3), "cameras"),
                         (dict(resolution=48), "pooled"),
                         (dict(bone_directions=[[0, 0, 1.0]] * 5), "5 IMU bone directions")):  # fmt: skip
        with pytest.raises(ArgumentError, match=what):
            LoadedModel(net, dataclasses.replace(spec, **change))
    with pytest.raises(DTypeError, match="^spec"):
        LoadedModel(net, spec.to_dict())
    with pytest.raises(DTypeError, match="^model"):
        LoadedModel(None, spec)


def test_input_spec_refuses_zero_bone_directions():
    table = skeleton.IMU_BONE_DIRECTION.tolist()
    table[3] = [0.0, 0.0, 0.0]
    with pytest.raises(ArgumentError, match=r"^InputSpec\.bone_directions\[3\]: zero"):
        df.InputSpec(bone_directions=table)


# --- Camera and VoxelGrid ----------------------------------------------------------------------


@pytest.mark.parametrize("size", [(2_000_000, 68), (68, 1_048_577), (1e300, 1e300)])
def test_camera_image_size_limit(size):
    with pytest.raises(CameraError, match=r"^Camera\(c\)\.image_size: .*1048576"):
        df.Camera(np.eye(3), np.eye(3), [0, 0, 1.0], image_size=size, name="c")


def test_camera_image_size_at_the_limit():
    cam = df.Camera(np.eye(3), np.eye(3), [0, 0, 1.0], image_size=(1_048_576, 1), name="c")
    assert cam.image_size == (1_048_576, 1)
    assert np.isfinite(cam.project([[0.0, 0.0, 0.0]])).all()


@pytest.mark.parametrize("kw", [dict(resolution="abc"), dict(resolution=None), dict(resolution=float("nan")),
                                dict(resolution=float("inf")), dict(resolution=np.array([8])),
                                dict(voxel_size="x"), dict(voxel_size=None), dict(voxel_size=1j)])  # fmt: skip
def test_voxel_grid_junk(kw):
    with pytest.raises(GridError, match=f"^VoxelGrid.{next(iter(kw))}"):
        df.VoxelGrid(**kw)


def test_voxel_grid_methods_junk():
    grid = df.VoxelGrid(resolution=8)
    for f in (None, float("nan"), "a", 3):
        with pytest.raises(GridError, match="^VoxelGrid.downsample"):
            grid.downsample(f)
    for c in (5.0, None, "abc", (1, 2)):
        with pytest.raises((ShapeError, DTypeError), match="^center"):
            grid.with_center(c)
    with pytest.raises(NonFiniteError, match="^center"):
        grid.with_center((0, 0, np.nan))
    assert grid.with_center(np.array([1, 2, 3])) == df.VoxelGrid((1.0, 2.0, 3.0), 0.0, 8, 35.0)


def test_camera_junk():
    cam = _cams(1)[0]
    for f in ("x", None, 1j):
        with pytest.raises(CameraError, match=r"^Camera\(a\)\.scaled"):
            cam.scaled(f)
    with pytest.raises(CameraError, match="dist_model"):
        df.Camera(np.eye(3), np.eye(3), [0, 0, 1.0], dist_model=["none"])
    d = cam.to_dict()
    assert df.Camera.from_dict(d) == cam
    with pytest.raises(ArgumentError, match="'R'"):
        df.Camera.from_dict({"K": d["K"]})
    with pytest.raises(DTypeError, match="^Camera.from_dict"):
        df.Camera.from_dict(None)


# --- InputSpec ---------------------------------------------------------------------------------


@pytest.mark.parametrize("kw, cls", [(dict(resolution="a"), ArgumentError), (dict(resolution=None), ArgumentError),
                                     (dict(voxel_size="a"), ArgumentError), (dict(voxel_size=None), ArgumentError),
                                     (dict(threshold="a"), ArgumentError), (dict(threshold=None), ArgumentError),
                                     (dict(bone_directions=[[1, 0, 0], [1, 0]]), DTypeError),
                                     (dict(bone_directions="abc"), DTypeError),
                                     (dict(bone_directions=[[1, 0, np.nan]]), NonFiniteError),
                                     (dict(camera_names=None), DTypeError), (dict(camera_names="ab"), DTypeError)])  # fmt: skip
def test_input_spec_junk(kw, cls):
    with pytest.raises(cls, match=f"^InputSpec.{next(iter(kw))}"):
        df.InputSpec(**kw)


def test_input_spec_json_junk():
    for text in ("{", "[1]", "5", "null"):
        with pytest.raises(ArgumentError, match="^InputSpec"):
            df.InputSpec.from_json(text)
    s = df.InputSpec(bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())
    assert df.InputSpec.from_json(s.to_json()) == s


# --- Estimator -----------------------------------------------------------------------------------


def test_estimator_junk(net, spec):
    lm = LoadedModel(net, spec)
    with pytest.raises(DTypeError, match="^model"):
        Estimator(None, _cams(2), device="cpu")
    with pytest.raises(DTypeError, match="^cameras"):
        Estimator(lm, None, device="cpu")
    with pytest.raises(DTypeError, match=r"^cameras\[1\]"):
        Estimator(lm, [_cams(1)[0], "b"], device="cpu")
    est = Estimator(lm, _cams(2), center="hull", device="cpu")
    m = [_matte(), _matte()]
    for q in ("abc", [[1, 0, 0, 0], [1, 0]]):
        with pytest.raises(DTypeError, match="^bone_quats"):
            est(m, q)
    for mm in (None, 5):
        with pytest.raises(DTypeError, match="^mattes"):
            est.predict_batch(mm, Q_ID[None])
    with pytest.raises(DTypeError, match="^centers"):
        est.predict_batch([m], Q_ID[None], "abc")
    with pytest.raises(DTypeError, match="^bone_quats"):
        est.predict_batch([], "x")
    with pytest.raises(NonFiniteError, match=r"^centers\[1\]: .*frame 1"):
        est.predict_batch([m, m], np.stack([Q_ID, Q_ID]), [[0, 0, 0], [0, np.nan, 0]])
    assert est.predict_batch([], None)["stage2"].shape == (0, 21, 3)


# --- volumes and packed -----------------------------------------------------------------------


def test_volumes_junk_cameras_and_grids():
    cams, grid = _cams(1), df.VoxelGrid(resolution=2, voxel_size=50.0)
    m = [_matte()]
    for c in (None, 5):
        with pytest.raises(DTypeError, match="^cameras"):
            df.multi_channel_volume(m, c, grid)
        with pytest.raises(DTypeError, match="^cameras"):
            df.multi_channel_volume_packed([packed.pack_matte(m[0])], c, grid)
    gen = (c for c in cams)  # a generator of cameras is used once, not consumed twice
    np.testing.assert_array_equal(df.multi_channel_volume(m, gen, grid), df.multi_channel_volume(m, cams, grid))
    gen = (c for c in cams)
    np.testing.assert_array_equal(df.multi_channel_volume_batch([m], gen, grid),
                                  df.multi_channel_volume_batch([m], cams, grid))  # fmt: skip
    for g in (None, 5):
        with pytest.raises(DTypeError, match="^grids"):
            df.multi_channel_volume_batch([m], cams, g)
        with pytest.raises(DTypeError, match="^grids"):
            df.multi_channel_volume_packed_batch([[packed.pack_matte(m[0])]], cams, g)


def test_pack_matte_junk_arguments():
    m = _matte()
    for thr in ("a", None, float("nan"), -0.1):
        with pytest.raises(ArgumentError, match="^threshold"):
            packed.pack_matte(m, thr)
    for margin in (None, float("nan"), float("inf"), -1, 1.5, "2"):
        with pytest.raises(ArgumentError, match="^margin"):
            packed.pack_matte(m, 0.5, margin)
    a, b = packed.pack_matte(m, 0.5, 2.0), packed.pack_matte(m, 0.5, 2)
    assert (a.x0, a.y0, a.w, a.h) == (b.x0, b.y0, b.w, b.h) == (0, 0, 8, 8)
    np.testing.assert_array_equal(a.bits, b.bits)
    for p in (None, np.zeros((4, 4))):
        with pytest.raises(DTypeError, match="^p"):
            packed.unpack_matte(p)


# --- skeleton and quat -----------------------------------------------------------------------


def test_skeleton_helpers_raise_deepfuse_errors():
    with pytest.raises(ShapeError, match="^joints"):
        skeleton.h36m_joints14(np.zeros((3, 5, 3)))
    with pytest.raises(ArgumentError, match="^dataset"):
        skeleton.action_of("walking2", "coco")
    with pytest.raises(ShapeError, match="^positions"):
        skeleton.h36m_from_studio(np.zeros((21, 3)), np.zeros((20, 3, 3)))
    with pytest.raises(ShapeError, match="^joints"):
        skeleton.estimate_bone_directions([[0]], [[0]])
    with pytest.raises(DTypeError, match="^joints"):
        skeleton.estimate_bone_directions("abc", np.zeros((1, 21, 4)))


# --- properties: any junk in -> a DeepfuseError out -----------------------------------------


JUNK_ST = st.one_of(st.sampled_from(JUNK), st.floats(allow_nan=True), st.text(max_size=3), st.integers(-3, 3),
                    st.lists(st.floats(), max_size=4))  # fmt: skip


@given(junk=JUNK_ST)
def test_any_junk_raises_a_deepfuse_error(junk):
    with warnings.catch_warnings():  # a cast that drops data or a deprecated conversion is a failure too
        warnings.simplefilter("error", DeprecationWarning)
        warnings.simplefilter("ignore", RuntimeWarning)  # NaN in, NaN out is fine where no check applies
        grid = df.VoxelGrid(resolution=2, voxel_size=50.0)
        cam = _cams(1)[0]
        for fn in (
            lambda: df.VoxelGrid(resolution=junk), lambda: df.VoxelGrid(voxel_size=junk), lambda: df.VoxelGrid(center=junk),
            lambda: grid.downsample(junk), lambda: grid.with_center(junk), lambda: cam.scaled(junk),
            lambda: df.InputSpec(resolution=junk), lambda: df.InputSpec(voxel_size=junk),
            lambda: df.InputSpec(threshold=junk), lambda: df.InputSpec(bone_directions=junk),
            lambda: df.InputSpec(camera_names=junk), lambda: quat.from_axis_angle(junk, 1.0),
            lambda: quat.from_axis_angle([1, 0, 0], junk), lambda: quat.identity(junk),
            lambda: packed.pack_matte(_matte(), junk), lambda: packed.pack_matte(_matte(), 0.5, junk),
            lambda: packed.pack_matte(junk), lambda: packed.unpack_matte(junk),
            lambda: geometry.bone_directions_local(junk, 0.0), lambda: geometry.world_to_local(junk, junk, junk),
            lambda: metrics.Evaluator(stride=junk), lambda: metrics.Evaluator(root_joint=junk),
            lambda: df.multi_channel_volume([_matte()], junk, grid), lambda: df.multi_channel_volume_batch([[_matte()]], [cam], junk),
            lambda: df.Camera(np.eye(3), np.eye(3), [0, 0, 1.0], image_size=junk),
            lambda: df.Camera(np.eye(3), np.eye(3), [0, 0, 1.0], dist_model=junk),
        ):  # fmt: skip
            _raises_deepfuse(fn)


@given(scale=st.floats(1e-300, 1e300), near=st.floats(-0.999e-3, 0.999e-3),
       q=st.lists(st.floats(-1, 1), min_size=4, max_size=4))  # fmt: skip
def test_bone_directions_are_scale_invariant(scale, near, q):
    """Within 1e-3 of unit norm the scale does not matter; further off it is refused."""
    q = np.asarray(q)
    if np.abs(q).max() < 1e-3:
        return
    qq = np.tile(q / np.linalg.norm(q), (13, 1))
    np.testing.assert_allclose(geometry.bone_directions_local(qq * (1 + near), 0.5),
                               geometry.bone_directions_local(qq, 0.5), atol=1e-12)  # fmt: skip
    if abs(scale - 1) > 1.001e-3:
        with pytest.raises(QuaternionError, match="expected a unit quaternion"):
            geometry.bone_directions_local(qq * scale, 0.5)


def test_json_roundtrip_still_works(tmp_path):
    p, g = _poses()
    res = metrics.evaluate_predictions({"m": p}, g)
    metrics.write_json(res, tmp_path / "r.json")
    assert metrics.read_json(tmp_path / "r.json") == res
    metrics.write_csv(res, tmp_path / "r.csv")
    assert len(metrics.read_csv(tmp_path / "r.csv")) == len(res.rows)
    assert json.loads((tmp_path / "r.json").read_text())["columns"] == list(metrics.RESULT_COLUMNS)
