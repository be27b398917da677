//! The devkit's results file (`results_nusc.json`): `{"meta": {...}, "results": {sample_token:
//! [box, ...]}}`, each box with `sample_token`, `translation`, `size` (w, l, h), `rotation`
//! (w, x, y, z), `velocity`, `detection_name`, `detection_score`, `attribute_name`, global frame.
//! Read in file order (the devkit's dict order, which decides ties in matching) and checked box
//! by box as `DetectionBox` checks them, with the sample and index named in the error.
use super::{detection_index, EvalBox, EvalBoxes, ATTRIBUTE_NAMES, DETECTION_NAMES};
use crate::error::{io_err, DataError, Result};
use serde::de::{MapAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize};
use std::path::Path;

/// One record as the file holds it.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ResultRecord {
    pub sample_token: String,
    pub translation: Vec<f64>,
    pub size: Vec<f64>,
    pub rotation: Vec<f64>,
    pub velocity: Vec<f64>,
    pub detection_name: String,
    pub detection_score: f64,
    pub attribute_name: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ego_translation: Option<Vec<f64>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_pts: Option<i64>,
}

/// The `meta` block: which sensors the method used.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Meta {
    pub use_camera: bool,
    pub use_lidar: bool,
    pub use_radar: bool,
    pub use_map: bool,
    pub use_external: bool,
}

impl Default for Meta {
    /// A camera-only method, as BEVDet is.
    fn default() -> Self {
        Self { use_camera: true, use_lidar: false, use_radar: false, use_map: false, use_external: false }
    }
}

/// `results` in file order.
struct Ordered(Vec<(String, Vec<ResultRecord>)>);

impl<'de> Deserialize<'de> for Ordered {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Ordered;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object of sample token → list of boxes")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> std::result::Result<Ordered, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = m.next_entry::<String, Vec<ResultRecord>>()? {
                    out.push((k, v));
                }
                Ok(Ordered(out))
            }
        }
        d.deserialize_map(V)
    }
}

#[derive(Deserialize)]
struct File {
    meta: Meta,
    results: Ordered,
}

fn array<const N: usize>(v: &[f64], field: &str, at: &str) -> Result<[f64; N]> {
    let a: [f64; N] = v.try_into().map_err(|_| DataError::Invalid(format!("{at}: `{field}` has {} values, expected {N}", v.len())))?;
    Ok(a)
}

/// Checks one record and makes it a box (`DetectionBox.__init__`'s assertions, plus sizes > 0
/// and a non-zero rotation, which the metric divides by).
pub fn to_box(r: &ResultRecord, at: &str) -> Result<EvalBox> {
    let translation = array::<3>(&r.translation, "translation", at)?;
    let size = array::<3>(&r.size, "size", at)?;
    let rotation = array::<4>(&r.rotation, "rotation", at)?;
    let velocity = array::<2>(&r.velocity, "velocity", at)?;
    if translation.iter().any(|v| !v.is_finite()) {
        return Err(DataError::Invalid(format!("{at}: translation {translation:?} is not finite")));
    }
    if size.iter().any(|v| !v.is_finite() || *v <= 0.0) {
        return Err(DataError::Invalid(format!("{at}: size {size:?} must be finite and positive")));
    }
    let norm = rotation.iter().map(|v| v * v).sum::<f64>();
    if !norm.is_finite() || norm == 0.0 {
        return Err(DataError::Invalid(format!("{at}: rotation {rotation:?} is not a quaternion")));
    }
    if !r.detection_score.is_finite() {
        return Err(DataError::Invalid(format!("{at}: detection_score {} is not finite", r.detection_score)));
    }
    let detection_name = detection_index(&r.detection_name).ok_or_else(|| {
        DataError::Invalid(format!("{at}: detection_name `{}` is not one of {}", r.detection_name, DETECTION_NAMES.join(", ")))
    })?;
    if !r.attribute_name.is_empty() && !ATTRIBUTE_NAMES.contains(&r.attribute_name.as_str()) {
        return Err(DataError::Invalid(format!(
            "{at}: attribute_name `{}` is not one of {} (or empty)",
            r.attribute_name,
            ATTRIBUTE_NAMES.join(", ")
        )));
    }
    let ego_translation = match &r.ego_translation {
        Some(v) => array::<3>(v, "ego_translation", at)?,
        None => [0.0; 3],
    };
    Ok(EvalBox {
        sample_token: r.sample_token.clone(),
        translation,
        size,
        rotation,
        velocity,
        ego_translation,
        num_pts: r.num_pts.unwrap_or(-1),
        detection_name,
        detection_score: r.detection_score,
        attribute_name: r.attribute_name.clone(),
    })
}

/// Reads a results file (`load_prediction`): at most `max_boxes` per sample, each record's
/// `sample_token` equal to its key.
pub fn load_results(path: &Path, max_boxes: usize) -> Result<(Meta, EvalBoxes)> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
    let file: File =
        serde_json::from_str(&text).map_err(|source| DataError::Json { path: path.into(), table: "detection results".into(), source })?;
    let mut boxes = EvalBoxes::default();
    for (token, records) in file.results.0 {
        if records.len() > max_boxes {
            return Err(DataError::Invalid(format!(
                "{}: sample {token} has {} boxes, more than the benchmark's {max_boxes}",
                path.display(),
                records.len()
            )));
        }
        let mut list = Vec::with_capacity(records.len());
        for (i, r) in records.iter().enumerate() {
            let at = format!("{}: results[{token}][{i}]", path.display());
            if r.sample_token != token {
                return Err(DataError::Invalid(format!("{at}: sample_token `{}` differs from its key", r.sample_token)));
            }
            list.push(to_box(r, &at)?);
        }
        boxes.add_sample(&token, list);
    }
    Ok((file.meta, boxes))
}

/// The file's text for `boxes`, samples in their order.
pub fn results_json(meta: &Meta, boxes: &EvalBoxes) -> String {
    let mut out = String::from("{\"meta\": ");
    out.push_str(&serde_json::to_string(meta).expect("meta serialises"));
    out.push_str(", \"results\": {");
    for (i, token) in boxes.sample_tokens().enumerate() {
        if i > 0 {
            out.push_str(", ");
        }
        out.push_str(&serde_json::to_string(token).expect("a string serialises"));
        out.push_str(": [");
        for (j, b) in boxes.sample(token).iter().enumerate() {
            if j > 0 {
                out.push_str(", ");
            }
            let r = ResultRecord {
                sample_token: b.sample_token.clone(),
                translation: b.translation.to_vec(),
                size: b.size.to_vec(),
                rotation: b.rotation.to_vec(),
                velocity: b.velocity.to_vec(),
                detection_name: DETECTION_NAMES[b.detection_name].to_string(),
                detection_score: b.detection_score,
                attribute_name: b.attribute_name.clone(),
                ego_translation: None,
                num_pts: None,
            };
            out.push_str(&serde_json::to_string(&r).expect("a record serialises"));
        }
        out.push(']');
    }
    out.push_str("}}\n");
    out
}
