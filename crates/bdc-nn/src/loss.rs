//! The occupancy loss of the reference (spec §3.5): mmdet `CrossEntropyLoss` with the camera
//! mask as the per-voxel weight and the number of visible voxels as `avg_factor`:
//! `Σ_v m_v · CE(logits_v, label_v) / (Σ_v m_v + ε)`, ε = f32 epsilon. Free (17) is a class.
use burn::tensor::activation::log_softmax;
use burn::tensor::{Int, Tensor};

/// `logits` (B, X, Y, Z, C); `labels` (B, X, Y, Z) class ids; `mask` (B, X, Y, Z) 0/1.
pub fn occupancy_loss(logits: Tensor<5>, labels: Tensor<4, Int>, mask: Tensor<4>) -> Tensor<1> {
    let [b, x, y, z, c] = logits.dims();
    let n = b * x * y * z;
    let logp = log_softmax(logits.reshape([n, c]), 1);
    let picked = logp.gather(1, labels.reshape([n, 1])).reshape([n]);
    let m = mask.reshape([n]);
    let total = m.clone().sum();
    (picked.neg() * m).sum() / (total + f32::EPSILON as f64)
}
