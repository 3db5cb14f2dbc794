//! `safety-envelope`: every action that reaches the robot goes through here.
//!
//! Per incoming action (raw robot units, e.g. the chunk broker's output),
//! in this order:
//!
//! 1. any non-finite value -> the last safe action is held (zero motion on
//!    the translation dims by default) and a `nonfinite` event is raised;
//! 2. per-dimension limits `[ACTION_LOW, ACTION_HIGH]`;
//! 3. step limit: the translation part's norm at most `MAX_STEP` (the
//!    speed limit for delta control);
//! 4. rate limit: each dimension moves at most `MAX_DELTA` from the last
//!    safe action (the acceleration limit);
//! 5. workspace box: with the end-effector position `p` from `state`
//!    (`STATE_EE` dims), the translation is cut so `p + DELTA_SCALE * dp`
//!    stays inside `[WORKSPACE_LOW, WORKSPACE_HIGH]` (the box wins over the
//!    rate limit: stopping at a wall may decelerate faster than `MAX_DELTA`);
//! 6. gripper hysteresis: the gripper dim becomes +1 (close) above `+h`,
//!    -1 (open) below `-h`, and keeps its last state in between.
//!
//! Every clamp is counted by kind and sent as an `event` (text, metadata
//! `kind`, `count`). The watchdog: with `DEADLINE_MS` > 0 and a timer on
//! `tick`, when no fresh action came for `DEADLINE_MS` the node sends the
//! hold action itself at every tick (metadata `hold: true`) and raises
//! `watchdog`; it raises
//! `recovered` when actions resume. Nothing non-finite or out of limits is
//! ever sent.

use anyhow::bail;
use nalgebra::{DVector, Vector3};
use std::collections::BTreeMap;
use std::time::{Duration, Instant};
use unimpa_msg::meta::{carry_ids, episode_step};
use unimpa_msg::node::env_parse;
use unimpa_msg::{
    Bindings, DType, Dim, Input, MetadataParameters, NodeSchema, Operator, Outputs, Parameter, Payload, PortSpec, TensorMsg,
};

/// What the robot gets while there is no safe command.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Hold {
    /// Zero on the translation dims (delta control: stand still), the rest as last sent.
    ZeroMotion,
    /// The last safe action again (position control).
    Last,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Workspace {
    pub low: Vector3<f32>,
    pub high: Vector3<f32>,
    /// Position change per unit of translation action (Meta-World: 1/100).
    pub delta_scale: f32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SafetyConfig {
    pub low: DVector<f32>,
    pub high: DVector<f32>,
    /// Half-open range of the translation dims (for the step limit, the box and holds).
    pub translation: Option<(usize, usize)>,
    pub max_step: Option<f32>,
    pub max_delta: Option<f32>,
    pub workspace: Option<Workspace>,
    /// Gripper dim and hysteresis half-width.
    pub gripper: Option<(usize, f32)>,
    pub hold: Hold,
}

impl SafetyConfig {
    /// Meta-World's `[dx, dy, dz, gripper]` in [-1, 1], no step/rate limit, no box.
    pub fn metaworld() -> Self {
        Self {
            low: DVector::from_element(4, -1.0),
            high: DVector::from_element(4, 1.0),
            translation: Some((0, 3)),
            max_step: None,
            max_delta: None,
            workspace: None,
            gripper: None,
            hold: Hold::ZeroMotion,
        }
    }

    pub fn dim(&self) -> usize {
        self.low.len()
    }

    pub fn validate(&self) -> anyhow::Result<()> {
        let d = self.dim();
        if d == 0 || self.high.len() != d {
            bail!("ACTION_LOW/ACTION_HIGH: expected {d} values each");
        }
        if let Some(i) = (0..d).find(|&i| !(self.low[i].is_finite() && self.high[i].is_finite() && self.low[i] <= self.high[i])) {
            bail!("ACTION_LOW/ACTION_HIGH: dim {i} has [{}, {}], expected finite low <= high", self.low[i], self.high[i]);
        }
        if let Some((a, b)) = self.translation {
            if a >= b || b > d {
                bail!("TRANSLATION = {a}..{b}: expected a range inside 0..{d}");
            }
            if self.workspace.is_some() && b - a != 3 {
                bail!("WORKSPACE_LOW/HIGH need a 3-dim TRANSLATION, got {a}..{b}");
            }
            if let Some(i) = (a..b).find(|&i| !(self.low[i] <= 0.0 && 0.0 <= self.high[i])) {
                bail!("ACTION_LOW/ACTION_HIGH of translation dim {i} must include 0 (standing still is the hold)");
            }
        } else if self.max_step.is_some() || self.workspace.is_some() {
            bail!("MAX_STEP / WORKSPACE_* need TRANSLATION");
        }
        for (k, v) in [("MAX_STEP", self.max_step), ("MAX_DELTA", self.max_delta)] {
            if v.is_some_and(|x| !(x.is_finite() && x > 0.0)) {
                bail!("{k} = {v:?}: expected a number > 0");
            }
        }
        if let Some(w) = &self.workspace {
            if (0..3).any(|i| !(w.low[i] < w.high[i])) || !(w.delta_scale.is_finite() && w.delta_scale > 0.0) {
                bail!("WORKSPACE_LOW < WORKSPACE_HIGH per axis and DELTA_SCALE > 0 expected");
            }
        }
        if let Some((g, h)) = self.gripper {
            if g >= d || !(h.is_finite() && (0.0..1.0).contains(&h)) {
                bail!("GRIPPER = {g}, GRIPPER_HYSTERESIS = {h}: expected a dim < {d} and 0 <= h < 1");
            }
        }
        Ok(())
    }
}

/// What one action became.
#[derive(Debug, Clone, PartialEq)]
pub struct Filtered {
    pub action: Vec<f32>,
    /// Clamps applied (kinds), empty when the action passed unchanged.
    pub clamps: Vec<&'static str>,
}

/// The envelope's state: the last safe action and the gripper state.
#[derive(Debug, Clone)]
pub struct SafetyEnvelope {
    pub cfg: SafetyConfig,
    last: DVector<f32>,
    grip_closed: Option<bool>,
    pub counts: BTreeMap<&'static str, u64>,
}

impl SafetyEnvelope {
    pub fn new(cfg: SafetyConfig) -> anyhow::Result<Self> {
        cfg.validate()?;
        // Start from the safe point nearest zero.
        let last = DVector::from_iterator(cfg.dim(), (0..cfg.dim()).map(|i| 0f32.clamp(cfg.low[i], cfg.high[i])));
        Ok(Self { cfg, last, grip_closed: None, counts: BTreeMap::new() })
    }

    pub fn last(&self) -> &[f32] {
        self.last.as_slice()
    }

    /// The hold command (also what the watchdog sends).
    pub fn hold(&mut self) -> Vec<f32> {
        let mut h = self.last.clone();
        if let (Hold::ZeroMotion, Some((a, b))) = (self.cfg.hold, self.cfg.translation) {
            for i in a..b {
                h[i] = 0f32.clamp(self.cfg.low[i], self.cfg.high[i]);
            }
        }
        self.last = h.clone();
        h.as_slice().to_vec()
    }

    fn count(&mut self, kind: &'static str, clamps: &mut Vec<&'static str>) {
        *self.counts.entry(kind).or_default() += 1;
        clamps.push(kind);
    }

    /// Filters one action; `ee` is the current end-effector position, when known.
    pub fn filter(&mut self, action: &[f32], ee: Option<Vector3<f32>>) -> Filtered {
        let c = self.cfg.clone();
        let mut clamps = Vec::new();
        if action.len() != c.dim()
            || action.iter().any(|v| !v.is_finite())
            || ee.is_some_and(|p| p.iter().any(|v| !v.is_finite()))
        {
            let kind = if action.len() != c.dim() { "wrong_dim" } else { "nonfinite" };
            self.count(kind, &mut clamps);
            return Filtered { action: self.hold(), clamps };
        }
        let mut a = DVector::from_column_slice(action);
        // 2. per-dimension limits
        let clipped = a.zip_zip_map(&c.low, &c.high, |x, lo, hi| x.clamp(lo, hi));
        if clipped != a {
            self.count("limit", &mut clamps);
            a = clipped;
        }
        // 3. step (speed) limit on the translation
        if let (Some((t0, t1)), Some(ms)) = (c.translation, c.max_step) {
            let n = a.rows(t0, t1 - t0).norm();
            if n > ms {
                let k = ms / n;
                for i in t0..t1 {
                    a[i] *= k;
                }
                self.count("step", &mut clamps);
            }
        }
        // 4. rate (acceleration) limit; not on a hysteresis gripper, which switches -1 <-> +1
        if let Some(md) = c.max_delta {
            let before = a.clone();
            for i in (0..c.dim()).filter(|i| c.gripper.is_none_or(|(g, _)| g != *i)) {
                a[i] = a[i].clamp(self.last[i] - md, self.last[i] + md);
            }
            if a != before {
                self.count("rate", &mut clamps);
            }
        }
        // 5. workspace box: p + s * dp inside [low, high] per axis; an axis already
        // outside the box may stay or move back in, never further out.
        if let (Some(w), Some((t0, _)), Some(p)) = (&c.workspace, c.translation, ee) {
            let mut hit = false;
            for j in 0..3 {
                let lo = ((w.low[j] - p[j]) / w.delta_scale).min(0.0);
                let hi = ((w.high[j] - p[j]) / w.delta_scale).max(0.0);
                let x = a[t0 + j];
                let y = x.clamp(lo, hi);
                if y != x {
                    a[t0 + j] = y;
                    hit = true;
                }
            }
            if hit {
                self.count("workspace", &mut clamps);
            }
        }
        // 6. gripper hysteresis
        if let Some((g, h)) = c.gripper {
            let closed = if a[g] > h {
                true
            } else if a[g] < -h {
                false
            } else {
                self.grip_closed.unwrap_or(a[g] > 0.0)
            };
            self.grip_closed = Some(closed);
            let v = if closed { 1.0f32 } else { -1.0 }.clamp(c.low[g], c.high[g]);
            a[g] = v;
        }
        // The final guard: whatever happened above, limits hold.
        let a = a.zip_zip_map(&c.low, &c.high, |x, lo, hi| x.clamp(lo, hi));
        self.last = a.clone();
        Filtered { action: a.as_slice().to_vec(), clamps }
    }
}

/// No fresh action for `deadline` -> hold, until actions come back.
#[derive(Debug, Clone)]
pub struct Watchdog {
    pub deadline: Duration,
    last: Option<Instant>,
    pub tripped: bool,
    pub trips: u64,
}

/// What a watchdog check decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Watch {
    Ok,
    /// Just tripped (raise the event) or still tripped: send the hold.
    Hold {
        first: bool,
    },
}

impl Watchdog {
    pub fn new(deadline: Duration) -> Self {
        Self { deadline, last: None, tripped: false, trips: 0 }
    }

    /// A fresh action arrived at `now`; true when this ends a trip (recovered).
    pub fn fed(&mut self, now: Instant) -> bool {
        self.last = Some(now);
        std::mem::replace(&mut self.tripped, false)
    }

    /// Trips now (an upstream fault), as if the deadline had passed.
    pub fn trip(&mut self, now: Instant) {
        if !self.tripped {
            self.tripped = true;
            self.trips += 1;
        }
        self.last.get_or_insert(now);
    }

    /// Timer tick at `now`. Before the first action the watchdog is not armed.
    pub fn check(&mut self, now: Instant) -> Watch {
        let Some(last) = self.last else { return Watch::Ok };
        if now.saturating_duration_since(last) < self.deadline {
            return Watch::Ok;
        }
        let first = !self.tripped;
        if first {
            self.tripped = true;
            self.trips += 1;
        }
        Watch::Hold { first }
    }
}

fn floats(env: &dyn Fn(&str) -> Option<String>, key: &str, d: usize, default: f32) -> anyhow::Result<DVector<f32>> {
    let Some(raw) = env(key).filter(|s| !s.trim().is_empty()) else { return Ok(DVector::from_element(d, default)) };
    let v: Vec<f32> = raw
        .split(',')
        .map(|s| s.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow::anyhow!("env {key} = {raw:?}: expected a number or {d} comma-separated numbers ({e})"))?;
    match v.len() {
        1 => Ok(DVector::from_element(d, v[0])),
        n if n == d => Ok(DVector::from_vec(v)),
        n => bail!("env {key} = {raw:?}: {n} values, expected 1 or {d}"),
    }
}

fn range(
    env: &dyn Fn(&str) -> Option<String>,
    key: &str,
    default: Option<(usize, usize)>,
) -> anyhow::Result<Option<(usize, usize)>> {
    let Some(raw) = env(key).filter(|s| !s.trim().is_empty()) else { return Ok(default) };
    if raw.trim() == "none" {
        return Ok(None);
    }
    let (a, b) =
        raw.split_once("..").ok_or_else(|| anyhow::anyhow!("env {key} = {raw:?}: expected a range like 0..3 or none"))?;
    let p = |s: &str| s.trim().parse::<usize>().map_err(|e| anyhow::anyhow!("env {key} = {raw:?}: {e}"));
    Ok(Some((p(a)?, p(b)?)))
}

fn opt_f32(env: &dyn Fn(&str) -> Option<String>, key: &str) -> anyhow::Result<Option<f32>> {
    match env(key).filter(|s| !s.trim().is_empty() && s.trim() != "0") {
        None => Ok(None),
        Some(s) => s.trim().parse().map(Some).map_err(|e| anyhow::anyhow!("env {key} = {s:?}: expected a number ({e})")),
    }
}

/// Builds the config from the node's env (see the module docs for the keys).
pub fn config_from_env(env: &dyn Fn(&str) -> Option<String>, d: usize) -> anyhow::Result<SafetyConfig> {
    let translation = range(env, "TRANSLATION", (d >= 3).then_some((0, 3)))?;
    let workspace = match (env("WORKSPACE_LOW").filter(|s| !s.is_empty()), env("WORKSPACE_HIGH").filter(|s| !s.is_empty())) {
        (None, None) => None,
        (Some(_), Some(_)) => {
            let (lo, hi) = (floats(env, "WORKSPACE_LOW", 3, 0.0)?, floats(env, "WORKSPACE_HIGH", 3, 0.0)?);
            let delta_scale: f32 = env_parse(env, "DELTA_SCALE", 0.01, "a number > 0 (position change per unit action)")?;
            Some(Workspace { low: Vector3::new(lo[0], lo[1], lo[2]), high: Vector3::new(hi[0], hi[1], hi[2]), delta_scale })
        }
        _ => bail!("env WORKSPACE_LOW and WORKSPACE_HIGH: set both or neither"),
    };
    let gripper = match env("GRIPPER").filter(|s| !s.trim().is_empty() && s.trim() != "none") {
        None => None,
        Some(g) => {
            let g: usize = g.trim().parse().map_err(|e| anyhow::anyhow!("env GRIPPER = {g:?}: expected a dim index ({e})"))?;
            Some((g, env_parse(env, "GRIPPER_HYSTERESIS", 0.2, "a number in [0, 1)")?))
        }
    };
    let hold = match env("HOLD").unwrap_or_default().as_str() {
        "" | "zero-motion" => Hold::ZeroMotion,
        "last" => Hold::Last,
        other => bail!("env HOLD = {other:?}: expected zero-motion or last"),
    };
    let cfg = SafetyConfig {
        low: floats(env, "ACTION_LOW", d, -1.0)?,
        high: floats(env, "ACTION_HIGH", d, 1.0)?,
        translation,
        max_step: opt_f32(env, "MAX_STEP")?,
        max_delta: opt_f32(env, "MAX_DELTA")?,
        workspace,
        gripper,
        hold,
    };
    cfg.validate()?;
    Ok(cfg)
}

pub struct SafetyNode {
    pub env: SafetyEnvelope,
    pub watchdog: Option<Watchdog>,
    ee: Option<(usize, usize)>,
    /// Latest end-effector position from `state`.
    pos: Option<Vector3<f32>>,
    /// Metadata of the last action (episode/step), reused by watchdog holds.
    last_meta: MetadataParameters,
    pub sent: u64,
    pub holds: u64,
    /// An upstream fault latched the hold.
    pub faulted: bool,
}

impl SafetyNode {
    fn send(&mut self, action: Vec<f32>, meta: &MetadataParameters, out: &mut Outputs) -> anyhow::Result<()> {
        debug_assert!(action.iter().all(|v| v.is_finite()));
        let d = action.len();
        out.tensor("action", &TensorMsg::from_vec(&[d], action)?, meta)?;
        self.sent += 1;
        Ok(())
    }

    fn event(&self, kind: &str, count: u64, meta: &MetadataParameters, out: &mut Outputs) -> anyhow::Result<()> {
        let mut m = meta.clone();
        m.insert("kind".into(), Parameter::String(kind.into()));
        m.insert("count".into(), Parameter::Integer(count as i64));
        Ok(out.text("event", &[kind], &m)?)
    }

    /// An upstream fault: hold now, and at every tick until actions resume.
    pub fn fault(&mut self, why: &str, now: Instant, out: &mut Outputs) -> anyhow::Result<()> {
        tracing::error!(why, "fault upstream: holding");
        self.faulted = true;
        let meta = self.last_meta.clone();
        self.event("fault", 1, &meta, out)?;
        self.send_hold(out)?;
        if let Some(w) = self.watchdog.as_mut() {
            w.trip(now);
        }
        Ok(())
    }

    fn send_hold(&mut self, out: &mut Outputs) -> anyhow::Result<()> {
        let hold = self.env.hold();
        let mut meta = self.last_meta.clone();
        meta.insert("hold".into(), Parameter::Bool(true));
        self.holds += 1;
        self.send(hold, &meta, out)
    }

    /// A watchdog check at `now` (the timer's tick).
    pub fn tick(&mut self, now: Instant, out: &mut Outputs) -> anyhow::Result<()> {
        if self.faulted {
            return self.send_hold(out);
        }
        let Some(w) = self.watchdog.as_mut() else { return Ok(()) };
        if let Watch::Hold { first } = w.check(now) {
            let trips = w.trips;
            if first {
                tracing::warn!(deadline_ms = w.deadline.as_millis() as u64, "watchdog: no fresh action; holding");
                let meta = self.last_meta.clone();
                self.event("watchdog", trips, &meta, out)?;
            }
            self.send_hold(out)?;
        }
        Ok(())
    }

    /// One action at `now`.
    pub fn action(&mut self, values: &[f32], params: &MetadataParameters, now: Instant, out: &mut Outputs) -> anyhow::Result<()> {
        let mut meta = MetadataParameters::new();
        carry_ids(params, &mut meta);
        self.last_meta = meta.clone();
        let resumed = self.watchdog.as_mut().and_then(|w| w.fed(now).then_some(w.trips));
        let resumed = resumed.or_else(|| std::mem::replace(&mut self.faulted, false).then_some(0));
        self.faulted = false;
        if let Some(trips) = resumed {
            tracing::info!("watchdog: actions resumed");
            self.event("recovered", trips, &meta, out)?;
        }
        let f = self.env.filter(values, self.pos);
        for kind in &f.clamps {
            let n = self.env.counts.get(kind).copied().unwrap_or(0);
            if *kind == "nonfinite" || *kind == "wrong_dim" {
                tracing::error!(kind, count = n, action = ?values, "unsafe action replaced by the hold");
            } else {
                tracing::debug!(kind, count = n, "action clamped");
            }
            self.event(kind, n, &meta, out)?;
        }
        self.send(f.action, &meta, out)
    }
}

impl Operator for SafetyNode {
    fn schema() -> NodeSchema {
        let d = || Dim::Sym("D".into());
        NodeSchema::new("safety-envelope", "limits, workspace box, step/rate limits, gripper hysteresis, holds and a watchdog")
            .param("D", Some("ACTION_DIM"), Some(4))
            .param("SD", Some("STATE_DIM"), Some(4))
            .input(
                "action",
                PortSpec::tensor(DType::Float32, &[d()])
                    .nonfinite()
                    .describe("command (raw units); NaN/inf are held, not dropped"),
            )
            .input(
                "state",
                PortSpec::tensor(DType::Float32, &[Dim::Sym("SD".into())])
                    .optional()
                    .describe("robot state; STATE_EE dims are the end-effector position"),
            )
            .input("tick", PortSpec::timer().optional().describe("dora/timer/millis/N for the watchdog"))
            .input(
                "fault",
                PortSpec::text().optional().describe("upstream fault (broker: policy lost): hold at once, until actions resume"),
            )
            .output("action", PortSpec::tensor(DType::Float32, &[d()]).describe("safe command, metadata episode/step"))
            .output("event", PortSpec::text().describe("clamp / nonfinite / watchdog / recovered, metadata kind, count"))
    }

    fn from_env(env: &dyn Fn(&str) -> Option<String>, b: &Bindings) -> anyhow::Result<Self> {
        let cfg = config_from_env(env, b["D"])?;
        let deadline: u64 = env_parse(env, "DEADLINE_MS", 0, "milliseconds (0 = no watchdog)")?;
        let ee = range(env, "STATE_EE", cfg.workspace.as_ref().map(|_| (0, 3)))?;
        if let Some((a, e)) = ee {
            if e - a != 3 || e > b["SD"] {
                bail!("env STATE_EE = {a}..{e}: expected 3 dims inside the state's {}", b["SD"]);
            }
        }
        tracing::info!(?cfg, deadline_ms = deadline, "safety envelope");
        Ok(Self {
            env: SafetyEnvelope::new(cfg)?,
            watchdog: (deadline > 0).then(|| Watchdog::new(Duration::from_millis(deadline))),
            ee,
            pos: None,
            last_meta: MetadataParameters::new(),
            sent: 0,
            holds: 0,
            faulted: false,
        })
    }

    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()> {
        let now = Instant::now();
        match (input.port, &input.payload) {
            ("action", Payload::Tensor(t)) => {
                episode_step(input.params, "action")?;
                let v = t.values::<f32>()?.into_owned();
                self.action(&v, input.params, now, out)
            }
            ("state", Payload::Tensor(t)) => {
                if let Some((a, _)) = self.ee {
                    let v = t.values::<f32>()?;
                    self.pos = Some(Vector3::new(v[a], v[a + 1], v[a + 2]));
                }
                Ok(())
            }
            ("tick", _) => self.tick(now, out),
            ("fault", Payload::Text(lines)) => self.fault(&lines.join(" "), now, out),
            (port, payload) => bail!("port '{port}': unexpected {} payload", payload.kind()),
        }
    }
}
