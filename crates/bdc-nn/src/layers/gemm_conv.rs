//! A 2-D convolution for CPU training whose weight gradient is one im2col GEMM.
//!
//! Why: burn differentiates a convolution's weight as another convolution, of the input with
//! the output gradient as the kernel (`burn-backend`, `conv2d_weight_grad_no_groups`). That
//! kernel is as large as the feature map and its output only 3 × 3, a shape burn-flex's im2col
//! path pays for with an NHWC copy of the input, a transposed copy of the whole output
//! gradient, an im2col of 9 rows by `N·H·W` columns and a gemm nine columns wide. In a profile
//! of the demo's training step that weight gradient was 29 % of all the time (BENCHMARKS.md,
//! "Training throughput"). Here it is `dW = Σₙ dYₙ · colsₙᵀ` with `cols = im2col(x)`
//! (burn-flex's `unfold4d` of the zero-padded input): the forward's gemm shape, transposed.
//!
//! The forward and the input gradient stay burn's own (`conv2d`, `conv2d_x_backward`), so a
//! network's outputs are bit for bit those of `burn::tensor::module::conv2d`; the weight
//! gradient equals burn's up to the order of its sums (tests/gemm_conv.rs compares them on
//! random shapes, strides, paddings and odd sizes).
//!
//! Only burn-flex under autodiff takes this path, for `groups = 1`, dilation 1 and symmetric
//! padding (every convolution of the networks but the depth net's dilated ASPP); everything
//! else (inference, CUDA, the ASPP) calls `conv2d` as before.
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::ops::ModuleOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex, TensorMetadata};
use burn::tensor::module::conv2d;
use burn::tensor::ops::{ConvOptions, PadMode, UnfoldOptions};
use burn::tensor::{Device, Shape, Tensor};
use std::sync::OnceLock;

#[backend_extension(Flex, Autodiff)]
pub trait GemmWeightGradConv: Backend {
    /// `conv2d(x, weight)` without bias, its weight gradient by im2col GEMM.
    fn conv2d_gemm_weight_grad(x: FloatTensor<Self>, weight: FloatTensor<Self>, options: ConvOptions<2>) -> FloatTensor<Self>;
}

impl GemmWeightGradConv for Flex {
    fn conv2d_gemm_weight_grad(x: FloatTensor<Self>, weight: FloatTensor<Self>, options: ConvOptions<2>) -> FloatTensor<Self> {
        Flex::conv2d(x, weight, None, options)
    }
}

impl<B: Backend + GemmWeightGradConv, C: CheckpointStrategy> GemmWeightGradConv for Autodiff<B, C> {
    fn conv2d_gemm_weight_grad(x: FloatTensor<Self>, weight: FloatTensor<Self>, options: ConvOptions<2>) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct ConvBackward;

        impl<B: Backend> Backward<B, 2> for ConvBackward {
            type State = (FloatTensor<B>, FloatTensor<B>, ConvOptions<2>);

            fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let [node_x, node_weight] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x, weight, options) = ops.state;
                if let Some(node) = node_weight {
                    grads.register::<B>(node.id, weight_gradient::<B>(x.clone(), &weight, grad.clone(), &options));
                }
                if let Some(node) = node_x {
                    grads.register::<B>(node.id, B::conv2d_x_backward(x, weight, grad, options));
                }
            }
        }

        match ConvBackward.prepare::<C>([x.node(), weight.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (x, weight) = (x.primitive().clone(), weight.primitive().clone());
                let out = B::conv2d(x.clone(), weight.clone(), None, options.clone());
                prep.finish((x, weight, options), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::conv2d(x.into_primitive(), weight.into_primitive(), None, options)),
        }
    }
}

/// `dW[o, c, i, j] = Σₙ Σₗ dY[n, o, l] · cols[n, (c, i, j), l]`: a batched gemm of the output
/// gradient `(N, O, L)` with the transposed im2col `(N, L, C·KH·KW)`, summed over the batch.
fn weight_gradient<B: Backend>(
    x: FloatTensor<B>,
    weight: &FloatTensor<B>,
    grad: FloatTensor<B>,
    options: &ConvOptions<2>,
) -> FloatTensor<B> {
    let [co, ci, kh, kw] = weight.shape().dims();
    let [n, _, oh, ow] = grad.shape().dims();
    let [(ph, _), (pw, _)] = options.padding;
    let x = if ph == 0 && pw == 0 { x } else { B::float_pad(x, &[(0, 0), (0, 0), (ph, ph), (pw, pw)], PadMode::Constant(0.0)) };
    let cols = B::unfold4d(x, [kh, kw], UnfoldOptions::new(options.stride, [0, 0], [1, 1]));
    let cols = B::float_swap_dims(cols, 1, 2);
    let grad = B::float_reshape(grad, Shape::new([n, co, oh * ow]));
    let per_sample = B::float_matmul(grad, cols);
    let summed = if n == 1 { per_sample } else { B::float_sum_dim(per_sample, 0) };
    B::float_reshape(summed, Shape::new([co, ci, kh, kw]))
}

/// `BDC_TRAIN_CONV=burn` in the environment: every convolution differentiates through
/// burn's own `conv2d` instead (read once), for the side-by-side timing of
/// `scripts/train_throughput.sh`.
fn gemm_weight_gradient() -> bool {
    static ON: OnceLock<bool> = OnceLock::new();
    *ON.get_or_init(|| std::env::var("BDC_TRAIN_CONV").map_or(true, |v| v != "burn"))
}

/// Whether `options` and the device take the GEMM weight-gradient path.
fn takes_gemm_path(device: &Device, options: &ConvOptions<2>) -> bool {
    gemm_weight_gradient()
        && options.groups == 1
        && options.dilation == [1, 1]
        && options.padding.iter().all(|&(begin, end)| begin == end)
        && device.is_autodiff()
        && device.clone().inner() == Device::flex()
}

/// `burn::tensor::module::conv2d`, with the GEMM weight gradient where it applies (module doc).
pub fn conv2d_train(x: Tensor<4>, weight: Tensor<4>, bias: Option<Tensor<1>>, options: ConvOptions<2>) -> Tensor<4> {
    if !takes_gemm_path(&x.device(), &options) {
        return conv2d(x, weight, bias, options);
    }
    let out = Tensor::<4>::from_dispatch(<Dispatch as GemmWeightGradConv>::conv2d_gemm_weight_grad(
        x.into_dispatch(),
        weight.into_dispatch(),
        options,
    ));
    match bias {
        Some(b) => {
            let channels = b.dims()[0];
            out + b.reshape([1, channels, 1, 1])
        }
        None => out,
    }
}
