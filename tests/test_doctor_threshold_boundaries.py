"""deepfuse doctor: each numeric threshold of the camera and gravity checks tried just inside and
just outside its documented value, so that a shifted threshold (not only a reversed comparison)
is caught.

The thresholds are those of :data:`deepfuse.data.doctor.THRESHOLDS` (camera distance at most
30 m, at least 300 mm; height 100 .. 10000 mm; optical axis z at most 0.9; median |acceleration|
7 .. 12.5 m/s^2; gravity direction within 30 degrees of +z, an error for more than half the 13
sensors). The inputs are hand-built so that only the rule under test can fire.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepfuse import skeleton
from deepfuse.data import doctor
from deepfuse.data.totalcapture import IMUData
from deepfuse.geometry import Camera

_K = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]]

# a camera looking down at 45 degrees towards -x: optical axis z = -0.707, far from the 0.9 rule
_A = math.sqrt(0.5)
_DOWN45 = np.array([[0.0, 1.0, 0.0], [_A, 0.0, -_A], [-_A, 0.0, -_A]])  # rows: x right, y = z cross x, z axis


def _camera(center, R=_DOWN45, name="c") -> Camera:
    R = np.asarray(R, float)
    return Camera(_K, R, -R @ np.asarray(center, float), image_size=(640, 480), name=name)


def _codes(cams) -> set[tuple[str, str, str | None]]:
    issues, _ = doctor.check_cameras(cams, expected=None)
    return {(i.severity, i.code, i.stream) for i in issues}


def test_thresholds_are_the_documented_values():
    """The values the boundary cases below are built around (and the test camera a rotation)."""
    assert np.allclose(_DOWN45 @ _DOWN45.T, np.eye(3)) and np.linalg.det(_DOWN45) == pytest.approx(1.0)
    th = doctor.THRESHOLDS
    assert (th["camera_dist_max_mm"], th["camera_z_min_mm"], th["camera_z_max_mm"]) == (30000.0, 100.0, 10000.0)
    assert (th["gravity_min"], th["gravity_max"], th["gravity_angle_deg"]) == (7.0, 12.5, 30.0)


@pytest.mark.parametrize(("x", "flagged"), [(29_900.0, False), (30_100.0, True)])
def test_camera_distance_limit_is_30_m(x, flagged):
    """A camera at height 1000 mm and x = 29.9 m: |c| = sqrt(x^2 + 1000^2) = 29.917 m
    passes; x = 30.1 m gives 30.117 m, a camera_position error."""
    got = _codes([_camera((x, 0.0, 1000.0))])
    assert got == ({("error", "camera_position", "c")} if flagged else set())


@pytest.mark.parametrize(("r", "flagged"), [(290.0, True), (310.0, False)])
def test_camera_nearness_limit_is_300_mm(r, flagged):
    """A camera at height 150 mm (inside 100 .. 10000) and horizontal distance h with
    sqrt(h^2 + 150^2) = r: 290 mm from the origin is a camera_position error, 310 mm is not."""
    h = math.sqrt(r * r - 150.0**2)
    got = _codes([_camera((h, 0.0, 150.0))])
    assert got == ({("error", "camera_position", "c")} if flagged else set())


@pytest.mark.parametrize(("z", "flagged"), [(90.0, True), (110.0, False), (9_990.0, False), (10_010.0, True)])
def test_camera_height_limits_are_100_and_10000_mm(z, flagged):
    """Heights 90 and 10010 mm (4 m from the origin horizontally, so the distance rules pass) are
    camera_height errors; 110 and 9990 mm pass. Above the floor, so without the axes hint."""
    issues, _ = doctor.check_cameras([_camera((4000.0, 0.0, z))], expected=None)
    assert [(i.severity, i.code) for i in issues] == ([("error", "camera_height")] if flagged else [])
    if flagged:
        assert "below the floor" not in issues[0].message


@pytest.mark.parametrize(("axis_z", "warned"), [(0.89, False), (0.91, True)])
def test_camera_axis_warning_is_for_z_above_0_9(axis_z, warned):
    """The optical axis (third row of R) with world z component 0.89 passes, 0.91 is a
    camera_axis warning."""
    f = np.array([math.sqrt(1.0 - axis_z**2), 0.0, axis_z])
    x = np.array([0.0, 1.0, 0.0])
    R = np.stack([x, np.cross(f, x), f])
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    got = _codes([_camera((4500.0, 0.0, 2000.0), R)])
    assert got == ({("warning", "camera_axis", "c")} if warned else set())


def _imu(acc_world: np.ndarray) -> IMUData:
    """4 frames of 13 sensors with identity orientation reading ``acc_world`` (13, 3) m/s^2."""
    q = np.zeros((4, 13, 4))
    q[..., 0] = 1.0
    return IMUData(q_imu=q, acc=np.broadcast_to(acc_world, (4, 13, 3)).copy())


@pytest.mark.parametrize(("g", "error"), [(6.9, True), (7.1, False), (12.4, False), (12.6, True)])
def test_acceleration_magnitude_limits_are_7_and_12_5(g, error):
    """A median |acceleration| of 6.9 or 12.6 m/s^2 is a units error; 7.1 and 12.4 pass (all
    sensors along +z, so the direction rule is silent)."""
    rep = doctor.SequenceReport(1, "x")
    ok = doctor._check_gravity(rep, _imu(np.tile([0.0, 0.0, g], (13, 1))))
    assert ok is not error
    assert rep.codes("error") == ({"units"} if error else set())
    assert rep.metrics["gravity_magnitude"][skeleton.IMU_NAMES[0]] == pytest.approx(g)


@pytest.mark.parametrize(("deg", "flagged"), [(29.5, False), (30.5, True)])
def test_gravity_direction_limit_is_30_degrees(deg, flagged):
    """Sensor 0 reading 9.81 m/s^2 tilted by 29.5 degrees from +z passes; 30.5 degrees names it
    in a gravity warning (1 sensor of 13); the measured angle is the tilt."""
    acc = np.tile([0.0, 0.0, 9.81], (13, 1))
    t = math.radians(deg)
    acc[0] = [9.81 * math.sin(t), 0.0, 9.81 * math.cos(t)]
    rep = doctor.SequenceReport(1, "x")
    ok = doctor._check_gravity(rep, _imu(acc))
    assert rep.metrics["gravity_angle_deg"][skeleton.IMU_NAMES[0]] == pytest.approx(deg)
    assert ok is not flagged
    assert rep.codes("warning") == ({"gravity"} if flagged else set())
    if flagged:
        assert skeleton.IMU_NAMES[0] in rep.issues[0].message


@pytest.mark.parametrize(("n_tilted", "severity"), [(6, "warning"), (7, "error")])
def test_gravity_is_an_error_from_7_of_13_sensors(n_tilted, severity):
    """More than half of the 13 sensors (13 // 2 = 6) off +z: 6 is a warning, 7 an error."""
    acc = np.tile([0.0, 0.0, 9.81], (13, 1))
    acc[:n_tilted] = [9.81, 0.0, 0.0]  # 90 degrees off
    rep = doctor.SequenceReport(1, "x")
    doctor._check_gravity(rep, _imu(acc))
    assert [(i.severity, i.code) for i in rep.issues] == [(severity, "gravity")]
