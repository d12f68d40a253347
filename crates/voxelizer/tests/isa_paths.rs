//! Every kernel variant this CPU supports gives the baseline's volumes bit for bit, for all
//! three distortion models (and the radial-only specialisation), with both the plain and the
//! culled kernel of the multi-channel volume and the probabilistic hull.

use deepfuse_voxelizer::bones::bone_cylinders_with;
use deepfuse_voxelizer::camera::Camera;
use deepfuse_voxelizer::exec::{Cancel, Exec, Isa};
use deepfuse_voxelizer::grid::Grid;
use deepfuse_voxelizer::volumes::{
    multi_channel_volume_batch_with, probabilistic_visual_hull_with, Matte, Method, ProbMatte,
};

/// A small deterministic generator (splitmix64) so the test needs no dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        (z ^ (z >> 31)) as f64 / u64::MAX as f64
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next()
    }
}

/// A camera on a circle around the origin looking at (0, 0, 1000) mm, `model` 0/1/2 (3 = opencv
/// without tangential terms), `w x h` pixels.
fn camera(rng: &mut Rng, model: u8, w: usize, h: usize) -> Camera {
    let a = rng.range(0.0, std::f64::consts::TAU);
    let pos = [3500.0 * a.cos(), 3500.0 * a.sin(), rng.range(800.0, 2500.0)];
    let mut f = [-pos[0], -pos[1], 1000.0 - pos[2]];
    let n = f.iter().map(|v| v * v).sum::<f64>().sqrt();
    f.iter_mut().for_each(|v| *v /= n);
    let mut r = [f[1], -f[0], 0.0];
    let n = (r[0] * r[0] + r[1] * r[1]).sqrt();
    r.iter_mut().for_each(|v| *v /= n);
    let d = [
        f[1] * r[2] - f[2] * r[1],
        f[2] * r[0] - f[0] * r[2],
        f[0] * r[1] - f[1] * r[0],
    ];
    let rows = [r, d, f];
    let focal = rng.range(0.7, 1.3) * w as f64;
    let mut p = vec![
        focal,
        focal * rng.range(0.95, 1.05),
        (w as f64 - 1.0) / 2.0,
        (h as f64 - 1.0) / 2.0,
        rng.range(-1.0, 1.0),
    ];
    for row in rows {
        p.extend_from_slice(&row);
    }
    for row in rows {
        p.push(-(row[0] * pos[0] + row[1] * pos[1] + row[2] * pos[2]));
    }
    let mut coeffs: Vec<f64> = [0.1, 0.02, 0.002, 0.002, 0.002]
        .iter()
        .map(|s| rng.range(-s, *s))
        .collect();
    let code = match model {
        0 => {
            coeffs.iter_mut().for_each(|c| *c = 0.0); // "none" takes no coefficients
            0.0
        }
        3 => {
            coeffs[2] = 0.0;
            coeffs[3] = 0.0;
            1.0
        }
        m => m as f64,
    };
    p.push(code);
    p.extend_from_slice(&coeffs);
    p.extend_from_slice(&[w as f64, h as f64]);
    Camera::from_packed("cam", &p).unwrap()
}

#[test]
fn every_supported_variant_matches_the_baseline() {
    let cancel = Cancel::new();
    for model in 0..4u8 {
        let mut rng = Rng(u64::from(model) + 7);
        let cams: Vec<Camera> = (0..3).map(|_| camera(&mut rng, model, 80, 60)).collect();
        let masks: Vec<Vec<u8>> = (0..6)
            .map(|_| (0..80 * 60).map(|_| (rng.next() < 0.6) as u8 * 255).collect())
            .collect();
        let probs: Vec<Vec<f32>> = masks
            .iter()
            .take(3)
            .map(|m| m.iter().map(|&v| 0.05 + 0.9 * f32::from(v) / 255.0).collect())
            .collect();
        let grids: Vec<Grid> = (0..2)
            .map(|_| {
                let (x, y, yaw) = (rng.range(-100.0, 100.0), rng.range(-100.0, 100.0), rng.range(-3.0, 3.0));
                Grid::from_packed("g", &[x, y, 1000.0, yaw, 70.0, 19.0]).unwrap()
            })
            .collect();
        let mattes: Vec<Matte> = masks
            .iter()
            .map(|m| Matte {
                data: m,
                height: 60,
                width: 80,
                threshold: 128,
            })
            .collect();
        let prob_mattes: Vec<ProbMatte> = probs
            .iter()
            .map(|p| ProbMatte {
                data: p,
                height: 60,
                width: 80,
            })
            .collect();
        // Five bones starting near the grid centre (0, 0, 1000) mm.
        let starts: Vec<f64> = (0..15)
            .map(|i| rng.range(-300.0, 300.0) + if i % 3 == 2 { 1000.0 } else { 0.0 })
            .collect();
        let dirs: Vec<f64> = (0..15).map(|_| rng.range(-1.0, 1.0)).collect();
        let run = |isa: Isa, method: Method| {
            let exec = Exec::new(isa, &cancel).unwrap();
            let mcv = multi_channel_volume_batch_with(&mattes, &cams, &grids, method, &exec).unwrap();
            let pvh = probabilistic_visual_hull_with(&prob_mattes, &cams, &grids[0], method, &exec).unwrap();
            let bones = bone_cylinders_with(&starts, &dirs, &grids[1], 120.0, Some(400.0), &exec).unwrap();
            let pvh_bits: Vec<u32> = pvh.iter().map(|v| v.to_bits()).collect();
            (mcv, pvh_bits, bones)
        };
        let base = run(Isa::Baseline, Method::Plain);
        let ones = base.0.iter().filter(|&&v| v == 1).count();
        assert!(ones > 0 && ones < base.0.len(), "model {model}: trivial volume");
        assert!(
            base.2.contains(&1) && base.2.contains(&0),
            "model {model}: trivial bones"
        );
        for isa in Isa::supported() {
            for method in [Method::Plain, Method::Culled] {
                let got = run(isa, method);
                assert!(got.0 == base.0, "model {model}: MCV differs for {isa:?} {method:?}");
                assert!(got.1 == base.1, "model {model}: PVH differs for {isa:?} {method:?}");
                assert!(got.2 == base.2, "model {model}: bones differ for {isa:?}");
            }
        }
    }
}

#[test]
fn a_cancelled_call_stops_with_interrupted() {
    let cancel = Cancel::new();
    cancel.cancel();
    let exec = Exec::new(Isa::Baseline, &cancel).unwrap();
    let g = Grid::from_packed("g", &[0.0, 0.0, 0.0, 0.0, 10.0, 16.0]).unwrap();
    let r = bone_cylinders_with(&[0.0; 3], &[1.0, 0.0, 0.0], &g, 5.0, None, &exec);
    assert_eq!(r, Err(deepfuse_voxelizer::Error::Interrupted));
    // A camera 2 m in front of the grid that sees all of it, with a half-foreground matte.
    let mut p = vec![40.0, 40.0, 20.0, 20.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
    p.extend_from_slice(&[0.0, 0.0, 2000.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 40.0, 40.0]);
    let cam = Camera::from_packed("cam", &p).unwrap();
    let data: Vec<u8> = (0..1600).map(|i| if i % 40 < 20 { 255 } else { 0 }).collect();
    let probs: Vec<f32> = data.iter().map(|&v| f32::from(v) / 255.0).collect();
    let matte = Matte {
        data: &data,
        height: 40,
        width: 40,
        threshold: 128,
    };
    let prob = ProbMatte {
        data: &probs,
        height: 40,
        width: 40,
    };
    for method in [Method::Plain, Method::Culled] {
        let r = multi_channel_volume_batch_with(
            &[matte],
            std::slice::from_ref(&cam),
            std::slice::from_ref(&g),
            method,
            &exec,
        );
        assert_eq!(r, Err(deepfuse_voxelizer::Error::Interrupted), "MCV {method:?}");
        let r = probabilistic_visual_hull_with(&[prob], std::slice::from_ref(&cam), &g, method, &exec);
        assert!(
            matches!(r, Err(deepfuse_voxelizer::Error::Interrupted)),
            "PVH {method:?}"
        );
    }
}
