//! The float image neck `CustomFPN` (spec §3.3): 1×1 laterals with bias, the coarser level
//! nearest-resized onto the finer and added, one 3×3 output conv with bias; no norm, no act.
//! Keys: `lateral_convs.{i}.conv.*`, `fpn_convs.0.conv.*`.
use crate::error::{NnError, Result};
use crate::layers::Conv2d;
use burn::module::Module;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};

/// mmcv's `ConvModule` without norm and activation: only its `conv`.
#[derive(Module, Debug)]
pub struct ConvModule {
    pub conv: Conv2d,
}

#[derive(Module, Debug)]
pub struct CustomFpn {
    pub lateral_convs: Vec<ConvModule>,
    pub fpn_convs: Vec<ConvModule>,
}

impl CustomFpn {
    pub fn new(in_channels: &[usize], out_channels: usize, device: &Device) -> Result<Self> {
        if in_channels.len() != 2 {
            return Err(NnError::Config(format!("CustomFPN takes two levels (C4, C5), got {in_channels:?}")));
        }
        Ok(Self {
            lateral_convs: in_channels.iter().map(|&c| ConvModule { conv: Conv2d::new(c, out_channels, 1, 1, 0, true, device) }).collect(),
            fpn_convs: vec![ConvModule { conv: Conv2d::new(out_channels, out_channels, 3, 1, 1, true, device) }],
        })
    }

    /// `feats` = [C4, C5]; returns the single output level at C4's resolution.
    pub fn forward(&self, feats: Vec<Tensor<4>>) -> Tensor<4> {
        let mut laterals: Vec<Tensor<4>> = self.lateral_convs.iter().zip(feats).map(|(l, f)| l.conv.forward(f)).collect();
        let coarse = laterals.pop().expect("two levels");
        let fine = laterals.pop().expect("two levels");
        let [_, _, h, w] = fine.dims();
        let mut options = InterpolateOptions::new(InterpolateMode::Nearest);
        options.output_size = Some([h, w]);
        let merged = fine + interpolate(coarse, options);
        self.fpn_convs[0].conv.forward(merged)
    }
}
