//! The AVX2 binary conv by weight tables against the nibble popcount on the BEV part's conv
//! shapes (`bconv::run_by`, tables and nibbles built per run as in a frame, the dots handed
//! to a no-op), alternating, best of 7 (this VM's speed swings within minutes):
//! `cargo run --release -p bdc-engine --example tables_probe [threads] [shape index]`.
use bdc_engine::bconv::{self, BinaryConvWeights};
use bdc_engine::bitpack;
use bdc_engine::kernels::table::Avx2Bconv;
use bdc_engine::{Isa, Tensor};
use std::time::Instant;

fn main() {
    let threads: usize = std::env::args().nth(1).map_or(2, |a| a.parse().expect("threads"));
    // An optional second argument runs one shape only (its index in the list below), to profile it.
    let only: Option<usize> = std::env::args().nth(2).map(|a| a.parse().expect("shape index"));
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().expect("pool");
    println!("{}; {threads} threads", Isa::Avx2.kernels().cpu.describe());
    let mut s = 1u64;
    let mut r = move || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
        ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    };
    // (n, ci, co, h, w, k, stride): the standard layer, then BDC-T's BEV shapes, then its image
    // neck's on the six cameras.
    for (index, (n, ci, co, h, w, k, stride)) in [
        (1, 128, 128, 100, 100, 3, 1),
        (1, 128, 128, 100, 100, 3, 2),
        (1, 256, 256, 50, 50, 3, 1),
        (1, 512, 512, 25, 25, 3, 1),
        (1, 512, 512, 100, 100, 3, 1),
        (1, 512, 512, 200, 200, 3, 1),
        (1, 256, 256, 200, 200, 3, 1),
        (6, 256, 256, 16, 44, 3, 1),
        (6, 512, 512, 16, 44, 3, 1),
        (6, 1024, 1024, 8, 22, 3, 1),
    ]
    .into_iter()
    .enumerate()
    {
        if only.is_some_and(|o| o != index) {
            continue;
        }
        let x = Tensor::from_vec(n, h, w, ci, (0..n * h * w * ci).map(|_| r()).collect());
        let packed = bitpack::pack(Isa::Scalar, &x, &vec![1.0; ci], &vec![0.0; ci]);
        let weights = BinaryConvWeights::from_latent(&(0..co * ci * k * k).map(|_| r()).collect::<Vec<_>>(), co, ci, k);
        let g = weights.geometry(h, w, stride);
        let macs = (n * g.ho * g.wo * ci * co * k * k) as f64;
        let mut best = [f64::MAX; 2];
        pool.install(|| {
            for _ in 0..7 {
                for (i, kernel) in [Avx2Bconv::Nibbles, Avx2Bconv::WeightTables].into_iter().enumerate() {
                    let t = Instant::now();
                    bconv::run_by(Isa::Avx2, kernel, &packed, &weights, stride, 0, |_, d, _| {
                        std::hint::black_box(d);
                    });
                    best[i] = best[i].min(t.elapsed().as_secs_f64() * 1e3);
                }
            }
        });
        println!(
            "{n} x {ci:>3} -> {co:>3} {k}x{k} s{stride} at {h:>3} x {w:>3}: nibble popcount {:>8.3} ms ({:>4.0} G binary MAC/s), weight tables {:>8.3} ms ({:>4.0}): {:.2}x",
            best[0],
            macs / best[0] / 1e6,
            best[1],
            macs / best[1] / 1e6,
            best[0] / best[1]
        );
    }
}
