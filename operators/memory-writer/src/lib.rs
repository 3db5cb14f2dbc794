//! `memory-writer`: online memory growth at deployment (paper Sec. 3.2,
//! "asynchronous memory construction"; behind the flag `GROW=1`).
//!
//! The node buffers the running rollout: the camera views of every step
//! (`image_main`, `image_wrist`, as the sim sends them) and the action the
//! broker executed at that step (`action`, raw units). When the sim reports
//! the episode `done` with `success = true`, the rollout goes through the
//! frozen encoders exactly like a demonstration: V-JEPA features of every
//! view (pooled to the memory's N_v tokens), 32x32-style patches at the
//! memory's resolution, the normalised action history H_t, the stateful
//! Mamba values frame by frame (memory-trainer's `OnlineWriter`), and each
//! entry with its executed chunk A_t is appended to the bank file (one
//! fsynced write per entry batch; a crash loses at most the rollout being
//! written). Bank episode ids are `EPISODE_OFFSET + sim episode`, so grown
//! entries never collide with the demonstrations'. Failed rollouts are
//! dropped. The `action-prior` re-opens the bank when a new episode starts
//! and the file has grown, so later episodes retrieve the new entries.
//!
//! The encoding and the appends run on the node's own thread, in rollout
//! order, so the event loop keeps draining its inputs meanwhile (dora's
//! backpressure queues drop their oldest messages past a hard cap of 160).
//! The configuration is checked before the first input (the bank's header
//! against the memory run); the V-JEPA weights and the verification of every
//! bank record load on that thread. A `done` that overtakes its rollout's
//! last frames (dora delivers inputs round-robin across ports) waits for them.
//!
//! With `GROW=0` (the default) the node loads nothing and drops its inputs.

use anyhow::{bail, Context};
use candle_core::Device;
use memory_trainer::{LoadedMemory, OnlineWriter};
use std::collections::BTreeMap;
use std::sync::mpsc;
use unimpa_model::bank::{read_header, BankAppender, BankHeader};
use unimpa_model::pixel::patchify;
use unimpa_model::preprocess::rgb8_to_pixels;
use unimpa_msg::meta::{episode_step, get_int, get_str};
use unimpa_msg::node::{env_parse, env_path};
use unimpa_msg::{Bindings, DType, Dim, Input, NodeSchema, Operator, Outputs, Parameter, Payload, PortSpec};

/// Camera ports in the memory's view order.
pub const VIEW_PORTS: [&str; 2] = ["image_main", "image_wrist"];

/// One buffered step: the views (width, height, rgb8) and the executed action.
#[derive(Default)]
struct Step {
    images: Vec<Option<(usize, usize, Vec<u8>)>>,
    action: Option<Vec<f32>>,
}

/// The frozen encoders and the bank they grow.
pub struct MemoryWriter {
    pub mem: LoadedMemory,
    pub enc: vjepa_encoder::FrozenEncoder,
    /// Opened to append only: the writer never retrieves, so it keeps no entries in memory.
    pub bank: BankAppender,
    pub offset: u64,
    /// Rollouts appended / entries appended so far.
    pub rollouts: usize,
    pub entries: usize,
}

impl MemoryWriter {
    pub fn new(mem: LoadedMemory, enc: vjepa_encoder::FrozenEncoder, bank: BankAppender, offset: u64) -> anyhow::Result<Self> {
        check_bank(&bank.path, &bank.header, &mem)?;
        let c = &mem.cfg;
        if (enc.tokens, enc.feature_dim()) != (c.feature_tokens, c.feature_dim) {
            bail!(
                "the V-JEPA encoder gives {} tokens x {} dims, the memory reads {} x {} (use the encoder of its feature cache)",
                enc.tokens,
                enc.feature_dim(),
                c.feature_tokens,
                c.feature_dim
            );
        }
        if c.views > VIEW_PORTS.len() {
            bail!("the memory has {} views; this node has ports for {}", c.views, VIEW_PORTS.len());
        }
        Ok(Self { mem, enc, bank, offset, rollouts: 0, entries: 0 })
    }

    /// Encodes one finished rollout (`frames[t]` = the views at step t, `actions[t]`
    /// the action executed there, raw units) and appends it as bank episode `id`.
    pub fn write_rollout(
        &mut self,
        id: u64,
        frames: &[Vec<(usize, usize, &[u8])>],
        actions: &[Vec<f32>],
    ) -> anyhow::Result<usize> {
        let c = self.mem.cfg.clone();
        if frames.is_empty() || frames.len() != actions.len() {
            bail!("rollout {id}: {} frames and {} actions", frames.len(), actions.len());
        }
        if self.bank.episode_ids().contains(&id) {
            bail!("rollout {id}: the bank already has an episode with this id (EPISODE_OFFSET too small?)");
        }
        let (m, d) = (c.history, c.action_dim);
        let per_view = c.feature_tokens * c.feature_dim;
        let mut normed: Vec<Vec<f32>> = actions.to_vec();
        for a in normed.iter_mut() {
            if a.len() != d || a.iter().any(|x| !x.is_finite()) {
                bail!("rollout {id}: an action is not {d} finite values");
            }
            self.mem.norm.normalize(a);
        }
        let mut w = OnlineWriter::new(id);
        let mut appended = 0;
        for (t, views) in frames.iter().enumerate() {
            if views.len() != c.views {
                bail!("rollout {id} step {t}: {} views, the memory has {}", views.len(), c.views);
            }
            let feats = self.enc.encode_rgb8(views)?.flatten_all()?.to_vec1::<f32>()?;
            if feats.len() != c.views * per_view {
                bail!("rollout {id} step {t}: {} feature values, expected {}", feats.len(), c.views * per_view);
            }
            let mut patches = Vec::with_capacity(c.views * c.visual_tokens() * c.patch_dim());
            for (v, (wd, ht, rgb)) in views.iter().enumerate() {
                let px = rgb8_to_pixels(rgb, *wd, *ht, c.image_size).map_err(|e| anyhow::anyhow!("{}: {e}", VIEW_PORTS[v]))?;
                patches.extend(patchify(&px, c.image_size, c.patch_size));
            }
            // H_t: the M actions before t (normalised), zeros before the start.
            let mut hist = vec![0f32; m * d];
            for i in 0..m {
                if let Some(s) = (t + i).checked_sub(m) {
                    hist[i * d..(i + 1) * d].copy_from_slice(&normed[s]);
                }
            }
            w.push_frame(&self.mem, &feats, &patches, &hist)?;
            appended += w.push_action(&self.mem, &actions[t], &mut self.bank)?;
        }
        appended += w.finish(&self.mem, &mut self.bank)?;
        self.rollouts += 1;
        self.entries += appended;
        Ok(appended)
    }
}

/// A finished successful rollout on its way to the worker: the views of every step
/// (width, height, rgb8) and the executed actions.
struct Rollout {
    episode: i64,
    frames: Vec<Vec<(usize, usize, Vec<u8>)>>,
    actions: Vec<Vec<f32>>,
}

enum Job {
    Write(Rollout),
    /// Answered once every job before it is done.
    Sync(mpsc::Sender<()>),
}

/// The thread that loads the encoders, opens the bank and writes the rollouts, in order.
/// The node's event loop only buffers frames and hands rollouts over, so its input
/// queues keep draining while a rollout is encoded (dora's backpressure queues drop
/// their oldest messages past a hard cap: a writer that encoded on its event loop lost
/// the frames of the rollouts that ran meanwhile, in the 500-episode soak).
struct Worker {
    jobs: Option<mpsc::Sender<Job>>,
    errors: mpsc::Receiver<anyhow::Error>,
    handle: Option<std::thread::JoinHandle<()>>,
}

impl Worker {
    fn spawn(load: impl FnOnce() -> anyhow::Result<MemoryWriter> + Send + 'static) -> anyhow::Result<Self> {
        let (jobs, rx) = mpsc::channel::<Job>();
        let (err_tx, errors) = mpsc::channel();
        let handle = std::thread::Builder::new().name("memory-writer".into()).spawn(move || {
            let t0 = std::time::Instant::now();
            let mut w = match load() {
                Ok(w) => {
                    tracing::info!(
                        secs = t0.elapsed().as_secs_f64(),
                        bank_entries = w.bank.len(),
                        "encoders loaded, bank opened"
                    );
                    Some(w)
                }
                Err(e) => {
                    let _ = err_tx.send(e.context("the memory writer failed to load; no rollout will be appended"));
                    None
                }
            };
            for job in rx {
                match (job, w.as_mut()) {
                    (Job::Sync(ack), _) => {
                        let _ = ack.send(());
                    }
                    (Job::Write(r), Some(w)) => {
                        if let Err(e) = w.append(&r) {
                            let _ = err_tx.send(e);
                        }
                    }
                    (Job::Write(r), None) => {
                        tracing::warn!(episode = r.episode, "rollout not added: the memory writer failed to load");
                    }
                }
            }
        })?;
        Ok(Self { jobs: Some(jobs), errors, handle: Some(handle) })
    }

    fn send(&self, job: Job) -> anyhow::Result<()> {
        self.jobs.as_ref().and_then(|j| j.send(job).ok()).context("the memory writer's thread has stopped")
    }

    /// The errors the thread reported since the last call, as one.
    fn take_errors(&self) -> anyhow::Result<()> {
        let errs: Vec<String> = self.errors.try_iter().map(|e| format!("{e:#}")).collect();
        if errs.is_empty() {
            Ok(())
        } else {
            bail!("{}", errs.join("; "))
        }
    }

    /// Waits until every rollout handed over so far is written; returns their errors.
    fn sync(&self) -> anyhow::Result<()> {
        let (ack, done) = mpsc::channel();
        self.send(Job::Sync(ack))?;
        done.recv().context("the memory writer's thread has stopped")?;
        self.take_errors()
    }

    /// Lets the thread finish the rollouts handed over, then joins it.
    fn finish(&mut self) -> anyhow::Result<()> {
        drop(self.jobs.take());
        if let Some(h) = self.handle.take() {
            h.join().map_err(|_| anyhow::anyhow!("the memory writer's thread panicked"))?;
        }
        self.take_errors()
    }
}

impl MemoryWriter {
    fn append(&mut self, r: &Rollout) -> anyhow::Result<()> {
        let frames: Vec<Vec<(usize, usize, &[u8])>> =
            r.frames.iter().map(|views| views.iter().map(|(w, h, rgb)| (*w, *h, rgb.as_slice())).collect()).collect();
        let t0 = std::time::Instant::now();
        let id = self.offset + r.episode as u64;
        let n = self.write_rollout(id, &frames, &r.actions).with_context(|| format!("episode {}", r.episode))?;
        tracing::info!(
            episode = r.episode,
            bank_episode = id,
            entries = n,
            bank_entries = self.bank.len(),
            secs = t0.elapsed().as_secs_f64(),
            "successful rollout appended to the memory bank"
        );
        Ok(())
    }
}

pub struct MemoryWriterNode {
    /// None with GROW=0.
    worker: Option<Worker>,
    views: usize,
    episode: Option<i64>,
    steps: BTreeMap<i64, Step>,
    /// A successful rollout whose `done` arrived before some of its frames: dora delivers
    /// the inputs round-robin across ports, so with frames queued the sim's `done` (its
    /// own input) can come first. Written as soon as its `steps` executed steps are all
    /// buffered, or with its complete prefix when the next rollout ends or the node stops.
    pending: Option<Pending>,
    /// The last episode whose `done` came: a frame of it (or of an earlier one) arriving
    /// later, when it is not pending, is dropped instead of displacing the running episode.
    last_done: Option<i64>,
}

struct Pending {
    episode: i64,
    steps: usize,
    buffer: BTreeMap<i64, Step>,
}

/// The executed prefix of a buffer: steps with every view and an action, from step 0
/// without gaps.
fn complete_prefix(steps: &BTreeMap<i64, Step>) -> usize {
    steps
        .iter()
        .enumerate()
        .take_while(|(i, (t, s))| **t == *i as i64 && s.action.is_some() && s.images.iter().all(Option::is_some))
        .count()
}

impl MemoryWriterNode {
    /// True with GROW=1.
    pub fn is_growing(&self) -> bool {
        self.worker.is_some()
    }

    /// Waits until every rollout handed to the writer's thread so far is in the bank file;
    /// returns the errors of those writes (also reported by the next input otherwise).
    pub fn sync(&mut self) -> anyhow::Result<()> {
        self.worker.as_ref().map_or(Ok(()), Worker::sync)
    }

    /// Makes `e` the buffered episode; another episode's steps are dropped, `e`'s own kept.
    fn enter_episode(&mut self, e: i64) {
        if self.episode != Some(e) {
            self.episode = Some(e);
            self.steps.clear();
        }
    }

    fn slot(&mut self, e: i64, t: i64) -> Option<&mut Step> {
        let views = self.views;
        let new = || Step { images: vec![None; views], action: None };
        if self.pending.as_ref().is_some_and(|p| p.episode == e) {
            return self.pending.as_mut().map(|p| p.buffer.entry(t).or_insert_with(new));
        }
        if self.last_done.is_some_and(|d| e <= d) {
            return None;
        }
        self.enter_episode(e);
        Some(self.steps.entry(t).or_insert_with(new))
    }

    /// After an input for episode `e`: hands the pending rollout over once it is complete.
    fn settle(&mut self, e: i64) -> anyhow::Result<()> {
        match &self.pending {
            Some(p) if p.episode == e && complete_prefix(&p.buffer) >= p.steps => self.flush_pending(),
            _ => Ok(()),
        }
    }

    /// Hands the pending rollout over with what of it has arrived.
    fn flush_pending(&mut self) -> anyhow::Result<()> {
        match self.pending.take() {
            Some(p) => self.write(p.episode, p.buffer, Some(p.steps)),
            None => Ok(()),
        }
    }

    fn on_done(&mut self, e: i64, success: bool, executed: Option<usize>) -> anyhow::Result<()> {
        if self.pending.as_ref().is_some_and(|p| p.episode != e) {
            // The earlier rollout's failure is its own; this one is still handled.
            if let Err(err) = self.flush_pending() {
                tracing::error!(episode = e, "the rollout before it, written late: {err:#}");
            }
        }
        let steps = std::mem::take(&mut self.steps);
        let current = self.episode == Some(e);
        self.last_done = Some(self.last_done.map_or(e, |d| d.max(e)));
        self.episode = None;
        if !current || !success {
            tracing::info!(episode = e, success, "rollout not added to the memory");
            return Ok(());
        }
        if let Some(n) = executed.filter(|&n| complete_prefix(&steps) < n) {
            tracing::debug!(episode = e, executed = n, buffered = steps.len(), "done before the last frames; waiting for them");
            self.pending = Some(Pending { episode: e, steps: n, buffer: steps });
            return Ok(());
        }
        self.write(e, steps, executed)
    }

    /// Hands the complete prefix of a successful rollout to the writer's thread
    /// (`executed`: the steps the sim says it ran, when known).
    fn write(&mut self, e: i64, steps: BTreeMap<i64, Step>, executed: Option<usize>) -> anyhow::Result<()> {
        let Some(w) = self.worker.as_ref() else { return Ok(()) };
        let kept = complete_prefix(&steps).min(executed.unwrap_or(usize::MAX));
        let expected = executed.unwrap_or(steps.len());
        let buffered = steps.len();
        if kept < expected {
            tracing::warn!(episode = e, kept, buffered, executed, "rollout has gaps; only its complete prefix is added");
        }
        if kept == 0 {
            bail!("episode {e}: success, but no complete step was buffered (are image and action ports connected?)");
        }
        let (mut frames, mut actions) = (Vec::with_capacity(kept), Vec::with_capacity(kept));
        for s in steps.into_values().take(kept) {
            frames.push(s.images.into_iter().flatten().collect());
            actions.push(s.action.unwrap_or_default());
        }
        w.send(Job::Write(Rollout { episode: e, frames, actions }))
    }
}

impl Operator for MemoryWriterNode {
    fn schema() -> NodeSchema {
        let s = || Dim::Sym("S".into());
        NodeSchema::new(
            "memory-writer",
            "finished successful rollouts -> frozen encoders -> appended to the memory bank (GROW=1)",
        )
        .param("S", Some("IMAGE_SIZE"), Some(128))
        .param("D", Some("ACTION_DIM"), Some(4))
        .input("image_main", PortSpec::image(s(), s()).describe("main camera view, metadata episode/step"))
        .input("image_wrist", PortSpec::image(s(), s()).optional().describe("wrist camera view"))
        .input(
            "action",
            PortSpec::tensor(DType::Float32, &[Dim::Sym("D".into())])
                .describe("executed action (raw units), metadata episode/step"),
        )
        .input("episode", PortSpec::text().describe("sim episode events: done (metadata success) ends a rollout"))
    }

    /// Checks the configuration at once (the memory run, the bank's header against it, the
    /// action size); the slow part (the V-JEPA weights, verifying every bank record) runs
    /// on the writer's thread while the node already buffers the first rollouts.
    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let grow: u8 = env_parse(env, "GROW", 0, "0 (off) or 1 (append successful rollouts)")?;
        let mut me = Self { worker: None, views: 0, episode: None, steps: BTreeMap::new(), pending: None, last_done: None };
        match grow {
            0 => {
                tracing::info!("online memory growth off (GROW=0): inputs are dropped");
                return Ok(me);
            }
            1 => {}
            other => bail!("env GROW = {other}: expected 0 or 1"),
        }
        let run = env_path(env, "MEMORY", "a stage-1 run directory (`unimpa train memory --out`)")?;
        let bank = env_path(env, "BANK", "the bank file to grow (`unimpa memory bank --out`)")?;
        let vjepa = env_path(env, "VJEPA", "the V-JEPA model of the memory's feature cache")?;
        let mem = LoadedMemory::load(&run, &Device::Cpu).with_context(|| format!("env MEMORY={}", run.display()))?;
        let offset: u64 = env_parse(env, "EPISODE_OFFSET", 1_000_000, "a non-negative integer")?;
        if mem.cfg.action_dim != b["D"] {
            bail!("env ACTION_DIM = {}: the memory has action_dim {}", b["D"], mem.cfg.action_dim);
        }
        let header = read_header(&bank).with_context(|| format!("env BANK={}", bank.display()))?;
        check_bank(&bank, &header, &mem)?;
        me.views = mem.cfg.views;
        let vjepa_config = env("VJEPA_CONFIG");
        me.worker = Some(Worker::spawn(move || {
            let enc = vjepa_encoder::FrozenEncoder::load(&vjepa, vjepa_config.as_deref(), mem.cfg.feature_tokens)
                .with_context(|| format!("env VJEPA={}", vjepa.display()))?;
            let bank = BankAppender::open(&bank).with_context(|| format!("env BANK={}", bank.display()))?;
            MemoryWriter::new(mem, enc, bank, offset)
        })?);
        Ok(me)
    }

    fn on_input(&mut self, input: Input<'_>, _out: &mut Outputs) -> anyhow::Result<()> {
        let Some(w) = self.worker.as_ref() else { return Ok(()) };
        // What the writer's thread reported since the last input (a refused rollout).
        w.take_errors()?;
        let p = input.params;
        let ids = |port: &str| episode_step(p, port);
        match (input.port, &input.payload) {
            ("episode", Payload::Text(_)) => {
                let e = get_int(p, "episode", "episode")?.context("port 'episode': missing metadata 'episode'")?;
                match get_str(p, "episode", "event")? {
                    Some("done") => {
                        let success = matches!(p.get("success"), Some(Parameter::Bool(true)));
                        let executed = get_int(p, "episode", "steps")?.and_then(|n| usize::try_from(n).ok());
                        self.on_done(e, success, executed)
                    }
                    // The reset travels on its own input queue and may arrive after the
                    // episode's first frames: those stay buffered.
                    Some("reset") => {
                        if self.last_done.is_none_or(|d| e > d) {
                            self.enter_episode(e);
                        }
                        Ok(())
                    }
                    _ => Ok(()),
                }
            }
            ("action", Payload::Tensor(t)) => {
                let (e, s) = ids("action")?;
                let v = t.values::<f32>()?.into_owned();
                if v.iter().any(|x| !x.is_finite()) {
                    bail!("port 'action': non-finite values at episode {e} step {s}; dropped");
                }
                if let Some(slot) = self.slot(e, s) {
                    slot.action = Some(v);
                }
                self.settle(e)
            }
            (port, Payload::Image(img)) => {
                let Some(v) = VIEW_PORTS.iter().position(|x| *x == port) else { bail!("port '{port}': not a camera port") };
                if v >= self.views {
                    return Ok(());
                }
                let (e, s) = ids(port)?;
                if let Some(slot) = self.slot(e, s) {
                    slot.images[v] = Some((img.width, img.height, img.rgb().to_vec()));
                }
                self.settle(e)
            }
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }

    /// A rollout still waiting for late frames is handed over with what arrived, and the
    /// node waits for the writer's thread to append what it was given.
    fn on_stop(&mut self, _out: &mut Outputs) -> anyhow::Result<()> {
        let flushed = self.flush_pending();
        let finished = self.worker.as_mut().map_or(Ok(()), Worker::finish);
        flushed.and(finished)
    }
}

/// The bank's header against the memory run: its encoders and its views (online growth
/// needs the full bank). Checked before the slow open, and again by [`MemoryWriter::new`].
fn check_bank(path: &std::path::Path, h: &BankHeader, mem: &LoadedMemory) -> anyhow::Result<()> {
    if h.encoders != mem.id {
        bail!("bank {} was built by encoders {}, the memory run has {}", path.display(), h.encoders, mem.id);
    }
    if h.layout.views != mem.cfg.views {
        bail!(
            "bank {} has {} views, the memory {}: online growth needs the full bank (not a `memory deploy-bank` export)",
            path.display(),
            h.layout.views,
            mem.cfg.views
        );
    }
    Ok(())
}
