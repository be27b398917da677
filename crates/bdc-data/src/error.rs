//! Errors of the data layer; every one names the file (or table and token) at fault, and
//! keeps the underlying error as its typed `source` (printed by `{:#}` / anyhow's chain).
use std::path::PathBuf;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum DataError {
    /// Reading or writing a file or folder failed.
    #[error("cannot access {}", .path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A path that should be there is not, or is not what it should be.
    #[error("{}: {what}", .path.display())]
    Missing { path: PathBuf, what: String },
    #[error("{}: not valid JSON for table `{table}`", .path.display())]
    Json {
        path: PathBuf,
        table: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("table `{table}` has no record `{token}` (referenced by {from})")]
    MissingToken { table: String, token: String, from: String },
    /// A labels file that reads but holds the wrong thing.
    #[error("{}: bad labels file: {reason}", .path.display())]
    Labels { path: PathBuf, reason: String },
    /// A labels file that cannot be read as an npz archive.
    #[error("{}: bad labels file: {what}", .path.display())]
    LabelsRead {
        path: PathBuf,
        what: String,
        #[source]
        source: std::io::Error,
    },
    /// A camera image that is missing or not the size its table records.
    #[error("{}: {reason}", .path.display())]
    Image { path: PathBuf, reason: String },
    #[error("{}: cannot decode or encode the image", .path.display())]
    ImageCodec {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, DataError>;

pub(crate) fn io_err(path: &std::path::Path, source: std::io::Error) -> DataError {
    DataError::Io { path: path.to_path_buf(), source }
}

pub(crate) fn missing(path: &std::path::Path, what: impl Into<String>) -> DataError {
    DataError::Missing { path: path.to_path_buf(), what: what.into() }
}
