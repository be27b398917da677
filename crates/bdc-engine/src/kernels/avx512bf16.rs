//! The bf16 GEMM for CPUs with AVX512-BF16 but no AMX-BF16 (Cooper Lake, Zen 4 and 5), issue 11
//! ("AMX-BF16, else AVX512-BF16"): `VDPBF16PS` multiplies 16 pairs of bf16 and adds both
//! products to 16 f32 accumulators, twice the multiply-adds of an f32 FMA per instruction.
//!
//! The same blocking as `sgemm` (14 × 32 register tile, weights prepacked in 32-channel
//! panels, K in blocks), with K taken in pairs: the weights are `[panel][k/2][32][2]` (a pair
//! of K rows interleaved per channel, as the instruction pairs them) and each A row's pair
//! `(a[2j], a[2j+1])` is broadcast as one 32-bit value.
//!
//! Per pair the instruction adds the odd product, then the even one, each product exact in f32
//! (8-bit significands) and each sum rounded to nearest even, denormals flushed; [`reference`]
//! does the same, so the kernel and the reference agree bit for bit (the tests assert it).
use std::arch::x86_64::*;

/// Output channels per weight panel.
pub const NR: usize = 32;
/// K pairs per block (a `KC2 × 32 × 2` bf16 panel slice is 32 KiB).
const KC2: usize = 256;
const MR: usize = 14;

/// Whether this CPU has the instructions (AVX-512 F/BW besides, for the bf16 rounding).
pub fn detect() -> bool {
    std::arch::is_x86_feature_detected!("avx512bf16")
        && std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw")
}

/// `w` (`k × co` row-major f32) rounded to bf16 as `[panel][k2][32][2]` panels, `k2 = ⌈k/2⌉`,
/// zero-padded past `k` and `co`.
pub fn pack_weights(w: &[f32], k: usize, co: usize) -> (Vec<u16>, usize) {
    assert_eq!(w.len(), k * co, "avx512bf16::pack_weights: weights are not k × co");
    let k2 = k.div_ceil(2);
    let mut p = vec![0u16; co.div_ceil(NR) * k2 * NR * 2];
    for kk in 0..k {
        for o in 0..co {
            p[(((o / NR) * k2 + kk / 2) * NR + o % NR) * 2 + kk % 2] = super::amx::bf16(w[kk * co + o]);
        }
    }
    (p, k2)
}

/// `c[r][o] = bias[o] + Σ_k a[r][k]·w[k][o]` for `rows × co` (`c` row stride `co`): `a` is
/// `rows` bf16 rows of `2·k2` values (zero past K), row stride `lda` (even).
///
/// # Safety
/// The CPU must pass [`detect`]; `a` holds `rows` rows of `lda ≥ 2·k2`, `panels` is from
/// [`pack_weights`] with this `k2` and `co`, `bias` has `co` values and `c` `rows × co`.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
pub unsafe fn gemm(a: &[u16], lda: usize, rows: usize, k2: usize, panels: &[u16], co: usize, bias: &[f32], c: &mut [f32]) {
    assert!(lda >= 2 * k2 && lda.is_multiple_of(2) && (rows == 0 || a.len() >= (rows - 1) * lda + 2 * k2), "avx512bf16::gemm: A");
    assert!(panels.len() == co.div_ceil(NR) * k2 * NR * 2 && bias.len() == co && c.len() >= rows * co, "avx512bf16::gemm: sizes");
    let cp = c.as_mut_ptr();
    for j0 in (0..k2.max(1)).step_by(KC2) {
        let kc = KC2.min(k2 - j0.min(k2));
        for panel in 0..co.div_ceil(NR) {
            let o0 = panel * NR;
            let n = NR.min(co - o0);
            let masks = [mask(n.min(16)), mask(n.saturating_sub(16))];
            let b = panels.as_ptr().add((panel * k2 + j0) * NR * 2);
            let start = if j0 == 0 { Some(bias.as_ptr().add(o0)) } else { None };
            let mut r0 = 0;
            while r0 < rows {
                let m = MR.min(rows - r0);
                let ap = a.as_ptr().add(r0 * lda + 2 * j0) as *const u32;
                let cr = cp.add(r0 * co + o0);
                macro_rules! go {
                    ($($n:literal)*) => {
                        match m {
                            $($n => micro::<$n>(ap, lda / 2, b, kc, cr, co, masks, start),)*
                            _ => unreachable!(),
                        }
                    };
                }
                go!(1 2 3 4 5 6 7 8 9 10 11 12 13 14);
                r0 += m;
            }
        }
    }
}

#[inline(always)]
fn mask(n: usize) -> __mmask16 {
    ((1u32 << n) - 1) as __mmask16
}

/// `M × 32` outputs over `kc` K pairs; `lda2` is A's row stride in pairs.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[inline]
unsafe fn micro<const M: usize>(
    a: *const u32,
    lda2: usize,
    b: *const u16,
    kc: usize,
    c: *mut f32,
    ldc: usize,
    [m0, m1]: [__mmask16; 2],
    bias: Option<*const f32>,
) {
    // Separate lo/hi arrays keep the accumulators in registers (see `sgemm::micro`).
    let mut lo = [_mm512_setzero_ps(); M];
    let mut hi = [_mm512_setzero_ps(); M];
    for r in 0..M {
        let p = bias.unwrap_or(c.add(r * ldc));
        (lo[r], hi[r]) = (_mm512_maskz_loadu_ps(m0, p), _mm512_maskz_loadu_ps(m1, p.add(16)));
    }
    let mut rows = [a; M];
    for (r, p) in rows.iter_mut().enumerate() {
        *p = a.add(r * lda2);
    }
    for j in 0..kc {
        let w0: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(j * NR * 2) as *const _));
        let w1: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(j * NR * 2 + 32) as *const _));
        for r in 0..M {
            let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*rows[r].add(j) as i32));
            lo[r] = _mm512_dpbf16_ps(lo[r], av, w0);
            hi[r] = _mm512_dpbf16_ps(hi[r], av, w1);
        }
    }
    for r in 0..M {
        let p = c.add(r * ldc);
        _mm512_mask_storeu_ps(p, m0, lo[r]);
        _mm512_mask_storeu_ps(p.add(16), m1, hi[r]);
    }
}

/// Plain reference of [`gemm`]: per pair, `s += odd product; s += even product` in f32 (the
/// instruction's order; each product is exact), denormal sums flushed to zero.
pub fn reference(a: &[u16], lda: usize, rows: usize, k2: usize, panels: &[u16], co: usize, bias: &[f32], c: &mut [f32]) {
    let f = |h: u16| f32::from_bits((h as u32) << 16);
    let ftz = |v: f32| if v.is_subnormal() { 0.0f32.copysign(v) } else { v };
    for r in 0..rows {
        for o in 0..co {
            let mut s = bias[o];
            for j in 0..k2 {
                let w = |q: usize| panels[(((o / NR) * k2 + j) * NR + o % NR) * 2 + q];
                s = ftz(s + f(a[r * lda + 2 * j + 1]) * f(w(1)));
                s = ftz(s + f(a[r * lda + 2 * j]) * f(w(0)));
            }
            c[r * co + o] = s;
        }
    }
}
