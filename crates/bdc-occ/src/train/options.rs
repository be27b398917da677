//! What a run is given (`TrainOptions`), what it records for a resumption to repeat
//! (`run.json`: `RunSettings`) and what each committed epoch records (`state.json`: `RunState`).
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

use crate::devices::DeviceChoice;
use crate::run_dir::Faults;

#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// The network config; `None` when resuming (the run's own `config.toml` is used).
    pub config: Option<PathBuf>,
    pub data: PathBuf,
    pub out: PathBuf,
    pub epochs: usize,
    pub batch: usize,
    pub seed: u64,
    pub init: Option<PathBuf>,
    pub resume: bool,
    /// Replace an existing run in `out` (only a run's own files; anything else is refused).
    pub overwrite: bool,
    pub lr: f64,
    pub weight_decay: f64,
    pub warmup_iters: usize,
    pub warmup_ratio: f64,
    pub clip_norm: f64,
    pub workers: usize,
    /// Stop after this many iterations in total (tests); `None` runs every epoch.
    pub max_iters: Option<usize>,
    /// Stop at the end of the first epoch past this many seconds of training.
    pub max_seconds: Option<f64>,
    pub quiet: bool,
    /// `cpu` (default) or CUDA GPUs; several GPUs train data-parallel, `batch` samples each.
    pub devices: DeviceChoice,
    /// Fault injection for tests: counts the run folder's filesystem steps and may fail one
    /// (`run_dir::Faults`).
    #[doc(hidden)]
    pub faults: Faults,
    /// The MEGVII EMA's `init_updates`: the update count its decay starts from (10560 in the
    /// authors' configs, a first decay of ≈ 0.994).
    pub ema_init_updates: usize,
    pub lr_schedule: LrSchedule,
    /// Resample the training split once with CBGS (`bdc_data::detection::cbgs`), as every
    /// detection config of the authors does (`CBGSDataset`); detectors only.
    pub cbgs: bool,
    /// An outer progress bar (`ablate`'s, over a whole study) advanced once per iteration,
    /// instead of this run's own bar per epoch.
    pub progress: Option<indicatif::ProgressBar>,
}

/// The authors' `MEGVIIEMAHook(init_updates=10560)`.
pub const EMA_INIT_UPDATES: usize = 10560;

impl TrainOptions {
    pub fn new(config: PathBuf, data: PathBuf, out: PathBuf) -> Self {
        Self {
            config: Some(config),
            data,
            out,
            epochs: 24,
            batch: 4,
            seed: 0,
            init: None,
            resume: false,
            overwrite: false,
            lr: 1e-4,
            weight_decay: 1e-2,
            warmup_iters: 200,
            warmup_ratio: 1e-3,
            clip_norm: 5.0,
            workers: 2,
            max_iters: None,
            max_seconds: None,
            quiet: false,
            devices: DeviceChoice::Cpu,
            faults: Faults::none(),
            ema_init_updates: EMA_INIT_UPDATES,
            progress: None,
            lr_schedule: LrSchedule::Step,
            cbgs: false,
        }
    }
}

/// What `state.json` of a run records.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunState {
    pub epoch: usize,
    pub iteration: usize,
    pub ema_updates: usize,
    pub seed: u64,
    /// The EMA's offset (`init_updates`): its decay after `ema_updates` updates is that of
    /// `ema_init_updates + ema_updates`.
    #[serde(default)]
    pub ema_init_updates: usize,
    /// Samples per optimizer step over all devices (`samples_per_gpu` × GPUs), the device
    /// count and the iterations of an epoch, so that a run states its schedule.
    #[serde(default)]
    pub total_batch: usize,
    #[serde(default)]
    pub devices: usize,
    #[serde(default)]
    pub iterations_per_epoch: usize,
}

/// The settings a resumed run must repeat to give the weights of an uninterrupted one
/// (`run.json`, written when the run is created).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RunSettings {
    pub batch: usize,
    pub seed: u64,
    pub lr: f64,
    pub weight_decay: f64,
    pub warmup_iters: usize,
    pub warmup_ratio: f64,
    pub clip_norm: f64,
    pub devices: usize,
    #[serde(default)]
    pub ema_init_updates: usize,
    /// `step` (the authors': constant after the warm-up) or `cosine`.
    #[serde(default)]
    pub lr_schedule: LrSchedule,
    /// The cosine schedule's length in iterations (`--epochs` × iterations per epoch).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cosine_iterations: Option<usize>,
    /// The training list resampled by CBGS (`--cbgs`).
    #[serde(default)]
    pub cbgs: bool,
}

/// The learning-rate policy after the linear warm-up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// The authors' `policy='step', step=[24]` over 24 epochs: constant (spec §3.5).
    #[default]
    Step,
    /// mmcv's `CosineAnnealing` by iteration down to 10⁻³ of the base rate at the last
    /// iteration of `--epochs`: for short runs (the demo), where the constant rate's noise
    /// is never annealed away.
    Cosine,
}

impl LrSchedule {
    fn name(self) -> &'static str {
        match self {
            LrSchedule::Step => "step",
            LrSchedule::Cosine => "cosine",
        }
    }
}

impl RunSettings {
    pub(super) fn of(o: &TrainOptions, devices: usize) -> Self {
        Self {
            batch: o.batch,
            seed: o.seed,
            lr: o.lr,
            weight_decay: o.weight_decay,
            warmup_iters: o.warmup_iters,
            warmup_ratio: o.warmup_ratio,
            clip_norm: o.clip_norm,
            devices,
            ema_init_updates: o.ema_init_updates,
            lr_schedule: o.lr_schedule,
            cosine_iterations: None,
            cbgs: o.cbgs,
        }
    }

    /// The first setting that differs, as `--flag given vs run`.
    pub(super) fn first_difference(&self, run: &RunSettings) -> Option<String> {
        let pairs = [
            ("--batch", self.batch.to_string(), run.batch.to_string()),
            ("--seed", self.seed.to_string(), run.seed.to_string()),
            ("--lr", self.lr.to_string(), run.lr.to_string()),
            ("--weight-decay", self.weight_decay.to_string(), run.weight_decay.to_string()),
            ("--warmup-iters", self.warmup_iters.to_string(), run.warmup_iters.to_string()),
            ("warm-up ratio", self.warmup_ratio.to_string(), run.warmup_ratio.to_string()),
            ("clip norm", self.clip_norm.to_string(), run.clip_norm.to_string()),
            ("--devices (count)", self.devices.to_string(), run.devices.to_string()),
            ("--ema-init-updates", self.ema_init_updates.to_string(), run.ema_init_updates.to_string()),
            ("--lr-schedule", self.lr_schedule.name().to_string(), run.lr_schedule.name().to_string()),
            ("--cbgs", self.cbgs.to_string(), run.cbgs.to_string()),
            (
                "the cosine schedule's length (--epochs × iterations per epoch)",
                format!("{:?}", self.cosine_iterations),
                format!("{:?}", run.cosine_iterations),
            ),
        ];
        pairs.into_iter().find(|(_, a, b)| a != b).map(|(f, a, b)| format!("{f} {a}, the run was started with {b}"))
    }
}
