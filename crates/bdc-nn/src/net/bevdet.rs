//! BEVDet, the detector of the paper's Table 3 (`type = "BEVDet"`; docs/bdc-det-spec.md §1):
//! the occupancy networks' image encoder, LSS view transformer and BEV encoder, float or
//! binarized part by part as the config says, with CenterPoint's head
//! ([`super::center_head::CenterHead`]) instead of the occupancy head. Keys as the authors'
//! `BEVDet` names them, `pts_bbox_head.*` for the head.
use super::bev_backbone::BevBackbone;
use super::bev_neck::BevNeck;
use super::bevdet_occ::{bev_encoder_parts, check_images, image_encoder, ImgNeck};
use super::center_head::{CenterHead, TaskOutput};
use super::config::ModelConfig;
use super::lss::{CameraGeometry, LssConfig, LssViewTransformer};
use super::resnet::ImgBackbone;
use crate::error::{NnError, Result};
use burn::module::Module;
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub struct BevDet {
    pub img_backbone: ImgBackbone,
    pub img_neck: ImgNeck,
    pub img_view_transformer: LssViewTransformer,
    pub img_bev_encoder_backbone: BevBackbone,
    pub img_bev_encoder_neck: BevNeck,
    pub pts_bbox_head: CenterHead,
    #[module(skip)]
    pub lss: LssConfig,
}

pub struct DetOutput {
    /// The key frame's depth probabilities `(B·N, D, fH, fW)`.
    pub depth: Tensor<4>,
    /// Per task, the head's maps on the BEV grid.
    pub tasks: Vec<TaskOutput>,
}

impl BevDet {
    /// Builds the detector of a config, validated first.
    pub fn new(cfg: &ModelConfig, device: &Device) -> Result<Self> {
        cfg.validate()?;
        if !cfg.is_detector() {
            return Err(NnError::Config("BevDet needs model.type = \"BEVDet\" and a pts_bbox_head".into()));
        }
        let (img_backbone, img_neck) = image_encoder(cfg, device)?;
        let (img_bev_encoder_backbone, img_bev_encoder_neck) = bev_encoder_parts(cfg, device)?;
        let h = cfg.det_head()?;
        let classes: Vec<usize> = h.tasks.iter().map(|t| t.num_class).collect();
        let pts_bbox_head = CenterHead::new(h.in_channels, h.share_conv_channel, &classes, cfg.det_head_recipe()?.as_ref(), device)?;
        let lss = cfg.lss();
        Ok(Self {
            img_backbone,
            img_neck,
            img_view_transformer: LssViewTransformer::new(&lss, device),
            img_bev_encoder_backbone,
            img_bev_encoder_neck,
            pts_bbox_head,
            lss,
        })
    }

    /// `imgs`: `(B, N, 3, H, W)`, normalised, BGR (spec §3.2).
    pub fn forward(&self, imgs: Tensor<5>, geometry: &CameraGeometry) -> Result<DetOutput> {
        let [b, n, c, h, w] = check_images(imgs.dims(), &self.lss, geometry)?;
        let lifted = self.lss.lift(geometry)?;
        let feats = self.img_backbone.forward(imgs.reshape([b * n, c, h, w]));
        let neck = self.img_neck.forward(feats);
        let lss = self.img_view_transformer.forward(neck, &lifted, b);
        let stages = self.img_bev_encoder_backbone.forward(lss.bev);
        let bev = self.img_bev_encoder_neck.forward(stages[0].clone(), stages[stages.len() - 1].clone());
        Ok(DetOutput { depth: lss.depth, tasks: self.pts_bbox_head.forward(bev) })
    }
}
