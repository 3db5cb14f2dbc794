//! Trains the pi0.5-style baseline on a LeRobot dataset (paper Sec. 3.5,
//! Eq. action_flow_loss): AdamW (b1 0.9, b2 0.95), linear warm-up + cosine
//! decay, global-norm clipping, seeded everything, resumable checkpoints.
//!
//! Frozen work is done once: every frame of every view is decoded and
//! resized to the model's resolution when the trainer starts (the PNG decode
//! would otherwise dominate a CPU step), then batches are cut from memory.
//!
//! The work is split so the same code serves `unimpa train` (one process)
//! and the training graph (`graphs/train/baseline.yml`: a `dataset-loader`
//! node feeding this crate's `policy-trainer` node): [`BatchSource`] cuts raw
//! batches from a dataset, [`Learner`] owns the model, optimiser and run
//! directory and takes one [`RawBatch`] per step. Both orders of batches are
//! the sampler's, so the graph and the command give the same weights.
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
use unimpa_model::run::{files, PriorUse, TrainConfig};
use unimpa_model::tokenizer::WordHashTokenizer;
use unimpa_model::{train, Observation, Policy, Rng};

pub mod node;
pub mod probe;

pub use unimpa_plot as plot;

/// One logged line of `metrics.jsonl`.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Metrics {
    pub step: usize,
    pub epoch: usize,
    pub loss: f64,
    /// Stage 2: the flow term and the latent term of the loss (means over the window).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub l_act: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub l_lat: Option<f64>,
    /// Stage 2 with the pixel head: L_pix, the gate's firing rate m_t and the
    /// mean best similarity of the visual retrieval (means over the window).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub l_pix: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate_rate: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub retrieval_sim: Option<f64>,
    /// `data.privileged`: the head's MSE (normalised units) and its RMSE in the
    /// feature's own units (metres for positions), means over the window.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub l_priv: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub priv_rmse: Option<f64>,
    pub lr: f64,
    pub grad_norm: f64,
    pub samples_per_s: f64,
    pub elapsed_s: f64,
}

pub fn norm_mode(s: &str) -> anyhow::Result<NormMode> {
    NormMode::parse(s).with_context(|| format!("normalisation {s:?}: expected mean_std, quantile or identity"))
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

/// `data.privileged`: the selected values of every frame and how they are normalised.
pub struct PrivilegedData {
    /// `[frames, P]` raw values.
    pub values: Vec<f32>,
    pub dim: usize,
    pub norm: Normalizer,
}

impl PrivilegedData {
    /// Reads `p.dims` of `p.feature` for every frame of `ds`; each error names the key.
    pub fn load(ds: &LeRobotDataset, p: &unimpa_model::run::PrivilegedConfig, mode: &str) -> anyhow::Result<Self> {
        let origin = ds.root.join("meta/stats.json").display().to_string();
        let s = ds.stats.get(&p.feature).with_context(|| {
            format!(
                "key 'data.privileged.feature' = {:?}: the dataset {} has no such feature (record it with a graph that \
                 sends the recorder's environment_state, as graphs/data/generate.yml does)",
                p.feature,
                ds.root.display()
            )
        })?;
        // Checks `p.dims` against the feature's width.
        let norm = Self::normalizer(s, p, mode).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        let n = s.mean.len();
        let mut values = Vec::with_capacity(ds.num_frames() * p.dims.len());
        for i in 0..ds.num_frames() {
            let row = ds.row(&p.feature, i).with_context(|| format!("{}: frame {i} of '{}'", ds.root.display(), p.feature))?;
            if row.len() != n {
                bail!("{}: frame {i} of '{}' has {} values, the stats {n}", ds.root.display(), p.feature, row.len());
            }
            values.extend(p.dims.iter().map(|&d| row[d]));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            bail!("{}: '{}' frame {} holds a non-finite value", ds.root.display(), p.feature, i / p.dims.len());
        }
        Ok(Self { values, dim: p.dims.len(), norm })
    }

    /// The normaliser of `p.dims` of a feature from that feature's statistics `s` (all its
    /// values): the training dataset's, or a run's `stats.json` when probing other data.
    pub fn normalizer(
        s: &unimpa_datasets::FeatureStats,
        p: &unimpa_model::run::PrivilegedConfig,
        mode: &str,
    ) -> anyhow::Result<Normalizer> {
        let n = s.mean.len();
        if let Some(&bad) = p.dims.iter().find(|&&d| d >= n) {
            bail!("key 'data.privileged.dims': index {bad} is outside the {n} values of '{}'", p.feature);
        }
        let pick = |v: &[f64]| -> Vec<f64> {
            if v.len() == n {
                p.dims.iter().map(|&d| v[d]).collect()
            } else {
                Vec::new()
            }
        };
        let sub = unimpa_datasets::FeatureStats {
            min: pick(&s.min),
            max: pick(&s.max),
            mean: pick(&s.mean),
            std: pick(&s.std),
            count: pick(&s.count),
            q01: pick(&s.q01),
            q10: pick(&s.q10),
            q50: pick(&s.q50),
            q90: pick(&s.q90),
            q99: pick(&s.q99),
        };
        Ok(Normalizer::from_stats(&p.feature, &sub, norm_mode(mode)?)?)
    }

    /// The normalised targets of `frames`, `[B * P]`.
    pub fn targets(&self, frames: &[usize]) -> anyhow::Result<Vec<f32>> {
        let p = self.dim;
        let mut out = Vec::with_capacity(frames.len() * p);
        for &f in frames {
            out.extend_from_slice(self.values.get(f * p..(f + 1) * p).context("privileged values: frame index out of range")?);
        }
        self.norm.normalize(&mut out);
        Ok(out)
    }
}

/// Every frame of every view, resized once to the model's `S x S` RGB8.
pub struct FrameCache {
    pub size: usize,
    /// Per view, frame-major `[frames, S, S, 3]`.
    pub frames: Vec<Vec<u8>>,
}

impl FrameCache {
    pub fn build(ds: &LeRobotDataset, views: &[String], size: usize) -> anyhow::Result<Self> {
        ds.require_image_features(views, "key 'data.views'").map_err(anyhow::Error::msg)?;
        let t0 = Instant::now();
        let mut frames = Vec::with_capacity(views.len());
        for v in views {
            let mut all = Vec::with_capacity(ds.num_frames() * size * size * 3);
            for i in 0..ds.num_frames() {
                let (w, h, rgb) = ds.image(v, i)?;
                all.extend(resize_rgb8(&rgb, w, h, size).map_err(|e| anyhow::anyhow!("{v} frame {i}: {e}"))?);
            }
            frames.push(all);
        }
        tracing::info!(
            frames = ds.num_frames(),
            views = views.len(),
            secs = t0.elapsed().as_secs_f64(),
            "decoded and resized every frame to {size}x{size}"
        );
        Ok(Self { size, frames })
    }
}

/// One training batch before normalisation (what the `dataset-loader` node sends).
#[derive(Debug, Clone, PartialEq)]
pub struct RawBatch {
    pub batch: usize,
    /// `[B, V, S, S, 3]` RGB8 at the model's resolution.
    pub images: Vec<u8>,
    /// `[B, SD]` raw state.
    pub state: Vec<f32>,
    /// `[B, K, D]` raw action chunks (padded with the episode's last action).
    pub actions: Vec<f32>,
    pub instructions: Vec<String>,
    /// Global frame index of each sample (stage 2 looks up features and priors by it).
    pub frames: Vec<usize>,
}

/// One step's model inputs over the whole batch (what [`part_loss`] reads), every tensor
/// with the batch first.
struct StepInputs {
    obs: Observation,
    actions: Tensor,
    noise: Tensor,
    rho: Tensor,
    /// Stage 2's future features (L_lat's target).
    future: Option<Tensor>,
    /// The privileged head's targets and its loss weight.
    privileged: Option<(Tensor, f64)>,
}

impl StepInputs {
    /// Samples `lo .. lo + len` of every input.
    fn part(&self, lo: usize, len: usize) -> candle_core::Result<StepInputs> {
        let n = |t: &Tensor| t.narrow(0, lo, len);
        Ok(StepInputs {
            obs: self.obs.narrow(lo, len)?,
            actions: n(&self.actions)?,
            noise: n(&self.noise)?,
            rho: n(&self.rho)?,
            future: self.future.as_ref().map(n).transpose()?,
            privileged: self.privileged.as_ref().map(|(t, w)| Ok::<_, candle_core::Error>((n(t)?, *w))).transpose()?,
        })
    }
}

#[derive(Clone, Copy)]
struct LossWeights {
    lambda_lat: f64,
    /// Stage 2 (L_lat is part of the loss, its terms are logged).
    stage2: bool,
}

/// What a step logs, from one part of the batch or averaged over the parts.
#[derive(Default)]
struct StepMetrics {
    /// (L_act, L_lat) in stage 2.
    terms: Option<(f64, f64)>,
    /// (L_priv, the head's prediction and target, normalised).
    privileged: Option<(f64, Vec<f32>, Vec<f32>)>,
}

struct PartLoss {
    loss: Tensor,
    z_tr: Option<Tensor>,
    f_hat: Option<Tensor>,
    metrics: StepMetrics,
}

/// The training loss of one part of a batch (all of it, or one worker's share): L_act
/// (+ lambda_lat L_lat in stage 2) (+ the privileged head's weighted L_priv). Every term is a
/// mean over the part's samples, so parts weighted by their size add up to the batch's loss.
fn part_loss(policy: &Policy, inp: &StepInputs, w: LossWeights) -> anyhow::Result<PartLoss> {
    let t2 = policy.unimpa_terms(&inp.obs, &inp.actions, &inp.noise, &inp.rho, inp.future.as_ref())?;
    let mut metrics = StepMetrics::default();
    let mut loss = if w.stage2 {
        let l_lat = t2.l_lat.context("stage 2: the model gave no latent prediction")?;
        metrics.terms = Some((t2.l_act.to_scalar::<f32>()? as f64, l_lat.to_scalar::<f32>()? as f64));
        (t2.l_act + (l_lat * w.lambda_lat)?)?
    } else {
        t2.l_act
    };
    if let Some((target, weight)) = &inp.privileged {
        let pred = policy.privileged(&t2.vision)?;
        let l_priv = (&pred - target)?.sqr()?.mean_all()?;
        let (pv, tv) = (pred.detach().flatten_all()?.to_vec1::<f32>()?, target.flatten_all()?.to_vec1::<f32>()?);
        metrics.privileged = Some((l_priv.to_scalar::<f32>()? as f64, pv, tv));
        loss = (loss + (l_priv * *weight)?)?;
    }
    Ok(PartLoss { loss, z_tr: t2.z_tr, f_hat: t2.f_hat, metrics })
}

/// Batches from a dataset in the sampler's seeded order.
pub struct BatchSource<'a> {
    ds: &'a LeRobotDataset,
    sampler: BatchSampler<'a>,
    cache: FrameCache,
    augment: unimpa_model::augment::AugmentConfig,
    /// Training paraphrases of `data.augment.language` (empty when off).
    paraphrases: unimpa_model::augment::Paraphrases,
    seed: u64,
    /// Batches handed out so far.
    pub position: usize,
}

impl<'a> BatchSource<'a> {
    pub fn new(cfg: &TrainConfig, ds: &'a LeRobotDataset) -> anyhow::Result<Self> {
        let (m, d) = (&cfg.model, &cfg.data);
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
                episodes_per_task: d.episodes_per_task,
            },
        )?;
        let cache = FrameCache::build(ds, &d.views, m.vision.image_size)?;
        let paraphrases = match &d.augment.language {
            Some(l) => {
                let table = l.load().map_err(anyhow::Error::msg)?;
                if let Some(file) = &l.paraphrases {
                    let missing: Vec<&String> = ds.tasks.iter().filter(|t| !table.0.contains_key(t.trim())).collect();
                    if missing.len() == ds.tasks.len() {
                        bail!(
                            "key 'data.augment.language.paraphrases': {} lists none of the dataset's {} instructions (e.g. '{}')",
                            file.display(),
                            ds.tasks.len(),
                            ds.tasks.first().map_or("", |t| t.as_str())
                        );
                    }
                    if !missing.is_empty() {
                        tracing::warn!(
                            ?missing,
                            "data.augment.language: no paraphrases for these instructions (word dropout only)"
                        );
                    }
                }
                table
            }
            None => Default::default(),
        };
        Ok(Self { ds, sampler, cache, augment: d.augment.clone(), paraphrases, seed: cfg.train.seed, position: 0 })
    }

    /// The frames training visits (all of the dataset's unless `data.episodes_per_task` limits them).
    pub fn frames(&self) -> usize {
        self.sampler.frames()
    }

    pub fn epoch(&self) -> usize {
        self.sampler.epoch
    }

    /// Skips ahead so the next batch is number `n` (resume).
    pub fn seek(&mut self, n: usize) -> anyhow::Result<()> {
        if n < self.position {
            bail!("batch source: cannot go back from batch {} to {n}", self.position);
        }
        while self.position < n {
            self.sampler.next_batch()?;
            self.position += 1;
        }
        Ok(())
    }

    pub fn next_batch(&mut self) -> anyhow::Result<RawBatch> {
        let samples = self.sampler.next_batch()?;
        let px = self.cache.size * self.cache.size * 3;
        let mut b = RawBatch {
            batch: samples.len(),
            images: Vec::new(),
            state: Vec::new(),
            actions: Vec::new(),
            instructions: Vec::new(),
            frames: Vec::new(),
        };
        for smp in &samples {
            b.frames.push(smp.index);
            for view in &self.cache.frames {
                b.images.extend_from_slice(&view[smp.index * px..(smp.index + 1) * px]);
            }
            b.state.extend_from_slice(&smp.state);
            b.actions.extend_from_slice(&smp.action_chunk);
            b.instructions.push(self.ds.task_of(smp.index).to_string());
        }
        // Seeded by (seed, batch number): the command, its resume and the training graph agree.
        self.augment.apply(&mut b.images, self.cache.size, self.seed, self.position as u64);
        if let Some(l) = &self.augment.language {
            self.paraphrases.apply_batch(l, &mut b.instructions, self.seed, self.position as u64);
        }
        self.position += 1;
        Ok(b)
    }
}

/// The visual side of the memory bank for L_pix (implemented by the
/// `visual-memory` operator's `VisualMemory`): one sample's predicted
/// main-view features -> the retrieved visual values u_bar_v.
pub trait VisualRetrieval {
    /// `f_hat` `[N_v * d_f]`, the sample's own episode (left out of the
    /// retrieval) -> (values `[T_v * d_m]`, best cosine similarity).
    fn retrieve_main(&self, f_hat: &[f32], own_episode: u64) -> anyhow::Result<(Vec<f32>, f32)>;
    /// `(T_v, d_m)` of the values.
    fn value_shape(&self) -> (usize, usize);
    /// The dataset feature of the memory's first (main) view.
    fn main_view(&self) -> &str;
}

/// The pixel head's memory in stage-2 training (`unimpa train` with `stage2.lambda_pix`).
impl VisualRetrieval for visual_memory::VisualMemory {
    fn retrieve_main(&self, f_hat: &[f32], own_episode: u64) -> anyhow::Result<(Vec<f32>, f32)> {
        self.retrieve_view_excluding(0, f_hat, own_episode)
    }

    fn value_shape(&self) -> (usize, usize) {
        (self.mem.cfg.visual_tokens(), self.mem.cfg.d_m)
    }

    fn main_view(&self) -> &str {
        self.mem.views.first().map_or("", String::as_str)
    }
}

/// The pixel head's memory named by `stage2.memory` / `stage2.bank`: the
/// stage-1 bank's visual side, coarse-to-fine at the memory's tau.
pub fn stage2_visual_memory(s2: &unimpa_model::run::Stage2Config) -> anyhow::Result<visual_memory::VisualMemory> {
    let (Some(mem), Some(bank)) = (&s2.memory, &s2.bank) else {
        bail!("keys 'stage2.memory' and 'stage2.bank' are needed for the pixel head's memory")
    };
    let lm = memory_trainer::LoadedMemory::load(mem, &Device::Cpu).with_context(|| format!("stage2.memory {}", mem.display()))?;
    let bk = unimpa_model::bank::Bank::open(bank).with_context(|| format!("stage2.bank {}", bank.display()))?;
    let mode = unimpa_model::retrieval::Mode::CoarseToFine {
        tau: lm.cfg.tau as f32,
        window: unimpa_model::retrieval::Window::Causal(lm.cfg.causal_history),
    };
    visual_memory::VisualMemory::new(lm, bk, mode)
}

/// What L_pix reads besides the stage-2 data: the visual memory, the main
/// view at the pixel head's resolution, raw actions for a_{t-1}, episodes.
struct PixelData {
    memory: Box<dyn VisualRetrieval>,
    /// `[frames, P, P, 3]` RGB8 of the main view.
    frames: Vec<u8>,
    /// `[frames, D]` raw actions.
    actions: Vec<f32>,
    episode_of: Vec<u64>,
    episode_start: Vec<usize>,
    space: unimpa_model::trigger::ActionSpace,
}

/// The inputs of one batch's L_pix.
pub struct PixelInputs {
    /// u_bar_v [B, T_v, d_m]
    pub values: Tensor,
    /// patches of I_{t+Delta} in [0, 1], [B, Q, 3 p^2]
    pub target: Tensor,
    /// m_t [B] in {0, 1}
    pub gate: Tensor,
    pub fired: Vec<bool>,
    pub best_sim: Vec<f32>,
}

/// The model, optimiser and run directory: one [`RawBatch`] per step.
pub struct Learner {
    pub cfg: TrainConfig,
    state_norm: Normalizer,
    action_norm: Normalizer,
    tok: WordHashTokenizer,
    vm: VarMap,
    pub policy: Policy,
    opt: train::AdamW,
    pub step: usize,
    out: PathBuf,
    dev: Device,
    stage2: Option<Stage2Data>,
    pixel: Option<PixelData>,
    /// (L_act, L_lat) of the last step (stage 2).
    pub last_terms: Option<(f64, f64)>,
    /// (L_pix, gate firing rate, mean best retrieval similarity) of the last step.
    pub last_pixel: Option<(f64, f64, f64)>,
    /// Last step's (L_priv, RMSE in raw units) when `data.privileged` is set.
    pub last_privileged: Option<(f64, f64)>,
    /// `data.privileged`, attached by [`attach_dataset`](Self::attach_dataset).
    pub privileged: Option<PrivilegedData>,
    /// The moving average of the weights (`train.ema` > 0).
    pub ema: Option<train::Ema>,
}

/// What stage 2 reads per frame: the V-JEPA feature cache (and which of its
/// views the model's views are), the end of each frame's episode, and the
/// normalised priors.
struct Stage2Data {
    cache: vjepa_encoder::cache::FeatureCache,
    views: Vec<usize>,
    episode_end: Vec<usize>,
    priors: Option<Vec<f32>>,
}

impl Learner {
    /// Stage 2: loads the dataset's V-JEPA features (and priors) named by `stage2`.
    /// `data.privileged`: the per-frame targets of the privileged head.
    pub fn attach_dataset(&mut self, ds: &LeRobotDataset) -> anyhow::Result<()> {
        if let Some(p) = &self.cfg.data.privileged {
            self.privileged = Some(PrivilegedData::load(ds, p, &self.cfg.data.norm)?);
        }
        let Some(s2) = self.cfg.stage2.clone() else { return Ok(()) };
        let Some(w) = self.cfg.model.world.clone() else { bail!("stage2 needs a World Expert") };
        let cache = vjepa_encoder::cache::FeatureCache::open_for(&ds.root, s2.features.as_deref())?;
        let origin = cache.dir.display().to_string();
        if (cache.meta.tokens, cache.meta.dim) != (w.latent_tokens, w.latent_dim) || cache.meta.frames != ds.num_frames() {
            bail!(
                "{origin}: {} tokens x {} dims over {} frames; the model's latent head predicts {} x {} (key 'model.world') for {} frames",
                cache.meta.tokens,
                cache.meta.dim,
                cache.meta.frames,
                w.latent_tokens,
                w.latent_dim,
                ds.num_frames()
            );
        }
        let idx: Vec<usize> = self
            .cfg
            .data
            .views
            .iter()
            .map(|v| {
                cache
                    .meta
                    .views
                    .iter()
                    .position(|c| c == v)
                    .with_context(|| format!("{origin}: no view '{v}' (key 'data.views')"))
            })
            .collect::<anyhow::Result<_>>()?;
        if idx.len() != w.latent_views {
            bail!("key 'model.world.latent_views' = {}: data.views has {}", w.latent_views, idx.len());
        }
        let n = ds.num_frames();
        let mut episode_end = vec![0; n];
        for e in &ds.episodes {
            episode_end[e.from..e.to].iter_mut().for_each(|x| *x = e.to);
        }
        let m = &self.cfg.model;
        let priors = match &s2.prior {
            None => None,
            Some(p) => {
                let (t, meta) = train::load_safetensors(p, &self.dev)?;
                let pr = t.get("prior").with_context(|| format!("{}: no 'prior' tensor (not a priors file?)", p.display()))?;
                if pr.dims() != [n, m.chunk, m.action_dim] {
                    bail!(
                        "{}: priors {:?}, the dataset has {n} frames and the model chunk {} x {}",
                        p.display(),
                        pr.dims(),
                        m.chunk,
                        m.action_dim
                    );
                }
                if meta.get("units").map(String::as_str) != Some("raw") {
                    bail!("{}: priors must be in raw action units (metadata 'units')", p.display());
                }
                let mut v = pr.flatten_all()?.to_vec1::<f32>()?;
                for row in v.chunks_exact_mut(m.action_dim) {
                    self.action_norm.normalize(row);
                }
                Some(v)
            }
        };
        tracing::info!(features = %origin, prior = ?s2.prior, horizon = s2.horizon, "stage 2 data attached");
        self.stage2 = Some(Stage2Data { cache, views: idx, episode_end, priors });
        if s2.lambda_pix > 0.0 {
            self.attach_visual_memory(ds, Box::new(stage2_visual_memory(&s2)?))?;
        }
        Ok(())
    }

    /// L_pix: attaches the visual memory ([`attach_dataset`](Self::attach_dataset)
    /// does it from `stage2.memory`/`bank`; tests may pass their own) and
    /// decodes the main view once at the pixel head's resolution.
    pub fn attach_visual_memory(&mut self, ds: &LeRobotDataset, memory: Box<dyn VisualRetrieval>) -> anyhow::Result<()> {
        let m = &self.cfg.model;
        let Some(p) = m.world.as_ref().and_then(|w| w.pixel.clone()) else { bail!("key 'model.world.pixel': none, so no L_pix") };
        let main = &self.cfg.data.views[0];
        if memory.main_view() != main {
            bail!("the memory's main view is '{}', the policy's (data.views[0]) '{main}'", memory.main_view());
        }
        let (tv, dm) = memory.value_shape();
        if dm != p.memory_dim {
            bail!("key 'model.world.pixel.memory_dim' = {}: the memory's values have d_m = {dm}", p.memory_dim);
        }
        if tv == 0 {
            bail!("the memory's values have no tokens");
        }
        let t0 = Instant::now();
        let size = p.image_size;
        let mut frames = Vec::with_capacity(ds.num_frames() * size * size * 3);
        for i in 0..ds.num_frames() {
            let (w, h, rgb) = ds.image(main, i)?;
            frames.extend(resize_rgb8(&rgb, w, h, size).map_err(|e| anyhow::anyhow!("{main} frame {i}: {e}"))?);
        }
        let (d, actions) = ds.column(&self.cfg.data.action).with_context(|| format!("no '{}' column", self.cfg.data.action))?;
        let space = match d {
            4 => unimpa_model::trigger::ActionSpace::metaworld(),
            7 => unimpa_model::trigger::ActionSpace::libero(),
            14 => unimpa_model::trigger::ActionSpace::bimanual_joints(),
            other => bail!("action dim {other}: no built-in action space for the trigger gate (4, 7 or 14)"),
        };
        let n = ds.num_frames();
        let (mut episode_of, mut episode_start) = (vec![0u64; n], vec![0usize; n]);
        for e in &ds.episodes {
            for f in e.from..e.to {
                episode_of[f] = e.episode_index as u64;
                episode_start[f] = e.from;
            }
        }
        tracing::info!(frames = n, size, secs = t0.elapsed().as_secs_f64(), "pixel targets decoded; visual memory attached");
        self.pixel = Some(PixelData { memory, frames, actions: actions.to_vec(), episode_of, episode_start, space });
        Ok(())
    }

    /// Prepares (or resumes) the run in `out`; `stats_json` is the dataset's `meta/stats.json`.
    pub fn new(cfg: TrainConfig, stats_json: &Path, out: &Path) -> anyhow::Result<Self> {
        let dev = Device::Cpu;
        let m = &cfg.model;
        let d = &cfg.data;
        let stats = unimpa_datasets::reader::read_stats_json(stats_json)?;
        let origin = stats_json.display().to_string();
        let state_norm = normalizer(&stats, &d.state, &d.norm, &origin)?;
        let action_norm = normalizer(&stats, &d.action, &d.norm, &origin)?;
        if state_norm.dim() != m.state_dim || action_norm.dim() != m.action_dim {
            bail!(
                "{origin}: '{}' has {} dims and '{}' {}, the model expects state_dim {} / action_dim {}",
                d.state,
                state_norm.dim(),
                d.action,
                action_norm.dim(),
                m.state_dim,
                m.action_dim
            );
        }
        let tok = WordHashTokenizer::new(m.text_vocab(), m.max_text_tokens);
        let vm = VarMap::new();
        let policy = Policy::new(m, VarBuilder::from_varmap(&vm, DType::F32, &dev))?;
        train::seeded_init(&vm, cfg.train.seed)?;
        let opt = train::AdamW::new(&vm, cfg.train.beta1, cfg.train.beta2, 1e-8, cfg.train.weight_decay)?;
        let mut me = Self {
            cfg,
            state_norm,
            action_norm,
            tok,
            vm,
            policy,
            opt,
            step: 0,
            out: out.to_path_buf(),
            dev,
            stage2: None,
            pixel: None,
            last_terms: None,
            last_pixel: None,
            last_privileged: None,
            privileged: None,
            ema: None,
        };
        me.prepare_dir(stats_json)?;
        me.attach_ema()?;
        Ok(me)
    }

    /// Starts the weight average (`train.ema` > 0) at the current weights, or
    /// on resume restores it from `checkpoint/ema.safetensors`.
    fn attach_ema(&mut self) -> anyhow::Result<()> {
        let decay = self.cfg.train.ema;
        if decay <= 0.0 {
            return Ok(());
        }
        let mut ema = train::Ema::new(&self.vm, decay)?;
        let path = self.out.join(files::EMA);
        if self.step > 0 {
            if path.exists() {
                let (w, meta) = train::load_safetensors(&path, &self.dev)?;
                let step: Option<usize> = meta.get("step").and_then(|s| s.parse().ok());
                if step == Some(self.step) {
                    let updates = meta.get("updates").and_then(|s| s.parse().ok()).unwrap_or(self.step);
                    ema.load(&w, updates, &path.display().to_string())?;
                } else {
                    // A crash between the checkpoint's writes: the average belongs to another step.
                    tracing::warn!(
                        step = self.step,
                        "{}: average of step {step:?}; it starts again at the resumed weights",
                        path.display()
                    );
                }
            } else {
                tracing::warn!(step = self.step, "{}: missing; the weight average starts at the resumed weights", path.display());
            }
        }
        self.ema = Some(ema);
        Ok(())
    }

    /// The current (raw, not averaged) weights by name.
    pub fn weights(&self) -> Vec<(String, Tensor)> {
        train::sorted_vars(&self.vm).into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect()
    }

    pub fn param_count(&self) -> usize {
        train::param_count(&self.vm)
    }

    pub fn out_dir(&self) -> &Path {
        &self.out
    }

    fn prepare_dir(&mut self, stats_src: &Path) -> anyhow::Result<()> {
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
            let _ = std::fs::remove_file(self.out.join(files::EMA));
        }
        std::fs::copy(stats_src, self.out.join(files::STATS)).with_context(|| format!("copying {}", stats_src.display()))?;
        Ok(())
    }

    /// Normalised observation, actions, noise and flow times for one batch.
    fn tensors(&self, raw: &RawBatch) -> anyhow::Result<(Observation, Tensor, Tensor, Tensor)> {
        let m = &self.cfg.model;
        let b = raw.batch;
        let s = m.vision.image_size;
        let px = s * s * 3;
        if raw.images.len() != b * m.views * px
            || raw.state.len() != b * m.state_dim
            || raw.actions.len() != b * m.chunk * m.action_dim
            || raw.instructions.len() != b
        {
            bail!(
                "batch of {b}: images {} (expected {}), state {} ({}), actions {} ({}), instructions {} ({b})",
                raw.images.len(),
                b * m.views * px,
                raw.state.len(),
                b * m.state_dim,
                raw.actions.len(),
                b * m.chunk * m.action_dim,
                raw.instructions.len()
            );
        }
        let mut images = Vec::with_capacity(b * m.views * 3 * s * s);
        for f in raw.images.chunks(px) {
            // HWC u8 -> CHW [-1, 1]
            for c in 0..3 {
                images.extend((0..s * s).map(|i| f32::from(f[i * 3 + c]) / 127.5 - 1.0));
            }
        }
        let (mut text, mut text_valid) = (Vec::with_capacity(b * m.max_text_tokens), Vec::with_capacity(b * m.max_text_tokens));
        for ins in &raw.instructions {
            let t = self.tok.encode(ins);
            text.extend(t.ids);
            text_valid.extend(t.valid);
        }
        let mut state = raw.state.clone();
        for row in state.chunks_mut(m.state_dim) {
            self.state_norm.normalize(row);
        }
        let mut actions = raw.actions.clone();
        for row in actions.chunks_mut(m.action_dim) {
            self.action_norm.normalize(row);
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
            prior: None,
            privileged: None,
        };
        Ok((
            obs,
            Tensor::from_vec(actions, (b, m.chunk, m.action_dim), dev)?,
            Tensor::from_vec(noise, (b, m.chunk, m.action_dim), dev)?,
            Tensor::from_vec(rho, b, dev)?,
        ))
    }

    /// `data.privileged` for batch `raw` at this step: the head's targets [B, P]
    /// (normalised) and, with `teacher_noise` sigma, what the privileged token reads in
    /// training instead of the head's estimate: the targets plus sigma x N(0, 1), seeded
    /// by (train.seed, step). Both None without `data.privileged`.
    pub fn privileged_inputs(&self, raw: &RawBatch) -> anyhow::Result<(Option<Tensor>, Option<Tensor>)> {
        let Some(pd) = &self.privileged else { return Ok((None, None)) };
        let target = Tensor::from_vec(pd.targets(&raw.frames)?, (raw.batch, pd.dim), &self.dev)?;
        let Some(sigma) = self.cfg.data.privileged.as_ref().and_then(|p| p.teacher_noise) else {
            return Ok((Some(target), None));
        };
        // Teacher forcing: the true values, blurred by about the head's held-out error,
        // instead of the head's (early on meaningless) estimate.
        let mut rng = Rng::derive(self.cfg.train.seed, self.step as u64, 3);
        let blur = (Tensor::from_vec(rng.normals(target.elem_count()), target.dims(), &self.dev)? * sigma)?;
        let teacher = (&target + blur)?;
        Ok((Some(target), Some(teacher)))
    }

    /// One optimiser step on `raw`; returns (loss, grad norm before clipping, lr).
    pub fn train_step(&mut self, raw: &RawBatch) -> anyhow::Result<(f64, f64, f64)> {
        let t = &self.cfg.train;
        let lr = train::lr_at(self.step, t.lr, t.warmup, t.steps, t.final_lr_ratio);
        let clip = (t.grad_clip > 0.0).then_some(t.grad_clip);
        let (lv, grads) = self.loss_and_grads(raw)?;
        let gn = self.opt.step(&grads, lr, clip)?;
        if let Some(e) = &mut self.ema {
            e.update()?;
        }
        self.step += 1;
        Ok((lv, gn, lr))
    }

    /// The training loss of `raw` at this step and its gradients (over `train.workers`
    /// threads), without stepping the optimiser; records the step's logged terms
    /// (`last_terms`, `last_pixel`, `last_privileged`).
    pub fn loss_and_grads(&mut self, raw: &RawBatch) -> anyhow::Result<(f64, candle_core::backprop::GradStore)> {
        let t = &self.cfg.train;
        let (mut obs, actions, mut noise, rho) = self.tensors(raw)?;
        let (privileged_target, teacher) = self.privileged_inputs(raw)?;
        obs.privileged = teacher;
        let (mut future, mut lambda_lat, mut lambda_pix) = (None, 0.0, 0.0);
        match (&self.stage2, &self.cfg.stage2) {
            (Some(sd), Some(s2)) => {
                let (f, prior) = self.stage2_tensors(sd, s2, raw)?;
                match (prior, s2.prior_use) {
                    (Some(p), PriorUse::Bias) => noise = (noise + (p * s2.lambda_p)?)?,
                    (Some(p), PriorUse::Condition) => obs.prior = Some(p),
                    (None, PriorUse::Condition) => bail!("stage 2: prior_use condition, but no priors were attached"),
                    (None, PriorUse::Bias) => {}
                }
                (future, lambda_lat, lambda_pix) = (Some(f), s2.lambda_lat, s2.lambda_pix);
            }
            (None, Some(_)) => bail!("stage 2: call Learner::attach_dataset before training"),
            _ => {}
        }
        let privileged = match (&self.privileged, &self.cfg.data.privileged, privileged_target) {
            (Some(_), Some(p), Some(target)) => Some((target, p.weight)),
            _ if self.cfg.data.privileged.is_some() => {
                bail!("key 'data.privileged': call Learner::attach_dataset before training (it loads the targets)")
            }
            _ => None,
        };
        let inputs = StepInputs { obs, actions, noise, rho, future, privileged };
        let weights = LossWeights { lambda_lat, stage2: self.cfg.stage2.is_some() };
        // L_pix reads the model's own prediction back through the memory (pixel_inputs) and
        // averages over the samples its gate fires on: it runs as one pass.
        let workers = if lambda_pix > 0.0 { 1 } else { t.workers.clamp(1, raw.batch.max(1)) };
        let (lv, grads, metrics) = if workers == 1 {
            let out = part_loss(&self.policy, &inputs, weights)?;
            let mut loss = out.loss;
            if lambda_pix > 0.0 {
                let (Some(z), Some(fh)) = (&out.z_tr, &out.f_hat) else { bail!("stage 2: no Z_tr / F_hat for L_pix") };
                let px = self.pixel_inputs(raw, fh)?;
                let pred = self.policy.pixel(z, &px.values)?;
                let l_pix = unimpa_model::pixel::pixel_loss(&pred, &px.target, &px.gate)?;
                let b = px.fired.len().max(1) as f64;
                self.last_pixel = Some((
                    l_pix.to_scalar::<f32>()? as f64,
                    px.fired.iter().filter(|m| **m).count() as f64 / b,
                    px.best_sim.iter().map(|s| f64::from(*s)).sum::<f64>() / b,
                ));
                loss = (loss + (l_pix * lambda_pix)?)?;
            }
            let lv = loss.to_scalar::<f32>()? as f64;
            if !lv.is_finite() {
                bail!("step {}: loss is {lv}", self.step);
            }
            (lv, loss.backward()?, out.metrics)
        } else {
            self.parallel_grads(&inputs, weights, workers)?
        };
        if let Some((l_act, l_lat)) = metrics.terms {
            self.last_terms = Some((l_act, l_lat));
        }
        if let (Some(pd), Some((l_priv, pred, target))) = (&self.privileged, metrics.privileged) {
            // The same error in the feature's own units (metres for positions).
            let (mut pv, mut tv) = (pred, target);
            pd.norm.unnormalize(&mut pv);
            pd.norm.unnormalize(&mut tv);
            let mse = pv.iter().zip(&tv).map(|(a, b)| f64::from(a - b).powi(2)).sum::<f64>() / pv.len().max(1) as f64;
            self.last_privileged = Some((l_priv, mse.sqrt()));
        }
        Ok((lv, grads))
    }

    /// `train.workers` > 1: [`train::split_backward`] over the parts of `inputs`, each part's
    /// [`part_loss`] on its own thread. Returns (loss, gradients, the metrics averaged by share).
    fn parallel_grads(
        &self,
        inputs: &StepInputs,
        w: LossWeights,
        workers: usize,
    ) -> anyhow::Result<(f64, candle_core::backprop::GradStore, StepMetrics)> {
        let b = inputs.obs.batch()?;
        let policy = &self.policy;
        let (lv, grads, parts) = train::split_backward(b, workers, &self.vm.all_vars(), |lo, len| {
            let out = part_loss(policy, &inputs.part(lo, len)?, w)?;
            Ok((out.loss, out.metrics))
        })?;
        if !lv.is_finite() {
            bail!("step {}: loss is {lv}", self.step);
        }
        // The logged terms: each part's, weighted by its share.
        let mut metrics = StepMetrics::default();
        for (share, m) in parts {
            if let Some((a, l)) = m.terms {
                let (sa, sl) = metrics.terms.unwrap_or((0.0, 0.0));
                metrics.terms = Some((sa + share * a, sl + share * l));
            }
            if let Some((l, p, t)) = m.privileged {
                let (sl, mut sp, mut st) = metrics.privileged.take().unwrap_or_default();
                sp.extend(p);
                st.extend(t);
                metrics.privileged = Some((sl + share * l, sp, st));
            }
        }
        Ok((lv, grads, metrics))
    }

    /// L_pix inputs of a batch from the latent head's prediction `f_hat`
    /// [B, V, N_v, d_f] (detached: retrieval and the gate pass no gradient):
    /// per sample, u_bar_v retrieved with g_v(F_hat_main) (own episode left
    /// out), the gate m_t from r_lat(F_hat_main, F_main) and the chunk's
    /// motion from a_{t-1} (raw units), and the main view's frame at
    /// t + Delta as patches in [0, 1].
    pub fn pixel_inputs(&self, raw: &RawBatch, f_hat: &Tensor) -> anyhow::Result<PixelInputs> {
        use unimpa_model::trigger::{chunk_motion, decide, latent_score};
        let (Some(sd), Some(s2), Some(pd)) = (&self.stage2, &self.cfg.stage2, &self.pixel) else {
            bail!("stage 2: L_pix needs the visual memory (Learner::attach_dataset attaches stage2.memory/bank)")
        };
        let m = &self.cfg.model;
        let Some(p) = m.world.as_ref().and_then(|w| w.pixel.as_ref()) else { bail!("no pixel head") };
        let Some(gate) = &s2.gate else { bail!("key 'stage2.gate' is needed for L_pix") };
        let (b, _, nv, df) = f_hat.dims4()?;
        let fh = f_hat.detach().narrow(1, 0, 1)?.flatten_all()?.to_vec1::<f32>()?;
        let per = nv * df;
        let (k, d) = (m.chunk, m.action_dim);
        let (size, ps) = (p.image_size, p.patch_size);
        let (tv, dm) = pd.memory.value_shape();
        let mut rng = Rng::derive(self.cfg.train.seed, self.step as u64, 2);
        let (mut values, mut target) = (Vec::with_capacity(b * tv * dm), Vec::with_capacity(b * p.queries() * p.patch_dim()));
        let (mut fired, mut best_sim) = (Vec::with_capacity(b), Vec::with_capacity(b));
        for (i, &f) in raw.frames.iter().enumerate().take(b) {
            let q = &fh[i * per..(i + 1) * per];
            let (v, best) =
                if s2.visual_memory { pd.memory.retrieve_main(q, pd.episode_of[f])? } else { (vec![0.0; tv * dm], 0.0) };
            if v.len() != tv * dm {
                bail!("visual memory returned {} values, expected {tv} x {dm}", v.len());
            }
            values.extend(v);
            best_sim.push(best);
            let cur = sd.cache.view(f, sd.views[0]).context("stage 2: feature cache frame out of range")?;
            let r = latent_score(q, cur, 1e-6);
            let p0 = if f == pd.episode_start[f] { f } else { f - 1 };
            let motion = chunk_motion(&pd.space, &pd.actions[p0 * d..(p0 + 1) * d], &raw.actions[i * k * d..(i + 1) * k * d], d)
                .map_err(anyhow::Error::msg)?;
            fired.push(decide(gate.variant, &gate.thresholds, r, &motion, rng.uniform() as f32).m);
            let g = (f + s2.horizon).min(sd.episode_end[f].saturating_sub(1));
            let rgb = &pd.frames[g * size * size * 3..(g + 1) * size * size * 3];
            let chw = unimpa_model::preprocess::rgb8_to_pixels(rgb, size, size, size).map_err(anyhow::Error::msg)?;
            target.extend(unimpa_model::pixel::patchify(&chw, size, ps));
        }
        let dev = &self.dev;
        let gate_t: Vec<f32> = fired.iter().map(|m| f32::from(u8::from(*m))).collect();
        Ok(PixelInputs {
            values: Tensor::from_vec(values, (b, tv, dm), dev)?,
            target: Tensor::from_vec(target, (b, p.queries(), p.patch_dim()), dev)?,
            gate: Tensor::from_vec(gate_t, b, dev)?,
            fired,
            best_sim,
        })
    }

    /// Stage-2 tensors of a batch: future features `[B, V, N_v, d_f]` of the
    /// frame `t + Delta` (clamped to the episode) and the normalised priors `[B, K, D]`.
    fn stage2_tensors(
        &self,
        sd: &Stage2Data,
        s2: &unimpa_model::run::Stage2Config,
        raw: &RawBatch,
    ) -> anyhow::Result<(Tensor, Option<Tensor>)> {
        let m = &self.cfg.model;
        let Some(w) = &m.world else { bail!("stage 2 needs a World Expert") };
        if raw.frames.len() != raw.batch {
            bail!(
                "stage 2: the batch carries {} frame indices for {} samples (a loader without frame indices?)",
                raw.frames.len(),
                raw.batch
            );
        }
        let per_frame = sd.views.len() * w.latent_tokens * w.latent_dim;
        let (mut fut, mut pri) = (Vec::with_capacity(raw.batch * per_frame), Vec::new());
        let kd = m.chunk * m.action_dim;
        for &f in &raw.frames {
            let Some(&end) = sd.episode_end.get(f) else { bail!("stage 2: frame {f} is not in the dataset") };
            let g = (f + s2.horizon).min(end.saturating_sub(1));
            for &v in &sd.views {
                fut.extend_from_slice(sd.cache.view(g, v).context("stage 2: feature cache frame out of range")?);
            }
            if let Some(p) = &sd.priors {
                pri.extend_from_slice(&p[f * kd..(f + 1) * kd]);
            }
        }
        let future = Tensor::from_vec(fut, (raw.batch, w.latent_views, w.latent_tokens, w.latent_dim), &self.dev)?;
        let prior = match sd.priors {
            Some(_) => Some(Tensor::from_vec(pri, (raw.batch, m.chunk, m.action_dim), &self.dev)?),
            None => None,
        };
        Ok((future, prior))
    }

    pub fn save_checkpoint(&self, epoch: usize) -> anyhow::Result<()> {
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
        if let Some(e) = &self.ema {
            let mut emeta = meta.clone();
            emeta.insert("updates".to_string(), e.updates.to_string());
            emeta.insert("ema_decay".to_string(), e.decay.to_string());
            train::save_safetensors(&self.out.join(files::EMA), &e.weights(), emeta)?;
        }
        train::save_safetensors(&self.out.join(files::MODEL), &weights, meta)?;
        let state = serde_json::json!({"step": self.step, "epoch": epoch, "params": self.param_count()});
        std::fs::write(self.out.join(files::STATE), serde_json::to_string_pretty(&state)?)?;
        Ok(())
    }

    /// `snapshots/step-NNNNNN/`: the run directory as of the last checkpoint (written
    /// just before), without the optimizer state, loadable by `load_run` (and so by
    /// `unimpa eval --checkpoint`).
    /// Written under a temporary name and renamed, so a reader that polls for
    /// snapshots (scripts/success_curve.sh) never sees a half-copied one.
    fn save_snapshot(&self) -> anyhow::Result<PathBuf> {
        let root = self.out.join(files::SNAPSHOTS);
        let dir = root.join(format!("step-{:06}", self.step));
        let tmp = root.join(format!(".step-{:06}.partial", self.step));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(tmp.join(files::CHECKPOINT_DIR)).with_context(|| format!("creating {}", tmp.display()))?;
        for f in [files::CONFIG, files::STATS, files::MODEL, files::STATE, files::EMA] {
            let src = self.out.join(f);
            if src.exists() {
                std::fs::copy(&src, tmp.join(f)).with_context(|| format!("copying {} to {}", src.display(), tmp.display()))?;
            }
        }
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::rename(&tmp, &dir).with_context(|| format!("renaming {} to {}", tmp.display(), dir.display()))?;
        tracing::info!(step = self.step, dir = %dir.display(), "snapshot");
        Ok(dir)
    }

    pub fn plot(&self) -> anyhow::Result<()> {
        let text = std::fs::read_to_string(self.out.join(files::METRICS)).unwrap_or_default();
        let lines: Vec<Metrics> = text.lines().filter_map(|l| serde_json::from_str::<Metrics>(l).ok()).collect();
        let pts: Vec<(f64, f64)> = lines.iter().map(|m| (m.step as f64, m.loss)).collect();
        plot::loss_curve(&self.out.join(files::LOSS_PLOT), &pts)?;
        if self.cfg.stage2.is_some() {
            // terms.png: L_act (blue), L_lat (red), L_pix (green), gate firing rate (orange).
            let series = |f: fn(&Metrics) -> Option<f64>| -> Vec<(f64, f64)> {
                lines.iter().filter_map(|m| f(m).map(|v| (m.step as f64, v))).collect()
            };
            plot::curves(
                &self.out.join("terms.png"),
                &[
                    (series(|m| m.l_act), plot::BLUE),
                    (series(|m| m.l_lat), plot::RED),
                    (series(|m| m.l_pix), plot::GREEN),
                    (series(|m| m.gate_rate), plot::RGBColor(255, 150, 0)),
                ],
            )?;
        }
        Ok(())
    }
}

/// Running means between log lines, the metrics file, checkpoints and the plot.
pub struct Logger {
    file: std::fs::File,
    start: Instant,
    window: Instant,
    acc: (f64, f64, usize),
    terms: (f64, f64, usize),
    pixel: ([f64; 3], usize),
    privileged: (f64, f64, usize),
    pub lines: Vec<Metrics>,
}

impl Logger {
    pub fn open(learner: &Learner) -> anyhow::Result<Self> {
        let mpath = learner.out_dir().join(files::METRICS);
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&mpath)
            .with_context(|| format!("opening {}", mpath.display()))?;
        Ok(Self {
            file,
            start: Instant::now(),
            window: Instant::now(),
            acc: (0.0, 0.0, 0),
            terms: (0.0, 0.0, 0),
            pixel: ([0.0; 3], 0),
            privileged: (0.0, 0.0, 0),
            lines: Vec::new(),
        })
    }

    /// Records one step; at log / checkpoint / final steps writes the line, the checkpoint and the plot.
    pub fn after_step(
        &mut self,
        l: &Learner,
        loss: f64,
        gn: f64,
        lr: f64,
        epoch: usize,
        stop: usize,
    ) -> anyhow::Result<Option<Metrics>> {
        self.acc = (self.acc.0 + loss, self.acc.1 + gn, self.acc.2 + 1);
        if let Some((a, l)) = l.last_terms {
            self.terms = (self.terms.0 + a, self.terms.1 + l, self.terms.2 + 1);
        }
        if let Some((p, r)) = l.last_privileged {
            self.privileged = (self.privileged.0 + p, self.privileged.1 + r, self.privileged.2 + 1);
        }
        if let Some((p, g, r)) = l.last_pixel {
            let s = &mut self.pixel;
            s.0 = [s.0[0] + p, s.0[1] + g, s.0[2] + r];
            s.1 += 1;
        }
        let t = &l.cfg.train;
        let mut logged = None;
        if l.step.is_multiple_of(t.log_every.max(1)) || l.step == stop {
            let n = self.acc.2.max(1);
            let secs = self.window.elapsed().as_secs_f64().max(1e-9);
            let tn = self.terms.2;
            let m = Metrics {
                step: l.step,
                epoch,
                loss: self.acc.0 / n as f64,
                l_act: (tn > 0).then(|| self.terms.0 / tn as f64),
                l_lat: (tn > 0).then(|| self.terms.1 / tn as f64),
                l_pix: (self.pixel.1 > 0).then(|| self.pixel.0[0] / self.pixel.1 as f64),
                gate_rate: (self.pixel.1 > 0).then(|| self.pixel.0[1] / self.pixel.1 as f64),
                retrieval_sim: (self.pixel.1 > 0).then(|| self.pixel.0[2] / self.pixel.1 as f64),
                l_priv: (self.privileged.2 > 0).then(|| self.privileged.0 / self.privileged.2 as f64),
                priv_rmse: (self.privileged.2 > 0).then(|| self.privileged.1 / self.privileged.2 as f64),
                lr,
                grad_norm: self.acc.1 / n as f64,
                samples_per_s: (n * t.batch_size) as f64 / secs,
                elapsed_s: self.start.elapsed().as_secs_f64(),
            };
            writeln!(self.file, "{}", serde_json::to_string(&m)?)?;
            self.acc = (0.0, 0.0, 0);
            self.terms = (0.0, 0.0, 0);
            self.pixel = ([0.0; 3], 0);
            self.privileged = (0.0, 0.0, 0);
            self.window = Instant::now();
            self.lines.push(m.clone());
            logged = Some(m);
        }
        // A snapshot step is a checkpoint step too: the snapshot copies the checkpoint's files.
        let snapshot = t.snapshot_every > 0 && l.step.is_multiple_of(t.snapshot_every);
        if l.step.is_multiple_of(t.checkpoint_every.max(1)) || l.step == stop || snapshot {
            l.save_checkpoint(epoch)?;
            if snapshot {
                l.save_snapshot()?;
            }
            l.plot()?;
        }
        Ok(logged)
    }
}

/// In-process training (`unimpa train`): a [`BatchSource`] feeding a [`Learner`].
pub struct Trainer<'a> {
    pub source: BatchSource<'a>,
    pub learner: Learner,
}

impl<'a> Trainer<'a> {
    pub fn new(cfg: TrainConfig, ds: &'a LeRobotDataset, out: &Path) -> anyhow::Result<Self> {
        let mut learner = Learner::new(cfg.clone(), &ds.root.join("meta/stats.json"), out)?;
        learner.attach_dataset(ds)?;
        let mut source = BatchSource::new(&cfg, ds)?;
        // Same data order as an uninterrupted run.
        source.seek(learner.step)?;
        Ok(Self { source, learner })
    }

    /// Trains to `train.steps` (or stops early at `until`, checkpointed, for a
    /// later resume), logging, checkpointing and plotting along the way.
    pub fn run(&mut self, until: Option<usize>) -> anyhow::Result<Vec<Metrics>> {
        let total = self.learner.cfg.train.steps;
        let stop = until.unwrap_or(total).min(total);
        let bar = indicatif::ProgressBar::new(total as u64);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} train [{bar:30}] {pos}/{len} steps {msg} ({elapsed} / eta {eta})")
                .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_position(self.learner.step as u64);
        tracing::info!(
            params = self.learner.param_count(),
            frames = self.source.frames(),
            dataset_frames = self.source.ds.num_frames(),
            batch = self.learner.cfg.train.batch_size,
            steps = total,
            start = self.learner.step,
            "training"
        );
        let mut log = Logger::open(&self.learner)?;
        let (source, learner) = (&mut self.source, &mut self.learner);
        // The next batch is assembled (gathered, augmented) on a second thread
        // while this one trains on the current one. Batches are drawn in the
        // same order from the same seeded streams, so the run is unchanged;
        // the loader's serial work (colour jitter, paraphrases) leaves the step's path.
        std::thread::scope(|scope| -> anyhow::Result<()> {
            let n = stop.saturating_sub(learner.step);
            // At most two batches ahead: one in the channel, one being assembled.
            let (tx, rx) = std::sync::mpsc::sync_channel::<anyhow::Result<(RawBatch, usize)>>(1);
            scope.spawn(move || {
                for _ in 0..n {
                    let item = source.next_batch().map(|b| (b, source.epoch()));
                    let failed = item.is_err();
                    // A closed channel: the trainer stopped on an error of its own.
                    if tx.send(item).is_err() || failed {
                        break;
                    }
                }
            });
            for _ in 0..n {
                let (raw, epoch) = rx.recv().map_err(|_| anyhow::anyhow!("the batch loader thread stopped"))??;
                let (loss, gn, lr) = learner.train_step(&raw)?;
                bar.inc(1);
                let Some(m) = log.after_step(learner, loss, gn, lr, epoch, stop)? else { continue };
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
            }
            Ok(())
        })?;
        bar.finish();
        Ok(log.lines)
    }
}
