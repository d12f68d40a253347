"""The Estimator's and model_input's choices: the voxeliser timing and default, camera masks in a
mixed batch, the camera count and fixed centres."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse.inference import model_input, pick_voxeliser
from deepfuse.model import DeepFuseConfig
from deepfuse.sample import InputSpec, Sample
from test_pvh_input import TINY, R, _mean_pool, _scene


def test_pick_voxeliser_keeps_the_best_of_the_timed_repeats(monkeypatch):
    """pick_voxeliser compares the *best* (minimum) of each voxeliser's timed repeats, not the
    worst: on a fake clock rust takes 1 s then 9 s (best 1 s), torch 4 s then 4 s (best 4 s),
    so rust wins; by the worst repeat (9 s against 4 s) torch would."""
    import time

    now = [0.0]
    cost = {"rust": iter([100.0, 1.0, 9.0]), "torch": iter([100.0, 4.0, 4.0])}  # first call: warm-up

    def trial(name):
        now[0] += next(cost[name])

    monkeypatch.setattr(time, "perf_counter", lambda: now[0])
    assert pick_voxeliser("meta", trial, repeats=2) == "rust"


def test_samples_without_a_camera_mask_have_every_camera_in_a_mixed_batch():
    """In a batch where only some samples carry a camera_mask, a sample without one has every
    camera present: its probabilistic hull is the product over all 4 cameras, while the masked
    sample's is the product over the 3 it keeps (hand-made numpy reference, 2^3 mean pooling)."""
    cams, mattes, grid = _scene(3, resolution=2 * R, voxel_size=50.0)
    spec = InputSpec(resolution=2 * R, voxel_size=50.0, num_cameras=4, volume="pvh", center="gt")
    cfg = DeepFuseConfig(**TINY)
    s = Sample(1, "walking2", 0, cameras=tuple(cams), mattes=mattes, center=np.asarray(grid.center), yaw=grid.yaw)
    masked = s.replace(camera_mask=np.array([1, 1, 0, 1], bool))
    x = model_input([s, masked], spec, cfg, "cpu").mcv
    mcv = df.multi_channel_volume(mattes, cams, grid, 0.5)
    want_all = _mean_pool(mcv.prod(axis=0), 2)
    want_3 = _mean_pool(mcv[[0, 1, 3]].prod(axis=0), 2)
    assert want_all.sum() > 0
    np.testing.assert_allclose(x[0, 0].numpy(), want_all, rtol=0, atol=1e-7)
    np.testing.assert_allclose(x[1, 0].numpy(), want_3, rtol=0, atol=1e-7)
    assert x.dtype == torch.float32


def _tiny_estimator_parts(k: int = 1):
    """A bare 1-camera vision-only network (TINY) and k cameras of one image size."""
    from deepfuse.model import DeepFuse
    from reference import random_camera

    rng = np.random.default_rng(0)
    cams = [random_camera(rng, size=(64, 48), name=f"c{i}") for i in range(k)]
    return DeepFuse(DeepFuseConfig(**TINY)).eval(), cams


def test_estimator_refuses_a_camera_count_other_than_the_models_at_construction():
    """Estimator checks the camera count against the model's K when it is built (an
    ArgumentError naming ``cameras`` and both counts), not at the first frame."""
    model, cams = _tiny_estimator_parts(2)
    with pytest.raises(df.ArgumentError, match=r"^cameras: the model takes 1, got 2"):
        df.Estimator(model, cams, device="cpu")
    assert len(df.Estimator(model, cams[:1], device="cpu").cameras) == 1


def test_auto_voxeliser_is_the_rust_kernel_on_the_cpu_from_construction():
    """voxeliser="auto" on the CPU is settled as "rust" when the Estimator is built (no trial
    run at the first frame); an explicit "torch" is kept."""
    model, cams = _tiny_estimator_parts(1)
    assert df.Estimator(model, cams, device="cpu").voxeliser == "rust"
    assert df.Estimator(model, cams, device="cpu", voxeliser="torch").voxeliser == "torch"


def test_predict_batch_names_a_centre_with_one_non_finite_coordinate(monkeypatch):
    """predict_batch refuses a fixed centre holding one NaN coordinate (not only an all-NaN row)
    before any frame is processed (voxelised), naming it ``centers[t]`` with the frame index."""
    model, cams = _tiny_estimator_parts(1)
    est = df.Estimator(model, cams, device="cpu")

    def voxelised(*a, **k):
        raise AssertionError("a frame was voxelised before the centres were checked")

    monkeypatch.setattr(est, "volumes", voxelised)
    mattes = np.zeros((2, 1, 48, 64), np.uint8)
    centers = np.array([[0.0, 0.0, 1000.0], [0.0, np.nan, 1000.0]])
    with pytest.raises(df.NonFiniteError, match=r"^centers\[1\]: non-finite grid centre"):
        est.predict_batch(mattes, None, centers=centers)


def test_fixed_centres_are_used_even_by_a_tracking_estimator():
    """predict_batch(..., centers=C) voxelises every frame around its given centre, whatever the
    Estimator's centring mode: with center="previous" the returned centres are C exactly (not
    tracked ones), and the tracker is left alone (it has carved no hull and holds no estimate)."""
    model, cams = _tiny_estimator_parts(1)
    est = df.Estimator(model, cams, device="cpu", center="previous")
    mattes = np.zeros((2, 1, 48, 64), np.uint8)
    centers = np.array([[10.0, -20.0, 900.0], [30.0, 40.0, 1100.0]])
    out = est.predict_batch(mattes, None, centers=centers)
    np.testing.assert_array_equal(out["centers"], centers)
    assert out["stage2"].shape == (2, 21, 3)
    assert est.tracker.last is None  # no hull carved
    assert est.tracker._estimate is None  # no estimate fed back: the next tracked frame starts afresh
