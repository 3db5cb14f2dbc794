//! V-JEPA 2 video ViT (paper: the frozen latent space of `L_lat` and of the
//! visual memory keys, Eq. visual_key), in the layout of HF transformers'
//! `VJEPA2Model`, so real checkpoints load by name:
//!
//! - `encoder.embeddings.patch_embeddings.proj` — Conv3d tubelet embedding
//!   (`[D, C, tubelet, p, p]`, stride = kernel, applied as one matmul over
//!   unfolded tubelets); there is no absolute position embedding.
//! - `encoder.layer.{i}` — pre-norm blocks: `norm1` (LayerNorm eps 1e-6),
//!   `attention.{query,key,value,proj}` with 3D RoPE, `norm2`, `mlp.fc1/fc2`
//!   (exact erf GELU, ratio 4; ViT-g uses 48/11).
//! - `encoder.layernorm` — final LayerNorm; its output is `last_hidden_state`.
//! - `predictor.*` — the narrow JEPA predictor (`predictor_embeddings`,
//!   `mask_tokens`, `layer.{i}`, `layernorm`, `proj`).
//!
//! **3D RoPE** is the reference implementation's, quirk included: the head
//! dim is cut into depth/height/width parts of `2 * ((Dh / 3) / 2)` dims each
//! (a remainder stays unrotated), and within a part of `a` dims the
//! frequencies `1 / 10000^(i / (a/2))`, `i < a/2`, are *repeated*
//! (`[w_0..w_{a/2-1}, w_0..w_{a/2-1}]`) while the rotation pairs adjacent
//! channels `(2j, 2j+1)`. Channel `c` of a pair is therefore rotated at
//! frequency `w_{c mod a/2}`: the two channels of a pair turn at different
//! rates. Checkpoints were trained that way, so it is kept. Token positions
//! come from the token index and the *configured* grid (`crop_size /
//! patch_size`), exactly as in the reference.
//!
//! **Images** are clips of one frame. As HF's `VJEPA2Embeddings` does, a clip
//! shorter than the tubelet is repeated along time (`repeat(1, 1, tubelet, 1,
//! 1)`): an image becomes `tubelet` identical frames, i.e. one tubelet.
//!
//! **Pooling** to `N_v` tokens per view ([`pool_tokens`]): the mean over
//! tubelets, then torch-style adaptive average pooling of the patch grid to
//! `sqrt(N_v) x sqrt(N_v)` cells (paper: 16 tokens = 4 x 4). Each pooled token
//! keeps a spatial region, which the memory keys and `L_lat` targets need.

use crate::nn::{linear, LayerNorm, Linear};
use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

/// The fields of HF's `VJEPA2Config` that shape the model (a `config.json`
/// deserialises into it; other keys are ignored). Defaults are HF's (ViT-L).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct VJepaConfig {
    pub patch_size: usize,
    pub crop_size: usize,
    pub frames_per_clip: usize,
    pub tubelet_size: usize,
    pub hidden_size: usize,
    pub in_chans: usize,
    pub num_attention_heads: usize,
    pub num_hidden_layers: usize,
    pub mlp_ratio: f64,
    pub layer_norm_eps: f64,
    pub qkv_bias: bool,
    pub hidden_act: String,
    pub pred_hidden_size: usize,
    pub pred_num_attention_heads: usize,
    pub pred_num_hidden_layers: usize,
    pub pred_num_mask_tokens: usize,
    pub pred_mlp_ratio: f64,
}

impl Default for VJepaConfig {
    fn default() -> Self {
        Self {
            patch_size: 16,
            crop_size: 256,
            frames_per_clip: 64,
            tubelet_size: 2,
            hidden_size: 1024,
            in_chans: 3,
            num_attention_heads: 16,
            num_hidden_layers: 24,
            mlp_ratio: 4.0,
            layer_norm_eps: 1e-6,
            qkv_bias: true,
            hidden_act: "gelu".into(),
            pred_hidden_size: 384,
            pred_num_attention_heads: 12,
            pred_num_hidden_layers: 12,
            pred_num_mask_tokens: 10,
            pred_mlp_ratio: 4.0,
        }
    }
}

/// Preset names accepted by [`VJepaConfig::preset`].
pub const PRESETS: [&str; 6] = ["vitl", "vith", "vitg", "paper", "small", "tiny"];

impl VJepaConfig {
    /// `vitl` 1024/24/16, `vith` 1280/32/16, `vitg` (= `paper`) 1408/40/22 with
    /// MLP ratio 48/11 (the released `vjepa2-vit*-fpc64-256` checkpoints);
    /// `small`: 64 px crops in 8 px patches (64 tokens per image), 128 wide,
    /// 4 layers, 4 heads, with a 64-wide 2-layer predictor — sized to pretrain
    /// on 2 CPU cores; `tiny`: test size.
    pub fn preset(name: &str) -> anyhow::Result<Self> {
        let d = Self::default();
        Ok(match name {
            "vitl" => d,
            "vith" => Self { hidden_size: 1280, num_hidden_layers: 32, ..d },
            "vitg" | "paper" => {
                Self { hidden_size: 1408, num_hidden_layers: 40, num_attention_heads: 22, mlp_ratio: 48.0 / 11.0, ..d }
            }
            "small" => Self {
                patch_size: 8,
                crop_size: 64,
                frames_per_clip: 2,
                hidden_size: 128,
                num_attention_heads: 4,
                num_hidden_layers: 4,
                pred_hidden_size: 64,
                pred_num_attention_heads: 2,
                pred_num_hidden_layers: 2,
                pred_num_mask_tokens: 2,
                ..d
            },
            "tiny" => Self {
                patch_size: 8,
                crop_size: 32,
                frames_per_clip: 2,
                hidden_size: 48,
                num_attention_heads: 2,
                num_hidden_layers: 2,
                pred_hidden_size: 24,
                pred_num_attention_heads: 2,
                pred_num_hidden_layers: 1,
                pred_num_mask_tokens: 2,
                ..d
            },
            other => anyhow::bail!("unknown V-JEPA 2 preset '{other}' (expected one of {})", PRESETS.join(", ")),
        })
    }

    /// Reads an HF `config.json`.
    pub fn from_json_file(path: &std::path::Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        let cfg: Self = serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        cfg.validate().map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        Ok(cfg)
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        let check = |ok: bool, what: String| if ok { Ok(()) } else { Err(anyhow::anyhow!(what)) };
        check(
            self.patch_size > 0 && self.crop_size % self.patch_size == 0,
            format!("crop_size ({}) must be a positive multiple of patch_size ({})", self.crop_size, self.patch_size),
        )?;
        check(self.tubelet_size > 0, "tubelet_size must be positive".into())?;
        for (w, h, which) in [
            (self.hidden_size, self.num_attention_heads, "hidden_size / num_attention_heads"),
            (self.pred_hidden_size, self.pred_num_attention_heads, "pred_hidden_size / pred_num_attention_heads"),
        ] {
            check(h > 0 && w % h == 0, format!("{which}: {w} is not a multiple of {h}"))?;
            check(w / h >= 6, format!("{which}: head dim {} is too small for 3D RoPE (>= 6)", w / h))?;
        }
        check(self.pred_num_mask_tokens > 0, "pred_num_mask_tokens must be positive".into())?;
        check(
            matches!(self.hidden_act.as_str(), "gelu" | "gelu_new" | "gelu_pytorch_tanh"),
            format!("hidden_act '{}' is not supported (expected gelu, gelu_new or gelu_pytorch_tanh)", self.hidden_act),
        )
    }

    /// Patches per side of the configured crop (the grid RoPE positions use).
    pub fn grid_size(&self) -> usize {
        self.crop_size / self.patch_size
    }

    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }

    /// `int(hidden * ratio)`, as the reference computes the MLP width.
    pub fn mlp_width(hidden: usize, ratio: f64) -> usize {
        (hidden as f64 * ratio) as usize
    }
}

fn activation(name: &str, x: &Tensor) -> Result<Tensor> {
    match name {
        "gelu" => x.gelu_erf(),
        _ => crate::nn::gelu_tanh(x),
    }
}

/// Rotary tables of the 3D RoPE for given token ids: `cos`/`sin` of shape
/// `[B, 1, N, 3a]` (`a` = dims per axis) plus `a`.
#[derive(Debug, Clone)]
pub struct Rope3d {
    cos: Tensor,
    sin: Tensor,
    rotated: usize,
}

impl Rope3d {
    /// `ids[b]` are the token ids (flat index into the `depth x grid x grid`
    /// volume) of batch row `b`; all rows must have the same length.
    pub fn new(ids: &[Vec<u32>], grid: usize, head_dim: usize, dev: &Device) -> Result<Self> {
        let a = 2 * ((head_dim / 3) / 2);
        let half = a / 2;
        let n = ids.first().map_or(0, Vec::len);
        let omega: Vec<f64> = (0..half).map(|i| 1.0 / 10000f64.powf(i as f64 / half as f64)).collect();
        let per_frame = (grid * grid) as u32;
        let (mut cos, mut sin) = (Vec::with_capacity(ids.len() * n * 3 * a), Vec::with_capacity(ids.len() * n * 3 * a));
        for row in ids {
            if row.len() != n {
                candle_core::bail!("rope: batch rows have {} and {} tokens", n, row.len());
            }
            for &id in row {
                let f = id / per_frame;
                let rem = id - f * per_frame;
                let (h, w) = (rem / grid as u32, rem % grid as u32);
                for p in [f, h, w] {
                    for c in 0..a {
                        // The reference's `repeat(1, 1, 1, 2)`: channel c uses omega[c mod a/2].
                        // It computes in f32; so do we (the angle is rounded to f32 first).
                        let ang = (p as f32) * (omega[c % half] as f32);
                        cos.push(ang.cos());
                        sin.push(ang.sin());
                    }
                }
            }
        }
        let shape = (ids.len(), 1, n, 3 * a);
        Ok(Self { cos: Tensor::from_vec(cos, shape, dev)?, sin: Tensor::from_vec(sin, shape, dev)?, rotated: 3 * a })
    }

    /// `x` [B, H, N, Dh] -> rotated (the unrotated remainder is passed through).
    pub fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let (b, h, n, dh) = x.dims4()?;
        let r = self.rotated;
        let xr = x.narrow(D::Minus1, 0, r)?;
        // Pair rotation: y[2j] = -x[2j+1], y[2j+1] = x[2j].
        let pairs = xr.reshape((b, h, n, r / 2, 2))?;
        let even = pairs.narrow(D::Minus1, 0, 1)?;
        let odd = pairs.narrow(D::Minus1, 1, 1)?;
        let y = Tensor::cat(&[odd.neg()?, even], D::Minus1)?.reshape((b, h, n, r))?;
        let rot = (xr.broadcast_mul(&self.cos)? + y.broadcast_mul(&self.sin)?)?;
        if r < dh {
            Tensor::cat(&[rot, x.narrow(D::Minus1, r, dh - r)?], D::Minus1)
        } else {
            Ok(rot)
        }
    }
}

/// `VJEPA2RopeAttention`.
#[derive(Debug, Clone)]
pub struct RopeAttention {
    query: Linear,
    key: Linear,
    value: Linear,
    proj: Linear,
    heads: usize,
}

impl RopeAttention {
    pub fn new(width: usize, heads: usize, qkv_bias: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            query: linear(width, width, qkv_bias, vb.pp("query"))?,
            key: linear(width, width, qkv_bias, vb.pp("key"))?,
            value: linear(width, width, qkv_bias, vb.pp("value"))?,
            proj: linear(width, width, true, vb.pp("proj"))?,
            heads,
        })
    }

    pub fn forward(&self, x: &Tensor, rope: &Rope3d) -> Result<Tensor> {
        let (b, n, w) = x.dims3()?;
        let dh = w / self.heads;
        let split = |l: &Linear| -> Result<Tensor> { l.forward(x)?.reshape((b, n, self.heads, dh))?.transpose(1, 2) };
        let q = rope.apply(&split(&self.query)?.contiguous()?)?;
        let k = rope.apply(&split(&self.key)?.contiguous()?)?;
        let v = split(&self.value)?.contiguous()?;
        let scores = (q.matmul(&k.t()?)? * (dh as f64).powf(-0.5))?;
        let att = crate::fused::softmax_last_dim(&scores)?;
        let o = att.matmul(&v)?.transpose(1, 2)?.reshape((b, n, w))?;
        self.proj.forward(&o)
    }
}

/// `VJEPA2Layer`: pre-norm attention + MLP, both residual.
#[derive(Debug, Clone)]
pub struct VJepaLayer {
    norm1: LayerNorm,
    attention: RopeAttention,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    act: String,
}

impl VJepaLayer {
    pub fn new(width: usize, heads: usize, mlp_ratio: f64, cfg: &VJepaConfig, vb: VarBuilder) -> Result<Self> {
        let hidden = VJepaConfig::mlp_width(width, mlp_ratio);
        Ok(Self {
            norm1: LayerNorm::new(width, cfg.layer_norm_eps, vb.pp("norm1"))?,
            attention: RopeAttention::new(width, heads, cfg.qkv_bias, vb.pp("attention"))?,
            norm2: LayerNorm::new(width, cfg.layer_norm_eps, vb.pp("norm2"))?,
            fc1: linear(width, hidden, true, vb.pp("mlp.fc1"))?,
            fc2: linear(hidden, width, true, vb.pp("mlp.fc2"))?,
            act: cfg.hidden_act.clone(),
        })
    }

    pub fn forward(&self, x: &Tensor, rope: &Rope3d) -> Result<Tensor> {
        let x = (x + self.attention.forward(&self.norm1.forward(x)?, rope)?)?;
        let h = activation(&self.act, &self.fc1.forward(&self.norm2.forward(&x)?)?)?;
        x.clone() + self.fc2.forward(&h)?
    }
}

/// Token ids `0..n` for every row of a batch of `b`.
pub fn all_ids(b: usize, n: usize) -> Vec<Vec<u32>> {
    vec![(0..n as u32).collect(); b]
}

/// Picks tokens `ids[b]` of each row of `x` [B, N, D] -> [B, K, D] (differentiable).
pub fn gather_tokens(x: &Tensor, ids: &[Vec<u32>]) -> Result<Tensor> {
    let (b, n, d) = x.dims3()?;
    if ids.len() != b {
        candle_core::bail!("gather_tokens: {} id rows for a batch of {b}", ids.len());
    }
    let k = ids.first().map_or(0, Vec::len);
    let mut flat = Vec::with_capacity(b * k);
    for (r, row) in ids.iter().enumerate() {
        if row.len() != k {
            candle_core::bail!("gather_tokens: rows of {k} and {} ids", row.len());
        }
        for &i in row {
            if i as usize >= n {
                candle_core::bail!("gather_tokens: id {i} out of range for {n} tokens");
            }
            flat.push((r * n) as u32 + i);
        }
    }
    let idx = Tensor::from_vec(flat, b * k, x.device())?;
    x.reshape((b * n, d))?.index_select(&idx, 0)?.reshape((b, k, d))
}

/// `VJEPA2Encoder`: tubelet embedding, RoPE blocks, final LayerNorm.
#[derive(Debug, Clone)]
pub struct VJepaEncoder {
    cfg: VJepaConfig,
    patch_weight: Tensor,
    patch_bias: Tensor,
    layers: Vec<VJepaLayer>,
    layernorm: LayerNorm,
}

impl VJepaEncoder {
    /// `vb` at `encoder`.
    pub fn new(cfg: &VJepaConfig, vb: VarBuilder) -> Result<Self> {
        let (d, c, t, p) = (cfg.hidden_size, cfg.in_chans, cfg.tubelet_size, cfg.patch_size);
        let pe = vb.pp("embeddings.patch_embeddings.proj");
        let bound = 1.0 / ((c * t * p * p) as f64).sqrt();
        let patch_weight = pe.get_with_hints((d, c, t, p, p), "weight", candle_nn::Init::Uniform { lo: -bound, up: bound })?;
        let patch_bias = pe.get_with_hints(d, "bias", candle_nn::Init::Const(0.0))?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| VJepaLayer::new(d, cfg.num_attention_heads, cfg.mlp_ratio, cfg, vb.pp(format!("layer.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            patch_weight,
            patch_bias,
            layers,
            layernorm: LayerNorm::new(d, cfg.layer_norm_eps, vb.pp("layernorm"))?,
        })
    }

    pub fn config(&self) -> &VJepaConfig {
        &self.cfg
    }

    /// Unfolds `pixel_values_videos` [B, T, C, H, W] into tubelets
    /// [B, N, C*tubelet*p*p] (token order depth-major, then rows, then
    /// columns; channels ordered like the Conv3d kernel) and returns the
    /// token grid `(depth, rows, cols)`. Clips shorter than the tubelet are
    /// repeated along time; trailing frames/pixels that do not fill a whole
    /// tubelet are dropped, as a strided Conv3d does.
    pub fn tubelets(&self, pixels: &Tensor) -> Result<(Tensor, (usize, usize, usize))> {
        let (b, t, c, h, w) = pixels.dims5()?;
        let (tub, p) = (self.cfg.tubelet_size, self.cfg.patch_size);
        if c != self.cfg.in_chans {
            candle_core::bail!("V-JEPA 2: expected {} channels, got {c} (input [B, T, C, H, W])", self.cfg.in_chans);
        }
        if t == 0 || h < p || w < p {
            candle_core::bail!("V-JEPA 2: clip [{b}, {t}, {c}, {h}, {w}] is smaller than one {tub}x{p}x{p} tubelet");
        }
        let x = if t < tub { Tensor::cat(&vec![pixels.clone(); tub], 1)? } else { pixels.clone() };
        let t = x.dim(1)?;
        let (gt, gh, gw) = (t / tub, h / p, w / p);
        let x = x.narrow(1, 0, gt * tub)?.narrow(3, 0, gh * p)?.narrow(4, 0, gw * p)?;
        // [B*gt, tub, C, gh, p, gw, p] -> [B*gt, gh, gw, C, tub, p, p]
        let x = x.reshape(vec![b * gt, tub, c, gh, p, gw, p])?.permute(vec![0, 3, 5, 2, 1, 4, 6])?;
        let x = x.reshape((b, gt * gh * gw, c * tub * p * p))?;
        Ok((x, (gt, gh, gw)))
    }

    /// Tubelet embedding: [B, T, C, H, W] -> tokens [B, N, D] and the grid.
    pub fn embed(&self, pixels: &Tensor) -> Result<(Tensor, (usize, usize, usize))> {
        let (x, grid) = self.tubelets(pixels)?;
        let d = self.cfg.hidden_size;
        let wmat = self.patch_weight.reshape((d, ()))?;
        Ok((crate::fused::linear(&x, &wmat, Some(&self.patch_bias))?, grid))
    }

    /// Runs the blocks and the final norm on embedded tokens with ids `ids`
    /// (the V-JEPA context encoder sees only the unmasked tokens).
    pub fn forward_tokens(&self, x: &Tensor, ids: &[Vec<u32>]) -> Result<Tensor> {
        let rope = Rope3d::new(ids, self.cfg.grid_size(), self.cfg.head_dim(), x.device())?;
        let mut x = x.clone();
        for l in &self.layers {
            x = l.forward(&x, &rope)?;
        }
        self.layernorm.forward(&x)
    }

    /// `pixel_values_videos` [B, T, C, H, W] -> `last_hidden_state` [B, N, D].
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let (x, _) = self.embed(pixels)?;
        let (b, n, _) = x.dims3()?;
        self.forward_tokens(&x, &all_ids(b, n))
    }
}

/// `VJEPA2Predictor`: context tokens (projected) + mask tokens at the target
/// positions, RoPE blocks, LayerNorm, projection back to the encoder width.
#[derive(Debug, Clone)]
pub struct VJepaPredictor {
    cfg: VJepaConfig,
    embed: Linear,
    mask_tokens: Tensor,
    layers: Vec<VJepaLayer>,
    layernorm: LayerNorm,
    proj: Linear,
}

impl VJepaPredictor {
    /// `vb` at `predictor`.
    pub fn new(cfg: &VJepaConfig, vb: VarBuilder) -> Result<Self> {
        let (d, dp) = (cfg.hidden_size, cfg.pred_hidden_size);
        let layers = (0..cfg.pred_num_hidden_layers)
            .map(|i| VJepaLayer::new(dp, cfg.pred_num_attention_heads, cfg.pred_mlp_ratio, cfg, vb.pp(format!("layer.{i}"))))
            .collect::<Result<Vec<_>>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            embed: linear(d, dp, true, vb.pp("embeddings.predictor_embeddings"))?,
            mask_tokens: vb.get_with_hints(
                (cfg.pred_num_mask_tokens, 1, 1, dp),
                "embeddings.mask_tokens",
                candle_nn::Init::Const(0.0),
            )?,
            layers,
            layernorm: LayerNorm::new(dp, cfg.layer_norm_eps, vb.pp("layernorm"))?,
            proj: linear(dp, d, true, vb.pp("proj"))?,
        })
    }

    /// `context` [B, Nc, D] are encoder outputs at token ids `context_ids`;
    /// returns predictions [B, Nt, D] for `target_ids` (in their given order),
    /// using mask token `mask_index % pred_num_mask_tokens`. The reference
    /// sorts tokens by position before the blocks; attention is permutation
    /// equivariant and RoPE uses the explicit ids, so the order is immaterial.
    pub fn forward(
        &self,
        context: &Tensor,
        context_ids: &[Vec<u32>],
        target_ids: &[Vec<u32>],
        mask_index: usize,
    ) -> Result<Tensor> {
        let (b, nc, _) = context.dims3()?;
        let nt = target_ids.first().map_or(0, Vec::len);
        if context_ids.len() != b || target_ids.len() != b {
            candle_core::bail!("predictor: batch {b} but {} context / {} target id rows", context_ids.len(), target_ids.len());
        }
        let dp = self.cfg.pred_hidden_size;
        let ctx = self.embed.forward(context)?;
        let m = self.mask_tokens.get(mask_index % self.cfg.pred_num_mask_tokens)?.reshape((1, 1, dp))?;
        let tgt = m.broadcast_as((b, nt, dp))?.contiguous()?;
        let mut x = Tensor::cat(&[ctx, tgt], 1)?;
        let ids: Vec<Vec<u32>> =
            context_ids.iter().zip(target_ids).map(|(c, t)| c.iter().chain(t.iter()).copied().collect()).collect();
        let rope = Rope3d::new(&ids, self.cfg.grid_size(), dp / self.cfg.pred_num_attention_heads, x.device())?;
        for l in &self.layers {
            x = l.forward(&x, &rope)?;
        }
        let x = self.layernorm.forward(&x)?.narrow(1, nc, nt)?;
        self.proj.forward(&x)
    }
}

/// `VJEPA2Model`: encoder + predictor.
#[derive(Debug, Clone)]
pub struct VJepaModel {
    pub encoder: VJepaEncoder,
    pub predictor: VJepaPredictor,
}

impl VJepaModel {
    pub fn new(cfg: &VJepaConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self { encoder: VJepaEncoder::new(cfg, vb.pp("encoder"))?, predictor: VJepaPredictor::new(cfg, vb.pp("predictor"))? })
    }
}

/// Torch-style adaptive average pooling of a `[rows, cols]` grid to
/// `[out, out]`, as a `[out*out, rows*cols]` averaging matrix.
pub fn adaptive_pool_matrix(rows: usize, cols: usize, out: usize) -> Vec<f32> {
    let bins = |n: usize, i: usize| (i * n / out, ((i + 1) * n).div_ceil(out));
    let mut m = vec![0f32; out * out * rows * cols];
    for oi in 0..out {
        let (r0, r1) = bins(rows, oi);
        for oj in 0..out {
            let (c0, c1) = bins(cols, oj);
            let wgt = 1.0 / ((r1 - r0) * (c1 - c0)) as f32;
            let row = (oi * out + oj) * rows * cols;
            for r in r0..r1 {
                for c in c0..c1 {
                    m[row + r * cols + c] = wgt;
                }
            }
        }
    }
    m
}

/// Pools `last_hidden_state` [B, N, D] on grid `(depth, rows, cols)` to
/// [B, n_v, D]: mean over tubelets, then adaptive average pooling of the
/// patch grid to `sqrt(n_v) x sqrt(n_v)` (row-major cells).
pub fn pool_tokens(hidden: &Tensor, grid: (usize, usize, usize), n_v: usize) -> Result<Tensor> {
    let (b, n, d) = hidden.dims3()?;
    let (gt, gh, gw) = grid;
    let side = (n_v as f64).sqrt().round() as usize;
    if side * side != n_v || side == 0 || side > gh.min(gw) {
        candle_core::bail!("pool_tokens: N_v = {n_v} must be a square of at most {}x{} cells", gh.min(gw), gh.min(gw));
    }
    if n != gt * gh * gw {
        candle_core::bail!("pool_tokens: {n} tokens do not fill the grid {gt}x{gh}x{gw}");
    }
    let spatial = hidden.reshape((b, gt, gh * gw, d))?.mean(1)?; // [B, gh*gw, D]
    let m = Tensor::from_vec(adaptive_pool_matrix(gh, gw, side), (n_v, gh * gw), hidden.device())?.to_dtype(hidden.dtype())?;
    m.broadcast_matmul(&spatial)
}

/// The grid of a clip `[B, T, C, H, W]` under `cfg` (as [`VJepaEncoder::tubelets`]).
pub fn clip_grid(cfg: &VJepaConfig, frames: usize, h: usize, w: usize) -> (usize, usize, usize) {
    (frames.max(cfg.tubelet_size) / cfg.tubelet_size, h / cfg.patch_size, w / cfg.patch_size)
}

/// ImageNet statistics used by `VJEPA2VideoProcessor`.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Where the eval transform of `VJEPA2VideoProcessor` resizes and crops a
/// `w x h` frame: `(resized width, resized height, crop top, crop left)`.
/// As HF: the shortest edge becomes `int(crop * 256 / 224)` and the long edge
/// `int(short * long / short_in)` (truncated, not rounded:
/// `get_resize_output_image_size`), then the centre crop starts at
/// `int((size - crop) / 2)` (the floor of the margin).
pub fn preprocess_geometry(w: usize, h: usize, crop: usize) -> (usize, usize, usize, usize) {
    let short = crop * 256 / 224;
    // Python's `int(a * b / c)`: the exact product, one correctly rounded division, truncation.
    let long = |l: usize, s: usize| ((short * l) as f64 / s as f64) as usize;
    let (nw, nh) = if h <= w { (long(w, h), short) } else { (short, long(h, w)) };
    let (nw, nh) = (nw.max(crop), nh.max(crop));
    (nw, nh, (nh - crop) / 2, (nw - crop) / 2)
}

/// The eval transform of `VJEPA2VideoProcessor` for one RGB8 frame (HWC):
/// resize as [`preprocess_geometry`] (bilinear, with antialiasing when
/// shrinking, as PIL / torchvision `antialias=True`), round to uint8 (as HF,
/// which resizes the uint8 frame), centre crop `crop x crop`, scale to [0, 1],
/// ImageNet-normalise. Returns CHW f32.
pub fn preprocess_rgb8(rgb: &[u8], w: usize, h: usize, crop: usize) -> anyhow::Result<Vec<f32>> {
    if w == 0 || h == 0 || rgb.len() != w * h * 3 {
        anyhow::bail!("image of {} bytes is not {w}x{h} RGB8 ({} bytes)", rgb.len(), w * h * 3);
    }
    let (nw, nh, top, left) = preprocess_geometry(w, h, crop);
    let resized = crate::preprocess::resize_bilinear_aa(rgb, w, h, nw, nh);
    let mut out = vec![0f32; 3 * crop * crop];
    for y in 0..crop {
        for x in 0..crop {
            let s = ((top + y) * nw + left + x) * 3;
            for c in 0..3 {
                // HF resizes the uint8 frame and gets uint8 back: round as it does.
                let v = resized[s + c].round().clamp(0.0, 255.0);
                out[c * crop * crop + y * crop + x] = (v / 255.0 - IMAGENET_MEAN[c]) / IMAGENET_STD[c];
            }
        }
    }
    Ok(out)
}
