//! Parts of the occupancy network (spec §3.3), one file per part.
pub mod fpn;
pub mod resnet;

pub use fpn::CustomFpn;
pub use resnet::{ResNet, ResNetConfig};
