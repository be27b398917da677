//! Full-precision `nn.Conv3d` (BEVDet-Occ's BEV encoder and head, FlashOcc's `bevdet_occ`)
//! with PyTorch's key names, and `nn.BatchNorm3d` as our `BatchNorm2d` over `(B, C, D·H, W)`:
//! the same per-channel statistics, the same keys.
use super::BatchNorm2d;
use burn::module::{Module, Param};
use burn::tensor::module::conv3d;
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Distribution, Tensor};

#[derive(Module, Debug)]
pub struct Conv3d {
    pub weight: Param<Tensor<5>>,
    pub bias: Option<Param<Tensor<1>>>,
    #[module(skip)]
    pub stride: usize,
    #[module(skip)]
    pub padding: usize,
}

impl Conv3d {
    /// PyTorch's default init: weights and bias U(±1/√fan_in).
    pub fn new(ci: usize, co: usize, kernel: usize, stride: usize, padding: usize, bias: bool, device: &Device) -> Self {
        let bound = 1.0 / ((ci * kernel * kernel * kernel) as f64).sqrt();
        let dist = Distribution::Uniform(-bound, bound);
        Self {
            weight: Param::from_tensor(Tensor::random([co, ci, kernel, kernel, kernel], dist, device)),
            bias: bias.then(|| Param::from_tensor(Tensor::random([co], dist, device))),
            stride,
            padding,
        }
    }

    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        let options = ConvOptions::new([self.stride; 3], [self.padding; 3], [1; 3], 1);
        conv3d(x, self.weight.val(), self.bias.as_ref().map(|b| b.val()), options)
    }
}

/// `nn.BatchNorm3d` through `bn`: statistics over (B, D, H, W) per channel.
pub fn batch_norm_3d(bn: &BatchNorm2d, x: Tensor<5>) -> Tensor<5> {
    let [b, c, d, h, w] = x.dims();
    bn.forward(x.reshape([b, c, d * h, w])).reshape([b, c, d, h, w])
}
