//! The pretrainer as a dora node (`graphs/train/vjepa.yml`). It has no
//! inputs: it trains, publishes each log line on `metrics` (one JSON text
//! line, the same as `metrics.jsonl`), polls the event stream for `Stop`
//! between log lines (a stop checkpoints and exits; a rerun resumes), and
//! exits after the last step.
//!
//! Env: `CONFIG` (pretraining YAML), `DATA` (LeRobot dataset), `OUT` (run
//! dir; resumes), `STEPS` (optional override of `train.steps`).

use crate::{ClipFrames, PretrainConfig, Pretrainer};
use dora_node_api::DoraNode;
use unimpa_msg::node::{env_parse, env_path, publish_line_and_poll_stop};
use unimpa_msg::{NodeSchema, PortSpec};

pub fn schema() -> NodeSchema {
    NodeSchema::new("vjepa-pretrainer", "V-JEPA self-supervised pretraining of the V-JEPA 2 encoder on a dataset's frames")
        .output(
            "metrics",
            PortSpec::text().describe("one JSON line per log step: step, loss, lr, ema, target_std, samples_per_s"),
        )
}

pub fn main() -> anyhow::Result<()> {
    if std::env::args().any(|a| a == "--schema") {
        print!("{}", schema().to_yaml());
        return Ok(());
    }
    unimpa_msg::node::init_tracing();
    let env = |k: &str| std::env::var(k).ok();
    let config = env_path(&env, "CONFIG", "a V-JEPA pretraining config (configs/train/vjepa-*.yml)")?;
    let data = env_path(&env, "DATA", "a LeRobot dataset directory")?;
    let out = env_path(&env, "OUT", "the run directory to write (resumes when it holds a checkpoint)")?;
    let mut cfg = PretrainConfig::load(&config)?;
    let steps = env_parse(&env, "STEPS", cfg.train.steps, "a number of steps")?;
    cfg.train.steps = steps;
    let ds = unimpa_datasets::LeRobotDataset::open(&data)?;
    let mut p = Pretrainer::new(cfg, &out)?;
    let frames = ClipFrames::build(&ds, &p.cfg.data.views, p.vcfg.crop_size)?;
    let (mut node, mut events) = DoraNode::init_from_env().map_err(|e| anyhow::anyhow!("dora init: {e}"))?;
    let mut stopped = false;
    p.run(&frames, None, |m| {
        stopped |= publish_line_and_poll_stop(&mut node, &mut events, "metrics", &serde_json::to_string(m).unwrap_or_default());
        !stopped
    })?;
    tracing::info!(step = p.step, stopped, dir = %out.display(), "vjepa-pretrainer done");
    // See unimpa_msg::node::run: let the last samples leave before the node is dropped.
    std::thread::sleep(unimpa_msg::node::EXIT_LINGER);
    Ok(())
}
