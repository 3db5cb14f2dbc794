//! Stage 1 end to end on a synthetic dataset with a real V-JEPA feature
//! cache: config errors name the key, L_bank falls, resume continues from
//! the checkpoint, the bank holds one entry per training frame with the
//! encoders' own keys and values and is not rebuilt twice, and the
//! held-out evaluation produces finite numbers and the figures.

use memory_trainer::eval::{alignment, episode_codes, plot_offsets, plot_prototype, plot_values_pca, retrieval};
use memory_trainer::{
    build_bank, build_bank_with_offset, encode_episode, write_bank_with_offset, LoadedMemory, MemoryData, MemoryTrainer,
    OnlineWriter, Stage1Config, Stage1Metrics,
};
use std::path::{Path, PathBuf};
use unimpa_datasets::{synthetic, LeRobotDataset};
use unimpa_model::bank::Bank;
use unimpa_model::retrieval::{Mode, Window};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/vjepa2/tiny_a_seed1")
}

fn dataset(dir: &Path) -> PathBuf {
    let root = dir.join("ds");
    synthetic::moving_square(&root, 6, 12, 24).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let enc = vjepa_encoder::FrozenEncoder::load(&fixture(), None, 4).unwrap();
    let views: Vec<String> = synthetic::VIEWS.iter().map(|s| s.to_string()).collect();
    vjepa_encoder::cache::build(&ds, &enc, &fixture(), &views, 4).unwrap();
    root
}

fn config(steps: usize) -> Stage1Config {
    let views = synthetic::VIEWS.iter().map(|v| format!("\"{v}\"")).collect::<Vec<_>>().join(", ");
    Stage1Config::from_yaml(
        &format!(
            "model: {{preset: tiny, feature_dim: 64, action_dim: 2}}\n\
             data: {{views: [{views}], holdout_every: 3}}\n\
             train: {{steps: {steps}, lanes: 2, window: 4, lr: 3.0e-3, log_every: 5, save_every: 10, seed: 1}}\n"
        ),
        "test config",
    )
    .unwrap()
}

fn metrics(dir: &Path) -> Vec<Stage1Metrics> {
    std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

#[test]
fn config_errors_name_the_key() {
    let e = Stage1Config::from_yaml(
        "model: {preset: tiny, d_mm: 3}\ndata: {views: [a]}\ntrain: {steps: 1, lanes: 1, lr: 0.1}\n",
        "x.yml",
    )
    .unwrap_err();
    assert!(format!("{e:#}").contains("d_mm"), "{e:#}");
    let e = Stage1Config::from_yaml("model: {preset: huge}\ndata: {views: [a]}\ntrain: {steps: 1, lanes: 1, lr: 0.1}\n", "x.yml")
        .unwrap_err();
    assert!(format!("{e:#}").contains("paper, small, tiny"), "{e:#}");
    let e = Stage1Config::from_yaml("model: {preset: tiny}\ndata: {views: [a]}\ntrain: {steps: 1, lanes: 0, lr: 0.1}\n", "x.yml")
        .unwrap_err();
    assert!(e.to_string().contains("train.lanes"), "{e}");
}

#[test]
fn train_resume_bank_and_evaluate() {
    let tmp = tempfile::tempdir().unwrap();
    let root = dataset(tmp.path());
    let out = tmp.path().join("run");
    // A feature-dim mismatch with the cache is refused with both shapes.
    let mut bad = config(10);
    bad.model = serde_yaml::from_str("{preset: tiny, action_dim: 2}").unwrap();
    let e = MemoryData::open(&root, &bad.memory_config().unwrap(), &bad.data).err().unwrap().to_string();
    assert!(e.contains("4 tokens x 64 dims") && e.contains("2 x 4 x 16"), "{e}");

    let cfg = config(120);
    let mut t = MemoryTrainer::new(cfg.clone(), &out).unwrap();
    let md = MemoryData::open(&root, &t.mcfg, &t.cfg.data).unwrap();
    let (train, held) = md.split();
    assert_eq!((train.len(), held.len()), (4, 2));
    t.run(&md, Some(60), |_| true).unwrap();
    assert_eq!(t.step, 60);
    drop(t);
    // Resume from the step-60 checkpoint and finish.
    let mut t = MemoryTrainer::new(cfg.clone(), &out).unwrap();
    assert_eq!(t.step, 60);
    t.run(&md, None, |_| true).unwrap();
    let m = metrics(&out);
    assert_eq!(m.iter().map(|x| x.step).collect::<Vec<_>>(), (1..=24).map(|i| 5 * i).collect::<Vec<_>>());
    assert!(m.iter().all(|x| x.loss.is_finite() && x.rec.is_finite() && x.pair.is_finite()));
    let mean = |x: &[Stage1Metrics]| x.iter().map(|m| m.loss).sum::<f32>() / x.len() as f32;
    let (a, b) = (mean(&m[..3]), mean(&m[m.len() - 3..]));
    assert!(b < 0.8 * a, "L_bank {a} -> {b}");
    assert!(out.join("loss.png").exists());
    // Another config in the same run dir is refused.
    let e = MemoryTrainer::new(config(121), &out).err().unwrap().to_string();
    assert!(e.contains("another config"), "{e}");

    let mem = LoadedMemory::load(&out, &candle_core::Device::Cpu).unwrap();
    assert_eq!(mem.step, 120);
    let bank_path = tmp.path().join("bank.umb");
    let bank = build_bank(&mem, &md, &train, &bank_path, true).unwrap();
    assert_eq!(bank.len(), 4 * 12);
    assert_eq!(bank.episode_ids().len(), 4);
    // The stored entries are the encoders' outputs; the chunk is A_t in raw units.
    let again = encode_episode(&mem, &md, train[1], true).unwrap();
    assert_eq!((12..24).map(|i| bank.entry(i)).collect::<Vec<_>>(), again);
    assert_eq!(again[3].chunk, md.chunk(train[1], 3, true));
    // Rebuilding skips the episodes already there.
    let len = std::fs::metadata(&bank_path).unwrap().len();
    build_bank(&mem, &md, &train, &bank_path, true).unwrap();
    assert_eq!(std::fs::metadata(&bank_path).unwrap().len(), len);
    // The streamed build (what `unimpa memory bank` runs) writes the same bytes, and
    // extends a file that holds some of the episodes as the held build does.
    let streamed = tmp.path().join("streamed.umb");
    assert_eq!(write_bank_with_offset(&mem, &md, &train[..1], &streamed, true, 0).unwrap(), (12, 1));
    assert_eq!(write_bank_with_offset(&mem, &md, &train, &streamed, true, 0).unwrap(), (4 * 12, 4));
    assert!(std::fs::read(&streamed).unwrap() == std::fs::read(&bank_path).unwrap(), "streamed bank differs");
    let bank = Bank::open(&bank_path).unwrap();

    // Within-rollout insertion: a held-out episode fed frame by frame gives the
    // entries of the one-pass encoding, appended while the episode runs.
    let mut live = Bank::open(&bank_path).unwrap();
    let before = live.len();
    let ep = held[0];
    let mut wr = OnlineWriter::new(900);
    let mut seen_during = 0;
    for t in 0..12 {
        let (f, p) = md.frame_inputs(ep, t);
        wr.push_frame(&mem, &f, &p, &md.history(ep, t)).unwrap();
        // The carried state holds values only, not the ops of the frames before
        // (the weights are Vars: an undetached state kept every earlier frame's graph).
        let st = wr.state().unwrap();
        let held_graph = st.visual.iter().chain([&st.action]).flat_map(|s| s.conv.iter().chain(&s.ssm)).any(|x| x.track_op());
        assert!(!held_graph, "step {t}: the online writer's state still records its ops");
        let a = &md.chunk(ep, t, true)[..2];
        wr.push_action(&mem, a, &mut live).unwrap();
        seen_during = seen_during.max(live.len() - before);
    }
    assert!(seen_during >= 12 - 4 + 1, "entries appear during the rollout ({seen_during})");
    wr.finish(&mem, &mut live).unwrap();
    let reloaded = Bank::open(&bank_path).unwrap();
    let online = &reloaded.entries[before..];
    let offline = encode_episode(&mem, &md, ep, true).unwrap();
    assert_eq!(online.len(), 12);
    for (k, (a, b)) in online.iter().zip(&offline).enumerate() {
        assert_eq!((a.episode, a.t, &a.chunk), (900, b.t, &b.chunk));
        let close = |x: &[f32], y: &[f32]| x.len() == y.len() && x.iter().zip(y).all(|(p, q)| (p - q).abs() < 1e-4);
        let values_v = reloaded.entry_values_v(before + k);
        assert!(close(&values_v, &b.values_v) && close(&a.value_a, &b.value_a) && close(&a.keys_v, &b.keys_v));
    }
    // Asynchronous construction: the held-out episodes appended under new ids.
    let more = build_bank_with_offset(&mem, &md, &held, &bank_path, true, 1000).unwrap();
    assert_eq!(more.len(), before + 12 + 24);

    let codes: Vec<_> = held.iter().map(|&e| episode_codes(&mem, &md, e).unwrap()).collect();
    let a = alignment(&codes);
    assert_eq!(a.entries, 24);
    assert!(a.top1_v2a.iter().chain(&a.top1_a2v).all(|x| (0.0..=1.0).contains(x)));
    assert_eq!(a.offset_similarity.len(), 23); // offsets -11..=11 exist in 12-frame episodes
    let (r, series) = retrieval(&mem, &bank, &md, &codes, Mode::CoarseToFine { tau: 0.1, window: Window::Causal(8) }).unwrap();
    assert_eq!(r.frames, 24);
    for v in [r.rec_visual, r.ret_visual, r.rec_action, r.ret_action, r.prototype_action, r.nn_copy_action] {
        assert!(v.is_finite() && v >= 0.0, "{r:?}");
    }
    let figs = tmp.path().join("figs");
    std::fs::create_dir_all(&figs).unwrap();
    plot_offsets(&figs.join("o.png"), &[&a]).unwrap();
    plot_values_pca(&figs.join("p.png"), &codes[0]).unwrap();
    plot_prototype(&figs.join("q.png"), &series[0]).unwrap();
    for f in ["o.png", "p.png", "q.png"] {
        assert!(std::fs::metadata(figs.join(f)).unwrap().len() > 1000, "{f} is empty");
    }
}

#[test]
fn patches_round_trip_to_the_image() {
    // [3, S, S] in [-1, 1] with distinct values per channel/row/column.
    let (s, p) = (8usize, 4usize);
    let rgb: Vec<u8> = (0..s * s * 3).map(|i| ((i * 37) % 256) as u8).collect();
    let px = unimpa_model::preprocess::rgb8_to_pixels(&rgb, s, s, s).unwrap();
    let patches = memory_trainer::patchify(&px, s, p);
    assert_eq!(patches.len(), (s / p) * (s / p) * 3 * p * p);
    // Token 1 is the top-right patch; its first value is channel 0 at (row 0, col p).
    assert!((patches[3 * p * p] - f32::from(rgb[p * 3]) / 255.0).abs() < 1e-6);
    assert_eq!(memory_trainer::unpatchify_rgb8(&patches, s, p), rgb);
}
