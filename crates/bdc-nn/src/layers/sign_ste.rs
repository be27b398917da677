//! The tanh straight-through sign as one fused autodiff op for CPU training.
//!
//! Why: the authors write the STE as `sign(x) − tanh(βx).detach() + tanh(βx)` (spec §1.1), and
//! a graph built that way computes `βx`, its `tanh`, a subtraction and an addition in every
//! training forward (four full-size tensors per binarized activation) and walks four nodes back
//! (the broadcast multiply reduces a whole tensor for β). In the demo's step that surrogate was
//! 6.7 % of the time (BENCHMARKS.md, "Training throughput"). Here the forward is `sign(x)` alone
//! and the backward is one pass over `x` and the upstream gradient `g`
//! (`channel_ops::kernels::tanh_ste_backward`):
//!
//! - `∂L/∂x = g · β · sech²(βx)`
//! - `∂L/∂β = Σ g · x · sech²(βx)`
//!
//! which is the gradient of the authors' expression (`sech² = 1 − tanh²`, computed from one
//! `exp` without the cancellation of `1 − t²`). Its value is the exact sign, where theirs
//! is the sign up to one ulp of `t` (`1 − t + t`); the unit and gradient fixtures compare both
//! within their tolerance (`check-fixtures`, tests/act_binarizer.rs).
//!
//! Only burn-flex under autodiff takes this path; every other backend (CUDA, Vulkan) builds the
//! authors' expression from burn's own ops, as before.
use super::channel_ops::ChannelKernels;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::ops::FloatTensorOps;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex};
use burn::tensor::{Device, Tensor};

#[backend_extension(Flex, Autodiff)]
pub trait TanhSteSign: Backend {
    /// `sign(x)`, differentiated as `tanh(β·x)` (β of shape `[1]`).
    fn sign_tanh_ste(x: FloatTensor<Self>, beta: FloatTensor<Self>) -> FloatTensor<Self>;
}

impl TanhSteSign for Flex {
    fn sign_tanh_ste(x: FloatTensor<Self>, _beta: FloatTensor<Self>) -> FloatTensor<Self> {
        Flex::float_sign(x)
    }
}

impl<B: Backend + TanhSteSign + ChannelKernels, C: CheckpointStrategy> TanhSteSign for Autodiff<B, C> {
    fn sign_tanh_ste(x: FloatTensor<Self>, beta: FloatTensor<Self>) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct SteBackward;

        impl<B: Backend + ChannelKernels> Backward<B, 2> for SteBackward {
            type State = (FloatTensor<B>, f32);

            fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let [node_x, node_beta] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (x, beta) = ops.state;
                // One pass: g·β·sech²(βx) and Σ g·x·sech²(βx) (`channel_ops::kernels`).
                let (dx, d_beta) = B::tanh_ste_backward(x, grad, beta);
                if let Some(node) = node_beta {
                    grads.register::<B>(node.id, d_beta);
                }
                if let Some(node) = node_x {
                    grads.register::<B>(node.id, dx);
                }
            }
        }

        match SteBackward.prepare::<C>([x.node(), beta.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (x, beta) = (x.primitive().clone(), beta.primitive().clone());
                let beta_value = B::host_values(&beta).first().copied().unwrap_or(1.0);
                let out = B::sign_tanh_ste(x.clone(), beta);
                prep.finish((x, beta_value), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::sign_tanh_ste(x.into_primitive(), beta.into_primitive())),
        }
    }
}

/// Whether `device` takes the fused path (burn-flex under autodiff).
pub fn fused_on(device: &Device) -> bool {
    device.is_autodiff() && device.clone().inner() == Device::flex()
}

/// `sign(x)` with the tanh(βx) STE as one op (module doc); `beta` has shape `[1]`.
pub fn sign_tanh_ste<const D: usize>(x: Tensor<D>, beta: Tensor<1>) -> Tensor<D> {
    Tensor::<D>::from_dispatch(<Dispatch as TanhSteSign>::sign_tanh_ste(x.into_dispatch(), beta.into_dispatch()))
}
