//! The f32 GEMM kernels (`kernels::sgemm`) against the scalar reference: every output is the
//! same chain of fused multiply-adds in k order from the bias, so the AVX-512 kernel, the
//! portable FMA kernel and the reference must agree bit for bit, on odd row counts (register
//! tile tails), K off the block size, channel counts off the 32-wide panels, with and without
//! the residual and the ReLU.
mod common;
use bdc_engine::kernels::sgemm::{as_uninit, pack, reference, unpack, Gemm, KC, NR};
use bdc_engine::kernels::table::SgemmKernel;
use common::Rng;

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|v| v.to_bits()).collect()
}

#[test]
fn sgemm_kernels_match_the_reference_bit_for_bit() {
    let mut rng = Rng::new(5);
    let shapes = [
        (1usize, 1usize, 1usize),
        (13, 3, 7),
        (14, 17, 32),
        (15, 64, 33),
        (29, KC, 16),
        (30, KC + 1, 17),
        (100, 2 * KC + 37, 70),
        (5, 600, 1),
        (43, 147, 64),
    ];
    for &(rows, k, co) in &shapes {
        for &(with_residual, relu) in &[(false, false), (true, false), (false, true), (true, true)] {
            // A row stride above k, as a sub-matrix would have.
            let lda = k + 3;
            let a = rng.vec(rows * lda);
            let w = rng.vec(k * co);
            let panels = pack(&w, k, co);
            assert_eq!(unpack(&panels, k, co), w, "pack/unpack round trip");
            assert_eq!(panels.len(), co.div_ceil(NR) * k * NR);
            let bias = rng.vec(co);
            let residual = rng.vec(rows * co);
            let g = Gemm { a: &a, lda, rows, k, co, panels: &panels, bias: &bias, residual: with_residual.then_some(&residual[..]), relu };
            let mut want = vec![0.0f32; rows * co];
            reference(&g, &mut want);
            let what = format!("rows {rows} k {k} co {co} residual {with_residual} relu {relu}");
            // Every kernel of the table, at every K block a table uses, bit for bit: each
            // rounds as `fma` in k order (the portable one through `f32::mul_add`). Garbage
            // in C first: the kernels must write every output, never read one unset.
            let mut got = vec![f32::NAN; rows * co];
            g.run(&mut got);
            assert_eq!(bits(&got), bits(&want), "run, {what}");
            for kernel in [SgemmKernel::Portable, SgemmKernel::Avx2Fma, SgemmKernel::Avx512] {
                for kc in [64, 128, 192, KC] {
                    let mut c = vec![f32::NAN; rows * co];
                    g.run_with(kernel, kc, as_uninit(&mut c));
                    assert_eq!(bits(&c), bits(&want), "{} kc {kc}, {what}", kernel.name());
                }
            }
            // And near the f64 sum (the reference is not checking itself), the kernel too.
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= 1e-4 * (1.0 + w.abs()) * (k as f32).sqrt(), "{what}: kernel {g} vs reference {w}");
            }
            for r in 0..rows {
                for o in 0..co {
                    let mut s = bias[o] as f64;
                    for kk in 0..k {
                        s += a[r * lda + kk] as f64 * w[kk * co + o] as f64;
                    }
                    if with_residual {
                        s += residual[r * co + o] as f64;
                    }
                    if relu {
                        s = s.max(0.0);
                    }
                    assert!(
                        (s - want[r * co + o] as f64).abs() <= 1e-4 * (1.0 + s.abs()) * (k as f64).sqrt(),
                        "{what}: f64 {s} vs {}",
                        want[r * co + o]
                    );
                }
            }
        }
    }
}

#[test]
fn weight_rows_walk_the_panels_in_channel_order() {
    let mut rng = Rng::new(9);
    let (k, co) = (5, 70);
    let w = rng.vec(k * co);
    let panels = pack(&w, k, co);
    for kk in 0..k {
        let row: Vec<f32> = bdc_engine::kernels::sgemm::row(&panels, k, co, kk).flatten().copied().collect();
        assert_eq!(row, w[kk * co..(kk + 1) * co]);
    }
}

/// Dilated float convs (the 4D depth net's ASPP: 3×3 with dilation = padding 6, 12, 18, on
/// maps smaller than the dilation) against the direct reference, with and without the epilogue.
#[test]
fn dilated_float_convs_match_the_reference() {
    use bdc_engine::fconv::{Epilogue, FloatConv};
    use bdc_engine::Tensor;
    let mut rng = Rng::new(21);
    for &(n, h, w, ci, co, dil) in
        &[(1usize, 3usize, 11usize, 8usize, 5usize, 6usize), (2, 7, 9, 3, 16, 2), (1, 16, 44, 17, 33, 12), (1, 5, 5, 4, 4, 18)]
    {
        let x = Tensor::from_vec(n, h, w, ci, rng.vec(n * h * w * ci));
        let conv = FloatConv::from_oihw(&rng.vec(co * ci * 9), Some(&rng.vec(co)), None, co, ci, 3, 1, dil).with_dilation(dil);
        assert_eq!(conv.out_size(h, w), (h, w), "padding = dilation keeps the size");
        let residual = rng.vec(n * h * w * co);
        for epi in [Epilogue::default(), Epilogue { residual: Some(&residual), relu: true }] {
            let want = conv.reference(&x, epi);
            let got = conv.forward(bdc_engine::Isa::best().kernels(), &x, epi);
            assert_eq!(got.shape(), want.shape());
            let worst = got.data.iter().zip(&want.data).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
            assert!(worst < 1e-4, "dilation {dil}, {h}×{w}×{ci} → {co}: max diff {worst}");
        }
    }
}

/// An empty reduction is refused before any kernel runs (it once left C unwritten, and the
/// AVX-512 loop counted down from 0 for 2^64 iterations).
#[test]
fn an_empty_reduction_is_refused() {
    let (a, panels, bias) = (vec![1.0f32; 4], Vec::<f32>::new(), vec![0.0f32; 3]);
    let g = Gemm { a: &a, lda: 4, rows: 1, k: 0, co: 3, panels: &panels, bias: &bias, residual: None, relu: false };
    let mut c = vec![0f32; 3];
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| g.run(&mut c)));
    let msg = r.expect_err("k = 0 ran").downcast_ref::<&str>().map(|s| s.to_string()).unwrap_or_default();
    assert!(msg.contains("k = 0"), "{msg}");
}

/// `run_k_block` over K blocks copied out one at a time (as the convs' blocked im2col does)
/// gives `run_with`'s bits on every kernel, with and without the epilogue; a block start off
/// the block grid is refused.
#[test]
fn k_blocks_from_separate_buffers_give_the_same_bits() {
    let mut rng = Rng::new(9);
    for &(rows, k, co, kc) in &[(7usize, 5usize, 3usize, 64usize), (20, 130, 40, 64), (33, 300, 70, 128), (6, 257, 16, KC)] {
        let lda = k + 1;
        let a = rng.vec(rows * lda);
        let w = rng.vec(k * co);
        let panels = pack(&w, k, co);
        let bias = rng.vec(co);
        let residual = rng.vec(rows * co);
        for relu in [false, true] {
            let g = Gemm { a: &a, lda, rows, k, co, panels: &panels, bias: &bias, residual: Some(&residual), relu };
            for kernel in [SgemmKernel::Portable, SgemmKernel::Avx2Fma, SgemmKernel::Avx512] {
                let mut want = vec![f32::NAN; rows * co];
                g.run_with(kernel, kc, as_uninit(&mut want));
                let mut got = vec![f32::NAN; rows * co];
                for k0 in (0..k).step_by(kc) {
                    let kb = kc.min(k - k0);
                    let block: Vec<f32> = (0..rows).flat_map(|r| a[r * lda + k0..r * lda + k0 + kb].iter().copied()).collect();
                    let gb = Gemm { a: &block, lda: kb, ..g };
                    gb.run_k_block(kernel, kc, k0, as_uninit(&mut got));
                }
                assert_eq!(bits(&got), bits(&want), "{} rows {rows} k {k} co {co} kc {kc} relu {relu}", kernel.name());
            }
        }
    }
    let (a, panels, bias) = (vec![0.0f32; 4 * 100], pack(&vec![0.0; 100 * 8], 100, 8), vec![0.0f32; 8]);
    let g = Gemm { a: &a, lda: 100, rows: 4, k: 100, co: 8, panels: &panels, bias: &bias, residual: None, relu: false };
    let mut c = vec![0.0f32; 4 * 8];
    let err = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| g.run_k_block(SgemmKernel::Portable, 64, 32, as_uninit(&mut c))))
        .expect_err("a block start off the grid");
    let msg = err.downcast_ref::<String>().cloned().unwrap_or_default();
    assert!(msg.contains("not a multiple of 64"), "{msg}");
}

/// `forward_then` / `forward_in_place_then` give what a pass over the finished output gives,
/// with each tile's first pixel right (the step below depends on the pixel index), on every
/// path, for a blocked-im2col 3×3 (K = 9·256: a tile overflows half of any L2 we know), a
/// whole-im2col 3×3 and an in-place 1×1.
#[test]
fn a_step_on_each_finished_tile_equals_a_pass_afterwards() {
    use bdc_engine::fconv::{Epilogue, FloatConv};
    use bdc_engine::{Isa, Tensor};
    let mut rng = Rng::new(31);
    for &(h, w, ci, co, k) in &[(9usize, 40usize, 256usize, 24usize, 3usize), (7, 30, 5, 33, 3), (11, 37, 20, 20, 1)] {
        let x = Tensor::from_vec(2, h, w, ci, rng.vec(2 * h * w * ci));
        let conv = FloatConv::from_oihw(&rng.vec(co * ci * k * k), Some(&rng.vec(co)), None, co, ci, k, 1, k / 2);
        let step = |first_pixel: usize, rows: &mut [f32]| {
            for (i, v) in rows.iter_mut().enumerate() {
                let p = first_pixel + i / co;
                *v = if *v > 0.0 { *v } else { 0.25 * *v } + (p % 7) as f32;
            }
        };
        for isa in Isa::available() {
            let kern = isa.kernels();
            let mut want = conv.forward(kern, &x, Epilogue::default());
            step(0, &mut want.data);
            let got = conv.forward_then(kern, &x, Epilogue::default(), &step);
            assert_eq!(bits(&got.data), bits(&want.data), "{isa}: {h}×{w}×{ci} → {co}, k {k}");
            if conv.in_place() {
                let mut y = x.clone();
                conv.forward_in_place_then(kern, &mut y, &step);
                assert_eq!(bits(&y.data), bits(&want.data), "{isa}: in place, {h}×{w}×{ci}");
            }
        }
    }
}

/// A conv whose weights are all 0 or their output channel's ±magnitude (a BDC unit's
/// binary-weight 1×1, spec §1.2) is held as bit planes, unpacks to exactly its weights, and
/// runs bit-identically to the same weights held as f32 panels, on every path, for 1×1s and
/// 3×3s whose channel counts are off the 32-wide panels and the 64-bit words; one weight that
/// is not ±magnitude, or a non-finite one, keeps the panels; the two forms compare equal.
#[test]
fn binary_weight_convs_are_held_as_bit_planes_and_give_the_same_bits() {
    use bdc_engine::fconv::{Epilogue, FloatConv, Weights};
    use bdc_engine::{Isa, Tensor};
    let mut rng = Rng::new(47);
    for &(h, w, ci, co, k) in &[(6usize, 9usize, 256usize, 256usize, 1usize), (5, 7, 37, 45, 1), (4, 6, 19, 70, 3)] {
        let kdim = k * k * ci;
        let mags: Vec<f32> = rng.vec(co).iter().map(|v| v.abs() + 0.01).collect();
        // `[tap][ci][co]`: signs at random, one weight in 13 exactly 0, one channel all 0.
        let folded: Vec<f32> = rng
            .vec(kdim * co)
            .iter()
            .enumerate()
            .map(|(i, &r)| {
                if i % 13 == 5 || i % co == co - 1 {
                    0.0
                } else if r < 0.0 {
                    -mags[i % co]
                } else {
                    mags[i % co]
                }
            })
            .collect();
        let bias = rng.vec(co);
        let signs = FloatConv::new(co, ci, k, 1, k / 2, folded.clone(), bias.clone());
        assert!(matches!(signs.weights(), Weights::Signs { .. }), "{ci} → {co}, k {k}: not held as bit planes");
        assert_eq!(bits(&signs.weight()), bits(&folded), "{ci} → {co}, k {k}: the weights changed");
        let panels = FloatConv::from_weights(co, ci, k, 1, k / 2, Weights::Panels(pack(&folded, kdim, co)), bias.clone());
        let x = Tensor::from_vec(2, h, w, ci, rng.vec(2 * h * w * ci));
        let residual = rng.vec(2 * h * w * co);
        for isa in Isa::available() {
            for epi in [Epilogue::default(), Epilogue { residual: Some(&residual), relu: true }] {
                let (got, want) = (signs.forward(isa.kernels(), &x, epi), panels.forward(isa.kernels(), &x, epi));
                assert_eq!(bits(&got.data), bits(&want.data), "{isa}: {ci} → {co}, k {k}");
            }
        }
        let mut not_binary = folded.clone();
        not_binary[3] *= 1.5;
        assert!(matches!(FloatConv::new(co, ci, k, 1, k / 2, not_binary, bias.clone()).weights(), Weights::Panels(_)));
        // A channel whose only non-zero weight is infinite (or NaN) has no finite magnitude.
        for bad in [f32::INFINITY, f32::NAN] {
            let mut w = vec![0.0f32; kdim * co];
            w[co + 2] = bad;
            assert!(matches!(FloatConv::new(co, ci, k, 1, k / 2, w, bias.clone()).weights(), Weights::Panels(_)), "{bad}");
        }
        assert!(signs == panels, "equal weights held two ways compare equal");
    }
}
