//! Parts of the occupancy network (spec §3.3), one file per part, and the whole network.
pub mod bev_backbone;
pub mod bev_neck;
pub mod bev_stereo4d;
pub mod bevdet_occ;
pub mod binary_fpn;
pub mod config;
pub mod depthnet;
pub mod family;
pub mod fpn;
pub mod head;
pub mod lss;
pub mod occ_net;
pub mod resnet;
pub mod validate;

pub use bev_stereo4d::{BevStereo4DOcc, StereoGeometry, StereoNetOutput};
pub use bevdet_occ::{BevDetOcc, NetOutput};
pub use config::{ModelConfig, NetConfig};
pub use family::{BinaryRecipe, Family};
pub use fpn::CustomFpn;
pub use lss::CameraGeometry;
pub use occ_net::{OccNet, OccOutput};
pub use resnet::{ResNet, ResNetConfig};
