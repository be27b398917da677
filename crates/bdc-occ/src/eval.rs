//! `bdc-occ eval`: the Occ3D mIoU of spec §4 over a split, per class, with optional saved
//! predictions (`<token>/pred.npz`, `semantics` uint8 (X, Y, Z)).
use crate::train::{batch_inputs, label_dims};
use anyhow::{bail, Context, Result};
use bdc_data::loader::{Prefetcher, PrepareOptions};
use bdc_data::metric::Confusion;
use bdc_data::nuscenes::NuScenes;
use bdc_data::occ3d::{Occ3dLabels, CLASS_NAMES, NUM_CLASSES};
use bdc_data::pipeline::AugConfig;
use bdc_nn::burn::tensor::Device;
use bdc_nn::net::{NetConfig, OccNet};
use bdc_nn::state_dict::{self, LoadMode, StateDict};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::sync::Arc;

pub struct EvalResult {
    pub confusion: Confusion,
    pub samples: usize,
}

impl EvalResult {
    pub fn miou(&self) -> f64 {
        self.confusion.miou()
    }

    pub fn to_json(&self) -> serde_json::Value {
        let iou = self.confusion.iou();
        let per_class: serde_json::Map<String, serde_json::Value> = CLASS_NAMES
            .iter()
            .zip(iou.iter())
            .map(|(n, v)| (n.to_string(), if v.is_nan() { serde_json::Value::Null } else { json!(100.0 * v) }))
            .collect();
        json!({"mIoU": self.miou(), "per_class_iou": per_class, "samples": self.samples, "confusion": self.confusion.hist.to_vec()})
    }

    /// The paper's per-class table (IoU in %, 2 decimals).
    pub fn table(&self) -> String {
        let iou = self.confusion.iou();
        let mut s = String::new();
        for (c, name) in CLASS_NAMES.iter().enumerate().take(NUM_CLASSES - 1) {
            let v = if iou[c].is_nan() { "   nan".to_string() } else { format!("{:6.2}", 100.0 * iou[c]) };
            s += &format!("{name:<22} {v}\n");
        }
        s += &format!("{:<22} {:6.2}\n", "mIoU", self.miou());
        s
    }
}

/// Where the weights of an eval come from.
pub struct ModelSource {
    pub config: PathBuf,
    pub checkpoint: PathBuf,
}

impl ModelSource {
    /// A training run: its config and (by default) the EMA weights of its newest committed
    /// epoch, verified against the epoch's manifest.
    pub fn run(run: &Path, ema: bool) -> Result<Self> {
        let (config, dir) = crate::run_dir::latest_epoch(run)?;
        let ckpt = if ema { crate::run_dir::EMA } else { crate::run_dir::CHECKPOINT };
        Ok(Self { config, checkpoint: dir.join(ckpt) })
    }
}

fn save_prediction(path: &Path, dims: [usize; 3], semantics: Vec<u8>) -> Result<()> {
    // The labels writer writes all three arrays; a prediction needs `semantics` only, but an
    // all-visible mask keeps the file readable by the same loader.
    let n = semantics.len();
    let l = Occ3dLabels { dims, semantics, mask_lidar: vec![1; n], mask_camera: vec![1; n] };
    l.save(path).map_err(Into::into)
}

/// A model source loaded strictly into the training graph (flex).
pub fn load_net(src: &ModelSource) -> Result<(NetConfig, OccNet)> {
    let cfg = NetConfig::from_file(&src.config)?;
    let device = Device::flex();
    let sd = StateDict::from_file(&src.checkpoint)?;
    let (net, _) = state_dict::load(OccNet::new(&cfg.model, &device)?, &sd, LoadMode::Strict, &device)
        .with_context(|| format!("loading {}", src.checkpoint.display()))?;
    Ok((cfg, net))
}

/// The samples of `split`, prepared in test mode for `cfg`, two loader threads ahead.
pub fn test_stream(cfg: &NetConfig, data: &Path, split: &str, with_labels: Option<bool>) -> Result<Prefetcher> {
    let ns = NuScenes::open(data, &NuScenes::detect_version(data)?)?;
    let tokens = ns.split_samples(split, None)?;
    if tokens.is_empty() {
        bail!("{}: the {split} split is empty", data.display());
    }
    let infos = Arc::new(crate::train::sample_infos(&ns, &tokens, cfg)?);
    let [h, w] = cfg.model.img_view_transformer.input_size;
    // Labels are loaded when asked, or (None) when every sample has them.
    let with_labels = with_labels.unwrap_or_else(|| infos.iter().all(|i| i.labels.is_file()));
    let popts = PrepareOptions {
        aug: AugConfig::nuscenes((h as u32, w as u32)),
        train: false,
        label_dims: Some(label_dims(cfg)),
        with_labels,
        depth_range: None,
        seed: 0,
    };
    Ok(Prefetcher::new(infos.clone(), (0..infos.len()).collect(), popts, 2, 4))
}

pub fn evaluate(src: &ModelSource, data: &Path, split: &str, save: Option<&Path>) -> Result<EvalResult> {
    evaluate_masked(src, data, split, save, true)
}

/// [`evaluate`], with the Occ3D camera mask (`camera_mask`, the paper's metric) or over every
/// voxel (`false`: the `--no-camera-mask` mIoU that Panoptic-FlashOcc also reports).
pub fn evaluate_masked(src: &ModelSource, data: &Path, split: &str, save: Option<&Path>, camera_mask: bool) -> Result<EvalResult> {
    let (cfg, net) = load_net(src)?;
    let device = Device::flex();
    let dims = label_dims(&cfg);
    let mut confusion = Confusion::default();
    let mut n = 0;
    for sample in test_stream(&cfg, data, split, Some(true))? {
        let sample = sample?;
        let (x, geo) = batch_inputs(std::slice::from_ref(&sample), &device);
        let logits = net.forward(x, &geo)?.logits;
        let pred: Vec<u8> =
            logits.argmax(4).into_data().convert::<i64>().try_into_vec::<i64>().unwrap_or_default().into_iter().map(|v| v as u8).collect();
        let labels = sample.labels.as_ref().expect("eval loads labels");
        let everywhere;
        let mask = if camera_mask {
            &labels.mask_camera
        } else {
            everywhere = vec![1u8; labels.semantics.len()];
            &everywhere
        };
        confusion.add(&labels.semantics, &pred, mask)?;
        if let Some(dir) = save {
            save_prediction(&dir.join(&sample.token).join("pred.npz"), dims, pred)?;
        }
        n += 1;
    }
    Ok(EvalResult { confusion, samples: n })
}
