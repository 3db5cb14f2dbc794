//! The training batch sampler: per sample, images of each view at `t` and
//! `t + Δ`, state, instruction, action chunk `A_t = [a_t .. a_{t+K-1}]`
//! (padded at the episode end by repeating the last action, with a mask),
//! action history `H_t = [a_{t-M} .. a_{t-1}]` (zero-padded, with a mask),
//! episode index and `t`.

use crate::reader::LeRobotDataset;
use crate::{DatasetError, Result};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplerConfig {
    /// Image features, one per view (empty: every image feature).
    #[serde(default)]
    pub views: Vec<String>,
    #[serde(default = "default_state")]
    pub state: String,
    #[serde(default = "default_action")]
    pub action: String,
    /// Action chunk length K.
    pub chunk: usize,
    /// Action history length M.
    pub history: usize,
    /// Future offset Δ for the target frame (clamped to the episode end).
    pub future: usize,
    pub batch_size: usize,
    pub seed: u64,
    #[serde(default = "yes")]
    pub shuffle: bool,
    /// Decode images (off for trainers that use cached features only).
    #[serde(default = "yes")]
    pub load_images: bool,
    /// Train on the first N episodes of each task only (in dataset order), e.g.
    /// 10 of a 100-per-task dataset; `None` = every episode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub episodes_per_task: Option<usize>,
}

fn default_state() -> String {
    "observation.state".into()
}
fn default_action() -> String {
    "action".into()
}
fn yes() -> bool {
    true
}

#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub index: usize,
    pub episode: usize,
    pub t: usize,
    pub instruction: String,
    pub images: Vec<Image>,
    pub future_images: Vec<Image>,
    /// Frame index of the future target (`min(t + Δ, last)`).
    pub future_t: usize,
    pub state: Vec<f32>,
    /// [K * D], row-major.
    pub action_chunk: Vec<f32>,
    /// [K]: true where the action is real, false where it is padding.
    pub chunk_mask: Vec<bool>,
    /// [M * D], oldest first.
    pub history: Vec<f32>,
    pub history_mask: Vec<bool>,
}

/// A small deterministic PRNG (SplitMix64) so shuffles are reproducible.
#[derive(Debug, Clone)]
pub struct SplitMix64(pub u64);

impl SplitMix64 {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

pub struct BatchSampler<'a> {
    ds: &'a LeRobotDataset,
    cfg: SamplerConfig,
    views: Vec<String>,
    action_dim: usize,
    order: Vec<usize>,
    pos: usize,
    rng: SplitMix64,
    pub epoch: usize,
    /// Per frame: (episode position in ds.episodes, t).
    frame_ep: Vec<(usize, usize)>,
}

impl<'a> BatchSampler<'a> {
    pub fn new(ds: &'a LeRobotDataset, cfg: SamplerConfig) -> Result<Self> {
        let views =
            if cfg.views.is_empty() { ds.image_features().iter().map(|s| s.to_string()).collect() } else { cfg.views.clone() };
        for v in &views {
            if ds.png(v, 0).is_none() {
                return Err(DatasetError::Frame(format!(
                    "sampler: view '{v}' is not an image feature of the dataset (has: {})",
                    ds.image_features().join(", ")
                )));
            }
        }
        let (action_dim, _) = ds
            .column(&cfg.action)
            .ok_or_else(|| DatasetError::Frame(format!("sampler: dataset has no numeric feature '{}'", cfg.action)))?;
        if ds.column(&cfg.state).is_none() {
            return Err(DatasetError::Frame(format!("sampler: dataset has no numeric feature '{}'", cfg.state)));
        }
        if cfg.chunk == 0 || cfg.batch_size == 0 {
            return Err(DatasetError::Frame("sampler: chunk and batch_size must be >= 1".into()));
        }
        let mut frame_ep = vec![(0, 0); ds.num_frames()];
        for (ei, e) in ds.episodes.iter().enumerate() {
            for (t, slot) in frame_ep[e.from..e.to].iter_mut().enumerate() {
                *slot = (ei, t);
            }
        }
        let order = match cfg.episodes_per_task {
            None => (0..ds.num_frames()).collect(),
            Some(0) => return Err(DatasetError::Frame("sampler: episodes_per_task must be >= 1".into())),
            Some(n) => {
                ds.first_episodes_per_task(n).into_iter().flat_map(|pos| ds.episodes[pos].from..ds.episodes[pos].to).collect()
            }
        };
        let mut s = Self { ds, rng: SplitMix64(cfg.seed), cfg, views, action_dim, order, pos: 0, epoch: 0, frame_ep };
        s.reshuffle();
        Ok(s)
    }

    /// The frames an epoch visits (every frame unless `episodes_per_task` limits them).
    pub fn frames(&self) -> usize {
        self.order.len()
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    fn reshuffle(&mut self) {
        if self.cfg.shuffle {
            for i in (1..self.order.len()).rev() {
                let j = self.rng.below(i + 1);
                self.order.swap(i, j);
            }
        }
        self.pos = 0;
    }

    fn load_images(&self, g: usize) -> Result<Vec<Image>> {
        if !self.cfg.load_images {
            return Ok(Vec::new());
        }
        self.views.iter().map(|v| self.ds.image(v, g).map(|(width, height, rgb)| Image { width, height, rgb })).collect()
    }

    /// The sample for global frame index `g`.
    pub fn sample(&self, g: usize) -> Result<Sample> {
        let (ei, t) = *self.frame_ep.get(g).ok_or_else(|| DatasetError::Frame(format!("frame {g} out of range")))?;
        let ep = &self.ds.episodes[ei];
        let last = ep.to - 1;
        let d = self.action_dim;
        let act = |i: usize| self.ds.row(&self.cfg.action, i).unwrap_or(&[]);
        let mut chunk = Vec::with_capacity(self.cfg.chunk * d);
        let mut chunk_mask = Vec::with_capacity(self.cfg.chunk);
        for k in 0..self.cfg.chunk {
            let i = g + k;
            chunk.extend_from_slice(act(i.min(last)));
            chunk_mask.push(i <= last);
        }
        let mut history = Vec::with_capacity(self.cfg.history * d);
        let mut history_mask = Vec::with_capacity(self.cfg.history);
        for m in (1..=self.cfg.history).rev() {
            if t >= m {
                history.extend_from_slice(act(g - m));
                history_mask.push(true);
            } else {
                history.extend(std::iter::repeat_n(0.0, d));
                history_mask.push(false);
            }
        }
        let fg = (g + self.cfg.future).min(last);
        Ok(Sample {
            index: g,
            episode: ep.episode_index,
            t,
            instruction: self.ds.task_of(g).to_string(),
            images: self.load_images(g)?,
            future_images: if self.cfg.future > 0 { self.load_images(fg)? } else { Vec::new() },
            future_t: fg - ep.from,
            state: self.ds.row(&self.cfg.state, g).unwrap_or(&[]).to_vec(),
            action_chunk: chunk,
            chunk_mask,
            history,
            history_mask,
        })
    }

    /// The next batch (reshuffles at each epoch end; never returns a short batch).
    pub fn next_batch(&mut self) -> Result<Vec<Sample>> {
        let mut out = Vec::with_capacity(self.cfg.batch_size);
        while out.len() < self.cfg.batch_size {
            if self.pos >= self.order.len() {
                self.epoch += 1;
                self.reshuffle();
            }
            let g = self.order[self.pos];
            self.pos += 1;
            out.push(self.sample(g)?);
        }
        Ok(out)
    }
}
