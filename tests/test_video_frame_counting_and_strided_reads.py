"""Video mattes: frames are counted in containers that record no frame count (Matroska: the
packets are counted, docs of ``count_video_frames``), ``exact=True`` counts the packets even where
the container claims another count, and reads follow ``VideoMattes.read``'s
documented seeking rule: a forward gap of at most ``SEEK_THRESHOLD`` frames is decoded through
on the open decoder (no new seek), a longer one seeks. The frames read are checked against the
frame numbers drawn into them (a white bar at columns ``[2i, 2i + 8)``).
"""

from __future__ import annotations

import struct

import pytest

av = pytest.importorskip("av")

from deepfuse.data.mattes import VideoMattes, count_video_frames  # noqa: E402
from test_totalcapture import bar_frames, bar_index, make_video  # noqa: E402

N = 40  # more than SEEK_THRESHOLD + 1 frames


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    d = tmp_path_factory.mktemp("videos")
    frames = bar_frames(N, h=16, w=2 * N + 8)
    paths = {}
    for ext in ("mp4", "mkv"):
        paths[ext] = d / f"v.{ext}"
        make_video(paths[ext], frames, gop=4)
    return paths


def test_a_matroska_video_without_a_frame_count_is_counted_by_its_packets(videos):
    with av.open(str(videos["mkv"])) as c:
        assert not c.streams.video[0].frames  # the container records no count: packets are counted
    assert count_video_frames(videos["mkv"]) == N
    assert count_video_frames(videos["mkv"], exact=True) == N
    src = VideoMattes(videos["mkv"])
    assert len(src) == N and bar_index(src[-1]) == N - 1


def test_exact_counting_agrees_with_the_container_count(videos):
    with av.open(str(videos["mp4"])) as c:
        assert c.streams.video[0].frames == N  # mp4 records the count
    assert count_video_frames(videos["mp4"], exact=True) == N
    assert len(VideoMattes(videos["mp4"], exact_count=True)) == N


def test_exact_counting_counts_the_packets_of_a_file_whose_header_lies(tmp_path):
    """An AVI whose headers claim 25 frames (``avih`` total frames, video ``strh`` length) but that
    holds N: ``exact=True`` counts the N packets, ``exact=False`` trusts the header."""
    make_video(tmp_path / "v.avi", bar_frames(N, h=16, w=2 * N + 8), gop=4)
    data = bytearray((tmp_path / "v.avi").read_bytes())
    strh, avih = data.find(b"strh"), data.find(b"avih")
    assert data[strh + 8 : strh + 12] == b"vids"  # the video stream's header
    struct.pack_into("<I", data, strh + 8 + 32, 25)  # AVISTREAMHEADER.dwLength
    struct.pack_into("<I", data, avih + 8 + 16, 25)  # AVIMAINHEADER.dwTotalFrames
    lying = tmp_path / "lying.avi"
    lying.write_bytes(bytes(data))
    assert count_video_frames(lying) == 25
    assert count_video_frames(lying, exact=True) == N
    assert len(VideoMattes(lying, exact_count=True)) == N


def _count_seeks(monkeypatch):
    calls = []
    real = VideoMattes._seek_to

    def spy(self, index, at):
        calls.append(index)
        return real(self, index, at)

    monkeypatch.setattr(VideoMattes, "_seek_to", spy)
    return calls


def test_short_forward_gaps_are_decoded_through_without_seeking(videos, monkeypatch):
    calls = _count_seeks(monkeypatch)
    src = VideoMattes(videos["mp4"])
    # after reading frame 5 the decoder is at 6: frame 6 + SEEK_THRESHOLD is the farthest decoded through
    wanted = [0, 2, 5, 5 + 1 + src.SEEK_THRESHOLD]
    assert [bar_index(src.read(i)) for i in wanted] == wanted
    assert calls == [0]  # one decoder opened, at the first read


def test_a_forward_gap_longer_than_the_threshold_or_a_step_back_seeks(videos, monkeypatch):
    calls = _count_seeks(monkeypatch)
    src = VideoMattes(videos["mp4"])
    far = 1 + src.SEEK_THRESHOLD + 1  # after reading frame 0 the decoder is at 1: a gap of THRESHOLD + 1
    assert [bar_index(src.read(i)) for i in (0, far, 3)] == [0, far, 3]
    assert calls == [0, far, 3]
