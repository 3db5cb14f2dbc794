//! V-JEPA pretraining on a synthetic dataset: the loss falls, a resumed run
//! is bit-identical to an uninterrupted one, the exported HF directory loads
//! as the target encoder, and the ridge probe scores what it should.

use candle_core::{Device, Tensor};
use std::path::Path;
use unimpa_datasets::{synthetic, LeRobotDataset};
use vjepa_pretrainer::probe::{ridge_probe, state_probe};
use vjepa_pretrainer::{files, ClipFrames, PretrainConfig, Pretrainer};

fn config(steps: usize) -> PretrainConfig {
    let text = format!(
        "model: {{preset: tiny}}\n\
         data: {{views: [observation.images.main, observation.images.wrist], max_gap: 2}}\n\
         train: {{steps: {steps}, batch: 6, lr: 2.0e-3, warmup: 2, log_every: 4, save_every: 8, seed: 3}}\n"
    );
    let p = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(p.path(), text).unwrap();
    PretrainConfig::load(p.path()).unwrap()
}

fn dataset(root: &Path) -> LeRobotDataset {
    synthetic::moving_square(root, 10, 10, 32).unwrap();
    LeRobotDataset::open(root).unwrap()
}

#[test]
fn loss_falls_and_resume_is_bit_identical() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp.path().join("ds"));
    let cfg = config(24);
    let frames = ClipFrames::build(&ds, &cfg.data.views, 32).unwrap();
    assert_eq!(frames.frames(), 100);

    let a = tmp.path().join("a");
    let mut p = Pretrainer::new(cfg.clone(), &a).unwrap();
    let m = p.run(&frames, None, |_| true).unwrap();
    assert_eq!(m.len(), 6);
    let (first, last) = (m[0].loss, m[m.len() - 1].loss);
    assert!(last < 0.85 * first, "JEPA loss {first} -> {last}");
    assert!(m.iter().all(|x| x.target_std > 0.1), "target features collapsed: {m:?}");

    let b = tmp.path().join("b");
    let mut p1 = Pretrainer::new(cfg.clone(), &b).unwrap();
    p1.run(&frames, Some(12), |_| true).unwrap();
    drop(p1);
    let mut p2 = Pretrainer::new(cfg.clone(), &b).unwrap();
    assert_eq!(p2.step, 12);
    p2.run(&frames, None, |_| true).unwrap();
    let wa = std::fs::read(a.join(files::MODEL_DIR).join("model.safetensors")).unwrap();
    let wb = std::fs::read(b.join(files::MODEL_DIR).join("model.safetensors")).unwrap();
    assert!(wa == wb, "resumed run differs from the uninterrupted one");

    // A different config in the same run directory is refused.
    let e = Pretrainer::new(config(30), &b).err().unwrap().to_string();
    assert!(e.contains("another config"), "{e}");

    // The exported HF directory is the EMA target encoder.
    let loaded = unimpa_model::vjepa_ckpt::load(&a.join(files::MODEL_DIR), None, &Device::Cpu).unwrap();
    assert!(loaded.predictor.is_some());
    let x = Tensor::randn(0f32, 1.0, (2, 1, 3, 32, 32), &Device::Cpu).unwrap();
    let d = unimpa_model::max_abs_diff(&loaded.encoder.forward(&x).unwrap(), &p.target.forward(&x).unwrap()).unwrap();
    assert_eq!(d, 0.0);
    assert!(a.join(files::LOSS_PLOT).exists());
    // The probe runs end to end on the trained encoder (values checked below on known data).
    let r =
        state_probe(&loaded.encoder, &ClipFrames::build(&ds, &cfg.data.views[..1], 32).unwrap(), &ds, 0, 2, "observation.state")
            .unwrap();
    assert!(r.r2.is_finite() && r.test_frames == 20, "{r:?}");
}

#[test]
fn ridge_probe_recovers_a_linear_map_and_not_noise() {
    let mut rng = unimpa_model::Rng::new(5);
    let (n, d, sd) = (400, 12, 2);
    let x: Vec<f32> = rng.normals(n * d);
    let y: Vec<f32> = (0..n).flat_map(|i| [x[i * d] * 2.0 - x[i * d + 3], 0.5 * x[i * d + 7] + 1.0]).collect();
    let split: Vec<u8> = (0..n).map(|i| [0, 0, 0, 1, 2][i % 5]).collect();
    let r = ridge_probe(&x, d, &y, sd, &split).unwrap();
    assert!(r.r2 > 0.99, "{r:?}");
    let noise: Vec<f32> = rng.normals(n * d);
    let r = ridge_probe(&noise, d, &y, sd, &split).unwrap();
    assert!(r.r2 < 0.2, "{r:?}");
    assert_eq!(y.len(), n * sd);
}

#[test]
fn config_errors_name_the_key() {
    let p = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(p.path(), "model: {preset: tiny, hiden_size: 3}\n").unwrap();
    let e = PretrainConfig::load(p.path()).err().unwrap().to_string();
    assert!(e.contains("model.hiden_size"), "{e}");
    std::fs::write(p.path(), "model: {preset: tiny}\ntrain: {stepz: 3}\n").unwrap();
    let e = PretrainConfig::load(p.path()).err().unwrap().to_string();
    assert!(e.contains("stepz"), "{e}");
}
