//! PNGs of training curves (log-scale loss over steps) with plotters' bitmap backend.
//! No font backend is compiled in, so the axes carry no text: the numbers
//! are in `metrics.jsonl` beside the image.

use anyhow::Context;
use plotters::prelude::*;
pub use plotters::style::{RGBColor, BLUE, GREEN, RED};
use std::path::Path;

pub fn loss_curve(path: &Path, pts: &[(f64, f64)]) -> anyhow::Result<()> {
    curves(path, &[(pts.to_vec(), BLUE)])
}

/// Several series on one log-scale chart (e.g. stage 2's L_act blue, L_lat
/// red, L_pix green); non-positive values are left out.
pub fn curves(path: &Path, series: &[(Vec<(f64, f64)>, RGBColor)]) -> anyhow::Result<()> {
    let series: Vec<(Vec<(f64, f64)>, RGBColor)> = series
        .iter()
        .map(|(p, c)| (p.iter().copied().filter(|(_, l)| l.is_finite() && *l > 0.0).collect::<Vec<_>>(), *c))
        .filter(|(p, _)| p.len() >= 2)
        .collect();
    let all: Vec<(f64, f64)> = series.iter().flat_map(|(p, _)| p.iter().copied()).collect();
    if all.is_empty() {
        return Ok(());
    }
    let x0 = all.iter().map(|p| p.0).fold(f64::INFINITY, f64::min);
    let x1 = all.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max).max(x0 + 1.0);
    let lo = all.iter().map(|p| p.1).fold(f64::INFINITY, f64::min) * 0.9;
    let hi = all.iter().map(|p| p.1).fold(0.0, f64::max) * 1.1;
    let root = BitMapBackend::new(path, (800, 480)).into_drawing_area();
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("plotting {}: {e}", path.display());
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root).margin(20).build_cartesian_2d(x0..x1, (lo..hi).log_scale()).map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_labels(10)
        .y_labels(10)
        .x_label_formatter(&|_| String::new())
        .y_label_formatter(&|_| String::new())
        .draw()
        .map_err(|e| err(&e))?;
    for (pts, c) in &series {
        chart.draw_series(LineSeries::new(pts.iter().copied(), c)).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e)).with_context(|| "writing the plot")?;
    Ok(())
}

/// Series on a linear chart with a fixed y range (e.g. success rates in [0, 1]).
pub fn lines(path: &Path, series: &[(Vec<(f64, f64)>, RGBColor)], y: (f64, f64)) -> anyhow::Result<()> {
    let all: Vec<(f64, f64)> =
        series.iter().flat_map(|(p, _)| p.iter().copied()).filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
    if all.is_empty() {
        return Ok(());
    }
    let x1 = all.iter().map(|p| p.0).fold(1.0, f64::max);
    let root = BitMapBackend::new(path, (800, 480)).into_drawing_area();
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("plotting {}: {e}", path.display());
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root).margin(20).build_cartesian_2d(0f64..x1 * 1.02, y.0..y.1).map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .x_labels(12)
        .y_labels(10)
        .x_label_formatter(&|_| String::new())
        .y_label_formatter(&|_| String::new())
        .draw()
        .map_err(|e| err(&e))?;
    for (pts, c) in series {
        chart.draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2))).map_err(|e| err(&e))?;
        chart.draw_series(pts.iter().map(|p| Circle::new(*p, 5, c.filled()))).map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e)).with_context(|| "writing the plot")?;
    Ok(())
}
