//! `bdc-engine`: BDC-Occ deployed for real. The paper simulates its 1-bit layers in float; here
//! activations are sign bits packed along channels (NHWC, u64 words) and binary convolutions
//! run as XNOR/popcount, with AVX-512 (VPOPCNTDQ), AVX2 and portable paths chosen at run time
//! (`BDC_ENGINE_ISA` forces one). Every optimized kernel has a plain reference beside it and a
//! test that compares the two. No burn: a deployment can take this crate alone.
pub mod bconv;
pub mod bitpack;
pub mod cpu;
pub mod fconv;
pub mod format;
pub mod geometry;
pub mod isa;
pub mod kernels;
pub mod layer;
pub mod net;
pub mod ops;
pub mod output;
pub mod sign_lut;
pub mod stereo;
pub mod stereo_net;
pub mod tensor;
pub mod unit;
pub mod voxel_net;
pub mod winograd;

pub use isa::Isa;
pub use kernels::table::Kernels;
pub use tensor::{PackedTensor, Tensor};
