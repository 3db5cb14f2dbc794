//! `unimpa data merge A B --out C`: every episode of A then of B, frame for frame (the
//! same state, action and PNG bytes), statistics over all of them, the sources recorded;
//! an existing `--out` and sources with other features are refused. `unimpa data subset`
//! keeps the first episodes of each task.

use std::path::Path;
use std::process::Command;
use unimpa_datasets::synthetic::moving_square;
use unimpa_datasets::LeRobotDataset;

fn merge(args: &[&Path], out: &Path) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_unimpa"));
    c.args(["data", "merge"]).args(args).arg("--out").arg(out).env("RUST_BACKTRACE", "0");
    c.output().unwrap()
}

#[test]
fn merge_appends_every_episode_frame_for_frame() {
    let d = tempfile::tempdir().unwrap();
    let (a, b, c) = (d.path().join("a"), d.path().join("b"), d.path().join("c"));
    moving_square(&a, 2, 5, 16).unwrap();
    moving_square(&b, 3, 4, 16).unwrap();
    let out = merge(&[&a, &b], &c);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (da, db, dc) = (LeRobotDataset::open(&a).unwrap(), LeRobotDataset::open(&b).unwrap(), LeRobotDataset::open(&c).unwrap());
    assert_eq!(dc.episodes.len(), 5);
    assert_eq!(dc.num_frames(), 2 * 5 + 3 * 4);
    // Episode k of the merge is A's k (k < 2), then B's k - 2: the same frames.
    let sources = (0..2).map(|k| (&da, k)).chain((0..3).map(|k| (&db, k)));
    for (k, (src, pos)) in sources.enumerate() {
        let (e, s) = (&dc.episodes[k], &src.episodes[pos]);
        assert_eq!((e.episode_index, e.length, &e.tasks), (k, s.length, &s.tasks));
        for t in 0..e.length {
            let (i, j) = (e.from + t, s.from + t);
            for f in ["observation.state", "action"] {
                assert_eq!(dc.row(f, i), src.row(f, j), "episode {k} frame {t} {f}");
            }
            for v in dc.image_features() {
                assert_eq!(dc.png(v, i), src.png(v, j), "episode {k} frame {t} {v}");
            }
        }
    }
    // The statistics are those of all 22 frames.
    let (dim, states) = dc.column("observation.state").unwrap();
    for k in 0..dim {
        let vals: Vec<f64> = states.iter().skip(k).step_by(dim).map(|&x| f64::from(x)).collect();
        let mean = vals.iter().sum::<f64>() / vals.len() as f64;
        let got = dc.stats["observation.state"].get("mean")[k];
        assert!((got - mean).abs() < 1e-6, "mean[{k}] {got} vs {mean}");
    }
    let from: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(c.join("merged_from.json")).unwrap()).unwrap();
    let ranges: Vec<_> = from["sources"].as_array().unwrap().iter().map(|s| s["episode_index"].clone()).collect();
    assert_eq!(ranges, vec![serde_json::json!([0, 2]), serde_json::json!([2, 5])]);

    // Refused: an existing --out, and a source whose images have another size.
    let err = String::from_utf8_lossy(&merge(&[&a, &b], &c).stderr).to_string();
    assert!(err.contains("exists"), "{err}");
    let small = d.path().join("small");
    moving_square(&small, 1, 3, 8).unwrap();
    let out = merge(&[&a, &small], &d.path().join("bad"));
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("features, fps or robot type differ"), "{err}");
}

/// The sources' V-JEPA feature caches come along: the merge's cache opens without
/// encoding anything and holds every source frame's features. With one source
/// uncached, the carried episodes are linked but no `meta.json` is written, and
/// `vjepa cache` on the merge encodes only the rest (the carried files untouched).
#[test]
fn merge_carries_the_feature_caches_over() {
    use vjepa_encoder::cache::{build, cache_dir, model_id, FeatureCache};
    use vjepa_encoder::FrozenEncoder;
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/vjepa2/tiny_a_seed1");
    let d = tempfile::tempdir().unwrap();
    let (a, b) = (d.path().join("a"), d.path().join("b"));
    moving_square(&a, 2, 5, 24).unwrap();
    moving_square(&b, 3, 4, 24).unwrap();
    let (da, db) = (LeRobotDataset::open(&a).unwrap(), LeRobotDataset::open(&b).unwrap());
    let enc = FrozenEncoder::load(&fixture, None, 4).unwrap();
    let views: Vec<String> = da.image_features().iter().map(|s| s.to_string()).collect();
    let (ca, cb) = (build(&da, &enc, &fixture, &views, 2).unwrap(), build(&db, &enc, &fixture, &views, 2).unwrap());
    let (fa, fb) = (FeatureCache::open(&ca).unwrap(), FeatureCache::open(&cb).unwrap());

    let c = d.path().join("c");
    let out = merge(&[&a, &b], &c);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("5 of 5 episodes carried over"));
    let id = model_id(&fixture, enc.config(), 4).unwrap();
    let fc = FeatureCache::open(&cache_dir(&c, &id)).unwrap();
    assert_eq!((fc.meta.frames, fc.meta.episodes), (22, 5));
    for i in 0..22 {
        let want = if i < 10 { fa.frame(i) } else { fb.frame(i - 10) };
        assert_eq!(fc.frame(i), want, "frame {i}");
    }

    // B without its cache: A's episodes come along, the rest is encoded on the merge.
    std::fs::remove_dir_all(a.join("features")).unwrap();
    let c2 = d.path().join("c2");
    let out = merge(&[&b, &a], &c2);
    assert!(String::from_utf8_lossy(&out.stdout).contains("3 of 5 episodes carried over"));
    let dir = cache_dir(&c2, &id);
    let e = FeatureCache::open(&dir).err().unwrap().to_string();
    assert!(e.contains("meta.json"), "{e}");
    let first = dir.join("episode_000000.safetensors");
    let t0 = std::fs::metadata(&first).unwrap().modified().unwrap();
    let dc2 = LeRobotDataset::open(&c2).unwrap();
    build(&dc2, &enc, &fixture, &views, 2).unwrap();
    assert_eq!(std::fs::metadata(&first).unwrap().modified().unwrap(), t0, "a carried episode was encoded again");
    let f2 = FeatureCache::open(&dir).unwrap();
    for i in 0..22 {
        let j = if i < 12 { i + 10 } else { i - 12 };
        let diff = f2.frame(i).unwrap().iter().zip(fc.frame(j).unwrap()).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(diff < 1e-5, "frame {i}: {diff}");
    }
}

/// `unimpa data subset SRC --episodes-per-task N --out DST`: the first N episodes of each
/// task in dataset order (the sampler's `data.episodes_per_task` choice), frame for frame,
/// with statistics over those frames only, and the source indices in `subset_of.json`.
#[test]
fn subset_keeps_the_first_episodes_of_each_task_with_their_own_statistics() {
    use unimpa_datasets::{DatasetWriter, Feature, Frame, FrameValue};
    let d = tempfile::tempdir().unwrap();
    let src = d.path().join("src");
    let features =
        vec![("observation.state".to_string(), Feature::vector(1, &["x"])), ("action".to_string(), Feature::vector(1, &["dx"]))];
    // Tasks a, a, a, b, b, b, b; episode e's states are 10 e + t, so every frame is traceable.
    let tasks = ["a", "a", "a", "b", "b", "b", "b"];
    let mut w = DatasetWriter::create(&src, 10.0, Some("synthetic"), features).unwrap();
    for (e, task) in tasks.iter().enumerate() {
        for t in 0..3 + e % 2 {
            let mut f = Frame::new();
            f.insert("observation.state".into(), FrameValue::Floats(vec![(10 * e + t) as f32]));
            f.insert("action".into(), FrameValue::Floats(vec![1.0]));
            w.add_frame(&f, task).unwrap();
        }
        w.save_episode().unwrap();
    }
    w.finish().unwrap();
    let ds = LeRobotDataset::open(&src).unwrap();
    assert_eq!(ds.first_episodes_per_task(2), vec![0, 1, 3, 4]);
    assert_eq!(ds.first_episodes_per_task(9), (0..7).collect::<Vec<_>>());

    let run = |n: &str, out: &Path| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_unimpa"));
        c.args(["data", "subset"]).arg(&src).args(["--episodes-per-task", n, "--out"]).arg(out).env("RUST_BACKTRACE", "0");
        c.output().unwrap()
    };
    let dst = d.path().join("dst");
    let out = run("2", &dst);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let sub = LeRobotDataset::open(&dst).unwrap();
    let want = [0usize, 1, 3, 4];
    assert_eq!(sub.episodes.len(), 4);
    let mut states = Vec::new();
    for (k, &e) in want.iter().enumerate() {
        let (got, s) = (&sub.episodes[k], &ds.episodes[e]);
        assert_eq!((got.episode_index, got.length, &got.tasks), (k, s.length, &s.tasks));
        for t in 0..got.length {
            assert_eq!(sub.row("observation.state", got.from + t), Some(&[(10 * e + t) as f32][..]), "episode {k} frame {t}");
            states.push((10 * e + t) as f64);
        }
    }
    // Statistics over the 14 kept frames, not the source's 25.
    let mean = states.iter().sum::<f64>() / states.len() as f64;
    let got = sub.stats["observation.state"].get("mean")[0];
    assert!((got - mean).abs() < 1e-6, "mean {got} vs {mean}");
    assert!((ds.stats["observation.state"].get("mean")[0] - mean).abs() > 1.0);
    let of: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dst.join("subset_of.json")).unwrap()).unwrap();
    assert_eq!(of["source_episode_index"], serde_json::json!([0, 1, 3, 4]));
    assert_eq!(of["episodes_per_task"], 2);

    // Refused: an existing --out and zero episodes.
    let err = String::from_utf8_lossy(&run("2", &dst).stderr).to_string();
    assert!(err.contains("exists"), "{err}");
    let err = String::from_utf8_lossy(&run("0", &d.path().join("none")).stderr).to_string();
    assert!(err.contains("at least 1"), "{err}");
}
