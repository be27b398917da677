//! Configs as a hostile user writes them: every case the issue tracker collected gives an
//! error naming the field and the value, and a fuzzer over the fixture network's config finds
//! no value that panics the parser, the cost counter, the builder or the forward pass.
use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
use bdc_nn::net::{BevDetOcc, NetConfig};
use bdc_nn::state_dict::StateDict;
use bdc_occ::fixtures::geometry_from_inputs;
use std::path::PathBuf;

fn fixture_config() -> (NetConfig, toml::Value) {
    let dir = bdc_nn::fixtures_root();
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("net_bdc_t.json")).unwrap()).unwrap();
    let cfg = NetConfig::from_fixture_args(&json["args"]).unwrap();
    let value = toml::Value::try_from(&cfg).unwrap();
    (cfg, value)
}

fn demo_text() -> String {
    std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t.toml")).unwrap()
}

/// `demo-bdc-t.toml` with `from` replaced by `to` (exactly once).
fn edited(from: &str, to: &str) -> String {
    let t = demo_text();
    assert_eq!(t.matches(from).count(), 1, "`{from}` must occur once in the demo config");
    t.replace(from, to)
}

fn refusal(text: &str) -> String {
    match NetConfig::from_toml_str(text) {
        Ok(_) => panic!("accepted:\n{}", text.lines().filter(|l| !l.starts_with('#')).collect::<Vec<_>>().join("\n")),
        Err(e) => e.to_string(),
    }
}

#[test]
fn the_collected_bad_configs_are_refused_by_name() {
    assert!(NetConfig::from_toml_str(&demo_text()).is_ok());
    let cases: &[(&str, &str, &[&str])] = &[
        // A typo: named, with the closest valid field.
        ("base_channels = 32", "base_channel = 32", &["base_channel", "did you mean `base_channels`"]),
        // Class names match exactly, never by substring.
        ("type = \"BEVOCCHead2DBDC\"", "type = \"BEVOCCHead3D\"", &["occ_head.type", "BEVOCCHead3D"]),
        ("type = \"BinaryResNetBDCDown\"", "type = \"BinaryResNetXYZ\"", &["img_bev_encoder_backbone.type", "BinaryResNetXYZ"]),
        ("type = \"BinaryResNetBDCDown\"", "type = \"BEVFormer\"", &["img_bev_encoder_backbone.type", "BEVFormer"]),
        ("type = \"LSSViewTransformer\"", "type = \"LSSViewTransformerBEVDepth\"", &["img_view_transformer.type"]),
        // Numbers that used to panic, spin or allocate terabytes.
        ("base_channels = 32", "base_channels = 0", &["img_backbone.base_channels", "0"]),
        ("num_classes = 18", "num_classes = 0", &["occ_head.num_classes", "0"]),
        ("num_classes = 18", "num_classes = 17", &["occ_head.num_classes", "17"]),
        ("downsample = 8", "downsample = 0", &["img_view_transformer.downsample", "0"]),
        ("downsample = 8", "downsample = 7", &["img_view_transformer.downsample", "7"]),
        ("depth = [1.0, 45.0, 2.0]", "depth = [1.0, 45.0, 0.0]", &["grid_config.depth", "step"]),
        ("depth = [1.0, 45.0, 2.0]", "depth = [45.0, 1.0, 2.0]", &["grid_config.depth"]),
        ("input_size = [64, 176]", "input_size = [0, 0]", &["img_view_transformer.input_size", "[0, 0]"]),
        ("input_size = [64, 176]", "input_size = [64, 170]", &["img_view_transformer.input_size", "divisible"]),
        ("x = [-40.0, 40.0, 2.0]", "x = [-1e6, 1e6, 0.001]", &["grid_config.x", "cells"]),
        ("x = [-40.0, 40.0, 2.0]", "x = [-40.0, 40.0, -2.0]", &["grid_config.x", "step"]),
        ("x = [-40.0, 40.0, 2.0]", "x = [-40.0, 40.0, 3.0]", &["divisible by 8"]),
        ("Dz = 16", "Dz = 0", &["occ_head.Dz"]),
        ("in_channels = 160", "in_channels = 161", &["img_bev_encoder_neck.in_channels", "161"]),
        ("in_channels = [64, 128]", "in_channels = [64, 127]", &["img_neck.in_channels"]),
        ("num_channels = [32, 64, 128]", "num_channels = [32, 64, 128, 256]", &["num_channels", "three stages"]),
        ("num_layer = [2, 2, 2]", "num_layer = [2, 0, 2]", &["num_layer"]),
        ("stride = [2, 2, 2]", "stride = [2, 2, 1]", &["stride"]),
        ("depth = 18", "depth = 51", &["img_backbone.depth", "51"]),
        ("out_indices = [1, 2]", "out_indices = [2, 1]", &["out_indices"]),
        // The demo's loss options: absurd weights, a wrong count, both balancing schemes.
        ("loss_depth_weight = 0.05", "loss_depth_weight = -1.0", &["loss_depth_weight", "-1"]),
        ("loss_depth_weight = 0.05", "loss_depth_weight = 1e9", &["loss_depth_weight"]),
        ("class_weights = [", "class_weights = [2.0, ", &["occ_head.class_weights", "19 weights for 18 classes"]),
        ("class_weights = [2.0,", "class_weights = [nan,", &["occ_head.class_weights", "weight 0 is NaN"]),
        ("class_weights = [2.0,", "class_weights = [-1.0,", &["occ_head.class_weights", "weight 0 is -1"]),
        ("class_weights = [", "class_balance = true\nclass_weights = [", &["occ_head.class_weights", "choose one"]),
        // Logit adjustment: an absurd τ, no weights to undo, a weight whose log is −∞.
        ("logit_adjustment = 0.5", "logit_adjustment = -1.0", &["occ_head.logit_adjustment", "-1"]),
        ("logit_adjustment = 0.5", "logit_adjustment = inf", &["occ_head.logit_adjustment", "inf"]),
        ("class_weights = [", "# class_weights = [", &["occ_head.logit_adjustment", "needs class_weights"]),
        ("1.0, 0.1]", "1.0, 0.0]", &["occ_head.logit_adjustment", "class weight 17 is 0"]),
    ];
    for (from, to, needles) in cases {
        let msg = refusal(&edited(from, to));
        for n in *needles {
            assert!(msg.contains(n), "`{to}`: the message must contain `{n}`:\n{msg}");
        }
    }
    // Unknown sections and fields anywhere, and the 4D model, are refused.
    let msg = refusal(&format!("{}\n[model.pre_process]\ntype = \"CustomResNet\"\n", demo_text()));
    assert!(msg.contains("pre_process"), "{msg}");
    let msg = refusal(&format!("[train]\nepochs = 3\n{}", demo_text()));
    assert!(msg.contains("train"), "{msg}");
    // A single-frame config declared 4D is refused by what it lacks.
    let msg = refusal(&edited("[model.img_backbone]", "[model]\ntype = \"BEVStereo4DOCC\"\n\n[model.img_backbone]"));
    assert!(msg.contains("img_view_transformer.type") && msg.contains("4D"), "{msg}");
    let msg = refusal(&edited("[model.img_backbone]", "[model]\ntype = \"BEVFusion\"\n\n[model.img_backbone]"));
    assert!(msg.contains("model.type") && msg.contains("BEVFusion"), "{msg}");
    // mmdet bookkeeping is accepted with the values we follow, refused with others.
    assert!(NetConfig::from_toml_str(&edited("depth = 18", "depth = 18\nnum_stages = 4\nstyle = \"pytorch\"")).is_ok());
    let msg = refusal(&edited("depth = 18", "depth = 18\nstyle = \"caffe\""));
    assert!(msg.contains("img_backbone.style") && msg.contains("caffe"), "{msg}");
}

fn config_text(name: &str) -> String {
    std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("../../configs/{name}.toml"))).unwrap()
}

#[test]
fn bad_4d_configs_are_refused_by_name() {
    let text = config_text("bdc-t-4d");
    assert!(NetConfig::from_toml_str(&text).is_ok());
    let edit = |from: &str, to: &str| {
        assert_eq!(text.matches(from).count(), 1, "`{from}` must occur once in bdc-t-4d.toml");
        text.replace(from, to)
    };
    let cases: &[(&str, &str, &[&str])] = &[
        ("align_after_view_transfromation = false", "align_after_view_transfromation = true", &["align_after_view_transfromation"]),
        ("num_adj = 1", "num_adj = 2", &["num_adj", "2"]),
        ("use_dcn = false", "use_dcn = true", &["use_dcn"]),
        ("stereo = true", "stereo = false", &["depthnet_cfg.stereo"]),
        ("aspp_mid_channels = 96", "aspp_mid_channels = 0", &["aspp_mid_channels", "0"]),
        ("bias = 5.0", "bias = -1.0", &["depthnet_cfg.bias"]),
        ("bias = 5.0", "bias = nan", &["depthnet_cfg.bias"]),
        ("out_indices = [0, 2, 3]", "out_indices = [2, 3]", &["out_indices", "stereo"]),
        ("numC_input = 160", "numC_input = 80", &["img_bev_encoder_backbone.numC_input", "two frames"]),
        ("numC_input = 80", "numC_input = 64", &["pre_process.numC_input", "64"]),
        ("num_channels = [80]", "num_channels = [96]", &["pre_process.num_channels", "96"]),
        ("stride = [1]", "stride = [2]", &["pre_process"]),
        ("type = \"BinaryResNetBDC\"", "type = \"BinaryResNetBBCU\"", &["pre_process.type", "BinaryResNetBBCU"]),
        ("type = \"BinaryResNetBDC\"", "type = \"ResNetBDC\"", &["pre_process.type"]),
        ("type = \"LSSViewTransformerBEVStereo\"", "type = \"LSSViewTransformer\"", &["img_view_transformer.type", "4D"]),
        ("loss_depth_weight = 0.05", "loss_depth_weight = -0.05", &["loss_depth_weight"]),
        ("depth = [1.0, 45.0, 0.5]", "depth = [0.0, 45.0, 0.5]", &["grid_config.depth", "SID"]),
        ("downsample = 16", "downsample = 32", &["downsample"]),
        ("frozen_stages = -1", "frozen_stages = 1", &["img_backbone.frozen_stages"]),
        ("norm_eval = false", "norm_eval = true", &["img_backbone.norm_eval"]),
        ("requires_grad = true", "requires_grad = false", &["img_backbone.norm_cfg"]),
        ("ignore_index = 255", "ignore_index = 0", &["occ_head.loss_occ"]),
        ("aspp_mid_channels = 96", "aspp_mid_channel = 96", &["did you mean `aspp_mid_channels`"]),
    ];
    for (from, to, needles) in cases {
        let msg = refusal(&edit(from, to));
        for n in *needles {
            assert!(msg.contains(n), "`{to}`: the message must contain `{n}`:\n{msg}");
        }
    }
    // Without its depth net config or pre_process net the 4D model is refused by name.
    let cut = |section: &str| -> String {
        let start = text.find(section).unwrap();
        let end = text[start + section.len()..].find("\n[").map_or(text.len(), |e| start + section.len() + e + 1);
        format!("{}{}", &text[..start], &text[end..])
    };
    assert!(refusal(&cut("[model.img_view_transformer.depthnet_cfg]")).contains("depthnet_cfg"));
    assert!(refusal(&cut("[model.pre_process]")).contains("pre_process"));
    // A 4D config is never built as the single-frame network (that would silently drop a frame).
    let cfg = NetConfig::from_toml_str(&text).unwrap();
    let err = BevDetOcc::new(&cfg.model, &Device::flex()).map(|_| ()).unwrap_err().to_string();
    assert!(err.contains("BEVStereo4DOCC"), "{err}");
    // And 4D-only fields in a single-frame config are named.
    let msg = refusal(&edited("[model.img_backbone]", "[model]\nnum_adj = 1\n\n[model.img_backbone]"));
    assert!(msg.contains("num_adj") && msg.contains("4D"), "{msg}");
}

#[path = "../../../test-support/rng.rs"]
mod rng;
use rng::Rng;

/// Every leaf of a TOML tree, as a path of keys / indices.
fn leaves(v: &toml::Value, path: &mut Vec<String>, out: &mut Vec<Vec<String>>) {
    match v {
        toml::Value::Table(t) => {
            for (k, x) in t {
                path.push(k.clone());
                leaves(x, path, out);
                path.pop();
            }
        }
        toml::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                path.push(i.to_string());
                leaves(x, path, out);
                path.pop();
            }
            out.push(path.clone());
        }
        _ => out.push(path.clone()),
    }
}

fn at<'a>(v: &'a mut toml::Value, path: &[String]) -> &'a mut toml::Value {
    path.iter().fold(v, |v, k| match v {
        toml::Value::Table(t) => t.get_mut(k).unwrap(),
        toml::Value::Array(a) => &mut a[k.parse::<usize>().unwrap()],
        _ => unreachable!(),
    })
}

#[test]
fn fuzzed_configs_never_panic_anywhere() {
    let (_, base) = fixture_config();
    let inputs = StateDict::from_pth_key(&bdc_nn::fixtures_root().join("net_bdc_t.pth"), Some("inputs")).unwrap();
    let geometry = geometry_from_inputs(&inputs).unwrap();
    let device = Device::flex();
    let mut all = Vec::new();
    leaves(&base, &mut Vec::new(), &mut all);
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let (mut refused, mut ran) = (0, 0);
    for round in 0..400 {
        let mut v = base.clone();
        for _ in 0..1 + rng.next() % 2 {
            let path = rng.pick(&all);
            let slot = at(&mut v, &path);
            *slot = match slot.clone() {
                toml::Value::Integer(i) => {
                    toml::Value::Integer(rng.pick(&[0, 1, 2, 3, 7, 17, i + 1, i - 1, 2 * i, -1, 1_000_003, 1 << 40]))
                }
                toml::Value::Float(f) => {
                    toml::Value::Float(rng.pick(&[0.0, -1.0, 1e-9, 1e308, -1e308, 0.5, 3.0, f + 1.0, -f, f64::NAN, f64::INFINITY]))
                }
                toml::Value::String(s) => toml::Value::String(rng.pick(&[
                    String::new(),
                    "BEVFormer".into(),
                    format!("{s}X"),
                    s[..s.len().saturating_sub(1)].to_string(),
                ])),
                toml::Value::Boolean(b) => toml::Value::Boolean(!b),
                toml::Value::Array(a) if !a.is_empty() => {
                    let mut a = a.clone();
                    if rng.next().is_multiple_of(2) {
                        a.pop();
                    } else {
                        a.push(a[0].clone());
                    }
                    toml::Value::Array(a)
                }
                other => other,
            };
        }
        // Sometimes a field renamed (a typo) or an unknown one added.
        if rng.next().is_multiple_of(8) {
            if let toml::Value::Table(t) = at(&mut v, &["model".to_string(), "occ_head".to_string()]) {
                let x = t.remove("out_dim").unwrap_or(toml::Value::Integer(1));
                t.insert("out_dims".into(), x);
            }
        }
        let text = toml::to_string(&v).unwrap();
        let outcome = std::panic::catch_unwind(|| {
            let cfg = match NetConfig::from_toml_str(&text) {
                Ok(c) => c,
                Err(e) => return Err(e.to_string()),
            };
            bdc_occ::cost::report(&cfg).map_err(|e| e.to_string())?;
            let net = BevDetOcc::new(&cfg.model, &device).map_err(|e| e.to_string())?;
            let [h, w] = cfg.model.img_view_transformer.input_size;
            let x = Tensor::<5>::from_data(TensorData::new(vec![0.0f32; 6 * 3 * h * w], [1, 6, 3, h, w]), &device);
            let out = net.forward(x, &geometry).map_err(|e| e.to_string())?;
            Ok(out.logits.dims())
        });
        match outcome {
            Err(_) => panic!("round {round} panicked on\n{text}"),
            Ok(Err(msg)) => {
                assert!(!msg.is_empty());
                refused += 1;
            }
            Ok(Ok(dims)) => {
                assert_eq!(dims[0], 1);
                ran += 1;
            }
        }
    }
    eprintln!("config fuzz: {refused} refused, {ran} ran");
    assert!(refused > 100 && ran > 20, "refused {refused}, ran {ran}");
}
