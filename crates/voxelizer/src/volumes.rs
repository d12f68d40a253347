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
    pub data: &'a [u8],
    pub height: usize,
    pub width: usize,
    pub threshold: u8,
}

/// A thresholded matte, cropped and bit-packed (Python's `deepfuse.packed.PackedMatte`): pixel
/// `(x, y)` of the `width x height` image is foreground iff `x0 <= x < x0 + w`,
/// `y0 <= y < y0 + h` and bit `7 - (c % 8)` of `bits[(y - y0) * ceil(w / 8) + c / 8]` is set,
/// with `c = x - x0`. Every pixel outside the crop is background.
#[derive(Debug, Clone, Copy)]
pub struct PackedMatte<'a> {
    pub bits: &'a [u8],
    pub x0: usize,
    pub y0: usize,
    pub w: usize,
    pub h: usize,
    pub width: usize,
    pub height: usize,
}

impl PackedMatte<'_> {
    /// Whether pixel `(x, y)` of the full image is foreground.
    pub fn get(&self, x: usize, y: usize) -> bool {
        if x < self.x0 || y < self.y0 || x >= self.x0 + self.w || y >= self.y0 + self.h {
            return false;
        }
        let c = x - self.x0;
        (self.bits[(y - self.y0) * self.w.div_ceil(8) + c / 8] >> (7 - c % 8)) & 1 == 1
    }
}

/// Check one packed matte `arg` against camera `ci`: a crop inside the image, bits of the crop's
/// shape, the image size of the camera.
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
    if m.bits.len() != m.h * stride {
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
    if m.height.saturating_mul(m.width + 8) >= i32::MAX as usize {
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
    pub data: &'a [f32],
    pub height: usize,
    pub width: usize,
}

fn check_matte(arg: &str, len: usize, h: usize, w: usize, cam: &Camera, ci: usize) -> Result<()> {
    if len != h * w {
        return Err(Error::shape(arg, format!("holds {len} values, expected {h} x {w}")));
    }
    if h.saturating_mul(w) >= i32::MAX as usize {
        return Err(Error::shape(
            arg,
            format!("{h} x {w} pixels is more than the supported 2^31"),
        ));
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

/// Fill one `R x R` slice (fixed `i`) of one camera's channel.
///
/// Two passes per row of voxels: first the pixel index of every voxel (pure arithmetic, which
/// the compiler vectorises), then the matte lookups. The arithmetic is exactly that of
/// [`Camera::cam_to_pixel`] and [`Camera::pixel_index`]: `floor(u + 0.5)` equals the truncation
/// of `u + 0.5` once that is known to be `>= 0`.
#[inline(always)]
fn fill_slice_impl<const M: u8>(out: &mut [u8], idx: &mut [i32], job: &SliceJob) {
    let SliceJob { matte, cam, grid, i, c } = *job;
    let r = grid.resolution;
    let a = grid.camera_affine(&cam.r, &cam.t);
    let (fx, fy, cx, cy, skew) = (cam.fx, cam.fy, cam.cx, cam.cy, cam.skew);
    let (w, h) = (cam.width as f64, cam.height as f64);
    let wi = cam.width as i32;
    // The inner loop runs along j (horizontal in the world), so consecutive lookups fall in
    // nearby pixels of the same image rows; along k (vertical) every step would land in another
    // row, another cache line and often another page.
    let (eyx, eyy, eyz) = (a.ey.x, a.ey.y, a.ey.z);
    let thr = matte.threshold;
    let data = matte.data;
    let jf_table: Vec<f64> = (0..r).map(|j| j as f64).collect();
    for k in 0..r {
        let row = a.origin + a.ex * i as f64 + a.ez * k as f64;
        let (rx, ry, rz) = (row.x, row.y, row.z);
        for (slot, &jf) in idx[..r].iter_mut().zip(&jf_table[..r]) {
            let xc = rx + eyx * jf;
            let yc = ry + eyy * jf;
            let zc = rz + eyz * jf;
            let inv = 1.0 / zc;
            let (xd, yd) = distort::<M>(xc * inv, yc * inv, c);
            let u = fx * xd + skew * yd + cx + 0.5;
            let v = fy * yd + cy + 0.5;
            let ok = zc > 0.0 && u >= 0.0 && u < w && v >= 0.0 && v < h;
            // SAFETY: when `ok`, 0 <= u < width < 2^31, so the truncating conversion is in range;
            // otherwise the converted value is 0.0.
            let col = unsafe { (if ok { u } else { 0.0 }).to_int_unchecked::<i32>() };
            // SAFETY: likewise 0 <= v < height < 2^31 when `ok`, else 0.0.
            let lin = unsafe { (if ok { v } else { 0.0 }).to_int_unchecked::<i32>() };
            *slot = if ok { lin * wi + col } else { OUTSIDE };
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
/// flag (both methods run `exec`'s variant and stop once its flag is set).
pub fn multi_channel_volume_batch_with(
    mattes: &[Matte],
    cameras: &[Camera],
    grids: &[Grid],
    method: Method,
    exec: &Exec,
) -> Result<Vec<u8>> {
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
/// method) on the unpacked mattes: a voxel whose pixel lies outside a crop is 0.
pub fn multi_channel_volume_packed_batch_with(
    packed: &[PackedMatte],
    cameras: &[Camera],
    grids: &[Grid],
    exec: &Exec,
) -> Result<Vec<u8>> {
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
pub fn probabilistic_visual_hull(mattes: &[ProbMatte], cameras: &[Camera], grid: &Grid) -> Result<Vec<f32>> {
    probabilistic_visual_hull_with(mattes, cameras, grid, Method::default(), &Exec::from_env()?)
}

/// [`probabilistic_visual_hull`] with an explicit kernel (`method`), kernel variant and cancel
/// flag. The culled kernel is exact for values in `[+0.0, 1.0]`; mattes holding anything else
/// (the Python layer rejects them) take the plain one.
pub fn probabilistic_visual_hull_with(
    mattes: &[ProbMatte],
    cameras: &[Camera],
    grid: &Grid,
    method: Method,
    exec: &Exec,
) -> Result<Vec<f32>> {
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

/// Pixel coordinates `(u, v)` of world points `(n, 3)`; NaN for points behind the camera.
pub fn project_points(camera: &Camera, points: &[f64]) -> Result<Vec<f64>> {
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
