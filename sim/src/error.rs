//! Simulator errors: they name the scene file (with line:column for YAML syntax and type
//! errors) and the field whose value is unusable.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The scene text is not valid YAML for the scene format.
    #[error("{origin}:{line}:{column}: {message}")]
    Yaml {
        origin: String,
        line: usize,
        column: usize,
        message: String,
    },
    /// A field has an unusable value (`origin` is the scene file when known).
    #[error("{}{field}: {message}", origin.as_ref().map(|o| format!("{o}: ")).unwrap_or_default())]
    Invalid {
        origin: Option<String>,
        field: String,
        message: String,
    },
    /// Reading or writing a file failed.
    #[error("{}: {message}", path.display())]
    File { path: PathBuf, message: String },
}

impl SimError {
    pub fn invalid(field: impl Into<String>, message: impl std::fmt::Display) -> Self {
        SimError::Invalid {
            origin: None,
            field: field.into(),
            message: message.to_string(),
        }
    }

    pub fn file(path: impl Into<PathBuf>, message: impl std::fmt::Display) -> Self {
        SimError::File {
            path: path.into(),
            message: message.to_string(),
        }
    }

    pub(crate) fn yaml(origin: &str, e: &serde_yaml_ng::Error) -> Self {
        let (line, column) = e
            .location()
            .map(|l| (l.line(), l.column()))
            .unwrap_or((0, 0));
        // serde_yaml_ng appends " at line L column C" to the message; the prefix has it.
        let mut message = e.to_string();
        if let Some(cut) = message.find(" at line ") {
            message.truncate(cut);
        }
        SimError::Yaml {
            origin: origin.to_string(),
            line,
            column,
            message,
        }
    }

    /// Attaches the scene file's name to a validation error.
    pub(crate) fn in_file(self, origin: &str) -> Self {
        match self {
            SimError::Invalid {
                origin: None,
                field,
                message,
            } => SimError::Invalid {
                origin: Some(origin.to_string()),
                field,
                message,
            },
            other => other,
        }
    }
}

impl From<bedscan_pipeline::StageError> for SimError {
    fn from(e: bedscan_pipeline::StageError) -> Self {
        match e {
            bedscan_pipeline::StageError::File { path, message } => {
                SimError::File { path, message }
            }
            other => SimError::invalid("output", other),
        }
    }
}
