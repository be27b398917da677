//! Every shipped config builds and runs: each is shrunk to the fixtures' reduced geometry
//! (their `model` with our config's part types and `with_bn`), loaded with nothing but its own
//! fresh weights, and run on a fixture's real camera inputs.
use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
use bdc_nn::net::{BevDetOcc, NetConfig};
use bdc_nn::state_dict::StateDict;
use bdc_occ::fixtures::geometry_from_inputs;
use std::path::PathBuf;

#[test]
fn every_config_runs_at_reduced_size() {
    let fixture: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bdc_nn::fixtures_root().join("net_bdc_t.json")).unwrap()).unwrap();
    let reduced = NetConfig::from_fixture_args(&fixture["args"]).unwrap();
    let inputs = StateDict::from_pth_key(&bdc_nn::fixtures_root().join("net_bdc_t.pth"), Some("inputs")).unwrap();
    let geometry = geometry_from_inputs(&inputs).unwrap();
    let imgs = inputs.get("imgs").unwrap();
    let s = imgs.shape.clone();
    let device = Device::flex();
    let configs = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut seen = 0;
    for entry in std::fs::read_dir(&configs).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let full = NetConfig::from_file(&path).unwrap();
        // BEVDet-Occ's 3D parts do not fit the fixture's 2D network: tests/train.rs trains it.
        if full.model.is_voxel() {
            continue;
        }
        let m = bdc_occ::fixtures::with_parts_of(&reduced.model, &full.model);
        let net = BevDetOcc::new(&m, &device).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let x = Tensor::<5>::from_data(TensorData::new(imgs.values.clone(), [s[0], s[1], s[2], s[3], s[4]]), &device);
        let out = net.forward(x, &geometry).unwrap();
        assert_eq!(out.logits.dims(), [1, 40, 24, 16, 18], "{}", path.display());
        let v = out.logits.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        assert!(v.iter().all(|x| x.is_finite()), "{}: non-finite logits", path.display());
        seen += 1;
    }
    assert!(seen >= 13, "expected the 13 shipped configs, found {seen}");
}

#[test]
fn the_whole_network_trains_gradients_reach_every_part() {
    // Train mode on the autodiff device: BN uses batch statistics, the STEs carry gradients,
    // and the BEV pooling scatter-add passes them back to the depth net and the image encoder.
    let fixture: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bdc_nn::fixtures_root().join("net_bdc_t.json")).unwrap()).unwrap();
    let cfg = NetConfig::from_fixture_args(&fixture["args"]).unwrap();
    let inputs = StateDict::from_pth_key(&bdc_nn::fixtures_root().join("net_bdc_t.pth"), Some("inputs")).unwrap();
    let geometry = geometry_from_inputs(&inputs).unwrap();
    let imgs = inputs.get("imgs").unwrap();
    let s = imgs.shape.clone();
    let device = Device::flex().autodiff();
    let net = BevDetOcc::new(&cfg.model, &device).unwrap();
    let x = Tensor::<5>::from_data(TensorData::new(imgs.values.clone(), [s[0], s[1], s[2], s[3], s[4]]), &device);
    let out = net.forward(x, &geometry).unwrap();
    let grads = out.logits.powi_scalar(2).mean().backward();
    let g = bdc_nn::state_dict::collect_grads(&net, &grads);
    for key in [
        "img_backbone.conv1.weight",
        "img_neck.fpn_convs.0.move0.k",
        "img_view_transformer.depth_net.weight",
        "img_bev_encoder_backbone.layers.0.0.conv1.binary_conv_relu.0.weight",
        "img_bev_encoder_backbone.layers.0.0.conv1.binary_activation.beta",
        "img_bev_encoder_neck.conv.0.weight",
        "occ_head.final_conv.se_block.fc.0.weight",
        "occ_head.predicter.2.bias",
    ] {
        let e = g.get(key).unwrap_or_else(|| panic!("no gradient for {key}"));
        assert!(e.values.iter().all(|v| v.is_finite()) && e.values.iter().any(|v| *v != 0.0), "{key}: zero or non-finite gradient");
    }
}

#[test]
fn a_batch_of_two_gives_each_sample_its_own_answer() {
    // The fixture's sample twice, the second with flipped BEV augmentation: sample 0 must
    // reproduce the fixture's logits, and sample 1 must differ (its own bda), so no state
    // leaks across the batch in the view transformer or the pooling.
    let fixture: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bdc_nn::fixtures_root().join("net_bdc_t.json")).unwrap()).unwrap();
    let cfg = NetConfig::from_fixture_args(&fixture["args"]).unwrap();
    let pth = bdc_nn::fixtures_root().join("net_bdc_t.pth");
    let inputs = StateDict::from_pth_key(&pth, Some("inputs")).unwrap();
    let outputs = StateDict::from_pth_key(&pth, Some("outputs")).unwrap();
    let weights = StateDict::from_pth_key(&pth, Some("state_dict")).unwrap();
    let device = Device::flex();
    let (net, _) =
        bdc_nn::state_dict::load(BevDetOcc::new(&cfg.model, &device).unwrap(), &weights, bdc_nn::state_dict::LoadMode::Strict, &device)
            .unwrap();
    let mut geometry = geometry_from_inputs(&inputs).unwrap();
    let imgs = inputs.get("imgs").unwrap();
    let s = imgs.shape.clone();
    let mut two = imgs.values.clone();
    two.extend_from_slice(&imgs.values);
    geometry.sensor2egos.push(geometry.sensor2egos[0].clone());
    geometry.ego2globals.push(geometry.ego2globals[0].clone());
    geometry.intrins.push(geometry.intrins[0].clone());
    geometry.post_rots.push(geometry.post_rots[0].clone());
    geometry.post_trans.push(geometry.post_trans[0].clone());
    geometry.bda.push([[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
    let x = Tensor::<5>::from_data(TensorData::new(two, [2, s[1], s[2], s[3], s[4]]), &device);
    let out = net.forward(x, &geometry).unwrap();
    let logits = out.logits.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    let reference = &outputs.get("occ_logits").unwrap().values;
    let n = reference.len();
    let worst = logits[..n].iter().zip(reference).map(|(a, b)| (a - b).abs() - (2e-3 + 2e-3 * b.abs())).fold(f32::MIN, f32::max);
    assert!(worst <= 0.0, "sample 0 out of tolerance by {worst}");
    let differs = logits[n..].iter().zip(reference).filter(|(a, b)| (*a - *b).abs() > 1e-2).count();
    assert!(differs > n / 10, "the flipped sample must differ ({differs} of {n})");
}
