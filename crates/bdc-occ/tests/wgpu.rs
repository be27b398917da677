//! The training graph on a GPU backend that CI can run (issue 25): burn's wgpu backend on
//! Vulkan, here on Mesa's software device (lavapipe, `--devices wgpu:cpu`, kernels compiled from
//! WGSL by naga; cubecl's own SPIR-V crashes lavapipe's compiler). The same code
//! paths serve CUDA: on any backend but flex the graph calls burn's own ops (the fused CPU
//! kernels are taken only on flex, `bdc_nn::layers::channel_ops::fused_on`).
//!
//! Built with `--features wgpu` only. Without a wgpu device each test says so and returns,
//! unless `BDC_REQUIRE_GPU=1` (set by `.ci/run`, which installs Mesa's driver), where a
//! missing device fails.
#![cfg(feature = "wgpu")]
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use bdc_nn::burn::tensor::Device;
use bdc_nn::state_dict::StateDict;
use bdc_occ::devices::DeviceChoice;
use bdc_occ::eval::{evaluate_masked, evaluate_masked_on, ModelSource};
use bdc_occ::fixtures::{check_all_with, Runner};
use bdc_occ::train::{train, TrainOptions};
use scratch::{scratch, shared_scratch};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// The software GPU device, or `None` (with the reason printed) where this machine has none
/// and CI did not ask for one.
fn gpu() -> Option<Device> {
    let choice: DeviceChoice = "wgpu:cpu".parse().unwrap();
    match choice.single() {
        Ok(d) => Some(d),
        Err(e) if std::env::var("BDC_REQUIRE_GPU").as_deref() != Ok("1") => {
            eprintln!("skipped: no wgpu device on this machine ({e:#}); set BDC_REQUIRE_GPU=1 to make this a failure");
            None
        }
        Err(e) => panic!("BDC_REQUIRE_GPU=1 but no wgpu device: {e:#}"),
    }
}

/// One test at a time: weight init and the device's generator are process-wide.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Every golden fixture of the authors' modules, the whole networks included (forward, and
/// for the gradient fixtures backward, gradients and batch-norm state), within each fixture's
/// own tolerance, as on flex.
#[test]
fn the_golden_fixtures_pass_on_gpu() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let Some(device) = gpu() else { return };
    let dir = bdc_nn::fixtures_root();
    assert!(dir.is_dir(), "fixtures folder {} not found (set BDC_FIXTURES)", dir.display());
    let mut out = Vec::new();
    let (passed, failed, skipped) = check_all_with(std::slice::from_ref(&dir), &Runner::TrainingGraph(device), &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    eprintln!("{text}");
    assert_eq!(failed, 0, "failures on wgpu:\n{text}");
    assert_eq!(skipped, 0, "{text}");
    let jsons = std::fs::read_dir(&dir).unwrap().filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "json")).count();
    assert_eq!(passed, jsons, "every fixture is run\n{text}");
    assert!(text.lines().any(|l| l.starts_with("ok") && l.contains("net_bdc_t ")), "the whole BDC-T network ran:\n{text}");
}

/// Two scenes of two samples: one train scene (one batch of 2), one val scene.
fn world() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = shared_scratch("wgpu-world");
        synthesize(
            &d,
            &SynthOptions { preset: Preset::Tiny, scenes: 2, samples_per_scene: 2, seed: 5, val_fraction: 0.5, test_fraction: 0.0 },
            &|_, _| {},
        )
        .unwrap();
        d
    })
}

fn demo_config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t.toml")
}

/// The same initial weights for both devices: each device's generator draws its own, so both
/// runs start from one set drawn on flex (`--init`).
fn initial_weights() -> &'static Path {
    static FILE: OnceLock<PathBuf> = OnceLock::new();
    FILE.get_or_init(|| {
        let dir = shared_scratch("wgpu-init");
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("init.safetensors");
        let cfg = bdc_nn::net::NetConfig::from_file(&demo_config()).unwrap();
        let device = Device::flex();
        device.seed(11);
        let net = bdc_nn::net::OccNet::new(&cfg.model, &device).unwrap();
        bdc_nn::state_dict::collect(&net).save_safetensors(&path).unwrap();
        path
    })
}

fn one_step(out: &Path, devices: &str) -> (serde_json::Value, StateDict) {
    let mut o = TrainOptions::new(demo_config(), world().to_path_buf(), out.to_path_buf());
    o.batch = 2;
    o.lr = 2e-3;
    o.warmup_iters = 0;
    o.quiet = true;
    o.workers = 1;
    o.epochs = 1;
    o.init = Some(initial_weights().to_path_buf());
    o.devices = devices.parse().unwrap();
    train(&o).unwrap();
    let text = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 1, "one step: {text}");
    let weights = StateDict::from_safetensors(&ModelSource::run(out, false).unwrap().checkpoint).unwrap();
    (serde_json::from_str(lines[0]).unwrap(), weights)
}

/// One training step of the demo's BDC-T from the same weights on flex and on wgpu: the
/// loss and gradient norm, and every parameter and batch-norm statistic after the AdamW step.
///
/// Tolerances, and why. The two backends sum in different orders, and a binarized net turns
/// a rounding difference at a zero crossing into a flipped sign, so the two forward passes are
/// not equal to rounding: the losses within 1e-3 relative, the gradient norms within 5 %.
/// AdamW's first step moves every parameter by about `lr` in the sign of its gradient
/// (m̂/√v̂ = g/|g|), so a parameter whose gradient is near zero may move either way: each
/// parameter within 2·lr (plus rounding) of flex's, and at most 1 % of all parameters
/// farther apart than lr/10. The running statistics within 1e-3 of their tensor's scale.
#[test]
fn a_demo_training_step_on_wgpu_matches_flex() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    if gpu().is_none() {
        return;
    }
    let (a, b) = (scratch("step-flex"), scratch("step-wgpu"));
    let (sa, wa) = one_step(&a, "cpu");
    let (sb, wb) = one_step(&b, "wgpu:cpu");
    for (key, tol) in [("loss", 1e-3), ("loss_occ", 1e-3), ("grad_norm", 5e-2)] {
        let (x, y) = (sa[key].as_f64().unwrap(), sb[key].as_f64().unwrap());
        assert!(x.is_finite() && y.is_finite(), "{key}: flex {x}, wgpu {y}");
        assert!((x - y).abs() <= tol * x.abs(), "{key}: flex {x}, wgpu {y}");
    }
    let lr = 2e-3f32;
    let (mut total, mut apart, mut statistics) = (0usize, 0usize, 0usize);
    assert_eq!(wa.entries.len(), wb.entries.len(), "the same keys");
    for (k, ea) in &wa.entries {
        let eb = wb.get(k).unwrap_or_else(|| panic!("{k}: missing on wgpu"));
        assert_eq!(ea.shape, eb.shape, "{k}");
        let is_statistic = k.ends_with("running_mean") || k.ends_with("running_var");
        if is_statistic {
            let scale = ea.values.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
            let diff = ea.values.iter().zip(&eb.values).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(diff <= 1e-3 * scale, "{k}: differs by {diff} (largest {scale})");
            statistics += 1;
            continue;
        }
        if k.ends_with("num_batches_tracked") {
            assert_eq!(ea.values, eb.values, "{k}");
            continue;
        }
        for (x, y) in ea.values.iter().zip(&eb.values) {
            let d = (x - y).abs();
            assert!(d <= 2.0 * lr * 1.001 + 1e-6 * x.abs().max(1.0), "{k}: flex {x}, wgpu {y}");
            total += 1;
            apart += usize::from(d > lr / 10.0);
        }
    }
    assert!(statistics > 20, "only {statistics} running statistics");
    assert!(total > 100_000, "only {total} parameters");
    assert!(apart * 100 <= total, "{apart} of {total} parameters moved apart by more than lr/10");
    eprintln!("wgpu step: {apart} of {total} parameters beyond lr/10 of flex's; loss {} / {}", sa["loss"], sb["loss"]);

    // `eval` on the device: the trained run's validation mIoU as on flex (the predictions are
    // argmaxes of nearly equal logits: within 1 point).
    let src = ModelSource::run(&a, true).unwrap();
    let on_flex = evaluate_masked(&src, world(), "val", None, true, false).unwrap();
    let device = gpu().unwrap();
    let on_gpu = evaluate_masked_on(&src, world(), "val", None, true, false, &device).unwrap();
    assert_eq!(on_flex.samples, on_gpu.samples);
    assert!(on_flex.samples > 0);
    let (x, y) = (on_flex.miou(), on_gpu.miou());
    assert!((x - y).abs() <= 1.0, "val mIoU: flex {x}, wgpu {y}");
}
