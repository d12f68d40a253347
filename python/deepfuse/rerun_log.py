"""Record a capture and its poses along time for the Rerun viewer (``.rrd``, the ``rerun-sdk`` package).

Entity paths (world millimetres, +z up; the ``frame`` timeline counts frames, the ``time``
timeline is seconds where a frame rate is given)::

    world                               view coordinates: right-handed, z up (static)
    world/cameras/<name>                camera pose (Transform3D, camera -> world) and Pinhole (static)
    world/cameras/<name>/matte          the camera's matte (grey image, resampled by ``matte_scale``)
    world/grid                          the voxel grid's cube (one box)
    world/mcv                           voxels of the MCV seen as foreground by >= ``min_views``
                                        cameras (points, colour = fraction of the present cameras)
    world/hull                          voxels of the visual hull >= 0.5 (boxes)
    world/imu_bones                     IMU-bone rays, ``ray_length`` mm from each start joint
    world/skeleton/{stage1,stage2,gt}   bones (line strips) and, below them, ``joints`` (points)

Pinholes are ideal: lens distortion is not shown (mattes of distorted cameras are drawn as they
are). Open a recording with ``rerun file.rrd``.
"""

from __future__ import annotations

import contextlib
import errno
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from . import skeleton
from ._atomic import check_target, temp_name
from .errors import ArgumentError, ShapeError
from .geometry import Camera, VoxelGrid

__all__ = ["RerunRecorder", "record_rerun", "SKELETONS"]

#: Skeleton layers and their RGB colours.
SKELETONS: dict[str, tuple[int, int, int]] = {"stage1": (120, 160, 255), "stage2": (255, 110, 0), "gt": (0, 220, 255)}
_SERIES = ("mattes", "grids", "mcv", "hull", "bone_starts", "bone_dirs", "stage1", "stage2", "gt")


def _entity_name(name: str) -> str:
    import rerun as rr

    return rr.escape_entity_path_part(str(name))


def _points(x: Any, name: str, n: int | None = None) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3 or (n is not None and a.shape[0] != n):
        want = f"({n if n is not None else 'n'}, 3)"
        raise ShapeError(f"{name}: expected shape {want}, got {a.shape}")
    return a


class RerunRecorder:
    """Write one ``.rrd`` recording frame by frame; the file appears (atomically) on :meth:`close`.

    path : the ``.rrd`` to write. cameras : the K cameras (channel order of mattes and MCV).
    parents : parent per joint (default :data:`deepfuse.skeleton.TC_PARENTS`).
    fps : frame rate for the ``time`` timeline (None: only ``frame``).
    matte_scale : mattes are logged resampled by this factor (and the pinholes match them).
    min_views : the MCV points are voxels seen by at least this many cameras (default K - 1).
    ray_length : mm drawn of each IMU-bone ray. Use as a context manager, or call :meth:`close`.
    A ``path`` that is a folder, lies below a file or where no file can be made (a probe file is
    made and removed at once in the nearest existing folder) raises
    :class:`~deepfuse.errors.OutputPathError` naming ``path`` before anything is written (an
    ``ArgumentError`` and an ``OSError``; the rerun SDK would raise a bare ``RuntimeError``).
    Missing parent folders are made.
    """

    def __init__(self, path: str | os.PathLike, cameras: Sequence[Camera], *, parents: Sequence[int] | None = None,
                 fps: float | None = 25.0, matte_scale: float = 0.25, min_views: int | None = None,
                 ray_length: float = 400.0, application_id: str = "deepfuse", recording_id: str | None = None) -> None:  # fmt: skip
        import rerun as rr

        if fps is not None and not (float(fps) > 0 and math.isfinite(float(fps))):
            raise ArgumentError(f"fps: expected a positive frame rate or None, got {fps!r}")
        if not 0 < float(matte_scale) <= 1:
            raise ArgumentError(f"matte_scale: expected a factor in (0, 1], got {matte_scale!r}")
        self.cameras = tuple(cameras)
        k = len(self.cameras)
        self.min_views = max(k - 1, 1) if min_views is None else int(min_views)
        if not 1 <= self.min_views <= max(k, 1):
            raise ArgumentError(f"min_views: expected 1..{k}, got {min_views!r}")
        self.parents = tuple(skeleton.TC_PARENTS if parents is None else (int(p) for p in parents))
        self.fps = None if fps is None else float(fps)
        self.ray_length = float(ray_length)
        self.path = check_target(path, "path", writable=True)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = temp_name(self.path)
        self._rr = rr
        self._rec = rr.RecordingStream(application_id, recording_id=recording_id)
        self._rec.save(str(self._tmp))
        try:
            self._names = [_entity_name(c.name) for c in self.cameras]
            if len(set(self._names)) != len(self._names):
                raise ArgumentError(f"cameras: names must be unique, got {[c.name for c in self.cameras]}")
            self._small = [c.scaled(float(matte_scale)) for c in self.cameras]
            self._index = [self._resample(c, s) for c, s in zip(self.cameras, self._small)]
            self._log_static()
        except BaseException:
            self.abort()
            raise
        self.frames = 0

    @staticmethod
    def _resample(src: Camera, dst: Camera) -> tuple[np.ndarray, np.ndarray]:
        f = dst.height / src.height
        rows = np.minimum(((np.arange(dst.height) + 0.5) / f).astype(np.int64), src.height - 1)
        cols = np.minimum(((np.arange(dst.width) + 0.5) / (dst.width / src.width)).astype(np.int64), src.width - 1)
        return rows, cols

    def _log_static(self) -> None:
        rr, rec = self._rr, self._rec
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for name, cam in zip(self._names, self._small):
            rec.log(f"world/cameras/{name}", rr.Transform3D(translation=cam.center, mat3x3=cam.R.T), static=True)
            rec.log(f"world/cameras/{name}", rr.Pinhole(image_from_camera=cam.K, resolution=[cam.width, cam.height],
                    camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=300.0), static=True)  # fmt: skip

    # --- per-frame layers ----------------------------------------------------------------------
    def _log_mattes(self, mattes: Any) -> None:
        if len(mattes) != len(self.cameras):
            raise ShapeError(f"mattes: {len(mattes)} mattes for {len(self.cameras)} cameras")
        for k, (name, cam) in enumerate(zip(self._names, self.cameras)):
            m = np.asarray(mattes[k])
            if m.shape != (cam.height, cam.width):
                raise ShapeError(f"mattes[{k}]: expected ({cam.height}, {cam.width}) for {cam.name}, got {m.shape}")
            rows, cols = self._index[k]
            self._rec.log(
                f"world/cameras/{name}/matte", self._rr.Image(np.ascontiguousarray(m[rows][:, cols], np.uint8))
            )

    def _log_volumes(self, grid: VoxelGrid, mcv: Any, hull: Any) -> None:
        rr, rec = self._rr, self._rec
        half = [grid.side / 2.0] * 3
        quat = [0.0, 0.0, math.sin(grid.yaw / 2), math.cos(grid.yaw / 2)]  # xyzw about +z
        rec.log("world/grid", rr.Boxes3D(centers=[grid.center], half_sizes=[half], quaternions=[quat],
                                         colors=[(200, 200, 200)]))  # fmt: skip
        r = grid.resolution
        if mcv is not None:
            v = np.asarray(mcv)
            if v.ndim != 4 or v.shape[1:] != (r, r, r) or v.shape[0] != len(self.cameras):
                raise ShapeError(f"mcv: expected shape ({len(self.cameras)}, {r}, {r}, {r}), got {v.shape}")
            count = (v > 0).sum(axis=0)
            idx = np.argwhere(count >= self.min_views)
            frac = count[tuple(idx.T)] / max(len(self.cameras), 1)
            colors = np.stack([255 * frac, np.full_like(frac, 80), 255 * (1 - frac)], axis=1).astype(np.uint8)
            rec.log("world/mcv", rr.Points3D(grid.to_world(idx), colors=colors, radii=grid.voxel_size / 4))
        if hull is not None:
            h = np.asarray(hull, dtype=np.float64)
            if h.shape != (r, r, r):
                raise ShapeError(f"hull: expected shape ({r}, {r}, {r}), got {h.shape}")
            c = grid.to_world(np.argwhere(h >= 0.5))
            rec.log("world/hull", rr.Boxes3D(centers=c, half_sizes=np.full_like(c, grid.voxel_size / 2),
                                             quaternions=np.tile(quat, (len(c), 1)), colors=[(90, 200, 120)]))  # fmt: skip

    def _log_rays(self, starts: Any, dirs: Any) -> None:
        a = _points(starts, "bone_starts")
        d = _points(dirs, "bone_dirs", len(a))
        norm = np.linalg.norm(d, axis=1)
        ok = norm > 0  # a zero direction marks a missing IMU
        ends = a[ok] + self.ray_length * d[ok] / norm[ok, None]
        strips = np.stack([a[ok], ends], axis=1)
        self._rec.log("world/imu_bones", self._rr.LineStrips3D(strips, colors=[(255, 220, 0)], radii=6.0))

    def _log_skeleton(self, layer: str, pose: Any) -> None:
        p = _points(pose, layer, len(self.parents))
        bones = [p[[q, j]] for j, q in enumerate(self.parents) if q >= 0]
        col = [SKELETONS[layer]]
        self._rec.log(f"world/skeleton/{layer}", self._rr.LineStrips3D(bones, colors=col, radii=8.0))
        self._rec.log(f"world/skeleton/{layer}/joints", self._rr.Points3D(p, colors=col, radii=15.0))

    def log_frame(self, frame: int, *, mattes: Any = None, grid: VoxelGrid | None = None, mcv: Any = None,
                  hull: Any = None, bone_starts: Any = None, bone_dirs: Any = None, stage1: Any = None,
                  stage2: Any = None, gt: Any = None) -> None:  # fmt: skip
        """Log one frame; every part is optional.

        mattes : K (H_k, W_k) mattes. grid : the frame's :class:`~deepfuse.VoxelGrid` (needed for
        ``mcv`` and ``hull``). mcv : (K, R, R, R) volume. hull : (R, R, R) visual hull (binary or
        probabilistic). bone_starts, bone_dirs : (B, 3) ray starts (world mm) and directions
        (world frame, zero = no IMU). stage1, stage2, gt : (J, 3) world mm skeletons.
        """
        if (mcv is not None or hull is not None) and grid is None:
            raise ArgumentError("grid: needed to place mcv / hull in the world")
        if (bone_starts is None) != (bone_dirs is None):
            raise ArgumentError("bone_starts, bone_dirs: give both or neither")
        self._rec.set_time("frame", sequence=int(frame))
        if self.fps is not None:
            self._rec.set_time("time", duration=int(frame) / self.fps)
        if mattes is not None:
            self._log_mattes(mattes)
        if grid is not None:
            self._log_volumes(grid, mcv, hull)
        if bone_starts is not None:
            self._log_rays(bone_starts, bone_dirs)
        for layer, pose in (("stage1", stage1), ("stage2", stage2), ("gt", gt)):
            if pose is not None:
                self._log_skeleton(layer, pose)
        self.frames += 1

    # --- closing -------------------------------------------------------------------------------
    def close(self) -> Path:
        """Flush the recording, then move it to ``path``. Returns the path. When that fails
        (a folder made at ``path`` meanwhile, a full disk), the partial file is removed."""
        try:
            self._rec.flush()
            self._rec.disconnect()
            fd = os.open(self._tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            if self.path.is_dir():  # the rename's own error would name the temporary file
                raise IsADirectoryError(errno.EISDIR, os.strerror(errno.EISDIR), str(self.path))
            os.replace(self._tmp, self.path)
        except BaseException:
            self.abort()
            raise
        return self.path

    def abort(self) -> None:
        """Stop recording and remove the partial file."""
        with contextlib.suppress(Exception):
            self._rec.disconnect()
        with contextlib.suppress(OSError):
            self._tmp.unlink()

    def __enter__(self) -> RerunRecorder:
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def record_rerun(path_rrd: str | os.PathLike, cameras: Sequence[Camera], *, frames: Any = None,
                 parents: Sequence[int] | None = None, fps: float | None = 25.0, matte_scale: float = 0.25,
                 min_views: int | None = None, **series: Any) -> Path:  # fmt: skip
    """Record a whole sequence: ``series`` are per-frame sequences of equal length N, any of
    ``mattes`` (N items of K mattes), ``grids`` (N :class:`~deepfuse.VoxelGrid`), ``mcv``
    (N, K, R, R, R), ``hull`` (N, R, R, R), ``bone_starts`` / ``bone_dirs`` (N, B, 3), ``stage1``,
    ``stage2``, ``gt`` (N, J, 3) world mm (see :meth:`RerunRecorder.log_frame`).

    frames : (N,) frame numbers for the ``frame`` timeline (default 0..N-1). Returns the path.
    An unusable ``path_rrd`` raises :class:`~deepfuse.errors.OutputPathError` naming it, before
    anything is recorded (see :class:`RerunRecorder`).
    """
    unknown = sorted(set(series) - set(_SERIES))
    if unknown:
        raise ArgumentError(f"record_rerun: unknown series {unknown}; expected some of {list(_SERIES)}")
    given = {k: v for k, v in series.items() if v is not None}
    if not given:
        raise ArgumentError(f"record_rerun: nothing to record; give some of {list(_SERIES)}")
    lengths = {k: len(v) for k, v in given.items()}
    n = next(iter(lengths.values()))
    if any(v != n for v in lengths.values()):
        raise ShapeError(f"record_rerun: the series have different lengths {lengths}")
    idx = np.arange(n) if frames is None else np.asarray(frames, dtype=np.int64)
    if idx.shape != (n,):
        raise ShapeError(f"frames: expected {n} frame numbers, got shape {idx.shape}")
    check_target(path_rrd, "path_rrd", writable=True)  # named as this function's argument
    singular = {"mattes": "mattes", "grids": "grid"}
    with RerunRecorder(path_rrd, cameras, parents=parents, fps=fps, matte_scale=matte_scale,
                       min_views=min_views) as rec:  # fmt: skip
        for i in range(n):
            rec.log_frame(int(idx[i]), **{singular.get(k, k): v[i] for k, v in given.items()})
    return Path(path_rrd)
