//! `bdc-occ export` and `bdc-occ infer`: a trained model lowered into the engine's deploy file
//! (`model.bdc`, see `bdc_engine::format`), and that file run over a dataset like `eval` does,
//! with per-sample latency.
//!
//! The frustum → BEV-cell plan is computed from each sample's calibration with the engine's
//! f64 geometry (`bdc_engine::geometry`, which the training graph shares), and the network
//! runs in `bdc-engine` only.
use crate::eval::{load_net, EvalResult, ModelSource};
use crate::inputs::{batch_geometry, label_dims, test_stream};
use anyhow::{anyhow, bail, Context, Result};
use bdc_data::metric::Confusion;
use bdc_data::occ3d::Occ3dLabels;
use bdc_engine::net::{Network, PoolPlan};
use bdc_engine::{Isa, Tensor};
use bdc_nn::burn::tensor::Device;
use bdc_nn::net::NetConfig;
use std::path::Path;
use std::time::Instant;

#[derive(Debug)]
pub struct ExportReport {
    pub bytes: u64,
    pub checkpoint_bytes: u64,
}

/// Lowers `src` (our safetensors run or the authors' `.pth`, loaded strictly) into `out`.
pub fn export(src: &ModelSource, out: &Path) -> Result<ExportReport> {
    let config_text = std::fs::read_to_string(&src.config).with_context(|| format!("cannot read {}", src.config.display()))?;
    if NetConfig::from_toml_str(&config_text)?.model.is_detector() {
        let (_, net) = crate::detect::load_detector_on(src, &Device::flex())?;
        let engine = crate::lower::detector_network(&net)?;
        if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        }
        bdc_engine::format::save_model(bdc_engine::format::ModelRef::Detector(&engine), &config_text, out)?;
        return Ok(ExportReport { bytes: std::fs::metadata(out)?.len(), checkpoint_bytes: std::fs::metadata(&src.checkpoint)?.len() });
    }
    let (_, net) = load_net(src)?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    match &net {
        bdc_nn::net::OccNet::Single(n) => bdc_engine::format::save(&crate::lower::network(n)?, &config_text, out)?,
        bdc_nn::net::OccNet::Voxel(n) => {
            let engine = crate::lower::voxel_network(n)?;
            bdc_engine::format::save_model(bdc_engine::format::ModelRef::Voxel(&engine), &config_text, out)?
        }
        bdc_nn::net::OccNet::Stereo(n) => {
            let engine = crate::lower::stereo_network(n)?;
            bdc_engine::format::save_model(bdc_engine::format::ModelRef::Stereo(&engine), &config_text, out)?
        }
    }
    Ok(ExportReport { bytes: std::fs::metadata(out)?.len(), checkpoint_bytes: std::fs::metadata(&src.checkpoint)?.len() })
}

/// A loaded deploy file and the geometry its config implies.
pub struct Deployed {
    pub network: Network,
    pub config: NetConfig,
}

impl Deployed {
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("cannot load {}", path.display()))
    }

    /// A deploy file's bytes: parsed, its embedded config validated, and the two checked
    /// against each other (a file whose network and config disagree is refused, not run).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let (network, meta) = bdc_engine::format::from_bytes(bytes)?;
        let config = NetConfig::from_toml_str(&meta).context("its embedded config is invalid")?;
        let m = &config.model;
        let lss = m.lss();
        let disagree =
            |what: &str, net: String, cfg: String| anyhow!("the network and its embedded config disagree on {what}: {net} vs {cfg}");
        if network.input_size != lss.input_size {
            return Err(disagree("the input size", format!("{:?}", network.input_size), format!("{:?}", lss.input_size)));
        }
        if network.view_transformer.lss != lss {
            return Err(disagree(
                "the view transformer (grid, depth bins, channels)",
                format!("{:?}", network.view_transformer.lss),
                format!("{lss:?}"),
            ));
        }
        if network.view_transformer.depth_bins != lss.depth_channels() || network.view_transformer.out_channels != lss.out_channels {
            return Err(disagree(
                "the depth bins and context channels",
                format!("{} + {}", network.view_transformer.depth_bins, network.view_transformer.out_channels),
                format!("{} + {}", lss.depth_channels(), lss.out_channels),
            ));
        }
        let head = &network.head;
        let oh = m.occ_head()?;
        if head.dz != oh.dz || head.num_classes != oh.num_classes {
            return Err(disagree(
                "the head",
                format!("Dz {} × {} classes", head.dz, head.num_classes),
                format!("Dz {} × {} classes", oh.dz, oh.num_classes),
            ));
        }
        network.check_shapes().map_err(|e| anyhow!("the model file's layers do not fit together (a corrupt or hand-edited file): {e}"))?;
        Ok(Self { network, config })
    }

    /// The pooling plan of one sample's calibration (the engine's own geometry).
    pub fn plan(&self, geometry: &bdc_nn::net::CameraGeometry) -> Result<PoolPlan> {
        Ok(PoolPlan::from_calibration(&self.network.view_transformer.lss, geometry)?)
    }

    /// Runs one sample (`6 × 3 × H × W` NCHW floats); the logits `(X, Y, Z, classes)`. A
    /// model file whose parts do not fit together is reported, not a crash.
    pub fn run(&self, isa: Isa, imgs: &[f32], plan: &PoolPlan) -> Result<Vec<f32>> {
        let [h, w] = self.network.input_size;
        if imgs.len() != 6 * 3 * h * w {
            bail!("{} input values, the model expects 6 × 3 × {h} × {w}", imgs.len());
        }
        // Each camera made NHWC when its turn comes (no copy of the whole input).
        let plane = 3 * h * w;
        let image = |i: usize| Tensor::from_nchw(1, 3, h, w, &imgs[i * plane..(i + 1) * plane]);
        crate::panics::guard(|| self.network.logits(isa, 6, &image, plan, 1))
            .map_err(|m| anyhow!("the model file's layers do not fit together (a corrupt or hand-edited file): {m}"))
    }
}

pub struct InferResult {
    pub eval: Option<EvalResult>,
    /// A detector's metric (the split's annotations against its results file).
    pub detection: Option<bdc_data::detection::metric::DetectionMetrics>,
    /// Engine forward time per sample, seconds.
    pub latencies: Vec<f64>,
    pub isa: Isa,
}

/// Argmax over the last axis.
pub fn argmax(logits: &[f32], classes: usize) -> Vec<u8> {
    logits.chunks_exact(classes).map(|c| c.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map_or(0, |m| m.0) as u8).collect()
}

/// A loaded 4D-stereo deploy file and its embedded config.
pub struct DeployedStereo {
    pub network: bdc_engine::stereo_net::StereoNetwork,
    pub config: NetConfig,
}

impl DeployedStereo {
    /// The network and its embedded config, checked against each other.
    pub fn new(network: bdc_engine::stereo_net::StereoNetwork, meta: &str) -> Result<Self> {
        let config = NetConfig::from_toml_str(meta).context("its embedded config is invalid")?;
        let m = &config.model;
        if !m.is_stereo() {
            bail!("the network is a 4D-stereo one but its embedded config is the single-frame model");
        }
        let oh = m.occ_head()?;
        if network.lss != m.lss() || network.head.dz != oh.dz || network.head.num_classes != oh.num_classes {
            bail!("the network and its embedded config disagree on the geometry or the head: {:?} vs {:?}", network.lss, m.lss());
        }
        Ok(Self { network, config })
    }

    /// One prepared 4D sample (`18 × 3 × H × W` camera-major images, frame-major geometry):
    /// the authors' three-frame forward; the logits `(X, Y, Z, classes)`.
    pub fn run(&self, isa: Isa, sample: &bdc_data::loader::PreparedSample) -> Result<Vec<f32>> {
        let [h, w] = self.network.lss.input_size;
        let plane = 3 * h * w;
        if sample.frames != 3 || sample.imgs.len() != 18 * plane {
            bail!("{} input values in {} frame(s), the 4D model expects 3 frames × 6 × 3 × {h} × {w}", sample.imgs.len(), sample.frames);
        }
        let frame = |f: usize| crate::inputs::stereo_frame(sample, [h, w], f);
        let geo = bdc_nn::net::StereoGeometry::from_frame_major(&batch_geometry(std::slice::from_ref(sample)), 6)?;
        let xs = [frame(0), frame(1), frame(2)];
        crate::panics::guard(|| self.network.forward(isa, [&xs[0], &xs[1], &xs[2]], [&geo.frames[0], &geo.frames[1], &geo.frames[2]]))
            .map_err(|m| anyhow!("the model file's layers do not fit together (a corrupt or hand-edited file): {m}"))?
            .map(|o| o.logits)
            .map_err(|e| anyhow!(e))
    }
}

/// A loaded BEVDet-Occ deploy file and its embedded config.
pub struct DeployedVoxel {
    pub network: bdc_engine::voxel_net::VoxelNetwork,
    pub config: NetConfig,
}

impl DeployedVoxel {
    /// The network and its embedded config, checked against each other.
    pub fn new(network: bdc_engine::voxel_net::VoxelNetwork, meta: &str) -> Result<Self> {
        let config = NetConfig::from_toml_str(meta).context("its embedded config is invalid")?;
        let m = &config.model;
        if !m.is_voxel() {
            bail!("the network is BEVDet-Occ (3-D convolutions) but its embedded config is another model");
        }
        let oh = m.occ_head()?;
        let vt = &network.view_transformer;
        if vt.lss != m.lss() || network.input_size != m.lss().input_size || network.head.num_classes != oh.num_classes {
            bail!("the network and its embedded config disagree on the geometry or the head: {:?} vs {:?}", vt.lss, m.lss());
        }
        if vt.depth_bins != m.lss().depth_channels() || vt.out_channels != m.lss().out_channels {
            bail!("the network and its embedded config disagree on the depth bins and context channels");
        }
        Ok(Self { network, config })
    }

    /// One sample (`6 × 3 × H × W` NCHW floats): the logits `(X, Y, Z, classes)`.
    pub fn run(&self, isa: Isa, imgs: &[f32], geometry: &bdc_nn::net::CameraGeometry) -> Result<Vec<f32>> {
        let [h, w] = self.network.input_size;
        if imgs.len() != 6 * 3 * h * w {
            bail!("{} input values, the model expects 6 × 3 × {h} × {w}", imgs.len());
        }
        let plan = PoolPlan::from_calibration(&self.network.view_transformer.lss, geometry)?;
        let plane = 3 * h * w;
        let image = |i: usize| Tensor::from_nchw(1, 3, h, w, &imgs[i * plane..(i + 1) * plane]);
        crate::panics::guard(|| self.network.logits(isa, 6, &image, &plan))
            .map_err(|m| anyhow!("the model file's layers do not fit together (a corrupt or hand-edited file): {m}"))
    }
}

pub fn infer(model: &Path, data: &Path, split: &str, out: Option<&Path>, isa: Isa, quiet: bool) -> Result<InferResult> {
    let bytes = std::fs::read(model).with_context(|| format!("cannot read {}", model.display()))?;
    if let (bdc_engine::format::Model::Detector(net), meta) =
        bdc_engine::format::model_from_bytes(&bytes).with_context(|| format!("cannot load {}", model.display()))?
    {
        let deployed = DeployedDet::new(net, &meta).with_context(|| format!("cannot load {}", model.display()))?;
        return deployed.infer(data, split, out, isa, quiet);
    }
    if let (bdc_engine::format::Model::Voxel(net), meta) =
        bdc_engine::format::model_from_bytes(&bytes).with_context(|| format!("cannot load {}", model.display()))?
    {
        let deployed = DeployedVoxel::new(net, &meta).with_context(|| format!("cannot load {}", model.display()))?;
        return infer_with(&deployed.config, deployed.network.head.num_classes, data, split, out, isa, quiet, |s| {
            let geo = batch_geometry(std::slice::from_ref(s));
            let t = Instant::now();
            Ok((deployed.run(isa, &s.imgs, &geo)?, t.elapsed().as_secs_f64()))
        });
    }
    if let (bdc_engine::format::Model::Stereo(net), meta) =
        bdc_engine::format::model_from_bytes(&bytes).with_context(|| format!("cannot load {}", model.display()))?
    {
        let deployed = DeployedStereo::new(net, &meta).with_context(|| format!("cannot load {}", model.display()))?;
        // The 4D model's plans depend on the frames' relative poses, so they are part of each
        // sample's time.
        return infer_with(&deployed.config, deployed.network.head.num_classes, data, split, out, isa, quiet, |s| {
            let t = Instant::now();
            Ok((deployed.run(isa, s)?, t.elapsed().as_secs_f64()))
        });
    }
    let deployed = Deployed::from_bytes(&bytes).with_context(|| format!("cannot load {}", model.display()))?;
    let classes = deployed.network.head.num_classes;
    infer_with(&deployed.config, classes, data, split, out, isa, quiet, |sample| {
        let plan = deployed.plan(&batch_geometry(std::slice::from_ref(sample)))?;
        let t = Instant::now();
        Ok((deployed.run(isa, &sample.imgs, &plan)?, t.elapsed().as_secs_f64()))
    })
}

/// The loop of `infer` over a split: `run` gives one sample's logits and its engine time.
fn infer_with(
    cfg: &NetConfig,
    classes: usize,
    data: &Path,
    split: &str,
    out: Option<&Path>,
    isa: Isa,
    quiet: bool,
    run: impl Fn(&bdc_data::loader::PreparedSample) -> Result<(Vec<f32>, f64)>,
) -> Result<InferResult> {
    let dims = label_dims(cfg);
    // Labels are optional here: a deployment may have none.
    let stream = test_stream(cfg, data, split, None)?;
    let mut confusion = Confusion::default();
    let (mut latencies, mut labelled) = (Vec::new(), true);
    let bar = if quiet { indicatif::ProgressBar::hidden() } else { indicatif::ProgressBar::new(stream.len() as u64) };
    for sample in stream {
        let sample = sample?;
        labelled &= sample.labels.is_some();
        let (logits, seconds) = run(&sample)?;
        latencies.push(seconds);
        let pred = argmax(&logits, classes);
        if let Some(labels) = &sample.labels {
            confusion.add(&labels.semantics, &pred, &labels.mask_camera)?;
        }
        if let Some(dir) = out {
            let n = pred.len();
            Occ3dLabels { dims, semantics: pred, mask_lidar: vec![1; n], mask_camera: vec![1; n] }
                .save(&dir.join(&sample.token).join("pred.npz"))?;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let samples = latencies.len();
    Ok(InferResult { eval: labelled.then_some(EvalResult { confusion, samples, ray: None }), detection: None, latencies, isa })
}

/// How the engine agrees with the training graph's eval forward on one ISA path.
#[derive(Debug, Clone, serde::Serialize)]
pub struct IsaAgreement {
    pub isa: String,
    /// Voxels whose argmax equals the training graph's, over all voxels.
    pub argmax_equal: f64,
    /// Voxels whose argmax differs where the training graph's own logits for the two labels are
    /// further apart than float rounding (`TIE_TOLERANCE` of the largest logit): a difference
    /// that no summation order explains. 0 for a correct engine.
    pub argmax_beyond_ties: usize,
    pub miou_engine: f64,
    pub max_abs_logit_diff: f64,
    /// Logits bit-identical to the first (portable) path's.
    pub identical_to_scalar: bool,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct Agreement {
    pub samples: usize,
    pub miou_graph: f64,
    pub paths: Vec<IsaAgreement>,
}

/// The relative logit gap under which two labels are a near-tie: the engine's float kernels sum
/// in another order than burn's, so labels this close may swap (f32 sums of a few hundred
/// products carry ~1e-6 relative error; 1e-4 leaves a wide margin and still names a real defect,
/// whose logits differ by whole units).
pub const TIE_TOLERANCE: f32 = 1e-4;

/// Runs `src` through the training graph (eval) and the engine on every ISA path over a split.
pub fn agreement(src: &ModelSource, data: &Path, split: &str) -> Result<Agreement> {
    let (cfg, net) = load_net(src)?;
    let device = Device::flex();
    // Either model: a run of one sample on one ISA path.
    let (mut single, mut stereo, mut voxel) = (None, None, None);
    match &net {
        bdc_nn::net::OccNet::Single(n) => single = Some(Deployed { network: crate::lower::network(n)?, config: cfg.clone() }),
        bdc_nn::net::OccNet::Voxel(n) => voxel = Some(DeployedVoxel { network: crate::lower::voxel_network(n)?, config: cfg.clone() }),
        bdc_nn::net::OccNet::Stereo(n) => stereo = Some(DeployedStereo { network: crate::lower::stereo_network(n)?, config: cfg.clone() }),
    }
    let run = |isa: Isa, sample: &bdc_data::loader::PreparedSample, geo: &bdc_nn::net::CameraGeometry| -> Result<Vec<f32>> {
        match (&single, &stereo, &voxel) {
            (Some(d), _, _) => d.run(isa, &sample.imgs, &d.plan(geo)?),
            (_, Some(d), _) => d.run(isa, sample),
            (_, _, Some(d)) => d.run(isa, &sample.imgs, geo),
            _ => unreachable!("one of the three is built"),
        }
    };
    let classes = cfg.model.occ_head()?.num_classes;
    let stream = test_stream(&cfg, data, split, Some(true))?;
    let isas = Isa::available();
    let mut graph_conf = Confusion::default();
    let mut confs = vec![Confusion::default(); isas.len()];
    let mut equal = vec![0usize; isas.len()];
    let mut beyond_ties = vec![0usize; isas.len()];
    let mut max_diff = vec![0.0f64; isas.len()];
    let mut identical = vec![true; isas.len()];
    let (mut voxels, mut samples) = (0usize, 0usize);
    for sample in stream {
        let sample = sample?;
        let labels = sample.labels.as_ref().ok_or_else(|| anyhow!("sample {} has no labels", sample.token))?;
        let (x, geo) = crate::inputs::batch_inputs(std::slice::from_ref(&sample), &device);
        let graph: Vec<f32> = net.forward(x, &geo)?.logits.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default();
        let graph_pred = argmax(&graph, classes);
        // The largest logit of the sample, the scale of a near-tie.
        let scale = graph.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        graph_conf.add(&labels.semantics, &graph_pred, &labels.mask_camera)?;
        let mut first: Option<Vec<f32>> = None;
        for (k, &isa) in isas.iter().enumerate() {
            let logits = run(isa, &sample, &geo)?;
            let pred = argmax(&logits, classes);
            equal[k] += pred.iter().zip(&graph_pred).filter(|(a, b)| a == b).count();
            beyond_ties[k] += pred
                .iter()
                .zip(&graph_pred)
                .enumerate()
                .filter(|(v, (a, b))| {
                    a != b && graph[v * classes + **b as usize] - graph[v * classes + **a as usize] > TIE_TOLERANCE * scale
                })
                .count();
            confs[k].add(&labels.semantics, &pred, &labels.mask_camera)?;
            max_diff[k] = logits.iter().zip(&graph).map(|(a, b)| (a - b).abs() as f64).fold(max_diff[k], f64::max);
            match &first {
                None => first = Some(logits),
                Some(f) => identical[k] &= *f == logits,
            }
        }
        voxels += graph_pred.len();
        samples += 1;
    }
    Ok(Agreement {
        samples,
        miou_graph: graph_conf.miou(),
        paths: isas
            .iter()
            .enumerate()
            .map(|(k, isa)| IsaAgreement {
                isa: isa.name().into(),
                argmax_equal: equal[k] as f64 / voxels.max(1) as f64,
                argmax_beyond_ties: beyond_ties[k],
                miou_engine: confs[k].miou(),
                max_abs_logit_diff: max_diff[k],
                identical_to_scalar: identical[k],
            })
            .collect(),
    })
}

/// A loaded detector deploy file (BEVDet in the engine) with its embedded config.
pub struct DeployedDet {
    pub network: bdc_engine::net::DetNetwork,
    pub config: NetConfig,
    pub decode: bdc_data::detection::decode::DecodeConfig,
}

impl DeployedDet {
    /// The network and its embedded config, checked against each other.
    pub fn new(network: bdc_engine::net::DetNetwork, meta: &str) -> Result<Self> {
        let config = NetConfig::from_toml_str(meta).context("its embedded config is invalid")?;
        let m = &config.model;
        if !m.is_detector() {
            bail!("the network is a detector but its embedded config is an occupancy network's");
        }
        let lss = m.lss();
        if network.input_size != lss.input_size || network.view_transformer.lss != lss {
            bail!("the network and its embedded config disagree on the input size or the view transformer");
        }
        let classes = m.det_head()?.tasks[0].num_class;
        let widths: Vec<usize> = network.head.heads.iter().map(|(_, out)| out.co).collect();
        if widths != [2, 1, 3, 2, 2, classes] {
            bail!("the network's head outputs {widths:?} channels; the config's are [2, 1, 3, 2, 2, {classes}]");
        }
        let decode = crate::detect::decode_config(&config)?;
        Ok(Self { network, config, decode })
    }

    /// The head's six maps of one sample, each `(c, H, W)` (the training graph's layout).
    pub fn maps(&self, isa: Isa, imgs: &[f32], geometry: &bdc_nn::net::CameraGeometry) -> Result<Vec<Vec<f32>>> {
        let [h, w] = self.network.input_size;
        if imgs.len() != 6 * 3 * h * w {
            bail!("{} input values, the model expects 6 × 3 × {h} × {w}", imgs.len());
        }
        let plan = PoolPlan::from_calibration(&self.network.view_transformer.lss, geometry)?;
        let plane = 3 * h * w;
        let image = |i: usize| Tensor::from_nchw(1, 3, h, w, &imgs[i * plane..(i + 1) * plane]);
        let maps = crate::panics::guard(|| self.network.maps(isa, 6, &image, &plan, 1))
            .map_err(|m| anyhow!("the model file's layers do not fit together (a corrupt or hand-edited file): {m}"))?;
        Ok(maps.iter().map(nchw).collect())
    }

    /// One sample's boxes (ego frame, bottom-centre z), as the training graph's eval decodes them.
    pub fn boxes(&self, isa: Isa, imgs: &[f32], geometry: &bdc_nn::net::CameraGeometry) -> Result<Vec<bdc_data::detection::boxes::DetBox>> {
        let maps = self.maps(isa, imgs, geometry)?;
        Ok(decode_maps(&maps, self.network.view_transformer.grid, &self.decode))
    }

    /// `infer` of a detector: the results file (`OUT/results_nusc.json`) and, where the split
    /// has annotations, the devkit's metric.
    fn infer(&self, data: &Path, split: &str, out: Option<&Path>, isa: Isa, quiet: bool) -> Result<InferResult> {
        let mut latencies = Vec::new();
        let d = crate::detect::detect_split(&self.config, data, split, quiet, |s| {
            let geo = batch_geometry(std::slice::from_ref(s));
            let t = Instant::now();
            let found = self.boxes(isa, &s.imgs, &geo)?;
            latencies.push(t.elapsed().as_secs_f64());
            Ok(found)
        })?;
        let annotated = d.nusc.root.join(&d.nusc.version).join("sample_annotation.json").is_file();
        let detection = match out {
            Some(dir) => {
                let path = dir.join("results_nusc.json");
                d.write(&path)?;
                annotated.then(|| d.score(&path)).transpose()?
            }
            None if annotated => {
                let path = crate::outputs::scratch_file("results_nusc.json")?;
                let m = d.write(&path).and_then(|_| d.score(&path));
                crate::outputs::remove_scratch(&path);
                Some(m?)
            }
            None => None,
        };
        Ok(InferResult { eval: None, detection, latencies, isa })
    }
}

/// An NHWC engine tensor of batch 1 as `(C, H, W)`.
fn nchw(t: &Tensor) -> Vec<f32> {
    let (h, w, c) = (t.h, t.w, t.c);
    let mut out = vec![0.0f32; c * h * w];
    for y in 0..h {
        for x in 0..w {
            for k in 0..c {
                out[(k * h + y) * w + x] = t.data[(y * w + x) * c + k];
            }
        }
    }
    out
}

/// The six maps `(c, H, W)` of one sample decoded and scale-NMS'd (`grid`: the BEV grid, x then y).
pub fn decode_maps(
    maps: &[Vec<f32>],
    grid: [usize; 3],
    cfg: &bdc_data::detection::decode::DecodeConfig,
) -> Vec<bdc_data::detection::boxes::DetBox> {
    use bdc_data::detection::decode::{decode, scale_nms, TaskMaps};
    let [w, h, _] = grid;
    let classes = maps[5].len() / (w * h).max(1);
    let m =
        TaskMaps { reg: &maps[0], height: &maps[1], dim: &maps[2], rot: &maps[3], vel: &maps[4], heatmap: &maps[5], classes, map: [w, h] };
    scale_nms(&decode(&m, cfg), cfg)
}

/// A detector's six head maps read from `.npy` files in `dir` (`reg.npy`, `height.npy`,
/// `dim.npy`, `rot.npy`, `vel.npy`, `heatmap.npy`, each f32 `(1, c, Dy, Dx)` or `(c, Dy, Dx)`):
/// what `export --onnx --check` writes for the training graph, and what any runtime's outputs
/// give saved with numpy. Each header is checked against the config's head and BEV grid
/// before its values are read, so a wrong or hostile file is named, not allocated.
pub fn read_det_maps(dir: &Path, cfg: &NetConfig) -> Result<Vec<Vec<f32>>> {
    let head = cfg.model.det_head()?;
    let [w, h, _] = cfg.model.lss().grid.size();
    // The head runs on the BEV map itself (BEVDet's `out_size_factor` is relative to the
    // coder's voxel size, not to this grid).
    let (dy, dx) = (h, w);
    let ch = &head.common_heads;
    let classes = head.tasks.first().map_or(0, |t| t.num_class);
    let channels = [ch.reg[0], ch.height[0], ch.dim[0], ch.rot[0], ch.vel[0], classes];
    let mut maps = Vec::with_capacity(6);
    for (name, c) in bdc_engine::net::CENTER_HEAD_OUTPUTS.iter().zip(channels) {
        let path = dir.join(format!("{name}.npy"));
        let file = std::fs::File::open(&path).with_context(|| format!("{}: the `{name}` map", path.display()))?;
        let npy = npyz::NpyFile::new(std::io::BufReader::new(file)).with_context(|| format!("{}: not a .npy array", path.display()))?;
        let shape: Vec<u64> = npy.shape().to_vec();
        let want = [c as u64, dy as u64, dx as u64];
        if shape != [1, want[0], want[1], want[2]] && shape[..] != want[..] {
            bail!("{}: shape {shape:?}, the config's head makes `{name}` (1, {c}, {dy}, {dx})", path.display());
        }
        if npy.order() != npyz::Order::C {
            bail!("{}: Fortran order; save the array in C order (numpy's default)", path.display());
        }
        let dtype = npy.dtype().descr();
        maps.push(npy.into_vec::<f32>().with_context(|| format!("{}: dtype {dtype}, expected float32 ('<f4')", path.display()))?);
    }
    Ok(maps)
}

/// How the engine's boxes agree with the training graph's on one ISA path.
#[derive(Debug, Clone, serde::Serialize)]
pub struct DetIsaAgreement {
    pub isa: String,
    /// Largest |Δ| of any head map value, relative to the map's largest |value|.
    pub max_relative_map_diff: f64,
    /// Samples whose boxes are the training graph's: the same count, labels and order, centres
    /// within 1 mm and scores within 1e-4.
    pub same_boxes: usize,
    pub boxes: usize,
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct DetAgreement {
    pub samples: usize,
    pub boxes_graph: usize,
    pub paths: Vec<DetIsaAgreement>,
}

/// Whether two samples' boxes are the same detections.
pub fn same_boxes(a: &[bdc_data::detection::boxes::DetBox], b: &[bdc_data::detection::boxes::DetBox]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| {
            x.label == y.label && (x.score - y.score).abs() <= 1e-4 && (0..3).all(|i| (x.center[i] - y.center[i]).abs() <= 1e-3)
        })
}

/// A detector through the training graph and the engine on every ISA path over a split.
pub fn det_agreement(src: &ModelSource, data: &Path, split: &str) -> Result<DetAgreement> {
    let device = Device::flex();
    let (cfg, net) = crate::detect::load_detector_on(src, &device)?;
    let decode = crate::detect::decode_config(&cfg)?;
    let deployed = DeployedDet { network: crate::lower::detector_network(&net)?, config: cfg.clone(), decode: decode.clone() };
    let isas = Isa::available();
    let stream = test_stream(&cfg, data, split, Some(false))?;
    let mut paths: Vec<DetIsaAgreement> =
        isas.iter().map(|i| DetIsaAgreement { isa: i.name().into(), max_relative_map_diff: 0.0, same_boxes: 0, boxes: 0 }).collect();
    let (mut samples, mut boxes_graph) = (0, 0);
    for sample in stream {
        let sample = sample?;
        let (x, geo) = crate::inputs::batch_inputs(std::slice::from_ref(&sample), &device);
        let out = net.forward(x, &geo)?;
        let t = out.tasks.into_iter().next().ok_or_else(|| anyhow!("the head has no task"))?;
        let graph: Vec<Vec<f32>> = [t.reg, t.height, t.dim, t.rot, t.vel, t.heatmap]
            .into_iter()
            .map(|m| m.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| anyhow!("{e:?}")))
            .collect::<Result<_>>()?;
        let graph_boxes = decode_maps(&graph, deployed.network.view_transformer.grid, &decode);
        boxes_graph += graph_boxes.len();
        for (k, &isa) in isas.iter().enumerate() {
            let maps = deployed.maps(isa, &sample.imgs, &geo)?;
            for (a, b) in maps.iter().zip(&graph) {
                let scale = b.iter().fold(1e-6f32, |m, v| m.max(v.abs())) as f64;
                let d = a.iter().zip(b).fold(0f64, |m, (x, y)| m.max((x - y).abs() as f64));
                paths[k].max_relative_map_diff = paths[k].max_relative_map_diff.max(d / scale);
            }
            let engine_boxes = decode_maps(&maps, deployed.network.view_transformer.grid, &decode);
            paths[k].boxes += engine_boxes.len();
            paths[k].same_boxes += usize::from(same_boxes(&engine_boxes, &graph_boxes));
        }
        samples += 1;
    }
    Ok(DetAgreement { samples, boxes_graph, paths })
}
