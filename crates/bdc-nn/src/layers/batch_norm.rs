//! `nn.BatchNorm2d` with PyTorch's exact running-statistics rule.
//!
//! burn's own `BatchNorm` updates `running_var` with the biased batch variance; PyTorch (and so
//! the authors' checkpoints and the fixtures' `state_after.*`) uses the *unbiased* one
//! (fixtures README §3). Keys follow PyTorch: `weight`, `bias`, `running_mean`, `running_var`,
//! `num_batches_tracked`.
use burn::module::{Flag, Module, Param, RunningState};
use burn::tensor::module::{batch_norm, batch_norm_train};
use burn::tensor::{Device, Tensor};

pub const BN_EPS: f64 = 1e-5;
/// The field names of the running statistics: buffers, not optimizer targets (what a
/// data-parallel step averages across replicas instead of differentiating).
pub const RUNNING_STATISTICS: [&str; 3] = ["running_mean", "running_var", "num_batches_tracked"];
pub const BN_MOMENTUM: f64 = 0.1;

#[derive(Module, Debug)]
pub struct BatchNorm2d {
    pub weight: Param<Tensor<1>>,
    pub bias: Param<Tensor<1>>,
    pub running_mean: RunningState<Tensor<1>>,
    pub running_var: RunningState<Tensor<1>>,
    /// A count, kept as a one-element float buffer; checkpoints store it as a 0-dim int64, which
    /// the state-dict code converts in both directions.
    pub num_batches_tracked: RunningState<Tensor<1>>,
    pub training: Param<Flag>,
}

impl BatchNorm2d {
    pub fn new(channels: usize, device: &Device) -> Self {
        Self {
            weight: Param::from_tensor(Tensor::ones([channels], device)),
            bias: Param::from_tensor(Tensor::zeros([channels], device)),
            running_mean: RunningState::new(Tensor::zeros([channels], device)),
            running_var: RunningState::new(Tensor::ones([channels], device)),
            num_batches_tracked: RunningState::new(Tensor::zeros([1], device)),
            training: Param::from_bool(true),
        }
    }

    /// Batch statistics when the input takes part in autodiff and the layer is in training
    /// mode (PyTorch `train()`), running statistics otherwise (`eval()`).
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        if x.device().is_autodiff() && self.training.is_enabled() {
            self.forward_train(x)
        } else {
            let device = x.device();
            batch_norm(
                x,
                self.weight.val(),
                self.bias.val(),
                self.running_mean.value().to_device(&device),
                self.running_var.value().to_device(&device),
                BN_EPS,
            )
        }
    }

    fn forward_train(&self, x: Tensor<4>) -> Tensor<4> {
        if super::channel_ops::fused_on(&x.device()) {
            return self.forward_train_fused(x, super::sync_batch_norm::current());
        }
        // Other backends: burn's own batch norm. CPU replica groups exist only on burn-flex,
        // which takes the fused path above.
        let [b, _, h, w] = x.dims();
        let n = (b * h * w) as f64;
        let out = batch_norm_train(x, self.weight.val(), self.bias.val(), BN_EPS);
        let unbiased = out.variance.detach() * (n / (n - 1.0).max(1.0));
        self.update_running_statistics(out.mean.detach(), unbiased);
        out.output
    }

    /// burn-flex training (`channel_ops`): one statistics pass, one pass out, and inside a
    /// CPU replica group the statistics of every replica's samples, so that every replica
    /// updates the same running statistics.
    fn forward_train_fused(&self, x: Tensor<4>, sync: Option<super::sync_batch_norm::SyncHandle>) -> Tensor<4> {
        let (mean, var, n) = super::channel_ops::batch_statistics(&x, sync.as_ref());
        let device = x.device();
        let c = mean.len();
        let unbiased: Vec<f32> = var.iter().map(|v| v * (n as f32 / (n as f32 - 1.0).max(1.0))).collect();
        let out = super::channel_ops::batch_norm(x, self.weight.val(), self.bias.val(), &mean, &var, n, BN_EPS, sync);
        self.update_running_statistics(
            Tensor::from_data(burn::tensor::TensorData::new(mean, [c]), &device),
            Tensor::from_data(burn::tensor::TensorData::new(unbiased, [c]), &device),
        );
        out
    }

    fn update_running_statistics(&self, mean: Tensor<1>, unbiased: Tensor<1>) {
        let rm = self.running_mean.value_sync();
        let rv = self.running_var.value_sync();
        let nb = self.num_batches_tracked.value_sync();
        self.running_mean.update((rm * (1.0 - BN_MOMENTUM) + mean * BN_MOMENTUM).detach());
        self.running_var.update((rv * (1.0 - BN_MOMENTUM) + unbiased * BN_MOMENTUM).detach());
        self.num_batches_tracked.update(nb + 1.0);
        // burn keeps updates per thread until a sync; fold ours in now so that a visitor (state
        // dict, checkpoint) sees the stats of this step.
        let _ = (self.running_mean.value_sync(), self.running_var.value_sync(), self.num_batches_tracked.value_sync());
    }
}
