//! `bdc-occ train` (spec §3.5): masked cross-entropy, AdamW (lr 1e-4, weight decay 1e-2),
//! 200-iteration linear warm-up from ratio 1e-3, gradient clipping at global L2 norm 5, an EMA
//! of all float state with decay 0.999·(1 − exp(−updates/2000)), each epoch committed as a unit
//! (model, EMA, optimizer state and counters in one folder, see [`crate::run_dir`]), and
//! `--resume` from the last committed epoch with bit-identical results.
use anyhow::{anyhow, bail, Context, Result};
use bdc_data::loader::{Prefetcher, PrepareOptions, PreparedSample};
use bdc_data::nuscenes::NuScenes;
use bdc_data::synth::world::Rng;
use bdc_nn::burn::module::Param;
use bdc_nn::burn::optim::{AdamWConfig, GradientsParams};
use bdc_nn::burn::tensor::{Device, Tensor};
use bdc_nn::net::{BevDet, NetConfig, OccNet};
use bdc_nn::state_dict::{self, LoadMode, StateDict};
use std::io::Write;
use std::path::Path;
use std::sync::Arc;

use crate::inputs::{depth_weight, prepare_options, sample_infos};
use crate::outputs::{same, within};
use crate::run_dir::{self, Existing, RunDir};
use bdc_nn::burn::module::ModuleMapper;
use bdc_nn::burn::optim::ModuleOptimizer;
use bdc_nn::burn::tensor::distributed::{DistributedConfig, DistributedContext, ReduceOperation};

mod nets;
mod options;
mod replicas;
mod schedule;
use nets::{DetLossSettings, TrainNet};
pub use options::*;
pub use replicas::*;
pub use schedule::*;

/// What one optimizer step reports to the run's bookkeeping.
struct StepRecord {
    loss: f64,
    /// The two terms of the 4D model's loss (occupancy CE, SID depth BCE).
    loss_occ: f64,
    loss_depth: Option<f64>,
    /// The detector's heatmap and box losses.
    loss_det: Option<[f64; 2]>,
    lr: f64,
    grad_norm: f64,
    samples_per_s: f64,
}

/// One epoch as every replica runs it: the shuffled sample order (the same on every rank),
/// how many iterations each replica takes, and the global iteration it starts at.
#[derive(Clone)]
struct EpochPlan {
    epoch: usize,
    /// The depth-loss weight (`loss_depth_weight`), `None` without a depth loss.
    depth_weight: Option<f64>,
    /// The head's `class_balance` or `class_weights` weights, `None` when off.
    class_weights: Option<Vec<f32>>,
    /// A detector's loss settings (`None` for the occupancy networks).
    det: Option<DetLossSettings>,
    /// The whole run's iterations (`--epochs` × per epoch), the cosine schedule's length.
    total_iterations: usize,
    order: Vec<usize>,
    iterations: usize,
    start_iteration: usize,
}

/// Marks every float parameter as distributed, so that burn's autodiff all-reduces its
/// gradient across the replicas during the backward pass (as burn-train's DDP does).
struct MarkDistributed;

impl ModuleMapper for MarkDistributed {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let (id, tensor, mapper) = param.consume();
        Param::from_mapped_value(id, tensor.set_distributed(id), mapper)
    }
}

fn new_optimizer(opts: &TrainOptions) -> ModuleOptimizer {
    AdamWConfig::new().with_weight_decay(opts.weight_decay as f32).with_epsilon(1e-8).init()
}

/// The samples an epoch shuffles: the train split once each, or with `--cbgs` the CBGS
/// resampling of it (drawn once, from the run's seed, so that a resumed run draws the same).
fn training_list(cfg: &bdc_nn::net::NetConfig, infos: &[bdc_data::nuscenes::SampleInfo], opts: &TrainOptions) -> Result<Vec<usize>> {
    if !opts.cbgs {
        return Ok((0..infos.len()).collect());
    }
    if !cfg.model.is_detector() {
        bail!("--cbgs resamples the train split by its boxes' classes: a detector's option (the occupancy configs train without CBGS, spec §3.5)");
    }
    let classes = cfg.model.det_head()?.tasks.iter().map(|t| t.num_class).sum();
    let per_sample: Vec<Vec<usize>> = infos.iter().map(|i| i.gt_boxes.iter().map(|b| b.label).collect()).collect();
    let list = bdc_data::detection::cbgs::cbgs_indices(&per_sample, classes, &mut Rng::new(opts.seed ^ 0xCB65_0000))?;
    if !opts.quiet {
        crate::say!("CBGS: {} training samples resampled to {} per epoch", infos.len(), list.len());
    }
    Ok(list)
}

/// Rank `rank` of `world` takes every `world`-th sample of the epoch's order.
fn shard(plan: &EpochPlan, rank: usize, world: usize, batch: usize) -> Vec<usize> {
    plan.order.iter().copied().skip(rank).step_by(world).take(plan.iterations * batch).collect()
}

fn check_finite(step: &StepLosses, plan: &EpochPlan, iteration: usize, rank: usize, opts: &TrainOptions) -> Result<()> {
    if !step.loss.is_finite() {
        bail!(
            "loss became {} at epoch {}, iteration {} (device {rank}): stopping; the last good checkpoint is in {}",
            step.loss,
            plan.epoch + 1,
            iteration + 1,
            opts.out.display()
        );
    }
    Ok(())
}

/// Runs one replica through one epoch: forward, masked loss, backward (all-reducing the
/// gradients when there are several replicas), global-norm clipping, AdamW.
#[allow(clippy::too_many_arguments)]
fn run_epoch<N: TrainNet>(
    mut net: N,
    optim: &mut ModuleOptimizer,
    device: &Device,
    infos: &Arc<Vec<bdc_data::nuscenes::SampleInfo>>,
    popts: &PrepareOptions,
    opts: &TrainOptions,
    plan: &EpochPlan,
    (rank, world): (usize, usize),
    cpu: &mut CpuReplicas<N>,
    on_step: &mut dyn FnMut(&N, StepRecord) -> Result<()>,
) -> Result<N> {
    // With CPU replicas this rank takes `batch` samples for each of them per step.
    let per_step = opts.batch * cpu.count();
    let mut stream = Prefetcher::new(infos.clone(), shard(plan, rank, world, per_step), popts.clone(), opts.workers, 2 * per_step);
    for i in 0..plan.iterations {
        let mut batch = Vec::new();
        for _ in 0..per_step {
            match stream.next() {
                Some(s) => batch.push(s?),
                None => break,
            }
        }
        if batch.is_empty() {
            break;
        }
        let t0 = std::time::Instant::now();
        let iteration = plan.start_iteration + i;
        let (step, mut grads) = if cpu.is_empty() {
            let (step, loss) = net.replica_loss(&batch, device, plan, None)?;
            check_finite(&step, plan, iteration, rank, opts)?;
            (step, GradientsParams::from_grads(loss.backward(), &net))
        } else {
            let chunks: Vec<&[PreparedSample]> = batch.chunks(opts.batch).collect();
            if chunks.len() < cpu.count() {
                bail!("a data-parallel step got {} samples for {} CPU replicas of --batch {}", batch.len(), cpu.count(), opts.batch);
            }
            let share = net.share(&chunks, plan)?;
            let (step, grads) = cpu.step(&net, |replica, r| replica.replica_loss(chunks[r], device, plan, Some((&share, r))))?;
            check_finite(&step, plan, iteration, rank, opts)?;
            (step, grads)
        };
        let StepLosses { loss: value, loss_occ, loss_depth, loss_det } = step;
        let grad_norm = clip_global_norm(&net, &mut grads, opts.clip_norm);
        let lr = scheduled_learning_rate(opts.lr_schedule, opts.lr, iteration, plan.total_iterations, opts.warmup_iters, opts.warmup_ratio);
        net = optim.step(lr, net, grads);
        let samples_per_s = (batch.len() * world) as f64 / t0.elapsed().as_secs_f64();
        on_step(&net, StepRecord { loss: value, loss_occ, loss_depth, loss_det, lr, grad_norm, samples_per_s })?;
    }
    Ok(net)
}

fn load_optimizer(optim: ModuleOptimizer, path: &Path) -> Result<ModuleOptimizer> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    optim
        .from_bytes(bdc_nn::burn::tensor::Bytes::from_bytes_vec(bytes))
        .map_err(|e| anyhow!("{}: not a valid optimizer state ({e:?})", path.display()))
}

/// Trains; returns the per-iteration losses of this invocation.
///
/// With several `--devices` each GPU holds a replica and takes `batch` samples per step
/// (mmdet's `samples_per_gpu`); burn's collective all-reduce averages the gradients during
/// the backward pass, every replica then clips and steps on the same gradients, and device 0
/// keeps the EMA, the log and the checkpoints.
pub fn train(opts: &TrainOptions) -> Result<Vec<f64>> {
    // The network kind from the config the run will use (the given one, else the run's own);
    // an unreadable config is reported by the occupancy path's own checks.
    let config = opts.config.clone().unwrap_or_else(|| opts.out.join(run_dir::CONFIG));
    match NetConfig::from_file(&config) {
        Ok(cfg) if cfg.model.is_detector() => train_net::<BevDet>(opts),
        _ => train_net::<OccNet>(opts),
    }
}

fn train_net<N: TrainNet>(opts: &TrainOptions) -> Result<Vec<f64>> {
    let run = RunDir::new(&opts.out);
    let existing = run.inspect()?;
    let own_config = opts.out.join(run_dir::CONFIG);
    // Which config, and whether the run folder may be written: an existing run is continued
    // only with --resume and replaced only with --overwrite; nothing else is ever touched.
    // The folder itself is changed only later, under its lock, once the data is checked.
    let resume = match (&existing, opts.resume) {
        (Existing::Foreign(names), _) => bail!(
            "{} already holds files that are not a bdc-occ run ({}); choose another --out",
            opts.out.display(),
            names.iter().take(5).cloned().collect::<Vec<_>>().join(", ")
        ),
        (Existing::Fresh, true) => bail!("--resume: {} holds no run to continue (no {})", opts.out.display(), run_dir::CONFIG),
        // A creation cut short (a kill before its config was written) is started afresh; a
        // resumption needs the config it never recorded.
        (Existing::Unborn, true) if opts.config.is_none() => bail!(
            "--resume: the run in {} was stopped while it was being created, before its {} was written; \
             pass --config to start it",
            opts.out.display(),
            run_dir::CONFIG
        ),
        (Existing::Unborn, _) => false,
        (Existing::Run { latest }, false) if !opts.overwrite => bail!(
            "{} already holds a run ({}); pass --resume to continue it or --overwrite to replace it",
            opts.out.display(),
            latest.map_or("no finished epoch".to_string(), |e| format!("trained to epoch {e}"))
        ),
        (Existing::Run { .. }, false) => {
            for input in [opts.config.as_deref(), opts.init.as_deref(), Some(opts.data.as_path())].into_iter().flatten() {
                if within(input, &opts.out) {
                    bail!("--overwrite would delete {}, an input of this run; copy it elsewhere first", input.display());
                }
            }
            false
        }
        (Existing::Run { .. }, true) => true,
        (Existing::Fresh, false) => false,
    };
    let config_path = match (&opts.config, resume) {
        (Some(c), false) => c.clone(),
        (None, false) => bail!("--config is needed to start a run"),
        (_, true) => own_config.clone(),
    };
    let cfg = NetConfig::from_file(&config_path)?;
    if let (Some(given), true) = (&opts.config, resume) {
        if !same(given, &own_config) && NetConfig::from_file(given)?.model != cfg.model {
            bail!(
                "--config {} differs from the run's own {}; resume without --config (the run's config is used)",
                given.display(),
                own_config.display()
            );
        }
    }
    let devices: Vec<Device> = opts.devices.devices()?.into_iter().map(|d| d.autodiff()).collect();
    let world = devices.len();
    let device = devices[0].clone();
    // `cpu:N`: N replicas on the one CPU device, counted as N devices in the run's records.
    let per_device = opts.devices.replicas_per_device();
    let replicas = world * per_device;
    let mut settings = RunSettings::of(opts, replicas);
    let version = NuScenes::detect_version(&opts.data)?;
    let ns = NuScenes::open(&opts.data, &version)?;
    let tokens = ns.split_samples("train", None)?;
    if tokens.is_empty() {
        bail!("{}: the train split is empty", opts.data.display());
    }
    let infos = Arc::new(sample_infos(&ns, &tokens, &cfg, true)?);
    let det = DetLossSettings::of(&cfg.model)?;
    let popts = prepare_options(&cfg, true, true, opts.seed);
    // The data is checked before the run folder is written.
    // One replica keeps its last partial batch; several drop it, so that every replica
    // takes the same number of steps (each step is a collective).
    let pool = training_list(&cfg, &infos, opts)?;
    let per_epoch = if replicas == 1 { pool.len().div_ceil(opts.batch) } else { pool.len() / (opts.batch * replicas) };
    if per_epoch == 0 {
        bail!("the train split has {} samples, fewer than batch {} × {replicas} devices", pool.len(), opts.batch);
    }
    // The schedule's length is the planned run (`--epochs`); an early stop (`max_iters`, the
    // time cap) ends it without shortening it, so that a resumed run continues the same curve.
    let total_iterations = opts.epochs * per_epoch;
    if opts.lr_schedule == LrSchedule::Cosine {
        settings.cosine_iterations = Some(total_iterations);
    }

    // From here on the folder is written: hold its lock (a second `train` on it is refused),
    // and check that nothing changed it since it was inspected above.
    std::fs::create_dir_all(&opts.out).with_context(|| format!("cannot create {}", opts.out.display()))?;
    let _lock = run_dir::RunLock::take(&opts.out)?;
    let now = run.inspect()?;
    let unchanged = now == existing || matches!((&existing, &now), (Existing::Fresh, Existing::Unborn));
    if !unchanged {
        bail!("{} changed while this run was starting (another process?); run the command again", opts.out.display());
    }
    let faults = &opts.faults;
    let latest = match (&existing, resume) {
        (_, true) => {
            run.clean_partials(faults)?;
            run.latest()?
        }
        (Existing::Run { .. } | Existing::Unborn, false) => {
            run.clear()?;
            None
        }
        _ => None,
    };
    let settings_path = opts.out.join(run_dir::SETTINGS);
    if resume {
        let text = std::fs::read_to_string(&settings_path).with_context(|| format!("cannot read {}", settings_path.display()))?;
        let recorded: RunSettings = serde_json::from_str(&text).with_context(|| format!("{} is corrupt", settings_path.display()))?;
        if let Some(d) = settings.first_difference(&recorded) {
            bail!("cannot resume {} with other settings: {d}", opts.out.display());
        }
    } else {
        // The config is stored as TOML (a JSON config is converted), written once, and last:
        // its presence marks a created run (`Existing::Unborn` before it).
        let text = match config_path.extension().and_then(|e| e.to_str()) {
            Some("json") => toml::to_string(&cfg).context("cannot write the config as TOML")?,
            _ => std::fs::read_to_string(&config_path).with_context(|| format!("cannot read {}", config_path.display()))?,
        };
        run_dir::replace_file_with(&settings_path, serde_json::to_string_pretty(&settings)?.as_bytes(), faults)?;
        run_dir::replace_file_with(&own_config, text.as_bytes(), faults)?;
    }
    // Seed the device's generator so that a run (and its resumption) is reproducible.
    device.seed(opts.seed);
    // Ids from key paths: the optimizer state saved with a checkpoint must find its
    // parameters again when a later process resumes the run.
    let mut net = state_dict::with_path_ids(N::build(&cfg.model, &device)?);
    let depth_weight = depth_weight(&cfg);
    let class_weights = match &cfg.model.occ_head {
        Some(h) => h.loss_class_weights(),
        None => None,
    };
    let mut optim = new_optimizer(opts);
    let mut state = RunState {
        epoch: 0,
        iteration: 0,
        ema_updates: 0,
        seed: opts.seed,
        ema_init_updates: opts.ema_init_updates,
        total_batch: opts.batch * replicas,
        devices: replicas,
        iterations_per_epoch: per_epoch,
    };
    let mut ema;
    let metrics_path = opts.out.join(run_dir::METRICS);
    let resume_dir = latest.as_ref().map(|(_, dir)| dir.clone());
    if let Some(dir) = &resume_dir {
        let state_path = dir.join(run_dir::STATE);
        state =
            serde_json::from_str(&std::fs::read_to_string(&state_path)?).with_context(|| format!("{} is corrupt", state_path.display()))?;
        let sd = StateDict::from_safetensors(&dir.join(run_dir::CHECKPOINT))?;
        net = state_dict::load(net, &sd, LoadMode::Strict, &device)?.0;
        optim = load_optimizer(optim, &dir.join(run_dir::OPTIMIZER))?;
        ema = StateDict::from_safetensors(&dir.join(run_dir::EMA))?;
        if !opts.quiet {
            crate::say!("resuming {} after epoch {} (iteration {})", opts.out.display(), state.epoch, state.iteration);
        }
    } else {
        if resume && !opts.quiet {
            crate::say!("{} has no finished epoch: starting from the beginning", opts.out.display());
        }
        if let Some(init) = &opts.init {
            let sd = crate::init::for_network(StateDict::from_file(init)?);
            let (n, report) = state_dict::load(net, &sd, LoadMode::MatchingOnly, &device)?;
            net = n;
            crate::say!("--init {}: {}", init.display(), report.summary());
            crate::say_text!("{}", crate::init::prefix_report(&report));
        } else if !opts.data.join("synth.json").is_file() && !opts.quiet {
            crate::warn_line!(
                "warning: training from random weights on {}; the paper's numbers start from ImageNet ResNet-50 \
                 and a BEVDet checkpoint: pass --init bevdet-r50-cbgs.pth (single frame) or bevdet-r50-4d-stereo-cbgs.pth (4D)",
                opts.data.display()
            );
        }
        // The authors' EMA is a copy of the model after `load_from`, before the first step.
        ema = state_dict::collect(&net);
    }
    // Lines past the last commit belong to an epoch that will be trained again.
    run_dir::truncate_metrics(&metrics_path, state.iteration, faults)?;

    // Replicas 1.. run in their own threads, one epoch plan at a time.
    let _distributed =
        (world > 1).then(|| DistributedContext::init(devices.clone(), DistributedConfig { all_reduce_op: ReduceOperation::Mean }));
    let mut workers = Vec::new();
    for (rank, dev) in devices.iter().enumerate().skip(1) {
        let (tx, rx) = std::sync::mpsc::channel::<EpochPlan>();
        let replica = net.clone().fork(dev).map(&mut MarkDistributed);
        let (dev, infos, popts, wopts, resume) = (dev.clone(), infos.clone(), popts.clone(), opts.clone(), resume_dir.clone());
        let handle = std::thread::spawn(move || -> Result<()> {
            let mut net = replica;
            let mut optim = new_optimizer(&wopts);
            if let Some(dir) = &resume {
                optim = load_optimizer(optim, &dir.join(run_dir::OPTIMIZER))?;
            }
            while let Ok(plan) = rx.recv() {
                net = run_epoch(
                    net,
                    &mut optim,
                    &dev,
                    &infos,
                    &popts,
                    &wopts,
                    &plan,
                    (rank, world),
                    &mut CpuReplicas::none(),
                    &mut |_, _| Ok(()),
                )?;
            }
            Ok(())
        });
        workers.push((tx, handle));
    }
    if world > 1 {
        net = net.map(&mut MarkDistributed);
    }
    // `count − 1` fresh networks with the trained net's parameter ids (key paths).
    let extra = (1..per_device).map(|_| Ok(state_dict::with_path_ids(N::build(&cfg.model, &device)?))).collect::<Result<Vec<N>>>()?;
    let mut cpu = CpuReplicas::from_replicas(extra);

    let mut metrics = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&metrics_path)
        .with_context(|| format!("cannot open {}", metrics_path.display()))?;
    let mut losses = Vec::new();
    let started = std::time::Instant::now();
    for epoch in state.epoch..opts.epochs {
        let mut rng = Rng::new(opts.seed ^ (epoch as u64 + 1).wrapping_mul(0x9E37));
        let mut order = pool.clone();
        for i in (1..order.len()).rev() {
            order.swap(i, (rng.next_u64() % (i as u64 + 1)) as usize);
        }
        let iterations = opts.max_iters.map_or(per_epoch, |m| per_epoch.min(m.saturating_sub(state.iteration)));
        let plan = EpochPlan {
            epoch,
            depth_weight,
            class_weights: class_weights.clone(),
            det: det.clone(),
            total_iterations,
            order,
            iterations,
            start_iteration: state.iteration,
        };
        for (tx, _) in &workers {
            tx.send(plan.clone()).map_err(|_| anyhow!("a training replica stopped"))?;
        }
        let own_bar = opts.progress.is_none();
        let bar = match &opts.progress {
            Some(outer) => outer.clone(),
            None if opts.quiet => indicatif::ProgressBar::hidden(),
            None => indicatif::ProgressBar::new(iterations as u64),
        };
        if own_bar {
            bar.set_style(
                indicatif::ProgressStyle::with_template("epoch {prefix} {bar:30} {pos}/{len} {msg} [{elapsed_precise}<{eta_precise}]")
                    .expect("template"),
            );
            bar.set_prefix(format!("{}/{}", epoch + 1, opts.epochs));
        }
        net = run_epoch(net, &mut optim, &device, &infos, &popts, opts, &plan, (0, world), &mut cpu, &mut |net, r| {
            state.iteration += 1;
            state.ema_updates += 1;
            ema_update(&mut ema, &state_dict::collect(net), ema_decay(state.ema_init_updates + state.ema_updates));
            losses.push(r.loss);
            let mut line = serde_json::json!({"epoch": epoch + 1, "iter": state.iteration, "loss": r.loss, "lr": r.lr, "grad_norm": r.grad_norm, "samples_per_s": r.samples_per_s, "total_batch": state.total_batch, "devices": state.devices, "iterations_per_epoch": state.iterations_per_epoch});
            if let Some([heatmap, bbox]) = r.loss_det {
                line["loss_heatmap"] = serde_json::json!(heatmap);
                line["loss_bbox"] = serde_json::json!(bbox);
            } else if r.loss_depth.is_some() {
                line["loss_occ"] = serde_json::json!(r.loss_occ);
            }
            if let Some(d) = r.loss_depth {
                line["loss_depth"] = serde_json::json!(d);
            }
            // One write per line, so that a kill tears at most the last line (dropped on
            // resumption, with every line past the last commit).
            let append = || format!("cannot write {}", metrics_path.display());
            faults.step("append to metrics.jsonl").with_context(append)?;
            metrics.write_all(format!("{line}\n").as_bytes()).with_context(append)?;
            if own_bar {
                bar.set_message(format!("loss {:.4} lr {:.2e} {:.2} samples/s", r.loss, r.lr, r.samples_per_s));
            }
            bar.inc(1);
            Ok(())
        })?;
        if own_bar {
            bar.finish();
        }
        state.epoch = epoch + 1;
        // The epoch is committed as a unit: all four files or none (see run_dir).
        // The epoch's metric lines reach the disk before the epoch is committed.
        let flush = || format!("cannot flush {}", metrics_path.display());
        faults.step("flush metrics.jsonl").with_context(flush)?;
        metrics.sync_all().with_context(flush)?;
        let checkpoint = state_dict::collect(&net).to_safetensors_bytes()?;
        let ema_bytes = ema.to_safetensors_bytes()?;
        let optimizer = optim.into_bytes().map_err(|e| anyhow!("cannot serialise the optimizer state: {e:?}"))?;
        let state_bytes = serde_json::to_string_pretty(&state)?;
        run.commit(
            state.epoch,
            &[
                (run_dir::CHECKPOINT, &checkpoint),
                (run_dir::EMA, &ema_bytes),
                (run_dir::OPTIMIZER, &optimizer[..]),
                (run_dir::STATE, state_bytes.as_bytes()),
            ],
            faults,
        )
        .with_context(|| format!("epoch {} was not saved; {} keeps the previous epoch", state.epoch, opts.out.display()))?;
        if opts.max_iters.is_some_and(|m| state.iteration >= m) || opts.max_seconds.is_some_and(|s| started.elapsed().as_secs_f64() >= s) {
            break;
        }
    }
    for (tx, handle) in workers {
        drop(tx);
        handle.join().map_err(|_| anyhow!("a training replica panicked"))??;
    }
    Ok(losses)
}
