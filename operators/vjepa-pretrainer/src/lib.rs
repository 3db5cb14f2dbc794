//! `vjepa-pretrainer`: V-JEPA self-supervised pretraining of our own
//! V-JEPA 2 encoder (the `small` preset) on the frames of a LeRobot dataset,
//! since no V-JEPA 2 weights can be downloaded here and random frozen
//! features are a poor latent space (objective: [`unimpa_model::jepa`]).
//!
//! Clips are two frames of one camera view, `gap` frames apart (`gap` drawn
//! in `0..=data.max_gap`; `0` is a still image, which is how the policy
//! feeds single observations: an image is repeated to one tubelet), each
//! frame through the same transform as HF's `VJEPA2VideoProcessor`
//! ([`unimpa_model::vjepa::preprocess_rgb8`]).
//!
//! A run directory holds `config.yml`, `metrics.jsonl` (one line per
//! `log_every` steps), `loss.png`, `model/` — an HF-format V-JEPA 2
//! directory (`config.json` + `model.safetensors`: the EMA target encoder
//! as `encoder.*`, which is the frozen feature extractor, and the predictor)
//! that `vjepa_ckpt::load` and every other tool read — and `checkpoint/`
//! (online weights, optimizer moments, step) from which a rerun resumes.

pub mod node;
pub mod probe;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use unimpa_datasets::LeRobotDataset;
use unimpa_model::jepa::{clip_std, ema_update, jepa_loss, sample_masks, token_std, MaskSpec};
use unimpa_model::train::{load_safetensors, lr_at, save_safetensors, seeded_init, sorted_vars, AdamW};
use unimpa_model::vjepa::{preprocess_rgb8, VJepaConfig, VJepaEncoder, VJepaPredictor};
use unimpa_model::Rng;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainData {
    /// Image features of the dataset to draw clips from.
    pub views: Vec<String>,
    /// Largest frame gap inside a clip.
    pub max_gap: usize,
}

impl Default for PretrainData {
    fn default() -> Self {
        Self { views: vec!["observation.images.corner4".into(), "observation.images.gripper".into()], max_gap: 4 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainOptim {
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub warmup: usize,
    pub final_lr_ratio: f64,
    pub weight_decay: f64,
    pub clip_grad: f64,
    /// EMA momentum of the target encoder, linearly from `.0` to `.1`.
    pub ema: (f64, f64),
    pub min_context: usize,
    /// Weight of the VJ-VCR variance term (0: the plain V-JEPA loss) and its
    /// target std ([`unimpa_model::jepa::jepa_loss`]).
    pub variance_weight: f64,
    pub variance_target: f64,
    /// Compute the variance term within each camera view (true) or over the
    /// whole mixed-view batch (false, the shipped `small` encoder).
    pub variance_per_view: bool,
    pub seed: u64,
    pub log_every: usize,
    pub save_every: usize,
}

impl Default for PretrainOptim {
    fn default() -> Self {
        Self {
            steps: 2000,
            batch: 32,
            lr: 5e-4,
            warmup: 100,
            final_lr_ratio: 0.05,
            weight_decay: 0.04,
            clip_grad: 1.0,
            ema: (0.996, 1.0),
            min_context: 4,
            variance_weight: 0.0,
            variance_target: 0.5,
            variance_per_view: false,
            seed: 0,
            log_every: 10,
            save_every: 250,
        }
    }
}

/// A pretraining config (`configs/train/vjepa-*.yml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainConfig {
    /// `{preset: small}` plus any `VJepaConfig` field to override.
    pub model: serde_yaml::Value,
    #[serde(default)]
    pub data: PretrainData,
    #[serde(default)]
    pub train: PretrainOptim,
    #[serde(default = "MaskSpec::vjepa_default")]
    pub masks: Vec<MaskSpec>,
}

impl PretrainConfig {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let cfg: Self = serde_yaml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        cfg.encoder_config().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        if cfg.masks.is_empty() {
            bail!("{}: key 'masks' must list at least one mask family", path.display());
        }
        if cfg.train.batch == 0 || cfg.train.steps == 0 {
            bail!("{}: keys 'train.batch' and 'train.steps' must be positive", path.display());
        }
        Ok(cfg)
    }

    /// Resolves `model`: the preset, then each override (unknown keys are errors).
    pub fn encoder_config(&self) -> anyhow::Result<VJepaConfig> {
        let map = self.model.as_mapping().context("key 'model': expected a mapping with 'preset'")?;
        let preset = map.get("preset").and_then(|v| v.as_str()).context("key 'model.preset': expected a preset name")?;
        let base = VJepaConfig::preset(preset).context("key 'model.preset'")?;
        let mut v = serde_yaml::to_value(&base)?;
        let vm = v.as_mapping_mut().context("config")?;
        for (k, val) in map {
            let key = k.as_str().context("key 'model': keys must be strings")?;
            if key == "preset" {
                continue;
            }
            if !vm.contains_key(key) {
                bail!("key 'model.{key}' is not a V-JEPA 2 config field");
            }
            vm.insert(k.clone(), val.clone());
        }
        let cfg: VJepaConfig = serde_yaml::from_value(v).context("key 'model'")?;
        cfg.validate().context("key 'model'")?;
        Ok(cfg)
    }
}

/// Every frame of the chosen views, preprocessed once (CHW f32), with each
/// frame's episode range.
pub struct ClipFrames {
    pub crop: usize,
    pub views: Vec<String>,
    pixels: Vec<Vec<f32>>,
    episode: Vec<(usize, usize)>,
}

impl ClipFrames {
    pub fn build(ds: &LeRobotDataset, views: &[String], crop: usize) -> anyhow::Result<Self> {
        ds.require_image_features(views, "key 'data.views'").map_err(anyhow::Error::msg)?;
        let t0 = Instant::now();
        let n = ds.num_frames();
        let mut pixels = Vec::with_capacity(views.len());
        for v in views {
            let mut all = Vec::with_capacity(n * 3 * crop * crop);
            for i in 0..n {
                let (w, h, rgb) = ds.image(v, i)?;
                all.extend(preprocess_rgb8(&rgb, w, h, crop).with_context(|| format!("{v} frame {i}"))?);
            }
            pixels.push(all);
        }
        let mut episode = vec![(0, 0); n];
        for e in &ds.episodes {
            for slot in episode.iter_mut().take(e.to).skip(e.from) {
                *slot = (e.from, e.to);
            }
        }
        tracing::info!(
            frames = n,
            views = views.len(),
            secs = t0.elapsed().as_secs_f64(),
            "preprocessed every frame to {crop}x{crop}"
        );
        Ok(Self { crop, views: views.to_vec(), pixels, episode })
    }

    pub fn frames(&self) -> usize {
        self.episode.len()
    }

    pub fn frame(&self, view: usize, i: usize) -> &[f32] {
        let s = 3 * self.crop * self.crop;
        &self.pixels[view][i * s..(i + 1) * s]
    }

    /// A batch of `b` random two-frame clips `[B, 2, 3, S, S]` and each clip's view.
    pub fn sample_clips(
        &self,
        rng: &mut Rng,
        b: usize,
        max_gap: usize,
        dev: &Device,
    ) -> candle_core::Result<(Tensor, Vec<usize>)> {
        let s = 3 * self.crop * self.crop;
        let mut buf = Vec::with_capacity(b * 2 * s);
        let mut views = Vec::with_capacity(b);
        for _ in 0..b {
            let i = (rng.uniform() * self.frames() as f64) as usize % self.frames();
            let v = (rng.uniform() * self.views.len() as f64) as usize % self.views.len();
            let gap = (rng.uniform() * (max_gap + 1) as f64) as usize;
            let j = (i + gap).min(self.episode[i].1.saturating_sub(1)).max(i);
            buf.extend_from_slice(self.frame(v, i));
            buf.extend_from_slice(self.frame(v, j));
            views.push(v);
        }
        Ok((Tensor::from_vec(buf, (b, 2, 3, self.crop, self.crop), dev)?, views))
    }
}

/// One log line of `metrics.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PretrainMetrics {
    pub step: usize,
    /// Mean JEPA L1 loss over the steps since the previous line.
    pub loss: f64,
    pub lr: f64,
    pub ema: f64,
    /// Per-channel std of the normalised target features over all tokens.
    pub target_std: f64,
    /// Per-channel std, across the batch's clips of one view, of each clip's
    /// mean target token ([`clip_std`]): 0 = every image of a view looks the same.
    pub clip_std: f64,
    pub samples_per_s: f64,
}

pub mod files {
    pub const CONFIG: &str = "config.yml";
    pub const METRICS: &str = "metrics.jsonl";
    pub const LOSS_PLOT: &str = "loss.png";
    /// HF-format V-JEPA 2 directory (the frozen encoder).
    pub const MODEL_DIR: &str = "model";
    pub const CHECKPOINT_DIR: &str = "checkpoint";
}

pub struct Pretrainer {
    pub cfg: PretrainConfig,
    pub vcfg: VJepaConfig,
    dev: Device,
    online: VarMap,
    target_vm: VarMap,
    pub encoder: VJepaEncoder,
    pub predictor: VJepaPredictor,
    pub target: VJepaEncoder,
    opt: AdamW,
    online_enc: Vec<(String, candle_core::Var)>,
    target_vars: Vec<(String, candle_core::Var)>,
    pub step: usize,
    out: PathBuf,
}

impl Pretrainer {
    /// A new run in `out`, or the run there resumed from its checkpoint.
    pub fn new(cfg: PretrainConfig, out: &Path) -> anyhow::Result<Self> {
        let vcfg = cfg.encoder_config()?;
        let dev = Device::Cpu;
        let online = VarMap::new();
        let vb = VarBuilder::from_varmap(&online, DType::F32, &dev);
        let encoder = VJepaEncoder::new(&vcfg, vb.pp("encoder"))?;
        let predictor = VJepaPredictor::new(&vcfg, vb.pp("predictor"))?;
        seeded_init(&online, cfg.train.seed)?;
        // Mask tokens start at N(0, 0.02) (V-JEPA's trunc-normal init), not 0, so they differ per family.
        let mut rng = Rng::derive(cfg.train.seed, 0x6d61736b, 0);
        for (name, var) in sorted_vars(&online) {
            if name.ends_with("mask_tokens") {
                let v: Vec<f32> = (0..var.elem_count()).map(|_| (rng.normal() * 0.02) as f32).collect();
                var.set(&Tensor::from_vec(v, var.shape(), &dev)?)?;
            }
        }
        let target_vm = VarMap::new();
        let target = VJepaEncoder::new(&vcfg, VarBuilder::from_varmap(&target_vm, DType::F32, &dev).pp("encoder"))?;
        let online_enc: Vec<_> = sorted_vars(&online).into_iter().filter(|(n, _)| n.starts_with("encoder.")).collect();
        let target_vars = sorted_vars(&target_vm);
        for ((_, t), (_, o)) in target_vars.iter().zip(&online_enc) {
            t.set(&o.as_tensor().copy()?)?;
        }
        let t = &cfg.train;
        let opt = AdamW::new(&online, 0.9, 0.999, 1e-8, t.weight_decay)?;
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let mut me = Self {
            cfg,
            vcfg,
            dev,
            online,
            target_vm,
            encoder,
            predictor,
            target,
            opt,
            online_enc,
            target_vars,
            step: 0,
            out: out.to_path_buf(),
        };
        me.resume()?;
        std::fs::write(out.join(files::CONFIG), serde_yaml::to_string(&me.cfg)?)?;
        Ok(me)
    }

    pub fn param_count(&self) -> (usize, usize) {
        let vars = sorted_vars(&self.online);
        let enc = vars.iter().filter(|(n, _)| n.starts_with("encoder.")).map(|(_, v)| v.elem_count()).sum();
        let pred = vars.iter().filter(|(n, _)| n.starts_with("predictor.")).map(|(_, v)| v.elem_count()).sum();
        (enc, pred)
    }

    fn resume(&mut self) -> anyhow::Result<()> {
        let ck = self.out.join(files::CHECKPOINT_DIR);
        let Some(step) = unimpa_model::train::read_resume_step(&ck, &serde_json::to_value(&self.cfg)?, &self.out)? else {
            return Ok(());
        };
        let online = ck.join("online.safetensors");
        let (w, _) = load_safetensors(&online, &self.dev)?;
        unimpa_model::train::assign_vars(&self.online, &w, &online.display().to_string())?;
        let tpath = ck.join("target.safetensors");
        let (tw, _) = load_safetensors(&tpath, &self.dev)?;
        unimpa_model::train::assign_vars(&self.target_vm, &tw, &tpath.display().to_string())?;
        let (o, _) = load_safetensors(&ck.join("optimizer.safetensors"), &self.dev)?;
        self.opt.load_state(&o, step)?;
        self.step = step;
        tracing::info!(step, dir = %self.out.display(), "resumed V-JEPA pretraining");
        Ok(())
    }

    fn ema_at(&self, step: usize) -> f64 {
        let (a, b) = self.cfg.train.ema;
        a + (b - a) * (step as f64 / self.cfg.train.steps.max(1) as f64).min(1.0)
    }

    /// One optimisation step on a fresh batch; returns (loss, lr, ema, target std, clip std).
    pub fn train_step(&mut self, frames: &ClipFrames) -> anyhow::Result<(f64, f64, f64, f64, f64)> {
        let t = self.cfg.train.clone();
        let mut rng = Rng::derive(t.seed, self.step as u64, 1);
        let (pixels, views) = frames.sample_clips(&mut rng, t.batch, self.cfg.data.max_gap, &self.dev)?;
        let grid = unimpa_model::vjepa::clip_grid(&self.vcfg, 2, frames.crop, frames.crop);
        let masks: Vec<_> = self.cfg.masks.iter().map(|m| sample_masks(&mut rng, t.batch, grid, m, t.min_context)).collect();
        let one_group = vec![0usize; views.len()];
        let groups = if t.variance_per_view { views.as_slice() } else { one_group.as_slice() };
        let var = (t.variance_weight > 0.0).then_some((t.variance_weight, t.variance_target, groups));
        let (loss, targets) = jepa_loss(&self.encoder, &self.predictor, &self.target, &pixels, &masks, var)?;
        let lv = loss.to_scalar::<f32>()? as f64;
        if !lv.is_finite() {
            bail!("step {}: the JEPA loss is not finite ({lv})", self.step);
        }
        let grads = loss.backward()?;
        let lr = lr_at(self.step, t.lr, t.warmup, t.steps, t.final_lr_ratio);
        self.opt.step(&grads, lr, Some(t.clip_grad))?;
        let m = self.ema_at(self.step);
        ema_update(&self.target_vars, &self.online_enc, m)?;
        self.step += 1;
        Ok((lv, lr, m, token_std(&targets)? as f64, clip_std(&targets, &views)? as f64))
    }

    /// Writes `model/` (HF directory) and `checkpoint/` atomically per file.
    pub fn save(&self) -> anyhow::Result<()> {
        let model = self.out.join(files::MODEL_DIR);
        std::fs::create_dir_all(&model)?;
        let mut hf: Vec<(String, Tensor)> =
            sorted_vars(&self.target_vm).into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
        hf.extend(
            sorted_vars(&self.online)
                .into_iter()
                .filter(|(n, _)| n.starts_with("predictor."))
                .map(|(n, v)| (n, v.as_tensor().clone())),
        );
        let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
        save_safetensors(&model.join("model.safetensors"), &hf, meta)?;
        let mut cj = serde_json::to_value(&self.vcfg)?;
        if let Some(o) = cj.as_object_mut() {
            o.insert("architectures".into(), serde_json::json!(["VJEPA2Model"]));
            o.insert("model_type".into(), serde_json::json!("vjepa2"));
            o.insert("unimpa_pretrain_step".into(), serde_json::json!(self.step));
        }
        std::fs::write(model.join("config.json"), serde_json::to_string_pretty(&cj)?)?;
        let ck = self.out.join(files::CHECKPOINT_DIR);
        std::fs::create_dir_all(&ck)?;
        let dump = |vm: &VarMap| -> Vec<(String, Tensor)> {
            sorted_vars(vm).into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect()
        };
        save_safetensors(&ck.join("online.safetensors"), &dump(&self.online), HashMap::new())?;
        save_safetensors(&ck.join("target.safetensors"), &dump(&self.target_vm), HashMap::new())?;
        save_safetensors(&ck.join("optimizer.safetensors"), &self.opt.state(), HashMap::new())?;
        unimpa_model::train::write_resume_state(&ck, self.step, serde_json::to_value(&self.cfg)?)
    }

    pub fn plot(&self) -> anyhow::Result<()> {
        let text = std::fs::read_to_string(self.out.join(files::METRICS)).unwrap_or_default();
        let pts: Vec<(f64, f64)> = text
            .lines()
            .filter_map(|l| serde_json::from_str::<PretrainMetrics>(l).ok())
            .map(|m| (m.step as f64, m.loss))
            .collect();
        unimpa_plot::loss_curve(&self.out.join(files::LOSS_PLOT), &pts)
    }

    /// Trains up to `until` (default: `train.steps`), logging, checkpointing
    /// every `save_every` steps and at the end. `on_log` sees every line and
    /// returns whether to go on (`false` stops early, with a checkpoint).
    pub fn run(
        &mut self,
        frames: &ClipFrames,
        until: Option<usize>,
        mut on_log: impl FnMut(&PretrainMetrics) -> bool,
    ) -> anyhow::Result<Vec<PretrainMetrics>> {
        let t = self.cfg.train.clone();
        let stop = until.unwrap_or(t.steps).min(t.steps);
        let mut log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.out.join(files::METRICS))
            .with_context(|| format!("opening {}", self.out.join(files::METRICS).display()))?;
        let bar = indicatif::ProgressBar::new(stop as u64);
        bar.set_position(self.step as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("vjepa {bar:30} {pos}/{len} [{elapsed_precise}<{eta_precise}] {msg}")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let mut out = Vec::new();
        let (mut acc, mut n, mut t0) = (0.0, 0usize, Instant::now());
        while self.step < stop {
            let (l, lr, ema, std, cstd) = self.train_step(frames)?;
            acc += l;
            n += 1;
            bar.inc(1);
            if self.step % t.log_every == 0 || self.step == stop {
                let m = PretrainMetrics {
                    step: self.step,
                    loss: acc / n as f64,
                    lr,
                    ema,
                    target_std: std,
                    clip_std: cstd,
                    samples_per_s: (n * t.batch) as f64 / t0.elapsed().as_secs_f64().max(1e-9),
                };
                writeln!(log, "{}", serde_json::to_string(&m)?)?;
                bar.set_message(format!("loss {:.4} clip std {:.3} {:.0} clips/s", m.loss, m.clip_std, m.samples_per_s));
                tracing::debug!(step = m.step, loss = m.loss, "vjepa");
                let go_on = on_log(&m);
                out.push(m);
                (acc, n, t0) = (0.0, 0, Instant::now());
                if !go_on {
                    tracing::info!(step = self.step, "V-JEPA pretraining stopped early");
                    break;
                }
            }
            if self.step % t.save_every == 0 && self.step < stop {
                self.save()?;
                self.plot()?;
            }
        }
        bar.finish();
        self.save()?;
        self.plot()?;
        Ok(out)
    }
}
