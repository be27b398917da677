//! Class-balanced grouping and sampling (CBGS, Zhu et al. 2019): mmdet3d's `CBGSDataset`, which
//! every BEVDet and BDC-Det detection config wraps its training set in
//! (`bevdet-r50-cbgs*.py`, `data.train.type = 'CBGSDataset'`; docs/bdc-det-spec.md §3.2). The
//! training samples are resampled once, when the run starts, so that each class's frames make up
//! about the same share of an epoch: for each class `c` with frames `F_c` (the frames holding a
//! valid box of `c`), `ratio_c = (1/classes) / (|F_c| / Σ|F_c|)`, and `⌊|F_c|·ratio_c⌋` frames
//! drawn from `F_c` with replacement, the classes' draws concatenated. An epoch is then a
//! shuffle of this list, about 4.5 × nuScenes' train split.
use crate::error::{DataError, Result};
use crate::synth::world::Rng;

/// The resampled training list (indices into the samples) for `classes_per_sample[i]`, the
/// class indices (`< num_classes`) of sample `i`'s boxes (repeats are counted once, as
/// `get_cat_ids` takes the set of names). A class without frames draws nothing: mmdet3d's own
/// code fails there (`int(0 · ∞)`); nuScenes' train split has every class.
pub fn cbgs_indices(classes_per_sample: &[Vec<usize>], num_classes: usize, rng: &mut Rng) -> Result<Vec<usize>> {
    let mut frames: Vec<Vec<usize>> = vec![Vec::new(); num_classes];
    for (i, classes) in classes_per_sample.iter().enumerate() {
        let mut seen = vec![false; num_classes];
        for &c in classes {
            if c >= num_classes {
                return Err(DataError::Invalid(format!("CBGS: sample {i} has class {c}, the config has {num_classes}")));
            }
            if !std::mem::replace(&mut seen[c], true) {
                frames[c].push(i);
            }
        }
    }
    let duplicated: usize = frames.iter().map(Vec::len).sum();
    if duplicated == 0 {
        return Err(DataError::Invalid(
            "CBGS: no training sample holds a box of the config's classes (nothing to balance; train without --cbgs)".into(),
        ));
    }
    let frac = 1.0 / num_classes as f64;
    let mut out = Vec::new();
    for f in frames.iter().filter(|f| !f.is_empty()) {
        // mmdet3d's arithmetic: `ratio = frac / (len / duplicated)`, `int(len · ratio)`.
        let ratio = frac / (f.len() as f64 / duplicated as f64);
        let n = (f.len() as f64 * ratio) as usize;
        out.extend((0..n).map(|_| f[(rng.next_u64() % f.len() as u64) as usize]));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rare_classes_are_drawn_as_often_as_common_ones() {
        // Class 0 in 90 of 100 frames, class 1 in 15 (5 of them beside class 0), class 2 nowhere.
        let samples: Vec<Vec<usize>> = (0..100)
            .map(|i| match i {
                0..85 => vec![0, 0],
                85..90 => vec![0, 1],
                _ => vec![1],
            })
            .collect();
        let out = cbgs_indices(&samples, 3, &mut Rng::new(1)).unwrap();
        // Σ|F_c| = 90 + 15 = 105; each present class draws ⌊105 / 3⌋ = 35 frames.
        assert_eq!(out.len(), 70);
        let with = |c: usize| out.iter().filter(|&&i| samples[i].contains(&c)).count();
        // Class 1's 35 draws all hold it (a sixth of its frames is beside class 0): about half
        // the epoch holds class 1, against 15 % of the split.
        assert!(with(1) >= 35 && with(0) >= 35, "{} frames with class 0, {} with class 1", with(0), with(1));
        assert!(out.iter().all(|&i| i < 100));
        // Deterministic for a seed, different for another.
        assert_eq!(out, cbgs_indices(&samples, 3, &mut Rng::new(1)).unwrap());
        assert_ne!(out, cbgs_indices(&samples, 3, &mut Rng::new(2)).unwrap());
        // Bad input is named.
        assert!(cbgs_indices(&[vec![3]], 3, &mut Rng::new(1)).unwrap_err().to_string().contains("class 3"));
        assert!(cbgs_indices(&[vec![], vec![]], 3, &mut Rng::new(1)).is_err());
    }
}
