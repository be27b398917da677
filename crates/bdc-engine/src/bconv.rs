//! Binary convolution by XNOR/popcount (paper §3.1 eq. 1–2; spec §1.1): the dot product of a
//! ±1 activation patch with a ±1 kernel is `n − 2·popcount(a XOR w)` over the `n` taps
//! actually inside the image. The reference pads with zeros *after* the sign, so a padded tap
//! contributes 0, not ±1: both the reference and the kernels count only in-image taps
//! (LCE's "zero-padding correction", done by skipping instead of correcting).
//!
//! The result is an exact integer; α_o (mean |W_o|, spec §1.1) and everything after it are
//! the output step's job (`output`).
use crate::isa::Isa;
use crate::kernels::table::Avx2Bconv;
use crate::kernels::{self, BconvGeom};
use crate::tensor::{words_for, PackedTensor};
use rayon::prelude::*;

/// Binary weights of one conv: sign bits laid out `[tap][word][co_pad]` (output channels
/// contiguous, so a vector register holds 8 (AVX-512) or 4 (AVX2) output channels' words),
/// and α per output channel.
#[derive(Debug, Clone)]
pub struct BinaryConvWeights {
    pub co: usize,
    pub ci: usize,
    pub k: usize,
    pub words: usize,
    pub co_pad: usize,
    pub bits: Vec<u64>,
    pub alpha: Vec<f32>,
    /// Latent weights that are exactly 0, as `(o, tap, i)`: the reference's `sign(0) = 0`
    /// makes such a tap contribute nothing, while one bit can only say ±1. They pack as +1
    /// and the run subtracts the activation sign they wrongly added (rare: trained weights
    /// are almost never exactly 0, but a checkpoint may hold some).
    pub zeros: Vec<(usize, usize, usize)>,
    /// The same weights as int8 in the AMX tile layout (`kernels::amx::pack_weights`), made
    /// on the first AMX run: 8 bits per weight, so only a process that runs AMX pays for it.
    amx: std::sync::OnceLock<Vec<i8>>,
}

/// Equal weights are equal whether or not their AMX copy has been made.
impl PartialEq for BinaryConvWeights {
    fn eq(&self, o: &Self) -> bool {
        (self.co, self.ci, self.k, self.words, self.co_pad) == (o.co, o.ci, o.k, o.words, o.co_pad)
            && self.bits == o.bits
            && self.alpha == o.alpha
            && self.zeros == o.zeros
    }
}

impl BinaryConvWeights {
    /// From stored fields (the deploy file).
    pub fn from_parts(co: usize, ci: usize, k: usize, bits: Vec<u64>, alpha: Vec<f32>, zeros: Vec<(usize, usize, usize)>) -> Self {
        let (words, co_pad) = (words_for(ci), co.div_ceil(32) * 32);
        Self { co, ci, k, words, co_pad, bits, alpha, zeros, amx: std::sync::OnceLock::new() }
    }

    /// The int8 tile-layout copy for the AMX kernel.
    #[cfg(target_arch = "x86_64")]
    fn amx_weights(&self) -> &[i8] {
        self.amx.get_or_init(|| {
            let zeros: std::collections::HashSet<(usize, usize, usize)> = self.zeros.iter().copied().collect();
            kernels::amx::pack_weights(self.co_pad, self.co, self.ci, self.k, self.words, |o, i, t| {
                if zeros.contains(&(o, t, i)) {
                    0
                } else if self.bits[(t * self.words + i / 64) * self.co_pad + o] >> (i % 64) & 1 == 1 {
                    -1
                } else {
                    1
                }
            })
        })
    }

    /// From latent float weights `(co, ci, k, k)` (PyTorch OIHW): `α_o = mean|W_o|`,
    /// bit set where `W < 0` (`sign(0)` packs as +1).
    pub fn from_latent(weight: &[f32], co: usize, ci: usize, k: usize) -> Self {
        assert_eq!(weight.len(), co * ci * k * k, "binary conv weight does not match its shape");
        let per = ci * k * k;
        let alpha = weight.chunks_exact(per).map(|w| w.iter().map(|v| v.abs()).sum::<f32>() / per as f32).collect();
        let signs: Vec<bool> = weight.iter().map(|&v| v < 0.0).collect();
        let mut w = Self::from_signs(&signs, alpha, co, ci, k);
        for (idx, &v) in weight.iter().enumerate() {
            if v == 0.0 {
                let (o, rem) = (idx / (ci * k * k), idx % (ci * k * k));
                w.zeros.push((o, rem % (k * k), rem / (k * k)));
            }
        }
        w
    }

    /// From OIHW sign flags (true = −1) and α.
    pub fn from_signs(negative: &[bool], alpha: Vec<f32>, co: usize, ci: usize, k: usize) -> Self {
        let words = words_for(ci);
        let co_pad = co.div_ceil(32) * 32;
        let mut bits = vec![0u64; k * k * words * co_pad];
        for o in 0..co {
            for i in 0..ci {
                for t in 0..k * k {
                    if negative[(o * ci + i) * k * k + t] {
                        bits[(t * words + i / 64) * co_pad + o] |= 1 << (i % 64);
                    }
                }
            }
        }
        Self { co, ci, k, words, co_pad, bits, alpha, zeros: Vec::new(), amx: std::sync::OnceLock::new() }
    }

    /// The sign (+1/−1, or 0 for an exactly-zero latent weight) of weight `(o, i, tap)`.
    pub fn sign(&self, o: usize, i: usize, tap: usize) -> i32 {
        if self.zeros.contains(&(o, tap, i)) {
            return 0;
        }
        if self.bits[(tap * self.words + i / 64) * self.co_pad + o] >> (i % 64) & 1 == 1 {
            -1
        } else {
            1
        }
    }

    pub fn geometry(&self, h: usize, w: usize, stride: usize) -> BconvGeom {
        let pad = self.k / 2;
        BconvGeom {
            h,
            w,
            ci: self.ci,
            words: self.words,
            k: self.k,
            stride,
            pad,
            ho: (h + 2 * pad - self.k) / stride + 1,
            wo: (w + 2 * pad - self.k) / stride + 1,
            co_pad: self.co_pad,
        }
    }
}

/// Plain reference: one tap, one channel at a time, in ±1 integers. Output NHWC `(n, ho, wo, co)`.
pub fn reference(input: &PackedTensor, weights: &BinaryConvWeights, stride: usize) -> Vec<i32> {
    assert_eq!(input.c, weights.ci);
    let g = weights.geometry(input.h, input.w, stride);
    let mut out = vec![0i32; input.n * g.ho * g.wo * weights.co];
    for b in 0..input.n {
        for oy in 0..g.ho {
            for ox in 0..g.wo {
                for o in 0..weights.co {
                    let mut dot = 0i32;
                    for ky in 0..g.k {
                        for kx in 0..g.k {
                            let iy = (oy * stride + ky) as isize - g.pad as isize;
                            let ix = (ox * stride + kx) as isize - g.pad as isize;
                            if iy < 0 || ix < 0 || iy >= input.h as isize || ix >= input.w as isize {
                                continue; // zero padding after the sign: the tap adds 0
                            }
                            let p = (b * input.h + iy as usize) * input.w + ix as usize;
                            for i in 0..weights.ci {
                                dot += input.sign(p, i) * weights.sign(o, i, ky * g.k + kx);
                            }
                        }
                    }
                    out[((b * g.ho + oy) * g.wo + ox) * weights.co + o] = dot;
                }
            }
        }
    }
    out
}

/// Runs the conv with `isa`, one output row at a time in parallel; `emit(row, dots)` gets
/// each row's dot products (`wo × co_pad`, channels past `co` are padding) while they are in
/// cache — the place to fuse the output step. `row` counts `n·ho` rows.
pub fn run<F>(isa: Isa, input: &PackedTensor, weights: &BinaryConvWeights, stride: usize, emit: F)
where
    F: Fn(usize, &[i32]) + Sync,
{
    run_with_scratch(isa, input, weights, stride, 0, |row, dots, _| emit(row, dots))
}

/// As `run`, also handing each worker a reusable f32 scratch row of `scratch_len`.
pub fn run_with_scratch<F>(isa: Isa, input: &PackedTensor, weights: &BinaryConvWeights, stride: usize, scratch_len: usize, emit: F)
where
    F: Fn(usize, &[i32], &mut [f32]) + Sync,
{
    let kernels = Isa::clamp(isa).kernels();
    let g = weights.geometry(input.h, input.w, stride);
    let avx2 = match kernels.avx2_bconv {
        Avx2Bconv::WeightTables if kernels::avx2_tables::pays(&g, input.n, kernels.blocking.tables_min_pixels) => Avx2Bconv::WeightTables,
        _ => Avx2Bconv::Nibbles,
    };
    run_by(isa, avx2, input, weights, stride, scratch_len, emit)
}

/// As [`run_with_scratch`] with the AVX2 path's kernel named rather than chosen by the kernel
/// table: `WeightTables` runs every conv the kernel can (`avx2_tables::fits`), whatever its
/// size (tests and probes run both kernels on one CPU).
pub fn run_by<F>(isa: Isa, avx2: Avx2Bconv, input: &PackedTensor, weights: &BinaryConvWeights, stride: usize, scratch_len: usize, emit: F)
where
    F: Fn(usize, &[i32], &mut [f32]) + Sync,
{
    assert_eq!(input.c, weights.ci, "binary conv: input has {} channels, weights expect {}", input.c, weights.ci);
    let g = weights.geometry(input.h, input.w, stride);
    let isa = Isa::clamp(isa);
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Amx {
        return run_amx(input, weights, &g, scratch_len, emit);
    }
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx2 && avx2 == Avx2Bconv::WeightTables && kernels::avx2_tables::fits(&g) {
        return run_tables(input, weights, &g, scratch_len, emit);
    }
    let image_words = input.h * input.w * input.words;
    // One task per output row: fine-grained enough that work stealing evens out a thread
    // the machine slows down (the row buffers are made once per task, a small cost).
    (0..input.n * g.ho).into_par_iter().for_each_init(
        || (vec![0i32; g.wo * g.co_pad], vec![0f32; scratch_len]),
        |(buf, scratch), row| {
            let (b, oy) = (row / g.ho, row % g.ho);
            let image = &input.data[b * image_words..(b + 1) * image_words];
            match isa {
                // SAFETY: `isa` was clamped to a path this CPU supports; `image` is one whole
                // packed image of the geometry `g`, `buf` holds `g.wo × g.co_pad` dots.
                #[cfg(target_arch = "x86_64")]
                Isa::Avx512 | Isa::Amx => unsafe { kernels::avx512::bconv_row(image, &weights.bits, &g, oy, buf) },
                // SAFETY: as above, for AVX2.
                #[cfg(target_arch = "x86_64")]
                Isa::Avx2 => unsafe { kernels::avx2::bconv_row(image, &weights.bits, &g, oy, buf) },
                _ => kernels::scalar::bconv_row(image, &weights.bits, &g, oy, buf),
            }
            if !weights.zeros.is_empty() {
                correct_zero_weights(image, &weights.zeros, &g, oy, buf);
            }
            emit(row, buf, scratch);
        },
    );
}

/// The AMX path of [`run_with_scratch`]: each image's signs expanded to int8 once (with the
/// zero border), then one task per output row, each loading the tile configuration on its
/// thread. Exactly-zero weights are 0 in the int8 weights, so no correction pass runs.
#[cfg(target_arch = "x86_64")]
fn run_amx<F>(input: &PackedTensor, weights: &BinaryConvWeights, g: &BconvGeom, scratch_len: usize, emit: F)
where
    F: Fn(usize, &[i32], &mut [f32]) + Sync,
{
    use kernels::amx;
    let w = weights.amx_weights();
    let image_words = input.h * input.w * input.words;
    let rows_pad = g.wo.div_ceil(amx::PIXELS) * amx::PIXELS;
    let mut x = amx::Expanded { data: Vec::new(), wp: 0, cb: 0 };
    for b in 0..input.n {
        let image = &input.data[b * image_words..(b + 1) * image_words];
        // SAFETY: `Isa::Amx` is only chosen when AVX-512 BW and the tile state are available.
        unsafe { amx::expand(image, g, &mut x) };
        let x = &x;
        (0..g.ho).into_par_iter().for_each_init(
            || (vec![0i32; rows_pad * g.co_pad], vec![0f32; scratch_len]),
            |(buf, scratch), oy| {
                // SAFETY: as above; the tiles are configured on this thread before use, the
                // buffers have the sizes `bconv_row` documents, and `co_pad` is a multiple of 32.
                unsafe {
                    amx::configure();
                    amx::bconv_row(x, w, g, oy, buf);
                }
                emit(b * g.ho + oy, &buf[..g.wo * g.co_pad], scratch);
            },
        );
    }
}

/// The AVX2 weight-table path of [`run_with_scratch`] (`kernels::avx2_tables`): the conv's
/// tables once per run, then per band of output rows its input rows' nibbles, the blocks of
/// 8 output channels in parallel, and the band's rows to `emit` in parallel. Each block
/// reads its tables once per band and the band's nibbles once per block, so a band is as
/// tall as keeps its input rows in half of L2.
#[cfg(target_arch = "x86_64")]
fn run_tables<F>(input: &PackedTensor, weights: &BinaryConvWeights, g: &BconvGeom, scratch_len: usize, emit: F)
where
    F: Fn(usize, &[i32], &mut [f32]) + Sync,
{
    use kernels::avx2_tables as t;
    let mut s = t::Scratch::take();
    s.tables.build(&weights.bits, g);
    let image_words = input.h * input.w * input.words;
    let row_len = g.wo * g.co_pad;
    // A band's input rows of nibbles stay in half of L2 while all its blocks pass.
    let l2 = kernels::table::Kernels::for_isa(Isa::Avx2).cpu.l2.max(256 << 10);
    let input_row = g.stride * g.wo.div_ceil(t::GROUP) * g.ci.div_ceil(4) * t::RECORD;
    let band = (l2 / 2 / input_row / g.stride).saturating_sub(g.k - 1).clamp(2, 16).min((8 << 20) / (4 * row_len)).min(g.ho).max(1);
    let mut buf = vec![0i32; band * row_len];
    let blocks = g.co_pad / t::OC_BLOCK;
    for b in 0..input.n {
        let image = &input.data[b * image_words..(b + 1) * image_words];
        for oy0 in (0..g.ho).step_by(band) {
            let rows = band.min(g.ho - oy0);
            // Only the band's input rows become records (the peak-memory target: a whole
            // 512-channel 200 × 200 image's are 10.6 MB).
            let (iy0, iy1) = t::NibbleImage::rows_for(g, oy0, oy0 + rows);
            s.nibbles.build_rows(image, g, iy0, iy1);
            let (nib, tables) = (&s.nibbles, &s.tables);
            // The band's dots buffer, shared by the blocks that fill disjoint channels of it.
            let out = crate::output::RowPtr(buf.as_mut_ptr());
            (0..blocks).into_par_iter().for_each_init(
                || t::BandCounts::new(band, g),
                |counts, ob| {
                    let out = &out; // the whole pointer, not its field (which is not `Sync`)
                                    // SAFETY: `Isa::Avx2` was clamped to what this CPU has; the nibbles and
                                    // tables were built for `g`, `fits(g)` was checked, `counts` holds `band`
                                    // rows, and each block writes only its own channels of the band's rows.
                    unsafe { t::bconv_block(nib, tables, g, oy0, rows, ob, out.0, counts) };
                },
            );
            buf[..rows * row_len].par_chunks_mut(row_len).enumerate().for_each_init(
                || vec![0f32; scratch_len],
                |scratch, (r, dots)| {
                    if !weights.zeros.is_empty() {
                        correct_zero_weights(image, &weights.zeros, g, oy0 + r, dots);
                    }
                    emit(b * g.ho + oy0 + r, dots, scratch);
                },
            );
        }
    }
    s.give_back();
}

/// The dot products as a dense NHWC `(n, ho, wo, co)` array (tests; the network fuses).
pub fn dots(isa: Isa, input: &PackedTensor, weights: &BinaryConvWeights, stride: usize) -> Vec<i32> {
    let g = weights.geometry(input.h, input.w, stride);
    let co = weights.co;
    let out = std::sync::Mutex::new(vec![0i32; input.n * g.ho * g.wo * co]);
    run(isa, input, weights, stride, |row, buf| {
        let mut o = out.lock().expect("lock");
        for ox in 0..g.wo {
            o[(row * g.wo + ox) * co..][..co].copy_from_slice(&buf[ox * g.co_pad..][..co]);
        }
    });
    out.into_inner().expect("lock")
}

/// As [`dots`], with the AVX2 path's kernel named (see [`run_by`]).
pub fn dots_by(isa: Isa, avx2: Avx2Bconv, input: &PackedTensor, weights: &BinaryConvWeights, stride: usize) -> Vec<i32> {
    let g = weights.geometry(input.h, input.w, stride);
    let co = weights.co;
    let out = std::sync::Mutex::new(vec![0i32; input.n * g.ho * g.wo * co]);
    run_by(isa, avx2, input, weights, stride, 0, |row, buf, _| {
        let mut o = out.lock().expect("lock");
        for ox in 0..g.wo {
            o[(row * g.wo + ox) * co..][..co].copy_from_slice(&buf[ox * g.co_pad..][..co]);
        }
    });
    out.into_inner().expect("lock")
}

/// Removes the `+a` that each exactly-zero weight added to row `oy`'s dots (see `zeros`).
fn correct_zero_weights(image: &[u64], zeros: &[(usize, usize, usize)], g: &BconvGeom, oy: usize, dots: &mut [i32]) {
    let (ky0, ky1) = g.ky_range(oy);
    for &(o, tap, i) in zeros {
        let (ky, kx) = (tap / g.k, tap % g.k);
        if ky < ky0 || ky >= ky1 {
            continue;
        }
        let iy = oy * g.stride + ky - g.pad;
        for ox in 0..g.wo {
            let (kx0, kx1) = g.kx_range(ox);
            if kx < kx0 || kx >= kx1 {
                continue;
            }
            let ix = ox * g.stride + kx - g.pad;
            let negative = image[g.pixel(iy, ix) + i / 64] >> (i % 64) & 1 == 1;
            dots[ox * g.co_pad + o] -= if negative { -1 } else { 1 };
        }
    }
}
