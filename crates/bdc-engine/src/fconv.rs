//! Float convolution for the parts that stay float (ResNet, FPN, depth net, the float 3×3 of
//! the BEV neck, the head's MLP) in NHWC: tiled im2col (none for a 1×1) + our own GEMM
//! (`kernels::sgemm`: weights prepacked into panels at load, bias / residual / ReLU applied in
//! registers before the one store), BN folded into the weights at load. Beside it a
//! direct-loop reference that the tests compare against.
use crate::kernels::sgemm;
use crate::kernels::table::Kernels;
use crate::tensor::Tensor;
use rayon::prelude::*;

/// A float conv with BN already folded in. The weights (`[tap][ci][co]`, the GEMM's K × N) are
/// kept only as [`sgemm::pack`] panels, so the packed copy costs no memory
/// ([`weight`](Self::weight) unpacks them), or, when every weight is 0 or its output
/// channel's ±magnitude, as two bit planes (see [`Weights::Signs`]).
#[derive(Debug, Clone)]
pub struct FloatConv {
    pub co: usize,
    pub ci: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
    /// Tap spacing: 1, except the 4D depth net's ASPP (6, 12, 18 with `pad = dilation`).
    pub dilation: usize,
    weights: Weights,
    pub bias: Vec<f32>,
    /// The weights as bf16 AMX tiles `(tiles, kpad, copad)`, made on the first AMX bf16 run.
    bf16: std::sync::OnceLock<(Vec<u16>, usize, usize)>,
    /// The weights as AVX512-BF16 panels `(panels, k2)`, made on the first such run.
    bf16_pairs: std::sync::OnceLock<(Vec<u16>, usize)>,
    /// A binary-weight 1 × 1's lookup tables (`crate::sign_lut`), made on its first run where
    /// the kernel table runs them; `None` inside where the conv does not suit them.
    sign_lut: std::sync::OnceLock<Option<crate::sign_lut::SignLut>>,
}

/// How a float conv holds its weights.
#[derive(Debug, Clone, PartialEq)]
pub enum Weights {
    /// [`sgemm::pack`] panels.
    Panels(Vec<f32>),
    /// Every weight is 0 or `±mags[o]`: a BDC unit's binary-weight 1×1 on real activations
    /// and its channel-weight branch (spec §1.2, `scaling_factor · sign(W)`), which BDC-T has
    /// 123 of. Held as they are in the deploy file, sign and zero bits over `[tap][ci][co]`
    /// (2 bits a weight instead of 32: 4 MiB instead of 66 in BDC-T, issue 24's peak-memory
    /// target), and expanded into panels for each run (a K × N pass, against the GEMM's
    /// M × K × N); the expanded values are exactly the f32 weights, so the same bits.
    Signs { mags: Vec<f32>, neg: Vec<u64>, zero: Vec<u64> },
}

impl Weights {
    /// From `[tap][ci][co]` weights: [`Signs`](Self::Signs) when every weight is 0 or its
    /// output channel's ±magnitude, else panels.
    fn new(weight: &[f32], kdim: usize, co: usize) -> Self {
        match binary_magnitudes(weight, co) {
            Some(mags) => Weights::Signs {
                mags,
                neg: pack_bits(weight.iter().map(|&v| v < 0.0), weight.len()),
                zero: pack_bits(weight.iter().map(|&v| v == 0.0), weight.len()),
            },
            None => Weights::Panels(sgemm::pack(weight, kdim, co)),
        }
    }

    /// The GEMM's panels: borrowed, or expanded from the bit planes.
    fn panels(&self, kdim: usize, co: usize) -> std::borrow::Cow<'_, [f32]> {
        match self {
            Weights::Panels(p) => std::borrow::Cow::Borrowed(p),
            Weights::Signs { mags, neg, zero } => {
                // A panel's row is one u32 of bits (`bits32`).
                const NR: usize = 32;
                const _: () = assert!(sgemm::NR == NR);
                let len = co.div_ceil(NR) * kdim * NR;
                let mut p: Vec<f32> = Vec::with_capacity(len);
                p.spare_capacity_mut()[..len].par_chunks_mut(kdim * NR).enumerate().for_each(|(panel, dst)| {
                    let o0 = panel * NR;
                    let lanes = NR.min(co - o0);
                    let live = if lanes == 32 { !0u32 } else { (1u32 << lanes) - 1 };
                    let mag: [u32; NR] = std::array::from_fn(|l| if l < lanes { mags[o0 + l].to_bits() } else { 0 });
                    for (kk, out) in dst.chunks_exact_mut(NR).enumerate() {
                        // The panel's 32 weights of row `kk` are 32 consecutive bits.
                        let b0 = kk * co + o0;
                        let (negative, keep) = (bits32(neg, b0), !bits32(zero, b0) & live);
                        for (l, v) in out.iter_mut().enumerate() {
                            let bit = 1u32 << l;
                            let sign = if negative & bit != 0 { 0x8000_0000 } else { 0 };
                            v.write(f32::from_bits(if keep & bit != 0 { mag[l] | sign } else { 0 }));
                        }
                    }
                });
                // SAFETY: the panels' chunks cover all `len` values and each is written above.
                unsafe { p.set_len(len) };
                std::borrow::Cow::Owned(p)
            }
        }
    }
}

/// The 32 bits of `bits` from bit `b0` on (bits past the end read as 0).
#[inline]
fn bits32(bits: &[u64], b0: usize) -> u32 {
    let (w, s) = (b0 / 64, b0 % 64);
    let lo = bits.get(w).map_or(0, |&v| v >> s);
    let hi = if s > 32 { bits.get(w + 1).map_or(0, |&v| v << (64 - s)) } else { 0 };
    (lo | hi) as u32
}

/// Per output channel, the one magnitude all its non-zero weights share, if they do.
pub fn binary_magnitudes(weight: &[f32], co: usize) -> Option<Vec<f32>> {
    let mut mags = vec![0.0f32; co];
    for (idx, &v) in weight.iter().enumerate() {
        let o = idx % co;
        let a = v.abs();
        // An infinite or NaN weight is not a magnitude (the reader refuses one).
        if !a.is_finite() {
            return None;
        }
        if a == 0.0 {
            continue;
        }
        if mags[o] == 0.0 {
            mags[o] = a;
        } else if mags[o] != a {
            return None;
        }
    }
    Some(mags)
}

/// `n` flags as little-endian bits in u64 words.
pub fn pack_bits(flags: impl Iterator<Item = bool>, n: usize) -> Vec<u64> {
    let mut bits = vec![0u64; n.div_ceil(64)];
    for (i, f) in flags.enumerate() {
        if f {
            bits[i / 64] |= 1 << (i % 64);
        }
    }
    bits
}

/// Equal convs are equal whether or not their bf16 copy has been made, and whichever way
/// their weights are held.
impl PartialEq for FloatConv {
    fn eq(&self, o: &Self) -> bool {
        (self.co, self.ci, self.k, self.stride, self.pad, self.dilation) == (o.co, o.ci, o.k, o.stride, o.pad, o.dilation)
            && (self.weights == o.weights || self.weight() == o.weight())
            && self.bias == o.bias
    }
}

/// The precision of the float convs, GEMMs and the head's MLP (binary layers are exact either
/// way): f32 (the default), or bf16 products with f32 accumulation on AMX-BF16, else on
/// AVX512-BF16.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Precision {
    F32,
    Bf16,
}

/// Which instructions run the bf16 products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Bf16Kernel {
    /// `TDPBF16PS` tiles (Sapphire Rapids and later).
    Amx,
    /// `VDPBF16PS` vectors (Cooper Lake, Zen 4/5, and any AMX CPU).
    Avx512Bf16,
}

impl Bf16Kernel {
    pub fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            match self {
                Bf16Kernel::Amx => crate::Isa::Avx512.supported() && crate::kernels::amx::detect_bf16(),
                Bf16Kernel::Avx512Bf16 => crate::kernels::avx512bf16::detect(),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        false
    }

    pub fn name(self) -> &'static str {
        match self {
            Bf16Kernel::Amx => "amx-bf16",
            Bf16Kernel::Avx512Bf16 => "avx512-bf16",
        }
    }

    /// Selects the kernel of the bf16 precision for this process (the default is the best the
    /// CPU has: AMX-BF16, else AVX512-BF16); refused where the CPU lacks it.
    pub fn set(self) -> Result<(), String> {
        if !self.supported() {
            return Err(format!("this CPU has no {}", self.name()));
        }
        BF16_KERNEL.store(self as u8, std::sync::atomic::Ordering::Relaxed);
        Ok(())
    }

    /// The kernel set with [`set`](Self::set), else the best this CPU has (AMX-BF16, then
    /// AVX512-BF16).
    pub fn current() -> Bf16Kernel {
        match BF16_KERNEL.load(std::sync::atomic::Ordering::Relaxed) {
            k if k == Bf16Kernel::Avx512Bf16 as u8 => Bf16Kernel::Avx512Bf16,
            k if k == Bf16Kernel::Amx as u8 => Bf16Kernel::Amx,
            _ if Bf16Kernel::Amx.supported() => Bf16Kernel::Amx,
            _ => Bf16Kernel::Avx512Bf16,
        }
    }
}

static BF16: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
/// `u8::MAX` until [`Bf16Kernel::set`]: the best the CPU has.
static BF16_KERNEL: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(u8::MAX);

impl Precision {
    pub fn parse(s: &str) -> Option<Precision> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" | "fp32" | "float32" => Some(Precision::F32),
            "bf16" | "bfloat16" => Some(Precision::Bf16),
            _ => None,
        }
    }

    /// Whether this CPU can run the precision.
    pub fn supported(self) -> bool {
        match self {
            Precision::F32 => true,
            Precision::Bf16 => Bf16Kernel::Amx.supported() || Bf16Kernel::Avx512Bf16.supported(),
        }
    }

    /// Sets the process-wide precision of the float paths; bf16 picks AMX-BF16 where the CPU
    /// has it, else AVX512-BF16, and is refused where it has neither.
    pub fn set(self) -> Result<(), String> {
        if !self.supported() {
            return Err("bf16 needs a CPU with AMX-BF16 or AVX512-BF16 (Sapphire Rapids, Cooper Lake, Zen 4 or later); this one has neither, use f32".into());
        }
        if self == Precision::Bf16 {
            // `BDC_ENGINE_BF16=avx512-bf16` runs the AVX512-BF16 kernel on an AMX CPU too (to
            // measure what a CPU without AMX gets).
            let forced =
                std::env::var("BDC_ENGINE_BF16").ok().is_some_and(|v| v.replace(['-', '_'], "").eq_ignore_ascii_case("avx512bf16"));
            let kernel = if Bf16Kernel::Amx.supported() && !forced { Bf16Kernel::Amx } else { Bf16Kernel::Avx512Bf16 };
            kernel.set()?;
        }
        BF16.store(self == Precision::Bf16, std::sync::atomic::Ordering::Relaxed);
        Ok(())
    }

    pub fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }

    pub fn current() -> Precision {
        if BF16.load(std::sync::atomic::Ordering::Relaxed) {
            Precision::Bf16
        } else {
            Precision::F32
        }
    }
}

/// Inference BN as a per-channel affine: `y = scale·x + shift`.
#[derive(Debug, Clone, PartialEq)]
pub struct Affine {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

impl Affine {
    /// From BN's weight, bias, running mean and running var (PyTorch eps 1e-5).
    pub fn from_bn(gamma: &[f32], beta: &[f32], mean: &[f32], var: &[f32], eps: f64) -> Self {
        let scale: Vec<f32> = gamma.iter().zip(var).map(|(&g, &v)| (g as f64 / (v as f64 + eps).sqrt()) as f32).collect();
        let shift = beta.iter().zip(mean).zip(&scale).map(|((&b, &m), &s)| (b as f64 - m as f64 * s as f64) as f32).collect();
        Self { scale, shift }
    }

    pub fn identity(c: usize) -> Self {
        Self { scale: vec![1.0; c], shift: vec![0.0; c] }
    }
}

/// What happens to a conv's output before it is stored.
#[derive(Debug, Clone, Copy, Default)]
pub struct Epilogue<'a> {
    /// Added before the ReLU (a ResNet bottleneck's identity), NHWC like the output.
    pub residual: Option<&'a [f32]>,
    pub relu: bool,
}

impl FloatConv {
    /// From PyTorch OIHW weights, an optional bias and an optional BN to fold in.
    pub fn from_oihw(
        weight: &[f32],
        bias: Option<&[f32]>,
        bn: Option<&Affine>,
        co: usize,
        ci: usize,
        k: usize,
        stride: usize,
        pad: usize,
    ) -> Self {
        assert_eq!(weight.len(), co * ci * k * k, "conv weight does not match its shape");
        let mut w = vec![0.0f32; k * k * ci * co];
        let mut b = bias.map(|b| b.to_vec()).unwrap_or_else(|| vec![0.0; co]);
        for o in 0..co {
            let s = bn.map_or(1.0, |a| a.scale[o]);
            for i in 0..ci {
                for t in 0..k * k {
                    w[(t * ci + i) * co + o] = weight[(o * ci + i) * k * k + t] * s;
                }
            }
            if let Some(a) = bn {
                b[o] = b[o] * a.scale[o] + a.shift[o];
            }
        }
        Self::new(co, ci, k, stride, pad, w, b)
    }

    /// From folded weights `[tap][ci][co]` and the bias (the deploy file).
    pub fn new(co: usize, ci: usize, k: usize, stride: usize, pad: usize, weight: Vec<f32>, bias: Vec<f32>) -> Self {
        assert_eq!(weight.len(), k * k * ci * co, "conv weight does not match its shape");
        Self::from_weights(co, ci, k, stride, pad, Weights::new(&weight, k * k * ci, co), bias)
    }

    /// From weights held as the deploy file holds them (its bit planes stay bit planes).
    pub fn from_weights(co: usize, ci: usize, k: usize, stride: usize, pad: usize, weights: Weights, bias: Vec<f32>) -> Self {
        let n = k * k * ci * co;
        match &weights {
            Weights::Panels(p) => {
                assert_eq!(p.len(), co.div_ceil(sgemm::NR) * k * k * ci * sgemm::NR, "conv panels do not match the shape")
            }
            Weights::Signs { mags, neg, zero } => assert!(
                mags.len() == co && neg.len() == n.div_ceil(64) && zero.len() == n.div_ceil(64),
                "conv bit planes do not match the shape"
            ),
        }
        Self {
            co,
            ci,
            k,
            stride,
            pad,
            dilation: 1,
            weights,
            bias,
            bf16: std::sync::OnceLock::new(),
            bf16_pairs: std::sync::OnceLock::new(),
            sign_lut: std::sync::OnceLock::new(),
        }
    }

    /// The folded weights, `[tap][ci][co]` row-major (unpacked from the panels).
    pub fn weight(&self) -> Vec<f32> {
        sgemm::unpack(&self.panels(), self.kdim(), self.co)
    }

    /// How the weights are held (the deploy file writes bit planes as they are).
    pub fn weights(&self) -> &Weights {
        &self.weights
    }

    /// The GEMM's weight panels ([`sgemm::pack`]): borrowed, or expanded from bit planes.
    pub fn panels(&self) -> std::borrow::Cow<'_, [f32]> {
        self.weights.panels(self.kdim(), self.co)
    }

    /// Outputs `o0 .. o0 + dst.len()` of weight row `i` (input index `i` of a 1 × 1, or
    /// `[tap][ci]` index of a k × k) into `dst`: the values [`panels`](Self::panels) holds,
    /// read from the bit planes without expanding the whole conv (the channel-weight branch's
    /// mat-vec needs each row once per frame; expanding all panels for it cost a K × N pass
    /// per image: 12–14 ms of a 1024-channel BDC unit's 50 in BDC-T's image neck on a Zen 3).
    pub fn weight_row_into(&self, i: usize, o0: usize, dst: &mut [f32]) {
        assert!(i < self.kdim() && o0 + dst.len() <= self.co, "weight row {i}, outputs {o0}..{}", o0 + dst.len());
        match &self.weights {
            Weights::Panels(p) => {
                for (d, &v) in dst.iter_mut().zip(sgemm::row(p, self.kdim(), self.co, i).flatten().skip(o0)) {
                    *d = v;
                }
            }
            Weights::Signs { mags, neg, zero } => {
                let (b0, n) = (i * self.co + o0, dst.len());
                // 32 weights a step from one word of each plane (`bits32`), branch-free so that
                // the step runs in vectors: `+0.0` for a zero weight, else the magnitude with
                // the weight's sign bit, as `Weights::panels` writes them.
                for (j0, (d, m)) in dst.chunks_mut(32).zip(mags[o0..o0 + n].chunks(32)).enumerate() {
                    let (nw, zw) = (bits32(neg, b0 + 32 * j0), bits32(zero, b0 + 32 * j0));
                    for (l, (d, m)) in d.iter_mut().zip(m).enumerate() {
                        let sign = (nw >> l & 1) << 31;
                        let keep = (zw >> l & 1).wrapping_sub(1);
                        *d = f32::from_bits((m.to_bits() | sign) & keep);
                    }
                }
            }
        }
    }

    /// Row `i` of the weights (`co` values for input index `i`), panel by panel, from
    /// [`panels`](Self::panels).
    pub fn weight_row<'a>(&self, panels: &'a [f32], i: usize) -> impl Iterator<Item = &'a [f32]> {
        sgemm::row(panels, self.kdim(), self.co, i)
    }

    fn kdim(&self) -> usize {
        self.k * self.k * self.ci
    }

    /// The same conv with its taps `dilation` pixels apart.
    pub fn with_dilation(mut self, dilation: usize) -> Self {
        self.dilation = dilation.max(1);
        self
    }

    /// The span of the kernel in input pixels.
    fn span(&self) -> usize {
        self.dilation * (self.k - 1) + 1
    }

    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        ((h + 2 * self.pad - self.span()) / self.stride + 1, (w + 2 * self.pad - self.span()) / self.stride + 1)
    }

    /// Output pixels per GEMM tile for `m` pixels in all: at most `max_rows` (the table's
    /// `tile_rows`; 252 = 18 register tiles, so a
    /// K-block of them stays in L2 while every weight panel passes), and a number of tiles
    /// that is a multiple of the thread count, so no thread waits on a last odd tile (one
    /// camera's stage 4 is only 176 pixels).
    fn tile_rows(m: usize, max_rows: usize) -> usize {
        let threads = rayon::current_num_threads().max(1);
        let tiles = m.div_ceil(max_rows.max(14)).max(1).div_ceil(threads) * threads;
        m.div_ceil(tiles).div_ceil(14).max(1) * 14
    }

    /// The conv on the kernels of `k` (the kernel table's row of the path being run): its
    /// f32 GEMM and blocking, or its bf16 GEMM when the process runs bf16 and the path can.
    pub fn forward(&self, k: &Kernels, x: &Tensor, epi: Epilogue) -> Tensor {
        self.forward_then(k, x, epi, &|_, _| {})
    }

    /// [`forward`](Self::forward), then `then(first_pixel, rows)` on each tile of finished
    /// output rows (`rows` is whole pixels of `co` channels) by the task that wrote it, while
    /// the tile is still in cache: an elementwise step after the conv (a BDC unit's RPReLU)
    /// without a second pass over the whole activation (issue 24, item 3). The same values
    /// as running it over the output afterwards.
    pub fn forward_then(&self, k: &Kernels, x: &Tensor, epi: Epilogue, then: &(dyn Fn(usize, &mut [f32]) + Sync)) -> Tensor {
        assert_eq!(x.c, self.ci, "conv: input has {} channels, weights expect {}", x.c, self.ci);
        if let Some((lut, kernel)) = self.sign_lut_for(k).filter(|_| epi.residual.is_none() && !epi.relu) {
            let rows = x.n * x.h * x.w;
            let mut data: Vec<f32> = Vec::with_capacity(rows * self.co);
            // SAFETY: the lookups write every one of the `rows × co` values before anyone reads
            // them (as the GEMM's tiles do in `forward_im2col`).
            let dst =
                unsafe { &mut *(&mut data.spare_capacity_mut()[..rows * self.co] as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) };
            lut.forward_then(kernel, &x.data, rows, dst, then);
            // SAFETY: written above.
            unsafe { data.set_len(rows * self.co) };
            return Tensor::from_vec(x.n, x.h, x.w, self.co, data);
        }
        #[cfg(target_arch = "x86_64")]
        if runs_bf16(k, self, x) {
            return self.forward_bf16(k, x, epi, then);
        }
        if let Some(tile) = self.winograd_tile(k, x) {
            return crate::winograd::forward(self, k, tile, x, epi, then);
        }
        self.forward_im2col(k, x, epi, then)
    }

    /// The Winograd transform the f32 path runs this conv on `x` by, if any: the table's, where
    /// the conv's shape allows it.
    fn winograd_tile(&self, k: &Kernels, x: &Tensor) -> Option<crate::winograd::Tile> {
        k.winograd.filter(|_| crate::winograd::applies(self, x.h, x.w))
    }

    /// [`forward_then`](Self::forward_then) by im2col + GEMM on any conv (f32): what the
    /// Winograd path is measured and tested against.
    pub fn forward_im2col(&self, k: &Kernels, x: &Tensor, epi: Epilogue, then: &(dyn Fn(usize, &mut [f32]) + Sync)) -> Tensor {
        let (ho, wo) = self.out_size(x.h, x.w);
        let m_total = x.n * ho * wo;
        let kdim = self.kdim();
        let tile = Self::tile_rows(m_total, k.blocking.tile_rows);
        let direct = self.k == 1 && self.stride == 1 && self.pad == 0;
        let mut data: Vec<f32> = Vec::with_capacity(m_total * self.co);
        // A tile's im2col rows whole when they fit in half of L2 (the 7×7 stem: 148 KiB), else
        // one K block at a time (`Gemm::run_k_block`), so that the block stays in L2 between
        // its write and the panels' reads (a 3×3 over 256 channels is 2.3 MiB a tile, four
        // times Zen 2's L2). Both give the same bits.
        let kc = k.blocking.f32_kc;
        let l2 = if k.cpu.l2 == 0 { 512 * 1024 } else { k.cpu.l2 };
        // Measured on Zen 2 (512 KiB L2), side by side, best of four: blocks 3–8 % faster for
        // K = 1152 … 4608, 13 % slower for K = 576 (ResNet's layer1 3×3), whose whole tile
        // (580 KiB) is only just over half of L2; so blocks from K = 1024.
        let whole = kdim < 1024 || tile * kdim * std::mem::size_of::<f32>() <= l2 / 2;
        let block_cols = if whole { kdim } else { kc.min(kdim) };
        let panels = self.panels();
        data.spare_capacity_mut()[..m_total * self.co].par_chunks_mut(tile * self.co).enumerate().for_each_init(
            || vec![0.0f32; if direct { 0 } else { tile * block_cols }],
            |cols, (t, dst)| {
                let m0 = t * tile;
                let rows = dst.len() / self.co;
                let residual = epi.residual.map(|r| &r[m0 * self.co..(m0 + rows) * self.co]);
                if direct {
                    self.gemm_rows(k, &panels, &x.data[m0 * self.ci..(m0 + rows) * self.ci], rows, residual, epi.relu, dst);
                } else if whole {
                    let block = &mut cols[..rows * kdim];
                    im2col_block(x, self, ho, wo, m0, 0..kdim, block);
                    self.gemm_rows(k, &panels, block, rows, residual, epi.relu, dst);
                } else {
                    self.gemm_k_blocks(k, &panels, x, (ho, wo), m0, cols, residual, epi.relu, dst);
                }
                // SAFETY: the GEMM wrote every value of the tile.
                then(m0, unsafe { &mut *(dst as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) });
            },
        );
        // SAFETY: the chunks cover all m_total × co values and the GEMM writes every one.
        unsafe { data.set_len(m_total * self.co) };
        let out = Tensor::from_vec(x.n, ho, wo, self.co, data);
        debug_assert_eq!(m_total * self.co, out.data.len());
        out
    }

    /// One tile's GEMM with its im2col rows made one K block at a time into `cols`.
    #[allow(clippy::too_many_arguments)]
    fn gemm_k_blocks(
        &self,
        k: &Kernels,
        panels: &[f32],
        x: &Tensor,
        (ho, wo): (usize, usize),
        m0: usize,
        cols: &mut [f32],
        residual: Option<&[f32]>,
        relu: bool,
        dst: &mut [std::mem::MaybeUninit<f32>],
    ) {
        let (kdim, kc) = (self.kdim(), k.blocking.f32_kc);
        let rows = dst.len() / self.co;
        for k0 in (0..kdim).step_by(kc) {
            let kb = kc.min(kdim - k0);
            let block = &mut cols[..rows * kb];
            im2col_block(x, self, ho, wo, m0, k0..k0 + kb, block);
            sgemm::Gemm { a: block, lda: kb, rows, k: kdim, co: self.co, panels, bias: &self.bias, residual, relu }
                .run_k_block(k.sgemm, kc, k0, dst);
        }
    }

    /// `forward` with bf16 products and f32 accumulation on AMX-BF16: each tile of output
    /// pixels is im2col'd (or, for a 1×1, read directly), rounded to bf16 and multiplied by the
    /// bf16 weight tiles (made once per conv); bias, residual and ReLU in f32 as in `forward`.
    #[cfg(target_arch = "x86_64")]
    fn forward_bf16(&self, k: &Kernels, x: &Tensor, epi: Epilogue, then: &(dyn Fn(usize, &mut [f32]) + Sync)) -> Tensor {
        use crate::kernels::amx;
        if Bf16Kernel::current() == Bf16Kernel::Avx512Bf16 {
            return self.forward_bf16_pairs(k, x, epi, then);
        }
        let (ho, wo) = self.out_size(x.h, x.w);
        let mut out = Tensor::zeros(x.n, ho, wo, self.co);
        let kdim = self.k * self.k * self.ci;
        let (wb, kpad, copad) = self.bf16.get_or_init(|| amx::pack_bf16_weights(&self.weight(), kdim, self.co));
        let (kpad, copad) = (*kpad, *copad);
        let tile = ((131072 / kpad.max(1)) / amx::PIXELS * amx::PIXELS).clamp(amx::PIXELS, 256);
        let direct = self.k == 1 && self.stride == 1 && self.pad == 0;
        let co = self.co;
        out.data.par_chunks_mut(tile * co).enumerate().for_each_init(
            || (vec![0u16; tile * kpad], vec![0.0f32; tile * copad]),
            |(a, c), (t, dst)| {
                let m0 = t * tile;
                let rows = dst.len() / co;
                let rows_pad = rows.div_ceil(amx::PIXELS) * amx::PIXELS;
                // SAFETY: bf16 is only set where AMX-BF16 and AVX-512 are available
                // (`Precision::set`); the buffers have the sizes the kernels document.
                unsafe {
                    if direct {
                        amx::rows_to_bf16(&x.data[m0 * self.ci..(m0 + rows) * self.ci], rows, kdim, kpad, a);
                    } else {
                        im2col_bf16(x, self, ho, wo, m0, rows, kpad, a);
                    }
                    amx::configure();
                    amx::gemm_bf16(a, wb, rows_pad, kpad, copad, c);
                }
                for r in 0..rows {
                    let (d, src) = (&mut dst[r * co..(r + 1) * co], &c[r * copad..r * copad + co]);
                    for ((d, &v), &b) in d.iter_mut().zip(src).zip(&self.bias) {
                        *d = v + b;
                    }
                }
                finish(dst, epi.residual.map(|r| &r[m0 * co..(m0 + rows) * co]), epi.relu);
                then(m0, dst);
            },
        );
        out
    }

    /// `forward_bf16` on AVX512-BF16 (`kernels::avx512bf16`): the same bf16 rows (im2col'd,
    /// or a 1×1's pixels, rounded once), K padded to pairs, K blocks of the table's
    /// `bf16_kc2`; bias, residual and ReLU applied in registers before the one store, into an
    /// output that is never zeroed first.
    #[cfg(target_arch = "x86_64")]
    fn forward_bf16_pairs(&self, k: &Kernels, x: &Tensor, epi: Epilogue, then: &(dyn Fn(usize, &mut [f32]) + Sync)) -> Tensor {
        use crate::kernels::{amx, avx512bf16};
        let (ho, wo) = self.out_size(x.h, x.w);
        let m_total = x.n * ho * wo;
        let kdim = self.kdim();
        let (wb, k2) = self.bf16_pairs.get_or_init(|| avx512bf16::pack_weights(&self.weight(), kdim, self.co));
        let (k2, kpad) = (*k2, 2 * *k2);
        let tile = Self::tile_rows(m_total, k.blocking.tile_rows);
        let direct = self.k == 1 && self.stride == 1 && self.pad == 0;
        let co = self.co;
        let mut data: Vec<f32> = Vec::with_capacity(m_total * co);
        data.spare_capacity_mut()[..m_total * co].par_chunks_mut(tile * co).enumerate().for_each_init(
            || vec![0u16; tile * kpad],
            |a, (t, dst)| {
                let m0 = t * tile;
                let rows = dst.len() / co;
                // SAFETY: this kernel is only selected where AVX512-BF16, F and BW exist
                // (`Bf16Kernel::set`); the buffers have the sizes the kernels document.
                unsafe {
                    if direct {
                        amx::rows_to_bf16(&x.data[m0 * self.ci..(m0 + rows) * self.ci], rows, kdim, kpad, a);
                    } else {
                        im2col_bf16(x, self, ho, wo, m0, rows, kpad, a);
                    }
                    avx512bf16::Bf16Gemm {
                        a,
                        lda: kpad,
                        rows,
                        k2,
                        panels: wb,
                        co,
                        bias: &self.bias,
                        residual: epi.residual.map(|r| &r[m0 * co..(m0 + rows) * co]),
                        relu: epi.relu,
                    }
                    .run(k.blocking.bf16_kc2, dst);
                    // SAFETY: the GEMM wrote every value of the tile.
                    then(m0, &mut *(dst as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]));
                }
            },
        );
        // SAFETY: the chunks cover all m_total × co values and the GEMM writes every one.
        unsafe { data.set_len(m_total * co) };
        Tensor::from_vec(x.n, ho, wo, co, data)
    }

    /// `dst = relu?(bias + lhs · W + residual)` for `rows` output pixels: `lhs` is
    /// `rows × (k·k·ci)` (im2col rows, or the input pixels of a 1×1), `dst` `rows × co`, all
    /// row-major. The one f32 GEMM call of `forward` and `forward_in_place`, so both give the
    /// same bits.
    #[allow(clippy::too_many_arguments)]
    fn gemm_rows(
        &self,
        k: &Kernels,
        panels: &[f32],
        lhs: &[f32],
        rows: usize,
        residual: Option<&[f32]>,
        relu: bool,
        dst: &mut [std::mem::MaybeUninit<f32>],
    ) {
        let kdim = self.kdim();
        sgemm::Gemm { a: lhs, lda: kdim, rows, k: kdim, co: self.co, panels, bias: &self.bias, residual, relu }.run_with(
            k.sgemm,
            k.blocking.f32_kc,
            dst,
        );
    }

    /// Whether [`pointwise_rows`](Self::pointwise_rows) computes this conv on `x` as
    /// [`forward`](Self::forward) would: a 1 × 1, stride-1 conv that runs in f32 under the
    /// current precision.
    pub fn runs_f32_pointwise(&self, k: &Kernels, x: &Tensor) -> bool {
        self.k == 1 && self.stride == 1 && self.pad == 0 && !runs_bf16(k, self, x) && self.sign_lut_for(k).is_none()
    }

    /// The lookup tables and kernel this conv runs by on the kernels of `k`, if it does: a
    /// 1 × 1 whose weights are all `±|w_o|` (a BDC unit's binary-weight conv on real
    /// activations, held as [`Weights::Signs`]; the outputs with an exactly-zero weight, at most
    /// one in eight, by plain sums: `SignLut::with_zeros`), where the table runs lookups
    /// (`Kernels::sign_lut`). Every path that does gives the same bits (`crate::sign_lut`).
    pub fn sign_lut_for(&self, k: &Kernels) -> Option<(&crate::sign_lut::SignLut, crate::sign_lut::SignLutKernel)> {
        let kernel = k.sign_lut?;
        if !(self.k == 1 && self.stride == 1 && self.pad == 0) {
            return None;
        }
        let lut = self.sign_lut.get_or_init(|| match &self.weights {
            Weights::Signs { mags, neg, zero } => {
                let co = self.co;
                let bit = |plane: &[u64], i: usize, o: usize| plane[(i * co + o) / 64] >> ((i * co + o) % 64) & 1 != 0;
                crate::sign_lut::SignLut::with_zeros(self.ci, co, |i, o| !bit(neg, i, o), |i, o| bit(zero, i, o), mags, &self.bias)
            }
            _ => None,
        });
        lut.as_ref().map(|l| (l, kernel))
    }

    /// A 1 × 1 conv's GEMM (bias, no activation) on `rows` pixels of `lhs` (`rows × ci`) into
    /// `out` (`rows × co`), on the calling thread, with `panels` from [`panels`](Self::panels):
    /// the bits of [`forward`](Self::forward)'s tiles (the same kernel and K blocks; rows do not
    /// change a row's sums), so that a chain of 1 × 1s (the occupancy head's MLP) can run one
    /// block of pixels through every layer while the block's intermediates stay in L2. Only
    /// where [`runs_f32_pointwise`](Self::runs_f32_pointwise) holds.
    pub fn pointwise_rows(&self, k: &Kernels, panels: &[f32], lhs: &[f32], rows: usize, out: &mut [f32]) {
        assert!(self.k == 1 && self.stride == 1 && self.pad == 0, "pointwise_rows: a {}×{} conv", self.k, self.k);
        assert!(lhs.len() >= rows * self.ci && out.len() >= rows * self.co, "pointwise_rows: buffers for {rows} pixels");
        self.gemm_rows(k, panels, &lhs[..rows * self.ci], rows, None, false, sgemm::as_uninit(&mut out[..rows * self.co]));
    }

    /// Whether [`forward_in_place`](Self::forward_in_place) applies: a 1×1, stride-1 conv that
    /// keeps the channel count.
    pub fn in_place(&self) -> bool {
        self.k == 1 && self.stride == 1 && self.pad == 0 && self.ci == self.co
    }

    /// `forward(x)` (no residual, no ReLU) written over `x`: each tile of output pixels
    /// depends only on the same input pixels, so it is computed into a per-task buffer and
    /// copied back. The same GEMM calls as `forward`, so the same bits; one activation of this
    /// size less at the peak (the BDC units' 1×1 stages at the BEV neck's 200 × 200).
    pub fn forward_in_place(&self, k: &Kernels, x: &mut Tensor) {
        self.forward_in_place_then(k, x, &|_, _| {})
    }

    /// [`forward_in_place`](Self::forward_in_place), then `then` on each finished tile, as in
    /// [`forward_then`](Self::forward_then).
    pub fn forward_in_place_then(&self, k: &Kernels, x: &mut Tensor, then: &(dyn Fn(usize, &mut [f32]) + Sync)) {
        assert!(self.in_place() && x.c == self.ci, "in-place conv needs a 1×1, stride-1, ci = co conv");
        if let Some((lut, kernel)) = self.sign_lut_for(k) {
            let rows = x.n * x.h * x.w;
            lut.forward_in_place_then(kernel, &mut x.data, rows, then);
            return;
        }
        #[cfg(target_arch = "x86_64")]
        if runs_bf16(k, self, x) {
            *x = self.forward_bf16(k, x, Epilogue::default(), then);
            return;
        }
        let co = self.co;
        let tile = Self::tile_rows(x.data.len() / co, k.blocking.tile_rows);
        let panels = self.panels();
        x.data.par_chunks_mut(tile * co).enumerate().for_each_init(
            || vec![0.0f32; tile * co],
            |buf, (t, rows_data)| {
                let rows = rows_data.len() / co;
                let dst = &mut buf[..rows * co];
                self.gemm_rows(k, &panels, rows_data, rows, None, false, sgemm::as_uninit(dst));
                then(t * tile, dst);
                rows_data.copy_from_slice(dst);
            },
        );
    }

    /// Plain reference: direct loops, zero padding.
    pub fn reference(&self, x: &Tensor, epi: Epilogue) -> Tensor {
        let (ho, wo) = self.out_size(x.h, x.w);
        let weight = self.weight();
        let mut out = Tensor::zeros(x.n, ho, wo, self.co);
        for b in 0..x.n {
            for oy in 0..ho {
                for ox in 0..wo {
                    let p = (b * ho + oy) * wo + ox;
                    for o in 0..self.co {
                        let mut acc = self.bias[o] as f64;
                        for ky in 0..self.k {
                            for kx in 0..self.k {
                                let iy = (oy * self.stride + ky * self.dilation) as isize - self.pad as isize;
                                let ix = (ox * self.stride + kx * self.dilation) as isize - self.pad as isize;
                                if iy < 0 || ix < 0 || iy >= x.h as isize || ix >= x.w as isize {
                                    continue;
                                }
                                let q = (b * x.h + iy as usize) * x.w + ix as usize;
                                for i in 0..self.ci {
                                    acc += x.data[q * self.ci + i] as f64 * weight[((ky * self.k + kx) * self.ci + i) * self.co + o] as f64;
                                }
                            }
                        }
                        if let Some(r) = epi.residual {
                            acc += r[p * self.co + o] as f64;
                        }
                        out.data[p * self.co + o] = if epi.relu { acc.max(0.0) as f32 } else { acc as f32 };
                    }
                }
            }
        }
        out
    }
}

#[cfg(target_arch = "x86_64")]
/// Whether `conv` on `x` runs its bf16 GEMM: the process runs bf16, the path can, and (for the
/// AVX512-BF16 kernel) the conv gains by it. A conv with few K values per output (a 1 × 1 over
/// 64 channels) is bound by writing its output and by rounding its input to bf16, not by its
/// products, and a 3 × 3 over few channels runs faster in f32 by Winograd (2.25× fewer MACs) than
/// by bf16 im2col (2× the MACs per instruction): those stay f32, which is also nearer the
/// reference. The thresholds are the kernel table's (`Blocking::bf16_min_k`,
/// `bf16_min_winograd_ci`); AMX's tiles are not held to them (not measured there).
fn runs_bf16(k: &Kernels, conv: &FloatConv, x: &Tensor) -> bool {
    if !(k.bf16 && Precision::current() == Precision::Bf16) {
        return false;
    }
    if Bf16Kernel::current() == Bf16Kernel::Amx {
        return true;
    }
    let winograd = conv.winograd_tile(k, x).is_some();
    conv.kdim() >= k.blocking.bf16_min_k && !(winograd && conv.ci < k.blocking.bf16_min_winograd_ci)
}

fn finish(dst: &mut [f32], residual: Option<&[f32]>, relu: bool) {
    match (residual, relu) {
        (Some(r), true) => dst.iter_mut().zip(r).for_each(|(d, &r)| *d = (*d + r).max(0.0)),
        (Some(r), false) => dst.iter_mut().zip(r).for_each(|(d, &r)| *d += r),
        (None, true) => dst.iter_mut().for_each(|d| *d = d.max(0.0)),
        (None, false) => {}
    }
}

/// [`im2col`] straight into bf16 rows of `kpad` (the K padding zeroed), so the f32 matrix is
/// never written.
///
/// # Safety
/// The CPU must have AVX-512 F and BW; `cols` holds `rows × kpad`.
#[cfg(target_arch = "x86_64")]
unsafe fn im2col_bf16(x: &Tensor, conv: &FloatConv, ho: usize, wo: usize, m0: usize, rows: usize, kpad: usize, cols: &mut [u16]) {
    let kdim = conv.k * conv.k * conv.ci;
    for r in 0..rows {
        let dst = &mut cols[r * kpad..(r + 1) * kpad];
        dst[kdim..].fill(0);
        for_each_run(x, conv, ho, wo, m0 + r, |start, len, src| {
            let seg = &mut dst[start..start + len];
            match src {
                Some(s) => crate::kernels::amx::to_bf16(s, seg),
                None => seg.fill(0),
            }
        });
    }
}

/// Row `m` of the im2col matrix as runs: `f(start, len, Some(input))` for taps whose input
/// pixels are in the image (the `kx` taps of one `ky` are adjacent NHWC pixels, so they are
/// one contiguous run of up to `k·ci` values: one copy for a stem row's 21 floats instead of
/// seven), `f(start, len, None)` for the zero padding. `start`/`len` index the `[tap][ci]` row.
#[inline(always)]
fn for_each_run(x: &Tensor, conv: &FloatConv, ho: usize, wo: usize, m: usize, mut f: impl FnMut(usize, usize, Option<&[f32]>)) {
    let (k, ci) = (conv.k, conv.ci);
    let (b, rem) = (m / (ho * wo), m % (ho * wo));
    let (oy, ox) = (rem / wo, rem % wo);
    if conv.dilation > 1 {
        // Dilated taps are not adjacent pixels: one run per tap.
        let d = conv.dilation;
        for ky in 0..k {
            let iy = (oy * conv.stride + ky * d) as isize - conv.pad as isize;
            for kx in 0..k {
                let ix = (ox * conv.stride + kx * d) as isize - conv.pad as isize;
                let start = (ky * k + kx) * ci;
                if iy < 0 || ix < 0 || iy >= x.h as isize || ix >= x.w as isize {
                    f(start, ci, None);
                } else {
                    let q = (b * x.h + iy as usize) * x.w + ix as usize;
                    f(start, ci, Some(&x.data[q * ci..(q + 1) * ci]));
                }
            }
        }
        return;
    }
    let ix0 = (ox * conv.stride) as isize - conv.pad as isize;
    let kx_lo = (-ix0).clamp(0, k as isize) as usize;
    let kx_hi = (x.w as isize - ix0).clamp(kx_lo as isize, k as isize) as usize;
    for ky in 0..k {
        let iy = (oy * conv.stride + ky) as isize - conv.pad as isize;
        let row0 = ky * k * ci;
        if iy < 0 || iy >= x.h as isize || kx_lo == kx_hi {
            f(row0, k * ci, None);
            continue;
        }
        if kx_lo > 0 {
            f(row0, kx_lo * ci, None);
        }
        let q = (b * x.h + iy as usize) * x.w + (ix0 + kx_lo as isize) as usize;
        f(row0 + kx_lo * ci, (kx_hi - kx_lo) * ci, Some(&x.data[q * ci..(q + kx_hi - kx_lo) * ci]));
        if kx_hi < k {
            f(row0 + kx_hi * ci, (k - kx_hi) * ci, None);
        }
    }
}

/// Columns `ks` of the im2col rows `m0 .. m0 + rows` (`[tap][ci]` per output pixel, zeros
/// outside; `cols` is `rows × ks.len()`): the runs of [`for_each_run`] clipped to the K block.
fn im2col_block(x: &Tensor, conv: &FloatConv, ho: usize, wo: usize, m0: usize, ks: std::ops::Range<usize>, cols: &mut [f32]) {
    let kb = ks.len();
    for (r, dst) in cols.chunks_exact_mut(kb).enumerate() {
        for_each_run(x, conv, ho, wo, m0 + r, |start, len, src| {
            let (lo, hi) = (start.max(ks.start), (start + len).min(ks.end));
            if lo >= hi {
                return;
            }
            let seg = &mut dst[lo - ks.start..hi - ks.start];
            match src {
                Some(s) => seg.copy_from_slice(&s[lo - start..hi - start]),
                None => seg.fill(0.0),
            }
        });
    }
}
