//! PNG of the loss curve (log-scale loss over steps) with plotters' bitmap backend.
//! No font backend is compiled in, so the axes carry no text: the numbers
//! are in `metrics.jsonl` beside the image.

use anyhow::Context;
use plotters::prelude::*;
use std::path::Path;

pub fn loss_curve(path: &Path, pts: &[(f64, f64)]) -> anyhow::Result<()> {
    let pts: Vec<(f64, f64)> = pts.iter().copied().filter(|(_, l)| l.is_finite() && *l > 0.0).collect();
    if pts.len() < 2 {
        return Ok(());
    }
    let (x0, x1) = (pts[0].0, pts[pts.len() - 1].0.max(pts[0].0 + 1.0));
    let lo = pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min) * 0.9;
    let hi = pts.iter().map(|p| p.1).fold(0.0, f64::max) * 1.1;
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
    chart.draw_series(LineSeries::new(pts.iter().copied(), &BLUE)).map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e)).with_context(|| "writing the loss plot")?;
    Ok(())
}
