//! The four module shapes of spec §1.3 (and the two unused ones), generic over the unit.
//!
//! BDC and BiSRNet (and, in our build, ReActNet and BiMatting) form them from two units
//! `biconv_1` / `biconv_2`; BBCU has its own single-conv shapes (`bbcu_shapes`).
use crate::error::{NnError, Result};
use crate::layers::ops::{avg_pool2, halves, upsample_bilinear2};
use crate::units::{Forward, UnitConfig};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// How a pair of units is wired: the engine's type, so that a lowered pair keeps it as is.
pub use bdc_engine::net::PairShape;

#[derive(Module, Debug)]
pub struct PairModule<U: Module> {
    pub biconv_1: U,
    pub biconv_2: U,
    #[module(skip)]
    pub shape: PairShape,
}

impl<U: Module + Forward> PairModule<U> {
    /// `channels` is the module's input channels for Down / FusionIncrease / DownConstant, its
    /// output channels for Up and FusionDecrease: the argument the authors' code actually uses
    /// (the other one is ignored, spec pitfall 2). `stride` is passed to both units as the
    /// authors do (always 1 in the configs).
    pub fn new<C: UnitConfig<Unit = U>>(config: &C, shape: PairShape, channels: usize, stride: usize, device: &Device) -> Result<Self> {
        let unit_channels = match shape {
            PairShape::Up => {
                if !channels.is_multiple_of(2) {
                    return Err(NnError::Config(format!("_Up needs an even channel count, got {channels}")));
                }
                channels / 2
            }
            _ => channels,
        };
        Ok(Self {
            biconv_1: config.unit(unit_channels, unit_channels, stride, device)?,
            biconv_2: config.unit(unit_channels, unit_channels, stride, device)?,
            shape,
        })
    }
}

impl<U: Module + Forward> Forward for PairModule<U> {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self.shape {
            PairShape::Down => {
                let y = avg_pool2(x);
                Tensor::cat(vec![self.biconv_1.forward(y.clone()), self.biconv_2.forward(y)], 1)
            }
            PairShape::Up => {
                let (a, b) = halves(upsample_bilinear2(x));
                Tensor::cat(vec![self.biconv_1.forward(a), self.biconv_2.forward(b)], 1)
            }
            PairShape::FusionDecrease => {
                let (a, b) = halves(x);
                (self.biconv_1.forward(a) + self.biconv_2.forward(b)) / 2.0
            }
            PairShape::FusionIncrease => Tensor::cat(vec![self.biconv_1.forward(x.clone()), self.biconv_2.forward(x)], 1),
            PairShape::DownConstant => {
                let y = avg_pool2(x);
                self.biconv_1.forward(y.clone()) + self.biconv_2.forward(y)
            }
        }
    }
}
