//! BEVDet's detection head (paper Table 3; docs/bdc-det-spec.md §1.3, §1.8, §2): CenterPoint's
//! `CenterHead` with one task of ten classes. A shared conv (float: `ConvModule` 3×3 + BN + ReLU
//! to `share_conv_channel`; binarized `BEV_CenterHead<Family>`: two channel-halving stages
//! `shared_conv_0`, `shared_conv_1`, each the family's `_Fusion_Decrease` or, for ReActNet and
//! BiMatting, one halving unit), then per output (`reg` 2, `height` 1, `dim` 3, `rot` 2, `vel` 2,
//! `heatmap` = classes) a `Sequential` of a `ConvModule` 3×3 + BN + ReLU (binarized: one unit,
//! which replaces the whole `ConvModule`) and a float 3×3 conv with bias; the last conv stays
//! full precision in every variant. Keys: `shared_conv.conv.weight` / `shared_conv.bn.*` or
//! `shared_conv.shared_conv_{0,1}.*`, `task_heads.0.<name>.0.*`, `task_heads.0.<name>.1.{weight,bias}`.
use super::family::BinaryRecipe;
use crate::error::{NnError, Result};
use crate::layers::{BatchNorm2d, Conv2d};
use crate::spec::AnyUnit;
use crate::units::Forward;
use burn::module::{Module, Param};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// mmcv's `ConvModule(conv, BN, ReLU)` with `bias='auto'` (no conv bias under a norm).
#[derive(Module, Debug)]
pub struct ConvBnRelu {
    pub conv: Conv2d,
    pub bn: BatchNorm2d,
}

impl ConvBnRelu {
    pub fn new(ci: usize, co: usize, device: &Device) -> Self {
        Self { conv: Conv2d::new(ci, co, 3, 1, 1, false, device), bn: BatchNorm2d::new(co, device) }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(self.bn.forward(self.conv.forward(x)))
    }
}

/// The binarized shared conv: two halving stages (the authors' `num_decrease = log2(in / share)`,
/// 2 in every config; `validate` requires `in_channels = 4 · share_conv_channel`).
#[derive(Module, Debug)]
pub struct BinarySharedConv {
    pub shared_conv_0: AnyUnit,
    pub shared_conv_1: AnyUnit,
}

#[derive(Module, Debug)]
pub enum SharedConv {
    Float(ConvBnRelu),
    Binary(BinarySharedConv),
}

/// One element of a head's `Sequential`.
#[derive(Module, Debug)]
pub enum HeadLayer {
    Float(ConvBnRelu),
    Unit(AnyUnit),
    Out(Conv2d),
}

impl Forward for HeadLayer {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            HeadLayer::Float(c) => c.forward(x),
            HeadLayer::Unit(u) => u.forward(x),
            HeadLayer::Out(c) => c.forward(x),
        }
    }
}

/// `SeparateHead`: the outputs in the authors' dict order (the common heads, then heatmap).
#[derive(Module, Debug)]
pub struct SeparateHead {
    pub reg: Vec<HeadLayer>,
    pub height: Vec<HeadLayer>,
    pub dim: Vec<HeadLayer>,
    pub rot: Vec<HeadLayer>,
    pub vel: Vec<HeadLayer>,
    pub heatmap: Vec<HeadLayer>,
}

/// The raw maps of one task, `(B, c, H, W)` each, indexed `[y][x]` on the BEV grid.
pub struct TaskOutput {
    /// Sub-cell centre offset (x, y).
    pub reg: Tensor<4>,
    /// Gravity-centre z.
    pub height: Tensor<4>,
    /// log(dx, dy, dz) (`norm_bbox = True`).
    pub dim: Tensor<4>,
    /// (sin, cos) of the yaw.
    pub rot: Tensor<4>,
    pub vel: Tensor<4>,
    /// Class logits (sigmoid at test time).
    pub heatmap: Tensor<4>,
}

/// Output widths of the common heads, in order: reg, height, dim, rot, vel.
pub const COMMON_HEADS: [(&str, usize); 5] = [("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2)];

/// The heatmap's output-conv bias at init (`init_bias`, CenterNet's prior of 0.1).
pub const HEATMAP_INIT_BIAS: f32 = -2.19;

#[derive(Module, Debug)]
pub struct CenterHead {
    pub shared_conv: SharedConv,
    pub task_heads: Vec<SeparateHead>,
}

impl CenterHead {
    /// `in_channels` from the BEV neck, `share` channels after the shared conv (the heads'
    /// width too, `head_conv = 64`), `classes` per task.
    pub fn new(in_channels: usize, share: usize, classes: &[usize], recipe: Option<&BinaryRecipe>, device: &Device) -> Result<Self> {
        let shared_conv = match recipe {
            None => SharedConv::Float(ConvBnRelu::new(in_channels, share, device)),
            Some(r) => {
                if in_channels != 4 * share {
                    return Err(NnError::Config(format!(
                        "pts_bbox_head: the binarized shared conv halves twice, so in_channels {in_channels} must be 4 × share_conv_channel {share}"
                    )));
                }
                SharedConv::Binary(BinarySharedConv {
                    shared_conv_0: r.reduction(in_channels, in_channels / 2, device)?,
                    shared_conv_1: r.reduction(in_channels / 2, share, device)?,
                })
            }
        };
        let head = |c: usize, heatmap: bool| -> Result<Vec<HeadLayer>> {
            let first = match recipe {
                None => HeadLayer::Float(ConvBnRelu::new(share, share, device)),
                Some(r) => HeadLayer::Unit(r.unit(share, share, 1, 3, device)?),
            };
            let mut out = Conv2d::new(share, c, 3, 1, 1, true, device);
            if heatmap {
                out.bias = Some(Param::from_tensor(Tensor::full([c], HEATMAP_INIT_BIAS, device)));
            }
            Ok(vec![first, HeadLayer::Out(out)])
        };
        let mut task_heads = Vec::new();
        for &n in classes {
            task_heads.push(SeparateHead {
                reg: head(2, false)?,
                height: head(1, false)?,
                dim: head(3, false)?,
                rot: head(2, false)?,
                vel: head(2, false)?,
                heatmap: head(n, true)?,
            });
        }
        Ok(Self { shared_conv, task_heads })
    }

    pub fn shared(&self, x: Tensor<4>) -> Tensor<4> {
        match &self.shared_conv {
            SharedConv::Float(c) => c.forward(x),
            SharedConv::Binary(b) => b.shared_conv_1.forward(b.shared_conv_0.forward(x)),
        }
    }

    /// `x`: the BEV neck's output `(B, C, H, W)`.
    pub fn forward(&self, x: Tensor<4>) -> Vec<TaskOutput> {
        let s = self.shared(x);
        let run = |layers: &[HeadLayer]| layers.iter().fold(s.clone(), |h, l| l.forward(h));
        self.task_heads
            .iter()
            .map(|t| TaskOutput {
                reg: run(&t.reg),
                height: run(&t.height),
                dim: run(&t.dim),
                rot: run(&t.rot),
                vel: run(&t.vel),
                heatmap: run(&t.heatmap),
            })
            .collect()
    }
}

impl SeparateHead {
    /// The six outputs with their names, in the authors' order.
    pub fn named(&self) -> [(&'static str, &[HeadLayer]); 6] {
        [
            ("reg", &self.reg),
            ("height", &self.height),
            ("dim", &self.dim),
            ("rot", &self.rot),
            ("vel", &self.vel),
            ("heatmap", &self.heatmap),
        ]
    }
}
