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
    // (n, ci, co, h, w): ResNet-50's, and the BEV neck's 640 → 512 at 100 × 100.
    for (idx, &(n, ci, c, h, w)) in [
        (1usize, 64usize, 64usize, 64usize, 176usize),
        (1, 128, 128, 32, 88),
        (6, 256, 256, 16, 44),
        (6, 512, 512, 8, 22),
        (1, 256, 256, 16, 44),
        (1, 512, 512, 8, 22),
        (1, 640, 512, 100, 100),
    ]
    .iter()
    .enumerate()
    {
        if only.is_some_and(|o| o != idx) {
            continue;
        }
        let conv = FloatConv::from_oihw(&(0..c * ci * 9).map(|_| rnd()).collect::<Vec<_>>(), Some(&vec![0.1; c]), None, c, ci, 3, 1, 1);
        let x = Tensor::from_vec(n, h, w, ci, (0..n * h * w * ci).map(|_| rnd()).collect());
        let macs = (n * h * w * ci * c * 9) as f64;
        let reps = 5;
        if let Ok(list) = std::env::var("PROBE_TILES") {
            // F(2, 3) at each block size of the list (the table's `winograd_tiles`).
            let mut line = format!("{n}x{ci}->{c}x{h}x{w} F2:");
            for tiles in list.split(',').filter_map(|t| t.parse::<usize>().ok()) {
                let mut kt = *k;
                kt.blocking.winograd_tiles = tiles;
                let t = best_ms(reps, || drop(winograd::forward(&conv, &kt, Tile::F2, &x, Epilogue::default(), &|_, _| {})));
                line += &format!(" {tiles} tiles {t:.2} ms |");
            }
            println!("{line}");
            continue;
        }
        let direct = best_ms(reps, || drop(conv.forward_im2col(k, &x, Epilogue::default(), &|_, _| {})));
        let mut line = format!("{n}x{ci}->{c}x{h}x{w}: im2col {direct:.2} ms ({:.1} GMAC/s)", macs / direct / 1e6);
        for tile in [Tile::F2, Tile::F4] {
            let wt = best_ms(reps, || drop(winograd::transform_weights(&conv, tile)));
            let wg = best_ms(reps, || drop(winograd::forward(&conv, k, tile, &x, Epilogue::default(), &|_, _| {})));
            line += &format!(" | {} {wg:.2} ms ({:.2}×, of it weights {wt:.2})", tile.name(), direct / wg);
        }
        println!("{line}");
    }
}
