//! RayIoU on the CPU (issue 13): the metric SparseOcc introduced and FlashOcc ships
//! (`loaders/ray_metrics.py` with the `lib/dvr` CUDA ray caster), in plain Rust.
//!
//! For every sample, rays are cast from up to eight lidar origins of its scene (the frames
//! whose lidar lies within the grid, expressed in the sample's ego frame, evenly chosen) in
//! 360 × 39 lidar-like directions, through the ground truth and through the prediction. Each
//! ray yields the class and the distance of the first occupied (non-free) voxel it meets; the
//! rays whose ground truth is free are dropped. A ray is a true positive of class `c` at
//! threshold `t` when both say `c` and the distances differ by less than `t` (1, 2, 4 m);
//! `IoU_c = TP / (GT + P − TP)` over the 17 semantic classes, RayIoU their mean (NaN-skipping)
//! over the three thresholds.
//!
//! Quirks of the reference kept: the distance is where the ray *leaves* the first occupied
//! voxel (the ray caster records the exit distance of each voxel); a ray that meets nothing
//! reports the exit distance and the class of the last voxel inside the grid; voxel indices of
//! the origin truncate toward zero; at most 1000 traversal steps per ray; its float32 roundings
//! (origins, end points, distances and their differences), so that a ray on a threshold's edge
//! counts as it does there. `scripts/rayiou_reference.py` is a NumPy transcription of the
//! reference that `bdc-occ score --metric rayiou` is checked against (BENCHMARKS.md).
//!
//! Sources (SparseOcc, commit af4d9df): `loaders/ray_metrics.py` (rays: lines 55–65; free
//! class: 83–86; thresholds: 139; rays with free ground truth dropped: 191; the mean: 200),
//! `loaders/ego_pose_dataset.py` (origins within ±39 m: 77; at most 8: 81–82), `lib/dvr/dvr.cu`
//! (at most 1000 steps: 13; origin voxel by truncation: 124; the last voxel's exit distance
//! when nothing is hit: 263; occupied means > 0.5: 275).
use crate::geometry::{invert4, mat_mul4, Mat4};
use crate::metric::nanmean;
use rayon::prelude::*;

/// The distance thresholds (m): `thresholds = [1, 2, 4]`, ray_metrics.py:139.
pub const THRESHOLDS: [f64; 3] = [1.0, 2.0, 4.0];
/// Occ3D's free class: `free_id = len(occ_class_names) - 1`, ray_metrics.py:83.
pub const FREE: u8 = 17;
const CLASSES: usize = 18;
/// `#define MAX_STEP 1000`, dvr.cu:13.
const MAX_STEP: usize = 1000;

/// The grid the labels live in: cells per axis (x, y, z), the lower corner and the cell size (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayGrid {
    pub dims: [usize; 3],
    pub lower: [f64; 3],
    pub voxel: [f64; 3],
}

/// The reference's ray directions: pitches `−(π/2 − atan(k))` for k = 1..10, continued with the
/// last spacing up to the nuScenes lidar's upper edge (0.21 rad), × 360 azimuths of 1°: 39 × 360
/// = 14 040 rays (the reference's comment says 15 840; its code gives these).
pub fn lidar_rays() -> Vec<[f64; 3]> {
    let mut pitch: Vec<f64> = (0..10).map(|k| -(std::f64::consts::FRAC_PI_2 - ((k + 1) as f64).atan())).collect();
    while *pitch.last().expect("ten pitches") < 0.21 {
        let n = pitch.len();
        pitch.push(pitch[n - 1] + (pitch[n - 1] - pitch[n - 2]));
    }
    let mut rays = Vec::with_capacity(pitch.len() * 360);
    for &p in &pitch {
        for a in 0..360 {
            let a = (a as f64).to_radians();
            // float32 in the reference.
            rays.push([(p.cos() * a.cos()) as f32 as f64, (p.cos() * a.sin()) as f32 as f64, p.sin() as f32 as f64]);
        }
    }
    rays
}

/// The first occupied voxel along the ray from `origin` (m, ego frame) in direction `dir` (a
/// unit vector, float32 values): `(distance where the ray leaves it, its class)`, as the
/// reference's ray caster in test mode computes it, rounding included.
///
/// The reference (ray_metrics.py:104–117, dvr.cu:114–238) works in voxel units: origin and end
/// point `(p − lower) / voxel`, with `voxel` a float32 tensor, rounded to float32; the direction
/// is their normalised difference in double; the traversal is Amanatides–Woo in double; the
/// distance is stored as float32 and multiplied by the voxel size in float32
/// (`pred_dist *= _voxel_size`). It only knows cubic voxels (`_voxel_size = 0.4`); for the
/// anisotropic cells of a coarse grid (the demo's 2 m × 2 m × 0.4 m) the distance in voxel units
/// is converted to metres by the length, in metres, of one voxel-unit step along the ray,
/// `|d ⊙ voxel|`, which is the voxel size itself for cubes.
pub fn cast(labels: &[u8], grid: &RayGrid, origin: [f64; 3], dir: [f64; 3]) -> (f32, u8) {
    let [nx, ny, nz] = grid.dims;
    let voxel32: [f64; 3] = std::array::from_fn(|i| grid.voxel[i] as f32 as f64);
    let o: [f64; 3] = std::array::from_fn(|i| ((origin[i] - grid.lower[i]) / voxel32[i]) as f32 as f64);
    let e: [f64; 3] = std::array::from_fn(|i| ((dir[i] + origin[i] - grid.lower[i]) / voxel32[i]) as f32 as f64);
    let r: [f64; 3] = std::array::from_fn(|i| e[i] - o[i]);
    let len = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    let d: [f64; 3] = std::array::from_fn(|i| r[i] / len);
    let cubic = grid.voxel[0] == grid.voxel[1] && grid.voxel[1] == grid.voxel[2];
    let scale = if cubic {
        grid.voxel[0] as f32
    } else {
        let m: [f64; 3] = std::array::from_fn(|i| d[i] * grid.voxel[i]);
        (m[0] * m[0] + m[1] * m[1] + m[2] * m[2]).sqrt() as f32
    };
    let mut v: [i64; 3] = std::array::from_fn(|i| o[i] as i64);
    let step: [i64; 3] = std::array::from_fn(|i| if d[i] >= 0.0 { 1 } else { -1 });
    let mut t_max: [f64; 3] =
        std::array::from_fn(|i| if d[i] != 0.0 { ((v[i] + if step[i] < 0 { 0 } else { 1 }) as f64 - o[i]) / d[i] } else { f64::MAX });
    let t_delta: [f64; 3] = std::array::from_fn(|i| if d[i] != 0.0 { step[i] as f64 / d[i] } else { f64::MAX });
    let at = |v: [i64; 3]| labels[(v[0] as usize * ny + v[1] as usize) * nz + v[2] as usize];
    let (mut was_inside, mut last): (bool, Option<(f64, u8)>) = (false, None);
    for _ in 0..=MAX_STEP {
        let inside = v[0] >= 0 && v[1] >= 0 && v[2] >= 0 && (v[0] as usize) < nx && (v[1] as usize) < ny && (v[2] as usize) < nz;
        if inside {
            was_inside = true;
        } else if was_inside {
            break;
        }
        let here = v;
        let axis = if t_max[0] < t_max[1] {
            if t_max[0] < t_max[2] {
                0
            } else {
                2
            }
        } else if t_max[1] < t_max[2] {
            1
        } else {
            2
        };
        let s = t_max[axis];
        v[axis] += step[axis];
        t_max[axis] += t_delta[axis];
        if inside {
            let class = at(here);
            if class != FREE {
                return ((s as f32) * scale, class);
            }
            last = Some((s, class));
        }
    }
    // Nothing occupied: the last voxel inside. Never inside: the reference's initial outputs,
    // distance −1 voxel and voxel (0, 0, 0) (dvr.cu:356–359).
    let (s, class) = last.unwrap_or((-1.0, labels[0]));
    ((s as f32) * scale, class)
}

/// The accumulated counts of RayIoU over samples.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RayIou {
    pub gt: [u64; CLASSES],
    pub pred: [u64; CLASSES],
    /// Per threshold.
    pub tp: [[u64; CLASSES]; 3],
}

impl RayIou {
    /// One sample: `gt` and `pred` are `(X, Y, Z)` class ids, `origins` the ray origins.
    pub fn add(&mut self, gt: &[u8], pred: &[u8], grid: &RayGrid, origins: &[[f64; 3]], rays: &[[f64; 3]]) {
        let n = grid.dims.iter().product::<usize>();
        assert!(gt.len() == n && pred.len() == n, "RayIoU: labels do not match the grid");
        let part = origins
            .par_iter()
            .map(|&o| {
                let mut c = RayIou::default();
                for &r in rays {
                    let (dg, lg) = cast(gt, grid, o, r);
                    if lg == FREE {
                        continue;
                    }
                    let (dp, lp) = cast(pred, grid, o, r);
                    c.gt[(lg as usize).min(CLASSES - 1)] += 1;
                    c.pred[(lp as usize).min(CLASSES - 1)] += 1;
                    if lg == lp {
                        for (j, &t) in THRESHOLDS.iter().enumerate() {
                            // float32, as the reference's `np.abs(depth_pred - depth_gt) < threshold`.
                            if (dp - dg).abs() < t as f32 {
                                c.tp[j][lg as usize] += 1;
                            }
                        }
                    }
                }
                c
            })
            .reduce(RayIou::default, |mut a, b| {
                a.merge(&b);
                a
            });
        self.merge(&part);
    }

    pub fn merge(&mut self, o: &RayIou) {
        for i in 0..CLASSES {
            self.gt[i] += o.gt[i];
            self.pred[i] += o.pred[i];
            for j in 0..3 {
                self.tp[j][i] += o.tp[j][i];
            }
        }
    }

    /// IoU per threshold and semantic class (NaN where a class never occurs).
    pub fn iou(&self) -> [[f64; CLASSES - 1]; 3] {
        std::array::from_fn(|j| {
            std::array::from_fn(|c| {
                let tp = self.tp[j][c] as f64;
                tp / (self.gt[c] as f64 + self.pred[c] as f64 - tp)
            })
        })
    }

    /// RayIoU at one threshold (mean over the classes that occur), ×100.
    pub fn at(&self, j: usize) -> f64 {
        nanmean(self.iou()[j].iter().copied()) * 100.0
    }

    /// RayIoU: the mean over the three thresholds and all classes, ×100.
    pub fn mean(&self) -> f64 {
        nanmean(self.iou().iter().flatten().copied()) * 100.0
    }
}

/// The ray origins of sample `reference` (index into its scene's lidar poses `(lidar → ego,
/// ego → global)`, in time order): every frame's lidar position in the reference's ego frame,
/// kept within the grid less 1 m in x and y (the reference's ±39 m), then at most 8, evenly
/// chosen (`round(linspace(0, n − 1, 8))`).
pub fn origins(scene: &[(Mat4, Mat4)], reference: usize, grid: &RayGrid) -> Vec<[f64; 3]> {
    let Some(&(ref_l2e, ref_e2g)) = scene.get(reference) else { return Vec::new() };
    let Some(ref_lidar_from_global) = invert4(&mat_mul4(&ref_e2g, &ref_l2e)) else { return Vec::new() };
    let hi = [grid.lower[0] + grid.dims[0] as f64 * grid.voxel[0], grid.lower[1] + grid.dims[1] as f64 * grid.voxel[1]];
    let mut out: Vec<[f64; 3]> = Vec::new();
    for (i, &(l2e, e2g)) in scene.iter().enumerate() {
        let in_ref_lidar = if i == reference {
            [0.0, 0.0, 0.0]
        } else {
            let m = mat_mul4(&ref_lidar_from_global, &mat_mul4(&e2g, &l2e));
            // `np.array(ref_from_curr[:3, 3], dtype=np.float32)`, ego_pose_dataset.py:72.
            [m[0][3] as f32 as f64, m[1][3] as f32 as f64, m[2][3] as f32 as f64]
        };
        let p = crate::geometry::apply(&ref_l2e, in_ref_lidar);
        if p[0] > grid.lower[0] + 1.0 && p[0] < hi[0] - 1.0 && p[1] > grid.lower[1] + 1.0 && p[1] < hi[1] - 1.0 {
            out.push(p);
        }
    }
    if out.len() > 8 {
        let n = out.len();
        out = (0..8).map(|k| out[((n - 1) as f64 * k as f64 / 7.0).round_ties_even() as usize]).collect();
    }
    out
}
