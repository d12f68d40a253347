//! Voxel grids: voxel `(i, j, k)` has world centre
//! `center + Rz(yaw) ((i - (R-1)/2) s, (j - (R-1)/2) s, (k - (R-1)/2) s)`.

use nalgebra::{Matrix3, Vector3};

use crate::error::{check_finite, Error, Result};

/// Largest supported resolution (voxels along one axis).
pub const MAX_RESOLUTION: usize = 1024;

/// A cubic voxel grid. Build it with [`Grid::from_packed`], which validates it; the fields are
/// public, so a grid can also be written field by field, and every kernel taking a `Grid`
/// checks it first ([`Grid::check`]) and returns [`Error::Grid`] rather than panicking on, say,
/// a resolution of 0.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    /// World position of the grid's centre, in mm: the centre of voxel
    /// `((R-1)/2, (R-1)/2, (R-1)/2)` (a voxel centre for odd `R`, a shared corner for even).
    pub center: Vector3<f64>,
    /// Rotation of the grid axes about world +z, in radians: grid-to-world is `Rz(yaw)`
    /// ([`Grid::rotation`]). Used as given (the Python layer reduces it to `[-pi, pi]`).
    pub yaw: f64,
    /// Edge length `s` of one voxel, in mm; positive.
    pub voxel_size: f64,
    /// Voxels `R` along each axis, in `1..=`[`MAX_RESOLUTION`]. A volume over the grid is an
    /// `(R, R, R)` array indexed `[i, j, k]` (grid x, y, z), row-major: voxel `(i, j, k)` is
    /// element `(i * R + j) * R + k`.
    pub resolution: usize,
}

/// The affine map from voxel indices to a 3-vector: `origin + i*ex + j*ey + k*ez`, in mm, in
/// the frame of whichever map built it (world for [`Grid::world_affine`], camera for
/// [`Grid::camera_affine`]).
#[derive(Debug, Clone, Copy)]
pub struct Affine {
    /// The centre of voxel `(0, 0, 0)`, in mm.
    pub origin: Vector3<f64>,
    /// The step per unit of `i`, in mm: the grid's x axis times the voxel size.
    pub ex: Vector3<f64>,
    /// The step per unit of `j`, in mm: the grid's y axis times the voxel size.
    pub ey: Vector3<f64>,
    /// The step per unit of `k`, in mm: the grid's z axis (world +z) times the voxel size.
    pub ez: Vector3<f64>,
}

impl Affine {
    /// The point (mm) of the continuous voxel indices `(i, j, k)`: `origin + i ex + j ey + k ez`
    /// (integer indices give voxel centres).
    #[inline(always)]
    pub fn at(&self, i: f64, j: f64, k: f64) -> Vector3<f64> {
        self.origin + self.ex * i + self.ey * j + self.ez * k
    }
}

impl Grid {
    /// Build from `[cx, cy, cz, yaw, voxel_size, resolution]`.
    pub fn from_packed(arg: &str, p: &[f64]) -> Result<Self> {
        if p.len() != 6 {
            return Err(Error::shape(
                arg,
                format!("packed grid must have 6 values, got {}", p.len()),
            ));
        }
        check_finite(arg, p)?;
        let (s, r) = (p[4], p[5]);
        if s <= 0.0 {
            return Err(Error::grid(arg, format!("voxel_size must be positive, got {s}")));
        }
        if r < 1.0 || r.fract() != 0.0 || r > MAX_RESOLUTION as f64 {
            return Err(Error::grid(
                arg,
                format!("resolution must be an integer in 1..={MAX_RESOLUTION}, got {r}"),
            ));
        }
        // Every voxel centre lies within `side` of the centre on each axis (the yaw mixes x and
        // y, |cos| + |sin| <= sqrt 2 < 2, times half the side): where that overflows, the centres
        // would be infinite and every projection NaN.
        let side = s * r;
        if !side.is_finite() || p[..3].iter().any(|c| !(c.abs() + side).is_finite()) {
            return Err(Error::grid(
                arg,
                format!(
                    "voxel centres overflow float64: centre ({:?}, {:?}, {:?}) mm, side {r} x {s:?} mm",
                    p[0], p[1], p[2]
                ),
            ));
        }
        Ok(Grid {
            center: Vector3::new(p[0], p[1], p[2]),
            yaw: p[3],
            voxel_size: s,
            resolution: r as usize,
        })
    }

    /// Fail with the error [`Grid::from_packed`] would give for this grid's values (`arg` names
    /// it): a non-finite centre, yaw or voxel size, a voxel size that is not positive, or a
    /// resolution outside `1..=MAX_RESOLUTION`. Every grid `from_packed` returns passes.
    pub fn check(&self, arg: &str) -> Result<()> {
        let c = &self.center;
        // `resolution as f64` is exact up to 2^53 and rounds larger values, all of them out of
        // range either way.
        let packed = [c.x, c.y, c.z, self.yaw, self.voxel_size, self.resolution as f64];
        Grid::from_packed(arg, &packed).map(|_| ())
    }

    /// Grid-to-world rotation about +z.
    pub fn rotation(&self) -> Matrix3<f64> {
        let (s, c) = self.yaw.sin_cos();
        Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
    }

    /// Voxel indices -> world mm.
    pub fn world_affine(&self) -> Affine {
        let rot = self.rotation();
        let s = self.voxel_size;
        let half = (self.resolution as f64 - 1.0) / 2.0;
        let ex = rot.column(0) * s;
        let ey = rot.column(1) * s;
        let ez = rot.column(2) * s;
        Affine {
            origin: self.center - (ex + ey + ez) * half,
            ex,
            ey,
            ez,
        }
    }

    /// Voxel indices -> camera coordinates of `x_cam = r X + t`.
    pub fn camera_affine(&self, r: &Matrix3<f64>, t: &Vector3<f64>) -> Affine {
        let w = self.world_affine();
        Affine {
            origin: r * w.origin + t,
            ex: r * w.ex,
            ey: r * w.ey,
            ez: r * w.ez,
        }
    }

    /// Number of voxels, `resolution^3`; `usize::MAX` for a resolution whose cube does not fit
    /// (no grid that passes [`Grid::check`] has one: at most `MAX_RESOLUTION^3 = 2^30`).
    pub fn len(&self) -> usize {
        self.resolution.saturating_pow(3)
    }

    /// Whether the grid has no voxel: resolution 0, which only a grid written field by field
    /// can have ([`Grid::check`] refuses it).
    pub fn is_empty(&self) -> bool {
        self.resolution == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn centre_voxel_maps_to_centre_for_odd_resolution() {
        let g = Grid::from_packed("g", &[10.0, 20.0, 30.0, 0.7, 35.0, 5.0]).unwrap();
        let c = g.world_affine().at(2.0, 2.0, 2.0);
        assert!((c - g.center).norm() < 1e-12);
    }

    #[test]
    fn yaw_rotates_the_i_axis() {
        let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, std::f64::consts::FRAC_PI_2, 10.0, 2.0]).unwrap();
        let a = g.world_affine();
        // +i in grid axes is +y in the world for a yaw of pi/2
        let d = a.at(1.0, 0.0, 0.0) - a.at(0.0, 0.0, 0.0);
        assert!((d - Vector3::new(0.0, 10.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn a_grid_whose_voxel_centres_overflow_is_refused() {
        let err = |p: &[f64]| Grid::from_packed("grid", p).unwrap_err();
        let e = err(&[0.0, 0.0, 0.0, 0.0, 1e308, 32.0]);
        assert!(matches!(e, Error::Grid { .. }), "{e:?}");
        assert_eq!(
            e.detail(),
            "voxel centres overflow float64: centre (0.0, 0.0, 0.0) mm, side 32 x 1e308 mm"
        );
        let e = err(&[0.0, -1.7e308, 0.0, 0.0, 1e307, 2.0]);
        assert!(e.detail().starts_with("voxel centres overflow float64"), "{e:?}");
        // large but representable: accepted, and every voxel centre is finite
        let g = Grid::from_packed("grid", &[1e300, 0.0, -1e300, 0.3, 1e306, 64.0]).unwrap();
        let a = g.world_affine();
        for (i, j, k) in [(0.0, 0.0, 0.0), (63.0, 63.0, 63.0), (0.0, 63.0, 0.0), (63.0, 0.0, 63.0)] {
            assert!(a.at(i, j, k).iter().all(|v| v.is_finite()));
        }
        // field by field, the same check
        let mut h = g.clone();
        h.voxel_size = 1e308;
        assert!(h
            .check("grid")
            .unwrap_err()
            .detail()
            .starts_with("voxel centres overflow"));
    }

    #[test]
    fn grids_written_field_by_field_are_checked_like_packed_ones() {
        let good = Grid::from_packed("g", &[1.0, 2.0, 3.0, 0.5, 10.0, 8.0]).unwrap();
        assert_eq!(good.check("g"), Ok(()));
        assert_eq!(good.len(), 512);
        let with = |f: &dyn Fn(&mut Grid)| {
            let mut g = good.clone();
            f(&mut g);
            g
        };
        let expect = |g: &Grid, arg: &str, detail: &str| {
            let e = g.check(arg).unwrap_err();
            assert!(matches!(e, Error::Grid { .. } | Error::NonFinite { .. }), "{e:?}");
            assert_eq!(e.argument(), Some(arg));
            assert_eq!(e.detail(), detail);
        };
        let res = |r: &str| format!("resolution must be an integer in 1..=1024, got {r}");
        expect(&with(&|g| g.resolution = 0), "grids[3]", &res("0"));
        expect(&with(&|g| g.resolution = 1025), "grid", &res("1025"));
        // a resolution whose cube overflows: the check refuses it, `len` saturates
        let huge = with(&|g| g.resolution = usize::MAX);
        expect(&huge, "grid", &res(&(usize::MAX as f64).to_string()));
        assert_eq!(huge.len(), usize::MAX);
        // the largest cube that fits in 64 bits, and the next resolution's
        #[cfg(target_pointer_width = "64")]
        {
            assert_eq!(with(&|g| g.resolution = 2_642_245).len(), 18_446_724_184_312_856_125);
            assert_eq!(with(&|g| g.resolution = 2_642_246).len(), usize::MAX);
        }
        expect(
            &with(&|g| g.voxel_size = 0.0),
            "grid",
            "voxel_size must be positive, got 0",
        );
        expect(
            &with(&|g| g.voxel_size = -2.0),
            "grid",
            "voxel_size must be positive, got -2",
        );
        expect(
            &with(&|g| g.voxel_size = f64::NAN),
            "grid",
            "holds a non-finite value at flat index 4",
        );
        expect(
            &with(&|g| g.center.y = f64::INFINITY),
            "grid",
            "holds a non-finite value at flat index 1",
        );
        expect(
            &with(&|g| g.yaw = f64::NAN),
            "grid",
            "holds a non-finite value at flat index 3",
        );
    }

    /// Each axis of the centre is checked for overflow: with the centre at +-1.79e308 mm on one
    /// axis and 4 voxels of 1e307 mm, the outermost voxel centre on that axis would be
    /// 1.5e307 mm further out, beyond f64::MAX.
    #[test]
    fn a_grid_whose_voxel_centres_overflow_on_any_axis_is_refused() {
        for (axis, c) in [
            (0, [1.79e308, 0.0, 0.0]),
            (1, [0.0, -1.79e308, 0.0]),
            (2, [0.0, 0.0, 1.79e308]),
        ] {
            let e = Grid::from_packed("grid", &[c[0], c[1], c[2], 0.0, 1e307, 4.0]).unwrap_err();
            assert!(matches!(e, Error::Grid { .. }), "axis {axis}: {e:?}");
            assert!(
                e.detail().starts_with("voxel centres overflow float64: centre ("),
                "axis {axis}: {e}"
            );
        }
    }

    /// The resolution range is inclusive: 1 and MAX_RESOLUTION (1024, 2^30 voxels) are grids.
    #[test]
    fn the_largest_and_smallest_resolutions_are_accepted() {
        for (r, voxels) in [(1.0, 1), (1024.0, 1 << 30)] {
            let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 10.0, r]).unwrap();
            assert_eq!((g.resolution as f64, g.len()), (r, voxels));
            assert_eq!(g.check("g"), Ok(()));
        }
    }

    /// A packed grid is exactly 6 values: one more or one fewer is a shape error.
    #[test]
    fn packed_grids_have_six_values() {
        for n in [5, 7] {
            let e = Grid::from_packed("grids[2]", &vec![1.0; n]).unwrap_err();
            assert!(matches!(e, Error::Shape { .. }), "{e:?}");
            let text = format!("packed grid must have 6 values, got {n}");
            assert_eq!((e.argument(), e.detail()), (Some("grids[2]"), text));
        }
    }

    #[test]
    fn invalid_grids_are_rejected() {
        assert!(Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 0.0, 4.0]).is_err());
        assert!(Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 1.0, 2.5]).is_err());
        assert!(Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 1.0, 4096.0]).is_err());
        assert!(Grid::from_packed("g", &[f64::INFINITY, 0.0, 0.0, 0.0, 1.0, 4.0]).is_err());
    }
}
