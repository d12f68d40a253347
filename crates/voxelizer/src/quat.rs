//! Batched quaternion algebra: `(w, x, y, z)` order, Hamilton product, rotating column vectors
//! (`v' = q v q*`).
//!
//! Zero-norm and non-finite quaternions are errors everywhere. Operations that interpret a
//! quaternion as a rotation (`rotate`, `to_matrix`) also require unit norm within
//! [`UNIT_TOLERANCE`] and use the normalised value.

use rayon::prelude::*;

use crate::alloc::try_zeroed;
use crate::error::{check_finite, rows_of, Error, Result};

/// Largest accepted `| |q| - 1 |` for a quaternion used as a rotation.
pub const UNIT_TOLERANCE: f64 = 1e-3;

type Q = [f64; 4];

/// `n` rows of `width` values, each `f` of its row of `input` (`n` rows of `in_width`), in a
/// buffer allocated fallibly ([`try_zeroed`]): an output the allocator refuses is an
/// [`Error::Alloc`] naming `what`, not an abort.
fn map_rows<const O: usize>(
    what: &str,
    input: &[f64],
    in_width: usize,
    f: impl Fn(&[f64]) -> [f64; O],
) -> Result<Vec<f64>> {
    let n = input.len() / in_width;
    let mut out = try_zeroed::<f64>(&format!("{what} ({n} rows)"), n.saturating_mul(O))?;
    for (o, row) in out.chunks_exact_mut(O).zip(input.chunks_exact(in_width)) {
        o.copy_from_slice(&f(row));
    }
    Ok(out)
}

#[inline(always)]
fn q_at(d: &[f64], i: usize) -> Q {
    [d[4 * i], d[4 * i + 1], d[4 * i + 2], d[4 * i + 3]]
}

/// Hamilton product `a b` of two `(w, x, y, z)` quaternions (rotate by `b`, then by `a`), as
/// they are: no check or normalisation.
#[inline(always)]
pub fn mul(a: Q, b: Q) -> Q {
    let [aw, ax, ay, az] = a;
    let [bw, bx, by, bz] = b;
    [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]
}

#[inline(always)]
fn norm(q: Q) -> f64 {
    (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt()
}

fn validate(arg: &str, d: &[f64], unit: bool) -> Result<usize> {
    let n = rows_of(arg, d, 4)?;
    check_finite(arg, d)?;
    for i in 0..n {
        let nq = norm(q_at(d, i));
        if nq == 0.0 {
            return Err(Error::quaternion_at(arg, i, "is a zero quaternion"));
        }
        if unit && (nq - 1.0).abs() > UNIT_TOLERANCE {
            return Err(Error::quaternion_at(
                arg,
                i,
                format!("has norm {nq:.6}, expected a unit quaternion (normalize it first)"),
            ));
        }
    }
    Ok(n)
}

/// Rotation matrix (row-major) of a unit quaternion.
#[inline(always)]
pub fn matrix(q: Q) -> [f64; 9] {
    let n = norm(q);
    let [w, x, y, z] = [q[0] / n, q[1] / n, q[2] / n, q[3] / n];
    [
        1.0 - 2.0 * (y * y + z * z),
        2.0 * (x * y - w * z),
        2.0 * (x * z + w * y),
        2.0 * (x * y + w * z),
        1.0 - 2.0 * (x * x + z * z),
        2.0 * (y * z - w * x),
        2.0 * (x * z - w * y),
        2.0 * (y * z + w * x),
        1.0 - 2.0 * (x * x + y * y),
    ]
}

/// Element-wise Hamilton product of two `(n, 4)` arrays. Parallel on the current rayon pool:
/// rayon's global one unless called inside [`crate::pool::install`] (see
/// [the crate documentation](crate#threads-and-fork) on `fork()`).
pub fn multiply(a: &[f64], b: &[f64]) -> Result<Vec<f64>> {
    let n = validate("a", a, false)?;
    let m = validate("b", b, false)?;
    if n != m {
        return Err(Error::shape("b", format!("has {m} quaternions, a has {n}")));
    }
    let mut out = try_zeroed::<f64>(&format!("quaternion products ({n} rows)"), 4 * n)?;
    out.par_chunks_mut(4)
        .enumerate()
        .for_each(|(i, o)| o.copy_from_slice(&mul(q_at(a, i), q_at(b, i))));
    Ok(out)
}

/// Conjugates `(w, -x, -y, -z)`.
pub fn conjugate(q: &[f64]) -> Result<Vec<f64>> {
    validate("q", q, false)?;
    map_rows("conjugates", q, 4, |c| [c[0], -c[1], -c[2], -c[3]])
}

/// Unit-norm copies.
pub fn normalize(q: &[f64]) -> Result<Vec<f64>> {
    validate("q", q, false)?;
    map_rows("unit quaternions", q, 4, |c| unit([c[0], c[1], c[2], c[3]]))
}

/// `q / |q|` for a finite, non-zero `q`. Where the sum of squares overflows (`|q|` infinite,
/// components above ~1e154) or loses precision to subnormals, `q` is first divided by its
/// largest component; otherwise the result is exactly `q / norm(q)`.
fn unit(q: Q) -> [f64; 4] {
    let n = norm(q);
    if (1e-150..=1e150).contains(&n) {
        return q.map(|c| c / n);
    }
    let m = q.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    let s = q.map(|c| c / m);
    let n = norm(s);
    s.map(|c| c / n)
}

/// Rotate `(n, 3)` vectors by `(n, 4)` unit quaternions. Parallel on the current rayon pool,
/// as [`multiply`].
pub fn rotate(q: &[f64], v: &[f64]) -> Result<Vec<f64>> {
    let n = validate("q", q, true)?;
    let m = rows_of("v", v, 3)?;
    check_finite("v", v)?;
    if n != m {
        return Err(Error::shape("v", format!("has {m} vectors, q has {n} quaternions")));
    }
    let mut out = try_zeroed::<f64>(&format!("rotated vectors ({n} rows)"), 3 * n)?;
    out.par_chunks_mut(3).enumerate().for_each(|(i, o)| {
        let r = matrix(q_at(q, i));
        let (x, y, z) = (v[3 * i], v[3 * i + 1], v[3 * i + 2]);
        o[0] = r[0] * x + r[1] * y + r[2] * z;
        o[1] = r[3] * x + r[4] * y + r[5] * z;
        o[2] = r[6] * x + r[7] * y + r[8] * z;
    });
    Ok(out)
}

/// `(n, 3, 3)` rotation matrices of `(n, 4)` unit quaternions.
pub fn to_matrix(q: &[f64]) -> Result<Vec<f64>> {
    validate("q", q, true)?;
    map_rows("rotation matrices", q, 4, |c| matrix([c[0], c[1], c[2], c[3]]))
}

/// Unit quaternions (with `w >= 0`) of `(n, 3, 3)` rotation matrices (Shepperd's method).
/// Each matrix must be orthonormal with determinant +1 to within 1e-5.
pub fn from_matrix(m: &[f64]) -> Result<Vec<f64>> {
    let n = rows_of("m", m, 9)?;
    check_finite("m", m)?;
    let mut out = try_zeroed::<f64>(&format!("quaternions of rotation matrices ({n} rows)"), 4 * n)?;
    for i in 0..n {
        let r = &m[9 * i..9 * i + 9];
        let mat = nalgebra::Matrix3::from_row_slice(r);
        let err = (mat * mat.transpose() - nalgebra::Matrix3::identity()).abs().max();
        if err > 1e-5 || mat.determinant() <= 0.0 {
            return Err(Error::value_at(
                "m",
                i,
                format!(
                    "is not a rotation matrix (|M M^T - I| = {err:.2e}, det = {:.6})",
                    mat.determinant()
                ),
            ));
        }
        let (m00, m01, m02, m10, m11, m12, m20, m21, m22) = (r[0], r[1], r[2], r[3], r[4], r[5], r[6], r[7], r[8]);
        let tr = m00 + m11 + m22;
        let q = if tr > 0.0 {
            let s = (tr + 1.0).sqrt() * 2.0;
            [0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s]
        } else if m00 > m11 && m00 > m22 {
            let s = (1.0 + m00 - m11 - m22).sqrt() * 2.0;
            [(m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s]
        } else if m11 > m22 {
            let s = (1.0 + m11 - m00 - m22).sqrt() * 2.0;
            [(m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s]
        } else {
            let s = (1.0 + m22 - m00 - m11).sqrt() * 2.0;
            [(m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s]
        };
        let nq = norm(q);
        let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
        for (o, c) in out[4 * i..4 * i + 4].iter_mut().zip(q) {
            *o = sign * c / nq;
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normalize_survives_overflowing_and_tiny_norms() {
        // (Smaller components, whose squares all underflow to 0, are refused as zero quaternions.)
        for scale in [6.7e153, 1e300, f64::MAX / 2.0, 1e-160, 3e-162] {
            let q = [scale, scale, -scale, scale];
            let u = normalize(&q).unwrap();
            assert!((norm([u[0], u[1], u[2], u[3]]) - 1.0).abs() < 1e-15, "{scale}: {u:?}");
            assert!(
                u.iter().zip([0.5, 0.5, -0.5, 0.5]).all(|(a, b)| (a - b).abs() < 1e-15),
                "{u:?}"
            );
        }
    }

    #[test]
    fn product_of_axis_rotations() {
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let rz = [h, 0.0, 0.0, h]; // +90 deg about z
        let v = rotate(&rz, &[1.0, 0.0, 0.0]).unwrap();
        assert!((v[0]).abs() < 1e-12 && (v[1] - 1.0).abs() < 1e-12);
        let rx = [h, h, 0.0, 0.0];
        // rz * rx applied to y: rx takes y to z, rz keeps z
        let q = multiply(&rz, &rx).unwrap();
        let v = rotate(&q, &[0.0, 1.0, 0.0]).unwrap();
        assert!((v[2] - 1.0).abs() < 1e-12);
    }

    #[test]
    fn matrix_round_trip() {
        let q = normalize(&[0.3, -0.5, 0.7, 0.1, -0.2, 0.1, 0.05, 0.9]).unwrap();
        let m = to_matrix(&q).unwrap();
        let back = from_matrix(&m).unwrap();
        for i in 0..2 {
            let s = if q[4 * i] < 0.0 { -1.0 } else { 1.0 };
            for c in 0..4 {
                assert!((back[4 * i + c] - s * q[4 * i + c]).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn invalid_quaternions() {
        assert!(matches!(
            normalize(&[0.0; 4]),
            Err(Error::Quaternion { row: Some(0), .. })
        ));
        // the row is data, apart from the argument's name
        let e = normalize(&[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]).unwrap_err();
        assert_eq!((e.argument(), e.row()), (Some("q"), Some(1)));
        assert_eq!(e.to_string(), "q[1]: is a zero quaternion");
        let e = multiply(&[1.0, 0.0, 0.0, 0.0], &[0.0; 4]).unwrap_err();
        assert_eq!((e.argument(), e.row()), (Some("b"), Some(0)));
        assert!(matches!(
            rotate(&[2.0, 0.0, 0.0, 0.0], &[1.0, 0.0, 0.0]),
            Err(Error::Quaternion { row: Some(0), .. })
        ));
        let e = rotate(&[1.0, 0.0, 0.0, 0.0], &[1.0, f64::INFINITY, 0.0]).unwrap_err();
        assert_eq!((e.argument(), e.flat_index()), (Some("v"), Some(1)));
        let mut m = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0].repeat(3);
        m[2 * 9 + 8] = -1.0;
        let e = from_matrix(&m).unwrap_err();
        assert!(matches!(e, Error::Value { row: Some(2), .. }), "{e:?}");
        assert_eq!(e.argument(), Some("m"));
        assert!(matches!(
            multiply(&[f64::NAN, 0.0, 0.0, 1.0], &[1.0, 0.0, 0.0, 0.0]),
            Err(Error::NonFinite { .. })
        ));
        assert!(matches!(
            from_matrix(&[2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]),
            Err(Error::Value { .. })
        ));
        assert!(matches!(conjugate(&[1.0, 0.0, 0.0]), Err(Error::Shape { .. })));
    }

    /// Every term of the Hamilton product, by hand: `(1, 2, 3, 4)(5, 6, 7, 8)` and the reverse
    /// order (the product does not commute); arrays of different lengths are refused.
    #[test]
    fn hamilton_product_by_hand() {
        let (a, b) = ([1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]);
        assert_eq!(multiply(&a, &b).unwrap(), [-60.0, 12.0, 30.0, 24.0]);
        assert_eq!(multiply(&b, &a).unwrap(), [-60.0, 20.0, 14.0, 32.0]);
        let two = [a, b].concat();
        for (x, y, text) in [
            (&two[..], &a[..], "has 1 quaternions, a has 2"),
            (&a[..], &two[..], "has 2 quaternions, a has 1"),
        ] {
            let e = multiply(x, y).unwrap_err();
            assert!(matches!(e, Error::Shape { .. }), "{e:?}");
            assert_eq!((e.argument(), e.detail()), (Some("b"), text.to_string()));
        }
    }

    /// Half-turns (trace -1, a zero component): each takes the branch of its largest diagonal
    /// entry, and comes back exactly.
    #[test]
    fn half_turn_matrices_give_their_axis() {
        for (diag, q) in [
            ([1.0, -1.0, -1.0], [0.0, 1.0, 0.0, 0.0]),
            ([-1.0, 1.0, -1.0], [0.0, 0.0, 1.0, 0.0]),
            ([-1.0, -1.0, 1.0], [0.0, 0.0, 0.0, 1.0]),
        ] {
            let m = [diag[0], 0.0, 0.0, 0.0, diag[1], 0.0, 0.0, 0.0, diag[2]];
            assert_eq!(from_matrix(&m).unwrap(), q, "{diag:?}");
        }
    }

    /// The tolerances at their edges: `| |q| - 1 | <= 1e-3` for a rotation, `|M M^T - I| <= 1e-5`
    /// for a rotation matrix.
    #[test]
    fn unit_and_rotation_tolerances() {
        for w in [1.0009, 0.9991] {
            assert_eq!(rotate(&[w, 0.0, 0.0, 0.0], &[1.0, 2.0, 3.0]).unwrap(), [1.0, 2.0, 3.0]);
        }
        for (w, shown) in [(1.0011, "1.001100"), (0.9989, "0.998900")] {
            let e = to_matrix(&[1.0, 0.0, 0.0, 0.0, w, 0.0, 0.0, 0.0]).unwrap_err();
            assert!(matches!(e, Error::Quaternion { row: Some(1), .. }), "{e:?}");
            assert_eq!(
                e.detail(),
                format!("has norm {shown}, expected a unit quaternion (normalize it first)")
            );
        }
        // diag(1, 1, 1 + e): |M M^T - I| = 2e + e^2
        let m = |e: f64| [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0 + e];
        let q = from_matrix(&m(4e-6)).unwrap();
        assert!(
            (q[0] - 1.0).abs() < 1e-12 && q[1..].iter().all(|c| c.abs() < 1e-12),
            "{q:?}"
        );
        let e = from_matrix(&[m(0.0), m(1e-4)].concat()).unwrap_err();
        assert!(matches!(e, Error::Value { row: Some(1), .. }), "{e:?}");
        assert!(
            e.detail()
                .starts_with("is not a rotation matrix (|M M^T - I| = 2.00e-4"),
            "{e}"
        );
    }

    #[test]
    fn conjugate_short_norms_and_w_dominant_matrices() {
        assert_eq!(conjugate(&[1.0, 2.0, 3.0, 4.0]).unwrap(), vec![1.0, -2.0, -3.0, -4.0]);
        assert!(
            rotate(&[0.5, 0.0, 0.0, 0.0], &[1.0, 0.0, 0.0]).is_err(),
            "norm 0.5 is not unit"
        );
        // trace > 0 (w dominant) and each of the other three branches
        for q in [
            [0.9, 0.3, -0.2, 0.1],
            [0.1, 0.9, 0.3, -0.2],
            [0.1, -0.2, 0.9, 0.3],
            [0.1, 0.3, -0.2, 0.9],
        ] {
            let q = normalize(&q).unwrap();
            let back = from_matrix(&to_matrix(&q).unwrap()).unwrap();
            let s = if q[0] < 0.0 { -1.0 } else { 1.0 };
            for c in 0..4 {
                assert!((back[c] - s * q[c]).abs() < 1e-12, "{q:?} -> {back:?}");
            }
        }
    }
}
