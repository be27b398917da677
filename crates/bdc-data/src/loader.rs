//! From a sample on disk to network inputs, and a prefetching loader that prepares samples on
//! worker threads so that training never waits on JPEG decoding.
use crate::error::Result;
use crate::geometry::{Mat3, Mat4};
use crate::nuscenes::SampleInfo;
use crate::occ3d::Occ3dLabels;
use crate::pipeline::{load_image_sized, normalize_bgr, AugConfig, BevAug};
use crate::synth::world::Rng;
use std::sync::mpsc;
use std::sync::Arc;

/// One sample ready for the network: six normalised BGR images and their geometry (the seven
/// `img_inputs` of the reference), plus the (BEV-augmented) labels.
#[derive(Debug, Clone)]
pub struct PreparedSample {
    pub token: String,
    /// `(6, 3, H, W)` flattened, BGR, normalised.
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
    pub seed: u64,
}

/// Reads, augments and normalises one sample. `draw` seeds this sample's augmentation.
pub fn prepare(info: &SampleInfo, opts: &PrepareOptions, draw: u64) -> Result<PreparedSample> {
    let mut rng = Rng::new(opts.seed ^ draw.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    let (h, w) = opts.aug.input_size;
    let mut imgs = Vec::with_capacity(6 * 3 * (h * w) as usize);
    let (mut post_rots, mut post_trans) = (Vec::new(), Vec::new());
    for cam in &info.cameras {
        let src = load_image_sized(&cam.image, Some((cam.width, cam.height)))?;
        let aug = if opts.train {
            opts.aug.train_aug(src.width(), src.height(), [rng.f(), rng.f(), rng.f(), rng.f(), rng.f()])
        } else {
            opts.aug.test_aug(src.width(), src.height())
        };
        imgs.extend(normalize_bgr(&aug.apply(&src)));
        let (r, t) = aug.post_transform();
        post_rots.push(r);
        post_trans.push(t);
    }
    let bev = if opts.train { BevAug { flip_dx: rng.chance(0.5), flip_dy: rng.chance(0.5) } } else { BevAug::default() };
    let labels = if opts.with_labels { Some(bev.apply_labels(&Occ3dLabels::load(&info.labels, opts.label_dims)?)) } else { None };
    Ok(PreparedSample {
        token: info.token.clone(),
        imgs,
        input_size: (h, w),
        sensor2egos: info.cameras.iter().map(|c| c.sensor2ego).collect(),
        ego2globals: info.cameras.iter().map(|c| c.ego2global).collect(),
        intrins: info.cameras.iter().map(|c| c.intrinsic).collect(),
        post_rots,
        post_trans,
        bda: bev.matrix(),
        labels,
    })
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
