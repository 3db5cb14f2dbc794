//! Fused CPU kernels with hand-written backward passes.
//!
//! candle composes a norm, a GELU or a softmax from 5-10 primitive ops, each one allocating a
//! tensor and walking memory again, and their backward doubles that. candle's own fused
//! `rms_norm` / `layer_norm` / `softmax_last_dim` kernels have no backward at all (gradients
//! upstream of them silently vanish). The ops here do one pass forward and one pass backward:
//!
//! | op | forward | backward (per row of width D) |
//! |---|---|---|
//! | [`rms_norm`] | `y = x * s * w`, `s = (mean(x^2) + eps)^-1/2` | `dx = s (g w - x^ mean(g w x^))`, `dw = sum g x^` |
//! | [`layer_norm`] | `y = (x - mu) s w + b` | `dx = s (g w - mean(g w) - x^ mean(g w x^))`, `dw = sum g x^`, `db = sum g` |
//! | [`gelu_tanh`] | `0.5 x (1 + tanh(c (x + 0.044715 x^3)))` | `dx = g gelu'(x)` |
//! | [`geglu`] | `gelu_tanh(a) * b` (Gemma's MLP) | `da = g b gelu'(a)`, `db = g gelu(a)` |
//! | [`softmax_last_dim`], [`masked_softmax`] | `softmax(x [+ mask])` | `dx = y (g - sum g y)` |
//! | [`rope`] | `x cos + [-x2, x1] sin` (tables broadcast over heads) | `dx = g cos + rot^T(g sin)` |
//! | [`attention_gqa`] | `softmax(scale q k^T + mask) v`, grouped K/V heads, one node | probabilities recomputed per group; `dq, dk, dv` by four products |
//! | [`linear`], [`add_trailing`] | `x W^T + b` as one 2-D product and a bias add | `db` = row sums (candle's broadcast reduction is strided) |
//! | [`modulate`] | `x (1 + scale) + shift`, scale and shift `[B, 1, D]` | `dx = g (1 + scale)`, `dscale = sum_t g x`, `dshift = sum_t g` |
//! | [`gated_residual`] | `x + y gate`, gate `[B, 1, D]` | `dx = g`, `dy = g gate`, `dgate = sum_t g y` |
//! | [`adamw_update`] | in place, no allocation: the moments from g, then theta from m, v | (an optimizer step) |
//!
//! They run for contiguous f32 tensors on the CPU (every model of the project); any other
//! dtype or device takes the composition of primitive ops ([`reference`]), which the tests
//! compare them against (values and gradients) and check with finite differences.

use candle_core::backend::BackendStorage;
use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, InplaceOp2, InplaceOp3, Layout, Result, Shape, Tensor, D,
};

pub(crate) const GELU_C: f32 = 0.797_884_6; // sqrt(2/pi)
pub(crate) const GELU_A: f32 = 0.044_715;

/// `n` floats for a kernel's output, not zero-filled: `vec![0.0; n]` zero-fills through `memset`,
/// which for outputs that are overwritten anyway was 3.5% of a training step under `perf`.
/// candle's own CPU backend allocates its outputs this way (`alloc_uninit`).
///
/// # Safety
/// The caller writes every element before any is read, and returns none unwritten.
#[allow(clippy::uninit_vec)]
unsafe fn output_buffer(n: usize) -> Vec<f32> {
    let mut v = Vec::with_capacity(n);
    // SAFETY: capacity n was just reserved; the caller's contract covers the contents.
    unsafe { v.set_len(n) };
    v
}

fn slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let Some((a, b)) = l.contiguous_offsets() else { bail!("{op}: input is not contiguous") };
    match s {
        CpuStorage::F32(v) => Ok(&v[a..b]),
        other => bail!("{op}: f32 only, got {:?}", other.dtype()),
    }
}

fn last_dim(l: &Layout, op: &str) -> Result<usize> {
    match l.dims().last() {
        Some(&d) if d > 0 => Ok(d),
        _ => bail!("{op}: needs a non-empty last dimension, got shape {:?}", l.dims()),
    }
}

static ENABLED: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(2);

/// Whether the fused kernels are used: on unless the environment sets `UNIMPA_FUSED=0` (read
/// once), or [`set_enabled`] says otherwise. Off, every op takes its composition: the
/// benchmarks' "before" column and the closed-loop check use that.
pub fn enabled() -> bool {
    use std::sync::atomic::Ordering;
    match ENABLED.load(Ordering::Relaxed) {
        2 => {
            let on = std::env::var("UNIMPA_FUSED").map(|v| v.trim() != "0").unwrap_or(true);
            if !on {
                tracing::info!("fused kernels off (UNIMPA_FUSED=0): norms, GELU, softmax and AdamW use primitive ops");
            }
            ENABLED.store(on as u8, Ordering::Relaxed);
            on
        }
        v => v == 1,
    }
}

/// Turns the fused kernels on or off for the whole process (benchmarks compare both).
pub fn set_enabled(on: bool) {
    ENABLED.store(on as u8, std::sync::atomic::Ordering::Relaxed);
}

/// True when the fused kernels apply (enabled, f32 on the CPU).
fn fusable(ts: &[&Tensor]) -> bool {
    enabled() && ts.iter().all(|t| t.device().is_cpu() && t.dtype() == DType::F32)
}

/// `tanh(u) = 1 - 2 / (exp(2u) + 1)`: one `expf` instead of glibc's `tanhf` (which goes through
/// `expm1f`; the two were ~13% of a training step under `perf`). Saturates exactly to +-1 and
/// keeps NaN; the absolute error is ~1e-7 (near 0 relative accuracy is lost, but GELU only uses
/// `1 + tanh` and `1 - tanh^2`, where it is absolute error that counts).
#[inline]
pub(crate) fn tanh_via_exp(u: f32) -> f32 {
    1.0 - 2.0 / (exp_f32(2.0 * u) + 1.0)
}

/// `e^x` without a branch or a call, so that loops over a row vectorise (glibc's `expf` is a
/// scalar call: 6.4% of a training step under `perf`, from the softmax and GELU). Range
/// reduction `x = n ln2 + r`, `|r| <= ln2 / 2`, with ln2 split in two (Cody-Waite), then a
/// degree-6 polynomial for `e^r` and `2^n` put into the exponent bits. Relative error below
/// 2.5e-7 (2 ulp) over f32's range (`exp_f32_matches_f64_exp` checks it against f64's `exp`).
/// `x` is clamped to [-87.3, 88.3] (so the exponent stays normal): `e^x` below is 1.2e-38
/// instead of a subnormal or 0, above 1.9e38 instead of `inf` (the softmax takes terms below
/// `e^-87` as 0 itself; `tanh_via_exp` saturates to +-1 either way). NaN stays NaN.
#[inline(always)]
pub(crate) fn exp_f32(x: f32) -> f32 {
    let x = x.clamp(EXP_CLAMP.0, EXP_CLAMP.1);
    let t = x * EXP_LOG2E + EXP_ROUND;
    let n = t - EXP_ROUND;
    let r = x - n * EXP_LN2_HI - n * EXP_LN2_LO;
    let mut p = EXP_POLY[0];
    for c in &EXP_POLY[1..] {
        p = p * r + c;
    }
    let er = p * (r * r) + r + 1.0;
    // n is in [-126, 127]: its integer is the low bits of t (an offset of 2^22 in them).
    let ni = (t.to_bits() as i32).wrapping_sub(EXP_ROUND.to_bits() as i32);
    er * f32::from_bits((ni.wrapping_add(127) as u32) << 23)
}

// The constants of [`exp_f32`], shared with the cached sampler's 8-lane form
// (`plan_kernels`), which must give the same values.
pub(crate) const EXP_LOG2E: f32 = std::f32::consts::LOG2_E;
/// 0.693359375: exact in 9 bits, so `n * EXP_LN2_HI` is exact (Cody-Waite).
pub(crate) const EXP_LN2_HI: f32 = 0.693_359_4;
pub(crate) const EXP_LN2_LO: f32 = -2.121_944_4e-4;
/// 1.5 * 2^23: adding it rounds to the nearest integer, which lands in the low mantissa bits.
pub(crate) const EXP_ROUND: f32 = 12_582_912.0;
/// The input range kept normal.
pub(crate) const EXP_CLAMP: (f32, f32) = (-87.3, 88.3);
/// `e^r - 1 - r = r^2 (c0 r^5 + c1 r^4 + ... + c5)`, Horner from `c0`.
pub(crate) const EXP_POLY: [f32; 6] = [1.987_569_1e-4, 1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5];

#[inline]
pub(crate) fn gelu_and_grad(x: f32) -> (f32, f32) {
    let x2 = x * x;
    let t = tanh_via_exp(GELU_C * x * (1.0 + GELU_A * x2));
    let y = 0.5 * x * (1.0 + t);
    let dy = 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * GELU_C * (1.0 + 3.0 * GELU_A * x2);
    (y, dy)
}

#[inline]
pub(crate) fn rms_scale(row: &[f32], eps: f32) -> f32 {
    let ms = row.iter().map(|v| v * v).sum::<f32>() / row.len() as f32;
    1.0 / (ms + eps).sqrt()
}

#[inline]
fn mean_and_scale(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mu = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mu) * (v - mu)).sum::<f32>() / n;
    (mu, 1.0 / (var + eps).sqrt())
}

// ---------------------------------------------------------------- RMSNorm

/// `x * (mean(x^2) + eps)^-1/2 [* w]` over the last dim.
struct RmsNorm {
    eps: f32,
}

/// Backward of [`RmsNorm`]: inputs (x, w, g) -> `[dx (N) | dw (D)]` (w = None: `[dx]`).
struct RmsNormBwd {
    eps: f32,
    weighted: bool,
}

fn rms_fwd(x: &[f32], w: Option<&[f32]>, d: usize, eps: f32) -> Vec<f32> {
    // SAFETY: the rows below cover x.len() (a multiple of d: checked by the callers) and each
    // writes all of its d elements.
    let mut out = unsafe { output_buffer(x.len()) };
    for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
        let s = rms_scale(xr, eps);
        match w {
            Some(w) => yr.iter_mut().zip(xr).zip(w).for_each(|((y, x), w)| *y = x * s * w),
            None => yr.iter_mut().zip(xr).for_each(|(y, x)| *y = x * s),
        }
    }
    out
}

impl CustomOp1 for RmsNorm {
    fn name(&self) -> &'static str {
        "fused-rms-normalize"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = last_dim(l, "fused-rms-normalize")?;
        Ok((CpuStorage::F32(rms_fwd(slice(s, l, "fused-rms-normalize")?, None, d, self.eps)), l.shape().clone()))
    }
    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let dx = x.apply_op2_no_bwd(&g.contiguous()?, &RmsNormBwd { eps: self.eps, weighted: false })?;
        Ok(Some(dx.reshape(x.shape())?))
    }
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "fused-rms-norm"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = last_dim(l1, "fused-rms-norm")?;
        let w = slice(s2, l2, "fused-rms-norm")?;
        if w.len() != d {
            bail!("fused-rms-norm: weight has {} elements, the last dim is {d}", w.len());
        }
        Ok((CpuStorage::F32(rms_fwd(slice(s1, l1, "fused-rms-norm")?, Some(w), d, self.eps)), l1.shape().clone()))
    }
    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let out = x.apply_op3_no_bwd(w, &g.contiguous()?, &RmsNormBwd { eps: self.eps, weighted: true })?;
        let n = x.elem_count();
        Ok((Some(out.narrow(0, 0, n)?.reshape(x.shape())?), Some(out.narrow(0, n, w.elem_count())?.reshape(w.shape())?)))
    }
}

fn rms_bwd(x: &[f32], w: Option<&[f32]>, g: &[f32], d: usize, eps: f32) -> Vec<f32> {
    let n = x.len();
    let mut out = vec![0f32; n + if w.is_some() { d } else { 0 }];
    let (dx, dw) = out.split_at_mut(n);
    let mut gw = vec![0f32; d];
    for ((xr, gr), dxr) in x.chunks_exact(d).zip(g.chunks_exact(d)).zip(dx.chunks_exact_mut(d)) {
        let s = rms_scale(xr, eps);
        match w {
            Some(w) => gw.iter_mut().zip(gr).zip(w).for_each(|((o, g), w)| *o = g * w),
            None => gw.copy_from_slice(gr),
        }
        // c = mean(g_w * x^)
        let c = gw.iter().zip(xr).map(|(g, x)| g * x * s).sum::<f32>() / d as f32;
        // Zips, not indices, so that both loops vectorise; the same expressions as one loop.
        dxr.iter_mut().zip(xr).zip(&gw).for_each(|((dx, x), gw)| *dx = s * (gw - x * s * c));
        if w.is_some() {
            dw.iter_mut().zip(xr).zip(gr).for_each(|((dw, x), g)| *dw += g * (x * s));
        }
    }
    out
}

impl CustomOp2 for RmsNormBwd {
    fn name(&self) -> &'static str {
        "fused-rms-normalize-bwd"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = last_dim(l1, "fused-rms-normalize-bwd")?;
        let (x, g) = (slice(s1, l1, "fused-rms-normalize-bwd")?, slice(s2, l2, "fused-rms-normalize-bwd")?);
        let out = rms_bwd(x, None, g, d, self.eps);
        let n = out.len();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }
}

impl CustomOp3 for RmsNormBwd {
    fn name(&self) -> &'static str {
        "fused-rms-norm-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = last_dim(l1, "fused-rms-norm-bwd")?;
        let x = slice(s1, l1, "fused-rms-norm-bwd")?;
        let w = if self.weighted { Some(slice(s2, l2, "fused-rms-norm-bwd")?) } else { None };
        let out = rms_bwd(x, w, slice(s3, l3, "fused-rms-norm-bwd")?, d, self.eps);
        let n = out.len();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }
}

/// `x / sqrt(mean(x^2) + eps)` over the last dim (the norm of pi0.5's adaptive RMSNorm).
pub fn rms_normalize(x: &Tensor, eps: f64) -> Result<Tensor> {
    if !fusable(&[x]) {
        return reference::rms_normalize(x, eps);
    }
    x.contiguous()?.apply_op1(RmsNorm { eps: eps as f32 })
}

/// `rms_normalize(x) * w`, `w` [D] (Gemma passes `1 + weight`).
pub fn rms_norm(x: &Tensor, w: &Tensor, eps: f64) -> Result<Tensor> {
    if !fusable(&[x, w]) {
        return reference::rms_normalize(x, eps)?.broadcast_mul(w);
    }
    x.contiguous()?.apply_op2(&w.contiguous()?, RmsNorm { eps: eps as f32 })
}

// ---------------------------------------------------------------- LayerNorm

struct LayerNorm {
    eps: f32,
}

impl CustomOp3 for LayerNorm {
    fn name(&self) -> &'static str {
        "fused-layer-norm"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = last_dim(l1, self.name())?;
        let (x, w, b) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?, slice(s3, l3, self.name())?);
        if w.len() != d || b.len() != d {
            bail!("fused-layer-norm: weight/bias have {}/{} elements, the last dim is {d}", w.len(), b.len());
        }
        let mut out = vec![0f32; x.len()];
        for (xr, yr) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)) {
            let (mu, s) = mean_and_scale(xr, self.eps);
            for i in 0..d {
                yr[i] = (xr[i] - mu) * s * w[i] + b[i];
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let out = x.apply_op3_no_bwd(w, &g.contiguous()?, &LayerNormBwd { eps: self.eps })?;
        let (n, d) = (x.elem_count(), w.elem_count());
        Ok((
            Some(out.narrow(0, 0, n)?.reshape(x.shape())?),
            Some(out.narrow(0, n, d)?.reshape(w.shape())?),
            Some(out.narrow(0, n + d, d)?.reshape(b.shape())?),
        ))
    }
}

/// Backward of [`LayerNorm`]: (x, w, g) -> `[dx (N) | dw (D) | db (D)]`.
struct LayerNormBwd {
    eps: f32,
}

impl CustomOp3 for LayerNormBwd {
    fn name(&self) -> &'static str {
        "fused-layer-norm-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = last_dim(l1, self.name())?;
        let (x, w, g) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?, slice(s3, l3, self.name())?);
        let n = x.len();
        let mut out = vec![0f32; n + 2 * d];
        let (dx, rest) = out.split_at_mut(n);
        let (dw, db) = rest.split_at_mut(d);
        let inv_d = 1.0 / d as f32;
        for ((xr, gr), dxr) in x.chunks_exact(d).zip(g.chunks_exact(d)).zip(dx.chunks_exact_mut(d)) {
            let (mu, s) = mean_and_scale(xr, self.eps);
            let (mut a, mut c) = (0f32, 0f32);
            for i in 0..d {
                let gw = gr[i] * w[i];
                a += gw;
                c += gw * (xr[i] - mu) * s;
            }
            a *= inv_d;
            c *= inv_d;
            for i in 0..d {
                let xh = (xr[i] - mu) * s;
                dxr[i] = s * (gr[i] * w[i] - a - xh * c);
                dw[i] += gr[i] * xh;
                db[i] += gr[i];
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(n + 2 * d)))
    }
}

/// LayerNorm over the last dim with weight and bias, `w`, `b` [D].
pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
    if !fusable(&[x, w, b]) {
        return reference::layer_norm(x, w, b, eps);
    }
    x.contiguous()?.apply_op3(&w.contiguous()?, &b.contiguous()?, LayerNorm { eps: eps as f32 })
}

// ---------------------------------------------------------------- GELU / GeGLU

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "fused-gelu-tanh"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = slice(s, l, self.name())?;
        Ok((CpuStorage::F32(x.iter().map(|&v| gelu_and_grad(v).0).collect()), l.shape().clone()))
    }
    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(&g.contiguous()?, &GeluBwd)?))
    }
}

/// (x, g) -> `g * gelu'(x)`.
struct GeluBwd;

impl CustomOp2 for GeluBwd {
    fn name(&self) -> &'static str {
        "fused-gelu-tanh-bwd"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, g) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?);
        Ok((CpuStorage::F32(x.iter().zip(g).map(|(&x, g)| g * gelu_and_grad(x).1).collect()), l1.shape().clone()))
    }
}

/// tanh-approximate GELU.
pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
    if !fusable(&[x]) {
        return reference::gelu_tanh(x);
    }
    x.contiguous()?.apply_op1(Gelu)
}

struct GeGlu;

impl CustomOp2 for GeGlu {
    fn name(&self) -> &'static str {
        "fused-geglu"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (a, b) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?);
        if l1.dims() != l2.dims() {
            bail!("fused-geglu: gate {:?} and up {:?} differ in shape", l1.dims(), l2.dims());
        }
        Ok((CpuStorage::F32(a.iter().zip(b).map(|(&a, b)| gelu_and_grad(a).0 * b).collect()), l1.shape().clone()))
    }
    fn bwd(&self, a: &Tensor, b: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let out = a.apply_op3_no_bwd(b, &g.contiguous()?, &GeGluBwd)?;
        let n = a.elem_count();
        Ok((Some(out.narrow(0, 0, n)?.reshape(a.shape())?), Some(out.narrow(0, n, n)?.reshape(b.shape())?)))
    }
}

/// (a, b, g) -> `[da | db]`.
struct GeGluBwd;

impl CustomOp3 for GeGluBwd {
    fn name(&self) -> &'static str {
        "fused-geglu-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b, g) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?, slice(s3, l3, self.name())?);
        let n = a.len();
        if b.len() != n || g.len() != n {
            bail!("fused-geglu-bwd: gate {:?}, up {:?} and gradient {:?} differ", l1.dims(), l2.dims(), l3.dims());
        }
        // SAFETY: the zip below runs over all n elements of both halves (lengths checked above).
        let mut out = unsafe { output_buffer(2 * n) };
        let (da, db) = out.split_at_mut(n);
        // Iterators, not indices: without bounds checks the loop vectorises (exp_f32 included).
        for ((((a, b), g), da), db) in a.iter().zip(b).zip(g).zip(da.iter_mut()).zip(db.iter_mut()) {
            let (y, dy) = gelu_and_grad(*a);
            *da = g * b * dy;
            *db = g * y;
        }
        Ok((CpuStorage::F32(out), Shape::from(2 * n)))
    }
}

/// Gemma's gated activation `gelu_tanh(gate) * up` (the inside of its MLP).
pub fn geglu(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if !fusable(&[gate, up]) || gate.shape() != up.shape() {
        return reference::gelu_tanh(gate)? * up;
    }
    gate.contiguous()?.apply_op2(&up.contiguous()?, GeGlu)
}

// ---------------------------------------------------------------- softmax

/// Softmax over the last dim of `x` `[..., S]`, optionally of `x + mask` where the mask has the
/// same rank and each of its dims equals x's or is 1 (broadcast; e.g. `[B, 1, T, S]` over the heads
/// of `[B, H, T, S]`). The mask is a constant: it gets no gradient.
struct Softmax;

/// Maps a row of x to the row of a broadcast mask.
struct MaskRows {
    /// x's dims without the last, outermost first
    dims: Vec<usize>,
    /// the mask's row stride per dim (0 where the mask broadcasts)
    strides: Vec<usize>,
}

impl MaskRows {
    fn new(x: &[usize], m: &[usize], op: &str) -> Result<Self> {
        if x.len() != m.len() || x.last() != m.last() || x.iter().zip(m).any(|(a, b)| a != b && *b != 1) {
            bail!("{op}: mask {m:?} does not broadcast to {x:?} (same rank, each dim equal or 1, same last dim)");
        }
        let r = x.len() - 1;
        let mut strides = vec![0; r];
        let mut acc = 1;
        for i in (0..r).rev() {
            strides[i] = if m[i] == 1 { 0 } else { acc };
            acc *= m[i];
        }
        Ok(Self { dims: x[..r].to_vec(), strides })
    }
    fn row(&self, mut r: usize) -> usize {
        let mut out = 0;
        for i in (0..self.dims.len()).rev() {
            out += (r % self.dims[i]) * self.strides[i];
            r /= self.dims[i];
        }
        out
    }
}

/// Below this, `exp` is under f32's smallest normal number (1.2e-38) and the probability is taken
/// as 0: glibc's `expf` handles underflow on a slow path that also sets `errno` (with the -1e30 of
/// masked keys, 6% of a training step under `perf`), and a term below 1e-38 does not change a sum
/// that is at least 1.
pub(crate) const EXP_FLOOR: f32 = -87.0;

/// `row = softmax(row)` in place (max-subtracted).
#[inline]
pub(crate) fn softmax_in_place(row: &mut [f32]) {
    let max = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for y in row.iter_mut() {
        let z = *y - max;
        // NaN fails the comparison and goes through exp to the output, as in the composition.
        *y = if z < EXP_FLOOR { 0.0 } else { exp_f32(z) };
    }
    // Summed in order after the (vectorised) exponentials: the same sum as a running one.
    let sum = row.iter().sum::<f32>();
    // A fully masked row (all -inf) gives NaN, as the composition does (0/0).
    let inv = 1.0 / sum;
    row.iter_mut().for_each(|y| *y *= inv);
}

fn softmax_rows(x: &[f32], mask: Option<(&[f32], &MaskRows)>, d: usize) -> Vec<f32> {
    let mut out = vec![0f32; x.len()];
    for (r, (xr, yr)) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)).enumerate() {
        match mask {
            Some((m, rows)) => {
                let mr = rows.row(r);
                let mrow = &m[mr * d..(mr + 1) * d];
                yr.iter_mut().zip(xr).zip(mrow).for_each(|((y, x), m)| *y = x + m);
            }
            None => yr.copy_from_slice(xr),
        }
        softmax_in_place(yr);
    }
    out
}

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "fused-softmax"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = last_dim(l, "fused-softmax")?;
        Ok((CpuStorage::F32(softmax_rows(slice(s, l, "fused-softmax")?, None, d)), l.shape().clone()))
    }
    fn bwd(&self, _x: &Tensor, y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(y.apply_op2_no_bwd(&g.contiguous()?, &SoftmaxBwd)?))
    }
}

impl CustomOp2 for Softmax {
    fn name(&self) -> &'static str {
        "fused-masked-softmax"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = "fused-masked-softmax";
        let d = last_dim(l1, op)?;
        let rows = MaskRows::new(l1.dims(), l2.dims(), op)?;
        let y = softmax_rows(slice(s1, l1, op)?, Some((slice(s2, l2, op)?, &rows)), d);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }
    fn bwd(&self, _x: &Tensor, _mask: &Tensor, y: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((Some(y.apply_op2_no_bwd(&g.contiguous()?, &SoftmaxBwd)?), None))
    }
}

/// (y, g) -> `y * (g - sum(g * y))` per row.
struct SoftmaxBwd;

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "fused-softmax-bwd"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = last_dim(l1, self.name())?;
        let (y, g) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?);
        let mut out = vec![0f32; y.len()];
        for ((yr, gr), dr) in y.chunks_exact(d).zip(g.chunks_exact(d)).zip(out.chunks_exact_mut(d)) {
            let dot = yr.iter().zip(gr).map(|(y, g)| y * g).sum::<f32>();
            dr.iter_mut().zip(yr).zip(gr).for_each(|((o, y), g)| *o = y * (g - dot));
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Softmax over the last dim.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if !fusable(&[x]) {
        return candle_nn::ops::softmax(x, D::Minus1);
    }
    x.contiguous()?.apply_op1(Softmax)
}

/// `softmax(x + mask)` over the last dim in one pass (attention scores plus an additive mask that
/// broadcasts over the heads); the mask gets no gradient.
pub fn masked_softmax(x: &Tensor, mask: &Tensor) -> Result<Tensor> {
    if !fusable(&[x, mask]) || mask.rank() != x.rank() {
        return candle_nn::ops::softmax(&x.broadcast_add(mask)?, D::Minus1);
    }
    copies::contiguous(x, "attention.scores")?.apply_op2(&copies::contiguous(mask, "attention.mask")?, Softmax)
}

/// The attention core `softmax(q k^T * scale + mask) v` for `q` [B, H, T, Dh], `k`, `v`
/// [B, H, S, Dh] and `mask` [B, 1 | H, T, S]: two matmuls around the fused masked softmax.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, scale: f64) -> Result<Tensor> {
    let scores = (q * scale)?.matmul(&k.t()?)?;
    let p = match mask {
        Some(m) => masked_softmax(&scores, m)?,
        None => softmax_last_dim(&scores)?,
    };
    p.matmul(v)
}

// ---------------------------------------------------------------- RoPE

/// Rotary position embedding over the last dim, rotating halves:
/// `y = x * cos + rot(x) * sin`, `rot(x) = [-x2, x1]` (Gemma / openpi convention).
/// `x` [B, H, T, Dh]; `cos`, `sin` [B or 1, 1, T, Dh] broadcast over the heads.
struct Rope {
    /// Backward: `dx = g * cos + rot^T(g * sin)` instead of the forward map.
    transpose: bool,
}

/// Batch and head counts of `x` [B, H, T, Dh] against tables [Bc, 1, T, Dh] (Bc = 1 or B).
fn rope_dims(x: &Layout, c: &Layout, op: &str) -> Result<(usize, usize, usize, usize, bool)> {
    let (xd, cd) = (x.dims(), c.dims());
    match (xd, cd) {
        ([b, h, t, d], [bc, 1, tc, dc]) if t == tc && d == dc && d % 2 == 0 && (*bc == *b || *bc == 1) => {
            Ok((*b, *h, *t, *d, *bc == 1))
        }
        _ => bail!("{op}: x {xd:?} must be [B, H, T, Dh] (Dh even) and cos/sin [B or 1, 1, T, Dh], got {cd:?}"),
    }
}

impl CustomOp3 for Rope {
    fn name(&self) -> &'static str {
        if self.transpose {
            "fused-rope-bwd"
        } else {
            "fused-rope"
        }
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (b, h, t, d, shared) = rope_dims(l1, l2, op)?;
        if l2.dims() != l3.dims() {
            bail!("{op}: cos {:?} and sin {:?} differ", l2.dims(), l3.dims());
        }
        let (x, cos, sin) = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        let half = d / 2;
        let mut out = vec![0f32; x.len()];
        for bi in 0..b {
            let tb = if shared { 0 } else { bi * t * d };
            for hi in 0..h {
                let base = (bi * h + hi) * t * d;
                for ti in 0..t {
                    let (xr, yr) = (&x[base + ti * d..base + ti * d + d], &mut out[base + ti * d..base + ti * d + d]);
                    let (c, s) = (&cos[tb + ti * d..tb + ti * d + d], &sin[tb + ti * d..tb + ti * d + d]);
                    if self.transpose {
                        // dx_j = g_j c_j + g_{j+h} s_{j+h} (j < h);  g_j c_j - g_{j-h} s_{j-h} (j >= h)
                        for j in 0..half {
                            yr[j] = xr[j] * c[j] + xr[j + half] * s[j + half];
                            yr[j + half] = xr[j + half] * c[j + half] - xr[j] * s[j];
                        }
                    } else {
                        for j in 0..half {
                            yr[j] = xr[j] * c[j] - xr[j + half] * s[j];
                            yr[j + half] = xr[j + half] * c[j + half] + xr[j] * s[j + half];
                        }
                    }
                }
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
    fn bwd(
        &self,
        _x: &Tensor,
        cos: &Tensor,
        sin: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        // The tables are constants of the positions: no gradient for them.
        let dx = g.contiguous()?.apply_op3_no_bwd(cos, sin, &Rope { transpose: true })?;
        Ok((Some(dx), None, None))
    }
}

/// RoPE `x * cos + rot(x) * sin` in one pass (and one pass backward), `x` [B, H, T, Dh],
/// tables [B or 1, 1, T, Dh] ([`crate::nn::Rope::tables`]).
pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    if !fusable(&[x, cos, sin]) || x.rank() != 4 {
        return reference::rope(x, cos, sin);
    }
    x.contiguous()?.apply_op3(&cos.contiguous()?, &sin.contiguous()?, Rope { transpose: false })
}

// ---------------------------------------------------------------- attention

/// `dst [m, n] = alpha * lhs [m, k] rhs [k, n]` (row-major dst), with each operand's
/// (row stride, column stride) so a transposed operand is read in place. Checks that every index
/// the strides reach lies inside the slices before handing the pointers to gemm.
#[allow(clippy::too_many_arguments)]
pub(crate) fn matmul_into(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    lhs: (&[f32], usize, usize),
    rhs: (&[f32], usize, usize),
    alpha: f32,
) -> Result<()> {
    gemm_into((m, n, k), dst, lhs, rhs, alpha, false)
}

static PRODUCT_MACS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Multiply-adds done by the fused kernels' matrix products ([`gemm_into`]: every linear layer,
/// attention score and value product, forward and backward) since the process started, over all
/// threads: `unimpa bench denoise` reads it around one call to count what each part computes.
pub fn product_macs() -> u64 {
    PRODUCT_MACS.load(std::sync::atomic::Ordering::Relaxed)
}

/// Counts `macs` multiply-adds into [`product_macs`] (products computed outside [`gemm_into`]).
pub(crate) fn count_macs(macs: usize) {
    PRODUCT_MACS.fetch_add(macs as u64, std::sync::atomic::Ordering::Relaxed);
}

/// [`matmul_into`], adding to what `dst` holds when `accumulate` (`dst += alpha lhs rhs`). Uses
/// candle's matmul thread count (1 unless `RAYON_NUM_THREADS` says otherwise).
pub(crate) fn gemm_into(
    (m, n, k): (usize, usize, usize),
    dst: &mut [f32],
    lhs: (&[f32], usize, usize),
    rhs: (&[f32], usize, usize),
    alpha: f32,
    accumulate: bool,
) -> Result<()> {
    let reach = |rows: usize, cols: usize, rs: usize, cs: usize| (rows - 1) * rs + (cols - 1) * cs + 1;
    if dst.len() < m * n {
        bail!("fused matmul: a {m}x{n} product does not fit its {}-element output", dst.len());
    }
    if m == 0 || n == 0 || k == 0 {
        if !accumulate {
            dst[..m * n].iter_mut().for_each(|v| *v = 0.0);
        }
        return Ok(());
    }
    if lhs.0.len() < reach(m, k, lhs.1, lhs.2) || rhs.0.len() < reach(k, n, rhs.1, rhs.2) {
        bail!("fused matmul: a {m}x{k} by {k}x{n} product does not fit its inputs");
    }
    PRODUCT_MACS.fetch_add((m * n * k) as u64, std::sync::atomic::Ordering::Relaxed);
    let threads = candle_core::utils::get_num_threads();
    let parallelism = if threads > 1 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
    // SAFETY: the checks above keep every element gemm reads or writes inside the three slices
    // (dst is row-major m x n; lhs and rhs are read at row * rs + col * cs), and dst does not
    // alias the inputs (a `&mut` slice).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.0.as_ptr(),
            lhs.2 as isize,
            lhs.1 as isize,
            rhs.0.as_ptr(),
            rhs.2 as isize,
            rhs.1 as isize,
            1.0,
            alpha,
            false,
            false,
            false,
            parallelism,
        );
    }
    Ok(())
}

/// Shapes of one grouped-query attention: q `[B, H, T, Dh]`, k and v `[B, Hkv, S, Dh]`, mask
/// `[B or 1, 1, T, S]`.
#[derive(Debug, Clone, Copy)]
struct AttDims {
    b: usize,
    h: usize,
    hkv: usize,
    t: usize,
    s: usize,
    dh: usize,
    /// the mask's batch stride in rows (0: one mask for the whole batch)
    mask_batch: usize,
}

impl AttDims {
    fn new(q: &[usize], k: &[usize], v: &[usize], mask: Option<&[usize]>) -> Result<Self> {
        let (&[b, h, t, dh], &[bk, hkv, s, dk]) = (q, k) else {
            bail!("fused-attention: q {q:?} and k {k:?} must be [B, H, T, Dh] and [B, Hkv, S, Dh]")
        };
        if bk != b || dk != dh || v != k || hkv == 0 || h % hkv != 0 {
            bail!("fused-attention: q {q:?}, k {k:?}, v {v:?}: k and v must be [B, Hkv, S, Dh] with H a multiple of Hkv");
        }
        let mask_batch = match mask {
            None => 0,
            Some(&[mb, 1, mt, ms]) if (mb == b || mb == 1) && mt == t && ms == s => usize::from(mb == b && b > 1) * t,
            Some(m) => bail!("fused-attention: mask {m:?} must be [{b} or 1, 1, {t}, {s}]"),
        };
        Ok(Self { b, h, hkv, t, s, dh, mask_batch })
    }

    /// Rows of the scores of one K/V group: its `rep` query heads stacked over the tokens.
    fn rows(&self) -> usize {
        self.h / self.hkv * self.t
    }

    /// The softmax probabilities of group (batch `bi`, group `g`) into `p` `[rows, S]`.
    fn probabilities(
        &self,
        p: &mut [f32],
        q: &[f32],
        k: &[f32],
        mask: Option<&[f32]>,
        scale: f32,
        bi: usize,
        g: usize,
    ) -> Result<()> {
        let (rows, s, dh) = (self.rows(), self.s, self.dh);
        let qg = &q[(bi * self.hkv + g) * rows * dh..][..rows * dh];
        let kg = &k[(bi * self.hkv + g) * s * dh..][..s * dh];
        // scores = scale * Q K^T: K [S, Dh] read as K^T [Dh, S] (row stride 1, column stride Dh).
        matmul_into((rows, s, dh), p, (qg, dh, 1), (kg, 1, dh), scale)?;
        for (r, row) in p.chunks_exact_mut(s).enumerate() {
            if let Some(m) = mask {
                let mrow = &m[(bi * self.mask_batch + r % self.t) * s..][..s];
                row.iter_mut().zip(mrow).for_each(|(x, m)| *x += m);
            }
            softmax_in_place(row);
        }
        Ok(())
    }
}

fn cpu_slice<'a>(st: &'a candle_core::Storage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    match st {
        candle_core::Storage::Cpu(s) => slice(s, l, op),
        _ => bail!("{op}: CPU tensors only"),
    }
}

/// Splits a backward kernel's packed output `[d1 | d2 | d3]` into gradients shaped like `like`.
fn unpack3(packed: &Tensor, like: [&Tensor; 3]) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
    let mut off = 0;
    let mut part = |t: &Tensor| -> Result<Option<Tensor>> {
        let n = t.elem_count();
        let p = packed.narrow(0, off, n)?.reshape(t.shape())?;
        off += n;
        Ok(Some(p))
    };
    Ok((part(like[0])?, part(like[1])?, part(like[2])?))
}

/// The attention core `softmax(scale q k^T + mask) v` of grouped-query attention as one node of
/// candle's graph (it was 8: scale, 4 reshapes, 2 products, softmax, each with a gradient buffer
/// to zero-fill and add in the backward pass). The mask is a constant held by the op, and so are
/// the probabilities of the last forward, for the backward pass (the composition kept them too,
/// as the softmax output; the op is dropped with the graph, at once when nothing needs gradients).
struct Attention {
    scale: f32,
    mask: Option<Tensor>,
    saved: std::sync::Mutex<Option<Vec<f32>>>,
}

/// Backward of [`Attention`]: (k, v, dO) with q held -> `[dq | dk | dv]`, from the forward's
/// probabilities `p` (`[B, Hkv, rows, S]`), or recomputed per group if they are gone (a second
/// backward over the same graph).
struct AttentionBwd {
    scale: f32,
    mask: Option<Tensor>,
    q: Tensor,
    p: Option<Vec<f32>>,
}

impl CustomOp3 for Attention {
    fn name(&self) -> &'static str {
        "fused-attention"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let d = AttDims::new(l1.dims(), l2.dims(), l3.dims(), self.mask.as_ref().map(|m| m.dims()))?;
        let (q, k, v) = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        let guard = self.mask.as_ref().map(|m| m.storage_and_layout());
        let mask = match &guard {
            Some((st, l)) => Some(cpu_slice(st, l, op)?),
            None => None,
        };
        let (rows, s, dh) = (d.rows(), d.s, d.dh);
        // SAFETY: the (batch, group) blocks below tile both buffers, and each block is a whole
        // product (matmul_into, accumulate = false): probabilities for p_all, P V for out.
        let mut out = unsafe { output_buffer(q.len()) };
        let mut p_all = unsafe { output_buffer(d.b * d.hkv * rows * s) };
        for bi in 0..d.b {
            for g in 0..d.hkv {
                let p = &mut p_all[(bi * d.hkv + g) * rows * s..][..rows * s];
                d.probabilities(p, q, k, mask, self.scale, bi, g)?;
                let vg = &v[(bi * d.hkv + g) * s * dh..][..s * dh];
                let og = &mut out[(bi * d.hkv + g) * rows * dh..][..rows * dh];
                matmul_into((rows, dh, s), og, (p, s, 1), (vg, dh, 1), 1.0)?;
            }
        }
        if let Ok(mut saved) = self.saved.lock() {
            *saved = Some(p_all);
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let p = self.saved.lock().ok().and_then(|mut s| s.take());
        let bwd = AttentionBwd { scale: self.scale, mask: self.mask.clone(), q: q.clone(), p };
        unpack3(&k.apply_op3_no_bwd(v, &g.contiguous()?, &bwd)?, [q, k, v])
    }
}

impl CustomOp3 for AttentionBwd {
    fn name(&self) -> &'static str {
        "fused-attention-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let d = AttDims::new(self.q.dims(), l1.dims(), l2.dims(), self.mask.as_ref().map(|m| m.dims()))?;
        if l3.dims() != self.q.dims() {
            bail!("{op}: output gradient {:?} != q {:?}", l3.dims(), self.q.dims());
        }
        let (k, v, go) = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        let (qst, ql) = self.q.storage_and_layout();
        let q = cpu_slice(&qst, ql, op)?;
        let guard = self.mask.as_ref().map(|m| m.storage_and_layout());
        let mask = match &guard {
            Some((st, l)) => Some(cpu_slice(st, l, op)?),
            None => None,
        };
        let (rows, s, dh) = (d.rows(), d.s, d.dh);
        let (nq, nk) = (q.len(), k.len());
        // SAFETY: the (batch, group) blocks below tile dq, dk and dv, each block a whole product
        // (matmul_into, accumulate = false); dp and p_buf are whole products before each read.
        let mut out = unsafe { output_buffer(nq + 2 * nk) };
        let (dq, rest) = out.split_at_mut(nq);
        let (dk, dv) = rest.split_at_mut(nk);
        let (mut p_buf, mut dp) = (Vec::new(), unsafe { output_buffer(rows * s) });
        let kept = |all: &Vec<f32>| all.len() == d.b * d.hkv * rows * s;
        if !self.p.as_ref().is_some_and(kept) {
            p_buf = unsafe { output_buffer(rows * s) };
        }
        for bi in 0..d.b {
            for g in 0..d.hkv {
                let (qo, ko) = ((bi * d.hkv + g) * rows * dh, (bi * d.hkv + g) * s * dh);
                let (qg, kg, vg, gog) = (&q[qo..][..rows * dh], &k[ko..][..s * dh], &v[ko..][..s * dh], &go[qo..][..rows * dh]);
                let p: &[f32] = match &self.p {
                    Some(all) if kept(all) => &all[(bi * d.hkv + g) * rows * s..][..rows * s],
                    _ => {
                        d.probabilities(&mut p_buf, q, k, mask, self.scale, bi, g)?;
                        &p_buf
                    }
                };
                // dV = P^T dO (P [rows, S] read transposed)
                matmul_into((s, dh, rows), &mut dv[ko..][..s * dh], (p, 1, s), (gog, dh, 1), 1.0)?;
                // dP = dO V^T, then dS = P (dP - sum(dP P)) per row
                matmul_into((rows, s, dh), &mut dp, (gog, dh, 1), (vg, 1, dh), 1.0)?;
                for (pr, dr) in p.chunks_exact(s).zip(dp.chunks_exact_mut(s)) {
                    let dot = pr.iter().zip(dr.iter()).map(|(p, d)| p * d).sum::<f32>();
                    dr.iter_mut().zip(pr).for_each(|(d, p)| *d = p * (*d - dot));
                }
                // dQ = scale dS K, dK = scale dS^T Q
                matmul_into((rows, dh, s), &mut dq[qo..][..rows * dh], (&dp, s, 1), (kg, dh, 1), self.scale)?;
                matmul_into((s, dh, rows), &mut dk[ko..][..s * dh], (&dp, 1, s), (qg, dh, 1), self.scale)?;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(nq + 2 * nk)))
    }
}

/// Grouped-query attention `softmax(scale q k^T + mask) v` for q `[B, H, T, Dh]`, k and v
/// `[B, Hkv, S, Dh]` (each K/V head serves `H / Hkv` consecutive query heads, no repeat) and an
/// additive mask `[B or 1, 1, T, S]` (a constant: no gradient) -> `[B, H, T, Dh]`. Fused: one
/// pass per K/V group forward, the probabilities kept for the backward pass; otherwise
/// [`reference::attention_gqa`].
pub fn attention_gqa(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, scale: f64) -> Result<Tensor> {
    let mut ts = vec![q, k, v];
    ts.extend(mask);
    let fits = AttDims::new(q.dims(), k.dims(), v.dims(), mask.map(|m| m.dims())).is_ok();
    if !fusable(&ts) || !fits {
        return reference::attention_gqa(q, k, v, mask, scale);
    }
    let mask = mask.map(|m| copies::contiguous(m, "attention.mask")).transpose()?;
    let op = Attention { scale: scale as f32, mask, saved: std::sync::Mutex::new(None) };
    q.contiguous()?.apply_op3(&k.contiguous()?, &v.contiguous()?, op)
}

// ---------------------------------------------------------------- broadcast adds and modulation

// candle differentiates a broadcast by summing the gradient back over the broadcast dims with
// its generic reduction, which for any dim but the last pays two integer divisions per element
// and dim: 14% of a baseline training step under `perf` went there (the bias of every linear
// layer, the position table, the adaptive norms' [B, 1, W] scale, shift and gate). The ops
// below sum those gradients with contiguous row loops instead.

/// Sums the `len / m` consecutive chunks of length `m` of `g` into one chunk.
fn sum_chunks(g: &[f32], m: usize) -> Vec<f32> {
    let mut out = vec![0f32; m];
    for c in g.chunks_exact(m) {
        out.iter_mut().zip(c).for_each(|(o, v)| *o += v);
    }
    out
}

/// `x + y` where y's shape is the trailing part of x's (a bias `[D]` over `[..., D]`, a position
/// table `[T, W]` over `[N, T, W]`).
struct AddTrailing;

/// Backward of [`AddTrailing`] for y: the gradient summed over the leading chunks.
struct SumChunks {
    m: usize,
}

impl CustomOp2 for AddTrailing {
    fn name(&self) -> &'static str {
        "fused-add-trailing"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, y) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?);
        let m = y.len();
        if m == 0 || x.len() % m != 0 {
            bail!("fused-add-trailing: {:?} is not a trailing part of {:?}", l2.dims(), l1.dims());
        }
        let mut out = x.to_vec();
        for c in out.chunks_exact_mut(m) {
            c.iter_mut().zip(y).for_each(|(o, v)| *o += v);
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
    fn bwd(&self, _x: &Tensor, y: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = g.contiguous()?.apply_op1_no_bwd(&SumChunks { m: y.elem_count() })?.reshape(y.shape())?;
        Ok((Some(g.clone()), Some(dy)))
    }
}

impl CustomOp1 for SumChunks {
    fn name(&self) -> &'static str {
        "fused-sum-chunks"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = slice(s, l, self.name())?;
        if self.m == 0 || g.len() % self.m != 0 {
            bail!("fused-sum-chunks: {} elements are not chunks of {}", g.len(), self.m);
        }
        Ok((CpuStorage::F32(sum_chunks(g, self.m)), Shape::from(self.m)))
    }
}

/// `x + y` for `y` shaped like the trailing dims of `x` (a bias, a position table); any other
/// pair of shapes takes `broadcast_add`.
pub fn add_trailing(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    let (xd, yd) = (x.dims(), y.dims());
    let trailing = yd.len() <= xd.len() && xd[xd.len() - yd.len()..] == *yd && y.elem_count() > 0;
    if !fusable(&[x, y]) || !trailing {
        return x.broadcast_add(y);
    }
    x.contiguous()?.apply_op2(&y.contiguous()?, AddTrailing)
}

/// Checks x `[B, T, D]` against per-row tensors `[B, 1, D]`; returns (B, T, D).
fn rows_layout(x: &Layout, rows: &[&Layout], op: &str) -> Result<(usize, usize, usize)> {
    let &[b, t, d] = x.dims() else { bail!("{op}: x must be [B, T, D], got {:?}", x.dims()) };
    for r in rows {
        if r.dims() != [b, 1, d] {
            bail!("{op}: expected a [{b}, 1, {d}] row tensor, got {:?}", r.dims());
        }
    }
    Ok((b, t, d))
}

/// pi0.5's adaptive-norm modulation `x * (1 + scale) + shift`, x `[B, T, D]`, scale and shift
/// `[B, 1, D]`.
struct Modulate;

/// (x, scale, g) -> `[dx (B T D) | dscale (B D) | dshift (B D)]`.
struct ModulateBwd;

impl CustomOp3 for Modulate {
    fn name(&self) -> &'static str {
        "fused-modulate"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, t, d) = rows_layout(l1, &[l2, l3], self.name())?;
        let (x, sc, sh) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?, slice(s3, l3, self.name())?);
        let mut out = vec![0f32; x.len()];
        for (i, (xr, yr)) in x.chunks_exact(d).zip(out.chunks_exact_mut(d)).enumerate() {
            let r = (i / t) * d;
            let (sc, sh) = (&sc[r..r + d], &sh[r..r + d]);
            for j in 0..d {
                yr[j] = xr[j] * (1.0 + sc[j]) + sh[j];
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
    fn bwd(
        &self,
        x: &Tensor,
        scale: &Tensor,
        shift: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        unpack3(&x.apply_op3_no_bwd(scale, &g.contiguous()?, &ModulateBwd)?, [x, scale, shift])
    }
}

impl CustomOp3 for ModulateBwd {
    fn name(&self) -> &'static str {
        "fused-modulate-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, t, d) = rows_layout(l1, &[l2], self.name())?;
        let (x, sc, g) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?, slice(s3, l3, self.name())?);
        let (n, r) = (x.len(), b * d);
        let mut out = vec![0f32; n + 2 * r];
        let (dx, rest) = out.split_at_mut(n);
        let (dsc, dsh) = rest.split_at_mut(r);
        for i in 0..b * t {
            let (row, o) = ((i / t) * d, i * d);
            for j in 0..d {
                let gv = g[o + j];
                dx[o + j] = gv * (1.0 + sc[row + j]);
                dsc[row + j] += gv * x[o + j];
                dsh[row + j] += gv;
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(n + 2 * r)))
    }
}

/// `x * (1 + scale) + shift` for x `[B, T, D]` and scale, shift `[B, 1, D]` (pi0.5's adaptive
/// RMSNorm after the normalisation); other shapes take the broadcast ops.
pub fn modulate(x: &Tensor, scale: &Tensor, shift: &Tensor) -> Result<Tensor> {
    let rows = |t: &Tensor| matches!(x.dims(), &[b, _, d] if t.dims() == [b, 1, d]);
    if !fusable(&[x, scale, shift]) || !rows(scale) || !rows(shift) {
        return reference::modulate(x, scale, shift);
    }
    x.contiguous()?.apply_op3(&scale.contiguous()?, &shift.contiguous()?, Modulate)
}

/// The gated residual `x + y * gate`, x and y `[B, T, D]`, gate `[B, 1, D]`.
struct GatedResidual;

/// (y, gate, g) -> `[dy (B T D) | dgate (B D)]`.
struct GatedResidualBwd;

impl CustomOp3 for GatedResidual {
    fn name(&self) -> &'static str {
        "fused-gated-residual"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, t, d) = rows_layout(l1, &[l3], self.name())?;
        if l2.dims() != l1.dims() {
            bail!("fused-gated-residual: x {:?} and y {:?} differ in shape", l1.dims(), l2.dims());
        }
        let (x, y, gate) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?, slice(s3, l3, self.name())?);
        let mut out = vec![0f32; x.len()];
        for i in 0..x.len() / d {
            let (row, o) = ((i / t) * d, i * d);
            for j in 0..d {
                out[o + j] = x[o + j] + y[o + j] * gate[row + j];
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
    fn bwd(
        &self,
        _x: &Tensor,
        y: &Tensor,
        gate: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let out = y.apply_op3_no_bwd(gate, &g.contiguous()?, &GatedResidualBwd)?;
        let n = y.elem_count();
        Ok((
            Some(g.clone()),
            Some(out.narrow(0, 0, n)?.reshape(y.shape())?),
            Some(out.narrow(0, n, gate.elem_count())?.reshape(gate.shape())?),
        ))
    }
}

impl CustomOp3 for GatedResidualBwd {
    fn name(&self) -> &'static str {
        "fused-gated-residual-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, t, d) = rows_layout(l1, &[l2], self.name())?;
        let (y, gate, g) = (slice(s1, l1, self.name())?, slice(s2, l2, self.name())?, slice(s3, l3, self.name())?);
        let (n, r) = (y.len(), b * d);
        let mut out = vec![0f32; n + r];
        let (dy, dgate) = out.split_at_mut(n);
        for i in 0..b * t {
            let (row, o) = ((i / t) * d, i * d);
            for j in 0..d {
                let gv = g[o + j];
                dy[o + j] = gv * gate[row + j];
                dgate[row + j] += gv * y[o + j];
            }
        }
        Ok((CpuStorage::F32(out), Shape::from(n + r)))
    }
}

/// `x + y * gate` for x, y `[B, T, D]` and gate `[B, 1, D]` (the adaptive block's gated
/// residual); other shapes take the broadcast ops.
pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
    let fits = matches!(x.dims(), &[b, _, d] if gate.dims() == [b, 1, d]) && y.dims() == x.dims();
    if !fusable(&[x, y, gate]) || !fits {
        return reference::gated_residual(x, y, gate);
    }
    x.contiguous()?.apply_op3(&y.contiguous()?, &gate.contiguous()?, GatedResidual)
}

/// Rows and widths of a linear layer: x `[..., K]` (N rows), W `[O, K]`, bias `[O]`.
fn linear_dims(x: &Layout, w: &Layout, b: Option<&Layout>, op: &str) -> Result<(usize, usize, usize)> {
    let (&[o, k], Some(&kx)) = (w.dims(), x.dims().last()) else {
        bail!("{op}: x {:?} must be [..., K] and W {:?} [O, K]", x.dims(), w.dims())
    };
    if kx != k || b.is_some_and(|b| b.dims() != [o]) {
        bail!(
            "{op}: x {:?}, W {:?}, bias {:?} do not fit x [..., K], W [O, K], bias [O]",
            x.dims(),
            w.dims(),
            b.map(|b| b.dims())
        );
    }
    Ok((x.shape().elem_count() / k.max(1), o, k))
}

/// A linear layer `x W^T (+ b)` as one node of candle's graph (it was 4-5: the reshapes to and
/// from 2-D, the transpose, the product, the bias add; each with a gradient buffer to fill and
/// add). Forward: the bias rows, then gemm adds `x W^T` onto them. Inputs (x, W) or (x, W, b).
struct LinearOp;

/// Backward of [`LinearOp`]: (x, W, g) -> `[dx = g W | dW = g^T x | db = column sums of g]`.
struct LinearBwd {
    bias: bool,
}

fn linear_fwd(x: &[f32], w: &[f32], b: Option<&[f32]>, (n, o, k): (usize, usize, usize)) -> Result<Vec<f32>> {
    // SAFETY: every row is the bias, or (no bias) gemm writes the whole n x o product without
    // reading it (accumulate = false; for k = 0 gemm_into writes zeros).
    let mut y = unsafe { output_buffer(n * o) };
    if let Some(b) = b {
        y.chunks_exact_mut(o.max(1)).for_each(|r| r.copy_from_slice(b));
    }
    // W [O, K] read as W^T [K, O]: row stride 1, column stride K.
    gemm_into((n, o, k), &mut y, (x, k, 1), (w, 1, k), 1.0, b.is_some())?;
    Ok(y)
}

fn linear_shape(x: &Layout, o: usize) -> Shape {
    let mut d = x.dims().to_vec();
    if let Some(last) = d.last_mut() {
        *last = o;
    }
    Shape::from(d)
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "fused-linear"
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let op = "fused-linear";
        let dims = linear_dims(l1, l2, None, op)?;
        let y = linear_fwd(slice(s1, l1, op)?, slice(s2, l2, op)?, None, dims)?;
        Ok((CpuStorage::F32(y), linear_shape(l1, dims.1)))
    }
    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let out = x.apply_op3_no_bwd(w, &g.contiguous()?, &LinearBwd { bias: false })?;
        let nx = x.elem_count();
        Ok((Some(out.narrow(0, 0, nx)?.reshape(x.shape())?), Some(out.narrow(0, nx, w.elem_count())?.reshape(w.shape())?)))
    }
}

impl CustomOp3 for LinearOp {
    fn name(&self) -> &'static str {
        "fused-linear-bias"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = "fused-linear-bias";
        let dims = linear_dims(l1, l2, Some(l3), op)?;
        let y = linear_fwd(slice(s1, l1, op)?, slice(s2, l2, op)?, Some(slice(s3, l3, op)?), dims)?;
        Ok((CpuStorage::F32(y), linear_shape(l1, dims.1)))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        unpack3(&x.apply_op3_no_bwd(w, &g.contiguous()?, &LinearBwd { bias: true })?, [x, w, b])
    }
}

impl CustomOp3 for LinearBwd {
    fn name(&self) -> &'static str {
        "fused-linear-bwd"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let op = self.name();
        let (n, o, k) = linear_dims(l1, l2, None, op)?;
        let (x, w, g) = (slice(s1, l1, op)?, slice(s2, l2, op)?, slice(s3, l3, op)?);
        if g.len() != n * o {
            bail!("{op}: output gradient {:?} for {n} rows of {o}", l3.dims());
        }
        let nb = if self.bias { o } else { 0 };
        // SAFETY: dx and dw are whole gemm products (accumulate = false), db the row sums.
        let mut out = unsafe { output_buffer(n * k + o * k + nb) };
        let (dx, rest) = out.split_at_mut(n * k);
        let (dw, db) = rest.split_at_mut(o * k);
        gemm_into((n, k, o), dx, (g, o, 1), (w, k, 1), 1.0, false)?;
        // dW = g^T x: g [N, O] read transposed (row stride 1, column stride O).
        gemm_into((o, k, n), dw, (g, 1, o), (x, k, 1), 1.0, false)?;
        if self.bias && o > 0 {
            db.copy_from_slice(&sum_chunks(g, o));
        }
        Ok((CpuStorage::F32(out), Shape::from(n * k + o * k + nb)))
    }
}

/// A linear layer `x W^T (+ b)` for x `[..., in]` and W `[out, in]` (the checkpoint's layout),
/// fused ([`LinearOp`]: one node, W's gradient one product over all rows); other dtypes and
/// devices take one 2-D product and a broadcast bias add.
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let dims = x.dims();
    let Some((&k, lead)) = dims.split_last() else { bail!("linear: the input is a scalar") };
    let mut ts = vec![x, w];
    ts.extend(b);
    if fusable(&ts) && w.rank() == 2 {
        let (x, w) = (x.contiguous()?, w.contiguous()?);
        return match b {
            Some(b) => x.apply_op3(&w, &b.contiguous()?, LinearOp),
            None => x.apply_op2(&w, LinearOp),
        };
    }
    let x2 = if dims.len() == 2 { x.clone() } else { x.contiguous()?.reshape((lead.iter().product::<usize>(), k))? };
    let y = x2.matmul(&w.t()?)?;
    let mut out_dims = lead.to_vec();
    out_dims.push(w.dim(0)?);
    let y = y.reshape(out_dims)?;
    match b {
        Some(b) => add_trailing(&y, b),
        None => Ok(y),
    }
}

// ---------------------------------------------------------------- head split and merge

/// `[B, A1, A2, D]` -> `[B, A2, A1, D]` as one copy and one node: the head split
/// `[B, T, H, Dh] -> [B, H, T, Dh]` after a projection and the merge back before the output
/// projection (each was 3 nodes: reshape, transpose, copy). Its backward is the inverse swap.
struct SwapMid {
    a1: usize,
    a2: usize,
    d: usize,
    out: Shape,
}

impl CustomOp1 for SwapMid {
    fn name(&self) -> &'static str {
        "fused-swap-heads"
    }
    fn cpu_fwd(&self, st: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = slice(st, l, self.name())?;
        let (a1, a2, d) = (self.a1, self.a2, self.d);
        let block = a1 * a2 * d;
        if block == 0 || src.len() % block != 0 || src.len() != self.out.elem_count() {
            bail!("fused-swap-heads: {:?} is not [B, {a1}, {a2}, {d}] for {:?}", l.dims(), self.out.dims());
        }
        // SAFETY: src.len() is a multiple of the block (checked above), and within a block
        // (i, j) -> (j, i) is a bijection of the a1 x a2 rows of d: every element is written.
        let mut out = unsafe { output_buffer(src.len()) };
        for (sb, ob) in src.chunks_exact(block).zip(out.chunks_exact_mut(block)) {
            for i in 0..a1 {
                for j in 0..a2 {
                    let (si, oi) = ((i * a2 + j) * d, (j * a1 + i) * d);
                    ob[oi..oi + d].copy_from_slice(&sb[si..si + d]);
                }
            }
        }
        Ok((CpuStorage::F32(out), self.out.clone()))
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let inv = SwapMid { a1: self.a2, a2: self.a1, d: self.d, out: arg.shape().clone() };
        Ok(Some(g.contiguous()?.apply_op1_no_bwd(&inv)?))
    }
}

/// Counts a real copy at `site` (see [`copies`]) when the swap moves data (both axes > 1).
fn count_swap(site: Option<&'static str>, a1: usize, a2: usize) {
    if let Some(site) = site {
        if a1 > 1 && a2 > 1 {
            copies::count(site);
        }
    }
}

/// Projected tokens `[B, T, n * Dh]` -> heads `[B, n, T, Dh]` (contiguous), one node; the copy
/// is counted at `site` when given.
pub fn split_heads(x: &Tensor, n: usize, dh: usize, site: Option<&'static str>) -> Result<Tensor> {
    let (b, t, w) = x.dims3()?;
    if w != n * dh {
        bail!("split_heads: width {w} is not {n} heads x {dh}");
    }
    if !fusable(&[x]) {
        let v = x.reshape((b, t, n, dh))?.transpose(1, 2)?;
        return match site {
            Some(site) => copies::contiguous(&v, site),
            None => v.contiguous(),
        };
    }
    count_swap(site, t, n);
    x.contiguous()?.apply_op1(SwapMid { a1: t, a2: n, d: dh, out: Shape::from((b, n, t, dh)) })
}

/// Heads `[B, H, T, Dh]` -> tokens `[B, T, H * Dh]` (contiguous), one node; the copy is counted
/// at `site` when given.
pub fn merge_heads(x: &Tensor, site: Option<&'static str>) -> Result<Tensor> {
    let (b, h, t, dh) = x.dims4()?;
    if !fusable(&[x]) {
        let v = x.transpose(1, 2)?;
        let v = match site {
            Some(site) => copies::contiguous(&v, site)?,
            None => v.contiguous()?,
        };
        return v.reshape((b, t, h * dh));
    }
    count_swap(site, h, t);
    x.contiguous()?.apply_op1(SwapMid { a1: h, a2: t, d: dh, out: Shape::from((b, t, h * dh)) })
}

// ---------------------------------------------------------------- copies

/// Contiguous copies at named sites of the attention (issue "CPU speed": no avoidable copies).
///
/// [`contiguous`](copies::contiguous) is `Tensor::contiguous` that counts the calls that really
/// copied (a non-contiguous input) per site and per thread. Counting costs one thread-local map
/// update per real copy (the copy itself costs far more), so every build counts: the tests and
/// the graphs run the same build. Tests read [`snapshot`](copies::snapshot) around one forward to
/// check that the only copies are the head split and merge (a matmul cannot read a
/// [B, T, H, Dh] view as [B, H, T, Dh]), and none at the K transpose, the K/V concatenation or
/// the scores.
pub mod copies {
    use candle_core::{Result, Tensor};

    thread_local! {
        static COUNTS: std::cell::RefCell<std::collections::BTreeMap<&'static str, usize>> =
            const { std::cell::RefCell::new(std::collections::BTreeMap::new()) };
    }

    /// `t.contiguous()`, counting a real copy under `site`.
    pub fn contiguous(t: &Tensor, site: &'static str) -> Result<Tensor> {
        if !t.is_contiguous() {
            count(site);
        }
        t.contiguous()
    }

    /// Counts one real copy at `site` (a fused op that copies, e.g. the head split).
    pub fn count(site: &'static str) {
        COUNTS.with(|c| *c.borrow_mut().entry(site).or_default() += 1);
    }

    /// Copies counted on this thread since the last [`reset`].
    pub fn snapshot() -> std::collections::BTreeMap<&'static str, usize> {
        COUNTS.with(|c| c.borrow().clone())
    }

    pub fn reset() {
        COUNTS.with(|c| c.borrow_mut().clear());
    }

    /// Whether this build counts (always, since the dev profile builds the model without debug
    /// assertions).
    pub const COUNTING: bool = true;
}

// ---------------------------------------------------------------- AdamW

/// One fused AdamW step, in place and without allocating: `m = b1 m + (1 - b1) g'`,
/// `v = b2 v + (1 - b2) g'^2`, `theta = decay * theta - lr * (m / c1) / (sqrt(v / c2) + eps)`,
/// with `g' = factor * g` (gradient clipping). Two passes: the moments (each updated in place
/// from g), then the parameter (in place from m and v).
#[derive(Debug, Clone, Copy)]
pub struct AdamWStep {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    /// bias corrections `1 - beta^t`
    pub c1: f64,
    pub c2: f64,
    pub eps: f64,
    /// `1 - lr * weight_decay` for decayed variables, 1 otherwise
    pub decay: f64,
    /// gradient scale (clipping)
    pub factor: f64,
}

fn slice_mut<'a>(s: &'a mut CpuStorage, l: &Layout, op: &str) -> Result<&'a mut [f32]> {
    let Some((a, b)) = l.contiguous_offsets() else { bail!("{op}: tensor is not contiguous") };
    match s {
        CpuStorage::F32(v) => Ok(&mut v[a..b]),
        other => bail!("{op}: f32 only, got {:?}", other.dtype()),
    }
}

/// `moment = keep * moment + scale * g^(1 or 2)`, in place (`keep = beta`,
/// `scale = (1 - beta) factor^(1 or 2)`, computed in f64 by the caller).
struct Moment {
    keep: f32,
    scale: f32,
    square: bool,
}

impl InplaceOp2 for Moment {
    fn name(&self) -> &'static str {
        "fused-adamw-moment"
    }
    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
        let g = slice(s2, l2, self.name())?;
        let m = slice_mut(s1, l1, self.name())?;
        if m.len() != g.len() {
            bail!("fused-adamw: moment has {} elements, the gradient {}", m.len(), g.len());
        }
        let (b, c) = (self.keep, self.scale);
        if self.square {
            m.iter_mut().zip(g).for_each(|(m, g)| *m = b * *m + c * (g * g));
        } else {
            m.iter_mut().zip(g).for_each(|(m, g)| *m = b * *m + c * g);
        }
        Ok(())
    }
}

impl InplaceOp3 for AdamWStep {
    fn name(&self) -> &'static str {
        "fused-adamw"
    }
    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let (m, v) = (slice(s2, l2, self.name())?, slice(s3, l3, self.name())?);
        let theta = slice_mut(s1, l1, self.name())?;
        if theta.len() != m.len() || theta.len() != v.len() {
            bail!("fused-adamw: sizes differ: theta {}, m {}, v {}", theta.len(), m.len(), v.len());
        }
        let (ic1, ic2) = ((1.0 / self.c1) as f32, (1.0 / self.c2) as f32);
        let (decay, lr, eps) = (self.decay as f32, self.lr as f32, self.eps as f32);
        for i in 0..theta.len() {
            theta[i] = decay * theta[i] - lr * (m[i] * ic1) / ((v[i] * ic2).sqrt() + eps);
        }
        Ok(())
    }
}

/// Applies one AdamW step to a variable's tensor `theta` with gradient `grad` and the optimizer's
/// moment tensors `m`, `v` (all updated in place; same shape, contiguous f32 on the CPU).
pub fn adamw_update(theta: &Tensor, grad: &Tensor, m: &Tensor, v: &Tensor, step: &AdamWStep) -> Result<()> {
    for (name, t) in [("variable", theta), ("m", m), ("v", v)] {
        if !(t.device().is_cpu() && t.dtype() == DType::F32 && t.is_contiguous()) {
            bail!("fused-adamw: the {name} must be a contiguous f32 CPU tensor (got {:?} on {:?})", t.dtype(), t.device());
        }
    }
    let g = grad.contiguous()?;
    let f = step.factor;
    m.inplace_op2(&g, &Moment { keep: step.beta1 as f32, scale: ((1.0 - step.beta1) * f) as f32, square: false })?;
    v.inplace_op2(&g, &Moment { keep: step.beta2 as f32, scale: ((1.0 - step.beta2) * f * f) as f32, square: true })?;
    theta.inplace_op3(m, v, step)
}

/// `shadow = decay * shadow + (1 - decay) * theta`, in place (the exponential moving average of
/// a variable; contiguous f32 CPU tensors of one shape).
pub fn ema_update(shadow: &Tensor, theta: &Tensor, decay: f64) -> Result<()> {
    if !(shadow.device().is_cpu() && shadow.dtype() == DType::F32 && shadow.is_contiguous()) {
        bail!("ema: the average must be a contiguous f32 CPU tensor (got {:?} on {:?})", shadow.dtype(), shadow.device());
    }
    let theta = theta.contiguous()?;
    shadow.inplace_op2(&theta, &Moment { keep: decay as f32, scale: (1.0 - decay) as f32, square: false })
}

/// `sum(v^2)` in f64 over 8 running sums (so that the loop vectorises: one sequential sum was
/// 1.2% of a training step), added up at the end.
fn sum_sq_f64(v: &[f32]) -> f64 {
    let mut acc = [0f64; 8];
    let chunks = v.chunks_exact(8);
    let tail = chunks.remainder().iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>();
    for c in chunks {
        acc.iter_mut().zip(c).for_each(|(a, &x)| *a += (x as f64) * (x as f64));
    }
    acc.iter().sum::<f64>() + tail
}

/// Sum of squares of an f32 CPU tensor in one pass (the gradient norm), f64 accumulation.
pub fn sum_sq(t: &Tensor) -> Result<f64> {
    if !(t.device().is_cpu() && t.dtype() == DType::F32) {
        return Ok(t.to_dtype(DType::F32)?.sqr()?.sum_all()?.to_scalar::<f32>()? as f64);
    }
    let t = t.contiguous()?;
    let (st, l) = t.storage_and_layout();
    match &*st {
        candle_core::Storage::Cpu(s) => Ok(sum_sq_f64(slice(s, l, "sum-sq")?)),
        _ => bail!("sum-sq: CPU tensors only"),
    }
}

/// The compositions of primitive candle ops the fused kernels replace (and are tested against).
pub mod reference {
    use candle_core::{Result, Tensor, D};

    pub fn rms_normalize(x: &Tensor, eps: f64) -> Result<Tensor> {
        let ms = x.sqr()?.mean_keepdim(D::Minus1)?;
        x.broadcast_div(&(ms + eps)?.sqrt()?)
    }

    pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f64) -> Result<Tensor> {
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        xc.broadcast_div(&(var + eps)?.sqrt()?)?.broadcast_mul(w)?.broadcast_add(b)
    }

    /// RoPE as primitive ops: `x * cos + [-x2, x1] * sin`.
    pub fn rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
        let half = x.dim(D::Minus1)? / 2;
        let x1 = x.narrow(D::Minus1, 0, half)?;
        let x2 = x.narrow(D::Minus1, half, half)?;
        let rot = Tensor::cat(&[&x2.neg()?, &x1], D::Minus1)?;
        x.broadcast_mul(cos)? + rot.broadcast_mul(sin)?
    }

    /// Grouped-query attention as primitive ops: the query heads of one K/V group folded into
    /// the token axis (no repeat of K/V), two products around the masked softmax.
    pub fn attention_gqa(q: &Tensor, k: &Tensor, v: &Tensor, mask: Option<&Tensor>, scale: f64) -> Result<Tensor> {
        let (b, h, t, dh) = q.dims4()?;
        let (_, hkv, s, _) = k.dims4()?;
        if hkv == 0 || h % hkv != 0 {
            candle_core::bail!("attention: {h} query heads are not a multiple of {hkv} K/V heads");
        }
        let qg = (q * scale)?.reshape((b, hkv, h / hkv * t, dh))?;
        let scores = qg.matmul(&k.t()?)?.reshape((b, h, t, s))?;
        let p = match mask {
            Some(m) => super::masked_softmax(&scores, m)?,
            None => super::softmax_last_dim(&scores)?,
        };
        p.reshape((b, hkv, h / hkv * t, s))?.matmul(v)?.reshape((b, h, t, dh))
    }

    /// `x * (1 + scale) + shift` as broadcast ops.
    pub fn modulate(x: &Tensor, scale: &Tensor, shift: &Tensor) -> Result<Tensor> {
        x.broadcast_mul(&(scale + 1.0)?)?.broadcast_add(shift)
    }

    /// `x + y * gate` as broadcast ops.
    pub fn gated_residual(x: &Tensor, y: &Tensor, gate: &Tensor) -> Result<Tensor> {
        x + y.broadcast_mul(gate)?
    }

    pub fn gelu_tanh(x: &Tensor) -> Result<Tensor> {
        const C: f64 = 0.797_884_560_802_865_4; // sqrt(2/pi)
        let inner = ((x.sqr()? * 0.044715)? + 1.0)?.mul(x)?.affine(C, 0.0)?;
        (x * 0.5)?.mul(&(inner.tanh()? + 1.0)?)
    }
}

#[cfg(test)]
mod tests {
    use super::{exp_f32, softmax_in_place, tanh_via_exp};

    /// Against f64's `exp` on a dense grid over the range the kernels use and at the edges:
    /// at most 2 ulp (2.5e-7 relative), and the documented clamps, NaN and saturation.
    #[test]
    fn exp_f32_matches_f64_exp() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x <= 88.0 {
            let want = (x as f64).exp();
            let rel = ((exp_f32(x) as f64) - want).abs() / want;
            worst = worst.max(rel);
            x += 1.0e-3;
        }
        for x in [0.0f32, -0.0, 1e-8, -1e-8, 0.5, -0.5, 1.0, 10.0, -10.0, 80.0, -80.0] {
            let want = (x as f64).exp();
            worst = worst.max(((exp_f32(x) as f64) - want).abs() / want);
        }
        assert!(worst < 2.5e-7, "worst relative error {worst:e}");
        assert!(worst > 0.0, "the grid is not exercising anything");
        assert_eq!(exp_f32(0.0), 1.0);
        // Clamped: below -87.3 the value at -87.3 (a normal number), above 88.3 the value there.
        assert_eq!(exp_f32(-1e30), exp_f32(-87.3));
        assert!(exp_f32(-1e30) > 0.0 && exp_f32(-1e30).is_normal());
        assert_eq!(exp_f32(f32::INFINITY), exp_f32(88.3));
        assert!(exp_f32(88.3).is_finite() && exp_f32(88.3) > 1e38);
        assert!(exp_f32(f32::NAN).is_nan());
        assert_eq!(tanh_via_exp(100.0), 1.0);
        assert_eq!(tanh_via_exp(-100.0), -1.0);
        assert!((tanh_via_exp(0.3) as f64 - 0.3f64.tanh()).abs() < 2e-7);
    }

    /// The softmax keeps its contract with the new exponential: sums to 1, masked keys exactly 0,
    /// NaN through, and the same values as f64 to 1e-6.
    #[test]
    fn softmax_in_place_with_exp_f32() {
        let mut row = vec![0.3f32, -1.2, 2.5, -1e30, 0.0, 7.0];
        let x64: Vec<f64> = row.iter().map(|&v| v as f64).collect();
        softmax_in_place(&mut row);
        let m = x64.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z: f64 = x64.iter().map(|v| (v - m).exp()).sum();
        for (y, x) in row.iter().zip(&x64) {
            assert!((*y as f64 - (x - m).exp() / z).abs() < 1e-6, "{y} vs {}", (x - m).exp() / z);
        }
        assert_eq!(row[3], 0.0);
        assert!((row.iter().map(|&v| v as f64).sum::<f64>() - 1.0).abs() < 1e-6);
        let mut nan = vec![1.0f32, f32::NAN];
        softmax_in_place(&mut nan);
        assert!(nan.iter().all(|v| v.is_nan()));
    }
}
