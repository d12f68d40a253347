"""Skeleton videos: the predicted (and ground-truth) skeleton over the mattes of chosen cameras,
side by side with a 3D view, encoded to mp4 with PyAV.

Each frame is, left to right, one panel per chosen camera (its matte in grey, resampled to
``panel_height`` rows, the skeletons projected through that camera) and a square 3D panel (the
skeletons seen by a fixed virtual camera above and in front of the scene, over a floor grid of
500 mm squares, its scale written in a corner). A strip above the panels names them and gives
the colours: prediction orange, ground truth cyan (drawn first, so the prediction is on top
where they overlap).

Everything is drawn with numpy (the legend strip and the scale are drawn once with
matplotlib), so a frame takes a few milliseconds. Joints are world mm (+z up); lens distortion is applied by
:meth:`deepfuse.Camera.project`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from . import skeleton
from ._atomic import atomic_path
from .errors import ArgumentError, ShapeError
from .geometry import Camera
from .volumes import _prob_matte

__all__ = ["SkeletonRenderer", "render_sequence", "PRED_COLOR", "GT_COLOR"]

#: RGB colour of the predicted skeleton.
PRED_COLOR: tuple[int, int, int] = (255, 110, 0)
#: RGB colour of the ground-truth skeleton.
GT_COLOR: tuple[int, int, int] = (0, 220, 255)
_GRID_COLOR = (70, 70, 70)
_LABEL_COLOR = (150, 150, 150)
_HEADER = 22
#: Side of the 3D view's floor squares, mm.
_FLOOR_SQUARE = 500.0
#: Half sides (x, y, z) in mm of the box around each frame's mean joint that a crop always shows:
#: a standing person, so that a prediction far from the silhouette (an untrained or failing model)
#: still shows the matte around it instead of cutting the body off.
_BODY_HALF = np.array([400.0, 400.0, 1000.0])
#: Frame rates a video can have, Hz (both encoders accept these rates as exact fractions).
MIN_FPS, MAX_FPS = 1e-3, 1e4


def _draw_disc(img: np.ndarray, x: float, y: float, r: int, color: Sequence[int]) -> None:
    """Fill the square of half-side ``r`` px around pixel ``(round(x), round(y))`` (clipped)."""
    cx, cy = int(math.floor(x + 0.5)), int(math.floor(y + 0.5))
    h, w = img.shape[:2]
    x0, x1, y0, y1 = max(cx - r, 0), min(cx + r + 1, w), max(cy - r, 0), min(cy + r + 1, h)
    if x0 < x1 and y0 < y1:
        img[y0:y1, x0:x1] = color


def _line_pixels(p0: np.ndarray, p1: np.ndarray, w: int, h: int) -> np.ndarray | None:
    """(n, 2) int64 pixels ``(x, y)`` stepping from ``p0`` to ``p1`` (pixel coordinates), or None
    when an end is not finite or far outside the image (a point near the camera plane)."""
    if not (np.all(np.isfinite(p0)) and np.all(np.isfinite(p1))):
        return None
    lim = 4.0 * (w + h)
    if np.abs(p0).max() > lim or np.abs(p1).max() > lim:
        return None
    n = int(max(abs(p1[0] - p0[0]), abs(p1[1] - p0[1]))) + 1
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    return np.floor(p0 + t * (p1 - p0) + 0.5).astype(np.int64)


def _stamp(img: np.ndarray, pts: np.ndarray, half: int, color: Sequence[int]) -> None:
    """Paint the ``(2 * half + 1)``-px squares around each of the (n, 2) pixels ``pts`` (clipped)."""
    h, w = img.shape[:2]
    for dx in range(-half, half + 1):
        for dy in range(-half, half + 1):
            x, y = pts[:, 0] + dx, pts[:, 1] + dy
            ok = (x >= 0) & (x < w) & (y >= 0) & (y < h)
            img[y[ok], x[ok]] = color


def _draw_line(img: np.ndarray, p0: np.ndarray, p1: np.ndarray, half: int, color: Sequence[int]) -> None:
    """A segment ``p0 -> p1`` (pixel coordinates ``(x, y)``) ``2 * half + 1`` px thick, clipped."""
    pts = _line_pixels(np.asarray(p0, float), np.asarray(p1, float), img.shape[1], img.shape[0])
    if pts is not None:
        _stamp(img, pts, half, color)


def _draw_skeleton(img: np.ndarray, uv: np.ndarray, parents: Sequence[int], color: Sequence[int], half: int) -> None:
    """Bones then joint dots of one (J, 2) projected skeleton (NaN joints are skipped)."""
    h, w = img.shape[:2]
    lines = [_line_pixels(uv[p], uv[j], w, h) for j, p in enumerate(parents) if p >= 0]
    segs = [s for s in lines if s is not None]
    if segs:
        _stamp(img, np.concatenate(segs), half, color)
    for x, y in uv:
        if math.isfinite(x) and math.isfinite(y):
            _draw_disc(img, x, y, half + 2, color)


def _look_at(target: np.ndarray, extent: float, size: int, azim: float, elev: float) -> Camera:
    """A pinhole camera ``size`` x ``size`` px looking at ``target`` from azimuth/elevation
    (radians) so that a sphere of radius ``extent`` mm around it fills the view."""
    dist = 4.0 * extent
    d = np.array([math.cos(elev) * math.cos(azim), math.cos(elev) * math.sin(azim), math.sin(elev)])
    pos = target + dist * d
    fwd = -d
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    rot = np.stack([right, down, fwd])
    f = 0.5 * size / (1.15 * extent / dist)
    k = [[f, 0.0, (size - 1) / 2.0], [0.0, f, (size - 1) / 2.0], [0.0, 0.0, 1.0]]
    return Camera(k, rot, -rot @ pos, image_size=(size, size), name="3d view")


def _text_mask(text: str, width: int, height: int) -> np.ndarray:
    """(height, width) float coverage in [0, 1] of ``text`` (7 pt, left aligned, vertically
    centred), rendered once with matplotlib."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100.0
    fig = Figure(figsize=(width / dpi, height / dpi), dpi=dpi, facecolor="black")
    canvas = FigureCanvasAgg(fig)
    fig.text(4 / width, 0.5, text, color="white", fontsize=7, va="center")
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., 0].astype(np.float64) / 255.0


def _legend_strip(width: int, labels: Sequence[tuple[str, int]], with_gt: bool) -> np.ndarray:
    """(_HEADER, width, 3) uint8: panel names at their x offsets and the colour key (matplotlib, once)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100.0
    fig = Figure(figsize=(width / dpi, _HEADER / dpi), dpi=dpi, facecolor="black")
    canvas = FigureCanvasAgg(fig)
    for text, x in labels:
        fig.text((x + 4) / width, 0.5, text, color="white", fontsize=8, va="center")
    key = [("prediction", PRED_COLOR)] + ([("ground truth", GT_COLOR)] if with_gt else [])
    for i, (text, col) in enumerate(key[::-1]):
        fig.text(1 - (8 + 90 * i) / width, 0.5, "\u25a0 " + text, color=np.array(col) / 255, fontsize=8,
                 va="center", ha="right")  # fmt: skip
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _crop_points(scene: Any) -> np.ndarray | None:
    """(n, 3) world mm a crop must show: the ``scene`` points and the corners of a
    :data:`_BODY_HALF` box around each frame's mean joint (a (N, J, 3) scene has N frames, any
    other shape is one frame); None without a scene."""
    if scene is None:
        return None
    pts = np.asarray(scene, dtype=np.float64)
    frames = pts.reshape(-1, pts.shape[-2], 3) if pts.ndim >= 3 else pts.reshape(1, -1, 3)
    ok = np.all(np.isfinite(frames), axis=-1)
    counts = ok.sum(axis=1)
    keep = counts > 0
    means = np.where(ok[..., None], frames, 0.0).sum(axis=1)[keep] / counts[keep, None]
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * _BODY_HALF
    return np.concatenate([pts.reshape(-1, 3), (means[:, None, :] + corners).reshape(-1, 3)])


def _crop_box(cam: Camera, scene: Any) -> tuple[int, int, int, int]:
    """``(x0, y0, w, h)`` pixels of ``cam``'s image around the projection of ``scene`` (whole
    image without a scene or when it does not project into the image)."""
    full = (0, 0, cam.width, cam.height)
    if scene is None:
        return full
    uv = cam.project(np.asarray(scene, dtype=np.float64).reshape(-1, 3))
    uv = uv[np.all(np.isfinite(uv), axis=1)]
    if len(uv) == 0:
        return full
    lo = np.clip(uv.min(axis=0), 0, [cam.width - 1, cam.height - 1])
    hi = np.clip(uv.max(axis=0), 0, [cam.width - 1, cam.height - 1])
    size = np.maximum((hi - lo) * 1.5, [cam.height / 6, cam.height / 4])
    size[0] = min(max(size[0], 0.6 * size[1]), cam.width)  # not narrower than 3:5
    size[1] = min(size[1], cam.height)
    w, h = int(math.ceil(size[0])), int(math.ceil(size[1]))
    mid = 0.5 * (lo + hi)
    x0 = int(np.clip(round(mid[0] - w / 2), 0, cam.width - w))
    y0 = int(np.clip(round(mid[1] - h / 2), 0, cam.height - h))
    return x0, y0, w, h


def _crop_camera(cam: Camera, box: tuple[int, int, int, int]) -> Camera:
    """The camera whose image is the ``box`` ``(x0, y0, w, h)`` of ``cam``'s (principal point shifted)."""
    x0, y0, w, h = box
    k = cam.K.copy()
    k[0, 2] -= x0
    k[1, 2] -= y0
    return Camera(k, cam.R, cam.t, cam.dist, cam.dist_model, (w, h), cam.name)


def _resample_index(dst: Camera, box: tuple[int, int, int, int], factor: float) -> tuple[np.ndarray, np.ndarray]:
    """Source-image row and column of each pixel of a panel ``dst`` made from ``box`` scaled by
    ``factor`` (nearest pixel, consistent with :meth:`deepfuse.Camera.scaled`)."""
    x0, y0, w, h = box
    rows = y0 + np.minimum(((np.arange(dst.height) + 0.5) / factor).astype(np.int64), h - 1)
    cols = x0 + np.minimum(((np.arange(dst.width) + 0.5) / factor).astype(np.int64), w - 1)
    return rows, cols


class SkeletonRenderer:
    """Lays out and draws the frames of a skeleton video.

    cameras : the K cameras of the capture (channel order of the mattes).
    cameras_to_show : 1 to 4 distinct indices into ``cameras``.
    parents : parent index per joint (-1 for roots); default :data:`deepfuse.skeleton.TC_PARENTS`.
    panel_height : rows of every panel (camera panels keep their aspect ratio).
    scene : (..., 3) world mm points the 3D view must frame (e.g. all predicted joints of the
        sequence); the view looks at their centre from ``azim``/``elev`` degrees.
    show_3d : add the 3D panel.
    crop : show, of each camera, only a box around where ``scene`` projects (fixed for the
        sequence, 25 % margin), so the subject fills the panel; False or no ``scene``: whole images.
    body_box : the crop also holds a standing person's extent (0.8 x 0.8 x 2 m) around each
        frame's mean joint (a (N, J, 3) ``scene`` has N frames), so that the matte stays visible
        where the skeleton is off the silhouette (an untrained or failing model);
        :func:`render_sequence` sets it.

    After construction: ``panel_cameras`` (the chosen cameras rescaled to their panels, so
    ``panel_cameras[i].project(X) + (panel_x[i], top)`` is a point's pixel in the frame),
    ``panel_x``, ``top`` and ``size`` (W, H) of the frame (both even, as H.264 needs).
    """

    def __init__(self, cameras: Sequence[Camera], cameras_to_show: Sequence[int] = (0, 1, 2, 3), *,
                 parents: Sequence[int] | None = None, panel_height: int = 270, scene: Any = None,
                 show_3d: bool = True, crop: bool = True, azim: float = -60.0, elev: float = 25.0,
                 with_gt: bool = False, body_box: bool = False) -> None:  # fmt: skip
        self.cameras = tuple(cameras)
        show = [int(i) for i in cameras_to_show]
        if not 1 <= len(show) <= 4 or len(set(show)) != len(show) or not all(0 <= i < len(self.cameras) for i in show):
            raise ArgumentError(f"cameras_to_show: expected 1-4 distinct indices into {len(self.cameras)} cameras, got {show}")  # fmt: skip
        if int(panel_height) < 16:
            raise ArgumentError(f"panel_height: expected at least 16 rows, got {panel_height!r}")
        self.show = tuple(show)
        self.parents = tuple(skeleton.TC_PARENTS if parents is None else (int(p) for p in parents))
        hgt = int(panel_height)
        crop_points = None if not crop else _crop_points(scene) if body_box else scene
        self._crops = [_crop_box(self.cameras[i], crop_points) for i in show]
        self._factors = [hgt / box[3] for box in self._crops]
        self.panel_cameras = tuple(
            _crop_camera(self.cameras[i], box).scaled(f) for i, box, f in zip(show, self._crops, self._factors)
        )
        self.panel_x, x = [], 0
        for cam in self.panel_cameras:
            self.panel_x.append(x)
            x += cam.width
        self.view: Camera | None = None
        if show_3d:
            pts = np.zeros((1, 3)) if scene is None else np.asarray(scene, dtype=np.float64).reshape(-1, 3)
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            pts = np.zeros((1, 3)) if len(pts) == 0 else pts
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            self._floor = (float(lo[2]), lo[:2] - _FLOOR_SQUARE, hi[:2] + _FLOOR_SQUARE)
            extent = max(0.5 * float(np.linalg.norm(hi - lo)), 500.0)
            self.view = _look_at(0.5 * (lo + hi), extent, hgt, math.radians(azim), math.radians(elev))
            self.panel_x.append(x)
            x += hgt
        self.top = _HEADER
        self.size = (x + x % 2, hgt + _HEADER + (hgt + _HEADER) % 2)
        names = [(self.cameras[i].name, px) for i, px in zip(show, self.panel_x)]
        if self.view is not None:
            names.append(("3D view", self.panel_x[-1]))
        self._header = _legend_strip(self.size[0], names, with_gt)
        self._index = [_resample_index(c, b, f) for c, b, f in zip(self.panel_cameras, self._crops, self._factors)]
        self._view_bg = self._floor_grid(self.view) if self.view is not None else None

    def _floor_grid(self, view: Camera) -> np.ndarray:
        """(n, n, 3) uint8 background of the 3D panel: the floor grid seen by ``view`` (n x n px)."""
        n = view.height
        img = np.full((n, n, 3), 18, dtype=np.uint8)
        z, lo, hi = self._floor
        sq = _FLOOR_SQUARE
        lo, hi = np.floor(lo / sq) * sq, np.ceil(hi / sq) * sq
        for x in np.arange(lo[0], hi[0] + 1, sq):
            uv = view.project([[x, lo[1], z], [x, hi[1], z]])
            _draw_line(img, uv[0], uv[1], 0, _GRID_COLOR)
        for y in np.arange(lo[1], hi[1] + 1, sq):
            uv = view.project([[lo[0], y, z], [hi[0], y, z]])
            _draw_line(img, uv[0], uv[1], 0, _GRID_COLOR)
        if n >= 100:  # the scale, bottom left (a smaller panel has no room for it)
            alpha = _text_mask(f"floor squares {sq / 1000:g} m", min(n, 160), 14)[..., None]
            h, w = alpha.shape[:2]
            corner = img[n - h :, :w].astype(np.float64)
            img[n - h :, :w] = np.round(corner * (1 - alpha) + np.array(_LABEL_COLOR) * alpha).astype(np.uint8)
        return img

    def _check_pose(self, pose: Any, name: str) -> np.ndarray:
        p = np.asarray(pose, dtype=np.float64)
        if p.shape != (len(self.parents), 3):
            raise ShapeError(f"{name}: expected shape ({len(self.parents)}, 3), got {p.shape}")
        return p

    def _matte_panel(self, i: int, mattes: Any) -> np.ndarray:
        cam = self.panel_cameras[i]
        if mattes is None:
            return np.zeros((cam.height, cam.width, 3), dtype=np.uint8)
        if len(mattes) != len(self.cameras):
            raise ShapeError(f"mattes: {len(mattes)} mattes for {len(self.cameras)} cameras")
        m = np.asarray(mattes[self.show[i]])
        src = self.cameras[self.show[i]]
        if m.shape != (src.height, src.width):
            raise ShapeError(f"mattes[{self.show[i]}]: expected ({src.height}, {src.width}) for {src.name}, got {m.shape}")  # fmt: skip
        rows, cols = self._index[i]
        if m.dtype != np.uint8:  # bool, 0/1 integer or [0, 1] float mattes, checked as the hull does
            m = np.rint(_prob_matte(m, f"mattes[{self.show[i]}]", src) * 255.0).astype(np.uint8)
        grey = (40 + m[rows][:, cols].astype(np.uint16) * 150 // 255).astype(np.uint8)
        return np.repeat(grey[..., None], 3, axis=2)

    def frame(self, mattes: Any, pred: Any, gt: Any = None) -> np.ndarray:
        """One (H, W, 3) uint8 RGB frame. mattes : K (H_k, W_k) mattes (a (K, H, W) array or a
        list; uint8 0..255, bool, 0/1 integer or float on [0, 1]) or None for black panels;
        pred, gt : (J, 3) world mm (gt optional; NaN joints and bones touching them are not
        drawn)."""
        layers = [(self._check_pose(gt, "joints_gt"), GT_COLOR)] if gt is not None else []
        layers.append((self._check_pose(pred, "joints_pred"), PRED_COLOR))
        w, h = self.size
        out = np.zeros((h, w, 3), dtype=np.uint8)
        out[: self.top] = self._header
        for i, cam in enumerate(self.panel_cameras):
            panel = self._matte_panel(i, mattes)
            for pose, col in layers:
                _draw_skeleton(panel, cam.project(pose, num_threads=1), self.parents, col, 1)
            x = self.panel_x[i]
            out[self.top : self.top + cam.height, x : x + cam.width] = panel
        if self.view is not None:
            assert self._view_bg is not None  # drawn in __init__ whenever there is a 3D view
            panel = self._view_bg.copy()
            for pose, col in layers:
                _draw_skeleton(panel, self.view.project(pose, num_threads=1), self.parents, col, 1)
            x, n = self.panel_x[-1], self.view.height
            out[self.top : self.top + n, x : x + n] = panel
        return out


def _video_rate(fps: Any) -> Fraction:
    """``fps`` (Hz, :data:`MIN_FPS` .. :data:`MAX_FPS`) as the exact fraction the stream is given
    (8.571... Hz, 60 Hz at stride 7, is 60/7, not 9), else :class:`ArgumentError` naming ``fps``."""
    try:
        rate = float(fps)
    except (TypeError, ValueError, OverflowError):
        rate = math.nan
    if isinstance(fps, bool) or not MIN_FPS <= rate <= MAX_FPS:
        raise ArgumentError(f"fps: expected a frame rate of {MIN_FPS:g} to {MAX_FPS:g} Hz, got {fps!r}")
    return Fraction(rate).limit_denominator(65535)  # MPEG-4 time bases have 16-bit terms


def _open_stream(container: Any, size: tuple[int, int], fps: Fraction) -> Any:
    errors = []
    for codec in ("libx264", "mpeg4"):
        try:
            st = container.add_stream(codec, rate=fps)
        except Exception as exc:
            errors.append(f"{codec}: {type(exc).__name__}: {exc}")
            continue
        st.width, st.height = size
        st.pix_fmt = "yuv420p"
        if codec == "libx264":
            st.options = {"crf": "20", "preset": "veryfast"}
        else:
            st.bit_rate = 4_000_000
        return st
    raise RuntimeError(f"no usable video encoder (libx264 or mpeg4) in this PyAV build ({'; '.join(errors)})")


def render_sequence(
    path_mp4: str | os.PathLike,
    mattes_per_frame: Iterable[Any] | None,
    cameras: Sequence[Camera],
    joints_pred: Any,
    joints_gt: Any = None,
    *,
    parents: Sequence[int] | None = None,
    cameras_to_show: Sequence[int] = (0, 1, 2, 3),
    fps: float = 25.0,
    panel_height: int = 270,
    show_3d: bool = True,
    crop: bool = True,
) -> Path:
    """Write an mp4 of the predicted skeleton over the mattes of ``cameras_to_show``, plus a 3D view.

    mattes_per_frame : N items (an iterable, consumed once), each the K mattes of a frame
        (``Sample.mattes``: (K, H, W) or a list of (H_k, W_k)); None for black camera panels.
    cameras : the K cameras. joints_pred : (N, J, 3) world mm; joints_gt : optional (N, J, 3)
        world mm, drawn in :data:`GT_COLOR` under the prediction (:data:`PRED_COLOR`).
    parents : parent per joint (default :data:`deepfuse.skeleton.TC_PARENTS`; pass
        your own table for other skeletons). fps : frame rate of the video in Hz,
        :data:`MIN_FPS` .. :data:`MAX_FPS`, kept exactly (a capture's rate over a stride).
    panel_height, show_3d, crop : see :class:`SkeletonRenderer` (the scene is all the joints;
        a crop also holds a standing person around each frame's joints, ``body_box``).
    The file is H.264 (mpeg4 where this PyAV has no libx264), yuv420p, written atomically.
    Returns the path.
    """
    import av

    pred = np.asarray(joints_pred, dtype=np.float64)
    if pred.ndim != 3 or pred.shape[-1] != 3 or len(pred) == 0:
        raise ShapeError(f"joints_pred: expected a non-empty (N, J, 3) array, got {pred.shape}")
    gt = None if joints_gt is None else np.asarray(joints_gt, dtype=np.float64)
    if gt is not None and gt.shape != pred.shape:
        raise ShapeError(f"joints_gt: expected shape {pred.shape} like joints_pred, got {gt.shape}")
    rate = _video_rate(fps)
    scene = pred if gt is None else np.concatenate([pred, gt])
    r = SkeletonRenderer(cameras, cameras_to_show, parents=parents, panel_height=panel_height, scene=scene,
                         show_3d=show_3d, crop=crop, with_gt=gt is not None, body_box=True)  # fmt: skip
    mattes_iter = iter([None] * len(pred)) if mattes_per_frame is None else iter(mattes_per_frame)
    count = 0
    with atomic_path(path_mp4) as tmp:
        with av.open(str(tmp), "w", format="mp4") as container:
            st = _open_stream(container, r.size, rate)
            for n, mattes in enumerate(mattes_iter):
                if n >= len(pred):
                    raise ShapeError(f"mattes_per_frame: more frames than the {len(pred)} of joints_pred")
                img = r.frame(mattes, pred[n], None if gt is None else gt[n])
                vf = av.VideoFrame.from_ndarray(img, format="rgb24").reformat(format="yuv420p")
                for pkt in st.encode(vf):
                    container.mux(pkt)
                count += 1
            if count != len(pred):
                raise ShapeError(f"mattes_per_frame: {count} frames but joints_pred has {len(pred)}")
            for pkt in st.encode():
                container.mux(pkt)
    return Path(path_mp4)
