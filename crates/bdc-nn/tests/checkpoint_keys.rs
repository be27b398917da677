//! Our module tree for the shipped configs yields exactly the state-dict keys (names, shapes,
//! order) of the authors' real checkpoints, dumped in `shared/spec/keys/`.
use bdc_nn::burn::tensor::Device;
use bdc_nn::net::{BevDetOcc, NetConfig};
use bdc_nn::state_dict::module_keys;
use std::path::PathBuf;

fn repo(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..").join(rel)
}

fn check(config: &str, keys: &str) {
    let cfg = NetConfig::from_file(&repo(&format!("configs/{config}.toml"))).unwrap();
    let net = BevDetOcc::new(&cfg.model, &Device::flex()).unwrap();
    let ours: Vec<String> = module_keys(&net).into_iter().map(|(k, s)| format!("{k}\t{s:?}")).collect();
    let text = std::fs::read_to_string(repo(&format!("../shared/spec/keys/{keys}.keys.txt"))).unwrap();
    let theirs: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let first_diff = ours.iter().zip(&theirs).position(|(a, b)| a != b);
    assert!(
        ours.len() == theirs.len() && first_diff.is_none(),
        "{config}: {} keys vs {} in {keys}; first difference at {:?}: ours {:?} theirs {:?}",
        ours.len(),
        theirs.len(),
        first_diff,
        first_diff.map(|i| &ours[i]),
        first_diff.map(|i| theirs[i])
    );
}

#[test]
fn flashocc_r50_keys() {
    check("flashocc-r50", "flashocc-r50");
}

#[test]
fn bdc_b_keys() {
    check("bdc-b", "flashocc-r50_BDC-B");
}

#[test]
fn bdc_t_keys() {
    check("bdc-t", "flashocc-r50_BDC-T");
}

#[test]
fn bbcu_and_bisrnet_keys() {
    check("bbcu-b", "flashocc-r50_BBCU-B");
    check("bbcu-t", "flashocc-r50_BBCU-T");
    check("bisrnet-b", "flashocc-r50_BiSRNet-B");
    check("bisrnet-t", "flashocc-r50_BiSRNet-T");
}
