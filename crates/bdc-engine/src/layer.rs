//! A binary 3×3 (or 1×1) conv with its fused output step: the paper's standard binarized
//! layer (sign → binary conv → α, BN, RPReLU → + residual → the next sign), run as one pass.
use crate::bconv::{self, BinaryConvWeights};
use crate::isa::Isa;
use crate::kernels::sgemm::{as_uninit, assume_init};
use crate::output::{OutputStep, RowPtr, SignStep};
use crate::tensor::{PackedTensor, Tensor};
use std::mem::MaybeUninit;

#[derive(Debug, Clone, PartialEq)]
pub struct BinaryLayer {
    pub weights: BinaryConvWeights,
    pub stride: usize,
    pub output: OutputStep,
}

/// What runs on each real output row as soon as its output step wrote it: `(row, values)`.
pub type RowThen<'a> = &'a (dyn Fn(usize, &mut [f32]) + Sync);

/// What the layer writes: the real output (for a residual or a float consumer) and/or the
/// next unit's packed signs.
pub struct LayerOutput {
    pub real: Option<Tensor>,
    pub packed: Option<PackedTensor>,
}

impl BinaryLayer {
    pub fn forward(
        &self,
        isa: Isa,
        input: &PackedTensor,
        residual: Option<&Tensor>,
        keep_real: bool,
        next_sign: Option<&SignStep>,
    ) -> LayerOutput {
        let g = self.weights.geometry(input.h, input.w, self.stride);
        let co = self.weights.co;
        let len = input.n * g.ho * g.wo * co;
        // The real output is not zeroed first: every value is written by its row's output
        // step (`run`).
        let mut real: Option<Vec<f32>> = keep_real.then(|| Vec::with_capacity(len));
        let mut packed = next_sign.map(|_| PackedTensor::zeros(input.n, g.ho, g.wo, co));
        let ptr = real.as_mut().map(|v| v.spare_capacity_mut().as_mut_ptr());
        self.run(isa, input, residual, ptr, next_sign.zip(packed.as_mut()), None);
        let real = real.map(|mut v| {
            // SAFETY: `run` wrote all `len` values.
            unsafe { v.set_len(len) };
            Tensor::from_vec(input.n, g.ho, g.wo, co, v)
        });
        LayerOutput { real, packed }
    }

    /// The real output only, with `then(row, values)` run on each output row as soon as its
    /// output step has written it (while the row is still in cache): a BDC unit runs its
    /// binary-weight 1 × 1 there, instead of a second pass over the whole output.
    pub fn forward_then(&self, isa: Isa, input: &PackedTensor, then: RowThen<'_>) -> Tensor {
        let g = self.weights.geometry(input.h, input.w, self.stride);
        let co = self.weights.co;
        let len = input.n * g.ho * g.wo * co;
        let mut real: Vec<f32> = Vec::with_capacity(len);
        self.run(isa, input, None, Some(real.spare_capacity_mut().as_mut_ptr()), None, Some(then));
        // SAFETY: `run` wrote all `len` values.
        unsafe { real.set_len(len) };
        Tensor::from_vec(input.n, g.ho, g.wo, co, real)
    }

    /// As `forward`, into buffers the caller owns (an engine reuses its activation buffers:
    /// fresh allocations cost page faults comparable to the popcount work itself).
    pub fn forward_into(
        &self,
        isa: Isa,
        input: &PackedTensor,
        residual: Option<&Tensor>,
        real: Option<&mut Tensor>,
        next: Option<(&SignStep, &mut PackedTensor)>,
    ) {
        let g = self.weights.geometry(input.h, input.w, self.stride);
        if let Some(t) = real.as_deref() {
            assert_eq!(t.shape(), [input.n, g.ho, g.wo, self.weights.co], "binary layer: output shape");
        }
        let ptr = real.map(|t| t.data.as_mut_ptr() as *mut MaybeUninit<f32>);
        self.run(isa, input, residual, ptr, next, None)
    }

    /// The layer into `real` (`n × ho × wo × co` values from the pointer, each written once,
    /// none read) and/or the next sign's packed rows, then `then(row, values)` on each real
    /// output row (after the next sign was packed from the output step's values).
    fn run(
        &self,
        isa: Isa,
        input: &PackedTensor,
        residual: Option<&Tensor>,
        real: Option<*mut MaybeUninit<f32>>,
        mut next: Option<(&SignStep, &mut PackedTensor)>,
        then: Option<RowThen<'_>>,
    ) {
        let g = self.weights.geometry(input.h, input.w, self.stride);
        let co = self.weights.co;
        let (n, ho, wo) = (input.n, g.ho, g.wo);
        if let Some(r) = residual {
            assert_eq!(r.shape(), [n, ho, wo, co], "binary layer: residual shape");
        }
        if let Some((_, p)) = next.as_mut() {
            assert_eq!([p.n, p.h, p.w, p.c], [n, ho, wo, co], "binary layer: packed output shape");
        }
        let keep_real = real.is_some();
        let real_ptr = RowPtr(real.unwrap_or(std::ptr::null_mut()));
        let next_sign = next.as_ref().map(|(s, _)| *s);
        let packed_ptr = RowPtr(next.map_or(std::ptr::null_mut(), |(_, p)| p.data.as_mut_ptr()));
        let words = crate::tensor::words_for(co);
        let isa = Isa::clamp(isa);
        let len = wo * co;
        bconv::run_with_scratch(isa, input, &self.weights, self.stride, len, |row, dots, scratch| {
            let dst: &mut [MaybeUninit<f32>] = if keep_real {
                // SAFETY: each row index is visited once; rows are disjoint and inside the
                // `n × ho` rows the caller's buffer holds.
                unsafe { real_ptr.row(row * len, len) }
            } else {
                as_uninit(&mut scratch[..len])
            };
            let res = residual.map(|r| &r.data[row * len..(row + 1) * len]);
            #[cfg(target_arch = "x86_64")]
            if isa.has_avx512() {
                let out = &self.output;
                let fused = crate::kernels::avx512::OutputRow {
                    scale: &out.scale,
                    shift: &out.shift,
                    act: out.rprelu.as_ref().map(|a| (a.bias0.as_slice(), a.slope.as_slice(), a.bias1.as_slice())),
                    residual_first: out.residual_first,
                    residual: res,
                    // SAFETY: as above, one packed row per output row.
                    sign: next_sign
                        .map(|s| (s.scale.as_slice(), s.shift.as_slice(), unsafe { packed_ptr.row(row * wo * words, wo * words) })),
                };
                // SAFETY: the ISA was checked by `Isa::clamp`; the slices have the documented sizes.
                unsafe { crate::kernels::avx512::output_row(dots, g.co_pad, dst, fused) };
                if let Some(then) = then.filter(|_| keep_real) {
                    // SAFETY: `output_row` wrote every value of the row.
                    then(row, unsafe { assume_init(dst) });
                }
                return;
            }
            self.output.apply_row_uninit(isa, dots, g.co_pad, res, dst);
            // SAFETY: `apply_row_uninit` wrote every value of the row.
            let dst = unsafe { assume_init(dst) };
            if let Some(sign) = next_sign {
                // SAFETY: as above, one packed row per output row.
                let bits = unsafe { packed_ptr.row(row * wo * words, wo * words) };
                sign.pack_row(isa, dst, bits);
            }
            if let Some(then) = then.filter(|_| keep_real) {
                then(row, dst);
            }
        });
    }

    /// Plain reference of the same computation (bconv reference + scalar output step).
    pub fn reference(&self, input: &PackedTensor, residual: Option<&Tensor>, next_sign: Option<&SignStep>) -> LayerOutput {
        let g = self.weights.geometry(input.h, input.w, self.stride);
        let co = self.weights.co;
        let dots = bconv::reference(input, &self.weights, self.stride);
        let mut real = Tensor::zeros(input.n, g.ho, g.wo, co);
        self.output.apply_row(Isa::Scalar, &dots, co, residual.map(|r| r.data.as_slice()), &mut real.data);
        let packed = next_sign.map(|s| {
            let mut p = PackedTensor::zeros(input.n, g.ho, g.wo, co);
            crate::bitpack::pack_reference(&real.data, co, &s.scale, &s.shift, &mut p.data);
            p
        });
        LayerOutput { real: Some(real), packed }
    }
}
