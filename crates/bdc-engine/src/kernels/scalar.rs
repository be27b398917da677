//! Portable kernels: what ARM and old x86 run, and the middle ground between the plain
//! references and the SIMD paths (same loop order as the SIMD kernels).
use super::BconvGeom;

/// As `avx512::pack`: pixel `p` is `x[p·stride..][..c]`.
pub fn pack(x: &[f32], stride: usize, c: usize, scale: &[f32], shift: &[f32], out: &mut [u64]) {
    let words = c.div_ceil(64);
    for (p, dst) in out.chunks_exact_mut(words).enumerate() {
        let px = &x[p * stride..][..c];
        for (j, word) in dst.iter_mut().enumerate() {
            let lo = j * 64;
            let hi = (lo + 64).min(c);
            let mut bits = 0u64;
            for ch in lo..hi {
                bits |= ((scale[ch] * px[ch] + shift[ch] < 0.0) as u64) << (ch - lo);
            }
            *word = bits;
        }
    }
}

/// Dot products (`valid·ci − 2·popcount`) of output row `oy` into `out` (`wo × co_pad`).
pub fn bconv_row(input: &[u64], weights: &[u64], g: &BconvGeom, oy: usize, out: &mut [i32]) {
    let (ky0, ky1) = g.ky_range(oy);
    let mut pop = vec![0u32; g.co_pad];
    for ox in 0..g.wo {
        let (kx0, kx1) = g.kx_range(ox);
        pop.fill(0);
        for ky in ky0..ky1 {
            let iy = oy * g.stride + ky - g.pad;
            for kx in kx0..kx1 {
                let ix = ox * g.stride + kx - g.pad;
                let a = &input[g.pixel(iy, ix)..][..g.words];
                let tap = ky * g.k + kx;
                for (j, &aw) in a.iter().enumerate() {
                    let wrow = &weights[(tap * g.words + j) * g.co_pad..][..g.co_pad];
                    for (p, &ww) in pop.iter_mut().zip(wrow) {
                        *p += (aw ^ ww).count_ones();
                    }
                }
            }
        }
        let valid = ((ky1 - ky0) * (kx1 - kx0) * g.ci) as i32;
        for (o, &p) in out[ox * g.co_pad..][..g.co_pad].iter_mut().zip(&pop) {
            *o = valid - 2 * p as i32;
        }
    }
}
