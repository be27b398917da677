//! `bdc-data`: Occ3D-nuScenes as users have it on disk (nuScenes tables, camera JPEGs, Occ3D
//! `labels.npz`), the image pipeline of the reference, and a procedural driving world that
//! writes the very same files.
pub mod detection;
pub mod error;
/// The project's one copy of the rigid-transform helpers lives with the engine (which a
/// deployment takes alone); the reader and the synthetic world use it.
pub use bdc_engine::geometry;
pub mod loader;
pub mod metric;
pub mod npz;
pub mod nuscenes;
pub mod occ3d;
pub mod pipeline;
pub mod rayiou;
pub mod synth;

pub use error::{DataError, Result};
