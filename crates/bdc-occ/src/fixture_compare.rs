//! What every fixture checker shares (the single-frame `fixtures` and the 4D `fixtures4d`):
//! the elementwise tolerance and its verdict, the accumulating `Checker`, the argmax check
//! with its near-tie rule, and a whole-network fixture's calibration inputs. Its own module so
//! that the two checkers depend on it and not on each other.
use anyhow::{anyhow, Result};
use bdc_nn::burn::tensor::Tensor;
use bdc_nn::net::CameraGeometry;
use bdc_nn::state_dict::{Entry, StateDict};
use serde_json::Value;

/// Elementwise check `|got − ref| ≤ abs + rel·|ref|`.
#[derive(Debug, Clone, Copy)]
pub struct Tolerance {
    pub abs: f64,
    pub rel: f64,
}

/// The worst deviation of one compared tensor.
#[derive(Debug, Clone, Default)]
pub struct Deviation {
    pub max_abs: f64,
    pub max_rel: f64,
    pub violations: usize,
}

impl Deviation {
    pub fn merge(&mut self, other: &Deviation) {
        self.max_abs = self.max_abs.max(other.max_abs);
        self.max_rel = self.max_rel.max(other.max_rel);
        self.violations += other.violations;
    }
}

/// Compares `got` with `reference` elementwise.
pub fn compare(got: &[f32], reference: &[f32], tol: Tolerance) -> Deviation {
    let mut d = Deviation::default();
    for (&g, &r) in got.iter().zip(reference) {
        let (g, r) = (g as f64, r as f64);
        let diff = (g - r).abs();
        // A NaN difference is a failure too.
        let bad = diff.is_nan() || diff > tol.abs + tol.rel * r.abs();
        if bad {
            d.violations += 1;
        }
        d.max_abs = d.max_abs.max(if diff.is_nan() { f64::INFINITY } else { diff });
        if r.abs() > tol.abs {
            d.max_rel = d.max_rel.max(diff / r.abs());
        }
    }
    d
}

/// The verdict on one fixture.
#[derive(Debug, Clone)]
pub enum Outcome {
    Passed(Deviation),
    /// What failed, and the worst deviation seen.
    Failed(String, Deviation),
    /// A kind a later part of the project builds (whole networks); never counted as passed.
    Skipped(String),
}

pub fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default()
}

pub fn tolerance(json: &Value) -> Tolerance {
    let t = json.get("tolerance");
    let get = |k: &str, d: f64| t.and_then(|t| t.get(k)).and_then(Value::as_f64).unwrap_or(d);
    Tolerance { abs: get("abs", 1e-5), rel: get("rel", 1e-4) }
}

fn mat<const R: usize, const C: usize>(values: &[f32]) -> [[f64; C]; R] {
    let mut m = [[0.0; C]; R];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = values[i * C + j] as f64;
        }
    }
    m
}

/// Splits a `(B, N, …)` entry into per-sample, per-camera blocks of `block` values.
fn per_camera<T>(e: &Entry, block: usize, f: impl Fn(&[f32]) -> T) -> Vec<Vec<T>> {
    let (b, n) = (e.shape[0], e.shape[1]);
    (0..b).map(|bi| (0..n).map(|ni| f(&e.values[(bi * n + ni) * block..(bi * n + ni + 1) * block])).collect()).collect()
}

/// The seven `img_inputs` of a whole-network fixture as our calibration struct.
pub fn geometry_from_inputs(inputs: &StateDict) -> Result<CameraGeometry> {
    let get = |k: &str| inputs.get(k).ok_or_else(|| anyhow!("inputs lack `{k}`"));
    let bda = get("bda")?;
    Ok(CameraGeometry {
        sensor2egos: per_camera(get("sensor2egos")?, 16, mat::<4, 4>),
        ego2globals: per_camera(get("ego2globals")?, 16, mat::<4, 4>),
        intrins: per_camera(get("intrins")?, 9, mat::<3, 3>),
        post_rots: per_camera(get("post_rots")?, 9, mat::<3, 3>),
        post_trans: per_camera(get("post_trans")?, 3, |v| [v[0] as f64, v[1] as f64, v[2] as f64]),
        bda: (0..bda.shape[0]).map(|b| mat::<3, 3>(&bda.values[b * 9..(b + 1) * 9])).collect(),
    })
}

/// Records a failure `what` when `logits`' argmax differs from the fixture's `occ_argmax`
/// beyond near-ties (when the fixture has one).
pub fn check_argmax(c: &mut Checker, what: &str, logits: &[f32], outputs: &StateDict) {
    if let (Some(ref_logits), Some(ref_argmax)) = (outputs.get("occ_logits"), outputs.get("occ_argmax")) {
        let bad = argmax_mismatches(logits, ref_logits, ref_argmax, c.tol);
        if bad > 0 {
            c.failures.push(format!("{what}: {bad} voxel(s) differ beyond near-ties"));
        }
    }
}

/// Voxels whose argmax differs from the reference's beyond a near-tie (a reference gap within
/// tolerance may flip either way).
pub fn argmax_mismatches(logits: &[f32], ref_logits: &Entry, ref_argmax: &Entry, tol: Tolerance) -> usize {
    let classes = *ref_logits.shape.last().unwrap_or(&1);
    let mut bad = 0;
    for (v, (ours, theirs)) in logits.chunks(classes).zip(ref_logits.values.chunks(classes)).enumerate() {
        let mine = ours.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|x| x.0).unwrap_or(0);
        let reference = ref_argmax.values.get(v).copied().unwrap_or(-1.0) as usize;
        let gap = (theirs[reference.min(classes - 1)] - theirs[mine]).abs() as f64;
        if mine != reference && gap > tol.abs + tol.rel * theirs[mine].abs() as f64 {
            bad += 1;
        }
    }
    bad
}

/// Accumulates the comparisons of one fixture.
pub struct Checker {
    pub tol: Tolerance,
    pub failures: Vec<String>,
    pub total: Deviation,
    /// The names compared so far.
    pub compared: Vec<String>,
}

impl Checker {
    pub fn new(tol: Tolerance) -> Self {
        Self { tol, failures: Vec::new(), total: Deviation::default(), compared: Vec::new() }
    }

    pub fn check(&mut self, what: &str, got: &[f32], reference: &Entry) {
        self.compared.push(what.to_string());
        if got.len() != reference.values.len() {
            self.failures.push(format!("{what}: {} values, reference has {}", got.len(), reference.values.len()));
            return;
        }
        let d = compare(got, &reference.values, self.tol);
        if d.violations > 0 {
            self.failures.push(format!("{what}: {} element(s) out of tolerance, max abs {:.3e}", d.violations, d.max_abs));
        }
        self.total.merge(&d);
    }
}
