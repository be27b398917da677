//! The single-frame occupancy network `BEVDetOCC` (paper eq. 1, spec §3.3):
//! `O = H(E_BEV(T(E_2D(I))))`, float or binarized part by part as its config says.
use super::bev_backbone::{BevBackbone, BevBackboneConfig};
use super::bev_neck::{BevNeck, BevNeckConfig};
use super::binary_fpn::BinaryCustomFpn;
use super::config::ModelConfig;
use super::fpn::CustomFpn;
use super::head::OccHead;
use super::lss::{CameraGeometry, Lifted, LssConfig, LssViewTransformer};
use super::resnet::{BinaryResNet, ImgBackbone, ResNet, ResNetConfig};
use crate::error::{NnError, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub enum ImgNeck {
    Float(CustomFpn),
    Binary(BinaryCustomFpn),
}

impl ImgNeck {
    pub fn forward(&self, feats: Vec<Tensor<4>>) -> Tensor<4> {
        match self {
            ImgNeck::Float(n) => n.forward(feats),
            ImgNeck::Binary(n) => n.forward(feats),
        }
    }
}

/// The image backbone and neck of a config (both detectors build them the same way).
pub(crate) fn image_encoder(cfg: &ModelConfig, device: &Device) -> Result<(ImgBackbone, ImgNeck)> {
    let b = &cfg.img_backbone;
    let resnet_cfg = ResNetConfig { depth: b.depth, base_channels: b.base_channels, out_indices: b.out_indices.clone(), in_channels: 3 };
    let img_backbone = match cfg.img_backbone_recipe()? {
        None if b.kind == "ResNet" => ImgBackbone::Float(ResNet::new(&resnet_cfg, device)?),
        None => return Err(NnError::Config(format!("image backbone `{}`: expected ResNet or a binary ResNet", b.kind))),
        Some(r) => ImgBackbone::Binary(BinaryResNet::new(&resnet_cfg, &r, device)?),
    };
    let n = &cfg.img_neck;
    let img_neck = match cfg.img_neck_recipe()? {
        None => ImgNeck::Float(CustomFpn::new(&n.in_channels, n.out_channels, device)?),
        Some(r) => ImgNeck::Binary(BinaryCustomFpn::new(&r, &n.in_channels, n.out_channels, device)?),
    };
    Ok((img_backbone, img_neck))
}

/// The BEV encoder backbone, neck and occupancy head of a config (both occupancy networks).
pub(crate) fn bev_encoder(cfg: &ModelConfig, device: &Device) -> Result<(BevBackbone, BevNeck, OccHead)> {
    let (backbone, neck) = bev_encoder_parts(cfg, device)?;
    let h = cfg.occ_head()?;
    Ok((backbone, neck, OccHead::new(h.in_dim, h.out_dim, h.dz, h.num_classes, cfg.head_recipe()?.as_ref(), device)?))
}

/// The BEV encoder backbone and neck of a config (every network).
pub(crate) fn bev_encoder_parts(cfg: &ModelConfig, device: &Device) -> Result<(BevBackbone, BevNeck)> {
    let bb = &cfg.img_bev_encoder_backbone;
    let bev_backbone_cfg = BevBackboneConfig::new(bb.num_c_input, &bb.num_channels, &bb.num_layer, &bb.stride);
    let nk = &cfg.img_bev_encoder_neck;
    // The binary neck computes its upsampling width as int(in·0.8) (spec §3.3), which
    // `validate` has checked to be the deepest stage's width.
    let in_channels_up = *bb.num_channels.last().ok_or_else(|| NnError::Config("BEV backbone has no stages".into()))?;
    Ok((
        BevBackbone::new(&bev_backbone_cfg, cfg.bev_backbone_recipe()?.as_ref(), device)?,
        BevNeck::new(
            &BevNeckConfig { in_channels: nk.in_channels, out_channels: nk.out_channels, in_channels_up },
            cfg.bev_neck_recipe()?.as_ref(),
            device,
        )?,
    ))
}

/// The images `(B, N, 3, H, W)` of a single-frame network's forward against its input size and
/// the batch's calibration (every single-frame network checks the same); their dims.
pub(crate) fn check_images(dims: [usize; 5], lss: &LssConfig, geometry: &CameraGeometry) -> Result<[usize; 5]> {
    let [b, n, _, h, w] = dims;
    if [h, w] != lss.input_size {
        return Err(NnError::Config(format!("images are {h}×{w}, the config expects {:?}", lss.input_size)));
    }
    if geometry.sensor2egos.len() != b || geometry.sensor2egos.iter().any(|r| r.len() != n) {
        return Err(NnError::Config(format!("camera geometry does not match the {b}×{n} images")));
    }
    Ok(dims)
}

#[derive(Module, Debug)]
pub struct BevDetOcc {
    pub img_backbone: ImgBackbone,
    pub img_neck: ImgNeck,
    pub img_view_transformer: LssViewTransformer,
    pub img_bev_encoder_backbone: BevBackbone,
    pub img_bev_encoder_neck: BevNeck,
    pub occ_head: OccHead,
    #[module(skip)]
    pub lss: LssConfig,
}

/// Every intermediate the whole-network fixtures record.
pub struct NetOutput {
    pub lifted: Lifted,
    pub img_backbone: Vec<Tensor<4>>,
    pub neck: Tensor<4>,
    pub depth_net: Tensor<4>,
    pub depth: Tensor<4>,
    pub bev: Tensor<4>,
    pub bev_backbone: Vec<Tensor<4>>,
    pub bev_neck: Tensor<4>,
    pub final_conv: Tensor<4>,
    /// `(B, Dx, Dy, Dz, classes)`.
    pub logits: Tensor<5>,
}

impl BevDetOcc {
    /// Builds the network of a config, validated first (nothing is allocated for a config that
    /// would not build).
    pub fn new(cfg: &ModelConfig, device: &Device) -> Result<Self> {
        cfg.validate()?;
        if cfg.is_stereo() {
            return Err(NnError::Config(
                "model.type = BEVStereo4DOCC: the 4D-stereo model is `BevStereo4DOcc`, not the single-frame network".into(),
            ));
        }
        if cfg.is_detector() {
            return Err(NnError::Config("model.type = BEVDet: the detector is `BevDet`, not an occupancy network".into()));
        }
        if cfg.is_voxel() {
            return Err(NnError::Config("CustomResNet3D: BEVDet-Occ is `BevDetOcc3D`, not the 2D-BEV network".into()));
        }
        let (img_backbone, img_neck) = image_encoder(cfg, device)?;
        let (img_bev_encoder_backbone, img_bev_encoder_neck, occ_head) = bev_encoder(cfg, device)?;
        let lss = cfg.lss();
        Ok(Self {
            img_backbone,
            img_neck,
            img_view_transformer: LssViewTransformer::new(&lss, device),
            img_bev_encoder_backbone,
            img_bev_encoder_neck,
            occ_head,
            lss,
        })
    }

    /// `imgs`: `(B, N, 3, H, W)`, normalised, BGR (spec §3.2).
    pub fn forward(&self, imgs: Tensor<5>, geometry: &CameraGeometry) -> Result<NetOutput> {
        let [b, n, c, h, w] = check_images(imgs.dims(), &self.lss, geometry)?;
        let lifted = self.lss.lift(geometry)?;
        let img_backbone = self.img_backbone.forward(imgs.reshape([b * n, c, h, w]));
        let neck = self.img_neck.forward(img_backbone.clone());
        let lss = self.img_view_transformer.forward(neck.clone(), &lifted, b);
        let bev_backbone = self.img_bev_encoder_backbone.forward(lss.bev.clone());
        let first = bev_backbone[0].clone();
        let deepest = bev_backbone[bev_backbone.len() - 1].clone();
        let bev_neck = self.img_bev_encoder_neck.forward(first, deepest);
        let head = self.occ_head.forward(bev_neck.clone());
        Ok(NetOutput {
            lifted,
            img_backbone,
            neck,
            depth_net: lss.depth_net,
            depth: lss.depth,
            bev: lss.bev,
            bev_backbone,
            bev_neck,
            final_conv: head.final_conv,
            logits: head.logits,
        })
    }
}
