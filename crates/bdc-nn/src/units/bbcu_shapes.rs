//! BBCU's own module shapes (spec §2): a single binary conv each, no residual.
//! `_Down`: avg-pool → bias → sign → 3×3 (C→2C) → RPReLU; `_Up`: bilinear ×2 → bias → sign →
//! 3×3 → RPReLU; `_Fusion_Decrease` / `_Fusion_Increase`: bias → sign → 1×1 → RPReLU.
use super::Forward;
use crate::error::{NnError, Result};
use crate::layers::ops::{avg_pool2, upsample_bilinear2};
use crate::layers::{ActBinarizer, ActBinarizerKind, BinaryConv2d, LearnableBias, RPRelu, WeightBinarizer};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BbcuShape {
    Down,
    Up,
    FusionDecrease,
    FusionIncrease,
}

#[derive(Module, Debug)]
pub struct BbcuShapeModule {
    /// `_Down` / `_Up` (declared first by the authors, so first in key order).
    pub binary_3x3: Option<BinaryConv2d>,
    /// `_Fusion_*`.
    pub binary_1x1: Option<BinaryConv2d>,
    pub move0: LearnableBias,
    pub binary_activation: ActBinarizer,
    pub relu: RPRelu,
    #[module(skip)]
    pub shape: BbcuShape,
}

impl BbcuShapeModule {
    /// Unlike BDC's, BBCU's shapes use both `inplanes` and `planes` as given.
    pub fn new(shape: BbcuShape, ci: usize, co: usize, stride: usize, groups: usize, device: &Device) -> Result<Self> {
        if ci == 0 || co == 0 || !(stride == 1 || stride == 2) {
            return Err(NnError::Config(format!("BBCU {shape:?}: bad channels/stride {ci} -> {co}, s{stride}")));
        }
        super::check_groups("BBCU", ci, co, groups)?;
        let conv = |k: usize| BinaryConv2d::new(ci, co, k, stride, k / 2, groups, WeightBinarizer::ScaledSign, device);
        let spatial = matches!(shape, BbcuShape::Down | BbcuShape::Up);
        Ok(Self {
            move0: LearnableBias::new(ci, device),
            binary_activation: ActBinarizer::new(ActBinarizerKind::ClipSte, device),
            binary_3x3: spatial.then(|| conv(3)),
            binary_1x1: (!spatial).then(|| conv(1)),
            relu: RPRelu::new(co, device),
            shape,
        })
    }
}

impl Forward for BbcuShapeModule {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = match self.shape {
            BbcuShape::Down => avg_pool2(x),
            BbcuShape::Up => upsample_bilinear2(x),
            _ => x,
        };
        let h = self.binary_activation.forward(self.move0.forward(x));
        let conv = self.binary_3x3.as_ref().or(self.binary_1x1.as_ref()).expect("one conv");
        self.relu.forward(conv.forward(h))
    }
}
