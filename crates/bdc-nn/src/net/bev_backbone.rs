//! The BEV encoder backbone (spec §3.3): float `CustomResNet` (basic blocks whose first block
//! of a stage downsamples, with a biased 3×3 conv as the shortcut) or the binary stage layout of
//! `BinaryResNet<family>Down`: stage 0 a basic binary block (stride 2, downsample a unit), later
//! stages a downsample block (`_Down` shapes, downsample built without BN), then basic blocks.
//! BiMatting's backbone (`BinaryResNetBiMatting`) is plain units.
use super::family::{BinaryRecipe, Family};
use crate::blocks::BinaryBlock;
use crate::error::{NnError, Result};
use crate::layers::{BatchNorm2d, Conv2d};
use crate::spec::{AnyModule, AnyUnit};
use crate::units::Forward;
use burn::module::Module;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// mmdet's `BasicBlock` with a plain-conv downsample (key `downsample.weight/bias`).
#[derive(Module, Debug)]
pub struct FloatBasicBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm2d,
    pub conv2: Conv2d,
    pub bn2: BatchNorm2d,
    pub downsample: Option<Conv2d>,
}

impl FloatBasicBlock {
    fn new(ci: usize, co: usize, stride: usize, downsample: bool, device: &Device) -> Self {
        Self::with_shortcut(ci, co, stride, downsample.then_some(3), device)
    }

    /// With a biased `k × k` shortcut conv when `shortcut` is `Some(k)` (3 in `CustomResNet`,
    /// 1 in the 4D depth net's first block).
    pub fn with_shortcut(ci: usize, co: usize, stride: usize, shortcut: Option<usize>, device: &Device) -> Self {
        Self {
            conv1: Conv2d::new(ci, co, 3, stride, 1, false, device),
            bn1: BatchNorm2d::new(co, device),
            conv2: Conv2d::new(co, co, 3, 1, 1, false, device),
            bn2: BatchNorm2d::new(co, device),
            downsample: shortcut.map(|k| Conv2d::new(ci, co, k, stride, k / 2, true, device)),
        }
    }
}

impl Forward for FloatBasicBlock {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(d) => d.forward(x.clone()),
            None => x.clone(),
        };
        let h = relu(self.bn1.forward(self.conv1.forward(x)));
        relu(self.bn2.forward(self.conv2.forward(h)) + identity)
    }
}

/// One block of a BEV stage, float or binary.
#[derive(Module, Debug)]
pub enum StageBlock {
    Float(FloatBasicBlock),
    Binary(AnyModule),
}

impl Forward for StageBlock {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            StageBlock::Float(b) => b.forward(x),
            StageBlock::Binary(b) => b.forward(x),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct BevBackboneConfig {
    pub in_channels: usize,
    pub num_channels: Vec<usize>,
    pub num_layer: Vec<usize>,
    pub stride: Vec<usize>,
}

impl BevBackboneConfig {
    pub fn new(in_channels: usize, num_channels: &[usize], num_layer: &[usize], stride: &[usize]) -> Self {
        Self { in_channels, num_channels: num_channels.to_vec(), num_layer: num_layer.to_vec(), stride: stride.to_vec() }
    }
}

#[derive(Module, Debug)]
pub struct BevBackbone {
    pub layers: Vec<Vec<StageBlock>>,
}

impl BevBackbone {
    /// `recipe = None` builds the float `CustomResNet`.
    pub fn new(config: &BevBackboneConfig, recipe: Option<&BinaryRecipe>, device: &Device) -> Result<Self> {
        let n = config.num_channels.len();
        if config.num_layer.len() != n || config.stride.len() != n || config.num_layer.contains(&0) {
            return Err(NnError::Config(format!("BEV backbone: num_channels/num_layer/stride disagree: {config:?}")));
        }
        let mut layers = Vec::new();
        let mut ci = config.in_channels;
        for (i, &co) in config.num_channels.iter().enumerate() {
            let s = config.stride[i];
            let mut stage = Vec::new();
            for j in 0..config.num_layer[i] {
                let (cin, stride) = if j == 0 { (ci, s) } else { (co, 1) };
                stage.push(match recipe {
                    None => StageBlock::Float(FloatBasicBlock::new(cin, co, stride, j == 0, device)),
                    Some(r) => StageBlock::Binary(binary_block(r, i, j, cin, co, stride, device)?),
                });
            }
            layers.push(stage);
            ci = co;
        }
        Ok(Self { layers })
    }

    /// The 4D model's `pre_process_net`: float `CustomResNet` (basic blocks, the first with a
    /// biased 3×3 shortcut even at stride 1) or `BinaryResNetBDC`, whose first block's
    /// shortcut is a BDC unit *with* BN (unlike the BEV encoder's, fixtures-4d README §2).
    pub fn pre_process(config: &BevBackboneConfig, recipe: Option<&BinaryRecipe>, device: &Device) -> Result<Self> {
        let Some(r) = recipe else { return Self::new(config, None, device) };
        let mut layers = Vec::new();
        let mut ci = config.in_channels;
        for (i, &co) in config.num_channels.iter().enumerate() {
            let s = *config.stride.get(i).unwrap_or(&1);
            let mut stage = Vec::new();
            for j in 0..*config.num_layer.get(i).unwrap_or(&1) {
                let (cin, stride) = if j == 0 { (ci, s) } else { (co, 1) };
                let ds = if j == 0 { Some(r.unit(cin, co, stride, 3, device)?) } else { None };
                let block = BinaryBlock::new(r.unit(cin, co, stride, 3, device)?, r.unit(co, co, 1, 3, device)?, ds, co, device);
                stage.push(StageBlock::Binary(AnyModule::Block(block)));
            }
            layers.push(stage);
            ci = co;
        }
        Ok(Self { layers })
    }

    /// The output of every stage.
    pub fn forward(&self, x: Tensor<4>) -> Vec<Tensor<4>> {
        let mut feats = Vec::new();
        let mut h = x;
        for stage in &self.layers {
            h = stage.iter().fold(h, |h, b| b.forward(h));
            feats.push(h.clone());
        }
        feats
    }
}

/// Block `j` of stage `i` in the `BinaryResNet<family>Down` layout.
fn binary_block(r: &BinaryRecipe, i: usize, j: usize, ci: usize, co: usize, stride: usize, device: &Device) -> Result<AnyModule> {
    let block = |c1: AnyUnit, c2: AnyUnit, ds: Option<AnyUnit>| AnyModule::Block(BinaryBlock::new(c1, c2, ds, co, device));
    if r.family == Family::BiMatting {
        return Ok(AnyModule::Unit(r.unit(ci, co, stride, 3, device)?));
    }
    let no_bn = r.without_bn();
    // ReActNet's block units use BN (`with_norm=True`), its downsample does not.
    let norm = r.family == Family::ReActNet;
    if j > 0 {
        return Ok(block(r.unit_norm(co, co, 1, 3, norm, device)?, r.unit_norm(co, co, 1, 3, norm, device)?, None));
    }
    // ReActNet has no `_Down` backbone in the authors' code; it uses strided basic blocks.
    if i == 0 || r.family == Family::ReActNet {
        let ds = no_bn.unit(ci, co, stride, 3, device)?;
        return Ok(block(r.unit_norm(ci, co, stride, 3, norm, device)?, r.unit_norm(co, co, 1, 3, norm, device)?, Some(ds)));
    }
    if stride != 2 {
        return Err(NnError::Config(format!("binary BEV stage {i} must halve the resolution (stride 2), got {stride}")));
    }
    let ds = no_bn.down(ci, co, device)?;
    Ok(block(r.down(ci, co, device)?, r.unit(co, co, 1, 3, device)?, Some(ds)))
}
