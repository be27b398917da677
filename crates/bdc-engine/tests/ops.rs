//! Elementwise ops against f64: the vectorised softplus of the head's MLP, the same bits on
//! every CPU.
mod common;
use bdc_engine::{ops, Tensor};
use common::Rng;

#[test]
fn softplus_matches_f64_to_a_few_ulp() {
    let mut rng = Rng::new(5);
    let mut xs: Vec<f32> = (-2000..=600).map(|i| i as f32 * 0.05).collect();
    xs.extend((0..5000).map(|_| rng.f32() * 40.0 - 20.0));
    xs.extend([0.0, -0.0, 20.0, 20.000002, 19.999998, -88.0, -90.0, -150.0, 1e-8, -1e-8, 88.0, 1e30]);
    let n = xs.len();
    let mut t = Tensor::from_vec(1, 1, 1, n, xs.clone());
    ops::softplus_inplace(&mut t);
    for (&x, &y) in xs.iter().zip(&t.data) {
        let want = if x > 20.0 { x as f64 } else { (x as f64).exp().ln_1p() };
        let err = (y as f64 - want).abs();
        assert!(err <= 4.0 * f32::EPSILON as f64 * want.abs() + 1e-30, "softplus({x}) = {y}, f64 gives {want} (error {err:e})");
    }
}

/// The kernel this CPU runs (AVX-512, or the portable steps built for AVX2 + FMA) gives the
/// bits of the plain portable function, so an AVX2-only CPU's head equals an AVX-512 one's.
#[test]
fn softplus_is_the_same_bits_on_every_path() {
    let mut rng = Rng::new(11);
    let mut xs: Vec<f32> = (-2000..=600).map(|i| i as f32 * 0.05).collect();
    // Odd length: the AVX-512 kernel's tail lanes too.
    xs.extend((0..5003).map(|_| rng.f32() * 60.0 - 30.0));
    xs.extend([-87.9, -88.0, -88.1, -126.9, 20.0, 20.000002, f32::NAN, f32::INFINITY, f32::NEG_INFINITY]);
    let n = xs.len();
    let mut t = Tensor::from_vec(1, 1, 1, n, xs.clone());
    ops::softplus_inplace(&mut t);
    for (&x, &y) in xs.iter().zip(&t.data) {
        let want = ops::softplus_scalar(x);
        assert_eq!(y.to_bits(), want.to_bits(), "softplus({x}): this CPU's kernel gives {y}, the portable steps {want}");
    }
    // The one-slice form (the head applies it per GEMM tile) gives the same bits, on any
    // slice length and offset.
    for (start, len) in [(0, xs.len()), (3, 4097), (5, 7), (100, 1)] {
        let mut part = xs[start..start + len].to_vec();
        ops::softplus_slice(&mut part);
        let t = &t.data[start..start + len];
        assert!(part.iter().zip(t).all(|(a, b)| a.to_bits() == b.to_bits()), "softplus_slice on {len} values from {start}");
    }
}

/// The AVX2 + FMA kernel itself, on any CPU that has those (an AVX-512 CPU runs its own kernel
/// in `softplus_slice`, so this is where the AVX2 one is checked there): the portable bits.
#[test]
fn softplus_avx2_kernel_gives_the_portable_bits() {
    #[cfg(target_arch = "x86_64")]
    {
        if !(std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")) {
            eprintln!("skipped: this CPU has no AVX2 + FMA (the AVX2 softplus kernel cannot run)");
            return;
        }
        let mut rng = Rng::new(23);
        let mut xs: Vec<f32> = (-2000..=600).map(|i| i as f32 * 0.05).collect();
        xs.extend((0..5003).map(|_| rng.f32() * 240.0 - 200.0));
        xs.extend([-87.9, -88.0, -88.1, -126.9, -87.33655, -87.33654, 20.0, 20.000002, 21.0, 1e30, -1e30]);
        xs.extend([f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.0, -0.0, 1e-8, -1e-8, f32::MIN_POSITIVE]);
        for len in [xs.len(), 8, 7, 1] {
            let mut got = xs[..len].to_vec();
            // SAFETY: AVX2 and FMA are present (checked above).
            unsafe { bdc_engine::kernels::avx2::softplus(&mut got) };
            for (&x, &y) in xs.iter().zip(&got) {
                let want = ops::softplus_scalar(x);
                assert_eq!(y.to_bits(), want.to_bits(), "softplus({x}): the AVX2 kernel gives {y}, the portable steps {want}");
            }
        }
    }
}

/// The AVX2 RPReLU of a BDC unit's 1 × 1 tiles (`RPRelu::apply_rows`) and its last step
/// (`kernels::avx2::finish_unit`) on any AVX2 CPU: the portable steps' bits, NaN, ±0 and the
/// infinities included, on whole pixels of 8·k channels and on tails.
#[test]
fn rprelu_rows_and_the_units_last_step_give_the_portable_bits() {
    #[cfg(target_arch = "x86_64")]
    {
        use bdc_engine::output::RPRelu;
        use bdc_engine::Isa;
        if !std::arch::is_x86_feature_detected!("avx2") {
            eprintln!("skipped: this CPU has no AVX2 (the kernels cannot run)");
            return;
        }
        let mut rng = Rng::new(31);
        let special = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 0.0, -0.0, 1e-38, -1e-38, 3e38];
        for c in [8usize, 24, 64] {
            let act = RPRelu { bias0: rng.vec(c), slope: rng.vec(c), bias1: rng.vec(c) };
            let mut x: Vec<f32> = rng.vec(5 * c).iter().map(|v| v * 4.0).collect();
            x[..special.len()].copy_from_slice(&special);
            let mut want = x.clone();
            want.chunks_exact_mut(c).for_each(|px| act.apply(px));
            let mut got = x.clone();
            act.apply_rows(Isa::Avx2, &mut got);
            assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "RPReLU rows, {c} channels");
        }
        for n in [1usize, 7, 8, 9, 31, 64] {
            let (v, id, s) = (rng.vec(n), rng.vec(n), rng.vec(n));
            for weights in [None, Some(&s[..])] {
                let want: Vec<f32> = match weights {
                    Some(s) => v.iter().zip(&id).zip(s).map(|((&v, &i), &s)| v * s + i).collect(),
                    None => v.iter().zip(&id).map(|(&v, &i)| v + i).collect(),
                };
                let mut got = v.clone();
                // SAFETY: AVX2 is present (checked above); `id` and `s` hold `n` values.
                unsafe { bdc_engine::kernels::avx2::finish_unit(&mut got, &id, weights) };
                assert!(got.iter().zip(&want).all(|(a, b)| a.to_bits() == b.to_bits()), "last step, {n} channels");
            }
        }
    }
}

/// Bilinear resize of a channel range, value by value as PyTorch's formula reads (the taps of
/// `ops::bilinear_taps`, `top·(1 − fy) + bottom·fy`): the engine's row-sliced loop gives the
/// same bits, on odd sizes, both corner conventions, up and down.
#[test]
fn bilinear_resize_of_a_channel_range_is_the_formula_value_by_value() {
    let mut rng = Rng::new(12);
    for &(n, h, w, c, c0, c1, ho, wo) in
        &[(1usize, 5usize, 7usize, 6usize, 0usize, 6usize, 10usize, 14usize), (2, 3, 4, 9, 2, 7, 7, 5), (1, 8, 6, 3, 1, 2, 3, 13)]
    {
        let x = Tensor::from_vec(n, h, w, c, rng.vec(n * h * w * c));
        for align in [false, true] {
            let got = ops::resize_bilinear_channels(&x, c0, c1, ho, wo, align);
            assert_eq!(got.shape(), [n, ho, wo, c1 - c0]);
            for b in 0..n {
                for oy in 0..ho {
                    let (y0, y1, fy) = ops::bilinear_taps(oy, ho, h, align);
                    for ox in 0..wo {
                        let (x0, x1, fx) = ops::bilinear_taps(ox, wo, w, align);
                        for ch in c0..c1 {
                            let v = |y: usize, xx: usize| x.data[((b * h + y) * w + xx) * c + ch];
                            let top = v(y0, x0) * (1.0 - fx) + v(y0, x1) * fx;
                            let bot = v(y1, x0) * (1.0 - fx) + v(y1, x1) * fx;
                            let want = top * (1.0 - fy) + bot * fy;
                            let g = got.data[((b * ho + oy) * wo + ox) * (c1 - c0) + ch - c0];
                            assert_eq!(g.to_bits(), want.to_bits(), "{h}x{w}x{c} → {ho}x{wo}, channels {c0}..{c1}, align {align}");
                        }
                    }
                }
            }
        }
    }
}

/// `avg_pool2` (floor mode, `(a + b + c + d) / 4` in PyTorch's order), `concat` and
/// `channels` value by value, on odd sizes (an odd last row and column dropped by the pool).
#[test]
fn pooling_concatenation_and_channel_slices_are_their_formulas() {
    let mut rng = Rng::new(13);
    for &(n, h, w, c) in &[(1usize, 5usize, 7usize, 3usize), (2, 4, 6, 10), (1, 9, 2, 1)] {
        let x = Tensor::from_vec(n, h, w, c, rng.vec(n * h * w * c));
        let at = |b: usize, y: usize, xx: usize, ch: usize| x.data[((b * h + y) * w + xx) * c + ch];
        let p = ops::avg_pool2(&x);
        assert_eq!(p.shape(), [n, h / 2, w / 2, c]);
        for b in 0..n {
            for oy in 0..h / 2 {
                for ox in 0..w / 2 {
                    for ch in 0..c {
                        let want = (at(b, 2 * oy, 2 * ox, ch)
                            + at(b, 2 * oy, 2 * ox + 1, ch)
                            + at(b, 2 * oy + 1, 2 * ox, ch)
                            + at(b, 2 * oy + 1, 2 * ox + 1, ch))
                            / 4.0;
                        assert_eq!(p.data[((b * (h / 2) + oy) * (w / 2) + ox) * c + ch].to_bits(), want.to_bits(), "avg_pool2 {h}x{w}x{c}");
                    }
                }
            }
        }
        let y = Tensor::from_vec(n, h, w, c + 2, rng.vec(n * h * w * (c + 2)));
        let cat = ops::concat(&x, &y);
        assert_eq!(cat.shape(), [n, h, w, 2 * c + 2]);
        for px in 0..n * h * w {
            assert_eq!(&cat.data[px * (2 * c + 2)..][..c], &x.data[px * c..][..c], "concat: the first part");
            assert_eq!(&cat.data[px * (2 * c + 2) + c..][..c + 2], &y.data[px * (c + 2)..][..c + 2], "concat: the second part");
        }
        let part = ops::channels(&y, 1, c + 1);
        assert_eq!(part.shape(), [n, h, w, c]);
        for px in 0..n * h * w {
            assert_eq!(&part.data[px * c..][..c], &y.data[px * (c + 2) + 1..][..c], "channels 1..{}", c + 1);
        }
    }
}

/// `max_pool3s2` (3 × 3, stride 2, padding 1 as −∞) value by value, odd sizes included.
#[test]
fn the_stem_max_pool_is_the_maximum_of_its_window() {
    let mut rng = Rng::new(14);
    for &(n, h, w, c) in &[(1usize, 7usize, 9usize, 5usize), (2, 4, 4, 8), (1, 1, 3, 2)] {
        let x = Tensor::from_vec(n, h, w, c, rng.vec(n * h * w * c));
        let p = ops::max_pool3s2(&x);
        let (ho, wo) = ((h - 1) / 2 + 1, (w - 1) / 2 + 1);
        assert_eq!(p.shape(), [n, ho, wo, c]);
        for b in 0..n {
            for oy in 0..ho {
                for ox in 0..wo {
                    for ch in 0..c {
                        let mut m = f32::NEG_INFINITY;
                        for iy in (2 * oy).saturating_sub(1)..(2 * oy + 2).min(h) {
                            for ix in (2 * ox).saturating_sub(1)..(2 * ox + 2).min(w) {
                                m = m.max(x.data[((b * h + iy) * w + ix) * c + ch]);
                            }
                        }
                        assert_eq!(p.data[((b * ho + oy) * wo + ox) * c + ch], m, "{h}x{w}x{c}, ({oy}, {ox}, {ch})");
                    }
                }
            }
        }
    }
}
