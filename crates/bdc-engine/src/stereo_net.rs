//! The 4D-stereo network in the engine (`BEVStereo4DOCC`; fixtures-4d README §2): the float
//! stereo depth net (BN folded into every conv, the camera MLPs as 1×1 convs over the cameras),
//! the cost volume along a per-calibration plan (`stereo`), `pre_process_net` on each frame's
//! BEV, and the binary (or float) BEV encoder, neck and head of the single-frame engine.
//!
//! A video stream keeps the previous frame's stereo feature and pre-processed BEV
//! ([`StereoStream`]), so each step runs the image branch of one new frame only; the first
//! frame of a stream is its own previous frame, as the authors' pipeline does at a scene start.
use crate::fconv::{Affine, Epilogue, FloatConv};
use crate::geometry::{CameraGeometry, LssConfig, Mat4};
use crate::kernels::table::Kernels;
use crate::net::{pool_bev, softmax_depth, BevNeck, ImgNeck, OccHead, PoolPlan, ResNet, StageBlock};
use crate::stereo::{self, StereoCalibration, StereoPlan};
use crate::tensor::Tensor;
use crate::Isa;
use rayon::prelude::*;

/// `Mlp` (`fc2(ReLU(fc1(m)))`) or `SELayer`'s two convs, as 1×1 convs over a `(1, 1, cameras, k)` map.
#[derive(Debug, Clone, PartialEq)]
pub struct TwoLayer {
    pub first: FloatConv,
    pub second: FloatConv,
}

impl TwoLayer {
    fn forward(&self, k: &Kernels, x: &Tensor) -> Tensor {
        self.second.forward(k, &self.first.forward(k, x, Epilogue { residual: None, relu: true }), Epilogue::default())
    }
}

/// A depth-net basic block: `ReLU(conv2(ReLU(conv1 x)) + shortcut(x))`, BN folded.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthBlock {
    pub conv1: FloatConv,
    pub conv2: FloatConv,
    pub downsample: Option<FloatConv>,
}

/// ASPP: four branches (1×1 and dilated 3×3s, BN folded, ReLU), the image-pooling branch, the
/// 1×1 fusion (BN folded, ReLU).
#[derive(Debug, Clone, PartialEq)]
pub struct Aspp {
    pub branches: Vec<FloatConv>,
    pub pool_conv: FloatConv,
    pub conv1: FloatConv,
}

#[derive(Debug, Clone, PartialEq)]
pub struct StereoDepthNet {
    /// The camera vector's `BatchNorm1d(27)` in eval form.
    pub camera_bn: Affine,
    pub reduce_conv: FloatConv,
    pub context_conv: FloatConv,
    pub depth_mlp: TwoLayer,
    pub depth_se: TwoLayer,
    pub context_mlp: TwoLayer,
    pub context_se: TwoLayer,
    pub cost_volume_net: Vec<FloatConv>,
    pub blocks: Vec<DepthBlock>,
    pub aspp: Aspp,
    pub out: FloatConv,
    pub depth_bins: usize,
    pub context: usize,
}

/// `x · σ(gate[camera])` per pixel (`gate` `(1, 1, cameras, C)`).
fn gated(x: &Tensor, gate: &Tensor) -> Tensor {
    let (c, per_cam) = (x.c, x.h * x.w * x.c);
    let g: Vec<f32> = gate.data.iter().map(|&v| 1.0 / (1.0 + (-v).exp())).collect();
    let mut out = x.clone();
    out.data.par_chunks_mut(per_cam).enumerate().for_each(|(cam, img)| {
        let g = &g[cam * c..(cam + 1) * c];
        for px in img.chunks_mut(c) {
            for (v, &s) in px.iter_mut().zip(g) {
                *v *= s;
            }
        }
    });
    out
}

/// Channel concatenation of two maps of the same size.
fn cat_channels(parts: &[&Tensor]) -> Tensor {
    let (n, h, w) = (parts[0].n, parts[0].h, parts[0].w);
    let c: usize = parts.iter().map(|p| p.c).sum();
    let mut out = Tensor::zeros(n, h, w, c);
    out.data.par_chunks_mut(c).enumerate().for_each(|(px, dst)| {
        let mut o = 0;
        for p in parts {
            dst[o..o + p.c].copy_from_slice(&p.data[px * p.c..(px + 1) * p.c]);
            o += p.c;
        }
    });
    out
}

impl StereoDepthNet {
    /// `x` the image neck's output `(B·N, fH, fW, C)`, `mlp_input` `B·N × 27`, `cost_volume`
    /// `(B·N, 4fH, 4fW, D)`; returns `(B·N, fH, fW, D + context)` with the softmax over depth
    /// applied (what the pooling takes).
    pub fn forward(&self, isa: Isa, x: &Tensor, mlp_input: &[f32], cost_volume: &Tensor) -> Tensor {
        let kern = isa.kernels();
        let cams = x.n;
        let k = self.camera_bn.scale.len();
        let m: Vec<f32> = mlp_input
            .chunks(k)
            .flat_map(|r| r.iter().enumerate().map(|(i, &v)| v * self.camera_bn.scale[i] + self.camera_bn.shift[i]))
            .collect();
        let m = Tensor::from_vec(1, 1, cams, k, m);
        let reduce = self.reduce_conv.forward(kern, x, Epilogue { residual: None, relu: true });
        let context = self.context_conv.forward(
            kern,
            &gated(&reduce, &self.context_se.forward(kern, &self.context_mlp.forward(kern, &m))),
            Epilogue::default(),
        );
        let depth = gated(&reduce, &self.depth_se.forward(kern, &self.depth_mlp.forward(kern, &m)));
        drop(reduce);
        let cv = self.cost_volume_net.iter().fold(cost_volume.clone(), |h, c| c.forward(kern, &h, Epilogue::default()));
        let mut h = cat_channels(&[&depth, &cv]);
        for b in &self.blocks {
            let identity = match &b.downsample {
                Some(d) => d.forward(kern, &h, Epilogue::default()),
                None => h.clone(),
            };
            let t = b.conv1.forward(kern, &h, Epilogue { residual: None, relu: true });
            h = b.conv2.forward(kern, &t, Epilogue { residual: Some(&identity.data), relu: true });
        }
        let relu = Epilogue { residual: None, relu: true };
        let mut branches: Vec<Tensor> = self.aspp.branches.iter().map(|c| c.forward(kern, &h, relu)).collect();
        // Image pooling: the mean of each camera's map, conv + BN + ReLU, broadcast back.
        let (c, plane) = (h.c, h.h * h.w);
        let mut pooled = vec![0.0f32; cams * c];
        for (cam, p) in pooled.chunks_mut(c).enumerate() {
            for px in h.data[cam * plane * c..(cam + 1) * plane * c].chunks(c) {
                for (a, &v) in p.iter_mut().zip(px) {
                    *a += v;
                }
            }
            for a in p.iter_mut() {
                *a /= plane as f32;
            }
        }
        let g = self.aspp.pool_conv.forward(kern, &Tensor::from_vec(1, 1, cams, c, pooled), relu);
        let gc = g.c;
        let mut broadcast = Tensor::zeros(cams, h.h, h.w, gc);
        broadcast.data.par_chunks_mut(plane * gc).enumerate().for_each(|(cam, img)| {
            for px in img.chunks_mut(gc) {
                px.copy_from_slice(&g.data[cam * gc..(cam + 1) * gc]);
            }
        });
        branches.push(broadcast);
        let refs: Vec<&Tensor> = branches.iter().collect();
        let fused = self.aspp.conv1.forward(kern, &cat_channels(&refs), relu);
        drop(branches);
        let logits = self.out.forward(kern, &fused, Epilogue::default());
        let mut out = cat_channels(&[&logits, &context]);
        softmax_depth(&mut out, self.depth_bins, self.context);
        out
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct StereoNetwork {
    /// `out_indices = [0, 2, 3]`: the stereo feature, then the neck's two levels.
    pub img_backbone: ResNet,
    pub img_neck: ImgNeck,
    pub depth_net: StereoDepthNet,
    pub pre_process: Vec<Vec<StageBlock>>,
    pub bev_backbone: Vec<Vec<StageBlock>>,
    pub bev_neck: BevNeck,
    pub head: OccHead,
    pub lss: LssConfig,
    pub stereo_bias: f32,
    pub stereo_channels: usize,
}

/// One frame's image features: everything of a frame that does not depend on the key frame's
/// pose (the cache of a video stream).
#[derive(Debug, Clone)]
pub struct ImageFeatures {
    /// `(B·N, H/4, W/4, C)`.
    pub stereo_feat: Tensor,
    /// The image neck's output `(B·N, fH, fW, C)`.
    pub neck: Tensor,
    /// Against the frame's adjacent (older) frame, `(B·N, H/4, W/4, D)`.
    pub cost_volume: Tensor,
}

/// One frame lifted into the key frame's BEV.
pub struct FrameBev {
    /// `(B·N, fH, fW, D + C)` after the depth softmax.
    pub depth_net: Tensor,
    /// The pooled BEV `(B, Dy, Dx, C)` and after `pre_process_net`.
    pub bev: Tensor,
    pub pre_process: Tensor,
}

fn run_stages(isa: Isa, stages: &[Vec<StageBlock>], x: &Tensor) -> Vec<Tensor> {
    let mut h = x.clone();
    let mut outs = Vec::new();
    for stage in stages {
        for b in stage {
            h = b.forward(isa, &h);
        }
        outs.push(h.clone());
    }
    outs
}

fn split_images(imgs: &Tensor) -> impl Iterator<Item = Tensor> + '_ {
    let per = imgs.h * imgs.w * imgs.c;
    (0..imgs.n).map(move |i| Tensor::from_vec(1, imgs.h, imgs.w, imgs.c, imgs.data[i * per..(i + 1) * per].to_vec()))
}

fn append(acc: &mut Option<Tensor>, t: Tensor) {
    match acc {
        None => *acc = Some(t),
        Some(a) => {
            a.data.extend_from_slice(&t.data);
            a.n += t.n;
        }
    }
}

/// The calibration-derived inputs of one 4D forward: the key pose, the key frame's
/// sensor→key-ego (the camera vector of every frame uses it) and that vector.
pub struct KeyFrame {
    pub ego2global: Vec<Mat4>,
    pub sensor2keyego: Vec<Vec<Mat4>>,
    pub mlp_input: Vec<f32>,
}

impl StereoNetwork {
    pub fn key_frame(&self, key: &CameraGeometry) -> Result<KeyFrame, String> {
        let ego2global: Vec<Mat4> = key.ego2globals.iter().map(|r| r.first().copied().unwrap_or(crate::geometry::IDENTITY4)).collect();
        let sensor2keyego = crate::geometry::sensor2keyegos(key, &ego2global).map_err(|e| e.to_string())?;
        let mlp_input = crate::geometry::mlp_input(key, &sensor2keyego).into_iter().flatten().flatten().collect();
        Ok(KeyFrame { ego2global, sensor2keyego, mlp_input })
    }

    /// The cost volume's sampling plan of `frame` against its adjacent (older) frame.
    pub fn stereo_plan(&self, frame: &CameraGeometry, adjacent: &CameraGeometry) -> Result<StereoPlan, String> {
        let depths = self.lss.depth_values();
        let [h, w] = self.lss.input_size;
        let (sh, sw) = (h / 4, w / 4);
        let k2s = crate::geometry::curr2adjsensor(frame, adjacent).map_err(|e| e.to_string())?;
        let calib = StereoCalibration { k2s: &k2s, intrins: &frame.intrins, post_rots: &frame.post_rots, post_trans: &frame.post_trans };
        StereoPlan::new(&calib, &stereo::frustum(&depths, self.lss.input_size, sh, sw), depths.len(), sh, sw).map_err(|e| e.to_string())
    }

    /// The BEV pooling plan of `frame` lifted into the key ego.
    pub fn pool_plan(&self, frame: &CameraGeometry, key: &KeyFrame) -> Result<PoolPlan, String> {
        let lifted = self.lss.lift_with_key(frame, &key.ego2global).map_err(|e| e.to_string())?;
        let [dx, dy, dz] = self.lss.grid.size();
        let [fh, fw] = self.lss.feature_size();
        let cells = frame.sensor2egos.len() * dz * dy * dx;
        Ok(PoolPlan::from_indices(cells, self.lss.depth_channels(), fh * fw, &lifted.point_index, &lifted.cell_index))
    }

    /// The stereo feature (stem + `layer1`) of every image `(B·N, H, W, 3)`, one at a time.
    pub fn stereo_feature(&self, isa: Isa, imgs: &Tensor) -> Tensor {
        let mut out = None;
        for img in split_images(imgs) {
            append(&mut out, self.img_backbone.forward_stages(isa, &img, &[0]).remove(0));
        }
        out.expect("at least one image")
    }

    /// A frame's image features: ResNet (one image at a time), neck, and the cost volume
    /// against `prev_stereo` (its adjacent frame's stereo feature) along `plan`.
    pub fn image_features(&self, isa: Isa, imgs: &Tensor, prev_stereo: &Tensor, plan: &StereoPlan) -> Result<ImageFeatures, String> {
        let (mut stereo_feat, mut neck) = (None, None);
        for img in split_images(imgs) {
            let mut feats = self.img_backbone.forward(isa, &img);
            let s = feats.remove(0);
            append(&mut neck, self.img_neck.forward(isa, &feats));
            append(&mut stereo_feat, s);
        }
        let (stereo_feat, neck) = (stereo_feat.expect("at least one image"), neck.expect("at least one image"));
        let cv = stereo::cost_volume_nhwc(plan, &prev_stereo.data, &stereo_feat.data, self.stereo_channels, self.stereo_bias)
            .map_err(|e| e.to_string())?;
        let cost_volume = Tensor::from_vec(stereo_feat.n, stereo_feat.h, stereo_feat.w, plan.depth, cv);
        Ok(ImageFeatures { stereo_feat, neck, cost_volume })
    }

    /// A frame's features through the depth net, pooled into the key ego along `pool`, then
    /// `pre_process_net`.
    pub fn frame_bev(&self, isa: Isa, f: &ImageFeatures, key: &KeyFrame, pool: &PoolPlan, batch: usize) -> Result<FrameBev, String> {
        let depth_net = self.depth_net.forward(isa, &f.neck, &key.mlp_input, &f.cost_volume);
        let bev = pool_bev(&depth_net, pool, batch, self.depth_net.depth_bins, self.depth_net.context, self.lss.grid.size());
        let pre_process = run_stages(isa, &self.pre_process, &bev).pop().ok_or("pre_process_net has no stages")?;
        Ok(FrameBev { depth_net, bev, pre_process })
    }

    /// `cat[previous BEV, current BEV]` → BEV encoder, neck, head: `bev_cat` and the logits
    /// `(B, Dx, Dy, Dz, classes)` flattened.
    pub fn fuse(&self, isa: Isa, prev_bev: &Tensor, curr_bev: &Tensor) -> (Tensor, Vec<f32>) {
        let bev_cat = cat_channels(&[prev_bev, curr_bev]);
        let stages = run_stages(isa, &self.bev_backbone, &bev_cat);
        let neck = self.bev_neck.forward(isa, &stages[0], &stages[stages.len() - 1]);
        (bev_cat, self.head.forward(isa, &neck))
    }

    /// The authors' whole forward of one sample: `imgs[f]` the `(B·N, H, W, 3)` images of
    /// frame f (0 key, 1 previous, 2 stereo reference), `geometry[f]` their calibration.
    pub fn forward(&self, isa: Isa, imgs: [&Tensor; 3], geometry: [&CameraGeometry; 3]) -> Result<StereoOutput, String> {
        let key = self.key_frame(geometry[0])?;
        let batch = geometry[0].sensor2egos.len();
        let reference = self.stereo_feature(isa, imgs[2]);
        let prev = self.image_features(isa, imgs[1], &reference, &self.stereo_plan(geometry[1], geometry[2])?)?;
        let curr = self.image_features(isa, imgs[0], &prev.stereo_feat, &self.stereo_plan(geometry[0], geometry[1])?)?;
        let prev_bev = self.frame_bev(isa, &prev, &key, &self.pool_plan(geometry[1], &key)?, batch)?;
        let curr_bev = self.frame_bev(isa, &curr, &key, &self.pool_plan(geometry[0], &key)?, batch)?;
        let (bev_cat, logits) = self.fuse(isa, &prev_bev.pre_process, &curr_bev.pre_process);
        Ok(StereoOutput { frames: [curr, prev], bevs: [curr_bev, prev_bev], bev_cat, logits })
    }
}

/// Every intermediate of [`StereoNetwork::forward`], `[key, previous]`.
pub struct StereoOutput {
    pub frames: [ImageFeatures; 2],
    pub bevs: [FrameBev; 2],
    pub bev_cat: Tensor,
    pub logits: Vec<f32>,
}

/// A video stream: the previous frame's image features (backbone, neck, stereo feature and
/// its cost volume) and calibration, kept between calls, so that each step runs the image
/// branch of one new frame; the previous frame's depth net, pooling and `pre_process_net`
/// are rerun, because the authors lift it into the *new* key frame's ego with the new key's
/// camera vector. The first frame of a stream is its own previous frame (as at a scene start);
/// from the third step on a step equals the authors' three-frame forward exactly.
#[derive(Default)]
pub struct StereoStream {
    prev: Option<(ImageFeatures, CameraGeometry)>,
}

impl StereoStream {
    pub fn new() -> Self {
        Self::default()
    }

    /// One step on the new frame's images and calibration; returns the logits.
    pub fn step(&mut self, net: &StereoNetwork, isa: Isa, imgs: &Tensor, geometry: &CameraGeometry) -> Result<Vec<f32>, String> {
        let key = net.key_frame(geometry)?;
        let batch = geometry.sensor2egos.len();
        let (prev, prev_geo, curr) = match self.prev.take() {
            Some((prev, prev_geo)) => {
                let curr = net.image_features(isa, imgs, &prev.stereo_feat, &net.stereo_plan(geometry, &prev_geo)?)?;
                (prev, prev_geo, curr)
            }
            // The first frame is its own previous frame: its features against its own stereo
            // feature serve as both (computing them twice would give the same values).
            None => {
                let own = net.stereo_feature(isa, imgs);
                let f = net.image_features(isa, imgs, &own, &net.stereo_plan(geometry, geometry)?)?;
                (f.clone(), geometry.clone(), f)
            }
        };
        let prev_bev = net.frame_bev(isa, &prev, &key, &net.pool_plan(&prev_geo, &key)?, batch)?;
        let curr_bev = net.frame_bev(isa, &curr, &key, &net.pool_plan(geometry, &key)?, batch)?;
        let (_, logits) = net.fuse(isa, &prev_bev.pre_process, &curr_bev.pre_process);
        self.prev = Some((curr, geometry.clone()));
        Ok(logits)
    }
}
