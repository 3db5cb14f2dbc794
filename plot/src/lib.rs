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

/// One bar per entry `(name, mean, std)` on [0, 1], with a +-std whisker, in the
/// given order (this build of plotters draws no text: the caller's table names
/// the bars left to right). Returns the number of bars drawn.
pub fn bars(path: &Path, _title: &str, bars: &[(String, f64, f64)]) -> anyhow::Result<usize> {
    let ok: Vec<(usize, f64, f64)> = bars
        .iter()
        .enumerate()
        .filter(|(_, b)| b.1.is_finite() && b.2.is_finite())
        .map(|(i, b)| (i, b.1.clamp(0.0, 1.0), b.2.max(0.0)))
        .collect();
    if ok.is_empty() {
        return Ok(0);
    }
    let n = bars.len() as f64;
    let root = BitMapBackend::new(path, (160 + 120 * bars.len() as u32, 480)).into_drawing_area();
    let err = |e: &dyn std::fmt::Display| anyhow::anyhow!("plotting {}: {e}", path.display());
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root).margin(20).build_cartesian_2d(0f64..n, 0f64..1.0).map_err(|e| err(&e))?;
    chart
        .configure_mesh()
        .disable_mesh()
        .x_label_formatter(&|_| String::new())
        .y_label_formatter(&|_| String::new())
        .draw()
        .map_err(|e| err(&e))?;
    let palette =
        [RGBColor(31, 119, 180), RGBColor(255, 127, 14), RGBColor(44, 160, 44), RGBColor(214, 39, 40), RGBColor(148, 103, 189)];
    for &(i, m, s) in &ok {
        let x = i as f64;
        let c = palette[i % palette.len()];
        chart.draw_series(std::iter::once(Rectangle::new([(x + 0.15, 0.0), (x + 0.85, m)], c.filled()))).map_err(|e| err(&e))?;
        let (lo, hi) = ((m - s).max(0.0), (m + s).min(1.0));
        chart
            .draw_series(std::iter::once(PathElement::new(vec![(x + 0.5, lo), (x + 0.5, hi)], BLACK.stroke_width(2))))
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e)).with_context(|| "writing the plot")?;
    Ok(ok.len())
}

#[cfg(test)]
mod bar_tests {
    #[test]
    fn bars_draw_one_filled_bar_per_finite_entry() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.png");
        let n = super::bars(&p, "t", &[("a".into(), 0.5, 0.1), ("b".into(), f64::NAN, 0.0), ("c".into(), 1.0, 0.0)]).unwrap();
        assert_eq!(n, 2);
        let (w, h, rgb) = unimpa_msg::image::decode_png(&std::fs::read(&p).unwrap()).unwrap();
        assert_eq!((w, h), (160 + 120 * 3, 480));
        // Bar 0 is blue at half height, slot 1 (NaN) is empty, bar 2 is green to the top.
        let px = |x: usize, y: usize| &rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
        let plot_x = |slot: f64| 20.0 + (w as f64 - 40.0) * (slot + 0.3) / 3.0;
        let y_at = |frac: f64| (20.0 + (h as f64 - 40.0) * (1.0 - frac)) as usize;
        assert_eq!(px(plot_x(0.0) as usize, y_at(0.25)), &[31, 119, 180]);
        assert_eq!(px(plot_x(0.0) as usize, y_at(0.75)), &[255, 255, 255]);
        assert_eq!(px(plot_x(1.0) as usize, y_at(0.25)), &[255, 255, 255]);
        assert_eq!(px(plot_x(2.0) as usize, y_at(0.9)), &[44, 160, 44]);
    }
}
