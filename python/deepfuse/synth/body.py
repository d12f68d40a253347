"""Synthetic subjects: the 21-joint TotalCapture skeleton, per-subject proportions, forward
kinematics, the capsule body used by the renderer, and where the 13 IMUs are worn.

Joint-local frames follow the Vicon bone-frame convention (``skeleton.IMU_BONE_DIRECTION``):
in every joint's frame **x = the subject's right, y = back, z = down**. Every child offset is a
constant vector in its parent's frame, so ``R(q_j)^T (p_child - p_j)`` is exactly constant for
each joint pair (legs +z, right arm +x, left arm -x, spine / neck / head up = -z).

In the rest pose (all local rotations identity) every joint frame equals the body frame
``B0 = diag(1, -1, -1)`` in the canonical world (z up): the subject faces +y with arms
stretched sideways (T-pose). All lengths are millimetres.
"""

from __future__ import annotations

import zlib
from dataclasses import asdict, dataclass, field

import numpy as np

from ..errors import UnknownKeyError
from ..skeleton import IMU_JOINT, IMU_NAMES, TC_INDEX, TC_JOINTS, TC_PARENTS

__all__ = [
    "Subject",
    "make_subjects",
    "joint_offsets",
    "forward_kinematics",
    "capsules",
    "sensor_mounts",
    "REST_FRAME",
    "NUM_JOINTS",
]

#: Joints of the synthetic skeleton (the 21 of TotalCapture).
NUM_JOINTS = len(TC_JOINTS)
#: Joint-local-to-world rotation of every joint in the rest pose facing +y (x right, y back, z down).
REST_FRAME = np.diag([1.0, -1.0, -1.0])
REST_FRAME.setflags(write=False)

J = TC_INDEX

# Nominal offsets (mm) of each joint from its parent, in the parent's frame, for the nominal
# 1.75 m subject; grouped so subject factors can scale them. (x right, y back, z down.)
_NOMINAL_OFFSETS: dict[str, tuple[str, tuple[float, float, float]]] = {
    "Spine": ("torso", (0.0, 0.0, -90.0)),
    "Spine1": ("torso", (0.0, 0.0, -100.0)),
    "Spine2": ("torso", (0.0, 0.0, -100.0)),
    "Spine3": ("torso", (0.0, 0.0, -100.0)),
    "Neck": ("torso", (0.0, 0.0, -150.0)),
    "Head": ("neck", (0.0, 0.0, -110.0)),
    "RightShoulder": ("torso", (25.0, 0.0, -110.0)),
    "RightArm": ("shoulder", (150.0, 0.0, 0.0)),
    "RightForeArm": ("upper_arm", (290.0, 0.0, 0.0)),
    "RightHand": ("lower_arm", (250.0, 0.0, 0.0)),
    "LeftShoulder": ("torso", (-25.0, 0.0, -110.0)),
    "LeftArm": ("shoulder", (-150.0, 0.0, 0.0)),
    "LeftForeArm": ("upper_arm", (-290.0, 0.0, 0.0)),
    "LeftHand": ("lower_arm", (-250.0, 0.0, 0.0)),
    "RightUpLeg": ("hip", (90.0, 0.0, 70.0)),
    "RightLeg": ("thigh", (0.0, 0.0, 420.0)),
    "RightFoot": ("shin", (0.0, 0.0, 405.0)),
    "LeftUpLeg": ("hip", (-90.0, 0.0, 70.0)),
    "LeftLeg": ("thigh", (0.0, 0.0, 420.0)),
    "LeftFoot": ("shin", (0.0, 0.0, 405.0)),
}
#: Height of the ankle joint above the sole (mm, nominal subject).
ANKLE_HEIGHT = 75.0


@dataclass(frozen=True)
class Subject:
    """One synthetic performer.

    ``scale`` multiplies every length; the ``*_ratio`` factors vary proportions on top of it;
    ``width`` multiplies body radii (and the lateral spacing of hips and shoulders, by its square
    root). ``gait`` are the subject's walking-style factors (stride, arm swing, speed).
    """

    index: int
    scale: float
    torso_ratio: float
    arm_ratio: float
    leg_ratio: float
    width: float
    stride: float
    arm_swing: float
    speed: float
    seed: int = field(default=0, repr=False)

    @property
    def name(self) -> str:
        """``"S{index}"``, e.g. ``"S1"``: the subject's name in the TotalCapture layout."""
        return f"S{self.index}"

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields (``seed`` included) plus ``name`` and ``height_mm`` (the
        approximate standing height, mm, 1 decimal). No ``from_dict``: drop ``name`` and
        ``height_mm`` and ``Subject(**d)`` rebuilds it."""
        d = asdict(self)
        d["name"] = self.name
        d["height_mm"] = round(float(standing_height(self)), 1)
        return d

    # group factors -----------------------------------------------------------------
    def group_factor(self, group: str) -> np.ndarray:
        """(3,) per-axis scale of an offset group."""
        s = self.scale
        lat = np.sqrt(self.width)
        if group in ("torso", "neck"):
            return np.array([s, s, s * self.torso_ratio])
        if group == "shoulder":
            return np.array([s * lat, s, s])
        if group in ("upper_arm", "lower_arm"):
            return np.full(3, s * self.arm_ratio)
        if group == "hip":
            return np.array([s * lat, s, s])
        if group in ("thigh", "shin"):
            return np.full(3, s * self.leg_ratio)
        raise UnknownKeyError(group)


def _subject_rng(seed: int, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0x5B1EC7, int(index)]))


def make_subjects(seed: int = 0, indices=(1, 2, 3, 4, 5)) -> dict[int, Subject]:
    """The subject table for a seed: ``{index: Subject}``, each drawn from its own stream so a
    subject does not depend on which others are requested.

    Heights span about 1.55-1.95 m and widths 0.85-1.3 of nominal; S4 and S5 are drawn the same
    way but are only used in test sequences ("unseen" subjects).
    """
    out = {}
    for i in indices:
        rng = _subject_rng(seed, i)
        out[int(i)] = Subject(
            index=int(i),
            scale=float(rng.uniform(0.9, 1.1)),
            torso_ratio=float(rng.uniform(0.94, 1.06)),
            arm_ratio=float(rng.uniform(0.93, 1.07)),
            leg_ratio=float(rng.uniform(0.94, 1.06)),
            width=float(rng.uniform(0.85, 1.3)),
            stride=float(rng.uniform(0.9, 1.1)),
            arm_swing=float(rng.uniform(0.6, 1.4)),
            speed=float(rng.uniform(0.85, 1.15)),
            seed=int(seed),
        )
    return out


def joint_offsets(subject: Subject) -> np.ndarray:
    """(21, 3) offset of each joint from its parent in the parent's frame (mm); row 0 is zero."""
    off = np.zeros((NUM_JOINTS, 3))
    for name, (group, v) in _NOMINAL_OFFSETS.items():
        off[J[name]] = np.asarray(v) * subject.group_factor(group)
    return off


def ankle_height(subject: Subject) -> float:
    return ANKLE_HEIGHT * subject.scale


def standing_height(subject: Subject) -> float:
    """Approximate standing height (sole to top of head) in mm."""
    off = joint_offsets(subject)
    legs = off[J["RightUpLeg"], 2] + off[J["RightLeg"], 2] + off[J["RightFoot"], 2]
    up = -sum(off[J[n], 2] for n in ("Spine", "Spine1", "Spine2", "Spine3", "Neck", "Head"))
    return ankle_height(subject) + legs + up + 160.0 * subject.scale


def forward_kinematics(
    subject: Subject, root_pos: np.ndarray, root_rot: np.ndarray, local_rots: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Global joint positions and orientations.

    root_pos : (N, 3) Hips position, world mm. root_rot : (N, 3, 3) Hips frame to world.
    local_rots : (N, 21, 3, 3) rotation of each joint's frame relative to its parent's
    (entry 0 ignored). Returns ``(positions (N, 21, 3) mm, rotations (N, 21, 3, 3))`` with
    rotations joint-local to world and ``p_child = p_parent + R_parent @ offset_child``.
    """
    off = joint_offsets(subject)
    n = root_pos.shape[0]
    pos = np.empty((n, NUM_JOINTS, 3))
    rot = np.empty((n, NUM_JOINTS, 3, 3))
    pos[:, 0] = root_pos
    rot[:, 0] = root_rot
    for j in range(1, NUM_JOINTS):
        p = TC_PARENTS[j]
        pos[:, j] = pos[:, p] + rot[:, p] @ off[j]
        rot[:, j] = rot[:, p] @ local_rots[:, j]
    return pos, rot


# --- the capsule body -------------------------------------------------------------------------
# (name, joint_a, offset_a, joint_b, offset_b, radius_a, radius_b); offsets in the joint's own
# frame in units of the nominal subject (scaled per subject), radii nominal mm (times width).
# joint_b None: the second end is joint_a + offset_b (a capsule fixed in one joint's frame).
_CAPSULES = [
    ("pelvis", "Hips", (-85, 5, 15), None, (85, 5, 15), 105, 105),
    ("abdomen_r", "Hips", (60, 10, -20), "Spine2", (65, 5, 0), 100, 100),
    ("abdomen_l", "Hips", (-60, 10, -20), "Spine2", (-65, 5, 0), 100, 100),
    ("chest_r", "Spine2", (62, 0, 0), "Spine3", (70, 0, -70), 105, 100),
    ("chest_l", "Spine2", (-62, 0, 0), "Spine3", (-70, 0, -70), 105, 100),
    ("shoulders", "Spine3", (-125, 10, -95), None, (125, 10, -95), 70, 70),
    ("neck", "Neck", (0, 0, 20), "Head", (0, 0, 0), 55, 50),
    ("head", "Head", (0, -15, -55), None, (0, -5, -105), 92, 88),
    ("r_upper_arm", "RightArm", (0, 0, 0), "RightForeArm", (0, 0, 0), 55, 44),
    ("r_forearm", "RightForeArm", (0, 0, 0), "RightHand", (0, 0, 0), 42, 32),
    ("r_hand", "RightHand", (0, 0, 0), None, (85, 0, 0), 38, 32),
    ("l_upper_arm", "LeftArm", (0, 0, 0), "LeftForeArm", (0, 0, 0), 55, 44),
    ("l_forearm", "LeftForeArm", (0, 0, 0), "LeftHand", (0, 0, 0), 42, 32),
    ("l_hand", "LeftHand", (0, 0, 0), None, (-85, 0, 0), 38, 32),
    ("r_thigh", "RightUpLeg", (0, 0, 0), "RightLeg", (0, 0, 0), 85, 58),
    ("r_shin", "RightLeg", (0, 0, 0), "RightFoot", (0, 0, 0), 56, 42),
    ("r_foot", "RightFoot", (0, 25, 35), None, (0, -150, 55), 45, 38),
    ("l_thigh", "LeftUpLeg", (0, 0, 0), "LeftLeg", (0, 0, 0), 85, 58),
    ("l_shin", "LeftLeg", (0, 0, 0), "LeftFoot", (0, 0, 0), 56, 42),
    ("l_foot", "LeftFoot", (0, 25, 35), None, (0, -150, 55), 45, 38),
]
CAPSULE_NAMES: tuple[str, ...] = tuple(c[0] for c in _CAPSULES)


def capsules(subject: Subject, pos: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World capsules of the body for every frame.

    pos : (N, 21, 3) mm; rot : (N, 21, 3, 3). Returns ``(a, b, r)``: endpoints (N, C, 3) mm and
    radii (C, 2) mm (at a and at b). Offsets scale with the subject's size, radii with its width.
    """
    s = subject.scale
    w = subject.width
    lat = np.sqrt(w)
    n = pos.shape[0]
    c = len(_CAPSULES)
    a = np.empty((n, c, 3))
    b = np.empty((n, c, 3))
    r = np.empty((c, 2))
    for i, (_, ja, oa, jb, ob, ra, rb) in enumerate(_CAPSULES):
        ia = J[ja]
        sa = np.array([s * lat, s, s]) * np.asarray(oa, dtype=float)
        a[:, i] = pos[:, ia] + rot[:, ia] @ sa
        if jb is None:
            sb = np.array([s * lat, s, s]) * np.asarray(ob, dtype=float)
            b[:, i] = pos[:, ia] + rot[:, ia] @ sb
        else:
            ib = J[jb]
            sb = np.array([s * lat, s, s]) * np.asarray(ob, dtype=float)
            b[:, i] = pos[:, ib] + rot[:, ib] @ sb
        r[i] = (ra * s * w, rb * s * w)
    return a, b, r


def sole_points(subject: Subject, pos: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """(N, 4, 3) heel and toe points of both feet at sole level (for ground contact), mm."""
    s = subject.scale
    h = ankle_height(subject)
    pts = []
    for foot in ("RightFoot", "LeftFoot"):
        j = J[foot]
        for local in ((0.0, 45.0 * s, h), (0.0, -160.0 * s, h)):
            pts.append(pos[:, j] + rot[:, j] @ np.asarray(local))
    return np.stack(pts, axis=1)


# --- IMU mounting points ------------------------------------------------------------------------
# Sensor position in its joint's frame, as (fraction of the joint->child offset, extra offset in
# nominal mm): outside of the limb, front of thigh / shin, top of the foot, back of the pelvis.
_MOUNTS = {
    "Head": ("Head", None, 0.0, (0, -80, -70)),
    "Sternum": ("Spine3", None, 0.0, (0, -105, -40)),
    "Pelvis": ("Hips", None, 0.0, (0, 110, -30)),
    "L_UpArm": ("LeftArm", "LeftForeArm", 0.5, (0, 0, -50)),
    "R_UpArm": ("RightArm", "RightForeArm", 0.5, (0, 0, -50)),
    "L_LowArm": ("LeftForeArm", "LeftHand", 0.6, (0, 0, -40)),
    "R_LowArm": ("RightForeArm", "RightHand", 0.6, (0, 0, -40)),
    "L_UpLeg": ("LeftUpLeg", "LeftLeg", 0.45, (0, -85, 0)),
    "R_UpLeg": ("RightUpLeg", "RightLeg", 0.45, (0, -85, 0)),
    "L_LowLeg": ("LeftLeg", "LeftFoot", 0.35, (0, -55, 0)),
    "R_LowLeg": ("RightLeg", "RightFoot", 0.35, (0, -55, 0)),
    "L_Foot": ("LeftFoot", None, 0.0, (0, -70, 0)),
    "R_Foot": ("RightFoot", None, 0.0, (0, -70, 0)),
}


def sensor_mounts(subject: Subject) -> np.ndarray:
    """(13, 3) position of each IMU (``skeleton.IMU_NAMES`` order) in its joint's frame, mm."""
    off = joint_offsets(subject)
    out = np.zeros((len(IMU_NAMES), 3))
    for i, name in enumerate(IMU_NAMES):
        joint, child, frac, extra = _MOUNTS[name]
        assert J[joint] == IMU_JOINT[i]
        v = np.asarray(extra, dtype=float) * subject.scale * np.array([1.0, np.sqrt(subject.width), 1.0])
        if child is not None:
            v = v + frac * off[J[child]]
        out[i] = v
    return out


def name_hash(name: str) -> int:
    """Stable 32-bit hash of a string (for seeding; Python's ``hash`` is salted)."""
    return zlib.crc32(name.encode("utf-8")) & 0xFFFFFFFF
