//! The training recipe's parts at tiny size: the exponential moving average of
//! the weights (checked against the average computed by hand, saved, resumed
//! bit-identically, and what inference loads), the random-shift augmentation
//! (the batch holds each view shifted by its drawn offset), the instruction
//! paraphrases (the batch's text, saved with the run), training on the
//! first N episodes per task, and `--set` overrides of a config.

use policy_trainer::{BatchSource, Trainer};
use std::collections::HashMap;
use unimpa_datasets::{synthetic, LeRobotDataset};
use unimpa_model::augment::{shift_rgb8, AugmentConfig};
use unimpa_model::run::{files, TrainConfig};

fn config_text(extra_data: &str, extra_train: &str) -> String {
    let views = synthetic::VIEWS.iter().map(|v| format!("\"{v}\"")).collect::<Vec<_>>().join(", ");
    format!(
        "model: {{preset: tiny, state_dim: 2, action_dim: 2}}\n\
         data: {{views: [{views}], state: observation.state, action: action{extra_data}}}\n\
         train: {{steps: 10, batch_size: 4, lr: 3.0e-3, warmup: 0, log_every: 5, checkpoint_every: 5{extra_train}}}\n"
    )
}

fn config(extra_data: &str, extra_train: &str) -> TrainConfig {
    TrainConfig::from_yaml_str(&config_text(extra_data, extra_train), "recipe test").unwrap()
}

/// A synthetic dataset of `episodes` episodes of 10 frames at 32 px (in `tmp`, kept alive by it).
fn dataset(tmp: &tempfile::TempDir, episodes: usize) -> LeRobotDataset {
    let root = tmp.path().join("ds");
    synthetic::moving_square(&root, episodes, 10, 32).unwrap();
    LeRobotDataset::open(&root).unwrap()
}

fn to_map(w: Vec<(String, candle_core::Tensor)>) -> HashMap<String, Vec<f32>> {
    w.into_iter().map(|(n, t)| (n, t.flatten_all().unwrap().to_vec1::<f32>().unwrap())).collect()
}

#[test]
fn ema_is_the_warmed_up_moving_average_and_is_what_inference_loads() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp, 3);
    let decay = 0.8;
    let cfg = config("", &format!(", ema: {decay}"));
    let run = tmp.path().join("run");
    let mut t = Trainer::new(cfg.clone(), &ds, &run).unwrap();
    // The average by hand, in f64: w_bar_0 = w_0, then w_bar = d_t w_bar + (1 - d_t) w with
    // d_t = min(decay, (1 + t) / (10 + t)).
    let mut expect: HashMap<String, Vec<f64>> =
        to_map(t.learner.weights()).into_iter().map(|(n, v)| (n, v.into_iter().map(f64::from).collect())).collect();
    for step in 0..10 {
        let raw = t.source.next_batch().unwrap();
        t.learner.train_step(&raw).unwrap();
        let d = f64::min(decay, (1.0 + step as f64) / (10.0 + step as f64));
        for (n, w) in to_map(t.learner.weights()) {
            let e = expect.get_mut(&n).unwrap();
            e.iter_mut().zip(w).for_each(|(a, w)| *a = d * *a + (1.0 - d) * f64::from(w));
        }
    }
    let ema = to_map(t.learner.ema.as_ref().unwrap().weights());
    let raw = to_map(t.learner.weights());
    let mut moved = 0.0f64;
    for (n, e) in &expect {
        for ((a, b), w) in e.iter().zip(&ema[n]).zip(&raw[n]) {
            assert!((a - f64::from(*b)).abs() < 1e-5, "{n}: average {b}, by hand {a}");
            moved = moved.max((f64::from(*b) - f64::from(*w)).abs());
        }
    }
    assert!(moved > 1e-4, "the average should lag the trained weights (max diff {moved})");
    t.learner.save_checkpoint(0).unwrap();
    // The file holds the average, and inference loads that file.
    let (saved, _) = unimpa_model::train::load_safetensors(&run.join(files::EMA), &candle_core::Device::Cpu).unwrap();
    let saved = to_map(saved.into_iter().collect());
    assert_eq!(saved, ema);
    let loaded = unimpa_model::run::load_run(&run, &candle_core::Device::Cpu).unwrap();
    assert_eq!(loaded.weights, run.join(files::EMA), "load_run gives the averaged weights");

    // An interrupted run resumes to the same average, bit for bit.
    let a = tmp.path().join("a");
    Trainer::new(cfg.clone(), &ds, &a).unwrap().run(None).unwrap();
    let b = tmp.path().join("b");
    Trainer::new(cfg.clone(), &ds, &b).unwrap().run(Some(5)).unwrap();
    Trainer::new(cfg.clone(), &ds, &b).unwrap().run(None).unwrap();
    let load = |d: &std::path::Path| {
        let (t, meta) = unimpa_model::train::load_safetensors(&d.join(files::EMA), &candle_core::Device::Cpu).unwrap();
        (to_map(t.into_iter().collect()), meta.get("updates").cloned(), meta.get("step").cloned())
    };
    let (ea, eb) = (load(&a), load(&b));
    assert_eq!(ea.1.as_deref(), Some("10"));
    assert!(ea == eb, "resumed average differs from the uninterrupted one");
    // A crash between the checkpoint's writes (an average of another step): the resume goes on,
    // the average starting again at the resumed weights.
    let c2 = tmp.path().join("crash");
    Trainer::new(cfg.clone(), &ds, &c2).unwrap().run(Some(5)).unwrap();
    std::fs::copy(a.join(files::EMA), c2.join(files::EMA)).unwrap();
    Trainer::new(cfg.clone(), &ds, &c2).unwrap().run(None).unwrap();
    assert_eq!(load(&c2).2.as_deref(), Some("10"));
    // Without train.ema there is no average file, and inference loads the weights.
    let c = tmp.path().join("c");
    Trainer::new(config("", ""), &ds, &c).unwrap().run(None).unwrap();
    assert!(!c.join(files::EMA).exists());
    assert_eq!(unimpa_model::run::load_run(&c, &candle_core::Device::Cpu).unwrap().weights, c.join(files::MODEL));
}

#[test]
fn random_shift_moves_each_view_by_its_drawn_offset() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp, 3);
    let plain = config("", "");
    let shifted = config(", augment: {shift: 3}", "");
    assert_eq!(shifted.data.augment, AugmentConfig { shift: 3, color: None, language: None });
    let mut a = BatchSource::new(&plain, &ds).unwrap();
    let mut b = BatchSource::new(&shifted, &ds).unwrap();
    let s = plain.model.vision.image_size;
    let px = s * s * 3;
    let mut any_moved = false;
    for n in 0..3u64 {
        let (ra, rb) = (a.next_batch().unwrap(), b.next_batch().unwrap());
        assert_eq!(ra.frames, rb.frames, "augmentation does not change which frames are drawn");
        assert_eq!((&ra.state, &ra.actions), (&rb.state, &rb.actions));
        // The offsets the source drew for batch n, replayed on the plain images.
        let mut replay = ra.images.clone();
        let offsets = shifted.data.augment.apply(&mut replay, s, shifted.train.seed, n);
        assert_eq!(offsets.len(), ra.batch * plain.model.views);
        assert_eq!(replay, rb.images, "batch {n}");
        for (i, &(dx, dy)) in offsets.iter().enumerate() {
            let mut want = vec![0; px];
            shift_rgb8(&ra.images[i * px..(i + 1) * px], s, dx, dy, &mut want);
            assert_eq!(&rb.images[i * px..(i + 1) * px], &want[..], "batch {n} view {i}: shift ({dx}, {dy})");
            any_moved |= (dx, dy) != (0, 0) && want != ra.images[i * px..(i + 1) * px];
        }
    }
    assert!(any_moved, "no view was moved");
}

/// `Trainer::run` assembles the next batch on a second thread while it trains
/// on the current one; the weights must be those of the plain loop over the
/// same source, with colour jitter and paraphrases drawing from their streams.
#[test]
fn prefetching_run_trains_on_the_batches_of_the_sequential_loop() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp, 3);
    let table = tmp.path().join("paraphrases.yml");
    std::fs::write(&table, "follow the square:\n  - chase the square\n  - track the moving square\n").unwrap();
    let cfg = config(
        &format!(
            ", augment: {{shift: 2, color: {{brightness: 0.4, hue: 0.05, noise: 8}}, language: {{paraphrases: '{}', p: 0.5, word_dropout: 0.1}}}}",
            table.display()
        ),
        "",
    );
    let (a, b) = (tmp.path().join("run-a"), tmp.path().join("run-b"));
    let mut by_hand = Trainer::new(cfg.clone(), &ds, &a).unwrap();
    let mut batches = Vec::new();
    for _ in 0..7 {
        let raw = by_hand.source.next_batch().unwrap();
        by_hand.learner.train_step(&raw).unwrap();
        batches.push(raw);
    }
    // 3 steps, stop, resume to 7: the prefetch thread's one batch too many at the stop is not used.
    let mut t = Trainer::new(cfg.clone(), &ds, &b).unwrap();
    t.run(Some(3)).unwrap();
    assert_eq!(t.source.position, 3, "the loader stops at the run's last batch");
    let mut t = Trainer::new(cfg.clone(), &ds, &b).unwrap();
    t.run(Some(7)).unwrap();
    assert_eq!((t.learner.step, t.source.position), (7, 7));
    assert_eq!(to_map(t.learner.weights()), to_map(by_hand.learner.weights()), "same batches, same weights");
    // The augmentation did act on these batches (else the check above would not see the streams).
    let mut plain = BatchSource::new(&config("", ""), &ds).unwrap();
    let first = plain.next_batch().unwrap();
    assert_eq!(first.frames, batches[0].frames);
    assert_ne!(first.images, batches[0].images);
}

#[test]
fn instruction_augmentation_paraphrases_the_batch_and_is_saved_with_the_run() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp, 3);
    assert_eq!(ds.tasks, ["follow the square"]);
    let table = tmp.path().join("paraphrases.yml");
    std::fs::write(&table, "follow the square:\n  - chase the square\n  - track the moving square\n").unwrap();
    let lang = |p: f32, file: &std::path::Path| {
        config(&format!(", augment: {{language: {{paraphrases: '{}', p: {p}, word_dropout: 0.0}}}}", file.display()), "")
    };
    let plain = config("", "");
    let mut a = BatchSource::new(&plain, &ds).unwrap();
    let mut b = BatchSource::new(&lang(1.0, &table), &ds).unwrap();
    let mut seen = std::collections::BTreeSet::new();
    for _ in 0..6 {
        let (ra, rb) = (a.next_batch().unwrap(), b.next_batch().unwrap());
        assert_eq!((&ra.frames, &ra.images, &ra.actions), (&rb.frames, &rb.images, &rb.actions), "only the text changes");
        assert!(ra.instructions.iter().all(|i| i == "follow the square"));
        seen.extend(rb.instructions);
    }
    assert_eq!(seen.into_iter().collect::<Vec<_>>(), ["chase the square", "track the moving square"], "p = 1 always paraphrases");
    // The run's config.yml keeps the key, so a resume and the checkpoint's record see the same recipe.
    let run = tmp.path().join("run");
    let cfg = lang(0.5, &table);
    Trainer::new(cfg.clone(), &ds, &run).unwrap();
    let saved: TrainConfig = serde_yaml::from_str(&std::fs::read_to_string(run.join(files::CONFIG)).unwrap()).unwrap();
    assert_eq!(saved.data.augment, cfg.data.augment);
    // A table that lists none of the dataset's instructions is a mistake: refused, naming key and file.
    let other = tmp.path().join("other.yml");
    std::fs::write(&other, "open the drawer:\n  - pull the drawer\n").unwrap();
    let e = BatchSource::new(&lang(0.5, &other), &ds).err().unwrap().to_string();
    assert!(e.contains("data.augment.language.paraphrases") && e.contains("other.yml") && e.contains("follow the square"), "{e}");
}

#[test]
fn episodes_per_task_limits_the_frames_trained_on() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp, 4);
    let firsts: Vec<usize> = {
        // The first episode of each task.
        let mut seen = std::collections::HashSet::new();
        ds.episodes.iter().filter(|e| seen.insert(e.tasks[0].clone())).flat_map(|e| e.from..e.to).collect()
    };
    let cfg = config(", episodes_per_task: 1", "");
    let mut src = BatchSource::new(&cfg, &ds).unwrap();
    for _ in 0..10 {
        for f in src.next_batch().unwrap().frames {
            assert!(firsts.contains(&f), "frame {f} is not in the first episode of its task");
        }
    }
}

#[test]
fn set_overrides_name_their_key() {
    let text = "model: {preset: tiny}\ntrain: {steps: 10, batch_size: 2, lr: 1.0e-3}\n";
    let c = TrainConfig::from_yaml_with_overrides(
        text,
        "t.yml",
        &["data.augment.shift=4".into(), "train.ema=0.999".into(), "model.chunk=6".into()],
    )
    .unwrap();
    assert_eq!((c.data.augment.shift, c.train.ema, c.model.chunk), (4, 0.999, 6));
    let bad = TrainConfig::from_yaml_with_overrides(text, "t.yml", &["train.emma=0.9".into()]).err().unwrap().to_string();
    assert!(bad.contains("emma") && bad.contains("t.yml"), "{bad}");
    let bad = TrainConfig::from_yaml_with_overrides(text, "t.yml", &["train.ema=1.5".into()]).err().unwrap().to_string();
    assert!(bad.contains("train.ema"), "{bad}");
    let bad = TrainConfig::from_yaml_with_overrides(text, "t.yml", &["data.augment.shift=40".into()]).err().unwrap().to_string();
    assert!(bad.contains("data.augment.shift"), "{bad}");
    assert!(TrainConfig::from_yaml_with_overrides(text, "t.yml", &["train.ema".into()]).is_err());
}

#[test]
fn snapshots_keep_the_weights_of_their_step_as_loadable_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp, 3);
    // Checkpoints every 5 steps, snapshots every 4: steps 4 and 8 (a checkpoint is written there too).
    let cfg = config("", ", ema: 0.8, snapshot_every: 4");
    let run = tmp.path().join("run");
    let mut t = Trainer::new(cfg.clone(), &ds, &run).unwrap();
    t.run(Some(4)).unwrap();
    let at4 = to_map(t.learner.ema.as_ref().unwrap().weights());
    t.run(None).unwrap();
    let snaps = run.join(files::SNAPSHOTS);
    let mut names: Vec<String> =
        std::fs::read_dir(&snaps).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
    names.sort();
    assert_eq!(names, ["step-000004", "step-000008"]);
    let s4 = snaps.join("step-000004");
    assert!(!s4.join(files::OPTIMIZER).exists(), "a snapshot holds no optimizer state");
    let loaded = unimpa_model::run::load_run(&s4, &candle_core::Device::Cpu).unwrap();
    assert_eq!((loaded.step, loaded.weights.clone()), (4, s4.join(files::EMA)));
    let (w4, _) = unimpa_model::train::load_safetensors(&s4.join(files::EMA), &candle_core::Device::Cpu).unwrap();
    assert_eq!(to_map(w4.into_iter().collect()), at4, "step 4's snapshot holds step 4's average");
    let (s8, meta) =
        unimpa_model::train::load_safetensors(&snaps.join("step-000008").join(files::EMA), &candle_core::Device::Cpu).unwrap();
    assert_eq!(meta.get("step").map(String::as_str), Some("8"));
    let s8 = to_map(s8.into_iter().collect());
    assert_ne!(s8, at4, "the two snapshots differ");
    let (w10, _) = unimpa_model::train::load_safetensors(&run.join(files::EMA), &candle_core::Device::Cpu).unwrap();
    assert_ne!(to_map(w10.into_iter().collect()), s8, "the run went on past the snapshot");
    // A bad value is refused with the key's name.
    let e = TrainConfig::from_yaml_str(
        "model: {preset: tiny}\ndata: {views: [a], state: s, action: a}\ntrain: {steps: 1, batch_size: 1, lr: 1.0, snapshot_every: -1}\n",
        "bad",
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("snapshot_every"), "{e}");
}

/// `data.privileged`: the head is sized from the key, its targets are the named feature's
/// dims normalised like the state, its loss is in the total and in the metrics (with the
/// error in the feature's own units), it falls, and the run loads for inference with the
/// head; a missing feature, an index past the feature and a mismatched head are refused.
#[test]
fn privileged_targets_train_the_head_and_bad_keys_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp, 4);
    // The synthetic square's position is its state: the head learns it from the images.
    let priv_key = ", privileged: {feature: observation.state, dims: [1, 0], weight: 2.0}";
    let cfg = TrainConfig::from_yaml_with_overrides(
        &config_text(priv_key, ""),
        "privileged test",
        &["train.steps=60".into(), "train.log_every=10".into(), "train.checkpoint_every=60".into()],
    )
    .unwrap();
    assert_eq!(cfg.model.privileged_dim, 2, "data.privileged sizes the head");
    let run = tmp.path().join("run");
    let mut t = Trainer::new(cfg.clone(), &ds, &run).unwrap();
    // Targets: dims [1, 0] of frame 3, normalised by the state's mean / std.
    let pd = t.learner.privileged.as_ref().unwrap();
    let s = &ds.stats["observation.state"];
    let row = ds.row("observation.state", 3).unwrap();
    let want = [(row[1] as f64 - s.mean[1]) / (s.std[1] + 1e-6), (row[0] as f64 - s.mean[0]) / (s.std[0] + 1e-6)];
    let got = pd.targets(&[3]).unwrap();
    for (g, w) in got.iter().zip(want) {
        assert!((f64::from(*g) - w).abs() < 1e-4, "target {g}, expected {w}");
    }
    let lines = t.run(None).unwrap();
    let (first, last) = (&lines[0], lines.last().unwrap());
    let (l0, l1) = (first.l_priv.unwrap(), last.l_priv.unwrap());
    assert!(l1 < 0.5 * l0, "L_priv {l0} -> {l1}: did not fall");
    assert!(last.priv_rmse.unwrap() > 0.0 && last.priv_rmse.unwrap() < 0.5, "rmse {:?}", last.priv_rmse);
    assert!(last.loss > 2.0 * l1 * 0.99, "the total holds weight x L_priv");
    let loaded = unimpa_model::run::load_run(&run, &candle_core::Device::Cpu).unwrap();
    assert_eq!(loaded.cfg.model.privileged_dim, 2);

    // The probe on the training data: the training-mean predictor's RMSE is each value's
    // standard deviation (over every frame, the stats' own), and the trained head is below it.
    let r = policy_trainer::probe::probe(&loaded, &ds, 1, 5).unwrap();
    assert_eq!(r.all.frames, ds.num_frames());
    assert_eq!(r.tasks.values().map(|e| e.frames).sum::<usize>(), ds.num_frames());
    for (i, &d) in [1usize, 0].iter().enumerate() {
        let sd = s.std[d];
        assert!((r.all.rmse_train_mean[i] - sd).abs() < 0.02 * sd + 1e-4, "{:?} vs std {sd}", r.all.rmse_train_mean);
        assert!(r.all.rmse[i] < 0.9 * r.all.rmse_train_mean[i], "the head learned nothing: {:?}", r.all);
    }
    assert!(r.all.position_error.is_empty(), "2 values hold no 3-D position");
    assert_eq!(policy_trainer::probe::probe(&loaded, &ds, 2, 64).unwrap().all.frames, ds.num_frames().div_ceil(2));

    for (data, want) in [
        (", privileged: {feature: observation.environment_state, dims: [0]}", "has no such feature"),
        (", privileged: {feature: observation.state, dims: [0, 2]}", "index 2 is outside the 2 values"),
    ] {
        let e = Trainer::new(config(data, ""), &ds, &tmp.path().join("bad")).err().unwrap().to_string();
        assert!(e.contains(want), "{e}");
    }
    let e =
        TrainConfig::from_yaml_with_overrides(&config_text(priv_key, ""), "privileged test", &["model.privileged_dim=3".into()])
            .unwrap_err()
            .to_string();
    assert!(e.contains("'model.privileged_dim' = 3: expected 2"), "{e}");
}

/// `data.privileged.teacher_noise`: the privileged token reads the head's targets plus
/// sigma x N(0, 1) in training (the deviation from the targets has std sigma and no bias,
/// the same draw at the same step), the head keeps learning its own target, and the run
/// trains and loads.
#[test]
fn teacher_noise_feeds_blurred_targets_to_the_privileged_token() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp, 4);
    let key = ", privileged: {feature: observation.state, dims: [1, 0], teacher_noise: 0.5}";
    let overrides = ["model.privileged_token=true".into(), "train.steps=40".into(), "train.batch_size=32".into()];
    let cfg = TrainConfig::from_yaml_with_overrides(&config_text(key, ""), "teacher test", &overrides).unwrap();
    let run = tmp.path().join("run");
    let mut t = Trainer::new(cfg, &ds, &run).unwrap();
    let raw = t.source.next_batch().unwrap();
    let (target, teacher) = t.learner.privileged_inputs(&raw).unwrap();
    let (target, teacher) = (target.unwrap(), teacher.unwrap());
    assert_eq!(teacher.dims(), [32, 2]);
    let d: Vec<f32> = (&teacher - &target).unwrap().flatten_all().unwrap().to_vec1().unwrap();
    let mean = d.iter().map(|x| f64::from(*x)).sum::<f64>() / d.len() as f64;
    let sd = (d.iter().map(|x| (f64::from(*x) - mean).powi(2)).sum::<f64>() / d.len() as f64).sqrt();
    // 64 draws: the sample std is within ~20% of 0.5, the mean within ~3 standard errors.
    assert!((sd - 0.5).abs() < 0.12 && mean.abs() < 0.2, "teacher noise std {sd}, mean {mean}");
    let (_, again) = t.learner.privileged_inputs(&raw).unwrap();
    assert_eq!(again.unwrap().to_vec2::<f32>().unwrap(), teacher.to_vec2::<f32>().unwrap(), "not seeded by the step");
    let lines = t.run(None).unwrap();
    let (l0, l1) = (lines[0].l_priv.unwrap(), lines.last().unwrap().l_priv.unwrap());
    assert!(l1 < l0, "L_priv {l0} -> {l1}: the head stopped learning");
    let loaded = unimpa_model::run::load_run(&run, &candle_core::Device::Cpu).unwrap();
    assert!(loaded.cfg.model.privileged_token);
    assert_eq!(loaded.cfg.data.privileged.unwrap().teacher_noise, Some(0.5));

    // Without the key the token reads the estimate: no teacher values.
    let plain = ", privileged: {feature: observation.state, dims: [1, 0]}";
    let cfg = TrainConfig::from_yaml_with_overrides(&config_text(plain, ""), "teacher test", &overrides[..1]).unwrap();
    let mut t = Trainer::new(cfg, &ds, &tmp.path().join("plain")).unwrap();
    let raw = t.source.next_batch().unwrap();
    let (target, teacher) = t.learner.privileged_inputs(&raw).unwrap();
    assert!(target.is_some() && teacher.is_none());
}

/// `train.workers`: the batch split over threads gives the batch's loss and gradient (up to
/// summation order) for every variable, with the privileged head's term in the loss, for an
/// even and an uneven split; the logged L_priv and RMSE are the batch's too.
#[test]
fn split_batch_gives_the_gradient_of_the_whole_batch() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(&tmp, 4);
    let priv_key = ", privileged: {feature: observation.state, dims: [1, 0], weight: 2.0}";
    let learner = |workers: usize, batch: usize| {
        let sets = [format!("train.workers={workers}"), format!("train.batch_size={batch}")];
        let cfg = TrainConfig::from_yaml_with_overrides(&config_text(priv_key, ""), "workers test", &sets).unwrap();
        Trainer::new(cfg, &ds, &tmp.path().join(format!("run-{workers}-{batch}"))).unwrap()
    };
    for (batch, workers) in [(4, 2), (5, 2), (5, 3)] {
        let mut one = learner(1, batch);
        let mut split = learner(workers, batch);
        let raw = one.source.next_batch().unwrap();
        assert_eq!(split.source.next_batch().unwrap().frames, raw.frames);
        let (l1, g1) = one.learner.loss_and_grads(&raw).unwrap();
        let (l2, g2) = split.learner.loss_and_grads(&raw).unwrap();
        assert!((l1 - l2).abs() <= 1e-6 * l1.abs(), "loss {l1} vs {l2} ({batch} over {workers})");
        let (p1, p2) = (one.learner.last_privileged.unwrap(), split.learner.last_privileged.unwrap());
        assert!((p1.0 - p2.0).abs() < 1e-6 * p1.0 && (p1.1 - p2.1).abs() < 1e-6 * p1.1, "{p1:?} vs {p2:?}");
        let (mut vars, mut worst) = (0, 0f64);
        // The variables themselves (their tensors share the variables' ids), sorted by name.
        for ((n1, v1), (n2, v2)) in one.learner.weights().iter().zip(split.learner.weights().iter()) {
            assert_eq!(n1, n2);
            let a = g1.get(v1).map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            let b = g2.get(v2).map(|g| g.flatten_all().unwrap().to_vec1::<f32>().unwrap());
            let (Some(a), Some(b)) = (a, b) else {
                panic!("{n1}: a gradient in one run only ({batch} over {workers})");
            };
            // Relative to the variable's largest gradient, or 1e-3 where that is ~0 (the key
            // biases: the softmax cancels them, their gradient is rounding noise).
            let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-3) as f64;
            let diff = a.iter().zip(&b).fold(0f64, |m, (x, y)| m.max((x - y).abs() as f64));
            worst = worst.max(diff / scale);
            vars += 1;
        }
        assert!(vars > 20, "only {vars} variables compared");
        assert!(worst < 1e-4, "largest gradient difference {worst:e} of the variable's largest ({batch} over {workers})");
    }
}
