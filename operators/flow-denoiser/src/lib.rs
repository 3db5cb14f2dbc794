//! `flow-denoiser`: the action expert at inference (paper Eq.
//! action_velocity_prediction; appendix "Inference visibility and caching").
//!
//! Each `prefix` message (per-layer K/V of the VLM prefix + the normalised
//! state, see `vlm_prefix::decode_prefix`) yields one action chunk
//! `A_t` [K, D]: starting from `x_1 = eps`, `denoise_steps` Euler steps
//! `x <- x - v(x, rho) / n` from rho = 1 to 0, every step reading the same
//! cache (only the action tokens are recomputed). The noise is drawn from a
//! generator seeded by (`NOISE_SEED`, episode, step), so a replayed episode
//! gives the same chunks whatever the message timing. The chunk is sent
//! normalised; the chunk broker un-normalises and clips it. `NOISE_SCALE`
//! (default 1) multiplies the Gaussian source before integration: a sampling
//! temperature, 0 integrating the flow from its source mean (deterministic).
//!
//! Prototype-biased flow (paper Eq. prototype_source_distribution): with
//! `PRIOR=bias` the node pairs each prefix with the `action-prior`'s `prior`
//! for the same episode/step (either may come first) and starts from
//! `x_1 = eps + LAMBDA_P * P_a`, `P_a` normalised with the checkpoint's
//! statistics. The `action-prior` answers every plan request (a zero prior
//! when its retrieval fails); a prefix whose prior has not come when the
//! next prefix arrives is denoised from plain noise (logged).
//!
//! Prior as a condition (Tab. ablation_action_prior, "Prior as Condition
//! Only"): with `PRIOR=condition` and a checkpoint trained with
//! `stage2.prior_use: condition` (`model.prior_condition`), the prior is
//! paired the same way but enters the action expert as an input at every
//! Euler step, and the source stays `x_1 = eps`; a plan whose prior is late
//! reads the zero prior (what the `action-prior` sends when retrieval
//! fails). Such a checkpoint is refused with any other `PRIOR`. A prior node
//! that dies leaves the plan waiting: the broker sends no action, and on a
//! robot the safety envelope's watchdog holds the arm.
//!
//! World Expert (UniMPA checkpoints): with `WORLD=input` the world tokens'
//! K/V come from the `world-expert` node (one message per plan, paired like
//! the prior) and are appended to the prefix cache; with `WORLD=local`
//! (default) this node runs the World Expert itself once per plan. Either
//! way the Euler steps read prefix + world K/V and only recompute the
//! action tokens.

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use std::collections::BTreeMap;
use unimpa_datasets::{NormMode, Normalizer};
use unimpa_model::run::{load_run, LoadedRun};
use unimpa_model::KvCache;
use unimpa_model::Rng;
use unimpa_msg::meta::{carry_ids, episode_step, get_str};
use unimpa_msg::node::{env_parse, env_path};
use unimpa_msg::{Bindings, DType, Dim, Input, MetadataParameters, NodeSchema, Operator, Outputs, Payload, PortSpec, TensorMsg};

/// What has arrived for one plan (episode, step): the decoded prefix, the
/// World Expert's K/V (`WORLD=input`) and the prior (`PRIOR=bias`).
#[derive(Default)]
struct Plan {
    prefix: Option<(KvCache, Tensor, MetadataParameters)>,
    world: Option<KvCache>,
    prior: Option<Vec<f32>>,
}

/// Plans kept waiting for their parts at most (older ones are dropped).
const MAX_PLANS: usize = 8;

pub struct FlowDenoiser {
    run: LoadedRun,
    /// The action expert's weights packed once for the cached sampler (the loaded weights do not
    /// change while the node runs); None where the sampler takes the candle-op path.
    layout: Option<unimpa_model::denoise_plan::ExpertLayout>,
    seed: u64,
    /// `NOISE_SCALE`: the source is `noise_scale * eps` (1 = as trained).
    noise_scale: f32,
    pub chunks: usize,
    /// Chunks that used a prior (a prototype-biased source or, with
    /// `PRIOR=condition`, the prior as the action expert's condition).
    pub biased: usize,
    /// Chunks that read world K/V from the `world-expert` node.
    pub world_from_input: usize,
    /// Priors that arrived while none is in use (`PRIOR=off`, or a run trained without
    /// one, in a graph that still runs the action-prior node): ignored, logged once.
    pub priors_ignored: usize,
    dev: Device,
    /// `Some(lambda_p)` with `PRIOR=bias`.
    lambda_p: Option<f32>,
    /// `PRIOR=condition`: the prior is an input of the action expert.
    prior_condition: bool,
    action_norm: Option<Normalizer>,
    /// `WORLD=input`: world K/V come from the `world-expert` node instead of being computed here.
    world_input: bool,
    plans: BTreeMap<(i64, i64), Plan>,
    /// The newest plan whose prefix has arrived; parts for older plans are late.
    newest: Option<(i64, i64)>,
}

impl FlowDenoiser {
    pub fn new(checkpoint: &std::path::Path, seed: u64) -> anyhow::Result<Self> {
        let dev = Device::Cpu;
        let run = load_run(checkpoint, &dev)?;
        tracing::info!(checkpoint = %checkpoint.display(), preset = %run.cfg.model.preset, step = run.step, "flow-denoiser loaded");
        let layout = unimpa_model::denoise_plan::ExpertLayout::new(&run.policy)?;
        Ok(Self {
            run,
            layout,
            seed,
            noise_scale: 1.0,
            chunks: 0,
            biased: 0,
            world_from_input: 0,
            priors_ignored: 0,
            dev,
            lambda_p: None,
            prior_condition: false,
            action_norm: None,
            world_input: false,
            plans: BTreeMap::new(),
            newest: None,
        })
    }

    /// Turns on prototype-biased flow with strength `lambda_p`; priors arrive
    /// in raw units and are normalised with the checkpoint's `stats.json`. A run
    /// trained without a prior (`stage2.prior: null`) is deployed as it was trained:
    /// the source stays plain Gaussian, with one warning.
    pub fn with_prior(mut self, lambda_p: f32) -> anyhow::Result<Self> {
        if self.run.policy.reads_prior() {
            bail!(
                "env PRIOR = bias: this checkpoint reads the prior as a condition (model.prior_condition); use PRIOR=condition"
            );
        }
        if self.run.cfg.stage2.as_ref().is_some_and(|s2| s2.prior.is_none()) {
            tracing::warn!(
                "env PRIOR = bias, but this checkpoint was trained without an action prior (its stage2.prior is null): \
                 the flow source stays plain Gaussian, as in training, and arriving priors are ignored"
            );
            return Ok(self);
        }
        self.load_action_norm()?;
        self.lambda_p = Some(lambda_p);
        Ok(self)
    }

    /// The prior as the action expert's condition (a checkpoint trained with
    /// `stage2.prior_use: condition`); the flow source stays plain Gaussian.
    pub fn with_prior_condition(mut self) -> anyhow::Result<Self> {
        if !self.run.policy.reads_prior() {
            bail!(
                "env PRIOR = condition: this checkpoint has no prior input (train it with model.prior_condition: true and stage2.prior_use: condition)"
            );
        }
        self.load_action_norm()?;
        self.prior_condition = true;
        Ok(self)
    }

    fn uses_prior(&self) -> bool {
        self.lambda_p.is_some() || self.prior_condition
    }

    /// The checkpoint's action statistics: priors arrive in raw units.
    fn load_action_norm(&mut self) -> anyhow::Result<()> {
        let path = self.run.dir.join(unimpa_model::run::files::STATS);
        let stats = unimpa_datasets::reader::read_stats_json(&path)?;
        let feature = &self.run.cfg.data.action;
        let s = stats.get(feature).with_context(|| format!("{}: no stats for '{feature}'", path.display()))?;
        let mode = if self.run.cfg.data.norm == "quantile" { NormMode::Quantile } else { NormMode::MeanStd };
        self.action_norm = Some(Normalizer::from_stats(feature, s, mode)?);
        Ok(())
    }

    /// World K/V from the `world-expert` node's `world` port (a UniMPA checkpoint only).
    pub fn with_world_input(mut self) -> anyhow::Result<Self> {
        if !self.run.policy.has_world() {
            bail!("env WORLD = input: preset {} has no World Expert (use WORLD=local or drop it)", self.run.cfg.model.preset);
        }
        self.world_input = true;
        Ok(self)
    }

    /// The chunk for one prefix: [K, D] normalised actions (World Expert run here).
    pub fn denoise(&self, prefix: &unimpa_msg::bundle::Bundle, episode: i64, step: i64) -> anyhow::Result<Vec<f32>> {
        let (cache, state) = vlm_prefix::decode_prefix(prefix, &self.run.cfg.model, &self.dev)?;
        let (_, cache) = self.run.policy.world_step(&cache)?;
        self.denoise_from(&cache, &state, episode, step, None)
    }

    /// Euler integration from `x_1 = eps (+ lambda_p P_a)` reading `cache`
    /// (prefix, plus world K/V for UniMPA) every step; `prior` normalised `[K * D]`,
    /// read as the action expert's condition with `PRIOR=condition`.
    fn denoise_from(
        &self,
        cache: &KvCache,
        state: &Tensor,
        episode: i64,
        step: i64,
        prior: Option<&[f32]>,
    ) -> anyhow::Result<Vec<f32>> {
        let m = &self.run.cfg.model;
        let mut rng = Rng::derive(self.seed, episode as u64, step as u64);
        let mut x1 = rng.normals(m.chunk * m.action_dim);
        if self.noise_scale != 1.0 {
            x1.iter_mut().for_each(|x| *x *= self.noise_scale);
        }
        if let (Some(p), Some(l)) = (prior, self.lambda_p) {
            x1.iter_mut().zip(p).for_each(|(x, p)| *x += l * p);
        }
        let noise = Tensor::from_vec(x1, (1, m.chunk, m.action_dim), &self.dev)?;
        let cond = match (prior, self.prior_condition) {
            (Some(p), true) => Some(Tensor::from_slice(p, (1, m.chunk, m.action_dim), &self.dev)?),
            _ => None,
        };
        let a = self.run.policy.sample_with_layout(self.layout.as_ref(), cache, state, cond.as_ref(), &noise)?;
        let v = a.flatten_all()?.to_vec1::<f32>()?;
        if v.iter().any(|x| !x.is_finite()) {
            bail!("denoised chunk for episode {episode} step {step} is not finite; not sent");
        }
        Ok(v)
    }

    fn complete(&self, p: &Plan) -> bool {
        p.prefix.is_some() && (!self.world_input || p.world.is_some()) && (!self.uses_prior() || p.prior.is_some())
    }

    /// Denoises one plan; a missing prior means plain noise, missing world K/V are computed here.
    fn emit(&mut self, key: (i64, i64), plan: Plan, out: &mut Outputs) -> anyhow::Result<()> {
        let Some((prefix, state, meta)) = plan.prefix else { return Ok(()) };
        let (e, t) = key;
        let mut prior = plan.prior;
        if self.lambda_p.is_some() && prior.is_none() {
            tracing::warn!(episode = e, step = t, "no prior came for this plan before the next one; denoising from plain noise");
        }
        if self.prior_condition && prior.is_none() {
            tracing::warn!(
                episode = e,
                step = t,
                "no prior came for this plan before the next one; conditioning on the zero prior"
            );
            prior = Some(self.zero_prior()?);
        }
        let cache = match (&plan.world, self.world_input) {
            (Some(w), _) => {
                self.world_from_input += 1;
                world_expert::attach_world(&prefix, w)?
            }
            (None, input) => {
                if input {
                    tracing::warn!(episode = e, step = t, "no world K/V came for this plan; running the World Expert here");
                }
                // UniMPA: the World Expert runs once per plan on the prefix cache
                // and its K/V join the cache every Euler step reads (baseline: unchanged).
                self.run.policy.world_step(&prefix)?.1
            }
        };
        let v = self.denoise_from(&cache, &state, e, t, prior.as_deref())?;
        let m = &self.run.cfg.model;
        out.tensor("action_chunk", &TensorMsg::from_vec(&[m.chunk, m.action_dim], v)?, &meta)?;
        self.chunks += 1;
        self.biased += usize::from(prior.is_some());
        Ok(())
    }

    /// A prior in raw action units, normalised with the checkpoint's statistics.
    fn normalise_prior(&self, mut v: Vec<f32>) -> anyhow::Result<Vec<f32>> {
        let norm = self.action_norm.as_ref().context("no action statistics loaded")?;
        for row in v.chunks_exact_mut(norm.dim()) {
            norm.normalize(row);
        }
        Ok(v)
    }

    /// The normalised zero prior (raw zeros, the `action-prior`'s answer when retrieval fails).
    fn zero_prior(&self) -> anyhow::Result<Vec<f32>> {
        let m = &self.run.cfg.model;
        self.normalise_prior(vec![0f32; m.chunk * m.action_dim])
    }

    /// Stores a world/prior part for `key`, refusing parts of plans already denoised.
    fn part(&mut self, port: &str, key: (i64, i64)) -> anyhow::Result<&mut Plan> {
        if self.newest.is_some_and(|n| key < n) {
            bail!("port '{port}': episode {} step {} is older than the newest plan; dropped as late", key.0, key.1);
        }
        while self.plans.len() >= MAX_PLANS && !self.plans.contains_key(&key) {
            self.plans.pop_first();
        }
        Ok(self.plans.entry(key).or_default())
    }

    fn try_complete(&mut self, key: (i64, i64), out: &mut Outputs) -> anyhow::Result<()> {
        if self.plans.get(&key).is_some_and(|p| self.complete(p)) {
            let plan = self.plans.remove(&key).context("plan")?;
            self.emit(key, plan, out)?;
        }
        Ok(())
    }
}

fn ids(p: &MetadataParameters, port: &str) -> anyhow::Result<(i64, i64)> {
    Ok(episode_step(p, port)?)
}

impl Operator for FlowDenoiser {
    fn schema() -> NodeSchema {
        NodeSchema::new("flow-denoiser", "prefix K/V + state -> action chunk by Euler integration of the flow")
            .param("K", Some("CHUNK"), Some(10))
            .param("D", Some("ACTION_DIM"), Some(4))
            .input("prefix", PortSpec::tensor(DType::Bundle, &[]).describe("vlm-prefix output (k.{l}, v.{l}, valid, state)"))
            .input(
                "world",
                PortSpec::tensor(DType::Bundle, &[])
                    .optional()
                    .describe("world-expert output (z_tr, k.{l}, v.{l}); used with env WORLD=input"),
            )
            .input(
                "prior",
                PortSpec::tensor(DType::Float32, &[Dim::Sym("K".into()), Dim::Sym("D".into())])
                    .optional()
                    .describe("action-prior's P_a (raw units, metadata episode/step); used with env PRIOR=bias or condition"),
            )
            .output(
                "action_chunk",
                PortSpec::tensor(DType::Float32, &[Dim::Sym("K".into()), Dim::Sym("D".into())])
                    .describe("normalised chunk, metadata episode/step"),
            )
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let ckpt = env_path(env, "CHECKPOINT", "a run directory from `unimpa train` (config.yml + checkpoint/)")?;
        let seed: u64 = env_parse(env, "NOISE_SEED", 0, "a non-negative integer")?;
        let mut me = Self::new(&ckpt, seed)?;
        let scale: f32 = env_parse(env, "NOISE_SCALE", 1.0, "a number in [0, 4]")?;
        if !(scale.is_finite() && (0.0..=4.0).contains(&scale)) {
            bail!("env NOISE_SCALE = {scale}: expected a number in [0, 4] (1 = the trained source, 0 = deterministic)");
        }
        me.noise_scale = scale;
        match env("PRIOR").unwrap_or_default().as_str() {
            "" | "off" => {}
            "bias" => {
                let l: f32 = env_parse(env, "LAMBDA_P", 1.0, "a number >= 0")?;
                if !(l.is_finite() && l >= 0.0) {
                    bail!("env LAMBDA_P = {l}: expected a number >= 0");
                }
                me = me.with_prior(l)?;
            }
            "condition" => me = me.with_prior_condition()?,
            other => bail!("env PRIOR = {other:?}: expected off, bias or condition"),
        }
        if me.run.policy.reads_prior() && !me.prior_condition {
            bail!("env PRIOR = off: this checkpoint reads the prior as a condition (model.prior_condition); use PRIOR=condition with an action-prior node");
        }
        match env("WORLD").unwrap_or_default().as_str() {
            "" | "local" => {}
            "input" => me = me.with_world_input()?,
            other => bail!("env WORLD = {other:?}: expected local (World Expert run in this node) or input (from world-expert)"),
        }
        let m = &me.run.cfg.model;
        if (b["K"], b["D"]) != (m.chunk, m.action_dim) {
            bail!(
                "env CHUNK/ACTION_DIM = {}/{}: the checkpoint's model has chunk {} and action_dim {}",
                b["K"],
                b["D"],
                m.chunk,
                m.action_dim
            );
        }
        Ok(me)
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        let p = input.params;
        match (input.port, &input.payload) {
            ("prefix", Payload::Bundle(b)) => {
                let key = ids(p, "prefix")?;
                let (cache, state) = vlm_prefix::decode_prefix(b, &self.run.cfg.model, &self.dev)?;
                let mut meta = MetadataParameters::new();
                carry_ids(p, &mut meta);
                // Plans older than this one will not get their missing parts: denoise them now.
                let stale: Vec<_> = self.plans.range(..key).map(|(k, _)| *k).collect();
                for k in stale {
                    if let Some(plan) = self.plans.remove(&k) {
                        self.emit(k, plan, out)?;
                    }
                }
                self.newest = Some(self.newest.map_or(key, |n| n.max(key)));
                self.part("prefix", key)?.prefix = Some((cache, state, meta));
                self.try_complete(key, out)
            }
            ("world", Payload::Bundle(b)) => {
                let key = ids(p, "world")?;
                if !self.world_input {
                    bail!("port 'world': world K/V arrived but env WORLD is not 'input'; dropped");
                }
                let w = world_expert::decode_world(b, &self.run.cfg.model, &self.dev)?;
                self.part("world", key)?.world = Some(w.kv);
                self.try_complete(key, out)
            }
            ("prior", Payload::Tensor(tm)) => {
                let key = ids(p, "prior")?;
                if !self.uses_prior() {
                    // Configured, not malformed: the graph's choice, so one warning, not one error per plan.
                    self.priors_ignored += 1;
                    if self.priors_ignored == 1 {
                        tracing::warn!(
                            "port 'prior': this node uses no action prior (env PRIOR=off, or a checkpoint trained without \
                             one), so the priors arriving here are ignored (logged once)"
                        );
                    }
                    return Ok(());
                }
                match (get_str(p, "prior", "variant")?, self.prior_condition) {
                    (Some("condition-only"), false) => bail!(
                        "port 'prior': variant condition-only needs PRIOR=condition and a checkpoint that reads P_a as a condition (stage2.prior_use: condition); this one biases the source — prior dropped"
                    ),
                    (Some(v), true) if v != "condition-only" => bail!(
                        "port 'prior': variant {v} biases the source, but this checkpoint reads P_a as a condition (PRIOR=condition): set the action-prior's VARIANT to condition-only — prior dropped"
                    ),
                    _ => {}
                }
                let v = tm.values::<f32>()?.into_owned();
                if v.iter().any(|x| !x.is_finite()) {
                    bail!("port 'prior': non-finite values for episode {} step {}; dropped", key.0, key.1);
                }
                let v = self.normalise_prior(v)?;
                self.part("prior", key)?.prior = Some(v);
                self.try_complete(key, out)
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float32Array, UInt8Array};
    use std::sync::Arc;
    use unimpa_model::run::{init_run, tiny_train_config, unit_stats_json};
    use unimpa_msg::bundle::{Bundle, BundleBuilder};
    use unimpa_msg::meta::get_int;
    use unimpa_msg::node::Outgoing;
    use unimpa_msg::{Dispatcher, Parameter};

    fn setup() -> (tempfile::TempDir, Dispatcher<FlowDenoiser>) {
        let d = tempfile::tempdir().unwrap();
        init_run(d.path(), &tiny_train_config(), 3, &unit_stats_json(&[("observation.state", 4), ("action", 4)])).unwrap();
        let path = d.path().to_string_lossy().to_string();
        let env = move |k: &str| match k {
            "CHECKPOINT" => Some(path.clone()),
            "CHUNK" => Some("4".into()),
            _ => None,
        };
        let disp = Dispatcher::<FlowDenoiser>::new(&env).unwrap();
        (d, disp)
    }

    fn prefix_bytes(op: &FlowDenoiser, state: [f32; 4]) -> (Vec<u8>, MetadataParameters) {
        let m = &op.run.cfg.model;
        let s = m.vision.image_size;
        let t = unimpa_model::tokenizer::WordHashTokenizer::new(m.text_vocab(), m.max_text_tokens).encode("reach the goal");
        let obs = unimpa_model::Observation {
            images: Tensor::from_vec(Rng::new(5).normals(2 * 3 * s * s), (1, 2, 3, s, s), &Device::Cpu).unwrap(),
            text: t.ids,
            text_valid: t.valid,
            state: Tensor::from_slice(&state, (1, 4), &Device::Cpu).unwrap(),
            prior: None,
            privileged: None,
        };
        let cache = op.run.policy.prefix_cache(&obs).unwrap();
        let (mut store, mut valid) = (Vec::new(), Vec::new());
        let b = vlm_prefix::encode_prefix(&cache, &state, &mut store, &mut valid).unwrap();
        let mut buf = vec![0u8; b.byte_len()];
        b.write_into(&mut buf);
        let mut p = b.params();
        p.insert("episode".into(), Parameter::Integer(2));
        p.insert("step".into(), Parameter::Integer(7));
        (buf, p)
    }

    #[test]
    fn one_chunk_per_prefix_deterministic_per_step() {
        let (_d, mut disp) = setup();
        let (buf, p) = prefix_bytes(&disp.op, [0.1, 0.2, -0.3, 0.0]);
        let out = disp.handle("prefix", Arc::new(UInt8Array::from(buf.clone())), &p);
        assert_eq!(out.len(), 1);
        let (port, Outgoing::Array(meta, arr)) = &out[0] else { panic!("expected an array") };
        assert_eq!(port, "action_chunk");
        assert_eq!(get_int(meta, "action_chunk", "step").unwrap(), Some(7));
        let a = arr.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec();
        assert_eq!(a.len(), 16);
        assert!(a.iter().all(|v| v.is_finite()));
        // Same episode/step -> same noise -> same chunk; another state -> another chunk.
        let again = disp.handle("prefix", Arc::new(UInt8Array::from(buf)), &p);
        let (_, Outgoing::Array(_, arr2)) = &again[0] else { panic!() };
        assert_eq!(arr2.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec(), a);
        let (buf3, p3) = prefix_bytes(&disp.op, [0.9, -0.9, 0.5, 0.5]);
        let third = disp.handle("prefix", Arc::new(UInt8Array::from(buf3)), &p3);
        let (_, Outgoing::Array(_, arr3)) = &third[0] else { panic!() };
        assert_ne!(arr3.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec(), a);
    }

    #[test]
    fn malformed_prefixes_are_dropped_and_the_node_goes_on() {
        let (_d, mut disp) = setup();
        // A bundle without the K/V entries.
        let vals = [0f32; 4];
        let mut b = BundleBuilder::new();
        b.push("state", &[4], &vals).unwrap();
        let mut buf = vec![0u8; b.byte_len()];
        b.write_into(&mut buf);
        let mut p = b.params();
        p.insert("episode".into(), Parameter::Integer(0));
        p.insert("step".into(), Parameter::Integer(0));
        assert!(Bundle::decode("prefix", Arc::new(UInt8Array::from(buf.clone())), &p).is_ok());
        assert!(disp.handle("prefix", Arc::new(UInt8Array::from(buf)), &p).is_empty());
        assert_eq!(disp.counters.failed.values().sum::<u64>() + disp.counters.rejected.values().sum::<u64>(), 1);
        // Missing step metadata.
        let (good, mut p2) = prefix_bytes(&disp.op, [0.0; 4]);
        p2.remove("step");
        assert!(disp.handle("prefix", Arc::new(UInt8Array::from(good.clone())), &p2).is_empty());
        // And a good one still works afterwards.
        let (good, p3) = prefix_bytes(&disp.op, [0.0; 4]);
        assert_eq!(disp.handle("prefix", Arc::new(UInt8Array::from(good)), &p3).len(), 1);
        assert_eq!(disp.op.chunks, 1);
    }

    /// `NOISE_SCALE` scales the source: 0 makes the chunk independent of the per-step noise,
    /// 1 is the default, a scale of 0.5 lands between, and a value out of range is refused.
    #[test]
    fn noise_scale_is_a_sampling_temperature() {
        let (d, disp) = setup();
        let (buf, p) = prefix_bytes(&disp.op, [0.1, 0.2, -0.3, 0.0]);
        let b = Bundle::decode("prefix", Arc::new(UInt8Array::from(buf)), &p).unwrap();
        let chunk = |scale: &str, e: i64, t: i64| {
            let disp = Dispatcher::<FlowDenoiser>::new(&env_with(d.path(), "NOISE_SCALE", scale)).unwrap();
            disp.op.denoise(&b, e, t).unwrap()
        };
        let default = disp.op.denoise(&b, 2, 7).unwrap();
        assert_eq!(chunk("1", 2, 7), default);
        let (z1, z2) = (chunk("0", 2, 7), chunk("0", 5, 11));
        assert_eq!(z1, z2, "with NOISE_SCALE=0 the step's noise must not matter");
        assert_ne!(z1, default);
        // Another step's noise moves the default chunk, and half the scale moves it less.
        let dist = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f32>().sqrt();
        let (full, half) = (dist(&default, &z1), dist(&chunk("0.5", 2, 7), &z1));
        assert!(full > 0.0 && half > 0.0 && half < full, "distance to the deterministic chunk: half {half}, full {full}");
        for bad in ["-0.1", "5", "NaN", "x"] {
            let err = Dispatcher::<FlowDenoiser>::new(&env_with(d.path(), "NOISE_SCALE", bad)).err().unwrap().to_string();
            assert!(err.contains("NOISE_SCALE"), "{err}");
        }
    }

    fn setup_prior() -> (tempfile::TempDir, Dispatcher<FlowDenoiser>) {
        let d = tempfile::tempdir().unwrap();
        init_run(d.path(), &tiny_train_config(), 3, &unit_stats_json(&[("observation.state", 4), ("action", 4)])).unwrap();
        let path = d.path().to_string_lossy().to_string();
        let env = move |k: &str| match k {
            "CHECKPOINT" => Some(path.clone()),
            "CHUNK" => Some("4".into()),
            "PRIOR" => Some("bias".into()),
            "LAMBDA_P" => Some("0.5".into()),
            _ => None,
        };
        let disp = Dispatcher::<FlowDenoiser>::new(&env).unwrap();
        (d, disp)
    }

    fn chunk_of(out: &[(String, Outgoing)]) -> Vec<f32> {
        let (port, Outgoing::Array(_, arr)) = &out[0] else { panic!("expected an array") };
        assert_eq!(port, "action_chunk");
        arr.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec()
    }

    #[test]
    fn biased_flow_pairs_prefix_and_prior_in_either_order() {
        let (_d, mut disp) = setup_prior();
        let (buf, p) = prefix_bytes(&disp.op, [0.1, 0.2, -0.3, 0.0]);
        let prior: Vec<f32> = (0..16).map(|i| (i as f32 - 8.0) * 0.2).collect();
        let prior_arr = || Arc::new(Float32Array::from(prior.clone())) as arrow::array::ArrayRef;
        let tensor_ids = |step: i64| {
            let mut m = TensorMsg::from_vec(&[4, 4], prior.clone()).unwrap().params();
            m.insert("episode".into(), Parameter::Integer(2));
            m.insert("step".into(), Parameter::Integer(step));
            m
        };
        let (p7, p8t) = (tensor_ids(7), tensor_ids(8));
        // Prefix first: it waits; the prior completes it.
        assert!(disp.handle("prefix", Arc::new(UInt8Array::from(buf.clone())), &p).is_empty());
        let a = chunk_of(&disp.handle("prior", prior_arr(), &p7));
        // Prior first: the same chunk.
        assert!(disp.handle("prior", prior_arr(), &p7).is_empty());
        let b = chunk_of(&disp.handle("prefix", Arc::new(UInt8Array::from(buf.clone())), &p));
        assert_eq!(a, b);
        assert_eq!((disp.op.chunks, disp.op.biased), (2, 2));
        // It is the Euler integration from eps + 0.5 * P_a (unit stats: P_a unchanged by normalisation).
        let m = disp.op.run.cfg.model.clone();
        let (cache, state) = vlm_prefix::decode_prefix(
            &Bundle::decode("prefix", Arc::new(UInt8Array::from(buf.clone())), &p).unwrap(),
            &m,
            &Device::Cpu,
        )
        .unwrap();
        let mut rng = Rng::derive(0, 2, 7);
        let x1: Vec<f32> = rng.normals(16).iter().zip(&prior).map(|(e, p)| e + 0.5 * p).collect();
        let want = disp.op.run.policy.sample(&cache, &state, &Tensor::from_vec(x1, (1, 4, 4), &Device::Cpu).unwrap()).unwrap();
        let want = want.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(want.iter().zip(&a).all(|(x, y)| (x - y).abs() < 1e-4), "{want:?} vs {a:?}");
        let plain =
            disp.op.denoise(&Bundle::decode("prefix", Arc::new(UInt8Array::from(buf.clone())), &p).unwrap(), 2, 7).unwrap();
        assert!(plain.iter().zip(&a).any(|(x, y)| (x - y).abs() > 1e-2), "the prior must move the chunk");
        // A plan whose prior never comes is denoised from plain noise when the next plan arrives.
        assert!(disp.handle("prefix", Arc::new(UInt8Array::from(buf.clone())), &p).is_empty());
        let mut p8 = p.clone();
        p8.insert("step".into(), Parameter::Integer(8));
        assert!(chunk_of(&disp.handle("prefix", Arc::new(UInt8Array::from(buf)), &p8)) == plain);
        // condition-only and NaN priors are dropped with an error; the node goes on.
        let mut pc = p8t.clone();
        pc.insert("variant".into(), Parameter::String("condition-only".into()));
        assert!(disp.handle("prior", prior_arr(), &pc).is_empty());
        let mut nan = prior.clone();
        nan[3] = f32::NAN;
        assert!(disp.handle("prior", Arc::new(Float32Array::from(nan)), &p8t).is_empty());
        assert_eq!(disp.counters.failed.values().sum::<u64>() + disp.counters.rejected.values().sum::<u64>(), 2);
        // The step-8 plan is still waiting; its valid prior completes it.
        assert_eq!(chunk_of(&disp.handle("prior", prior_arr(), &p8t)).len(), 16);
        assert_eq!((disp.op.chunks, disp.op.biased), (4, 3));
    }

    /// A run trained without an action prior (`stage2.prior: null`) is deployed as it was
    /// trained even in a graph that asks for PRIOR=bias: a prefix alone makes its chunk, from
    /// plain noise, and the priors that still arrive are ignored (not counted as bad input).
    #[test]
    fn a_run_trained_without_a_prior_ignores_prior_bias() {
        let d = tempfile::tempdir().unwrap();
        let mut cfg = tiny_train_config();
        cfg.model = unimpa_model::PolicyConfig::preset("unimpa-tiny").unwrap();
        cfg.stage2 = Some(serde_yaml::from_str("{prior: null, lambda_p: 0.0}").unwrap());
        init_run(d.path(), &cfg, 3, &unit_stats_json(&[("observation.state", 4), ("action", 4)])).unwrap();
        let mut disp = Dispatcher::<FlowDenoiser>::new(&env_with(d.path(), "PRIOR", "bias")).unwrap();
        assert!(!disp.op.uses_prior());
        let (buf, p) = prefix_bytes(&disp.op, [0.1, 0.2, -0.3, 0.0]);
        let a = chunk_of(&disp.handle("prefix", Arc::new(UInt8Array::from(buf.clone())), &p));
        let plain = disp.op.denoise(&Bundle::decode("prefix", Arc::new(UInt8Array::from(buf)), &p).unwrap(), 2, 7).unwrap();
        assert_eq!(a, plain);
        let mut m = TensorMsg::from_vec(&[4, 4], vec![0.5f32; 16]).unwrap().params();
        m.insert("episode".into(), Parameter::Integer(2));
        m.insert("step".into(), Parameter::Integer(8));
        assert!(disp.handle("prior", Arc::new(Float32Array::from(vec![0.5f32; 16])), &m).is_empty());
        assert_eq!(disp.counters.failed.values().sum::<u64>() + disp.counters.rejected.values().sum::<u64>(), 0);
        assert_eq!((disp.op.priors_ignored, disp.op.biased, disp.op.chunks), (1, 0, 1));
    }

    /// A UniMPA-tiny run trained with `stage2.prior_use: condition` (model.prior_condition).
    fn condition_run() -> tempfile::TempDir {
        let d = tempfile::tempdir().unwrap();
        let mut cfg = tiny_train_config();
        cfg.model = unimpa_model::PolicyConfig::preset("unimpa-tiny").unwrap();
        cfg.model.prior_condition = true;
        cfg.stage2 = Some(serde_yaml::from_str("{prior: priors.safetensors, prior_use: condition}").unwrap());
        init_run(d.path(), &cfg, 3, &unit_stats_json(&[("observation.state", 4), ("action", 4)])).unwrap();
        d
    }

    /// The env of a node on the run in `dir` (chunk 4) with one more key set.
    fn env_with(dir: &std::path::Path, key: &'static str, value: &str) -> impl Fn(&str) -> Option<String> {
        let (path, value) = (dir.to_string_lossy().to_string(), value.to_string());
        move |k: &str| match k {
            "CHECKPOINT" => Some(path.clone()),
            "CHUNK" => Some("4".into()),
            _ if k == key => Some(value.clone()),
            _ => None,
        }
    }

    #[test]
    fn condition_only_reads_the_prior_in_the_action_expert_from_a_plain_source() {
        let d = condition_run();
        // Such a checkpoint needs PRIOR=condition; a source-biasing checkpoint refuses it.
        for bad in ["off", "bias"] {
            let err = Dispatcher::<FlowDenoiser>::new(&env_with(d.path(), "PRIOR", bad)).err().unwrap().to_string();
            assert!(err.contains("PRIOR") && err.contains("condition"), "{bad}: {err}");
        }
        let (_d2, plain_disp) = setup();
        let err = Dispatcher::<FlowDenoiser>::new(&env_with(_d2.path(), "PRIOR", "condition")).err().unwrap().to_string();
        assert!(err.contains("no prior input"), "{err}");
        drop(plain_disp);

        let mut disp = Dispatcher::<FlowDenoiser>::new(&env_with(d.path(), "PRIOR", "condition")).unwrap();
        let (buf, p) = prefix_bytes(&disp.op, [0.1, 0.2, -0.3, 0.0]);
        let prefix = || Arc::new(UInt8Array::from(buf.clone())) as arrow::array::ArrayRef;
        let prior: Vec<f32> = (0..16).map(|i| (i as f32 - 8.0) * 0.2).collect();
        let prior_msg = |step: i64, variant: &str| {
            let mut m = TensorMsg::from_vec(&[4, 4], prior.clone()).unwrap().params();
            m.insert("episode".into(), Parameter::Integer(2));
            m.insert("step".into(), Parameter::Integer(step));
            m.insert("variant".into(), Parameter::String(variant.into()));
            m
        };
        let arr = |v: &[f32]| Arc::new(Float32Array::from(v.to_vec())) as arrow::array::ArrayRef;
        // A biased-flow prior is refused (its source would be wrong for this checkpoint).
        assert!(disp.handle("prior", arr(&prior), &prior_msg(7, "biased-flow")).is_empty());
        assert_eq!(disp.counters.failed.values().sum::<u64>() + disp.counters.rejected.values().sum::<u64>(), 1);
        assert!(disp.handle("prefix", prefix(), &p).is_empty(), "the plan waits for its prior");
        let a = chunk_of(&disp.handle("prior", arr(&prior), &prior_msg(7, "condition-only")));
        // The chunk is the Euler integration from plain eps with P_a as the condition.
        let (cache, state) =
            vlm_prefix::decode_prefix(&Bundle::decode("prefix", prefix(), &p).unwrap(), &disp.op.run.cfg.model, &Device::Cpu)
                .unwrap();
        let cache = disp.op.run.policy.world_step(&cache).unwrap().1;
        let eps = Tensor::from_vec(Rng::derive(0, 2, 7).normals(16), (1, 4, 4), &Device::Cpu).unwrap();
        let sample = |pr: &[f32]| {
            let pt = Tensor::from_slice(pr, (1, 4, 4), &Device::Cpu).unwrap();
            disp.op
                .run
                .policy
                .sample_with_prior(&cache, &state, Some(&pt), &eps)
                .unwrap()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
        };
        let want = sample(&prior);
        assert!(want.iter().zip(&a).all(|(x, y)| (x - y).abs() < 1e-5), "{want:?} vs {a:?}");
        // The condition matters: the zero prior gives another chunk, and it is what a
        // plan whose prior is late reads (unit stats: raw zeros stay zeros).
        let zero = sample(&[0.0; 16]);
        assert!(zero.iter().zip(&a).any(|(x, y)| (x - y).abs() > 1e-3), "the prior must move the chunk");
        let mut p8 = p.clone();
        p8.insert("step".into(), Parameter::Integer(8));
        let mut p9 = p.clone();
        p9.insert("step".into(), Parameter::Integer(9));
        assert!(disp.handle("prefix", prefix(), &p8).is_empty());
        let late = chunk_of(&disp.handle("prefix", prefix(), &p9));
        let eps8 = Tensor::from_vec(Rng::derive(0, 2, 8).normals(16), (1, 4, 4), &Device::Cpu).unwrap();
        let z = Tensor::zeros((1, 4, 4), candle_core::DType::F32, &Device::Cpu).unwrap();
        let want8 = disp.op.run.policy.sample_with_prior(&cache, &state, Some(&z), &eps8).unwrap();
        let want8 = want8.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(want8.iter().zip(&late).all(|(x, y)| (x - y).abs() < 1e-5), "{want8:?} vs {late:?}");
        assert_eq!((disp.op.chunks, disp.op.biased), (2, 2));
    }

    /// A bundle output as the array a receiving node gets.
    fn raw(out: &[(String, Outgoing)]) -> (MetadataParameters, arrow::array::ArrayRef) {
        match &out[0].1 {
            Outgoing::Raw(m, b) => (m.clone(), Arc::new(UInt8Array::from(b.clone()))),
            Outgoing::Array(m, a) => (m.clone(), a.clone()),
        }
    }

    #[test]
    fn world_kv_from_the_world_expert_node_give_the_in_process_chunk() {
        let d = tempfile::tempdir().unwrap();
        let mut cfg = tiny_train_config();
        cfg.model = unimpa_model::PolicyConfig::preset("unimpa-tiny").unwrap();
        init_run(d.path(), &cfg, 3, &unit_stats_json(&[("observation.state", 4), ("action", 4)])).unwrap();
        let mut local = Dispatcher::<FlowDenoiser>::new(&env_with(d.path(), "WORLD", "local")).unwrap();
        let mut input = Dispatcher::<FlowDenoiser>::new(&env_with(d.path(), "WORLD", "input")).unwrap();
        let path = d.path().to_string_lossy().to_string();
        let mut world =
            Dispatcher::<world_expert::WorldExpert>::new(&move |k: &str| (k == "CHECKPOINT").then(|| path.clone())).unwrap();
        let (buf, p) = prefix_bytes(&local.op, [0.1, 0.2, -0.3, 0.0]);
        let prefix = || Arc::new(UInt8Array::from(buf.clone())) as arrow::array::ArrayRef;
        let want = chunk_of(&local.handle("prefix", prefix(), &p));
        let w = world.handle("prefix", prefix(), &p);
        let (wmeta, warr) = &raw(&w);
        // Prefix first, then world; and world first, then prefix: the local chunk either way.
        assert!(input.handle("prefix", prefix(), &p).is_empty());
        let a = chunk_of(&input.handle("world", warr.clone(), wmeta));
        assert!(a.iter().zip(&want).all(|(x, y)| (x - y).abs() <= 1e-5), "{a:?} vs {want:?}");
        let mut p8 = p.clone();
        p8.insert("step".into(), Parameter::Integer(8));
        let w8 = world.handle("prefix", prefix(), &p8);
        let (wm8, wa8) = &raw(&w8);
        assert!(input.handle("world", wa8.clone(), wm8).is_empty());
        let b = chunk_of(&input.handle("prefix", prefix(), &p8));
        assert_eq!(b.len(), 16);
        assert_eq!(input.op.world_from_input, 2);
        // The world tokens matter: a chunk without them differs.
        let (cache, state) =
            vlm_prefix::decode_prefix(&Bundle::decode("prefix", prefix(), &p).unwrap(), &input.op.run.cfg.model, &Device::Cpu)
                .unwrap();
        let no_world = input.op.denoise_from(&cache, &state, 2, 7, None).unwrap();
        assert!(no_world.iter().zip(&want).any(|(x, y)| (x - y).abs() > 1e-4), "world K/V must change the chunk");
        // A plan whose world message is lost is completed here when the next plan arrives.
        let mut p9 = p.clone();
        p9.insert("step".into(), Parameter::Integer(9));
        let mut p10 = p.clone();
        p10.insert("step".into(), Parameter::Integer(10));
        assert!(input.handle("prefix", prefix(), &p9).is_empty());
        let c9 = chunk_of(&input.handle("prefix", prefix(), &p10));
        let (_, Outgoing::Array(_, l9)) = &local.handle("prefix", prefix(), &p9)[0] else { panic!() };
        assert_eq!(c9, l9.as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec());
        // A late world message (step 9 is done) and a world message to a WORLD=local node are dropped.
        let w9 = world.handle("prefix", prefix(), &p9);
        let (wm9, wa9) = &raw(&w9);
        assert!(input.handle("world", wa9.clone(), wm9).is_empty());
        assert!(local.handle("world", wa9.clone(), wm9).is_empty());
        assert_eq!(input.counters.failed.values().sum::<u64>() + input.counters.rejected.values().sum::<u64>(), 1);
        // WORLD=input on a baseline checkpoint is a config error naming the key.
        let d2 = tempfile::tempdir().unwrap();
        init_run(d2.path(), &tiny_train_config(), 3, &unit_stats_json(&[("observation.state", 4), ("action", 4)])).unwrap();
        let err = Dispatcher::<FlowDenoiser>::new(&env_with(d2.path(), "WORLD", "input")).err().unwrap().to_string();
        assert!(err.contains("WORLD"), "{err}");
    }
}
