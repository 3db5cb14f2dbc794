//! The cached sampler's preallocated path (issue L item 2): the Euler steps of one plan
//! (Eq. flow_sampling) run over buffers laid out once per plan, not as candle ops.
//!
//! At the CPU sizes an action-expert step is ~11 tokens through 4 layers of width 64: 2.6 M
//! multiply-adds, as ~150 candle ops, each allocating its output and checking its layouts.
//! Everything that does not change between the steps of one plan is done once in
//! [`DenoisePlan::new`]: the expert's weights packed transposed into panels for the products
//! ([`ExpertLayout`]; the flow-denoiser packs them once when it loads), the cache's keys
//! transposed and its values copied into per-layer buffers with room for the action tokens,
//! and the attention mask, the RoPE tables, the state token, the prior's projection and every
//! step's time condition (and from it each adaptive norm's scale, shift and gate, all steps in
//! one product) computed. A step then runs `plan_kernels`'s kernels (no packing per product,
//! the softmax, the GELU and the norms' sums 8 lanes at a time) into buffers it reuses. Its products and softmax
//! sum in another order than the candle ops' `gemm`, so its chunk equals
//! [`Policy::sample_with_prior_ops`]'s to rounding (4.8e-7 at most over the tested variants;
//! `model/tests/policy.rs`). Measured (docs/benchmarks.md, "Benchmark: cached denoising"): the
//! plan's steps do their multiply-adds 1.2-1.3x faster than the prefix does its own, and cached
//! sampling costs 1.41-1.45x one uncached forward at `small`.
//!
//! Used by [`Policy::sample_with_prior`] when the fused kernels are on (CPU, f32) and the policy
//! conditions time through adaptive norms (pi0.5; every preset); otherwise the candle-op path.

use crate::fused::gemm_into;
use crate::multistream::{KvCache, MASKED};
use crate::nn::{Linear, Norm};
use crate::plan_kernels::{gelu_times, masked_softmax, pack_panels, rms_scale8, rows_by_panels, rows_by_vectors};
use crate::policy::{Policy, TimeMlp, ACTION_EXPERT};
use candle_core::{bail, Context, CpuStorage, Device, Module, Result, Storage, Tensor};

/// A weight read in place: the tensor's storage held for reading while it is packed or read.
struct Weight<'a> {
    storage: parking_lot::RwLockReadGuard<'a, Storage>,
    start: usize,
    len: usize,
}

impl<'a> Weight<'a> {
    /// None unless `t` is a contiguous f32 CPU tensor.
    fn new(t: &'a Tensor) -> Option<Self> {
        let (storage, layout) = t.storage_and_layout();
        let ok = matches!(&*storage, Storage::Cpu(CpuStorage::F32(_))) && layout.is_contiguous();
        let start = layout.start_offset();
        ok.then(|| Self { storage, start, len: t.elem_count() })
    }

    fn get(&self) -> &[f32] {
        match &*self.storage {
            Storage::Cpu(CpuStorage::F32(v)) => &v[self.start..self.start + self.len],
            _ => &[],
        }
    }
}

/// A linear layer `x W^T + b` over its weight `[O, K]` and bias `[O]`, read in place.
struct Lin<'a> {
    w: Weight<'a>,
    b: Option<Weight<'a>>,
    o: usize,
    k: usize,
}

impl<'a> Lin<'a> {
    fn new(l: &'a Linear) -> Result<Self> {
        let (o, k) = l.weight().dims2()?;
        let w =
            Weight::new(l.weight()).ok_or_else(|| candle_core::Error::Msg("denoise plan: weight not contiguous f32".into()))?;
        let b = match l.bias() {
            Some(b) => {
                Some(Weight::new(b).ok_or_else(|| candle_core::Error::Msg("denoise plan: bias not contiguous f32".into()))?)
            }
            None => None,
        };
        Ok(Self { w, b, o, k })
    }

    /// `out[n, O] = x[n, K] W^T + b`, as `fused::linear` computes it.
    fn apply(&self, x: &[f32], n: usize, out: &mut [f32]) -> Result<()> {
        let out = &mut out[..n * self.o];
        if let Some(b) = &self.b {
            out.chunks_exact_mut(self.o.max(1)).for_each(|r| r.copy_from_slice(b.get()));
        }
        gemm_into((n, self.o, self.k), out, (&x[..n * self.k], self.k, 1), (self.w.get(), 1, self.k), 1.0, self.b.is_some())
    }
}

/// A linear layer of the steps, `x W^T + b`, with `W^T [K, O]` packed into panels of 16
/// columns ([`pack_panels`]) for [`rows_by_panels`].
#[derive(Clone)]
struct LinT {
    panels: Vec<f32>,
    b: Option<Vec<f32>>,
    o: usize,
    k: usize,
}

impl LinT {
    fn new(l: &Linear) -> Result<Self> {
        let lin = Lin::new(l)?;
        let (o, k) = (lin.o, lin.k);
        // W [O, K] read as W^T [K, O]: row stride 1, column stride K.
        let panels = pack_panels(lin.w.get(), (k, o), (1, k));
        Ok(Self { panels, b: lin.b.as_ref().map(|b| b.get().to_vec()), o, k })
    }

    /// `out[n, O] = x[n, K] W^T + b`.
    fn apply(&self, x: &[f32], n: usize, out: &mut [f32]) {
        let out = &mut out[..n * self.o];
        if let Some(b) = &self.b {
            out.chunks_exact_mut(self.o.max(1)).for_each(|r| r.copy_from_slice(b));
        }
        rows_by_panels((n, self.o, self.k), (x, self.k), &self.panels, (out, self.o), 1.0, self.b.is_some());
    }
}

/// One norm of the action expert: Gemma's RMSNorm (`1 + w`) or the adaptive one, whose
/// per-step modulation `[B, 3W]` (scale | shift | gate) is computed once per plan.
enum NormPlan {
    Rms { w1: Vec<f32>, eps: f32 },
    Ada { eps: f32, per_step: Vec<Vec<f32>> },
}

impl NormPlan {
    /// `conds`: every step's time condition, `[steps * B, W]` (step-major).
    fn new(n: &Norm, conds: &[f32], steps: usize, b: usize) -> Result<Self> {
        Ok(match n {
            Norm::Rms(r) => Self::Rms { w1: (r.weight.clone() + 1.0)?.flatten_all()?.to_vec1()?, eps: r.eps as f32 },
            Norm::Ada(a) => {
                let dense = Lin::new(&a.dense)?;
                if dense.o != 3 * a.dim {
                    bail!("adaptive norm: dense output {} is not 3 x {}", dense.o, a.dim);
                }
                // All steps' modulations in one product, then one `[B, 3W]` slab per step.
                let mut all = vec![0f32; steps * b * dense.o];
                dense.apply(conds, steps * b, &mut all)?;
                let per_step = all.chunks_exact(b * dense.o).map(<[f32]>::to_vec).collect();
                Self::Ada { eps: a.eps as f32, per_step }
            }
        })
    }

    /// `y = norm(x)` for `[B, T, W]` at Euler step `step`; the residual gate `[B, 3W]` slab
    /// (read at offset 2W of each row) for the adaptive norm.
    fn apply<'a>(&'a self, x: &[f32], y: &mut [f32], (b, t, w): (usize, usize, usize), step: usize) -> Option<&'a [f32]> {
        match self {
            Self::Rms { w1, eps } => {
                for (xr, yr) in x.chunks_exact(w).zip(y.chunks_exact_mut(w)) {
                    let s = rms_scale8(xr, *eps);
                    yr.iter_mut().zip(xr).zip(w1).for_each(|((y, x), w)| *y = x * s * w);
                }
                None
            }
            Self::Ada { eps, per_step } => {
                let m = &per_step[step];
                for (i, (xr, yr)) in x.chunks_exact(w).zip(y.chunks_exact_mut(w)).enumerate().take(b * t) {
                    let s = rms_scale8(xr, *eps);
                    let row = &m[(i / t) * 3 * w..][..3 * w];
                    let (sc, sh) = (&row[..w], &row[w..2 * w]);
                    for j in 0..w {
                        yr[j] = (xr[j] * s) * (1.0 + sc[j]) + sh[j];
                    }
                }
                Some(m)
            }
        }
    }
}

/// `x += y * gate` (gate per batch row at offset 2W of its `[3W]` modulation), or `x += y`.
fn residual(x: &mut [f32], y: &[f32], gate: Option<&[f32]>, t: usize, w: usize) {
    match gate {
        Some(m) => {
            for (i, (xr, yr)) in x.chunks_exact_mut(w).zip(y.chunks_exact(w)).enumerate() {
                let g = &m[(i / t) * 3 * w + 2 * w..][..w];
                for j in 0..w {
                    xr[j] += yr[j] * g[j];
                }
            }
        }
        None => x.iter_mut().zip(y).for_each(|(x, y)| *x += y),
    }
}

/// One layer's step weights, packed.
#[derive(Clone)]
struct LayerWeights {
    q: LinT,
    k: LinT,
    v: LinT,
    o: LinT,
    gate: LinT,
    up: LinT,
    down: LinT,
}

/// The action expert's step weights packed for the plan's products (`W^T` in panels): what a
/// plan copies out of the policy. A plan packs them itself ([`DenoisePlan::new`]); a caller
/// whose weights no longer change (the flow-denoiser, after loading) builds this once and
/// passes it to every plan ([`DenoisePlan::with_layout`], [`Policy::sample_with_layout`]). It
/// is a copy: after the policy's weights change it must be built again. A layout is refused
/// for a policy other than the one it was built from (it records its weight tensors' ids).
#[derive(Clone)]
pub struct ExpertLayout {
    layers: Vec<LayerWeights>,
    action_in: LinT,
    action_out: LinT,
    sources: Vec<candle_core::TensorId>,
}

impl ExpertLayout {
    /// None where the plan does not apply (see [`DenoisePlan::new`]).
    pub fn new(policy: &Policy) -> Result<Option<Self>> {
        if !plan_applies(policy) {
            return Ok(None);
        }
        let stream = &policy.transformer.streams[ACTION_EXPERT];
        let layers = stream
            .layers
            .iter()
            .map(|l| {
                let (Some(q), Some((o, _, mlp))) = (&l.q_proj, &l.post) else {
                    bail!("denoise plan: the action expert's layers must all produce outputs")
                };
                Ok(LayerWeights {
                    q: LinT::new(q)?,
                    k: LinT::new(&l.k_proj)?,
                    v: LinT::new(&l.v_proj)?,
                    o: LinT::new(o)?,
                    gate: LinT::new(&mlp.gate_proj)?,
                    up: LinT::new(&mlp.up_proj)?,
                    down: LinT::new(&mlp.down_proj)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let action_in = LinT::new(&policy.action_in_proj)?;
        let action_out = LinT::new(&policy.action_out_proj)?;
        Ok(Some(Self { layers, action_in, action_out, sources: layout_sources(policy) }))
    }
}

/// The ids of the weight tensors a layout copies, in a fixed order.
fn layout_sources(policy: &Policy) -> Vec<candle_core::TensorId> {
    let mut ids = vec![policy.action_in_proj.weight().id(), policy.action_out_proj.weight().id()];
    for l in &policy.transformer.streams[ACTION_EXPERT].layers {
        ids.extend([l.k_proj.weight().id(), l.v_proj.weight().id()]);
        ids.extend(l.q_proj.as_ref().map(|q| q.weight().id()));
        if let Some((o, _, mlp)) = &l.post {
            ids.extend([o.weight().id(), mlp.gate_proj.weight().id(), mlp.up_proj.weight().id(), mlp.down_proj.weight().id()]);
        }
    }
    ids
}

/// The plan's conditions on the policy: fused kernels on, adaRMS time, a final norm, and every
/// weight the steps read a contiguous f32 CPU tensor.
fn plan_applies(policy: &Policy) -> bool {
    if !matches!(policy.time, TimeMlp::Ada { .. }) || !crate::fused::enabled() {
        return false;
    }
    let stream = &policy.transformer.streams[ACTION_EXPERT];
    let Some(norm) = &stream.norm else { return false };
    let mut lins = vec![&policy.action_in_proj, &policy.action_out_proj];
    fn dense(n: &Norm) -> Option<&Linear> {
        match n {
            Norm::Ada(a) => Some(&a.dense),
            Norm::Rms(_) => None,
        }
    }
    lins.extend(dense(norm));
    for l in &stream.layers {
        lins.extend([&l.k_proj, &l.v_proj]);
        lins.extend(&l.q_proj);
        lins.extend(dense(&l.input_layernorm));
        if let Some((o, ln2, mlp)) = &l.post {
            lins.extend([o, &mlp.gate_proj, &mlp.up_proj, &mlp.down_proj]);
            lins.extend(dense(ln2));
        }
    }
    lins.iter().all(|l| Weight::new(l.weight()).is_some() && l.bias().is_none_or(|b| Weight::new(b).is_some()))
}

struct LayerPlan {
    ln1: NormPlan,
    ln2: NormPlan,

    /// `[B, Hkv, Dh, S8]`: K transposed, the cache's keys (RoPE applied) then this step's action
    /// tokens in columns `s_cache..s`, each row padded to `S8` (a multiple of 8) with zeros.
    keys_t: Vec<f32>,
    /// `[B, Hkv, S, Dh]` (+ 8 values of slack: the kernel reads whole vectors of each row).
    values: Vec<f32>,
}

/// Reused per-step buffers.
struct Scratch {
    x: Vec<f32>,
    y: Vec<f32>,
    proj: Vec<f32>,
    q: Vec<f32>,
    kv: Vec<f32>,
    p: Vec<f32>,
    att: Vec<f32>,
    merged: Vec<f32>,
    out: Vec<f32>,
    g: Vec<f32>,
    u: Vec<f32>,
    head_in: Vec<f32>,
    v: Vec<f32>,
}

/// The action tokens' RoPE tables `[B, T, Dh]` (Gemma layout: rotate halves).
struct Rope<'a> {
    b: usize,
    t: usize,
    dh: usize,
    cos: &'a [f32],
    sin: &'a [f32],
}

impl Rope<'_> {
    /// `[B, n, T, Dh]` heads from `[B, T, n * Dh]` tokens, rotated when `rotate` (as
    /// `fused::split_heads` then `fused::rope`).
    fn heads(&self, src: &[f32], dst: &mut [f32], n: usize, rotate: bool) {
        let (t, dh, half) = (self.t, self.dh, self.dh / 2);
        for bi in 0..self.b {
            for hi in 0..n {
                for ti in 0..t {
                    let xr = &src[((bi * t + ti) * n + hi) * dh..][..dh];
                    let yr = &mut dst[((bi * n + hi) * t + ti) * dh..][..dh];
                    if rotate {
                        let c = &self.cos[(bi * t + ti) * dh..][..dh];
                        let s = &self.sin[(bi * t + ti) * dh..][..dh];
                        for j in 0..half {
                            yr[j] = xr[j] * c[j] - xr[j + half] * s[j];
                            yr[j + half] = xr[j + half] * c[j + half] + xr[j] * s[j + half];
                        }
                    } else {
                        yr.copy_from_slice(xr);
                    }
                }
            }
        }
    }
}

/// One plan's Euler integration, laid out once (see the module docs).
pub struct DenoisePlan<'a> {
    b: usize,
    /// action-block tokens (state token + chunk, or the chunk)
    t: usize,
    k: usize,
    d: usize,
    w: usize,
    h: usize,
    hkv: usize,
    dh: usize,
    /// cached keys; `s = s_cache + t` keys in all, `s8` rounded up to a multiple of 8
    s_cache: usize,
    s: usize,
    s8: usize,
    scale: f32,
    steps: usize,
    layers: Vec<LayerPlan>,
    final_norm: NormPlan,
    weights: std::borrow::Cow<'a, ExpertLayout>,
    /// `[B, W]` state token, or None (state in the prefix)
    state_tok: Option<Vec<f32>>,
    /// `[B * K, W]` the prior's projection added to the action tokens (prior_condition)
    prior_add: Option<Vec<f32>>,
    /// `[B, T, S8]` additive mask (the padding keys s.. masked)
    mask: Vec<f32>,
    /// `[B, T, Dh]` RoPE tables of the action tokens
    cos: Vec<f32>,
    sin: Vec<f32>,
    scratch: Scratch,
}

impl<'a> DenoisePlan<'a> {
    /// Lays out one plan for `policy` reading `cache`, packing the expert's weights for it; None
    /// when this policy or device takes the candle-op path (fused kernels off, not CPU f32, time
    /// concatenated instead of adaRMS).
    pub fn new(
        policy: &'a Policy,
        cache: &KvCache,
        state: &Tensor,
        prior: Option<&Tensor>,
        batch: usize,
    ) -> Result<Option<Self>> {
        if !Self::inputs_apply(cache, state) {
            return Ok(None);
        }
        match ExpertLayout::new(policy)? {
            Some(l) => Self::build(policy, std::borrow::Cow::Owned(l), cache, state, prior, batch).map(Some),
            None => Ok(None),
        }
    }

    /// [`DenoisePlan::new`] reading the packed weights from `layout`, built once from this
    /// `policy` ([`ExpertLayout::new`]); an error for a layout of another policy.
    pub fn with_layout(
        policy: &'a Policy,
        layout: &'a ExpertLayout,
        cache: &KvCache,
        state: &Tensor,
        prior: Option<&Tensor>,
        batch: usize,
    ) -> Result<Option<Self>> {
        if !Self::inputs_apply(cache, state) || !plan_applies(policy) {
            return Ok(None);
        }
        if layout.sources != layout_sources(policy) {
            bail!("denoise plan: the expert layout was built from another policy's weights");
        }
        Self::build(policy, std::borrow::Cow::Borrowed(layout), cache, state, prior, batch).map(Some)
    }

    fn inputs_apply(cache: &KvCache, state: &Tensor) -> bool {
        let on_cpu = |t: &Tensor| t.device().is_cpu() && t.dtype() == candle_core::DType::F32;
        on_cpu(state) && cache.layers.first().map(|l| &l.0).is_none_or(on_cpu)
    }

    fn build(
        policy: &'a Policy,
        weights: std::borrow::Cow<'a, ExpertLayout>,
        cache: &KvCache,
        state: &Tensor,
        prior: Option<&Tensor>,
        batch: usize,
    ) -> Result<Self> {
        let cfg = &policy.cfg;
        let ms = &policy.transformer;
        let stream = &ms.streams[ACTION_EXPERT];
        let Some(norm) = &stream.norm else { bail!("denoise plan: the action expert has no final norm") };
        let (b, k, d, w) = (batch, cfg.chunk, cfg.action_dim, stream.cfg.width);
        let (h, hkv, dh) = (ms.num_heads, ms.num_kv_heads, ms.head_dim);
        if cache.layers.len() != ms.depth || cache.batch() != b {
            bail!(
                "denoise plan: cache of {} layers and batch {}, the model {} layers, batch {b}",
                cache.layers.len(),
                cache.batch(),
                ms.depth
            );
        }
        let dev = Device::Cpu;
        // Every step's time condition, as embed_suffix computes it.
        let n = cfg.denoise_steps;
        let dt = 1.0 / n as f64;
        // Every step's time condition in one pass: rho of step i for each batch row, `[n * B]`.
        let rho: Vec<f32> = (0..n).flat_map(|i| std::iter::repeat_n((1.0 - i as f64 * dt) as f32, b)).collect();
        let conds = policy
            .time_condition(&Tensor::from_vec(rho, n * b, &dev)?)?
            .context("adaRMS time condition")?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let state_tok = match &policy.state_proj {
            Some(sp) => Some(sp.forward(state)?.flatten_all()?.to_vec1::<f32>()?),
            None => None,
        };
        let prior_add = match policy.prior_projection(prior, &[b, k, d])? {
            Some(pa) => Some(pa.flatten_all()?.to_vec1::<f32>()?),
            None => None,
        };
        let t = k + usize::from(state_tok.is_some());
        let (s_cache, s) = (cache.len(), cache.len() + t);
        let s8 = s.div_ceil(8) * 8;
        // Mask and positions exactly as MultiStream::forward builds them for this one block.
        let block = policy.action_block();
        // Rows padded to s8 keys: the padding keys masked, so that every softmax runs over
        // whole vectors (the padding columns of K^T are zeros, their weights exp(-1e30) = 0).
        let mut mask = vec![0f32; b * t * s8];
        let mut pos = Vec::with_capacity(b * t);
        for r in 0..b {
            for qi in 0..t {
                let row = &mut mask[(r * t + qi) * s8..][..s8];
                row[s..].iter_mut().for_each(|m| *m = MASKED);
                for (kk, slot) in row[..s_cache].iter_mut().enumerate() {
                    if !(cache.valid[r * s_cache + kk] && cache.blocks[kk] <= block) {
                        *slot = MASKED;
                    }
                }
            }
            pos.extend((0..t as u32).map(|i| cache.next_pos[r] + i));
        }
        let (cos, sin) = ms.rope.tables(&pos, b, t)?;
        let layers = stream
            .layers
            .iter()
            .zip(&cache.layers)
            .map(|(l, (ck, cv))| {
                let Some((_, ln2, _)) = &l.post else {
                    bail!("denoise plan: the action expert's layers must all produce outputs")
                };
                let read = |c: &Tensor| -> Result<Vec<f32>> {
                    let c = c.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
                    if c.len() != b * hkv * s_cache * dh {
                        bail!("denoise plan: cached K/V of {} values, expected {}", c.len(), b * hkv * s_cache * dh);
                    }
                    Ok(c)
                };
                let (ck, cv) = (read(ck)?, read(cv)?);
                let mut keys_t = vec![0f32; b * hkv * dh * s8];
                let mut values = vec![0f32; b * hkv * s * dh + 8];
                for bg in 0..b * hkv {
                    let src = &ck[bg * s_cache * dh..][..s_cache * dh];
                    let dst = &mut keys_t[bg * dh * s8..][..dh * s8];
                    for (j, row) in src.chunks_exact(dh).enumerate() {
                        for (d, v) in row.iter().enumerate() {
                            dst[d * s8 + j] = *v;
                        }
                    }
                    values[bg * s * dh..][..s_cache * dh].copy_from_slice(&cv[bg * s_cache * dh..][..s_cache * dh]);
                }
                Ok(LayerPlan {
                    ln1: NormPlan::new(&l.input_layernorm, &conds, n, b)?,
                    ln2: NormPlan::new(ln2, &conds, n, b)?,
                    keys_t,
                    values,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let final_norm = NormPlan::new(norm, &conds, n, b)?;
        let mlp_dim = weights.layers.first().map_or(0, |l| l.gate.o);
        let scratch = Scratch {
            x: vec![0.0; b * t * w],
            y: vec![0.0; b * t * w],
            proj: vec![0.0; b * t * h * dh],
            q: vec![0.0; b * t * h * dh],
            kv: vec![0.0; b * t * hkv * dh],
            p: vec![0.0; h / hkv * t * s8],
            att: vec![0.0; b * h * t * dh],
            merged: vec![0.0; b * t * h * dh],
            out: vec![0.0; b * t * w],
            g: vec![0.0; b * t * mlp_dim],
            u: vec![0.0; b * t * mlp_dim],
            head_in: vec![0.0; b * k * w],
            v: vec![0.0; b * k * d],
        };
        if weights.layers.len() != layers.len() {
            bail!("denoise plan: a layout of {} layers for {}", weights.layers.len(), layers.len());
        }
        Ok(Self {
            b,
            t,
            k,
            d,
            w,
            h,
            hkv,
            dh,
            s_cache,
            s,
            s8,
            scale: (1.0 / (dh as f64).sqrt()) as f32,
            steps: n,
            layers,
            final_norm,
            weights,
            state_tok,
            prior_add,
            mask,
            cos: cos.flatten_all()?.to_vec1()?,
            sin: sin.flatten_all()?.to_vec1()?,
            scratch,
        })
    }

    /// One velocity `[B * K * D]` (into the scratch's `v`) for noisy actions `x` at Euler step `step`.
    fn velocity(&mut self, x: &[f32], step: usize) -> Result<()> {
        let (b, t, k, w) = (self.b, self.t, self.k, self.w);
        let (h, hkv, dh, s, s8, s_cache) = (self.h, self.hkv, self.dh, self.s, self.s8, self.s_cache);
        let rope = Rope { b, t, dh, cos: &self.cos, sin: &self.sin };
        let sc = &mut self.scratch;
        // Action tokens: [state token;] action_in_proj(x) (+ the prior's projection).
        let lw = &*self.weights;
        lw.action_in.apply(x, b * k, &mut sc.out);
        if let Some(pa) = &self.prior_add {
            sc.out[..b * k * w].iter_mut().zip(pa).for_each(|(a, p)| *a += p);
        }
        for bi in 0..b {
            let mut at = bi * t * w;
            if let Some(st) = &self.state_tok {
                sc.x[at..at + w].copy_from_slice(&st[bi * w..][..w]);
                at += w;
            }
            sc.x[at..at + k * w].copy_from_slice(&sc.out[bi * k * w..][..k * w]);
        }
        let rows = h / hkv * t;
        for (l, wl) in self.layers.iter_mut().zip(&lw.layers) {
            let gate = l.ln1.apply(&sc.x, &mut sc.y, (b, t, w), step);
            wl.q.apply(&sc.y, b * t, &mut sc.proj);
            rope.heads(&sc.proj, &mut sc.q, h, true);
            // K and V of the action tokens go after the cache's in this layer's buffers (K into
            // the columns s_cache.. of its transpose).
            wl.k.apply(&sc.y, b * t, &mut sc.proj);
            rope.heads(&sc.proj, &mut sc.kv, hkv, true);
            for bg in 0..b * hkv {
                let dst = &mut l.keys_t[bg * dh * s8..][..dh * s8];
                for (ti, row) in sc.kv[bg * t * dh..][..t * dh].chunks_exact(dh).enumerate() {
                    for (d, v) in row.iter().enumerate() {
                        dst[d * s8 + s_cache + ti] = *v;
                    }
                }
            }
            wl.v.apply(&sc.y, b * t, &mut sc.proj);
            rope.heads(&sc.proj, &mut sc.kv, hkv, false);
            for bg in 0..b * hkv {
                l.values[(bg * s + s_cache) * dh..][..t * dh].copy_from_slice(&sc.kv[bg * t * dh..][..t * dh]);
            }
            // Grouped-query attention, as fused::attention_gqa: per K/V group its query heads
            // stacked over the tokens, scores, mask, softmax, then the values.
            for bi in 0..b {
                for g in 0..hkv {
                    let bg = bi * hkv + g;
                    let qg = &sc.q[bg * rows * dh..][..rows * dh];
                    let kt = &l.keys_t[bg * dh * s8..][..dh * s8];
                    // From the group's first value to the buffer's end: the kernel reads whole
                    // vectors of each row (the slack covers the last row's).
                    let vg = &l.values[bg * s * dh..];
                    let p = &mut sc.p[..rows * s8];
                    rows_by_vectors((rows, s8, dh), (qg, dh), (kt, s8), (p, s8), self.scale, false);
                    for (r, row) in p.chunks_exact_mut(s8).enumerate() {
                        masked_softmax(row, &self.mask[(bi * t + r % t) * s8..][..s8]);
                    }
                    let og = &mut sc.att[bg * rows * dh..][..rows * dh];
                    rows_by_vectors((rows, dh, s), (p, s8), (vg, dh), (og, dh), 1.0, false);
                }
            }
            // [B, H, T, Dh] -> [B, T, H * Dh]
            for bi in 0..b {
                for hi in 0..h {
                    for ti in 0..t {
                        sc.merged[((bi * t + ti) * h + hi) * dh..][..dh]
                            .copy_from_slice(&sc.att[((bi * h + hi) * t + ti) * dh..][..dh]);
                    }
                }
            }
            wl.o.apply(&sc.merged, b * t, &mut sc.out);
            residual(&mut sc.x, &sc.out[..b * t * w], gate, t, w);
            let g2 = l.ln2.apply(&sc.x, &mut sc.y, (b, t, w), step);
            wl.gate.apply(&sc.y, b * t, &mut sc.g);
            wl.up.apply(&sc.y, b * t, &mut sc.u);
            let n = b * t * wl.gate.o;
            gelu_times(&mut sc.g[..n], &sc.u[..n]);
            wl.down.apply(&sc.g, b * t, &mut sc.out);
            residual(&mut sc.x, &sc.out[..b * t * w], g2, t, w);
        }
        self.final_norm.apply(&sc.x, &mut sc.y, (b, t, w), step);
        for bi in 0..b {
            sc.head_in[bi * k * w..][..k * w].copy_from_slice(&sc.y[(bi * t + t - k) * w..][..k * w]);
        }
        lw.action_out.apply(&sc.head_in, b * k, &mut sc.v);
        Ok(())
    }

    /// A_t from `noise` `[B, K, D]` by the plan's Euler steps (`x <- x - dt v`).
    pub fn sample(&mut self, noise: &Tensor) -> Result<Tensor> {
        let (b, k, d) = (self.b, self.k, self.d);
        if noise.dims() != [b, k, d] {
            bail!("denoise plan: noise {:?}, expected {:?}", noise.dims(), [b, k, d]);
        }
        let mut x = noise.flatten_all()?.to_vec1::<f32>()?;
        let dt = (1.0 / self.steps as f64) as f32;
        for i in 0..self.steps {
            self.velocity(&x, i)?;
            // candle's `x - v * dt`: the product is an affine map `v * dt + 0`.
            x.iter_mut().zip(&self.scratch.v).for_each(|(x, v)| *x -= v * dt + 0.0);
        }
        Tensor::from_vec(x, (b, k, d), noise.device())
    }
}
