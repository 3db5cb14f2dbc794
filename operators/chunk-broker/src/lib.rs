//! `chunk-broker`: turns action chunks `A_t = [a_t .. a_{t+K-1}]` from the
//! policy into one action per control step.
//!
//! Every observation (`state`, with `episode`/`step` metadata) is a control
//! tick. The broker answers it with the next action of the current chunk, or,
//! when `REPLAN_STEPS` actions of the chunk have been executed (openpi's
//! LIBERO client uses 5) or the chunk is used up, sends `plan_request` for
//! that step and answers with the first action of the chunk that comes back.
//! With `ENSEMBLE` = `m` > 0, the action for a step is the weighted mean over
//! every stored chunk that covers it, weights `exp(-m * age)` with age 0 for
//! the oldest chunk (ACT's temporal ensembling).
//!
//! A plan whose chunk never comes (a message lost between two nodes, seen
//! once in CI: docs/reliability.md) would stall a lockstep loop. With a timer
//! on `tick` and `REASK_MS` > 0, a request left open longer than `REASK_MS`
//! is sent again (counted in `reasked`); a second answer to the same step, or
//! one older than the newest chunk, is dropped as stale.
//!
//! Actions are un-normalised with the dataset statistics (`STATS`: a
//! LeRobot dataset dir or its `meta/stats.json`; `NORM`: `mean_std`,
//! `quantile` or `identity`), clipped to `[ACTION_LOW, ACTION_HIGH]`, and a
//! non-finite result is never sent: the last safe action is held instead.

use anyhow::{bail, Context};
use std::collections::VecDeque;
use std::path::Path;
use std::time::{Duration, Instant};
use unimpa_datasets::{FeatureStats, NormMode, Normalizer};
use unimpa_msg::meta::{carry_ids, get_int, get_str};
use unimpa_msg::node::env_parse;
use unimpa_msg::{Bindings, DType, Dim, Input, MetadataParameters, NodeSchema, Operator, Outputs, Payload, PortSpec, TensorMsg};

/// Plan requests against the chunks that answered them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlanCounts {
    pub requests: usize,
    pub chunks: usize,
    pub answered: usize,
    pub reasked: usize,
    /// Of `reasked`: requests sent again because no chunk came within `REASK_MS`.
    pub timed_out: usize,
    pub dropped: usize,
    /// Chunks for a step already planned (the late first answer to a request
    /// asked again on the timer) or older than the newest chunk: dropped.
    pub stale: usize,
}

/// The tick waiting for a chunk.
#[derive(Debug, Clone)]
struct Pending {
    episode: i64,
    step: i64,
    /// The tick's metadata (the action that answers it carries its ids).
    tick: MetadataParameters,
    /// When the request for it was last sent.
    asked: Instant,
}

/// One received chunk: the step it starts at and its [K, D] actions (un-normalised).
#[derive(Debug, Clone)]
struct Chunk {
    t0: i64,
    actions: Vec<f32>,
}

pub struct ChunkBroker {
    k: usize,
    d: usize,
    replan: usize,
    ensemble: f32,
    norm: Option<Normalizer>,
    low: f32,
    high: f32,
    episode: Option<i64>,
    chunks: VecDeque<Chunk>,
    pending: Option<Pending>,
    /// `REASK_MS`: ask again for a plan open this long (None = never).
    reask_after: Option<Duration>,
    last_safe: Vec<f32>,
    pub sent: usize,
    pub held: usize,
    /// Plan accounting, logged at stop (`unimpa soak` checks it): requests sent
    /// (re-asks included), chunks received, ticks answered from a requested
    /// chunk, re-asks (a chunk that did not cover the waiting step) and chunks
    /// dropped because their episode was over.
    pub plans: PlanCounts,
    /// The sim announced `end_of_run` (or its state stream closed).
    done: bool,
    /// The policy's chunk input closed: ticks get no action (the safety stage holds).
    pub policy_lost: bool,
}

fn load_stats(path: &str, feature: &str) -> anyhow::Result<FeatureStats> {
    let p = Path::new(path);
    if p.is_dir() {
        let ds = unimpa_datasets::LeRobotDataset::open(p)?;
        return ds.stats.get(feature).cloned().with_context(|| format!("STATS={path}: no stats for feature '{feature}'"));
    }
    let all = unimpa_datasets::reader::read_stats_json(p)?;
    all.get(feature).cloned().with_context(|| format!("STATS={path}: no entry '{feature}'"))
}

impl ChunkBroker {
    fn action_for(&self, t: i64) -> Option<Vec<f32>> {
        let covering: Vec<&Chunk> = self.chunks.iter().filter(|c| t >= c.t0 && ((t - c.t0) as usize) < self.k).collect();
        let newest = *covering.last()?;
        if self.ensemble <= 0.0 {
            let i = (t - newest.t0) as usize;
            return Some(newest.actions[i * self.d..(i + 1) * self.d].to_vec());
        }
        let mut acc = vec![0.0f32; self.d];
        let mut wsum = 0.0f32;
        for (age, c) in covering.iter().enumerate() {
            let w = (-self.ensemble * age as f32).exp();
            let i = (t - c.t0) as usize;
            for (a, v) in acc.iter_mut().zip(&c.actions[i * self.d..(i + 1) * self.d]) {
                *a += w * v;
            }
            wsum += w;
        }
        Some(acc.into_iter().map(|a| a / wsum).collect())
    }

    /// Clips to the limits; a non-finite action is replaced by the last safe one.
    fn make_safe(&mut self, mut a: Vec<f32>) -> Vec<f32> {
        if a.iter().any(|v| !v.is_finite()) {
            tracing::error!("non-finite action {a:?}: holding the last safe action");
            self.held += 1;
            return self.last_safe.clone();
        }
        for v in &mut a {
            *v = v.clamp(self.low, self.high);
        }
        self.last_safe = a.clone();
        a
    }

    fn send_action(&mut self, a: Vec<f32>, tick: &MetadataParameters, out: &mut Outputs) -> anyhow::Result<()> {
        let a = self.make_safe(a);
        let mut meta = MetadataParameters::new();
        carry_ids(tick, &mut meta);
        out.tensor("action", &TensorMsg::from_vec(&[self.d], a)?, &meta)?;
        self.sent += 1;
        Ok(())
    }

    fn on_tick(&mut self, e: i64, t: i64, tick: &MetadataParameters, out: &mut Outputs) -> anyhow::Result<()> {
        if self.policy_lost {
            return Ok(());
        }
        if self.episode != Some(e) {
            self.episode = Some(e);
            self.chunks.clear();
            self.pending = None;
            self.last_safe = vec![0.0; self.d];
        }
        let newest_ok = self.chunks.back().is_some_and(|c| t >= c.t0 && ((t - c.t0) as usize) < self.replan.min(self.k));
        if newest_ok {
            if let Some(a) = self.action_for(t) {
                return self.send_action(a, tick, out);
            }
        }
        if let Some(p) = &self.pending {
            tracing::warn!(episode = p.episode, step = p.step, "tick {t} arrived while step {} still waits for a chunk", p.step);
        }
        let now = Instant::now();
        self.pending = Some(Pending { episode: e, step: t, tick: tick.clone(), asked: now });
        self.ask(now, out)
    }

    /// Sends `plan_request` for the pending tick at `now`.
    fn ask(&mut self, now: Instant, out: &mut Outputs) -> anyhow::Result<()> {
        let Some(p) = self.pending.as_mut() else { return Ok(()) };
        let mut meta = MetadataParameters::new();
        carry_ids(&p.tick, &mut meta);
        out.text("plan_request", &["plan"], &meta)?;
        p.asked = now;
        self.plans.requests += 1;
        Ok(())
    }

    /// The timer's check at `now`: a request open longer than `REASK_MS` is sent again.
    pub fn reask_overdue(&mut self, now: Instant, out: &mut Outputs) -> anyhow::Result<()> {
        let (Some(limit), Some(p)) = (self.reask_after, self.pending.as_ref()) else { return Ok(()) };
        let waited = now.saturating_duration_since(p.asked);
        if waited < limit {
            return Ok(());
        }
        tracing::warn!(
            episode = p.episode,
            step = p.step,
            waited_ms = waited.as_millis() as u64,
            "no chunk came for this plan request within REASK_MS; asking again"
        );
        self.plans.reasked += 1;
        self.plans.timed_out += 1;
        self.ask(now, out)
    }

    fn on_chunk(&mut self, t: &TensorMsg, params: &MetadataParameters, out: &mut Outputs) -> anyhow::Result<()> {
        let (Some(e), Some(t0)) = (get_int(params, "action_chunk", "episode")?, get_int(params, "action_chunk", "step")?) else {
            bail!("port 'action_chunk': missing metadata 'episode'/'step' (the observation step it was planned for)");
        };
        self.plans.chunks += 1;
        if self.episode != Some(e) {
            tracing::warn!(episode = e, "chunk for an episode that is not running; dropped");
            self.plans.dropped += 1;
            return Ok(());
        }
        if self.chunks.back().is_some_and(|c| c.t0 >= t0) {
            // Two answers to one request (the first came late, after a re-ask on the
            // timer) or an answer older than the newest plan: the newest plan stands.
            tracing::warn!(episode = e, step = t0, "chunk for a step already planned, or older than the newest chunk; dropped");
            self.plans.stale += 1;
            return Ok(());
        }
        let mut actions = t.values::<f32>()?.into_owned();
        if let Some(n) = &self.norm {
            n.unnormalize(&mut actions);
        }
        self.chunks.push_back(Chunk { t0, actions });
        while self.chunks.len() > self.k.div_ceil(self.replan.max(1)) + 1 {
            self.chunks.pop_front();
        }
        if let Some(p) = self.pending.take() {
            if p.episode == e && p.step >= t0 {
                if let Some(a) = self.action_for(p.step) {
                    self.plans.answered += 1;
                    return self.send_action(a, &p.tick, out);
                }
            }
            tracing::warn!(
                episode = p.episode,
                step = p.step,
                chunk_step = t0,
                "chunk does not cover the waiting step; asking again"
            );
            self.plans.reasked += 1;
            self.pending = Some(p);
            self.ask(Instant::now(), out)?;
        }
        Ok(())
    }
}

impl Operator for ChunkBroker {
    fn schema() -> NodeSchema {
        let (k, d) = (Dim::Sym("K".into()), Dim::Sym("D".into()));
        NodeSchema::new("chunk-broker", "executes action chunks at the control rate; re-plans every REPLAN_STEPS")
            .param("K", Some("CHUNK"), Some(10))
            .param("D", Some("ACTION_DIM"), Some(4))
            .param("SD", Some("STATE_DIM"), Some(4))
            .input(
                "action_chunk",
                PortSpec::tensor(DType::Float32, &[k, d.clone()]).describe("normalised chunk, metadata episode/step"),
            )
            .input(
                "state",
                PortSpec::tensor(DType::Float32, &[Dim::Sym("SD".into())]).describe("one observation = one control tick"),
            )
            .input("episode", PortSpec::text().optional().describe("sim episode events (reset clears the chunks)"))
            .input(
                "tick",
                PortSpec::timer().optional().describe("dora/timer/millis/N: checks for plan requests open longer than REASK_MS"),
            )
            .output("action", PortSpec::tensor(DType::Float32, &[d]))
            .output("plan_request", PortSpec::text().describe("ask the policy for a chunk at this episode/step"))
            .output("fault", PortSpec::text().describe("the policy is gone (its chunk input closed): hold the robot"))
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let (k, d) = (b["K"], b["D"]);
        let replan: usize = env_parse(env, "REPLAN_STEPS", 5, "a positive integer")?;
        if replan == 0 || replan > k {
            bail!("env REPLAN_STEPS = {replan}: expected 1..={k} (the chunk length CHUNK)");
        }
        let ensemble: f32 = env_parse(env, "ENSEMBLE", 0.0, "a number >= 0 (0 = off)")?;
        if !(ensemble.is_finite() && ensemble >= 0.0) {
            bail!("env ENSEMBLE = {ensemble}: expected a number >= 0 (0 = off)");
        }
        let reask: u64 = env_parse(env, "REASK_MS", 0, "milliseconds (0 = never ask again on a timer)")?;
        let low: f32 = env_parse(env, "ACTION_LOW", -1.0, "a number")?;
        let high: f32 = env_parse(env, "ACTION_HIGH", 1.0, "a number")?;
        if !(low.is_finite() && high.is_finite() && low < high) {
            bail!("env ACTION_LOW/ACTION_HIGH = {low}/{high}: expected finite numbers with low < high");
        }
        let mode = match env("NORM").unwrap_or_default().as_str() {
            "" | "identity" => NormMode::Identity,
            "mean_std" => NormMode::MeanStd,
            "quantile" => NormMode::Quantile,
            other => bail!("env NORM = {other:?}: expected mean_std, quantile or identity"),
        };
        let norm = match (mode, env("STATS").filter(|s| !s.is_empty())) {
            (NormMode::Identity, _) => None,
            (_, None) => bail!("env STATS: NORM={mode:?} needs the dataset dir or stats.json to un-normalise with"),
            (m, Some(path)) => {
                let feature = env("ACTION_FEATURE").unwrap_or_else(|| "action".into());
                let s = load_stats(&path, &feature)?;
                let n = Normalizer::from_stats(&feature, &s, m)?;
                if n.dim() != d {
                    bail!("STATS={path}: '{feature}' has {} dims, ACTION_DIM is {d}", n.dim());
                }
                Some(n)
            }
        };
        Ok(Self {
            k,
            d,
            replan,
            ensemble,
            norm,
            low,
            high,
            episode: None,
            chunks: VecDeque::new(),
            pending: None,
            reask_after: (reask > 0).then(|| Duration::from_millis(reask)),
            last_safe: vec![0.0; d],
            sent: 0,
            held: 0,
            plans: PlanCounts::default(),
            policy_lost: false,
            done: false,
        })
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        let p = input.params;
        match (input.port, &input.payload) {
            ("state", Payload::Tensor(_)) => {
                let (Some(e), Some(t)) = (get_int(p, "state", "episode")?, get_int(p, "state", "step")?) else {
                    bail!("port 'state': missing metadata 'episode'/'step' (each observation is a control tick)");
                };
                self.on_tick(e, t, p, out)
            }
            ("action_chunk", Payload::Tensor(t)) => self.on_chunk(t, p, out),
            ("tick", _) => self.reask_overdue(Instant::now(), out),
            ("episode", Payload::Text(_)) => {
                if get_str(p, "episode", "event")? == Some("end_of_run") {
                    self.done = true;
                }
                if get_str(p, "episode", "event")? == Some("reset") {
                    self.chunks.clear();
                    self.pending = None;
                    self.episode = get_int(p, "episode", "episode")?;
                    self.last_safe = vec![0.0; self.d];
                }
                Ok(())
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }

    fn on_input_closed(&mut self, port: &str, out: &mut Outputs) -> anyhow::Result<()> {
        if port == "state" {
            self.done = true;
        }
        if port == "action_chunk" && !self.done {
            // The policy is gone (crashed or stopped): no more chunks will come.
            // Tell the safety stage at once instead of letting its watchdog find out.
            tracing::error!("the policy's action_chunk input closed: sending fault, no further actions");
            self.policy_lost = true;
            self.chunks.clear();
            self.pending = None;
            out.text("fault", &["policy lost: action_chunk closed"], &MetadataParameters::new())?;
        }
        Ok(())
    }

    fn on_stop(&mut self, _out: &mut Outputs) -> anyhow::Result<()> {
        let p = self.plans;
        // Every request is answered by a chunk or re-asked; one may be open when the run stops.
        let open = p.requests - p.answered - p.reasked;
        tracing::info!(
            plan_requests = p.requests,
            chunks = p.chunks,
            answered = p.answered,
            reasked = p.reasked,
            timed_out = p.timed_out,
            dropped = p.dropped,
            stale = p.stale,
            open,
            actions_sent = self.sent,
            held = self.held,
            "broker summary"
        );
        Ok(())
    }

    fn finished(&self) -> bool {
        self.done
    }
}

#[cfg(test)]
mod tests;
