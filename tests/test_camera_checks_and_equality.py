"""deepfuse.Camera: a zero vertical focal length, coefficients given to the "none" model,
equality and ``isclose`` (image size and name), and ``from_dict``'s defaults."""

from __future__ import annotations

import numpy as np
import pytest

import deepfuse as df

_K = [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]]


def _cam(**kw) -> df.Camera:
    args = dict(K=_K, R=np.eye(3), t=[0.0, 0.0, 3000.0], image_size=(640, 480), name="c")
    args.update(kw)
    return df.Camera(**args)


def test_a_zero_vertical_focal_length_is_refused():
    """fy = 0 makes K singular like fx = 0 does (every point would project to row cy): refused by
    name, whichever of the two focal lengths is zero."""
    with pytest.raises(df.CameraError, match=r"^Camera\(c\)\.K: singular intrinsics \(fx=500\.0, fy=0\.0\)$"):
        _cam(K=[[500.0, 0.0, 319.5], [0.0, 0.0, 239.5], [0.0, 0.0, 1.0]])


def test_model_none_refuses_any_non_zero_coefficient():
    """``dist_model="none"`` takes no coefficients: all zeros are the same as none, but a single
    non-zero one among zeros is refused (it would be silently dropped)."""
    assert _cam(dist=(0.0, 0.0, 0.0)).dist.shape == (0,)
    with pytest.raises(df.CameraError, match=r"model 'none' takes no coefficients, got \[0\.1, 0\.0\]"):
        _cam(dist=(0.1, 0.0))


def test_isclose_and_eq_compare_the_image_size_and_the_name():
    """Two cameras with the same K, R, t and distortion are not the same camera when their image
    sizes differ (they see different pixels); ``==`` also compares the name, ``isclose`` does not."""
    a = _cam()
    assert a.isclose(_cam()) and a == _cam()
    bigger = _cam(image_size=(641, 480))
    assert not a.isclose(bigger) and a != bigger
    renamed = _cam(name="other")
    assert a.isclose(renamed) and a != renamed


def test_from_dict_defaults_to_no_distortion():
    """``Camera.from_dict`` without ``dist_model``/``dist``/``name``: model "none", no
    coefficients, name "cam" (the constructor's defaults)."""
    cam = df.Camera.from_dict({"K": _K, "R": np.eye(3).tolist(), "t": [0.0, 0.0, 3000.0], "image_size": [640, 480]})
    assert cam.dist_model == "none" and cam.dist.shape == (0,) and cam.name == "cam"
    assert cam == _cam(name="cam")
