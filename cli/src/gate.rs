//! `unimpa gate stats`: the trigger gate's evidence over a dataset, to
//! choose thresholds from the data and report how often the gate fires.
//! The latent score uses the true future features F_{t+Delta} from the
//! V-JEPA cache as F_hat (the target the latent head is trained toward).

use anyhow::Context;
use std::path::Path;
use unimpa_model::trigger::{chunk_motion, decide, latent_score, quantile, ActionSpace, GateVariant, Thresholds};

pub struct StatsArgs<'a> {
    pub data: &'a Path,
    pub view: &'a str,
    pub chunk: usize,
    pub horizon: usize,
    pub th: Thresholds,
    pub json: Option<&'a Path>,
    /// Writes `gate-<task>-ep<i>.png` (one trajectory per task) here.
    pub plot: Option<&'a Path>,
}

/// The gate's evidence along one trajectory (paper Fig. gate).
struct Trace {
    episode: usize,
    task: String,
    /// r_lat / eta_lat, max|dp| / eta_p, max|dg| / eta_g, m_t per frame.
    lat: Vec<f32>,
    pos: Vec<f32>,
    grip: Vec<f32>,
    m: Vec<bool>,
}

pub fn stats(a: &StatsArgs) -> anyhow::Result<()> {
    let ds = unimpa_datasets::LeRobotDataset::open(a.data)?;
    let cache = vjepa_encoder::cache::FeatureCache::open_for(a.data, None)?;
    let vi = cache
        .meta
        .views
        .iter()
        .position(|v| v == a.view)
        .with_context(|| format!("--view {}: not in the feature cache ({:?})", a.view, cache.meta.views))?;
    let (d, actions) = ds.column("action").context("the dataset has no 'action' feature")?;
    let space = match d {
        4 => ActionSpace::metaworld(),
        7 => ActionSpace::libero(),
        14 => ActionSpace::bimanual_joints(),
        other => anyhow::bail!("action dim {other}: no built-in action space (4 = Meta-World, 7 = LIBERO, 14 = bimanual joints)"),
    };
    let (mut rl, mut dp, mut dr, mut dg) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut fired = [0usize; 4]; // latent, action, either, frames
    let mut per_term = [0usize; 3];
    let mut traces: Vec<Trace> = Vec::new();
    for e in &ds.episodes {
        let task = e.tasks.first().cloned().unwrap_or_default();
        let keep = a.plot.is_some() && !traces.iter().any(|tr| tr.task == task);
        let mut tr = Trace { episode: e.episode_index, task, lat: vec![], pos: vec![], grip: vec![], m: vec![] };
        for t in e.from..e.to {
            let fut = (t + a.horizon).min(e.to - 1);
            let (f, fh) = (cache.view(t, vi).context("cache frame")?, cache.view(fut, vi).context("cache frame")?);
            let r = latent_score(fh, f, 1e-6);
            // a_{t-1}; at the episode start a_t itself (no change before the first action).
            let p0 = if t == e.from { t } else { t - 1 };
            let prev = &actions[p0 * d..(p0 + 1) * d];
            let end = (t + a.chunk).min(e.to);
            let m = chunk_motion(&space, prev, &actions[t * d..end * d], d).map_err(anyhow::Error::msg)?;
            rl.push(r);
            dp.push(m.max_dp);
            dr.push(m.max_dr);
            dg.push(m.max_dg);
            let dec = decide(GateVariant::LatentAction, &a.th, r, &m, 0.0);
            let lat = r > a.th.eta_lat;
            fired[0] += usize::from(lat);
            fired[1] += usize::from(dec.action_fired());
            fired[2] += usize::from(dec.m);
            fired[3] += 1;
            per_term[0] += usize::from(dec.b_p);
            per_term[1] += usize::from(dec.b_r);
            per_term[2] += usize::from(dec.b_g);
            if keep {
                tr.lat.push(r / a.th.eta_lat.max(1e-9));
                tr.pos.push(m.max_dp / a.th.eta_p.max(1e-9));
                tr.grip.push(m.max_dg / a.th.eta_g.max(1e-9));
                tr.m.push(dec.m);
            }
        }
        if keep {
            traces.push(tr);
        }
    }
    if let Some(dir) = a.plot {
        std::fs::create_dir_all(dir).with_context(|| dir.display().to_string())?;
        for tr in &traces {
            let slug: String = tr.task.chars().map(|c| if c.is_ascii_alphanumeric() { c } else { '-' }).take(40).collect();
            let path = dir.join(format!("gate-{slug}-ep{}.png", tr.episode));
            plot_trace(&path, tr)?;
            println!(
                "wrote {} ({} of {} frames gated; blue r_lat, red translation, green gripper, each / threshold; shaded m_t = 1)",
                path.display(),
                tr.m.iter().filter(|m| **m).count(),
                tr.m.len()
            );
        }
    }
    let n = fired[3].max(1) as f64;
    println!(
        "trigger gate evidence over {} frames of {} ({} episodes), view {}, K = {}, Delta = {}",
        fired[3],
        a.data.display(),
        ds.episodes.len(),
        a.view,
        a.chunk,
        a.horizon
    );
    println!("  {:<22} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7}", "quantity", "q10", "q25", "q50", "q75", "q90", "q99");
    let mut q = serde_json::Map::new();
    for (name, v) in
        [("r_lat (true future)", &rl), ("max |dp| over chunk", &dp), ("max |dr| over chunk", &dr), ("max |dg| over chunk", &dg)]
    {
        let qs: Vec<f32> = [0.1, 0.25, 0.5, 0.75, 0.9, 0.99].iter().map(|&p| quantile(v, p)).collect();
        println!("  {name:<22} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3}", qs[0], qs[1], qs[2], qs[3], qs[4], qs[5]);
        q.insert(name.into(), serde_json::json!(qs));
    }
    println!(
        "  thresholds eta_lat {} eta_p {} eta_r {} eta_g {}: fires on {:.1}% of frames (latent {:.1}%, action {:.1}%: translation {:.1}%, rotation {:.1}%, gripper {:.1}%)",
        a.th.eta_lat,
        a.th.eta_p,
        a.th.eta_r,
        a.th.eta_g,
        100.0 * fired[2] as f64 / n,
        100.0 * fired[0] as f64 / n,
        100.0 * fired[1] as f64 / n,
        100.0 * per_term[0] as f64 / n,
        100.0 * per_term[1] as f64 / n,
        100.0 * per_term[2] as f64 / n
    );
    if let Some(p) = a.json {
        let j = serde_json::json!({
            "data": a.data, "view": a.view, "chunk": a.chunk, "horizon": a.horizon, "thresholds": a.th,
            "frames": fired[3], "quantiles": q,
            "fire_rate": fired[2] as f64 / n, "latent_rate": fired[0] as f64 / n, "action_rate": fired[1] as f64 / n,
            "translation_rate": per_term[0] as f64 / n, "rotation_rate": per_term[1] as f64 / n, "gripper_rate": per_term[2] as f64 / n,
        });
        std::fs::write(p, serde_json::to_string_pretty(&j)?).with_context(|| p.display().to_string())?;
    }
    Ok(())
}

/// Evidence along one trajectory (x: frame t), each divided by its threshold
/// so the black line at 1 is the firing line: r_lat / eta_lat (blue),
/// max|dp| / eta_p (red), max|dg| / eta_g (green); frames where the gate
/// fires (m_t = 1) are shaded orange. Values above 6 are cut at the top.
fn plot_trace(path: &Path, tr: &Trace) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("plotting {}: {e}", path.display());
    let root = BitMapBackend::new(path, (900, 360)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let n = tr.m.len().max(2);
    let top = tr.lat.iter().chain(&tr.pos).chain(&tr.grip).copied().filter(|v| v.is_finite()).fold(1.5f32, f32::max).min(6.0);
    // The plotters build here has no font backend: no text, the legend is in the doc comment.
    let mut chart =
        ChartBuilder::on(&root).margin(12).build_cartesian_2d(0f32..n as f32, 0f32..top * 1.05).map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_label_formatter(&|_| String::new())
        .y_label_formatter(&|_| String::new())
        .draw()
        .map_err(|e| err(&e))?;
    chart
        .draw_series(
            tr.m.iter()
                .enumerate()
                .filter(|(_, m)| **m)
                .map(|(i, _)| Rectangle::new([(i as f32, 0.0), (i as f32 + 1.0, top * 1.05)], RGBColor(255, 225, 170).filled())),
        )
        .map_err(|e| err(&e))?;
    chart.draw_series(LineSeries::new([(0.0, 1.0), (n as f32, 1.0)], BLACK.stroke_width(1))).map_err(|e| err(&e))?;
    for (v, c) in [(&tr.lat, BLUE), (&tr.pos, RED), (&tr.grip, GREEN)] {
        chart
            .draw_series(LineSeries::new(v.iter().enumerate().map(|(i, y)| (i as f32 + 0.5, y.min(top))), c.stroke_width(2)))
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
