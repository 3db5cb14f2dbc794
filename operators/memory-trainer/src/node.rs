//! Stage-1 memory pretraining as a dora node (`graphs/train/stage1-memory.yml`).
//! It has no inputs: it trains, publishes each log line on `metrics` (the
//! same JSON as `metrics.jsonl`), polls for `Stop` between log lines (a stop
//! checkpoints and exits; a rerun resumes), then builds the bank of the
//! training episodes with the frozen encoders when `BANK` is set.
//!
//! Env: `CONFIG` (stage-1 YAML), `DATA` (LeRobot dataset with a V-JEPA
//! feature cache), `OUT` (run dir), `STEPS` (optional override), `BANK`
//! (optional bank file to build or extend).

use crate::{build_bank, LoadedMemory, MemoryData, MemoryTrainer, Stage1Config};
use dora_node_api::DoraNode;
use unimpa_msg::node::{env_parse, env_path, publish_line_and_poll_stop};
use unimpa_msg::{NodeSchema, PortSpec};

pub fn schema() -> NodeSchema {
    NodeSchema::new(
        "memory-trainer",
        "stage-1 bidirectional memory pretraining (L_rec + L_ret + L_pair, TBPTT) and bank building",
    )
    .output(
        "metrics",
        PortSpec::text().describe("one JSON line per log step: step, loss, rec, ret, pair, proposer, lr, entries_per_s"),
    )
}

pub fn main() -> anyhow::Result<()> {
    if std::env::args().any(|a| a == "--schema") {
        print!("{}", schema().to_yaml());
        return Ok(());
    }
    unimpa_msg::node::init_tracing();
    let env = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
    let config = env_path(&env, "CONFIG", "a stage-1 memory config (configs/train/memory-*.yml)")?;
    let data = env_path(&env, "DATA", "a LeRobot dataset directory with a V-JEPA feature cache")?;
    let out = env_path(&env, "OUT", "the run directory to write (resumes when it holds a checkpoint)")?;
    let mut cfg = Stage1Config::load(&config)?;
    cfg.train.steps = env_parse(&env, "STEPS", cfg.train.steps, "a number of steps")?;
    let mut t = MemoryTrainer::new(cfg, &out)?;
    let md = MemoryData::open(&data, &t.mcfg, &t.cfg.data)?;
    let (mut node, mut events) = DoraNode::init_from_env().map_err(|e| anyhow::anyhow!("dora init: {e}"))?;
    let mut stopped = false;
    t.run(&md, None, |m| {
        stopped |= publish_line_and_poll_stop(&mut node, &mut events, "metrics", &serde_json::to_string(m).unwrap_or_default());
        !stopped
    })?;
    if !stopped {
        if let Some(bank) = env("BANK") {
            let mem = LoadedMemory::load(&out, &candle_core::Device::Cpu)?;
            let (train, _) = md.split();
            build_bank(&mem, &md, &train, std::path::Path::new(&bank), t.cfg.objective.temporal)?;
        }
    }
    tracing::info!(step = t.step, stopped, dir = %out.display(), "memory-trainer done");
    std::thread::sleep(unimpa_msg::node::EXIT_LINGER);
    Ok(())
}
