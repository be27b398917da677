//! From a sample on disk to network inputs, and a prefetching loader that prepares samples on
//! worker threads so that training never waits on JPEG decoding.
use crate::detection::boxes::{range_filter, BdaAugConf, BoxAug, DetBox};
use crate::detection::targets::{center_targets, CenterTargets, TargetConfig};
use crate::error::Result;
use crate::geometry::{Mat3, Mat4};
use crate::nuscenes::SampleInfo;
use crate::occ3d::Occ3dLabels;
use crate::pipeline::{load_image_sized, normalize_bgr, AugConfig, BevAug};
use crate::synth::world::Rng;
use std::sync::mpsc;
use std::sync::Arc;

/// One sample ready for the network: six normalised BGR images and their geometry (the seven
/// `img_inputs` of the reference), plus the (BEV-augmented) labels. For the 4D model, three
/// frames: the images camera-major (`n·3 + f`) and the geometry frame-major (`f·6 + n`), as the
/// authors' pipeline stacks them (fixtures-4d README §2), and the key frame's sparse depth maps.
#[derive(Debug, Clone)]
pub struct PreparedSample {
    pub token: String,
    /// Frames per camera: 1, or 3 for the 4D model.
    pub frames: usize,
    /// `(6·frames, 3, H, W)` flattened, BGR, normalised.
    pub imgs: Vec<f32>,
    pub input_size: (u32, u32),
    pub sensor2egos: Vec<Mat4>,
    pub ego2globals: Vec<Mat4>,
    /// Intrinsics of the source images.
    pub intrins: Vec<Mat3>,
    pub post_rots: Vec<Mat3>,
    pub post_trans: Vec<[f64; 3]>,
    pub bda: Mat3,
    pub labels: Option<Occ3dLabels>,
    /// The key frame's lidar sweep projected into each augmented camera image, `(6, H, W)`
    /// metres, 0 where no point falls (only with `PrepareOptions::depth_range`).
    pub gt_depth: Option<Vec<f32>>,
    /// The detector's boxes after the BEV augmentation and the range filter, and their
    /// targets (only with `PrepareOptions::boxes`).
    pub det: Option<DetSample>,
}

/// A detection sample's ground truth as the head is trained on it.
#[derive(Debug, Clone)]
pub struct DetSample {
    pub boxes: Vec<DetBox>,
    pub targets: CenterTargets,
}

/// How a detector's samples get their boxes (docs/bdc-det-spec.md §3.2): the BEV augmentation
/// (training only), `ObjectRangeFilter`'s range `[x_min, y_min, x_max, y_max]`, the targets.
#[derive(Debug, Clone)]
pub struct BoxOptions {
    pub bda: BdaAugConf,
    pub range: [f64; 4],
    pub targets: TargetConfig,
}

/// How to prepare samples.
#[derive(Debug, Clone)]
pub struct PrepareOptions {
    pub aug: AugConfig,
    /// Training-time augmentation (image jitter, flips, rotation, BEV flips).
    pub train: bool,
    /// Expected label shape (X, Y, Z); checked when labels are loaded.
    pub label_dims: Option<[usize; 3]>,
    /// Load labels (`false` for inference on unlabelled data).
    pub with_labels: bool,
    /// Make the depth maps of the 4D model's depth loss, keeping points with depth in
    /// `[min, max)` (the grid's depth range).
    pub depth_range: Option<[f64; 2]>,
    /// A detector's boxes and targets (the sample's `gt_boxes`); the BEV augmentation is then
    /// the detector's (rotation, scale, flips) instead of the occupancy flips.
    pub boxes: Option<BoxOptions>,
    pub seed: u64,
}

/// Reads, augments and normalises one sample. `draw` seeds this sample's augmentation. A
/// sample with `adjacent` frames (the 4D model) gets them too, each camera's adjacent images
/// with the key frame's augmentation (`PrepareImageInputs(sequential=True)`).
pub fn prepare(info: &SampleInfo, opts: &PrepareOptions, draw: u64) -> Result<PreparedSample> {
    let mut rng = Rng::new(opts.seed ^ draw.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let (h, w) = opts.aug.input_size;
    let frames: Vec<&SampleInfo> = std::iter::once(info).chain(&info.adjacent).collect();
    let nf = frames.len();
    let cams = info.cameras.len();
    for f in &frames[1..] {
        if f.cameras.len() != cams || f.cameras.iter().zip(&info.cameras).any(|(a, b)| a.channel != b.channel) {
            return Err(crate::error::DataError::Invalid(format!(
                "sample {}: its adjacent frame {} has other cameras",
                info.token, f.token
            )));
        }
    }
    let plane = 3 * (h * w) as usize;
    let mut imgs = vec![0.0f32; nf * cams * plane];
    let (mut post_rots, mut post_trans) = (Vec::new(), Vec::new());
    let mut augs = Vec::new();
    for (n, cam) in info.cameras.iter().enumerate() {
        let src = load_image_sized(&cam.image, Some((cam.width, cam.height)))?;
        let aug = if opts.train {
            opts.aug.train_aug(src.width(), src.height(), [rng.f(), rng.f(), rng.f(), rng.f(), rng.f()])
        } else {
            opts.aug.test_aug(src.width(), src.height())
        };
        // Camera-major: camera n, frame f at n·frames + f.
        imgs[(n * nf) * plane..(n * nf + 1) * plane].copy_from_slice(&normalize_bgr(&aug.apply(&src)));
        for (f, frame) in frames.iter().enumerate().skip(1) {
            let c = &frame.cameras[n];
            let adj = load_image_sized(&c.image, Some((c.width, c.height)))?;
            imgs[(n * nf + f) * plane..(n * nf + f + 1) * plane].copy_from_slice(&normalize_bgr(&aug.apply(&adj)));
        }
        let (r, t) = aug.post_transform();
        post_rots.push(r);
        post_trans.push(t);
        augs.push(aug);
    }
    let (bda, det) = match &opts.boxes {
        Some(b) => {
            let aug = if opts.train { b.bda.sample(&mut rng) } else { BoxAug::IDENTITY };
            let mut boxes = info.gt_boxes.clone();
            aug.apply(&mut boxes);
            let boxes = range_filter(boxes, b.range);
            let targets = center_targets(&boxes, &b.targets);
            (aug.matrix(), Some(DetSample { boxes, targets }))
        }
        None => (Mat3::default(), None),
    };
    let bev =
        if opts.train && opts.boxes.is_none() { BevAug { flip_dx: rng.chance(0.5), flip_dy: rng.chance(0.5) } } else { BevAug::default() };
    let labels = if opts.with_labels { Some(bev.apply_labels(&Occ3dLabels::load(&info.labels, opts.label_dims)?)) } else { None };
    let gt_depth = match opts.depth_range {
        Some(range) => Some(depth_maps(info, &post_rots, &post_trans, (h as usize, w as usize), range)?),
        None => None,
    };
    // Geometry frame-major; every frame repeats the key frame's augmentation and intrinsics.
    let per_frame = |f: &SampleInfo, g: &dyn Fn(&crate::nuscenes::CameraInfo) -> Mat4| f.cameras.iter().map(g).collect::<Vec<_>>();
    Ok(PreparedSample {
        token: info.token.clone(),
        frames: nf,
        imgs,
        input_size: (h, w),
        sensor2egos: frames.iter().flat_map(|f| per_frame(f, &|c| c.sensor2ego)).collect(),
        ego2globals: frames.iter().flat_map(|f| per_frame(f, &|c| c.ego2global)).collect(),
        intrins: (0..nf).flat_map(|_| info.cameras.iter().map(|c| c.intrinsic)).collect(),
        post_rots: (0..nf).flat_map(|_| post_rots.iter().copied()).collect(),
        post_trans: (0..nf).flat_map(|_| post_trans.iter().copied()).collect(),
        bda: if det.is_some() { bda } else { bev.matrix() },
        labels,
        gt_depth,
        det,
    })
}

/// Reads a nuScenes `.pcd.bin` sweep: float32 (x, y, z, intensity, ring) per point.
pub fn read_lidar_points(path: &std::path::Path) -> Result<Vec<[f32; 3]>> {
    let bytes = std::fs::read(path).map_err(|e| crate::error::io_err(path, e))?;
    if bytes.len() % 20 != 0 {
        return Err(crate::error::DataError::Invalid(format!(
            "{}: {} bytes is not a whole number of 5-float points (truncated?)",
            path.display(),
            bytes.len()
        )));
    }
    Ok(bytes
        .chunks_exact(20)
        .map(|p| std::array::from_fn(|i| f32::from_le_bytes([p[4 * i], p[4 * i + 1], p[4 * i + 2], p[4 * i + 3]])))
        .filter(|p: &[f32; 3]| p.iter().all(|v| v.is_finite()))
        .collect())
}

/// The key frame's lidar sweep in each augmented camera image (BEVDepth's
/// `PointToMultiViewDepth`, downsample 1): lidar → ego (sweep time) → global → ego (camera
/// time) → camera → `K` → `post_rot · (u, v, d) + post_tran`, rounded to the pixel; points
/// with depth in `[min, max)` inside the image are kept, the nearest per pixel.
pub fn depth_maps(
    info: &SampleInfo,
    post_rots: &[Mat3],
    post_trans: &[[f64; 3]],
    (h, w): (usize, usize),
    [min, max]: [f64; 2],
) -> Result<Vec<f32>> {
    use crate::geometry::{apply, invert4, mat_mul4};
    let mut out = vec![0.0f32; info.cameras.len() * h * w];
    let (Some(path), Some((lidar2ego, ego2global))) = (&info.lidar, info.lidar_pose) else {
        return Err(crate::error::DataError::Invalid(format!("sample {}: no LIDAR_TOP sweep for the depth loss", info.token)));
    };
    let points = read_lidar_points(path)?;
    let lidar2global = mat_mul4(&ego2global, &lidar2ego);
    for (n, cam) in info.cameras.iter().enumerate() {
        let cam2global = mat_mul4(&cam.ego2global, &cam.sensor2ego);
        let global2cam =
            invert4(&cam2global).ok_or_else(|| crate::error::DataError::Invalid(format!("camera {} pose is singular", cam.channel)))?;
        let lidar2cam = mat_mul4(&global2cam, &lidar2global);
        let (k, r, t) = (&cam.intrinsic, &post_rots[n], &post_trans[n]);
        let map = &mut out[n * h * w..(n + 1) * h * w];
        for p in &points {
            let c = apply(&lidar2cam, [p[0] as f64, p[1] as f64, p[2] as f64]);
            let d = c[2];
            if !(d >= min && d < max) {
                continue;
            }
            let (u, v) = ((k[0][0] * c[0] + k[0][1] * c[1] + k[0][2] * c[2]) / d, (k[1][0] * c[0] + k[1][1] * c[1] + k[1][2] * c[2]) / d);
            let (ua, va) = (r[0][0] * u + r[0][1] * v + r[0][2] * d + t[0], r[1][0] * u + r[1][1] * v + r[1][2] * d + t[1]);
            let (x, y) = (ua.round(), va.round());
            if x < 0.0 || y < 0.0 || x >= w as f64 || y >= h as f64 {
                continue;
            }
            let cell = &mut map[y as usize * w + x as usize];
            if *cell == 0.0 || (d as f32) < *cell {
                *cell = d as f32;
            }
        }
    }
    Ok(out)
}

/// Prepares `order` (indices into `samples`) on `workers` threads, keeping at most `depth`
/// samples ready ahead of the consumer; results come back in order.
pub struct Prefetcher {
    rx: mpsc::Receiver<(usize, Result<PreparedSample>)>,
    pending: std::collections::BTreeMap<usize, Result<PreparedSample>>,
    next: usize,
    total: usize,
    _workers: Vec<std::thread::JoinHandle<()>>,
}

impl Prefetcher {
    pub fn new(samples: Arc<Vec<SampleInfo>>, order: Vec<usize>, opts: PrepareOptions, workers: usize, depth: usize) -> Self {
        let total = order.len();
        let (tx, rx) = mpsc::sync_channel(depth.max(1));
        let order = Arc::new(order);
        let next_job = Arc::new(std::sync::atomic::AtomicUsize::new(0));
        let handles = (0..workers.max(1))
            .map(|_| {
                let (tx, order, samples, opts, next_job) = (tx.clone(), order.clone(), samples.clone(), opts.clone(), next_job.clone());
                std::thread::spawn(move || loop {
                    let k = next_job.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    if k >= order.len() {
                        break;
                    }
                    let i = order[k];
                    let r = prepare(&samples[i], &opts, i as u64 ^ ((k as u64) << 32));
                    if tx.send((k, r)).is_err() {
                        break;
                    }
                })
            })
            .collect();
        Self { rx, pending: Default::default(), next: 0, total, _workers: handles }
    }

    /// How many samples the stream yields in all.
    pub fn len(&self) -> usize {
        self.total
    }

    pub fn is_empty(&self) -> bool {
        self.total == 0
    }
}

impl Iterator for Prefetcher {
    type Item = Result<PreparedSample>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.next >= self.total {
            return None;
        }
        loop {
            if let Some(r) = self.pending.remove(&self.next) {
                self.next += 1;
                return Some(r);
            }
            match self.rx.recv() {
                Ok((k, r)) => {
                    self.pending.insert(k, r);
                }
                Err(_) => return None,
            }
        }
    }
}
