//! ResNet-50's convs at one 256 × 704 camera, each timed alone through `FloatConv::forward`
//! (im2col, GEMM, epilogue), with its share of the network's time: which conv shapes lose
//! the GEMM's efficiency in place. `cargo run --release -p bdc-engine --example resnet_probe`
//! (`RAYON_NUM_THREADS=2` for the benchmark's setting).
use bdc_engine::fconv::{Epilogue, FloatConv};
use bdc_engine::Tensor;
use std::time::Instant;

fn main() {
    // (ci, h, w, co, k, stride, count in the network)
    let convs: [(usize, usize, usize, usize, usize, usize, usize); 23] = [
        (3, 256, 704, 64, 7, 2, 1),
        (64, 64, 176, 64, 1, 1, 1),
        (256, 64, 176, 64, 1, 1, 2),
        (64, 64, 176, 64, 3, 1, 3),
        (64, 64, 176, 256, 1, 1, 4),
        (256, 64, 176, 128, 1, 1, 1),
        (128, 64, 176, 128, 3, 2, 1),
        (512, 32, 88, 128, 1, 1, 3),
        (128, 32, 88, 128, 3, 1, 3),
        (128, 32, 88, 512, 1, 1, 4),
        (256, 64, 176, 512, 1, 2, 1),
        (512, 32, 88, 256, 1, 1, 1),
        (256, 32, 88, 256, 3, 2, 1),
        (1024, 16, 44, 256, 1, 1, 5),
        (256, 16, 44, 256, 3, 1, 5),
        (256, 16, 44, 1024, 1, 1, 6),
        (512, 32, 88, 1024, 1, 2, 1),
        (1024, 16, 44, 512, 1, 1, 1),
        (512, 16, 44, 512, 3, 2, 1),
        (2048, 8, 22, 512, 1, 1, 2),
        (512, 8, 22, 512, 3, 1, 2),
        (512, 8, 22, 2048, 1, 1, 3),
        (1024, 16, 44, 2048, 1, 2, 1),
    ];
    let kern = bdc_engine::Isa::current().kernels();
    let (mut total_s, mut total_macs) = (0.0, 0.0);
    let mut rows = Vec::new();
    for &(ci, h, w, co, k, s, count) in &convs {
        let weight: Vec<f32> = (0..co * ci * k * k).map(|i| (i % 13) as f32 * 0.01 - 0.06).collect();
        let conv = FloatConv::from_oihw(&weight, Some(&vec![0.1; co]), None, co, ci, k, s, k / 2);
        let x = Tensor::from_vec(1, h, w, ci, (0..h * w * ci).map(|i| (i % 97) as f32 * 0.01).collect());
        let (ho, wo) = conv.out_size(h, w);
        let macs = (ho * wo * co * ci * k * k) as f64;
        let _ = conv.forward(kern, &x, Epilogue { residual: None, relu: true });
        let mut best = f64::INFINITY;
        for _ in 0..5 {
            let t = Instant::now();
            let _ = conv.forward(kern, &x, Epilogue { residual: None, relu: true });
            best = best.min(t.elapsed().as_secs_f64());
        }
        total_s += best * count as f64;
        total_macs += macs * count as f64;
        rows.push((format!("{ci}x{h}x{w} -> {co} k{k}s{s} ×{count}"), best, macs / best / 1e9, best * count as f64));
    }
    for (name, s, g, t) in &rows {
        println!("{name:32} {:7.2} ms {:5.1} GMAC/s  {:4.1} % of the convs", s * 1e3, g, 100.0 * t / total_s);
    }
    println!("all convs: {:.1} ms, {:.2} G MACs, {:.1} GMAC/s", total_s * 1e3, total_macs / 1e9, total_macs / total_s / 1e9);
}
