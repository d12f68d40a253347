"""Regressions of the type-checking pass over the data readers, the sample spec, the plots and the
renderer (``python -m mypy``).

One real defect it found: ``MemoryShards.resolution`` of items without volumes and without a
``meta["resolution"]`` crashed with a bare ``AttributeError`` on ``None.shape``. The other tests pin
the behaviour of code restructured so that it type-checks, against hand-computed values.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from deepfuse import skeleton
from deepfuse.data import doctor
from deepfuse.data.convert import _parse_list
from deepfuse.data.mattes import _check_numbering
from deepfuse.data.shards import split_indices
from deepfuse.data.torch_data import MemoryShards, ShardTorchDataset
from deepfuse.errors import ArgumentError, DTypeError, FormatError
from deepfuse.geometry import Camera
from deepfuse.sample import InputSpec, Sample

# ------------------------------------------------------------------------------------------------
# real defect
# ------------------------------------------------------------------------------------------------


def test_memory_shards_resolution_without_volumes_is_a_dtype_error():
    src = MemoryShards([Sample(1, "acting1", 0)])
    with pytest.raises(DTypeError, match=r"MemoryShards: item 0 has no mcv and meta has no 'resolution'"):
        _ = src.resolution
    # still a TypeError, as ShardTorchDataset's "no such attribute" check raised before
    with pytest.raises(TypeError, match="no mcv"):
        ShardTorchDataset(src)


def test_memory_shards_resolution_from_meta_or_volume():
    vol = np.zeros((2, 8, 8, 8), np.uint8)
    assert MemoryShards([Sample(1, "acting1", 0)], {"resolution": 32}).resolution == 32
    assert MemoryShards([Sample(1, "acting1", 0, mcv=vol)]).resolution == 8
    assert MemoryShards([Sample(1, "acting1", 0, mcv=vol)], {"resolution": 0}).resolution == 8  # 0: unset


# ------------------------------------------------------------------------------------------------
# restructured code, unchanged behaviour
# ------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "table",
    [
        [[1, 0, 0], [0.0, -2.5, 3]],
        np.array([[1, 0, 0], [0.0, -2.5, 3]]),
        (row for row in ([1, 0, 0], (0.0, -2.5, 3))),
    ],
    ids=["lists", "ndarray", "generator"],
)
def test_input_spec_bone_directions_become_float_triples(table):
    spec = InputSpec(bone_directions=table)
    assert spec.bone_directions == ((1.0, 0.0, 0.0), (0.0, -2.5, 3.0))
    assert all(type(x) is float for row in spec.bone_directions for x in row)


def test_input_spec_bone_directions_still_reject_bad_tables():
    with pytest.raises(DTypeError, match=r"InputSpec\.bone_directions: expected an array"):
        InputSpec(bone_directions="xyz")
    with pytest.raises(DTypeError, match=r"InputSpec\.bone_directions\[1\]"):
        InputSpec(bone_directions=[[1, 0, 0], 5])
    with pytest.raises(DTypeError, match="booleans"):
        InputSpec(bone_directions=[[True, False, False]])


def test_input_spec_grid_centre_is_three_floats():
    grid = InputSpec(resolution=16, voxel_size=20.0).grid(np.array([[1], [2], [3]], np.int32), 0.5)
    assert grid.center == (1.0, 2.0, 3.0) and all(type(v) is float for v in grid.center)
    assert (grid.resolution, grid.voxel_size) == (16, 20.0)


def test_numbering_check_names_the_missing_image(tmp_path: Path):
    with pytest.raises(FormatError, match=r"lacks 2 numbered frame image\(s\).*frame number\(s\) 2, 4"):
        _check_numbering(["img_001.png", "img_003.png", "img_005.png"], tmp_path)
    with pytest.raises(FormatError, match="the same frame number 1"):
        _check_numbering(["img_1.png", "img_01.png"], tmp_path)
    # not one numbering pattern (a name without a number, two prefixes): not checked
    assert _check_numbering(["img_001.png", "cover.png", "img_009.png"], tmp_path) is None
    assert _check_numbering(["a_001.png", "b_009.png"], tmp_path) is None
    assert _check_numbering(["img_007.png"], tmp_path) is None


def _bone_samples(seed: int, n: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    joints = rng.normal(scale=300.0, size=(n, 21, 3))
    q = rng.normal(size=(n, 13, 4))
    return joints, q / np.linalg.norm(q, axis=-1, keepdims=True)


def test_pooled_bone_directions_concatenates_the_chosen_sequences():
    a, b = doctor.SequenceReport(1, "acting1"), doctor.SequenceReport(2, "walking2")
    a.bone_samples, b.bone_samples = _bone_samples(0, 5), _bone_samples(1, 3)
    report = doctor.DoctorReport("root", sequences=[a, doctor.SequenceReport(3, "freestyle1"), b])

    got = doctor.pooled_bone_directions(report)
    want = skeleton.estimate_imu_bone_directions(
        np.concatenate([a.bone_samples[0], b.bone_samples[0]]), np.concatenate([a.bone_samples[1], b.bone_samples[1]])
    ).to_dict()
    assert got == {**want, "sequences": ["S1 acting1", "S2 walking2"], "frame_step": doctor.BONE_SAMPLE_STEP}

    only_b = doctor.pooled_bone_directions(report, [("2", "WALKING2")])
    want_b = skeleton.estimate_imu_bone_directions(*b.bone_samples).to_dict()
    assert only_b == {**want_b, "sequences": ["S2 walking2"], "frame_step": doctor.BONE_SAMPLE_STEP}
    assert doctor.pooled_bone_directions(report, [(3, "freestyle1")]) is None


class _Mattes:
    """A matte source of ``size`` (W, H) whose frames are all foreground."""

    def __init__(self, size: tuple[int, int]) -> None:
        self.size = size

    def read(self, index: int) -> np.ndarray:
        return np.full((self.size[1], self.size[0]), 255, np.uint8)


class _Sequence:
    """The parts of a TCSequence the reprojection check uses: 3 cameras of 64 x 48 px."""

    def __init__(self, sizes: list[tuple[int, int]]) -> None:
        k = [[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]]
        self.cameras = [Camera(k, np.eye(3), [0.0, 0.0, 3000.0], image_size=(64, 48)) for _ in sizes]
        self.root = Path("root")  # the doctor names files relative to it
        self.paths = {f"cam{c}": self.root / f"cam{c}.mp4" for c in range(1, len(sizes) + 1)}
        self.sources = {c: _Mattes(s) for c, s in enumerate(sizes, start=1)}
        self.closed = False

    def matte_source(self, camera: int) -> _Mattes:
        return self.sources[camera]

    def close(self) -> None:
        self.closed = True


def test_reprojection_check_scales_cameras_to_their_mattes():
    # cam1 as calibrated, cam2 half size (a uniform scale), cam3 squeezed (none), cam4 skipped
    seq = _Sequence([(64, 48), (32, 24), (50, 48), (64, 48)])
    rep = doctor.SequenceReport(1, "acting1")
    joints = np.zeros((4, 21, 3))  # every joint on the optical axis: pixel (32, 24) of 64 x 48
    doctor._check_reprojection(rep, seq, joints, 2, skip={4})
    assert seq.closed
    assert [(i.severity, i.code, i.stream) for i in rep.issues] == [
        ("info", "matte_size", "cam2"),
        ("error", "matte_size", "cam3"),
    ]
    assert rep.issues[0].message == "cam2: mattes are 32x24, calibration 64x48: using the scaled camera"
    assert (
        rep.issues[1].message == "cam3: mattes are 50x48 but the calibration says 64x48 (not a uniform scale): cam3.mp4"
    )
    per_cam = rep.metrics["reprojection"]
    assert sorted(per_cam) == ["cam1", "cam2"]
    for v in per_cam.values():
        assert v == {"on_foreground": 1.0, "joints_in_image": 2 * 21, "frames": 2}
    assert rep.metrics["reprojection_min"] == 1.0


def test_parse_list_subjects_and_names():
    assert _parse_list(None, int) is None
    assert _parse_list("S1, s2;3", int) == [1, 2, 3]
    assert _parse_list(np.int64(4), int) == [4]
    assert _parse_list(["s5", 6], int) == [5, 6]
    assert _parse_list("Acting1,WALKING2,", str) == ["acting1", "walking2"]
    with pytest.raises(ArgumentError, match="expected subject numbers like 1,2 or S1,S2, got 'x'"):
        _parse_list("1,x", int)


def test_split_indices_without_a_protocol_split():
    subj = np.array([1, 1, 1, 2, 2])
    seq = np.array(["acting1"] * 3 + ["walking2"] * 2)
    frame = np.array([0, 1, 2, 0, 1])
    keys = (subj, seq, frame)
    lengths = {(1, "acting1"): 3, (2, "walking2"): 2}
    np.testing.assert_array_equal(split_indices(keys, None, lengths), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(split_indices(keys, "all", lengths), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(split_indices(keys, "TRAIN_ALL", lengths), [0, 1, 2, 3, 4])


def test_split_indices_frame_level_split():
    # 100 frames: 10 held out (ceil 10 %), a gap of min(60, 10) frames before them -> fit [0, 80)
    frame = np.arange(100)
    keys = (np.ones(100, np.int64), np.array(["acting1"] * 100), frame)
    idx = split_indices(keys, "train", {(1, "acting1"): 100})
    np.testing.assert_array_equal(idx, np.arange(80))
    np.testing.assert_array_equal(split_indices(keys, "val", {(1, "acting1"): 100}), np.arange(90, 100))
