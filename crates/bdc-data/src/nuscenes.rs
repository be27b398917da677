//! The nuScenes tables as users download them (`<root>/<version>/*.json`), indexed by token, and
//! the per-sample camera set the network consumes (spec §3.2–3.3, §4): six camera images in the
//! fixed order, each with its intrinsics, sensor→ego and ego→global at that camera's own
//! timestamp, plus the Occ3D labels path `gts/<scene_name>/<sample_token>/labels.npz`.
use crate::error::{io_err, missing, DataError, Result};
use crate::geometry::{pose, Mat3, Mat4};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Camera order of the network (index 0 = key ego frame; spec §3.2).
pub const CAMERAS: [&str; 6] = ["CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"];

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Scene {
    pub token: String,
    pub log_token: String,
    pub nbr_samples: usize,
    pub first_sample_token: String,
    pub last_sample_token: String,
    pub name: String,
    #[serde(default)]
    pub description: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Sample {
    pub token: String,
    pub timestamp: i64,
    pub prev: String,
    pub next: String,
    pub scene_token: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SampleData {
    pub token: String,
    pub sample_token: String,
    pub ego_pose_token: String,
    pub calibrated_sensor_token: String,
    pub timestamp: i64,
    pub fileformat: String,
    pub is_key_frame: bool,
    pub height: u32,
    pub width: u32,
    pub filename: String,
    pub prev: String,
    pub next: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EgoPose {
    pub token: String,
    pub timestamp: i64,
    /// Quaternion w, x, y, z.
    pub rotation: [f64; 4],
    pub translation: [f64; 3],
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CalibratedSensor {
    pub token: String,
    pub sensor_token: String,
    pub translation: [f64; 3],
    pub rotation: [f64; 4],
    /// 3×3 for cameras, empty for lidar/radar.
    #[serde(default)]
    pub camera_intrinsic: Vec<Vec<f64>>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Sensor {
    pub token: String,
    pub channel: String,
    pub modality: String,
}

/// The tables the reader needs, indexed.
pub struct NuScenes {
    pub root: PathBuf,
    pub version: String,
    pub scenes: Vec<Scene>,
    pub samples: HashMap<String, Sample>,
    sample_data: HashMap<String, SampleData>,
    ego_poses: HashMap<String, EgoPose>,
    calibrated: HashMap<String, CalibratedSensor>,
    /// sample token → channel → key-frame sample_data token.
    key_data: HashMap<String, HashMap<String, String>>,
}

/// One camera of one sample, as the network sees it.
#[derive(Debug, Clone)]
pub struct CameraInfo {
    pub channel: String,
    pub image: PathBuf,
    pub width: u32,
    pub height: u32,
    pub intrinsic: Mat3,
    pub sensor2ego: Mat4,
    /// Ego → global at this camera's timestamp.
    pub ego2global: Mat4,
    pub timestamp: i64,
}

/// A key-frame sample with its six cameras and its labels path.
#[derive(Debug, Clone)]
pub struct SampleInfo {
    pub token: String,
    pub scene_name: String,
    pub timestamp: i64,
    pub cameras: Vec<CameraInfo>,
    pub labels: PathBuf,
    /// The lidar sweep, when the sample has one.
    pub lidar: Option<PathBuf>,
    /// The sweep's calibration: lidar → ego, and ego → global at the sweep's timestamp.
    pub lidar_pose: Option<(Mat4, Mat4)>,
    /// The 4D model's adjacent frames, newest first (see [`NuScenes::sample_sequence`]);
    /// empty for the single-frame model.
    pub adjacent: Vec<SampleInfo>,
    /// The detector's ground truth in the ego frame ([`crate::detection::boxes::gt_boxes`]);
    /// empty unless the caller attached it (the occupancy task never reads the boxes).
    pub gt_boxes: Vec<crate::detection::boxes::DetBox>,
}

fn read_table<T: for<'de> Deserialize<'de>>(dir: &Path, name: &str) -> Result<Vec<T>> {
    let path = dir.join(format!("{name}.json"));
    let text = std::fs::read_to_string(&path).map_err(|e| io_err(&path, e))?;
    serde_json::from_str(&text).map_err(|source| DataError::Json { path, table: name.into(), source })
}

/// A pose record is usable: a finite translation and a rotation that is a unit quaternion up to
/// rounding (nuScenes stores unit quaternions; a zero, huge or non-finite one is corruption,
/// which normalising would silently turn into some rotation).
///
/// Translations are bounded too (`max_translation` metres per axis): a finite but absurd one
/// (1e300) gave a silently lower mIoU and a `null` RayIoU, not an error. nuScenes' maps span a
/// few kilometres, and a sensor sits within metres of the ego.
fn check_pose(table: &str, token: &str, q: [f64; 4], t: [f64; 3], max_translation: f64) -> Result<()> {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !norm.is_finite() || !(0.9..=1.1).contains(&norm) {
        return Err(DataError::Invalid(format!("{table} {token}: rotation {q:?} is not a unit quaternion (norm {norm})")));
    }
    if t.iter().any(|v| !v.is_finite()) {
        return Err(DataError::Invalid(format!("{table} {token}: translation {t:?} is not finite")));
    }
    if t.iter().any(|v| v.abs() > max_translation) {
        return Err(DataError::Invalid(format!("{table} {token}: translation {t:?} is beyond ±{max_translation} m on an axis")));
    }
    Ok(())
}

/// The largest ego position per axis, in metres (nuScenes' largest map is about 3 km across).
const MAX_EGO_TRANSLATION: f64 = 1.0e6;
/// The largest sensor offset from the ego per axis, in metres.
const MAX_SENSOR_TRANSLATION: f64 = 100.0;

fn by_token<T>(v: Vec<T>, token: impl Fn(&T) -> String) -> HashMap<String, T> {
    v.into_iter().map(|r| (token(&r), r)).collect()
}

fn get<'a, T>(map: &'a HashMap<String, T>, table: &str, token: &str, from: &str) -> Result<&'a T> {
    map.get(token).ok_or_else(|| DataError::MissingToken { table: table.into(), token: token.into(), from: from.into() })
}

impl NuScenes {
    /// Opens `<root>/<version>/`.
    pub fn open(root: &Path, version: &str) -> Result<Self> {
        let dir = root.join(version);
        if !dir.is_dir() {
            return Err(missing(&dir, "no such nuScenes table folder (is --data the dataset root, and the version right?)"));
        }
        let scenes: Vec<Scene> = read_table(&dir, "scene")?;
        let samples = by_token(read_table::<Sample>(&dir, "sample")?, |r| r.token.clone());
        let sample_data = by_token(read_table::<SampleData>(&dir, "sample_data")?, |r| r.token.clone());
        let ego_poses = by_token(read_table::<EgoPose>(&dir, "ego_pose")?, |r| r.token.clone());
        let calibrated = by_token(read_table::<CalibratedSensor>(&dir, "calibrated_sensor")?, |r| r.token.clone());
        let sensors = by_token(read_table::<Sensor>(&dir, "sensor")?, |r| r.token.clone());
        for e in ego_poses.values() {
            check_pose("ego_pose", &e.token, e.rotation, e.translation, MAX_EGO_TRANSLATION)?;
        }
        for c in calibrated.values() {
            check_pose("calibrated_sensor", &c.token, c.rotation, c.translation, MAX_SENSOR_TRANSLATION)?;
        }
        let mut key_data: HashMap<String, HashMap<String, String>> = HashMap::new();
        for sd in sample_data.values().filter(|sd| sd.is_key_frame) {
            let from = format!("sample_data {}", sd.token);
            let cs = get(&calibrated, "calibrated_sensor", &sd.calibrated_sensor_token, &from)?;
            let sensor = get(&sensors, "sensor", &cs.sensor_token, &format!("calibrated_sensor {}", cs.token))?;
            get(&samples, "sample", &sd.sample_token, &from)?;
            get(&ego_poses, "ego_pose", &sd.ego_pose_token, &from)?;
            key_data.entry(sd.sample_token.clone()).or_default().insert(sensor.channel.clone(), sd.token.clone());
        }
        Ok(Self { root: root.to_path_buf(), version: version.into(), scenes, samples, sample_data, ego_poses, calibrated, key_data })
    }

    /// The version folder under `root`: the one given, or the only `v1.0-*` folder there.
    pub fn detect_version(root: &Path) -> Result<String> {
        let entries = std::fs::read_dir(root).map_err(|e| io_err(root, e))?;
        let mut found: Vec<String> = entries
            .filter_map(|e| e.ok())
            .filter(|e| e.path().join("sample.json").is_file())
            .map(|e| e.file_name().to_string_lossy().to_string())
            .collect();
        found.sort();
        match found.len() {
            1 => Ok(found.remove(0)),
            0 => Err(missing(root, "no nuScenes version folder (with sample.json) found")),
            _ => Err(missing(root, format!("several versions found ({}); pass one", found.join(", ")))),
        }
    }

    /// The key-frame samples of a scene in time order.
    pub fn scene_samples(&self, scene: &Scene) -> Result<Vec<String>> {
        let mut out = Vec::new();
        let mut token = scene.first_sample_token.clone();
        while !token.is_empty() {
            let s = get(&self.samples, "sample", &token, &format!("scene {}", scene.name))?;
            // A `next` link into another scene would pull that scene's samples into this
            // scene's split (training samples into validation, say).
            if s.scene_token != scene.token {
                return Err(DataError::Invalid(format!(
                    "scene {}: its sample chain reaches sample {token}, which belongs to scene {}",
                    scene.name, s.scene_token
                )));
            }
            out.push(token.clone());
            if out.len() > self.samples.len() {
                return Err(DataError::Invalid(format!("scene {}: sample chain loops", scene.name)));
            }
            token = s.next.clone();
        }
        Ok(out)
    }

    /// Everything the network needs of one sample.
    pub fn sample_info(&self, sample_token: &str) -> Result<SampleInfo> {
        let sample = get(&self.samples, "sample", sample_token, "the caller")?;
        let scene = self.scenes.iter().find(|s| s.token == sample.scene_token).ok_or_else(|| DataError::MissingToken {
            table: "scene".into(),
            token: sample.scene_token.clone(),
            from: format!("sample {sample_token}"),
        })?;
        let data = self.key_data.get(sample_token);
        let mut cameras = Vec::new();
        for channel in CAMERAS {
            let sd_token = data
                .and_then(|d| d.get(channel))
                .ok_or_else(|| DataError::Invalid(format!("sample {sample_token} has no key-frame {channel} image")))?;
            let sd = &self.sample_data[sd_token];
            let from = format!("sample_data {}", sd.token);
            let cs = get(&self.calibrated, "calibrated_sensor", &sd.calibrated_sensor_token, &from)?;
            let ego = get(&self.ego_poses, "ego_pose", &sd.ego_pose_token, &from)?;
            let k = &cs.camera_intrinsic;
            if k.len() != 3 || k.iter().any(|r| r.len() != 3) {
                return Err(DataError::Invalid(format!("calibrated_sensor {}: camera_intrinsic is not 3×3", cs.token)));
            }
            // Focal lengths and the principal point within a million pixels: finite but absurd
            // values would project every point off the image without a word.
            if k.iter().flatten().any(|v| !v.is_finite() || v.abs() > 1e6) || k[0][0] <= 0.0 || k[1][1] <= 0.0 {
                return Err(DataError::Invalid(format!("calibrated_sensor {}: camera_intrinsic {k:?} is not a camera matrix", cs.token)));
            }
            if sd.width == 0 || sd.height == 0 || sd.width > 16384 || sd.height > 16384 {
                return Err(DataError::Invalid(format!("sample_data {}: image size {}×{} is out of range", sd.token, sd.width, sd.height)));
            }
            cameras.push(CameraInfo {
                channel: channel.to_string(),
                image: self.root.join(&sd.filename),
                width: sd.width,
                height: sd.height,
                intrinsic: [[k[0][0], k[0][1], k[0][2]], [k[1][0], k[1][1], k[1][2]], [k[2][0], k[2][1], k[2][2]]],
                sensor2ego: pose(cs.rotation, cs.translation),
                ego2global: pose(ego.rotation, ego.translation),
                timestamp: sd.timestamp,
            });
        }
        let lidar_sd = data.and_then(|d| d.get("LIDAR_TOP")).map(|t| &self.sample_data[t]);
        let lidar = lidar_sd.map(|sd| self.root.join(&sd.filename));
        let lidar_pose = match lidar_sd {
            Some(sd) => {
                let from = format!("sample_data {}", sd.token);
                let cs = get(&self.calibrated, "calibrated_sensor", &sd.calibrated_sensor_token, &from)?;
                let ego = get(&self.ego_poses, "ego_pose", &sd.ego_pose_token, &from)?;
                Some((pose(cs.rotation, cs.translation), pose(ego.rotation, ego.translation)))
            }
            None => None,
        };
        Ok(SampleInfo {
            token: sample_token.to_string(),
            scene_name: scene.name.clone(),
            timestamp: sample.timestamp,
            cameras,
            labels: self.root.join("gts").join(&scene.name).join(sample_token).join("labels.npz"),
            lidar,
            lidar_pose,
            adjacent: Vec::new(),
            gt_boxes: Vec::new(),
        })
    }

    /// A key sample with its `adjacent` earlier frames for the 4D model (the authors'
    /// `get_adj_info` with `multi_adj_frame_id_cfg = (1, 2, 1)` and stereo: frames t−1 and
    /// t−2). A frame that would lie before the start of the scene is the key sample itself,
    /// as the authors' pipeline substitutes the current info (so the first sample of a scene
    /// is its own previous frame, and the second one's t−2 is itself, not the first).
    pub fn sample_sequence(&self, sample_token: &str, adjacent: usize) -> Result<SampleInfo> {
        let mut key = self.sample_info(sample_token)?;
        let scene = get(&self.samples, "sample", sample_token, "the caller")?.scene_token.clone();
        let mut frames = Vec::new();
        for k in 1..=adjacent {
            let mut token = sample_token.to_string();
            let mut steps = 0;
            while steps < k {
                let s = get(&self.samples, "sample", &token, &format!("the prev chain of {sample_token}"))?;
                if s.prev.is_empty() || self.samples.get(&s.prev).is_none_or(|p| p.scene_token != scene) {
                    break;
                }
                token = s.prev.clone();
                steps += 1;
            }
            frames.push(if steps == k { self.sample_info(&token)? } else { key.clone() });
        }
        key.adjacent = frames;
        Ok(key)
    }
}

/// Which scenes belong to a split: `splits.json` (`{"train": [...], "val": [...]}`, scene
/// names) beside the tables when present — the synthetic world writes one — else the file the
/// user gives.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct SplitFile {
    #[serde(default)]
    pub train: Vec<String>,
    #[serde(default)]
    pub val: Vec<String>,
    /// Held-out scenes with labels (the synthetic world's; nuScenes' own test split has none).
    #[serde(default)]
    pub test: Vec<String>,
    #[serde(default)]
    pub mini_train: Vec<String>,
    #[serde(default)]
    pub mini_val: Vec<String>,
}

/// The official nuScenes scene split (700 train / 150 val; mini 8 / 2), as the devkit's
/// `create_splits_scenes()` gives it.
pub fn official_split() -> SplitFile {
    serde_json::from_str(include_str!("../splits/nuscenes_official.json")).expect("bundled split file is valid")
}

impl SplitFile {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| io_err(path, e))?;
        serde_json::from_str(&text).map_err(|source| DataError::Json { path: path.into(), table: "splits".into(), source })
    }

    pub fn scenes(&self, split: &str) -> Result<&[String]> {
        match split {
            "train" => Ok(&self.train),
            "val" => Ok(&self.val),
            "test" => Ok(&self.test),
            "mini_train" => Ok(&self.mini_train),
            "mini_val" => Ok(&self.mini_val),
            other => Err(DataError::Invalid(format!("unknown split `{other}` (train, val, test, mini_train or mini_val)"))),
        }
    }
}

impl NuScenes {
    /// The key-frame sample tokens of a split, scene by scene in time order: from an explicit
    /// split file, else `<root>/splits.json` (the synthetic world writes one), else the official
    /// nuScenes split. Scenes of the split absent from this version are skipped (v1.0-mini has
    /// 10 of the 850), but a split file that names a missing scene is an error.
    pub fn split_samples(&self, split: &str, split_file: Option<&Path>) -> Result<Vec<String>> {
        let local = self.root.join("splits.json");
        let (splits, path, official) = match split_file {
            Some(p) => (SplitFile::load(p)?, p.display().to_string(), false),
            None if local.is_file() => (SplitFile::load(&local)?, local.display().to_string(), false),
            None => (official_split(), "the official nuScenes split".to_string(), true),
        };
        let wanted = splits.scenes(split)?;
        let mut out = Vec::new();
        for name in wanted {
            match self.scenes.iter().find(|s| &s.name == name) {
                Some(scene) => out.extend(self.scene_samples(scene)?),
                None if official => {}
                None => return Err(DataError::Invalid(format!("{path}: split scene `{name}` is not in scene.json"))),
            }
        }
        Ok(out)
    }
}

/// One `sample_annotation` record: a box in the global frame (centre, w l h, rotation w x y z)
/// linked to its instance's previous and next annotation.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SampleAnnotation {
    pub token: String,
    pub sample_token: String,
    pub instance_token: String,
    #[serde(default)]
    pub visibility_token: String,
    #[serde(default)]
    pub attribute_tokens: Vec<String>,
    pub translation: [f64; 3],
    pub size: [f64; 3],
    pub rotation: [f64; 4],
    pub prev: String,
    pub next: String,
    pub num_lidar_pts: i64,
    pub num_radar_pts: i64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Instance {
    pub token: String,
    pub category_token: String,
    pub nbr_annotations: usize,
    pub first_annotation_token: String,
    pub last_annotation_token: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Category {
    pub token: String,
    pub name: String,
    #[serde(default)]
    pub description: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Attribute {
    pub token: String,
    pub name: String,
    #[serde(default)]
    pub description: String,
}

/// The annotation tables (boxes, instances, categories, attributes), read only by the tasks
/// that need boxes: nuScenes' `sample_annotation.json` is the largest table by far, and the
/// occupancy task never reads it.
pub struct AnnotationTables {
    annotations: Vec<SampleAnnotation>,
    by_token: HashMap<String, usize>,
    /// sample token → its annotations in table order (the devkit's `sample['anns']`).
    by_sample: HashMap<String, Vec<usize>>,
    instances: HashMap<String, Instance>,
    categories: HashMap<String, Category>,
    attributes: HashMap<String, Attribute>,
}

impl AnnotationTables {
    /// Reads and checks the four tables of `nusc`'s version folder: every box finite with a
    /// positive size and a unit rotation, every token it names present.
    pub fn open(nusc: &NuScenes) -> Result<Self> {
        let dir = nusc.root.join(&nusc.version);
        let annotations: Vec<SampleAnnotation> = read_table(&dir, "sample_annotation")?;
        let instances = by_token(read_table::<Instance>(&dir, "instance")?, |r| r.token.clone());
        let categories = by_token(read_table::<Category>(&dir, "category")?, |r| r.token.clone());
        let attributes = by_token(read_table::<Attribute>(&dir, "attribute")?, |r| r.token.clone());
        let mut by_token_map = HashMap::with_capacity(annotations.len());
        let mut by_sample: HashMap<String, Vec<usize>> = HashMap::new();
        for (i, a) in annotations.iter().enumerate() {
            let from = format!("sample_annotation {}", a.token);
            check_pose("sample_annotation", &a.token, a.rotation, a.translation, MAX_EGO_TRANSLATION)?;
            if a.size.iter().any(|v| !v.is_finite() || *v <= 0.0 || *v > 1000.0) {
                return Err(DataError::Invalid(format!("{from}: size {:?} is not a box size in metres", a.size)));
            }
            if a.num_lidar_pts < 0 || a.num_radar_pts < 0 {
                return Err(DataError::Invalid(format!("{from}: negative point counts")));
            }
            get(&nusc.samples, "sample", &a.sample_token, &from)?;
            let inst = get(&instances, "instance", &a.instance_token, &from)?;
            get(&categories, "category", &inst.category_token, &format!("instance {}", inst.token))?;
            for t in &a.attribute_tokens {
                get(&attributes, "attribute", t, &from)?;
            }
            if by_token_map.insert(a.token.clone(), i).is_some() {
                return Err(DataError::Invalid(format!("{from}: token appears twice")));
            }
            by_sample.entry(a.sample_token.clone()).or_default().push(i);
        }
        for a in &annotations {
            for link in [&a.prev, &a.next] {
                if !link.is_empty() && !by_token_map.contains_key(link) {
                    return Err(DataError::MissingToken {
                        table: "sample_annotation".into(),
                        token: link.clone(),
                        from: format!("sample_annotation {} (prev/next)", a.token),
                    });
                }
            }
        }
        Ok(Self { annotations, by_token: by_token_map, by_sample, instances, categories, attributes })
    }

    /// The annotations of a sample, in table order.
    pub fn of_sample(&self, sample_token: &str) -> Vec<&SampleAnnotation> {
        self.by_sample.get(sample_token).map(|v| v.iter().map(|&i| &self.annotations[i]).collect()).unwrap_or_default()
    }

    /// The category name of an annotation (through its instance; checked at open).
    pub fn category(&self, a: &SampleAnnotation) -> &str {
        &self.categories[&self.instances[&a.instance_token].category_token].name
    }

    pub fn attribute_name(&self, token: &str) -> &str {
        &self.attributes[token].name
    }

    /// The devkit's `box_velocity`: the centre's displacement between the neighbouring
    /// annotations over their time apart (the annotation itself standing in for a missing
    /// neighbour); NaN for a lone annotation or neighbours more than 1.5 s (3 s across both)
    /// apart.
    pub fn box_velocity(&self, nusc: &NuScenes, token: &str) -> Result<[f64; 3]> {
        let current = &self.annotations[*self.by_token.get(token).ok_or_else(|| DataError::MissingToken {
            table: "sample_annotation".into(),
            token: token.into(),
            from: "box_velocity".into(),
        })?];
        let (has_prev, has_next) = (!current.prev.is_empty(), !current.next.is_empty());
        if !has_prev && !has_next {
            return Ok([f64::NAN; 3]);
        }
        let first = if has_prev { &self.annotations[self.by_token[&current.prev]] } else { current };
        let last = if has_next { &self.annotations[self.by_token[&current.next]] } else { current };
        let time = |a: &SampleAnnotation| -> Result<f64> {
            Ok(1e-6 * get(&nusc.samples, "sample", &a.sample_token, &format!("sample_annotation {}", a.token))?.timestamp as f64)
        };
        let dt = time(last)? - time(first)?;
        let max_dt = if has_prev && has_next { 3.0 } else { 1.5 };
        if dt > max_dt {
            return Ok([f64::NAN; 3]);
        }
        Ok(std::array::from_fn(|i| (last.translation[i] - first.translation[i]) / dt))
    }
}

impl NuScenes {
    /// The ego position at a sample's key-frame lidar sweep (the devkit's `add_center_dist`
    /// measures box distances from it).
    pub fn lidar_ego_translation(&self, sample_token: &str) -> Result<[f64; 3]> {
        let sd = self
            .key_data
            .get(sample_token)
            .and_then(|d| d.get("LIDAR_TOP"))
            .ok_or_else(|| DataError::Invalid(format!("sample {sample_token} has no key-frame LIDAR_TOP sample_data")))?;
        let sd = &self.sample_data[sd];
        Ok(get(&self.ego_poses, "ego_pose", &sd.ego_pose_token, &format!("sample_data {}", sd.token))?.translation)
    }
}
