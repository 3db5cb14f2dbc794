//! `meta/info.json` of a LeRobotDataset (v3.0, and the v2.1 fields we read).

use crate::DatasetError;
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::Path;

pub const CODEBASE_VERSION: &str = "v3.0";
pub const DATA_PATH_V30: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const EPISODES_PATH_V30: &str = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";

/// The frame-bookkeeping columns every LeRobot dataset has.
pub const INDEX_FEATURES: [&str; 5] = ["timestamp", "frame_index", "episode_index", "index", "task_index"];

/// One feature of `info.json` (`{dtype, shape, names}`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Feature {
    pub dtype: String,
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: Value,
}

impl Feature {
    pub fn image(height: usize, width: usize) -> Self {
        Self { dtype: "image".into(), shape: vec![height, width, 3], names: serde_json::json!(["height", "width", "channels"]) }
    }
    pub fn vector(n: usize, names: &[&str]) -> Self {
        Self {
            dtype: "float32".into(),
            shape: vec![n],
            names: if names.is_empty() { Value::Null } else { serde_json::json!(names) },
        }
    }
    pub fn scalar(dtype: &str) -> Self {
        Self { dtype: dtype.into(), shape: vec![1], names: Value::Null }
    }
    pub fn is_visual(&self) -> bool {
        self.dtype == "image" || self.dtype == "video"
    }
    /// Values per frame for numeric features.
    pub fn width(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }
}

/// `meta/info.json`. Features keep their file order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: usize,
    pub total_frames: usize,
    pub total_tasks: usize,
    #[serde(default = "default_chunks")]
    pub chunks_size: usize,
    #[serde(default = "default_data_mb", skip_serializing_if = "Option::is_none")]
    pub data_files_size_in_mb: Option<f64>,
    #[serde(default = "default_video_mb", skip_serializing_if = "Option::is_none")]
    pub video_files_size_in_mb: Option<f64>,
    pub fps: f64,
    #[serde(default)]
    pub splits: serde_json::Map<String, Value>,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    pub features: serde_json::Map<String, Value>,
    /// v2.1 only.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total_chunks: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total_videos: Option<usize>,
}

fn default_chunks() -> usize {
    1000
}
fn default_data_mb() -> Option<f64> {
    Some(100.0)
}
fn default_video_mb() -> Option<f64> {
    Some(200.0)
}

impl Info {
    pub fn load(root: &Path) -> Result<Self, DatasetError> {
        let path = root.join("meta/info.json");
        if !path.exists() {
            let what = if root.is_dir() { "is not a LeRobot dataset (it has no meta/info.json)" } else { "does not exist" };
            return Err(DatasetError::Format {
                path: root.to_path_buf(),
                detail: format!(
                    "the dataset directory {what}: record one with `unimpa data generate --out {}`, or point at a LeRobot v3.0 dataset",
                    root.display()
                ),
            });
        }
        let text = std::fs::read_to_string(&path).map_err(|e| DatasetError::io(&path, e))?;
        let info: Info = serde_json::from_str(&text)
            .map_err(|e| DatasetError::Format { path: path.clone(), detail: format!("not a LeRobot info.json: {e}") })?;
        // Every feature must parse; the required index features must exist.
        info.feature_list().map_err(|detail| DatasetError::Format { path: path.clone(), detail })?;
        for f in INDEX_FEATURES {
            if !info.features.contains_key(f) {
                return Err(DatasetError::Format {
                    path,
                    detail: format!("features has no '{f}' (every LeRobot dataset has {})", INDEX_FEATURES.join(", ")),
                });
            }
        }
        Ok(info)
    }

    /// Features in file order, parsed.
    pub fn feature_list(&self) -> Result<Vec<(String, Feature)>, String> {
        self.features
            .iter()
            .map(|(k, v)| {
                serde_json::from_value::<Feature>(v.clone()).map(|f| (k.clone(), f)).map_err(|e| format!("feature '{k}': {e}"))
            })
            .collect()
    }

    pub fn feature(&self, name: &str) -> Option<Feature> {
        self.features.get(name).and_then(|v| serde_json::from_value(v.clone()).ok())
    }

    /// User features (not the index bookkeeping), in file order.
    pub fn user_features(&self) -> Vec<(String, Feature)> {
        self.feature_list().unwrap_or_default().into_iter().filter(|(k, _)| !INDEX_FEATURES.contains(&k.as_str())).collect()
    }
}

/// Fills `{chunk_index:03d}`-style placeholders of LeRobot path templates.
pub fn format_path(template: &str, vars: &[(&str, usize)]) -> String {
    let mut out = template.to_string();
    for (k, v) in vars {
        for (pat, rep) in [
            (format!("{{{k}:03d}}"), format!("{v:03}")),
            (format!("{{{k}:06d}}"), format!("{v:06}")),
            (format!("{{{k}}}"), v.to_string()),
        ] {
            out = out.replace(&pat, &rep);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_templates() {
        assert_eq!(format_path(DATA_PATH_V30, &[("chunk_index", 0), ("file_index", 12)]), "data/chunk-000/file-012.parquet");
        assert_eq!(
            format_path(
                "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                &[("episode_chunk", 1), ("episode_index", 1234)]
            ),
            "data/chunk-001/episode_001234.parquet"
        );
    }
}
