//! The occupancy head `BEVOCCHead2D` (spec §3.3): a final conv (float 3×3 + bias + ReLU, or
//! one binary unit), the permute from BEV `[c][y][x]` to `[x][y][c]`, an MLP
//! Linear → Softplus → Linear (float in every variant), and channel → height:
//! `(B, Dx, Dy, Dz, classes)` with channel index `z·classes + cls`.
use super::family::BinaryRecipe;
use super::fpn::ConvModule;
use crate::error::Result;
use crate::layers::Conv2d;
use crate::spec::AnyUnit;
use crate::units::Forward;
use burn::module::{Module, Param};
use burn::tensor::activation::{relu, softplus};
use burn::tensor::{Device, Distribution, Tensor};

/// `nn.Linear` with PyTorch's `[out, in]` weight.
#[derive(Module, Debug)]
pub struct Linear {
    pub weight: Param<Tensor<2>>,
    pub bias: Param<Tensor<1>>,
}

impl Linear {
    pub fn new(i: usize, o: usize, device: &Device) -> Self {
        let bound = 1.0 / (i as f64).sqrt();
        let d = Distribution::Uniform(-bound, bound);
        Self { weight: Param::from_tensor(Tensor::random([o, i], d, device)), bias: Param::from_tensor(Tensor::random([o], d, device)) }
    }

    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let o = self.bias.dims()[0];
        x.matmul(self.weight.val().transpose()) + self.bias.val().reshape([1, o])
    }
}

#[derive(Module, Debug)]
pub enum FinalConv {
    Float(ConvModule),
    Binary(AnyUnit),
}

/// `predicter = Sequential(Linear, Softplus, Linear)`: index 1 has no keys.
#[derive(Module, Debug)]
pub enum MlpLayer {
    Linear(Linear),
    Softplus(super::bev_neck::Step),
}

#[derive(Module, Debug)]
pub struct OccHead {
    pub final_conv: FinalConv,
    pub predicter: Vec<MlpLayer>,
    #[module(skip)]
    pub dz: usize,
    #[module(skip)]
    pub num_classes: usize,
}

pub struct HeadOutput {
    /// `final_conv` output `(B, C, Dy, Dx)` (after its ReLU for the float head).
    pub final_conv: Tensor<4>,
    /// `(B, Dx, Dy, Dz, classes)`.
    pub logits: Tensor<5>,
}

impl OccHead {
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        dz: usize,
        num_classes: usize,
        recipe: Option<&BinaryRecipe>,
        device: &Device,
    ) -> Result<Self> {
        let final_conv = match recipe {
            None => FinalConv::Float(ConvModule { conv: Conv2d::new(in_dim, out_dim, 3, 1, 1, true, device) }),
            Some(r) => FinalConv::Binary(r.unit(in_dim, out_dim, 1, 3, device)?),
        };
        let hidden = out_dim * 2;
        Ok(Self {
            final_conv,
            predicter: vec![
                MlpLayer::Linear(Linear::new(out_dim, hidden, device)),
                MlpLayer::Softplus(super::bev_neck::Step { kind: super::bev_neck::StepKind::Softplus }),
                MlpLayer::Linear(Linear::new(hidden, dz * num_classes, device)),
            ],
            dz,
            num_classes,
        })
    }

    pub fn forward(&self, x: Tensor<4>) -> HeadOutput {
        let f = match &self.final_conv {
            FinalConv::Float(c) => relu(c.conv.forward(x)),
            FinalConv::Binary(u) => u.forward(x),
        };
        let [b, c, dy, dx] = f.dims();
        // permute(0, 3, 2, 1): (B, C, Dy, Dx) → (B, Dx, Dy, C)
        let mut h = f.clone().permute([0, 3, 2, 1]).reshape([b * dx * dy, c]);
        for layer in &self.predicter {
            h = match layer {
                MlpLayer::Linear(l) => l.forward(h),
                // PyTorch Softplus (β = 1, linear above 20).
                MlpLayer::Softplus(_) => softplus(h, 1.0),
            };
        }
        HeadOutput { final_conv: f, logits: h.reshape([b, dx, dy, self.dz, self.num_classes]) }
    }
}

/// The key of the predicter's last bias, `(Dz·classes)` with index `z·classes + cls`.
pub const PREDICTER_OUT_BIAS: &str = "occ_head.predicter.2.bias";

/// Folds `cfg.logit_adjustment` (−τ·ln w_c per class, [`crate::net::HeadCfg::logit_offsets`])
/// into a whole network's state dict for inference; a no-op when it is off. The offset is the
/// same for every height, so one add to `predicter.2.bias` is exact: the logits are affine in it.
/// Returns whether it changed anything. Never applied to a checkpoint that trains.
pub fn fold_logit_adjustment(cfg: &crate::net::config::HeadCfg, sd: &mut crate::state_dict::StateDict) -> Result<bool> {
    let Some(offsets) = cfg.logit_offsets() else { return Ok(false) };
    let n = cfg.dz * cfg.num_classes;
    let key = PREDICTER_OUT_BIAS.to_string();
    let e =
        sd.entries.get_mut(PREDICTER_OUT_BIAS).ok_or_else(|| crate::error::NnError::MissingKey { key: key.clone(), expected: vec![n] })?;
    if e.shape != [n] {
        return Err(crate::error::NnError::ShapeMismatch { key, found: e.shape.clone(), expected: vec![n] });
    }
    for (i, b) in e.values.iter_mut().enumerate() {
        *b += offsets[i % cfg.num_classes];
    }
    Ok(true)
}
