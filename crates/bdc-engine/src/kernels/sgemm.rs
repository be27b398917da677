//! The f32 GEMM of the float convs (issue 11, "a float path at least as fast as ONNX Runtime"):
//! `C = epilogue(bias + A·W)` with `A` the im2col rows (or a 1×1's input pixels), `W` the
//! conv's folded weights prepacked once at load, and the bias, residual and ReLU applied in
//! registers before the one store of each output (no second pass over `C`).
//!
//! Layout and blocking (the MLAS / BLIS recipe):
//! - weights in panels of [`NR`] = 32 output channels, `[panel][k][32]`, the last panel zero
//!   padded, so a K-block of a panel is one contiguous `kc × 32` run that stays in L1 while
//!   the row blocks stream past it;
//! - `A` is read in place (row stride `lda`), one broadcast per row and k;
//! - on AVX-512 a 12 × 32 register tile (24 accumulators, two weight vectors; 14 rows made
//!   LLVM spill accumulators in the inner loop); K in blocks of
//!   [`KC`], the partial sums parked in `C` between blocks.
//!
//! Every output is `fma(a_k, w_k, …fma(a_0, w_0, bias))` in k order, then `+ residual`, then
//! the ReLU, on every kernel: the AVX-512 kernel, the portable kernel built for AVX2 + FMA, the
//! portable kernel's plain build (`f32::mul_add`, exact on any CPU) and [`reference`] give the
//! same bits, which the tests assert. Which kernel and K block a path runs is the kernel
//! table's choice (`kernels::table`), made once per CPU.
use super::table::SgemmKernel;
#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;
use std::mem::MaybeUninit;
use std::ops::Range;

/// Output channels per weight panel.
pub const NR: usize = 32;
/// The largest K block a table uses (`kernels::table::Blocking`; Sapphire Rapids' 48 KiB L1d
/// takes it: a `KC × 32` panel slice is 32 KiB, in L1 beside the A rows it meets).
pub const KC: usize = 256;
/// Rows per AVX-512 register tile.
const MR: usize = 14;
/// Rows per AVX2 register tile.
const MR_AVX2: usize = 6;
/// Rows per portable register tile.
const MR_PORTABLE: usize = 4;

/// `w` (`k × co`, row-major: `[tap][ci][co]` for a conv) as `[panel][k][NR]` panels.
pub fn pack(w: &[f32], k: usize, co: usize) -> Vec<f32> {
    assert_eq!(w.len(), k * co, "sgemm::pack: weights are not k × co");
    let panels = co.div_ceil(NR);
    let mut p = vec![0.0f32; panels * k * NR];
    for kk in 0..k {
        for o in 0..co {
            p[((o / NR) * k + kk) * NR + o % NR] = w[kk * co + o];
        }
    }
    p
}

/// The inverse of [`pack`]: `k × co` row-major.
pub fn unpack(p: &[f32], k: usize, co: usize) -> Vec<f32> {
    let mut w = vec![0.0f32; k * co];
    for kk in 0..k {
        for o in 0..co {
            w[kk * co + o] = p[((o / NR) * k + kk) * NR + o % NR];
        }
    }
    w
}

/// Row `kk` of the packed weights, panel by panel: `co` values in order.
pub fn row(p: &[f32], k: usize, co: usize, kk: usize) -> impl Iterator<Item = &[f32]> {
    (0..co.div_ceil(NR)).map(move |panel| {
        let start = (panel * k + kk) * NR;
        &p[start..start + NR.min(co - panel * NR)]
    })
}

/// One GEMM: `c[r][o] = relu?(bias[o] + Σ_k a[r·lda + k]·W[k][o] + residual[r][o])` for
/// `rows × co`, `c` and `residual` row-major with row stride `co`.
pub struct Gemm<'a> {
    pub a: &'a [f32],
    pub lda: usize,
    pub rows: usize,
    pub k: usize,
    pub co: usize,
    /// [`pack`]ed weights.
    pub panels: &'a [f32],
    pub bias: &'a [f32],
    pub residual: Option<&'a [f32]>,
    pub relu: bool,
}

impl Gemm<'_> {
    /// The sizes every run needs; `a_cols` is how many K columns `a` holds (all `k` for
    /// [`run_with`](Self::run_with), one block's for [`run_k_block`](Self::run_k_block)).
    fn check(&self, c: &[MaybeUninit<f32>], a_cols: usize) {
        let (rows, k, co) = (self.rows, self.k, self.co);
        // k = 0 would leave C unwritten (the first K-block writes it) and the AVX-512 loop's
        // trip count would wrap to 2^64: refused, so every accepted input is sound.
        assert!(k > 0, "sgemm: k = 0 (an empty reduction)");
        assert!(rows == 0 || self.a.len() >= (rows - 1) * self.lda + a_cols, "sgemm: A too small for its {a_cols} K columns");
        assert!(self.lda >= a_cols, "sgemm: lda {} < the {a_cols} K columns A holds", self.lda);
        assert_eq!(self.panels.len(), co.div_ceil(NR) * k * NR, "sgemm: weights are not packed k × co");
        assert_eq!(self.bias.len(), co, "sgemm: bias length");
        assert!(c.len() >= rows * co, "sgemm: C too small");
        if let Some(r) = self.residual {
            assert!(r.len() >= rows * co, "sgemm: residual too small");
        }
    }

    /// Runs on the kernel and K block of the table's best path for this CPU
    /// (single-threaded; callers split the rows).
    pub fn run(&self, c: &mut [f32]) {
        let k = super::table::Kernels::for_isa(crate::Isa::best());
        self.run_with(k.sgemm, k.blocking.f32_kc, as_uninit(c))
    }

    /// Runs `kernel` (the kernel table's choice for a path) with K blocks of `kc`. A kernel
    /// this CPU cannot run is clamped to one it can (every kernel gives the same bits). `c`
    /// need not be initialised: the first K-block writes every `rows × co` output before any
    /// is read, so a conv's output needs no zeroing first (that memset was 15 % of a ResNet
    /// 1×1 expansion).
    pub fn run_with(&self, kernel: SgemmKernel, kc: usize, c: &mut [MaybeUninit<f32>]) {
        self.check(c, self.k);
        assert!(kc > 0, "sgemm: K block of 0");
        self.dispatch(kernel, kc, 0..self.k, 0, c)
    }

    /// One K block of [`run_with`](Self::run_with)'s: K rows `k0 .. k0 + min(kc, k − k0)` of
    /// the weights against `a`, which holds just those K columns (at stride `lda`), into the
    /// partial sums in `c` (from the bias when `k0 = 0`; the residual and ReLU when it is the
    /// last block). Called for `k0 = 0, kc, 2·kc, …` it gives `run_with`'s bits: a conv then
    /// im2cols one K block at a time into a buffer that stays in L2 (a whole 3×3 im2col tile
    /// of 256 channels is 2.3 MiB, four times Zen 2's L2) instead of all K at once.
    pub fn run_k_block(&self, kernel: SgemmKernel, kc: usize, k0: usize, c: &mut [MaybeUninit<f32>]) {
        let k = self.k;
        assert!(kc > 0, "sgemm: K block of 0");
        assert!(k0 < k && k0.is_multiple_of(kc), "sgemm: K block start {k0} is not a multiple of {kc} below k = {k}");
        let kb = kc.min(k - k0);
        self.check(c, kb);
        self.dispatch(kernel, kc, k0..k0 + kb, k0, c)
    }

    /// The K blocks `ks` (multiples of `kc` from 0), A's column 0 being K index `a_col0`.
    fn dispatch(&self, kernel: SgemmKernel, kc: usize, ks: Range<usize>, a_col0: usize, c: &mut [MaybeUninit<f32>]) {
        #[cfg(target_arch = "x86_64")]
        {
            if kernel == SgemmKernel::Avx512 && std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: AVX-512 F is present; the sizes were checked by the caller.
                return unsafe { self.run_avx512(kc, ks, a_col0, c) };
            }
            if kernel != SgemmKernel::Portable && std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: AVX2 and FMA are present; the sizes were checked by the caller.
                return unsafe { self.run_avx2(kc, ks, a_col0, c) };
            }
            if std::arch::is_x86_feature_detected!("fma") {
                // SAFETY: FMA is present.
                return unsafe { self.run_portable_fma_only(kc, ks, a_col0, c) };
            }
        }
        self.run_portable(kc, ks, a_col0, c)
    }

    /// The portable loops with the `fma` instruction but not AVX2: what the scalar path runs
    /// on an x86 CPU with FMA. Without the instruction every `mul_add` is a libm call (exact,
    /// but a whole scalar-path network then took minutes), and an exact fused product is what
    /// keeps every path's f32 bits identical.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "fma")]
    unsafe fn run_portable_fma_only(&self, kc: usize, ks: Range<usize>, a_col0: usize, c: &mut [MaybeUninit<f32>]) {
        self.run_portable(kc, ks, a_col0, c)
    }

    /// The AVX2 + FMA kernel: each 32-channel panel as two 16-channel halves, 6 rows × 16
    /// channels per register tile (12 accumulators, two weight vectors, two broadcasts: all 16
    /// ymm registers, BLIS's Haswell shape), both halves of a row block in turn so that its A
    /// rows are read from L1 the second time. Before it the path ran the portable loops built
    /// for AVX2 (a 4 × 32 tile: 16 accumulators, no register left for the weights); this one
    /// runs at 80–90 % of the measured FMA ceiling on one Zen 2 core (BENCHMARKS.md).
    ///
    /// # Safety
    /// AVX2 and FMA; sizes checked by [`check`](Self::check).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_avx2(&self, kc_block: usize, ks: Range<usize>, a_col0: usize, c: &mut [MaybeUninit<f32>]) {
        let (rows, k, co) = (self.rows, self.k, self.co);
        let cp = c.as_mut_ptr() as *mut f32;
        for k0 in ks.clone().step_by(kc_block) {
            let kc = kc_block.min(k - k0.min(k));
            let first = k0 == 0;
            let last = k0 + kc_block >= k;
            for panel in 0..co.div_ceil(NR) {
                let o0 = panel * NR;
                let n = NR.min(co - o0);
                let b = self.panels.as_ptr().add((panel * k + k0) * NR);
                let half = |h: usize| {
                    let nh = n.saturating_sub(h * 16).min(16);
                    Tile8 {
                        b: b.add(h * 16),
                        kc,
                        ldc: co,
                        masks: if nh == 16 { None } else { Some([lane_mask8(nh.min(8)), lane_mask8(nh.saturating_sub(8))]) },
                        bias: if first { Some(self.bias.as_ptr().wrapping_add(o0 + h * 16)) } else { None },
                        relu: last && self.relu,
                    }
                };
                let halves = [half(0), half(1)];
                let halves = &halves[..n.div_ceil(16)];
                let mut r0 = 0;
                while r0 < rows {
                    let m = MR_AVX2.min(rows - r0);
                    let a = self.a.as_ptr().add(r0 * self.lda + k0 - a_col0);
                    for (h, t) in halves.iter().enumerate() {
                        let col = r0 * co + o0 + h * 16;
                        let cr = cp.add(col);
                        let res = if last { self.residual.map(|r| r.as_ptr().add(col)) } else { None };
                        match m {
                            6 => micro_avx2::<6>(a, self.lda, cr, res, t),
                            5 => micro_avx2::<5>(a, self.lda, cr, res, t),
                            4 => micro_avx2::<4>(a, self.lda, cr, res, t),
                            3 => micro_avx2::<3>(a, self.lda, cr, res, t),
                            2 => micro_avx2::<2>(a, self.lda, cr, res, t),
                            _ => micro_avx2::<1>(a, self.lda, cr, res, t),
                        }
                    }
                    r0 += m;
                }
            }
        }
    }

    /// The portable loops: `f32::mul_add` per product, so the bits equal the FMA kernels' on
    /// any CPU (on an x86 CPU without the FMA instruction each is libm's exact, slow `fmaf`;
    /// ARM builds get NEON's fused multiply-add).
    #[inline(always)]
    fn run_portable(&self, kc_block: usize, ks: Range<usize>, a_col0: usize, c: &mut [MaybeUninit<f32>]) {
        let (rows, k, co) = (self.rows, self.k, self.co);
        for k0 in ks.clone().step_by(kc_block) {
            let kc = kc_block.min(k - k0.min(k));
            let (first, last) = (k0 == 0, k0 + kc_block >= k);
            for panel in 0..co.div_ceil(NR) {
                let o0 = panel * NR;
                let n = NR.min(co - o0);
                let b = &self.panels[(panel * k + k0) * NR..(panel * k + k0 + kc) * NR];
                for r0 in (0..rows).step_by(MR_PORTABLE) {
                    let m = MR_PORTABLE.min(rows - r0);
                    let mut acc = [[0.0f32; NR]; MR_PORTABLE];
                    for (r, acc) in acc.iter_mut().enumerate().take(m) {
                        for (j, s) in acc[..n].iter_mut().enumerate() {
                            // SAFETY: past the first K-block every output was written by it.
                            *s = if first { self.bias[o0 + j] } else { unsafe { c[(r0 + r) * co + o0 + j].assume_init() } };
                        }
                    }
                    for kk in 0..kc {
                        let w = &b[kk * NR..(kk + 1) * NR];
                        for (r, acc) in acc.iter_mut().enumerate().take(m) {
                            let av = self.a[(r0 + r) * self.lda + k0 - a_col0 + kk];
                            for (s, &wv) in acc.iter_mut().zip(w) {
                                *s = av.mul_add(wv, *s);
                            }
                        }
                    }
                    for (r, acc) in acc.iter_mut().enumerate().take(m) {
                        let dst = &mut c[(r0 + r) * co + o0..(r0 + r) * co + o0 + n];
                        if last {
                            epilogue(&mut acc[..n], self.residual.map(|x| &x[(r0 + r) * co + o0..]), self.relu);
                        }
                        for (d, &v) in dst.iter_mut().zip(&acc[..n]) {
                            d.write(v);
                        }
                    }
                }
            }
        }
    }

    /// # Safety
    /// AVX-512 F; sizes checked by [`check`](Self::check).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn run_avx512(&self, kc_block: usize, ks: Range<usize>, a_col0: usize, c: &mut [MaybeUninit<f32>]) {
        let (rows, k, co) = (self.rows, self.k, self.co);
        let cp = c.as_mut_ptr() as *mut f32;
        for k0 in ks.clone().step_by(kc_block) {
            let kc = kc_block.min(k - k0.min(k));
            let first = k0 == 0;
            let last = k0 + kc_block >= k;
            for panel in 0..co.div_ceil(NR) {
                let o0 = panel * NR;
                let n = NR.min(co - o0);
                let masks = [lane_mask(n.min(16)), lane_mask(n.saturating_sub(16))];
                let b = self.panels.as_ptr().add((panel * k + k0) * NR);
                let tile = Tile {
                    b,
                    kc,
                    ldc: co,
                    masks,
                    bias: if first { Some(self.bias.as_ptr().add(o0)) } else { None },
                    residual: if last { self.residual.map(|r| r.as_ptr().add(o0)) } else { None },
                    relu: last && self.relu,
                };
                let mut r0 = 0;
                while r0 < rows {
                    let m = MR.min(rows - r0);
                    let a = self.a.as_ptr().add(r0 * self.lda + k0 - a_col0);
                    let cr = cp.add(r0 * co + o0);
                    let res = tile.residual.map(|p| p.add(r0 * co));
                    match m {
                        14 => micro::<14>(a, self.lda, cr, res, &tile),
                        13 => micro::<13>(a, self.lda, cr, res, &tile),
                        12 => micro::<12>(a, self.lda, cr, res, &tile),
                        11 => micro::<11>(a, self.lda, cr, res, &tile),
                        10 => micro::<10>(a, self.lda, cr, res, &tile),
                        9 => micro::<9>(a, self.lda, cr, res, &tile),
                        8 => micro::<8>(a, self.lda, cr, res, &tile),
                        7 => micro::<7>(a, self.lda, cr, res, &tile),
                        6 => micro::<6>(a, self.lda, cr, res, &tile),
                        5 => micro::<5>(a, self.lda, cr, res, &tile),
                        4 => micro::<4>(a, self.lda, cr, res, &tile),
                        3 => micro::<3>(a, self.lda, cr, res, &tile),
                        2 => micro::<2>(a, self.lda, cr, res, &tile),
                        _ => micro::<1>(a, self.lda, cr, res, &tile),
                    }
                    r0 += m;
                }
            }
        }
    }
}

/// `&mut [f32]` as memory the kernels only write initialised values into.
pub fn as_uninit(c: &mut [f32]) -> &mut [MaybeUninit<f32>] {
    // SAFETY: same layout; a `MaybeUninit` view of initialised memory is only ever written
    // with initialised values here.
    unsafe { &mut *(c as *mut [f32] as *mut [MaybeUninit<f32>]) }
}

/// The inverse of [`as_uninit`]: a row every value of which has been written, as `f32`s.
///
/// # Safety
/// Every value of `c` must have been written.
pub unsafe fn assume_init(c: &mut [MaybeUninit<f32>]) -> &mut [f32] {
    &mut *(c as *mut [MaybeUninit<f32>] as *mut [f32])
}

/// `+ residual`, then the ReLU (the order of [`reference`]).
#[inline(always)]
fn epilogue(acc: &mut [f32], residual: Option<&[f32]>, relu: bool) {
    if let Some(r) = residual {
        for (s, &r) in acc.iter_mut().zip(r) {
            *s += r;
        }
    }
    if relu {
        for s in acc.iter_mut() {
            *s = s.max(0.0);
        }
    }
}

/// What one panel × K-block pass shares across its row blocks; `W` is the weights' element
/// (f32 here, bf16 pairs as `u16` in `avx512bf16`).
#[cfg(target_arch = "x86_64")]
pub(super) struct Tile<W> {
    pub(super) b: *const W,
    pub(super) kc: usize,
    pub(super) ldc: usize,
    pub(super) masks: [__mmask16; 2],
    /// Start from the bias (first K-block) instead of the partial sums in C.
    pub(super) bias: Option<*const f32>,
    /// The residual's first column of this panel (last K-block only).
    pub(super) residual: Option<*const f32>,
    pub(super) relu: bool,
}

/// The lanes of the first `n` of a vector's 16 channels.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) fn lane_mask(n: usize) -> __mmask16 {
    ((1u32 << n) - 1) as __mmask16
}

/// `M × 32` outputs over one K-block.
///
/// # Safety
/// AVX-512 F; `a` has `M` rows of `kc` at stride `lda`, `c` (and `residual`) `M` rows at
/// stride `ldc` with the masked columns in bounds.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn micro<const M: usize>(a: *const f32, lda: usize, c: *mut f32, residual: Option<*const f32>, t: &Tile<f32>) {
    let [m0, m1] = t.masks;
    let mut acc = [[_mm512_setzero_ps(); 2]; M];
    match t.bias {
        Some(bias) => {
            let (b0, b1) = (_mm512_maskz_loadu_ps(m0, bias), _mm512_maskz_loadu_ps(m1, bias.add(16)));
            for row in acc.iter_mut() {
                *row = [b0, b1];
            }
        }
        None => {
            for (r, row) in acc.iter_mut().enumerate() {
                let p = c.add(r * t.ldc);
                *row = [_mm512_maskz_loadu_ps(m0, p), _mm512_maskz_loadu_ps(m1, p.add(16))];
            }
        }
    }
    if M == 14 {
        // SAFETY: M is 14, so this is the same array.
        inner14(a, lda, t.b, t.kc, &mut *(acc.as_mut_ptr() as *mut [[__m512; 2]; 14]));
    } else {
        // Separate lo/hi arrays (not `acc` itself): with the nested array LLVM stored
        // accumulators to the stack on every k.
        let mut lo = [_mm512_setzero_ps(); M];
        let mut hi = [_mm512_setzero_ps(); M];
        let mut rows = [a; M];
        for r in 0..M {
            (lo[r], hi[r]) = (acc[r][0], acc[r][1]);
            rows[r] = a.add(r * lda);
        }
        for kk in 0..t.kc {
            let (w0, w1) = (_mm512_loadu_ps(t.b.add(kk * NR)), _mm512_loadu_ps(t.b.add(kk * NR + 16)));
            for r in 0..M {
                let av = _mm512_set1_ps(*rows[r].add(kk));
                lo[r] = _mm512_fmadd_ps(av, w0, lo[r]);
                hi[r] = _mm512_fmadd_ps(av, w1, hi[r]);
            }
        }
        for r in 0..M {
            acc[r] = [lo[r], hi[r]];
        }
    }
    let zero = _mm512_setzero_ps();
    for (r, row) in acc.iter_mut().enumerate() {
        if let Some(res) = residual {
            let p = res.add(r * t.ldc);
            row[0] = _mm512_add_ps(row[0], _mm512_maskz_loadu_ps(m0, p));
            row[1] = _mm512_add_ps(row[1], _mm512_maskz_loadu_ps(m1, p.add(16)));
        }
        if t.relu {
            row[0] = _mm512_max_ps(row[0], zero);
            row[1] = _mm512_max_ps(row[1], zero);
        }
        let p = c.add(r * t.ldc);
        _mm512_mask_storeu_ps(p, m0, row[0]);
        _mm512_mask_storeu_ps(p.add(16), m1, row[1]);
    }
}

/// The 14-row inner loop (`kernels::inner14_asm`, shared with the bf16 kernel).
///
/// # Safety
/// AVX-512 F; `kc ≥ 1`; `a` has 14 rows of `kc` floats at stride `lda`, `b` `kc × 32`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn inner14(a: *const f32, lda: usize, b: *const f32, kc: usize, acc: &mut [[__m512; 2]; 14]) {
    debug_assert!(kc >= 1);
    super::inner14_asm!("vfmadd231ps", a, lda * 4, b, kc, acc);
}

/// One 16-channel half of a panel × K-block pass of the AVX2 kernel.
#[cfg(target_arch = "x86_64")]
struct Tile8 {
    /// The half's first weight column (K steps `NR` floats apart).
    b: *const f32,
    kc: usize,
    ldc: usize,
    /// `None` for all 16 channels (plain loads and stores); the lanes of each 8-channel
    /// vector otherwise (masked moves are microcoded on AMD cores, so only a ragged last
    /// panel pays for them).
    masks: Option<[__m256i; 2]>,
    bias: Option<*const f32>,
    relu: bool,
}

/// The lanes of the first `n` of a ymm vector's 8 channels, as `vmaskmovps` reads them.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn lane_mask8(n: usize) -> __m256i {
    let lanes = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
    _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), lanes)
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn load16(p: *const f32, masks: Option<[__m256i; 2]>) -> [__m256; 2] {
    match masks {
        None => [_mm256_loadu_ps(p), _mm256_loadu_ps(p.add(8))],
        Some([m0, m1]) => [_mm256_maskload_ps(p, m0), _mm256_maskload_ps(p.add(8), m1)],
    }
}

#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn store16(p: *mut f32, masks: Option<[__m256i; 2]>, v: [__m256; 2]) {
    match masks {
        None => {
            _mm256_storeu_ps(p, v[0]);
            _mm256_storeu_ps(p.add(8), v[1]);
        }
        Some([m0, m1]) => {
            _mm256_maskstore_ps(p, m0, v[0]);
            _mm256_maskstore_ps(p.add(8), m1, v[1]);
        }
    }
}

/// `M × 16` outputs over one K-block (AVX2 + FMA).
///
/// # Safety
/// AVX2 + FMA; `a` has `M` rows of `kc` at stride `lda`, `c` (and `residual`) `M` rows at
/// stride `ldc` with the (masked) 16 columns in bounds; `t.b` has `kc` rows of 16 at stride `NR`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn micro_avx2<const M: usize>(a: *const f32, lda: usize, c: *mut f32, residual: Option<*const f32>, t: &Tile8) {
    let mut acc = [[_mm256_setzero_ps(); 2]; M];
    match t.bias {
        Some(bias) => {
            let b = load16(bias, t.masks);
            for row in acc.iter_mut() {
                *row = b;
            }
        }
        None => {
            for (r, row) in acc.iter_mut().enumerate() {
                *row = load16(c.add(r * t.ldc), t.masks);
            }
        }
    }
    if M == 6 {
        // SAFETY: M is 6, so this is the same array.
        inner6_avx2(a, lda, t.b, t.kc, &mut *(acc.as_mut_ptr() as *mut [[__m256; 2]; 6]));
    } else {
        let mut lo = [_mm256_setzero_ps(); M];
        let mut hi = [_mm256_setzero_ps(); M];
        for r in 0..M {
            (lo[r], hi[r]) = (acc[r][0], acc[r][1]);
        }
        for kk in 0..t.kc {
            let (w0, w1) = (_mm256_loadu_ps(t.b.add(kk * NR)), _mm256_loadu_ps(t.b.add(kk * NR + 8)));
            for r in 0..M {
                let av = _mm256_broadcast_ss(&*a.add(r * lda + kk));
                lo[r] = _mm256_fmadd_ps(av, w0, lo[r]);
                hi[r] = _mm256_fmadd_ps(av, w1, hi[r]);
            }
        }
        for r in 0..M {
            acc[r] = [lo[r], hi[r]];
        }
    }
    let zero = _mm256_setzero_ps();
    for (r, row) in acc.iter_mut().enumerate() {
        if let Some(res) = residual {
            let x = load16(res.add(r * t.ldc), t.masks);
            row[0] = _mm256_add_ps(row[0], x[0]);
            row[1] = _mm256_add_ps(row[1], x[1]);
        }
        if t.relu {
            row[0] = _mm256_max_ps(row[0], zero);
            row[1] = _mm256_max_ps(row[1], zero);
        }
        store16(c.add(r * t.ldc), t.masks, *row);
    }
}

/// The 6-row × 16-channel AVX2 inner loop in `asm!`, one K step per iteration: two 32-byte
/// weight loads, six broadcasts, twelve `vfmadd231ps`; rows 0–2 and 3–5 reached from two bases
/// with `lda` and `2·lda` addressing (no dependent address chain, as in `inner14_asm`).
///
/// # Safety
/// AVX2 + FMA; `kc ≥ 1`; `a` has 6 rows of `kc` floats at stride `lda`, `b` `kc` rows of 16
/// floats at stride `NR`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn inner6_avx2(a: *const f32, lda: usize, b: *const f32, kc: usize, acc: &mut [[__m256; 2]; 6]) {
    debug_assert!(kc >= 1);
    std::arch::asm!(
        "lea {a3}, [{a} + 2*{lda}]",
        "add {a3}, {lda}",
        "2:",
        "vmovups ymm12, [{b}]",
        "vmovups ymm13, [{b} + 32]",
        "vbroadcastss ymm14, dword ptr [{a}]",
        "vfmadd231ps ymm0, ymm14, ymm12",
        "vfmadd231ps ymm1, ymm14, ymm13",
        "vbroadcastss ymm15, dword ptr [{a} + {lda}]",
        "vfmadd231ps ymm2, ymm15, ymm12",
        "vfmadd231ps ymm3, ymm15, ymm13",
        "vbroadcastss ymm14, dword ptr [{a} + 2*{lda}]",
        "vfmadd231ps ymm4, ymm14, ymm12",
        "vfmadd231ps ymm5, ymm14, ymm13",
        "vbroadcastss ymm15, dword ptr [{a3}]",
        "vfmadd231ps ymm6, ymm15, ymm12",
        "vfmadd231ps ymm7, ymm15, ymm13",
        "vbroadcastss ymm14, dword ptr [{a3} + {lda}]",
        "vfmadd231ps ymm8, ymm14, ymm12",
        "vfmadd231ps ymm9, ymm14, ymm13",
        "vbroadcastss ymm15, dword ptr [{a3} + 2*{lda}]",
        "vfmadd231ps ymm10, ymm15, ymm12",
        "vfmadd231ps ymm11, ymm15, ymm13",
        "add {a}, 4",
        "add {a3}, 4",
        "add {b}, 128",
        "dec {n}",
        "jnz 2b",
        a = inout(reg) a => _,
        lda = in(reg) lda * 4,
        b = inout(reg) b => _,
        n = inout(reg) kc => _,
        a3 = out(reg) _,
        inout("ymm0") acc[0][0],
        inout("ymm1") acc[0][1],
        inout("ymm2") acc[1][0],
        inout("ymm3") acc[1][1],
        inout("ymm4") acc[2][0],
        inout("ymm5") acc[2][1],
        inout("ymm6") acc[3][0],
        inout("ymm7") acc[3][1],
        inout("ymm8") acc[4][0],
        inout("ymm9") acc[4][1],
        inout("ymm10") acc[5][0],
        inout("ymm11") acc[5][1],
        out("ymm12") _,
        out("ymm13") _,
        out("ymm14") _,
        out("ymm15") _,
        options(nostack, readonly),
    );
}

/// Plain reference: each output `fma` over k in order from the bias (as the kernels do, in
/// K-blocks whose partial sums round-trip through f32 exactly), then residual, then ReLU.
pub fn reference(g: &Gemm, c: &mut [f32]) {
    g.check(as_uninit(c), g.k);
    let w = unpack(g.panels, g.k, g.co);
    for r in 0..g.rows {
        for o in 0..g.co {
            let mut s = g.bias[o];
            for kk in 0..g.k {
                s = g.a[r * g.lda + kk].mul_add(w[kk * g.co + o], s);
            }
            let mut v = [s];
            epilogue(&mut v, g.residual.map(|x| &x[r * g.co + o..]), g.relu);
            c[r * g.co + o] = v[0];
        }
    }
}
