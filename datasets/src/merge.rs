//! Writing chosen episodes of one or more datasets as one new dataset, in a
//! given order: how parallel generation (`unimpa data generate --workers N`,
//! one shard dataset per worker) becomes the dataset a single worker would
//! have written. Images are copied as their PNG bytes (no re-encoding), so the
//! result is byte-identical to writing the same frames in that order directly.

use crate::info::Info;
use crate::reader::LeRobotDataset;
use crate::writer::{DatasetWriter, Frame, FrameValue};
use crate::{DatasetError, Result};
use std::path::Path;

/// Writes `episodes` — (dataset, position in its `episodes`) — in order as a
/// new dataset at `out`. Every source must have the same features, fps and
/// robot type; `data_file_limit_mb` is the writer's data-file size limit.
pub fn write_episodes(out: &Path, episodes: &[(&LeRobotDataset, usize)], data_file_limit_mb: Option<f64>) -> Result<Info> {
    let Some((first, _)) = episodes.first() else {
        return Err(DatasetError::Frame("merge: no episodes to write".into()));
    };
    let features = first.info.user_features();
    for (ds, _) in episodes {
        if ds.info.user_features() != features || ds.info.fps != first.info.fps || ds.info.robot_type != first.info.robot_type {
            return Err(DatasetError::Format {
                path: ds.root.clone(),
                detail: format!("merge: features, fps or robot type differ from {}", first.root.display()),
            });
        }
    }
    let mut w = DatasetWriter::create(out, first.info.fps, first.info.robot_type.as_deref(), features.clone())?;
    if let Some(mb) = data_file_limit_mb {
        w.set_data_file_limit_mb(mb);
    }
    for &(ds, pos) in episodes {
        let ep = ds.episodes.get(pos).ok_or_else(|| DatasetError::Format {
            path: ds.root.clone(),
            detail: format!("merge: no episode at position {pos} (it has {})", ds.episodes.len()),
        })?;
        for i in ep.from..ep.to {
            let mut frame = Frame::new();
            for (name, f) in &features {
                let missing = || DatasetError::Format { path: ds.root.clone(), detail: format!("frame {i}: no '{name}'") };
                let value = match f.dtype.as_str() {
                    "image" => FrameValue::Png {
                        width: f.shape.get(1).copied().unwrap_or(0),
                        height: f.shape.first().copied().unwrap_or(0),
                        bytes: ds.png(name, i).ok_or_else(missing)?.to_vec(),
                    },
                    "int64" => FrameValue::Int(ds.row(name, i).and_then(|r| r.first()).ok_or_else(missing)?.round() as i64),
                    _ => FrameValue::Floats(ds.row(name, i).ok_or_else(missing)?.to_vec()),
                };
                frame.insert(name.clone(), value);
            }
            w.add_frame(&frame, ds.task_of(i))?;
        }
        w.save_episode()?;
    }
    w.finish()
}
