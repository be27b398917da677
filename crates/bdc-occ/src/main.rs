//! The `bdc-occ` command.
use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use std::path::PathBuf;

#[derive(Parser)]
#[command(name = "bdc-occ", version, about = "BDC-Occ: binarized 3D occupancy — train, evaluate, reproduce, deploy")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// Where a model comes from: a training run, or a checkpoint with its config.
#[derive(clap::Args)]
struct ModelArgs {
    /// A training run (its config and EMA weights).
    #[arg(long, conflicts_with_all = ["checkpoint"])]
    run: Option<PathBuf>,
    /// A checkpoint: our safetensors or the authors' `.pth`.
    #[arg(long, requires = "config")]
    checkpoint: Option<PathBuf>,
    #[arg(long)]
    config: Option<PathBuf>,
}

#[derive(Subcommand)]
enum Command {
    /// Check our modules against golden fixtures made by the authors' PyTorch code: for every
    /// NAME.json + NAME.pth, build the module from the JSON, load the weights, run it and compare
    /// outputs (and, for gradient fixtures, every gradient and the BN running stats).
    /// Exit status 1 if any fixture fails.
    CheckFixtures {
        /// Fixture folders (or single fixture files).
        #[arg(required = true)]
        dirs: Vec<PathBuf>,
        /// Run them through the bit-packed engine (every ISA path this CPU has) instead of
        /// the training graph.
        #[arg(long)]
        engine: bool,
    },
    /// Print the state-dict keys (and shapes) that a module description expects, in the order
    /// the authors' code declares them. Takes a fixture-style JSON (`family`, `kind`, `args`).
    Keys {
        /// A JSON file describing one module.
        description: PathBuf,
    },
    /// Params and OPs of a network config per part, in the paper's convention (mmcv: float
    /// modules only, binary convs and loose parameters not counted — this reproduces Table 1)
    /// and the true one (float + binary MACs/64, float + binary params/32).
    Cost {
        /// A network config, e.g. configs/bdc-t.toml.
        #[arg(long)]
        config: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Load a checkpoint (mmcv `.pth` with meta/optimizer, EMA `.pth`, plain state dict, or our
    /// safetensors) into a config's network and report what was loaded. Strict by default: a
    /// missing, unexpected or mis-shaped key is an error naming the key (and both shapes).
    Load {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        checkpoint: PathBuf,
        /// Load only the keys whose names and shapes match, and list what was skipped.
        #[arg(long)]
        matching_only: bool,
    },
    /// Write a procedural driving world in the nuScenes + Occ3D layout (tables, six camera
    /// JPEGs and a lidar sweep per sample, gts/<scene>/<token>/labels.npz, splits.json).
    Synth {
        /// Output folder (the dataset root).
        #[arg(long)]
        out: PathBuf,
        /// `tiny`: small, coarse (400×225 images, 40×40×16 voxels); `occ3d`: full geometry.
        #[arg(long, default_value = "tiny")]
        preset: String,
        #[arg(long, default_value_t = 4)]
        scenes: usize,
        #[arg(long, default_value_t = 8)]
        samples_per_scene: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Print what the dataset reader sees (per sample: the six cameras with image path,
    /// intrinsics, sensor→ego and ego→global, and the labels path) as JSON.
    DataInfo {
        /// Dataset root (nuScenes layout).
        #[arg(long)]
        data: PathBuf,
        /// Table version folder; detected when there is only one.
        #[arg(long)]
        version: Option<String>,
        /// train, val, mini_train or mini_val; all scenes when absent.
        #[arg(long)]
        split: Option<String>,
        /// A JSON file `{"train": [scene names], "val": [...]}`; default `<data>/splits.json`,
        /// else the official nuScenes split.
        #[arg(long)]
        split_file: Option<PathBuf>,
    },
    /// Train a config on a dataset (spec §3.5): masked cross-entropy, AdamW, warm-up, gradient
    /// clipping, EMA; a checkpoint each epoch (atomic), `--resume` continues a killed run.
    Train {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        data: PathBuf,
        /// Run folder: checkpoint.safetensors, ema.safetensors, optimizer.bin, state.json,
        /// config.toml, metrics.jsonl.
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 24)]
        epochs: usize,
        #[arg(long, default_value_t = 4)]
        batch: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Load the matching keys of a checkpoint first (e.g. a FlashOcc or BEVDet `.pth`).
        #[arg(long)]
        init: Option<PathBuf>,
        /// Continue the run in --out from its last checkpoint.
        #[arg(long)]
        resume: bool,
        #[arg(long, default_value_t = 1e-4)]
        lr: f64,
        #[arg(long, default_value_t = 1e-2)]
        weight_decay: f64,
        /// Linear warm-up iterations (from 1e-3 of --lr).
        #[arg(long, default_value_t = 200)]
        warmup_iters: usize,
        /// `cpu` (burn's flex backend), or CUDA GPUs: `cuda`, `cuda:0,1` or `0,1`. Several
        /// GPUs train data-parallel (burn's all-reduce over NCCL), --batch samples each.
        /// CUDA needs a binary built with `--features cuda`.
        #[arg(long, default_value = "cpu")]
        devices: bdc_occ::devices::DeviceChoice,
        /// Image-loading threads.
        #[arg(long, default_value_t = 2)]
        workers: usize,
    },
    /// The Occ3D mIoU of a model over a split (spec §4), per class, as the paper's table.
    Eval {
        #[command(flatten)]
        model: ModelArgs,
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value = "val")]
        split: String,
        /// Write the per-class IoU and mIoU as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Save `<token>/pred.npz` (semantics uint8 (X, Y, Z)) under this folder.
        #[arg(long)]
        save_predictions: Option<PathBuf>,
        /// With --run: use the raw weights instead of the EMA.
        #[arg(long)]
        no_ema: bool,
    },
    /// PNG renders in the paper's class colours: per sample a BEV map (ground truth beside
    /// prediction, over the six cameras) and an oblique 3-D voxel view; and the training curve.
    Viz {
        #[arg(long)]
        data: PathBuf,
        /// Folder of `<token>/pred.npz` (from `eval --save-predictions`).
        #[arg(long)]
        predictions: PathBuf,
        #[arg(long, default_value = "val")]
        split: String,
        /// A training run whose loss curve to plot.
        #[arg(long)]
        run: Option<PathBuf>,
        #[arg(long, default_value = "renders")]
        out: PathBuf,
        /// At most this many samples.
        #[arg(long, default_value_t = 8)]
        limit: usize,
    },
    /// Lower a trained model into the engine's deploy file (versioned, aligned, checksummed;
    /// binary weights as bits, BN folded): from a run (EMA weights) or a checkpoint (our
    /// safetensors or the authors' `.pth`) with its config.
    Export {
        #[command(flatten)]
        model: ModelArgs,
        #[arg(long, default_value = "model.bdc")]
        out: PathBuf,
    },
    /// Run a deploy file over a dataset in the bit-packed engine: predictions as `eval` writes
    /// them, mIoU when labels exist, per-sample latency.
    Infer {
        #[arg(long)]
        model: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value = "val")]
        split: String,
        /// Write `<token>/pred.npz` here.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Force an instruction set: scalar, avx2 or avx512 (default: the best this CPU has,
        /// or BDC_ENGINE_ISA).
        #[arg(long)]
        isa: Option<String>,
        /// Also write the per-class IoU and mIoU as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The engine against the training graph's eval forward on a trained model, over a split,
    /// on every ISA path: argmax agreement, mIoU of both, largest logit difference.
    CheckEngine {
        #[command(flatten)]
        model: ModelArgs,
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value = "val")]
        split: String,
        #[arg(long)]
        json: bool,
    },
    /// The engine against float baselines, side by side in this run (same shapes, same
    /// threads): the standard binary layer per ISA against a float conv in our float path and
    /// in ONNX Runtime (`--ort`, via scripts/bench_ort.py), and ResNet-50 layers.
    Bench {
        /// Print the records as JSON instead of a table.
        #[arg(long)]
        json: bool,
        /// Also time ONNX Runtime (needs `pip install onnxruntime onnx`).
        #[arg(long)]
        ort: bool,
        /// Thread counts to run.
        #[arg(long, value_delimiter = ',', default_value = "1,2")]
        threads: Vec<usize>,
        /// Minimum seconds per timing.
        #[arg(long, default_value_t = 0.5)]
        min_seconds: f64,
        /// Also the full-size comparisons (a BDC unit per BEV size, BEV encoder + head, the
        /// whole BDC-T network with peak memory, the deploy file size), at the last --threads.
        #[arg(long)]
        full: bool,
        /// Folder of the configs for --full.
        #[arg(long, default_value = "configs")]
        configs: PathBuf,
    },
    /// (internal) One full-size forward for `bench --full`'s peak-memory reading.
    #[command(hide = true)]
    BenchPeak { what: String, arg: PathBuf },
    /// Synthesize a tiny world, train a small BDC-T on it, evaluate on held-out scenes, render;
    /// ends with `mIoU: NN.NN`. Lays out DIR/data, DIR/run, DIR/eval.json, DIR/predictions,
    /// DIR/renders.
    Demo {
        #[arg(long, default_value = "demo")]
        out: PathBuf,
        /// Training time budget in seconds (whole epochs; checked at each epoch's end).
        #[arg(long, default_value_t = 420.0)]
        train_seconds: f64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
}

fn main() {
    // Errors are reported as a message with its causes, never as a panic or a backtrace.
    if let Err(e) = run() {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

/// `--run RUN` (its config and, with `ema`, its EMA weights) or `--checkpoint F --config C`.
fn model_source(m: ModelArgs, ema: bool) -> Result<bdc_occ::eval::ModelSource> {
    match (m.run, m.checkpoint, m.config) {
        (Some(r), _, _) => Ok(bdc_occ::eval::ModelSource::run(&r, ema)),
        (None, Some(checkpoint), Some(config)) => Ok(bdc_occ::eval::ModelSource { config, checkpoint }),
        _ => anyhow::bail!("give --run RUN, or --checkpoint F with --config C"),
    }
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::CheckFixtures { dirs, engine } => {
            let runner = if engine { bdc_occ::fixtures::Runner::Engine } else { bdc_occ::fixtures::Runner::TrainingGraph };
            let (_, failed, _) = bdc_occ::fixtures::check_all_with(&dirs, runner, &mut std::io::stdout())?;
            if failed > 0 {
                std::process::exit(1);
            }
        }
        Command::Keys { description } => {
            let text = std::fs::read_to_string(&description)
                .with_context(|| format!("cannot read {}", description.display()))?;
            let json: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{} is not valid JSON", description.display()))?;
            let spec = bdc_nn::spec::ModuleSpec::from_json(&json)?;
            let module = bdc_nn::spec::DescribedModule::build(&spec, &bdc_nn::burn::tensor::Device::flex())?;
            for (key, shape) in module.keys() {
                println!("{key} {shape:?}");
            }
        }
        Command::Cost { config, json } => {
            let cfg = bdc_nn::net::NetConfig::from_file(&config)?;
            let report = bdc_occ::cost::report(&cfg)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&report.to_json())?);
            } else {
                print!("{}", report.table());
            }
        }
        Command::Load { config, checkpoint, matching_only } => {
            let cfg = bdc_nn::net::NetConfig::from_file(&config)?;
            let device = bdc_nn::burn::tensor::Device::flex();
            let net = bdc_nn::net::BevDetOcc::new(&cfg.model, &device)?;
            let sd = bdc_nn::state_dict::StateDict::from_file(&checkpoint)?;
            let mode = if matching_only { bdc_nn::state_dict::LoadMode::MatchingOnly } else { bdc_nn::state_dict::LoadMode::Strict };
            let (_, report) = bdc_nn::state_dict::load(net, &sd, mode, &device)
                .with_context(|| format!("loading {} into {}", checkpoint.display(), config.display()))?;
            println!("{}: {}", checkpoint.display(), report.summary());
            for (k, s) in &report.missing {
                println!("  missing    {k} {s:?}");
            }
            for (k, found, expected) in &report.mismatched {
                println!("  mismatched {k}: checkpoint {found:?}, model {expected:?}");
            }
            for k in &report.unexpected {
                println!("  unexpected {k}");
            }
        }
        Command::Synth { out, preset, scenes, samples_per_scene, seed } => {
            let preset = bdc_data::synth::Preset::parse(&preset)
                .ok_or_else(|| anyhow::anyhow!("unknown preset `{preset}` (tiny or occ3d)"))?;
            if scenes == 0 || samples_per_scene == 0 {
                anyhow::bail!("--scenes and --samples-per-scene must be at least 1");
            }
            let opts = bdc_data::synth::SynthOptions { preset, scenes, samples_per_scene, seed, val_fraction: 0.25 };
            let bar = indicatif::ProgressBar::new((scenes * samples_per_scene) as u64);
            bar.set_style(
                indicatif::ProgressStyle::with_template("synth {bar:40} {pos}/{len} samples [{elapsed_precise}<{eta_precise}]")
                    .expect("valid template"),
            );
            let t0 = std::time::Instant::now();
            bdc_data::synth::synthesize(&out, &opts, &|done, _| bar.set_position(done as u64))?;
            bar.finish();
            let n = scenes * samples_per_scene;
            println!(
                "wrote {n} samples ({scenes} scenes) to {} in {:.1} s ({:.2} s/sample)",
                out.display(),
                t0.elapsed().as_secs_f64(),
                t0.elapsed().as_secs_f64() / n as f64
            );
        }
        Command::DataInfo { data, version, split, split_file } => {
            let version = match version {
                Some(v) => v,
                None => bdc_data::nuscenes::NuScenes::detect_version(&data)?,
            };
            let ns = bdc_data::nuscenes::NuScenes::open(&data, &version)?;
            let tokens = match split {
                Some(s) => ns.split_samples(&s, split_file.as_deref())?,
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
            println!("{}", serde_json::to_string_pretty(&out)?);
        }
        Command::Train { config, data, out, epochs, batch, seed, init, resume, lr, weight_decay, warmup_iters, devices, workers } => {
            let mut o = bdc_occ::train::TrainOptions::new(config, data, out);
            o.epochs = epochs;
            o.batch = batch.max(1);
            o.seed = seed;
            o.init = init;
            o.resume = resume;
            o.lr = lr;
            o.weight_decay = weight_decay;
            o.warmup_iters = warmup_iters;
            o.devices = devices;
            o.workers = workers.max(1);
            let losses = bdc_occ::train::train(&o)?;
            if let (Some(first), Some(last)) = (losses.first(), losses.last()) {
                println!("trained {} iterations: loss {first:.4} -> {last:.4}; run in {}", losses.len(), o.out.display());
            }
        }
        Command::Eval { model, data, split, json, save_predictions, no_ema } => {
            let src = model_source(model, !no_ema)?;
            let r = bdc_occ::eval::evaluate(&src, &data, &split, save_predictions.as_deref())?;
            print!("{}", r.table());
            if let Some(p) = json {
                std::fs::write(&p, serde_json::to_string_pretty(&r.to_json())?).with_context(|| format!("cannot write {}", p.display()))?;
            }
        }
        Command::Viz { data, predictions, split, run, out, limit } => {
            let n = bdc_occ::render::viz(&data, &predictions, &split, run.as_deref(), &out, limit)?;
            println!("rendered {n} sample(s) into {}", out.display());
        }
        Command::Export { model, out } => {
            let src = model_source(model, true)?;
            let r = bdc_occ::deploy::export(&src, &out)?;
            println!(
                "wrote {} ({:.1} MiB; the checkpoint {} is {:.1} MiB, {:.2}×)",
                out.display(),
                r.bytes as f64 / 1048576.0,
                src.checkpoint.display(),
                r.checkpoint_bytes as f64 / 1048576.0,
                r.checkpoint_bytes as f64 / r.bytes as f64
            );
        }
        Command::Infer { model, data, split, out, threads, isa, json } => {
            let isa = match isa {
                Some(s) => bdc_engine::Isa::parse(&s).ok_or_else(|| anyhow::anyhow!("--isa {s}: expected scalar, avx2 or avx512"))?,
                None => bdc_engine::Isa::current(),
            };
            let isa = bdc_engine::Isa::clamp(isa);
            let mut pool = rayon::ThreadPoolBuilder::new();
            if let Some(t) = threads {
                pool = pool.num_threads(t.max(1));
            }
            let r = pool.build()?.install(|| bdc_occ::deploy::infer(&model, &data, &split, out.as_deref(), isa, false))?;
            let mut l = r.latencies.clone();
            l.sort_by(f64::total_cmp);
            println!(
                "{} sample(s) on {} with {} thread(s): latency median {:.1} ms, mean {:.1} ms",
                l.len(),
                r.isa,
                threads.unwrap_or_else(rayon::current_num_threads),
                1e3 * l[l.len() / 2],
                1e3 * l.iter().sum::<f64>() / l.len() as f64
            );
            if let Some(e) = &r.eval {
                print!("{}", e.table());
                if let Some(p) = json {
                    std::fs::write(&p, serde_json::to_string_pretty(&e.to_json())?).with_context(|| format!("cannot write {}", p.display()))?;
                }
            } else {
                println!("no labels: mIoU not computed");
            }
        }
        Command::CheckEngine { model, data, split, json } => {
            let src = model_source(model, true)?;
            let a = bdc_occ::deploy::agreement(&src, &data, &split)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&a)?);
            } else {
                println!("{} sample(s); training graph mIoU {:.2}", a.samples, a.miou_graph);
                for p in &a.paths {
                    println!(
                        "{:<7} argmax equal {:.4}%  mIoU {:.2} (Δ {:+.3})  max |Δlogit| {:.2e}  identical to scalar: {}",
                        p.isa,
                        100.0 * p.argmax_equal,
                        p.miou_engine,
                        p.miou_engine - a.miou_graph,
                        p.max_abs_logit_diff,
                        p.identical_to_scalar
                    );
                }
            }
        }
        Command::BenchPeak { what, arg } => println!("{:.1}", bdc_occ::bench::peak(&what, &arg)?),
        Command::Bench { json, ort, threads, min_seconds, full, configs } => {
            let mut records = bdc_occ::bench::run(&bdc_occ::bench::BenchOptions { threads: threads.clone(), ort, min_seconds })?;
            if full {
                let t = *threads.last().unwrap_or(&2);
                let work = std::env::temp_dir().join(format!("bdc-bench-{}", std::process::id()));
                records.extend(bdc_occ::bench::run_full(&configs, t, min_seconds, &work)?);
                let _ = std::fs::remove_dir_all(&work);
            }
            if json {
                println!("{}", serde_json::to_string_pretty(&records)?);
            } else {
                print!("{}", bdc_occ::bench::table(&records));
            }
        }
        Command::Demo { out, train_seconds, seed } => {
            bdc_occ::demo::demo(&bdc_occ::demo::DemoOptions { out, train_seconds, seed })?;
        }
    }
    Ok(())
}
