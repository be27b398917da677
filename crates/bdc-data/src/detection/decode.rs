//! From the head's maps to boxes, as BEVDet tests (docs/bdc-det-spec.md §4): sigmoid heatmap,
//! `CenterPointBBoxCoder.decode` (top-k over classes and cells, the cell plus its offset, exp
//! sizes, atan2 yaw, score and range filters), then `get_task_detections`' scale-NMS (sizes
//! scaled per class, mmcv's `nms_rotated` at the task's threshold, class-agnostic, sizes
//! restored), and the results file's records (`_format_bbox`: ego → global at CAM_FRONT's pose,
//! attributes from the speed). The maps are plain slices, so the training graph and the engine
//! decode with the same code.
use super::boxes::DetBox;
use super::{detection_index, EvalBox, DETECTION_NAMES};
use crate::geometry::{mat3_vec, mat_to_quat, rot_z, Mat3, Mat4};

/// One task's maps for one sample, each `(channels, H, W)` row-major.
pub struct TaskMaps<'a> {
    pub reg: &'a [f32],
    pub height: &'a [f32],
    pub dim: &'a [f32],
    pub rot: &'a [f32],
    pub vel: &'a [f32],
    /// Logits.
    pub heatmap: &'a [f32],
    pub classes: usize,
    /// (W, H).
    pub map: [usize; 2],
}

/// What decoding and NMS read of `bbox_coder` and `test_cfg.pts`.
#[derive(Debug, Clone, PartialEq)]
pub struct DecodeConfig {
    pub pc_range: [f64; 2],
    pub voxel_size: [f64; 2],
    pub out_size_factor: usize,
    pub post_center_range: [f64; 6],
    pub max_num: usize,
    pub score_threshold: f64,
    pub nms_thr: f64,
    pub pre_max_size: usize,
    pub post_max_size: usize,
    /// Per class (config order).
    pub nms_rescale_factor: Vec<f64>,
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// The `k` largest of `v` as (value, index), largest first; equal values by index (a stable
/// order, where torch's `topk` leaves ties unspecified).
fn topk(v: impl Iterator<Item = f32>, k: usize) -> Vec<(f32, usize)> {
    let mut all: Vec<(f32, usize)> = v.enumerate().map(|(i, x)| (x, i)).collect();
    let k = k.min(all.len());
    if k < all.len() {
        all.select_nth_unstable_by(k, |a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        all.truncate(k);
    }
    all.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
    all
}

/// `CenterPointBBoxCoder.decode` for one sample: up to `max_num` boxes, gravity-centre z.
pub fn decode(m: &TaskMaps, cfg: &DecodeConfig) -> Vec<DetBox> {
    let [w, h] = m.map;
    let hw = w * h;
    let k = cfg.max_num;
    // `_topk`: the best K cells of each class, then the best K of those C·K.
    let mut candidates = Vec::with_capacity(m.classes * k.min(hw));
    for c in 0..m.classes {
        for (score, i) in topk(m.heatmap[c * hw..(c + 1) * hw].iter().map(|&x| sigmoid(x)), k) {
            candidates.push((score, c, i));
        }
    }
    let best = topk(candidates.iter().map(|c| c.0), k);
    let cell = [cfg.out_size_factor as f64 * cfg.voxel_size[0], cfg.out_size_factor as f64 * cfg.voxel_size[1]];
    let r = &cfg.post_center_range;
    let mut out = Vec::new();
    for (score, j) in best {
        let (_, label, i) = candidates[j];
        let (ys, xs) = ((i / w) as f64, (i % w) as f64);
        let at = |map: &[f32], ch: usize| map[ch * hw + i] as f64;
        let x = (xs + at(m.reg, 0)) * cell[0] + cfg.pc_range[0];
        let y = (ys + at(m.reg, 1)) * cell[1] + cfg.pc_range[1];
        let z = at(m.height, 0);
        let b = DetBox {
            center: [x, y, z],
            dims: [at(m.dim, 0).exp(), at(m.dim, 1).exp(), at(m.dim, 2).exp()],
            yaw: at(m.rot, 0).atan2(at(m.rot, 1)),
            velocity: [at(m.vel, 0), at(m.vel, 1)],
            label,
            score: score as f64,
        };
        let inside = (0..3).all(|a| b.center[a] >= r[a] && b.center[a] <= r[a + 3]);
        if (score as f64) > cfg.score_threshold && inside {
            out.push(b);
        }
    }
    out
}

/// The corners of a BEV box `(x, y, dx, dy, angle)` as mmcv's rotated ops build them
/// (`box_iou_rotated_utils.hpp`, `get_rotated_vertices`, angle in radians): the corners
/// `(±dx/2, ±dy/2)` turned by +angle about the centre, in the order mmcv lists them.
fn mmcv_corners([x, y, w, h, a]: [f64; 5]) -> [[f64; 2]; 4] {
    let (c, s) = (a.cos() * 0.5, a.sin() * 0.5);
    let p0 = [x - s * h - c * w, y + c * h - s * w];
    let p1 = [x + s * h - c * w, y - c * h - s * w];
    let p2 = [2.0 * x - p0[0], 2.0 * y - p0[1]];
    let p3 = [2.0 * x - p1[0], 2.0 * y - p1[1]];
    [p0, p1, p2, p3]
}

fn polygon_area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    (0..n).map(|i| p[i][0] * p[(i + 1) % n][1] - p[(i + 1) % n][0] * p[i][1]).sum::<f64>().abs() / 2.0
}

/// Sutherland–Hodgman: the part of convex `subject` inside convex, counter-clockwise `clip`.
fn clip_polygon(subject: &[[f64; 2]], clip: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut out = subject.to_vec();
    for i in 0..clip.len() {
        if out.is_empty() {
            break;
        }
        let (a, b) = (clip[i], clip[(i + 1) % clip.len()]);
        let side = |p: [f64; 2]| (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
        let input = std::mem::take(&mut out);
        for j in 0..input.len() {
            let (p, q) = (input[j], input[(j + 1) % input.len()]);
            let (sp, sq) = (side(p), side(q));
            if sp >= 0.0 {
                out.push(p);
            }
            if (sp >= 0.0) != (sq >= 0.0) {
                let t = sp / (sp - sq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
    }
    out
}

fn ccw(mut p: [[f64; 2]; 4]) -> [[f64; 2]; 4] {
    let signed: f64 = (0..4).map(|i| p[i][0] * p[(i + 1) % 4][1] - p[(i + 1) % 4][0] * p[i][1]).sum();
    if signed < 0.0 {
        p.reverse();
    }
    p
}

/// The IoU of two rotated BEV boxes `(x, y, dx, dy, angle)` in mmcv's convention.
pub fn rotated_iou(a: [f64; 5], b: [f64; 5]) -> f64 {
    let (pa, pb) = (ccw(mmcv_corners(a)), ccw(mmcv_corners(b)));
    let inter = polygon_area(&clip_polygon(&pa, &pb));
    let union = a[2] * a[3] + b[2] * b[3] - inter;
    if union <= 0.0 {
        0.0
    } else {
        inter / union
    }
}

/// `nms_bev` as `get_task_detections` calls it: the `pre_max` best by score, greedy
/// suppression at rotated IoU > `thr`, at most `post_max` kept; indices into `bev`.
pub fn nms_rotated(bev: &[[f64; 5]], scores: &[f64], thr: f64, pre_max: usize, post_max: usize) -> Vec<usize> {
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    order.truncate(pre_max);
    let mut keep: Vec<usize> = Vec::new();
    for &i in &order {
        if keep.iter().all(|&j| rotated_iou(bev[i], bev[j]) <= thr) {
            keep.push(i);
        }
    }
    keep.truncate(post_max);
    keep
}

/// BEVDet's scale-NMS over one task's decoded boxes (class-agnostic): each box's sizes times
/// its class's factor while the NMS compares them, its own sizes in the result. Kept boxes in
/// score order, z moved to the bottom centre as the detector outputs them.
pub fn scale_nms(boxes: &[DetBox], cfg: &DecodeConfig) -> Vec<DetBox> {
    let bev: Vec<[f64; 5]> = boxes
        .iter()
        .map(|b| {
            let f = cfg.nms_rescale_factor.get(b.label).copied().unwrap_or(1.0);
            [b.center[0], b.center[1], b.dims[0] * f, b.dims[1] * f, b.yaw]
        })
        .collect();
    let scores: Vec<f64> = boxes.iter().map(|b| b.score).collect();
    nms_rotated(&bev, &scores, cfg.nms_thr, cfg.pre_max_size, cfg.post_max_size)
        .into_iter()
        .map(|i| {
            let mut b = boxes[i];
            b.center[2] -= b.dims[2] * 0.5;
            b
        })
        .collect()
}

/// `NuScenesDataset.DefaultAttribute`, by detection name.
fn default_attribute(name: &str) -> &'static str {
    match name {
        "car" | "trailer" | "truck" | "construction_vehicle" => "vehicle.parked",
        "pedestrian" => "pedestrian.moving",
        "bus" => "vehicle.moving",
        "motorcycle" | "bicycle" => "cycle.without_rider",
        _ => "",
    }
}

/// `_format_bbox` for one sample: ego-frame boxes (bottom-centre z, as [`scale_nms`] gives
/// them) to the devkit's global records, `class_names` the config's order. The translation keeps
/// the bottom centre as the authors' file does (the metric reads only x and y of it).
pub fn to_eval_boxes(sample_token: &str, boxes: &[DetBox], class_names: &[String], ego2global: &Mat4) -> Vec<EvalBox> {
    let rot: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| ego2global[i][j]));
    boxes
        .iter()
        .filter_map(|b| {
            let name = class_names.get(b.label)?;
            let class = detection_index(name)?;
            let c = mat3_vec(&rot, b.center);
            let translation = [c[0] + ego2global[0][3], c[1] + ego2global[1][3], c[2] + ego2global[2][3]];
            let q = mat_to_quat(&crate::geometry::mat3_mul(&rot, &rot_z(b.yaw)));
            let v = mat3_vec(&rot, [b.velocity[0], b.velocity[1], 0.0]);
            let attribute = if v[0].hypot(v[1]) > 0.2 {
                match name.as_str() {
                    "car" | "construction_vehicle" | "bus" | "truck" | "trailer" => "vehicle.moving",
                    "bicycle" | "motorcycle" => "cycle.with_rider",
                    n => default_attribute(n),
                }
            } else {
                match name.as_str() {
                    "pedestrian" => "pedestrian.standing",
                    "bus" => "vehicle.stopped",
                    n => default_attribute(n),
                }
            };
            Some(EvalBox {
                sample_token: sample_token.to_string(),
                translation,
                // wlh = dims[[1, 0, 2]].
                size: [b.dims[1], b.dims[0], b.dims[2]],
                rotation: q,
                velocity: [v[0], v[1]],
                ego_translation: [0.0; 3],
                num_pts: -1,
                detection_name: class,
                detection_score: b.score,
                attribute_name: attribute.to_string(),
            })
        })
        .collect()
}

/// The names of the devkit's classes, for messages.
pub fn detection_name(class: usize) -> &'static str {
    DETECTION_NAMES[class]
}
