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

use anyhow::bail;
use candle_core::{Device, Tensor};
use unimpa_model::run::{load_run, LoadedRun};
use unimpa_model::Rng;
use unimpa_msg::meta::{carry_ids, get_int};
use unimpa_msg::node::{env_parse, env_path};
use unimpa_msg::{Bindings, DType, Dim, Input, MetadataParameters, NodeSchema, Operator, Outputs, Payload, PortSpec, TensorMsg};

pub struct FlowDenoiser {
    run: LoadedRun,
    seed: u64,
    pub chunks: usize,
    dev: Device,
}

impl FlowDenoiser {
    pub fn new(checkpoint: &std::path::Path, seed: u64) -> anyhow::Result<Self> {
        let dev = Device::Cpu;
        let run = load_run(checkpoint, &dev)?;
        tracing::info!(checkpoint = %checkpoint.display(), preset = %run.cfg.model.preset, step = run.step, "flow-denoiser loaded");
        Ok(Self { run, seed, chunks: 0, dev })
    }

    /// The chunk for one prefix: [K, D] normalised actions.
    pub fn denoise(&self, prefix: &unimpa_msg::bundle::Bundle, episode: i64, step: i64) -> anyhow::Result<Vec<f32>> {
        let m = &self.run.cfg.model;
        let (cache, state) = vlm_prefix::decode_prefix(prefix, m, &self.dev)?;
        let mut rng = Rng::derive(self.seed, episode as u64, step as u64);
        let noise = Tensor::from_vec(rng.normals(m.chunk * m.action_dim), (1, m.chunk, m.action_dim), &self.dev)?;
        let a = self.run.policy.sample(&cache, &state, &noise)?;
        let v = a.flatten_all()?.to_vec1::<f32>()?;
        if v.iter().any(|x| !x.is_finite()) {
            bail!("denoised chunk for episode {episode} step {step} is not finite; not sent");
        }
        Ok(v)
    }
}

impl Operator for FlowDenoiser {
    fn schema() -> NodeSchema {
        NodeSchema::new("flow-denoiser", "prefix K/V + state -> action chunk by Euler integration of the flow")
            .param("K", Some("CHUNK"), Some(10))
            .param("D", Some("ACTION_DIM"), Some(4))
            .input("prefix", PortSpec::tensor(DType::Bundle, &[]).describe("vlm-prefix output (k.{l}, v.{l}, valid, state)"))
            .output(
                "action_chunk",
                PortSpec::tensor(DType::Float32, &[Dim::Sym("K".into()), Dim::Sym("D".into())])
                    .describe("normalised chunk, metadata episode/step"),
            )
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let ckpt = env_path(env, "CHECKPOINT", "a run directory from `unimpa train` (config.yml + checkpoint/)")?;
        let seed: u64 = env_parse(env, "NOISE_SEED", 0, "a non-negative integer")?;
        let me = Self::new(&ckpt, seed)?;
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
                let v = self.denoise(b, e, t)?;
                let m = &self.run.cfg.model;
                let mut meta = MetadataParameters::new();
                carry_ids(p, &mut meta);
                out.tensor("action_chunk", &TensorMsg::from_vec(&[m.chunk, m.action_dim], v)?, &meta)?;
                self.chunks += 1;
                Ok(())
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
}
