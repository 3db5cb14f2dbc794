//! `unimpa data merge A B --out C`: every episode of A then of B, frame for frame (the
//! same state, action and PNG bytes), statistics over all of them, the sources recorded;
//! an existing `--out` and sources with other features are refused.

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
