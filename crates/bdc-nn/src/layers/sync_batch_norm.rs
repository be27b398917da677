//! Batch norm synchronised across the CPU replicas of one data-parallel step (PyTorch's
//! `SyncBatchNorm`), so that `--devices cpu:2 --batch 1` trains what `--batch 2` trains.
//!
//! Why: without it each replica normalises with the statistics of its own samples, and the
//! BEV encoder's deepest maps are 5 × 5, so one sample gives 25 values per channel (on the
//! demo, per-replica batch norm trained 4.0 held-out mIoU below one net of batch 2:
//! BENCHMARKS.md, "Training throughput").
//!
//! A [`SyncGroup`] is entered by every replica's thread for the step ([`in_sync_group`]).
//! Every batch norm then sums per-channel statistics with its peers: the forward sums Σx,
//! then Σ(x − μ)² (two passes, as `batch_norm_train`), the backward Σdy and Σdy·x̂, and
//! `dx = γ/σ · (dy − Σdy/N − x̂·Σdy·x̂/N)` with N over all replicas: the gradient of the whole
//! batch's loss. The replicas run the same graph, so their k-th batch norms (and the k-th
//! backward steps) meet; sums are taken in rank order, so runs are deterministic.
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::Autodiff;
use burn::backend::tensor::FloatTensor;
use burn::backend::{backend_extension, Backend, Dispatch, Flex, TensorMetadata};
use burn::tensor::{Shape, Tensor, TensorData};
use std::cell::RefCell;
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;

/// How long a replica waits for its peers at one batch norm before giving up: a peer that
/// failed or panicked never arrives.
const PEER_TIMEOUT: Duration = Duration::from_secs(600);

/// The rendezvous of `ranks` replicas: each contributes a vector, all get the sum.
#[derive(Debug)]
pub struct SyncGroup {
    state: Mutex<Round>,
    turned: Condvar,
}

#[derive(Debug, Default)]
struct Round {
    generation: u64,
    contributions: Vec<Option<Vec<f32>>>,
    result: Arc<Vec<f32>>,
}

impl SyncGroup {
    pub fn new(ranks: usize) -> Arc<Self> {
        Arc::new(Self { state: Mutex::new(Round { contributions: vec![None; ranks], ..Default::default() }), turned: Condvar::new() })
    }

    /// The element-wise sum over the ranks of `local`, summed in rank order.
    ///
    /// # Panics
    /// When a peer has not arrived within `PEER_TIMEOUT` (it stopped on an error); the
    /// training step reports the panic as a failed replica.
    pub fn all_sum(&self, rank: usize, local: Vec<f32>) -> Arc<Vec<f32>> {
        let mut round = self.state.lock().unwrap_or_else(|e| e.into_inner());
        let generation = round.generation;
        round.contributions[rank] = Some(local);
        if round.contributions.iter().all(Option::is_some) {
            let parts: Vec<Vec<f32>> = round.contributions.iter_mut().map(|c| c.take().unwrap_or_default()).collect();
            let mut sum = parts[0].clone();
            for part in &parts[1..] {
                for (s, v) in sum.iter_mut().zip(part) {
                    *s += v;
                }
            }
            round.result = Arc::new(sum);
            round.generation += 1;
            self.turned.notify_all();
            return round.result.clone();
        }
        while round.generation == generation {
            let (next, timeout) = self.turned.wait_timeout(round, PEER_TIMEOUT).unwrap_or_else(|e| e.into_inner());
            round = next;
            if timeout.timed_out() && round.generation == generation {
                panic!("batch norm: a data-parallel peer of replica {rank} did not arrive (it stopped on an error)");
            }
        }
        round.result.clone()
    }
}

/// A replica's membership: the group and its rank.
#[derive(Debug, Clone)]
pub struct SyncHandle {
    pub group: Arc<SyncGroup>,
    pub rank: usize,
}

thread_local! {
    static MEMBERSHIP: RefCell<Option<SyncHandle>> = const { RefCell::new(None) };
}

/// Runs `f` with this thread's batch norms synchronised in `group` as `rank` (forward and
/// backward both belong inside `f`).
pub fn in_sync_group<R>(group: &Arc<SyncGroup>, rank: usize, f: impl FnOnce() -> R) -> R {
    struct Leave;
    impl Drop for Leave {
        fn drop(&mut self) {
            MEMBERSHIP.with(|m| *m.borrow_mut() = None);
        }
    }
    MEMBERSHIP.with(|m| *m.borrow_mut() = Some(SyncHandle { group: group.clone(), rank }));
    let _leave = Leave;
    f()
}

/// This thread's membership, if it is in a group.
pub fn current() -> Option<SyncHandle> {
    MEMBERSHIP.with(|m| m.borrow().clone())
}

/// Per-channel values of a `(C,)` tensor on the host.
fn channels(t: Tensor<1>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().unwrap_or_default()
}

/// The synchronised statistics of `x` `(B, C, H, W)`: the batch mean and biased variance
/// over every replica's samples, and the element count N behind them.
pub fn global_statistics(x: &Tensor<4>, sync: &SyncHandle) -> (Vec<f32>, Vec<f32>, usize) {
    let [b, c, h, w] = x.dims();
    let x = x.clone().detach();
    let local_sum = channels(x.clone().sum_dim(0).sum_dim(2).sum_dim(3).reshape([c]));
    let mut with_count = local_sum;
    with_count.push((b * h * w) as f32);
    let total = sync.group.all_sum(sync.rank, with_count);
    let n = total[c] as usize;
    let mean: Vec<f32> = total[..c].iter().map(|s| s / n as f32).collect();
    let mean_t = Tensor::<4>::from_data(TensorData::new(mean.clone(), [1, c, 1, 1]), &x.device());
    let local_sq = channels((x - mean_t).powi_scalar(2).sum_dim(0).sum_dim(2).sum_dim(3).reshape([c]));
    let total_sq = sync.group.all_sum(sync.rank, local_sq);
    let var = total_sq.iter().map(|s| s / n as f32).collect();
    (mean, var, n)
}

#[backend_extension(Flex, Autodiff)]
pub trait SyncBatchNormOps: Backend {
    /// `γ·(x − μ)/√(σ² + ε) + β` with the given batch statistics, differentiated as one batch
    /// norm over all of `sync`'s replicas.
    fn sync_batch_norm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        inv_std: FloatTensor<Self>,
        count: usize,
        sync: SyncHandle,
    ) -> FloatTensor<Self>;
}

/// `(x − μ)·inv_std` with the per-channel vectors broadcast over `(B, C, H, W)`.
fn normalized<B: Backend>(x: FloatTensor<B>, mean: FloatTensor<B>, inv_std: FloatTensor<B>) -> FloatTensor<B> {
    let c = mean.shape()[0];
    let shape = Shape::new([1, c, 1, 1]);
    B::float_mul(B::float_sub(x, B::float_reshape(mean, shape.clone())), B::float_reshape(inv_std, shape))
}

fn affine<B: Backend>(x_hat: FloatTensor<B>, weight: FloatTensor<B>, bias: FloatTensor<B>) -> FloatTensor<B> {
    let c = weight.shape()[0];
    let shape = Shape::new([1, c, 1, 1]);
    B::float_add(B::float_mul(x_hat, B::float_reshape(weight, shape.clone())), B::float_reshape(bias, shape))
}

/// Per-channel sums of a `(B, C, H, W)` tensor, as `(C,)`.
fn channel_sums<B: Backend>(t: FloatTensor<B>) -> FloatTensor<B> {
    let c = t.shape()[1];
    B::float_reshape(B::float_sum_dim(B::float_sum_dim(B::float_sum_dim(t, 0), 2), 3), Shape::new([c]))
}

impl SyncBatchNormOps for Flex {
    fn sync_batch_norm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        inv_std: FloatTensor<Self>,
        _count: usize,
        _sync: SyncHandle,
    ) -> FloatTensor<Self> {
        affine::<Self>(normalized::<Self>(x, mean, inv_std), weight, bias)
    }
}

impl<B: Backend + SyncBatchNormOps, C: CheckpointStrategy> SyncBatchNormOps for Autodiff<B, C> {
    fn sync_batch_norm(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        bias: FloatTensor<Self>,
        mean: FloatTensor<Self>,
        inv_std: FloatTensor<Self>,
        count: usize,
        sync: SyncHandle,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct SyncBnBackward;

        impl<B: Backend> Backward<B, 3> for SyncBnBackward {
            /// x̂, γ, 1/σ, N and the group.
            type State = (FloatTensor<B>, FloatTensor<B>, FloatTensor<B>, usize, SyncHandle);

            fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _checkpointer: &mut Checkpointer) {
                let [node_x, node_weight, node_bias] = ops.parents;
                let dy = grads.consume::<B>(&ops.node);
                let (x_hat, weight, inv_std, count, sync) = ops.state;
                let c = weight.shape()[0];
                let sum_dy = channel_sums::<B>(dy.clone());
                let sum_dy_xhat = channel_sums::<B>(B::float_mul(dy.clone(), x_hat.clone()));
                if let Some(node) = node_weight {
                    grads.register::<B>(node.id, sum_dy_xhat.clone());
                }
                if let Some(node) = node_bias {
                    grads.register::<B>(node.id, sum_dy.clone());
                }
                if let Some(node) = node_x {
                    // Every replica's Σdy and Σdy·x̂: the whole batch's centring terms.
                    let device = dy.device();
                    let mut local = host::<B>(sum_dy);
                    local.extend(host::<B>(sum_dy_xhat));
                    let total = sync.group.all_sum(sync.rank, local);
                    let n = count as f32;
                    let mean_dy: Vec<f32> = total[..c].iter().map(|v| v / n).collect();
                    let mean_dy_xhat: Vec<f32> = total[c..].iter().map(|v| v / n).collect();
                    let shape = Shape::new([1, c, 1, 1]);
                    let column = |v: Vec<f32>| B::float_from_data(TensorData::new(v, shape.clone()), &device);
                    let centred = B::float_sub(B::float_sub(dy, column(mean_dy)), B::float_mul(x_hat, column(mean_dy_xhat)));
                    let scale = B::float_reshape(B::float_mul(weight, inv_std), shape.clone());
                    grads.register::<B>(node.id, B::float_mul(centred, scale));
                }
            }
        }

        let x_hat = normalized::<B>(x.primitive().clone(), mean.primitive().clone(), inv_std.primitive().clone());
        match SyncBnBackward.prepare::<C>([x.node(), weight.node(), bias.node()]).compute_bound().stateful() {
            OpsKind::Tracked(prep) => {
                let (w, b) = (weight.primitive().clone(), bias.primitive().clone());
                let out = affine::<B>(x_hat.clone(), w.clone(), b);
                prep.finish((x_hat, w, inv_std.primitive().clone(), count, sync), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(affine::<B>(x_hat, weight.into_primitive(), bias.into_primitive())),
        }
    }
}

fn host<B: Backend>(t: FloatTensor<B>) -> Vec<f32> {
    burn::tensor::try_read_sync(B::float_into_data(t))
        .and_then(|r| r.ok())
        .map(|d| d.convert::<f32>().try_to_vec::<f32>().unwrap_or_default())
        .unwrap_or_default()
}

/// The synchronised batch norm of `x` with `weight`/`bias` and the statistics of
/// [`global_statistics`].
pub fn sync_batch_norm(
    x: Tensor<4>,
    weight: Tensor<1>,
    bias: Tensor<1>,
    mean: &[f32],
    var: &[f32],
    count: usize,
    eps: f64,
    sync: SyncHandle,
) -> Tensor<4> {
    let device = x.device();
    let c = mean.len();
    let inv_std: Vec<f32> = var.iter().map(|v| 1.0 / (v + eps as f32).sqrt()).collect();
    let mean = Tensor::<1>::from_data(TensorData::new(mean.to_vec(), [c]), &device);
    let inv_std = Tensor::<1>::from_data(TensorData::new(inv_std, [c]), &device);
    Tensor::<4>::from_dispatch(<Dispatch as SyncBatchNormOps>::sync_batch_norm(
        x.into_dispatch(),
        weight.into_dispatch(),
        bias.into_dispatch(),
        mean.into_dispatch(),
        inv_std.into_dispatch(),
        count,
        sync,
    ))
}
