//! `dataset-loader`: the data side of the training graph. Opens a LeRobot
//! dataset, decodes and resizes every frame once, and answers each
//! `request` (metadata `batch` = n) with batch n of the seeded sampler order
//! as one bundle: `images` u8 `[B, V, S, S, 3]`, `state` f32 `[B, SD]`,
//! `actions` f32 `[B, K, D]` (raw units; the trainer normalises), metadata
//! `batch` and `instructions` (one per sample). Pull-based, so a slow trainer
//! never makes it queue thousands of batches. Exits when the trainer does.
//!
//! Env: `CONFIG` (the same training YAML as the trainer: views, chunk,
//! batch size, seed, image size) and `DATA` (the dataset dir).

use anyhow::{bail, Context};
use policy_trainer::BatchSource;
use unimpa_datasets::LeRobotDataset;
use unimpa_model::run::TrainConfig;
use unimpa_msg::bundle::BundleBuilder;
use unimpa_msg::meta::get_int;
use unimpa_msg::node::env_path;
use unimpa_msg::{Bindings, DType, Input, MetadataParameters, NodeSchema, Operator, Outputs, Parameter, Payload, PortSpec};

pub struct DatasetLoader {
    source: BatchSource<'static>,
    shape: (usize, usize, usize, usize, usize),
    pub served: usize,
    closed: bool,
}

impl Operator for DatasetLoader {
    fn schema() -> NodeSchema {
        NodeSchema::new("dataset-loader", "serves seeded training batches of a LeRobot dataset on request")
            .input("request", PortSpec::text().describe("metadata `batch`: the batch number wanted"))
            .output(
                "batch",
                PortSpec::tensor(DType::Bundle, &[]).describe("images u8 [B,V,S,S,3], state f32 [B,SD], actions f32 [B,K,D]"),
            )
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, _b: &Bindings) -> anyhow::Result<Self> {
        let cfg = TrainConfig::from_file(&env_path(env, "CONFIG", "the training config YAML")?)?;
        let data = env_path(env, "DATA", "the LeRobot dataset dir")?;
        // The dataset lives as long as the node process; the batch source borrows it.
        let ds: &'static LeRobotDataset = Box::leak(Box::new(LeRobotDataset::open(&data)?));
        let m = &cfg.model;
        let shape = (m.views, m.vision.image_size, m.state_dim, m.chunk, m.action_dim);
        let source = BatchSource::new(&cfg, ds)?;
        tracing::info!(data = %data.display(), frames = ds.num_frames(), "dataset-loader ready");
        Ok(Self { source, shape, served: 0, closed: false })
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        match (input.port, &input.payload) {
            ("request", Payload::Text(_)) => {
                let n = get_int(input.params, "request", "batch")?.context("port 'request': missing metadata 'batch'")?;
                if n < 0 {
                    bail!("port 'request': batch {n}: expected >= 0");
                }
                self.source.seek(n as usize)?;
                let raw = self.source.next_batch()?;
                let (v, s, sd, k, d) = self.shape;
                let b = raw.batch;
                let mut bb = BundleBuilder::new();
                bb.push("images", &[b, v, s, s, 3], &raw.images)?;
                bb.push("state", &[b, sd], &raw.state)?;
                bb.push("actions", &[b, k, d], &raw.actions)?;
                let frames: Vec<i64> = raw.frames.iter().map(|&f| f as i64).collect();
                bb.push("frames", &[b], &frames)?;
                let mut p = MetadataParameters::new();
                p.insert("batch".into(), Parameter::Integer(n));
                p.insert("instructions".into(), Parameter::ListString(raw.instructions.clone()));
                out.bundle("batch", &bb, &p)?;
                self.served += 1;
                Ok(())
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }

    fn on_input_closed(&mut self, port: &str, _out: &mut Outputs) -> anyhow::Result<()> {
        if port == "request" {
            self.closed = true;
        }
        Ok(())
    }

    fn finished(&self) -> bool {
        self.closed
    }
}
