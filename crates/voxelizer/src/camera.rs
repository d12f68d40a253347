//! Pinhole cameras with the distortion models of docs/conventions.md.
//!
//! `x_cam = R X + t`; `x = x_cam[0]/x_cam[2]`, `y = x_cam[1]/x_cam[2]`; distortion; then
//! `u = fx x' + skew y' + cx`, `v = fy y' + cy`. Pixel centres are at integer coordinates.

use nalgebra::{Matrix3, Vector3};

use crate::error::{check_finite, Error, Result};

/// Length of the packed camera record (see [`Camera::from_packed`]).
pub const PACKED_LEN: usize = 25;

/// Lens distortion applied to normalised image coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distortion {
    /// No distortion: `x' = x`, `y' = y`.
    None,
    /// OpenCV's model, coefficients `(k1, k2, p1, p2, k3)` (dimensionless, on the normalised
    /// coordinates): with `r^2 = x^2 + y^2` and `radial = 1 + k1 r^2 + k2 r^4 + k3 r^6`,
    /// `x' = x radial + 2 p1 x y + p2 (r^2 + 2 x^2)`,
    /// `y' = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y`.
    OpenCv {
        /// Radial coefficient of `r^2`.
        k1: f64,
        /// Radial coefficient of `r^4`.
        k2: f64,
        /// Tangential coefficient: `2 p1 x y` in `x'`, `p1 (r^2 + 2 y^2)` in `y'`.
        p1: f64,
        /// Tangential coefficient: `p2 (r^2 + 2 x^2)` in `x'`, `2 p2 x y` in `y'`.
        p2: f64,
        /// Radial coefficient of `r^6`.
        k3: f64,
    },
    /// Human3.6M's model, coefficients `(k1, k2, k3, p1, p2)` (its `k` then `p`; dimensionless):
    /// with `radial` as for [`Distortion::OpenCv`] and `tan = p1 y + p2 x`,
    /// `x' = x (radial + tan) + p2 r^2`, `y' = y (radial + tan) + p1 r^2`.
    H36m {
        /// Radial coefficient of `r^2`.
        k1: f64,
        /// Radial coefficient of `r^4`.
        k2: f64,
        /// Radial coefficient of `r^6`.
        k3: f64,
        /// Tangential coefficient: `p1 y` in `tan`, `p1 r^2` in `y'`.
        p1: f64,
        /// Tangential coefficient: `p2 x` in `tan`, `p2 r^2` in `x'`.
        p2: f64,
    },
}

/// Distortion coefficients in one layout for every model: `(k1, k2, k3, p1, p2)`.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Coeffs {
    /// Radial coefficient of `r^2`.
    pub k1: f64,
    /// Radial coefficient of `r^4`.
    pub k2: f64,
    /// Radial coefficient of `r^6`.
    pub k3: f64,
    /// First tangential coefficient, used as the model's formula uses it (see [`Distortion`]).
    pub p1: f64,
    /// Second tangential coefficient, used as the model's formula uses it (see [`Distortion`]).
    pub p2: f64,
}

/// Model code of [`distort`] for [`Distortion::None`]: `(x, y)` unchanged. The model codes are
/// compile-time constants, so a voxel loop has no branch on the model; a code other than the
/// four `MODEL_*` ones also leaves `(x, y)` unchanged.
pub const MODEL_NONE: u8 = 0;
/// Model code of [`distort`] for [`Distortion::OpenCv`].
pub const MODEL_OPENCV: u8 = 1;
/// Model code of [`distort`] for [`Distortion::H36m`].
pub const MODEL_H36M: u8 = 2;
/// Either model with zero tangential coefficients (TotalCapture's calibration has one radial
/// coefficient). With `p1 = p2 = 0` both general formulas reduce to `(x radial, y radial)` bit for
/// bit (the dropped terms are exact zeros), so this is a specialisation, not an approximation.
pub const MODEL_RADIAL: u8 = 3;

/// The distortion formulas, the only place they are written: distorted normalised coordinates
/// `(x', y')` of `(x, y)` under model `M` (a `MODEL_*` code) with coefficients `c`.
#[inline(always)]
pub fn distort<const M: u8>(x: f64, y: f64, c: &Coeffs) -> (f64, f64) {
    match M {
        MODEL_OPENCV => {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (c.k1 + r2 * (c.k2 + r2 * c.k3));
            (
                x * radial + 2.0 * c.p1 * x * y + c.p2 * (r2 + 2.0 * x * x),
                y * radial + c.p1 * (r2 + 2.0 * y * y) + 2.0 * c.p2 * x * y,
            )
        }
        MODEL_RADIAL => {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (c.k1 + r2 * (c.k2 + r2 * c.k3));
            (x * radial, y * radial)
        }
        MODEL_H36M => {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (c.k1 + r2 * (c.k2 + r2 * c.k3));
            let f = radial + (c.p1 * y + c.p2 * x);
            (x * f + c.p2 * r2, y * f + c.p1 * r2)
        }
        _ => (x, y),
    }
}

impl Distortion {
    /// The model code and coefficients of this distortion for [`distort`].
    pub fn coeffs(&self) -> (u8, Coeffs) {
        match *self {
            Distortion::None => (MODEL_NONE, Coeffs::default()),
            Distortion::OpenCv { k1, k2, p1, p2, k3 } => (MODEL_OPENCV, Coeffs { k1, k2, k3, p1, p2 }),
            Distortion::H36m { k1, k2, k3, p1, p2 } => (MODEL_H36M, Coeffs { k1, k2, k3, p1, p2 }),
        }
    }

    /// As [`Distortion::coeffs`], but with the cheapest model that gives identical results:
    /// [`MODEL_RADIAL`] without tangential terms, [`MODEL_NONE`] with all coefficients zero.
    pub fn specialised(&self) -> (u8, Coeffs) {
        let (m, c) = self.coeffs();
        if m != MODEL_NONE && c.p1 == 0.0 && c.p2 == 0.0 {
            if c.k1 == 0.0 && c.k2 == 0.0 && c.k3 == 0.0 {
                return (MODEL_NONE, c);
            }
            return (MODEL_RADIAL, c);
        }
        (m, c)
    }

    /// Distorted normalised coordinates `(x', y')` of `(x, y)`.
    #[inline(always)]
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let (m, c) = self.coeffs();
        match m {
            MODEL_OPENCV => distort::<MODEL_OPENCV>(x, y, &c),
            MODEL_H36M => distort::<MODEL_H36M>(x, y, &c),
            _ => distort::<MODEL_NONE>(x, y, &c),
        }
    }
}

/// Largest image width or height, in pixels, that a camera may have (`2^20`, the Python layer's
/// `deepfuse.geometry.MAX_IMAGE_SIDE`).
pub const MAX_IMAGE_SIDE: usize = 1 << 20;

/// How far from orthonormal a camera's rotation may be: `max |R R^T - I|` (element-wise), the
/// Python layer's tolerance too (docs/conventions.md).
pub const ROTATION_TOLERANCE: f64 = 1e-6;

/// Fail with [`Error::Camera`] for a zero focal length (finite values; see [`Camera::check`]).
fn check_intrinsics(arg: &str, fx: f64, fy: f64) -> Result<()> {
    if fx == 0.0 || fy == 0.0 {
        return Err(Error::camera(arg, format!("singular intrinsics (fx={fx}, fy={fy})")));
    }
    Ok(())
}

/// Fail with [`Error::Camera`] unless the finite `r` is a proper rotation to
/// [`ROTATION_TOLERANCE`].
fn check_rotation(arg: &str, r: &Matrix3<f64>) -> Result<()> {
    let ortho = (r * r.transpose() - Matrix3::identity()).abs().max();
    let det = r.determinant();
    // Both comparisons are false for a NaN (entries so large that `R R^T` overflows): refused.
    let rotation = ortho <= ROTATION_TOLERANCE && det > 0.0;
    if !rotation {
        return Err(Error::camera(
            arg,
            format!("R is not a rotation (|R R^T - I| = {ortho:.2e}, det = {det:.6})"),
        ));
    }
    Ok(())
}

/// A calibrated camera (world-to-camera rotation `r`, translation `t` in mm).
///
/// [`Camera::from_packed`] validates the values. The fields are public, so a camera can also be
/// written field by field; every kernel taking cameras checks each one first
/// ([`Camera::check`]) and returns its error rather than computing from, or panicking on, a
/// NaN, a zero focal length, an empty image or a matrix that is no rotation.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Focal length along `u`, in pixels (`K[0, 0]`); finite and non-zero. A negative value
    /// mirrors the `u` axis; it is accepted, as by the Python layer (docs/conventions.md only
    /// calls a zero focal length singular).
    pub fx: f64,
    /// Focal length along `v`, in pixels (`K[1, 1]`); finite and non-zero (negative accepted,
    /// as for [`Camera::fx`]).
    pub fy: f64,
    /// Principal point column `u`, in pixels (`K[0, 2]`; pixel centres at integer coordinates).
    pub cx: f64,
    /// Principal point row `v`, in pixels (`K[1, 2]`).
    pub cy: f64,
    /// Skew, in pixels (`K[0, 1]`): the coefficient of `y'` in `u`; usually 0.
    pub skew: f64,
    /// World-to-camera rotation `R` of `x_cam = R X + t`; a proper rotation: `max |R R^T - I|
    /// <=` [`ROTATION_TOLERANCE`] and `det R > 0`.
    pub r: Matrix3<f64>,
    /// Translation `t` of `x_cam = R X + t`, in mm: the world origin in camera coordinates.
    pub t: Vector3<f64>,
    /// Lens distortion, applied to the normalised coordinates `(x_cam[0], x_cam[1]) / x_cam[2]`.
    pub dist: Distortion,
    /// Image width `W` in pixels (columns), in `1..=`[`MAX_IMAGE_SIDE`]; a matte for this
    /// camera has `W` columns.
    pub width: usize,
    /// Image height `H` in pixels (rows), in `1..=`[`MAX_IMAGE_SIDE`]; a matte for this camera
    /// has `H` rows.
    pub height: usize,
}

/// The distortion of packed model `code` (0 none, 1 OpenCV, 2 Human3.6M) with the five packed
/// coefficients `d` in the record's order (OpenCV `k1 k2 p1 p2 k3`, Human3.6M `k1 k2 k3 p1 p2`);
/// None for another code.
fn distortion_of(code: i64, d: &[f64]) -> Option<Distortion> {
    Some(match code {
        0 => Distortion::None,
        1 => Distortion::OpenCv {
            k1: d[0],
            k2: d[1],
            p1: d[2],
            p2: d[3],
            k3: d[4],
        },
        2 => Distortion::H36m {
            k1: d[0],
            k2: d[1],
            k3: d[2],
            p1: d[3],
            p2: d[4],
        },
        _ => return None,
    })
}

impl Camera {
    /// Build from the packed record
    /// `[fx, fy, cx, cy, skew, R (9, row-major), t (3), model, d0..d4, width, height]`
    /// with `model` 0 = none, 1 = opencv `(k1,k2,p1,p2,k3)`, 2 = h36m `(k1,k2,k3,p1,p2)`.
    pub fn from_packed(arg: &str, p: &[f64]) -> Result<Self> {
        if p.len() != PACKED_LEN {
            return Err(Error::shape(
                arg,
                format!("packed camera must have {PACKED_LEN} values, got {}", p.len()),
            ));
        }
        check_finite(arg, p)?;
        let (fx, fy, cx, cy, skew) = (p[0], p[1], p[2], p[3], p[4]);
        check_intrinsics(arg, fx, fy)?;
        let r = Matrix3::new(p[5], p[6], p[7], p[8], p[9], p[10], p[11], p[12], p[13]);
        check_rotation(arg, &r)?;
        let t = Vector3::new(p[14], p[15], p[16]);
        let d = &p[18..23];
        let code = p[17];
        if code.fract() != 0.0 {
            return Err(Error::camera(arg, format!("unknown distortion model code {code}")));
        }
        if code == 0.0 && d.iter().any(|&c| c != 0.0) {
            // a calibration with distortion labelled "none" would project without it, silently
            return Err(Error::camera(
                arg,
                format!("distortion model code 0 (none) with non-zero coefficients {d:?}"),
            ));
        }
        let dist = distortion_of(code as i64, d)
            .ok_or_else(|| Error::camera(arg, format!("unknown distortion model code {}", code as i64)))?;
        let (w, h) = (p[23], p[24]);
        let valid = |v: f64| (1.0..=MAX_IMAGE_SIDE as f64).contains(&v) && v.fract() == 0.0;
        if !valid(w) || !valid(h) {
            return Err(Error::camera(
                arg,
                format!("image size must be positive integers, got {w} x {h}"),
            ));
        }
        Ok(Camera {
            fx,
            fy,
            cx,
            cy,
            skew,
            r,
            t,
            dist,
            width: w as usize,
            height: h as usize,
        })
    }

    /// Fail unless this camera is one [`Camera::from_packed`] could have built; `arg` names it
    /// (the kernels pass `"cameras[2]"`, or `"camera"`). Every camera `from_packed` returns
    /// passes. In the order checked:
    ///
    /// * a NaN or infinity: [`Error::NonFinite`] naming the field, `"{arg}.fx"`, `.fy`, `.cx`,
    ///   `.cy`, `.skew`, `.r` (flat index row-major: index 5 is `r[(1, 2)]`), `.t` or `.dist`
    ///   (the coefficients in the order of the [`Distortion`] variant's fields);
    /// * a zero `fx` or `fy`: [`Error::Camera`], "singular intrinsics (fx=.., fy=..)";
    /// * an `r` that is not a proper rotation (`max |R R^T - I| >` [`ROTATION_TOLERANCE`] or
    ///   `det R <= 0`): [`Error::Camera`], "R is not a rotation (...)";
    /// * a `width` or `height` outside `1..=`[`MAX_IMAGE_SIDE`]: [`Error::Camera`] naming both.
    ///
    /// An unknown distortion model cannot occur here ([`Distortion`] is a closed enum; the model
    /// code of a packed record is checked by `from_packed`).
    pub fn check(&self, arg: &str) -> Result<()> {
        // (the name is formatted only for an error: the kernels check every camera per call)
        let field = |name: &str, values: &[f64]| match values.iter().position(|v| !v.is_finite()) {
            Some(index) => Err(Error::NonFinite {
                arg: format!("{arg}.{name}"),
                index,
            }),
            None => Ok(()),
        };
        field("fx", &[self.fx])?;
        field("fy", &[self.fy])?;
        field("cx", &[self.cx])?;
        field("cy", &[self.cy])?;
        field("skew", &[self.skew])?;
        // nalgebra stores column-major: the transpose's storage is `r` row-major.
        field("r", self.r.transpose().as_slice())?;
        field("t", self.t.as_slice())?;
        let dist: &[f64] = match self.dist {
            Distortion::None => &[],
            Distortion::OpenCv { k1, k2, p1, p2, k3 } => &[k1, k2, p1, p2, k3],
            Distortion::H36m { k1, k2, k3, p1, p2 } => &[k1, k2, k3, p1, p2],
        };
        field("dist", dist)?;
        check_intrinsics(arg, self.fx, self.fy)?;
        check_rotation(arg, &self.r)?;
        let (w, h) = (self.width, self.height);
        if !(1..=MAX_IMAGE_SIDE).contains(&w) || !(1..=MAX_IMAGE_SIDE).contains(&h) {
            return Err(Error::camera(
                arg,
                format!("image size (width x height) must be 1..={MAX_IMAGE_SIDE} pixels a side, got {w} x {h}"),
            ));
        }
        Ok(())
    }

    /// Pixel coordinates `(u, v)` of a point already in camera coordinates, `None` if it is
    /// not in front of the camera (`z <= 0`).
    #[inline(always)]
    pub fn cam_to_pixel(&self, xc: f64, yc: f64, zc: f64) -> Option<(f64, f64)> {
        if zc <= 0.0 || zc.is_nan() {
            return None;
        }
        let inv = 1.0 / zc;
        let (xd, yd) = self.dist.apply(xc * inv, yc * inv);
        Some((self.fx * xd + self.skew * yd + self.cx, self.fy * yd + self.cy))
    }

    /// Pixel coordinates of a world point (mm).
    #[inline]
    pub fn project(&self, x: &Vector3<f64>) -> Option<(f64, f64)> {
        let c = self.r * x + self.t;
        self.cam_to_pixel(c.x, c.y, c.z)
    }

    /// Row-major flat index of the pixel `(floor(u + 0.5), floor(v + 0.5))`, if inside the image.
    #[inline(always)]
    pub fn pixel_index(&self, u: f64, v: f64) -> Option<usize> {
        let col = (u + 0.5).floor();
        let row = (v + 0.5).floor();
        // Comparisons on floats also reject NaN and huge values before the cast.
        if col >= 0.0 && row >= 0.0 && col < self.width as f64 && row < self.height as f64 {
            Some(row as usize * self.width + col as usize)
        } else {
            None
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn packed(model: f64, d: [f64; 5]) -> Vec<f64> {
        let mut p = vec![1000.0, 1010.0, 960.0, 540.0, 0.0];
        p.extend_from_slice(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        p.extend_from_slice(&[10.0, -20.0, 3000.0, model]);
        p.extend_from_slice(&d);
        p.extend_from_slice(&[1920.0, 1080.0]);
        p
    }

    #[test]
    fn pinhole_projection_by_hand() {
        let cam = Camera::from_packed("cam", &packed(0.0, [0.0; 5])).unwrap();
        // X = (290, 520, 0) -> x_cam = (300, 500, 3000) -> (0.1, 1/6)
        let (u, v) = cam.project(&Vector3::new(290.0, 520.0, 0.0)).unwrap();
        assert!((u - (1000.0 * 0.1 + 960.0)).abs() < 1e-9);
        assert!((v - (1010.0 / 6.0 + 540.0)).abs() < 1e-9);
        assert!(cam.project(&Vector3::new(0.0, 0.0, -3000.0)).is_none());
    }

    #[test]
    fn model_none_refuses_coefficients() {
        let e = Camera::from_packed("cameras[2]", &packed(0.0, [0.0, 0.0, 0.0, 0.0, 1e-9])).unwrap_err();
        assert!(matches!(e, Error::Camera { .. }), "{e:?}");
        assert_eq!(e.argument(), Some("cameras[2]"));
        assert!(
            e.to_string().contains("model code 0 (none) with non-zero coefficients"),
            "{e}"
        );
        // -0.0 is zero; with a model, the same coefficients are taken
        assert!(Camera::from_packed("c", &packed(0.0, [-0.0; 5])).is_ok());
        assert!(Camera::from_packed("c", &packed(1.0, [0.0, 0.0, 0.0, 0.0, 1e-9])).is_ok());
    }

    #[test]
    fn h36m_and_opencv_differ_as_documented() {
        let d = [0.1, 0.01, 0.001, 0.002, 0.003];
        let (x, y) = (0.2, -0.1);
        let r2: f64 = x * x + y * y;
        let radial = 1.0 + d[0] * r2 + d[1] * r2 * r2 + d[2] * r2 * r2 * r2;
        // h36m: k = (k1,k2,k3), p = (p1,p2) = (d[3], d[4])
        let h = Distortion::H36m {
            k1: d[0],
            k2: d[1],
            k3: d[2],
            p1: d[3],
            p2: d[4],
        }
        .apply(x, y);
        let tan = d[3] * y + d[4] * x;
        assert!((h.0 - (x * (radial + tan) + d[4] * r2)).abs() < 1e-15);
        assert!((h.1 - (y * (radial + tan) + d[3] * r2)).abs() < 1e-15);
        // opencv with the same physical coefficients reordered (k1,k2,p1,p2,k3)
        let o = Distortion::OpenCv {
            k1: d[0],
            k2: d[1],
            p1: d[3],
            p2: d[4],
            k3: d[2],
        }
        .apply(x, y);
        assert!((o.0 - (x * radial + 2.0 * d[3] * x * y + d[4] * (r2 + 2.0 * x * x))).abs() < 1e-15);
        assert!((o.1 - (y * radial + d[3] * (r2 + 2.0 * y * y) + 2.0 * d[4] * x * y)).abs() < 1e-15);
    }

    #[test]
    fn specialised_models_are_exact() {
        let cases = [
            Distortion::OpenCv {
                k1: -0.2,
                k2: 0.05,
                p1: 0.0,
                p2: 0.0,
                k3: 0.001,
            },
            Distortion::H36m {
                k1: -0.2,
                k2: 0.0,
                k3: 0.0,
                p1: 0.0,
                p2: 0.0,
            },
            Distortion::H36m {
                k1: 0.0,
                k2: 0.0,
                k3: 0.0,
                p1: 0.0,
                p2: 0.0,
            },
        ];
        for d in cases {
            let (m, c) = d.specialised();
            assert!(m == MODEL_RADIAL || m == MODEL_NONE);
            for (x, y) in [(0.3, -0.2), (-1.7, 0.9), (1e-8, 4.0)] {
                let fast = match m {
                    MODEL_RADIAL => distort::<MODEL_RADIAL>(x, y, &c),
                    _ => distort::<MODEL_NONE>(x, y, &c),
                };
                let general = d.apply(x, y);
                assert_eq!(fast.0.to_bits(), general.0.to_bits());
                assert_eq!(fast.1.to_bits(), general.1.to_bits());
            }
        }
    }

    #[test]
    fn bad_cameras_are_rejected() {
        let mut p = packed(0.0, [0.0; 5]);
        p[5] = 2.0;
        assert!(matches!(Camera::from_packed("c", &p), Err(Error::Camera { .. })));
        let mut p = packed(0.0, [0.0; 5]);
        p[0] = 0.0;
        assert!(matches!(Camera::from_packed("c", &p), Err(Error::Camera { .. })));
        let mut p = packed(0.0, [0.0; 5]);
        p[3] = f64::NAN;
        assert!(matches!(Camera::from_packed("c", &p), Err(Error::NonFinite { .. })));
        assert!(matches!(Camera::from_packed("c", &p[..10]), Err(Error::Shape { .. })));
        let mut p = packed(7.0, [0.0; 5]);
        assert!(Camera::from_packed("c", &p).is_err());
        p[17] = 0.0;
        p[23] = 0.5;
        assert!(Camera::from_packed("c", &p).is_err());
        // a fractional model code is no model (it used to be truncated: 1.5 read as OpenCV)
        for code in [1.5, 2.9, -0.5] {
            let p = packed(code, [0.0; 5]);
            assert!(
                matches!(Camera::from_packed("c", &p), Err(Error::Camera { .. })),
                "{code}"
            );
        }
    }

    /// A packed camera is exactly 25 values: a record with one extra value is refused too.
    #[test]
    fn packed_cameras_have_25_values() {
        let mut long = packed(0.0, [0.0; 5]);
        long.push(0.0);
        for p in [&long[..], &long[..24]] {
            let e = Camera::from_packed("cameras[1]", p).unwrap_err();
            assert!(matches!(e, Error::Shape { .. }), "{e:?}");
            let text = format!("packed camera must have 25 values, got {}", p.len());
            assert_eq!(parts(e), ("cameras[1]".to_string(), text));
        }
    }

    #[test]
    fn pixel_rounding_convention() {
        let cam = Camera::from_packed("cam", &packed(0.0, [0.0; 5])).unwrap();
        assert_eq!(cam.pixel_index(-0.49, 0.0), Some(0));
        assert_eq!(cam.pixel_index(-0.5, 0.0), Some(0));
        assert_eq!(cam.pixel_index(-0.51, 0.0), None);
        assert_eq!(cam.pixel_index(1919.49, 1079.49), Some(1080 * 1920 - 1));
        assert_eq!(cam.pixel_index(1919.5, 0.0), None);
        assert_eq!(cam.pixel_index(f64::NAN, 0.0), None);
        assert_eq!(cam.pixel_index(1e300, 0.0), None);
    }

    /// The camera of the packed record `p` as a Rust user writes it, field by field, without
    /// any check (the model code and image size must be integers, the coefficients of model 0
    /// zero: other records have no field-by-field form).
    fn unchecked(p: &[f64]) -> Camera {
        let dist = distortion_of(p[17] as i64, &p[18..23]).expect("a model code of 0, 1 or 2");
        Camera {
            fx: p[0],
            fy: p[1],
            cx: p[2],
            cy: p[3],
            skew: p[4],
            r: Matrix3::new(p[5], p[6], p[7], p[8], p[9], p[10], p[11], p[12], p[13]),
            t: Vector3::new(p[14], p[15], p[16]),
            dist,
            width: p[23] as usize,
            height: p[24] as usize,
        }
    }

    /// `(argument, detail)` of an error, for comparing with a hand-written expectation.
    fn parts(e: Error) -> (String, String) {
        (e.argument().unwrap_or("").to_string(), e.detail())
    }

    #[test]
    fn check_names_the_non_finite_field() {
        let good = Camera::from_packed("c", &packed(1.0, [0.1, 0.01, 0.001, 0.002, 0.003])).unwrap();
        assert_eq!(good.check("c"), Ok(()));
        type Edit = fn(&mut Camera, f64);
        // (field, flat index in that field, how to put the value there)
        let cases: [(&str, usize, Edit); 11] = [
            ("fx", 0, |c, v| c.fx = v),
            ("fy", 0, |c, v| c.fy = v),
            ("cx", 0, |c, v| c.cx = v),
            ("cy", 0, |c, v| c.cy = v),
            ("skew", 0, |c, v| c.skew = v),
            ("r", 0, |c, v| c.r[(0, 0)] = v),
            // row-major: r[(1, 2)] is flat index 1 * 3 + 2
            ("r", 5, |c, v| c.r[(1, 2)] = v),
            ("r", 6, |c, v| c.r[(2, 0)] = v),
            ("t", 2, |c, v| c.t.z = v),
            ("dist", 4, |c, v| {
                if let Distortion::OpenCv { k3, .. } = &mut c.dist {
                    *k3 = v
                }
            }),
            ("dist", 3, |c, v| {
                c.dist = Distortion::H36m {
                    k1: 0.1,
                    k2: 0.0,
                    k3: 0.0,
                    p1: v,
                    p2: 0.0,
                }
            }),
        ];
        for (field, index, edit) in cases {
            for v in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
                let mut c = good.clone();
                edit(&mut c, v);
                let e = c.check("cameras[3]").unwrap_err();
                assert!(matches!(e, Error::NonFinite { .. }), "{field} = {v}: {e:?}");
                assert_eq!(e.argument(), Some(format!("cameras[3].{field}").as_str()));
                assert_eq!(e.flat_index(), Some(index), "{field} = {v}");
                assert_eq!(
                    e.to_string(),
                    format!("cameras[3].{field}: holds a non-finite value at flat index {index}")
                );
            }
        }
    }

    #[test]
    fn check_refuses_singular_intrinsics_but_not_negative_focal_lengths() {
        let good = Camera::from_packed("c", &packed(0.0, [0.0; 5])).unwrap();
        for (fx, fy, text) in [
            (0.0, 1010.0, "singular intrinsics (fx=0, fy=1010)"),
            (1000.0, -0.0, "singular intrinsics (fx=1000, fy=-0)"),
            (0.0, 0.0, "singular intrinsics (fx=0, fy=0)"),
        ] {
            let c = Camera { fx, fy, ..good.clone() };
            let e = c.check("cameras[1]").unwrap_err();
            assert!(matches!(e, Error::Camera { .. }), "{e:?}");
            assert_eq!(parts(e), ("cameras[1]".to_string(), text.to_string()));
            // the packed record of the same values gives the same error
            let mut p = packed(0.0, [0.0; 5]);
            (p[0], p[1]) = (fx, fy);
            assert_eq!(
                parts(Camera::from_packed("cameras[1]", &p).unwrap_err()),
                ("cameras[1]".to_string(), text.to_string())
            );
        }
        // a mirrored axis is a valid camera here as in the Python layer (docs/conventions.md)
        let mirrored = Camera {
            fx: -1000.0,
            fy: -1e-3,
            ..good
        };
        assert_eq!(mirrored.check("c"), Ok(()));
    }

    #[test]
    fn check_refuses_what_is_not_a_rotation() {
        let good = Camera::from_packed("c", &packed(0.0, [0.0; 5])).unwrap();
        let rot = |a: f64| Matrix3::new(a.cos(), -a.sin(), 0.0, a.sin(), a.cos(), 0.0, 0.0, 0.0, 1.0);
        // |R R^T - I| of (1 + e) R is 2e + e^2: in tolerance for e = 4e-7, out of it for 6e-7
        let within = Camera {
            r: rot(0.3) * (1.0 + 4e-7),
            ..good.clone()
        };
        assert_eq!(within.check("c"), Ok(()));
        let reflection = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let huge = Matrix3::new(1e200, 1e200, 0.0, 1e200, -1e200, 0.0, 0.0, 0.0, 1.0);
        for (r, what) in [
            (rot(0.3) * (1.0 + 6e-7), "scaled by 1 + 6e-7"),
            (rot(0.3) * 2.0, "scaled by 2"),
            (reflection, "a reflection (orthonormal, det -1)"),
            (Matrix3::zeros(), "zero"),
            (huge, "entries whose products overflow"),
        ] {
            let c = Camera { r, ..good.clone() };
            let e = c.check("cameras[0]").unwrap_err();
            assert!(matches!(e, Error::Camera { .. }), "{what}: {e:?}");
            assert_eq!(e.argument(), Some("cameras[0]"), "{what}");
            assert!(
                e.detail().starts_with("R is not a rotation (|R R^T - I| = "),
                "{what}: {e}"
            );
        }
        let e = Camera { r: reflection, ..good }.check("c").unwrap_err();
        assert_eq!(
            e.detail(),
            "R is not a rotation (|R R^T - I| = 0.00e0, det = -1.000000)"
        );
    }

    /// The tolerance bounds the size of `R R^T - I`'s entries, whatever their sign: a rotation
    /// shrunk by 1 - 6e-7 (diagonal `(1 - 6e-7)^2 - 1 = -1.2e-6`) is refused, checked as a
    /// field or packed; shrunk by 1 - 4e-7 (-8e-7) it is accepted.
    #[test]
    fn check_refuses_a_rotation_shrunk_past_the_tolerance() {
        let good = Camera::from_packed("c", &packed(0.0, [0.0; 5])).unwrap();
        let shrunk = |e: f64| Camera {
            r: Matrix3::identity() * (1.0 - e),
            ..good.clone()
        };
        assert_eq!(shrunk(4e-7).check("c"), Ok(()));
        let e = shrunk(6e-7).check("cameras[1]").unwrap_err();
        assert!(matches!(e, Error::Camera { .. }), "{e:?}");
        let text = "R is not a rotation (|R R^T - I| = 1.20e-6, det = 0.999998)";
        assert_eq!(parts(e), ("cameras[1]".to_string(), text.to_string()));
        let mut p = packed(0.0, [0.0; 5]);
        for d in [5, 9, 13] {
            p[d] = 1.0 - 6e-7;
        }
        let e = Camera::from_packed("cameras[1]", &p).unwrap_err();
        assert_eq!(parts(e), ("cameras[1]".to_string(), text.to_string()));
    }

    #[test]
    fn check_refuses_empty_and_oversized_images() {
        let good = Camera::from_packed("c", &packed(0.0, [0.0; 5])).unwrap();
        for (w, h) in [(0, 1080), (1920, 0), (0, 0), (MAX_IMAGE_SIDE + 1, 1), (1, usize::MAX)] {
            let c = Camera {
                width: w,
                height: h,
                ..good.clone()
            };
            let e = c.check("camera").unwrap_err();
            assert!(matches!(e, Error::Camera { .. }), "{w} x {h}: {e:?}");
            assert_eq!(
                parts(e),
                (
                    "camera".to_string(),
                    format!("image size (width x height) must be 1..=1048576 pixels a side, got {w} x {h}")
                )
            );
        }
        for (w, h) in [(1, 1), (MAX_IMAGE_SIDE, MAX_IMAGE_SIDE)] {
            let c = Camera {
                width: w,
                height: h,
                ..good.clone()
            };
            assert_eq!(c.check("camera"), Ok(()), "{w} x {h}");
        }
    }

    /// Property: for records with a field-by-field form, a camera written field by field passes
    /// [`Camera::check`] exactly when [`Camera::from_packed`] accepts its record, and both refuse
    /// it for the same kind of reason (a non-finite value, or an unusable camera).
    #[test]
    fn check_agrees_with_from_packed() {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let (mut accepted, mut refused) = (0, 0);
        for case in 0..4000 {
            let model = (case % 3) as f64;
            let d: [f64; 5] = std::array::from_fn(|_| if model == 0.0 { 0.0 } else { next() - 0.5 });
            let mut p = packed(model, d);
            // a random proper rotation: about z, then about x
            let (a, b) = (next() * 6.3, next() * 6.3);
            let rz = Matrix3::new(a.cos(), -a.sin(), 0.0, a.sin(), a.cos(), 0.0, 0.0, 0.0, 1.0);
            let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, b.cos(), -b.sin(), 0.0, b.sin(), b.cos());
            let r = rx * rz;
            for row in 0..3 {
                for col in 0..3 {
                    p[5 + 3 * row + col] = r[(row, col)];
                }
            }
            // corrupt one entry (model code and coefficients of model 0 excepted) in one of a
            // few ways, or none
            let at = [0, 1, 2, 3, 4, 5, 9, 13, 7, 14, 16, 18, 22, 23, 24][(next() * 15.0) as usize];
            let at = if model == 0.0 && (18..23).contains(&at) { 0 } else { at };
            let how = (next() * 7.0) as usize;
            if at >= 23 {
                p[at] = [0.0, 1.0, 2.0, 1_048_576.0, 1_048_577.0, 5e6, 640.0][how];
            } else {
                p[at] = match how {
                    0 => f64::NAN,
                    1 => f64::INFINITY,
                    2 => 0.0,
                    3 => p[at] * (1.0 + 1e-6 * next()),
                    4 => p[at] + 1e-3 * (next() - 0.5),
                    5 => -p[at],
                    _ => p[at],
                };
            }
            let cam = unchecked(&p);
            match (Camera::from_packed("c", &p), cam.check("c")) {
                (Ok(built), Ok(())) => {
                    assert_eq!(built, cam, "{p:?}");
                    accepted += 1;
                }
                (Err(a), Err(b)) => {
                    assert_eq!(
                        matches!(a, Error::NonFinite { .. }),
                        matches!(b, Error::NonFinite { .. }),
                        "{p:?}: {a:?} vs {b:?}"
                    );
                    assert!(matches!(b, Error::NonFinite { .. } | Error::Camera { .. }), "{b:?}");
                    refused += 1;
                }
                (a, b) => panic!("{p:?}: from_packed {a:?}, check {b:?}"),
            }
        }
        // both outcomes are exercised, often
        assert!(
            accepted > 1000 && refused > 1000,
            "{accepted} accepted, {refused} refused"
        );
    }

    #[test]
    fn one_tangential_coefficient_keeps_the_general_model() {
        for (p1, p2) in [(0.0, 0.01), (0.01, 0.0)] {
            for d in [
                Distortion::OpenCv {
                    k1: 0.1,
                    k2: 0.0,
                    p1,
                    p2,
                    k3: 0.0,
                },
                Distortion::H36m {
                    k1: 0.1,
                    k2: 0.0,
                    k3: 0.0,
                    p1,
                    p2,
                },
            ] {
                assert_eq!(d.specialised(), d.coeffs(), "{d:?}");
            }
        }
        // k3 alone is still a radial model
        let d = Distortion::OpenCv {
            k1: 0.0,
            k2: 0.0,
            p1: 0.0,
            p2: 0.0,
            k3: 0.01,
        };
        assert_eq!(d.specialised().0, MODEL_RADIAL);
        // the packed h36m record is (k1, k2, k3, p1, p2)
        assert_eq!(
            distortion_of(2, &[1.0, 2.0, 3.0, 4.0, 5.0]),
            Some(Distortion::H36m {
                k1: 1.0,
                k2: 2.0,
                k3: 3.0,
                p1: 4.0,
                p2: 5.0
            })
        );
        assert_eq!(
            distortion_of(1, &[1.0, 2.0, 3.0, 4.0, 5.0]),
            Some(Distortion::OpenCv {
                k1: 1.0,
                k2: 2.0,
                p1: 3.0,
                p2: 4.0,
                k3: 5.0
            })
        );
    }
}
