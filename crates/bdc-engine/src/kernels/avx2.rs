//! AVX2 kernels. AVX2 has no vector popcount, so the binary conv counts bits with the nibble
//! table (`vpshufb` of the low and high nibbles, Muła's method) into byte counters, and folds
//! them into 64-bit sums with `vpsadbw` before a byte can overflow (every 31 words: 31·8 < 256).
//! Tile: 2 pixels × 16 output channels (4 ymm of 4 channels each per pixel).
use super::BconvGeom;
use std::arch::x86_64::*;

/// As `avx512::pack`: pixel `p` is `x[p·stride..][..c]`.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn pack(x: &[f32], stride: usize, c: usize, scale: &[f32], shift: &[f32], out: &mut [u64]) {
    let words = c.div_ceil(64);
    let zero = _mm256_setzero_ps();
    for (p, dst) in out.chunks_exact_mut(words).enumerate() {
        let px = &x[p * stride..][..c];
        for (j, word) in dst.iter_mut().enumerate() {
            let lo = j * 64;
            let hi = (lo + 64).min(c);
            let mut bits = 0u64;
            let mut ch = lo;
            while ch + 8 <= hi {
                let v = _mm256_loadu_ps(px.as_ptr().add(ch));
                let k = _mm256_loadu_ps(scale.as_ptr().add(ch));
                let b = _mm256_loadu_ps(shift.as_ptr().add(ch));
                let y = _mm256_add_ps(_mm256_mul_ps(k, v), b);
                let m = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(y, zero)) as u64;
                bits |= m << (ch - lo);
                ch += 8;
            }
            while ch < hi {
                bits |= ((scale[ch] * px[ch] + shift[ch] < 0.0) as u64) << (ch - lo);
                ch += 1;
            }
            *word = bits;
        }
    }
}

#[inline(always)]
unsafe fn popcount_bytes(x: __m256i, lut: __m256i, low: __m256i) -> __m256i {
    let lo = _mm256_and_si256(x, low);
    let hi = _mm256_and_si256(_mm256_srli_epi16::<4>(x), low);
    _mm256_add_epi8(_mm256_shuffle_epi8(lut, lo), _mm256_shuffle_epi8(lut, hi))
}

#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<const P: usize>(
    input: &[u64],
    weights: &[u64],
    g: &BconvGeom,
    oy: usize,
    ox: usize,
    ob: usize,
    (ky0, ky1, kx0, kx1): (usize, usize, usize, usize),
    out: &mut [i32],
) {
    let lut = _mm256_setr_epi8(0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4);
    let low = _mm256_set1_epi8(0x0f);
    let zero = _mm256_setzero_si256();
    let mut bytes = [[zero; 4]; P];
    let mut sums = [[zero; 4]; P];
    let mut pending = 0;
    let step = g.stride * g.words;
    for ky in ky0..ky1 {
        let iy = oy * g.stride + ky - g.pad;
        for kx in kx0..kx1 {
            let ix = ox * g.stride + kx - g.pad;
            let a = input.as_ptr().add(g.pixel(iy, ix));
            let tap = ky * g.k + kx;
            let wbase = weights.as_ptr().add(tap * g.words * g.co_pad + ob);
            for j in 0..g.words {
                let wp = wbase.add(j * g.co_pad);
                let w = [
                    _mm256_loadu_si256(wp as *const __m256i),
                    _mm256_loadu_si256(wp.add(4) as *const __m256i),
                    _mm256_loadu_si256(wp.add(8) as *const __m256i),
                    _mm256_loadu_si256(wp.add(12) as *const __m256i),
                ];
                for (p, bp) in bytes.iter_mut().enumerate() {
                    let av = _mm256_set1_epi64x(*a.add(p * step + j) as i64);
                    for v in 0..4 {
                        bp[v] = _mm256_add_epi8(bp[v], popcount_bytes(_mm256_xor_si256(av, w[v]), lut, low));
                    }
                }
                pending += 1;
                if pending == 31 {
                    for p in 0..P {
                        for v in 0..4 {
                            sums[p][v] = _mm256_add_epi64(sums[p][v], _mm256_sad_epu8(bytes[p][v], zero));
                            bytes[p][v] = zero;
                        }
                    }
                    pending = 0;
                }
            }
        }
    }
    let valid = _mm256_set1_epi64x(((ky1 - ky0) * (kx1 - kx0) * g.ci) as i64);
    for p in 0..P {
        let dst = out.as_mut_ptr().add((ox + p) * g.co_pad + ob);
        for v in 0..4 {
            let total = _mm256_add_epi64(sums[p][v], _mm256_sad_epu8(bytes[p][v], zero));
            let dot = _mm256_sub_epi64(valid, _mm256_slli_epi64::<1>(total));
            // Narrow 4 × i64 to 4 × i32 (the values fit: |dot| ≤ 9·ci).
            let packed = _mm256_permutevar8x32_epi32(dot, _mm256_setr_epi32(0, 2, 4, 6, 0, 2, 4, 6));
            _mm_storeu_si128(dst.add(v * 4) as *mut __m128i, _mm256_castsi256_si128(packed));
        }
    }
}

/// Dot products of output row `oy` (see `scalar::bconv_row`).
///
/// # Safety
/// The CPU must have AVX2; `g.co_pad` must be a multiple of 16.
#[target_feature(enable = "avx2")]
pub unsafe fn bconv_row(input: &[u64], weights: &[u64], g: &BconvGeom, oy: usize, out: &mut [i32]) {
    debug_assert_eq!(g.co_pad % 16, 0);
    g.for_each_tile::<2>(oy, 16, |ox, ob, wide, taps| {
        if wide {
            tile::<2>(input, weights, g, oy, ox, ob, taps, out);
        } else {
            tile::<1>(input, weights, g, oy, ox, ob, taps, out);
        }
    });
}

/// `RPRelu::apply` on each pixel of `rows` (`pixels × c`, `c = b0.len()` a multiple of 8):
/// `y = x + b0`, then `y` where `y > 0` else `a·y`, plus `b1`: the portable steps, 8 lanes.
///
/// # Safety
/// The CPU must have AVX2; `a` and `b1` hold `c` values, `rows` whole pixels.
#[target_feature(enable = "avx2")]
pub unsafe fn rprelu_rows(rows: &mut [f32], b0: &[f32], a: &[f32], b1: &[f32]) {
    let c = b0.len();
    debug_assert!(c.is_multiple_of(8) && a.len() == c && b1.len() == c && rows.len().is_multiple_of(c));
    let zero = _mm256_setzero_ps();
    for px in rows.chunks_exact_mut(c) {
        for j in (0..c).step_by(8) {
            let p = px.as_mut_ptr().add(j);
            let y = _mm256_add_ps(_mm256_loadu_ps(p), _mm256_loadu_ps(b0.as_ptr().add(j)));
            let neg = _mm256_mul_ps(_mm256_loadu_ps(a.as_ptr().add(j)), y);
            let r = _mm256_blendv_ps(neg, y, _mm256_cmp_ps::<_CMP_GT_OQ>(y, zero));
            _mm256_storeu_ps(p, _mm256_add_ps(r, _mm256_loadu_ps(b1.as_ptr().add(j))));
        }
    }
}

/// A BDC unit's last step on one pixel (`unit::finish`): `v·s + i` with branch weights `s`,
/// else `v + i`; no fused multiply-add, so the portable steps' bits.
///
/// # Safety
/// The CPU must have AVX2; `id` (and `s`) hold at least `v.len()` values.
#[target_feature(enable = "avx2")]
pub unsafe fn finish_unit(v: &mut [f32], id: &[f32], s: Option<&[f32]>) {
    let n = v.len();
    debug_assert!(id.len() >= n && s.is_none_or(|s| s.len() >= n));
    let full = n / 8 * 8;
    let p = v.as_mut_ptr();
    match s {
        Some(s) => {
            for j in (0..full).step_by(8) {
                let x = _mm256_mul_ps(_mm256_loadu_ps(p.add(j)), _mm256_loadu_ps(s.as_ptr().add(j)));
                _mm256_storeu_ps(p.add(j), _mm256_add_ps(x, _mm256_loadu_ps(id.as_ptr().add(j))));
            }
            for j in full..n {
                v[j] = v[j] * s[j] + id[j];
            }
        }
        None => {
            for j in (0..full).step_by(8) {
                _mm256_storeu_ps(p.add(j), _mm256_add_ps(_mm256_loadu_ps(p.add(j)), _mm256_loadu_ps(id.as_ptr().add(j))));
            }
            for j in full..n {
                v[j] += id[j];
            }
        }
    }
}

/// PyTorch's `Softplus(β = 1, threshold = 20)` in place, by exactly the steps of
/// [`crate::ops::softplus_scalar`] (the same IEEE operations in the same order, so the same
/// bits as the portable function and the AVX-512 kernel; `tests/ops.rs`). Four vectors go
/// through each step together: one vector's steps are a chain of about 140 cycles of latency
/// (two polynomials, a division) in 80 instructions, so the reorder buffer held three vectors
/// at a time and the kernel ran at 50 cycles a vector on Zen 3 (issue 24; BENCHMARKS.md).
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn softplus(v: &mut [f32]) {
    const VECTORS: usize = 4;
    let mut chunks = v.chunks_exact_mut(8 * VECTORS);
    for c in &mut chunks {
        let p = c.as_mut_ptr();
        let mut x: [__m256; VECTORS] =
            [_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8)), _mm256_loadu_ps(p.add(16)), _mm256_loadu_ps(p.add(24))];
        for x in &mut x {
            opaque(x);
        }
        let y = softplus_vectors(x);
        for (i, y) in y.into_iter().enumerate() {
            _mm256_storeu_ps(p.add(8 * i), y);
        }
    }
    let mut rest = chunks.into_remainder().chunks_exact_mut(8);
    for c in &mut rest {
        let mut x = _mm256_loadu_ps(c.as_ptr());
        opaque(&mut x);
        let [y] = softplus_vectors([x]);
        _mm256_storeu_ps(c.as_mut_ptr(), y);
    }
    for x in rest.into_remainder() {
        *x = crate::ops::softplus_scalar(*x);
    }
}

/// Hides from LLVM that `x` is what the slice holds: else it turns [`softplus`]'s final blend
/// of `x` and the store into a masked store of the other lanes (`vmaskmovps`, microcoded on
/// AMD).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn opaque(x: &mut __m256) {
    std::arch::asm!("/* {0} */", inout(ymm_reg) * x, options(pure, nomem, nostack, preserves_flags));
}

/// [`softplus`]'s steps on `N` vectors, each step over all of them before the next.
#[inline(always)]
unsafe fn softplus_vectors<const N: usize>(x: [__m256; N]) -> [__m256; N] {
    let (ep, lp) = (crate::ops::SOFTPLUS_EXP_POLY, crate::ops::SOFTPLUS_LOG_POLY);
    let (ln2_hi, ln2_lo) = (_mm256_set1_ps(crate::ops::SOFTPLUS_LN2.0), _mm256_set1_ps(crate::ops::SOFTPLUS_LN2.1));
    let one = _mm256_set1_ps(1.0);
    let half = _mm256_set1_ps(0.5);
    let zero = _mm256_setzero_ps();
    let (mut n, mut r, mut p, mut e, mut u) = ([zero; N], [zero; N], [zero; N], [zero; N], [zero; N]);
    let (mut k, mut m, mut z, mut q) = ([zero; N], [zero; N], [zero; N], [zero; N]);
    for i in 0..N {
        // `if x > −88 { x } else { −88 }` (a NaN gives −88: vmaxps returns its second operand
        // when the first is NaN), then `min(21)`.
        let xc = _mm256_min_ps(_mm256_max_ps(x[i], _mm256_set1_ps(-88.0)), _mm256_set1_ps(21.0));
        n[i] = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm256_mul_ps(
            xc,
            _mm256_set1_ps(std::f32::consts::LOG2_E),
        ));
        r[i] = _mm256_sub_ps(_mm256_sub_ps(xc, _mm256_mul_ps(n[i], ln2_hi)), _mm256_mul_ps(n[i], ln2_lo));
        p[i] = _mm256_set1_ps(ep[0]);
    }
    for &c in &ep[1..] {
        for i in 0..N {
            p[i] = _mm256_fmadd_ps(p[i], r[i], _mm256_set1_ps(c));
        }
    }
    for i in 0..N {
        let a = _mm256_add_ps(_mm256_fmadd_ps(p[i], _mm256_mul_ps(r[i], r[i]), r[i]), one);
        // 2ⁿ is normal from n = −126; n = −127 halves `a` and scales by 2⁻¹²⁶.
        let sub = _mm256_cmp_ps::<_CMP_LT_OQ>(n[i], _mm256_set1_ps(-126.0));
        let a = _mm256_blendv_ps(a, _mm256_mul_ps(a, half), sub);
        let ni = _mm256_blendv_ps(n[i], _mm256_add_ps(n[i], one), sub);
        let pow2 = _mm256_castsi256_ps(_mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(ni), _mm256_set1_epi32(127))));
        e[i] = _mm256_mul_ps(a, pow2);
        u[i] = _mm256_add_ps(one, e[i]);
        // u ≥ 1: its unbiased exponent and its significand in [1, 2).
        let bits = _mm256_castps_si256(u[i]);
        let ki = _mm256_cvtepi32_ps(_mm256_sub_epi32(_mm256_srli_epi32::<23>(bits), _mm256_set1_epi32(127)));
        let mi =
            _mm256_castsi256_ps(_mm256_or_si256(_mm256_and_si256(bits, _mm256_set1_epi32(0x007F_FFFF)), _mm256_set1_epi32(0x3F80_0000)));
        let big = _mm256_cmp_ps::<_CMP_GT_OQ>(mi, _mm256_set1_ps(std::f32::consts::SQRT_2));
        m[i] = _mm256_blendv_ps(mi, _mm256_mul_ps(mi, half), big);
        k[i] = _mm256_blendv_ps(ki, _mm256_add_ps(ki, one), big);
        z[i] = _mm256_sub_ps(m[i], one);
        q[i] = _mm256_set1_ps(lp[0]);
    }
    for &c in &lp[1..] {
        for i in 0..N {
            q[i] = _mm256_fmadd_ps(q[i], z[i], _mm256_set1_ps(c));
        }
    }
    let mut out = [zero; N];
    for i in 0..N {
        let z2 = _mm256_mul_ps(z[i], z[i]);
        let mut y = _mm256_mul_ps(_mm256_mul_ps(q[i], z2), z[i]);
        y = _mm256_fmadd_ps(k[i], ln2_lo, y);
        y = _mm256_fmadd_ps(_mm256_set1_ps(-0.5), z2, y);
        let mut l = _mm256_fmadd_ps(k[i], ln2_hi, _mm256_add_ps(z[i], y));
        l = _mm256_add_ps(l, _mm256_div_ps(_mm256_sub_ps(e[i], _mm256_sub_ps(u[i], one)), u[i]));
        let keep = _mm256_cmp_ps::<_CMP_GT_OQ>(x[i], _mm256_set1_ps(20.0));
        out[i] = _mm256_blendv_ps(l, x[i], keep);
    }
    out
}
