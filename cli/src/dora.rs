//! Launching graphs with the dora CLI.

use anyhow::{bail, Context};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

/// Directories searched for unimpa's node binaries before `PATH`: the
/// directory of the running `unimpa` executable (cargo's target dir).
pub fn bin_dirs() -> Vec<PathBuf> {
    std::env::current_exe().ok().and_then(|p| p.parent().map(Path::to_path_buf)).into_iter().collect()
}

pub fn dora_exe() -> anyhow::Result<PathBuf> {
    let path_var = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path_var).map(|d| d.join("dora")).find(|c| c.is_file()).context(
        "the dora CLI was not found on PATH: activate the environment scripts/setup.sh made (`. .venv/bin/activate`), \
             or install it with `pip install dora-rs-cli==1.1.0`",
    )
}

/// Starts `dora run <graph>` in `workdir` (dora writes its logs to `workdir/out/`).
pub fn spawn_run(graph: &Path, workdir: &Path, log: &Path) -> anyhow::Result<Child> {
    let dora = dora_exe()?;
    let logf = std::fs::File::create(log).with_context(|| format!("{}", log.display()))?;
    let errf = logf.try_clone()?;
    let mut path = bin_dirs();
    path.extend(std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()));
    Command::new(dora)
        .arg("run")
        .arg(graph)
        .current_dir(workdir)
        .env("PATH", std::env::join_paths(path)?)
        .stdin(Stdio::null())
        .stdout(Stdio::from(logf))
        .stderr(Stdio::from(errf))
        .spawn()
        .context("starting `dora run`")
}

/// The last `n` lines of a log file, for error messages.
pub fn tail(log: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(log).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

pub fn wait_ok(mut child: Child, log: &Path) -> anyhow::Result<()> {
    let status = child.wait()?;
    if !status.success() {
        bail!("dora run failed ({status}); last lines of {}:\n{}", log.display(), tail(log, 30));
    }
    Ok(())
}

/// The `key=number` fields of the last log line that contains `marker` (a node's
/// end-of-run summary, e.g. the broker's `broker summary` or the action prior's
/// `prior summary`), with tracing's colour codes removed. `None` if no line has it.
pub fn summary_line(log: &str, marker: &str) -> Option<std::collections::BTreeMap<String, f64>> {
    let line = log.lines().rev().find(|l| l.contains(marker))?;
    let clean = strip_ansi(line);
    let mut m = std::collections::BTreeMap::new();
    for tok in clean.split_whitespace() {
        if let Some((k, v)) = tok.split_once('=') {
            if let Ok(n) = v.parse::<f64>() {
                if n.is_finite() {
                    m.insert(k.to_string(), n);
                }
            }
        }
    }
    Some(m)
}

/// `s` without ANSI colour sequences (`ESC [ ... m`).
pub fn strip_ansi(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut esc = false;
    for c in s.chars() {
        match (esc, c) {
            (false, '\x1b') => esc = true,
            (true, 'm') => esc = false,
            (true, _) => {}
            (false, c) => out.push(c),
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_line_reads_the_last_coloured_line_with_floats() {
        let old = "action-prior: INFO plans=3 similarity_mean=0.5 prior summary";
        let line = "action-prior: \x1b[32m INFO\x1b[0m \x1b[3mplans\x1b[0m\x1b[2m=\x1b[0m120 \x1b[3msimilarity_mean\x1b[0m\x1b[2m=\x1b[0m0.9375 similarity_min=-0.25 note=text \x1b[3mprior summary\x1b[0m";
        let m = summary_line(&format!("{old}\nx\n{line}\ny\n"), "prior summary").unwrap();
        assert_eq!(m.get("plans"), Some(&120.0));
        assert_eq!(m.get("similarity_mean"), Some(&0.9375));
        assert_eq!(m.get("similarity_min"), Some(&-0.25));
        assert!(!m.contains_key("note"));
        assert!(summary_line("nothing here", "prior summary").is_none());
    }
}
