//! The one-conv units of BiSRNet, BBCU and ReActNet (spec §2): shift → sign → binary conv →
//! RPReLU, plus the residual. They differ only in the values composed: the pre-sign shift
//! (redistribution or learnable bias), the activation binarizer, an optional BN, and whether
//! the residual is added before or after the RPReLU. Keys: `move0.*`, `binary_activation.*`,
//! `binary_conv.weight`, `batch_norm.*` (ReActNet `with_norm`), `relu.*`.
use super::{check_groups, check_unit_shape, Forward, UnitConfig};
use crate::error::{NnError, Result};
use crate::layers::ops::residual;
use crate::layers::{
    ActBinarizer, ActBinarizerKind, BatchNorm2d, BinaryConv2d, LearnableBias, PreSignShift, RPRelu, ReDistribution, WeightBinarizer,
};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// The three families built from this unit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BasicFamily {
    /// BiSRNet = BDC-V0: redistribution, tanh STE, residual after RPReLU.
    BiSRNet,
    /// BBCU: learnable bias, clip STE, residual after RPReLU.
    Bbcu,
    /// ReActNet: learnable bias, ApproxSign, optional BN, residual before RPReLU.
    ReActNet,
}

#[derive(Debug, Clone, PartialEq)]
pub struct BasicUnitConfig {
    pub family: BasicFamily,
    pub kernel: usize,
    pub padding: usize,
    /// ReActNet's `with_norm`; the other families have no BN.
    pub with_norm: bool,
    /// Conv groups (BiSRNet and BBCU accept them; 1 in every config).
    pub groups: usize,
}

impl BasicUnitConfig {
    pub fn new(family: BasicFamily, kernel: usize) -> Self {
        Self { family, kernel, padding: kernel / 2, with_norm: false, groups: 1 }
    }

    pub fn with_norm(mut self, with_norm: bool) -> Self {
        self.with_norm = with_norm;
        self
    }

    pub fn with_groups(mut self, groups: usize) -> Self {
        self.groups = groups;
        self
    }

    pub fn with_padding(mut self, padding: usize) -> Self {
        self.padding = padding;
        self
    }
}

#[derive(Module, Debug)]
pub struct BasicUnit {
    pub move0: PreSignShift,
    pub binary_activation: ActBinarizer,
    pub binary_conv: BinaryConv2d,
    pub relu: RPRelu,
    /// After `relu` in key order, as the authors declare it (it runs before the RPReLU).
    pub batch_norm: Option<BatchNorm2d>,
    #[module(skip)]
    pub in_channels: usize,
    #[module(skip)]
    pub out_channels: usize,
    #[module(skip)]
    pub stride: usize,
    #[module(skip)]
    pub residual_before_activation: bool,
}

impl BasicUnit {
    pub fn new(config: &BasicUnitConfig, ci: usize, co: usize, stride: usize, device: &Device) -> Result<Self> {
        let name = format!("{:?}", config.family);
        // ReActNet's halving units crash in the authors' code (C-channel identity added to a C/2
        // output, spec §2); ours average the two channel halves for the identity, as BiMatting does.
        check_unit_shape(&name, ci, co, stride, config.family == BasicFamily::ReActNet)?;
        check_groups(&name, ci, co, config.groups)?;
        if config.kernel == 0 || config.padding != config.kernel / 2 {
            return Err(NnError::Config(format!(
                "{name} unit: kernel {} with padding {} changes the spatial size, so the residual cannot be added (use padding = kernel/2)",
                config.kernel, config.padding
            )));
        }
        let (move0, act) = match config.family {
            BasicFamily::BiSRNet => (PreSignShift::ReDistribution(ReDistribution::new(ci, device)), ActBinarizerKind::TanhSte),
            BasicFamily::Bbcu => (PreSignShift::LearnableBias(LearnableBias::new(ci, device)), ActBinarizerKind::ClipSte),
            BasicFamily::ReActNet => (PreSignShift::LearnableBias(LearnableBias::new(ci, device)), ActBinarizerKind::ApproxSign),
        };
        let with_norm = config.with_norm && config.family == BasicFamily::ReActNet;
        Ok(Self {
            move0,
            binary_activation: ActBinarizer::new(act, device),
            binary_conv: BinaryConv2d::new(
                ci,
                co,
                config.kernel,
                stride,
                config.padding,
                config.groups,
                WeightBinarizer::ScaledSign,
                device,
            ),
            relu: RPRelu::new(co, device),
            batch_norm: with_norm.then(|| BatchNorm2d::new(co, device)),
            in_channels: ci,
            out_channels: co,
            stride,
            residual_before_activation: config.family == BasicFamily::ReActNet,
        })
    }
}

impl Forward for BasicUnit {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = residual(x.clone(), self.in_channels, self.out_channels, self.stride);
        let mut h = self.binary_conv.forward(self.binary_activation.forward(self.move0.forward(x)));
        if let Some(bn) = &self.batch_norm {
            h = bn.forward(h);
        }
        if self.residual_before_activation {
            self.relu.forward(h + identity)
        } else {
            self.relu.forward(h) + identity
        }
    }
}

impl UnitConfig for BasicUnitConfig {
    type Unit = BasicUnit;
    fn unit(&self, ci: usize, co: usize, stride: usize, device: &Device) -> Result<BasicUnit> {
        BasicUnit::new(self, ci, co, stride, device)
    }
}

/// BBCU's unit: the composition of [`BasicUnit`] for `BasicFamily::Bbcu`, declared in the
/// authors' order (`binary_conv` before `move0`) so that its keys come out in checkpoint order.
#[derive(Module, Debug)]
pub struct BbcuUnit {
    pub binary_conv: BinaryConv2d,
    pub move0: PreSignShift,
    pub binary_activation: ActBinarizer,
    pub relu: RPRelu,
    #[module(skip)]
    pub in_channels: usize,
    #[module(skip)]
    pub out_channels: usize,
    #[module(skip)]
    pub stride: usize,
}

impl BbcuUnit {
    pub fn new(kernel: usize, groups: usize, ci: usize, co: usize, stride: usize, device: &Device) -> Result<Self> {
        let cfg = BasicUnitConfig::new(BasicFamily::Bbcu, kernel).with_groups(groups);
        let b = BasicUnit::new(&cfg, ci, co, stride, device)?;
        Ok(Self {
            binary_conv: b.binary_conv,
            move0: b.move0,
            binary_activation: b.binary_activation,
            relu: b.relu,
            in_channels: ci,
            out_channels: co,
            stride,
        })
    }
}

impl Forward for BbcuUnit {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = residual(x.clone(), self.in_channels, self.out_channels, self.stride);
        let h = self.binary_conv.forward(self.binary_activation.forward(self.move0.forward(x)));
        self.relu.forward(h) + identity
    }
}
