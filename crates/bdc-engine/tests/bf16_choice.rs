//! Which convs `--precision bf16` runs in bf16 on the AVX512-BF16 kernel (`fconv::runs_bf16`,
//! the kernel table's `bf16_min_k` / `bf16_min_winograd_ci`): convs with few K values per
//! output, and 3 × 3s over few channels that f32 runs by Winograd, stay f32 (bit for bit the
//! f32 result); the others round their products to bf16. Its own test binary: the precision
//! and the table are the process's.
mod common;
use bdc_engine::fconv::{Bf16Kernel, Epilogue, FloatConv, Precision};
use bdc_engine::Tensor;
use common::Rng;

#[test]
fn bf16_runs_only_the_convs_it_speeds_up() {
    if !Bf16Kernel::Avx512Bf16.supported() {
        eprintln!("no AVX512-BF16 on this CPU: nothing to choose (the bf16 precision is refused)");
        assert!(Bf16Kernel::Avx512Bf16.set().is_err());
        return;
    }
    let kern = bdc_engine::Isa::best().kernels();
    let (min_k, min_ci) = (kern.blocking.bf16_min_k, kern.blocking.bf16_min_winograd_ci);
    assert!(min_k > 64 && min_ci > 64, "the defaults keep the 64-channel convs in f32: {min_k}, {min_ci}");
    let mut rng = Rng::new(5);
    // (ci, co, k, stride, whether bf16 runs it)
    for &(ci, co, k, stride, bf16) in &[
        (64usize, 48usize, 1usize, 1usize, false), // K = 64
        (300, 40, 1, 1, true),                     // K = 300
        (64, 40, 3, 1, false),                     // K = 576, but Winograd over 64 channels
        (64, 40, 3, 2, true),                      // K = 576, stride 2: im2col either way
        (160, 40, 3, 1, true),                     // Winograd, but 160 channels
    ] {
        let x = Tensor::from_vec(1, 12, 10, ci, rng.vec(12 * 10 * ci));
        let conv = FloatConv::from_oihw(&rng.vec(co * ci * k * k), Some(&rng.vec(co)), None, co, ci, k, stride, k / 2);
        Precision::F32.set().unwrap();
        let f32_out = conv.forward(kern, &x, Epilogue::default());
        Precision::Bf16.set().unwrap();
        Bf16Kernel::Avx512Bf16.set().unwrap();
        let out = conv.forward(kern, &x, Epilogue::default());
        let same = out.data.iter().zip(&f32_out.data).all(|(a, b)| a.to_bits() == b.to_bits());
        assert_eq!(
            !same,
            bf16,
            "{ci} → {co} k{k} s{stride}: expected {} (the table: from K {min_k}, Winograd from {min_ci})",
            if bf16 { "bf16" } else { "the f32 bits" }
        );
        let scale = f32_out.data.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        let worst = out.data.iter().zip(&f32_out.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst <= 0.01 * scale, "{ci} → {co} k{k}: bf16 {worst} from f32 (scale {scale})");
    }
    Precision::F32.set().unwrap();
}
