//! Our module tree for the shipped configs yields exactly the state-dict keys (names, shapes,
//! order) of the authors' real checkpoints, dumped beside the spec (`../shared/spec/keys/`, data the test reads; ARCHITECTURE.md "Spec digest" §5).
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_nn::burn::tensor::Device;
use bdc_nn::net::{BevDetOcc, NetConfig};
use bdc_nn::state_dict::{load, module_keys, LoadMode, StateDict};
use scratch::scratch;
use std::path::PathBuf;

fn repo(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..").join(rel)
}

fn check(config: &str, keys: &str) {
    let cfg = NetConfig::from_file(&repo(&format!("configs/{config}.toml"))).unwrap();
    let net = BevDetOcc::new(&cfg.model, &Device::flex()).unwrap();
    compare(module_keys(&net), config, keys);
}

/// Our keys and shapes against the key list `keys`, in order.
fn compare(module: Vec<(String, Vec<usize>)>, config: &str, keys: &str) {
    let ours: Vec<String> = module.into_iter().map(|(k, s)| format!("{k}\t{s:?}")).collect();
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

fn reduced_bdc_t() -> (BevDetOcc, StateDict) {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bdc_nn::fixtures_root().join("net_bdc_t.json")).unwrap()).unwrap();
    let cfg = NetConfig::from_fixture_args(&json["args"]).unwrap();
    let net = BevDetOcc::new(&cfg.model, &Device::flex()).unwrap();
    let sd = StateDict::from_pth(&bdc_nn::fixtures_root().join("net_bdc_t_ckpt.pth")).unwrap();
    (net, sd)
}

#[test]
fn mmcv_checkpoint_loads_strictly_and_bad_ones_are_refused_clearly() {
    let device = Device::flex();
    let (net, sd) = reduced_bdc_t();
    let (net, report) = load(net, &sd, LoadMode::Strict, &device).unwrap();
    assert_eq!(report.loaded.len(), 1004);
    // Mis-keyed: one key renamed.
    let mut bad = sd.clone();
    let e = bad.entries.remove("occ_head.predicter.2.weight").unwrap();
    bad.entries.insert("occ_head.predictor.2.weight".into(), e);
    let err = load(net, &bad, LoadMode::Strict, &device).map(|_| ()).unwrap_err().to_string();
    assert!(err.contains("occ_head.predicter.2.weight") && err.contains("[288, 32]"), "{err}");
    // Matching-only loads the rest and names both.
    let (net, _) = reduced_bdc_t();
    let (_, report) = load(net, &bad, LoadMode::MatchingOnly, &device).unwrap();
    assert_eq!(report.loaded.len(), 1003);
    assert_eq!(report.unexpected, vec!["occ_head.predictor.2.weight".to_string()]);
    // Truncated checkpoint.
    let bytes = std::fs::read(bdc_nn::fixtures_root().join("net_bdc_t_ckpt.pth")).unwrap();
    let p = scratch("bdc-truncated.pth");
    std::fs::write(&p, &bytes[..bytes.len() * 2 / 3]).unwrap();
    let err = StateDict::from_pth(&p).unwrap_err();
    assert!(err.to_string().contains("bdc-truncated"), "{err}");
}

/// The 4D-stereo configs against the real 4D checkpoints' key lists (562, 1423, 1758 keys).
fn check_4d(config: &str, keys: &str) {
    let cfg = NetConfig::from_file(&repo(&format!("configs/{config}.toml"))).unwrap();
    compare(module_keys(&bdc_nn::net::BevStereo4DOcc::new(&cfg.model, &Device::flex()).unwrap()), config, keys);
}

#[test]
fn flashocc_4d_keys() {
    check_4d("flashocc-r50-4d", "flashocc-r50-4d-stereo");
}

#[test]
fn bdc_b_4d_keys() {
    check_4d("bdc-b-4d", "flashocc-r50-4d-stereo_BDC-B");
}

#[test]
fn bdc_t_4d_keys() {
    check_4d("bdc-t-4d", "flashocc-r50-4d-stereo_BDC-T");
}

/// A detector's expected keys: the occupancy network's of the same parts (`body`, the authors'
/// dumped list) without its `occ_head.*`, the depth net at BEVDet's 59 bins + 64 channels, then
/// `head` (the `pts_bbox_head.*` keys).
fn detector_expected(body: &str, head: Vec<String>) -> Vec<String> {
    let text = std::fs::read_to_string(repo(&format!("../shared/spec/keys/{body}.keys.txt"))).unwrap();
    let mut out: Vec<String> = text
        .lines()
        .filter(|l| !l.trim().is_empty() && !l.starts_with("occ_head."))
        .map(|l| match l.split('\t').next() {
            Some("img_view_transformer.depth_net.weight") => "img_view_transformer.depth_net.weight\t[123, 256, 1, 1]".to_string(),
            Some("img_view_transformer.depth_net.bias") => "img_view_transformer.depth_net.bias\t[123]".to_string(),
            _ => l.to_string(),
        })
        .collect();
    out.extend(head);
    out
}

fn detector_keys(config: &str) -> Vec<String> {
    let cfg = NetConfig::from_file(&repo(&format!("configs/{config}.toml"))).unwrap();
    let net = bdc_nn::net::BevDet::new(&cfg.model, &Device::flex()).unwrap();
    module_keys(&net).into_iter().map(|(k, s)| format!("{k}\t{s:?}")).collect()
}

fn same_list(ours: &[String], theirs: &[String], what: &str) {
    let first_diff = ours.iter().zip(theirs).position(|(a, b)| a != b);
    assert!(
        ours.len() == theirs.len() && first_diff.is_none(),
        "{what}: {} keys vs {}; first difference at {first_diff:?}: ours {:?} theirs {:?}",
        ours.len(),
        theirs.len(),
        first_diff.map(|i| &ours[i]),
        first_diff.map(|i| &theirs[i])
    );
}

/// The float BEVDet (`bevdet-r50-cbgs.py`): 478 keys, the head's 54 as mmcv's `ConvModule` and
/// `SeparateHead` name them (docs/bdc-det-spec.md §2.2).
#[test]
fn bevdet_r50_detector_keys() {
    let mut head = Vec::new();
    let bn = |p: &str, c: usize, head: &mut Vec<String>| {
        for t in ["weight", "bias", "running_mean", "running_var"] {
            head.push(format!("{p}.bn.{t}\t[{c}]"));
        }
        head.push(format!("{p}.bn.num_batches_tracked\t[]"));
    };
    head.push("pts_bbox_head.shared_conv.conv.weight\t[64, 256, 3, 3]".to_string());
    bn("pts_bbox_head.shared_conv", 64, &mut head);
    for (h, c) in [("reg", 2), ("height", 1), ("dim", 3), ("rot", 2), ("vel", 2), ("heatmap", 10)] {
        let p = format!("pts_bbox_head.task_heads.0.{h}");
        head.push(format!("{p}.0.conv.weight\t[64, 64, 3, 3]"));
        bn(&format!("{p}.0"), 64, &mut head);
        head.push(format!("{p}.1.weight\t[{c}, 64, 3, 3]"));
        head.push(format!("{p}.1.bias\t[{c}]"));
    }
    assert_eq!(head.len(), 54);
    let want = detector_expected("flashocc-r50", head);
    assert_eq!(want.len(), 478);
    same_list(&detector_keys("bevdet-r50"), &want, "bevdet-r50");
}

/// BDC-T's detector (`bevdet-r50-cbgs_BDC-T.py`): 1156 keys, the head's 172 as the key list
/// derived from the authors' `BEV_CenterHeadBDC` in docs/bdc-det-spec.md §2.3 gives them.
#[test]
fn bdc_t_detector_keys() {
    let doc = std::fs::read_to_string(repo("docs/bdc-det-spec.md")).unwrap();
    let head: Vec<String> = doc.lines().filter(|l| l.starts_with("pts_bbox_head.") && l.contains('\t')).map(str::to_string).collect();
    assert_eq!(head.len(), 172, "the spec's list");
    let want = detector_expected("flashocc-r50_BDC-T", head);
    assert_eq!(want.len(), 1156);
    same_list(&detector_keys("bevdet-r50-bdc-t"), &want, "bevdet-r50-bdc-t");
}

/// BEVDet-Occ (FlashOcc's `bevdet-occ-r50.py`): 440 keys, as its modules register them
/// (docs/bdc-det-spec.md §5.3): the image parts of FlashOcc's dumped list, the depth net at
/// 88 bins + 32 channels, `CustomResNet3D`'s `conv1` / `conv2` / `downsample` ConvModules,
/// `LSSFPN3D`'s one ConvModule, `BEVOCCHead3D`'s final conv and predicter.
#[test]
fn bevdet_occ_keys() {
    let text = std::fs::read_to_string(repo("../shared/spec/keys/flashocc-r50.keys.txt")).unwrap();
    let mut want: Vec<String> =
        text.lines().filter(|l| l.starts_with("img_backbone.") || l.starts_with("img_neck.")).map(str::to_string).collect();
    want.push("img_view_transformer.depth_net.weight\t[120, 256, 1, 1]".into());
    want.push("img_view_transformer.depth_net.bias\t[120]".into());
    let module = |want: &mut Vec<String>, p: &str, co: usize, ci: usize, k: usize| {
        want.push(format!("{p}.conv.weight\t[{co}, {ci}, {k}, {k}, {k}]"));
        for t in ["weight", "bias", "running_mean", "running_var"] {
            want.push(format!("{p}.bn.{t}\t[{co}]"));
        }
        want.push(format!("{p}.bn.num_batches_tracked\t[]"));
    };
    let mut ci = 32;
    for (s, (&n, &co)) in [1usize, 2, 4].iter().zip(&[32usize, 64, 128]).enumerate() {
        for b in 0..n {
            let p = format!("img_bev_encoder_backbone.layers.{s}.{b}");
            module(&mut want, &format!("{p}.conv1"), co, if b == 0 { ci } else { co }, 3);
            module(&mut want, &format!("{p}.conv2"), co, co, 3);
            if b == 0 {
                module(&mut want, &format!("{p}.downsample"), co, ci, 3);
            }
        }
        ci = co;
    }
    module(&mut want, "img_bev_encoder_neck.conv", 32, 224, 1);
    want.extend(
        [
            "occ_head.final_conv.conv.weight\t[32, 32, 3, 3, 3]",
            "occ_head.final_conv.conv.bias\t[32]",
            "occ_head.predicter.0.weight\t[64, 32]",
            "occ_head.predicter.0.bias\t[64]",
            "occ_head.predicter.2.weight\t[18, 64]",
            "occ_head.predicter.2.bias\t[18]",
        ]
        .map(str::to_string),
    );
    assert_eq!(want.len(), 440);
    let cfg = NetConfig::from_file(&repo("configs/bevdet-occ-r50.toml")).unwrap();
    let net = bdc_nn::net::BevDetOcc3D::new(&cfg.model, &Device::flex()).unwrap();
    let ours: Vec<String> = module_keys(&net).into_iter().map(|(k, s)| format!("{k}\t{s:?}")).collect();
    same_list(&ours, &want, "bevdet-occ-r50");
}
