//! The pair shapes of spec §1.3 on BDC units, whose units write straight into the pair's
//! output (`unit::UnitSink`) and read their channel half in place (`unit::ChannelView`),
//! against the plain composition: each unit's own `forward` on a copied half, then
//! `ops::concat` / `ops::add_scaled_into`. Same bits, on every ISA path this CPU has, odd
//! sizes and channel counts included; and the channel-slice sign packing against the
//! one-bit-at-a-time reference.
mod common;

use bdc_engine::bconv::BinaryConvWeights;
use bdc_engine::bitpack;
use bdc_engine::fconv::{Affine, FloatConv};
use bdc_engine::layer::BinaryLayer;
use bdc_engine::net::{BinModule, Pair, PairShape};
use bdc_engine::ops;
use bdc_engine::output::{OutputStep, RPRelu, SignStep};
use bdc_engine::unit::{BdcUnit, ChannelWeightBranch, RealBinaryStage};
use bdc_engine::{Isa, Tensor};
use common::Rng;

fn rprelu(rng: &mut Rng, c: usize) -> RPRelu {
    RPRelu { bias0: rng.vec(c), slope: rng.vec(c), bias1: rng.vec(c) }
}

/// A V3-like BDC unit `c → c`: sign, binary 3 × 3, a binary-weight 1 × 1 on real values,
/// the SE branch when `branch`, the identity (BN'd when `bn`).
fn unit(rng: &mut Rng, c: usize, branch: bool, bn: bool) -> BdcUnit {
    let latent = rng.vec(c * c * 9);
    let first = BinaryLayer {
        weights: BinaryConvWeights::from_latent(&latent, c, c, 3),
        stride: 1,
        output: OutputStep { scale: rng.vec(c), shift: rng.vec(c), rprelu: Some(rprelu(rng, c)), residual_first: false },
    };
    let ones = |rng: &mut Rng| -> Vec<f32> {
        let alpha = rng.f32().abs() + 0.1;
        (0..c * c).map(|_| if rng.f32() < 0.0 { -alpha } else { alpha }).collect()
    };
    let rest = vec![RealBinaryStage { conv: FloatConv::from_oihw(&ones(rng), None, None, c, c, 1, 1, 0), rprelu: rprelu(rng, c) }];
    let branch = branch.then(|| ChannelWeightBranch {
        convs: vec![
            FloatConv::from_oihw(&ones(rng), None, None, c, c, 1, 1, 0),
            FloatConv::from_oihw(&ones(rng), None, None, c, c, 1, 1, 0),
        ],
        acts: vec![rprelu(rng, c)],
        channels: c,
    });
    let identity_bn = bn.then(|| Affine { scale: rng.vec(c), shift: rng.vec(c) });
    BdcUnit { ci: c, co: c, stride: 1, sign: SignStep { scale: rng.vec(c), shift: rng.vec(c) }, first, rest, branch, identity_bn }
}

/// Every path this CPU runs (`tests/isa.rs` asserts the list matches CPUID), printed so a
/// run on a CPU without AVX-512 or AMX says which paths it left out.
fn paths() -> Vec<Isa> {
    let p = Isa::available();
    eprintln!("pair paths on this CPU: {p:?}");
    p
}

/// What the pair computes, written as the plain composition of its units' own results.
fn composed(isa: Isa, shape: PairShape, u1: &BdcUnit, u2: &BdcUnit, x: &Tensor) -> Tensor {
    let half = x.c / 2;
    match shape {
        PairShape::Up => {
            let a = ops::resize_bilinear(&ops::channels(x, 0, half), 2 * x.h, 2 * x.w, false);
            let b = ops::resize_bilinear(&ops::channels(x, half, x.c), 2 * x.h, 2 * x.w, false);
            ops::concat(&u1.forward(isa, &a), &u2.forward(isa, &b))
        }
        PairShape::FusionDecrease => {
            ops::add_scaled_into(u1.forward(isa, &ops::channels(x, 0, half)), &u2.forward(isa, &ops::channels(x, half, x.c)), 0.5)
        }
        PairShape::Down => {
            let y = ops::avg_pool2(x);
            ops::concat(&u1.forward(isa, &y), &u2.forward(isa, &y))
        }
        PairShape::FusionIncrease => ops::concat(&u1.forward(isa, x), &u2.forward(isa, x)),
        PairShape::DownConstant => {
            let y = ops::avg_pool2(x);
            ops::add_scaled_into(u1.forward(isa, &y), &u2.forward(isa, &y), 1.0)
        }
    }
}

#[test]
fn pairs_of_bdc_units_write_what_concatenating_or_averaging_their_results_gives() {
    let mut rng = Rng::new(24);
    let shapes = [PairShape::Up, PairShape::FusionDecrease, PairShape::Down, PairShape::FusionIncrease, PairShape::DownConstant];
    for (case, &(c, h, w)) in [(8usize, 5usize, 7usize), (70, 4, 3), (128, 3, 6)].iter().enumerate() {
        for &shape in &shapes {
            for (branch, bn) in [(true, false), (false, false), (true, true)] {
                let uc = match shape {
                    PairShape::Up | PairShape::FusionDecrease => c / 2,
                    _ => c,
                };
                let (u1, u2) = (unit(&mut rng, uc, branch, bn), unit(&mut rng, uc, branch, bn));
                let x = Tensor::from_vec(2, h, w, c, rng.vec(2 * h * w * c));
                let pair = Pair { shape, biconv_1: Box::new(BinModule::Unit(u1.clone())), biconv_2: Box::new(BinModule::Unit(u2.clone())) };
                for isa in paths() {
                    let want = composed(isa, shape, &u1, &u2, &x);
                    let got = pair.forward(isa, &x);
                    let owned = pair.forward_owned(isa, x.clone());
                    let what = format!("case {case}, {shape:?}, branch {branch}, bn {bn}, {isa:?}");
                    assert_eq!(got.shape(), want.shape(), "{what}: shape");
                    assert!(got.data.iter().zip(&want.data).all(|(a, b)| a.to_bits() == b.to_bits()), "{what}: values differ");
                    assert_eq!(owned, got, "{what}: forward_owned differs from forward");
                }
            }
        }
    }
}

#[test]
fn a_channel_slice_packs_like_the_copied_slice_on_every_path() {
    let mut rng = Rng::new(7);
    for &(c, c0, len, pixels) in &[(8usize, 3usize, 5usize, 9usize), (200, 64, 70, 1031), (256, 128, 128, 600), (130, 1, 129, 3)] {
        let x = Tensor::from_vec(1, 1, pixels, c, rng.vec(pixels * c));
        let (scale, shift) = (rng.vec(len), rng.vec(len));
        let copy = ops::channels(&x, c0, c0 + len);
        let mut want = vec![0u64; pixels * len.div_ceil(64)];
        bitpack::pack_reference(&copy.data, len, &scale, &shift, &mut want);
        for isa in paths() {
            let got = bitpack::pack_channels(isa, &x, c0, len, &scale, &shift);
            assert_eq!(got.data, want, "channels {c0}..{} of {c}, {pixels} pixels, {isa:?}", c0 + len);
            assert_eq!([got.n, got.h, got.w, got.c], [1, 1, pixels, len]);
        }
    }
}

/// A unit's steps one after another, each over the whole activation: the sign, the first
/// conv, its 1 × 1 in place with the RPReLU on each tile, the branch weights, `v·s + x`.
fn unit_by_passes(isa: Isa, u: &BdcUnit, x: &Tensor) -> Tensor {
    let packed = bitpack::pack(isa, x, &u.sign.scale, &u.sign.shift);
    let mut h = u.first.forward(isa, &packed, None, true, None).real.expect("real output");
    for stage in &u.rest {
        stage.conv.forward_in_place_then(isa.kernels(), &mut h, &|_, r| stage.rprelu.apply_rows(isa, r));
    }
    let c = u.co;
    let weights = u.branch.as_ref().map(|br| br.weights_of_images(&ops::global_avg_pool(&h), h.n));
    let hw = h.h * h.w;
    for (p, (v, i)) in h.data.chunks_exact_mut(c).zip(x.data.chunks_exact(c)).enumerate() {
        match &weights {
            Some(s) => v.iter_mut().zip(i).zip(&s[(p / hw) * c..][..c]).for_each(|((v, &i), &s)| *v = *v * s + i),
            None => v.iter_mut().zip(i).for_each(|(v, &i)| *v += i),
        }
    }
    h
}

#[test]
fn a_unit_with_its_1x1_run_on_each_row_of_its_first_conv_gives_the_bits_of_its_passes() {
    let mut rng = Rng::new(25);
    for &(c, n, h, w) in &[(8usize, 1usize, 5usize, 7usize), (64, 2, 9, 13), (128, 1, 17, 3), (256, 1, 6, 40)] {
        for branch in [true, false] {
            let u = unit(&mut rng, c, branch, false);
            let x = Tensor::from_vec(n, h, w, c, rng.vec(n * h * w * c));
            for isa in paths() {
                assert!(
                    u.rest[0].conv.sign_lut_for(isa.kernels()).is_some() || std::env::var("BDC_ENGINE_SIGN_LUT").is_ok(),
                    "{isa}: the unit's 1 × 1 runs by lookup, so the fused path is the one tested"
                );
                let want = unit_by_passes(isa, &u, &x);
                let got = u.forward(isa, &x);
                assert_eq!(got.shape(), want.shape());
                let what = format!("{c} channels, {n}×{h}×{w}, branch {branch}, {isa:?}");
                assert!(got.data.iter().zip(&want.data).all(|(a, b)| a.to_bits() == b.to_bits()), "{what}: values differ");
            }
        }
    }
}
