//! The detection ground truth the synthetic world writes (nuScenes' annotation tables, read
//! back the devkit's way), the results file, and the metric on cases worked out by hand from
//! the devkit's definitions (docs/bdc-det-spec.md §6). The metric against the devkit itself, on
//! thousands of boxes, is `crates/bdc-occ/tests/det_devkit.rs`.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_data::detection::metric::{accumulate, calc_ap, calc_tp, evaluate, DetectionConfig};
use bdc_data::detection::results::{load_results, results_json, Meta};
use bdc_data::detection::{detection_index, load_gt, point_in_box, score_results, EvalBox, EvalBoxes, DETECTION_NAMES};
use bdc_data::nuscenes::{AnnotationTables, NuScenes};
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use scratch::{scratch, shared_scratch};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn world() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = shared_scratch("det-world");
        let o = SynthOptions { preset: Preset::Tiny, scenes: 2, samples_per_scene: 3, seed: 11, val_fraction: 0.5, test_fraction: 0.0 };
        synthesize(&d, &o, &|_, _| {}).unwrap();
        d
    })
}

fn open() -> NuScenes {
    NuScenes::open(world(), "v1.0-synth").unwrap()
}

fn car(token: &str, x: f64, score: f64, attr: &str) -> EvalBox {
    EvalBox {
        sample_token: token.into(),
        translation: [x, 0.0, 1.0],
        size: [2.0, 4.0, 1.5],
        rotation: [1.0, 0.0, 0.0, 0.0],
        velocity: [1.0, 0.0],
        ego_translation: [x, 0.0, 1.0],
        num_pts: -1,
        detection_name: detection_index("car").unwrap(),
        detection_score: score,
        attribute_name: attr.into(),
    }
}

#[test]
fn the_world_annotates_its_objects_with_exact_velocities() {
    let nusc = open();
    let anns = AnnotationTables::open(&nusc).unwrap();
    let samples = nusc.split_samples("train", None).unwrap();
    let gt = load_gt(&nusc, &anns, &samples).unwrap();
    let all: Vec<&EvalBox> = gt.all().collect();
    assert!(all.len() > 20, "a street has objects: {} boxes", all.len());
    let classes: std::collections::HashSet<usize> = all.iter().map(|b| b.detection_name).collect();
    assert!(classes.contains(&detection_index("car").unwrap()) && classes.contains(&detection_index("pedestrian").unwrap()), "{classes:?}");
    assert!(all.iter().any(|b| b.num_pts > 0) && all.iter().any(|b| b.num_pts == 0), "some boxes are hit by the lidar, some hidden");
    // The world's objects move at constant velocity, so box_velocity gives it exactly; the
    // parked ones stand still and the moving vehicles drive along the street (±x).
    // An object annotated in one key frame only has no velocity (NaN), as in the devkit.
    let moving: Vec<_> = all.iter().filter(|b| b.attribute_name == "vehicle.moving" && !b.velocity[0].is_nan()).collect();
    assert!(!moving.is_empty());
    for b in &moving {
        assert!(b.velocity[0].abs() >= 2.9 && b.velocity[1].abs() < 1e-9, "{:?}", b.velocity);
    }
    for b in all.iter().filter(|b| b.attribute_name == "vehicle.parked" && !b.velocity[0].is_nan()) {
        assert!(b.velocity.iter().all(|v| v.abs() < 1e-9), "{:?}", b.velocity);
    }
    // Sizes are w l h: a car is longer than wide.
    for b in all.iter().filter(|b| b.detection_name == detection_index("car").unwrap()) {
        assert!(b.size[1] > b.size[0], "{:?}", b.size);
    }
}

#[test]
fn perfect_predictions_score_one_per_present_class() {
    let nusc = open();
    let anns = AnnotationTables::open(&nusc).unwrap();
    let samples = nusc.split_samples("val", None).unwrap();
    let gt = load_gt(&nusc, &anns, &samples).unwrap();
    let mut pred = EvalBoxes::default();
    for t in gt.sample_tokens() {
        // Boxes no lidar point fell on are not scored (the devkit drops such ground truth), so
        // predicting them would be false positives.
        let boxes = gt
            .sample(t)
            .iter()
            .filter(|b| b.num_pts > 0)
            .enumerate()
            .map(|(i, b)| EvalBox {
                detection_score: 0.9 - 0.001 * i as f64,
                num_pts: -1,
                velocity: b.velocity.map(|v| if v.is_nan() { 0.0 } else { v }),
                ..b.clone()
            })
            .collect();
        pred.add_sample(t, boxes);
    }
    let dir = scratch("det-perfect");
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("results_nusc.json");
    std::fs::write(&path, results_json(&Meta::default(), &pred)).unwrap();
    let m = score_results(&nusc, &samples, &path).unwrap();
    let mut present = 0;
    for (c, name) in DETECTION_NAMES.iter().enumerate() {
        if m.mean_dist_aps[c] > 0.0 {
            present += 1;
            assert!((m.mean_dist_aps[c] - 1.0).abs() < 1e-12, "{name}: AP {}", m.mean_dist_aps[c]);
            assert!(m.label_tp_errors[c][0].abs() < 1e-12 && m.label_tp_errors[c][1].abs() < 1e-12, "{:?}", m.label_tp_errors[c]);
        }
    }
    assert!(present >= 3, "several classes within range in the val scene:\n{}", m.table());
    assert!(m.nd_score > 0.5 && m.nd_score <= 1.0, "{}", m.table());
    // A missing sample is refused, naming it.
    let mut partial = EvalBoxes::default();
    for t in pred.sample_tokens().skip(1) {
        partial.add_sample(t, pred.sample(t).to_vec());
    }
    let path2 = dir.join("partial.json");
    std::fs::write(&path2, results_json(&Meta::default(), &partial)).unwrap();
    let e = score_results(&nusc, &samples, &path2).unwrap_err().to_string();
    assert!(e.contains("no entry for sample") && e.contains(&samples[0]), "{e}");
}

/// One ground-truth car and two predictions: 3 m off with the higher score, exact with the
/// lower. At 0.5–2 m the first is a false positive: precision 0 then 0.5 at recall 1, which
/// np.interp spreads as 0.5·r, so AP = Σ_{i=21..100}(0.005 i − 0.1) / 90 / 0.9 = 0.2. At 4 m
/// the first matches and the second is a duplicate: recall 1 twice, precision 1 below it and
/// 0.5 at r = 1 (numpy takes the last of equal abscissae), AP = (89·0.9 + 0.4)/90/0.9 = 80.5/81,
/// and its TP errors are the first box's: 3 m off, wrong attribute.
#[test]
fn the_metric_matches_a_case_worked_by_hand() {
    let mut gt = EvalBoxes::default();
    gt.add_sample("s", vec![EvalBox { detection_score: -1.0, num_pts: 5, ..car("s", 10.0, 0.0, "vehicle.moving") }]);
    let mut pred = EvalBoxes::default();
    pred.add_sample("s", vec![car("s", 13.0, 0.9, "vehicle.parked"), car("s", 10.0, 0.5, "vehicle.moving")]);
    let c = detection_index("car").unwrap();
    for th in [0.5, 1.0, 2.0] {
        let md = accumulate(&gt, &pred, c, th);
        assert!((calc_ap(&md, 0.1, 0.1) - 0.2).abs() < 1e-12, "{th}: {}", calc_ap(&md, 0.1, 0.1));
        for m in 0..5 {
            assert_eq!(calc_tp(&md, 0.1, m), 0.0);
        }
    }
    let md = accumulate(&gt, &pred, c, 4.0);
    assert!((calc_ap(&md, 0.1, 0.1) - 80.5 / 81.0).abs() < 1e-12, "{}", calc_ap(&md, 0.1, 0.1));
    assert!((calc_tp(&md, 0.1, 0) - 3.0).abs() < 1e-12);
    assert_eq!(calc_tp(&md, 0.1, 4), 1.0);
    let m = evaluate(&gt, &pred, &DetectionConfig::default());
    let ap = (0.2 * 3.0 + 80.5 / 81.0) / 4.0;
    assert!((m.mean_dist_aps[c] - ap).abs() < 1e-12 && (m.mean_ap - ap / 10.0).abs() < 1e-12);
    // Classes without ground truth: AP 0 and TP errors 1 (traffic cones' orientation, velocity
    // and attribute and barriers' velocity and attribute are undefined: NaN).
    let cone = detection_index("traffic_cone").unwrap();
    assert_eq!(m.label_tp_errors[cone][0], 1.0);
    assert!(m.label_tp_errors[cone][2].is_nan() && m.label_tp_errors[detection_index("barrier").unwrap()][3].is_nan());
    // NDS = (5 mAP + Σ (1 − mean TP error)) / 10, the means skipping NaN.
    let nds = (5.0 * m.mean_ap + m.tp_errors.iter().map(|e| (1.0 - e).max(0.0)).sum::<f64>()) / 10.0;
    assert!((m.nd_score - nds).abs() < 1e-15);
}

#[test]
fn results_files_round_trip_and_bad_records_are_named() {
    let dir = scratch("det-results");
    std::fs::create_dir_all(&dir).unwrap();
    let mut boxes = EvalBoxes::default();
    boxes.add_sample("b", vec![car("b", 1.0, 0.3, "")]);
    boxes.add_sample("a", vec![car("a", 2.0, 0.7, "vehicle.moving"), car("a", 3.0, 0.2, "")]);
    let p = dir.join("r.json");
    std::fs::write(&p, results_json(&Meta::default(), &boxes)).unwrap();
    let (meta, back) = load_results(&p, 500).unwrap();
    assert_eq!(meta, Meta::default());
    // File order is kept (it decides ties in matching), not sorted.
    assert_eq!(back.sample_tokens().collect::<Vec<_>>(), ["b", "a"]);
    assert_eq!(back.sample("a")[0].translation, [2.0, 0.0, 1.0]);
    let text = std::fs::read_to_string(&p).unwrap();
    for (bad, expect) in [
        (text.replace("\"car\"", "\"sedan\""), "detection_name `sedan`"),
        (text.replace("\"vehicle.moving\"", "\"vehicle.flying\""), "attribute_name `vehicle.flying`"),
        (text.replacen("[2.0,4.0,1.5]", "[2.0,0.0,1.5]", 1), "size"),
        (text.replacen("[1.0,0.0,0.0,0.0]", "[0.0,0.0,0.0,0.0]", 1), "rotation"),
        (text.replacen("[1.0,0.0]", "[1.0]", 1), "`velocity` has 1 values"),
        (text.replacen("\"sample_token\":\"a\"", "\"sample_token\":\"c\"", 1), "differs from its key"),
        (text.replace("\"meta\"", "\"meat\""), "detection results"),
    ] {
        std::fs::write(&p, bad).unwrap();
        let e = format!("{:#}", anyhow_like(load_results(&p, 500).unwrap_err()));
        assert!(e.contains(expect) && e.contains("r.json"), "{expect}: {e}");
    }
    std::fs::write(&p, results_json(&Meta::default(), &boxes)).unwrap();
    let e = load_results(&p, 1).unwrap_err().to_string();
    assert!(e.contains("more than the benchmark's 1"), "{e}");
}

/// The error with its sources, as the binary prints it.
fn anyhow_like(e: bdc_data::DataError) -> String {
    let mut s = e.to_string();
    let mut src = std::error::Error::source(&e);
    while let Some(x) = src {
        s.push_str(": ");
        s.push_str(&x.to_string());
        src = x.source();
    }
    s
}

#[test]
fn points_in_a_rotated_box() {
    // A 1 m wide, 4 m long rack turned 90°: its length runs along y.
    let q = [std::f64::consts::FRAC_PI_4.cos(), 0.0, 0.0, std::f64::consts::FRAC_PI_4.sin()];
    assert!(point_in_box([0.0, 0.0, 0.5], [1.0, 4.0, 1.0], q, [0.0, 1.9, 0.5]));
    assert!(!point_in_box([0.0, 0.0, 0.5], [1.0, 4.0, 1.0], q, [1.9, 0.0, 0.5]));
    assert!(!point_in_box([0.0, 0.0, 0.5], [1.0, 4.0, 1.0], q, [0.0, 0.0, 1.2]));
}
