"""Bad method selections of :func:`deepfuse.plots.plot_per_joint_errors` are ArgumentErrors naming
the unknown method and the available ones (never a raw IndexError or KeyError), and no PNG is written."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import metrics as M
from deepfuse import plots as P
from deepfuse.errors import ArgumentError, DTypeError, FormatError, NonFiniteError, ShapeError
from deepfuse.skeleton import TC_JOINTS


def test_no_method_is_an_argument_error(tmp_path):
    with pytest.raises(ArgumentError, match="no method"):
        P.plot_per_joint_errors({}, tmp_path / "a.png")
    with pytest.raises(ArgumentError, match=r"at least one method.*\['a'\]"):
        P.plot_per_joint_errors({"a": [1.0, 2.0]}, tmp_path / "a.png", methods=[])
    assert list(tmp_path.iterdir()) == []


def test_an_unknown_method_is_named_with_the_available_ones(tmp_path):
    errs = {"a": [1.0, 2.0], "c": [3.0, 4.0]}
    with pytest.raises(ArgumentError, match=r"\['b'\] not in the errors; available: \['a', 'c'\]"):
        P.plot_per_joint_errors(errs, tmp_path / "a.png", methods=["b"])
    with pytest.raises(ArgumentError, match=r"\['b'\]"):
        P.plot_per_joint_errors(errs, tmp_path / "a.png", methods=["a", "b"])
    assert list(tmp_path.iterdir()) == []
    assert P.plot_per_joint_errors(errs, tmp_path / "ok.png", methods=["c"], dpi=20).is_file()


def test_results_with_an_unknown_method_or_joint_set(tmp_path):
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(5, len(TC_JOINTS), 3)) * 100
    res = M.evaluate_predictions({"fusion": gt + rng.normal(size=gt.shape) * 10}, gt)
    with pytest.raises(ArgumentError, match=r"\['vision'\] not in the errors; available: \['fusion'\]"):
        P.plot_per_joint_errors(res, tmp_path / "a.png", methods=["vision"])
    with pytest.raises(ArgumentError, match="at least one method"):
        P.plot_per_joint_errors(res, tmp_path / "a.png", methods=[])
    with pytest.raises(ArgumentError, match="joint_set: 'h36m17'"):
        P.plot_per_joint_errors(res, tmp_path / "a.png", joint_set="h36m17")
    assert list(tmp_path.iterdir()) == []


# ------------------------------------------------------------------------------------------------
# Bad input found by fuzzing: DeepfuseErrors naming the argument, never a raw matplotlib, PIL,
# numpy or Python error, and no PNG (nor temporary file) written
# ------------------------------------------------------------------------------------------------


def _pose(n=2, j=3):
    return np.arange(n * j * 3, dtype=float).reshape(n, j, 3)


def test_a_folder_as_the_png_is_refused_naming_it(tmp_path):
    folder = tmp_path / "a.png"
    folder.mkdir()
    with pytest.raises(ArgumentError, match=r"path: .*a\.png is a folder, not a file") as exc:
        P.plot_sequence_errors([1.0, 2.0], folder, dpi=20)
    assert ".tmp-" not in str(exc.value)
    with pytest.raises(ArgumentError, match="is a folder"):
        P.plot_per_joint_errors({"a": [1.0]}, folder, dpi=20)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.png"] and list(folder.iterdir()) == []


def test_the_atomic_writer_names_a_folder_not_its_temporary_file(tmp_path):
    from deepfuse._atomic import atomic_write_bytes

    with pytest.raises(IsADirectoryError) as exc:
        atomic_write_bytes(tmp_path, b"x")
    assert exc.value.filename == str(tmp_path) and ".tmp-" not in str(exc.value)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("parents", [[-1, 0, 7], [-1, 0, -2], ["a", 0, 1]])
def test_parents_out_of_range_are_argument_errors(tmp_path, parents):
    with pytest.raises(ArgumentError, match="parents: "):
        P.plot_skeletons(_pose(), None, tmp_path / "s.png", parents=parents, dpi=20)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_non_finite_poses_of_a_drawn_frame_are_non_finite_errors(tmp_path, bad):
    g = _pose()
    g[1, 2, 0] = bad
    with pytest.raises(NonFiniteError, match=r"gt: frame 1 holds a non-finite coordinate"):
        P.plot_skeletons(g, None, tmp_path / "s.png", parents=[-1, 0, 1], dpi=20)
    with pytest.raises(NonFiniteError, match=r"predictions\['p'\]: frame 1"):
        P.plot_skeletons(_pose(), {"p": g}, tmp_path / "s.png", parents=[-1, 0, 1], dpi=20)
    assert list(tmp_path.iterdir()) == []
    # a frame that is not drawn may hold anything, as before
    assert P.plot_skeletons(g, {"p": g}, tmp_path / "s.png", parents=[-1, 0, 1], frames=[0], dpi=20).is_file()


@pytest.mark.parametrize(
    "call",
    [
        lambda p: P.plot_skeletons(_pose(), None, p, parents=[-1, 0, 1], dpi=0),
        lambda p: P.plot_skeletons(_pose(), None, p, parents=[-1, 0, 1], panel_size=0, dpi=20),
        lambda p: P.plot_skeletons(_pose(), None, p, parents=[-1, 0, 1], panel_size="x", dpi=20),
        lambda p: P.plot_sequence_errors([1.0, 2.0], p, dpi=float("nan")),
        lambda p: P.plot_sequence_errors([1.0, 2.0], p, figsize=(-1, 2), dpi=20),
        lambda p: P.plot_sequence_errors([1.0, 2.0], p, figsize=(11, 4), dpi=1e5),
        lambda p: P.plot_per_joint_errors({"a": [1.0]}, p, dpi=-3),
        lambda p: P.plot_mcv_slices([np.zeros((4, 4))], np.zeros((1, 2, 2, 2)), p, panel_size=0, dpi=20),
        lambda p: P.plot_training_curves([{"loss": 1.0}], p, panel_size=0, dpi=20),
        lambda p: P.plot_training_curves([{"loss": 1.0}], p, panel_size=(0, 3), dpi=20),
        lambda p: P.plot_training_curves([{"loss": 1.0}], p, dpi="x"),
    ],
)
def test_bad_sizes_and_resolutions_are_argument_errors(tmp_path, call):
    with pytest.raises(ArgumentError, match=r"dpi|figsize|panel_size"):
        call(tmp_path / "x.png")
    assert list(tmp_path.iterdir()) == []


def test_empty_mattes_or_volumes_are_shape_errors(tmp_path):
    with pytest.raises(ShapeError, match=r"mattes\[0\]: .*empty"):
        P.plot_mcv_slices([np.zeros((0, 0))], np.zeros((1, 2, 2, 2)), tmp_path / "m.png", dpi=20)
    with pytest.raises(ShapeError, match="mcv: .*at least one camera"):
        P.plot_mcv_slices([], np.zeros((0, 2, 2, 2)), tmp_path / "m.png", dpi=20)
    with pytest.raises(ShapeError, match="mcv: .*resolution"):
        P.plot_mcv_slices([np.zeros((4, 4))], np.zeros((1, 0, 0, 0)), tmp_path / "m.png", dpi=20)
    assert list(tmp_path.iterdir()) == []


def test_training_records_of_the_wrong_kind(tmp_path):
    with pytest.raises(DTypeError, match=r"records\[0\]: expected a mapping, got int"):
        P.plot_training_curves([1, 2], tmp_path / "t.png", dpi=20)
    bad = tmp_path / "log.jsonl"
    bad.write_bytes(b'{"loss": 1.0}\n\xff\xfe\n')
    with pytest.raises(FormatError, match=r"log\.jsonl: not UTF-8 text"):
        P.plot_training_curves(bad, tmp_path / "t.png", dpi=20)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.jsonl"]
    # an integer too large for a float is skipped like any non-finite value
    p = P.plot_training_curves([{"step": 1, "loss": 10**400}, {"step": 2, "loss": 2.0}, {"step": 10**400, "loss": 1.0}],
                               tmp_path / "t.png", dpi=20)  # fmt: skip
    assert p.is_file()


def test_nothing_to_draw_is_an_argument_error(tmp_path):
    with pytest.raises(ArgumentError, match="errors: needs at least one series"):
        P.plot_sequence_errors({}, tmp_path / "a.png", dpi=20)
    with pytest.raises(ArgumentError, match="frames: needs at least one frame"):
        P.plot_skeletons(_pose(), None, tmp_path / "a.png", parents=[-1, 0, 1], frames=[], dpi=20)
    with pytest.raises(ArgumentError, match="mode: "):
        P.plot_mcv_slices([np.zeros((4, 4))], np.zeros((1, 2, 2, 2)), tmp_path / "a.png", mode="min", dpi=20)
    with pytest.raises(ArgumentError, match="records: no training records"):
        P.plot_training_curves([], tmp_path / "a.png", dpi=20)
    with pytest.raises(ArgumentError, match="records: no numeric quantities"):
        P.plot_training_curves([{"step": 1, "name": "x"}], tmp_path / "a.png", dpi=20)
    assert list(tmp_path.iterdir()) == []


def test_load_jsonl_takes_paths_only(tmp_path, capsys):
    """``load_jsonl(True)`` read fd 1 and closed it; a missing file or a folder raised the builtin errors."""
    from deepfuse.errors import MissingInputError

    for bad in (True, False, 0, None):
        with pytest.raises(DTypeError, match=r"^path: expected a file path \(str or os.PathLike\), got "):
            P.load_jsonl(bad)
    print("stdout alive")
    assert capsys.readouterr().out == "stdout alive\n"
    with pytest.raises(MissingInputError, match=r"^path: .*nope.jsonl: no such JSON-lines log$"):
        P.load_jsonl(tmp_path / "nope.jsonl")
    with pytest.raises(MissingInputError, match=r"^path: .*: a folder, not a JSON-lines log$"):
        P.load_jsonl(tmp_path)
    (tmp_path / "log.jsonl").write_text('{"epoch": 1}\n\n[2]\n{"epoch": 2}\n')
    assert P.load_jsonl(tmp_path / "log.jsonl") == [{"epoch": 1}, {"epoch": 2}]
