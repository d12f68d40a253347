"""IMU orientation helpers."""

from __future__ import annotations

from typing import Any

import numpy as np

from . import quat

__all__ = ["bone_orientation"]


def bone_orientation(q_imu: Any, q_ref: Any, q_bone_calib: Any) -> np.ndarray:
    """Global bone orientation ``q_ref ⊗ q_imu ⊗ conj(q_bone_calib)``.

    q_imu : (..., 4) w-first sensor-to-IMU-world orientations (one per frame and sensor);
    q_ref : (..., 4) IMU world to Vicon world; q_bone_calib : (..., 4) sensor-to-bone offset.
    All broadcast (typically (N, 13, 4), (13, 4), (13, 4)). Returns (..., 4) bone-to-world.
    """
    return quat.multiply(quat.multiply(q_ref, q_imu), quat.conjugate(q_bone_calib))
