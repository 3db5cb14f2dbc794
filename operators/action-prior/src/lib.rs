//! `action-prior`: the Action-Visual Memory Bank at deployment (paper Sec.
//! "Action-Manifold Prototype Refinement", Eqs. action_memory_query,
//! prototype_source_distribution).
//!
//! The node keeps the executed actions of the running episode (the broker's
//! `action` output). On every `plan_request` it forms `H_t` (the last `M`
//! actions, zeros before the episode start), queries the bank with
//! `q_a = g_a(H_t)` by coarse-to-fine retrieval, and answers with:
//!
//! - `biased-flow` (default) and `condition-only`: `prior` = the Action
//!   Proposer's `P_a = h_prior([phi_prev(H_t), u_bar_a])` [K, D] in raw action
//!   units; the flow denoiser normalises it with its own statistics and
//!   starts from `x_1 = eps + lambda_p P_a` (biased flow, `PRIOR=bias`), or
//!   (`condition-only`, `PRIOR=condition`) feeds it to a checkpoint trained
//!   with `stage2.prior_use: condition` as the action expert's input while
//!   the source stays `eps`. The variant travels as metadata `variant`, and
//!   the denoiser refuses a prior of the other kind;
//! - `none`: a zero prior (the denoiser's plain Gaussian source);
//! - `nn-copy`: the nearest entry's stored chunk A_t, sent as `action_chunk`
//!   (normalised like the policy's) straight to the chunk broker.
//!
//! Every answer carries the request's episode/step and the retrieval's best
//! similarity (`similarity`) and entry (`entry`) as metadata, and where that
//! entry came from (`match_episode`, `match_t`: bank episode and frame).

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use memory_trainer::LoadedMemory;
use unimpa_model::bank::{Bank, Direction};
use unimpa_model::retrieval::{Mode, Window};
use unimpa_msg::meta::{carry_ids, episode_step};
use unimpa_msg::node::{env_parse, env_path};
use unimpa_msg::{
    Bindings, DType, Dim, Input, MetadataParameters, NodeSchema, Operator, Outputs, Parameter, Payload, PortSpec, TensorMsg,
};

/// How the retrieved experience reaches the action (Tab. ablation_action_prior).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    None,
    ConditionOnly,
    BiasedFlow,
    NnCopy,
}

impl Variant {
    pub fn parse(s: &str) -> anyhow::Result<Self> {
        Ok(match s {
            "none" => Self::None,
            "condition-only" => Self::ConditionOnly,
            "biased-flow" => Self::BiasedFlow,
            "nn-copy" => Self::NnCopy,
            other => bail!("env VARIANT = {other:?}: expected none, condition-only, biased-flow or nn-copy"),
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::None => "none",
            Self::ConditionOnly => "condition-only",
            Self::BiasedFlow => "biased-flow",
            Self::NnCopy => "nn-copy",
        }
    }
}

/// Parses the retrieval mode: `coarse-to-fine` (causal window = the memory's
/// causal history), `local:<n>`, `global`, `nearest`.
pub fn parse_mode(s: &str, tau: f32, causal: usize) -> anyhow::Result<Mode> {
    Ok(match s {
        "coarse-to-fine" => Mode::CoarseToFine { tau, window: Window::Causal(causal) },
        "global" => Mode::Global { tau },
        "nearest" => Mode::Nearest,
        other => match other.strip_prefix("local:").map(str::parse::<usize>) {
            Some(Ok(n)) => Mode::CoarseToFine { tau, window: Window::Local(n) },
            _ => bail!("env RETRIEVAL = {other:?}: expected coarse-to-fine, local:<n>, global or nearest"),
        },
    })
}

/// One answer of the prior.
#[derive(Debug, Clone, PartialEq)]
pub struct Prior {
    /// `[K, D]`: raw units for `prior`, normalised for `nn-copy`'s `action_chunk`.
    pub values: Vec<f32>,
    pub similarity: f32,
    pub entry: usize,
}

/// The Action-Visual bank with the frozen g_a and the Action Proposer.
pub struct ActionPrior {
    pub mem: LoadedMemory,
    pub bank: Bank,
    pub variant: Variant,
    pub mode: Mode,
    /// false: P_a is the retrieved prototype decoded by D_a alone, without the
    /// Action Proposer's fusion with the history (Tab. ablation_action_prior,
    /// "w/o Action Proposer"; env PROPOSER=off).
    pub proposer: bool,
    episode: Option<i64>,
    /// Executed actions of the running episode, raw units, by step.
    history: Vec<(i64, Vec<f32>)>,
}

impl ActionPrior {
    pub fn new(mem: LoadedMemory, bank: Bank, variant: Variant, mode: Mode) -> anyhow::Result<Self> {
        if bank.header.encoders != mem.id {
            bail!(
                "bank {} was built by encoders {}, the memory run has {}: rebuild the bank with `unimpa memory bank`",
                bank.path.display(),
                bank.header.encoders,
                mem.id
            );
        }
        if bank.is_empty() {
            bail!("bank {} is empty", bank.path.display());
        }
        Ok(Self { mem, bank, variant, mode, proposer: true, episode: None, history: Vec::new() })
    }

    /// Records the action executed at `step` of `episode` (a new episode clears the history).
    pub fn observe(&mut self, episode: i64, step: i64, action: &[f32]) -> anyhow::Result<()> {
        let d = self.mem.cfg.action_dim;
        if action.len() != d || action.iter().any(|v| !v.is_finite()) {
            bail!("action at episode {episode} step {step}: expected {d} finite values, got {action:?}");
        }
        if self.episode != Some(episode) {
            self.episode = Some(episode);
            self.history.clear();
            // Online memory growth: the memory writer may have appended the last rollout.
            let before = self.bank.len();
            match self.bank.reload_if_grown() {
                Ok(true) => {
                    tracing::info!(episode, entries = self.bank.len(), added = self.bank.len() - before, "bank grew; reloaded")
                }
                Ok(false) => {}
                Err(e) => tracing::warn!(episode, "bank reload failed, keeping the loaded entries: {e:#}"),
            }
        }
        match self.history.last() {
            Some((s, _)) if *s >= step => {
                tracing::warn!(episode, step, last = *s, "action out of order; ignored");
            }
            _ => self.history.push((step, action.to_vec())),
        }
        let keep = self.mem.cfg.history;
        if self.history.len() > keep {
            self.history.drain(..self.history.len() - keep);
        }
        Ok(())
    }

    /// `H_t` `[M, D]` normalised, for a plan at `step` of `episode`: the actions
    /// of steps `step - M .. step - 1`, zeros where there are none.
    pub fn history(&self, episode: i64, step: i64) -> Vec<f32> {
        let (m, d) = (self.mem.cfg.history, self.mem.cfg.action_dim);
        let mut out = vec![0f32; m * d];
        if self.episode != Some(episode) {
            return out;
        }
        for (s, a) in &self.history {
            let slot = m as i64 - (step - s);
            if (0..m as i64).contains(&slot) && *s < step {
                let mut v = a.clone();
                self.mem.norm.normalize(&mut v);
                out[slot as usize * d..(slot as usize + 1) * d].copy_from_slice(&v);
            }
        }
        out
    }

    /// The answer to a plan request at `step` of `episode`.
    pub fn prior(&self, episode: i64, step: i64) -> anyhow::Result<Prior> {
        let c = &self.mem.cfg;
        let (m, d, k) = (c.history, c.action_dim, c.chunk);
        if self.variant == Variant::None {
            return Ok(Prior { values: vec![0.0; k * d], similarity: 0.0, entry: 0 });
        }
        let dev = Device::Cpu;
        let h = Tensor::from_vec(self.history(episode, step), (1, m, d), &dev)?;
        let q = self.mem.model.encoders.action_key(&h)?.flatten_all()?.to_vec1::<f32>()?;
        let mode = if self.variant == Variant::NnCopy { Mode::Nearest } else { self.mode };
        // One pass over the bank: the similarities give both the weights and the reported score.
        let keys = self.bank.keys(Direction::Action);
        let sims = keys.similarities(&q);
        let w = keys.weights_from(&sims, mode).map_err(anyhow::Error::msg)?;
        let best = w.iter().max_by(|a, b| a.1.total_cmp(&b.1)).map(|x| x.0).context("empty retrieval")?;
        let similarity = sims.get(best).copied().unwrap_or(0.0);
        let mut values = if self.variant == Variant::NnCopy {
            let mut chunk = self.bank.entries[best].chunk.clone();
            for row in chunk.chunks_exact_mut(d) {
                self.mem.norm.normalize(row);
            }
            chunk
        } else {
            let ubar = Tensor::from_vec(self.bank.pool(Direction::Action, &w), (1, m, c.d_m), &dev)?;
            let p = if self.proposer {
                self.mem.model.proposer.forward(&h, &ubar)?
            } else {
                self.mem.model.encoders.decode_action(&ubar)?
            };
            let mut p = p.flatten_all()?.to_vec1::<f32>()?;
            for row in p.chunks_exact_mut(d) {
                self.mem.norm.unnormalize(row);
            }
            p
        };
        if values.iter().any(|v| !v.is_finite()) {
            bail!("prior for episode {episode} step {step} is not finite; not sent");
        }
        values.truncate(k * d);
        Ok(Prior { values, similarity, entry: best })
    }
}

/// The retrieval's best similarity over a run's plans: what `unimpa eval` reports
/// per condition (issue M item 5: does a perturbed scene change what the memory
/// returns?). Logged once at the end as the `prior summary` line.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SimilarityStats {
    sims: Vec<f32>,
}

impl SimilarityStats {
    pub fn push(&mut self, s: f32) {
        if s.is_finite() {
            self.sims.push(s);
        }
    }

    pub fn len(&self) -> usize {
        self.sims.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sims.is_empty()
    }

    /// `(mean, 10th percentile, minimum)`; `None` before the first plan.
    pub fn summary(&self) -> Option<(f32, f32, f32)> {
        if self.sims.is_empty() {
            return None;
        }
        let mut v = self.sims.clone();
        v.sort_by(f32::total_cmp);
        let mean = v.iter().map(|&x| f64::from(x)).sum::<f64>() / v.len() as f64;
        let p10 = v[(v.len() - 1) / 10];
        Some((mean as f32, p10, v[0]))
    }
}

/// The dora operator around [`ActionPrior`].
pub struct ActionPriorNode {
    pub prior: ActionPrior,
    pub answered: usize,
    pub similarity: SimilarityStats,
}

impl Operator for ActionPriorNode {
    fn schema() -> NodeSchema {
        let (k, d) = (Dim::Sym("K".into()), Dim::Sym("D".into()));
        NodeSchema::new(
            "action-prior",
            "action history -> Action-Visual bank retrieval -> prototype prior P_a (or the nearest chunk)",
        )
        .param("K", Some("CHUNK"), Some(10))
        .param("D", Some("ACTION_DIM"), Some(4))
        .input(
            "action",
            PortSpec::tensor(DType::Float32, &[d.clone()]).describe("executed action (raw units), metadata episode/step"),
        )
        .input("plan_request", PortSpec::text().describe("answer with a prior for this episode/step"))
        .output(
            "prior",
            PortSpec::tensor(DType::Float32, &[k.clone(), d.clone()])
                .optional()
                .describe("P_a in raw action units, metadata episode/step/variant/similarity"),
        )
        .output(
            "action_chunk",
            PortSpec::tensor(DType::Float32, &[k, d]).optional().describe("nn-copy only: the nearest stored chunk, normalised"),
        )
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let run = env_path(env, "MEMORY", "a stage-1 run directory (`unimpa train memory --out`) or its memory.safetensors")?;
        let bank = env_path(env, "BANK", "a bank file (`unimpa memory bank --out`)")?;
        let variant = Variant::parse(&env("VARIANT").unwrap_or_else(|| "biased-flow".into()))?;
        let mem = LoadedMemory::load(&run, &Device::Cpu).with_context(|| format!("env MEMORY={}", run.display()))?;
        let bank = Bank::open_action_side(&bank).with_context(|| format!("env BANK={}", bank.display()))?;
        let (k, d) = (b["K"], b["D"]);
        if (k, d) != (mem.cfg.chunk, mem.cfg.action_dim) {
            bail!("env CHUNK/ACTION_DIM = {k}/{d}: the memory has chunk {} and action_dim {}", mem.cfg.chunk, mem.cfg.action_dim);
        }
        let tau: f32 = env_parse(env, "TAU", mem.cfg.tau as f32, "a positive number")?;
        if !(tau > 0.0 && tau.is_finite()) {
            bail!("env TAU = {tau}: expected a positive number");
        }
        let mode = parse_mode(&env("RETRIEVAL").unwrap_or_else(|| "coarse-to-fine".into()), tau, mem.cfg.causal_history)?;
        tracing::info!(
            variant = variant.name(),
            ?mode,
            entries = bank.len(),
            episodes = bank.episode_ids().len(),
            "action-prior ready"
        );
        let mut prior = ActionPrior::new(mem, bank, variant, mode)?;
        prior.proposer = match env("PROPOSER").as_deref() {
            None | Some("on") => true,
            Some("off") => false,
            Some(o) => bail!("env PROPOSER = {o:?}: expected on (the Action Proposer) or off (the decoded prototype alone)"),
        };
        Ok(Self { prior, answered: 0, similarity: SimilarityStats::default() })
    }

    fn on_stop(&mut self, _out: &mut Outputs) -> anyhow::Result<()> {
        match self.similarity.summary() {
            Some((mean, p10, min)) => tracing::info!(
                plans = self.similarity.len(),
                similarity_mean = mean,
                similarity_p10 = p10,
                similarity_min = min,
                "prior summary"
            ),
            None => tracing::info!(plans = 0, "prior summary"),
        }
        Ok(())
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        let p = input.params;
        let ids = |port: &str| episode_step(p, port);
        match (input.port, &input.payload) {
            ("action", Payload::Tensor(t)) => {
                let (e, s) = ids("action")?;
                self.prior.observe(e, s, &t.values::<f32>()?)
            }
            ("plan_request", Payload::Text(_)) => {
                let (e, s) = ids("plan_request")?;
                let c = &self.prior.mem.cfg;
                let mut meta = MetadataParameters::new();
                carry_ids(p, &mut meta);
                let pr = match self.prior.prior(e, s) {
                    Ok(pr) => {
                        if self.prior.variant != Variant::None {
                            self.similarity.push(pr.similarity);
                        }
                        pr
                    }
                    // The denoiser waits for a prior per plan: answer with the
                    // plain Gaussian source rather than leave it waiting.
                    Err(err) if self.prior.variant != Variant::NnCopy => {
                        tracing::error!(episode = e, step = s, "prior failed, sending a zero prior: {err:#}");
                        meta.insert("error".into(), Parameter::String(format!("{err:#}")));
                        Prior { values: vec![0.0; c.chunk * c.action_dim], similarity: 0.0, entry: 0 }
                    }
                    Err(err) => return Err(err),
                };
                meta.insert("variant".into(), Parameter::String(self.prior.variant.name().into()));
                meta.insert("similarity".into(), Parameter::Float(f64::from(pr.similarity)));
                meta.insert("entry".into(), Parameter::Integer(pr.entry as i64));
                // Where the best match came from: the bank episode (a dataset's episode_index
                // plus the bank's offset) and its frame, for the rollout video's memory panel.
                if let Some(en) = self.prior.bank.entries.get(pr.entry) {
                    if self.prior.variant != Variant::None && !meta.contains_key("error") {
                        meta.insert("match_episode".into(), Parameter::Integer(en.episode as i64));
                        meta.insert("match_t".into(), Parameter::Integer(i64::from(en.t)));
                    }
                }
                let port = if self.prior.variant == Variant::NnCopy { "action_chunk" } else { "prior" };
                out.tensor(port, &TensorMsg::from_vec(&[c.chunk, c.action_dim], pr.values)?, &meta)?;
                self.answered += 1;
                Ok(())
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }
}
