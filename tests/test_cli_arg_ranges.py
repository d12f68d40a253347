"""Tests of deepfuse._cli_args: the value types' ranges (positive numbers, finite
floors, shard specs, camera subsets), x264's crf range and convert's defaults against the
Python API's ConvertConfig (the module docstring: numbers are checked when parsed)."""

from __future__ import annotations

import argparse
import dataclasses

import pytest

from deepfuse import _cli_args as ca


@pytest.mark.parametrize("text", ["0", "-1", "0.0", "inf", "nan", "x"])
def test_positive_float_refuses_zero_negative_and_non_finite(text):
    """_positive_float (``--render-scale``, ``--fps``): a positive finite number; 0, negatives,
    infinity and NaN are usage errors."""
    with pytest.raises(argparse.ArgumentTypeError):
        ca._positive_float(text)


def test_positive_float_takes_small_positive_numbers():
    """_positive_float: any positive finite number, as given."""
    assert ca._positive_float("0.001") == 0.001
    assert ca._positive_float("2") == 2.0


@pytest.mark.parametrize("text", ["nan", "inf", "-inf", "x"])
def test_hull_floor_refuses_non_finite_numbers(text):
    """_float_or_none (``--hull-floor``): a finite number or 'none'; NaN and infinities are usage
    errors (a NaN floor would cut no voxel, silently)."""
    with pytest.raises(argparse.ArgumentTypeError):
        ca._float_or_none(text)


def test_hull_floor_values():
    """_float_or_none: 'none' (any case) -> None, numbers as given."""
    assert ca._float_or_none("None") is None and ca._float_or_none("none") is None and ca._float_or_none("NONE") is None
    assert ca._float_or_none("-12.5") == -12.5


@pytest.mark.parametrize("text, want", [("0/1", (0, 1)), ("3/4", (3, 4))])
def test_shard_spec_values(text, want):
    """_shard_spec: ``I/N`` with 0 <= I < N."""
    assert ca._shard_spec(text) == want


@pytest.mark.parametrize("text", ["4/4", "5/4", "0/0", "1", "a/2"])
def test_shard_spec_refuses_an_index_not_below_the_count(text):
    """_shard_spec: I = N (a shard that takes no sequence) and I > N are usage errors."""
    with pytest.raises(argparse.ArgumentTypeError):
        ca._shard_spec(text)


def test_camera_subset_refuses_a_camera_listed_twice():
    """_camera_subset (``deepfuse evaluate --camera-subset``): each camera at most once."""
    assert ca._camera_subset(" front = 1, 3 ") == "front=1,3"
    with pytest.raises(argparse.ArgumentTypeError, match="twice"):
        ca._camera_subset("front=1,3,1")


def _synth(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="deepfuse synth", exit_on_error=False)
    ca.configure_synth(p)
    return p.parse_args(["out", *argv])


def test_synth_crf_takes_x264s_whole_range():
    """``deepfuse synth --crf``: x264's quality range 0..51, both ends included (the library's
    CRF_RANGE); 52 is a usage error."""
    from deepfuse.synth.pipeline import CRF_RANGE

    assert CRF_RANGE == (0, 51)
    assert _synth(["--crf", "0"]).crf == 0
    assert _synth(["--crf", "51"]).crf == 51
    with pytest.raises(argparse.ArgumentError, match=r"--crf: expected an integer 0\.\.51, got 52"):
        _synth(["--crf", "52"])


def test_convert_defaults_are_the_python_apis():
    """``deepfuse convert`` with no options converts with exactly :class:`ConvertConfig`'s
    defaults (configure_convert's docstring): every field, hull resolution and tolerances included."""
    from deepfuse.data.convert import ConvertConfig, config_from_args

    p = argparse.ArgumentParser(prog="deepfuse convert")
    ca.configure_convert(p)
    got = config_from_args(p.parse_args(["root", "out"]))
    want = ConvertConfig().validate()
    for f in dataclasses.fields(ConvertConfig):
        assert getattr(got, f.name) == getattr(want, f.name), f.name
