//! Sample → network inputs, the one home of it (issue 23): which samples a config reads
//! (with the 4D model's earlier frames), how they are prepared (input size, label grid, depth
//! maps, augmentation), and how prepared samples become the training graph's tensors (images,
//! calibration, labels and loss weights, depth targets). `train`, `eval`, `deploy` and the ONNX
//! export all take their inputs from here, so no command imports another command's module.
use anyhow::{anyhow, bail, Result};
use bdc_data::detection::boxes::BdaAugConf;
use bdc_data::detection::targets::TargetConfig;
use bdc_data::loader::{BoxOptions, Prefetcher, PrepareOptions, PreparedSample};
use bdc_data::nuscenes::NuScenes;
use bdc_data::pipeline::AugConfig;
use bdc_nn::burn::tensor::{Device, Int, Tensor, TensorData};
use bdc_nn::net::{CameraGeometry, NetConfig};
use std::path::Path;
use std::sync::Arc;

/// Stacks prepared samples into the network's inputs.
pub fn batch_inputs(samples: &[PreparedSample], device: &Device) -> (Tensor<5>, CameraGeometry) {
    let (h, w) = samples[0].input_size;
    let mut imgs = Vec::with_capacity(samples.len() * samples[0].imgs.len());
    for s in samples {
        imgs.extend_from_slice(&s.imgs);
    }
    // 6 cameras, or 6 × 3 frames for the 4D model.
    let images = samples[0].imgs.len() / (3 * (h * w) as usize);
    let x = Tensor::<5>::from_data(TensorData::new(imgs, [samples.len(), images, 3, h as usize, w as usize]), device);
    (x, batch_geometry(samples))
}

/// Frame `f` of a 4D sample's six cameras as one engine batch `(6, H, W, 3)`: the sample's
/// images are camera-major (`n·3 + f`), as the training graph takes them.
pub fn stereo_frame(sample: &PreparedSample, [h, w]: [usize; 2], f: usize) -> bdc_engine::Tensor {
    let plane = 3 * h * w;
    let v: Vec<f32> = (0..6).flat_map(|n| sample.imgs[(n * 3 + f) * plane..(n * 3 + f + 1) * plane].iter().copied()).collect();
    bdc_engine::Tensor::from_nchw(6, 3, h, w, &v)
}

/// The calibration of a batch.
pub fn batch_geometry(samples: &[PreparedSample]) -> CameraGeometry {
    CameraGeometry {
        sensor2egos: samples.iter().map(|s| s.sensor2egos.clone()).collect(),
        ego2globals: samples.iter().map(|s| s.ego2globals.clone()).collect(),
        intrins: samples.iter().map(|s| s.intrins.clone()).collect(),
        post_rots: samples.iter().map(|s| s.post_rots.clone()).collect(),
        post_trans: samples.iter().map(|s| s.post_trans.clone()).collect(),
        bda: samples.iter().map(|s| s.bda).collect(),
    }
}

/// The labels and the loss's voxel weights of a batch as `(B, X, Y, Z)` tensors: the camera
/// mask, times each voxel's class weight when the head has any (`HeadCfg::loss_class_weights`).
pub fn batch_labels(samples: &[PreparedSample], class_weights: Option<&[f32]>, device: &Device) -> Result<(Tensor<4, Int>, Tensor<4>)> {
    let l0 = samples[0].labels.as_ref().ok_or_else(|| anyhow!("sample {} has no labels", samples[0].token))?;
    let [x, y, z] = l0.dims;
    let (mut sem, mut mask) = (Vec::new(), Vec::new());
    for s in samples {
        let l = s.labels.as_ref().ok_or_else(|| anyhow!("sample {} has no labels", s.token))?;
        sem.extend(l.semantics.iter().map(|&v| v as i64));
        mask.extend(l.semantics.iter().zip(&l.mask_camera).map(|(&c, &m)| voxel_weight(class_weights, c, m) as f32));
    }
    let b = samples.len();
    Ok((
        Tensor::<4, Int>::from_data(TensorData::new(sem, [b, x, y, z]), device),
        Tensor::<4>::from_data(TensorData::new(mask, [b, x, y, z]), device),
    ))
}

/// The samples of `tokens`: with their two earlier frames for the 4D model, and with their
/// boxes (`sample_annotation`, in the ego frame) for a detector's training (`with_boxes`).
pub fn sample_infos(ns: &NuScenes, tokens: &[String], cfg: &NetConfig, with_boxes: bool) -> Result<Vec<bdc_data::nuscenes::SampleInfo>> {
    let adjacent = if cfg.model.is_stereo() { 2 } else { 0 };
    let mut infos = tokens
        .iter()
        .map(|t| if adjacent > 0 { ns.sample_sequence(t, adjacent) } else { ns.sample_info(t) })
        .collect::<Result<Vec<_>, _>>()?;
    if with_boxes && cfg.model.is_detector() {
        let anns = bdc_data::nuscenes::AnnotationTables::open(ns)?;
        let names = &cfg.model.det_head()?.tasks[0].class_names;
        for info in &mut infos {
            info.gt_boxes = bdc_data::detection::boxes::gt_boxes(ns, &anns, info, names)?;
        }
    }
    Ok(infos)
}

/// CenterPoint's target settings of a detector's config (`train_cfg.pts`).
pub fn target_config(cfg: &NetConfig) -> Result<TargetConfig> {
    let p = &cfg.model.train_cfg.as_ref().ok_or_else(|| anyhow!("a detector needs model.train_cfg.pts for its training targets"))?.pts;
    let osf = p.out_size_factor.max(1);
    Ok(TargetConfig {
        origin: [p.point_cloud_range[0], p.point_cloud_range[1]],
        voxel_size: [p.voxel_size[0], p.voxel_size[1]],
        out_size_factor: osf,
        map: [p.grid_size[0] / osf, p.grid_size[1] / osf],
        max_objs: p.max_objs * p.dense_reg.max(1),
        min_radius: p.min_radius,
        gaussian_overlap: p.gaussian_overlap,
        classes: cfg.model.det_head()?.tasks[0].num_class,
    })
}

/// How a detector's samples get their boxes: BEVDet's BEV augmentation, the range filter of
/// `point_cloud_range`, the targets; `None` for the occupancy networks (or a detector's config
/// without `train_cfg`, which can run but not train).
pub fn box_options(cfg: &NetConfig) -> Option<BoxOptions> {
    let targets = target_config(cfg).ok()?;
    let r = cfg.model.train_cfg.as_ref()?.pts.point_cloud_range;
    Some(BoxOptions { bda: BdaAugConf::BEVDET, range: [r[0], r[1], r[3], r[4]], targets })
}

/// The detection targets of a batch as the loss takes them: the heatmap's positive and
/// negative weights `(B, C, H, W)`, and per object slot the cell index, the 10-code target and
/// its weight (mask × code weights), channel-major `(B, 10, M)`.
pub struct DetBatchTargets {
    pub positive: Tensor<4>,
    pub negative: Tensor<4>,
    pub ind: Tensor<3, Int>,
    pub target: Tensor<3>,
    pub weight: Tensor<3>,
    pub positives: usize,
    pub objects: usize,
}

pub fn batch_det_targets(samples: &[PreparedSample], code_weights: &[f64], device: &Device) -> Result<DetBatchTargets> {
    let first = samples[0].det.as_ref().ok_or_else(|| anyhow!("sample {} has no boxes", samples[0].token))?;
    let (cells, m) = (first.targets.heatmap.len(), first.targets.mask.len());
    let code = bdc_data::detection::targets::CODE_SIZE;
    if code_weights.len() != code {
        bail!("code_weights has {} entries; the box code has {code}", code_weights.len());
    }
    let b = samples.len();
    let (mut pos, mut neg) = (Vec::with_capacity(b * cells), Vec::with_capacity(b * cells));
    let (mut ind, mut target, mut weight) =
        (Vec::with_capacity(b * code * m), Vec::with_capacity(b * code * m), Vec::with_capacity(b * code * m));
    let (mut positives, mut objects) = (0, 0);
    for s in samples {
        let t = &s.det.as_ref().ok_or_else(|| anyhow!("sample {} has no boxes", s.token))?.targets;
        if t.dims != first.targets.dims || t.mask.len() != m {
            bail!("sample {}: its targets have another shape than the batch's first", s.token);
        }
        positives += t.positives();
        objects += t.objects();
        for &v in &t.heatmap {
            pos.push(if v == 1.0 { 1.0f32 } else { 0.0 });
            neg.push((1.0 - v).powi(4));
        }
        for (c, &cw) in code_weights.iter().enumerate() {
            for k in 0..m {
                ind.push(t.ind[k]);
                target.push(t.anno_box[k * code + c]);
                weight.push(t.mask[k] * cw as f32);
            }
        }
    }
    let [c, h, w] = first.targets.dims;
    Ok(DetBatchTargets {
        positive: Tensor::<4>::from_data(TensorData::new(pos, [b, c, h, w]), device),
        negative: Tensor::<4>::from_data(TensorData::new(neg, [b, c, h, w]), device),
        ind: Tensor::<3, Int>::from_data(TensorData::new(ind, [b, code, m]), device),
        target: Tensor::<3>::from_data(TensorData::new(target, [b, code, m]), device),
        weight: Tensor::<3>::from_data(TensorData::new(weight, [b, code, m]), device),
        positives,
        objects,
    })
}

/// The weight of a config's depth loss: the 4D model's (0.05 unless set), a single-frame
/// model's only where its config asks for depth supervision.
pub fn depth_weight(cfg: &NetConfig) -> Option<f64> {
    let w = cfg.model.img_view_transformer.loss_depth_weight;
    if cfg.model.is_stereo() {
        Some(w.unwrap_or(0.05))
    } else {
        w
    }
}

/// The depth range of the lidar depth maps (`grid_config.depth`) of a model trained with a
/// depth loss, `None` otherwise.
pub fn depth_range(cfg: &NetConfig) -> Option<[f64; 2]> {
    let d = cfg.model.img_view_transformer.grid_config.depth;
    depth_weight(cfg).map(|_| [d[0], d[1]])
}

/// The label grid (X, Y, Z) a config predicts: the BEV cells, and the head's height bins.
pub fn label_dims(cfg: &NetConfig) -> [usize; 3] {
    let [x, y, _] = cfg.model.img_view_transformer.grid_config.grid().size();
    // A detector has no height bins (its commands never take occupancy labels).
    [x, y, cfg.model.occ_head.as_ref().map_or(1, |h| h.dz)]
}

/// How a config's samples are prepared: its input size, label grid and, for a model trained
/// with a depth loss, the lidar depth maps; `train` adds the authors' augmentation (seeded).
pub fn prepare_options(cfg: &NetConfig, train: bool, with_labels: bool, seed: u64) -> PrepareOptions {
    let [h, w] = cfg.model.img_view_transformer.input_size;
    // A detector reads boxes, never occupancy labels.
    let boxes = if cfg.model.is_detector() { box_options(cfg) } else { None };
    PrepareOptions {
        aug: AugConfig::nuscenes((h as u32, w as u32)),
        train,
        label_dims: Some(label_dims(cfg)),
        with_labels: with_labels && !cfg.model.is_detector(),
        depth_range: if train { depth_range(cfg) } else { None },
        boxes,
        seed,
    }
}

/// The depth targets of a batch (the key frame's sparse depth maps).
pub fn batch_depth_targets(samples: &[PreparedSample], lss: &bdc_nn::net::lss::LssConfig) -> Result<bdc_nn::loss::DepthTargets> {
    let (h, w) = samples[0].input_size;
    let mut gt = Vec::new();
    for s in samples {
        gt.extend_from_slice(s.gt_depth.as_deref().ok_or_else(|| anyhow!("sample {} has no depth map (no lidar sweep?)", s.token))?);
    }
    let cameras = gt.len() / (h * w) as usize;
    Ok(bdc_nn::loss::DepthTargets::new(&gt, cameras, h as usize, w as usize, lss.downsample, lss))
}

/// A voxel's weight in the occupancy loss, as `batch_labels` builds the mask.
pub fn voxel_weight(class_weights: Option<&[f32]>, class: u8, camera_mask: u8) -> f64 {
    match class_weights {
        Some(_) if camera_mask == 0 => 0.0,
        Some(w) => w.get(class as usize).copied().unwrap_or(0.0) as f64,
        None => camera_mask as f64,
    }
}

/// The samples of `split`, prepared in test mode for `cfg`, two loader threads ahead.
pub fn test_stream(cfg: &NetConfig, data: &Path, split: &str, with_labels: Option<bool>) -> Result<Prefetcher> {
    let ns = NuScenes::open(data, &NuScenes::detect_version(data)?)?;
    let tokens = ns.split_samples(split, None)?;
    if tokens.is_empty() {
        bail!("{}: the {split} split is empty", data.display());
    }
    let infos = Arc::new(sample_infos(&ns, &tokens, cfg, false)?);
    // Labels are loaded when asked, or (None) when every sample has them.
    let with_labels = with_labels.unwrap_or_else(|| infos.iter().all(|i| i.labels.is_file()));
    let mut popts = prepare_options(cfg, false, with_labels, 0);
    // Inference makes no training targets.
    popts.boxes = None;
    Ok(Prefetcher::new(infos.clone(), (0..infos.len()).collect(), popts, 2, 4))
}
