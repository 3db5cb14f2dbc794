//! Multi-stream transformer (paper Sec. 3.1, Eq. tri_attention; appendix
//! "Hierarchical Cross-Expert Attention").
//!
//! Each stream (VLM backbone, World Expert, Action Expert) has its own Gemma
//! weights; in every layer all streams meet in one masked attention over the
//! concatenated keys and values. The mask is the cumulative block-index mask:
//! a query in block `b` sees every valid key whose block is `<= b`, so the
//! prefix sees only the prefix, later blocks see all earlier ones, and each
//! block is bidirectional inside.
//!
//! The per-layer K/V of already-computed blocks is a value, [`KvCache`],
//! that [`MultiStream::forward`] *reads* and never extends: the flow denoiser
//! passes the same prefix cache to all 10 Euler steps.

use crate::config::GemmaConfig;
use crate::nn::{gated_residual, linear, GeGlu, Linear, Norm, Rope};
use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

/// Large negative logit for masked keys: `exp` underflows to exactly 0.
pub(crate) const MASKED: f32 = -1e30;

/// Gemma decoder layer of one stream. The last layer of a stream whose
/// outputs are never read (the backbone: only its K/V matter) keeps only
/// what produces K/V, so no weight sits in the graph without a gradient.
#[derive(Debug, Clone)]
pub(crate) struct StreamLayer {
    pub(crate) input_layernorm: Norm,
    pub(crate) q_proj: Option<Linear>,
    pub(crate) k_proj: Linear,
    pub(crate) v_proj: Linear,
    pub(crate) post: Option<(Linear, Norm, GeGlu)>,
}

/// One expert's weights (`model.layers.{i}.*`, `model.norm`).
#[derive(Debug, Clone)]
pub struct Stream {
    pub cfg: GemmaConfig,
    pub(crate) layers: Vec<StreamLayer>,
    pub(crate) norm: Option<Norm>,
}

impl Stream {
    /// `cond_dim`: adaptive RMSNorm condition width (pi0.5 action expert) or None.
    /// `output_used = false`: the stream only provides K/V to later blocks.
    pub fn new(cfg: &GemmaConfig, cond_dim: Option<usize>, output_used: bool, vb: VarBuilder) -> Result<Self> {
        let (w, h, kv, dh) = (cfg.width, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim);
        let mut layers = Vec::with_capacity(cfg.depth);
        for i in 0..cfg.depth {
            let lv = vb.pp(format!("layers.{i}"));
            let last_kv_only = !output_used && i + 1 == cfg.depth;
            let att = lv.pp("self_attn");
            layers.push(StreamLayer {
                input_layernorm: Norm::new(w, cond_dim, cfg.rms_eps, lv.pp("input_layernorm"))?,
                q_proj: if last_kv_only { None } else { Some(linear(w, h * dh, false, att.pp("q_proj"))?) },
                k_proj: linear(w, kv * dh, false, att.pp("k_proj"))?,
                v_proj: linear(w, kv * dh, false, att.pp("v_proj"))?,
                post: if last_kv_only {
                    None
                } else {
                    Some((
                        linear(h * dh, w, false, att.pp("o_proj"))?,
                        Norm::new(w, cond_dim, cfg.rms_eps, lv.pp("post_attention_layernorm"))?,
                        GeGlu::new(w, cfg.mlp_dim, lv.pp("mlp"))?,
                    ))
                },
            });
        }
        let norm = if output_used { Some(Norm::new(w, cond_dim, cfg.rms_eps, vb.pp("norm"))?) } else { None };
        Ok(Self { cfg: cfg.clone(), layers, norm })
    }
}

/// Tokens of one stream entering the transformer.
#[derive(Debug, Clone)]
pub struct StreamTokens {
    /// Which stream's weights process them (index into [`MultiStream::streams`]).
    pub stream: usize,
    /// [B, T, width of that stream]
    pub x: Tensor,
    /// Block index of each token (len T), shared across the batch.
    pub blocks: Vec<u32>,
    /// Key validity per token, [B * T] row-major (padding = false); None = all valid.
    pub valid: Option<Vec<bool>>,
    /// Condition for adaptive norms ([B, C]), if the stream has them.
    pub cond: Option<Tensor>,
}

/// Per-layer K/V of blocks already computed (the prefix, later the world
/// tokens). Read by [`MultiStream::forward`], never appended to.
#[derive(Debug, Clone)]
pub struct KvCache {
    /// Per layer (k, v), each [B, H_kv, T, Dh], RoPE already applied to k.
    pub layers: Vec<(Tensor, Tensor)>,
    /// Block index per cached token (len T).
    pub blocks: Vec<u32>,
    /// Validity [B * T].
    pub valid: Vec<bool>,
    /// Next RoPE position per batch row (= number of valid cached tokens).
    pub next_pos: Vec<u32>,
}

impl KvCache {
    pub fn batch(&self) -> usize {
        self.next_pos.len()
    }
    pub fn len(&self) -> usize {
        self.blocks.len()
    }
    pub fn is_empty(&self) -> bool {
        self.blocks.is_empty()
    }

    /// Concatenates two caches along the token axis (prefix + world tokens).
    pub fn concat(&self, other: &KvCache) -> Result<KvCache> {
        if self.layers.len() != other.layers.len() || self.batch() != other.batch() {
            candle_core::bail!("cannot concatenate K/V caches of different depth or batch");
        }
        let layers = self
            .layers
            .iter()
            .zip(&other.layers)
            .map(|((k0, v0), (k1, v1))| Ok((Tensor::cat(&[k0, k1], 2)?, Tensor::cat(&[v0, v1], 2)?)))
            .collect::<Result<Vec<_>>>()?;
        let (b, t0, t1) = (self.batch(), self.len(), other.len());
        let mut valid = Vec::with_capacity(b * (t0 + t1));
        for r in 0..b {
            valid.extend_from_slice(&self.valid[r * t0..(r + 1) * t0]);
            valid.extend_from_slice(&other.valid[r * t1..(r + 1) * t1]);
        }
        Ok(KvCache {
            layers,
            blocks: self.blocks.iter().chain(&other.blocks).copied().collect(),
            valid,
            next_pos: other.next_pos.clone(),
        })
    }
}

/// Output of one forward: the final hidden states of each input stream (None
/// for K/V-only streams) and the new tokens' per-layer K/V.
pub struct StreamsOut {
    pub hidden: Vec<Option<Tensor>>,
    pub kv: KvCache,
}

#[derive(Debug, Clone)]
pub struct MultiStream {
    pub streams: Vec<Stream>,
    pub(crate) rope: Rope,
    pub(crate) num_heads: usize,
    pub(crate) num_kv_heads: usize,
    pub(crate) head_dim: usize,
    pub(crate) depth: usize,
}

impl MultiStream {
    /// All streams must agree on depth, heads and head dim (they share one attention).
    pub fn new(streams: Vec<Stream>, rope_theta: f64, max_pos: usize, dev: &candle_core::Device) -> Result<Self> {
        let Some(first) = streams.first() else { candle_core::bail!("multi-stream transformer needs at least one stream") };
        let c0 = first.cfg.clone();
        for s in &streams {
            let c = &s.cfg;
            if (c.depth, c.num_heads, c.num_kv_heads, c.head_dim) != (c0.depth, c0.num_heads, c0.num_kv_heads, c0.head_dim) {
                candle_core::bail!(
                    "streams share one attention per layer: depth/heads/kv_heads/head_dim must match ({:?} vs {:?})",
                    (c.depth, c.num_heads, c.num_kv_heads, c.head_dim),
                    (c0.depth, c0.num_heads, c0.num_kv_heads, c0.head_dim)
                );
            }
        }
        if c0.num_heads % c0.num_kv_heads != 0 {
            candle_core::bail!("num_heads {} is not a multiple of num_kv_heads {}", c0.num_heads, c0.num_kv_heads);
        }
        Ok(Self {
            rope: Rope::new(c0.head_dim, max_pos, rope_theta, dev)?,
            num_heads: c0.num_heads,
            num_kv_heads: c0.num_kv_heads,
            head_dim: c0.head_dim,
            depth: c0.depth,
            streams,
        })
    }

    /// Runs the given streams jointly on top of `cache` (read only).
    /// Token order for RoPE positions and key order: cache, then `inputs` in order.
    pub fn forward(&self, inputs: &[StreamTokens], cache: Option<&KvCache>) -> Result<StreamsOut> {
        let Some(first) = inputs.first() else { candle_core::bail!("forward needs at least one stream input") };
        let b = first.x.dim(0)?;
        if let Some(c) = cache {
            if c.layers.len() != self.depth {
                candle_core::bail!("K/V cache has {} layers, the model {}", c.layers.len(), self.depth);
            }
            if c.batch() != b {
                candle_core::bail!("K/V cache batch {} != input batch {b}", c.batch());
            }
        }
        // Host-side bookkeeping: validity, blocks, RoPE positions of all keys.
        let mut key_blocks: Vec<u32> = cache.map(|c| c.blocks.clone()).unwrap_or_default();
        let t_cache = key_blocks.len();
        let mut lens = Vec::with_capacity(inputs.len());
        for s in inputs {
            let t = s.x.dim(1)?;
            if s.blocks.len() != t {
                candle_core::bail!("stream {}: {} block ids for {t} tokens", s.stream, s.blocks.len());
            }
            if s.stream >= self.streams.len() {
                candle_core::bail!("stream index {} but the model has {} streams", s.stream, self.streams.len());
            }
            lens.push(t);
            key_blocks.extend_from_slice(&s.blocks);
        }
        let t_all = key_blocks.len();
        let mut key_valid = vec![true; b * t_all];
        let mut pos_all = vec![0u32; b * t_all];
        for r in 0..b {
            let mut next = 0u32;
            let row = &mut key_valid[r * t_all..(r + 1) * t_all];
            if let Some(c) = cache {
                row[..t_cache].copy_from_slice(&c.valid[r * t_cache..(r + 1) * t_cache]);
                next = c.next_pos[r];
            }
            let mut off = t_cache;
            for (s, &t) in inputs.iter().zip(&lens) {
                if let Some(v) = &s.valid {
                    row[off..off + t].copy_from_slice(&v[r * t..(r + 1) * t]);
                }
                for i in off..off + t {
                    pos_all[r * t_all + i] = next;
                    if row[i] {
                        next += 1;
                    }
                }
                off += t;
            }
        }
        let dev = first.x.device().clone();
        // Per stream: additive mask [B, 1, T_s, T_all] and RoPE tables.
        let mut masks = Vec::with_capacity(inputs.len());
        let mut ropes = Vec::with_capacity(inputs.len());
        let mut off = t_cache;
        for (s, &t) in inputs.iter().zip(&lens) {
            let mut m = vec![0f32; b * t * t_all];
            for r in 0..b {
                for (qi, &bq) in s.blocks.iter().enumerate() {
                    let row = &mut m[(r * t + qi) * t_all..(r * t + qi + 1) * t_all];
                    for (k, slot) in row.iter_mut().enumerate() {
                        if !(key_valid[r * t_all + k] && key_blocks[k] <= bq) {
                            *slot = MASKED;
                        }
                    }
                }
            }
            masks.push(Tensor::from_vec(m, (b, 1, t, t_all), &dev)?);
            let mut p = Vec::with_capacity(b * t);
            for r in 0..b {
                p.extend_from_slice(&pos_all[r * t_all + off..r * t_all + off + t]);
            }
            ropes.push(self.rope.tables(&p, b, t)?);
            off += t;
        }

        let (h, hkv, dh) = (self.num_heads, self.num_kv_heads, self.head_dim);
        let scale = 1.0 / (dh as f64).sqrt();
        let mut xs: Vec<Tensor> = inputs.iter().map(|s| s.x.clone()).collect();
        let mut alive = vec![true; inputs.len()];
        let mut new_kv = Vec::with_capacity(self.depth);
        for l in 0..self.depth {
            let mut ks = Vec::new();
            let mut vs = Vec::new();
            let mut qs = Vec::with_capacity(inputs.len());
            let mut gates = Vec::with_capacity(inputs.len());
            if let Some(c) = cache {
                ks.push(c.layers[l].0.clone());
                vs.push(c.layers[l].1.clone());
            }
            for (i, s) in inputs.iter().enumerate() {
                let layer = &self.streams[s.stream].layers[l];
                let (y, gate) = layer.input_layernorm.forward(&xs[i], s.cond.as_ref())?;
                let (cos, sin) = &ropes[i];
                // [B, T, n * Dh] -> [B, n, T, Dh]: the one copy per projection a batched matmul needs.
                let heads = |p: &Linear, n: usize| -> Result<Tensor> {
                    crate::fused::split_heads(&p.forward(&y)?, n, dh, Some("attention.split_heads"))
                };
                let k = Rope::apply(&heads(&layer.k_proj, hkv)?, cos, sin)?;
                ks.push(k);
                vs.push(heads(&layer.v_proj, hkv)?);
                qs.push(match &layer.q_proj {
                    Some(q) if alive[i] => Some(Rope::apply(&heads(q, h)?, cos, sin)?),
                    _ => None,
                });
                gates.push(gate);
            }
            // cat writes a fresh contiguous tensor: no further copy.
            let k_all = Tensor::cat(&ks, 2)?; // [B, Hkv, T_all, Dh]
            let v_all = Tensor::cat(&vs, 2)?;
            {
                let k_new = k_all.narrow(2, t_cache, t_all - t_cache)?;
                let v_new = v_all.narrow(2, t_cache, t_all - t_cache)?;
                new_kv.push((k_new, v_new));
            }
            for i in 0..inputs.len() {
                let Some(q) = qs[i].take() else {
                    alive[i] = false;
                    continue;
                };
                let layer = &self.streams[inputs[i].stream].layers[l];
                // Grouped-query attention without repeating K/V (one fused node; K read in place).
                let att = crate::fused::attention_gqa(&q, &k_all, &v_all, Some(&masks[i]), scale)?;
                let att = crate::fused::merge_heads(&att, Some("attention.merge_heads"))?;
                let Some((o_proj, post_norm, mlp)) = &layer.post else {
                    alive[i] = false;
                    continue;
                };
                let x = gated_residual(&xs[i], &o_proj.forward(&att)?, gates[i].as_ref())?;
                let (y, g2) = post_norm.forward(&x, inputs[i].cond.as_ref())?;
                xs[i] = gated_residual(&x, &mlp.forward(&y)?, g2.as_ref())?;
            }
        }
        let mut hidden = Vec::with_capacity(inputs.len());
        for (i, s) in inputs.iter().enumerate() {
            hidden.push(match (&self.streams[s.stream].norm, alive[i]) {
                (Some(n), true) => Some(n.forward(&xs[i], s.cond.as_ref())?.0),
                _ => None,
            });
        }
        let mut valid = Vec::with_capacity(b * (t_all - t_cache));
        let mut next_pos = Vec::with_capacity(b);
        for r in 0..b {
            valid.extend_from_slice(&key_valid[r * t_all + t_cache..(r + 1) * t_all]);
            next_pos.push(key_valid[r * t_all..(r + 1) * t_all].iter().filter(|v| **v).count() as u32);
        }
        Ok(StreamsOut { hidden, kv: KvCache { layers: new_kv, blocks: key_blocks[t_cache..].to_vec(), valid, next_pos } })
    }
}
