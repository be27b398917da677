//! The training graph's module tree written as ONNX nodes: one `Emit` per module, each
//! mirroring that module's `forward` in eval mode (bdc-nn), op for op, so that the exported
//! graph computes what `eval` computes. Constants are named by their checkpoint key paths.
//!
//! Binary layers are the float simulation the paper trains (paper §3.1; spec §2): the
//! activation binarizer is `Sign` (its STE surrogate only shapes gradients), the weight is the
//! constant α·sign(W) (α the per-output-channel mean |W|, after centring for
//! `CenteredScaledSign`), and the convolution pads the *signed* input with zeros, as
//! `F.conv2d(sign(x), …, padding=p)` does. Each one is listed in `Graph::binary_convs`.
use super::graph::{BinaryConvInfo, Graph, Resample, V};
use anyhow::Result;
use bdc_nn::blocks::BinaryBlock;
use bdc_nn::burn::module::Module;
use bdc_nn::burn::tensor::Tensor;
use bdc_nn::layers::batch_norm::BN_EPS;
use bdc_nn::layers::{ActBinarizer, BatchNorm2d, BinaryConv2d, Conv2d, LearnableBias, PRelu, PreSignShift, RPRelu, ReDistribution};
use bdc_nn::net::bev_backbone::{BevBackbone, FloatBasicBlock, StageBlock};
use bdc_nn::net::bev_neck::{BevNeck, NeckLayer, StepKind};
use bdc_nn::net::bevdet_occ::ImgNeck;
use bdc_nn::net::binary_fpn::{BinaryCustomFpn, Lateral};
use bdc_nn::net::fpn::CustomFpn;
use bdc_nn::net::head::{FinalConv, Linear, MlpLayer, OccHead};
use bdc_nn::net::resnet::{ConvOrNorm, ImgBackbone, ResBlock, ResNetLayout};
use bdc_nn::shapes::{PairModule, PairShape};
use bdc_nn::spec::{AnyModule, AnyUnit};
use bdc_nn::units::bbcu_shapes::{BbcuShape, BbcuShapeModule};
use bdc_nn::units::bdc::{BranchLayer, MainPathLayer, PerChannelWeightBranch};
use bdc_nn::units::{BasicUnit, BbcuUnit, BdcUnit, BiMattingUnit};

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("an f32 tensor")
}

/// `prefix.name`, or `name` at the top.
pub fn key(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// A module that writes its eval-mode forward into the graph; `p` is its key path.
pub trait Emit {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V>;
}

fn param<const D: usize>(g: &mut Graph, name: &str, t: Tensor<D>) -> V {
    let shape = t.dims().to_vec();
    g.constant(name, &shape, &values(t))
}

/// A per-channel vector as `[C, 1, 1]`, which broadcasts over `(B, C, H, W)`.
fn per_channel(g: &mut Graph, name: &str, t: Tensor<1>) -> V {
    let c = t.dims()[0];
    g.constant(name, &[c, 1, 1], &values(t))
}

impl Emit for Conv2d {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let w = param(g, &key(p, "weight"), self.weight.val());
        let b = self.bias.as_ref().map(|b| param(g, &key(p, "bias"), b.val()));
        Ok(g.conv(p, x, &w, b.as_ref(), self.stride, self.padding, self.dilation, 1))
    }
}

impl Emit for BinaryConv2d {
    /// `Conv(x, sign(W)) · α`: the same value as the training graph's `conv(x, α·sign(W))`,
    /// but with ±1 weights the convolution of a `Sign` output sums integers, which f32 holds
    /// exactly in any order, so every runtime gets the same exact counts (and zeros) as our
    /// engine's popcount; α·sign(W) weights would round differently per summation order and
    /// turn exact zeros into ±1 ulp, which the next `Sign` amplifies.
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        // Outside autodiff `binarized_weight` is exactly α·sign(W) (no STE terms): every
        // non-zero entry of an output channel is ±α.
        let wb = self.binarized_weight();
        let shape = wb.dims().to_vec();
        let values = values(wb);
        let per_out = values.len() / shape[0];
        let alpha: Vec<f32> = values.chunks(per_out).map(|c| c.iter().fold(0f32, |m, v| m.max(v.abs()))).collect();
        let signs: Vec<f32> = values.iter().map(|v| if *v == 0.0 { 0.0 } else { v.signum() }).collect();
        let input_sign = g.is_sign(&x.name);
        let w = g.constant(&key(p, "weight_sign"), &shape, &signs);
        let a = g.constant(&key(p, "alpha"), &[shape[0], 1, 1], &alpha);
        let counts = g.conv(p, x, &w, None, self.stride, self.padding, 1, self.groups);
        let y = g.mul(&counts, &a);
        g.binary_convs.push(BinaryConvInfo {
            module: p.to_string(),
            node: counts.name.clone(),
            weight: w.name.clone(),
            alpha: a.name.clone(),
            input_sign,
            shape,
            stride: self.stride,
            padding: self.padding,
            groups: self.groups,
        });
        Ok(y)
    }
}

impl Emit for BatchNorm2d {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let gamma = param(g, &key(p, "weight"), self.weight.val());
        let beta = param(g, &key(p, "bias"), self.bias.val());
        let mean = param(g, &key(p, "running_mean"), self.running_mean.value());
        let var = param(g, &key(p, "running_var"), self.running_var.value());
        Ok(g.batch_norm(p, x, &gamma, &beta, &mean, &var, BN_EPS))
    }
}

impl Emit for PRelu {
    /// `relu(x) − a·relu(−x)` is ONNX `PRelu` (slope `a` per channel).
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let slope = per_channel(g, &key(p, "weight"), self.weight.val());
        Ok(g.node("PRelu", p, &[&x.name, &slope.name], vec![], x.shape.clone()))
    }
}

impl Emit for LearnableBias {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let b = param(g, &key(p, "bias"), self.bias.val());
        Ok(g.add(x, &b))
    }
}

impl Emit for ReDistribution {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let k = param(g, &key(p, "k"), self.k.val());
        let b = param(g, &key(p, "b"), self.b.val());
        let y = g.mul(x, &k);
        Ok(g.add(&y, &b))
    }
}

impl Emit for PreSignShift {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        match self {
            PreSignShift::ReDistribution(m) => m.emit(g, p, x),
            PreSignShift::LearnableBias(m) => m.emit(g, p, x),
        }
    }
}

impl Emit for ActBinarizer {
    /// Every binarizer's forward value is `sign(x)` (`TanhSte`'s β, `ClipSte`, `ApproxSign`
    /// only change the backward pass).
    fn emit(&self, g: &mut Graph, _p: &str, x: &V) -> Result<V> {
        Ok(g.sign(x))
    }
}

impl Emit for RPRelu {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let h = self.pr_bias0.emit(g, &key(p, "pr_bias0"), x)?;
        let h = self.pr_prelu.emit(g, &key(p, "pr_prelu"), &h)?;
        self.pr_bias1.emit(g, &key(p, "pr_bias1"), &h)
    }
}

/// `x[:, :c/2]` and `x[:, c/2:]`.
fn halves(g: &mut Graph, x: &V) -> (V, V) {
    let c = x.dim(1);
    (g.channels(x, 0, c / 2), g.channels(x, c / 2, c))
}

/// `(a + b) / 2`: the mean of two equal-shape tensors (`/ 2` and `· 0.5` are both exact).
fn mean2(g: &mut Graph, a: &V, b: &V) -> V {
    let s = g.add(a, b);
    g.scale(&s, 0.5)
}

/// `bdc_nn::layers::ops::residual`: the parameter-free shortcut of a unit.
fn residual(g: &mut Graph, x: &V, ci: usize, co: usize, stride: usize) -> V {
    let x = if stride == 2 { g.avg_pool2(x) } else { x.clone() };
    if co == ci {
        x
    } else if co == 2 * ci {
        g.concat(&[x.clone(), x], 1)
    } else {
        let (a, b) = halves(g, &x);
        mean2(g, &a, &b)
    }
}

/// `bdc_nn::layers::ops::avg_pool2_ceil`: odd borders averaged over their valid pixels.
fn avg_pool2_ceil(g: &mut Graph, x: &V) -> V {
    let (h, w) = (x.dim(2), x.dim(3));
    if h % 2 == 0 && w % 2 == 0 {
        return g.avg_pool2(x);
    }
    let (ho, wo) = (h.div_ceil(2), w.div_ceil(2));
    let padded = g.pad_end(x, 2 * ho - h, 2 * wo - w);
    let pooled = g.avg_pool2(&padded);
    let sums = g.scale(&pooled, 4.0);
    let mut counts = Vec::with_capacity(ho * wo);
    for i in 0..ho {
        for j in 0..wo {
            counts.push(((h - 2 * i).min(2) * (w - 2 * j).min(2)) as f32);
        }
    }
    let counts = g.constant(&format!("{}/counts", x.name), &[1, 1, ho, wo], &counts);
    g.binary("Div", &sums, &counts)
}

fn upsample_bilinear2(g: &mut Graph, x: &V) -> V {
    let (h, w) = (x.dim(2), x.dim(3));
    g.resize(x, 2 * h, 2 * w, Resample::LinearHalfPixel)
}

impl Emit for PerChannelWeightBranch {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let mut z = g.global_avg_pool(x);
        for (i, layer) in self.fc.iter().enumerate() {
            let lp = key(&key(p, "fc"), &i.to_string());
            z = match layer {
                BranchLayer::Conv(c) => c.emit(g, &lp, &z)?,
                BranchLayer::Act(a) => a.emit(g, &lp, &z)?,
            };
        }
        let gate = g.sigmoid(&z);
        Ok(g.mul(x, &gate))
    }
}

impl Emit for BdcUnit {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let identity = residual(g, x, self.in_channels, self.out_channels, self.stride);
        let h = self.move0.emit(g, &key(p, "move0"), x)?;
        let mut h = self.binary_activation.emit(g, &key(p, "binary_activation"), &h)?;
        for (i, layer) in self.binary_conv_relu.iter().enumerate() {
            let lp = key(&key(p, "binary_conv_relu"), &i.to_string());
            h = match layer {
                MainPathLayer::Conv(c) => c.emit(g, &lp, &h)?,
                MainPathLayer::Norm(Some(bn)) => bn.emit(g, &lp, &h)?,
                MainPathLayer::Norm(None) => h,
                MainPathLayer::Act(a) => a.emit(g, &lp, &h)?,
            };
        }
        if let Some(branch) = &self.se_block {
            h = branch.emit(g, &key(p, "se_block"), &h)?;
        }
        let shortcut = match &self.bn_fp {
            Some(bn) => bn.emit(g, &key(p, "bn_fp"), &identity)?,
            None => identity,
        };
        Ok(g.add(&h, &shortcut))
    }
}

impl Emit for BasicUnit {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let identity = residual(g, x, self.in_channels, self.out_channels, self.stride);
        let h = self.move0.emit(g, &key(p, "move0"), x)?;
        let h = self.binary_activation.emit(g, &key(p, "binary_activation"), &h)?;
        let mut h = self.binary_conv.emit(g, &key(p, "binary_conv"), &h)?;
        if let Some(bn) = &self.batch_norm {
            h = bn.emit(g, &key(p, "batch_norm"), &h)?;
        }
        if self.residual_before_activation {
            let s = g.add(&h, &identity);
            self.relu.emit(g, &key(p, "relu"), &s)
        } else {
            let a = self.relu.emit(g, &key(p, "relu"), &h)?;
            Ok(g.add(&a, &identity))
        }
    }
}

impl Emit for BbcuUnit {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let identity = residual(g, x, self.in_channels, self.out_channels, self.stride);
        let h = self.move0.emit(g, &key(p, "move0"), x)?;
        let h = self.binary_activation.emit(g, &key(p, "binary_activation"), &h)?;
        let h = self.binary_conv.emit(g, &key(p, "binary_conv"), &h)?;
        let a = self.relu.emit(g, &key(p, "relu"), &h)?;
        Ok(g.add(&a, &identity))
    }
}

impl Emit for BiMattingUnit {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let k = |n: &str| key(p, n);
        let sign = |g: &mut Graph, v: &V| self.binary_activation.emit(g, &k("binary_activation"), v);
        let h = self.move11.emit(g, &k("move11"), x)?;
        let h = sign(g, &h)?;
        let h = self.binary_3x3.emit(g, &k("binary_3x3"), &h)?;
        let out1 = self.bn1.emit(g, &k("bn1"), &h)?;
        let x = if self.stride == 2 { avg_pool2_ceil(g, x) } else { x.clone() };
        let s = g.add(&x, &out1);
        let h = self.move12.emit(g, &k("move12"), &s)?;
        let h = self.prelu1.emit(g, &k("prelu1"), &h)?;
        let out1 = self.move13.emit(g, &k("move13"), &h)?;
        let h = self.move21.emit(g, &k("move21"), &out1)?;
        let signed = sign(g, &h)?;
        let out2 = if let (Some(pw), Some(bn)) = (&self.binary_pw, &self.bn2) {
            let c = pw.emit(g, &k("binary_pw"), &signed)?;
            let b = bn.emit(g, &k("bn2"), &c)?;
            g.add(&b, &out1)
        } else if self.out_channels * 2 == self.in_channels {
            let (a, b) = halves(g, &out1);
            let m = mean2(g, &a, &b);
            let pw = self.binary_pw_down1.as_ref().ok_or_else(|| anyhow::anyhow!("{p}: the halving unit has no binary_pw_down1"))?;
            let bn = self.bn2_1.as_ref().ok_or_else(|| anyhow::anyhow!("{p}: the halving unit has no bn2_1"))?;
            let c = pw.emit(g, &k("binary_pw_down1"), &signed)?;
            let c = bn.emit(g, &k("bn2_1"), &c)?;
            g.add(&c, &m)
        } else {
            let convs = [&self.binary_pw_down1, &self.binary_pw_down2, &self.binary_pw_down3, &self.binary_pw_down4];
            let bns = [&self.bn2_1, &self.bn2_2, &self.bn2_3, &self.bn2_4];
            let mut parts = Vec::new();
            for (i, (c, b)) in convs.iter().zip(bns.iter()).enumerate() {
                if let (Some(c), Some(b)) = (c, b) {
                    let y = c.emit(g, &k(&format!("binary_pw_down{}", i + 1)), &signed)?;
                    let y = b.emit(g, &k(&format!("bn2_{}", i + 1)), &y)?;
                    parts.push(g.add(&y, &out1));
                }
            }
            g.concat(&parts, 1)
        };
        let h = self.move22.emit(g, &k("move22"), &out2)?;
        let h = self.prelu2.emit(g, &k("prelu2"), &h)?;
        self.move23.emit(g, &k("move23"), &h)
    }
}

impl<U: Module + Emit> Emit for PairModule<U> {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let (k1, k2) = (key(p, "biconv_1"), key(p, "biconv_2"));
        Ok(match self.shape {
            PairShape::Down => {
                let y = g.avg_pool2(x);
                let a = self.biconv_1.emit(g, &k1, &y)?;
                let b = self.biconv_2.emit(g, &k2, &y)?;
                g.concat(&[a, b], 1)
            }
            PairShape::Up => {
                let u = upsample_bilinear2(g, x);
                let (a, b) = halves(g, &u);
                let a = self.biconv_1.emit(g, &k1, &a)?;
                let b = self.biconv_2.emit(g, &k2, &b)?;
                g.concat(&[a, b], 1)
            }
            PairShape::FusionDecrease => {
                let (a, b) = halves(g, x);
                let a = self.biconv_1.emit(g, &k1, &a)?;
                let b = self.biconv_2.emit(g, &k2, &b)?;
                mean2(g, &a, &b)
            }
            PairShape::FusionIncrease => {
                let a = self.biconv_1.emit(g, &k1, x)?;
                let b = self.biconv_2.emit(g, &k2, x)?;
                g.concat(&[a, b], 1)
            }
            PairShape::DownConstant => {
                let y = g.avg_pool2(x);
                let a = self.biconv_1.emit(g, &k1, &y)?;
                let b = self.biconv_2.emit(g, &k2, &y)?;
                g.add(&a, &b)
            }
        })
    }
}

impl Emit for BbcuShapeModule {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let x = match self.shape {
            BbcuShape::Down => g.avg_pool2(x),
            BbcuShape::Up => upsample_bilinear2(g, x),
            _ => x.clone(),
        };
        let h = self.move0.emit(g, &key(p, "move0"), &x)?;
        let h = self.binary_activation.emit(g, &key(p, "binary_activation"), &h)?;
        let h = match (&self.binary_3x3, &self.binary_1x1) {
            (Some(c), _) => c.emit(g, &key(p, "binary_3x3"), &h)?,
            (None, Some(c)) => c.emit(g, &key(p, "binary_1x1"), &h)?,
            (None, None) => anyhow::bail!("{p}: a BBCU shape module without a convolution"),
        };
        self.relu.emit(g, &key(p, "relu"), &h)
    }
}

impl Emit for AnyUnit {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        match self {
            AnyUnit::Bdc(m) => m.emit(g, p, x),
            AnyUnit::Basic(m) => m.emit(g, p, x),
            AnyUnit::Bbcu(m) => m.emit(g, p, x),
            AnyUnit::BiMatting(m) => m.emit(g, p, x),
            AnyUnit::BdcPair(m) => m.emit(g, p, x),
            AnyUnit::BasicPair(m) => m.emit(g, p, x),
            AnyUnit::BbcuShape(m) => m.emit(g, p, x),
            AnyUnit::BiMattingPair(m) => m.emit(g, p, x),
        }
    }
}

impl<C1: Module + Emit, C2: Module + Emit, D: Module + Emit> Emit for BinaryBlock<C1, C2, D> {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let identity = match &self.downsample {
            Some(d) => d.emit(g, &key(p, "downsample"), x)?,
            None => x.clone(),
        };
        let h = self.conv1.emit(g, &key(p, "conv1"), x)?;
        let h = self.conv2.emit(g, &key(p, "conv2"), &h)?;
        let s = g.add(&h, &identity);
        self.relu.emit(g, &key(p, "relu"), &s)
    }
}

impl Emit for AnyModule {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        match self {
            AnyModule::Unit(m) => m.emit(g, p, x),
            AnyModule::Block(m) => m.emit(g, p, x),
        }
    }
}

pub(crate) fn conv_or_norm(layers: &[ConvOrNorm], g: &mut Graph, p: &str, x: &V) -> Result<V> {
    let mut h = x.clone();
    for (i, l) in layers.iter().enumerate() {
        let lp = key(p, &i.to_string());
        h = match l {
            ConvOrNorm::Conv(c) => c.emit(g, &lp, &h)?,
            ConvOrNorm::Norm(n) => n.emit(g, &lp, &h)?,
        };
    }
    Ok(h)
}

impl Emit for ResBlock {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let identity = match &self.downsample {
            Some(layers) => conv_or_norm(layers, g, &key(p, "downsample"), x)?,
            None => x.clone(),
        };
        let h = self.conv1.emit(g, &key(p, "conv1"), x)?;
        let h = self.bn1.emit(g, &key(p, "bn1"), &h)?;
        let h = g.relu(&h);
        let h = self.conv2.emit(g, &key(p, "conv2"), &h)?;
        let mut h = self.bn2.emit(g, &key(p, "bn2"), &h)?;
        if let (Some(c3), Some(b3)) = (&self.conv3, &self.bn3) {
            let r = g.relu(&h);
            let c = c3.emit(g, &key(p, "conv3"), &r)?;
            h = b3.emit(g, &key(p, "bn3"), &c)?;
        }
        let s = g.add(&h, &identity);
        Ok(g.relu(&s))
    }
}

/// `ResNetLayout::forward_stages`: the stem, then the stages up to the last of `indices`.
fn resnet<B: Module + Emit>(r: &ResNetLayout<B>, g: &mut Graph, p: &str, x: &V, indices: &[usize]) -> Result<Vec<V>> {
    let h = r.conv1.emit(g, &key(p, "conv1"), x)?;
    let h = r.bn1.emit(g, &key(p, "bn1"), &h)?;
    let h = g.relu(&h);
    let mut h = g.max_pool3(&h);
    let mut outs = Vec::new();
    for (k, stage) in [&r.layer1, &r.layer2, &r.layer3, &r.layer4].iter().enumerate() {
        for (i, b) in stage.iter().enumerate() {
            h = b.emit(g, &key(p, &format!("layer{}.{i}", k + 1)), &h)?;
        }
        if indices.contains(&k) {
            outs.push(h.clone());
        }
        if indices.iter().all(|&i| i <= k) {
            break;
        }
    }
    Ok(outs)
}

pub fn img_backbone(b: &ImgBackbone, g: &mut Graph, x: &V) -> Result<Vec<V>> {
    let indices = match b {
        ImgBackbone::Float(r) => r.out_indices.clone(),
        ImgBackbone::Binary(r) => r.out_indices.clone(),
    };
    img_backbone_stages(b, g, x, &indices)
}

/// The image backbone's outputs at stages `indices` only (the 4D network's oldest frame gives
/// its stage-0 stereo feature alone).
pub fn img_backbone_stages(b: &ImgBackbone, g: &mut Graph, x: &V, indices: &[usize]) -> Result<Vec<V>> {
    let p = "img_backbone";
    match b {
        ImgBackbone::Float(r) => resnet(r, g, p, x, indices),
        ImgBackbone::Binary(r) => resnet(r, g, p, x, indices),
    }
}

/// Both FPNs: the coarse lateral upsampled (nearest, to the fine level's size) onto the fine one.
fn merge_levels(g: &mut Graph, fine: &V, coarse: &V) -> V {
    let up = g.resize(coarse, fine.dim(2), fine.dim(3), Resample::Nearest);
    g.add(fine, &up)
}

fn custom_fpn(n: &CustomFpn, g: &mut Graph, p: &str, feats: &[V]) -> Result<V> {
    let mut laterals = Vec::new();
    for (i, (l, f)) in n.lateral_convs.iter().zip(feats).enumerate() {
        laterals.push(l.conv.emit(g, &format!("{p}.lateral_convs.{i}.conv"), f)?);
    }
    anyhow::ensure!(laterals.len() == 2, "{p}: expected two levels, got {}", laterals.len());
    let merged = merge_levels(g, &laterals[0], &laterals[1]);
    n.fpn_convs[0].conv.emit(g, &format!("{p}.fpn_convs.0.conv"), &merged)
}

fn binary_fpn(n: &BinaryCustomFpn, g: &mut Graph, p: &str, feats: &[V]) -> Result<V> {
    let mut laterals = Vec::new();
    for (i, (l, f)) in n.lateral_convs.iter().zip(feats).enumerate() {
        let steps: Vec<(&str, &Option<AnyUnit>)> = match l {
            Lateral::Level0(l) => vec![
                ("l_conv_0_0", &l.l_conv_0_0),
                ("l_conv_0_1", &l.l_conv_0_1),
                ("l_conv_0_2", &l.l_conv_0_2),
                ("l_conv_0_3", &l.l_conv_0_3),
                ("l_conv_0_4", &l.l_conv_0_4),
            ],
            Lateral::Level1(l) => vec![
                ("l_conv_1_0", &l.l_conv_1_0),
                ("l_conv_1_1", &l.l_conv_1_1),
                ("l_conv_1_2", &l.l_conv_1_2),
                ("l_conv_1_3", &l.l_conv_1_3),
                ("l_conv_1_4", &l.l_conv_1_4),
            ],
        };
        let mut h = f.clone();
        for (name, step) in steps {
            if let Some(u) = step {
                h = u.emit(g, &format!("{p}.lateral_convs.{i}.{name}"), &h)?;
            }
        }
        laterals.push(h);
    }
    anyhow::ensure!(laterals.len() == 2, "{p}: expected two levels, got {}", laterals.len());
    let merged = merge_levels(g, &laterals[0], &laterals[1]);
    n.fpn_convs[0].emit(g, &format!("{p}.fpn_convs.0"), &merged)
}

pub fn img_neck(n: &ImgNeck, g: &mut Graph, feats: &[V]) -> Result<V> {
    match n {
        ImgNeck::Float(n) => custom_fpn(n, g, "img_neck", feats),
        ImgNeck::Binary(n) => binary_fpn(n, g, "img_neck", feats),
    }
}

impl Emit for FloatBasicBlock {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        let identity = match &self.downsample {
            Some(d) => d.emit(g, &key(p, "downsample"), x)?,
            None => x.clone(),
        };
        let h = self.conv1.emit(g, &key(p, "conv1"), x)?;
        let h = self.bn1.emit(g, &key(p, "bn1"), &h)?;
        let h = g.relu(&h);
        let h = self.conv2.emit(g, &key(p, "conv2"), &h)?;
        let h = self.bn2.emit(g, &key(p, "bn2"), &h)?;
        let s = g.add(&h, &identity);
        Ok(g.relu(&s))
    }
}

pub fn bev_backbone(b: &BevBackbone, g: &mut Graph, x: &V) -> Result<Vec<V>> {
    bev_backbone_at(b, g, "img_bev_encoder_backbone", x)
}

/// A BEV backbone at key path `prefix` (the 4D network's `pre_process_net` is one too).
pub fn bev_backbone_at(b: &BevBackbone, g: &mut Graph, prefix: &str, x: &V) -> Result<Vec<V>> {
    let mut h = x.clone();
    let mut feats = Vec::new();
    for (i, stage) in b.layers.iter().enumerate() {
        for (j, block) in stage.iter().enumerate() {
            let p = format!("{prefix}.layers.{i}.{j}");
            h = match block {
                StageBlock::Float(m) => m.emit(g, &p, &h)?,
                StageBlock::Binary(m) => m.emit(g, &p, &h)?,
            };
        }
        feats.push(h.clone());
    }
    Ok(feats)
}

impl Emit for NeckLayer {
    fn emit(&self, g: &mut Graph, p: &str, x: &V) -> Result<V> {
        Ok(match self {
            NeckLayer::Conv(c) => c.emit(g, p, x)?,
            NeckLayer::Norm(n) => n.emit(g, p, x)?,
            NeckLayer::Unit(u) => u.emit(g, p, x)?,
            NeckLayer::Step(s) => match s.kind {
                StepKind::Relu => g.relu(x),
                StepKind::Softplus => g.softplus(x),
                StepKind::GlobalAvgPool => g.global_avg_pool(x),
                StepKind::Upsample2 => g.resize(x, 2 * x.dim(2), 2 * x.dim(3), Resample::LinearAlignCorners),
            },
        })
    }
}

pub fn bev_neck(n: &BevNeck, g: &mut Graph, first: &V, deepest: &V) -> Result<V> {
    let p = "img_bev_encoder_neck";
    let up = if n.up.is_empty() {
        g.resize(deepest, 4 * deepest.dim(2), 4 * deepest.dim(3), Resample::LinearAlignCorners)
    } else {
        let mut h = deepest.clone();
        for (i, u) in n.up.iter().enumerate() {
            h = u.emit(g, &format!("{p}.up.{i}"), &h)?;
        }
        h
    };
    let mut h = g.concat(&[first.clone(), up], 1);
    for (i, l) in n.conv.iter().enumerate() {
        h = l.emit(g, &format!("{p}.conv.{i}"), &h)?;
    }
    for (i, l) in n.up2.iter().enumerate() {
        h = l.emit(g, &format!("{p}.up2.{i}"), &h)?;
    }
    Ok(h)
}

/// Both networks' tail on their BEV feature: the BEV backbone, the neck on its first and
/// deepest stages, the occupancy head (the `logits`).
pub fn bev_encoder_and_head(backbone: &BevBackbone, neck: &BevNeck, head: &OccHead, g: &mut Graph, bev: &V) -> Result<V> {
    let feats = bev_backbone(backbone, g, bev)?;
    let (first, deepest) = match (feats.first(), feats.last()) {
        (Some(f), Some(d)) => (f.clone(), d.clone()),
        _ => anyhow::bail!("the BEV backbone has no stages"),
    };
    let bev_neck = bev_neck(neck, g, &first, &deepest)?;
    occ_head(head, g, &bev_neck)
}

pub(crate) fn linear(l: &Linear, g: &mut Graph, p: &str, x: &V) -> V {
    let w = param(g, &key(p, "weight"), l.weight.val());
    let b = param(g, &key(p, "bias"), l.bias.val());
    g.linear(p, x, &w, &b)
}

/// `OccHead::forward`: `(1, C, Dy, Dx)` → logits `(1, Dx, Dy, Dz, classes)`, named `logits`.
pub fn occ_head(h: &OccHead, g: &mut Graph, x: &V) -> Result<V> {
    let p = "occ_head";
    let f = match &h.final_conv {
        FinalConv::Float(c) => {
            let y = c.conv.emit(g, &format!("{p}.final_conv.conv"), x)?;
            g.relu(&y)
        }
        FinalConv::Binary(u) => u.emit(g, &format!("{p}.final_conv"), x)?,
    };
    let (b, c, dy, dx) = (f.dim(0), f.dim(1), f.dim(2), f.dim(3));
    let t = g.transpose(&f, &[0, 3, 2, 1]);
    let mut r = g.reshape(&t, &[b * dx * dy, c]);
    for (i, layer) in h.predicter.iter().enumerate() {
        r = match layer {
            MlpLayer::Linear(l) => linear(l, g, &format!("{p}.predicter.{i}"), &r),
            MlpLayer::Softplus(_) => g.softplus(&r),
        };
    }
    Ok(g.reshape_named(super::OUTPUT, &r, &[b, dx, dy, h.dz, h.num_classes]))
}

/// The detection head's output names, in the authors' order (`CenterHead` / `SeparateHead`).
pub const DET_OUTPUTS: [&str; 6] = ["reg", "height", "dim", "rot", "vel", "heatmap"];

/// `CenterHead::forward` for BEVDet's one task: the six raw maps `(1, c, Dy, Dx)`, named
/// [`DET_OUTPUTS`] (heatmap logits, log sizes, sin/cos of the yaw, as the training graph's).
pub fn center_head(h: &bdc_nn::net::center_head::CenterHead, g: &mut Graph, x: &V) -> Result<Vec<V>> {
    use bdc_nn::net::center_head::{HeadLayer, SharedConv};
    let p = "pts_bbox_head";
    let s = match &h.shared_conv {
        SharedConv::Float(c) => {
            let y = c.conv.emit(g, &format!("{p}.shared_conv.conv"), x)?;
            let y = c.bn.emit(g, &format!("{p}.shared_conv.bn"), &y)?;
            g.relu(&y)
        }
        SharedConv::Binary(b) => {
            let y = b.shared_conv_0.emit(g, &format!("{p}.shared_conv.shared_conv_0"), x)?;
            b.shared_conv_1.emit(g, &format!("{p}.shared_conv.shared_conv_1"), &y)?
        }
    };
    let [task] = &h.task_heads[..] else { anyhow::bail!("{p}: {} tasks; the export writes BEVDet's one", h.task_heads.len()) };
    let mut out = Vec::new();
    for (name, layers) in task.named() {
        let hp = format!("{p}.task_heads.0.{name}");
        let mut y = s.clone();
        for (i, l) in layers.iter().enumerate() {
            let lp = format!("{hp}.{i}");
            y = match l {
                HeadLayer::Float(c) => {
                    let z = c.conv.emit(g, &format!("{lp}.conv"), &y)?;
                    let z = c.bn.emit(g, &format!("{lp}.bn"), &z)?;
                    g.relu(&z)
                }
                HeadLayer::Unit(u) => u.emit(g, &lp, &y)?,
                HeadLayer::Out(c) => c.emit(g, &lp, &y)?,
            };
        }
        let shape = y.shape.clone();
        out.push(g.reshape_named(name, &y, &shape));
    }
    Ok(out)
}

/// BEVDet-Occ's 3D part on the voxel feature `(1, C, Dz, Dy, Dx)`: `CustomResNet3D`, `LSSFPN3D`
/// and `BEVOCCHead3D`, op for op as `BevDetOcc3D::forward` runs them; the logits named `logits`
/// `(1, Dx, Dy, Dz, classes)`.
pub fn voxel_encoder_and_head(net: &bdc_nn::net::BevDetOcc3D, g: &mut Graph, x: &V) -> Result<V> {
    use bdc_nn::net::bevdet_occ3d::Conv3dBn;
    let conv = |g: &mut Graph, c: &bdc_nn::layers::conv3d::Conv3d, p: &str, x: &V| -> V {
        let w = param(g, &key(p, "weight"), c.weight.val());
        let b = c.bias.as_ref().map(|b| param(g, &key(p, "bias"), b.val()));
        g.conv3d(p, x, &w, b.as_ref(), c.stride, c.padding)
    };
    let module = |g: &mut Graph, m: &Conv3dBn, p: &str, x: &V| -> Result<V> {
        let y = conv(g, &m.conv, &format!("{p}.conv"), x);
        m.bn.emit(g, &format!("{p}.bn"), &y)
    };
    let mut h = x.clone();
    let mut stages = Vec::new();
    for (s, stage) in net.img_bev_encoder_backbone.layers.iter().enumerate() {
        for (i, b) in stage.iter().enumerate() {
            let p = format!("img_bev_encoder_backbone.layers.{s}.{i}");
            let identity = match &b.downsample {
                Some(d) => module(g, d, &format!("{p}.downsample"), &h)?,
                None => h.clone(),
            };
            let t = module(g, &b.conv1, &format!("{p}.conv1"), &h)?;
            let t = g.relu(&t);
            let t = module(g, &b.conv2, &format!("{p}.conv2"), &t)?;
            let t = g.add(&t, &identity);
            h = g.relu(&t);
        }
        stages.push(h.clone());
    }
    let [x8, x16, x32] = <[V; 3]>::try_from(stages).map_err(|_| anyhow::anyhow!("CustomResNet3D has three stages"))?;
    let up1 = g.resize3d_align_corners(&x16, 2);
    let up2 = g.resize3d_align_corners(&x32, 4);
    let cat = g.concat(&[x8, up1, up2], 1);
    let y = module(g, &net.img_bev_encoder_neck.conv, "img_bev_encoder_neck.conv", &cat)?;
    let neck = g.relu(&y);
    let f = conv(g, &net.occ_head.final_conv.conv, "occ_head.final_conv.conv", &neck);
    let f = g.relu(&f);
    let (c, dz, dy, dx) = (f.dim(1), f.dim(2), f.dim(3), f.dim(4));
    let t = g.transpose(&f, &[0, 4, 3, 2, 1]);
    let mut r = g.reshape(&t, &[dx * dy * dz, c]);
    for (i, layer) in net.occ_head.predicter.iter().enumerate() {
        r = match layer {
            MlpLayer::Linear(l) => linear(l, g, &format!("occ_head.predicter.{i}"), &r),
            MlpLayer::Softplus(_) => g.softplus(&r),
        };
    }
    Ok(g.reshape_named(super::OUTPUT, &r, &[1, dx, dy, dz, net.occ_head.num_classes]))
}
