//! `memory-trainer`: stage 1 of UniMPA (paper Sec. "Transition-Aligned
//! Bidirectional Memory Pretraining", Supp. Table training_configuration):
//! the memory encoders are trained with L_bank = L_rec + lambda_ret L_ret +
//! lambda_pair L_pair by truncated backpropagation through time, then a
//! bank is built from a dataset with the frozen encoders.
//!
//! TBPTT: `lanes` sequences run side by side; each lane walks one episode
//! from its first frame in windows of `window` (8) steps, carrying the
//! detached Mamba state from one window to the next, and starts a fresh
//! episode (zero state) when fewer than `window` frames remain.
//!
//! A run directory holds `config.yml`, `memory.safetensors` (weights, with
//! the memory config, views and action normalisation in its metadata),
//! `metrics.jsonl`, `loss.png`, and `checkpoint/` (optimizer, step) to resume.

pub mod eval;
pub mod node;
#[doc(hidden)]
pub mod testing;

use anyhow::{bail, Context};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;
use unimpa_datasets::{LeRobotDataset, NormMode, Normalizer};
use unimpa_model::bank::{AppendEntries, Bank, BankAppender, BankLayout, Entry};
use unimpa_model::mamba::init_ssm;
use unimpa_model::memory::{bank_loss, MemoryConfig, MemoryModel, MemoryState, Objective, Target, Targets, Window};
use unimpa_model::train::{load_safetensors, lr_at, save_safetensors, seeded_init, sorted_vars, AdamW};
use unimpa_model::Rng;
use vjepa_encoder::cache::FeatureCache;

pub mod files {
    pub const CONFIG: &str = "config.yml";
    pub const WEIGHTS: &str = "memory.safetensors";
    pub const METRICS: &str = "metrics.jsonl";
    pub const LOSS_PLOT: &str = "loss.png";
    pub const CHECKPOINT_DIR: &str = "checkpoint";
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSection {
    /// Camera views, in order (each must be in the feature cache).
    pub views: Vec<String>,
    /// Feature cache model id (`<dataset>/features/vjepa-<id>`); the only one when unset.
    #[serde(default)]
    pub features: Option<String>,
    /// Every `holdout_every`-th episode (index % n == n - 1) is held out of
    /// training and of the bank, for the evaluation. 0 = none.
    #[serde(default = "default_holdout")]
    pub holdout_every: usize,
}

fn default_holdout() -> usize {
    5
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSection {
    pub steps: usize,
    /// Sequences per batch B (the paper's batch size).
    pub lanes: usize,
    /// TBPTT window (paper: 8).
    #[serde(default = "default_window")]
    pub window: usize,
    /// AdamW, beta (0.9, 0.95) as in the paper.
    pub lr: f64,
    #[serde(default)]
    pub warmup: usize,
    #[serde(default = "default_final")]
    pub final_lr_ratio: f64,
    #[serde(default)]
    pub weight_decay: f64,
    #[serde(default = "default_clip")]
    pub clip_grad: f64,
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "default_log")]
    pub log_every: usize,
    #[serde(default)]
    pub save_every: usize,
}

fn default_window() -> usize {
    8
}
fn default_final() -> f64 {
    1.0
}
fn default_clip() -> f64 {
    1.0
}
fn default_log() -> usize {
    10
}

/// A stage-1 run config (`configs/train/memory-*.yml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage1Config {
    /// `preset` plus any [`MemoryConfig`] field to override.
    pub model: serde_yaml::Value,
    pub data: DataSection,
    pub train: TrainSection,
    #[serde(default)]
    pub objective: Objective,
}

impl Stage1Config {
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        Self::from_yaml(&text, &path.display().to_string())
    }

    pub fn from_yaml(text: &str, origin: &str) -> anyhow::Result<Self> {
        let c: Self = serde_yaml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        c.memory_config().with_context(|| format!("{origin}: key 'model'"))?;
        let t = &c.train;
        if t.lanes == 0 || t.window == 0 || t.steps == 0 {
            bail!("{origin}: train.steps, train.lanes and train.window must be positive");
        }
        if !(t.lr > 0.0 && t.lr.is_finite()) {
            bail!("{origin}: train.lr must be a positive number, got {}", t.lr);
        }
        if c.data.views.is_empty() {
            bail!("{origin}: data.views must name at least one camera view");
        }
        Ok(c)
    }

    /// The memory config: the preset with the overrides merged in.
    pub fn memory_config(&self) -> anyhow::Result<MemoryConfig> {
        let preset = self.model.get("preset").and_then(|p| p.as_str()).unwrap_or("small");
        let base = serde_yaml::to_value(MemoryConfig::preset(preset)?)?;
        let mut over = self.model.clone();
        if let serde_yaml::Value::Mapping(m) = &mut over {
            m.remove("preset");
        }
        let merged = unimpa_model::config::merge(base, over);
        let c: MemoryConfig = serde_yaml::from_value(merged).map_err(|e| anyhow::anyhow!("memory config: {e}"))?;
        c.validate()?;
        Ok(c)
    }
}

/// Every frame of a dataset in the form the memory encoders read: V-JEPA
/// features, image patches in [0, 1], normalised actions.
pub struct MemoryData {
    pub cfg: MemoryConfig,
    pub views: Vec<String>,
    /// `(first frame, end frame, episode_index)` per episode.
    pub episodes: Vec<(usize, usize, u64)>,
    pub norm: Normalizer,
    features: Vec<f32>,
    patches: Vec<f32>,
    actions: Vec<f32>,
    raw_actions: Vec<f32>,
    holdout_every: usize,
}

pub use unimpa_model::pixel::{patchify, unpatchify_rgb8};

impl MemoryData {
    pub fn build(ds: &LeRobotDataset, cache: &FeatureCache, cfg: &MemoryConfig, data: &DataSection) -> anyhow::Result<Self> {
        let t0 = Instant::now();
        ds.require_image_features(&data.views, "key 'data.views'").map_err(anyhow::Error::msg)?;
        let origin = cache.dir.display().to_string();
        let mut view_idx = Vec::new();
        for v in &data.views {
            let Some(i) = cache.meta.views.iter().position(|c| c == v) else {
                bail!("{origin}: view '{v}' (data.views) is not in the feature cache (it has {:?})", cache.meta.views);
            };
            view_idx.push(i);
        }
        if (cache.meta.tokens, cache.meta.dim) != (cfg.feature_tokens, cfg.feature_dim) || data.views.len() != cfg.views {
            bail!(
                "{origin}: features are {} views x {} tokens x {} dims, the memory config expects {} x {} x {} \
                 (set model.views / feature_tokens / feature_dim)",
                data.views.len(),
                cache.meta.tokens,
                cache.meta.dim,
                cfg.views,
                cfg.feature_tokens,
                cfg.feature_dim
            );
        }
        if cache.meta.frames != ds.num_frames() {
            bail!("{origin}: cache has {} frames, the dataset {}", cache.meta.frames, ds.num_frames());
        }
        let (adim, actions) = ds.column("action").context("the dataset has no 'action' feature")?;
        if adim != cfg.action_dim {
            bail!("dataset actions have {adim} dims, the memory config's action_dim is {}", cfg.action_dim);
        }
        let stats = ds.stats.get("action").context("the dataset's stats have no 'action' entry")?;
        let norm = Normalizer::from_stats("action", stats, NormMode::MeanStd)?;
        let mut normed = actions.to_vec();
        for row in normed.chunks_exact_mut(adim) {
            norm.normalize(row);
        }
        let n = ds.num_frames();
        let (fl, s, p) = (cfg.feature_tokens * cfg.feature_dim, cfg.image_size, cfg.patch_size);
        let mut features = Vec::with_capacity(n * cfg.views * fl);
        let mut patches = Vec::with_capacity(n * cfg.views * 3 * s * s);
        for i in 0..n {
            for (vi, &ci) in view_idx.iter().enumerate() {
                features.extend_from_slice(cache.view(i, ci).context("feature cache frame out of range")?);
                let (w, h, rgb) = ds.image(&data.views[vi], i)?;
                let px = unimpa_model::preprocess::rgb8_to_pixels(&rgb, w, h, s)
                    .map_err(|e| anyhow::anyhow!("{} frame {i}: {e}", data.views[vi]))?;
                patches.extend(patchify(&px, s, p));
            }
        }
        let episodes = ds.episodes.iter().map(|e| (e.from, e.to, e.episode_index as u64)).collect();
        tracing::info!(frames = n, views = cfg.views, secs = t0.elapsed().as_secs_f64(), "memory data ready");
        Ok(Self {
            cfg: cfg.clone(),
            views: data.views.clone(),
            episodes,
            norm,
            features,
            patches,
            actions: normed,
            raw_actions: actions.to_vec(),
            holdout_every: data.holdout_every,
        })
    }

    /// Opens the dataset and its feature cache and builds the data.
    pub fn open(dataset: &Path, cfg: &MemoryConfig, data: &DataSection) -> anyhow::Result<Self> {
        let ds = LeRobotDataset::open(dataset)?;
        let cache = FeatureCache::open_for(dataset, data.features.as_deref())?;
        Self::build(&ds, &cache, cfg, data)
    }

    pub fn is_heldout(&self, ep: usize) -> bool {
        let n = self.holdout_every;
        n > 0 && self.episodes[ep].2 as usize % n == n - 1
    }

    /// Episodes (positions) used for training and the bank / held out.
    pub fn split(&self) -> (Vec<usize>, Vec<usize>) {
        (0..self.episodes.len()).partition(|&e| !self.is_heldout(e))
    }

    fn len(&self, ep: usize) -> usize {
        self.episodes[ep].1 - self.episodes[ep].0
    }

    /// `H_t` `[M, D]` normalised: the actions before `t`, zero before the episode start.
    pub fn history(&self, ep: usize, t: usize) -> Vec<f32> {
        let (m, d) = (self.cfg.history, self.cfg.action_dim);
        let from = self.episodes[ep].0;
        let mut out = vec![0f32; m * d];
        for i in 0..m {
            if let Some(s) = (t + i).checked_sub(m) {
                out[i * d..(i + 1) * d].copy_from_slice(&self.actions[(from + s) * d..(from + s + 1) * d]);
            }
        }
        out
    }

    /// `A_t` `[K, D]`: actions from `t`, the last one repeated past the end
    /// (LeRobot's padding). `raw` picks robot units over normalised.
    pub fn chunk(&self, ep: usize, t: usize, raw: bool) -> Vec<f32> {
        let (k, d) = (self.cfg.chunk, self.cfg.action_dim);
        let (from, len) = (self.episodes[ep].0, self.len(ep));
        let src = if raw { &self.raw_actions } else { &self.actions };
        (0..k)
            .flat_map(|i| {
                let f = from + (t + i).min(len - 1);
                src[f * d..(f + 1) * d].iter().copied()
            })
            .collect()
    }

    /// The `K` executed actions before `t` (current-state reconstruction target).
    fn past_chunk(&self, ep: usize, t: usize) -> Vec<f32> {
        let (k, d) = (self.cfg.chunk, self.cfg.action_dim);
        let from = self.episodes[ep].0;
        (0..k)
            .flat_map(|i| match (t + i).checked_sub(k) {
                Some(s) => self.actions[(from + s) * d..(from + s + 1) * d].to_vec(),
                None => vec![0.0; d],
            })
            .collect()
    }

    fn frame_patches(&self, f: usize) -> &[f32] {
        let n = self.cfg.views * self.cfg.visual_tokens() * self.cfg.patch_dim();
        &self.patches[f * n..(f + 1) * n]
    }

    /// Inputs and targets for `T` steps from `(episode, t0)` of every lane.
    pub fn window(&self, lanes: &[(usize, usize)], t: usize, target: Target, dev: &Device) -> anyhow::Result<(Window, Targets)> {
        let c = &self.cfg;
        let b = lanes.len();
        let fl = c.views * c.feature_tokens * c.feature_dim;
        let (mut feats, mut pat, mut hist, mut tp, mut ta) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &(ep, t0) in lanes {
            let (from, len) = (self.episodes[ep].0, self.len(ep));
            if t0 + t > len {
                bail!("window {t0}..{} beyond episode {ep} of {len} frames", t0 + t);
            }
            for s in t0..t0 + t {
                let f = from + s;
                feats.extend_from_slice(&self.features[f * fl..(f + 1) * fl]);
                pat.extend_from_slice(self.frame_patches(f));
                hist.extend(self.history(ep, s));
                match target {
                    Target::Future => {
                        tp.extend_from_slice(self.frame_patches(from + (s + c.horizon).min(len - 1)));
                        ta.extend(self.chunk(ep, s, false));
                    }
                    Target::Current => {
                        tp.extend_from_slice(self.frame_patches(f));
                        ta.extend(self.past_chunk(ep, s));
                    }
                }
            }
        }
        let (v, tv, pd) = (c.views, c.visual_tokens(), c.patch_dim());
        let w = Window {
            features: Tensor::from_vec(feats, (b, t, v, c.feature_tokens, c.feature_dim), dev)?,
            patches: Tensor::from_vec(pat, (b, t, v, tv, pd), dev)?,
            history: Tensor::from_vec(hist, (b, t, c.history, c.action_dim), dev)?,
        };
        let tg = Targets {
            patches: Tensor::from_vec(tp, (b, t, v, tv, pd), dev)?,
            actions: Tensor::from_vec(ta, (b, t, c.chunk, c.action_dim), dev)?,
        };
        Ok((w, tg))
    }

    /// A whole episode as one window (B = 1, T = its length).
    pub fn episode_window(&self, ep: usize, target: Target, dev: &Device) -> anyhow::Result<(Window, Targets)> {
        self.window(&[(ep, 0)], self.len(ep), target, dev)
    }
}

/// One log line of `metrics.jsonl`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Stage1Metrics {
    pub step: usize,
    pub loss: f32,
    pub rec: f32,
    pub ret: f32,
    pub pair: f32,
    pub rec_visual: f32,
    pub rec_action: f32,
    pub ret_visual: f32,
    pub ret_action: f32,
    pub proposer: f32,
    pub lr: f64,
    pub grad_norm: f64,
    pub entries_per_s: f64,
}

/// Trained memory encoders + proposer loaded from a run directory.
pub struct LoadedMemory {
    pub cfg: MemoryConfig,
    pub model: MemoryModel,
    pub views: Vec<String>,
    pub norm: Normalizer,
    /// FNV-1a of the weights file: names the encoders in bank headers.
    pub id: String,
    pub step: usize,
}

fn meta_norm(norm: &Normalizer) -> String {
    serde_json::json!({"lo": norm.lo, "scale": norm.scale}).to_string()
}

impl LoadedMemory {
    /// Loads `dir/memory.safetensors` (or that file itself).
    pub fn load(path: &Path, dev: &Device) -> anyhow::Result<Self> {
        let file = if path.is_dir() { path.join(files::WEIGHTS) } else { path.to_path_buf() };
        let (tensors, meta) = load_safetensors(&file, dev)?;
        let origin = file.display().to_string();
        let get = |k: &str| meta.get(k).with_context(|| format!("{origin}: metadata has no '{k}' (not a memory checkpoint?)"));
        let cfg: MemoryConfig =
            serde_json::from_str(get("memory_config")?).map_err(|e| anyhow::anyhow!("{origin}: memory_config: {e}"))?;
        cfg.validate()?;
        let views: Vec<String> = serde_json::from_str(get("views")?).map_err(|e| anyhow::anyhow!("{origin}: views: {e}"))?;
        let n: serde_json::Value = serde_json::from_str(get("action_norm")?)?;
        let vecf = |k: &str| -> anyhow::Result<Vec<f32>> {
            n[k].as_array()
                .with_context(|| format!("{origin}: action_norm.{k}"))?
                .iter()
                .map(|x| x.as_f64().map(|v| v as f32).with_context(|| format!("{origin}: action_norm.{k}")))
                .collect()
        };
        let norm = Normalizer { mode: NormMode::MeanStd, lo: vecf("lo")?, scale: vecf("scale")? };
        if norm.lo.len() != cfg.action_dim || norm.scale.len() != cfg.action_dim {
            bail!("{origin}: action_norm has {} dims, the config {}", norm.lo.len(), cfg.action_dim);
        }
        let step = get("step")?.parse().unwrap_or(0);
        // Frozen after stage 1: checked against the variables, then built over plain tensors (no ops recorded).
        let vm = VarMap::new();
        MemoryModel::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, dev))?;
        unimpa_model::train::assign_vars(&vm, &tensors, &origin)?;
        let model = MemoryModel::new(&cfg, unimpa_model::train::inference_builder(&vm, dev)?)?;
        let bytes = std::fs::read(&file)?;
        let id = format!("{:016x}", unimpa_model::fnv1a(unimpa_model::FNV_OFFSET, &bytes));
        Ok(Self { cfg, model, views, norm, id, step })
    }
}

struct Lane {
    ep: usize,
    t: usize,
}

/// Stage-1 training state.
pub struct MemoryTrainer {
    pub cfg: Stage1Config,
    pub mcfg: MemoryConfig,
    dev: Device,
    vm: VarMap,
    pub model: MemoryModel,
    opt: AdamW,
    lanes: Vec<Lane>,
    state: Option<MemoryState>,
    rng: Rng,
    pub step: usize,
    out: PathBuf,
}

impl MemoryTrainer {
    /// A new run in `out`, or the resumed one there.
    pub fn new(cfg: Stage1Config, out: &Path) -> anyhow::Result<Self> {
        let mcfg = cfg.memory_config()?;
        let dev = Device::Cpu;
        let vm = VarMap::new();
        let model = MemoryModel::new(&mcfg, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
        seeded_init(&vm, cfg.train.seed)?;
        init_ssm(&vm, &mcfg.mamba(), cfg.train.seed)?;
        let opt = AdamW::new(&vm, 0.9, 0.95, 1e-8, cfg.train.weight_decay)?;
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let rng = Rng::derive(cfg.train.seed, 0x6c616e65, 0);
        let mut me =
            Self { cfg, mcfg, dev, vm, model, opt, lanes: Vec::new(), state: None, rng, step: 0, out: out.to_path_buf() };
        me.resume()?;
        std::fs::write(out.join(files::CONFIG), serde_yaml::to_string(&me.cfg)?)?;
        Ok(me)
    }

    pub fn param_count(&self) -> usize {
        unimpa_model::train::param_count(&self.vm)
    }

    fn resume(&mut self) -> anyhow::Result<()> {
        let ck = self.out.join(files::CHECKPOINT_DIR);
        let Some(step) = unimpa_model::train::read_resume_step(&ck, &serde_json::to_value(&self.cfg)?, &self.out)? else {
            return Ok(());
        };
        let w = self.out.join(files::WEIGHTS);
        let (t, _) = load_safetensors(&w, &self.dev)?;
        unimpa_model::train::assign_vars(&self.vm, &t, &w.display().to_string())?;
        let (o, _) = load_safetensors(&ck.join("optimizer.safetensors"), &self.dev)?;
        self.opt.load_state(&o, step)?;
        self.step = step;
        // Lanes restart at episode starts from a generator derived from the step.
        self.rng = Rng::derive(self.cfg.train.seed, 0x6c616e65, step as u64);
        tracing::info!(step, dir = %self.out.display(), "resumed memory pretraining");
        Ok(())
    }

    /// Advances each lane to its next window; returns which lanes restarted.
    fn next_windows(&mut self, data: &MemoryData, train: &[usize]) -> anyhow::Result<(Vec<(usize, usize)>, Vec<bool>)> {
        let t = self.cfg.train.window;
        let usable: Vec<usize> = train.iter().copied().filter(|&e| data.len(e) >= t).collect();
        if usable.is_empty() {
            bail!("no training episode has the {t} frames a TBPTT window needs");
        }
        while self.lanes.len() < self.cfg.train.lanes {
            self.lanes.push(Lane { ep: usize::MAX, t: 0 });
        }
        let mut reset = Vec::with_capacity(self.lanes.len());
        for lane in &mut self.lanes {
            let fresh = lane.ep == usize::MAX || lane.t + t > data.len(lane.ep);
            if fresh {
                lane.ep = usable[(self.rng.next_u64() % usable.len() as u64) as usize];
                lane.t = 0;
            }
            reset.push(fresh);
        }
        Ok((self.lanes.iter().map(|l| (l.ep, l.t)).collect(), reset))
    }

    /// Zeroes the recurrent state of restarted lanes.
    fn masked_state(&self, reset: &[bool]) -> anyhow::Result<Option<MemoryState>> {
        let Some(s) = &self.state else { return Ok(None) };
        if reset.iter().all(|r| *r) {
            return Ok(None);
        }
        let mask = |per: usize| -> anyhow::Result<Tensor> {
            let v: Vec<f32> = reset.iter().flat_map(|&r| std::iter::repeat_n(if r { 0.0 } else { 1.0 }, per)).collect();
            Ok(Tensor::from_vec(v, (reset.len() * per, 1, 1), &self.dev)?)
        };
        let apply = |st: &unimpa_model::mamba::State, m: &Tensor| -> anyhow::Result<unimpa_model::mamba::State> {
            Ok(unimpa_model::mamba::State {
                conv: st.conv.iter().map(|c| c.broadcast_mul(m)).collect::<candle_core::Result<_>>()?,
                ssm: st.ssm.iter().map(|c| c.broadcast_mul(m)).collect::<candle_core::Result<_>>()?,
            })
        };
        let mv = mask(self.mcfg.visual_tokens())?;
        let ma = mask(self.mcfg.history)?;
        Ok(Some(MemoryState {
            visual: s.visual.iter().map(|v| apply(v, &mv)).collect::<anyhow::Result<_>>()?,
            action: apply(&s.action, &ma)?,
        }))
    }

    pub fn train_step(&mut self, data: &MemoryData, train: &[usize]) -> anyhow::Result<Stage1Metrics> {
        let t0 = Instant::now();
        let tc = self.cfg.train.clone();
        let obj = self.cfg.objective.clone();
        let (lanes, reset) = self.next_windows(data, train)?;
        let (w, tg) = data.window(&lanes, tc.window, obj.target, &self.dev)?;
        let init = self.masked_state(&reset)?;
        let (enc, state) = self.model.encoders.forward(&w, init.as_ref(), obj.temporal)?;
        let l = bank_loss(&self.model.encoders, &enc, &tg, &obj)?;
        // The proposer learns to map the retrieval to the future chunk, whatever the target switch.
        let future = if obj.target == Target::Future {
            tg.actions.clone()
        } else {
            data.window(&lanes, tc.window, Target::Future, &self.dev)?.1.actions
        };
        let prop = self.model.proposer_loss(&enc, &w.history, &future)?;
        let total = (&l.total + &prop)?;
        let loss = total.to_scalar::<f32>()?;
        if !loss.is_finite() {
            bail!("step {}: L_bank is not finite ({loss})", self.step);
        }
        let grads = total.backward()?;
        let lr = lr_at(self.step, tc.lr, tc.warmup, tc.steps, tc.final_lr_ratio);
        let grad_norm = self.opt.step(&grads, lr, Some(tc.clip_grad))?;
        self.state = Some(state.detach());
        for lane in &mut self.lanes {
            lane.t += tc.window;
        }
        self.step += 1;
        let secs = t0.elapsed().as_secs_f64().max(1e-9);
        Ok(Stage1Metrics {
            step: self.step,
            loss: l.total.to_scalar::<f32>()?,
            rec: l.rec,
            ret: l.ret,
            pair: l.pair,
            rec_visual: l.rec_visual,
            rec_action: l.rec_action,
            ret_visual: l.ret_visual,
            ret_action: l.ret_action,
            proposer: prop.to_scalar::<f32>()?,
            lr,
            grad_norm,
            entries_per_s: (tc.lanes * tc.window) as f64 / secs,
        })
    }

    /// Weights (+ config, views, normalisation in the metadata) and the optimizer.
    pub fn save(&self, data: &MemoryData) -> anyhow::Result<()> {
        let tensors: Vec<(String, Tensor)> = sorted_vars(&self.vm).into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
        let meta = HashMap::from([
            ("memory_config".to_string(), serde_json::to_string(&self.mcfg)?),
            ("views".to_string(), serde_json::to_string(&data.views)?),
            ("action_norm".to_string(), meta_norm(&data.norm)),
            ("step".to_string(), self.step.to_string()),
        ]);
        save_safetensors(&self.out.join(files::WEIGHTS), &tensors, meta)?;
        let ck = self.out.join(files::CHECKPOINT_DIR);
        std::fs::create_dir_all(&ck)?;
        save_safetensors(&ck.join("optimizer.safetensors"), &self.opt.state(), HashMap::new())?;
        unimpa_model::train::write_resume_state(&ck, self.step, serde_json::to_value(&self.cfg)?)
    }

    fn plot(&self) -> anyhow::Result<()> {
        let text = std::fs::read_to_string(self.out.join(files::METRICS)).unwrap_or_default();
        let pts: Vec<(f64, f64)> = text
            .lines()
            .filter_map(|l| serde_json::from_str::<Stage1Metrics>(l).ok())
            .map(|m| (m.step as f64, m.loss as f64))
            .collect();
        unimpa_plot::loss_curve(&self.out.join(files::LOSS_PLOT), &pts)
    }

    /// Trains to `train.steps` (or `until`), logging every `log_every` steps to
    /// `metrics.jsonl` and `on_log` (return false to stop early, checkpointing).
    pub fn run(
        &mut self,
        data: &MemoryData,
        until: Option<usize>,
        mut on_log: impl FnMut(&Stage1Metrics) -> bool,
    ) -> anyhow::Result<()> {
        use std::io::Write;
        let (train, _) = data.split();
        let end = until.unwrap_or(self.cfg.train.steps).min(self.cfg.train.steps);
        let mut log = std::fs::OpenOptions::new().create(true).append(true).open(self.out.join(files::METRICS))?;
        let bar = indicatif::ProgressBar::new(end as u64);
        bar.set_position(self.step as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("stage 1 {bar:30} {pos}/{len} {msg} [{elapsed_precise}<{eta_precise}]")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        let le = self.cfg.train.log_every.max(1);
        while self.step < end {
            let m = self.train_step(data, &train)?;
            bar.set_position(self.step as u64);
            if self.step % le == 0 || self.step == end {
                writeln!(log, "{}", serde_json::to_string(&m)?)?;
                bar.set_message(format!("L_bank {:.4} rec {:.4} ret {:.4} pair {:.3}", m.loss, m.rec, m.ret, m.pair));
                tracing::info!(
                    step = m.step,
                    loss = m.loss,
                    rec = m.rec,
                    ret = m.ret,
                    pair = m.pair,
                    proposer = m.proposer,
                    "stage 1"
                );
                if !on_log(&m) {
                    self.save(data)?;
                    self.plot()?;
                    return Ok(());
                }
            }
            let se = self.cfg.train.save_every;
            if se > 0 && self.step % se == 0 {
                self.save(data)?;
                self.plot()?;
            }
        }
        bar.finish();
        self.save(data)?;
        self.plot()?;
        Ok(())
    }
}

/// Encodes whole episodes with the frozen encoders: one entry per frame.
pub fn encode_episode(mem: &LoadedMemory, data: &MemoryData, ep: usize, temporal: bool) -> anyhow::Result<Vec<Entry>> {
    encode_episode_as(mem, data, ep, temporal, data.episodes[ep].2)
}

fn encode_episode_as(mem: &LoadedMemory, data: &MemoryData, ep: usize, temporal: bool, id: u64) -> anyhow::Result<Vec<Entry>> {
    let dev = Device::Cpu;
    let (w, _) = data.episode_window(ep, Target::Future, &dev)?;
    let (e, _) = mem.model.encoders.forward(&w, None, temporal)?;
    let c = &mem.cfg;
    let t = w.features.dim(1)?;
    let flat = |x: &Tensor| -> anyhow::Result<Vec<f32>> { Ok(x.flatten_all()?.to_vec1::<f32>()?) };
    let (kv, uv, ka, ua) = (flat(&e.keys_v)?, flat(&e.values_v)?, flat(&e.keys_a)?, flat(&e.values_a)?);
    let (nkv, nuv, nka, nua) = (c.views * c.d_m, c.views * c.visual_tokens() * c.d_m, c.d_m, c.history * c.d_m);
    Ok((0..t)
        .map(|s| Entry {
            episode: id,
            t: s as u32,
            keys_v: kv[s * nkv..(s + 1) * nkv].to_vec(),
            values_v: uv[s * nuv..(s + 1) * nuv].to_vec(),
            key_a: ka[s * nka..(s + 1) * nka].to_vec(),
            value_a: ua[s * nua..(s + 1) * nua].to_vec(),
            chunk: data.chunk(ep, s, true),
        })
        .collect())
}

/// Builds (or extends) the bank at `path` from `episodes`: one durable append
/// per episode, so an interrupted build resumes at the first missing episode.
pub fn build_bank(
    mem: &LoadedMemory,
    data: &MemoryData,
    episodes: &[usize],
    path: &Path,
    temporal: bool,
) -> anyhow::Result<Bank> {
    build_bank_with_offset(mem, data, episodes, path, temporal, 0)
}

/// [`build_bank`] with bank episode ids = the dataset's `episode_index +
/// episode_offset`, so finished rollouts recorded as a new dataset can be
/// appended to the bank of the demonstrations without retraining (the
/// paper's asynchronous memory construction).
pub fn build_bank_with_offset(
    mem: &LoadedMemory,
    data: &MemoryData,
    episodes: &[usize],
    path: &Path,
    temporal: bool,
    episode_offset: u64,
) -> anyhow::Result<Bank> {
    let mut bank = if path.exists() {
        let b = Bank::open(path)?;
        check_encoders(path, &b.header, mem)?;
        b
    } else {
        Bank::create(path, BankLayout::from_config(&mem.cfg), &mem.id, &data.views)?
    };
    let have = bank.episode_ids();
    append_episodes(&mut bank, &have, mem, data, episodes, temporal, episode_offset)?;
    tracing::info!(entries = bank.len(), episodes = bank.episode_ids().len(), bank = %path.display(), "bank ready");
    Ok(bank)
}

/// [`build_bank_with_offset`] without holding the bank: each episode's entries are
/// appended to the file as they are encoded (a [`BankAppender`]), so building a bank
/// costs the dataset's frames, not the frames plus the bank (which a loaded [`Bank`]
/// holds about twice; 83,532 frames were killed for memory at 17 GB). An existing
/// file is extended, as there. Returns the bank's (entries, episodes).
pub fn write_bank_with_offset(
    mem: &LoadedMemory,
    data: &MemoryData,
    episodes: &[usize],
    path: &Path,
    temporal: bool,
    episode_offset: u64,
) -> anyhow::Result<(usize, usize)> {
    if !path.exists() {
        Bank::create(path, BankLayout::from_config(&mem.cfg), &mem.id, &data.views)?;
    }
    let mut bank = BankAppender::open(path)?;
    check_encoders(path, &bank.header, mem)?;
    let have = bank.episode_ids();
    append_episodes(&mut bank, &have, mem, data, episodes, temporal, episode_offset)?;
    tracing::info!(entries = bank.len(), episodes = bank.episode_ids().len(), bank = %path.display(), "bank ready");
    Ok((bank.len(), bank.episode_ids().len()))
}

fn check_encoders(path: &Path, h: &unimpa_model::bank::BankHeader, mem: &LoadedMemory) -> anyhow::Result<()> {
    if h.encoders != mem.id {
        bail!("{}: made by encoders {}, these are {}; use a new bank path", path.display(), h.encoders, mem.id);
    }
    Ok(())
}

/// Encodes and appends every episode of `episodes` whose bank id is not in `have`.
fn append_episodes(
    bank: &mut impl AppendEntries,
    have: &[u64],
    mem: &LoadedMemory,
    data: &MemoryData,
    episodes: &[usize],
    temporal: bool,
    episode_offset: u64,
) -> anyhow::Result<()> {
    let bar = indicatif::ProgressBar::new(episodes.len() as u64);
    for &ep in episodes {
        bar.inc(1);
        let id = data.episodes[ep].2 + episode_offset;
        if have.contains(&id) {
            continue;
        }
        bank.append(encode_episode_as(mem, data, ep, temporal, id)?)?;
    }
    bar.finish();
    Ok(())
}

/// Within-rollout memory insertion (the paper's future work 1, behind a
/// flag in the deployment graph): frames of the running episode go through
/// the frozen encoders one step at a time with the carried Mamba state, and
/// each entry is appended to the bank as soon as its chunk A_t (the next K
/// executed actions) is known; [`OnlineWriter::finish`] pads the last
/// chunks with the final action, as the dataset does.
pub struct OnlineWriter {
    episode: u64,
    t: u32,
    state: Option<MemoryState>,
    /// Entries whose chunk is still being filled: (entry, actions so far).
    pending: std::collections::VecDeque<(Entry, Vec<f32>)>,
}

impl OnlineWriter {
    pub fn new(episode: u64) -> Self {
        Self { episode, t: 0, state: None, pending: Default::default() }
    }

    /// The recurrent state carried to the next frame (none before the first).
    pub fn state(&self) -> Option<&MemoryState> {
        self.state.as_ref()
    }

    /// One frame: features `[V, N_v, d_f]`, patches `[V, T_v, 3 p^2]` (in [0, 1]),
    /// history `[M, D]` normalised. The entry waits for its chunk.
    pub fn push_frame(&mut self, mem: &LoadedMemory, features: &[f32], patches: &[f32], history: &[f32]) -> anyhow::Result<()> {
        let c = &mem.cfg;
        let dev = Device::Cpu;
        let w = Window {
            features: Tensor::from_slice(features, (1, 1, c.views, c.feature_tokens, c.feature_dim), &dev)?,
            patches: Tensor::from_slice(patches, (1, 1, c.views, c.visual_tokens(), c.patch_dim()), &dev)?,
            history: Tensor::from_slice(history, (1, 1, c.history, c.action_dim), &dev)?,
        };
        let (e, st) = mem.model.encoders.forward(&w, self.state.as_ref(), true)?;
        // A memory built over `Var`s (a `MemoryTrainer`'s, not `LoadedMemory::load`'s
        // plain tensors) records the ops of every output: a state carried as is would keep
        // every earlier frame's Mamba scan alive (1.1 GB of the memory writer's RSS after
        // one 51-step rollout, before `load` built over plain tensors).
        self.state = Some(st.detach());
        let flat = |x: &Tensor| -> anyhow::Result<Vec<f32>> { Ok(x.flatten_all()?.to_vec1::<f32>()?) };
        let entry = Entry {
            episode: self.episode,
            t: self.t,
            keys_v: flat(&e.keys_v)?,
            values_v: flat(&e.values_v)?,
            key_a: flat(&e.keys_a)?,
            value_a: flat(&e.values_a)?,
            chunk: Vec::new(),
        };
        self.pending.push_back((entry, Vec::new()));
        self.t += 1;
        Ok(())
    }

    /// The action executed at the latest frame (raw units); completed entries are appended.
    pub fn push_action(&mut self, mem: &LoadedMemory, action: &[f32], bank: &mut impl AppendEntries) -> anyhow::Result<usize> {
        let (k, d) = (mem.cfg.chunk, mem.cfg.action_dim);
        if action.len() != d || action.iter().any(|v| !v.is_finite()) {
            bail!("online memory: action must be {d} finite values, got {action:?}");
        }
        for (_, acts) in self.pending.iter_mut() {
            if acts.len() < k * d {
                acts.extend_from_slice(action);
            }
        }
        let mut done = Vec::new();
        while self.pending.front().is_some_and(|(_, a)| a.len() == k * d) {
            if let Some((mut e, a)) = self.pending.pop_front() {
                e.chunk = a;
                done.push(e);
            }
        }
        let n = done.len();
        bank.append(done)?;
        Ok(n)
    }

    /// Ends the episode: pending entries get their chunk padded with the last action.
    pub fn finish(mut self, mem: &LoadedMemory, bank: &mut impl AppendEntries) -> anyhow::Result<usize> {
        let (k, d) = (mem.cfg.chunk, mem.cfg.action_dim);
        let mut done = Vec::new();
        let mut last: Option<Vec<f32>> = None;
        while let Some((mut e, mut a)) = self.pending.pop_front() {
            if a.len() >= d {
                last = Some(a[a.len() - d..].to_vec());
            }
            let Some(l) = &last else {
                bail!("online memory: entry t={} has no executed action to pad its chunk with", e.t);
            };
            while a.len() < k * d {
                a.extend_from_slice(l);
            }
            e.chunk = a;
            done.push(e);
        }
        let n = done.len();
        bank.append(done)?;
        Ok(n)
    }
}

impl MemoryData {
    /// Frame `f`'s features `[V, N_v, d_f]` and patches (for the online writer and tests).
    pub fn frame_inputs(&self, ep: usize, t: usize) -> (Vec<f32>, Vec<f32>) {
        let c = &self.cfg;
        let fl = c.views * c.feature_tokens * c.feature_dim;
        let f = self.episodes[ep].0 + t;
        (self.features[f * fl..(f + 1) * fl].to_vec(), self.frame_patches(f).to_vec())
    }
}

/// Per-frame action priors P_a `[frames, K, D]` (raw units) for stage-2
/// training: for every frame, `H_t` -> g_a -> retrieval from `bank` with the
/// frame's own episode left out (so the prior never contains the chunk it is
/// trained toward; at deployment the running episode is not in the bank
/// either) -> the Action Proposer, or with `proposer = false` the pooled
/// prototype decoded by D_a alone ("w/o Action Proposer").
pub fn frame_priors(
    mem: &LoadedMemory,
    bank: &Bank,
    data: &MemoryData,
    mode: unimpa_model::retrieval::Mode,
    proposer: bool,
) -> anyhow::Result<Vec<f32>> {
    use unimpa_model::bank::Direction;
    let c = &mem.cfg;
    let (m, d, k) = (c.history, c.action_dim, c.chunk);
    let dev = Device::Cpu;
    let frames = data.episodes.last().map_or(0, |e| e.1);
    let mut out = vec![0f32; frames * k * d];
    let bar = indicatif::ProgressBar::new(data.episodes.len() as u64);
    for (ep, &(from, to, id)) in data.episodes.iter().enumerate() {
        bar.inc(1);
        let n = to - from;
        let hist: Vec<f32> = (0..n).flat_map(|t| data.history(ep, t)).collect();
        let h = Tensor::from_vec(hist, (n, m, d), &dev)?;
        let keys = mem.model.encoders.action_key(&h)?.to_vec2::<f32>()?;
        let mut pooled = Vec::with_capacity(n * m * c.d_m);
        for q in &keys {
            let w = bank.retrieve_excluding(Direction::Action, q, mode, id)?;
            pooled.extend(bank.pool(Direction::Action, &w));
        }
        let ubar = Tensor::from_vec(pooled, (n, m, c.d_m), &dev)?;
        let p = if proposer { mem.model.proposer.forward(&h, &ubar)? } else { mem.model.encoders.decode_action(&ubar)? };
        let mut p = p.flatten_all()?.to_vec1::<f32>()?;
        for row in p.chunks_exact_mut(d) {
            mem.norm.unnormalize(row);
        }
        if p.iter().any(|v| !v.is_finite()) {
            bail!("episode {id}: non-finite prior");
        }
        out[from * k * d..to * k * d].copy_from_slice(&p);
    }
    bar.finish();
    Ok(out)
}

/// Where [`frame_priors`] of a memory run are cached in a dataset.
pub fn prior_path(dataset: &Path, mem: &LoadedMemory) -> PathBuf {
    dataset.join("features").join(format!("prior-{}.safetensors", mem.id))
}

/// Writes the priors file (`prior` `[frames, K, D]`, metadata naming the memory and bank).
pub fn save_priors(path: &Path, priors: Vec<f32>, mem: &LoadedMemory, bank: &Bank) -> anyhow::Result<()> {
    let (k, d) = (mem.cfg.chunk, mem.cfg.action_dim);
    let frames = priors.len() / (k * d).max(1);
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let t = Tensor::from_vec(priors, (frames, k, d), &Device::Cpu)?;
    let meta = HashMap::from([
        ("format".to_string(), "unimpa-frame-priors".to_string()),
        ("memory".to_string(), mem.id.clone()),
        ("bank".to_string(), bank.path.display().to_string()),
        ("bank_entries".to_string(), bank.len().to_string()),
        ("units".to_string(), "raw".to_string()),
        ("own_episode".to_string(), "excluded".to_string()),
    ]);
    save_safetensors(path, &[("prior".to_string(), t)], meta)
}
