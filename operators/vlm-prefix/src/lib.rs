//! `vlm-prefix`: `C_t = Enc_c(V_t, l)`: the VLM backbone run once per plan.
//!
//! Inputs are the sim's (or robot's) camera views, instruction and state,
//! each tagged with `episode`/`step` metadata, plus `plan_request` from the
//! chunk broker. Observations are kept per step until a plan is asked for;
//! dora delivers ports independently, so a request may come before its
//! images: it then waits until the step is complete. The output `prefix` is
//! one bundle (written in place into shared memory) holding every layer's
//! K/V (`k.{l}`, `v.{l}`: f32 `[1, H_kv, T, Dh]`, RoPE applied), the key
//! validity `valid` (u8 `[T]`) and the normalised `state` (f32 `[SD]`) the
//! flow denoiser's state token needs. See [`encode_prefix`] / [`decode_prefix`].

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use std::collections::{BTreeMap, BTreeSet, HashMap};
use unimpa_datasets::Normalizer;
use unimpa_model::multistream::KvCache;
use unimpa_model::policy::PREFIX_BLOCK;
use unimpa_model::preprocess::rgb8_to_pixels;
use unimpa_model::run::{files, load_run, LoadedRun};
use unimpa_model::tokenizer::WordHashTokenizer;
use unimpa_model::{Observation, PolicyConfig};
use unimpa_msg::bundle::{Bundle, BundleBuilder};
use unimpa_msg::meta::{carry_ids, get_int};
use unimpa_msg::node::env_path;
use unimpa_msg::{Bindings, DType, Dim, Input, MetadataParameters, NodeSchema, Operator, Outputs, Payload, PortSpec};

/// Camera ports in model-view order.
pub const VIEW_PORTS: [&str; 3] = ["image_main", "image_wrist", "image_extra"];

/// Writes a prefix cache (batch 1) and the normalised state into a bundle.
/// `store` keeps the flattened values alive while the builder borrows them.
pub fn encode_prefix<'a>(
    cache: &KvCache,
    state: &'a [f32],
    store: &'a mut Vec<(String, Vec<usize>, Vec<f32>)>,
    valid: &'a mut Vec<u8>,
) -> anyhow::Result<BundleBuilder<'a>> {
    if cache.batch() != 1 {
        bail!("prefix message carries one observation, the cache has batch {}", cache.batch());
    }
    store.clear();
    push_layers(cache, store)?;
    *valid = cache.valid.iter().map(|&b| u8::from(b)).collect();
    let mut b = BundleBuilder::new();
    for (name, shape, vals) in store.iter() {
        b.push(name, shape, vals)?;
    }
    b.push("valid", &[valid.len()], valid.as_slice())?;
    b.push("state", &[state.len()], state)?;
    Ok(b)
}

/// Appends every layer's K/V of `cache` as bundle entries `k.{l}`, `v.{l}`
/// (shared by the prefix and the world messages).
pub fn push_layers(cache: &KvCache, store: &mut Vec<(String, Vec<usize>, Vec<f32>)>) -> anyhow::Result<()> {
    for (l, (k, v)) in cache.layers.iter().enumerate() {
        for (name, t) in [("k", k), ("v", v)] {
            store.push((format!("{name}.{l}"), t.dims().to_vec(), t.flatten_all()?.to_vec1::<f32>()?));
        }
    }
    Ok(())
}

/// Reads a prefix bundle back into a [`KvCache`] + state for `cfg`; every
/// mismatch (missing layer, wrong shape, non-finite value) is a specific error.
pub fn decode_prefix(b: &Bundle, cfg: &PolicyConfig, dev: &Device) -> anyhow::Result<(KvCache, Tensor)> {
    let g = &cfg.backbone;
    let t = cfg.prefix_len();
    let want = [1, g.num_kv_heads, t, g.head_dim];
    let mut layers = Vec::with_capacity(g.depth);
    for l in 0..g.depth {
        let mut kv = Vec::with_capacity(2);
        for name in [format!("k.{l}"), format!("v.{l}")] {
            let (shape, vals) = b.get::<f32>(&name).with_context(|| format!("prefix bundle: entry '{name}'"))?;
            if shape != want {
                bail!("prefix bundle: '{name}' has shape {shape:?}, this model expects {want:?} (preset {})", cfg.preset);
            }
            if let Some(bad) = vals.iter().find(|v| !v.is_finite()) {
                bail!("prefix bundle: '{name}' holds a non-finite value ({bad})");
            }
            kv.push(Tensor::from_slice(&vals, &want[..], dev)?);
        }
        let v = kv.pop().context("v")?;
        let k = kv.pop().context("k")?;
        layers.push((k, v));
    }
    let (vs, valid) = b.get::<u8>("valid").context("prefix bundle: entry 'valid'")?;
    if vs != [t] {
        bail!("prefix bundle: 'valid' has shape {vs:?}, expected [{t}]");
    }
    let valid: Vec<bool> = valid.iter().map(|&x| x != 0).collect();
    let (ss, state) = b.get::<f32>("state").context("prefix bundle: entry 'state'")?;
    if ss != [cfg.state_dim] {
        bail!("prefix bundle: 'state' has shape {ss:?}, expected [{}]", cfg.state_dim);
    }
    if state.iter().any(|v| !v.is_finite()) {
        bail!("prefix bundle: 'state' holds a non-finite value");
    }
    let next = valid.iter().filter(|v| **v).count() as u32;
    let cache = KvCache { layers, blocks: vec![PREFIX_BLOCK; t], valid, next_pos: vec![next] };
    Ok((cache, Tensor::from_slice(&state, (1, cfg.state_dim), dev)?))
}

/// Loads `<run>/stats.json` normalisers for the run's state (and action) features.
pub fn run_normalizer(run: &LoadedRun, feature: &str) -> anyhow::Result<Normalizer> {
    let path = run.dir.join(files::STATS);
    let stats = unimpa_datasets::reader::read_stats_json(&path)?;
    let s = stats.get(feature).with_context(|| format!("{}: no statistics for '{feature}'", path.display()))?;
    let mode = match run.cfg.data.norm.as_str() {
        "quantile" => unimpa_datasets::NormMode::Quantile,
        _ => unimpa_datasets::NormMode::MeanStd,
    };
    Ok(Normalizer::from_stats(feature, s, mode)?)
}

#[derive(Default)]
struct StepObs {
    images: Vec<Option<(usize, usize, Vec<u8>)>>,
    state: Option<Vec<f32>>,
    meta: Option<MetadataParameters>,
}

pub struct VlmPrefix {
    run: LoadedRun,
    state_norm: Normalizer,
    tok: WordHashTokenizer,
    instruction: HashMap<i64, String>,
    steps: BTreeMap<(i64, i64), StepObs>,
    pending: BTreeSet<(i64, i64)>,
    pub computed: usize,
    /// The observation stream (state) closed: no plan can ever complete.
    closed: bool,
    dev: Device,
}

impl VlmPrefix {
    pub fn new(checkpoint: &std::path::Path) -> anyhow::Result<Self> {
        let dev = Device::Cpu;
        let run = load_run(checkpoint, &dev)?;
        let state_norm = run_normalizer(&run, &run.cfg.data.state)?;
        let m = &run.cfg.model;
        if m.views > VIEW_PORTS.len() {
            bail!("{}: model has {} views; this operator has ports for {}", checkpoint.display(), m.views, VIEW_PORTS.len());
        }
        let tok = WordHashTokenizer::new(m.text_vocab(), m.max_text_tokens);
        tracing::info!(checkpoint = %checkpoint.display(), preset = %m.preset, step = run.step, "vlm-prefix loaded");
        Ok(Self {
            run,
            state_norm,
            tok,
            instruction: HashMap::new(),
            steps: BTreeMap::new(),
            pending: BTreeSet::new(),
            computed: 0,
            closed: false,
            dev,
        })
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.run.cfg.model
    }

    fn ids(p: &MetadataParameters, port: &str) -> anyhow::Result<(i64, i64)> {
        match (get_int(p, port, "episode")?, get_int(p, port, "step")?) {
            (Some(e), Some(t)) => Ok((e, t)),
            _ => bail!("port '{port}': missing metadata 'episode'/'step'"),
        }
    }

    fn slot(&mut self, key: (i64, i64)) -> &mut StepObs {
        // Forget other episodes and steps long past (the broker never asks for them).
        let (e, t) = key;
        self.steps.retain(|&(ke, kt), _| ke == e && kt + 64 >= t);
        self.pending.retain(|&(ke, _)| ke == e);
        let views = self.run.cfg.model.views;
        self.steps.entry(key).or_insert_with(|| StepObs { images: vec![None; views], ..Default::default() })
    }

    fn ready(&self, key: (i64, i64)) -> bool {
        self.instruction.contains_key(&key.0)
            && self.steps.get(&key).is_some_and(|s| s.state.is_some() && s.images.iter().all(Option::is_some))
    }

    /// The parts of a step's observation not received yet, for the log.
    fn missing(&self, key: (i64, i64)) -> String {
        let mut m = Vec::new();
        if !self.instruction.contains_key(&key.0) {
            m.push("instruction");
        }
        match self.steps.get(&key) {
            None => m.push("every port"),
            Some(s) => {
                if s.state.is_none() {
                    m.push("state");
                }
                m.extend(s.images.iter().zip(VIEW_PORTS).filter(|(i, _)| i.is_none()).map(|(_, p)| p));
            }
        }
        m.join(", ")
    }

    /// Runs the backbone for one complete step and returns the cache + normalised state.
    pub fn compute(&self, key: (i64, i64)) -> anyhow::Result<(KvCache, Vec<f32>)> {
        let m = &self.run.cfg.model;
        let s = self.steps.get(&key).context("no observation for this step")?;
        let size = m.vision.image_size;
        let mut px = Vec::with_capacity(m.views * 3 * size * size);
        for (i, img) in s.images.iter().enumerate() {
            let (w, h, rgb) = img.as_ref().with_context(|| format!("view {} missing", VIEW_PORTS[i]))?;
            px.extend(rgb8_to_pixels(rgb, *w, *h, size).map_err(|e| anyhow::anyhow!("{}: {e}", VIEW_PORTS[i]))?);
        }
        let mut state = s.state.clone().context("state missing")?;
        self.state_norm.normalize(&mut state);
        let text = self.instruction.get(&key.0).map(String::as_str).unwrap_or("");
        let tk = self.tok.encode(text);
        let obs = Observation {
            images: Tensor::from_vec(px, (1, m.views, 3, size, size), &self.dev)?,
            text: tk.ids,
            text_valid: tk.valid,
            state: Tensor::from_slice(&state, (1, m.state_dim), &self.dev)?,
            prior: None,
            privileged: None,
        };
        Ok((self.run.policy.prefix_cache(&obs)?, state))
    }

    fn try_emit(&mut self, key: (i64, i64), out: &mut Outputs) -> anyhow::Result<()> {
        if !self.pending.contains(&key) || !self.ready(key) {
            return Ok(());
        }
        self.pending.remove(&key);
        let (cache, state) = self.compute(key)?;
        let mut meta = MetadataParameters::new();
        if let Some(m) = self.steps.get(&key).and_then(|s| s.meta.as_ref()) {
            carry_ids(m, &mut meta);
        }
        let (mut store, mut valid) = (Vec::new(), Vec::new());
        let b = encode_prefix(&cache, &state, &mut store, &mut valid)?;
        out.bundle("prefix", &b, &meta)?;
        self.computed += 1;
        Ok(())
    }
}

impl Operator for VlmPrefix {
    fn schema() -> NodeSchema {
        // Any camera resolution: every view is resized to the model's (cameras send 640x480, the sim 128x128).
        let mut sch = NodeSchema::new("vlm-prefix", "views + instruction + state -> per-layer prefix K/V of the VLM backbone")
            .param("SD", Some("STATE_DIM"), Some(4));
        for (i, p) in VIEW_PORTS.iter().enumerate() {
            let (h, w) = (Dim::Sym(format!("H{i}")), Dim::Sym(format!("W{i}")));
            sch = sch.param(&format!("H{i}"), None, None).param(&format!("W{i}"), None, None);
            let spec = PortSpec::image(h, w).describe("camera view, any size (resized to the model's resolution)");
            sch = sch.input(p, if i == 0 { spec } else { spec.optional() });
        }
        sch.input("instruction", PortSpec::text().describe("task instruction, metadata episode"))
            .input("state", PortSpec::tensor(DType::Float32, &[Dim::Sym("SD".into())]).describe("robot state (raw units)"))
            .input("plan_request", PortSpec::text().describe("compute the prefix for this episode/step"))
            .output(
                "prefix",
                PortSpec::tensor(DType::Bundle, &[]).describe("k.{l}, v.{l} f32 [1,Hkv,T,Dh]; valid u8 [T]; state f32 [SD]"),
            )
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let ckpt = env_path(env, "CHECKPOINT", "a run directory from `unimpa train` (config.yml + checkpoint/)")?;
        let me = Self::new(&ckpt)?;
        let m = me.config();
        if b["SD"] != m.state_dim {
            bail!("env STATE_DIM = {}: the checkpoint's model has state_dim {}", b["SD"], m.state_dim);
        }
        Ok(me)
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        let p = input.params;
        match (input.port, input.payload) {
            ("instruction", Payload::Text(lines)) => {
                let e = get_int(p, "instruction", "episode")?.context("port 'instruction': missing metadata 'episode'")?;
                self.instruction.retain(|k, _| *k >= e - 1);
                self.instruction.insert(e, lines.join(" "));
                let waiting: Vec<_> = self.pending.iter().copied().filter(|k| k.0 == e).collect();
                for k in waiting {
                    self.try_emit(k, out)?;
                }
                Ok(())
            }
            ("state", Payload::Tensor(t)) => {
                let key = Self::ids(p, "state")?;
                let v = t.values::<f32>()?.into_owned();
                let s = self.slot(key);
                s.state = Some(v);
                s.meta.get_or_insert_with(|| p.clone());
                self.try_emit(key, out)
            }
            ("plan_request", Payload::Text(_)) => {
                let key = Self::ids(p, "plan_request")?;
                self.slot(key).meta = Some(p.clone());
                if !self.pending.insert(key) && !self.ready(key) {
                    // Asked again (the broker's REASK_MS) and still not computable: say
                    // which part of the observation never came, so a lost message is named.
                    tracing::warn!(episode = key.0, step = key.1, missing = %self.missing(key), "plan requested again; its observation is incomplete");
                }
                self.try_emit(key, out)
            }
            (port, Payload::Image(img)) => {
                let Some(i) = VIEW_PORTS.iter().position(|v| *v == port) else { bail!("port '{port}': not a camera port") };
                if i >= self.run.cfg.model.views {
                    return Ok(()); // a view this model does not use
                }
                let key = Self::ids(p, port)?;
                let rgb = img.rgb().to_vec();
                let s = self.slot(key);
                s.images[i] = Some((img.width, img.height, rgb));
                self.try_emit(key, out)
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }

    fn on_input_closed(&mut self, port: &str, _out: &mut Outputs) -> anyhow::Result<()> {
        if port == "state" {
            self.closed = true;
        }
        Ok(())
    }

    fn finished(&self) -> bool {
        self.closed
    }
}

#[cfg(test)]
mod tests;
