"""What the hull centring takes and how it refuses it, as the plain voxeliser does.

1. A hull carved on decimated mattes (``matte_step`` > 1, or the automatic step of large images)
   refuses a bad matte as the full-resolution voxeliser refuses it: a NaN is reported at its row
   and column in the matte the caller passed (it was reported in the decimated image: row 31,
   column 51 as "row 15, column 25"), a NaN or an out-of-range value between the samples is
   refused (it passed), and a matte of the wrong size is refused with its own shape (one pixel
   too wide decimated to the right size and passed).
2. :meth:`HullCenterer.batch` calls frame f ``mattes[f]`` in its refine pass too (it numbered the
   frames within the subset that pass sees).
3. Torch tensors (CPU or CUDA, any dtype the voxelisers take) are taken by the hull and the
   tracker, and by :class:`~deepfuse.Estimator` end to end (they were refused: ``DTypeError:
   mattes: expected an array or a list of arrays, got Tensor``); torch is not imported for
   numpy input.
4. The torch voxeliser names the camera's matte, ``mattes[c]`` / ``mattes[t][c]``, for an integer
   matte that is no 0/1 mask, with that matte's own range (it said ``mattes``).

Expected messages are written out by hand from the values the tests plant, and compared with
what the full-resolution voxeliser (:func:`deepfuse.multi_channel_volume_batch`) says of the same
mattes.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import deepfuse as df
from deepfuse import centering, skeleton
from deepfuse.centering import CenterTracker, HullCenterer, grid_centers
from deepfuse.errors import ArgumentError, DTypeError, NonFiniteError, ShapeError
from deepfuse.inference import LoadedModel
from deepfuse.model import DeepFuse, DeepFuseConfig
from deepfuse.sample import InputSpec
from deepfuse.torch_volumes import mcv_batch_torch_named, multi_channel_volume_batch_torch, multi_channel_volume_torch
from reference import random_camera
from test_centering import render_spheres, ring_cameras

SMALL = (120, 68)  # (W, H) of the Estimator's cameras: matte step 1
RING = dict(size=(640, 360), f=400.0)  # ring cameras whose automatic matte steps are (2, 1)
SPHERE = ((250.0, -150.0, 1000.0), 350.0)  # (centre mm, radius mm)
TINY = dict(num_cameras=8, input_resolution=16, voxel_size=140.0, heatmap_resolution=8, stem_channels=4, stem_stride=1,
            channels=8, channel_increase=4, depth=1, num_blocks=1)  # fmt: skip
SPEC = InputSpec(resolution=16, voxel_size=140.0, bone_directions=skeleton.IMU_BONE_DIRECTION.tolist())
Q = np.tile([1.0, 0.0, 0.0, 0.0], (13, 1))  # identity bone orientations, w-first
RANGE = ("a floating-point matte must lie on [0, 1], got values in [0, 1.5] (dtype float32); divide a 0-255 matte by "
         "255, or pass it as uint8")  # fmt: skip
MASK = ("an integer matte of dtype int64 must hold only 0 and 1 (a mask), got values 0..7; pass uint8 for a 0-255 "
        "matte (np.asarray(m, dtype=np.uint8)) or floats on [0, 1]")  # fmt: skip
TORCH_MASK = ("an integer matte of dtype int64 must hold only 0 and 1 (a mask), got values 0..7; pass uint8 for a "
              "0-255 matte or floats on [0, 1]")  # fmt: skip


@pytest.fixture(scope="module")
def small():
    """8 random cameras of 120 x 68 pixels and (8, H, W) uint8 mattes: a box in each image."""
    rng = np.random.default_rng(0)
    cams = [random_camera(rng, size=SMALL, name=f"cam{k}") for k in range(8)]
    m = np.zeros((8, SMALL[1], SMALL[0]), np.uint8)
    m[:, 10:58, 40:80] = 255
    return cams, m


@pytest.fixture(scope="module")
def ring():
    """8 ring cameras of 640 x 360 pixels and the (8, H, W) uint8 mattes of one sphere."""
    cams = ring_cameras(**RING)
    return cams, render_spheres(cams, [SPHERE])


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return LoadedModel(DeepFuse(DeepFuseConfig(**TINY)).eval(), SPEC)


def _error(call, *args, **kw) -> tuple[type, str]:
    """The class and message of the deepfuse error ``call(*args, **kw)`` raises."""
    with pytest.raises(df.DeepfuseError) as info:
        call(*args, **kw)
    return type(info.value), str(info.value)


def _plain(frame, cams) -> tuple[type, str]:
    """What the full-resolution voxeliser says of one frame, the first of a batch."""
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), resolution=4, voxel_size=400.0)
    return _error(df.multi_channel_volume_batch, [frame], cams, grid)


# ------------------------------------------------------------------------------------------------
# 1. The decimated hull refuses what the voxeliser refuses, where it is
# ------------------------------------------------------------------------------------------------


def _units(m: np.ndarray) -> np.ndarray:
    return m.astype(np.float32) / 255


def test_the_steps_these_tests_rely_on(small, ring):
    assert HullCenterer(small[0]).steps == (1, 1)
    assert HullCenterer(ring[0]).steps == (2, 1)
    assert HullCenterer(small[0], matte_step=2).steps == (2, 2)  # samples rows and columns 1, 3, 5, ...


def test_a_nan_is_reported_at_its_place_in_the_matte_passed(small):
    cams, m = small
    hull = HullCenterer(cams, matte_step=2)
    nan = _units(m)
    nan[2, 31, 51] = np.nan  # a sampled pixel: decimated row 15, column 25
    want = (NonFiniteError, "mattes[0][2]: holds NaN or infinity (nan at row 31, column 51)")
    assert _error(hull, nan) == want == _plain(nan, cams)
    assert _error(hull, nan, name="mattes") == (NonFiniteError, "mattes[2]: holds NaN or infinity (nan at row 31, "
                                                                "column 51)")  # fmt: skip
    assert _error(hull.hull, nan) == want
    assert _error(hull.batch, [m, m, nan]) == (NonFiniteError, "mattes[2][2]: holds NaN or infinity (nan at row 31, "
                                                               "column 51)")  # fmt: skip


def test_a_bad_value_between_the_samples_is_refused_as_without_decimation(small):
    """Row 30, column 50 is no sample of step 2 (rows and columns 1, 3, ...): the hull passed it
    and centred the frame; the plain voxeliser refuses any bad value."""
    cams, m = small
    hull = HullCenterer(cams, matte_step=2)
    nan = _units(m)
    nan[2, 30, 50] = np.inf
    want = (NonFiniteError, "mattes[0][2]: holds NaN or infinity (inf at row 30, column 50)")
    assert _error(hull, nan) == want == _plain(nan, cams)
    above = _units(m)
    above[3, 0, 0] = 1.5
    assert _error(hull, above) == (ArgumentError, "mattes[0][3]: " + RANGE) == _plain(above, cams)
    mask = m.astype(np.int64) // 255
    mask[1, 4, 6] = 7
    assert _error(hull, list(mask)) == (ArgumentError, "mattes[0][1]: " + MASK) == _plain(list(mask), cams)
    assert _error(hull.hull, mask) == (ArgumentError, "mattes[0][1]: " + MASK)
    negative = _units(m)
    negative[5, 2, 2] = -0.0  # -0.0 is 0: taken
    assert hull(negative).center.tolist() == hull(m).center.tolist()


def test_a_matte_of_the_wrong_size_is_refused_with_its_own_shape(small):
    """121 columns decimate to the 60 of the camera's decimated image: it passed."""
    cams, m = small
    hull = HullCenterer(cams, matte_step=2)
    wide = list(m)
    wide[4] = np.zeros((68, 121), np.uint8)
    want = (ShapeError, "mattes[0][4]: shape (68, 121) (H, W) does not match camera 'cam4' image_size (120, 68) (W, H)")
    assert _error(hull, wide) == want == _plain(wide, cams)
    narrow = list(m)
    narrow[0] = m[0, :, :119]  # was called (34, 59) against (60, 34)
    assert _error(hull, narrow) == (ShapeError, "mattes[0][0]: shape (68, 119) (H, W) does not match camera 'cam0' "
                                                "image_size (120, 68) (W, H)")  # fmt: skip


def test_what_is_no_matte_is_refused_by_name_not_with_an_index_error(small):
    cams, m = small
    hull = HullCenterer(cams, matte_step=2)
    paths = ["cam0.png"] * 8
    want = (DTypeError, "mattes[0][0]: expected an image array (H, W), got str (load the image first)")
    assert _error(hull, paths) == want == _plain(paths, cams)
    assert _error(hull, m[:, 0]) == (ShapeError, "mattes[0]: expected (K, H, W) or a list of K (H, W) mattes, got "
                                                 "shape (8, 120)")  # fmt: skip
    assert _error(hull, list(m[:3])) == (ShapeError, "mattes[0]: 3 mattes for 8 cameras")
    assert _error(hull, m.astype(np.complex64)) == (DTypeError, "mattes[0][0]: expected a numeric or bool matte, got "
                                                                "dtype complex64")  # fmt: skip


def test_the_automatic_step_of_large_images_reports_the_full_position(ring):
    cams, m = ring
    hull = HullCenterer(cams)  # steps (2, 1)
    f = _units(m)
    ys, xs = np.nonzero(m[6])
    r, c = int(ys[len(ys) // 2]) | 1, int(xs[len(xs) // 2]) | 1  # odd: a sample of the coarse pass
    f[6, r, c] = np.nan
    want = (NonFiniteError, f"mattes[0][6]: holds NaN or infinity (nan at row {r}, column {c})")
    assert _error(hull, f) == want == _plain(f, cams)
    # valid float mattes carve the hull the uint8 ones do
    got, ref = hull(_units(m)), hull(m)
    assert got.source == ref.source == "hull_refined"
    np.testing.assert_array_equal(got.center, ref.center)
    np.testing.assert_allclose(ref.center, SPHERE[0], atol=40.0)


# ------------------------------------------------------------------------------------------------
# 2. The refine pass names frame f of the batch mattes[f]
# ------------------------------------------------------------------------------------------------


def test_batch_names_frame_f_in_the_refine_pass_too(ring, monkeypatch):
    """Frame 0 has no hull, so only frame 1 is refined: its refine pass called it ``mattes[0]``."""
    cams, m = ring
    seen = []
    real = centering.mcv_batch_named

    def spy(frames, cameras, grids, threshold, names, **kw):  # the names each pass's messages use
        seen.append([f"mattes[{f}]" for f in range(len(frames))] if names is None else list(names))
        return real(frames, cameras, grids, threshold, names, **kw)

    monkeypatch.setattr(centering, "mcv_batch_named", spy)
    out = HullCenterer(cams).batch([np.zeros_like(m), m])
    assert [r.source for r in out] == ["fallback_area", "hull_refined"]
    assert seen == [["mattes[0]", "mattes[1]"], ["mattes[1]"], ["mattes[1]"]]  # coarse, two refine iterations
    seen.clear()
    HullCenterer(cams).batch([np.zeros_like(m), m], names=["a", "b"])
    assert seen == [["a", "b"], ["b"], ["b"]]


def test_a_nan_only_the_refine_pass_samples_is_named_by_its_batch_index(ring):
    """Row and column even: no sample of the coarse pass (step 2), one of the refine pass (step
    1), which sees frame 1 alone (and called it ``mattes[0]``, the first frame it saw)."""
    cams, m = ring
    f = _units(m)
    ys, xs = np.nonzero(m[6])
    r, c = int(ys[len(ys) // 2]) & ~1, int(xs[len(xs) // 2]) & ~1
    f[6, r, c] = np.nan
    want = (NonFiniteError, f"mattes[1][6]: holds NaN or infinity (nan at row {r}, column {c})")
    assert _error(HullCenterer(cams).batch, [np.zeros_like(m), f]) == want
    assert _error(HullCenterer(cams).batch, [f, m], names=["x", "y"]) == (
        NonFiniteError, f"x[6]: holds NaN or infinity (nan at row {r}, column {c})")  # fmt: skip
    assert _error(HullCenterer(cams).batch, [m], names=["x", "y"]) == (
        ArgumentError, "names: 2 names for 1 frame of mattes")  # fmt: skip


# ------------------------------------------------------------------------------------------------
# 3. Torch tensors
# ------------------------------------------------------------------------------------------------


def _soft(m: np.ndarray) -> np.ndarray:
    """Float mattes of values exact in bfloat16 and float16, on both sides of the threshold 0.5."""
    f = np.where(m > 0, 0.75, 0.25).astype(np.float32)
    f[:, ::7] = 0.5  # at the threshold: foreground
    return f


@pytest.mark.parametrize("small_or_ring", ["small", "ring"])
def test_tensors_centre_as_the_same_values_as_numpy(small_or_ring, request):
    cams, m = request.getfixturevalue(small_or_ring)
    hull = HullCenterer(cams)
    ref = hull(m)
    assert ref.ok and ref.num_voxels > 0
    soft = _soft(m)
    ref_soft = hull(soft)
    assert ref_soft.ok
    cases = [
        (torch.from_numpy(m), ref),
        (torch.from_numpy(m > 0), ref),
        (list(torch.from_numpy(m)), ref),  # K (H, W) tensors
        ([torch.from_numpy(x) if k % 2 else x for k, x in enumerate(m)], ref),  # tensors and arrays
        (torch.from_numpy(soft), ref_soft),
        (torch.from_numpy(soft).to(torch.float16), ref_soft),
        (torch.from_numpy(soft).to(torch.bfloat16), ref_soft),  # numpy has no bfloat16
        (torch.from_numpy(soft).requires_grad_(), ref_soft),
        (torch.from_numpy(m // 255).to(torch.int32), ref),  # a 0/1 mask
    ]
    for given, want in cases:
        got = hull(given)
        assert (got.source, got.num_voxels) == (want.source, want.num_voxels)
        np.testing.assert_array_equal(got.center, want.center)
    batch = hull.batch(torch.from_numpy(np.stack([m, np.zeros_like(m), m])))  # (N, K, H, W)
    assert [r.source for r in batch] == [ref.source, "fallback_previous", ref.source]
    np.testing.assert_array_equal(batch[2].center, ref.center)
    tracker = CenterTracker(hull)
    np.testing.assert_array_equal(tracker.center(torch.from_numpy(m)), ref.center)
    np.testing.assert_array_equal(grid_centers("previous", mattes=torch.from_numpy(m[None]), centerer=hull,
                                               estimates=np.zeros((1, 3)))[0], ref.center)  # fmt: skip


def test_a_bad_tensor_is_refused_as_the_array(ring):
    cams, m = ring
    hull = HullCenterer(cams)  # decimated: the full-resolution check
    f = _units(m)
    f[3, 101, 203] = np.nan
    want = (NonFiniteError, "mattes[0][3]: holds NaN or infinity (nan at row 101, column 203)")
    assert _error(hull, torch.from_numpy(f)) == want == _error(hull, f)
    assert _error(hull, list(torch.from_numpy(f)), name="frame") == (
        NonFiniteError, "frame[3]: holds NaN or infinity (nan at row 101, column 203)")  # fmt: skip
    bad = torch.from_numpy(m.astype(np.int64) // 255)
    bad[1, 0, 0] = 7
    assert _error(hull, bad) == (ArgumentError, "mattes[0][1]: " + MASK)
    assert _error(hull, torch.zeros((8, 360, 640), dtype=torch.complex64)) == (
        DTypeError, "mattes[0][0]: expected a numeric or bool matte, got dtype complex64")  # fmt: skip
    assert _error(hull, torch.from_numpy(m[:, :, :639])) == (ShapeError, "mattes[0][0]: shape (360, 639) (H, W) does "
                                                                         "not match camera 'cam1' image_size (640, 360) "
                                                                         "(W, H)")  # fmt: skip


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_tensors_are_taken(ring):
    cams, m = ring
    hull = HullCenterer(cams)
    ref = hull(m)
    for t in (torch.from_numpy(m).cuda(), torch.from_numpy(_units(m)).cuda().to(torch.bfloat16)):
        np.testing.assert_array_equal(hull(t).center, ref.center)
    f = _units(m)
    f[3, 101, 203] = np.nan
    assert _error(hull, torch.from_numpy(f).cuda()) == (
        NonFiniteError, "mattes[0][3]: holds NaN or infinity (nan at row 101, column 203)")  # fmt: skip


@pytest.mark.parametrize("voxeliser", ["rust", "torch"])
@pytest.mark.parametrize("center", ["hull", "previous"])
def test_the_estimator_takes_a_tensor_of_mattes_end_to_end(model, small, center, voxeliser):
    """The Estimator's docstring: a (K, H, W) tensor per frame. The hull refused it (``center``
    "hull", and the first frame of tracking, whichever the voxeliser), and so did the Rust
    voxeliser; both voxelisers on the CPU."""
    cams, m = small
    ref = df.Estimator(model, cams, center=center, device="cpu", voxeliser=voxeliser)
    est = df.Estimator(model, cams, center=center, device="cpu", voxeliser=voxeliser)
    shifted = np.roll(m, 3, axis=2)
    for frame in (m, shifted):  # tracking: the hull, then the previous root
        want, got = ref(frame, Q), est(torch.from_numpy(frame), Q)
        assert got.keys() == want.keys()
        for k in want:
            np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert np.isfinite(want["stage2"]).all() and want["stage2"].shape == (21, 3)
    ref.reset()
    est.reset()
    qs = np.stack([Q, Q])
    want = ref.predict_batch(np.stack([m, shifted]), qs)
    got = est.predict_batch(torch.from_numpy(np.stack([m, shifted])), qs)
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    bad = torch.from_numpy(_units(m))
    bad[2, 30, 50] = np.nan
    est.reset()
    assert _error(est, bad, Q) == (NonFiniteError, "mattes[2]: holds NaN or infinity (nan at row 30, column 50)")


def test_numpy_mattes_do_not_import_torch(ring):
    """torch stays unimported (here: unimportable) for a hull of numpy mattes."""
    cams, m = ring
    want = HullCenterer(cams)(m).center.tolist()
    code = (
        "import sys, json\n"
        "sys.modules['torch'] = None  # import torch raises ImportError\n"
        f"sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
        "from test_centering import ring_cameras, render_spheres\n"
        "from deepfuse.centering import HullCenterer\n"
        f"cams = ring_cameras(size={RING['size']!r}, f={RING['f']!r})\n"
        f"print(json.dumps(HullCenterer(cams)(render_spheres(cams, [{SPHERE!r}])).center.tolist()))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=False)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == want


# ------------------------------------------------------------------------------------------------
# 4. The torch voxeliser names the camera of an integer matte that is no mask
# ------------------------------------------------------------------------------------------------


def test_the_torch_voxeliser_names_the_camera_of_a_bad_integer_matte(small):
    cams, m = small
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), resolution=4, voxel_size=400.0)
    mask = torch.from_numpy(m.astype(np.int64) // 255)
    bad = mask.clone()
    bad[1, 4, 6] = 7
    bad[3, 0, 0] = 9  # a later camera: camera 1 is named, with its own range 0..7
    assert _error(multi_channel_volume_torch, bad, cams, grid) == (ArgumentError, "mattes[1]: " + TORCH_MASK)
    frames = torch.stack([mask, mask, bad])
    assert _error(multi_channel_volume_batch_torch, frames, cams, grid) == (
        ArgumentError,
        "mattes[2][1]: " + TORCH_MASK,
    )
    assert _error(mcv_batch_torch_named, frames, cams, [grid] * 3, 0.5, ["a", "b", "c"]) == (
        ArgumentError, "c[1]: " + TORCH_MASK)  # fmt: skip
    neg = mask.to(torch.int8)
    neg[5, 2, 2] = -2
    assert _error(multi_channel_volume_torch, neg, cams, grid) == (
        ArgumentError, "mattes[5]: " + TORCH_MASK.replace("int64", "int8").replace("0..7", "-2..1"))  # fmt: skip
    # a 0/1 mask is taken, and gives the Rust kernel's volume
    want = df.multi_channel_volume(list(m // 255 > 0), cams, grid)
    np.testing.assert_array_equal(multi_channel_volume_torch(mask, cams, grid).numpy(), want)


def test_the_estimator_names_the_camera_of_a_bad_integer_matte_with_the_torch_voxeliser(model, small):
    """Tracking: the torch voxeliser, not the hull, meets the matte (the case
    tests/test_error_naming.py left out)."""
    cams, m = small
    est = df.Estimator(model, cams, center="previous", device="cpu", voxeliser="torch")
    est(m, Q)  # tracks from here on
    bad = m.astype(np.int64) // 255
    bad[1, 0, 0] = 7
    assert _error(est, bad, Q) == (ArgumentError, "mattes[1]: " + TORCH_MASK)
    assert _error(est.predict_batch, [m, m, bad], np.stack([Q, Q, Q])) == (ArgumentError, "mattes[2][1]: " + TORCH_MASK)
    est.reset()  # the hull meets it first: the Rust wording
    assert _error(est, bad, Q) == (ArgumentError, "mattes[1]: " + MASK)


# ------------------------------------------------------------------------------------------------
# Junk the hull refuses by name: a grid side that overflows, a memoryview of a batch, no memory
# ------------------------------------------------------------------------------------------------


def test_a_refine_grid_side_that_overflows_is_refused_at_construction(small):
    """refine_voxel_size=1e308 raised OverflowError from int(inf) in the automatic matte step."""
    cams, m = small
    assert _error(HullCenterer, cams, refine_voxel_size=1e308) == (
        ArgumentError, "refine_voxel_size: 1e+308 mm x 32 voxels (refine_resolution) is no finite grid side")  # fmt: skip
    hc = HullCenterer(cams, refine_voxel_size=1e300)  # finite side: a huge voxel caps the step at the image side
    assert hc.steps == (1, min(SMALL)) and hc(m).ok


def test_a_memoryview_of_a_batch_is_refused_as_the_voxeliser_refuses_it(small, model):
    """list() of a 4-d memoryview raised NotImplementedError; multi_channel_volume_batch refuses a
    memoryview with DTypeError, and so do the hull and the Estimator now."""
    cams, m = small
    batch = memoryview(np.ascontiguousarray(m[None]))
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), resolution=4, voxel_size=400.0)
    assert _error(df.multi_channel_volume_batch, batch, cams, grid)[0] is DTypeError
    want = (DTypeError, "mattes: expected (N, K, H, W) mattes or a sequence of N frames, got memoryview")
    assert _error(grid_centers, "hull", mattes=batch, cameras=cams) == want
    assert _error(HullCenterer(cams).batch, batch) == want
    est = df.Estimator(model, cams, device="cpu")
    assert _error(est.predict_batch, batch, Q[None]) == (
        DTypeError, "mattes: expected a sequence of frames of mattes, got memoryview")  # fmt: skip
    # a list of per-camera memoryviews is taken, as the voxeliser takes it: the same centre as the array
    views = [memoryview(np.ascontiguousarray(x)) for x in m]
    np.testing.assert_array_equal(grid_centers("hull", mattes=[views], cameras=cams),
                                  grid_centers("hull", mattes=[m], cameras=cams))  # fmt: skip


def test_hull_counts_that_do_not_fit_raise_allocation_error(small, monkeypatch):
    """numpy's bare MemoryError summing the visibility and foreground counts (8 GB volumes of a
    1000^3 capture area under an address-space limit) comes out as AllocationError giving the
    sizes. The volume is replaced by one whose sum fails, as numpy's does when memory runs out."""
    cams, m = small

    class _Huge(np.ndarray):
        def sum(self, *args, **kw):
            raise MemoryError("Unable to allocate 1.86 GiB")

    real = centering.multi_channel_volume_batch
    monkeypatch.setattr(centering, "multi_channel_volume_batch", lambda *a, **kw: real(*a, **kw).view(_Huge))
    area = centering.CaptureArea((0.0, 0.0, 1000.0), 8, 400.0)
    with pytest.raises(df.errors.AllocationError) as info:
        HullCenterer(cams, area)(m)
    assert str(info.value) == (
        "hull centre: the visibility counts of 1 grid of 8^3 voxels do not fit in memory (4096 bytes of 8-camera "
        "volumes and about 2048 bytes of counts); use a smaller capture-area resolution"
    )
    assert isinstance(info.value, MemoryError)
    # an AllocationError of the Rust core itself passes through as it is
    monkeypatch.setattr(centering, "multi_channel_volume_batch",
                        lambda *a, **kw: (_ for _ in ()).throw(df.errors.AllocationError("core: 9 bytes")))  # fmt: skip
    with pytest.raises(df.errors.AllocationError, match=r"^core: 9 bytes$"):
        HullCenterer(cams, area)(m)
