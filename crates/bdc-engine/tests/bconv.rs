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
        // Rows wider than one 32-pixel AMX block, with a partial last block.
        (1, 3, 70, 64, 64, 3, 1),
        (2, 5, 67, 130, 96, 3, 2),
        (1, 2, 33, 64, 32, 1, 1),
    ];
    eprintln!("binary conv paths on this CPU: {:?}", Isa::available());
    for &(n, h, w, ci, co, k, stride) in &cases {
        let x = Tensor::from_vec(n, h, w, ci, rng.vec(n * h * w * ci));
        let ones = vec![1.0; ci];
        let zeros = vec![0.0; ci];
        let packed = bitpack::pack(Isa::Scalar, &x, &ones, &zeros);
        let weights = BinaryConvWeights::from_latent(&rng.vec(co * ci * k * k), co, ci, k);
        let want = bconv::reference(&packed, &weights, stride);
        // The reference itself against floats: Σ sign(x)·sign(w) over in-image taps, the
        // signs taken from the float activations and the latent weights' own signs (the tap
        // order `ky·k + kx`, zero padding after the sign).
        let g = weights.geometry(h, w, stride);
        assert_eq!(want.len(), n * g.ho * g.wo * co);
        let sign = |v: f32| {
            if v > 0.0 {
                1
            } else if v < 0.0 {
                -1
            } else {
                0
            }
        };
        for b in 0..n {
            for oy in 0..g.ho {
                for ox in 0..g.wo {
                    for o in 0..co {
                        let mut sum = 0i32;
                        for ky in 0..k {
                            for kx in 0..k {
                                let (iy, ix) = ((oy * stride + ky) as isize - g.pad as isize, (ox * stride + kx) as isize - g.pad as isize);
                                if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                                    continue;
                                }
                                for i in 0..ci {
                                    let xv = x.data[((b * h + iy as usize) * w + ix as usize) * ci + i];
                                    sum += sign(xv) * weights.sign(o, i, ky * k + kx);
                                }
                            }
                        }
                        assert_eq!(want[((b * g.ho + oy) * g.wo + ox) * co + o], sum, "reference at ({b}, {oy}, {ox}, {o})");
                    }
                }
            }
        }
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

#[test]
fn float_conv_matches_the_direct_reference() {
    use bdc_engine::fconv::{Affine, Epilogue, FloatConv};
    let mut rng = Rng::new(3);
    for &(n, h, w, ci, co, k, stride, pad) in &[
        (1usize, 7usize, 9usize, 3usize, 8usize, 3usize, 1usize, 1usize),
        (2, 8, 5, 16, 20, 3, 2, 1),
        (1, 9, 9, 5, 7, 7, 2, 3),
        (1, 6, 6, 33, 17, 1, 1, 0),
        (1, 7, 7, 12, 6, 1, 2, 0),
        (1, 20, 30, 64, 64, 3, 1, 1),
        (2, 33, 41, 40, 40, 1, 1, 0),
    ] {
        let x = Tensor::from_vec(n, h, w, ci, rng.vec(n * h * w * ci));
        let bn = Affine { scale: rng.vec(co), shift: rng.vec(co) };
        let bias = rng.vec(co);
        let conv = FloatConv::from_oihw(&rng.vec(co * ci * k * k), Some(&bias), Some(&bn), co, ci, k, stride, pad);
        let (ho, wo) = conv.out_size(h, w);
        let residual = rng.vec(n * ho * wo * co);
        // Every path's kernels (the table forces the float GEMM with the path), each within
        // rounding of the direct reference and all bit-identical to one another.
        let mut first: Option<(Isa, Vec<f32>)> = None;
        for isa in Isa::available() {
            let kern = isa.kernels();
            for epi in [Epilogue::default(), Epilogue { residual: Some(&residual), relu: true }, Epilogue { residual: None, relu: true }] {
                let want = conv.reference(&x, epi);
                let got = conv.forward(kern, &x, epi);
                assert_eq!(got.shape(), want.shape());
                let worst = got.data.iter().zip(&want.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
                assert!(worst < 1e-4, "{isa} ({}): conv {n}×{h}×{w}×{ci} → {co} k{k} s{stride}: max diff {worst}", kern.sgemm.name());
                if epi.relu && epi.residual.is_some() {
                    match &first {
                        None => first = Some((isa, got.data.clone())),
                        Some((i0, d0)) => assert!(
                            d0.iter().zip(&got.data).all(|(a, b)| a.to_bits() == b.to_bits()),
                            "{isa} and {i0} give different bits for conv {ci} → {co} k{k}"
                        ),
                    }
                }
            }
            // The in-place form of a channel-keeping 1×1 gives the same bits as `forward`.
            if conv.in_place() {
                let mut y = x.clone();
                conv.forward_in_place(kern, &mut y);
                assert!(y == conv.forward(kern, &x, Epilogue::default()), "{isa}: in-place 1×1 {ci} → {co} differs");
            }
        }
    }
}

#[test]
fn the_fused_layer_matches_its_reference_on_every_isa() {
    use bdc_engine::layer::BinaryLayer;
    use bdc_engine::output::{OutputStep, RPRelu, SignStep};
    let mut rng = Rng::new(11);
    for &(h, w, c, stride) in &[(9usize, 7usize, 70usize, 1usize), (10, 9, 128, 2), (5, 5, 33, 1), (4, 6, 200, 1)] {
        for (residual_first, with_act) in [(false, true), (true, true), (false, false)] {
            let x = Tensor::from_vec(1, h, w, c, rng.vec(h * w * c));
            let packed = bitpack::pack(Isa::Scalar, &x, &rng.vec(c), &rng.vec(c));
            let weights = BinaryConvWeights::from_latent(&rng.vec(c * c * 9), c, c, 3);
            let scale: Vec<f32> = weights.alpha.iter().zip(rng.vec(c)).map(|(a, s)| a * (1.0 + s)).collect();
            let output = OutputStep {
                scale,
                shift: rng.vec(c),
                rprelu: with_act.then(|| RPRelu { bias0: rng.vec(c), slope: rng.vec(c), bias1: rng.vec(c) }),
                residual_first,
            };
            let layer = BinaryLayer { weights, stride, output };
            let g = layer.weights.geometry(h, w, stride);
            let residual = Tensor::from_vec(1, g.ho, g.wo, c, rng.vec(g.ho * g.wo * c));
            let sign = SignStep { scale: rng.vec(c), shift: rng.vec(c) };
            let want = layer.reference(&packed, Some(&residual), Some(&sign));
            // The reference's real output is the output step's formula, value by value, on
            // the reference dots: `α·dot·s + b`, the residual before (or after) the RPReLU.
            let dots = bdc_engine::bconv::reference(&packed, &layer.weights, stride);
            let out = &layer.output;
            for (i, (&got, &dot)) in want.real.as_ref().expect("real").data.iter().zip(&dots).enumerate() {
                let ch = i % c;
                let mut v = dot as f32 * out.scale[ch] + out.shift[ch];
                if residual_first {
                    v += residual.data[i];
                }
                if let Some(a) = &out.rprelu {
                    let t = v + a.bias0[ch];
                    v = (if t > 0.0 { t } else { a.slope[ch] * t }) + a.bias1[ch];
                }
                if !residual_first {
                    v += residual.data[i];
                }
                assert_eq!(got.to_bits(), v.to_bits(), "the output step's formula at value {i}, residual first {residual_first}");
            }
            for isa in Isa::available() {
                let got = layer.forward(isa, &packed, Some(&residual), true, Some(&sign));
                // Same integers, same float ops in the same order: bit-identical.
                assert_eq!(got.real, want.real, "{isa}, {c} channels, residual first {residual_first}");
                assert_eq!(got.packed, want.packed, "{isa}, {c} channels, residual first {residual_first}");
                // Without the real output (only the next unit's signs), the same signs.
                let signs_only = layer.forward(isa, &packed, Some(&residual), false, Some(&sign));
                assert_eq!(signs_only.packed, want.packed, "{isa}");
            }
        }
    }
}

#[test]
fn exactly_zero_weights_contribute_nothing_as_in_the_reference() {
    let mut rng = Rng::new(5);
    let (h, w, ci, co) = (6, 7, 70, 20);
    let x = Tensor::from_vec(1, h, w, ci, rng.vec(h * w * ci));
    let packed = bitpack::pack(Isa::Scalar, &x, &vec![1.0; ci], &vec![0.0; ci]);
    let mut latent = rng.vec(co * ci * 9);
    for idx in [0, 5, 77, 1000, co * ci * 9 - 1] {
        latent[idx] = 0.0;
    }
    let weights = BinaryConvWeights::from_latent(&latent, co, ci, 3);
    assert_eq!(weights.zeros.len(), 5);
    // The reference by hand: Σ sign(x)·sign(w) with sign(0) = 0, in-image taps only.
    let sgn = |v: f32| {
        if v > 0.0 {
            1
        } else if v < 0.0 {
            -1
        } else {
            0
        }
    };
    let mut want = vec![0i32; h * w * co];
    for oy in 0..h {
        for ox in 0..w {
            for o in 0..co {
                let mut dot = 0;
                for ky in 0..3 {
                    for kx in 0..3 {
                        let (iy, ix) = (oy as isize + ky as isize - 1, ox as isize + kx as isize - 1);
                        if iy < 0 || ix < 0 || iy >= h as isize || ix >= w as isize {
                            continue;
                        }
                        for i in 0..ci {
                            let a = if x.data[((iy as usize) * w + ix as usize) * ci + i] < 0.0 { -1 } else { 1 };
                            dot += a * sgn(latent[(o * ci + i) * 9 + ky * 3 + kx]);
                        }
                    }
                }
                want[(oy * w + ox) * co + o] = dot;
            }
        }
    }
    assert_eq!(bconv::reference(&packed, &weights, 1), want);
    for isa in Isa::available() {
        assert_eq!(bconv::dots(isa, &packed, &weights, 1), want, "{isa}");
    }
}
