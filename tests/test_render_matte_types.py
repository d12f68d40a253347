"""Skeleton videos draw every matte type the library accepts (``SkeletonRenderer.frame``: uint8
0..255, bool, 0/1 integer or float on [0, 1]) the same way: foreground light grey (40 + 150 =
190), background dark grey (40). A bool or float matte used to be drawn as all background
(``m * 150 // 255`` of a 1 is 0). A float matte outside [0, 1] is refused naming the matte.
"""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import render
from deepfuse.errors import DeepfuseError
from deepfuse.synth.studio import make_cameras


def _renderer():
    cams = [c.scaled(0.1) for c in make_cameras(0, 2)]  # 192 x 108
    return cams, render.SkeletonRenderer(cams, (0,), panel_height=cams[0].height, crop=False, show_3d=False)


def _half(cam, dtype, on):
    m = np.zeros((cam.height, cam.width), dtype)
    m[:, : cam.width // 2] = on
    return m


@pytest.mark.parametrize(("dtype", "on"), [(np.bool_, True), (np.float32, 1.0), (np.float64, 1.0), (np.int32, 1)])
def test_every_matte_type_draws_like_its_uint8_matte(dtype, on):
    cams, r = _renderer()
    nothing = np.full((21, 3), np.nan)  # no joint drawn
    want = r.frame([_half(c, np.uint8, 255) for c in cams], nothing)[r.top :]
    got = r.frame([_half(c, dtype, on) for c in cams], nothing)[r.top :]
    assert np.array_equal(got, want)
    w = cams[0].width
    assert np.all(want[:, : w // 2 - 1] == 190) and np.all(want[:, w // 2 + 1 : w] == 40)


def test_a_float_matte_above_1_is_refused_naming_it():
    cams, r = _renderer()
    mattes = [_half(c, np.float32, 1.0) for c in cams]
    mattes[0][0, 0] = 1.5
    with pytest.raises(DeepfuseError, match=r"mattes\[0\]"):
        r.frame(mattes, np.full((21, 3), np.nan))
