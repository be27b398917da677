//! The fused output step of a binary conv (LCE's `output_transform`): from the exact integer
//! dot products to what the next layer reads, in one pass over a row while it is in cache:
//! `α_o·dot`, the folded BN (`scale·y + shift`), RPReLU (`PReLU(y + b0) + b1`, paper §3.2),
//! the residual add, and the next unit's redistribution + sign + pack (`sign(k·x + b)`).
use crate::bitpack;
use crate::isa::Isa;
use std::mem::MaybeUninit;

/// RPReLU: `PReLU(x + b0; a) + b1` per channel (BiSRNet; spec §1.2).
#[derive(Debug, Clone, PartialEq)]
pub struct RPRelu {
    pub bias0: Vec<f32>,
    pub slope: Vec<f32>,
    pub bias1: Vec<f32>,
}

impl RPRelu {
    #[inline]
    pub fn apply(&self, v: &mut [f32]) {
        for (((x, &b0), &a), &b1) in v.iter_mut().zip(&self.bias0).zip(&self.slope).zip(&self.bias1) {
            let y = *x + b0;
            *x = if y > 0.0 { y } else { a * y } + b1;
        }
    }

    /// [`apply`](Self::apply) on every pixel of `rows` (`pixels × c`, `c` the channels), by
    /// the AVX2 kernel on paths above scalar (the same operations, so the same bits): a BDC
    /// unit runs it on each tile of its 1 × 1 convs, where the portable loop, built for the
    /// baseline, was 4 lanes wide.
    pub fn apply_rows(&self, isa: Isa, rows: &mut [f32]) {
        let c = self.bias0.len();
        #[cfg(target_arch = "x86_64")]
        if Isa::clamp(isa) != Isa::Scalar && c.is_multiple_of(8) {
            // SAFETY: every path above scalar has AVX2; `c` is a multiple of 8.
            unsafe { crate::kernels::avx2::rprelu_rows(rows, &self.bias0, &self.slope, &self.bias1) };
            return;
        }
        let _ = isa;
        rows.chunks_exact_mut(c).for_each(|px| self.apply(px));
    }
}

/// Per-channel affine after the popcount: `scale = α_o·bn_scale`, `shift = bn_shift`.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputStep {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
    pub rprelu: Option<RPRelu>,
    /// Add the residual before the activation (ReActNet: `RPReLU(h + x)`), not after it
    /// (BiSRNet, BBCU: `RPReLU(h) + x`).
    pub residual_first: bool,
}

/// The next unit's `sign(k·x + b)`.
#[derive(Debug, Clone, PartialEq)]
pub struct SignStep {
    pub scale: Vec<f32>,
    pub shift: Vec<f32>,
}

impl OutputStep {
    /// Applies the step to one row of dots (`pixels × co_pad`), writing `pixels × co` floats;
    /// `residual` (same layout as `out`) is added last. Every ISA runs the same IEEE
    /// operations in the same order (no fused multiply-add), so all paths agree bit for bit.
    pub fn apply_row(&self, isa: Isa, dots: &[i32], co_pad: usize, residual: Option<&[f32]>, out: &mut [f32]) {
        self.apply_row_uninit(isa, dots, co_pad, residual, crate::kernels::sgemm::as_uninit(out))
    }

    /// [`apply_row`](Self::apply_row) into a row not yet written (a layer's fresh output,
    /// which is then never zeroed first: 41 MB a unit at the BEV neck's 200 × 200): every one
    /// of its `pixels × co` values is written.
    pub fn apply_row_uninit(&self, isa: Isa, dots: &[i32], co_pad: usize, residual: Option<&[f32]>, out: &mut [MaybeUninit<f32>]) {
        match Isa::clamp(isa) {
            // SAFETY: `Isa::clamp` returned a path this CPU supports (AVX-512 F/BW), and the
            // kernel reads `dots` and writes `out` within the lengths it asserts.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx512 | Isa::Amx => unsafe { self.apply_row_avx512(dots, co_pad, residual, out) },
            // SAFETY: as above, for AVX2 + FMA.
            #[cfg(target_arch = "x86_64")]
            Isa::Avx2 => unsafe { self.apply_row_avx2(dots, co_pad, residual, out) },
            _ => self.apply_row_portable(dots, co_pad, residual, out),
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn apply_row_avx512(&self, dots: &[i32], co_pad: usize, residual: Option<&[f32]>, out: &mut [MaybeUninit<f32>]) {
        self.apply_row_portable(dots, co_pad, residual, out)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn apply_row_avx2(&self, dots: &[i32], co_pad: usize, residual: Option<&[f32]>, out: &mut [MaybeUninit<f32>]) {
        self.apply_row_portable(dots, co_pad, residual, out)
    }

    /// The loop LLVM vectorises for whichever target features the caller enables (iterators,
    /// not indices, so that no bounds check blocks it). Each value is made in registers and
    /// written once: `α·dot` first, then BN, as the reference's conv → BN order rounds; the
    /// residual before the RPReLU (`residual_first`) or after it.
    #[inline(always)]
    fn apply_row_portable(&self, dots: &[i32], co_pad: usize, residual: Option<&[f32]>, out: &mut [MaybeUninit<f32>]) {
        let co = self.scale.len();
        let act = self.rprelu.as_ref();
        for (p, dst) in out.chunks_exact_mut(co).enumerate() {
            let d = &dots[p * co_pad..p * co_pad + co];
            let res = residual.map(|r| &r[p * co..(p + 1) * co]);
            let affine = d.iter().zip(&self.scale).zip(&self.shift).map(|((&dot, &s), &b)| dot as f32 * s + b);
            match (res, act) {
                (None, None) => dst.iter_mut().zip(affine).for_each(|(y, v)| {
                    y.write(v);
                }),
                (Some(res), None) => dst.iter_mut().zip(affine).zip(res).for_each(|((y, v), &r)| {
                    y.write(v + r);
                }),
                (None, Some(a)) => {
                    dst.iter_mut().zip(affine).zip(&a.bias0).zip(&a.slope).zip(&a.bias1).for_each(|((((y, v), &b0), &k), &b1)| {
                        let t = v + b0;
                        y.write((if t > 0.0 { t } else { k * t }) + b1);
                    })
                }
                (Some(res), Some(a)) => {
                    let first = self.residual_first;
                    dst.iter_mut().zip(affine).zip(res).zip(&a.bias0).zip(&a.slope).zip(&a.bias1).for_each(
                        |(((((y, v), &r), &b0), &k), &b1)| {
                            let t = if first { v + r } else { v } + b0;
                            let z = (if t > 0.0 { t } else { k * t }) + b1;
                            y.write(if first { z } else { z + r });
                        },
                    )
                }
            }
        }
    }
}

impl SignStep {
    pub fn identity(c: usize) -> Self {
        Self { scale: vec![1.0; c], shift: vec![0.0; c] }
    }

    pub fn pack_row(&self, isa: Isa, x: &[f32], out: &mut [u64]) {
        bitpack::pack_rows(isa, x, self.scale.len(), &self.scale, &self.shift, out);
    }
}

/// A raw pointer that parallel workers write disjoint parts of one buffer through: rows
/// (`RowPtr::row`), or the channel blocks of a band (`bconv`'s weight-table path).
#[derive(Clone, Copy)]
pub(crate) struct RowPtr<T>(pub *mut T);
// SAFETY: a `RowPtr`'s users hand each worker a distinct part of one live buffer (no two
// threads touch the same elements, and the buffer outlives the parallel loop), so sharing the
// pointer across threads is sound.
unsafe impl<T> Send for RowPtr<T> {}
// SAFETY: as for `Send`: the rows reached through it are disjoint per thread.
unsafe impl<T> Sync for RowPtr<T> {}

impl<T> RowPtr<T> {
    /// # Safety
    /// Rows must not overlap between concurrent callers, stay inside the allocation, and not
    /// outlive it (the caller picks the lifetime `'a`).
    pub(crate) unsafe fn row<'a>(self, offset: usize, len: usize) -> &'a mut [T] {
        std::slice::from_raw_parts_mut(self.0.add(offset), len)
    }
}
