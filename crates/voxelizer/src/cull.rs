//! Exact hierarchical culling for the multi-channel volume and the probabilistic visual hull.
//!
//! Most voxels' answers are decided by large uniform regions of a matte. Per camera the grid is
//! visited in blocks (16^3, halved down to 4^3); for each block a conservative rectangle of the
//! pixels its voxel centres can round to is computed ([`Projector::bound_corners`] for the
//! top-level blocks, [`Projector::bound8`] for the 8 children of a block at once, one per vector
//! lane) and looked up in a table of the thresholded matte ([`Table`]): a rectangle without
//! foreground writes 0, a rectangle entirely inside the image and entirely foreground writes 1,
//! anything else descends; a 4^3 block that is still undecided is marked, and the marked blocks
//! are then computed voxel by voxel, in runs along j, with exactly the arithmetic of the plain
//! kernel in [`crate::volumes`]. The result is therefore bit-identical to the plain kernel
//! whenever the rectangle is conservative. Where a block size almost never decides its block
//! (noise-like mattes), its parents stop descending ([`Yield`]); that changes only which path
//! computes a voxel.
//!
//! Both kernels run the instruction-set variant of the call's [`Exec`] (`DEEPFUSE_KERNEL`, see
//! [`crate::exec`]) and poll its cancel flag between top-level blocks. The scratch
//! tables of the multi-channel kernel (a byte per cropped matte pixel, a flag per 4^3 block)
//! are allocated fallibly, kept per worker thread between calls, and shrunk once a worker's
//! channels have long needed much less (`Scratch::trim`).
//!
//! # Why the rectangle is conservative
//! A block's voxel centres lie in a box of voxel indices, on which the camera coordinates
//! `(x, y, z)` are affine. Over the box, `z` lies in `[z0 - dz, z0 + dz]` (centre value plus the
//! sum of `|coefficient| x half extent`); if that range is in front of the camera, then for any
//! `c`, `x / z = c + (x - c z) / z`, where `x - c z` is again affine with a range found the same
//! way, and a range divided by a positive range is bounded by its endpoint quotients. With `c`
//! the ratio at the box centre the numerator is small and the enclosure of every centre's
//! normalised coordinate `x / z` (likewise `y / z`) is tight. For large blocks the 8 corners are
//! used instead: the perspective image of the box is the convex hull of the corners' images.
//! The distortion polynomial is then bounded over that box by interval arithmetic (an enclosure
//! of the real-valued polynomial whatever its monotonicity, so strong and folding distortion are
//! covered), and the intrinsics map the intervals to pixel coordinates `u + 0.5`, `v + 0.5`
//! whose floors bound the pixel index.
//!
//! Floating point: the kernel evaluates each of these steps in float64 with a handful of
//! roundings, each of relative size `2^-53`; the error of such an evaluation is bounded by a
//! small multiple (`n u`, `n < 30`) of the same expression evaluated with absolute values.
//! Every interval below is widened by `1e-9` times that absolute-value magnitude (a factor of
//! about 10^6 above the bound, which also covers the roundings of the interval computation
//! itself), so the rectangle contains the pixel the kernel computes, not only the exact one.
//! Blocks closer than that margin to the camera plane, and non-finite bounds, are never
//! decided: they descend, and at the leaf level take the exact per-voxel path.

use std::cell::RefCell;

use crate::alloc::{try_filled, try_resize};
use crate::camera::{Camera, Coeffs, MODEL_H36M, MODEL_NONE, MODEL_OPENCV, MODEL_RADIAL};
use crate::error::Result;
use crate::exec::{isa_variants, Cancel, Exec, Isa};
use crate::grid::{Affine, Grid};
use crate::volumes::{ExactPixel, Matte, PackedMatte, ProbMatte, OUTSIDE};

/// Edge of the top-level blocks (voxels).
const TOP: usize = 16;
/// Edge of the blocks computed voxel by voxel when still undecided.
const LEAF: usize = 4;
/// Voxels per vector of the exact pass (8 float64 lanes of AVX-512).
const LANES: usize = 8;
/// Relative widening of every bound (see the module documentation).
const MARGIN: f64 = 1e-9;

/// Minimum and maximum without NaN handling (cheaper than `f64::min`, and vectorisable). The
/// bound never meets a NaN: see [`Projector::bound`].
#[inline(always)]
fn fmin(a: f64, b: f64) -> f64 {
    if a < b {
        a
    } else {
        b
    }
}

#[inline(always)]
fn fmax(a: f64, b: f64) -> f64 {
    if a > b {
        a
    } else {
        b
    }
}

/// A closed interval `[lo, hi]` of reals.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Iv {
    lo: f64,
    hi: f64,
}

impl Iv {
    fn new(lo: f64, hi: f64) -> Self {
        Iv { lo, hi }
    }
    fn c(x: f64) -> Self {
        Iv { lo: x, hi: x }
    }
    fn add(self, o: Iv) -> Iv {
        Iv::new(self.lo + o.lo, self.hi + o.hi)
    }
    fn mul(self, o: Iv) -> Iv {
        let (a, b, c, d) = (self.lo * o.lo, self.lo * o.hi, self.hi * o.lo, self.hi * o.hi);
        Iv::new(fmin(fmin(a, b), fmin(c, d)), fmax(fmax(a, b), fmax(c, d)))
    }
    fn scale(self, s: f64) -> Iv {
        if s >= 0.0 {
            Iv::new(self.lo * s, self.hi * s)
        } else {
            Iv::new(self.hi * s, self.lo * s)
        }
    }
    fn sq(self) -> Iv {
        let (a, b) = (self.lo * self.lo, self.hi * self.hi);
        let lo = if self.lo <= 0.0 && self.hi >= 0.0 {
            0.0
        } else {
            fmin(a, b)
        };
        Iv::new(lo, fmax(a, b))
    }
    fn widen(self, e: f64) -> Iv {
        Iv::new(self.lo - e, self.hi + e)
    }
    fn mag(self) -> f64 {
        fmax(self.lo.abs(), self.hi.abs())
    }
    fn is_finite(self) -> bool {
        self.lo.is_finite() && self.hi.is_finite()
    }
}

/// Inclusive pixel-index ranges (unclipped; clamped to `[-1, W]` x `[-1, H]`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct PixRect {
    pub c0: i64,
    pub c1: i64,
    pub r0: i64,
    pub r1: i64,
    /// Every voxel of the block lands inside the image (and is in front of the camera).
    pub inside: bool,
}

/// What the bound says about a block of voxels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum View {
    /// Every voxel centre is behind the camera (all 0).
    Behind,
    /// No usable bound (the block straddles the camera plane, or the bound is not finite).
    Unknown,
    /// Every voxel centre is in front of the camera and rounds to a pixel of this rectangle
    /// (or to a position outside the image).
    Pixels(PixRect),
}

/// A half-open block of voxel indices.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Block {
    pub i: (usize, usize),
    pub j: (usize, usize),
    pub k: (usize, usize),
}

/// One camera seen from one grid: the affine voxel -> camera map and the intrinsics.
pub(crate) struct Projector<'a> {
    cam: &'a Camera,
    a: Affine,
    model: u8,
    c: Coeffs,
    /// Per camera axis: `|origin| + (R - 1)(|ex| + |ey| + |ez|)`, the magnitude of any voxel's
    /// camera coordinate evaluation.
    mag: [f64; 3],
    /// The magnitudes are finite and far from overflow, so no corner coordinate overflows.
    finite: bool,
}

impl<'a> Projector<'a> {
    pub(crate) fn new(cam: &'a Camera, grid: &Grid) -> Self {
        let a = grid.camera_affine(&cam.r, &cam.t);
        // The plain kernel's specialisation (zero coefficients select cheaper, identical models).
        let (model, c) = cam.dist.specialised();
        let n = grid.resolution.saturating_sub(1) as f64;
        let mag = [0, 1, 2].map(|d| a.origin[d].abs() + n * (a.ex[d].abs() + a.ey[d].abs() + a.ez[d].abs()));
        let finite = mag.iter().all(|&m| m < 1e300);
        Projector {
            cam,
            a,
            model,
            c,
            mag,
            finite,
        }
    }

    /// Conservative view of the block `b` (non-empty), by the centred quotient (tight for
    /// blocks small against their distance; see the module documentation).
    #[inline(always)]
    pub(crate) fn bound(&self, b: &Block) -> View {
        self.bound8(&[*b; 8])[0]
    }

    /// [`Projector::bound`] of 8 blocks at once, one per vector lane.
    ///
    /// No NaN reaches a decided lane, so the NaN-blind [`fmin`] / [`fmax`] are exact here: the
    /// camera coordinates are bounded by `mag` (finite), a lane is only used if `z > 1e-300`
    /// over its box (so the quotients are finite or infinite, never NaN), and every later
    /// interval endpoint is bounded in magnitude by the absolute-value evaluation (`xm`, `mx`,
    /// ...) that is checked to be finite; a product `inf * 0` could only occur where that
    /// evaluation overflowed. Lanes never mix.
    #[inline(always)]
    pub(crate) fn bound8(&self, bs: &[Block; 8]) -> [View; 8] {
        if !self.finite {
            return [View::Unknown; 8];
        }
        let a = &self.a;
        // Centre and half extents of each box of voxel centres, in index units.
        let (mut ci, mut hi, mut cj, mut hj, mut ck, mut hk) =
            ([0.0; 8], [0.0; 8], [0.0; 8], [0.0; 8], [0.0; 8], [0.0; 8]);
        for (n, b) in bs.iter().enumerate() {
            let mid = |(lo, hi): (usize, usize)| (0.5 * (lo + hi - 1) as i64 as f64, 0.5 * (hi - 1 - lo) as i64 as f64);
            (ci[n], hi[n]) = mid(b.i);
            (cj[n], hj[n]) = mid(b.j);
            (ck[n], hk[n]) = mid(b.k);
        }
        let (mut xc, mut yc, mut zc, mut dz) = ([0.0; 8], [0.0; 8], [0.0; 8], [0.0; 8]);
        for n in 0..8 {
            xc[n] = a.origin.x + a.ex.x * ci[n] + a.ey.x * cj[n] + a.ez.x * ck[n];
            yc[n] = a.origin.y + a.ex.y * ci[n] + a.ey.y * cj[n] + a.ez.y * ck[n];
            zc[n] = a.origin.z + a.ex.z * ci[n] + a.ey.z * cj[n] + a.ez.z * ck[n];
            dz[n] = a.ex.z.abs() * hi[n] + a.ey.z.abs() * hj[n] + a.ez.z.abs() * hk[n];
        }
        // x / z = cx + (x - cx z) / z for the centre's ratio cx: the numerator is an affine
        // function of the indices that is small over the box, so dividing its range by the
        // range of z is tight, and the identity holds for any cx (its rounding is immaterial;
        // so are the reciprocals' roundings, far below the margin).
        let mut zmin = [0.0; 8];
        let (mut x, mut y) = (IvL::splat(0.0), IvL::splat(0.0));
        for n in 0..8 {
            zmin[n] = zc[n] - dz[n];
            let (izmin, izmax) = (1.0 / zmin[n], 1.0 / (zc[n] + dz[n]));
            let inv = 1.0 / zc[n];
            let (cx, cy) = (xc[n] * inv, yc[n] * inv);
            let ratio = |c: f64, q0: f64, qx: f64, qy: f64, qz: f64| {
                let dq = qx.abs() * hi[n] + qy.abs() * hj[n] + qz.abs() * hk[n];
                let (qlo, qhi) = (q0 - dq, q0 + dq);
                let lo = if qlo >= 0.0 { qlo * izmax } else { qlo * izmin };
                let up = if qhi >= 0.0 { qhi * izmin } else { qhi * izmax };
                (c + lo, c + up)
            };
            (x.lo[n], x.hi[n]) = ratio(
                cx,
                xc[n] - cx * zc[n],
                a.ex.x - cx * a.ex.z,
                a.ey.x - cx * a.ey.z,
                a.ez.x - cx * a.ez.z,
            );
            (y.lo[n], y.hi[n]) = ratio(
                cy,
                yc[n] - cy * zc[n],
                a.ex.y - cy * a.ex.z,
                a.ey.y - cy * a.ey.z,
                a.ez.y - cy * a.ez.z,
            );
        }
        let px = self.to_pixels8(x, y, &zmin);
        let ez = fmax(MARGIN * self.mag[2], 1e-300);
        let mut out = [View::Unknown; 8];
        for n in 0..8 {
            out[n] = if zc[n] + dz[n] < -ez {
                View::Behind
            } else if zmin[n] <= ez {
                View::Unknown
            } else {
                px[n]
            };
        }
        out
    }

    /// Conservative view of the block `b` (non-empty) from its 8 corner centres: their
    /// quotients' bounding box (the perspective image of the block is the convex hull of the
    /// corners' images). Tighter than [`Projector::bound`] for blocks large against their
    /// distance (the whole grid); 8 divisions instead of 1.
    pub(crate) fn bound_corners(&self, b: &Block) -> View {
        if !self.finite {
            return View::Unknown;
        }
        let a = &self.a;
        let fi = [b.i.0 as i64 as f64, (b.i.1 - 1) as i64 as f64];
        let fj = [b.j.0 as i64 as f64, (b.j.1 - 1) as i64 as f64];
        let fk = [b.k.0 as i64 as f64, (b.k.1 - 1) as i64 as f64];
        let mut p = [[0.0f64; 3]; 8];
        for (n, q) in p.iter_mut().enumerate() {
            for (d, v) in q.iter_mut().enumerate() {
                *v = a.origin[d] + a.ex[d] * fi[n & 1] + a.ey[d] * fj[(n >> 1) & 1] + a.ez[d] * fk[n >> 2];
            }
        }
        let zmin = p.iter().fold(f64::INFINITY, |m, q| fmin(m, q[2]));
        let zmax = p.iter().fold(f64::NEG_INFINITY, |m, q| fmax(m, q[2]));
        let ez = fmax(MARGIN * self.mag[2], 1e-300);
        if zmax < -ez {
            return View::Behind;
        }
        if zmin <= ez {
            return View::Unknown;
        }
        let mut x = Iv::new(f64::INFINITY, f64::NEG_INFINITY);
        let mut y = x;
        for q in &p {
            let inv = 1.0 / q[2];
            let (xn, yn) = (q[0] * inv, q[1] * inv);
            x = Iv::new(fmin(x.lo, xn), fmax(x.hi, xn));
            y = Iv::new(fmin(y.lo, yn), fmax(y.hi, yn));
        }
        self.to_pixels(x, y, zmin)
    }

    /// The bound suited to a block of nominal edge `s`: corners for the top-level blocks,
    /// the centred quotient below.
    #[inline(always)]
    pub(crate) fn view(&self, b: &Block, s: usize) -> View {
        if s >= TOP {
            self.bound_corners(b)
        } else {
            self.bound(b)
        }
    }

    /// The pixel rectangle of normalised coordinates `x` x `y` (exact enclosures of the block's
    /// voxel centres), `zmin` the least depth: widened for the kernel's rounding, distorted,
    /// mapped through the intrinsics.
    #[inline(always)]
    fn to_pixels(&self, x: Iv, y: Iv, zmin: f64) -> View {
        let (xm, ym) = (x.mag(), y.mag());
        let en = MARGIN * ((self.mag[0] + self.mag[1] + (xm + ym) * self.mag[2]) / zmin + xm + ym);
        if !en.is_finite() {
            return View::Unknown;
        }
        let (x, y) = (x.widen(en), y.widen(en));
        let Some((xd, yd)) = self.distort_interval(x, y) else {
            return View::Unknown;
        };
        let cam = self.cam;
        let u = xd.scale(cam.fx).add(yd.scale(cam.skew)).add(Iv::c(cam.cx + 0.5));
        let v = yd.scale(cam.fy).add(Iv::c(cam.cy + 0.5));
        let u = u.widen(MARGIN * (cam.fx.abs() * xd.mag() + cam.skew.abs() * yd.mag() + cam.cx.abs() + 1.0));
        let v = v.widen(MARGIN * (cam.fy.abs() * yd.mag() + cam.cy.abs() + 1.0));
        if !(u.is_finite() && v.is_finite()) {
            return View::Unknown;
        }
        let (w, h) = (cam.width as f64, cam.height as f64);
        let clamp = |t: f64, n: f64| fmin(fmax(t.floor(), -1.0), n) as i64;
        let c0 = clamp(u.lo, w);
        let c1 = clamp(u.hi, w);
        let r0 = clamp(v.lo, h);
        let r1 = clamp(v.hi, h);
        let inside = c0 >= 0 && r0 >= 0 && c1 < cam.width as i64 && r1 < cam.height as i64;
        View::Pixels(PixRect { c0, c1, r0, r1, inside })
    }

    /// Enclosures of the distorted coordinates over the box `x` x `y`, widened by the rounding
    /// margin of the kernel's evaluation; `None` if the absolute-value evaluation overflows.
    #[inline(always)]
    fn distort_interval(&self, x: Iv, y: Iv) -> Option<(Iv, Iv)> {
        let c = &self.c;
        let (xa, ya) = (x.mag(), y.mag());
        if !(xa.is_finite() && ya.is_finite()) {
            return None;
        }
        if self.model == MODEL_NONE {
            return Some((x, y));
        }
        let r2 = x.sq().add(y.sq());
        let r2a = xa * xa + ya * ya;
        let radial = Iv::c(1.0).add(r2.mul(Iv::c(c.k1).add(r2.mul(Iv::c(c.k2).add(r2.scale(c.k3))))));
        let rada = 1.0 + r2a * (c.k1.abs() + r2a * (c.k2.abs() + r2a * c.k3.abs()));
        let (xd, yd, mx, my) = if self.model == MODEL_RADIAL {
            (x.mul(radial), y.mul(radial), xa * rada, ya * rada)
        } else if self.model == MODEL_H36M {
            let f = radial.add(y.scale(c.p1).add(x.scale(c.p2)));
            let fa = rada + c.p1.abs() * ya + c.p2.abs() * xa;
            (
                x.mul(f).add(r2.scale(c.p2)),
                y.mul(f).add(r2.scale(c.p1)),
                xa * fa + c.p2.abs() * r2a,
                ya * fa + c.p1.abs() * r2a,
            )
        } else {
            let xy = x.mul(y);
            (
                x.mul(radial)
                    .add(xy.scale(2.0 * c.p1))
                    .add(r2.add(x.sq().scale(2.0)).scale(c.p2)),
                y.mul(radial)
                    .add(r2.add(y.sq().scale(2.0)).scale(c.p1))
                    .add(xy.scale(2.0 * c.p2)),
                xa * rada + 2.0 * c.p1.abs() * xa * ya + c.p2.abs() * (r2a + 2.0 * xa * xa),
                ya * rada + c.p1.abs() * (r2a + 2.0 * ya * ya) + 2.0 * c.p2.abs() * xa * ya,
            )
        };
        if !(mx.is_finite() && my.is_finite()) {
            return None;
        }
        Some((xd.widen(MARGIN * mx), yd.widen(MARGIN * my)))
    }
}

impl Projector<'_> {
    /// [`Projector::to_pixels`] of 8 lanes (lanes whose inputs are unusable come out `Unknown`
    /// or garbage; the caller discards those by their depth).
    #[inline(always)]
    fn to_pixels8(&self, x: IvL, y: IvL, zmin: &L8) -> [View; 8] {
        let cam = self.cam;
        let (xm, ym) = (x.mag(), y.mag());
        let mut en = [0.0; 8];
        for n in 0..8 {
            en[n] = MARGIN * ((self.mag[0] + self.mag[1] + (xm[n] + ym[n]) * self.mag[2]) / zmin[n] + xm[n] + ym[n]);
        }
        let (x, y) = (x.widen(&en), y.widen(&en));
        let (xd, yd, mx, my) = self.distort_interval8(x, y);
        let u = xd.scale(cam.fx).add(yd.scale(cam.skew)).addc(cam.cx + 0.5);
        let v = yd.scale(cam.fy).addc(cam.cy + 0.5);
        let (xdm, ydm) = (xd.mag(), yd.mag());
        let (w, h) = (cam.width as f64, cam.height as f64);
        let mut out = [View::Unknown; 8];
        for n in 0..8 {
            let eu = MARGIN * (cam.fx.abs() * xdm[n] + cam.skew.abs() * ydm[n] + cam.cx.abs() + 1.0);
            let ev = MARGIN * (cam.fy.abs() * ydm[n] + cam.cy.abs() + 1.0);
            let (ulo, uhi, vlo, vhi) = (u.lo[n] - eu, u.hi[n] + eu, v.lo[n] - ev, v.hi[n] + ev);
            let finite = en[n].is_finite()
                && xm[n].is_finite()
                && ym[n].is_finite()
                && mx[n].is_finite()
                && my[n].is_finite()
                && ulo.is_finite()
                && uhi.is_finite()
                && vlo.is_finite()
                && vhi.is_finite();
            if !finite {
                continue;
            }
            let clamp = |t: f64, m: f64| fmin(fmax(t.floor(), -1.0), m) as i64;
            let (c0, c1, r0, r1) = (clamp(ulo, w), clamp(uhi, w), clamp(vlo, h), clamp(vhi, h));
            let inside = c0 >= 0 && r0 >= 0 && c1 < cam.width as i64 && r1 < cam.height as i64;
            out[n] = View::Pixels(PixRect { c0, c1, r0, r1, inside });
        }
        out
    }

    /// [`Projector::distort_interval`] of 8 lanes, widened, with the absolute-value magnitudes
    /// `(mx, my)` (checked by the caller).
    #[inline(always)]
    fn distort_interval8(&self, x: IvL, y: IvL) -> (IvL, IvL, L8, L8) {
        let c = &self.c;
        let (xa, ya) = (x.mag(), y.mag());
        if self.model == MODEL_NONE {
            return (x, y, xa, ya);
        }
        let r2 = x.sq().add(y.sq());
        // 1 + r2 (k1 + r2 (k2 + r2 k3))
        let radial = r2.mul(r2.mul(r2.scale(c.k3).addc(c.k2)).addc(c.k1)).addc(1.0);
        let mut r2a = [0.0; 8];
        let mut rada = [0.0; 8];
        for n in 0..8 {
            r2a[n] = xa[n] * xa[n] + ya[n] * ya[n];
            rada[n] = 1.0 + r2a[n] * (c.k1.abs() + r2a[n] * (c.k2.abs() + r2a[n] * c.k3.abs()));
        }
        let (mut mx, mut my) = ([0.0; 8], [0.0; 8]);
        let (xd, yd) = if self.model == MODEL_RADIAL {
            for n in 0..8 {
                mx[n] = xa[n] * rada[n];
                my[n] = ya[n] * rada[n];
            }
            (x.mul(radial), y.mul(radial))
        } else if self.model == MODEL_H36M {
            let f = radial.add(y.scale(c.p1).add(x.scale(c.p2)));
            for n in 0..8 {
                let fa = rada[n] + c.p1.abs() * ya[n] + c.p2.abs() * xa[n];
                mx[n] = xa[n] * fa + c.p2.abs() * r2a[n];
                my[n] = ya[n] * fa + c.p1.abs() * r2a[n];
            }
            (x.mul(f).add(r2.scale(c.p2)), y.mul(f).add(r2.scale(c.p1)))
        } else {
            let xy = x.mul(y);
            for n in 0..8 {
                let (xa, ya, r2a) = (xa[n], ya[n], r2a[n]);
                mx[n] = xa * rada[n] + 2.0 * c.p1.abs() * xa * ya + c.p2.abs() * (r2a + 2.0 * xa * xa);
                my[n] = ya * rada[n] + c.p1.abs() * (r2a + 2.0 * ya * ya) + 2.0 * c.p2.abs() * xa * ya;
            }
            (
                x.mul(radial)
                    .add(xy.scale(2.0 * c.p1))
                    .add(r2.add(x.sq().scale(2.0)).scale(c.p2)),
                y.mul(radial)
                    .add(r2.add(y.sq().scale(2.0)).scale(c.p1))
                    .add(xy.scale(2.0 * c.p2)),
            )
        };
        let (mut ex, mut ey) = ([0.0; 8], [0.0; 8]);
        for n in 0..8 {
            ex[n] = MARGIN * mx[n];
            ey[n] = MARGIN * my[n];
        }
        (xd.widen(&ex), yd.widen(&ey), mx, my)
    }
}

/// 8 lanes of float64.
type L8 = [f64; 8];

/// 8 intervals, one per lane (see [`Iv`]).
#[derive(Clone, Copy, Debug)]
struct IvL {
    lo: L8,
    hi: L8,
}

// Lane-by-lane loops over fixed arrays are what the vectoriser turns into whole-vector code.
#[allow(clippy::needless_range_loop)]
impl IvL {
    #[inline(always)]
    fn splat(x: f64) -> Self {
        IvL { lo: [x; 8], hi: [x; 8] }
    }
    #[inline(always)]
    fn add(self, o: IvL) -> IvL {
        let mut r = self;
        for n in 0..8 {
            r.lo[n] += o.lo[n];
            r.hi[n] += o.hi[n];
        }
        r
    }
    #[inline(always)]
    fn addc(self, c: f64) -> IvL {
        let mut r = self;
        for n in 0..8 {
            r.lo[n] += c;
            r.hi[n] += c;
        }
        r
    }
    #[inline(always)]
    fn mul(self, o: IvL) -> IvL {
        let mut r = self;
        for n in 0..8 {
            let (a, b, c, d) = (
                self.lo[n] * o.lo[n],
                self.lo[n] * o.hi[n],
                self.hi[n] * o.lo[n],
                self.hi[n] * o.hi[n],
            );
            r.lo[n] = fmin(fmin(a, b), fmin(c, d));
            r.hi[n] = fmax(fmax(a, b), fmax(c, d));
        }
        r
    }
    #[inline(always)]
    fn scale(self, s: f64) -> IvL {
        let mut r = self;
        for n in 0..8 {
            let (a, b) = (self.lo[n] * s, self.hi[n] * s);
            (r.lo[n], r.hi[n]) = if s >= 0.0 { (a, b) } else { (b, a) };
        }
        r
    }
    #[inline(always)]
    fn sq(self) -> IvL {
        let mut r = self;
        for n in 0..8 {
            let (a, b) = (self.lo[n] * self.lo[n], self.hi[n] * self.hi[n]);
            r.lo[n] = if self.lo[n] <= 0.0 && self.hi[n] >= 0.0 {
                0.0
            } else {
                fmin(a, b)
            };
            r.hi[n] = fmax(a, b);
        }
        r
    }
    #[inline(always)]
    fn widen(self, e: &L8) -> IvL {
        let mut r = self;
        for n in 0..8 {
            r.lo[n] -= e[n];
            r.hi[n] += e[n];
        }
        r
    }
    #[inline(always)]
    fn mag(&self) -> L8 {
        let mut m = [0.0; 8];
        for n in 0..8 {
            m[n] = fmax(self.lo[n].abs(), self.hi[n].abs());
        }
        m
    }
}

/// Decision for one block and one camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Class {
    /// Every voxel reads a background pixel or none at all.
    Bg,
    /// Every voxel reads a foreground pixel inside the image.
    Fg,
    Mixed,
}

/// Column-wise running counts (mod 256) of a predicate over a crop of an image:
/// `rows[y * w + x]` = number of pixels `(x0 + x, y0 + y')` with `y' < y` that satisfy it.
/// A column segment of height `h <= 255` holds no such pixel iff its two counts are equal, and
/// only such pixels iff they differ by `h`.
pub(crate) struct Table<'b> {
    x0: i64,
    y0: i64,
    w: i64,
    h: i64,
    rows: &'b [u8],
    /// Inclusive pixel window `(c0, c1, r0, r1)` outside which every pixel is background (a
    /// packed matte's crop; unbounded for a full matte): a rectangle is foreground only inside it.
    fg: (i64, i64, i64, i64),
}

/// A pixel rectangle `(x0, y0, w, h)`.
pub(crate) type Crop = (usize, usize, usize, usize);

/// `EXPAND[b]` = the 8 pixels of a packed byte `b`, most significant bit first, as 0/1 bytes.
static EXPAND: [[u8; 8]; 256] = {
    let mut t = [[0u8; 8]; 256];
    let mut b = 0;
    while b < 256 {
        let mut n = 0;
        while n < 8 {
            t[b][n] = ((b >> (7 - n)) & 1) as u8;
            n += 1;
        }
        b += 1;
    }
    t
};

/// Pixel rectangle `[x0, x0 + w) x [y0, y0 + h)` holding every pixel any voxel of the grid can
/// read (the grid's bound clipped to the image; the whole image without a usable bound).
/// `None` if no voxel reads any pixel.
pub(crate) fn crop(p: &Projector, grid: &Grid) -> Option<(usize, usize, usize, usize)> {
    let r = grid.resolution;
    let (w, h) = (p.cam.width as i64, p.cam.height as i64);
    match p.bound_corners(&Block {
        i: (0, r),
        j: (0, r),
        k: (0, r),
    }) {
        View::Behind => None,
        View::Unknown => Some((0, 0, w as usize, h as usize)),
        View::Pixels(pr) => {
            let (c0, c1, r0, r1) = (pr.c0.max(0), pr.c1.min(w - 1), pr.r0.max(0), pr.r1.min(h - 1));
            (c0 <= c1 && r0 <= r1).then(|| (c0 as usize, r0 as usize, (c1 - c0 + 1) as usize, (r1 - r0 + 1) as usize))
        }
    }
}

impl<'b> Table<'b> {
    /// Bytes of the table over a crop `(x0, y0, w, h)`.
    pub(crate) fn len_for(crop: (usize, usize, usize, usize)) -> usize {
        (crop.3 + 1) * crop.2
    }

    /// Build into `buf` (at least [`Table::len_for`] bytes, allocated fallibly by the caller)
    /// the table of `pred` over the crop `(x0, y0, w, h)` of a row-major image `width` pixels
    /// wide.
    #[inline(always)]
    pub(crate) fn build<T: Copy>(
        buf: &'b mut [u8],
        crop: (usize, usize, usize, usize),
        data: &[T],
        width: usize,
        pred: impl Fn(T) -> bool,
    ) -> Table<'b> {
        let (x0, y0, w, h) = crop;
        // Only row 0 needs zeros; the others are written below before they are read.
        buf[..w].fill(0);
        for y in 0..h {
            let src = &data[(y0 + y) * width + x0..][..w];
            let (done, rest) = buf.split_at_mut((y + 1) * w);
            let prev = &done[y * w..];
            for ((o, &p), &s) in rest[..w].iter_mut().zip(prev).zip(src) {
                *o = p.wrapping_add(pred(s) as u8);
            }
        }
        Table {
            x0: x0 as i64,
            y0: y0 as i64,
            w: w as i64,
            h: h as i64,
            rows: &buf[..(h + 1) * w],
            fg: (i64::MIN, i64::MAX, i64::MIN, i64::MAX),
        }
    }

    /// Build into `buf` the table of foreground over `region` (inside `pm`'s crop) of the
    /// bit-packed matte `pm`; `row` is scratch space of at least `8 * ceil(pm.w / 8)` bytes.
    /// Pixels outside `pm`'s crop are background (the table's foreground window).
    #[inline(always)]
    pub(crate) fn build_packed(buf: &'b mut [u8], row: &mut [u8], region: Crop, pm: &PackedMatte) -> Table<'b> {
        let (x0, y0, w, h) = region;
        let stride = pm.w.div_ceil(8);
        let off = x0 - pm.x0;
        buf[..w].fill(0);
        // Only the bytes holding the region's columns are expanded.
        let (b0, b1) = (off / 8, (off + w).div_ceil(8));
        for y in 0..h {
            let bits = &pm.bits[(y0 + y - pm.y0) * stride..][b0..b1];
            for (px, &b) in row.chunks_exact_mut(8).zip(bits) {
                px.copy_from_slice(&EXPAND[b as usize]);
            }
            let src = &row[off - 8 * b0..][..w];
            let (done, rest) = buf.split_at_mut((y + 1) * w);
            let prev = &done[y * w..];
            for ((o, &p), &s) in rest[..w].iter_mut().zip(prev).zip(src) {
                *o = p.wrapping_add(s);
            }
        }
        let fg = (
            pm.x0 as i64,
            (pm.x0 + pm.w) as i64 - 1,
            pm.y0 as i64,
            (pm.y0 + pm.h) as i64 - 1,
        );
        Table {
            x0: x0 as i64,
            y0: y0 as i64,
            w: w as i64,
            h: h as i64,
            rows: &buf[..(h + 1) * w],
            fg,
        }
    }

    /// Classify the pixels of `r` (clipped to the crop).
    #[inline(always)]
    pub(crate) fn classify(&self, r: &PixRect) -> Class {
        let c0 = r.c0.max(self.x0);
        let c1 = r.c1.min(self.x0 + self.w - 1);
        let r0 = r.r0.max(self.y0);
        let r1 = r.r1.min(self.y0 + self.h - 1);
        if c0 > c1 || r0 > r1 {
            return Class::Bg;
        }
        let n = (c1 - c0 + 1) as usize;
        let hgt = r1 - r0 + 1;
        if hgt > 255 {
            return Class::Mixed;
        }
        let top = ((r0 - self.y0) * self.w + (c0 - self.x0)) as usize;
        let bot = top + (hgt * self.w) as usize;
        let (a, b) = (&self.rows[top..top + n], &self.rows[bot..bot + n]);
        if a == b {
            return Class::Bg;
        }
        let hb = hgt as u8;
        let (f0, f1, g0, g1) = self.fg;
        let in_fg = r.c0 >= f0 && r.c1 <= f1 && r.r0 >= g0 && r.r1 <= g1;
        if r.inside && in_fg && a.iter().zip(b).all(|(&x, &y)| y.wrapping_sub(x) == hb) {
            return Class::Fg;
        }
        Class::Mixed
    }

    /// [`Table::classify`] of the view of a block (`Unknown` is `Mixed`).
    #[inline(always)]
    pub(crate) fn classify_view(&self, v: &View) -> Class {
        match v {
            View::Behind => Class::Bg,
            View::Unknown => Class::Mixed,
            View::Pixels(r) => self.classify(r),
        }
    }
}

/// Split `b` (nominal edge `s`) into its up to 8 children of nominal edge `s / 2`.
#[inline(always)]
fn children(b: &Block, s: usize, mut f: impl FnMut(Block)) {
    let h = s / 2;
    let halves = |(lo, hi): (usize, usize)| [(lo, hi.min(lo + h)), (lo + h, hi)];
    for i in halves(b.i) {
        if i.0 >= i.1 {
            continue;
        }
        for j in halves(b.j) {
            if j.0 >= j.1 {
                continue;
            }
            for k in halves(b.k) {
                if k.0 < k.1 {
                    f(Block { i, j, k });
                }
            }
        }
    }
}

/// Call `f` for every top-level block of a grid of resolution `r` (or of the slab `i0..i1`).
#[inline(always)]
fn top_blocks(r: usize, i: (usize, usize), mut f: impl FnMut(Block)) {
    for i0 in (i.0..i.1).step_by(TOP) {
        for j0 in (0..r).step_by(TOP) {
            for k0 in (0..r).step_by(TOP) {
                f(Block {
                    i: (i0, (i0 + TOP).min(i.1)),
                    j: (j0, (j0 + TOP).min(r)),
                    k: (k0, (k0 + TOP).min(r)),
                });
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Multi-channel volume
// ---------------------------------------------------------------------------------------------

/// Where a channel's pixels come from: a full matte ([`Matte`]) or a bit-packed crop
/// ([`PackedMatte`]). The exact pass computes `index` of every voxel's pixel (vectorised, with
/// the plain kernel's arithmetic for `col` and `row`) and then `read`s it.
pub(crate) trait Source: Sync + Copy {
    /// The pixels the table must cover, given the grid's footprint `grid` (`None`: no voxel can
    /// read a foreground pixel, the channel is all 0).
    fn region(&self, grid: Crop) -> Option<Crop>;
    /// Scratch bytes [`Source::table`] needs beside the table itself.
    fn row_scratch(&self) -> usize;
    /// The table of foreground pixels over `region`.
    fn table<'b>(&self, buf: &'b mut [u8], row: &mut [u8], region: Crop) -> Table<'b>;
    /// The index of pixel `(col, row)` (inside the image) for [`Source::read`], or [`OUTSIDE`]
    /// where the pixel is background whatever the matte (outside a packed crop).
    fn index(&self, col: i32, row: i32) -> i32;
    /// 1 if the pixel of index `q >= 0` is foreground, else 0.
    fn read(&self, q: i32) -> u8;
}

impl Source for Matte<'_> {
    fn region(&self, grid: Crop) -> Option<Crop> {
        Some(grid)
    }
    fn row_scratch(&self) -> usize {
        0
    }
    #[inline(always)]
    fn table<'b>(&self, buf: &'b mut [u8], _row: &mut [u8], region: Crop) -> Table<'b> {
        let thr = self.threshold;
        Table::build(buf, region, self.data, self.width, |x: u8| x >= thr)
    }
    #[inline(always)]
    fn index(&self, col: i32, row: i32) -> i32 {
        row.wrapping_mul(self.width as i32).wrapping_add(col)
    }
    #[inline(always)]
    fn read(&self, q: i32) -> u8 {
        self.data.get(q as usize).is_some_and(|&x| x >= self.threshold) as u8
    }
}

impl Source for PackedMatte<'_> {
    fn region(&self, grid: Crop) -> Option<Crop> {
        let (gx0, gy0, gw, gh) = grid;
        let (x0, x1) = (gx0.max(self.x0), (gx0 + gw).min(self.x0 + self.w));
        let (y0, y1) = (gy0.max(self.y0), (gy0 + gh).min(self.y0 + self.h));
        (x0 < x1 && y0 < y1).then(|| (x0, y0, x1 - x0, y1 - y0))
    }
    fn row_scratch(&self) -> usize {
        8 * self.w.div_ceil(8)
    }
    #[inline(always)]
    fn table<'b>(&self, buf: &'b mut [u8], row: &mut [u8], region: Crop) -> Table<'b> {
        Table::build_packed(buf, row, region, self)
    }
    /// The bit index `(row - y0) * 8 * ceil(w / 8) + (col - x0)` inside the crop.
    #[inline(always)]
    fn index(&self, col: i32, row: i32) -> i32 {
        let c = col.wrapping_sub(self.x0 as i32);
        let r = row.wrapping_sub(self.y0 as i32);
        let inside = (c as u32) < self.w as u32 && (r as u32) < self.h as u32;
        let q = r.wrapping_mul(8 * self.w.div_ceil(8) as i32).wrapping_add(c);
        if inside {
            q
        } else {
            OUTSIDE
        }
    }
    #[inline(always)]
    fn read(&self, q: i32) -> u8 {
        let q = q as usize;
        self.bits.get(q >> 3).map_or(0, |&b| (b >> (7 - (q & 7))) & 1)
    }
}

struct McvJob<'a, S> {
    p: &'a Projector<'a>,
    src: &'a S,
    r: usize,
    /// Leaf blocks per axis, `ceil(R / LEAF)`.
    nb: usize,
    /// `j as f64` for every `j < R + LANES` (as in the plain kernel, so the conversion is not in
    /// the loop).
    jf: &'a [f64],
}

/// Pixel indices ([`Source::index`], or [`OUTSIDE`]) of 8 voxels whose camera coordinates are
/// `row + ey * jf` lane by lane, `row` being `origin + ex * i + ez * k` of the lane's voxel: the
/// plain kernel's projection ([`ExactPixel::pixel`], shared with its row loop in
/// [`crate::volumes`]).
#[inline(always)]
fn project8<const M: u8, S: Source>(p: &Projector, src: &S, rx: &L8, ry: &L8, rz: &L8, jf: &L8) -> [i32; LANES] {
    // The plain kernel's projection itself (one function for both, see `ExactPixel`).
    let px = ExactPixel::new(p.cam, &p.a);
    let mut idx = [OUTSIDE; LANES];
    for n in 0..LANES {
        // For a full matte `row * width + col`, as in the plain kernel.
        idx[n] = px.pixel::<M>(&p.c, (rx[n], ry[n], rz[n]), jf[n], |col, row| src.index(col, row));
    }
    idx
}

/// The exact kernel for voxels `(i, j0..j1, k)` (see [`project8`]).
#[inline(always)]
fn mcv_row<const M: u8, S: Source>(job: &McvJob<S>, out: &mut [u8], i: usize, k: usize, j0: usize, j1: usize) {
    let a = &job.p.a;
    let r = job.r;
    let row = a.origin + a.ex * i as f64 + a.ez * k as f64;
    let (rx, ry, rz) = ([row.x; LANES], [row.y; LANES], [row.z; LANES]);
    // A local copy: its fields stay in registers (a store to `out` could alias them through the
    // reference).
    let src = *job.src;
    // Fixed chunks of LANES voxels (the last one runs past `j1`; those lanes are computed and
    // dropped), so the arithmetic is always one full vector and never a scalar remainder loop.
    for c0 in (j0..j1).step_by(LANES) {
        let jfs: &[f64; LANES] = job.jf[c0..c0 + LANES].try_into().expect("jf holds R + LANES values");
        let idx = project8::<M, S>(job.p, &src, &rx, &ry, &rz, jfs);
        for (jj, &q) in idx[..(j1 - c0).min(LANES)].iter().enumerate() {
            out[(i * r + c0 + jj) * r + k] = if q >= 0 { src.read(q) } else { 0 };
        }
    }
}

/// The exact kernel for the `LEAF` voxels `(i, j0..j0 + LEAF, k)` and as many at `k + 1`, in one
/// vector (a run of one leaf block along j fills only half of [`mcv_row`]'s vector).
#[inline(always)]
fn mcv_pair<const M: u8, S: Source>(job: &McvJob<S>, out: &mut [u8], i: usize, k: usize, j0: usize) {
    const _: () = assert!(2 * LEAF == LANES);
    let a = &job.p.a;
    let r = job.r;
    let r0 = a.origin + a.ex * i as f64 + a.ez * k as f64;
    let r1 = a.origin + a.ex * i as f64 + a.ez * (k + 1) as f64;
    let half = |u: f64, v: f64| -> L8 { std::array::from_fn(|n| if n < LEAF { u } else { v }) };
    let (rx, ry, rz) = (half(r0.x, r1.x), half(r0.y, r1.y), half(r0.z, r1.z));
    let jf: L8 = std::array::from_fn(|n| job.jf[j0 + n % LEAF]);
    let src = *job.src;
    let idx = project8::<M, S>(job.p, &src, &rx, &ry, &rz, &jf);
    for (n, &q) in idx.iter().enumerate() {
        out[(i * r + j0 + n % LEAF) * r + k + n / LEAF] = if q >= 0 { src.read(q) } else { 0 };
    }
}

fn fill_block(out: &mut [u8], r: usize, b: &Block, val: u8) {
    for i in b.i.0..b.i.1 {
        for j in b.j.0..b.j.1 {
            let base = (i * r + j) * r;
            out[base + b.k.0..base + b.k.1].fill(val);
        }
    }
}

/// How often the bounds of each block size decided their block, in one channel. Where blocks of
/// a size are almost never decided (noise-like mattes), their parents stop descending and hand
/// the whole block to the exact pass: that only changes which path computes a voxel, never its
/// value, and keeps the worst case close to the plain kernel.
#[derive(Default)]
struct Yield {
    tried: [u32; 8],
    decided: [u32; 8],
}

impl Yield {
    /// Whether children of nominal edge `s` are still worth bounding.
    #[inline(always)]
    fn worth(&self, s: usize) -> bool {
        let l = s.trailing_zeros() as usize;
        self.tried[l] < YIELD_PROBE || self.decided[l] * YIELD_MIN > self.tried[l]
    }

    #[inline(always)]
    fn record(&mut self, s: usize, decided: bool) {
        let l = s.trailing_zeros() as usize;
        self.tried[l] += 1;
        self.decided[l] += decided as u32;
    }
}

/// Blocks of a size bounded before their yield is judged.
const YIELD_PROBE: u32 = 64;
/// Children are bounded while more than one in `YIELD_MIN` is decided.
const YIELD_MIN: u32 = 16;

fn mark_todo(todo: &mut [bool], nb: usize, b: &Block) {
    for ib in b.i.0 / LEAF..b.i.1.div_ceil(LEAF) {
        for kb in b.k.0 / LEAF..b.k.1.div_ceil(LEAF) {
            let row = &mut todo[(ib * nb + kb) * nb..][..nb];
            row[b.j.0 / LEAF..b.j.1.div_ceil(LEAF)].fill(true);
        }
    }
}

/// Decide the top-level block `top` and its descendants; undecided leaf blocks are marked in
/// `todo` (indexed `(ib * nb + kb) * nb + jb`) for the exact pass. Iterative (an explicit
/// stack: depth-first, at most 7 siblings per level are pending), so that it all compiles
/// inside the caller's instruction-set context.
/// The state [`mcv_blocks`] updates for each decided or undecided block.
struct Settle<'a, 'j, S> {
    job: &'a McvJob<'j, S>,
    out: &'a mut [u8],
    todo: &'a mut [bool],
    y: &'a mut Yield,
    stack: &'a mut [(Block, usize); 32],
    n: &'a mut usize,
}

impl<S> Settle<'_, '_, S> {
    #[inline(always)]
    fn settle(&mut self, b: &Block, s: usize, class: Class) {
        self.y.record(s, class != Class::Mixed);
        match class {
            Class::Bg => {}
            Class::Fg => fill_block(self.out, self.job.r, b, 1),
            Class::Mixed => {
                if s <= LEAF || !self.y.worth(s / 2) {
                    mark_todo(self.todo, self.job.nb, b);
                } else {
                    self.stack[*self.n] = (*b, s);
                    *self.n += 1;
                }
            }
        }
    }
}

#[inline(always)]
fn mcv_blocks<S>(job: &McvJob<S>, t: &Table, out: &mut [u8], todo: &mut [bool], y: &mut Yield, top: Block) {
    // The stack holds undecided blocks whose children are to be bounded, 8 at a time.
    let mut stack: [(Block, usize); 32] = [(top, TOP); 32];
    let mut n = 0;
    let mut cx = Settle {
        job,
        out,
        todo,
        y,
        stack: &mut stack,
        n: &mut n,
    };
    cx.settle(&top, TOP, t.classify_view(&job.p.bound_corners(&top)));
    while *cx.n > 0 {
        *cx.n -= 1;
        let (b, s) = cx.stack[*cx.n];
        let mut kids = [b; 8];
        let mut m = 0;
        children(&b, s, |c| {
            kids[m] = c;
            m += 1;
        });
        let views = job.p.bound8(&kids);
        for (c, v) in kids[..m].iter().zip(&views) {
            cx.settle(c, s / 2, t.classify_view(v));
        }
    }
}

/// The exact pass over the marked leaf blocks, in runs along j so the rows are long.
#[inline(always)]
fn mcv_exact<const M: u8, S: Source>(job: &McvJob<S>, out: &mut [u8], todo: &[bool]) {
    let (r, nb) = (job.r, job.nb);
    for ib in 0..nb {
        for kb in 0..nb {
            let flags = &todo[(ib * nb + kb) * nb..][..nb];
            let mut jb = 0;
            while jb < nb {
                if !flags[jb] {
                    jb += 1;
                    continue;
                }
                let start = jb;
                while jb < nb && flags[jb] {
                    jb += 1;
                }
                let (j0, j1) = (start * LEAF, (jb * LEAF).min(r));
                let (k0, k1) = (kb * LEAF, ((kb + 1) * LEAF).min(r));
                // Whole vectors along j; a last segment of one full leaf block takes two k rows
                // per vector (where the block is whole along k).
                let odd = (j1 - j0) % LANES == LEAF && k1 - k0 == LEAF;
                let jm = if odd { j1 - LEAF } else { j1 };
                for i in ib * LEAF..((ib + 1) * LEAF).min(r) {
                    for k in k0..k1 {
                        if jm > j0 {
                            mcv_row::<M, S>(job, out, i, k, j0, jm);
                        }
                        if odd && (k - k0) & 1 == 0 {
                            mcv_pair::<M, S>(job, out, i, k, jm);
                        }
                    }
                }
            }
        }
    }
}

/// A scratch table of more than this many bytes is kept only while the channels its worker
/// computes need at least `1 /` [`SCRATCH_SLACK`] of it (see [`Scratch::trim`]).
pub(crate) const SCRATCH_KEEP_BYTES: usize = 4 << 20;

/// See [`SCRATCH_KEEP_BYTES`].
pub(crate) const SCRATCH_SLACK: usize = 4;

/// Channels per window of [`Scratch::trim`]: a table is shrunk only after this many channels of
/// its worker in a row needed less than `1 /` [`SCRATCH_SLACK`] of it. Shrinking after a single
/// smaller channel made a worker that alternates between cameras with large and small crops
/// (4K mattes, one camera near the subject, the next far) allocate, and fault in, the large
/// table again for every other channel: 3.6 times slower.
pub(crate) const SCRATCH_WINDOW: usize = 64;

/// Reusable scratch memory of one worker thread: kept between channels and calls, so that
/// channels of similar sizes reuse it; bounded by [`Scratch::trim`].
#[derive(Default)]
struct Scratch {
    table: Vec<u8>,
    /// One row of a packed matte expanded to a byte per pixel.
    row: Vec<u8>,
    todo: Vec<bool>,
    jf: Vec<f64>,
    /// The largest need of `table`, `row` and `todo` (elements) over the current window.
    peak: [usize; 3],
    /// Channels counted in the current window.
    channels: usize,
}

thread_local! {
    /// Per worker thread, reused across calls (a fresh multi-megabyte table per channel would
    /// cost page faults comparable to the work).
    static SCRATCH: RefCell<Scratch> = RefCell::new(Scratch::default());
}

impl Scratch {
    /// Make room for a channel of resolution `r` whose matte table covers `crop`: the table and
    /// the leaf flags are allocated fallibly (they grow with the image and with `R^3 / 64`), and
    /// the flags are cleared.
    fn prepare(&mut self, r: usize, crop: Crop, row: usize) -> Result<()> {
        let nb = r.div_ceil(LEAF);
        try_resize("culling table of a matte", &mut self.table, Table::len_for(crop), 0)?;
        try_resize("culling table of a matte", &mut self.row, row, 0)?;
        self.todo.clear();
        let leaves = nb.saturating_mul(nb).saturating_mul(nb);
        try_resize(&format!("culling flags ({nb}^3 blocks)"), &mut self.todo, leaves, false)?;
        if self.jf.len() < r + LANES {
            self.jf = (0..r + LANES).map(|j| j as f64).collect();
        }
        Ok(())
    }

    /// After a channel that [`Scratch::prepare`] prepared with the same arguments: count it in
    /// the window, and at the end of a window of [`SCRATCH_WINDOW`] channels shrink each table
    /// that holds more than [`SCRATCH_KEEP_BYTES`] and more than [`SCRATCH_SLACK`] times the
    /// largest need of the window's channels to that need, returning the rest to the
    /// allocator. A worker thus keeps, per table, at most `max(4 MiB, 4 x` the largest need among
    /// its last 128 channels`)` rather than the largest call's need for the life of the thread (the `jf` table, `8 (R + 8)` bytes, is not trimmed). The cost on the hot path is a
    /// few comparisons per channel.
    fn trim(&mut self, r: usize, crop: Crop, row: usize) {
        fn shrink<T>(v: &mut Vec<T>, need: usize) {
            let bytes = v.capacity().saturating_mul(size_of::<T>());
            if bytes > SCRATCH_KEEP_BYTES && v.capacity() / SCRATCH_SLACK > need {
                v.truncate(need);
                v.shrink_to_fit();
            }
        }
        let nb = r.div_ceil(LEAF);
        let need = [Table::len_for(crop), row, nb.saturating_mul(nb).saturating_mul(nb)];
        for (p, n) in self.peak.iter_mut().zip(need) {
            *p = (*p).max(n);
        }
        self.channels += 1;
        if self.channels < SCRATCH_WINDOW {
            return;
        }
        let [table, row, todo] = std::mem::take(&mut self.peak);
        self.channels = 0;
        shrink(&mut self.table, table);
        shrink(&mut self.row, row);
        shrink(&mut self.todo, todo);
    }

    /// Bytes held by the trimmed tables (for the tests of [`Scratch::trim`]).
    #[cfg(test)]
    fn held_bytes(&self) -> usize {
        self.table.capacity() + self.row.capacity() + self.todo.capacity()
    }
}

/// The culled channel in the instruction-set context of its caller. `sc` was prepared for `r`
/// and `crop`. Returns early (the channel incomplete) once `cancel` is set; the caller checks it.
#[inline(always)]
fn mcv_channel_impl<const M: u8, S: Source>(
    out: &mut [u8],
    src: &S,
    p: &Projector,
    grid: &Grid,
    crop: (usize, usize, usize, usize),
    sc: &mut Scratch,
    cancel: &Cancel,
) {
    let r = grid.resolution;
    let nb = r.div_ceil(LEAF);
    let job = McvJob {
        p,
        src,
        r,
        nb,
        jf: &sc.jf,
    };
    let t = src.table(&mut sc.table, &mut sc.row, crop);
    let todo = &mut sc.todo;
    let mut y = Yield::default();
    // Plain loops rather than a closure, so this all compiles in the caller's ISA context.
    for i0 in (0..r).step_by(TOP) {
        for j0 in (0..r).step_by(TOP) {
            // One poll per row of top-level blocks (at most R / 16 blocks of 16^3 voxels).
            if cancel.is_cancelled() {
                return;
            }
            for k0 in (0..r).step_by(TOP) {
                let b = Block {
                    i: (i0, (i0 + TOP).min(r)),
                    j: (j0, (j0 + TOP).min(r)),
                    k: (k0, (k0 + TOP).min(r)),
                };
                mcv_blocks(&job, &t, out, todo, &mut y, b);
            }
        }
    }
    if cancel.is_cancelled() {
        return;
    }
    mcv_exact::<M, S>(&job, out, todo);
}

/// The arguments of one culled channel, so the per-ISA copies take a single parameter list.
struct Channel<'a, S> {
    out: &'a mut [u8],
    src: &'a S,
    p: &'a Projector<'a>,
    grid: &'a Grid,
    crop: (usize, usize, usize, usize),
    sc: &'a mut Scratch,
    cancel: &'a Cancel,
}

macro_rules! mcv_for_features {
    ($name:ident, $features:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        fn $name<const M: u8, S: Source>(ch: Channel<S>) {
            mcv_channel_impl::<M, S>(ch.out, ch.src, ch.p, ch.grid, ch.crop, ch.sc, ch.cancel)
        }
    };
}

mcv_for_features!(mcv_channel_avx512, "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma");
mcv_for_features!(mcv_channel_avx2, "avx2,fma");

/// Run the channel with the `isa` variant of the kernel.
fn mcv_channel_dispatch<const M: u8, S: Source>(isa: Isa, ch: Channel<S>) {
    match isa {
        // SAFETY: an `Isa` reaches a kernel only through `Exec`, whose constructor checked that
        // this CPU has the features this function was compiled for.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { mcv_channel_avx512::<M, S>(ch) },
        // SAFETY: as above (AVX2 and FMA were detected).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { mcv_channel_avx2::<M, S>(ch) },
        _ => mcv_channel_impl::<M, S>(ch.out, ch.src, ch.p, ch.grid, ch.crop, ch.sc, ch.cancel),
    }
}

/// One camera's channel (`R^3` values, zero on entry) of the multi-channel volume, culled, with
/// `exec`'s kernel variant; bit-identical to the plain kernel on the (unpacked) matte `src`, which
/// must have been checked against the camera. Fails only if the scratch tables cannot be allocated; once `exec`'s
/// cancel flag is set it stops early, leaving the channel incomplete (the caller checks the flag).
pub(crate) fn mcv_channel<S: Source>(exec: &Exec, out: &mut [u8], src: &S, cam: &Camera, grid: &Grid) -> Result<()> {
    if exec.cancel.is_cancelled() {
        return Ok(());
    }
    let p = Projector::new(cam, grid);
    // A packed matte whose crop misses the grid's footprint leaves the channel all 0.
    let Some(crop) = crop(&p, grid).and_then(|c| src.region(c)) else {
        return Ok(());
    };
    SCRATCH.with_borrow_mut(|sc| {
        sc.prepare(grid.resolution, crop, src.row_scratch())?;
        let ch = Channel {
            out,
            src,
            p: &p,
            grid,
            crop,
            sc,
            cancel: exec.cancel,
        };
        let isa = exec.isa();
        match p.model {
            MODEL_OPENCV => mcv_channel_dispatch::<MODEL_OPENCV, S>(isa, ch),
            MODEL_H36M => mcv_channel_dispatch::<MODEL_H36M, S>(isa, ch),
            MODEL_RADIAL => mcv_channel_dispatch::<MODEL_RADIAL, S>(isa, ch),
            _ => mcv_channel_dispatch::<MODEL_NONE, S>(isa, ch),
        }
        sc.trim(grid.resolution, crop, src.row_scratch());
        Ok(())
    })
}
// ---------------------------------------------------------------------------------------------
// Probabilistic visual hull
// ---------------------------------------------------------------------------------------------

/// Per camera: the tables of "value is not +0.0" and "value is 1.0" over its crop (`None` for a
/// camera that sees no voxel: every voxel is 0).
struct PvhCam<'a> {
    p: Projector<'a>,
    matte: &'a ProbMatte<'a>,
    tables: Option<(Table<'a>, Table<'a>)>,
}

/// Whether the culled hull is exact for these mattes: every value any voxel can read is in
/// `[+0.0, 1.0]` (no NaN, no sign bit), so a factor of +0.0 makes the product +0.0 whatever the
/// other factors, and 1.0 leaves it unchanged.
fn pvh_values_ok(m: &ProbMatte, crop: (usize, usize, usize, usize)) -> bool {
    let (x0, y0, w, h) = crop;
    (0..h).all(|y| {
        m.data[(y0 + y) * m.width + x0..][..w]
            .iter()
            .all(|&v| !v.is_sign_negative() && v <= 1.0)
    })
}

/// The exact pass over the block `b` for the cameras in `active`: the plain kernel's arithmetic.
#[inline(always)]
fn pvh_leaf(cams: &[PvhCam], active: u64, out: &mut [f32], b: &Block, i_base: usize, r: usize) {
    for i in b.i.0..b.i.1 {
        for j in b.j.0..b.j.1 {
            for k in b.k.0..b.k.1 {
                let o = &mut out[((i - i_base) * r + j) * r + k];
                for (ci, pc) in cams.iter().enumerate() {
                    if active & (1 << ci) == 0 {
                        continue;
                    }
                    if *o == 0.0 {
                        break;
                    }
                    let (a, cam) = (&pc.p.a, pc.p.cam);
                    // `row = origin + ex * i + ey * j`, then `+ ez * k`, as in the plain kernel.
                    let row = a.origin + a.ex * i as f64 + a.ey * j as f64;
                    let q = row + a.ez * k as f64;
                    let val = match cam.cam_to_pixel(q.x, q.y, q.z).and_then(|(u, v)| cam.pixel_index(u, v)) {
                        Some(idx) => pc.matte.data[idx],
                        None => 0.0,
                    };
                    *o *= val;
                }
            }
        }
    }
}

isa_variants!(
    fn pvh_leaf_for(cams: &[PvhCam], active: u64, out: &mut [f32], b: &Block, i_base: usize, r: usize) => pvh_leaf
);

fn fill_block_f32(out: &mut [f32], r: usize, b: &Block, i_base: usize, val: f32) {
    for i in b.i.0..b.i.1 {
        for j in b.j.0..b.j.1 {
            let base = ((i - i_base) * r + j) * r;
            out[base + b.k.0..base + b.k.1].fill(val);
        }
    }
}

/// What every block of one slab of the hull shares: the cameras, the kernel variant of the
/// exact pass, the slab's first slice and the resolution.
struct PvhSlab<'a, 'c> {
    cams: &'a [PvhCam<'c>],
    isa: Isa,
    i_base: usize,
    r: usize,
}

fn pvh_recurse(sl: &PvhSlab, active: u64, out: &mut [f32], b: &Block, s: usize) {
    let (cams, i_base, r) = (sl.cams, sl.i_base, sl.r);
    let mut still = 0u64;
    for (ci, pc) in cams.iter().enumerate() {
        if active & (1 << ci) == 0 {
            continue;
        }
        let Some((nz, one)) = &pc.tables else {
            fill_block_f32(out, r, b, i_base, 0.0);
            return;
        };
        let view = pc.p.view(b, s);
        if nz.classify_view(&view) == Class::Bg {
            fill_block_f32(out, r, b, i_base, 0.0);
            return;
        }
        if one.classify_view(&view) != Class::Fg {
            still |= 1 << ci;
        }
    }
    if still == 0 {
        // Every remaining factor is exactly 1.0: the block keeps its initial 1.0.
        return;
    }
    if s <= LEAF {
        pvh_leaf_for(sl.isa, cams, still, out, b, i_base, r);
    } else {
        children(b, s, |c| pvh_recurse(sl, still, out, &c, s / 2));
    }
}

/// The probabilistic visual hull, culled, with `exec`'s kernel variant (bit-identical to the
/// plain kernel); `Ok(None)` when the mattes hold values outside `[+0.0, 1.0]` where culling is
/// not exact, or for more than 64 cameras (the caller then runs the plain kernel). Mattes must
/// have been checked against the cameras. Fails if the output or the tables cannot be
/// allocated, or with [`crate::Error::Interrupted`] once `exec`'s cancel flag is set.
pub(crate) fn pvh_culled(
    exec: &Exec,
    mattes: &[ProbMatte],
    cameras: &[Camera],
    grid: &Grid,
) -> Result<Option<Vec<f32>>> {
    use rayon::prelude::*;
    if cameras.len() > 64 {
        return Ok(None);
    }
    let r = grid.resolution;
    let projectors: Vec<Projector> = cameras.iter().map(|c| Projector::new(c, grid)).collect();
    let crops: Vec<_> = projectors.iter().map(|p| crop(p, grid)).collect();
    if !mattes
        .par_iter()
        .zip(&crops)
        .all(|(m, c)| c.is_none_or(|c| pvh_values_ok(m, c)))
    {
        return Ok(None);
    }
    let mut bufs: Vec<(Vec<u8>, Vec<u8>)> = Vec::with_capacity(cameras.len());
    for (ci, c) in crops.iter().enumerate() {
        let n = c.map_or(0, Table::len_for);
        let what = format!("culling tables of mattes[{ci}]");
        bufs.push((try_filled(&what, n, 0u8)?, try_filled(&what, n, 0u8)?));
    }
    let tables: Vec<Option<(Table, Table)>> = bufs
        .par_iter_mut()
        .zip(mattes.par_iter().zip(&crops))
        .map(|((b0, b1), (m, c))| {
            c.map(|c| {
                (
                    Table::build(b0, c, m.data, m.width, |v: f32| v != 0.0),
                    Table::build(b1, c, m.data, m.width, |v: f32| v == 1.0),
                )
            })
        })
        .collect();
    let cams: Vec<PvhCam> = projectors
        .into_iter()
        .zip(mattes)
        .zip(tables)
        .map(|((p, matte), tables)| PvhCam { p, matte, tables })
        .collect();
    let all = if cams.len() == 64 {
        u64::MAX
    } else {
        (1u64 << cams.len()) - 1
    };
    let mut out = try_filled(&format!("probabilistic visual hull ({r}^3 voxels)"), r * r * r, 1.0f32)?;
    let isa = exec.isa();
    out.par_chunks_mut(TOP * r * r).enumerate().for_each(|(n, slab)| {
        let i0 = n * TOP;
        let sl = PvhSlab {
            cams: &cams,
            isa,
            i_base: i0,
            r,
        };
        // One poll per top-level block (16^3 voxels).
        top_blocks(r, (i0, (i0 + TOP).min(r)), |b| {
            if !exec.cancel.is_cancelled() {
                pvh_recurse(&sl, all, slab, &b, TOP)
            }
        });
    });
    exec.cancel.check()?;
    Ok(Some(out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volumes::{
        multi_channel_volume_batch_with, multi_channel_volume_packed_batch_with, probabilistic_visual_hull_with, Method,
    };

    /// A small deterministic generator (tests need no dependency).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> u64 {
            self.0 = self
                .0
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            self.0 >> 11
        }
        fn unif(&mut self, lo: f64, hi: f64) -> f64 {
            lo + (hi - lo) * (self.next() as f64 / (1u64 << 53) as f64)
        }
    }

    /// A camera at distance `d` looking at `target`, with random intrinsics and distortion.
    fn random_camera(rng: &mut Rng, model: u8, strong: bool) -> Camera {
        let (w, h) = (rng.unif(40.0, 300.0).round(), rng.unif(30.0, 200.0).round());
        let ang = rng.unif(0.0, std::f64::consts::TAU);
        let d = rng.unif(1500.0, 5000.0);
        let pos = [d * ang.cos(), d * ang.sin(), rng.unif(200.0, 3000.0)];
        let target = [
            rng.unif(-300.0, 300.0),
            rng.unif(-300.0, 300.0),
            rng.unif(500.0, 1500.0),
        ];
        let mut f = [target[0] - pos[0], target[1] - pos[1], target[2] - pos[2]];
        let n = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
        f.iter_mut().for_each(|v| *v /= n);
        let mut rt = [f[1], -f[0], 0.0];
        let n = (rt[0] * rt[0] + rt[1] * rt[1]).sqrt();
        rt.iter_mut().for_each(|v| *v /= n);
        let dn = [
            f[1] * rt[2] - f[2] * rt[1],
            f[2] * rt[0] - f[0] * rt[2],
            f[0] * rt[1] - f[1] * rt[0],
        ];
        let rows = [rt, dn, f];
        let t: Vec<f64> = rows
            .iter()
            .map(|row| -(row[0] * pos[0] + row[1] * pos[1] + row[2] * pos[2]))
            .collect();
        let fl = rng.unif(0.5, 1.5) * w;
        let mut p = vec![fl, fl * rng.unif(0.9, 1.1), w / 2.0, h / 2.0, rng.unif(-2.0, 2.0)];
        for row in rows {
            p.extend_from_slice(&row);
        }
        p.extend_from_slice(&t);
        let s = if strong { 10.0 } else { 1.0 };
        // Model 3 here: OpenCV with zero tangential terms (the radial specialisation).
        p.push(if model == 3 { 1.0 } else { model as f64 });
        for (n, sd) in [0.1, 0.02, 0.002, 0.002, 0.002].into_iter().enumerate() {
            let tangential = n == 2 || n == 3;
            p.push(if model == 0 || (model == 3 && tangential) {
                0.0
            } else {
                rng.unif(-sd, sd) * s
            });
        }
        p.extend_from_slice(&[w, h]);
        Camera::from_packed("cam", &p).unwrap()
    }

    fn random_grid(rng: &mut Rng, r: usize) -> Grid {
        let size = rng.unif(10.0, 120.0);
        Grid::from_packed(
            "g",
            &[
                rng.unif(-500.0, 500.0),
                rng.unif(-500.0, 500.0),
                rng.unif(0.0, 2000.0),
                rng.unif(-3.0, 3.0),
                size,
                r as f64,
            ],
        )
        .unwrap()
    }

    /// The pixel index the plain kernel's arithmetic gives voxel (i, j, k), or None.
    fn kernel_pixel(cam: &Camera, grid: &Grid, i: usize, j: usize, k: usize) -> Option<(i64, i64)> {
        let a = grid.camera_affine(&cam.r, &cam.t);
        let row = a.origin + a.ex * i as f64 + a.ez * k as f64;
        let (xc, yc, zc) = (
            row.x + a.ey.x * j as f64,
            row.y + a.ey.y * j as f64,
            row.z + a.ey.z * j as f64,
        );
        let (u, v) = cam.cam_to_pixel(xc, yc, zc)?;
        Some(((u + 0.5).floor() as i64, (v + 0.5).floor() as i64))
    }

    #[test]
    fn bound_contains_every_voxel_pixel() {
        let mut rng = Rng(7);
        let mut checked = 0usize;
        for trial in 0..300 {
            let model = (trial % 4) as u8;
            let cam = random_camera(&mut rng, model, trial % 2 == 0);
            let r = 12;
            let g = random_grid(&mut rng, r);
            let p = Projector::new(&cam, &g);
            // 8 different blocks in the 8 lanes of one call, so a lane mix-up shows.
            let blocks: [Block; 8] = std::array::from_fn(|_| {
                let lo = |rng: &mut Rng| (rng.next() % r as u64) as usize;
                let (i0, j0, k0) = (lo(&mut rng), lo(&mut rng), lo(&mut rng));
                let sz = 1 + (rng.next() % 6) as usize;
                Block {
                    i: (i0, (i0 + sz).min(r)),
                    j: (j0, (j0 + sz).min(r)),
                    k: (k0, (k0 + sz).min(r)),
                }
            });
            let lanes = p.bound8(&blocks);
            for (b, &lane) in blocks.iter().zip(&lanes) {
                for view in [lane, p.bound_corners(b)] {
                    for i in b.i.0..b.i.1 {
                        for j in b.j.0..b.j.1 {
                            for k in b.k.0..b.k.1 {
                                let px = kernel_pixel(&cam, &g, i, j, k);
                                match view {
                                    View::Behind => assert!(px.is_none()),
                                    View::Unknown => {}
                                    View::Pixels(pr) => {
                                        let (c, rr) = px.expect("a bounded block is in front of the camera");
                                        let inside =
                                            c >= 0 && rr >= 0 && c < cam.width as i64 && rr < cam.height as i64;
                                        if inside {
                                            assert!(pr.c0 <= c && c <= pr.c1 && pr.r0 <= rr && rr <= pr.r1);
                                            checked += 1;
                                        } else {
                                            assert!(!pr.inside);
                                            // Off-image pixels only need to lie outside the image or in the
                                            // rectangle; the clamped rectangle still brackets them.
                                            assert!(c.clamp(-1, cam.width as i64) >= pr.c0);
                                            assert!(c.clamp(-1, cam.width as i64) <= pr.c1);
                                            assert!(rr.clamp(-1, cam.height as i64) >= pr.r0);
                                            assert!(rr.clamp(-1, cam.height as i64) <= pr.r1);
                                        }
                                    }
                                }
                            }
                        }
                    }
                }
            }
        }
        assert!(checked > 10_000, "too few voxels landed in the images: {checked}");
    }

    #[test]
    fn bound_is_tight_for_a_single_voxel() {
        // One voxel: its rectangle is that voxel's pixel, up to the margin.
        let mut rng = Rng(3);
        // how many (trial, bound) pairs reached the assertion: a bound that regressed to
        // `View::Unknown` or `inside = false` must not pass by skipping it
        let mut checked = 0;
        for _ in 0..50 {
            let cam = random_camera(&mut rng, 1, false);
            let g = random_grid(&mut rng, 8);
            let p = Projector::new(&cam, &g);
            let b = Block {
                i: (3, 4),
                j: (4, 5),
                k: (2, 3),
            };
            for view in [p.bound(&b), p.bound_corners(&b)] {
                if let (View::Pixels(pr), Some((c, r))) = (view, kernel_pixel(&cam, &g, 3, 4, 2)) {
                    if pr.inside {
                        assert!(pr.c1 - pr.c0 <= 1 && pr.r1 - pr.r0 <= 1, "{pr:?} for pixel {c}, {r}");
                        checked += 1;
                    }
                }
            }
        }
        // 80 of the 100 reach it today (the voxel's pixel misses the image in the others)
        assert!(checked >= 60, "too few bounds were checked: {checked} of 100");
    }

    #[test]
    fn table_classifies_rectangles() {
        let (w, h) = (20usize, 300usize);
        let mut data = vec![0u8; w * h];
        for y in 5..10 {
            for x in 3..8 {
                data[y * w + x] = 200;
            }
        }
        let mut buf = vec![0xAAu8; Table::len_for((0, 0, w, h))];
        let t = Table::build(&mut buf, (0, 0, w, h), &data, w, |v: u8| v >= 128);
        let rect = |c0, c1, r0, r1| PixRect {
            c0,
            c1,
            r0,
            r1,
            inside: true,
        };
        assert_eq!(t.classify(&rect(3, 7, 5, 9)), Class::Fg);
        assert_eq!(t.classify(&rect(2, 7, 5, 9)), Class::Mixed);
        assert_eq!(t.classify(&rect(8, 19, 0, 200)), Class::Bg);
        assert_eq!(t.classify(&rect(0, 19, 10, 299)), Class::Mixed, "taller than 255 rows");
        assert_eq!(t.classify(&rect(0, 19, 10, 264)), Class::Bg);
        let mut off = rect(3, 7, 5, 9);
        off.inside = false;
        assert_eq!(t.classify(&off), Class::Mixed, "foreground counts only fully inside");
        assert_eq!(t.classify(&rect(-1, -1, 0, 5)), Class::Bg);
    }

    fn random_matte(rng: &mut Rng, w: usize, h: usize, kind: u64) -> Vec<u8> {
        let (cx, cy) = (rng.unif(0.0, w as f64), rng.unif(0.0, h as f64));
        let rad = rng.unif(3.0, w as f64 / 2.0);
        (0..w * h)
            .map(|n| {
                let (x, y) = ((n % w) as f64, (n / w) as f64);
                let v = match kind {
                    0 => 0,
                    1 => 255,
                    2 => (rng.next() % 2) as u8 * 255,
                    3 => ((x - cx).hypot(y - cy) < rad) as u8 * 255,
                    _ => (n % w).is_multiple_of(7) as u8 * 255,
                };
                v.saturating_sub((rng.next() % 3) as u8)
            })
            .collect()
    }

    /// Pack `fg` (`w x h`, 0/1) restricted to the crop `(x0, y0, cw, ch)` (the layout of
    /// [`PackedMatte`]); returns the bits and the unpacked matte (0/255, 0 outside the crop).
    fn pack(fg: &[u8], w: usize, h: usize, crop: Crop) -> (Vec<u8>, Vec<u8>) {
        let (x0, y0, cw, ch) = crop;
        let stride = cw.div_ceil(8);
        let mut bits = vec![0u8; ch * stride];
        let mut full = vec![0u8; w * h];
        for y in 0..ch {
            for c in 0..cw {
                if fg[(y0 + y) * w + x0 + c] != 0 {
                    bits[y * stride + c / 8] |= 0x80 >> (c % 8);
                    full[(y0 + y) * w + x0 + c] = 255;
                }
            }
        }
        (bits, full)
    }

    #[test]
    fn packed_culled_equals_plain_on_unpacked_mattes() {
        let mut rng = Rng(23);
        let exec = Exec::from_env().unwrap();
        for trial in 0..150u64 {
            let cam = random_camera(&mut rng, (trial % 4) as u8, trial % 3 == 0);
            let (w, h) = (cam.width, cam.height);
            let r = [5usize, 16, 19][(trial % 3) as usize];
            let grid = random_grid(&mut rng, r);
            let fg: Vec<u8> = random_matte(&mut rng, w, h, trial % 5)
                .iter()
                .map(|&v| (v >= 128) as u8)
                .collect();
            let mut pick = |n: usize| (rng.next() % n as u64) as usize;
            let crop = match trial % 4 {
                0 => (0, 0, w, h),
                1 => (0, 0, 0, 0),
                2 => {
                    // touching the right and bottom edges
                    let (x0, y0) = (pick(w), pick(h));
                    (x0, y0, w - x0, h - y0)
                }
                _ => {
                    let (x0, y0) = (pick(w), pick(h));
                    (x0, y0, 1 + pick(w - x0), 1 + pick(h - y0))
                }
            };
            let (bits, full) = pack(&fg, w, h, crop);
            let pm = PackedMatte {
                bits: &bits,
                x0: crop.0,
                y0: crop.1,
                w: crop.2,
                h: crop.3,
                width: w,
                height: h,
            };
            for y in 0..h {
                for x in 0..w {
                    assert_eq!(pm.get(x, y), full[y * w + x] != 0);
                }
            }
            assert_packed_equals_plain(&full, pm, &cam, &grid, &exec, &format!("trial {trial}, crop {crop:?}"));
        }
    }

    /// The packed kernel's channel of `pm` equals the plain kernel's of `full`, the same matte as
    /// one byte per pixel (0 or 255).
    fn assert_packed_equals_plain(full: &[u8], pm: PackedMatte, cam: &Camera, grid: &Grid, exec: &Exec, what: &str) {
        let m = Matte {
            data: full,
            height: pm.height,
            width: pm.width,
            threshold: 128,
        };
        let (cams, grids) = (std::slice::from_ref(cam), std::slice::from_ref(grid));
        let plain = multi_channel_volume_batch_with(&[m], cams, grids, Method::Plain, exec).unwrap();
        let packed = multi_channel_volume_packed_batch_with(&[pm], cams, grids, exec).unwrap();
        assert_eq!(plain, packed, "{what}");
    }

    #[test]
    fn packed_mattes_are_checked() {
        let mut rng = Rng(5);
        let cam = random_camera(&mut rng, 0, false);
        let grid = random_grid(&mut rng, 4);
        let (w, h) = (cam.width, cam.height);
        let bits = vec![0u8; 2];
        let exec = Exec::from_env().unwrap();
        let ok = PackedMatte {
            bits: &bits,
            x0: 0,
            y0: 0,
            w: 9,
            h: 1,
            width: w,
            height: h,
        };
        let call = |m: PackedMatte| {
            multi_channel_volume_packed_batch_with(&[m], std::slice::from_ref(&cam), std::slice::from_ref(&grid), &exec)
        };
        assert!(call(ok).is_ok());
        for bad in [
            PackedMatte { w: 17, ..ok },
            PackedMatte { x0: w - 8, ..ok },
            PackedMatte {
                width: w + 1,
                x0: 0,
                ..ok
            },
        ] {
            let e = call(bad).unwrap_err();
            assert!(matches!(e, crate::Error::Shape { .. }), "{e:?}");
            assert!(e.to_string().contains("packed[0][0]"), "{e}");
        }
        let e = call(PackedMatte { height: h + 1, ..ok }).unwrap_err();
        assert!(e.to_string().contains("camera 0"), "{e}");
    }

    #[test]
    fn culled_equals_plain_on_random_scenes() {
        let mut rng = Rng(11);
        for trial in 0..120u64 {
            let k = 3;
            let cams: Vec<Camera> = (0..k)
                .map(|c| random_camera(&mut rng, ((trial + c) % 4) as u8, trial % 3 == 0))
                .collect();
            let r = [7usize, 16, 21][(trial % 3) as usize];
            let grids = vec![random_grid(&mut rng, r)];
            let data: Vec<Vec<u8>> = cams
                .iter()
                .map(|c| random_matte(&mut rng, c.width, c.height, trial % 5))
                .collect();
            let mattes: Vec<Matte> = data
                .iter()
                .zip(&cams)
                .map(|(d, c)| Matte {
                    data: d,
                    height: c.height,
                    width: c.width,
                    threshold: 128,
                })
                .collect();
            let exec = Exec::from_env().unwrap();
            let plain = multi_channel_volume_batch_with(&mattes, &cams, &grids, Method::Plain, &exec).unwrap();
            let culled = multi_channel_volume_batch_with(&mattes, &cams, &grids, Method::Culled, &exec).unwrap();
            assert_eq!(plain, culled, "trial {trial}");
            let probs: Vec<Vec<f32>> = data
                .iter()
                .map(|d| {
                    d.iter()
                        .map(|&v| if v >= 250 { 1.0 } else { v as f32 / 255.0 })
                        .collect()
                })
                .collect();
            let pm: Vec<ProbMatte> = probs
                .iter()
                .zip(&cams)
                .map(|(d, c)| ProbMatte {
                    data: d,
                    height: c.height,
                    width: c.width,
                })
                .collect();
            let plain = probabilistic_visual_hull_with(&pm, &cams, &grids[0], Method::Plain, &exec).unwrap();
            let culled = probabilistic_visual_hull_with(&pm, &cams, &grids[0], Method::Culled, &exec).unwrap();
            assert!(
                plain.iter().zip(&culled).all(|(a, b)| a.to_bits() == b.to_bits()),
                "pvh trial {trial}"
            );
        }
    }

    /// Bytes the trimmed tables of a crop `(0, 0, w, h)` and resolution `r` need.
    fn need(r: usize, w: usize, h: usize) -> usize {
        let nb = r.div_ceil(LEAF);
        Table::len_for((0, 0, w, h)) + nb * nb * nb
    }

    #[test]
    fn scratch_is_trimmed_after_a_window_of_smaller_channels_only() {
        let (big, small) = ((0, 0, 3000, 2000), (0, 0, 64, 48));
        let big_bytes = need(16, 3000, 2000);
        assert!(
            big_bytes > 4 * SCRATCH_KEEP_BYTES / 3,
            "the big table is over the keep size"
        );
        let mut sc = Scratch::default();
        let channel = |sc: &mut Scratch, crop: Crop| {
            sc.prepare(16, crop, 0).unwrap();
            sc.trim(16, crop, 0);
        };
        // alternating large and small needs (the 4K near / far cameras) never trim
        for n in 0..4 * SCRATCH_WINDOW {
            channel(&mut sc, if n % 2 == 0 { big } else { small });
            assert!(sc.held_bytes() >= big_bytes, "channel {n}");
        }
        // nor does a large need once per window
        for n in 0..4 * SCRATCH_WINDOW {
            channel(&mut sc, if n % SCRATCH_WINDOW == 5 { big } else { small });
            assert!(sc.held_bytes() >= big_bytes, "channel {n}");
        }
        // a whole window of small needs does: back to what they need
        for _ in 0..2 * SCRATCH_WINDOW {
            channel(&mut sc, small);
        }
        assert_eq!(sc.held_bytes(), need(16, 64, 48));
        // below the keep size nothing is trimmed, however little is needed
        let mid = (0, 0, 1500, 1000);
        let mid_bytes = need(16, 1500, 1000);
        assert!(mid_bytes < SCRATCH_KEEP_BYTES && mid_bytes > 64 * need(16, 64, 48));
        channel(&mut sc, mid);
        for _ in 0..2 * SCRATCH_WINDOW {
            channel(&mut sc, small);
        }
        assert_eq!(sc.held_bytes(), mid_bytes);
        // the leaf flags are trimmed like the table: R = 768 needs 192^3 bytes, 7 MiB
        sc.prepare(768, small, 0).unwrap();
        sc.trim(768, small, 0);
        assert!(sc.held_bytes() >= 192 * 192 * 192);
        for _ in 0..2 * SCRATCH_WINDOW {
            channel(&mut sc, small);
        }
        // (and the 1.5 MB table of `mid`, under the keep size, stays)
        assert_eq!(sc.held_bytes(), Table::len_for(mid) + 4 * 4 * 4);
    }

    /// A pinhole camera of a `w` x `h` image and focal length `f` px, 3 m above the origin looking
    /// down; the grid fills the whole image for large `f`.
    fn overhead_camera(w: usize, h: usize, f: f64) -> Camera {
        let mut p = vec![f, f, (w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0, 0.0];
        p.extend_from_slice(&[1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0]);
        p.extend_from_slice(&[0.0, 0.0, 3000.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        p.extend_from_slice(&[w as f64, h as f64]);
        Camera::from_packed("cam", &p).unwrap()
    }

    /// End to end: the kernel's worker keeps the large table of a call with a 3000 x 2000 matte,
    /// and gives it back after 2 windows of channels with a small one.
    #[test]
    fn a_worker_gives_back_a_large_table() {
        let grid = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 200.0, 8.0]).unwrap();
        let (big, small) = (overhead_camera(3000, 2000, 20000.0), overhead_camera(64, 48, 20.0));
        let (bd, sd) = (vec![255u8; 3000 * 2000], vec![255u8; 64 * 48]);
        fn m<'a>(data: &'a [u8], c: &Camera) -> Matte<'a> {
            Matte {
                data,
                height: c.height,
                width: c.width,
                threshold: 1,
            }
        }
        let held = || SCRATCH.with_borrow(|sc| sc.held_bytes());
        // one worker, which also runs the closure: its thread-local scratch is the kernel's
        let (after_big, after_small) = crate::pool::install(1, || {
            let exec = Exec::from_env().unwrap();
            let run = |mat: Matte, cam: &Camera| {
                let g = std::slice::from_ref(&grid);
                multi_channel_volume_batch_with(&[mat], std::slice::from_ref(cam), g, Method::Culled, &exec).unwrap()
            };
            // the grid's footprint covers the large image (and more: not every voxel is seen)
            assert!(run(m(&bd, &big), &big).contains(&1));
            let after_big = held();
            for _ in 0..2 * SCRATCH_WINDOW {
                // the 1.6 m grid 2.2 to 3.8 m away, f = 20 px: at most 15 px of the 64 x 48
                assert!(run(m(&sd, &small), &small).iter().all(|&x| x == 1));
            }
            (after_big, held())
        })
        .unwrap();
        assert!(after_big >= 3000 * 2001, "{after_big}");
        assert!(after_small <= SCRATCH_KEEP_BYTES, "{after_small}");
    }

    #[test]
    fn table_column_of_256_foreground_rows_is_not_background() {
        let (w, h) = (4usize, 300usize);
        let data = vec![200u8; w * h];
        let mut buf = vec![0u8; Table::len_for((0, 0, w, h))];
        let t = Table::build(&mut buf, (0, 0, w, h), &data, w, |v: u8| v >= 128);
        let rect = |r1| PixRect {
            c0: 0,
            c1: 3,
            r0: 0,
            r1,
            inside: true,
        };
        assert_eq!(t.classify(&rect(254)), Class::Fg); // 255 rows
        assert_ne!(t.classify(&rect(255)), Class::Bg, "256 rows: the mod-256 counts wrap");
        assert_ne!(t.classify(&rect(256)), Class::Bg);
    }

    /// Foreground only in the last column / last row of an image the grid covers entirely.
    #[test]
    fn culled_equals_plain_with_foreground_on_the_image_edge() {
        let exec = Exec::from_env().unwrap();
        for (f, r) in [(60.0, 16usize), (90.0, 21), (200.0, 32)] {
            let cam = overhead_camera(64, 48, f);
            let grid = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 3000.0 / r as f64, r as f64]).unwrap();
            for edge in 0..4 {
                let data: Vec<u8> = (0..64 * 48)
                    .map(|n| {
                        let (x, y) = (n % 64, n / 64);
                        let on = match edge {
                            0 => x == 63,
                            1 => y == 47,
                            2 => x == 0,
                            _ => y == 0,
                        };
                        on as u8 * 255
                    })
                    .collect();
                let m = Matte {
                    data: &data,
                    height: 48,
                    width: 64,
                    threshold: 128,
                };
                let (cams, grids) = (std::slice::from_ref(&cam), std::slice::from_ref(&grid));
                let plain = multi_channel_volume_batch_with(&[m], cams, grids, Method::Plain, &exec).unwrap();
                let m = Matte {
                    data: &data,
                    height: 48,
                    width: 64,
                    threshold: 128,
                };
                let culled = multi_channel_volume_batch_with(&[m], cams, grids, Method::Culled, &exec).unwrap();
                assert!(plain.contains(&1), "f {f} edge {edge}: the edge is seen");
                assert_eq!(plain, culled, "f {f}, r {r}, edge {edge}");
            }
        }
    }

    /// An all-foreground matte packed with every crop width: pixels right of (below) the crop are
    /// background, so a block reaching one pixel past it is not all foreground.
    #[test]
    fn packed_crop_edges_are_background() {
        let mut rng = Rng(31);
        let exec = Exec::from_env().unwrap();
        for trial in 0..6u64 {
            let cam = random_camera(&mut rng, (trial % 4) as u8, false);
            let (w, h) = (cam.width, cam.height);
            let grid = random_grid(&mut rng, 16);
            let fg = vec![1u8; w * h];
            for (cw, ch) in (1..w).map(|cw| (cw, h)).chain((1..h).map(|ch| (w, ch))) {
                let crop = (0, 0, cw, ch);
                let (bits, full) = pack(&fg, w, h, crop);
                let pm = PackedMatte {
                    bits: &bits,
                    x0: 0,
                    y0: 0,
                    w: cw,
                    h: ch,
                    width: w,
                    height: h,
                };
                assert_packed_equals_plain(&full, pm, &cam, &grid, &exec, &format!("trial {trial}, crop {crop:?}"));
            }
        }
    }

    /// Voxels placed (by moving cx, cy) within an ulp of a pixel boundary: the bound must still
    /// hold the pixel the kernel computes (the margin's job).
    #[test]
    fn bound_holds_voxels_on_pixel_boundaries() {
        let mut rng = Rng(17);
        let mut checked = 0;
        for trial in 0..3000 {
            let cam0 = random_camera(&mut rng, (trial % 4) as u8, false);
            let r = 8;
            let g = random_grid(&mut rng, r);
            let (i, j, k) = (
                (rng.next() % 8) as usize,
                (rng.next() % 8) as usize,
                (rng.next() % 8) as usize,
            );
            let a = g.camera_affine(&cam0.r, &cam0.t);
            let q = a.origin + a.ex * i as f64 + a.ez * k as f64 + a.ey * j as f64;
            if q.z <= 0.0 {
                continue;
            }
            let (xd, yd) = cam0.dist.apply(q.x / q.z, q.y / q.z);
            let (su, sv) = (cam0.fx * xd + cam0.skew * yd, cam0.fy * yd);
            let mut cam = cam0.clone();
            cam.cx = (cam0.width / 2) as f64 - 0.5 - su;
            cam.cy = (cam0.height / 2) as f64 - 0.5 - sv;
            let Some((c, rr)) = kernel_pixel(&cam, &g, i, j, k) else {
                continue;
            };
            let p = Projector::new(&cam, &g);
            let one = Block {
                i: (i, i + 1),
                j: (j, j + 1),
                k: (k, k + 1),
            };
            let big = Block {
                i: (0, r),
                j: (0, r),
                k: (0, r),
            };
            for view in [
                p.bound(&one),
                p.bound_corners(&one),
                p.bound(&big),
                p.bound_corners(&big),
            ] {
                if let View::Pixels(pr) = view {
                    assert!(
                        pr.c0 <= c && c <= pr.c1 && pr.r0 <= rr && rr <= pr.r1,
                        "trial {trial}: {pr:?} misses {c}, {rr}"
                    );
                    checked += 1;
                }
            }
        }
        assert!(checked > 5000, "{checked}");
    }
}
