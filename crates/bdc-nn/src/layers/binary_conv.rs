//! Binary-weight convolution (`HardBinaryConv` / BiMatting's `BiConv2d`, spec §1.1).
use super::gemm_conv::conv2d_train as conv2d;
use burn::module::{Module, Param};
use burn::tensor::ops::ConvOptions;
use burn::tensor::{Device, Distribution, Tensor};

/// How latent real weights become `α_o·sign(W)`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightBinarizer {
    /// `α_o = mean|W_o|` per output channel (detached), clamp STE (gradient 1 for |W| ≤ 1).
    ScaledSign,
    /// BiMatting: `W − mean(W_o)` first, then as `ScaledSign`; the gradient flows through the
    /// centring.
    CenteredScaledSign,
}

/// A bias-free convolution whose weights are binarized on every forward. Checkpoints keep the
/// latent fp32 weight (key `weight`); α and the sign are recomputed, never stored.
#[derive(Module, Debug)]
pub struct BinaryConv2d {
    pub weight: Param<Tensor<4>>,
    #[module(skip)]
    pub stride: usize,
    #[module(skip)]
    pub padding: usize,
    #[module(skip)]
    pub groups: usize,
    #[module(skip)]
    pub binarizer: WeightBinarizer,
}

impl BinaryConv2d {
    /// PyTorch's default init (kaiming-uniform with a = √5 → U(±1/√fan_in)).
    pub fn new(
        in_channels: usize,
        out_channels: usize,
        kernel: usize,
        stride: usize,
        padding: usize,
        groups: usize,
        binarizer: WeightBinarizer,
        device: &Device,
    ) -> Self {
        let fan_in = (in_channels / groups * kernel * kernel) as f64;
        let bound = 1.0 / fan_in.sqrt();
        let weight = Tensor::random([out_channels, in_channels / groups, kernel, kernel], Distribution::Uniform(-bound, bound), device);
        Self { weight: Param::from_tensor(weight), stride, padding, groups, binarizer }
    }

    pub fn kernel_size(&self) -> usize {
        self.weight.dims()[2]
    }

    /// `α_o · sign(W)` (after centring for BiMatting), with the clamp STE when autodiff tracks
    /// the weight: `(α·sign W).detach() − clamp(W).detach() + clamp(W)`.
    pub fn binarized_weight(&self) -> Tensor<4> {
        let (w, alpha) = self.centred_and_alpha();
        let binary = (w.clone().sign() * alpha).detach();
        if !w.is_tracked() {
            return binary;
        }
        let clipped = w.clamp(-1.0, 1.0);
        binary - clipped.clone().detach() + clipped
    }

    /// The (centred) latent weight and the detached `α_o` `(O, 1, 1, 1)`.
    fn centred_and_alpha(&self) -> (Tensor<4>, Tensor<4>) {
        let w = self.weight.val();
        let [o, i, kh, kw] = w.dims();
        let w = match self.binarizer {
            WeightBinarizer::ScaledSign => w,
            WeightBinarizer::CenteredScaledSign => {
                let mean = w.clone().reshape([o, i * kh * kw]).mean_dim(1).reshape([o, 1, 1, 1]);
                w - mean
            }
        };
        let alpha = w.clone().abs().reshape([o, i * kh * kw]).mean_dim(1).reshape([o, 1, 1, 1]).detach();
        (w, alpha)
    }

    /// In training, `conv(x, α·sign W)` with the STE weight (`binarized_weight`). Without a
    /// tracked weight (evaluation, export checks), `conv(x, sign W) · α`: the same value
    /// (α is per output channel and detached), but the sum over ±1 weights of a signed input
    /// is an exact integer in any order, so an exact cancellation stays 0 — as in the ONNX
    /// export (±1-weight `Conv`, then `Mul` by α) and the engine's popcount — instead of
    /// becoming ±1 ulp of α by summation order and flipping the next sign.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let options = ConvOptions::new([self.stride, self.stride], [self.padding, self.padding], [1, 1], self.groups);
        if self.weight.val().is_tracked() {
            return conv2d(x, self.binarized_weight(), None, options);
        }
        let (w, alpha) = self.centred_and_alpha();
        let o = alpha.dims()[0];
        conv2d(x, w.sign(), None, options) * alpha.reshape([1, o, 1, 1])
    }
}
