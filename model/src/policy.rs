//! The pi0.5-style policy (paper's "General" row and the skeleton UniMPA
//! extends): `C_t = Enc_c(V_t, l)` (vision tower + Gemma backbone over image,
//! instruction and, for pi0.5, state tokens) and an action expert that
//! predicts the flow velocity `v_theta(x_rho, rho | C_t)` (Eq.
//! action_velocity_prediction). Sign convention of the paper / openpi:
//! `x_rho = rho * eps + (1 - rho) * A`, target `u = eps - A` (Eq.
//! action_flow_loss); sampling integrates from `rho = 1` (noise) to 0 with
//! `denoise_steps` Euler steps, reading the prefix K/V cache every step.
//!
//! Parameter names follow openpi's PyTorch pi0 / pi0.5 checkpoints
//! (`paligemma_with_expert.paligemma.model.{vision_tower,multi_modal_projector,language_model}`,
//! `paligemma_with_expert.gemma_expert.model`, `action_in_proj`,
//! `action_out_proj`, `time_mlp_{in,out}` / `action_time_mlp_{in,out}`, `state_proj`).

use crate::config::{PolicyConfig, StateEncoding, TimeConditioning};
use crate::multistream::{KvCache, MultiStream, Stream, StreamTokens};
use crate::nn::{linear, sincos_time_embedding, Linear};
use crate::tokenizer::state_tokens;
use crate::vision::VisionTower;
use candle_core::{Module, Result, Tensor};
use candle_nn::{Embedding, VarBuilder};

/// Block index of the VLM prefix in the cumulative mask.
pub const PREFIX_BLOCK: u32 = 0;
/// Block index of the action tokens in the baseline (UniMPA puts world tokens between).
pub const ACTION_BLOCK: u32 = 1;
/// Block of the world tokens (UniMPA): prefix < world < action (appendix block mask).
pub const WORLD_BLOCK: u32 = 1;
/// Stream index of the backbone / the action expert / the World Expert in [`MultiStream`].
pub const BACKBONE: usize = 0;
pub const ACTION_EXPERT: usize = 1;
pub const WORLD_EXPERT: usize = 2;

/// One batch of observations, already normalised.
#[derive(Debug, Clone)]
pub struct Observation {
    /// [B, views, 3, S, S] in [-1, 1]
    pub images: Tensor,
    /// Instruction ids [B * max_text_tokens] and their validity.
    pub text: Vec<u32>,
    pub text_valid: Vec<bool>,
    /// [B, state_dim], normalised
    pub state: Tensor,
    /// The action prior P_a [B, K, D] (normalised) as a condition of the
    /// action expert, for a policy with `prior_condition` ("Prior as
    /// Condition Only"); None for every other policy.
    pub prior: Option<Tensor>,
    /// The privileged values [B, privileged_dim] (normalised) the privileged token reads
    /// instead of the head's estimate: training with `data.privileged.teacher_noise` only;
    /// None at deploy and for every other policy.
    pub privileged: Option<Tensor>,
}

impl Observation {
    pub fn batch(&self) -> Result<usize> {
        self.images.dim(0)
    }

    /// Samples `lo .. lo + len` (views of the tensors, a copy of the token ids): one worker's
    /// share of a training batch (`train::split_backward`).
    pub fn narrow(&self, lo: usize, len: usize) -> Result<Observation> {
        let b = self.batch()?.max(1);
        let n = |t: &Tensor| t.narrow(0, lo, len);
        let (tt, tv) = (self.text.len() / b, self.text_valid.len() / b);
        if lo + len > b || self.text.len() != tt * b || self.text_valid.len() != tv * b {
            candle_core::bail!("observation: samples {lo}..{} of a batch of {b} with {} text ids", lo + len, self.text.len());
        }
        Ok(Observation {
            images: n(&self.images)?,
            text: self.text[lo * tt..(lo + len) * tt].to_vec(),
            text_valid: self.text_valid[lo * tv..(lo + len) * tv].to_vec(),
            state: n(&self.state)?,
            prior: self.prior.as_ref().map(n).transpose()?,
            privileged: self.privileged.as_ref().map(n).transpose()?,
        })
    }
}

#[derive(Debug, Clone)]
pub(crate) enum TimeMlp {
    Ada { mlp_in: Linear, mlp_out: Linear },
    Concat { mlp_in: Linear, mlp_out: Linear },
}

#[derive(Debug, Clone)]
pub struct Policy {
    pub cfg: PolicyConfig,
    vision: VisionTower,
    projector: Linear,
    embed_tokens: Embedding,
    pub transformer: MultiStream,
    pub(crate) action_in_proj: Linear,
    pub(crate) action_out_proj: Linear,
    pub(crate) time: TimeMlp,
    pub(crate) state_proj: Option<Linear>,
    /// `prior_condition`: P_a [B, K, D] -> the action tokens' width, added to them.
    pub(crate) prior_in_proj: Option<Linear>,
    /// `privileged_dim > 0`: every image token of every view -> simulator-only state (training only).
    privileged_head: Option<Linear>,
    /// `privileged_token`: the head's estimate -> one backbone prefix token.
    privileged_in_proj: Option<Linear>,
    world: Option<WorldParts>,
}

/// The World Expert's own parameters besides its stream: the zero-initialised
/// transition queries and the per-view latent head h_lat.
#[derive(Debug, Clone)]
struct WorldParts {
    queries: Tensor,
    latent_head: Vec<crate::memory::Mlp>,
    pixel: Option<crate::pixel::PixelHead>,
}

/// Stage-2 terms of one forward (see [`Policy::unimpa_terms`]).
pub struct Stage2Terms {
    /// Eq. action_flow_loss.
    pub l_act: Tensor,
    /// L_lat, when future features were given.
    pub l_lat: Option<Tensor>,
    /// Z_tr [B, N_w, w] and h_lat(Z_tr) = F_hat [B, V, N_v, d_f] (UniMPA only).
    pub z_tr: Option<Tensor>,
    pub f_hat: Option<Tensor>,
    /// The vision tower's tokens [B, V * N, w_vision] (what the privileged head reads).
    pub vision: Tensor,
}

/// One joint forward's outputs (see [`Policy::forward_parts`]).
pub struct ForwardParts {
    /// Velocity [B, K, D].
    pub velocity: Tensor,
    /// Z_tr [B, N_w, w] when there is a World Expert.
    pub z_tr: Option<Tensor>,
    /// The vision tower's tokens [B, V * N, w_vision], before the projector.
    pub vision: Tensor,
}

impl Policy {
    pub fn new(cfg: &PolicyConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        if cfg.privileged_token && cfg.privileged_dim == 0 {
            candle_core::bail!("key 'privileged_token' = true: expected a privileged head to read (privileged_dim > 0)");
        }
        let pg = vb.pp("paligemma_with_expert");
        let m = pg.pp("paligemma.model");
        let (wb, wa) = (cfg.backbone.width, cfg.action_expert.width);
        let vision = VisionTower::new(&cfg.vision, m.pp("vision_tower.vision_model"))?;
        let projector = linear(cfg.vision.width, wb, true, m.pp("multi_modal_projector.linear"))?;
        let lm = m.pp("language_model");
        let embed_tokens = Embedding::new(
            lm.get_with_hints((cfg.vocab_size, wb), "embed_tokens.weight", candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 })?,
            wb,
        );
        let ada = cfg.time_conditioning == TimeConditioning::AdaRms;
        let backbone = Stream::new(&cfg.backbone, None, false, lm)?;
        let expert = Stream::new(&cfg.action_expert, ada.then_some(wa), true, pg.pp("gemma_expert.model"))?;
        let mut streams = vec![backbone, expert];
        let mut world = None;
        if let Some(w) = &cfg.world {
            streams.push(Stream::new(&w.expert, None, true, pg.pp("world_expert.model"))?);
            let ww = w.expert.width;
            world = Some(WorldParts {
                // Eq. expert_inputs: the transition queries start at zero.
                queries: vb.get_with_hints((w.tokens, ww), "world_queries", candle_nn::Init::Const(0.0))?,
                latent_head: (0..w.latent_views)
                    .map(|v| crate::memory::Mlp::new(ww, ww, w.latent_dim, vb.pp(format!("latent_head.{v}"))))
                    .collect::<Result<_>>()?,
                pixel: w.pixel.as_ref().map(|p| crate::pixel::PixelHead::new(p, vb.pp("pixel_head"))).transpose()?,
            });
        }
        let max_pos = cfg.prefix_len() + cfg.world.as_ref().map_or(0, |w| w.tokens) + cfg.suffix_len() + 64;
        let transformer = MultiStream::new(streams, cfg.rope_theta, max_pos, vb.device())?;
        let time = if ada {
            TimeMlp::Ada {
                mlp_in: linear(wa, wa, true, vb.pp("time_mlp_in"))?,
                mlp_out: linear(wa, wa, true, vb.pp("time_mlp_out"))?,
            }
        } else {
            TimeMlp::Concat {
                mlp_in: linear(2 * wa, wa, true, vb.pp("action_time_mlp_in"))?,
                mlp_out: linear(wa, wa, true, vb.pp("action_time_mlp_out"))?,
            }
        };
        let state_proj = match cfg.state_encoding {
            StateEncoding::SuffixToken => Some(linear(cfg.state_dim, wa, true, vb.pp("state_proj"))?),
            StateEncoding::PrefixTokens => None,
        };
        Ok(Self {
            cfg: cfg.clone(),
            vision,
            projector,
            embed_tokens,
            transformer,
            action_in_proj: linear(cfg.action_dim, wa, true, vb.pp("action_in_proj"))?,
            action_out_proj: linear(wa, cfg.action_dim, true, vb.pp("action_out_proj"))?,
            time,
            state_proj,
            prior_in_proj: cfg.prior_condition.then(|| linear(cfg.action_dim, wa, true, vb.pp("prior_in_proj"))).transpose()?,
            privileged_head: (cfg.privileged_dim > 0)
                .then(|| {
                    let n = cfg.views * cfg.vision.tokens_per_image() * cfg.vision.width;
                    linear(n, cfg.privileged_dim, true, vb.pp("privileged_head"))
                })
                .transpose()?,
            privileged_in_proj: cfg
                .privileged_token
                .then(|| linear(cfg.privileged_dim, cfg.backbone.width, true, vb.pp("privileged_in_proj")))
                .transpose()?,
            world,
        })
    }

    /// The action tokens' block: after the world tokens when there are any.
    pub fn action_block(&self) -> u32 {
        if self.world.is_some() {
            WORLD_BLOCK + 1
        } else {
            ACTION_BLOCK
        }
    }

    pub fn has_world(&self) -> bool {
        self.world.is_some()
    }

    /// The N_w transition queries for a batch of `b` (world stream tokens).
    pub fn embed_world(&self, b: usize) -> Result<Option<StreamTokens>> {
        let Some(w) = &self.world else { return Ok(None) };
        let (n, d) = w.queries.dims2()?;
        let x = w.queries.unsqueeze(0)?.broadcast_as((b, n, d))?.contiguous()?;
        Ok(Some(StreamTokens { stream: WORLD_EXPERT, x, blocks: vec![WORLD_BLOCK; n], valid: None, cond: None }))
    }

    /// Runs the World Expert once on the prefix cache (the `world-expert`
    /// operator's step): transition tokens Z_tr [B, N_w, w] and the cache
    /// the action expert reads at every Euler step (prefix + world K/V).
    /// The baseline returns the prefix cache unchanged and no Z_tr.
    pub fn world_step(&self, prefix: &KvCache) -> Result<(Option<Tensor>, KvCache)> {
        match self.world_tokens(prefix)? {
            None => Ok((None, prefix.clone())),
            Some((z, world_kv)) => Ok((Some(z), prefix.concat(&world_kv)?)),
        }
    }

    /// The World Expert's forward on the prefix cache alone: Z_tr and the
    /// world tokens' own K/V (what the `world-expert` operator sends; its
    /// `next_pos` counts prefix + world tokens). None for the baseline.
    pub fn world_tokens(&self, prefix: &KvCache) -> Result<Option<(Tensor, KvCache)>> {
        let Some(tokens) = self.embed_world(prefix.batch())? else { return Ok(None) };
        let out = self.transformer.forward(&[tokens], Some(prefix))?;
        let Some(z) = out.hidden.into_iter().next().flatten() else {
            candle_core::bail!("the World Expert produced no transition tokens")
        };
        Ok(Some((z, out.kv)))
    }

    /// h_lat: Z_tr [B, N_w, w] -> predicted V-JEPA features F_hat [B, V, N_v, d_f].
    pub fn latent(&self, z_tr: &Tensor) -> Result<Tensor> {
        let Some(w) = &self.world else { candle_core::bail!("latent head: this policy has no World Expert") };
        let per_view = w.latent_head.iter().map(|h| h.forward(z_tr)).collect::<Result<Vec<_>>>()?;
        Tensor::stack(&per_view, 1)
    }

    pub fn has_pixel(&self) -> bool {
        self.world.as_ref().is_some_and(|w| w.pixel.is_some())
    }

    /// h_pix (Memory-Grounded Pixel Future Calibration): Z_tr [B, N_w, w] and the
    /// retrieved visual values u_bar_v [B, T_v, d_m] -> patches of I_{t+Delta} [B, Q, 3 p^2].
    pub fn pixel(&self, z_tr: &Tensor, u_bar: &Tensor) -> Result<Tensor> {
        let Some(p) = self.world.as_ref().and_then(|w| w.pixel.as_ref()) else {
            candle_core::bail!("pixel head: this policy has none (key 'model.world.pixel')")
        };
        p.forward(z_tr, u_bar)
    }

    /// Prefix tokens: image tokens of every view, instruction, (pi0.5) state tokens.
    pub fn embed_prefix(&self, obs: &Observation) -> Result<StreamTokens> {
        Ok(self.embed_prefix_parts(obs)?.0)
    }

    /// The privileged head on the vision tower's tokens [B, V * N, w_vision] -> [B, privileged_dim].
    pub fn privileged(&self, vision: &Tensor) -> Result<Tensor> {
        let Some(head) = &self.privileged_head else {
            candle_core::bail!("this policy has no privileged head (model.privileged_dim is 0)")
        };
        head.forward(&vision.flatten_from(1)?)
    }

    /// The privileged head read from an observation's images: [B, privileged_dim]
    /// (normalised like the training targets). The action expert is not run.
    pub fn privileged_of(&self, obs: &Observation) -> Result<Tensor> {
        let (_, vision) = self.embed_prefix_parts(obs)?;
        self.privileged(&vision)
    }

    /// [`embed_prefix`](Self::embed_prefix) plus the vision tower's tokens [B, V * N, w_vision].
    fn embed_prefix_parts(&self, obs: &Observation) -> Result<(StreamTokens, Tensor)> {
        let c = &self.cfg;
        let (b, v, ch, s, s2) = obs.images.dims5()?;
        if v != c.views {
            candle_core::bail!("observation has {v} views, the model expects {}", c.views);
        }
        if let Some(given) = &obs.privileged {
            if self.privileged_in_proj.is_none() {
                candle_core::bail!("privileged values given with the observation, but this policy has no privileged token");
            }
            if given.dims() != [b, c.privileged_dim] {
                candle_core::bail!("privileged values: expected [{b}, {}], got {:?}", c.privileged_dim, given.dims());
            }
        }
        let l = c.max_text_tokens;
        if obs.text.len() != b * l || obs.text_valid.len() != b * l {
            candle_core::bail!("instruction ids: expected {} ({b} x {l}), got {}", b * l, obs.text.len());
        }
        let wb = c.backbone.width;
        let vis = self.vision.forward(&obs.images.reshape((b * v, ch, s, s2))?)?;
        let n = vis.dim(1)?;
        let img = self.projector.forward(&vis)?.reshape((b, v * n, wb))?;
        let vis = vis.reshape((b, v * n, c.vision.width))?;
        let dev = obs.images.device();
        let emb_scale = (wb as f64).sqrt();
        let mut ids = obs.text.clone();
        let mut valid: Vec<bool> = Vec::with_capacity(b * c.prefix_len());
        let mut per_row = l;
        if c.state_encoding == StateEncoding::PrefixTokens {
            let st = obs.state.to_vec2::<f32>()?;
            let off = c.vocab_size - c.state_bins;
            let mut merged = Vec::with_capacity(b * (l + c.state_dim));
            for (r, row) in st.iter().enumerate() {
                merged.extend_from_slice(&ids[r * l..(r + 1) * l]);
                merged.extend(state_tokens(row, c.state_bins, off));
            }
            ids = merged;
            per_row = l + c.state_dim;
        }
        let ids_t = Tensor::from_vec(ids, (b, per_row), dev)?;
        let txt = (self.embed_tokens.forward(&ids_t)? * emb_scale)?;
        for r in 0..b {
            valid.extend(std::iter::repeat_n(true, v * n));
            valid.extend_from_slice(&obs.text_valid[r * l..(r + 1) * l]);
            valid.extend(std::iter::repeat_n(true, per_row - l));
            if self.privileged_in_proj.is_some() {
                valid.push(true); // the privileged estimate's token, last
            }
        }
        let mut x = Tensor::cat(&[&img, &txt], 1)?;
        if let Some(proj) = &self.privileged_in_proj {
            // The estimate the action expert reads (L_priv alone trains the head), or in
            // teacher-forced training the values given with the observation.
            let est = match &obs.privileged {
                Some(given) => given.clone(),
                None => self.privileged(&vis)?.detach(),
            };
            x = Tensor::cat(&[&x, &proj.forward(&est)?.unsqueeze(1)?], 1)?;
        }
        let t = x.dim(1)?;
        Ok((StreamTokens { stream: BACKBONE, x, blocks: vec![PREFIX_BLOCK; t], valid: Some(valid), cond: None }, vis))
    }

    /// Runs the backbone once: per-layer prefix K/V (the `vlm-prefix` operator's output).
    pub fn prefix_cache(&self, obs: &Observation) -> Result<KvCache> {
        Ok(self.transformer.forward(&[self.embed_prefix(obs)?], None)?.kv)
    }

    /// The cache the denoiser reads: prefix K/V, plus the world K/V for UniMPA.
    pub fn plan_cache(&self, obs: &Observation) -> Result<KvCache> {
        Ok(self.world_step(&self.prefix_cache(obs)?)?.1)
    }

    /// Whether this policy reads the action prior as a condition (`prior_condition`).
    pub fn reads_prior(&self) -> bool {
        self.prior_in_proj.is_some()
    }

    /// Action-block tokens for noisy actions `x` [B, K, D] at flow time `rho`
    /// [B]; `prior` P_a [B, K, D] is required by, and only accepted by, a
    /// policy with `prior_condition` (added to the action tokens through
    /// `prior_in_proj`).
    pub fn embed_suffix(&self, state: &Tensor, prior: Option<&Tensor>, x: &Tensor, rho: &Tensor) -> Result<StreamTokens> {
        let c = &self.cfg;
        let wa = c.action_expert.width;
        let (b, k, _) = x.dims3()?;
        let mut act = self.action_in_proj.forward(x)?;
        if let Some(pa) = self.prior_projection(prior, x.dims())? {
            act = (act + pa)?;
        }
        let (mut tokens, cond) = match &self.time {
            TimeMlp::Ada { .. } => (act, self.time_condition(rho)?),
            TimeMlp::Concat { mlp_in, mlp_out } => {
                let temb = sincos_time_embedding(rho, wa, 4e-3, 4.0)?;
                let t = temb.unsqueeze(1)?.broadcast_as((b, k, wa))?;
                (mlp_out.forward(&mlp_in.forward(&Tensor::cat(&[&act, &t], 2)?)?.silu()?)?, None)
            }
        };
        if let Some(sp) = &self.state_proj {
            let st = sp.forward(state)?.unsqueeze(1)?;
            tokens = Tensor::cat(&[&st, &tokens], 1)?;
        }
        let t = tokens.dim(1)?;
        Ok(StreamTokens { stream: ACTION_EXPERT, x: tokens, blocks: vec![self.action_block(); t], valid: None, cond })
    }

    /// `prior_in_proj(P_a)` `[B, K, W_a]`, added to the action tokens: required by, and only
    /// accepted by, a policy with `prior_condition`; `chunk` is the noisy chunk's shape.
    pub(crate) fn prior_projection(&self, prior: Option<&Tensor>, chunk: &[usize]) -> Result<Option<Tensor>> {
        match (&self.prior_in_proj, prior) {
            (Some(proj), Some(p)) => {
                if p.dims() != chunk {
                    candle_core::bail!("action prior: shape {:?}, expected the chunk's {:?}", p.dims(), chunk);
                }
                Ok(Some(proj.forward(p)?))
            }
            (Some(_), None) => {
                candle_core::bail!("this policy reads the action prior as a condition (model.prior_condition): no prior given")
            }
            (None, Some(_)) => candle_core::bail!(
                "an action prior was given as a condition, but this policy has no prior input (model.prior_condition is off)"
            ),
            (None, None) => Ok(None),
        }
    }

    /// The adaptive norms' condition `[B, W_a]` at flow time `rho` `[B]` (pi0.5: sin-cos
    /// embedding -> time MLP -> swish); None for the pi0 time MLP, which concatenates instead.
    pub(crate) fn time_condition(&self, rho: &Tensor) -> Result<Option<Tensor>> {
        let TimeMlp::Ada { mlp_in, mlp_out } = &self.time else { return Ok(None) };
        let temb = sincos_time_embedding(rho, self.cfg.action_expert.width, 4e-3, 4.0)?;
        Ok(Some(mlp_out.forward(&mlp_in.forward(&temb)?.silu()?)?.silu()?))
    }

    fn head(&self, hidden: Option<&Tensor>) -> Result<Tensor> {
        let Some(h) = hidden else { candle_core::bail!("action expert produced no output") };
        let t = h.dim(1)?;
        let k = self.cfg.chunk;
        self.action_out_proj.forward(&h.narrow(1, t - k, k)?)
    }

    /// Velocity from the cached prefix (only action tokens are computed).
    pub fn velocity(&self, cache: &KvCache, state: &Tensor, x: &Tensor, rho: &Tensor) -> Result<Tensor> {
        self.velocity_with_prior(cache, state, None, x, rho)
    }

    /// [`velocity`](Self::velocity) with the action prior as a condition (`prior_condition`).
    pub fn velocity_with_prior(
        &self,
        cache: &KvCache,
        state: &Tensor,
        prior: Option<&Tensor>,
        x: &Tensor,
        rho: &Tensor,
    ) -> Result<Tensor> {
        let out = self.transformer.forward(&[self.embed_suffix(state, prior, x, rho)?], Some(cache))?;
        self.head(out.hidden[0].as_ref())
    }

    /// Velocity from one joint forward of prefix and action block (training; parity reference).
    pub fn velocity_full(&self, obs: &Observation, x: &Tensor, rho: &Tensor) -> Result<Tensor> {
        Ok(self.forward_full(obs, x, rho)?.0)
    }

    /// One joint forward of prefix, world tokens (UniMPA) and action block:
    /// (velocity [B, K, D], Z_tr [B, N_w, w] when there is a World Expert).
    pub fn forward_full(&self, obs: &Observation, x: &Tensor, rho: &Tensor) -> Result<(Tensor, Option<Tensor>)> {
        let p = self.forward_parts(obs, x, rho)?;
        Ok((p.velocity, p.z_tr))
    }

    /// [`forward_full`](Self::forward_full) plus the vision tower's tokens.
    pub fn forward_parts(&self, obs: &Observation, x: &Tensor, rho: &Tensor) -> Result<ForwardParts> {
        let (prefix, vision) = self.embed_prefix_parts(obs)?;
        let mut inputs = vec![prefix];
        if let Some(w) = self.embed_world(obs.batch()?)? {
            inputs.push(w);
        }
        inputs.push(self.embed_suffix(&obs.state, obs.prior.as_ref(), x, rho)?);
        let out = self.transformer.forward(&inputs, None)?;
        let n = out.hidden.len();
        let z_tr = if n == 3 { out.hidden[1].clone() } else { None };
        Ok(ForwardParts { velocity: self.head(out.hidden[n - 1].as_ref())?, z_tr, vision })
    }

    fn euler(&self, noise: &Tensor, mut velocity: impl FnMut(&Tensor, &Tensor) -> Result<Tensor>) -> Result<Tensor> {
        let n = self.cfg.denoise_steps;
        let b = noise.dim(0)?;
        let dt = 1.0 / n as f64;
        let mut x = noise.clone();
        for i in 0..n {
            let rho = Tensor::full((1.0 - i as f64 * dt) as f32, b, noise.device())?;
            let v = velocity(&x, &rho)?;
            x = (x - (v * dt)?)?;
        }
        Ok(x)
    }

    /// A_t from noise by `denoise_steps` Euler steps, reading `cache` every step.
    pub fn sample(&self, cache: &KvCache, state: &Tensor, noise: &Tensor) -> Result<Tensor> {
        self.sample_with_prior(cache, state, None, noise)
    }

    /// [`sample`](Self::sample) with the action prior P_a [B, K, D] as a
    /// condition at every step (`prior_condition`; the source stays `noise`).
    /// Runs the preallocated path ([`DenoisePlan`](crate::denoise_plan::DenoisePlan)) where it
    /// applies (fused kernels on, CPU f32, adaRMS time): the chunk of
    /// [`sample_with_prior_ops`](Self::sample_with_prior_ops) to rounding (its products and
    /// softmax sum in another order; `model/tests/policy.rs` bounds the difference).
    pub fn sample_with_prior(&self, cache: &KvCache, state: &Tensor, prior: Option<&Tensor>, noise: &Tensor) -> Result<Tensor> {
        self.sample_with_layout(None, cache, state, prior, noise)
    }

    /// [`sample_with_prior`](Self::sample_with_prior) with the action expert's weights already
    /// packed for the plan (`layout`, built once from this policy while its weights stay as
    /// they are: the flow-denoiser after loading); `None` packs them for this plan.
    pub fn sample_with_layout(
        &self,
        layout: Option<&crate::denoise_plan::ExpertLayout>,
        cache: &KvCache,
        state: &Tensor,
        prior: Option<&Tensor>,
        noise: &Tensor,
    ) -> Result<Tensor> {
        use crate::denoise_plan::DenoisePlan;
        let b = noise.dim(0)?;
        let plan = match layout {
            Some(l) => DenoisePlan::with_layout(self, l, cache, state, prior, b)?,
            None => DenoisePlan::new(self, cache, state, prior, b)?,
        };
        match plan {
            Some(mut plan) => plan.sample(noise),
            None => self.sample_with_prior_ops(cache, state, prior, noise),
        }
    }

    /// The same integration as candle ops: every step through [`velocity_with_prior`](Self::velocity_with_prior).
    pub fn sample_with_prior_ops(
        &self,
        cache: &KvCache,
        state: &Tensor,
        prior: Option<&Tensor>,
        noise: &Tensor,
    ) -> Result<Tensor> {
        self.euler(noise, |x, rho| self.velocity_with_prior(cache, state, prior, x, rho))
    }

    /// The same integration recomputing the whole forward at every step (reference / benchmark).
    pub fn sample_uncached(&self, obs: &Observation, noise: &Tensor) -> Result<Tensor> {
        self.euler(noise, |x, rho| self.velocity_full(obs, x, rho))
    }

    /// Flow-matching loss (Eq. action_flow_loss): `|| v(x_rho, rho) - (eps - A) ||^2`, mean over
    /// batch, chunk and action dims. `actions`, `noise` [B, K, D]; `rho` [B].
    pub fn flow_loss(&self, obs: &Observation, actions: &Tensor, noise: &Tensor, rho: &Tensor) -> Result<Tensor> {
        Ok(self.unimpa_loss(obs, actions, noise, rho, None)?.0)
    }

    /// Stage-2 terms: (L_act, L_lat). `noise` is the flow source (eps, or
    /// eps + lambda_p P_a for prototype-biased flow); with `future` V-JEPA
    /// features [B, V, N_v, d_f] of the frame at t + Delta, L_lat = the mean
    /// squared error of h_lat(Z_tr) to them (stop-gradient targets).
    pub fn unimpa_loss(
        &self,
        obs: &Observation,
        actions: &Tensor,
        noise: &Tensor,
        rho: &Tensor,
        future: Option<&Tensor>,
    ) -> Result<(Tensor, Option<Tensor>)> {
        let t = self.unimpa_terms(obs, actions, noise, rho, future)?;
        Ok((t.l_act, t.l_lat))
    }

    /// [`unimpa_loss`](Self::unimpa_loss) plus Z_tr and F_hat, which the pixel
    /// head and the trigger gate read.
    pub fn unimpa_terms(
        &self,
        obs: &Observation,
        actions: &Tensor,
        noise: &Tensor,
        rho: &Tensor,
        future: Option<&Tensor>,
    ) -> Result<Stage2Terms> {
        let r = rho.reshape((rho.dim(0)?, 1, 1))?;
        let x = (noise.broadcast_mul(&r)? + actions.broadcast_mul(&(r.neg()? + 1.0)?)?)?;
        let u = (noise - actions)?;
        let ForwardParts { velocity: v, z_tr: z, vision } = self.forward_parts(obs, &x, rho)?;
        let l_act = (v - u)?.sqr()?.mean_all()?;
        let f_hat = match &z {
            Some(z) if future.is_some() => Some(self.latent(z)?),
            _ => None,
        };
        let l_lat = match (future, &f_hat) {
            (Some(f), Some(fh)) => Some((fh - f.detach())?.sqr()?.mean_all()?),
            (Some(_), None) => candle_core::bail!("L_lat needs a World Expert (a unimpa-* preset)"),
            (None, _) => None,
        };
        Ok(Stage2Terms { l_act, l_lat, z_tr: z, f_hat, vision })
    }
}
