//! The per-channel shifts that move activations before the sign (spec §1.1).
use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor};

/// `x + bias`, bias of shape `[1, C, 1, 1]`, initialised to 0 (ReActNet's "move" layer).
#[derive(Module, Debug)]
pub struct LearnableBias {
    pub bias: Param<Tensor<4>>,
}

impl LearnableBias {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self { bias: Param::from_tensor(Tensor::zeros([1, channels, 1, 1], device)) }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        x + self.bias.val()
    }
}

/// `X_r = k·X_f + b` per channel (paper §3.2 / BiSRNet's redistribution), k = 1, b = 0 at init.
#[derive(Module, Debug)]
pub struct ReDistribution {
    pub b: Param<Tensor<4>>,
    pub k: Param<Tensor<4>>,
}

impl ReDistribution {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            b: Param::from_tensor(Tensor::zeros([1, channels, 1, 1], device)),
            k: Param::from_tensor(Tensor::ones([1, channels, 1, 1], device)),
        }
    }

    /// On burn-flex training one fused op (`channel_ops`), else burn's multiply and add.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if super::channel_ops::fused_on(&x.device()) {
            return super::channel_ops::scale_shift(x, self.k.val(), self.b.val());
        }
        self.forward_composed(x)
    }

    /// `x·k + b` from burn's ops on any backend (what the fused op is tested against).
    pub fn forward_composed(&self, x: Tensor<4>) -> Tensor<4> {
        x * self.k.val() + self.b.val()
    }
}

/// The shift in front of a unit's sign: BDC and BiSRNet redistribute (`k·x + b`), the others only
/// add a learnable bias. As an enum its variant adds no key segment: `move0.k` / `move0.bias`.
#[derive(Module, Debug)]
pub enum PreSignShift {
    ReDistribution(ReDistribution),
    LearnableBias(LearnableBias),
}

impl PreSignShift {
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        match self {
            Self::ReDistribution(m) => m.forward(x),
            Self::LearnableBias(m) => m.forward(x),
        }
    }
}
