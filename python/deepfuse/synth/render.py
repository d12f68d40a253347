"""Vectorised numpy renderer of capsule bodies into binary mattes, with background-subtraction noise.

Each capsule (two world end points with radii) is projected into each camera as a 2D "cone
capsule": the segment between the projected end points, with a radius interpolated linearly
between the depth-scaled end radii (``f * r / z``). A pixel (centre at integer coordinates) is
foreground if its distance to the segment is within the interpolated radius. All (image, capsule)
pairs of a chunk of frames are bucketed by the size of their pixel bounding box and evaluated in
a few large numpy operations, then scattered into the output images.

Noise like a real background subtractor:

* ragged edges: the radius is perturbed by a smooth random field (pixels), so silhouette
  boundaries wobble by a few pixels;
* holes: pixels where a second smooth field exceeds a threshold are dropped from the body
  (a few percent of the area, in blobs a few pixels wide);
* small false-positive blobs in the background (some at fixed "trouble spots" per camera);
* lossy video compression, applied by the writer (:mod:`deepfuse.synth.writers`).

The noise fields drift slowly with time so holes and edges are temporally coherent, as they are
for a real subtractor (and as video codecs expect).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import gaussian_filter

from ..errors import ArgumentError
from ..geometry import Camera

__all__ = ["MatteNoise", "MatteRenderer", "project_points"]

_BUCKETS = np.concatenate(
    [
        np.arange(4, 65, 4),
        np.arange(72, 129, 8),
        np.arange(144, 257, 16),
        np.arange(288, 513, 32),
        np.arange(576, 1025, 64),
        np.arange(1152, 4097, 128),
    ]
)
_NEAR = 100.0  # mm: capsules with an end closer than this to a camera plane are skipped


@dataclass(frozen=True)
class MatteNoise:
    """Matte noise settings. Pixel sizes are in full-resolution (1920-wide) pixels and scale with
    the render resolution.

    edge_px : std of the boundary perturbation. edge_scale_px : its correlation length.
    hole_fraction : fraction of body pixels dropped. hole_scale_px : hole blob size.
    blob_rate : expected false-positive blobs per image. blob_radius_px : (min, max) blob radius.
    spots : fixed trouble spots per camera (half of the blobs appear near one).
    drift_px : how far the noise fields move per frame.
    """

    edge_px: float = 3.0
    edge_scale_px: float = 8.0
    hole_fraction: float = 0.025
    hole_scale_px: float = 14.0
    blob_rate: float = 0.8
    blob_radius_px: tuple[float, float] = (3.0, 14.0)
    spots: int = 2
    drift_px: float = 1.5

    @classmethod
    def none(cls) -> MatteNoise:
        """No noise at all (clean mattes)."""
        return cls(edge_px=0.0, hole_fraction=0.0, blob_rate=0.0)

    def to_dict(self) -> dict:
        """Dict of the fields (``blob_radius_px`` stays a tuple; JSON-serialisable);
        ``MatteNoise(**d)`` rebuilds an equal object (there is no ``from_dict``)."""
        return asdict(self)


def _bucket(x: np.ndarray) -> np.ndarray:
    return np.searchsorted(_BUCKETS, x)


def _noise_texture(rng: np.random.Generator, size: int, sigma: float) -> np.ndarray:
    """(size, size) float32 smooth periodic noise with unit standard deviation."""
    w = rng.standard_normal((size, size))
    f = gaussian_filter(w, max(sigma, 0.5), mode="wrap")
    f /= f.std() + 1e-12
    return f.astype(np.float32)


def project_points(cameras: list[Camera], points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection (no distortion) of world points into each camera.

    points : (..., 3) mm. Returns ``(uv (K, ..., 2), depth (K, ...))`` in pixels / mm. Pure numpy
    (the generator's cameras have no distortion), matching :meth:`deepfuse.Camera.project`.
    """
    pts = np.asarray(points, dtype=np.float64)
    uvs, zs = [], []
    for cam in cameras:
        if cam.dist_model != "none":
            raise ArgumentError(
                f"project_points: camera {cam.name} has distortion model {cam.dist_model!r}; only 'none' is supported"
            )
        xc = pts @ cam.R.T + cam.t
        z = xc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = xc[..., 0] / z
            y = xc[..., 1] / z
        K = cam.K
        u = K[0, 0] * x + K[0, 1] * y + K[0, 2]
        v = K[1, 1] * y + K[1, 2]
        uv = np.stack([u, v], axis=-1)
        uv[z <= 0] = np.nan
        uvs.append(uv)
        zs.append(z)
    return np.stack(uvs), np.stack(zs)


class MatteRenderer:
    """Render capsule bodies into ``(F, K, H, W)`` uint8 mattes (0 background, 255 foreground).

    cameras : list of K :class:`deepfuse.Camera` (all the same image size, no distortion), at the
    render resolution. rng : the generator's stream for the noise. noise : :class:`MatteNoise`.
    render_scale : render width / 1920 (scales the noise's pixel sizes).
    """

    def __init__(
        self,
        cameras: list[Camera],
        rng: np.random.Generator,
        noise: MatteNoise | None = None,
        render_scale: float = 0.25,
    ):
        if not cameras:
            raise ArgumentError("MatteRenderer: need at least one camera")
        sizes = {c.image_size for c in cameras}
        if len(sizes) != 1:
            raise ArgumentError(f"MatteRenderer: all cameras must have the same image size, got {sorted(sizes)}")
        self.cameras = list(cameras)
        self.width, self.height = cameras[0].image_size
        self.noise = noise if noise is not None else MatteNoise()
        self.scale = float(render_scale)
        self.R = np.stack([c.R for c in cameras])
        self.t = np.stack([c.t for c in cameras])
        self.fx = np.array([c.K[0, 0] for c in cameras])
        self.fy = np.array([c.K[1, 1] for c in cameras])
        self.skew = np.array([c.K[0, 1] for c in cameras])
        self.cx = np.array([c.K[0, 2] for c in cameras])
        self.cy = np.array([c.K[1, 2] for c in cameras])
        for c in cameras:
            if c.dist_model != "none":
                raise ArgumentError(f"MatteRenderer: camera {c.name} has distortion; only 'none' is supported")
        nz = self.noise
        k = len(cameras)
        self.tex_size = 512
        self.edge_tex = _noise_texture(rng, self.tex_size, nz.edge_scale_px * self.scale)
        self.hole_tex = _noise_texture(rng, self.tex_size, nz.hole_scale_px * self.scale)
        # threshold of a unit Gaussian that leaves hole_fraction above it
        self.hole_thr = float(np.quantile(self.hole_tex, 1.0 - nz.hole_fraction)) if nz.hole_fraction > 0 else np.inf
        self.tex_origin = rng.integers(0, self.tex_size, (k, 2))
        ang = rng.uniform(0, 2 * math.pi, k)
        self.tex_vel = nz.drift_px * self.scale * np.stack([np.cos(ang), np.sin(ang)], axis=1)
        self.spots = np.stack(
            [rng.uniform(0, self.width, (k, max(nz.spots, 1))), rng.uniform(0, self.height, (k, max(nz.spots, 1)))],
            axis=-1,
        )
        self.rng = rng

    # ------------------------------------------------------------------------------------------
    def _primitives(self, a: np.ndarray, b: np.ndarray, r: np.ndarray):
        """Projected capsules of a chunk: dict of flat arrays, one entry per visible (image, capsule)."""
        f, c = a.shape[:2]
        k = len(self.cameras)
        xa = np.einsum("kij,fcj->fkci", self.R, a) + self.t[None, :, None, :]
        xb = np.einsum("kij,fcj->fkci", self.R, b) + self.t[None, :, None, :]
        za, zb = xa[..., 2], xb[..., 2]
        ok = (za > _NEAR) & (zb > _NEAR)
        za_s = np.where(ok, za, 1.0)
        zb_s = np.where(ok, zb, 1.0)
        fx = self.fx[None, :, None]
        fy = self.fy[None, :, None]
        ua = fx * xa[..., 0] / za_s + self.skew[None, :, None] * xa[..., 1] / za_s + self.cx[None, :, None]
        va = fy * xa[..., 1] / za_s + self.cy[None, :, None]
        ub = fx * xb[..., 0] / zb_s + self.skew[None, :, None] * xb[..., 1] / zb_s + self.cx[None, :, None]
        vb = fy * xb[..., 1] / zb_s + self.cy[None, :, None]
        fm = 0.5 * (fx + fy)
        ra = fm * r[None, None, :, 0] / za_s
        rb = fm * r[None, None, :, 1] / zb_s
        img = np.broadcast_to((np.arange(f)[:, None] * k + np.arange(k)[None, :])[:, :, None], (f, k, c))
        sel = ok.reshape(-1)
        prims = {
            "img": img.reshape(-1)[sel],
            "ua": ua.reshape(-1)[sel], "va": va.reshape(-1)[sel],
            "ub": ub.reshape(-1)[sel], "vb": vb.reshape(-1)[sel],
            "ra": ra.reshape(-1)[sel], "rb": rb.reshape(-1)[sel],
        }  # fmt: skip
        prims["body"] = np.ones(prims["img"].shape, dtype=bool)
        return prims

    def _blobs(self, f: int, frame0: int):
        nz = self.noise
        k = len(self.cameras)
        if nz.blob_rate <= 0:
            return None
        rng = self.rng
        counts = rng.poisson(nz.blob_rate, f * k)
        m = int(counts.sum())
        img = np.repeat(np.arange(f * k), counts)
        cam = img % k
        near_spot = rng.random(m) < 0.5
        spot = self.spots[cam, rng.integers(0, self.spots.shape[1], m)]
        uni = np.stack([rng.uniform(0, self.width, m), rng.uniform(0, self.height, m)], axis=1)
        centre = np.where(near_spot[:, None], spot + rng.normal(0, 6 * self.scale * 4, (m, 2)), uni)
        lo, hi = nz.blob_radius_px
        rad = rng.uniform(lo, hi, m) * self.scale
        elong = rng.normal(0, 1, (m, 2)) * rad[:, None] * 0.7
        return {
            "img": img, "ua": centre[:, 0] - elong[:, 0], "va": centre[:, 1] - elong[:, 1],
            "ub": centre[:, 0] + elong[:, 0], "vb": centre[:, 1] + elong[:, 1],
            "ra": rad, "rb": rad * rng.uniform(0.5, 1.0, m), "body": np.zeros(m, dtype=bool),
        }  # fmt: skip

    def render(self, a: np.ndarray, b: np.ndarray, r: np.ndarray, frame0: int = 0) -> np.ndarray:
        """Render a chunk of frames.

        a, b : (F, C, 3) capsule end points, world mm; r : (C, 2) radii in mm at a and b.
        frame0 : index of the chunk's first frame in the sequence (moves the noise fields).
        Returns (F, K, H, W) uint8.
        """
        a = np.asarray(a, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        f = a.shape[0]
        k = len(self.cameras)
        H, W = self.height, self.width
        out = np.zeros(f * k * H * W, dtype=np.uint8)
        prims = self._primitives(a, b, np.asarray(r, dtype=np.float64))
        blobs = self._blobs(f, frame0)
        if blobs is not None:
            prims = {key: np.concatenate([prims[key], blobs[key]]) for key in prims}
        if prims["img"].size == 0:
            return out.reshape(f, k, H, W)
        nz = self.noise
        amp = nz.edge_px * self.scale
        margin = 2.5 * amp + 0.5
        ua, va, ub, vb, ra, rb = (prims[n].astype(np.float32) for n in ("ua", "va", "ub", "vb", "ra", "rb"))
        x0 = np.floor(np.minimum(ua - ra, ub - rb) - margin)
        x1 = np.ceil(np.maximum(ua + ra, ub + rb) + margin)
        y0 = np.floor(np.minimum(va - ra, vb - rb) - margin)
        y1 = np.ceil(np.maximum(va + ra, vb + rb) + margin)
        x0 = np.clip(x0, 0, W - 1)
        y0 = np.clip(y0, 0, H - 1)
        x1 = np.clip(x1, -1, W - 1)
        y1 = np.clip(y1, -1, H - 1)
        keep = (x1 >= x0) & (y1 >= y0) & np.isfinite(ua) & np.isfinite(ub)
        # frame-dependent texture offset per image
        img = prims["img"]
        fi = img // k + frame0
        ci = img % k
        org = self.tex_origin[ci] + np.floor(self.tex_vel[ci] * fi[:, None]).astype(np.int64)
        ox = org[:, 0] % self.tex_size
        oy = org[:, 1] % self.tex_size
        w = (x1 - x0 + 1).astype(np.int64)
        h = (y1 - y0 + 1).astype(np.int64)
        bw = _bucket(w)
        bh = _bucket(h)
        key = bh * 1024 + bw
        idx_keep = np.flatnonzero(keep)
        order = idx_keep[np.argsort(key[idx_keep], kind="stable")]
        keys = key[order]
        bounds = np.flatnonzero(np.diff(keys)) + 1
        groups = np.split(order, bounds)
        mask = self.tex_size - 1
        edge_flat = self.edge_tex.reshape(-1)
        hole_flat = self.hole_tex.reshape(-1)
        for g in groups:
            if g.size == 0:
                continue
            gh = int(_BUCKETS[bh[g[0]]])
            gw = int(_BUCKETS[bw[g[0]]])
            # split large groups into cache-sized passes (~64k pixels)
            step = max(1, (1 << 16) // (gh * gw))
            for s in range(0, g.size, step):
                sub = g[s : s + step]
                self._fill(out, sub, gh, gw, x0, y0, x1, y1, ua, va, ub, vb, ra, rb, ox, oy, prims, amp, mask,
                           edge_flat, hole_flat)  # fmt: skip
        return out.reshape(f, k, H, W)

    def _fill(
        self, out, sub, gh, gw, x0, y0, x1, y1, ua, va, ub, vb, ra, rb, ox, oy, prims, amp, mask, edge_flat, hole_flat
    ):
        H, W = self.height, self.width
        T = self.tex_size
        xs = np.arange(gw, dtype=np.float32)
        ys = np.arange(gh, dtype=np.float32)
        bx = x0[sub]
        by = y0[sub]
        # pixel offsets from the capsule start, separable: (m, 1, gw) and (m, gh, 1)
        dx = (bx - ua[sub])[:, None, None] + xs[None, None, :]
        dy = (by - va[sub])[:, None, None] + ys[None, :, None]
        ex = (ub[sub] - ua[sub])[:, None, None]
        ey = (vb[sub] - va[sub])[:, None, None]
        inv_l2 = 1.0 / np.maximum(ex * ex + ey * ey, np.float32(1e-6))
        tt = dx * (ex * inv_l2) + dy * (ey * inv_l2)  # (m, gh, gw)
        np.maximum(tt, 0.0, out=tt)
        np.minimum(tt, 1.0, out=tt)
        qx = tt * ex
        np.subtract(dx, qx, out=qx)
        qy = tt * ey
        np.subtract(dy, qy, out=qy)
        np.multiply(qx, qx, out=qx)
        np.multiply(qy, qy, out=qy)
        d2 = np.add(qx, qy, out=qx)
        rad = np.multiply(tt, (rb[sub] - ra[sub])[:, None, None], out=tt)
        np.add(rad, ra[sub][:, None, None], out=rad)
        # texture index, separable in rows and columns
        ix = (
            bx.astype(np.int32)[:, None] + np.arange(gw, dtype=np.int32)[None, :] + ox[sub].astype(np.int32)[:, None]
        ) & mask
        iy = (
            (by.astype(np.int32)[:, None] + np.arange(gh, dtype=np.int32)[None, :] + oy[sub].astype(np.int32)[:, None])
            & mask
        ) * T
        tix = iy[:, :, None] + ix[:, None, :]
        if amp > 0:
            rad += np.float32(amp) * edge_flat[tix]
        inside = d2 <= np.multiply(rad, np.abs(rad), out=qy)
        if np.isfinite(self.hole_thr):
            holes = hole_flat[tix] > self.hole_thr
            holes &= prims["body"][sub][:, None, None]
            inside &= ~holes
        # stay inside the (clipped) bounding box = inside the image
        colok = np.arange(gw)[None, :] <= (x1[sub] - bx)[:, None]
        rowok = np.arange(gh)[None, :] <= (y1[sub] - by)[:, None]
        inside &= colok[:, None, :]
        inside &= rowok[:, :, None]
        i, yy, xx = np.nonzero(inside)
        base = prims["img"][sub].astype(np.int64) * (H * W) + by.astype(np.int64) * W + bx.astype(np.int64)
        out[base[i] + yy * W + xx] = 255
