//! Times the pieces of the standard layer (binary 3×3, 128→128, 100×100) on one thread:
//! the popcount dots alone, then with the fused output step.
//! `cargo run --release -p bdc-engine --example bconv_probe`
use bdc_engine::bconv::{self, BinaryConvWeights};
use bdc_engine::bitpack;
use bdc_engine::{Isa, Tensor};
use std::time::Instant;

fn main() {
    let (c, h, w) = (128, 100, 100);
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
        for isa in Isa::available() {
            let t = Instant::now();
            let n = 20;
            for _ in 0..n {
                bconv::run(isa, &packed, &weights, 1, |_, d| {
                    std::hint::black_box(d);
                });
            }
            println!("{isa}: dots only {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
            let output = bdc_engine::output::OutputStep {
                scale: weights.alpha.clone(),
                shift: vec![0.1; c],
                rprelu: Some(bdc_engine::output::RPRelu { bias0: vec![0.1; c], slope: vec![0.25; c], bias1: vec![0.1; c] }),
                residual_first: false,
            };
            let layer = bdc_engine::layer::BinaryLayer { weights: weights.clone(), stride: 1, output };
            let sign = bdc_engine::output::SignStep::identity(c);
            let mut real = Tensor::zeros(1, h, w, c);
            let mut next = bdc_engine::PackedTensor::zeros(1, h, w, c);
            let t = Instant::now();
            for _ in 0..n {
                layer.forward_into(isa, &packed, Some(&x), Some(&mut real), Some((&sign, &mut next)));
            }
            println!("{isa}: into reused buffers, real+residual+pack {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
            for (name, res, pk) in [("real", false, false), ("real+residual", true, false), ("real+residual+pack", true, true)] {
                let t = Instant::now();
                for _ in 0..n {
                    let o = layer.forward(isa, &packed, if res { Some(&x) } else { None }, true, if pk { Some(&sign) } else { None });
                    std::hint::black_box(o.real);
                }
                println!("{isa}: {name} {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
            }
        }
    });
}
