//! Either occupancy network, as the training loop, evaluation and the CLI hold it: the
//! single-frame `BEVDetOCC` or the 4D-stereo `BEVStereo4DOCC`, chosen by the config's
//! `model.type`. The enum adds no key prefix (burn enums are transparent in the record), so
//! checkpoints keep the authors' key paths.
use super::bev_stereo4d::{BevStereo4DOcc, StereoGeometry, FRAMES};
use super::bevdet_occ::BevDetOcc;
use super::config::ModelConfig;
use super::lss::{CameraGeometry, LssConfig};
use crate::error::Result;
use burn::module::Module;
use burn::tensor::{Device, Tensor};

#[derive(Module, Debug)]
pub enum OccNet {
    Single(BevDetOcc),
    Stereo(BevStereo4DOcc),
    /// BEVDet-Occ (3D convolutions on the voxel feature).
    Voxel(super::bevdet_occ3d::BevDetOcc3D),
}

/// What the losses need of a forward pass.
pub struct OccOutput {
    /// `(B, Dx, Dy, Dz, classes)`.
    pub logits: Tensor<5>,
    /// The (key-frame) depth probabilities `(B·N, D, fH, fW)`, the depth loss's input.
    pub depth: Option<Tensor<4>>,
}

impl OccNet {
    pub fn new(cfg: &ModelConfig, device: &Device) -> Result<Self> {
        Ok(if cfg.is_stereo() {
            OccNet::Stereo(BevStereo4DOcc::new(cfg, device)?)
        } else if cfg.is_voxel() {
            OccNet::Voxel(super::bevdet_occ3d::BevDetOcc3D::new(cfg, device)?)
        } else {
            OccNet::Single(BevDetOcc::new(cfg, device)?)
        })
    }

    pub fn lss(&self) -> &LssConfig {
        match self {
            OccNet::Single(n) => &n.lss,
            OccNet::Stereo(n) => &n.lss,
            OccNet::Voxel(n) => &n.lss,
        }
    }

    /// Frames per camera the inputs carry: 1, or 3 for the 4D model.
    pub fn frames(&self) -> usize {
        match self {
            OccNet::Single(_) | OccNet::Voxel(_) => 1,
            OccNet::Stereo(_) => FRAMES,
        }
    }

    /// `imgs` `(B, frames·N, 3, H, W)` (camera-major for the 4D model), `geometry` per sample
    /// of `frames·N` cameras (frame-major), as the data loader prepares them.
    pub fn forward(&self, imgs: Tensor<5>, geometry: &CameraGeometry) -> Result<OccOutput> {
        match self {
            OccNet::Single(n) => {
                let out = n.forward(imgs, geometry)?;
                Ok(OccOutput { logits: out.logits, depth: Some(out.depth) })
            }
            OccNet::Voxel(n) => {
                let out = n.forward(imgs, geometry)?;
                Ok(OccOutput { logits: out.logits, depth: Some(out.depth) })
            }
            OccNet::Stereo(n) => {
                let cams = imgs.dims()[1] / FRAMES;
                let out = n.forward(imgs, &StereoGeometry::from_frame_major(geometry, cams)?)?;
                let depth = out.frames.into_iter().next().map(|f| f.depth);
                Ok(OccOutput { logits: out.logits, depth })
            }
        }
    }
}
