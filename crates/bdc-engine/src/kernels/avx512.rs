//! AVX-512 (F, BW, VPOPCNTDQ) kernels. The binary conv vectorises over output channels: one
//! zmm holds one 64-channel input word's XOR against 8 output channels' weight words, and
//! `vpopcntq` counts all 8 at once; a 4-pixel × 32-channel tile keeps 16 accumulators in
//! registers and reuses each weight load 4 times (the LCE bgemm idea, without im2col: the
//! taps are read straight from the NHWC packed input).
use super::BconvGeom;
use std::arch::x86_64::*;

/// Packs one pixel per `words` of `out`, pixel `p` being `x[p·stride..][..c]` (`stride > c`:
/// a channel slice of a wider tensor, see `bitpack::pack_channels`).
///
/// # Safety
/// The CPU must have AVX-512 F.
#[target_feature(enable = "avx512f")]
pub unsafe fn pack(x: &[f32], stride: usize, c: usize, scale: &[f32], shift: &[f32], out: &mut [u64]) {
    let words = c.div_ceil(64);
    let zero = _mm512_setzero_ps();
    for (p, dst) in out.chunks_exact_mut(words).enumerate() {
        let px = &x[p * stride..][..c];
        for (j, word) in dst.iter_mut().enumerate() {
            let mut bits = 0u64;
            for q in 0..4 {
                let ch0 = j * 64 + q * 16;
                if ch0 >= c {
                    break;
                }
                let n = (c - ch0).min(16);
                let lanes: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
                let v = _mm512_maskz_loadu_ps(lanes, px.as_ptr().add(ch0));
                let k = _mm512_maskz_loadu_ps(lanes, scale.as_ptr().add(ch0));
                let b = _mm512_maskz_loadu_ps(lanes, shift.as_ptr().add(ch0));
                // Multiply, then add (two roundings, as the training graph's `x·k + b`): every ISA
                // then makes the same sign decision.
                let y = _mm512_add_ps(_mm512_mul_ps(k, v), b);
                let m = _mm512_mask_cmp_ps_mask::<_CMP_LT_OQ>(lanes, y, zero);
                bits |= (m as u64) << (q * 16);
            }
            *word = bits;
        }
    }
}

/// One tile: `P` pixels (consecutive output columns from `ox`) × 32 output channels from
/// `ob`, taps `ky0..ky1 × kx0..kx1`.
#[inline(always)]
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
    let mut acc = [[_mm512_setzero_si512(); 4]; P];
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
                let w0 = _mm512_loadu_si512(wp as *const _);
                let w1 = _mm512_loadu_si512(wp.add(8) as *const _);
                let w2 = _mm512_loadu_si512(wp.add(16) as *const _);
                let w3 = _mm512_loadu_si512(wp.add(24) as *const _);
                for (p, accp) in acc.iter_mut().enumerate() {
                    let av = _mm512_set1_epi64(*a.add(p * step + j) as i64);
                    accp[0] = _mm512_add_epi64(accp[0], _mm512_popcnt_epi64(_mm512_xor_si512(av, w0)));
                    accp[1] = _mm512_add_epi64(accp[1], _mm512_popcnt_epi64(_mm512_xor_si512(av, w1)));
                    accp[2] = _mm512_add_epi64(accp[2], _mm512_popcnt_epi64(_mm512_xor_si512(av, w2)));
                    accp[3] = _mm512_add_epi64(accp[3], _mm512_popcnt_epi64(_mm512_xor_si512(av, w3)));
                }
            }
        }
    }
    let valid = _mm512_set1_epi64(((ky1 - ky0) * (kx1 - kx0) * g.ci) as i64);
    for (p, accp) in acc.iter().enumerate() {
        let dst = out.as_mut_ptr().add((ox + p) * g.co_pad + ob);
        for (v, &a) in accp.iter().enumerate() {
            let dot = _mm512_sub_epi64(valid, _mm512_slli_epi64::<1>(a));
            _mm256_storeu_si256(dst.add(v * 8) as *mut __m256i, _mm512_cvtepi64_epi32(dot));
        }
    }
}

/// Dot products of output row `oy` (see `scalar::bconv_row`).
///
/// # Safety
/// The CPU must have AVX-512 F and VPOPCNTDQ; `g.co_pad` must be a multiple of 32.
#[target_feature(enable = "avx512f,avx512vpopcntdq")]
pub unsafe fn bconv_row(input: &[u64], weights: &[u64], g: &BconvGeom, oy: usize, out: &mut [i32]) {
    debug_assert_eq!(g.co_pad % 32, 0);
    g.for_each_tile::<4>(oy, 32, |ox, ob, wide, taps| {
        if wide {
            tile::<4>(input, weights, g, oy, ox, ob, taps, out);
        } else {
            tile::<1>(input, weights, g, oy, ox, ob, taps, out);
        }
    });
}

/// The parts of the fused output step (see `output::OutputStep`).
pub struct OutputRow<'a> {
    pub scale: &'a [f32],
    pub shift: &'a [f32],
    /// RPReLU `(bias0, slope, bias1)`.
    pub act: Option<(&'a [f32], &'a [f32], &'a [f32])>,
    pub residual_first: bool,
    pub residual: Option<&'a [f32]>,
    /// The next unit's `sign(k·x + b)`: `(k, b, packed row)`.
    pub sign: Option<(&'a [f32], &'a [f32], &'a mut [u64])>,
}

/// The whole output step of one row in one pass, 16 channels per register: `α·dot` + BN,
/// residual, RPReLU, the store, and the next sign packed from the same registers. The same
/// IEEE operations in the same order as `OutputStep::apply_row` + `pack` (multiply, then add;
/// no FMA), so the result is bit-identical to the portable path.
///
/// # Safety
/// The CPU must have AVX-512 F; `dots` holds `pixels × co_pad`, `out` and `residual`
/// `pixels × co`, the packed row `pixels × ⌈co/64⌉` words.
#[target_feature(enable = "avx512f")]
pub unsafe fn output_row(dots: &[i32], co_pad: usize, out: &mut [std::mem::MaybeUninit<f32>], mut row: OutputRow) {
    let co = row.scale.len();
    let pixels = out.len() / co;
    let words = co.div_ceil(64);
    let zero = _mm512_setzero_ps();
    let load = |s: &[f32], c0: usize, m: __mmask16| _mm512_maskz_loadu_ps(m, s.as_ptr().add(c0));
    for p in 0..pixels {
        let d = dots.as_ptr().add(p * co_pad);
        // Written through the pointer only (every value of the row, none read).
        let o = out.as_mut_ptr().add(p * co) as *mut f32;
        let r = row.residual.map(|r| &r[p * co..(p + 1) * co]);
        let mut word = 0u64;
        let mut c0 = 0;
        while c0 < co {
            let n = (co - c0).min(16);
            let m: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
            let dv = _mm512_cvtepi32_ps(_mm512_maskz_loadu_epi32(m, d.add(c0)));
            let mut y = _mm512_add_ps(_mm512_mul_ps(dv, load(row.scale, c0, m)), load(row.shift, c0, m));
            if row.residual_first {
                if let Some(r) = r {
                    y = _mm512_add_ps(y, load(r, c0, m));
                }
            }
            if let Some((b0, a, b1)) = row.act {
                let t = _mm512_add_ps(y, load(b0, c0, m));
                let positive = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(t, zero);
                y = _mm512_add_ps(_mm512_mask_blend_ps(positive, _mm512_mul_ps(load(a, c0, m), t), t), load(b1, c0, m));
            }
            if !row.residual_first {
                if let Some(r) = r {
                    y = _mm512_add_ps(y, load(r, c0, m));
                }
            }
            // A full, aligned vector goes out with a streaming store: the output of a
            // full-size layer (5 MB at 128 × 100 × 100) does not fit the cache, and a streaming
            // store skips reading the line before overwriting it.
            if n == 16 && (o.add(c0) as usize).is_multiple_of(64) {
                _mm512_stream_ps(o.add(c0), y);
            } else {
                _mm512_mask_storeu_ps(o.add(c0), m, y);
            }
            if let Some((k, b, packed)) = row.sign.as_mut() {
                let s = _mm512_add_ps(_mm512_mul_ps(load(k, c0, m), y), load(b, c0, m));
                word |= (_mm512_mask_cmp_ps_mask::<_CMP_LT_OQ>(m, s, zero) as u64) << (c0 % 64);
                if c0 % 64 == 48 || c0 + 16 >= co {
                    packed[p * words + c0 / 64] = word;
                    word = 0;
                }
            }
            c0 += 16;
        }
    }
    _mm_sfence();
}

/// `softplus(x) = ln(1 + eˣ)` (PyTorch's threshold: x > 20 passes through) on 16 lanes:
/// `eˣ` by range reduction to `2ⁿ·eʳ` (|r| ≤ ln2/2, a degree-6 polynomial, Cephes' expf
/// coefficients) and `ln u` (u = 1 + eˣ) by exponent and mantissa (`vgetexp`/`vgetmant`, the
/// mantissa in [√½, √2), Cephes' logf polynomial, plus the rounding of `1 + eˣ` added back);
/// a few ulp from f64 (the test bounds it). The scalar `libm` pair it replaces took 8 % of a bf16 frame.
///
/// # Safety
/// The CPU must have AVX-512 F.
#[target_feature(enable = "avx512f")]
pub unsafe fn softplus(v: &mut [f32]) {
    let log2e = _mm512_set1_ps(std::f32::consts::LOG2_E);
    let (ln2_hi, ln2_lo) = (_mm512_set1_ps(crate::ops::SOFTPLUS_LN2.0), _mm512_set1_ps(crate::ops::SOFTPLUS_LN2.1));
    let one = _mm512_set1_ps(1.0);
    let half = _mm512_set1_ps(0.5);
    let limit = _mm512_set1_ps(20.0);
    let lo = _mm512_set1_ps(-88.0);
    let (ep, lp) = (crate::ops::SOFTPLUS_EXP_POLY, crate::ops::SOFTPLUS_LOG_POLY);
    let mut chunks = v.chunks_exact_mut(16);
    for c in &mut chunks {
        let x = _mm512_loadu_ps(c.as_ptr());
        let keep = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(x, limit);
        // eˣ, x clamped below so that 2ⁿ stays normal (eˣ is then below f32's resolution of 1 + eˣ).
        let xc = _mm512_max_ps(x, lo);
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(_mm512_mul_ps(xc, log2e));
        let r = _mm512_sub_ps(_mm512_sub_ps(xc, _mm512_mul_ps(n, ln2_hi)), _mm512_mul_ps(n, ln2_lo));
        let mut p = _mm512_set1_ps(ep[0]);
        for &k in &ep[1..] {
            p = _mm512_fmadd_ps(p, r, _mm512_set1_ps(k));
        }
        let r2 = _mm512_mul_ps(r, r);
        let e = _mm512_scalef_ps(_mm512_add_ps(_mm512_fmadd_ps(p, r2, r), one), n);
        // ln(1 + eˣ): u = m·2ᵏ with m in [√½, √2).
        let u = _mm512_add_ps(one, e);
        let mut k = _mm512_getexp_ps(u);
        let mut m = _mm512_getmant_ps::<_MM_MANT_NORM_1_2, _MM_MANT_SIGN_SRC>(u);
        let big = _mm512_cmp_ps_mask::<_CMP_GT_OQ>(m, _mm512_set1_ps(std::f32::consts::SQRT_2));
        m = _mm512_mask_mul_ps(m, big, m, half);
        k = _mm512_mask_add_ps(k, big, k, one);
        let z = _mm512_sub_ps(m, one);
        let mut q = _mm512_set1_ps(lp[0]);
        for &c in &lp[1..] {
            q = _mm512_fmadd_ps(q, z, _mm512_set1_ps(c));
        }
        let z2 = _mm512_mul_ps(z, z);
        let mut y = _mm512_mul_ps(_mm512_mul_ps(q, z2), z);
        y = _mm512_fmadd_ps(k, ln2_lo, y);
        y = _mm512_fnmadd_ps(half, z2, y);
        let mut l = _mm512_fmadd_ps(k, ln2_hi, _mm512_add_ps(z, y));
        // ln(1 + e) from ln(u): add back what rounding 1 + e lost, (e − (u − 1)) / u, so that
        // small eˣ keep their relative accuracy (as `ln_1p` does).
        l = _mm512_add_ps(l, _mm512_div_ps(_mm512_sub_ps(e, _mm512_sub_ps(u, one)), u));
        _mm512_storeu_ps(c.as_mut_ptr(), _mm512_mask_blend_ps(keep, l, x));
    }
    // The tail by the same steps one lane at a time (same bits as the vector lanes).
    for x in chunks.into_remainder() {
        *x = crate::ops::softplus_scalar(*x);
    }
}
