"""Synthetic capture-studio generator writing the real TotalCapture layout and file formats.

``generate(out_dir, ...)`` makes subjects (the 21-joint TotalCapture skeleton with varied bone
lengths and widths), smooth seeded motion (walking paths, turning, arm and leg swing, crouching,
reaching, range of motion), capsule bodies rendered to noisy binary mattes through 8 calibrated
cameras, and 13 virtual Xsens IMUs, and writes them as ``calibration.cal``, ``imu/``, ``vicon/``
and ``mattes/`` exactly as the real dataset lays them out, plus the generator's truth in
``_synth_truth/`` (canonical world, z up, mm) for round-trip tests. See docs/data.md.

Example::

    from deepfuse.synth import generate
    summary = generate("data/synth", subjects=(1, 2, 3, 4, 5), sequences="demo", seed=0)
"""

from __future__ import annotations

from .body import Subject, capsules, forward_kinematics, make_subjects
from .h36m import generate_h36m
from .imus import ImuNoise
from .motion import FPS, generate_motion
from .pipeline import (
    PRESETS,
    SEEN_SUBJECTS,
    TEST_SEQUENCES,
    TRAIN_SEQUENCES,
    TRUTH_DIR,
    UNSEEN_SUBJECTS,
    generate,
    resolve_jobs,
)
from .render import MatteNoise, MatteRenderer
from .studio import make_cameras

__all__ = [
    "generate",
    "generate_h36m",
    "resolve_jobs",
    "make_subjects",
    "make_cameras",
    "generate_motion",
    "forward_kinematics",
    "capsules",
    "Subject",
    "MatteNoise",
    "ImuNoise",
    "MatteRenderer",
    "PRESETS",
    "TRAIN_SEQUENCES",
    "TEST_SEQUENCES",
    "SEEN_SUBJECTS",
    "UNSEEN_SUBJECTS",
    "TRUTH_DIR",
    "FPS",
]
