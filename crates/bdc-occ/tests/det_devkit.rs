//! Our nuScenes detection metric (`bdc-occ score --task det`) against the official devkit's
//! `DetectionEval` on the synthetic world (issue 26): `scripts/check_det_devkit.py` perturbs the
//! ground truth as a detector errs, scores the same results file with both, and fails on any
//! number more than 1e-6 apart.
//!
//! Needs Python with `nuscenes-devkit` (`.ci/run` installs it and sets `BDC_REQUIRE_DEVKIT=1`,
//! where its absence is a failure); elsewhere the test says it skipped.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use std::process::Command;

fn devkit_available() -> bool {
    let ok = Command::new("python3").args(["-c", "import nuscenes.eval.detection.evaluate"]).output().is_ok_and(|o| o.status.success());
    if !ok {
        if std::env::var("BDC_REQUIRE_DEVKIT").as_deref() == Ok("1") {
            panic!("BDC_REQUIRE_DEVKIT=1 but python3 cannot import the nuScenes devkit (pip install nuscenes-devkit)");
        }
        eprintln!(
            "skipped: python3 with nuscenes-devkit not found (pip install nuscenes-devkit; BDC_REQUIRE_DEVKIT=1 makes this a failure)"
        );
    }
    ok
}

#[test]
fn our_detection_metric_equals_the_devkit() {
    if !devkit_available() {
        return;
    }
    let data = scratch::scratch("det-devkit-world");
    let o = SynthOptions { preset: Preset::Tiny, scenes: 3, samples_per_scene: 6, seed: 23, val_fraction: 0.67, test_fraction: 0.0 };
    synthesize(&data, &o, &|_, _| {}).unwrap();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scripts/check_det_devkit.py");
    for seed in ["0", "1", "2"] {
        let out = Command::new("python3")
            .args([script, data.to_str().unwrap(), "--bin", env!("CARGO_BIN_EXE_bdc-occ"), "--seed", seed])
            .output()
            .unwrap();
        let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        eprintln!("seed {seed}: {text}");
        assert!(out.status.success(), "seed {seed}: the devkit and ours disagree:\n{text}");
        assert!(text.contains("numbers compared"), "{text}");
        // Enough boxes that every branch is taken (duplicates, misses, ties, confusions).
        let n: usize =
            text.split(" predicted boxes").next().and_then(|s| s.rsplit('(').next()).and_then(|s| s.trim().parse().ok()).unwrap_or(0);
        assert!(n >= 100, "only {n} predicted boxes:\n{text}");
    }
}
