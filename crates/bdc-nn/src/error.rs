//! Typed errors of the training-graph library.
use thiserror::Error;

/// Everything that can go wrong while building a module, reading weights or loading them.
#[derive(Debug, Error)]
pub enum NnError {
    /// A module was asked for a shape the authors' code (or ours) cannot build.
    #[error("invalid module configuration: {0}")]
    Config(String),
    /// A weights file could not be read or parsed (the reader's error is the source).
    #[error("cannot read weights file {path}")]
    Read {
        path: String,
        #[source]
        source: BoxError,
    },
    /// A weights file that reads but holds something no module can take.
    #[error("weights file {path}: {reason}")]
    Malformed { path: String, reason: String },
    /// A config file could not be read.
    #[error("cannot read config {path}")]
    ReadConfig {
        path: String,
        #[source]
        source: std::io::Error,
    },
    /// A key the module needs is not in the state dict.
    #[error("missing key `{key}` (the module expects shape {expected:?})")]
    MissingKey { key: String, expected: Vec<usize> },
    /// A key exists with another shape than the module's parameter.
    #[error("shape mismatch for key `{key}`: checkpoint has {found:?}, module expects {expected:?}")]
    ShapeMismatch { key: String, found: Vec<usize>, expected: Vec<usize> },
    /// A tensor holds values no weight can have (NaN, infinity, a negative variance).
    #[error("tensor `{key}` cannot be loaded: {reason}")]
    InvalidTensor { key: String, reason: String },
    /// The state dict has keys the module does not know.
    #[error("unexpected key(s) not used by the module: {}", .0.join(", "))]
    UnexpectedKeys(Vec<String>),
    /// Writing a weights file failed.
    #[error("cannot write weights file {path}")]
    Write {
        path: String,
        #[source]
        source: BoxError,
    },
}

pub type Result<T> = std::result::Result<T, NnError>;

/// The error of another crate (I/O, burn-store's PyTorch reader, safetensors), kept as the
/// typed source of ours.
pub type BoxError = Box<dyn std::error::Error + Send + Sync + 'static>;

impl From<bdc_engine::geometry::GeometryError> for NnError {
    fn from(e: bdc_engine::geometry::GeometryError) -> Self {
        NnError::Config(e.to_string())
    }
}
