//! `unimpa bench retrieval`: coarse-to-fine retrieval over a random bank.

use anyhow::Context;
use std::path::Path;
use std::time::Instant;
use unimpa_model::retrieval::{KeyIndex, Mode, Window};
use unimpa_model::Rng;

/// Times one query at a time against banks of `entries` keys of `dim` (episodes
/// of 100 entries, seeded N(0, 1) keys, l2-normalised). With `dump`, writes
/// `bank_<M>.safetensors` (keys, queries, our top-1) and `ours_<M>.json` for
/// `scripts/bench_retrieval_faiss.py`, which runs faiss `IndexFlatIP` on the same keys.
pub fn bench_retrieval(entries: &[usize], dim: usize, queries: usize, dump: Option<&Path>) -> anyhow::Result<()> {
    println!(
        "bench retrieval: dim {dim}, {queries} single queries, episodes of 100 entries, {} threads",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    println!("  {:>9} {:>22} {:>12} {:>16}", "entries", "mode", "ms/query", "entries/s");
    for &m in entries {
        let mut rng = Rng::new(m as u64);
        let mut idx = KeyIndex::new(dim);
        let ep = 100;
        let mut done = 0;
        while done < m {
            let n = ep.min(m - done);
            idx.push_episode((done / ep) as u64, &rng.normals(n * dim)).map_err(anyhow::Error::msg)?;
            done += n;
        }
        let qs: Vec<Vec<f32>> = (0..queries).map(|_| rng.normals(dim)).collect();
        let mut report = serde_json::Map::new();
        let mut top1 = Vec::with_capacity(queries);
        for (name, mode) in
            [("coarse-to-fine (32)", Mode::CoarseToFine { tau: 0.1, window: Window::Causal(32) }), ("nearest", Mode::Nearest)]
        {
            idx.retrieve(&qs[0], mode).map_err(anyhow::Error::msg)?; // warm-up
            let t0 = Instant::now();
            for q in &qs {
                let w = idx.retrieve(q, mode).map_err(anyhow::Error::msg)?;
                if mode == Mode::Nearest {
                    top1.push(w[0].0 as i64);
                }
            }
            let ms = t0.elapsed().as_secs_f64() * 1000.0 / queries as f64;
            println!("  {m:>9} {name:>22} {ms:>12.3} {:>16.3e}", m as f64 / (ms / 1000.0));
            report.insert(name.to_string(), serde_json::json!({"ms_per_query": ms}));
        }
        if let Some(dir) = dump {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let dev = candle_core::Device::Cpu;
            let keys = candle_core::Tensor::from_slice(idx.keys(), (m, dim), &dev)?;
            let q = candle_core::Tensor::from_vec(qs.concat(), (queries, dim), &dev)?;
            let t = candle_core::Tensor::from_vec(top1, queries, &dev)?;
            unimpa_model::train::save_safetensors(
                &dir.join(format!("bank_{m}.safetensors")),
                &[("keys".into(), keys), ("queries".into(), q), ("ours_top1".into(), t)],
                Default::default(),
            )?;
            std::fs::write(dir.join(format!("ours_{m}.json")), serde_json::to_string_pretty(&report)?)?;
        }
    }
    Ok(())
}
