//! PReLU and RPReLU (ReActNet's shifted PReLU, spec §1.1).
use super::LearnableBias;
use burn::module::{Module, Param};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// `nn.PReLU(C)`: `z` for `z ≥ 0`, `a_c·z` otherwise; `a` initialised to 0.25.
#[derive(Module, Debug)]
pub struct PRelu {
    pub weight: Param<Tensor<1>>,
}

impl PRelu {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self { weight: Param::from_tensor(Tensor::full([channels], 0.25, device)) }
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let c = self.weight.dims()[0];
        let a = self.weight.val().reshape([1, c, 1, 1]);
        // relu(z) − a·relu(−z) is z above zero and a·z below, with PReLU's gradients.
        relu(x.clone()) - relu(x.neg()) * a
    }
}

/// `PReLU(x + b0) + b1` (keys `pr_bias0.bias`, `pr_prelu.weight`, `pr_bias1.bias`).
#[derive(Module, Debug)]
pub struct RPRelu {
    pub pr_bias0: LearnableBias,
    pub pr_prelu: PRelu,
    pub pr_bias1: LearnableBias,
}

impl RPRelu {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            pr_bias0: LearnableBias::new(channels, device),
            pr_prelu: PRelu::new(channels, device),
            pr_bias1: LearnableBias::new(channels, device),
        }
    }

    /// On burn-flex training one fused op (`channel_ops`), else the three layers composed.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if super::channel_ops::fused_on(&x.device()) {
            return super::channel_ops::rprelu(x, self.pr_bias0.bias.val(), self.pr_prelu.weight.val(), self.pr_bias1.bias.val());
        }
        self.forward_composed(x)
    }

    /// `PReLU(x + b0) + b1` from burn's ops on any backend (what the fused op is tested against).
    pub fn forward_composed(&self, x: Tensor<4>) -> Tensor<4> {
        self.pr_bias1.forward(self.pr_prelu.forward(self.pr_bias0.forward(x)))
    }
}
