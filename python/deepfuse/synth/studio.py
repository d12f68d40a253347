"""The synthetic capture studio: 8 calibrated cameras around a ~4 x 4 m capture area.

Cameras stand on an ellipse of about 4.2-4.8 m radius, 2.3-2.7 m high, looking at the centre of
the area at about hip height, with realistic 1920x1080 intrinsics (fx 1000-1100 px). The layout
is jittered from the seed. Everything is in the canonical world (z up, mm).
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import Camera

__all__ = ["make_cameras", "look_at", "FULL_SIZE"]

#: Full image size of the studio cameras, (width, height) pixels.
FULL_SIZE = (1920, 1080)


def look_at(center: np.ndarray, target: np.ndarray, roll: float = 0.0) -> np.ndarray:
    """(3, 3) world-to-camera rotation of a camera at ``center`` looking at ``target`` (z up):
    camera x = image right, y = image down, z = viewing direction; ``roll`` rad about the view axis."""
    z = np.asarray(target, float) - np.asarray(center, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    c, s = math.cos(roll), math.sin(roll)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R


def make_cameras(seed: int = 0, num_cameras: int = 8) -> list[Camera]:
    """The studio's cameras at full resolution (1920x1080), named ``cam1``..``camK``.

    Deterministic from ``seed``. Returns a list of :class:`deepfuse.Camera` (t in mm, canonical
    world). Use ``Camera.scaled`` for a lower render resolution.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA3E4A]))
    cams = []
    base = rng.uniform(0, 2 * math.pi / num_cameras)
    for k in range(num_cameras):
        ang = base + 2 * math.pi * k / num_cameras + rng.uniform(-0.12, 0.12)
        rad_x, rad_y = 4700.0, 4200.0  # a slightly rectangular room
        rad = rng.uniform(0.96, 1.04)
        center = np.array([rad * rad_x * math.cos(ang), rad * rad_y * math.sin(ang), rng.uniform(2300.0, 2700.0)])
        target = np.array([rng.uniform(-250, 250), rng.uniform(-250, 250), rng.uniform(700.0, 1100.0)])
        R = look_at(center, target, roll=rng.uniform(-0.02, 0.02))
        t = -R @ center
        fx = rng.uniform(1000.0, 1100.0)
        fy = fx * rng.uniform(0.998, 1.002)
        cx = 959.5 + rng.uniform(-12, 12)
        cy = 539.5 + rng.uniform(-10, 10)
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        cams.append(Camera(K, R, t, image_size=FULL_SIZE, name=f"cam{k + 1}"))
    return cams
