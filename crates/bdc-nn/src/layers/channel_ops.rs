//! The per-channel element-wise layers of the binarized units as one fused autodiff op each,
//! for CPU training: RPReLU, the redistribution `k·x + b` and batch norm (synchronised across
//! CPU replicas or not).
//!
//! Why: a BDC unit has two convs but about forty element-wise passes when built from burn's
//! ops. RPReLU (spec §1.1) is `relu(z) − a·relu(−z) + b₁` with `z = x + b₀`: seven full-size
//! tensors in the forward and as many nodes walked back, each broadcast parameter reducing a
//! whole tensor on its own. Batch norm is three reductions and four broadcasts forward, six
//! passes back, and the synchronised one met its peers twice in the forward. In the demo's
//! step these passes, their allocations and the barrier waits cost more than the convs'
//! GEMMs (BENCHMARKS.md, "The demo now"). Here each layer is one pass forward and one pass
//! back (batch norm: one statistics pass, one rendezvous with the peers each way), with the
//! per-channel parameter gradients summed in the same pass.
//!
//! The values are those of the composed graphs: RPReLU and the redistribution bit for bit
//! (`z > 0 ? z : a·z` is `relu(z) − a·relu(−z)` exactly), batch norm up to rounding (its
//! statistics are summed in f64). The gradients are PyTorch's: PReLU's slope at `z = 0` is
//! `a` as `torch.prelu`'s (`z > 0 ? 1 : a`), where the composed graph gave 0. Tests compare
//! both against the composed graphs on random and odd shapes (tests/channel_ops.rs).
//!
//! Only burn-flex under autodiff takes these paths ([`fused_on`]); every other backend and
//! inference build the layers from burn's ops, as before.
use super::sync_batch_norm::SyncHandle;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex, TensorMetadata};
use burn::tensor::{Device, Shape, Tensor, TensorData};
use burn_flex::FlexTensor;
use std::borrow::Cow;

/// Whether `device` takes the fused paths (burn-flex under autodiff).
pub fn fused_on(device: &Device) -> bool {
    super::sign_ste::fused_on(device)
}

/// Plain kernels on contiguous `(N, C, plane)` f32 data, the reference of the fused ops and
/// their whole implementation. Reductions sum each plane in eight f32 lanes and the planes
/// in f64, so a channel's sum does not depend on how the batch is split.
pub mod kernels {
    /// `K` sums over one plane of `f(i)`, each in eight f32 lanes, then f64. `f` may also write
    /// an output element (it is called once per `i`, in order).
    #[inline(always)]
    #[allow(clippy::needless_range_loop)] // lanes[k][l]: the lane index is the element offset
    fn plane_sums<const K: usize>(len: usize, mut f: impl FnMut(usize) -> [f32; K]) -> [f64; K] {
        let mut lanes = [[0f32; 8]; K];
        let full = len / 8 * 8;
        let mut i = 0;
        while i < full {
            for l in 0..8 {
                let v = f(i + l);
                for k in 0..K {
                    lanes[k][l] += v[k];
                }
            }
            i += 8;
        }
        let mut sums = [0f64; K];
        for k in 0..K {
            sums[k] = lanes[k].iter().map(|&v| v as f64).sum();
        }
        for j in full..len {
            let v = f(j);
            for k in 0..K {
                sums[k] += v[k] as f64;
            }
        }
        sums
    }

    /// `y = (z > 0 ? z : a·z) + b₁`, `z = x + b₀`, per channel.
    pub fn rprelu_forward(x: &[f32], channels: usize, plane: usize, b0: &[f32], a: &[f32], b1: &[f32]) -> Vec<f32> {
        let mut y = vec![0f32; x.len()];
        for (index, (xs, ys)) in x.chunks_exact(plane).zip(y.chunks_exact_mut(plane)).enumerate() {
            let c = index % channels;
            let (b0, a, b1) = (b0[c], a[c], b1[c]);
            for (y, &x) in ys.iter_mut().zip(xs) {
                let z = x + b0;
                *y = (if z > 0.0 { z } else { a * z }) + b1;
            }
        }
        y
    }

    /// The gradients of [`rprelu_forward`] for `dy`: `dx`, and per channel `db₀ = Σdx`,
    /// `da = Σ dy·min(z, 0)`, `db₁ = Σdy`.
    pub fn rprelu_backward(
        x: &[f32],
        dy: &[f32],
        channels: usize,
        plane: usize,
        b0: &[f32],
        a: &[f32],
    ) -> (Vec<f32>, Vec<f64>, Vec<f64>, Vec<f64>) {
        let mut dx = vec![0f32; x.len()];
        let (mut db0, mut da, mut db1) = (vec![0f64; channels], vec![0f64; channels], vec![0f64; channels]);
        for (index, ((xs, gs), ds)) in x.chunks_exact(plane).zip(dy.chunks_exact(plane)).zip(dx.chunks_exact_mut(plane)).enumerate() {
            // Slices of known length, so that the per-element indexing below needs no checks.
            let (xs, gs, ds) = (&xs[..plane], &gs[..plane], &mut ds[..plane]);
            let c = index % channels;
            let (b0c, ac) = (b0[c], a[c]);
            let [s0, sa, s1] = plane_sums(plane, |i| {
                let (z, g) = (xs[i] + b0c, gs[i]);
                let positive = z > 0.0;
                let d = if positive { g } else { ac * g };
                ds[i] = d;
                [d, if positive { 0.0 } else { z * g }, g]
            });
            db0[c] += s0;
            da[c] += sa;
            db1[c] += s1;
        }
        (dx, db0, da, db1)
    }

    /// The tanh straight-through estimator's gradients (`sign_ste`): with `u = β·x`,
    /// `dx = dy · β · sech²(u)` and `dβ = Σ dy · x · sech²(u)`, where
    /// `sech²(u) = 1 − tanh²(u) = 4e/(e + 1)²`, `e = exp(2u)`: one `exp` per element and no
    /// cancellation (u is clamped to ±20, where sech² is 1.7e-17, below anything f32 sums keep).
    pub fn tanh_ste_backward(x: &[f32], dy: &[f32], beta: f32) -> (Vec<f32>, f64) {
        let mut dx = vec![0f32; x.len()];
        let mut d_beta = 0f64;
        for ((xs, gs), ds) in x.chunks(4096).zip(dy.chunks(4096)).zip(dx.chunks_mut(4096)) {
            let n = xs.len();
            let (xs, gs, ds) = (&xs[..n], &gs[..n], &mut ds[..n]);
            let [s] = plane_sums(xs.len(), |i| {
                let e = (2.0 * (beta * xs[i]).clamp(-20.0, 20.0)).exp();
                let sech2 = 4.0 * e / ((e + 1.0) * (e + 1.0));
                let g = gs[i] * sech2;
                ds[i] = g * beta;
                [g * xs[i]]
            });
            d_beta += s;
        }
        (dx, d_beta)
    }

    /// `y = k·x + b` per channel.
    pub fn scale_shift_forward(x: &[f32], channels: usize, plane: usize, k: &[f32], b: &[f32]) -> Vec<f32> {
        let mut y = vec![0f32; x.len()];
        for (index, (xs, ys)) in x.chunks_exact(plane).zip(y.chunks_exact_mut(plane)).enumerate() {
            let c = index % channels;
            let (k, b) = (k[c], b[c]);
            for (y, &x) in ys.iter_mut().zip(xs) {
                *y = x * k + b;
            }
        }
        y
    }

    /// The gradients of [`scale_shift_forward`]: `dx = k·dy`, `dk = Σ dy·x`, `db = Σdy`.
    pub fn scale_shift_backward(x: &[f32], dy: &[f32], channels: usize, plane: usize, k: &[f32]) -> (Vec<f32>, Vec<f64>, Vec<f64>) {
        let mut dx = vec![0f32; x.len()];
        let (mut dk, mut db) = (vec![0f64; channels], vec![0f64; channels]);
        for (index, ((xs, gs), ds)) in x.chunks_exact(plane).zip(dy.chunks_exact(plane)).zip(dx.chunks_exact_mut(plane)).enumerate() {
            // Slices of known length, so that the per-element indexing below needs no checks.
            let (xs, gs, ds) = (&xs[..plane], &gs[..plane], &mut ds[..plane]);
            let c = index % channels;
            let kc = k[c];
            let [sk, sb] = plane_sums(plane, |i| {
                let g = gs[i];
                ds[i] = g * kc;
                [g * xs[i], g]
            });
            dk[c] += sk;
            db[c] += sb;
        }
        (dx, dk, db)
    }

    /// Per channel `Σx` then `Σx²` (`2·C` values, f64), in one pass. Each channel is summed
    /// about its first value (`Σ(x − s)`, `Σ(x − s)²`, then shifted back in f64), so that a
    /// channel whose mean is far from 0 keeps its variance.
    pub fn moments(x: &[f32], channels: usize, plane: usize) -> Vec<f64> {
        let mut out = vec![0f64; 2 * channels];
        if x.is_empty() || plane == 0 {
            return out;
        }
        let shift: Vec<f32> = (0..channels).map(|c| x[c * plane]).collect();
        let mut centred = vec![[0f64; 2]; channels];
        let mut counts = vec![0f64; channels];
        for (index, xs) in x.chunks_exact(plane).enumerate() {
            let xs = &xs[..plane];
            let c = index % channels;
            let s = shift[c];
            let [s1, s2] = plane_sums(plane, |i| {
                let d = xs[i] - s;
                [d, d * d]
            });
            centred[c][0] += s1;
            centred[c][1] += s2;
            counts[c] += plane as f64;
        }
        for c in 0..channels {
            let (s, n) = (shift[c] as f64, counts[c]);
            let [s1, s2] = centred[c];
            out[c] = s1 + n * s;
            out[channels + c] = s2 + 2.0 * s * s1 + n * s * s;
        }
        out
    }

    /// `y = (x − μ)·σ⁻¹·γ + β` per channel.
    pub fn batch_norm_forward(
        x: &[f32],
        channels: usize,
        plane: usize,
        mean: &[f32],
        inv_std: &[f32],
        weight: &[f32],
        bias: &[f32],
    ) -> Vec<f32> {
        let mut y = vec![0f32; x.len()];
        for (index, (xs, ys)) in x.chunks_exact(plane).zip(y.chunks_exact_mut(plane)).enumerate() {
            let c = index % channels;
            let (m, s, w, b) = (mean[c], inv_std[c], weight[c], bias[c]);
            for (y, &x) in ys.iter_mut().zip(xs) {
                *y = (x - m) * s * w + b;
            }
        }
        y
    }

    /// Per channel `Σdy` then `Σdy·x̂` (`2·C` values), `x̂ = (x − μ)·σ⁻¹`.
    pub fn batch_norm_backward_sums(x: &[f32], dy: &[f32], channels: usize, plane: usize, mean: &[f32], inv_std: &[f32]) -> Vec<f64> {
        let mut out = vec![0f64; 2 * channels];
        for (index, (xs, gs)) in x.chunks_exact(plane).zip(dy.chunks_exact(plane)).enumerate() {
            let (xs, gs) = (&xs[..plane], &gs[..plane]);
            let c = index % channels;
            let (m, s) = (mean[c], inv_std[c]);
            let [sd, sdx] = plane_sums(plane, |i| [gs[i], gs[i] * ((xs[i] - m) * s)]);
            out[c] += sd;
            out[channels + c] += sdx;
        }
        out
    }

    /// `dx = γ·σ⁻¹·(dy − mean(dy) − x̂·mean(dy·x̂))` with the batch's means of the centring terms.
    #[allow(clippy::too_many_arguments)]
    pub fn batch_norm_backward_input(
        x: &[f32],
        dy: &[f32],
        channels: usize,
        plane: usize,
        mean: &[f32],
        inv_std: &[f32],
        weight: &[f32],
        mean_dy: &[f32],
        mean_dy_xhat: &[f32],
    ) -> Vec<f32> {
        let mut dx = vec![0f32; x.len()];
        for (index, ((xs, gs), ds)) in x.chunks_exact(plane).zip(dy.chunks_exact(plane)).zip(dx.chunks_exact_mut(plane)).enumerate() {
            // Slices of known length, so that the per-element indexing below needs no checks.
            let (xs, gs, ds) = (&xs[..plane], &gs[..plane], &mut ds[..plane]);
            let c = index % channels;
            let (m, s, scale, md, mdx) = (mean[c], inv_std[c], weight[c] * inv_std[c], mean_dy[c], mean_dy_xhat[c]);
            for ((d, &x), &g) in ds.iter_mut().zip(xs).zip(gs) {
                let x_hat = (x - m) * s;
                *d = (g - md - x_hat * mdx) * scale;
            }
        }
        dx
    }
}

/// The raw kernels on a backend's own tensors: what the autodiff ops' backward passes call.
/// burn-flex only (the fused paths are CPU training paths).
pub trait ChannelKernels: Backend {
    fn rprelu_backward(
        x: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        b0: &[f32],
        a: &[f32],
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
    fn scale_shift_backward(
        x: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        k: &[f32],
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
    /// `(Σdy, Σdy·x̂)` per channel on the host.
    fn batch_norm_backward_sums(x: &FloatTensor<Self>, dy: &FloatTensor<Self>, mean: &[f32], inv_std: &[f32]) -> Vec<f64>;
    #[allow(clippy::too_many_arguments)]
    fn batch_norm_backward_input(
        x: FloatTensor<Self>,
        dy: FloatTensor<Self>,
        mean: &[f32],
        inv_std: &[f32],
        weight: &[f32],
        mean_dy: &[f32],
        mean_dy_xhat: &[f32],
    ) -> FloatTensor<Self>;
    fn host_values(t: &FloatTensor<Self>) -> Vec<f32>;
    /// `(dx, dβ)` of the tanh STE, `dβ` of shape `[1]`.
    fn tanh_ste_backward(x: FloatTensor<Self>, dy: FloatTensor<Self>, beta: f32) -> (FloatTensor<Self>, FloatTensor<Self>);
}

/// `(N, C, plane)` of a tensor of rank ≥ 2.
fn layout(shape: &Shape) -> (usize, usize, usize) {
    let dims = shape.dims::<4>();
    (dims[0], dims[1], dims[2] * dims[3])
}

/// The f32 elements of `t` in NCHW order (borrowed when contiguous).
pub(crate) fn f32_data(t: &FlexTensor) -> Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(t.to_contiguous().into_data().convert::<f32>().try_to_vec::<f32>().unwrap_or_default()),
    }
}

/// A contiguous burn-flex tensor of `values`.
pub(crate) fn flex_tensor(values: Vec<f32>, shape: Shape) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

fn channel_tensor(values: &[f64]) -> FlexTensor {
    let v: Vec<f32> = values.iter().map(|&v| v as f32).collect();
    let c = v.len();
    flex_tensor(v, Shape::new([c]))
}

impl ChannelKernels for Flex {
    fn rprelu_backward(x: FlexTensor, dy: FlexTensor, b0: &[f32], a: &[f32]) -> (FlexTensor, FlexTensor, FlexTensor, FlexTensor) {
        let shape = x.shape();
        let (_, c, plane) = layout(&shape);
        let (dx, db0, da, db1) = kernels::rprelu_backward(&f32_data(&x), &f32_data(&dy), c, plane, b0, a);
        (flex_tensor(dx, shape), channel_tensor(&db0), channel_tensor(&da), channel_tensor(&db1))
    }

    fn scale_shift_backward(x: FlexTensor, dy: FlexTensor, k: &[f32]) -> (FlexTensor, FlexTensor, FlexTensor) {
        let shape = x.shape();
        let (_, c, plane) = layout(&shape);
        let (dx, dk, db) = kernels::scale_shift_backward(&f32_data(&x), &f32_data(&dy), c, plane, k);
        (flex_tensor(dx, shape), channel_tensor(&dk), channel_tensor(&db))
    }

    fn batch_norm_backward_sums(x: &FlexTensor, dy: &FlexTensor, mean: &[f32], inv_std: &[f32]) -> Vec<f64> {
        let (_, c, plane) = layout(&x.shape());
        kernels::batch_norm_backward_sums(&f32_data(x), &f32_data(dy), c, plane, mean, inv_std)
    }

    fn batch_norm_backward_input(
        x: FlexTensor,
        dy: FlexTensor,
        mean: &[f32],
        inv_std: &[f32],
        weight: &[f32],
        mean_dy: &[f32],
        mean_dy_xhat: &[f32],
    ) -> FlexTensor {
        let shape = x.shape();
        let (_, c, plane) = layout(&shape);
        let dx = kernels::batch_norm_backward_input(&f32_data(&x), &f32_data(&dy), c, plane, mean, inv_std, weight, mean_dy, mean_dy_xhat);
        flex_tensor(dx, shape)
    }

    fn host_values(t: &FlexTensor) -> Vec<f32> {
        f32_data(t).into_owned()
    }

    fn tanh_ste_backward(x: FlexTensor, dy: FlexTensor, beta: f32) -> (FlexTensor, FlexTensor) {
        let shape = x.shape();
        let (dx, d_beta) = kernels::tanh_ste_backward(&f32_data(&x), &f32_data(&dy), beta);
        (flex_tensor(dx, shape), channel_tensor(&[d_beta]))
    }
}

#[backend_extension(Flex, Autodiff)]
pub trait ChannelOps: Backend {
    /// RPReLU of a `(N, C, H, W)` tensor with per-channel `b0`, `a`, `b1` of shape `(C,)`.
    fn rprelu_fused(x: FloatTensor<Self>, b0: FloatTensor<Self>, a: FloatTensor<Self>, b1: FloatTensor<Self>) -> FloatTensor<Self>;
    /// `k·x + b` with per-channel `k`, `b` of shape `(C,)`.
    fn scale_shift_fused(x: FloatTensor<Self>, k: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self>;
    /// Per-channel `Σx` and `Σx²` of `x` (`2·C` values; not differentiated).
    fn channel_moments(x: &FloatTensor<Self>) -> Vec<f64>;
    /// `γ·(x − μ)·σ⁻¹ + β` with the given batch statistics (over `count` elements per channel,
    /// every replica of `sync` included), differentiated as one batch norm over that batch.
    fn batch_norm_fused(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        mean: Vec<f32>,
        inv_std: Vec<f32>,
        count: usize,
        sync: Option<SyncHandle>,
    ) -> FloatTensor<Self>;
}

impl ChannelOps for Flex {
    fn rprelu_fused(x: FlexTensor, b0: FlexTensor, a: FlexTensor, b1: FlexTensor) -> FlexTensor {
        let shape = x.shape();
        let (_, c, plane) = layout(&shape);
        let y = kernels::rprelu_forward(&f32_data(&x), c, plane, &f32_data(&b0), &f32_data(&a), &f32_data(&b1));
        flex_tensor(y, shape)
    }

    fn scale_shift_fused(x: FlexTensor, k: FlexTensor, b: FlexTensor) -> FlexTensor {
        let shape = x.shape();
        let (_, c, plane) = layout(&shape);
        let y = kernels::scale_shift_forward(&f32_data(&x), c, plane, &f32_data(&k), &f32_data(&b));
        flex_tensor(y, shape)
    }

    fn channel_moments(x: &FlexTensor) -> Vec<f64> {
        let (_, c, plane) = layout(&x.shape());
        kernels::moments(&f32_data(x), c, plane)
    }

    fn batch_norm_fused(
        x: FlexTensor,
        weight: FlexTensor,
        bias: FlexTensor,
        mean: Vec<f32>,
        inv_std: Vec<f32>,
        _count: usize,
        _sync: Option<SyncHandle>,
    ) -> FlexTensor {
        let shape = x.shape();
        let (_, c, plane) = layout(&shape);
        let y = kernels::batch_norm_forward(&f32_data(&x), c, plane, &mean, &inv_std, &f32_data(&weight), &f32_data(&bias));
        flex_tensor(y, shape)
    }
}

impl<B: Backend + ChannelOps + ChannelKernels, C: CheckpointStrategy> ChannelOps for Autodiff<B, C> {
    fn rprelu_fused(x: FloatTensor<Self>, b0: FloatTensor<Self>, a: FloatTensor<Self>, b1: FloatTensor<Self>) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct RpreluBackward;

        impl<B: Backend + ChannelKernels> Backward<B, 4> for RpreluBackward {
            type State = (FloatTensor<B>, Vec<f32>, Vec<f32>);

            fn backward(self, ops: Ops<Self::State, 4>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let [node_x, node_b0, node_a, node_b1] = ops.parents;
                let dy = grads.consume::<B>(&ops.node);
                let (x, b0, a) = ops.state;
                let (dx, db0, da, db1) = B::rprelu_backward(x, dy, &b0, &a);
                for (node, grad) in [(node_x, dx), (node_b0, db0), (node_a, da), (node_b1, db1)] {
                    if let Some(node) = node {
                        grads.register::<B>(node.id, grad);
                    }
                }
            }
        }

        match RpreluBackward.prepare::<C>([x.node(), b0.node(), a.node(), b1.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (xp, b0p, ap, b1p) = (x.primitive().clone(), b0.primitive().clone(), a.primitive().clone(), b1.primitive().clone());
                let state = (xp.clone(), B::host_values(&b0p), B::host_values(&ap));
                prep.finish(state, B::rprelu_fused(xp, b0p, ap, b1p))
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(B::rprelu_fused(x.into_primitive(), b0.into_primitive(), a.into_primitive(), b1.into_primitive()))
            }
        }
    }

    fn scale_shift_fused(x: FloatTensor<Self>, k: FloatTensor<Self>, b: FloatTensor<Self>) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct ScaleShiftBackward;

        impl<B: Backend + ChannelKernels> Backward<B, 3> for ScaleShiftBackward {
            type State = (FloatTensor<B>, Vec<f32>);

            fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let [node_x, node_k, node_b] = ops.parents;
                let dy = grads.consume::<B>(&ops.node);
                let (x, k) = ops.state;
                let (dx, dk, db) = B::scale_shift_backward(x, dy, &k);
                for (node, grad) in [(node_x, dx), (node_k, dk), (node_b, db)] {
                    if let Some(node) = node {
                        grads.register::<B>(node.id, grad);
                    }
                }
            }
        }

        match ScaleShiftBackward.prepare::<C>([x.node(), k.node(), b.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (xp, kp, bp) = (x.primitive().clone(), k.primitive().clone(), b.primitive().clone());
                let state = (xp.clone(), B::host_values(&kp));
                prep.finish(state, B::scale_shift_fused(xp, kp, bp))
            }
            OpsKind::UnTracked(prep) => prep.finish(B::scale_shift_fused(x.into_primitive(), k.into_primitive(), b.into_primitive())),
        }
    }

    fn channel_moments(x: &FloatTensor<Self>) -> Vec<f64> {
        B::channel_moments(x.primitive())
    }

    fn batch_norm_fused(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        mean: Vec<f32>,
        inv_std: Vec<f32>,
        count: usize,
        sync: Option<SyncHandle>,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct BatchNormBackward;

        impl<B: Backend + ChannelKernels> Backward<B, 3> for BatchNormBackward {
            /// x, μ, σ⁻¹, γ, N and the replica group.
            type State = (FloatTensor<B>, Vec<f32>, Vec<f32>, Vec<f32>, usize, Option<SyncHandle>);

            fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let [node_x, node_weight, node_bias] = ops.parents;
                let dy = grads.consume::<B>(&ops.node);
                let (x, mean, inv_std, weight, count, sync) = ops.state;
                let c = mean.len();
                let local = B::batch_norm_backward_sums(&x, &dy, &mean, &inv_std);
                let as_tensor = |v: &[f64]| {
                    let v: Vec<f32> = v.iter().map(|&v| v as f32).collect();
                    B::float_from_data(TensorData::new(v, [c]), &dy.device())
                };
                if let Some(node) = node_weight {
                    grads.register::<B>(node.id, as_tensor(&local[c..]));
                }
                if let Some(node) = node_bias {
                    grads.register::<B>(node.id, as_tensor(&local[..c]));
                }
                if let Some(node) = node_x {
                    // Every replica's Σdy and Σdy·x̂: the whole batch's centring terms.
                    let total = match &sync {
                        Some(sync) => sync.group.all_sum(sync.rank, local),
                        None => std::sync::Arc::new(local),
                    };
                    let n = count as f64;
                    let mean_dy: Vec<f32> = total[..c].iter().map(|v| (v / n) as f32).collect();
                    let mean_dy_xhat: Vec<f32> = total[c..].iter().map(|v| (v / n) as f32).collect();
                    grads.register::<B>(node.id, B::batch_norm_backward_input(x, dy, &mean, &inv_std, &weight, &mean_dy, &mean_dy_xhat));
                }
            }
        }

        match BatchNormBackward.prepare::<C>([x.node(), weight.node(), bias.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (xp, wp, bp) = (x.primitive().clone(), weight.primitive().clone(), bias.primitive().clone());
                let weights = B::host_values(&wp);
                let out = B::batch_norm_fused(xp.clone(), wp, bp, mean.clone(), inv_std.clone(), count, sync.clone());
                prep.finish((xp, mean, inv_std, weights, count, sync), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::batch_norm_fused(
                x.into_primitive(),
                weight.into_primitive(),
                bias.into_primitive(),
                mean,
                inv_std,
                count,
                sync,
            )),
        }
    }
}

/// Fused RPReLU (module doc): `x` `(N, C, H, W)`, `b0`/`b1` `(1, C, 1, 1)`, `a` `(C,)`.
pub fn rprelu(x: Tensor<4>, b0: Tensor<4>, a: Tensor<1>, b1: Tensor<4>) -> Tensor<4> {
    let c = a.dims()[0];
    Tensor::<4>::from_dispatch(<Dispatch as ChannelOps>::rprelu_fused(
        x.into_dispatch(),
        b0.reshape([c]).into_dispatch(),
        a.into_dispatch(),
        b1.reshape([c]).into_dispatch(),
    ))
}

/// Fused `k·x + b` (module doc): `k`, `b` `(1, C, 1, 1)`.
pub fn scale_shift(x: Tensor<4>, k: Tensor<4>, b: Tensor<4>) -> Tensor<4> {
    let c = k.dims()[1];
    Tensor::<4>::from_dispatch(<Dispatch as ChannelOps>::scale_shift_fused(
        x.into_dispatch(),
        k.reshape([c]).into_dispatch(),
        b.reshape([c]).into_dispatch(),
    ))
}

/// Per-channel `(Σx, Σx²)` of `x` on the host, `2·C` values (not differentiated).
pub fn channel_moments(x: &Tensor<4>) -> Vec<f64> {
    <Dispatch as ChannelOps>::channel_moments(&x.clone().into_dispatch())
}

/// The batch statistics of `x` over this replica's samples and, within `sync`, every peer's:
/// the mean, the biased variance and the element count per channel behind them. One pass
/// over `x` and one rendezvous.
pub fn batch_statistics(x: &Tensor<4>, sync: Option<&SyncHandle>) -> (Vec<f32>, Vec<f32>, usize) {
    let [b, c, h, w] = x.dims();
    let mut local = channel_moments(x);
    local.push((b * h * w) as f64);
    let total = match sync {
        Some(sync) => sync.group.all_sum(sync.rank, local),
        None => std::sync::Arc::new(local),
    };
    let n = total[2 * c];
    let mean: Vec<f64> = total[..c].iter().map(|s| s / n).collect();
    let var: Vec<f32> = (0..c).map(|i| (total[c + i] / n - mean[i] * mean[i]).max(0.0) as f32).collect();
    (mean.iter().map(|&m| m as f32).collect(), var, n as usize)
}

/// Fused batch norm (module doc) with the statistics of [`batch_statistics`].
#[allow(clippy::too_many_arguments)]
pub fn batch_norm(
    x: Tensor<4>,
    weight: Tensor<1>,
    bias: Tensor<1>,
    mean: &[f32],
    var: &[f32],
    count: usize,
    eps: f64,
    sync: Option<SyncHandle>,
) -> Tensor<4> {
    let inv_std: Vec<f32> = var.iter().map(|v| 1.0 / (v + eps as f32).sqrt()).collect();
    Tensor::<4>::from_dispatch(<Dispatch as ChannelOps>::batch_norm_fused(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        mean.to_vec(),
        inv_std,
        count,
        sync,
    ))
}
