//! `world-expert`: the third stream of UniMPA at inference (paper Sec. 3.1,
//! Eqs. expert_inputs, tri_attention, transition_and_action_tokens; appendix
//! "Inference visibility and caching").
//!
//! For each `prefix` message from `vlm-prefix`, the N_w transition queries run
//! once through the World Expert, attending to the cached prefix (block mask
//! prefix < world). The output `world` is one bundle holding the transition
//! tokens `z_tr` (f32 `[N_w, w]`) and every layer's world K/V (`k.{l}`,
//! `v.{l}`: f32 `[1, H_kv, N_w, Dh]`, RoPE applied at positions after the
//! prefix). The `flow-denoiser` (env `WORLD=input`) appends those K/V to its
//! prefix cache and reads both at every Euler step, so the world tokens cost
//! one forward per control step, not one per Euler step. See
//! [`encode_world`] / [`decode_world`] / [`attach_world`].

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use unimpa_model::multistream::KvCache;
use unimpa_model::policy::WORLD_BLOCK;
use unimpa_model::run::{load_run, LoadedRun};
use unimpa_model::PolicyConfig;
use unimpa_msg::bundle::{Bundle, BundleBuilder};
use unimpa_msg::meta::{carry_ids, episode_step};
use unimpa_msg::node::env_path;
use unimpa_msg::{Bindings, DType, Input, MetadataParameters, NodeSchema, Operator, Outputs, Payload, PortSpec};

/// The World Expert's output for one plan: Z_tr [1, N_w, w] and the world
/// tokens' K/V (batch 1; `next_pos` counts the world tokens only until
/// [`attach_world`] places them after a prefix).
#[derive(Debug, Clone)]
pub struct WorldOut {
    pub z_tr: Tensor,
    pub kv: KvCache,
}

/// Writes Z_tr and the world K/V into a bundle; `store` keeps the values
/// alive while the builder borrows them.
pub fn encode_world<'a>(
    z_tr: &Tensor,
    world_kv: &KvCache,
    store: &'a mut Vec<(String, Vec<usize>, Vec<f32>)>,
) -> anyhow::Result<BundleBuilder<'a>> {
    if world_kv.batch() != 1 || z_tr.dim(0)? != 1 {
        bail!("world message carries one observation, got batch {}", world_kv.batch());
    }
    store.clear();
    let z = z_tr.squeeze(0)?;
    store.push(("z_tr".into(), z.dims().to_vec(), z.flatten_all()?.to_vec1::<f32>()?));
    vlm_prefix::push_layers(world_kv, store)?;
    let mut b = BundleBuilder::new();
    for (name, shape, vals) in store.iter() {
        b.push(name, shape, vals)?;
    }
    Ok(b)
}

/// Reads a world bundle for `cfg` (a UniMPA preset); every mismatch (no
/// World Expert, missing layer, wrong shape, non-finite value) is a
/// specific error.
pub fn decode_world(b: &Bundle, cfg: &PolicyConfig, dev: &Device) -> anyhow::Result<WorldOut> {
    let w = world_config(cfg)?;
    let (g, n) = (&w.expert, w.tokens);
    let z_tr = decode_z_tr(b, cfg, dev)?;
    let want = [1, g.num_kv_heads, n, g.head_dim];
    let layers = (0..g.depth)
        .map(|l| Ok((read_entry(b, cfg, &format!("k.{l}"), &want, dev)?, read_entry(b, cfg, &format!("v.{l}"), &want, dev)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let kv = KvCache { layers, blocks: vec![WORLD_BLOCK; n], valid: vec![true; n], next_pos: vec![n as u32] };
    Ok(WorldOut { z_tr, kv })
}

/// Only Z_tr `[1, N_w, w]` of a world bundle (what the `pixel-future` node reads), with
/// the checks of [`decode_world`].
pub fn decode_z_tr(b: &Bundle, cfg: &PolicyConfig, dev: &Device) -> anyhow::Result<Tensor> {
    let w = world_config(cfg)?;
    Ok(read_entry(b, cfg, "z_tr", &[w.tokens, w.expert.width], dev)?.unsqueeze(0)?)
}

fn world_config(cfg: &PolicyConfig) -> anyhow::Result<&unimpa_model::WorldConfig> {
    cfg.world.as_ref().with_context(|| format!("world message: this checkpoint (preset {}) has no World Expert", cfg.preset))
}

/// One f32 entry of a world bundle, checked for its shape and finite values.
fn read_entry(b: &Bundle, cfg: &PolicyConfig, name: &str, want: &[usize], dev: &Device) -> anyhow::Result<Tensor> {
    let (shape, vals) = b.get::<f32>(name).with_context(|| format!("world bundle: entry '{name}'"))?;
    if shape != want {
        bail!("world bundle: '{name}' has shape {shape:?}, this model expects {want:?} (preset {})", cfg.preset);
    }
    if let Some(bad) = vals.iter().find(|v| !v.is_finite()) {
        bail!("world bundle: '{name}' holds a non-finite value ({bad})");
    }
    Ok(Tensor::from_slice(&vals, want, dev)?)
}

/// The cache the action expert reads: prefix K/V followed by the world K/V
/// (the same cache [`unimpa_model::Policy::world_step`] builds in one process).
pub fn attach_world(prefix: &KvCache, world: &KvCache) -> anyhow::Result<KvCache> {
    if prefix.batch() != 1 || world.batch() != 1 {
        bail!("attach_world: batch-1 caches expected");
    }
    if prefix.layers.len() != world.layers.len() {
        bail!("world K/V has {} layers, the prefix {}", world.layers.len(), prefix.layers.len());
    }
    let mut full = prefix.concat(world)?;
    full.next_pos = vec![prefix.next_pos[0] + world.len() as u32];
    Ok(full)
}

pub struct WorldExpert {
    run: LoadedRun,
    pub computed: usize,
    dev: Device,
}

impl WorldExpert {
    pub fn new(checkpoint: &std::path::Path) -> anyhow::Result<Self> {
        let dev = Device::Cpu;
        let run = load_run(checkpoint, &dev)?;
        if !run.policy.has_world() {
            bail!(
                "{}: preset {} has no World Expert; use a unimpa-* checkpoint, or drop this node (baseline graph)",
                checkpoint.display(),
                run.cfg.model.preset
            );
        }
        tracing::info!(checkpoint = %checkpoint.display(), preset = %run.cfg.model.preset, step = run.step, "world-expert loaded");
        Ok(Self { run, computed: 0, dev })
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.run.cfg.model
    }

    /// One World Expert forward on a decoded prefix: (Z_tr, world-only K/V).
    pub fn step(&self, prefix: &KvCache) -> anyhow::Result<WorldOut> {
        let (z_tr, mut kv) = self.run.policy.world_tokens(prefix)?.context("this policy has no World Expert")?;
        kv.next_pos = vec![kv.len() as u32];
        Ok(WorldOut { z_tr, kv })
    }
}

impl Operator for WorldExpert {
    fn schema() -> NodeSchema {
        NodeSchema::new("world-expert", "prefix K/V -> transition tokens Z_tr + per-layer world K/V, once per control step")
            .input("prefix", PortSpec::tensor(DType::Bundle, &[]).describe("vlm-prefix output (k.{l}, v.{l}, valid, state)"))
            .output(
                "world",
                PortSpec::tensor(DType::Bundle, &[])
                    .describe("z_tr f32 [N_w, w]; k.{l}, v.{l} f32 [1,Hkv,N_w,Dh]; metadata episode/step"),
            )
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, _b: &Bindings) -> anyhow::Result<Self> {
        let ckpt = env_path(env, "CHECKPOINT", "a UniMPA run directory from `unimpa train` (config.yml + checkpoint/)")?;
        Self::new(&ckpt)
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        let p = input.params;
        match (input.port, &input.payload) {
            ("prefix", Payload::Bundle(b)) => {
                episode_step(p, "prefix")?;
                let (cache, _state) = vlm_prefix::decode_prefix(b, &self.run.cfg.model, &self.dev)?;
                let w = self.step(&cache)?;
                let mut meta = MetadataParameters::new();
                carry_ids(p, &mut meta);
                let mut store = Vec::new();
                out.bundle("world", &encode_world(&w.z_tr, &w.kv, &mut store)?, &meta)?;
                self.computed += 1;
                Ok(())
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::UInt8Array;
    use std::sync::Arc;
    use unimpa_model::run::{init_run, tiny_train_config, unit_stats_json};
    use unimpa_model::Rng;
    use unimpa_msg::meta::get_int;
    use unimpa_msg::node::Outgoing;
    use unimpa_msg::{Dispatcher, Parameter};

    pub(crate) fn unimpa_tiny_run(d: &std::path::Path) {
        let mut cfg = tiny_train_config();
        cfg.model = PolicyConfig::preset("unimpa-tiny").unwrap();
        init_run(d, &cfg, 3, &unit_stats_json(&[("observation.state", 4), ("action", 4)])).unwrap();
    }

    fn prefix_msg(run: &LoadedRun) -> (KvCache, Vec<u8>, MetadataParameters) {
        let m = &run.cfg.model;
        let s = m.vision.image_size;
        let t = unimpa_model::tokenizer::WordHashTokenizer::new(m.text_vocab(), m.max_text_tokens).encode("open the drawer");
        let state = [0.3f32, -0.1, 0.2, 0.0];
        let obs = unimpa_model::Observation {
            images: Tensor::from_vec(Rng::new(9).normals(m.views * 3 * s * s), (1, m.views, 3, s, s), &Device::Cpu).unwrap(),
            text: t.ids,
            text_valid: t.valid,
            state: Tensor::from_slice(&state, (1, 4), &Device::Cpu).unwrap(),
            prior: None,
            privileged: None,
        };
        let cache = run.policy.prefix_cache(&obs).unwrap();
        let (mut store, mut valid) = (Vec::new(), Vec::new());
        let b = vlm_prefix::encode_prefix(&cache, &state, &mut store, &mut valid).unwrap();
        let mut buf = vec![0u8; b.byte_len()];
        b.write_into(&mut buf);
        let mut p = b.params();
        p.insert("episode".into(), Parameter::Integer(1));
        p.insert("step".into(), Parameter::Integer(5));
        (cache, buf, p)
    }

    fn raw(out: &[(String, Outgoing)]) -> (MetadataParameters, arrow::array::ArrayRef) {
        match &out[0].1 {
            Outgoing::Raw(m, b) => (m.clone(), Arc::new(UInt8Array::from(b.clone()))),
            Outgoing::Array(m, a) => (m.clone(), a.clone()),
        }
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b).unwrap().abs().unwrap().flatten_all().unwrap().max(0).unwrap().to_scalar::<f32>().unwrap()
    }

    #[test]
    fn world_message_equals_the_in_process_world_step() {
        let d = tempfile::tempdir().unwrap();
        unimpa_tiny_run(d.path());
        let path = d.path().to_string_lossy().to_string();
        let env = move |k: &str| (k == "CHECKPOINT").then(|| path.clone());
        let mut disp = Dispatcher::<WorldExpert>::new(&env).unwrap();
        let (cache, buf, p) = prefix_msg(&disp.op.run);
        let out = disp.handle("prefix", Arc::new(UInt8Array::from(buf)), &p);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].0, "world");
        let (meta, arr) = &raw(&out);
        assert_eq!(get_int(meta, "world", "step").unwrap(), Some(5));
        let b = Bundle::decode("world", arr.clone(), meta).unwrap();
        let w = decode_world(&b, disp.op.config(), &Device::Cpu).unwrap();
        let (z_ref, full_ref) = disp.op.run.policy.world_step(&cache).unwrap();
        let z_ref = z_ref.unwrap();
        assert_eq!(w.z_tr.dims(), z_ref.dims());
        assert_eq!(max_diff(&w.z_tr, &z_ref), 0.0);
        let full = attach_world(&cache, &w.kv).unwrap();
        assert_eq!(full.blocks, full_ref.blocks);
        assert_eq!(full.valid, full_ref.valid);
        assert_eq!(full.next_pos, full_ref.next_pos);
        for ((k, v), (kr, vr)) in full.layers.iter().zip(&full_ref.layers) {
            assert_eq!(max_diff(k, kr), 0.0);
            assert_eq!(max_diff(v, vr), 0.0);
        }
        // The transition queries start at zero, yet Z_tr is not: it reads the prefix.
        let z = w.z_tr.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(z.iter().all(|x| x.is_finite()) && z.iter().any(|x| x.abs() > 1e-6));
    }

    #[test]
    fn malformed_messages_are_refused_and_the_node_goes_on() {
        let d = tempfile::tempdir().unwrap();
        unimpa_tiny_run(d.path());
        let path = d.path().to_string_lossy().to_string();
        let env = move |k: &str| (k == "CHECKPOINT").then(|| path.clone());
        let mut disp = Dispatcher::<WorldExpert>::new(&env).unwrap();
        let (_cache, buf, mut p) = prefix_msg(&disp.op.run);
        p.remove("episode");
        assert!(disp.handle("prefix", Arc::new(UInt8Array::from(buf.clone())), &p).is_empty());
        let (_c, buf2, p2) = prefix_msg(&disp.op.run);
        assert_eq!(disp.handle("prefix", Arc::new(UInt8Array::from(buf2)), &p2).len(), 1);
        assert_eq!(disp.op.computed, 1);
        // A world bundle with a wrong shape or a NaN is refused with the entry named.
        let out = disp.handle("prefix", Arc::new(UInt8Array::from(buf)), &{
            let mut q = p.clone();
            q.insert("episode".into(), Parameter::Integer(1));
            q
        });
        let (meta, arr) = &raw(&out);
        let b = Bundle::decode("world", arr.clone(), meta).unwrap();
        let cfg = disp.op.config().clone();
        let mut store = Vec::new();
        let w = decode_world(&b, &cfg, &Device::Cpu).unwrap();
        let z = w.z_tr.to_dtype(candle_core::DType::F32).unwrap();
        let nan = (z.clone() * f64::NAN).unwrap();
        let bb = encode_world(&nan, &w.kv, &mut store).unwrap();
        let mut bytes = vec![0u8; bb.byte_len()];
        bb.write_into(&mut bytes);
        let bad = Bundle::decode("world", Arc::new(UInt8Array::from(bytes)), &bb.params()).unwrap();
        let err = decode_world(&bad, &cfg, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("'z_tr'") && err.contains("non-finite"), "{err}");
        let short = KvCache { layers: w.kv.layers[..1].to_vec(), ..w.kv.clone() };
        let bb = encode_world(&z, &short, &mut store).unwrap();
        let mut bytes = vec![0u8; bb.byte_len()];
        bb.write_into(&mut bytes);
        let bad = Bundle::decode("world", Arc::new(UInt8Array::from(bytes)), &bb.params()).unwrap();
        let err = decode_world(&bad, &cfg, &Device::Cpu).unwrap_err().to_string();
        assert!(err.contains("entry 'k.1'"), "{err}");
        // A baseline checkpoint cannot run this node.
        let d2 = tempfile::tempdir().unwrap();
        init_run(d2.path(), &tiny_train_config(), 3, &unit_stats_json(&[("observation.state", 4), ("action", 4)])).unwrap();
        let err = WorldExpert::new(d2.path()).err().unwrap().to_string();
        assert!(err.contains("no World Expert"), "{err}");
    }
}
