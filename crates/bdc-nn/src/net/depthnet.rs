//! The 4D-stereo depth net (`DepthNet` of BEVDepth/BEVStereo as the authors' 4D configs build
//! it: `use_dcn=False`, `stereo=True`; fixtures-4d README §2 step 2), float in every variant:
//!
//! ```text
//! m = BN1d(camera vector)                     (27 values per camera)
//! x = ReLU(BN(Conv3×3(x)))                    reduce_conv (bias)
//! context = context_conv(x · σ(SE_c(context_mlp(m))))
//! depth   = x · σ(SE_d(depth_mlp(m)))
//! cv      = cost_volumn_net(cost volume)      2 × [Conv3×3 s2 (bias) + BN], no ReLU
//! depth   = depth_conv(cat[depth, cv])        BasicBlock(mid+D → mid, 1×1 biased shortcut),
//!                                             2 × BasicBlock(mid), ASPP(mid), Conv1×1(mid → D)
//! out     = cat[depth logits, context]
//! ```
//! `Mlp = Linear → ReLU → Linear`; `SE(x, z) = x · σ(conv_expand(ReLU(conv_reduce(z))))` with
//! biased 1×1 convs on the `(B·N, mid, 1, 1)` MLP output. The key names (`reduce_conv.0`,
//! `depth_conv.3.aspp2.atrous_conv`, `global_avg_pool.1`, …) are the module tree.
use super::bev_backbone::FloatBasicBlock;
use super::bev_neck::{Step, StepKind};
use super::head::Linear;
use super::resnet::ConvOrNorm;
use crate::layers::{BatchNorm2d, Conv2d};
use crate::units::Forward;
use burn::module::Module;
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::{Device, Tensor};

/// Length of the camera vector (`get_mlp_input`): fx, fy, cx, cy, the 2×3 of the image
/// augmentation, five BEV-augmentation entries and the 3×4 sensor→key-ego matrix.
pub const MLP_INPUT: usize = 27;

/// Channels per group of the stereo L1 cost (`bdc_engine::stereo::GROUP`).
pub const STEREO_GROUP: usize = bdc_engine::stereo::GROUP;

/// `Mlp`: `fc2(ReLU(fc1(x)))` (dropout 0).
#[derive(Module, Debug)]
pub struct Mlp {
    pub fc1: Linear,
    pub fc2: Linear,
}

impl Mlp {
    fn new(i: usize, hidden: usize, o: usize, device: &Device) -> Self {
        Self { fc1: Linear::new(i, hidden, device), fc2: Linear::new(hidden, o, device) }
    }

    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        self.fc2.forward(relu(self.fc1.forward(x)))
    }
}

/// `SELayer`: the camera-conditioned channel gate.
#[derive(Module, Debug)]
pub struct SeLayer {
    pub conv_reduce: Conv2d,
    pub conv_expand: Conv2d,
}

impl SeLayer {
    fn new(c: usize, device: &Device) -> Self {
        Self { conv_reduce: Conv2d::new(c, c, 1, 1, 0, true, device), conv_expand: Conv2d::new(c, c, 1, 1, 0, true, device) }
    }

    /// `x · σ(conv_expand(ReLU(conv_reduce(z))))`, `z` `(B·N, C, 1, 1)`.
    fn forward(&self, x: Tensor<4>, z: Tensor<4>) -> Tensor<4> {
        x * sigmoid(self.conv_expand.forward(relu(self.conv_reduce.forward(z))))
    }
}

/// `_ASPPModule`: `ReLU(BN(atrous conv))`.
#[derive(Module, Debug)]
pub struct AsppBranch {
    pub atrous_conv: Conv2d,
    pub bn: BatchNorm2d,
}

impl AsppBranch {
    fn new(ci: usize, co: usize, dilation: usize, device: &Device) -> Self {
        let (k, pad) = if dilation == 1 { (1, 0) } else { (3, dilation) };
        Self { atrous_conv: Conv2d::new(ci, co, k, 1, pad, false, device).with_dilation(dilation), bn: BatchNorm2d::new(co, device) }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(self.bn.forward(self.atrous_conv.forward(x)))
    }
}

/// `global_avg_pool = Sequential(AdaptiveAvgPool2d(1), Conv1×1, BN, ReLU)`: index 0 and 3 have
/// no keys.
#[derive(Module, Debug)]
pub enum PoolLayer {
    Step(Step),
    Conv(Conv2d),
    Norm(BatchNorm2d),
}

/// `ASPP` (dilations 1, 6, 12, 18 and the image-pooling branch, concatenated, 1×1, BN, ReLU;
/// dropout is off in eval and not modelled in training).
#[derive(Module, Debug)]
pub struct Aspp {
    pub aspp1: AsppBranch,
    pub aspp2: AsppBranch,
    pub aspp3: AsppBranch,
    pub aspp4: AsppBranch,
    pub global_avg_pool: Vec<PoolLayer>,
    pub conv1: Conv2d,
    pub bn1: BatchNorm2d,
}

impl Aspp {
    fn new(c: usize, mid: usize, device: &Device) -> Self {
        let step = |kind| PoolLayer::Step(Step { kind });
        Self {
            aspp1: AsppBranch::new(c, mid, 1, device),
            aspp2: AsppBranch::new(c, mid, 6, device),
            aspp3: AsppBranch::new(c, mid, 12, device),
            aspp4: AsppBranch::new(c, mid, 18, device),
            global_avg_pool: vec![
                step(StepKind::GlobalAvgPool),
                PoolLayer::Conv(Conv2d::new(c, mid, 1, 1, 0, false, device)),
                PoolLayer::Norm(BatchNorm2d::new(mid, device)),
                step(StepKind::Relu),
            ],
            conv1: Conv2d::new(5 * mid, c, 1, 1, 0, false, device),
            bn1: BatchNorm2d::new(c, device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [_, _, h, w] = x.dims();
        let x1 = self.aspp1.forward(x.clone());
        let x2 = self.aspp2.forward(x.clone());
        let x3 = self.aspp3.forward(x.clone());
        let x4 = self.aspp4.forward(x.clone());
        // AdaptiveAvgPool2d(1), conv, BN, ReLU; the bilinear (align_corners) resize of the
        // 1 × 1 result to h × w is a broadcast.
        let mut pooled = x;
        for layer in &self.global_avg_pool {
            pooled = match layer {
                PoolLayer::Step(s) if s.kind == StepKind::GlobalAvgPool => crate::layers::ops::global_avg_pool(pooled),
                PoolLayer::Step(_) => relu(pooled),
                PoolLayer::Conv(c) => c.forward(pooled),
                PoolLayer::Norm(n) => n.forward(pooled),
            };
        }
        let [b, c, _, _] = pooled.dims();
        let x5 = pooled.expand([b, c, h, w]);
        let cat = Tensor::cat(vec![x1, x2, x3, x4, x5], 1);
        relu(self.bn1.forward(self.conv1.forward(cat)))
    }
}

/// `depth_conv = Sequential(BasicBlock, BasicBlock, BasicBlock, ASPP, Conv1×1)`.
#[derive(Module, Debug)]
pub enum DepthConvLayer {
    /// mmdet's `BasicBlock` with a biased 1×1 shortcut where the width changes (mid + D → mid).
    Block(FloatBasicBlock),
    Aspp(Aspp),
    Conv(Conv2d),
}

/// Intermediates the fixtures record.
pub struct DepthNetOutput {
    /// `BN1d(camera vector)`, `(B·N, 27)`.
    pub bn: Tensor<2>,
    pub reduce_conv: Tensor<4>,
    pub context_se: Tensor<4>,
    pub depth_se: Tensor<4>,
    pub cost_volume_net: Tensor<4>,
    /// After the three basic blocks, and after the ASPP.
    pub depth_conv_2: Tensor<4>,
    pub aspp: Tensor<4>,
    /// `cat[depth logits (D), context (C)]`.
    pub out: Tensor<4>,
}

#[derive(Module, Debug)]
pub struct DepthNet {
    pub reduce_conv: Vec<ConvOrNorm>,
    pub context_conv: Conv2d,
    pub bn: BatchNorm2d,
    pub depth_mlp: Mlp,
    pub depth_se: SeLayer,
    pub context_mlp: Mlp,
    pub context_se: SeLayer,
    pub cost_volumn_net: Vec<ConvOrNorm>,
    pub depth_conv: Vec<DepthConvLayer>,
}

impl DepthNet {
    /// `in_channels = mid_channels = C` (the authors' 4D configs), `depth` bins, `context`
    /// channels, `aspp_mid` channels per ASPP branch.
    pub fn new(c: usize, depth: usize, context: usize, aspp_mid: usize, device: &Device) -> Self {
        let conv_bn = |ci: usize, co: usize, stride: usize| {
            [ConvOrNorm::Conv(Conv2d::new(ci, co, 3, stride, 1, true, device)), ConvOrNorm::Norm(BatchNorm2d::new(co, device))]
        };
        Self {
            reduce_conv: conv_bn(c, c, 1).into(),
            context_conv: Conv2d::new(c, context, 1, 1, 0, true, device),
            bn: BatchNorm2d::new(MLP_INPUT, device),
            depth_mlp: Mlp::new(MLP_INPUT, c, c, device),
            depth_se: SeLayer::new(c, device),
            context_mlp: Mlp::new(MLP_INPUT, c, c, device),
            context_se: SeLayer::new(c, device),
            cost_volumn_net: conv_bn(depth, depth, 2).into_iter().chain(conv_bn(depth, depth, 2)).collect(),
            depth_conv: vec![
                DepthConvLayer::Block(FloatBasicBlock::with_shortcut(c + depth, c, 1, Some(1), device)),
                DepthConvLayer::Block(FloatBasicBlock::with_shortcut(c, c, 1, None, device)),
                DepthConvLayer::Block(FloatBasicBlock::with_shortcut(c, c, 1, None, device)),
                DepthConvLayer::Aspp(Aspp::new(c, aspp_mid, device)),
                DepthConvLayer::Conv(Conv2d::new(c, depth, 1, 1, 0, true, device)),
            ],
        }
    }

    /// `x`: the image neck's output `(B·N, C, fH, fW)`; `mlp_input` `(B·N, 27)`; `cost_volume`
    /// `(B·N, D, 4fH, 4fW)` (no gradient flows into it: the authors compute it under no_grad).
    pub fn forward(&self, x: Tensor<4>, mlp_input: Tensor<2>, cost_volume: Tensor<4>) -> DepthNetOutput {
        let [bn_, k] = mlp_input.dims();
        let m = self.bn.forward(mlp_input.reshape([bn_, k, 1, 1])).reshape([bn_, k]);
        let mut x = x;
        for (i, layer) in self.reduce_conv.iter().enumerate() {
            x = match layer {
                ConvOrNorm::Conv(c) => c.forward(x),
                ConvOrNorm::Norm(n) if i + 1 == self.reduce_conv.len() => relu(n.forward(x)),
                ConvOrNorm::Norm(n) => n.forward(x),
            };
        }
        let reduce = x;
        let gate = |mlp: &Mlp| {
            let z = mlp.forward(m.clone());
            let [n, c] = z.dims();
            z.reshape([n, c, 1, 1])
        };
        let context_se = self.context_se.forward(reduce.clone(), gate(&self.context_mlp));
        let context = self.context_conv.forward(context_se.clone());
        let depth_se = self.depth_se.forward(reduce.clone(), gate(&self.depth_mlp));
        let mut cv = cost_volume.detach();
        for layer in &self.cost_volumn_net {
            cv = match layer {
                ConvOrNorm::Conv(c) => c.forward(cv),
                ConvOrNorm::Norm(n) => n.forward(cv),
            };
        }
        let mut h = Tensor::cat(vec![depth_se.clone(), cv.clone()], 1);
        let (mut after_blocks, mut after_aspp) = (None, None);
        for layer in &self.depth_conv {
            h = match layer {
                DepthConvLayer::Block(b) => b.forward(h),
                DepthConvLayer::Aspp(a) => {
                    after_blocks = Some(h.clone());
                    let y = a.forward(h);
                    after_aspp = Some(y.clone());
                    y
                }
                DepthConvLayer::Conv(c) => c.forward(h),
            };
        }
        let out = Tensor::cat(vec![h, context], 1);
        DepthNetOutput {
            bn: m,
            reduce_conv: reduce.clone(),
            context_se,
            depth_se,
            cost_volume_net: cv,
            depth_conv_2: after_blocks.unwrap_or_else(|| reduce.clone()),
            aspp: after_aspp.unwrap_or(reduce),
            out,
        }
    }
}
