"""Straightforward numpy reference implementations used by the tests.

Written independently of the library (no deepfuse imports beyond reading a Camera's public
attributes), directly from the formulas of docs/conventions.md.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

#: Files of the real Human3.6M calibration the tests read.
H36M_CALIBRATION_FILES = ("camera-parameters.json", "cameras.h5")
#: The copy of them bundled in the package (a path in the checkout, not an import of deepfuse).
BUNDLED_H36M_CALIBRATION = Path(__file__).resolve().parents[1] / "python" / "deepfuse" / "data" / "h36m_calibration"
#: Where the project's shared data keeps the originals, beside the checkout (present on CI).
SHARED_H36M_CALIBRATION = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "h36m"


def h36m_calibration_dir() -> Path:
    """Folder of the real Human3.6M camera files (``camera-parameters.json``, ``cameras.h5``).

    ``$DEEPFUSE_H36M_CALIBRATION`` if set (it must then hold the files), else the copy bundled in
    the package (``python/deepfuse/data/h36m_calibration``; tests/test_h36m.py checks it against
    the shared original where that is present). When the files are missing the tests that need
    them are skipped, except under CI (``$CI`` set to anything but ``""``/``0``/``false``), where
    this raises, so the test modules that need the files fail at collection instead of being
    skipped silently.
    """
    env = os.environ.get("DEEPFUSE_H36M_CALIBRATION")
    folder = Path(env) if env else BUNDLED_H36M_CALIBRATION
    missing = [name for name in H36M_CALIBRATION_FILES if not (folder / name).is_file()]
    if missing and (env or running_in_ci()):
        why = "$DEEPFUSE_H36M_CALIBRATION" if env else "CI is set and the default location"
        raise FileNotFoundError(
            f"Human3.6M calibration: {why} {folder} lacks {', '.join(missing)}; "
            "point DEEPFUSE_H36M_CALIBRATION at a folder holding camera-parameters.json and cameras.h5"
        )
    return folder


def running_in_ci() -> bool:
    """True when ``$CI`` is set to a true value (CI services set ``CI=true``)."""
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def hamilton(a, b) -> np.ndarray:
    """Hamilton product ``a ⊗ b`` of (..., 4) w-first quaternions (broadcasting), written out in
    float64: the tests' reference, independent of deepfuse.quat and the Rust core."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def rz(yaw: float) -> np.ndarray:
    """(3, 3) rotation about +z by ``yaw`` radians."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def grid_centers(center, yaw, res, size) -> np.ndarray:
    """(res, res, res, 3) world centres, the formula of docs/conventions.md evaluated literally."""
    out = np.empty((res, res, res, 3))
    rot = rz(yaw)
    h = (res - 1) / 2.0
    for i in range(res):
        for j in range(res):
            ks = np.arange(res)
            local = np.stack([np.full(res, (i - h) * size), np.full(res, (j - h) * size), (ks - h) * size], axis=-1)
            out[i, j] = np.asarray(center) + local @ rot.T
    return out


def project(K, R, t, dist, model, X) -> tuple[np.ndarray, np.ndarray]:
    """u, v of world points X (..., 3) (NaN behind the camera)."""
    X = np.asarray(X, dtype=np.float64)
    xc = np.einsum("ij,...j->...i", R, X) + t
    z = xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = xc[..., 0] / z
        y = xc[..., 1] / z
    r2 = x**2 + y**2
    if model == "none":
        xd, yd = x, y
    elif model == "opencv":
        k1, k2, p1, p2, k3 = dist
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x**2)
        yd = y * radial + p1 * (r2 + 2 * y**2) + 2 * p2 * x * y
    elif model == "h36m":
        k1, k2, k3, p1, p2 = dist
        radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
        tan = p1 * y + p2 * x
        xd = x * (radial + tan) + p2 * r2
        yd = y * (radial + tan) + p1 * r2
    else:
        raise ValueError(model)
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    behind = ~(z > 0)
    u = np.where(behind, np.nan, u)
    v = np.where(behind, np.nan, v)
    return u, v


def mcv(mattes_bool, cams, centers, eps=1e-6):
    """Reference multi-channel volume and a mask of voxels whose projection lies within ``eps``
    px of a pixel boundary (where float rounding may legitimately differ)."""
    res = centers.shape[0]
    vol = np.zeros((len(cams), res, res, res), dtype=np.uint8)
    amb = np.zeros_like(vol, dtype=bool)
    for c, (cam, m) in enumerate(zip(cams, mattes_bool)):
        u, v = project(cam.K, cam.R, cam.t, cam.dist, cam.dist_model, centers)
        ok = np.isfinite(u) & np.isfinite(v)
        uu = np.where(ok, u + 0.5, -1.0)
        vv = np.where(ok, v + 0.5, -1.0)
        near = ok & ((np.abs(uu - np.round(uu)) < eps) | (np.abs(vv - np.round(vv)) < eps))
        col = np.floor(uu)
        row = np.floor(vv)
        h, w = m.shape
        inside = ok & (col >= 0) & (col < w) & (row >= 0) & (row < h)
        ci = np.where(inside, col, 0).astype(np.int64)
        ri = np.where(inside, row, 0).astype(np.int64)
        vol[c] = np.where(inside, m[ri, ci], False)
        amb[c] = near
    return vol, amb


def bone_cylinder(start, direction, centers, radius, max_length=None):
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    w = centers - np.asarray(start, float)
    t = w @ d
    t = np.maximum(t, 0.0)
    if max_length is not None:
        t = np.minimum(t, max_length)
    q = w - t[..., None] * d
    dist = np.sqrt((q**2).sum(-1))
    return (dist <= radius).astype(np.uint8), dist


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera R, t for a camera at ``position`` looking at ``target`` (y down in image)."""
    position = np.asarray(position, float)
    f = np.asarray(target, float) - position
    f /= np.linalg.norm(f)
    r = np.cross(f, up)
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    return R, -R @ position


def random_camera(rng, model=None, size=None, name="cam"):
    import deepfuse as df

    model = model or rng.choice(["none", "opencv", "h36m"])
    w, h = size or (int(rng.integers(40, 200)), int(rng.integers(30, 160)))
    ang = rng.uniform(0, 2 * np.pi)
    dist_m = rng.uniform(2500, 5000)
    pos = np.array([dist_m * np.cos(ang), dist_m * np.sin(ang), rng.uniform(500, 3000)])
    R, t = look_at(pos, rng.normal(0, 200, 3) + [0, 0, 1000])
    f = rng.uniform(0.6, 1.4) * w
    K = np.array(
        [
            [f, rng.uniform(-1, 1), (w - 1) / 2 + rng.normal(0, 3)],
            [0, f * rng.uniform(0.95, 1.05), (h - 1) / 2 + rng.normal(0, 3)],
            [0, 0, 1],
        ]
    )
    if model == "none":
        dist = ()
    else:
        dist = tuple(rng.normal(0, [0.1, 0.02, 0.002, 0.002, 0.002]))
    return df.Camera(K, R, t, dist=dist, dist_model=model, image_size=(w, h), name=name)
