//! LeRobotDataset v3.0 reader/writer (and a v2.1 reader), statistics,
//! openpi-style normalisation, and the training batch sampler.
//!
//! Layout written and read (see `shared/notes/platform.md`):
//! `meta/info.json`, `meta/stats.json`, `meta/tasks.parquet` (pandas index),
//! `meta/episodes/chunk-000/file-000.parquet` (index ranges + per-episode
//! stats), `data/chunk-000/file-000.parquet` (one row group per episode,
//! images as `struct<bytes: binary, path: string>` PNG).

pub mod info;
pub mod merge;
pub mod normalize;
pub mod reader;
pub mod sampler;
pub mod stats;
pub mod synthetic;
pub mod writer;

pub use info::{Feature, Info};
pub use normalize::{NormMode, Normalizer};
pub use reader::{Episode, LeRobotDataset, Version};
pub use sampler::{BatchSampler, Sample, SamplerConfig};
pub use stats::FeatureStats;
pub use writer::{DatasetWriter, Frame, FrameValue};

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {detail}")]
    Format { path: PathBuf, detail: String },
    #[error("unsupported: {0}")]
    Unsupported(String),
    #[error("bad frame: {0}")]
    Frame(String),
    #[error("arrow: {0}")]
    Arrow(String),
    #[error("parquet: {0}")]
    Parquet(String),
}

impl DatasetError {
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        DatasetError::Io { path: path.to_path_buf(), source }
    }
}

pub type Result<T> = std::result::Result<T, DatasetError>;
