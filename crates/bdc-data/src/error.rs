//! Errors of the data layer; every one names the file (or table and token) at fault.
use std::path::PathBuf;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum DataError {
    #[error("{path}: {reason}")]
    Io { path: PathBuf, reason: String },
    #[error("{path}: not valid JSON for table `{table}`: {reason}")]
    Json { path: PathBuf, table: String, reason: String },
    #[error("table `{table}` has no record `{token}` (referenced by {from})")]
    MissingToken { table: String, token: String, from: String },
    #[error("{path}: bad labels file: {reason}")]
    Labels { path: PathBuf, reason: String },
    #[error("{path}: cannot decode image: {reason}")]
    Image { path: PathBuf, reason: String },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, DataError>;

pub(crate) fn io_err(path: &std::path::Path, e: impl std::fmt::Display) -> DataError {
    DataError::Io { path: path.to_path_buf(), reason: e.to_string() }
}
