//! V-JEPA self-supervised objective, for pretraining our own `small` encoder
//! (no V-JEPA 2 weights can be downloaded here). The recipe of V-JEPA:
//!
//! - **multi-block masking**: a mask is the union of `blocks` random
//!   rectangles of `scale` x the grid area with aspect ratio in `aspect`,
//!   spanning every tubelet (tubes through time); two mask families per clip
//!   (short-range 8 x 0.15 and long-range 2 x 0.7);
//! - the **context encoder** sees only the unmasked tokens (at their RoPE
//!   positions); the **predictor** gets them plus mask tokens at the target
//!   positions and predicts the target tokens' features;
//! - the **target encoder** is an EMA of the context encoder and sees the
//!   whole clip; its outputs are layer-normalised (no affine) and detached;
//! - **L1 latent regression** on the masked tokens, averaged over families.
//!
//! Masks differ per sample; as V-JEPA's collator does, every sample's context
//! and target sets are cut to the batch minimum so the batch stays
//! rectangular (we drop a random subset, not the last positions).

use crate::rng::Rng;
use crate::vjepa::{gather_tokens, VJepaEncoder, VJepaPredictor};
use candle_core::{Result, Tensor, D};
use serde::{Deserialize, Serialize};

/// One mask family: union of `blocks` rectangles of `scale` x area.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaskSpec {
    pub blocks: usize,
    pub scale: f64,
    #[serde(default = "default_aspect")]
    pub aspect: (f64, f64),
}

fn default_aspect() -> (f64, f64) {
    (0.75, 1.5)
}

impl MaskSpec {
    /// V-JEPA's short-range (8 x 0.15) and long-range (2 x 0.7) families.
    pub fn vjepa_default() -> Vec<MaskSpec> {
        vec![
            MaskSpec { blocks: 8, scale: 0.15, aspect: default_aspect() },
            MaskSpec { blocks: 2, scale: 0.7, aspect: default_aspect() },
        ]
    }
}

/// A spatial mask of the `gh x gw` grid (row-major; `true` = target).
pub fn multiblock_mask(rng: &mut Rng, gh: usize, gw: usize, spec: &MaskSpec) -> Vec<bool> {
    let mut m = vec![false; gh * gw];
    let area = spec.scale * (gh * gw) as f64;
    let (lo, hi) = (spec.aspect.0.ln(), spec.aspect.1.ln());
    for _ in 0..spec.blocks {
        let ar = (lo + rng.uniform() * (hi - lo)).exp();
        let h = ((area * ar).sqrt().round() as usize).clamp(1, gh);
        let w = ((area / ar).sqrt().round() as usize).clamp(1, gw);
        let top = (rng.uniform() * (gh - h + 1) as f64) as usize;
        let left = (rng.uniform() * (gw - w + 1) as f64) as usize;
        for r in top..(top + h).min(gh) {
            for c in left..(left + w).min(gw) {
                m[r * gw + c] = true;
            }
        }
    }
    m
}

/// Context and target token ids of a batch (rows of equal length).
#[derive(Debug, Clone, PartialEq)]
pub struct MaskedIds {
    pub context: Vec<Vec<u32>>,
    pub target: Vec<Vec<u32>>,
}

fn shuffle_truncate(rng: &mut Rng, v: &mut Vec<u32>, n: usize) {
    for i in (1..v.len()).rev() {
        let j = (rng.uniform() * (i + 1) as f64) as usize;
        v.swap(i, j.min(i));
    }
    v.truncate(n);
    v.sort_unstable();
}

/// Samples one mask per clip on the grid `(depth, rows, cols)` (tubes
/// through all tubelets) and cuts the sets to the batch minimum. At least
/// `min_context` tokens stay visible: cells are unmasked at random until so.
pub fn sample_masks(rng: &mut Rng, batch: usize, grid: (usize, usize, usize), spec: &MaskSpec, min_context: usize) -> MaskedIds {
    let (gt, gh, gw) = grid;
    let per = gh * gw;
    let mut ctx = Vec::with_capacity(batch);
    let mut tgt = Vec::with_capacity(batch);
    for _ in 0..batch {
        let mut m = multiblock_mask(rng, gh, gw, spec);
        while m.iter().filter(|x| !**x).count() * gt < min_context.min(gt * per - gt) {
            let i = (rng.uniform() * per as f64) as usize % per;
            m[i] = false;
        }
        if m.iter().all(|x| !*x) {
            let i = (rng.uniform() * per as f64) as usize % per;
            m[i] = true;
        }
        let (mut c, mut t) = (Vec::new(), Vec::new());
        for f in 0..gt {
            for (i, &masked) in m.iter().enumerate() {
                let id = (f * per + i) as u32;
                if masked {
                    t.push(id)
                } else {
                    c.push(id)
                }
            }
        }
        ctx.push(c);
        tgt.push(t);
    }
    let nc = ctx.iter().map(Vec::len).min().unwrap_or(0);
    let nt = tgt.iter().map(Vec::len).min().unwrap_or(0);
    for c in &mut ctx {
        shuffle_truncate(rng, c, nc);
    }
    for t in &mut tgt {
        shuffle_truncate(rng, t, nt);
    }
    MaskedIds { context: ctx, target: tgt }
}

/// Layer norm without affine over the last dim (V-JEPA's target normalisation).
pub fn plain_layer_norm(x: &Tensor, eps: f64) -> Result<Tensor> {
    let mean = x.mean_keepdim(D::Minus1)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
    xc.broadcast_div(&(var + eps)?.sqrt()?)
}

/// The JEPA loss of one batch of clips `[B, T, C, H, W]`: mean over mask
/// families of the L1 distance between predicted and target features on the
/// masked tokens. Gradients flow into `encoder` and `predictor` only.
/// `variance = Some((weight, gamma, groups))` adds VJ-VCR's variance term:
/// a hinge `max(0, gamma - std)` on the per-channel std of each clip's mean
/// context feature across the clips of one group (camera view: between-view
/// differences alone would satisfy it), averaged over groups. It keeps a
/// small-data JEPA from mapping every image of a view to the same features;
/// `None` is the plain V-JEPA loss.
/// Returns the loss and the (detached, normalised) targets `[B, N, D]`.
pub fn jepa_loss(
    encoder: &VJepaEncoder,
    predictor: &VJepaPredictor,
    target_encoder: &VJepaEncoder,
    pixels: &Tensor,
    masks: &[MaskedIds],
    variance: Option<(f64, f64, &[usize])>,
) -> Result<(Tensor, Tensor)> {
    let targets = plain_layer_norm(&target_encoder.forward(pixels)?, 1e-6)?.detach();
    let (tokens, _) = encoder.embed(pixels)?;
    let mut total: Option<Tensor> = None;
    for (fam, m) in masks.iter().enumerate() {
        let ctx = encoder.forward_tokens(&gather_tokens(&tokens, &m.context)?, &m.context)?;
        let pred = predictor.forward(&ctx, &m.context, &m.target, fam)?;
        let want = gather_tokens(&targets, &m.target)?;
        let mut l = (pred - want)?.abs()?.mean_all()?;
        if let Some((w, gamma, groups)) = variance {
            let z = plain_layer_norm(&ctx, 1e-6)?.mean(1)?;
            l = (l + (grouped_variance_hinge(&z, gamma, groups)? * w)?)?;
        }
        total = Some(match total {
            Some(t) => (t + l)?,
            None => l,
        });
    }
    match total {
        Some(t) => Ok(((t / masks.len() as f64)?, targets)),
        None => candle_core::bail!("jepa_loss: no mask families"),
    }
}

/// `mean_c max(0, gamma - sqrt(var_b(z[:, c]) + 1e-4))` for `z` `[B, D]` (VICReg's variance term).
pub fn variance_hinge(z: &Tensor, gamma: f64) -> Result<Tensor> {
    let mean = z.mean_keepdim(0)?;
    let std = (z.broadcast_sub(&mean)?.sqr()?.mean(0)? + 1e-4)?.sqrt()?;
    (std.neg()? + gamma)?.relu()?.mean_all()
}

/// [`variance_hinge`] within each group of rows (groups of one row are
/// skipped), averaged over groups.
pub fn grouped_variance_hinge(z: &Tensor, gamma: f64, groups: &[usize]) -> Result<Tensor> {
    if groups.len() != z.dim(0)? {
        candle_core::bail!("variance term: {} group labels for {} rows", groups.len(), z.dim(0)?);
    }
    let mut terms = Vec::new();
    for g in 0..=groups.iter().copied().max().unwrap_or(0) {
        let rows: Vec<u32> = groups.iter().enumerate().filter(|(_, &x)| x == g).map(|(i, _)| i as u32).collect();
        if rows.len() >= 2 {
            let idx = Tensor::from_vec(rows.clone(), rows.len(), z.device())?;
            terms.push(variance_hinge(&z.index_select(&idx, 0)?, gamma)?);
        }
    }
    match terms.len() {
        0 => Tensor::zeros((), z.dtype(), z.device()),
        n => Tensor::stack(&terms, 0)?.sum_all()? / n as f64,
    }
}

/// Mean over channels of the standard deviation over all tokens of `x`
/// `[B, N, D]`: 1 for healthy normalised features, 0 when they collapse.
pub fn token_std(x: &Tensor) -> Result<f32> {
    let d = x.dim(D::Minus1)?;
    let flat = x.reshape(((), d))?;
    let mean = flat.mean_keepdim(0)?;
    flat.broadcast_sub(&mean)?.sqr()?.mean(0)?.sqrt()?.mean_all()?.to_scalar::<f32>()
}

/// Collapse monitor across images: the per-channel standard deviation, over
/// the clips of one `group` (camera view), of each clip's mean token of `x`
/// `[B, N, D]`, averaged over channels and groups. It falls towards 0 when
/// the encoder maps different images of a view to the same features, even
/// while [`token_std`] stays high (features that only encode position).
pub fn clip_std(x: &Tensor, groups: &[usize]) -> Result<f32> {
    let m = x.mean(1)?.to_vec2::<f32>()?;
    let d = m.first().map_or(0, Vec::len);
    let (mut acc, mut n) = (0f64, 0usize);
    let max_g = groups.iter().copied().max().unwrap_or(0);
    for g in 0..=max_g {
        let rows: Vec<&Vec<f32>> = m.iter().zip(groups).filter(|(_, &gi)| gi == g).map(|(r, _)| r).collect();
        if rows.len() < 2 {
            continue;
        }
        for c in 0..d {
            let mean = rows.iter().map(|r| f64::from(r[c])).sum::<f64>() / rows.len() as f64;
            let var = rows.iter().map(|r| (f64::from(r[c]) - mean).powi(2)).sum::<f64>() / rows.len() as f64;
            acc += var.sqrt();
        }
        n += d;
    }
    Ok(if n == 0 { 0.0 } else { (acc / n as f64) as f32 })
}

/// `target <- m * target + (1 - m) * online` for every pair of same-named variables.
pub fn ema_update(target: &[(String, candle_core::Var)], online: &[(String, candle_core::Var)], m: f64) -> Result<()> {
    for ((tn, t), (on, o)) in target.iter().zip(online) {
        if tn != on {
            candle_core::bail!("ema: variable order differs ('{tn}' vs '{on}')");
        }
        t.set(&((t.as_tensor() * m)? + (o.as_tensor() * (1.0 - m))?)?)?;
    }
    Ok(())
}
