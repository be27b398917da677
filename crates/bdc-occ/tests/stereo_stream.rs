//! The engine's 4D video stream: each step runs one new frame's image branch, keeping the
//! previous frame's image features, and gives the same logits, bit for bit, as the authors'
//! three-frame forward of that sample (from the third step on; the first step equals the
//! forward of a scene's first sample, which is its own previous frame).
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_data::loader::{prepare, PrepareOptions};
use bdc_data::nuscenes::NuScenes;
use bdc_data::pipeline::AugConfig;
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use bdc_engine::stereo_net::StereoStream;
use bdc_engine::{Isa, Tensor};
use bdc_nn::burn::tensor::Device;
use bdc_nn::net::{BevStereo4DOcc, CameraGeometry, NetConfig, StereoGeometry};
use scratch::scratch;
use std::path::PathBuf;

#[test]
fn a_stream_step_equals_the_three_frame_forward() {
    let root = scratch("world");
    synthesize(
        &root,
        &SynthOptions { preset: Preset::Tiny, scenes: 1, samples_per_scene: 4, seed: 3, val_fraction: 0.0, test_fraction: 0.0 },
        &|_, _| {},
    )
    .unwrap();
    let ns = NuScenes::open(&root, &NuScenes::detect_version(&root).unwrap()).unwrap();
    let tokens = ns.scene_samples(&ns.scenes[0]).unwrap();
    let cfg = NetConfig::from_file(&PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../configs/demo-bdc-t-4d.toml")).unwrap();
    let net = BevStereo4DOcc::new(&cfg.model, &Device::flex()).unwrap();
    let engine = bdc_occ::lower::stereo_network(&net).unwrap();
    let [h, w] = cfg.model.img_view_transformer.input_size;
    let popts = PrepareOptions {
        aug: AugConfig::nuscenes((h as u32, w as u32)),
        train: false,
        label_dims: None,
        with_labels: false,
        depth_range: None,
        boxes: None,
        seed: 0,
    };
    // Each sample's three frames, as the data pipeline prepares them.
    let samples: Vec<_> = tokens.iter().map(|t| prepare(&ns.sample_sequence(t, 2).unwrap(), &popts, 0).unwrap()).collect();
    let plane = 3 * h * w;
    let frame_imgs = |s: &bdc_data::loader::PreparedSample, f: usize| {
        let v: Vec<f32> = (0..6).flat_map(|n| s.imgs[(n * 3 + f) * plane..(n * 3 + f + 1) * plane].to_vec()).collect();
        Tensor::from_nchw(6, 3, h, w, &v)
    };
    let geometry = |s: &bdc_data::loader::PreparedSample| {
        let g = CameraGeometry {
            sensor2egos: vec![s.sensor2egos.clone()],
            ego2globals: vec![s.ego2globals.clone()],
            intrins: vec![s.intrins.clone()],
            post_rots: vec![s.post_rots.clone()],
            post_trans: vec![s.post_trans.clone()],
            bda: vec![s.bda],
        };
        StereoGeometry::from_frame_major(&g, 6).unwrap()
    };
    let isa = Isa::best();
    let mut stream = StereoStream::new();
    for (i, s) in samples.iter().enumerate() {
        let g = geometry(s);
        let full = engine
            .forward(isa, [&frame_imgs(s, 0), &frame_imgs(s, 1), &frame_imgs(s, 2)], [&g.frames[0], &g.frames[1], &g.frames[2]])
            .unwrap()
            .logits;
        let step = stream.step(&engine, isa, &frame_imgs(s, 0), &g.frames[0]).unwrap();
        assert!(step.iter().all(|v| v.is_finite()));
        // Step 1: the scene's first sample is its own previous frame and stereo reference.
        // Step 2: the authors' t−2 is the sample itself (before the scene), the stream's is
        // frame 1; from step 3 on both see t−1 and t−2.
        if i != 1 {
            assert!(step == full, "step {}: the stream's logits differ from the three-frame forward", i + 1);
        }
    }
}
