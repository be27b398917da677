//! The 4D-stereo occupancy network `BEVStereo4DOCC` (the configuration behind every mIoU of
//! the paper's Table 1; fixtures-4d README §2), float FlashOcc-4D or BDC-B/-T-4D:
//!
//! - three frames per sample: key `t` (f = 0), previous `t−1` (f = 1) and an extra stereo
//!   reference `t−2` (f = 2), run in the authors' order f = 2, 1, 0;
//! - frame 2: only the stereo feature (ResNet stem + `layer1`);
//! - frames 1, 0: ResNet (stages 0, 2, 3: the stereo feature and the neck's two levels), the
//!   image neck, the stereo [`DepthNet`] with the cost volume of this frame against the next
//!   older one (`bdc_engine::stereo`), the LSS lift-splat into the **key** frame's ego (no BEV
//!   warping), then `pre_process_net`;
//! - `bev_cat = cat[BEV of frame 1, BEV of frame 0]` (previous first) → BEV encoder, neck and
//!   occupancy head as in the single-frame model.
//!
//! Quirks kept (README §6): the previous frame's camera vector uses the *key* frame's
//! sensor→key-ego matrices; SID depth bins use `d1 − 1`; the cost volume's exact-zero
//! `invalid` test. The adjacent frames run under `no_grad` in the authors' code: here their
//! results are detached, so no gradient flows into them, while BN still sees them in training
//! mode as PyTorch's does.
use super::bev_backbone::{BevBackbone, BevBackboneConfig};
use super::bev_neck::BevNeck;
use super::bevdet_occ::ImgNeck;
use super::config::ModelConfig;
use super::depthnet::{DepthNet, DepthNetOutput, MLP_INPUT};
use super::head::{HeadOutput, OccHead};
use super::lss::{pool, CameraGeometry, Lifted, LssConfig, Mat4};
use super::resnet::ImgBackbone;
use crate::error::{NnError, Result};
use bdc_engine::geometry;
use bdc_engine::stereo::{self, StereoCalibration, StereoPlan};
use burn::module::Module;
use burn::tensor::{Device, Tensor, TensorData};

/// Frames per sample: key, previous, extra stereo reference.
pub const FRAMES: usize = 3;

/// `img_view_transformer` of the 4D model (`LSSViewTransformerBEVStereo`): its depth net; the
/// frustum, SID bins and pooling are computed from [`LssConfig`].
#[derive(Module, Debug)]
pub struct StereoViewTransformer {
    pub depth_net: DepthNet,
}

#[derive(Module, Debug)]
pub struct BevStereo4DOcc {
    pub img_backbone: ImgBackbone,
    pub img_neck: ImgNeck,
    pub img_view_transformer: StereoViewTransformer,
    pub img_bev_encoder_backbone: BevBackbone,
    pub img_bev_encoder_neck: BevNeck,
    pub pre_process_net: BevBackbone,
    pub occ_head: OccHead,
    #[module(skip)]
    pub lss: LssConfig,
    /// `depthnet_cfg.bias`: added to the cost where the warped feature is exactly zero.
    #[module(skip)]
    pub stereo_bias: f32,
    /// Stereo feature channels (backbone stage 0).
    #[module(skip)]
    pub stereo_channels: usize,
}

/// One frame's intermediates (the fixtures' `frameF.*`).
pub struct FrameOutput {
    pub stereo_feat: Tensor<4>,
    pub img_backbone: Vec<Tensor<4>>,
    pub neck: Tensor<4>,
    /// `(B·N, 27)`, before the depth net's BN.
    pub mlp_input: Tensor<2>,
    /// `(B·N, D, H/4, W/4)`.
    pub cost_volume: Tensor<4>,
    pub depth_net: DepthNetOutput,
    /// Softmax over the depth bins.
    pub depth: Tensor<4>,
    pub lifted: Lifted,
    pub bev: Tensor<4>,
    pub pre_process: Tensor<4>,
}

/// What [`BevStereo4DOcc::fuse`] computes from the two frames' pre-processed BEVs.
pub struct Fused {
    pub bev_cat: Tensor<4>,
    pub bev_backbone: Vec<Tensor<4>>,
    pub bev_neck: Tensor<4>,
    pub head: HeadOutput,
}

pub struct StereoNetOutput {
    /// `[frame][b][n]`.
    pub sensor2keyegos: Vec<Vec<Vec<Mat4>>>,
    /// `[frame 0 or 1][b][n]`.
    pub curr2adjsensor: Vec<Vec<Vec<Mat4>>>,
    /// Frames 0 and 1.
    pub frames: Vec<FrameOutput>,
    pub frame2_stereo_feat: Tensor<4>,
    pub bev_cat: Tensor<4>,
    pub bev_backbone: Vec<Tensor<4>>,
    pub bev_neck: Tensor<4>,
    pub final_conv: Tensor<4>,
    /// `(B, Dx, Dy, Dz, classes)`.
    pub logits: Tensor<5>,
}

/// The calibration of a 4D sample: per frame f (0 key, 1 previous, 2 extra), its six cameras.
/// The inputs' `(B, 18, …)` matrices are frame-major (`f·6 + n`).
pub struct StereoGeometry {
    pub frames: Vec<CameraGeometry>,
}

impl StereoGeometry {
    /// Splits `(B, 3·N)` frame-major calibration into its three frames.
    pub fn from_frame_major(all: &CameraGeometry, cameras: usize) -> Result<Self> {
        fn split<T: Clone>(v: &[Vec<T>], f: usize, cameras: usize) -> Result<Vec<Vec<T>>> {
            v.iter()
                .map(|row| {
                    if row.len() != FRAMES * cameras {
                        return Err(NnError::Config(format!("{} cameras in the calibration, expected {FRAMES} × {cameras}", row.len())));
                    }
                    Ok(row[f * cameras..(f + 1) * cameras].to_vec())
                })
                .collect()
        }
        let frames = (0..FRAMES)
            .map(|f| {
                Ok(CameraGeometry {
                    sensor2egos: split(&all.sensor2egos, f, cameras)?,
                    ego2globals: split(&all.ego2globals, f, cameras)?,
                    intrins: split(&all.intrins, f, cameras)?,
                    post_rots: split(&all.post_rots, f, cameras)?,
                    post_trans: split(&all.post_trans, f, cameras)?,
                    bda: all.bda.clone(),
                })
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Self { frames })
    }

    /// The key ego pose of each sample: frame 0, camera 0.
    pub fn key_ego2globals(&self) -> Vec<Mat4> {
        self.frames[0].ego2globals.iter().map(|r| r.first().copied().unwrap_or(geometry::IDENTITY4)).collect()
    }
}

impl BevStereo4DOcc {
    /// Builds the network of a 4D config, validated first.
    pub fn new(cfg: &ModelConfig, device: &Device) -> Result<Self> {
        cfg.validate()?;
        if !cfg.is_stereo() {
            return Err(NnError::Config("model.type: this config is the single-frame BEVDetOCC; build it with BevDetOcc".into()));
        }
        let (img_backbone, img_neck) = super::bevdet_occ::image_encoder(cfg, device)?;
        let (img_bev_encoder_backbone, img_bev_encoder_neck, occ_head) = super::bevdet_occ::bev_encoder(cfg, device)?;
        let lss = cfg.lss();
        let v = &cfg.img_view_transformer;
        let d = v.depthnet_cfg.as_ref().ok_or_else(|| NnError::Config("img_view_transformer.depthnet_cfg is missing".into()))?;
        let depth_net = DepthNet::new(v.in_channels, lss.depth_channels(), v.out_channels, d.aspp_mid_channels, device);
        let p = cfg.pre_process.as_ref().ok_or_else(|| NnError::Config("pre_process is missing".into()))?;
        let pre_cfg = BevBackboneConfig::new(p.num_c_input, &p.num_channels, &p.num_layer, &p.stride);
        let b = &cfg.img_backbone;
        let expansion = if b.depth >= 50 { 4 } else { 1 };
        Ok(Self {
            img_backbone,
            img_neck,
            img_view_transformer: StereoViewTransformer { depth_net },
            img_bev_encoder_backbone,
            img_bev_encoder_neck,
            pre_process_net: BevBackbone::pre_process(&pre_cfg, cfg.pre_process_recipe()?.as_ref(), device)?,
            occ_head,
            lss,
            stereo_bias: d.bias as f32,
            stereo_channels: b.base_channels * expansion,
        })
    }

    /// `imgs`: `(B, 3·N, 3, H, W)`, **camera-major** (`n·3 + f`), normalised BGR;
    /// `geometry`: the three frames' calibration.
    pub fn forward(&self, imgs: Tensor<5>, geometry: &StereoGeometry) -> Result<StereoNetOutput> {
        let [b, n3, c, h, w] = imgs.dims();
        if [h, w] != self.lss.input_size || n3 % FRAMES != 0 {
            return Err(NnError::Config(format!(
                "images are {n3} × {h}×{w}; the config expects 3 frames × N cameras of {:?}",
                self.lss.input_size
            )));
        }
        let n = n3 / FRAMES;
        if geometry.frames.len() != FRAMES
            || geometry.frames.iter().any(|g| g.sensor2egos.len() != b || g.sensor2egos.iter().any(|r| r.len() != n))
        {
            return Err(NnError::Config(format!("camera geometry does not match {b} samples × {FRAMES} frames × {n} cameras")));
        }
        let device = imgs.device();
        let FramePoses { keys, sensor2keyegos: s2k, curr2adjsensor: c2a } = FramePoses::of(geometry)?;
        let geo_err = |e: geometry::GeometryError| NnError::Config(e.to_string());
        let frame_imgs = |f: usize| {
            imgs.clone().reshape([b, n, FRAMES, c, h, w]).slice([0..b, 0..n, f..f + 1, 0..c, 0..h, 0..w]).reshape([b * n, c, h, w])
        };
        // Frame 2: the stereo reference feature only.
        let mut prev_stereo = self.img_backbone.forward_stages(frame_imgs(2), &[0]).remove(0).detach();
        let frame2_stereo_feat = prev_stereo.clone();
        let (d, ctx) = (self.lss.depth_channels(), self.lss.out_channels);
        let depths = self.lss.depth_values();
        let mut frames: Vec<Option<FrameOutput>> = vec![None, None];
        for f in [1usize, 0] {
            let feats = self.img_backbone.forward(frame_imgs(f));
            let stereo_feat = feats[0].clone();
            let neck = self.img_neck.forward(feats[1..].to_vec());
            // The camera vector of every frame uses the key frame's sensor→key-ego.
            let mlp = camera_vectors(&geometry.frames[f], &s2k[0]);
            let mlp_input = Tensor::<2>::from_data(TensorData::new(mlp, [b * n, MLP_INPUT]), &device);
            let cost_volume = self.cost_volume(&geometry.frames[f], &c2a[f], &depths, prev_stereo.clone(), stereo_feat.clone())?;
            let dn = self.img_view_transformer.depth_net.forward(neck.clone(), mlp_input.clone(), cost_volume.clone());
            let lifted = self.lss.lift_with_key(&geometry.frames[f], &keys).map_err(geo_err)?;
            let lss = pool(dn.out.clone(), &lifted, b, d, ctx, self.lss.grid.size());
            let mut pre = self.pre_process_net.forward(lss.bev.clone()).remove(0);
            if f == 1 {
                pre = pre.detach();
            }
            prev_stereo = stereo_feat.clone().detach();
            frames[f] = Some(FrameOutput {
                stereo_feat,
                img_backbone: feats[1..].to_vec(),
                neck,
                mlp_input,
                cost_volume,
                depth: lss.depth,
                depth_net: dn,
                lifted,
                bev: lss.bev,
                pre_process: pre,
            });
        }
        let frames: Vec<FrameOutput> = frames.into_iter().map(|f| f.expect("both frames ran")).collect();
        let Fused { bev_cat, bev_backbone, bev_neck, head } = self.fuse(frames[1].pre_process.clone(), frames[0].pre_process.clone());
        Ok(StereoNetOutput {
            sensor2keyegos: s2k,
            curr2adjsensor: c2a,
            frames,
            frame2_stereo_feat,
            bev_cat,
            bev_backbone,
            bev_neck,
            final_conv: head.final_conv,
            logits: head.logits,
        })
    }

    /// The two frames' pre-processed BEVs fused, the previous frame's channels first (the
    /// authors' `torch.cat(bev_feat_list, dim=1)` over the reversed frame list): the BEV
    /// encoder, its neck and the occupancy head.
    pub fn fuse(&self, prev: Tensor<4>, curr: Tensor<4>) -> Fused {
        let bev_cat = Tensor::cat(vec![prev, curr], 1);
        let bev_backbone = self.img_bev_encoder_backbone.forward(bev_cat.clone());
        let bev_neck = self.img_bev_encoder_neck.forward(bev_backbone[0].clone(), bev_backbone[bev_backbone.len() - 1].clone());
        let head = self.occ_head.forward(bev_neck.clone());
        Fused { bev_cat, bev_backbone, bev_neck, head }
    }

    /// The cost volume of frame `geo` (its stereo feature `curr`) against the adjacent frame's
    /// `prev`, on the host (`bdc_engine::stereo`; the authors compute it under no_grad).
    fn cost_volume(&self, geo: &CameraGeometry, k2s: &[Vec<Mat4>], depths: &[f64], prev: Tensor<4>, curr: Tensor<4>) -> Result<Tensor<4>> {
        let [bn, ch, sh, sw] = curr.dims();
        let device = curr.device();
        let err = |e: stereo::StereoError| NnError::Config(e.to_string());
        let plan = self.stereo_plan(geo, k2s, depths, sh, sw)?;
        let host = |t: Tensor<4>| {
            t.into_data().convert::<f32>().try_into_vec::<f32>().map_err(|e| NnError::Config(format!("stereo feature: {e:?}")))
        };
        let cv = stereo::cost_volume(&plan, &host(prev)?, &host(curr)?, ch, self.stereo_bias, false).map_err(err)?;
        Ok(Tensor::<4>::from_data(TensorData::new(cv.cost_volume, [bn, depths.len(), sh, sw]), &device))
    }

    /// The bilinear taps of frame `geo`'s cost volume on its `sh × sw` stereo map: they depend
    /// on the calibration and the poses only (the ONNX export holds them as constants).
    pub fn stereo_plan(&self, geo: &CameraGeometry, k2s: &[Vec<Mat4>], depths: &[f64], sh: usize, sw: usize) -> Result<StereoPlan> {
        let calib = StereoCalibration { k2s, intrins: &geo.intrins, post_rots: &geo.post_rots, post_trans: &geo.post_trans };
        let frustum = stereo::frustum(depths, self.lss.input_size, sh, sw);
        StereoPlan::new(&calib, &frustum, depths.len(), sh, sw).map_err(|e| NnError::Config(e.to_string()))
    }
}

/// The poses a forward pass derives from the calibration.
pub struct FramePoses {
    /// The key frame's ego→global, per sample.
    pub keys: Vec<Mat4>,
    /// `[frame][b][n]`: every frame's sensor→key-ego.
    pub sensor2keyegos: Vec<Vec<Vec<Mat4>>>,
    /// `[frame 0 or 1][b][n]`: the frame's camera → the same camera of the next older frame.
    pub curr2adjsensor: Vec<Vec<Vec<Mat4>>>,
}

impl FramePoses {
    pub fn of(geometry: &StereoGeometry) -> Result<Self> {
        let keys = geometry.key_ego2globals();
        let geo_err = |e: geometry::GeometryError| NnError::Config(e.to_string());
        let sensor2keyegos: Vec<_> =
            geometry.frames.iter().map(|g| geometry::sensor2keyegos(g, &keys)).collect::<std::result::Result<_, _>>().map_err(geo_err)?;
        let curr2adjsensor: Vec<_> = (0..FRAMES - 1)
            .map(|f| geometry::curr2adjsensor(&geometry.frames[f], &geometry.frames[f + 1]))
            .collect::<std::result::Result<_, _>>()
            .map_err(geo_err)?;
        Ok(Self { keys, sensor2keyegos, curr2adjsensor })
    }
}

/// The depth net's camera vectors of one frame, `(B·N) × 27` row-major; every frame uses the
/// key frame's sensor→key-ego `key_s2k`.
pub fn camera_vectors(frame: &CameraGeometry, key_s2k: &[Vec<Mat4>]) -> Vec<f32> {
    geometry::mlp_input(frame, key_s2k).into_iter().flatten().flatten().collect()
}
