//! The trainer as a dora node (training graph): pulls batches from a
//! `dataset-loader` node by index (`request`, metadata `batch`), keeping
//! `PREFETCH` requests in flight, trains one step per `batch` message, and
//! exits after the last step (checkpointed), which ends the graph.
//!
//! Env: `CONFIG` (training YAML), `DATA` (dataset dir: its stats.json
//! normalises), `OUT` (run dir; resumes), `STEPS` (optional override),
//! `PREFETCH` (default 2).

use crate::{Learner, Logger, RawBatch};
use anyhow::{bail, Context};
use unimpa_model::run::TrainConfig;
use unimpa_msg::bundle::Bundle;
use unimpa_msg::meta::{get_int, get_strings};
use unimpa_msg::node::{env_parse, env_path};
use unimpa_msg::{Bindings, DType, Input, MetadataParameters, NodeSchema, Operator, Outputs, Parameter, Payload, PortSpec};

/// Decodes a `batch` bundle (see `dataset-loader`).
pub fn decode_batch(b: &Bundle, p: &MetadataParameters) -> anyhow::Result<(usize, RawBatch)> {
    let index = get_int(p, "batch", "batch")?.context("port 'batch': missing metadata 'batch' (the batch index)")?;
    let instructions = get_strings(p, "batch", "instructions")?.context("port 'batch': missing metadata 'instructions'")?;
    let (is, images) = b.get::<u8>("images").context("batch bundle: entry 'images'")?;
    let (ss, state) = b.get::<f32>("state").context("batch bundle: entry 'state'")?;
    let (as_, actions) = b.get::<f32>("actions").context("batch bundle: entry 'actions'")?;
    let n = is.first().copied().unwrap_or(0);
    if ss.first() != Some(&n) || as_.first() != Some(&n) || instructions.len() != n {
        bail!(
            "batch bundle: batch sizes disagree (images {is:?}, state {ss:?}, actions {as_:?}, {} instructions)",
            instructions.len()
        );
    }
    if state.iter().chain(actions.iter()).any(|v| !v.is_finite()) {
        bail!("batch {index}: non-finite state or action values");
    }
    // Frame indices (stage 2); absent from loaders that do not send them.
    let frames = match b.get::<i64>("frames") {
        Ok((fs, f)) => {
            if fs.first() != Some(&n) || f.iter().any(|x| *x < 0) {
                bail!("batch bundle: entry 'frames' {fs:?} does not hold {n} frame indices");
            }
            f.iter().map(|x| *x as usize).collect()
        }
        Err(_) => Vec::new(),
    };
    Ok((
        index.max(0) as usize,
        RawBatch {
            batch: n,
            images: images.into_owned(),
            state: state.into_owned(),
            actions: actions.into_owned(),
            instructions,
            frames,
        },
    ))
}

pub struct TrainerNode {
    learner: Learner,
    log: Logger,
    stop: usize,
    prefetch: usize,
    requested: usize,
    done: bool,
}

impl TrainerNode {
    fn request(&mut self, out: &mut Outputs) -> anyhow::Result<()> {
        while self.requested < self.stop && self.requested < self.learner.step + self.prefetch {
            let mut p = MetadataParameters::new();
            p.insert("batch".into(), Parameter::Integer(self.requested as i64));
            out.text("request", &["batch"], &p)?;
            self.requested += 1;
        }
        Ok(())
    }
}

impl Operator for TrainerNode {
    fn schema() -> NodeSchema {
        NodeSchema::new("policy-trainer", "trains the policy on batches pulled from dataset-loader; exits after the last step")
            .input(
                "batch",
                PortSpec::tensor(DType::Bundle, &[]).describe("images u8 [B,V,S,S,3], state f32 [B,SD], actions f32 [B,K,D]"),
            )
            .output("request", PortSpec::text().describe("ask for batch number `batch` (metadata)"))
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, _b: &Bindings) -> anyhow::Result<Self> {
        let mut cfg = TrainConfig::from_file(&env_path(env, "CONFIG", "the training config YAML")?)?;
        let data = env_path(env, "DATA", "the LeRobot dataset dir (its meta/stats.json normalises)")?;
        let out = env_path(env, "OUT", "the run directory")?;
        if let Some(s) = env("STEPS").filter(|s| !s.is_empty()) {
            cfg.train.steps = s.parse().map_err(|_| anyhow::anyhow!("env STEPS = {s:?}: expected a positive integer"))?;
        }
        let prefetch: usize = env_parse(env, "PREFETCH", 2, "a positive integer")?;
        let mut learner = Learner::new(cfg, &data.join("meta/stats.json"), &out)?;
        if learner.cfg.stage2.is_some() || learner.cfg.data.privileged.is_some() {
            learner.attach_dataset(&unimpa_datasets::LeRobotDataset::open(&data)?)?;
        }
        let log = Logger::open(&learner)?;
        let stop = learner.cfg.train.steps;
        let requested = learner.step;
        let done = learner.step >= stop;
        tracing::info!(params = learner.param_count(), start = learner.step, steps = stop, "trainer node ready");
        Ok(Self { learner, log, stop, prefetch: prefetch.max(1), requested, done })
    }

    fn on_start(&mut self, out: &mut Outputs) -> anyhow::Result<()> {
        self.request(out)
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        match (input.port, &input.payload) {
            ("batch", Payload::Bundle(b)) => {
                let (index, raw) = decode_batch(b, input.params)?;
                if index != self.learner.step {
                    bail!("batch {index} arrived, step {} expected: dropped", self.learner.step);
                }
                let (loss, gn, lr) = self.learner.train_step(&raw)?;
                if let Some(m) = self.log.after_step(&self.learner, loss, gn, lr, 0, self.stop)? {
                    tracing::info!(
                        step = m.step,
                        loss = m.loss,
                        lr = m.lr,
                        grad_norm = m.grad_norm,
                        samples_per_s = m.samples_per_s,
                        "train"
                    );
                }
                if self.learner.step >= self.stop {
                    self.done = true;
                    return Ok(());
                }
                self.request(out)
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }

    fn finished(&self) -> bool {
        self.done
    }
}
