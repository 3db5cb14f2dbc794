//! LeRobotDataset v3.0 writer: many episodes per data file (a new file past
//! `data_files_size_in_mb`), one row group per episode, PNG-in-parquet images,
//! per-episode and global statistics, `tasks.parquet` with its pandas index.

use crate::info::{format_path, Feature, Info, CODEBASE_VERSION, DATA_PATH_V30, EPISODES_PATH_V30, INDEX_FEATURES};
use crate::stats::{FeatureStats, STAT_NAMES};
use crate::{DatasetError, Result};
use arrow::array::{
    ArrayRef, BinaryBuilder, FixedSizeListBuilder, Float32Array, Float32Builder, Int64Array, ListBuilder, StringArray,
    StringBuilder, StructArray,
};
use arrow::datatypes::{DataType, Field, Fields, Schema};
use arrow::record_batch::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// One value of a frame.
#[derive(Debug, Clone)]
pub enum FrameValue {
    /// RGB8 HWC pixels; encoded to PNG on `add_frame`.
    Rgb {
        width: usize,
        height: usize,
        data: Vec<u8>,
    },
    /// Already-encoded PNG bytes (with their size for checking).
    Png {
        width: usize,
        height: usize,
        bytes: Vec<u8>,
    },
    Floats(Vec<f32>),
    Int(i64),
}

/// A frame: feature name -> value, for every user feature of the dataset.
pub type Frame = BTreeMap<String, FrameValue>;

#[derive(Debug, Clone)]
pub struct EpisodeRecord {
    pub episode_index: usize,
    pub length: usize,
    pub tasks: Vec<String>,
    pub data_chunk: usize,
    pub data_file: usize,
    pub from: usize,
    pub to: usize,
    pub stats: BTreeMap<String, FeatureStats>,
}

enum Column {
    Image(Vec<Vec<u8>>),
    Floats { dim: usize, values: Vec<f32> },
    Ints(Vec<i64>),
}

pub struct DatasetWriter {
    root: PathBuf,
    fps: f64,
    robot_type: Option<String>,
    features: Vec<(String, Feature)>,
    data_file_limit: u64,
    tasks: Vec<String>,
    /// Tasks of saved episodes are `tasks[..saved_tasks]`; later ones belong to the pending episode.
    saved_tasks: usize,
    // current episode
    columns: Vec<Column>,
    image_samples: Vec<Vec<f32>>,
    frame_tasks: Vec<usize>,
    // files
    writer: Option<ArrowWriter<File>>,
    file_index: usize,
    episodes: Vec<EpisodeRecord>,
    global_index: usize,
    schema: Arc<Schema>,
}

fn image_struct_fields() -> Fields {
    Fields::from(vec![Field::new("bytes", DataType::Binary, true), Field::new("path", DataType::Utf8, true)])
}

/// Arrow type of a feature's column, exactly as LeRobot writes it.
pub fn column_type(f: &Feature) -> Result<DataType> {
    Ok(match (f.dtype.as_str(), f.shape.as_slice()) {
        ("image", _) => DataType::Struct(image_struct_fields()),
        ("float32", [1]) => DataType::Float32,
        ("float32", [n]) => DataType::FixedSizeList(Arc::new(Field::new("item", DataType::Float32, true)), *n as i32),
        ("int64", [1]) => DataType::Int64,
        (d, s) => {
            return Err(DatasetError::Unsupported(format!(
                "feature dtype {d} with shape {s:?} (supported: image, float32 [1] or [n], int64 [1])"
            )))
        }
    })
}

impl DatasetWriter {
    /// Creates a new dataset at `root` (which must not hold a dataset yet).
    pub fn create(root: &Path, fps: f64, robot_type: Option<&str>, features: Vec<(String, Feature)>) -> Result<Self> {
        if root.join("meta/info.json").exists() {
            return Err(DatasetError::Format {
                path: root.to_path_buf(),
                detail: "a dataset already exists here (meta/info.json); choose another --out or remove it".into(),
            });
        }
        let mut fields = Vec::new();
        let mut columns = Vec::new();
        for (name, f) in &features {
            if name.contains('/') {
                return Err(DatasetError::Unsupported(format!("feature name {name:?} contains '/'")));
            }
            if INDEX_FEATURES.contains(&name.as_str()) {
                return Err(DatasetError::Unsupported(format!("feature name {name:?} is reserved")));
            }
            fields.push(Field::new(name, column_type(f)?, true));
            columns.push(match f.dtype.as_str() {
                "image" => Column::Image(Vec::new()),
                "int64" => Column::Ints(Vec::new()),
                _ => Column::Floats { dim: f.width(), values: Vec::new() },
            });
        }
        fields.push(Field::new("timestamp", DataType::Float32, true));
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            fields.push(Field::new(k, DataType::Int64, true));
        }
        std::fs::create_dir_all(root.join("meta")).map_err(|e| DatasetError::io(root, e))?;
        let n_images = features.iter().filter(|(_, f)| f.dtype == "image").count();
        Ok(Self {
            root: root.to_path_buf(),
            fps,
            robot_type: robot_type.map(str::to_string),
            features,
            data_file_limit: 100 * 1024 * 1024,
            tasks: Vec::new(),
            saved_tasks: 0,
            columns,
            image_samples: vec![Vec::new(); n_images],
            frame_tasks: Vec::new(),
            writer: None,
            file_index: 0,
            episodes: Vec::new(),
            global_index: 0,
            schema: Arc::new(Schema::new(fields)),
        })
    }

    /// Size past which a new data file is started (LeRobot default 100 MB).
    pub fn set_data_file_limit_mb(&mut self, mb: f64) {
        self.data_file_limit = (mb * 1024.0 * 1024.0) as u64;
    }

    pub fn episodes_saved(&self) -> usize {
        self.episodes.len()
    }

    pub fn frames_buffered(&self) -> usize {
        self.frame_tasks.len()
    }

    fn task_index(&mut self, task: &str) -> usize {
        match self.tasks.iter().position(|t| t == task) {
            Some(i) => i,
            None => {
                self.tasks.push(task.to_string());
                self.tasks.len() - 1
            }
        }
    }

    /// Appends a frame to the current episode. Every feature must be present
    /// with the right size; nothing is buffered if the frame is refused.
    pub fn add_frame(&mut self, frame: &Frame, task: &str) -> Result<()> {
        // Validate everything first so a bad frame leaves no partial state.
        let mut encoded: Vec<Option<Vec<u8>>> = Vec::with_capacity(self.features.len());
        for (name, f) in &self.features {
            let v = frame.get(name).ok_or_else(|| DatasetError::Frame(format!("missing feature '{name}'")))?;
            let want = f.width();
            match (f.dtype.as_str(), v) {
                ("image", FrameValue::Rgb { width, height, data }) => {
                    if [*height, *width, 3] != f.shape[..] || data.len() != width * height * 3 {
                        return Err(DatasetError::Frame(format!(
                            "feature '{name}': expected a {:?} image, got {height}x{width} with {} bytes",
                            f.shape,
                            data.len()
                        )));
                    }
                    encoded.push(Some(unimpa_msg::image::encode_png(*width, *height, data).map_err(DatasetError::Frame)?));
                }
                ("image", FrameValue::Png { width, height, bytes }) => {
                    if [*height, *width, 3] != f.shape[..] {
                        return Err(DatasetError::Frame(format!(
                            "feature '{name}': expected {:?}, got {height}x{width}",
                            f.shape
                        )));
                    }
                    encoded.push(Some(bytes.clone()));
                }
                ("float32", FrameValue::Floats(x)) if x.len() == want => {
                    if let Some(i) = x.iter().position(|v| !v.is_finite()) {
                        return Err(DatasetError::Frame(format!("feature '{name}': non-finite value at {i}")));
                    }
                    encoded.push(None)
                }
                ("int64", FrameValue::Int(_)) => encoded.push(None),
                (d, v) => {
                    return Err(DatasetError::Frame(format!(
                        "feature '{name}' ({d} {:?}) got {}",
                        f.shape,
                        match v {
                            FrameValue::Rgb { .. } | FrameValue::Png { .. } => "an image".to_string(),
                            FrameValue::Floats(x) => format!("{} floats", x.len()),
                            FrameValue::Int(_) => "an integer".to_string(),
                        }
                    )))
                }
            }
        }
        let mut img_i = 0;
        for (((name, f), col), enc) in self.features.iter().zip(&mut self.columns).zip(encoded) {
            let v = &frame[name];
            match (col, v) {
                (Column::Image(bytes), _) => {
                    if let Some(png) = enc {
                        bytes.push(png);
                    }
                    match v {
                        FrameValue::Rgb { data, .. } => sample_pixels(data, &mut self.image_samples[img_i]),
                        FrameValue::Png { bytes: b, .. } => {
                            if let Ok((_, _, rgb)) = unimpa_msg::image::decode_png(b) {
                                sample_pixels(&rgb, &mut self.image_samples[img_i]);
                            }
                        }
                        _ => {}
                    }
                    img_i += 1;
                }
                (Column::Floats { values, .. }, FrameValue::Floats(x)) => values.extend_from_slice(x),
                (Column::Ints(values), FrameValue::Int(x)) => values.push(*x),
                _ => unreachable!("validated above for feature {name} {f:?}"),
            }
        }
        let ti = self.task_index(task);
        self.frame_tasks.push(ti);
        Ok(())
    }

    /// Drops the frames of the current episode (a failed demonstration).
    pub fn clear_episode(&mut self) {
        for c in &mut self.columns {
            match c {
                Column::Image(v) => v.clear(),
                Column::Floats { values, .. } => values.clear(),
                Column::Ints(v) => v.clear(),
            }
        }
        for s in &mut self.image_samples {
            s.clear();
        }
        self.frame_tasks.clear();
        self.tasks.truncate(self.saved_tasks);
    }

    fn data_path(&self, file_index: usize) -> PathBuf {
        self.root.join(format_path(DATA_PATH_V30, &[("chunk_index", file_index / 1000), ("file_index", file_index % 1000)]))
    }

    /// Writes the buffered frames as one episode (one row group). Returns its index.
    pub fn save_episode(&mut self) -> Result<usize> {
        let n = self.frame_tasks.len();
        if n == 0 {
            return Err(DatasetError::Frame("save_episode with no frames".into()));
        }
        let ep = self.episodes.len();
        let from = self.global_index;
        let mut arrays: Vec<ArrayRef> = Vec::new();
        let mut stats = BTreeMap::new();
        let mut img_i = 0;
        for ((name, f), col) in self.features.iter().zip(&self.columns) {
            match col {
                Column::Image(pngs) => {
                    let mut b = BinaryBuilder::new();
                    for p in pngs {
                        b.append_value(p);
                    }
                    let paths: ArrayRef = Arc::new(StringArray::from(vec![None::<&str>; n]));
                    let s = StructArray::new(image_struct_fields(), vec![Arc::new(b.finish()), paths], None);
                    arrays.push(Arc::new(s));
                    // Per-channel stats from sampled pixels; LeRobot counts images, not pixels.
                    let mut st = FeatureStats::compute(&self.image_samples[img_i], 3);
                    st.count = vec![n as f64];
                    stats.insert(name.clone(), st);
                    img_i += 1;
                }
                Column::Floats { dim, values } => {
                    if f.shape == [1] {
                        arrays.push(Arc::new(Float32Array::from(values.clone())));
                    } else {
                        let mut b = FixedSizeListBuilder::new(Float32Builder::new(), *dim as i32);
                        for row in values.chunks_exact(*dim) {
                            b.values().append_slice(row);
                            b.append(true);
                        }
                        arrays.push(Arc::new(b.finish()));
                    }
                    stats.insert(name.clone(), FeatureStats::compute(values, *dim));
                }
                Column::Ints(values) => {
                    arrays.push(Arc::new(Int64Array::from(values.clone())));
                    let f: Vec<f32> = values.iter().map(|&v| v as f32).collect();
                    stats.insert(name.clone(), FeatureStats::compute(&f, 1));
                }
            }
        }
        let timestamps: Vec<f32> = (0..n).map(|i| (i as f64 / self.fps) as f32).collect();
        let frame_index: Vec<i64> = (0..n as i64).collect();
        let index: Vec<i64> = (from as i64..(from + n) as i64).collect();
        let task_index: Vec<i64> = self.frame_tasks.iter().map(|&t| t as i64).collect();
        let as_f = |v: &[i64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
        stats.insert("timestamp".into(), FeatureStats::compute(&timestamps, 1));
        stats.insert("frame_index".into(), FeatureStats::compute(&as_f(&frame_index), 1));
        stats.insert("episode_index".into(), FeatureStats::compute(&vec![ep as f32; n], 1));
        stats.insert("index".into(), FeatureStats::compute(&as_f(&index), 1));
        stats.insert("task_index".into(), FeatureStats::compute(&as_f(&task_index), 1));
        arrays.push(Arc::new(Float32Array::from(timestamps)));
        arrays.push(Arc::new(Int64Array::from(frame_index)));
        arrays.push(Arc::new(Int64Array::from(vec![ep as i64; n])));
        arrays.push(Arc::new(Int64Array::from(index)));
        arrays.push(Arc::new(Int64Array::from(task_index)));
        let batch = RecordBatch::try_new(self.schema.clone(), arrays).map_err(|e| DatasetError::Arrow(e.to_string()))?;

        // Roll over to a new file when the current one is past the limit.
        if let Some(w) = &self.writer {
            if w.bytes_written() as u64 >= self.data_file_limit {
                self.close_data_file()?;
                self.file_index += 1;
            }
        }
        if self.writer.is_none() {
            let path = self.data_path(self.file_index);
            if let Some(dir) = path.parent() {
                std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
            }
            let file = File::create(&path).map_err(|e| DatasetError::io(&path, e))?;
            let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
            self.writer = Some(
                ArrowWriter::try_new(file, self.schema.clone(), Some(props)).map_err(|e| DatasetError::Parquet(e.to_string()))?,
            );
        }
        let w = self.writer.as_mut().ok_or_else(|| DatasetError::Frame("no data file".into()))?;
        w.write(&batch).map_err(|e| DatasetError::Parquet(e.to_string()))?;
        w.flush().map_err(|e| DatasetError::Parquet(e.to_string()))?;

        let mut tasks: Vec<String> = Vec::new();
        for &t in &self.frame_tasks {
            if !tasks.contains(&self.tasks[t]) {
                tasks.push(self.tasks[t].clone());
            }
        }
        self.episodes.push(EpisodeRecord {
            episode_index: ep,
            length: n,
            tasks,
            data_chunk: self.file_index / 1000,
            data_file: self.file_index % 1000,
            from,
            to: from + n,
            stats,
        });
        self.global_index += n;
        self.saved_tasks = self.tasks.len();
        self.clear_episode();
        Ok(ep)
    }

    fn close_data_file(&mut self) -> Result<()> {
        if let Some(w) = self.writer.take() {
            w.close().map_err(|e| DatasetError::Parquet(e.to_string()))?;
        }
        Ok(())
    }

    /// Writes the metadata files and closes the data file. A pending
    /// (unsaved) episode is discarded.
    pub fn finish(mut self) -> Result<Info> {
        self.clear_episode();
        self.close_data_file()?;
        let meta = self.root.join("meta");
        write_tasks(&meta.join("tasks.parquet"), &self.tasks)?;
        let ep_path = self.root.join(format_path(EPISODES_PATH_V30, &[("chunk_index", 0), ("file_index", 0)]));
        write_episodes(&ep_path, &self.episodes, &self.all_feature_names())?;

        // Global stats: aggregated from the episodes.
        let mut global = serde_json::Map::new();
        for name in self.all_feature_names() {
            let parts: Vec<FeatureStats> = self.episodes.iter().filter_map(|e| e.stats.get(&name).cloned()).collect();
            let agg = FeatureStats::aggregate(&parts);
            let is_image = self.features.iter().any(|(n, f)| n == &name && f.dtype == "image");
            global.insert(name, stats_json(&agg, is_image));
        }
        write_json(&meta.join("stats.json"), &Value::Object(global))?;

        let mut features = serde_json::Map::new();
        for (name, f) in &self.features {
            features.insert(name.clone(), serde_json::to_value(f).map_err(|e| DatasetError::Frame(e.to_string()))?);
        }
        features.insert("timestamp".into(), json!({"dtype": "float32", "shape": [1], "names": null}));
        for k in ["frame_index", "episode_index", "index", "task_index"] {
            features.insert(k.into(), json!({"dtype": "int64", "shape": [1], "names": null}));
        }
        let mut splits = serde_json::Map::new();
        splits.insert("train".into(), json!(format!("0:{}", self.episodes.len())));
        let info = Info {
            codebase_version: CODEBASE_VERSION.into(),
            robot_type: self.robot_type.clone(),
            total_episodes: self.episodes.len(),
            total_frames: self.global_index,
            total_tasks: self.tasks.len(),
            chunks_size: 1000,
            data_files_size_in_mb: Some((self.data_file_limit as f64 / (1024.0 * 1024.0)).round()),
            video_files_size_in_mb: Some(200.0),
            fps: self.fps,
            splits,
            data_path: DATA_PATH_V30.into(),
            video_path: None,
            features,
            total_chunks: None,
            total_videos: None,
        };
        let mut v = serde_json::to_value(&info).map_err(|e| DatasetError::Frame(e.to_string()))?;
        // LeRobot writes integral fps as an integer.
        if info.fps.fract() == 0.0 {
            v["fps"] = json!(info.fps as i64);
        }
        write_json(&meta.join("info.json"), &v)?;
        Ok(info)
    }

    fn all_feature_names(&self) -> Vec<String> {
        self.features.iter().map(|(n, _)| n.clone()).chain(INDEX_FEATURES.iter().map(|s| s.to_string())).collect()
    }
}

/// Every 7th pixel, scaled to [0, 1], for per-channel image statistics.
fn sample_pixels(rgb: &[u8], out: &mut Vec<f32>) {
    for px in rgb.chunks_exact(3).step_by(7) {
        out.extend(px.iter().map(|&c| c as f32 / 255.0));
    }
}

/// Stats as `stats.json` holds them: images per channel with shape [3, 1, 1].
pub fn stats_json(s: &FeatureStats, is_image: bool) -> Value {
    let mut m = serde_json::Map::new();
    for name in STAT_NAMES {
        let v = s.get(name);
        let val = if is_image && name != "count" { json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>()) } else { json!(v) };
        m.insert(name.to_string(), val);
    }
    Value::Object(m)
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v).map_err(|e| DatasetError::Frame(e.to_string()))?;
    std::fs::write(path, text + "\n").map_err(|e| DatasetError::io(path, e))
}

fn write_parquet(path: &Path, batch: &RecordBatch) -> Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
    }
    let file = File::create(path).map_err(|e| DatasetError::io(path, e))?;
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(|e| DatasetError::Parquet(e.to_string()))?;
    w.write(batch).map_err(|e| DatasetError::Parquet(e.to_string()))?;
    w.close().map_err(|e| DatasetError::Parquet(e.to_string()))?;
    Ok(())
}

/// `meta/tasks.parquet`: `task_index` + the task text as pandas index column.
fn write_tasks(path: &Path, tasks: &[String]) -> Result<()> {
    let pandas = json!({
        "index_columns": ["__index_level_0__"],
        "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "unimpa-datasets", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.3"
    });
    let schema = Schema::new_with_metadata(
        vec![Field::new("task_index", DataType::Int64, true), Field::new("__index_level_0__", DataType::Utf8, true)],
        HashMap::from([("pandas".to_string(), pandas.to_string())]),
    );
    let batch = RecordBatch::try_new(
        Arc::new(schema),
        vec![
            Arc::new(Int64Array::from((0..tasks.len() as i64).collect::<Vec<_>>())),
            Arc::new(StringArray::from(tasks.to_vec())),
        ],
    )
    .map_err(|e| DatasetError::Arrow(e.to_string()))?;
    write_parquet(path, &batch)
}

fn write_episodes(path: &Path, eps: &[EpisodeRecord], stat_features: &[String]) -> Result<()> {
    let mut fields = vec![
        Field::new("episode_index", DataType::Int64, true),
        Field::new("tasks", DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))), true),
        Field::new("length", DataType::Int64, true),
        Field::new("data/chunk_index", DataType::Int64, true),
        Field::new("data/file_index", DataType::Int64, true),
        Field::new("dataset_from_index", DataType::Int64, true),
        Field::new("dataset_to_index", DataType::Int64, true),
    ];
    let ints = |f: &dyn Fn(&EpisodeRecord) -> usize| -> ArrayRef {
        Arc::new(Int64Array::from(eps.iter().map(|e| f(e) as i64).collect::<Vec<_>>()))
    };
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for e in eps {
        for t in &e.tasks {
            tasks.values().append_value(t);
        }
        tasks.append(true);
    }
    let mut arrays: Vec<ArrayRef> = vec![
        ints(&|e| e.episode_index),
        Arc::new(tasks.finish()),
        ints(&|e| e.length),
        ints(&|e| e.data_chunk),
        ints(&|e| e.data_file),
        ints(&|e| e.from),
        ints(&|e| e.to),
    ];
    for feat in stat_features {
        for stat in STAT_NAMES {
            fields.push(Field::new(
                format!("stats/{feat}/{stat}"),
                DataType::List(Arc::new(Field::new("item", DataType::Float64, true))),
                true,
            ));
            let mut b = ListBuilder::new(arrow::array::Float64Builder::new());
            for e in eps {
                if let Some(s) = e.stats.get(feat) {
                    b.values().append_slice(s.get(stat));
                }
                b.append(true);
            }
            arrays.push(Arc::new(b.finish()));
        }
    }
    fields.push(Field::new("meta/episodes/chunk_index", DataType::Int64, true));
    fields.push(Field::new("meta/episodes/file_index", DataType::Int64, true));
    arrays.push(ints(&|_| 0));
    arrays.push(ints(&|_| 0));
    let batch = RecordBatch::try_new(Arc::new(Schema::new(fields)), arrays).map_err(|e| DatasetError::Arrow(e.to_string()))?;
    write_parquet(path, &batch)
}
