"""Edge cases of the inference and model entry points, each refused with deepfuse's own error
naming the argument:

* ``model_input`` of no sample gives B = 0 arrays; an unknown device is an ArgumentError naming
  ``device`` (None: CUDA when available); a camera mask that is not one weight per camera, and
  centres or yaws that are not one per volume, are ShapeErrors naming them, while one centre and
  yaw for the whole batch are broadcast;
* ``pvh_from_mcv`` takes numpy volumes as ``model_input`` does, and names ``mcv`` or ``present``;
* ``DeepFuse.forward`` and ``bone_volumes`` raise DTypeError, ShapeError or ArgumentError naming
  the argument (a TypeError or ValueError still); array-like bone directions give the tensor's
  output exactly;
* ``Estimator(center=...)`` takes only its documented names.

References for valid input: a numpy 2^3 mean pool (camera mask), the numpy minimum over the present
cameras (visual hull) and a hand-computed bone volume."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse import skeleton
from deepfuse.inference import as_loaded, model_input, pvh_from_mcv, resolve_device, voxelise
from deepfuse.model import DeepFuse, DeepFuseConfig, bone_volumes
from deepfuse.sample import InputSpec, Sample

TINY = dict(num_cameras=8, input_resolution=16, voxel_size=140.0, heatmap_resolution=8, stem_channels=4, stem_stride=1,
            channels=8, channel_increase=4, depth=1, num_blocks=1)  # fmt: skip
SPEC = InputSpec(resolution=32, voxel_size=70.0, center="gt", bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())
PVH = InputSpec(resolution=32, voxel_size=70.0, volume="pvh")


def _sample(seed: int = 0) -> Sample:
    rng = np.random.default_rng(seed)
    mcv = (rng.random((8, 32, 32, 32)) > 0.7).astype(np.uint8)
    q = rng.normal(size=(13, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)  # unit quaternions, as the model input requires
    return Sample(1, "walking2", seed, mcv=mcv, bone_quats=q, center=[10.0, -20.0, 900.0], yaw=0.25)


def _mean_pool(v: np.ndarray) -> np.ndarray:
    """(..., 32, 32, 32) -> (..., 16, 16, 16): the mean of each 2^3 block (numpy)."""
    return v.reshape(*v.shape[:-3], 16, 2, 16, 2, 16, 2).astype(np.float64).mean(axis=(-5, -3, -1))


# ------------------------------------------------------------------------------------------------
# model_input
# ------------------------------------------------------------------------------------------------


def test_model_input_of_an_empty_batch_is_a_batch_of_none():
    """No sample gives B = 0 arrays, as voxelise([]) does, not numpy's "need at least one array to
    stack"; with and without bone directions, and for a collated batch of 0 volumes too."""
    fusion = DeepFuseConfig(**TINY)
    inp = model_input([], SPEC, fusion, "cpu")
    assert inp.mcv.shape == (0, 8, 16, 16, 16) and inp.mcv.dtype == torch.float32
    assert inp.bone_dirs is not None and inp.bone_dirs.shape == (0, 13, 3) and inp.bone_dirs.dtype == torch.float32
    assert inp.target is None
    assert inp.centers.shape == (0, 3) and inp.yaws.shape == (0,)
    assert inp.to_world(np.zeros((0, 21, 3))).shape == (0, 21, 3)
    assert voxelise([], SPEC).shape == (0, 8, 32, 32, 32)  # the sibling it mirrors
    vision = DeepFuseConfig(**{**TINY, "num_cameras": 1, "vision_only": True})
    inp = model_input([], PVH, vision, "cpu")
    assert inp.mcv.shape == (0, 1, 16, 16, 16) and inp.bone_dirs is None
    batch = {"mcv": torch.zeros(0, 8, 32, 32, 32, dtype=torch.uint8), "center": np.zeros((0, 3)), "yaw": np.zeros(0)}
    assert model_input(batch, SPEC, DeepFuseConfig(**TINY, vision_only=True), "cpu").mcv.shape == (0, 8, 16, 16, 16)


def test_model_input_devices_go_through_resolve_device():
    """An unknown device string is an ArgumentError naming ``device`` (not torch's RuntimeError
    listing every device type); None means "CUDA when available", as everywhere else."""
    cfg = DeepFuseConfig(**TINY)
    for bad in ("gpu", "mps", 3.5):
        with pytest.raises(df.ArgumentError, match=r"^device: expected cpu, cuda or cuda:N"):
            model_input([_sample()], SPEC, cfg, bad)
    inp = model_input([_sample()], SPEC, cfg, None)
    assert inp.mcv.device == resolve_device(None)
    assert model_input([_sample()], SPEC, cfg, torch.device("cpu")).mcv.device.type == "cpu"


def test_model_input_camera_mask_of_the_wrong_length_is_named():
    """A mask that is not one weight per camera is a ShapeError naming ``camera_mask`` (not torch's
    "size of tensor a (8) must match"), on the pvh path and in a batch too; a non-numeric or NaN one
    is refused as well; the valid mask zeroes exactly the channels left out (numpy mean-pool
    reference)."""
    cfg = DeepFuseConfig(**TINY)
    s = _sample()
    for bad in ([1, 1, 0], np.ones(9), np.ones((1, 8))):
        with pytest.raises(df.ShapeError, match=r"^camera_mask: expected shape \(8,\), one weight per camera"):
            model_input([s], SPEC, cfg, "cpu", camera_mask=bad)
    with pytest.raises(df.ShapeError, match=r"^camera_mask: expected shape \(8,\)"):  # the pvh path too
        model_input([s], PVH, DeepFuseConfig(**{**TINY, "num_cameras": 1}), "cpu", camera_mask=[1, 0])
    with pytest.raises(df.DTypeError, match="^camera_mask"):
        model_input([s], SPEC, cfg, "cpu", camera_mask=["a"] * 8)
    with pytest.raises(df.NonFiniteError, match="^camera_mask"):
        model_input([s], SPEC, cfg, "cpu", camera_mask=[1.0] * 7 + [np.nan])
    mask = np.array([1, 0, 1, 1, 0, 1, 1, 1])
    got = model_input([s], SPEC, cfg, "cpu", camera_mask=mask).mcv[0].numpy()
    np.testing.assert_allclose(got, _mean_pool(s.mcv) * mask[:, None, None, None], rtol=0, atol=1e-7)
    batch = {"mcv": torch.from_numpy(s.mcv[None]), "camera_mask": np.ones((1, 5), bool)}
    with pytest.raises(df.ShapeError, match=r"camera_mask.* must be \(1, 8\)"):
        model_input(batch, PVH, DeepFuseConfig(**{**TINY, "num_cameras": 1}), "cpu")


def test_model_input_centres_and_yaws_must_match_the_volumes():
    """Centres or yaws that are not one per volume are ShapeErrors naming them (not numpy's
    broadcast ValueError); one centre (and one yaw) for the whole batch is broadcast, one per
    volume taken as it is."""
    cfg = DeepFuseConfig(**{**TINY, "vision_only": True})
    mcv = torch.zeros(2, 8, 32, 32, 32, dtype=torch.uint8)
    with pytest.raises(df.ShapeError, match=r"^center: expected \(1, 3\) grid centres \(mm\).*got shape \(2, 3\)"):
        model_input({"mcv": mcv[:1], "center": np.zeros((2, 3))}, SPEC, cfg, "cpu")
    with pytest.raises(df.ShapeError, match=r"^center: expected \(2, 3\).*got shape \(4,\)"):
        model_input({"mcv": mcv, "center": np.zeros(4)}, SPEC, cfg, "cpu")
    with pytest.raises(df.ShapeError, match=r"^center: expected \(2, 3\).*got shape \(6, 3\)"):
        model_input({"mcv": mcv, "center": np.zeros((6, 3))}, SPEC, cfg, "cpu")  # a whole number of rows
    with pytest.raises(df.ShapeError, match=r"^yaw: expected \(2,\) grid yaws \(radians\).*got shape \(3,\)"):
        model_input({"mcv": mcv, "center": np.zeros((2, 3)), "yaw": [0.0, 1.0, 2.0]}, SPEC, cfg, "cpu")
    with pytest.raises(df.DTypeError, match="^center"):
        model_input({"mcv": mcv, "center": "origin"}, SPEC, cfg, "cpu")
    inp = model_input({"mcv": mcv, "center": torch.tensor([1.0, 2.0, 3.0]), "yaw": 0.5}, SPEC, cfg, "cpu")
    np.testing.assert_array_equal(inp.centers, [[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])
    np.testing.assert_array_equal(inp.yaws, [0.5, 0.5])
    inp = model_input({"mcv": mcv, "center": [[1, 2, 3], [4, 5, 6]], "yaw": [0.1, 0.2]}, SPEC, cfg, "cpu")
    np.testing.assert_array_equal(inp.centers, [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    np.testing.assert_array_equal(inp.yaws, [0.1, 0.2])


# ------------------------------------------------------------------------------------------------
# pvh_from_mcv, DeepFuse.forward, bone_volumes
# ------------------------------------------------------------------------------------------------


def test_pvh_from_mcv_takes_numpy_arrays_as_model_input_does():
    """A numpy volume is taken as a CPU tensor, as model_input takes it (not an AttributeError
    'dim'): the minimum over the present cameras (numpy reference); a bad ``mcv`` or ``present`` is
    refused naming it."""
    rng = np.random.default_rng(1)
    mcv = (rng.random((2, 3, 4, 4, 4)) > 0.3).astype(np.uint8)
    got = pvh_from_mcv(mcv)
    assert isinstance(got, torch.Tensor) and got.dtype == torch.uint8 and got.shape == (2, 1, 4, 4, 4)
    np.testing.assert_array_equal(got.numpy(), mcv.min(axis=1, keepdims=True))
    present = [[True, False, True], [False, False, False]]
    got = pvh_from_mcv(mcv, np.array(present)).numpy()
    np.testing.assert_array_equal(got[0, 0], mcv[0, [0, 2]].min(axis=0))
    np.testing.assert_array_equal(got[1], 0)  # no camera present
    np.testing.assert_array_equal(pvh_from_mcv(mcv, present).numpy(), got)  # a nested list works too
    assert pvh_from_mcv(mcv[:, :, ::-1].astype(">f4")).dtype == torch.float32  # reversed, big-endian
    for bad, kind in ((None, "NoneType"), ("abc", "str"), (np.array([["a"]]), "dtype <U1")):
        with pytest.raises(df.DTypeError, match=rf"^pvh_from_mcv: mcv: .*{kind}"):
            pvh_from_mcv(bad)
    with pytest.raises(df.DTypeError, match=r"^pvh_from_mcv: mcv: expected a real tensor, got torch.complex64"):
        pvh_from_mcv(torch.zeros(1, 2, 2, 2, 2, dtype=torch.complex64))
    with pytest.raises(df.DTypeError, match=r"^pvh_from_mcv: present"):
        pvh_from_mcv(mcv, "yes")
    with pytest.raises(df.ShapeError, match="present"):
        pvh_from_mcv(mcv, np.ones((2, 2), bool))


def test_forward_raises_deepfuse_errors_naming_the_argument():
    """A bad ``mcv`` or ``bone_dirs`` raises a DeepfuseError subclass naming it that is a TypeError
    or ValueError too (a short list of bone directions is a ShapeError, not an AttributeError)."""
    torch.manual_seed(0)
    cfg = DeepFuseConfig(**TINY)
    net = DeepFuse(cfg).eval()
    mcv = (torch.rand(2, 8, 16, 16, 16) > 0.6).to(torch.uint8)
    dirs = torch.nn.functional.normalize(torch.randn(2, 13, 3), dim=-1)
    cases = [
        ((mcv.numpy(), dirs), df.DTypeError, r"^DeepFuse: mcv: expected a torch.Tensor, got ndarray"),
        ((mcv.to(torch.complex64), dirs), df.DTypeError, r"^DeepFuse: mcv: expected a real tensor"),
        ((mcv[:, :4], dirs), df.ShapeError, r"^DeepFuse: mcv must have shape \(B, 8, 16, 16, 16\)"),
        ((mcv, None), df.ArgumentError, r"^DeepFuse: bone_dirs \(B, num_imus, 3\) is required"),
        ((mcv, dirs[:, :12]), df.ShapeError, r"^DeepFuse: bone_dirs must have shape \(2, 13, 3\), got \(2, 12, 3\)"),
        ((mcv, dirs.tolist()[:1]), df.ShapeError, r"^DeepFuse: bone_dirs must have shape \(2, 13, 3\)"),
        ((mcv, "up"), df.DTypeError, r"^DeepFuse: bone_dirs: expected a tensor or numeric array, got str"),
        ((mcv, [[1, 2], [3]]), df.DTypeError, r"^DeepFuse: bone_dirs: cannot be converted"),
        ((mcv, dirs.to(torch.complex64)), df.DTypeError, r"^DeepFuse: bone_dirs: expected a real tensor"),
    ]
    for args, err, match in cases:
        with pytest.raises(err, match=match) as info:
            net(*args)
        assert isinstance(info.value, TypeError if err is df.DTypeError else ValueError)
    with torch.no_grad():
        want = net(mcv, dirs)
        for other in (dirs.tolist(), dirs.numpy(), dirs.double().numpy()):  # array-likes: the same network output
            got = net(mcv, other)
            torch.testing.assert_close(got["j2"], want["j2"], rtol=0, atol=0)
            torch.testing.assert_close(got["bones"], want["bones"], rtol=0, atol=0)


def test_bone_volumes_raises_deepfuse_errors_naming_the_argument():
    a, d = torch.zeros(2, 3), torch.tensor([[1.0, 0, 0], [0, 0, 1]])
    with pytest.raises(df.DTypeError, match=r"^bone_volumes: starts: expected a torch.Tensor, got ndarray"):
        bone_volumes(a.numpy(), d, 8, 10.0, 5.0)
    with pytest.raises(df.DTypeError, match=r"^bone_volumes: directions: expected a torch.Tensor, got list"):
        bone_volumes(a, d.tolist(), 8, 10.0, 5.0)
    with pytest.raises(df.DTypeError, match=r"^bone_volumes: directions: expected a real tensor"):
        bone_volumes(a, d.to(torch.complex128), 8, 10.0, 5.0)
    with pytest.raises(df.ShapeError, match=r"^bone_volumes: starts and directions .* got \(2, 3\) and \(3, 3\)"):
        bone_volumes(a, torch.ones(3, 3), 8, 10.0, 5.0)
    for kw, name in (
        (dict(resolution=8.0), "resolution"), (dict(resolution=0), "resolution"), (dict(resolution=True), "resolution"),
        (dict(voxel_size=0.0), "voxel_size"), (dict(voxel_size="10"), "voxel_size"),
        (dict(voxel_size=float("inf")), "voxel_size"), (dict(radius=-5.0), "radius"), (dict(radius="5"), "radius"),
        (dict(radius=True), "radius"), (dict(radius=float("nan")), "radius"), (dict(max_length=-1.0), "max_length"),
        (dict(max_length="2"), "max_length"), (dict(soft=True, temperature=0.0), "temperature"),
        (dict(soft=True, temperature=None), "temperature"),
    ):  # fmt: skip
        args = {"resolution": 8, "voxel_size": 10.0, "radius": 5.0, **kw}
        with pytest.raises(df.ArgumentError, match=rf"^bone_volumes: {name} must be"):
            bone_volumes(a, d, **args)
    # valid input: a bone along +x from the centre of a 3^3 grid of 1 mm, radius 0.5 mm
    v = bone_volumes(torch.zeros(1, 3), torch.tensor([[2.0, 0, 0]]), np.int64(3), np.float32(1.0), 0.5)[0]
    want = np.zeros((3, 3, 3))
    want[1:, 1, 1] = 1.0  # the voxel centres at x = 0 and 1 mm lie on the half-line
    np.testing.assert_array_equal(v.numpy(), want)
    assert bone_volumes(a, d, 8, 10.0, 5.0, temperature=0.0).shape == (2, 8, 8, 8)  # temperature unused: not soft


# ------------------------------------------------------------------------------------------------
# Estimator(center=...)
# ------------------------------------------------------------------------------------------------


def test_estimator_center_is_one_of_its_names():
    """A fixed point as ``center`` is no documented value (fixed centres go to predict_batch): it is
    an ArgumentError naming ``center`` and predict_batch, as any other non-name is, not numpy's
    "truth value of an array is ambiguous"; ``tracked`` is read as ``previous``."""
    from reference import random_camera

    rng = np.random.default_rng(0)
    cams = [random_camera(rng, size=(40, 30), name=f"cam{k}") for k in range(8)]
    loaded = as_loaded(DeepFuse(DeepFuseConfig(**TINY)), spec=SPEC)
    for bad in (np.array([0.0, 0.0, 900.0]), [0.0, 0.0, 900.0], np.array(["hull"]), None, 3, "HULL", "gt"):
        with pytest.raises(df.ArgumentError, match=r"^center: expected 'hull' or 'previous' \(tracking\)") as info:
            df.Estimator(loaded, cams, center=bad, device="cpu")
        assert "predict_batch" in str(info.value)
    for name, want in (("hull", "hull"), ("previous", "previous"), ("tracked", "previous"), (np.str_("hull"), "hull")):
        est = df.Estimator(loaded, cams, center=name, device="cpu")
        assert est.center == want and est.tracker.mode == want
