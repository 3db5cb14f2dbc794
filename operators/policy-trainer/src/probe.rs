//! The privileged head (`data.privileged`) on frames it was not trained on.
//!
//! The head is trained on the demonstrations' simulator state (say the object's and
//! the goal's positions); its training-batch error says nothing about generalisation,
//! since 100 demonstrations per task hold only 100 goal positions. [`probe`] runs a
//! run's vision tower and head on every `every`-th frame of another dataset recorded
//! with the same feature (a held-out seed) and reports, per task and value, the RMSE in
//! the feature's units (metres for Meta-World positions), the RMSE of always predicting
//! the training mean (what a head that learned nothing scores), and for each
//! consecutive triple of values (a 3-D position) the mean Euclidean error.

use crate::PrivilegedData;
use anyhow::{bail, Context};
use candle_core::{Device, Tensor};
use std::collections::BTreeMap;
use unimpa_datasets::LeRobotDataset;
use unimpa_model::preprocess::rgb8_to_pixels;
use unimpa_model::run::LoadedRun;
use unimpa_model::tokenizer::WordHashTokenizer;
use unimpa_model::Observation;

/// Errors of one group of frames (a task, or all).
#[derive(Debug, Default, Clone, serde::Serialize)]
pub struct ProbeErrors {
    pub frames: usize,
    /// Per value: RMSE of the head.
    pub rmse: Vec<f64>,
    /// Per value: RMSE of the training mean as the prediction.
    pub rmse_train_mean: Vec<f64>,
    /// Per consecutive triple of values: the mean Euclidean error.
    pub position_error: Vec<f64>,
}

#[derive(Default)]
struct Acc {
    frames: usize,
    sq: Vec<f64>,
    sq_mean: Vec<f64>,
    dist: Vec<f64>,
}

impl Acc {
    fn add(&mut self, pred: &[f32], truth: &[f32], mean: &[f32]) {
        let p = truth.len();
        if self.sq.is_empty() {
            (self.sq, self.sq_mean, self.dist) = (vec![0.0; p], vec![0.0; p], vec![0.0; p / 3]);
        }
        self.frames += 1;
        for i in 0..p {
            self.sq[i] += f64::from(pred[i] - truth[i]).powi(2);
            self.sq_mean[i] += f64::from(mean[i] - truth[i]).powi(2);
        }
        for (j, d) in self.dist.iter_mut().enumerate() {
            *d += (0..3).map(|k| f64::from(pred[3 * j + k] - truth[3 * j + k]).powi(2)).sum::<f64>().sqrt();
        }
    }

    fn finish(&self) -> ProbeErrors {
        let n = self.frames.max(1) as f64;
        let rms = |v: &[f64]| v.iter().map(|s| (s / n).sqrt()).collect();
        ProbeErrors {
            frames: self.frames,
            rmse: rms(&self.sq),
            rmse_train_mean: rms(&self.sq_mean),
            position_error: self.dist.iter().map(|d| d / n).collect(),
        }
    }
}

#[derive(Debug, Clone, serde::Serialize)]
pub struct ProbeReport {
    pub step: usize,
    pub feature: String,
    pub dims: Vec<usize>,
    pub every: usize,
    pub all: ProbeErrors,
    /// By task instruction.
    pub tasks: BTreeMap<String, ProbeErrors>,
}

/// Probes `run`'s privileged head on every `every`-th frame of `ds`, `batch` frames per forward.
pub fn probe(run: &LoadedRun, ds: &LeRobotDataset, every: usize, batch: usize) -> anyhow::Result<ProbeReport> {
    if every == 0 || batch == 0 {
        bail!("probe: 'every' and 'batch' must be at least 1");
    }
    let dev = Device::Cpu;
    let (m, d) = (&run.cfg.model, &run.cfg.data);
    let p =
        d.privileged.as_ref().with_context(|| format!("{}: the run has no 'data.privileged' (no head)", run.dir.display()))?;
    let stats_path = run.dir.join(unimpa_model::run::files::STATS);
    let origin = stats_path.display().to_string();
    let stats = unimpa_datasets::reader::read_stats_json(&stats_path)?;
    let fs = stats.get(&p.feature).with_context(|| format!("{origin}: no statistics for '{}'", p.feature))?;
    // The run's normalisers (the ones it trained with), not the probed dataset's.
    let norm = PrivilegedData::normalizer(fs, p, &d.norm).map_err(|e| anyhow::anyhow!("{origin}: {e}"))?;
    let state_norm = crate::normalizer(&stats, &d.state, &d.norm, &origin)?;
    // The probed values, read and checked like training targets.
    let truth = PrivilegedData::load(ds, p, &d.norm)?;
    let (sd, states) = ds.column(&d.state).with_context(|| format!("{}: no '{}' column", ds.root.display(), d.state))?;
    if sd != m.state_dim {
        bail!("{}: '{}' has {sd} values, the run's model {}", ds.root.display(), d.state, m.state_dim);
    }
    ds.require_image_features(&d.views, "the run's 'data.views'").map_err(anyhow::Error::msg)?;
    let pd = truth.dim;
    // The training mean of each value: the prediction of a head that learned nothing.
    let mean: Vec<f32> = p.dims.iter().map(|&i| fs.mean.get(i).copied().unwrap_or(0.0) as f32).collect();
    let tok = WordHashTokenizer::new(m.text_vocab(), m.max_text_tokens);
    let s = m.vision.image_size;
    let frames: Vec<usize> = (0..ds.num_frames()).step_by(every).collect();
    let mut per_task: BTreeMap<String, Acc> = BTreeMap::new();
    let mut all = Acc::default();
    for chunk in frames.chunks(batch) {
        let b = chunk.len();
        let (mut px, mut st, mut text, mut valid) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for &t in chunk {
            for v in &d.views {
                let (w, h, rgb) = ds.image(v, t)?;
                px.extend(rgb8_to_pixels(&rgb, w, h, s).map_err(anyhow::Error::msg)?);
            }
            let mut row = states[t * sd..(t + 1) * sd].to_vec();
            state_norm.normalize(&mut row);
            st.extend(row);
            let tk = tok.encode(ds.task_of(t));
            text.extend(tk.ids);
            valid.extend(tk.valid);
        }
        let obs = Observation {
            images: Tensor::from_vec(px, (b, m.views, 3, s, s), &dev)?,
            text,
            text_valid: valid,
            state: Tensor::from_vec(st, (b, m.state_dim), &dev)?,
            prior: None,
            privileged: None,
        };
        let mut pred = run.policy.privileged_of(&obs)?.flatten_all()?.to_vec1::<f32>()?;
        norm.unnormalize(&mut pred);
        for (i, &t) in chunk.iter().enumerate() {
            let (pr, tr) = (&pred[i * pd..(i + 1) * pd], &truth.values[t * pd..(t + 1) * pd]);
            per_task.entry(ds.task_of(t).to_string()).or_default().add(pr, tr, &mean);
            all.add(pr, tr, &mean);
        }
    }
    Ok(ProbeReport {
        step: run.step,
        feature: p.feature.clone(),
        dims: p.dims.clone(),
        every,
        all: all.finish(),
        tasks: per_task.iter().map(|(t, a)| (t.clone(), a.finish())).collect(),
    })
}
