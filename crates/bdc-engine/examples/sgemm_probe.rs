//! The f32 GEMM alone (one thread): GMAC/s of `kernels::sgemm` on ResNet-like shapes.
//! `cargo run --release -p bdc-engine --example sgemm_probe [convs] [bf16]`
use bdc_engine::kernels::sgemm::{pack, Gemm};
use bdc_engine::kernels::table::SgemmKernel;
use std::time::Instant;

fn main() {
    let convs_only = std::env::args().any(|a| a == "convs");
    // `bf16`: the convs in bf16 (products in bf16, f32 sums), as `--precision bf16` runs them.
    if std::env::args().any(|a| a == "bf16") {
        bdc_engine::fconv::Precision::Bf16.set().expect("bf16 on this CPU");
    }
    for &(rows, k, co) in &[
        (356usize, 64usize, 64usize),
        (252usize, 147usize, 64usize),
        (252, 576, 64),
        (252, 64, 256),
        (252, 1152, 128),
        (252, 2304, 256),
        (176, 4608, 512),
    ] {
        let a: Vec<f32> = (0..rows * k).map(|i| ((i * 7919) % 1000) as f32 * 1e-3 - 0.5).collect();
        let w: Vec<f32> = (0..k * co).map(|i| ((i * 104729) % 1000) as f32 * 1e-3 - 0.5).collect();
        let panels = pack(&w, k, co);
        let bias = vec![0.1f32; co];
        let mut c = vec![0.0f32; rows * co];
        if convs_only {
            break;
        }
        let g = Gemm { a: &a, lda: k, rows, k, co, panels: &panels, bias: &bias, residual: None, relu: true };
        // The table's kernel for the path in use, beside the portable loops (the AVX2 path's
        // kernel before its register tile): same bits, side by side.
        let table = bdc_engine::Isa::current().kernels();
        // `BDC_KC=…` tries another K block than the table's (to tune a new CPU class).
        let kc: usize = std::env::var("BDC_KC").ok().and_then(|v| v.parse().ok()).unwrap_or(table.blocking.f32_kc);
        let mut line = format!("rows {rows} k {k} co {co}:");
        for kernel in [table.sgemm, SgemmKernel::Portable] {
            let c = bdc_engine::kernels::sgemm::as_uninit(&mut c);
            g.run_with(kernel, kc, c);
            let t = Instant::now();
            let mut n = 0;
            while t.elapsed().as_secs_f64() < 0.5 {
                g.run_with(kernel, kc, c);
                n += 1;
            }
            let s = t.elapsed().as_secs_f64() / n as f64;
            line += &format!(" {} {:.1} GMAC/s", kernel.name(), (rows * k * co) as f64 / s / 1e9);
        }
        println!("{line}");
    }
    let shapes = [
        (3usize, 256usize, 704usize, 64usize, 7usize, 2usize),
        (64, 64, 176, 64, 3, 1),
        (64, 64, 176, 256, 1, 1),
        (256, 16, 44, 256, 3, 1),
        (512, 8, 22, 512, 3, 1),
        (512, 48, 22, 512, 3, 1),
        (128, 64, 176, 128, 3, 2),
        (1024, 16, 44, 256, 1, 1),
        (256, 16, 44, 1024, 1, 1),
    ];
    let only: Option<usize> = std::env::args().nth(2).and_then(|s| s.parse().ok());
    for &(c, h, w, co, k, s) in shapes.iter().enumerate().filter(|(i, _)| only.is_none_or(|o| o == *i)).map(|(_, s)| s) {
        // Weights of many magnitudes (equal ones would be held as bit planes).
        let weight: Vec<f32> = (0..co * c * k * k).map(|i| (i % 13) as f32 * 0.01 - 0.06).collect();
        let conv = bdc_engine::fconv::FloatConv::from_oihw(&weight, None, None, co, c, k, s, k / 2);
        let x = bdc_engine::Tensor::from_vec(1, h, w, c, (0..h * w * c).map(|i| (i % 97) as f32 * 0.01).collect());
        let (ho, wo) = conv.out_size(h, w);
        let macs = (ho * wo * co * c * k * k) as f64;
        let t = Instant::now();
        let mut n = 0;
        while t.elapsed().as_secs_f64() < 1.0 {
            let _ = conv.forward(bdc_engine::Isa::current().kernels(), &x, bdc_engine::fconv::Epilogue { residual: None, relu: true });
            n += 1;
        }
        let secs = t.elapsed().as_secs_f64() / n as f64;
        println!("conv {c}x{h}x{w} -> {co} k{k}s{s}: {:.2} ms, {:.1} GMAC/s", secs * 1e3, macs / secs / 1e9);
    }
}
