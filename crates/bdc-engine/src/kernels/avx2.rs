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
