//! `bdc-occ ablate`: the rows each study derives from a base config, the paired statistics, and
//! a study killed part-way that, continued, ends with exactly the results of an uninterrupted one.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_occ::ablate::{mean_sd, paired, rows, verdict, Study};
use bdc_occ::demo::DEMO_CONFIG;
use scratch::scratch;
use std::path::Path;
use std::process::Command;

fn tmp(name: &str) -> scratch::Scratch {
    scratch(name)
}

#[test]
fn every_study_derives_its_rows_from_the_base_and_shares_identical_networks() {
    let all = rows(&[Study::Units, Study::Kernels, Study::Families], DEMO_CONFIG).unwrap();
    assert_eq!(all.len(), 4 + 4 + 11);
    let slugs: std::collections::BTreeSet<&str> = all.iter().map(|r| r.slug.as_str()).collect();
    // V1 3→1 is V1; BDC-T (the demo's V3 at -T) is V3.
    assert_eq!(slugs.len(), 17, "{slugs:?}");
    let by = |label: &str| all.iter().find(|r| r.label == label).unwrap_or_else(|| panic!("no row {label}"));
    assert_eq!(by("V1 3→1").slug, by("BDC-V1").slug);
    assert_eq!(by("BDC-T").slug, by("BDC-V3").slug);
    // Families: every binarized place in the family, the image neck as the level says.
    let m = &by("BiSRNet-B").config.model;
    assert_eq!(m.img_neck.kind, "CustomFPN");
    assert_eq!(m.img_bev_encoder_backbone.kind, "BinaryResNetBiSRNetDown");
    assert_eq!(m.occ_head().unwrap().kind, "BEVOCCHead2DBiSRNet");
    let m = &by("ReActNet-T").config.model;
    assert_eq!((m.img_neck.kind.as_str(), m.img_bev_encoder_backbone.kind.as_str()), ("Binary_CustomFPN_ReActNet", "BinaryResNetReActNet"));
    let m = &by("FlashOcc (float)").config.model;
    assert_eq!((m.img_bev_encoder_neck.kind.as_str(), m.occ_head().unwrap().kind.as_str()), ("FPN_LSS", "BEVOCCHead2D"));
    assert!(m.bdc.is_none());
    // Units and kernels: the unit options written out in full.
    let b = by("BDC-V0").config.model.bdc.clone().unwrap();
    assert_eq!((b.variant.as_deref(), b.kernels.as_deref()), (Some("V0"), Some("3")));
    let b = by("V1 3→3→1").config.model.bdc.clone().unwrap();
    assert_eq!((b.variant.as_deref(), b.kernels.as_deref()), (Some("V1"), Some("3->3->1")));
    // The paper's numbers ride along.
    assert_eq!((by("BDC-V3").paper_miou, by("BiMatting-T").paper_miou), (Some(37.20), Some(30.58)));
    // A float base has no BDC unit to ablate.
    let float = DEMO_CONFIG
        .replace("Binary_CustomFPN_BDC", "CustomFPN")
        .replace("BinaryResNetBDCDown", "CustomResNet")
        .replace("Binary_FPN_LSS_BDC_Up", "FPN_LSS")
        .replace("BEVOCCHead2DBDC", "BEVOCCHead2D");
    let e = rows(&[Study::Units], &float).unwrap_err();
    assert!(format!("{e:#}").contains("must be a BDC network"), "{e:#}");
    assert_eq!(rows(&[Study::Families], &float).unwrap().len(), 11);
    assert!(Study::parse_list("units,nope").is_err());
    assert_eq!(Study::parse_list("all").unwrap().len(), 3);
}

#[test]
fn paired_differences_tell_signal_from_seed_noise() {
    let (m, sd) = mean_sd(&[1.0, 2.0, 3.0]);
    assert!((m - 2.0).abs() < 1e-12 && (sd - 1.0).abs() < 1e-12);
    // A constant lead of 1 point on every seed, though each row varies by 5 between seeds.
    let a = [(0, 30.0), (1, 35.0), (2, 40.0)];
    let b = [(0, 29.0), (1, 34.1), (2, 38.9)];
    let p = paired(&a, &b).unwrap();
    assert!(p.exceeds_spread && (p.mean - 1.0).abs() < 0.1, "{p:?}");
    assert!(verdict("A", "B", 0.5, &p).contains("holds, the difference exceeds"));
    // Differences that flip sign between seeds.
    let c = [(0, 31.0), (1, 33.0), (2, 40.5)];
    let p = paired(&a, &c).unwrap();
    assert!(!p.exceeds_spread, "{p:?}");
    assert!(verdict("A", "C", 0.5, &p).contains("within the seed-to-seed spread"));
    // Only seeds both rows have are paired; none in common gives nothing.
    assert_eq!(paired(&a, &[(1, 30.0)]).unwrap().diffs, vec![5.0]);
    assert!(paired(&a, &[(7, 30.0)]).is_none());
    // Three seeds need |Δ| > 4.30 SE (Student's t, 2 degrees of freedom), not 2 SE.
    let p = paired(&[(0, 1.0), (1, 2.0), (2, 2.5)], &[(0, 0.0), (1, 0.0), (2, 0.0)]).unwrap();
    assert!(!p.exceeds_spread, "mean 1.83, SE 0.44: t 4.2 < 4.30");
    assert!(paired(&[(0, 1.0), (1, 2.0), (2, 2.0)], &[(0, 0.0), (1, 0.0), (2, 0.0)]).unwrap().exceeds_spread);
    assert!(verdict("A", "D", 0.5, &paired(&a, &[(1, 30.0)]).unwrap()).contains("one seed"));
}

fn bdc() -> Command {
    Command::new(env!("CARGO_BIN_EXE_bdc-occ"))
}

fn study(world: &Path, out: &Path) -> Command {
    let mut c = bdc();
    c.args(["ablate", "--study", "units", "--seeds", "2", "--epochs", "2", "--no-rayiou", "--data"]).arg(world).arg("--out").arg(out);
    c
}

fn results(out: &Path) -> serde_json::Value {
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    v["data"] = serde_json::Value::Null;
    v
}

fn in_process(world: &Path, out: &Path, faults: bdc_occ::run_dir::Faults) -> bdc_occ::ablate::AblateOptions {
    bdc_occ::ablate::AblateOptions {
        studies: vec![Study::Units],
        data: world.to_path_buf(),
        out: out.to_path_buf(),
        seeds: 2,
        epochs: 2,
        budget_seconds: None,
        base_config: DEMO_CONFIG.to_string(),
        configs_from: None,
        batch: 2,
        lr: 2e-3,
        rayiou: false,
        quiet: true,
        faults,
    }
}

fn scored_files(out: &Path) -> Vec<std::path::PathBuf> {
    let Ok(dir) = std::fs::read_dir(out.join("evals")) else { return Vec::new() };
    let mut v: Vec<_> = dir.map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|x| x == "json")).collect();
    v.sort();
    v
}

#[test]
fn a_killed_study_continues_to_the_results_of_an_uninterrupted_one() {
    let world = tmp("world");
    let o = bdc().args(["synth", "--scenes", "4", "--samples-per-scene", "2", "--out"]).arg(&world).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let whole = tmp("whole");
    let o = study(&world, &whole).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let expected = results(&whole);
    let runs = expected["studies"][0]["rows"].as_array().unwrap();
    assert_eq!(runs.len(), 4);
    assert!(runs.iter().all(|r| r["mIoU_per_seed"].as_array().unwrap().len() == 2), "{expected}");
    assert_eq!(expected["studies"][0]["pairs"].as_array().unwrap().len(), 3);

    // The same study in-process, its filesystem steps counted and named: the windows a kill
    // can land in are then hit on purpose, each in a fresh folder, and continued.
    let counted = tmp("counted");
    let faults = bdc_occ::run_dir::Faults::counting();
    bdc_occ::ablate::run(&in_process(&world, &counted, faults.clone())).unwrap();
    let miou = |v: &serde_json::Value| -> Vec<serde_json::Value> {
        v["studies"][0]["rows"].as_array().unwrap().iter().map(|r| r["mIoU_per_seed"].clone()).collect()
    };
    assert_eq!(miou(&results(&counted)), miou(&expected), "the in-process study differs from the command's");
    let steps = faults.steps();
    // The windows: a later run's creation (only `run.tmp` exists: the
    // continuation once refused that folder), a metric append, a commit renamed into place
    // whose folder flush fails (done, but reported failed), the marker of a trained run, and
    // the scores of a run.
    let nth_where = |what: &str, n: usize, hit: &dyn Fn(&str) -> bool| {
        steps
            .iter()
            .enumerate()
            .filter(|(_, s)| hit(s))
            .nth(n)
            .map(|(i, _)| i)
            .unwrap_or_else(|| panic!("no step {what} #{n} in {steps:?}"))
    };
    let nth = |name: &str, n: usize| nth_where(name, n, &|s| s == name);
    let windows = [
        nth("create run.tmp", 3),
        nth("append to metrics.jsonl", 5),
        nth("flush the run folder", 4),
        nth("flush seed1.tmp", 1),
        nth_where("the rename of a run's scores", 1, &|s| s.starts_with("rename ") && s.ends_with("-seed0.json into place")),
    ];
    for (k, &step) in windows.iter().enumerate() {
        let cut = tmp(&format!("cut-{k}"));
        let e = bdc_occ::ablate::run(&in_process(&world, &cut, bdc_occ::run_dir::Faults::at(step))).unwrap_err();
        assert!(format!("{e:#}").contains(&format!("injected fault at step {step}")), "{}: {e:#}", steps[step]);
        let before = scored_files(&cut);
        let kept: Vec<Vec<u8>> = before.iter().map(|p| std::fs::read(p).unwrap()).collect();
        let o = study(&world, &cut).output().unwrap();
        assert!(o.status.success(), "after a fault at {} (step {step}): {}", steps[step], String::from_utf8_lossy(&o.stderr));
        // Finished runs were not rerun, and the numbers are those of the uninterrupted study.
        for (p, bytes) in before.iter().zip(&kept) {
            assert_eq!(&std::fs::read(p).unwrap(), bytes, "{} was rewritten", p.display());
        }
        let got = results(&cut);
        assert_eq!(miou(&got), miou(&expected), "after a fault at {} (step {step})", steps[step]);
    }
    let cut = counted;

    // Continuing with other settings, or into a foreign folder, is refused.
    let o = bdc()
        .args(["ablate", "--study", "units", "--seeds", "2", "--epochs", "3", "--data"])
        .arg(&world)
        .arg("--out")
        .arg(&cut)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && err.contains("--epochs (was 2)"), "{err}");
    let o = bdc().args(["ablate", "--study", "units", "--data"]).arg(&world).arg("--out").arg(&world).output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.code() == Some(1) && err.contains("holds no study"), "{err}");
}
