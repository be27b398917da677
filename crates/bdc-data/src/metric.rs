//! The Occ3D mIoU exactly as the reference computes it (spec §4, `Metric_mIoU` with the camera
//! mask): one 18×18 confusion (rows = ground truth, columns = prediction) accumulated over the
//! camera-visible voxels of the whole split, IoU per class (0/0 → NaN), and the NaN-skipping mean
//! over classes 0–16 (free is excluded from the mean but its voxels predicted as a class count as
//! that class's false positives).
use crate::error::{DataError, Result};
use crate::occ3d::NUM_CLASSES;

#[derive(Debug, Clone, PartialEq)]
pub struct Confusion {
    /// `hist[gt][pred]`.
    pub hist: [[u64; NUM_CLASSES]; NUM_CLASSES],
}

impl Default for Confusion {
    fn default() -> Self {
        Self { hist: [[0; NUM_CLASSES]; NUM_CLASSES] }
    }
}

impl Confusion {
    /// Adds one sample: only voxels with `mask_camera != 0`; labels outside 0..18 are ignored
    /// (the reference's `k = (g >= 0) & (g < 18)`). Arrays of different lengths are an error
    /// (zipping them would silently score a part of the sample).
    pub fn add(&mut self, gt: &[u8], pred: &[u8], mask_camera: &[u8]) -> Result<()> {
        if gt.len() != pred.len() || gt.len() != mask_camera.len() {
            return Err(DataError::Invalid(format!(
                "metric inputs differ in length: ground truth {}, prediction {}, camera mask {} voxels",
                gt.len(),
                pred.len(),
                mask_camera.len()
            )));
        }
        for ((&g, &p), &m) in gt.iter().zip(pred).zip(mask_camera) {
            if m != 0 && (g as usize) < NUM_CLASSES && (p as usize) < NUM_CLASSES {
                self.hist[g as usize][p as usize] += 1;
            }
        }
        Ok(())
    }

    pub fn merge(&mut self, other: &Confusion) {
        for g in 0..NUM_CLASSES {
            for p in 0..NUM_CLASSES {
                self.hist[g][p] += other.hist[g][p];
            }
        }
    }

    /// IoU per class, NaN where a class is neither in the ground truth nor predicted.
    pub fn iou(&self) -> [f64; NUM_CLASSES] {
        let mut out = [f64::NAN; NUM_CLASSES];
        for (c, o) in out.iter_mut().enumerate() {
            let tp = self.hist[c][c] as f64;
            let row: u64 = self.hist[c].iter().sum();
            let col: u64 = (0..NUM_CLASSES).map(|g| self.hist[g][c]).sum();
            let union = row as f64 + col as f64 - tp;
            if union > 0.0 {
                *o = tp / union;
            }
        }
        out
    }

    /// The mean IoU (%) over the ten object classes (barrier, bicycle, bus, car, construction
    /// vehicle, motorcycle, pedestrian, traffic cone, trailer, truck: Occ3D ids 1–10), NaN
    /// where absent left out as in `miou`.
    pub fn object_miou(&self) -> f64 {
        100.0 * nanmean(self.iou()[1..=10].iter().copied())
    }

    /// `nanmean(IoU[0..17]) · 100`; NaN when every class is absent.
    pub fn miou(&self) -> f64 {
        100.0 * nanmean(self.iou()[..NUM_CLASSES - 1].iter().copied())
    }
}

/// NumPy's `nanmean`: the mean of the values that are not NaN; NaN when none is.
pub fn nanmean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.filter(|x| !x.is_nan()).fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}
