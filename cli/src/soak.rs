//! `unimpa soak`: a long closed-loop run of a deploy graph, watched (issue J
//! item 4). While `dora run` drives the episodes, the resident memory of every
//! process of the graph (the daemon and each node) is sampled from `/proc`
//! every few seconds; at the end the broker's plan accounting (its `broker
//! summary` log line), the episodes completed, the nodes that failed and the
//! bank's growth are put next to the RSS growth after warm-up. Online memory
//! growth appends to a copy of the bank in the output directory, never to the
//! shipped file.

use crate::eval::{self, EvalArgs};
use anyhow::{bail, Context};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub struct SoakArgs {
    pub eval: EvalArgs,
    /// Seconds between RSS samples.
    pub every_s: f64,
    /// Samples before this many seconds are warm-up (models loading, first episode).
    pub warmup_s: f64,
    /// The bank the graph grows (`BANK`), copied into `out` first; None: the graph has no bank.
    pub bank: Option<PathBuf>,
    pub out: PathBuf,
}

/// Resident set size of a process in bytes, from `/proc/PID/status`.
pub fn rss_bytes(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

/// The processes of the graph: `(node, pid)` for every process whose command
/// line holds a node's path, plus the `dora run` process itself (`daemon`).
fn graph_processes(nodes: &[(String, String)], daemon: u32) -> Vec<(String, u32)> {
    let mut out = vec![("daemon".to_string(), daemon)];
    let Ok(dir) = std::fs::read_dir("/proc") else { return out };
    for e in dir.flatten() {
        let Some(pid) = e.file_name().to_str().and_then(|s| s.parse::<u32>().ok()) else { continue };
        if pid == daemon {
            continue;
        }
        let Ok(cmd) = std::fs::read(format!("/proc/{pid}/cmdline")) else { continue };
        let cmd = String::from_utf8_lossy(&cmd).replace('\0', " ");
        if let Some((id, _)) = nodes.iter().find(|(_, path)| cmd.contains(path.as_str())) {
            out.push((id.clone(), pid));
        }
    }
    out.sort();
    out
}

/// `(id, path)` of every node of a derived (absolute-path) graph.
fn graph_nodes(graph: &Path) -> anyhow::Result<Vec<(String, String)>> {
    let text = std::fs::read_to_string(graph).with_context(|| graph.display().to_string())?;
    let nodes = crate::graph::parse_graph(&text).map_err(|e| anyhow::anyhow!("{}: {e}", graph.display()))?;
    Ok(nodes.into_iter().filter_map(|n| Some((n.id, n.path?))).collect())
}

/// The numbers of the broker's `broker summary` line in a dora log.
pub fn broker_summary(log: &str) -> Option<BTreeMap<String, u64>> {
    let m = crate::dora::summary_line(log, "broker summary")?;
    let m: BTreeMap<String, u64> =
        m.into_iter().filter(|(_, v)| *v >= 0.0 && v.fract() == 0.0).map(|(k, v)| (k, v as u64)).collect();
    m.contains_key("plan_requests").then_some(m)
}

/// Per node: RSS at the first sample after warm-up, the last, the peak (bytes).
#[derive(Debug, Clone, serde::Serialize)]
pub struct Growth {
    pub after_warmup: u64,
    pub last: u64,
    pub peak: u64,
    pub growth_pct: f64,
}

/// Growth after warm-up of each node's RSS from `(t_s, node, rss)` samples.
pub fn growth(samples: &[(f64, String, u64)], warmup_s: f64) -> BTreeMap<String, Growth> {
    let mut by: BTreeMap<String, Vec<(f64, u64)>> = BTreeMap::new();
    for (t, n, r) in samples {
        by.entry(n.clone()).or_default().push((*t, *r));
    }
    by.into_iter()
        .filter_map(|(n, v)| {
            let first = v.iter().find(|(t, _)| *t >= warmup_s)?.1;
            let last = v.last()?.1;
            let peak = v.iter().map(|x| x.1).max()?;
            Some((
                n,
                Growth {
                    after_warmup: first,
                    last,
                    peak,
                    growth_pct: 100.0 * (last as f64 - first as f64) / first.max(1) as f64,
                },
            ))
        })
        .collect()
}

pub fn soak(a: &SoakArgs) -> anyhow::Result<serde_json::Value> {
    std::fs::create_dir_all(&a.out).with_context(|| a.out.display().to_string())?;
    let out = std::path::absolute(&a.out)?;
    let work = out.join("run");
    std::fs::create_dir_all(&work)?;
    let mut ev = a.eval.clone();
    let bank_copy = out.join("bank.umb");
    let bank_start = match &a.bank {
        Some(b) => {
            let head = unimpa_model::bank::Bank::open_action_side(b)?;
            if head.header.layout.views == 0 {
                bail!(
                    "--bank {}: an action-side export (`memory deploy-bank`), which online growth cannot append to; \
                     pass the full bank, e.g. data/mw100/features/bank-memory-small.umb from `bash scripts/unimpa_data.sh data/mw100`",
                    b.display()
                );
            }
            drop(head);
            std::fs::copy(b, &bank_copy)
                .with_context(|| format!("copying the bank {} to {}", b.display(), bank_copy.display()))?;
            ev.set.push(format!("BANK={}", bank_copy.display()));
            Some(unimpa_model::bank::Bank::open_action_side(&bank_copy)?.len())
        }
        None => None,
    };
    let results = work.join("results.jsonl");
    let _ = std::fs::remove_file(&results);
    let (gpath, _) = eval::derive_eval_graph(&ev, &work, &results)?;
    let nodes = graph_nodes(&gpath)?;
    let log = work.join("dora.log");
    let total = ev.tasks.split(',').filter(|t| !t.trim().is_empty()).count() * ev.episodes;
    tracing::info!(graph = %gpath.display(), log = %log.display(), episodes = total, "soak run");
    let mut csv = std::fs::File::create(out.join("rss.csv"))?;
    writeln!(csv, "t_s,node,pid,rss_bytes")?;
    let mut samples: Vec<(f64, String, u64)> = Vec::new();
    let t0 = Instant::now();
    let mut child = crate::dora::spawn_run(&gpath, &work, &log)?;
    let mut next = 0.0;
    let status = loop {
        if let Some(s) = child.try_wait()? {
            break s;
        }
        let t = t0.elapsed().as_secs_f64();
        if t >= next {
            for (node, pid) in graph_processes(&nodes, child.id()) {
                if let Some(r) = rss_bytes(pid) {
                    writeln!(csv, "{t:.1},{node},{pid},{r}")?;
                    samples.push((t, node, r));
                }
            }
            csv.flush()?;
            let done = std::fs::read_to_string(&results).map(|s| s.lines().count()).unwrap_or(0);
            tracing::info!(t_s = t as u64, episodes = done, of = total, "soak");
            next = t + a.every_s;
        }
        std::thread::sleep(Duration::from_millis(250));
    };
    let wall = t0.elapsed().as_secs_f64();
    let log_text = std::fs::read_to_string(&log).unwrap_or_default();
    let rows: Vec<serde_json::Value> =
        std::fs::read_to_string(&results).unwrap_or_default().lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let failed = failures_in_log(&log_text);
    let plans = broker_summary(&log_text);
    let g = growth(&samples, a.warmup_s);
    let bank_end = if bank_start.is_some() { Some(unimpa_model::bank::Bank::open_action_side(&bank_copy)?) } else { None };
    let bank_growth = match (&bank_end, bank_start) {
        (Some(b), Some(s)) => {
            let added = b.len().saturating_sub(s);
            let per = b.header.layout.payload_len();
            // What the action prior holds per entry (its action side, with the vectors'
            // spare capacity): its share of the growth.
            let held = b.held_bytes() / b.len().max(1);
            Some(serde_json::json!({"entries_start": s, "entries_end": b.len(), "entries_added": added,
                "entry_bytes": per, "bytes_added": added * per,
                "action_side_held_bytes_per_entry": held, "action_side_bytes_added": added * held}))
        }
        _ => None,
    };
    let (per, avg) = eval::summarize(&rows);
    let summary = serde_json::json!({
        "graph": a.eval.graph.display().to_string(),
        "episodes_expected": total,
        "episodes_completed": rows.len(),
        "average_success": avg,
        "tasks": per,
        "dora_exit": status.to_string(),
        "wall_s": wall,
        "plans": plans,
        "rss_after_warmup": g,
        "bank": bank_growth,
        "failures_in_log": failed,
    });
    std::fs::write(out.join("summary.json"), serde_json::to_string_pretty(&summary)?)?;
    // RSS over time, one line per node (MB); no text on the axes (the table names them).
    let mut by: BTreeMap<String, Vec<(f64, f64)>> = BTreeMap::new();
    for (t, n, r) in &samples {
        by.entry(n.clone()).or_default().push((*t, *r as f64 / 1e6));
    }
    let palette = [
        unimpa_plot::RGBColor(31, 119, 180),
        unimpa_plot::RGBColor(255, 127, 14),
        unimpa_plot::RGBColor(44, 160, 44),
        unimpa_plot::RGBColor(214, 39, 40),
        unimpa_plot::RGBColor(148, 103, 189),
        unimpa_plot::RGBColor(140, 86, 75),
        unimpa_plot::RGBColor(227, 119, 194),
        unimpa_plot::RGBColor(127, 127, 127),
        unimpa_plot::RGBColor(188, 189, 34),
        unimpa_plot::RGBColor(23, 190, 207),
    ];
    let peak = samples.iter().map(|s| s.2).max().unwrap_or(1) as f64 / 1e6;
    let lines: Vec<_> = by.values().cloned().zip(palette.iter().cycle().copied()).collect();
    unimpa_plot::lines(&out.join("rss.png"), &lines, (0.0, peak * 1.1))?;
    println!("| node (line colour order) | RSS after warm-up MB | last MB | peak MB | growth |");
    println!("|---|---:|---:|---:|---:|");
    for (n, x) in &g {
        println!(
            "| {n} | {:.1} | {:.1} | {:.1} | {:+.1}% |",
            x.after_warmup as f64 / 1e6,
            x.last as f64 / 1e6,
            x.peak as f64 / 1e6,
            x.growth_pct
        );
    }
    println!("episodes {} of {total}, success {:.1}%, plans {:?}, bank {:?}", rows.len(), 100.0 * avg, plans, bank_growth);
    println!("wrote {}/summary.json, rss.csv, rss.png", out.display());
    if !status.success() || rows.len() < total {
        bail!("dora run ended ({status}) after {} of {total} episodes; log {}", rows.len(), log.display());
    }
    Ok(summary)
}

/// The log lines that report a failure (a node that exited with an error, a failed input
/// handler, a panic), at most 20. Every node's closing `node finished accepted=.. rejected=..
/// failed={..}` line counts only when its `failed` map is not empty.
fn failures_in_log(log: &str) -> Vec<String> {
    log.lines()
        .map(crate::dora::strip_ansi)
        .filter(|l| {
            let summary_without_failures = l.contains("node finished") && l.contains("failed={}");
            l.contains("panicked")
                || (l.contains("failed") && (l.contains("exited") || l.contains("node")) && !summary_without_failures)
        })
        .take(20)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_clean_node_summary_is_not_a_failure_but_a_failed_input_is() {
        let log = "\
01:07:44 stdout safety: INFO node{name=safety-envelope}: node finished accepted={\"action\": 7418} rejected={} failed={}
01:07:44 stdout sim: INFO node{name=x}: node finished accepted={\"a\": 3} rejected={} failed={\"a\": 1}
19:25:02 stdout memory-writer: ERROR node{name=memory-writer}: input handler failed: episode 93
thread 'main' panicked at src/main.rs:1:1
01:07:45 stdout broker: INFO broker summary plan_requests=3";
        let f = failures_in_log(log);
        assert_eq!(f.len(), 3, "{f:?}");
        assert!(f[0].contains("failed={\"a\": 1}") && f[1].contains("input handler failed") && f[2].contains("panicked"));
    }

    #[test]
    fn broker_summary_is_read_from_a_coloured_log_line() {
        let line = "broker: \x1b[2m2026\x1b[0m \x1b[32m INFO\x1b[0m \x1b[3mplan_requests\x1b[0m\x1b[2m=\x1b[0m120 \x1b[3mchunks\x1b[0m\x1b[2m=\x1b[0m120 answered=119 reasked=0 dropped=0 open=1 broker summary";
        let m = broker_summary(&format!("x\n{line}\ny\n")).unwrap();
        assert_eq!(m["plan_requests"], 120);
        assert_eq!(m["answered"], 119);
        assert_eq!(m["open"], 1);
        assert!(broker_summary("no summary here").is_none());
    }

    #[test]
    fn growth_starts_after_the_warm_up() {
        let s: Vec<(f64, String, u64)> =
            [(0.0, 50u64), (10.0, 100), (20.0, 105), (30.0, 110)].iter().map(|(t, r)| (*t, "sim".to_string(), *r)).collect();
        let g = growth(&s, 5.0);
        assert_eq!((g["sim"].after_warmup, g["sim"].last, g["sim"].peak), (100, 110, 110));
        assert!((g["sim"].growth_pct - 10.0).abs() < 1e-9);
    }

    #[test]
    fn this_process_has_a_resident_set() {
        let r = rss_bytes(std::process::id()).unwrap();
        assert!(r > 1_000_000, "{r}");
    }
}
