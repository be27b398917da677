//! Per-ISA kernels (ARCHITECTURE.md "Engine layout": `kernels/{scalar,avx2,avx512}`). Each binary
//! kernel computes exactly the same integers as `bconv::reference`; the tests compare them on
//! random shapes with odd sizes, both strides, borders and channel counts off multiples of 64.
#[cfg(target_arch = "x86_64")]
pub mod amx;
#[cfg(target_arch = "x86_64")]
pub mod avx2;
#[cfg(target_arch = "x86_64")]
pub mod avx512;
#[cfg(target_arch = "x86_64")]
pub mod avx512bf16;
pub mod scalar;
pub mod sgemm;
pub mod table;

/// Geometry of one binary convolution over one image (NHWC, packed input).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BconvGeom {
    pub h: usize,
    pub w: usize,
    /// Input channels (the real count, not the padded one).
    pub ci: usize,
    /// u64 words per input pixel.
    pub words: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    pub ho: usize,
    pub wo: usize,
    /// Output channels rounded up to the 32-channel blocks the kernels work in.
    pub co_pad: usize,
}

impl BconvGeom {
    /// The taps of output row `oy` that fall inside the image: `ky0..ky1`.
    pub fn ky_range(&self, oy: usize) -> (usize, usize) {
        let top = (oy * self.stride) as isize - self.pad as isize;
        let ky0 = (-top).max(0) as usize;
        let ky1 = ((self.h as isize - top).min(self.k as isize)).max(0) as usize;
        (ky0.min(ky1), ky1)
    }

    /// The taps of output column `ox` inside the image: `kx0..kx1`.
    pub fn kx_range(&self, ox: usize) -> (usize, usize) {
        let left = (ox * self.stride) as isize - self.pad as isize;
        let kx0 = (-left).max(0) as usize;
        let kx1 = ((self.w as isize - left).min(self.k as isize)).max(0) as usize;
        (kx0.min(kx1), kx1)
    }

    /// Columns whose taps are all inside the image: `ox0..ox1`.
    pub fn interior_columns(&self) -> (usize, usize) {
        let ox0 = self.pad.div_ceil(self.stride);
        let ox1 = if self.w + self.pad >= self.k { (self.w + self.pad - self.k) / self.stride + 1 } else { 0 };
        let ox1 = ox1.min(self.wo);
        (ox0.min(ox1), ox1)
    }

    /// Walks output row `oy` in tiles, as the SIMD kernels compute it: `WIDE` consecutive
    /// columns whose taps are all inside the image at a time, single columns (with their
    /// in-image taps) at the borders and the remainder; each tile for every block of `co_step`
    /// output channels. `tile(ox, ob, wide, (ky0, ky1, kx0, kx1))`.
    #[inline(always)]
    pub fn for_each_tile<const WIDE: usize>(
        &self,
        oy: usize,
        co_step: usize,
        mut tile: impl FnMut(usize, usize, bool, (usize, usize, usize, usize)),
    ) {
        let (ky0, ky1) = self.ky_range(oy);
        let (ix0, ix1) = self.interior_columns();
        let mut ox = 0;
        while ox < self.wo {
            let wide = ox >= ix0 && ox + WIDE <= ix1;
            let (kx0, kx1) = if wide { (0, self.k) } else { self.kx_range(ox) };
            for ob in (0..self.co_pad).step_by(co_step) {
                tile(ox, ob, wide, (ky0, ky1, kx0, kx1));
            }
            ox += if wide { WIDE } else { 1 };
        }
    }

    /// Offset of input pixel `(iy, ix)`'s first word.
    #[inline(always)]
    pub fn pixel(&self, iy: usize, ix: usize) -> usize {
        (iy * self.w + ix) * self.words
    }
}
