//! Parts of the occupancy networks (spec §3.3) and of the BEVDet detector (docs/bdc-det-spec.md),
//! one file per part, and the whole networks.
pub mod bev_backbone;
pub mod bev_neck;
pub mod bev_stereo4d;
pub mod bevdet;
pub mod bevdet_occ;
pub mod bevdet_occ3d;
pub mod binary_fpn;
pub mod center_head;
pub mod config;
pub mod depthnet;
pub mod det_config;
pub mod family;
pub mod fpn;
pub mod head;
pub mod lss;
pub mod occ_net;
pub mod resnet;
pub mod validate;

pub use bev_stereo4d::{BevStereo4DOcc, StereoGeometry, StereoNetOutput};
pub use bevdet::{BevDet, DetOutput};
pub use bevdet_occ::{BevDetOcc, NetOutput};
pub use bevdet_occ3d::BevDetOcc3D;
pub use config::{ModelConfig, NetConfig};
pub use family::{BinaryRecipe, Family};
pub use fpn::CustomFpn;
pub use lss::CameraGeometry;
pub use occ_net::{OccNet, OccOutput};
pub use resnet::{ResNet, ResNetConfig};
