//! The AVX512-BF16 bf16 kernel (what a CPU with `VDPBF16PS` but no AMX runs): the GEMM against
//! its bit-exact reference, and the convs through it against the f64 reference. Its own test
//! binary, because the bf16 kernel choice is process-wide.
mod common;
use bdc_engine::fconv::{Bf16Kernel, Precision};
use common::Rng;

#[test]
fn avx512_bf16_kernel_matches_its_reference_and_the_convs_stay_within_bf16_rounding() {
    // Every conv through the bf16 kernels, small ones included (the table keeps convs with
    // few K values in f32 by default: `tests/bf16_choice.rs`); before the table is built.
    std::env::set_var("BDC_ENGINE_BF16_MIN_K", "0");
    if !Bf16Kernel::Avx512Bf16.supported() {
        eprintln!("no AVX512-BF16 on this CPU: the kernel is refused, as it must be");
        assert!(Bf16Kernel::Avx512Bf16.set().is_err());
        return;
    }
    #[cfg(target_arch = "x86_64")]
    {
        use bdc_engine::kernels::{amx::bf16, avx512bf16};
        let mut rng = Rng::new(3);
        for &(rows, k, co) in &[(1usize, 1usize, 1usize), (13, 3, 7), (14, 64, 32), (15, 513, 33), (29, 600, 70), (100, 147, 64)] {
            let k2 = k.div_ceil(2);
            let lda = 2 * k2 + 2;
            // bf16 rows of A, zero past K (as im2col_bf16 writes them).
            let mut a = vec![0u16; rows * lda];
            for r in 0..rows {
                for kk in 0..k {
                    a[r * lda + kk] = bf16(rng.f32());
                }
            }
            let w = rng.vec(k * co);
            let (panels, got_k2) = avx512bf16::pack_weights(&w, k, co);
            assert_eq!(got_k2, k2);
            let bias = rng.vec(co);
            let residual = rng.vec(rows * co);
            for (with_residual, relu) in [(false, false), (true, true), (true, false), (false, true)] {
                let g = avx512bf16::Bf16Gemm {
                    a: &a,
                    lda,
                    rows,
                    k2,
                    panels: &panels,
                    co,
                    bias: &bias,
                    residual: with_residual.then_some(&residual[..]),
                    relu,
                };
                let mut want = vec![0.0f32; rows * co];
                g.reference(&mut want);
                // Every K block a kernel table uses, and one that splits the smallest K.
                for kc2 in [1, 64, 128, 256] {
                    let mut got = vec![f32::NAN; rows * co];
                    // SAFETY: supported() checked above; the sizes are the documented ones.
                    unsafe { g.run(kc2, bdc_engine::kernels::sgemm::as_uninit(&mut got)) };
                    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                        assert_eq!(
                            g.to_bits(),
                            w.to_bits(),
                            "rows {rows} k {k} co {co} kc2 {kc2} residual {with_residual} relu {relu}: output {i}: {g} vs reference {w}"
                        );
                    }
                }
            }
        }
    }
    Precision::Bf16.set().unwrap();
    Bf16Kernel::Avx512Bf16.set().unwrap();
    common::check_bf16_convs();
    Precision::F32.set().unwrap();
}
