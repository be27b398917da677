//! The bf16 GEMM for CPUs with AVX512-BF16 but no AMX-BF16 (Cooper Lake, Zen 4 and 5), issue 11
//! ("AMX-BF16, else AVX512-BF16"): `VDPBF16PS` multiplies 16 pairs of bf16 and adds both
//! products to 16 f32 accumulators, twice the multiply-adds of an f32 FMA per instruction.
//!
//! The same blocking as `sgemm` (14 × 32 register tile whose inner loop is `asm!` with five
//! row bases, weights prepacked in 32-channel panels, K in blocks of the kernel table's
//! `bf16_kc2` pairs, bias / residual / ReLU applied in registers before the one store), with
//! K taken in pairs: the weights are `[panel][k/2][32][2]` (a pair
//! of K rows interleaved per channel, as the instruction pairs them) and each A row's pair
//! `(a[2j], a[2j+1])` is broadcast as one 32-bit value.
//!
//! Per pair the instruction adds the odd product, then the even one, each product exact in f32
//! (8-bit significands) and each sum rounded to nearest even, denormals flushed; [`reference`]
//! does the same, so the kernel and the reference agree bit for bit (the tests assert it).
use super::sgemm::{lane_mask, Tile};
use std::arch::x86_64::*;

/// Output channels per weight panel.
pub const NR: usize = 32;
const MR: usize = 14;

/// Whether this CPU has the instructions (AVX-512 F/BW besides, for the bf16 rounding).
pub fn detect() -> bool {
    std::arch::is_x86_feature_detected!("avx512bf16")
        && std::arch::is_x86_feature_detected!("avx512f")
        && std::arch::is_x86_feature_detected!("avx512bw")
}

/// `w` (`k × co` row-major f32) rounded to bf16 as `[panel][k2][32][2]` panels, `k2 = ⌈k/2⌉`,
/// zero-padded past `k` and `co`.
pub fn pack_weights(w: &[f32], k: usize, co: usize) -> (Vec<u16>, usize) {
    assert_eq!(w.len(), k * co, "avx512bf16::pack_weights: weights are not k × co");
    let k2 = k.div_ceil(2);
    let mut p = vec![0u16; co.div_ceil(NR) * k2 * NR * 2];
    for kk in 0..k {
        for o in 0..co {
            p[(((o / NR) * k2 + kk / 2) * NR + o % NR) * 2 + kk % 2] = super::amx::bf16(w[kk * co + o]);
        }
    }
    (p, k2)
}

/// One bf16 GEMM: `c[r][o] = relu?(bias[o] + Σ_k a[r][k]·w[k][o] + residual[r][o])` for
/// `rows × co` (`c`, `residual` row stride `co`): `a` is `rows` bf16 rows of `2·k2` values
/// (zero past K) at row stride `lda` (even), `panels` from [`pack_weights`].
pub struct Bf16Gemm<'a> {
    pub a: &'a [u16],
    pub lda: usize,
    pub rows: usize,
    pub k2: usize,
    pub panels: &'a [u16],
    pub co: usize,
    pub bias: &'a [f32],
    pub residual: Option<&'a [f32]>,
    pub relu: bool,
}

impl Bf16Gemm<'_> {
    fn check(&self, c_len: usize) {
        let (rows, k2, co, lda) = (self.rows, self.k2, self.co, self.lda);
        assert!(k2 > 0, "avx512bf16::gemm: k = 0 (an empty reduction)");
        assert!(lda >= 2 * k2 && lda.is_multiple_of(2) && (rows == 0 || self.a.len() >= (rows - 1) * lda + 2 * k2), "avx512bf16::gemm: A");
        assert!(
            self.panels.len() == co.div_ceil(NR) * k2 * NR * 2 && self.bias.len() == co && c_len >= rows * co,
            "avx512bf16::gemm: sizes"
        );
        if let Some(r) = self.residual {
            assert!(r.len() >= rows * co, "avx512bf16::gemm: residual too small");
        }
    }

    /// Runs with K blocks of `kc2` pairs into `c`, which need not be initialised (the first
    /// block writes every output before any is read).
    ///
    /// # Safety
    /// The CPU must pass [`detect`].
    #[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
    pub unsafe fn run(&self, kc2: usize, c: &mut [std::mem::MaybeUninit<f32>]) {
        self.check(c.len());
        assert!(kc2 > 0, "avx512bf16::gemm: K block of 0");
        let (rows, k2, co, lda) = (self.rows, self.k2, self.co, self.lda);
        let cp = c.as_mut_ptr() as *mut f32;
        for j0 in (0..k2).step_by(kc2) {
            let kc = kc2.min(k2 - j0);
            let last = j0 + kc2 >= k2;
            for panel in 0..co.div_ceil(NR) {
                let o0 = panel * NR;
                let n = NR.min(co - o0);
                let tile = Tile {
                    b: self.panels.as_ptr().add((panel * k2 + j0) * NR * 2),
                    kc,
                    ldc: co,
                    masks: [lane_mask(n.min(16)), lane_mask(n.saturating_sub(16))],
                    bias: if j0 == 0 { Some(self.bias.as_ptr().add(o0)) } else { None },
                    residual: if last { self.residual.map(|r| r.as_ptr().add(o0)) } else { None },
                    relu: last && self.relu,
                };
                let mut r0 = 0;
                while r0 < rows {
                    let m = MR.min(rows - r0);
                    let ap = self.a.as_ptr().add(r0 * lda + 2 * j0) as *const u32;
                    let cr = cp.add(r0 * co + o0);
                    let res = tile.residual.map(|p| p.add(r0 * co));
                    macro_rules! go {
                        ($($n:literal)*) => {
                            match m {
                                $($n => micro::<$n>(ap, lda / 2, cr, res, &tile),)*
                                _ => unreachable!(),
                            }
                        };
                    }
                    go!(1 2 3 4 5 6 7 8 9 10 11 12 13 14);
                    r0 += m;
                }
            }
        }
    }

    /// Plain reference: per pair, `s += odd product; s += even product` in f32 (the
    /// instruction's order; each product is exact), denormal sums flushed to zero; then
    /// `+ residual`, then the ReLU.
    pub fn reference(&self, c: &mut [f32]) {
        self.check(c.len());
        let f = |h: u16| f32::from_bits((h as u32) << 16);
        let ftz = |v: f32| if v.is_subnormal() { 0.0f32.copysign(v) } else { v };
        let (k2, co, lda) = (self.k2, self.co, self.lda);
        for r in 0..self.rows {
            for o in 0..co {
                let mut s = self.bias[o];
                for j in 0..k2 {
                    let w = |q: usize| self.panels[(((o / NR) * k2 + j) * NR + o % NR) * 2 + q];
                    s = ftz(s + f(self.a[r * lda + 2 * j + 1]) * f(w(1)));
                    s = ftz(s + f(self.a[r * lda + 2 * j]) * f(w(0)));
                }
                if let Some(res) = self.residual {
                    s += res[r * co + o];
                }
                if self.relu {
                    s = s.max(0.0);
                }
                c[r * co + o] = s;
            }
        }
    }
}

/// `M × 32` outputs over `t.kc` K pairs; `lda2` is A's row stride in pairs.
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
#[inline]
unsafe fn micro<const M: usize>(a: *const u32, lda2: usize, c: *mut f32, residual: Option<*const f32>, t: &Tile<u16>) {
    let [m0, m1] = t.masks;
    // Separate lo/hi arrays keep the accumulators in registers (see `sgemm::micro`).
    let mut lo = [_mm512_setzero_ps(); M];
    let mut hi = [_mm512_setzero_ps(); M];
    for r in 0..M {
        let p = t.bias.unwrap_or(c.add(r * t.ldc));
        (lo[r], hi[r]) = (_mm512_maskz_loadu_ps(m0, p), _mm512_maskz_loadu_ps(m1, p.add(16)));
    }
    if M == 14 {
        let mut acc = [[_mm512_setzero_ps(); 2]; 14];
        for r in 0..14 {
            acc[r] = [lo[r], hi[r]];
        }
        inner14(a, lda2 * 4, t.b, t.kc, &mut acc);
        for r in 0..14 {
            (lo[r], hi[r]) = (acc[r][0], acc[r][1]);
        }
    } else {
        let mut rows = [a; M];
        for (r, p) in rows.iter_mut().enumerate() {
            *p = a.add(r * lda2);
        }
        for j in 0..t.kc {
            let w0: __m512bh = std::mem::transmute(_mm512_loadu_si512(t.b.add(j * NR * 2) as *const _));
            let w1: __m512bh = std::mem::transmute(_mm512_loadu_si512(t.b.add(j * NR * 2 + 32) as *const _));
            for r in 0..M {
                let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(*rows[r].add(j) as i32));
                lo[r] = _mm512_dpbf16_ps(lo[r], av, w0);
                hi[r] = _mm512_dpbf16_ps(hi[r], av, w1);
            }
        }
    }
    let zero = _mm512_setzero_ps();
    for r in 0..M {
        if let Some(res) = residual {
            let p = res.add(r * t.ldc);
            lo[r] = _mm512_add_ps(lo[r], _mm512_maskz_loadu_ps(m0, p));
            hi[r] = _mm512_add_ps(hi[r], _mm512_maskz_loadu_ps(m1, p.add(16)));
        }
        if t.relu {
            lo[r] = _mm512_max_ps(lo[r], zero);
            hi[r] = _mm512_max_ps(hi[r], zero);
        }
        let p = c.add(r * t.ldc);
        _mm512_mask_storeu_ps(p, m0, lo[r]);
        _mm512_mask_storeu_ps(p.add(16), m1, hi[r]);
    }
}

/// The 14-row inner loop (`kernels::inner14_asm`, shared with `sgemm`): per K pair two weight
/// vectors, fourteen 32-bit broadcasts of A's pair, 28 `VDPBF16PS`.
///
/// # Safety
/// AVX512-BF16; `kc ≥ 1`; `a` has 14 rows of `kc` pairs at `lda` bytes, `b` `kc × 32 × 2`.
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn inner14(a: *const u32, lda: usize, b: *const u16, kc: usize, acc: &mut [[__m512; 2]; 14]) {
    debug_assert!(kc >= 1);
    super::inner14_asm!("vdpbf16ps", a, lda, b, kc, acc);
}
