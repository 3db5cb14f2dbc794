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

pub struct GenerateArgs {
    pub tasks: String,
    pub episodes_per_task: usize,
    pub image_size: usize,
    pub out: PathBuf,
    pub seed: u64,
    pub max_steps: usize,
    pub graph: Option<PathBuf>,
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
    let (text, dir) = match &a.graph {
        Some(g) => (
            std::fs::read_to_string(g).with_context(|| format!("{}", g.display()))?,
            g.parent().map(Path::to_path_buf).unwrap_or_default(),
        ),
        None => (GENERATE_GRAPH.to_string(), repo_root().join("graphs/data")),
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("{}", a.out.display()))?;
    let out_abs = a.out.canonicalize()?;
    let overrides: Vec<(String, String)> = vec![
        ("TASKS".into(), tasks.join(",")),
        ("EPISODES_PER_TASK".into(), a.episodes_per_task.to_string()),
        ("IMAGE_SIZE".into(), a.image_size.to_string()),
        ("SEED".into(), a.seed.to_string()),
        ("MAX_STEPS".into(), a.max_steps.to_string()),
        ("OUT".into(), out_abs.to_string_lossy().to_string()),
        ("RESULTS".into(), out_abs.join("sim_episodes.jsonl").to_string_lossy().to_string()),
    ];
    let derived = graph::derive_graph(&text, &dir, &dora::bin_dirs(), &overrides).map_err(|e| anyhow::anyhow!(e))?;
    let work = std::env::temp_dir().join(format!("unimpa-generate-{}", std::process::id()));
    std::fs::create_dir_all(&work)?;
    let gpath = work.join("generate.yml");
    std::fs::write(&gpath, derived)?;
    let log = work.join("dora.log");
    tracing::info!(graph = %gpath.display(), log = %log.display(), "starting demonstration graph");

    let total = (tasks.len() * a.episodes_per_task) as u64;
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} episodes {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut child = dora::spawn_run(&gpath, &work, &log)?;
    let gen_log = out_abs.join("generation.jsonl");
    let status = loop {
        if let Some(s) = child.try_wait()? {
            break s;
        }
        let (done, kept) = count_generation(&gen_log);
        bar.set_position(done as u64);
        bar.set_message(format!("kept {kept}"));
        std::thread::sleep(Duration::from_millis(250));
    };
    let (done, kept) = count_generation(&gen_log);
    bar.set_position(done as u64);
    bar.finish_and_clear();
    if !status.success() {
        bail!("dora run failed ({status}); last lines of {}:\n{}", log.display(), dora::tail(&log, 30));
    }
    if !out_abs.join("meta/info.json").exists() {
        bail!("the recorder wrote no dataset; see {}:\n{}", log.display(), dora::tail(&log, 30));
    }
    println!("{} episodes run, {kept} kept, {} dropped (failed or incomplete demonstrations)", done, done - kept);
    if kept == 0 {
        bail!(
            "no demonstration succeeded, so {} holds no episodes: raise --max-steps (now {}) or check the expert's log {}",
            out_abs.display(),
            a.max_steps,
            log.display()
        );
    }
    let ds = LeRobotDataset::open(&out_abs)?;
    print_info(&ds);
    // The derived graph and dora's logs are kept only when something failed.
    let _ = std::fs::remove_dir_all(&work);
    Ok(())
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
