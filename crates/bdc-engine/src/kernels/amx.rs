//! AMX-INT8 binary convolution: the ±1 dot products as int8 tile products (`TDPBSSD`, 16 × 16
//! int32 results from 16 × 64 by 64 × 16 int8 tiles, 16 384 multiply-adds per instruction).
//! ±1 and 0 are exact in int8 and the sums exact in int32, so the results are the same
//! integers as the popcount kernels and `bconv::reference`, bit for bit.
//!
//! Layouts:
//! - activations: each image's packed signs are expanded once per conv into int8 NHWC with a
//!   zero border of `pad` pixels and channels padded to 64 (`Expanded`). A padded tap reads a 0
//!   there, so it contributes 0 exactly as the reference's padding after the sign does; a
//!   16-row A tile is 16 output pixels (row stride `stride × channels` bytes) × 64 channels;
//! - weights: int8 in the tile layout `TDPBSSD` reads (`[16-channel block][tap][64-channel
//!   chunk][k/4][16 channels][4]`), ±1, and 0 for an exactly-zero latent weight (so no
//!   correction pass is needed) and for padding channels;
//! - results: the C tiles are stored straight into the row buffer `wo × co_pad` the fused
//!   output step reads (rows past `wo` are scratch).
//!
//! A 2 × 2 register blocking (two pixel tiles × two channel tiles, four accumulators) loads
//! four tiles per four products. AMX intrinsics are nightly-only in Rust, so the tile
//! instructions are stable `asm!`. Linux needs the process to ask for the tile-data state
//! (`arch_prctl(ARCH_REQ_XCOMP_PERM)`) before the first tile instruction: `Isa::supported`
//! does that once.
use super::BconvGeom;
use std::arch::asm;
use std::arch::x86_64::*;

/// Output pixels per A tile and channels per C tile.
pub const TILE: usize = 16;
/// Pixels per block (two A tiles).
pub const PIXELS: usize = 2 * TILE;

/// The 64-byte tile configuration (`LDTILECFG` palette 1): tiles 0–3 accumulators
/// (16 × 16 int32), 4–5 activations, 6–7 weights (16 rows × 64 bytes each).
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

/// Loads the tile configuration on this thread.
///
/// # Safety
/// The CPU must have AMX-TILE and the process the tile-data permission.
#[inline]
pub unsafe fn configure() {
    let mut cfg = TileConfig { palette: 1, start_row: 0, reserved: [0; 14], colsb: [0; 16], rows: [0; 16] };
    for t in 0..8 {
        cfg.colsb[t] = 64;
        cfg.rows[t] = 16;
    }
    asm!("ldtilecfg [{0}]", in(reg) &cfg, options(nostack, readonly));
}

/// Releases the tile state of this thread.
///
/// # Safety
/// As [`configure`].
#[inline]
pub unsafe fn release() {
    asm!("tilerelease", options(nostack, nomem));
}

/// One image's signs as int8 ±1, NHWC, with a zero border and channels padded to 64.
pub struct Expanded {
    pub data: Vec<i8>,
    /// Padded width (`w + 2·pad`).
    pub wp: usize,
    /// Bytes per pixel (`words × 64`).
    pub cb: usize,
}

/// Expands `image` (packed signs of one image, `g.words` words per pixel) into int8. Slack
/// after the last row lets the last pixel block's tile loads (output columns past `wo`, which
/// are discarded) stay inside the buffer.
///
/// # Safety
/// The CPU must have AVX-512 BW.
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn expand(image: &[u64], g: &BconvGeom, out: &mut Expanded) {
    let (wp, hp, cb) = (g.w + 2 * g.pad, g.h + 2 * g.pad, g.words * 64);
    let slack = (PIXELS * g.stride + g.k) * cb;
    out.wp = wp;
    out.cb = cb;
    out.data.clear();
    out.data.resize(hp * wp * cb + slack, 0);
    let plus = _mm512_set1_epi8(1);
    let minus = _mm512_set1_epi8(-1);
    for y in 0..g.h {
        for x in 0..g.w {
            let src = &image[g.pixel(y, x)..][..g.words];
            let dst = out.data.as_mut_ptr().add(((y + g.pad) * wp + x + g.pad) * cb);
            for (j, &word) in src.iter().enumerate() {
                // A set bit is a negative sign.
                _mm512_storeu_si512(dst.add(j * 64) as *mut _, _mm512_mask_blend_epi8(word, plus, minus));
            }
        }
    }
}

/// The int8 tile layout of binary weights (see the module doc). `sign(o, i, tap)` gives ±1 or 0.
pub fn pack_weights(co_pad: usize, co: usize, ci: usize, k: usize, words: usize, sign: impl Fn(usize, usize, usize) -> i8) -> Vec<i8> {
    let taps = k * k;
    let mut out = vec![0i8; co_pad * taps * words * 64];
    for blk in 0..co_pad / TILE {
        for t in 0..taps {
            for j in 0..words {
                let base = ((blk * taps + t) * words + j) * 1024;
                for r in 0..16 {
                    for n in 0..TILE {
                        let o = blk * TILE + n;
                        for q in 0..4 {
                            let i = j * 64 + r * 4 + q;
                            if o < co && i < ci {
                                out[base + r * 64 + n * 4 + q] = sign(o, i, t);
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

/// One step of the 2 × 2 blocking: loads two activation tiles (rows `sa` bytes apart) into
/// tmm4–5 and two weight tiles (64-byte rows) into tmm6–7, then the four products `$op`
/// (`tdpbssd` for int8, `tdpbf16ps` for bf16) into the accumulators tmm0–3.
macro_rules! step_2x2 {
    ($op:literal, $a0:expr, $a1:expr, $b0:expr, $b1:expr, $sa:expr) => {
        asm!(
            "tileloadd tmm4, [{a0} + {sa}*1]",
            "tileloadd tmm5, [{a1} + {sa}*1]",
            "tileloadd tmm6, [{b0} + {sb}*1]",
            "tileloadd tmm7, [{b1} + {sb}*1]",
            concat!($op, " tmm0, tmm4, tmm6"),
            concat!($op, " tmm1, tmm4, tmm7"),
            concat!($op, " tmm2, tmm5, tmm6"),
            concat!($op, " tmm3, tmm5, tmm7"),
            a0 = in(reg) $a0,
            a1 = in(reg) $a1,
            b0 = in(reg) $b0,
            b1 = in(reg) $b1,
            sa = in(reg) $sa,
            sb = in(reg) 64usize,
            options(nostack, readonly),
        )
    };
}

/// Stores the four accumulator tiles (2 × 2 blocks of 16 × 16 32-bit values) at `c`, whose
/// rows are `row` elements apart: `tmm0` at the top left, `tmm1` right of it, `tmm2` and
/// `tmm3` 16 rows below.
///
/// # Safety
/// The tiles must hold results and `c` must have room for 32 rows of `row` elements.
#[inline(always)]
unsafe fn store_accumulators<T>(c: *mut T, row: usize) {
    asm!(
        "tilestored [{c00} + {sc}*1], tmm0",
        "tilestored [{c01} + {sc}*1], tmm1",
        "tilestored [{c10} + {sc}*1], tmm2",
        "tilestored [{c11} + {sc}*1], tmm3",
        c00 = in(reg) c,
        c01 = in(reg) c.add(TILE),
        c10 = in(reg) c.add(TILE * row),
        c11 = in(reg) c.add(TILE * row + TILE),
        sc = in(reg) row * 4,
        options(nostack),
    );
}

/// Dot products of output row `oy` into `out` (`⌈wo/32⌉·32 × co_pad` int32; rows past `wo`
/// are scratch). Channel-block pairs outermost, then pixel blocks, the whole reduction
/// (taps × 64-channel chunks) innermost in the four accumulators.
///
/// Measured here (BENCHMARKS.md): every `TDPBSSD` needs one fresh tile load (2 × 2 blocking
/// is the most that 8 tiles allow), and a tile load costs about as much as the product, so
/// this kernel sustains ≈ 1.1 T int8 MAC/s per core even with all data in L1, about the
/// VPOPCNTDQ kernel's rate (which moves 8× fewer bytes per MAC). It is kept as an exact,
/// tested path (`--isa amx`) but is not the default.
///
/// # Safety
/// The CPU must have AMX-INT8, the tiles must be configured on this thread ([`configure`]),
/// `x` must be this image expanded for `g`, `w` the packed weights for `g`, and `g.co_pad` a
/// multiple of 32.
pub unsafe fn bconv_row(x: &Expanded, w: &[i8], g: &BconvGeom, oy: usize, out: &mut [i32]) {
    debug_assert_eq!(g.co_pad % (2 * TILE), 0);
    debug_assert!(out.len() >= g.wo.div_ceil(PIXELS) * PIXELS * g.co_pad);
    let taps = g.k * g.k;
    let a_stride = g.stride * x.cb;
    let tile_bytes = 1024;
    for blk in (0..g.co_pad / TILE).step_by(2) {
        let w0 = w.as_ptr().add(blk * taps * g.words * tile_bytes);
        let w1 = w0.add(taps * g.words * tile_bytes);
        for ox in (0..g.wo).step_by(PIXELS) {
            asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
            for ky in 0..g.k {
                let row = x.data.as_ptr().add((oy * g.stride + ky) * x.wp * x.cb);
                for kx in 0..g.k {
                    let t = ky * g.k + kx;
                    let a0 = row.add((ox * g.stride + kx) * x.cb);
                    let a1 = a0.add(TILE * a_stride);
                    for j in 0..g.words {
                        let b0 = w0.add((t * g.words + j) * tile_bytes);
                        let b1 = w1.add((t * g.words + j) * tile_bytes);
                        step_2x2!("tdpbssd", a0.add(j * 64), a1.add(j * 64), b0, b1, a_stride);
                    }
                }
            }
            store_accumulators(out.as_mut_ptr().add(ox * g.co_pad + blk * TILE), g.co_pad);
        }
    }
}

/// Whether this CPU and OS can run tile instructions: CPUID's AMX-TILE and AMX-INT8, the
/// OS's XCR0 tile state, and (Linux) the tile-data permission for this process, requested
/// on the first call; the answer is kept for the process.
pub fn detect() -> bool {
    static DETECTED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *DETECTED.get_or_init(detect_once)
}

fn detect_once() -> bool {
    let leaf7 = __cpuid_count(7, 0);
    let (tile, int8) = (leaf7.edx >> 24 & 1 == 1, leaf7.edx >> 25 & 1 == 1);
    let leaf1 = __cpuid(1);
    let osxsave = leaf1.ecx >> 27 & 1 == 1;
    if !(tile && int8 && osxsave) {
        return false;
    }
    let (lo, hi): (u32, u32);
    // SAFETY: XGETBV is available when OSXSAVE is set (checked above).
    unsafe { asm!("xgetbv", in("ecx") 0u32, out("eax") lo, out("edx") hi, options(nomem, nostack)) };
    let xcr0 = (hi as u64) << 32 | lo as u64;
    if xcr0 >> 17 & 3 != 3 {
        return false;
    }
    request_tile_permission()
}

#[cfg(target_os = "linux")]
fn request_tile_permission() -> bool {
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: arch_prctl(ARCH_REQ_XCOMP_PERM) only changes this process's permitted XSAVE
    // features; the syscall clobbers rcx and r11.
    unsafe {
        asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        )
    };
    ret == 0
}

#[cfg(not(target_os = "linux"))]
fn request_tile_permission() -> bool {
    // Other systems grant the tile state with XCR0 (checked by the caller) or not at all;
    // without a way to ask, AMX is used only where the OS enabled it.
    true
}

/// f32 → bf16 with round-to-nearest-even (NaN is not expected in activations or weights: the
/// loaders refuse non-finite weights).
#[inline]
pub fn bf16(x: f32) -> u16 {
    let b = x.to_bits();
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

/// Rows of f32 (`rows × k`, row stride `k`) into bf16 rows of `kpad` (zero-padded).
///
/// # Safety
/// The CPU must have AVX-512 F and BW; `out` holds `rows × kpad` values.
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn rows_to_bf16(x: &[f32], rows: usize, k: usize, kpad: usize, out: &mut [u16]) {
    for r in 0..rows {
        let dst = &mut out[r * kpad..(r + 1) * kpad];
        to_bf16(&x[r * k..(r + 1) * k], &mut dst[..k]);
        dst[k..].fill(0);
    }
}

/// `src` rounded to bf16 into `dst` (the same length), 16 at a time (see [`bf16`]).
///
/// # Safety
/// The CPU must have AVX-512 F and BW.
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn to_bf16(src: &[f32], dst: &mut [u16]) {
    debug_assert_eq!(src.len(), dst.len());
    let round = _mm512_set1_epi32(0x7FFF);
    let one = _mm512_set1_epi32(1);
    let mut c = 0;
    while c < src.len() {
        let n = (src.len() - c).min(16);
        let m: __mmask16 = if n == 16 { 0xffff } else { (1u32 << n) as u16 - 1 };
        let v = _mm512_maskz_loadu_epi32(m, src.as_ptr().add(c) as *const i32);
        let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(v), one);
        let b = _mm512_srli_epi32::<16>(_mm512_add_epi32(_mm512_add_epi32(v, round), lsb));
        let packed = _mm512_cvtepi32_epi16(b);
        if n == 16 {
            // A plain 256-bit store: the masked one (`_mm256_mask_storeu_epi16`) needs
            // AVX512-VL, and without it enabled here it was not inlined (a call per 16 values:
            // 2 % of a bf16 frame on Zen 5, beside this loop's own 3 %).
            _mm256_storeu_si256(dst.as_mut_ptr().add(c) as *mut __m256i, packed);
        } else {
            let mut tail = [0u16; 16];
            _mm256_storeu_si256(tail.as_mut_ptr() as *mut __m256i, packed);
            dst[c..c + n].copy_from_slice(&tail[..n]);
        }
        c += 16;
    }
}

/// Float conv weights `[k][co]` (K × N, row-major) as bf16 tiles for `TDPBF16PS`:
/// `[16-channel block][32-deep K chunk][16 rows (K pairs)][16 channels][2]`, zero-padded to
/// `kpad` (a multiple of 32) and `copad` (a multiple of 32).
pub fn pack_bf16_weights(w: &[f32], kdim: usize, co: usize) -> (Vec<u16>, usize, usize) {
    let (kpad, copad) = (kdim.div_ceil(32) * 32, co.div_ceil(32) * 32);
    let mut out = vec![0u16; kpad * copad];
    for blk in 0..copad / TILE {
        for kc in 0..kpad / 32 {
            let base = (blk * (kpad / 32) + kc) * 512;
            for r in 0..16 {
                for n in 0..TILE {
                    let o = blk * TILE + n;
                    for q in 0..2 {
                        let k = kc * 32 + 2 * r + q;
                        if o < co && k < kdim {
                            out[base + r * 32 + n * 2 + q] = bf16(w[k * co + o]);
                        }
                    }
                }
            }
        }
    }
    (out, kpad, copad)
}

/// `C = A·B` in bf16 with f32 accumulation (`TDPBF16PS`): `a` is `rows_pad × kpad` bf16
/// (row-major, `rows_pad` a multiple of 32), `b` from [`pack_bf16_weights`], `c` receives
/// `rows_pad × copad` f32 (row stride `copad`).
///
/// # Safety
/// The CPU must have AMX-BF16 and the tiles must be configured on this thread ([`configure`]);
/// the slices must have the sizes above.
pub unsafe fn gemm_bf16(a: &[u16], b: &[u16], rows_pad: usize, kpad: usize, copad: usize, c: &mut [f32]) {
    debug_assert!(a.len() >= rows_pad * kpad && b.len() >= kpad * copad && c.len() >= rows_pad * copad);
    let sa = kpad * 2;
    let chunks = kpad / 32;
    for blk in (0..copad / TILE).step_by(2) {
        let b0 = b.as_ptr().add(blk * chunks * 512);
        let b1 = b0.add(chunks * 512);
        for r0 in (0..rows_pad).step_by(PIXELS) {
            let a0 = a.as_ptr().add(r0 * kpad);
            let a1 = a0.add(TILE * kpad);
            asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem));
            for kc in 0..chunks {
                step_2x2!("tdpbf16ps", a0.add(kc * 32), a1.add(kc * 32), b0.add(kc * 512), b1.add(kc * 512), sa);
            }
            store_accumulators(c.as_mut_ptr().add(r0 * copad + blk * TILE), copad);
        }
    }
}

/// Whether the CPU has AMX-BF16 (besides what [`detect`] checks).
pub fn detect_bf16() -> bool {
    __cpuid_count(7, 0).edx >> 22 & 1 == 1 && detect()
}
