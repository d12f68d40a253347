"""deepfuse live: the --fps range and a whole number of warm-up frames."""

from __future__ import annotations

import pytest

from deepfuse.errors import ArgumentError
from deepfuse.live import MAX_FPS, MIN_FPS, _check_fps


def test_the_fps_range_includes_both_ends():
    """--fps accepts exactly MIN_FPS (0.001 Hz) and MAX_FPS (1e9 Hz), the documented closed
    range, and refuses the values just outside."""
    assert MIN_FPS == 1e-3 and MAX_FPS == 1e9
    assert _check_fps(1e-3) == 1e-3
    assert _check_fps("1e9") == 1e9
    for bad in (0.999e-3, 1.001e9, 0, True):
        with pytest.raises(ArgumentError, match="fps"):
            _check_fps(bad)


def test_a_fractional_warmup_is_refused_not_truncated():
    """--warmup counts whole frames: 1.5 is an ArgumentError naming warmup (int() would have
    turned it into 1 in silence); an integral float such as 2.0 is taken as 2."""
    from deepfuse.live import _frames_to_replay

    with pytest.raises(ArgumentError, match=r"^warmup: expected a number of frames >= 0, got 1\.5"):
        _frames_to_replay(10, None, 1.5)
    assert _frames_to_replay(10, None, 2.0) == (10, 2)
    assert _frames_to_replay(10, 4, 0) == (4, 0)
