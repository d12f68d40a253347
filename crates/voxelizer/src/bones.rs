//! Bone-cylinder volumes: voxel value 1 iff the distance from its centre to the half-line
//! `{a + t d : t >= 0}` is `<= radius` (a round cap at the start joint); with `max_length`
//! the half-line becomes the segment `0 <= t <= max_length` (a capsule).

use nalgebra::Vector3;
use rayon::prelude::*;

use crate::alloc::try_zeroed;
use crate::error::{check_finite, Error, Result};
use crate::exec::{isa_variants, Exec};
use crate::grid::{Affine, Grid};

/// One bone as the kernel sees it: start `a` (mm), unit direction `d`, squared radius `r2`, and
/// segment length `lmax` (infinite for a half-line).
#[derive(Clone, Copy)]
struct Ray {
    a: Vector3<f64>,
    d: Vector3<f64>,
    r2: f64,
    lmax: f64,
}

/// One bone's `R x R` slice (fixed `i`) of a grid of `r` voxels a side.
#[inline(always)]
fn bone_slice(chunk: &mut [u8], i: usize, r: usize, aff: &Affine, ray: &Ray) {
    let Ray { a, d, r2, lmax } = *ray;
    let (dx, dy, dz) = (d.x, d.y, d.z);
    let (sx, sy, sz) = (aff.ez.x, aff.ez.y, aff.ez.z);
    for j in 0..r {
        let row = aff.origin + aff.ex * i as f64 + aff.ey * j as f64 - a;
        let (rx, ry, rz) = (row.x, row.y, row.z);
        // Plain scalar arithmetic (no branches) so the loop vectorises.
        for (k, o) in chunk[j * r..(j + 1) * r].iter_mut().enumerate() {
            let kf = k as f64;
            let (wx, wy, wz) = (rx + sx * kf, ry + sy * kf, rz + sz * kf);
            let t = (wx * dx + wy * dy + wz * dz).max(0.0).min(lmax);
            let (qx, qy, qz) = (wx - dx * t, wy - dy * t, wz - dz * t);
            *o = (qx * qx + qy * qy + qz * qz <= r2) as u8;
        }
    }
}

isa_variants!(fn bone_slice_for(chunk: &mut [u8], i: usize, r: usize, aff: &Affine, ray: &Ray) => bone_slice);

/// Volumes for `m` bones: `starts` and `directions` are `(m, 3)` row-major (directions need
/// not be unit length but must be non-zero). Result `(m, R, R, R)`.
pub fn bone_cylinders(
    starts: &[f64],
    directions: &[f64],
    grid: &Grid,
    radius: f64,
    max_length: Option<f64>,
) -> Result<Vec<u8>> {
    bone_cylinders_with(starts, directions, grid, radius, max_length, &Exec::from_env()?)
}

/// [`bone_cylinders`] with an explicit kernel variant and cancel flag.
pub fn bone_cylinders_with(
    starts: &[f64],
    directions: &[f64],
    grid: &Grid,
    radius: f64,
    max_length: Option<f64>,
    exec: &Exec,
) -> Result<Vec<u8>> {
    let m = crate::error::rows_of("starts", starts, 3)?;
    if directions.len() != starts.len() {
        return Err(Error::shape(
            "directions",
            format!("has {} values, starts has {}", directions.len(), starts.len()),
        ));
    }
    check_finite("starts", starts)?;
    check_finite("directions", directions)?;
    if !(radius.is_finite() && radius >= 0.0) {
        return Err(Error::value("radius", format!("must be finite and >= 0, got {radius}")));
    }
    if let Some(l) = max_length {
        if !(l.is_finite() && l >= 0.0) {
            return Err(Error::value("max_length", format!("must be finite and >= 0, got {l}")));
        }
    }
    let mut dirs = Vec::with_capacity(m);
    for b in 0..m {
        let d = Vector3::new(directions[3 * b], directions[3 * b + 1], directions[3 * b + 2]);
        // Scale by the largest component first so tiny (or huge) vectors normalise without
        // underflow (or overflow).
        let m = d.amax();
        if m == 0.0 {
            return Err(Error::value(
                format!("directions[{b}]"),
                "is a zero vector; a bone direction must be non-zero",
            ));
        }
        let d = d / m;
        dirs.push(d / d.norm());
    }
    let r = grid.resolution;
    let slice = r * r;
    let aff = grid.world_affine();
    let r2 = radius * radius;
    let what = format!("bone cylinders ({m} bones x {r}^3 voxels)");
    let mut out = try_zeroed(&what, m.saturating_mul(r).saturating_mul(slice))?;
    let lmax = max_length.unwrap_or(f64::INFINITY);
    let isa = exec.isa();
    out.par_chunks_mut(slice).enumerate().for_each(|(idx, chunk)| {
        if exec.cancel.is_cancelled() {
            return;
        }
        let (b, i) = (idx / r, idx % r);
        let ray = Ray {
            a: Vector3::new(starts[3 * b], starts[3 * b + 1], starts[3 * b + 2]),
            d: dirs[b],
            r2,
            lmax,
        };
        bone_slice_for(isa, chunk, i, r, &aff, &ray);
    });
    exec.cancel.check()?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ray_along_i_axis() {
        let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 1.0, 9.0]).unwrap();
        // start at the centre voxel (4,4,4), direction +x, radius 1.0
        let v = bone_cylinders(&[0.0, 0.0, 0.0], &[2.0, 0.0, 0.0], &g, 1.0, None).unwrap();
        let at = |i: usize, j: usize, k: usize| v[(i * 9 + j) * 9 + k];
        assert_eq!(at(8, 4, 4), 1);
        assert_eq!(at(8, 5, 4), 1); // distance 1 <= 1
        assert_eq!(at(8, 5, 5), 0); // distance sqrt 2
        assert_eq!(at(3, 4, 4), 1); // round cap: distance 1 behind the start
        assert_eq!(at(2, 4, 4), 0);
        let c = bone_cylinders(&[0.0, 0.0, 0.0], &[1.0, 0.0, 0.0], &g, 1.0, Some(2.0)).unwrap();
        assert_eq!(c[(7 * 9 + 4) * 9 + 4], 1); // t = 3 -> distance 1 from the end
        assert_eq!(c[(8 * 9 + 4) * 9 + 4], 0);
    }

    #[test]
    fn bad_inputs() {
        let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 1.0, 4.0]).unwrap();
        assert!(bone_cylinders(&[0.0; 3], &[0.0; 3], &g, 1.0, None).is_err());
        assert!(bone_cylinders(&[0.0; 3], &[1.0, 0.0, 0.0], &g, -1.0, None).is_err());
        assert!(bone_cylinders(&[0.0; 3], &[1.0, 0.0], &g, 1.0, None).is_err());
        assert!(bone_cylinders(&[f64::NAN, 0.0, 0.0], &[1.0, 0.0, 0.0], &g, 1.0, None).is_err());
        assert!(bone_cylinders(&[], &[], &g, 1.0, None).unwrap().is_empty());
    }
}
