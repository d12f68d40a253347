"""The readers and writers of :mod:`deepfuse.outputs` on bad files: missing, junk, truncated, a folder.

A missing file is the builtin FileNotFoundError (naming the path) in all three readers; a file
that is not what the reader expects is a FormatError naming it, never a raw zipfile/struct error
or a silently shortened result; a folder where a file is to be written is refused up front.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from deepfuse import outputs
from deepfuse.errors import ArgumentError, FormatError
from deepfuse.skeleton import TC_JOINTS


def _track(n=6):
    rng = np.random.default_rng(0)
    nj = len(TC_JOINTS)
    return outputs.PoseTrack(
        joints=rng.uniform(-3000, 3000, (n, nj, 3)),
        names=TC_JOINTS,
        frames=np.arange(n),
        centers=np.zeros((n, 3)),
        confidence=rng.uniform(0, 1, (n, nj)),
    )


@pytest.mark.parametrize("reader", [outputs.read_npz, outputs.read_csv, outputs.read_c3d])
def test_a_missing_file_is_file_not_found_naming_the_path_in_every_reader(tmp_path, reader):
    path = tmp_path / "nowhere" / "missing.out"
    with pytest.raises(FileNotFoundError, match="missing.out") as exc:
        reader(path)
    assert not isinstance(exc.value, FormatError)


def test_a_truncated_npz_is_a_format_error_naming_the_file(tmp_path):
    data = outputs.write_npz(tmp_path / "full.npz", _track()).read_bytes()
    for name, cut in (("half.npz", data[: len(data) // 2]), ("empty.npz", b""), ("tail.npz", data[:-30])):
        (tmp_path / name).write_bytes(cut)
        with pytest.raises(FormatError, match=name):
            outputs.read_npz(tmp_path / name)


def test_junk_c3d_is_a_format_error_naming_the_file(tmp_path):
    for name, junk in (("short.c3d", b"junk" * 10), ("empty.c3d", b""), ("noise.c3d", bytes(range(256)) * 4)):
        (tmp_path / name).write_bytes(junk)
        with pytest.raises(FormatError, match=name):
            outputs.read_c3d(tmp_path / name)


@pytest.mark.parametrize("cut", [200, 1000, 2500])
def test_a_truncated_c3d_is_a_format_error_not_fewer_frames(tmp_path, cut):
    data = outputs.write_c3d(tmp_path / "full.c3d", _track(6), frame_rate=25).read_bytes()
    (tmp_path / "cut.c3d").write_bytes(data[:-cut])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the c3d package's EOF warning must not leak either
        with pytest.raises(FormatError, match="cut.c3d") as exc:
            outputs.read_c3d(tmp_path / "cut.c3d")
    if cut == 200:  # the header is intact: the message compares the frames with the header's count
        assert "6" in str(exc.value) and "header" in str(exc.value)
    # the untruncated file still reads (the padding at its end is not data)
    assert outputs.read_c3d(tmp_path / "full.c3d")[1].shape == (6, len(TC_JOINTS), 3)


@pytest.mark.parametrize("fmt", ["npz", "csv", "c3d"])
def test_writing_to_a_folder_is_refused_up_front(tmp_path, fmt):
    folder = tmp_path / f"a.{fmt}"
    folder.mkdir()
    write = {"npz": outputs.write_npz, "csv": outputs.write_csv}.get(fmt)
    with pytest.raises(ArgumentError, match=r"a\.\w+ is a folder, not a file") as exc:
        if write is None:
            outputs.write_c3d(folder, _track(), frame_rate=25)
        else:
            write(folder, _track())
    assert ".tmp-" not in str(exc.value)
    with pytest.raises(ArgumentError, match="is a folder, not a file"):
        outputs.write_outputs(tmp_path, "a", _track(), frame_rate=25, formats=("npz", "csv", "c3d"))
    assert sorted(p.name for p in tmp_path.iterdir()) == [folder.name]  # nothing written, no temporaries
    assert list(folder.iterdir()) == []


def test_writing_below_a_file_is_refused_up_front(tmp_path):
    (tmp_path / "f").write_text("x")
    with pytest.raises(ArgumentError, match="f is a file, not a folder"):
        outputs.write_npz(tmp_path / "f" / "a.npz", _track())
    with pytest.raises(ArgumentError, match="f is a file, not a folder"):
        outputs.write_outputs(tmp_path / "f", "a", _track(), frame_rate=25)
