"""The packed-matte kernel (``multi_channel_volume_packed``) against the plain kernel on the
unpacked mattes, bit for bit.

The packed kernel builds its culling table over the crop only and reads the bits directly, so
the cases that matter are the crop's borders: a voxel whose pixel lies just outside the crop
(background), crops touching the image edges, empty crops, crops the grid's footprint misses,
beside everything the culled kernel itself must get right (strong distortion, grids behind a
camera or outside an image, noise and 1-pixel structures).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import deepfuse as df
from deepfuse.errors import ArgumentError, DTypeError, ShapeError
from deepfuse.packed import PackedMatte, pack_matte, unpack_matte
from deepfuse.synth import body, motion, render, studio
from deepfuse.volumes import multi_channel_volume_packed, multi_channel_volume_packed_batch
from test_culling import H36M, MODELS, h36m_cameras, make_camera, make_matte, person_matte


def crop_packed(fg: np.ndarray, x0: int, y0: int, w: int, h: int) -> PackedMatte:
    """A PackedMatte of the crop ``[y0:y0+h, x0:x0+w]`` of the bool mask ``fg``, packed with numpy
    (the documented layout: rows packed big-endian, eight pixels per byte)."""
    bits = np.packbits(fg[y0 : y0 + h, x0 : x0 + w], axis=1, bitorder="big") if w and h else np.zeros((h, 0), np.uint8)
    return PackedMatte(np.ascontiguousarray(bits.reshape(h, (w + 7) // 8)), x0, y0, w, h, fg.shape[1], fg.shape[0])


def reference_mask(fg: np.ndarray, p: PackedMatte) -> np.ndarray:
    """(H, W) uint8 0/255: ``fg`` inside the crop of ``p``, 0 outside (written independently of
    unpack_matte)."""
    out = np.zeros(fg.shape, np.uint8)
    out[p.y0 : p.y0 + p.h, p.x0 : p.x0 + p.w] = fg[p.y0 : p.y0 + p.h, p.x0 : p.x0 + p.w] * np.uint8(255)
    return out


def make_crop(rng, fg: np.ndarray, how: str) -> PackedMatte:
    h, w = fg.shape
    if how == "bbox":
        return pack_matte(fg, margin=int(rng.integers(0, 6)))
    if how == "empty":
        return crop_packed(fg, int(rng.integers(0, w)), int(rng.integers(0, h)), 0, 0)
    if how == "full":
        return crop_packed(fg, 0, 0, w, h)
    if how == "edges":  # touching two image edges: left/top or right/bottom
        cw, ch = int(rng.integers(1, w + 1)), int(rng.integers(1, h + 1))
        if rng.random() < 0.5:
            return crop_packed(fg, 0, 0, cw, ch)
        return crop_packed(fg, w - cw, h - ch, cw, ch)
    x0, y0 = int(rng.integers(0, w)), int(rng.integers(0, h))  # "random": anywhere, any size
    return crop_packed(fg, x0, y0, int(rng.integers(1, w - x0 + 1)), int(rng.integers(1, h - y0 + 1)))


def assert_packed_same(cams, fgs, packed, grid):
    """packed kernel == plain kernel on the reference masks == packed "plain" method."""
    ref = df.multi_channel_volume([reference_mask(f, p) for f, p in zip(fgs, packed)], cams, grid, method="plain")
    got = multi_channel_volume_packed(packed, cams, grid)
    assert got.dtype == np.uint8 and got.shape == ref.shape
    np.testing.assert_array_equal(got, ref)
    np.testing.assert_array_equal(multi_channel_volume_packed(packed, cams, grid, method="plain"), ref)
    return ref


scenes = st.fixed_dictionaries(
    {
        "seed": st.integers(0, 2**32 - 1),
        "models": st.lists(st.sampled_from(MODELS), min_size=1, max_size=3),
        "strength": st.sampled_from([0.0, 1.0, 3.0, 10.0]),
        "kind": st.sampled_from(["background", "foreground", "noise", "lines", "blobs"]),
        "crop": st.sampled_from(["bbox", "empty", "full", "edges", "random"]),
        "resolution": st.sampled_from([1, 5, 8, 17, 24]),
        "voxel": st.floats(5.0, 150.0),
        "placement": st.sampled_from(["centre", "around_camera", "off_image", "far"]),
    }
)


@given(scenes)
def test_packed_equals_plain_on_random_scenes(s):
    rng = np.random.default_rng(s["seed"])
    cams = [make_camera(rng, m, s["strength"]) for m in s["models"]]
    centre = rng.normal(0, 300, 3) + [0, 0, 1000]
    if s["placement"] == "around_camera":  # the camera inside the grid: part of it is behind
        centre = cams[0].center + rng.normal(0, 0.3 * s["voxel"], 3)
    elif s["placement"] == "off_image":  # partly or wholly outside the image
        centre = centre + cams[0].R[0] * rng.uniform(500, 3000)
    elif s["placement"] == "far":
        centre = centre - cams[0].R[2] * 20000
    grid = df.VoxelGrid(center=centre, yaw=rng.uniform(-3, 3), resolution=s["resolution"], voxel_size=s["voxel"])
    fgs = [make_matte(rng, s["kind"], c.width, c.height) >= 128 for c in cams]
    packed = [make_crop(rng, f, s["crop"]) for f in fgs]
    assert_packed_same(cams, fgs, packed, grid)


def test_crop_border_voxels_are_background():
    """A fully foreground image cropped to a window inside the grid's footprint: a voxel is 1 iff
    its pixel is in the window (foreground right up to the crop's edges, background just past them)."""
    rng = np.random.default_rng(1)
    cam = make_camera(rng, "opencv", 1.0, size=(120, 90), position=(0.0, -3000.0, 1000.0), target=(0, 0, 1000))
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.2, resolution=32, voxel_size=12.0)
    px, vis = cam.pixels(grid.centers().reshape(-1, 3))
    col, row = px[:, 0], px[:, 1]
    x0, x1 = np.percentile(col[vis], [30, 70]).astype(int)
    y0, y1 = np.percentile(row[vis], [30, 70]).astype(int)
    fg = np.ones((90, 120), bool)
    p = crop_packed(fg, x0, y0, x1 - x0, y1 - y0)
    vol = multi_channel_volume_packed([p], [cam], grid)[0].reshape(-1).astype(bool)
    ref = df.multi_channel_volume([reference_mask(fg, p)], [cam], grid, method="plain")[0].reshape(-1)
    np.testing.assert_array_equal(vol, ref)
    inside = vis & (col >= x0) & (col < x1) & (row >= y0) & (row < y1)
    # the two projections may round differently only exactly at pixel boundaries
    assert (vol == inside).mean() > 0.999
    rows_in = (row > y0) & (row < y1 - 1)
    cols_in = (col > x0) & (col < x1 - 1)
    for on_edge in (col == x0, col == x1 - 1, row == y0, row == y1 - 1):  # inside, on the crop's edge
        assert (vol & on_edge & (rows_in | cols_in)).any()
    for past in ((col == x0 - 1) & rows_in, (col == x1) & rows_in, (row == y0 - 1) & cols_in, (row == y1) & cols_in):
        assert (vis & past).any() and (vol & past).mean() < 0.001


@pytest.mark.skipif(not (H36M / "camera-parameters.json").is_file(), reason="real H36M calibration not found")
@settings(max_examples=8)  # megapixel mattes
@given(seed=st.integers(0, 2**32 - 1), subject=st.sampled_from(["S1", "S5", "S9", "S11"]))
def test_packed_equals_plain_on_real_h36m_cameras(seed, subject):
    rng = np.random.default_rng(seed)
    cams = h36m_cameras(subject)
    centre = np.array([rng.uniform(-1500, 1500), rng.uniform(-1500, 1500), rng.uniform(500, 1500)])
    grid = df.VoxelGrid(center=centre, yaw=rng.uniform(-3, 3), resolution=16, voxel_size=rng.uniform(30, 200))
    fgs = [person_matte(rng, c, centre + rng.normal(0, 200, 3)) >= 128 for c in cams]
    packed = [pack_matte(f, margin=int(rng.integers(0, 4))) for f in fgs]
    vol = assert_packed_same(cams, fgs, packed, grid)
    assert vol.any() or not any(f.any() for f in fgs)


def test_packed_batch_on_studio_people():
    """Rendered person silhouettes at 480x270 through the studio cameras, packed as shards store
    them; the batch with one grid and with N grids equals the per-frame volumes of the originals."""
    rng = np.random.default_rng(4)
    plain_cams = [c.scaled(0.25) for c in studio.make_cameras(0, 4)]
    cams = [df.Camera(c.K, c.R, c.t, (-0.02,), "opencv", c.image_size, c.name) for c in plain_cams]
    subject = body.make_subjects(0, [1])[1]
    mot = motion.generate_motion(subject, "walking1", 30, rng)
    frames = [0, 15, 29]
    a, b, r = body.capsules(subject, mot.positions[frames], mot.rotations[frames])
    mattes = render.MatteRenderer(plain_cams, rng, render_scale=0.25).render(a, b, r)
    packed = [[pack_matte(m) for m in frame] for frame in mattes]
    grids = [
        df.VoxelGrid(center=mot.positions[f, 0], yaw=0.4 * n, resolution=32, voxel_size=70.0)
        for n, f in enumerate(frames)
    ]
    want = df.multi_channel_volume_batch(mattes, cams, grids, method="plain")
    assert 0.005 < want.mean() < 0.5
    np.testing.assert_array_equal(multi_channel_volume_packed_batch(packed, cams, grids, num_threads=2), want)
    one = df.multi_channel_volume_batch(mattes, cams, grids[1], method="plain")
    np.testing.assert_array_equal(multi_channel_volume_packed_batch(packed, cams, grids[1]), one)
    np.testing.assert_array_equal(multi_channel_volume_packed(packed[2], cams, grids[2]), want[2])
    assert multi_channel_volume_packed_batch([], cams, grids[0]).shape == (0, 4, 32, 32, 32)


def test_bad_packed_input_is_a_clear_error():
    rng = np.random.default_rng(0)
    cams = [make_camera(rng, "none", 0.0, size=(16, 12)), make_camera(rng, "none", 0.0, size=(20, 10))]
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.0, resolution=4, voxel_size=50.0)
    good = [pack_matte(np.ones((12, 16), bool)), pack_matte(np.ones((10, 20), bool))]
    assert multi_channel_volume_packed(good, cams, grid).shape == (2, 4, 4, 4)
    with pytest.raises(ShapeError, match=r"packed\[1\].*camera 1"):
        multi_channel_volume_packed([good[0], good[0]], cams, grid)
    with pytest.raises(ShapeError, match=r"frames\[1\]\[0\].*camera 0"):
        multi_channel_volume_packed_batch([good, good[::-1]], cams, grid)
    with pytest.raises(ShapeError, match="2 cameras"):
        multi_channel_volume_packed(good[:1], cams, grid)
    with pytest.raises(DTypeError, match=r"packed\[0\].*PackedMatte"):
        multi_channel_volume_packed([np.ones((12, 16), bool), good[1]], cams, grid)
    with pytest.raises(DTypeError, match="frames"):
        multi_channel_volume_packed_batch(good, cams, grid)  # a frame, not a list of frames
    with pytest.raises(ArgumentError, match="method"):
        multi_channel_volume_packed(good, cams, grid, method="fast")
    with pytest.raises(DTypeError, match="grid"):
        multi_channel_volume_packed(good, cams, None)


def test_unpack_reference_agrees():
    """The documented identity: the packed kernel equals the default kernel on unpack_matte."""
    rng = np.random.default_rng(8)
    cams = [make_camera(rng, m, 1.0, size=(64, 48)) for m in MODELS]
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.7, resolution=16, voxel_size=60.0)
    packed = [pack_matte(make_matte(rng, "blobs", c.width, c.height), margin=2) for c in cams]
    np.testing.assert_array_equal(
        multi_channel_volume_packed(packed, cams, grid),
        df.multi_channel_volume([unpack_matte(p) for p in packed], cams, grid),
    )


@pytest.mark.parametrize("kernel", df._ext.supported_kernels())
def test_every_kernel_variant_gives_the_same_packed_volumes(kernel, monkeypatch):
    """``DEEPFUSE_KERNEL`` selects the instruction-set variant; each equals the baseline's plain kernel."""
    rng = np.random.default_rng(12)
    cams = [make_camera(rng, m, 3.0, size=(90, 70)) for m in MODELS]
    cams.append(df.Camera(cams[1].K, cams[1].R, cams[1].t, (0.05, 0.01, 0.0, 0.0, 0.0), "opencv", (90, 70)))  # radial
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.9, resolution=19, voxel_size=60.0)
    fgs = [make_matte(rng, "blobs", c.width, c.height) >= 128 for c in cams]
    packed = [make_crop(rng, f, how) for f, how in zip(fgs, ["bbox", "random", "edges", "bbox"])]
    monkeypatch.setenv("DEEPFUSE_KERNEL", "baseline")
    want = df.multi_channel_volume([reference_mask(f, p) for f, p in zip(fgs, packed)], cams, grid, method="plain")
    monkeypatch.setenv("DEEPFUSE_KERNEL", kernel)
    np.testing.assert_array_equal(multi_channel_volume_packed(packed, cams, grid), want)
    assert 0 < want.mean() < 0.5


def test_too_large_a_batch_is_an_allocation_error():
    """200 frames x 3 cameras at 1024^3 (644 GB) raise AllocationError instead of aborting."""
    rng = np.random.default_rng(2)
    cams = [make_camera(rng, "none", 0.0, size=(16, 12)) for _ in range(3)]
    empty = pack_matte(np.zeros((12, 16), bool))
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.0, resolution=1024, voxel_size=1.0)
    with pytest.raises(df.errors.AllocationError, match="200 frames x 3 cameras"):
        multi_channel_volume_packed_batch([[empty] * 3] * 200, cams, grid)
