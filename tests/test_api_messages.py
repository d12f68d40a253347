"""Error messages of the geometry API name the bad element where the caller put it.

- single-frame volume functions name a matte ``mattes[c]`` (the camera), not ``mattes[0][c]``;
- quaternion functions name an element by its index in the caller's array (``q[1, 3]``), not by
  a flat index into the reshaped or broadcast array the Rust core sees;
- ``pack_matte`` of an empty matte says it is empty (not "negative crop");
- ``ShardDataset`` takes ints and numpy integers as frame indices and refuses bools, floats and
  strings with a ``TypeError``-derived library error naming ``index``, as ``TCSequence.frame``.

References are independent of the library: the expected index of a bad element is found with
``np.argwhere`` on the input itself, volumes with tests/reference.py, packed bits by hand.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

import deepfuse as df
from deepfuse import _ext, quat
from deepfuse.data import shards as sh
from deepfuse.errors import (
    ArgumentError,
    DeepfuseError,
    DTypeError,
    NonFiniteError,
    QuaternionError,
    ShapeError,
)
from deepfuse.packed import PackedMatte, pack_matte, unpack_matte
from reference import grid_centers, hamilton, mcv, random_camera

# ------------------------------------------------------------------------------------------------
# 1. single-frame volume functions name mattes[c]
# ------------------------------------------------------------------------------------------------

W, H = 16, 12


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(3)
    cams = [random_camera(rng, model="none", size=(W, H), name=f"c{i}") for i in range(3)]
    grid = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.3, resolution=6, voxel_size=80.0)
    mattes = [(rng.random((H, W)) < 0.5).astype(np.uint8) * 255 for _ in cams]
    return cams, grid, mattes


def _bad_mattes(good, bad):
    """Three mattes whose last (camera 2) is ``bad``."""
    return [good[0], good[1], bad]


BAD_MATTES = [
    (np.zeros((H + 1, W), np.uint8), ShapeError, r"shape \(13, 16\) \(H, W\) does not match camera 'c2'"),
    (np.zeros((H, W, 2), np.uint8), ShapeError, r"expected a 2-D \(H, W\) matte, got shape \(12, 16, 2\)"),
    (np.full((H, W), np.nan), NonFiniteError, r"holds NaN or infinity"),
    (np.full((H, W), 7, np.int32), ArgumentError, r"an integer matte of dtype int32 must hold only 0 and 1"),
    (np.zeros((H, W), complex), DTypeError, r"expected a numeric or bool matte, got dtype complex128"),
]


@pytest.mark.parametrize(("bad", "cls", "what"), BAD_MATTES)
@pytest.mark.parametrize("method", ["culled", "plain"])
def test_single_frame_volume_names_the_camera_not_a_batch_index(scene, bad, cls, what, method):
    cams, grid, good = scene
    with pytest.raises(cls, match="^mattes\\[2\\]: " + what) as e:  # was "mattes[0][2]: ..."
        df.multi_channel_volume(_bad_mattes(good, bad), cams, grid, method=method)
    assert isinstance(e.value, DeepfuseError)
    # the batch function keeps naming frame and camera
    with pytest.raises(cls, match="^mattes\\[1\\]\\[2\\]: " + what):
        df.multi_channel_volume_batch([good, _bad_mattes(good, bad)], cams, grid, method=method)


def test_single_frame_volume_as_one_array_names_the_camera(scene):
    cams, grid, good = scene
    arr = np.stack(good).astype(np.float32) / 255
    arr[1, 4, 5] = np.inf
    with pytest.raises(NonFiniteError, match=r"^mattes\[1\]: holds NaN or infinity"):
        df.multi_channel_volume(arr, cams, grid)
    with pytest.raises(ShapeError, match=r"^mattes: 2 mattes for 3 cameras"):
        df.multi_channel_volume(good[:2], cams, grid)
    # the probabilistic hull and the packed single-frame function name the camera as well
    with pytest.raises(ShapeError, match=r"^mattes\[2\]: shape \(13, 16\)"):
        df.probabilistic_visual_hull(_bad_mattes(good, np.zeros((H + 1, W), np.uint8)), cams, grid)
    packed = [pack_matte(m) for m in good[:2]] + [pack_matte(np.zeros((H + 1, W), np.uint8))]
    with pytest.raises(ShapeError, match=r"^packed\[2\]: packed matte of a 16x13 image"):
        df.multi_channel_volume_packed(packed, cams, grid)


def test_single_frame_volume_values_are_unchanged(scene):
    cams, grid, good = scene
    vol = df.multi_channel_volume(good, cams, grid)
    centers = grid_centers(grid.center, grid.yaw, grid.resolution, grid.voxel_size)
    ref, amb = mcv([m >= 128 for m in good], cams, centers)
    assert vol.shape == (3, 6, 6, 6) and vol.dtype == np.uint8
    assert not ((vol != ref) & ~amb).any() and amb.mean() < 0.05
    assert 0 < ref.sum() < ref.size
    for method in ("culled", "plain"):  # one frame: the batch function's frame, bit for bit
        one = df.multi_channel_volume(good, cams, grid, method=method)
        assert one.tobytes() == df.multi_channel_volume_batch([good], cams, grid, method=method)[0].tobytes()


# ------------------------------------------------------------------------------------------------
# 2. quaternion errors index the caller's array
# ------------------------------------------------------------------------------------------------


def _unit(shape, seed=0):
    q = np.random.default_rng(seed).normal(size=shape + (4,))
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _where(bad_rows: np.ndarray) -> str:
    """``"[1, 3]"``: the first True element of ``bad_rows`` (a mask over the leading shape)."""
    return "[" + ", ".join(str(int(i)) for i in np.argwhere(bad_rows)[0]) + "]"


UNARY = {
    "normalize": quat.normalize,
    "conjugate": quat.conjugate,
    "to_matrix": quat.to_matrix,
    "rotate": lambda q: quat.rotate(q, [1.0, 2.0, 3.0]),
}


@pytest.mark.parametrize("fn", list(UNARY))
def test_a_zero_quaternion_is_named_by_its_index_in_the_callers_shape(fn):
    q = _unit((2, 4))
    q[1, 3] = 0.0  # flat row 7 of the (8, 4) array the core sees
    where = _where(~q.any(axis=-1))
    assert where == "[1, 3]"
    with pytest.raises(QuaternionError, match=rf"^q{re.escape(where)}: is a zero quaternion$"):  # was "q[7]"
        UNARY[fn](q)
    q3 = np.broadcast_to(_unit(()), (2, 3, 5, 4)).copy()
    q3[1, 2, 4] = 0.0
    with pytest.raises(QuaternionError, match=r"^q\[1, 2, 4\]: is a zero quaternion$"):
        UNARY[fn](q3)
    with pytest.raises(QuaternionError, match=r"^q: is a zero quaternion$"):  # one quaternion: no index
        UNARY[fn]([0.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("fn", ["to_matrix", "rotate"])
def test_a_non_unit_quaternion_is_named_by_its_index(fn):
    q = _unit((2, 4))
    q[1, 3] *= 2.0
    with pytest.raises(QuaternionError, match=r"^q\[1, 3\]: has norm 2\.0+, expected a unit quaternion"):
        UNARY[fn](q)
    q[1, 3] = [1e-200, 0.0, 0.0, 0.0]  # tiny: refused as non-unit, not as zero (quat.py's own message)
    q[1, 2] = _unit(())
    with pytest.raises(QuaternionError, match=r"^q\[1, 3\]: has norm 1e-200, expected a unit quaternion"):
        UNARY[fn](q)


@pytest.mark.parametrize("fn", list(UNARY))
def test_a_non_finite_quaternion_names_its_index_and_component(fn):
    q = _unit((2, 4))
    q[1, 3, 2] = np.nan  # flat element 30 of the flattened array
    idx = tuple(int(i) for i in np.argwhere(~np.isfinite(q))[0])
    assert idx == (1, 3, 2)
    with pytest.raises(NonFiniteError, match=r"^q\[1, 3\]: holds a non-finite value \(component y is nan\)$"):
        UNARY[fn](q)
    with pytest.raises(NonFiniteError, match=r"^q: holds a non-finite value \(component w is -inf\)$"):
        UNARY[fn]([-np.inf, 0.0, 0.0, 1.0])


def test_multiply_names_each_argument_in_its_own_shape():
    a, b = _unit((2, 4), 1), _unit((2, 4), 2)
    a[1, 3] = 0.0
    with pytest.raises(QuaternionError, match=r"^a\[1, 3\]: is a zero quaternion$"):
        quat.multiply(a, b)
    a[1, 3] = _unit((), 3)
    b[0, 2] = 0.0
    with pytest.raises(QuaternionError, match=r"^b\[0, 2\]: is a zero quaternion$"):
        quat.multiply(a, b)
    # broadcasting: the index into the argument as given, not into the broadcast array
    b1 = _unit((1, 4), 4)
    b1[0, 1] = 0.0
    with pytest.raises(QuaternionError, match=r"^b\[0, 1\]: is a zero quaternion$"):  # was "b[1]"
        quat.multiply(_unit((2, 4), 5), b1)
    with pytest.raises(QuaternionError, match=r"^a: is a zero quaternion$"):  # was "a[0]" of the (8, 4) broadcast
        quat.multiply([0.0, 0.0, 0.0, 0.0], _unit((2, 4)))
    col = _unit((3, 1), 6)
    col[2, 0] = 0.0
    with pytest.raises(QuaternionError, match=r"^a\[2, 0\]: is a zero quaternion$"):  # was "a[10]"
        quat.multiply(col, _unit((5,), 7))
    a = _unit((2, 4), 8)
    a[0, 3, 1] = np.inf
    with pytest.raises(NonFiniteError, match=r"^a\[0, 3\]: holds a non-finite value \(component x is inf\)$"):
        quat.multiply(a, _unit((4,), 9))
    tiny = _unit((2, 3), 10) * 1e-200  # the tiny-quaternion path: a zero one is still named in place
    tiny[1, 2] = 0.0
    with pytest.raises(QuaternionError, match=r"^a\[1, 2\]: is a zero quaternion$"):
        quat.multiply(tiny, [1.0, 0.0, 0.0, 0.0])


def test_rotate_names_broadcast_vectors_in_their_own_shape():
    v = np.ones((1, 4, 3))
    v[0, 2, 2] = np.nan
    with pytest.raises(NonFiniteError, match=r"^v\[0, 2\]: holds a non-finite value \(component z is nan\)$"):
        quat.rotate(_unit((2, 4)), v)  # was "v: ... flat index 8"
    q = _unit((3, 1), 11)
    q[1, 0] *= 3.0
    with pytest.raises(QuaternionError, match=r"^q\[1, 0\]: has norm 3\.0+"):
        quat.rotate(q, np.ones((5, 3)))


def test_from_matrix_names_the_matrix_by_its_index():
    m = np.tile(np.eye(3), (2, 4, 1, 1))
    m[1, 3] = np.diag([1.0, 1.0, -1.0])
    with pytest.raises(ArgumentError, match=r"^m\[1, 3\]: is not a rotation matrix"):  # was "m[7]"
        quat.from_matrix(m)
    m[1, 3] = np.eye(3)
    m[0, 2, 2, 1] = np.nan
    with pytest.raises(NonFiniteError, match=r"^m\[0, 2\]: holds a non-finite value \(element \[2, 1\] is nan\)$"):
        quat.from_matrix(m)
    with pytest.raises(ArgumentError, match=r"^m: is not a rotation matrix"):
        quat.from_matrix(2 * np.eye(3))


def test_quaternion_values_are_unchanged():
    q = _unit((2, 3, 4), 12) * 1.0000001
    v = np.random.default_rng(13).normal(size=(2, 3, 4, 3))
    flat = q.reshape(-1, 4)
    assert quat.normalize(q).tobytes() == _ext.quat_normalize(flat).tobytes()
    assert quat.conjugate(q).tobytes() == (q * [1.0, -1.0, -1.0, -1.0]).tobytes()
    assert quat.to_matrix(q).tobytes() == _ext.quat_to_matrix(flat).tobytes()
    assert quat.rotate(q, v).tobytes() == _ext.quat_rotate(flat, v.reshape(-1, 3), 1).tobytes()
    b = _unit((), 14)
    assert quat.multiply(q, b).tobytes() == _ext.quat_multiply(flat, np.tile(b, (24, 1)), 1).tobytes()
    np.testing.assert_array_equal(quat.multiply(q, b), hamilton(q, np.broadcast_to(b, q.shape)))
    np.testing.assert_allclose(quat.from_matrix(quat.to_matrix(quat.normalize(q))) * np.sign(q[..., :1]),
                               quat.normalize(q), atol=1e-12)  # fmt: skip


# ------------------------------------------------------------------------------------------------
# 3. pack_matte of an empty matte
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape", [(0, 0), (0, 7), (5, 0)])
@pytest.mark.parametrize("dtype", [np.uint8, np.bool_, np.float32])
def test_pack_matte_of_an_empty_matte_says_it_is_empty(shape, dtype):
    with pytest.raises(ShapeError, match=rf"^matte: is empty, shape {re.escape(str(shape))} \(H, W\)") as e:
        pack_matte(np.zeros(shape, dtype))  # was "PackedMatte: negative crop or empty image (...)"
    assert isinstance(e.value, ValueError) and isinstance(e.value, DeepfuseError)
    assert "negative" not in str(e.value)


def test_packed_matte_tells_an_empty_image_from_a_negative_crop():
    with pytest.raises(ArgumentError, match=r"^PackedMatte: empty image.*in image 0x5\)$"):
        PackedMatte(np.zeros((0, 0), np.uint8), 0, 0, 0, 0, 0, 5)
    with pytest.raises(ArgumentError, match=r"^PackedMatte: negative crop \(crop x0=-1 y0=0 w=0 h=0 in image 5x5\)$"):
        PackedMatte(np.zeros((0, 0), np.uint8), -1, 0, 0, 0, 5, 5)


def test_pack_matte_of_small_mattes_is_unchanged():
    one = pack_matte(np.ones((1, 1), np.uint8) * 255)
    assert (one.x0, one.y0, one.w, one.h, one.width, one.height) == (0, 0, 1, 1, 1, 1)
    assert one.bits.tolist() == [[0b10000000]]
    m = np.zeros((3, 10), bool)
    m[1, 9] = True
    p = pack_matte(m, margin=1)  # crop columns 8..9, rows 0..2
    assert (p.x0, p.y0, p.w, p.h) == (8, 0, 2, 3) and p.bits.tolist() == [[0], [0b01000000], [0]]
    np.testing.assert_array_equal(unpack_matte(p), m)
    blank = pack_matte(np.zeros((4, 6), np.uint8))
    assert (blank.w, blank.h, blank.width, blank.height) == (0, 0, 6, 4) and blank.bits.shape == (0, 0)


# ------------------------------------------------------------------------------------------------
# 4. ShardDataset indices
# ------------------------------------------------------------------------------------------------

N_FRAMES = 3


@pytest.fixture(scope="module")
def shard(tmp_path_factory, scene):
    cams, _, _ = scene
    path = tmp_path_factory.mktemp("shard") / "s.h5"
    attrs = {"format": sh.FORMAT_NAME, "version": sh.FORMAT_VERSION, "subject": 11, "sequence": "Directions 1",
             "part": 0, "split": "test", "seen": False,
             "config": {"cameras": [c.to_dict() for c in cams], "threshold": 0.5, "dataset": "h36m"}}  # fmt: skip
    rng = np.random.default_rng(21)
    mattes = [[(rng.random((H, W)) < 0.3).astype(np.uint8) * 255 for _ in cams] for _ in range(N_FRAMES)]
    n, k = N_FRAMES, len(cams)
    with sh.ShardWriter(path, n, k, attrs, num_joints=17, num_bones=0, with_joint_quats=False) as w:
        w.write([[pack_matte(m, margin=1) for m in fr] for fr in mattes],
                joints=rng.normal(0, 300, (n, 17, 3)) + [0, 0, 1000], center=np.tile([0.0, 0.0, 1000.0], (n, 1)),
                frame=np.arange(n) * 10, partial=np.zeros(n, bool), joint_visible=np.ones((n, k, 17), bool),
                center_ok=np.ones(n, bool), center_voxels=np.ones(n, np.int32))  # fmt: skip
        w.commit()
    return sh.ShardDataset(path), mattes


GRID = df.VoxelGrid(center=(0.0, 0.0, 1000.0), yaw=0.0, resolution=4, voxel_size=100.0)
CALLS = {
    "packed": lambda ds, i: ds.packed(i),
    "row": lambda ds, i: ds.row(i),
    "volume": lambda ds, i: ds.volume(i, GRID),
    "getitem": lambda ds, i: ds[i],
    "locate": lambda ds, i: ds.locate(i),
    "cameras_at": lambda ds, i: ds.cameras_at(i),
}


@pytest.mark.parametrize("call", list(CALLS))
@pytest.mark.parametrize("bad", [1.0, np.float64(1.0), 1.5, True, np.bool_(False), "1", None, [1]])
def test_shard_dataset_refuses_non_integer_indices(shard, call, bad):
    ds, _ = shard
    with pytest.raises(DTypeError, match=r"^index: expected an integer") as e:  # 1.0 and "1" were read as 1
        CALLS[call](ds, bad)
    assert isinstance(e.value, TypeError) and isinstance(e.value, DeepfuseError)


def test_shard_dataset_refuses_a_slice_with_a_library_type_error(shard):
    ds, _ = shard
    for call in ("row", "getitem", "packed"):
        with pytest.raises(DTypeError, match=r"^index: expected an integer"):
            CALLS[call](ds, slice(0, 2))


@pytest.mark.parametrize("index", [1, -2, np.int64(1), np.int32(-2), np.uint8(1), np.array(1)])
def test_shard_dataset_takes_ints_and_numpy_integers(shard, index):
    ds, mattes = shard
    assert ds.locate(index)[1] == 1 and ds.row(index)["index"] == 1 and ds.row(index)["frame"] == 10
    for p, m in zip(ds.packed(index), mattes[1]):
        np.testing.assert_array_equal(unpack_matte(p), m >= 128)
    assert ds[index].frame == 10
    want = df.multi_channel_volume(mattes[1], ds.cameras_at(index), GRID)
    assert ds.volume(index, GRID).tobytes() == want.tobytes()
    with pytest.raises(IndexError, match=r"index 3 out of range \[0, 3\)"):
        ds.packed(np.int64(N_FRAMES))
