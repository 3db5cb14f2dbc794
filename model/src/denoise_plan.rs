//! The cached sampler's preallocated path (issue L item 2): the Euler steps of one plan
//! (Eq. flow_sampling) run over buffers laid out once per plan, not as candle ops.
//!
//! At the CPU sizes an action-expert step is ~11 tokens through 4 layers of width 64: a few
//! million multiply-adds, as ~150 candle ops, each allocating its output and checking its
//! layouts. Everything that does not change between the steps of one plan is done once in
//! [`DenoisePlan::new`]: the expert's weights are read in place (their storage held for reading
//! while the plan lives), the cache's K/V copied into per-layer key/value buffers with room
//! for the action tokens, and the attention mask, the RoPE tables, the state token, the prior's
//! projection and every step's time condition (and from it each adaptive norm's scale, shift and
//! gate) computed. A step then runs the same kernels the fused candle ops run (`gemm` with the
//! same shapes and strides, the same softmax, GELU and norm loops, in the same order), writing
//! into buffers it reuses, so its chunk equals [`Policy::sample_with_prior_ops`]'s bit for bit
//! (tested in `model/tests/policy.rs`). Measured (docs/benchmarks.md, "Benchmark: cached
//! denoising"): the 10 steps run 1.3-1.9x faster than as candle ops; what remains is the
//! products themselves.
//!
//! Used by [`Policy::sample_with_prior`] when the fused kernels are on (CPU, f32) and the policy
//! conditions time through adaptive norms (pi0.5; every preset); otherwise the candle-op path.

use crate::fused::{gelu_and_grad, gemm_into, matmul_into, rms_scale, softmax_in_place};
use crate::multistream::{KvCache, MASKED};
use crate::nn::{Linear, Norm};
use crate::policy::{Policy, TimeMlp, ACTION_EXPERT};
use candle_core::{bail, Context, CpuStorage, Device, Module, Result, Storage, Tensor};

/// A weight read in place: the tensor's storage held for reading while the plan lives (no copy;
/// a training step that updates the weights waits for the plan to end).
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

/// One norm of the action expert: Gemma's RMSNorm (`1 + w`) or the adaptive one, whose
/// per-step modulation `[B, 3W]` (scale | shift | gate) is computed once per plan.
enum NormPlan {
    Rms { w1: Vec<f32>, eps: f32 },
    Ada { eps: f32, per_step: Vec<Vec<f32>> },
}

impl NormPlan {
    fn new(n: &Norm, conds: &[Vec<f32>], b: usize) -> Result<Self> {
        Ok(match n {
            Norm::Rms(r) => Self::Rms { w1: (r.weight.clone() + 1.0)?.flatten_all()?.to_vec1()?, eps: r.eps as f32 },
            Norm::Ada(a) => {
                let dense = Lin::new(&a.dense)?;
                if dense.o != 3 * a.dim {
                    bail!("adaptive norm: dense output {} is not 3 x {}", dense.o, a.dim);
                }
                let per_step = conds
                    .iter()
                    .map(|c| {
                        let mut m = vec![0f32; b * dense.o];
                        dense.apply(c, b, &mut m)?;
                        Ok(m)
                    })
                    .collect::<Result<Vec<_>>>()?;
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
                    let s = rms_scale(xr, *eps);
                    yr.iter_mut().zip(xr).zip(w1).for_each(|((y, x), w)| *y = x * s * w);
                }
                None
            }
            Self::Ada { eps, per_step } => {
                let m = &per_step[step];
                for (i, (xr, yr)) in x.chunks_exact(w).zip(y.chunks_exact_mut(w)).enumerate().take(b * t) {
                    let s = rms_scale(xr, *eps);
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

struct LayerPlan<'a> {
    ln1: NormPlan,
    q: Lin<'a>,
    k: Lin<'a>,
    v: Lin<'a>,
    o: Lin<'a>,
    ln2: NormPlan,
    gate: Lin<'a>,
    up: Lin<'a>,
    down: Lin<'a>,
    /// `[B, Hkv, S, Dh]`: the cache's K (RoPE applied) then this step's action tokens.
    keys: Vec<f32>,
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
    /// cached keys; `s = s_cache + t` keys in all
    s_cache: usize,
    s: usize,
    scale: f32,
    steps: usize,
    layers: Vec<LayerPlan<'a>>,
    final_norm: NormPlan,
    action_in: Lin<'a>,
    action_out: Lin<'a>,
    /// `[B, W]` state token, or None (state in the prefix)
    state_tok: Option<Vec<f32>>,
    /// `[B * K, W]` the prior's projection added to the action tokens (prior_condition)
    prior_add: Option<Vec<f32>>,
    /// `[B, T, S]` additive mask
    mask: Vec<f32>,
    /// `[B, T, Dh]` RoPE tables of the action tokens
    cos: Vec<f32>,
    sin: Vec<f32>,
    scratch: Scratch,
}

impl<'a> DenoisePlan<'a> {
    /// Lays out one plan for `policy` reading `cache`; None when this policy or device takes the
    /// candle-op path (fused kernels off, not CPU f32, time concatenated instead of adaRMS).
    pub fn new(
        policy: &'a Policy,
        cache: &KvCache,
        state: &Tensor,
        prior: Option<&Tensor>,
        batch: usize,
    ) -> Result<Option<Self>> {
        if !matches!(policy.time, TimeMlp::Ada { .. }) {
            return Ok(None);
        }
        let cfg = &policy.cfg;
        let ms = &policy.transformer;
        let stream = &ms.streams[ACTION_EXPERT];
        let on_cpu = |t: &Tensor| t.device().is_cpu() && t.dtype() == candle_core::DType::F32;
        let first_k = cache.layers.first().map(|l| &l.0);
        let Some(norm) = &stream.norm else { return Ok(None) };
        if !crate::fused::enabled() || !on_cpu(state) || !first_k.is_none_or(on_cpu) {
            return Ok(None);
        }
        // Every weight the steps read must be readable in place (contiguous f32 on the CPU).
        let mut lins = vec![&policy.action_in_proj, &policy.action_out_proj];
        let dense = |n: &'a Norm| match n {
            Norm::Ada(a) => Some(&a.dense),
            Norm::Rms(_) => None,
        };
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
        if !lins.iter().all(|l| Weight::new(l.weight()).is_some() && l.bias().is_none_or(|b| Weight::new(b).is_some())) {
            return Ok(None);
        }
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
        let conds = (0..n)
            .map(|i| {
                let rho = Tensor::full((1.0 - i as f64 * dt) as f32, b, &dev)?;
                let cond = policy.time_condition(&rho)?.context("adaRMS time condition")?;
                cond.flatten_all()?.to_vec1::<f32>()
            })
            .collect::<Result<Vec<_>>>()?;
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
        // Mask and positions exactly as MultiStream::forward builds them for this one block.
        let block = policy.action_block();
        let mut mask = vec![0f32; b * t * s];
        let mut pos = Vec::with_capacity(b * t);
        for r in 0..b {
            for qi in 0..t {
                let row = &mut mask[(r * t + qi) * s..][..s];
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
                let (Some(q), Some((o, ln2, mlp))) = (&l.q_proj, &l.post) else {
                    bail!("denoise plan: the action expert's layers must all produce outputs")
                };
                let lay = |c: &Tensor| -> Result<Vec<f32>> {
                    let c = c.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
                    if c.len() != b * hkv * s_cache * dh {
                        bail!("denoise plan: cached K/V of {} values, expected {}", c.len(), b * hkv * s_cache * dh);
                    }
                    let mut all = vec![0f32; b * hkv * s * dh];
                    for bg in 0..b * hkv {
                        all[bg * s * dh..][..s_cache * dh].copy_from_slice(&c[bg * s_cache * dh..][..s_cache * dh]);
                    }
                    Ok(all)
                };
                Ok(LayerPlan {
                    ln1: NormPlan::new(&l.input_layernorm, &conds, b)?,
                    q: Lin::new(q)?,
                    k: Lin::new(&l.k_proj)?,
                    v: Lin::new(&l.v_proj)?,
                    o: Lin::new(o)?,
                    ln2: NormPlan::new(ln2, &conds, b)?,
                    gate: Lin::new(&mlp.gate_proj)?,
                    up: Lin::new(&mlp.up_proj)?,
                    down: Lin::new(&mlp.down_proj)?,
                    keys: lay(ck)?,
                    values: lay(cv)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let final_norm = NormPlan::new(norm, &conds, b)?;
        let mlp_dim = layers.first().map_or(0, |l| l.gate.o);
        let scratch = Scratch {
            x: vec![0.0; b * t * w],
            y: vec![0.0; b * t * w],
            proj: vec![0.0; b * t * h * dh],
            q: vec![0.0; b * t * h * dh],
            kv: vec![0.0; b * t * hkv * dh],
            p: vec![0.0; h / hkv * t * s],
            att: vec![0.0; b * h * t * dh],
            merged: vec![0.0; b * t * h * dh],
            out: vec![0.0; b * t * w],
            g: vec![0.0; b * t * mlp_dim],
            u: vec![0.0; b * t * mlp_dim],
            head_in: vec![0.0; b * k * w],
            v: vec![0.0; b * k * d],
        };
        Ok(Some(Self {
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
            scale: (1.0 / (dh as f64).sqrt()) as f32,
            steps: n,
            layers,
            final_norm,
            action_in: Lin::new(&policy.action_in_proj)?,
            action_out: Lin::new(&policy.action_out_proj)?,
            state_tok,
            prior_add,
            mask,
            cos: cos.flatten_all()?.to_vec1()?,
            sin: sin.flatten_all()?.to_vec1()?,
            scratch,
        }))
    }

    /// One velocity `[B * K * D]` (into the scratch's `v`) for noisy actions `x` at Euler step `step`.
    fn velocity(&mut self, x: &[f32], step: usize) -> Result<()> {
        let (b, t, k, w) = (self.b, self.t, self.k, self.w);
        let (h, hkv, dh, s, s_cache) = (self.h, self.hkv, self.dh, self.s, self.s_cache);
        let rope = Rope { b, t, dh, cos: &self.cos, sin: &self.sin };
        let sc = &mut self.scratch;
        // Action tokens: [state token;] action_in_proj(x) (+ the prior's projection).
        self.action_in.apply(x, b * k, &mut sc.out)?;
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
        for l in &mut self.layers {
            let gate = l.ln1.apply(&sc.x, &mut sc.y, (b, t, w), step);
            l.q.apply(&sc.y, b * t, &mut sc.proj)?;
            rope.heads(&sc.proj, &mut sc.q, h, true);
            // K and V of the action tokens go after the cache's in this layer's buffers.
            for (lin, rotate, dst) in [(&l.k, true, &mut l.keys), (&l.v, false, &mut l.values)] {
                lin.apply(&sc.y, b * t, &mut sc.proj)?;
                rope.heads(&sc.proj, &mut sc.kv, hkv, rotate);
                for bg in 0..b * hkv {
                    dst[(bg * s + s_cache) * dh..][..t * dh].copy_from_slice(&sc.kv[bg * t * dh..][..t * dh]);
                }
            }
            // Grouped-query attention, as fused::attention_gqa: per K/V group its query heads
            // stacked over the tokens, scores, mask, softmax, then the values.
            for bi in 0..b {
                for g in 0..hkv {
                    let qg = &sc.q[(bi * hkv + g) * rows * dh..][..rows * dh];
                    let kg = &l.keys[(bi * hkv + g) * s * dh..][..s * dh];
                    let vg = &l.values[(bi * hkv + g) * s * dh..][..s * dh];
                    let p = &mut sc.p[..rows * s];
                    matmul_into((rows, s, dh), p, (qg, dh, 1), (kg, 1, dh), self.scale)?;
                    for (r, row) in p.chunks_exact_mut(s).enumerate() {
                        let m = &self.mask[(bi * t + r % t) * s..][..s];
                        row.iter_mut().zip(m).for_each(|(x, m)| *x += m);
                        softmax_in_place(row);
                    }
                    let og = &mut sc.att[(bi * hkv + g) * rows * dh..][..rows * dh];
                    matmul_into((rows, dh, s), og, (p, s, 1), (vg, dh, 1), 1.0)?;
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
            l.o.apply(&sc.merged, b * t, &mut sc.out)?;
            residual(&mut sc.x, &sc.out[..b * t * w], gate, t, w);
            let g2 = l.ln2.apply(&sc.x, &mut sc.y, (b, t, w), step);
            l.gate.apply(&sc.y, b * t, &mut sc.g)?;
            l.up.apply(&sc.y, b * t, &mut sc.u)?;
            let n = b * t * l.gate.o;
            sc.g[..n].iter_mut().zip(&sc.u[..n]).for_each(|(a, u)| *a = gelu_and_grad(*a).0 * u);
            l.down.apply(&sc.g, b * t, &mut sc.out)?;
            residual(&mut sc.x, &sc.out[..b * t * w], g2, t, w);
        }
        self.final_norm.apply(&sc.x, &mut sc.y, (b, t, w), step);
        for bi in 0..b {
            sc.head_in[bi * k * w..][..k * w].copy_from_slice(&sc.y[(bi * t + t - k) * w..][..k * w]);
        }
        self.action_out.apply(&sc.head_in, b * k, &mut sc.v)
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
