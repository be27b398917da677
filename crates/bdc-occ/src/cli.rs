//! The subcommands of `bdc-occ`: one argument struct each (what `--help` shows) and the
//! function that carries it out. `main.rs` only parses and dispatches.
use crate::outputs::{check_dir, check_file, check_threads};
use anyhow::{anyhow, bail, Context, Result};
use std::path::PathBuf;

/// Where a model comes from: a training run, or a checkpoint with its config.
#[derive(clap::Args)]
pub struct ModelArgs {
    /// A training run (its config and the EMA weights of its last finished epoch).
    #[arg(long, conflicts_with_all = ["checkpoint"])]
    pub run: Option<PathBuf>,
    /// A checkpoint: our safetensors or the authors' `.pth`.
    #[arg(long, requires = "config")]
    pub checkpoint: Option<PathBuf>,
    #[arg(long)]
    pub config: Option<PathBuf>,
}

impl ModelArgs {
    /// `--run RUN` (its config and, with `ema`, its EMA weights) or `--checkpoint F --config C`.
    fn source(&self, ema: bool) -> Result<crate::eval::ModelSource> {
        match (&self.run, &self.checkpoint, &self.config) {
            (Some(r), _, _) => crate::eval::ModelSource::run(r, ema),
            (None, Some(checkpoint), Some(config)) => {
                Ok(crate::eval::ModelSource { config: config.clone(), checkpoint: checkpoint.clone() })
            }
            _ => bail!("give --run RUN, or --checkpoint F with --config C"),
        }
    }
}

/// `--precision f32|bf16` for the engine's float paths (process-wide).
fn set_precision(text: &str) -> Result<()> {
    let p = bdc_engine::fconv::Precision::parse(text).ok_or_else(|| anyhow!("--precision {text}: expected f32 or bf16"))?;
    p.set().map_err(|e| anyhow!("--precision {text}: {e}"))
}

fn write_json(path: &std::path::Path, value: &serde_json::Value) -> Result<()> {
    std::fs::write(path, serde_json::to_string_pretty(value)?).with_context(|| format!("cannot write {}", path.display()))
}

/// Check our modules against golden fixtures made by the authors' PyTorch code: for every
/// NAME.json + NAME.pth, build the module from the JSON, load the weights, run it and compare
/// outputs (and, for gradient fixtures, every gradient and the BN running stats).
/// Exit status 1 if any fixture fails.
#[derive(clap::Args)]
pub struct CheckFixturesArgs {
    /// Fixture folders (or single fixture files).
    #[arg(required = true)]
    pub dirs: Vec<PathBuf>,
    /// Run them through the bit-packed engine (every ISA path this CPU has) instead of
    /// the training graph.
    #[arg(long)]
    pub engine: bool,
    /// With --engine: the float paths' precision, f32 (default) or bf16. bf16 is expected to
    /// miss the fixtures' f32 tolerances; the report shows by how much.
    #[arg(long, default_value = "f32")]
    pub precision: String,
    /// Where the training graph runs them: `cpu` (burn's flex, the default), `wgpu`,
    /// `wgpu:cpu` (a software GPU), `vulkan…`, `cuda` or `cuda:N` (one device; the binary
    /// needs the matching `--features`).
    #[arg(long, default_value = "cpu")]
    pub device: crate::devices::DeviceChoice,
}

impl CheckFixturesArgs {
    pub fn run(self) -> Result<()> {
        set_precision(&self.precision)?;
        let runner = if self.engine {
            if self.device != crate::devices::DeviceChoice::Cpu {
                anyhow::bail!("--device {}: the engine runs on the CPU; --device is for the training graph", self.device);
            }
            crate::fixtures::Runner::Engine
        } else {
            crate::fixtures::Runner::TrainingGraph(self.device.single()?)
        };
        let (_, failed, _) = crate::fixtures::check_all_with(&self.dirs, &runner, &mut std::io::stdout())?;
        if failed > 0 {
            std::process::exit(1);
        }
        Ok(())
    }
}

/// Print the state-dict keys (and shapes) that a module description expects, in the order
/// the authors' code declares them. Takes a fixture-style JSON (`family`, `kind`, `args`).
#[derive(clap::Args)]
pub struct KeysArgs {
    /// A JSON file describing one module.
    pub description: PathBuf,
}

impl KeysArgs {
    pub fn run(self) -> Result<()> {
        let text = std::fs::read_to_string(&self.description).with_context(|| format!("cannot read {}", self.description.display()))?;
        let json: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("{} is not valid JSON", self.description.display()))?;
        let spec = bdc_nn::spec::ModuleSpec::from_json(&json)?;
        let module = bdc_nn::spec::DescribedModule::build(&spec, &bdc_nn::burn::tensor::Device::flex())?;
        for (key, shape) in module.keys() {
            crate::say!("{key} {shape:?}");
        }
        Ok(())
    }
}

/// Params and OPs of a network config per part, in the paper's convention (mmcv: float
/// modules only, binary convs and loose parameters not counted — this reproduces Table 1)
/// and the true one (float + binary MACs/64, float + binary params/32).
#[derive(clap::Args)]
pub struct CostArgs {
    /// A network config, e.g. configs/bdc-t.toml.
    #[arg(long)]
    pub config: PathBuf,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

impl CostArgs {
    pub fn run(self) -> Result<()> {
        let cfg = bdc_nn::net::NetConfig::from_file(&self.config)?;
        let report = crate::cost::report(&cfg)?;
        if self.json {
            crate::say!("{}", serde_json::to_string_pretty(&report.to_json())?);
        } else {
            crate::say_text!("{}", report.table());
        }
        Ok(())
    }
}

/// Load a checkpoint (mmcv `.pth` with meta/optimizer, EMA `.pth`, plain state dict, or our
/// safetensors) into a config's network and report what was loaded. Strict by default: a
/// missing, unexpected or mis-shaped key is an error naming the key (and both shapes).
#[derive(clap::Args)]
pub struct LoadArgs {
    #[arg(long)]
    pub config: PathBuf,
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Load only the keys whose names and shapes match, and list what was skipped.
    #[arg(long)]
    pub matching_only: bool,
}

impl LoadArgs {
    pub fn run(self) -> Result<()> {
        let cfg = bdc_nn::net::NetConfig::from_file(&self.config)?;
        let device = bdc_nn::burn::tensor::Device::flex();
        // The network the config builds: a detector, the 4D model or a single-frame one.
        if cfg.model.is_detector() {
            self.report(bdc_nn::net::BevDet::new(&cfg.model, &device)?, &device)
        } else {
            self.report(bdc_nn::net::OccNet::new(&cfg.model, &device)?, &device)
        }
    }

    fn report<M: bdc_nn::burn::module::Module>(&self, net: M, device: &bdc_nn::burn::tensor::Device) -> Result<()> {
        use bdc_nn::state_dict::{load, LoadMode, StateDict};
        let sd = StateDict::from_file(&self.checkpoint)?;
        let mode = if self.matching_only { LoadMode::MatchingOnly } else { LoadMode::Strict };
        let (_, report) = load(net, &sd, mode, device)
            .with_context(|| format!("loading {} into {}", self.checkpoint.display(), self.config.display()))?;
        crate::say!("{}: {}", self.checkpoint.display(), report.summary());
        for (k, s) in &report.missing {
            crate::say!("  missing    {k} {s:?}");
        }
        for (k, found, expected) in &report.mismatched {
            crate::say!("  mismatched {k}: checkpoint {found:?}, model {expected:?}");
        }
        for k in &report.unexpected {
            crate::say!("  unexpected {k}");
        }
        Ok(())
    }
}

/// Write a procedural driving world in the nuScenes + Occ3D layout (tables, six camera
/// JPEGs and a lidar sweep per sample, gts/<scene>/<token>/labels.npz, splits.json).
#[derive(clap::Args)]
pub struct SynthArgs {
    /// Output folder (the dataset root).
    #[arg(long)]
    pub out: PathBuf,
    /// `tiny`: small, coarse (400×225 images, 40×40×16 voxels); `occ3d`: full geometry.
    #[arg(long, default_value = "tiny")]
    pub preset: String,
    #[arg(long, default_value_t = 4)]
    pub scenes: usize,
    #[arg(long, default_value_t = 8)]
    pub samples_per_scene: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Fraction of the scenes (at least one) in the `val` split, the one settings are tuned on.
    #[arg(long, default_value_t = 0.25)]
    pub val_fraction: f64,
    /// Fraction of the scenes in a labelled `test` split, held out from all tuning (0: none).
    #[arg(long, default_value_t = 0.0)]
    pub test_fraction: f64,
    /// Write into an existing, non-empty folder.
    #[arg(long)]
    pub overwrite: bool,
}

impl SynthArgs {
    pub fn run(self) -> Result<()> {
        let preset =
            bdc_data::synth::Preset::parse(&self.preset).ok_or_else(|| anyhow!("unknown preset `{}` (tiny or occ3d)", self.preset))?;
        let (scenes, samples_per_scene) = (self.scenes, self.samples_per_scene);
        if scenes == 0 || samples_per_scene == 0 {
            bail!("--scenes and --samples-per-scene must be at least 1");
        }
        if scenes > 10_000 || samples_per_scene > 1_000 {
            bail!("--scenes {scenes} --samples-per-scene {samples_per_scene}: at most 10000 scenes of 1000 samples");
        }
        for (name, f) in [("--val-fraction", self.val_fraction), ("--test-fraction", self.test_fraction)] {
            if !(0.0..=1.0).contains(&f) {
                bail!("{name} {f}: expected a fraction from 0 to 1");
            }
        }
        if self.val_fraction + self.test_fraction >= 1.0 && scenes > 1 {
            bail!("--val-fraction {} + --test-fraction {} leave no train scene", self.val_fraction, self.test_fraction);
        }
        check_dir("--out", &self.out, self.overwrite, &[])?;
        let opts = bdc_data::synth::SynthOptions {
            preset,
            scenes,
            samples_per_scene,
            seed: self.seed,
            val_fraction: self.val_fraction,
            test_fraction: self.test_fraction,
        };
        let bar = indicatif::ProgressBar::new((scenes * samples_per_scene) as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("synth {bar:40} {pos}/{len} samples [{elapsed_precise}<{eta_precise}]")
                .expect("valid template"),
        );
        let t0 = std::time::Instant::now();
        bdc_data::synth::synthesize(&self.out, &opts, &|done, _| bar.set_position(done as u64))?;
        bar.finish();
        let n = scenes * samples_per_scene;
        let s = t0.elapsed().as_secs_f64();
        crate::say!("wrote {n} samples ({scenes} scenes) to {} in {s:.1} s ({:.2} s/sample)", self.out.display(), s / n as f64);
        Ok(())
    }
}

/// Print what the dataset reader sees (per sample: the six cameras with image path,
/// intrinsics, sensor→ego and ego→global, and the labels path) as JSON.
#[derive(clap::Args)]
pub struct DataInfoArgs {
    /// Dataset root (nuScenes layout).
    #[arg(long)]
    pub data: PathBuf,
    /// Table version folder; detected when there is only one.
    #[arg(long)]
    pub version: Option<String>,
    /// train, val, mini_train or mini_val; all scenes when absent.
    #[arg(long)]
    pub split: Option<String>,
    /// A JSON file `{"train": [scene names], "val": [...]}`; default `<data>/splits.json`,
    /// else the official nuScenes split.
    #[arg(long)]
    pub split_file: Option<PathBuf>,
}

impl DataInfoArgs {
    pub fn run(self) -> Result<()> {
        use bdc_data::nuscenes::NuScenes;
        let version = match self.version {
            Some(v) => v,
            None => NuScenes::detect_version(&self.data)?,
        };
        let ns = NuScenes::open(&self.data, &version)?;
        let tokens = match &self.split {
            Some(s) => ns.split_samples(s, self.split_file.as_deref())?,
            None => {
                let mut all = Vec::new();
                for scene in &ns.scenes {
                    all.extend(ns.scene_samples(scene)?);
                }
                all
            }
        };
        let mut out = Vec::new();
        for t in tokens {
            let info = ns.sample_info(&t)?;
            let cams: Vec<serde_json::Value> = info
                .cameras
                .iter()
                .map(|c| {
                    serde_json::json!({
                        "channel": c.channel, "image": c.image, "timestamp": c.timestamp,
                        "intrinsic": c.intrinsic, "sensor2ego": c.sensor2ego, "ego2global": c.ego2global,
                    })
                })
                .collect();
            out.push(serde_json::json!({
                "token": info.token, "scene": info.scene_name, "timestamp": info.timestamp,
                "labels": info.labels, "lidar": info.lidar, "cameras": cams,
            }));
        }
        crate::say!("{}", serde_json::to_string_pretty(&out)?);
        Ok(())
    }
}

/// Train a config on a dataset (spec §3.5): masked cross-entropy, AdamW, warm-up, gradient
/// clipping, EMA; each epoch committed as a unit, `--resume` continues a killed run.
#[derive(clap::Args)]
pub struct TrainArgs {
    /// The network config (with --resume: optional, the run's own config is used).
    #[arg(long, required_unless_present = "resume")]
    pub config: Option<PathBuf>,
    #[arg(long)]
    pub data: PathBuf,
    /// Run folder: config.toml, run.json, metrics.jsonl and the last finished epoch
    /// (epoch_NNNN/ with checkpoint.safetensors, ema.safetensors, optimizer.bin, state.json).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 24)]
    pub epochs: usize,
    #[arg(long, default_value_t = 4)]
    pub batch: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Load the matching keys of a checkpoint first (e.g. a FlashOcc or BEVDet `.pth`).
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Continue the run in --out from its last finished epoch.
    #[arg(long, conflicts_with = "overwrite")]
    pub resume: bool,
    /// Replace the run in --out (only a run's own files are removed).
    #[arg(long)]
    pub overwrite: bool,
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    #[arg(long, default_value_t = 1e-2)]
    pub weight_decay: f64,
    /// Linear warm-up iterations (from 1e-3 of --lr).
    #[arg(long, default_value_t = 200)]
    pub warmup_iters: usize,
    /// `cpu` (burn's flex backend), `cpu:N` (N data-parallel replicas on the CPU, one
    /// thread each, --batch samples each, batch norms synchronised and the loss normalised
    /// over the whole step: the steps of one net with N × --batch), or CUDA GPUs: `cuda`,
    /// `cuda:0,1` or `0,1` (data-parallel, --batch samples each, batch norm per GPU as the
    /// authors' runs). CUDA needs a binary built with `--features cuda`; one wgpu device
    /// (`wgpu`, `wgpu:cpu`, `wgpu:N`) `--features wgpu`, Vulkan with SPIR-V (`vulkan…`)
    /// `--features vulkan`.
    #[arg(long, default_value = "cpu")]
    pub devices: crate::devices::DeviceChoice,
    /// Image-loading threads.
    #[arg(long, default_value_t = 2)]
    pub workers: usize,
    /// The EMA's starting update count (the authors' MEGVII EMA hook: 10560, a first decay of
    /// ≈ 0.994; 0 makes the EMA follow the weights closely from the start, as short runs want).
    #[arg(long, default_value_t = crate::train::EMA_INIT_UPDATES)]
    pub ema_init_updates: usize,
    /// After the warm-up: `step` keeps the rate constant (the authors' schedule), `cosine`
    /// anneals it to 10⁻³ of `--lr` over `--epochs`.
    #[arg(long, value_enum, default_value = "step")]
    pub lr_schedule: crate::train::LrSchedule,
    /// Detectors: resample the train split once by class (CBGS, mmdet3d's `CBGSDataset`), as
    /// every detection config of the authors does; an epoch becomes ~4.5 × the split on nuScenes.
    #[arg(long)]
    pub cbgs: bool,
}

impl TrainArgs {
    pub fn run(self) -> Result<()> {
        if self.batch == 0 || self.batch > 1024 {
            bail!("--batch {}: give 1 to 1024 samples per device", self.batch);
        }
        if self.epochs == 0 || self.epochs > 100_000 {
            bail!("--epochs {}: give 1 to 100000", self.epochs);
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr < 10.0) {
            bail!("--lr {}: expected a positive learning rate below 10", self.lr);
        }
        if !(self.weight_decay.is_finite() && (0.0..10.0).contains(&self.weight_decay)) {
            bail!("--weight-decay {}: expected 0 to 10", self.weight_decay);
        }
        if self.warmup_iters > 10_000_000 {
            bail!("--warmup-iters {}: at most 10000000", self.warmup_iters);
        }
        let mut o = crate::train::TrainOptions::new(PathBuf::new(), self.data, self.out);
        o.config = self.config;
        o.epochs = self.epochs;
        o.batch = self.batch;
        o.seed = self.seed;
        o.init = self.init;
        o.resume = self.resume;
        o.overwrite = self.overwrite;
        o.lr = self.lr;
        o.weight_decay = self.weight_decay;
        o.warmup_iters = self.warmup_iters;
        o.devices = self.devices;
        if self.ema_init_updates > 1_000_000_000 {
            bail!("--ema-init-updates {}: expected 0 to 10^9 (the authors use 10560)", self.ema_init_updates);
        }
        o.ema_init_updates = self.ema_init_updates;
        o.lr_schedule = self.lr_schedule;
        o.cbgs = self.cbgs;
        o.workers = check_threads("--workers", self.workers)?;
        let losses = crate::train::train(&o)?;
        match (losses.first(), losses.last()) {
            (Some(first), Some(last)) => {
                crate::say!("trained {} iterations: loss {first:.4} -> {last:.4}; run in {}", losses.len(), o.out.display())
            }
            _ => crate::say!("{} is already trained to epoch {}; nothing to do", o.out.display(), o.epochs),
        }
        Ok(())
    }
}

/// The Occ3D mIoU of a model over a split (spec §4), per class, as the paper's table.
#[derive(clap::Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Write the per-class IoU and mIoU as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Save `<token>/pred.npz` (semantics uint8 (X, Y, Z)) under this folder.
    #[arg(long)]
    pub save_predictions: Option<PathBuf>,
    /// With --run: use the raw weights instead of the EMA.
    #[arg(long)]
    pub no_ema: bool,
    /// mIoU over every voxel instead of the camera-visible ones (the paper's metric uses the
    /// Occ3D camera mask; Panoptic-FlashOcc also reports this one).
    #[arg(long)]
    pub no_camera_mask: bool,
    /// `miou` (the default), `rayiou` (SparseOcc's ray-based IoU at 1, 2 and 4 m, cast on the
    /// CPU from the scene's lidar origins) or `both`.
    #[arg(long, default_value = "miou")]
    pub metric: String,
    /// Replace an existing --json file / write into a non-empty --save-predictions folder.
    #[arg(long)]
    pub overwrite: bool,
    /// Where the network runs: `cpu` (burn's flex, the default), `wgpu`, `wgpu:cpu`, `vulkan…`,
    /// `cuda` or `cuda:N` (one device; the binary needs the matching `--features`).
    #[arg(long, default_value = "cpu")]
    pub device: crate::devices::DeviceChoice,
    /// A detector's predictions as the nuScenes results file (`results_nusc.json`, which
    /// `score --task det` and the devkit read); without it they are scored and not kept.
    #[arg(long)]
    pub results: Option<PathBuf>,
}

impl EvalArgs {
    pub fn run(self) -> Result<()> {
        let src = self.model.source(!self.no_ema)?;
        if bdc_nn::net::NetConfig::from_file(&src.config)?.model.is_detector() {
            return self.run_detector(&src);
        }
        let inputs = [src.config.as_path(), src.checkpoint.as_path(), self.data.as_path()];
        if self.results.is_some() {
            bail!("--results is a detector's results file; {} is an occupancy network (use --save-predictions)", src.config.display());
        }
        if let Some(p) = &self.json {
            check_file("--json", p, self.overwrite, &inputs)?;
        }
        if let Some(p) = &self.save_predictions {
            check_dir("--save-predictions", p, self.overwrite, &inputs)?;
        }
        let rayiou = parse_metric(&self.metric)?;
        let device = self.device.single()?;
        let r = crate::eval::evaluate_masked_on(
            &src,
            &self.data,
            &self.split,
            self.save_predictions.as_deref(),
            !self.no_camera_mask,
            rayiou,
            &device,
        )?;
        if self.no_camera_mask {
            crate::say!("mIoU over every voxel (no camera mask)");
        }
        crate::say_text!("{}", r.table());
        if let Some(p) = &self.json {
            let mut v = r.to_json();
            v["camera_mask"] = serde_json::json!(!self.no_camera_mask);
            write_json(p, &v)?;
        }
        Ok(())
    }
}

impl EvalArgs {
    /// `eval` of a detector: the devkit's detection metric on the split (docs/bdc-det-spec.md §6).
    fn run_detector(&self, src: &crate::eval::ModelSource) -> Result<()> {
        if self.save_predictions.is_some() || self.no_camera_mask || self.metric != "miou" {
            bail!("--save-predictions, --no-camera-mask and --metric are occupancy options; a detector writes --results");
        }
        let inputs = [src.config.as_path(), src.checkpoint.as_path(), self.data.as_path()];
        if let Some(p) = &self.json {
            check_file("--json", p, self.overwrite, &inputs)?;
        }
        if let Some(p) = &self.results {
            check_file("--results", p, self.overwrite, &inputs)?;
        }
        let results = match &self.results {
            Some(p) => p.clone(),
            None => crate::outputs::scratch_file("results_nusc.json")?,
        };
        let device = self.device.single()?;
        let r = crate::detect::evaluate_detector(src, &self.data, &self.split, &results, &device);
        if self.results.is_none() {
            crate::outputs::remove_scratch(&results);
        }
        let r = r?;
        crate::say_text!("{}", r.metrics.table());
        if let Some(p) = &self.json {
            let mut v = r.metrics.summary_json();
            v["samples"] = serde_json::json!(r.samples);
            write_json(p, &v)?;
        }
        Ok(())
    }
}

/// The paper's comparisons on one dataset: every row of a study (BDC V0–V3; the unit's kernel
/// plans; the binarized families at -B and -T and the float FlashOcc) built from one base
/// config, trained for the same budget with the same seeds and data order, scored on the
/// held-out split; `OUT/results.md` and `results.json` give per row the mean ± sd over seeds,
/// the per-class IoU, Params/OPs and the paper's number, and per adjacent pair of the paper's
/// ordering whether the paired difference exceeds the seed-to-seed spread. Interrupted, it
/// continues where it stopped; a finished (row, seed) is never rerun.
#[derive(clap::Args)]
pub struct AblateArgs {
    /// `units`, `kernels`, `families`, `all`, or a comma list.
    #[arg(long, default_value = "all")]
    pub study: String,
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 3)]
    pub seeds: usize,
    /// Epochs per run (the reproducible budget; cosine schedule). Default 4; with
    /// --budget-seconds, the most a run may take (default 1000).
    #[arg(long)]
    pub epochs: Option<usize>,
    /// Train each run for this many seconds instead (to the end of the epoch past it; constant
    /// rate). Equal wall time, not equal steps: not bit-reproducible.
    #[arg(long)]
    pub budget_seconds: Option<f64>,
    /// The base config every row is derived from (default: the demo's BDC-T).
    #[arg(long)]
    pub base: Option<PathBuf>,
    /// Use `DIR/<row>.toml` instead of the derived config where it exists (rows are named as
    /// in OUT/configs/: bdc-v0 … bdc-v3, bdc-v1-k33, bdc-v1-k11, bdc-v1-k331, flashocc,
    /// bdc-t, bdc-b, bisrnet-t, …).
    #[arg(long)]
    pub configs_from: Option<PathBuf>,
    #[arg(long, default_value_t = 2)]
    pub batch: usize,
    #[arg(long, default_value_t = 2e-3)]
    pub lr: f64,
    /// Skip RayIoU (mIoU only).
    #[arg(long)]
    pub no_rayiou: bool,
}

impl AblateArgs {
    pub fn run(self) -> Result<()> {
        let studies = crate::ablate::Study::parse_list(&self.study)?;
        let epochs = self.epochs.unwrap_or(if self.budget_seconds.is_some() { 1000 } else { 4 });
        if epochs == 0 || epochs > 10_000 {
            bail!("--epochs {epochs}: expected 1 to 10000");
        }
        if let Some(s) = self.budget_seconds {
            if !(s.is_finite() && s > 0.0 && s <= 1e7) {
                bail!("--budget-seconds {s}: expected a positive number of seconds");
            }
        }
        if self.batch == 0 || self.batch > 1024 {
            bail!("--batch {}: expected 1 to 1024", self.batch);
        }
        if !(self.lr.is_finite() && self.lr > 0.0 && self.lr < 1.0) {
            bail!("--lr {}: expected a rate between 0 and 1", self.lr);
        }
        let base_config = match &self.base {
            Some(p) => std::fs::read_to_string(p).with_context(|| format!("--base {}", p.display()))?,
            None => crate::demo::DEMO_CONFIG.to_string(),
        };
        let o = crate::ablate::AblateOptions {
            studies,
            data: self.data,
            out: self.out,
            seeds: self.seeds,
            epochs,
            budget_seconds: self.budget_seconds,
            base_config,
            configs_from: self.configs_from,
            batch: self.batch,
            lr: self.lr,
            rayiou: !self.no_rayiou,
            quiet: false,
            faults: crate::run_dir::Faults::none(),
        };
        crate::ablate::run(&o)?;
        Ok(())
    }
}

/// Score saved predictions against a dataset without a model. Occupancy (`--task occ`, the
/// default): `PRED/<token>/pred.npz` (`semantics` uint8 (X, Y, Z)) against the labels, the same
/// mIoU and RayIoU as `eval`. Detection (`--task det`): a nuScenes results file
/// (`results_nusc.json`) against the split's annotations, with the devkit's metric (mAP, the
/// TP errors, NDS; `scripts/check_det_devkit.py` compares it with the devkit's own).
#[derive(clap::Args)]
pub struct ScoreArgs {
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long)]
    pub predictions: PathBuf,
    #[arg(long, default_value = "val")]
    pub split: String,
    /// `occ` (occupancy predictions) or `det` (a detection results file).
    #[arg(long, default_value = "occ")]
    pub task: String,
    /// mIoU over every voxel instead of the camera-visible ones.
    #[arg(long)]
    pub no_camera_mask: bool,
    /// `miou` (the default), `rayiou` or `both`, as `eval --metric`.
    #[arg(long, default_value = "miou")]
    pub metric: String,
    /// Write the result as JSON (the same fields as `eval --json`).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Replace an existing --json file.
    #[arg(long)]
    pub overwrite: bool,
}

impl ScoreArgs {
    pub fn run(self) -> Result<()> {
        if !matches!(self.task.as_str(), "occ" | "det") {
            anyhow::bail!("--task `{}`: expected `occ` or `det`", self.task);
        }
        if self.task == "det" && (self.no_camera_mask || self.metric != "miou") {
            anyhow::bail!("--no-camera-mask and --metric are occupancy options; --task det scores with the nuScenes detection metric");
        }
        let rayiou = parse_metric(&self.metric)?;
        if let Some(p) = &self.json {
            check_file("--json", p, self.overwrite, &[self.data.as_path(), self.predictions.as_path()])?;
        }
        if self.task == "det" {
            let version = bdc_data::nuscenes::NuScenes::detect_version(&self.data)?;
            let nusc = bdc_data::nuscenes::NuScenes::open(&self.data, &version)?;
            let samples = nusc.split_samples(&self.split, None)?;
            let m = bdc_data::detection::score_results(&nusc, &samples, &self.predictions)?;
            crate::say_text!("{}", m.table());
            if let Some(p) = &self.json {
                write_json(p, &m.summary_json())?;
            }
            return Ok(());
        }
        let r = crate::eval::score_predictions(&self.data, &self.predictions, &self.split, !self.no_camera_mask, rayiou)?;
        if self.no_camera_mask {
            crate::say!("mIoU over every voxel (no camera mask)");
        }
        crate::say_text!("{}", r.table());
        if let Some(p) = &self.json {
            let mut v = r.to_json();
            v["camera_mask"] = serde_json::json!(!self.no_camera_mask);
            write_json(p, &v)?;
        }
        Ok(())
    }
}

/// `--metric`: whether RayIoU is asked for.
fn parse_metric(m: &str) -> Result<bool> {
    match m {
        "miou" => Ok(false),
        "rayiou" | "both" => Ok(true),
        m => bail!("--metric {m}: expected miou, rayiou or both"),
    }
}

/// PNG renders in the paper's class colours: per sample a BEV map (ground truth beside
/// prediction, over the six cameras) and an oblique 3-D voxel view; and the training curve.
#[derive(clap::Args)]
pub struct VizArgs {
    #[arg(long)]
    pub data: PathBuf,
    /// Folder of `<token>/pred.npz` (from `eval --save-predictions`).
    #[arg(long)]
    pub predictions: PathBuf,
    #[arg(long, default_value = "val")]
    pub split: String,
    /// A training run whose loss curve to plot.
    #[arg(long)]
    pub run: Option<PathBuf>,
    #[arg(long, default_value = "renders")]
    pub out: PathBuf,
    /// At most this many samples.
    #[arg(long, default_value_t = 8)]
    pub limit: usize,
    /// Write into a non-empty --out folder.
    #[arg(long)]
    pub overwrite: bool,
}

impl VizArgs {
    pub fn run(self) -> Result<()> {
        let mut inputs = vec![self.data.as_path(), self.predictions.as_path()];
        inputs.extend(self.run.as_deref());
        check_dir("--out", &self.out, self.overwrite, &inputs)?;
        let n = crate::render::viz(&self.data, &self.predictions, &self.split, self.run.as_deref(), &self.out, self.limit)?;
        crate::say!("rendered {n} sample(s) into {}", self.out.display());
        Ok(())
    }
}

/// Lower a trained model into the engine's deploy file (versioned, aligned, checksummed;
/// binary weights as bits, BN folded): from a run (EMA weights) or a checkpoint (our
/// safetensors or the authors' `.pth`) with its config. With `--onnx`, write the whole
/// network (single-frame, or 4D-stereo with its three frames) as one standard ONNX graph
/// instead (opset 17, no custom ops; binary layers as their float simulation), its view
/// transform (and the 4D cost volume) fixed to one sample's calibration and poses.
#[derive(clap::Args)]
pub struct ExportArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Default: model.bdc (model.onnx with --onnx).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace existing outputs (never one of the inputs).
    #[arg(long)]
    pub overwrite: bool,
    /// Write ONNX (runs in ONNX Runtime, OpenVINO, TensorRT) instead of the engine's file.
    #[arg(long, requires = "data")]
    pub onnx: bool,
    /// With --onnx: the dataset whose sample calibration the view transform is built for.
    #[arg(long)]
    pub data: Option<PathBuf>,
    #[arg(long, default_value = "val")]
    pub split: String,
    /// With --onnx: that sample's calibration, and for a 4D network its frames' poses
    /// (default: the split's first sample).
    #[arg(long)]
    pub sample: Option<String>,
    /// With --onnx: write the sample's input tensor and our training graph's logits here as
    /// `input.npy` and `logits.npy`, to check any runtime's output against.
    #[arg(long, requires = "onnx")]
    pub check: Option<PathBuf>,
}

impl ExportArgs {
    pub fn run(self) -> Result<()> {
        let src = self.model.source(true)?;
        let inputs = [src.config.as_path(), src.checkpoint.as_path()];
        if !self.onnx {
            if self.data.is_some() || self.sample.is_some() {
                bail!("--data and --sample belong to --onnx (the engine's file plans its view transform per sample)");
            }
            let out = self.out.unwrap_or_else(|| PathBuf::from("model.bdc"));
            check_file("--out", &out, self.overwrite, &inputs)?;
            let r = crate::deploy::export(&src, &out)?;
            crate::say!(
                "wrote {} ({:.1} MiB; the checkpoint {} is {:.1} MiB, {:.2}×)",
                out.display(),
                r.bytes as f64 / 1048576.0,
                src.checkpoint.display(),
                r.checkpoint_bytes as f64 / 1048576.0,
                r.checkpoint_bytes as f64 / r.bytes as f64
            );
            return Ok(());
        }
        let data = self.data.ok_or_else(|| anyhow!("--onnx needs --data (the calibration comes from one of its samples)"))?;
        let inputs = [src.config.as_path(), src.checkpoint.as_path(), data.as_path()];
        let out = self.out.unwrap_or_else(|| PathBuf::from("model.onnx"));
        check_file("--out", &out, self.overwrite, &inputs)?;
        let detector = bdc_nn::net::NetConfig::from_file(&src.config)?.model.is_detector();
        let check_files = crate::onnx::check_files(detector);
        if let Some(dir) = &self.check {
            for name in &check_files {
                check_file("--check", &dir.join(name), self.overwrite, &inputs)?;
            }
        }
        let o = crate::onnx::OnnxOptions { data, split: self.split, sample: self.sample, out: out.clone(), check: self.check.clone() };
        let r = crate::onnx::export(&src, &o)?;
        crate::say!(
            "wrote {} ({:.1} MiB, opset {}, {} nodes, {} binary convolutions as float simulation): {} {:?} -> {} {:?}",
            out.display(),
            r.bytes as f64 / 1048576.0,
            crate::onnx::OPSET,
            r.nodes,
            r.binary_convs,
            crate::onnx::INPUT,
            r.input_shape,
            if detector { "reg, height, dim, rot, vel, heatmap" } else { crate::onnx::OUTPUT },
            r.output_shape
        );
        let holds = if r.stereo {
            "the view transforms and the cost volumes hold the calibration and the frames' poses"
        } else {
            "the view transform holds the calibration"
        };
        crate::say!("{holds} of sample {} ({} frustum points in the grid)", r.sample, r.points);
        if let Some(dir) = &self.check {
            crate::say!(
                "wrote {} and {} in {}: feed the first to any runtime and compare with the rest",
                check_files[0],
                check_files[1..].join(", "),
                dir.display()
            );
        }
        Ok(())
    }
}

/// Run a deploy file over a dataset in the bit-packed engine: predictions as `eval` writes
/// them, mIoU when labels exist, per-sample latency.
#[derive(clap::Args)]
pub struct InferArgs {
    #[arg(long)]
    pub model: PathBuf,
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Write `<token>/pred.npz` here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Force an instruction set: scalar, avx2, avx512 or amx (default: the best this CPU has,
    /// or BDC_ENGINE_ISA).
    #[arg(long)]
    pub isa: Option<String>,
    /// Also write the per-class IoU and mIoU as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Replace an existing --json file / write into a non-empty --out folder.
    #[arg(long)]
    pub overwrite: bool,
    /// Float precision of the float convs, GEMMs and the MLP: f32 (default) or bf16 (bf16
    /// products, f32 accumulation, on AMX-BF16, else AVX512-BF16; binary layers stay exact).
    #[arg(long, default_value = "f32")]
    pub precision: String,
}

impl InferArgs {
    pub fn run(self) -> Result<()> {
        set_precision(&self.precision)?;
        let isa = match &self.isa {
            Some(s) => bdc_engine::Isa::require("--isa ", s).map_err(|e| anyhow!(e))?,
            None => bdc_engine::Isa::current(),
        };
        let inputs = [self.model.as_path(), self.data.as_path()];
        if let Some(p) = &self.out {
            check_dir("--out", p, self.overwrite, &inputs)?;
        }
        if let Some(p) = &self.json {
            check_file("--json", p, self.overwrite, &inputs)?;
        }
        let mut pool = rayon::ThreadPoolBuilder::new();
        if let Some(t) = self.threads {
            pool = pool.num_threads(check_threads("--threads", t)?);
        }
        let r = pool.build()?.install(|| crate::deploy::infer(&self.model, &self.data, &self.split, self.out.as_deref(), isa, false))?;
        let mut l = r.latencies.clone();
        l.sort_by(f64::total_cmp);
        if l.is_empty() {
            bail!("the {} split has no samples", self.split);
        }
        crate::say!(
            "{} sample(s) on {} with {} thread(s): latency median {:.1} ms, mean {:.1} ms",
            l.len(),
            r.isa,
            self.threads.unwrap_or_else(rayon::current_num_threads),
            1e3 * l[l.len() / 2],
            1e3 * l.iter().sum::<f64>() / l.len() as f64
        );
        match (&r.eval, &r.detection) {
            (Some(e), _) => {
                crate::say_text!("{}", e.table());
                if let Some(p) = &self.json {
                    write_json(p, &e.to_json())?;
                }
            }
            (None, Some(m)) => {
                crate::say_text!("{}", m.table());
                if let Some(p) = &self.json {
                    write_json(p, &m.summary_json())?;
                }
            }
            (None, None) => crate::say!("no labels: not scored"),
        }
        Ok(())
    }
}

/// The engine against the training graph's eval forward on a trained model, over a split,
/// on every ISA path: argmax agreement, mIoU of both, largest logit difference.
#[derive(clap::Args)]
pub struct CheckEngineArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    #[arg(long)]
    pub data: PathBuf,
    #[arg(long, default_value = "val")]
    pub split: String,
    #[arg(long)]
    pub json: bool,
    /// Float precision of the float convs, GEMMs and the MLP: f32 (default) or bf16 (bf16
    /// products, f32 accumulation, on AMX-BF16, else AVX512-BF16; binary layers stay exact).
    #[arg(long, default_value = "f32")]
    pub precision: String,
    /// Compare the first N samples stage by stage instead (each stage free, from the engine's
    /// own upstream, and forced, from the training graph's; the logits also crossed, the
    /// graph's BEV part or fusion on the engine's input), to tell a defect (a forced stage
    /// parts) from a cascade of sign ties (forced stages agree).
    #[arg(long, value_name = "N")]
    pub stages: Option<usize>,
}

impl CheckEngineArgs {
    pub fn run(self) -> Result<()> {
        set_precision(&self.precision)?;
        let src = self.model.source(true)?;
        if self.stages.is_some() && bdc_nn::net::NetConfig::from_file(&src.config)?.model.is_detector() {
            bail!(
                "--stages compares the occupancy networks stage by stage; for a detector, check-engine compares its head's maps and boxes"
            );
        }
        if let Some(samples) = self.stages {
            let isa = bdc_engine::Isa::best();
            let table = crate::stages::stages(&src, &self.data, &self.split, samples.max(1), isa)?;
            if self.json {
                crate::say!("{}", serde_json::to_string_pretty(&table)?);
                return Ok(());
            }
            crate::say!(
                "{:<22} {:<7} {:>12} {:>14} {:>10}  ({isa}; parted: |Δ| > {} of the tensor's largest |value|)",
                "stage",
                "mode",
                "elements",
                "max |Δ|/max",
                "parted",
                crate::stages::PARTED
            );
            for d in &table {
                crate::say!(
                    "{:<22} {:<7} {:>12} {:>14.3e} {:>9.4}%",
                    d.stage,
                    d.mode,
                    d.elements,
                    d.max_relative,
                    100.0 * d.parted_fraction()
                );
            }
            return Ok(());
        }
        if bdc_nn::net::NetConfig::from_file(&src.config)?.model.is_detector() {
            let a = crate::deploy::det_agreement(&src, &self.data, &self.split)?;
            if self.json {
                crate::say!("{}", serde_json::to_string_pretty(&a)?);
                return Ok(());
            }
            crate::say!("{} sample(s); the training graph found {} boxes", a.samples, a.boxes_graph);
            for p in &a.paths {
                crate::say!(
                    "{:<7} the same boxes in {}/{} samples ({} boxes)  max |Δmap|/max {:.2e}",
                    p.isa,
                    p.same_boxes,
                    a.samples,
                    p.boxes,
                    p.max_relative_map_diff
                );
            }
            return Ok(());
        }
        let a = crate::deploy::agreement(&src, &self.data, &self.split)?;
        if self.json {
            crate::say!("{}", serde_json::to_string_pretty(&a)?);
            return Ok(());
        }
        crate::say!("{} sample(s); training graph mIoU {:.2}", a.samples, a.miou_graph);
        for p in &a.paths {
            crate::say!(
                "{:<7} argmax equal {:.4}% ({} beyond near-ties)  mIoU {:.2} (Δ {:+.3})  max |Δlogit| {:.2e}  identical to scalar: {}",
                p.isa,
                100.0 * p.argmax_equal,
                p.argmax_beyond_ties,
                p.miou_engine,
                p.miou_engine - a.miou_graph,
                p.max_abs_logit_diff,
                p.identical_to_scalar
            );
        }
        Ok(())
    }
}

/// The engine against float baselines, side by side in this run (same shapes, same
/// threads): the standard binary layer per ISA against a float conv in our float path and
/// in ONNX Runtime (`--ort`, via scripts/bench_ort.py), and ResNet-50 layers; with `--peers`,
/// FlashOcc's float parts in ONNX Runtime and OpenVINO beside ours (scripts/bench_peers.py).
#[derive(clap::Args)]
pub struct BenchArgs {
    /// Print the records as JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Also time ONNX Runtime (needs `pip install onnxruntime onnx`).
    #[arg(long)]
    pub ort: bool,
    /// Thread counts to run.
    #[arg(long, value_delimiter = ',', default_value = "1,2")]
    pub threads: Vec<usize>,
    /// Minimum seconds per timing.
    #[arg(long, default_value_t = 0.5)]
    pub min_seconds: f64,
    /// Also the full-size comparisons (a BDC unit per BEV size, BEV encoder + head, the
    /// whole BDC-T network with peak memory, the deploy file size), at the last --threads.
    #[arg(long)]
    pub full: bool,
    /// Folder of the configs for --full and --peers.
    #[arg(long, default_value = "configs")]
    pub configs: PathBuf,
    /// Also FlashOcc's float parts in ONNX Runtime fp32, OpenVINO fp32 and OpenVINO's default
    /// precision (`scripts/bench_peers.py`; needs `pip install onnx onnxruntime openvino`)
    /// beside ours, at the last --threads.
    #[arg(long)]
    pub peers: bool,
    /// Float precision of the float convs, GEMMs and the MLP: f32 (default) or bf16 (bf16
    /// products, f32 accumulation, on AMX-BF16, else AVX512-BF16; binary layers stay exact).
    #[arg(long, default_value = "f32")]
    pub precision: String,
    /// Instruction-set path of our side in --full and --peers (scalar, avx2, avx512, amx; the
    /// float GEMMs follow it, so `avx2` is what an AVX2-only CPU gets). Default: the best this
    /// CPU has, or BDC_ENGINE_ISA.
    #[arg(long)]
    pub isa: Option<String>,
    /// With --peers: rounds of ours-then-peers, each part's fastest round kept on both sides
    /// (a shared machine's speed swings between minutes).
    #[arg(long, default_value_t = 2)]
    pub rounds: usize,
    /// With --peers: time our side only (no peer engines; records against `none`), to compare
    /// two builds of ours side by side.
    #[arg(long)]
    pub ours_only: bool,
}

impl BenchArgs {
    pub fn run(self) -> Result<()> {
        set_precision(&self.precision)?;
        let isa = match &self.isa {
            Some(s) => bdc_engine::Isa::require("--isa ", s).map_err(|e| anyhow!(e))?,
            None => bdc_engine::Isa::current(),
        };
        if self.ours_only && !self.peers {
            bail!("--ours-only times our side of --peers: add --peers");
        }
        if !(1..=20).contains(&self.rounds) {
            bail!("--rounds {}: expected 1 to 20", self.rounds);
        }
        if bdc_engine::fconv::Precision::current() == bdc_engine::fconv::Precision::Bf16 && !isa.kernels().bf16 {
            bail!("--precision bf16 --isa {isa}: the {isa} path has no bf16 GEMM (it needs AVX-512 with AVX512-BF16 or AMX-BF16)");
        }
        crate::warn_line!("CPU: {}\nkernels: {}", crate::bench::cpu(), isa.kernels().describe());
        for &t in &self.threads {
            check_threads("--threads", t)?;
        }
        if !(self.min_seconds.is_finite() && self.min_seconds > 0.0 && self.min_seconds <= 600.0) {
            bail!("--min-seconds {}: expected more than 0 and at most 600", self.min_seconds);
        }
        let opts = crate::bench::BenchOptions { threads: self.threads.clone(), ort: self.ort, min_seconds: self.min_seconds };
        let mut records = if self.ours_only { Vec::new() } else { crate::bench::run(&opts)? };
        if self.full {
            let t = *self.threads.last().unwrap_or(&2);
            let work = std::env::temp_dir().join(format!("bdc-bench-{}", std::process::id()));
            records.extend(crate::bench::run_full(&self.configs, t, self.min_seconds, &work, isa)?);
            let _ = std::fs::remove_dir_all(&work);
        }
        if self.peers {
            let t = *self.threads.last().unwrap_or(&2);
            records.extend(crate::bench::run_peers(&self.configs, t, self.min_seconds, isa, self.rounds, self.ours_only)?);
        }
        if self.json {
            crate::say!("{}", serde_json::to_string_pretty(&records)?);
        } else {
            crate::say_text!("{}", crate::bench::table(&records));
        }
        Ok(())
    }
}

/// (internal) One full-size forward for `bench --full`'s peak-memory reading.
#[derive(clap::Args)]
pub struct BenchPeakArgs {
    pub what: String,
    pub arg: PathBuf,
}

impl BenchPeakArgs {
    pub fn run(self) -> Result<()> {
        crate::say!("{:.1}", crate::bench::peak(&self.what, &self.arg)?);
        Ok(())
    }
}

/// Synthesize a tiny world (train, validation and test scenes), train a small BDC-T on it,
/// evaluate on the test scenes (nothing was tuned on them), render; ends with
/// `mIoU, test split: NN.NN`. Lays out DIR/data, DIR/run, DIR/eval.json, DIR/predictions,
/// DIR/renders (with --stereo: DIR/data-4d, DIR/run-4d, DIR/eval-4d.json, DIR/predictions-4d,
/// DIR/renders-4d). Run again on the same DIR, it reuses the world and continues the run.
#[derive(clap::Args)]
pub struct DemoArgs {
    #[arg(long, default_value = "demo")]
    pub out: PathBuf,
    /// Training epochs [default: 17 (as two CPU replicas of one sample; about 5 minutes on
    /// 2 cores, BENCHMARKS.md "The demo now, faster"), or 6 with --stereo].
    #[arg(long)]
    pub epochs: Option<usize>,
    /// An optional cap on the training time in seconds (whole epochs; checked at each
    /// epoch's end; a timed run is no longer the same on every machine).
    #[arg(long)]
    pub train_seconds: Option<f64>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// The 4D-stereo model (BDC-T-4D at demo size: key, previous and stereo-reference frames,
    /// the cost volume and the SID depth loss) instead of the single-frame one.
    #[arg(long)]
    pub stereo: bool,
    /// Train and evaluate on `cuda`, `cuda:0,1`, `wgpu` or `vulkan` (a binary built with the
    /// matching `--features`) instead of the CPU; the step is 2 samples either way.
    #[arg(long)]
    pub devices: Option<crate::devices::DeviceChoice>,
    /// `occ` (3D occupancy, the default) or `det` (3D object detection: the BDC-T detector on
    /// the same world, scored with the nuScenes detection metric; DIR/run-det,
    /// DIR/eval-det.json, DIR/results-det.json).
    #[arg(long, default_value = "occ")]
    pub task: String,
}

impl DemoArgs {
    pub fn run(self) -> Result<()> {
        if let Some(s) = self.train_seconds.filter(|s| !(s.is_finite() && *s >= 0.0 && *s <= 7.0 * 86400.0)) {
            bail!("--train-seconds {s}: expected 0 to one week");
        }
        if let Some(e) = self.epochs.filter(|e| !(1..=10_000).contains(e)) {
            bail!("--epochs {e}: expected 1 to 10000");
        }
        let detection = match self.task.as_str() {
            "occ" => false,
            "det" => true,
            t => bail!("--task `{t}`: expected `occ` or `det`"),
        };
        crate::demo::demo(&crate::demo::DemoOptions {
            out: self.out,
            epochs: self.epochs,
            train_seconds: self.train_seconds,
            seed: self.seed,
            stereo: self.stereo,
            devices: self.devices,
            detection,
        })?;
        Ok(())
    }
}

/// Decode a detector's six head maps, saved as `.npy` by any runtime (ONNX Runtime,
/// OpenVINO, TensorRT running `export --onnx`'s graph), into boxes with the config's
/// decoding and scale-NMS, as `eval` and the engine decode them; with `--against`, check
/// that a second set of maps (`export --onnx --check`'s, the training graph's) gives the
/// same boxes. The box decoding is not in the ONNX graph (it is data-dependent: top-k and
/// NMS), so this is how a runtime's outputs become boxes.
#[derive(clap::Args)]
pub struct DecodeDetArgs {
    /// The detector's config (its head, BEV grid and `test_cfg`).
    #[arg(long)]
    pub config: PathBuf,
    /// Folder with reg.npy, height.npy, dim.npy, rot.npy, vel.npy and heatmap.npy, each
    /// float32 (1, c, Dy, Dx).
    #[arg(long)]
    pub maps: PathBuf,
    /// A second folder of maps whose boxes must be the same (count, labels and order, centres
    /// within 1 mm, scores within 1e-4); the command fails when they are not.
    #[arg(long)]
    pub against: Option<PathBuf>,
    /// Write the boxes (ego frame, bottom centre, as `DetBox`) as JSON here.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Replace an existing --out file.
    #[arg(long)]
    pub overwrite: bool,
}

impl DecodeDetArgs {
    pub fn run(self) -> Result<()> {
        let cfg = bdc_nn::net::NetConfig::from_file(&self.config)?;
        if !cfg.model.is_detector() {
            bail!("{}: not a detector's config (model.type = \"BEVDet\" with a pts_bbox_head)", self.config.display());
        }
        if let Some(out) = &self.out {
            let mut inputs = vec![self.config.as_path(), self.maps.as_path()];
            inputs.extend(self.against.as_deref());
            check_file("--out", out, self.overwrite, &inputs)?;
        }
        let decode = crate::detect::decode_config(&cfg)?;
        let grid = cfg.model.lss().grid.size();
        let classes = &cfg.model.det_head()?.tasks.first().ok_or_else(|| anyhow!("the head has no task"))?.class_names;
        let maps = crate::deploy::read_det_maps(&self.maps, &cfg)?;
        let boxes = crate::deploy::decode_maps(&maps, grid, &decode);
        crate::say!("{}: {} boxes", self.maps.display(), boxes.len());
        if let Some(out) = &self.out {
            let list: Vec<serde_json::Value> = boxes
                .iter()
                .map(|b| {
                    serde_json::json!({
                        "class": classes.get(b.label), "label": b.label, "score": b.score, "center": b.center,
                        "dims": b.dims, "yaw": b.yaw, "velocity": b.velocity,
                    })
                })
                .collect();
            let json = serde_json::to_string_pretty(&serde_json::json!({ "maps": self.maps, "boxes": list }))?;
            crate::run_dir::replace_file(out, json.as_bytes())?;
            crate::say!("wrote {}", out.display());
        }
        if let Some(other) = &self.against {
            let theirs = crate::deploy::decode_maps(&crate::deploy::read_det_maps(other, &cfg)?, grid, &decode);
            if !crate::deploy::same_boxes(&boxes, &theirs) {
                let first = boxes
                    .iter()
                    .zip(&theirs)
                    .position(|(a, b)| !crate::deploy::same_boxes(std::slice::from_ref(a), std::slice::from_ref(b)));
                bail!(
                    "the boxes differ: {} from {} against {} from {}{}",
                    boxes.len(),
                    self.maps.display(),
                    theirs.len(),
                    other.display(),
                    first.map_or(String::new(), |i| format!(" (first difference at box {i})"))
                );
            }
            crate::say!("the same {} boxes as {}", boxes.len(), other.display());
        }
        Ok(())
    }
}
