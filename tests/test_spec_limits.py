"""Limits of the model-input contract and of the per-joint error.

1. :class:`deepfuse.InputSpec` checks every field in one place: a valid spec survives
   ``to_json``/``from_json`` (and ``to_dict``/``from_dict``) bit for bit, specs written by earlier
   versions still load, and a spec with one corrupted field raises
   :class:`~deepfuse.errors.ArgumentError` naming that field (``InputSpec.<field>: ...``).
2. The evaluation, plotting and reproduction code measure per-joint errors with the one formula
   of :func:`deepfuse.metrics.mpjpe`: identical to ``np.linalg.norm(pred - gt, axis=-1)`` on
   poses in mm, finite where that norm overflows.
"""

from __future__ import annotations

import json
import math
import re
import struct
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import deepfuse as df
from deepfuse import metrics, reproduce, skeleton
from deepfuse import plots as P
from deepfuse.errors import ArgumentError, DeepfuseError, DTypeError
from deepfuse.evaluation import Predictions
from deepfuse.metrics import joint_distances as _joint_errors
from deepfuse.sample import CENTER_MODES, JOINT_SETS, POOLINGS, VOLUMES, InputSpec

# ------------------------------------------------------------------------------------------------
# 1. InputSpec
# ------------------------------------------------------------------------------------------------


def test_joint_set_names_are_those_of_the_metrics_tables():
    assert JOINT_SETS == ("tc21", "h36m17")
    assert metrics.default_joint_sets(21)[0].name == "tc21"
    assert metrics.default_joint_sets(17)[0].name == "h36m17"


@pytest.mark.parametrize("bad", [5, "tc16", "h36m14", "TC21", "", None, ["tc21"]])
def test_joint_set_is_checked(bad):
    with pytest.raises(ArgumentError, match=r"^InputSpec\.joint_set: expected one of \['tc21', 'h36m17'\], got "):
        InputSpec(joint_set=bad)
    with pytest.raises(ArgumentError, match=r"^InputSpec\.joint_set: "):
        InputSpec.from_json(json.dumps({"joint_set": bad}))
    with pytest.raises(ArgumentError, match=r"^InputSpec\.joint_set: "):
        InputSpec.from_dict({"joint_set": bad})


@pytest.mark.parametrize("names", [5, None, 2.5, object(), {"a", "b"}, {"a": 1, "b": 2}, np.array("ab"), [1, 2]])
def test_from_dict_with_unusable_camera_names_names_the_field(names):
    with pytest.raises(ArgumentError, match=r"^InputSpec\.camera_names: expected an array of name strings"):
        InputSpec.from_dict({"num_cameras": 2, "camera_names": names})


def test_from_dict_with_a_key_that_is_not_a_string():
    with pytest.raises(ArgumentError, match=r"^InputSpec: unknown field\(s\) \[1, 'x'\]$"):
        InputSpec.from_dict({1: 2, "x": 3, "resolution": 32})


@pytest.mark.parametrize("value", [np.array(["gt", "hull"]), ("gt",), 5])
def test_choice_fields_refuse_arrays_and_numbers(value):
    for name in ("center", "pooling", "volume", "joint_set"):
        with pytest.raises(ArgumentError, match=rf"^InputSpec\.{name}: expected one of"):
            InputSpec(**{name: value})


def test_an_empty_bone_table_is_refused_as_it_could_not_be_read_back():
    with pytest.raises(df.ShapeError, match=r"^InputSpec\.bone_directions: .*B >= 1, got \(0, 3\)"):
        InputSpec(bone_directions=np.zeros((0, 3)))
    with pytest.raises(ArgumentError, match=r"^InputSpec\.bone_directions: "):
        InputSpec.from_json('{"bone_directions": []}')


def test_a_spec_written_by_an_earlier_version_loads_bit_for_bit():
    """What the first InputSpec wrote into weights files (no ``volume`` field yet)."""
    table = skeleton.IMU_BONE_DIRECTION.tolist()
    old = json.dumps({"bone_directions": table, "camera_names": [f"cam{k}" for k in range(1, 9)], "center": "hull",
                      "joint_set": "tc21", "num_cameras": 8, "num_joints": 21, "pooling": "mean", "resolution": 64,
                      "threshold": 0.5, "voxel_size": 35.0}, sort_keys=True)  # fmt: skip
    spec = InputSpec.from_json(old)
    assert (spec.resolution, spec.voxel_size, spec.num_cameras, spec.num_joints) == (64, 35.0, 8, 21)
    assert spec.camera_names == tuple(f"cam{k}" for k in range(1, 9))
    assert (spec.joint_set, spec.threshold, spec.center, spec.pooling, spec.volume) == (
        "tc21",
        0.5,
        "hull",
        "mean",
        "mcv",
    )
    np.testing.assert_array_equal(spec.bone_table, skeleton.IMU_BONE_DIRECTION)
    assert json.loads(spec.to_json()) == {**json.loads(old), "volume": "mcv"}
    h36m = InputSpec.from_json(json.dumps({"num_cameras": 4, "num_joints": 17, "joint_set": "h36m17"}))
    assert (h36m.num_cameras, h36m.num_joints, h36m.joint_set, h36m.bone_directions) == (4, 17, "h36m17", None)


_direction = st.tuples(*[st.floats(-1e6, 1e6, allow_nan=False)] * 3).filter(any)


@st.composite
def valid_fields(draw):
    k = draw(st.integers(1, 12))
    return {
        "resolution": draw(st.integers(1, 512)),
        "voxel_size": draw(st.floats(0.0, 1e300, exclude_min=True)),
        "num_cameras": k,
        "camera_names": draw(st.one_of(st.just(()), st.lists(st.text(max_size=6), min_size=k, max_size=k).map(tuple))),
        "num_joints": draw(st.integers(1, 64)),
        "joint_set": draw(st.sampled_from(JOINT_SETS)),
        "threshold": draw(st.floats(0.0, 1.0, exclude_min=True)),
        "center": draw(st.sampled_from(CENTER_MODES)),
        "pooling": draw(st.sampled_from(POOLINGS)),
        "bone_directions": draw(st.one_of(st.none(), st.lists(_direction, min_size=1, max_size=14).map(tuple))),
        "volume": draw(st.sampled_from(VOLUMES)),
    }


def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


@given(fields=valid_fields())
def test_valid_specs_keep_their_values_and_round_trip(fields):
    spec = InputSpec(**fields)
    for name, value in fields.items():  # stored as given, bit for bit
        got = getattr(spec, name)
        if isinstance(value, float):
            assert type(got) is float and _bits(got) == _bits(value)
        elif name == "bone_directions" and value is not None:
            assert [[_bits(x) for x in r] for r in got] == [[_bits(float(x)) for x in r] for r in value]
        else:
            assert got == value
    text = spec.to_json()
    for back in (InputSpec.from_json(text), InputSpec.from_dict(spec.to_dict()), InputSpec.from_dict(fields)):
        assert back == spec and back.to_json() == text
        assert _bits(back.voxel_size) == _bits(spec.voxel_size) and _bits(back.threshold) == _bits(spec.threshold)


# Invalid values of each field, as JSON values (NaN and infinities are what Python's json writes).
_NAN, _INF = float("nan"), float("inf")
_BAD_INT = [0, -1, 1.5, "8", None, True, False, [8], {}, _NAN, _INF]
_BAD = {
    "resolution": _BAD_INT,
    "num_cameras": _BAD_INT,
    "num_joints": _BAD_INT,
    "voxel_size": [0, 0.0, -35.0, _NAN, _INF, -_INF, "35", None, True, [35.0], {}],
    "threshold": [0, 0.0, -0.5, 1.5, 1.0000000000000002, _NAN, _INF, "0.5", None, True, [0.5]],
    "camera_names": [5, "ab", None, [1], [[1]], [None], {"a": 1}, 2.5],
    "joint_set": [5, "tc16", "", "TC21", None, ["tc21"], "all"],
    "center": ["x", 5, None, ["gt"], "GT", ""],
    "pooling": ["sum", 5, None, ["mean"], "MEAN"],
    "volume": ["hull", 5, None, ["mcv"], "MCV"],
    "bone_directions": [5, "abc", {"a": 1}, [], [[]], [[1, 0]], [[1, 0, 0, 0]], [1, 0, 0], [[1, 0, "a"]],
                        [[0, 0, 0]], [[_NAN, 0, 0]], [[_INF, 0, 0]], [[True, False, False]], [[1, 0, True]],
                        [[1, 0, 0], 2], [[None, 0, 0]], [[[1, 0, 0]]]],
}  # fmt: skip
# Values only a Python caller can pass to from_dict.
_BAD_PY = {
    "camera_names": [object(), {"a", "b"}, np.array("ab"), np.array([1.0, 2.0])],
    "center": [np.array(["gt", "hull"]), object()],
    "bone_directions": [np.zeros((0, 3)), np.array([[True, False, False]]), (r for r in ()), object(), 1j],
    "voxel_size": [1j, np.array([35.0]), object()],
}
_CORRUPTIONS = [(name, v) for name, vals in _BAD.items() for v in vals]


def _names_the_field(exc: BaseException, name: str) -> bool:
    return re.match(rf"^InputSpec\.{name}(\[\d+\])?: ", str(exc)) is not None


@given(fields=valid_fields(), corruption=st.sampled_from(_CORRUPTIONS))
def test_one_corrupted_field_is_an_argument_error_naming_it(fields, corruption):
    name, bad = corruption
    d = InputSpec(**fields).to_dict()
    d[name] = bad
    with pytest.raises(ArgumentError) as info:
        InputSpec.from_json(json.dumps(d))
    assert _names_the_field(info.value, name), str(info.value)
    with pytest.raises(ArgumentError) as info:
        InputSpec.from_dict(d)
    assert _names_the_field(info.value, name), str(info.value)
    with pytest.raises(DeepfuseError) as info:  # the constructor: the matching class, the same field
        InputSpec(**d)
    assert _names_the_field(info.value, name), str(info.value)


@given(fields=valid_fields(), name=st.sampled_from(sorted(_BAD_PY)), data=st.data())
def test_python_only_corruptions_in_from_dict(fields, name, data):
    d = {**fields, name: data.draw(st.sampled_from(_BAD_PY[name]))}
    with pytest.raises(ArgumentError) as info:
        InputSpec.from_dict(d)
    assert _names_the_field(info.value, name), str(info.value)


@given(fields=valid_fields(), extra=st.integers(1, 3))
def test_a_camera_name_count_that_is_not_the_camera_count(fields, extra):
    d = InputSpec(**fields).to_dict()
    d["camera_names"] = ["c"] * (d["num_cameras"] + extra)
    with pytest.raises(ArgumentError, match=r"^InputSpec\.camera_names: \d+ names for \d+ cameras$"):
        InputSpec.from_json(json.dumps(d))


# ------------------------------------------------------------------------------------------------
# 2. Per-joint errors: the one formula of metrics.mpjpe
# ------------------------------------------------------------------------------------------------


def _poses(seed: int, n: int = 50, j: int = 21) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    gt = rng.normal(0.0, 600.0, (n, j, 3)) + [0.0, 0.0, 900.0]
    pred = gt + rng.normal(0.0, 40.0, gt.shape)
    pred[0, 0] = gt[0, 0]  # a zero error
    return pred, gt


@pytest.mark.parametrize("seed", range(3))
def test_joint_errors_are_the_plain_norm_on_poses_in_mm(seed):
    pred, gt = _poses(seed)
    ref = np.linalg.norm(pred - gt, axis=-1)
    got = _joint_errors(pred, gt)
    assert got.dtype == np.float64 and got.shape == ref.shape
    assert np.array_equal(got.view(np.uint64), ref.view(np.uint64))
    assert np.array_equal(got, metrics.mpjpe(pred, gt))


def _predictions(pred: np.ndarray, gt: np.ndarray) -> Predictions:
    n = pred.shape[0]
    meta = {k: [] for k in ("subject", "sequence", "frame", "partial", "seen", "grid_centre", "source")}
    return Predictions(methods={"m": ("m1", "m2")}, pred={"m2": [pred]}, gt=[gt], conf={"m2": [np.full(pred.shape[:2], 0.5)]},
                       meta={**meta, "camera_subset": ["all"] * n})  # fmt: skip


def test_stage2_confidence_errors_are_finite_for_huge_coordinates():
    pred, gt = _poses(0, n=4, j=3)
    pred[1, 2], gt[1, 2] = (3e200, 4e200, 0.0), (0.0, 0.0, 0.0)  # |d|^2 overflows float64
    c, e = _predictions(pred, gt).stage2_confidence("m2")
    assert c.shape == e.shape == (4, 3)
    assert e[1, 2] == pytest.approx(math.hypot(3e200, 4e200), rel=1e-15)
    rest = np.ones((4, 3), bool)
    rest[1, 2] = False
    assert np.array_equal(e[rest], np.linalg.norm((pred - gt)[rest], axis=-1))


def test_stage2_confidence_errors_are_nan_where_a_pose_is_not_finite():
    """A calibration drops such pairs: they must not become a silent 0 mm."""
    pred, gt = _poses(1, n=3, j=4)
    pred[0, 1, 2], gt[2, 3, 0], pred[1, 0, 1] = np.nan, np.nan, np.inf
    _, e = _predictions(pred, gt).stage2_confidence("m2")
    bad = np.zeros((3, 4), bool)
    bad[0, 1] = bad[2, 3] = bad[1, 0] = True
    assert np.isnan(e[bad]).all()
    assert np.array_equal(e[~bad], np.linalg.norm(pred - gt, axis=-1)[~bad])


def _skeleton_titles(monkeypatch, gt, preds) -> list[str]:
    figs = []
    monkeypatch.setattr(P, "_save", lambda fig, path, dpi: figs.append(fig) or Path(path))
    P.plot_skeletons(gt, preds, "unused.png", parents=(-1, 0, 1), frames=[0, 1], dpi=20)
    return [ax.get_title() for ax in figs[0].axes if ax.get_title()]


def test_skeleton_panel_titles_give_the_mean_joint_error(monkeypatch):
    gt = np.array([[[0.0, 0, 0], [0, 0, 100], [0, 0, 200]]] * 2)
    p = gt.copy()
    p[0, :, 0] += (30.0, 40.0, 50.0)  # 30, 40, 50 mm: mean 40
    p[1, 2] += (3e200, 4e200, 0.0)  # frame 1: 0, 0, 5e200 mm
    titles = _skeleton_titles(monkeypatch, gt, {"p": p})
    assert titles[0] == "frame 0\np: 40 mm"
    value = float(re.match(r"frame 1\np: (\d+) mm$", titles[1]).group(1))  # not "inf"
    assert value == pytest.approx(5e200 / 3, rel=1e-12)


def test_bf16_shift_is_the_joint_distance(monkeypatch):
    class _Res:
        def value(self, stage, joint_set):
            return 1.0

    class _Pred:
        def __init__(self, stage2):
            self.pred = {"stage2": [stage2]}

    a = np.zeros((2, 3, 3))
    b = a.copy()
    b[0, 0] = (3.0, 4.0, 0.0)  # 5 mm
    b[1, 2] = (3e200, 4e200, 0.0)  # 5e200 mm, finite
    runs = iter([(_Pred(a), _Res()), (_Pred(b), _Res())])
    monkeypatch.setattr(reproduce._Net, "loaded", staticmethod(lambda base, label, **kw: label))
    monkeypatch.setattr(reproduce, "_collect", lambda models, path, sel: next(runs))
    out = reproduce._bf16(None, Path("shards"), None)
    assert out["frames"] == 2
    assert out["max_shift"] == pytest.approx(5e200, rel=1e-15)
    assert out["mean_shift"] == pytest.approx((5.0 + 5e200) / 6, rel=1e-15)


@pytest.mark.parametrize("num_joints", [21, 17, 32, 5])
def test_joint_set_for_is_the_rule_of_every_spec_writer(num_joints):
    """One rule for the trainer, inference and old weights files: 21 joints are tc21 (the first
    set metrics reports for TotalCapture), anything else h36m17."""
    from deepfuse.metrics import default_joint_sets
    from deepfuse.sample import JOINT_SETS, joint_set_for

    name = joint_set_for(num_joints)
    assert name in JOINT_SETS
    assert name == ("tc21" if num_joints == 21 else "h36m17")
    if num_joints in (21, 17):
        assert default_joint_sets(num_joints)[0].name == name


# --- InputSpec.bone_directions: float triples from any table --------------------------------------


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
