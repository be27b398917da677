//! The bf16 float path (AMX-BF16 products, f32 accumulation) against the f64 direct reference,
//! within bf16's rounding: its own test binary, because the precision is process-wide.
mod common;
use bdc_engine::fconv::{Affine, Epilogue, FloatConv, Precision};
use bdc_engine::Tensor;
use common::Rng;

#[test]
fn bf16_convs_match_the_reference_within_bf16_rounding() {
    if Precision::Bf16.set().is_err() {
        eprintln!("no AMX-BF16 on this CPU: the bf16 path is refused, as it must be");
        assert!(!Precision::Bf16.supported());
        return;
    }
    let mut rng = Rng::new(11);
    for &(n, h, w, ci, co, k, stride, pad) in &[
        (1usize, 7usize, 9usize, 3usize, 8usize, 3usize, 1usize, 1usize),
        (2, 8, 5, 16, 20, 3, 2, 1),
        (1, 9, 9, 5, 7, 7, 2, 3),
        (1, 6, 6, 33, 17, 1, 1, 0),
        (1, 7, 7, 12, 6, 1, 2, 0),
        (1, 20, 30, 64, 64, 3, 1, 1),
        (2, 33, 41, 40, 40, 1, 1, 0),
        (1, 5, 70, 96, 70, 3, 1, 1),
    ] {
        let x = Tensor::from_vec(n, h, w, ci, rng.vec(n * h * w * ci));
        let bn = Affine { scale: rng.vec(co), shift: rng.vec(co) };
        let conv = FloatConv::from_oihw(&rng.vec(co * ci * k * k), Some(&rng.vec(co)), Some(&bn), co, ci, k, stride, pad);
        let (ho, wo) = conv.out_size(h, w);
        let residual = rng.vec(n * ho * wo * co);
        for epi in [Epilogue::default(), Epilogue { residual: Some(&residual), relu: true }] {
            let want = conv.reference(&x, epi);
            let got = conv.forward(&x, epi);
            assert_eq!(got.shape(), want.shape());
            // Two bf16 roundings per product (8 significant bits each): measured 1.6–2.8e-3 of
            // the largest output on these shapes.
            let scale = want.data.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            let worst = got.data.iter().zip(&want.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst <= 0.01 * scale, "bf16 conv {n}×{h}×{w}×{ci} → {co} k{k} s{stride}: max diff {worst} (scale {scale})");
            assert!(worst > 0.0 || ci * k * k < 4, "bf16 must round somewhere: is the bf16 path running?");
        }
        if conv.in_place() {
            let mut y = x.clone();
            conv.forward_in_place(&mut y);
            assert!(y == conv.forward(&x, Epilogue::default()));
        }
    }
    Precision::F32.set().unwrap();
}
