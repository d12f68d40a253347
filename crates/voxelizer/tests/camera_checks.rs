//! A `Camera` written field by field, as a Rust user of the crate can (its fields are public),
//! is checked by every public kernel before any work: a NaN, a zero focal length, a matrix that
//! is no rotation or an empty image is an error naming the camera (and the field), never a
//! panic nor a volume computed from it.

use deepfuse_voxelizer::camera::{Camera, Distortion};
use deepfuse_voxelizer::exec::{Cancel, Exec, Isa};
use deepfuse_voxelizer::grid::Grid;
use deepfuse_voxelizer::volumes::{
    multi_channel_volume_batch, multi_channel_volume_batch_with, multi_channel_volume_packed_batch_with,
    probabilistic_visual_hull, probabilistic_visual_hull_with, project_points, Matte, Method, PackedMatte, ProbMatte,
};
use deepfuse_voxelizer::Error;
use nalgebra::{Matrix3, Vector3};

/// 3 m above the origin looking down -z, 16 x 16 pixels: sees the grid below.
fn good_camera() -> Camera {
    Camera {
        fx: 20.0,
        fy: 20.0,
        cx: 7.5,
        cy: 7.5,
        skew: 0.0,
        r: Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0)),
        t: Vector3::new(0.0, 0.0, 3000.0),
        dist: Distortion::None,
        width: 16,
        height: 16,
    }
}

/// Each kind of invalid camera, with the argument and the kind of error expected when it is
/// camera 1 of a call (`field` is appended to the argument for a non-finite value).
fn bad_cameras() -> Vec<(&'static str, Camera, &'static str, bool)> {
    let g = good_camera();
    vec![
        (
            "NaN fx",
            Camera {
                fx: f64::NAN,
                ..g.clone()
            },
            ".fx",
            true,
        ),
        (
            "infinite cy",
            Camera {
                cy: f64::INFINITY,
                ..g.clone()
            },
            ".cy",
            true,
        ),
        (
            "NaN skew",
            Camera {
                skew: f64::NAN,
                ..g.clone()
            },
            ".skew",
            true,
        ),
        (
            "NaN in R",
            Camera {
                r: Matrix3::new(1.0, 0.0, 0.0, 0.0, -1.0, f64::NAN, 0.0, 0.0, -1.0),
                ..g.clone()
            },
            ".r",
            true,
        ),
        (
            "infinite t",
            Camera {
                t: Vector3::new(0.0, f64::NEG_INFINITY, 3000.0),
                ..g.clone()
            },
            ".t",
            true,
        ),
        (
            "NaN coefficient",
            Camera {
                dist: Distortion::H36m {
                    k1: f64::NAN,
                    k2: 0.0,
                    k3: 0.0,
                    p1: 0.0,
                    p2: 0.0,
                },
                ..g.clone()
            },
            ".dist",
            true,
        ),
        ("zero fx", Camera { fx: 0.0, ..g.clone() }, "", false),
        ("zero fy", Camera { fy: 0.0, ..g.clone() }, "", false),
        (
            "R not orthonormal",
            Camera {
                r: g.r * 1.01,
                ..g.clone()
            },
            "",
            false,
        ),
        (
            "R a reflection",
            Camera {
                r: Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0)),
                ..g.clone()
            },
            "",
            false,
        ),
        ("zero width", Camera { width: 0, ..g.clone() }, "", false),
        ("zero height", Camera { height: 0, ..g.clone() }, "", false),
    ]
}

fn check(what: &str, e: Error, arg: &str, non_finite: bool) {
    if non_finite {
        assert!(matches!(e, Error::NonFinite { .. }), "{what}: {e:?}");
    } else {
        assert!(matches!(e, Error::Camera { .. }), "{what}: {e:?}");
    }
    assert_eq!(e.argument(), Some(arg), "{what}: {e}");
}

#[test]
fn every_kernel_refuses_each_invalid_camera() {
    let grid = Grid::from_packed("grid", &[0.0, 0.0, 0.0, 0.0, 100.0, 8.0]).unwrap();
    let grids = [grid.clone()];
    let (full, prob) = (vec![255u8; 256], vec![1.0f32; 256]);
    let bits = vec![0xffu8; 2 * 16];
    let cancel = Cancel::new();
    let exec = Exec::new(Isa::Baseline, &cancel).unwrap();
    for (what, bad, field, non_finite) in bad_cameras() {
        let cams = [good_camera(), bad.clone()];
        // the matte of the bad camera has that camera's image size, so only its check can
        // refuse it (a 0-wide matte is a valid empty slice)
        let n = bad.width * bad.height;
        let (bad_full, bad_prob) = (vec![255u8; n], vec![1.0f32; n]);
        let mattes = [
            Matte {
                data: &full,
                height: 16,
                width: 16,
                threshold: 1,
            },
            Matte {
                data: &bad_full,
                height: bad.height,
                width: bad.width,
                threshold: 1,
            },
        ];
        let pms = [
            ProbMatte {
                data: &prob,
                height: 16,
                width: 16,
            },
            ProbMatte {
                data: &bad_prob,
                height: bad.height,
                width: bad.width,
            },
        ];
        let packed = [
            PackedMatte {
                bits: &bits,
                x0: 0,
                y0: 0,
                w: 16,
                h: 16,
                width: 16,
                height: 16,
            },
            PackedMatte {
                bits: &[],
                x0: 0,
                y0: 0,
                w: 0,
                h: 0,
                width: bad.width,
                height: bad.height,
            },
        ];
        let arg = format!("cameras[1]{field}");
        for method in [Method::Plain, Method::Culled] {
            let e = multi_channel_volume_batch_with(&mattes, &cams, &grids, method, &exec).unwrap_err();
            check(&format!("{what}, mcv {method:?}"), e, &arg, non_finite);
            let e = probabilistic_visual_hull_with(&pms, &cams, &grid, method, &exec).unwrap_err();
            check(&format!("{what}, pvh {method:?}"), e, &arg, non_finite);
        }
        let e = multi_channel_volume_batch(&mattes, &cams, &grids).unwrap_err();
        check(&format!("{what}, mcv"), e, &arg, non_finite);
        let e = multi_channel_volume_packed_batch_with(&packed, &cams, &grids, &exec).unwrap_err();
        check(&format!("{what}, packed"), e, &arg, non_finite);
        let e = probabilistic_visual_hull(&pms, &cams, &grid).unwrap_err();
        check(&format!("{what}, pvh"), e, &arg, non_finite);
        // an empty batch (no frames) still checks its cameras
        let e = multi_channel_volume_batch_with(&[], &cams, &[], Method::Culled, &exec).unwrap_err();
        check(&format!("{what}, empty batch"), e, &arg, non_finite);
        let e = project_points(&bad, &[0.0, 0.0, 0.0]).unwrap_err();
        check(
            &format!("{what}, project_points"),
            e,
            &format!("camera{field}"),
            non_finite,
        );
    }
}

/// The same calls with the valid camera in place of the bad one succeed, and see the grid: the
/// refusals above come from the camera check, not from anything else in the calls.
#[test]
fn the_same_calls_with_valid_cameras_succeed() {
    let grid = Grid::from_packed("grid", &[0.0, 0.0, 0.0, 0.0, 100.0, 8.0]).unwrap();
    let cams = [good_camera(), good_camera()];
    let full = vec![255u8; 256];
    let m = Matte {
        data: &full,
        height: 16,
        width: 16,
        threshold: 1,
    };
    let v = multi_channel_volume_batch(&[m, m], &cams, std::slice::from_ref(&grid)).unwrap();
    assert_eq!(v.len(), 2 * 512);
    // the 800 mm grid at 3 m with f = 20 px spans about 6 px of the 16: every voxel is seen
    assert!(v.iter().all(|&x| x == 1));
    // the world origin is on the optical axis: the principal point
    assert_eq!(project_points(&cams[0], &[0.0, 0.0, 0.0]).unwrap(), [7.5, 7.5]);
}
