//! The engine's two activation layouts (ARCHITECTURE.md "Layouts"): NHWC f32, and NHWC sign bits
//! packed along channels into u64 words, bit `c % 64` of word `c / 64` set when the value is
//! negative (LCE's convention: the bit is the sign bit, so XOR marks a product of −1).
//! The unused high bits of a pixel's last word are always 0, in weights and activations
//! alike, so they never count as a mismatch.

/// NHWC f32 activations.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub data: Vec<f32>,
}

impl Tensor {
    pub fn zeros(n: usize, h: usize, w: usize, c: usize) -> Self {
        Self { n, h, w, c, data: vec![0.0; n * h * w * c] }
    }

    pub fn from_vec(n: usize, h: usize, w: usize, c: usize, data: Vec<f32>) -> Self {
        assert_eq!(data.len(), n * h * w * c, "tensor data does not match its shape");
        Self { n, h, w, c, data }
    }

    pub fn pixels(&self) -> usize {
        self.n * self.h * self.w
    }

    pub fn shape(&self) -> [usize; 4] {
        [self.n, self.h, self.w, self.c]
    }

    /// From NCHW (the training graph's layout).
    pub fn from_nchw(n: usize, c: usize, h: usize, w: usize, nchw: &[f32]) -> Self {
        assert_eq!(nchw.len(), n * c * h * w);
        let mut data = vec![0.0; nchw.len()];
        for b in 0..n {
            for ch in 0..c {
                let src = &nchw[(b * c + ch) * h * w..][..h * w];
                for (p, &v) in src.iter().enumerate() {
                    data[(b * h * w + p) * c + ch] = v;
                }
            }
        }
        Self { n, h, w, c, data }
    }

    /// To NCHW.
    pub fn to_nchw(&self) -> Vec<f32> {
        let (n, h, w, c) = (self.n, self.h, self.w, self.c);
        let mut out = vec![0.0; self.data.len()];
        for b in 0..n {
            for p in 0..h * w {
                for ch in 0..c {
                    out[(b * c + ch) * h * w + p] = self.data[(b * h * w + p) * c + ch];
                }
            }
        }
        out
    }
}

/// Words of 64 channels per pixel.
pub fn words_for(channels: usize) -> usize {
    channels.div_ceil(64)
}

/// NHWC sign bits, `words` u64 per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PackedTensor {
    pub n: usize,
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub words: usize,
    pub data: Vec<u64>,
}

impl PackedTensor {
    pub fn zeros(n: usize, h: usize, w: usize, c: usize) -> Self {
        let words = words_for(c);
        Self { n, h, w, c, words, data: vec![0; n * h * w * words] }
    }

    /// The sign (+1/−1) of channel `ch` at pixel `p`.
    pub fn sign(&self, p: usize, ch: usize) -> i32 {
        if self.data[p * self.words + ch / 64] >> (ch % 64) & 1 == 1 {
            -1
        } else {
            1
        }
    }
}
