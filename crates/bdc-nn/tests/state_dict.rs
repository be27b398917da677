//! Reading, applying and saving state dicts: the authors' key names, clear errors on bad files.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_nn::burn::tensor::Device;
use bdc_nn::state_dict::{collect, load, module_keys, LoadMode, StateDict};
use bdc_nn::units::{BdcConfig, BdcUnit};
use bdc_nn::NnError;
use scratch::scratch;
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    let dir = bdc_nn::fixtures_root();
    let p = dir.join(name);
    assert!(p.is_file(), "fixture {} not found (set BDC_FIXTURES)", p.display());
    p
}

fn unit(with_bn: bool) -> BdcUnit {
    BdcUnit::new(&BdcConfig::v3(with_bn), 16, 16, 1, &Device::flex()).unwrap()
}

fn tmp(name: &str) -> scratch::Scratch {
    scratch(name)
}

#[test]
fn bdc_unit_keys_are_the_authors_keys() {
    // spec §1.4: 31 tensors with BN, 16 without.
    assert_eq!(module_keys(&unit(true)).len(), 31);
    assert_eq!(module_keys(&unit(false)).len(), 16);
    let sd = StateDict::from_pth_key(&fixture("bdc_unit_c16_s1_bn.pth"), Some("state_dict")).unwrap();
    let ours: Vec<(String, Vec<usize>)> = module_keys(&unit(true));
    let mut theirs: Vec<(String, Vec<usize>)> = sd.entries.iter().map(|(k, e)| (k.clone(), e.shape.clone())).collect();
    let mut sorted = ours.clone();
    sorted.sort();
    theirs.sort();
    assert_eq!(sorted, theirs);
    assert!(ours.iter().any(|(k, s)| k == "binary_conv_relu.1.num_batches_tracked" && s.is_empty()));
}

#[test]
fn nested_state_dict_of_an_mmcv_checkpoint_is_found() {
    // A fixture nests its weights under `state_dict` beside `inputs` / `outputs`.
    let sd = StateDict::from_pth(&fixture("bdc_unit_c16_s1_bn.pth")).unwrap();
    assert!(sd.get("move0.k").is_some());
    assert!(sd.get("x").is_none(), "inputs must not leak into the state dict");
}

#[test]
fn truncated_pth_is_an_error_not_a_panic() {
    let bytes = std::fs::read(fixture("bdc_unit_c16_s1_bn.pth")).unwrap();
    for cut in [0, 10, bytes.len() / 3, bytes.len() - 30] {
        let p = tmp(&format!("truncated_{cut}.pth"));
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let err = StateDict::from_pth(&p).expect_err("truncated file must be refused");
        assert!(matches!(err, NnError::Read { .. } | NnError::Malformed { .. }), "{err}");
        assert!(err.to_string().contains(&p.display().to_string()), "error names the file: {err}");
    }
    let missing = StateDict::from_pth(&tmp("does_not_exist.pth")).unwrap_err();
    assert!(missing.to_string().contains("no such file"), "{missing}");
}

#[test]
fn missing_and_misshaped_keys_are_named_with_both_shapes() {
    let device = Device::flex();
    let mut sd = StateDict::from_pth_key(&fixture("bdc_unit_c16_s1_bn.pth"), Some("state_dict")).unwrap();
    sd.entries.remove("se_block.fc.2.weight");
    match load(unit(true), &sd, LoadMode::Strict, &device) {
        Err(NnError::MissingKey { key, expected }) => {
            assert_eq!(key, "se_block.fc.2.weight");
            assert_eq!(expected, vec![16, 16, 1, 1]);
        }
        other => panic!("expected a missing-key error, got {:?}", other.map(|r| r.1)),
    }
    let mut sd = StateDict::from_pth_key(&fixture("bdc_unit_c16_s1_bn.pth"), Some("state_dict")).unwrap();
    sd.insert("binary_conv_relu.0.weight", vec![16, 8, 3, 3], vec![0.0; 16 * 8 * 9]);
    let err = load(unit(true), &sd, LoadMode::Strict, &device).map(|r| r.1).unwrap_err();
    let text = err.to_string();
    assert!(text.contains("binary_conv_relu.0.weight") && text.contains("[16, 8, 3, 3]") && text.contains("[16, 16, 3, 3]"), "{text}");
    // Matching-only loads the rest and reports what it skipped.
    sd.insert("extra.weight", vec![1], vec![1.0]);
    let (_, report) = load(unit(true), &sd, LoadMode::MatchingOnly, &device).unwrap();
    assert_eq!(report.mismatched.len(), 1);
    assert_eq!(report.unexpected, vec!["extra.weight".to_string()]);
    assert_eq!(report.loaded.len(), 30);
}

#[test]
fn safetensors_round_trip_keeps_values_and_counter_dtype() {
    let device = Device::flex();
    let sd = StateDict::from_pth_key(&fixture("bdc_unit_c16_s1_bn.pth"), Some("state_dict")).unwrap();
    let (module, _) = load(unit(true), &sd, LoadMode::Strict, &device).unwrap();
    let collected = collect(&module);
    assert_eq!(collected.len(), sd.len());
    for (k, e) in &sd.entries {
        assert_eq!(collected.get(k).map(|c| &c.values), Some(&e.values), "{k}");
    }
    let p = tmp("unit.safetensors");
    collected.save_safetensors(&p).unwrap();
    assert!(!p.with_extension("safetensors.tmp").exists(), "temporary file renamed away");
    let back = StateDict::from_safetensors(&p).unwrap();
    assert_eq!(back, collected);
    let counter = back.get("bn_fp.num_batches_tracked").unwrap();
    assert!(counter.integer && counter.shape.is_empty());
    // A corrupt safetensors file is refused.
    let mut bytes = std::fs::read(&p).unwrap();
    bytes.truncate(bytes.len() / 2);
    std::fs::write(&p, bytes).unwrap();
    assert!(StateDict::from_safetensors(&p).is_err());
}

#[test]
fn mmcv_checkpoint_with_meta_and_optimizer_loads_its_state_dict() {
    // `{meta, state_dict, optimizer}` with strings, lists and numbers beside the tensors.
    let ckpt = StateDict::from_pth(&fixture("net_bdc_t_ckpt.pth")).unwrap();
    let plain = StateDict::from_pth_key(&fixture("net_bdc_t.pth"), Some("state_dict")).unwrap();
    assert_eq!(ckpt.len(), 1004, "BDC-T has 1004 state-dict keys");
    assert_eq!(ckpt, plain, "the checkpoint's state_dict is bit-identical to the fixture's");
    assert!(ckpt.get("img_bev_encoder_backbone.layers.0.0.conv1.se_block.fc.0.weight").is_some());
}

/// Values no weight can have are refused in every load mode, naming the tensor: a NaN or an
/// infinity anywhere, a negative running variance.
#[test]
fn non_finite_weights_and_negative_variances_are_refused() {
    let device = Device::flex();
    let good = collect(&unit(true));
    assert!(load(unit(true), &good, LoadMode::Strict, &device).is_ok());
    let weight = good.entries.keys().find(|k| k.ends_with("weight")).unwrap().clone();
    let var = good.entries.keys().find(|k| k.ends_with("running_var")).unwrap().clone();
    for (key, value) in [(&weight, f32::NAN), (&weight, f32::INFINITY), (&weight, f32::NEG_INFINITY), (&var, -0.5)] {
        let mut bad = good.clone();
        let e = bad.entries.get_mut(key).unwrap();
        let last = e.values.len() - 1;
        e.values[last] = value;
        for mode in [LoadMode::Strict, LoadMode::MatchingOnly] {
            let err = load(unit(true), &bad, mode, &device).expect_err("must be refused");
            assert!(matches!(err, NnError::InvalidTensor { .. }), "{err}");
            let msg = err.to_string();
            assert!(msg.contains(key.as_str()) && msg.contains(&last.to_string()), "{msg}");
        }
    }
}
