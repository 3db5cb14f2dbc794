//! The committed `checkpoints/small` run: it loads, it was produced by the
//! documented config (`configs/train/small.yml`), and its metrics show the
//! training that made it.

use std::path::PathBuf;
use unimpa_model::run::{files, load_run, TrainConfig};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn shipped_checkpoint_loads_and_matches_the_documented_config() {
    let dir = root().join("checkpoints/small");
    let run = load_run(&dir, &candle_core::Device::Cpu).unwrap();
    let documented = TrainConfig::from_file(&root().join("configs/train/small.yml")).unwrap();
    assert_eq!(run.cfg, documented, "checkpoints/small was not trained with configs/train/small.yml");
    assert_eq!(run.step, documented.train.steps);
    let lines: Vec<policy_trainer::Metrics> =
        std::fs::read_to_string(dir.join(files::METRICS)).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.last().unwrap().step, run.step);
    let (first, last) = (lines[0].loss, lines.last().unwrap().loss);
    assert!(last < first / 5.0, "loss {first} -> {last}");
    assert!(lines.iter().all(|m| m.samples_per_s > 0.0 && m.loss.is_finite()));
    assert!(dir.join(files::LOSS_PLOT).exists() && dir.join(files::STATS).exists());
    let size = std::fs::metadata(dir.join(files::MODEL)).unwrap().len();
    assert!(size < 20 * 1024 * 1024, "{size} bytes");
}
