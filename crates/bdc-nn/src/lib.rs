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
