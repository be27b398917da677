//! Parts of the occupancy network (spec §3.3), one file per part.
pub mod resnet;

pub use resnet::{ResNet, ResNetConfig};
