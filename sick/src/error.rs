//! Decode and encode errors. Every decode error carries the index of the telegram (frame) in
//! the stream and the absolute byte offset of the problem, so a bad recording can be opened
//! in a hex editor at the right place.

use std::fmt;

use serde::Serialize;

use crate::container::Location;

/// What is wrong with one frame or one stretch of the stream.
#[derive(Clone, Debug, PartialEq, Serialize, thiserror::Error)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ErrorKind {
    /// Bytes that do not start a frame (`02 02 02 02` or `02 73`).
    #[error("{length} bytes of garbage between frames")]
    Garbage { length: u64 },
    /// The stream ends (or the next frame starts) before this frame is complete.
    #[error("truncated frame: {detail}")]
    Truncated { detail: String },
    /// CoLa-B length field larger than any LMDscandata telegram can be.
    #[error("implausible CoLa-B payload length {length} (limit {limit})")]
    Length { length: u64, limit: u64 },
    /// CoLa-B XOR checksum mismatch.
    #[error("checksum mismatch: frame says {stored:#04x}, payload XOR is {computed:#04x}")]
    Checksum { stored: u8, computed: u8 },
    /// The payload ended while `field` was being read.
    #[error("telegram ends inside field `{field}`")]
    UnexpectedEnd { field: String },
    /// A CoLa-A token that is not a number of the field's type.
    #[error("bad token {token:?} for field `{field}`: {reason}")]
    BadToken {
        field: String,
        token: String,
        reason: String,
    },
    /// A value outside what the field allows (a presence flag of 7, a count that does not fit).
    #[error("bad value for field `{field}`: {reason}")]
    BadValue { field: String, reason: String },
    /// Bytes left after the last field (the field counts do not add up).
    #[error(
        "{count} bytes left after the last field (event block); the field counts do not add up"
    )]
    TrailingBytes { count: u64 },
    /// Not a CoLa telegram at all (no command type / name).
    #[error("not a CoLa telegram: {detail}")]
    NotCola { detail: String },
}

/// A decode error at a place in the stream.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DecodeError {
    /// 0-based index of the frame in the stream (for garbage: the frame that follows it).
    pub telegram_index: u64,
    /// Absolute byte offset of the problem in the scanner's stream (for a container: in the
    /// stream it holds, see `location`).
    pub byte_offset: u64,
    /// For a container (`.pcapng.json`, pcap, pcapng): the entry or packet holding the byte.
    pub location: Option<Location>,
    /// For a raw stream of text frames (a CoLa-A log): 1-based line and column.
    pub line_column: Option<(u64, u64)>,
    pub kind: ErrorKind,
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "telegram {} at byte offset {}",
            self.telegram_index, self.byte_offset
        )?;
        if let Some(l) = &self.location {
            write!(f, " ({l})")?;
        }
        if let Some((line, column)) = self.line_column {
            write!(f, " (line {line}, column {column})")?;
        }
        write!(f, ": {}", self.kind)
    }
}

impl std::error::Error for DecodeError {}

/// A problem inside one frame, offset relative to the frame's first byte.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameError {
    pub offset: usize,
    pub kind: ErrorKind,
}

impl FrameError {
    pub(crate) fn new(offset: usize, kind: ErrorKind) -> Self {
        FrameError { offset, kind }
    }
    pub(crate) fn end(offset: usize, field: &str) -> Self {
        Self::new(
            offset,
            ErrorKind::UnexpectedEnd {
                field: field.to_string(),
            },
        )
    }
    pub(crate) fn value(offset: usize, field: &str, reason: impl Into<String>) -> Self {
        Self::new(
            offset,
            ErrorKind::BadValue {
                field: field.to_string(),
                reason: reason.into(),
            },
        )
    }
    pub(crate) fn token(
        offset: usize,
        field: &str,
        token: &[u8],
        reason: impl Into<String>,
    ) -> Self {
        Self::new(
            offset,
            ErrorKind::BadToken {
                field: field.to_string(),
                token: String::from_utf8_lossy(&token[..token.len().min(32)]).into_owned(),
                reason: reason.into(),
            },
        )
    }
}

impl fmt::Display for FrameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "byte {} of the frame: {}", self.offset, self.kind)
    }
}

impl std::error::Error for FrameError {}

/// Why a whole capture could not be decoded.
#[derive(Debug, thiserror::Error)]
pub enum CaptureError {
    #[error("{path}: {message}")]
    Io { path: String, message: String },
    /// The `.pcapng.json` wrapper is malformed.
    #[error("{}not a pcapng.json capture: {message}", file_prefix(path))]
    Wrapper { path: String, message: String },
    /// Not a container bedscan understands, or a pcap/pcapng it cannot take apart.
    #[error("{}{message}", file_prefix(path))]
    Format { path: String, message: String },
    /// `on_error: fail` and a telegram is bad.
    #[error("{0}")]
    Telegram(Box<DecodeError>),
    /// `on_error: skip`, but more telegrams were bad than allowed.
    #[error(
        "{dropped} of {total} telegrams are bad ({share:.2}%, limit {limit:.2}%); first: {first}"
    )]
    TooManyDropped {
        dropped: u64,
        total: u64,
        share: f64,
        limit: f64,
        first: Box<DecodeError>,
    },
}

/// `path: ` when the error knows its file.
fn file_prefix(path: &str) -> String {
    if path.is_empty() {
        String::new()
    } else {
        format!("{path}: ")
    }
}

impl CaptureError {
    /// The same error naming the file it came from.
    pub fn with_path(self, file: &std::path::Path) -> Self {
        let file = file.display().to_string();
        match self {
            CaptureError::Wrapper { message, .. } => CaptureError::Wrapper {
                path: file,
                message,
            },
            CaptureError::Format { message, .. } => CaptureError::Format {
                path: file,
                message,
            },
            e => e,
        }
    }
}

/// A `ScanData` that cannot be written as a telegram.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("cannot encode field `{field}`: {reason}")]
pub struct EncodeError {
    pub field: String,
    pub reason: String,
}

impl EncodeError {
    pub(crate) fn new(field: impl Into<String>, reason: impl Into<String>) -> Self {
        EncodeError {
            field: field.into(),
            reason: reason.into(),
        }
    }
}
