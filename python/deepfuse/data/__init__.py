"""Dataset readers and checks.

Every reader yields :class:`deepfuse.sample.Sample` frames (subject as an int).

* :mod:`deepfuse.data.totalcapture`: the TotalCapture-format reader (real and synthetic data),
  :class:`TotalCapture` / :class:`TCSequence`; :func:`collate_frames` batches samples.
* :mod:`deepfuse.data.mattes`: all matte decoding: videos (PyAV), image folders, MATLAB v7.3
  ``.mat`` masks.
* :mod:`deepfuse.data.doctor`: ``deepfuse doctor ROOT``, checks a TotalCapture-format tree.
* :mod:`deepfuse.data.h36m`, :mod:`deepfuse.data.convert`: Human3.6M reader and shard converter
  (imported on use).
"""

from __future__ import annotations

from ..sample import Sample
from .mattes import ImageFolderMattes, MatMattes, MatteSource, VideoMattes, count_video_frames, open_mattes
from .totalcapture import (
    JOINTS_16,
    JOINTS_21,
    SPLITS,
    IMUData,
    TCSequence,
    TotalCapture,
    collate_frames,
    joint_subset,
    split_sequences,
)

__all__ = [
    "Sample",
    "TotalCapture",
    "TCSequence",
    "IMUData",
    "collate_frames",
    "JOINTS_16",
    "JOINTS_21",
    "SPLITS",
    "split_sequences",
    "joint_subset",
    "MatteSource",
    "VideoMattes",
    "ImageFolderMattes",
    "MatMattes",
    "open_mattes",
    "count_video_frames",
]
