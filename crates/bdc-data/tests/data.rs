//! The synthetic world reads back through the reader used for real data; broken inputs give
//! errors that name the file; the pipeline reproduces the reference's augmentation matrices.
#[path = "../../../test-support/scratch.rs"]
mod scratch;
use bdc_data::loader::{prepare, Prefetcher, PrepareOptions};
use bdc_data::nuscenes::NuScenes;
use bdc_data::occ3d::Occ3dLabels;
use bdc_data::pipeline::{AugConfig, BevAug};
use bdc_data::synth::{synthesize, Preset, SynthOptions};
use bdc_data::DataError;
use scratch::{scratch, shared_scratch};
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

fn tmp(name: &str) -> scratch::Scratch {
    let d = scratch(name);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn opts(seed: u64) -> SynthOptions {
    SynthOptions { preset: Preset::Tiny, scenes: 2, samples_per_scene: 2, seed, val_fraction: 0.5, test_fraction: 0.0 }
}

/// One small world shared by the tests (written once).
fn world() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = shared_scratch("world");
        synthesize(&d, &opts(7), &|_, _| {}).unwrap();
        d
    })
}

#[test]
fn synthetic_world_reads_back_like_real_data() {
    let root = world();
    let version = NuScenes::detect_version(root).unwrap();
    let ns = NuScenes::open(root, &version).unwrap();
    let train = ns.split_samples("train", None).unwrap();
    let val = ns.split_samples("val", None).unwrap();
    assert_eq!((train.len(), val.len()), (2, 2));
    let info = ns.sample_info(&val[0]).unwrap();
    assert_eq!(info.cameras.iter().map(|c| c.channel.as_str()).collect::<Vec<_>>(), bdc_data::nuscenes::CAMERAS);
    for c in &info.cameras {
        assert!(c.image.is_file(), "{}", c.image.display());
        assert!(c.timestamp >= info.timestamp, "cameras fire after the sample timestamp");
    }
    // Each camera has its own ego pose (the ego moves between shutters).
    assert_ne!(info.cameras[0].ego2global[0][3], info.cameras[5].ego2global[0][3]);
    let labels = Occ3dLabels::load(&info.labels, Some([40, 40, 16])).unwrap();
    assert!(labels.mask_camera.contains(&1) && labels.mask_lidar.contains(&1));
    assert!(info.lidar.as_ref().is_some_and(|p| p.is_file() && std::fs::metadata(p).unwrap().len() % 20 == 0));
    // Network inputs in test mode: 6 × 3 × 64 × 176, the fixtures' reduced geometry.
    let popts = PrepareOptions {
        aug: AugConfig::nuscenes((64, 176)),
        train: false,
        label_dims: Some([40, 40, 16]),
        with_labels: true,
        depth_range: None,
        boxes: None,
        seed: 0,
    };
    let p = prepare(&info, &popts, 0).unwrap();
    assert_eq!(p.imgs.len(), 6 * 3 * 64 * 176);
    assert!(p.imgs.iter().all(|v| v.is_finite()));
    assert!((p.post_rots[0][0][0] - 0.44).abs() < 1e-12 && (p.post_trans[0][1] + 35.0).abs() < 1e-9);
}

#[test]
fn same_seed_same_bytes() {
    let a = world();
    let b = tmp("again");
    synthesize(&b, &opts(7), &|_, _| {}).unwrap();
    for rel in ["v1.0-synth/sample_data.json", "v1.0-synth/ego_pose.json", "splits.json"] {
        assert_eq!(std::fs::read(a.join(rel)).unwrap(), std::fs::read(b.join(rel)).unwrap(), "{rel}");
    }
    let ns = NuScenes::open(a, "v1.0-synth").unwrap();
    for t in ns.split_samples("val", None).unwrap() {
        let info = ns.sample_info(&t).unwrap();
        let other = b.join(info.labels.strip_prefix(a).unwrap());
        assert_eq!(Occ3dLabels::load(&info.labels, None).unwrap(), Occ3dLabels::load(&other, None).unwrap());
        let img = &info.cameras[1].image;
        assert_eq!(std::fs::read(img).unwrap(), std::fs::read(b.join(img.strip_prefix(a).unwrap())).unwrap());
    }
}

#[test]
fn broken_files_give_errors_that_name_them() {
    let root = world();
    let ns = NuScenes::open(root, "v1.0-synth").unwrap();
    let info = ns.sample_info(&ns.split_samples("train", None).unwrap()[0]).unwrap();
    let dir = tmp("broken");
    // Truncated labels.npz.
    let bytes = std::fs::read(&info.labels).unwrap();
    let cut = dir.join("labels.npz");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = Occ3dLabels::load(&cut, None).unwrap_err();
    assert!(matches!(e, DataError::Labels { .. } | DataError::LabelsRead { .. }) && e.to_string().contains("labels.npz"), "{e}");
    // Wrong shape for the config, and a missing array.
    let e = Occ3dLabels::load(&info.labels, Some([200, 200, 16])).unwrap_err();
    assert!(e.to_string().contains("[40, 40, 16]") && e.to_string().contains("[200, 200, 16]"), "{e}");
    let mut l = Occ3dLabels::load(&info.labels, None).unwrap();
    l.semantics[0] = 40;
    let bad = dir.join("bad_class.npz");
    l.save(&bad).unwrap();
    assert!(Occ3dLabels::load(&bad, None).unwrap_err().to_string().contains("class 40"));
    // A missing camera image.
    let mut missing = info.clone();
    missing.cameras[2].image = dir.join("nope.jpg");
    let popts = PrepareOptions {
        aug: AugConfig::nuscenes((64, 176)),
        train: true,
        label_dims: None,
        with_labels: true,
        depth_range: None,
        boxes: None,
        seed: 1,
    };
    let e = prepare(&missing, &popts, 0).unwrap_err();
    assert!(matches!(e, DataError::Image { .. }) && e.to_string().contains("nope.jpg"), "{e}");
    // A corrupt JPEG.
    let corrupt = dir.join("corrupt.jpg");
    std::fs::write(&corrupt, b"\xFF\xD8\xFFnot really").unwrap();
    missing.cameras[2].image = corrupt;
    assert!(prepare(&missing, &popts, 0).unwrap_err().to_string().contains("corrupt.jpg"));
    // A table that refers to a missing token, and a table that is not JSON.
    let copy = copy_tables("tables");
    let tables = copy.join("v1.0-synth");
    let sd = std::fs::read_to_string(tables.join("sample_data.json")).unwrap();
    let first_pose = sd.split("\"ego_pose_token\": \"").nth(1).unwrap().split('"').next().unwrap().to_string();
    std::fs::write(tables.join("sample_data.json"), sd.replacen(&first_pose, "deadbeef", 1)).unwrap();
    let e = NuScenes::open(&copy, "v1.0-synth").err().unwrap();
    assert!(e.to_string().contains("ego_pose") && e.to_string().contains("deadbeef"), "{e}");
    std::fs::write(tables.join("sample.json"), "[{\"token\": ").unwrap();
    let e = NuScenes::open(&copy, "v1.0-synth").err().unwrap();
    assert!(e.to_string().contains("sample.json"), "{e}");
    assert!(NuScenes::open(&copy, "v1.0-trainval").is_err());
}

#[test]
fn bev_flips_are_involutions_and_prefetch_keeps_order() {
    let root = world();
    let ns = NuScenes::open(root, "v1.0-synth").unwrap();
    let tokens: Vec<String> = ns.scenes.iter().flat_map(|s| ns.scene_samples(s).unwrap()).collect();
    let infos: Vec<_> = tokens.iter().map(|t| ns.sample_info(t).unwrap()).collect();
    let l = Occ3dLabels::load(&infos[0].labels, None).unwrap();
    let f = BevAug { flip_dx: true, flip_dy: true };
    assert_eq!(f.apply_labels(&f.apply_labels(&l)), l);
    assert_ne!(f.apply_labels(&l), l);
    assert_eq!(l.semantics[l.index(0, 0, 3)], f.apply_labels(&l).semantics[l.index(39, 39, 3)]);
    let popts = PrepareOptions {
        aug: AugConfig::nuscenes((64, 176)),
        train: true,
        label_dims: Some([40, 40, 16]),
        with_labels: true,
        depth_range: None,
        boxes: None,
        seed: 3,
    };
    let order = vec![3, 0, 2, 1, 3];
    let got: Vec<String> = Prefetcher::new(Arc::new(infos.clone()), order.clone(), popts, 2, 2).map(|r| r.unwrap().token).collect();
    assert_eq!(got, order.iter().map(|&i| infos[i].token.clone()).collect::<Vec<_>>());
}

#[test]
fn every_class_occurs_in_a_default_world() {
    use bdc_data::synth::render::{camera_mask, camera_rig, ego_pose, voxelize};
    use bdc_data::synth::world::World;
    // The default run: 4 scenes × 8 samples, seed 0 (labels only; images do not change them).
    let mut seen = [0usize; 18];
    let grid = Preset::Tiny.grid();
    let cams = camera_rig(400, 225);
    for s in 0..4u64 {
        let world = World::generate(s, 8.0 * 8.0 * 0.5 + 20.0);
        for k in 0..8 {
            let t = k as f64 * 0.5;
            let sem = voxelize(&world, &grid, &ego_pose(&world, t, 8.0), t);
            let vis = camera_mask(&grid, &sem, &cams, 2);
            for (c, v) in sem.iter().zip(&vis) {
                if *v == 1 {
                    seen[*c as usize] += 1;
                }
            }
        }
    }
    let missing: Vec<_> = (0..18).filter(|&c| seen[c] == 0).map(|c| bdc_data::occ3d::CLASS_NAMES[c]).collect();
    assert!(missing.is_empty(), "classes never visible: {missing:?}");
}

#[test]
fn miou_against_a_hand_computed_confusion() {
    use bdc_data::metric::Confusion;
    // Five visible voxels and one masked out: gt [car, car, road, free, free, bus(masked)].
    let gt = [4u8, 4, 11, 17, 17, 3];
    let pred = [4u8, 11, 11, 4, 17, 3];
    let mask = [1u8, 1, 1, 1, 1, 0];
    let mut c = Confusion::default();
    c.add(&gt, &pred, &mask).unwrap();
    // car: tp 1, gt row 2, pred col 2 (one from free) → 1 / 3. road: tp 1, row 1, col 2 → 1/2.
    // free: tp 1, row 2, col 1 → 1/2 (excluded from the mean). bus: masked → NaN, skipped.
    let iou = c.iou();
    assert!((iou[4] - 1.0 / 3.0).abs() < 1e-12 && (iou[11] - 0.5).abs() < 1e-12 && (iou[17] - 0.5).abs() < 1e-12);
    assert!(iou[3].is_nan() && iou[0].is_nan());
    assert!((c.miou() - 100.0 * (1.0 / 3.0 + 0.5) / 2.0).abs() < 1e-9);
    // Accumulating over samples is one confusion, not a mean of per-sample mIoUs.
    let mut d = Confusion::default();
    d.add(&[7u8, 7], &[7u8, 16], &[1, 1]).unwrap();
    c.merge(&d);
    assert!((c.iou()[7] - 0.5).abs() < 1e-12 && (c.iou()[16] - 0.0).abs() < 1e-12);
    assert!((c.miou() - 100.0 * (1.0 / 3.0 + 0.5 + 0.5 + 0.0) / 4.0).abs() < 1e-9);
    assert!(Confusion::default().miou().is_nan());
    // Arrays of different lengths are an error, not a silently shorter sample.
    let before = c.clone();
    let err = c.add(&gt, &pred[..4], &mask).unwrap_err().to_string();
    assert!(err.contains("differ in length") && err.contains('4'), "{err}");
    assert!(c.add(&gt, &pred, &mask[..5]).is_err());
    assert_eq!(c, before, "a refused sample must not be counted");
}

/// A copy of the world's tables under a new root (images stay where they are), and a helper
/// that rewrites one table through JSON.
fn copy_tables(name: &str) -> scratch::Scratch {
    let copy = tmp(name);
    let tables = copy.join("v1.0-synth");
    std::fs::create_dir_all(&tables).unwrap();
    for e in std::fs::read_dir(world().join("v1.0-synth")).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), tables.join(e.file_name())).unwrap();
    }
    std::fs::copy(world().join("splits.json"), copy.join("splits.json")).unwrap();
    copy
}

fn edit_table(root: &Path, table: &str, edit: impl FnOnce(&mut Vec<serde_json::Value>)) {
    let path = root.join("v1.0-synth").join(format!("{table}.json"));
    let mut rows: Vec<serde_json::Value> = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut rows);
    std::fs::write(&path, serde_json::to_string(&rows).unwrap()).unwrap();
}

/// What a hostile user tried: Fortran-ordered labels, degenerate quaternions, an image of the
/// wrong size, a sample chain that leaves its scene. Each is read correctly or refused with
/// the record named.
#[test]
fn hostile_tables_labels_and_images_are_read_right_or_refused() {
    let root = world();
    let ns = NuScenes::open(root, "v1.0-synth").unwrap();
    let info = ns.sample_info(&ns.split_samples("train", None).unwrap()[0]).unwrap();
    let dir = tmp("hostile");
    // `np.savez_compressed(f, semantics=np.asfortranarray(a), ...)`: the same voxels.
    let l = Occ3dLabels::load(&info.labels, None).unwrap();
    let [x, y, z] = l.dims;
    let fortran = dir.join("fortran.npz");
    {
        use npyz::WriterBuilder;
        let mut npz = npyz::npz::NpzWriter::create(&fortran).unwrap();
        for (name, data) in [("semantics", &l.semantics), ("mask_lidar", &l.mask_lidar), ("mask_camera", &l.mask_camera)] {
            let mut w = npz
                .array::<u8>(name, Default::default())
                .unwrap()
                .default_dtype()
                .shape(&[x as u64, y as u64, z as u64])
                .order(npyz::Order::Fortran)
                .begin_nd()
                .unwrap();
            // Column-major: x fastest.
            for k in 0..z {
                for j in 0..y {
                    for i in 0..x {
                        w.push(&data[l.index(i, j, k)]).unwrap();
                    }
                }
            }
            w.finish().unwrap();
        }
    }
    assert_eq!(Occ3dLabels::load(&fortran, Some(l.dims)).unwrap(), l, "a Fortran-ordered file must read as the same voxels");

    // An image whose size is not the one sample_data records.
    let mut resized = info.clone();
    resized.cameras[3].height += 2;
    let popts = PrepareOptions {
        aug: AugConfig::nuscenes((64, 176)),
        train: false,
        label_dims: None,
        with_labels: false,
        depth_range: None,
        boxes: None,
        seed: 0,
    };
    let e = prepare(&resized, &popts, 0).unwrap_err().to_string();
    assert!(e.contains("sample_data records") && e.contains(".jpg"), "{e}");

    // Zero, overflowing and far-from-unit quaternions (JSON cannot hold NaN or infinity).
    for (table, bad) in [
        ("ego_pose", serde_json::json!({"rotation": [0.0, 0.0, 0.0, 0.0]})),
        ("ego_pose", serde_json::json!({"rotation": [1e308, 0.0, 0.0, 1e308]})),
        ("calibrated_sensor", serde_json::json!({"rotation": [3.0, 0.0, 0.0, 0.0]})),
    ] {
        let copy = copy_tables("quat");
        let mut token = String::new();
        edit_table(&copy, table, |rows| {
            token = rows[0]["token"].as_str().unwrap().to_string();
            for (k, v) in bad.as_object().unwrap() {
                rows[0][k] = v.clone();
            }
        });
        let e = NuScenes::open(&copy, "v1.0-synth").err().expect("must be refused").to_string();
        assert!(e.contains(&token) && e.contains(table) && e.contains("unit quaternion"), "{table} {bad}: {e}");
    }

    // A `next` link into another scene: the validation scene's samples would train.
    let copy = copy_tables("chain");
    let (mut scene_a, mut scene_b_first) = (String::new(), String::new());
    edit_table(&copy, "scene", |rows| {
        scene_a = rows[0]["token"].as_str().unwrap().to_string();
        scene_b_first = rows[1]["first_sample_token"].as_str().unwrap().to_string();
    });
    edit_table(&copy, "sample", |rows| {
        let last = rows.iter_mut().find(|r| r["scene_token"] == scene_a.as_str() && r["next"] == "").unwrap();
        last["next"] = serde_json::json!(scene_b_first);
    });
    let ns = NuScenes::open(&copy, "v1.0-synth").unwrap();
    let e = (ns.split_samples("train", None).and(ns.split_samples("val", None))).unwrap_err().to_string();
    assert!(e.contains("belongs to scene") && e.contains(&scene_b_first), "{e}");
}

/// The renderer casts each pixel only against the boxes whose projected corner hull holds it;
/// the image must equal casting against every box, on every camera (boxes beside, behind and
/// partly behind the camera, at several instants and seeds, moving vehicles included).
#[test]
fn culled_render_equals_the_unculled_reference() {
    use bdc_data::synth::render::{camera_rig, ego_pose, render_camera, render_camera_reference};
    use bdc_data::synth::world::World;
    let cams = camera_rig(96, 54);
    for (seed, t) in [(3u64, 0.0), (11, 1.5), (29, 3.25)] {
        let world = World::generate(seed, 60.0);
        let ego = ego_pose(&world, t, 8.0);
        for cam in &cams {
            let fast = render_camera(&world, cam, &ego, t);
            let plain = render_camera_reference(&world, cam, &ego, t);
            let differing = fast.pixels().zip(plain.pixels()).filter(|(a, b)| a != b).count();
            assert_eq!(differing, 0, "seed {seed}, t {t}, {}: {differing} pixels differ", cam.channel);
        }
    }
}

/// Samples are synthesized in parallel; the world must not depend on the thread count.
#[test]
fn synthesis_is_the_same_on_one_thread_and_on_several() {
    let one = tmp("one-thread");
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    pool.install(|| synthesize(&one, &opts(7), &|_, _| {})).unwrap();
    let several = world();
    let mut files = Vec::new();
    fn walk(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) {
        for e in std::fs::read_dir(dir).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                walk(root, &p, out)
            } else {
                out.push(p.strip_prefix(root).unwrap().to_path_buf())
            }
        }
    }
    walk(&one, &one, &mut files);
    files.sort();
    assert!(files.len() > 20, "{} files", files.len());
    for f in &files {
        if f.extension().is_some_and(|e| e == "npz") {
            // The zip entries carry their write time; compare the arrays.
            let (a, b) = (Occ3dLabels::load(&one.join(f), None).unwrap(), Occ3dLabels::load(&several.join(f), None).unwrap());
            assert!(a.semantics == b.semantics && a.mask_camera == b.mask_camera && a.mask_lidar == b.mask_lidar, "{}", f.display());
        } else {
            assert!(std::fs::read(one.join(f)).unwrap() == std::fs::read(several.join(f)).unwrap(), "{} differs", f.display());
        }
    }
}
