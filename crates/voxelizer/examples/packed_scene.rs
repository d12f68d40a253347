//! The packed-matte kernel on a scene exported by `benchmarks/voxelize.py --export-scene DIR`,
//! without Python: `cargo run --release --example packed_scene -- DIR [calls] [threads]`.
//!
//! Checks the result against the plain kernel's volumes stored with the scene, then prints the
//! best time per frame over `calls` calls (default 40) of the whole batch of distinct frames and
//! of a batch repeating the first frame, on `threads` threads (default 1). (The benchmark of
//! record, with the numpy comparison, is benchmarks/voxelize.py.)

use deepfuse_voxelizer::camera::{Camera, PACKED_LEN};
use deepfuse_voxelizer::exec::{Cancel, Exec, Isa};
use deepfuse_voxelizer::grid::Grid;
use deepfuse_voxelizer::pool;
use deepfuse_voxelizer::volumes::{multi_channel_volume_packed_batch_with, PackedMatte};
use std::path::Path;
use std::time::Instant;

fn read(dir: &Path, name: &str) -> Vec<u8> {
    let path = dir.join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn f64s(b: &[u8]) -> Vec<f64> {
    b.chunks_exact(8)
        .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
        .collect()
}

/// `(x0, y0, w, h, width, height, offset of the bits, number of bytes)` of each matte.
fn matte_headers(b: &[u8]) -> Vec<[usize; 8]> {
    let mut out = Vec::new();
    let mut off = 0;
    while off < b.len() {
        let h: Vec<usize> = b[off..off + 56]
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")) as usize)
            .collect();
        out.push([h[0], h[1], h[2], h[3], h[4], h[5], off + 56, h[6]]);
        off += 56 + h[6];
    }
    out
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = Path::new(args.first().expect("usage: packed_scene DIR [calls] [threads]"));
    let calls: usize = args.get(1).map_or(40, |s| s.parse().expect("calls: an integer"));
    let threads: usize = args.get(2).map_or(1, |s| s.parse().expect("threads: an integer"));
    let cams: Vec<Camera> = f64s(&read(dir, "cams.bin"))
        .chunks(PACKED_LEN)
        .map(|p| Camera::from_packed("cams.bin", p).expect("a camera record"))
        .collect();
    let grids: Vec<Grid> = f64s(&read(dir, "grids.bin"))
        .chunks(6)
        .map(|p| Grid::from_packed("grids.bin", p).expect("a grid record"))
        .collect();
    let bits = read(dir, "mattes.bin");
    let packed: Vec<PackedMatte> = matte_headers(&bits)
        .iter()
        .map(|h| PackedMatte {
            bits: &bits[h[6]..h[6] + h[7]],
            x0: h[0],
            y0: h[1],
            w: h[2],
            h: h[3],
            width: h[4],
            height: h[5],
        })
        .collect();
    let (k, n) = (cams.len(), grids.len());
    assert_eq!(packed.len(), n * k, "mattes.bin: expected {n} frames x {k} cameras");
    let cancel = Cancel::default();
    let exec = Exec::new(Isa::best(), &cancel).expect("a kernel variant");
    let run = |p: &[PackedMatte], g: &[Grid]| {
        pool::install(threads, || multi_channel_volume_packed_batch_with(p, &cams, g, &exec))
            .expect("a thread pool")
            .expect("the kernel")
    };
    assert!(
        run(&packed, &grids) == read(dir, "ref.bin"),
        "the packed kernel differs from the plain kernel's volumes"
    );
    let hot_grids = vec![grids[0].clone(); n];
    let hot: Vec<PackedMatte> = (0..n * k).map(|i| packed[i % k]).collect();
    for (label, p, g) in [
        ("distinct frames", &packed, &grids),
        ("one frame repeated", &hot, &hot_grids),
    ] {
        let mut best = f64::INFINITY;
        for _ in 0..calls {
            let t = Instant::now();
            std::hint::black_box(run(p, g));
            best = best.min(t.elapsed().as_secs_f64() / n as f64);
        }
        println!(
            "{label}: {:.3} ms/frame ({n} frames x {k} cameras, best of {calls} calls, {threads} thread(s), {} kernel)",
            best * 1e3,
            exec.isa().name()
        );
    }
}
