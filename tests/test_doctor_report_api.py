"""The doctor's report objects as a Python API: severities are checked with deepfuse errors."""

import pytest

from deepfuse.data.doctor import DoctorReport, SequenceReport
from deepfuse.errors import ArgumentError, DeepfuseError


def _report() -> tuple[DoctorReport, SequenceReport]:
    seq = SequenceReport(1, "walking1")
    seq.add("info", "note", "an info")
    seq.add("warning", "short", "a warning")
    seq.add("error", "broken", "an error")
    return DoctorReport("root", sequences=[seq]), seq


def test_codes_by_severity_by_hand():
    rep, seq = _report()
    assert seq.codes() == {"short", "broken"}
    assert seq.codes("info") == {"note", "short", "broken"}
    assert seq.codes("error") == {"broken"}
    assert rep.codes("warning") == {"short", "broken"}
    assert [rep.count(s) for s in ("info", "warning", "error")] == [1, 1, 1]


@pytest.mark.parametrize("bad", ["fatal", "Warning", None, 2])
def test_bad_min_severity_is_an_argument_error(bad):
    rep, seq = _report()
    for call in (seq.codes, rep.codes):
        with pytest.raises(ArgumentError, match=r"min_severity: expected one of 'info', 'warning', 'error'"):
            call(bad)


@pytest.mark.parametrize("bad", ["fatal", "", None])
def test_bad_severity_is_refused_and_nothing_is_added(bad):
    _, seq = _report()
    before = list(seq.issues)
    with pytest.raises(ArgumentError, match=r"severity: expected one of") as info:
        seq.add(bad, "code", "message")
    assert isinstance(info.value, DeepfuseError) and isinstance(info.value, ValueError)
    assert seq.issues == before
