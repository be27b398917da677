//! `eval` of a detector (paper Table 3, issue 26): BEVDet's forward over a split, its decoding
//! and scale-NMS (`bdc_data::detection::decode`), the predictions in the devkit's results file,
//! and the devkit's metric on them (mAP, the five TP errors, NDS).
use crate::eval::ModelSource;
use crate::inputs::{batch_inputs, test_stream};
use anyhow::{anyhow, bail, Context, Result};
use bdc_data::detection::boxes::{ego_camera, DetBox};
use bdc_data::detection::decode::{decode, scale_nms, to_eval_boxes, DecodeConfig, TaskMaps};
use bdc_data::detection::metric::DetectionMetrics;
use bdc_data::detection::results::{results_json, Meta};
use bdc_data::detection::EvalBoxes;
use bdc_data::nuscenes::NuScenes;
use bdc_nn::burn::tensor::{Device, Tensor};
use bdc_nn::net::{BevDet, NetConfig};
use bdc_nn::state_dict::{self, LoadMode, StateDict};
use std::path::Path;

/// Decoding and NMS settings of a detector's config (`bbox_coder`, `test_cfg.pts`).
pub fn decode_config(cfg: &NetConfig) -> Result<DecodeConfig> {
    let h = cfg.model.det_head()?;
    let t = &cfg.model.test_cfg.as_ref().ok_or_else(|| anyhow!("a detector needs model.test_cfg.pts to decode its boxes"))?.pts;
    if t.nms_type.first().map(String::as_str) != Some("rotate") {
        bail!("test_cfg.pts.nms_type {:?}: only BEVDet's `rotate` (scale-NMS) is implemented", t.nms_type);
    }
    let b = &h.bbox_coder;
    Ok(DecodeConfig {
        pc_range: b.pc_range,
        voxel_size: b.voxel_size,
        out_size_factor: b.out_size_factor,
        post_center_range: b.post_center_range,
        max_num: b.max_num,
        score_threshold: b.score_threshold,
        nms_thr: *t.nms_thr.first().ok_or_else(|| anyhow!("test_cfg.pts.nms_thr is empty"))?,
        pre_max_size: t.pre_max_size,
        post_max_size: t.post_max_size,
        nms_rescale_factor: t.nms_rescale_factor.first().cloned().unwrap_or_default(),
    })
}

/// A detector's model source loaded strictly onto `device`.
pub fn load_detector_on(src: &ModelSource, device: &Device) -> Result<(NetConfig, BevDet)> {
    let cfg = NetConfig::from_file(&src.config)?;
    if !cfg.model.is_detector() {
        bail!("{}: not a detector's config (model.type = \"BEVDet\" with a pts_bbox_head)", src.config.display());
    }
    let sd = StateDict::from_file(&src.checkpoint)?;
    let (net, _) = state_dict::load(BevDet::new(&cfg.model, device)?, &sd, LoadMode::Strict, device)
        .with_context(|| format!("loading {}", src.checkpoint.display()))?;
    Ok((cfg, net))
}

fn to_vec(t: Tensor<4>) -> Result<Vec<f32>> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| anyhow!("reading the head's maps: {e:?}"))
}

/// The boxes of one forward (batch of one): decoded and scale-NMS'd, ego frame, bottom-centre z.
pub fn detect(net: &BevDet, x: Tensor<5>, geo: &bdc_nn::net::CameraGeometry, dc: &DecodeConfig) -> Result<Vec<DetBox>> {
    let out = net.forward(x, geo)?;
    let task = out.tasks.into_iter().next().ok_or_else(|| anyhow!("the head has no task"))?;
    let [_, classes, h, w] = task.heatmap.dims();
    let (reg, height, dim, rot, vel, heatmap) =
        (to_vec(task.reg)?, to_vec(task.height)?, to_vec(task.dim)?, to_vec(task.rot)?, to_vec(task.vel)?, to_vec(task.heatmap)?);
    let maps = TaskMaps { reg: &reg, height: &height, dim: &dim, rot: &rot, vel: &vel, heatmap: &heatmap, classes, map: [w, h] };
    Ok(scale_nms(&decode(&maps, dc), dc))
}

#[derive(Debug)]
pub struct DetEvalResult {
    pub metrics: DetectionMetrics,
    pub samples: usize,
}

/// A split's detections: every sample's boxes as the devkit's records, in split order.
pub struct Detections {
    pub nusc: NuScenes,
    pub boxes: EvalBoxes,
    pub tokens: Vec<String>,
}

impl Detections {
    /// Writes the results file (`results_nusc.json`) to `path`, its folder made if need be.
    pub fn write(&self, path: &Path) -> Result<()> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        }
        crate::run_dir::replace_file(path, results_json(&Meta::default(), &self.boxes).as_bytes())
    }

    /// The devkit's metric on the results file at `path` (as `score --task det` scores it).
    pub fn score(&self, path: &Path) -> Result<DetectionMetrics> {
        Ok(bdc_data::detection::score_results(&self.nusc, &self.tokens, path)?)
    }
}

/// Runs `find` (ego-frame boxes, bottom-centre z) on every sample of `split`, prepared for test
/// as `cfg` says, and turns its boxes into the devkit's global records at each sample's
/// CAM_FRONT pose; the one loop of `eval` (the training graph) and `infer` (the engine).
pub fn detect_split(
    cfg: &NetConfig,
    data: &Path,
    split: &str,
    quiet: bool,
    mut find: impl FnMut(&bdc_data::loader::PreparedSample) -> Result<Vec<DetBox>>,
) -> Result<Detections> {
    let names = cfg.model.det_head()?.tasks[0].class_names.clone();
    let nusc = NuScenes::open(data, &NuScenes::detect_version(data)?)?;
    let stream = test_stream(cfg, data, split, Some(false))?;
    let bar = if quiet { indicatif::ProgressBar::hidden() } else { indicatif::ProgressBar::new(stream.len() as u64) };
    let (mut boxes, mut tokens) = (EvalBoxes::default(), Vec::new());
    for s in stream {
        let s = s?;
        let info = nusc.sample_info(&s.token)?;
        let cam = ego_camera(&info)?;
        let found = find(&s)?;
        boxes.add_sample(&s.token, to_eval_boxes(&s.token, &found, &names, &cam.ego2global));
        tokens.push(s.token.clone());
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(Detections { nusc, boxes, tokens })
}

/// Runs the detector over `split`, writes the results file to `results` (the devkit's
/// `results_nusc.json`) and scores it as `score --task det` does.
pub fn evaluate_detector(src: &ModelSource, data: &Path, split: &str, results: &Path, device: &Device) -> Result<DetEvalResult> {
    let (cfg, net) = load_detector_on(src, device)?;
    let dc = decode_config(&cfg)?;
    let d = detect_split(&cfg, data, split, false, |s| {
        let (x, geo) = batch_inputs(std::slice::from_ref(s), device);
        detect(&net, x, &geo, &dc)
    })?;
    d.write(results)?;
    Ok(DetEvalResult { metrics: d.score(results)?, samples: d.tokens.len() })
}
