//! The detector end to end (issue 26): BEVDet's BDC-T at demo size trains on the synthetic
//! world's boxes (the loss goes down, a resumed run equals an uninterrupted one, CPU replicas
//! take one batch's step), and `eval` writes a results file that covers the split and scores
//! as `score --task det` scores it.
#[path = "../../../test-support/float_twin.rs"]
mod float_twin;
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use bdc_occ::eval::ModelSource;
use bdc_occ::train::{train, TrainOptions};
use scratch::{scratch, shared_scratch};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use tract_onnx::prelude::*;

fn world() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = shared_scratch("det-train-world");
        synthesize(
            &d,
            &SynthOptions { preset: Preset::Tiny, scenes: 2, samples_per_scene: 2, seed: 7, val_fraction: 0.5, test_fraction: 0.0 },
            &|_, _| {},
        )
        .unwrap();
        d
    })
}

static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn config() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bevdet-bdc-t.toml")
}

fn options(out: &Path) -> TrainOptions {
    let mut o = TrainOptions::new(config(), world().to_path_buf(), out.to_path_buf());
    o.batch = 2;
    o.lr = 2e-3;
    o.warmup_iters = 0;
    o.quiet = true;
    o.workers = 1;
    o
}

fn metric_lines(run: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(run.join("metrics.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

fn assert_same_weights(a: &Path, b: &Path) {
    for ema in [false, true] {
        let wa = bdc_nn::state_dict::StateDict::from_safetensors(&ModelSource::run(a, ema).unwrap().checkpoint).unwrap();
        let wb = bdc_nn::state_dict::StateDict::from_safetensors(&ModelSource::run(b, ema).unwrap().checkpoint).unwrap();
        assert_eq!(wa.entries.len(), wb.entries.len());
        for (k, ea) in &wa.entries {
            assert!(ea.values == wb.get(k).unwrap().values, "{k} (ema: {ema}) differs");
        }
    }
}

#[test]
fn the_detector_trains_resumes_and_evaluates() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (a, b, c) = (scratch("det-straight"), scratch("det-resumed"), scratch("det-longer"));
    // The loss goes down over a few steps on the same batch.
    let mut o = options(&c);
    o.epochs = 4;
    let losses = train(&o).unwrap();
    assert_eq!(losses.len(), 4);
    assert!(losses[3] < losses[0], "the detector's loss did not go down: {losses:?}");
    for line in metric_lines(&c) {
        let (h, bx, d) =
            (line["loss_heatmap"].as_f64().unwrap(), line["loss_bbox"].as_f64().unwrap(), line["loss_depth"].as_f64().unwrap());
        assert!(h > 0.0 && bx > 0.0 && d > 0.0, "{line}");
        assert!((h + bx + d - line["loss"].as_f64().unwrap()).abs() < 1e-4 * line["loss"].as_f64().unwrap(), "{line}");
    }
    // A resumed run is the uninterrupted one.
    let mut o = options(&a);
    o.epochs = 2;
    let straight = train(&o).unwrap();
    let mut o = options(&b);
    o.epochs = 1;
    let first = train(&o).unwrap();
    o.epochs = 2;
    o.resume = true;
    let second = train(&o).unwrap();
    let resumed = [first, second].concat();
    assert_eq!(straight.len(), resumed.len());
    for (x, y) in straight.iter().zip(&resumed) {
        assert!((x - y).abs() < 1e-5, "losses differ: {straight:?} vs {resumed:?}");
    }
    assert_same_weights(&a, &b);

    // `eval`: every val sample in the results file, scored as `score --task det` scores it.
    let src = ModelSource::run(&c, true).unwrap();
    let results = scratch("det-results.json");
    let r = bdc_occ::detect::evaluate_detector(&src, world(), "val", &results, &bdc_nn::burn::tensor::Device::flex()).unwrap();
    let nusc = bdc_data::nuscenes::NuScenes::open(world(), "v1.0-synth").unwrap();
    let val = nusc.split_samples("val", None).unwrap();
    assert_eq!(r.samples, val.len());
    let again = bdc_data::detection::score_results(&nusc, &val, &results).unwrap();
    assert_eq!(again.nd_score.to_bits(), r.metrics.nd_score.to_bits());
    assert!((0.0..=1.0).contains(&r.metrics.nd_score), "{}", r.metrics.table());
    let text = std::fs::read_to_string(&*results).unwrap();
    let json: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(json["results"].as_object().unwrap().len(), val.len());
    assert_eq!(json["meta"]["use_camera"], true);
    // The engine: the same maps and boxes as the training graph on every ISA path this CPU has,
    // through a deploy file that reads back as the network written, and `infer` scores them.
    let a = bdc_occ::deploy::det_agreement(&src, world(), "val").unwrap();
    assert_eq!(a.samples, val.len());
    assert!(!a.paths.is_empty());
    for p in &a.paths {
        assert!(p.max_relative_map_diff < 1e-3, "{}: maps differ by {:.2e} of their scale", p.isa, p.max_relative_map_diff);
        assert_eq!(p.same_boxes, a.samples, "{}: {} boxes against the graph's {}", p.isa, p.boxes, a.boxes_graph);
    }
    let file = scratch("det-model.bdc");
    bdc_occ::deploy::export(&src, &file).unwrap();
    let bytes = std::fs::read(&*file).unwrap();
    let (model, meta) = bdc_engine::format::model_from_bytes(&bytes).unwrap();
    let bdc_engine::format::Model::Detector(engine) = model else { panic!("a detector's file holds the detector") };
    assert_eq!(bdc_engine::format::model_to_bytes(bdc_engine::format::ModelRef::Detector(&engine), &meta), bytes);
    let e = bdc_engine::format::from_bytes(&bytes).unwrap_err().to_string();
    assert!(e.contains("detector"), "an occupancy reader names what the file holds: {e}");
    let out = scratch("det-infer");
    let inferred = bdc_occ::deploy::infer(&file, world(), "val", Some(&out), bdc_engine::Isa::best(), true).unwrap();
    let m = inferred.detection.expect("the world is annotated");
    assert!((m.nd_score - r.metrics.nd_score).abs() < 1e-6, "engine NDS {} vs graph {}", m.nd_score, r.metrics.nd_score);
    assert!(out.join("results_nusc.json").is_file());

    // ONNX: the exported graph, run by tract, gives the training graph's maps and boxes.
    let (cfg, net) = bdc_occ::detect::load_detector_on(&src, &bdc_nn::burn::tensor::Device::flex()).unwrap();
    let sample = bdc_occ::onnx::find_sample(&cfg, world(), "val", None).unwrap();
    let (g, input, maps, points) = bdc_occ::onnx::build_det_graph(&net, &sample.input_shape, &sample.geometry).unwrap();
    assert!(points > 0 && maps.len() == 6);
    let bytes = prost::Message::encode_to_vec(&bdc_occ::onnx::model_proto_outputs(g, &input, &maps, vec![]));
    let model = tract_onnx::onnx().model_for_read(&mut &bytes[..]).unwrap().into_optimized().unwrap().into_runnable().unwrap();
    let x: Tensor = tract_ndarray::ArrayD::from_shape_vec(sample.input_shape.clone(), sample.images.clone()).unwrap().into();
    let theirs: Vec<Vec<f32>> =
        model.run(tvec!(x.into())).unwrap().iter().map(|t| t.to_plain_array_view::<f32>().unwrap().iter().copied().collect()).collect();
    let xs = bdc_nn::burn::tensor::Tensor::<5>::from_data(
        bdc_nn::burn::tensor::TensorData::new(sample.images.clone(), sample.input_shape.clone()),
        &bdc_nn::burn::tensor::Device::flex(),
    );
    let t = net.forward(xs, &sample.geometry).unwrap().tasks.remove(0);
    let ours: Vec<Vec<f32>> = [t.reg, t.height, t.dim, t.rot, t.vel, t.heatmap]
        .into_iter()
        .map(|m| m.into_data().convert::<f32>().try_into_vec::<f32>().unwrap())
        .collect();
    for (k, (a, b)) in ours.iter().zip(&theirs).enumerate() {
        let scale = a.iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        let d = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(a.len() == b.len() && d <= 1e-3 * scale, "{}: |Δ| {d} of {scale}", maps[k].name);
    }
    let dc = bdc_occ::detect::decode_config(&cfg).unwrap();
    let grid = net.img_view_transformer.grid_size;
    let (ours_boxes, their_boxes) = (bdc_occ::deploy::decode_maps(&ours, grid, &dc), bdc_occ::deploy::decode_maps(&theirs, grid, &dc));
    assert!(bdc_occ::deploy::same_boxes(&ours_boxes, &their_boxes), "{} boxes vs tract's {}", ours_boxes.len(), their_boxes.len());

    // `decode-det`: a runtime's maps saved as .npy (here tract's) decode to the boxes of
    // `export --onnx --check`'s training-graph maps; a changed map, a wrong shape and an
    // existing --out are refused by name.
    let (check, onnx_file) = (scratch("det-onnx-check"), scratch("det.onnx"));
    let o = bdc_occ::onnx::OnnxOptions {
        data: world().to_path_buf(),
        split: "val".into(),
        sample: None,
        out: onnx_file.to_path_buf(),
        check: Some(check.to_path_buf()),
    };
    bdc_occ::onnx::export(&src, &o).unwrap();
    let runtime = scratch("det-tract-maps");
    std::fs::create_dir_all(&runtime).unwrap();
    let names = bdc_engine::net::CENTER_HEAD_OUTPUTS;
    let channels = [2, 1, 3, 2, 2, ours[5].len() / (grid[0] * grid[1])];
    let save = |dir: &Path, k: usize, shape: &[u64], values: &[f32]| {
        use npyz::WriterBuilder;
        let mut bytes = Vec::new();
        let mut w = npyz::WriteOptions::new().default_dtype().shape(shape).writer(&mut bytes).begin_nd().unwrap();
        w.extend(values.iter().copied()).unwrap();
        w.finish().unwrap();
        std::fs::write(dir.join(format!("{}.npy", names[k])), bytes).unwrap();
    };
    for (k, m) in theirs.iter().enumerate() {
        save(&runtime, k, &[1, channels[k] as u64, grid[1] as u64, grid[0] as u64], m);
    }
    let boxes_json = scratch("det-boxes.json");
    let decode = |maps: &Path, against: Option<&Path>, out: Option<&Path>| {
        bdc_occ::cli::DecodeDetArgs {
            config: src.config.clone(),
            maps: maps.to_path_buf(),
            against: against.map(Path::to_path_buf),
            out: out.map(Path::to_path_buf),
            overwrite: false,
        }
        .run()
    };
    decode(&runtime, Some(&check), Some(&boxes_json)).unwrap();
    let written: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&boxes_json).unwrap()).unwrap();
    assert_eq!(written["boxes"].as_array().unwrap().len(), their_boxes.len());
    let e = format!("{:#}", decode(&runtime, None, Some(&boxes_json)).unwrap_err());
    assert!(e.contains("--out") && e.contains("exists"), "{e}");
    let changed = scratch("det-changed-maps");
    std::fs::create_dir_all(&changed).unwrap();
    for (k, m) in theirs.iter().enumerate() {
        let mut m = m.clone();
        if k == 5 {
            m.iter_mut().for_each(|v| *v += 3.0); // every cell more confident: more boxes
        }
        save(&changed, k, &[1, channels[k] as u64, grid[1] as u64, grid[0] as u64], &m);
    }
    let e = format!("{:#}", decode(&changed, Some(&check), None).unwrap_err());
    assert!(e.contains("the boxes differ"), "{e}");
    save(&changed, 2, &[1, 2, grid[1] as u64, grid[0] as u64], &theirs[2][..2 * grid[0] * grid[1]]);
    let e = format!("{:#}", decode(&changed, None, None).unwrap_err());
    assert!(e.contains("dim.npy") && e.contains("(1, 3,"), "{e}");
    std::fs::remove_file(changed.join("vel.npy")).unwrap();
    save(&changed, 2, &[1, 3, grid[1] as u64, grid[0] as u64], &theirs[2]);
    let e = format!("{:#}", decode(&changed, None, None).unwrap_err());
    assert!(e.contains("vel.npy"), "{e}");

    // An occupancy checkpoint is not a detector's.
    let wrong = ModelSource {
        config: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t.toml"),
        checkpoint: src.checkpoint.clone(),
    };
    let e = bdc_occ::detect::evaluate_detector(&wrong, world(), "val", &results, &bdc_nn::burn::tensor::Device::flex()).unwrap_err();
    assert!(format!("{e:#}").contains("not a detector"), "{e:#}");
}

/// Two CPU replicas of one sample take the step of one net on both (the heatmap and box
/// normalisers are the whole step's, as the occupancy loss's are). The float detector, as in
/// the occupancy networks' test: a binarized one's signs turn float rounding (statistics
/// synchronised in another order) into changed activations.
#[test]
fn two_cpu_replicas_take_the_detector_step_of_a_batch_of_two() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (a, b, config) = (scratch("det-batch-of-two"), scratch("det-two-replicas"), scratch("float-det.toml"));
    let demo = std::fs::read_to_string(self::config()).unwrap();
    std::fs::write(&config, float_twin::float_twin(&demo, ("BEV_CenterHeadBDC", "CenterHead"))).unwrap();
    let run = |out: &Path, batch: usize, devices: &str| {
        let mut o = options(out);
        o.config = Some(config.to_path_buf());
        o.epochs = 1;
        o.batch = batch;
        o.devices = devices.parse().unwrap();
        train(&o).unwrap();
        metric_lines(out).remove(0)
    };
    let (sa, sb) = (run(&a, 2, "cpu"), run(&b, 1, "cpu:2"));
    for key in ["loss", "loss_heatmap", "loss_bbox", "loss_depth"] {
        let (x, y) = (sa[key].as_f64().unwrap(), sb[key].as_f64().unwrap());
        assert!((x - y).abs() <= 1e-5 * x.abs(), "{key}: batch of 2 {x}, two replicas {y}");
    }
}

/// `--cbgs`: the detector's train split resampled by class once, recorded in `run.json`, so
/// that a resumption must repeat it; an occupancy network is refused.
#[test]
fn cbgs_resamples_the_train_split_and_a_resumption_must_repeat_it() {
    let _turn = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let out = scratch("det-cbgs");
    let mut o = options(&out);
    o.cbgs = true;
    o.epochs = 1;
    o.batch = 1;
    o.max_iters = Some(1);
    train(&o).unwrap();
    let settings: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("run.json")).unwrap()).unwrap();
    assert_eq!(settings["cbgs"], true, "{settings}");
    let line = &metric_lines(&out)[0];
    // The tiny world's two train samples, resampled: every class present draws
    // ⌊(Σ frames per class) / 10⌋ samples, so the epoch is not the split's two.
    let per_epoch = line["iterations_per_epoch"].as_u64().unwrap();
    assert!(per_epoch != 2, "CBGS left the epoch at the split's size: {line}");
    let mut again = options(&out);
    again.batch = 1;
    again.epochs = 2;
    again.resume = true;
    let e = format!("{:#}", train(&again).unwrap_err());
    assert!(e.contains("--cbgs"), "{e}");
    let occ = scratch("occ-cbgs");
    let mut o = options(&occ);
    o.config = Some(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t.toml"));
    o.cbgs = true;
    let e = format!("{:#}", train(&o).unwrap_err());
    assert!(e.contains("--cbgs") && e.contains("detector"), "{e}");
}
