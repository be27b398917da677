//! Training: the loss goes down, a resumed run equals an uninterrupted one (also after a
//! failure at every step of an epoch's commit), the run folder is never overwritten unasked,
//! the metric of `eval` is the Occ3D metric on the saved predictions, and a corrupt checkpoint
//! is refused.
#[path = "../../../test-support/float_twin.rs"]
mod float_twin;
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use bdc_occ::eval::{evaluate, ModelSource};
use bdc_occ::run_dir::Faults;
use bdc_occ::train::{train, TrainOptions};
use scratch::{scratch, shared_scratch};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn tmp(name: &str) -> scratch::Scratch {
    scratch(name)
}

/// Two scenes of two samples: one train scene (one batch of 2), one val scene.
fn world() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = shared_scratch("world");
        synthesize(
            &d,
            &SynthOptions { preset: Preset::Tiny, scenes: 2, samples_per_scene: 2, seed: 5, val_fraction: 0.5, test_fraction: 0.0 },
            &|_, _| {},
        )
        .unwrap();
        d
    })
}

/// Weight init draws from the device's generator: runs in one process take turns.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn options(out: &Path) -> TrainOptions {
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t.toml");
    let mut o = TrainOptions::new(config, world().to_path_buf(), out.to_path_buf());
    o.batch = 2;
    o.lr = 2e-3;
    o.warmup_iters = 0;
    o.quiet = true;
    o.workers = 1;
    o
}

#[test]
fn a_few_steps_lower_the_loss() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = tmp("steps");
    let mut o = options(&out);
    o.epochs = 3;
    let losses = train(&o).unwrap();
    assert_eq!(losses.len(), 3);
    assert!(losses[2] < losses[0], "loss did not go down: {losses:?}");
    for f in [
        "epoch_0003/checkpoint.safetensors",
        "epoch_0003/ema.safetensors",
        "epoch_0003/optimizer.bin",
        "epoch_0003/state.json",
        "config.toml",
        "run.json",
        "metrics.jsonl",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // Only the last epoch is kept.
    assert!(!out.join("epoch_0002").exists() && !out.join("epoch_0001").exists());
    assert_eq!(std::fs::read_to_string(out.join("metrics.jsonl")).unwrap().lines().count(), 3);
}

#[test]
fn resume_equals_an_uninterrupted_run() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (a, b) = (tmp("straight"), tmp("resumed"));
    let mut o = options(&a);
    o.epochs = 2;
    let straight = train(&o).unwrap();
    let mut o = options(&b);
    o.epochs = 1;
    let first = train(&o).unwrap();
    o.epochs = 2;
    o.resume = true;
    let second = train(&o).unwrap();
    assert_eq!(first.len() + second.len(), straight.len());
    for (x, y) in straight.iter().zip(first.iter().chain(&second)) {
        assert!((x - y).abs() < 1e-5, "losses differ: {straight:?} vs {first:?} + {second:?}");
    }
    assert_same_weights(&a, &b);
}

/// The raw and EMA weights of two runs' last epochs are bit-identical.
fn assert_same_weights(a: &Path, b: &Path) {
    for ema in [false, true] {
        let wa = bdc_nn::state_dict::StateDict::from_safetensors(&ModelSource::run(a, ema).unwrap().checkpoint).unwrap();
        let wb = bdc_nn::state_dict::StateDict::from_safetensors(&ModelSource::run(b, ema).unwrap().checkpoint).unwrap();
        assert_eq!(wa.entries.len(), wb.entries.len());
        for (k, ea) in &wa.entries {
            let eb = wb.get(k).unwrap();
            assert!(ea.values == eb.values, "{k} (ema: {ema}) differs between {} and {}", a.display(), b.display());
        }
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.path().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

fn metric_iterations(run: &Path) -> Vec<u64> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["iter"].as_u64().unwrap())
        .collect()
}

/// A failure at each filesystem step of a resumption in turn (the metric appends and their
/// flush, the commit's every step, a rename whose folder flush then fails: what a kill or a
/// full disk at that point leaves) followed by `--resume` ends with the weights of an
/// uninterrupted run, and the metric log holds every iteration once.
#[test]
fn a_failure_at_every_step_then_resume_equals_an_uninterrupted_run() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let straight = tmp("faults-straight");
    let mut o = options(&straight);
    o.epochs = 2;
    train(&o).unwrap();
    let base = tmp("faults-base");
    let mut o = options(&base);
    o.epochs = 1;
    train(&o).unwrap();
    let mut step = 0;
    loop {
        let run = tmp(&format!("faults-{step}"));
        copy_dir(&base, &run);
        let mut o = options(&run);
        o.epochs = 2;
        o.resume = true;
        o.config = None;
        o.faults = Faults::at(step);
        let Err(e) = train(&o) else {
            // Past the last step: the resumption went through untouched.
            break;
        };
        let msg = format!("{e:#}");
        assert!(msg.contains(&format!("injected fault at step {step}")), "step {step}: {msg}");
        // The folder holds the previous epoch or the new one, complete either way.
        let committed = bdc_occ::run_dir::RunDir::new(&run).latest().unwrap().unwrap().0;
        assert!(committed == 1 || committed == 2, "step {step}: epoch {committed}");
        o.faults = Faults::none();
        train(&o).unwrap();
        assert_same_weights(&straight, &run);
        assert_eq!(metric_iterations(&run), vec![1, 2], "step {step}: the metric log repeats or misses iterations");
        step += 1;
    }
    // One metric append per iteration (one here), its flush, and the commit's 20 steps: the
    // epoch folder, three steps for each of the four files and the manifest, the folder's
    // flush, the rename, the run folder's flush, the removal of the previous epoch.
    assert_eq!(step, 1 + 1 + 20, "the steps exercised");
}

/// A failure at each step of a run's creation and first epoch (`run.json` and `config.toml`
/// written, renamed, their folder flushed; the first commit), then the same command again, or
/// `--resume` with the config, ends with the weights of an uninterrupted run: a kill at any
/// instant leaves a folder that continues (one holding only `run.tmp` was once refused).
#[test]
fn a_failure_at_every_step_of_a_new_run_leaves_a_folder_that_continues() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let straight = tmp("create-straight");
    let mut o = options(&straight);
    o.epochs = 1;
    let counted = Faults::counting();
    o.faults = counted.clone();
    train(&o).unwrap();
    let steps = counted.steps();
    // run.json and config.toml: 5 steps each (create, the rest, flush, rename, folder flush),
    // one metric append and its flush, a first commit without a previous epoch (19 steps).
    assert_eq!(steps.len(), 5 + 5 + 1 + 1 + 19, "{steps:?}");
    assert_eq!(steps[0], "create run.tmp");
    for (step, name) in steps.iter().enumerate() {
        let run = tmp(&format!("create-{step}"));
        let mut o = options(&run);
        o.epochs = 1;
        o.faults = Faults::at(step);
        let e = train(&o).unwrap_err();
        assert!(format!("{e:#}").contains(&format!("injected fault at step {step}")), "{}: {e:#}", name);
        o.faults = Faults::none();
        // Alternately the same command and a resumption with the config (what `demo` and
        // `ablate` run).
        o.resume = step % 2 == 1 && run.join("config.toml").is_file();
        if let Err(e) = train(&o) {
            // Without --resume a created run is refused, as any existing run is.
            assert!(format!("{e:#}").contains("--resume"), "after a fault at {}: {e:#}", name);
            o.resume = true;
            train(&o).unwrap_or_else(|e| panic!("after a fault at {}: {e:#}", name));
        }
        assert_same_weights(&straight, &run);
        assert_eq!(metric_iterations(&run), vec![1], "after a fault at {}", name);
    }
}

/// Two `train` processes on one run folder: the second is refused while the first holds the
/// folder's lock; a lock file left by a process that died is taken over.
#[test]
fn a_second_train_on_one_folder_is_refused_and_a_dead_holders_lock_is_taken_over() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let run = tmp("locked");
    std::fs::create_dir_all(&run).unwrap();
    let held = bdc_occ::run_dir::RunLock::take(&run).unwrap();
    let mut o = options(&run);
    o.epochs = 1;
    let e = format!("{:#}", train(&o).unwrap_err());
    assert!(e.contains("in use by another bdc-occ process") && e.contains(&format!("pid {}", std::process::id())), "{e}");
    drop(held);
    // A dead holder: its lock file stays, with its PID, but no process holds the lock.
    std::fs::write(run.join("lock"), "999999999").unwrap();
    train(&o).unwrap();
    assert_eq!(metric_iterations(&run), vec![1]);
    // A second process on the same folder while this one holds it.
    let held = bdc_occ::run_dir::RunLock::take(&run).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_bdc-occ"))
        .args(["train", "--resume", "--epochs", "2", "--batch", "2", "--data"])
        .arg(world())
        .arg("--out")
        .arg(&run)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.code() == Some(1) && err.contains("in use by another bdc-occ process"), "{err}");
    drop(held);
    assert_eq!(metric_iterations(&run), vec![1], "the refused process wrote metric lines");
}

/// A write failure on standard output or standard error (a full disk: `/dev/full`) ends
/// `train` with a clear error and exit status 1, not an abort, and the run keeps its last
/// committed epoch, from which `--resume` continues exactly.
#[test]
fn a_full_console_ends_train_with_an_error_and_keeps_the_last_epoch() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    if !Path::new("/dev/full").exists() {
        eprintln!("skipped: this system has no /dev/full to fail console writes");
        return;
    }
    let straight = tmp("console-straight");
    let mut o = options(&straight);
    o.epochs = 2;
    train(&o).unwrap();
    let run = tmp("console");
    let mut o = options(&run);
    o.epochs = 1;
    train(&o).unwrap();
    let full = || std::fs::OpenOptions::new().write(true).open("/dev/full").unwrap();
    for (stdout_full, name) in [(true, "standard output"), (false, "standard error")] {
        let mut c = std::process::Command::new(env!("CARGO_BIN_EXE_bdc-occ"));
        c.args(["train", "--resume", "--epochs", "2", "--batch", "2", "--lr", "2e-3", "--warmup-iters", "0", "--workers", "1", "--data"])
            .arg(world())
            .arg("--out")
            .arg(&run);
        let out = if stdout_full {
            c.stdout(full()).output().unwrap()
        } else {
            // Standard error full too: the error message itself cannot be written, and the
            // process still ends with status 1 rather than an abort.
            c.stdout(full()).stderr(full()).output().unwrap()
        };
        assert_eq!(out.status.code(), Some(1), "{name}: {:?} {}", out.status, String::from_utf8_lossy(&out.stderr));
        if stdout_full {
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(err.contains("cannot write to standard output"), "{err}");
        }
        assert_eq!(bdc_occ::run_dir::RunDir::new(&run).latest().unwrap().unwrap().0, 1, "{name}");
    }
    let mut o = options(&run);
    o.epochs = 2;
    o.resume = true;
    o.config = None;
    train(&o).unwrap();
    assert_same_weights(&straight, &run);
}

/// The run folder is written only as asked: an existing run needs --resume or --overwrite, a
/// resumption keeps the run's config (also when given that very file), other settings or
/// another config are refused, and a folder holding anything else is never touched.
#[test]
fn run_folders_are_never_overwritten_unasked() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = tmp("guard");
    let mut o = options(&out);
    o.epochs = 1;
    train(&o).unwrap();
    let config_bytes = std::fs::read(out.join("config.toml")).unwrap();
    let checkpoint = ModelSource::run(&out, false).unwrap().checkpoint;
    let weights = std::fs::read(&checkpoint).unwrap();
    // Again without --resume: refused, nothing changed.
    let err = format!("{:#}", train(&o).unwrap_err());
    assert!(err.contains("--resume") && err.contains("--overwrite"), "{err}");
    assert_eq!(std::fs::read(&checkpoint).unwrap(), weights);
    // --resume with the run's own config file: the config is not rewritten (it was once
    // truncated by copying it onto itself).
    let mut r = options(&out);
    r.config = Some(out.join("config.toml"));
    r.resume = true;
    r.epochs = 2;
    train(&r).unwrap();
    assert_eq!(std::fs::read(out.join("config.toml")).unwrap(), config_bytes);
    assert_eq!(metric_iterations(&out), vec![1, 2]);
    // Other settings or another config: refused.
    r.epochs = 3;
    r.batch = 1;
    let err = format!("{:#}", train(&r).unwrap_err());
    assert!(err.contains("--batch 1"), "{err}");
    r.batch = 2;
    let other = tmp("guard.other.toml");
    std::fs::write(&other, String::from_utf8(config_bytes.clone()).unwrap().replace("out_dim = 32", "out_dim = 24")).unwrap();
    r.config = Some(other.to_path_buf());
    let err = format!("{:#}", train(&r).unwrap_err());
    assert!(err.contains("differs from the run's own"), "{err}");
    // --resume where there is no run.
    let empty = tmp("guard-empty");
    let mut e = options(&empty);
    e.resume = true;
    assert!(format!("{:#}", train(&e).unwrap_err()).contains("holds no run"));
    // --overwrite replaces the run, but never deletes its own inputs.
    let mut w = options(&out);
    w.overwrite = true;
    w.config = Some(out.join("config.toml"));
    let err = format!("{:#}", train(&w).unwrap_err());
    assert!(err.contains("would delete"), "{err}");
    w.config = options(&out).config;
    w.epochs = 1;
    train(&w).unwrap();
    assert_eq!(metric_iterations(&out), vec![1]);
    // A committed epoch that lost a file (state.json, say) is refused by --resume and by eval,
    // naming the file, instead of restarting or mixing epochs.
    let state = ModelSource::run(&out, false).unwrap().checkpoint.with_file_name("state.json");
    std::fs::remove_file(&state).unwrap();
    let mut again = options(&out);
    again.resume = true;
    again.epochs = 2;
    let err = format!("{:#}", train(&again).unwrap_err());
    assert!(err.contains("state.json") && err.contains("damaged"), "{err}");
    assert!(format!("{:#}", ModelSource::run(&out, true).err().unwrap()).contains("state.json"));
    // A folder with other files is refused, even with --overwrite.
    let foreign = tmp("guard-foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    std::fs::write(foreign.join("notes.txt"), "mine").unwrap();
    let mut f = options(&foreign);
    f.overwrite = true;
    let err = format!("{:#}", train(&f).unwrap_err());
    assert!(err.contains("not a bdc-occ run") && err.contains("notes.txt"), "{err}");
    assert_eq!(std::fs::read_to_string(foreign.join("notes.txt")).unwrap(), "mine");
}

#[test]
fn eval_metric_matches_the_saved_predictions_and_corrupt_checkpoints_are_refused() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = tmp("eval");
    let mut o = options(&out);
    o.epochs = 1;
    train(&o).unwrap();
    let preds = out.join("pred");
    let r = evaluate(&ModelSource::run(&out, true).unwrap(), world(), "val", Some(&preds)).unwrap();
    assert_eq!(r.samples, 2);
    // Recompute the metric independently from the files written.
    let ns = bdc_data::nuscenes::NuScenes::open(world(), "v1.0-synth").unwrap();
    let mut hist = [[0u64; 18]; 18];
    for t in ns.split_samples("val", None).unwrap() {
        let gt = bdc_data::occ3d::Occ3dLabels::load(&ns.sample_info(&t).unwrap().labels, None).unwrap();
        let p = bdc_data::occ3d::Occ3dLabels::load(&preds.join(&t).join("pred.npz"), None).unwrap();
        for i in 0..gt.semantics.len() {
            if gt.mask_camera[i] == 1 {
                hist[gt.semantics[i] as usize][p.semantics[i] as usize] += 1;
            }
        }
    }
    assert_eq!(hist, r.confusion.hist);
    // The renders of those predictions.
    let renders = out.join("renders");
    let n = bdc_occ::render::viz(world(), &preds, "val", Some(&out), &renders, 8).unwrap();
    assert_eq!(n, 2);
    let pngs = std::fs::read_dir(&renders).unwrap().filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "png")).count();
    assert_eq!(pngs, 2 * 2 + 1, "BEV + 3-D per sample, and the training curve");
    // A corrupt checkpoint is refused with a clear error.
    let ckpt = ModelSource::run(&out, false).unwrap().checkpoint;
    let mut bytes = std::fs::read(&ckpt).unwrap();
    bytes.truncate(bytes.len() / 3);
    std::fs::write(&ckpt, bytes).unwrap();
    let err = ModelSource::run(&out, false).err().unwrap();
    assert!(format!("{err:#}").contains("checkpoint.safetensors"), "{err:#}");
    // Read directly, past the manifest, the file is refused by its own reader too.
    let err = evaluate(&ModelSource { config: out.join("config.toml"), checkpoint: ckpt.clone() }, world(), "val", None).err().unwrap();
    assert!(format!("{err:#}").contains("checkpoint.safetensors"), "{err:#}");
}

#[test]
fn devices_parse_and_cuda_needs_the_feature() {
    use bdc_occ::devices::DeviceChoice;
    assert_eq!("cpu".parse::<DeviceChoice>().unwrap(), DeviceChoice::Cpu);
    assert_eq!("cuda".parse::<DeviceChoice>().unwrap(), DeviceChoice::Cuda(vec![0]));
    assert_eq!("cuda:0,2".parse::<DeviceChoice>().unwrap(), DeviceChoice::Cuda(vec![0, 2]));
    assert_eq!("1, 3".parse::<DeviceChoice>().unwrap(), DeviceChoice::Cuda(vec![1, 3]));
    assert!("0,0".parse::<DeviceChoice>().unwrap_err().to_string().contains("twice"));
    assert!("gpu".parse::<DeviceChoice>().is_err());
    assert_eq!(DeviceChoice::Cuda(vec![0, 1]).to_string(), "cuda:0,1");
    assert_eq!(DeviceChoice::Cpu.devices().unwrap().len(), 1);
    assert_eq!("cpu:2".parse::<DeviceChoice>().unwrap(), DeviceChoice::CpuReplicas(2));
    assert_eq!("cpu:1".parse::<DeviceChoice>().unwrap(), DeviceChoice::Cpu);
    assert_eq!(DeviceChoice::CpuReplicas(3).to_string(), "cpu:3");
    assert_eq!(DeviceChoice::CpuReplicas(3).devices().unwrap().len(), 1, "one CPU device, three replicas");
    assert_eq!(DeviceChoice::CpuReplicas(3).replicas_per_device(), 3);
    for bad in ["cpu:0", "cpu:two", "cpu:", "cpu:100000"] {
        assert!(bad.parse::<DeviceChoice>().is_err(), "{bad} was accepted");
    }
    #[cfg(not(feature = "cuda"))]
    {
        let err = DeviceChoice::Cuda(vec![0]).devices().unwrap_err().to_string();
        assert!(err.contains("--features cuda"), "{err}");
    }
    use bdc_occ::devices::{GpuAdapter, GraphicsApi};
    for (api, prefix) in [(GraphicsApi::Auto, "wgpu"), (GraphicsApi::Vulkan, "vulkan")] {
        for (adapter, text) in [
            (GpuAdapter::Best, prefix.to_string()),
            (GpuAdapter::Cpu, format!("{prefix}:cpu")),
            (GpuAdapter::Discrete(2), format!("{prefix}:2")),
        ] {
            let choice = DeviceChoice::Wgpu { api, adapter };
            assert_eq!(choice.to_string(), text);
            assert_eq!(text.parse::<DeviceChoice>().unwrap(), choice, "round trip of {text}");
        }
        let err = format!("{prefix}:0,1").parse::<DeviceChoice>().unwrap_err().to_string();
        assert!(err.contains("one device"), "{err}");
        assert!(format!("{prefix}:gpu").parse::<DeviceChoice>().is_err());
    }
    assert!("wgpux".parse::<DeviceChoice>().is_err(), "a prefix alone is not a device");
    #[cfg(not(feature = "wgpu"))]
    {
        let err = DeviceChoice::Wgpu { api: GraphicsApi::Auto, adapter: GpuAdapter::Cpu }.devices().unwrap_err().to_string();
        assert!(err.contains("--features wgpu"), "{err}");
    }
    #[cfg(not(feature = "vulkan"))]
    {
        let err = DeviceChoice::Wgpu { api: GraphicsApi::Vulkan, adapter: GpuAdapter::Cpu }.devices().unwrap_err().to_string();
        assert!(err.contains("--features vulkan"), "{err}");
    }
    // One device where one is needed (`eval --device`, `check-fixtures --device`).
    assert!(DeviceChoice::Cpu.single().is_ok());
    assert!(DeviceChoice::CpuReplicas(2).single().unwrap_err().to_string().contains("one device"));
}

#[test]
fn export_then_infer_agrees_with_the_training_graph() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = tmp("deploy");
    let mut o = options(&out);
    o.epochs = 4;
    train(&o).unwrap();
    let src = ModelSource::run(&out, true).unwrap();
    let model = out.join("model.bdc");
    let report = bdc_occ::deploy::export(&src, &model).unwrap();
    assert!(report.bytes > 0 && report.bytes < report.checkpoint_bytes, "{} vs {}", report.bytes, report.checkpoint_bytes);
    // Infer writes predictions `eval` can be compared with, and the agreement check runs
    // the same samples through both graphs on every ISA path.
    let preds = out.join("engine-preds");
    let r = bdc_occ::deploy::infer(&model, world(), "val", Some(&preds), bdc_engine::Isa::best(), true).unwrap();
    assert_eq!(r.latencies.len(), 2);
    let e = r.eval.expect("the world has labels");
    assert!(e.miou().is_finite());
    let a = bdc_occ::deploy::agreement(&src, world(), "val").unwrap();
    assert_eq!(a.samples, 2);
    for p in &a.paths {
        assert!(p.identical_to_scalar, "{} differs from the scalar path", p.isa);
        // The logits agree to float error, except where a binarizer's input is an exact
        // cancellation that the graph's and the engine's sums round to opposite signs: that one
        // bit moves the logits around it by up to ~0.02 (seen on a Zen 2, whose burn GEMM sums
        // in another order than Zen 4's: one of the two samples agreed to 1.5e-4, the other
        // had a median difference of 5e-4, at most 0.022, and 23 labels whose top-two gap in the
        // graph was under 0.0074 swapped). A defect differs by whole units (logits here ~4).
        assert!(p.max_abs_logit_diff < 0.05, "{}: logits differ by {} from the training graph's", p.isa, p.max_abs_logit_diff);
        assert!(p.argmax_equal > 0.999, "{}: only {:.4} of voxels agree", p.isa, p.argmax_equal);
    }
    let best = a.paths.last().unwrap();
    assert!((best.miou_engine - e.miou()).abs() < 1e-9, "infer and check-engine disagree");
    // Stage by stage (`check-engine --stages` on a single-frame model): the engine's image
    // neck on the graph's backbone features, and its BEV part on the graph's BEV map
    // ("forced"), and the graph's BEV part on the engine's BEV ("crossed"), agree but for
    // sign ties: this barely trained model's binarizers see many near-zero inputs, and a
    // flipped sign parts the outputs around it by ~1 % (its forced image neck: 0.4 % of the
    // elements, at most 0.0099 of the largest, on a Zen 2); a defect (a wrong tap, weight or
    // layout) parts most elements by the size of the values.
    let stages = bdc_occ::stages::stages(&src, world(), "val", 2, bdc_engine::Isa::best()).unwrap();
    for stage in ["neck", "bev_backbone.0", "bev_neck", "logits"] {
        assert!(stages.iter().any(|d| d.stage == stage && d.mode == "forced"), "no forced {stage} in {stages:?}");
    }
    assert!(stages.iter().any(|d| d.stage == "logits" && d.mode == "crossed") && stages.iter().any(|d| d.mode == "free"));
    for d in stages.iter().filter(|d| d.mode != "free") {
        assert!(
            d.parted_fraction() < 0.02 && d.max_relative < 0.1,
            "single-frame stage {} ({}): {:?} (all: {stages:?})",
            d.stage,
            d.mode,
            d
        );
    }
    // A truncated deploy file is refused with a clear error.
    let bytes = std::fs::read(&model).unwrap();
    let cut = out.join("cut.bdc");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let err = bdc_occ::deploy::infer(&cut, world(), "val", None, bdc_engine::Isa::Scalar, true).err().expect("must fail");
    assert!(format!("{err:#}").contains("truncated"), "{err:#}");
}

/// The 4D-stereo demo network trains with both losses logged, resumes to the same weights as
/// an uninterrupted run, evaluates, exports and runs in the engine with the same mIoU.
#[test]
fn the_4d_model_trains_resumes_and_evaluates() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t-4d.toml");
    let four_d = |out: &Path| {
        let mut o = options(out);
        o.config = Some(config.clone());
        o
    };
    let whole = tmp("4d-whole");
    let mut o = four_d(&whole);
    o.epochs = 2;
    let losses = train(&o).unwrap();
    assert_eq!(losses.len(), 2);
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(whole.join("metrics.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    for l in &lines {
        let (total, occ, depth) = (l["loss"].as_f64().unwrap(), l["loss_occ"].as_f64().unwrap(), l["loss_depth"].as_f64().unwrap());
        assert!(depth > 0.0 && occ > 0.0 && ((occ + depth) - total).abs() < 1e-4 * total, "{l}");
    }
    // Resumed after epoch 1: the same weights as the uninterrupted run.
    let split = tmp("4d-split");
    let mut a = four_d(&split);
    a.epochs = 1;
    train(&a).unwrap();
    let mut b = four_d(&split);
    b.epochs = 2;
    b.resume = true;
    b.config = None;
    train(&b).unwrap();
    assert_same_weights(&whole, &split);
    let r = evaluate(&ModelSource::run(&whole, true).unwrap(), world(), "val", None).unwrap();
    assert_eq!(r.samples, 2);
    assert!(r.miou().is_finite());
    // Without the camera mask every voxel of both samples counts (40 × 40 × 16 each), with it
    // only the camera-visible ones.
    let all = bdc_occ::eval::evaluate_masked(&ModelSource::run(&whole, true).unwrap(), world(), "val", None, false, false).unwrap();
    let total = |c: &bdc_data::metric::Confusion| c.hist.iter().flatten().sum::<u64>();
    assert_eq!(total(&all.confusion), 2 * 40 * 40 * 16);
    assert!(total(&r.confusion) < total(&all.confusion));
    // RayIoU beside it: the same mIoU, and a RayIoU in [0, 100] from the scene's lidar origins.
    let both = bdc_occ::eval::evaluate_masked(&ModelSource::run(&whole, true).unwrap(), world(), "val", None, true, true).unwrap();
    assert_eq!(both.miou().to_bits(), r.miou().to_bits());
    let ray = both.ray.as_ref().unwrap();
    assert!(ray.gt.iter().sum::<u64>() > 0 && (0.0..=100.0).contains(&ray.mean()), "{ray:?}");
    assert!(both.to_json()["RayIoU@4"].is_number());
    // Exported, the deploy file reads back to the same network and `infer` gives the same
    // mIoU as the training graph's eval; a damaged file is refused.
    let export_dir = tmp("4d-export");
    let model = export_dir.join("m.bdc");
    bdc_occ::deploy::export(&ModelSource::run(&whole, true).unwrap(), &model).unwrap();
    let bytes = std::fs::read(&model).unwrap();
    let (m, meta) = bdc_engine::format::model_from_bytes(&bytes).unwrap();
    let bdc_engine::format::Model::Stereo(net) = &m else { panic!("a 4D export must hold the stereo model") };
    assert_eq!(bdc_engine::format::model_to_bytes(bdc_engine::format::ModelRef::Stereo(net), &meta), bytes);
    assert!(bdc_engine::format::from_bytes(&bytes).unwrap_err().to_string().contains("4D"));
    let inferred = bdc_occ::deploy::infer(&model, world(), "val", None, bdc_engine::Isa::best(), true).unwrap();
    assert!((inferred.eval.unwrap().miou() - r.miou()).abs() < 1e-6 && inferred.latencies.len() == 2);
    // Stage by stage (`check-engine --stages`): every stage of the engine fed the training
    // graph's upstream tensors ("forced"), and the graph's fusion fed the engine's own BEVs
    // ("crossed"), agree within rounding on every element. A defect in any stage fails here
    // even where a cascade of sign ties would hide it in the free-running logits (as in a
    // `demo --stereo --epochs 1` model, whose forced and crossed stages agree while 20 % of
    // its free logits part: BENCHMARKS, "The demo now").
    let stages = bdc_occ::stages::stages(&ModelSource::run(&whole, true).unwrap(), world(), "val", 2, bdc_engine::Isa::best()).unwrap();
    assert!(stages.iter().any(|d| d.mode == "crossed") && stages.iter().filter(|d| d.mode == "forced").count() >= 11);
    for d in stages.iter().filter(|d| d.mode != "free") {
        assert!(d.parted == 0 && d.max_relative < 1e-4, "4D stage {} ({}): {:?}", d.stage, d.mode, d);
    }
    // The engine's labels against the training graph's on every path: 100 % here (max
    // |Δlogit| 2.9e-6); the free-running logits may part by sign-tie cascades (above), so
    // this guards the paths and the bulk.
    let a = bdc_occ::deploy::agreement(&ModelSource::run(&whole, true).unwrap(), world(), "val").unwrap();
    for p in &a.paths {
        assert!(p.identical_to_scalar, "4D {}: differs from the scalar path", p.isa);
        assert!(
            p.argmax_equal > 0.99,
            "4D {}: only {:.5} of voxels agree (max |Δlogit| {:.3e})",
            p.isa,
            p.argmax_equal,
            p.max_abs_logit_diff
        );
    }
    let bad = model.with_extension("cut.bdc");
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).unwrap();
    let err = bdc_occ::deploy::infer(&bad, world(), "val", None, bdc_engine::Isa::best(), true).map(|_| ()).unwrap_err();
    assert!(format!("{err:#}").contains("cut.bdc"), "{err:#}");
}

/// The authors' EMA (MEGVII hook, `init_updates = 10560`): a copy of the model after
/// `--init`, before the first step, so after one step every EMA tensor is
/// `d·init + (1 − d)·weights` with `d` the decay of update 10561 (≈ 0.994); and the run
/// records its total batch, device count and iterations per epoch.
#[test]
fn the_ema_starts_from_the_initial_weights_with_the_authors_offset() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // Weights to start from: a short run's checkpoint.
    let source = tmp("ema-source");
    let mut o = options(&source);
    o.epochs = 1;
    train(&o).unwrap();
    let init = ModelSource::run(&source, false).unwrap().checkpoint;
    let out = tmp("ema-run");
    let mut o = options(&out);
    o.epochs = 1;
    o.init = Some(init.clone());
    assert_eq!(o.ema_init_updates, bdc_occ::train::EMA_INIT_UPDATES);
    train(&o).unwrap();
    let load = |p: &Path| bdc_nn::state_dict::StateDict::from_safetensors(p).unwrap();
    let (x0, w1, ema) =
        (load(&init), load(&ModelSource::run(&out, false).unwrap().checkpoint), load(&ModelSource::run(&out, true).unwrap().checkpoint));
    let d = bdc_occ::train::ema_decay(10561);
    assert!((d - 0.9939).abs() < 1e-3, "{d}");
    let mut checked = 0;
    for (k, e) in &ema.entries {
        if e.integer || k.contains("running_") {
            continue;
        }
        let (a, b) = (&x0.entries[k].values, &w1.entries[k].values);
        for ((&e, &a), &b) in e.values.iter().zip(a).zip(b) {
            let want = d * a as f64 + (1.0 - d) * b as f64;
            assert!((e as f64 - want).abs() <= 1e-6 * (1.0 + want.abs()), "{k}: ema {e}, expected {want}");
        }
        checked += 1;
    }
    assert!(checked > 100, "{checked} tensors checked");
    let state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("epoch_0001/state.json")).unwrap()).unwrap();
    assert_eq!(
        (state["total_batch"].as_u64(), state["devices"].as_u64(), state["iterations_per_epoch"].as_u64()),
        (Some(2), Some(1), Some(1))
    );
    assert_eq!(state["ema_init_updates"].as_u64(), Some(10560));
    let line: serde_json::Value =
        serde_json::from_str(std::fs::read_to_string(out.join("metrics.jsonl")).unwrap().lines().next().unwrap()).unwrap();
    assert_eq!(line["total_batch"].as_u64(), Some(2));
}

/// torchvision's ImageNet ResNet-50 keys land under `img_backbone.`, its classifier is dropped,
/// and the report says which parts were loaded and which stay random.
#[test]
fn torchvision_resnet_keys_map_onto_the_image_backbone() {
    use bdc_nn::state_dict::{Entry, StateDict};
    let mut sd = StateDict::default();
    for k in ["conv1.weight", "bn1.weight", "layer1.0.conv1.weight", "fc.weight", "fc.bias"] {
        sd.entries.insert(k.into(), Entry { shape: vec![1], values: vec![0.5], integer: false });
    }
    let mapped = bdc_occ::init::for_network(sd.clone());
    let keys: Vec<&String> = mapped.entries.keys().collect();
    assert_eq!(keys, ["img_backbone.bn1.weight", "img_backbone.conv1.weight", "img_backbone.layer1.0.conv1.weight"]);
    // A checkpoint of the whole network is left as it is.
    let mut whole = StateDict::default();
    whole.entries.insert("img_backbone.layer1.0.conv1.weight".into(), Entry { shape: vec![1], values: vec![0.5], integer: false });
    assert_eq!(bdc_occ::init::for_network(whole.clone()), whole);
    let report = bdc_nn::state_dict::LoadReport {
        loaded: vec!["img_backbone.conv1.weight".into()],
        missing: vec![("occ_head.predicter.0.weight".into(), vec![2, 2])],
        mismatched: vec![],
        unexpected: vec![],
        invalid: vec![],
    };
    let text = bdc_occ::init::prefix_report(&report);
    assert!(
        text.contains("img_backbone: 1 tensors loaded, loaded") && text.contains("occ_head: 0 tensors loaded, left at random"),
        "{text}"
    );
}

/// The cosine schedule: the base rate after the warm-up, 10⁻³ of it at the end, half-way
/// between at the middle; the step schedule stays constant; both warm up as mmcv does.
#[test]
fn cosine_schedule_anneals_and_step_stays_constant() {
    use bdc_occ::train::{scheduled_learning_rate as lr, LrSchedule};
    let (base, total) = (2e-3, 1000);
    assert_eq!(lr(LrSchedule::Step, base, 999, total, 20, 1e-3), base);
    assert!((lr(LrSchedule::Cosine, base, 0, total, 0, 1e-3) - base).abs() < 1e-15);
    assert!((lr(LrSchedule::Cosine, base, total, total, 0, 1e-3) - 1e-3 * base).abs() < 1e-15);
    let mid = lr(LrSchedule::Cosine, base, total / 2, total, 0, 1e-3);
    assert!((mid - (1e-3 * base + base) / 2.0).abs() < 1e-12, "{mid}");
    let falling: Vec<f64> = (20..=total).step_by(10).map(|i| lr(LrSchedule::Cosine, base, i, total, 20, 1e-3)).collect();
    assert!(falling.windows(2).all(|w| w[1] < w[0]));
    // Warm-up: starts at ratio × the regular rate.
    assert!((lr(LrSchedule::Cosine, base, 0, total, 20, 1e-3) - 1e-3 * base).abs() < 1e-12);
}

/// A cosine run resumed half-way equals the uninterrupted one (the schedule's length is kept
/// in the run), and resuming with another `--epochs` (another length) is refused.
#[test]
fn a_cosine_run_resumes_exactly_and_keeps_its_length() {
    use bdc_occ::train::LrSchedule;
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (a, b) = (tmp("cosine-straight"), tmp("cosine-resumed"));
    let mut o = options(&a);
    o.lr_schedule = LrSchedule::Cosine;
    o.epochs = 2;
    train(&o).unwrap();
    let mut o = options(&b);
    o.lr_schedule = LrSchedule::Cosine;
    o.epochs = 2;
    o.max_iters = Some(1);
    train(&o).unwrap();
    o.max_iters = None;
    o.resume = true;
    o.epochs = 3;
    let e = train(&o).unwrap_err().to_string();
    assert!(e.contains("cosine"), "{e}");
    o.epochs = 2;
    train(&o).unwrap();
    assert_same_weights(&a, &b);
    let lrs = |run: &Path| -> Vec<f64> {
        std::fs::read_to_string(run.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["lr"].as_f64().unwrap())
            .collect()
    };
    assert_eq!(lrs(&a), lrs(&b));
    assert!(lrs(&a)[1] < lrs(&a)[0], "{:?}", lrs(&a));
}

/// The demo config asks for depth supervision and class balancing: a single-frame run logs
/// both loss terms, their sum is the loss, and the depth term is positive.
#[test]
fn a_single_frame_config_with_a_depth_weight_trains_on_lidar_depth() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = tmp("single-depth");
    let mut o = options(&out);
    o.epochs = 1;
    train(&o).unwrap();
    let text = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    let l: serde_json::Value = serde_json::from_str(text.lines().next().unwrap()).unwrap();
    let (total, occ, depth) = (l["loss"].as_f64().unwrap(), l["loss_occ"].as_f64().unwrap(), l["loss_depth"].as_f64().unwrap());
    assert!(depth > 0.0 && occ > 0.0 && (occ + depth - total).abs() < 1e-4 * total, "{l}");
}

/// `--devices cpu:2 --batch 1` is `--batch 2`: with the batch norms synchronised across the
/// replicas, the step's mean gradient and the running statistics are those of one net on
/// both samples, and the replicas are handed the net's current values each step (here they
/// start from other random weights).
#[test]
fn cpu_replicas_train_what_one_net_trains_on_their_samples_together() {
    use bdc_nn::burn::module::{Module, ModuleVisitor, Param};
    use bdc_nn::burn::optim::GradientsParams;
    use bdc_nn::burn::tensor::{Device, Distribution, Tensor};
    use bdc_nn::layers::{BatchNorm2d, Conv2d};
    use bdc_nn::state_dict::{self, with_path_ids, LoadMode};
    use bdc_occ::train::{CpuReplicas, StepLosses};
    type Tiny = (Conv2d, BatchNorm2d);

    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let device = Device::flex().autodiff();
    let build = || -> Tiny { with_path_ids((Conv2d::new(3, 4, 3, 2, 1, true, &device), BatchNorm2d::new(4, &device))) };
    let net = build();
    let values = state_dict::collect(&net);
    let copy = || state_dict::load(build(), &values, LoadMode::Strict, &device).unwrap().0;
    let x = Tensor::<4>::random([2, 3, 7, 9], Distribution::Normal(0.5, 2.0), &device);
    let upstream = Tensor::<4>::random([2, 4, 4, 5], Distribution::Normal(0.0, 1.0), &device);
    // The mean over the batch of each sample's weighted sum, as the occupancy loss is a mean.
    let loss = |m: &Tiny, x: Tensor<4>, up: Tensor<4>| {
        let b = x.dims()[0] as f64;
        let l = (m.1.forward(m.0.forward(x)) * up).sum() / b;
        (StepLosses { loss: l.clone().into_scalar::<f32>() as f64, loss_occ: 0.0, loss_depth: None, loss_det: None }, l)
    };

    /// Every float tensor's values in visit order (parameters, then the running statistics).
    struct Values(Vec<Vec<f32>>);
    impl ModuleVisitor for Values {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            self.0.push(p.val().into_data().convert::<f32>().try_to_vec::<f32>().unwrap());
        }
    }
    struct Grads<'a>(&'a GradientsParams, Vec<Vec<f32>>);
    impl ModuleVisitor for Grads<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(g) = self.0.get::<D>(p.id) {
                self.1.push(g.into_data().convert::<f32>().try_to_vec::<f32>().unwrap());
            }
        }
    }
    let grads_of = |m: &Tiny, g: &GradientsParams| {
        let mut v = Grads(g, Vec::new());
        m.visit(&mut v);
        v.1
    };
    let values_of = |m: &Tiny| {
        let mut v = Values(Vec::new());
        m.visit(&mut v);
        v.0
    };
    // Relative to the entry's largest value, with a floor: the conv bias's gradient is zero
    // up to rounding (batch norm removes any per-channel shift), ~1e-7 on either side.
    let close = |got: &[f32], want: &[f32], what: &str| {
        let scale = want.iter().fold(0.1f32, |m, v| m.max(v.abs()));
        let diff = got.iter().zip(want).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(diff <= 2e-5 * scale, "{what}: {got:?} against {want:?}");
    };

    // One net on both samples.
    let together = copy();
    let (_, l) = loss(&together, x.clone(), upstream.clone());
    let want_grads = grads_of(&together, &GradientsParams::from_grads(l.backward(), &together));
    let want_stats = values_of(&together);

    let mut replicas = CpuReplicas::from_replicas(vec![build()]);
    assert_eq!(replicas.count(), 2);
    let before = values_of(&net);
    let sample = |t: &Tensor<4>, r: usize| t.clone().narrow(0, r, 1);
    let (step, grads) = replicas.step(&net, |m, r| Ok(loss(m, sample(&x, r), sample(&upstream, r)))).unwrap();
    let mean = grads_of(&net, &grads);
    assert_eq!(mean.len(), 4, "conv weight and bias, batch-norm weight and bias");
    for (i, g) in mean.iter().enumerate() {
        close(g, &want_grads[i], &format!("gradient {i}"));
    }
    assert!(step.loss.is_finite());

    // The net's own forward updated its running statistics with the synchronised ones.
    let after = values_of(&net);
    // The parameters are untouched (the optimizer steps them later) ...
    assert_eq!(after[..4], before[..4]);
    // ... and running mean, running var and the batch count are the batch's.
    for i in 4..after.len() {
        close(&after[i], &want_stats[i], &format!("running statistic {i}"));
    }
    assert_eq!(after.last().unwrap(), &vec![1.0], "one batch tracked");
}

/// A `cpu:2` run records two devices and resumes to the weights of an uninterrupted one.
#[test]
fn a_cpu_replica_run_records_its_devices_and_resumes_exactly() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (a, b) = (tmp("replicas-straight"), tmp("replicas-resumed"));
    let replicated = |out: &Path, epochs: usize, resume: bool| {
        let mut o = options(out);
        o.batch = 1;
        o.devices = "cpu:2".parse().unwrap();
        o.epochs = epochs;
        o.resume = resume;
        train(&o).unwrap()
    };
    let straight = replicated(&a, 2, false);
    assert_eq!(straight.len(), 2, "two samples, two replicas of batch 1: one step per epoch");
    let first = replicated(&b, 1, false);
    let second = replicated(&b, 2, true);
    assert_eq!(straight, [first, second].concat());
    assert_same_weights(&a, &b);
    let state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(a.join("epoch_0002/state.json")).unwrap()).unwrap();
    assert_eq!((state["devices"].as_u64(), state["total_batch"].as_u64()), (Some(2), Some(2)));
    // Resuming with another replica count is refused by name.
    let mut o = options(&b);
    o.batch = 1;
    o.epochs = 3;
    o.resume = true;
    let err = train(&o).unwrap_err().to_string();
    assert!(err.contains("--devices"), "{err}");
}

/// The whole network's step, not only a conv and a batch norm: `--devices cpu:2 --batch 1`
/// takes the step that `--batch 2` takes on the same two samples, from the same weights — the
/// same loss and gradient norm (each replica divides its part of the loss by the whole batch's
/// normaliser), and the same running statistics (synchronised batch norms). On the demo's
/// float twin: in a binarized net the two summation orders of the batch statistics flip the
/// sign of an activation here and there (a 1e-7 difference at a zero crossing), and the nets
/// then part by far more than rounding.
#[test]
fn two_cpu_replicas_of_one_take_the_step_of_one_batch_of_two() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (a, b, config) = (tmp("one-batch-of-two"), tmp("two-replicas-of-one"), tmp("float-demo.toml"));
    let demo = std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t.toml")).unwrap();
    std::fs::write(&config, float_twin::float_twin(&demo, ("BEVOCCHead2DBDC", "BEVOCCHead2D"))).unwrap();
    let run = |out: &Path, batch: usize, devices: &str| {
        let mut o = options(out);
        o.config = Some(config.to_path_buf());
        o.epochs = 1;
        o.batch = batch;
        o.devices = devices.parse().unwrap();
        train(&o).unwrap();
    };
    run(&a, 2, "cpu");
    run(&b, 1, "cpu:2");
    let step = |run: &Path| -> serde_json::Value {
        let text = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 1, "one step: {text}");
        serde_json::from_str(lines[0]).unwrap()
    };
    let (sa, sb) = (step(&a), step(&b));
    // The losses within 1e-5 (a replica normalising by its own samples moves them by percents:
    // the two samples' loss weights differ); the gradient norm, a root of a sum of squares of
    // gradients accumulated in f32 by GEMMs blocked differently for one sample and for two,
    // within 1e-4 (on an AVX2-only CPU's gemm kernels the two paths differed by 4.2e-5).
    for (key, tol) in [("loss", 1e-5), ("loss_occ", 1e-5), ("loss_depth", 1e-5), ("grad_norm", 1e-4)] {
        let (x, y) = (sa[key].as_f64().unwrap(), sb[key].as_f64().unwrap());
        assert!((x - y).abs() <= tol * x.abs(), "{key}: batch of 2 {x}, two replicas {y}");
    }
    let wa = bdc_nn::state_dict::StateDict::from_safetensors(&ModelSource::run(&a, false).unwrap().checkpoint).unwrap();
    let wb = bdc_nn::state_dict::StateDict::from_safetensors(&ModelSource::run(&b, false).unwrap().checkpoint).unwrap();
    let mut statistics = 0;
    for (k, ea) in wa.entries.iter().filter(|(k, _)| k.ends_with("running_mean") || k.ends_with("running_var")) {
        let eb = wb.get(k).unwrap();
        let scale = ea.values.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
        let diff = ea.values.iter().zip(&eb.values).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(diff <= 1e-5 * scale, "{k}: differs by {diff} (largest {scale})");
        statistics += 1;
    }
    assert!(statistics > 20, "only {statistics} running statistics");
}

/// BEVDet-Occ (the 3D-convolution baseline, `configs/demo-bevdet-occ.toml` at the world's
/// geometry) trains with the occupancy loss, evaluates, exports to ONNX (tract gives its
/// logits), and is refused by the engine export by name (its 3D convolutions are not lowered
/// yet).
#[test]
fn bevdet_occ_trains_and_evaluates() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = tmp("bevdet-occ");
    let mut o = options(&out);
    o.config = Some(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bevdet-occ.toml"));
    o.epochs = 3;
    let losses = train(&o).unwrap();
    assert_eq!(losses.len(), 3);
    assert!(losses[2] < losses[0], "BEVDet-Occ's loss did not go down: {losses:?}");
    let src = ModelSource::run(&out, true).unwrap();
    let r = evaluate(&src, world(), "val", None).unwrap();
    assert!(r.samples > 0 && r.miou().is_finite(), "{}", r.table());
    // The engine: export, infer and the agreement with the training graph on every ISA path
    // (the float network: no sign ties, so the logits agree to float rounding; the paths'
    // f32 kernels give the same bits).
    let model = tmp("voxel.bdc");
    let report = bdc_occ::deploy::export(&src, &model).unwrap();
    assert!(report.bytes > 0, "an empty deploy file");
    let bytes = std::fs::read(&model).unwrap();
    let (loaded, _) = bdc_engine::format::model_from_bytes(&bytes).unwrap();
    assert!(matches!(loaded, bdc_engine::format::Model::Voxel(_)), "the file holds BEVDet-Occ");
    let e = bdc_engine::format::from_bytes(&bytes).unwrap_err();
    assert!(e.to_string().contains("BEVDet-Occ"), "a single-frame reader names what the file holds: {e}");
    let inferred = bdc_occ::deploy::infer(&model, world(), "val", None, bdc_engine::Isa::best(), true).unwrap();
    let engine_eval = inferred.eval.expect("the world has labels");
    let a = bdc_occ::deploy::agreement(&src, world(), "val").unwrap();
    assert_eq!(a.samples, r.samples);
    assert!((a.miou_graph - r.miou()).abs() < 1e-9, "check-engine's graph mIoU {} vs eval's {}", a.miou_graph, r.miou());
    for p in &a.paths {
        assert!(p.identical_to_scalar, "{} differs from the scalar path", p.isa);
        assert!(p.argmax_beyond_ties == 0, "{}: {} labels differ beyond near-ties", p.isa, p.argmax_beyond_ties);
        assert!(p.max_abs_logit_diff < 1e-3, "{}: logits differ by {} from the training graph's", p.isa, p.max_abs_logit_diff);
        assert!(p.argmax_equal > 0.9999, "{}: only {:.5} of voxels agree", p.isa, p.argmax_equal);
    }
    assert!((a.paths.last().unwrap().miou_engine - engine_eval.miou()).abs() < 1e-9, "infer and check-engine disagree");
    // A truncated file is an error naming the problem, not a panic.
    assert!(bdc_engine::format::model_from_bytes(&bytes[..bytes.len() - 100]).is_err());
    // ONNX: the 3D convolutions, trilinear resizes and the voxel head as standard operators;
    // tract gives the training graph's logits.
    let (cfg, net) = bdc_occ::eval::load_net(&src).unwrap();
    let sample = bdc_occ::onnx::find_sample(&cfg, world(), "val", None).unwrap();
    let (g, input, logits, points) = bdc_occ::onnx::build_any_graph(&net, &sample).unwrap();
    assert!(points > 0);
    let bytes = prost::Message::encode_to_vec(&bdc_occ::onnx::model_proto(g, &input, &logits, vec![]));
    let ours = bdc_occ::onnx::reference_logits(&net, &sample).unwrap();
    use tract_onnx::prelude::*;
    let plan = tract_onnx::onnx().model_for_read(&mut &bytes[..]).unwrap().into_optimized().unwrap().into_runnable().unwrap();
    let x: tract_onnx::prelude::Tensor =
        tract_ndarray::ArrayD::from_shape_vec(sample.input_shape.clone(), sample.images.clone()).unwrap().into();
    let theirs: Vec<f32> = plan.run(tvec!(x.into())).unwrap()[0].to_plain_array_view::<f32>().unwrap().iter().copied().collect();
    assert_eq!(theirs.len(), ours.len());
    let largest = ours.iter().fold(0f32, |m, v| m.max(v.abs()));
    let worst = ours.iter().zip(&theirs).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(worst <= 1e-4 * largest, "tract's logits differ by {worst} (largest {largest})");
}
