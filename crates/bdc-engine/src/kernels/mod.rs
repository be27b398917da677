//! Per-ISA kernels (ARCHITECTURE.md "Engine layout": `kernels/{scalar,avx2,avx512}`). Each binary
//! kernel computes exactly the same integers as `bconv::reference`; the tests compare them on
//! random shapes with odd sizes, both strides, borders and channel counts off multiples of 64.
/// The 14-row × 32-channel inner loop of the float GEMMs in `asm!`, one K step per iteration:
/// two 64-byte weight loads, fourteen 32-bit broadcasts of A (one f32, or one bf16 pair), 28
/// products `$op` into the 28 accumulators (`vfmadd231ps` in `sgemm`, `vdpbf16ps` in
/// `avx512bf16`). LLVM's version of the intrinsics loop chained the fourteen row addresses
/// through one register (13 dependent adds per k, as long as the 14 cycles of products), which
/// held the kernel to ~75 % of peak; here five row bases (rows 0, 3, 6, 9, 12) each reach the
/// next two rows with `lda` and `2·lda` addressing and advance independently. A moves 4 bytes
/// and the weights 128 bytes per step in both kernels.
///
/// Expands to an `asm!` block: the caller is an `unsafe fn` with the instructions' target
/// features, `$a` has 14 rows of `$kc ≥ 1` steps at `$lda_bytes`, `$b` `$kc × 128` bytes.
macro_rules! inner14_asm {
    ($op:literal, $a:expr, $lda_bytes:expr, $b:expr, $kc:expr, $acc:expr) => {
        std::arch::asm!(
            "lea {a3}, [{a} + 2*{lda}]",
            "add {a3}, {lda}",
            "lea {a6}, [{a3} + 2*{lda}]",
            "add {a6}, {lda}",
            "lea {a9}, [{a6} + 2*{lda}]",
            "add {a9}, {lda}",
            "lea {a12}, [{a9} + 2*{lda}]",
            "add {a12}, {lda}",
            "2:",
            "vmovups zmm28, [{b}]",
            "vmovups zmm29, [{b} + 64]",
            "vbroadcastss zmm30, dword ptr [{a}]",
            concat!($op, " zmm0, zmm30, zmm28"),
            concat!($op, " zmm1, zmm30, zmm29"),
            "vbroadcastss zmm31, dword ptr [{a} + {lda}]",
            concat!($op, " zmm2, zmm31, zmm28"),
            concat!($op, " zmm3, zmm31, zmm29"),
            "vbroadcastss zmm30, dword ptr [{a} + 2*{lda}]",
            concat!($op, " zmm4, zmm30, zmm28"),
            concat!($op, " zmm5, zmm30, zmm29"),
            "vbroadcastss zmm31, dword ptr [{a3}]",
            concat!($op, " zmm6, zmm31, zmm28"),
            concat!($op, " zmm7, zmm31, zmm29"),
            "vbroadcastss zmm30, dword ptr [{a3} + {lda}]",
            concat!($op, " zmm8, zmm30, zmm28"),
            concat!($op, " zmm9, zmm30, zmm29"),
            "vbroadcastss zmm31, dword ptr [{a3} + 2*{lda}]",
            concat!($op, " zmm10, zmm31, zmm28"),
            concat!($op, " zmm11, zmm31, zmm29"),
            "vbroadcastss zmm30, dword ptr [{a6}]",
            concat!($op, " zmm12, zmm30, zmm28"),
            concat!($op, " zmm13, zmm30, zmm29"),
            "vbroadcastss zmm31, dword ptr [{a6} + {lda}]",
            concat!($op, " zmm14, zmm31, zmm28"),
            concat!($op, " zmm15, zmm31, zmm29"),
            "vbroadcastss zmm30, dword ptr [{a6} + 2*{lda}]",
            concat!($op, " zmm16, zmm30, zmm28"),
            concat!($op, " zmm17, zmm30, zmm29"),
            "vbroadcastss zmm31, dword ptr [{a9}]",
            concat!($op, " zmm18, zmm31, zmm28"),
            concat!($op, " zmm19, zmm31, zmm29"),
            "vbroadcastss zmm30, dword ptr [{a9} + {lda}]",
            concat!($op, " zmm20, zmm30, zmm28"),
            concat!($op, " zmm21, zmm30, zmm29"),
            "vbroadcastss zmm31, dword ptr [{a9} + 2*{lda}]",
            concat!($op, " zmm22, zmm31, zmm28"),
            concat!($op, " zmm23, zmm31, zmm29"),
            "vbroadcastss zmm30, dword ptr [{a12}]",
            concat!($op, " zmm24, zmm30, zmm28"),
            concat!($op, " zmm25, zmm30, zmm29"),
            "vbroadcastss zmm31, dword ptr [{a12} + {lda}]",
            concat!($op, " zmm26, zmm31, zmm28"),
            concat!($op, " zmm27, zmm31, zmm29"),
            "add {a}, 4",
            "add {a3}, 4",
            "add {a6}, 4",
            "add {a9}, 4",
            "add {a12}, 4",
            "add {b}, 128",
            "dec {n}",
            "jnz 2b",
            a = inout(reg) $a => _,
            lda = in(reg) $lda_bytes,
            b = inout(reg) $b => _,
            n = inout(reg) $kc => _,
            a3 = out(reg) _,
            a6 = out(reg) _,
            a9 = out(reg) _,
            a12 = out(reg) _,
            inout("zmm0") $acc[0][0],
            inout("zmm1") $acc[0][1],
            inout("zmm2") $acc[1][0],
            inout("zmm3") $acc[1][1],
            inout("zmm4") $acc[2][0],
            inout("zmm5") $acc[2][1],
            inout("zmm6") $acc[3][0],
            inout("zmm7") $acc[3][1],
            inout("zmm8") $acc[4][0],
            inout("zmm9") $acc[4][1],
            inout("zmm10") $acc[5][0],
            inout("zmm11") $acc[5][1],
            inout("zmm12") $acc[6][0],
            inout("zmm13") $acc[6][1],
            inout("zmm14") $acc[7][0],
            inout("zmm15") $acc[7][1],
            inout("zmm16") $acc[8][0],
            inout("zmm17") $acc[8][1],
            inout("zmm18") $acc[9][0],
            inout("zmm19") $acc[9][1],
            inout("zmm20") $acc[10][0],
            inout("zmm21") $acc[10][1],
            inout("zmm22") $acc[11][0],
            inout("zmm23") $acc[11][1],
            inout("zmm24") $acc[12][0],
            inout("zmm25") $acc[12][1],
            inout("zmm26") $acc[13][0],
            inout("zmm27") $acc[13][1],
            out("zmm28") _,
            out("zmm29") _,
            out("zmm30") _,
            out("zmm31") _,
            options(nostack, readonly),
        )
    };
}
#[cfg(target_arch = "x86_64")]
pub(crate) use inner14_asm;

#[cfg(target_arch = "x86_64")]
pub mod amx;
#[cfg(target_arch = "x86_64")]
pub mod avx2;
pub mod avx2_tables;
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
