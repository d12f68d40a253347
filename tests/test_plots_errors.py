"""Bad method selections of :func:`deepfuse.plots.plot_per_joint_errors` are ArgumentErrors naming
the unknown method and the available ones (never a raw IndexError or KeyError), and no PNG is written."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import metrics as M
from deepfuse import plots as P
from deepfuse.errors import ArgumentError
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
