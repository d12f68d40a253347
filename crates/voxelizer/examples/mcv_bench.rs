//! Quick single-process timing of the MCV kernel without Python:
//! `cargo run --release --example mcv_bench -- [threads] [frames]`.
//! (The benchmark of record, with the numpy comparison, is benchmarks/voxelize.py.)

use deepfuse_voxelizer::camera::Camera;
use deepfuse_voxelizer::grid::Grid;
use deepfuse_voxelizer::pool;
use deepfuse_voxelizer::volumes::{multi_channel_volume_batch, Matte};
use std::time::Instant;

fn studio_camera(k: usize) -> Camera {
    let a = 2.0 * std::f64::consts::PI * k as f64 / 8.0;
    let pos = [4000.0 * a.cos(), 4000.0 * a.sin(), 2500.0];
    let mut f = [-pos[0], -pos[1], 1000.0 - pos[2]];
    let n = (f[0] * f[0] + f[1] * f[1] + f[2] * f[2]).sqrt();
    f.iter_mut().for_each(|v| *v /= n);
    let mut r = [f[1], -f[0], 0.0]; // f x z
    let n = (r[0] * r[0] + r[1] * r[1]).sqrt();
    r.iter_mut().for_each(|v| *v /= n);
    let d = [
        f[1] * r[2] - f[2] * r[1],
        f[2] * r[0] - f[0] * r[2],
        f[0] * r[1] - f[1] * r[0],
    ];
    let rows = [r, d, f];
    let t: Vec<f64> = rows
        .iter()
        .map(|row| -(row[0] * pos[0] + row[1] * pos[1] + row[2] * pos[2]))
        .collect();
    let mut p = vec![1100.0, 1100.0, 959.5, 539.5, 0.0];
    for row in rows {
        p.extend_from_slice(&row);
    }
    p.extend_from_slice(&t);
    p.extend_from_slice(&[1.0, -0.02, 0.0, 0.0, 0.0, 0.0, 1920.0, 1080.0]);
    Camera::from_packed("cam", &p).unwrap()
}

fn main() {
    let args: Vec<usize> = std::env::args().skip(1).map(|a| a.parse().unwrap()).collect();
    let threads = args.first().copied().unwrap_or(1);
    let frames = args.get(1).copied().unwrap_or(8);
    let cams: Vec<Camera> = (0..8).map(studio_camera).collect();
    let mut state = 12345u64;
    let data: Vec<Vec<u8>> = (0..8)
        .map(|_| {
            (0..1920 * 1080)
                .map(|i| {
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    let (x, y) = (i % 1920, i / 1920);
                    (((x as i64 - 960).abs() < 150 && (y as i64 - 540).abs() < 350) || (state >> 60) == 0) as u8 * 255
                })
                .collect()
        })
        .collect();
    let grids: Vec<Grid> = (0..frames)
        .map(|f| Grid::from_packed("g", &[0.0, 0.0, 1000.0, 0.1 * f as f64, 35.0, 64.0]).unwrap())
        .collect();
    let mattes: Vec<Matte> = (0..frames * 8)
        .map(|i| Matte {
            data: &data[i % 8],
            height: 1080,
            width: 1920,
            threshold: 128,
        })
        .collect();
    let run = || pool::install(threads, || multi_channel_volume_batch(&mattes, &cams, &grids).unwrap()).unwrap();
    let v = run();
    let occ = v.iter().map(|&x| x as usize).sum::<usize>() as f64 / v.len() as f64;
    let t = Instant::now();
    let reps = 5;
    for _ in 0..reps {
        std::hint::black_box(run());
    }
    let dt = t.elapsed().as_secs_f64() / (reps * frames) as f64;
    println!(
        "threads {threads}: {:.2} ms/frame, {:.0} frames/s, occupancy {:.3}",
        dt * 1e3,
        1.0 / dt,
        occ
    );
}
