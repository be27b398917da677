//! The image encoder (ResNet backbone, float CustomFPN neck): the real checkpoint's key lists,
//! and parity with the authors' network on the whole-network fixtures' intermediates.
use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
use bdc_nn::net::{CustomFpn, ResNet, ResNetConfig};
use bdc_nn::state_dict::{load, module_keys, LoadMode, StateDict};
use std::path::PathBuf;

fn shared(rel: &str) -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared").join(rel);
    assert!(p.exists(), "{} not found", p.display());
    p
}

#[test]
fn resnet50_keys_are_the_checkpoint_keys_in_order() {
    let net = ResNet::new(&ResNetConfig::resnet50(), &Device::flex()).unwrap();
    let ours: Vec<String> = module_keys(&net).into_iter().map(|(k, s)| format!("img_backbone.{k}\t{s:?}")).collect();
    let text = std::fs::read_to_string(shared("spec/keys/flashocc-r50.keys.txt")).unwrap();
    let theirs: Vec<String> = text.lines().filter(|l| l.starts_with("img_backbone.")).map(str::to_string).collect();
    assert_eq!(theirs.len(), 318, "spec §5: 318 backbone keys");
    assert_eq!(ours, theirs);
}

#[test]
fn backbone_matches_the_authors_network_on_fixtures() {
    let device = Device::flex();
    for name in ["net_fp_flashocc", "net_bdc_t"] {
        let pth = bdc_nn::fixtures_root().join(format!("{name}.pth"));
        let weights = StateDict::from_pth_key(&pth, Some("state_dict")).unwrap().sub("img_backbone");
        let inputs = StateDict::from_pth_key(&pth, Some("inputs")).unwrap();
        let outputs = StateDict::from_pth_key(&pth, Some("outputs")).unwrap();
        let cfg = ResNetConfig { base_channels: 4, ..ResNetConfig::resnet50() };
        let (net, _) = load(ResNet::new(&cfg, &device).unwrap(), &weights, LoadMode::Strict, &device).unwrap();
        let imgs = inputs.get("imgs").unwrap();
        let [b, n, c, h, w] = [imgs.shape[0], imgs.shape[1], imgs.shape[2], imgs.shape[3], imgs.shape[4]];
        let x = Tensor::<4>::from_data(TensorData::new(imgs.values.clone(), [b * n, c, h, w]), &device);
        let feats = net.forward(x);
        assert_eq!(feats.len(), 2);
        for (i, f) in feats.into_iter().enumerate() {
            let reference = outputs.get(&format!("img_backbone.{i}")).unwrap();
            assert_eq!(f.dims().to_vec(), reference.shape, "{name} stage {i}");
            let got = f.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
            // Whole-network tolerance of the fixtures README §5: abs 2e-3 + rel 2e-3.
            let worst = got.iter().zip(&reference.values).map(|(g, r)| (g - r).abs() - (2e-3 + 2e-3 * r.abs())).fold(f32::MIN, f32::max);
            assert!(worst <= 0.0, "{name} img_backbone.{i}: out of tolerance by {worst}");
        }
    }
}

#[test]
fn float_image_neck_matches_the_authors_network() {
    let device = Device::flex();
    let pth = bdc_nn::fixtures_root().join("net_fp_flashocc.pth");
    let sd = StateDict::from_pth_key(&pth, Some("state_dict")).unwrap();
    let outputs = StateDict::from_pth_key(&pth, Some("outputs")).unwrap();
    let (neck, _) = load(CustomFpn::new(&[64, 128], 16, &device).unwrap(), &sd.sub("img_neck"), LoadMode::Strict, &device).unwrap();
    let feat = |k: &str| {
        let e = outputs.get(k).unwrap();
        Tensor::<4>::from_data(TensorData::new(e.values.clone(), [e.shape[0], e.shape[1], e.shape[2], e.shape[3]]), &device)
    };
    let y = neck.forward(vec![feat("img_backbone.0"), feat("img_backbone.1")]);
    let reference = outputs.get("neck").unwrap();
    assert_eq!(y.dims().to_vec(), reference.shape);
    let got = y.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
    let worst = got.iter().zip(&reference.values).map(|(g, r)| (g - r).abs() - (2e-3 + 2e-3 * r.abs())).fold(f32::MIN, f32::max);
    assert!(worst <= 0.0, "neck out of tolerance by {worst}");
    let keys: Vec<String> = bdc_nn::state_dict::module_keys(&CustomFpn::new(&[1024, 2048], 256, &device).unwrap())
        .into_iter()
        .map(|(k, s)| format!("img_neck.{k}\t{s:?}"))
        .collect();
    let text = std::fs::read_to_string(shared("spec/keys/flashocc-r50.keys.txt")).unwrap();
    let theirs: Vec<String> = text.lines().filter(|l| l.starts_with("img_neck.")).map(str::to_string).collect();
    assert_eq!(keys, theirs);
}
