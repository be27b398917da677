//! Parameter-free operations in NHWC: pooling, upsampling, the residual paths, sigmoid.
use crate::tensor::Tensor;
use rayon::prelude::*;

/// `nn.AvgPool2d(2, 2)` (floor mode: an odd last row/column is dropped).
pub fn avg_pool2(x: &Tensor) -> Tensor {
    let (ho, wo, c) = (x.h / 2, x.w / 2, x.c);
    filled(x.n, ho, wo, c, |row, dst| {
        let (b, oy) = (row / ho.max(1), row % ho.max(1));
        for (ox, out) in dst.chunks_exact_mut(c).enumerate() {
            let at = |dy: usize, dx: usize| &x.data[((b * x.h + 2 * oy + dy) * x.w + 2 * ox + dx) * c..][..c];
            let (p0, p1, p2, p3) = (at(0, 0), at(0, 1), at(1, 0), at(1, 1));
            for ((((o, &v00), &v01), &v10), &v11) in out.iter_mut().zip(p0).zip(p1).zip(p2).zip(p3) {
                // Summed in the order PyTorch's CPU kernel does, then divided once.
                o.write((v00 + v01 + v10 + v11) / 4.0);
            }
        }
    })
}

/// A new `(n, h, w, c)` tensor whose rows (`w × c` values each, over all images) `fill(row,
/// values)` writes in parallel, every value of its row: no zeroing pass first (the BEV
/// part's activations are tens of MB each).
fn filled(n: usize, h: usize, w: usize, c: usize, fill: impl Fn(usize, &mut [std::mem::MaybeUninit<f32>]) + Sync) -> Tensor {
    let len = n * h * w * c;
    let mut data: Vec<f32> = Vec::with_capacity(len);
    if len > 0 {
        data.spare_capacity_mut()[..len].par_chunks_mut(w * c).enumerate().for_each(|(row, dst)| fill(row, dst));
    }
    // SAFETY: the rows cover all `len` values and `fill` writes every value of its row.
    unsafe { data.set_len(len) };
    Tensor::from_vec(n, h, w, c, data)
}

/// Per-image channel means (`AdaptiveAvgPool2d(1)`), `n × c`, accumulated in f64 per row of
/// pixels and the rows summed in order (deterministic for any thread count).
pub fn global_avg_pool(x: &Tensor) -> Vec<f32> {
    let c = x.c;
    let mut sums = vec![0.0f64; x.n * x.h * c];
    sums.par_chunks_mut(c).zip(x.data.par_chunks(x.w * c)).for_each(|(s, row)| add_row_sums(row, s));
    mean_of_row_sums(&sums, x.n, x.h, x.w, c)
}

/// Adds each channel of a row of pixels (`pixels × c`) to `sums` (`c`) in f64: the first
/// half of [`global_avg_pool`], for a caller that has each row in cache anyway (a BDC unit's
/// fused first stage).
pub fn add_row_sums(row: &[f32], sums: &mut [f64]) {
    for px in row.chunks_exact(sums.len()) {
        for (a, &v) in sums.iter_mut().zip(px) {
            *a += v as f64;
        }
    }
}

/// The per-image channel means from per-row sums (`n · h` rows of `c`, [`add_row_sums`]),
/// the rows of an image added in order: the second half of [`global_avg_pool`].
pub fn mean_of_row_sums(sums: &[f64], n: usize, h: usize, w: usize, c: usize) -> Vec<f32> {
    assert_eq!(sums.len(), n * h * c, "row sums of {n} images of {h} rows and {c} channels");
    let mut out = vec![0.0f32; n * c];
    for (b, o) in out.chunks_exact_mut(c).enumerate() {
        let mut acc = vec![0.0f64; c];
        for row in sums[b * h * c..(b + 1) * h * c].chunks_exact(c) {
            for (a, &v) in acc.iter_mut().zip(row) {
                *a += v;
            }
        }
        for (o, a) in o.iter_mut().zip(acc) {
            *o = (a / (h * w) as f64) as f32;
        }
    }
    out
}

/// The identity path of a unit (spec §1.2): 2×2 average pooling for stride 2, then channel
/// duplication for `co = 2·ci`, or the mean of the two halves for `co = ci/2`. `None` when
/// it is `x` itself (no copy).
pub fn residual(x: &Tensor, co: usize, stride: usize) -> Option<Tensor> {
    if stride != 2 && co == x.c {
        return None;
    }
    let pooled;
    let x = if stride == 2 {
        pooled = avg_pool2(x);
        &pooled
    } else {
        x
    };
    let ci = x.c;
    if co == ci {
        return Some(x.clone());
    }
    let mut out = Tensor::zeros(x.n, x.h, x.w, co);
    out.data.par_chunks_mut(co).zip(x.data.par_chunks(ci)).for_each(|(dst, src)| {
        if co == 2 * ci {
            dst[..ci].copy_from_slice(src);
            dst[ci..].copy_from_slice(src);
        } else {
            for (o, d) in dst.iter_mut().enumerate() {
                *d = (src[o] + src[o + co]) / 2.0;
            }
        }
    });
    Some(out)
}

pub fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

/// Bilinear resize (NHWC) to `(ho, wo)`; `align_corners` as PyTorch.
/// The two source taps of output `o` (of `out`) in a 1-D bilinear resize from `inp` samples, and
/// the second tap's weight, as PyTorch computes them (`area_pixel_compute_source_index`:
/// `o·(in−1)/(out−1)` with aligned corners, else `(o + ½)·in/out − ½` clamped at 0). The
/// training graph's portable resize builds its matrices from these too.
pub fn bilinear_taps(o: usize, out: usize, inp: usize, align_corners: bool) -> (usize, usize, f32) {
    let s = if align_corners {
        if out > 1 {
            o as f32 * (inp as f32 - 1.0) / (out as f32 - 1.0)
        } else {
            0.0
        }
    } else {
        ((o as f32 + 0.5) * inp as f32 / out as f32 - 0.5).max(0.0)
    };
    let i0 = (s.floor() as usize).min(inp - 1);
    let i1 = (i0 + 1).min(inp - 1);
    (i0, i1, s - i0 as f32)
}

pub fn resize_bilinear(x: &Tensor, ho: usize, wo: usize, align_corners: bool) -> Tensor {
    resize_bilinear_channels(x, 0, x.c, ho, wo, align_corners)
}

/// [`resize_bilinear`] of channels `c0..c1` only: a pair that splits its upsampled input in
/// channel halves resizes each half when it needs it, so the full upsampled tensor never
/// exists beside its halves (the largest transient of the BEV neck's 200 × 200 stage).
pub fn resize_bilinear_channels(x: &Tensor, c0: usize, c1: usize, ho: usize, wo: usize, align_corners: bool) -> Tensor {
    let (cin, c) = (x.c, c1 - c0);
    let src_index = |o: usize, out: usize, inp: usize| bilinear_taps(o, out, inp, align_corners);
    let ys: Vec<_> = (0..ho).map(|o| src_index(o, ho, x.h)).collect();
    let xs: Vec<_> = (0..wo).map(|o| src_index(o, wo, x.w)).collect();
    // Every value is written below, so the output is not zeroed first (41 MB at the BEV
    // neck's 200 × 200 stage); each channel's four taps are whole slices, so the loop runs
    // in vectors (the same operations in the same order per value: the same bits).
    filled(x.n, ho, wo, c, |row, dst| {
        let (b, oy) = (row / ho, row % ho);
        let (y0, y1, fy) = ys[oy];
        for (&(x0, x1, fx), out) in xs.iter().zip(dst.chunks_exact_mut(c)) {
            let at = |y: usize, xx: usize| &x.data[((b * x.h + y) * x.w + xx) * cin + c0..][..c];
            let (a, bb, cc, d) = (at(y0, x0), at(y0, x1), at(y1, x0), at(y1, x1));
            for ((((o, &a), &bb), &cc), &d) in out.iter_mut().zip(a).zip(bb).zip(cc).zip(d) {
                let top = a * (1.0 - fx) + bb * fx;
                let bot = cc * (1.0 - fx) + d * fx;
                o.write(top * (1.0 - fy) + bot * fy);
            }
        }
    })
}

/// `max_pool2d(3, stride 2, padding 1)` (ResNet's stem), padding as −∞.
pub fn max_pool3s2(x: &Tensor) -> Tensor {
    let (ho, wo, c) = ((x.h + 2 - 3) / 2 + 1, (x.w + 2 - 3) / 2 + 1, x.c);
    let mut out = Tensor::zeros(x.n, ho, wo, c);
    out.data.par_chunks_mut(wo * c).enumerate().for_each(|(row, dst)| {
        let (b, oy) = (row / ho, row % ho);
        for ox in 0..wo {
            let d = &mut dst[ox * c..(ox + 1) * c];
            d.fill(f32::NEG_INFINITY);
            for ky in 0..3 {
                let iy = (2 * oy + ky) as isize - 1;
                if iy < 0 || iy >= x.h as isize {
                    continue;
                }
                for kx in 0..3 {
                    let ix = (2 * ox + kx) as isize - 1;
                    if ix < 0 || ix >= x.w as isize {
                        continue;
                    }
                    let src = &x.data[((b * x.h + iy as usize) * x.w + ix as usize) * c..][..c];
                    // A select, not a branch, so that it runs in vectors (the same values:
                    // `v` where `v > o`, else `o`, as PyTorch's `max_pool2d` keeps).
                    for (o, &v) in d.iter_mut().zip(src) {
                        *o = if v > *o { v } else { *o };
                    }
                }
            }
        }
    });
    out
}

/// Nearest resize to `(ho, wo)` (PyTorch `mode='nearest'`: `floor(o·in/out)`).
pub fn resize_nearest(x: &Tensor, ho: usize, wo: usize) -> Tensor {
    let c = x.c;
    let mut out = Tensor::zeros(x.n, ho, wo, c);
    let sy = x.h as f32 / ho as f32;
    let sx = x.w as f32 / wo as f32;
    out.data.par_chunks_mut(wo * c).enumerate().for_each(|(row, dst)| {
        let (b, oy) = (row / ho, row % ho);
        let iy = ((oy as f32 * sy).floor() as usize).min(x.h - 1);
        for ox in 0..wo {
            let ix = ((ox as f32 * sx).floor() as usize).min(x.w - 1);
            dst[ox * c..(ox + 1) * c].copy_from_slice(&x.data[((b * x.h + iy) * x.w + ix) * c..][..c]);
        }
    });
    out
}

/// Concatenation along channels.
pub fn concat(a: &Tensor, b: &Tensor) -> Tensor {
    assert_eq!([a.n, a.h, a.w], [b.n, b.h, b.w], "concat: spatial shapes differ");
    let c = a.c + b.c;
    filled(a.n, a.h, a.w, c, |row, dst| {
        let (ra, rb) = (&a.data[row * a.w * a.c..][..a.w * a.c], &b.data[row * b.w * b.c..][..b.w * b.c]);
        for ((d, pa), pb) in dst.chunks_exact_mut(c).zip(ra.chunks_exact(a.c.max(1))).zip(rb.chunks_exact(b.c.max(1))) {
            d[..a.c].write_copy_of_slice(pa);
            d[a.c..].write_copy_of_slice(pb);
        }
    })
}

/// Channels `[from, to)`.
pub fn channels(x: &Tensor, from: usize, to: usize) -> Tensor {
    let c = to - from;
    filled(x.n, x.h, x.w, c, |row, dst| {
        let src = &x.data[row * x.w * x.c..][..x.w * x.c];
        for (d, s) in dst.chunks_exact_mut(c.max(1)).zip(src.chunks_exact(x.c)) {
            d.write_copy_of_slice(&s[from..to]);
        }
    })
}

/// `x + y` elementwise, then `· scale` (skipped when 1).
pub fn add_scaled(x: &Tensor, y: &Tensor, scale: f32) -> Tensor {
    add_scaled_into(x.clone(), y, scale)
}

/// [`add_scaled`] into `x`'s own buffer (no copy when the caller owns `x`).
pub fn add_scaled_into(mut x: Tensor, y: &Tensor, scale: f32) -> Tensor {
    assert_eq!(x.shape(), y.shape(), "add: shapes differ");
    x.data.par_chunks_mut(4096).zip(y.data.par_chunks(4096)).for_each(|(a, b)| {
        for (v, &w) in a.iter_mut().zip(b) {
            *v = if scale == 1.0 { *v + w } else { (*v + w) * scale };
        }
    });
    x
}

/// PyTorch `Softplus(β = 1, threshold = 20)` over a tensor, in parallel chunks of
/// [`softplus_slice`].
pub fn softplus_inplace(x: &mut Tensor) {
    x.data.par_chunks_mut(4096).for_each(softplus_slice);
}

/// PyTorch `Softplus(β = 1, threshold = 20)` on one slice, on the calling thread (a GEMM
/// task's finished tile, through `FloatConv::forward_then`). Every CPU computes the same bits:
/// the AVX-512 kernel (`kernels::avx512::softplus`), the AVX2 + FMA one (`kernels::avx2::softplus`)
/// and, elsewhere, [`softplus_scalar`], which performs the same IEEE operations in the same
/// order (libm's `expf` + `log1pf` were 5 % of a Zen 2 frame).
pub fn softplus_slice(x: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if crate::Isa::Avx512.supported() {
            // SAFETY: AVX-512 F is present (checked above).
            x.chunks_mut(4096).for_each(|c| unsafe { crate::kernels::avx512::softplus(c) });
            return;
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // SAFETY: AVX2 and FMA are present (checked above).
            x.chunks_mut(4096).for_each(|c| unsafe { crate::kernels::avx2::softplus(c) });
            return;
        }
    }
    x.iter_mut().for_each(|v| *v = softplus_scalar(*v));
}

/// Cephes' `expf` polynomial (eʳ, |r| ≤ ln2/2), highest degree first: one copy for the
/// AVX-512 kernel and the portable steps, which must give the same bits.
pub(crate) const SOFTPLUS_EXP_POLY: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 0.5];
/// Cephes' `logf` polynomial (ln m, m in [√½, √2)), highest degree first.
pub(crate) const SOFTPLUS_LOG_POLY: [f32; 9] = [
    7.037_683_6e-2,
    -1.151_461e-1,
    1.167_699_9e-1,
    -1.242_014_1e-1,
    1.424_932_3e-1,
    -1.666_805_8e-1,
    2.000_071_5e-1,
    -2.499_999_4e-1,
    3.333_333e-1,
];
/// ln 2 split in a high part exact in few bits and the rest (Cody–Waite).
pub(crate) const SOFTPLUS_LN2: (f32, f32) = (0.693_359_4, -2.121_944_4e-4);

/// `ln(1 + eˣ)`, passing `x > 20` through (PyTorch's `threshold`), by the AVX-512 kernel's
/// steps one lane at a time (its doc gives the method): `fmadd` as `mul_add`, `roundscale` as
/// `round_ties_even`, `scalef` as a multiply by an exact power of two, `getexp` / `getmant`
/// from the bits. A few ulp from f64 (`tests/ops.rs` bounds it and, on an AVX-512 CPU,
/// asserts the same bits as the kernel).
#[inline(always)]
pub fn softplus_scalar(x: f32) -> f32 {
    let (ep, lp) = (SOFTPLUS_EXP_POLY, SOFTPLUS_LOG_POLY);
    let (ln2_hi, ln2_lo) = SOFTPLUS_LN2;
    // As `vmaxps(x, −88)`: a NaN gives −88 there too. The upper clamp only keeps the power of
    // two below in range for lanes the threshold passes through anyway (x > 20).
    let xc = if x > -88.0 { x } else { -88.0 }.min(21.0);
    let n = (xc * std::f32::consts::LOG2_E).round_ties_even();
    let r = (xc - n * ln2_hi) - n * ln2_lo;
    let mut p = ep[0];
    for &k in &ep[1..] {
        p = p.mul_add(r, k);
    }
    let r2 = r * r;
    let a = p.mul_add(r2, r) + 1.0;
    // `scalef(a, n)`: one rounding of a·2ⁿ. n ≥ −127 here; 2⁻¹²⁷ is not a normal f32, so that
    // case halves `a` first (exact: `a` is normal) and scales by 2⁻¹²⁶.
    let (a, n) = if n < -126.0 { (a * 0.5, n + 1.0) } else { (a, n) };
    let e = a * f32::from_bits(((n as i32 + 127) as u32) << 23);
    let u = 1.0 + e;
    // u ≥ 1 is normal: getexp is its unbiased exponent, getmant its significand in [1, 2).
    let bits = u.to_bits();
    let mut k = ((bits >> 23) as i32 - 127) as f32;
    let mut m = f32::from_bits((bits & 0x007F_FFFF) | 0x3F80_0000);
    if m > std::f32::consts::SQRT_2 {
        m *= 0.5;
        k += 1.0;
    }
    let z = m - 1.0;
    let mut q = lp[0];
    for &c in &lp[1..] {
        q = q.mul_add(z, c);
    }
    let z2 = z * z;
    let mut y = (q * z2) * z;
    y = k.mul_add(ln2_lo, y);
    y = (-0.5f32).mul_add(z2, y);
    let mut l = k.mul_add(ln2_hi, z + y);
    l += (e - (u - 1.0)) / u;
    if x > 20.0 {
        x
    } else {
        l
    }
}

/// `nn.AvgPool2d(2, 2, ceil_mode=True)` (BiMatting's identity): windows hanging over the last
/// row/column average only their valid elements.
pub fn avg_pool2_ceil(x: &Tensor) -> Tensor {
    if x.h.is_multiple_of(2) && x.w.is_multiple_of(2) {
        return avg_pool2(x);
    }
    let (ho, wo, c) = (x.h.div_ceil(2), x.w.div_ceil(2), x.c);
    let mut out = Tensor::zeros(x.n, ho, wo, c);
    out.data.par_chunks_mut(wo * c).enumerate().for_each(|(row, dst)| {
        let (b, oy) = (row / ho, row % ho);
        for ox in 0..wo {
            let ys = 2 * oy..(2 * oy + 2).min(x.h);
            let xs = 2 * ox..(2 * ox + 2).min(x.w);
            let count = (ys.len() * xs.len()) as f32;
            let d = &mut dst[ox * c..(ox + 1) * c];
            d.fill(0.0);
            for iy in ys {
                for ix in xs.clone() {
                    let src = &x.data[((b * x.h + iy) * x.w + ix) * c..][..c];
                    for (o, &v) in d.iter_mut().zip(src) {
                        *o += v;
                    }
                }
            }
            for o in d.iter_mut() {
                *o /= count;
            }
        }
    });
    out
}
