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

/// Inputs larger than this (mm) are scaled down to it first: 2^480, so that coordinates of up to
/// 1024 voxels from the centre and their squared distances stay finite.
const SCALE_ABOVE: f64 = 3.1217485503159922e144; // 2^480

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
/// not be unit length but must be non-zero). Result `(m, R, R, R)`. Parallel on the current
/// rayon pool: rayon's global one unless called inside [`crate::pool::install`] (see
/// [the crate documentation](crate#threads-and-fork) on `fork()`).
pub fn bone_cylinders(
    starts: &[f64],
    directions: &[f64],
    grid: &Grid,
    radius: f64,
    max_length: Option<f64>,
) -> Result<Vec<u8>> {
    bone_cylinders_with(starts, directions, grid, radius, max_length, &Exec::from_env()?)
}

/// [`bone_cylinders`] with an explicit kernel variant and cancel flag (the same thread pool).
pub fn bone_cylinders_with(
    starts: &[f64],
    directions: &[f64],
    grid: &Grid,
    radius: f64,
    max_length: Option<f64>,
    exec: &Exec,
) -> Result<Vec<u8>> {
    grid.check("grid")?;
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
            return Err(Error::value_at(
                "directions",
                b,
                "is a zero vector; a bone direction must be non-zero",
            ));
        }
        let d = d / m;
        dirs.push(d / d.norm());
    }
    // Squared distances of coordinates beyond ~1e154 mm overflow to infinity (and `inf <= inf`
    // would put a far voxel inside a huge radius). Such inputs are scaled by a power of two,
    // which is exact: every smaller input keeps its arithmetic bit for bit.
    let lmax = max_length.unwrap_or(f64::INFINITY);
    let big = starts
        .iter()
        .chain(grid.center.iter())
        .map(|v| v.abs())
        .chain([grid.voxel_size, radius, if lmax.is_finite() { lmax } else { 0.0 }])
        .fold(0.0_f64, f64::max);
    let scale = if big > SCALE_ABOVE {
        2f64.powi(SCALE_ABOVE.log2() as i32 - big.log2().ceil() as i32)
    } else {
        1.0
    };
    let grid = Grid {
        center: grid.center * scale,
        voxel_size: grid.voxel_size * scale,
        ..grid.clone()
    };
    let (radius, lmax) = (radius * scale, lmax * scale);
    let r = grid.resolution;
    let slice = r * r;
    let aff = grid.world_affine();
    let r2 = radius * radius;
    let what = format!("bone cylinders ({m} bones x {r}^3 voxels)");
    let mut out = try_zeroed(&what, m.saturating_mul(r).saturating_mul(slice))?;
    let isa = exec.isa();
    out.par_chunks_mut(slice).enumerate().for_each(|(idx, chunk)| {
        if exec.cancel.is_cancelled() {
            return;
        }
        let (b, i) = (idx / r, idx % r);
        let ray = Ray {
            a: Vector3::new(starts[3 * b], starts[3 * b + 1], starts[3 * b + 2]) * scale,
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
    fn huge_coordinates_do_not_overflow_into_the_cylinder() {
        // distance ~1e160 (and ~1e300) from the axis, twice the radius: outside; squared, the
        // distances and radii overflow to infinity without the scaling.
        let g = Grid::from_packed("g", &[1e15, -1e15, 0.0, 0.0, 1e10, 2.0]).unwrap();
        for (start, radius) in [(1e160, 5e159), (1e300, 5e299)] {
            let v = bone_cylinders(&[start, 0.0, 0.0], &[1.0, 0.0, 0.0], &g, radius, None).unwrap();
            assert!(v.iter().all(|&x| x == 0), "{start} {radius}");
            let v = bone_cylinders(&[start, 0.0, 0.0], &[1.0, 0.0, 0.0], &g, 4.0 * radius, None).unwrap();
            assert!(v.iter().all(|&x| x == 1), "{start} {radius}");
        }
        // a scaled call equals the plain arithmetic where both are finite: the scale is exact
        let small = Grid::from_packed("g", &[3.0, -2.0, 1.0, 0.3, 0.7, 6.0]).unwrap();
        let k = 2f64.powi(600);
        let huge = Grid::from_packed("g", &[3.0 * k, -2.0 * k, k, 0.3, 0.7 * k, 6.0]).unwrap();
        let (s, d) = ([0.5, 0.25, -1.0, 1.0, 1.0, 0.0], [1.0, 0.2, 0.1, -0.3, 1.0, 0.5]);
        let a = bone_cylinders(&s, &d, &small, 1.3, Some(2.0)).unwrap();
        let sk: Vec<f64> = s.iter().map(|v| v * k).collect();
        let b = bone_cylinders(&sk, &d, &huge, 1.3 * k, Some(2.0 * k)).unwrap();
        assert_eq!(a, b);
        assert!(a.contains(&1) && a.contains(&0));
    }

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

    /// A radius of 0 is valid (the voxels whose centres lie on the half-line), and a direction
    /// with no positive component points where it says: `(-3, 0, 0)` from the centre voxel
    /// `(4, 4, 4)` of a 9^3 grid of 1 mm voxels covers `(0..=4, 4, 4)`, `(-1, -1, -1)` the
    /// diagonal `(i, i, i)` for `i <= 4`.
    #[test]
    fn zero_radius_and_negative_directions() {
        let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 1.0, 9.0]).unwrap();
        let on = |v: &[u8]| -> Vec<(usize, usize, usize)> {
            (0..729)
                .filter(|&n| v[n] == 1)
                .map(|n| (n / 81, n / 9 % 9, n % 9))
                .collect()
        };
        let v = bone_cylinders(&[0.0; 3], &[-3.0, 0.0, 0.0], &g, 0.0, None).unwrap();
        assert_eq!(on(&v), (0..=4).map(|i| (i, 4, 4)).collect::<Vec<_>>());
        let v = bone_cylinders(&[0.0; 3], &[-1.0, -1.0, -1.0], &g, 0.1, None).unwrap();
        assert_eq!(on(&v), (0..=4).map(|i| (i, i, i)).collect::<Vec<_>>());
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

    #[test]
    fn max_length_must_be_finite_and_not_negative() {
        let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 1.0, 4.0]).unwrap();
        let (s, d) = ([0.0; 3], [1.0, 0.0, 0.0]);
        for (l, shown) in [
            (-1.0, "-1"),
            (-1e-300, "-0.000"),
            (f64::NAN, "NaN"),
            (f64::INFINITY, "inf"),
        ] {
            let e = bone_cylinders(&s, &d, &g, 1.0, Some(l)).unwrap_err();
            assert!(matches!(e, Error::Value { .. }), "{e:?}");
            assert_eq!(e.argument(), Some("max_length"));
            assert!(
                e.detail().starts_with(&format!("must be finite and >= 0, got {shown}")),
                "{e}"
            );
        }
        // 0 is a valid length: a sphere of the radius around the start
        let v = bone_cylinders(&s, &d, &g, 0.9, Some(0.0)).unwrap();
        assert_eq!(v, bone_cylinders(&s, &[0.0, 1.0, 0.0], &g, 0.9, Some(0.0)).unwrap());
        assert_eq!(
            v.iter().filter(|&&x| x == 1).count(),
            8,
            "the 8 voxels 0.5 * sqrt(3) mm from the start"
        );
    }
}
