//! The detector's data path (docs/bdc-det-spec.md §3–4): ground truth in the ego frame, BEV
//! augmentation of boxes, CenterPoint's targets, decoding, rotated NMS and the results records,
//! each against a property it must have or a value worked out from the authors' formulas.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_data::detection::boxes::{gt_boxes, limit_period, range_filter, BdaAugConf, BoxAug, DetBox, EGO_CAM};
use bdc_data::detection::decode::{decode, nms_rotated, rotated_iou, scale_nms, to_eval_boxes, DecodeConfig, TaskMaps};
use bdc_data::detection::results::{results_json, Meta};
use bdc_data::detection::targets::{center_targets, draw_heatmap_gaussian, gaussian_radius, TargetConfig, CODE_SIZE};
use bdc_data::detection::{score_results, EvalBoxes, DETECTION_NAMES};
use bdc_data::nuscenes::{AnnotationTables, NuScenes};
use bdc_data::synth::world::Rng;
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use scratch::{scratch, shared_scratch};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The config's class order (BEVDet's `class_names`), which differs from the devkit's.
fn class_names() -> Vec<String> {
    ["car", "truck", "construction_vehicle", "bus", "trailer", "barrier", "motorcycle", "bicycle", "pedestrian", "traffic_cone"]
        .iter()
        .map(|s| s.to_string())
        .collect()
}

fn world() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = shared_scratch("det-targets-world");
        let o = SynthOptions { preset: Preset::Tiny, scenes: 2, samples_per_scene: 3, seed: 5, val_fraction: 0.5, test_fraction: 0.0 };
        synthesize(&d, &o, &|_, _| {}).unwrap();
        d
    })
}

fn a_box(x: f64, y: f64, yaw: f64, label: usize) -> DetBox {
    DetBox { center: [x, y, 0.8], dims: [4.2, 1.9, 1.6], yaw, velocity: [2.0, -1.0], label, score: 1.0 }
}

/// The four BEV corners of a box (length along the heading).
fn corners(b: &DetBox) -> [[f64; 2]; 4] {
    let (s, c) = b.yaw.sin_cos();
    let (l, w) = (b.dims[0] / 2.0, b.dims[1] / 2.0);
    [[l, w], [l, -w], [-l, -w], [-l, w]].map(|[a, d]| [b.center[0] + c * a - s * d, b.center[1] + s * a + c * d])
}

#[test]
fn ground_truth_in_the_ego_frame_goes_back_to_the_global_annotation() {
    let nusc = NuScenes::open(world(), "v1.0-synth").unwrap();
    let anns = AnnotationTables::open(&nusc).unwrap();
    let names = class_names();
    let samples = nusc.split_samples("val", None).unwrap();
    let mut checked = 0;
    let mut pred = EvalBoxes::default();
    for token in &samples {
        let info = nusc.sample_info(token).unwrap();
        let boxes = gt_boxes(&nusc, &anns, &info, &names).unwrap();
        let cam = info.cameras.iter().find(|c| c.channel == EGO_CAM).unwrap();
        // The results records move the boxes back (bottom-centre z, as the detector gives them).
        let mut bottom = boxes.clone();
        for b in &mut bottom {
            b.center[2] -= b.dims[2] / 2.0;
        }
        let back = to_eval_boxes(token, &bottom, &names, &cam.ego2global);
        assert_eq!(back.len(), boxes.len(), "every config class is a devkit class");
        let theirs: Vec<_> = anns.of_sample(token).into_iter().filter(|a| a.num_lidar_pts + a.num_radar_pts > 0).collect();
        for (b, e) in boxes.iter().zip(&back) {
            assert!(names[b.label] == DETECTION_NAMES[e.detection_name]);
            let ann = theirs
                .iter()
                .find(|a| (0..2).all(|i| (a.translation[i] - e.translation[i]).abs() < 1e-6))
                .unwrap_or_else(|| panic!("no annotation at {:?}", e.translation));
            assert!((ann.translation[2] - ann.size[2] / 2.0 - e.translation[2]).abs() < 1e-6, "z is the bottom centre");
            assert!((0..3).all(|i| (ann.size[i] - e.size[i]).abs() < 1e-9), "{:?} vs {:?}", ann.size, e.size);
            // The same heading (q and −q are one rotation).
            let dot: f64 = (0..4).map(|i| ann.rotation[i] * e.rotation[i]).sum();
            assert!((dot.abs() - 1.0).abs() < 1e-9, "{:?} vs {:?}", ann.rotation, e.rotation);
            checked += 1;
        }
        pred.add_sample(
            token,
            back.into_iter()
                .enumerate()
                .map(|(i, mut e)| {
                    e.detection_score = 0.9 - 1e-3 * i as f64;
                    e
                })
                .collect(),
        );
    }
    assert!(checked > 10, "{checked} boxes");
    // Predicting the ground truth this way scores perfect AP and no translation error.
    let dir = scratch("det-roundtrip");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("results_nusc.json");
    std::fs::write(&path, results_json(&Meta::default(), &pred)).unwrap();
    let m = score_results(&nusc, &samples, &path).unwrap();
    for (c, name) in DETECTION_NAMES.iter().enumerate() {
        if m.mean_dist_aps[c] > 0.0 {
            assert!((m.mean_dist_aps[c] - 1.0).abs() < 1e-9, "{name}\n{}", m.table());
            assert!(m.label_tp_errors[c][0] < 1e-6, "ATE {}", m.table());
        }
    }
    assert!(m.mean_ap > 0.2, "{}", m.table());
}

#[test]
fn the_bev_augmentation_moves_boxes_as_it_moves_points() {
    let mut rng = Rng::new(3);
    for _ in 0..50 {
        let aug = BdaAugConf::BEVDET.sample(&mut rng);
        assert!(aug.rotate_deg.abs() <= 22.5 && (0.95..=1.05).contains(&aug.scale));
        let b = a_box(rng.f() * 60.0 - 30.0, rng.f() * 60.0 - 30.0, rng.f() * 6.0 - 3.0, 0);
        let mut moved = [b];
        aug.apply(&mut moved);
        let m = aug.matrix();
        let want: Vec<[f64; 2]> = corners(&b).iter().map(|p| [m[0][0] * p[0] + m[0][1] * p[1], m[1][0] * p[0] + m[1][1] * p[1]]).collect();
        // The augmented box's corners are the matrix's images of the original's (as a set: a
        // flip reverses their order).
        for p in corners(&moved[0]) {
            assert!(want.iter().any(|q| (p[0] - q[0]).hypot(p[1] - q[1]) < 1e-9), "{aug:?}: corner {p:?} not in {want:?}");
        }
        // Velocity is a displacement: it moves with the matrix as well.
        let v = [m[0][0] * 2.0 - m[0][1], m[1][0] * 2.0 - m[1][1]];
        assert!((moved[0].velocity[0] - v[0]).abs() < 1e-12 && (moved[0].velocity[1] - v[1]).abs() < 1e-12);
        // The heading vector too (the front corners stay the front).
        let (s, c) = moved[0].yaw.sin_cos();
        let (s0, c0) = b.yaw.sin_cos();
        let h = [m[0][0] * c0 + m[0][1] * s0, m[1][0] * c0 + m[1][1] * s0];
        let n = h[0].hypot(h[1]);
        assert!((c - h[0] / n).abs() < 1e-9 && (s - h[1] / n).abs() < 1e-9, "{aug:?}");
    }
    assert_eq!(BoxAug::IDENTITY.matrix(), [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
}

#[test]
fn the_range_filter_is_strict_and_wraps_the_yaw() {
    let boxes = vec![a_box(51.2, 0.0, 0.0, 0), a_box(51.19, -51.19, 4.0, 0), a_box(-60.0, 0.0, 0.0, 0)];
    let kept = range_filter(boxes, [-51.2, -51.2, 51.2, 51.2]);
    assert_eq!(kept.len(), 1);
    assert!((kept[0].yaw - (4.0 - 2.0 * std::f64::consts::PI)).abs() < 1e-12);
    for v in [-7.0, -3.2, 0.0, 3.1, 3.2, 9.0] {
        let w = limit_period(v, 0.5, 2.0 * std::f64::consts::PI);
        assert!(
            (-std::f64::consts::PI..std::f64::consts::PI).contains(&w) && ((w - v) / (2.0 * std::f64::consts::PI)).fract().abs() < 1e-9
        );
    }
}

/// CornerNet's radius as the authors' `gaussian_radius` computes it: the smallest of its three
/// roots, which for these boxes is the third; and the Gaussian peaks drawn around a cell.
#[test]
fn gaussian_radius_and_peaks() {
    // r3 = (b3 + sqrt(b3² − 4 a3 c3)) / 2 with a3 = 0.4, b3 = −0.6, c3 = −1.8 (h = 1, w = 2).
    let r3 = (-0.6 + (0.36f64 + 4.0 * 0.4 * 1.8).sqrt()) / 2.0;
    assert!((gaussian_radius(1.0, 2.0, 0.1) - r3).abs() < 1e-12);
    // A large box takes the third root too, growing with the box.
    assert!(gaussian_radius(10.0, 10.0, 0.1) > gaussian_radius(5.0, 5.0, 0.1));
    let (w, h) = (9usize, 7usize);
    let mut map = vec![0.0f32; w * h];
    draw_heatmap_gaussian(&mut map, [w, h], [1, 3], 2);
    assert_eq!(map[3 * w + 1], 1.0, "the peak is exactly 1");
    // σ = 5/6: one cell off is exp(−1/(2σ²)).
    let one = (-1.0f64 / (2.0 * (5.0f64 / 6.0).powi(2))).exp() as f32;
    assert_eq!(map[3 * w + 2], one);
    assert_eq!(map[3 * w], one, "clipped at the left border, still drawn");
    assert_eq!(map[3 * w + 4], 0.0, "beyond the radius");
    // A second peak keeps the maximum.
    draw_heatmap_gaussian(&mut map, [w, h], [3, 3], 2);
    assert_eq!(map[3 * w + 1], 1.0);
    assert_eq!(map[3 * w + 3], 1.0);
    assert!(map[3 * w + 2] >= one);
}

fn target_config() -> TargetConfig {
    TargetConfig {
        origin: [-51.2, -51.2],
        voxel_size: [0.1, 0.1],
        out_size_factor: 8,
        map: [128, 128],
        max_objs: 3,
        min_radius: 2,
        gaussian_overlap: 0.1,
        classes: 10,
    }
}

#[test]
fn center_targets_write_cell_offset_log_size_and_heading() {
    let cfg = target_config();
    let b = DetBox { center: [1.0, -2.5, 0.7], dims: [4.0, 2.0, 1.5], yaw: 0.3, velocity: [1.5, -0.5], label: 8, score: 1.0 };
    let off = a_box(70.0, 0.0, 0.0, 0);
    let t = center_targets(&[b, off, b, b, b], &cfg);
    assert_eq!(t.dims, [10, 128, 128]);
    // (1 + 51.2) / 0.8 = 65.25, (−2.5 + 51.2) / 0.8 = 60.875.
    assert_eq!(t.ind[0], 60 * 128 + 65);
    let code = &t.anno_box[..CODE_SIZE];
    let want = [0.25, 0.875, 0.7, 4f64.ln(), 2f64.ln(), 1.5f64.ln(), 0.3f64.sin(), 0.3f64.cos(), 1.5, -0.5];
    for (g, w) in code.iter().zip(want) {
        assert!((*g as f64 - w).abs() < 1e-6, "{code:?} vs {want:?}");
    }
    assert_eq!(t.mask, vec![1.0, 0.0, 1.0], "the box off the map has no slot; at most max_objs slots");
    assert_eq!(t.heatmap[8 * 128 * 128 + 60 * 128 + 65], 1.0);
    assert_eq!(t.positives(), 1, "the same cell twice is one positive");
    assert_eq!(t.objects(), 2);
    assert!(t.heatmap[..8 * 128 * 128].iter().all(|&v| v == 0.0), "only the box's class");
}

fn decode_config() -> DecodeConfig {
    DecodeConfig {
        pc_range: [-51.2, -51.2],
        voxel_size: [0.1, 0.1],
        out_size_factor: 8,
        post_center_range: [-61.2, -61.2, -10.0, 61.2, 61.2, 10.0],
        max_num: 500,
        score_threshold: 0.1,
        nms_thr: 0.2,
        pre_max_size: 1000,
        post_max_size: 500,
        nms_rescale_factor: vec![1.0, 0.7, 0.7, 0.4, 0.55, 1.1, 1.0, 1.0, 1.5, 3.5],
    }
}

#[test]
fn decoding_inverts_the_targets() {
    let tc = target_config();
    let (w, h) = (128, 128);
    let hw = w * h;
    let b = DetBox { center: [10.3, -20.1, 0.9], dims: [4.5, 1.9, 1.7], yaw: -2.0, velocity: [3.0, 0.5], label: 0, score: 1.0 };
    let t = center_targets(&[b], &tc);
    // Maps that hold the box's code at its cell, and a confident heatmap there.
    let mut maps: Vec<Vec<f32>> = [2, 1, 3, 2, 2].iter().map(|&c| vec![0.0f32; c * hw]).collect();
    let cell = t.ind[0] as usize;
    let code = &t.anno_box[..CODE_SIZE];
    let mut k = 0;
    for (g, m) in maps.iter_mut().enumerate() {
        for c in 0..m.len() / hw {
            m[c * hw + cell] = code[k];
            // The next cell: a box of the car's size and heading, 0.7 m from it.
            if g == 2 || g == 3 {
                m[c * hw + cell + 1] = code[k];
            }
            k += 1;
        }
    }
    let mut heat = vec![-10.0f32; 10 * hw];
    heat[cell] = 3.0;
    heat[2 * hw + cell + 1] = -1.0; // a weak construction vehicle there (sigmoid 0.27)
    let m =
        TaskMaps { reg: &maps[0], height: &maps[1], dim: &maps[2], rot: &maps[3], vel: &maps[4], heatmap: &heat, classes: 10, map: [w, h] };
    let found = decode(&m, &decode_config());
    assert_eq!(found.len(), 2, "two cells above the 0.1 threshold");
    let d = found[0];
    assert_eq!((d.label, found[1].label), (0, 2));
    assert!((d.score - 1.0 / (1.0 + (-3.0f64).exp())).abs() < 1e-6);
    for i in 0..3 {
        assert!((d.center[i] - b.center[i]).abs() < 1e-4 && (d.dims[i] - b.dims[i]).abs() < 1e-4, "{d:?} vs {b:?}");
    }
    assert!((d.yaw - b.yaw).abs() < 1e-5 && (d.velocity[0] - 3.0).abs() < 1e-6);
    // The other box overlaps the car (IoU about 0.4 with its size scaled by 0.7): one task,
    // class-agnostic NMS keeps the car only.
    let kept = scale_nms(&found, &decode_config());
    assert_eq!(kept.len(), 1);
    assert!((kept[0].center[2] - (b.center[2] - b.dims[2] / 2.0)).abs() < 1e-4, "bottom-centre z after NMS");
}

#[test]
fn rotated_iou_and_nms() {
    let a = [0.0, 0.0, 4.0, 2.0, 0.0];
    assert!((rotated_iou(a, a) - 1.0).abs() < 1e-12);
    assert_eq!(rotated_iou(a, [10.0, 0.0, 4.0, 2.0, 0.0]), 0.0);
    // Shifted by 2 m along x: the intersection is 2 × 2, the union 16 − 4.
    assert!((rotated_iou(a, [2.0, 0.0, 4.0, 2.0, 0.0]) - 4.0 / 12.0).abs() < 1e-12);
    // A half turn is the same box; a quarter turn of a square too.
    assert!((rotated_iou(a, [0.0, 0.0, 4.0, 2.0, std::f64::consts::PI]) - 1.0).abs() < 1e-9);
    let sq = [1.0, 1.0, 2.0, 2.0, 0.0];
    assert!((rotated_iou(sq, [1.0, 1.0, 2.0, 2.0, std::f64::consts::FRAC_PI_2]) - 1.0).abs() < 1e-9);
    // A square and itself turned 45°: the octagon of area 8(√2 − 1) over 8 − that.
    let oct = 8.0 * (2f64.sqrt() - 1.0);
    assert!((rotated_iou(sq, [1.0, 1.0, 2.0, 2.0, std::f64::consts::FRAC_PI_4]) - oct / (8.0 - oct)).abs() < 1e-9);
    // A 4 × 2 box across a 4 × 2 box (a cross): 2 × 2 over 16 − 4.
    assert!((rotated_iou(a, [0.0, 0.0, 4.0, 2.0, std::f64::consts::FRAC_PI_2]) - 4.0 / 12.0).abs() < 1e-9);
    let boxes = [a, [0.5, 0.0, 4.0, 2.0, 0.1], [2.0, 0.0, 4.0, 2.0, 0.0], [20.0, 0.0, 1.0, 1.0, 0.0]];
    let scores = [0.5, 0.9, 0.3, 0.1];
    // 1 (best) suppresses 0 (IoU ≈ 0.75); 2 overlaps 1 by ≈ 0.38 > 0.2; 3 stands alone.
    assert_eq!(nms_rotated(&boxes, &scores, 0.2, 1000, 500), vec![1, 3]);
    assert_eq!(nms_rotated(&boxes, &scores, 0.5, 1000, 500), vec![1, 2, 3]);
    assert_eq!(nms_rotated(&boxes, &scores, 0.2, 1, 500), vec![1], "pre_max_size");
    assert_eq!(nms_rotated(&boxes, &scores, 0.5, 1000, 2), vec![1, 2], "post_max_size");
}

#[test]
fn scale_nms_suppresses_close_small_objects_by_their_scaled_size() {
    // Two pedestrians 0.7 m apart: 0.6 × 0.6 m boxes do not overlap, scaled by 1.5 they do
    // (0.9 m boxes overlap by 0.2 × 0.9, IoU 0.18/1.44 < 0.2, still kept); 0.4 m apart they go.
    let ped = |x: f64, score: f64| DetBox { center: [x, 0.0, 0.5], dims: [0.6, 0.6, 1.7], yaw: 0.0, velocity: [0.0; 2], label: 8, score };
    let cfg = decode_config();
    assert_eq!(scale_nms(&[ped(0.0, 0.9), ped(0.7, 0.8)], &cfg).len(), 2);
    let kept = scale_nms(&[ped(0.0, 0.9), ped(0.4, 0.8)], &cfg);
    assert_eq!(kept.len(), 1);
    assert!((kept[0].dims[0] - 0.6).abs() < 1e-12, "the kept box keeps its own size");
    // 0.45 m apart: unscaled (a class factor of 1) they overlap by IoU 0.09/0.63 and both stay,
    // scaled by 1.5 by 0.405/1.215 and one goes.
    let mut one = cfg.clone();
    one.nms_rescale_factor = vec![1.0; 10];
    assert_eq!(scale_nms(&[ped(0.0, 0.9), ped(0.45, 0.8)], &one).len(), 2);
    assert_eq!(scale_nms(&[ped(0.0, 0.9), ped(0.45, 0.8)], &cfg).len(), 1);
}
