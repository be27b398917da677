//! A binary 3×3 (or 1×1) conv with its fused output step: the paper's standard binarized
//! layer (sign → binary conv → α, BN, RPReLU → + residual → the next sign), run as one pass.
use crate::bconv::{self, BinaryConvWeights};
use crate::isa::Isa;
use crate::output::{OutputStep, RowPtr, SignStep};
use crate::tensor::{PackedTensor, Tensor};

#[derive(Debug, Clone, PartialEq)]
pub struct BinaryLayer {
    pub weights: BinaryConvWeights,
    pub stride: usize,
    pub output: OutputStep,
}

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
        let mut real = keep_real.then(|| Tensor::zeros(input.n, g.ho, g.wo, co));
        let mut packed = next_sign.map(|_| PackedTensor::zeros(input.n, g.ho, g.wo, co));
        self.forward_into(isa, input, residual, real.as_mut(), next_sign.zip(packed.as_mut()));
        LayerOutput { real, packed }
    }

    /// The real output only, with `then(row, values)` run on each output row as soon as its
    /// output step has written it (while the row is still in cache): a BDC unit runs its
    /// binary-weight 1 × 1 there, instead of a second pass over the whole output.
    pub fn forward_then(&self, isa: Isa, input: &PackedTensor, then: &(dyn Fn(usize, &mut [f32]) + Sync)) -> Tensor {
        let g = self.weights.geometry(input.h, input.w, self.stride);
        let mut real = Tensor::zeros(input.n, g.ho, g.wo, self.weights.co);
        self.forward_into_then(isa, input, None, Some(&mut real), None, Some(then));
        real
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
        self.forward_into_then(isa, input, residual, real, next, None)
    }

    /// [`forward_into`](Self::forward_into), then `then(row, values)` on each real output row
    /// (after the next sign was packed from the output step's values).
    fn forward_into_then(
        &self,
        isa: Isa,
        input: &PackedTensor,
        residual: Option<&Tensor>,
        mut real: Option<&mut Tensor>,
        mut next: Option<(&SignStep, &mut PackedTensor)>,
        then: Option<&(dyn Fn(usize, &mut [f32]) + Sync)>,
    ) {
        let g = self.weights.geometry(input.h, input.w, self.stride);
        let co = self.weights.co;
        let (n, ho, wo) = (input.n, g.ho, g.wo);
        if let Some(r) = residual {
            assert_eq!(r.shape(), [n, ho, wo, co], "binary layer: residual shape");
        }
        if let Some(t) = real.as_deref_mut() {
            assert_eq!(t.shape(), [n, ho, wo, co], "binary layer: output shape");
        }
        if let Some((_, p)) = next.as_mut() {
            assert_eq!([p.n, p.h, p.w, p.c], [n, ho, wo, co], "binary layer: packed output shape");
        }
        let keep_real = real.is_some();
        let real_ptr = RowPtr(real.map_or(std::ptr::null_mut(), |t| t.data.as_mut_ptr()));
        let next_sign = next.as_ref().map(|(s, _)| *s);
        let packed_ptr = RowPtr(next.map_or(std::ptr::null_mut(), |(_, p)| p.data.as_mut_ptr()));
        let words = crate::tensor::words_for(co);
        let isa = Isa::clamp(isa);
        let len = wo * co;
        bconv::run_with_scratch(isa, input, &self.weights, self.stride, len, |row, dots, scratch| {
            let dst: &mut [f32] = if keep_real {
                // SAFETY: each row index is visited once; rows are disjoint.
                unsafe { real_ptr.row(row * len, len) }
            } else {
                scratch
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
                    then(row, dst);
                }
                return;
            }
            self.output.apply_row(isa, dots, g.co_pad, res, dst);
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
