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
        let (n, ho, wo) = (input.n, g.ho, g.wo);
        if let Some(r) = residual {
            assert_eq!(r.shape(), [n, ho, wo, co], "binary layer: residual shape");
        }
        let mut real = keep_real.then(|| Tensor::zeros(n, ho, wo, co));
        let mut packed = next_sign.map(|_| PackedTensor::zeros(n, ho, wo, co));
        let real_ptr = RowPtr(real.as_mut().map_or(std::ptr::null_mut(), |t| t.data.as_mut_ptr()));
        let packed_ptr = RowPtr(packed.as_mut().map_or(std::ptr::null_mut(), |t| t.data.as_mut_ptr()));
        let words = crate::tensor::words_for(co);
        let isa = Isa::clamp(isa);
        bconv::run(isa, input, &self.weights, self.stride, |row, dots| {
            let len = wo * co;
            let mut scratch;
            let dst: &mut [f32] = if keep_real {
                // SAFETY: each row index is visited once; rows are disjoint.
                unsafe { real_ptr.row(row * len, len) }
            } else {
                scratch = vec![0.0f32; len];
                &mut scratch
            };
            self.output.apply_row(dots, g.co_pad, residual.map(|r| &r.data[row * len..(row + 1) * len]), dst);
            if let Some(sign) = next_sign {
                // SAFETY: as above, one packed row per output row.
                let bits = unsafe { packed_ptr.row(row * wo * words, wo * words) };
                sign.pack_row(isa, dst, bits);
            }
        });
        LayerOutput { real, packed }
    }

    /// Plain reference of the same computation (bconv reference + scalar output step).
    pub fn reference(&self, input: &PackedTensor, residual: Option<&Tensor>, next_sign: Option<&SignStep>) -> LayerOutput {
        let g = self.weights.geometry(input.h, input.w, self.stride);
        let co = self.weights.co;
        let dots = bconv::reference(input, &self.weights, self.stride);
        let mut real = Tensor::zeros(input.n, g.ho, g.wo, co);
        self.output.apply_row(&dots, co, residual.map(|r| r.data.as_slice()), &mut real.data);
        let packed = next_sign.map(|s| {
            let mut p = PackedTensor::zeros(input.n, g.ho, g.wo, co);
            crate::bitpack::pack_reference(&real.data, co, &s.scale, &s.shift, &mut p.data);
            p
        });
        LayerOutput { real: Some(real), packed }
    }
}
