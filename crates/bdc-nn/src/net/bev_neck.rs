//! The BEV encoder neck (spec §3.3). Float `FPN_LSS`: the deepest stage bilinearly ×4
//! (align_corners = True), concatenated after the first, two 3×3 conv+BN+ReLU, then ×2
//! (align_corners = True), 3×3 conv+BN+ReLU and a biased 1×1. Binary `Binary_FPN_LSS_<f>_Up`:
//! two `_Up` (×2 each, align_corners = False) for the deep stage, the concat, a float 3×3 + BN +
//! ReLU then a unit; then `_Up`, a channel reduction and a unit (built with `kernel_size=1`).
use super::family::BinaryRecipe;
use crate::error::{NnError, Result};
use crate::layers::{BatchNorm2d, Conv2d};
use crate::spec::AnyUnit;
use crate::units::Forward;
use burn::module::Module;
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// A parameter-free step inside a `Sequential` (ReLU, Upsample): it takes an index, no keys.
#[derive(Module, Debug)]
pub struct Step {
    #[module(skip)]
    pub kind: StepKind,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepKind {
    Relu,
    /// Bilinear ×2, align_corners = True.
    Upsample2,
    /// PyTorch `Softplus` (β = 1, linear above 20).
    Softplus,
    /// `AdaptiveAvgPool2d(1)` (the depth net's ASPP image-pooling branch).
    GlobalAvgPool,
}

#[derive(Module, Debug)]
pub enum NeckLayer {
    Conv(Conv2d),
    Norm(BatchNorm2d),
    Step(Step),
    Unit(AnyUnit),
}

impl Forward for NeckLayer {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            NeckLayer::Conv(c) => c.forward(x),
            NeckLayer::Norm(n) => n.forward(x),
            NeckLayer::Unit(u) => u.forward(x),
            NeckLayer::Step(s) => match s.kind {
                StepKind::Relu => relu(x),
                StepKind::Softplus => burn::tensor::activation::softplus(x, 1.0),
                StepKind::GlobalAvgPool => crate::layers::ops::global_avg_pool(x),
                StepKind::Upsample2 => {
                    let [_, _, h, w] = x.dims();
                    crate::layers::ops::resize_bilinear(x, [2 * h, 2 * w], true)
                }
            },
        }
    }
}

fn run(layers: &[NeckLayer], x: Tensor<4>) -> Tensor<4> {
    layers.iter().fold(x, |h, l| l.forward(h))
}

#[derive(Debug, Clone, PartialEq)]
pub struct BevNeckConfig {
    /// Channels after the concat (first stage + deepest stage).
    pub in_channels: usize,
    pub out_channels: usize,
    /// Channels of the deepest stage (`int(in_channels·0.8)` in the binary neck).
    pub in_channels_up: usize,
}

#[derive(Module, Debug)]
pub struct BevNeck {
    /// Binary: two `_Up`. Float: empty (the ×4 upsample has no parameters).
    pub up: Vec<AnyUnit>,
    pub conv: Vec<NeckLayer>,
    pub up2: Vec<NeckLayer>,
}

impl BevNeck {
    pub fn new(config: &BevNeckConfig, recipe: Option<&BinaryRecipe>, device: &Device) -> Result<Self> {
        let (ci, co) = (config.in_channels, config.out_channels);
        let mid = co * 2;
        let relu_step = || NeckLayer::Step(Step { kind: StepKind::Relu });
        Ok(match recipe {
            None => Self {
                up: Vec::new(),
                conv: vec![
                    NeckLayer::Conv(Conv2d::new(ci, mid, 3, 1, 1, false, device)),
                    NeckLayer::Norm(BatchNorm2d::new(mid, device)),
                    relu_step(),
                    NeckLayer::Conv(Conv2d::new(mid, mid, 3, 1, 1, false, device)),
                    NeckLayer::Norm(BatchNorm2d::new(mid, device)),
                    relu_step(),
                ],
                up2: vec![
                    NeckLayer::Step(Step { kind: StepKind::Upsample2 }),
                    NeckLayer::Conv(Conv2d::new(mid, co, 3, 1, 1, false, device)),
                    NeckLayer::Norm(BatchNorm2d::new(co, device)),
                    relu_step(),
                    NeckLayer::Conv(Conv2d::new(co, co, 1, 1, 0, true, device)),
                ],
            },
            Some(r) if r.interpolating_neck() => Self {
                // `Binary_FPN_LSS_ReActNet` / `_BiMatting_Up`: nn.Upsample like the float neck.
                up: Vec::new(),
                conv: vec![
                    NeckLayer::Conv(Conv2d::new(ci, mid, 3, 1, 1, false, device)),
                    NeckLayer::Norm(BatchNorm2d::new(mid, device)),
                    relu_step(),
                    NeckLayer::Unit(r.unit_norm(mid, mid, 1, 3, true, device)?),
                ],
                up2: vec![
                    NeckLayer::Step(Step { kind: StepKind::Upsample2 }),
                    NeckLayer::Unit(r.unit_norm(mid, co, 1, 3, true, device)?),
                    NeckLayer::Unit(r.unit_norm(co, co, 1, 1, false, device)?),
                ],
            },
            Some(r) => {
                let up_c = config.in_channels_up;
                if up_c >= ci {
                    return Err(NnError::Config(format!("binary BEV neck: in_channels_up {up_c} must be below in_channels {ci}")));
                }
                Self {
                    up: vec![r.up(up_c, device)?, r.up(up_c, device)?],
                    conv: vec![
                        NeckLayer::Conv(Conv2d::new(ci, mid, 3, 1, 1, false, device)),
                        NeckLayer::Norm(BatchNorm2d::new(mid, device)),
                        relu_step(),
                        NeckLayer::Unit(r.unit(mid, mid, 1, 3, device)?),
                    ],
                    up2: vec![
                        NeckLayer::Unit(r.up(mid, device)?),
                        NeckLayer::Unit(r.reduction(mid, co, device)?),
                        NeckLayer::Unit(r.unit(co, co, 1, 1, device)?),
                    ],
                }
            }
        })
    }

    /// `first` = stage 0 output, `deepest` = last stage output.
    pub fn forward(&self, first: Tensor<4>, deepest: Tensor<4>) -> Tensor<4> {
        let up = if self.up.is_empty() {
            let [_, _, h, w] = deepest.dims();
            crate::layers::ops::resize_bilinear(deepest, [4 * h, 4 * w], true)
        } else {
            self.up.iter().fold(deepest, |h, u| u.forward(h))
        };
        let x = Tensor::cat(vec![first, up], 1);
        run(&self.up2, run(&self.conv, x))
    }
}
