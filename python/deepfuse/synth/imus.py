"""Virtual Xsens IMUs on the 13 TotalCapture sensor sites.

Frames and the calibration chain (docs/conventions.md, "IMUs"):

* ``q_bone_vicon(t)``: true orientation of the sensor's bone (= its joint's frame,
  ``skeleton.IMU_JOINT``), bone-local to the **Vicon** world (y up).
* ``q_bone_calib``: per-sensor wear offset, sensor-to-bone (random: sensors are strapped on
  at arbitrary angles).
* ``q_ref``: per-sensor alignment of the Xsens world (z up, arbitrary heading) to the Vicon
  world: ``q_ref = q_(canonical->vicon) ⊗ Rz(heading)`` with a shared heading plus a small
  per-sensor deviation.
* The sensor output is ``q_imu(t) = q_drift(t) ⊗ conj(q_ref) ⊗ q_bone_vicon(t) ⊗ q_bone_calib
  ⊗ q_noise(t)``: sensor to Xsens world, with a slow heading drift about the Xsens vertical and
  small correlated orientation noise, so that
  ``q_ref ⊗ q_imu ⊗ conj(q_bone_calib) ≈ q_bone_vicon`` within the noise and drift.
* Acceleration: specific force ``a - g`` of the sensor's mounting point in the *true* sensor
  frame, m/s^2, with gravity ``(0, 0, -9.81)`` in the Xsens world (a sensor at rest reads
  +9.81 along the Xsens up axis), plus white noise and a constant per-sensor bias.
* Gyro (optional output): angular velocity of the true sensor frame in sensor coordinates, rad/s.
* Magnetometer (optional output, the AuxFields files' last three columns): a constant Earth field
  :data:`EARTH_FIELD_XSENS` in the Xsens world, seen through the sensor's *reported* orientation,
  ``m(t) = R(q_imu(t))^T (EARTH_FIELD_XSENS + d(t)) + white noise``, with a slow per-sensor
  disturbance ``d(t)`` in the world frame (nearby iron, varying as the sensor moves). The reported
  orientation, not the true one: the Xsens filter takes its heading from this very magnetometer,
  so its world frame is the one in which the field it measures points north; its orientation
  noise and drift are errors with respect to the bones (the Vicon truth), not to the field.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..skeleton import IMU_JOINT, IMU_NAMES
from . import body as _body
from ._rot import (
    CANON_TO_VICON,
    Q_CANON_TO_VICON,
    make_continuous,
    matrix_to_quat,
    qconj,
    qmul,
    qmul_raw,
    quat_from_axis_angle,
    quat_from_rotvec,
    quat_to_matrix,
    random_rotation_quat,
)
from .motion import FPS, smooth_noise

__all__ = [
    "ImuNoise",
    "ImuCalibration",
    "ImuData",
    "make_calibration",
    "simulate_imus",
    "GRAVITY",
    "EARTH_FIELD_XSENS",
    "MAG_INCLINATION_DEG",
]

#: Gravity the virtual accelerometers measure, m/s^2.
GRAVITY = 9.81
NUM_IMUS = len(IMU_NAMES)

#: Inclination (dip) of the Earth's field, degrees below the horizontal: about 66.5 in the south
#: of England (Guildford, where TotalCapture was recorded).
MAG_INCLINATION_DEG = 66.5
#: The Earth's field in the Xsens world (x = magnetic north, y = west, z = up, the Xsens legacy
#: frame), in Xsens' arbitrary units: Xsens normalises the magnetometer to the field strength at
#: its calibration, so the undisturbed field has unit norm, horizontal ``cos(66.5 deg) = 0.399``
#: along +x and vertical ``sin(66.5 deg) = 0.917`` downward (-z).
EARTH_FIELD_XSENS = np.array(
    [math.cos(math.radians(MAG_INCLINATION_DEG)), 0.0, -math.sin(math.radians(MAG_INCLINATION_DEG))]
)


@dataclass(frozen=True)
class ImuNoise:
    """IMU error model. Angles in degrees, accelerations in m/s^2.

    orientation_deg : std of the (0.1 s correlated) orientation noise per axis.
    drift_deg : std of the slow heading drift (timescale ``drift_timescale_s``) about Xsens up.
    accel_std : white accelerometer noise. accel_bias : std of a constant per-sensor bias.
    gyro_std : white gyro noise (rad/s).
    mag_std : white magnetometer noise, per axis, in the field's units (the undisturbed field
        has unit norm: :data:`EARTH_FIELD_XSENS`). mag_disturbance : std per axis of the slow
        per-sensor field disturbance (world frame, timescale ``mag_disturbance_timescale_s``).
    """

    orientation_deg: float = 0.7
    drift_deg: float = 1.5
    drift_timescale_s: float = 8.0
    accel_std: float = 0.08
    accel_bias: float = 0.03
    gyro_std: float = 0.01
    mag_std: float = 0.005
    mag_disturbance: float = 0.02
    mag_disturbance_timescale_s: float = 2.0

    @classmethod
    def none(cls) -> ImuNoise:
        """No noise at all (every std 0; the timescales keep their defaults, 8 s and 2 s)."""
        return cls(0.0, 0.0, 8.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0)

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields (degrees, seconds, m/s^2, rad/s, field units as documented above);
        ``ImuNoise(**d)`` rebuilds an equal object (there is no ``from_dict``)."""
        return asdict(self)


@dataclass(frozen=True)
class ImuCalibration:
    """Per-sensor calibration quaternions, (13, 4) w-first.

    q_ref : Xsens world to Vicon world. q_bone_calib : sensor to bone.
    """

    q_ref: np.ndarray
    q_bone_calib: np.ndarray


@dataclass
class ImuData:
    """Simulated sensor streams for one sequence (``skeleton.IMU_NAMES`` order).

    q_imu : (N, 13, 4) w-first, sensor to Xsens world. acc : (N, 13, 3) m/s^2 sensor frame.
    gyro : (N, 13, 3) rad/s sensor frame. mag : (N, 13, 3) magnetometer, sensor frame, in the
    units of :data:`EARTH_FIELD_XSENS` (about unit norm). q_bone_true_vicon : (N, 13, 4) true bone
    orientations (bone to Vicon world). q_bone_true : the same in the canonical world.
    """

    q_imu: np.ndarray
    acc: np.ndarray
    gyro: np.ndarray
    q_bone_true: np.ndarray
    q_bone_true_vicon: np.ndarray
    calibration: ImuCalibration
    mag: np.ndarray


def make_calibration(rng: np.random.Generator) -> ImuCalibration:
    """Random wear offsets and world alignment for one capture session."""
    calib = random_rotation_quat(rng, NUM_IMUS)
    heading = rng.uniform(-math.pi, math.pi) + rng.normal(0.0, 3.0 * math.pi / 180.0, NUM_IMUS)
    q_head = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), heading)  # (13, 4) about Xsens/canonical up
    q_ref = qmul(Q_CANON_TO_VICON, q_head)
    return ImuCalibration(q_ref=q_ref, q_bone_calib=calib)


def _angular_velocity(q: np.ndarray) -> np.ndarray:
    """(N, ..., 4) unit quaternions (frame to world) -> (N, ..., 3) body-frame angular velocity, rad/s."""
    n = q.shape[0]
    if n < 2:
        return np.zeros(q.shape[:-1] + (3,))
    qc = make_continuous(q, axis=0)
    # second-order one-sided differences at the ends where there are enough frames
    dq = np.gradient(qc, 1.0 / FPS, axis=0, edge_order=2 if n >= 3 else 1)
    # omega_body = 2 * conj(q) ⊗ dq/dt (vector part)
    w = 2.0 * qmul_raw(qconj(qc), dq)
    return w[..., 1:]


def simulate_imus(
    subject: _body.Subject,
    positions: np.ndarray,
    rotations: np.ndarray,
    calibration: ImuCalibration,
    rng: np.random.Generator,
    noise: ImuNoise | None = None,
) -> ImuData:
    """Simulate the 13 sensors for one sequence.

    positions : (N, 21, 3) canonical mm; rotations : (N, 21, 3, 3) joint-local to canonical world.
    Returns :class:`ImuData`.
    """
    nz = noise if noise is not None else ImuNoise()
    n = positions.shape[0]
    joints = np.asarray(IMU_JOINT)
    R_bone = rotations[:, joints]  # (N, 13, 3, 3) bone -> canonical
    q_bone = make_continuous(matrix_to_quat(R_bone), axis=0)
    q_bone_v = qmul(Q_CANON_TO_VICON, q_bone)
    q_ref, q_cal = calibration.q_ref, calibration.q_bone_calib
    # true sensor -> Xsens world
    q_true = qmul(qmul(qconj(q_ref)[None], q_bone_v), q_cal[None])
    # heading drift about the Xsens up axis, slowly varying, zero at the start
    if nz.drift_deg > 0 and n > 1:
        drift = np.stack([smooth_noise(rng, n, nz.drift_timescale_s) for _ in range(NUM_IMUS)], axis=1)
        drift = (drift - drift[:1]) * (nz.drift_deg * math.pi / 180.0)
    else:
        drift = np.zeros((n, NUM_IMUS))
    q_drift = quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), drift)
    if nz.orientation_deg > 0:
        sig = 0.1 * FPS
        white = rng.standard_normal((n, NUM_IMUS, 3))
        corr = gaussian_filter1d(white, sig, axis=0, mode="reflect") * math.sqrt(2 * math.sqrt(math.pi) * sig)
        q_noise = quat_from_rotvec(corr * (nz.orientation_deg * math.pi / 180.0))
    else:
        q_noise = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), (n, NUM_IMUS, 4))
    q_imu = qmul(qmul(q_drift, q_true), q_noise)
    q_imu /= np.linalg.norm(q_imu, axis=-1, keepdims=True)
    q_imu = make_continuous(q_imu, axis=0)

    # accelerometer: sensor mounting point, canonical m
    mounts = _body.sensor_mounts(subject)  # (13, 3) mm in bone frame
    p = (positions[:, joints] + np.einsum("nbij,bj->nbi", R_bone, mounts)) / 1000.0
    if n >= 3:
        # second-order one-sided differences at the ends (edge_order=2): with the default first-order
        # ones the nested derivative reads half the acceleration at the first and last frame
        dt = 1.0 / FPS
        acc_world = np.gradient(np.gradient(p, dt, axis=0, edge_order=2), dt, axis=0, edge_order=2)
        acc_world = gaussian_filter1d(acc_world, 1.0, axis=0, mode="nearest")
    else:
        acc_world = np.zeros_like(p)
    # canonical world is z up like the Xsens world; only the heading differs
    g = np.array([0.0, 0.0, -GRAVITY])
    f_world = acc_world - g
    R_true = quat_to_matrix(q_true)  # sensor -> Xsens
    R_ref_xs = quat_to_matrix(qmul(qconj(Q_CANON_TO_VICON), q_ref))  # Xsens -> canonical (a heading rotation)
    f_xs = np.einsum("bji,nbj->nbi", R_ref_xs, f_world)  # canonical -> Xsens
    acc = np.einsum("nbji,nbj->nbi", R_true, f_xs)  # Xsens -> sensor
    if nz.accel_std > 0 or nz.accel_bias > 0:
        acc = acc + rng.normal(0.0, nz.accel_bias, (1, NUM_IMUS, 3)) + rng.normal(0.0, nz.accel_std, acc.shape)
    gyro = _angular_velocity(q_true)
    if nz.gyro_std > 0:
        gyro = gyro + rng.normal(0.0, nz.gyro_std, gyro.shape)
    mag = _magnetometer(q_imu, rng, nz)  # drawn last: the streams above do not depend on it
    return ImuData(
        q_imu=q_imu,
        acc=acc,
        gyro=gyro,
        q_bone_true=q_bone,
        q_bone_true_vicon=q_bone_v,
        calibration=calibration,
        mag=mag,
    )


def _magnetometer(q_imu: np.ndarray, rng: np.random.Generator, nz: ImuNoise) -> np.ndarray:
    """(N, 13, 4) reported orientations (sensor to Xsens world) -> (N, 13, 3) magnetometer in the
    sensor frame: ``R(q)^T (EARTH_FIELD_XSENS + d(t))`` plus white noise (module docstring)."""
    n = q_imu.shape[0]
    field = np.broadcast_to(EARTH_FIELD_XSENS, (n, NUM_IMUS, 3))
    if nz.mag_disturbance > 0:
        d = np.stack(
            [np.stack([smooth_noise(rng, n, nz.mag_disturbance_timescale_s) for _ in range(3)], axis=-1)
             for _ in range(NUM_IMUS)],
            axis=1,
        )  # fmt: skip
        field = field + nz.mag_disturbance * d
    mag = np.einsum("nbji,nbj->nbi", quat_to_matrix(q_imu), field)  # world -> sensor: R^T m
    if nz.mag_std > 0:
        mag = mag + rng.normal(0.0, nz.mag_std, mag.shape)
    return mag


def vicon_rotation(R_canon: np.ndarray) -> np.ndarray:
    """(..., 3, 3) frame-to-canonical rotations -> frame-to-Vicon rotations (``M @ R``)."""
    return CANON_TO_VICON @ R_canon
