//! Linear probe of frozen features: does an encoder's latent space carry the
//! robot state? Each frame (one view, as a still clip) is encoded, pooled to
//! a `cells x cells` grid of mean tokens (`cells = 1`: one mean token, so
//! position must be in the channels, not in which token holds it; `2`: a
//! coarse layout kept), the features are z-scored on the training episodes, and ridge regression
//! (nalgebra, Cholesky) maps them to the state. Episodes are split by index:
//! `% 5 == 4` test, `% 5 == 3` validation (picks the ridge strength), the
//! rest train. The score is the test R^2 averaged over state dimensions.

use crate::ClipFrames;
use anyhow::Context;
use candle_core::{Device, Tensor};
use nalgebra::DMatrix;
use serde::Serialize;
use unimpa_datasets::LeRobotDataset;
use unimpa_model::vjepa::{clip_grid, pool_tokens, VJepaEncoder};

/// Pooled features `[frames, cells^2 * D]` of view `view` (images as 1-frame clips).
pub fn frame_features(
    encoder: &VJepaEncoder,
    frames: &ClipFrames,
    view: usize,
    cells: usize,
    batch: usize,
) -> anyhow::Result<(usize, Vec<f32>)> {
    let s = frames.crop;
    let grid = clip_grid(encoder.config(), 1, s, s);
    let mut out = Vec::new();
    let mut dim = 0;
    let mut i = 0;
    while i < frames.frames() {
        let n = batch.min(frames.frames() - i);
        let mut buf = Vec::with_capacity(n * 3 * s * s);
        for k in i..i + n {
            buf.extend_from_slice(frames.frame(view, k));
        }
        let px = Tensor::from_vec(buf, (n, 1, 3, s, s), &Device::Cpu)?;
        let h = encoder.forward(&px)?;
        let p = pool_tokens(&h, grid, cells * cells)?.flatten_from(1)?;
        dim = p.dim(1)?;
        out.extend(p.flatten_all()?.to_vec1::<f32>()?);
        i += n;
    }
    Ok((dim, out))
}

#[derive(Debug, Clone, Serialize)]
pub struct ProbeResult {
    /// Test R^2 averaged over state dimensions.
    pub r2: f64,
    pub r2_per_dim: Vec<f64>,
    pub lambda: f64,
    pub train_frames: usize,
    pub test_frames: usize,
}

fn fit(x: &DMatrix<f64>, y: &DMatrix<f64>, lambda: f64) -> anyhow::Result<DMatrix<f64>> {
    let d = x.ncols();
    let a = x.transpose() * x + DMatrix::<f64>::identity(d, d) * lambda;
    let chol = a.cholesky().context("ridge: X^T X + lambda I is not positive definite")?;
    Ok(chol.solve(&(x.transpose() * y)))
}

fn r2(pred: &DMatrix<f64>, y: &DMatrix<f64>) -> Vec<f64> {
    (0..y.ncols())
        .map(|j| {
            let col = y.column(j);
            let mean = col.mean();
            let ss_tot: f64 = col.iter().map(|v| (v - mean).powi(2)).sum();
            let ss_res: f64 = col.iter().zip(pred.column(j).iter()).map(|(a, b)| (a - b).powi(2)).sum();
            1.0 - ss_res / ss_tot.max(1e-12)
        })
        .collect()
}

/// Ridge probe from `feats` `[frames, dim]` to `state` `[frames, sd]`.
pub fn ridge_probe(feats: &[f32], dim: usize, state: &[f32], sd: usize, split: &[u8]) -> anyhow::Result<ProbeResult> {
    let n = split.len();
    let rows = |which: u8| -> Vec<usize> { (0..n).filter(|&i| split[i] == which).collect() };
    let (tr, va, te) = (rows(0), rows(1), rows(2));
    if tr.is_empty() || va.is_empty() || te.is_empty() {
        anyhow::bail!("probe: need train, validation and test episodes (have {}, {}, {} frames)", tr.len(), va.len(), te.len());
    }
    // z-score with training statistics; a bias column is appended.
    let mut mean = vec![0f64; dim];
    let mut sdv = vec![0f64; dim];
    for &i in &tr {
        for j in 0..dim {
            mean[j] += f64::from(feats[i * dim + j]);
        }
    }
    mean.iter_mut().for_each(|m| *m /= tr.len() as f64);
    for &i in &tr {
        for j in 0..dim {
            sdv[j] += (f64::from(feats[i * dim + j]) - mean[j]).powi(2);
        }
    }
    sdv.iter_mut().for_each(|s| *s = (*s / tr.len() as f64).sqrt().max(1e-6));
    let xm = |idx: &[usize]| {
        DMatrix::from_fn(
            idx.len(),
            dim + 1,
            |r, c| if c == dim { 1.0 } else { (f64::from(feats[idx[r] * dim + c]) - mean[c]) / sdv[c] },
        )
    };
    let ym = |idx: &[usize]| DMatrix::from_fn(idx.len(), sd, |r, c| f64::from(state[idx[r] * sd + c]));
    let (xtr, ytr, xva, yva, xte, yte) = (xm(&tr), ym(&tr), xm(&va), ym(&va), xm(&te), ym(&te));
    let mut best = (f64::NEG_INFINITY, 1.0);
    for lambda in [0.1, 1.0, 10.0, 100.0, 1000.0] {
        let w = fit(&xtr, &ytr, lambda)?;
        let s: f64 = r2(&(&xva * &w), &yva).iter().sum::<f64>() / sd as f64;
        if s > best.0 {
            best = (s, lambda);
        }
    }
    // Refit on train + validation with the chosen strength, score on test.
    let trva: Vec<usize> = tr.iter().chain(va.iter()).copied().collect();
    let w = fit(&xm(&trva), &ym(&trva), best.1)?;
    let per = r2(&(&xte * &w), &yte);
    Ok(ProbeResult {
        r2: per.iter().sum::<f64>() / sd as f64,
        r2_per_dim: per,
        lambda: best.1,
        train_frames: trva.len(),
        test_frames: te.len(),
    })
}

/// Retrieval probe, the way the memory bank uses visual features (Eq.
/// visual_key: mean-pooled, l2-normalised keys): each test frame's state is
/// predicted as the mean state of its `k` most cosine-similar training
/// frames (train + validation episodes). Returns the test R^2 over dims.
pub fn knn_probe(feats: &[f32], dim: usize, state: &[f32], sd: usize, split: &[u8], k: usize) -> anyhow::Result<ProbeResult> {
    let n = split.len();
    let unit: Vec<Vec<f32>> = (0..n)
        .map(|i| {
            let v = &feats[i * dim..(i + 1) * dim];
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            v.iter().map(|x| x / norm).collect()
        })
        .collect();
    let bank: Vec<usize> = (0..n).filter(|&i| split[i] != 2).collect();
    let test: Vec<usize> = (0..n).filter(|&i| split[i] == 2).collect();
    if bank.len() < k || test.is_empty() {
        anyhow::bail!("knn probe: {} bank frames, {} test frames (k = {k})", bank.len(), test.len());
    }
    let mut pred = DMatrix::<f64>::zeros(test.len(), sd);
    let mut ys = DMatrix::<f64>::zeros(test.len(), sd);
    for (r, &i) in test.iter().enumerate() {
        let mut sims: Vec<(f32, usize)> =
            bank.iter().map(|&j| (unit[i].iter().zip(&unit[j]).map(|(a, b)| a * b).sum::<f32>(), j)).collect();
        sims.select_nth_unstable_by(k - 1, |a, b| b.0.total_cmp(&a.0));
        for &(_, j) in &sims[..k] {
            for c in 0..sd {
                pred[(r, c)] += f64::from(state[j * sd + c]) / k as f64;
            }
        }
        for c in 0..sd {
            ys[(r, c)] = f64::from(state[i * sd + c]);
        }
    }
    let per = r2(&pred, &ys);
    Ok(ProbeResult {
        r2: per.iter().sum::<f64>() / sd as f64,
        r2_per_dim: per,
        lambda: 0.0,
        train_frames: bank.len(),
        test_frames: test.len(),
    })
}

/// The split of every frame: 0 train, 1 validation, 2 test (by episode index).
pub fn episode_split(ds: &LeRobotDataset) -> Vec<u8> {
    let mut s = vec![0u8; ds.num_frames()];
    for e in &ds.episodes {
        let which = match e.episode_index % 5 {
            4 => 2,
            3 => 1,
            _ => 0,
        };
        for slot in s.iter_mut().take(e.to).skip(e.from) {
            *slot = which;
        }
    }
    s
}

/// The probes of one encoder: `ridge_1x1`, `ridge_2x2` and `knn5` (cosine on the mean token).
#[derive(Debug, Clone, Serialize)]
pub struct ProbeSet {
    pub ridge_1x1: ProbeResult,
    pub ridge_2x2: ProbeResult,
    pub knn5: ProbeResult,
}

/// Every probe of `encoder` on view `view` of `frames` against `state_feature`.
pub fn probe_set(
    encoder: &VJepaEncoder,
    frames: &ClipFrames,
    ds: &LeRobotDataset,
    view: usize,
    state_feature: &str,
) -> anyhow::Result<ProbeSet> {
    let (sd, state) = ds.column(state_feature).with_context(|| format!("probe: no feature '{state_feature}'"))?;
    let split = episode_split(ds);
    let (d1, f1) = frame_features(encoder, frames, view, 1, 64)?;
    let (d2, f2) = frame_features(encoder, frames, view, 2, 64)?;
    Ok(ProbeSet {
        ridge_1x1: ridge_probe(&f1, d1, state, sd, &split)?,
        ridge_2x2: ridge_probe(&f2, d2, state, sd, &split)?,
        knn5: knn_probe(&f1, d1, state, sd, &split, 5)?,
    })
}

/// Probe `encoder` on view `view` of `frames` against `state_feature`.
pub fn state_probe(
    encoder: &VJepaEncoder,
    frames: &ClipFrames,
    ds: &LeRobotDataset,
    view: usize,
    cells: usize,
    state_feature: &str,
) -> anyhow::Result<ProbeResult> {
    let (sd, state) = ds.column(state_feature).with_context(|| format!("probe: no feature '{state_feature}'"))?;
    let (dim, feats) = frame_features(encoder, frames, view, cells, 64)?;
    ridge_probe(&feats, dim, state, sd, &episode_split(ds))
}
