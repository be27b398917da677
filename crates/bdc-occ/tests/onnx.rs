//! The ONNX export against the training graph, run by a pure-Rust ONNX runtime (tract), so the
//! suite needs nothing installed: every shipped config (at the fixtures' reduced geometry, with
//! fresh weights) exports, loads and gives our logits (float: within 1e-4 of the largest;
//! binarized: the same argmax but for near-ties); the command's files (`--check`) hold the
//! sample's input and our logits; the metadata names the calibration and every binary conv;
//! what cannot be exported is refused with the reason.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_nn::burn::tensor::{Device, Tensor, TensorData};
use bdc_nn::net::{BevDetOcc, NetConfig};
use bdc_nn::state_dict::StateDict;
use bdc_occ::onnx;
use scratch::scratch;
use std::path::{Path, PathBuf};
use tract_onnx::prelude::*;

fn run_tract(bytes: &[u8], input: &[f32], shape: &[usize]) -> Vec<f32> {
    let model = tract_onnx::onnx().model_for_read(&mut &bytes[..]).expect("tract reads the model");
    let plan = model.into_optimized().expect("tract optimises it").into_runnable().expect("and plans it");
    let x: tract_onnx::prelude::Tensor = tract_ndarray::ArrayD::from_shape_vec(shape.to_vec(), input.to_vec()).unwrap().into();
    let out = plan.run(tvec!(x.into())).expect("tract runs it");
    out[0].to_plain_array_view::<f32>().unwrap().iter().copied().collect()
}

fn argmax(v: &[f32], classes: usize) -> Vec<usize> {
    v.chunks(classes).map(|c| (0..classes).max_by(|&a, &b| c[a].total_cmp(&c[b])).unwrap()).collect()
}

fn read_npy(path: &Path) -> (Vec<usize>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().iter().map(|&d| d as usize).collect();
    (shape, npy.into_vec::<f32>().unwrap())
}

/// Fresh weights with small random pre-sign shifts (LearnableBias, ReDistribution's b, the
/// RPReLU biases). At their zero init, every empty BEV cell reaches a `Sign` as exactly 0,
/// and a count of ±α terms that is exactly 0 in exact arithmetic comes out of a float conv as
/// 0 or ±1 ulp depending on the summation order, so the next sign is 0 in one runtime and ±1
/// in another: the families without BN chain many signs and agreed on only 69–99.5 % of
/// labels that way (BDC, with BN everywhere, on 100 %). A trained network has no such ties.
fn with_shifts(net: BevDetOcc, device: &Device) -> BevDetOcc {
    use bdc_nn::state_dict::{collect, load, LoadMode};
    let mut sd = collect(&net);
    let mut state = 0x2545_f491_4f6c_dd1du64;
    // Convs and linears: their weights (≥ 2 dims) and their 1-D biases.
    let layers: std::collections::HashSet<String> = sd
        .entries
        .iter()
        .filter(|(k, e)| k.ends_with(".weight") && e.shape.len() >= 2)
        .map(|(k, _)| k.trim_end_matches(".weight").to_string())
        .collect();
    for (k, e) in sd.entries.iter_mut() {
        if k.ends_with(".bias") && e.shape.len() == 1 && layers.contains(k.trim_end_matches(".bias")) {
            for v in e.values.iter_mut() {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                *v = ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.2;
            }
            continue;
        }
        // Every weight matrix redrawn here too (uniform ±1/√fan-in, PyTorch's default
        // bound), not left to the device's global generator: the other tests of this binary
        // draw from that generator at the same time, so the network would differ from run to
        // run, and an unlucky one chains sign ties (once 98.2 % of reactnet-t's labels).
        if k.ends_with(".weight") && e.shape.len() >= 2 {
            let bound = 1.0 / (e.shape[1..].iter().product::<usize>().max(1) as f32).sqrt();
            for v in e.values.iter_mut() {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                *v = ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0 * bound;
            }
            continue;
        }
        let shift = (k.ends_with(".bias") && e.shape.len() == 4) || k.ends_with(".b");
        if shift {
            for v in e.values.iter_mut() {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                *v = ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.2;
            }
        }
    }
    load(net, &sd, LoadMode::Strict, device).unwrap().0
}

#[test]
fn every_config_exports_and_tract_gives_our_logits() {
    let fixture: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(bdc_nn::fixtures_root().join("net_bdc_t.json")).unwrap()).unwrap();
    let reduced = NetConfig::from_fixture_args(&fixture["args"]).unwrap();
    let inputs = StateDict::from_pth_key(&bdc_nn::fixtures_root().join("net_bdc_t.pth"), Some("inputs")).unwrap();
    let geometry = bdc_occ::fixtures::geometry_from_inputs(&inputs).unwrap();
    let imgs = inputs.get("imgs").unwrap();
    let s = imgs.shape.clone();
    let device = Device::flex();
    let configs = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs");
    let mut names: Vec<PathBuf> = std::fs::read_dir(&configs).unwrap().map(|e| e.unwrap().path()).collect();
    names.sort();
    let (mut float_seen, mut binary_seen, mut failures) = (0, 0, Vec::new());
    for path in names.iter().filter(|p| p.extension().is_some_and(|e| e == "toml")) {
        let full = NetConfig::from_file(path).unwrap();
        // The detectors (BEVDet, Table 3) have no export yet (issue 26); an occupancy network
        // built from their parts would test nothing of theirs.
        if full.model.is_detector() {
            continue;
        }
        // BEVDet-Occ's 3D parts do not fit the fixture's 2D network; its export runs in tract in
        // tests/train.rs (`bevdet_occ_trains_and_evaluates`).
        if full.model.is_voxel() {
            continue;
        }
        let m = bdc_occ::fixtures::with_parts_of(&reduced.model, &full.model);
        let net = with_shifts(BevDetOcc::new(&m, &device).unwrap_or_else(|e| panic!("{}: {e}", path.display())), &device);
        let (g, input, logits, points) = onnx::build_graph(&net, &s, &geometry).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
        assert!(points > 0, "{}: no frustum point lands in the grid", path.display());
        let binary_convs = g.binary_convs.len();
        let output_shape = logits.shape.clone();
        let bytes = prost::Message::encode_to_vec(&onnx::model_proto(g, &input, &logits, vec![]));
        let x = Tensor::<5>::from_data(TensorData::new(imgs.values.clone(), [s[0], s[1], s[2], s[3], s[4]]), &device);
        let ours = net.forward(x, &geometry).unwrap().logits;
        assert_eq!(ours.dims().to_vec(), output_shape, "{}", path.display());
        let ours = ours.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        let theirs = run_tract(&bytes, &imgs.values, &s);
        assert_eq!(theirs.len(), ours.len(), "{}", path.display());
        let largest = ours.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = ours.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        let binarized = full.model.img_bev_encoder_backbone.kind != "CustomResNet";
        let agree = |a: &[f32], b: &[f32]| {
            let (a, b) = (argmax(a, 18), argmax(b, 18));
            (a.iter().zip(&b).filter(|(x, y)| x == y).count(), a.len())
        };
        if !binarized {
            assert_eq!(binary_convs, 0, "{}", path.display());
            if worst > 1e-4 * largest {
                failures.push(format!("{}: |Δ| {worst} against the largest logit {largest}", path.display()));
            }
            float_seen += 1;
        } else {
            assert!(binary_convs > 0, "{}: no binary convolution listed", path.display());
            let (same, n) = agree(&ours, &theirs);
            if (same as f64) < 0.999 * n as f64 {
                failures.push(format!("{}: {same} of {n} labels agree (|Δ|max {worst:.2e} of {largest:.2e})", path.display()));
            }
            binary_seen += 1;
        }
        eprintln!("{}: {} binary convs, |Δ|max {worst:.2e} of {largest:.2e}", path.display(), binary_convs);
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert!(float_seen >= 2 && binary_seen >= 11, "float {float_seen}, binarized {binary_seen}");
}

fn tmp(name: &str) -> scratch::Scratch {
    let d = scratch(name);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// In `dir`: a tiny synthetic world of two scenes (one held out) and a fresh checkpoint
/// (`fresh.safetensors`) of the shipped config `config`, either network.
fn world_and_fresh_model(dir: &Path, config: &str, samples_per_scene: usize, seed: u64) -> (PathBuf, bdc_occ::eval::ModelSource) {
    use bdc_data::synth::{synthesize, Preset, SynthOptions};
    let world = dir.join("world");
    synthesize(
        &world,
        &SynthOptions { preset: Preset::Tiny, scenes: 2, samples_per_scene, seed, val_fraction: 0.5, test_fraction: 0.0 },
        &|_, _| {},
    )
    .unwrap();
    let config = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs").join(config);
    let cfg = NetConfig::from_file(&config).unwrap();
    let net = bdc_nn::net::OccNet::new(&cfg.model, &Device::flex()).unwrap();
    let checkpoint = dir.join("fresh.safetensors");
    bdc_nn::state_dict::collect(&net).save_safetensors(&checkpoint).unwrap();
    (world, bdc_occ::eval::ModelSource { config, checkpoint })
}

#[test]
fn the_command_writes_a_model_and_check_files_that_agree() {
    let dir = tmp("cli");
    // The demo network with fresh weights (its logit adjustment folded in, as eval does).
    let (world, src) = world_and_fresh_model(&dir, "demo-bdc-t.toml", 1, 9);
    let out = dir.join("model.onnx");
    let check = dir.join("check");
    let o = onnx::OnnxOptions { data: world.clone(), split: "val".into(), sample: None, out: out.clone(), check: Some(check.clone()) };
    let report = onnx::export(&src, &o).unwrap();
    assert_eq!(report.bytes, std::fs::metadata(&out).unwrap().len());
    assert!(!report.stereo);
    let (in_shape, input) = read_npy(&check.join(onnx::CHECK_INPUT));
    let (out_shape, ours) = read_npy(&check.join(onnx::CHECK_LOGITS));
    assert_eq!(in_shape, vec![1, 6, 3, 64, 176]);
    assert_eq!(out_shape, vec![1, 40, 40, 16, 18]);
    let bytes = std::fs::read(&out).unwrap();
    let theirs = run_tract(&bytes, &input, &in_shape);
    let (a, b) = (argmax(&ours, 18), argmax(&theirs, 18));
    let same = a.iter().zip(&b).filter(|(x, y)| x == y).count();
    assert!(same as f64 >= 0.999 * a.len() as f64, "{same} of {} labels agree", a.len());

    // The metadata: opset 17, the sample whose calibration it holds, every binary conv.
    let model: tract_onnx::pb::ModelProto = prost::Message::decode(&bytes[..]).unwrap();
    assert_eq!(model.opset_import[0].version, 17);
    let meta = |k: &str| model.metadata_props.iter().find(|e| e.key == k).map(|e| e.value.clone()).unwrap_or_default();
    assert!(meta("bdc_occ.calibration").contains(&report.sample), "{}", meta("bdc_occ.calibration"));
    let listed: Vec<serde_json::Value> = serde_json::from_str(&meta("bdc_occ.binary_convolutions")).unwrap();
    assert_eq!(listed.len(), report.binary_convs);
    let graph = model.graph.unwrap();
    let sign_outputs: std::collections::HashSet<&str> =
        graph.node.iter().filter(|n| n.op_type == "Sign").map(|n| n.output[0].as_str()).collect();
    let mut popcount = 0;
    for b in &listed {
        let node = graph.node.iter().find(|n| n.name == b["node"].as_str().unwrap()).expect("listed node exists");
        assert_eq!(node.op_type, "Conv");
        assert_eq!(sign_outputs.contains(node.input[0].as_str()), b["input_sign"].as_bool().unwrap(), "{}", node.name);
        popcount += b["input_sign"].as_bool().unwrap() as usize;
        // Its weights are ±1 (or 0), its α follows.
        let w = graph.initializer.iter().find(|t| t.name == node.input[1]).expect("the weight is an initializer");
        assert!(w.raw_data.chunks(4).all(|c| [-1.0f32, 0.0, 1.0].contains(&f32::from_le_bytes(c.try_into().unwrap()))), "{}", w.name);
        assert!(graph.node.iter().any(|n| n.op_type == "Mul" && n.input[0] == node.output[0]), "{}: no α after it", node.name);
    }
    assert!(popcount > 0 && popcount < listed.len(), "{popcount} of {} take a Sign output", listed.len());
    assert!(graph.node.iter().all(|n| n.domain.is_empty()), "a node outside the default domain");
    // The view transform's cell sums are gathers and adds: no ScatterND (ONNX Runtime's races
    // on repeated indices with more than one thread; TensorRT has no scatter reduction).
    assert!(graph.node.iter().all(|n| n.op_type != "ScatterND" && n.op_type != "ScatterElements"), "a scatter in the graph");
    let levels = graph.node.iter().filter(|n| n.op_type == "Gather" && n.input.iter().any(|i| i.contains("bev_sum"))).count();
    assert!(levels > 1, "{levels} cell-sum levels: the demo's cells hold more than eight points");

    // Another sample by token; an unknown one is named; the 4D network is refused with the reason.
    let o2 = onnx::OnnxOptions { sample: Some("no-such-token".into()), out: dir.join("b.onnx"), check: None, ..o };
    let err = format!("{:#}", onnx::export(&src, &o2).unwrap_err());
    assert!(err.contains("no-such-token") && err.contains("val"), "{err}");
    assert!(!dir.join("b.onnx").exists());
    // A checkpoint of another network is refused by name before anything is written.
    let stereo = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t-4d.toml");
    let src4d = bdc_occ::eval::ModelSource { config: stereo, checkpoint: src.checkpoint.clone() };
    let o3 = onnx::OnnxOptions { sample: None, ..o2 };
    let err = format!("{:#}", onnx::export(&src4d, &o3).unwrap_err());
    assert!(err.contains("fresh.safetensors"), "{err}");
    assert!(!dir.join("b.onnx").exists());
}

/// `export --onnx` of a 4D network end to end: the demo's BDC-T-4D with fresh weights on a
/// synthetic world, its `--check` files, tract on the written model.
#[test]
fn the_command_exports_the_4d_network_with_its_frames() {
    let dir = tmp("cli-4d");
    let (world, src) = world_and_fresh_model(&dir, "demo-bdc-t-4d.toml", 3, 4);
    let (out, check) = (dir.join("model-4d.onnx"), dir.join("check"));
    // The scene's last sample: its previous frames are real ones, not the sample repeated.
    let ns = bdc_data::nuscenes::NuScenes::open(&world, &bdc_data::nuscenes::NuScenes::detect_version(&world).unwrap()).unwrap();
    let val = ns.split_samples("val", None).unwrap();
    let token = val.last().unwrap().clone();
    let o =
        onnx::OnnxOptions { data: world, split: "val".into(), sample: Some(token.clone()), out: out.clone(), check: Some(check.clone()) };
    let report = onnx::export(&src, &o).unwrap();
    assert_eq!(report.sample, token);
    assert!(report.stereo);
    let (in_shape, input) = read_npy(&check.join(onnx::CHECK_INPUT));
    let (_, ours) = read_npy(&check.join(onnx::CHECK_LOGITS));
    assert_eq!(in_shape, vec![1, 18, 3, 64, 176]);
    let bytes = std::fs::read(&out).unwrap();
    let theirs = run_tract(&bytes, &input, &in_shape);
    let (a, b) = (argmax(&ours, 18), argmax(&theirs, 18));
    let same = a.iter().zip(&b).filter(|(x, y)| x == y).count();
    assert!(same as f64 >= 0.999 * a.len() as f64, "{same} of {} labels agree", a.len());
    let model: tract_onnx::pb::ModelProto = prost::Message::decode(&bytes[..]).unwrap();
    let meta = |k: &str| model.metadata_props.iter().find(|e| e.key == k).map(|e| e.value.clone()).unwrap_or_default();
    assert!(
        meta("bdc_occ.calibration").contains("poses") && meta("bdc_occ.calibration").contains(&token),
        "{}",
        meta("bdc_occ.calibration")
    );
    assert!(meta("bdc_occ.input").contains("camera-major"), "{}", meta("bdc_occ.input"));
}

/// The 4D-stereo networks of the fixtures (the authors' modules' weights and inputs, batch 1,
/// three frames of six cameras): exported for the fixture's calibration and poses (the cost
/// volume's warp and both frames' lifts as constant gathers), tract gives our logits — float
/// within 1e-4 of the largest, binarized the same labels but for near-ties.
#[test]
fn the_4d_networks_export_and_tract_gives_our_logits() {
    use bdc_nn::net::{BevStereo4DOcc, OccNet, StereoGeometry};
    let device = Device::flex();
    let mut failures = Vec::new();
    for (name, binarized) in [("net4d_fp_flashocc", false), ("net4d_bdc_b", true), ("net4d_bdc_t", true)] {
        let root = bdc_nn::fixtures_4d_root();
        let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root.join(format!("{name}.json"))).unwrap()).unwrap();
        let cfg = NetConfig::from_fixture_args(&json["args"]).unwrap();
        let pth = root.join(format!("{name}.pth"));
        let weights = StateDict::from_pth_key(&pth, Some("state_dict")).unwrap();
        let inputs = StateDict::from_pth_key(&pth, Some("inputs")).unwrap();
        let (net, _) = bdc_nn::state_dict::load(
            BevStereo4DOcc::new(&cfg.model, &device).unwrap(),
            &weights,
            bdc_nn::state_dict::LoadMode::Strict,
            &device,
        )
        .unwrap();
        let imgs = inputs.get("imgs").unwrap();
        let s = imgs.shape.clone();
        let frame_major = bdc_occ::fixtures::geometry_from_inputs(&inputs).unwrap();
        let geometry = StereoGeometry::from_frame_major(&frame_major, s[1] / 3).unwrap();
        let (g, input, logits, points) = onnx::stereo::build_stereo_graph(&net, &s, &geometry).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        assert!(points > 0, "{name}: no frustum point lands in the grid");
        assert_eq!(g.binary_convs.is_empty(), !binarized, "{name}");
        assert!(g.nodes.iter().any(|n| n.op_type == "Gather") && g.nodes.iter().all(|n| n.domain.is_empty()), "{name}");
        // The two frames share the image encoder's and the depth net's weights: stored once.
        let names: std::collections::HashSet<&str> = g.initializers.iter().map(|t| t.name.as_str()).collect();
        assert!(names.contains("img_view_transformer.depth_net.reduce_conv.0.weight"), "{name}");
        assert!(!names.contains("img_view_transformer.depth_net.reduce_conv.0.weight_1"), "{name}: the depth net is stored twice");
        let output_shape = logits.shape.clone();
        let bytes = prost::Message::encode_to_vec(&onnx::model_proto(g, &input, &logits, vec![]));
        let x = Tensor::<5>::from_data(TensorData::new(imgs.values.clone(), [s[0], s[1], s[2], s[3], s[4]]), &device);
        let ours = OccNet::Stereo(net).forward(x, &frame_major).unwrap().logits;
        assert_eq!(ours.dims().to_vec(), output_shape, "{name}");
        let ours = ours.into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        let theirs = run_tract(&bytes, &imgs.values, &s);
        let largest = ours.iter().fold(0f32, |m, v| m.max(v.abs()));
        let worst = ours.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        let (a, b) = (argmax(&ours, 18), argmax(&theirs, 18));
        let same = a.iter().zip(&b).filter(|(x, y)| x == y).count();
        eprintln!("{name}: |Δ|max {worst:.2e} of {largest:.2e}, {same} of {} labels", a.len());
        if (!binarized && worst > 1e-4 * largest) || (same as f64) < 0.999 * a.len() as f64 {
            failures.push(format!("{name}: |Δ|max {worst:.2e} of {largest:.2e}, {same} of {} labels agree", a.len()));
        }
        // The cost volume warped one depth bin at a time (as a full-size export does) computes
        // the same sums in the same order.
        if name == "net4d_bdc_t" {
            let net = BevStereo4DOcc::new(&cfg.model, &device).unwrap();
            let net = bdc_nn::state_dict::load(net, &weights, bdc_nn::state_dict::LoadMode::Strict, &device).unwrap().0;
            let (g, input, logits, _) = onnx::stereo::build_stereo_graph_in_chunks(&net, &s, &geometry, 1).unwrap();
            let chunks = g.nodes.iter().filter(|n| n.op_type == "Gather" && n.input[1].contains("tap0_index")).count();
            let bins = net.lss.depth_channels();
            assert_eq!(chunks, 2 * bins, "{name}: one chunk per depth bin and frame");
            let bytes = prost::Message::encode_to_vec(&onnx::model_proto(g, &input, &logits, vec![]));
            let chunked = run_tract(&bytes, &imgs.values, &s);
            assert_eq!(chunked, theirs, "{name}: the chunked cost volume changed the logits");
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// One unit of each family, alone, with fresh weights: the exported nodes compute what the
/// unit's `forward` computes (a failure here names the unit, where the whole-network test
/// above can only name the config). 8×10 pixels: stride 2 needs even sizes, and neither is a
/// multiple of a SIMD width.
#[test]
fn every_unit_exports_exactly() {
    use bdc_nn::units::basic::{BasicFamily, BasicUnitConfig};
    use bdc_nn::units::bbcu_shapes::{BbcuShape, BbcuShapeModule};
    use bdc_nn::units::{BasicUnit, BbcuUnit, BdcConfig, BdcUnit, BiMattingUnit, Forward};
    use bdc_occ::onnx::emit::Emit;
    use bdc_occ::onnx::graph::{Graph, V};
    /// The unit twice: its training-graph forward and its export.
    type Twin = (Box<dyn Forward>, Box<dyn Emit>);
    fn both<U: Forward + Emit + Clone + 'static>(u: U) -> Twin {
        (Box::new(u.clone()), Box::new(u))
    }
    let d = Device::flex();
    let basic = |f, k, norm| BasicUnitConfig::new(f, k).with_norm(norm);
    let units: Vec<(&str, usize, Twin)> = vec![
        ("BDC V3 8->16 s2", 8, both(BdcUnit::new(&BdcConfig::v3(true), 8, 16, 2, &d).unwrap())),
        ("BDC V3 8->8", 8, both(BdcUnit::new(&BdcConfig::v3(false), 8, 8, 1, &d).unwrap())),
        ("ReActNet 8->8 norm", 8, both(BasicUnit::new(&basic(BasicFamily::ReActNet, 3, true), 8, 8, 1, &d).unwrap())),
        ("ReActNet 8->4", 8, both(BasicUnit::new(&basic(BasicFamily::ReActNet, 3, false), 8, 4, 1, &d).unwrap())),
        ("BiSRNet 8->16 s2", 8, both(BasicUnit::new(&basic(BasicFamily::BiSRNet, 3, false), 8, 16, 2, &d).unwrap())),
        ("BBCU 8->8", 8, both(BbcuUnit::new(3, 1, 8, 8, 1, &d).unwrap())),
        ("BBCU down 8->16", 8, both(BbcuShapeModule::new(BbcuShape::Down, 8, 16, 1, 1, &d).unwrap())),
        ("BBCU up 8->8", 8, both(BbcuShapeModule::new(BbcuShape::Up, 8, 8, 1, 1, &d).unwrap())),
        ("BiMatting 8->16 s2", 8, both(BiMattingUnit::new(8, 16, 2, &d).unwrap())),
        ("BiMatting 8->4", 8, both(BiMattingUnit::new(8, 4, 1, &d).unwrap())),
    ];
    let mut failures = Vec::new();
    for (name, ci, (fwd, emit)) in units {
        let shape = [1usize, ci, 8, 10];
        let x = Tensor::<4>::random(shape, bdc_nn::burn::tensor::Distribution::Normal(0.0, 1.0), &d);
        let xv = x.clone().into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        let ours = fwd.forward(x).into_data().convert::<f32>().try_into_vec::<f32>().unwrap();
        let mut g = Graph::default();
        let input = V { name: g.fresh("x"), shape: shape.to_vec() };
        let y = emit.emit(&mut g, "unit", &input).unwrap();
        let bytes = prost::Message::encode_to_vec(&onnx::model_proto(g, &input, &y, vec![]));
        let theirs = run_tract(&bytes, &xv, &shape);
        assert_eq!(ours.len(), theirs.len(), "{name}");
        let worst = ours.iter().zip(&theirs).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        let largest = ours.iter().fold(0f32, |m, v| m.max(v.abs()));
        if worst > 1e-5 * largest.max(1.0) {
            failures.push(format!("{name}: |Δ|max {worst} of {largest}"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
