//! Primitive layers of the binarized units (spec §1.1), one file per concept.
pub mod act_binarizer;
pub mod batch_norm;
pub mod binary_conv;
pub mod channel_ops;
pub mod conv;
pub mod conv3d;
pub mod gemm_conv;
pub mod learnable_bias;
pub mod ops;
pub mod rprelu;
pub mod sign_ste;
pub mod sync_batch_norm;

pub use act_binarizer::{ActBinarizer, ActBinarizerKind};
pub use batch_norm::BatchNorm2d;
pub use binary_conv::{BinaryConv2d, WeightBinarizer};
pub use conv::Conv2d;
pub use learnable_bias::{LearnableBias, PreSignShift, ReDistribution};
pub use rprelu::{PRelu, RPRelu};
