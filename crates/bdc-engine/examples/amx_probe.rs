//! Times the AMX binary conv's pieces on one thread (standard layer: 3×3, 128→128, 100×100):
//! the int8 expansion of the input, the tile kernel alone, and the whole dots pass.
//! `cargo run --release -p bdc-engine --example amx_probe`
use bdc_engine::bconv::{self, BinaryConvWeights};
use bdc_engine::{bitpack, Isa, Tensor};
use std::time::Instant;

fn main() {
    if !Isa::Amx.supported() {
        println!("this CPU has no AMX");
        return;
    }
    ceiling();
    for (c, h, w) in [(128, 100, 100), (256, 50, 50), (512, 25, 25)] {
        probe(c, h, w);
    }
}

fn probe(c: usize, h: usize, w: usize) {
    let mut s = 1u64;
    let mut r = || {
        s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
        ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    };
    let x = Tensor::from_vec(1, h, w, c, (0..h * w * c).map(|_| r()).collect());
    let packed = bitpack::pack(Isa::Scalar, &x, &vec![1.0; c], &vec![0.0; c]);
    let weights = BinaryConvWeights::from_latent(&(0..c * c * 9).map(|_| r()).collect::<Vec<_>>(), c, c, 3);
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    pool.install(|| {
        let n = 50;
        for isa in [Isa::Avx512, Isa::Amx] {
            bconv::run(isa, &packed, &weights, 1, |_, d| {
                std::hint::black_box(d);
            });
            let t = Instant::now();
            for _ in 0..n {
                bconv::run(isa, &packed, &weights, 1, |_, d| {
                    std::hint::black_box(d);
                });
            }
            println!("{c}×{h}×{w} {isa}: dots {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
        }
        let g = weights.geometry(h, w, 1);
        let mut e = bdc_engine::kernels::amx::Expanded { data: Vec::new(), wp: 0, cb: 0 };
        let t = Instant::now();
        for _ in 0..n {
            unsafe { bdc_engine::kernels::amx::expand(&packed.data, &g, &mut e) };
        }
        println!("{c}×{h}×{w} amx: expand {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    });
}

/// The tile products with everything in L1: one 3-row, 32-pixel image, 64 → 32 channels.
#[allow(dead_code)]
pub fn ceiling() {
    let (c, co, h, w) = (64, 32, 3, 32);
    let x = Tensor::from_vec(1, h, w, c, (0..h * w * c).map(|i| (i % 7) as f32 - 3.0).collect());
    let packed = bitpack::pack(Isa::Scalar, &x, &vec![1.0; c], &vec![0.0; c]);
    let weights = BinaryConvWeights::from_latent(&(0..co * c * 9).map(|i| (i % 5) as f32 - 2.0).collect::<Vec<_>>(), co, c, 3);
    let g = weights.geometry(h, w, 1);
    let mut e = bdc_engine::kernels::amx::Expanded { data: Vec::new(), wp: 0, cb: 0 };
    unsafe { bdc_engine::kernels::amx::expand(&packed.data, &g, &mut e) };
    let wp = bdc_engine::kernels::amx::pack_weights(g.co_pad, co, c, 3, g.words, |_, _, _| 1);
    let mut out = vec![0i32; 32 * g.co_pad];
    let n = 20000;
    let t = Instant::now();
    unsafe {
        bdc_engine::kernels::amx::configure();
        for _ in 0..n {
            bdc_engine::kernels::amx::bconv_row(&e, &wp, &g, 1, &mut out);
        }
    }
    let s = t.elapsed().as_secs_f64();
    let tdp = n as f64 * 9.0 * 4.0; // 9 taps × 1 word × 4 products per call
    println!("ceiling: {:.1} ns per TDPBSSD, {:.2} T int8 MAC/s", s * 1e9 / tdp, tdp * 16384.0 / s / 1e12);
}
