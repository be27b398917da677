//! What `train` needs of a network: how it is built, and its loss on one replica's samples. The
//! occupancy networks (masked cross-entropy, spec §3.5) and the BEVDet detector (CenterPoint's
//! focal heatmap loss and L1 box loss, docs/bdc-det-spec.md §3.4) share everything else of a
//! run: the schedule, replicas, EMA, checkpoints and resumption.
use super::{EpochPlan, StepLosses};
use crate::inputs::{batch_depth_targets, batch_det_targets, batch_inputs, batch_labels, voxel_weight};
use anyhow::{anyhow, Result};
use bdc_data::loader::PreparedSample;
use bdc_nn::burn::module::Module;
use bdc_nn::burn::tensor::{Device, Tensor};
use bdc_nn::loss::{box_l1_sum, depth_loss, depth_loss_over, gaussian_focal_loss_sum, occupancy_loss, occupancy_loss_over};
use bdc_nn::net::config::ModelConfig;
use bdc_nn::net::lss::LssConfig;
use bdc_nn::net::{BevDet, OccNet};

/// A network `train` can train.
pub(super) trait TrainNet: Module + Clone + Send + Sync + Sized + 'static {
    fn build(cfg: &ModelConfig, device: &Device) -> bdc_nn::Result<Self>;
    fn lss(&self) -> &LssConfig;
    /// The normalisers of a data-parallel step, from all its replicas' samples.
    fn share(&self, chunks: &[&[PreparedSample]], plan: &EpochPlan) -> Result<StepShare>;
    /// The forward and loss of one replica's samples. `share`: the divisors of a data-parallel
    /// step and this replica's rank in it (`None`: the batch is the whole step).
    fn replica_loss(
        &self,
        batch: &[PreparedSample],
        device: &Device,
        plan: &EpochPlan,
        share: Option<(&StepShare, usize)>,
    ) -> Result<(StepLosses, Tensor<1>)>;
}

/// What each CPU replica divides its part of the step's loss sums by: the whole step's
/// `avg_factor`s over the number of replicas. The mean of the replicas' losses, and so of their
/// gradients, is then one net's on all the step's samples: `cpu:2 --batch 1` trains as
/// `--batch 2`. (The authors' multi-GPU runs normalise on each GPU over its own samples, as
/// `--devices cuda:0,cuda:1` does; CPU replicas are a way to run one batch faster.)
pub(super) struct StepShare {
    /// Σ of the occupancy weights over the visible voxels (occupancy), or the heatmap's
    /// `max(1, positives)` (detection).
    pub main: f64,
    /// The detector's `max(1e-4, objects)`.
    pub boxes: f64,
    /// `max(1, n)` of the depth loss's foreground patches.
    pub depth: f64,
    /// Each replica's depth targets, made once here for both the count and the loss (`None`
    /// without a depth loss).
    pub depth_targets: Vec<Option<bdc_nn::loss::DepthTargets>>,
}

/// The depth loss's part of a step: the targets of each replica and their foreground count.
fn depth_share(
    chunks: &[&[PreparedSample]],
    plan: &EpochPlan,
    lss: &LssConfig,
) -> Result<(usize, Vec<Option<bdc_nn::loss::DepthTargets>>)> {
    let mut foreground = 0usize;
    let mut targets = Vec::with_capacity(chunks.len());
    for chunk in chunks {
        let t = plan.depth_weight.map(|_| batch_depth_targets(chunk, lss)).transpose()?;
        foreground += t.as_ref().map_or(0, |t| t.foreground());
        targets.push(t);
    }
    Ok((foreground, targets))
}

/// The depth loss of a replica, where the config has one.
fn replica_depth(
    depth: Option<Tensor<4>>,
    batch: &[PreparedSample],
    lss: &LssConfig,
    plan: &EpochPlan,
    share: Option<(&StepShare, usize)>,
) -> Result<Option<Tensor<1>>> {
    let (Some(depth), Some(weight)) = (depth, plan.depth_weight) else { return Ok(None) };
    Ok(Some(match share {
        // The targets `StepShare` counted the foreground of.
        Some((s, rank)) => {
            let targets = s.depth_targets[rank].as_ref().ok_or_else(|| anyhow!("replica {rank} has no depth targets"))?;
            depth_loss_over(depth, targets, weight, s.depth)
        }
        None => depth_loss(depth, &batch_depth_targets(batch, lss)?, weight),
    }))
}

fn value(t: &Tensor<1>) -> f64 {
    t.clone().into_scalar::<f32>() as f64
}

impl TrainNet for OccNet {
    fn build(cfg: &ModelConfig, device: &Device) -> bdc_nn::Result<Self> {
        OccNet::new(cfg, device)
    }

    fn lss(&self) -> &LssConfig {
        OccNet::lss(self)
    }

    fn share(&self, chunks: &[&[PreparedSample]], plan: &EpochPlan) -> Result<StepShare> {
        let replicas = chunks.len() as f64;
        let mut weight = 0f64;
        for chunk in chunks {
            for s in chunk.iter() {
                let l = s.labels.as_ref().ok_or_else(|| anyhow!("sample {} has no labels", s.token))?;
                weight +=
                    l.semantics.iter().zip(&l.mask_camera).map(|(&c, &m)| voxel_weight(plan.class_weights.as_deref(), c, m)).sum::<f64>();
            }
        }
        let (foreground, depth_targets) = depth_share(chunks, plan, self.lss())?;
        Ok(StepShare {
            main: (weight + f32::EPSILON as f64) / replicas,
            boxes: 0.0,
            depth: foreground.max(1) as f64 / replicas,
            depth_targets,
        })
    }

    fn replica_loss(
        &self,
        batch: &[PreparedSample],
        device: &Device,
        plan: &EpochPlan,
        share: Option<(&StepShare, usize)>,
    ) -> Result<(StepLosses, Tensor<1>)> {
        let (x, geo) = batch_inputs(batch, device);
        let (labels, mask) = batch_labels(batch, plan.class_weights.as_deref(), device)?;
        let out = self.forward(x, &geo)?;
        let occ = match share {
            Some((s, _)) => occupancy_loss_over(out.logits, labels, mask, s.main),
            None => occupancy_loss(out.logits, labels, mask),
        };
        let loss_occ = value(&occ);
        // The 4D model adds the SID depth loss of its key frame (`loss_depth_weight`); a
        // single-frame config may ask for the same on its linear bins.
        let depth = replica_depth(out.depth, batch, self.lss(), plan, share)?;
        let loss_depth = depth.as_ref().map(value);
        let loss = match depth {
            Some(d) => occ + d,
            None => occ,
        };
        Ok((StepLosses { loss: value(&loss), loss_occ, loss_depth, loss_det: None }, loss))
    }
}

impl TrainNet for BevDet {
    fn build(cfg: &ModelConfig, device: &Device) -> bdc_nn::Result<Self> {
        BevDet::new(cfg, device)
    }

    fn lss(&self) -> &LssConfig {
        &self.lss
    }

    fn share(&self, chunks: &[&[PreparedSample]], plan: &EpochPlan) -> Result<StepShare> {
        let replicas = chunks.len() as f64;
        let (mut positives, mut objects) = (0usize, 0usize);
        for s in chunks.iter().flat_map(|c| c.iter()) {
            let d = s.det.as_ref().ok_or_else(|| anyhow!("sample {} has no boxes", s.token))?;
            positives += d.targets.positives();
            objects += d.targets.objects();
        }
        let (foreground, depth_targets) = depth_share(chunks, plan, self.lss())?;
        Ok(StepShare {
            main: (positives as f64).max(1.0) / replicas,
            boxes: (objects as f64).max(1e-4) / replicas,
            depth: foreground.max(1) as f64 / replicas,
            depth_targets,
        })
    }

    /// CenterHead's loss (docs/bdc-det-spec.md §3.4): `loss_cls.loss_weight · Σ focal /
    /// (max(1, positives) + ε)` plus `loss_bbox.loss_weight · Σ |Δ|·w / (max(1e-4, objects) +
    /// 1e-4 + ε)`, ε = f32 epsilon, the five L1 groups of the authors' log summed into one
    /// (they share the normaliser); plus the depth loss where the config asks for one.
    fn replica_loss(
        &self,
        batch: &[PreparedSample],
        device: &Device,
        plan: &EpochPlan,
        share: Option<(&StepShare, usize)>,
    ) -> Result<(StepLosses, Tensor<1>)> {
        let det = plan.det.as_ref().ok_or_else(|| anyhow!("a detector's run without its loss settings"))?;
        let (x, geo) = batch_inputs(batch, device);
        let t = batch_det_targets(batch, &det.code_weights, device)?;
        let out = self.forward(x, &geo)?;
        let task = out.tasks.into_iter().next().ok_or_else(|| anyhow!("the head has no task"))?;
        let eps = f32::EPSILON as f64;
        let (heat_div, box_div) = match share {
            Some((s, _)) => (s.main, s.boxes),
            None => ((t.positives as f64).max(1.0), (t.objects as f64).max(1e-4)),
        };
        let heat = gaussian_focal_loss_sum(task.heatmap, t.positive, t.negative) * (det.cls_weight / (heat_div + eps));
        let pred = Tensor::cat(vec![task.reg, task.height, task.dim, task.rot, task.vel], 1);
        let boxes = box_l1_sum(pred, t.ind, t.target, t.weight) * (det.bbox_weight / (box_div + 1e-4 + eps));
        let loss_det = [value(&heat), value(&boxes)];
        let depth = replica_depth(Some(out.depth), batch, self.lss(), plan, share)?;
        let loss_depth = depth.as_ref().map(value);
        let mut loss = heat + boxes;
        if let Some(d) = depth {
            loss = loss + d;
        }
        Ok((StepLosses { loss: value(&loss), loss_occ: 0.0, loss_depth, loss_det: Some(loss_det) }, loss))
    }
}

/// The detector's loss settings of a run (`loss_cls`, `loss_bbox`, `code_weights`).
#[derive(Clone, Debug)]
pub(super) struct DetLossSettings {
    pub cls_weight: f64,
    pub bbox_weight: f64,
    pub code_weights: Vec<f64>,
}

impl DetLossSettings {
    pub fn of(cfg: &ModelConfig) -> Result<Option<Self>> {
        if !cfg.is_detector() {
            return Ok(None);
        }
        let h = cfg.det_head()?;
        let code_weights = cfg
            .train_cfg
            .as_ref()
            .map(|t| t.pts.code_weights.clone())
            .ok_or_else(|| anyhow!("a detector needs model.train_cfg.pts to train (its targets and code_weights)"))?;
        Ok(Some(Self {
            cls_weight: h.loss_cls.loss_weight.unwrap_or(1.0),
            bbox_weight: h.loss_bbox.loss_weight.unwrap_or(1.0),
            code_weights,
        }))
    }
}
