//! Winograd against im2col on ResNet-50's stride-1 3 × 3 shapes (one camera, and the six
//! cameras batched as the engine runs stages 3 and 4), and the weight transform alone:
//! `cargo run --release -p bdc-engine --example winograd_probe` (`RAYON_NUM_THREADS=2`).
use bdc_engine::fconv::{Epilogue, FloatConv};
use bdc_engine::winograd::{self, Tile};
use bdc_engine::{Isa, Tensor};
use std::time::Instant;

fn best_ms(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let k = Isa::best().kernels();
    println!("{}", k.describe());
    let mut seed = 1u32;
    let mut rnd = move || {
        seed = seed.wrapping_mul(1664525).wrapping_add(1013904223);
        (seed >> 8) as f32 / (1u32 << 24) as f32 - 0.5
    };
    // (n, c, h, w)
    let only: Option<usize> = std::env::args().nth(1).and_then(|a| a.parse().ok());
    for (idx, &(n, c, h, w)) in
        [(1usize, 64usize, 64usize, 176usize), (1, 128, 32, 88), (6, 256, 16, 44), (6, 512, 8, 22), (1, 256, 16, 44), (1, 512, 8, 22)]
            .iter()
            .enumerate()
    {
        if only.is_some_and(|o| o != idx) {
            continue;
        }
        let conv = FloatConv::from_oihw(&(0..c * c * 9).map(|_| rnd()).collect::<Vec<_>>(), Some(&vec![0.1; c]), None, c, c, 3, 1, 1);
        let x = Tensor::from_vec(n, h, w, c, (0..n * h * w * c).map(|_| rnd()).collect());
        let macs = (n * h * w * c * c * 9) as f64;
        let reps = 5;
        if std::env::var("PROBE_F2_ONLY").is_ok() {
            let t = best_ms(20, || drop(winograd::forward(&conv, k, Tile::F2, &x, Epilogue::default(), &|_, _| {})));
            println!("F2 {t:.2} ms");
            continue;
        }
        let direct = best_ms(reps, || drop(conv.forward_im2col(k, &x, Epilogue::default(), &|_, _| {})));
        let mut line = format!("{n}x{c}x{h}x{w}: im2col {direct:.2} ms ({:.1} GMAC/s)", macs / direct / 1e6);
        for tile in [Tile::F2, Tile::F4] {
            let wt = best_ms(reps, || drop(winograd::transform_weights(&conv, tile)));
            let wg = best_ms(reps, || drop(winograd::forward(&conv, k, tile, &x, Epilogue::default(), &|_, _| {})));
            line += &format!(" | {} {wg:.2} ms ({:.2}×, of it weights {wt:.2})", tile.name(), direct / wg);
        }
        println!("{line}");
    }
}
