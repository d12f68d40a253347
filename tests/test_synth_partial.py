"""The synthetic studio makes partial frames often enough for the full-vs-partial table (docs/data.md):
performers walk out to the edge of the capture area, where some joint leaves some camera's image."""

from __future__ import annotations

import numpy as np
import pytest

from deepfuse.sample import partial_flags
from deepfuse.synth import body, motion, pipeline, studio

TEST_SEQUENCES = ("walking2", "freestyle3", "acting3")


def _test_positions(seed: int, frames: int) -> list[np.ndarray]:
    out = []
    for s in (1, 2, 3, 4, 5):
        subj = body.make_subjects(seed, [s])[s]
        for q in TEST_SEQUENCES:
            rng = np.random.default_rng(pipeline._seq_seed(seed, s, q).spawn(4)[0])
            out.append(motion.generate_motion(subj, q, frames, rng).positions)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_at_least_15_percent_of_test_frames_are_partial(seed):
    cams = [c.scaled(0.25) for c in studio.make_cameras(seed)]
    pos = _test_positions(seed, 300)
    # Camera.pixels (the library's projection), not the generator's own bookkeeping
    flags = np.concatenate([partial_flags(p, cams) for p in pos])
    assert flags.mean() >= 0.15, flags.mean()
    assert flags.mean() < 0.6  # most frames still see the whole body
    # the performer stays in the studio: never closer than 1 m (horizontally) to a camera
    centres = np.stack([-c.R.T @ c.t for c in cams])[:, :2]
    hips = np.concatenate([p[:, 0, :2] for p in pos])
    assert np.linalg.norm(hips[:, None] - centres[None], axis=-1).min() > 1000.0


def test_partial_frames_are_deterministic_from_the_seed():
    a, b = _test_positions(4, 120), _test_positions(4, 120)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    c = _test_positions(5, 120)
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))
