//! The image backbone: mmdet's `ResNet` (style `pytorch`: the stride sits on the 3×3 of a
//! bottleneck), depth 18/34 (basic blocks) or 50 (bottlenecks), with `base_channels` and
//! `out_indices` (spec §3.3). Keys as in torchvision / mmdet: `conv1`, `bn1`,
//! `layerK.i.{conv1..3, bn1..3}`, `layerK.0.downsample.{0,1}`.
use crate::error::{NnError, Result};
use crate::layers::{BatchNorm2d, Conv2d};
use burn::module::Module;
use burn::tensor::activation::relu;
use burn::tensor::module::max_pool2d;
use burn::tensor::ops::MaxPoolOptions;
use burn::tensor::{Device, Tensor};

#[derive(Debug, Clone, PartialEq)]
pub struct ResNetConfig {
    pub depth: usize,
    /// Channels of the stem; stage k has `base_channels·2^k` planes (×4 out for bottlenecks).
    pub base_channels: usize,
    /// Which stages (0-based) are returned, e.g. `[2, 3]` for C4 and C5.
    pub out_indices: Vec<usize>,
    pub in_channels: usize,
}

impl ResNetConfig {
    pub fn resnet50() -> Self {
        Self { depth: 50, base_channels: 64, out_indices: vec![2, 3], in_channels: 3 }
    }

    fn layout(&self) -> Result<(bool, [usize; 4])> {
        match self.depth {
            18 => Ok((false, [2, 2, 2, 2])),
            34 => Ok((false, [3, 4, 6, 3])),
            50 => Ok((true, [3, 4, 6, 3])),
            d => Err(NnError::Config(format!("ResNet depth {d} is not supported (18, 34 or 50)"))),
        }
    }

    /// Output channels of stage `k`.
    pub fn stage_channels(&self, k: usize) -> usize {
        let expansion = if self.depth >= 50 { 4 } else { 1 };
        self.base_channels * (1 << k) * expansion
    }
}

/// `downsample = Sequential(Conv1x1(stride), BN)`: an enum so that the `Vec` numbers its keys.
#[derive(Module, Debug)]
pub enum ConvOrNorm {
    Conv(Conv2d),
    Norm(BatchNorm2d),
}

/// A residual block: basic (two 3×3) or bottleneck (1×1, 3×3 with the stride, 1×1 ×4).
#[derive(Module, Debug)]
pub struct ResBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm2d,
    pub conv2: Conv2d,
    pub bn2: BatchNorm2d,
    pub conv3: Option<Conv2d>,
    pub bn3: Option<BatchNorm2d>,
    pub downsample: Option<Vec<ConvOrNorm>>,
}

impl ResBlock {
    fn new(bottleneck: bool, ci: usize, planes: usize, stride: usize, device: &Device) -> Self {
        let co = if bottleneck { planes * 4 } else { planes };
        let downsample = (stride != 1 || ci != co).then(|| {
            vec![ConvOrNorm::Conv(Conv2d::new(ci, co, 1, stride, 0, false, device)), ConvOrNorm::Norm(BatchNorm2d::new(co, device))]
        });
        if bottleneck {
            Self {
                conv1: Conv2d::new(ci, planes, 1, 1, 0, false, device),
                bn1: BatchNorm2d::new(planes, device),
                conv2: Conv2d::new(planes, planes, 3, stride, 1, false, device),
                bn2: BatchNorm2d::new(planes, device),
                conv3: Some(Conv2d::new(planes, co, 1, 1, 0, false, device)),
                bn3: Some(BatchNorm2d::new(co, device)),
                downsample,
            }
        } else {
            Self {
                conv1: Conv2d::new(ci, planes, 3, stride, 1, false, device),
                bn1: BatchNorm2d::new(planes, device),
                conv2: Conv2d::new(planes, planes, 3, 1, 1, false, device),
                bn2: BatchNorm2d::new(planes, device),
                conv3: None,
                bn3: None,
                downsample,
            }
        }
    }
}

impl crate::units::Forward for ResBlock {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(layers) => layers.iter().fold(x.clone(), |h, l| match l {
                ConvOrNorm::Conv(c) => c.forward(h),
                ConvOrNorm::Norm(n) => n.forward(h),
            }),
            None => x.clone(),
        };
        let mut h = relu(self.bn1.forward(self.conv1.forward(x)));
        h = self.bn2.forward(self.conv2.forward(h));
        if let (Some(c3), Some(b3)) = (&self.conv3, &self.bn3) {
            h = b3.forward(c3.forward(relu(h)));
        }
        relu(h + identity)
    }
}

/// The ResNet layout shared by the float backbone and the binarized one of BDC-S: a float stem
/// (`conv1`, `bn1`) and four stages `layer1..4` of blocks `B`.
#[derive(Module, Debug)]
pub struct ResNetLayout<B: Module> {
    pub conv1: Conv2d,
    pub bn1: BatchNorm2d,
    pub layer1: Vec<B>,
    pub layer2: Vec<B>,
    pub layer3: Vec<B>,
    pub layer4: Vec<B>,
    #[module(skip)]
    pub out_indices: Vec<usize>,
}

impl<B: Module + crate::units::Forward> ResNetLayout<B> {
    fn from_stages(config: &ResNetConfig, stages: Vec<Vec<B>>, device: &Device) -> Self {
        let mut stages = stages.into_iter();
        Self {
            conv1: Conv2d::new(config.in_channels, config.base_channels, 7, 2, 3, false, device),
            bn1: BatchNorm2d::new(config.base_channels, device),
            layer1: stages.next().unwrap_or_default(),
            layer2: stages.next().unwrap_or_default(),
            layer3: stages.next().unwrap_or_default(),
            layer4: stages.next().unwrap_or_default(),
            out_indices: config.out_indices.clone(),
        }
    }

    /// The feature maps of the `out_indices` stages, in stage order.
    pub fn forward(&self, x: Tensor<4>) -> Vec<Tensor<4>> {
        self.forward_stages(x, &self.out_indices)
    }

    /// The feature maps of the stages `indices`, running no stage past the last of them (the
    /// 4D model's extra reference frame needs only the stem and `layer1`).
    pub fn forward_stages(&self, x: Tensor<4>, indices: &[usize]) -> Vec<Tensor<4>> {
        let h = stem(&self.conv1, &self.bn1, x);
        run_stages([&self.layer1, &self.layer2, &self.layer3, &self.layer4], indices, h)
    }
}

/// mmdet's float ResNet.
pub type ResNet = ResNetLayout<ResBlock>;

impl ResNet {
    pub fn new(config: &ResNetConfig, device: &Device) -> Result<Self> {
        let (bottleneck, blocks) = config.layout()?;
        if config.out_indices.is_empty() || config.out_indices.iter().any(|&i| i > 3) {
            return Err(NnError::Config(format!("ResNet out_indices {:?} must be within 0..=3", config.out_indices)));
        }
        let base = config.base_channels;
        let mut ci = base;
        let mut stages: Vec<Vec<ResBlock>> = Vec::new();
        for (k, &n) in blocks.iter().enumerate() {
            let planes = base << k;
            let stride = if k == 0 { 1 } else { 2 };
            let mut stage = Vec::new();
            for i in 0..n {
                stage.push(ResBlock::new(bottleneck, ci, planes, if i == 0 { stride } else { 1 }, device));
                ci = config.stage_channels(k);
            }
            stages.push(stage);
        }
        Ok(Self::from_stages(config, stages, device))
    }
}

/// The float stem shared by both backbones: 7×7/2 conv, BN, ReLU, 3×3/2 max-pool.
fn stem(conv1: &Conv2d, bn1: &BatchNorm2d, x: Tensor<4>) -> Tensor<4> {
    let h = relu(bn1.forward(conv1.forward(x)));
    max_pool2d(h, MaxPoolOptions::new([3, 3]).with_stride([2, 2]).with_padding([1, 1]))
}

/// Runs the four stages, keeping the `out_indices` outputs and stopping after the last needed.
fn run_stages<B: crate::units::Forward>(stages: [&Vec<B>; 4], out_indices: &[usize], mut h: Tensor<4>) -> Vec<Tensor<4>> {
    let mut outs = Vec::new();
    for (k, stage) in stages.iter().enumerate() {
        h = stage.iter().fold(h, |h, b| b.forward(h));
        if out_indices.contains(&k) {
            outs.push(h.clone());
        }
        if out_indices.iter().all(|&i| i <= k) {
            break;
        }
    }
    outs
}

/// The binarized image backbone of BDC-S (paper appendix, "-S": the image backbone binarized
/// too). The authors did not release it; this design is ours and is documented in
/// BENCHMARKS.md with its Params/OPs against the appendix: the float stem (7×7 conv, BN, ReLU,
/// max-pool: first layers stay float, as in every BNN of the comparison), then four stages of
/// binary residual blocks with ResNet-50's widths (4·base·2^k) and depths (3, 4, 6, 3), laid out
/// like the binary BEV backbone: a stage opens with basic blocks that double the channels (twice
/// for stage 0, 64 → 128 → 256) and, from stage 1 on, a downsample block (`_Down`: C → 2C, H/2).
/// Keys mirror mmdet's ResNet: `conv1`, `bn1`, `layer{1..4}.{i}.…`.
pub type BinaryResNet = ResNetLayout<crate::spec::AnyModule>;

impl BinaryResNet {
    pub fn new(config: &ResNetConfig, recipe: &crate::net::BinaryRecipe, device: &Device) -> Result<Self> {
        use crate::blocks::BinaryBlock;
        use crate::spec::AnyModule;
        if config.depth != 50 {
            return Err(NnError::Config(format!("binary image backbone: depth {} (only the ResNet-50 layout)", config.depth)));
        }
        let base = config.base_channels;
        let no_bn = recipe.without_bn();
        let block = |c1, c2, ds, co| AnyModule::Block(BinaryBlock::new(c1, c2, ds, co, device));
        let mut stages: Vec<Vec<AnyModule>> = Vec::new();
        let mut ci = base;
        for (k, &n) in [3usize, 4, 6, 3].iter().enumerate() {
            let co = config.stage_channels(k);
            let mut stage = Vec::new();
            if k > 0 {
                // C → 2C at half resolution.
                stage.push(block(recipe.down(ci, co, device)?, recipe.unit(co, co, 1, 3, device)?, Some(no_bn.down(ci, co, device)?), co));
                ci = co;
            }
            while ci < co {
                let next = (2 * ci).min(co);
                stage.push(block(
                    recipe.unit(ci, next, 1, 3, device)?,
                    recipe.unit(next, next, 1, 3, device)?,
                    Some(no_bn.unit(ci, next, 1, 3, device)?),
                    next,
                ));
                ci = next;
            }
            while stage.len() < n {
                stage.push(block(recipe.unit(co, co, 1, 3, device)?, recipe.unit(co, co, 1, 3, device)?, None, co));
            }
            stages.push(stage);
        }
        Ok(Self::from_stages(config, stages, device))
    }
}

/// The image backbone: float ResNet, or the binarized one of BDC-S.
#[derive(Module, Debug)]
pub enum ImgBackbone {
    Float(ResNet),
    Binary(BinaryResNet),
}

impl ImgBackbone {
    pub fn forward(&self, x: Tensor<4>) -> Vec<Tensor<4>> {
        match self {
            ImgBackbone::Float(r) => r.forward(x),
            ImgBackbone::Binary(r) => r.forward(x),
        }
    }

    pub fn forward_stages(&self, x: Tensor<4>, indices: &[usize]) -> Vec<Tensor<4>> {
        match self {
            ImgBackbone::Float(r) => r.forward_stages(x, indices),
            ImgBackbone::Binary(r) => r.forward_stages(x, indices),
        }
    }
}
