//! Small layers. The norms and activations run through [`crate::fused`]: one-pass kernels with
//! hand-written backward passes (candle's own fused `LayerNorm` and `softmax_last_dim` kernels
//! have none: gradients upstream of them silently vanish), with the composition of primitive
//! ops as the fallback off the CPU / f32 path.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

/// A linear layer `x W^T + b` whose weight keeps the checkpoint's `[out, in]` layout (keys
/// `weight`, `bias`, as candle_nn's), run as one fused node with a hand-written backward
/// ([`crate::fused::linear`]): candle_nn's `Linear` is 4-5 nodes and adds the bias with
/// `broadcast_add`, whose gradient candle sums with its slow strided reduction.
#[derive(Debug, Clone)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }
    /// `[out, in]`
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::fused::linear(x, &self.weight, self.bias.as_ref())
    }
}

/// A linear layer with candle_nn's initialisation (so a seed gives the same initial weights).
pub fn linear(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Linear> {
    let l = if bias { candle_nn::linear(in_dim, out_dim, vb)? } else { candle_nn::linear_no_bias(in_dim, out_dim, vb)? };
    Ok(Linear::new(l.weight().clone(), l.bias().cloned()))
}

/// `x / sqrt(mean(x^2) + eps)` over the last dim.
pub fn rms_normalize(x: &Tensor, eps: f64) -> Result<Tensor> {
    crate::fused::rms_normalize(x, eps)
}

/// Gemma's RMSNorm: the weight is stored zero-centred and applied as `(1 + w)`.
#[derive(Debug, Clone)]
pub struct RmsNorm {
    pub(crate) weight: Tensor,
    pub(crate) eps: f64,
}

impl RmsNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self { weight: vb.get_with_hints(dim, "weight", candle_nn::Init::Const(0.0))?, eps })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::fused::rms_norm(x, &(self.weight.clone() + 1.0)?, self.eps)
    }
}

/// pi0.5's adaptive RMSNorm: a dense layer on the condition (the flow
/// timestep embedding) gives per-channel `scale`, `shift` and a residual
/// `gate`: `y = norm(x) * (1 + scale) + shift`, and the block adds `gate * f(y)`.
#[derive(Debug, Clone)]
pub struct AdaRmsNorm {
    pub(crate) dense: Linear,
    pub(crate) dim: usize,
    pub(crate) eps: f64,
}

impl AdaRmsNorm {
    pub fn new(dim: usize, cond_dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self { dense: linear(cond_dim, 3 * dim, true, vb.pp("dense"))?, dim, eps })
    }

    /// `x` [B, T, W], `cond` [B, C] -> (modulated norm [B, T, W], gate [B, 1, W]).
    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<(Tensor, Tensor)> {
        let m = self.dense.forward(cond)?.unsqueeze(1)?; // [B, 1, 3W]
        let scale = m.narrow(D::Minus1, 0, self.dim)?;
        let shift = m.narrow(D::Minus1, self.dim, self.dim)?;
        let gate = m.narrow(D::Minus1, 2 * self.dim, self.dim)?;
        let y = crate::fused::modulate(&rms_normalize(x, self.eps)?, &scale, &shift)?;
        Ok((y, gate))
    }
}

/// A norm that is either plain (backbone, pi0 action expert) or adaptive (pi0.5 action expert).
#[derive(Debug, Clone)]
pub enum Norm {
    Rms(RmsNorm),
    Ada(AdaRmsNorm),
}

impl Norm {
    pub fn new(dim: usize, cond_dim: Option<usize>, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(match cond_dim {
            Some(c) => Norm::Ada(AdaRmsNorm::new(dim, c, eps, vb)?),
            None => Norm::Rms(RmsNorm::new(dim, eps, vb)?),
        })
    }

    /// Returns the normalised input and, for the adaptive norm, the residual gate.
    pub fn forward(&self, x: &Tensor, cond: Option<&Tensor>) -> Result<(Tensor, Option<Tensor>)> {
        match (self, cond) {
            (Norm::Rms(n), _) => Ok((n.forward(x)?, None)),
            (Norm::Ada(n), Some(c)) => {
                let (y, g) = n.forward(x, c)?;
                Ok((y, Some(g)))
            }
            (Norm::Ada(_), None) => candle_core::bail!("adaptive RMSNorm needs a condition (the timestep embedding)"),
        }
    }
}

/// `x + gate * y` (plain residual without a gate).
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: Option<&Tensor>) -> Result<Tensor> {
    match gate {
        Some(g) => crate::fused::gated_residual(x, y, g),
        None => x + y,
    }
}

/// LayerNorm from primitive ops (SigLIP / ViT), with weight and bias.
#[derive(Debug, Clone)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(dim, "weight", candle_nn::Init::Const(1.0))?,
            bias: vb.get_with_hints(dim, "bias", candle_nn::Init::Const(0.0))?,
            eps,
        })
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        crate::fused::layer_norm(x, &self.weight, &self.bias, self.eps)
    }
}

/// tanh-approximate GELU (fused; candle's `gelu` backward goes through `powf`).
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    crate::fused::gelu_tanh(x)
}

/// Gemma's gated MLP: `down(gelu(gate(x)) * up(x))` (GeGLU).
#[derive(Debug, Clone)]
pub struct GeGlu {
    pub(crate) gate_proj: Linear,
    pub(crate) up_proj: Linear,
    pub(crate) down_proj: Linear,
}

impl GeGlu {
    pub fn new(width: usize, hidden: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            gate_proj: linear(width, hidden, false, vb.pp("gate_proj"))?,
            up_proj: linear(width, hidden, false, vb.pp("up_proj"))?,
            down_proj: linear(hidden, width, false, vb.pp("down_proj"))?,
        })
    }
}

impl Module for GeGlu {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = crate::fused::geglu(&self.gate_proj.forward(x)?, &self.up_proj.forward(x)?)?;
        self.down_proj.forward(&h)
    }
}

/// Rotary position embedding, Gemma layout (rotate halves, not interleaved pairs).
#[derive(Debug, Clone)]
pub struct Rope {
    /// [max_pos, head_dim / 2]
    cos: Tensor,
    sin: Tensor,
    pub head_dim: usize,
}

impl Rope {
    pub fn new(head_dim: usize, max_pos: usize, theta: f64, dev: &candle_core::Device) -> Result<Self> {
        let half = head_dim / 2;
        let inv: Vec<f32> = (0..half).map(|i| 1.0 / theta.powf(2.0 * i as f64 / head_dim as f64) as f32).collect();
        let mut cos = Vec::with_capacity(max_pos * half);
        let mut sin = Vec::with_capacity(max_pos * half);
        for p in 0..max_pos {
            for f in &inv {
                let a = p as f32 * f;
                cos.push(a.cos());
                sin.push(a.sin());
            }
        }
        Ok(Self {
            cos: Tensor::from_vec(cos, (max_pos, half), dev)?,
            sin: Tensor::from_vec(sin, (max_pos, half), dev)?,
            head_dim,
        })
    }

    pub fn max_pos(&self) -> usize {
        self.cos.dim(0).unwrap_or(0)
    }

    /// cos/sin tables for positions `pos` ([B, T] row-major): each [B, 1, T, head_dim].
    pub fn tables(&self, pos: &[u32], b: usize, t: usize) -> Result<(Tensor, Tensor)> {
        if let Some(&p) = pos.iter().max() {
            if p as usize >= self.max_pos() {
                candle_core::bail!("RoPE position {p} beyond the table ({} positions)", self.max_pos());
            }
        }
        let idx = Tensor::from_slice(pos, pos.len(), self.cos.device())?;
        let half = self.head_dim / 2;
        let take = |tab: &Tensor| -> Result<Tensor> {
            let x = tab.index_select(&idx, 0)?.reshape((b, 1, t, half))?;
            Tensor::cat(&[&x, &x], D::Minus1)
        };
        Ok((take(&self.cos)?, take(&self.sin)?))
    }

    /// `x` [B, H, T, Dh] -> rotated.
    pub fn apply(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
        crate::fused::rope(x, cos, sin)
    }
}

/// Sinusoidal embedding of the flow time `rho` in [0, 1] (openpi: periods 4e-3 .. 4).
pub fn sincos_time_embedding(rho: &Tensor, dim: usize, min_period: f64, max_period: f64) -> Result<Tensor> {
    let half = dim / 2;
    let freqs: Vec<f32> = (0..half)
        .map(|i| {
            let frac = if half > 1 { i as f64 / (half - 1) as f64 } else { 0.0 };
            let period = min_period * (max_period / min_period).powf(frac);
            (2.0 * std::f64::consts::PI / period) as f32
        })
        .collect();
    let f = Tensor::from_vec(freqs, (1, half), rho.device())?;
    let a = rho.to_dtype(DType::F32)?.unsqueeze(1)?.broadcast_mul(&f)?; // [B, half]
    Tensor::cat(&[a.sin()?, a.cos()?], D::Minus1)
}
