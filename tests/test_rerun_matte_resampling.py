"""Mattes in a Rerun recording (python/deepfuse/rerun_log.py) are resampled to ``matte_scale`` by
nearest pixel centres, read back from the ``.rrd``: at scale 1 the logged image is the matte
itself, pixel for pixel (last row and column included); at scale 0.5 output pixel (i, j) is input
pixel (2 i + 1, 2 j + 1), the input pixel whose centre is nearest the output pixel's centre.
"""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import rerun_log
from deepfuse.synth.studio import make_cameras
from test_rerun import _read


@pytest.mark.parametrize("scale", [1.0, 0.5])
def test_mattes_are_resampled_by_nearest_pixel_centre(tmp_path, scale):
    cams = [c.scaled(0.05) for c in make_cameras(0, 2)]  # 96 x 54
    rng = np.random.default_rng(3)
    mattes = [rng.integers(0, 256, (c.height, c.width), dtype=np.uint8) for c in cams]
    path = rerun_log.record_rerun(tmp_path / "m.rrd", cams, mattes=[mattes], matte_scale=scale)
    rec = _read(path)
    for cam, m in zip(cams, mattes):
        want = m if scale == 1.0 else m[1::2, 1::2]
        ent = rec[f"/world/cameras/{cam.name}/matte"]
        fmt = ent["Image:format"][0][0]
        assert (fmt["height"], fmt["width"]) == want.shape
        got = np.array(ent["Image:buffer"][0][0], np.uint8).reshape(want.shape)
        np.testing.assert_array_equal(got, want)
