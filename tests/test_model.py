"""Tests of the PyTorch model (python/deepfuse/model.py): fast, CPU, tiny configurations."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import torch

import deepfuse
from deepfuse.errors import ArgumentError, DTypeError, ShapeError
from deepfuse.model import (
    DeepFuse,
    DeepFuseConfig,
    bone_volumes,
    gaussian_heatmaps,
    hard_argmax_3d,
    heatmap_mse_loss,
    index_to_local,
    local_to_index,
    pose_loss,
    soft_argmax_3d,
)


def tiny(**kw) -> DeepFuseConfig:
    """A very small network: 3 cameras, 16^3 input of 140 mm, 8^3 heatmaps."""
    base = dict(
        num_cameras=3, num_joints=21, input_resolution=16, voxel_size=140.0, heatmap_resolution=8,
        stem_channels=4, stem_stride=1, channels=8, channel_increase=4, depth=1, num_blocks=1,
    )  # fmt: skip
    base.update(kw)
    return DeepFuseConfig(**base)


def inputs(cfg: DeepFuseConfig, batch: int = 2, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    r = cfg.input_resolution
    mcv = (torch.rand(batch, cfg.num_cameras, r, r, r, generator=g) > 0.6).to(torch.uint8)
    dirs = torch.nn.functional.normalize(torch.randn(batch, cfg.num_imus, 3, generator=g), dim=-1)
    half = cfg.input_resolution * cfg.voxel_size / 4
    target = (torch.rand(batch, cfg.num_joints, 3, generator=g) * 2 - 1) * half
    return mcv, dirs, target


def dist_to_ray(starts, dirs, centres, max_length=None):
    """numpy float64 reference: (M, 3), (M, 3), (D, D, D, 3) -> (M, D, D, D) distances."""
    d = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
    w = centres[None] - starts[:, None, None, None]
    t = np.maximum(np.einsum("mijkc,mc->mijk", w, d), 0.0)
    if max_length is not None:
        t = np.minimum(t, max_length)
    return np.linalg.norm(w - t[..., None] * d[:, None, None, None], axis=-1)


# --- index <-> local, argmax ------------------------------------------------------------------


def test_index_local_round_trip_and_grid_convention():
    rng = np.random.default_rng(0)
    idx = rng.uniform(-2, 34, size=(50, 3))
    for res, s in ((32, 70.0), (64, 35.0), (7, 3.5)):
        loc = index_to_local(idx, res, s)
        np.testing.assert_allclose(local_to_index(loc, res, s), idx, atol=1e-12)
        t = torch.as_tensor(idx)
        torch.testing.assert_close(local_to_index(index_to_local(t, res, s), res, s), t)
        # the same formula as a centred, unrotated VoxelGrid
        grid = deepfuse.VoxelGrid(center=(0, 0, 0), yaw=0.0, resolution=res, voxel_size=s)
        np.testing.assert_allclose(loc, grid.to_world(idx), atol=1e-9)
    # voxel 0 and R-1 are symmetric about the centre: no W vs W-1 off-by-one
    assert -index_to_local(0, 32, 70.0) == index_to_local(31, 32, 70.0) == 31 * 35.0


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_soft_argmax_one_hot_gives_voxel_centre_local_and_world(dtype):
    d = 32
    input_grid = deepfuse.VoxelGrid(center=(350.0, -1200.0, 910.0), yaw=0.7, resolution=64, voxel_size=35.0)
    grid = input_grid.downsample(2)
    centres = grid.centers()
    rng = np.random.default_rng(1)
    vox = rng.integers(0, d, size=(2, 5, 3))
    h = torch.zeros(2, 5, d, d, d, dtype=dtype)
    for b in range(2):
        for j in range(5):
            h[b, j, vox[b, j, 0], vox[b, j, 1], vox[b, j, 2]] = 1.0
    idx = soft_argmax_3d(h, theta=200.0)
    assert idx.shape == (2, 5, 3) and idx.dtype == dtype
    local = index_to_local(idx.double().numpy(), grid.resolution, grid.voxel_size)
    np.testing.assert_allclose(local, index_to_local(vox.astype(float), d, 70.0), atol=1e-3)
    world = grid.to_world(local_to_index(local, grid.resolution, grid.voxel_size))
    np.testing.assert_allclose(world, centres[vox[..., 0], vox[..., 1], vox[..., 2]], atol=1e-3)
    np.testing.assert_allclose(hard_argmax_3d(h).numpy(), vox)


def test_soft_argmax_uniform_is_centre_and_theta_matters():
    h = torch.zeros(1, 2, 8, 8, 8)
    torch.testing.assert_close(soft_argmax_3d(h), torch.full((1, 2, 3), 3.5))
    assert index_to_local(soft_argmax_3d(h), 8, 70.0).abs().max() < 1e-5
    # non-cubic heatmaps work per axis
    h = torch.zeros(1, 1, 4, 6, 10)
    torch.testing.assert_close(soft_argmax_3d(h), torch.tensor([[[1.5, 2.5, 4.5]]]))
    # two equal peaks -> midpoint; larger theta -> closer to the argmax of unequal peaks
    h = torch.zeros(1, 1, 8, 8, 8)
    h[0, 0, 1, 2, 3] = 1.0
    h[0, 0, 5, 2, 3] = 1.0
    torch.testing.assert_close(soft_argmax_3d(h, 100.0), torch.tensor([[[3.0, 2.0, 3.0]]]))
    h[0, 0, 5, 2, 3] = 0.9
    a1, a10 = soft_argmax_3d(h, 1.0)[0, 0, 0], soft_argmax_3d(h, 10.0)[0, 0, 0]
    assert 1.0 < a10 < a1


def test_soft_argmax_bad_shape():
    with pytest.raises(ValueError, match="B, J, D, D, D"):
        soft_argmax_3d(torch.zeros(2, 8, 8, 8))


def test_gaussian_heatmaps_peak_and_hard_decoding():
    res, s = 16, 70.0
    vox = torch.tensor([[[3, 4, 5], [0, 15, 7]]], dtype=torch.float64)
    target = index_to_local(vox, res, s) + 10.0  # off-centre by less than half a voxel
    g = gaussian_heatmaps(target, res, s, sigma=70.0)
    assert g.shape == (1, 2, res, res, res) and float(g.max()) <= 1.0
    torch.testing.assert_close(hard_argmax_3d(g).double(), vox)
    assert float(heatmap_mse_loss(g, g)) == 0.0
    assert float(heatmap_mse_loss(torch.zeros_like(g), g)) > 0.0


# --- bone volumes --------------------------------------------------------------------------------


def test_bone_volumes_simple_cases():
    # 9^3 grid of 1 mm, ray from the centre voxel along +x, radius 1
    v = bone_volumes(torch.zeros(1, 3), torch.tensor([[2.0, 0, 0]]), 9, 1.0, 1.0)[0]
    assert v.dtype == torch.float32
    assert v[8, 4, 4] == 1 and v[8, 5, 4] == 1 and v[8, 5, 5] == 0
    assert v[3, 4, 4] == 1 and v[2, 4, 4] == 0  # round cap behind the start
    c = bone_volumes(torch.zeros(1, 3), torch.tensor([[1.0, 0, 0]]), 9, 1.0, 1.0, max_length=2.0)[0]
    assert c[7, 4, 4] == 1 and c[8, 4, 4] == 0
    # a zero direction means "no IMU": empty volume
    z = bone_volumes(torch.zeros(2, 3), torch.tensor([[0.0, 0, 0], [0, 0, 1]]), 9, 1.0, 1.0)
    assert z[0].sum() == 0 and z[1].sum() > 0
    # leading dimensions are kept
    assert bone_volumes(torch.zeros(2, 4, 3), torch.ones(2, 4, 3), 5, 10.0, 10.0).shape == (2, 4, 5, 5, 5)
    with pytest.raises(ValueError):
        bone_volumes(torch.zeros(2, 3), torch.ones(3, 3), 5, 10.0, 10.0)


def _random_bones(rng, m, res, s):
    half = res * s / 2
    starts = rng.uniform(-half, half, size=(m, 3))
    dirs = rng.normal(size=(m, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    return starts, dirs


@pytest.mark.parametrize("max_length", [None, 300.0])
def test_bone_volumes_equal_rust_bone_cylinders(max_length):
    rng = np.random.default_rng(2)
    for trial in range(6):
        res = (16, 32, 15)[trial % 3]
        s = (70.0, 35.0, 41.3)[trial % 3]
        radius = float(rng.choice([s, 2 * s, rng.uniform(5, 150)]))
        starts, dirs = _random_bones(rng, 13, res, s)
        if trial == 0:  # rays starting exactly on voxel centres, along axes: many exact ties
            starts = index_to_local(rng.integers(0, res, size=(13, 3)).astype(float), res, s)
            dirs = np.eye(3)[rng.integers(0, 3, size=13)] * rng.choice([-1, 1], size=(13, 1))
            radius = s
        grid = deepfuse.VoxelGrid(center=(0, 0, 0), yaw=0.0, resolution=res, voxel_size=s)
        ref = deepfuse.bone_cylinders(starts, dirs, grid, radius, max_length)
        ours = bone_volumes(torch.as_tensor(starts), torch.as_tensor(dirs), res, s, radius, max_length)
        assert ours.shape == ref.shape == (13, res, res, res)
        dist = dist_to_ray(starts, dirs, grid.centers(), max_length)
        clear = np.abs(dist - radius) > 1e-6
        np.testing.assert_array_equal(ours.numpy()[clear], ref[clear])
        np.testing.assert_array_equal(ours.numpy()[clear], (dist <= radius)[clear])
        assert ref.sum() > 0


def test_model_bone_volumes_are_rust_cylinders_from_stage1_start_joints():
    cfg = DeepFuseConfig.small(bone_max_length=500.0)
    torch.manual_seed(0)
    net = DeepFuse(cfg).eval()
    mcv, dirs, _ = inputs(cfg, batch=2)
    with torch.no_grad():
        out = net(mcv, dirs)
    starts = out["j1"][:, list(cfg.imu_bone_start)].double().numpy()
    grid = deepfuse.VoxelGrid(center=(0, 0, 0), yaw=0.0, resolution=16, voxel_size=cfg.heatmap_voxel_size)
    # the heatmap grid is the input grid downsampled
    assert grid == deepfuse.VoxelGrid((0, 0, 0), 0.0, 32, cfg.voxel_size).downsample(2)
    ref = deepfuse.bone_cylinders(starts, dirs.double().numpy(), grid, cfg.bone_radius, 500.0)
    dist = dist_to_ray(starts.reshape(-1, 3), dirs.double().numpy().reshape(-1, 3), grid.centers(), 500.0)
    clear = np.abs(dist.reshape(ref.shape) - cfg.bone_radius) > 1e-6
    np.testing.assert_array_equal(out["bones"].numpy()[clear], ref[clear])
    assert ref.sum() > 0


@pytest.mark.parametrize("max_length", [None, 250.0])
def test_soft_bone_volumes_threshold_to_binary_and_pass_gradient(max_length):
    rng = np.random.default_rng(3)
    res, s, radius = 16, 70.0, 70.0
    starts, dirs = _random_bones(rng, 13, res, s)
    a = torch.as_tensor(starts).requires_grad_(True)
    d = torch.as_tensor(dirs)
    binary = bone_volumes(a, d, res, s, radius, max_length)
    assert not binary.requires_grad
    soft = bone_volumes(a, d, res, s, radius, max_length, soft=True, temperature=17.5)
    assert soft.dtype == torch.float64 and soft.requires_grad
    dist = dist_to_ray(starts, dirs, deepfuse.VoxelGrid((0, 0, 0), 0.0, res, s).centers(), max_length)
    clear = np.abs(dist - radius) > 1e-6
    np.testing.assert_array_equal((soft >= 0.5).double().detach().numpy()[clear], binary.numpy()[clear])
    soft.sum().backward()
    assert a.grad is not None and torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0
    # a voxel centre exactly on the ray gives a finite gradient (no sqrt(0) NaN)
    a0 = torch.zeros(1, 3, requires_grad=True)
    bone_volumes(a0, torch.tensor([[1.0, 0, 0]]), 9, 1.0, 1.0, soft=True, temperature=0.25).sum().backward()
    assert torch.isfinite(a0.grad).all()


# --- config ---------------------------------------------------------------------------------------


def test_config_presets_defaults_and_dict_round_trip():
    p = DeepFuseConfig.paper()
    assert (p.input_resolution, p.voxel_size, p.heatmap_resolution) == (64, 35.0, 32)
    assert p.heatmap_voxel_size == 70.0 and p.bone_radius == 70.0 and p.theta == 3.0
    assert p.num_imus == 13 and p.imu_bone_start == tuple(deepfuse.skeleton.IMU_BONE_START)
    assert p.random_shut_p == 0.2 and p.head == "soft" and not p.vision_only and not p.soft_bones
    s = DeepFuseConfig.small(num_cameras=4, num_joints=21)
    assert s.num_cameras == 4 and s.bone_radius == s.heatmap_voxel_size
    for cfg in (p, s, tiny(head="hard", soft_bones=True, bone_max_length=400.0)):
        d = json.loads(json.dumps(cfg.to_dict()))
        assert DeepFuseConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown keys"):
        DeepFuseConfig.from_dict({**p.to_dict(), "bogus": 1})


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(heatmap_resolution=12), "power of two"),
        (dict(head="argmax"), "head"),
        (dict(depth=3), "depth"),
        (dict(imu_bone_start=(0, 1)), "imu_bone_start"),
        (dict(imu_bone_start=(30,) * 13), "imu_bone_start"),
        (dict(random_shut_p=1.5), "random_shut_p"),
    ],
)
def test_config_rejects_bad_values(kw, match):
    with pytest.raises(ValueError, match=match):
        tiny(**kw)


# --- network ---------------------------------------------------------------------------------------


def test_forward_shapes_small_preset():
    cfg = DeepFuseConfig.small()
    torch.manual_seed(0)
    net = DeepFuse(cfg)
    mcv, dirs, _ = inputs(cfg, batch=2)
    out = net(mcv, dirs)
    d = cfg.heatmap_resolution
    assert out["j1"].shape == out["j2"].shape == (2, 21, 3)
    assert out["heatmaps1"].shape == out["heatmaps2"].shape == (2, 21, d, d, d)
    assert out["bones"].shape == (2, 13, d, d, d)
    assert all(torch.isfinite(v).all() for v in out.values())
    # J1 lies inside the heatmap grid (soft-argmax is a convex combination of voxel centres)
    assert out["j1"].abs().max() <= (d - 1) / 2 * cfg.heatmap_voxel_size + 1e-3


def test_forward_shapes_paper_preset():
    cfg = DeepFuseConfig.paper()
    torch.manual_seed(0)
    net = DeepFuse(cfg).eval()
    mcv, dirs, _ = inputs(cfg, batch=1)
    with torch.no_grad():
        out = net(mcv, dirs)
    assert out["j1"].shape == out["j2"].shape == (1, 21, 3)
    assert out["heatmaps2"].shape == (1, 21, 32, 32, 32) and out["bones"].shape == (1, 13, 32, 32, 32)
    assert torch.isfinite(out["j2"]).all()


def _check_all_gradients(cfg: DeepFuseConfig, batch: int = 2) -> None:
    torch.manual_seed(0)
    net = DeepFuse(cfg).train()
    mcv, dirs, target = inputs(cfg, batch=batch)
    out = net(mcv, dirs)
    loss = net.loss(out, target)
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    missing = [n for n, p in net.named_parameters() if p.grad is None]
    bad = [n for n, p in net.named_parameters() if p.grad is not None and not torch.isfinite(p.grad).all()]
    assert not missing, f"parameters without gradient: {missing}"
    assert not bad, f"parameters with non-finite gradient: {bad}"


def test_backward_small_preset_every_parameter_has_a_gradient():
    _check_all_gradients(DeepFuseConfig.small(), batch=2)


@pytest.mark.parametrize("head", ["soft", "hard", "fc"])
@pytest.mark.parametrize("soft_bones", [False, True])
def test_backward_tiny_every_parameter_has_a_gradient(head, soft_bones):
    _check_all_gradients(tiny(head=head, soft_bones=soft_bones, fc_pool=2))


@pytest.mark.parametrize(
    "kw",
    [
        dict(vision_only=True),
        dict(stage2_features=False, num_blocks=0, bone_max_length=300.0),
        dict(stem_stride=2, input_resolution=32, voxel_size=70.0, heatmap_resolution=8),
        dict(num_joints=5, num_imus=2, imu_bone_start=(0, 3), depth=2, heatmap_resolution=8),
    ],
)
def test_backward_tiny_variants(kw):
    _check_all_gradients(tiny(**kw), batch=1)


def test_soft_bones_carry_gradient_to_stage1_binary_do_not():
    for soft in (False, True):
        torch.manual_seed(0)
        cfg = tiny(soft_bones=soft)
        net = DeepFuse(cfg)
        mcv, dirs, _ = inputs(cfg)
        bones = net(mcv, dirs)["bones"]
        assert bones.requires_grad is soft
        if soft:
            (g,) = torch.autograd.grad(bones.sum(), net.stage1.heatmap.weight)
            assert torch.isfinite(g).all() and g.abs().sum() > 0
        else:
            assert set(bones.unique().tolist()) <= {0.0, 1.0}


def test_vision_only_ignores_imu_input():
    cfg = tiny(vision_only=True)
    torch.manual_seed(0)
    net = DeepFuse(cfg)
    mcv, dirs, _ = inputs(cfg)
    other = torch.nn.functional.normalize(torch.randn_like(dirs), dim=-1)
    for mode in (True, False):
        net.train(mode)
        with torch.no_grad():
            a, b, c = net(mcv, dirs), net(mcv, other), net(mcv)
        for k in ("j1", "j2", "heatmaps1", "heatmaps2"):
            assert torch.equal(a[k], b[k]) and torch.equal(a[k], c[k]), k
        assert a["bones"].abs().sum() == 0
    # the same architecture with IMUs does react to the IMU input ...
    fused = DeepFuse(tiny()).eval()
    with torch.no_grad():
        assert not torch.equal(fused(mcv, dirs)["j2"], fused(mcv, other)["j2"])
    # ... and has exactly the same parameter shapes (a fair ablation)
    assert {n: p.shape for n, p in fused.named_parameters()} == {n: p.shape for n, p in net.named_parameters()}


@pytest.mark.parametrize("head", ["soft", "hard", "fc"])
def test_autocast_keeps_joints_and_loss_in_float32(head):
    cfg = tiny(head=head, fc_pool=2)
    net = DeepFuse(cfg)
    mcv, dirs, target = inputs(cfg)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = net(mcv, dirs)
        loss = net.loss(out, target)
    assert out["j1"].dtype == out["j2"].dtype == loss.dtype == torch.float32
    loss.backward()


def test_input_validation():
    cfg = tiny()
    net = DeepFuse(cfg)
    mcv, dirs, target = inputs(cfg)
    with pytest.raises(ValueError, match="bone_dirs"):
        net(mcv)
    with pytest.raises(ValueError, match="bone_dirs"):
        net(mcv, dirs[:, :5])
    with pytest.raises(ValueError, match="mcv"):
        net(mcv[:, :2], dirs)
    out = net(mcv, dirs)
    with pytest.raises(ValueError, match="target_local"):
        net.loss(out, target[:, :3])
    # float input in [0, 1] is accepted
    assert net(mcv.float() * 0.5, dirs)["j2"].shape == (2, 21, 3)


@pytest.mark.parametrize("head", ["soft", "hard"])
def test_loss_refuses_what_it_cannot_average(head):
    """Wrong target shape, an empty batch (whose mean is NaN), a non-numeric target and an
    ``out`` that is not forward()'s dict each raise a named error instead of a NaN or KeyError."""
    cfg = tiny(head=head)
    net = DeepFuse(cfg)
    mcv, dirs, target = inputs(cfg)
    out = net(mcv, dirs)
    with pytest.raises(ShapeError, match=r"target_local must be \(2, 21, 3\).*got \(2, 3, 3\)"):
        net.loss(out, target[:, :3])
    with pytest.raises(DTypeError, match="target_local"):
        net.loss(out, "joints")
    with pytest.raises(DTypeError, match="target_local"):
        net.loss(out, target.to(torch.complex64))
    with pytest.raises(DTypeError, match="out must be the dict"):
        net.loss([out["j1"], out["j2"]], target)
    with pytest.raises(ArgumentError, match=r"lacks \['j2'\]"):
        net.loss({k: v for k, v in out.items() if k != "j2"}, target)
    empty = net(mcv[:0], dirs[:0])
    with pytest.raises(ShapeError, match="empty batch"):
        net.loss(empty, target[:0])
    # a numpy target of the right shape is taken as it is
    torch.testing.assert_close(net.loss(out, target.numpy()), net.loss(out, target))


def test_integer_volumes_are_occupancy_whatever_their_scale():
    """An integer volume is read as occupancy (any positive count is 1): a 0/255 uint8 volume, as
    a matte-style export would give, and a count volume predict exactly what the 0/1 one does."""
    cfg = tiny()
    torch.manual_seed(0)
    net = DeepFuse(cfg).eval()
    mcv, dirs, _ = inputs(cfg)
    with torch.no_grad():
        ref = net(mcv, dirs)
        for scaled in (mcv * 255, mcv.to(torch.int64) * 7):
            out = net(scaled, dirs)
            torch.testing.assert_close(out["j2"], ref["j2"], rtol=0, atol=0)
            torch.testing.assert_close(out["j1"], ref["j1"], rtol=0, atol=0)


def test_fc_head_output_of_one_is_half_the_grid_side():
    """The "fc" head maps an output of 1 to half the heatmap grid's side (its documented scale):
    zero weights and a bias of 1 give ``heatmap_voxel_size * heatmap_resolution / 2`` mm for every
    joint and coordinate, whatever the heatmaps."""
    cfg = tiny(head="fc", fc_pool=2)
    net = DeepFuse(cfg)
    head = net.fc1
    with torch.no_grad():
        head.linear.weight.zero_()
        head.linear.bias.fill_(1.0)
        out = head(torch.rand(2, cfg.num_joints, 8, 8, 8))
    half = cfg.heatmap_voxel_size * cfg.heatmap_resolution / 2
    assert half == pytest.approx(140.0 * 16 / 2)  # tiny(): 16^3 input of 140 mm = 8^3 heatmaps of 280 mm
    torch.testing.assert_close(out, torch.full((2, cfg.num_joints, 3), half))


def test_loss_is_the_papers_form_up_to_a_constant():
    cfg = tiny()
    net = DeepFuse(cfg)
    mcv, dirs, target = inputs(cfg)
    out = net(mcv, dirs)
    manual = sum(((out[k] - target) ** 2).sum(-1).sum(-1) for k in ("j1", "j2")).mean() * cfg.loss_scale
    torch.testing.assert_close(net.loss(out, target), manual)
    torch.testing.assert_close(pose_loss(target + 3.0, target), torch.tensor(21 * 27.0))


def test_state_dict_round_trip_with_weights_only_load():
    cfg = tiny(head="fc", fc_pool=2, soft_bones=True)
    torch.manual_seed(0)
    net = DeepFuse(cfg)
    mcv, dirs, target = inputs(cfg)
    net.train()
    net.loss(net(mcv, dirs), target).backward()  # updates BN running stats
    net.eval()
    buf = io.BytesIO()
    torch.save({"config": cfg.to_dict(), "model": net.state_dict()}, buf)
    buf.seek(0)
    ckpt = torch.load(buf, weights_only=True)
    net2 = DeepFuse(DeepFuseConfig.from_dict(ckpt["config"]))
    net2.load_state_dict(ckpt["model"])
    net2.eval()
    with torch.no_grad():
        a, b = net(mcv, dirs), net2(mcv, dirs)
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_parameter_counts_of_presets_are_sane():
    n_small = DeepFuse(DeepFuseConfig.small()).num_parameters()
    n_paper = DeepFuse(DeepFuseConfig.paper()).num_parameters()
    assert 1e5 < n_small < 1e6 < n_paper < 2e7
