//! `unimpa bench retrieval`: coarse-to-fine retrieval over a random bank.

use anyhow::Context;
use std::path::Path;
use std::time::Instant;
use unimpa_model::retrieval::{dot, KeyIndex, Mode, Window};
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
        // The storage's cost: the single-query similarity pass over the key blocks against the
        // same pass over one contiguous buffer (how the keys were kept before the blocks, split
        // across the threads the same way), interleaved, 3 rounds; the results must be equal.
        let flat: Vec<f32> = (0..m).flat_map(|i| idx.keys().row(i).iter().copied()).collect();
        let one_buffer = |q: &[f32]| -> Vec<f32> {
            let n = q.iter().map(|x| x * x).sum::<f32>().sqrt();
            let qn: Vec<f32> = q.iter().map(|x| if n > 0.0 { x / n } else { *x }).collect();
            let threads = std::thread::available_parallelism().map_or(1, |n| n.get()).min(8);
            let per = m.div_ceil(threads).max(4096);
            let mut out = vec![0f32; m];
            std::thread::scope(|sc| {
                for (o, k) in out.chunks_mut(per).zip(flat.chunks(per * dim)) {
                    let qn = &qn;
                    sc.spawn(move || {
                        for (x, row) in o.iter_mut().zip(k.chunks_exact(dim)) {
                            *x = dot(row, qn);
                        }
                    });
                }
            });
            out
        };
        if one_buffer(&qs[0]) != idx.similarities(&qs[0]) {
            anyhow::bail!("bench retrieval: the key blocks and one buffer give different similarities");
        }
        let (mut t_blocks, mut t_buffer) = (0f64, 0f64);
        for _ in 0..3 {
            let t0 = Instant::now();
            qs.iter().for_each(|q| drop(std::hint::black_box(idx.similarities(q))));
            t_blocks += t0.elapsed().as_secs_f64();
            let t0 = Instant::now();
            qs.iter().for_each(|q| drop(std::hint::black_box(one_buffer(q))));
            t_buffer += t0.elapsed().as_secs_f64();
        }
        drop(flat);
        let (ms_blocks, ms_buffer) = (t_blocks * 1000.0 / (3 * queries) as f64, t_buffer * 1000.0 / (3 * queries) as f64);
        println!(
            "  {m:>9} {:>22} {ms_blocks:>12.3} {:>16}   (one contiguous buffer {ms_buffer:.3} ms: blocks at {:.2}x its time)",
            "similarities, blocks",
            "",
            ms_blocks / ms_buffer
        );
        report.insert("blocks_vs_buffer".to_string(), serde_json::json!({"blocks_ms": ms_blocks, "buffer_ms": ms_buffer}));
        // The memory-read floor of a single query: one pass over the key matrix
        // (sum of every value, split across the cores as the retrieval is).
        let read = || idx.read_pass();
        std::hint::black_box(read()); // warm-up
        let reps = 5;
        let t0 = Instant::now();
        for _ in 0..reps {
            std::hint::black_box(read());
        }
        let read_ms = t0.elapsed().as_secs_f64() * 1000.0 / reps as f64;
        let gbs = (idx.keys().len() * dim * 4) as f64 / (read_ms / 1000.0) / 1e9;
        let c2f = report["coarse-to-fine (32)"]["ms_per_query"].as_f64().unwrap_or(f64::NAN);
        println!(
            "  {m:>9} {:>22} {read_ms:>12.3} {:>16}   ({gbs:.1} GB/s; single c2f query at {:.0}% of the read bound)",
            "read keys once",
            "",
            100.0 * read_ms / c2f
        );
        report.insert("read_keys".to_string(), serde_json::json!({"ms": read_ms, "gb_per_s": gbs}));
        // All queries in one pass over the bank.
        let mode = Mode::CoarseToFine { tau: 0.1, window: Window::Causal(32) };
        let flat = qs.concat();
        idx.retrieve_batch(&flat, mode).map_err(anyhow::Error::msg)?; // warm-up
                                                                      // The median of 3 passes (one pass wandered by up to 1.5x on this machine).
        let mut times = Vec::with_capacity(3);
        let mut batch = Vec::new();
        for _ in 0..3 {
            let t0 = Instant::now();
            batch = idx.retrieve_batch(&flat, mode).map_err(anyhow::Error::msg)?;
            times.push(t0.elapsed().as_secs_f64() * 1000.0 / queries as f64);
        }
        times.sort_by(f64::total_cmp);
        let ms = times[1];
        let name = format!("c2f, batch of {queries}");
        println!("  {m:>9} {name:>22} {ms:>12.3} {:>16.3e}", m as f64 / (ms / 1000.0));
        // The same batch through the portable one-dot-at-a-time loop (the kernel before the blocked one).
        let t0 = Instant::now();
        let portable = idx.similarities_batch_portable(&flat);
        let ms_portable = t0.elapsed().as_secs_f64() * 1000.0 / queries as f64;
        std::hint::black_box(portable);
        let t0 = Instant::now();
        std::hint::black_box(idx.similarities_batch(&flat));
        let ms_sims = t0.elapsed().as_secs_f64() * 1000.0 / queries as f64;
        println!(
            "  {m:>9} {:>22} {ms_portable:>12.3} {:>16.3e}   (blocked kernel {ms_sims:.3} ms/q: {:.2}x)",
            "similarities, portable",
            m as f64 / (ms_portable / 1000.0),
            ms_portable / ms_sims
        );
        report.insert(
            "batched_portable".to_string(),
            serde_json::json!({"ms_per_query": ms_portable, "blocked_ms_per_query": ms_sims}),
        );
        report.insert("batched".to_string(), serde_json::json!({"ms_per_query": ms, "queries": batch.len()}));
        if let Some(dir) = dump {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
            let dev = candle_core::Device::Cpu;
            let rows: Vec<f32> = (0..m).flat_map(|i| idx.keys().row(i).iter().copied()).collect();
            let keys = candle_core::Tensor::from_vec(rows, (m, dim), &dev)?;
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

/// `unimpa train memory`: stage-1 pretraining, then (with `bank`) the bank of the training episodes.
pub fn train(
    config: &Path,
    data: &Path,
    out: &Path,
    steps: Option<usize>,
    until: Option<usize>,
    bank: Option<&Path>,
) -> anyhow::Result<()> {
    use memory_trainer::{build_bank, LoadedMemory, MemoryData, MemoryTrainer, Stage1Config};
    let mut cfg = Stage1Config::load(config)?;
    if let Some(s) = steps {
        cfg.train.steps = s;
    }
    let mut t = MemoryTrainer::new(cfg, out)?;
    let md = MemoryData::open(data, &t.mcfg, &t.cfg.data)?;
    let (train, held) = md.split();
    let start = t.step;
    let t0 = Instant::now();
    let mut first = None;
    let mut last = None;
    t.run(&md, until, |m| {
        first.get_or_insert(m.clone());
        last = Some(m.clone());
        true
    })?;
    let secs = t0.elapsed().as_secs_f64();
    let fmt = |m: &Option<memory_trainer::Stage1Metrics>| {
        m.as_ref().map_or("-".to_string(), |m| format!("{:.4} (rec {:.4} ret {:.4} pair {:.3})", m.loss, m.rec, m.ret, m.pair))
    };
    println!(
        "stage 1: {} params, steps {start}..{} on {} training episodes ({} held out): L_bank {} -> {}, {:.0} entries/s; weights in {}",
        t.param_count(),
        t.step,
        train.len(),
        held.len(),
        fmt(&first),
        fmt(&last),
        ((t.step - start) * t.cfg.train.lanes * t.cfg.train.window) as f64 / secs.max(1e-9),
        out.join(memory_trainer::files::WEIGHTS).display()
    );
    if let Some(b) = bank {
        let mem = LoadedMemory::load(out, &candle_core::Device::Cpu)?;
        let bank = build_bank(&mem, &md, &train, b, t.cfg.objective.temporal)?;
        println!("bank {}: {} entries of {} episodes", b.display(), bank.len(), bank.episode_ids().len());
    }
    Ok(())
}

/// `unimpa memory bank`: builds (or extends) a bank from a dataset with frozen encoders.
pub fn bank(run: &Path, data: &Path, out: &Path, all: bool, no_temporal: bool, episode_offset: u64) -> anyhow::Result<()> {
    use memory_trainer::{write_bank_with_offset, LoadedMemory, MemoryData, Stage1Config};
    let cfg = Stage1Config::load(&run.join(memory_trainer::files::CONFIG))?;
    let mem = LoadedMemory::load(run, &candle_core::Device::Cpu)?;
    let md = MemoryData::open(data, &mem.cfg, &cfg.data)?;
    let eps: Vec<usize> = if all { (0..md.episodes.len()).collect() } else { md.split().0 };
    let t0 = Instant::now();
    // Streamed to the file: the bank is never held whole in memory.
    let (entries, episodes) =
        write_bank_with_offset(&mem, &md, &eps, out, !no_temporal && cfg.objective.temporal, episode_offset)?;
    println!(
        "bank {}: {} entries of {} episodes, {:.1} s, {:.1} MB",
        out.display(),
        entries,
        episodes,
        t0.elapsed().as_secs_f64(),
        std::fs::metadata(out).map(|m| m.len() as f64 / 1e6).unwrap_or(0.0)
    );
    Ok(())
}

/// `unimpa memory eval`: alignment and retrieval on the held-out episodes,
/// for a run and optionally a second run to compare (e.g. untrained or an
/// ablation); writes `report.json` and the figures into `out`.
pub fn eval(runs: &[(String, std::path::PathBuf, std::path::PathBuf)], data: &Path, out: &Path) -> anyhow::Result<()> {
    use memory_trainer::eval::{alignment, episode_codes, plot_offsets, plot_prototype, plot_values_pca, retrieval};
    use memory_trainer::{LoadedMemory, MemoryData, Stage1Config};
    use unimpa_model::retrieval::{Mode, Window};
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut report = serde_json::Map::new();
    let mut aligns = Vec::new();
    println!(
        "{:<12} {:>8} {:>10} {:>10} {:>8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "run",
        "entries",
        "top1 v>a",
        "top1 a>v",
        "chance",
        "rec_vis",
        "ret_vis",
        "rec_act",
        "ret_act",
        "proto",
        "nn-copy",
        "mean"
    );
    for (i, (name, run, bank_path)) in runs.iter().enumerate() {
        let cfg = Stage1Config::load(&run.join(memory_trainer::files::CONFIG))?;
        let mem = LoadedMemory::load(run, &candle_core::Device::Cpu)?;
        let md = MemoryData::open(data, &mem.cfg, &cfg.data)?;
        let (_, held) = md.split();
        if held.is_empty() {
            anyhow::bail!("{}: data.holdout_every leaves no held-out episode to evaluate on", run.display());
        }
        let bank = unimpa_model::bank::Bank::open(bank_path)?;
        if bank.header.encoders != mem.id {
            anyhow::bail!(
                "{}: made by encoders {}, the run {} has {}",
                bank_path.display(),
                bank.header.encoders,
                run.display(),
                mem.id
            );
        }
        let codes = held.iter().map(|&e| episode_codes(&mem, &md, e)).collect::<anyhow::Result<Vec<_>>>()?;
        let a = alignment(&codes);
        let mode = Mode::CoarseToFine { tau: mem.cfg.tau as f32, window: Window::Causal(mem.cfg.causal_history) };
        let (r, series) = retrieval(&mem, &bank, &md, &codes, mode)?;
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        println!(
            "{:<12} {:>8} {:>10.3} {:>10.3} {:>8.4} {:>9.4} {:>9.4} {:>9.4} {:>9.4} {:>9.4} {:>9.4} {:>9.4}",
            name,
            a.entries,
            mean(&a.top1_v2a),
            mean(&a.top1_a2v),
            a.chance,
            r.rec_visual,
            r.ret_visual,
            r.rec_action,
            r.ret_action,
            r.prototype_action,
            r.nn_copy_action,
            r.mean_action
        );
        report.insert(
            name.clone(),
            serde_json::json!({"run": run, "bank": bank_path, "step": mem.step, "alignment": a, "retrieval": r}),
        );
        if i == 0 {
            if let Some(c) = codes.first() {
                plot_values_pca(&out.join("values_pca.png"), c)?;
            }
            if let Some(s) = series.first() {
                plot_prototype(&out.join("prototype.png"), s)?;
            }
        }
        aligns.push(a);
    }
    plot_offsets(&out.join("offset_similarity.png"), &aligns.iter().collect::<Vec<_>>())?;
    std::fs::write(out.join("report.json"), serde_json::to_string_pretty(&report)?)?;
    println!("report and figures (offset_similarity.png, values_pca.png, prototype.png) in {}", out.display());
    Ok(())
}

/// `unimpa memory info`: parameter counts per part of a memory preset.
pub fn info(preset: &str) -> anyhow::Result<()> {
    let cfg = unimpa_model::memory::MemoryConfig::preset(preset)?;
    let shapes = unimpa_model::shapes::record(|vb| unimpa_model::memory::MemoryModel::new(&cfg, vb))?;
    let mut parts: std::collections::BTreeMap<String, usize> = Default::default();
    for (name, shape) in &shapes {
        // memory.visual.0.mamba.layers... -> "memory.visual.0.mamba"
        let key: Vec<&str> = name.split('.').collect();
        let k = match key.as_slice() {
            ["memory", "visual", v, part, ..] => format!("memory.visual.{v}.{part}"),
            ["memory", "action", part, ..] => format!("memory.action.{part}"),
            [a, b, ..] => format!("{a}.{b}"),
            _ => name.clone(),
        };
        *parts.entry(k).or_default() += shape.iter().product::<usize>();
    }
    println!("memory preset '{preset}': {}", serde_json::to_string(&cfg)?);
    for (k, n) in &parts {
        println!("  {k:<32} {n:>12}");
    }
    println!("  {:<32} {:>12}", "total", parts.values().sum::<usize>());
    Ok(())
}

/// `unimpa memory priors`: the per-frame action priors of a dataset for stage-2 training.
/// `retrieval`: as the `action-prior` operator's env RETRIEVAL (coarse-to-fine,
/// local:<n>, global, nearest), so training priors match what the deploy graph retrieves.
/// `proposer = false`: the decoded prototype D_a(u_bar_a) without the Action Proposer.
pub fn priors(
    run: &Path,
    bank_path: &Path,
    data: &Path,
    out: Option<&Path>,
    retrieval: &str,
    proposer: bool,
) -> anyhow::Result<()> {
    use memory_trainer::{frame_priors, prior_path, save_priors, LoadedMemory, MemoryData, Stage1Config};
    let cfg = Stage1Config::load(&run.join(memory_trainer::files::CONFIG))?;
    let mem = LoadedMemory::load(run, &candle_core::Device::Cpu)?;
    let md = MemoryData::open(data, &mem.cfg, &cfg.data)?;
    let bank = unimpa_model::bank::Bank::open(bank_path)?;
    if bank.header.encoders != mem.id {
        anyhow::bail!("{}: made by encoders {}, the run has {}", bank_path.display(), bank.header.encoders, mem.id);
    }
    let t0 = Instant::now();
    let mode = action_prior::parse_mode(retrieval, mem.cfg.tau as f32, mem.cfg.causal_history)
        .with_context(|| format!("--retrieval {retrieval}"))?;
    let p = frame_priors(&mem, &bank, &md, mode, proposer)?;
    // How close the priors are to the chunks they stand in for (normalised L1).
    let (k, d) = (mem.cfg.chunk, mem.cfg.action_dim);
    let mut l1 = 0f64;
    for (ep, &(from, to, _)) in md.episodes.iter().enumerate() {
        for t in 0..to - from {
            let truth = md.chunk(ep, t, false);
            let mut pr = p[(from + t) * k * d..(from + t + 1) * k * d].to_vec();
            for row in pr.chunks_exact_mut(d) {
                mem.norm.normalize(row);
            }
            l1 += truth.iter().zip(&pr).map(|(a, b)| f64::from((a - b).abs())).sum::<f64>() / (k * d) as f64;
        }
    }
    let frames = p.len() / (k * d);
    let path = out.map(Path::to_path_buf).unwrap_or_else(|| prior_path(data, &mem));
    save_priors(&path, p, &mem, &bank)?;
    println!(
        "priors {}: {frames} frames x [{k}, {d}], own episode left out of the retrieval, L1 to A_t {:.4} (normalised), {:.1} s",
        path.display(),
        l1 / frames.max(1) as f64,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
