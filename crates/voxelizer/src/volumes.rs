//! Multi-channel volumes (one visual-hull channel per camera), the probabilistic visual hull,
//! and point projection.
//!
//! For every voxel centre and camera, the camera coordinates are an affine function of the
//! voxel indices (`origin + i ex + j ey + k ez`, see [`Grid::camera_affine`]), so no matrix
//! product is needed per voxel; the pinhole division, distortion and pixel lookup follow the
//! conventions of [`Camera`] exactly.

use rayon::prelude::*;

use crate::alloc::{try_filled, try_zeroed};
use crate::camera::{distort, Camera, Coeffs, MODEL_H36M, MODEL_NONE, MODEL_OPENCV, MODEL_RADIAL};
use crate::error::{Error, Result};
use crate::exec::{isa_variants, Exec, Isa};
use crate::grid::{Affine, Grid};

/// A row-major `height x width` matte. A pixel is foreground iff its value is `>= threshold`.
#[derive(Debug, Clone, Copy)]
pub struct Matte<'a> {
    /// The pixel values, row-major `(height, width)`: pixel `(col, row)` is
    /// `data[row * width + col]`; `height * width` of them.
    pub data: &'a [u8],
    /// Rows `H`, in pixels; the camera's image height.
    pub height: usize,
    /// Columns `W`, in pixels; the camera's image width.
    pub width: usize,
    /// Foreground iff a value is `>= threshold`, on the scale of `data` (0 makes every pixel
    /// foreground); the Python layer turns its `[0, 1]` threshold into this.
    pub threshold: u8,
}

/// A thresholded matte, cropped and bit-packed (Python's `deepfuse.packed.PackedMatte`): pixel
/// `(x, y)` of the `width x height` image is foreground iff `x0 <= x < x0 + w`,
/// `y0 <= y < y0 + h` and bit `7 - (c % 8)` of `bits[(y - y0) * ceil(w / 8) + c / 8]` is set,
/// with `c = x - x0`. Every pixel outside the crop is background.
#[derive(Debug, Clone, Copy)]
pub struct PackedMatte<'a> {
    /// The crop's bits, row-major: `h` rows of `ceil(w / 8)` bytes, most significant bit first
    /// (bit 7 of a row's first byte is column `x0`), the last byte of a row padded.
    pub bits: &'a [u8],
    /// First column of the crop in the full image, in pixels.
    pub x0: usize,
    /// First row of the crop in the full image, in pixels.
    pub y0: usize,
    /// Width of the crop, in pixels (0: an empty crop, every pixel background).
    pub w: usize,
    /// Height of the crop, in pixels (0: an empty crop).
    pub h: usize,
    /// Width `W` of the full image, in pixels; the camera's image width.
    pub width: usize,
    /// Height `H` of the full image, in pixels; the camera's image height.
    pub height: usize,
}

impl PackedMatte<'_> {
    /// Whether pixel `(x, y)` of the full image is foreground.
    pub fn get(&self, x: usize, y: usize) -> bool {
        // `x - x0 >= w` rather than `x >= x0 + w`: the sum can overflow for a matte written
        // field by field (the kernels check theirs first, see `check_packed`).
        if x < self.x0 || y < self.y0 || x - self.x0 >= self.w || y - self.y0 >= self.h {
            return false;
        }
        let c = x - self.x0;
        (self.bits[(y - self.y0) * self.w.div_ceil(8) + c / 8] >> (7 - c % 8)) & 1 == 1
    }
}

/// Check one packed matte `arg` against camera `ci`: a crop inside the image, bits of the crop's
/// shape, the image size of the camera, and `height x (width + 8)` below 2^31 (the exact
/// kernels' pixel and bit indices are `i32`, see [`ExactPixel`]; `+ 8` for a crop row's padding
/// to whole bytes).
fn check_packed(arg: &str, m: &PackedMatte, cam: &Camera, ci: usize) -> Result<()> {
    let (x1, y1) = (m.x0.checked_add(m.w), m.y0.checked_add(m.h));
    if x1.is_none_or(|x| x > m.width) || y1.is_none_or(|y| y > m.height) {
        return Err(Error::shape(
            arg,
            format!(
                "crop x0={} y0={} w={} h={} reaches outside its {} x {} (W x H) image",
                m.x0, m.y0, m.w, m.h, m.width, m.height
            ),
        ));
    }
    let stride = m.w.div_ceil(8);
    // Checked: `h * stride` can overflow for a crop that fits an absurd image, and a product
    // wrapped to 0 would let empty bits pass.
    if m.h.checked_mul(stride) != Some(m.bits.len()) {
        return Err(Error::shape(
            arg,
            format!(
                "holds {} bytes of bits, expected {} x {stride} for a {} x {} crop",
                m.bits.len(),
                m.h,
                m.w,
                m.h
            ),
        ));
    }
    if m.width != cam.width || m.height != cam.height {
        return Err(Error::shape(
            arg,
            format!(
                "image is {} x {} (W x H) but camera {ci} has image size {} x {} (W x H)",
                m.width, m.height, cam.width, cam.height
            ),
        ));
    }
    if m.height.saturating_mul(m.width.saturating_add(8)) >= i32::MAX as usize {
        return Err(Error::shape(
            arg,
            format!("{} x {} pixels is more than the supported 2^31", m.width, m.height),
        ));
    }
    Ok(())
}

/// A row-major `height x width` matte of foreground probabilities in [0, 1].
#[derive(Debug, Clone, Copy)]
pub struct ProbMatte<'a> {
    /// The probabilities, row-major `(height, width)`: pixel `(col, row)` is
    /// `data[row * width + col]`; `height * width` of them.
    pub data: &'a [f32],
    /// Rows `H`, in pixels; the camera's image height.
    pub height: usize,
    /// Columns `W`, in pixels; the camera's image width.
    pub width: usize,
}

/// Check one matte `arg` of `len` values, `h x w` pixels, against camera `ci`: fewer than 2^31
/// pixels (the exact kernels' pixel indices are `i32`, see [`ExactPixel`]), `len` the pixel
/// count, the image size of the camera.
fn check_matte(arg: &str, len: usize, h: usize, w: usize, cam: &Camera, ci: usize) -> Result<()> {
    if h.saturating_mul(w) >= i32::MAX as usize {
        return Err(Error::shape(
            arg,
            format!("{h} x {w} pixels is more than the supported 2^31"),
        ));
    }
    if h * w != len {
        return Err(Error::shape(arg, format!("holds {len} values, expected {h} x {w}")));
    }
    if h != cam.height || w != cam.width {
        return Err(Error::shape(
            arg,
            format!(
                "is {h} x {w} (H x W) but camera {ci} has image size {} x {} (W x H)",
                cam.width, cam.height
            ),
        ));
    }
    Ok(())
}

/// Check every camera of a call ([`Camera::check`]), camera `ci` named `cameras[ci]`.
fn check_cameras(cameras: &[Camera]) -> Result<()> {
    for (ci, c) in cameras.iter().enumerate() {
        c.check(&format!("cameras[{ci}]"))?;
    }
    Ok(())
}

/// One slice of work: the `i`-th `R x R` slice of one camera's channel.
#[derive(Clone, Copy)]
struct SliceJob<'a> {
    matte: &'a Matte<'a>,
    cam: &'a Camera,
    grid: &'a Grid,
    i: usize,
    c: &'a Coeffs,
}

/// Sentinel pixel index for "this voxel sees nothing".
pub(crate) const OUTSIDE: i32 = -1;

/// The per-voxel projection of the exact multi-channel kernels, written once: the plain kernel
/// ([`fill_slice_impl`]) and the exact pass of the culled one (`cull::project8`) both call
/// [`ExactPixel::pixel`], so their volumes are bit-identical by construction. It holds the
/// per-camera constants, built once per slice (or vector) of voxels.
///
/// The arithmetic is exactly that of [`Camera::cam_to_pixel`] and [`Camera::pixel_index`]:
/// `floor(u + 0.5)` equals the truncation of `u + 0.5` once that is known to be `>= 0`.
#[derive(Clone, Copy)]
pub(crate) struct ExactPixel {
    /// The camera-coordinate step along j (`Affine::ey`), as three scalars.
    ey: (f64, f64, f64),
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    skew: f64,
    /// The image width and height as floats, for the range test.
    w: f64,
    h: f64,
}

impl ExactPixel {
    /// For camera `cam` and the voxel-to-camera map `a` of the grid (its `ey` is the step along
    /// j). `cam`'s image must have fewer than 2^31 pixels, as [`check_matte`] and
    /// [`check_packed`] make sure for the camera of every matte a kernel runs on:
    /// [`ExactPixel::pixel`]'s conversions rely on it.
    #[inline(always)]
    pub(crate) fn new(cam: &Camera, a: &Affine) -> Self {
        debug_assert!(cam.width.saturating_mul(cam.height) < i32::MAX as usize);
        ExactPixel {
            ey: (a.ey.x, a.ey.y, a.ey.z),
            fx: cam.fx,
            fy: cam.fy,
            cx: cam.cx,
            cy: cam.cy,
            skew: cam.skew,
            w: cam.width as f64,
            h: cam.height as f64,
        }
    }

    /// The pixel of the voxel whose camera coordinates are `row + ey * jf` (`row`: `origin +
    /// ex * i + ez * k` of the voxel's row, `jf`: its `j as f64`), through the distortion model
    /// `M` with coefficients `c`: `index(column, row)` of that pixel, or [`OUTSIDE`] where the
    /// voxel is behind the camera or its pixel is outside the image. `index` is evaluated either
    /// way (with `(0, 0)` for a voxel that sees nothing) and its result then dropped, so the
    /// computation is branch-free and vectorises.
    #[inline(always)]
    pub(crate) fn pixel<const M: u8>(
        &self,
        c: &Coeffs,
        row: (f64, f64, f64),
        jf: f64,
        index: impl Fn(i32, i32) -> i32,
    ) -> i32 {
        // Copied into locals first: read through `self` in the expressions below, the fields
        // compiled to different vector code in the culled kernel, ~3 % slower (packed_scene).
        let ExactPixel {
            ey: (eyx, eyy, eyz),
            fx,
            fy,
            cx,
            cy,
            skew,
            w,
            h,
        } = *self;
        let (rx, ry, rz) = row;
        let xc = rx + eyx * jf;
        let yc = ry + eyy * jf;
        let zc = rz + eyz * jf;
        let inv = 1.0 / zc;
        let (xd, yd) = distort::<M>(xc * inv, yc * inv, c);
        let u = fx * xd + skew * yd + cx + 0.5;
        let v = fy * yd + cy + 0.5;
        let ok = zc > 0.0 && u >= 0.0 && u < w && v >= 0.0 && v < h;
        // SAFETY: when `ok`, 0 <= u < width, so the truncating conversion is in range: `ok` also
        // needs 0 <= v < height, so height >= 1 and width <= width x height < 2^31, the bound
        // `check_matte` / `check_packed` enforce for the camera of every matte a kernel runs on
        // (see `new`). Otherwise the converted value is 0.0.
        let col = unsafe { (if ok { u } else { 0.0 }).to_int_unchecked::<i32>() };
        // SAFETY: likewise 0 <= v < height when `ok` (so width >= 1 and height <= width x height
        // < 2^31, by the same checks), else 0.0.
        let lin = unsafe { (if ok { v } else { 0.0 }).to_int_unchecked::<i32>() };
        let q = index(col, lin);
        if ok {
            q
        } else {
            OUTSIDE
        }
    }
}

/// Fill one `R x R` slice (fixed `i`) of one camera's channel.
///
/// Two passes per row of voxels: first the pixel index of every voxel ([`ExactPixel::pixel`],
/// pure arithmetic, which the compiler vectorises), then the matte lookups.
#[inline(always)]
fn fill_slice_impl<const M: u8>(out: &mut [u8], idx: &mut [i32], job: &SliceJob) {
    let SliceJob { matte, cam, grid, i, c } = *job;
    let r = grid.resolution;
    let a = grid.camera_affine(&cam.r, &cam.t);
    let px = ExactPixel::new(cam, &a);
    let wi = cam.width as i32;
    // The inner loop runs along j (horizontal in the world), so consecutive lookups fall in
    // nearby pixels of the same image rows; along k (vertical) every step would land in another
    // row, another cache line and often another page.
    let thr = matte.threshold;
    let data = matte.data;
    let jf_table: Vec<f64> = (0..r).map(|j| j as f64).collect();
    for k in 0..r {
        let row = a.origin + a.ex * i as f64 + a.ez * k as f64;
        for (slot, &jf) in idx[..r].iter_mut().zip(&jf_table[..r]) {
            // col < width and row < height (or both 0), so this is below width x height < 2^31.
            *slot = px.pixel::<M>(c, (row.x, row.y, row.z), jf, |col, row| row * wi + col);
        }
        for (j, &p) in idx[..r].iter().enumerate() {
            out[j * r + k] = if p >= 0 {
                data.get(p as usize).is_some_and(|&x| x >= thr) as u8
            } else {
                0
            };
        }
    }
}

/// One instance of the slice kernel compiled for a set of CPU features.
macro_rules! kernel_for_features {
    ($name:ident, $features:literal) => {
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = $features)]
        fn $name<const M: u8>(out: &mut [u8], idx: &mut [i32], job: &SliceJob) {
            fill_slice_impl::<M>(out, idx, job)
        }
    };
}

kernel_for_features!(fill_slice_avx512, "avx512f,avx512vl,avx512dq,avx512bw,avx2,fma");
kernel_for_features!(fill_slice_avx2, "avx2,fma");

fn fill_slice_dispatch<const M: u8>(isa: Isa, out: &mut [u8], idx: &mut [i32], job: &SliceJob) {
    match isa {
        // SAFETY: an `Isa` reaches a kernel only through `Exec`, whose constructor checked that
        // this CPU has the features these functions were compiled for.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { fill_slice_avx512::<M>(out, idx, job) },
        // SAFETY: as above (AVX2 and FMA were detected).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { fill_slice_avx2::<M>(out, idx, job) },
        _ => fill_slice_impl::<M>(out, idx, job),
    }
}

/// Fill one `R x R` slice (fixed `i`) of camera `cam`'s channel with the `isa` variant.
fn fill_slice(isa: Isa, out: &mut [u8], matte: &Matte, cam: &Camera, grid: &Grid, i: usize) {
    let mut idx = vec![0i32; grid.resolution];
    // Zero coefficients select the cheaper kernels; the results are identical (see MODEL_RADIAL).
    let (m, c): (u8, Coeffs) = cam.dist.specialised();
    let job = SliceJob {
        matte,
        cam,
        grid,
        i,
        c: &c,
    };
    match m {
        MODEL_OPENCV => fill_slice_dispatch::<MODEL_OPENCV>(isa, out, &mut idx, &job),
        MODEL_H36M => fill_slice_dispatch::<MODEL_H36M>(isa, out, &mut idx, &job),
        MODEL_RADIAL => fill_slice_dispatch::<MODEL_RADIAL>(isa, out, &mut idx, &job),
        _ => fill_slice_dispatch::<MODEL_NONE>(isa, out, &mut idx, &job),
    }
}

/// Which kernel computes a volume; both give bit-identical results.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Method {
    /// Every voxel projected through every camera (the reference).
    Plain,
    /// Blocks of voxels decided from the matte where its pixels are uniform (module `cull`).
    #[default]
    Culled,
}

/// Multi-channel volumes of `n = grids.len()` frames.
///
/// `mattes` holds `n * cameras.len()` mattes, frame-major (frame f, camera c at `f*K + c`);
/// the result is `(n, K, R, R, R)` row-major. All grids must share one resolution. Runs the
/// kernel variant `DEEPFUSE_KERNEL` selects (see [`crate::exec`]) with the default
/// [`Method`] (culled).
///
/// Every camera is checked first ([`Camera::check`]; an invalid one is an error naming
/// `cameras[c]` or its field), then every grid and matte. Parallel on the current rayon pool:
/// rayon's global one unless called inside [`crate::pool::install`] (see
/// [the crate documentation](crate#threads-and-fork) on `fork()`). The culled kernel keeps
/// scratch tables per worker thread between calls (a byte per pixel of a matte's crop, one per
/// 4^3 voxels); a table above 4 MiB is shrunk once 64 channels in a row on its worker needed
/// under a quarter of it.
pub fn multi_channel_volume_batch(mattes: &[Matte], cameras: &[Camera], grids: &[Grid]) -> Result<Vec<u8>> {
    multi_channel_volume_batch_with(mattes, cameras, grids, Method::default(), &Exec::from_env()?)
}

/// The common resolution of a batch's `grids`, after checking that `count` inputs (named `arg`,
/// `what` in the message) are `grids.len()` frames x `k` cameras; `None` for an empty batch.
fn batch_resolution(arg: &str, what: &str, count: usize, k: usize, grids: &[Grid]) -> Result<Option<usize>> {
    let n = grids.len();
    if count != n * k {
        return Err(Error::shape(
            arg,
            format!("expected {n} frames x {k} cameras = {} {what}, got {count}", n * k),
        ));
    }
    let Some(first) = grids.first() else {
        return Ok(None);
    };
    for (gi, g) in grids.iter().enumerate() {
        g.check(&format!("grids[{gi}]"))?;
    }
    let r = first.resolution;
    if let Some((gi, g)) = grids.iter().enumerate().find(|(_, g)| g.resolution != r) {
        return Err(Error::grid(
            format!("grids[{gi}]"),
            format!("resolution {} differs from grids[0]'s {r}", g.resolution),
        ));
    }
    Ok(Some(r))
}

/// [`multi_channel_volume_batch`] with an explicit kernel (`method`), kernel variant and cancel
/// flag (both methods run `exec`'s variant and stop once its flag is set). Checks, thread pool
/// and scratch memory as for [`multi_channel_volume_batch`].
pub fn multi_channel_volume_batch_with(
    mattes: &[Matte],
    cameras: &[Camera],
    grids: &[Grid],
    method: Method,
    exec: &Exec,
) -> Result<Vec<u8>> {
    check_cameras(cameras)?;
    let k = cameras.len();
    let n = grids.len();
    let Some(r) = batch_resolution("mattes", "mattes", mattes.len(), k, grids)? else {
        return Ok(Vec::new());
    };
    for (mi, m) in mattes.iter().enumerate() {
        check_matte(
            &format!("mattes[{}][{}]", mi / k.max(1), mi % k.max(1)),
            m.data.len(),
            m.height,
            m.width,
            &cameras[mi % k],
            mi % k,
        )?;
    }
    let slice = r * r;
    let what = format!("multi-channel volumes ({n} frames x {k} cameras x {r}^3 voxels)");
    let mut out = try_zeroed(&what, n.saturating_mul(k).saturating_mul(r).saturating_mul(slice))?;
    if k == 0 {
        return Ok(out);
    }
    let isa = exec.isa();
    if method == Method::Culled {
        // One task per channel; the kernel polls the cancel flag between its top-level blocks.
        out.par_chunks_mut(r * slice).enumerate().try_for_each(|(fc, chunk)| {
            crate::cull::mcv_channel(exec, chunk, &mattes[fc], &cameras[fc % k], &grids[fc / k])
        })?;
        exec.cancel.check()?;
        return Ok(out);
    }
    out.par_chunks_mut(slice).enumerate().for_each(|(idx, chunk)| {
        if exec.cancel.is_cancelled() {
            return;
        }
        let i = idx % r;
        let fc = idx / r; // frame * K + camera
        fill_slice(isa, chunk, &mattes[fc], &cameras[fc % k], &grids[fc / k], i);
    });
    exec.cancel.check()?;
    Ok(out)
}

/// Multi-channel volumes of `n = grids.len()` frames from bit-packed mattes (`packed` frame-major,
/// `n * K` of them), with the culled kernel, `exec`'s kernel variant and cancel flag. The result,
/// `(n, K, R, R, R)` row-major, is bit-identical to [`multi_channel_volume_batch_with`] (either
/// method) on the unpacked mattes: a voxel whose pixel lies outside a crop is 0. Checks
/// (cameras first), thread pool and scratch memory as for [`multi_channel_volume_batch`].
pub fn multi_channel_volume_packed_batch_with(
    packed: &[PackedMatte],
    cameras: &[Camera],
    grids: &[Grid],
    exec: &Exec,
) -> Result<Vec<u8>> {
    check_cameras(cameras)?;
    let k = cameras.len();
    let n = grids.len();
    let Some(r) = batch_resolution("packed", "packed mattes", packed.len(), k, grids)? else {
        return Ok(Vec::new());
    };
    for (mi, m) in packed.iter().enumerate() {
        let (f, c) = (mi / k.max(1), mi % k.max(1));
        check_packed(&format!("packed[{f}][{c}]"), m, &cameras[c], c)?;
    }
    let chan = r * r * r;
    let what = format!("multi-channel volumes ({n} frames x {k} cameras x {r}^3 voxels)");
    let mut out = try_zeroed(&what, n.saturating_mul(k).saturating_mul(chan))?;
    if k == 0 {
        return Ok(out);
    }
    out.par_chunks_mut(chan).enumerate().try_for_each(|(fc, chunk)| {
        let m = &packed[fc];
        if m.w == 0 || m.h == 0 {
            return Ok(());
        }
        crate::cull::mcv_channel(exec, chunk, m, &cameras[fc % k], &grids[fc / k])
    })?;
    exec.cancel.check()?;
    Ok(out)
}

/// One `R x R` slice (fixed `i`) of the probabilistic visual hull, `chunk` starting at 1.
#[inline(always)]
fn pvh_slice(chunk: &mut [f32], i: usize, r: usize, mattes: &[ProbMatte], cameras: &[Camera], affines: &[Affine]) {
    for ((m, cam), a) in mattes.iter().zip(cameras).zip(affines) {
        for j in 0..r {
            let row = a.origin + a.ex * i as f64 + a.ey * j as f64;
            for (k, o) in chunk[j * r..(j + 1) * r].iter_mut().enumerate() {
                if *o == 0.0 {
                    continue;
                }
                let kf = k as f64;
                let p = row + a.ez * kf;
                let val = match cam.cam_to_pixel(p.x, p.y, p.z).and_then(|(u, v)| cam.pixel_index(u, v)) {
                    Some(idx) => m.data[idx],
                    None => 0.0,
                };
                *o *= val;
            }
        }
    }
}

isa_variants!(
    fn pvh_slice_for(chunk: &mut [f32], i: usize, r: usize, mattes: &[ProbMatte], cameras: &[Camera], affines: &[Affine]) => pvh_slice
);

/// Probabilistic visual hull: per voxel the product over cameras of the foreground probability
/// at the voxel's pixel (0 where a camera does not see the voxel). Result `(R, R, R)`.
/// Runs the kernel variant `DEEPFUSE_KERNEL` selects with the default [`Method`] (culled).
///
/// Every camera is checked first ([`Camera::check`]). Parallel on the current rayon pool:
/// rayon's global one unless called inside [`crate::pool::install`] (see
/// [the crate documentation](crate#threads-and-fork) on `fork()`).
pub fn probabilistic_visual_hull(mattes: &[ProbMatte], cameras: &[Camera], grid: &Grid) -> Result<Vec<f32>> {
    probabilistic_visual_hull_with(mattes, cameras, grid, Method::default(), &Exec::from_env()?)
}

/// [`probabilistic_visual_hull`] with an explicit kernel (`method`), kernel variant and cancel
/// flag. The culled kernel is exact for values in `[+0.0, 1.0]`; mattes holding anything else
/// (the Python layer rejects them) take the plain one. Checks and thread pool as for
/// [`probabilistic_visual_hull`].
pub fn probabilistic_visual_hull_with(
    mattes: &[ProbMatte],
    cameras: &[Camera],
    grid: &Grid,
    method: Method,
    exec: &Exec,
) -> Result<Vec<f32>> {
    check_cameras(cameras)?;
    if mattes.len() != cameras.len() {
        return Err(Error::shape(
            "mattes",
            format!(
                "expected {} mattes (one per camera), got {}",
                cameras.len(),
                mattes.len()
            ),
        ));
    }
    if cameras.is_empty() {
        return Err(Error::shape("cameras", "at least one camera is required"));
    }
    grid.check("grid")?;
    for (ci, (m, c)) in mattes.iter().zip(cameras).enumerate() {
        check_matte(&format!("mattes[{ci}]"), m.data.len(), m.height, m.width, c, ci)?;
    }
    if method == Method::Culled {
        if let Some(out) = crate::cull::pvh_culled(exec, mattes, cameras, grid)? {
            return Ok(out);
        }
    }
    let r = grid.resolution;
    let affines: Vec<Affine> = cameras.iter().map(|c| grid.camera_affine(&c.r, &c.t)).collect();
    let mut out = try_filled(&format!("probabilistic visual hull ({r}^3 voxels)"), r * r * r, 1.0f32)?;
    let isa = exec.isa();
    out.par_chunks_mut(r * r).enumerate().for_each(|(i, chunk)| {
        if !exec.cancel.is_cancelled() {
            pvh_slice_for(isa, chunk, i, r, mattes, cameras, &affines);
        }
    });
    exec.cancel.check()?;
    Ok(out)
}

/// Pixel coordinates `(u, v)` of world points `(n, 3)` (mm); NaN for points behind the
/// camera. The camera is checked first ([`Camera::check`], named `"camera"`). Parallel on the
/// current rayon pool: rayon's global one unless called inside [`crate::pool::install`] (see
/// [the crate documentation](crate#threads-and-fork) on `fork()`).
pub fn project_points(camera: &Camera, points: &[f64]) -> Result<Vec<f64>> {
    camera.check("camera")?;
    let n = crate::error::rows_of("points", points, 3)?;
    let mut out = try_zeroed(&format!("projections of {n} points"), 2 * n)?;
    out.par_chunks_mut(2).zip(points.par_chunks(3)).for_each(|(o, p)| {
        let x = nalgebra::Vector3::new(p[0], p[1], p[2]);
        let (u, v) = camera.project(&x).unwrap_or((f64::NAN, f64::NAN));
        o[0] = u;
        o[1] = v;
    });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn camera(w: usize, h: usize) -> Camera {
        // Looks down -z from 3 m above the origin: camera axes x = world x, y = -world y, z = -world z.
        let mut p = vec![500.0, 500.0, (w as f64 - 1.0) / 2.0, (h as f64 - 1.0) / 2.0, 0.0];
        p.extend_from_slice(&[1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0]);
        p.extend_from_slice(&[0.0, 0.0, 3000.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        p.extend_from_slice(&[w as f64, h as f64]);
        Camera::from_packed("cam", &p).unwrap()
    }

    #[test]
    fn full_foreground_sees_every_voxel_in_view() {
        let cam = camera(64, 48);
        let data = vec![255u8; 64 * 48];
        let m = Matte {
            data: &data,
            height: 48,
            width: 64,
            threshold: 128,
        };
        let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.3, 20.0, 8.0]).unwrap();
        let v = multi_channel_volume_batch(&[m], std::slice::from_ref(&cam), std::slice::from_ref(&g)).unwrap();
        let a = g.world_affine();
        for i in 0..8 {
            for j in 0..8 {
                for k in 0..8 {
                    let x: Vector3<f64> = a.at(i as f64, j as f64, k as f64);
                    let (u, vv) = cam.project(&x).unwrap();
                    let expect = cam.pixel_index(u, vv).is_some() as u8;
                    assert_eq!(v[(i * 8 + j) * 8 + k], expect);
                }
            }
        }
    }

    #[test]
    fn threshold_applies() {
        let cam = camera(16, 16);
        let data = vec![127u8; 256];
        let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 1.0, 2.0]).unwrap();
        let v = multi_channel_volume_batch(
            &[Matte {
                data: &data,
                height: 16,
                width: 16,
                threshold: 128,
            }],
            std::slice::from_ref(&cam),
            std::slice::from_ref(&g),
        )
        .unwrap();
        assert!(v.iter().all(|&x| x == 0));
        let v = multi_channel_volume_batch(
            &[Matte {
                data: &data,
                height: 16,
                width: 16,
                threshold: 127,
            }],
            &[cam],
            &[g],
        )
        .unwrap();
        assert!(v.iter().all(|&x| x == 1));
    }

    #[test]
    fn mismatched_mattes_are_errors() {
        let cam = camera(16, 16);
        let data = vec![0u8; 100];
        let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 1.0, 2.0]).unwrap();
        let m = Matte {
            data: &data,
            height: 10,
            width: 10,
            threshold: 1,
        };
        assert!(matches!(
            multi_channel_volume_batch(&[m], std::slice::from_ref(&cam), std::slice::from_ref(&g)),
            Err(Error::Shape { .. })
        ));
        assert!(matches!(
            multi_channel_volume_batch(&[], &[cam], &[g]),
            Err(Error::Shape { .. })
        ));
    }

    /// `(argument, detail)` of an error, for comparing with a hand-written expectation.
    fn parts(e: Error) -> (String, String) {
        (e.argument().unwrap_or("").to_string(), e.detail())
    }

    fn grid(r: f64) -> Grid {
        Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 100.0, r]).unwrap()
    }

    /// A 16 x 16 uint8 matte over `data` (256 values), thresholded at 1.
    fn matte16(data: &[u8]) -> Matte<'_> {
        Matte {
            data,
            height: 16,
            width: 16,
            threshold: 1,
        }
    }

    /// A packed 16 x 16 matte with an empty crop (all background).
    fn empty_packed16() -> PackedMatte<'static> {
        PackedMatte {
            bits: &[],
            x0: 0,
            y0: 0,
            w: 0,
            h: 0,
            width: 16,
            height: 16,
        }
    }

    #[test]
    fn grids_of_a_batch_must_share_their_resolution() {
        let cam = camera(16, 16);
        let data = vec![255u8; 256];
        let (m, p) = (matte16(&data), empty_packed16());
        let grids = [grid(2.0), grid(2.0), grid(3.0)];
        let cams = std::slice::from_ref(&cam);
        let expect = (
            "grids[2]".to_string(),
            "resolution 3 differs from grids[0]'s 2".to_string(),
        );
        let exec = Exec::from_env().unwrap();
        for method in [Method::Plain, Method::Culled] {
            let e = multi_channel_volume_batch_with(&[m; 3], cams, &grids, method, &exec).unwrap_err();
            assert!(matches!(e, Error::Grid { .. }), "{e:?}");
            assert_eq!(parts(e), expect);
        }
        let e = multi_channel_volume_packed_batch_with(&[p; 3], cams, &grids, &exec).unwrap_err();
        assert!(matches!(e, Error::Grid { .. }), "{e:?}");
        assert_eq!(parts(e), expect);
    }

    /// A `Grid` written field by field with resolution 0 panicked in `par_chunks_mut` ("chunk
    /// size must not be zero"): every kernel checks its grids first.
    #[test]
    fn grids_written_field_by_field_are_checked() {
        let cam = camera(16, 16);
        let (data, prob) = (vec![255u8; 256], vec![1.0f32; 256]);
        let (m, p) = (matte16(&data), empty_packed16());
        let pm = ProbMatte {
            data: &prob,
            height: 16,
            width: 16,
        };
        let exec = Exec::from_env().unwrap();
        let detail = "resolution must be an integer in 1..=1024, got 0".to_string();
        let zero = Grid {
            resolution: 0,
            ..grid(4.0)
        };
        let grids = [grid(4.0), zero.clone()];
        let cams = std::slice::from_ref(&cam);
        for method in [Method::Plain, Method::Culled] {
            let e = multi_channel_volume_batch_with(&[m; 2], cams, &grids, method, &exec).unwrap_err();
            assert_eq!(parts(e), ("grids[1]".to_string(), detail.clone()));
            let e = probabilistic_visual_hull_with(&[pm], cams, &zero, method, &exec).unwrap_err();
            assert_eq!(parts(e), ("grid".to_string(), detail.clone()));
        }
        let e = multi_channel_volume_packed_batch_with(&[p; 2], cams, &grids, &exec).unwrap_err();
        assert_eq!(parts(e), ("grids[1]".to_string(), detail.clone()));
        let e = crate::bones::bone_cylinders(&[0.0; 3], &[1.0, 0.0, 0.0], &zero, 1.0, None).unwrap_err();
        assert_eq!(parts(e), ("grid".to_string(), detail));
        let nan = Grid {
            voxel_size: f64::NAN,
            ..grid(4.0)
        };
        let e = probabilistic_visual_hull(&[pm], cams, &nan).unwrap_err();
        assert!(matches!(e, Error::NonFinite { index: 4, .. }), "{e:?}");
    }

    #[test]
    fn the_hull_needs_one_matte_per_camera_and_a_camera() {
        let cam = camera(16, 16);
        let prob = vec![0.5f32; 256];
        let pm = ProbMatte {
            data: &prob,
            height: 16,
            width: 16,
        };
        let g = grid(4.0);
        let exec = Exec::from_env().unwrap();
        for method in [Method::Plain, Method::Culled] {
            let two = [cam.clone(), cam.clone()];
            let e = probabilistic_visual_hull_with(&[pm], &two, &g, method, &exec).unwrap_err();
            assert!(matches!(e, Error::Shape { .. }), "{e:?}");
            assert_eq!(
                parts(e),
                (
                    "mattes".to_string(),
                    "expected 2 mattes (one per camera), got 1".to_string()
                )
            );
            let e =
                probabilistic_visual_hull_with(&[pm, pm], std::slice::from_ref(&cam), &g, method, &exec).unwrap_err();
            assert_eq!(
                parts(e),
                (
                    "mattes".to_string(),
                    "expected 1 mattes (one per camera), got 2".to_string()
                )
            );
            let e = probabilistic_visual_hull_with(&[], &[], &g, method, &exec).unwrap_err();
            assert!(matches!(e, Error::Shape { .. }), "{e:?}");
            assert_eq!(
                parts(e),
                ("cameras".to_string(), "at least one camera is required".to_string())
            );
        }
    }

    #[test]
    fn projected_points_come_in_rows_of_three() {
        let cam = camera(16, 16);
        for n in [1, 2, 4, 7] {
            let e = project_points(&cam, &vec![0.0; n]).unwrap_err();
            assert!(matches!(e, Error::Shape { .. }), "{e:?}");
            assert_eq!(
                parts(e),
                (
                    "points".to_string(),
                    format!("expected rows of 3 values, got {n} values")
                )
            );
        }
        assert!(project_points(&cam, &[]).unwrap().is_empty());
        // a point 3 m in front of the camera, on its axis: the principal point (7.5, 7.5)
        assert_eq!(project_points(&cam, &[0.0, 0.0, 0.0]).unwrap(), [7.5, 7.5]);
    }

    /// A matte must have its camera's width as well as its height (here 16 x 8 pixels, as many
    /// values, for a 16 x 16 camera), and the error names frame and camera of a batch's matte:
    /// the second matte of frame 0 is `mattes[0][1]`.
    #[test]
    fn a_matte_of_the_wrong_width_is_named_by_frame_and_camera() {
        let cams = [camera(16, 16), camera(16, 16)];
        let (full, narrow) = (vec![255u8; 256], vec![255u8; 128]);
        let m = matte16(&full);
        let bad = Matte {
            data: &narrow,
            height: 16,
            width: 8,
            threshold: 1,
        };
        let exec = Exec::from_env().unwrap();
        let text = "is 16 x 8 (H x W) but camera 1 has image size 16 x 16 (W x H)".to_string();
        for method in [Method::Plain, Method::Culled] {
            let e = multi_channel_volume_batch_with(&[m, bad, m, m], &cams, &[grid(2.0), grid(2.0)], method, &exec)
                .unwrap_err();
            assert!(matches!(e, Error::Shape { .. }), "{e:?}");
            assert_eq!(parts(e), ("mattes[0][1]".to_string(), text.clone()));
        }
        let prob = vec![1.0f32; 128];
        let pm = ProbMatte {
            data: &prob,
            height: 16,
            width: 8,
        };
        let e = probabilistic_visual_hull(&[pm], &cams[..1], &grid(2.0)).unwrap_err();
        let text = "is 16 x 8 (H x W) but camera 0 has image size 16 x 16 (W x H)".to_string();
        assert_eq!(parts(e), ("mattes[0]".to_string(), text));
    }

    /// A point behind the camera (`z_cam = 3000 - 4000 = -1000` mm) or on its plane
    /// (`z_cam = 0`) projects to NaN; one in front to its pixel.
    #[test]
    fn points_behind_the_camera_project_to_nan() {
        let cam = camera(16, 16);
        let uv = project_points(&cam, &[0.0, 0.0, 4000.0, 30.0, 60.0, 3000.0, 30.0, -60.0, 0.0]).unwrap();
        assert!(uv[..4].iter().all(|v| v.is_nan()), "{uv:?}");
        // x_cam = (30, 60, 3000): u = 500 * 0.01 + 7.5, v = 500 * 0.02 + 7.5
        assert!((uv[4] - 12.5).abs() < 1e-12 && (uv[5] - 17.5).abs() < 1e-12, "{uv:?}");
    }

    #[test]
    fn mattes_of_2_31_pixels_or_more_are_refused() {
        let gs = &[grid(1.0)];
        let exec = Exec::from_env().unwrap();
        let too_many = |w: usize, h: usize| format!("{w} x {h} pixels is more than the supported 2^31");
        // full mattes: h x w < 2^31 - 1, checked before the data's length (no buffer needed)
        let m = |h: usize, w: usize| Matte {
            data: &[],
            height: h,
            width: w,
            threshold: 1,
        };
        let cams = &[camera(1 << 20, 1 << 20)];
        let limit = i32::MAX as usize;
        for (h, w) in [
            (1, limit),
            (1 << 11, 1 << 20),
            (1 << 20, 1 << 20),
            (usize::MAX, usize::MAX),
        ] {
            let e = multi_channel_volume_batch_with(&[m(h, w)], cams, gs, Method::Plain, &exec).unwrap_err();
            assert!(matches!(e, Error::Shape { .. }), "{e:?}");
            assert_eq!(parts(e), ("mattes[0][0]".to_string(), too_many(h, w)));
        }
        // one pixel fewer passes that check and fails on the (empty) data instead
        let e = multi_channel_volume_batch_with(&[m(1, limit - 1)], cams, gs, Method::Plain, &exec).unwrap_err();
        let expect = format!("holds 0 values, expected 1 x {}", limit - 1);
        assert_eq!(parts(e), ("mattes[0][0]".to_string(), expect));
        let pm = ProbMatte {
            data: &[],
            height: 1 << 16,
            width: 1 << 15,
        };
        let e = probabilistic_visual_hull(&[pm], cams, &gs[0]).unwrap_err();
        assert_eq!(parts(e), ("mattes[0]".to_string(), too_many(1 << 16, 1 << 15)));
        // packed mattes: height x (width + 8) < 2^31 - 1 (rows padded to whole bytes), with an
        // empty crop
        let packed = empty_packed;
        let (w, h) = (1 << 20, 2048); // 2048 x (2^20 + 8) > 2^31
        let e = multi_channel_volume_packed_batch_with(&[packed(w, h)], &[camera(w, h)], gs, &exec).unwrap_err();
        assert!(matches!(e, Error::Shape { .. }), "{e:?}");
        assert_eq!(parts(e), ("packed[0][0]".to_string(), too_many(w, h)));
        // 2047 x (2^20 + 8) < 2^31: accepted (an empty crop sees nothing)
        let v = multi_channel_volume_packed_batch_with(&[packed(w, h - 1)], &[camera(w, h - 1)], gs, &exec).unwrap();
        assert_eq!(v, [0]);
    }

    /// A packed matte of `width x height` pixels with an empty crop (no bits).
    fn empty_packed(width: usize, height: usize) -> PackedMatte<'static> {
        PackedMatte {
            bits: &[],
            x0: 0,
            y0: 0,
            w: 0,
            h: 0,
            width,
            height,
        }
    }

    /// A packed matte's bit rows are padded to whole bytes: 2^20 rows of 2047 pixels are
    /// 2146435072 pixels (< 2^31) but 2^20 x 2048 bits (= 2^31), which the `i32` bit indices
    /// cannot address. The check bounds a row's padded bits by `width + 8`: 2^20 rows of 2039
    /// pixels (2^20 x 2047 < 2^31) are accepted.
    #[test]
    fn packed_mattes_count_their_padding_against_2_31() {
        let gs = &[grid(1.0)];
        let exec = Exec::from_env().unwrap();
        let (packed, h) = (empty_packed, 1 << 20);
        let e = multi_channel_volume_packed_batch_with(&[packed(2047, h)], &[camera(2047, h)], gs, &exec).unwrap_err();
        assert!(matches!(e, Error::Shape { .. }), "{e:?}");
        assert_eq!(
            parts(e),
            (
                "packed[0][0]".to_string(),
                "2047 x 1048576 pixels is more than the supported 2^31".to_string()
            )
        );
        let v = multi_channel_volume_packed_batch_with(&[packed(2039, h)], &[camera(2039, h)], gs, &exec).unwrap();
        assert_eq!(v, [0]);
    }

    /// `h x ceil(w / 8)` wrapping to 0 (2^32 x 2^32) let empty bits pass the byte count, and
    /// the crop was then refused for another reason; the checked product names the bits.
    #[cfg(target_pointer_width = "64")]
    #[test]
    fn a_crop_whose_byte_count_overflows_is_refused_for_its_bits() {
        let (w, h) = (1usize << 35, 1usize << 32);
        let p = PackedMatte {
            bits: &[],
            x0: 0,
            y0: 0,
            w,
            h,
            width: w,
            height: h,
        };
        let cam = camera(16, 16);
        let exec = Exec::from_env().unwrap();
        let e = multi_channel_volume_packed_batch_with(&[p], &[cam], &[grid(2.0)], &exec).unwrap_err();
        assert!(matches!(e, Error::Shape { .. }), "{e:?}");
        assert_eq!(
            parts(e),
            (
                "packed[0][0]".to_string(),
                format!(
                    "holds 0 bytes of bits, expected {h} x {} for a {w} x {h} crop",
                    1usize << 32
                )
            )
        );
        // `get` does not compute `x0 + w` (which overflows here): column 1 of the crop is set
        let q = PackedMatte {
            bits: &[0b0100_0000],
            x0: usize::MAX - 1,
            w: 4,
            h: 1,
            ..p
        };
        assert!(q.get(usize::MAX, 0));
        assert!(!q.get(usize::MAX - 1, 0));
        assert!(!q.get(0, 0));
        assert!(!q.get(usize::MAX, 1));
    }

    #[test]
    fn pvh_is_product_of_probabilities() {
        let cam = camera(16, 16);
        let a = vec![0.5f32; 256];
        let b = vec![0.25f32; 256];
        let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 1.0, 2.0]).unwrap();
        let ms = [
            ProbMatte {
                data: &a,
                height: 16,
                width: 16,
            },
            ProbMatte {
                data: &b,
                height: 16,
                width: 16,
            },
        ];
        let v = probabilistic_visual_hull(&ms, &[cam.clone(), cam], &g).unwrap();
        assert!(v.iter().all(|&x| (x - 0.125).abs() < 1e-7));
    }
}
