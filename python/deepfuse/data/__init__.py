"""Dataset readers and checks.

* :mod:`deepfuse.data.totalcapture`: the TotalCapture-format reader (real and synthetic data),
  :class:`TotalCapture` / :class:`TCSequence` / :class:`FrameRecord`.
* :mod:`deepfuse.data.mattes`: matte decoding from videos (PyAV) and image folders.
* :mod:`deepfuse.data.doctor`: ``deepfuse doctor ROOT``, checks a TotalCapture-format tree.
* :mod:`deepfuse.data.h36m`, :mod:`deepfuse.data.convert`: Human3.6M reader and shard converter
  (imported on use).
"""

from __future__ import annotations

from .mattes import ImageFolderMattes, MatteSource, VideoMattes, count_video_frames, open_mattes
from .totalcapture import (
    JOINTS_16,
    JOINTS_21,
    SPLITS,
    FrameRecord,
    IMUData,
    TCSequence,
    TotalCapture,
    collate_frames,
    joint_subset,
    split_sequences,
)

__all__ = [
    "TotalCapture",
    "TCSequence",
    "FrameRecord",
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
    "open_mattes",
    "count_video_frames",
]
