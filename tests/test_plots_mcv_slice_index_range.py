"""deepfuse.plots.plot_mcv_slices: ``slice_index`` is any z index 0..R-1 (both ends drawn, each
panel the channel's slice at that index, its title the index or its height in mm), and an index
outside (R, -1) is a ShapeError naming it, before any file is written."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse import plots as P
from deepfuse.errors import ShapeError

DPI = 20


def _case():
    mcv = np.random.default_rng(3).random((1, 3, 3, 3)).astype(np.float32)
    return [np.ones((4, 4), np.uint8)], mcv


@pytest.mark.parametrize("zi", [0, 2])
def test_both_ends_of_the_z_range_are_drawn(tmp_path, figures, zi):
    mattes, mcv = _case()
    P.plot_mcv_slices(mattes, mcv, tmp_path / "m.png", mode="mid", slice_index=zi, panel_size=1.0, dpi=DPI)
    P.plot_mcv_slices(mattes, mcv, tmp_path / "n.png", mode="mid", slice_index=zi, voxel_size=20.0, panel_size=1.0,
                      dpi=DPI)  # fmt: skip
    mid = figures[0].axes[1]
    np.testing.assert_array_equal(mid.images[0].get_array(), mcv[0][:, :, zi].T)
    assert mid.get_title() == f"cam1: z-slice {zi} of 3"
    # voxel centres at (i - 1) * 20 mm: -20 mm for index 0, +20 mm for index 2
    assert figures[1].axes[1].get_title() == f"cam1: z = {(zi - 1) * 20:+d} mm"


@pytest.mark.parametrize("zi", [3, -1])
def test_an_index_outside_the_grid_is_a_shape_error(tmp_path, zi):
    mattes, mcv = _case()
    with pytest.raises(ShapeError, match=f"slice_index: {zi} out of range for resolution 3"):
        P.plot_mcv_slices(mattes, mcv, tmp_path / "m.png", slice_index=zi, dpi=DPI)
    assert list(tmp_path.iterdir()) == []
