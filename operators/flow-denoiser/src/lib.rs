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
//! normalised; the chunk broker un-normalises and clips it.
//!
//! Prototype-biased flow (paper Eq. prototype_source_distribution): with
//! `PRIOR=bias` the node pairs each prefix with the `action-prior`'s `prior`
//! for the same episode/step (either may come first) and starts from
//! `x_1 = eps + LAMBDA_P * P_a`, `P_a` normalised with the checkpoint's
//! statistics. The `action-prior` answers every plan request (a zero prior
//! when its retrieval fails); a prefix whose prior has not come when the
//! next prefix arrives is denoised from plain noise (logged). A prior node
//! that dies leaves the plan waiting: the broker then holds its last safe
//! action (the watchdog of the deployment issue turns that into a stop).

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use unimpa_datasets::{NormMode, Normalizer};
use unimpa_model::run::{load_run, LoadedRun};
use unimpa_model::KvCache;
use unimpa_model::Rng;
use unimpa_msg::meta::{carry_ids, get_int, get_str};
use unimpa_msg::node::{env_parse, env_path};
use unimpa_msg::{Bindings, DType, Dim, Input, MetadataParameters, NodeSchema, Operator, Outputs, Payload, PortSpec, TensorMsg};

/// A decoded prefix waiting for its prior.
struct Waiting {
    episode: i64,
    step: i64,
    cache: KvCache,
    state: Tensor,
    meta: MetadataParameters,
}

pub struct FlowDenoiser {
    run: LoadedRun,
    seed: u64,
    pub chunks: usize,
    /// Chunks that started from a prototype-biased source.
    pub biased: usize,
    dev: Device,
    /// `Some(lambda_p)` with `PRIOR=bias`.
    lambda_p: Option<f32>,
    action_norm: Option<Normalizer>,
    waiting: Option<Waiting>,
    /// Normalised priors by (episode, step), newest last.
    priors: Vec<((i64, i64), Vec<f32>)>,
}

impl FlowDenoiser {
    pub fn new(checkpoint: &std::path::Path, seed: u64) -> anyhow::Result<Self> {
        let dev = Device::Cpu;
        let run = load_run(checkpoint, &dev)?;
        tracing::info!(checkpoint = %checkpoint.display(), preset = %run.cfg.model.preset, step = run.step, "flow-denoiser loaded");
        Ok(Self { run, seed, chunks: 0, biased: 0, dev, lambda_p: None, action_norm: None, waiting: None, priors: Vec::new() })
    }

    /// Turns on prototype-biased flow with strength `lambda_p`; priors arrive
    /// in raw units and are normalised with the checkpoint's `stats.json`.
    pub fn with_prior(mut self, lambda_p: f32) -> anyhow::Result<Self> {
        let path = self.run.dir.join(unimpa_model::run::files::STATS);
        let stats = unimpa_datasets::reader::read_stats_json(&path)?;
        let feature = &self.run.cfg.data.action;
        let s = stats.get(feature).with_context(|| format!("{}: no stats for '{feature}'", path.display()))?;
        let mode = if self.run.cfg.data.norm == "quantile" { NormMode::Quantile } else { NormMode::MeanStd };
        self.action_norm = Some(Normalizer::from_stats(feature, s, mode)?);
        self.lambda_p = Some(lambda_p);
        Ok(self)
    }

    /// The chunk for one prefix: [K, D] normalised actions.
    pub fn denoise(&self, prefix: &unimpa_msg::bundle::Bundle, episode: i64, step: i64) -> anyhow::Result<Vec<f32>> {
        let (cache, state) = vlm_prefix::decode_prefix(prefix, &self.run.cfg.model, &self.dev)?;
        self.denoise_from(&cache, &state, episode, step, None)
    }

    /// Euler integration from `x_1 = eps (+ lambda_p P_a)`; `prior` normalised `[K * D]`.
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
        if let (Some(p), Some(l)) = (prior, self.lambda_p) {
            x1.iter_mut().zip(p).for_each(|(x, p)| *x += l * p);
        }
        let noise = Tensor::from_vec(x1, (1, m.chunk, m.action_dim), &self.dev)?;
        // UniMPA: the World Expert runs once per plan on the prefix cache and
        // its K/V join the cache every Euler step reads (baseline: unchanged).
        let (_, cache) = self.run.policy.world_step(cache)?;
        let a = self.run.policy.sample(&cache, state, &noise)?;
        let v = a.flatten_all()?.to_vec1::<f32>()?;
        if v.iter().any(|x| !x.is_finite()) {
            bail!("denoised chunk for episode {episode} step {step} is not finite; not sent");
        }
        Ok(v)
    }
}

impl FlowDenoiser {
    #[allow(clippy::too_many_arguments)]
    fn emit(
        &mut self,
        cache: &KvCache,
        state: &Tensor,
        e: i64,
        t: i64,
        prior: Option<&[f32]>,
        meta: &MetadataParameters,
        out: &mut Outputs,
    ) -> anyhow::Result<()> {
        let v = self.denoise_from(cache, state, e, t, prior)?;
        let m = &self.run.cfg.model;
        out.tensor("action_chunk", &TensorMsg::from_vec(&[m.chunk, m.action_dim], v)?, meta)?;
        self.chunks += 1;
        self.biased += usize::from(prior.is_some());
        Ok(())
    }
}

impl Operator for FlowDenoiser {
    fn schema() -> NodeSchema {
        NodeSchema::new("flow-denoiser", "prefix K/V + state -> action chunk by Euler integration of the flow")
            .param("K", Some("CHUNK"), Some(10))
            .param("D", Some("ACTION_DIM"), Some(4))
            .input("prefix", PortSpec::tensor(DType::Bundle, &[]).describe("vlm-prefix output (k.{l}, v.{l}, valid, state)"))
            .input(
                "prior",
                PortSpec::tensor(DType::Float32, &[Dim::Sym("K".into()), Dim::Sym("D".into())])
                    .optional()
                    .describe("action-prior's P_a (raw units, metadata episode/step); used with env PRIOR=bias"),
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
        match env("PRIOR").unwrap_or_default().as_str() {
            "" | "off" => {}
            "bias" => {
                let l: f32 = env_parse(env, "LAMBDA_P", 1.0, "a number >= 0")?;
                if !(l.is_finite() && l >= 0.0) {
                    bail!("env LAMBDA_P = {l}: expected a number >= 0");
                }
                me = me.with_prior(l)?;
            }
            other => bail!("env PRIOR = {other:?}: expected off or bias"),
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
                let (Some(e), Some(t)) = (get_int(p, "prefix", "episode")?, get_int(p, "prefix", "step")?) else {
                    bail!("port 'prefix': missing metadata 'episode'/'step'");
                };
                let (cache, state) = vlm_prefix::decode_prefix(b, &self.run.cfg.model, &self.dev)?;
                let mut meta = MetadataParameters::new();
                carry_ids(p, &mut meta);
                if self.lambda_p.is_none() {
                    return self.emit(&cache, &state, e, t, None, &meta, out);
                }
                if let Some(i) = self.priors.iter().position(|(k, _)| *k == (e, t)) {
                    let (_, prior) = self.priors.remove(i);
                    return self.emit(&cache, &state, e, t, Some(&prior), &meta, out);
                }
                if let Some(w) = self.waiting.take() {
                    tracing::warn!(
                        episode = w.episode,
                        step = w.step,
                        "no prior came for this plan before the next one; denoising from plain noise"
                    );
                    self.emit(&w.cache, &w.state, w.episode, w.step, None, &w.meta, out)?;
                }
                self.waiting = Some(Waiting { episode: e, step: t, cache, state, meta });
                Ok(())
            }
            ("prior", Payload::Tensor(tm)) => {
                let (Some(e), Some(t)) = (get_int(p, "prior", "episode")?, get_int(p, "prior", "step")?) else {
                    bail!("port 'prior': missing metadata 'episode'/'step'");
                };
                let (Some(norm), Some(_)) = (&self.action_norm, self.lambda_p) else {
                    bail!("port 'prior': a prior arrived but env PRIOR is not 'bias'; dropped");
                };
                if get_str(p, "prior", "variant")? == Some("condition-only") {
                    bail!("port 'prior': variant condition-only needs a policy that reads P_a as a condition (a stage-2 UniMPA checkpoint); this checkpoint biases the source only — prior dropped");
                }
                let mut v = tm.values::<f32>()?.into_owned();
                if v.iter().any(|x| !x.is_finite()) {
                    bail!("port 'prior': non-finite values for episode {e} step {t}; dropped");
                }
                for row in v.chunks_exact_mut(norm.dim()) {
                    norm.normalize(row);
                }
                match self.waiting.take() {
                    Some(w) if (w.episode, w.step) == (e, t) => self.emit(&w.cache, &w.state, e, t, Some(&v), &w.meta, out),
                    other => {
                        self.waiting = other;
                        self.priors.retain(|(k, _)| k.0 == e && k.1 < t);
                        self.priors.push(((e, t), v));
                        if self.priors.len() > 4 {
                            self.priors.remove(0);
                        }
                        Ok(())
                    }
                }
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
}
