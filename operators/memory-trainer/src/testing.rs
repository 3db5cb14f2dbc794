//! A tiny trained memory and bank on a synthetic dataset, for the tests of
//! the operators that read them (`action-prior`, `visual-memory`).

use crate::{build_bank, MemoryData, MemoryTrainer, Stage1Config};
use std::path::{Path, PathBuf};

pub struct TinyMemory {
    pub run: PathBuf,
    pub bank: PathBuf,
    pub data: MemoryData,
    pub train: Vec<usize>,
}

/// `episodes` moving-square episodes of `len` frames under `dir`, cached with
/// the tiny V-JEPA fixture of `tests/fixtures/vjepa2`, 4 training steps, and
/// the bank of the training episodes (every 4th episode held out).
pub fn tiny_memory(dir: &Path, episodes: usize, len: usize) -> anyhow::Result<TinyMemory> {
    let root = dir.join("ds");
    unimpa_datasets::synthetic::moving_square(&root, episodes, len, 24)?;
    let ds = unimpa_datasets::LeRobotDataset::open(&root)?;
    let fx = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/vjepa2/tiny_a_seed1");
    let enc = vjepa_encoder::FrozenEncoder::load(&fx, None, 4)?;
    let views: Vec<String> = unimpa_datasets::synthetic::VIEWS.iter().map(|s| s.to_string()).collect();
    vjepa_encoder::cache::build(&ds, &enc, &fx, &views, 4)?;
    let cfg = Stage1Config::from_yaml(
        &format!(
            "model: {{preset: tiny, feature_dim: 64, action_dim: 2}}\ndata: {{views: [\"{}\", \"{}\"], holdout_every: 4}}\n\
             train: {{steps: 4, lanes: 2, window: 4, lr: 1.0e-3, log_every: 2}}\n",
            views[0], views[1]
        ),
        "tiny memory",
    )?;
    let run = dir.join("run");
    let mut t = MemoryTrainer::new(cfg, &run)?;
    let data = MemoryData::open(&root, &t.mcfg, &t.cfg.data)?;
    t.run(&data, None, |_| true)?;
    let mem = crate::LoadedMemory::load(&run, &candle_core::Device::Cpu)?;
    let (train, _) = data.split();
    let bank = dir.join("bank.umb");
    build_bank(&mem, &data, &train, &bank, true)?;
    Ok(TinyMemory { run, bank, data, train })
}
