//! Transition-aligned bidirectional memory (paper Sec. "Transition-Aligned
//! Bidirectional Memory Pretraining"): the key encoders psi_v / psi_a, the
//! stateful Vision- and Action-Mamba value streams, cross-stream grounding,
//! the fusions Phi_v / Phi_a, the future decoders D_v / D_a, the stage-1
//! objective L_bank = L_rec + lambda_ret L_ret + lambda_pair L_pair, and the
//! Action Proposer h_prior of "Action-Manifold Prototype Refinement".
//!
//! Shapes, for `B` sequences of `T` consecutive timesteps (a TBPTT window):
//! V-JEPA features `[B, T, V, N_v, d_f]`, image patches `[B, T, V, T_v, 3 p^2]`
//! (pixels in [0, 1], `T_v = (image / p)^2` temporal tokens per view), action
//! history `H_t` `[B, T, M, D]` (normalised; zero before the episode start).
//! Each timestep of each sequence is one memory entry.
//!
//! The Mamba streams run along time: each of the `T_v` patch positions (and
//! each of the `M` history slots) is its own recurrent channel, so a value
//! token at `t` summarises that token's whole episode history (Eq.
//! visual_mamba: `(S_t, h_t) = Mamba(Patch(I_t), h_{t-1})`).

use crate::mamba::{Mamba, MambaConfig, State};
use crate::nn::{gelu_tanh, linear, Linear};
use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryConfig {
    /// Camera views `U`, in the order of the feature cache.
    pub views: usize,
    /// V-JEPA tokens per view `N_v` and their width `d_f`.
    pub feature_tokens: usize,
    pub feature_dim: usize,
    /// Memory width `d_m`.
    pub d_m: usize,
    /// Square image side fed to the Vision-Mamba and its patch side `p`.
    pub image_size: usize,
    pub patch_size: usize,
    pub action_dim: usize,
    /// Action history length `M` and chunk length `K`.
    pub history: usize,
    pub chunk: usize,
    /// Heads of the cross-stream grounding attention.
    pub heads: usize,
    pub mamba_layers: usize,
    pub d_state: usize,
    /// Retrieval temperature tau and cross-modal pairing temperature tau_c.
    pub tau: f64,
    pub tau_pair: f64,
    /// Maximum causal history of the fine retrieval stage.
    pub causal_history: usize,
    /// Future offset Delta of the reconstruction targets.
    pub horizon: usize,
}

impl MemoryConfig {
    /// Paper Supp. "Model configuration": d_m 512 (1408 -> 512 keys), 2-layer
    /// Mamba with state 16, 32x32 patches -> 64 temporal tokens per view
    /// (256 px), 8-head fusion, tau 0.1, causal history 32, K = M = 10.
    pub fn paper() -> Self {
        Self {
            views: 2,
            feature_tokens: 16,
            feature_dim: 1408,
            d_m: 512,
            image_size: 256,
            patch_size: 32,
            action_dim: 7,
            history: 10,
            chunk: 10,
            heads: 8,
            mamba_layers: 2,
            d_state: 16,
            tau: 0.1,
            tau_pair: 0.1,
            causal_history: 32,
            horizon: 10,
        }
    }

    /// CPU size for the built-in benchmark: the shipped `vjepa-small` features
    /// (16 x 128), 64 px views in 8 px patches (still 64 temporal tokens).
    pub fn small() -> Self {
        Self { feature_dim: 128, d_m: 64, image_size: 64, patch_size: 8, action_dim: 4, heads: 4, horizon: 5, ..Self::paper() }
    }

    pub fn tiny() -> Self {
        Self {
            feature_tokens: 4,
            feature_dim: 16,
            d_m: 16,
            image_size: 16,
            patch_size: 4,
            action_dim: 4,
            history: 4,
            chunk: 4,
            heads: 2,
            mamba_layers: 1,
            d_state: 4,
            causal_history: 8,
            horizon: 2,
            ..Self::paper()
        }
    }

    pub fn preset(name: &str) -> anyhow::Result<Self> {
        match name {
            "paper" => Ok(Self::paper()),
            "small" => Ok(Self::small()),
            "tiny" => Ok(Self::tiny()),
            other => anyhow::bail!("memory preset '{other}': expected one of paper, small, tiny"),
        }
    }

    /// Temporal tokens per view `T_v`.
    pub fn visual_tokens(&self) -> usize {
        let g = self.image_size / self.patch_size.max(1);
        g * g
    }

    pub fn patch_dim(&self) -> usize {
        3 * self.patch_size * self.patch_size
    }

    pub fn mamba(&self) -> MambaConfig {
        MambaConfig { d_model: self.d_m, n_layer: self.mamba_layers, d_state: self.d_state, expand: 2, d_conv: 4, dt_rank: 0 }
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        let pos = [
            ("views", self.views),
            ("feature_tokens", self.feature_tokens),
            ("feature_dim", self.feature_dim),
            ("d_m", self.d_m),
            ("patch_size", self.patch_size),
            ("action_dim", self.action_dim),
            ("history", self.history),
            ("chunk", self.chunk),
            ("heads", self.heads),
            ("mamba_layers", self.mamba_layers),
            ("d_state", self.d_state),
            ("causal_history", self.causal_history),
        ];
        if let Some((k, _)) = pos.iter().find(|(_, v)| *v == 0) {
            anyhow::bail!("memory config: '{k}' must be positive");
        }
        if self.image_size == 0 || self.image_size % self.patch_size != 0 {
            anyhow::bail!(
                "memory config: image_size {} must be a positive multiple of patch_size {}",
                self.image_size,
                self.patch_size
            );
        }
        if self.d_m % self.heads != 0 {
            anyhow::bail!("memory config: d_m {} must be divisible by heads {}", self.d_m, self.heads);
        }
        if !(self.tau > 0.0 && self.tau_pair > 0.0) {
            anyhow::bail!("memory config: tau {} and tau_pair {} must be positive", self.tau, self.tau_pair);
        }
        Ok(())
    }
}

/// Two dense layers with tanh-GELU between them.
#[derive(Debug, Clone)]
pub struct Mlp {
    fc1: Linear,
    fc2: Linear,
}

impl Mlp {
    pub fn new(i: usize, h: usize, o: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { fc1: linear(i, h, true, vb.pp("fc1"))?, fc2: linear(h, o, true, vb.pp("fc2"))? })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&gelu_tanh(&self.fc1.forward(x)?)?)
    }
}

/// Multi-head cross-attention `Attn(queries, context)` (Eqs. visual_value, action_value).
#[derive(Debug, Clone)]
pub struct CrossAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    heads: usize,
}

impl CrossAttention {
    pub fn new(dim: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            q: linear(dim, dim, true, vb.pp("q_proj"))?,
            k: linear(dim, dim, true, vb.pp("k_proj"))?,
            v: linear(dim, dim, true, vb.pp("v_proj"))?,
            o: linear(dim, dim, true, vb.pp("o_proj"))?,
            heads,
        })
    }

    /// `x` `[N, Tq, d]` attends to `ctx` `[N, Tk, d]` -> `[N, Tq, d]`.
    pub fn forward(&self, x: &Tensor, ctx: &Tensor) -> Result<Tensor> {
        let (n, tq, d) = x.dims3()?;
        let tk = ctx.dim(1)?;
        let (h, hd) = (self.heads, d / self.heads);
        let split = |t: Tensor, len: usize| t.reshape((n, len, h, hd))?.transpose(1, 2)?.contiguous();
        let q = split(self.q.forward(x)?, tq)?;
        let k = split(self.k.forward(ctx)?, tk)?;
        let v = split(self.v.forward(ctx)?, tk)?;
        let att = (q.matmul(&k.t()?)? / (hd as f64).sqrt())?;
        let att = crate::fused::softmax_last_dim(&att)?;
        let y = att.matmul(&v)?.transpose(1, 2)?.reshape((n, tq, d))?;
        self.o.forward(&y)
    }
}

/// `x / |x|` over the last dim.
pub fn l2_normalize(x: &Tensor) -> Result<Tensor> {
    x.broadcast_div(&(x.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?)
}

/// Per-view visual stream: psi_v, Patch + Vision-Mamba, grounding, Phi_v, D_v.
#[derive(Debug, Clone)]
struct VisualStream {
    key_proj: Linear,
    patch_embed: Linear,
    pos: Tensor,
    mamba: Mamba,
    ground: CrossAttention,
    fuse: Mlp,
    decoder: Mlp,
}

#[derive(Debug, Clone)]
struct ActionStream {
    key_in: Linear,
    key_pos: Tensor,
    key_out: Linear,
    mamba: Mamba,
    ground: CrossAttention,
    fuse: Mlp,
    decoder: Mlp,
}

/// The recurrent state carried between TBPTT windows: one Mamba state per
/// view (batch `B * T_v`) and the action stream's (batch `B * M`).
#[derive(Debug, Clone)]
pub struct MemoryState {
    pub visual: Vec<State>,
    pub action: State,
}

impl MemoryState {
    pub fn detach(&self) -> Self {
        Self { visual: self.visual.iter().map(State::detach).collect(), action: self.action.detach() }
    }
}

/// Keys and values of every entry of a window.
#[derive(Debug, Clone)]
pub struct Encoded {
    /// Visual keys k_v `[B, T, V, d_m]` (unit norm; Eq. visual_key).
    pub keys_v: Tensor,
    /// Action keys k_a `[B, T, d_m]` (Eq. action_key).
    pub keys_a: Tensor,
    /// Visual values u_v `[B, T, V, T_v, d_m]` (Eq. visual_value).
    pub values_v: Tensor,
    /// Action values u_a `[B, T, M, d_m]` (Eq. action_value).
    pub values_a: Tensor,
}

/// Inputs of a window (see the module doc for shapes).
#[derive(Debug, Clone)]
pub struct Window {
    pub features: Tensor,
    pub patches: Tensor,
    pub history: Tensor,
}

/// The frozen-after-stage-1 memory encoders and decoders.
#[derive(Debug, Clone)]
pub struct MemoryEncoders {
    pub cfg: MemoryConfig,
    visual: Vec<VisualStream>,
    action: ActionStream,
}

impl MemoryEncoders {
    pub fn new(cfg: &MemoryConfig, vb: VarBuilder) -> Result<Self> {
        let (dm, tv) = (cfg.d_m, cfg.visual_tokens());
        let mcfg = cfg.mamba();
        let mut visual = Vec::with_capacity(cfg.views);
        for v in 0..cfg.views {
            let vb = vb.pp(format!("visual.{v}"));
            visual.push(VisualStream {
                key_proj: linear(cfg.feature_dim, dm, true, vb.pp("key_proj"))?,
                patch_embed: linear(cfg.patch_dim(), dm, true, vb.pp("patch_embed"))?,
                pos: vb.get_with_hints((tv, dm), "position_embedding", candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 })?,
                mamba: Mamba::new(&mcfg, vb.pp("mamba"))?,
                ground: CrossAttention::new(dm, cfg.heads, vb.pp("ground"))?,
                fuse: Mlp::new(2 * dm, dm, dm, vb.pp("fuse"))?,
                decoder: Mlp::new(dm, dm, cfg.patch_dim(), vb.pp("decoder"))?,
            });
        }
        let vb = vb.pp("action");
        let action = ActionStream {
            key_in: linear(cfg.action_dim, dm, true, vb.pp("key_in"))?,
            key_pos: vb.get_with_hints(
                (cfg.history, dm),
                "position_embedding",
                candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 },
            )?,
            key_out: linear(dm, dm, true, vb.pp("key_out"))?,
            mamba: Mamba::new(&mcfg, vb.pp("mamba"))?,
            ground: CrossAttention::new(dm, cfg.heads, vb.pp("ground"))?,
            fuse: Mlp::new(2 * dm, dm, dm, vb.pp("fuse"))?,
            decoder: Mlp::new(dm, dm, cfg.chunk * cfg.action_dim, vb.pp("decoder"))?,
        };
        Ok(Self { cfg: cfg.clone(), visual, action })
    }

    /// psi_v^nu: V-JEPA tokens `[.., N_v, d_f]` of view `v` -> memory tokens P^nu `[.., N_v, d_m]`.
    pub fn visual_tokens(&self, v: usize, features: &Tensor) -> Result<Tensor> {
        self.visual[v].key_proj.forward(&features.contiguous()?)
    }

    /// g_v (Eqs. visual_key, visual_memory_query): unit key `[.., d_m]` of view `v`.
    pub fn visual_key(&self, v: usize, features: &Tensor) -> Result<Tensor> {
        l2_normalize(&self.visual_tokens(v, features)?.mean(D::Minus2)?)
    }

    /// psi_a: history `[.., M, D]` -> P^a `[.., M, d_m]` (a per-slot MLP with slot
    /// positions, so the pooled key still sees the order of the actions).
    pub fn action_tokens(&self, history: &Tensor) -> Result<Tensor> {
        let a = &self.action;
        let h = crate::fused::add_trailing(&a.key_in.forward(&history.contiguous()?)?, &a.key_pos)?;
        a.key_out.forward(&gelu_tanh(&h)?)
    }

    /// g_a (Eqs. action_key, action_memory_query): unit key `[.., d_m]`.
    pub fn action_key(&self, history: &Tensor) -> Result<Tensor> {
        l2_normalize(&self.action_tokens(history)?.mean(D::Minus2)?)
    }

    pub fn zero_state(&self, b: usize, dev: &candle_core::Device) -> Result<MemoryState> {
        let m = self.cfg.mamba();
        let tv = self.cfg.visual_tokens();
        Ok(MemoryState {
            visual: (0..self.cfg.views).map(|_| State::zeros(&m, b * tv, DType::F32, dev)).collect::<Result<_>>()?,
            action: State::zeros(&m, b * self.cfg.history, DType::F32, dev)?,
        })
    }

    /// Runs a stateful Mamba along time over `x` `[B, T, n, d]`, each of the
    /// `n` tokens its own channel. `temporal = false` gives every timestep a
    /// fresh zero state (the "w/o temporal modeling" ablation).
    fn along_time(m: &Mamba, x: &Tensor, state: Option<&State>, temporal: bool) -> Result<(Tensor, Option<State>)> {
        let (b, t, n, d) = x.dims4()?;
        if !temporal {
            let (y, _) = m.forward_seq(&x.reshape((b * t * n, 1, d))?, None)?;
            return Ok((y.reshape((b, t, n, d))?, None));
        }
        let seq = x.transpose(1, 2)?.contiguous()?.reshape((b * n, t, d))?;
        let (y, s) = m.forward_seq(&seq, state)?;
        Ok((y.reshape((b, n, t, d))?.transpose(1, 2)?.contiguous()?, Some(s)))
    }

    /// Keys and values of every entry of a window, from `state` (zeros when
    /// `None`); returns the state after the window's last step.
    pub fn forward(&self, w: &Window, state: Option<&MemoryState>, temporal: bool) -> Result<(Encoded, MemoryState)> {
        let cfg = &self.cfg;
        let (b, t, nv, _, _) = w.features.dims5()?;
        if nv != cfg.views {
            candle_core::bail!("memory window has {nv} views, the config {}", cfg.views);
        }
        let (dm, tv, m) = (cfg.d_m, cfg.visual_tokens(), cfg.history);
        let bt = b * t;
        let zero;
        let state = match state {
            Some(s) => s,
            None => {
                zero = self.zero_state(b, w.features.device())?;
                &zero
            }
        };
        let mut new_state = MemoryState { visual: Vec::new(), action: state.action.clone() };
        let mut keys_v = Vec::new();
        let mut p_v = Vec::new();
        let mut s_v = Vec::new();
        for (v, vs) in self.visual.iter().enumerate() {
            let p = self.visual_tokens(v, &w.features.narrow(2, v, 1)?.squeeze(2)?.contiguous()?)?; // [B, T, N_v, dm]
            keys_v.push(l2_normalize(&p.mean(2)?)?);
            let x = vs.patch_embed.forward(&w.patches.narrow(2, v, 1)?.squeeze(2)?.contiguous()?)?;
            let x = crate::fused::add_trailing(&x, &vs.pos)?;
            let (s, st) = Self::along_time(&vs.mamba, &x, state.visual.get(v), temporal)?;
            new_state.visual.push(st.unwrap_or_else(|| state.visual[v].clone()));
            p_v.push(p.reshape((bt, cfg.feature_tokens, dm))?);
            s_v.push(s.reshape((bt, tv, dm))?);
        }
        let p_a = self.action_tokens(&w.history.contiguous()?)?; // [B, T, M, dm]
        let keys_a = l2_normalize(&p_a.mean(2)?)?;
        let (s_a, st) = Self::along_time(&self.action.mamba, &p_a, Some(&state.action), temporal)?;
        if let Some(st) = st {
            new_state.action = st;
        }
        let s_a = s_a.reshape((bt, m, dm))?;
        let p_a = p_a.reshape((bt, m, dm))?;
        // Eq. visual_value: R_v = Attn(S_v, [S_a, P_v]); u_v = Phi_v([S_v, R_v]).
        let mut values_v = Vec::new();
        for (v, vs) in self.visual.iter().enumerate() {
            let ctx = Tensor::cat(&[&s_a, &p_v[v]], 1)?;
            let r = vs.ground.forward(&s_v[v], &ctx)?;
            values_v.push(vs.fuse.forward(&Tensor::cat(&[&s_v[v], &r], D::Minus1)?)?);
        }
        // Eq. action_value: R_a = Attn(S_a, [S_v^1 .. S_v^V, P_a]); u_a = Phi_a([S_a, R_a]).
        let mut ctx: Vec<&Tensor> = s_v.iter().collect();
        ctx.push(&p_a);
        let r_a = self.action.ground.forward(&s_a, &Tensor::cat(&ctx, 1)?)?;
        let values_a = self.action.fuse.forward(&Tensor::cat(&[&s_a, &r_a], D::Minus1)?)?;
        Ok((
            Encoded {
                keys_v: Tensor::stack(&keys_v, 2)?,
                keys_a,
                values_v: Tensor::stack(&values_v, 1)?.reshape((b, t, cfg.views, tv, dm))?,
                values_a: values_a.reshape((b, t, m, dm))?,
            },
            new_state,
        ))
    }

    /// D_v^nu: values `[.., T_v, d_m]` -> predicted patches `[.., T_v, 3 p^2]`.
    pub fn decode_visual(&self, v: usize, u: &Tensor) -> Result<Tensor> {
        self.visual[v].decoder.forward(u)
    }

    /// D_a: values `[N, M, d_m]` -> predicted chunk `[N, K, D]` (from the token mean).
    pub fn decode_action(&self, u: &Tensor) -> Result<Tensor> {
        let n = u.dim(0)?;
        self.action.decoder.forward(&u.mean(1)?)?.reshape((n, self.cfg.chunk, self.cfg.action_dim))
    }
}

/// Which candidates a query may retrieve in the simulated retrieval.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Candidates {
    /// Every other entry of the batch (`i not in C(i)`, the paper's rule).
    #[default]
    AllButSelf,
    /// Only entries of other sequences (as at deployment, where the running
    /// episode is not yet in the bank).
    OtherSequences,
}

/// Soft-retrieval weights omega (Eq. soft_retrieval) of `keys` `[N, d]` over
/// the candidates: `[N, N]`, rows summing to 1, zero outside C(i).
/// `seq[i]` names the sequence of entry `i` (for [`Candidates::OtherSequences`]).
pub fn soft_retrieval_weights(keys: &Tensor, tau: f64, seq: &[usize], cand: Candidates) -> Result<Tensor> {
    let n = keys.dim(0)?;
    if seq.len() != n {
        candle_core::bail!("soft retrieval: {} sequence ids for {n} entries", seq.len());
    }
    let mut mask = vec![0f32; n * n];
    for i in 0..n {
        for j in 0..n {
            let excluded = i == j || (cand == Candidates::OtherSequences && seq[i] == seq[j]);
            if excluded {
                mask[i * n + j] = -1e9;
            }
        }
    }
    let mask = Tensor::from_vec(mask, (n, n), keys.device())?;
    let sims = (keys.matmul(&keys.t()?)? / tau)?;
    candle_core::Tensor::broadcast_add(&sims, &mask).and_then(|s| crate::fused::softmax_last_dim(&s))
}

fn logsumexp_rows(x: &Tensor) -> Result<Tensor> {
    let m = x.max_keepdim(D::Minus1)?.detach();
    (x.broadcast_sub(&m)?.exp()?.sum_keepdim(D::Minus1)?.log()? + m)?.squeeze(D::Minus1)
}

/// Bidirectional InfoNCE with the aligned pair (i, i) positive (Eq.
/// cross_modal_pairing, one view): `(L_{v->a} + L_{a->v}) / 2`.
pub fn info_nce(zv: &Tensor, za: &Tensor, tau: f64) -> Result<Tensor> {
    let n = zv.dim(0)?;
    let s = (zv.matmul(&za.t()?)? / tau)?; // [N, N]
    let eye = Tensor::eye(n, DType::F32, zv.device())?;
    let diag = (&s * &eye)?.sum(D::Minus1)?;
    let v2a = (logsumexp_rows(&s)? - &diag)?.mean_all()?;
    let a2v = (logsumexp_rows(&s.t()?)? - &diag)?.mean_all()?;
    (v2a + a2v)? / 2.0
}

/// Stage-1 objective switches: the paper's ablation rows of Tab.
/// ablation_memory_pretraining and ablation_temporal_retrieval.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Objective {
    /// `future` (I_{t+Delta}, A_t) or `current` (I_t and the executed history):
    /// "current-state reconstruction".
    pub target: Target,
    pub visual_recon: bool,
    pub action_recon: bool,
    /// Values with Mamba state carried along the episode (false: "w/o temporal modeling").
    pub temporal: bool,
    pub lambda_a: f64,
    pub lambda_ret: f64,
    pub lambda_ra: f64,
    /// 0 = "w/o pairing objective".
    pub lambda_pair: f64,
    pub candidates: Candidates,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Target {
    #[default]
    Future,
    Current,
}

impl Default for Objective {
    /// Paper Supp. Table training_configuration: weights (1, 1, 0.5).
    fn default() -> Self {
        Self {
            target: Target::Future,
            visual_recon: true,
            action_recon: true,
            temporal: true,
            lambda_a: 1.0,
            lambda_ret: 1.0,
            lambda_ra: 1.0,
            lambda_pair: 0.5,
            candidates: Candidates::AllButSelf,
        }
    }
}

/// Reconstruction targets of a window: patches `[B, T, V, T_v, 3 p^2]` and
/// chunks `[B, T, K, D]` (chosen by [`Objective::target`] in the data loader).
#[derive(Debug, Clone)]
pub struct Targets {
    pub patches: Tensor,
    pub actions: Tensor,
}

/// The terms of L_bank (scalars), and the total to backpropagate.
#[derive(Debug, Clone)]
pub struct BankLoss {
    pub total: Tensor,
    pub rec: f32,
    pub ret: f32,
    pub pair: f32,
    /// L1 of D_v(u_v) and D_a(u_a) alone (also when they are switched off).
    pub rec_visual: f32,
    pub rec_action: f32,
    pub ret_visual: f32,
    pub ret_action: f32,
}

fn scalar(t: &Tensor) -> Result<f32> {
    t.to_dtype(DType::F32)?.to_scalar::<f32>()
}

/// L_bank for one window (Eqs. soft_retrieval .. cross_modal_pairing).
pub fn bank_loss(enc: &MemoryEncoders, e: &Encoded, tgt: &Targets, obj: &Objective) -> Result<BankLoss> {
    let cfg = &enc.cfg;
    let (b, t, nv, tv, dm) = e.values_v.dims5()?;
    let n = b * t;
    let seq: Vec<usize> = (0..n).map(|i| i / t).collect();
    let pd = cfg.patch_dim();
    let (k, d, m) = (cfg.chunk, cfg.action_dim, cfg.history);
    let zero = Tensor::zeros((), DType::F32, e.values_v.device())?;
    let (mut rec_v, mut ret_v, mut pair) = (zero.clone(), zero.clone(), zero.clone());
    let ua = e.values_a.reshape((n, m, dm))?;
    let za = l2_normalize(&ua.mean(1)?)?;
    for v in 0..nv {
        let uv = e.values_v.narrow(2, v, 1)?.reshape((n, tv, dm))?;
        let target = tgt.patches.narrow(2, v, 1)?.reshape((n, tv, pd))?;
        rec_v = (rec_v + (enc.decode_visual(v, &uv)? - &target)?.abs()?.mean_all()?)?;
        let w = soft_retrieval_weights(&e.keys_v.narrow(2, v, 1)?.reshape((n, dm))?, cfg.tau, &seq, obj.candidates)?;
        let ubar = w.matmul(&uv.reshape((n, tv * dm))?)?.reshape((n, tv, dm))?;
        ret_v = (ret_v + (enc.decode_visual(v, &ubar)? - &target)?.abs()?.mean_all()?)?;
        // Eq. value_pair_pooling.
        let zv = l2_normalize(&uv.mean(1)?)?;
        pair = (pair + info_nce(&zv, &za, cfg.tau_pair)?)?;
    }
    let pair = (pair / nv as f64)?;
    let target_a = tgt.actions.reshape((n, k, d))?;
    let rec_a = (enc.decode_action(&ua)? - &target_a)?.abs()?.mean_all()?;
    let w = soft_retrieval_weights(&e.keys_a.reshape((n, dm))?, cfg.tau, &seq, obj.candidates)?;
    let ubar_a = w.matmul(&ua.reshape((n, m * dm))?)?.reshape((n, m, dm))?;
    let ret_a = (enc.decode_action(&ubar_a)? - &target_a)?.abs()?.mean_all()?;
    let on = |x: bool| if x { 1.0 } else { 0.0 };
    let rec = ((&rec_v * on(obj.visual_recon))? + (&rec_a * (obj.lambda_a * on(obj.action_recon)))?)?;
    let ret = ((&ret_v * on(obj.visual_recon))? + (&ret_a * (obj.lambda_ra * on(obj.action_recon)))?)?;
    let total = ((&rec + (&ret * obj.lambda_ret)?)? + (&pair * obj.lambda_pair)?)?;
    Ok(BankLoss {
        rec: scalar(&rec)?,
        ret: scalar(&ret)?,
        pair: scalar(&pair)?,
        rec_visual: scalar(&rec_v)?,
        rec_action: scalar(&rec_a)?,
        ret_visual: scalar(&ret_v)?,
        ret_action: scalar(&ret_a)?,
        total,
    })
}

/// The Action Proposer (Sec. "Action-Manifold Prototype Refinement"):
/// `P_a = h_prior([phi_prev(H_t), mean(u_bar_a)])` `[N, K, D]`, in the
/// normalised action space of the memory's statistics.
#[derive(Debug, Clone)]
pub struct ActionProposer {
    phi_prev: Linear,
    h_prior: Mlp,
    k: usize,
    d: usize,
}

impl ActionProposer {
    pub fn new(cfg: &MemoryConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            phi_prev: linear(cfg.history * cfg.action_dim, cfg.d_m, true, vb.pp("phi_prev"))?,
            h_prior: Mlp::new(2 * cfg.d_m, cfg.d_m, cfg.chunk * cfg.action_dim, vb.pp("h_prior"))?,
            k: cfg.chunk,
            d: cfg.action_dim,
        })
    }

    /// `history` `[N, M, D]`, retrieved `u_bar_a` `[N, M, d_m]` -> `[N, K, D]`.
    pub fn forward(&self, history: &Tensor, ubar_a: &Tensor) -> Result<Tensor> {
        let n = history.dim(0)?;
        let h = gelu_tanh(&self.phi_prev.forward(&history.flatten_from(1)?)?)?;
        let x = Tensor::cat(&[&h, &ubar_a.mean(1)?], D::Minus1)?;
        self.h_prior.forward(&x)?.reshape((n, self.k, self.d))
    }
}

/// Everything stage 1 trains under one VarBuilder: `memory.*` and `proposer.*`.
#[derive(Debug, Clone)]
pub struct MemoryModel {
    pub encoders: MemoryEncoders,
    pub proposer: ActionProposer,
}

impl MemoryModel {
    pub fn new(cfg: &MemoryConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self { encoders: MemoryEncoders::new(cfg, vb.pp("memory"))?, proposer: ActionProposer::new(cfg, vb.pp("proposer"))? })
    }

    /// The proposer's L1 loss on a window, trained on the frozen (detached)
    /// retrieval of other sequences' action values, as at deployment.
    pub fn proposer_loss(&self, e: &Encoded, history: &Tensor, target_actions: &Tensor) -> Result<Tensor> {
        let cfg = &self.encoders.cfg;
        let (b, t, m, dm) = e.values_a.dims4()?;
        let n = b * t;
        let seq: Vec<usize> = (0..n).map(|i| i / t).collect();
        let cand = if b > 1 { Candidates::OtherSequences } else { Candidates::AllButSelf };
        let w = soft_retrieval_weights(&e.keys_a.reshape((n, dm))?.detach(), cfg.tau, &seq, cand)?;
        let ubar = w.matmul(&e.values_a.reshape((n, m * dm))?.detach())?.reshape((n, m, dm))?;
        let p = self.proposer.forward(&history.reshape((n, m, cfg.action_dim))?, &ubar)?;
        (p - target_actions.reshape((n, cfg.chunk, cfg.action_dim))?)?.abs()?.mean_all()
    }
}
