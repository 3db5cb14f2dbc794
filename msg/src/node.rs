//! The dora node loop, written once for every operator.
//!
//! An operator is a type implementing [`Operator`]: its [`NodeSchema`], a
//! constructor from its environment config, and a lifecycle (`on_start`,
//! `on_input`, `on_input_closed`, `on_stop`; defaults are no-ops).
//! [`run`] owns the dora event loop: each input is decoded against the
//! schema ([`Dispatcher::decode`]); a malformed message is logged with its
//! precise error, counted and dropped, and the loop goes on. Outputs are
//! checked against the schema before they leave, so an operator bug shows up
//! at the sender, not three nodes downstream.
//!
//! `<binary> --schema` prints the schema as YAML (used by `unimpa graph check`).
//! `UNIMPA_REJECT_LOG=<file>` appends one JSON line per dropped message.

use crate::bundle::{Bundle, BundleBuilder};
use crate::dtype::DType;
use crate::error::MsgError;
use crate::image::ImageMsg;
use crate::schema::{Bindings, NodeSchema, PortSpec};
use crate::tensor::{decode_text, encode_text, TensorMsg};
use arrow::array::ArrayRef;
use dora_node_api::{dora_core::config::DataId, DoraNode, Event, MetadataParameters};
use std::collections::BTreeMap;
use std::io::Write;

/// A decoded input, in the form its port's schema asks for.
#[derive(Debug, Clone)]
pub enum Payload {
    Tensor(TensorMsg),
    Image(ImageMsg),
    Text(Vec<String>),
    Bundle(Bundle),
}

impl Payload {
    pub fn kind(&self) -> &'static str {
        match self {
            Payload::Tensor(_) => "tensor",
            Payload::Image(_) => "image",
            Payload::Text(_) => "text",
            Payload::Bundle(_) => "bundle",
        }
    }
}

/// One incoming message after validation.
pub struct Input<'a> {
    pub port: &'a str,
    pub payload: Payload,
    /// The sender's metadata (episode/step ids and the like).
    pub params: &'a MetadataParameters,
}

/// A message an operator wants to send.
pub enum Outgoing {
    Array(MetadataParameters, ArrayRef),
    /// Raw bytes (a bundle), when no live sink was available.
    Raw(MetadataParameters, Vec<u8>),
}

/// Something that can send a raw payload by letting the caller write it in
/// place (dora's `send_output_raw` writes straight into shared memory).
pub trait RawSink {
    fn send_raw(
        &mut self,
        port: &str,
        params: MetadataParameters,
        len: usize,
        write: &mut dyn FnMut(&mut [u8]),
    ) -> Result<(), String>;
}

impl RawSink for DoraNode {
    fn send_raw(
        &mut self,
        port: &str,
        params: MetadataParameters,
        len: usize,
        write: &mut dyn FnMut(&mut [u8]),
    ) -> Result<(), String> {
        self.send_output_raw(DataId::from(port.to_string()), params, len, |buf| write(buf)).map_err(|e| e.to_string())
    }
}

/// Outputs of one callback. Arrays are collected and sent by the runner
/// afterwards; bundles go straight into the sink when there is one (one copy
/// of each tensor, into shared memory), else they are collected as bytes.
pub struct Outputs<'s> {
    schema: &'s NodeSchema,
    bindings: &'s Bindings,
    pending: Vec<(String, Outgoing)>,
    sink: Option<&'s mut dyn RawSink>,
}

impl<'s> Outputs<'s> {
    pub fn new(schema: &'s NodeSchema, bindings: &'s Bindings) -> Self {
        Self { schema, bindings, pending: Vec::new(), sink: None }
    }

    pub fn with_sink(schema: &'s NodeSchema, bindings: &'s Bindings, sink: Option<&'s mut dyn RawSink>) -> Self {
        Self { schema, bindings, pending: Vec::new(), sink }
    }

    fn spec(&self, port: &str) -> Result<&PortSpec, MsgError> {
        self.schema.outputs.get(port).ok_or_else(|| MsgError::UnknownPort {
            dir: "output",
            node: self.schema.node.clone(),
            port: port.into(),
            known: self.schema.outputs.keys().cloned().collect::<Vec<_>>().join(", "),
        })
    }

    /// Sends a tensor; `extra` metadata (episode ids, ...) is merged in.
    pub fn tensor(&mut self, port: &str, t: &TensorMsg, extra: &MetadataParameters) -> Result<(), MsgError> {
        self.spec(port)?.check(port, t.dtype, &t.shape, self.bindings)?;
        let mut p = extra.clone();
        p.extend(t.params());
        self.pending.push((port.into(), Outgoing::Array(p, t.array().clone())));
        Ok(())
    }

    pub fn image(&mut self, port: &str, img: &ImageMsg, extra: &MetadataParameters) -> Result<(), MsgError> {
        self.spec(port)?.check(port, DType::Uint8, &[img.height, img.width, 3], self.bindings)?;
        let (p0, arr) = img.encode();
        let mut p = extra.clone();
        p.extend(p0);
        self.pending.push((port.into(), Outgoing::Array(p, arr)));
        Ok(())
    }

    pub fn text(&mut self, port: &str, lines: &[&str], extra: &MetadataParameters) -> Result<(), MsgError> {
        let spec = self.spec(port)?;
        if spec.dtype != DType::Utf8 {
            return Err(MsgError::Mismatch { port: port.into(), expected: spec.display(self.bindings), got: "utf8".into() });
        }
        self.pending.push((port.into(), Outgoing::Array(extra.clone(), encode_text(lines))));
        Ok(())
    }

    pub fn bundle(&mut self, port: &str, b: &BundleBuilder<'_>, extra: &MetadataParameters) -> Result<(), MsgError> {
        let spec = self.spec(port)?;
        if spec.dtype != DType::Bundle {
            return Err(MsgError::Mismatch { port: port.into(), expected: spec.display(self.bindings), got: "bundle".into() });
        }
        let mut p = extra.clone();
        p.extend(b.params());
        match self.sink.as_mut() {
            Some(sink) => sink
                .send_raw(port, p, b.byte_len(), &mut |buf| b.write_into(buf))
                .map_err(|e| MsgError::Bundle { port: port.into(), detail: format!("send failed: {e}") }),
            None => {
                let mut buf = vec![0u8; b.byte_len()];
                b.write_into(&mut buf);
                self.pending.push((port.into(), Outgoing::Raw(p, buf)));
                Ok(())
            }
        }
    }

    pub fn take(&mut self) -> Vec<(String, Outgoing)> {
        std::mem::take(&mut self.pending)
    }
}

/// A dataflow operator with typed ports and a lifecycle.
pub trait Operator: Sized {
    /// The port schema (also printed by `--schema`).
    fn schema() -> NodeSchema;
    /// Builds the operator from its config (environment variables set by the
    /// graph's `env:`) and the bound symbolic dimensions of its schema.
    fn from_env(env: &dyn Fn(&str) -> Option<String>, bindings: &Bindings) -> anyhow::Result<Self>;
    /// Called once before the first input.
    fn on_start(&mut self, _out: &mut Outputs) -> anyhow::Result<()> {
        Ok(())
    }
    /// Called for every valid input message.
    fn on_input(&mut self, input: Input<'_>, out: &mut Outputs) -> anyhow::Result<()>;
    /// Called when the sender of an input exits.
    fn on_input_closed(&mut self, _port: &str, _out: &mut Outputs) -> anyhow::Result<()> {
        Ok(())
    }
    /// Called once at the end (dora stop, all inputs closed, or [`Operator::finished`]).
    fn on_stop(&mut self, _out: &mut Outputs) -> anyhow::Result<()> {
        Ok(())
    }
    /// True once the node has nothing more to do (say, the sim announced the
    /// end of the run). The loop then stops and the node exits, which closes
    /// its outputs: in a cyclic graph (sim -> policy -> sim) waiting for every
    /// input to close would never end.
    fn finished(&self) -> bool {
        false
    }
}

/// Counters of what a node accepted and dropped, per port.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Counters {
    pub accepted: BTreeMap<String, u64>,
    pub rejected: BTreeMap<String, u64>,
    pub failed: BTreeMap<String, u64>,
}

/// Schema-driven decoding and dispatch, independent of dora (so it can be
/// tested with plain Arrow arrays).
pub struct Dispatcher<Op: Operator> {
    pub op: Op,
    pub schema: NodeSchema,
    pub bindings: Bindings,
    pub counters: Counters,
    reject_log: Option<std::fs::File>,
    /// Time the last `handle_with` spent decoding its message (the hop trace's `decode`).
    pub last_decode: std::time::Duration,
}

impl<Op: Operator> Dispatcher<Op> {
    pub fn new(env: &dyn Fn(&str) -> Option<String>) -> anyhow::Result<Self> {
        let schema = Op::schema();
        schema.validate()?;
        let bindings = schema.bind(env)?;
        let op = Op::from_env(env, &bindings)?;
        let reject_log = match env("UNIMPA_REJECT_LOG") {
            Some(path) if !path.is_empty() => Some(
                std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&path)
                    .map_err(|e| anyhow::anyhow!("UNIMPA_REJECT_LOG={path}: {e}"))?,
            ),
            _ => None,
        };
        Ok(Self { op, schema, bindings, counters: Counters::default(), reject_log, last_decode: std::time::Duration::ZERO })
    }

    /// Decodes a message for `port` according to the schema.
    pub fn decode(&self, port: &str, array: ArrayRef, params: &MetadataParameters) -> Result<Payload, MsgError> {
        let spec = self.schema.inputs.get(port).ok_or_else(|| MsgError::UnknownPort {
            dir: "input",
            node: self.schema.node.clone(),
            port: port.into(),
            known: self.schema.inputs.keys().cloned().collect::<Vec<_>>().join(", "),
        })?;
        decode_for(spec, port, array, params, &self.bindings)
    }

    fn reject(&mut self, port: &str, err: &MsgError) {
        tracing::error!(node = %self.schema.node, port, reason = err.reason(), "dropped message: {err}");
        *self.counters.rejected.entry(port.into()).or_default() += 1;
        if let Some(f) = &mut self.reject_log {
            let line = format!(
                "{{\"node\":{:?},\"port\":{:?},\"reason\":{:?},\"error\":{:?}}}\n",
                self.schema.node,
                port,
                err.reason(),
                err.to_string()
            );
            let _ = f.write_all(line.as_bytes());
        }
    }

    /// Handles one input; returns the outputs to send. Never panics on bad data.
    pub fn handle(&mut self, port: &str, array: ArrayRef, params: &MetadataParameters) -> Vec<(String, Outgoing)> {
        self.handle_with(port, array, params, None)
    }

    /// [`handle`](Self::handle), with a live sink for in-place bundle sends.
    pub fn handle_with<'a>(
        &'a mut self,
        port: &str,
        array: ArrayRef,
        params: &MetadataParameters,
        sink: Option<&'a mut (dyn RawSink + 'a)>,
    ) -> Vec<(String, Outgoing)> {
        tracing::trace!(port, episode = ?params.get("episode"), step = ?params.get("step"), len = array.len(), "input");
        let t0 = std::time::Instant::now();
        let decoded = self.decode(port, array, params);
        self.last_decode = t0.elapsed();
        let payload = match decoded {
            Ok(p) => p,
            Err(e) => {
                self.reject(port, &e);
                return Vec::new();
            }
        };
        *self.counters.accepted.entry(port.into()).or_default() += 1;
        let mut out = Outputs::with_sink(&self.schema, &self.bindings, sink);
        let res = self.op.on_input(Input { port, payload, params }, &mut out);
        let pending = out.take();
        if let Err(e) = res {
            tracing::error!(node = %self.schema.node, port, "input handler failed: {e:#}");
            *self.counters.failed.entry(port.into()).or_default() += 1;
        }
        pending
    }

    pub fn lifecycle(&mut self, stage: Stage) -> Vec<(String, Outgoing)> {
        let mut out = Outputs::new(&self.schema, &self.bindings);
        let res = match stage {
            Stage::Start => self.op.on_start(&mut out),
            Stage::Closed(port) => self.op.on_input_closed(port, &mut out),
            Stage::Stop => self.op.on_stop(&mut out),
        };
        if let Err(e) = res {
            tracing::error!(node = %self.schema.node, "{stage:?} failed: {e:#}");
        }
        out.take()
    }
}

#[derive(Debug, Clone, Copy)]
pub enum Stage<'a> {
    Start,
    Closed(&'a str),
    Stop,
}

/// Decodes one message against a port spec.
pub fn decode_for(
    spec: &PortSpec,
    port: &str,
    array: ArrayRef,
    params: &MetadataParameters,
    bindings: &Bindings,
) -> Result<Payload, MsgError> {
    if spec.timer {
        return Ok(Payload::Text(Vec::new()));
    }
    match spec.dtype {
        DType::Utf8 => Ok(Payload::Text(decode_text(port, &array)?)),
        DType::Bundle => Ok(Payload::Bundle(Bundle::decode(port, array, params)?)),
        _ if spec.is_image() => {
            let img = ImageMsg::decode(port, array, params)?;
            spec.check(port, DType::Uint8, &[img.height, img.width, 3], bindings)?;
            Ok(Payload::Image(img))
        }
        _ => {
            let t = TensorMsg::decode(port, array, params, spec.shape.len() == 1, spec.allow_nonfinite)?;
            spec.check(port, t.dtype, &t.shape, bindings)?;
            Ok(Payload::Tensor(t))
        }
    }
}

/// A config value from the environment, `default` when unset or empty.
pub fn env_or(env: &dyn Fn(&str) -> Option<String>, key: &str, default: &str) -> String {
    env(key).filter(|v| !v.is_empty()).unwrap_or_else(|| default.to_string())
}

/// A required path from the environment; the error names the variable and `what` it should be.
pub fn env_path(env: &dyn Fn(&str) -> Option<String>, key: &str, what: &str) -> anyhow::Result<std::path::PathBuf> {
    match env(key).filter(|v| !v.is_empty()) {
        Some(v) => Ok(std::path::PathBuf::from(v)),
        None => anyhow::bail!("env {key}: expected {what}"),
    }
}

/// A parsed config value; the error names the variable, its value and `what` was expected.
pub fn env_parse<T: std::str::FromStr>(
    env: &dyn Fn(&str) -> Option<String>,
    key: &str,
    default: T,
    what: &str,
) -> anyhow::Result<T> {
    match env(key).filter(|v| !v.is_empty()) {
        None => Ok(default),
        Some(v) => v.trim().parse().map_err(|_| anyhow::anyhow!("env {key} = {v:?}: expected {what}")),
    }
}

/// Installs the tracing subscriber used by every unimpa binary (stderr, `RUST_LOG`).
pub fn init_tracing() {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    // Colour codes only on a terminal: a log file or a pipe gets plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_target(false)
        .with_ansi(ansi)
        .try_init();
}

fn send(node: &mut DoraNode, outs: Vec<(String, Outgoing)>) {
    for (port, o) in outs {
        let id = DataId::from(port.clone());
        let res = match o {
            Outgoing::Array(p, arr) => node.send_output(id, p, arr),
            Outgoing::Raw(p, buf) => node.send_output_raw(id, p, buf.len(), |out| out.copy_from_slice(&buf)),
        };
        if let Err(e) = res {
            tracing::error!(port = %port, "send failed: {e}");
        }
    }
}

/// The per-hop trace (`UNIMPA_HOP_TRACE=DIR`): every input of this node as one JSON line in
/// `DIR/<node id>.jsonl`, with where its time went:
/// `transit_us` from the sender's send (the dora metadata timestamp, the sender's clock
/// on this machine) to the moment this node got the event (daemon, shared memory, and any
/// queueing behind this node's earlier work), `wait_us` how long this node sat idle in
/// `recv` before it (when it is larger than `transit_us`, the whole transit was the link's),
/// `decode_us` the typed decode, `op_us` the operator's handler, `send_us` dora's
/// `send_output` of what it answered (`outputs` messages). `scripts/hop_breakdown.py`
/// tabulates a run's files.
pub struct HopTrace {
    file: std::io::BufWriter<std::fs::File>,
}

impl HopTrace {
    /// The trace of `node` when `UNIMPA_HOP_TRACE` names a directory, else `None`.
    pub fn from_env(env: &dyn Fn(&str) -> Option<String>, node: &str) -> anyhow::Result<Option<Self>> {
        let Some(dir) = env("UNIMPA_HOP_TRACE").filter(|d| !d.is_empty()) else { return Ok(None) };
        std::fs::create_dir_all(&dir).map_err(|e| anyhow::anyhow!("UNIMPA_HOP_TRACE={dir}: {e}"))?;
        let path = std::path::Path::new(&dir).join(format!("{node}.jsonl"));
        let f = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| anyhow::anyhow!("UNIMPA_HOP_TRACE: {}: {e}", path.display()))?;
        Ok(Some(Self { file: std::io::BufWriter::new(f) }))
    }

    /// One input's line. `sent` and `got` are wall-clock instants (unix time).
    #[allow(clippy::too_many_arguments)]
    pub fn record(
        &mut self,
        port: &str,
        params: &MetadataParameters,
        sent: std::time::SystemTime,
        got: std::time::SystemTime,
        wait: std::time::Duration,
        decode: std::time::Duration,
        op: std::time::Duration,
        send: std::time::Duration,
        outputs: usize,
    ) {
        let us = |d: std::time::Duration| d.as_secs_f64() * 1e6;
        let int = |k: &str| match params.get(k) {
            Some(dora_node_api::Parameter::Integer(i)) => Some(*i),
            _ => None,
        };
        // A sender clock ahead of ours reads as a negative transit, kept as measured.
        let transit = match got.duration_since(sent) {
            Ok(d) => us(d),
            Err(e) => -us(e.duration()),
        };
        let t = got.duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0);
        let opt = |v: Option<i64>| v.map_or_else(|| "null".to_string(), |i| i.to_string());
        // The port is a dora DataId (no quotes or backslashes), so it is written as is.
        let line = format!(
            "{{\"t\":{t:.6},\"port\":\"{port}\",\"episode\":{},\"step\":{},\"transit_us\":{transit:.1},\"wait_us\":{:.1},\"decode_us\":{:.1},\"op_us\":{:.1},\"send_us\":{:.1},\"outputs\":{outputs}}}",
            opt(int("episode")),
            opt(int("step")),
            us(wait),
            us(decode),
            us(op),
            us(send),
        );
        if let Err(e) = writeln!(self.file, "{line}") {
            tracing::warn!("hop trace: {e}");
        }
    }
}

/// How long a node stays up after its last event before dropping its dora node.
pub const EXIT_LINGER: std::time::Duration = std::time::Duration::from_millis(300);

/// Runs `Op` as a dora node: `--schema` prints its schema; otherwise the event loop.
pub fn run<Op: Operator>() -> anyhow::Result<()> {
    crate::init_cpu_threads();
    if std::env::args().any(|a| a == "--schema") {
        print!("{}", Op::schema().to_yaml());
        return Ok(());
    }
    init_tracing();
    let env = |k: &str| std::env::var(k).ok();
    let mut disp = Dispatcher::<Op>::new(&env)?;
    let (mut node, mut events) = DoraNode::init_from_env().map_err(|e| anyhow::anyhow!("dora init: {e}"))?;
    let span = tracing::info_span!("node", name = %disp.schema.node);
    let _guard = span.enter();
    let outs = disp.lifecycle(Stage::Start);
    send(&mut node, outs);
    let mut trace = HopTrace::from_env(&env, &node.id().to_string())?;
    let mut last_event = std::time::Instant::now();
    loop {
        let waiting = std::time::Instant::now();
        let Some(event) = events.recv() else { break };
        let wait = waiting.elapsed();
        match event {
            Event::Input { id, metadata, data } => {
                let got = std::time::SystemTime::now();
                let t0 = std::time::Instant::now();
                let outs = disp.handle_with(id.as_str(), data.into_inner(), &metadata.parameters, Some(&mut node));
                let handled = t0.elapsed();
                let n = outs.len();
                let t1 = std::time::Instant::now();
                send(&mut node, outs);
                if let Some(tr) = trace.as_mut() {
                    let sent = metadata.timestamp().get_time().to_system_time();
                    let op = handled.saturating_sub(disp.last_decode);
                    tr.record(id.as_str(), &metadata.parameters, sent, got, wait, disp.last_decode, op, t1.elapsed(), n);
                }
            }
            Event::InputClosed { id } => {
                let outs = disp.lifecycle(Stage::Closed(id.as_str()));
                send(&mut node, outs);
                tracing::debug!(port = %id, "input closed");
            }
            Event::Stop(_) => break,
            _ => {}
        }
        last_event = std::time::Instant::now();
        if disp.op.finished() {
            tracing::info!("operator finished: leaving the event loop");
            break;
        }
    }
    let outs = disp.lifecycle(Stage::Stop);
    if !outs.is_empty() {
        last_event = std::time::Instant::now();
    }
    send(&mut node, outs);
    // dora 1.1 can lose messages a node sent just before it exits: a sink
    // behind an encoder that exited right after its last three outputs got 1
    // of 3 in three runs; with this linger it got 2, 3 and 3. It narrows the
    // window, it does not close it: graphs that need every last message keep
    // the producer alive until the consumer answers (the closed loop and
    // tests/graphs/vjepa-faults.yml do).
    std::thread::sleep(EXIT_LINGER.saturating_sub(last_event.elapsed()));
    if let Some(mut tr) = trace {
        if let Err(e) = tr.file.flush() {
            tracing::warn!("hop trace: {e}");
        }
    }
    let c = &disp.counters;
    tracing::info!(accepted = ?c.accepted, rejected = ?c.rejected, failed = ?c.failed, "node finished");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::schema::PortSpec;

    struct Capture(Vec<(String, MetadataParameters, Vec<u8>)>);
    impl RawSink for Capture {
        fn send_raw(
            &mut self,
            port: &str,
            params: MetadataParameters,
            len: usize,
            write: &mut dyn FnMut(&mut [u8]),
        ) -> Result<(), String> {
            let mut buf = vec![0xAAu8; len];
            write(&mut buf);
            self.0.push((port.into(), params, buf));
            Ok(())
        }
    }

    #[test]
    fn hop_trace_writes_one_parseable_line_per_input_with_its_timings() {
        use std::time::{Duration, SystemTime};
        let dir = std::env::temp_dir().join(format!("unimpa-hop-trace-{}", std::process::id()));
        let d = dir.display().to_string();
        let env = move |k: &str| (k == "UNIMPA_HOP_TRACE").then(|| d.clone());
        assert!(HopTrace::from_env(&|_| None, "x").unwrap().is_none());
        let mut tr = HopTrace::from_env(&env, "vlm-prefix").unwrap().unwrap();
        let sent = SystemTime::UNIX_EPOCH + Duration::from_secs(1_800_000_000);
        let mut p = MetadataParameters::new();
        p.insert("episode".into(), dora_node_api::Parameter::Integer(3));
        p.insert("step".into(), dora_node_api::Parameter::Integer(17));
        let ms = Duration::from_millis;
        tr.record("plan_request", &p, sent, sent + Duration::from_micros(1250), ms(4), ms(1), ms(30), ms(2), 1);
        // A sender's clock 0.5 ms ahead reads as a negative transit, as measured.
        tr.record("tick", &MetadataParameters::new(), sent + Duration::from_micros(500), sent, ms(0), ms(0), ms(0), ms(0), 0);
        tr.file.flush().unwrap();
        drop(tr);
        let text = std::fs::read_to_string(dir.join("vlm-prefix.jsonl")).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
        let lines: Vec<serde_yaml::Value> = text.lines().map(|l| serde_yaml::from_str(l).unwrap()).collect();
        assert_eq!(lines.len(), 2);
        let f = |i: usize, k: &str| lines[i][k].as_f64().unwrap();
        assert_eq!(lines[0]["port"].as_str(), Some("plan_request"));
        assert_eq!((lines[0]["episode"].as_i64(), lines[0]["step"].as_i64()), (Some(3), Some(17)));
        assert_eq!((f(0, "transit_us"), f(0, "wait_us"), f(0, "decode_us")), (1250.0, 4000.0, 1000.0));
        assert_eq!((f(0, "op_us"), f(0, "send_us"), f(0, "outputs")), (30000.0, 2000.0, 1.0));
        assert!((f(0, "t") - 1_800_000_000.00125).abs() < 1e-6);
        assert_eq!(f(1, "transit_us"), -500.0);
        assert!(lines[1]["step"].is_null());
    }

    #[test]
    fn bundles_are_written_into_the_sink_in_place_and_checked_outputs_refuse_bad_ports() {
        let schema = NodeSchema::new("t", "")
            .output("kv", PortSpec::tensor(DType::Bundle, &[]))
            .output("a", PortSpec::tensor(DType::Float32, &[crate::Dim::Fixed(2)]));
        let b = Bindings::new();
        let mut cap = Capture(Vec::new());
        let k = [1f32, 2., 3.];
        let mut bb = BundleBuilder::new();
        bb.push("k", &[3], &k).unwrap();
        {
            let mut out = Outputs::with_sink(&schema, &b, Some(&mut cap));
            out.bundle("kv", &bb, &MetadataParameters::new()).unwrap();
            assert!(out.take().is_empty(), "sent through the sink, nothing pending");
            let e = out.tensor("a", &TensorMsg::from_vec(&[3], vec![0f32; 3]).unwrap(), &MetadataParameters::new()).unwrap_err();
            assert_eq!(e.to_string(), "port 'a': expected f32 [2], got f32 [3]");
            let e = out.text("nope", &["x"], &MetadataParameters::new()).unwrap_err();
            assert_eq!(e.to_string(), "unknown output port 'nope' (the schema of node 't' has: a, kv)");
        }
        let (port, params, bytes) = &cap.0[0];
        assert_eq!(port, "kv");
        let got = Bundle::decode("kv", std::sync::Arc::new(arrow::array::UInt8Array::from(bytes.clone())), params).unwrap();
        assert_eq!(&*got.get::<f32>("k").unwrap().1, &k);
    }
}

/// For nodes without inputs that run a long job (the trainers): sends `line`
/// on text port `port`, then drains the event stream without blocking.
/// Returns true once dora asked the node to stop.
pub fn publish_line_and_poll_stop(node: &mut DoraNode, events: &mut dora_node_api::EventStream, port: &str, line: &str) -> bool {
    if let Err(e) = node.send_output(DataId::from(port.to_string()), MetadataParameters::new(), encode_text(&[line])) {
        tracing::error!("send {port}: {e}");
    }
    let mut stop = false;
    while let Ok(ev) = events.try_recv() {
        match ev {
            Event::Stop(_) => stop = true,
            Event::Error(e) => tracing::error!("dora: {e}"),
            _ => {}
        }
    }
    stop
}
