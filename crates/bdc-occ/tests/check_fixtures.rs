//! `check-fixtures` over the golden fixtures of `../shared/fixtures`: every unit, module and
//! gradient fixture must pass; whole networks may only be skipped, never passed by default.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_occ::fixtures::{check_all, check_one, Outcome};
use scratch::scratch;
use std::path::{Path, PathBuf};

fn fixtures_dir() -> PathBuf {
    let dir = bdc_nn::fixtures_root();
    assert!(dir.is_dir(), "fixtures folder {} not found (set BDC_FIXTURES)", dir.display());
    dir
}

#[test]
fn every_fixture_passes_whole_networks_included() {
    let dir = fixtures_dir();
    let mut out = Vec::new();
    let (passed, failed, skipped) = check_all(std::slice::from_ref(&dir), &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    assert_eq!(failed, 0, "failures:\n{text}");
    assert_eq!(skipped, 0, "nothing may be skipped:\n{text}");
    let jsons = std::fs::read_dir(&dir).unwrap().filter(|e| e.as_ref().unwrap().path().extension().is_some_and(|x| x == "json")).count();
    assert_eq!(passed, jsons, "every fixture is run\n{text}");
    assert!(text.trim_end().ends_with(&format!("{passed} passed, 0 failed")));
    assert!(text.lines().any(|l| l.starts_with("ok") && l.contains("net_bdc_t ")), "{text}");
}

fn copy_fixture(name: &str, to: &Path) -> PathBuf {
    let dir = fixtures_dir();
    std::fs::create_dir_all(to).unwrap();
    for ext in ["json", "pth"] {
        std::fs::copy(dir.join(format!("{name}.{ext}")), to.join(format!("{name}.{ext}"))).unwrap();
    }
    to.join(format!("{name}.json"))
}

#[test]
fn a_wrong_module_description_fails() {
    let tmp = scratch("wrong");
    let json = copy_fixture("bdc_unit_c16_s1_bn", &tmp);
    // Claim the unit has no BN: the state dict then has unexpected keys.
    let text = std::fs::read_to_string(&json).unwrap().replace("\"with_bn\": true", "\"with_bn\": false");
    std::fs::write(&json, text).unwrap();
    let r = check_one(&json);
    match r.outcome {
        Outcome::Failed(why, _) => assert!(why.contains("unexpected key"), "{why}"),
        other => panic!("must fail, got {other:?}"),
    }
}

#[test]
fn a_perturbed_reference_fails_and_a_corrupt_file_is_reported() {
    let tmp = scratch("bad");
    let json = copy_fixture("bisrnet_unit_c8_s1_odd", &tmp);
    let pth = json.with_extension("pth");
    let mut bytes = std::fs::read(&pth).unwrap();
    bytes.truncate(bytes.len() / 2);
    std::fs::write(&pth, bytes).unwrap();
    match check_one(&json).outcome {
        Outcome::Failed(why, _) => assert!(why.contains("bisrnet_unit_c8_s1_odd.pth"), "{why}"),
        other => panic!("must fail, got {other:?}"),
    }
    // Tighten the tolerance to zero: the fp32 reference cannot be met bit-exactly everywhere,
    // so the checker must report violations rather than pass.
    let json = copy_fixture("bbcu_unit_c16_s1", &tmp);
    let text = std::fs::read_to_string(&json).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let mut v = v;
    v["tolerance"] = serde_json::json!({"abs": 0.0, "rel": 0.0});
    std::fs::write(&json, serde_json::to_string(&v).unwrap()).unwrap();
    assert!(matches!(check_one(&json).outcome, Outcome::Failed(..)));
}

#[test]
fn the_engine_passes_every_eval_fixture_on_every_isa() {
    use bdc_occ::fixtures::{check_all_with, Runner};
    let dir = fixtures_dir();
    let mut out = Vec::new();
    let (passed, failed, _) = check_all_with(std::slice::from_ref(&dir), &Runner::Engine, &mut out).unwrap();
    let text = String::from_utf8(out).unwrap();
    assert_eq!(failed, 0, "failures:\n{text}");
    let names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter_map(|n| n.strip_suffix(".json").map(str::to_string))
        .collect();
    let must: Vec<&String> = names.iter().filter(|n| !n.starts_with("grad_")).collect();
    assert!(must.len() >= 60, "{must:?}");
    for n in &must {
        assert!(text.lines().any(|l| l.starts_with("ok") && l.split_whitespace().nth(1) == Some(n.as_str())), "{n} must pass:\n{text}");
    }
    assert!(passed >= must.len());
}
