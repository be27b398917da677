//! Full-precision `nn.Conv2d` with PyTorch's key names (`weight`, optional `bias`).
use super::gemm_conv::conv2d_train as conv2d;
use burn::module::{Module, Param};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Distribution, Tensor};

#[derive(Module, Debug)]
pub struct Conv2d {
    pub weight: Param<Tensor<4>>,
    pub bias: Option<Param<Tensor<1>>>,
    #[module(skip)]
    pub stride: usize,
    #[module(skip)]
    pub padding: usize,
    /// 1 except in the depth net's ASPP (dilations 6, 12, 18 with padding = dilation).
    #[module(skip)]
    pub dilation: usize,
}

impl Conv2d {
    /// PyTorch's default init: weights and bias U(±1/√fan_in).
    pub fn new(ci: usize, co: usize, kernel: usize, stride: usize, padding: usize, bias: bool, device: &Device) -> Self {
        let bound = 1.0 / ((ci * kernel * kernel) as f64).sqrt();
        let dist = Distribution::Uniform(-bound, bound);
        Self {
            weight: Param::from_tensor(Tensor::random([co, ci, kernel, kernel], dist, device)),
            bias: bias.then(|| Param::from_tensor(Tensor::random([co], dist, device))),
            stride,
            padding,
            dilation: 1,
        }
    }

    /// The same conv with its taps `dilation` pixels apart.
    pub fn with_dilation(mut self, dilation: usize) -> Self {
        self.dilation = dilation;
        self
    }

    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let options = ConvOptions::new([self.stride; 2], [self.padding; 2], [self.dilation; 2], 1);
        conv2d(x, self.weight.val(), self.bias.as_ref().map(|b| b.val()), options)
    }
}
