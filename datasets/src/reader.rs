//! Reader for LeRobotDataset v3.0 and v2.1 directories.
//!
//! Numeric columns are loaded into contiguous `f32` buffers (row-major, one
//! row per frame); images stay PNG bytes until a sample asks for them.

use crate::info::{format_path, Feature, Info, EPISODES_PATH_V30};
use crate::stats::{FeatureStats, STAT_NAMES};
use crate::{DatasetError, Result};
use arrow::array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, LargeBinaryArray, ListArray,
    StringArray, StructArray,
};
use arrow::datatypes::DataType;
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::{ArrowReaderOptions, ParquetRecordBatchReaderBuilder};
use serde_json::Value;
use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Version {
    V30,
    V21,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub episode_index: usize,
    pub length: usize,
    /// Half-open range of global frame `index`.
    pub from: usize,
    pub to: usize,
    pub tasks: Vec<String>,
}

/// A LeRobot dataset loaded for training.
pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: Info,
    pub version: Version,
    pub episodes: Vec<Episode>,
    pub tasks: Vec<String>,
    pub stats: BTreeMap<String, FeatureStats>,
    pub features: Vec<(String, Feature)>,
    numeric: BTreeMap<String, (usize, Vec<f32>)>,
    images: BTreeMap<String, Vec<Vec<u8>>>,
    pub episode_index: Vec<i64>,
    pub frame_index: Vec<i64>,
    pub task_index: Vec<i64>,
    pub timestamp: Vec<f32>,
}

/// Reads every record batch of one parquet file. The Arrow schema a writer may
/// embed in the footer (`ARROW:schema`) is not decoded: the columns' types come
/// from the parquet schema, and a corrupt embedded schema made arrow-ipc panic
/// (`unimpa fuzz --target lerobot`, tests/fuzz.rs). A panic anywhere else in the
/// decoder on a corrupt file is turned into this file's format error as well.
fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| DatasetError::io(path, e))?;
    let decode = move || -> Result<Vec<RecordBatch>> {
        let options = ArrowReaderOptions::new().with_skip_arrow_metadata(true);
        let builder = ParquetRecordBatchReaderBuilder::try_new_with_options(file, options).map_err(|e| DatasetError::Format {
            path: path.to_path_buf(),
            detail: format!("not a readable parquet file: {e}"),
        })?;
        let reader = builder.build().map_err(|e| DatasetError::Format { path: path.to_path_buf(), detail: e.to_string() })?;
        reader
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| DatasetError::Format { path: path.to_path_buf(), detail: format!("corrupt parquet data: {e}") })
    };
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(decode)).unwrap_or_else(|p| {
        let msg = p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned());
        Err(DatasetError::Format {
            path: path.to_path_buf(),
            detail: format!("corrupt parquet file (the decoder failed: {})", msg.unwrap_or_else(|| "panic".into())),
        })
    })
}

fn col<'a>(b: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a ArrayRef> {
    b.column_by_name(name).ok_or_else(|| DatasetError::Format {
        path: path.to_path_buf(),
        detail: format!(
            "missing column '{name}' (has: {})",
            b.schema().fields().iter().map(|f| f.name().as_str()).collect::<Vec<_>>().join(", ")
        ),
    })
}

fn wrong_type(path: &Path, name: &str, want: &str, got: &DataType) -> DatasetError {
    DatasetError::Format { path: path.to_path_buf(), detail: format!("column '{name}': expected {want}, got {got:?}") }
}

fn ints(a: &ArrayRef, name: &str, path: &Path) -> Result<Vec<i64>> {
    let a = a.as_any().downcast_ref::<Int64Array>().ok_or_else(|| wrong_type(path, name, "int64", a.data_type()))?;
    if a.null_count() > 0 {
        return Err(DatasetError::Format {
            path: path.to_path_buf(),
            detail: format!("column '{name}' has {} nulls", a.null_count()),
        });
    }
    Ok(a.values().to_vec())
}

fn floats_into(a: &ArrayRef, name: &str, dim: usize, path: &Path, out: &mut Vec<f32>) -> Result<()> {
    match a.data_type() {
        DataType::Float32 if dim == 1 => {
            let x = a.as_any().downcast_ref::<Float32Array>().ok_or_else(|| wrong_type(path, name, "float32", a.data_type()))?;
            out.extend_from_slice(x.values());
        }
        DataType::Float64 if dim == 1 => {
            let x = a.as_any().downcast_ref::<Float64Array>().ok_or_else(|| wrong_type(path, name, "float64", a.data_type()))?;
            out.extend(x.values().iter().map(|&v| v as f32));
        }
        DataType::FixedSizeList(_, n) if *n as usize == dim => {
            let l = a
                .as_any()
                .downcast_ref::<FixedSizeListArray>()
                .ok_or_else(|| wrong_type(path, name, "fixed_size_list", a.data_type()))?;
            let start = l.offset() * dim;
            let v = l.values();
            let v = v.slice(start, l.len() * dim);
            floats_into(&v, name, 1, path, out)?;
        }
        DataType::List(_) => {
            // Some writers (HF datasets with a Sequence feature) use variable lists.
            let l = a.as_any().downcast_ref::<ListArray>().ok_or_else(|| wrong_type(path, name, "list", a.data_type()))?;
            for i in 0..l.len() {
                let row = l.value(i);
                if row.len() != dim {
                    return Err(DatasetError::Format {
                        path: path.to_path_buf(),
                        detail: format!("column '{name}' row {i}: {} values, the feature has {dim}", row.len()),
                    });
                }
                floats_into(&row, name, 1, path, out)?;
            }
        }
        other => {
            return Err(wrong_type(
                path,
                name,
                &if dim == 1 { "float32".to_string() } else { format!("fixed_size_list<float32>[{dim}]") },
                other,
            ))
        }
    }
    Ok(())
}

fn images_into(a: &ArrayRef, name: &str, path: &Path, out: &mut Vec<Vec<u8>>) -> Result<()> {
    let s = a
        .as_any()
        .downcast_ref::<StructArray>()
        .ok_or_else(|| wrong_type(path, name, "struct<bytes: binary, path: string>", a.data_type()))?;
    let bytes = s.column_by_name("bytes").ok_or_else(|| wrong_type(path, name, "struct<bytes, path>", a.data_type()))?;
    let push = |i: usize, v: Option<&[u8]>, out: &mut Vec<Vec<u8>>| -> Result<()> {
        match v {
            Some(b) if !b.is_empty() => {
                out.push(b.to_vec());
                Ok(())
            }
            _ => Err(DatasetError::Format {
                path: path.to_path_buf(),
                detail: format!("column '{name}' row {i}: no image bytes (images stored by path are not supported)"),
            }),
        }
    };
    if let Some(b) = bytes.as_any().downcast_ref::<BinaryArray>() {
        for i in 0..b.len() {
            push(i, b.is_valid(i).then(|| b.value(i)), out)?;
        }
    } else if let Some(b) = bytes.as_any().downcast_ref::<LargeBinaryArray>() {
        for i in 0..b.len() {
            push(i, b.is_valid(i).then(|| b.value(i)), out)?;
        }
    } else {
        return Err(wrong_type(path, &format!("{name}.bytes"), "binary", bytes.data_type()));
    }
    Ok(())
}

impl LeRobotDataset {
    pub fn open(root: &Path) -> Result<Self> {
        let info = Info::load(root)?;
        let version = match info.codebase_version.as_str() {
            "v3.0" => Version::V30,
            "v2.1" | "v2.0" => Version::V21,
            other => {
                return Err(DatasetError::Format {
                    path: root.join("meta/info.json"),
                    detail: format!("codebase_version {other:?} is not supported (expected v3.0 or v2.1)"),
                })
            }
        };
        let features = info.user_features();
        for (name, f) in &features {
            if f.dtype == "video" {
                return Err(DatasetError::Unsupported(format!(
                    "feature '{name}' is stored as video; decode videos to images first"
                )));
            }
        }
        let (episodes, tasks, stats) = match version {
            Version::V30 => read_meta_v30(root)?,
            Version::V21 => read_meta_v21(root)?,
        };
        let mut ds = Self {
            root: root.to_path_buf(),
            info,
            version,
            episodes,
            tasks,
            stats,
            features,
            numeric: BTreeMap::new(),
            images: BTreeMap::new(),
            episode_index: Vec::new(),
            frame_index: Vec::new(),
            task_index: Vec::new(),
            timestamp: Vec::new(),
        };
        ds.load_data()?;
        Ok(ds)
    }

    fn data_files(&self) -> Result<Vec<PathBuf>> {
        match self.version {
            Version::V30 => {
                let mut files: Vec<PathBuf> = Vec::new();
                let data = self.root.join("data");
                let mut chunks: Vec<_> = std::fs::read_dir(&data)
                    .map_err(|e| DatasetError::io(&data, e))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.is_dir())
                    .collect();
                chunks.sort();
                for c in chunks {
                    let mut fs: Vec<_> = std::fs::read_dir(&c)
                        .map_err(|e| DatasetError::io(&c, e))?
                        .filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|p| p.extension().is_some_and(|x| x == "parquet"))
                        .collect();
                    fs.sort();
                    files.extend(fs);
                }
                Ok(files)
            }
            Version::V21 => Ok(self
                .episodes
                .iter()
                .map(|e| {
                    let chunk = e.episode_index / self.info.chunks_size.max(1);
                    self.root
                        .join(format_path(&self.info.data_path, &[("episode_chunk", chunk), ("episode_index", e.episode_index)]))
                })
                .collect()),
        }
    }

    fn load_data(&mut self) -> Result<()> {
        let files = self.data_files()?;
        if files.is_empty() {
            return Err(DatasetError::Format { path: self.root.join("data"), detail: "no data parquet files".into() });
        }
        let mut numeric: BTreeMap<String, (usize, Vec<f32>)> = BTreeMap::new();
        let mut images: BTreeMap<String, Vec<Vec<u8>>> = BTreeMap::new();
        let mut index = Vec::new();
        for path in &files {
            for b in read_parquet(path)? {
                for (name, f) in &self.features {
                    let a = col(&b, name, path)?;
                    if f.dtype == "image" {
                        images_into(a, name, path, images.entry(name.clone()).or_default())?;
                    } else {
                        let e = numeric.entry(name.clone()).or_insert((f.width(), Vec::new()));
                        if f.dtype == "int64" {
                            e.1.extend(ints(a, name, path)?.into_iter().map(|v| v as f32));
                        } else {
                            floats_into(a, name, f.width(), path, &mut e.1)?;
                        }
                    }
                }
                self.episode_index.extend(ints(col(&b, "episode_index", path)?, "episode_index", path)?);
                self.frame_index.extend(ints(col(&b, "frame_index", path)?, "frame_index", path)?);
                self.task_index.extend(ints(col(&b, "task_index", path)?, "task_index", path)?);
                index.extend(ints(col(&b, "index", path)?, "index", path)?);
                let mut ts = Vec::new();
                floats_into(col(&b, "timestamp", path)?, "timestamp", 1, path, &mut ts)?;
                self.timestamp.extend(ts);
            }
        }
        // Frames must be ordered by global index and agree with the episode table.
        let n = index.len();
        for (i, &g) in index.iter().enumerate() {
            if g != i as i64 {
                return Err(DatasetError::Format {
                    path: self.root.join("data"),
                    detail: format!("frame {i} has index {g}: the data files are not contiguous"),
                });
            }
        }
        if n != self.info.total_frames {
            return Err(DatasetError::Format {
                path: self.root.join("meta/info.json"),
                detail: format!("total_frames is {}, the data has {n} frames", self.info.total_frames),
            });
        }
        for e in &self.episodes {
            if e.to > n || e.from >= e.to || self.episode_index[e.from..e.to].iter().any(|&x| x != e.episode_index as i64) {
                return Err(DatasetError::Format {
                    path: self.root.join("meta/episodes"),
                    detail: format!(
                        "episode {} claims frames {}..{}, which the data does not hold",
                        e.episode_index, e.from, e.to
                    ),
                });
            }
        }
        for (i, &t) in self.task_index.iter().enumerate() {
            if t < 0 || t as usize >= self.tasks.len() {
                return Err(DatasetError::Format {
                    path: self.root.join("meta"),
                    detail: format!("frame {i} has task_index {t}, there are {} tasks", self.tasks.len()),
                });
            }
        }
        self.numeric = numeric;
        self.images = images;
        Ok(())
    }

    pub fn num_frames(&self) -> usize {
        self.episode_index.len()
    }

    /// Positions (into `episodes`) of the first `n` episodes of each task, in dataset order:
    /// the episodes a run with `data.episodes_per_task: n` trains on, and those
    /// `unimpa data subset --episodes-per-task n` writes. An episode counts for its first task.
    pub fn first_episodes_per_task(&self, n: usize) -> Vec<usize> {
        let mut per_task: std::collections::HashMap<&str, usize> = std::collections::HashMap::new();
        let mut kept = Vec::new();
        for (pos, e) in self.episodes.iter().enumerate() {
            let seen = per_task.entry(e.tasks.first().map_or("", String::as_str)).or_default();
            if *seen < n {
                *seen += 1;
                kept.push(pos);
            }
        }
        kept
    }

    /// Row `i` of a numeric feature.
    pub fn row(&self, feature: &str, i: usize) -> Option<&[f32]> {
        let (d, v) = self.numeric.get(feature)?;
        v.get(i * d..(i + 1) * d)
    }

    /// All rows of a numeric feature and its width.
    pub fn column(&self, feature: &str) -> Option<(usize, &[f32])> {
        self.numeric.get(feature).map(|(d, v)| (*d, v.as_slice()))
    }

    pub fn png(&self, feature: &str, i: usize) -> Option<&[u8]> {
        self.images.get(feature)?.get(i).map(|v| v.as_slice())
    }

    /// Decoded RGB8 image of frame `i`.
    pub fn image(&self, feature: &str, i: usize) -> Result<(usize, usize, Vec<u8>)> {
        let png =
            self.png(feature, i).ok_or_else(|| DatasetError::Frame(format!("no image feature '{feature}' at frame {i}")))?;
        unimpa_msg::image::decode_png(png).map_err(|e| DatasetError::Format {
            path: self.root.join("data"),
            detail: format!("feature '{feature}' frame {i}: {e}"),
        })
    }

    pub fn image_features(&self) -> Vec<&str> {
        self.features.iter().filter(|(_, f)| f.dtype == "image").map(|(n, _)| n.as_str()).collect()
    }

    /// Checks that every name in `views` is an image feature; the error names
    /// the config `key` that listed them, the dataset and what it has.
    pub fn require_image_features(&self, views: &[String], key: &str) -> std::result::Result<(), String> {
        match views.iter().find(|v| !self.image_features().contains(&v.as_str())) {
            None => Ok(()),
            Some(v) => Err(format!(
                "{key}: '{v}' is not an image feature of {} (has: {})",
                self.root.display(),
                self.image_features().join(", ")
            )),
        }
    }

    pub fn task_of(&self, i: usize) -> &str {
        self.task_index.get(i).and_then(|&t| self.tasks.get(t as usize)).map(|s| s.as_str()).unwrap_or("")
    }
}

type Meta = (Vec<Episode>, Vec<String>, BTreeMap<String, FeatureStats>);

/// Reads a LeRobot `stats.json` (image stats flattened per channel).
pub fn read_stats_json(path: &Path) -> Result<BTreeMap<String, FeatureStats>> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    let v: Value =
        serde_json::from_str(&text).map_err(|e| DatasetError::Format { path: path.to_path_buf(), detail: e.to_string() })?;
    stats_from_value(&v).map_err(|detail| DatasetError::Format { path: path.to_path_buf(), detail })
}

fn flatten_numbers(v: &Value, out: &mut Vec<f64>) -> std::result::Result<(), String> {
    match v {
        Value::Number(n) => {
            out.push(n.as_f64().ok_or("bad number")?);
            Ok(())
        }
        Value::Array(a) => a.iter().try_for_each(|x| flatten_numbers(x, out)),
        other => Err(format!("expected numbers, got {other}")),
    }
}

fn stats_from_value(v: &Value) -> std::result::Result<BTreeMap<String, FeatureStats>, String> {
    let obj = v.as_object().ok_or("stats must be an object of features")?;
    let mut out = BTreeMap::new();
    for (feat, s) in obj {
        let so = s.as_object().ok_or_else(|| format!("stats of '{feat}' must be an object"))?;
        let mut fs = FeatureStats::default();
        for name in STAT_NAMES {
            if let Some(x) = so.get(name) {
                let mut vals = Vec::new();
                flatten_numbers(x, &mut vals).map_err(|e| format!("stats/{feat}/{name}: {e}"))?;
                if let Some(slot) = fs.get_mut(name) {
                    *slot = vals;
                }
            }
        }
        out.insert(feat.clone(), fs);
    }
    Ok(out)
}

fn read_tasks_v30(path: &Path) -> Result<Vec<String>> {
    let mut pairs: Vec<(i64, String)> = Vec::new();
    for b in read_parquet(path)? {
        let idx = ints(col(&b, "task_index", path)?, "task_index", path)?;
        // The task text is the pandas index column (`__index_level_0__`), or a
        // `task` column in files written without pandas.
        let text =
            b.column_by_name("__index_level_0__").or_else(|| b.column_by_name("task")).ok_or_else(|| DatasetError::Format {
                path: path.to_path_buf(),
                detail: "no task text column ('__index_level_0__' or 'task')".into(),
            })?;
        let s =
            text.as_any().downcast_ref::<StringArray>().ok_or_else(|| wrong_type(path, "task", "string", text.data_type()))?;
        for (i, t) in idx.into_iter().enumerate() {
            pairs.push((t, s.value(i).to_string()));
        }
    }
    pairs.sort();
    for (i, (t, _)) in pairs.iter().enumerate() {
        if *t != i as i64 {
            return Err(DatasetError::Format {
                path: path.to_path_buf(),
                detail: format!("task_index values are not 0..{}", pairs.len()),
            });
        }
    }
    Ok(pairs.into_iter().map(|(_, s)| s).collect())
}

fn read_meta_v30(root: &Path) -> Result<Meta> {
    let tasks = read_tasks_v30(&root.join("meta/tasks.parquet"))?;
    let dir = root.join("meta/episodes");
    let first = root.join(format_path(EPISODES_PATH_V30, &[("chunk_index", 0), ("file_index", 0)]));
    if !first.exists() {
        return Err(DatasetError::Format { path: first, detail: "missing episodes metadata".into() });
    }
    let mut files = Vec::new();
    let mut chunks: Vec<_> =
        std::fs::read_dir(&dir).map_err(|e| DatasetError::io(&dir, e))?.filter_map(|e| e.ok().map(|e| e.path())).collect();
    chunks.sort();
    for c in chunks {
        let mut fs: Vec<_> =
            std::fs::read_dir(&c).map_err(|e| DatasetError::io(&c, e))?.filter_map(|e| e.ok().map(|e| e.path())).collect();
        fs.sort();
        files.extend(fs.into_iter().filter(|p| p.extension().is_some_and(|x| x == "parquet")));
    }
    let mut episodes = Vec::new();
    for path in &files {
        for b in read_parquet(path)? {
            let idx = ints(col(&b, "episode_index", path)?, "episode_index", path)?;
            let len = ints(col(&b, "length", path)?, "length", path)?;
            let from = ints(col(&b, "dataset_from_index", path)?, "dataset_from_index", path)?;
            let to = ints(col(&b, "dataset_to_index", path)?, "dataset_to_index", path)?;
            let t = col(&b, "tasks", path)?;
            let tl =
                t.as_any().downcast_ref::<ListArray>().ok_or_else(|| wrong_type(path, "tasks", "list<string>", t.data_type()))?;
            for i in 0..b.num_rows() {
                let row = tl.value(i);
                let names = row
                    .as_any()
                    .downcast_ref::<StringArray>()
                    .ok_or_else(|| wrong_type(path, "tasks", "list<string>", row.data_type()))?;
                let ep = Episode {
                    episode_index: idx[i] as usize,
                    length: len[i] as usize,
                    from: from[i] as usize,
                    to: to[i] as usize,
                    tasks: names.iter().map(|s| s.unwrap_or_default().to_string()).collect(),
                };
                if ep.to < ep.from || ep.to - ep.from != ep.length {
                    return Err(DatasetError::Format {
                        path: path.clone(),
                        detail: format!(
                            "episode {}: length {} but index range {}..{}",
                            ep.episode_index, ep.length, ep.from, ep.to
                        ),
                    });
                }
                episodes.push(ep);
            }
        }
    }
    episodes.sort_by_key(|e| e.episode_index);
    let stats_path = root.join("meta/stats.json");
    let stats = if stats_path.exists() { read_stats_json(&stats_path)? } else { BTreeMap::new() };
    Ok((episodes, tasks, stats))
}

fn read_jsonl(path: &Path) -> Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| DatasetError::Format { path: path.to_path_buf(), detail: format!("line {}: {e}", i + 1) })
        })
        .collect()
}

fn read_meta_v21(root: &Path) -> Result<Meta> {
    let tpath = root.join("meta/tasks.jsonl");
    let mut tasks: Vec<(i64, String)> = Vec::new();
    for v in read_jsonl(&tpath)? {
        let i = v["task_index"].as_i64();
        let t = v["task"].as_str();
        match (i, t) {
            (Some(i), Some(t)) => tasks.push((i, t.to_string())),
            _ => return Err(DatasetError::Format { path: tpath, detail: format!("expected {{task_index, task}}, got {v}") }),
        }
    }
    tasks.sort();
    let epath = root.join("meta/episodes.jsonl");
    let mut episodes = Vec::new();
    let mut from = 0usize;
    let mut raw = read_jsonl(&epath)?;
    raw.sort_by_key(|v| v["episode_index"].as_i64().unwrap_or(i64::MAX));
    for v in raw {
        let (Some(i), Some(len)) = (v["episode_index"].as_u64(), v["length"].as_u64()) else {
            return Err(DatasetError::Format {
                path: epath,
                detail: format!("expected {{episode_index, tasks, length}}, got {v}"),
            });
        };
        let ts =
            v["tasks"].as_array().map(|a| a.iter().filter_map(|t| t.as_str().map(str::to_string)).collect()).unwrap_or_default();
        episodes.push(Episode { episode_index: i as usize, length: len as usize, from, to: from + len as usize, tasks: ts });
        from += len as usize;
    }
    let stats_path = root.join("meta/stats.json");
    let eps_stats = root.join("meta/episodes_stats.jsonl");
    let stats = if stats_path.exists() {
        read_stats_json(&stats_path)?
    } else if eps_stats.exists() {
        let mut per: BTreeMap<String, Vec<FeatureStats>> = BTreeMap::new();
        for v in read_jsonl(&eps_stats)? {
            let s = stats_from_value(&v["stats"]).map_err(|detail| DatasetError::Format { path: eps_stats.clone(), detail })?;
            for (k, fs) in s {
                per.entry(k).or_default().push(fs);
            }
        }
        per.into_iter().map(|(k, v)| (k, FeatureStats::aggregate(&v))).collect()
    } else {
        BTreeMap::new()
    };
    Ok((episodes, tasks.into_iter().map(|(_, t)| t).collect(), stats))
}
