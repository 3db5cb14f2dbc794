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

/// The committed `checkpoints/vjepa-small`: the HF-format encoder loads, it
/// was pretrained by `configs/train/vjepa-small.yml` to the last step, the
/// loss fell, and its probe beats the random encoder's.
#[test]
fn shipped_vjepa_encoder_loads_and_matches_the_documented_config() {
    let dir = root().join("checkpoints/vjepa-small");
    let documented = vjepa_pretrainer::PretrainConfig::load(&root().join("configs/train/vjepa-small.yml")).unwrap();
    let used = vjepa_pretrainer::PretrainConfig::load(&dir.join(vjepa_pretrainer::files::CONFIG)).unwrap();
    assert_eq!(used, documented, "checkpoints/vjepa-small was not pretrained with configs/train/vjepa-small.yml");
    let model = dir.join(vjepa_pretrainer::files::MODEL_DIR);
    let m = unimpa_model::vjepa_ckpt::load(&model, None, &candle_core::Device::Cpu).unwrap();
    assert_eq!(m.cfg, documented.encoder_config().unwrap());
    assert!(m.unused.is_empty() && m.predictor.is_some());
    let cj: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(model.join("config.json")).unwrap()).unwrap();
    assert_eq!(cj["unimpa_pretrain_step"], documented.train.steps);
    let lines: Vec<vjepa_pretrainer::PretrainMetrics> = std::fs::read_to_string(dir.join(vjepa_pretrainer::files::METRICS))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.last().unwrap().step, documented.train.steps);
    let (first, last) = (lines[0].loss, lines.last().unwrap().loss);
    assert!(last < first / 2.0, "loss {first} -> {last}");
    assert!(lines.iter().all(|m| m.target_std > 0.3 && m.clip_std > 0.05), "the target features collapsed at some step");
    // probe.json is `unimpa vjepa probe --json` on the default dataset.
    let probe: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("probe.json")).unwrap()).unwrap();
    let r2 = |who: &str, p: &str| probe[who][p]["r2"].as_f64().unwrap();
    for p in ["ridge_1x1", "ridge_2x2", "knn5"] {
        assert!(r2("trained", p).is_finite() && r2("random", p).is_finite(), "{p}");
    }
    // The linear probes of the main camera beat the random encoder (the
    // nearest-neighbour probe does not: docs/vjepa.md).
    for p in ["ridge_1x1", "ridge_2x2"] {
        assert!(r2("trained", p) > r2("random", p), "{p}: pretrained {} vs random {}", r2("trained", p), r2("random", p));
    }
    assert!(dir.join(vjepa_pretrainer::files::LOSS_PLOT).exists());
}

/// The committed `checkpoints/memory-small`: stage 1 of `configs/train/memory-small.yml`
/// to the last step, L_bank fell, and its held-out report shows the aligned
/// pair retrieved far above chance and far above the untrained encoders.
#[test]
fn shipped_memory_loads_and_its_report_beats_the_untrained_bank() {
    let dir = root().join("checkpoints/memory-small");
    let documented = memory_trainer::Stage1Config::load(&root().join("configs/train/memory-small.yml")).unwrap();
    let used = memory_trainer::Stage1Config::load(&dir.join(memory_trainer::files::CONFIG)).unwrap();
    assert_eq!(used, documented, "checkpoints/memory-small was not trained with configs/train/memory-small.yml");
    let mem = memory_trainer::LoadedMemory::load(&dir, &candle_core::Device::Cpu).unwrap();
    assert_eq!(mem.step, documented.train.steps);
    assert_eq!(mem.cfg, unimpa_model::memory::MemoryConfig::small());
    let lines: Vec<memory_trainer::Stage1Metrics> = std::fs::read_to_string(dir.join(memory_trainer::files::METRICS))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.last().unwrap().step, mem.step);
    let mean = |x: &[memory_trainer::Stage1Metrics]| x.iter().map(|m| m.loss).sum::<f32>() / x.len() as f32;
    assert!(mean(&lines[lines.len() - 3..]) < 0.5 * mean(&lines[..3]));
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("eval/report.json")).unwrap()).unwrap();
    let top1 =
        |run: &str| r[run]["alignment"]["top1_v2a"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).sum::<f64>() / 2.0;
    let chance = r["trained"]["alignment"]["chance"].as_f64().unwrap();
    assert!(top1("trained") > 50.0 * chance && top1("trained") > 10.0 * top1("untrained"), "{r}");
    for f in ["offset_similarity.png", "values_pca.png", "prototype.png"] {
        assert!(dir.join("eval").join(f).exists(), "{f}");
    }
}

/// The committed `checkpoints/unimpa-small`: stage 2 of `configs/train/unimpa-small.yml`
/// to the last step (World Expert + L_lat + prior-biased source), both loss terms fell.
#[test]
fn shipped_unimpa_checkpoint_loads_and_matches_the_documented_config() {
    let dir = root().join("checkpoints/unimpa-small");
    let run = load_run(&dir, &candle_core::Device::Cpu).unwrap();
    let documented = TrainConfig::from_file(&root().join("configs/train/unimpa-small.yml")).unwrap();
    assert_eq!(run.cfg, documented, "checkpoints/unimpa-small was not trained with configs/train/unimpa-small.yml");
    assert_eq!(run.step, documented.train.steps);
    assert!(run.policy.has_world());
    let lines: Vec<policy_trainer::Metrics> =
        std::fs::read_to_string(dir.join(files::METRICS)).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.last().unwrap().step, run.step);
    let (a0, a1) = (lines[0].l_act.unwrap(), lines.last().unwrap().l_act.unwrap());
    let (l0, l1) = (lines[0].l_lat.unwrap(), lines.last().unwrap().l_lat.unwrap());
    assert!(a1 < a0 / 5.0 && l1 < l0 / 5.0, "L_act {a0} -> {a1}, L_lat {l0} -> {l1}");
    let eval: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("eval.json")).unwrap()).unwrap();
    assert_eq!(eval["episodes"].as_array().unwrap().len(), 50);
}

/// The committed `checkpoints/unimpa-small-pix`: full stage 2 of
/// `configs/train/unimpa-small-pix.yml` (L_act + L_lat + L_pix, prior-biased
/// source) to the last step; every term fell and the gate closed on part of
/// the frames.
#[test]
fn shipped_unimpa_pix_checkpoint_loads_and_matches_the_documented_config() {
    let dir = root().join("checkpoints/unimpa-small-pix");
    let run = load_run(&dir, &candle_core::Device::Cpu).unwrap();
    let documented = TrainConfig::from_file(&root().join("configs/train/unimpa-small-pix.yml")).unwrap();
    assert_eq!(run.cfg, documented, "checkpoints/unimpa-small-pix was not trained with configs/train/unimpa-small-pix.yml");
    assert_eq!(run.step, documented.train.steps);
    assert!(run.policy.has_world() && run.policy.has_pixel());
    let lines: Vec<policy_trainer::Metrics> =
        std::fs::read_to_string(dir.join(files::METRICS)).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let (first, last) = (&lines[0], lines.last().unwrap());
    assert_eq!(last.step, run.step);
    for (name, a, b) in
        [("L_act", first.l_act, last.l_act), ("L_lat", first.l_lat, last.l_lat), ("L_pix", first.l_pix, last.l_pix)]
    {
        let (a, b) = (a.unwrap(), b.unwrap());
        assert!(b < a / 5.0, "{name} {a} -> {b}");
    }
    assert!(first.gate_rate.unwrap() > 0.99 && last.gate_rate.unwrap() < 0.9, "the gate never became selective");
    let eval: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("eval.json")).unwrap()).unwrap();
    assert_eq!(eval["episodes"].as_array().unwrap().len(), 50);
}

/// The committed `checkpoints/small-mw100-priv`: the recipe's config with the overrides the
/// docs state (no shift, 15000 steps, the privileged head on the object's and the goal's
/// positions, snapshots every 5000), at its last step; its privileged head learned to
/// locate them (RMSE under 1 cm at the end, from ~9 cm) while the loss fell.
#[test]
fn shipped_privileged_checkpoint_loads_and_matches_the_documented_command() {
    shipped_head_run("small-mw100-priv", "small-recipe.yml", &["train.snapshot_every=5000"], &BASELINE_HEAD_RECIPE);
}

/// The `--set`s of the baseline's privileged-head recipe (small-recipe.yml): no shift, 15000
/// steps, the head on the object's and the goal's positions.
const BASELINE_HEAD_RECIPE: [&str; 3] = ["data.augment.shift=0", "train.steps=15000", "data.privileged.dims=[4,5,6,36,37,38]"];

/// The `--set`s of UniMPA's head-only recipe (unimpa-small.yml): L_lat, the pixel head and the
/// prior off, EMA, 15000 steps, the same head.
const UNIMPA_HEAD_RECIPE: [&str; 6] = [
    "stage2.prior=null",
    "stage2.lambda_p=0.0",
    "stage2.lambda_lat=0.0",
    "train.ema=0.999",
    "train.steps=15000",
    "data.privileged.dims=[4,5,6,36,37,38]",
];

/// The colour jitter of the documented robustness runs (docs/robustness.md, issue M item 3).
const COLOR_JITTER: &str = "data.augment.color={brightness: 0.4, contrast: 0.3, saturation: 0.3, hue: 0.05, noise: 8}";

/// The instruction augmentation of the documented robustness runs (training paraphrases, word dropout).
const LANGUAGE_AUG: &str = "data.augment.language={paraphrases: configs/train/paraphrases-mt5.yml, p: 0.5, word_dropout: 0.1}";

/// A shipped privileged-head run of `config` trained with `own` (the run's own overrides) and
/// then `recipe`: the documented config, its last step 15000 with the 6-value head, the weight
/// average for inference, and a head and loss that learned. Returns the run's directory and config.
fn shipped_head_run(name: &str, config: &str, own: &[&str], recipe: &[&str]) -> (std::path::PathBuf, TrainConfig) {
    shipped_head_run_falling(name, config, own, recipe, (50.0, 0.01))
}

/// [`shipped_head_run`] whose loss must fall `bounds.0` times (not 50) and whose head's RMSE
/// must end under `bounds.1` m (not 1 cm).
fn shipped_head_run_falling(
    name: &str,
    config: &str,
    own: &[&str],
    recipe: &[&str],
    bounds: (f64, f64),
) -> (std::path::PathBuf, TrainConfig) {
    let dir = root().join("checkpoints").join(name);
    let run = load_run(&dir, &candle_core::Device::Cpu).unwrap();
    // The run's own overrides come after the recipe's, so one may set a longer schedule.
    let sets: Vec<&str> = recipe.iter().chain(own).copied().collect();
    assert_eq!(run.cfg, documented_config(config, &sets), "checkpoints/{name} was not trained with the documented command");
    let steps = run.cfg.train.steps;
    assert_eq!((run.step, run.cfg.model.privileged_dim), (steps, 6));
    assert_eq!(run.weights, dir.join(files::EMA), "inference loads the weight average");
    privileged_run_learned(&dir, steps, bounds);
    (dir, run.cfg)
}

/// The committed `checkpoints/unimpa-mw100-priv`: UniMPA's model (the World Expert's tokens
/// in the joint forward) trained with the action loss and the privileged head only, as the
/// docs state (configs/train/unimpa-small.yml with L_lat, the pixel head and the prior off,
/// EMA, 15000 steps, snapshots every 2500), at its last step; the head learned to locate the
/// targets while the loss fell; it deploys in the unchanged metaworld.yml (trained without a
/// prior, so the denoiser keeps the plain source there).
#[test]
fn shipped_unimpa_privileged_checkpoint_loads_and_matches_the_documented_command() {
    let own = ["train.snapshot_every=2500", "stage2.bank=data/mw100/features/bank-memory-small.umb"];
    let (_, cfg) = shipped_head_run("unimpa-mw100-priv", "unimpa-small.yml", &own, &UNIMPA_HEAD_RECIPE);
    assert!(cfg.model.world.is_some(), "UniMPA's model has a World Expert");
}

/// The committed `checkpoints/unimpa-mw100-dart` (the main job's default before reach-300): the same UniMPA
/// recipe trained on `data/mw100-dart` (DART-style reach demonstrations) by
/// `scripts/train_seeds.sh` (which sets train.seed), with that dataset's stage-1 bank.
#[test]
fn shipped_unimpa_dart_checkpoint_loads_and_matches_the_documented_command() {
    let own = ["train.seed=0", "stage2.bank=data/mw100-dart/features/bank-memory-small.umb"];
    let (dir, cfg) = shipped_head_run("unimpa-mw100-dart", "unimpa-small.yml", &own, &UNIMPA_HEAD_RECIPE);
    assert!(cfg.model.world.is_some(), "UniMPA's model has a World Expert");
    assert_eq!(trained_frames(&dir), Some(34950.0), "not the 34,950 frames of data/mw100-dart");
}

/// The committed `checkpoints/unimpa-mw100-dart-jitter`: `unimpa-mw100-dart`'s recipe with
/// colour jitter in the loader (issue M item 3, the command in docs/robustness.md).
#[test]
fn shipped_unimpa_jitter_checkpoint_loads_and_matches_the_documented_command() {
    let own = ["stage2.bank=data/mw100-dart/features/bank-memory-small.umb", COLOR_JITTER];
    let (dir, cfg) = shipped_head_run("unimpa-mw100-dart-jitter", "unimpa-small.yml", &own, &UNIMPA_HEAD_RECIPE);
    assert!(cfg.model.world.is_some(), "UniMPA's model has a World Expert");
    assert!(cfg.data.augment.color.is_some(), "trained with colour jitter");
    assert_eq!(trained_frames(&dir), Some(34950.0), "not the 34,950 frames of data/mw100-dart");
}

/// The committed `checkpoints/unimpa-mw-reach300-dart` (the main job's default): `unimpa-mw100-dart`'s recipe on
/// `data/mw-reach300-dart` (`data/mw100-dart` merged with 187 more DART reach
/// demonstrations recorded with seed 4, docs/data.md), with that dataset's stage-1 bank.
#[test]
fn shipped_unimpa_reach300_checkpoint_loads_and_matches_the_documented_command() {
    let own = ["train.seed=0", "stage2.bank=data/mw-reach300-dart/features/bank-memory-small.umb"];
    let (dir, cfg) = shipped_head_run("unimpa-mw-reach300-dart", "unimpa-small.yml", &own, &UNIMPA_HEAD_RECIPE);
    assert!(cfg.model.world.is_some(), "UniMPA's model has a World Expert");
    assert_eq!(trained_frames(&dir), Some(49221.0), "not the 49,221 frames of data/mw-reach300-dart");
}

/// The committed `checkpoints/small-mw-reach300-dart` (`BASELINE=1` of the demo): the baseline's recipe of
/// `small-mw100-dart` on the same merged data.
#[test]
fn shipped_baseline_reach300_checkpoint_loads_and_matches_the_documented_command() {
    let (dir, _) = shipped_head_run("small-mw-reach300-dart", "small-recipe.yml", &["train.seed=0"], &BASELINE_HEAD_RECIPE);
    assert_eq!(trained_frames(&dir), Some(49221.0), "not the 49,221 frames of data/mw-reach300-dart");
}

/// The committed `checkpoints/unimpa-mw-reach300-dr` (issue M, docs/robustness.md): `unimpa-mw-reach300-dart`'s
/// recipe with colour jitter in the loader, on `data/mw-reach300-dr` (that data merged with 245
/// domain-randomised demonstrations recorded with seed 5, docs/data.md), with that dataset's bank;
/// and `unimpa-mw-reach300-drl`, the same with the instruction augmentation.
#[test]
fn shipped_unimpa_randomised_checkpoints_load_and_match_the_documented_commands() {
    for (name, language) in [("unimpa-mw-reach300-dr", None), ("unimpa-mw-reach300-drl", Some(LANGUAGE_AUG))] {
        let mut own = vec!["stage2.bank=data/mw-reach300-dr/features/bank-memory-small.umb", COLOR_JITTER];
        own.extend(language);
        // Jittered, randomised frames (moved cameras among them) keep the loss and the head's error
        // higher: loss 3.40 -> 0.113 (30x, not the clean runs' 50x), RMSE 8.8 -> 1.3 cm (not < 1 cm).
        let (dir, cfg) = shipped_head_run_falling(name, "unimpa-small.yml", &own, &UNIMPA_HEAD_RECIPE, (25.0, 0.015));
        assert!(cfg.model.world.is_some(), "{name}: UniMPA's model has a World Expert");
        assert!(cfg.data.augment.color.is_some(), "{name}: trained with colour jitter");
        assert_eq!(cfg.data.augment.language.is_some(), language.is_some(), "{name}: instruction augmentation");
        assert_eq!(trained_frames(&dir), Some(66081.0), "{name}: not the 66,081 frames of data/mw-reach300-dr");
    }
}

/// The committed `checkpoints/unimpa-mw-reach300-drl2` (issue M item 4, docs/robustness.md): the
/// `-drl` recipe on `data/mw-reach300-dr2` (the reach-300 data merged with 493 domain-randomised
/// demonstrations recorded with seed 5, 42% of the episodes randomised), trained for 22000 steps.
#[test]
fn shipped_unimpa_twice_randomised_checkpoint_loads_and_matches_the_documented_command() {
    let own =
        ["stage2.bank=data/mw-reach300-dr2/features/bank-memory-small.umb", "train.steps=22000", COLOR_JITTER, LANGUAGE_AUG];
    let (dir, cfg) =
        shipped_head_run_falling("unimpa-mw-reach300-drl2", "unimpa-small.yml", &own, &UNIMPA_HEAD_RECIPE, (25.0, 0.015));
    assert!(cfg.model.world.is_some() && cfg.data.augment.color.is_some() && cfg.data.augment.language.is_some());
    assert_eq!(trained_frames(&dir), Some(83532.0), "not the 83,532 frames of data/mw-reach300-dr2");
}

/// The committed `checkpoints/small-mw-reach300-dr` and `-drl`: the baseline's recipe of
/// `small-mw-reach300-dart` with the same colour jitter (and instruction augmentation), on the same randomised data.
#[test]
fn shipped_baseline_randomised_checkpoints_load_and_match_the_documented_commands() {
    for (name, language) in [("small-mw-reach300-dr", None), ("small-mw-reach300-drl", Some(LANGUAGE_AUG))] {
        let mut own = vec![COLOR_JITTER];
        own.extend(language);
        // Loss 3.37 -> 0.116 (29x), RMSE 8.8 -> 1.3 cm, for the reason above.
        let (dir, cfg) = shipped_head_run_falling(name, "small-recipe.yml", &own, &BASELINE_HEAD_RECIPE, (25.0, 0.015));
        assert!(cfg.model.world.is_none(), "{name}: the baseline has no World Expert");
        assert!(cfg.data.augment.color.is_some(), "{name}: trained with colour jitter");
        assert_eq!(cfg.data.augment.language.is_some(), language.is_some(), "{name}: instruction augmentation");
        assert_eq!(trained_frames(&dir), Some(66081.0), "{name}: not the 66,081 frames of data/mw-reach300-dr");
    }
}

/// The number of training frames a run's stats.json counted.
fn trained_frames(dir: &std::path::Path) -> Option<f64> {
    let stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("stats.json")).ok()?).ok()?;
    stats["observation.state"]["count"][0].as_f64()
}

/// `configs/train/<file>` with the `--set` overrides a documented command passes.
fn documented_config(file: &str, sets: &[&str]) -> TrainConfig {
    let text = std::fs::read_to_string(root().join("configs/train").join(file)).unwrap();
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    TrainConfig::from_yaml_with_overrides(&text, file, &sets).unwrap()
}

/// A shipped privileged-head run: its metrics end at `steps`, the loss fell `min_fall` times, the
/// head's RMSE fell from over 5 cm to under `max_rmse` m, and each weights file is under 20 MB.
fn privileged_run_learned(dir: &std::path::Path, steps: usize, (min_fall, max_rmse): (f64, f64)) {
    let lines: Vec<policy_trainer::Metrics> =
        std::fs::read_to_string(dir.join(files::METRICS)).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let (first, last) = (&lines[0], lines.last().unwrap());
    assert_eq!(last.step, steps);
    assert!(last.loss < first.loss / min_fall, "loss {} -> {}", first.loss, last.loss);
    let (r0, r1) = (first.priv_rmse.unwrap(), last.priv_rmse.unwrap());
    assert!(r0 > 0.05 && r1 < max_rmse, "privileged RMSE {r0} m -> {r1} m");
    for f in [files::MODEL, files::EMA] {
        let size = std::fs::metadata(dir.join(f)).unwrap().len();
        assert!(size < 20 * 1024 * 1024, "{f}: {size} bytes");
    }
}

/// The committed `checkpoints/small-mw100-dart`: the privileged-head recipe of
/// `small-mw100-priv` (no shift, 15000 steps, the head on the object's and the goal's
/// positions) trained on `data/mw100-dart`, whose reach demonstrations were recorded with
/// DART-style noise on the executed action (`unimpa data generate --action-noise 0.5
/// --action-noise-tasks reach`), by `scripts/train_seeds.sh` (which sets train.seed).
#[test]
fn shipped_dart_checkpoint_loads_and_matches_the_documented_command() {
    let (dir, _) = shipped_head_run("small-mw100-dart", "small-recipe.yml", &["train.seed=0"], &BASELINE_HEAD_RECIPE);
    // Trained on the DART dataset: 496 episodes (reach kept 96 of 100), 34,950 frames.
    assert_eq!(trained_frames(&dir), Some(34950.0), "not the 34,950 frames of data/mw100-dart");
}

/// The preallocated sampler (`denoise_plan`, what the flow-denoiser node runs, with the weights
/// packed once as the node packs them) gives the candle-op sampler's chunks to rounding on the
/// two shipped main-job checkpoints, the UniMPA one with its World Expert's K/V in the cache
/// (its products and softmax sum in another order; the closed-loop check is in
/// docs/benchmarks.md, "Benchmark: cached denoising").
#[test]
fn shipped_policies_sample_the_same_chunks_through_the_preallocated_plan() {
    use candle_core::{Device, Tensor};
    use unimpa_model::denoise_plan::DenoisePlan;
    use unimpa_model::tokenizer::WordHashTokenizer;
    use unimpa_model::{Observation, Rng};
    for name in ["unimpa-mw-reach300-dart", "small-mw-reach300-dart"] {
        let run = load_run(&root().join("checkpoints").join(name), &Device::Cpu).unwrap();
        let (cfg, p) = (&run.cfg.model, &run.policy);
        let mut rng = Rng::new(7);
        let s = cfg.vision.image_size;
        let px: Vec<f32> = rng.normals(cfg.views * 3 * s * s).iter().map(|v| v.clamp(-1.0, 1.0)).collect();
        let t = WordHashTokenizer::new(cfg.text_vocab(), cfg.max_text_tokens).encode("reach the goal");
        let obs = Observation {
            images: Tensor::from_vec(px, (1, cfg.views, 3, s, s), &Device::Cpu).unwrap(),
            text: t.ids,
            text_valid: t.valid,
            state: Tensor::from_vec(rng.normals(cfg.state_dim), (1, cfg.state_dim), &Device::Cpu).unwrap(),
            prior: None,
            privileged: None,
        };
        let cache = p.plan_cache(&obs).unwrap();
        assert!(DenoisePlan::new(p, &cache, &obs.state, None, 1).unwrap().is_some(), "{name}: the plan path applies");
        let layout = unimpa_model::denoise_plan::ExpertLayout::new(p).unwrap().expect("a layout for the plan path");
        for seed in 0..3 {
            let noise =
                Tensor::from_vec(rng.normals(cfg.chunk * cfg.action_dim), (1, cfg.chunk, cfg.action_dim), &Device::Cpu).unwrap();
            let a = p
                .sample_with_layout(Some(&layout), &cache, &obs.state, None, &noise)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let b = p
                .sample_with_prior_ops(&cache, &obs.state, None, &noise)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
            // The chunks are O(1) (normalised actions): 1e-5 is ~100 ulps, far below any action's scale.
            assert!(worst <= 1e-5, "{name}, noise {seed}: max |plan - candle ops| = {worst:e}");
            assert!(a.iter().all(|v| v.is_finite()));
        }
    }
}

/// The committed `checkpoints/small-mw10-dart` and `unimpa-mw10-dart` (issue H's
/// 10-demonstration regime, docs/policy-quality.md): each preset's 100-demonstration recipe on
/// the first 10 demonstrations of each task of `data/mw100-dart`, snapshots every 5000 steps
/// (the validation seed chose the last); the loss and the head fit the 3,563 frames.
#[test]
fn shipped_ten_demonstration_checkpoints_load_and_match_the_documented_commands() {
    let own = ["data.episodes_per_task=10", "train.snapshot_every=5000"];
    let (_, cfg) = shipped_head_run("small-mw10-dart", "small-recipe.yml", &own, &BASELINE_HEAD_RECIPE);
    assert!(cfg.model.world.is_none(), "the baseline has no World Expert");
    let mut own = own.to_vec();
    own.push("stage2.bank=data/mw100-dart/features/bank-memory-small.umb");
    let (_, cfg) = shipped_head_run("unimpa-mw10-dart", "unimpa-small.yml", &own, &UNIMPA_HEAD_RECIPE);
    assert!(cfg.model.world.is_some(), "UniMPA's model has a World Expert");
    assert_eq!(cfg.data.episodes_per_task, Some(10));
}
