"""Joint, bone and IMU tables shared by the readers, the generator, the model and the evaluator.

All indices are 0-based into the dataset's joint order. See docs/conventions.md.
"""

from __future__ import annotations

import numpy as np

# --- TotalCapture (Vicon skeleton, file order of gt_skel_gbl_pos.txt) -----------------------
TC_JOINTS: tuple[str, ...] = (
    "Hips", "Spine", "Spine1", "Spine2", "Spine3", "Neck", "Head",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightUpLeg", "RightLeg", "RightFoot",
    "LeftUpLeg", "LeftLeg", "LeftFoot",
)  # fmt: skip
TC_INDEX = {n: i for i, n in enumerate(TC_JOINTS)}
#: Parent of each joint (-1 for the root Hips).
TC_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 3, 4, 5, 4, 7, 8, 9, 4, 11, 12, 13, 0, 15, 16, 0, 18, 19)
#: The common 16-joint evaluation subset of the 21 joints.
TC_EVAL16: tuple[int, ...] = (0, 15, 16, 17, 18, 19, 20, 1, 5, 6, 12, 13, 14, 8, 9, 10)
TC_ROOT = 0

# --- TotalCapture IMUs ------------------------------------------------------------------------
IMU_NAMES: tuple[str, ...] = (
    "Head", "Sternum", "Pelvis", "L_UpArm", "R_UpArm", "L_LowArm", "R_LowArm",
    "L_UpLeg", "R_UpLeg", "L_LowLeg", "R_LowLeg", "L_Foot", "R_Foot",
)  # fmt: skip
#: Joint whose frame each IMU is calibrated to.
IMU_JOINT: tuple[int, ...] = tuple(
    TC_INDEX[n]
    for n in ("Head", "Spine3", "Hips", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm",
              "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg", "LeftFoot", "RightFoot")
)  # fmt: skip
#: Start joint of each IMU's bone ray.
IMU_BONE_START: tuple[int, ...] = tuple(
    TC_INDEX[n]
    for n in ("Neck", "Spine3", "Hips", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm",
              "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg", "LeftFoot", "RightFoot")
)  # fmt: skip
#: End joint of each IMU's bone ray (-1: the feet, whose ray points to the toe, not a joint).
IMU_BONE_END: tuple[int, ...] = tuple(
    (TC_INDEX[n] if n else -1)
    for n in ("Head", "Neck", "Spine", "LeftForeArm", "RightForeArm", "LeftHand", "RightHand",
              "LeftLeg", "RightLeg", "LeftFoot", "RightFoot", None, None)
)  # fmt: skip
#: Default unit bone direction o_b in each IMU's bone frame (Vicon bone frames: x = subject's
#: right, y = back, z = down). Legs point along +z, right arm +x, left arm -x, feet forward (-y),
#: head/sternum/pelvis up (-z). On real data estimate it from training GT
#: (:func:`estimate_bone_directions`).
IMU_BONE_DIRECTION: np.ndarray = np.array(
    [
        [0, 0, -1], [0, 0, -1], [0, 0, -1],   # Head, Sternum, Pelvis: up
        [-1, 0, 0], [1, 0, 0],                 # L_UpArm, R_UpArm
        [-1, 0, 0], [1, 0, 0],                 # L_LowArm, R_LowArm
        [0, 0, 1], [0, 0, 1],                  # L_UpLeg, R_UpLeg
        [0, 0, 1], [0, 0, 1],                  # L_LowLeg, R_LowLeg
        [0, -1, 0], [0, -1, 0],                # L_Foot, R_Foot: forward
    ],
    dtype=np.float64,
)  # fmt: skip
IMU_BONE_DIRECTION.setflags(write=False)

# --- Human3.6M ----------------------------------------------------------------------------------
H36M_NUM_JOINTS_RAW = 32
#: The 17 joints used by most work (indices into the 32 of D3_Positions).
H36M_17: tuple[int, ...] = (0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27)
#: The 14-joint subset of the authors' scripts (indices into the 32).
H36M_14: tuple[int, ...] = (1, 2, 3, 6, 7, 8, 14, 15, 17, 18, 19, 25, 26, 27)
H36M_17_NAMES: tuple[str, ...] = (
    "Hip", "RHip", "RKnee", "RFoot", "LHip", "LKnee", "LFoot", "Spine", "Thorax", "Neck", "Head",
    "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
)  # fmt: skip


def estimate_bone_directions(joints: np.ndarray, joint_quats: np.ndarray) -> np.ndarray:
    """Estimate the o_b table from ground truth: mean of ``R(q_joint)^T (p_end - p_start)``.

    joints : (N, 21, 3) world mm; joint_quats : (N, 21, 4) w-first joint-local-to-world.
    Returns (13, 3) unit vectors. The feet (no end joint) keep the default table entry.
    """
    from . import quat

    out = IMU_BONE_DIRECTION.copy()
    for b, (s, e, j) in enumerate(zip(IMU_BONE_START, IMU_BONE_END, IMU_JOINT)):
        if e < 0:
            continue
        d = joints[:, e] - joints[:, s]
        local = quat.rotate(quat.conjugate(joint_quats[:, j]), d)
        m = local.mean(axis=0)
        n = np.linalg.norm(m)
        if n > 0:
            out[b] = m / n
    return out
