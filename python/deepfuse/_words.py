"""Counts in messages and console lines: ``count(1, "sequence")`` is ``"1 sequence"``,
``count(2, "sequence")`` ``"2 sequences"``. No dependencies."""

from __future__ import annotations

__all__ = ["count"]


def count(n: int, noun: str, plural: str | None = None) -> str:
    """``"1 camera"``, ``"2 cameras"``: ``n`` and its noun, singular for exactly one (``plural``:
    the plural when it is not ``noun + "s"``)."""
    return f"{n} {noun}" if n == 1 else f"{n} {plural or noun + 's'}"
