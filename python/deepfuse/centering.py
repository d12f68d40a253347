"""Where to centre the 64^3 input grid (docs/conventions.md, "Grid centre").

Modes
-----
``gt``
    The ground-truth root joint (TotalCapture ``Hips``, index 0). What the authors' code did; for
    reproduction only (no ground truth exists at test time).
``gt_bbox``
    The centre of the ground-truth joints' axis-aligned bounding box (``(min + max) / 2``).
``hull``
    The centroid of a coarse visual hull carved over the whole capture area from the mattes
    (:class:`HullCenterer`). The default for evaluation and ``deepfuse predict``; live use
    (``deepfuse live``, :class:`~deepfuse.Estimator`) tracks (``previous``), starting from it.
``previous``
    The previous frame's estimate (tracking). The first frame, or a frame without an estimate,
    falls back to the hull when mattes are given.

Hull carving, precisely (:class:`HullCenterer`):

1. A coarse grid covers the capture area (:class:`CaptureArea`; by default 48^3 voxels centred
   where the cameras' optical axes meet, side = 1.6 x the median horizontal camera distance, so
   about 150 mm voxels for a TotalCapture-like studio: 0.42x the cost of one 64^3 volume; with
   the refinement below it is as accurate as a 64^3 coarse pass on the synthetic data).
2. For every voxel, ``n_seen`` = cameras in whose image its centre lies (in front, inside the
   image) and ``n_fg`` = cameras whose matte is foreground there (``value >= threshold``). The
   voxel is occupied iff ``n_seen >= min_views`` and
   ``n_fg >= max(n_seen - miss_tolerance, min(n_seen, min_views))``: foreground in all but
   ``miss_tolerance`` (default 1) of the cameras that see it, but never fewer than ``min_views``
   (default 3) cameras. A performer outside some cameras' images (a partial frame) is carved
   by the others; a hole in one camera's matte does not cut the hull.
3. The largest 26-connected component is kept (ghosts and matte noise elsewhere are dropped);
   its centroid (``statistic="centroid"``, default) or the midpoint of its 2nd..98th percentile
   extent per axis (``statistic="bbox"``) is the coarse centre.
   Voxels below the floor (``floor``, default z = 0) are excluded: under the floor the feet's
   silhouette cones intersect too, and that phantom would bias the centroid.
4. ``refine=True`` (default) repeats 2-3 on a finer grid (32^3 of 70 mm, 2.24 m a side, the
   heatmap grid of the default input) around the coarse centre.
5. An empty hull, or a coarse hull that fills every voxel that can be occupied at all (mattes
   that are foreground everywhere: the "hull" is then the capture area itself, not a person),
   falls back to ``previous`` (if given) else to the capture-area centre, and the
   :class:`CenterResult` says so (``ok=False``, ``source="fallback_previous"`` /
   ``"fallback_area"``). A capture area that does not hold the person gives an empty hull.

All positions are canonical world millimetres (z up).
"""

from __future__ import annotations

import contextlib
import logging
import math
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ._validate import as_finite_float, as_float_array, as_int, check_finite, check_threshold, int_value, short_repr
from ._words import count as _count
from .errors import AllocationError, ArgumentError, DTypeError, GridError, ShapeError
from .geometry import Camera, VoxelGrid
from .packed import check_mask_values, check_unit_matte
from .volumes import _frame_list, _matte_array, mcv_batch_named, multi_channel_volume_batch

__all__ = [
    "CENTER_MODES",
    "CaptureArea",
    "CenterResult",
    "HullCenterer",
    "CenterTracker",
    "grid_center",
    "grid_centers",
    "gt_center",
    "capture_area_center",
]

log = logging.getLogger(__name__)

#: Accepted grid-centre modes (``gt-bbox`` is accepted as an alias of ``gt_bbox``).
CENTER_MODES: tuple[str, ...] = ("gt", "gt_bbox", "hull", "previous")


def _mode(mode: str) -> str:
    m = str(mode).strip().lower().replace("-", "_")
    if m not in CENTER_MODES:
        raise ArgumentError(f"mode: unknown grid-centre mode {mode!r}; expected one of {', '.join(CENTER_MODES)}")
    return m


def _cameras(cameras: Any) -> list[Camera]:
    if cameras is None:
        raise ArgumentError("cameras: the hull mode needs the calibrated cameras")
    if isinstance(cameras, Camera):
        cams = [cameras]
    elif isinstance(cameras, (str, bytes)):
        raise ArgumentError(f"cameras: expected a sequence of deepfuse.Camera, got {type(cameras).__name__}")
    else:
        try:
            cams = list(cameras)
        except TypeError:
            raise ArgumentError(
                f"cameras: expected a sequence of deepfuse.Camera, got {type(cameras).__name__}"
            ) from None
    if not cams:
        raise ShapeError("cameras: at least one camera is required")
    for i, c in enumerate(cams):
        if not isinstance(c, Camera):
            raise ArgumentError(f"cameras[{i}]: expected a deepfuse.Camera, got {type(c).__name__}")
    return cams


def _point(x: Any, name: str) -> np.ndarray:
    """``x`` as a finite (3,) float64 point (mm): any array of 3 numbers (``(3,)``, ``(1, 3)``...)."""
    p = as_float_array(x, name)
    if p.size != 3:
        raise ShapeError(f"{name}: expected a (3,) point (mm), got shape {p.shape}")
    p = p.reshape(3)
    check_finite(p, name)
    return p


def _joints(joints: Any, name: str) -> np.ndarray:
    """(..., J, 3) float64 joints with J >= 1 (not checked for finiteness)."""
    j = as_float_array(joints, name)
    if j.ndim < 2 or j.shape[-1] != 3:
        raise ShapeError(f"{name}: expected shape (..., J, 3), got {j.shape}")
    if j.shape[-2] == 0:
        raise ShapeError(f"{name}: expected at least one joint, got shape {j.shape}")
    return j


# --- ground truth ----------------------------------------------------------------------------
def gt_center(joints: Any, how: str = "root", root: int = 0) -> np.ndarray:
    """Ground-truth centre of (..., J, 3) joints (mm): ``"root"`` -> ``joints[..., root, :]``,
    ``"bbox"`` -> centre of the joints' bounding box. Returns (..., 3) float64.

    Raises :class:`~deepfuse.errors.ShapeError` (no joints, wrong shape),
    :class:`~deepfuse.errors.NonFiniteError`, :class:`~deepfuse.errors.DTypeError` and
    :class:`~deepfuse.errors.ArgumentError` (unknown ``how``, ``root`` not a joint index)."""
    return _gt_center(joints, how, root, "joints")


def _gt_center(joints: Any, how: str, root: Any, name: str) -> np.ndarray:
    if not isinstance(how, str) or how not in ("root", "bbox"):
        raise ArgumentError(f"how: expected 'root' or 'bbox', got {how!r}")
    j = _joints(joints, name)
    check_finite(j, name)
    if how == "root":
        r = as_int(root, "root")
        if not 0 <= r < j.shape[-2]:
            raise ArgumentError(f"root: joint index {root!r} out of range for {j.shape[-2]} joints")
        return j[..., r, :].copy()
    lo, hi = j.min(axis=-2), j.max(axis=-2)
    with np.errstate(over="ignore"):
        c = 0.5 * (lo + hi)
    if not np.all(np.isfinite(c)):  # lo + hi overflowed: coordinates near the float64 limit
        c = np.where(np.isfinite(c), c, 0.5 * lo + 0.5 * hi)
    return c


# --- capture area ---------------------------------------------------------------------------
def capture_area_center(cameras: Sequence[Camera]) -> np.ndarray:
    """(3,) mm: the point closest (least squares) to every camera's optical axis.

    For a studio whose cameras all look at the middle of the floor area this is where they look.
    With fewer than two non-parallel axes, the point 3 m in front of the first camera."""
    cams = _cameras(cameras)
    a = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cams:
        d = c.R[2]  # optical axis (camera +z) in world coordinates: R^T e_z
        p = np.eye(3) - np.outer(d, d)
        a += p
        b += p @ c.center
    if np.linalg.matrix_rank(a, tol=1e-6 * len(cams)) < 3:
        return cams[0].center + 3000.0 * cams[0].R[2]
    return np.linalg.solve(a, b)


@dataclass(frozen=True)
class CaptureArea:
    """The cube the coarse hull is carved in: ``resolution``^3 voxels of ``voxel_size`` mm
    centred at ``center`` (mm, world, axis-aligned).

    ``center``: 3 finite numbers; ``resolution``: an integer in 2..1024; ``voxel_size``: a positive
    finite number (integral floats are taken, fractions are refused). Raises ShapeError,
    DTypeError, NonFiniteError, ArgumentError or GridError naming the field."""

    center: tuple[float, float, float]
    resolution: int = 64
    voxel_size: float = 80.0

    def __post_init__(self) -> None:
        c = _point(self.center, "CaptureArea.center")
        res = as_int(self.resolution, "CaptureArea.resolution", minimum=2)
        size = as_finite_float(self.voxel_size, "CaptureArea.voxel_size", positive=True)
        if not math.isfinite(res * size):
            raise GridError(f"CaptureArea: side {res} x {size!r} mm is not finite")
        object.__setattr__(self, "center", tuple(float(v) for v in c))
        object.__setattr__(self, "resolution", res)
        object.__setattr__(self, "voxel_size", size)
        try:  # the grid's own limits (resolution <= 1024, a finite extent)
            self.grid  # noqa: B018
        except GridError as exc:
            raise GridError(f"CaptureArea: {exc}") from exc

    @classmethod
    def from_cameras(cls, cameras: Sequence[Camera], resolution: int = 48, side: float | None = None) -> CaptureArea:
        """Area centred where the optical axes meet (:func:`capture_area_center`); ``side`` (mm)
        defaults to 1.6 x the median horizontal distance of the cameras from that centre (cameras
        stand around the area), at least 2.5 m."""
        cams = _cameras(cameras)
        res = as_int(resolution, "resolution", minimum=2)
        if side is not None:
            side = as_finite_float(side, "side", positive=True)
        c = capture_area_center(cams)
        if side is None:
            dist = [float(np.hypot(*(cam.center - c)[:2])) for cam in cams]
            side = max(2500.0, 1.6 * float(np.median(dist)))
        return cls(tuple(c), res, float(side) / res)

    @property
    def grid(self) -> VoxelGrid:
        """The area as an axis-aligned :class:`~deepfuse.VoxelGrid` (yaw 0): ``resolution``^3
        voxels of ``voxel_size`` mm centred at ``center`` (world mm)."""
        return VoxelGrid(self.center, 0.0, self.resolution, self.voxel_size)

    def to_dict(self) -> dict:
        """JSON-ready dict ``{"center": [x, y, z] (mm), "resolution": int, "voxel_size": float
        (mm)}``; ``CaptureArea(**d)`` rebuilds an equal area (there is no ``from_dict``)."""
        return {"center": list(self.center), "resolution": self.resolution, "voxel_size": self.voxel_size}


# --- results --------------------------------------------------------------------------------
@dataclass
class CenterResult:
    """One frame's grid centre and how it was found.

    center : (3,) float64 world mm.
    mode : the mode asked for.
    source : what gave the centre: ``"gt_root"``, ``"gt_bbox"``, ``"hull"`` (coarse only),
        ``"hull_refined"``, ``"previous"``, ``"fallback_previous"``, ``"fallback_area"``.
    num_voxels : voxels of the hull component the centroid was taken over (0 if no hull).
    ok : False when a fallback was used (empty hull).
    """

    center: np.ndarray
    mode: str
    source: str
    num_voxels: int = 0
    ok: bool = True

    def to_dict(self) -> dict:
        """JSON-ready dict of the fields: ``center`` as a list of 3 floats (mm), ``mode``,
        ``source``, ``num_voxels``, ``ok`` (there is no ``from_dict``)."""
        return {
            "center": self.center.tolist(),
            "mode": self.mode,
            "source": self.source,
            "num_voxels": self.num_voxels,
            "ok": self.ok,
        }


# --- the hull ------------------------------------------------------------------------------
def _largest_component(mask: np.ndarray) -> np.ndarray:
    """The largest 26-connected component of a (R, R, R) bool mask (ties: lowest label)."""
    if not mask.any():
        return mask
    from scipy import ndimage

    lab, n = ndimage.label(mask, structure=np.ones((3, 3, 3), dtype=bool))
    if n <= 1:
        return mask
    sizes = np.bincount(lab.ravel())
    sizes[0] = 0
    return lab == int(np.argmax(sizes))


#: a hull voxel should span at least this many matte pixels after decimation
_PIXELS_PER_VOXEL = 3.0


def _auto_step(cameras: Sequence[Camera], area: CaptureArea, voxel_size: float | None = None) -> int:
    """Matte decimation that keeps a voxel >= ~3 pixels wide in every camera, for a performer
    anywhere in the area (distance: camera to area centre plus half the area's side)."""
    v = area.voxel_size if voxel_size is None else float(voxel_size)
    half = 0.5 * area.resolution * area.voxel_size
    px = []
    for c in cameras:
        d = float(np.linalg.norm(c.center - np.asarray(area.center))) + half
        px.append(min(c.K[0, 0], c.K[1, 1]) * (v / max(d, 1.0)))  # inf for a huge voxel: capped below
    # at most the smallest image side, so every decimated image keeps a pixel (capped before the
    # int(): the same step as int() then min() for finite values, and no OverflowError for inf)
    return max(1, int(min(min(px) / _PIXELS_PER_VOXEL, min(min(c.width, c.height) for c in cameras))))


def _decimated_camera(c: Camera, step: int) -> Camera:
    """The camera of ``matte[o::step, o::step]`` (o = step // 2): pixel j there is pixel
    ``o + step * j`` of the full image, so ``fx' = fx / step``, ``cx' = (cx - o) / step``."""
    if step == 1:
        return c
    o = step // 2
    K = c.K.copy()
    K[0, 0] /= step
    K[1, 1] /= step
    K[0, 1] /= step
    K[0, 2] = (K[0, 2] - o) / step
    K[1, 2] = (K[1, 2] - o) / step
    size = (len(range(o, c.width, step)), len(range(o, c.height, step)))
    return Camera(K, c.R, c.t, c.dist, c.dist_model, size, c.name)


def _is_tensor(x: Any) -> bool:
    """Whether ``x`` is a torch tensor, without importing torch: none exists before torch is."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _tensor_array(t: Any, name: str) -> np.ndarray:
    """A torch tensor on any device as a numpy array on the host (a view of a CPU tensor, else a
    copy): the Rust hull reads numpy. bfloat16, which numpy lacks, becomes float32 (every value
    exactly). A dtype numpy cannot hold at all raises :class:`DTypeError` naming ``name``."""
    torch = sys.modules["torch"]
    t = t.detach()
    if t.dtype == torch.bfloat16:
        t = t.cpu().float()
    try:
        return t.numpy(force=True)
    except (TypeError, RuntimeError) as exc:
        raise DTypeError(f"{name}: a tensor of dtype {t.dtype} cannot be read as a matte ({exc})") from exc


def host_frame(frame: Any, name: str) -> Any:
    """One frame's mattes, torch tensors (the (K, H, W) frame or its K mattes) made numpy arrays;
    anything else as it is (the voxeliser checks it)."""
    if _is_tensor(frame):
        return _tensor_array(frame, name)
    if isinstance(frame, (list, tuple)) and any(_is_tensor(m) for m in frame):
        return [_tensor_array(m, f"{name}[{c}]") if _is_tensor(m) else m for c, m in enumerate(frame)]
    return frame


def _checked_matte(m: Any, name: str, cam: Camera) -> np.ndarray:
    """One matte as an array, refused as the voxeliser refuses it (errors naming ``name``): not
    2-D or not ``cam``'s image size (:class:`ShapeError`), NaN or infinity (:class:`NonFiniteError`
    with its row and column) or floats off [0, 1], an integer matte other than a 0/1 mask
    (:class:`ArgumentError`). uint8 and bool mattes hold no bad value (nothing read); other
    dtypes keep theirs through decimation, which the voxeliser refuses by name."""
    a = _matte_array(m, name, cam)
    if a.dtype != np.uint8 and a.dtype != np.bool_:
        if np.issubdtype(a.dtype, np.floating):
            check_unit_matte(a, name)
        elif np.issubdtype(a.dtype, np.integer):
            check_mask_values(a, name)
    return a


@contextlib.contextmanager
def _fits(what: str, frames: int, resolution: int, cameras: int) -> Iterator[None]:
    """Turn numpy's MemoryError in the block into :class:`~deepfuse.errors.AllocationError` giving
    what did not fit and its size in bytes: ``frames`` x ``cameras`` uint8 volumes of
    ``resolution``^3 voxels (made by the Rust core, which raises AllocationError itself) and the
    per-voxel counts summed from them (int16 and uint8 arrays of ``frames`` x ``resolution``^3)."""
    try:
        yield
    except AllocationError:
        raise
    except MemoryError:
        vox = frames * resolution**3
        raise AllocationError(
            f"hull centre: the {what} of {_count(frames, 'grid')} of {resolution}^3 voxels do not fit in memory "
            f"({frames * cameras * resolution**3} bytes of {cameras}-camera volumes and about {4 * vox} bytes of "
            f"counts); use a smaller capture-area resolution"
        ) from None


class HullCenterer:
    """Grid centres from mattes: centroid of a coarse visual hull (see the module docstring).

    Parameters
    ----------
    cameras : K :class:`~deepfuse.Camera` (the mattes' cameras, in order).
    area : :class:`CaptureArea` or :class:`~deepfuse.VoxelGrid` for the coarse pass (default
        :meth:`CaptureArea.from_cameras`).
    threshold : matte foreground threshold on the [0, 1] scale (uint8: 128).
    min_views : a voxel must be inside at least this many cameras' images, and foreground in at
        least ``min(n_seen, min_views)`` of them.
    miss_tolerance : cameras that may miss a seen voxel (holes in mattes).
    largest_component : keep only the largest 26-connected component before the centroid.
    statistic : ``"centroid"`` (mean voxel position) or ``"bbox"`` (robust bounding-box centre,
        which centres the body's extent rather than its volume).
    refine : run the second, finer pass (``refine_resolution``^3 of ``refine_voxel_size`` mm)
        around the coarse centre.
    floor : height (mm) of the floor; voxels whose centre lies below it are never occupied. The
        feet's silhouette cones also intersect under the floor, a phantom extension of the hull
        that would pull the centroid down by an amount that depends on where the grid ends.
        TotalCapture's Vicon world and Human3.6M have the floor at z = 0; None disables.
    matte_step : carve on mattes decimated to every n-th pixel (``"auto"``: per pass, the largest
        step that keeps a voxel about 3 pixels wide; 1 for low-resolution mattes). The coarse
        pass does not need full-resolution images, and small images stay in the CPU cache.
    num_threads : worker threads of the voxeliser (None: the process default).

    A frame's mattes are a (K, H, W) array or torch tensor or a list of K (H_k, W_k) arrays or
    tensors, each of its camera's image size (uint8 0-255, bool, floats on [0, 1] or a 0/1
    integer mask, as for :func:`~deepfuse.multi_channel_volume`); a tensor on any device is
    copied to the host (the hull runs on the CPU; torch is not imported for numpy input).
    Decimated or not, they are refused as the voxeliser refuses them: any NaN or value off
    [0, 1] (the error names the matte and the row and column in it as passed), a shape other
    than the camera's.

    The object is reusable and picklable; the coarse grid's "seen" counts are computed once.
    Settings are checked here (ArgumentError / GridError naming the parameter): counts must be
    integers (``2.0`` is taken, ``1.5`` refused), sizes positive and finite, ``threshold`` in
    [0, 1], ``matte_step`` must leave every camera's decimated image a pixel.
    """

    def __init__(
        self,
        cameras: Sequence[Camera],
        area: CaptureArea | VoxelGrid | None = None,
        *,
        threshold: float = 0.5,
        min_views: int = 3,
        miss_tolerance: int = 1,
        largest_component: bool = True,
        refine: bool = True,
        refine_resolution: int = 32,
        refine_voxel_size: float = 70.0,
        refine_iterations: int = 2,
        statistic: str = "centroid",
        matte_step: int | str = "auto",
        floor: float | None = 0.0,
        num_threads: int | None = None,
    ) -> None:
        self.cameras = _cameras(cameras)
        if area is None:
            area = CaptureArea.from_cameras(self.cameras)
        if isinstance(area, VoxelGrid):
            if area.yaw != 0.0:
                raise ArgumentError("area: the capture-area grid must have yaw 0")
            area = CaptureArea(area.center, area.resolution, area.voxel_size)
        if not isinstance(area, CaptureArea):
            raise ArgumentError(f"area: expected a CaptureArea or VoxelGrid, got {type(area).__name__}")
        self.area = area
        self.threshold = check_threshold(threshold)
        self.min_views = as_int(min_views, "min_views", minimum=1)
        self.miss_tolerance = as_int(miss_tolerance, "miss_tolerance", minimum=0)
        if self.min_views > len(self.cameras):
            log.warning(
                "hull centre: min_views=%d is more than the %d cameras; no voxel can be occupied and every "
                "frame falls back", self.min_views, len(self.cameras),
            )  # fmt: skip
        self.largest_component = bool(largest_component)
        self.refine = bool(refine)
        self.refine_resolution = as_int(refine_resolution, "refine_resolution", minimum=1)
        self.refine_voxel_size = as_finite_float(refine_voxel_size, "refine_voxel_size", positive=True)
        if not math.isfinite(self.refine_resolution * self.refine_voxel_size):  # 32 x 1e308 mm: NaN voxel centres
            raise ArgumentError(
                f"refine_voxel_size: {self.refine_voxel_size!r} mm x {self.refine_resolution} voxels "
                f"(refine_resolution) is no finite grid side"
            )
        try:  # the grid's own limits (resolution <= 1024)
            VoxelGrid(self.area.center, 0.0, self.refine_resolution, self.refine_voxel_size)
        except GridError as exc:
            raise GridError(f"refine_resolution, refine_voxel_size: {exc}") from exc
        self.refine_iterations = as_int(refine_iterations, "refine_iterations", minimum=1)
        if not isinstance(statistic, str) or statistic not in ("centroid", "bbox"):
            raise ArgumentError(f"statistic: expected 'centroid' or 'bbox', got {statistic!r}")
        self.statistic = statistic
        self.num_threads = num_threads
        if isinstance(matte_step, str) and matte_step.strip().lower() == "auto":
            matte_step = "auto"
            steps = (_auto_step(self.cameras, self.area), _auto_step(self.cameras, self.area, self.refine_voxel_size))
        else:
            step = None if isinstance(matte_step, str) else int_value(matte_step)
            if step is None or step < 1:
                raise ArgumentError(f"matte_step: expected 'auto' or a positive integer, got {matte_step!r}")
            for c in self.cameras:
                if step // 2 >= min(c.width, c.height):
                    raise ArgumentError(
                        f"matte_step: {matte_step!r} leaves no pixel of camera {c.name!r} ({c.width} x {c.height})"
                    )
            steps = (step, step)
        self.matte_step = matte_step
        self.floor = None if floor is None else as_finite_float(floor, "floor")
        #: matte decimation of the (coarse, refine) passes
        self.steps: tuple[int, int] = steps
        self._cams: dict[int, list[Camera]] = {}
        self._ones: dict[int, list[np.ndarray]] = {}
        self._coarse_required: np.ndarray | None = None

    def config(self) -> dict:
        """JSON-serialisable settings (for manifests and reports)."""
        return {
            "area": self.area.to_dict(),
            "threshold": self.threshold,
            "min_views": self.min_views,
            "miss_tolerance": self.miss_tolerance,
            "largest_component": self.largest_component,
            "refine": self.refine,
            "refine_resolution": self.refine_resolution,
            "refine_voxel_size": self.refine_voxel_size,
            "refine_iterations": self.refine_iterations,
            "statistic": self.statistic,
            "matte_steps": list(self.steps),
            "floor": self.floor,
        }

    def __getstate__(self) -> dict:
        s = self.__dict__.copy()
        s["_ones"] = {}
        s["_cams"] = {}
        s["_coarse_required"] = None
        return s

    # --- internals ---------------------------------------------------------------------------
    def _cameras_at(self, step: int) -> list[Camera]:
        """Cameras of mattes decimated to every ``step``-th pixel from ``step // 2``: sample j
        of the decimated image is full-resolution pixel ``step // 2 + step * j``."""
        if step not in self._cams:
            self._cams[step] = [_decimated_camera(c, step) for c in self.cameras]
        return self._cams[step]

    def _ones_mattes(self, step: int) -> list[np.ndarray]:
        if step not in self._ones:
            self._ones[step] = [np.full((c.height, c.width), 255, dtype=np.uint8) for c in self._cameras_at(step)]
        return self._ones[step]

    def _frames(self, mattes: Sequence[Any], names: Sequence[str], step: int) -> list[Any]:
        """The N frames ready to carve with the first pass's decimation ``step``: torch tensors
        made numpy arrays and, for ``step`` > 1, every matte checked at full resolution as the
        voxeliser checks it (:func:`_checked_matte`), so that errors name ``names[f][c]`` and
        the place in the matte the caller passed. The decimated mattes hold every step-th
        pixel only: checked there, a NaN's row and column would be the decimated ones, a NaN or
        an out-of-range value between the samples would pass (the plain voxeliser refuses it),
        and the shape compared would be the decimated one (a matte one pixel too wide can
        decimate to the camera's decimated size). With ``step`` 1 the voxeliser sees the mattes
        themselves, and a refine pass runs only on frames the first pass has read whole."""
        k = len(self.cameras)
        out = []
        for f, frame in enumerate(mattes):
            frame = host_frame(frame, names[f])
            if step > 1:
                items = _frame_list(frame, names[f], k)
                frame = [
                    _checked_matte(m, f"{names[f]}[{c}]", cam) for c, (m, cam) in enumerate(zip(items, self.cameras))
                ]
            out.append(frame)
        return out

    def _decimate(self, frame: Any, step: int) -> Any:
        """Every ``step``-th pixel from ``step // 2`` of each matte of a frame from :meth:`_frames`."""
        if step == 1:
            return frame
        o = step // 2
        return [np.ascontiguousarray(np.asarray(m)[o::step, o::step]) for m in frame]

    def _required(self, grids: Sequence[VoxelGrid], step: int = 1) -> np.ndarray:
        """(N, R, R, R) uint8 foreground count a voxel needs (255 = never occupied)."""
        k = len(self.cameras)
        with _fits("visibility counts", len(grids), grids[0].resolution if grids else 0, k):
            seen = multi_channel_volume_batch(
                [self._ones_mattes(step)] * len(grids),
                self._cameras_at(step),
                list(grids),
                0.5,
                num_threads=self.num_threads,
            ).sum(axis=1, dtype=np.int16)
            # seen <= K, so a tolerance above K acts as K and min_views above K as K + 1 (no voxel can
            # be occupied); clamped, the settings fit the int16 counts (a huge one would overflow).
            tol, views = min(self.miss_tolerance, k), min(self.min_views, k + 1)
            req = np.maximum(seen - tol, np.minimum(seen, views))
            req[seen < views] = 255
            if self.floor is not None:  # below the floor the feet's cones still intersect: drop it
                for n, g in enumerate(grids):
                    z = g.center[2] + (np.arange(g.resolution) - (g.resolution - 1) / 2.0) * g.voxel_size
                    req[n, :, :, z < self.floor] = 255
            return req.astype(np.uint8)

    def _carve(
        self,
        mattes: Sequence[Any],
        grids: Sequence[VoxelGrid],
        required: np.ndarray,
        step: int = 1,
        *,
        reject_full: bool = False,
        names: Sequence[str] | None = None,
        decimated: bool = False,
    ) -> list[tuple[np.ndarray, int, bool]]:
        """Hull centroid (3,) world mm, voxel count (0: empty) and whether the hull filled every
        voxel that can be occupied, per frame. ``reject_full``: such a hull counts as empty.
        ``names``: what errors call each frame (None: ``mattes[f]``). ``decimated``: the frames
        are already decimated to ``step`` (:meth:`_decimate`; else they are here)."""
        frames = list(mattes) if decimated else [self._decimate(m, step) for m in mattes]
        with _fits("foreground counts", len(frames), required.shape[-1], len(self.cameras)):
            fg = mcv_batch_named(
                frames, self._cameras_at(step), list(grids), self.threshold, names, num_threads=self.num_threads
            )
            counts = fg.sum(axis=1, dtype=np.uint8)
            del fg
            occ = counts >= required  # required broadcasts over frames when (1, R, R, R)
            if reject_full:  # all-foreground mattes: every voxel that can be occupied is
                can = np.broadcast_to((required < 255).reshape(len(required), -1).sum(axis=1), (occ.shape[0],))
                full = occ.reshape(occ.shape[0], -1).sum(axis=1) == can
        out = []
        for f in range(occ.shape[0]):
            ii, jj, kk = (np.flatnonzero(occ[f].any(axis=ax)) for ax in ((1, 2), (0, 2), (0, 1)))
            if ii.size == 0 or (reject_full and full[f]):
                out.append((np.zeros(3), 0, bool(ii.size)))
                continue
            lo = np.array([ii[0], jj[0], kk[0]])
            m = occ[f, ii[0] : ii[-1] + 1, jj[0] : jj[-1] + 1, kk[0] : kk[-1] + 1]  # bounding box crop
            if self.largest_component:
                m = _largest_component(m)
            idx = np.nonzero(m)
            n = int(idx[0].size)
            if self.statistic == "bbox":  # robust bounding box: 2nd..98th percentile per axis
                centroid = lo + np.array([0.5 * sum(np.percentile(a, (2.0, 98.0))) for a in idx])
            else:
                centroid = lo + np.array([a.mean() for a in idx])
            out.append((grids[f].to_world(centroid), n, False))
        return out

    def hull(self, mattes: Any, grid: VoxelGrid | None = None) -> np.ndarray:
        """(R, R, R) bool occupied voxels of one frame's hull on ``grid`` (default the coarse
        area grid), before the largest-component step. mattes: (K, H, W) or K (H_k, W_k) arrays or
        tensors (see the class docstring); errors call them ``mattes[0]``, as :meth:`__call__`."""
        if grid is not None and not isinstance(grid, VoxelGrid):
            raise DTypeError(f"grid: expected a deepfuse.VoxelGrid or None, got {type(grid).__name__}")
        g = self.area.grid if grid is None else grid
        step = self.steps[0] if grid is None else 1
        frame = self._frames([mattes], ["mattes[0]"], step)[0]  # named as the frame of a batch of one
        req = self._required([g], step)
        with _fits("foreground counts", 1, g.resolution, len(self.cameras)):
            fg = multi_channel_volume_batch(
                [self._decimate(frame, step)], self._cameras_at(step), g, self.threshold, num_threads=self.num_threads
            )
            return fg[0].sum(axis=0, dtype=np.uint8) >= req[0]

    # --- public --------------------------------------------------------------------------------
    def __call__(self, mattes: Any, previous: Any = None, *, name: str | None = None) -> CenterResult:
        """Centre of one frame. mattes : (K, H, W) or a list of K (H_k, W_k), arrays or torch
        tensors (see the class docstring); previous : (3,) mm
        fallback for an empty hull; name : what errors call the frame, ``name[c]`` its camera c's
        matte (None, default: ``mattes[0]``, the frame of a batch of one, :meth:`batch`)."""
        return self.batch([mattes], previous=previous, names=None if name is None else [name])[0]

    def batch(
        self, mattes: Any, previous: Any = None, *, chain: bool = True, names: Sequence[str] | None = None
    ) -> list[CenterResult]:
        """Centres of N frames (one voxeliser call per pass for the whole batch).

        mattes : (N, K, H, W) array or tensor, or a sequence of N frames (each as for
        :meth:`__call__`). previous : (3,) mm fallback for an
        empty hull in the first frame; with ``chain`` each later frame falls back to the centre of
        the frame before it (tracking through dropouts), else every frame to ``previous``.
        A frame whose mattes are foreground everywhere falls back as an empty hull does.
        names : what errors about a frame's mattes call frame f, one name per frame (``names[f][c]``
        camera c's matte); None (default): ``mattes[f]``, ``mattes[f][c]``.
        """
        if mattes is None or isinstance(mattes, (str, bytes)):
            raise DTypeError(f"mattes: expected (N, K, H, W) mattes or a sequence of N frames, got {mattes!r}")
        if isinstance(mattes, memoryview):  # refused as multi_channel_volume_batch refuses it (np.asarray it)
            raise DTypeError("mattes: expected (N, K, H, W) mattes or a sequence of N frames, got memoryview")
        if _is_tensor(mattes):  # (N, K, H, W) on any device: one copy to the host
            mattes = _tensor_array(mattes, "mattes")
        try:
            frames = list(mattes)
        except TypeError:
            raise DTypeError(
                f"mattes: expected (N, K, H, W) mattes or a sequence of N frames, got {type(mattes).__name__}"
            ) from None
        prev = None if previous is None else _point(previous, "previous")
        n = len(frames)
        if names is None:  # frame f of the batch, in every pass (a refine pass sees some frames only)
            names = [f"mattes[{f}]" for f in range(n)]
        elif len(names) != n:
            raise ArgumentError(f"names: {_count(len(names), 'name')} for {_count(n, 'frame')} of mattes")
        if n == 0:
            return []
        frames = self._frames(frames, names, self.steps[0])
        coarse = self.area.grid
        if self._coarse_required is None:
            self._coarse_required = self._required([coarse], self.steps[0])
        first = self._carve(frames, [coarse] * n, self._coarse_required, self.steps[0], reject_full=True, names=names)
        centres: list[np.ndarray | None] = [c if k else None for c, k, _ in first]
        counts = [k for _, k, _ in first]
        refined = [False] * n
        todo = [f for f in range(n) if counts[f] > 0] if self.refine else []
        small = [self._decimate(frames[f], self.steps[1]) for f in todo]  # once for every refine pass
        for _ in range(self.refine_iterations):
            if not todo:
                break
            grids = []
            for f in todo:
                centre = centres[f]
                assert centre is not None  # todo holds the frames with a hull (k > 0), which have a centre
                grids.append(VoxelGrid(tuple(centre), 0.0, self.refine_resolution, self.refine_voxel_size))
            req = self._required(grids, self.steps[1])
            fine = self._carve(small, grids, req, self.steps[1], names=[names[f] for f in todo], decimated=True)
            for f, (fc, k, _) in zip(todo, fine):
                if k > 0:
                    centres[f], counts[f], refined[f] = fc, k, True
        out: list[CenterResult] = []
        for f in range(n):
            c = centres[f]
            if c is not None:
                r = CenterResult(
                    np.asarray(c, dtype=np.float64), "hull", "hull_refined" if refined[f] else "hull", counts[f], True
                )
            elif prev is not None:
                r = CenterResult(prev.copy(), "hull", "fallback_previous", 0, False)
            else:
                r = CenterResult(np.asarray(self.area.center, dtype=np.float64), "hull", "fallback_area", 0, False)
            if not r.ok:
                why = "hull fills the whole capture area (all-foreground mattes)" if first[f][2] else "empty hull"
                log.debug("hull centre: %s in frame %d of a batch; %s", why, f, r.source)
            out.append(r)
            if chain:
                prev = r.center
        return out


# --- one-call API ------------------------------------------------------------------------------
def grid_center(
    mode: str,
    *,
    mattes: Any = None,
    cameras: Sequence[Camera] | None = None,
    joints: Any = None,
    previous: Any = None,
    area: CaptureArea | VoxelGrid | None = None,
    threshold: float = 0.5,
    centerer: HullCenterer | None = None,
    full: bool = False,
) -> np.ndarray | CenterResult:
    """Grid centre of one frame, (3,) float64 world mm.

    mode : ``"gt"`` (root joint of ``joints`` (J, 3)), ``"gt_bbox"`` (centre of the joints'
        bounding box), ``"hull"`` (visual-hull centroid from ``mattes`` (K, H, W) and ``cameras``;
        ``previous`` is the fallback for an empty hull) or ``"previous"`` (``previous`` (3,) or
        (J, 3) -> its root; without it, the hull if mattes are given).
    area, threshold : hull settings (see :class:`HullCenterer`); pass ``centerer`` to reuse one
        (faster: its coarse-grid visibility is computed once).
    full : return the :class:`CenterResult` instead of the array.
    """
    m = _mode(mode)
    _check_centerer(centerer)
    if m in ("gt", "gt_bbox"):
        if joints is None:
            raise ArgumentError(f"joints: mode {m!r} needs the ground-truth joints (J, 3)")
        j = as_float_array(joints, "joints")
        if j.ndim != 2:
            raise ShapeError(f"joints: expected shape (J, 3), got {j.shape}")
        c = gt_center(j, "root" if m == "gt" else "bbox")
        r = CenterResult(c, m, "gt_root" if m == "gt" else "gt_bbox")
    elif m == "previous" and previous is not None:
        p = as_float_array(previous, "previous")
        c = _point(p, "previous") if p.size == 3 else _gt_center(p, "root", 0, "previous")
        r = CenterResult(c.copy(), m, "previous")
    else:
        if mattes is None:
            raise ArgumentError(
                f"mattes: mode {m!r} needs the mattes (and cameras){' or a previous estimate' if m == 'previous' else ''}"
            )
        hc = centerer if centerer is not None else HullCenterer(_cameras(cameras), area, threshold=threshold)
        r = hc(mattes, previous=None if m == "previous" else previous)
        r.mode = m
    return r if full else r.center


def grid_centers(
    mode: str,
    *,
    mattes: Any = None,
    cameras: Sequence[Camera] | None = None,
    joints: Any = None,
    estimates: Any = None,
    previous: Any = None,
    area: CaptureArea | VoxelGrid | None = None,
    threshold: float = 0.5,
    centerer: HullCenterer | None = None,
    return_info: bool = False,
) -> np.ndarray | tuple[np.ndarray, list[CenterResult]]:
    """Grid centres of a sequence of N frames, (N, 3) float64 world mm.

    mode ``gt`` / ``gt_bbox`` : from ``joints`` (N, J, 3).
    mode ``hull`` : from ``mattes`` ((N, K, H, W) or N frames) and ``cameras``; an empty hull
        falls back to the previous frame's centre (frame 0: ``previous``, else the area centre).
    mode ``previous`` : frame t uses the estimate of frame t-1, ``estimates`` (N, 3) or
        (N, J, 3) (root joint taken). Frame 0 uses ``previous`` if given, else its hull.
    return_info : also return the per-frame :class:`CenterResult` list.
    """
    m = _mode(mode)
    _check_centerer(centerer)
    if m in ("gt", "gt_bbox"):
        if joints is None:
            raise ArgumentError(f"joints: mode {m!r} needs the ground-truth joints (N, J, 3)")
        j = as_float_array(joints, "joints")
        if j.ndim != 3:
            raise ShapeError(f"joints: expected shape (N, J, 3), got {j.shape}")
        cs = gt_center(j, "root" if m == "gt" else "bbox")
        info = [CenterResult(c, m, "gt_root" if m == "gt" else "gt_bbox") for c in cs]
    elif m == "hull":
        if mattes is None:
            raise ArgumentError("mattes: mode 'hull' needs the mattes (and cameras)")
        hc = centerer if centerer is not None else HullCenterer(_cameras(cameras), area, threshold=threshold)
        info = hc.batch(mattes, previous=previous)
        cs = np.stack([r.center for r in info]) if info else np.zeros((0, 3))
    else:
        if estimates is None:
            raise ArgumentError("estimates: mode 'previous' needs the per-frame estimates (N, 3) or (N, J, 3)")
        e = as_float_array(estimates, "estimates")
        if e.ndim == 3:
            e = _gt_center(e, "root", 0, "estimates")
        if e.ndim != 2 or e.shape[1] != 3:
            raise ShapeError(f"estimates: expected shape (N, 3) or (N, J, 3), got {np.shape(estimates)}")
        check_finite(e, "estimates")
        n = e.shape[0]
        info = []
        if n:
            if previous is not None:
                info.append(CenterResult(_point(previous, "previous").copy(), m, "previous"))
            elif mattes is not None:
                if isinstance(mattes, (str, bytes, memoryview)):
                    raise DTypeError(
                        f"mattes: expected (N, K, H, W) mattes or a sequence of N frames, got {short_repr(mattes)}"
                    )
                try:
                    first = next(iter(mattes))
                except TypeError:
                    raise DTypeError(
                        f"mattes: expected (N, K, H, W) mattes or a sequence of N frames, got {type(mattes).__name__}"
                    ) from None
                except StopIteration:
                    raise ShapeError(
                        "mattes: no frame; mode 'previous' needs frame 0's mattes (or previous=)"
                    ) from None
                hc = centerer if centerer is not None else HullCenterer(_cameras(cameras), area, threshold=threshold)
                r = hc(first)
                r.mode = m
                info.append(r)
            else:
                raise ArgumentError("previous: mode 'previous' needs a centre for frame 0 (previous=) or its mattes")
            info += [CenterResult(e[t - 1].copy(), m, "previous") for t in range(1, n)]
        cs = np.stack([r.center for r in info]) if info else np.zeros((0, 3))
    return (cs, info) if return_info else cs


def _check_centerer(centerer: Any) -> None:
    if centerer is not None and not isinstance(centerer, HullCenterer):
        raise ArgumentError(f"centerer: expected a HullCenterer or None, got {type(centerer).__name__}")


@dataclass
class CenterTracker:
    """Live grid centring: the previous frame's estimate, re-seeded from the hull.

    ``center(mattes)`` returns the centre for the next frame: the last estimate passed to
    :meth:`update` when there is one (mode ``previous``), else the hull centroid. Every
    ``reseed_every`` frames (0: never) and whenever the last estimate is missing the hull is
    used. ``mode="hull"`` uses the hull every frame (previous centre as its fallback).

    Usage::

        tracker = CenterTracker(HullCenterer(cameras))
        for mattes in stream:
            c = tracker.center(mattes)            # (3,) mm
            joints = model(volume_around(c))      # (J, 3) mm
            tracker.update(joints)
    """

    centerer: HullCenterer
    mode: str = "previous"
    reseed_every: int = 0
    last: CenterResult | None = field(default=None, init=False)
    _estimate: np.ndarray | None = field(default=None, init=False, repr=False)
    _since_seed: int = field(default=0, init=False, repr=False)

    def __post_init__(self) -> None:
        if not callable(self.centerer):
            raise ArgumentError(f"CenterTracker.centerer: expected a HullCenterer, got {type(self.centerer).__name__}")
        self.mode = _mode(self.mode)
        if self.mode not in ("previous", "hull"):
            raise ArgumentError(f"CenterTracker.mode: expected 'previous' or 'hull', got {self.mode!r}")
        self.reseed_every = as_int(self.reseed_every, "CenterTracker.reseed_every", minimum=0)

    def center(self, mattes: Any, *, name: str | None = None) -> np.ndarray:
        """(3,) float64 world mm: the grid centre for this frame.

        mattes : (K, H, W) or a list of K (H_k, W_k) mattes of the frame, numpy arrays or torch
        tensors on any device, as for :class:`HullCenterer`; only carved when the hull is used (no usable last estimate, a
        reseed is due, or ``mode="hull"``); the previous centre is the hull's fallback. The
        :class:`CenterResult` is kept in :attr:`last`. name : what the hull's errors call the
        frame (:meth:`HullCenterer.__call__`; None, default: the centerer's own name)."""
        use_prev = (
            self.mode == "previous"
            and self._estimate is not None
            and not (self.reseed_every and self._since_seed >= self.reseed_every)
        )
        if use_prev:
            assert self._estimate is not None
            self.last = CenterResult(self._estimate.copy(), "previous", "previous")
            self._since_seed += 1
        else:
            fallback = None if self.last is None else self.last.center
            named = {} if name is None else {"name": name}  # a centerer of another kind may not take it
            self.last = self.centerer(mattes, previous=fallback, **named)
            self.last.mode = self.mode
            self._since_seed = 0
        return self.last.center

    def update(self, estimate: Any) -> None:
        """The frame's estimate: (3,) or (J, 3) mm (root joint taken); None, or a root with NaN or
        infinity (a failed prediction), forgets it (the next frame uses the hull)."""
        if estimate is None:
            self._estimate = None
            return
        e = as_float_array(estimate, "estimate")
        e = e.reshape(3) if e.size == 3 else _joints(e, "estimate")[..., 0, :]
        if e.shape != (3,):
            raise ShapeError(f"estimate: expected (3,) or (J, 3), got shape {np.shape(estimate)}")
        self._estimate = e.copy() if np.all(np.isfinite(e)) else None

    def reset(self) -> None:
        """Forget the last result and estimate (a new sequence): the next :meth:`center` uses the
        hull, without a previous centre to fall back to (an empty hull gives the capture-area
        centre)."""
        self.last = None
        self._estimate = None
        self._since_seed = 0
