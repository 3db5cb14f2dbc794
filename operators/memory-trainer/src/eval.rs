//! Stage-1 evaluation on held-out episodes: cross-modal alignment of the
//! values (top-1 retrieval of the aligned pair, similarity against temporal
//! offset — paper Fig. memory_alignment_vis), and retrieval from a bank of
//! the training episodes (decoded retrieved values against the true future,
//! the proposer's prototype and nearest-neighbour copy against the true
//! chunk — Fig. action_prototype_vis), with PNG figures.

use crate::{encode_episode, LoadedMemory, MemoryData};
use anyhow::Context;
use candle_core::{Device, Tensor};
use plotters::prelude::*;
use serde::Serialize;
use std::path::Path;
use unimpa_model::bank::{Bank, Direction, Entry};
use unimpa_model::memory::Target;
use unimpa_model::retrieval::Mode;

/// Mean-pooled, l2-normalised value (Eq. value_pair_pooling).
fn pooled(v: &[f32], tokens: usize, dm: usize) -> Vec<f32> {
    let mut out = vec![0f32; dm];
    for tok in v.chunks_exact(dm).take(tokens) {
        for (o, x) in out.iter_mut().zip(tok) {
            *o += x;
        }
    }
    let n = out.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    out.iter_mut().for_each(|x| *x /= n);
    out
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Pooled values of one episode: per view `[T][d_m]`, and the action side.
pub struct EpisodeCodes {
    pub ep: usize,
    pub zv: Vec<Vec<Vec<f32>>>,
    pub za: Vec<Vec<f32>>,
    pub entries: Vec<Entry>,
}

pub fn episode_codes(mem: &LoadedMemory, data: &MemoryData, ep: usize) -> anyhow::Result<EpisodeCodes> {
    let c = &mem.cfg;
    let entries = encode_episode(mem, data, ep, true)?;
    let nuv = c.visual_tokens() * c.d_m;
    let zv = (0..c.views)
        .map(|v| entries.iter().map(|e| pooled(&e.values_v[v * nuv..(v + 1) * nuv], c.visual_tokens(), c.d_m)).collect())
        .collect();
    let za = entries.iter().map(|e| pooled(&e.value_a, c.history, c.d_m)).collect();
    Ok(EpisodeCodes { ep, zv, za, entries })
}

#[derive(Debug, Clone, Serialize)]
pub struct AlignmentReport {
    /// Entries in the pool (every frame of the held-out episodes).
    pub entries: usize,
    /// 1 / entries.
    pub chance: f64,
    /// Per view: fraction of visual values whose most similar action value
    /// (over the whole pool) is their own aligned one, and the reverse.
    pub top1_v2a: Vec<f64>,
    pub top1_a2v: Vec<f64>,
    /// The same within each episode only (chance: mean 1 / episode length).
    pub top1_v2a_within_episode: Vec<f64>,
    pub chance_within_episode: f64,
    /// Mean cos(u~_v(t), u~_a(t + offset)) over views, episodes and t.
    pub offset_similarity: Vec<(i32, f64)>,
}

pub fn alignment(codes: &[EpisodeCodes]) -> AlignmentReport {
    let views = codes.first().map_or(0, |c| c.zv.len());
    let all_a: Vec<&Vec<f32>> = codes.iter().flat_map(|c| c.za.iter()).collect();
    let n = all_a.len();
    let argmax = |q: &[f32], pool: &[&Vec<f32>]| -> usize {
        let mut best = (0, f32::NEG_INFINITY);
        for (j, p) in pool.iter().enumerate() {
            let s = dot(q, p);
            if s > best.1 {
                best = (j, s);
            }
        }
        best.0
    };
    let (mut v2a, mut a2v, mut within) = (vec![0f64; views], vec![0f64; views], vec![0f64; views]);
    for v in 0..views {
        let all_v: Vec<&Vec<f32>> = codes.iter().flat_map(|c| c.zv[v].iter()).collect();
        for i in 0..n {
            v2a[v] += f64::from(u8::from(argmax(all_v[i], &all_a) == i));
            a2v[v] += f64::from(u8::from(argmax(all_a[i], &all_v) == i));
        }
        for c in codes {
            let pool: Vec<&Vec<f32>> = c.za.iter().collect();
            for (t, q) in c.zv[v].iter().enumerate() {
                within[v] += f64::from(u8::from(argmax(q, &pool) == t));
            }
        }
        v2a[v] /= n.max(1) as f64;
        a2v[v] /= n.max(1) as f64;
        within[v] /= n.max(1) as f64;
    }
    let chance_within = codes.iter().map(|c| 1.0 / c.za.len().max(1) as f64).sum::<f64>() / codes.len().max(1) as f64;
    let mut offsets = Vec::new();
    for off in -15i32..=15 {
        let (mut s, mut k) = (0f64, 0usize);
        for c in codes {
            let len = c.za.len() as i32;
            for v in 0..views {
                for t in 0..len {
                    let u = t + off;
                    if (0..len).contains(&u) {
                        s += f64::from(dot(&c.zv[v][t as usize], &c.za[u as usize]));
                        k += 1;
                    }
                }
            }
        }
        if k > 0 {
            offsets.push((off, s / k as f64));
        }
    }
    AlignmentReport {
        entries: n,
        chance: 1.0 / n.max(1) as f64,
        top1_v2a: v2a,
        top1_a2v: a2v,
        top1_v2a_within_episode: within,
        chance_within_episode: chance_within,
        offset_similarity: offsets,
    }
}

/// Mean L1 errors on held-out frames when the values come from a bank of
/// the training episodes (`ret_*`) or from the frame itself (`rec_*`);
/// actions in normalised units.
#[derive(Debug, Clone, Serialize)]
pub struct RetrievalReport {
    pub mode: String,
    pub frames: usize,
    pub rec_visual: f64,
    pub ret_visual: f64,
    pub rec_action: f64,
    pub ret_action: f64,
    /// The proposer's prototype P_a against A_t.
    pub prototype_action: f64,
    /// The nearest entry's stored chunk against A_t (the nn-copy variant).
    pub nn_copy_action: f64,
    /// Predicting the dataset mean (zeros in normalised units).
    pub mean_action: f64,
    /// Mean similarity of the query to the best bank key (action side).
    pub best_similarity: f64,
}

/// Per-frame series of one episode for the prototype figure: (target, prototype, nn copy) first actions.
pub type PrototypeSeries = Vec<(Vec<f32>, Vec<f32>, Vec<f32>)>;

fn l1(a: &Tensor, b: &Tensor) -> anyhow::Result<f64> {
    Ok(f64::from((a - b)?.abs()?.mean_all()?.to_scalar::<f32>()?))
}

pub fn retrieval(
    mem: &LoadedMemory,
    bank: &Bank,
    data: &MemoryData,
    codes: &[EpisodeCodes],
    mode: Mode,
) -> anyhow::Result<(RetrievalReport, Vec<PrototypeSeries>)> {
    let dev = Device::Cpu;
    let c = &mem.cfg;
    let enc = &mem.model.encoders;
    let (tv, dm, m) = (c.visual_tokens(), c.d_m, c.history);
    let mut sums = [0f64; 8];
    let mut frames = 0usize;
    let mut series = Vec::new();
    for code in codes {
        let (w, tg) = data.episode_window(code.ep, Target::Future, &dev)?;
        let t = code.entries.len();
        frames += t;
        let target_a = tg.actions.squeeze(0)?; // [T, K, D]
        for v in 0..c.views {
            let own: Vec<f32> = code.entries.iter().flat_map(|e| e.values_v[v * tv * dm..(v + 1) * tv * dm].to_vec()).collect();
            let mut ret = Vec::with_capacity(own.len());
            for e in &code.entries {
                let wts = bank.retrieve(Direction::Visual(v), &e.keys_v[v * dm..(v + 1) * dm], mode)?;
                ret.extend(bank.pool(Direction::Visual(v), &wts));
            }
            let target = tg.patches.squeeze(0)?.narrow(1, v, 1)?.squeeze(1)?; // [T, T_v, pd]
            let own = Tensor::from_vec(own, (t, tv, dm), &dev)?;
            let ret = Tensor::from_vec(ret, (t, tv, dm), &dev)?;
            sums[0] += l1(&enc.decode_visual(v, &own)?, &target)? * t as f64 / c.views as f64;
            sums[1] += l1(&enc.decode_visual(v, &ret)?, &target)? * t as f64 / c.views as f64;
        }
        let own: Vec<f32> = code.entries.iter().flat_map(|e| e.value_a.clone()).collect();
        let (mut ret, mut nn, mut best) = (Vec::new(), Vec::new(), 0f64);
        for e in &code.entries {
            let wts = bank.retrieve(Direction::Action, &e.key_a, mode)?;
            ret.extend(bank.pool(Direction::Action, &wts));
            let near = bank.retrieve(Direction::Action, &e.key_a, Mode::Nearest)?;
            let j = near.first().map(|x| x.0).context("empty retrieval")?;
            let mut chunk = bank.entries[j].chunk.clone();
            for row in chunk.chunks_exact_mut(c.action_dim) {
                data.norm.normalize(row);
            }
            nn.extend(chunk);
            best += f64::from(dot(&bank.entries[j].key_a, &e.key_a));
        }
        let own = Tensor::from_vec(own, (t, m, dm), &dev)?;
        let ret = Tensor::from_vec(ret, (t, m, dm), &dev)?;
        let nn = Tensor::from_vec(nn, (t, c.chunk, c.action_dim), &dev)?;
        let proto = mem.model.proposer.forward(&w.history.squeeze(0)?, &ret)?;
        sums[2] += l1(&enc.decode_action(&own)?, &target_a)? * t as f64;
        sums[3] += l1(&enc.decode_action(&ret)?, &target_a)? * t as f64;
        sums[4] += l1(&proto, &target_a)? * t as f64;
        sums[5] += l1(&nn, &target_a)? * t as f64;
        sums[6] += f64::from(target_a.abs()?.mean_all()?.to_scalar::<f32>()?) * t as f64;
        sums[7] += best;
        let first = |x: &Tensor| -> anyhow::Result<Vec<Vec<f32>>> { Ok(x.narrow(1, 0, 1)?.squeeze(1)?.to_vec2::<f32>()?) };
        let (ft, fp, fn_) = (first(&target_a)?, first(&proto)?, first(&nn)?);
        series.push(ft.into_iter().zip(fp).zip(fn_).map(|((a, b), c)| (a, b, c)).collect());
    }
    let f = frames.max(1) as f64;
    Ok((
        RetrievalReport {
            mode: format!("{mode:?}"),
            frames,
            rec_visual: sums[0] / f,
            ret_visual: sums[1] / f,
            rec_action: sums[2] / f,
            ret_action: sums[3] / f,
            prototype_action: sums[4] / f,
            nn_copy_action: sums[5] / f,
            mean_action: sums[6] / f,
            best_similarity: sums[7] / f,
        },
        series,
    ))
}

fn plot_err(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("plotting {}: {e}", path.display())
}

/// Similarity vs temporal offset, one line per run (blue, red, green, ...).
pub fn plot_offsets(path: &Path, runs: &[&AlignmentReport]) -> anyhow::Result<()> {
    let err = plot_err(path);
    let all: Vec<f64> = runs.iter().flat_map(|r| r.offset_similarity.iter().map(|x| x.1)).collect();
    let lo = all.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = all.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !(lo.is_finite() && hi.is_finite()) {
        return Ok(());
    }
    let pad = ((hi - lo) * 0.1).max(1e-3);
    let root = BitMapBackend::new(path, (640, 400)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart =
        ChartBuilder::on(&root).margin(20).build_cartesian_2d(-15f64..15f64, (lo - pad)..(hi + pad)).map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_label_formatter(&|_| String::new())
        .y_label_formatter(&|_| String::new())
        .draw()
        .map_err(|e| err(&e))?;
    let colours = [BLUE, RED, GREEN, MAGENTA];
    for (r, col) in runs.iter().zip(colours.iter().cycle()) {
        let pts: Vec<(f64, f64)> = r.offset_similarity.iter().map(|&(o, s)| (f64::from(o), s)).collect();
        chart.draw_series(LineSeries::new(pts.clone(), col.stroke_width(2))).map_err(|e| err(&e))?;
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, col.filled()))).map_err(|e| err(&e))?;
    }
    // The zero offset.
    chart.draw_series(LineSeries::new(vec![(0.0, lo - pad), (0.0, hi + pad)], BLACK)).map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// Top-2 principal components of rows `x` (`[T][d]`).
pub fn pca2(x: &[Vec<f32>]) -> Vec<(f64, f64)> {
    let (t, d) = (x.len(), x.first().map_or(0, Vec::len));
    if t < 2 || d < 2 {
        return x.iter().map(|_| (0.0, 0.0)).collect();
    }
    let mean: Vec<f64> = (0..d).map(|j| x.iter().map(|r| f64::from(r[j])).sum::<f64>() / t as f64).collect();
    let m = nalgebra::DMatrix::from_fn(t, d, |i, j| f64::from(x[i][j]) - mean[j]);
    let cov = m.transpose() * &m / (t as f64 - 1.0);
    let eig = nalgebra::SymmetricEigen::new(cov);
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let (c1, c2) = (eig.eigenvectors.column(order[0]), eig.eigenvectors.column(order[1]));
    (0..t).map(|i| (m.row(i).dot(&c1.transpose()), m.row(i).dot(&c2.transpose()))).collect()
}

/// PCA of the visual (left) and action (right) values of one trajectory;
/// colour runs from light (start) to dark (end) as in the paper's figure.
pub fn plot_values_pca(path: &Path, code: &EpisodeCodes) -> anyhow::Result<()> {
    let err = plot_err(path);
    let root = BitMapBackend::new(path, (900, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let panels = root.split_evenly((1, 2));
    for (panel, (pts, hue)) in panels.iter().zip([(pca2(&code.zv[0]), 0.6), (pca2(&code.za), 0.0)]) {
        let bound = |f: fn(&(f64, f64)) -> f64| {
            let v: Vec<f64> = pts.iter().map(f).collect();
            let (lo, hi) = (v.iter().copied().fold(f64::INFINITY, f64::min), v.iter().copied().fold(f64::NEG_INFINITY, f64::max));
            let pad = ((hi - lo) * 0.1).max(1e-6);
            (lo - pad)..(hi + pad)
        };
        let mut chart =
            ChartBuilder::on(panel).margin(15).build_cartesian_2d(bound(|p| p.0), bound(|p| p.1)).map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_label_formatter(&|_| String::new())
            .y_label_formatter(&|_| String::new())
            .draw()
            .map_err(|e| err(&e))?;
        chart.draw_series(LineSeries::new(pts.clone(), RGBColor(200, 200, 200))).map_err(|e| err(&e))?;
        let n = pts.len().max(2) as f64;
        chart
            .draw_series(pts.iter().enumerate().map(|(i, &p)| {
                let l = 0.85 - 0.6 * i as f64 / (n - 1.0);
                Circle::new(p, 4, HSLColor(hue, 0.8, l).filled())
            }))
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// Per action dimension, along one trajectory: the true next action (black),
/// the proposer's prototype (blue) and the nearest-neighbour copy (red).
pub fn plot_prototype(path: &Path, series: &PrototypeSeries) -> anyhow::Result<()> {
    let err = plot_err(path);
    let d = series.first().map_or(0, |s| s.0.len());
    if d == 0 {
        return Ok(());
    }
    let root = BitMapBackend::new(path, (300 * d as u32, 300)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let panels = root.split_evenly((1, d));
    for (j, panel) in panels.iter().enumerate() {
        let vals: Vec<f64> = series.iter().flat_map(|(a, b, c)| [a[j], b[j], c[j]]).map(f64::from).collect();
        let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = vals.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let pad = ((hi - lo) * 0.1).max(1e-3);
        let mut chart = ChartBuilder::on(panel)
            .margin(10)
            .build_cartesian_2d(0f64..series.len() as f64, (lo - pad)..(hi + pad))
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_label_formatter(&|_| String::new())
            .y_label_formatter(&|_| String::new())
            .draw()
            .map_err(|e| err(&e))?;
        for (which, col) in [(0usize, BLACK), (1, BLUE), (2, RED)] {
            let pts = series.iter().enumerate().map(|(t, s)| {
                let v = match which {
                    0 => s.0[j],
                    1 => s.1[j],
                    _ => s.2[j],
                };
                (t as f64, f64::from(v))
            });
            chart.draw_series(LineSeries::new(pts, col.stroke_width(2))).map_err(|e| err(&e))?;
        }
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
