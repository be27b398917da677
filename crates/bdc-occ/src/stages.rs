//! The engine against the training graph stage by stage (`check-engine --stages`), for the
//! 4D-stereo and the single-frame models: where their logits part, and whether a stage parts
//! on its own or only inherits a difference.
//!
//! Why: a binarized network turns one activation whose pre-sign value sits within rounding of
//! 0 into a flipped ±1, and the layers after it into differences of order 1, so a logit gap
//! alone cannot tell a cascade of such ties from a defect (issue 23: a 1-epoch 4D demo model
//! agreed on 96 % of its argmaxes while the fixtures passed). Each stage is therefore run
//! twice: **free** (the engine's own upstream, as deployed) and **forced** (the training
//! graph's upstream tensors fed in). A defect makes its stage part when forced, on many
//! elements; a tie cascade makes a forced stage agree but for a few elements around each
//! flipped sign. The report gives, per stage tensor, the largest difference relative to the
//! tensor's largest value and the fraction of elements beyond 1e-3 of it.
use crate::deploy::{Deployed, DeployedStereo};
use crate::eval::load_net;
use crate::inputs::{batch_inputs, test_stream};
use anyhow::{anyhow, bail, Result};
use bdc_engine::stereo_net::ImageFeatures;
use bdc_engine::{Isa, Tensor as EngineTensor};
use bdc_nn::burn::tensor::{Device, Tensor};
use bdc_nn::net::{BevDetOcc, BevStereo4DOcc, NetConfig, OccNet, StereoGeometry};
use serde::Serialize;
use std::path::Path;

/// Elements beyond this fraction of a tensor's largest |value| count as parted.
pub const PARTED: f32 = 1e-3;

/// One compared tensor of one stage.
#[derive(Debug, Clone, Serialize)]
pub struct StageDiff {
    pub stage: String,
    /// `free` (the engine's own upstream), `forced` (the graph's upstream fed in) or
    /// `crossed` (the graph's stage on the engine's upstream).
    pub mode: &'static str,
    pub elements: usize,
    /// max |engine − graph| / max |graph|.
    pub max_relative: f32,
    /// Elements with |engine − graph| > `PARTED` · max |graph|.
    pub parted: usize,
}

impl StageDiff {
    fn of(stage: &str, mode: &'static str, engine: &[f32], graph: &[f32]) -> Result<Self> {
        if engine.len() != graph.len() {
            bail!("stage {stage}: the engine gives {} values, the graph {}", engine.len(), graph.len());
        }
        let scale = graph.iter().fold(1e-12f32, |m, v| m.max(v.abs()));
        let diffs = engine.iter().zip(graph).map(|(a, b)| (a - b).abs());
        let (max, parted) = diffs.fold((0f32, 0usize), |(m, p), d| (m.max(d), p + usize::from(d > PARTED * scale)));
        Ok(Self { stage: stage.into(), mode, elements: graph.len(), max_relative: max / scale, parted })
    }

    pub fn parted_fraction(&self) -> f64 {
        self.parted as f64 / self.elements.max(1) as f64
    }
}

/// Stage diffs summed over samples: one row per (stage, mode), its elements and parted counts
/// added, its largest relative difference kept.
#[derive(Default)]
struct Table(Vec<StageDiff>);

impl Table {
    fn add(&mut self, d: StageDiff) {
        match self.0.iter_mut().find(|t| t.stage == d.stage && t.mode == d.mode) {
            Some(t) => {
                t.elements += d.elements;
                t.parted += d.parted;
                t.max_relative = t.max_relative.max(d.max_relative);
            }
            None => self.0.push(d),
        }
    }
}

fn host(t: Tensor<4>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default()
}

/// A `(N, C, H, W)` graph tensor in the engine's NHWC layout.
fn engine_tensor(t: &Tensor<4>) -> EngineTensor {
    let [n, c, h, w] = t.dims();
    EngineTensor::from_nchw(n, c, h, w, &host(t.clone()))
}

/// An engine NHWC tensor as a graph `(N, C, H, W)` tensor on `device`.
fn graph_tensor(t: &EngineTensor, device: &Device) -> Tensor<4> {
    Tensor::<4>::from_data(bdc_nn::burn::tensor::TensorData::new(t.to_nchw(), [t.n, t.c, t.h, t.w]), device)
}

/// The stage table of whichever model `src` holds (see [`single_stages`], [`stereo_stages`]).
pub fn stages(src: &crate::eval::ModelSource, data: &Path, split: &str, samples: usize, isa: Isa) -> Result<Vec<StageDiff>> {
    let (cfg, net) = load_net(src)?;
    match &net {
        OccNet::Single(graph_net) => single_stages(&cfg, graph_net, data, split, samples, isa),
        OccNet::Voxel(_) => anyhow::bail!(
            "--stages compares the BEV networks' stages; for BEVDet-Occ, check-engine without --stages compares the engine's logits with the training graph's"
        ),
        OccNet::Stereo(graph_net) => stereo_stages(&cfg, graph_net, data, split, samples, isa),
    }
}

/// The single-frame model's stage table over the first `samples` samples of `split`, on
/// `isa`: free (the deployed forward's intermediates: the image neck, the BEV map, each BEV
/// backbone stage, the BEV neck, the logits); forced (the engine's image neck on the graph's
/// backbone features, and its BEV backbone, neck and head on the graph's BEV map); crossed
/// (the graph's BEV backbone, neck and head on the engine's BEV map, against the engine's
/// free logits: agreement there with free logits that part means the BEV part computes the
/// same function in both and the parting comes from the rounding of its input alone).
fn single_stages(cfg: &NetConfig, graph_net: &BevDetOcc, data: &Path, split: &str, samples: usize, isa: Isa) -> Result<Vec<StageDiff>> {
    let deployed = Deployed { network: crate::lower::network(graph_net)?, config: cfg.clone() };
    let engine = &deployed.network;
    let device = Device::flex();
    let mut table = Table::default();
    let mut add = |d: StageDiff| table.add(d);
    let logits_of = |t: Tensor<5>| t.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default();
    for sample in test_stream(cfg, data, split, Some(true))?.take(samples) {
        let sample = sample?;
        let (x, geo) = batch_inputs(std::slice::from_ref(&sample), &device);
        let g = graph_net.forward(x, &geo)?;
        let plan = deployed.plan(&geo)?;
        let [h, w] = engine.input_size;
        let imgs = EngineTensor::from_nchw(6, 3, h, w, &sample.imgs);
        let free = crate::panics::guard(|| engine.forward(isa, &imgs, &plan, 1)).map_err(|m| anyhow!("engine forward: {m}"))?;
        let graph_logits = logits_of(g.logits.clone());
        add(StageDiff::of("neck", "free", &free.neck.to_nchw(), &host(g.neck.clone()))?);
        add(StageDiff::of("bev", "free", &free.bev.to_nchw(), &host(g.bev.clone()))?);
        for (i, (e, gt)) in free.bev_backbone.iter().zip(&g.bev_backbone).enumerate() {
            add(StageDiff::of(&format!("bev_backbone.{i}"), "free", &e.to_nchw(), &host(gt.clone()))?);
        }
        add(StageDiff::of("bev_neck", "free", &free.bev_neck.to_nchw(), &host(g.bev_neck.clone()))?);
        add(StageDiff::of("logits", "free", &free.logits, &graph_logits)?);

        // Forced: the engine's image neck on the graph's backbone outputs, and its BEV part
        // on the graph's BEV map.
        let feats: Vec<EngineTensor> = g.img_backbone.iter().map(engine_tensor).collect();
        let neck = crate::panics::guard(|| engine.img_neck.forward(isa, &feats)).map_err(|m| anyhow!("engine neck: {m}"))?;
        add(StageDiff::of("neck", "forced", &neck.to_nchw(), &host(g.neck.clone()))?);
        let (stages, bev_neck, logits) = crate::panics::guard(|| engine.bev_encoder_and_head(isa, &engine_tensor(&g.bev)))
            .map_err(|m| anyhow!("engine BEV part: {m}"))?;
        for (i, (e, gt)) in stages.iter().zip(&g.bev_backbone).enumerate() {
            add(StageDiff::of(&format!("bev_backbone.{i}"), "forced", &e.to_nchw(), &host(gt.clone()))?);
        }
        add(StageDiff::of("bev_neck", "forced", &bev_neck.to_nchw(), &host(g.bev_neck.clone()))?);
        add(StageDiff::of("logits", "forced", &logits, &graph_logits)?);

        // Crossed: the graph's BEV part on the engine's own BEV map.
        let stages = graph_net.img_bev_encoder_backbone.forward(graph_tensor(&free.bev, &device));
        let bev_neck = graph_net.img_bev_encoder_neck.forward(stages[0].clone(), stages[stages.len() - 1].clone());
        let crossed = logits_of(graph_net.occ_head.forward(bev_neck).logits);
        add(StageDiff::of("logits", "crossed", &free.logits, &crossed)?);
    }
    Ok(table.0)
}

/// The stage table of the first `samples` samples of `split` (summed over them), on `isa`.
#[allow(clippy::needless_range_loop)] // frame f indexes the graph's, the engine's and the calibration's lists alike
fn stereo_stages(
    cfg: &NetConfig,
    graph_net: &BevStereo4DOcc,
    data: &Path,
    split: &str,
    samples: usize,
    isa: Isa,
) -> Result<Vec<StageDiff>> {
    let deployed = DeployedStereo { network: crate::lower::stereo_network(graph_net)?, config: cfg.clone() };
    let engine = &deployed.network;
    let device = Device::flex();
    let mut table = Table::default();
    let mut add = |d: StageDiff| table.add(d);
    for sample in test_stream(cfg, data, split, Some(true))?.take(samples) {
        let sample = sample?;
        let (x, geo) = batch_inputs(std::slice::from_ref(&sample), &device);
        let stereo_geo = StereoGeometry::from_frame_major(&geo, 6)?;
        let g = graph_net.forward(x, &stereo_geo)?;
        let [h, w] = engine.lss.input_size;
        let plane = 3 * h * w;
        let imgs = [0, 1, 2].map(|f| crate::inputs::stereo_frame(&sample, [h, w], f));
        let frames = [&stereo_geo.frames[0], &stereo_geo.frames[1], &stereo_geo.frames[2]];
        let err = |e: String| anyhow!(e);

        // Free: the deployed forward's own intermediates.
        let free = crate::panics::guard(|| engine.forward(isa, [&imgs[0], &imgs[1], &imgs[2]], frames))
            .map_err(|m| anyhow!("engine forward: {m}"))?
            .map_err(err)?;
        for f in 0..2 {
            let gf = &g.frames[f];
            add(StageDiff::of(
                &format!("frame{f}.stereo_feat"),
                "free",
                &free.frames[f].stereo_feat.to_nchw(),
                &host(gf.stereo_feat.clone()),
            )?);
            add(StageDiff::of(&format!("frame{f}.neck"), "free", &free.frames[f].neck.to_nchw(), &host(gf.neck.clone()))?);
            add(StageDiff::of(
                &format!("frame{f}.cost_volume"),
                "free",
                &free.frames[f].cost_volume.to_nchw(),
                &host(gf.cost_volume.clone()),
            )?);
            add(StageDiff::of(&format!("frame{f}.bev"), "free", &free.bevs[f].bev.to_nchw(), &host(gf.bev.clone()))?);
            add(StageDiff::of(
                &format!("frame{f}.pre_process"),
                "free",
                &free.bevs[f].pre_process.to_nchw(),
                &host(gf.pre_process.clone()),
            )?);
        }
        let graph_logits = g.logits.clone().into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default();
        add(StageDiff::of("logits", "free", &free.logits, &graph_logits)?);

        // The image neck (binary) on the backbone's outputs: forced (the engine's neck on the
        // graph's backbone features) and crossed (the graph's neck on the engine's).
        for f in 0..2 {
            let gf = &g.frames[f];
            let per_image = |t: &Tensor<4>, i: usize| {
                let [_, c, h, w] = t.dims();
                t.clone().slice([i..i + 1, 0..c, 0..h, 0..w])
            };
            let (mut forced, mut crossed, mut backbone_engine, mut backbone_graph) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
            for i in 0..6 {
                let one = EngineTensor::from_vec(1, h, w, 3, imgs[f].data[i * plane..(i + 1) * plane].to_vec());
                let engine_feats: Vec<EngineTensor> = engine.img_backbone.forward(isa, &one).into_iter().skip(1).collect();
                let graph_feats: Vec<Tensor<4>> = gf.img_backbone.iter().map(|t| per_image(t, i)).collect();
                for (e, gt) in engine_feats.iter().zip(&graph_feats) {
                    backbone_engine.extend(e.to_nchw());
                    backbone_graph.extend(host(gt.clone()));
                }
                forced.extend(engine.img_neck.forward(isa, &graph_feats.iter().map(engine_tensor).collect::<Vec<_>>()).to_nchw());
                crossed.extend(host(graph_net.img_neck.forward(engine_feats.iter().map(|t| graph_tensor(t, &device)).collect())));
            }
            add(StageDiff::of(&format!("frame{f}.backbone"), "free", &backbone_engine, &backbone_graph)?);
            add(StageDiff::of(&format!("frame{f}.neck"), "forced", &forced, &host(gf.neck.clone()))?);
            add(StageDiff::of(&format!("frame{f}.neck"), "crossed", &free.frames[f].neck.to_nchw(), &crossed)?);
        }

        // Forced: each stage from the graph's own upstream tensors.
        let key = engine.key_frame(frames[0]).map_err(err)?;
        let adjacent = [g.frames[1].stereo_feat.clone(), g.frame2_stereo_feat.clone()];
        for f in 0..2 {
            let gf = &g.frames[f];
            let plan = engine.stereo_plan(frames[f], frames[f + 1]).map_err(err)?;
            let im = engine.image_features(isa, &imgs[f], &engine_tensor(&adjacent[f]), &plan).map_err(err)?;
            add(StageDiff::of(&format!("frame{f}.stereo_feat"), "forced", &im.stereo_feat.to_nchw(), &host(gf.stereo_feat.clone()))?);
            add(StageDiff::of(&format!("frame{f}.cost_volume"), "forced", &im.cost_volume.to_nchw(), &host(gf.cost_volume.clone()))?);
            let forced_features = ImageFeatures {
                stereo_feat: engine_tensor(&gf.stereo_feat),
                neck: engine_tensor(&gf.neck),
                cost_volume: engine_tensor(&gf.cost_volume),
            };
            let pool = engine.pool_plan(frames[f], &key).map_err(err)?;
            let bev = engine.frame_bev(isa, &forced_features, &key, &pool, 1).map_err(err)?;
            add(StageDiff::of(&format!("frame{f}.bev"), "forced", &bev.bev.to_nchw(), &host(gf.bev.clone()))?);
            add(StageDiff::of(&format!("frame{f}.pre_process"), "forced", &bev.pre_process.to_nchw(), &host(gf.pre_process.clone()))?);
        }
        let (bev_cat, logits) = engine.fuse(isa, &engine_tensor(&g.frames[1].pre_process), &engine_tensor(&g.frames[0].pre_process));
        add(StageDiff::of("bev_cat", "forced", &bev_cat.to_nchw(), &host(g.bev_cat.clone()))?);
        add(StageDiff::of("logits", "forced", &logits, &graph_logits)?);

        // Crossed: the training graph's fusion from the engine's own pre-processed BEVs,
        // against the engine's free logits. Agreement here with free logits that part means
        // both compute the same function and the parting comes from the rounding of their
        // inputs alone (a cascade of sign ties), not from either implementation.
        let crossed = graph_net.fuse(graph_tensor(&free.bevs[1].pre_process, &device), graph_tensor(&free.bevs[0].pre_process, &device));
        let crossed_logits = crossed.head.logits.into_data().convert::<f32>().try_into_vec::<f32>().unwrap_or_default();
        add(StageDiff::of("logits", "crossed", &free.logits, &crossed_logits)?);
    }
    Ok(table.0)
}
