//! `dataset-recorder`: turns a running graph's observation and action
//! streams into a LeRobotDataset v3.0 (demonstration recording).
//!
//! Messages are aligned by their `episode` / `step` metadata, never by arrival
//! order (dora interleaves inputs round-robin across ports): frame `t` of an
//! episode is the observation the sim emitted at step `t` (both views and the
//! state) plus the action taken at `t`. An episode is saved when the sim's
//! `done` event says it succeeded (or always, with `KEEP=all`), otherwise
//! dropped; every episode is logged to `<OUT>/generation.jsonl`.
//!
//! Config (env): `OUT` (dataset dir, required), `FPS` (80), `ROBOT_TYPE`
//! (`sawyer`), `IMAGE_SIZE` (128), `STATE_DIM` (4), `ACTION_DIM` (4),
//! `MAIN_VIEW` (`corner4`), `WRIST_VIEW` (`gripper`), `KEEP` (`success`|`all`),
//! `ENV_STATE_DIM` (unset: off; N: the `environment_state` input, what only the
//! simulator knows -- object and goal positions -- is recorded as LeRobot's
//! `observation.environment_state`, N values per frame, for training-time
//! supervision and oracle experiments; a policy never reads it on a robot).

use anyhow::{bail, Context};
use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::PathBuf;
use unimpa_datasets::{DatasetWriter, Feature, Frame, FrameValue};
use unimpa_msg::meta::{get_int, get_str};
use unimpa_msg::node::{env_or, env_parse};
use unimpa_msg::{Bindings, DType, Dim, Input, NodeSchema, Operator, Outputs, Payload, PortSpec};

/// The LeRobot feature simulator-only state is recorded under.
pub const ENV_STATE_KEY: &str = "observation.environment_state";

#[derive(Default)]
struct Partial {
    main: Option<(usize, usize, Vec<u8>)>,
    wrist: Option<(usize, usize, Vec<u8>)>,
    state: Option<Vec<f32>>,
    env_state: Option<Vec<f32>>,
    action: Option<Vec<f32>>,
}

/// Which streams make a frame complete.
#[derive(Clone, Copy)]
struct Needs {
    wrist: bool,
    env_state: bool,
}

impl Partial {
    fn complete(&self, n: Needs) -> bool {
        self.main.is_some()
            && (!n.wrist || self.wrist.is_some())
            && (!n.env_state || self.env_state.is_some())
            && self.state.is_some()
            && self.action.is_some()
    }
}

#[derive(Debug, Clone)]
struct Done {
    success: bool,
    steps: usize,
}

struct EpisodeBuf {
    episode: i64,
    task: String,
    instruction: String,
    seed: i64,
    frames: BTreeMap<i64, Partial>,
    done: Option<Done>,
}

impl EpisodeBuf {
    /// Number of leading frames (0, 1, ...) that are complete.
    fn complete_frames(&self, n: Needs) -> usize {
        (0..).take_while(|t| self.frames.get(t).is_some_and(|p| p.complete(n))).count()
    }
}

pub struct Recorder {
    out: PathBuf,
    writer: Option<DatasetWriter>,
    main_key: String,
    wrist_key: String,
    use_wrist: bool,
    /// Values per frame of `environment_state` (0: not recorded).
    env_state_dim: usize,
    keep_all: bool,
    /// Episodes being assembled, by sim episode index. dora delivers inputs
    /// round-robin across ports, not in send order, so a `done` (or the next
    /// `reset`) can overtake the last frames of an episode: each episode is
    /// buffered until its `done` is known and all its frames are complete.
    episodes: BTreeMap<i64, EpisodeBuf>,
    /// Episodes already saved or dropped (late messages for them are ignored).
    closed: BTreeSet<i64>,
    /// The sim said it has no more episodes (finish once the buffers drain).
    end_of_run: bool,
    log: std::fs::File,
    pub kept: usize,
    pub dropped: usize,
}

impl Recorder {
    fn needs(&self) -> Needs {
        Needs { wrist: self.use_wrist, env_state: self.env_state_dim > 0 }
    }

    fn episode(&mut self, e: i64) -> Option<&mut EpisodeBuf> {
        if self.closed.contains(&e) {
            return None;
        }
        Some(self.episodes.entry(e).or_insert_with(|| EpisodeBuf {
            episode: e,
            task: String::new(),
            instruction: String::new(),
            seed: -1,
            frames: BTreeMap::new(),
            done: None,
        }))
    }

    /// Saves or drops every episode whose `done` is known and whose frames
    /// have all arrived; with `force`, closes every open episode.
    fn flush(&mut self, force: bool) -> anyhow::Result<()> {
        let needs = self.needs();
        let ready: Vec<i64> = self
            .episodes
            .values()
            .filter(|ep| force || ep.done.as_ref().is_some_and(|d| ep.complete_frames(needs) >= d.steps))
            .map(|ep| ep.episode)
            .collect();
        for e in ready {
            if let Some(ep) = self.episodes.remove(&e) {
                self.close(ep)?;
            }
        }
        Ok(())
    }

    fn close(&mut self, ep: EpisodeBuf) -> anyhow::Result<()> {
        self.closed.insert(ep.episode);
        let needs = self.needs();
        let writer = self.writer.as_mut().context("recorder already finished")?;
        let steps = ep.done.as_ref().map(|d| d.steps);
        let complete = steps.is_some_and(|n| n > 0 && ep.complete_frames(needs) >= n);
        let success = ep.done.as_ref().is_some_and(|d| d.success);
        let keep = complete && (success || self.keep_all);
        let mut dataset_episode = None;
        if keep {
            let n = steps.unwrap_or(0) as i64;
            let instruction = if ep.instruction.is_empty() { ep.task.clone() } else { ep.instruction.clone() };
            let mut frames = ep.frames;
            for t in 0..n {
                let p = frames.remove(&t).context("frame vanished")?;
                let mut f = Frame::new();
                if let Some((w, h, d)) = p.main {
                    f.insert(self.main_key.clone(), FrameValue::Rgb { width: w, height: h, data: d });
                }
                if let Some((w, h, d)) = p.wrist {
                    f.insert(self.wrist_key.clone(), FrameValue::Rgb { width: w, height: h, data: d });
                }
                f.insert("observation.state".into(), FrameValue::Floats(p.state.unwrap_or_default()));
                if needs.env_state {
                    f.insert(ENV_STATE_KEY.into(), FrameValue::Floats(p.env_state.unwrap_or_default()));
                }
                f.insert("action".into(), FrameValue::Floats(p.action.unwrap_or_default()));
                writer.add_frame(&f, &instruction)?;
            }
            dataset_episode = Some(writer.save_episode()?);
            self.kept += 1;
        } else {
            self.dropped += 1;
        }
        let why = if keep {
            "kept"
        } else if !complete {
            "incomplete"
        } else {
            "failed"
        };
        tracing::info!(episode = ep.episode, task = %ep.task, success, steps = ?steps, "{why}");
        let line = serde_json::json!({
            "episode": ep.episode,
            "task": ep.task,
            "seed": ep.seed,
            "success": success,
            "steps": steps,
            "kept": keep,
            "why": why,
            "dataset_episode": dataset_episode,
        });
        writeln!(self.log, "{line}")?;
        self.log.flush()?;
        Ok(())
    }

    fn finish(&mut self) -> anyhow::Result<()> {
        self.flush(true)?;
        if let Some(w) = self.writer.take() {
            let info = w.finish()?;
            tracing::info!(
                out = %self.out.display(),
                episodes = info.total_episodes,
                frames = info.total_frames,
                dropped = self.dropped,
                "dataset written"
            );
        }
        Ok(())
    }

    /// The frame buffer a message belongs to, by its `episode`/`step` metadata.
    fn slot(&mut self, params: &unimpa_msg::MetadataParameters, port: &str) -> anyhow::Result<Option<&mut Partial>> {
        let (Some(e), Some(t)) = (get_int(params, port, "episode")?, get_int(params, port, "step")?) else {
            bail!("port '{port}': missing metadata 'episode'/'step' (needed to align frames)");
        };
        if t < 0 {
            bail!("port '{port}': negative step {t}");
        }
        match self.episode(e) {
            Some(ep) => Ok(Some(ep.frames.entry(t).or_default())),
            None => {
                tracing::warn!(port, episode = e, step = t, "message for an episode that was already closed; ignored");
                Ok(None)
            }
        }
    }
}

impl Operator for Recorder {
    fn schema() -> NodeSchema {
        let s = || Dim::Sym("S".into());
        NodeSchema::new("dataset-recorder", "records observation/action streams as a LeRobotDataset v3.0")
            .param("S", Some("IMAGE_SIZE"), Some(128))
            .param("SD", Some("STATE_DIM"), Some(4))
            .param("AD", Some("ACTION_DIM"), Some(4))
            .param("ED", Some("ENV_STATE_DIM"), Some(39))
            .input("image_main", PortSpec::image(s(), s()).describe("main camera (MAIN_VIEW)"))
            .input("image_wrist", PortSpec::image(s(), s()).optional().describe("wrist camera (WRIST_VIEW)"))
            .input("state", PortSpec::tensor(DType::Float32, &[Dim::Sym("SD".into())]))
            .input("action", PortSpec::tensor(DType::Float32, &[Dim::Sym("AD".into())]))
            .input(
                "environment_state",
                PortSpec::tensor(DType::Float32, &[Dim::Sym("ED".into())])
                    .optional()
                    .describe("simulator-only state (Meta-World's obs_full), recorded with ENV_STATE_DIM > 0"),
            )
            .input("instruction", PortSpec::text())
            .input("episode", PortSpec::text().describe("sim episode events: reset / success / done / end_of_run"))
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let out = PathBuf::from(env("OUT").filter(|v| !v.is_empty()).context("env OUT: expected the output dataset directory")?);
        let fps: f64 = env_parse(env, "FPS", 80.0, "a number of frames per second")?;
        let keep = env_or(env, "KEEP", "success");
        let keep_all = match keep.as_str() {
            "all" => true,
            "success" => false,
            other => bail!("env KEEP = {other:?}: expected 'success' or 'all'"),
        };
        let main_key = format!("observation.images.{}", env_or(env, "MAIN_VIEW", "corner4"));
        let wrist_view = env_or(env, "WRIST_VIEW", "gripper");
        let use_wrist = wrist_view != "none";
        let wrist_key = format!("observation.images.{wrist_view}");
        let (s, sd, ad) = (b["S"], b["SD"], b["AD"]);
        // Recorded only when the graph sets ENV_STATE_DIM (the port's size, bound like the others).
        let env_state_dim = if env("ENV_STATE_DIM").is_some_and(|v| !v.trim().is_empty()) { b["ED"] } else { 0 };
        let mut features = vec![(main_key.clone(), Feature::image(s, s))];
        if use_wrist {
            features.push((wrist_key.clone(), Feature::image(s, s)));
        }
        features.push(("observation.state".into(), Feature::vector(sd, &[])));
        if env_state_dim > 0 {
            features.push((ENV_STATE_KEY.into(), Feature::vector(env_state_dim, &[])));
        }
        features.push(("action".into(), Feature::vector(ad, &[])));
        let robot = env_or(env, "ROBOT_TYPE", "sawyer");
        let writer = DatasetWriter::create(&out, fps, Some(&robot), features)?;
        let log_path = out.join("generation.jsonl");
        let log = std::fs::File::create(&log_path).with_context(|| format!("{}", log_path.display()))?;
        Ok(Self {
            out,
            writer: Some(writer),
            main_key,
            wrist_key,
            use_wrist,
            env_state_dim,
            keep_all,
            episodes: BTreeMap::new(),
            closed: BTreeSet::new(),
            end_of_run: false,
            log,
            kept: 0,
            dropped: 0,
        })
    }

    fn on_input(&mut self, input: Input<'_>, _out: &mut Outputs) -> anyhow::Result<()> {
        let params = input.params;
        match (input.port, input.payload) {
            ("episode", Payload::Text(lines)) => {
                let event = get_str(params, "episode", "event")?
                    .map(str::to_string)
                    .or_else(|| lines.first().cloned())
                    .unwrap_or_default();
                let e = get_int(params, "episode", "episode")?.context("episode event without 'episode' metadata")?;
                match event.as_str() {
                    "reset" => {
                        let task = get_str(params, "episode", "task")?.unwrap_or("").to_string();
                        let seed = get_int(params, "episode", "seed")?.unwrap_or(-1);
                        if let Some(ep) = self.episode(e) {
                            ep.task = task;
                            ep.seed = seed;
                        }
                    }
                    "done" => {
                        let steps = get_int(params, "episode", "steps")?.context("done event without 'steps'")?;
                        let success = matches!(params.get("success"), Some(unimpa_msg::Parameter::Bool(true)));
                        if let Some(ep) = self.episode(e) {
                            ep.done = Some(Done { success, steps: steps.max(0) as usize });
                        }
                    }
                    "end_of_run" => self.end_of_run = true,
                    _ => {}
                }
            }
            ("instruction", Payload::Text(lines)) => {
                let e = get_int(params, "instruction", "episode")?;
                if let (Some(e), Some(text)) = (e, lines.first()) {
                    if let Some(ep) = self.episode(e) {
                        ep.instruction = text.clone();
                    }
                }
            }
            // Images are copied out of the message: holding dora's shared-memory
            // samples for a whole episode would exhaust the sender's pool.
            ("image_main", Payload::Image(img)) => {
                if let Some(p) = self.slot(params, "image_main")? {
                    p.main = Some((img.width, img.height, img.rgb().to_vec()));
                }
            }
            ("image_wrist", Payload::Image(img)) => {
                if let Some(p) = self.slot(params, "image_wrist")? {
                    p.wrist = Some((img.width, img.height, img.rgb().to_vec()));
                }
            }
            ("state", Payload::Tensor(t)) => {
                let v = t.values::<f32>()?.into_owned();
                if let Some(p) = self.slot(params, "state")? {
                    p.state = Some(v);
                }
            }
            ("environment_state", Payload::Tensor(t)) => {
                if self.env_state_dim == 0 {
                    tracing::warn!("port 'environment_state': ENV_STATE_DIM is not set, so it is not recorded; message dropped");
                    return Ok(());
                }
                let v = t.values::<f32>()?.into_owned();
                if v.len() != self.env_state_dim {
                    bail!("port 'environment_state': expected {} values (ENV_STATE_DIM), got {}", self.env_state_dim, v.len());
                }
                if let Some(p) = self.slot(params, "environment_state")? {
                    p.env_state = Some(v);
                }
            }
            ("action", Payload::Tensor(t)) => {
                let v = t.values::<f32>()?.into_owned();
                if let Some(p) = self.slot(params, "action")? {
                    p.action = Some(v);
                }
            }
            (port, p) => bail!("port '{port}': unexpected {} payload", p.kind()),
        }
        self.flush(false)?;
        if self.end_of_run && self.episodes.is_empty() {
            self.finish()?;
        }
        Ok(())
    }

    fn on_stop(&mut self, _out: &mut Outputs) -> anyhow::Result<()> {
        self.finish()
    }
}

#[cfg(test)]
mod tests;
