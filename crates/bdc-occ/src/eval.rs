//! `bdc-occ eval`: the Occ3D mIoU of spec §4 over a split, per class, with optional saved
//! predictions (`<token>/pred.npz`, `semantics` uint8 (X, Y, Z)).
use crate::inputs::{batch_inputs, label_dims, test_stream};
use anyhow::{bail, Context, Result};
use bdc_data::metric::Confusion;
use bdc_data::nuscenes::NuScenes;
use bdc_data::occ3d::{Occ3dLabels, CLASS_NAMES, NUM_CLASSES};
use bdc_nn::burn::tensor::Device;
use bdc_nn::net::{NetConfig, OccNet};
use bdc_nn::state_dict::{self, LoadMode, StateDict};
use serde_json::json;
use std::path::{Path, PathBuf};

pub struct EvalResult {
    pub confusion: Confusion,
    pub samples: usize,
    /// RayIoU's counts, when asked for (`eval --metric rayiou|both`).
    pub ray: Option<bdc_data::rayiou::RayIou>,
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
        let mut v = json!({"mIoU": self.miou(), "objects_mIoU": self.confusion.object_miou(), "per_class_iou": per_class, "samples": self.samples, "confusion": self.confusion.hist.to_vec()});
        if let Some(r) = &self.ray {
            let iou = r.iou();
            let per_class: serde_json::Map<String, serde_json::Value> = CLASS_NAMES
                .iter()
                .take(NUM_CLASSES - 1)
                .enumerate()
                .map(|(c, n)| {
                    (n.to_string(), json!(iou.iter().map(|t| if t[c].is_nan() { None } else { Some(100.0 * t[c]) }).collect::<Vec<_>>()))
                })
                .collect();
            v["RayIoU"] = json!(r.mean());
            v["RayIoU@1"] = json!(r.at(0));
            v["RayIoU@2"] = json!(r.at(1));
            v["RayIoU@4"] = json!(r.at(2));
            v["ray_iou_per_class_at_1_2_4m"] = serde_json::Value::Object(per_class);
        }
        v
    }

    /// The paper's per-class table (IoU in %, 2 decimals).
    pub fn table(&self) -> String {
        let iou = self.confusion.iou();
        let mut s = String::new();
        for (c, name) in CLASS_NAMES.iter().enumerate().take(NUM_CLASSES - 1) {
            let v = if iou[c].is_nan() { "   nan".to_string() } else { format!("{:6.2}", 100.0 * iou[c]) };
            s += &format!("{name:<22} {v}\n");
        }
        s += &format!("{:<22} {:6.2}\n", "objects (10 classes)", self.confusion.object_miou());
        s += &format!("{:<22} {:6.2}\n", "mIoU", self.miou());
        if let Some(r) = &self.ray {
            s += &format!("{:<22} {:6.2}  (@1 m {:.2}, @2 m {:.2}, @4 m {:.2})\n", "RayIoU", r.mean(), r.at(0), r.at(1), r.at(2));
        }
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
    load_net_on(src, &Device::flex())
}

/// [`load_net`] onto `device` (flex, Vulkan or CUDA).
pub fn load_net_on(src: &ModelSource, device: &Device) -> Result<(NetConfig, OccNet)> {
    let cfg = NetConfig::from_file(&src.config)?;
    let mut sd = StateDict::from_file(&src.checkpoint)?;
    // Inference only: the head's `logit_adjustment` goes into its last bias here, so that
    // eval, the engine lowered from this net and an export all see the same logits.
    bdc_nn::net::head::fold_logit_adjustment(cfg.model.occ_head()?, &mut sd)
        .with_context(|| format!("{}: folding occ_head.logit_adjustment", src.checkpoint.display()))?;
    let (net, _) = state_dict::load(OccNet::new(&cfg.model, device)?, &sd, LoadMode::Strict, device)
        .with_context(|| format!("loading {}", src.checkpoint.display()))?;
    Ok((cfg, net))
}

pub fn evaluate(src: &ModelSource, data: &Path, split: &str, save: Option<&Path>) -> Result<EvalResult> {
    evaluate_masked(src, data, split, save, true, false)
}

/// The RayIoU origins of every sample of `split`: each scene's lidar poses in time order.
fn ray_origins(data: &Path, split: &str, grid: &bdc_data::rayiou::RayGrid) -> Result<std::collections::HashMap<String, Vec<[f64; 3]>>> {
    let ns = NuScenes::open(data, &NuScenes::detect_version(data)?)?;
    let wanted: std::collections::HashSet<String> = ns.split_samples(split, None)?.into_iter().collect();
    let mut out = std::collections::HashMap::new();
    for scene in &ns.scenes {
        let tokens = ns.scene_samples(scene)?;
        if !tokens.iter().any(|t| wanted.contains(t)) {
            continue;
        }
        let poses = tokens
            .iter()
            .map(|t| {
                ns.sample_info(t)?
                    .lidar_pose
                    .ok_or_else(|| anyhow::anyhow!("sample {t} has no LIDAR_TOP pose (RayIoU casts from the lidar)"))
            })
            .collect::<Result<Vec<_>>>()?;
        for (i, t) in tokens.iter().enumerate().filter(|(_, t)| wanted.contains(*t)) {
            out.insert(t.clone(), bdc_data::rayiou::origins(&poses, i, grid));
        }
    }
    Ok(out)
}

/// [`evaluate`], with the Occ3D camera mask (`camera_mask`, the paper's metric) or over every
/// voxel (`false`: the `--no-camera-mask` mIoU that Panoptic-FlashOcc also reports).
/// With `rayiou`, RayIoU too (rays from the scene's lidar origins through the ground truth and
/// the prediction, `bdc_data::rayiou`).
pub fn evaluate_masked(
    src: &ModelSource,
    data: &Path,
    split: &str,
    save: Option<&Path>,
    camera_mask: bool,
    rayiou: bool,
) -> Result<EvalResult> {
    evaluate_masked_on(src, data, split, save, camera_mask, rayiou, &Device::flex())
}

/// [`evaluate_masked`] with the training graph on `device`.
pub fn evaluate_masked_on(
    src: &ModelSource,
    data: &Path,
    split: &str,
    save: Option<&Path>,
    camera_mask: bool,
    rayiou: bool,
    device: &Device,
) -> Result<EvalResult> {
    let (cfg, net) = load_net_on(src, device)?;
    let device = device.clone();
    let dims = label_dims(&cfg);
    let mut confusion = Confusion::default();
    let mut n = 0;
    let g = &cfg.model.img_view_transformer.grid_config;
    let grid =
        bdc_data::rayiou::RayGrid { dims, lower: [g.x[0], g.y[0], g.z[0]], voxel: [g.x[2], g.y[2], (g.z[1] - g.z[0]) / dims[2] as f64] };
    let (origins, rays) = if rayiou { (ray_origins(data, split, &grid)?, bdc_data::rayiou::lidar_rays()) } else { Default::default() };
    let mut ray = rayiou.then(bdc_data::rayiou::RayIou::default);
    for sample in test_stream(&cfg, data, split, Some(true))? {
        let sample = sample?;
        let (x, geo) = batch_inputs(std::slice::from_ref(&sample), &device);
        let logits = net.forward(x, &geo)?.logits;
        let pred: Vec<u8> =
            logits.argmax(4).into_data().convert::<i64>().try_into_vec::<i64>().unwrap_or_default().into_iter().map(|v| v as u8).collect();
        let labels = sample.labels.as_ref().expect("eval loads labels");
        let ray_job = ray.as_mut().map(|r| (r, &origins, &rays[..], &grid));
        score_sample(&mut confusion, ray_job, &sample.token, labels, &pred, camera_mask)?;
        if let Some(dir) = save {
            save_prediction(&dir.join(&sample.token).join("pred.npz"), dims, pred)?;
        }
        n += 1;
    }
    Ok(EvalResult { confusion, samples: n, ray })
}

/// One sample's share of the metrics: the mIoU confusion (over the camera-visible voxels, or
/// all), and with `ray` its RayIoU counts.
type RayJob<'a> =
    (&'a mut bdc_data::rayiou::RayIou, &'a std::collections::HashMap<String, Vec<[f64; 3]>>, &'a [[f64; 3]], &'a bdc_data::rayiou::RayGrid);

fn score_sample(
    confusion: &mut Confusion,
    ray: Option<RayJob>,
    token: &str,
    labels: &Occ3dLabels,
    pred: &[u8],
    camera_mask: bool,
) -> Result<()> {
    let everywhere;
    let mask = if camera_mask {
        &labels.mask_camera
    } else {
        everywhere = vec![1u8; labels.semantics.len()];
        &everywhere
    };
    confusion.add(&labels.semantics, pred, mask)?;
    if let Some((r, origins, rays, grid)) = ray {
        let o = origins.get(token).ok_or_else(|| anyhow::anyhow!("no lidar origins for sample {token}"))?;
        r.add(&labels.semantics, pred, grid, o, rays);
    }
    Ok(())
}

/// The grid of a dataset's labels, for RayIoU: the synthetic world's (its `synth.json`), or
/// Occ3D-nuScenes' (±40 m at 0.4 m, z −1 to 5.4 m in 16 cells; spec §4) for any other dataset.
/// Checked against the first labels file's shape by the caller.
pub fn dataset_grid(data: &Path) -> Result<bdc_data::rayiou::RayGrid> {
    let occ3d = bdc_data::rayiou::RayGrid { dims: [200, 200, 16], lower: [-40.0, -40.0, -1.0], voxel: [0.4, 0.4, 0.4] };
    let path = data.join("synth.json");
    if !path.is_file() {
        return Ok(occ3d);
    }
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?)
            .with_context(|| format!("{} is not JSON", path.display()))?;
    let axis = |k: &str| -> Result<[f64; 3]> {
        let a: Vec<f64> = v["grid"][k].as_array().map(|a| a.iter().filter_map(|x| x.as_f64()).collect()).unwrap_or_default();
        match a[..] {
            [lo, hi, step]
                if lo.is_finite() && hi.is_finite() && step.is_finite() && step > 0.0 && hi > lo && (hi - lo) / step <= 10_000.0 =>
            {
                Ok([lo, hi, step])
            }
            _ => bail!("{}: grid.{k} is {:?}, expected [start, end, step] with end > start and step > 0", path.display(), v["grid"][k]),
        }
    };
    let (x, y, z) = (axis("x")?, axis("y")?, axis("z")?);
    let n = bdc_engine::geometry::cells;
    Ok(bdc_data::rayiou::RayGrid { dims: [n(x), n(y), n(z)], lower: [x[0], y[0], z[0]], voxel: [x[2], y[2], z[2]] })
}

/// `bdc-occ score`: the metrics of saved predictions (`PRED/<token>/pred.npz` with an (X, Y, Z)
/// uint8 `semantics`), no model needed, so that predictions from any tool (the authors'
/// PyTorch dumps included) are scored the same way as ours.
pub fn score_predictions(data: &Path, predictions: &Path, split: &str, camera_mask: bool, rayiou: bool) -> Result<EvalResult> {
    let ns = NuScenes::open(data, &NuScenes::detect_version(data)?)?;
    let tokens = ns.split_samples(split, None)?;
    if tokens.is_empty() {
        bail!("{}: the {split} split is empty", data.display());
    }
    let grid = dataset_grid(data)?;
    let (origins, rays) = if rayiou { (ray_origins(data, split, &grid)?, bdc_data::rayiou::lidar_rays()) } else { Default::default() };
    let mut ray = rayiou.then(bdc_data::rayiou::RayIou::default);
    let mut confusion = Confusion::default();
    for token in &tokens {
        let info = ns.sample_info(token)?;
        let labels = Occ3dLabels::load(&info.labels, None)?;
        if rayiou && labels.dims != grid.dims {
            bail!("{}: labels of shape {:?}, the dataset's grid has {:?} cells", info.labels.display(), labels.dims, grid.dims);
        }
        let path = predictions.join(token).join("pred.npz");
        if !path.is_file() {
            bail!("no prediction for sample {token}: {} is missing", path.display());
        }
        let pred = bdc_data::occ3d::load_semantics(&path, labels.dims)?;
        let ray_job = ray.as_mut().map(|r| (r, &origins, &rays[..], &grid));
        score_sample(&mut confusion, ray_job, token, &labels, &pred, camera_mask)?;
    }
    Ok(EvalResult { confusion, samples: tokens.len(), ray })
}
