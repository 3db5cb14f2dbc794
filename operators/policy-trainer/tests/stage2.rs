//! UniMPA stage 2 on a synthetic dataset with a real V-JEPA feature cache:
//! L_act and L_lat are logged and L_lat falls; the priors file shifts the
//! flow source; misconfigurations are refused with the key or file.

use policy_trainer::{Metrics, Trainer};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use unimpa_datasets::{synthetic, LeRobotDataset};
use unimpa_model::run::TrainConfig;

fn dataset(dir: &Path) -> PathBuf {
    let root = dir.join("ds");
    synthetic::moving_square(&root, 4, 12, 32).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let fx = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/vjepa2/tiny_a_seed1");
    let enc = vjepa_encoder::FrozenEncoder::load(&fx, None, 4).unwrap();
    let views: Vec<String> = synthetic::VIEWS.iter().map(|s| s.to_string()).collect();
    vjepa_encoder::cache::build(&ds, &enc, &fx, &views, 4).unwrap();
    root
}

fn config(stage2: &str, preset: &str) -> anyhow::Result<TrainConfig> {
    let views = synthetic::VIEWS.iter().map(|v| format!("\"{v}\"")).collect::<Vec<_>>().join(", ");
    TrainConfig::from_yaml_str(
        &format!(
            "model: {{preset: {preset}, state_dim: 2, action_dim: 2}}\n\
             data: {{views: [{views}], state: observation.state, action: action}}\n\
             train: {{steps: 40, batch_size: 4, lr: 3.0e-3, log_every: 10, checkpoint_every: 40}}\n{stage2}"
        ),
        "stage2 test",
    )
}

fn lines(dir: &Path) -> Vec<Metrics> {
    std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn stage2_trains_the_latent_head_and_uses_the_priors() {
    let tmp = tempfile::tempdir().unwrap();
    let root = dataset(tmp.path());
    let ds = LeRobotDataset::open(&root).unwrap();
    // A priors file with a fixed pattern per frame (raw units).
    let n = ds.num_frames();
    let prior: Vec<f32> = (0..n * 4 * 2).map(|i| (i % 7) as f32 * 0.1).collect();
    let ppath = tmp.path().join("prior.safetensors");
    let t = candle_core::Tensor::from_vec(prior, (n, 4, 2), &candle_core::Device::Cpu).unwrap();
    unimpa_model::train::save_safetensors(
        &ppath,
        &[("prior".into(), t)],
        HashMap::from([("units".to_string(), "raw".to_string())]),
    )
    .unwrap();

    let with_prior =
        config(&format!("stage2: {{lambda_lat: 1.0, horizon: 2, prior: {}, lambda_p: 1.0}}\n", ppath.display()), "unimpa-tiny")
            .unwrap();
    let a = tmp.path().join("a");
    let m = Trainer::new(with_prior, &ds, &a).unwrap().run(None).unwrap();
    assert_eq!(m.len(), 4);
    let (first, last) = (m[0].l_lat.unwrap(), m[3].l_lat.unwrap());
    assert!(last < 0.8 * first, "L_lat {first} -> {last}");
    assert!(m.iter().all(|x| x.l_act.is_some_and(f64::is_finite)));
    assert_eq!(lines(&a).len(), 4);
    // The same run without priors sees another flow source: other losses from step 1.
    let b = tmp.path().join("b");
    let no_prior = config("stage2: {lambda_lat: 1.0, horizon: 2}\n", "unimpa-tiny").unwrap();
    let mb = Trainer::new(no_prior, &ds, &b).unwrap().run(None).unwrap();
    assert_ne!(mb[0].l_act, m[0].l_act);
    // And the run loads for inference with its World Expert.
    let run = unimpa_model::run::load_run(&a, &candle_core::Device::Cpu).unwrap();
    assert!(run.policy.has_world() && run.cfg.stage2.is_some());
    assert!(!run.policy.reads_prior());
    // "Prior as Condition Only": the same priors enter the action expert, the
    // source stays plain; the run differs from both others, L_lat still
    // falls, and the checkpoint keeps its prior input.
    let c = tmp.path().join("c");
    let cond = config(
        &format!("stage2: {{lambda_lat: 1.0, horizon: 2, prior: {}, prior_use: condition}}\n", ppath.display()),
        "unimpa-tiny, prior_condition: true",
    )
    .unwrap();
    let mc = Trainer::new(cond, &ds, &c).unwrap().run(None).unwrap();
    assert!(mc.iter().all(|x| x.l_act.is_some_and(f64::is_finite)));
    assert!(mc[0].l_act != m[0].l_act && mc[0].l_act != mb[0].l_act);
    assert!(mc[3].l_lat.unwrap() < 0.8 * mc[0].l_lat.unwrap());
    let run = unimpa_model::run::load_run(&c, &candle_core::Device::Cpu).unwrap();
    assert!(run.policy.reads_prior());
}

#[test]
fn misconfigured_stage2_is_refused() {
    let e = config("stage2: {lambda_lat: 1.0}\n", "tiny").unwrap_err().to_string();
    assert!(e.contains("'stage2' needs a model with a World Expert"), "{e}");
    let e = config("stage2: {lambda_lat: -1.0}\n", "unimpa-tiny").unwrap_err().to_string();
    assert!(e.contains("lambda_lat"), "{e}");
    // The prior as a condition needs both the model input and the priors, and vice versa.
    let e = config("stage2: {prior: p.safetensors, prior_use: condition}\n", "unimpa-tiny").unwrap_err().to_string();
    assert!(e.contains("'stage2.prior_use'") && e.contains("'model.prior_condition'"), "{e}");
    let e = config("stage2: {prior_use: condition}\n", "unimpa-tiny, prior_condition: true").unwrap_err().to_string();
    assert!(e.contains("'stage2.prior'"), "{e}");
    let e = config("stage2: {prior: p.safetensors}\n", "unimpa-tiny, prior_condition: true").unwrap_err().to_string();
    assert!(e.contains("'model.prior_condition'") && e.contains("condition"), "{e}");
    let e = config("stage2: {prior_use: sideways}\n", "unimpa-tiny").unwrap_err().to_string();
    assert!(e.contains("sideways") || e.contains("prior_use"), "{e}");
    let tmp = tempfile::tempdir().unwrap();
    let root = dataset(tmp.path());
    let ds = LeRobotDataset::open(&root).unwrap();
    let bad = tmp.path().join("short.safetensors");
    let t = candle_core::Tensor::zeros((3, 4, 2), candle_core::DType::F32, &candle_core::Device::Cpu).unwrap();
    unimpa_model::train::save_safetensors(
        &bad,
        &[("prior".into(), t)],
        HashMap::from([("units".to_string(), "raw".to_string())]),
    )
    .unwrap();
    let cfg = config(&format!("stage2: {{prior: {}}}\n", bad.display()), "unimpa-tiny").unwrap();
    let e = Trainer::new(cfg, &ds, &tmp.path().join("r")).err().unwrap().to_string();
    assert!(e.contains("short.safetensors") && e.contains("48 frames"), "{e}");
}
