//! Errors of message decoding and schema checks. Every variant renders as one
//! line that names the port and says what was expected and what arrived.

use thiserror::Error;

#[derive(Debug, Error, Clone, PartialEq)]
pub enum MsgError {
    #[error("port '{port}': missing metadata '{key}' ({hint})")]
    MissingMetadata { port: String, key: &'static str, hint: &'static str },
    #[error("port '{port}': metadata '{key}' has a bad value: {detail}")]
    BadMetadata { port: String, key: &'static str, detail: String },
    #[error("port '{port}': arrow type {got} cannot carry dtype {dtype} (expected {expected})")]
    ArrowType { port: String, dtype: String, expected: String, got: String },
    #[error("port '{port}': shape {shape:?} needs {expected} elements, the array has {got}")]
    ElementCount { port: String, shape: Vec<usize>, expected: usize, got: usize },
    #[error("port '{port}': {count} null value(s) in a tensor")]
    Nulls { port: String, count: usize },
    #[error("port '{port}': non-finite value {value} at flat index {index}")]
    NonFinite { port: String, index: usize, value: f32 },
    #[error("port '{port}': expected {expected}, got {got}")]
    Mismatch { port: String, expected: String, got: String },
    #[error("port '{port}': image: {detail}")]
    Image { port: String, detail: String },
    #[error("port '{port}': bundle: {detail}")]
    Bundle { port: String, detail: String },
    #[error("unknown {dir} port '{port}' (the schema of node '{node}' has: {known})")]
    UnknownPort { dir: &'static str, node: String, port: String, known: String },
}

impl MsgError {
    /// A short stable tag for metrics (`rejected{reason=...}`).
    pub fn reason(&self) -> &'static str {
        match self {
            MsgError::MissingMetadata { .. } => "missing_metadata",
            MsgError::BadMetadata { .. } => "bad_metadata",
            MsgError::ArrowType { .. } => "arrow_type",
            MsgError::ElementCount { .. } => "element_count",
            MsgError::Nulls { .. } => "nulls",
            MsgError::NonFinite { .. } => "non_finite",
            MsgError::Mismatch { .. } => "mismatch",
            MsgError::Image { .. } => "image",
            MsgError::Bundle { .. } => "bundle",
            MsgError::UnknownPort { .. } => "unknown_port",
        }
    }
}
