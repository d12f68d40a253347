"""Smooth, varied, seeded motion for the synthetic performers.

A sequence is described by joint-angle *channels* (radians, one value per frame), built from
smoothed noise, scheduled events (crouch, reach, gestures, range-of-motion exercises) and a gait
driven by a steered walking path across the capture area. The channels become local joint
rotations in the Vicon bone-frame convention (see :mod:`deepfuse.synth.body`); the root height
comes from keeping the soles on the floor: a soft minimum of the four sole points (12 mm scale)
is lifted to height 0 (the lift then smoothed over a few frames), which leaves the lowest sole
up to ~17 mm above the floor (12 ln 4 = 16.6 mm with both feet flat).

The sequence kind is taken from its name (``rom*``, ``walking*``, ``freestyle*``, ``acting*``);
anything else is treated like ``freestyle``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..errors import ArgumentError
from ..skeleton import TC_INDEX
from . import body as _body
from ._rot import rx, ry, rz

__all__ = ["Motion", "generate_motion", "sequence_kind", "FPS"]

#: Frame rate of the generated motion, Hz (TotalCapture's).
FPS = 60.0
J = TC_INDEX
D = math.pi / 180.0

#: Half side of the region walking targets are drawn from (mm); the body reaches a bit further.
AREA_HALF = 2000.0
#: Share of walking targets drawn out to the edge of the capture area, and how far (x AREA_HALF,
#: per axis): there the body leaves some cameras' views (feet below the image of a near camera, a
#: raised hand above it), so a good share of frames is partial, as in a real studio.
EDGE_TARGET_P = 0.55
EDGE_TARGET_REACH = 1.4
#: No walking target lies further than this from the centre of the area (mm).
EDGE_TARGET_RADIUS = 2700.0
#: Radius of the disc the walking/freestyle/acting start positions are drawn from, uniformly by area
#: (mm): out to the edge of the capture area, so that short clips have partial frames too, but
#: clear of the cameras (which stand further out, in the corners' directions as well).
START_RADIUS = 2700.0


@dataclass
class Motion:
    """One generated sequence in the canonical world (z up, mm).

    positions : (N, 21, 3) joint positions; rotations : (N, 21, 3, 3) joint-local to world;
    root_yaw : (N,) heading (rad, facing direction ``(-sin, cos, 0)``); speed : (N,) m/s.
    """

    positions: np.ndarray
    rotations: np.ndarray
    root_yaw: np.ndarray
    speed: np.ndarray
    kind: str

    @property
    def num_frames(self) -> int:
        """N: frames of the sequence (rows of :attr:`positions`)."""
        return self.positions.shape[0]

    @property
    def quaternions(self) -> np.ndarray:
        """(N, 21, 4) w-first joint-local-to-world orientations (sign-continuous in time)."""
        from ._rot import make_continuous, matrix_to_quat

        return make_continuous(matrix_to_quat(self.rotations), axis=0)


def sequence_kind(name: str) -> str:
    """``rom``, ``walking``, ``acting`` or ``freestyle`` from a sequence name (case-insensitive)."""
    low = name.lower()
    for kind in ("rom", "walking", "acting", "freestyle"):
        if low.startswith(kind):
            return kind
    return "freestyle"


# --- signal building blocks ----------------------------------------------------------------------
def smooth_noise(rng: np.random.Generator, n: int, timescale_s: float) -> np.ndarray:
    """(n,) Gaussian-filtered white noise of unit standard deviation; ``timescale_s`` is the
    filter's sigma in seconds (the signal is infinitely differentiable)."""
    sigma = max(timescale_s * FPS, 0.5)
    pad = int(4 * sigma) + 1
    w = rng.standard_normal(n + 2 * pad)
    s = gaussian_filter1d(w, sigma, mode="reflect")[pad : pad + n]
    return s * math.sqrt(2.0 * math.sqrt(math.pi) * sigma)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (6 * x - 15) + 10)


def window(t: np.ndarray, t0: float, t1: float, ramp: float) -> np.ndarray:
    """Smooth 0 -> 1 -> 0 window: rises over ``[t0, t0+ramp]``, falls over ``[t1-ramp, t1]``."""
    ramp = max(min(ramp, 0.5 * (t1 - t0)), 1e-3)
    return _smoothstep((t - t0) / ramp) * _smoothstep((t1 - t) / ramp)


def schedule(rng, duration: float, rate: float, dur_range: tuple[float, float], gap: float = 0.5, start: float = 0.3):
    """Non-overlapping random events: list of ``(t0, t1)`` seconds, about ``rate`` per second."""
    out = []
    t = start + rng.exponential(1.0 / rate) if rate > 0 else duration
    while t < duration - 0.5:
        d = rng.uniform(*dur_range)
        t1 = min(t + d, duration)
        out.append((t, t1))
        t = t1 + gap + rng.exponential(1.0 / rate)
    return out


CHANNELS = (
    "lean", "proll", "pyaw", "bend", "side", "twist", "nod", "tilt", "turn",
    "clav_r", "clav_l", "flex_r", "abd_r", "atw_r", "elb_r", "wri_r",
    "flex_l", "abd_l", "atw_l", "elb_l", "wri_l",
    "hip_r", "habd_r", "htw_r", "knee_r", "ank_r", "hip_l", "habd_l", "htw_l", "knee_l", "ank_l",
)  # fmt: skip


class _Channels(dict):
    def __init__(self, n: int):
        super().__init__({c: np.zeros(n) for c in CHANNELS})
        self.n = n

    def add(self, **kw):
        for k, v in kw.items():
            self[k] += v


# --- arm / body poses used by events (degrees; missing channels are 0) ---------------------------
def _gesture_pose(rng, kind: str) -> dict[str, float]:
    side = "r" if rng.random() < 0.6 else "l"
    o = "l" if side == "r" else "r"
    u = rng.uniform
    if kind == "reach":
        return {
            f"flex_{side}": u(40, 165),
            f"abd_{side}": u(-10, 70),
            f"elb_{side}": u(-5, 25),
            "bend": u(0, 25),
            "turn": u(-20, 20),
        }
    if kind == "both_up":
        return {
            "flex_r": u(120, 175),
            "flex_l": u(120, 175),
            "abd_r": u(0, 40),
            "abd_l": u(0, 40),
            "elb_r": u(0, 30),
            "elb_l": u(0, 30),
            "nod": -15,
        }
    if kind == "t_pose":
        return {"abd_r": u(75, 95), "abd_l": u(75, 95), "elb_r": u(0, 10), "elb_l": u(0, 10)}
    if kind == "hand_head":
        return {
            f"flex_{side}": u(60, 100),
            f"abd_{side}": u(40, 80),
            f"elb_{side}": u(110, 140),
            f"atw_{side}": u(-30, 10),
            "nod": u(-5, 20),
        }
    if kind == "hips":
        return {
            "abd_r": u(35, 50),
            "abd_l": u(35, 50),
            "elb_r": u(80, 110),
            "elb_l": u(80, 110),
            "flex_r": -10,
            "flex_l": -10,
        }
    if kind == "point":
        return {
            f"flex_{side}": u(70, 110),
            f"abd_{side}": u(0, 60),
            f"elb_{side}": 0.0,
            "turn": u(-35, 35),
            f"flex_{o}": 5,
        }
    if kind == "wave":
        return {f"flex_{side}": u(20, 60), f"abd_{side}": u(90, 130), f"elb_{side}": u(40, 70)}
    if kind == "bend":
        return {"bend": u(35, 70), "lean": u(15, 35), "flex_r": u(40, 80), "flex_l": u(40, 80), "nod": u(10, 30)}
    if kind == "side_bend":
        return {"side": rng.choice([-1, 1]) * u(15, 30), "abd_r": u(10, 60), "abd_l": u(10, 60)}
    if kind == "twist":
        return {
            "twist": rng.choice([-1, 1]) * u(25, 45),
            "turn": rng.choice([-1, 1]) * u(0, 30),
            "elb_r": 60,
            "elb_l": 60,
            "flex_r": 30,
            "flex_l": 30,
        }
    if kind == "crouch":
        c = u(0.45, 1.0)
        return {"crouch": c, "flex_r": u(20, 70) * c, "flex_l": u(20, 70) * c, "nod": 10 * c}
    if kind == "lunge":
        return {
            f"hip_{side}": u(50, 75),
            f"knee_{side}": u(60, 85),
            f"hip_{o}": -10,
            f"knee_{o}": u(20, 40),
            "lean": u(5, 20),
        }
    if kind == "leg_raise":
        return {f"hip_{side}": u(40, 80), f"knee_{side}": u(0, 60), "lean": -5, "abd_r": 30, "abd_l": 30}
    raise KeyError(kind)


def _apply_event(ch: _Channels, crouch: np.ndarray, env: np.ndarray, pose: dict[str, float]) -> None:
    for k, v in pose.items():
        if k == "crouch":
            crouch += env * v
        else:
            ch[k] += env * (v * D)


def _wave(ch: _Channels, t: np.ndarray, env: np.ndarray, pose: dict[str, float], rng) -> None:
    side = "r" if "abd_r" in pose and pose.get("abd_r", 0) > 80 else "l"
    f = rng.uniform(1.2, 2.2)
    ch[f"elb_{side}"] += env * 30 * D * np.sin(2 * math.pi * f * t)


# --- range of motion -------------------------------------------------------------------------------
_ROM_EXERCISES = (
    "arms_forward", "arms_side", "arm_circles", "elbows", "trunk_bend", "trunk_side", "trunk_twist",
    "squat", "leg_forward_r", "leg_forward_l", "leg_side_r", "leg_side_l", "head", "turn_around",
    "knee_raise",
)  # fmt: skip


def _rom(ch: _Channels, crouch: np.ndarray, turn_extra: np.ndarray, t: np.ndarray, rng) -> None:
    dur = t[-1] + 1.0 / FPS if t.size else 0.0
    order = list(rng.permutation(len(_ROM_EXERCISES)))
    t0 = 0.4
    k = 0
    while t0 < dur - 1.0:
        ex = _ROM_EXERCISES[order[k % len(order)]]
        k += 1
        d = rng.uniform(2.2, 3.6)
        t1 = min(t0 + d, dur)
        u = np.clip((t - t0) / max(t1 - t0, 1e-3), 0, 1)
        inside = (t >= t0) & (t <= t1)
        reps = 1 if ex in ("squat", "turn_around", "trunk_bend") else 2
        e = np.where(inside, np.sin(math.pi * reps * u) ** 2, 0.0)
        s = np.where(inside, np.sin(2 * math.pi * reps * u), 0.0)  # signed, for side-to-side
        a = rng.uniform(0.8, 1.1)
        if ex == "arms_forward":
            ch.add(flex_r=e * 160 * D * a, flex_l=e * 160 * D * a)
        elif ex == "arms_side":
            ch.add(abd_r=e * 85 * D * a, abd_l=e * 85 * D * a)
        elif ex == "arm_circles":
            w = window(t, t0, t1, 0.5)
            ph = 2 * math.pi * 1.0 * (t - t0)
            ch.add(abd_r=w * 75 * D, abd_l=w * 75 * D, flex_r=w * 25 * D * np.sin(ph), flex_l=w * 25 * D * np.sin(ph))
        elif ex == "elbows":
            ch.add(elb_r=e * 130 * D, elb_l=e * 130 * D, flex_r=e * 20 * D, flex_l=e * 20 * D)
        elif ex == "trunk_bend":
            ch.add(bend=e * 55 * D * a, lean=e * 40 * D, flex_r=e * 60 * D, flex_l=e * 60 * D)
        elif ex == "trunk_side":
            ch.add(side=s * 25 * D * a)
        elif ex == "trunk_twist":
            ch.add(twist=s * 40 * D * a, elb_r=window(t, t0, t1, 0.4) * 80 * D, elb_l=window(t, t0, t1, 0.4) * 80 * D)
        elif ex == "squat":
            crouch += e * a
            ch.add(flex_r=e * 80 * D, flex_l=e * 80 * D)
        elif ex in ("leg_forward_r", "leg_forward_l"):
            sd = ex[-1]
            ch[f"hip_{sd}"] += e * 60 * D * a
            ch.add(abd_r=e * 25 * D, abd_l=e * 25 * D)
        elif ex in ("leg_side_r", "leg_side_l"):
            sd = ex[-1]
            ch[f"habd_{sd}"] += e * 35 * D * a
            ch.add(abd_r=e * 30 * D, abd_l=e * 30 * D)
        elif ex == "knee_raise":
            ch.add(hip_r=np.maximum(s, 0) * 90 * D, knee_r=np.maximum(s, 0) * 95 * D)
            ch.add(hip_l=np.maximum(-s, 0) * 90 * D, knee_l=np.maximum(-s, 0) * 95 * D)
        elif ex == "head":
            ch.add(turn=s * 60 * D, nod=np.where(inside, np.sin(4 * math.pi * u), 0) * 25 * D)
        elif ex == "turn_around":
            # a full turn in place; u stays 1 after the segment, so the +-2 pi offset persists
            turn_extra += _smoothstep(u) * 2 * math.pi * (1 if rng.random() < 0.5 else -1)
        t0 = t1 + rng.uniform(0.2, 0.6)


# --- the walking path -------------------------------------------------------------------------------
def _steer_path(rng, n: int, walk: np.ndarray, v_walk: np.ndarray, start_xy, start_yaw, area: float, stand_turn: float):
    """Steer a unicycle through random targets. Returns ``(xy (n, 2) mm, yaw (n,), speed (n,) m/s)``."""
    dt = 1.0 / FPS
    xy = np.empty((n, 2))
    yaw = np.empty(n)
    speed = np.empty(n)
    p = np.array(start_xy, dtype=float)
    psi = float(start_yaw)
    v = 0.0

    def new_target():
        # mostly inside the area; sometimes out to the edge so the body leaves some views
        lim = area * (EDGE_TARGET_REACH if rng.random() < EDGE_TARGET_P else 0.85)
        xy = rng.uniform(-lim, lim, 2)
        r = float(np.hypot(*xy))  # never into a corner next to a camera (the cameras stand on a ~4.5 m ring)
        return xy * (EDGE_TARGET_RADIUS / r) if r > EDGE_TARGET_RADIUS else xy

    target = new_target()
    stand_heading = psi
    next_heading_change = rng.uniform(1.0, 3.0)
    for i in range(n):
        d = target - p
        dist = float(np.hypot(*d))
        if dist < 350.0:
            target = new_target()
            d = target - p
            dist = float(np.hypot(*d))
        if walk[i] > 0.05:
            psi_des = math.atan2(-d[0], d[1])
        else:
            next_heading_change -= dt
            if next_heading_change <= 0:
                stand_heading = psi + rng.uniform(-stand_turn, stand_turn)
                next_heading_change = rng.uniform(1.5, 4.0)
            psi_des = stand_heading
        err = math.remainder(psi_des - psi, 2 * math.pi)
        wmax = (100.0 if walk[i] > 0.05 else 120.0) * D
        omega = max(-wmax, min(wmax, 3.0 * err))
        psi += omega * dt
        v_cmd = walk[i] * v_walk[i] * (0.35 + 0.65 * math.cos(0.5 * err) ** 2)
        dv = max(-1.5 * dt, min(1.5 * dt, v_cmd - v))
        v += dv
        # soft wall: beyond the area edge, bleed speed (the steering turns back toward a target)
        r = float(np.max(np.abs(p)))
        if r > area * (EDGE_TARGET_REACH + 0.1):
            v *= 0.97
        p = p + 1000.0 * v * dt * np.array([-math.sin(psi), math.cos(psi)])
        xy[i] = p
        yaw[i] = psi
        speed[i] = v
    return xy, yaw, speed


# --- assembling a sequence ----------------------------------------------------------------------------
def generate_motion(subject: _body.Subject, name: str, num_frames: int, rng: np.random.Generator) -> Motion:
    """Generate ``num_frames`` frames (60 Hz) of motion for ``subject`` in sequence ``name``.

    Fully determined by ``rng``'s state. Returns a :class:`Motion` in the canonical world.
    """
    n = int(num_frames)
    if n < 1:
        raise ArgumentError(f"num_frames must be >= 1, got {num_frames}")
    kind = sequence_kind(name)
    t = np.arange(n) / FPS
    ch = _Channels(n)
    crouch = np.zeros(n)
    turn_extra = np.zeros(n)
    _base_pose(ch, kind, rng)
    walk, v_walk, events, stand_turn = _activity(ch, crouch, turn_extra, kind, subject, t, rng)
    crouch = _gestures(ch, crouch, kind, events, walk, t, rng)
    xy, yaw, speed = _path(kind, walk, v_walk, stand_turn, turn_extra, rng)
    _gait(ch, subject, speed, rng)
    _squat_and_girdle(ch, crouch)
    pos, rot = _pose(subject, ch, xy, yaw)
    return Motion(pos, rot, yaw, speed, kind)


def _base_pose(ch: _Channels, kind: str, rng: np.random.Generator) -> None:
    """Relaxed base pose and idle sway (amplitude by sequence kind)."""
    n = ch.n
    ch.add(abd_r=np.full(n, 8 * D), abd_l=np.full(n, 8 * D), elb_r=np.full(n, 12 * D), elb_l=np.full(n, 12 * D))
    ch.add(flex_r=np.full(n, 3 * D), flex_l=np.full(n, 3 * D), knee_r=np.full(n, 3 * D), knee_l=np.full(n, 3 * D))
    amp = {"rom": 0.5, "walking": 0.7, "freestyle": 1.2, "acting": 1.0}[kind]
    for c, a, ts in (
        ("bend", 5, 1.5), ("side", 3, 1.5), ("twist", 5, 1.2), ("nod", 8, 0.9), ("turn", 20, 1.0),
        ("tilt", 4, 1.0), ("flex_r", 8, 0.8), ("flex_l", 8, 0.8), ("abd_r", 4, 0.8), ("abd_l", 4, 0.8),
        ("elb_r", 10, 0.7), ("elb_l", 10, 0.7), ("atw_r", 10, 1.0), ("atw_l", 10, 1.0),
        ("wri_r", 10, 0.6), ("wri_l", 10, 0.6), ("lean", 2, 1.5),
    ):  # fmt: skip
        ch[c] += amp * a * D * smooth_noise(rng, n, ts)


def _walk_bouts(
    rng: np.random.Generator, t: np.ndarray, first: tuple, length: tuple, pause: tuple, ramp: float
) -> np.ndarray:
    """Walking amount (0..1 before clipping) of alternating walk bouts and pauses (seconds)."""
    dur = t.size / FPS
    walk = np.zeros(t.size)
    tt = rng.uniform(*first)
    while tt < dur:
        d = rng.uniform(*length)
        walk += window(t, tt, tt + d, ramp)
        tt += d + rng.uniform(*pause)
    return walk


def _activity(ch: _Channels, crouch: np.ndarray, turn_extra: np.ndarray, kind: str, subject: _body.Subject,
              t: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, list, float]:  # fmt: skip
    """Walking amount over time, walking speed (m/s), gesture events (name, rate per second) and
    the turn allowed while standing (rad), by sequence kind."""
    n = t.size
    dur = n / FPS
    if kind == "walking":
        walk = np.ones(n)
        for t0, t1 in schedule(rng, dur, 0.06, (1.0, 2.5), start=3.0):
            walk -= window(t, t0, t1, 0.6)
        v_walk = 1.25 * subject.speed * (1 + 0.12 * smooth_noise(rng, n, 2.0))
        events = [("reach", 0.02), ("point", 0.02), ("wave", 0.01)]
        stand_turn = math.pi
    elif kind == "freestyle":
        walk = _walk_bouts(rng, t, (0.0, 1.0), (2.0, 5.0), (1.5, 4.0), 0.7)
        v_walk = (1.2 + 0.35 * smooth_noise(rng, n, 1.5)) * subject.speed
        v_walk = np.clip(v_walk, 0.5, 2.0)
        events = [("crouch", 0.08), ("reach", 0.1), ("both_up", 0.04), ("bend", 0.05), ("twist", 0.04),
                  ("lunge", 0.04), ("leg_raise", 0.03), ("side_bend", 0.03), ("wave", 0.03), ("t_pose", 0.02)]  # fmt: skip
        stand_turn = math.pi
    elif kind == "acting":
        walk = _walk_bouts(rng, t, (0.5, 2.0), (1.5, 4.0), (2.0, 5.0), 0.8)
        v_walk = np.clip((0.8 + 0.2 * smooth_noise(rng, n, 2.0)) * subject.speed, 0.4, 1.3)
        events = [("hand_head", 0.05), ("point", 0.07), ("wave", 0.05), ("hips", 0.04), ("crouch", 0.05),
                  ("reach", 0.06), ("bend", 0.03), ("twist", 0.03), ("both_up", 0.02)]  # fmt: skip
        stand_turn = 0.6 * math.pi
    else:  # rom
        walk = np.zeros(n)
        v_walk = np.zeros(n)
        events = []
        stand_turn = 0.0
        _rom(ch, crouch, turn_extra, t, rng)
    return np.clip(walk, 0.0, 1.0), v_walk, events, stand_turn


def _gestures(ch: _Channels, crouch: np.ndarray, kind: str, events: list, walk: np.ndarray, t: np.ndarray,
              rng: np.random.Generator) -> np.ndarray:  # fmt: skip
    """Schedule and apply the gesture events; returns the crouch amount (0..1)."""
    dur = t.size / FPS
    for ev, rate in events:
        for t0, t1 in schedule(rng, dur, rate, (1.2, 3.5), gap=0.3, start=rng.uniform(0.2, 2.0)):
            env = window(t, t0, t1, min(0.7, 0.3 * (t1 - t0)))
            pose = _gesture_pose(rng, ev)
            # arm/trunk gestures only while (mostly) standing; crouch/lunge/leg raise never while walking
            if ev in ("crouch", "lunge", "leg_raise", "bend"):
                env = env * (1.0 - walk)
            elif kind != "acting":
                env = env * (1.0 - 0.6 * walk)
            _apply_event(ch, crouch, env, pose)
            if ev == "wave":
                _wave(ch, t, env, pose, rng)
    return np.clip(crouch, 0.0, 1.0)


def _path(kind: str, walk: np.ndarray, v_walk: np.ndarray, stand_turn: float, turn_extra: np.ndarray,
          rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """Root path: (n, 2) position mm, (n,) yaw rad, (n,) speed m/s (smoothed)."""
    n = walk.size
    if kind == "rom":
        start = rng.uniform(-400, 400, 2)
    else:
        u = rng.uniform(0.0, 1.0, 2)
        start = START_RADIUS * math.sqrt(u[0]) * np.array([math.cos(2 * math.pi * u[1]), math.sin(2 * math.pi * u[1])])
    start_yaw = rng.uniform(-math.pi, math.pi)
    xy, yaw, speed = _steer_path(rng, n, walk, v_walk, start, start_yaw, AREA_HALF, stand_turn)
    if kind == "rom":
        xy = xy + 150.0 * np.stack([smooth_noise(rng, n, 3.0), smooth_noise(rng, n, 3.0)], axis=1)
    yaw = np.unwrap(yaw) + turn_extra
    sig = 0.12 * FPS
    xy = gaussian_filter1d(xy, sig, axis=0, mode="nearest")
    yaw = gaussian_filter1d(yaw, sig, mode="nearest")
    speed = np.r_[0.0, np.hypot(*np.diff(xy, axis=0).T) * FPS / 1000.0] if n > 1 else np.zeros(1)
    speed = gaussian_filter1d(speed, 3, mode="nearest")
    return xy, yaw, speed


def _gait(ch: _Channels, subject: _body.Subject, speed: np.ndarray, rng: np.random.Generator) -> None:
    """Leg, arm-swing and pelvis channels of walking at ``speed`` (m/s)."""
    cycle_len = 1.35 * subject.stride * subject.scale * subject.leg_ratio  # m per gait cycle
    phase = 2 * math.pi * np.cumsum(speed / FPS) / cycle_len + rng.uniform(0, 2 * math.pi)
    g = np.clip(speed / 1.1, 0.0, 1.35)
    for sd, ph in (("r", phase), ("l", phase + math.pi)):
        ch[f"hip_{sd}"] += g * 24 * D * np.sin(ph) + g * 4 * D
        swing = ((1 + np.cos(ph - 0.35)) / 2) ** 4
        load = ((1 + np.cos(ph - 0.5 * math.pi - 0.7)) / 2) ** 6
        ch[f"knee_{sd}"] += g * (6 * D + 55 * D * swing + 12 * D * load)
        ch[f"ank_{sd}"] += g * (8 * D * np.sin(ph + 0.9))
        ch[f"flex_{sd}"] += -g * subject.arm_swing * 18 * D * np.sin(ph)
        ch[f"elb_{sd}"] += g * (12 * D + 10 * D * subject.arm_swing * (1 - np.sin(ph)) / 2)
    ch["pyaw"] += g * 6 * D * np.sin(phase)
    ch["twist"] += -g * 5 * D * np.sin(phase)
    ch["proll"] += g * 3 * D * np.sin(2 * phase)
    ch["lean"] += g * 5 * D
    ch["abd_r"] += g * 4 * D
    ch["abd_l"] += g * 4 * D


def _squat_and_girdle(ch: _Channels, crouch: np.ndarray) -> None:
    """The crouch (squat) channels, hips following the pelvis tilt, shoulders following the arms."""
    ch.add(lean=crouch * 35 * D, hip_r=crouch * 75 * D, hip_l=crouch * 75 * D, knee_r=crouch * 125 * D,
           knee_l=crouch * 125 * D, habd_r=crouch * 10 * D, habd_l=crouch * 10 * D, bend=crouch * 8 * D)  # fmt: skip
    # the pelvis tilt ("lean") bends at the hips: thighs keep their own pitch
    ch.add(hip_r=ch["lean"].copy(), hip_l=ch["lean"].copy())
    # shoulder girdle follows arm elevation
    for sd in ("r", "l"):
        elev = np.clip((ch[f"abd_{sd}"] + 0.5 * ch[f"flex_{sd}"]) / (math.pi / 2) - 0.6, 0, 1.2)
        ch[f"clav_{sd}"] += elev * 12 * D


def _pose(subject, ch: _Channels, xy: np.ndarray, yaw: np.ndarray):
    """Channels + path -> FK with the soles on the floor (the soft minimum of the sole points at
    height 0: the lowest sole is up to ~17 mm above it, see the module docstring)."""
    n = xy.shape[0]
    loc = np.broadcast_to(np.eye(3), (n, 21, 3, 3)).copy()
    root_rot = rz(yaw) @ _body.REST_FRAME @ rx(-ch["lean"]) @ ry(ch["proll"]) @ rz(ch["pyaw"])
    for i, j in enumerate(("Spine", "Spine1", "Spine2", "Spine3")):
        w = (0.2, 0.25, 0.3, 0.25)[i]
        loc[:, J[j]] = rx(-w * ch["bend"]) @ ry(w * ch["side"]) @ rz(w * ch["twist"])
    loc[:, J["Neck"]] = rx(-0.5 * ch["nod"]) @ ry(0.5 * ch["tilt"]) @ rz(0.4 * ch["turn"])
    loc[:, J["Head"]] = rx(-0.5 * ch["nod"]) @ ry(0.5 * ch["tilt"]) @ rz(0.6 * ch["turn"])
    loc[:, J["RightShoulder"]] = ry(ch["clav_r"])
    loc[:, J["LeftShoulder"]] = ry(-ch["clav_l"])
    half = math.pi / 2
    loc[:, J["RightArm"]] = rx(ch["flex_r"]) @ ry(-(half - ch["abd_r"])) @ rx(ch["atw_r"])
    loc[:, J["LeftArm"]] = rx(ch["flex_l"]) @ ry(half - ch["abd_l"]) @ rx(-ch["atw_l"])
    loc[:, J["RightForeArm"]] = rz(-np.maximum(ch["elb_r"], 0))
    loc[:, J["LeftForeArm"]] = rz(np.maximum(ch["elb_l"], 0))
    loc[:, J["RightHand"]] = rz(-ch["wri_r"])
    loc[:, J["LeftHand"]] = rz(ch["wri_l"])
    for sd, side_sign, up, leg, foot in (
        ("r", 1.0, "RightUpLeg", "RightLeg", "RightFoot"),
        ("l", -1.0, "LeftUpLeg", "LeftLeg", "LeftFoot"),
    ):
        knee = np.maximum(ch[f"knee_{sd}"], 0)
        loc[:, J[up]] = rx(ch[f"hip_{sd}"]) @ ry(side_sign * ch[f"habd_{sd}"]) @ rz(side_sign * ch[f"htw_{sd}"])
        loc[:, J[leg]] = rx(-knee)
        # keep the sole roughly parallel to the floor, then add the ankle channel
        flat = ch["lean"] - ch[f"hip_{sd}"] + knee
        loc[:, J[foot]] = rx(flat + ch[f"ank_{sd}"])
    root = np.zeros((n, 3))
    root[:, :2] = xy
    pos, rot = _body.forward_kinematics(subject, root, root_rot, loc)
    soles = _body.sole_points(subject, pos, rot)[..., 2]  # (n, 4)
    tau = 12.0
    m = soles.min(axis=1, keepdims=True)
    soft_min = m[:, 0] - tau * np.log(np.sum(np.exp(-(soles - m) / tau), axis=1))
    lift = -soft_min
    if n > 2:
        lift = gaussian_filter1d(lift, 1.5, mode="nearest")
    pos[..., 2] += lift[:, None]
    return pos, rot
