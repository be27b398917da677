//! Binary-weight 1 × 1 convs on real activations by table lookup (issue 24): a BDC unit's second
//! conv sees real activations with `±α` weights (spec §1.2, pitfall 1: "binconv1x1 … input is
//! REAL-valued"), so every output is `α_o · Σ_i s_oi x_i` with `s_oi = ±1`. A GEMM spends one
//! multiply-add per weight on it. Here each pixel's inputs are taken four channels at a time and
//! all sixteen signed sums `±x₀ ± x₁ ± x₂ ± x₃` are made once (a table of 16 per group), so an
//! output costs one table read and one add per four inputs instead of four multiply-adds: a
//! quarter of the arithmetic, and no multiplies, so the adds run on the pipes the GEMM's FMAs
//! leave idle. A BDC-T frame has about 22 G MACs of these convs, which the GEMM ran at the FMA
//! ceiling (BENCHMARKS.md, "Issue 24, seventh step": 1.2–1.9× faster by lookup on a Zen 3). The
//! idea is that of LUT-GEMM (Park et al., 2022) for binary-coded weights, at f32.
//!
//! **The arithmetic, which every path performs in this order** (so the scalar, AVX2 and AVX-512
//! paths give the same bits, as the engine's f32 paths must): for group `g` (channels
//! `4g … 4g + 3`) and entry `j` (bit `b` of `j` set: `+x_b`, else `−x_b`),
//! `T_g[j] = ((s₀x₀ + s₁x₁) + s₂x₂) + s₃x₃`; the output is
//! `fma(T_0[j_o0] + T_1[j_o1] + … (summed from group 0 up), |w_o|, bias_o)`. It differs from the
//! GEMM's `fma` chain by rounding only (`tests/sign_lut.rs` bounds both against f64).
use rayon::prelude::*;

/// Input channels per table group.
const GROUP: usize = 4;
/// Entries per group: every sign pattern of a group's four weights.
const ENTRIES: usize = 1 << GROUP;
/// Pixels per SIMD block of the AVX2 kernel (one ymm of f32).
pub const BLOCK: usize = 8;
/// Pixels per parallel task (and per call of the conv's `then`).
const TASK_PIXELS: usize = 256;
/// Groups per table chunk of the AVX2 kernel: 32 groups of eight pixels are a 16 KiB table,
/// which stays in L1 beside the offsets and partial sums (a whole table for 256 channels is
/// 32 KiB, Zen 3's whole L1, and its reads then come from L2 at half the rate).
const CHUNK_GROUPS: usize = 32;

/// Which implementation runs the lookups (a kernel-table field, `kernels::table`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SignLutKernel {
    /// Plain loops, one pixel at a time: the reference, and the scalar path's kernel.
    Portable,
    /// Eight pixels per ymm, AVX2 (the AVX-512 paths run it too: its adds are the bound, not
    /// the vector width, and the same bits follow either way).
    Avx2,
}

impl SignLutKernel {
    pub fn name(self) -> &'static str {
        match self {
            SignLutKernel::Portable => "portable",
            SignLutKernel::Avx2 => "avx2",
        }
    }
}

/// A 1 × 1 conv whose weights are all `±|w_o|` (or exactly 0 in a few outputs), ready for
/// lookups.
#[derive(Debug, Clone, PartialEq)]
pub struct SignLut {
    pub ci: usize,
    pub co: usize,
    /// Table entry `j` of output `o`, group `g` (bit `b` of `j`: the weight from input
    /// `4g + b` is positive), as the byte offset `(g·16 + j)·32` into an eight-pixel block's
    /// table, stored `[o / 8][g][o % 8]` so that one group's eight outputs are adjacent (the
    /// AVX2 kernel); the portable kernel's one-pixel table index `g·16 + j` is the offset / 32.
    offsets: Vec<u32>,
    mags: Vec<f32>,
    bias: Vec<f32>,
    /// The outputs with an exactly-zero weight (`sign(0) = 0` in the authors' binarizer, spec
    /// §1.2), which no table entry holds: the kernels compute them as if the zeros were `+`,
    /// and [`direct`](Self::direct) then overwrites them with their plain signed sums.
    direct: Vec<DirectOutput>,
}

/// One output computed by its plain signed sum: `Σ ±x_i` over its non-zero weights in input
/// order (`0.0` when it has none), then `fma(·, |w_o|, bias_o)`, the same steps on every path.
#[derive(Debug, Clone, PartialEq)]
struct DirectOutput {
    o: usize,
    /// `(input, positive)` of each non-zero weight, by input.
    terms: Vec<(u32, bool)>,
}

/// At most one output in this many may have zero weights: each costs `ci` adds a pixel beside
/// the tables' `ci / 4`, so a conv with more runs its GEMM instead.
const DIRECT_SHARE: usize = 8;

impl SignLut {
    /// From the signs of a 1 × 1's weights (`positive(i, o)`: the weight from input `i` to
    /// output `o` is `+mags[o]`, else `−mags[o]`). `None` where the shape does not suit the
    /// tables: input channels not a multiple of 4 or output channels not a multiple of 8.
    pub fn new(ci: usize, co: usize, positive: impl Fn(usize, usize) -> bool, mags: &[f32], bias: &[f32]) -> Option<Self> {
        Self::with_zeros(ci, co, positive, |_, _| false, mags, bias)
    }

    /// As [`new`](Self::new), where `zero(i, o)` marks the weights that are exactly 0 (their
    /// `positive` is not read). Their outputs run by plain sums ([`DirectOutput`]); `None`
    /// also where more than one output in [`DIRECT_SHARE`] has a zero (the GEMM is then the
    /// faster way).
    pub fn with_zeros(
        ci: usize,
        co: usize,
        positive: impl Fn(usize, usize) -> bool,
        zero: impl Fn(usize, usize) -> bool,
        mags: &[f32],
        bias: &[f32],
    ) -> Option<Self> {
        if ci == 0 || co == 0 || !ci.is_multiple_of(GROUP) || !co.is_multiple_of(BLOCK) || mags.len() != co || bias.len() != co {
            return None;
        }
        let groups = ci / GROUP;
        let mut offsets = vec![0u32; co * groups];
        let mut direct = Vec::new();
        for o in 0..co {
            let has_zero = (0..ci).any(|i| zero(i, o));
            if has_zero {
                if (direct.len() + 1) * DIRECT_SHARE > co {
                    return None;
                }
                let terms = (0..ci).filter(|&i| !zero(i, o)).map(|i| (i as u32, positive(i, o))).collect();
                direct.push(DirectOutput { o, terms });
            }
            for g in 0..groups {
                let j: usize = (0..GROUP).map(|b| ((zero(GROUP * g + b, o) || positive(GROUP * g + b, o)) as usize) << b).sum();
                offsets[slot(groups, o, g)] = ((g * ENTRIES + j) * BLOCK * 4) as u32;
            }
        }
        Some(SignLut { ci, co, offsets, mags: mags.to_vec(), bias: bias.to_vec(), direct })
    }

    /// The outputs with zero weights of one pixel, by their plain sums, over what the kernels
    /// wrote there.
    ///
    /// # Safety
    /// `x` must hold the pixel's `ci` inputs (not overwritten by its outputs) and `out` its `co`
    /// outputs.
    unsafe fn direct(&self, x: *const f32, out: *mut f32) {
        for d in &self.direct {
            let mut terms = d.terms.iter().map(|&(i, positive)| {
                let v = *x.add(i as usize);
                if positive {
                    v
                } else {
                    -v
                }
            });
            let first = terms.next().unwrap_or(0.0);
            let s = terms.fold(first, |s, v| s + v);
            *out.add(d.o) = s.mul_add(self.mags[d.o], self.bias[d.o]);
        }
    }

    fn groups(&self) -> usize {
        self.ci / GROUP
    }

    /// The conv on `rows` pixels of `x` (`rows × ci`) into `out` (`rows × co`), on all
    /// threads, then `then(first_pixel, rows)` on each finished task's rows, as
    /// `FloatConv::forward_then` does.
    pub fn forward_then(&self, kernel: SignLutKernel, x: &[f32], rows: usize, out: &mut [f32], then: &(dyn Fn(usize, &mut [f32]) + Sync)) {
        assert!(x.len() >= rows * self.ci && out.len() >= rows * self.co, "sign LUT: buffers for {rows} pixels");
        out[..rows * self.co].par_chunks_mut(TASK_PIXELS * self.co).enumerate().for_each_init(
            || vec![0.0f32; self.table_len()],
            |table, (t, dst)| {
                let p0 = t * TASK_PIXELS;
                let n = dst.len() / self.co;
                // SAFETY: `x` holds the task's `n` pixels from `p0`, `dst` their outputs, and the
                // two do not overlap (one is borrowed shared, the other exclusively).
                unsafe { self.run(kernel, x[p0 * self.ci..].as_ptr(), dst.as_mut_ptr(), n, table) };
                then(p0, dst);
            },
        );
    }

    /// [`forward_then`](Self::forward_then) written over its input (`ci == co`): each block
    /// of pixels is read into its table before its outputs are written.
    pub fn forward_in_place_then(&self, kernel: SignLutKernel, data: &mut [f32], rows: usize, then: &(dyn Fn(usize, &mut [f32]) + Sync)) {
        assert_eq!(self.ci, self.co, "sign LUT in place needs ci = co");
        assert!(data.len() >= rows * self.ci, "sign LUT: buffer for {rows} pixels");
        data[..rows * self.co].par_chunks_mut(TASK_PIXELS * self.co).enumerate().for_each_init(
            || vec![0.0f32; self.table_len()],
            |table, (t, rows_data)| {
                let n = rows_data.len() / self.co;
                let p = rows_data.as_mut_ptr();
                // SAFETY: input and output are the same `n` pixels; `run` reads a block's inputs
                // into the table before it writes that block's outputs.
                unsafe { self.run(kernel, p, p, n, table) };
                then(t * TASK_PIXELS, rows_data);
            },
        );
    }

    /// The conv written over `rows` pixels of `data` (`ci == co`) on the calling thread (its
    /// table in a per-thread buffer): for a caller that already runs in parallel, row by row
    /// (a BDC unit's first conv hands each output row here while it is in cache). The same
    /// per-pixel steps as [`forward_in_place_then`](Self::forward_in_place_then), so the same
    /// bits.
    pub fn rows_in_place(&self, kernel: SignLutKernel, data: &mut [f32], rows: usize) {
        assert_eq!(self.ci, self.co, "sign LUT in place needs ci = co");
        assert!(data.len() >= rows * self.ci, "sign LUT: buffer for {rows} pixels");
        thread_local! {
            static TABLE: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
        }
        TABLE.with(|t| {
            let mut table = t.borrow_mut();
            if table.len() < self.table_len() {
                table.resize(self.table_len(), 0.0);
            }
            let p = data.as_mut_ptr();
            // SAFETY: input and output are the same `rows` pixels (see `forward_in_place_then`);
            // the table holds `table_len()` floats.
            unsafe { self.run(kernel, p, p, rows, &mut table) };
        });
    }

    /// Floats of a task's scratch: one block's table (a chunk of groups of 8 or 16 pixels for
    /// the AVX2 kernels, every group for the portable one) and the AVX2 kernels' partial sums
    /// (`co × 16` at most).
    fn table_len(&self) -> usize {
        (self.groups() * ENTRIES * BLOCK).max(CHUNK_GROUPS16.min(self.groups()) * ENTRIES * 2 * BLOCK) + self.co * 2 * BLOCK
    }

    /// `n` pixels from `x` into `out` (which may be `x` itself).
    ///
    /// # Safety
    /// `x` must hold `n · ci` floats and `out` `n · co`; `table` at least `table_len()`.
    unsafe fn run(&self, kernel: SignLutKernel, x: *const f32, out: *mut f32, n: usize, table: &mut [f32]) {
        // The outputs with zero weights read the inputs after the kernels: in place, a copy.
        let saved: Vec<f32> =
            if !self.direct.is_empty() && std::ptr::eq(x, out) { std::slice::from_raw_parts(x, n * self.ci).to_vec() } else { Vec::new() };
        let src = if saved.is_empty() { x } else { saved.as_ptr() };
        self.run_tables(kernel, x, out, n, table);
        if !self.direct.is_empty() {
            for p in 0..n {
                self.direct(src.add(p * self.ci), out.add(p * self.co));
            }
        }
    }

    /// [`run`](Self::run) without the outputs of zero weights (the tables' values there).
    ///
    /// # Safety
    /// As [`run`](Self::run).
    unsafe fn run_tables(&self, kernel: SignLutKernel, x: *const f32, out: *mut f32, n: usize, table: &mut [f32]) {
        let full = match kernel {
            SignLutKernel::Portable => 0,
            SignLutKernel::Avx2 => n / BLOCK * BLOCK,
        };
        #[cfg(target_arch = "x86_64")]
        {
            // Sixteen pixels a block, then one block of eight (the same bits either way).
            let wide = if kernel == SignLutKernel::Avx2 { n / (2 * BLOCK) * 2 * BLOCK } else { 0 };
            for b in (0..wide).step_by(2 * BLOCK) {
                // SAFETY: the table row of `Avx2` is only built on a CPU with AVX2 and FMA.
                block16_avx2(self, x.add(b * self.ci), out.add(b * self.co), table.as_mut_ptr());
            }
            for b in (wide..full).step_by(BLOCK) {
                // SAFETY: as above.
                block_avx2(self, x.add(b * self.ci), out.add(b * self.co), table.as_mut_ptr());
            }
        }
        #[cfg(target_arch = "x86_64")]
        if kernel == SignLutKernel::Avx2 && full < n {
            // The last pixels (fewer than eight) as one block padded with zeros: each pixel's
            // outputs depend on its own inputs only, so the same bits as the portable steps, at
            // the block's speed (a BDC unit hands 100-pixel rows here: four pixels a row).
            let left = n - full;
            let mut pad_in = vec![0.0f32; BLOCK * self.ci];
            let mut pad_out = vec![0.0f32; BLOCK * self.co];
            std::ptr::copy_nonoverlapping(x.add(full * self.ci), pad_in.as_mut_ptr(), left * self.ci);
            // SAFETY: as above; the padded buffers hold one block.
            block_avx2(self, pad_in.as_ptr(), pad_out.as_mut_ptr(), table.as_mut_ptr());
            std::ptr::copy_nonoverlapping(pad_out.as_ptr(), out.add(full * self.co), left * self.co);
            return;
        }
        #[cfg(not(target_arch = "x86_64"))]
        let full = 0;
        for p in full..n {
            self.pixel_portable(x.add(p * self.ci), out.add(p * self.co), table);
        }
    }

    /// One pixel by the plain steps (the reference every kernel must equal, bit for bit).
    ///
    /// # Safety
    /// `x` must hold `ci` floats and `out` `co` (it may be `x`); `table` `groups · 16`.
    unsafe fn pixel_portable(&self, x: *const f32, out: *mut f32, table: &mut [f32]) {
        let groups = self.groups();
        for g in 0..groups {
            let v: [f32; GROUP] = std::array::from_fn(|b| *x.add(GROUP * g + b));
            let t = &mut table[g * ENTRIES..(g + 1) * ENTRIES];
            // Level by level, as the vector kernel builds them: entry `j` of a level adds
            // `±x_b` to entry `j mod 2^b` of the level before.
            t[0] = -v[0];
            t[1] = v[0];
            for (b, &xb) in v.iter().enumerate().skip(1) {
                let half = 1 << b;
                for j in 0..half {
                    t[half + j] = t[j] + xb;
                    t[j] -= xb;
                }
            }
        }
        let entry = |o: usize, g: usize| table[self.offsets[slot(groups, o, g)] as usize / (BLOCK * 4)];
        for o in 0..self.co {
            let mut s = entry(o, 0);
            for g in 1..groups {
                s += entry(o, g);
            }
            *out.add(o) = s.mul_add(self.mags[o], self.bias[o]);
        }
    }

    /// The plain reference over a whole input (`rows × ci` → `rows × co`).
    pub fn reference(&self, x: &[f32], rows: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; rows * self.co];
        let mut table = vec![0.0f32; self.groups() * ENTRIES];
        for p in 0..rows {
            // SAFETY: pixel `p`'s input and output rows are in bounds.
            unsafe {
                self.pixel_portable(x[p * self.ci..].as_ptr(), out[p * self.co..].as_mut_ptr(), &mut table);
                self.direct(x[p * self.ci..].as_ptr(), out[p * self.co..].as_mut_ptr());
            }
        }
        out
    }
}

/// Where output `o`'s offset for group `g` is in [`SignLut`]'s `offsets`.
fn slot(groups: usize, o: usize, g: usize) -> usize {
    ((o / BLOCK) * groups + g) * BLOCK + o % BLOCK
}

/// Eight pixels: their tables (`[g][j]` of eight lanes) a chunk of groups at a time, each
/// chunk's sums for eight outputs at a time (a chain of one load-and-add per group, carried
/// from chunk to chunk in `partial`), and after the last chunk the outputs transposed back
/// into the pixels' rows.
///
/// # Safety
/// The CPU must have AVX2 and FMA; `x` must hold 8 pixels of `ci`, `out` 8 of `co` (it may be
/// `x`: every input is read before the first output is written, which is in the last chunk);
/// `scratch` [`SignLut::table_len`] floats.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block_avx2(lut: &SignLut, x: *const f32, out: *mut f32, scratch: *mut f32) {
    use std::arch::x86_64::*;
    let (ci, co, groups) = (lut.ci, lut.co, lut.groups());
    let table = scratch;
    let partial = scratch.add(CHUNK_GROUPS.min(groups) * ENTRIES * BLOCK);
    for g0 in (0..groups).step_by(CHUNK_GROUPS) {
        let g1 = (g0 + CHUNK_GROUPS).min(groups);
        for g in g0..g1 {
            let level = group_levels(|p| x.add(p * ci + GROUP * g));
            let t = table.add((g - g0) * ENTRIES * BLOCK);
            for (j, v) in level.iter().enumerate() {
                _mm256_storeu_ps(t.add(j * BLOCK), *v);
            }
        }
        // The offsets are from group 0's entry: this chunk's table starts `g0` groups in.
        let base = (table as *const u8).wrapping_sub(g0 * ENTRIES * BLOCK * 4);
        let last = g1 == groups;
        for ob in 0..co / BLOCK {
            let offs = lut.offsets.as_ptr().add(ob * groups * BLOCK);
            let part = partial.add(ob * BLOCK * BLOCK);
            let mut acc = [_mm256_setzero_ps(); BLOCK];
            let from = if g0 == 0 {
                for (k, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_loadu_ps(base.add(*offs.add(k) as usize) as *const f32);
                }
                1
            } else {
                for (k, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_loadu_ps(part.add(k * BLOCK));
                }
                g0
            };
            for g in from..g1 {
                let o = offs.add(g * BLOCK);
                for (k, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_add_ps(*a, _mm256_loadu_ps(base.add(*o.add(k) as usize) as *const f32));
                }
            }
            if !last {
                for (k, a) in acc.iter().enumerate() {
                    _mm256_storeu_ps(part.add(k * BLOCK), *a);
                }
                continue;
            }
            let o0 = ob * BLOCK;
            for (k, a) in acc.iter_mut().enumerate() {
                *a = _mm256_fmadd_ps(*a, _mm256_set1_ps(lut.mags[o0 + k]), _mm256_set1_ps(lut.bias[o0 + k]));
            }
            // 8 × 8 transpose: `acc[k]` is output `o0 + k` of pixels 0 … 7; `rows[p]` pixel `p`'s.
            let rows = transpose8(acc);
            for (p, r) in rows.iter().enumerate() {
                _mm256_storeu_ps(out.add(p * co + o0), *r);
            }
        }
    }
}

/// One group's table for eight pixels (`at(p)`: pixel `p`'s four channels of the group):
/// entry `j` holds `±x₀ ± x₁ ± x₂ ± x₃` of the eight pixels, built level by level as the
/// portable steps do (entry `j` of a level adds `±x_b` to entry `j mod 2^b` of the level
/// before), so every kernel has the same bits.
///
/// # Safety
/// The CPU must have AVX2; each `at(p)` must point at four readable floats.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn group_levels(at: impl Fn(usize) -> *const f32) -> [std::arch::x86_64::__m256; ENTRIES] {
    use std::arch::x86_64::*;
    // Pixels (0, 4), (1, 5), (2, 6), (3, 7) in the two lanes, then a 4 × 4 transpose per lane:
    // `c[b]` is channel `b` of the group for pixels 0 … 7.
    let r0 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(_mm_loadu_ps(at(0))), _mm_loadu_ps(at(4)));
    let r1 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(_mm_loadu_ps(at(1))), _mm_loadu_ps(at(5)));
    let r2 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(_mm_loadu_ps(at(2))), _mm_loadu_ps(at(6)));
    let r3 = _mm256_insertf128_ps::<1>(_mm256_castps128_ps256(_mm_loadu_ps(at(3))), _mm_loadu_ps(at(7)));
    let (t0, t1) = (_mm256_unpacklo_ps(r0, r1), _mm256_unpackhi_ps(r0, r1));
    let (t2, t3) = (_mm256_unpacklo_ps(r2, r3), _mm256_unpackhi_ps(r2, r3));
    let pd = _mm256_castps_pd;
    let c = [
        _mm256_castpd_ps(_mm256_unpacklo_pd(pd(t0), pd(t2))),
        _mm256_castpd_ps(_mm256_unpackhi_pd(pd(t0), pd(t2))),
        _mm256_castpd_ps(_mm256_unpacklo_pd(pd(t1), pd(t3))),
        _mm256_castpd_ps(_mm256_unpackhi_pd(pd(t1), pd(t3))),
    ];
    let mut level = [_mm256_setzero_ps(); ENTRIES];
    level[0] = _mm256_xor_ps(c[0], _mm256_set1_ps(-0.0));
    level[1] = c[0];
    for (b, &xb) in c.iter().enumerate().skip(1) {
        let half = 1 << b;
        for j in 0..half {
            level[half + j] = _mm256_add_ps(level[j], xb);
            level[j] = _mm256_sub_ps(level[j], xb);
        }
    }
    level
}

/// Groups per table chunk of [`block16_avx2`]: 16 groups of sixteen pixels are the same 16 KiB
/// as [`CHUNK_GROUPS`] of eight.
const CHUNK_GROUPS16: usize = 16;

/// Sixteen pixels, the arithmetic of [`block_avx2`] (so the same bits), with the table's
/// entries 16 pixels wide: each offset read serves two adds (pixels 0–7 and 8–15), four
/// outputs at a time in eight accumulators. Eight pixels a block spent two loads per add
/// (the offset and the entry; Zen 3 makes three a cycle): here one and a half, and the adds
/// (two pipes) bound it (issue 24, eighth step).
///
/// # Safety
/// As [`block_avx2`], for 16 pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn block16_avx2(lut: &SignLut, x: *const f32, out: *mut f32, scratch: *mut f32) {
    use std::arch::x86_64::*;
    const W: usize = 2 * BLOCK;
    let (ci, co, groups) = (lut.ci, lut.co, lut.groups());
    let table = scratch;
    let partial = scratch.add(CHUNK_GROUPS16.min(groups) * ENTRIES * W);
    for g0 in (0..groups).step_by(CHUNK_GROUPS16) {
        let g1 = (g0 + CHUNK_GROUPS16).min(groups);
        for g in g0..g1 {
            let t = table.add((g - g0) * ENTRIES * W);
            for half in 0..2 {
                let level = group_levels(|p| x.add((8 * half + p) * ci + GROUP * g));
                for (j, v) in level.iter().enumerate() {
                    _mm256_storeu_ps(t.add(j * W + half * BLOCK), *v);
                }
            }
        }
        // The offsets are an eight-pixel table's (`(g·16 + j)·32` bytes): twice that here.
        let base = (table as *const u8).wrapping_sub(g0 * ENTRIES * W * 4);
        let last = g1 == groups;
        for ob in 0..co / BLOCK {
            for quad in 0..2 {
                let offs = lut.offsets.as_ptr().add(ob * groups * BLOCK + 4 * quad);
                let part = partial.add((ob * 2 + quad) * 4 * W);
                let mut acc = [[_mm256_setzero_ps(); 2]; 4];
                let from = if g0 == 0 {
                    for (k, a) in acc.iter_mut().enumerate() {
                        let e = base.add(2 * *offs.add(k) as usize) as *const f32;
                        *a = [_mm256_loadu_ps(e), _mm256_loadu_ps(e.add(BLOCK))];
                    }
                    1
                } else {
                    for (k, a) in acc.iter_mut().enumerate() {
                        *a = [_mm256_loadu_ps(part.add(k * W)), _mm256_loadu_ps(part.add(k * W + BLOCK))];
                    }
                    g0
                };
                for g in from..g1 {
                    let o = offs.add(g * BLOCK);
                    for (k, a) in acc.iter_mut().enumerate() {
                        let e = base.add(2 * *o.add(k) as usize) as *const f32;
                        a[0] = _mm256_add_ps(a[0], _mm256_loadu_ps(e));
                        a[1] = _mm256_add_ps(a[1], _mm256_loadu_ps(e.add(BLOCK)));
                    }
                }
                if !last {
                    for (k, a) in acc.iter().enumerate() {
                        _mm256_storeu_ps(part.add(k * W), a[0]);
                        _mm256_storeu_ps(part.add(k * W + BLOCK), a[1]);
                    }
                    continue;
                }
                let o0 = ob * BLOCK + 4 * quad;
                for (k, a) in acc.iter_mut().enumerate() {
                    let (m, b) = (_mm256_set1_ps(lut.mags[o0 + k]), _mm256_set1_ps(lut.bias[o0 + k]));
                    a[0] = _mm256_fmadd_ps(a[0], m, b);
                    a[1] = _mm256_fmadd_ps(a[1], m, b);
                }
                // 4 outputs × 8 pixels per half to each pixel's 4 outputs: pixels p and p + 4
                // in the two lanes of `s[p]`.
                #[allow(clippy::needless_range_loop)] // `half` picks a column of `acc` and the pixel rows
                for half in 0..2 {
                    let (t0, t1) = (_mm256_unpacklo_ps(acc[0][half], acc[1][half]), _mm256_unpackhi_ps(acc[0][half], acc[1][half]));
                    let (t2, t3) = (_mm256_unpacklo_ps(acc[2][half], acc[3][half]), _mm256_unpackhi_ps(acc[2][half], acc[3][half]));
                    let s = [
                        _mm256_shuffle_ps::<0x44>(t0, t2),
                        _mm256_shuffle_ps::<0xEE>(t0, t2),
                        _mm256_shuffle_ps::<0x44>(t1, t3),
                        _mm256_shuffle_ps::<0xEE>(t1, t3),
                    ];
                    for (p, v) in s.iter().enumerate() {
                        _mm_storeu_ps(out.add((8 * half + p) * co + o0), _mm256_castps256_ps128(*v));
                        _mm_storeu_ps(out.add((8 * half + p + 4) * co + o0), _mm256_extractf128_ps::<1>(*v));
                    }
                }
            }
        }
    }
}

/// The transpose of an 8 × 8 block of f32 held as eight rows.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
unsafe fn transpose8(r: [std::arch::x86_64::__m256; 8]) -> [std::arch::x86_64::__m256; 8] {
    use std::arch::x86_64::*;
    let t0 = _mm256_unpacklo_ps(r[0], r[1]);
    let t1 = _mm256_unpackhi_ps(r[0], r[1]);
    let t2 = _mm256_unpacklo_ps(r[2], r[3]);
    let t3 = _mm256_unpackhi_ps(r[2], r[3]);
    let t4 = _mm256_unpacklo_ps(r[4], r[5]);
    let t5 = _mm256_unpackhi_ps(r[4], r[5]);
    let t6 = _mm256_unpacklo_ps(r[6], r[7]);
    let t7 = _mm256_unpackhi_ps(r[6], r[7]);
    let s0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let s1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let s2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let s3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let s4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let s5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let s6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let s7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    [
        _mm256_permute2f128_ps::<0x20>(s0, s4),
        _mm256_permute2f128_ps::<0x20>(s1, s5),
        _mm256_permute2f128_ps::<0x20>(s2, s6),
        _mm256_permute2f128_ps::<0x20>(s3, s7),
        _mm256_permute2f128_ps::<0x31>(s0, s4),
        _mm256_permute2f128_ps::<0x31>(s1, s5),
        _mm256_permute2f128_ps::<0x31>(s2, s6),
        _mm256_permute2f128_ps::<0x31>(s3, s7),
    ]
}
