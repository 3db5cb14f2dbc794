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
