//! The binary-weight 1 × 1s by table lookup (`sign_lut`): the AVX2 kernel gives the portable
//! reference's bits on random and odd shapes (pixel counts off the eight-pixel block, in place
//! and not), both are within rounding of the exact sums and of the GEMM they replace, every ISA
//! path of `FloatConv` gives the same bits, and the kernel table runs them where it should.
mod common;

use bdc_engine::fconv::{Epilogue, FloatConv};
use bdc_engine::sign_lut::{SignLut, SignLutKernel};
use bdc_engine::{Isa, Tensor};
use common::Rng;

/// `co × ci` signs and per-output magnitudes and biases.
fn signs(rng: &mut Rng, ci: usize, co: usize) -> (Vec<bool>, Vec<f32>, Vec<f32>) {
    let positive: Vec<bool> = (0..ci * co).map(|_| rng.f32() >= 0.0).collect();
    let mags: Vec<f32> = (0..co).map(|_| rng.f32().abs() * 2.0 + 1e-3).collect();
    (positive, mags, rng.vec(co))
}

fn has_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Every output against the f64 sum: within a few roundings of the sum of magnitudes.
/// `sign[o·ci + i]` is the weight's sign: 1, −1 or 0.
fn assert_near_exact(x: &[f32], rows: usize, ci: usize, co: usize, sign: &[f32], mags: &[f32], bias: &[f32], got: &[f32], what: &str) {
    for p in 0..rows {
        for o in 0..co {
            let (mut s, mut scale) = (0.0f64, 0.0f64);
            for i in 0..ci {
                let v = x[p * ci + i] as f64;
                s += sign[o * ci + i] as f64 * v;
                scale += v.abs();
            }
            let want = s * mags[o] as f64 + bias[o] as f64;
            let bound = (ci as f64 + 4.0) * f32::EPSILON as f64 * (scale * mags[o] as f64 + bias[o].abs() as f64) + 1e-30;
            let g = got[p * co + o] as f64;
            assert!((g - want).abs() <= bound, "{what}: pixel {p} output {o}: {g} against {want} (bound {bound:e})");
        }
    }
}

#[test]
fn the_avx2_kernel_gives_the_reference_bits_on_odd_shapes() {
    let kernels: &[SignLutKernel] = if has_avx2() {
        &[SignLutKernel::Portable, SignLutKernel::Avx2]
    } else {
        eprintln!("skipped the AVX2 kernel: this CPU has no AVX2 + FMA (the portable one still runs)");
        &[SignLutKernel::Portable]
    };
    let mut rng = Rng::new(41);
    for &(ci, co, rows) in
        &[(4usize, 8usize, 1usize), (12, 16, 7), (128, 128, 8), (128, 256, 9), (260, 136, 300), (512, 8, 517), (8, 24, 263)]
    {
        let (positive, mags, bias) = signs(&mut rng, ci, co);
        let lut = SignLut::new(ci, co, |i, o| positive[o * ci + i], &mags, &bias).expect("a shape the tables take");
        // Inputs of mixed scales, signed zeros among them.
        let x: Vec<f32> = (0..rows * ci)
            .map(|i| match i % 13 {
                0 => 0.0,
                1 => -0.0,
                2 => rng.f32() * 1e3,
                _ => rng.f32(),
            })
            .collect();
        let want = lut.reference(&x, rows);
        let sign: Vec<f32> = positive.iter().map(|&p| if p { 1.0 } else { -1.0 }).collect();
        assert_near_exact(&x, rows, ci, co, &sign, &mags, &bias, &want, &format!("reference {ci}->{co}"));
        for &kernel in kernels {
            let mut got = vec![f32::NAN; rows * co];
            let firsts = std::sync::Mutex::new(Vec::new());
            lut.forward_then(kernel, &x, rows, &mut got, &|p0, r| firsts.lock().unwrap().push((p0, r.len() / co)));
            let same = want.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{} kernel, {ci} -> {co} on {rows} pixels: not the reference's bits", kernel.name());
            // `then` saw every pixel once, in whole tasks.
            let mut seen = firsts.into_inner().unwrap();
            seen.sort();
            let mut next = 0;
            for (p0, n) in seen {
                assert_eq!(p0, next, "then's tiles leave a gap");
                next += n;
            }
            assert_eq!(next, rows, "then saw every pixel");
            if ci == co {
                let mut inplace = x.clone();
                lut.forward_in_place_then(kernel, &mut inplace, rows, &|_, _| {});
                assert!(inplace.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "{} kernel in place", kernel.name());
            }
        }
    }
}

#[test]
fn shapes_the_tables_do_not_take_are_refused() {
    let mags = vec![1.0f32; 12];
    let bias = vec![0.0f32; 12];
    assert!(SignLut::new(6, 8, |_, _| true, &mags[..8], &bias[..8]).is_none(), "ci not a multiple of 4");
    assert!(SignLut::new(8, 12, |_, _| true, &mags, &bias).is_none(), "co not a multiple of 8");
    assert!(SignLut::new(8, 8, |_, _| true, &mags[..7], &bias[..8]).is_none(), "magnitudes of the wrong length");
}

/// A `FloatConv` of `±α_o` weights (oihw), as the lowering builds a BDC unit's 1 × 1.
fn conv(rng: &mut Rng, ci: usize, co: usize, zero_at: Option<usize>) -> FloatConv {
    let alphas: Vec<f32> = (0..co).map(|_| rng.f32().abs() + 0.05).collect();
    let mut w: Vec<f32> = (0..co * ci).map(|i| if rng.f32() < 0.0 { -alphas[i / ci] } else { alphas[i / ci] }).collect();
    if let Some(z) = zero_at {
        w[z] = 0.0;
    }
    FloatConv::from_oihw(&w, Some(&rng.vec(co)), None, co, ci, 1, 1, 0)
}

#[test]
fn float_convs_of_signs_run_by_lookup_on_every_path_with_the_same_bits() {
    let mut rng = Rng::new(7);
    let paths = Isa::available();
    eprintln!("sign-LUT paths on this CPU: {paths:?}");
    for &(ci, co, h, w) in &[(128usize, 128usize, 9usize, 11usize), (64, 128, 5, 7), (256, 256, 3, 33)] {
        let c = conv(&mut rng, ci, co, None);
        let x = Tensor::from_vec(1, h, w, ci, rng.vec(h * w * ci));
        let gemm = c.forward_im2col(Isa::Scalar.kernels(), &x, Epilogue::default(), &|_, _| {});
        let reference = c.reference(&x, Epilogue::default());
        let mut first: Option<Vec<f32>> = None;
        for &isa in &paths {
            let k = isa.kernels();
            if std::env::var("BDC_ENGINE_SIGN_LUT").is_err() {
                let want = if isa == Isa::Scalar { SignLutKernel::Portable } else { SignLutKernel::Avx2 };
                assert_eq!(k.sign_lut, Some(want), "the kernel table's sign-LUT kernel on {isa}");
                assert!(c.sign_lut_for(k).is_some(), "{isa}: a conv of signs runs by lookup");
            }
            let y = c.forward(k, &x, Epilogue::default());
            for ((&a, &g), &r) in y.data.iter().zip(&gemm.data).zip(&reference.data) {
                assert!((a - r).abs() <= 1e-4 * (1.0 + r.abs()), "{isa}: {a} against the f64 reference {r}");
                assert!((a - g).abs() <= 1e-4 * (1.0 + g.abs()), "{isa}: {a} against the GEMM's {g}");
            }
            if ci == co {
                let mut inplace = x.clone();
                c.forward_in_place_then(k, &mut inplace, &|_, _| {});
                assert!(inplace.data.iter().zip(&y.data).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa}: in place");
            }
            match &first {
                None => first = Some(y.data),
                Some(f) => assert!(f.iter().zip(&y.data).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa} differs from {}", paths[0]),
            }
        }
    }
    // A zero weight (sign(0) = 0 in the authors' binarizer) is not a sign: its output runs by
    // its plain sum, the others by lookup, with the same bits on every path.
    let c = conv(&mut rng, 128, 128, Some(77 * 128 + 5));
    let x = Tensor::from_vec(1, 4, 9, 128, rng.vec(36 * 128));
    let reference = c.reference(&x, Epilogue::default());
    let mut first: Option<Vec<f32>> = None;
    for &isa in &paths {
        let k = isa.kernels();
        if std::env::var("BDC_ENGINE_SIGN_LUT").is_err() {
            assert!(c.sign_lut_for(k).is_some(), "{isa}: a conv with one zero weight runs by lookup");
        }
        let y = c.forward(k, &x, Epilogue::default());
        for (&a, &r) in y.data.iter().zip(&reference.data) {
            assert!((a - r).abs() <= 1e-4 * (1.0 + r.abs()), "{isa}, a zero weight: {a} against the f64 reference {r}");
        }
        let mut inplace = x.clone();
        c.forward_in_place_then(k, &mut inplace, &|_, _| {});
        assert!(inplace.data.iter().zip(&y.data).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa}, a zero weight: in place");
        match &first {
            None => first = Some(y.data),
            Some(f) => assert!(f.iter().zip(&y.data).all(|(a, b)| a.to_bits() == b.to_bits()), "{isa} differs, a zero weight"),
        }
    }
}

#[test]
fn outputs_with_zero_weights_run_by_plain_sums_with_the_reference_bits() {
    let kernels: &[SignLutKernel] = if has_avx2() { &[SignLutKernel::Portable, SignLutKernel::Avx2] } else { &[SignLutKernel::Portable] };
    let mut rng = Rng::new(43);
    // (ci, co, rows, outputs with zeros): one output all zeros, zeros in several outputs and
    // groups, pixel counts off the 8- and 16-pixel blocks.
    for &(ci, co, rows, zeroed) in &[(8usize, 8usize, 5usize, 1usize), (64, 64, 37, 8), (132, 24, 19, 3), (256, 256, 300, 32)] {
        let (positive, mags, bias) = signs(&mut rng, ci, co);
        let mut sign: Vec<f32> = positive.iter().map(|&p| if p { 1.0 } else { -1.0 }).collect();
        for z in 0..zeroed {
            let o = (z * 7 + 3) % co;
            if z == 0 {
                sign[o * ci..(o + 1) * ci].fill(0.0);
            } else {
                for t in 0..1 + z % 5 {
                    sign[o * ci + (t * 13 + z) % ci] = 0.0;
                }
            }
        }
        let lut = SignLut::with_zeros(ci, co, |i, o| sign[o * ci + i] > 0.0, |i, o| sign[o * ci + i] == 0.0, &mags, &bias)
            .expect("one output in eight with zeros is taken");
        let x: Vec<f32> = (0..rows * ci).map(|i| if i % 11 == 0 { rng.f32() * 1e3 } else { rng.f32() }).collect();
        let want = lut.reference(&x, rows);
        assert_near_exact(&x, rows, ci, co, &sign, &mags, &bias, &want, &format!("reference {ci}->{co}, {zeroed} outputs with zeros"));
        for &kernel in kernels {
            let mut got = vec![f32::NAN; rows * co];
            lut.forward_then(kernel, &x, rows, &mut got, &|_, _| {});
            assert!(want.iter().zip(&got).all(|(a, b)| a.to_bits() == b.to_bits()), "{} kernel, {ci} -> {co} with zeros", kernel.name());
            if ci == co {
                let mut inplace = x.clone();
                lut.forward_in_place_then(kernel, &mut inplace, rows, &|_, _| {});
                assert!(
                    inplace.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{} kernel in place, with zeros",
                    kernel.name()
                );
            }
        }
    }
    // More than one output in eight with zeros: the tables refuse it (the GEMM is faster).
    let (positive, mags, bias) = signs(&mut rng, 16, 16);
    assert!(SignLut::with_zeros(16, 16, |i, o| positive[o * 16 + i], |i, o| i == 0 && o < 3, &mags, &bias).is_none());
    assert!(SignLut::with_zeros(16, 16, |i, o| positive[o * 16 + i], |i, o| i == 0 && o < 2, &mags, &bias).is_some());
}
