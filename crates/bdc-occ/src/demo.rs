//! `bdc-occ demo`: synthesize a tiny world, train the demo BDC-T on its train scenes, evaluate
//! on the held-out scenes, render, and compare with the best trivial predictor (the majority
//! class of each voxel height, learned from the training labels).
use crate::eval::ModelSource;
use crate::train::{train, TrainOptions};
use anyhow::{Context, Result};
use bdc_data::metric::Confusion;
use bdc_data::nuscenes::NuScenes;
use bdc_data::occ3d::{Occ3dLabels, FREE, NUM_CLASSES};
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use std::path::Path;

pub const DEMO_CONFIG: &str = include_str!("../../../configs/demo-bdc-t.toml");

/// Per-height majority class over the camera-visible training voxels, scored on `split`.
pub fn height_majority_baseline(data: &Path, split: &str) -> Result<f64> {
    let ns = NuScenes::open(data, &NuScenes::detect_version(data)?)?;
    let load = |split: &str| -> Result<Vec<Occ3dLabels>> {
        ns.split_samples(split, None)?.iter().map(|t| Ok(Occ3dLabels::load(&ns.sample_info(t)?.labels, None)?)).collect()
    };
    let train = load("train")?;
    let dz = train.first().map(|l| l.dims[2]).unwrap_or(0);
    let mut counts = vec![[0u64; NUM_CLASSES]; dz];
    for l in &train {
        for (i, (&s, &m)) in l.semantics.iter().zip(&l.mask_camera).enumerate() {
            if m != 0 {
                counts[i % dz][s as usize] += 1;
            }
        }
    }
    let majority: Vec<u8> = counts.iter().map(|c| (0..NUM_CLASSES).max_by_key(|&k| c[k]).unwrap_or(FREE as usize) as u8).collect();
    let mut conf = Confusion::default();
    for l in load(split)? {
        let pred: Vec<u8> = (0..l.semantics.len()).map(|i| majority[i % dz]).collect();
        conf.add(&l.semantics, &pred, &l.mask_camera)?;
    }
    Ok(conf.miou())
}

/// The demo's world: many short scenes rather than a few long ones, so that the network sees
/// many streets (the synthesis runs its samples in parallel, ~0.15 s each on 2 cores). 80
/// scenes of 2 samples held out 2.5 mIoU more than 20 of 8 at the same training cost
/// (BENCHMARKS.md, "A demo that sees objects"). Three parts: 60 train scenes, 20 validation
/// scenes (every setting of the demo was chosen on them) and 20 test scenes, which the demo
/// reports and nothing was tuned on.
pub const DEMO_SCENES: usize = 100;
pub const DEMO_SAMPLES_PER_SCENE: usize = 2;
pub const DEMO_VAL_FRACTION: f64 = 0.2;
pub const DEMO_TEST_FRACTION: f64 = 0.2;
/// The split the demo reports.
pub const DEMO_REPORT_SPLIT: &str = "test";
/// The 4D demo's world (`DIR/data-4d`): its network needs each key frame's previous frames, so
/// it keeps fewer, longer scenes.
pub const DEMO_4D_SCENES: usize = 20;
pub const DEMO_4D_SAMPLES_PER_SCENE: usize = 8;

/// Training epochs over the demo world's train scenes (fixed rather than timed, so that a
/// seed gives one result on any machine), sized to the 10-minute budget on 2 cores: the
/// batch of 2 runs as two CPU replicas of 1 (`--devices cpu:2`, synchronised batch norms and
/// a batch-wide loss normaliser, so the same steps as one net of batch 2), ~1.5× faster than
/// one net, which buys 17 epochs where one net had time for 11 (BENCHMARKS.md, "Training
/// throughput").
pub const DEMO_EPOCHS: usize = 17;
/// The demo's CPU replicas (one sample each).
pub const DEMO_CPU_REPLICAS: usize = 2;
pub const DEMO_4D_EPOCHS: usize = 6;

pub struct DemoOptions {
    pub out: std::path::PathBuf,
    /// `None`: `DEMO_EPOCHS` (`DEMO_4D_EPOCHS` with `stereo`).
    pub epochs: Option<usize>,
    /// An optional wall-clock cap on training (checked at each epoch's end).
    pub train_seconds: Option<f64>,
    pub seed: u64,
    /// The 4D-stereo demo network (`configs/demo-bdc-t-4d.toml`).
    pub stereo: bool,
    /// Where to train and evaluate: `None` the demo's two CPU replicas of one sample; a GPU
    /// (`cuda`, `wgpu`, `vulkan`) takes the same batch of 2 on one device, several CUDA GPUs split it.
    pub devices: Option<crate::devices::DeviceChoice>,
    /// 3D object detection (`demo --task det`): the BDC-T detector on the same world.
    pub detection: bool,
}

/// The detection demo network (`demo --task det`).
pub const DEMO_DET_CONFIG: &str = include_str!("../../../configs/demo-bevdet-bdc-t.toml");
/// Epochs of the detection demo (the occupancy demo's schedule).
pub const DEMO_DET_EPOCHS: usize = 17;

/// The 4D-stereo demo network (`demo --stereo`).
pub const DEMO_4D_CONFIG: &str = include_str!("../../../configs/demo-bdc-t-4d.toml");

/// The names of one demo's outputs in `--out` (the single-frame and the 4D demo share a
/// folder); a non-empty `--out` holding anything else is refused.
struct Layout {
    data: &'static str,
    config: &'static str,
    run: &'static str,
    predictions: &'static str,
    eval: &'static str,
    renders: &'static str,
}

const SINGLE_FRAME: Layout =
    Layout { data: "data", config: "demo-bdc-t.toml", run: "run", predictions: "predictions", eval: "eval.json", renders: "renders" };
const STEREO: Layout = Layout {
    data: "data-4d",
    config: "demo-bdc-t-4d.toml",
    run: "run-4d",
    predictions: "predictions-4d",
    eval: "eval-4d.json",
    renders: "renders-4d",
};

/// The detection demo shares the single-frame demo's world.
const DETECTION: Layout = Layout {
    data: "data",
    config: "demo-bevdet-bdc-t.toml",
    run: "run-det",
    predictions: "results-det.json",
    eval: "eval-det.json",
    renders: "baseline-det.json",
};

impl Layout {
    fn names(&self) -> [&'static str; 6] {
        [self.data, self.config, self.run, self.predictions, self.eval, self.renders]
    }
}

fn check_demo_folder(out: &Path) -> Result<()> {
    if !out.exists() {
        return Ok(());
    }
    if !out.is_dir() {
        anyhow::bail!("--out {} is a file, not a folder", out.display());
    }
    let mut foreign = Vec::new();
    for e in std::fs::read_dir(out).with_context(|| format!("cannot read {}", out.display()))? {
        let name = e.with_context(|| format!("cannot read {}", out.display()))?.file_name().to_string_lossy().to_string();
        let ours = [&SINGLE_FRAME, &STEREO, &DETECTION].iter().any(|l| l.names().contains(&name.as_str()));
        if !ours && !name.ends_with(".tmp") {
            foreign.push(name);
        }
    }
    if !foreign.is_empty() {
        foreign.sort();
        anyhow::bail!(
            "--out {} is not empty and is not a demo's folder (it holds {}); choose another --out",
            out.display(),
            foreign.iter().take(5).cloned().collect::<Vec<_>>().join(", ")
        );
    }
    Ok(())
}

pub fn demo(o: &DemoOptions) -> Result<f64> {
    let t0 = std::time::Instant::now();
    if o.detection && o.stereo {
        anyhow::bail!("--task det has no 4D model yet; drop --stereo");
    }
    let (layout, scenes, samples_per_scene) = if o.stereo {
        (&STEREO, DEMO_4D_SCENES, DEMO_4D_SAMPLES_PER_SCENE)
    } else if o.detection {
        (&DETECTION, DEMO_SCENES, DEMO_SAMPLES_PER_SCENE)
    } else {
        (&SINGLE_FRAME, DEMO_SCENES, DEMO_SAMPLES_PER_SCENE)
    };
    let data = o.out.join(layout.data);
    check_demo_folder(&o.out)?;
    std::fs::create_dir_all(&o.out).with_context(|| format!("cannot create {}", o.out.display()))?;
    if !data.join("synth.json").is_file() {
        crate::say!("[1/4] synthesizing a tiny world in {}", data.display());
        let opts = SynthOptions {
            preset: Preset::Tiny,
            scenes,
            samples_per_scene,
            seed: o.seed,
            val_fraction: DEMO_VAL_FRACTION,
            test_fraction: DEMO_TEST_FRACTION,
        };
        let bar = indicatif::ProgressBar::new((scenes * samples_per_scene) as u64);
        synthesize(&data, &opts, &|d, _| bar.set_position(d as u64))?;
        bar.finish();
    } else {
        crate::say!("[1/4] reusing the world in {}", data.display());
        let ns = NuScenes::open(&data, &NuScenes::detect_version(&data)?)?;
        if ns.split_samples(DEMO_REPORT_SPLIT, None)?.is_empty() {
            anyhow::bail!(
                "{} has no {DEMO_REPORT_SPLIT} split (a world of an older demo, before train / validation / test): remove it or choose another --out",
                data.display()
            );
        }
    }
    // The demo's own files: the config is written once (an edited one is kept and used).
    let config_text = if o.stereo {
        DEMO_4D_CONFIG
    } else if o.detection {
        DEMO_DET_CONFIG
    } else {
        DEMO_CONFIG
    };
    let config = o.out.join(layout.config);
    if !config.exists() {
        crate::run_dir::replace_file(&config, config_text.as_bytes())?;
    }
    let epochs = o.epochs.unwrap_or(if o.stereo {
        DEMO_4D_EPOCHS
    } else if o.detection {
        DEMO_DET_EPOCHS
    } else {
        DEMO_EPOCHS
    });
    let what = if o.stereo {
        "BDC-T-4D"
    } else if o.detection {
        "the BDC-T detector"
    } else {
        "BDC-T"
    };
    crate::say!("[2/4] training {what} (demo size) for {epochs} epochs");
    let run = o.out.join(layout.run);
    let mut t = TrainOptions::new(config, data.clone(), run.clone());
    t.epochs = epochs;
    // The demo's step takes 2 samples wherever it runs, so that its schedule and its result
    // are the same on a CPU and on a GPU.
    let (batch, devices) = match &o.devices {
        None | Some(crate::devices::DeviceChoice::Cpu) => (1, crate::devices::DeviceChoice::CpuReplicas(DEMO_CPU_REPLICAS)),
        Some(crate::devices::DeviceChoice::Cuda(ids)) if ids.len() == 2 => (1, crate::devices::DeviceChoice::Cuda(ids.clone())),
        Some(crate::devices::DeviceChoice::Cuda(ids)) if ids.len() > 2 => {
            anyhow::bail!(
                "--devices {}: the demo's step is 2 samples; name one or two GPUs",
                crate::devices::DeviceChoice::Cuda(ids.clone())
            )
        }
        Some(crate::devices::DeviceChoice::CpuReplicas(n)) if *n != DEMO_CPU_REPLICAS => {
            anyhow::bail!("--devices cpu:{n}: the demo's step is 2 samples, as cpu:{DEMO_CPU_REPLICAS} of one each")
        }
        Some(other @ crate::devices::DeviceChoice::CpuReplicas(_)) => (1, other.clone()),
        Some(gpu) => (2, gpu.clone()),
    };
    let eval_device = devices.devices()?.remove(0);
    t.batch = batch;
    t.devices = devices;
    t.lr = 2e-3;
    t.warmup_iters = 20;
    t.seed = o.seed;
    t.max_seconds = o.train_seconds;
    // A few hundred steps: anneal the rate so that the last steps settle (BENCHMARKS.md,
    // "A demo that sees objects"), and start the EMA at 0, since the authors' offset (10560)
    // would average mostly the first, untrained weights into the evaluated EMA.
    t.lr_schedule = crate::train::LrSchedule::Cosine;
    t.ema_init_updates = 0;
    // A second demo in the same folder continues the first one's run.
    t.resume = run.join(crate::run_dir::CONFIG).is_file();
    if t.resume {
        t.config = None;
    }
    let losses = train(&t)?;
    if let (Some(a), Some(b)) = (losses.first(), losses.last()) {
        crate::say!("      {} iterations, loss {a:.3} -> {b:.3}", losses.len());
    }
    crate::say!("[3/4] evaluating on the {DEMO_REPORT_SPLIT} scenes (held out from training and from every choice of settings)");
    if o.detection {
        return detection_report(o, layout, &data, &run, &eval_device, t0);
    }
    let predictions = o.out.join(layout.predictions);
    let r = crate::eval::evaluate_masked_on(
        &ModelSource::run(&run, true)?,
        &data,
        DEMO_REPORT_SPLIT,
        Some(&predictions),
        true,
        false,
        &eval_device,
    )?;
    crate::say_text!("{}", r.table());
    let eval_json = o.out.join(layout.eval);
    std::fs::write(&eval_json, serde_json::to_string_pretty(&r.to_json())?)?;
    let baseline = height_majority_baseline(&data, DEMO_REPORT_SPLIT)?;
    crate::say!("[4/4] rendering");
    let renders = o.out.join(layout.renders);
    crate::render::viz(&data, &predictions, DEMO_REPORT_SPLIT, Some(&run), &renders, 3)?;
    crate::say!(
        "world {}\nrun {}\neval {}\npredictions {}\nrenders {}",
        data.display(),
        run.display(),
        eval_json.display(),
        predictions.display(),
        renders.display()
    );
    crate::say!("trivial baseline (majority class per voxel height): mIoU {baseline:.2}");
    crate::say!("total time {:.0} s", t0.elapsed().as_secs_f64());
    crate::say!("objects (the ten object classes), {DEMO_REPORT_SPLIT} split: mIoU {:.2}", r.confusion.object_miou());
    crate::say!("mIoU, {DEMO_REPORT_SPLIT} split: {:.2}", r.miou());
    Ok(r.miou())
}

/// The detection demo's evaluation and report: the devkit's metric on the test scenes, beside
/// the trivial baseline's.
fn detection_report(
    o: &DemoOptions,
    layout: &Layout,
    data: &Path,
    run: &Path,
    device: &bdc_nn::burn::tensor::Device,
    t0: std::time::Instant,
) -> Result<f64> {
    let results = o.out.join(layout.predictions);
    let r = crate::detect::evaluate_detector(&ModelSource::run(run, true)?, data, DEMO_REPORT_SPLIT, &results, device)?;
    crate::say_text!("{}", r.metrics.table());
    let eval_json = o.out.join(layout.eval);
    crate::run_dir::replace_file(&eval_json, serde_json::to_string_pretty(&r.metrics.summary_json())?.as_bytes())?;
    crate::say!("[4/4] scoring the trivial baseline (each test frame given the boxes of a training frame)");
    let baseline = training_frame_baseline(data, DEMO_REPORT_SPLIT, &o.out.join(layout.renders))?;
    crate::say!("world {}\nrun {}\neval {}\nresults {}", data.display(), run.display(), eval_json.display(), results.display());
    crate::say!("trivial baseline (the boxes of a training frame): mAP {:.4}, NDS {:.4}", baseline.mean_ap, baseline.nd_score);
    crate::say!("total time {:.0} s", t0.elapsed().as_secs_f64());
    crate::say!("mAP, {DEMO_REPORT_SPLIT} split: {:.4}", r.metrics.mean_ap);
    crate::say!("NDS, {DEMO_REPORT_SPLIT} split: {:.4}", r.metrics.nd_score);
    Ok(r.metrics.nd_score)
}

/// The best predictor that does not look at the images: each test frame gets the ground-truth
/// boxes of a training frame (the i-th test frame those of training frame i mod n, in the ego
/// frame, score 0.5), so that it knows where this world puts its objects and how large they
/// are, but not where they are in this frame. Written to `results` and scored.
pub fn training_frame_baseline(data: &Path, split: &str, results: &Path) -> Result<bdc_data::detection::metric::DetectionMetrics> {
    use bdc_data::detection::boxes::{ego_camera, gt_boxes};
    let ns = NuScenes::open(data, &NuScenes::detect_version(data)?)?;
    let anns = bdc_data::nuscenes::AnnotationTables::open(&ns)?;
    let names: Vec<String> = bdc_nn::net::validate::DET_CLASSES.iter().map(|s| s.to_string()).collect();
    let train = ns.split_samples("train", None)?;
    let test = ns.split_samples(split, None)?;
    if train.is_empty() {
        anyhow::bail!("{}: the train split is empty", data.display());
    }
    let mut boxes = bdc_data::detection::EvalBoxes::default();
    for (i, token) in test.iter().enumerate() {
        let from = ns.sample_info(&train[i % train.len()])?;
        let mut b = gt_boxes(&ns, &anns, &from, &names)?;
        for x in &mut b {
            x.score = 0.5;
            x.center[2] -= x.dims[2] / 2.0;
        }
        let info = ns.sample_info(token)?;
        let cam = ego_camera(&info)?;
        boxes.add_sample(token, bdc_data::detection::decode::to_eval_boxes(token, &b, &names, &cam.ego2global));
    }
    let meta = bdc_data::detection::results::Meta::default();
    crate::run_dir::replace_file(results, bdc_data::detection::results::results_json(&meta, &boxes).as_bytes())?;
    Ok(bdc_data::detection::score_results(&ns, &test, results)?)
}
