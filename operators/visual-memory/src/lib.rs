//! `visual-memory`: the Visual-Action Memory Bank (paper Eq.
//! visual_memory_query and Sec. "Coarse-to-Fine Temporal Indexing").
//!
//! A `query` message holds V-JEPA-space features `[V, N_v, d_f]` — in the
//! full model the latent head's prediction F_hat_{t+Delta}, from the
//! `world-expert` — and is answered on `value` with the retrieved visual
//! values u_bar_v `[V, T_v, d_m]`: per view, `q_v = g_v(F_hat)` (the frozen
//! visual-key encoder: psi_v, mean pool, l2 norm), then coarse-to-fine soft
//! retrieval over that view's keys. The pixel decoder reads these values
//! as its memory (training only; retrieval is off at deployment).

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use memory_trainer::LoadedMemory;
use unimpa_model::bank::{Bank, Direction};
use unimpa_model::retrieval::Mode;
use unimpa_msg::meta::carry_ids;
use unimpa_msg::node::{env_parse, env_path};
use unimpa_msg::{
    Bindings, DType, Dim, Input, MetadataParameters, NodeSchema, Operator, Outputs, Parameter, Payload, PortSpec, TensorMsg,
};

pub struct VisualMemory {
    pub mem: LoadedMemory,
    pub bank: Bank,
    pub mode: Mode,
}

impl VisualMemory {
    pub fn new(mem: LoadedMemory, bank: Bank, mode: Mode) -> anyhow::Result<Self> {
        if bank.header.encoders != mem.id {
            bail!("bank {} was built by encoders {}, the memory run has {}", bank.path.display(), bank.header.encoders, mem.id);
        }
        if bank.is_empty() {
            bail!("bank {} is empty", bank.path.display());
        }
        Ok(Self { mem, bank, mode })
    }

    /// Features `[V * N_v * d_f]` -> (values `[V * T_v * d_m]`, best similarity per view).
    pub fn retrieve(&self, features: &[f32]) -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
        let c = &self.mem.cfg;
        let per = c.feature_tokens * c.feature_dim;
        if features.len() != c.views * per {
            bail!(
                "query has {} values, expected [V={}, N_v={}, d_f={}]",
                features.len(),
                c.views,
                c.feature_tokens,
                c.feature_dim
            );
        }
        if let Some(bad) = features.iter().find(|v| !v.is_finite()) {
            bail!("query holds a non-finite value ({bad})");
        }
        let mut values = Vec::with_capacity(c.views * c.visual_tokens() * c.d_m);
        let mut best = Vec::with_capacity(c.views);
        for v in 0..c.views {
            let f = Tensor::from_slice(&features[v * per..(v + 1) * per], (c.feature_tokens, c.feature_dim), &Device::Cpu)?;
            let q = self.mem.model.encoders.visual_key(v, &f)?.to_vec1::<f32>()?;
            let keys = self.bank.keys(Direction::Visual(v));
            let sims = keys.similarities(&q);
            let w = keys.weights_from(&sims, self.mode).map_err(anyhow::Error::msg)?;
            best.push(w.iter().map(|(j, _)| sims[*j]).fold(f32::NEG_INFINITY, f32::max));
            values.extend(self.bank.pool(Direction::Visual(v), &w));
        }
        Ok((values, best))
    }

    /// One view's values for features `[N_v * d_f]`, the episode `exclude`
    /// left out (stage-2 training: a frame never retrieves its own episode)
    /// -> (values `[T_v * d_m]`, best similarity among the selected entries).
    pub fn retrieve_view_excluding(&self, v: usize, features: &[f32], exclude: u64) -> anyhow::Result<(Vec<f32>, f32)> {
        let c = &self.mem.cfg;
        if v >= c.views || features.len() != c.feature_tokens * c.feature_dim {
            bail!("view {v} query: {} values, expected [N_v={}, d_f={}]", features.len(), c.feature_tokens, c.feature_dim);
        }
        if let Some(bad) = features.iter().find(|x| !x.is_finite()) {
            bail!("query holds a non-finite value ({bad})");
        }
        let f = Tensor::from_slice(features, (c.feature_tokens, c.feature_dim), &Device::Cpu)?;
        let q = self.mem.model.encoders.visual_key(v, &f)?.to_vec1::<f32>()?;
        let w = self.bank.retrieve_excluding(Direction::Visual(v), &q, self.mode, exclude)?;
        let keys = self.bank.keys(Direction::Visual(v));
        // Keys and q are unit vectors: the similarity is the dot product.
        let best = w
            .iter()
            .map(|(j, _)| keys.keys().row(*j).iter().zip(&q).map(|(a, b)| a * b).sum::<f32>())
            .fold(f32::NEG_INFINITY, f32::max);
        Ok((self.bank.pool(Direction::Visual(v), &w), best))
    }
}

pub struct VisualMemoryNode {
    pub vm: VisualMemory,
    pub answered: usize,
}

impl Operator for VisualMemoryNode {
    fn schema() -> NodeSchema {
        let sym = |s: &str| Dim::Sym(s.into());
        NodeSchema::new("visual-memory", "predicted V-JEPA features -> Visual-Action bank retrieval -> visual values u_v")
            .param("V", Some("VIEWS"), Some(2))
            .param("NV", Some("TOKENS"), Some(16))
            .param("DF", Some("FEATURE_DIM"), Some(128))
            .param("TV", Some("VALUE_TOKENS"), Some(64))
            .param("DM", Some("MEMORY_DIM"), Some(64))
            .input(
                "query",
                PortSpec::tensor(DType::Float32, &[sym("V"), sym("NV"), sym("DF")]).describe("F_hat_{t+Delta} per view"),
            )
            .output(
                "value",
                PortSpec::tensor(DType::Float32, &[sym("V"), sym("TV"), sym("DM")])
                    .describe("retrieved u_bar_v per view, metadata carried + similarity (best key, mean over views)"),
            )
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let run = env_path(env, "MEMORY", "a stage-1 run directory (`unimpa train memory --out`) or its memory.safetensors")?;
        let bank = env_path(env, "BANK", "a bank file (`unimpa memory bank --out`)")?;
        let mem = LoadedMemory::load(&run, &Device::Cpu).with_context(|| format!("env MEMORY={}", run.display()))?;
        let bank = Bank::open(&bank).with_context(|| format!("env BANK={}", bank.display()))?;
        let c = &mem.cfg;
        let want = [c.views, c.feature_tokens, c.feature_dim, c.visual_tokens(), c.d_m];
        let got = [b["V"], b["NV"], b["DF"], b["TV"], b["DM"]];
        if want != got {
            bail!("env VIEWS/TOKENS/FEATURE_DIM/VALUE_TOKENS/MEMORY_DIM = {got:?}: the memory has {want:?}");
        }
        let tau: f32 = env_parse(env, "TAU", c.tau as f32, "a positive number")?;
        let mode = action_prior::parse_mode(&env("RETRIEVAL").unwrap_or_else(|| "coarse-to-fine".into()), tau, c.causal_history)?;
        Ok(Self { vm: VisualMemory::new(mem, bank, mode)?, answered: 0 })
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        match (input.port, &input.payload) {
            ("query", Payload::Tensor(t)) => {
                let (values, best) = self.vm.retrieve(&t.values::<f32>()?)?;
                let c = &self.vm.mem.cfg;
                let mut meta = MetadataParameters::new();
                carry_ids(input.params, &mut meta);
                let mean = best.iter().sum::<f32>() / best.len().max(1) as f32;
                meta.insert("similarity".into(), Parameter::Float(f64::from(mean)));
                out.tensor("value", &TensorMsg::from_vec(&[c.views, c.visual_tokens(), c.d_m], values)?, &meta)?;
                self.answered += 1;
                Ok(())
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }
}
