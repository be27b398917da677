//! `bdc-occ demo`: synthesize a tiny world, train the demo BDC-T on its train scenes, evaluate
//! on the held-out scenes, render, and compare with the best trivial predictor (the majority
//! class of each voxel height, learned from the training labels).
use crate::eval::{evaluate, ModelSource};
use crate::train::{train, TrainOptions};
use anyhow::{Context, Result};
use bdc_data::metric::Confusion;
use bdc_data::nuscenes::NuScenes;
use bdc_data::occ3d::{Occ3dLabels, FREE, NUM_CLASSES};
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use std::path::Path;

pub const DEMO_CONFIG: &str = include_str!("../../../configs/demo-bdc-t.toml");

/// Per-height majority class over the camera-visible training voxels, scored on `val`.
pub fn height_majority_baseline(data: &Path) -> Result<f64> {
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
    for l in load("val")? {
        let pred: Vec<u8> = (0..l.semantics.len()).map(|i| majority[i % dz]).collect();
        conf.add(&l.semantics, &pred, &l.mask_camera)?;
    }
    Ok(conf.miou())
}

/// The demo's world: many short scenes rather than a few long ones, so that the network sees
/// many streets (the synthesis runs its samples in parallel, ~0.15 s each on 2 cores); a
/// quarter of the scenes are held out. 80 scenes of 2 samples held out 2.5 mIoU more than 20 of
/// 8 at the same training cost (BENCHMARKS.md, "A demo that sees objects").
pub const DEMO_SCENES: usize = 80;
pub const DEMO_SAMPLES_PER_SCENE: usize = 2;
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
}

/// The 4D-stereo demo network (`demo --stereo`).
pub const DEMO_4D_CONFIG: &str = include_str!("../../../configs/demo-bdc-t-4d.toml");

pub fn demo(o: &DemoOptions) -> Result<f64> {
    let t0 = std::time::Instant::now();
    let (data, scenes, samples_per_scene) = if o.stereo {
        (o.out.join("data-4d"), DEMO_4D_SCENES, DEMO_4D_SAMPLES_PER_SCENE)
    } else {
        (o.out.join("data"), DEMO_SCENES, DEMO_SAMPLES_PER_SCENE)
    };
    std::fs::create_dir_all(&o.out).with_context(|| format!("cannot create {}", o.out.display()))?;
    if !data.join("synth.json").is_file() {
        println!("[1/4] synthesizing a tiny world in {}", data.display());
        let opts = SynthOptions { preset: Preset::Tiny, scenes, samples_per_scene, seed: o.seed, val_fraction: 0.25 };
        let bar = indicatif::ProgressBar::new((scenes * samples_per_scene) as u64);
        synthesize(&data, &opts, &|d, _| bar.set_position(d as u64))?;
        bar.finish();
    } else {
        println!("[1/4] reusing the world in {}", data.display());
    }
    // The demo's own files: the config is written once (an edited one is kept and used).
    let (config_name, config_text, run_name) =
        if o.stereo { ("demo-bdc-t-4d.toml", DEMO_4D_CONFIG, "run-4d") } else { ("demo-bdc-t.toml", DEMO_CONFIG, "run") };
    let config = o.out.join(config_name);
    if !config.exists() {
        std::fs::write(&config, config_text).with_context(|| format!("cannot write {}", config.display()))?;
    }
    let epochs = o.epochs.unwrap_or(if o.stereo { DEMO_4D_EPOCHS } else { DEMO_EPOCHS });
    println!("[2/4] training BDC-T{} (demo size) for {epochs} epochs", if o.stereo { "-4D" } else { "" });
    let run = o.out.join(run_name);
    let mut t = TrainOptions::new(config, data.clone(), run.clone());
    t.epochs = epochs;
    t.batch = 1;
    t.devices = crate::devices::DeviceChoice::CpuReplicas(DEMO_CPU_REPLICAS);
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
        println!("      {} iterations, loss {a:.3} -> {b:.3}", losses.len());
    }
    println!("[3/4] evaluating on the held-out scenes");
    let predictions = o.out.join(if o.stereo { "predictions-4d" } else { "predictions" });
    let r = evaluate(&ModelSource::run(&run, true)?, &data, "val", Some(&predictions))?;
    print!("{}", r.table());
    let eval_json = o.out.join(if o.stereo { "eval-4d.json" } else { "eval.json" });
    std::fs::write(&eval_json, serde_json::to_string_pretty(&r.to_json())?)?;
    let baseline = height_majority_baseline(&data)?;
    println!("[4/4] rendering");
    let renders = o.out.join(if o.stereo { "renders-4d" } else { "renders" });
    crate::render::viz(&data, &predictions, "val", Some(&run), &renders, 3)?;
    println!(
        "world {}\nrun {}\neval {}\npredictions {}\nrenders {}",
        data.display(),
        run.display(),
        eval_json.display(),
        predictions.display(),
        renders.display()
    );
    println!("trivial baseline (majority class per voxel height): mIoU {baseline:.2}");
    println!("total time {:.0} s", t0.elapsed().as_secs_f64());
    println!("objects (the ten object classes): mIoU {:.2}", r.confusion.object_miou());
    println!("mIoU: {:.2}", r.miou());
    Ok(r.miou())
}
