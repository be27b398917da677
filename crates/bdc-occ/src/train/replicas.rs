//! `--devices cpu:N`: the extra CPU replicas of a data-parallel step and the mean of their
//! gradients.
use anyhow::{anyhow, Result};
use bdc_nn::burn::module::{Module, ModuleVisitor, Param, ParamId};
use bdc_nn::burn::optim::GradientsParams;
use bdc_nn::burn::tensor::Tensor;

use bdc_nn::burn::module::ModuleMapper;
use bdc_nn::layers::sync_batch_norm::{in_sync_group, SyncGroup};

/// The loss values of one step (or of one replica's share of it).
#[derive(Debug, Clone, Copy)]
pub struct StepLosses {
    pub loss: f64,
    pub loss_occ: f64,
    pub loss_depth: Option<f64>,
    /// The detector's heatmap and box losses.
    pub loss_det: Option<[f64; 2]>,
}

/// The extra replicas of `--devices cpu:N` (N − 1 of them; the trained net is replica 0).
///
/// Each step, every extra replica is given the net's current values, and the replicas run
/// forward and backward on their own `--batch` samples in their own threads. Each has its
/// own autodiff leaves, since burn merges the graphs of tensors that share a node under one
/// mutex (`burn-autodiff`'s `GraphMutexClient`), and its own batch-norm running
/// statistics: our `BatchNorm2d` folds an update in as soon as it is made, so replicas that
/// shared one `RunningState` would see each other's updates in whatever order the threads
/// ran. The batch norms are synchronised across the replicas (`sync_batch_norm`), so every
/// replica, the net included, updates its running statistics to the same, whole-batch values;
/// the step averages the gradients, in replica order, so that the run stays deterministic.
pub struct CpuReplicas<M> {
    extra: Vec<M>,
}

impl<M: Module + Sync> CpuReplicas<M> {
    /// Replicas built by the caller; they must carry the net's parameter ids and share no
    /// running state with it (build them, don't clone them).
    pub fn from_replicas(extra: Vec<M>) -> Self {
        Self { extra }
    }

    pub(super) fn none() -> Self {
        Self { extra: Vec::new() }
    }

    pub(super) fn is_empty(&self) -> bool {
        self.extra.is_empty()
    }

    /// Replicas in all, the trained net included.
    pub fn count(&self) -> usize {
        self.extra.len() + 1
    }

    /// One data-parallel step: `loss(replica, r)` for every replica r (0 is `net`, in this
    /// thread; r ≥ 1 in a thread of its own, with the net's current values). Returns the
    /// replicas' mean losses and mean gradients; `net`'s running statistics are already the
    /// whole batch's (its own forward updated them with the synchronised statistics).
    pub fn step<F>(&mut self, net: &M, loss: F) -> Result<(StepLosses, GradientsParams)>
    where
        F: Fn(&M, usize) -> Result<(StepLosses, Tensor<1>)> + Sync,
    {
        let values = FloatValues::of(net);
        self.extra = std::mem::take(&mut self.extra).into_iter().map(|r| r.map(&mut values.copier())).collect();
        // One batch norm over all the replicas' samples (`sync_batch_norm`).
        let group = SyncGroup::new(self.count());
        let group = &group;
        let loss = &loss;
        let results: Vec<Result<(StepLosses, GradientsParams)>> = std::thread::scope(|scope| {
            let handles: Vec<_> = self
                .extra
                .iter()
                .enumerate()
                .map(|(i, replica)| {
                    scope.spawn(move || -> Result<(StepLosses, GradientsParams)> {
                        in_sync_group(group, i + 1, || {
                            let (step, l) = loss(replica, i + 1)?;
                            Ok((step, GradientsParams::from_grads(l.backward(), replica)))
                        })
                    })
                })
                .collect();
            let first = in_sync_group(group, 0, || loss(net, 0).map(|(step, l)| (step, GradientsParams::from_grads(l.backward(), net))));
            std::iter::once(first)
                .chain(handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(anyhow!("a CPU training replica panicked")))))
                .collect()
        });
        let mut steps = Vec::with_capacity(results.len());
        let mut grads = Vec::with_capacity(results.len());
        for r in results {
            let (s, g) = r?;
            steps.push(s);
            grads.push(g);
        }
        let n = steps.len() as f64;
        let mean = StepLosses {
            loss: steps.iter().map(|s| s.loss).sum::<f64>() / n,
            loss_occ: steps.iter().map(|s| s.loss_occ).sum::<f64>() / n,
            loss_depth: steps.iter().map(|s| s.loss_depth).sum::<Option<f64>>().map(|d| d / n),
            loss_det: steps
                .iter()
                .map(|s| s.loss_det)
                .collect::<Option<Vec<[f64; 2]>>>()
                .map(|v| [v.iter().map(|d| d[0]).sum::<f64>() / n, v.iter().map(|d| d[1]).sum::<f64>() / n]),
        };
        Ok((mean, mean_gradients(net, grads)))
    }
}

/// Whether the field a walk is in holds a batch-norm running statistic (names, since burn
/// hands a `RunningState` to visitors and mappers as a `Param` like any other).
fn in_running_statistic(fields: &[String]) -> bool {
    fields.last().is_some_and(|f| bdc_nn::layers::batch_norm::RUNNING_STATISTICS.contains(&f.as_str()))
}

/// A module's float tensors by parameter id.
struct FloatValues(std::collections::HashMap<ParamId, Box<dyn std::any::Any + Send + Sync>>);

impl FloatValues {
    fn of<M: Module>(module: &M) -> Self {
        struct Collect<'a>(&'a mut FloatValues);
        impl ModuleVisitor for Collect<'_> {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0 .0.insert(p.id, Box::new(p.val()));
            }
        }
        let mut out = FloatValues(Default::default());
        module.visit(&mut Collect(&mut out));
        out
    }

    fn get<const D: usize>(&self, id: &ParamId) -> Option<&Tensor<D>> {
        self.0.get(id).and_then(|b| b.downcast_ref::<Tensor<D>>())
    }

    /// A mapper giving each tensor these values, the parameters as fresh autodiff leaves.
    fn copier(&self) -> CopyValues<'_> {
        CopyValues { values: self, fields: Vec::new() }
    }
}

struct CopyValues<'a> {
    values: &'a FloatValues,
    fields: Vec<String>,
}

impl ModuleMapper for CopyValues<'_> {
    fn enter_module(&mut self, name: &str, _: &str) {
        self.fields.push(name.to_string());
    }
    fn exit_module(&mut self, _: &str, _: &str) {
        self.fields.pop();
    }
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        let value = match self.values.get::<D>(&id) {
            Some(v) if in_running_statistic(&self.fields) => v.clone().detach(),
            // `detach` gives a new node: this replica's graph shares nothing with the net's.
            Some(v) => v.clone().detach().require_grad(),
            None => tensor,
        };
        Param::from_mapped_value(id, value, mapper)
    }
}

/// The mean over replicas of each parameter's gradient (a replica whose graph did not reach
/// a parameter counts as a zero, as in an all-reduce), summed in replica order.
fn mean_gradients<M: Module>(net: &M, mut per_replica: Vec<GradientsParams>) -> GradientsParams {
    struct Mean<'a> {
        per_replica: &'a mut [GradientsParams],
        out: GradientsParams,
    }
    impl ModuleVisitor for Mean<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let n = self.per_replica.len() as f64;
            let mut sum: Option<Tensor<D>> = None;
            for g in self.per_replica.iter_mut() {
                if let Some(t) = g.remove::<D>(p.id) {
                    sum = Some(match sum {
                        Some(s) => s + t,
                        None => t,
                    });
                }
            }
            if let Some(s) = sum {
                self.out.register::<D>(p.id, s / n);
            }
        }
    }
    let mut m = Mean { per_replica: &mut per_replica, out: GradientsParams::new() };
    net.visit(&mut m);
    m.out
}
