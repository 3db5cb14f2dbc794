//! Trains the pi0.5-style baseline on a LeRobot dataset (paper Sec. 3.5,
//! Eq. action_flow_loss): AdamW (b1 0.9, b2 0.95), linear warm-up + cosine
//! decay, global-norm clipping, seeded everything, resumable checkpoints.
//!
//! Frozen work is done once: every frame of every view is decoded and
//! resized to the model's resolution when the trainer starts (the PNG decode
//! would otherwise dominate a CPU step), then batches are cut from memory.
//!
//! A run directory holds `config.yml` (resolved), `stats.json` (the
//! dataset's, for the deploy nodes), `metrics.jsonl` (one line per
//! `log_every` steps: step, loss, lr, grad_norm, samples_per_s, ...),
//! `loss.png` and `checkpoint/{model,optimizer}.safetensors` + `state.json`.
//! Starting again with the same `--out` resumes from the checkpoint: same
//! data order, same noise, same result as an uninterrupted run.

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;
use unimpa_datasets::{BatchSampler, LeRobotDataset, NormMode, Normalizer, SamplerConfig};
use unimpa_model::preprocess::resize_rgb8;
use unimpa_model::run::{files, TrainConfig};
use unimpa_model::tokenizer::WordHashTokenizer;
use unimpa_model::{train, Observation, Policy, Rng};

pub mod plot;

/// One logged line of `metrics.jsonl`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Metrics {
    pub step: usize,
    pub epoch: usize,
    pub loss: f64,
    pub lr: f64,
    pub grad_norm: f64,
    pub samples_per_s: f64,
    pub elapsed_s: f64,
}

pub fn norm_mode(s: &str) -> anyhow::Result<NormMode> {
    Ok(match s {
        "mean_std" => NormMode::MeanStd,
        "quantile" => NormMode::Quantile,
        "identity" => NormMode::Identity,
        other => bail!("normalisation {other:?}: expected mean_std, quantile or identity"),
    })
}

/// Normaliser for `feature` from a LeRobot stats file or dataset.
pub fn normalizer(
    stats: &std::collections::BTreeMap<String, unimpa_datasets::FeatureStats>,
    feature: &str,
    mode: &str,
    origin: &str,
) -> anyhow::Result<Normalizer> {
    let s = stats.get(feature).with_context(|| format!("{origin}: no statistics for feature '{feature}'"))?;
    Ok(Normalizer::from_stats(feature, s, norm_mode(mode)?)?)
}

pub struct Trainer<'a> {
    pub cfg: TrainConfig,
    ds: &'a LeRobotDataset,
    sampler: BatchSampler<'a>,
    /// Per view: every frame resized to S x S RGB8, frame-major.
    frames: Vec<Vec<u8>>,
    state_norm: Normalizer,
    action_norm: Normalizer,
    tokens: Vec<(Vec<u32>, Vec<bool>)>,
    vm: VarMap,
    pub policy: Policy,
    opt: train::AdamW,
    pub step: usize,
    out: PathBuf,
    dev: Device,
}

impl<'a> Trainer<'a> {
    /// Prepares a run in `out` (resuming if it holds a checkpoint).
    pub fn new(cfg: TrainConfig, ds: &'a LeRobotDataset, out: &Path) -> anyhow::Result<Self> {
        let dev = Device::Cpu;
        let m = &cfg.model;
        let d = &cfg.data;
        for v in &d.views {
            if !ds.image_features().contains(&v.as_str()) {
                bail!(
                    "key 'data.views': '{v}' is not an image feature of {} (has: {})",
                    ds.root.display(),
                    ds.image_features().join(", ")
                );
            }
        }
        let origin = ds.root.join("meta/stats.json").display().to_string();
        let state_norm = normalizer(&ds.stats, &d.state, &d.norm, &origin)?;
        let action_norm = normalizer(&ds.stats, &d.action, &d.norm, &origin)?;
        if state_norm.dim() != m.state_dim || action_norm.dim() != m.action_dim {
            bail!(
                "dataset {}: '{}' has {} dims and '{}' {}, the model expects state_dim {} / action_dim {}",
                ds.root.display(),
                d.state,
                state_norm.dim(),
                d.action,
                action_norm.dim(),
                m.state_dim,
                m.action_dim
            );
        }
        let sampler = BatchSampler::new(
            ds,
            SamplerConfig {
                views: d.views.clone(),
                state: d.state.clone(),
                action: d.action.clone(),
                chunk: m.chunk,
                history: 0,
                future: 0,
                batch_size: cfg.train.batch_size,
                seed: cfg.train.seed,
                shuffle: true,
                load_images: false,
            },
        )?;
        let tok = WordHashTokenizer::new(m.text_vocab(), m.max_text_tokens);
        let tokens = ds.tasks.iter().map(|t| {
            let e = tok.encode(t);
            (e.ids, e.valid)
        });
        let tokens = tokens.collect();
        let t0 = Instant::now();
        let s = m.vision.image_size;
        let mut frames = Vec::with_capacity(d.views.len());
        for v in &d.views {
            let mut all = Vec::with_capacity(ds.num_frames() * s * s * 3);
            for i in 0..ds.num_frames() {
                let (w, h, rgb) = ds.image(v, i)?;
                all.extend(resize_rgb8(&rgb, w, h, s).map_err(|e| anyhow::anyhow!("{v} frame {i}: {e}"))?);
            }
            frames.push(all);
        }
        tracing::info!(
            frames = ds.num_frames(),
            views = d.views.len(),
            secs = t0.elapsed().as_secs_f64(),
            "decoded and resized every frame to {s}x{s}"
        );

        let vm = VarMap::new();
        let policy = Policy::new(m, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
        train::seeded_init(&vm, cfg.train.seed)?;
        let opt = train::AdamW::new(&vm, cfg.train.beta1, cfg.train.beta2, 1e-8, cfg.train.weight_decay)?;
        let mut me = Self {
            cfg,
            ds,
            sampler,
            frames,
            state_norm,
            action_norm,
            tokens,
            vm,
            policy,
            opt,
            step: 0,
            out: out.to_path_buf(),
            dev,
        };
        me.prepare_dir()?;
        Ok(me)
    }

    pub fn param_count(&self) -> usize {
        train::param_count(&self.vm)
    }

    fn prepare_dir(&mut self) -> anyhow::Result<()> {
        std::fs::create_dir_all(self.out.join(files::CHECKPOINT_DIR))
            .with_context(|| format!("creating {}", self.out.display()))?;
        let cfg_path = self.out.join(files::CONFIG);
        let model_path = self.out.join(files::MODEL);
        if model_path.exists() {
            let old: TrainConfig = serde_yaml::from_str(
                &std::fs::read_to_string(&cfg_path).with_context(|| format!("reading {}", cfg_path.display()))?,
            )
            .map_err(|e| anyhow::anyhow!("{}: {e}", cfg_path.display()))?;
            if old.model != self.cfg.model || old.data != self.cfg.data {
                bail!("{}: holds a run of another model/data config; use a new --out or the same config", self.out.display());
            }
            let (w, meta) = train::load_safetensors(&model_path, &self.dev)?;
            train::assign_vars(&self.vm, &w, &model_path.display().to_string())?;
            let step: usize = meta
                .get("step")
                .and_then(|s| s.parse().ok())
                .with_context(|| format!("{}: no 'step' metadata", model_path.display()))?;
            let opath = self.out.join(files::OPTIMIZER);
            let (o, _) = train::load_safetensors(&opath, &self.dev)?;
            self.opt.load_state(&o, step).with_context(|| opath.display().to_string())?;
            // Same data order as an uninterrupted run.
            for _ in 0..step {
                self.sampler.next_batch()?;
            }
            self.step = step;
            // Keep only the metrics up to the checkpoint.
            let mpath = self.out.join(files::METRICS);
            if let Ok(text) = std::fs::read_to_string(&mpath) {
                let kept: Vec<&str> = text
                    .lines()
                    .filter(|l| serde_json::from_str::<Metrics>(l).map(|m| m.step <= step).unwrap_or(false))
                    .collect();
                std::fs::write(&mpath, kept.iter().map(|l| format!("{l}\n")).collect::<String>())?;
            }
            tracing::info!(step, "resumed from {}", model_path.display());
        } else {
            std::fs::write(&cfg_path, serde_yaml::to_string(&self.cfg)?)
                .with_context(|| format!("writing {}", cfg_path.display()))?;
            let _ = std::fs::remove_file(self.out.join(files::METRICS));
        }
        let stats_src = self.ds.root.join("meta/stats.json");
        std::fs::copy(&stats_src, self.out.join(files::STATS)).with_context(|| format!("copying {}", stats_src.display()))?;
        Ok(())
    }

    /// The next training batch: observation, normalised action chunks, noise, flow times.
    fn batch(&mut self) -> anyhow::Result<(Observation, Tensor, Tensor, Tensor)> {
        let m = &self.cfg.model;
        let samples = self.sampler.next_batch()?;
        let b = samples.len();
        let s = m.vision.image_size;
        let px = s * s * 3;
        let mut images = Vec::with_capacity(b * m.views * px);
        let (mut text, mut text_valid) = (Vec::new(), Vec::new());
        let mut state = Vec::with_capacity(b * m.state_dim);
        let mut actions = Vec::with_capacity(b * m.chunk * m.action_dim);
        for smp in &samples {
            for view in &self.frames {
                let f = &view[smp.index * px..(smp.index + 1) * px];
                // HWC u8 -> CHW [-1, 1]
                for c in 0..3 {
                    images.extend((0..s * s).map(|i| f32::from(f[i * 3 + c]) / 127.5 - 1.0));
                }
            }
            let ti = self.ds.task_index.get(smp.index).copied().unwrap_or(0).max(0) as usize;
            let (ids, valid) =
                self.tokens.get(ti).with_context(|| format!("frame {}: task_index {ti} has no task text", smp.index))?;
            text.extend_from_slice(ids);
            text_valid.extend_from_slice(valid);
            let mut st = smp.state.clone();
            self.state_norm.normalize(&mut st);
            state.extend(st);
            let mut a = smp.action_chunk.clone();
            for row in a.chunks_mut(m.action_dim) {
                self.action_norm.normalize(row);
            }
            actions.extend(a);
        }
        let mut rng = Rng::derive(self.cfg.train.seed, self.step as u64, 1);
        let noise = rng.normals(b * m.chunk * m.action_dim);
        let rho: Vec<f32> = (0..b).map(|_| rng.flow_time()).collect();
        let dev = &self.dev;
        let obs = Observation {
            images: Tensor::from_vec(images, (b, m.views, 3, s, s), dev)?,
            text,
            text_valid,
            state: Tensor::from_vec(state, (b, m.state_dim), dev)?,
        };
        Ok((
            obs,
            Tensor::from_vec(actions, (b, m.chunk, m.action_dim), dev)?,
            Tensor::from_vec(noise, (b, m.chunk, m.action_dim), dev)?,
            Tensor::from_vec(rho, b, dev)?,
        ))
    }

    /// One optimiser step; returns (loss, grad norm before clipping, lr).
    pub fn train_step(&mut self) -> anyhow::Result<(f64, f64, f64)> {
        let t = &self.cfg.train;
        let lr = train::lr_at(self.step, t.lr, t.warmup, t.steps, t.final_lr_ratio);
        let clip = (t.grad_clip > 0.0).then_some(t.grad_clip);
        let (obs, actions, noise, rho) = self.batch()?;
        let loss = self.policy.flow_loss(&obs, &actions, &noise, &rho)?;
        let lv = loss.to_scalar::<f32>()? as f64;
        if !lv.is_finite() {
            bail!("step {}: loss is {lv}", self.step);
        }
        let grads = loss.backward()?;
        let gn = self.opt.step(&grads, lr, clip)?;
        self.step += 1;
        Ok((lv, gn, lr))
    }

    pub fn save_checkpoint(&self) -> anyhow::Result<()> {
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), "unimpa-policy".to_string());
        meta.insert("step".to_string(), self.step.to_string());
        meta.insert("config".to_string(), serde_yaml::to_string(&self.cfg.model)?);
        let weights: Vec<(String, Tensor)> =
            train::sorted_vars(&self.vm).into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
        let mut ometa = HashMap::new();
        ometa.insert("step".to_string(), self.step.to_string());
        // Optimizer first: a crash between the two writes leaves an older model with newer
        // moments rather than the reverse; the model file's step is the one resumed from.
        train::save_safetensors(&self.out.join(files::OPTIMIZER), &self.opt.state(), ometa)?;
        train::save_safetensors(&self.out.join(files::MODEL), &weights, meta)?;
        let state = serde_json::json!({"step": self.step, "epoch": self.sampler.epoch, "params": self.param_count()});
        std::fs::write(self.out.join(files::STATE), serde_json::to_string_pretty(&state)?)?;
        Ok(())
    }

    /// Trains to `train.steps` (or stops early at `until`, checkpointed, for a
    /// later resume), logging, checkpointing and plotting along the way.
    pub fn run(&mut self, until: Option<usize>) -> anyhow::Result<Vec<Metrics>> {
        let total = self.cfg.train.steps;
        let stop = until.unwrap_or(total).min(total);
        let log_every = self.cfg.train.log_every.max(1);
        let ckpt_every = self.cfg.train.checkpoint_every.max(1);
        let bs = self.cfg.train.batch_size;
        let mpath = self.out.join(files::METRICS);
        let mut mfile = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&mpath)
            .with_context(|| format!("opening {}", mpath.display()))?;
        let bar = indicatif::ProgressBar::new(total as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} train [{bar:30}] {pos}/{len} steps {msg} ({elapsed} / eta {eta})")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_position(self.step as u64);
        tracing::info!(
            params = self.param_count(),
            frames = self.ds.num_frames(),
            batch = bs,
            steps = total,
            start = self.step,
            "training"
        );
        let start = Instant::now();
        let mut window = Instant::now();
        let (mut acc, mut n, mut gacc) = (0f64, 0usize, 0f64);
        let mut out = Vec::new();
        while self.step < stop {
            let (loss, gn, lr) = self.train_step()?;
            acc += loss;
            gacc += gn;
            n += 1;
            bar.inc(1);
            if self.step % log_every == 0 || self.step == stop {
                let secs = window.elapsed().as_secs_f64().max(1e-9);
                let m = Metrics {
                    step: self.step,
                    epoch: self.sampler.epoch,
                    loss: acc / n as f64,
                    lr,
                    grad_norm: gacc / n as f64,
                    samples_per_s: (n * bs) as f64 / secs,
                    elapsed_s: start.elapsed().as_secs_f64(),
                };
                writeln!(mfile, "{}", serde_json::to_string(&m)?)?;
                bar.set_message(format!("loss {:.4} lr {:.2e} {:.1} samples/s", m.loss, m.lr, m.samples_per_s));
                if bar.is_hidden() {
                    tracing::info!(
                        step = m.step,
                        loss = m.loss,
                        lr = m.lr,
                        grad_norm = m.grad_norm,
                        samples_per_s = m.samples_per_s,
                        "train"
                    );
                }
                out.push(m);
                (acc, n, gacc) = (0.0, 0, 0.0);
                window = Instant::now();
            }
            if self.step % ckpt_every == 0 || self.step == stop {
                self.save_checkpoint()?;
                self.plot()?;
            }
        }
        bar.finish();
        Ok(out)
    }

    pub fn plot(&self) -> anyhow::Result<()> {
        let text = std::fs::read_to_string(self.out.join(files::METRICS)).unwrap_or_default();
        let pts: Vec<(f64, f64)> =
            text.lines().filter_map(|l| serde_json::from_str::<Metrics>(l).ok()).map(|m| (m.step as f64, m.loss)).collect();
        plot::loss_curve(&self.out.join(files::LOSS_PLOT), &pts)
    }
}
