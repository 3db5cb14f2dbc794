//! `unimpa data generate` and `unimpa data info`.

use crate::{dora, graph};
use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;
use unimpa_datasets::LeRobotDataset;

/// The demonstration graph shipped with unimpa (used when --graph is not given).
pub const GENERATE_GRAPH: &str = include_str!("../../graphs/data/generate.yml");

pub const DEFAULT_TASKS: &str = "reach,push,pick-place,drawer-open,button-press-topdown";

#[derive(Debug, Clone, clap::Args)]
pub struct GenerateArgs {
    #[arg(long, default_value = DEFAULT_TASKS)]
    pub tasks: String,
    #[arg(long, default_value_t = 10)]
    pub episodes_per_task: usize,
    #[arg(long, default_value_t = 128)]
    pub image_size: usize,
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 200)]
    pub max_steps: usize,
    /// Graph to run (default: the built-in graphs/data/generate.yml).
    #[arg(long)]
    pub graph: Option<PathBuf>,
    /// Parallel sim/expert/recorder graphs; each records every N-th episode and the
    /// shards are merged in episode order (the same dataset as one worker, byte for byte).
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Std of Gaussian noise added to the x/y/z expert action the sim executes (its
    /// ACTION_NOISE), redrawn every --action-noise-hold steps. DART-style: the recorded
    /// action stays the expert's clean one, so the data holds states off the expert's
    /// path labelled with its corrections. 0: off.
    #[arg(long, default_value_t = 0.0)]
    pub action_noise: f64,
    #[arg(long, default_value_t = 10)]
    pub action_noise_hold: usize,
    /// The tasks that get --action-noise (comma list; empty: every task).
    #[arg(long, default_value = "")]
    pub action_noise_tasks: String,
    /// Domain randomisation of the recorded scene: perturbation kinds of the sim
    /// (camera, lighting, background, noise, robot; comma list), a fresh draw every
    /// episode. The experts read the state, so they act as on the clean scene.
    #[arg(long, default_value = "")]
    pub randomize: String,
    #[arg(long, default_value_t = 1.0)]
    pub randomize_strength: f64,
    /// PERTURB_SEED of the draws (the robustness evaluations use 0).
    #[arg(long, default_value_t = 1000)]
    pub randomize_seed: u64,
}

/// The sim's perturbation kinds that may randomise training data. `language` is not
/// one: its paraphrases are the held-out instructions of the robustness evaluation.
pub const RANDOMIZE_KINDS: [&str; 5] = ["camera", "lighting", "background", "noise", "robot"];

fn randomize_kinds(a: &GenerateArgs) -> anyhow::Result<String> {
    let kinds: Vec<&str> = a.randomize.split(',').map(str::trim).filter(|k| !k.is_empty()).collect();
    for k in &kinds {
        if *k == "language" {
            bail!("--randomize language: refused; its paraphrases are the robustness evaluation's held-out instructions, training on them would leak the test");
        }
        if !RANDOMIZE_KINDS.contains(k) {
            bail!("--randomize {k}: expected a comma list of {}", RANDOMIZE_KINDS.join(", "));
        }
    }
    if !(a.randomize_strength > 0.0 && a.randomize_strength <= 2.0) {
        bail!("--randomize-strength {}: expected a number in (0, 2]", a.randomize_strength);
    }
    if a.randomize_seed == 0 && !kinds.is_empty() {
        bail!("--randomize-seed 0: that is the robustness evaluations' PERTURB_SEED; choose another");
    }
    Ok(kinds.join(","))
}

/// Locates the repository's `graphs/` next to the binary's source tree, for
/// resolving the relative node paths of the embedded graph.
pub fn repo_root() -> PathBuf {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    if manifest.join("graphs").is_dir() {
        return manifest;
    }
    std::env::current_dir().unwrap_or_else(|_| PathBuf::from("."))
}

pub fn generate(a: &GenerateArgs) -> anyhow::Result<()> {
    if a.out.join("meta/info.json").exists() {
        bail!("{}: a dataset already exists there; choose another --out", a.out.display());
    }
    let tasks: Vec<&str> = a.tasks.split(',').map(str::trim).filter(|t| !t.is_empty()).collect();
    if tasks.is_empty() {
        bail!("--tasks: expected a comma-separated list of Meta-World tasks, e.g. {DEFAULT_TASKS}");
    }
    if !(0.0..=2.0).contains(&a.action_noise) || a.action_noise_hold == 0 {
        bail!(
            "--action-noise {} --action-noise-hold {}: expected a std in [0, 2] and a hold >= 1 step",
            a.action_noise,
            a.action_noise_hold
        );
    }
    let randomize = randomize_kinds(a)?;
    let total = tasks.len() * a.episodes_per_task;
    if a.workers == 0 || a.workers > total {
        bail!("--workers {}: expected 1 to {total} (the number of episodes)", a.workers);
    }
    let (text, dir) = match &a.graph {
        Some(g) => (
            std::fs::read_to_string(g).with_context(|| format!("{}", g.display()))?,
            g.parent().map(Path::to_path_buf).unwrap_or_default(),
        ),
        None => (GENERATE_GRAPH.to_string(), repo_root().join("graphs/data")),
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("{}", a.out.display()))?;
    let out_abs = a.out.canonicalize()?;
    // One worker records straight into --out; N workers each record the episodes
    // e with e % N == i into a shard, merged afterwards in episode order.
    let shard_root = out_abs.with_extension("shards");
    let shard_out = |i: usize| if a.workers == 1 { out_abs.clone() } else { shard_root.join(format!("shard-{i}")) };
    let work = std::env::temp_dir().join(format!("unimpa-generate-{}", std::process::id()));
    std::fs::create_dir_all(&work)?;
    let mut children = Vec::new();
    for i in 0..a.workers {
        let out = shard_out(i);
        if a.workers > 1 {
            let _ = std::fs::remove_dir_all(&out);
            std::fs::create_dir_all(&out).with_context(|| out.display().to_string())?;
        }
        let overrides: Vec<(String, String)> = vec![
            ("TASKS".into(), tasks.join(",")),
            ("EPISODES_PER_TASK".into(), a.episodes_per_task.to_string()),
            ("IMAGE_SIZE".into(), a.image_size.to_string()),
            ("SEED".into(), a.seed.to_string()),
            ("MAX_STEPS".into(), a.max_steps.to_string()),
            ("SHARD".into(), format!("{i}/{}", a.workers)),
            ("ACTION_NOISE".into(), a.action_noise.to_string()),
            ("ACTION_NOISE_HOLD".into(), a.action_noise_hold.to_string()),
            ("ACTION_NOISE_TASKS".into(), a.action_noise_tasks.clone()),
            ("PERTURB".into(), randomize.clone()),
            ("PERTURB_STRENGTH".into(), a.randomize_strength.to_string()),
            ("PERTURB_SEED".into(), a.randomize_seed.to_string()),
            ("OUT".into(), out.to_string_lossy().to_string()),
            ("RESULTS".into(), out.join("sim_episodes.jsonl").to_string_lossy().to_string()),
        ];
        let derived = graph::derive_graph(&text, &dir, &dora::bin_dirs(), &overrides).map_err(|e| anyhow::anyhow!(e))?;
        let wdir = work.join(format!("worker-{i}"));
        std::fs::create_dir_all(&wdir)?;
        let gpath = wdir.join("generate.yml");
        std::fs::write(&gpath, derived)?;
        let log = wdir.join("dora.log");
        tracing::info!(graph = %gpath.display(), log = %log.display(), worker = i, "starting demonstration graph");
        children.push((dora::spawn_run(&gpath, &wdir, &log)?, log, None));
    }

    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} episodes {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let t0 = std::time::Instant::now();
    let progress = || {
        (0..a.workers)
            .map(|i| count_generation(&shard_out(i).join("generation.jsonl")))
            .fold((0, 0), |x, y| (x.0 + y.0, x.1 + y.1))
    };
    loop {
        for (child, _, status) in children.iter_mut() {
            if status.is_none() {
                *status = child.try_wait()?;
            }
        }
        let (done, kept) = progress();
        bar.set_position(done as u64);
        bar.set_message(format!("kept {kept}"));
        if children.iter().all(|c| c.2.is_some()) {
            break;
        }
        std::thread::sleep(Duration::from_millis(250));
    }
    bar.finish_and_clear();
    for (_, log, status) in &children {
        if let Some(s) = status.filter(|s| !s.success()) {
            bail!("dora run failed ({s}); last lines of {}:\n{}", log.display(), dora::tail(log, 30));
        }
    }
    let (done, kept) = progress();
    for i in 0..a.workers {
        if kept > 0
            && !shard_out(i).join("meta/info.json").exists()
            && count_generation(&shard_out(i).join("generation.jsonl")).1 > 0
        {
            bail!(
                "worker {i}: the recorder wrote no dataset; see {}:\n{}",
                children[i].1.display(),
                dora::tail(&children[i].1, 30)
            );
        }
    }
    println!(
        "{done} episodes run, {kept} kept, {} dropped (failed or incomplete demonstrations); {} worker(s), {:.0} s",
        done - kept,
        a.workers,
        t0.elapsed().as_secs_f64()
    );
    if kept == 0 {
        bail!(
            "no demonstration succeeded, so {} holds no episodes: raise --max-steps (now {}) or check the expert's log in {}",
            out_abs.display(),
            a.max_steps,
            work.display()
        );
    }
    if a.workers > 1 {
        let t1 = std::time::Instant::now();
        merge_shards(&(0..a.workers).map(shard_out).collect::<Vec<_>>(), &out_abs)?;
        println!("merged {} shards in episode order in {:.0} s", a.workers, t1.elapsed().as_secs_f64());
        let _ = std::fs::remove_dir_all(&shard_root);
    }
    let ds = LeRobotDataset::open(&out_abs)?;
    print_generation(&out_abs.join("generation.jsonl"));
    print_info(&ds);
    // The derived graphs and dora's logs are kept only when something failed.
    let _ = std::fs::remove_dir_all(&work);
    Ok(())
}

/// Merges the shard datasets of a parallel generation into `out`: the kept
/// episodes in global episode order (the order one worker records them), and
/// the shards' `generation.jsonl` / `sim_episodes.jsonl` likewise, so the result
/// is the dataset a single worker writes, byte for byte.
pub fn merge_shards(shards: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    let mut datasets = Vec::new();
    let mut lines: Vec<(u64, usize, serde_json::Value)> = Vec::new();
    let mut sim_lines: Vec<(u64, String)> = Vec::new();
    for (si, dir) in shards.iter().enumerate() {
        let log = dir.join("generation.jsonl");
        let text = std::fs::read_to_string(&log).with_context(|| log.display().to_string())?;
        for (n, l) in text.lines().filter(|l| !l.trim().is_empty()).enumerate() {
            let v: serde_json::Value = serde_json::from_str(l).with_context(|| format!("{}:{}", log.display(), n + 1))?;
            let e = v["episode"].as_u64().with_context(|| format!("{}:{}: no 'episode'", log.display(), n + 1))?;
            lines.push((e, si, v));
        }
        let sim = dir.join("sim_episodes.jsonl");
        for l in std::fs::read_to_string(&sim).unwrap_or_default().lines().filter(|l| !l.trim().is_empty()) {
            let v: serde_json::Value = serde_json::from_str(l).with_context(|| sim.display().to_string())?;
            sim_lines.push((v["episode"].as_u64().unwrap_or(u64::MAX), l.to_string()));
        }
        datasets.push(if dir.join("meta/info.json").exists() { Some(LeRobotDataset::open(dir)?) } else { None });
    }
    lines.sort_by_key(|x| x.0);
    sim_lines.sort_by_key(|x| x.0);
    let mut order = Vec::new();
    let mut merged_log = String::new();
    for (e, si, mut v) in lines {
        if let Some(pos) = v["dataset_episode"].as_u64() {
            let ds =
                datasets[si].as_ref().with_context(|| format!("shard {si} logged episode {e} as kept but has no dataset"))?;
            order.push((ds, pos as usize));
            v["dataset_episode"] = serde_json::json!(order.len() - 1);
        }
        merged_log.push_str(&serde_json::to_string(&v)?);
        merged_log.push('\n');
    }
    unimpa_datasets::merge::write_episodes(out, &order, None)?;
    std::fs::write(out.join("generation.jsonl"), merged_log)?;
    let sim: String = sim_lines.into_iter().map(|(_, l)| l + "\n").collect();
    std::fs::write(out.join("sim_episodes.jsonl"), sim)?;
    Ok(())
}

/// `unimpa data merge A B ... --out C`: every episode of A, then of B, ... as one dataset
/// (e.g. more demonstrations of one task, generated with another seed, added to a dataset).
/// Writes `merged_from.json` beside it: each source and the episodes it became.
pub fn merge(inputs: &[PathBuf], out: &Path) -> anyhow::Result<()> {
    if out.exists() {
        bail!("--out {}: exists; merge writes a new dataset (remove it or choose another path)", out.display());
    }
    let datasets = inputs.iter().map(|d| LeRobotDataset::open(d)).collect::<Result<Vec<_>, _>>()?;
    let mut order = Vec::new();
    let mut sources = Vec::new();
    for (dir, ds) in inputs.iter().zip(&datasets) {
        let first = order.len();
        order.extend((0..ds.episodes.len()).map(|pos| (ds, pos)));
        sources.push(serde_json::json!({
            "dataset": dir.display().to_string(),
            "episodes": ds.episodes.len(),
            "frames": ds.num_frames(),
            "episode_index": [first, order.len()],
        }));
    }
    let info = unimpa_datasets::merge::write_episodes(out, &order, None)?;
    std::fs::write(out.join("merged_from.json"), serde_json::to_string_pretty(&serde_json::json!({ "sources": sources }))?)?;
    println!("{}: {} episodes, {} frames from {} datasets", out.display(), info.total_episodes, info.total_frames, inputs.len());
    let merged = LeRobotDataset::open(out)?;
    for (id, n) in vjepa_encoder::cache::merge_caches(&datasets.iter().collect::<Vec<_>>(), &merged)? {
        println!("  V-JEPA feature cache vjepa-{id}: {n} of {} episodes carried over", merged.episodes.len());
    }
    Ok(())
}

/// `unimpa data subset SRC --episodes-per-task N --out DST`: the first N episodes of each task
/// of SRC (the episodes a run with `data.episodes_per_task: N` trains on) as a dataset of its
/// own, so that what is computed from a whole dataset (the normalisation statistics, UniMPA's
/// memory bank and priors) sees only them. Writes `subset_of.json`: the source and, for each
/// new episode, its index there.
pub fn subset(src: &Path, episodes_per_task: usize, out: &Path) -> anyhow::Result<()> {
    if out.exists() {
        bail!("--out {}: exists; subset writes a new dataset (remove it or choose another path)", out.display());
    }
    if episodes_per_task == 0 {
        bail!("--episodes-per-task 0: expected at least 1");
    }
    let ds = LeRobotDataset::open(src)?;
    let kept = ds.first_episodes_per_task(episodes_per_task);
    let order: Vec<_> = kept.iter().map(|&pos| (&ds, pos)).collect();
    let info = unimpa_datasets::merge::write_episodes(out, &order, None)?;
    let source_index: Vec<usize> = kept.iter().map(|&pos| ds.episodes[pos].episode_index).collect();
    std::fs::write(
        out.join("subset_of.json"),
        serde_json::to_string_pretty(&serde_json::json!({
            "dataset": src.display().to_string(),
            "episodes_per_task": episodes_per_task,
            "source_episode_index": source_index,
        }))?,
    )?;
    println!(
        "{}: {} episodes ({} per task at most), {} frames of {}",
        out.display(),
        info.total_episodes,
        episodes_per_task,
        info.total_frames,
        src.display()
    );
    Ok(())
}

/// The scripted experts' success per task at generation (which episodes were dropped).
fn print_generation(log: &Path) {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let mut per: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for v in text.lines().filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok()) {
        let e = per.entry(v["task"].as_str().unwrap_or("?").to_string()).or_default();
        e.0 += 1;
        e.1 += usize::from(v["kept"].as_bool() == Some(true));
    }
    println!("expert success at generation (kept / run)");
    for (t, (run, kept)) in &per {
        println!("  {t:<24} {kept:>4} / {run:<4} ({:.0}%)", 100.0 * *kept as f64 / (*run).max(1) as f64);
    }
}

/// (episodes logged, episodes kept) from the recorder's generation log.
fn count_generation(path: &Path) -> (usize, usize) {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().filter(|l| !l.trim().is_empty()).collect();
    let kept = lines.iter().filter(|l| l.contains("\"kept\":true")).count();
    (lines.len(), kept)
}

pub fn info_json(ds: &LeRobotDataset) -> serde_json::Value {
    let mut per_task: BTreeMap<String, (usize, usize)> = BTreeMap::new();
    for e in &ds.episodes {
        for t in &e.tasks {
            let x = per_task.entry(t.clone()).or_default();
            x.0 += 1;
            x.1 += e.length;
        }
    }
    serde_json::json!({
        "root": ds.root.display().to_string(),
        "codebase_version": ds.info.codebase_version,
        "robot_type": ds.info.robot_type,
        "fps": ds.info.fps,
        "episodes": ds.episodes.len(),
        "frames": ds.num_frames(),
        "tasks": per_task.iter().map(|(t, (e, f))| serde_json::json!({"task": t, "episodes": e, "frames": f})).collect::<Vec<_>>(),
        "features": ds.info.feature_list().unwrap_or_default().iter().map(|(n, f)| serde_json::json!({"name": n, "dtype": f.dtype, "shape": f.shape})).collect::<Vec<_>>(),
    })
}

pub fn print_info(ds: &LeRobotDataset) {
    let v = info_json(ds);
    println!("dataset   {}", ds.root.display());
    println!(
        "version   {}  robot {}  fps {}",
        ds.info.codebase_version,
        ds.info.robot_type.as_deref().unwrap_or("-"),
        ds.info.fps
    );
    println!("episodes  {}  frames {}", ds.episodes.len(), ds.num_frames());
    println!("tasks");
    for t in v["tasks"].as_array().into_iter().flatten() {
        println!("  {:>4} episodes {:>6} frames  {}", t["episodes"], t["frames"], t["task"].as_str().unwrap_or(""));
    }
    println!("features");
    for (n, f) in ds.info.feature_list().unwrap_or_default() {
        println!("  {:<32} {:<8} {:?}", n, f.dtype, f.shape);
    }
}
