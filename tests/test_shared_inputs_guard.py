"""The guard of the session-wide inputs in conftest.py fails when a test changes them."""

from __future__ import annotations

import os

import pytest

from conftest import _unchanged


def _tree(tmp_path):
    (tmp_path / "a" / "b").mkdir(parents=True)
    (tmp_path / "a" / "b" / "f.bin").write_bytes(b"1234")
    return tmp_path / "a"


def test_nothing_changed_passes(tmp_path):
    root = _tree(tmp_path)
    with _unchanged(root):
        (root / "b" / "f.bin").read_bytes()
        (tmp_path / "beside.txt").write_text("outside the guarded folder")


@pytest.mark.parametrize(
    "change",
    [
        lambda r: (r / "b" / "f.bin").write_bytes(b"12345"),  # size
        lambda r: os.utime(r / "b" / "f.bin", ns=(0, 10**9)),  # same size, other mtime
        lambda r: (r / "b" / "new.txt").write_text(""),  # a file added
        lambda r: (r / "b" / "d").mkdir(),  # an empty folder added
        lambda r: (r / "b" / "f.bin").unlink(),  # a file removed
    ],
    ids=["size", "mtime", "added", "folder", "removed"],
)
def test_a_change_fails_naming_the_path(tmp_path, change):
    root = _tree(tmp_path)
    with pytest.raises(AssertionError, match="a test changed the shared inputs") as info:
        with _unchanged(root):
            change(root)
    assert str(root / "b") in str(info.value)


def test_a_single_file_is_guarded(tmp_path):
    path = _tree(tmp_path) / "b" / "f.bin"
    with pytest.raises(AssertionError, match="f.bin"):
        with _unchanged(path):
            path.write_bytes(b"")
