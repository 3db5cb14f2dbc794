//! `iceoryx2-bridge`: the policy graph for a robot process that does not run
//! dora.
//!
//! The robot talks to two iceoryx2 publish/subscribe services (IPC, shared
//! memory), named from env `SERVICE` (default `unimpa`):
//!
//! | service | direction | payload |
//! |---|---|---|
//! | `{SERVICE}/observation` | robot -> policy | [`Observation`] (`unimpa::Observation`) |
//! | `{SERVICE}/action` | policy -> robot | [`ActionCommand`] (`unimpa::ActionCommand`) |
//!
//! Both payloads are fixed-size `#[repr(C)]` types: the robot writes its
//! camera frames straight into the loaned shared-memory sample and this node
//! reads them in place (no serialization of images). The layout is printed by
//! `iceoryx2-bridge --layout`; `python/unimpa_iceoryx2.py` is its ctypes
//! mirror (and a small client) for Python robot code.
//!
//! In the graph this node takes the sim's place. A `tick` (a
//! `dora/timer/millis/N`) polls the observation service; each observation
//! becomes the sim's message group with `episode`/`step` metadata: at step 0
//! the `episode` `reset` event and the `instruction`, then `image_main`,
//! `image_wrist` and `state` (the broker plans on `state`). A robot's
//! [`KIND_DONE`] message becomes the `episode` `done` event (metadata
//! `success`, which online memory growth uses), [`KIND_END`] the
//! `end_of_run` event, after which this node leaves. Every `action` that
//! leaves the safety envelope (the step's command, finite and in limits, with
//! `hold` set when it is a safety hold) is published as an [`ActionCommand`]
//! for the step it answers. Chunking and re-planning stay in the graph (the
//! chunk broker), so the robot receives what the envelope approved, one
//! command per control step.
//!
//! A malformed observation (sizes beyond the payload, a state of the wrong
//! size or non-finite, an instruction that is not UTF-8, a step that goes
//! backwards) is logged with the reason, counted and dropped.
//!
//! **One robot drives the policy at a time.** The first publisher on
//! `{SERVICE}/observation` owns the bridge; observations of any other
//! publisher are dropped (counted in `foreign`, logged with the reason) so two
//! robot processes can never interleave their steps in one episode. When the
//! owner's publisher is gone (its process ended, or crashed and iceoryx2
//! removed the dead node's ports), the next publisher takes over and starts
//! with a fresh episode at step 0.

use anyhow::{anyhow, bail, Context};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use unimpa_msg::node::env_parse;
use unimpa_msg::{
    Bindings, DType, Dim, ImageMsg, Input, MetadataParameters, NodeSchema, Operator, Outputs, Parameter, Payload, PortSpec,
    TensorMsg,
};

/// Largest camera frame per view: 256 x 256 rgb8 (the policy resizes views to its own resolution).
pub const MAX_VIEW_BYTES: usize = 256 * 256 * 3;
/// Views per observation (main and wrist camera).
pub const MAX_VIEWS: usize = 2;
/// Largest robot state vector.
pub const MAX_STATE: usize = 32;
/// Largest instruction, in UTF-8 bytes.
pub const MAX_INSTRUCTION: usize = 256;
/// Largest action vector.
pub const MAX_ACTION: usize = 32;

/// [`Observation::kind`]: one control step's observation.
pub const KIND_STEP: u32 = 0;
/// [`Observation::kind`]: the episode ended (`success` says how); no images read.
pub const KIND_DONE: u32 = 1;
/// [`Observation::kind`]: the robot is leaving; the graph ends.
pub const KIND_END: u32 = 2;

/// One observation, robot -> policy, on `{SERVICE}/observation`.
#[repr(C)]
#[derive(ZeroCopySend)]
#[type_name("unimpa::Observation")]
pub struct Observation {
    /// The robot's episode counter.
    pub episode: u64,
    /// Control step within the episode; 0 starts an episode.
    pub step: u64,
    /// [`KIND_STEP`], [`KIND_DONE`] or [`KIND_END`].
    pub kind: u32,
    /// With [`KIND_DONE`]: 1 if the episode succeeded.
    pub success: u32,
    /// Width and height of every view, in pixels.
    pub width: u32,
    pub height: u32,
    /// Views used (1 or 2): `images[0]` main camera, `images[1]` wrist camera.
    pub views: u32,
    /// Entries of `state` used.
    pub state_dim: u32,
    /// Bytes of `instruction` used (UTF-8, needed at step 0).
    pub instruction_len: u32,
    pub reserved: u32,
    /// Robot state in raw units (the policy's state layout).
    pub state: [f32; MAX_STATE],
    pub instruction: [u8; MAX_INSTRUCTION],
    /// rgb8, row-major, `height * width * 3` bytes used per view.
    pub images: [[u8; MAX_VIEW_BYTES]; MAX_VIEWS],
}

// iceoryx2 needs `Debug` on payloads; the header is what helps in a log.
impl std::fmt::Debug for Observation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Observation")
            .field("episode", &self.episode)
            .field("step", &self.step)
            .field("kind", &self.kind)
            .field("success", &self.success)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("views", &self.views)
            .field("state_dim", &self.state_dim)
            .field("instruction_len", &self.instruction_len)
            .finish_non_exhaustive()
    }
}

/// One command, policy -> robot, on `{SERVICE}/action`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("unimpa::ActionCommand")]
pub struct ActionCommand {
    /// The observation (episode, step) this command answers.
    pub episode: u64,
    pub step: u64,
    /// 1: a safety hold (policy lost, non-finite output, watchdog), not a policy action.
    pub hold: u32,
    /// Entries of `action` used.
    pub dim: u32,
    /// Raw units, finite and inside the envelope's limits.
    pub action: [f32; MAX_ACTION],
}

/// Payload layouts as JSON: {type: {size, align, type_name, fields: {name: offset}}}.
pub fn layout_json() -> serde_json::Value {
    use std::mem::{align_of, offset_of, size_of};
    serde_json::json!({
        "Observation": {
            "type_name": "unimpa::Observation",
            "size": size_of::<Observation>(),
            "align": align_of::<Observation>(),
            "fields": {
                "episode": offset_of!(Observation, episode),
                "step": offset_of!(Observation, step),
                "kind": offset_of!(Observation, kind),
                "success": offset_of!(Observation, success),
                "width": offset_of!(Observation, width),
                "height": offset_of!(Observation, height),
                "views": offset_of!(Observation, views),
                "state_dim": offset_of!(Observation, state_dim),
                "instruction_len": offset_of!(Observation, instruction_len),
                "reserved": offset_of!(Observation, reserved),
                "state": offset_of!(Observation, state),
                "instruction": offset_of!(Observation, instruction),
                "images": offset_of!(Observation, images),
            }
        },
        "ActionCommand": {
            "type_name": "unimpa::ActionCommand",
            "size": size_of::<ActionCommand>(),
            "align": align_of::<ActionCommand>(),
            "fields": {
                "episode": offset_of!(ActionCommand, episode),
                "step": offset_of!(ActionCommand, step),
                "hold": offset_of!(ActionCommand, hold),
                "dim": offset_of!(ActionCommand, dim),
                "action": offset_of!(ActionCommand, action),
            }
        },
        "constants": {
            "MAX_VIEW_BYTES": MAX_VIEW_BYTES, "MAX_VIEWS": MAX_VIEWS, "MAX_STATE": MAX_STATE,
            "MAX_INSTRUCTION": MAX_INSTRUCTION, "MAX_ACTION": MAX_ACTION,
            "KIND_STEP": KIND_STEP, "KIND_DONE": KIND_DONE, "KIND_END": KIND_END,
        }
    })
}

/// What one observation sample asks the graph to do, validated.
#[derive(Debug, PartialEq)]
pub enum RobotMessage<'a> {
    Step {
        episode: i64,
        step: i64,
        /// Set at step 0.
        instruction: Option<&'a str>,
        width: usize,
        height: usize,
        views: Vec<&'a [u8]>,
        state: &'a [f32],
    },
    Done {
        episode: i64,
        step: i64,
        success: bool,
    },
    End,
}

impl Observation {
    /// Checks the sample's header against the payload's capacity and the
    /// policy's state size, and borrows the used parts (no copy).
    pub fn parse(&self, state_dim: usize) -> anyhow::Result<RobotMessage<'_>> {
        let episode = i64::try_from(self.episode).map_err(|_| anyhow!("episode {} does not fit an i64", self.episode))?;
        let step = i64::try_from(self.step).map_err(|_| anyhow!("step {} does not fit an i64", self.step))?;
        match self.kind {
            KIND_END => return Ok(RobotMessage::End),
            KIND_DONE => return Ok(RobotMessage::Done { episode, step, success: self.success != 0 }),
            KIND_STEP => {}
            k => bail!("kind = {k}: expected {KIND_STEP} (step), {KIND_DONE} (done) or {KIND_END} (end)"),
        }
        let views = self.views as usize;
        if !(1..=MAX_VIEWS).contains(&views) {
            bail!("views = {views}: expected 1 or {MAX_VIEWS}");
        }
        let (width, height) = (self.width as usize, self.height as usize);
        let bytes = width.checked_mul(height).and_then(|n| n.checked_mul(3)).unwrap_or(usize::MAX);
        if width == 0 || height == 0 || bytes > MAX_VIEW_BYTES {
            bail!("image {width}x{height}: expected 1..={MAX_VIEW_BYTES} bytes of rgb8 per view (at most 256x256)");
        }
        if self.state_dim as usize != state_dim {
            bail!("state_dim = {}: the policy expects {state_dim} (env STATE_DIM)", self.state_dim);
        }
        let state = &self.state[..state_dim];
        if let Some(i) = state.iter().position(|v| !v.is_finite()) {
            bail!("state[{i}] = {}: non-finite", state[i]);
        }
        let instruction = if step == 0 {
            let n = self.instruction_len as usize;
            if n == 0 || n > MAX_INSTRUCTION {
                bail!("instruction_len = {n} at step 0: expected 1..={MAX_INSTRUCTION} bytes");
            }
            Some(std::str::from_utf8(&self.instruction[..n]).map_err(|e| anyhow!("instruction: not UTF-8 ({e})"))?)
        } else {
            None
        };
        let views = self.images[..views].iter().map(|v| &v[..bytes]).collect();
        Ok(RobotMessage::Step { episode, step, instruction, width, height, views, state })
    }
}

const OUT_VIEWS: [&str; MAX_VIEWS] = ["image_main", "image_wrist"];

/// The node: iceoryx2 ports plus the episode bookkeeping.
pub struct Iceoryx2Bridge {
    observations: Subscriber<ipc::Service, Observation, ()>,
    /// The observation service, to see which publishers are still connected.
    observation_service: iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, Observation, ()>,
    /// The publisher whose observations are forwarded (the first one seen).
    owner: Option<iceoryx2::identifiers::UniquePublisherId>,
    /// Observations dropped because another publisher owns the bridge.
    pub foreign: u64,
    actions: Publisher<ipc::Service, ActionCommand, ()>,
    // Keeps the iceoryx2 node (and with it the services) alive for the ports' lifetime.
    _node: Node<ipc::Service>,
    pub service: String,
    state_dim: usize,
    action_dim: usize,
    /// (episode, last step) forwarded.
    last: Option<(i64, i64)>,
    pub forwarded: u64,
    pub published: u64,
    pub dropped: u64,
    done: bool,
}

fn service_name(s: &str) -> anyhow::Result<ServiceName> {
    ServiceName::new(s).map_err(|e| anyhow!("iceoryx2 service name '{s}': {e:?}"))
}

impl Iceoryx2Bridge {
    /// Opens (or creates) `{service}/observation` and `{service}/action`.
    pub fn open(service: &str, state_dim: usize, action_dim: usize) -> anyhow::Result<Self> {
        if state_dim == 0 || state_dim > MAX_STATE {
            bail!("env STATE_DIM = {state_dim}: expected 1..={MAX_STATE} (the payload's capacity)");
        }
        if action_dim == 0 || action_dim > MAX_ACTION {
            bail!("env ACTION_DIM = {action_dim}: expected 1..={MAX_ACTION} (the payload's capacity)");
        }
        // dora owns SIGINT/SIGTERM handling for its nodes.
        let node = NodeBuilder::new()
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| anyhow!("iceoryx2 node: {e:?}"))?;
        let obs = node
            .service_builder(&service_name(&format!("{service}/observation"))?)
            .publish_subscribe::<Observation>()
            .open_or_create()
            .map_err(|e| anyhow!("iceoryx2 service '{service}/observation': {e:?} (a peer built with another payload layout or iceoryx2 version?)"))?;
        let act = node
            .service_builder(&service_name(&format!("{service}/action"))?)
            .publish_subscribe::<ActionCommand>()
            .open_or_create()
            .map_err(|e| {
                anyhow!(
                    "iceoryx2 service '{service}/action': {e:?} (a peer built with another payload layout or iceoryx2 version?)"
                )
            })?;
        let observations = obs.subscriber_builder().create().map_err(|e| anyhow!("iceoryx2 subscriber: {e:?}"))?;
        let actions = act.publisher_builder().create().map_err(|e| anyhow!("iceoryx2 publisher: {e:?}"))?;
        tracing::info!(service, "iceoryx2 services open: {service}/observation (in), {service}/action (out)");
        Ok(Self {
            observations,
            observation_service: obs,
            owner: None,
            foreign: 0,
            actions,
            _node: node,
            service: service.to_string(),
            state_dim,
            action_dim,
            last: None,
            forwarded: 0,
            published: 0,
            dropped: 0,
            done: false,
        })
    }

    /// Forwards every observation waiting in the service to the graph.
    pub fn poll(&mut self, out: &mut Outputs) -> anyhow::Result<()> {
        while let Some(sample) = self.observations.receive().map_err(|e| anyhow!("iceoryx2 receive: {e:?}"))? {
            if self.done {
                continue;
            }
            if !self.accept_from(sample.header().publisher_id()) {
                self.foreign += 1;
                // The first refusal and then every 100th: a second robot at its control rate
                // must not flood the log.
                if self.foreign % 100 == 1 {
                    tracing::error!(
                        episode = sample.episode,
                        step = sample.step,
                        foreign = self.foreign,
                        service = %self.service,
                        "observation from a second robot publisher dropped: another publisher drives the policy \
                         (one robot at a time; it takes over when the first one's publisher is gone)"
                    );
                }
                continue;
            }
            if let Err(e) = self.forward(&sample, out) {
                self.dropped += 1;
                tracing::error!(
                    episode = sample.episode,
                    step = sample.step,
                    dropped = self.dropped,
                    "observation from the robot dropped: {e:#}"
                );
            }
        }
        Ok(())
    }

    /// Whether an observation of publisher `from` is forwarded: yes for the owner, and
    /// for a new publisher once the owner's is no longer connected (it then owns the bridge).
    fn accept_from(&mut self, from: iceoryx2::identifiers::UniquePublisherId) -> bool {
        match self.owner {
            Some(o) if o == from => true,
            Some(o) if self.publisher_connected(o) => false,
            previous => {
                if previous.is_some() {
                    tracing::warn!(service = %self.service, "the robot publisher that drove the policy is gone; a new one takes over");
                    // The new robot starts its own episode at step 0.
                    self.last = None;
                }
                self.owner = Some(from);
                true
            }
        }
    }

    fn publisher_connected(&self, id: iceoryx2::identifiers::UniquePublisherId) -> bool {
        let mut found = false;
        self.observation_service.dynamic_config().list_publishers(|p| {
            found = p.publisher_id == id;
            if found {
                CallbackProgression::Stop
            } else {
                CallbackProgression::Continue
            }
        });
        found
    }

    fn forward(&mut self, obs: &Observation, out: &mut Outputs) -> anyhow::Result<()> {
        let ids = |e: i64, t: i64| {
            let mut m = MetadataParameters::new();
            m.insert("episode".into(), Parameter::Integer(e));
            m.insert("step".into(), Parameter::Integer(t));
            m
        };
        match obs.parse(self.state_dim)? {
            RobotMessage::End => {
                out.text("episode", &["end_of_run"], &{
                    let mut m = MetadataParameters::new();
                    m.insert("event".into(), Parameter::String("end_of_run".into()));
                    m
                })?;
                tracing::info!(forwarded = self.forwarded, published = self.published, "robot left: end of run");
                self.done = true;
            }
            RobotMessage::Done { episode, step, success } => {
                let mut m = ids(episode, step);
                m.insert("event".into(), Parameter::String("done".into()));
                m.insert("success".into(), Parameter::Bool(success));
                m.insert("steps".into(), Parameter::Integer(step));
                out.text("episode", &["done"], &m)?;
                tracing::info!(episode, steps = step, success, "episode done (robot)");
            }
            RobotMessage::Step { episode, step, instruction, width, height, views, state } => {
                match self.last {
                    Some((e, t)) if e == episode && step <= t => {
                        bail!("step {step} of episode {episode} after step {t}: steps must increase")
                    }
                    Some((e, _)) if e == episode => {}
                    _ if step != 0 => bail!("episode {episode} starts at step {step}: expected step 0 (with the instruction)"),
                    _ => {}
                }
                let m = ids(episode, step);
                if let Some(text) = instruction {
                    let mut r = m.clone();
                    r.insert("event".into(), Parameter::String("reset".into()));
                    out.text("episode", &["reset"], &r)?;
                    out.text("instruction", &[text], &m)?;
                }
                for (v, bytes) in views.into_iter().enumerate() {
                    out.image(OUT_VIEWS[v], &ImageMsg::from_rgb8(width, height, bytes.to_vec())?, &m)?;
                }
                out.tensor("state", &TensorMsg::from_vec(&[state.len()], state.to_vec())?, &m)?;
                self.last = Some((episode, step));
                self.forwarded += 1;
            }
        }
        Ok(())
    }

    /// Publishes the envelope's command for (episode, step).
    pub fn publish(&mut self, values: &[f32], params: &MetadataParameters) -> anyhow::Result<()> {
        if values.len() != self.action_dim {
            bail!("action of {} values: expected ACTION_DIM = {}", values.len(), self.action_dim);
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            bail!("action[{i}] = {}: non-finite, not sent to the robot", values[i]);
        }
        let (episode, step) = unimpa_msg::meta::episode_step(params, "action")?;
        let hold = matches!(params.get("hold"), Some(Parameter::Bool(true)));
        let mut cmd = ActionCommand {
            episode: u64::try_from(episode).context("episode < 0")?,
            step: u64::try_from(step).context("step < 0")?,
            hold: hold as u32,
            dim: values.len() as u32,
            action: [0.0; MAX_ACTION],
        };
        cmd.action[..values.len()].copy_from_slice(values);
        let sample = self.actions.loan_uninit().map_err(|e| anyhow!("iceoryx2 loan: {e:?}"))?;
        sample.write_payload(cmd).send().map_err(|e| anyhow!("iceoryx2 send: {e:?}"))?;
        self.published += 1;
        Ok(())
    }
}

impl Operator for Iceoryx2Bridge {
    fn schema() -> NodeSchema {
        NodeSchema::new("iceoryx2-bridge", "a non-dora robot process over iceoryx2: observations in, safe commands out")
            .param("SD", Some("STATE_DIM"), Some(4))
            .param("AD", Some("ACTION_DIM"), Some(4))
            .param("H", None, None)
            .param("W", None, None)
            .input("tick", PortSpec::timer().describe("dora/timer/millis/N: how often the observation service is polled"))
            .input(
                "action",
                PortSpec::tensor(DType::Float32, &[Dim::Sym("AD".into())])
                    .describe("the safety envelope's command (metadata episode/step, hold)"),
            )
            .output("image_main", PortSpec::image(Dim::Sym("H".into()), Dim::Sym("W".into())).describe("rgb8, episode/step"))
            .output("image_wrist", PortSpec::image(Dim::Sym("H".into()), Dim::Sym("W".into())))
            .output("state", PortSpec::tensor(DType::Float32, &[Dim::Sym("SD".into())]))
            .output("instruction", PortSpec::text())
            .output("episode", PortSpec::text().describe("reset / done (success) / end_of_run"))
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, _b: &Bindings) -> anyhow::Result<Self> {
        let service = env("SERVICE").unwrap_or_else(|| "unimpa".to_string());
        let state_dim = env_parse(env, "STATE_DIM", 4, "an integer")?;
        let action_dim = env_parse(env, "ACTION_DIM", 4, "an integer")?;
        Self::open(&service, state_dim, action_dim)
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        match (input.port, input.payload) {
            ("tick", _) => self.poll(out),
            ("action", Payload::Tensor(t)) => self.publish(&t.values::<f32>()?, input.params),
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }

    fn finished(&self) -> bool {
        self.done
    }

    fn on_stop(&mut self, _out: &mut Outputs) -> anyhow::Result<()> {
        tracing::info!(
            forwarded = self.forwarded,
            published = self.published,
            dropped = self.dropped,
            foreign = self.foreign,
            service = %self.service,
            "iceoryx2 bridge stopped"
        );
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float32Array, UInt8Array};
    use std::sync::Arc;
    use unimpa_msg::node::Outgoing;
    use unimpa_msg::Dispatcher;

    /// A robot-side peer in the same process: its own iceoryx2 node and ports.
    struct Peer {
        publisher: Publisher<ipc::Service, Observation, ()>,
        subscriber: Subscriber<ipc::Service, ActionCommand, ()>,
        _node: Node<ipc::Service>,
    }

    impl Peer {
        fn new(service: &str) -> Self {
            let node = NodeBuilder::new().signal_handling_mode(SignalHandlingMode::Disabled).create::<ipc::Service>().unwrap();
            let obs = node
                .service_builder(&service_name(&format!("{service}/observation")).unwrap())
                .publish_subscribe::<Observation>()
                .open_or_create()
                .unwrap();
            let act = node
                .service_builder(&service_name(&format!("{service}/action")).unwrap())
                .publish_subscribe::<ActionCommand>()
                .open_or_create()
                .unwrap();
            Self {
                publisher: obs.publisher_builder().create().unwrap(),
                subscriber: act.subscriber_builder().create().unwrap(),
                _node: node,
            }
        }

        /// Writes an observation into the loaned sample in place (a zeroed
        /// sample is a valid `Observation`: every field is an integer or float).
        fn send(&self, fill: impl FnOnce(&mut Observation)) {
            let mut s = self.publisher.loan_uninit().unwrap();
            let p = s.payload_mut().as_mut_ptr();
            // SAFETY: all-zero bytes are a valid value of this plain-old-data type.
            let s = unsafe {
                std::ptr::write_bytes(p, 0, 1);
                fill(&mut *p);
                s.assume_init()
            };
            s.send().unwrap();
        }
    }

    fn unique_service(tag: &str) -> String {
        format!("unimpa-test-{tag}-{}", std::process::id())
    }

    fn env_for(service: String) -> impl Fn(&str) -> Option<String> {
        move |k: &str| (k == "SERVICE").then(|| service.clone())
    }

    fn tick(d: &mut Dispatcher<Iceoryx2Bridge>) -> Vec<(String, Outgoing)> {
        d.handle("tick", Arc::new(UInt8Array::from(Vec::<u8>::new())), &MetadataParameters::new())
    }

    fn step_obs(o: &mut Observation, step: u64) {
        o.episode = 3;
        o.step = step;
        o.kind = KIND_STEP;
        o.width = 4;
        o.height = 2;
        o.views = 2;
        o.state_dim = 4;
        o.state[..4].copy_from_slice(&[0.1, 0.2, 0.3, 1.0]);
        let text = b"press the button";
        o.instruction[..text.len()].copy_from_slice(text);
        o.instruction_len = text.len() as u32;
        for (v, img) in o.images.iter_mut().enumerate() {
            for (i, b) in img[..4 * 2 * 3].iter_mut().enumerate() {
                *b = (10 * v + i) as u8;
            }
        }
    }

    #[test]
    fn a_robot_observation_becomes_the_sims_messages_and_the_command_goes_back() {
        let service = unique_service("roundtrip");
        let mut d = Dispatcher::<Iceoryx2Bridge>::new(&env_for(service.clone())).unwrap();
        let peer = Peer::new(&service);
        assert!(tick(&mut d).is_empty(), "nothing published yet");

        peer.send(|o| step_obs(o, 0));
        let out = tick(&mut d);
        let ports: Vec<&str> = out.iter().map(|(p, _)| p.as_str()).collect();
        assert_eq!(ports, ["episode", "instruction", "image_main", "image_wrist", "state"]);
        for (_, o) in &out {
            let Outgoing::Array(m, _) = o else { panic!("array expected") };
            assert_eq!((m.get("episode"), m.get("step")), (Some(&Parameter::Integer(3)), Some(&Parameter::Integer(0))));
        }
        let (_, Outgoing::Array(m, a)) = &out[0] else { panic!() };
        assert_eq!(m.get("event"), Some(&Parameter::String("reset".into())));
        assert_eq!(a.len(), 1);
        let (_, Outgoing::Array(m, a)) = &out[3] else { panic!() };
        let img = ImageMsg::decode("image_wrist", a.clone(), m).unwrap();
        assert_eq!((img.width, img.height), (4, 2));
        assert_eq!(img.rgb(), (0..24).map(|i| (10 + i) as u8).collect::<Vec<_>>().as_slice());
        let (_, Outgoing::Array(_, a)) = &out[4] else { panic!() };
        let s = a.as_any().downcast_ref::<Float32Array>().unwrap();
        assert_eq!(s.values().as_ref(), &[0.1, 0.2, 0.3, 1.0]);

        // The envelope's command for step 0 reaches the robot with its ids and hold flag.
        let mut meta = TensorMsg::from_vec(&[4], vec![0f32; 4]).unwrap().params();
        meta.insert("episode".into(), Parameter::Integer(3));
        meta.insert("step".into(), Parameter::Integer(0));
        assert!(d.handle("action", Arc::new(Float32Array::from(vec![0.5f32, -0.25, 0.0, 1.0])), &meta).is_empty());
        meta.insert("hold".into(), Parameter::Bool(true));
        assert!(d.handle("action", Arc::new(Float32Array::from(vec![0f32; 4])), &meta).is_empty());
        let a = peer.subscriber.receive().unwrap().expect("a command");
        assert_eq!((a.episode, a.step, a.hold, a.dim), (3, 0, 0, 4));
        assert_eq!(&a.action[..4], &[0.5, -0.25, 0.0, 1.0]);
        assert!(a.action[4..].iter().all(|&v| v == 0.0));
        let h = peer.subscriber.receive().unwrap().expect("the hold");
        assert_eq!((h.hold, h.action[..4].to_vec()), (1, vec![0.0; 4]));
        assert_eq!(d.op.published, 2);

        // Step 1: no reset, no instruction.
        peer.send(|o| step_obs(o, 1));
        let out = tick(&mut d);
        assert_eq!(out.iter().map(|(p, _)| p.as_str()).collect::<Vec<_>>(), ["image_main", "image_wrist", "state"]);

        // Done, then end: the events and the node's end.
        peer.send(|o| {
            o.episode = 3;
            o.step = 2;
            o.kind = KIND_DONE;
            o.success = 1;
        });
        peer.send(|o| o.kind = KIND_END);
        let out = tick(&mut d);
        assert_eq!(out.len(), 2);
        let (_, Outgoing::Array(m, _)) = &out[0] else { panic!() };
        assert_eq!((m.get("event"), m.get("success")), (Some(&Parameter::String("done".into())), Some(&Parameter::Bool(true))));
        let (_, Outgoing::Array(m, _)) = &out[1] else { panic!() };
        assert_eq!(m.get("event"), Some(&Parameter::String("end_of_run".into())));
        assert!(d.op.finished());
    }

    #[test]
    fn malformed_observations_are_dropped_and_the_bridge_keeps_going() {
        let service = unique_service("faults");
        let mut d = Dispatcher::<Iceoryx2Bridge>::new(&env_for(service.clone())).unwrap();
        let peer = Peer::new(&service);
        let bad: Vec<(&str, Box<dyn Fn(&mut Observation)>)> = vec![
            (
                "oversized image",
                Box::new(|o| {
                    o.width = 300;
                    o.height = 300;
                }),
            ),
            ("zero views", Box::new(|o| o.views = 0)),
            ("wrong state size", Box::new(|o| o.state_dim = 7)),
            ("NaN state", Box::new(|o| o.state[2] = f32::NAN)),
            ("bad UTF-8", Box::new(|o| o.instruction[0] = 0xff)),
            ("no instruction at step 0", Box::new(|o| o.instruction_len = 0)),
            ("unknown kind", Box::new(|o| o.kind = 9)),
            ("episode starting at step 5", Box::new(|o| o.step = 5)),
        ];
        for (i, (what, f)) in bad.iter().enumerate() {
            peer.send(|o| {
                step_obs(o, 0);
                f(o)
            });
            assert!(tick(&mut d).is_empty(), "{what} was forwarded");
            assert_eq!(d.op.dropped, i as u64 + 1, "{what}");
        }
        // A good one still goes through, and a repeated step is refused.
        peer.send(|o| step_obs(o, 0));
        assert_eq!(tick(&mut d).len(), 5);
        peer.send(|o| step_obs(o, 0));
        assert!(tick(&mut d).is_empty());
        assert_eq!(d.op.dropped, bad.len() as u64 + 1);
        // Commands: wrong size or non-finite never reach the robot.
        let meta = |n: usize| {
            let mut m = TensorMsg::from_vec(&[n], vec![0f32; n]).unwrap().params();
            m.insert("episode".into(), Parameter::Integer(3));
            m.insert("step".into(), Parameter::Integer(0));
            m
        };
        assert!(d.handle("action", Arc::new(Float32Array::from(vec![0f32; 3])), &meta(3)).is_empty());
        let mut nan = vec![0f32; 4];
        nan[1] = f32::INFINITY;
        let m = meta(4);
        let _ = d.handle("action", Arc::new(Float32Array::from(nan)), &m);
        assert!(peer.subscriber.receive().unwrap().is_none());
        assert_eq!(d.op.published, 0);
        let bad_env = |k: &str| match k {
            "STATE_DIM" => Some("40".to_string()),
            "SERVICE" => Some(unique_service("env")),
            _ => None,
        };
        let e = Dispatcher::<Iceoryx2Bridge>::new(&bad_env).err().unwrap().to_string();
        assert!(e.contains("STATE_DIM = 40"), "{e}");
    }

    #[test]
    fn one_robot_drives_at_a_time_and_the_next_takes_over_when_it_leaves() {
        let service = unique_service("owner");
        let mut d = Dispatcher::<Iceoryx2Bridge>::new(&env_for(service.clone())).unwrap();
        let first = Peer::new(&service);
        let second = Peer::new(&service);
        first.send(|o| step_obs(o, 0));
        assert_eq!(tick(&mut d).len(), 5, "the first robot's step 0");
        // A second robot's observations (even a valid next step) are never interleaved.
        second.send(|o| step_obs(o, 1));
        second.send(|o| step_obs(o, 0));
        assert!(tick(&mut d).is_empty());
        assert_eq!((d.op.foreign, d.op.dropped), (2, 0));
        first.send(|o| step_obs(o, 1));
        assert_eq!(tick(&mut d).len(), 3, "the owner goes on");
        // The owner leaves: the second robot takes over with a fresh episode at step 0
        // (the same episode number as the first's is fine: a new owner starts over).
        drop(first);
        second.send(|o| step_obs(o, 0));
        let out = tick(&mut d);
        assert_eq!(
            out.iter().map(|(p, _)| p.as_str()).collect::<Vec<_>>(),
            ["episode", "instruction", "image_main", "image_wrist", "state"]
        );
        assert_eq!(d.op.foreign, 2);
        // And the first robot, were it to come back, is now the foreign one.
        let third = Peer::new(&service);
        third.send(|o| step_obs(o, 0));
        assert!(tick(&mut d).is_empty());
        assert_eq!(d.op.foreign, 3);
    }

    #[test]
    fn the_layout_is_c_compatible_and_fixed() {
        let l = layout_json();
        // Header: 2 x u64 + 8 x u32 = 48 bytes, then the arrays in order, no padding.
        let o = &l["Observation"]["fields"];
        assert_eq!(o["reserved"], 44);
        assert_eq!(o["state"], 48);
        assert_eq!(o["instruction"], 48 + 4 * MAX_STATE);
        assert_eq!(o["images"], 48 + 4 * MAX_STATE + MAX_INSTRUCTION);
        assert_eq!(l["Observation"]["size"], 48 + 4 * MAX_STATE + MAX_INSTRUCTION + MAX_VIEWS * MAX_VIEW_BYTES);
        assert_eq!(l["Observation"]["align"], 8);
        assert_eq!(l["ActionCommand"]["fields"]["action"], 24);
        assert_eq!(l["ActionCommand"]["size"], 24 + 4 * MAX_ACTION);
    }
}
