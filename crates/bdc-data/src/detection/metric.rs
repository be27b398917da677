//! The nuScenes detection metric exactly as the devkit computes it (`nuscenes.eval.detection`,
//! `DetectionEval` with `detection_cvpr_2019`; docs/bdc-det-spec.md §6): boxes filtered by class
//! range, points and bike racks; greedy matching by centre distance per class and threshold
//! (`accumulate`); the 101-point precision and the TP errors resampled by `np.interp` with the
//! devkit's own index rules; AP, TP errors, and NDS.
//!
//! Every step keeps the devkit's order of operations (the prediction order by score then index,
//! the first-nearest GT on ties, `np.interp`'s bracket choice on repeated recalls, the NaN-aware
//! cumulative means), so that the numbers agree with it to rounding, not just in spirit
//! (`scripts/check_det_devkit.py` compares them).
use super::{EvalBox, EvalBoxes, DETECTION_NAMES};
use serde::Serialize;

/// The `detection_cvpr_2019` configuration (the devkit's `configs/detection_cvpr_2019.json`).
#[derive(Debug, Clone, Serialize)]
pub struct DetectionConfig {
    /// Maximum ego distance (m, in the plane, strict) per class, in [`DETECTION_NAMES`] order.
    pub class_range: [f64; 10],
    pub dist_ths: Vec<f64>,
    /// The threshold whose matches the TP errors use.
    pub dist_th_tp: f64,
    pub min_recall: f64,
    pub min_precision: f64,
    pub max_boxes_per_sample: usize,
    pub mean_ap_weight: f64,
}

impl Default for DetectionConfig {
    fn default() -> Self {
        // car, truck, bus, trailer, construction_vehicle, pedestrian, motorcycle, bicycle,
        // traffic_cone, barrier.
        Self {
            class_range: [50.0, 50.0, 50.0, 50.0, 50.0, 40.0, 40.0, 40.0, 30.0, 30.0],
            dist_ths: vec![0.5, 1.0, 2.0, 4.0],
            dist_th_tp: 2.0,
            min_recall: 0.1,
            min_precision: 0.1,
            max_boxes_per_sample: 500,
            mean_ap_weight: 5.0,
        }
    }
}

/// The five true-positive error kinds, in the devkit's `TP_METRICS` order.
pub const TP_METRICS: [&str; 5] = ["trans_err", "scale_err", "orient_err", "vel_err", "attr_err"];

/// Recall points of the resampled curves (`DetectionMetricData.nelem`).
const NELEM: usize = 101;

/// One class at one distance threshold, resampled at 101 recalls (`DetectionMetricData`).
#[derive(Debug, Clone, PartialEq)]
pub struct MetricData {
    pub precision: Vec<f64>,
    pub confidence: Vec<f64>,
    /// The TP errors in [`TP_METRICS`] order.
    pub errors: [Vec<f64>; 5],
}

impl MetricData {
    fn no_predictions() -> Self {
        Self { precision: vec![0.0; NELEM], confidence: vec![0.0; NELEM], errors: std::array::from_fn(|_| vec![1.0; NELEM]) }
    }

    /// The last recall index with a positive confidence, 0 when none (`max_recall_ind`).
    fn max_recall_ind(&self) -> usize {
        self.confidence.iter().rposition(|&c| c != 0.0).unwrap_or(0)
    }
}

/// Everything `DetectionEval.evaluate` reports.
#[derive(Debug, Clone, Serialize)]
pub struct DetectionMetrics {
    /// AP per class (in [`DETECTION_NAMES`] order) per distance threshold.
    pub label_aps: Vec<Vec<f64>>,
    /// Mean over the thresholds, per class.
    pub mean_dist_aps: Vec<f64>,
    pub mean_ap: f64,
    /// Per class, the five TP errors ([`TP_METRICS`] order; NaN where the devkit says so).
    pub label_tp_errors: Vec<[f64; 5]>,
    /// NaN-skipping mean over classes: mATE, mASE, mAOE, mAVE, mAAE.
    pub tp_errors: [f64; 5],
    pub tp_scores: [f64; 5],
    pub nd_score: f64,
}

impl DetectionMetrics {
    /// The devkit's printout: the summary, then per class AP and the five TP errors.
    pub fn table(&self) -> String {
        let f = |v: f64| if v.is_nan() { "nan".to_string() } else { format!("{v:.4}") };
        let mut s = format!(
            "mAP: {}\nmATE: {}\nmASE: {}\nmAOE: {}\nmAVE: {}\nmAAE: {}\nNDS: {}\n\n",
            f(self.mean_ap),
            f(self.tp_errors[0]),
            f(self.tp_errors[1]),
            f(self.tp_errors[2]),
            f(self.tp_errors[3]),
            f(self.tp_errors[4]),
            f(self.nd_score)
        );
        s.push_str(&format!("{:<22}{:>8}{:>8}{:>8}{:>8}{:>8}{:>8}\n", "Object Class", "AP", "ATE", "ASE", "AOE", "AVE", "AAE"));
        for (c, name) in DETECTION_NAMES.iter().enumerate() {
            let e = self.label_tp_errors[c];
            s.push_str(&format!(
                "{:<22}{:>8}{:>8}{:>8}{:>8}{:>8}{:>8}\n",
                name,
                f(self.mean_dist_aps[c]),
                f(e[0]),
                f(e[1]),
                f(e[2]),
                f(e[3]),
                f(e[4])
            ));
        }
        s
    }

    /// As the devkit's `metrics_summary.json` names them.
    pub fn summary_json(&self) -> serde_json::Value {
        let per_class = |f: &dyn Fn(usize) -> serde_json::Value| -> serde_json::Map<String, serde_json::Value> {
            DETECTION_NAMES.iter().enumerate().map(|(c, n)| (n.to_string(), f(c))).collect()
        };
        let cfg = DetectionConfig::default();
        serde_json::json!({
            "label_aps": per_class(&|c| cfg.dist_ths.iter().zip(&self.label_aps[c]).map(|(t, ap)| (format!("{t:?}"), nan_null(*ap))).collect::<serde_json::Map<_, _>>().into()),
            "mean_dist_aps": per_class(&|c| nan_null(self.mean_dist_aps[c])),
            "mean_ap": nan_null(self.mean_ap),
            "label_tp_errors": per_class(&|c| TP_METRICS.iter().zip(self.label_tp_errors[c]).map(|(m, v)| (m.to_string(), nan_null(v))).collect::<serde_json::Map<_, _>>().into()),
            "tp_errors": TP_METRICS.iter().zip(self.tp_errors).map(|(m, v)| (m.to_string(), nan_null(v))).collect::<serde_json::Map<_, _>>(),
            "tp_scores": TP_METRICS.iter().zip(self.tp_scores).map(|(m, v)| (m.to_string(), nan_null(v))).collect::<serde_json::Map<_, _>>(),
            "nd_score": nan_null(self.nd_score),
        })
    }
}

/// JSON has no NaN; the devkit writes `NaN` (Python's json), we write `null`.
fn nan_null(v: f64) -> serde_json::Value {
    if v.is_finite() {
        serde_json::json!(v)
    } else {
        serde_json::Value::Null
    }
}

/// `np.interp(x, xp, fp, left, right)` for an ascending `xp` (repeats allowed), with numpy's
/// bracket rule: the last `j` with `xp[j] <= x`, `fp[j]` when `x == xp[j]`, and its NaN
/// fallbacks.
pub fn interp(x: f64, xp: &[f64], fp: &[f64], left: f64, right: f64) -> f64 {
    let n = xp.len();
    if x > xp[n - 1] {
        return right;
    }
    if x < xp[0] {
        return left;
    }
    let j = xp.partition_point(|&v| v <= x) - 1;
    if j == n - 1 || xp[j] == x {
        return fp[j];
    }
    let slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j]);
    let mut r = slope * (x - xp[j]) + fp[j];
    if r.is_nan() {
        r = slope * (x - xp[j + 1]) + fp[j + 1];
        if r.is_nan() && fp[j] == fp[j + 1] {
            r = fp[j];
        }
    }
    r
}

/// The devkit's NaN-aware cumulative mean: all NaN gives ones; otherwise NaNs are skipped, and
/// a prefix of only NaNs gives 0.
fn cummean(x: &[f64]) -> Vec<f64> {
    if x.iter().all(|v| v.is_nan()) {
        return vec![1.0; x.len()];
    }
    let (mut sum, mut count) = (0.0f64, 0u64);
    x.iter()
        .map(|&v| {
            if !v.is_nan() {
                sum += v;
                count += 1;
            }
            if count == 0 {
                0.0
            } else {
                sum / count as f64
            }
        })
        .collect()
}

fn center_distance(a: &EvalBox, b: &EvalBox) -> f64 {
    let (dx, dy) = (b.translation[0] - a.translation[0], b.translation[1] - a.translation[1]);
    (dx * dx + dy * dy).sqrt()
}

fn velocity_l2(gt: &EvalBox, pred: &EvalBox) -> f64 {
    let (dx, dy) = (pred.velocity[0] - gt.velocity[0], pred.velocity[1] - gt.velocity[1]);
    (dx * dx + dy * dy).sqrt()
}

/// Yaw of a quaternion (w, x, y, z) as the devkit takes it: the rotated x axis's heading in
/// the plane, after normalising (pyquaternion's `rotation_matrix`).
pub fn quaternion_yaw(q: [f64; 4]) -> f64 {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let [w, x, y, z] = q.map(|v| v / n);
    let r00 = 1.0 - 2.0 * (y * y + z * z);
    let r10 = 2.0 * (x * y + w * z);
    r10.atan2(r00)
}

fn angle_diff(x: f64, y: f64, period: f64) -> f64 {
    // Python's `%` takes the sign of the divisor.
    let mut d = (x - y + period / 2.0).rem_euclid(period) - period / 2.0;
    if d > std::f64::consts::PI {
        d -= 2.0 * std::f64::consts::PI;
    }
    d
}

fn scale_iou(gt: &EvalBox, pred: &EvalBox) -> f64 {
    let inter: f64 = (0..3).map(|i| gt.size[i].min(pred.size[i])).product();
    let (va, vb): (f64, f64) = (gt.size.iter().product(), pred.size.iter().product());
    inter / (va + vb - inter)
}

fn attr_err(gt: &EvalBox, pred: &EvalBox) -> f64 {
    if gt.attribute_name.is_empty() {
        f64::NAN
    } else {
        1.0 - (gt.attribute_name == pred.attribute_name) as u8 as f64
    }
}

/// `accumulate`: one class at one threshold.
pub fn accumulate(gt: &EvalBoxes, pred: &EvalBoxes, class: usize, dist_th: f64) -> MetricData {
    let npos = gt.all().filter(|b| b.detection_name == class).count();
    if npos == 0 {
        return MetricData::no_predictions();
    }
    let preds: Vec<&EvalBox> = pred.all().filter(|b| b.detection_name == class).collect();
    // `sorted((score, index))[::-1]`: score descending, the later index first on ties.
    let mut order: Vec<usize> = (0..preds.len()).collect();
    order.sort_by(|&a, &b| preds[b].detection_score.total_cmp(&preds[a].detection_score).then(b.cmp(&a)));
    let mut taken = std::collections::HashSet::new();
    let (mut tp, mut fp, mut conf) = (Vec::new(), Vec::new(), Vec::new());
    let mut matched: [Vec<f64>; 5] = Default::default();
    let mut match_conf = Vec::new();
    let period = if DETECTION_NAMES[class] == "barrier" { std::f64::consts::PI } else { 2.0 * std::f64::consts::PI };
    for &i in &order {
        let p = preds[i];
        let sample_gt = gt.sample(&p.sample_token);
        let mut min_dist = f64::INFINITY;
        let mut best = None;
        for (gi, g) in sample_gt.iter().enumerate() {
            if g.detection_name == class && !taken.contains(&(p.sample_token.as_str(), gi)) {
                let d = center_distance(g, p);
                if d < min_dist {
                    min_dist = d;
                    best = Some(gi);
                }
            }
        }
        let is_match = min_dist < dist_th;
        if let (true, Some(gi)) = (is_match, best) {
            taken.insert((p.sample_token.as_str(), gi));
            tp.push(1.0);
            fp.push(0.0);
            conf.push(p.detection_score);
            let g = &sample_gt[gi];
            matched[0].push(center_distance(g, p));
            matched[1].push(1.0 - scale_iou(g, p));
            matched[2].push(angle_diff(quaternion_yaw(g.rotation), quaternion_yaw(p.rotation), period).abs());
            matched[3].push(velocity_l2(g, p));
            matched[4].push(attr_err(g, p));
            match_conf.push(p.detection_score);
        } else {
            tp.push(0.0);
            fp.push(1.0);
            conf.push(p.detection_score);
        }
    }
    if match_conf.is_empty() {
        return MetricData::no_predictions();
    }
    let cum = |v: &[f64]| -> Vec<f64> {
        let mut s = 0.0;
        v.iter()
            .map(|x| {
                s += x;
                s
            })
            .collect()
    };
    let (tp, fp) = (cum(&tp), cum(&fp));
    let prec: Vec<f64> = tp.iter().zip(&fp).map(|(t, f)| t / (f + t)).collect();
    let rec: Vec<f64> = tp.iter().map(|t| t / npos as f64).collect();
    let rec_interp: Vec<f64> = linspace_0_1();
    let precision: Vec<f64> = rec_interp.iter().map(|&r| interp(r, &rec, &prec, prec[0], 0.0)).collect();
    let confidence: Vec<f64> = rec_interp.iter().map(|&r| interp(r, &rec, &conf, conf[0], 0.0)).collect();
    // Reversed so that np.interp sees ascending confidences.
    let xp: Vec<f64> = match_conf.iter().rev().copied().collect();
    let errors = matched.map(|m| {
        let fp_rev: Vec<f64> = cummean(&m).into_iter().rev().collect();
        let mut out: Vec<f64> = confidence.iter().rev().map(|&c| interp(c, &xp, &fp_rev, fp_rev[0], fp_rev[fp_rev.len() - 1])).collect();
        out.reverse();
        out
    });
    MetricData { precision, confidence, errors }
}

/// `np.linspace(0, 1, 101)`: numpy computes `i * step` with `step = 1/100` and sets the last
/// point to exactly 1.
fn linspace_0_1() -> Vec<f64> {
    let step = 1.0 / (NELEM - 1) as f64;
    let mut v: Vec<f64> = (0..NELEM).map(|i| i as f64 * step).collect();
    v[NELEM - 1] = 1.0;
    v
}

/// `calc_ap`: the mean of the precisions above the minimum recall, less the minimum precision,
/// renormalised.
pub fn calc_ap(md: &MetricData, min_recall: f64, min_precision: f64) -> f64 {
    let first = (100.0 * min_recall).round() as usize + 1;
    let prec = &md.precision[first..];
    let mean = prec.iter().map(|p| (p - min_precision).max(0.0)).sum::<f64>() / prec.len() as f64;
    mean / (1.0 - min_precision)
}

/// `calc_tp`: the mean error from the first recall above the minimum to the highest reached.
pub fn calc_tp(md: &MetricData, min_recall: f64, metric: usize) -> f64 {
    let first = (100.0 * min_recall).round() as usize + 1;
    let last = md.max_recall_ind();
    if last < first {
        return 1.0;
    }
    let v = &md.errors[metric][first..=last];
    v.iter().sum::<f64>() / v.len() as f64
}

/// The whole evaluation on boxes already filtered ([`super::filter_eval_boxes`]).
pub fn evaluate(gt: &EvalBoxes, pred: &EvalBoxes, cfg: &DetectionConfig) -> DetectionMetrics {
    let mut label_aps = Vec::new();
    let mut label_tp_errors = Vec::new();
    for (c, name) in DETECTION_NAMES.iter().enumerate() {
        let mut aps = Vec::new();
        let mut tp_data = None;
        for &th in &cfg.dist_ths {
            let md = accumulate(gt, pred, c, th);
            aps.push(calc_ap(&md, cfg.min_recall, cfg.min_precision));
            if th == cfg.dist_th_tp {
                tp_data = Some(md);
            }
        }
        let md = tp_data.expect("dist_th_tp is one of dist_ths");
        let errs: [f64; 5] = std::array::from_fn(|m| {
            let metric = TP_METRICS[m];
            let undefined = (*name == "traffic_cone" && matches!(metric, "attr_err" | "vel_err" | "orient_err"))
                || (*name == "barrier" && matches!(metric, "attr_err" | "vel_err"));
            if undefined {
                f64::NAN
            } else {
                calc_tp(&md, cfg.min_recall, m)
            }
        });
        label_aps.push(aps);
        label_tp_errors.push(errs);
    }
    let mean_dist_aps: Vec<f64> = label_aps.iter().map(|a| a.iter().sum::<f64>() / a.len() as f64).collect();
    let mean_ap = mean_dist_aps.iter().sum::<f64>() / mean_dist_aps.len() as f64;
    let tp_errors: [f64; 5] = std::array::from_fn(|m| {
        let v: Vec<f64> = label_tp_errors.iter().map(|e| e[m]).filter(|v| !v.is_nan()).collect();
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    });
    let tp_scores = tp_errors.map(|e| (1.0 - e).max(0.0));
    let nd_score = (cfg.mean_ap_weight * mean_ap + tp_scores.iter().sum::<f64>()) / (cfg.mean_ap_weight + tp_scores.len() as f64);
    DetectionMetrics { label_aps, mean_dist_aps, mean_ap, label_tp_errors, tp_errors, tp_scores, nd_score }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interp_follows_numpy_on_repeats_and_edges() {
        let xp = [0.1, 0.2, 0.2, 0.5];
        let fp = [1.0, 0.8, 0.6, 0.4];
        // numpy: np.interp([0, .1, .15, .2, .3, .5, .6], xp, fp, right=0) = [1, 1, .9, .6, .533.., .4, 0]
        assert_eq!(interp(0.0, &xp, &fp, 1.0, 0.0), 1.0);
        assert_eq!(interp(0.1, &xp, &fp, 1.0, 0.0), 1.0);
        assert!((interp(0.15, &xp, &fp, 1.0, 0.0) - 0.9).abs() < 1e-15);
        assert_eq!(interp(0.2, &xp, &fp, 1.0, 0.0), 0.6);
        assert!((interp(0.3, &xp, &fp, 1.0, 0.0) - (0.6 - 0.2 / 3.0)).abs() < 1e-15);
        assert_eq!(interp(0.5, &xp, &fp, 1.0, 0.0), 0.4);
        assert_eq!(interp(0.6, &xp, &fp, 1.0, 0.0), 0.0);
    }

    #[test]
    fn cummean_skips_nan_as_the_devkit_does() {
        let n = f64::NAN;
        assert_eq!(cummean(&[n, n]), vec![1.0, 1.0]);
        assert_eq!(cummean(&[n, 2.0, n, 4.0]), vec![0.0, 2.0, 2.0, 3.0]);
    }

    #[test]
    fn angles_wrap_like_python() {
        let pi = std::f64::consts::PI;
        assert!((angle_diff(0.1, -0.1, 2.0 * pi) - 0.2).abs() < 1e-15);
        assert!((angle_diff(pi - 0.1, -pi + 0.1, 2.0 * pi) + 0.2).abs() < 1e-12);
        // Barriers: half a turn apart is no error.
        assert!(angle_diff(pi / 2.0, -pi / 2.0, pi).abs() < 1e-12);
        let q = [(0.3f64).cos(), 0.0, 0.0, (0.3f64).sin()];
        assert!((quaternion_yaw(q) - 0.6).abs() < 1e-12);
    }
}
