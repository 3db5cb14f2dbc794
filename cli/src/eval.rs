//! `unimpa eval`: runs a deploy graph under dora with a checkpoint and
//! prints the success table per task (and writes it as JSON).

use crate::{dora, graph};
use anyhow::{bail, Context};
use indicatif::{ProgressBar, ProgressStyle};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

#[derive(Debug, Clone)]
pub struct EvalArgs {
    pub graph: PathBuf,
    /// Policy run directory; `None` for graphs without a policy (e.g. nn-copy), whose
    /// shapes and statistics then come from the graph file or `set`.
    pub checkpoint: Option<PathBuf>,
    pub tasks: String,
    pub episodes: usize,
    pub seed: u64,
    pub max_steps: Option<usize>,
    pub json: Option<PathBuf>,
    /// Extra env overrides `KEY=VALUE`, applied to every node that has the key.
    pub set: Vec<String>,
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct TaskResult {
    pub episodes: usize,
    pub successes: usize,
    pub success_rate: f64,
    /// Wilson score 95% interval of the success rate.
    pub ci95: [f64; 2],
    pub mean_steps: f64,
    /// Median over the failed episodes of how far they ended from success (metres,
    /// the sim's `final_distance`: hand to goal for reach, object to goal for push
    /// and pick-place); `None` without failures or without the field.
    pub failure_distance_median: Option<f64>,
}

/// Wilson score interval of `k` successes in `n` trials at normal quantile `z`
/// (1.96 for 95%): unlike the normal approximation it stays inside [0, 1] and
/// is not empty at 0% or 100%.
pub fn wilson(k: usize, n: usize, z: f64) -> [f64; 2] {
    if n == 0 {
        return [0.0, 1.0];
    }
    let (n, p) = (n as f64, k as f64 / n as f64);
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    [(centre - half).max(0.0), (centre + half).min(1.0)]
}

/// The average over tasks and its 95% interval (Wilson on all episodes pooled,
/// which is the average when every task has the same number of episodes).
pub fn average(per: &BTreeMap<String, TaskResult>) -> (f64, [f64; 2]) {
    if per.is_empty() {
        return (0.0, [0.0, 1.0]);
    }
    let avg = per.values().map(|e| e.success_rate).sum::<f64>() / per.len() as f64;
    let (k, n) = per.values().fold((0, 0), |(k, n), e| (k + e.successes, n + e.episodes));
    (avg, wilson(k, n, 1.96))
}

pub fn summarize(rows: &[serde_json::Value]) -> (BTreeMap<String, TaskResult>, f64) {
    let mut per: BTreeMap<String, TaskResult> = BTreeMap::new();
    let mut missed: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for r in rows {
        let task = r.get("task").and_then(|t| t.as_str()).unwrap_or("?").to_string();
        let success = r.get("success").and_then(|s| s.as_bool()).unwrap_or(false);
        if let Some(d) = r.get("final_distance").and_then(|d| d.as_f64()).filter(|d| d.is_finite() && !success) {
            missed.entry(task.clone()).or_default().push(d);
        }
        let e = per.entry(task).or_default();
        e.episodes += 1;
        e.successes += usize::from(success);
        e.mean_steps += r.get("steps").and_then(|s| s.as_f64()).unwrap_or(0.0);
    }
    for (task, mut d) in missed {
        d.sort_by(f64::total_cmp);
        let m = d.len() / 2;
        let median = if d.len() % 2 == 1 { d[m] } else { 0.5 * (d[m - 1] + d[m]) };
        if let Some(e) = per.get_mut(&task) {
            e.failure_distance_median = Some(median);
        }
    }
    for e in per.values_mut() {
        e.success_rate = e.successes as f64 / e.episodes.max(1) as f64;
        e.ci95 = wilson(e.successes, e.episodes, 1.96);
        e.mean_steps /= e.episodes.max(1) as f64;
    }
    let (avg, _) = average(&per);
    (per, avg)
}

fn read_rows(path: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(path).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect()
}

/// One finished episode as a progress line: `episode 3/50 reach: success in 63 steps (41 s)`.
fn episode_line(row: &serde_json::Value, n: usize, total: usize, elapsed: Duration) -> String {
    let task = row.get("task").and_then(|t| t.as_str()).unwrap_or("?");
    let ok = row.get("success").and_then(|s| s.as_bool()) == Some(true);
    let steps = row.get("steps").and_then(|s| s.as_u64()).map(|s| format!(" in {s} steps")).unwrap_or_default();
    format!("episode {n}/{total} {task}: {}{steps} ({:.0} s)", if ok { "success" } else { "failure" }, elapsed.as_secs_f64())
}

/// Writes the graph `unimpa eval` runs (paths absolute, the checkpoint's
/// shapes, the run's tasks/episodes/seed, `--set` overrides) to
/// `work/eval.yml`; returns its path and the canonical checkpoint.
pub fn derive_eval_graph(a: &EvalArgs, work: &Path, results: &Path) -> anyhow::Result<(PathBuf, Option<PathBuf>)> {
    let ckpt = match &a.checkpoint {
        Some(c) => {
            if !c.join("config.yml").is_file() {
                bail!(
                    "--checkpoint {}: not a trained run (expected a directory with config.yml, stats.json and \
                     checkpoint/ from `unimpa train`; the shipped ones are checkpoints/small, checkpoints/small-mw100 \
                     and checkpoints/unimpa-small-pix)",
                    c.display()
                );
            }
            Some(c.canonicalize().with_context(|| format!("--checkpoint {}", c.display()))?)
        }
        None => None,
    };
    let tasks: Vec<&str> = a.tasks.split(',').map(str::trim).filter(|t| !t.is_empty()).collect();
    if tasks.is_empty() || a.episodes == 0 {
        bail!("--tasks and --episodes: expected at least one task and one episode");
    }
    let reg = graph::Registry::builtin();
    let diags = graph::check_file(&a.graph, &reg);
    let errors: Vec<String> = diags.iter().filter(|d| d.level == graph::Level::Error).map(|d| d.to_string()).collect();
    if !errors.is_empty() {
        bail!("{} does not check:\n{}", a.graph.display(), errors.join("\n"));
    }
    let text = std::fs::read_to_string(&a.graph).with_context(|| a.graph.display().to_string())?;
    let dir = a.graph.parent().map(Path::to_path_buf).unwrap_or_default();
    std::fs::create_dir_all(work)?;
    let mut overrides: Vec<(String, String)> = vec![
        ("TASKS".into(), tasks.join(",")),
        ("EPISODES_PER_TASK".into(), a.episodes.to_string()),
        ("SEED".into(), a.seed.to_string()),
        ("RESULTS".into(), results.to_string_lossy().into()),
    ];
    if let Some(ckpt) = &ckpt {
        let run_cfg = crate::policy::run_config(ckpt)?;
        overrides.push(("CHECKPOINT".into(), ckpt.to_string_lossy().into()));
        overrides.push(("STATS".into(), ckpt.join(unimpa_model::run::files::STATS).to_string_lossy().into()));
        // Shapes come from the checkpoint: the graph's CHUNK/ACTION_DIM/STATE_DIM follow it.
        let m = &run_cfg.model;
        overrides.push(("CHUNK".into(), m.chunk.to_string()));
        overrides.push(("ACTION_DIM".into(), m.action_dim.to_string()));
        overrides.push(("STATE_DIM".into(), m.state_dim.to_string()));
        if let Some(r) = env_values(&text, "REPLAN_STEPS").into_iter().filter_map(|v| v.parse::<usize>().ok()).max() {
            if r > m.chunk {
                tracing::warn!("REPLAN_STEPS {r} > the checkpoint's chunk {}: re-planning every {} steps", m.chunk, m.chunk);
                overrides.push(("REPLAN_STEPS".into(), m.chunk.to_string()));
            }
        }
    }
    for kv in &a.set {
        let (k, v) = kv.split_once('=').with_context(|| format!("--set {kv}: expected KEY=VALUE"))?;
        // The run's own keys: an override would change the episodes the evaluation waits for
        // and counts (`--set TASKS=reach` ran 20 episodes and then failed waiting for 100).
        if let Some(flag) = own_flag(k.trim()) {
            bail!("--set {kv}: the evaluation sets {} itself; use {flag} instead", k.trim());
        }
        if !has_env_key(&text, k.trim()) {
            // A warning, not an error: callers such as the experiment runner pass one set of keys
            // to graphs with and without the nodes that read them.
            tracing::warn!("--set {kv}: no node of {} has env key '{}'; it changes nothing", a.graph.display(), k.trim());
        }
        overrides.push((k.trim().to_string(), v.to_string()));
    }
    if let Some(m) = a.max_steps {
        overrides.push(("MAX_STEPS".into(), m.to_string()));
    }
    let derived = graph::derive_graph(&text, &dir, &dora::bin_dirs(), &overrides).map_err(|e| anyhow::anyhow!(e))?;
    let gpath = work.join("eval.yml");
    std::fs::write(&gpath, derived)?;
    Ok((gpath, ckpt))
}

pub fn eval(a: &EvalArgs) -> anyhow::Result<serde_json::Value> {
    let work = std::env::temp_dir().join(format!("unimpa-eval-{}", std::process::id()));
    let results = work.join("results.jsonl");
    let (gpath, ckpt) = derive_eval_graph(a, &work, &results)?;
    // Outside the venv: say so, and leave no work directory behind.
    if let Err(e) = dora::dora_exe() {
        let _ = std::fs::remove_dir_all(&work);
        return Err(e);
    }
    let total = a.tasks.split(',').filter(|t| !t.trim().is_empty()).count() * a.episodes;
    let log = work.join("dora.log");
    tracing::info!(graph = %gpath.display(), log = %log.display(), checkpoint = ?ckpt, "starting closed-loop evaluation");
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} episodes {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let t0 = Instant::now();
    let mut child = dora::spawn_run(&gpath, &work, &log)?;
    // Without a terminal (a log file, CI, a pipe) indicatif draws nothing: one line per
    // finished episode instead, so the first result shows as soon as it exists.
    let mut printed = 0;
    let status = loop {
        let done = child.try_wait()?;
        let rows = read_rows(&results);
        let ok = rows.iter().filter(|r| r.get("success").and_then(|s| s.as_bool()) == Some(true)).count();
        bar.set_position(rows.len() as u64);
        bar.set_message(format!("{ok} succeeded"));
        if bar.is_hidden() {
            for r in rows.iter().skip(printed) {
                printed += 1;
                eprintln!("{}", episode_line(r, printed, total, t0.elapsed()));
            }
        }
        if let Some(s) = done {
            break s;
        }
        std::thread::sleep(Duration::from_millis(250));
    };
    bar.finish_and_clear();
    let rows = read_rows(&results);
    if !status.success() || rows.len() < total {
        bail!(
            "dora run ended ({status}) after {} of {total} episodes; last lines of {}:\n{}",
            rows.len(),
            log.display(),
            dora::tail(&log, 40)
        );
    }
    let (per, avg) = summarize(&rows);
    let (_, avg_ci) = average(&per);
    print!("{}", table(&per, a.seed));
    // What the memory returned over the run (graphs with an action-prior node): issue M item 5.
    let log_text = std::fs::read_to_string(&log).unwrap_or_default();
    let prior = dora::summary_line(&log_text, "prior summary").filter(|m| m.contains_key("plans"));
    if let Some(m) = &prior {
        let g = |k: &str| m.get(k).copied().unwrap_or(f64::NAN);
        println!(
            "action prior: {} plans, best-match similarity mean {:.3}, 10th percentile {:.3}, min {:.3}",
            g("plans"),
            g("similarity_mean"),
            g("similarity_p10"),
            g("similarity_min")
        );
    }
    let json = serde_json::json!({
        "graph": a.graph.display().to_string(),
        "checkpoint": ckpt.as_ref().map(|c| c.display().to_string()),
        "set": a.set,
        "seed": a.seed,
        "episodes_per_task": a.episodes,
        "tasks": per,
        "average_success": avg,
        "average_ci95": avg_ci,
        "wall_s": t0.elapsed().as_secs_f64(),
        "prior": prior,
        "episodes": rows,
    });
    if let Some(p) = &a.json {
        std::fs::write(p, serde_json::to_string_pretty(&json)?).with_context(|| p.display().to_string())?;
        println!("wrote {}", p.display());
    }
    let _ = std::fs::remove_dir_all(&work);
    Ok(json)
}

/// The success table `unimpa eval` prints: per task the success rate with its
/// Wilson 95% interval, the mean episode length and where the failures ended
/// (median distance from success), then the average.
pub fn table(per: &BTreeMap<String, TaskResult>, seed: u64) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "| task (seed {seed:<3})          | episodes | success | 95% interval | mean steps | failures end at |");
    let _ = writeln!(s, "|-------------------------|---------:|--------:|-------------:|-----------:|----------------:|");
    let cm = |d: Option<f64>| d.map_or("-".to_string(), |d| format!("{:.1} cm", 100.0 * d));
    let pct = |ci: [f64; 2]| format!("{:.0}-{:.0}%", 100.0 * ci[0], 100.0 * ci[1]);
    for (t, r) in per {
        let _ = writeln!(
            s,
            "| {t:<23} | {:>8} | {:>6.0}% | {:>12} | {:>10.1} | {:>15} |",
            r.episodes,
            100.0 * r.success_rate,
            pct(r.ci95),
            r.mean_steps,
            cm(r.failure_distance_median)
        );
    }
    let (avg, ci) = average(per);
    let n: usize = per.values().map(|r| r.episodes).sum();
    let steps = per.values().map(|r| r.mean_steps * r.episodes as f64).sum::<f64>() / n.max(1) as f64;
    let _ = writeln!(s, "| {:<23} | {n:>8} | {:>6.1}% | {:>12} | {steps:>10.1} | {:>15} |", "average", 100.0 * avg, pct(ci), "");
    s
}

/// The command-line flag that sets sim env key `key`, for the keys `unimpa eval` sets itself.
fn own_flag(key: &str) -> Option<&'static str> {
    match key {
        "TASKS" => Some("--tasks"),
        "EPISODES_PER_TASK" => Some("--episodes"),
        "SEED" => Some("--seed"),
        "MAX_STEPS" => Some("--max-steps"),
        "RESULTS" => Some("--json (the results file is the evaluation's own)"),
        _ => None,
    }
}

/// Whether any node of a graph file has env key `key`.
fn has_env_key(text: &str, key: &str) -> bool {
    let Ok(doc) = serde_yaml::from_str::<serde_yaml::Value>(text) else { return false };
    let nodes = doc.get("nodes").and_then(|n| n.as_sequence()).cloned().unwrap_or_default();
    nodes.iter().any(|n| n.get("env").and_then(|e| e.get(key)).is_some())
}

/// Every value of env key `key` in a graph file (as strings).
fn env_values(text: &str, key: &str) -> Vec<String> {
    let Ok(doc) = serde_yaml::from_str::<serde_yaml::Value>(text) else { return Vec::new() };
    let nodes = doc.get("nodes").and_then(|n| n.as_sequence()).cloned().unwrap_or_default();
    nodes
        .iter()
        .filter_map(|n| n.get("env")?.get(key).cloned())
        .filter_map(|v| match v {
            serde_yaml::Value::String(s) => Some(s),
            serde_yaml::Value::Number(n) => Some(n.to_string()),
            _ => None,
        })
        .collect()
}

/// `unimpa eval curve`: success-vs-training-steps of one or more runs from
/// `scripts/success_curve.sh`'s `runs/curve/<name>.jsonl` (plus extra
/// `STEP:FILE` points from earlier evals, e.g. the shipped run's final
/// `eval.json`): a table, and a PNG with one line per run (blue, red, green,
/// ...; x = steps, y = average success, the axes carry no text).
pub fn curve(runs: &[String], out: Option<&Path>) -> anyhow::Result<()> {
    let mut series: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    for r in runs {
        let (name, spec) =
            r.split_once('=').with_context(|| format!("--run {r}: expected NAME=FILE.jsonl[,STEP:EVAL.json...]"))?;
        let mut pts: Vec<(f64, f64)> = Vec::new();
        for part in spec.split(',') {
            if let Some((step, file)) = part.split_once(':') {
                let step: f64 = step.parse().with_context(|| format!("--run {r}: step '{step}' is not a number"))?;
                let v: serde_json::Value =
                    serde_json::from_str(&std::fs::read_to_string(file).with_context(|| file.to_string())?)
                        .with_context(|| file.to_string())?;
                let avg = v["average_success"].as_f64().with_context(|| format!("{file}: no average_success"))?;
                pts.push((step, avg));
            } else {
                for (i, l) in std::fs::read_to_string(part).with_context(|| part.to_string())?.lines().enumerate() {
                    let v: serde_json::Value = serde_json::from_str(l).with_context(|| format!("{part}:{}", i + 1))?;
                    match (v["step"].as_f64(), v["average_success"].as_f64()) {
                        (Some(s), Some(a)) => pts.push((s, a)),
                        _ => bail!("{part}:{}: expected {{\"step\", \"average_success\"}}", i + 1),
                    }
                }
            }
        }
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        pts.dedup_by(|a, b| a.0 == b.0);
        series.push((name.to_string(), pts));
    }
    let steps: std::collections::BTreeSet<u64> = series.iter().flat_map(|(_, p)| p.iter().map(|x| x.0 as u64)).collect();
    println!("| run | {} |", steps.iter().map(|s| format!("step {s}")).collect::<Vec<_>>().join(" | "));
    println!("|---|{}", "---:|".repeat(steps.len()));
    for (name, pts) in &series {
        let cells: Vec<String> = steps
            .iter()
            .map(|s| pts.iter().find(|p| p.0 as u64 == *s).map_or("".to_string(), |p| format!("{:.0}%", 100.0 * p.1)))
            .collect();
        println!("| {name} | {} |", cells.join(" | "));
    }
    if let Some(path) = out {
        let colours = [unimpa_plot::BLUE, unimpa_plot::RED, unimpa_plot::GREEN];
        let lines: Vec<_> = series.iter().zip(colours.iter().cycle()).map(|((_, p), c)| (p.clone(), *c)).collect();
        unimpa_plot::lines(path, &lines, (0.0, 1.0))?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episode_line_reads_the_sims_results_row() {
        let row = serde_json::json!({"task": "reach", "success": true, "steps": 63, "seed": 7});
        assert_eq!(episode_line(&row, 3, 50, Duration::from_millis(40_600)), "episode 3/50 reach: success in 63 steps (41 s)");
        // A failed episode, and a row without the optional fields, still make a line.
        let row = serde_json::json!({"task": "push", "success": false, "steps": 200});
        assert_eq!(episode_line(&row, 1, 5, Duration::ZERO), "episode 1/5 push: failure in 200 steps (0 s)");
        assert_eq!(episode_line(&serde_json::json!({}), 2, 2, Duration::ZERO), "episode 2/2 ?: failure (0 s)");
    }

    #[test]
    fn wilson_interval_matches_known_values() {
        // Reference values of the Wilson score interval at z = 1.96.
        let close = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).abs() < 5e-4 && (a[1] - b[1]).abs() < 5e-4;
        assert!(close(wilson(5, 10, 1.96), [0.2366, 0.7634]), "{:?}", wilson(5, 10, 1.96));
        assert!(close(wilson(0, 10, 1.96), [0.0, 0.2775]), "{:?}", wilson(0, 10, 1.96));
        assert!(close(wilson(10, 10, 1.96), [0.7225, 1.0]), "{:?}", wilson(10, 10, 1.96));
        assert!(close(wilson(45, 50, 1.96), [0.7864, 0.9565]), "{:?}", wilson(45, 50, 1.96));
        // More episodes, a narrower interval around the same rate.
        let (a, b) = (wilson(10, 20, 1.96), wilson(100, 200, 1.96));
        assert!(b[1] - b[0] < a[1] - a[0]);
        assert_eq!(wilson(0, 0, 1.96), [0.0, 1.0]);
    }

    #[test]
    fn set_refuses_the_keys_the_evaluation_sets_itself() {
        let work = std::env::temp_dir().join(format!("unimpa-eval-set-test-{}", std::process::id()));
        let graph = Path::new(env!("CARGO_MANIFEST_DIR")).join("graphs/deploy/metaworld-nn-copy.yml");
        let args = |set: &str| EvalArgs {
            graph: graph.clone(),
            checkpoint: None,
            tasks: "reach,push".into(),
            episodes: 2,
            seed: 1,
            max_steps: None,
            json: None,
            set: vec![set.to_string()],
        };
        for (kv, flag) in [("TASKS=reach", "--tasks"), ("SEED=3", "--seed"), ("EPISODES_PER_TASK=5", "--episodes")] {
            let err = derive_eval_graph(&args(kv), &work, &work.join("r.jsonl")).unwrap_err().to_string();
            assert!(err.contains(kv) && err.contains(flag), "{err}");
        }
        // Another key still goes through, into the derived graph.
        let (g, _) = derive_eval_graph(&args("IMAGE_SIZE=96"), &work, &work.join("r.jsonl")).unwrap();
        let text = std::fs::read_to_string(g).unwrap();
        assert!(text.contains("TASKS: reach,push") && text.contains("96"), "{text}");
        let _ = std::fs::remove_dir_all(&work);
    }

    #[test]
    fn summary_has_rates_intervals_and_steps() {
        let rows: Vec<serde_json::Value> = (0..10)
            .map(|i| {
                let d = if i < 3 { 0.049 } else { 0.06 + 0.01 * i as f64 };
                serde_json::json!({"task": "reach", "success": i < 3, "steps": if i < 3 { 50 } else { 200 }, "final_distance": d})
            })
            .chain((0..10).map(|_| serde_json::json!({"task": "push", "success": true, "steps": 80})))
            .collect();
        let (per, avg) = summarize(&rows);
        assert!((avg - 0.65).abs() < 1e-12);
        assert_eq!(per["reach"].successes, 3);
        assert!((per["reach"].mean_steps - 155.0).abs() < 1e-12);
        // The 7 failures ended at 9..15 cm: median 12 cm; successes do not count, push has no field.
        assert!((per["reach"].failure_distance_median.unwrap() - 0.12).abs() < 1e-12);
        assert_eq!(per["push"].failure_distance_median, None);
        assert_eq!(per["push"].ci95, wilson(10, 10, 1.96));
        let (_, ci) = average(&per);
        assert_eq!(ci, wilson(13, 20, 1.96));
        let t = table(&per, 1);
        assert!(t.contains("| reach") && t.contains("30%") && t.contains("65.0%") && t.contains("(seed 1"), "{t}");
        assert!(t.contains("12.0 cm"), "{t}");
    }
}
