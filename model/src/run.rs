//! Training configuration (`unimpa train --config <yml>`): the model (a
//! preset plus overrides), which dataset features feed it, and the
//! optimiser. Unknown keys are errors that name the key and the file.

use crate::PolicyConfig;
use serde::{Deserialize, Serialize};
use std::path::Path;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataConfig {
    /// Image features, one per model view, in order.
    #[serde(default = "default_views")]
    pub views: Vec<String>,
    #[serde(default = "default_state")]
    pub state: String,
    #[serde(default = "default_action")]
    pub action: String,
    /// `mean_std` or `quantile` (state and action), from the dataset's stats.
    #[serde(default = "default_norm")]
    pub norm: String,
    /// Train on the first N episodes of each task only (a data-scaling run on a
    /// bigger dataset); every episode when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes_per_task: Option<usize>,
    /// Training-time augmentation (random shift, colour jitter, instructions); off when absent.
    #[serde(default, skip_serializing_if = "crate::augment::AugmentConfig::is_off")]
    pub augment: crate::augment::AugmentConfig,
    /// Privileged supervision: the model's privileged head learns to predict these
    /// simulator-only values from the images (off when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub privileged: Option<PrivilegedConfig>,
}

/// Key `data.privileged`: an auxiliary regression of simulator-only state (say the
/// object's and the goal's positions) from the image tokens, `weight * MSE` of the
/// privileged head against the `feature`'s `dims`, normalised like the state. What the
/// recorder stores as `observation.environment_state` is Meta-World's 39-value
/// observation: 4..7 the object's position, 36..39 the goal's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PrivilegedConfig {
    #[serde(default = "default_privileged_feature")]
    pub feature: String,
    pub dims: Vec<usize>,
    #[serde(default = "default_privileged_weight")]
    pub weight: f64,
    /// With `model.privileged_token`: in training the token reads the true values plus
    /// Gaussian noise of this std (normalised units; the head's held-out error is about
    /// 0.2-0.3 there) instead of the head's estimate, so the action expert learns to rely
    /// on the token from the first step (teacher forcing); at deploy it reads the estimate
    /// as before. Absent: the token reads the estimate in training too.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher_noise: Option<f64>,
}

fn default_privileged_feature() -> String {
    "observation.environment_state".into()
}
fn default_privileged_weight() -> f64 {
    1.0
}

fn default_views() -> Vec<String> {
    vec!["observation.images.corner4".into(), "observation.images.gripper".into()]
}
fn default_state() -> String {
    "observation.state".into()
}
fn default_action() -> String {
    "action".into()
}
fn default_norm() -> String {
    "mean_std".into()
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            views: default_views(),
            state: default_state(),
            action: default_action(),
            norm: default_norm(),
            episodes_per_task: None,
            augment: Default::default(),
            privileged: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    pub steps: usize,
    pub batch_size: usize,
    /// Peak learning rate (after warm-up).
    pub lr: f64,
    #[serde(default)]
    pub warmup: usize,
    /// The cosine decay ends at `lr * final_lr_ratio`.
    #[serde(default = "default_final")]
    pub final_lr_ratio: f64,
    #[serde(default = "default_b1")]
    pub beta1: f64,
    #[serde(default = "default_b2")]
    pub beta2: f64,
    #[serde(default = "default_wd")]
    pub weight_decay: f64,
    /// Global gradient-norm clip (0 = off).
    #[serde(default = "default_clip")]
    pub grad_clip: f64,
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "default_log")]
    pub log_every: usize,
    #[serde(default = "default_ckpt")]
    pub checkpoint_every: usize,
    /// Decay of the exponential moving average of the weights (0 = off; e.g.
    /// 0.999). With it, `checkpoint/ema.safetensors` holds the average and the
    /// deploy nodes load it (see [`load_run`]).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub ema: f64,
    /// Every this many steps (0 = off) the checkpoint's weights are also kept as a
    /// loadable run directory `snapshots/step-NNNNNN/` (config, stats, model and EMA
    /// weights; no optimizer state): the points of a success-vs-steps curve, and the
    /// checkpoints a validation seed chooses from.
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub snapshot_every: usize,
    /// Threads a step's batch is split over (`1`: one pass on one thread). Each takes an equal
    /// share of the samples through the forward and backward pass and the gradients are added,
    /// weighted by share: the batch's gradient up to summation order, and about 1.9x the
    /// samples/s on 2 cores (docs/benchmarks.md). Not with L_pix (`stage2.lambda_pix` > 0),
    /// whose gated mean runs as one pass.
    #[serde(default = "default_workers")]
    pub workers: usize,
}

fn default_workers() -> usize {
    2
}

fn is_zero_usize(x: &usize) -> bool {
    *x == 0
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn default_final() -> f64 {
    0.1
}
fn default_b1() -> f64 {
    0.9
}
fn default_b2() -> f64 {
    0.95
}
fn default_wd() -> f64 {
    1e-4
}
fn default_clip() -> f64 {
    1.0
}
fn default_log() -> usize {
    10
}
fn default_ckpt() -> usize {
    500
}

/// The file as written: `model` is a preset name plus overrides.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct TrainFile {
    model: serde_yaml::Value,
    #[serde(default)]
    data: DataConfig,
    train: OptimConfig,
    #[serde(default)]
    stage2: Option<Stage2Config>,
}

/// UniMPA stage 2 (paper Sec. 3.5, L_UniMPA = L_act + lambda_lat L_lat (+
/// lambda_pix L_pix)): the frozen V-JEPA features of the frame at t + Delta
/// supervise h_lat(Z_tr), and the memory's per-frame priors bias the flow
/// source, `eps_tilde = eps + lambda_p P_a`. Needs a `unimpa-*` model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Stage2Config {
    /// Paper: 1.0 (LIBERO), 0.01 (the others).
    #[serde(default = "default_lambda")]
    pub lambda_lat: f64,
    /// Delta, in frames.
    #[serde(default = "default_horizon")]
    pub horizon: usize,
    /// Feature cache model id (`<dataset>/features/vjepa-<id>`); the only one when unset.
    #[serde(default)]
    pub features: Option<String>,
    /// Per-frame priors file (`unimpa memory priors`); none = plain Gaussian source.
    #[serde(default)]
    pub prior: Option<std::path::PathBuf>,
    #[serde(default = "default_lambda")]
    pub lambda_p: f64,
    /// How the prior enters: `bias` (default, Eq. prototype_source_distribution:
    /// eps + lambda_p P_a) or `condition` (Tab. ablation_action_prior, "Prior as
    /// Condition Only": P_a is an input of the action expert, the source stays
    /// eps; needs `model.prior_condition: true`).
    #[serde(default, skip_serializing_if = "PriorUse::is_bias")]
    pub prior_use: PriorUse,
    /// L_pix weight (Memory-Grounded Pixel Future Calibration; paper 1.0); 0 = off.
    /// Needs `model.world.pixel`, `memory` and `bank`.
    #[serde(default)]
    pub lambda_pix: f64,
    /// Stage-1 memory run and its bank: the pixel head's memory u_bar_v is
    /// retrieved with q_v = g_v(F_hat) of the main view (Eq. visual_memory_query),
    /// the sample's own episode left out.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub memory: Option<std::path::PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bank: Option<std::path::PathBuf>,
    /// The trigger gate m_t that selects the frames L_pix trains on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub gate: Option<GateConfig>,
    /// false: the pixel head's memory input u_bar_v is all zeros, nothing is
    /// retrieved (Tab. ablation_memory, "w/o Visual-Action Bank").
    #[serde(default = "default_true", skip_serializing_if = "is_true")]
    pub visual_memory: bool,
}

/// How stage 2 uses the per-frame priors (key `stage2.prior_use`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PriorUse {
    /// The flow source is `eps + lambda_p P_a` (UniMPA).
    #[default]
    Bias,
    /// P_a conditions the action expert; the source is `eps`.
    Condition,
}

impl PriorUse {
    fn is_bias(&self) -> bool {
        *self == Self::Bias
    }
}

fn default_true() -> bool {
    true
}

fn is_true(b: &bool) -> bool {
    *b
}

/// Trigger gate of stage 2 (paper Eqs. latent_transition_score .. binary_trigger_gate).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GateConfig {
    /// latent-action (default), latent-only, action-only, dense, `!random {rate: r}`.
    #[serde(default)]
    pub variant: crate::trigger::GateVariant,
    pub thresholds: crate::trigger::Thresholds,
}

fn default_lambda() -> f64 {
    1.0
}
fn default_horizon() -> usize {
    5
}

/// The resolved config, saved as `<run>/config.yml` (and in the checkpoint).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub model: PolicyConfig,
    pub data: DataConfig,
    pub train: OptimConfig,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stage2: Option<Stage2Config>,
}

impl TrainConfig {
    pub fn from_yaml_str(text: &str, origin: &str) -> anyhow::Result<Self> {
        let f: TrainFile = serde_yaml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        let mut model = PolicyConfig::from_yaml_value(f.model, &format!("{origin}: key 'model'"))?;
        // `data.privileged` sizes the model's privileged head unless the model says so itself.
        if let (Some(p), 0) = (&f.data.privileged, model.privileged_dim) {
            model.privileged_dim = p.dims.len();
        }
        let c = TrainConfig { model, data: f.data, train: f.train, stage2: f.stage2 };
        c.validate().map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        Ok(c)
    }

    /// The config in `text` with `KEY=VALUE` overrides applied first (`--set
    /// data.augment.shift=0`, `train.ema=0.999`): KEY is a dotted path into the
    /// YAML document (missing maps are created), VALUE is read as YAML.
    pub fn from_yaml_with_overrides(text: &str, origin: &str, overrides: &[String]) -> anyhow::Result<Self> {
        if overrides.is_empty() {
            return Self::from_yaml_str(text, origin);
        }
        let mut doc: serde_yaml::Value = serde_yaml::from_str(text).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
        for kv in overrides {
            let (k, v) = kv.split_once('=').ok_or_else(|| anyhow::anyhow!("--set {kv}: expected KEY=VALUE"))?;
            let value: serde_yaml::Value =
                serde_yaml::from_str(v).map_err(|e| anyhow::anyhow!("--set {kv}: the value is not YAML: {e}"))?;
            let mut node = &mut doc;
            let parts: Vec<&str> = k.trim().split('.').collect();
            if parts.iter().any(|p| p.is_empty()) {
                anyhow::bail!("--set {kv}: expected a dotted key like train.ema");
            }
            for (i, part) in parts.iter().enumerate() {
                if node.is_null() {
                    *node = serde_yaml::Value::Mapping(Default::default());
                }
                let serde_yaml::Value::Mapping(map) = node else {
                    anyhow::bail!("--set {kv}: '{}' is not a map in {origin}", parts[..i].join("."))
                };
                let key = serde_yaml::Value::String(part.to_string());
                if i + 1 == parts.len() {
                    map.insert(key, value.clone());
                    break;
                }
                node = map.entry(key).or_insert(serde_yaml::Value::Null);
            }
        }
        let text = serde_yaml::to_string(&doc)?;
        Self::from_yaml_str(&text, &format!("{origin} with --set {}", overrides.join(" ")))
    }

    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Self::from_yaml_str(&text, &path.display().to_string())
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        let t = &self.train;
        if t.steps == 0 || t.batch_size == 0 {
            anyhow::bail!("keys 'train.steps' and 'train.batch_size' must be >= 1");
        }
        if !(t.lr.is_finite() && t.lr > 0.0) {
            anyhow::bail!("key 'train.lr' = {}: expected a positive number", t.lr);
        }
        if !(0.0..1.0).contains(&t.beta1) || !(0.0..1.0).contains(&t.beta2) {
            anyhow::bail!("keys 'train.beta1/beta2' must be in [0, 1)");
        }
        if self.data.views.len() != self.model.views {
            anyhow::bail!(
                "key 'data.views' lists {} image features, 'model.views' is {}",
                self.data.views.len(),
                self.model.views
            );
        }
        if !(0.0..1.0).contains(&t.ema) {
            anyhow::bail!("key 'train.ema' = {}: expected a decay in [0, 1) (0 = off, e.g. 0.999)", t.ema);
        }
        let half = self.model.vision.image_size / 2;
        if self.data.augment.shift > half {
            anyhow::bail!(
                "key 'data.augment.shift' = {}: expected at most half the model's image size ({half})",
                self.data.augment.shift
            );
        }
        if let Some(c) = &self.data.augment.color {
            c.validate().map_err(anyhow::Error::msg)?;
        }
        if let Some(l) = &self.data.augment.language {
            l.validate().map_err(anyhow::Error::msg)?;
        }
        let want = self.data.privileged.as_ref().map_or(0, |p| p.dims.len());
        if let Some(p) = &self.data.privileged {
            if p.dims.is_empty() || !(p.weight.is_finite() && p.weight > 0.0) {
                anyhow::bail!(
                    "key 'data.privileged': expected a non-empty 'dims' list and a 'weight' > 0, got dims {:?} and weight {}",
                    p.dims,
                    p.weight
                );
            }
        }
        if let Some(p) = &self.data.privileged {
            if let Some(n) = p.teacher_noise {
                if !(n.is_finite() && n >= 0.0) || !self.model.privileged_token {
                    anyhow::bail!(
                        "key 'data.privileged.teacher_noise' = {n}: expected a std >= 0 together with \
                         'model.privileged_token': true (it is the noise on the values that token reads in training)"
                    );
                }
            }
        }
        if self.model.privileged_token && self.model.privileged_dim == 0 {
            anyhow::bail!(
                "key 'model.privileged_token' = true: expected a privileged head to read ('data.privileged' sets one; model.privileged_dim is 0)"
            );
        }
        if self.model.privileged_dim != want {
            anyhow::bail!(
                "key 'model.privileged_dim' = {}: expected {want}, the length of 'data.privileged.dims' (the head predicts those values)",
                self.model.privileged_dim
            );
        }
        if !matches!(self.data.norm.as_str(), "mean_std" | "quantile") {
            anyhow::bail!("key 'data.norm' = {:?}: expected mean_std or quantile", self.data.norm);
        }
        let conditioned = self.stage2.as_ref().is_some_and(|s2| s2.prior_use == PriorUse::Condition);
        if self.model.prior_condition && !conditioned {
            anyhow::bail!(
                "key 'model.prior_condition': true needs 'stage2.prior_use': condition (the prior must be given in training)"
            );
        }
        if let Some(s2) = &self.stage2 {
            if self.model.world.is_none() {
                anyhow::bail!("key 'stage2' needs a model with a World Expert (key 'model.preset': unimpa-tiny / unimpa-small / unimpa-paper)");
            }
            if ![s2.lambda_lat, s2.lambda_p, s2.lambda_pix].iter().all(|l| l.is_finite() && *l >= 0.0) {
                anyhow::bail!("keys 'stage2.lambda_lat' / 'stage2.lambda_p' / 'stage2.lambda_pix' must be numbers >= 0");
            }
            if s2.prior_use == PriorUse::Condition && (s2.prior.is_none() || !self.model.prior_condition) {
                anyhow::bail!(
                    "key 'stage2.prior_use' = condition needs a priors file (key 'stage2.prior') and a policy with a prior input (key 'model.prior_condition': true)"
                );
            }
            if s2.lambda_pix > 0.0 {
                if self.model.world.as_ref().and_then(|w| w.pixel.as_ref()).is_none() {
                    anyhow::bail!("key 'stage2.lambda_pix' > 0 needs a pixel head (key 'model.world.pixel')");
                }
                if s2.memory.is_none() || s2.bank.is_none() || s2.gate.is_none() {
                    anyhow::bail!("key 'stage2.lambda_pix' > 0 needs 'stage2.memory', 'stage2.bank' and 'stage2.gate'");
                }
            }
        }
        Ok(())
    }
}

/// Files of a run directory (`unimpa train --out <dir>`).
pub mod files {
    /// The resolved training config.
    pub const CONFIG: &str = "config.yml";
    /// Dataset statistics (LeRobot `stats.json` format) used to normalise.
    pub const STATS: &str = "stats.json";
    pub const METRICS: &str = "metrics.jsonl";
    pub const LOSS_PLOT: &str = "loss.png";
    pub const CHECKPOINT_DIR: &str = "checkpoint";
    pub const MODEL: &str = "checkpoint/model.safetensors";
    pub const OPTIMIZER: &str = "checkpoint/optimizer.safetensors";
    pub const STATE: &str = "checkpoint/state.json";
    /// The exponential moving average of the weights (`train.ema` > 0); what
    /// inference loads when present.
    pub const EMA: &str = "checkpoint/ema.safetensors";
    /// Kept copies of the checkpoint (`train.snapshot_every`), one run directory each.
    pub const SNAPSHOTS: &str = "snapshots";
}

/// A trained policy loaded from a run directory, for inference.
pub struct LoadedRun {
    pub cfg: TrainConfig,
    pub policy: crate::Policy,
    pub step: usize,
    pub dir: std::path::PathBuf,
    /// The weights file loaded (`checkpoint/ema.safetensors` or `checkpoint/model.safetensors`).
    pub weights: std::path::PathBuf,
}

/// The largest model [`load_run`] builds: 4e9 parameters, 16 GB of f32 (the paper's preset has 2.9e9).
pub const MAX_PARAMS: u128 = 4_000_000_000;

/// Loads `<dir>/config.yml` and `<dir>/checkpoint/ema.safetensors` (the
/// moving average of the weights, when the run kept one) or else
/// `<dir>/checkpoint/model.safetensors`; every
/// problem (missing file, truncated weights, a checkpoint of another config)
/// is an error naming the file.
pub fn load_run(dir: &Path, dev: &candle_core::Device) -> anyhow::Result<LoadedRun> {
    let cfg_path = dir.join(files::CONFIG);
    if !cfg_path.exists() {
        anyhow::bail!("{}: no trained run here (missing {}); train one with `unimpa train`", dir.display(), files::CONFIG);
    }
    let text = std::fs::read_to_string(&cfg_path).map_err(|e| anyhow::anyhow!("{}: {e}", cfg_path.display()))?;
    let cfg: TrainConfig = serde_yaml::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", cfg_path.display()))?;
    cfg.validate().map_err(|e| anyhow::anyhow!("{}: {e}", cfg_path.display()))?;
    // The model's size before any weight is allocated: each dimension is bounded by
    // `validate`, their products here (a config within the bounds can still ask for more
    // memory than any machine has, which would abort the process instead of failing).
    let params: u128 = crate::shapes::record(|vb| crate::Policy::new(&cfg.model, vb))?
        .iter()
        .map(|(_, s)| s.iter().map(|&d| d as u128).product::<u128>())
        .sum();
    if params > MAX_PARAMS {
        anyhow::bail!("{}: the model has {params} parameters, more than this loader accepts ({MAX_PARAMS})", cfg_path.display());
    }
    // The moving average of the weights when the run kept one (train.ema), the weights otherwise.
    let ema = dir.join(files::EMA);
    let mpath = if ema.exists() { ema } else { dir.join(files::MODEL) };
    let (tensors, meta) = crate::train::load_safetensors(&mpath, dev)?;
    let step = meta.get("step").and_then(|s| s.parse().ok()).unwrap_or(0);
    tracing::info!(weights = %mpath.display(), step, "policy weights");
    // Checked against the model's variables (names, shapes, nothing extra), then
    // rebuilt over the same storage as plain tensors: inference records no ops.
    let vm = candle_nn::VarMap::new();
    crate::Policy::new(&cfg.model, candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, dev))?;
    crate::train::assign_vars(&vm, &tensors, &mpath.display().to_string())?;
    let policy = crate::Policy::new(&cfg.model, crate::train::inference_builder(&vm, dev)?)?;
    Ok(LoadedRun { cfg, policy, step, dir: dir.to_path_buf(), weights: mpath })
}

/// Writes an untrained (seeded random) run directory: `config.yml`, the given
/// `stats.json` text and `checkpoint/model.safetensors`. For tests and graph
/// smoke runs; `unimpa train` writes the real thing.
pub fn init_run(dir: &Path, cfg: &TrainConfig, seed: u64, stats_json: &str) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir.join(files::CHECKPOINT_DIR))?;
    std::fs::write(dir.join(files::CONFIG), serde_yaml::to_string(cfg)?)?;
    std::fs::write(dir.join(files::STATS), stats_json)?;
    let vm = candle_nn::VarMap::new();
    crate::Policy::new(&cfg.model, candle_nn::VarBuilder::from_varmap(&vm, candle_core::DType::F32, &candle_core::Device::Cpu))?;
    crate::train::seeded_init(&vm, seed)?;
    let w: Vec<(String, candle_core::Tensor)> =
        crate::train::sorted_vars(&vm).into_iter().map(|(n, v)| (n, v.as_tensor().clone())).collect();
    let mut meta = std::collections::HashMap::new();
    meta.insert("step".to_string(), "0".to_string());
    crate::train::save_safetensors(&dir.join(files::MODEL), &w, meta)
}

/// A `stats.json` with mean 0 / std 1 (min -1, max 1) for the given features: for tests.
pub fn unit_stats_json(features: &[(&str, usize)]) -> String {
    let mut m = serde_json::Map::new();
    for (name, d) in features {
        let v = |x: f64| serde_json::Value::from(vec![x; *d]);
        m.insert(
            name.to_string(),
            serde_json::json!({"mean": v(0.0), "std": v(1.0), "min": v(-1.0), "max": v(1.0), "count": [1],
                "q01": v(-1.0), "q10": v(-0.8), "q50": v(0.0), "q90": v(0.8), "q99": v(1.0)}),
        );
    }
    serde_json::Value::Object(m).to_string()
}

/// The tiny test config (preset `tiny`, default features, a short schedule).
pub fn tiny_train_config() -> TrainConfig {
    TrainConfig {
        model: PolicyConfig::preset("tiny").unwrap_or_else(|e| panic!("{e}")),
        data: DataConfig::default(),
        train: OptimConfig {
            steps: 10,
            batch_size: 2,
            lr: 1e-3,
            warmup: 0,
            final_lr_ratio: 0.1,
            beta1: 0.9,
            beta2: 0.95,
            weight_decay: 0.0,
            grad_clip: 1.0,
            seed: 0,
            log_every: 1,
            checkpoint_every: 10,
            ema: 0.0,
            snapshot_every: 0,
            workers: default_workers(),
        },
        stage2: None,
    }
}
