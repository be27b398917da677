//! The BDC unit in the engine (paper §3.2 Fig. 4, V0–V3; spec §1.2): one sign per unit, on
//! `k·x + b`; the first conv of the main path runs on the packed signs by XNOR/popcount with
//! its output step fused; later main-path convs and the per-channel weight branch see *real*
//! activations with binary weights (spec pitfall 1), so they run as float GEMMs on `±α`
//! weight panels unpacked once at load from the stored bits.
use crate::bitpack;
use crate::fconv::{Affine, Epilogue, FloatConv};
use crate::isa::Isa;
use crate::layer::BinaryLayer;
use crate::ops::{global_avg_pool, residual, sigmoid};
use crate::output::{RPRelu, SignStep};
use crate::tensor::Tensor;
use rayon::prelude::*;

/// A binary-weight conv on real activations (`α_o·sign(W)`), its BN folded in, then RPReLU.
#[derive(Debug, Clone, PartialEq)]
pub struct RealBinaryStage {
    pub conv: FloatConv,
    pub rprelu: RPRelu,
}

/// `σ(MulBiconv_N(AvgPool(X)))·X`: N binary-weight 1×1s on the pooled vector with RPReLU
/// between (spec §1.2, `SEBlock(C, reduction=1)`).
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelWeightBranch {
    /// The 1×1s (`channels → channels`, `±α` weights in `FloatConv`'s `[ci][co]` layout, no bias).
    pub convs: Vec<FloatConv>,
    pub acts: Vec<RPRelu>,
    pub channels: usize,
}

impl ChannelWeightBranch {
    pub fn weights(&self, pooled: &[f32]) -> Vec<f32> {
        let c = self.channels;
        let mut z = pooled.to_vec();
        for (i, conv) in self.convs.iter().enumerate() {
            if i > 0 {
                self.acts[i - 1].apply(&mut z);
            }
            // A 1×1 on a single pixel: a mat-vec, each output summed over the inputs in order
            // (from −0.0, as `Iterator::sum` starts), walking the weights row by row (row `i` is
            // `weight_row(i)`), so the inner loop is a contiguous axpy instead of a strided
            // gather: the same sums, bit for bit.
            let mut acc = vec![-0.0f32; c];
            let panels = conv.panels();
            for (i, &zi) in z.iter().enumerate() {
                for (a, &wv) in acc.iter_mut().zip(conv.weight_row(&panels, i).flatten()) {
                    *a += wv * zi;
                }
            }
            z = acc;
        }
        z.iter().map(|&v| sigmoid(v)).collect()
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct BdcUnit {
    pub ci: usize,
    pub co: usize,
    pub stride: usize,
    /// The redistribution `k·x + b` whose sign the first conv reads.
    pub sign: SignStep,
    pub first: BinaryLayer,
    pub rest: Vec<RealBinaryStage>,
    pub branch: Option<ChannelWeightBranch>,
    /// `bn_fp` on the identity (BN configs only).
    pub identity_bn: Option<Affine>,
}

impl BdcUnit {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        let packed = bitpack::pack(isa, x, &self.sign.scale, &self.sign.shift);
        let mut h = self.first.forward(isa, &packed, None, true, None).real.expect("real output");
        drop(packed);
        for stage in &self.rest {
            // The RPReLU on each tile as the conv finishes it (no second pass over `h`).
            let c = stage.conv.co;
            let act = |_: usize, rows: &mut [f32]| rows.chunks_exact_mut(c).for_each(|px| stage.rprelu.apply(px));
            if stage.conv.in_place() {
                stage.conv.forward_in_place_then(isa.kernels(), &mut h, &act);
            } else {
                h = stage.conv.forward_then(isa.kernels(), &h, Epilogue::default(), &act);
            }
        }
        // The identity path, copied only when it differs from `x` (pooled, widened, or BN'd).
        let identity = match (residual(x, self.co, self.stride), &self.identity_bn) {
            (None, None) => None,
            (id, Some(bn)) => {
                let mut t = id.unwrap_or_else(|| x.clone());
                t.data.par_chunks_mut(self.co).for_each(|px| {
                    for ((v, &s), &b) in px.iter_mut().zip(&bn.scale).zip(&bn.shift) {
                        *v = *v * s + b;
                    }
                });
                Some(t)
            }
            (id, None) => id,
        };
        let id = identity.as_ref().unwrap_or(x);
        let weights = self.branch.as_ref().map(|br| {
            let pooled = global_avg_pool(&h);
            (0..h.n).flat_map(|b| br.weights(&pooled[b * self.co..(b + 1) * self.co])).collect::<Vec<f32>>()
        });
        let (hw, co) = (h.h * h.w, self.co);
        h.data.par_chunks_mut(co).zip(id.data.par_chunks(co)).enumerate().for_each(|(p, (px, idp))| match &weights {
            Some(wv) => {
                let s = &wv[(p / hw) * co..][..co];
                for ((v, &i), &s) in px.iter_mut().zip(idp).zip(s) {
                    *v = *v * s + i;
                }
            }
            None => px.iter_mut().zip(idp).for_each(|(v, &i)| *v += i),
        });
        h
    }
}

/// The one-conv unit of BiSRNet, BBCU and ReActNet (spec §2): `sign(shift(x))` → binary conv
/// (`ci → co`, any kernel) → [BN] → RPReLU, with the residual added after the activation, or
/// before it for ReActNet. The whole unit is one fused binary layer.
#[derive(Debug, Clone, PartialEq)]
pub struct BasicUnit {
    pub ci: usize,
    pub co: usize,
    pub stride: usize,
    pub sign: SignStep,
    pub layer: BinaryLayer,
}

impl BasicUnit {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        let packed = bitpack::pack(isa, x, &self.sign.scale, &self.sign.shift);
        let identity = residual(x, self.co, self.stride);
        let id = identity.as_ref().unwrap_or(x);
        self.layer.forward(isa, &packed, Some(id), true, None).real.expect("real output")
    }
}

/// What a BBCU shape does to its input before the sign.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Resample {
    None,
    AvgPool2,
    /// Bilinear ×2, align_corners = False.
    Upsample2,
}

/// BBCU's own module shapes (spec §2): resample, `sign(x + b)`, one binary conv `ci → co`
/// (3×3 for Down/Up, 1×1 for the fusions), RPReLU; no residual.
#[derive(Debug, Clone, PartialEq)]
pub struct BbcuShape {
    pub resample: Resample,
    pub sign: SignStep,
    pub layer: BinaryLayer,
}

impl BbcuShape {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        let resampled;
        let x = match self.resample {
            Resample::None => x,
            Resample::AvgPool2 => {
                resampled = crate::ops::avg_pool2(x);
                &resampled
            }
            Resample::Upsample2 => {
                resampled = crate::ops::resize_bilinear(x, 2 * x.h, 2 * x.w, false);
                &resampled
            }
        };
        let packed = bitpack::pack(isa, x, &self.sign.scale, &self.sign.shift);
        self.layer.forward(isa, &packed, None, true, None).real.expect("real output")
    }
}

/// BiMatting's unit (spec §2): two signs. `out1 = PReLU(BN(bconv3×3(sign(x + b11))) + pool(x) + b12) + b13`,
/// then `PReLU(BN(bconv1×1(sign(out1 + b21))) + identity(out1) + b22) + b23`, where the 1×1 is
/// one conv (`co = ci`), a halving conv with the mean of `out1`'s halves as the identity
/// (`co = ci/2`), or 2 / 4 convs each with `out1` as the identity, concatenated (`co = 2ci, 4ci`).
/// Weights are centred per output channel before the sign (`CenteredScaledSign`).
#[derive(Debug, Clone, PartialEq)]
pub struct BiMattingUnit {
    pub ci: usize,
    pub co: usize,
    pub stride: usize,
    pub sign1: SignStep,
    /// 3×3, residual (pooled x) before its PReLU.
    pub first: BinaryLayer,
    pub sign2: SignStep,
    /// One layer (`co = ci` or `ci/2`) or one per concatenated part.
    pub pointwise: Vec<BinaryLayer>,
}

impl BiMattingUnit {
    pub fn forward(&self, isa: Isa, x: &Tensor) -> Tensor {
        let packed = bitpack::pack(isa, x, &self.sign1.scale, &self.sign1.shift);
        let pooled;
        let id1 = if self.stride == 2 {
            pooled = crate::ops::avg_pool2_ceil(x);
            &pooled
        } else {
            x
        };
        let out1 = self.first.forward(isa, &packed, Some(id1), true, None).real.expect("real output");
        let signed = bitpack::pack(isa, &out1, &self.sign2.scale, &self.sign2.shift);
        if 2 * self.co == self.ci {
            let half = self.ci / 2;
            let id = crate::ops::add_scaled(&crate::ops::channels(&out1, 0, half), &crate::ops::channels(&out1, half, self.ci), 0.5);
            return self.pointwise[0].forward(isa, &signed, Some(&id), true, None).real.expect("real output");
        }
        let parts: Vec<Tensor> =
            self.pointwise.iter().map(|l| l.forward(isa, &signed, Some(&out1), true, None).real.expect("real output")).collect();
        parts.into_iter().reduce(|a, b| crate::ops::concat(&a, &b)).expect("at least one pointwise conv")
    }
}
