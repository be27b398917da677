//! Parameter-free operations in NHWC: pooling, upsampling, the residual paths, sigmoid.
use crate::tensor::Tensor;
use rayon::prelude::*;

/// `nn.AvgPool2d(2, 2)` (floor mode: an odd last row/column is dropped).
pub fn avg_pool2(x: &Tensor) -> Tensor {
    let (ho, wo, c) = (x.h / 2, x.w / 2, x.c);
    let mut out = Tensor::zeros(x.n, ho, wo, c);
    out.data.par_chunks_mut(wo * c).enumerate().for_each(|(row, dst)| {
        let (b, oy) = (row / ho.max(1), row % ho.max(1));
        for ox in 0..wo {
            let at = |dy: usize, dx: usize| ((b * x.h + 2 * oy + dy) * x.w + 2 * ox + dx) * c;
            let (p0, p1, p2, p3) = (at(0, 0), at(0, 1), at(1, 0), at(1, 1));
            for ch in 0..c {
                // Summed in the order PyTorch's CPU kernel does, then divided once.
                let s = x.data[p0 + ch] + x.data[p1 + ch] + x.data[p2 + ch] + x.data[p3 + ch];
                dst[ox * c + ch] = s / 4.0;
            }
        }
    });
    out
}

/// Per-image channel means (`AdaptiveAvgPool2d(1)`), `n × c`, accumulated in f64.
pub fn global_avg_pool(x: &Tensor) -> Vec<f32> {
    let hw = x.h * x.w;
    let mut out = vec![0.0f32; x.n * x.c];
    for b in 0..x.n {
        let mut acc = vec![0.0f64; x.c];
        for px in x.data[b * hw * x.c..(b + 1) * hw * x.c].chunks_exact(x.c) {
            for (a, &v) in acc.iter_mut().zip(px) {
                *a += v as f64;
            }
        }
        for (o, a) in out[b * x.c..(b + 1) * x.c].iter_mut().zip(acc) {
            *o = (a / hw as f64) as f32;
        }
    }
    out
}

/// The identity path of a unit (spec §1.2): 2×2 average pooling for stride 2, then channel
/// duplication for `co = 2·ci`, or the mean of the two halves for `co = ci/2`.
pub fn residual(x: &Tensor, co: usize, stride: usize) -> Tensor {
    let pooled;
    let x = if stride == 2 {
        pooled = avg_pool2(x);
        &pooled
    } else {
        x
    };
    let ci = x.c;
    if co == ci {
        return x.clone();
    }
    let mut out = Tensor::zeros(x.n, x.h, x.w, co);
    for (src, dst) in x.data.chunks_exact(ci).zip(out.data.chunks_exact_mut(co)) {
        if co == 2 * ci {
            dst[..ci].copy_from_slice(src);
            dst[ci..].copy_from_slice(src);
        } else {
            for (o, d) in dst.iter_mut().enumerate() {
                *d = (src[o] + src[o + co]) / 2.0;
            }
        }
    }
    out
}

pub fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + (-v).exp())
}

/// Bilinear resize (NHWC) to `(ho, wo)`; `align_corners` as PyTorch.
pub fn resize_bilinear(x: &Tensor, ho: usize, wo: usize, align_corners: bool) -> Tensor {
    let c = x.c;
    let src_index = |o: usize, out: usize, inp: usize| -> (usize, usize, f32) {
        let s = if align_corners {
            if out > 1 { o as f32 * (inp as f32 - 1.0) / (out as f32 - 1.0) } else { 0.0 }
        } else {
            ((o as f32 + 0.5) * inp as f32 / out as f32 - 0.5).max(0.0)
        };
        let i0 = (s.floor() as usize).min(inp - 1);
        let i1 = (i0 + 1).min(inp - 1);
        (i0, i1, s - i0 as f32)
    };
    let ys: Vec<_> = (0..ho).map(|o| src_index(o, ho, x.h)).collect();
    let xs: Vec<_> = (0..wo).map(|o| src_index(o, wo, x.w)).collect();
    let mut out = Tensor::zeros(x.n, ho, wo, c);
    out.data.par_chunks_mut(wo * c).enumerate().for_each(|(row, dst)| {
        let (b, oy) = (row / ho, row % ho);
        let (y0, y1, fy) = ys[oy];
        for (ox, &(x0, x1, fx)) in xs.iter().enumerate() {
            let at = |y: usize, xx: usize| ((b * x.h + y) * x.w + xx) * c;
            let (a, bb, cc, d) = (at(y0, x0), at(y0, x1), at(y1, x0), at(y1, x1));
            for ch in 0..c {
                let top = x.data[a + ch] * (1.0 - fx) + x.data[bb + ch] * fx;
                let bot = x.data[cc + ch] * (1.0 - fx) + x.data[d + ch] * fx;
                dst[ox * c + ch] = top * (1.0 - fy) + bot * fy;
            }
        }
    });
    out
}
