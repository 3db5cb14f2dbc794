//! SigLIP-style vision tower (PaliGemma's `vision_tower.vision_model`):
//! non-overlapping patch embedding (stored as the checkpoint's conv weight
//! `[width, 3, p, p]`, applied as one matmul over unfolded patches), learned
//! position embedding, pre-norm encoder layers with biased attention and a
//! tanh-GELU MLP, final `post_layernorm`.
//!
//! Optionally an **hMLP stem** (Touvron et al. 2022, "Three things everyone
//! should know about Vision Transformers", Sec. 4) in front of the patch
//! embedding (key `vision.stem`): stages of 2x2 stride-2 patch MLPs (a conv
//! with kernel = stride = 2, stored as `embeddings.stem.{i}.weight`
//! `[c_out, c_in, 2, 2]`, applied as one matmul over unfolded 2x2 patches,
//! then tanh-GELU). Each stage halves the resolution, so a 128 px view reaches
//! the patch embedding as a 32 x 32 map after two stages: the tokens see the
//! full-resolution pixels through a non-linear filter at the token count of
//! 32 px patches.

use crate::config::VisionConfig;
use crate::nn::{gelu_tanh, linear, LayerNorm, Linear};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

#[derive(Debug, Clone)]
struct EncoderLayer {
    layer_norm1: LayerNorm,
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    layer_norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
}

#[derive(Debug, Clone)]
pub struct VisionTower {
    cfg: VisionConfig,
    /// hMLP stem stages: (weight [c_out, c_in, 2, 2], bias [c_out]).
    stem: Vec<(Tensor, Tensor)>,
    patch_weight: Tensor,
    patch_bias: Tensor,
    position_embedding: Tensor,
    layers: Vec<EncoderLayer>,
    post_layernorm: LayerNorm,
}

impl VisionTower {
    /// `vb` at `vision_tower.vision_model`.
    pub fn new(cfg: &VisionConfig, vb: VarBuilder) -> Result<Self> {
        let (w, p) = (cfg.width, cfg.patch_size);
        let emb = vb.pp("embeddings");
        let mut stem = Vec::with_capacity(cfg.stem.len());
        let mut c_in = 3;
        for (i, &c_out) in cfg.stem.iter().enumerate() {
            let sv = emb.pp(format!("stem.{i}"));
            let bound = 1.0 / ((4 * c_in) as f64).sqrt();
            let weight = sv.get_with_hints((c_out, c_in, 2, 2), "weight", candle_nn::Init::Uniform { lo: -bound, up: bound })?;
            stem.push((weight, sv.get_with_hints(c_out, "bias", candle_nn::Init::Const(0.0))?));
            c_in = c_out;
        }
        let c = cfg.embed_channels();
        let fan_in = c * p * p;
        let bound = 1.0 / (fan_in as f64).sqrt();
        let patch_weight =
            emb.get_with_hints((w, c, p, p), "patch_embedding.weight", candle_nn::Init::Uniform { lo: -bound, up: bound })?;
        let patch_bias = emb.get_with_hints(w, "patch_embedding.bias", candle_nn::Init::Const(0.0))?;
        let position_embedding = emb.get_with_hints(
            (cfg.tokens_per_image(), w),
            "position_embedding.weight",
            candle_nn::Init::Randn { mean: 0.0, stdev: 0.02 },
        )?;
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let lv = vb.pp(format!("encoder.layers.{i}"));
            let at = lv.pp("self_attn");
            layers.push(EncoderLayer {
                layer_norm1: LayerNorm::new(w, cfg.layer_norm_eps, lv.pp("layer_norm1"))?,
                q_proj: linear(w, w, true, at.pp("q_proj"))?,
                k_proj: linear(w, w, true, at.pp("k_proj"))?,
                v_proj: linear(w, w, true, at.pp("v_proj"))?,
                out_proj: linear(w, w, true, at.pp("out_proj"))?,
                layer_norm2: LayerNorm::new(w, cfg.layer_norm_eps, lv.pp("layer_norm2"))?,
                fc1: linear(w, cfg.mlp_dim, true, lv.pp("mlp.fc1"))?,
                fc2: linear(cfg.mlp_dim, w, true, lv.pp("mlp.fc2"))?,
            });
        }
        Ok(Self {
            cfg: cfg.clone(),
            stem,
            patch_weight,
            patch_bias,
            position_embedding,
            layers,
            post_layernorm: LayerNorm::new(w, cfg.layer_norm_eps, vb.pp("post_layernorm"))?,
        })
    }

    /// `pixels` [N, 3, S, S] in [-1, 1] -> tokens [N, (S/p)^2, width].
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let (n, c, s, s2) = pixels.dims4()?;
        let (sz, p, w) = (self.cfg.image_size, self.cfg.patch_size, self.cfg.width);
        if c != 3 || s != sz || s2 != sz {
            candle_core::bail!("vision tower: expected images [N, 3, {sz}, {sz}], got [{n}, {c}, {s}, {s2}]");
        }
        let mut map = pixels.clone();
        for (weight, bias) in &self.stem {
            map = stem_stage(&map, weight, bias)?;
        }
        let (c, e) = (self.cfg.embed_channels(), self.cfg.embed_size());
        let g = e / p;
        // Unfold into patches ordered row-major over the grid, each (c, py, px) like the conv kernel.
        let patches = map.reshape((n, c, g, p, g, p))?.permute((0, 2, 4, 1, 3, 5))?.reshape((n, g * g, c * p * p))?;
        let wmat = self.patch_weight.reshape((w, c * p * p))?;
        let x = crate::fused::linear(&patches, &wmat, Some(&self.patch_bias))?;
        let mut x = crate::fused::add_trailing(&x, &self.position_embedding)?;
        let heads = self.cfg.num_heads;
        let dh = w / heads;
        let scale = 1.0 / (dh as f64).sqrt();
        for l in &self.layers {
            let y = l.layer_norm1.forward(&x)?;
            let split = |lin: &Linear| -> Result<Tensor> { crate::fused::split_heads(&lin.forward(&y)?, heads, dh, None) };
            let (q, k, v) = (split(&l.q_proj)?, split(&l.k_proj)?, split(&l.v_proj)?);
            let o = crate::fused::merge_heads(&crate::fused::attention_gqa(&q, &k, &v, None, scale)?, None)?;
            x = (x + l.out_proj.forward(&o)?)?;
            let y = l.layer_norm2.forward(&x)?;
            x = (x.clone() + l.fc2.forward(&gelu_tanh(&l.fc1.forward(&y)?)?)?)?;
        }
        self.post_layernorm.forward(&x)
    }
}

/// One hMLP stem stage: `gelu(conv2d(x, weight, stride 2) + bias)` for a kernel of 2 x 2,
/// as a matmul over the unfolded, non-overlapping 2 x 2 patches. `x` [N, C, H, W] ->
/// [N, C_out, H/2, W/2].
pub fn stem_stage(x: &Tensor, weight: &Tensor, bias: &Tensor) -> Result<Tensor> {
    let (n, c, h, w) = x.dims4()?;
    let (c_out, c_in, kh, kw) = weight.dims4()?;
    if (c_in, kh, kw) != (c, 2, 2) || h % 2 != 0 || w % 2 != 0 {
        candle_core::bail!("vision stem: weight [{c_out}, {c_in}, {kh}, {kw}] on a map [{n}, {c}, {h}, {w}] (expected [C_out, {c}, 2, 2], even sides)");
    }
    let (h2, w2) = (h / 2, w / 2);
    let patches = x.reshape((n, c, h2, 2, w2, 2))?.permute((0, 2, 4, 1, 3, 5))?.reshape((n, h2 * w2, c * 4))?;
    let y = crate::fused::linear(&patches, &weight.reshape((c_out, c * 4))?, Some(bias))?;
    gelu_tanh(&y)?.reshape((n, h2, w2, c_out))?.permute((0, 3, 1, 2))?.contiguous()
}
