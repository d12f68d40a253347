"""Checks of what a command printed, shared by the command-line tests."""

from __future__ import annotations


def one_error_line(capsys, *needles: str) -> str:
    """What the test printed to stderr since the last read: one line, no traceback, holding
    every one of ``needles``; returned for further checks."""
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    for n in needles:
        assert n in err, (n, err)
    return err
