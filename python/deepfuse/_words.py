"""Counts in messages and console lines: ``count(1, "sequence")`` is ``"1 sequence"``,
``count(2, "sequence")`` ``"2 sequences"``; :func:`stderr_line`. No dependencies."""

from __future__ import annotations

__all__ = ["count", "stderr_line"]

import sys


def count(n: int, noun: str, plural: str | None = None) -> str:
    """``"1 camera"``, ``"2 cameras"``: ``n`` and its noun, singular for exactly one (``plural``:
    the plural when it is not ``noun + "s"``)."""
    return f"{n} {noun}" if n == 1 else f"{n} {plural or noun + 's'}"


def stderr_line(line: str) -> None:
    """``line`` and its newline to stderr in one write, then flushed. ``print`` writes them apart
    on an unbuffered stderr, as torchrun's workers have (``python -u``), and the processes of a
    DDP run share that stream: another process's line could land between the two and glue to
    this one (``warning: ...[rank 1] warning: ...``)."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()
