"""Console lines reach stderr whole: each error line of the command line and each log line of
training is one write holding the line and its newline, so that the processes of a torchrun,
which share one unbuffered stderr (``python -u``), cannot interleave inside a line."""

from __future__ import annotations

import io
import sys

from deepfuse.cli import main as cli_main


class Unbuffered(io.StringIO):
    """A stderr that keeps every ``write`` call apart, as an unbuffered stream passes them on."""

    def __init__(self) -> None:
        super().__init__()
        self.writes: list[str] = []

    def write(self, s: str) -> int:
        self.writes.append(s)
        return super().write(s)


def _stderr(monkeypatch) -> Unbuffered:
    """An :class:`Unbuffered` as sys.stderr for the rest of the test (set in the test's body:
    pytest's own capture takes sys.stderr back between a fixture's set-up and the test)."""
    s = Unbuffered()
    monkeypatch.setattr(sys, "stderr", s)
    return s


def test_a_command_error_is_one_write(monkeypatch, tmp_path):
    stderr = _stderr(monkeypatch)
    assert cli_main(["doctor", str(tmp_path / "nope")]) == 1
    lines = [w for w in stderr.writes if "deepfuse doctor: error:" in w]
    assert len(lines) == 1 and lines[0].endswith("\n") and lines[0].count("\n") == 1, stderr.writes
    assert str(tmp_path / "nope") in lines[0]


def test_a_training_log_line_is_one_write(monkeypatch):
    from deepfuse import train as T

    stderr = _stderr(monkeypatch)

    T._default_log(0)("epoch 1: loss 0.5")
    T._default_log(1)("warning: a warning")  # another rank prints only its warnings
    T._default_log(1)("epoch 1: loss 0.5")
    assert stderr.writes == ["epoch 1: loss 0.5\n", "[rank 1] warning: a warning\n"]
