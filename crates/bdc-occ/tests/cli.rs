//! The command as a hostile user drives it: outputs never land on inputs or on existing files
//! unasked, absurd thread counts and corrupt model files give one-line errors (never a panic
//! message or a backtrace), and a config typo is named with its correction.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use scratch::scratch;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn tmp(name: &str) -> scratch::Scratch {
    scratch(name)
}

fn bdc(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bdc-occ")).args(args).env("RUST_BACKTRACE", "1").output().expect("the binary runs")
}

fn as_refs(v: &[String]) -> Vec<&str> {
    v.iter().map(|s| s.as_str()).collect()
}

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// Succeeds, or the test fails with what the command printed.
fn ok(args: &[&str]) -> String {
    let o = bdc(args);
    let out = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
    assert!(o.status.success(), "{args:?} failed:\n{out}");
    out
}

/// Fails with exit status 1 and a clean one-message error that contains every needle.
fn refused(args: &[&str], needles: &[&str]) {
    let o = bdc(args);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert_eq!(o.status.code(), Some(1), "{args:?} should fail:\n{err}");
    assert!(err.starts_with("error: "), "{args:?}: {err}");
    assert!(!err.contains("panicked") && !err.contains("backtrace") && !err.contains("RUST_BACKTRACE"), "{args:?} printed a panic:\n{err}");
    for n in needles {
        assert!(err.contains(n), "{args:?}: `{n}` missing from:\n{err}");
    }
}

#[test]
fn the_command_refuses_what_would_lose_data_or_crash() {
    let world = tmp("world");
    ok(&["synth", "--out", p(&world), "--scenes", "2", "--samples-per-scene", "2"]);
    refused(&["synth", "--out", p(&world)], &["already exists", "--overwrite"]);
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t.toml");
    let run = tmp("run");
    let train = |extra: &[&str]| {
        let mut a = vec!["train", "--config", p(&config), "--data", p(&world), "--out", p(&run), "--epochs", "1"];
        a.extend_from_slice(if extra.is_empty() { &["--batch", "2"] } else { extra });
        a.iter().map(|s| s.to_string()).collect::<Vec<_>>()
    };
    ok(&as_refs(&train(&[])));
    refused(&as_refs(&train(&[])), &["--resume", "--overwrite"]);
    refused(&as_refs(&train(&["--batch", "0"])), &["--batch 0"]);
    refused(&as_refs(&train(&["--workers", "100000"])), &["--workers 100000"]);

    // export: never onto its inputs, never over a file unasked.
    let model = run.join("model.bdc");
    ok(&["export", "--run", p(&run), "--out", p(&model)]);
    refused(&["export", "--run", p(&run), "--out", p(&model)], &["already exists", "--overwrite"]);
    ok(&["export", "--run", p(&run), "--out", p(&model), "--overwrite"]);
    let epoch = std::fs::read_dir(&run).unwrap().map(|e| e.unwrap().path()).find(|d| d.join("ema.safetensors").is_file()).unwrap();
    for input in [epoch.join("ema.safetensors"), run.join("config.toml")] {
        let before = std::fs::read(&input).unwrap();
        refused(&["export", "--run", p(&run), "--out", p(&input), "--overwrite"], &["is an input"]);
        assert_eq!(std::fs::read(&input).unwrap(), before, "{} was touched", input.display());
    }
    refused(&["eval", "--run", p(&run), "--data", p(&world), "--json", p(&run.join("config.toml"))], &["is an input"]);

    // export --onnx: needs a dataset (the calibration), never overwrites a model or --check
    // files unasked, names an unknown sample.
    let onnx = run.join("model.onnx");
    let check = run.join("check");
    ok(&["export", "--onnx", "--run", p(&run), "--data", p(&world), "--split", "train", "--out", p(&onnx), "--check", p(&check)]);
    assert!(check.join("input.npy").is_file() && check.join("logits.npy").is_file());
    refused(&["export", "--onnx", "--run", p(&run), "--data", p(&world), "--split", "train", "--out", p(&onnx)], &["already exists"]);
    let other = run.join("other.onnx");
    refused(
        &["export", "--onnx", "--run", p(&run), "--data", p(&world), "--split", "train", "--out", p(&other), "--check", p(&check)],
        &["input.npy", "already exists"],
    );
    refused(
        &["export", "--onnx", "--run", p(&run), "--data", p(&world), "--split", "train", "--out", p(&other), "--sample", "nope"],
        &["--sample nope", "train split"],
    );
    assert!(!other.exists());
    let o = bdc(&["export", "--onnx", "--run", p(&run), "--out", p(&other)]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--data"));

    // score: saved predictions give the same mIoU and RayIoU as eval; a missing or mis-shaped
    // prediction is named.
    let preds = tmp("preds");
    let (eval_json, score_json) = (run.join("eval.json"), run.join("score.json"));
    let common = ["--data", p(&world), "--split", "train", "--metric", "both"];
    ok(&[&["eval", "--run", p(&run), "--save-predictions", p(&preds), "--json", p(&eval_json)][..], &common].concat());
    ok(&[&["score", "--predictions", p(&preds), "--json", p(&score_json)][..], &common].concat());
    let read = |f: &Path| -> serde_json::Value { serde_json::from_str(&std::fs::read_to_string(f).unwrap()).unwrap() };
    let (e, s) = (read(&eval_json), read(&score_json));
    for k in ["mIoU", "objects_mIoU", "RayIoU", "RayIoU@1", "RayIoU@4", "ray_iou_per_class_at_1_2_4m", "confusion"] {
        assert!(e[k] == s[k] && !e[k].is_null(), "{k}: eval {} score {}", e[k], s[k]);
    }
    refused(&[&["score", "--predictions", p(&preds), "--json", p(&score_json)][..], &common].concat(), &["already exists", "--overwrite"]);
    let one = std::fs::read_dir(&preds).unwrap().next().unwrap().unwrap().path();
    let moved = preds.join("moved.npz");
    std::fs::rename(one.join("pred.npz"), &moved).unwrap();
    refused(&[&["score", "--predictions", p(&preds)][..], &common].concat(), &["no prediction for sample", "pred.npz"]);
    std::fs::write(one.join("pred.npz"), b"PK\x03\x04 not really").unwrap();
    refused(&[&["score", "--predictions", p(&preds)][..], &common].concat(), &["pred.npz"]);
    let small = bdc_data::occ3d::Occ3dLabels { dims: [2, 2, 2], semantics: vec![17; 8], mask_lidar: vec![1; 8], mask_camera: vec![1; 8] };
    small.save(&one.join("pred.npz")).unwrap();
    refused(&[&["score", "--predictions", p(&preds)][..], &common].concat(), &["pred.npz", "[2, 2, 2]"]);
    refused(&["score", "--predictions", p(&preds), "--data", p(&world), "--metric", "ray"], &["--metric ray"]);

    // infer: thread counts capped, outputs guarded, corrupt files refused without a panic.
    refused(&["infer", "--model", p(&model), "--data", p(&world), "--threads", "100000"], &["--threads 100000", "at most"]);
    refused(&["infer", "--model", p(&model), "--data", p(&world), "--out", p(&world)], &["holds", "input"]);
    let out = ok(&["infer", "--model", p(&model), "--data", p(&world), "--threads", "2"]);
    assert!(out.contains("mIoU"), "{out}");
    let bytes = std::fs::read(&model).unwrap();
    let cut = run.join("cut.bdc");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    refused(&["infer", "--model", p(&cut), "--data", p(&world)], &["cut.bdc", "truncated"]);
    let flipped = run.join("flipped.bdc");
    let mut b = bytes.clone();
    let i = b.len() - 1000;
    b[i] ^= 0x40;
    std::fs::write(&flipped, &b).unwrap();
    refused(&["infer", "--model", p(&flipped), "--data", p(&world)], &["flipped.bdc", "checksum"]);

    // The thread-pool size from the environment is capped like the flags.
    let o = Command::new(env!("CARGO_BIN_EXE_bdc-occ"))
        .args(["cost", "--config", p(&config)])
        .env("RAYON_NUM_THREADS", "100000")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && err.contains("RAYON_NUM_THREADS"), "{err}");

    // Forced engine paths: an unknown name or a path this CPU lacks is refused, not run on
    // another path in silence.
    let o = Command::new(env!("CARGO_BIN_EXE_bdc-occ"))
        .args(["cost", "--config", p(&config)])
        .env("BDC_ENGINE_ISA", "avx9000")
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && err.contains("BDC_ENGINE_ISA=avx9000"), "{err}");
    for isa in [bdc_engine::Isa::Avx2, bdc_engine::Isa::Avx512, bdc_engine::Isa::Amx] {
        if !isa.supported() {
            refused(&["infer", "--model", p(&model), "--data", p(&world), "--isa", isa.name()], &["cannot run the", isa.name()]);
        }
    }

    // Every file a command reads is an input: no output lands inside the dataset.
    refused(
        &[&["score", "--predictions", p(&preds), "--json", p(&world.join("score.json")), "--overwrite"][..], &common].concat(),
        &["input folder"],
    );
    refused(&["eval", "--run", p(&run), "--data", p(&world), "--json", p(&world.join("splits.json")), "--overwrite"], &["input folder"]);
    refused(&["eval", "--run", p(&run), "--data", p(&world), "--save-predictions", p(&world.join("preds"))], &["input folder"]);
    refused(
        &[
            "export",
            "--onnx",
            "--run",
            p(&run),
            "--data",
            p(&world),
            "--split",
            "train",
            "--out",
            p(&run.join("x.onnx")),
            "--check",
            p(&world.join("check")),
        ],
        &["input folder"],
    );
    // Only regular files are ever replaced: a FIFO stays a FIFO.
    let fifo = run.join("a.fifo");
    if Command::new("mkfifo").arg(&fifo).status().is_ok_and(|s| s.success()) {
        refused(&["export", "--run", p(&run), "--out", p(&fifo), "--overwrite"], &["not a regular file"]);
        assert!(std::fs::symlink_metadata(&fifo).map(|m| !m.is_file()).unwrap_or(false), "the FIFO was replaced");
    } else {
        eprintln!("skipped the FIFO case: no mkfifo on this system");
    }
    // viz with predictions of another dataset renders nothing: an error, not "rendered 0".
    let other_world = tmp("other-world");
    ok(&["synth", "--out", p(&other_world), "--scenes", "2", "--samples-per-scene", "2", "--seed", "9"]);
    refused(
        &["viz", "--data", p(&other_world), "--predictions", p(&preds), "--split", "train", "--out", p(&tmp("viz"))],
        &["holds no prediction"],
    );
    // demo refuses a folder that is not a demo's; ablate a --configs-from folder that is absent.
    refused(&["demo", "--out", p(&other_world)], &["not a demo's folder"]);
    refused(
        &["ablate", "--data", p(&world), "--out", p(&tmp("study")), "--configs-from", p(&tmp("nowhere"))],
        &["--configs-from", "no such folder"],
    );
    // A truncated camera image and an absurd ego translation are named, not used.
    for jpeg in std::fs::read_dir(other_world.join("samples/CAM_FRONT")).unwrap() {
        let jpeg = jpeg.unwrap().path();
        let bytes = std::fs::read(&jpeg).unwrap();
        std::fs::write(&jpeg, &bytes[..bytes.len() * 2 / 3]).unwrap();
    }
    refused(&["eval", "--run", p(&run), "--data", p(&other_world), "--split", "train"], &["truncated JPEG", "CAM_FRONT"]);
    let poses = other_world.join("v1.0-synth/ego_pose.json");
    let text = std::fs::read_to_string(&poses).unwrap();
    let mut v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v[0]["translation"][0] = serde_json::json!(1e300);
    std::fs::write(&poses, serde_json::to_string(&v).unwrap()).unwrap();
    refused(&["eval", "--run", p(&run), "--data", p(&other_world), "--split", "train"], &["ego_pose", "beyond"]);

    // A config typo: named, with the correction.
    let typo = tmp("run.typo.toml");
    std::fs::write(&typo, std::fs::read_to_string(&config).unwrap().replace("base_channels", "base_channel")).unwrap();
    refused(&["cost", "--config", p(&typo)], &["base_channel", "did you mean `base_channels`"]);
}

/// `bench`'s choices are checked before anything is timed: an unknown path or one this CPU
/// lacks, a round count out of range, bf16 on a path without a bf16 GEMM; and `--ours-only`
/// times our side of `--peers` (no peer engines needed) with the CPU named in every record.
#[test]
fn bench_checks_its_choices_and_names_the_cpu() {
    refused(&["bench", "--isa", "avx9000"], &["--isa avx9000", "expected scalar, avx2, avx512 or amx"]);
    refused(&["bench", "--peers", "--rounds", "0"], &["--rounds 0"]);
    refused(&["bench", "--peers", "--rounds", "21"], &["--rounds 21"]);
    refused(&["bench", "--ours-only"], &["--ours-only", "--peers"]);
    if bdc_engine::fconv::Precision::Bf16.supported() && bdc_engine::Isa::Avx2.supported() {
        refused(&["bench", "--precision", "bf16", "--isa", "avx2"], &["--isa avx2", "no bf16 GEMM"]);
    } else if !bdc_engine::fconv::Precision::Bf16.supported() {
        refused(&["bench", "--precision", "bf16"], &["--precision bf16"]);
    }
    let o = bdc(&["bench", "--threads", "1", "--min-seconds", "0.01", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let records: serde_json::Value = serde_json::from_slice(&o.stdout).expect("--json prints only JSON on stdout");
    let cpu = bdc_engine::cpu::Cpu::get().describe();
    let records = records.as_array().expect("a list of records");
    assert!(!records.is_empty());
    for r in records {
        assert_eq!(r["cpu"].as_str(), Some(cpu.as_str()), "{r}");
    }
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains(&format!("CPU: {cpu}")) && err.contains("kernels: "), "the header names the CPU and the kernels:\n{err}");
}

/// The detector through the command line: `train`, `eval --results` (the devkit's results
/// file, never overwritten unasked), `load` of its checkpoint, `export` and `infer`; the options
/// of the other task are refused by name.
#[test]
fn the_detector_commands_run_and_refuse_the_other_tasks_options() {
    let world = tmp("det-world");
    ok(&["synth", "--out", p(&world), "--scenes", "2", "--samples-per-scene", "2"]);
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bevdet-bdc-t.toml");
    let run = tmp("det-run");
    ok(&["train", "--config", p(&config), "--data", p(&world), "--out", p(&run), "--epochs", "1", "--batch", "2"]);
    let results = tmp("det-results.json");
    let out = ok(&["eval", "--run", p(&run), "--data", p(&world), "--results", p(&results)]);
    assert!(out.contains("mAP") && out.contains("NDS"), "{out}");
    assert!(results.is_file());
    refused(&["eval", "--run", p(&run), "--data", p(&world), "--results", p(&results)], &["--results", "--overwrite"]);
    refused(&["eval", "--run", p(&run), "--data", p(&world), "--save-predictions", p(&tmp("x"))], &["occupancy options", "--results"]);
    let scored = ok(&["score", "--task", "det", "--data", p(&world), "--predictions", p(&results)]);
    assert!(scored.contains("NDS"), "{scored}");
    let ckpt = run.join("epoch_0001/checkpoint.safetensors");
    let loaded = ok(&["load", "--config", p(&config), "--checkpoint", p(&ckpt)]);
    assert!(loaded.contains("loaded"), "{loaded}");
    let occ = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t.toml");
    refused(&["load", "--config", p(&occ), "--checkpoint", p(&ckpt)], &["loading", "into"]);
    let model = tmp("det.bdc");
    ok(&["export", "--run", p(&run), "--out", p(&model)]);
    let inferred = ok(&["infer", "--model", p(&model), "--data", p(&world)]);
    assert!(inferred.contains("NDS"), "{inferred}");
    // ONNX: the six maps as outputs; `--check` writes them beside the input, never over old ones.
    let (onnx, check) = (tmp("det.onnx"), tmp("det-check"));
    let exported = ok(&["export", "--run", p(&run), "--onnx", "--data", p(&world), "--out", p(&onnx), "--check", p(&check)]);
    assert!(exported.contains("heatmap") && check.join("heatmap.npy").is_file() && check.join("input.npy").is_file(), "{exported}");
    refused(
        &["export", "--run", p(&run), "--onnx", "--data", p(&world), "--out", p(&tmp("det2.onnx")), "--check", p(&check)],
        &["--check"],
    );
    refused(&["check-engine", "--run", p(&run), "--data", p(&world), "--stages", "1"], &["--stages", "detector"]);
    refused(&["demo", "--task", "segmentation", "--out", p(&tmp("d"))], &["--task", "occ", "det"]);
    refused(&["demo", "--task", "det", "--stereo", "--out", p(&tmp("d2"))], &["--stereo"]);
}
