//! Errors a stage reports. The engine adds the stage id and the pipeline file; a stage only
//! says what went wrong and, where it can, which of its options is to blame.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    /// An option has a value the stage cannot use (the engine prefixes the stage id).
    #[error("option `{param}`: {message}")]
    Param { param: String, message: String },
    /// The stage's inputs are not what it needs (missing attribute, empty cloud, ...).
    #[error("input: {0}")]
    Input(String),
    /// Reading or writing a file failed.
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
    /// The data could not be processed (no plane found, a surface too thin, ...).
    #[error("{0}")]
    Failed(String),
}

impl StageError {
    pub fn param(param: impl Into<String>, message: impl Into<String>) -> Self {
        StageError::Param {
            param: param.into(),
            message: message.into(),
        }
    }
    pub fn input(message: impl Into<String>) -> Self {
        StageError::Input(message.into())
    }
    pub fn file(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        StageError::File {
            path: path.into(),
            message: message.to_string(),
        }
    }
    pub fn failed(message: impl Into<String>) -> Self {
        StageError::Failed(message.into())
    }
}
