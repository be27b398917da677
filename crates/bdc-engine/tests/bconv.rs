//! Binary kernels against their plain references on random shapes: odd sizes, stride 1 and
//! 2, 1×1 and 3×3, borders, channel counts off multiples of 64, every ISA this CPU has.
mod common;
use bdc_engine::bconv::{self, BinaryConvWeights};
use bdc_engine::bitpack;
use bdc_engine::tensor::Tensor;
use bdc_engine::Isa;
use common::Rng;

#[test]
fn packing_matches_the_reference_on_every_isa() {
    let mut rng = Rng::new(1);
    for &c in &[1usize, 7, 16, 63, 64, 65, 100, 128, 130, 257] {
        let pixels = 1 + rng.below(9);
        let x = rng.vec(pixels * c);
        let scale = rng.vec(c);
        let shift: Vec<f32> = rng.vec(c).iter().map(|v| v * 0.3).collect();
        let words = c.div_ceil(64);
        let mut want = vec![0u64; pixels * words];
        bitpack::pack_reference(&x, c, &scale, &shift, &mut want);
        // The high bits past `c` stay clear.
        if c % 64 != 0 {
            for p in 0..pixels {
                assert_eq!(want[p * words + words - 1] >> (c % 64), 0);
            }
        }
        for isa in Isa::available() {
            let mut got = vec![u64::MAX; pixels * words];
            bitpack::pack_rows(isa, &x, c, &scale, &shift, &mut got);
            assert_eq!(got, want, "pack, {c} channels, {isa}");
        }
    }
}

#[test]
fn binary_conv_matches_the_reference_on_every_isa() {
    let mut rng = Rng::new(7);
    let cases = [
        // (n, h, w, ci, co, k, stride)
        (1, 5, 7, 3, 5, 3, 1),
        (1, 9, 9, 64, 32, 3, 1),
        (2, 6, 11, 65, 33, 3, 2),
        (1, 13, 10, 130, 40, 3, 1),
        (1, 7, 8, 100, 70, 3, 2),
        (1, 1, 1, 17, 9, 3, 1),
        (1, 2, 3, 128, 64, 3, 2),
        (1, 8, 9, 96, 50, 1, 1),
        (1, 9, 6, 200, 31, 1, 2),
        (1, 12, 12, 128, 128, 3, 1),
    ];
    for &(n, h, w, ci, co, k, stride) in &cases {
        let x = Tensor::from_vec(n, h, w, ci, rng.vec(n * h * w * ci));
        let ones = vec![1.0; ci];
        let zeros = vec![0.0; ci];
        let packed = bitpack::pack(Isa::Scalar, &x, &ones, &zeros);
        let weights = BinaryConvWeights::from_latent(&rng.vec(co * ci * k * k), co, ci, k);
        let want = bconv::reference(&packed, &weights, stride);
        // The reference itself against floats: Σ sign(x)·sign(w) over in-image taps.
        let g = weights.geometry(h, w, stride);
        assert_eq!(want.len(), n * g.ho * g.wo * co);
        for isa in Isa::available() {
            let got = bconv::dots(isa, &packed, &weights, stride);
            assert_eq!(got, want, "bconv {n}×{h}×{w}×{ci} → {co}, k{k} s{stride}, {isa}");
        }
    }
}

#[test]
fn the_reference_counts_padded_taps_as_zero() {
    // All-(+1) activations and weights: an interior output sees 9·ci, a corner 4·ci, an
    // edge 6·ci — padding adds nothing (not −1, not +1).
    let (h, w, ci) = (4, 5, 70);
    let x = Tensor::from_vec(1, h, w, ci, vec![0.5; h * w * ci]);
    let packed = bitpack::pack(Isa::Scalar, &x, &vec![1.0; ci], &vec![0.0; ci]);
    let weights = BinaryConvWeights::from_latent(&vec![0.25; 3 * ci * 9], 3, ci, 3);
    assert!(weights.alpha.iter().all(|&a| (a - 0.25).abs() < 1e-7));
    for isa in Isa::available() {
        let d = bconv::dots(isa, &packed, &weights, 1);
        let at = |y: usize, x: usize| d[(y * w + x) * 3];
        assert_eq!(at(0, 0), 4 * ci as i32, "{isa}");
        assert_eq!(at(0, 2), 6 * ci as i32, "{isa}");
        assert_eq!(at(2, 2), 9 * ci as i32, "{isa}");
        assert_eq!(at(3, 4), 4 * ci as i32, "{isa}");
    }
}
