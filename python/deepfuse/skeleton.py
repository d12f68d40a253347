"""Joint, bone and IMU tables shared by the readers, the generator, the model and the evaluator.

All indices are 0-based into the dataset's joint order. See docs/conventions.md.

Also the naming every module shares: the TotalCapture subjects seen in training
(:data:`SEEN_SUBJECTS`), the canonical Human3.6M action names and :func:`action_of` (the one
sequence -> action mapping used for per-action reports), and :func:`natural_key` (the one
"img9 before img10" sort order).
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from ._validate import SAFE_NORM_RANGE, as_finite_float, as_float_array, as_name, check_finite, stable_norm
from .errors import ArgumentError, QuaternionError, ShapeError

__all__ = [
    # TotalCapture joints, subjects and IMUs
    "TC_JOINTS",
    "TC_INDEX",
    "TC_PARENTS",
    "TC_EVAL16",
    "TC_ROOT",
    "SEEN_SUBJECTS",
    "UNSEEN_SUBJECTS",
    "IMU_NAMES",
    "IMU_JOINT",
    "IMU_BONE_START",
    "IMU_BONE_END",
    "IMU_BONE_DIRECTION",
    # Human3.6M joints and actions
    "H36M_NUM_JOINTS_RAW",
    "H36M_17",
    "H36M_14",
    "H36M_17_NAMES",
    "H36M_14_IN_17",
    "H36M_JOINTS32",
    "H36M_PARENTS32",
    "H36M_FROM_STUDIO",
    "H36M_ACTIONS",
    "H36M_ACTION_ALIASES",
    "action_key",
    "h36m_action",
    "action_of",
    "h36m_joints14",
    "h36m_from_studio",
    # shared helpers
    "natural_key",
    "estimate_bone_directions",
    "estimate_imu_bone_directions",
    "BoneDirectionEstimate",
]

# --- TotalCapture (Vicon skeleton, file order of gt_skel_gbl_pos.txt) -----------------------
#: Names of the 21 TotalCapture joints, in the order of ``gt_skel_gbl_pos.txt``.
TC_JOINTS: tuple[str, ...] = (
    "Hips", "Spine", "Spine1", "Spine2", "Spine3", "Neck", "Head",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightUpLeg", "RightLeg", "RightFoot",
    "LeftUpLeg", "LeftLeg", "LeftFoot",
)  # fmt: skip
#: Joint name -> index into :data:`TC_JOINTS`.
TC_INDEX = {n: i for i, n in enumerate(TC_JOINTS)}
#: Parent of each joint (-1 for the root Hips).
TC_PARENTS: tuple[int, ...] = (-1, 0, 1, 2, 3, 4, 5, 4, 7, 8, 9, 4, 11, 12, 13, 0, 15, 16, 0, 18, 19)
#: The common 16-joint evaluation subset of the 21 joints.
TC_EVAL16: tuple[int, ...] = (0, 15, 16, 17, 18, 19, 20, 1, 5, 6, 12, 13, 14, 8, 9, 10)
#: Index of the root joint (Hips).
TC_ROOT = 0

# --- TotalCapture subjects ----------------------------------------------------------------------
#: Subjects whose (training) sequences a TotalCapture model is trained on: "seen" in reports.
SEEN_SUBJECTS: tuple[int, ...] = (1, 2, 3)
#: Subjects only in the test split: "unseen" in reports.
UNSEEN_SUBJECTS: tuple[int, ...] = (4, 5)

# --- TotalCapture IMUs ------------------------------------------------------------------------
#: Names of the 13 TotalCapture IMUs, in the order of every per-IMU array.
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
#: Start joint of each IMU's bone ray: a bone that the IMU's own segment carries. The head IMU
#: rotates with the Head joint, which carries the skull above it (not the Neck -> Head segment,
#: which the Neck carries), so its ray starts at the Head joint and runs up through the skull.
IMU_BONE_START: tuple[int, ...] = tuple(
    TC_INDEX[n]
    for n in ("Head", "Spine3", "Hips", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm",
              "LeftUpLeg", "RightUpLeg", "LeftLeg", "RightLeg", "LeftFoot", "RightFoot")
)  # fmt: skip
#: End joint of each IMU's bone ray (-1: no joint; the head's ray points to the top of the head,
#: the feet's to the toes).
IMU_BONE_END: tuple[int, ...] = tuple(
    (TC_INDEX[n] if n else -1)
    for n in (None, "Neck", "Spine", "LeftForeArm", "RightForeArm", "LeftHand", "RightHand",
              "LeftLeg", "RightLeg", "LeftFoot", "RightFoot", None, None)
)  # fmt: skip
#: Default unit bone direction o_b in each IMU's bone frame (Vicon bone frames: x = subject's
#: right, y = back, z = down). Legs point along +z, right arm +x, left arm -x, feet forward (-y),
#: head/sternum/pelvis up (-z). On real data estimate it from the training frames' IMU
#: orientations against their GT bone vectors (:func:`estimate_imu_bone_directions`).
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
#: Joints of Human3.6M's raw poses (D3_Positions).
H36M_NUM_JOINTS_RAW = 32
#: The 17 joints used by most work (indices into the 32 of D3_Positions).
H36M_17: tuple[int, ...] = (0, 1, 2, 3, 6, 7, 8, 12, 13, 14, 15, 17, 18, 19, 25, 26, 27)
#: The 14-joint subset of the authors' scripts (indices into the 32).
H36M_14: tuple[int, ...] = (1, 2, 3, 6, 7, 8, 14, 15, 17, 18, 19, 25, 26, 27)
#: Names of the joints of :data:`H36M_17`, in that order.
H36M_17_NAMES: tuple[str, ...] = (
    "Hip", "RHip", "RKnee", "RFoot", "LHip", "LKnee", "LFoot", "Spine", "Thorax", "Neck", "Head",
    "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
)  # fmt: skip
#: Positions of the 14 joints of :data:`H36M_14` within the 17 of :data:`H36M_17` (every one of the
#: 14 is among the 17), so ``joints17[..., H36M_14_IN_17, :]`` are the 14.
H36M_14_IN_17: tuple[int, ...] = tuple(H36M_17.index(i) for i in H36M_14)

#: The 15 Human3.6M actions by their canonical names, those of Human3.6M's metadata.xml, in the
#: usual order. Sequence files spell two of them differently ("Photo", "WalkDog") and some copies
#: write "WalkingTogether"; :func:`action_of` maps every spelling to the names here.
H36M_ACTIONS: tuple[str, ...] = (
    "Directions", "Discussion", "Eating", "Greeting", "Phoning", "Posing", "Purchases", "Sitting",
    "SittingDown", "Smoking", "TakingPhoto", "Waiting", "Walking", "WalkingDog", "WalkTogether",
)  # fmt: skip
#: Other spellings of Human3.6M actions (key: lower case, separators removed) -> canonical name.
H36M_ACTION_ALIASES: dict[str, str] = {
    "photo": "TakingPhoto",
    "takingphoto": "TakingPhoto",
    "walkdog": "WalkingDog",
    "walkingdog": "WalkingDog",
    "walktogether": "WalkTogether",
    "walkingtogether": "WalkTogether",
}
_H36M_ACTION_BY_KEY: dict[str, str] = {a.lower(): a for a in H36M_ACTIONS} | H36M_ACTION_ALIASES
_TAKE_RE = re.compile(r"[\s_\-.]*\d+$")


def action_key(name: str) -> str:
    """Comparison key of an action spelling: lower case, spaces, ``_`` and ``-`` removed.
    Raises :class:`~deepfuse.errors.ArgumentError` for anything but a string."""
    return re.sub(r"[\s_\-]+", "", as_name(name, "name")).lower()


def h36m_action(name: str) -> str | None:
    """The canonical Human3.6M action (:data:`H36M_ACTIONS`) an action spelling names, or None.

    ``"Photo"``, ``"takingphoto"`` -> ``"TakingPhoto"``; ``"WalkDog"`` -> ``"WalkingDog"``;
    ``"Walking Together"`` -> ``"WalkTogether"``; ``"rom"`` -> None. A non-string raises
    :class:`~deepfuse.errors.ArgumentError`.
    """
    return _H36M_ACTION_BY_KEY.get(action_key(name))


def action_of(sequence: str, dataset: str | None = None) -> str:
    """The action of a sequence name, for per-action reports: the take number and the separator
    before it removed, Human3.6M spellings made canonical (:data:`H36M_ACTIONS`).

    * Human3.6M file names and metadata.xml names give the same action: ``"Photo 1"``,
      ``"TakingPhoto-1"`` -> ``"TakingPhoto"``; ``"WalkDog"`` -> ``"WalkingDog"``;
      ``"SittingDown 2"`` -> ``"SittingDown"``; ``"Walking 1"`` -> ``"Walking"``.
    * TotalCapture names keep their spelling: ``"walking2"`` -> ``"walking"``, ``"rom1"`` -> ``"rom"``.

    dataset : ``"h36m"`` (every name that spells a Human3.6M action becomes canonical, so
        ``"walking"`` -> ``"Walking"``), ``"totalcapture"`` (no Human3.6M mapping), or None: a name
        becomes canonical when it is a Human3.6M-only spelling (``"Photo"``, ``"WalkDog"``) or
        already has the canonical capitalisation, so TotalCapture's ``"walking"`` stays lower case.
        Case and surrounding spaces do not matter (``"H36M"``).
    A name without a take number is returned whole (``"Directions"``); unknown names stay as given.
    A ``sequence`` that is not a string raises :class:`~deepfuse.errors.ArgumentError`.
    """
    text = as_name(sequence, "sequence").strip()
    if isinstance(dataset, str):
        dataset = dataset.strip().lower()
    if not (dataset is None or isinstance(dataset, str)) or dataset not in (None, "h36m", "totalcapture"):
        raise ArgumentError(f"dataset: expected 'h36m', 'totalcapture' or None, got {dataset!r}")
    base = _TAKE_RE.sub("", text) or text
    if dataset == "totalcapture":
        return base
    canon = h36m_action(base)
    if canon is None:
        return base
    if dataset == "h36m" or action_key(base) in H36M_ACTION_ALIASES or base.replace(" ", "") == canon:
        return canon
    return base


def natural_key(name: str | os.PathLike) -> tuple:
    """Sort key that orders embedded integers numerically (``img9`` before ``img10``, ``S2``
    before ``S11``) and compares the rest case-insensitively. ``name``: a string or a path;
    anything else raises :class:`~deepfuse.errors.ArgumentError`."""
    text = os.fspath(name) if isinstance(name, os.PathLike) else name
    # odd items of the split are the digit runs (a non-digit part may still pass str.isdigit: "²")
    return tuple(int(t) if i % 2 else t.lower() for i, t in enumerate(re.split(r"(\d+)", as_name(text, "name"))))


def h36m_joints14(joints: np.ndarray) -> np.ndarray:
    """The 14 joints of :data:`H36M_14` from (..., 17, 3) (:data:`H36M_17` order) or (..., 32, 3)
    (raw ``D3_Positions``) joint positions; returns (..., 14, 3), same units and dtype (mm).
    NaN (a missing joint) passes through; complex, string or ragged input raises."""
    a = as_float_array(joints, "joints", dtype=None)  # the dtype is kept
    if a.ndim >= 2 and a.shape[-2:] == (len(H36M_17), 3):
        return a[..., list(H36M_14_IN_17), :]
    if a.ndim >= 2 and a.shape[-2:] == (H36M_NUM_JOINTS_RAW, 3):
        return a[..., list(H36M_14), :]
    raise ShapeError(f"joints: expected shape (..., 17, 3) or (..., {H36M_NUM_JOINTS_RAW}, 3), got {a.shape}")


def estimate_bone_directions(joints: np.ndarray, joint_quats: np.ndarray) -> np.ndarray:
    """The o_b table from the **Vicon** joint orientations: mean of ``R(q_joint)^T (p_end - p_start)``.

    Superseded by :func:`estimate_imu_bone_directions`, which uses the IMU orientations the table
    is applied to at test time (so a constant IMU-to-Vicon offset is absorbed).
    joints : (N, 21, 3) world mm; joint_quats : (N, 21, 4) w-first joint-local-to-world.
    Returns (13, 3) unit vectors. Bones without an end joint keep the default table entry.
    """
    from . import quat

    joints = as_float_array(joints, "joints")
    joint_quats = as_float_array(joint_quats, "joint_quats")
    nj = len(TC_JOINTS)
    if joints.ndim != 3 or joints.shape[1:] != (nj, 3) or joints.shape[0] < 1:
        raise ShapeError(f"joints: expected (N >= 1, {nj}, 3), got {joints.shape}")
    if joint_quats.shape != (joints.shape[0], nj, 4):
        raise ShapeError(f"joint_quats: expected ({joints.shape[0]}, {nj}, 4) to match joints, got {joint_quats.shape}")
    check_finite(joints, "joints")
    check_finite(joint_quats, "joint_quats")
    out = IMU_BONE_DIRECTION.copy()
    for b, (s, e, j) in enumerate(zip(IMU_BONE_START, IMU_BONE_END, IMU_JOINT)):
        if e < 0:
            continue
        d = _bone_vectors(joints, s, e)
        with _quat_names("joint_quats", j, TC_JOINTS[j]):
            local = quat.rotate(quat.conjugate(joint_quats[:, j]), d)
        m = local.mean(axis=0)
        n = _norm(m)
        if n > 0:
            out[b] = m / n
    return out


def _bone_vectors(joints: np.ndarray, s: int, e: int) -> np.ndarray:
    """(N, 3) ``joints[:, e] - joints[:, s]`` of finite joints, divided by its largest component
    where that lies outside [1e-150, 1e150] (only directions are used, and norms of such vectors
    would over- or underflow)."""
    with np.errstate(over="ignore"):
        d = joints[:, e] - joints[:, s]
    check_finite(d, f"joints[:, {e}] - joints[:, {s}] ({TC_JOINTS[s]} -> {TC_JOINTS[e]})")
    lo, hi = SAFE_NORM_RANGE
    top = float(np.max(np.abs(d))) if d.size else 0.0
    return d / top if top > hi or 0.0 < top < lo else d


def _norm(m: np.ndarray) -> float:
    """``np.linalg.norm`` of a (3,) vector, scaled first where it would over- or underflow.

    Not plain :func:`stable_norm`: the in-range value is ``np.linalg.norm`` of a 1-d vector (a
    BLAS dot product), which need not equal the axis-wise sum of squares to the last bit."""
    n = float(np.linalg.norm(m))
    lo, hi = SAFE_NORM_RANGE
    return n if lo <= n <= hi else float(stable_norm(m[None])[0])


@contextlib.contextmanager
def _quat_names(name: str, column: int, label: str) -> Iterator[None]:
    """Re-raise the quaternion core's ``q[i]: ...`` errors as ``{name}[i, {column}] ({label}): ...``."""
    try:
        yield
    except QuaternionError as exc:
        m = re.match(r"q\[(\d+)\]: (.*)", str(exc), re.S)
        where = f"{name}[{m.group(1)}, {column}]" if m else f"{name}[:, {column}]"
        raise QuaternionError(f"{where} ({label}): {m.group(2) if m else exc}") from exc


@dataclass(frozen=True)
class BoneDirectionEstimate:
    """Result of :func:`estimate_imu_bone_directions`.

    table : (13, 3) unit o_b per IMU (bone frame). estimated : (13,) bool, False where the bone
    has no end joint (the default entry is kept). residual_mean_deg, residual_p95_deg : (13,)
    mean and 95th percentile over frames of the angle (degrees) between the ray direction
    ``R(q_b) o_b`` and the GT bone vector ``p_end - p_start``; NaN where not estimated.
    num_frames : frames used.
    """

    table: np.ndarray
    estimated: np.ndarray
    residual_mean_deg: np.ndarray
    residual_p95_deg: np.ndarray
    num_frames: int

    def to_dict(self) -> dict:
        """``{imu name: {"o_b": [x, y, z], "estimated": bool, "residual_mean_deg", "residual_p95_deg"}}``
        (None for NaN) plus ``num_frames``: JSON values for logs and summaries."""

        def num(x: float) -> float | None:
            return None if not np.isfinite(x) else round(float(x), 4)

        per = {
            name: {"o_b": [float(v) for v in self.table[b]], "estimated": bool(self.estimated[b]),
                   "residual_mean_deg": num(self.residual_mean_deg[b]), "residual_p95_deg": num(self.residual_p95_deg[b])}
            for b, name in enumerate(IMU_NAMES)
        }  # fmt: skip
        return {"num_frames": int(self.num_frames), "bones": per}

    def lines(self) -> list[str]:
        """One readable line per estimated bone (``Head: o_b (x, y, z), residual mean / p95 deg``)."""
        out = []
        for b, name in enumerate(IMU_NAMES):
            o = ", ".join(f"{v:+.3f}" for v in self.table[b])
            if self.estimated[b]:
                out.append(f"{name}: o_b ({o}), residual {self.residual_mean_deg[b]:.2f} deg mean, "
                           f"{self.residual_p95_deg[b]:.2f} deg p95")  # fmt: skip
            else:
                out.append(f"{name}: o_b ({o}) (default: no end joint)")
        return out


def estimate_imu_bone_directions(joints: Any, bone_quats: Any, default: Any = None) -> BoneDirectionEstimate:
    """The o_b table from training frames, with the quantity used at test time:
    ``o_b = normalize(mean_t R(q_b(t))^T (p_end(t) - p_start(t)))``.

    joints : (N, 21, 3) GT joints, world mm. bone_quats : (N, 13, 4) w-first IMU bone
    orientations (bone-local to world), as the samples carry them. default : (13, 3) table for
    the bones without an end joint (:data:`IMU_BONE_DIRECTION`). A constant rotation between an
    IMU and its bone is absorbed into o_b; the residual angles measure what is not constant.
    Raises :class:`~deepfuse.errors.ShapeError` / :class:`~deepfuse.errors.NonFiniteError`.
    """
    from . import quat

    j = as_float_array(joints, "joints")
    q = as_float_array(bone_quats, "bone_quats")
    nb = len(IMU_NAMES)
    if j.ndim != 3 or j.shape[1:] != (len(TC_JOINTS), 3) or j.shape[0] < 1:
        raise ShapeError(f"joints: expected (N >= 1, {len(TC_JOINTS)}, 3), got {j.shape}")
    if q.shape != (j.shape[0], nb, 4):
        raise ShapeError(f"bone_quats: expected ({j.shape[0]}, {nb}, 4) to match joints, got {q.shape}")
    check_finite(j, "joints")
    check_finite(q, "bone_quats")
    table = np.array(IMU_BONE_DIRECTION if default is None else as_float_array(default, "default"), dtype=np.float64)
    if table.size != nb * 3:
        raise ShapeError(f"default: expected a ({nb}, 3) table, got shape {table.shape}")
    table = table.reshape(nb, 3)
    check_finite(table, "default")
    est = np.zeros(nb, dtype=bool)
    mean, p95 = np.full(nb, np.nan), np.full(nb, np.nan)
    for b, (s, e) in enumerate(zip(IMU_BONE_START, IMU_BONE_END)):
        if e < 0:
            continue
        v = _bone_vectors(j, s, e)
        with _quat_names("bone_quats", b, IMU_NAMES[b]):
            m = quat.rotate(quat.conjugate(q[:, b]), v).mean(axis=0)
        n = _norm(m)
        lengths = np.linalg.norm(v, axis=-1)
        if n == 0.0 or not np.any(lengths > 0):
            continue
        table[b], est[b] = m / n, True
        with _quat_names("bone_quats", b, IMU_NAMES[b]):
            ray = quat.rotate(q[:, b], np.broadcast_to(table[b], v.shape))
        ok = lengths > 0
        cos = np.einsum("ni,ni->n", ray[ok], v[ok]) / (np.linalg.norm(ray[ok], axis=-1) * lengths[ok])
        ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        mean[b], p95[b] = float(ang.mean()), float(np.percentile(ang, 95))
    zero = np.flatnonzero(~est & ~table.any(axis=1))
    if zero.size:
        b = int(zero[0])
        raise ArgumentError(
            f"default[{b}] ({IMU_NAMES[b]}): is a zero vector, and the bone's o_b is not estimated "
            f"({'it has no end joint' if IMU_BONE_END[b] < 0 else 'no usable frame'}); o_b must be a direction"
        )
    return BoneDirectionEstimate(table, est, mean, p95, int(j.shape[0]))


# --- Human3.6M's 32 joints from the 21-joint studio skeleton (deepfuse.synth) -----------------
#: The 32 joint names of Human3.6M's metadata.xml, in D3_Positions order (the five "Site" entries
#: are end points: toe tips, head top, hand tips).
H36M_JOINTS32: tuple[str, ...] = (
    "Hips", "RightUpLeg", "RightLeg", "RightFoot", "RightToeBase", "Site",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "Site",
    "Spine", "Spine1", "Neck", "Head", "Site",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand", "LeftHandThumb", "Site", "L_Wrist_End", "Site",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand", "RightHandThumb", "Site", "R_Wrist_End", "Site",
)  # fmt: skip
#: Parent of each of the 32 joints (0-based, -1 for Hips), from metadata.xml.
H36M_PARENTS32: tuple[int, ...] = (
    -1, 0, 1, 2, 3, 4, 0, 6, 7, 8, 9, 0, 11, 12, 13, 14, 12, 16, 17, 18, 19, 20, 19, 22, 12, 24, 25, 26, 27, 28, 27, 30,
)  # fmt: skip
#: Each Human3.6M joint as a point fixed in one studio (TotalCapture-order) joint's frame:
#: ``(studio joint, offset (x right, y back, z down) in mm for the nominal 1.75 m subject)``.
#: Thorax (13 "Neck") is the studio Neck, the 17-joint "Spine" (12 "Spine1") the studio Spine2,
#: "Neck/Nose" (14 "Head") the studio Head; toes, head top and hand points lie on the axes of
#: the studio's foot, head and hand capsules, so every joint is inside the rendered body.
H36M_FROM_STUDIO: tuple[tuple[str, tuple[float, float, float]], ...] = (
    ("Hips", (0, 0, 0)), ("RightUpLeg", (0, 0, 0)), ("RightLeg", (0, 0, 0)), ("RightFoot", (0, 0, 0)),
    ("RightFoot", (0, -110, 50)), ("RightFoot", (0, -150, 55)),
    ("LeftUpLeg", (0, 0, 0)), ("LeftLeg", (0, 0, 0)), ("LeftFoot", (0, 0, 0)),
    ("LeftFoot", (0, -110, 50)), ("LeftFoot", (0, -150, 55)),
    ("Spine", (0, 0, 0)), ("Spine2", (0, 0, 0)), ("Neck", (0, 0, 0)), ("Head", (0, 0, 0)), ("Head", (0, -8, -160)),
    ("LeftShoulder", (0, 0, 0)), ("LeftArm", (0, 0, 0)), ("LeftForeArm", (0, 0, 0)), ("LeftHand", (0, 0, 0)),
    ("LeftHand", (-35, -20, 0)), ("LeftHand", (-55, -15, 0)), ("LeftHand", (-70, 0, 0)), ("LeftHand", (-85, 0, 0)),
    ("RightShoulder", (0, 0, 0)), ("RightArm", (0, 0, 0)), ("RightForeArm", (0, 0, 0)), ("RightHand", (0, 0, 0)),
    ("RightHand", (35, -20, 0)), ("RightHand", (55, -15, 0)), ("RightHand", (70, 0, 0)), ("RightHand", (85, 0, 0)),
)  # fmt: skip


def h36m_from_studio(positions: np.ndarray, rotations: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Human3.6M's 32 joints (:data:`H36M_JOINTS32` order) from the studio's 21-joint skeleton.

    positions : (..., 21, 3) world mm (:data:`TC_JOINTS` order); rotations : (..., 21, 3, 3)
    joint-local to world (x right, y back, z down); scale : the subject's size factor (the
    offsets of :data:`H36M_FROM_STUDIO` are for the nominal subject), a positive finite number.
    Returns (..., 32, 3) mm. Raises ShapeError, DTypeError, NonFiniteError, ArgumentError (scale).
    """
    p = as_float_array(positions, "positions")
    r = as_float_array(rotations, "rotations")
    k = as_finite_float(scale, "scale", positive=True)
    if p.shape[-2:] != (len(TC_JOINTS), 3) or r.shape != p.shape[:-1] + (3, 3):
        raise ShapeError(
            f"positions, rotations: expected (..., {len(TC_JOINTS)}, 3) and (..., {len(TC_JOINTS)}, 3, 3), "
            f"got {p.shape} and {r.shape}"
        )
    check_finite(p, "positions")
    check_finite(r, "rotations")
    idx = [TC_INDEX[name] for name, _ in H36M_FROM_STUDIO]
    with np.errstate(over="ignore", invalid="ignore"):
        off = k * np.array([o for _, o in H36M_FROM_STUDIO], dtype=np.float64)
        out = p[..., idx, :] + np.einsum("...jab,jb->...ja", r[..., idx, :, :], off)
    check_finite(out, "h36m_from_studio: the joints (positions + rotations x scale x offsets overflow)")
    return out
