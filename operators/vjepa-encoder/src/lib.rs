//! `vjepa-encoder`: the frozen V-JEPA 2 encoder as a dora node (paper: the
//! latent space of `L_lat` targets and of the visual memory keys, Eq.
//! visual_key).
//!
//! Inputs are camera views (dora-hub image convention: UInt8 bytes with
//! `encoding`/`width`/`height` metadata, or PNG/JPEG), each tagged with
//! `episode`/`step`. When every configured view of a step has arrived the
//! views are encoded as one batch (each an image = a 1-frame clip,
//! preprocessed like HF's `VJEPA2VideoProcessor`, any input size), pooled to
//! `N_v` tokens per view, and sent as `features` f32 `[V, N_v, d_f]` with the
//! step's ids. A malformed image (wrong dtype, empty, size metadata that
//! does not match the bytes) is dropped with a specific error by the
//! dispatcher; the node keeps running.
//!
//! Env: `MODEL` (HF directory or `.safetensors`), `CONFIG` (config.json or
//! preset, for a bare file), `VIEWS` (default 2), `TOKENS` (N_v, default 16),
//! `FEATURE_DIM` (d_f, checked against the model; default 128 = `small`).

pub mod cache;

use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use std::collections::BTreeMap;
use std::path::Path;
use unimpa_model::vjepa::{clip_grid, pool_tokens, preprocess_rgb8, VJepaConfig, VJepaEncoder};
use unimpa_model::vjepa_ckpt;
use unimpa_msg::meta::{carry_ids, get_int};
use unimpa_msg::node::env_path;
use unimpa_msg::{Bindings, DType, Dim, Input, MetadataParameters, NodeSchema, Operator, Outputs, Payload, PortSpec, TensorMsg};

/// Camera ports in view order.
pub const VIEW_PORTS: [&str; 3] = ["image_main", "image_wrist", "image_extra"];

/// The frozen encoder plus pooling: images -> `[n, N_v, d_f]`.
pub struct FrozenEncoder {
    pub encoder: VJepaEncoder,
    pub tokens: usize,
}

impl FrozenEncoder {
    pub fn load(model: &Path, config: Option<&str>, tokens: usize) -> anyhow::Result<Self> {
        let m = vjepa_ckpt::load(model, config, &Device::Cpu)?;
        let g = m.cfg.grid_size();
        let side = (tokens as f64).sqrt().round() as usize;
        if side * side != tokens || side == 0 || side > g {
            bail!("TOKENS = {tokens}: N_v must be a square of at most {g}x{g} (the model's patch grid)");
        }
        Ok(Self { encoder: m.encoder, tokens })
    }

    pub fn config(&self) -> &VJepaConfig {
        self.encoder.config()
    }

    pub fn feature_dim(&self) -> usize {
        self.config().hidden_size
    }

    /// Encodes RGB8 images `(width, height, bytes)` as one batch.
    pub fn encode_rgb8(&self, images: &[(usize, usize, &[u8])]) -> anyhow::Result<Tensor> {
        let s = self.config().crop_size;
        let mut px = Vec::with_capacity(images.len() * 3 * s * s);
        for (i, (w, h, rgb)) in images.iter().enumerate() {
            px.extend(preprocess_rgb8(rgb, *w, *h, s).with_context(|| format!("image {i}"))?);
        }
        let x = Tensor::from_vec(px, (images.len(), 1, 3, s, s), &Device::Cpu)?;
        let hidden = self.encoder.forward(&x)?;
        Ok(pool_tokens(&hidden, clip_grid(self.config(), 1, s, s), self.tokens)?)
    }
}

#[derive(Default)]
struct StepViews {
    images: Vec<Option<(usize, usize, Vec<u8>)>>,
    meta: Option<MetadataParameters>,
}

pub struct VJepaEncoderNode {
    enc: FrozenEncoder,
    views: usize,
    steps: BTreeMap<(i64, i64), StepViews>,
    pub emitted: usize,
}

impl VJepaEncoderNode {
    pub fn new(enc: FrozenEncoder, views: usize) -> anyhow::Result<Self> {
        if views == 0 || views > VIEW_PORTS.len() {
            bail!("VIEWS = {views}: expected 1..={}", VIEW_PORTS.len());
        }
        Ok(Self { enc, views, steps: BTreeMap::new(), emitted: 0 })
    }

    fn emit(&mut self, key: (i64, i64), out: &mut Outputs) -> anyhow::Result<()> {
        let Some(s) = self.steps.get(&key) else { return Ok(()) };
        if !s.images.iter().all(Option::is_some) {
            return Ok(());
        }
        let Some(s) = self.steps.remove(&key) else { return Ok(()) };
        let imgs: Vec<(usize, usize, &[u8])> = s.images.iter().flatten().map(|(w, h, b)| (*w, *h, b.as_slice())).collect();
        let f = self.enc.encode_rgb8(&imgs)?;
        let dims = f.dims().to_vec();
        let vals = f.flatten_all()?.to_vec1::<f32>()?;
        if vals.iter().any(|v| !v.is_finite()) {
            bail!("episode {} step {}: the encoder produced non-finite features", key.0, key.1);
        }
        let mut meta = MetadataParameters::new();
        if let Some(m) = &s.meta {
            carry_ids(m, &mut meta);
        }
        out.tensor("features", &TensorMsg::from_vec(&dims, vals)?, &meta)?;
        self.emitted += 1;
        tracing::debug!(episode = key.0, step = key.1, "features sent");
        Ok(())
    }
}

impl Operator for VJepaEncoderNode {
    fn schema() -> NodeSchema {
        let mut sch = NodeSchema::new("vjepa-encoder", "camera views -> frozen V-JEPA 2 features [V, N_v, d_f]")
            .param("V", Some("VIEWS"), Some(2))
            .param("NV", Some("TOKENS"), Some(16))
            .param("DF", Some("FEATURE_DIM"), Some(128))
            // Free per message: any image size is accepted.
            .param("H", None, None)
            .param("W", None, None);
        for (i, p) in VIEW_PORTS.iter().enumerate() {
            let spec = PortSpec::image(Dim::Sym("H".into()), Dim::Sym("W".into()))
                .describe("camera view, any size (resized + centre-cropped to the model's input)");
            sch = sch.input(p, if i == 0 { spec } else { spec.optional() });
        }
        sch.output(
            "features",
            PortSpec::tensor(DType::Float32, &[Dim::Sym("V".into()), Dim::Sym("NV".into()), Dim::Sym("DF".into())])
                .describe("pooled V-JEPA 2 tokens per view, metadata episode/step"),
        )
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let model = env_path(env, "MODEL", "a V-JEPA 2 HF directory (config.json + model.safetensors) or a .safetensors file")?;
        let config = env("CONFIG").filter(|s| !s.is_empty());
        let enc = FrozenEncoder::load(&model, config.as_deref(), b["NV"])?;
        if b["DF"] != enc.feature_dim() {
            bail!("env FEATURE_DIM = {}: the model at {} has hidden size {}", b["DF"], model.display(), enc.feature_dim());
        }
        tracing::info!(model = %model.display(), crop = enc.config().crop_size, dim = enc.feature_dim(), "vjepa-encoder loaded");
        Self::new(enc, b["V"])
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        let p = input.params;
        match (input.port, input.payload) {
            (port, Payload::Image(img)) => {
                let Some(i) = VIEW_PORTS.iter().position(|v| *v == port) else { bail!("port '{port}': not a camera port") };
                if i >= self.views {
                    return Ok(());
                }
                let (e, t) = match (get_int(p, port, "episode")?, get_int(p, port, "step")?) {
                    (Some(e), Some(t)) => (e, t),
                    _ => bail!("port '{port}': missing metadata 'episode'/'step'"),
                };
                // Keep only this episode's recent steps (a view lost upstream must not pile up).
                self.steps.retain(|&(ke, kt), _| ke == e && kt + 64 >= t);
                let views = self.views;
                let s = self.steps.entry((e, t)).or_insert_with(|| StepViews { images: vec![None; views], meta: None });
                s.images[i] = Some((img.width, img.height, img.rgb().to_vec()));
                s.meta.get_or_insert_with(|| p.clone());
                self.emit((e, t), out)
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }

    fn on_stop(&mut self, _out: &mut Outputs) -> anyhow::Result<()> {
        tracing::info!(emitted = self.emitted, incomplete_steps = self.steps.len(), "vjepa-encoder stopping");
        Ok(())
    }
}

#[cfg(test)]
mod tests;
