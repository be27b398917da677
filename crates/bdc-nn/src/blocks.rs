//! Residual blocks of the binary BEV encoder (spec §1.3):
//! `RPReLU(conv2(conv1(x)) + downsample(x))`, key `relu` for the final RPReLU.
use crate::layers::RPRelu;
use crate::units::Forward;
use burn::module::Module;
use burn::tensor::{Device, Tensor};

/// `BasicBinaryBlock*`: conv1 = unit(ci→co, stride), conv2 = unit(co→co), optional downsample.
/// `DownsampleBinaryBlock*` is the same wiring with conv1 a `_Down` shape; both are this type
/// with other parts (`C1` the first module, `C2` the second, `D` the downsample).
#[derive(Module, Debug)]
pub struct BinaryBlock<C1: Module, C2: Module, D: Module> {
    pub conv1: C1,
    pub conv2: C2,
    pub downsample: Option<D>,
    pub relu: RPRelu,
}

impl<C1: Module + Forward, C2: Module + Forward, D: Module + Forward> BinaryBlock<C1, C2, D> {
    pub fn new(conv1: C1, conv2: C2, downsample: Option<D>, channels_out: usize, device: &Device) -> Self {
        Self { conv1, conv2, downsample, relu: RPRelu::new(channels_out, device) }
    }
}

impl<C1: Module + Forward, C2: Module + Forward, D: Module + Forward> Forward for BinaryBlock<C1, C2, D> {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let identity = match &self.downsample {
            Some(d) => d.forward(x.clone()),
            None => x.clone(),
        };
        self.relu.forward(self.conv2.forward(self.conv1.forward(x)) + identity)
    }
}
