//! `bdc-nn`: the training graph of BDC-Occ on burn — binarizers, the binarized units of every
//! family the paper compares, their module shapes and residual blocks, and checkpoint I/O by the
//! authors' key names (spec §1–2, §5).
pub use burn;

pub mod blocks;
pub mod cost;
pub mod error;
pub mod layers;
pub mod loss;
pub mod net;
pub mod shapes;
pub mod spec;
pub mod state_dict;
pub mod units;

pub use error::{NnError, Result};

/// The 4D-stereo golden fixtures: `$BDC_FIXTURES_4D` when set, else `../shared/fixtures-4d`.
pub fn fixtures_4d_root() -> std::path::PathBuf {
    std::env::var_os("BDC_FIXTURES_4D")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures-4d"))
}

/// The golden fixtures of the authors' modules: `$BDC_FIXTURES` when set, else
/// `../shared/fixtures` beside the repository (where the project keeps them). Every test and
/// tool that reads fixtures by default goes through this one function.
pub fn fixtures_root() -> std::path::PathBuf {
    std::env::var_os("BDC_FIXTURES")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures"))
}
