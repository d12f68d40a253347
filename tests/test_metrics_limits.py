"""Limits of deepfuse.metrics and the grid-local frame functions: unknown result keys, extreme
coordinates, malformed results JSON, non-finite geometry input.

References are hand-computed values, plain numpy and ``math.hypot``; "the old formula" is the
expression each function used before, which normal input must still give bit for bit.
"""

from __future__ import annotations

import json
import math
import re
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from deepfuse import errors
from deepfuse import geometry as G
from deepfuse import metrics as M
from deepfuse.errors import (
    ArgumentError,
    DeepfuseError,
    DTypeError,
    FormatError,
    NonFiniteError,
    ShapeError,
    UnknownKeyError,
)
from deepfuse.sample import InputSpec


def _row(stage, js, metric, bd, group, value, count=4):
    return M.ResultRow(stage, js, metric, bd, group, value, count)


def _table() -> M.Results:
    """A hand-made table: two stages, two joint sets, both metrics, a 'seen' breakdown."""
    rows = []
    for stage in ("stage1", "stage2"):
        for js in ("tc21", "tc16"):
            for metric in ("mpjpe", "pa_mpjpe"):
                rows.append(_row(stage, js, metric, "overall", "all", 50.0))
                rows += [_row(stage, js, metric, "seen", g, 40.0, 2) for g in ("seen", "unseen")]
    return M.Results(tuple(rows), {"units": "mm"})


# ------------------------------------------------------------------------------------------------
# 1. Unknown keys: UnknownKeyError, a DeepfuseError and a KeyError with a clean message
# ------------------------------------------------------------------------------------------------


def test_unknown_key_error_class():
    assert issubclass(UnknownKeyError, DeepfuseError) and issubclass(UnknownKeyError, KeyError)
    assert "UnknownKeyError" in errors.__all__
    e = UnknownKeyError("unknown stage 'x' (have: 'a')")
    assert str(e) == "unknown stage 'x' (have: 'a')"  # a plain KeyError would add quotes
    assert str(KeyError("m")) == "'m'"
    assert errors.one_line(e) == "unknown stage 'x' (have: 'a')"


@pytest.mark.parametrize(
    "args, message",
    [
        (("nope",), "unknown stage 'nope' (have: 'stage1', 'stage2')"),
        (("stage1", "tc99"), "unknown joint set 'tc99' for stage 'stage1' (have: 'tc21', 'tc16')"),
        (("stage2", "tc16", "mae"),
         "unknown metric 'mae' for stage 'stage2', joint set 'tc16' (have: 'mpjpe', 'pa_mpjpe')"),
        (("stage1", None, "mpjpe", "action"),
         "unknown breakdown 'action' for stage 'stage1', joint set 'tc21', metric 'mpjpe' (have: 'overall', 'seen')"),
        (("stage1", "tc21", "pa_mpjpe", "seen", "maybe"),
         "unknown group 'maybe' for stage 'stage1', joint set 'tc21', metric 'pa_mpjpe', breakdown 'seen' "
         "(have: 'seen', 'unseen')"),
    ],
)  # fmt: skip
def test_results_value_names_the_unknown_level(args, message):
    res = _table()
    with pytest.raises(UnknownKeyError) as info:
        res.value(*args)
    assert str(info.value) == message
    with pytest.raises(KeyError):  # existing ``except KeyError`` code keeps working
        res.value(*args)
    assert res.get(*args) is None
    assert res.value("stage1", "tc21", "pa_mpjpe", "seen", "unseen") == 40.0  # known keys unchanged


def test_empty_results_lookups():
    empty = M.Results(())
    with pytest.raises(UnknownKeyError, match=r"^unknown stage 'stage1' \(have: none\)$"):
        empty.value("stage1")
    assert empty.get("stage1") is None and empty.groups("joint") == {}


def test_evaluator_joint_errors_unknown_keys():
    rng = np.random.default_rng(3)
    gt = rng.normal(size=(4, 5, 3)) * 300
    ev = M.Evaluator()
    ev.add({"a": gt + 1.0, "b": gt - 2.0}, gt)
    with pytest.raises(UnknownKeyError, match=r"^unknown method 'nope': not evaluated \(have: 'a', 'b'\)$"):
        ev.joint_errors("nope")
    with pytest.raises(UnknownKeyError, match=r"^unknown metric 'mae' \(have: 'mpjpe', 'pa_mpjpe'\)$"):
        ev.frame_errors("a", "mae")
    with pytest.raises(KeyError, match=r"unknown joint set 'tc16': not evaluated \(have: 'all'\)"):
        ev.joint_errors("a", "mpjpe", "tc16")
    np.testing.assert_allclose(ev.joint_errors("b"), np.full((4, 5), math.sqrt(12.0)), rtol=1e-15)


# ------------------------------------------------------------------------------------------------
# 2. MPJPE of extreme coordinates: no overflow of the squares, normal input bit for bit
# ------------------------------------------------------------------------------------------------


def _hypot_rows(p, g):
    """Independent reference: math.hypot (scaled, correctly rounded in CPython) row by row."""
    d = (np.asarray(p, float) - np.asarray(g, float)).reshape(-1, 3)
    return np.array([math.hypot(*map(float, r)) for r in d]).reshape(np.shape(p)[:-1])


@pytest.mark.parametrize("scale", [1e200, 1e-200, 1e300, 1e-300])
def test_mpjpe_huge_and_tiny_coordinates_hand_values(scale):
    p = np.array([[[3.0, 0.0, 0.0], [1.0, 2.0, 2.0]]]) * scale
    g = np.array([[[0.0, -4.0, 0.0], [0.0, 0.0, 0.0]]]) * scale
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no overflow/underflow warning either
        got = M.mpjpe(p, g)
    assert np.all(np.isfinite(got)) and np.all(got > 0)
    np.testing.assert_allclose(got, np.array([[5.0, 3.0]]) * scale, rtol=1e-15)


def test_mpjpe_distance_beyond_float64_is_inf_not_nan():
    p = np.array([[[1.5e308, 0.0, 0.0], [1.0, 0.0, 0.0]]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = M.mpjpe(p, -p)
    assert got[0, 0] == np.inf and got[0, 1] == 2.0


def test_mpjpe_mixed_rows_keep_the_normal_ones_exact():
    rng = np.random.default_rng(5)
    p, g = rng.normal(size=(6, 21, 3)) * 400, rng.normal(size=(6, 21, 3)) * 400
    old = np.linalg.norm(p - g, axis=-1)
    p[2, 7] = [1e250, -3e250, 2e250]
    got = M.mpjpe(p, g)
    np.testing.assert_allclose(got[2, 7], _hypot_rows(p[2, 7], g[2, 7]), rtol=1e-15)
    keep = np.ones(got.shape, bool)
    keep[2, 7] = False
    np.testing.assert_array_equal(got[keep], old[keep])


coord = st.floats(-1e5, 1e5, allow_nan=False, allow_infinity=False)
pose = st.lists(st.tuples(coord, coord, coord), min_size=1, max_size=5)


@settings(max_examples=60, deadline=None)
@given(pose, pose)
def test_mpjpe_matches_the_old_formula_on_normal_input(a, b):
    n = min(len(a), len(b))
    p, g = np.array([a[:n]]), np.array([b[:n]])
    old = np.linalg.norm(p - g, axis=-1)
    got = M.mpjpe(p, g)
    true = _hypot_rows(p, g)
    # The distances of any pose in mm (classified by the true distance: the old formula
    # underflows to 0 below ~1e-154, where the new one is right)
    normal = (true == 0) | ((true >= 1e-150) & (true <= 1e150))
    np.testing.assert_array_equal(got[normal], old[normal])
    np.testing.assert_allclose(got, true, rtol=1e-15, atol=0)  # and tiny ones are right


big = st.floats(-1e300, 1e300, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None)
@given(st.tuples(big, big, big), st.tuples(big, big, big))
def test_mpjpe_is_finite_for_any_finite_distance(a, b):
    p, g = np.array([[a]]), np.array([[b]])
    ref = _hypot_rows(p, g)
    got = M.mpjpe(p, g)
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, ref, rtol=1e-15, atol=0)


def test_evaluator_mpjpe_huge_coordinates_and_normal_unchanged():
    rng = np.random.default_rng(8)
    gt = rng.normal(size=(3, 4, 3)) * 400
    pred = gt + rng.normal(size=gt.shape) * 30
    ev = M.Evaluator()
    ev.add({"m": pred}, gt)
    np.testing.assert_array_equal(ev.joint_errors("m"), np.linalg.norm(pred - gt, axis=-1))
    res = M.evaluate_predictions({"m": pred * 1e200}, gt * 1e200)
    ref = _hypot_rows(pred * 1e200, gt * 1e200).mean()
    assert math.isfinite(res.value("m")) and res.value("m") == pytest.approx(ref, rel=1e-12)
    assert math.isfinite(res.value("m", None, "pa_mpjpe"))
    frames = _hypot_rows(pred * 1e200, gt * 1e200).mean(axis=1)
    std = res.value("m", None, "mpjpe", "frame_stats", "std")  # the squares would overflow
    assert std == pytest.approx(1e200 * (frames / 1e200).std(), rel=1e-9)
    small = M.evaluate_predictions({"m": pred}, gt)
    assert small.value("m", None, "mpjpe", "frame_stats", "std") == np.linalg.norm(pred - gt, axis=-1).mean(1).std()


# ------------------------------------------------------------------------------------------------
# 3. Results.from_json / read_json: FormatError for malformed and wrongly typed JSON
# ------------------------------------------------------------------------------------------------

_COLS = list(M.RESULT_COLUMNS)
_OK_ROW = ["s", "tc21", "mpjpe", "overall", "all", 1.5, 3]


def test_from_json_syntax_error_names_line_and_column():
    text = '{\n  "meta": {},\n  "columns": [1,\n}'
    with pytest.raises(FormatError) as info:
        M.Results.from_json(text)
    with pytest.raises(json.JSONDecodeError) as raw:
        json.loads(text)
    r = raw.value
    assert str(info.value) == f"not valid JSON ({r.msg} at line {r.lineno}, column {r.colno})"
    assert info.value.line == r.lineno == 4 and isinstance(info.value, ValueError)
    assert not isinstance(info.value, json.JSONDecodeError)
    for junk in ("", "{", '{"a": 1}\n{'):
        with pytest.raises(FormatError, match=r"^not valid JSON \(.* at line \d+, column \d+\)$"):
            M.Results.from_json(junk)
    with pytest.raises(FormatError, match="UTF-8"):
        M.Results.from_json(b"\xff{}")
    with pytest.raises(DTypeError, match="from_json"):
        M.Results.from_json(None)


@pytest.mark.parametrize(
    "doc, message",
    [
        ([1, 2], "expected an object with 'meta', 'columns' and 'rows', got an array"),
        (None, "expected an object .*, got null"),
        ({"meta": {}, "results": {}}, "missing 'columns' and 'rows'"),
        ({"columns": _COLS}, "missing 'rows'"),
        ({"columns": 5, "rows": []}, "'columns' must be .*, got a number"),
        ({"columns": _COLS[:-1], "rows": []}, r"'columns' must be .*, got \['stage'"),
        ({"columns": _COLS, "rows": {}}, "'rows' must be an array of rows, got an object"),
        ({"columns": _COLS, "rows": [], "meta": [1]}, "'meta' must be an object, got an array"),
        ({"columns": _COLS, "rows": [_OK_ROW, 5]}, r"rows\[1\]: expected 7 values .*, got a number"),
        ({"columns": _COLS, "rows": [_OK_ROW[:4]]}, r"rows\[0\]: expected 7 values .*, got 4 values"),
        ({"columns": _COLS, "rows": [[1, *_OK_ROW[1:]]]}, r"rows\[0\]: stage must be a string, got a number"),
        ({"columns": _COLS, "rows": [[*_OK_ROW[:4], [], 1.0, 1]]}, r"rows\[0\]: group must be a string, got an array"),
        ({"columns": _COLS, "rows": [[*_OK_ROW[:5], "1.5", 1]]}, r"rows\[0\]: value must be a number of mm or null"),
        ({"columns": _COLS, "rows": [[*_OK_ROW[:5], True, 1]]}, r"rows\[0\]: value must be a number"),
        ({"columns": _COLS, "rows": [[*_OK_ROW[:6], 1.5]]}, r"rows\[0\]: count must be a non-negative integer, got 1.5"),
        ({"columns": _COLS, "rows": [[*_OK_ROW[:6], -1]]}, r"rows\[0\]: count must be a non-negative integer"),
        ({"columns": _COLS, "rows": [[*_OK_ROW[:6], "3"]]}, r"rows\[0\]: count must be a non-negative integer"),
    ],
)  # fmt: skip
def test_from_json_wrong_types_are_format_errors(doc, message):
    for parse in (lambda: M.Results.from_json(json.dumps(doc)), lambda: M.Results.from_dict(doc)):
        with pytest.raises(FormatError, match=f"^not a deepfuse results table: {message}"):
            parse()


def test_from_json_valid_tables_unchanged():
    res = _table().with_meta(num_frames=4, joint_sets={"tc21": {"indices": [0]}})
    assert M.Results.from_json(res.to_json()) == res
    assert M.Results.from_json(res.to_json().encode()) == res
    doc = {"columns": _COLS, "rows": [[*_OK_ROW[:5], None, 2.0]]}  # null value, integral count
    back = M.Results.from_json(json.dumps(doc))
    assert back.rows == (M.ResultRow("s", "tc21", "mpjpe", "overall", "all", None, 2),) and back.meta == {}
    assert math.isnan(back.value("s"))


def test_read_json_names_file_and_line(tmp_path):
    f = tmp_path / "eval.json"
    f.write_text('{"meta": {},\n"columns": ]}')
    with pytest.raises(FormatError, match=r"eval\.json:2: not valid JSON \(.* at line 2, column 12\)$") as info:
        M.read_json(f)
    assert info.value.path == f and info.value.line == 2
    f.write_text(json.dumps({"columns": _COLS, "rows": [[*_OK_ROW[:6], None]]}))
    with pytest.raises(FormatError, match=r"eval\.json: not a deepfuse results table: rows\[0\]: count"):
        M.read_json(f)


def test_input_spec_from_json_wrong_types_name_the_field():
    cases = {
        '{"camera_names": 5}': r"^InputSpec\.camera_names: expected an array of name strings, got 5$",
        '{"num_cameras": 2, "camera_names": "ab"}': r"^InputSpec\.camera_names: .*got 'ab'$",
        '{"camera_names": [[1]]}': r"^InputSpec\.camera_names: ",
        '{"bone_directions": 5}': r"^InputSpec\.bone_directions: expected an array of \(x, y, z\) arrays",
        '{"bone_directions": [[1, 0, 0], 2]}': r"^InputSpec\.bone_directions\[1\]: expected an \(x, y, z\) array, got 2$",
    }  # fmt: skip
    for text, message in cases.items():
        with pytest.raises(errors.ArgumentError, match=message):
            InputSpec.from_json(text)
    with pytest.raises(errors.ArgumentError, match=r"line 1 column 2"):
        InputSpec.from_json("{")
    spec = InputSpec(num_cameras=2, camera_names=("a", "b"), bone_directions=((1.0, 0.0, 0.0),))
    assert InputSpec.from_json(spec.to_json()) == spec


# ------------------------------------------------------------------------------------------------
# 4. Grid-local frame functions: NonFiniteError naming the argument; finite input bit for bit
# ------------------------------------------------------------------------------------------------


def _rz_old(yaw):
    """The formula rz used before (np.stack of the rows)."""
    y = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(y), np.sin(y)
    z, o = np.zeros_like(y), np.ones_like(y)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_frame_functions_refuse_non_finite(bad):
    p = np.ones((2, 4, 3))
    c = np.zeros((2, 3))
    y = np.array([0.1, 0.2])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # refused before cos(inf) or inf - inf could warn
        # a scalar has no index: its value instead (it said "at index ()")
        with pytest.raises(NonFiniteError, match=rf"^yaw: holds a non-finite value \({re.escape(str(bad))}\)$"):
            G.rz(bad)
        with pytest.raises(NonFiniteError, match=r"^yaw: .*index \(1,\)$"):
            G.rz([0.0, bad])
        pb = p.copy()
        pb[1, 2, 0] = bad
        with pytest.raises(NonFiniteError, match=r"^points: .*index \(1, 2, 0\)$"):
            G.world_to_local(pb, c, y)
        with pytest.raises(NonFiniteError, match=r"^local: .*index \(1, 2, 0\)$"):
            G.local_to_world(pb, c, y)
        cb = c.copy()
        cb[0, 1] = bad
        for fn in (G.world_to_local, G.local_to_world):
            with pytest.raises(NonFiniteError, match=r"^center: .*index \(0, 1\)$"):
                fn(p, cb, y)
            with pytest.raises(NonFiniteError, match=r"^yaw: .*index \(0,\)$"):
                fn(p, c, np.array([bad, 0.0]))
            # a scalar yaw: its value, as for rz (NonFiniteError is a ValueError too)
            with pytest.raises(NonFiniteError, match=rf"^yaw: holds a non-finite value \({re.escape(str(bad))}\)$"):
                fn(p, c, bad)


def test_frame_functions_overflowing_finite_input_is_not_an_error():
    p = np.array([[1.5e308, 0.0, 0.0]])
    with np.errstate(over="ignore"):
        out = G.world_to_local(p, -p[0], 0.0)  # finite arguments: the overflow is the answer
    assert out[0, 0] == np.inf


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False), min_size=0, max_size=6))
def test_rz_bit_for_bit_with_the_old_formula(yaws):
    y = np.array(yaws)
    for arg in (y, y.reshape(-1, 1)):
        got = G.rz(arg)
        ref = _rz_old(arg)
        assert got.shape == ref.shape and got.dtype == ref.dtype and got.tobytes() == ref.tobytes()
    for v in yaws[:2] + [-0.0, 0.0, math.pi]:
        assert G.rz(v).tobytes() == _rz_old(v).tobytes()


def test_world_to_local_and_back_bit_for_bit_with_the_old_formula():
    rng = np.random.default_rng(2)
    for shape_p, shape_c, shape_y in (((21, 3), (3,), ()), ((8, 21, 3), (8, 3), (8,))):
        p, c, y = rng.normal(size=shape_p) * 500, rng.normal(size=shape_c) * 500, rng.uniform(-3, 3, shape_y)
        r = _rz_old(y)
        w2l = np.einsum("...jc,...cd->...jd", p - c[..., None, :], r)
        l2w = np.einsum("...jd,...cd->...jc", p, r) + c[..., None, :]
        assert G.world_to_local(p, c, y).tobytes() == w2l.tobytes()
        assert G.local_to_world(p, c, y).tobytes() == l2w.tobytes()


def test_stable_norm_keeps_nan_and_infinity_as_numpy_does():
    """A row with a NaN is NaN and one with an infinity is inf (the scaled path gave 0 and NaN),
    also beside rows that take the scaled path; normal rows are np.linalg.norm bit for bit."""
    from deepfuse._validate import stable_norm

    x = np.array([[np.nan, 1, 2], [np.inf, 1, 2], [-np.inf, np.nan, 0], [3, 4, 0], [1e200, 1e200, 0],
                  [0, 0, 0], [1e-200, 0, 0]])  # fmt: skip
    got = stable_norm(x)
    assert np.isnan(got[0]) and got[1] == np.inf and np.isnan(got[2])
    assert got[3] == 5.0 and got[4] == math.hypot(1e200, 1e200) and got[5] == 0.0 and got[6] == 1e-200
    assert np.isnan(stable_norm(np.array([[np.nan, 0, 0], [1, 0, 0]]))[0])  # the fast path too


def test_joint_distances_keep_missing_joints_as_nan():
    """mpjpe's distance bit for bit on finite joints, NaN (not a raise, not inf or 0) for a joint
    with a non-finite coordinate on either side, finite for huge coordinates."""
    rng = np.random.default_rng(3)
    p, g = rng.normal(0, 500, (4, 21, 3)), rng.normal(0, 500, (4, 21, 3))
    np.testing.assert_array_equal(M.joint_distances(p, g), M.mpjpe(p, g))
    p[1, 2, 0], g[2, 5, 1], p[3, 7] = np.nan, np.inf, [np.inf, -np.inf, 0]
    got = M.joint_distances(p, g)
    bad = np.zeros((4, 21), bool)
    bad[1, 2] = bad[2, 5] = bad[3, 7] = True
    assert np.isnan(got[bad]).all() and np.isfinite(got[~bad]).all()
    np.testing.assert_array_equal(got[~bad], np.linalg.norm(p - g, axis=-1)[~bad])
    assert M.joint_distances([[[1e200, 0, 0]]], [[[-1e200, 0, 0]]])[0, 0] == 2e200
    with pytest.raises(ShapeError, match="pred, gt"):
        M.joint_distances(np.zeros((2, 3)), np.zeros((3, 3)))


@pytest.mark.parametrize("name", ["camera_subset", "grid_centre"])
def test_evaluator_default_names_must_be_strings(name):
    """An int camera subset gave a raw TypeError later, when the rows were sorted; refused at
    construction, naming the argument. Strings and None stay accepted."""
    with pytest.raises(ArgumentError, match=rf"^{name}: expected a name \(str\) or None, got 8$"):
        M.Evaluator(**{name: 8})
    assert getattr(M.Evaluator(**{name: "all8"}), f"default_{name}") == "all8"
    assert getattr(M.Evaluator(), f"default_{name}") is None


# --- fuzz audit: readers, dataset names, joint counts, flags and results arguments ------------


def _small_results():
    gt = np.arange(2 * 21 * 3, dtype=float).reshape(2, 21, 3)
    return M.evaluate_predictions(
        {"a": gt + 1.0}, gt, [dict(subject="S1", sequence="walking2", frame=i) for i in (0, 1)]
    )


@pytest.mark.parametrize("reader", [M.read_json, M.read_csv])
@pytest.mark.parametrize("bad", [True, False, 0, 1, 3.5, None])
def test_results_readers_take_no_file_descriptor(reader, bad, capsys):
    """``read_json(True)`` read fd 1 and closed it (stdout dead), ``read_json(False)`` blocked on stdin."""
    with pytest.raises(
        errors.DTypeError, match=rf"^path: expected a file path \(str or os.PathLike\), got {type(bad).__name__}$"
    ):
        reader(bad)
    print("stdout alive")
    assert capsys.readouterr().out == "stdout alive\n"


@pytest.mark.parametrize(("reader", "what"), [(M.read_json, "results file"), (M.read_csv, "results CSV")])
def test_results_readers_missing_file_or_folder(tmp_path, reader, what):
    """A missing file or a folder raised the builtin FileNotFoundError / IsADirectoryError."""
    with pytest.raises(errors.MissingInputError) as exc:
        reader(tmp_path / "nope.json")
    assert str(exc.value) == f"path: {tmp_path / 'nope.json'}: no such {what}"
    assert isinstance(exc.value, FileNotFoundError)
    with pytest.raises(errors.MissingInputError, match=rf"^path: .*: a folder, not a {what}$"):
        reader(tmp_path)
    with pytest.raises(ArgumentError, match=rf"^path: expected a {what} path, got an empty string$"):
        reader("")


@pytest.mark.parametrize("dataset", ["totalcaptur", "xyz", "", "h35m"])
def test_unknown_dataset_names_are_refused(dataset):
    """``default_joint_sets(21, dataset="totalcaptur")`` returned the set 'all'."""
    with pytest.raises(ArgumentError, match=r"^dataset: unknown dataset .*; expected totalcapture \(or tc\), h36m"):
        M.default_joint_sets(21, dataset=dataset)
    with pytest.raises(ArgumentError, match=r"^dataset: unknown dataset"):
        M.Evaluator(dataset=dataset)


@pytest.mark.parametrize("dataset", [math.nan, 1, True])
def test_dataset_of_the_wrong_type_is_refused(dataset):
    with pytest.raises(errors.DTypeError, match=r"^dataset: expected a dataset name, totalcapture"):
        M.default_joint_sets(21, dataset=dataset)


@pytest.mark.parametrize(("dataset", "names"), [("Total Capture", ["tc21", "tc16"]), ("TC", ["tc21", "tc16"]),
                                                ("Human3.6M", ["h36m17", "h36m14"]), ("h36", ["h36m17", "h36m14"])])  # fmt: skip
def test_known_dataset_spellings_still_work(dataset, names):
    nj = 21 if names[0] == "tc21" else 17
    assert [s.name for s in M.default_joint_sets(nj, dataset=dataset)] == names


@pytest.mark.parametrize(
    ("bad", "cls"),
    [(None, errors.DTypeError), (True, errors.DTypeError), ("21", errors.DTypeError), (math.nan, ArgumentError),
     (math.inf, ArgumentError), (21.5, ArgumentError), (0, ArgumentError)],
)  # fmt: skip
def test_default_joint_sets_num_joints(bad, cls):
    """None/nan/inf raised bare TypeError/ValueError/OverflowError, 21.5 was truncated to tc21, True gave 'all'."""
    with pytest.raises(cls, match=r"^num_joints: expected an integer >= 1, got "):
        M.default_joint_sets(bad)
    assert [s.name for s in M.default_joint_sets(21.0)] == ["tc21", "tc16"]


def test_evaluator_arguments_of_the_wrong_type():
    """``joint_sets=object()``, ``seen_subjects=True`` and ``meta=True`` raised a bare TypeError."""
    with pytest.raises(errors.DTypeError, match=r"^joint_sets: expected None, a JointSet, .* got object$"):
        M.Evaluator(object())
    with pytest.raises(
        errors.DTypeError, match=r"^seen_subjects: expected None or an iterable of subjects .* got True$"
    ):
        M.Evaluator(seen_subjects=True)
    gt = np.zeros((2, 21, 3))
    with pytest.raises(errors.DTypeError, match=r"^meta: expected a mapping field -> values .* got True$"):
        M.evaluate_predictions({"a": gt}, gt, meta=True)
    assert M.Evaluator(seen_subjects=["S4", 5]).seen_subjects == {"S4", "S5"}


@pytest.mark.parametrize("func", [M.format_table, M.result_rows, lambda r: M.write_csv(r, "unused.csv")])
def test_results_functions_refuse_no_results(func, tmp_path, monkeypatch):
    """``format_table(None)`` / ``result_rows(None)`` / ``write_csv(None, p)`` raised AttributeError."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(
        errors.DTypeError, match=r"^(format_table|result_rows|write_csv): expected Results, got NoneType$"
    ):
        func(None)
    assert list(tmp_path.iterdir()) == []


def test_format_table_precision_and_flags():
    """``precision=2**70`` raised a bare ValueError; ``groups="no"`` meant groups=True."""
    res = _small_results()
    with pytest.raises(ArgumentError, match=r"^precision: expected an integer in 0..20, got 1180591620717411303424$"):
        M.format_table(res, precision=2**70)
    for name in ("groups", "per_joint"):
        with pytest.raises(errors.DTypeError, match=rf"^{name}: expected True or False, got 'no'$"):
            M.format_table(res, **{name: "no"})
    assert M.format_table(res, groups=np.False_) == M.format_table(res, groups=False)
    assert "| 1.73205 |" in M.format_table(res, precision=5)  # |(1, 1, 1)| mm


@pytest.mark.parametrize("bad", ["False", 0, 1, None, math.nan])
def test_alignment_flags_must_be_bools(bad):
    """``procrustes_align(scale="False")`` fitted the scale (a non-empty string is truthy)."""
    rng = np.random.default_rng(3)
    gt = rng.normal(0, 100, (2, 5, 3))
    pred = 2.0 * gt
    with pytest.raises(errors.DTypeError, match=rf"^scale: expected True or False, got {re.escape(repr(bad))}$"):
        M.procrustes_align(pred, gt, scale=bad)
    with pytest.raises(errors.DTypeError, match=r"^return_transform: expected True or False"):
        M.procrustes_align(pred, gt, return_transform=bad)
    with pytest.raises(errors.DTypeError, match=r"^scale: expected True or False"):
        M.pa_mpjpe(pred, gt, scale=bad)
    with pytest.raises(errors.DTypeError, match=r"^pa_scale: expected True or False"):
        M.Evaluator(pa_scale=bad)
    # numpy bools are bools: without scale the doubled pose keeps an error, with it none
    assert M.pa_mpjpe(pred, gt, scale=np.True_).max() < 1e-9
    assert M.pa_mpjpe(pred, gt, scale=np.False_).max() > 1.0


@pytest.mark.parametrize("bad", [None, 2, 1.5, b"walking2", ["walking2"]])
def test_action_of_refuses_what_is_no_sequence_name(bad):
    """``action_of(None)`` was ``"None"``, an action of its own in the per-action table."""
    with pytest.raises(errors.ArgumentError, match=r"^sequence: expected a name \(str\), got "):
        M.action_of(bad)


def test_action_of_keeps_the_spelling_and_drops_take_and_spaces():
    names = ["walking2", "Walking 1", "SittingDown-2", " acting3 ", "Directions", "rom_1", "take.12"]
    assert [M.action_of(n) for n in names] == [
        "walking",
        "Walking",
        "SittingDown",
        "acting",
        "Directions",
        "rom",
        "take",
    ]
    assert M.action_of(np.str_("freestyle3")) == "freestyle"
