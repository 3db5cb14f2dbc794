//! Normalisation from dataset statistics, as openpi does for pi0.5:
//! z-score (`mean_std`) or quantile (`quantile`: q01..q99 -> [-1, 1]).

use crate::stats::FeatureStats;
use crate::DatasetError;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    MeanStd,
    Quantile,
    Identity,
}

impl NormMode {
    /// The config spelling (`data.norm`): `mean_std`, `quantile` or `identity`.
    pub fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "mean_std" => Self::MeanStd,
            "quantile" => Self::Quantile,
            "identity" => Self::Identity,
            _ => return None,
        })
    }
}

const EPS: f32 = 1e-6;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Normalizer {
    pub mode: NormMode,
    /// Per dimension: the value mapped to 0 (mean) or -1 (q01).
    pub lo: Vec<f32>,
    /// Per dimension: std, or q99 - q01.
    pub scale: Vec<f32>,
}

impl Normalizer {
    pub fn from_stats(feature: &str, s: &FeatureStats, mode: NormMode) -> Result<Self, DatasetError> {
        let need = |v: &[f64], name: &str| -> Result<Vec<f32>, DatasetError> {
            if v.is_empty() {
                Err(DatasetError::Frame(format!("stats of '{feature}' have no '{name}' (needed for {mode:?} normalisation)")))
            } else {
                Ok(v.iter().map(|&x| x as f32).collect())
            }
        };
        Ok(match mode {
            NormMode::MeanStd => Self { mode, lo: need(&s.mean, "mean")?, scale: need(&s.std, "std")? },
            NormMode::Quantile => {
                let q01 = need(&s.q01, "q01")?;
                let q99 = need(&s.q99, "q99")?;
                Self { mode, scale: q01.iter().zip(&q99).map(|(a, b)| b - a).collect(), lo: q01 }
            }
            NormMode::Identity => {
                let n = s.mean.len();
                Self { mode, lo: vec![0.0; n], scale: vec![1.0; n] }
            }
        })
    }

    pub fn dim(&self) -> usize {
        self.lo.len()
    }

    /// Normalises rows of width `dim()` in place.
    pub fn normalize(&self, x: &mut [f32]) {
        let d = self.dim();
        for row in x.chunks_exact_mut(d) {
            for ((v, lo), s) in row.iter_mut().zip(&self.lo).zip(&self.scale) {
                *v = match self.mode {
                    NormMode::MeanStd => (*v - lo) / (s + EPS),
                    NormMode::Quantile => (*v - lo) / (s + EPS) * 2.0 - 1.0,
                    NormMode::Identity => *v,
                };
            }
        }
    }

    /// Inverse of [`normalize`](Self::normalize).
    pub fn unnormalize(&self, x: &mut [f32]) {
        let d = self.dim();
        for row in x.chunks_exact_mut(d) {
            for ((v, lo), s) in row.iter_mut().zip(&self.lo).zip(&self.scale) {
                *v = match self.mode {
                    NormMode::MeanStd => *v * (s + EPS) + lo,
                    NormMode::Quantile => (*v + 1.0) / 2.0 * (s + EPS) + lo,
                    NormMode::Identity => *v,
                };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantile_maps_q01_q99_to_unit_range_and_inverts() {
        let v: Vec<f32> = (0..=100).map(|i| i as f32).collect();
        let s = FeatureStats::compute(&v, 1);
        let n = Normalizer::from_stats("a", &s, NormMode::Quantile).unwrap();
        let mut x = vec![1.0, 99.0, 50.0];
        n.normalize(&mut x);
        assert!((x[0] + 1.0).abs() < 1e-5 && (x[1] - 1.0).abs() < 1e-5 && x[2].abs() < 1e-5, "{x:?}");
        n.unnormalize(&mut x);
        assert!((x[0] - 1.0).abs() < 1e-4 && (x[1] - 99.0).abs() < 1e-4);
        let m = Normalizer::from_stats("a", &s, NormMode::MeanStd).unwrap();
        let mut y = vec![50.0];
        m.normalize(&mut y);
        assert!(y[0].abs() < 1e-6);
        let empty = FeatureStats::default();
        assert!(Normalizer::from_stats("state", &empty, NormMode::Quantile)
            .unwrap_err()
            .to_string()
            .contains("'state' have no 'q01'"));
    }
}
