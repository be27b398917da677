//! `bdc-occ synth`: a procedural driving world written in exactly the on-disk layout of
//! nuScenes + Occ3D (tables, camera JPEGs, lidar `.pcd.bin`, `gts/.../labels.npz`), so that the
//! same reader serves real and synthetic data and the official devkit opens it.
pub mod annotations;
pub mod render;
pub mod world;

use crate::error::{io_err, DataError, Result};
use crate::geometry::{mat_to_quat, Mat3, Mat4};
use crate::nuscenes::{CalibratedSensor, EgoPose, Sample, SampleData, Scene, Sensor, SplitFile, CAMERAS};
use crate::occ3d::Occ3dLabels;
use rayon::prelude::*;
use render::{camera_mask, camera_rig, ego_pose, render_camera, voxelize, Grid, Lidar};
use serde::Serialize;
use serde_json::json;
use std::path::Path;
use world::{Rng, World};

/// One sensor file of a sample: channel index, timestamp, ego pose, relative path, image size, format.
type ChannelFile = (usize, i64, Mat4, String, u32, u32, &'static str);
/// What one sample's worker hands back: its sensor files and the objects it annotates
/// (box index, lidar points).
type SampleFiles = (Vec<ChannelFile>, Vec<(usize, i64)>);

/// Size presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Preset {
    /// A small, coarse world for the demo and tests: 400×225 images, 40×40×16 voxels of 2 m.
    Tiny,
    /// Occ3D geometry: 1600×900 images, 200×200×16 voxels of 0.4 m.
    Occ3d,
}

impl Preset {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "tiny" => Some(Preset::Tiny),
            "occ3d" => Some(Preset::Occ3d),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Preset::Tiny => "tiny",
            Preset::Occ3d => "occ3d",
        }
    }

    pub fn image_size(self) -> (u32, u32) {
        match self {
            Preset::Tiny => (400, 225),
            Preset::Occ3d => (1600, 900),
        }
    }

    pub fn grid(self) -> Grid {
        let xy = match self {
            Preset::Tiny => 2.0,
            Preset::Occ3d => 0.4,
        };
        Grid { x: [-40.0, 40.0, xy], y: [-40.0, 40.0, xy], z: [-1.0, 5.4, 0.4] }
    }

    pub fn lidar(self) -> Lidar {
        Lidar { origin: [0.94, 0.0, 1.84], beams: 32, azimuths: if self == Preset::Tiny { 360 } else { 1084 } }
    }

    /// Pixel stride of the camera-visibility rays.
    pub fn mask_stride(self) -> usize {
        match self {
            Preset::Tiny => 2,
            Preset::Occ3d => 4,
        }
    }
}

#[derive(Debug, Clone)]
pub struct SynthOptions {
    pub preset: Preset,
    pub scenes: usize,
    pub samples_per_scene: usize,
    pub seed: u64,
    /// Fraction of scenes (at least one) put in the `val` split.
    pub val_fraction: f64,
    /// Fraction of scenes put in the `test` split (none for 0): held out from every choice of
    /// settings, which `val` is for, so that a reported score is no validation score.
    pub test_fraction: f64,
}

pub const VERSION: &str = "v1.0-synth";
const SAMPLE_PERIOD_US: i64 = 500_000;
const EGO_SPEED: f64 = 8.0;

fn token(rng: &mut Rng) -> String {
    format!("{:016x}{:016x}", rng.next_u64(), rng.next_u64())
}

fn write_json<T: Serialize>(dir: &Path, name: &str, value: &T) -> Result<()> {
    let path = dir.join(format!("{name}.json"));
    let text =
        serde_json::to_string_pretty(value).map_err(|source| DataError::Json { path: path.clone(), table: name.to_string(), source })?;
    std::fs::write(&path, text).map_err(|e| io_err(&path, e))
}

fn quat_of(m: &Mat4) -> [f64; 4] {
    let r: Mat3 = [0, 1, 2].map(|i| [m[i][0], m[i][1], m[i][2]]);
    mat_to_quat(&r)
}

/// Writes a world under `out`. `progress(done, total)` is called after every sample.
pub fn synthesize(out: &Path, opts: &SynthOptions, progress: &(dyn Fn(usize, usize) + Sync)) -> Result<()> {
    let (w, h) = opts.preset.image_size();
    let grid = opts.preset.grid();
    let lidar = opts.preset.lidar();
    let cams = camera_rig(w, h);
    let table_dir = out.join(VERSION);
    std::fs::create_dir_all(&table_dir).map_err(|e| io_err(&table_dir, e))?;
    let mut rng = Rng::new(opts.seed);
    // Sensors and their (fixed) calibrations.
    let mut sensors = Vec::new();
    let mut calibs = Vec::new();
    for cam in &cams {
        let st = token(&mut rng);
        sensors.push(Sensor { token: st.clone(), channel: cam.channel.into(), modality: "camera".into() });
        let k = cam.intrinsic;
        calibs.push(CalibratedSensor {
            token: token(&mut rng),
            sensor_token: st,
            translation: [cam.sensor2ego[0][3], cam.sensor2ego[1][3], cam.sensor2ego[2][3]],
            rotation: quat_of(&cam.sensor2ego),
            camera_intrinsic: k.iter().map(|r| r.to_vec()).collect(),
        });
    }
    let lidar_sensor = token(&mut rng);
    sensors.push(Sensor { token: lidar_sensor.clone(), channel: "LIDAR_TOP".into(), modality: "lidar".into() });
    let lidar_calib = CalibratedSensor {
        token: token(&mut rng),
        sensor_token: lidar_sensor,
        translation: lidar.origin,
        rotation: [1.0, 0.0, 0.0, 0.0],
        camera_intrinsic: Vec::new(),
    };
    calibs.push(lidar_calib.clone());

    let log_token = token(&mut rng);
    let mut scenes = Vec::new();
    let mut samples = Vec::new();
    let mut sample_data: Vec<SampleData> = Vec::new();
    let mut ego_poses = Vec::new();
    let total = opts.scenes * opts.samples_per_scene;
    let finished = std::sync::atomic::AtomicUsize::new(0);
    let n_val = ((opts.scenes as f64 * opts.val_fraction).round() as usize).clamp(1, opts.scenes.max(1));
    let n_test = ((opts.scenes as f64 * opts.test_fraction).round() as usize).min(opts.scenes.saturating_sub(n_val));
    let mut splits = SplitFile::default();
    let mut annotator = annotations::Annotator::new(opts.seed);
    for s in 0..opts.scenes {
        let scene_seed = opts.seed.wrapping_mul(1_000_003).wrapping_add(s as u64);
        let length = EGO_SPEED * opts.samples_per_scene as f64 * SAMPLE_PERIOD_US as f64 / 1e6 + 20.0;
        let world = World::generate(scene_seed, length);
        let name = format!("scene-synth-{s:04}");
        if s >= opts.scenes - n_test {
            splits.test.push(name.clone())
        } else if s >= opts.scenes - n_test - n_val {
            splits.val.push(name.clone())
        } else {
            splits.train.push(name.clone())
        }
        let scene_token = token(&mut rng);
        let start_us = 1_533_000_000_000_000i64 + s as i64 * 3_600_000_000;
        let sample_tokens: Vec<String> = (0..opts.samples_per_scene).map(|_| token(&mut rng)).collect();
        // Per channel, the previous sample_data token (for the prev/next chains).
        let mut prev_sd: Vec<Option<usize>> = vec![None; cams.len() + 1];
        // The sensors of every sample, in parallel (they draw nothing from `rng`); the tables
        // are then written in order, so a seed gives the same world on any thread count.
        let sensor_files: Vec<SampleFiles> = sample_tokens
            .par_iter()
            .enumerate()
            .map(|(k, st)| -> Result<SampleFiles> {
                let ts = start_us + k as i64 * SAMPLE_PERIOD_US;
                let t = (ts - start_us) as f64 / 1e6;
                // Labels in the ego frame of the sample (lidar) timestamp.
                let ego = ego_pose(&world, t, EGO_SPEED);
                let semantics = voxelize(&world, &grid, &ego, t);
                let mask_camera = camera_mask(&grid, &semantics, &cams, opts.preset.mask_stride());
                let (points, mask_lidar, hits) = lidar.sweep(&world, &grid, &semantics, &ego, t);
                let seen = annotations::seen(&world, [ego[0][3], ego[1][3]], t, &hits);
                let labels = Occ3dLabels { dims: grid.dims(), semantics, mask_lidar, mask_camera };
                labels.save(&out.join("gts").join(&name).join(st).join("labels.npz"))?;
                // Sensors: each camera at its own timestamp and ego pose.
                let mut channel_files = Vec::new();
                for (ci, cam) in cams.iter().enumerate() {
                    let cts = ts + cam.time_offset_us;
                    let ct = (cts - start_us) as f64 / 1e6;
                    let cego = ego_pose(&world, ct, EGO_SPEED);
                    let img = render_camera(&world, cam, &cego, ct);
                    let rel = format!("samples/{}/{}__{}__{}.jpg", cam.channel, name, cam.channel, cts);
                    let path = out.join(&rel);
                    std::fs::create_dir_all(path.parent().unwrap()).map_err(|e| io_err(&path, e))?;
                    img.save_with_format(&path, image::ImageFormat::Jpeg)
                        .map_err(|source| DataError::ImageCodec { path: path.clone(), source })?;
                    channel_files.push((ci, cts, cego, rel, w, h, "jpg"));
                }
                let rel = format!("samples/LIDAR_TOP/{name}__LIDAR_TOP__{ts}.pcd.bin");
                let path = out.join(&rel);
                std::fs::create_dir_all(path.parent().unwrap()).map_err(|e| io_err(&path, e))?;
                let bytes: Vec<u8> = points.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect();
                std::fs::write(&path, bytes).map_err(|e| io_err(&path, e))?;
                channel_files.push((cams.len(), ts, ego, rel, 0, 0, "pcd"));
                let finished = finished.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                progress(finished, total);
                Ok((channel_files, seen))
            })
            .collect::<Result<_>>()?;
        for ((k, st), (channel_files, seen)) in sample_tokens.iter().enumerate().zip(sensor_files) {
            let ts = start_us + k as i64 * SAMPLE_PERIOD_US;
            annotator.add_sample(s, &world, st, (ts - start_us) as f64 / 1e6, &seen);
            samples.push(Sample {
                token: st.clone(),
                timestamp: ts,
                prev: if k > 0 { sample_tokens[k - 1].clone() } else { String::new() },
                next: sample_tokens.get(k + 1).cloned().unwrap_or_default(),
                scene_token: scene_token.clone(),
            });
            for (ci, cts, pose, rel, w, h, fmt) in channel_files {
                let et = token(&mut rng);
                ego_poses.push(EgoPose {
                    token: et.clone(),
                    timestamp: cts,
                    rotation: quat_of(&pose),
                    translation: [pose[0][3], pose[1][3], pose[2][3]],
                });
                let sd_token = token(&mut rng);
                let idx = sample_data.len();
                if let Some(p) = prev_sd[ci] {
                    sample_data[p].next = sd_token.clone();
                }
                sample_data.push(SampleData {
                    token: sd_token,
                    sample_token: st.clone(),
                    ego_pose_token: et,
                    calibrated_sensor_token: calibs[ci].token.clone(),
                    timestamp: cts,
                    fileformat: fmt.into(),
                    is_key_frame: true,
                    height: h,
                    width: w,
                    filename: rel,
                    prev: prev_sd[ci].map(|p| sample_data[p].token.clone()).unwrap_or_default(),
                    next: String::new(),
                });
                prev_sd[ci] = Some(idx);
            }
        }
        scenes.push(Scene {
            token: scene_token,
            log_token: log_token.clone(),
            nbr_samples: opts.samples_per_scene,
            first_sample_token: sample_tokens.first().cloned().unwrap_or_default(),
            last_sample_token: sample_tokens.last().cloned().unwrap_or_default(),
            name,
            description: format!("procedural street, seed {scene_seed}"),
        });
    }
    write_json(&table_dir, "scene", &scenes)?;
    write_json(&table_dir, "sample", &samples)?;
    write_json(&table_dir, "sample_data", &sample_data)?;
    write_json(&table_dir, "ego_pose", &ego_poses)?;
    write_json(&table_dir, "calibrated_sensor", &calibs)?;
    write_json(&table_dir, "sensor", &sensors)?;
    // The remaining nuScenes tables, so that the devkit loads the folder.
    let map_token = token(&mut rng);
    write_json(
        &table_dir,
        "log",
        &json!([{"token": log_token, "logfile": "synth", "vehicle": "synth-ego", "date_captured": "2026-12-12", "location": "synth-town"}]),
    )?;
    write_json(&table_dir, "map", &json!([{"token": map_token, "log_tokens": [log_token], "category": "semantic_prior", "filename": ""}]))?;
    // Object classes under their nuScenes category names (the devkit maps those to its
    // detection classes), the ground and structure classes under Occ3D's.
    let categories: Vec<_> = crate::occ3d::CLASS_NAMES[..17]
        .iter()
        .enumerate()
        .map(|(c, n)| {
            let name = annotations::OBJECT_CATEGORIES.get(c).map(|s| s.to_string()).unwrap_or_else(|| format!("synth.{n}"));
            json!({"token": token(&mut rng), "name": name, "description": format!("Occ3D class {n}")})
        })
        .collect();
    let category_tokens: Vec<String> = categories.iter().map(|c| c["token"].as_str().unwrap_or_default().to_string()).collect();
    write_json(&table_dir, "category", &categories)?;
    write_json(&table_dir, "attribute", &annotator.attributes)?;
    write_json(
        &table_dir,
        "visibility",
        &json!([
            {"token": "1", "level": "v0-40", "description": "visibility of whole object is between 0 and 40%"},
            {"token": "2", "level": "v40-60", "description": "visibility of whole object is between 40 and 60%"},
            {"token": "3", "level": "v60-80", "description": "visibility of whole object is between 60 and 80%"},
            {"token": "4", "level": "v80-100", "description": "visibility of whole object is between 80 and 100%"}
        ]),
    )?;
    write_json(&table_dir, "instance", &annotator.instances(&category_tokens))?;
    write_json(&table_dir, "sample_annotation", &annotator.annotations)?;
    write_json(out, "splits", &splits)?;
    write_json(
        out,
        "synth",
        &json!({
            "version": VERSION,
            "preset": opts.preset.name(),
            "seed": opts.seed,
            "scenes": opts.scenes,
            "samples_per_scene": opts.samples_per_scene,
            "image_size": [w, h],
            "grid": {"x": grid.x, "y": grid.y, "z": grid.z},
            "cameras": CAMERAS,
        }),
    )?;
    Ok(())
}
