//! The BDC unit (paper §3.2, Fig. 4; spec §1.2) in all four versions.
//!
//! The authors' code has only V3 (`BinaryConv2dBDC`) and V0 (as BiSRNet). V1 and V2 are built
//! here from the paper's text (§3.2): V1 adds a binary 1×1 + RPReLU after the 3×3, V2 appends
//! `MulBiconv_N` to the main path, V3 instead uses `MulBiconv_N` in a per-channel weight branch
//! (AvgPool → MulBiconv_N → Sigmoid, multiplied onto the main path). Key names of V1/V2 extend
//! the V3 numbering of `binary_conv_relu` (conv, BN or identity, RPReLU per stage).
//!
//! Only one sign per unit, on `k·x + b` before the first conv; every later binary conv sees real
//! activations with binary weights (spec §1.2, pitfall 1). The authors ignore the `kernel_size`
//! and `padding` arguments: the unit is always 3×3 (pad 1) then 1×1 (spec pitfall 2).
use super::{check_groups, check_unit_shape, Forward, UnitConfig};
use crate::error::{NnError, Result};
use crate::layers::ops::{global_avg_pool, residual};
use crate::layers::{ActBinarizer, ActBinarizerKind, BatchNorm2d, BinaryConv2d, RPRelu, ReDistribution, WeightBinarizer};
use burn::module::Module;
use burn::tensor::activation::sigmoid;
use burn::tensor::{Device, Tensor};

/// The break-down ablation's versions (paper Table 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BdcVariant {
    /// BiSRNet's unit: sign → 3×3 → RPReLU, + residual.
    V0,
    /// V0 + binary 1×1 + RPReLU.
    V1,
    /// V1 + `MulBiconv_N` on the main path.
    V2,
    /// V1 + per-channel weight branch with `MulBiconv_N` (the final BDConv).
    V3,
}

/// Kernel sizes of the main path's binary convs, the kernel ablation of paper Table 4
/// (`3→1` is the default; `3→3`, `1→1`, `3→3→1`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct KernelPlan(pub Vec<usize>);

impl KernelPlan {
    pub fn default_for(variant: BdcVariant) -> Self {
        match variant {
            BdcVariant::V0 => KernelPlan(vec![3]),
            _ => KernelPlan(vec![3, 1]),
        }
    }

    /// Parses `"3->1"`, `"3→3→1"`, `"1-1"`.
    pub fn parse(text: &str) -> Result<Self> {
        let sizes: std::result::Result<Vec<usize>, _> =
            text.split(['-', '>', '→', ',']).filter(|s| !s.trim().is_empty()).map(|s| s.trim().parse::<usize>()).collect();
        match sizes {
            Ok(v) if !v.is_empty() && v.iter().all(|&k| k == 1 || k == 3) => Ok(KernelPlan(v)),
            _ => Err(NnError::Config(format!("kernel plan `{text}`: expected sizes 1 or 3 like `3->1`"))),
        }
    }
}

/// Everything that defines a BDC unit apart from its channels and stride.
#[derive(Debug, Clone, PartialEq)]
pub struct BdcConfig {
    pub variant: BdcVariant,
    /// BN after each main-path conv and on the identity (`bn_fp`). BDC-T ships without (spec §3.1).
    pub with_bn: bool,
    /// N of `MulBiconv_N` (paper eq. 2): binary 1×1 convs of the V2 main-path extension or of the
    /// V3 weight branch. N = 0 leaves the V3 branch without weights (`σ(AvgPool(X))·X`).
    pub mul_biconv_n: usize,
    pub kernels: KernelPlan,
    /// Groups of the main-path binary convs (the authors' `groups`, 1 in every config); the
    /// weight branch is never grouped.
    pub groups: usize,
}

impl BdcConfig {
    /// The final unit of the paper and of the authors' code: V3, N = 2, 3→1.
    pub fn v3(with_bn: bool) -> Self {
        Self { variant: BdcVariant::V3, with_bn, mul_biconv_n: 2, kernels: KernelPlan(vec![3, 1]), groups: 1 }
    }

    pub fn variant(variant: BdcVariant, with_bn: bool) -> Self {
        Self { variant, with_bn, mul_biconv_n: 2, kernels: KernelPlan::default_for(variant), groups: 1 }
    }
}

/// One element of the main path `binary_conv_relu`, numbered like the authors' `nn.Sequential`.
#[derive(Module, Debug)]
pub enum MainPathLayer {
    Conv(BinaryConv2d),
    /// `nn.BatchNorm2d`, or `nn.Identity` (no keys) when the unit has no BN.
    Norm(Option<BatchNorm2d>),
    Act(RPRelu),
}

/// One element of `MulBiconv_N` inside the per-channel weight branch (`se_block.fc`).
#[derive(Module, Debug)]
pub enum BranchLayer {
    Conv(BinaryConv2d),
    Act(RPRelu),
}

/// The per-channel weight branch of V3 (the authors' `SEBlock(C, reduction=1)`):
/// `σ(MulBiconv_N(AvgPool(X)))·X`, the pooled vector real-valued, not signed (spec §1.2).
#[derive(Module, Debug)]
pub struct PerChannelWeightBranch {
    pub fc: Vec<BranchLayer>,
}

impl PerChannelWeightBranch {
    /// `MulBiconv_N` as the authors wire it for N = 2: conv, RPReLU, conv (then σ); in general
    /// N convs with an RPReLU between consecutive ones.
    pub fn new(channels: usize, n: usize, device: &Device) -> Self {
        let mut fc = Vec::new();
        for i in 0..n {
            if i > 0 {
                fc.push(BranchLayer::Act(RPRelu::new(channels, device)));
            }
            fc.push(BranchLayer::Conv(BinaryConv2d::new(channels, channels, 1, 1, 0, 1, WeightBinarizer::ScaledSign, device)));
        }
        Self { fc }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut z = global_avg_pool(x.clone());
        for layer in &self.fc {
            z = match layer {
                BranchLayer::Conv(c) => c.forward(z),
                BranchLayer::Act(a) => a.forward(z),
            };
        }
        x * sigmoid(z)
    }
}

#[derive(Module, Debug)]
pub struct BdcUnit {
    pub move0: ReDistribution,
    pub binary_activation: ActBinarizer,
    pub binary_conv_relu: Vec<MainPathLayer>,
    pub se_block: Option<PerChannelWeightBranch>,
    pub bn_fp: Option<BatchNorm2d>,
    #[module(skip)]
    pub in_channels: usize,
    #[module(skip)]
    pub out_channels: usize,
    #[module(skip)]
    pub stride: usize,
}

impl BdcUnit {
    /// Allowed shapes as in the authors' code: `co = ci` or `co = 2·ci`, stride 1 or 2. The
    /// 3×3 keeps `ci` channels; the last conv of the main path maps `ci → co`.
    pub fn new(config: &BdcConfig, ci: usize, co: usize, stride: usize, device: &Device) -> Result<Self> {
        check_unit_shape("BDC", ci, co, stride, false)?;
        check_groups("BDC", ci, co, config.groups)?;
        let mut kernels = config.kernels.0.clone();
        if config.variant == BdcVariant::V2 {
            kernels.extend(std::iter::repeat_n(1, config.mul_biconv_n));
        }
        if kernels.is_empty() {
            return Err(NnError::Config("BDC unit needs at least one binary conv".into()));
        }
        let mut layers = Vec::new();
        let last = kernels.len() - 1;
        for (i, &k) in kernels.iter().enumerate() {
            let (cin, cout) = (ci, if i == last { co } else { ci });
            let s = if i == 0 { stride } else { 1 };
            layers.push(MainPathLayer::Conv(BinaryConv2d::new(cin, cout, k, s, k / 2, config.groups, WeightBinarizer::ScaledSign, device)));
            layers.push(MainPathLayer::Norm(config.with_bn.then(|| BatchNorm2d::new(cout, device))));
            layers.push(MainPathLayer::Act(RPRelu::new(cout, device)));
        }
        let se_block = (config.variant == BdcVariant::V3).then(|| PerChannelWeightBranch::new(co, config.mul_biconv_n, device));
        Ok(Self {
            move0: ReDistribution::new(ci, device),
            binary_activation: ActBinarizer::new(ActBinarizerKind::TanhSte, device),
            binary_conv_relu: layers,
            se_block,
            bn_fp: config.with_bn.then(|| BatchNorm2d::new(co, device)),
            in_channels: ci,
            out_channels: co,
            stride,
        })
    }
}

impl Forward for BdcUnit {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = residual(x.clone(), self.in_channels, self.out_channels, self.stride);
        let mut h = self.binary_activation.forward(self.move0.forward(x));
        for layer in &self.binary_conv_relu {
            h = match layer {
                MainPathLayer::Conv(c) => c.forward(h),
                MainPathLayer::Norm(Some(bn)) => bn.forward(h),
                MainPathLayer::Norm(None) => h,
                MainPathLayer::Act(a) => a.forward(h),
            };
        }
        if let Some(branch) = &self.se_block {
            h = branch.forward(h);
        }
        match &self.bn_fp {
            Some(bn) => h + bn.forward(identity),
            None => h + identity,
        }
    }
}

impl UnitConfig for BdcConfig {
    type Unit = BdcUnit;
    fn unit(&self, ci: usize, co: usize, stride: usize, device: &Device) -> Result<BdcUnit> {
        BdcUnit::new(self, ci, co, stride, device)
    }
}
