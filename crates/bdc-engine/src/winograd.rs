//! Winograd convolution F(m × m, 3 × 3) for the float 3 × 3, stride-1 convs (ResNet-50's
//! bottleneck 3 × 3s, the BEV neck's and the depth net's 3 × 3s): issue 24's lever beyond the
//! FMA ceiling. Direct convolution (im2col + GEMM) needs 9 MACs a tap per output; Winograd
//! (Lavin & Gray 2016) turns each `m × m` output tile into `(m + 2)²` independent products of
//! transformed input and transformed weights, i.e. `(m + 2)²` GEMMs of `tiles × ci` by
//! `ci × co`: F(2, 3) does 16 MACs where direct does 36 (2.25× fewer), F(4, 3) 36 where direct
//! does 144 (4×), at the price of input and output transforms (adds and a few constant
//! multiplies) and some rounding: the values differ from direct convolution's by a few ulps
//! of the sums' magnitude, within the fixtures' tolerance (tested).
//!
//! Every path runs the same transforms (plain Rust, no fused multiply-adds: the same bits on
//! any CPU) and the kernel table's f32 GEMM (`kernels::sgemm`, bit-identical on every path),
//! so the f32 outputs of all ISA paths stay bit-identical to one another. The weights are
//! transformed per run, like a bit-plane conv's panels (`fconv::Weights`): holding ResNet's
//! transformed 3 × 3s (16 or 36 values per 9 weights) would cost 80–180 MiB against issue 24's
//! peak-memory target. The plain direct loops (`FloatConv::reference`) are the reference
//! the tests compare against.
use crate::fconv::{Epilogue, FloatConv};
use crate::kernels::sgemm;
use crate::kernels::table::Kernels;
use crate::tensor::Tensor;
use rayon::prelude::*;
use std::mem::MaybeUninit;

/// Channels per transform step: eight lanes, one AVX register or two SSE ones.
const L: usize = 8;

/// Eight channels of one value.
#[derive(Clone, Copy, Default)]
struct V8([f32; L]);

impl std::ops::Add for V8 {
    type Output = V8;
    #[inline(always)]
    fn add(self, o: V8) -> V8 {
        let mut r = self;
        for i in 0..L {
            r.0[i] += o.0[i];
        }
        r
    }
}

impl std::ops::Sub for V8 {
    type Output = V8;
    #[inline(always)]
    fn sub(self, o: V8) -> V8 {
        let mut r = self;
        for i in 0..L {
            r.0[i] -= o.0[i];
        }
        r
    }
}

impl std::ops::Mul<f32> for V8 {
    type Output = V8;
    #[inline(always)]
    fn mul(self, s: f32) -> V8 {
        let mut r = self;
        for v in r.0.iter_mut() {
            *v *= s;
        }
        r
    }
}

impl V8 {
    /// The eight values of `src` from `at`.
    #[inline(always)]
    fn load8(src: &[f32], at: usize) -> V8 {
        V8(src[at..at + L].try_into().unwrap())
    }

    #[inline(always)]
    fn relu(self) -> V8 {
        V8(self.0.map(|v| v.max(0.0)))
    }

    /// `len` values of `src` (the rest 0).
    #[inline(always)]
    fn load(src: &[f32]) -> V8 {
        let mut v = V8::default();
        v.0[..src.len()].copy_from_slice(src);
        v
    }
}

/// The output tile size: which of the two transforms runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tile {
    /// F(2 × 2, 3 × 3): 4 × 4 transformed values a tile, adds only in the data transforms.
    F2,
    /// F(4 × 4, 3 × 3): 6 × 6 transformed values a tile (points 0, ±1, ±2, ∞).
    F4,
}

impl Tile {
    /// The transform of `m × m` output tiles (2 or 4).
    const fn of_m(m: usize) -> Tile {
        if m == 2 {
            Tile::F2
        } else {
            Tile::F4
        }
    }

    /// Output pixels along a tile's side.
    pub fn m(self) -> usize {
        match self {
            Tile::F2 => 2,
            Tile::F4 => 4,
        }
    }

    /// Input pixels along a tile's side (`m + 2`): the transformed values are its square.
    pub fn a(self) -> usize {
        self.m() + 2
    }

    pub fn name(self) -> &'static str {
        match self {
            Tile::F2 => "F(2x2,3x3)",
            Tile::F4 => "F(4x4,3x3)",
        }
    }

    /// `Bᵀ d` along one line of `a` inputs.
    #[inline(always)]
    fn input(self, d: &[V8; 6]) -> [V8; 6] {
        let z = V8::default();
        match self {
            Tile::F2 => [d[0] - d[2], d[1] + d[2], d[2] - d[1], d[1] - d[3], z, z],
            Tile::F4 => {
                // Lavin's F(4, 3) Bᵀ, rows: [4 0 −5 0 1 0], [0 −4 −4 1 1 0], [0 4 −4 −1 1 0],
                // [0 −2 −1 2 1 0], [0 2 −1 −2 1 0], [0 4 0 −5 0 1].
                let t0 = d[4] - d[2] * 4.0;
                let t1 = d[3] - d[1] * 4.0;
                let t2 = d[4] - d[2];
                let t3 = (d[3] - d[1]) * 2.0;
                [d[0] * 4.0 - d[2] * 5.0 + d[4], t0 + t1, t0 - t1, t2 + t3, t2 - t3, d[1] * 4.0 - d[3] * 5.0 + d[5]]
            }
        }
    }

    /// `Aᵀ M` along one line of `a` products.
    #[inline(always)]
    fn output(self, s: &[V8; 6]) -> [V8; 4] {
        let z = V8::default();
        match self {
            Tile::F2 => [s[0] + s[1] + s[2], s[1] - s[2] - s[3], z, z],
            Tile::F4 => {
                // Aᵀ rows: [1 1 1 1 1 0], [0 1 −1 2 −2 0], [0 1 1 4 4 0], [0 1 −1 8 −8 1].
                let (p1, m1) = (s[1] + s[2], s[1] - s[2]);
                let (p3, m3) = (s[3] + s[4], s[3] - s[4]);
                [s[0] + p1 + p3, m1 + m3 * 2.0, p1 + p3 * 4.0, m1 + m3 * 8.0 + s[5]]
            }
        }
    }

    /// [`input`](Self::input) on a line of `A` values (`A = a`).
    #[inline(always)]
    fn input_line<const A: usize>(self, d: &[V8; A]) -> [V8; A] {
        let mut six = [V8::default(); 6];
        six[..A].copy_from_slice(d);
        let out = self.input(&six);
        let mut r = [V8::default(); A];
        r.copy_from_slice(&out[..A]);
        r
    }

    /// [`output`](Self::output) on a line of `A` products, to `M` outputs.
    #[inline(always)]
    fn output_line<const M: usize, const A: usize>(self, s: &[V8; A]) -> [V8; M] {
        let mut six = [V8::default(); 6];
        six[..A].copy_from_slice(s);
        let out = self.output(&six);
        let mut r = [V8::default(); M];
        r.copy_from_slice(&out[..M]);
        r
    }

    /// Row `r` of `G` (the weight transform, `a × 3`).
    fn g(self, r: usize) -> [f64; 3] {
        match self {
            Tile::F2 => [[1.0, 0.0, 0.0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0.0, 0.0, 1.0]][r],
            Tile::F4 => [
                [0.25, 0.0, 0.0],
                [-1.0 / 6.0, -1.0 / 6.0, -1.0 / 6.0],
                [-1.0 / 6.0, 1.0 / 6.0, -1.0 / 6.0],
                [1.0 / 24.0, 1.0 / 12.0, 1.0 / 6.0],
                [1.0 / 24.0, -1.0 / 12.0, 1.0 / 6.0],
                [0.0, 0.0, 1.0],
            ][r],
        }
    }
}

/// Whether `conv` can run as Winograd: a 3 × 3, stride 1, undilated, with channels, on an
/// input whose output is at least 2 × 2 (tiles past the edge are cut).
pub fn applies(conv: &FloatConv, h: usize, w: usize) -> bool {
    conv.k == 3 && conv.stride == 1 && conv.dilation == 1 && conv.ci > 0 && conv.co > 0 && h + 2 * conv.pad >= 4 && w + 2 * conv.pad >= 4
}

/// The transformed weights: for each of the `a²` values `e = r·a + s`, the `ci × co` matrix
/// `U_e = (G g Gᵀ)[r][s]` as [`sgemm::pack`] panels, one after another. Each value is the
/// nine taps' sum with the coefficients `G[r][ky]·G[s][kx]` (products of the f64 `G`, rounded
/// once), in tap order: the same bits on every CPU. One pass over the conv's own panels
/// (each 32-channel panel's `[tap][ci]` rows give every `e`'s rows of that panel), so the
/// weights are read once, not once per value (16 or 36 times: 9 of 14 ms for a 512 × 512).
pub fn transform_weights(conv: &FloatConv, tile: Tile) -> Vec<f32> {
    const NR: usize = sgemm::NR;
    let (ci, co, a) = (conv.ci, conv.co, tile.a());
    let src = conv.panels(); // [panel][tap·ci + kk][NR]
    let panels = co.div_ceil(NR);
    let per = panels * ci * NR;
    // Per value, its non-zero coefficients `(tap, c)` (F(2, 3): 1 to 9 of them).
    let coefs: Vec<Vec<(usize, f32)>> = (0..a * a)
        .map(|e| {
            let (gr, gs) = (tile.g(e / a), tile.g(e % a));
            (0..9).map(|t| (t, gr[t / 3] * gs[t % 3])).filter(|&(_, c)| c != 0.0).map(|(t, c)| (t, c as f32)).collect()
        })
        .collect();
    let mut u: Vec<f32> = Vec::with_capacity(a * a * per);
    let out = SendPtr(u.spare_capacity_mut().as_mut_ptr() as *mut f32);
    (0..panels).into_par_iter().for_each(|p| {
        let panel = &src[p * 9 * ci * NR..(p + 1) * 9 * ci * NR];
        let out = &out;
        for kk in 0..ci {
            let taps: [&[f32; NR]; 9] = std::array::from_fn(|t| panel[(t * ci + kk) * NR..][..NR].try_into().unwrap());
            for (e, coef) in coefs.iter().enumerate() {
                let mut acc = [0.0f32; NR];
                for (n, &(t, c)) in coef.iter().enumerate() {
                    if n == 0 {
                        acc.iter_mut().zip(taps[t]).for_each(|(o, &v)| *o = v * c);
                    } else {
                        acc.iter_mut().zip(taps[t]).for_each(|(o, &v)| *o += v * c);
                    }
                }
                // SAFETY: panel `p` of value `e`, row `kk`: inside the `a²·per` values
                // reserved, and written by this task only (tasks own whole panels).
                unsafe { std::ptr::copy_nonoverlapping(acc.as_ptr(), out.0.add(e * per + (p * ci + kk) * NR), NR) };
            }
        }
    });
    // SAFETY: every (value, panel, row) was written above: all `a²·per` values (the panels'
    // padding lanes are the source panels' zeros, transformed).
    unsafe { u.set_len(a * a * per) };
    u
}

/// A raw output pointer the panel tasks share; each writes only its own panels.
struct SendPtr(*mut f32);
// SAFETY: used only for disjoint writes (see `transform_weights`).
unsafe impl Sync for SendPtr {}

/// The conv's output as Winograd computes it, with `forward_then`'s contract: bias,
/// residual and ReLU applied before the one store, `then(first_pixel, rows)` on each finished
/// block of whole output rows.
pub fn forward(conv: &FloatConv, k: &Kernels, tile: Tile, x: &Tensor, epi: Epilogue, then: &(dyn Fn(usize, &mut [f32]) + Sync)) -> Tensor {
    assert!(applies(conv, x.h, x.w), "winograd: not a 3×3 stride-1 conv on at least one tile");
    assert_eq!(x.c, conv.ci, "conv: input has {} channels, weights expect {}", x.c, conv.ci);
    let u = transform_weights(conv, tile);
    // One copy of the loops per tile size, so each line transform is straight-line code.
    match tile {
        Tile::F2 => forward_tiles::<2, 4>(conv, k, &u, x, epi, then),
        Tile::F4 => forward_tiles::<4, 6>(conv, k, &u, x, epi, then),
    }
}

/// [`forward`] for `m × m` output tiles of `a × a` (`a = m + 2`) transformed values.
fn forward_tiles<const M: usize, const A: usize>(
    conv: &FloatConv,
    k: &Kernels,
    u: &[f32],
    x: &Tensor,
    epi: Epilogue,
    then: &(dyn Fn(usize, &mut [f32]) + Sync),
) -> Tensor {
    debug_assert_eq!(A, M + 2);
    let (ho, wo) = conv.out_size(x.h, x.w);
    let (th, tw) = (ho.div_ceil(M), wo.div_ceil(M));
    let (ci, co) = (conv.ci, conv.co);
    let per = co.div_ceil(sgemm::NR) * ci * sgemm::NR;
    let zeros = vec![0.0f32; co];

    // Blocks of whole tile rows (consecutive over the images): each block's output is one
    // contiguous run of whole pixel rows. About `winograd_tiles` tiles a block, so that one
    // value's `tiles × ci` input slice and `tiles × co` products stay in L2 while its weight
    // panels stream past; and at least one block per thread.
    let tile_rows = x.n * th;
    let threads = rayon::current_num_threads().max(1);
    let per_block = k.blocking.winograd_tiles.div_ceil(tw).clamp(1, tile_rows.div_ceil(threads).max(1));
    // The pixel rows a tile row covers: `M` rows, fewer at an image's bottom edge.
    let first_pixel = |r: usize| (r / th * ho + (r % th) * M) * wo;
    let end_pixel = |r: usize| if r % th == th - 1 { (r / th + 1) * ho * wo } else { first_pixel(r + 1) };

    let mut data: Vec<f32> = Vec::with_capacity(x.n * ho * wo * co);
    let mut chunks: Vec<(usize, usize, &mut [MaybeUninit<f32>])> = Vec::with_capacity(tile_rows.div_ceil(per_block));
    let mut rest = &mut data.spare_capacity_mut()[..x.n * ho * wo * co];
    for r0 in (0..tile_rows).step_by(per_block) {
        let r1 = (r0 + per_block).min(tile_rows);
        let (head, tail) = rest.split_at_mut((end_pixel(r1 - 1) - first_pixel(r0)) * co);
        chunks.push((r0, r1, head));
        rest = tail;
    }
    debug_assert!(rest.is_empty());
    // Within a block, sub-blocks of `sub` tiles run the transforms and GEMMs: where the
    // transformed weights fit in half of L2 (few channels), as many tiles as keep the
    // sub-block's transformed inputs and products in the other half (the transforms are
    // then L2-bound, not L3-bound); where they do not, the whole block, so that each weight
    // panel streamed in serves as many GEMM rows as it can.
    let l2 = if k.cpu.l2 == 0 { 512 * 1024 } else { k.cpu.l2 };
    let bytes = std::mem::size_of::<f32>();
    let max_tiles = per_block * tw;
    let sub = if A * A * ci * co * bytes <= l2 / 2 { (l2 / 2 / (A * A * (ci + co) * bytes)).max(16).min(max_tiles) } else { max_tiles };
    // The AVX2 build of the transforms only where the CPU has AVX2: `Kernels` is plain data
    // a caller could assemble, so the path's name alone is not trusted (a cached probe).
    #[cfg(target_arch = "x86_64")]
    let avx2 = k.isa != crate::Isa::Scalar && std::arch::is_x86_feature_detected!("avx2");
    chunks.into_par_iter().for_each_init(
        || (vec![0.0f32; A * A * (sub * ci + SKEW)], vec![0.0f32; A * A * (sub * co + SKEW)]),
        |(v, prod), (r0, r1, dst)| {
            let p0 = first_pixel(r0);
            let block_tiles = (r1 - r0) * tw;
            for t0 in (0..block_tiles).step_by(sub) {
                let tiles = sub.min(block_tiles - t0);
                let g = Geometry { conv, x, th, tw, ho, wo, tiles, first: r0 * tw + t0 };
                #[cfg(target_arch = "x86_64")]
                if avx2 {
                    // SAFETY: `avx2` is set only where the CPU has AVX2 (probed above).
                    unsafe { input_tiles_avx2::<M, A>(&g, v) }
                } else {
                    input_tiles::<M, A>(&g, v)
                }
                #[cfg(not(target_arch = "x86_64"))]
                input_tiles::<M, A>(&g, v);
                // One GEMM per transformed value.
                for e in 0..A * A {
                    sgemm::Gemm {
                        a: &v[e * g.v_stride()..][..tiles * ci],
                        lda: ci,
                        rows: tiles,
                        k: ci,
                        co,
                        panels: &u[e * per..(e + 1) * per],
                        bias: &zeros,
                        residual: None,
                        relu: false,
                    }
                    .run_with(
                        k.sgemm,
                        k.blocking.f32_kc,
                        sgemm::as_uninit(&mut prod[e * g.prod_stride()..][..tiles * co]),
                    );
                }
                #[cfg(target_arch = "x86_64")]
                if avx2 {
                    // SAFETY: as above.
                    unsafe { output_tiles_avx2::<M, A>(&g, prod, epi, p0, dst) }
                } else {
                    output_tiles::<M, A>(&g, prod, epi, p0, dst)
                }
                #[cfg(not(target_arch = "x86_64"))]
                output_tiles::<M, A>(&g, prod, epi, p0, dst);
            }
            // SAFETY: the tiles of rows r0..r1 cover every pixel of the block, and each
            // pixel's co values were written above.
            then(p0, unsafe { &mut *(dst as *mut [MaybeUninit<f32>] as *mut [f32]) });
        },
    );
    // SAFETY: the blocks cover every output pixel and each wrote all its values.
    unsafe { data.set_len(x.n * ho * wo * co) };
    Tensor::from_vec(x.n, ho, wo, co, data)
}

/// Floats between one transformed value's slice of a sub-block and the next beyond its
/// `tiles × c` values: a cache line, so that the `a²` slices a tile's transform writes (or
/// reads) do not all fall in one L1 set. Without it, 32 tiles of 64 channels (or 16 of 128)
/// put the sixteen slices exactly 8 KiB apart, and the input transform ran at a third of its
/// speed on Zen 2 (its stores waiting on conflict misses).
const SKEW: usize = 16;

impl Geometry<'_> {
    /// Floats from one value's transformed inputs to the next's.
    fn v_stride(&self) -> usize {
        self.tiles * self.conv.ci + SKEW
    }

    /// Floats from one value's products to the next's.
    fn prod_stride(&self) -> usize {
        self.tiles * self.conv.co + SKEW
    }
}

/// What a block's transforms need to know of the conv and its tiles.
struct Geometry<'a> {
    conv: &'a FloatConv,
    x: &'a Tensor,
    th: usize,
    tw: usize,
    ho: usize,
    wo: usize,
    /// Tiles in the sub-block, from tile `first` on (counted over all images, row-major).
    tiles: usize,
    first: usize,
}

/// [`input_tiles`] and [`output_tiles`] as compiled for AVX2, which the non-scalar paths run
/// (eight lanes in one register: the transforms' sixteen live values fit the sixteen ymm
/// registers instead of spilling two SSE halves each). Both builds compile the same additions
/// and multiplications in the same order (no fused multiply-adds), so the same bits.
///
/// # Safety
/// The CPU must have AVX2 (`forward_tiles` probes it).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn input_tiles_avx2<const M: usize, const A: usize>(g: &Geometry, v: &mut [f32]) {
    input_tiles::<M, A>(g, v)
}

/// See [`input_tiles_avx2`].
///
/// # Safety
/// The CPU must have AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn output_tiles_avx2<const M: usize, const A: usize>(
    g: &Geometry,
    prod: &[f32],
    epi: Epilogue,
    p0: usize,
    dst: &mut [MaybeUninit<f32>],
) {
    output_tiles::<M, A>(g, prod, epi, p0, dst)
}

/// Bᵀ d B of every tile of the block, into `v[e][tile][ci]`.
#[inline(always)]
fn input_tiles<const M: usize, const A: usize>(g: &Geometry, v: &mut [f32]) {
    let tile = Tile::of_m(M);
    let Geometry { conv, x, th, tw, tiles, first, .. } = *g;
    let ci = conv.ci;
    let (h, w) = (x.h as isize, x.w as isize);
    for t in 0..tiles {
        let (r, tx) = ((first + t) / tw, (first + t) % tw);
        let (b, ty) = (r / th, r % th);
        let (iy0, ix0) = ((ty * M) as isize - conv.pad as isize, (tx * M) as isize - conv.pad as isize);
        let inside = iy0 >= 0 && ix0 >= 0 && iy0 + A as isize <= h && ix0 + A as isize <= w;
        let pixel = |i: usize, j: usize| {
            let (iy, ix) = (iy0 + i as isize, ix0 + j as isize);
            (iy >= 0 && ix >= 0 && iy < h && ix < w).then(|| ((b * x.h + iy as usize) * x.w + ix as usize) * ci)
        };
        let mut c0 = 0;
        while c0 < ci {
            let len = L.min(ci - c0);
            let d: [[V8; A]; A] = if inside && len == L {
                let q0 = ((b * x.h + iy0 as usize) * x.w + ix0 as usize) * ci + c0;
                let mut d = [[V8::default(); A]; A];
                for (i, row) in d.iter_mut().enumerate() {
                    for (j, val) in row.iter_mut().enumerate() {
                        *val = V8::load8(&x.data, q0 + (i * x.w + j) * ci);
                    }
                }
                d
            } else {
                let mut d = [[V8::default(); A]; A];
                for (i, row) in d.iter_mut().enumerate() {
                    for (j, val) in row.iter_mut().enumerate() {
                        if let Some(q) = pixel(i, j) {
                            *val = V8::load(&x.data[q + c0..q + c0 + len]);
                        }
                    }
                }
                d
            };
            let vt = transform2d::<A>(tile, &d, Tile::input_line::<A>);
            for (e, val) in vt.iter().flatten().enumerate() {
                let at = e * g.v_stride() + t * ci + c0;
                if len == L {
                    v[at..at + L].copy_from_slice(&val.0);
                } else {
                    v[at..at + len].copy_from_slice(&val.0[..len]);
                }
            }
            c0 += L;
        }
    }
}

/// Aᵀ S A of every tile of the block, plus bias, residual and ReLU, into the output pixels
/// (`dst` from pixel `p0` on).
#[inline(always)]
fn output_tiles<const M: usize, const A: usize>(g: &Geometry, prod: &[f32], epi: Epilogue, p0: usize, dst: &mut [MaybeUninit<f32>]) {
    let tile = Tile::of_m(M);
    let Geometry { conv, th, tw, ho, wo, tiles, first, .. } = *g;
    let co = conv.co;
    for t in 0..tiles {
        let (r, tx) = ((first + t) / tw, (first + t) % tw);
        let (b, ty) = (r / th, r % th);
        let mut o0 = 0;
        while o0 < co {
            let len = L.min(co - o0);
            let mut s = [[V8::default(); A]; A];
            for (e, val) in s.iter_mut().flatten().enumerate() {
                let at = e * g.prod_stride() + t * co + o0;
                *val = if len == L { V8::load8(prod, at) } else { V8::load(&prod[at..at + len]) };
            }
            let y = inverse2d::<M, A>(tile, &s);
            let bias = if len == L { V8::load8(&conv.bias, o0) } else { V8::load(&conv.bias[o0..o0 + len]) };
            for (i, row) in y.iter().enumerate() {
                let oy = ty * M + i;
                if oy >= ho {
                    break;
                }
                for (j, val) in row.iter().enumerate() {
                    let ox = tx * M + j;
                    if ox >= wo {
                        break;
                    }
                    let p = (b * ho + oy) * wo + ox;
                    let mut out = *val + bias;
                    if let Some(res) = epi.residual {
                        out = out + if len == L { V8::load8(res, p * co + o0) } else { V8::load(&res[p * co + o0..p * co + o0 + len]) };
                    }
                    if epi.relu {
                        out = out.relu();
                    }
                    let at = (p - p0) * co + o0;
                    for (d, &val) in dst[at..at + len].iter_mut().zip(&out.0[..len]) {
                        d.write(val);
                    }
                }
            }
            o0 += L;
        }
    }
}

/// `Tᵀ d T` for the line transform `f`: along the columns, then along the rows.
#[inline(always)]
fn transform2d<const A: usize>(tile: Tile, d: &[[V8; A]; A], f: impl Fn(Tile, &[V8; A]) -> [V8; A]) -> [[V8; A]; A] {
    let mut cols = [[V8::default(); A]; A];
    for j in 0..A {
        let mut line = [V8::default(); A];
        for i in 0..A {
            line[i] = d[i][j];
        }
        let t = f(tile, &line);
        for i in 0..A {
            cols[i][j] = t[i];
        }
    }
    let mut out = [[V8::default(); A]; A];
    for i in 0..A {
        out[i] = f(tile, &cols[i]);
    }
    out
}

/// `Aᵀ S A`: the `m × m` outputs of one tile's `a × a` products.
#[inline(always)]
fn inverse2d<const M: usize, const A: usize>(tile: Tile, s: &[[V8; A]; A]) -> [[V8; M]; M] {
    let mut cols = [[V8::default(); A]; M];
    for j in 0..A {
        let mut line = [V8::default(); A];
        for i in 0..A {
            line[i] = s[i][j];
        }
        let t = tile.output_line::<M, A>(&line);
        for i in 0..M {
            cols[i][j] = t[i];
        }
    }
    let mut out = [[V8::default(); M]; M];
    for i in 0..M {
        out[i] = tile.output_line::<M, A>(&cols[i]);
    }
    out
}
