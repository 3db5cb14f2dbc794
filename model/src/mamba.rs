//! A trainable, stateful Mamba-1 (selective SSM) stack for the memory
//! streams (paper Eqs. visual_mamba, action_mamba; `paper`: 2 layers, state
//! dim 16). candle-transformers' `mamba.rs` runs one step at a time and has
//! no training path; this one has both:
//!
//! - [`Mamba::forward_seq`]: a whole sequence `[B, L, D]` from an optional
//!   initial [`State`], differentiable end to end (for truncated BPTT over
//!   short windows: the caller detaches the returned state between windows);
//! - [`Mamba::step`]: one token `[B, D]` updating a `&mut State` in place,
//!   for online use. The two agree numerically (tested).
//!
//! Block (Gu & Dao, Mamba-1), keys as in candle-transformers / HF
//! `state-spaces/mamba`: `layers.{i}.norm` (RMSNorm), `layers.{i}.mixer.{in_proj,
//! conv1d, x_proj, dt_proj, A_log, D, out_proj}`, `norm_f`:
//! `x, z = in_proj(u)`; `x = silu(causal depthwise conv(x))`;
//! `dt, B, C = x_proj(x)`; `dt = softplus(dt_proj(dt))`; `A = -exp(A_log)`;
//! `h_t = exp(dt_t A) h_{t-1} + dt_t B_t x_t`, `y_t = C_t h_t + D x_t`;
//! `out = out_proj(y * silu(z))`, added to the residual stream.

use crate::nn::{linear, Linear};
use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MambaConfig {
    pub d_model: usize,
    pub n_layer: usize,
    pub d_state: usize,
    #[serde(default = "default_expand")]
    pub expand: usize,
    #[serde(default = "default_conv")]
    pub d_conv: usize,
    /// `dt` projection rank; 0 = `ceil(d_model / 16)` as in Mamba.
    #[serde(default)]
    pub dt_rank: usize,
}

fn default_expand() -> usize {
    2
}
fn default_conv() -> usize {
    4
}

impl MambaConfig {
    /// `paper`: d_m = 512, 2 layers, state dim 16.
    pub fn paper() -> Self {
        Self { d_model: 512, n_layer: 2, d_state: 16, expand: 2, d_conv: 4, dt_rank: 0 }
    }
    pub fn d_inner(&self) -> usize {
        self.expand * self.d_model
    }
    pub fn rank(&self) -> usize {
        if self.dt_rank == 0 {
            self.d_model.div_ceil(16)
        } else {
            self.dt_rank
        }
    }
}

/// Recurrent state of every layer: the last `d_conv - 1` conv inputs and the SSM state.
#[derive(Debug, Clone)]
pub struct State {
    /// Per layer `[B, d_conv - 1, d_inner]` (oldest first).
    pub conv: Vec<Tensor>,
    /// Per layer `[B, d_inner, d_state]`.
    pub ssm: Vec<Tensor>,
}

impl State {
    pub fn zeros(cfg: &MambaConfig, b: usize, dtype: DType, dev: &candle_core::Device) -> Result<Self> {
        let (di, n, k) = (cfg.d_inner(), cfg.d_state, cfg.d_conv);
        let conv = (0..cfg.n_layer).map(|_| Tensor::zeros((b, k - 1, di), dtype, dev)).collect::<Result<_>>()?;
        let ssm = (0..cfg.n_layer).map(|_| Tensor::zeros((b, di, n), dtype, dev)).collect::<Result<_>>()?;
        Ok(Self { conv, ssm })
    }

    /// The same values cut from the graph (truncated BPTT between windows).
    pub fn detach(&self) -> Self {
        Self { conv: self.conv.iter().map(Tensor::detach).collect(), ssm: self.ssm.iter().map(Tensor::detach).collect() }
    }
}

#[derive(Debug, Clone)]
struct Mixer {
    in_proj: Linear,
    conv_w: Tensor, // [d_inner, 1, d_conv]
    conv_b: Tensor, // [d_inner]
    x_proj: Linear,
    dt_proj: Linear,
    a_log: Tensor, // [d_inner, d_state]
    d: Tensor,     // [d_inner]
    out_proj: Linear,
}

#[derive(Debug, Clone)]
struct Layer {
    norm: crate::nn::RmsNorm,
    mixer: Mixer,
}

#[derive(Debug, Clone)]
pub struct Mamba {
    cfg: MambaConfig,
    layers: Vec<Layer>,
    norm_f: crate::nn::RmsNorm,
}

fn softplus(x: &Tensor) -> Result<Tensor> {
    // log(1 + e^x), stable for large x: max(x, 0) + log(1 + e^-|x|).
    let pos = x.relu()?;
    let neg_abs = x.abs()?.neg()?;
    pos + (neg_abs.exp()? + 1.0)?.log()?
}

impl Mamba {
    pub fn new(cfg: &MambaConfig, vb: VarBuilder) -> Result<Self> {
        let (dm, di, n, k, r) = (cfg.d_model, cfg.d_inner(), cfg.d_state, cfg.d_conv, cfg.rank());
        let mut layers = Vec::with_capacity(cfg.n_layer);
        for i in 0..cfg.n_layer {
            let lv = vb.pp(format!("layers.{i}"));
            let m = lv.pp("mixer");
            // A_log and the dt bias get their Mamba values from `init_ssm` (a VarBuilder hint
            // cannot hold per-element values); loaded checkpoints bring their own.
            let a_log = m.get_with_hints((di, n), "A_log", candle_nn::Init::Const(0.0))?;
            layers.push(Layer {
                norm: crate::nn::RmsNorm::new(dm, 1e-5, lv.pp("norm"))?,
                mixer: Mixer {
                    in_proj: linear(dm, 2 * di, false, m.pp("in_proj"))?,
                    conv_w: m.get_with_hints((di, 1, k), "conv1d.weight", candle_nn::Init::Uniform { lo: -0.5, up: 0.5 })?,
                    conv_b: m.get_with_hints(di, "conv1d.bias", candle_nn::Init::Const(0.0))?,
                    x_proj: linear(di, r + 2 * n, false, m.pp("x_proj"))?,
                    dt_proj: linear(r, di, true, m.pp("dt_proj"))?,
                    a_log,
                    d: m.get_with_hints(di, "D", candle_nn::Init::Const(1.0))?,
                    out_proj: linear(di, dm, false, m.pp("out_proj"))?,
                },
            });
        }
        Ok(Self { cfg: cfg.clone(), layers, norm_f: crate::nn::RmsNorm::new(dm, 1e-5, vb.pp("norm_f"))? })
    }

    pub fn config(&self) -> &MambaConfig {
        &self.cfg
    }

    /// `u` `[B, L, D]` from `state` (zeros when `None`) -> (outputs `[B, L, D]`, final state).
    pub fn forward_seq(&self, u: &Tensor, state: Option<&State>) -> Result<(Tensor, State)> {
        let (b, l, _) = u.dims3()?;
        let init = match state {
            Some(s) => s.clone(),
            None => State::zeros(&self.cfg, b, u.dtype(), u.device())?,
        };
        let k = self.cfg.d_conv;
        let mut h = u.clone();
        let mut out_state = State { conv: Vec::new(), ssm: Vec::new() };
        for (li, layer) in self.layers.iter().enumerate() {
            let m = &layer.mixer;
            let di = self.cfg.d_inner();
            let xz = m.in_proj.forward(&layer.norm.forward(&h)?)?;
            let x = xz.narrow(D::Minus1, 0, di)?;
            let z = xz.narrow(D::Minus1, di, di)?;
            // Causal depthwise conv: the previous K-1 inputs come from the state.
            let xp = Tensor::cat(&[&init.conv[li], &x], 1)?; // [B, K-1+L, di]
            let w = m.conv_w.reshape((di, k))?;
            let mut conv = m.conv_b.reshape((1, 1, di))?.broadcast_as((b, l, di))?.contiguous()?;
            for j in 0..k {
                let wj = w.narrow(1, j, 1)?.reshape((1, 1, di))?;
                conv = (conv + xp.narrow(1, j, l)?.broadcast_mul(&wj)?)?;
            }
            out_state.conv.push(xp.narrow(1, l, k - 1)?);
            let x = candle_nn::ops::silu(&conv)?;
            let (dt, bm, cm) = self.project(m, &x)?; // [B,L,di], [B,L,N], [B,L,N]
            let a = m.a_log.exp()?.neg()?; // [di, N]
            let mut s = init.ssm[li].clone();
            let mut ys = Vec::with_capacity(l);
            for t in 0..l {
                let dt_t = dt.narrow(1, t, 1)?.squeeze(1)?; // [B, di]
                let x_t = x.narrow(1, t, 1)?.squeeze(1)?;
                let b_t = bm.narrow(1, t, 1)?.squeeze(1)?; // [B, N]
                let c_t = cm.narrow(1, t, 1)?.squeeze(1)?;
                let (s2, y) = ssm_step(&s, &a, &dt_t, &x_t, &b_t, &c_t, &m.d)?;
                s = s2;
                ys.push(y);
            }
            out_state.ssm.push(s);
            let y = Tensor::stack(&ys, 1)?; // [B, L, di]
            let y = (y * candle_nn::ops::silu(&z)?)?;
            h = (h + m.out_proj.forward(&y)?)?;
        }
        Ok((self.norm_f.forward(&h)?, out_state))
    }

    fn project(&self, m: &Mixer, x: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let (n, r) = (self.cfg.d_state, self.cfg.rank());
        let dbl = m.x_proj.forward(x)?;
        let dt = softplus(&m.dt_proj.forward(&dbl.narrow(D::Minus1, 0, r)?)?)?;
        Ok((dt, dbl.narrow(D::Minus1, r, n)?, dbl.narrow(D::Minus1, r + n, n)?))
    }

    /// One token `u` `[B, D]`: updates `state` in place, returns `[B, D]`.
    pub fn step(&self, u: &Tensor, state: &mut State) -> Result<Tensor> {
        let (b, _) = u.dims2()?;
        let (k, di) = (self.cfg.d_conv, self.cfg.d_inner());
        let mut h = u.clone();
        for (li, layer) in self.layers.iter().enumerate() {
            let m = &layer.mixer;
            let xz = m.in_proj.forward(&layer.norm.forward(&h)?)?;
            let x = xz.narrow(D::Minus1, 0, di)?;
            let z = xz.narrow(D::Minus1, di, di)?;
            let window = Tensor::cat(&[&state.conv[li], &x.unsqueeze(1)?], 1)?; // [B, K, di]
            let w = m.conv_w.reshape((di, k))?.t()?.unsqueeze(0)?; // [1, K, di]
            let conv = (window.broadcast_mul(&w)?.sum(1)? + m.conv_b.unsqueeze(0)?.broadcast_as((b, di))?)?;
            state.conv[li] = window.narrow(1, 1, k - 1)?.contiguous()?;
            let x = candle_nn::ops::silu(&conv)?;
            let (dt, bm, cm) = self.project(m, &x.unsqueeze(1)?)?;
            let a = m.a_log.exp()?.neg()?;
            let (s2, y) = ssm_step(&state.ssm[li], &a, &dt.squeeze(1)?, &x, &bm.squeeze(1)?, &cm.squeeze(1)?, &m.d)?;
            state.ssm[li] = s2;
            let y = (y * candle_nn::ops::silu(&z)?)?;
            h = (h + m.out_proj.forward(&y)?)?;
        }
        self.norm_f.forward(&h)
    }
}

/// Mamba's initialisation of the SSM parameters in `vm` (after the generic
/// seeded init): `A_log = ln [1..N]` per channel (S4D-real), and the
/// `dt_proj` bias = softplus^-1 of a `dt` drawn log-uniformly in [1e-3, 1e-1].
pub fn init_ssm(vm: &candle_nn::VarMap, cfg: &MambaConfig, seed: u64) -> Result<()> {
    let mut rng = crate::Rng::derive(seed, 0x6d616d62, 0);
    let (di, n) = (cfg.d_inner(), cfg.d_state);
    for (name, var) in crate::train::sorted_vars(vm) {
        if name.ends_with("mixer.A_log") {
            let v: Vec<f32> = (0..di).flat_map(|_| (1..=n).map(|j| (j as f32).ln())).collect();
            var.set(&Tensor::from_vec(v, (di, n), var.device())?.to_dtype(var.dtype())?)?;
        } else if name.ends_with("mixer.dt_proj.bias") {
            let v: Vec<f32> = (0..di)
                .map(|_| {
                    let dt = (1e-3f64.ln() + rng.uniform() * (1e-1f64.ln() - 1e-3f64.ln())).exp();
                    (dt + (-(-dt).exp_m1()).ln()) as f32 // softplus^-1(dt) = dt + ln(1 - e^-dt)
                })
                .collect();
            var.set(&Tensor::from_vec(v, di, var.device())?.to_dtype(var.dtype())?)?;
        }
    }
    Ok(())
}

/// `h' = exp(dt A) h + dt B x`, `y = h' C + D x` for one time step.
/// `s` `[B, di, N]`, `a` `[di, N]`, `dt`/`x` `[B, di]`, `b`/`c` `[B, N]`.
#[allow(clippy::too_many_arguments)]
fn ssm_step(s: &Tensor, a: &Tensor, dt: &Tensor, x: &Tensor, b: &Tensor, c: &Tensor, d: &Tensor) -> Result<(Tensor, Tensor)> {
    let da = dt.unsqueeze(2)?.broadcast_mul(&a.unsqueeze(0)?)?.exp()?; // [B, di, N]
    let dbx = (dt * x)?.unsqueeze(2)?.broadcast_mul(&b.unsqueeze(1)?)?; // [B, di, N]
    let s2 = ((da * s)? + dbx)?;
    let y = s2.broadcast_mul(&c.unsqueeze(1)?)?.sum(D::Minus1)?; // [B, di]
    let y = (y + x.broadcast_mul(&d.unsqueeze(0)?)?)?;
    Ok((s2, y))
}
