//! Memory-grounded pixel future head (paper Sec. "Memory-Grounded Pixel
//! Future Calibration"): `I_hat_{t+Delta} = h_pix(Up(Z_tr), Pi_v(u_bar_v))`.
//! `Up` mixes the N_w transition tokens into `queries` pixel query tokens
//! (a learned [queries, N_w] mixing, a projection and positions), a stack of
//! pre-LayerNorm transformer decoder layers (self-attention, cross-attention
//! to the projected retrieved visual values, MLP) refines them, and each
//! query decodes one `p x p` patch of the future frame. `L_pix` is gated
//! per frame by the trigger gate's `m_t`.

use crate::memory::{CrossAttention, Mlp};
use crate::nn::{linear, LayerNorm, Linear};
use candle_core::{Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PixelConfig {
    /// World Expert width and token count (Z_tr is [N_w, world_width]).
    pub world_width: usize,
    pub world_tokens: usize,
    /// Retrieved visual values u_bar_v: [memory_tokens, memory_dim].
    pub memory_dim: usize,
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    pub image_size: usize,
    pub patch_size: usize,
}

impl PixelConfig {
    /// Paper Supp. model table: 64 pixel tokens, 4 layers, 8 heads, 32x32 patches, 256x256 output.
    pub fn paper() -> Self {
        Self {
            world_width: 1024,
            world_tokens: 16,
            memory_dim: 512,
            width: 512,
            layers: 4,
            heads: 8,
            image_size: 256,
            patch_size: 32,
        }
    }

    /// CPU size for `unimpa-small` with the `small` memory: 64 query tokens
    /// (8x8 patches of a 64x64 frame, the memory's resolution), 2 layers, 4 heads.
    pub fn small() -> Self {
        Self { world_width: 64, world_tokens: 16, memory_dim: 64, width: 64, layers: 2, heads: 4, image_size: 64, patch_size: 8 }
    }

    /// Test size for `unimpa-tiny` with the `tiny` memory.
    pub fn tiny() -> Self {
        Self { world_width: 24, world_tokens: 4, memory_dim: 16, width: 16, layers: 1, heads: 2, image_size: 16, patch_size: 4 }
    }

    pub fn queries(&self) -> usize {
        let g = self.image_size / self.patch_size.max(1);
        g * g
    }

    pub fn patch_dim(&self) -> usize {
        3 * self.patch_size * self.patch_size
    }
}

#[derive(Debug, Clone)]
struct DecoderLayer {
    norm1: LayerNorm,
    self_attn: CrossAttention,
    norm2: LayerNorm,
    cross_attn: CrossAttention,
    norm3: LayerNorm,
    mlp: Mlp,
}

#[derive(Debug, Clone)]
pub struct PixelHead {
    pub cfg: PixelConfig,
    up_mix: Tensor,
    up_proj: Linear,
    pos: Tensor,
    memory_proj: Linear,
    layers: Vec<DecoderLayer>,
    norm: LayerNorm,
    out: Linear,
}

impl PixelHead {
    pub fn new(cfg: &PixelConfig, vb: VarBuilder) -> Result<Self> {
        let (w, q) = (cfg.width, cfg.queries());
        if cfg.image_size % cfg.patch_size != 0 || w % cfg.heads != 0 {
            candle_core::bail!(
                "pixel head: image {} must be a multiple of patch {}, width {} of heads {}",
                cfg.image_size,
                cfg.patch_size,
                w,
                cfg.heads
            );
        }
        let layers = (0..cfg.layers)
            .map(|i| {
                let l = vb.pp(format!("layers.{i}"));
                Ok(DecoderLayer {
                    norm1: LayerNorm::new(w, 1e-6, l.pp("norm1"))?,
                    self_attn: CrossAttention::new(w, cfg.heads, l.pp("self_attn"))?,
                    norm2: LayerNorm::new(w, 1e-6, l.pp("norm2"))?,
                    cross_attn: CrossAttention::new(w, cfg.heads, l.pp("cross_attn"))?,
                    norm3: LayerNorm::new(w, 1e-6, l.pp("norm3"))?,
                    mlp: Mlp::new(w, 4 * w, w, l.pp("mlp"))?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            up_mix: vb.get_with_hints((q, cfg.world_tokens), "up_mix", candle_nn::Init::Const(1.0 / cfg.world_tokens as f64))?,
            up_proj: linear(cfg.world_width, w, true, vb.pp("up_proj"))?,
            pos: vb.get_with_hints((q, w), "position_embedding", candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 })?,
            memory_proj: linear(cfg.memory_dim, w, true, vb.pp("memory_proj"))?,
            layers,
            norm: LayerNorm::new(w, 1e-6, vb.pp("norm"))?,
            out: linear(w, cfg.patch_dim(), true, vb.pp("out"))?,
        })
    }

    /// `z_tr` [B, N_w, world_width], retrieved values `u_bar` [B, T_v, memory_dim]
    /// -> predicted patches [B, queries, 3 p^2].
    pub fn forward(&self, z_tr: &Tensor, u_bar: &Tensor) -> Result<Tensor> {
        let b = z_tr.dim(0)?;
        let mix = self.up_mix.unsqueeze(0)?.broadcast_as((b, self.cfg.queries(), self.cfg.world_tokens))?.contiguous()?;
        let mut x = crate::fused::add_trailing(&self.up_proj.forward(&mix.matmul(&z_tr.contiguous()?)?)?, &self.pos)?;
        let mem = self.memory_proj.forward(&u_bar.contiguous()?)?;
        for l in &self.layers {
            let h = l.norm1.forward(&x)?;
            x = (&x + l.self_attn.forward(&h, &h)?)?;
            x = (&x + l.cross_attn.forward(&l.norm2.forward(&x)?, &mem)?)?;
            x = (&x + l.mlp.forward(&l.norm3.forward(&x)?)?)?;
        }
        self.out.forward(&self.norm.forward(&x)?)
    }
}

/// `[3, S, S]` pixels in [-1, 1] -> `[T_v, 3 p^2]` patches in [0, 1] (row-major grid, CHW per patch).
pub fn patchify(px: &[f32], s: usize, p: usize) -> Vec<f32> {
    let g = s / p;
    let mut out = Vec::with_capacity(px.len());
    for gy in 0..g {
        for gx in 0..g {
            for c in 0..3 {
                for y in 0..p {
                    let row = c * s * s + (gy * p + y) * s + gx * p;
                    out.extend(px[row..row + p].iter().map(|v| (v + 1.0) * 0.5));
                }
            }
        }
    }
    out
}

/// Inverse of [`patchify`]: `[T_v, 3 p^2]` -> RGB8 `[S, S, 3]` (clamped).
pub fn unpatchify_rgb8(patches: &[f32], s: usize, p: usize) -> Vec<u8> {
    let g = s / p;
    let mut out = vec![0u8; s * s * 3];
    for (ti, patch) in patches.chunks_exact(3 * p * p).enumerate() {
        let (gy, gx) = (ti / g, ti % g);
        for c in 0..3 {
            for y in 0..p {
                for x in 0..p {
                    let v = patch[c * p * p + y * p + x];
                    out[((gy * p + y) * s + gx * p + x) * 3 + c] = (v * 255.0).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
    out
}

/// L_pix = mean over frames of `m_t * L1(pred, target)`: `pred`/`target`
/// [B, Q, 3 p^2], `gate` [B] in {0, 1}.
pub fn pixel_loss(pred: &Tensor, target: &Tensor, gate: &Tensor) -> Result<Tensor> {
    let per_frame = (pred - target)?.abs()?.mean(D::Minus1)?.mean(D::Minus1)?; // [B]
    (per_frame * gate)?.mean_all()
}
