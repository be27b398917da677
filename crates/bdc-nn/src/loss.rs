//! The occupancy loss of the reference (spec §3.5): mmdet `CrossEntropyLoss` with the camera
//! mask as the per-voxel weight and the number of visible voxels as `avg_factor`:
//! `Σ_v m_v · CE(logits_v, label_v) / (Σ_v m_v + ε)`, ε = f32 epsilon. Free (17) is a class.
use burn::tensor::activation::log_softmax;
use burn::tensor::{Int, Tensor};

/// The voxel counts per class of Occ3D-nuScenes' training set, as FlashOcc's
/// `bev_occ_head.py` lists them (`nusc_class_frequencies`, classes 0–17, free last).
pub const NUSC_CLASS_FREQUENCIES: [f64; 18] = [
    944004.0,
    1897170.0,
    152386.0,
    2391677.0,
    16957802.0,
    724139.0,
    189027.0,
    2074468.0,
    413451.0,
    2384460.0,
    5916653.0,
    175883646.0,
    4275424.0,
    51393615.0,
    61411620.0,
    105975596.0,
    116424404.0,
    1892500630.0,
];

/// FlashOcc's `class_balance` weights, `1 / ln(f_c + 0.001)` over the first `classes`
/// nuScenes frequencies (`BEVOCCHead2D.__init__`). The loss with them is
/// `Σ_v m_v·w_{y_v}·CE_v / Σ_v m_v·w_{y_v}` (its `avg_factor` is the weights' sum over the
/// visible voxels), i.e. `occupancy_loss` with the mask scaled by each voxel's weight.
pub fn class_balance_weights(classes: usize) -> Vec<f32> {
    NUSC_CLASS_FREQUENCIES.iter().take(classes).map(|f| (1.0 / (f + 0.001).ln()) as f32).collect()
}

/// `logits` (B, X, Y, Z, C); `labels` (B, X, Y, Z) class ids; `mask` (B, X, Y, Z): 0/1, or
/// the class-balanced voxel weights.
pub fn occupancy_loss(logits: Tensor<5>, labels: Tensor<4, Int>, mask: Tensor<4>) -> Tensor<1> {
    let total = mask.clone().sum();
    weighted_cross_entropy_sum(logits, labels, mask) / (total + f32::EPSILON as f64)
}

/// `occupancy_loss` with its `avg_factor` given instead of taken from `mask`: a data-parallel
/// replica (`--devices cpu:N`) holds only part of the step's batch, and divides its part of
/// the sum by the whole batch's `Σ m_v / N`, so that the mean of the replicas' losses is one
/// net's loss over the whole batch.
pub fn occupancy_loss_over(logits: Tensor<5>, labels: Tensor<4, Int>, mask: Tensor<4>, avg_factor: f64) -> Tensor<1> {
    weighted_cross_entropy_sum(logits, labels, mask) / avg_factor
}

/// `Σ_v m_v · CE(logits_v, label_v)`.
fn weighted_cross_entropy_sum(logits: Tensor<5>, labels: Tensor<4, Int>, mask: Tensor<4>) -> Tensor<1> {
    let [b, x, y, z, c] = logits.dims();
    let n = b * x * y * z;
    let logp = log_softmax(logits.reshape([n, c]), 1);
    let picked = logp.gather(1, labels.reshape([n, 1])).reshape([n]);
    (picked.neg() * mask.reshape([n])).sum()
}

/// The depth targets of one batch (`get_downsampled_gt_depth`, fixtures-4d README §3): per
/// `downsample × downsample` patch of the sparse lidar depth map, the smallest non-zero depth
/// (1e5 for an empty patch), its continuous bin index, and the bin it falls in, if any.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthTargets {
    /// `(B·N, fH, fW)`.
    pub patch_min: Vec<f32>,
    /// The continuous index before the range test: SID `(ln d − ln d0)·(D−1)/ln((d1−1)/d0) + 1`,
    /// linear `(d − (d0 − step))/step` (f32, the authors' op order).
    pub index: Vec<f32>,
    /// The 0-based bin (`one_hot(index.long(), D+1)[:, 1:]`), `None` for background: an empty
    /// patch, a minimum below `d0` (index < 1 → class 0, dropped, even if the patch has other
    /// valid points) or beyond the range.
    pub bin: Vec<Option<usize>>,
}

impl DepthTargets {
    /// `gt` is `(B·N, H, W)` row-major metres (0 = no point); `H`, `W` multiples of `downsample`.
    pub fn new(gt: &[f32], cameras: usize, h: usize, w: usize, downsample: usize, lss: &crate::net::lss::LssConfig) -> Self {
        let (fh, fw) = (h / downsample, w / downsample);
        let d = lss.depth_channels();
        let [d0, d1, step] = lss.grid.depth.map(|v| v as f32);
        let mut t = DepthTargets { patch_min: Vec::new(), index: Vec::new(), bin: Vec::new() };
        for cam in 0..cameras {
            for py in 0..fh {
                for px in 0..fw {
                    let mut m = f32::INFINITY;
                    for y in py * downsample..(py + 1) * downsample {
                        for x in px * downsample..(px + 1) * downsample {
                            let v = gt[(cam * h + y) * w + x];
                            m = m.min(if v == 0.0 { 1e5 } else { v });
                        }
                    }
                    let s =
                        if lss.sid { (m.ln() - d0.ln()) * (d - 1) as f32 / ((d1 - 1.0) / d0).ln() + 1.0 } else { (m - (d0 - step)) / step };
                    let class = if s < (d + 1) as f32 && s >= 0.0 { s as usize } else { 0 };
                    t.patch_min.push(m);
                    t.index.push(s);
                    t.bin.push(class.checked_sub(1));
                }
            }
        }
        t
    }

    pub fn foreground(&self) -> usize {
        self.bin.iter().filter(|b| b.is_some()).count()
    }
}

/// The SID depth loss (`get_depth_loss`): `weight · Σ BCE(p[fg], onehot[fg]) / max(1, n_fg)`
/// over the foreground patches, `depth_probs` the depth net's softmax `(B·N, D, fH, fW)`;
/// PyTorch's BCE clamps each log at −100.
pub fn depth_loss(depth_probs: Tensor<4>, targets: &DepthTargets, weight: f64) -> Tensor<1> {
    depth_loss_over(depth_probs, targets, weight, targets.foreground().max(1) as f64)
}

/// `depth_loss` with its divisor given (`max(1, n_fg)` of the whole batch over the replicas,
/// see `occupancy_loss_over`).
pub fn depth_loss_over(depth_probs: Tensor<4>, targets: &DepthTargets, weight: f64, avg_factor: f64) -> Tensor<1> {
    use burn::tensor::TensorData;
    let [bn, d, fh, fw] = depth_probs.dims();
    let device = depth_probs.device();
    let fg: Vec<i64> = targets.bin.iter().enumerate().filter_map(|(i, b)| b.map(|_| i as i64)).collect();
    if fg.is_empty() || targets.bin.len() != bn * fh * fw {
        return depth_probs.sum() * 0.0;
    }
    let rows = depth_probs.permute([0, 2, 3, 1]).reshape([bn * fh * fw, d]);
    let n = fg.len();
    let p = rows.select(0, Tensor::<1, Int>::from_data(TensorData::new(fg, [n]), &device));
    let mut onehot = vec![0.0f32; n * d];
    for (r, b) in targets.bin.iter().flatten().enumerate() {
        onehot[r * d + b] = 1.0;
    }
    let y = Tensor::<2>::from_data(TensorData::new(onehot, [n, d]), &device);
    let log_p = p.clone().log().clamp_min(-100.0);
    let log_q = (p.neg() + 1.0).log().clamp_min(-100.0);
    let bce = (y.clone() * log_p + (y.neg() + 1.0) * log_q).neg();
    bce.sum() * (weight / avg_factor)
}

/// CenterPoint's heatmap loss before its normaliser (docs/bdc-det-spec.md §3.4): mmdet's
/// `GaussianFocalLoss(alpha = 2, gamma = 4)` summed over every cell of every class, on
/// `clip_sigmoid(logits)` (the sigmoid clamped to [1e-4, 1 − 1e-4]). `positive` is 1 where the
/// target is exactly 1 and `negative` is `(1 − target)⁴`, both `(B, C, H, W)` (the targets are
/// data, so their weights are made once on the host).
pub fn gaussian_focal_loss_sum(logits: Tensor<4>, positive: Tensor<4>, negative: Tensor<4>) -> Tensor<1> {
    const EPS: f64 = 1e-12;
    let p = burn::tensor::activation::sigmoid(logits).clamp(1e-4, 1.0 - 1e-4);
    let q = p.clone().neg() + 1.0;
    let pos = (p.clone() + EPS).log().neg() * q.clone() * q.clone() * positive;
    let neg = (q + EPS).log().neg() * p.clone() * p * negative;
    (pos + neg).sum()
}

/// CenterPoint's box regression before its normaliser: the 10 regression channels `pred`
/// `(B, 10, H, W)` (reg, height, dim, rot, vel concatenated) gathered at each object's cell
/// (`ind` `(B, 10, M)`, the cell index repeated over the channels), against `target`
/// `(B, 10, M)`, `Σ |pred − target| · weight` with `weight` the object mask times the code
/// weights.
pub fn box_l1_sum(pred: Tensor<4>, ind: Tensor<3, Int>, target: Tensor<3>, weight: Tensor<3>) -> Tensor<1> {
    let [b, c, h, w] = pred.dims();
    let picked = pred.reshape([b, c, h * w]).gather(2, ind);
    ((picked - target).abs() * weight).sum()
}
