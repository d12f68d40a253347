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

/// A calibrated camera (world-to-camera rotation `r`, translation `t` in mm).
///
/// [`Camera::from_packed`] validates the values; the fields are public, and a camera written
/// field by field is used as it is (the kernels check its image size against their mattes').
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    /// Focal length along `u`, in pixels (`K[0, 0]`); non-zero.
    pub fx: f64,
    /// Focal length along `v`, in pixels (`K[1, 1]`); non-zero.
    pub fy: f64,
    /// Principal point column `u`, in pixels (`K[0, 2]`; pixel centres at integer coordinates).
    pub cx: f64,
    /// Principal point row `v`, in pixels (`K[1, 2]`).
    pub cy: f64,
    /// Skew, in pixels (`K[0, 1]`): the coefficient of `y'` in `u`; usually 0.
    pub skew: f64,
    /// World-to-camera rotation `R` of `x_cam = R X + t`; a proper rotation (to 1e-6, checked by
    /// [`Camera::from_packed`]).
    pub r: Matrix3<f64>,
    /// Translation `t` of `x_cam = R X + t`, in mm: the world origin in camera coordinates.
    pub t: Vector3<f64>,
    /// Lens distortion, applied to the normalised coordinates `(x_cam[0], x_cam[1]) / x_cam[2]`.
    pub dist: Distortion,
    /// Image width `W` in pixels (columns); a matte for this camera has `W` columns.
    pub width: usize,
    /// Image height `H` in pixels (rows); a matte for this camera has `H` rows.
    pub height: usize,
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
        if fx == 0.0 || fy == 0.0 {
            return Err(Error::camera(arg, format!("singular intrinsics (fx={fx}, fy={fy})")));
        }
        let r = Matrix3::new(p[5], p[6], p[7], p[8], p[9], p[10], p[11], p[12], p[13]);
        let ortho = (r * r.transpose() - Matrix3::identity()).abs().max();
        if ortho > 1e-6 || r.determinant() <= 0.0 {
            return Err(Error::camera(
                arg,
                format!(
                    "R is not a rotation (|R R^T - I| = {ortho:.2e}, det = {:.6})",
                    r.determinant()
                ),
            ));
        }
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
        let dist = match code as i64 {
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
            m => return Err(Error::camera(arg, format!("unknown distortion model code {m}"))),
        };
        let (w, h) = (p[23], p[24]);
        let valid = |v: f64| (1.0..=1_048_576.0).contains(&v) && v.fract() == 0.0;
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
}
