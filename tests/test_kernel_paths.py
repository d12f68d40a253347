"""Every kernel variant (instruction set) this CPU runs gives identical volumes, bit for bit.

``DEEPFUSE_KERNEL`` (auto, baseline, avx2, avx512) is read at every call, so the test switches
it with ``monkeypatch`` and compares each variant with the portable baseline on random cameras of
all three distortion models (and the radial-only specialisation), odd resolutions and yaws. The
multi-channel volume and the probabilistic hull are computed with both kernels (``method="culled"``
and ``"plain"``), every variant of each compared with the baseline's plain kernel."""

from __future__ import annotations

import numpy as np
import pytest

import deepfuse as df
from deepfuse import _ext
from reference import random_camera

KERNELS = _ext.supported_kernels()
MODELS = ["none", "opencv", "h36m", "radial"]
METHODS = ["culled", "plain"]


def _camera(rng, model, name):
    if model != "radial":
        return random_camera(rng, model=model, name=name)
    cam = random_camera(rng, model="opencv", name=name)
    k1, k2, _, _, k3 = cam.dist
    return df.Camera(cam.K, cam.R, cam.t, dist=(k1, k2, 0.0, 0.0, k3), dist_model="opencv", image_size=cam.image_size)


def _scene(model, seed):
    rng = np.random.default_rng(seed)
    cams = [_camera(rng, model, str(i)) for i in range(3)]
    mattes = []
    for _ in range(2):
        frame = []
        for c in cams:
            h, w = c.height, c.width
            yy, xx = np.mgrid[0:h, 0:w]
            blob = ((xx - w / 2) / (0.3 * w)) ** 2 + ((yy - h / 2) / (0.4 * h)) ** 2 < 1
            noise = rng.random((h, w)) < 0.1
            frame.append(((blob ^ noise) * 255).astype(np.uint8))
        mattes.append(frame)
    res = int(rng.choice([13, 19, 27]))
    grids = [
        df.VoxelGrid(center=(*rng.normal(0, 100, 2), 1000.0), yaw=rng.uniform(-3, 3), resolution=res, voxel_size=70.0)
        for _ in range(2)
    ]
    starts = rng.normal(0, 300, (5, 3)) + [0, 0, 1000]
    dirs = rng.normal(0, 1, (5, 3))
    return cams, mattes, grids, starts, dirs


def _volumes(model, seed):
    cams, mattes, grids, starts, dirs = _scene(model, seed)
    # Probabilities with exact 0 and 1 regions (where the culled hull decides whole blocks) and
    # fractional ones elsewhere.
    probs = [np.where(m > 0, np.float32(1.0), np.float32(0.0)) for m in mattes[0]]
    for p in probs:
        p[: p.shape[0] // 3] *= np.float32(0.6)
    vols = {}
    for method in METHODS:
        vols[f"mcv_{method}"] = df.multi_channel_volume_batch(mattes, cams, grids, method=method)
        vols[f"pvh_{method}"] = df.probabilistic_visual_hull(probs, cams, grids[0], method=method)
    vols["bones"] = df.bone_cylinders(starts, dirs, grids[1], radius=120.0)
    vols["capsules"] = df.bone_cylinders(starts, dirs, grids[0], radius=90.0, max_length=400.0)
    return vols


@pytest.mark.skipif(len(KERNELS) < 2, reason="this CPU runs only the baseline kernel: nothing to compare")
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("seed", [0, 1])
def test_every_kernel_variant_gives_identical_volumes(model, seed, monkeypatch):
    results = {}
    for name in KERNELS:
        monkeypatch.setenv("DEEPFUSE_KERNEL", name)
        assert _ext.selected_kernel() == name
        results[name] = _volumes(model, seed)
    base = results["baseline"]
    # The volumes are not trivial (else identical results would prove nothing).
    assert 0 < base["mcv_plain"].mean() < 1 and 0 < base["bones"].mean() < 1
    assert len(np.unique(base["pvh_plain"])) > 2 and (base["pvh_plain"] == 0).any()
    for name, vols in results.items():
        for key, vol in vols.items():
            # Every method of a volume is compared with the baseline's plain (reference) kernel.
            a, b = base[key.replace("_culled", "_plain")], vol
            assert a.dtype == b.dtype and a.shape == b.shape
            # Bit for bit: compare the raw bytes (float32 included).
            assert a.tobytes() == b.tobytes(), f"{key} differs between baseline and {name} ({model}, seed {seed})"


def test_auto_selects_the_widest_variant(monkeypatch):
    monkeypatch.delenv("DEEPFUSE_KERNEL", raising=False)
    assert _ext.selected_kernel() == KERNELS[-1]
    monkeypatch.setenv("DEEPFUSE_KERNEL", "auto")
    assert _ext.selected_kernel() == KERNELS[-1]
    assert KERNELS[0] == "baseline"


@pytest.mark.parametrize("value", ["sse9", "AVX3", "1", "base line"])
def test_invalid_kernel_names_the_variable(value, monkeypatch):
    cams, mattes, grids, starts, dirs = _scene("none", 0)
    monkeypatch.setenv("DEEPFUSE_KERNEL", value)
    for call in (
        lambda: df.multi_channel_volume_batch(mattes, cams, grids),
        lambda: df.bone_cylinders(starts, dirs, grids[0], radius=50.0),
        _ext.selected_kernel,
    ):
        with pytest.raises(df.ArgumentError, match="DEEPFUSE_KERNEL") as info:
            call()
        assert repr(value) in str(info.value) or f'"{value}"' in str(info.value)


def test_unsupported_kernel_is_refused(monkeypatch):
    missing = [k for k in ("avx2", "avx512") if k not in KERNELS]
    if not missing:
        pytest.skip("this CPU runs every variant")
    monkeypatch.setenv("DEEPFUSE_KERNEL", missing[0])
    with pytest.raises(df.ArgumentError, match="DEEPFUSE_KERNEL.*cannot run"):
        _ext.selected_kernel()
