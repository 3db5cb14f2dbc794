//! Per-feature statistics as LeRobot stores them (`min, max, mean, std, count,
//! q01, q10, q50, q90, q99`), their computation and aggregation.

use serde::{Deserialize, Serialize};

pub const QUANTILES: [(&str, f64); 5] = [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)];
pub const STAT_NAMES: [&str; 10] = ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"];

/// Statistics of one feature, one value per dimension (per channel for images).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    pub count: Vec<f64>,
    #[serde(default)]
    pub q01: Vec<f64>,
    #[serde(default)]
    pub q10: Vec<f64>,
    #[serde(default)]
    pub q50: Vec<f64>,
    #[serde(default)]
    pub q90: Vec<f64>,
    #[serde(default)]
    pub q99: Vec<f64>,
}

impl FeatureStats {
    pub fn get(&self, name: &str) -> &[f64] {
        match name {
            "min" => &self.min,
            "max" => &self.max,
            "mean" => &self.mean,
            "std" => &self.std,
            "count" => &self.count,
            "q01" => &self.q01,
            "q10" => &self.q10,
            "q50" => &self.q50,
            "q90" => &self.q90,
            "q99" => &self.q99,
            _ => &[],
        }
    }
    pub fn get_mut(&mut self, name: &str) -> Option<&mut Vec<f64>> {
        Some(match name {
            "min" => &mut self.min,
            "max" => &mut self.max,
            "mean" => &mut self.mean,
            "std" => &mut self.std,
            "count" => &mut self.count,
            "q01" => &mut self.q01,
            "q10" => &mut self.q10,
            "q50" => &mut self.q50,
            "q90" => &mut self.q90,
            "q99" => &mut self.q99,
            _ => return None,
        })
    }

    /// Exact statistics of `rows` samples of width `dim` (row-major).
    pub fn compute(values: &[f32], dim: usize) -> Self {
        let n = values.len().checked_div(dim).unwrap_or(0);
        let mut s = FeatureStats { count: vec![n as f64], ..Default::default() };
        let mut col: Vec<f64> = Vec::with_capacity(n);
        for d in 0..dim {
            col.clear();
            col.extend((0..n).map(|i| values[i * dim + d] as f64));
            let mean = col.iter().sum::<f64>() / n.max(1) as f64;
            let var = col.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n.max(1) as f64;
            col.sort_by(|a, b| a.total_cmp(b));
            s.min.push(col.first().copied().unwrap_or(0.0));
            s.max.push(col.last().copied().unwrap_or(0.0));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for (name, q) in QUANTILES {
                let v = quantile_sorted(&col, q);
                if let Some(x) = s.get_mut(name) {
                    x.push(v);
                }
            }
        }
        s
    }

    /// Aggregates per-episode stats: exact for count/mean/std/min/max (pooled
    /// variance); quantiles as the count-weighted mean of episode quantiles,
    /// as LeRobot does.
    pub fn aggregate(parts: &[FeatureStats]) -> Self {
        let parts: Vec<&FeatureStats> = parts.iter().filter(|p| p.count.first().copied().unwrap_or(0.0) > 0.0).collect();
        let Some(first) = parts.first() else {
            return Self::default();
        };
        let dim = first.mean.len();
        let total: f64 = parts.iter().map(|p| p.count[0]).sum();
        let mut s = FeatureStats { count: vec![total], ..Default::default() };
        for d in 0..dim {
            let mean = parts.iter().map(|p| p.mean[d] * p.count[0]).sum::<f64>() / total;
            let var = parts.iter().map(|p| (p.std[d] * p.std[d] + (p.mean[d] - mean).powi(2)) * p.count[0]).sum::<f64>() / total;
            s.mean.push(mean);
            s.std.push(var.max(0.0).sqrt());
            s.min.push(parts.iter().map(|p| p.min[d]).fold(f64::INFINITY, f64::min));
            s.max.push(parts.iter().map(|p| p.max[d]).fold(f64::NEG_INFINITY, f64::max));
            for (name, _) in QUANTILES {
                if parts.iter().all(|p| p.get(name).len() > d) {
                    let v = parts.iter().map(|p| p.get(name)[d] * p.count[0]).sum::<f64>() / total;
                    if let Some(x) = s.get_mut(name) {
                        x.push(v);
                    }
                }
            }
        }
        s
    }
}

/// Linear-interpolated quantile of sorted data (numpy's default).
pub fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return 0.0;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    let frac = pos - lo as f64;
    sorted[lo] * (1.0 - frac) + sorted[hi] * frac
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn compute_matches_hand_values() {
        // two dims: 0..=100 and constant 5
        let v: Vec<f32> = (0..=100).flat_map(|i| [i as f32, 5.0]).collect();
        let s = FeatureStats::compute(&v, 2);
        assert_eq!(s.count, vec![101.0]);
        assert_eq!(s.min, vec![0.0, 5.0]);
        assert_eq!(s.max, vec![100.0, 5.0]);
        assert!((s.mean[0] - 50.0).abs() < 1e-12);
        assert!((s.q01[0] - 1.0).abs() < 1e-12 && (s.q99[0] - 99.0).abs() < 1e-12);
        assert!((s.std[0] - (850.0f64).sqrt()).abs() < 1e-9);
        assert_eq!(s.std[1], 0.0);
    }

    #[test]
    fn aggregate_equals_exact_for_moments() {
        let a: Vec<f32> = (0..50).map(|i| i as f32).collect();
        let b: Vec<f32> = (50..80).map(|i| (i * 2) as f32).collect();
        let all: Vec<f32> = a.iter().chain(&b).copied().collect();
        let agg = FeatureStats::aggregate(&[FeatureStats::compute(&a, 1), FeatureStats::compute(&b, 1)]);
        let exact = FeatureStats::compute(&all, 1);
        assert_eq!(agg.count, exact.count);
        assert!((agg.mean[0] - exact.mean[0]).abs() < 1e-9);
        assert!((agg.std[0] - exact.std[0]).abs() < 1e-9);
        assert_eq!((agg.min[0], agg.max[0]), (exact.min[0], exact.max[0]));
    }
}
