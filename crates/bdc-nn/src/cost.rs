//! Params and OPs, counted by walking the module tree with shapes (no tensors are computed).
//!
//! Two conventions (spec §6, paper §4.1):
//! - **paper**: what mmcv's `get_model_complexity_info` reports for the authors' code: MACs of
//!   modules whose *exact* type is in mmcv's table (`nn.Conv2d` with its bias, BN ×2 per element,
//!   ReLU/PReLU per output element, pools per input element, `nn.Upsample` per output element,
//!   `nn.Linear` = input elements × out features) and the parameters of Conv2d/BN/Linear/PReLU
//!   only. Binary convs (`HardBinaryConv` is a *subclass* of `nn.Conv2d`), `F.interpolate`,
//!   sigmoid, softplus, element-wise ops and loose parameters (LearnableBias, k/b, β) count 0.
//! - **true**: the paper convention's float MACs + binary MACs / 64, and every float parameter
//!   (loose ones included) + binary latent weights / 32 (paper §4.1).
use crate::blocks::BinaryBlock;
use crate::layers::{ActBinarizer, BatchNorm2d, BinaryConv2d, Conv2d, LearnableBias, PRelu, PreSignShift, RPRelu, ReDistribution};
use crate::net::bev_backbone::{BevBackbone, FloatBasicBlock, StageBlock};
use crate::net::bev_neck::{BevNeck, NeckLayer, StepKind};
use crate::net::bevdet_occ::{BevDetOcc, ImgNeck};
use crate::net::binary_fpn::{BinaryCustomFpn, Lateral};
use crate::net::head::{FinalConv, Linear, MlpLayer, OccHead};
use crate::net::lss::LssViewTransformer;
use crate::net::resnet::{ConvOrNorm, ResBlock};
use crate::net::CustomFpn;
use crate::shapes::{PairModule, PairShape};
use crate::spec::{AnyModule, AnyUnit};
use crate::units::bbcu_shapes::{BbcuShape, BbcuShapeModule};
use crate::units::bdc::{BdcUnit, BranchLayer, MainPathLayer, PerChannelWeightBranch};
use crate::units::{BasicUnit, BbcuUnit, BiMattingUnit};
use burn::module::Module;
use serde::Serialize;

pub type Shape = [usize; 4];

fn numel(s: Shape) -> u64 {
    s.iter().map(|&v| v as u64).product()
}

/// Counts of one part of the network.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Counts {
    /// MACs of mmcv-counted float modules.
    pub float_macs: u64,
    /// Parameters of mmcv-counted modules (Conv2d, BN, Linear, PReLU).
    pub counted_params: u64,
    /// Float parameters mmcv does not see (LearnableBias, ReDistribution, β).
    pub loose_params: u64,
    /// MACs of binary convolutions (XNOR/popcount operations when deployed).
    pub binary_macs: u64,
    /// Latent weights of binary convolutions (1 bit each when deployed).
    pub binary_params: u64,
}

impl Counts {
    fn add(&mut self, o: &Counts) {
        self.float_macs += o.float_macs;
        self.counted_params += o.counted_params;
        self.loose_params += o.loose_params;
        self.binary_macs += o.binary_macs;
        self.binary_params += o.binary_params;
    }

    /// Paper convention: (Params in M, OPs in G).
    pub fn paper(&self) -> (f64, f64) {
        (self.counted_params as f64 / 1e6, self.float_macs as f64 / 1e9)
    }

    /// True cost: (float params + binary/32 in M, float MACs + binary/64 in G).
    pub fn true_cost(&self) -> (f64, f64) {
        (
            (self.counted_params + self.loose_params) as f64 / 1e6 + self.binary_params as f64 / 32.0 / 1e6,
            self.float_macs as f64 / 1e9 + self.binary_macs as f64 / 64.0 / 1e9,
        )
    }
}

/// Accumulates counts while walking.
#[derive(Default)]
pub struct Counter {
    pub counts: Counts,
}

impl Counter {
    fn float(&mut self, macs: u64, params: u64) {
        self.counts.float_macs += macs;
        self.counts.counted_params += params;
    }
}

/// Shape propagation and cost of one module (mirrors its `forward`).
pub trait Cost {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape;
}

fn conv_out(x: Shape, co: usize, k: usize, s: usize, p: usize) -> Shape {
    [x[0], co, (x[2] + 2 * p - k) / s + 1, (x[3] + 2 * p - k) / s + 1]
}

impl Cost for Conv2d {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        let [co, cig, k, _] = self.weight.dims();
        // A dilated kernel spans dilation·(k − 1) + 1 pixels (the depth net's ASPP).
        let y = conv_out(x, co, self.dilation * (k - 1) + 1, self.stride, self.padding);
        let positions = (y[0] * y[2] * y[3]) as u64;
        let bias = self.bias.is_some() as u64 * co as u64;
        c.float((k * k * cig * co) as u64 * positions + bias * positions, (co * cig * k * k) as u64 + bias);
        y
    }
}

impl Cost for BinaryConv2d {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        let [co, cig, k, _] = self.weight.dims();
        let y = conv_out(x, co, k, self.stride, self.padding);
        c.counts.binary_macs += (k * k * cig * co) as u64 * (y[0] * y[2] * y[3]) as u64;
        c.counts.binary_params += (co * cig * k * k) as u64;
        y
    }
}

impl Cost for BatchNorm2d {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        c.float(2 * numel(x), 2 * x[1] as u64);
        x
    }
}

impl Cost for PRelu {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        c.float(numel(x), self.weight.dims()[0] as u64);
        x
    }
}

impl Cost for LearnableBias {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        c.counts.loose_params += x[1] as u64;
        x
    }
}

impl Cost for ReDistribution {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        c.counts.loose_params += 2 * x[1] as u64;
        x
    }
}

impl Cost for PreSignShift {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        match self {
            PreSignShift::ReDistribution(m) => m.cost(x, c),
            PreSignShift::LearnableBias(m) => m.cost(x, c),
        }
    }
}

impl Cost for ActBinarizer {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        c.counts.loose_params += self.beta.is_some() as u64;
        x
    }
}

impl Cost for RPRelu {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        let x = self.pr_bias0.cost(x, c);
        let x = self.pr_prelu.cost(x, c);
        self.pr_bias1.cost(x, c)
    }
}

fn relu(x: Shape, c: &mut Counter) -> Shape {
    c.float(numel(x), 0);
    x
}

/// `nn.AvgPool2d(2, 2)` / `nn.MaxPool2d` / adaptive pools: input elements.
fn pool(x: Shape, c: &mut Counter, out: Shape) -> Shape {
    c.float(numel(x), 0);
    out
}

fn half(x: Shape) -> Shape {
    [x[0], x[1], x[2] / 2, x[3] / 2]
}

fn with_channels(x: Shape, ch: usize) -> Shape {
    [x[0], ch, x[2], x[3]]
}

impl Cost for BdcUnit {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        if self.stride == 2 {
            pool(x, c, half(x));
        }
        let mut h = self.binary_activation.cost(self.move0.cost(x, c), c);
        for layer in &self.binary_conv_relu {
            h = match layer {
                MainPathLayer::Conv(m) => m.cost(h, c),
                MainPathLayer::Norm(Some(m)) => m.cost(h, c),
                MainPathLayer::Norm(None) => h,
                MainPathLayer::Act(m) => m.cost(h, c),
            };
        }
        if let Some(b) = &self.se_block {
            b.cost(h, c);
        }
        if let Some(bn) = &self.bn_fp {
            bn.cost(h, c);
        }
        h
    }
}

impl Cost for PerChannelWeightBranch {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        let mut z = pool(x, c, [x[0], x[1], 1, 1]);
        for layer in &self.fc {
            z = match layer {
                BranchLayer::Conv(m) => m.cost(z, c),
                BranchLayer::Act(m) => m.cost(z, c),
            };
        }
        x
    }
}

impl Cost for BasicUnit {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        if self.stride == 2 {
            pool(x, c, half(x));
        }
        let h = self.binary_conv.cost(self.binary_activation.cost(self.move0.cost(x, c), c), c);
        let h = match &self.batch_norm {
            Some(bn) => bn.cost(h, c),
            None => h,
        };
        self.relu.cost(h, c)
    }
}

impl Cost for BbcuUnit {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        if self.stride == 2 {
            pool(x, c, half(x));
        }
        let h = self.binary_conv.cost(self.binary_activation.cost(self.move0.cost(x, c), c), c);
        self.relu.cost(h, c)
    }
}

impl Cost for BiMattingUnit {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        let h = self.binary_3x3.cost(self.binary_activation.cost(self.move11.cost(x, c), c), c);
        let h = self.bn1.cost(h, c);
        if self.stride == 2 {
            pool(x, c, h);
        }
        let h = self.move13.cost(self.prelu1.cost(self.move12.cost(h, c), c), c);
        let s = self.move21.cost(h, c);
        let mut out = with_channels(h, self.out_channels);
        let convs = [&self.binary_pw, &self.binary_pw_down1, &self.binary_pw_down2, &self.binary_pw_down3, &self.binary_pw_down4];
        let bns = [&self.bn2, &self.bn2_1, &self.bn2_2, &self.bn2_3, &self.bn2_4];
        for (conv, bn) in convs.iter().zip(bns.iter()) {
            if let (Some(conv), Some(bn)) = (conv, bn) {
                let y = conv.cost(s, c);
                bn.cost(y, c);
                out = with_channels(h, self.out_channels);
            }
        }
        self.move23.cost(self.prelu2.cost(self.move22.cost(out, c), c), c)
    }
}

impl<U: Module + Cost> Cost for PairModule<U> {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        match self.shape {
            PairShape::Down | PairShape::DownConstant => {
                let y = pool(x, c, half(x));
                let a = self.biconv_1.cost(y, c);
                self.biconv_2.cost(y, c);
                if self.shape == PairShape::Down {
                    with_channels(a, 2 * a[1])
                } else {
                    a
                }
            }
            PairShape::Up => {
                // F.interpolate: not an mmcv module, not counted.
                let u = [x[0], x[1] / 2, 2 * x[2], 2 * x[3]];
                let a = self.biconv_1.cost(u, c);
                self.biconv_2.cost(u, c);
                with_channels(a, 2 * a[1])
            }
            PairShape::FusionDecrease => {
                let h = with_channels(x, x[1] / 2);
                let a = self.biconv_1.cost(h, c);
                self.biconv_2.cost(h, c);
                a
            }
            PairShape::FusionIncrease => {
                let a = self.biconv_1.cost(x, c);
                self.biconv_2.cost(x, c);
                with_channels(a, 2 * a[1])
            }
        }
    }
}

impl Cost for BbcuShapeModule {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        let x = match self.shape {
            BbcuShape::Down => pool(x, c, half(x)),
            BbcuShape::Up => [x[0], x[1], 2 * x[2], 2 * x[3]],
            _ => x,
        };
        let h = self.binary_activation.cost(self.move0.cost(x, c), c);
        let conv = self.binary_3x3.as_ref().or(self.binary_1x1.as_ref()).expect("one conv");
        self.relu.cost(conv.cost(h, c), c)
    }
}

impl Cost for AnyUnit {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        match self {
            AnyUnit::Bdc(m) => m.cost(x, c),
            AnyUnit::Basic(m) => m.cost(x, c),
            AnyUnit::Bbcu(m) => m.cost(x, c),
            AnyUnit::BiMatting(m) => m.cost(x, c),
            AnyUnit::BdcPair(m) => m.cost(x, c),
            AnyUnit::BasicPair(m) => m.cost(x, c),
            AnyUnit::BbcuShape(m) => m.cost(x, c),
            AnyUnit::BiMattingPair(m) => m.cost(x, c),
        }
    }
}

impl<C1: Module + Cost, C2: Module + Cost, D: Module + Cost> Cost for BinaryBlock<C1, C2, D> {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        if let Some(d) = &self.downsample {
            d.cost(x, c);
        }
        let y = self.conv2.cost(self.conv1.cost(x, c), c);
        self.relu.cost(y, c)
    }
}

impl Cost for AnyModule {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        match self {
            AnyModule::Unit(u) => u.cost(x, c),
            AnyModule::Block(b) => b.cost(x, c),
        }
    }
}

impl Cost for ResBlock {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        if let Some(ds) = &self.downsample {
            ds.iter().fold(x, |h, l| match l {
                ConvOrNorm::Conv(m) => m.cost(h, c),
                ConvOrNorm::Norm(m) => m.cost(h, c),
            });
        }
        let h = relu(self.bn1.cost(self.conv1.cost(x, c), c), c);
        let mut h = self.bn2.cost(self.conv2.cost(h, c), c);
        if let (Some(c3), Some(b3)) = (&self.conv3, &self.bn3) {
            h = b3.cost(c3.cost(relu(h, c), c), c);
        }
        relu(h, c)
    }
}

/// The float stem's cost: 7×7/2 conv, BN, ReLU, 3×3/2 max-pool.
fn stem_cost(conv1: &Conv2d, bn1: &BatchNorm2d, x: Shape, c: &mut Counter) -> Shape {
    let h = relu(bn1.cost(conv1.cost(x, c), c), c);
    pool(h, c, [h[0], h[1], (h[2] + 2 - 3) / 2 + 1, (h[3] + 2 - 3) / 2 + 1])
}

fn stages_cost<B: Cost>(stages: [&Vec<B>; 4], out_indices: &[usize], mut h: Shape, c: &mut Counter) -> Vec<Shape> {
    let mut outs = Vec::new();
    for (k, stage) in stages.iter().enumerate() {
        h = stage.iter().fold(h, |h, b| b.cost(h, c));
        if out_indices.contains(&k) {
            outs.push(h);
        }
        if out_indices.iter().all(|&i| i <= k) {
            break;
        }
    }
    outs
}

impl<B: Module + Cost> crate::net::resnet::ResNetLayout<B> {
    /// The stem and the stages up to the last of `indices`.
    pub fn cost_stages(&self, x: Shape, indices: &[usize], c: &mut Counter) -> Vec<Shape> {
        let h = stem_cost(&self.conv1, &self.bn1, x, c);
        stages_cost([&self.layer1, &self.layer2, &self.layer3, &self.layer4], indices, h, c)
    }

    /// Shapes of the returned stages.
    pub fn cost(&self, x: Shape, c: &mut Counter) -> Vec<Shape> {
        let h = stem_cost(&self.conv1, &self.bn1, x, c);
        stages_cost([&self.layer1, &self.layer2, &self.layer3, &self.layer4], &self.out_indices, h, c)
    }
}

impl CustomFpn {
    pub fn cost(&self, feats: &[Shape], c: &mut Counter) -> Shape {
        let outs: Vec<Shape> = self.lateral_convs.iter().zip(feats).map(|(l, &f)| l.conv.cost(f, c)).collect();
        self.fpn_convs[0].conv.cost(outs[0], c)
    }
}

impl BinaryCustomFpn {
    pub fn cost(&self, feats: &[Shape], c: &mut Counter) -> Shape {
        let mut fine = feats[0];
        for (i, (l, &f)) in self.lateral_convs.iter().zip(feats).enumerate() {
            let steps: Vec<&Option<AnyUnit>> = match l {
                Lateral::Level0(l) => vec![&l.l_conv_0_0, &l.l_conv_0_1, &l.l_conv_0_2, &l.l_conv_0_3, &l.l_conv_0_4],
                Lateral::Level1(l) => vec![&l.l_conv_1_0, &l.l_conv_1_1, &l.l_conv_1_2, &l.l_conv_1_3, &l.l_conv_1_4],
            };
            let out = steps.into_iter().flatten().fold(f, |h, s| s.cost(h, c));
            if i == 0 {
                fine = out;
            }
        }
        self.fpn_convs[0].cost(fine, c)
    }
}

impl Cost for FloatBasicBlock {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        if let Some(d) = &self.downsample {
            d.cost(x, c);
        }
        let h = relu(self.bn1.cost(self.conv1.cost(x, c), c), c);
        relu(self.bn2.cost(self.conv2.cost(h, c), c), c)
    }
}

impl BevBackbone {
    pub fn cost(&self, x: Shape, c: &mut Counter) -> Vec<Shape> {
        let mut outs = Vec::new();
        let mut h = x;
        for stage in &self.layers {
            for b in stage {
                h = match b {
                    StageBlock::Float(m) => m.cost(h, c),
                    StageBlock::Binary(m) => m.cost(h, c),
                };
            }
            outs.push(h);
        }
        outs
    }
}

impl Cost for NeckLayer {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        match self {
            NeckLayer::Conv(m) => m.cost(x, c),
            NeckLayer::Norm(m) => m.cost(x, c),
            NeckLayer::Unit(m) => m.cost(x, c),
            NeckLayer::Step(s) => match s.kind {
                StepKind::Relu => relu(x, c),
                StepKind::Softplus => x,
                // mmcv counts AdaptiveAvgPool2d by its input elements.
                StepKind::GlobalAvgPool => {
                    c.float(numel(x), 0);
                    [x[0], x[1], 1, 1]
                }
                StepKind::Upsample2 => {
                    // nn.Upsample: output elements.
                    let y = [x[0], x[1], 2 * x[2], 2 * x[3]];
                    c.float(numel(y), 0);
                    y
                }
            },
        }
    }
}

impl BevNeck {
    pub fn cost(&self, first: Shape, deepest: Shape, c: &mut Counter) -> Shape {
        let up = if self.up.is_empty() {
            let y = [deepest[0], deepest[1], 4 * deepest[2], 4 * deepest[3]];
            c.float(numel(y), 0); // nn.Upsample(scale_factor=4)
            y
        } else {
            self.up.iter().fold(deepest, |h, u| u.cost(h, c))
        };
        let x = with_channels(first, first[1] + up[1]);
        let h = self.conv.iter().fold(x, |h, l| l.cost(h, c));
        self.up2.iter().fold(h, |h, l| l.cost(h, c))
    }
}

impl Cost for Linear {
    /// `x` as `[rows, in, 1, 1]`.
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        let [o, i] = self.weight.dims();
        c.float(x[0] as u64 * i as u64 * o as u64, (o * i + o) as u64);
        [x[0], o, 1, 1]
    }
}

impl OccHead {
    pub fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        let f = match &self.final_conv {
            FinalConv::Float(m) => relu(m.conv.cost(x, c), c),
            FinalConv::Binary(u) => u.cost(x, c),
        };
        let mut h = [f[0] * f[2] * f[3], f[1], 1, 1];
        for layer in &self.predicter {
            if let MlpLayer::Linear(l) = layer {
                h = l.cost(h, c);
            }
        }
        h
    }
}

impl LssViewTransformer {
    pub fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        self.depth_net.cost(x, c);
        let [dx, dy, dz] = self.grid_size;
        [1, self.out_channels * dz, dy, dx]
    }
}

impl Cost for crate::net::depthnet::DepthNet {
    /// `x`: the image neck's output `[cameras, C, fH, fW]`; the cost volume is
    /// `[cameras, D, 4fH, 4fW]` and the camera vector `[cameras, 27]`. sigmoid and the gates'
    /// products are not mmcv modules (0).
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        use crate::net::depthnet::{DepthConvLayer, PoolLayer, MLP_INPUT};
        let cams = x[0];
        self.bn.cost([cams, MLP_INPUT, 1, 1], c);
        let mut h = x;
        for layer in &self.reduce_conv {
            h = match layer {
                ConvOrNorm::Conv(m) => m.cost(h, c),
                ConvOrNorm::Norm(m) => relu(m.cost(h, c), c),
            };
        }
        for (mlp, se) in [(&self.context_mlp, &self.context_se), (&self.depth_mlp, &self.depth_se)] {
            let z = relu(mlp.fc1.cost([cams, MLP_INPUT, 1, 1], c), c);
            let z = mlp.fc2.cost(z, c);
            let z = relu(se.conv_reduce.cost(z, c), c);
            se.conv_expand.cost(z, c);
        }
        let context = self.context_conv.cost(h, c);
        let d = self
            .cost_volumn_net
            .iter()
            .find_map(|l| if let ConvOrNorm::Conv(m) = l { Some(m.weight.dims()[1]) } else { None })
            .unwrap_or(0);
        let mut cv = [cams, d, 4 * x[2], 4 * x[3]];
        for layer in &self.cost_volumn_net {
            cv = match layer {
                ConvOrNorm::Conv(m) => m.cost(cv, c),
                ConvOrNorm::Norm(m) => m.cost(cv, c),
            };
        }
        let mut y = with_channels(h, h[1] + cv[1]);
        for layer in &self.depth_conv {
            y = match layer {
                DepthConvLayer::Block(b) => {
                    if let Some(ds) = &b.downsample {
                        ds.cost(y, c);
                    }
                    let t = relu(b.bn1.cost(b.conv1.cost(y, c), c), c);
                    relu(b.bn2.cost(b.conv2.cost(t, c), c), c)
                }
                DepthConvLayer::Aspp(a) => {
                    let mut mid = 0;
                    for br in [&a.aspp1, &a.aspp2, &a.aspp3, &a.aspp4] {
                        let o = relu(br.bn.cost(br.atrous_conv.cost(y, c), c), c);
                        mid += o[1];
                    }
                    let mut g = y;
                    for l in &a.global_avg_pool {
                        g = match l {
                            PoolLayer::Step(s) if s.kind == StepKind::GlobalAvgPool => pool(g, c, [g[0], g[1], 1, 1]),
                            PoolLayer::Step(_) => relu(g, c),
                            PoolLayer::Conv(m) => m.cost(g, c),
                            PoolLayer::Norm(m) => m.cost(g, c),
                        };
                    }
                    mid += g[1];
                    relu(a.bn1.cost(a.conv1.cost(with_channels(y, mid), c), c), c)
                }
                DepthConvLayer::Conv(m) => m.cost(y, c),
            };
        }
        with_channels(y, y[1] + context[1])
    }
}

/// The 4D model's counts (issue 12: the paper never reported them, mmcv's counter refuses
/// stereo configs). Parts marked "per frame" run once per frame: the authors' forward of one
/// sample runs them for the key and the previous frame, plus the stem and `layer1` of the
/// extra stereo reference; a video stream with the previous frame cached runs them once.
pub fn network_cost_4d(net: &crate::net::BevStereo4DOcc, cameras: usize) -> NetworkCost {
    use crate::net::resnet::ImgBackbone;
    let [h, w] = net.lss.input_size;
    let mut parts = Vec::new();
    let mut part = |name: &str, f: &mut dyn FnMut(&mut Counter)| {
        let mut c = Counter::default();
        f(&mut c);
        parts.push((name.to_string(), c.counts));
    };
    let mut feats = Vec::new();
    let x = [cameras, 3, h, w];
    part("image backbone (per frame)", &mut |c| {
        feats = match &net.img_backbone {
            ImgBackbone::Float(r) => r.cost(x, c),
            ImgBackbone::Binary(r) => r.cost(x, c),
        }
    });
    part("stereo reference: stem + layer1 (per sample)", &mut |c| {
        match &net.img_backbone {
            ImgBackbone::Float(r) => r.cost_stages(x, &[0], c),
            ImgBackbone::Binary(r) => r.cost_stages(x, &[0], c),
        };
    });
    let mut neck = [0; 4];
    part("image neck (per frame)", &mut |c| {
        neck = match &net.img_neck {
            ImgNeck::Float(n) => n.cost(&feats[1..], c),
            ImgNeck::Binary(n) => n.cost(&feats[1..], c),
        }
    });
    part("depth net (per frame)", &mut |c| {
        net.img_view_transformer.depth_net.cost(neck, c);
    });
    let [dx, dy, dz] = net.lss.grid.size();
    let bev = [1, net.lss.out_channels * dz, dy, dx];
    let mut pre = [0; 4];
    part("pre_process net (per frame)", &mut |c| pre = net.pre_process_net.cost(bev, c)[0]);
    let mut stages = Vec::new();
    part("BEV backbone", &mut |c| stages = net.img_bev_encoder_backbone.cost(with_channels(pre, 2 * pre[1]), c));
    let mut bev_neck = [0; 4];
    part("BEV neck", &mut |c| bev_neck = net.img_bev_encoder_neck.cost(stages[0], stages[stages.len() - 1], c));
    part("occupancy head", &mut |c| {
        net.occ_head.cost(bev_neck, c);
    });
    NetworkCost { parts }
}

impl NetworkCost {
    /// The 4D totals: one sample as the authors run it (two frames through the per-frame
    /// parts, the stereo reference once, the BEV parts once), and one streaming step (one new
    /// frame, the previous frame's stereo feature and BEV cached). Parameters count once:
    /// both frames share the weights, and the stereo reference's stem and `layer1` are the
    /// image backbone's own.
    pub fn totals_4d(&self) -> (Counts, Counts) {
        let (mut sample, mut step) = (Counts::default(), Counts::default());
        for (name, c) in &self.parts {
            let (sample_runs, step_runs, own_params) = if name.ends_with("(per frame)") {
                (2, 1, true)
            } else if name.ends_with("(per sample)") {
                (1, 0, false)
            } else {
                (1, 1, true)
            };
            for (total, runs) in [(&mut sample, sample_runs), (&mut step, step_runs)] {
                total.float_macs += runs * c.float_macs;
                total.binary_macs += runs * c.binary_macs;
                if own_params {
                    total.counted_params += c.counted_params;
                    total.loose_params += c.loose_params;
                    total.binary_params += c.binary_params;
                }
            }
        }
        (sample, step)
    }
}

/// Counts per part of the network, in the order of the paper's appendix table.
#[derive(Debug, Clone, Default, Serialize)]
pub struct NetworkCost {
    pub parts: Vec<(String, Counts)>,
}

impl NetworkCost {
    pub fn total(&self) -> Counts {
        let mut t = Counts::default();
        for (_, p) in &self.parts {
            t.add(p);
        }
        t
    }
}

/// Counts the network for one sample of `cameras` images of its configured size.
pub fn network_cost(net: &BevDetOcc, cameras: usize) -> NetworkCost {
    let mut parts = Vec::new();
    let encoder = Encoder {
        img_backbone: &net.img_backbone,
        img_neck: &net.img_neck,
        view_transformer: &net.img_view_transformer,
        bev_backbone: &net.img_bev_encoder_backbone,
        bev_neck: &net.img_bev_encoder_neck,
    };
    let bev_neck = encoder.cost(net.lss.input_size, cameras, &mut parts);
    let mut c = Counter::default();
    net.occ_head.cost(bev_neck, &mut c);
    parts.push(("occupancy head".to_string(), c.counts));
    NetworkCost { parts }
}

/// The parts every single-frame network shares, image backbone to BEV neck.
struct Encoder<'a> {
    img_backbone: &'a crate::net::resnet::ImgBackbone,
    img_neck: &'a ImgNeck,
    view_transformer: &'a LssViewTransformer,
    bev_backbone: &'a BevBackbone,
    bev_neck: &'a BevNeck,
}

/// The image backbone, image neck and view transformer of a single-frame network: one entry
/// per part; the BEV feature's shape `(1, Dz·C, Dy, Dx)`.
fn image_to_bev_cost(
    img_backbone: &crate::net::resnet::ImgBackbone,
    img_neck: &ImgNeck,
    view_transformer: &LssViewTransformer,
    [h, w]: [usize; 2],
    cameras: usize,
    parts: &mut Vec<(String, Counts)>,
) -> Shape {
    let mut part = |name: &str, f: &mut dyn FnMut(&mut Counter)| {
        let mut c = Counter::default();
        f(&mut c);
        parts.push((name.to_string(), c.counts));
    };
    let mut feats = Vec::new();
    part("image backbone", &mut |c| {
        feats = match img_backbone {
            crate::net::resnet::ImgBackbone::Float(r) => r.cost([cameras, 3, h, w], c),
            crate::net::resnet::ImgBackbone::Binary(r) => r.cost([cameras, 3, h, w], c),
        }
    });
    let mut neck = [0; 4];
    part("image neck", &mut |c| {
        neck = match img_neck {
            ImgNeck::Float(n) => n.cost(&feats, c),
            ImgNeck::Binary(n) => n.cost(&feats, c),
        }
    });
    let mut bev = [0; 4];
    part("view transformer", &mut |c| bev = view_transformer.cost(neck, c));
    bev
}

impl Encoder<'_> {
    /// Pushes one entry per part and returns the BEV neck's output shape.
    fn cost(&self, size: [usize; 2], cameras: usize, parts: &mut Vec<(String, Counts)>) -> Shape {
        let bev = image_to_bev_cost(self.img_backbone, self.img_neck, self.view_transformer, size, cameras, parts);
        let mut part = |name: &str, f: &mut dyn FnMut(&mut Counter)| {
            let mut c = Counter::default();
            f(&mut c);
            parts.push((name.to_string(), c.counts));
        };
        let mut stages = Vec::new();
        part("BEV backbone", &mut |c| stages = self.bev_backbone.cost(bev, c));
        let mut bev_neck = [0; 4];
        part("BEV neck", &mut |c| bev_neck = self.bev_neck.cost(stages[0], stages[stages.len() - 1], c));
        bev_neck
    }
}

impl Cost for crate::net::center_head::ConvBnRelu {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        let y = self.bn.cost(self.conv.cost(x, c), c);
        relu(y, c)
    }
}

impl Cost for crate::net::center_head::HeadLayer {
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        use crate::net::center_head::HeadLayer;
        match self {
            HeadLayer::Float(m) => m.cost(x, c),
            HeadLayer::Unit(u) => u.cost(x, c),
            HeadLayer::Out(m) => m.cost(x, c),
        }
    }
}

impl Cost for crate::net::center_head::CenterHead {
    /// The shared conv once, then every output of every task from its output.
    fn cost(&self, x: Shape, c: &mut Counter) -> Shape {
        use crate::net::center_head::SharedConv;
        let s = match &self.shared_conv {
            SharedConv::Float(m) => m.cost(x, c),
            SharedConv::Binary(b) => b.shared_conv_1.cost(b.shared_conv_0.cost(x, c), c),
        };
        for t in &self.task_heads {
            for (_, layers) in t.named() {
                layers.iter().fold(s, |h, l| l.cost(h, c));
            }
        }
        s
    }
}

/// The detector's counts for one sample of `cameras` images, in the parts of
/// [`network_cost`] with the detection head last.
pub fn detector_cost(net: &crate::net::BevDet, cameras: usize) -> NetworkCost {
    let mut parts = Vec::new();
    let encoder = Encoder {
        img_backbone: &net.img_backbone,
        img_neck: &net.img_neck,
        view_transformer: &net.img_view_transformer,
        bev_backbone: &net.img_bev_encoder_backbone,
        bev_neck: &net.img_bev_encoder_neck,
    };
    let bev_neck = encoder.cost(net.lss.input_size, cameras, &mut parts);
    let mut c = Counter::default();
    net.pts_bbox_head.cost(bev_neck, &mut c);
    parts.push(("detection head".to_string(), c.counts));
    NetworkCost { parts }
}

/// A voxel feature's shape `(B, C, D, H, W)`.
type Shape5 = [usize; 5];

fn numel5(s: Shape5) -> u64 {
    s.iter().map(|&v| v as u64).product()
}

/// `nn.Conv3d` in mmcv's convention (MACs and bias adds per output position).
fn conv3d_cost(conv: &crate::layers::conv3d::Conv3d, x: Shape5, c: &mut Counter) -> Shape5 {
    let [co, ci, k, _, _] = conv.weight.dims();
    let o = |n: usize| (n + 2 * conv.padding - k) / conv.stride + 1;
    let y = [x[0], co, o(x[2]), o(x[3]), o(x[4])];
    let positions = (y[0] * y[2] * y[3] * y[4]) as u64;
    let bias = conv.bias.is_some() as u64 * co as u64;
    c.float((k * k * k * ci * co) as u64 * positions + bias * positions, (co * ci * k * k * k) as u64 + bias);
    y
}

/// `ConvModule(Conv3d, BN3d)`: the conv, then BN (2 per element, 2 parameters per channel).
fn conv3d_bn_cost(m: &crate::net::bevdet_occ3d::Conv3dBn, x: Shape5, c: &mut Counter) -> Shape5 {
    let y = conv3d_cost(&m.conv, x, c);
    c.float(2 * numel5(y), 2 * y[1] as u64);
    y
}

fn relu5(x: Shape5, c: &mut Counter) -> Shape5 {
    c.float(numel5(x), 0);
    x
}

/// BEVDet-Occ's counts (Table 1's other float row): the image parts as the other networks
/// count them, the view transform into `(1, C, Dz, Dy, Dx)`, then `CustomResNet3D`, `LSSFPN3D`
/// (its two `nn.Upsample` counted per output element, as mmcv does) and `BEVOCCHead3D`.
pub fn voxel_cost(net: &crate::net::BevDetOcc3D, cameras: usize) -> NetworkCost {
    let mut parts = Vec::new();
    image_to_bev_cost(&net.img_backbone, &net.img_neck, &net.img_view_transformer, net.lss.input_size, cameras, &mut parts);
    let [dx, dy, dz] = net.img_view_transformer.grid_size;
    let x = [1, net.img_view_transformer.out_channels, dz, dy, dx];
    let mut c = Counter::default();
    let mut h = x;
    let mut stages = Vec::new();
    for stage in &net.img_bev_encoder_backbone.layers {
        for b in stage {
            if let Some(d) = &b.downsample {
                conv3d_bn_cost(d, h, &mut c);
            }
            let t = relu5(conv3d_bn_cost(&b.conv1, h, &mut c), &mut c);
            h = relu5(conv3d_bn_cost(&b.conv2, t, &mut c), &mut c);
        }
        stages.push(h);
    }
    parts.push(("BEV backbone (3D)".to_string(), c.counts));
    let mut c = Counter::default();
    let first = stages[0];
    // Upsampled to the first stage's voxels: output elements each.
    let up: usize = stages[1..].iter().map(|s| s[1]).sum();
    c.float(up as u64 * (first[2] * first[3] * first[4]) as u64, 0);
    let cat = [1, first[1] + up, first[2], first[3], first[4]];
    let neck = relu5(conv3d_bn_cost(&net.img_bev_encoder_neck.conv, cat, &mut c), &mut c);
    parts.push(("BEV neck (3D)".to_string(), c.counts));
    let mut c = Counter::default();
    let f = relu5(conv3d_cost(&net.occ_head.final_conv.conv, neck, &mut c), &mut c);
    let mut rows = [f[2] * f[3] * f[4], f[1], 1, 1];
    for l in &net.occ_head.predicter {
        if let MlpLayer::Linear(lin) = l {
            rows = lin.cost(rows, &mut c);
        }
    }
    parts.push(("occupancy head (3D)".to_string(), c.counts));
    NetworkCost { parts }
}
