//! Writer -> reader round trips, bad files, the v2.1 reader and the sampler.

use arrow::array::{Array, Int64Array, RecordBatch};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use std::path::Path;
use unimpa_datasets::stats::FeatureStats;
use unimpa_datasets::{
    BatchSampler, DatasetWriter, Feature, Frame, FrameValue, LeRobotDataset, NormMode, Normalizer, SamplerConfig, Version,
};

const S: usize = 6;
const VIEWS: [&str; 2] = ["observation.images.main", "observation.images.wrist"];

fn pixel(ep: usize, t: usize, view: usize, i: usize) -> u8 {
    ((ep * 31 + t * 7 + view * 13 + i * 3) % 251) as u8
}

fn state(ep: usize, t: usize) -> Vec<f32> {
    vec![ep as f32, t as f32, 0.5 * t as f32, -1.0]
}

fn action(ep: usize, t: usize) -> Vec<f32> {
    vec![100.0 * ep as f32 + t as f32, 1.0, -1.0, 0.25 * t as f32]
}

fn frame(ep: usize, t: usize, images: bool) -> Frame {
    let mut f = Frame::new();
    if images {
        for (v, key) in VIEWS.iter().enumerate() {
            let data = (0..S * S * 3).map(|i| pixel(ep, t, v, i)).collect();
            f.insert(key.to_string(), FrameValue::Rgb { width: S, height: S, data });
        }
    }
    f.insert("observation.state".into(), FrameValue::Floats(state(ep, t)));
    f.insert("action".into(), FrameValue::Floats(action(ep, t)));
    f
}

/// 3 episodes of lengths 5, 3, 7 with two views and two tasks.
fn write_dataset(root: &Path) -> Vec<usize> {
    let mut features: Vec<(String, Feature)> = VIEWS.iter().map(|v| (v.to_string(), Feature::image(S, S))).collect();
    features.push(("observation.state".to_string(), Feature::vector(4, &[])));
    features.push(("action".to_string(), Feature::vector(4, &["x", "y", "z", "g"])));
    let mut w = DatasetWriter::create(root, 10.0, Some("test"), features).unwrap();
    let lens = vec![5, 3, 7];
    for (ep, &n) in lens.iter().enumerate() {
        for t in 0..n {
            w.add_frame(&frame(ep, t, true), if ep == 1 { "push" } else { "reach" }).unwrap();
        }
        w.save_episode().unwrap();
    }
    // a bad frame is refused whole; an unsaved episode is discarded
    assert!(w.add_frame(&frame(9, 0, false), "x").unwrap_err().to_string().contains("missing feature 'observation.images.main'"));
    let mut f = frame(9, 0, true);
    f.insert("action".into(), FrameValue::Floats(vec![f32::NAN; 4]));
    assert!(w.add_frame(&f, "x").unwrap_err().to_string().contains("feature 'action': non-finite value at 0"));
    w.add_frame(&frame(9, 0, true), "never saved").unwrap();
    w.finish().unwrap();
    lens
}

#[test]
fn round_trip_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let lens = write_dataset(dir.path());
    let ds = LeRobotDataset::open(dir.path()).unwrap();
    assert_eq!(ds.version, Version::V30);
    assert_eq!(ds.info.total_episodes, 3);
    assert_eq!(ds.info.total_frames, 15);
    assert_eq!(ds.tasks, vec!["reach".to_string(), "push".to_string()]);
    let mut g = 0;
    for (ep, &n) in lens.iter().enumerate() {
        let e = &ds.episodes[ep];
        assert_eq!((e.from, e.to, e.length), (g, g + n, n));
        assert_eq!(e.tasks, vec![if ep == 1 { "push" } else { "reach" }.to_string()]);
        for t in 0..n {
            assert_eq!(ds.frame_index[g], t as i64);
            assert_eq!(ds.episode_index[g], ep as i64);
            assert_eq!(ds.row("observation.state", g).unwrap(), &state(ep, t)[..]);
            assert_eq!(ds.row("action", g).unwrap(), &action(ep, t)[..]);
            for (v, key) in VIEWS.iter().enumerate() {
                let (w, h, px) = ds.image(key, g).unwrap();
                assert_eq!((w, h), (S, S));
                assert!(px.iter().enumerate().all(|(i, &p)| p == pixel(ep, t, v, i)), "{key} ep {ep} t {t}");
            }
            assert!((ds.timestamp[g] - t as f32 / 10.0).abs() < 1e-6);
            g += 1;
        }
    }
    // global stats equal the exact stats of all actions
    let all: Vec<f32> = lens.iter().enumerate().flat_map(|(ep, &n)| (0..n).flat_map(move |t| action(ep, t))).collect();
    let exact = FeatureStats::compute(&all, 4);
    let s = &ds.stats["action"];
    assert_eq!(s.count, vec![15.0]);
    for d in 0..4 {
        assert!((s.mean[d] - exact.mean[d]).abs() < 1e-9 && (s.std[d] - exact.std[d]).abs() < 1e-9);
        assert_eq!((s.min[d], s.max[d]), (exact.min[d], exact.max[d]));
    }
    assert_eq!(ds.stats["observation.images.main"].mean.len(), 3);
    assert_eq!(ds.stats["observation.images.main"].count, vec![15.0]);
    // one row group per episode in the data file
    let f = std::fs::File::open(dir.path().join("data/chunk-000/file-000.parquet")).unwrap();
    let b = ParquetRecordBatchReaderBuilder::try_new(f).unwrap();
    assert_eq!(b.metadata().num_row_groups(), 3);
}

#[test]
fn data_files_roll_over_and_still_read_back() {
    let dir = tempfile::tempdir().unwrap();
    let features =
        vec![("observation.state".to_string(), Feature::vector(4, &[])), ("action".to_string(), Feature::vector(4, &[]))];
    let mut w = DatasetWriter::create(dir.path(), 10.0, None, features).unwrap();
    w.set_data_file_limit_mb(0.0); // every episode in a new file
    for ep in 0..3 {
        for t in 0..4 {
            w.add_frame(&frame(ep, t, false), "reach").unwrap();
        }
        w.save_episode().unwrap();
    }
    w.finish().unwrap();
    for i in 0..3 {
        assert!(dir.path().join(format!("data/chunk-000/file-{i:03}.parquet")).exists());
    }
    let ds = LeRobotDataset::open(dir.path()).unwrap();
    assert_eq!(ds.num_frames(), 12);
    assert_eq!(ds.row("action", 9).unwrap(), &action(2, 1)[..]);
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn bad_files_are_refused_with_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good");
    write_dataset(&good);
    let copy = |name: &str| {
        let d = dir.path().join(name);
        copy_dir(&good, &d);
        d
    };
    let err = |d: &Path| LeRobotDataset::open(d).err().expect("must be refused").to_string();
    // truncated data parquet
    let d = copy("trunc");
    let f = d.join("data/chunk-000/file-000.parquet");
    let bytes = std::fs::read(&f).unwrap();
    std::fs::write(&f, &bytes[..bytes.len() / 2]).unwrap();
    let e = err(&d);
    assert!(e.contains("file-000.parquet") && e.contains("not a readable parquet file"), "{e}");
    // missing info.json
    let d = copy("noinfo");
    std::fs::remove_file(d.join("meta/info.json")).unwrap();
    let e = err(&d);
    assert!(e.contains("meta/info.json") && e.contains("is not a LeRobot dataset"), "{e}");
    // missing episodes metadata
    let d = copy("noeps");
    std::fs::remove_dir_all(d.join("meta/episodes")).unwrap();
    assert!(err(&d).contains("missing episodes metadata"));
    // wrong schema: info.json says the state has 5 values
    let d = copy("schema");
    let p = d.join("meta/info.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v["features"]["observation.state"]["shape"] = serde_json::json!([5]);
    std::fs::write(&p, v.to_string()).unwrap();
    let e = err(&d);
    // The column's type comes from the parquet schema (the reader does not decode the
    // embedded Arrow schema, see read_parquet), so the mismatch is found row by row.
    assert!(e.contains("column 'observation.state' row 0: 4 values, the feature has 5"), "{e}");
    // a feature the data does not have
    let d = copy("column");
    v["features"]["observation.state"]["shape"] = serde_json::json!([4]);
    v["features"]["observation.effort"] = serde_json::json!({"dtype": "float32", "shape": [2], "names": null});
    std::fs::write(d.join("meta/info.json"), v.to_string()).unwrap();
    assert!(err(&d).contains("missing column 'observation.effort'"));
    // unsupported version
    let d = copy("version");
    v["features"].as_object_mut().unwrap().remove("observation.effort");
    v["codebase_version"] = serde_json::json!("v1.6");
    std::fs::write(d.join("meta/info.json"), v.to_string()).unwrap();
    assert!(err(&d).contains("codebase_version \"v1.6\" is not supported"));
    // garbage info.json
    let d = copy("garbage");
    std::fs::write(d.join("meta/info.json"), "{\"codebase_version\": 3").unwrap();
    assert!(err(&d).contains("not a LeRobot info.json"));
    // episode table that disagrees with the data
    let d = copy("frames");
    v["codebase_version"] = serde_json::json!("v3.0");
    v["total_frames"] = serde_json::json!(16);
    std::fs::write(d.join("meta/info.json"), v.to_string()).unwrap();
    assert!(err(&d).contains("total_frames is 16, the data has 15 frames"));
    // a writer refuses to overwrite
    let e = DatasetWriter::create(&good, 10.0, None, vec![]).err().unwrap().to_string();
    assert!(e.contains("a dataset already exists here"), "{e}");
}

/// Re-lays a v3.0 dataset out as v2.1 (one parquet per episode, jsonl metadata).
fn to_v21(v3: &Path, v21: &Path) {
    let ds = LeRobotDataset::open(v3).unwrap();
    std::fs::create_dir_all(v21.join("meta")).unwrap();
    std::fs::create_dir_all(v21.join("data/chunk-000")).unwrap();
    let f = std::fs::File::open(v3.join("data/chunk-000/file-000.parquet")).unwrap();
    let batches: Vec<RecordBatch> =
        ParquetRecordBatchReaderBuilder::try_new(f).unwrap().build().unwrap().map(|b| b.unwrap()).collect();
    let all = arrow::compute::concat_batches(&batches[0].schema(), &batches).unwrap();
    for e in &ds.episodes {
        let b = all.slice(e.from, e.length);
        let idx = b.column_by_name("episode_index").unwrap().as_any().downcast_ref::<Int64Array>().unwrap();
        assert!(idx.iter().all(|v| v == Some(e.episode_index as i64)));
        let out = std::fs::File::create(v21.join(format!("data/chunk-000/episode_{:06}.parquet", e.episode_index))).unwrap();
        let mut w = ArrowWriter::try_new(out, b.schema(), None).unwrap();
        w.write(&b).unwrap();
        w.close().unwrap();
    }
    let mut info: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(v3.join("meta/info.json")).unwrap()).unwrap();
    info["codebase_version"] = "v2.1".into();
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet".into();
    info["total_chunks"] = 1.into();
    std::fs::write(v21.join("meta/info.json"), info.to_string()).unwrap();
    let tasks: String =
        ds.tasks.iter().enumerate().map(|(i, t)| format!("{}\n", serde_json::json!({"task_index": i, "task": t}))).collect();
    std::fs::write(v21.join("meta/tasks.jsonl"), tasks).unwrap();
    let eps: String = ds
        .episodes
        .iter()
        .map(|e| format!("{}\n", serde_json::json!({"episode_index": e.episode_index, "tasks": e.tasks, "length": e.length})))
        .collect();
    std::fs::write(v21.join("meta/episodes.jsonl"), eps).unwrap();
    let st: String = ds
        .episodes
        .iter()
        .map(|e| {
            let a: Vec<f32> = (e.from..e.to).flat_map(|g| ds.row("action", g).unwrap().to_vec()).collect();
            let s = FeatureStats::compute(&a, 4);
            format!("{}\n", serde_json::json!({"episode_index": e.episode_index, "stats": {"action": s}}))
        })
        .collect();
    std::fs::write(v21.join("meta/episodes_stats.jsonl"), st).unwrap();
}

#[test]
fn v21_reader_matches_v30() {
    let dir = tempfile::tempdir().unwrap();
    let v3 = dir.path().join("v3");
    let v21 = dir.path().join("v21");
    write_dataset(&v3);
    to_v21(&v3, &v21);
    let a = LeRobotDataset::open(&v3).unwrap();
    let b = LeRobotDataset::open(&v21).unwrap();
    assert_eq!(b.version, Version::V21);
    assert_eq!(a.episodes, b.episodes);
    assert_eq!(a.tasks, b.tasks);
    assert_eq!(a.column("action"), b.column("action"));
    assert_eq!(a.image("observation.images.wrist", 9).unwrap(), b.image("observation.images.wrist", 9).unwrap());
    // stats aggregated from episodes_stats.jsonl
    let (sa, sb) = (&a.stats["action"], &b.stats["action"]);
    for d in 0..4 {
        assert!((sa.mean[d] - sb.mean[d]).abs() < 1e-9 && (sa.std[d] - sb.std[d]).abs() < 1e-9);
    }
}

fn sampler_cfg(batch: usize) -> SamplerConfig {
    SamplerConfig {
        views: vec![],
        state: "observation.state".into(),
        action: "action".into(),
        chunk: 4,
        history: 3,
        future: 2,
        batch_size: batch,
        seed: 7,
        shuffle: true,
        load_images: true,
        episodes_per_task: None,
    }
}

#[test]
fn sampler_builds_chunks_histories_and_futures_with_masks() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let ds = LeRobotDataset::open(dir.path()).unwrap();
    let s = BatchSampler::new(&ds, sampler_cfg(4)).unwrap();
    // episode 1 (frames 5..8, length 3), t = 1 -> global 6
    let x = s.sample(6).unwrap();
    assert_eq!((x.episode, x.t, x.instruction.as_str()), (1, 1, "push"));
    assert_eq!(x.state, state(1, 1));
    // chunk: a_1, a_2, then padding repeats the last action, masked
    let want: Vec<f32> = [1, 2, 2, 2].iter().flat_map(|&t| action(1, t)).collect();
    assert_eq!(x.action_chunk, want);
    assert_eq!(x.chunk_mask, vec![true, true, false, false]);
    // history: [a_{-2}, a_{-1}, a_0] -> two zero pads, then a_0
    let mut hist = vec![0.0; 8];
    hist.extend(action(1, 0));
    assert_eq!(x.history, hist);
    assert_eq!(x.history_mask, vec![false, false, true]);
    // future frame clamped to the episode end, images of both views
    assert_eq!(x.future_t, 2);
    assert_eq!(x.images.len(), 2);
    assert_eq!(x.future_images[1].rgb[5], pixel(1, 2, 1, 5));
    assert_eq!(x.images[0].rgb[0], pixel(1, 1, 0, 0));
    // mid-episode: full history, no padding
    let y = s.sample(12).unwrap(); // episode 2, t = 4
    assert_eq!(y.history_mask, vec![true; 3]);
    assert_eq!(&y.history[..4], &action(2, 1)[..]);
    assert_eq!(y.chunk_mask, vec![true, true, true, false]);
    assert_eq!(y.future_t, 6);
}

#[test]
fn sampler_epochs_cover_every_frame_and_are_reproducible() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let ds = LeRobotDataset::open(dir.path()).unwrap();
    let mut a = BatchSampler::new(&ds, sampler_cfg(5)).unwrap();
    let mut b = BatchSampler::new(&ds, sampler_cfg(5)).unwrap();
    let mut seen = Vec::new();
    for _ in 0..3 {
        let ba = a.next_batch().unwrap();
        assert_eq!(ba, b.next_batch().unwrap());
        seen.extend(ba.iter().map(|s| s.index));
    }
    let shuffled = seen.clone();
    seen.sort();
    assert_eq!(seen, (0..15).collect::<Vec<_>>(), "one epoch visits every frame once");
    assert_ne!(shuffled, seen, "shuffled");
    let mut bad = sampler_cfg(1);
    bad.views = vec!["observation.images.top".into()];
    assert!(BatchSampler::new(&ds, bad)
        .err()
        .unwrap()
        .to_string()
        .contains("view 'observation.images.top' is not an image feature"));
}

#[test]
fn sampler_keeps_the_first_episodes_of_each_task() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path()); // episodes 0 (reach, frames 0..5), 1 (push, 5..8), 2 (reach, 8..15)
    let ds = LeRobotDataset::open(dir.path()).unwrap();
    let mut cfg = sampler_cfg(4);
    cfg.episodes_per_task = Some(1);
    let mut s = BatchSampler::new(&ds, cfg.clone()).unwrap();
    assert_eq!(s.frames(), 8);
    let mut seen: Vec<usize> = (0..4).flat_map(|_| s.next_batch().unwrap()).map(|x| x.index).collect();
    seen.sort();
    seen.dedup();
    assert_eq!(seen, (0..8).collect::<Vec<_>>(), "reach's first episode and push's only one");
    cfg.episodes_per_task = Some(2);
    assert_eq!(BatchSampler::new(&ds, cfg.clone()).unwrap().frames(), 15);
    cfg.episodes_per_task = Some(0);
    assert!(BatchSampler::new(&ds, cfg).err().unwrap().to_string().contains("episodes_per_task must be >= 1"));
}

#[test]
fn normalizer_from_written_stats() {
    let dir = tempfile::tempdir().unwrap();
    write_dataset(dir.path());
    let ds = LeRobotDataset::open(dir.path()).unwrap();
    let n = Normalizer::from_stats("action", &ds.stats["action"], NormMode::MeanStd).unwrap();
    let (_, all) = ds.column("action").unwrap();
    let mut x = all.to_vec();
    n.normalize(&mut x);
    // column 0 has mean 0 and unit std after normalisation
    let col: Vec<f32> = x.chunks(4).map(|r| r[0]).collect();
    let mean = col.iter().sum::<f32>() / col.len() as f32;
    let var = col.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / col.len() as f32;
    assert!(mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-4, "{mean} {var}");
    n.unnormalize(&mut x);
    assert!(x.iter().zip(all).all(|(a, b)| (a - b).abs() < 1e-3));
}

#[test]
fn a_path_that_is_not_a_dataset_says_how_to_make_one() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope");
    let e = LeRobotDataset::open(&missing).err().unwrap().to_string();
    assert!(e.contains("does not exist") && e.contains("unimpa data generate --out"), "{e}");
    let e = LeRobotDataset::open(dir.path()).err().unwrap().to_string();
    assert!(e.contains("is not a LeRobot dataset (it has no meta/info.json)") && e.contains("unimpa data generate"), "{e}");
}
