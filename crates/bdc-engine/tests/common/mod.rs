//! A small deterministic generator for the kernel tests (no dependency).
#![allow(dead_code)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    pub fn next_u64(&mut self) -> u64 {
        let mut x = self.0;
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        self.0 = x;
        x
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    /// Uniform in [-1, 1).
    pub fn f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0
    }
    pub fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.f32()).collect()
    }
}

/// The bf16 convs (whichever bf16 kernel is selected) against the f64 direct reference on
/// shapes with odd sizes, both strides, 1×1 / 3×3 / 7×7, with and without the epilogue.
pub fn check_bf16_convs() {
    use bdc_engine::fconv::{Affine, Epilogue, FloatConv};
    use bdc_engine::Tensor;
    let mut rng = Rng::new(11);
    let kern = bdc_engine::Isa::best().kernels();
    assert!(kern.bf16, "bf16 is set, so the best path must run it");
    for &(n, h, w, ci, co, k, stride, pad) in &[
        (1usize, 7usize, 9usize, 3usize, 8usize, 3usize, 1usize, 1usize),
        (2, 8, 5, 16, 20, 3, 2, 1),
        (1, 9, 9, 5, 7, 7, 2, 3),
        (1, 6, 6, 33, 17, 1, 1, 0),
        (1, 7, 7, 12, 6, 1, 2, 0),
        (1, 20, 30, 64, 64, 3, 1, 1),
        (2, 33, 41, 40, 40, 1, 1, 0),
        (1, 5, 70, 96, 70, 3, 1, 1),
        (1, 30, 17, 300, 45, 3, 1, 1),
    ] {
        let x = Tensor::from_vec(n, h, w, ci, rng.vec(n * h * w * ci));
        let bn = Affine { scale: rng.vec(co), shift: rng.vec(co) };
        let conv = FloatConv::from_oihw(&rng.vec(co * ci * k * k), Some(&rng.vec(co)), Some(&bn), co, ci, k, stride, pad);
        let (ho, wo) = conv.out_size(h, w);
        let residual = rng.vec(n * ho * wo * co);
        for epi in [Epilogue::default(), Epilogue { residual: Some(&residual), relu: true }] {
            let want = conv.reference(&x, epi);
            let got = conv.forward(kern, &x, epi);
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
            conv.forward_in_place(kern, &mut y);
            assert!(y == conv.forward(kern, &x, Epilogue::default()));
        }
    }
}
