//! The 4D model's data: sample sequences through nuScenes' `prev` links (a frame before the
//! scene start is the key sample itself, as the authors' `get_adj_info` substitutes), the key
//! frame's augmentation on the adjacent images, frame-major geometry, and the sparse lidar
//! depth maps of the depth loss; the synthetic world moves the ego like a car in town.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_data::loader::{depth_maps, prepare, read_lidar_points, PrepareOptions};
use bdc_data::nuscenes::NuScenes;
use bdc_data::pipeline::AugConfig;
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use scratch::{scratch, shared_scratch};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

fn world() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = shared_scratch("world");
        synthesize(
            &d,
            &SynthOptions { preset: Preset::Tiny, scenes: 2, samples_per_scene: 3, seed: 11, val_fraction: 0.5, test_fraction: 0.0 },
            &|_, _| {},
        )
        .unwrap();
        d
    })
}

fn open() -> NuScenes {
    let root = world();
    NuScenes::open(root, &NuScenes::detect_version(root).unwrap()).unwrap()
}

#[test]
fn sequences_follow_prev_links_and_stop_at_the_scene_start() {
    let ns = open();
    for scene in &ns.scenes {
        let tokens = ns.scene_samples(scene).unwrap();
        assert_eq!(tokens.len(), 3);
        let adj = |i: usize| ns.sample_sequence(&tokens[i], 2).unwrap().adjacent.iter().map(|a| a.token.clone()).collect::<Vec<_>>();
        // First sample: itself twice; second: the first, then itself (t−2 is before the
        // scene); third: the second, then the first.
        assert_eq!(adj(0), vec![tokens[0].clone(), tokens[0].clone()]);
        assert_eq!(adj(1), vec![tokens[0].clone(), tokens[1].clone()]);
        assert_eq!(adj(2), vec![tokens[1].clone(), tokens[0].clone()]);
    }
}

#[test]
fn the_ego_moves_a_realistic_amount_between_samples() {
    let ns = open();
    let scene = &ns.scenes[0];
    let tokens = ns.scene_samples(scene).unwrap();
    let pos = |t: &str| {
        let i = ns.sample_info(t).unwrap();
        let m = i.cameras[0].ego2global;
        ([m[0][3], m[1][3]], i.timestamp)
    };
    for w in tokens.windows(2) {
        let ((a, ta), (b, tb)) = (pos(&w[0]), pos(&w[1]));
        let (dist, dt) = ((a[0] - b[0]).hypot(a[1] - b[1]), (tb - ta) as f64 * 1e-6);
        // nuScenes key frames are 0.5 s apart; town driving is 2–15 m/s.
        assert!((0.4..=0.6).contains(&dt), "{dt} s between key frames");
        assert!((1.0..=7.5).contains(&dist), "the ego moved {dist} m in {dt} s");
    }
}

#[test]
fn adjacent_frames_share_the_key_frames_augmentation_and_depth_maps_are_sparse_lidar() {
    let ns = open();
    let tokens = ns.scene_samples(&ns.scenes[0]).unwrap();
    let seq = ns.sample_sequence(&tokens[2], 2).unwrap();
    let (h, w) = (64usize, 176usize);
    let plane = 3 * h * w;
    let popts = |depth| PrepareOptions {
        aug: AugConfig::nuscenes((h as u32, w as u32)),
        train: true,
        label_dims: None,
        with_labels: true,
        depth_range: depth,
        boxes: None,
        seed: 5,
    };
    let p = prepare(&seq, &popts(Some([1.0, 45.0])), 9).unwrap();
    assert_eq!(p.frames, 3);
    assert_eq!(p.imgs.len(), 18 * plane);
    // The key frame alone with the same draw: the same augmentation, so the same key images
    // at the camera-major slots n·3 + 0, and the same post-transforms.
    let mut key = seq.clone();
    key.adjacent.clear();
    let k = prepare(&key, &popts(None), 9).unwrap();
    assert_eq!(k.frames, 1);
    for n in 0..6 {
        assert_eq!(&p.imgs[n * 3 * plane..(n * 3 + 1) * plane], &k.imgs[n * plane..(n + 1) * plane], "camera {n}");
        // The previous frame's image differs (the ego moved).
        assert_ne!(&p.imgs[(n * 3 + 1) * plane..(n * 3 + 2) * plane], &k.imgs[n * plane..(n + 1) * plane]);
    }
    assert_eq!(p.post_rots.len(), 18);
    for f in 0..3 {
        for n in 0..6 {
            assert_eq!(p.post_rots[f * 6 + n], k.post_rots[n]);
            assert_eq!(p.post_trans[f * 6 + n], k.post_trans[n]);
            assert_eq!(p.intrins[f * 6 + n], k.intrins[n]);
            // Frame-major poses: frame f's cameras at their own timestamps.
            assert_eq!(p.ego2globals[f * 6 + n], [&seq, &seq.adjacent[0], &seq.adjacent[1]][f].cameras[n].ego2global);
        }
    }
    // Depth maps: one per camera, sparse, every value in [1, 45) m.
    let d = p.gt_depth.as_ref().unwrap();
    assert_eq!(d.len(), 6 * h * w);
    let hits = d.iter().filter(|&&v| v > 0.0).count();
    assert!(hits > 100 && hits < d.len() / 2, "{hits} of {} pixels have depth", d.len());
    assert!(d.iter().all(|&v| v == 0.0 || (1.0..45.0).contains(&v)));
    // The same sweep without augmentation: a shorter range keeps fewer points, none beyond it.
    let near = depth_maps(&seq, &k.post_rots, &k.post_trans, (h, w), [1.0, 10.0]).unwrap();
    assert!(near.iter().all(|&v| v == 0.0 || v < 10.0) && near.iter().filter(|&&v| v > 0.0).count() < hits);
}

#[test]
fn a_truncated_lidar_sweep_is_refused_by_name() {
    let ns = open();
    let info = ns.sample_info(&ns.scene_samples(&ns.scenes[0]).unwrap()[0]).unwrap();
    let src = info.lidar.clone().unwrap();
    assert!(!read_lidar_points(&src).unwrap().is_empty());
    let bytes = std::fs::read(&src).unwrap();
    let bad = scratch("bdc-truncated-sweep.pcd.bin");
    std::fs::write(&bad, &bytes[..bytes.len() - 7]).unwrap();
    let err = read_lidar_points(&bad).unwrap_err().to_string();
    assert!(err.contains("bdc-truncated-sweep") && err.contains("truncated"), "{err}");
    let mut missing = info.clone();
    missing.lidar = None;
    assert!(depth_maps(&missing, &[], &[], (64, 176), [1.0, 45.0]).unwrap_err().to_string().contains("LIDAR_TOP"));
}
