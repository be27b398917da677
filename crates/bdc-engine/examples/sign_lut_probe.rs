//! The binary-weight 1 × 1s of a BDC unit by table lookup (`sign_lut`) against their GEMM, on
//! the BEV neck's shapes, side by side (best of five, all threads):
//! `cargo run --release -p bdc-engine --example sign_lut_probe`
use bdc_engine::fconv::{Epilogue, FloatConv};
use bdc_engine::{Isa, Tensor};
use std::time::Instant;

fn best_of(n: usize, mut f: impl FnMut()) -> f64 {
    (0..n)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let k = Isa::current().kernels();
    println!("{}\n{}", k.cpu.describe(), k.describe());
    for &(ci, co, h, w) in &[(128usize, 128usize, 100usize, 100usize), (256, 256, 200, 200), (512, 512, 100, 100), (256, 512, 100, 100)] {
        let alphas: Vec<f32> = (0..co).map(|o| 0.1 + (o % 7) as f32 * 0.01).collect();
        let wts: Vec<f32> =
            (0..co * ci).map(|i| if (i * 2654435761usize) >> 7 & 1 == 0 { alphas[i / ci] } else { -alphas[i / ci] }).collect();
        let conv = FloatConv::from_oihw(&wts, Some(&vec![0.01; co]), None, co, ci, 1, 1, 0);
        let x = Tensor::from_vec(1, h, w, ci, (0..h * w * ci).map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0).collect());
        assert!(conv.sign_lut_for(k).is_some(), "the table runs lookups on this path");
        let macs = (h * w * ci * co) as f64;
        let lut = best_of(5, || drop(conv.forward(k, &x, Epilogue::default())));
        let gemm = best_of(5, || drop(conv.forward_im2col(k, &x, Epilogue::default(), &|_, _| {})));
        println!(
            "{ci} -> {co} at {h} x {w}: lookups {:.2} ms ({:.1} G MAC/s), GEMM {:.2} ms ({:.1} G MAC/s): {:.2}x",
            lut * 1e3,
            macs / lut / 1e9,
            gemm * 1e3,
            macs / gemm / 1e9,
            gemm / lut
        );
    }
}
