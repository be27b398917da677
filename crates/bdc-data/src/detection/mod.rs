//! 3D object detection on nuScenes (paper Table 3, issue 26): the boxes as the devkit holds them,
//! the ground truth from the nuScenes tables (`sample_annotation`), the devkit's filters, the
//! results JSON, and the metric (`metric`). The reference is the nuScenes devkit's
//! `nuscenes.eval.detection` (docs/bdc-det-spec.md §6); its names are kept.
pub mod boxes;
pub mod cbgs;
pub mod decode;
pub mod metric;
pub mod results;
pub mod targets;

use crate::error::{DataError, Result};
use crate::nuscenes::{AnnotationTables, NuScenes};
use std::collections::HashMap;

/// The devkit's `DETECTION_NAMES`, in its order (the metric's class index).
pub const DETECTION_NAMES: [&str; 10] =
    ["car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle", "traffic_cone", "barrier"];

/// The devkit's `ATTRIBUTE_NAMES`.
pub const ATTRIBUTE_NAMES: [&str; 8] = [
    "pedestrian.moving",
    "pedestrian.sitting_lying_down",
    "pedestrian.standing",
    "cycle.with_rider",
    "cycle.without_rider",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
];

/// `category_to_detection_name`: the nuScenes category → detection class, `None` for the
/// categories the benchmark drops.
pub fn category_to_detection_name(category: &str) -> Option<usize> {
    let name = match category {
        "movable_object.barrier" => "barrier",
        "vehicle.bicycle" => "bicycle",
        "vehicle.bus.bendy" | "vehicle.bus.rigid" => "bus",
        "vehicle.car" => "car",
        "vehicle.construction" => "construction_vehicle",
        "vehicle.motorcycle" => "motorcycle",
        "human.pedestrian.adult"
        | "human.pedestrian.child"
        | "human.pedestrian.construction_worker"
        | "human.pedestrian.police_officer" => "pedestrian",
        "movable_object.trafficcone" => "traffic_cone",
        "vehicle.trailer" => "trailer",
        "vehicle.truck" => "truck",
        _ => return None,
    };
    detection_index(name)
}

pub fn detection_index(name: &str) -> Option<usize> {
    DETECTION_NAMES.iter().position(|n| *n == name)
}

/// One box as the devkit's `DetectionBox`: global frame, metres; `size` is (w, l, h) and
/// `rotation` a quaternion (w, x, y, z); predictions carry `num_pts = -1`.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalBox {
    pub sample_token: String,
    pub translation: [f64; 3],
    pub size: [f64; 3],
    pub rotation: [f64; 4],
    /// Global velocity in the plane, m/s; NaN where the ground truth has none.
    pub velocity: [f64; 2],
    /// The box relative to the ego (`add_center_dist`).
    pub ego_translation: [f64; 3],
    pub num_pts: i64,
    /// Index into [`DETECTION_NAMES`].
    pub detection_name: usize,
    /// −1 for ground truth.
    pub detection_score: f64,
    /// One of [`ATTRIBUTE_NAMES`] or empty.
    pub attribute_name: String,
}

impl EvalBox {
    pub fn ego_dist(&self) -> f64 {
        let [x, y, _] = self.ego_translation;
        (x * x + y * y).sqrt()
    }
}

/// Boxes per sample, samples in their given order (the devkit's `EvalBoxes`, a dict in
/// insertion order: the order in which predictions are matched on equal scores).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EvalBoxes {
    samples: Vec<(String, Vec<EvalBox>)>,
    index: HashMap<String, usize>,
}

impl EvalBoxes {
    /// Adds a sample (its boxes replace an earlier entry for the same token, as a dict does).
    pub fn add_sample(&mut self, token: &str, boxes: Vec<EvalBox>) {
        match self.index.get(token) {
            Some(&i) => self.samples[i].1 = boxes,
            None => {
                self.index.insert(token.to_string(), self.samples.len());
                self.samples.push((token.to_string(), boxes));
            }
        }
    }

    pub fn sample_tokens(&self) -> impl Iterator<Item = &str> {
        self.samples.iter().map(|(t, _)| t.as_str())
    }

    /// The boxes of a sample; none for a sample not present.
    pub fn sample(&self, token: &str) -> &[EvalBox] {
        self.index.get(token).map(|&i| self.samples[i].1.as_slice()).unwrap_or(&[])
    }

    /// Every box, sample by sample (`EvalBoxes.all`).
    pub fn all(&self) -> impl Iterator<Item = &EvalBox> {
        self.samples.iter().flat_map(|(_, b)| b.iter())
    }

    pub fn len(&self) -> usize {
        self.samples.len()
    }

    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    fn boxes_mut(&mut self) -> impl Iterator<Item = &mut (String, Vec<EvalBox>)> {
        self.samples.iter_mut()
    }
}

/// The ground truth of the given samples as the devkit's `load_gt` reads it: every annotation
/// of a detection category, its velocity from the neighbouring annotations (`box_velocity`),
/// points = lidar + radar, the single attribute or none.
pub fn load_gt(nusc: &NuScenes, anns: &AnnotationTables, sample_tokens: &[String]) -> Result<EvalBoxes> {
    let mut out = EvalBoxes::default();
    for token in sample_tokens {
        let mut boxes = Vec::new();
        for ann in anns.of_sample(token) {
            let Some(class) = category_to_detection_name(anns.category(ann)) else { continue };
            let attribute_name = match ann.attribute_tokens.as_slice() {
                [] => String::new(),
                [a] => anns.attribute_name(a).to_string(),
                _ => return Err(DataError::Invalid(format!("sample_annotation {}: more than one attribute", ann.token))),
            };
            let v = anns.box_velocity(nusc, &ann.token)?;
            boxes.push(EvalBox {
                sample_token: token.clone(),
                translation: ann.translation,
                size: ann.size,
                rotation: ann.rotation,
                velocity: [v[0], v[1]],
                ego_translation: [0.0; 3],
                num_pts: ann.num_lidar_pts + ann.num_radar_pts,
                detection_name: class,
                detection_score: -1.0,
                attribute_name,
            });
        }
        out.add_sample(token, boxes);
    }
    Ok(out)
}

/// `add_center_dist` then `filter_eval_boxes`, for ground truth and predictions alike: the box
/// relative to the key frame's lidar ego pose, kept within its class range (strict), with
/// points (predictions have −1), and bicycles and motorcycles not parked in a bike rack.
pub fn filter_eval_boxes(nusc: &NuScenes, anns: &AnnotationTables, boxes: &mut EvalBoxes, cfg: &metric::DetectionConfig) -> Result<()> {
    for (token, list) in boxes.boxes_mut() {
        let ego = nusc.lidar_ego_translation(token)?;
        let racks: Vec<_> = anns.of_sample(token).into_iter().filter(|a| anns.category(a) == "static_object.bicycle_rack").collect();
        list.retain_mut(|b| {
            b.ego_translation = [b.translation[0] - ego[0], b.translation[1] - ego[1], b.translation[2] - ego[2]];
            if b.ego_dist() >= cfg.class_range[b.detection_name] || b.num_pts == 0 {
                return false;
            }
            let cycle = matches!(DETECTION_NAMES[b.detection_name], "bicycle" | "motorcycle");
            !(cycle && racks.iter().any(|r| point_in_box(r.translation, r.size, r.rotation, b.translation)))
        });
    }
    Ok(())
}

/// Scores a results file against a dataset split as the devkit's `DetectionEval` does: the
/// results must cover exactly the split's samples.
pub fn score_results(nusc: &NuScenes, split_samples: &[String], results: &std::path::Path) -> Result<metric::DetectionMetrics> {
    let cfg = metric::DetectionConfig::default();
    let (_, mut pred) = results::load_results(results, cfg.max_boxes_per_sample)?;
    let anns = AnnotationTables::open(nusc)?;
    let mut gt = load_gt(nusc, &anns, split_samples)?;
    let wanted: std::collections::HashSet<&str> = split_samples.iter().map(String::as_str).collect();
    let have: std::collections::HashSet<&str> = pred.sample_tokens().collect();
    if let Some(t) = wanted.difference(&have).next() {
        return Err(DataError::Invalid(format!(
            "{}: no entry for sample {t} of the split ({} of {} samples present; the benchmark needs every one, an empty list for none)",
            results.display(),
            wanted.intersection(&have).count(),
            wanted.len()
        )));
    }
    if let Some(t) = have.difference(&wanted).next() {
        return Err(DataError::Invalid(format!("{}: sample {t} is not in the split", results.display())));
    }
    filter_eval_boxes(nusc, &anns, &mut gt, &cfg)?;
    filter_eval_boxes(nusc, &anns, &mut pred, &cfg)?;
    Ok(metric::evaluate(&gt, &pred, &cfg))
}

/// `points_in_box` for one point: inside or on the faces of the box (centre, w l h, rotation).
pub fn point_in_box(center: [f64; 3], wlh: [f64; 3], rotation: [f64; 4], p: [f64; 3]) -> bool {
    let n = rotation.iter().map(|v| v * v).sum::<f64>().sqrt();
    let [w, x, y, z] = rotation.map(|v| v / n);
    // Rotation matrix columns: the box's length (x), width (y) and height (z) axes.
    let r = [
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y)],
        [2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x)],
        [2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)],
    ];
    let d = [p[0] - center[0], p[1] - center[1], p[2] - center[2]];
    let half = [wlh[1] / 2.0, wlh[0] / 2.0, wlh[2] / 2.0];
    (0..3).all(|axis| {
        let proj: f64 = (0..3).map(|i| r[i][axis] * d[i]).sum();
        proj.abs() <= half[axis]
    })
}
