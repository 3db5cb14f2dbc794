//! `unimpa bench step`: per-control-step latency of a deploy graph through
//! dora against the same operators called in one process.
//!
//! Through dora: `unimpa eval` on the graph with the sim's `TIMINGS` file,
//! which records, per control step, the time from the observation's last
//! message leaving the sim to the action for that step arriving back.
//!
//! In one process: every Rust node of the same derived graph (same env,
//! same checkpoint) is built as its operator behind a [`Dispatcher`], and the
//! graph's connections are followed by a small router. The sim is replaced by
//! a source that emits the same messages (two rgb8 views, state, obs_full,
//! instruction, episode events) for the same (episode, step) schedule the
//! dora run took; the time is from handing the step's first observation
//! message to the first node until the broker's action for it comes out.
//!
//! Plan steps (a `plan_request` went out: prefix, world expert, prior,
//! denoiser all run) and the steps served from the current chunk are
//! reported apart: their costs differ by orders of magnitude.

use crate::eval::{self, EvalArgs};
use anyhow::{bail, Context};
use arrow::array::{ArrayRef, UInt8Array};
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use unimpa_model::Rng;
use unimpa_msg::node::Outgoing;
use unimpa_msg::{Dispatcher, ImageMsg, MetadataParameters, Operator, Parameter, TensorMsg};

pub struct BenchStepArgs {
    pub graph: PathBuf,
    pub checkpoint: Option<PathBuf>,
    pub task: String,
    pub episodes: usize,
    pub max_steps: usize,
    pub json: Option<PathBuf>,
    /// Env overrides `KEY=VALUE`, as for `unimpa eval --set`.
    pub set: Vec<String>,
}

/// A node behind its dispatcher, whatever the operator type.
trait DynNode {
    fn handle(&mut self, port: &str, array: ArrayRef, params: &MetadataParameters) -> Vec<(String, Outgoing)>;
}

impl<Op: Operator> DynNode for Dispatcher<Op> {
    fn handle(&mut self, port: &str, array: ArrayRef, params: &MetadataParameters) -> Vec<(String, Outgoing)> {
        Dispatcher::handle(self, port, array, params)
    }
}

/// The built-in operator a graph node's executable is, built from the node's env.
fn instantiate(bin: &str, env: &BTreeMap<String, String>) -> anyhow::Result<Option<Box<dyn DynNode>>> {
    let f = |k: &str| env.get(k).cloned();
    fn b<Op: Operator + 'static>(f: &dyn Fn(&str) -> Option<String>) -> anyhow::Result<Option<Box<dyn DynNode>>> {
        Ok(Some(Box::new(Dispatcher::<Op>::new(f)?)))
    }
    match bin {
        "vlm-prefix" => b::<vlm_prefix::VlmPrefix>(&f),
        "world-expert" => b::<world_expert::WorldExpert>(&f),
        "flow-denoiser" => b::<flow_denoiser::FlowDenoiser>(&f),
        "action-prior" => b::<action_prior::ActionPriorNode>(&f),
        "visual-memory" => b::<visual_memory::VisualMemoryNode>(&f),
        "chunk-broker" => b::<chunk_broker::ChunkBroker>(&f),
        "memory-writer" => b::<memory_writer::MemoryWriterNode>(&f),
        "safety-envelope" => b::<safety_envelope::SafetyNode>(&f),
        _ => Ok(None),
    }
}

struct Node {
    id: String,
    op: Box<dyn DynNode>,
    /// (input port, source node, source output)
    inputs: Vec<(String, String, String)>,
}

/// The derived graph's nodes: the Rust operators built, the sim's id and its consumers.
struct InProcess {
    nodes: Vec<Node>,
    sim: String,
    /// (source node, output) pairs the sim consumes: an action for it ends a control step.
    sim_inputs: Vec<(String, String)>,
    image_size: usize,
}

fn env_map(n: &serde_yaml::Value) -> BTreeMap<String, String> {
    let mut env = BTreeMap::new();
    if let Some(m) = n.get("env").and_then(|e| e.as_mapping()) {
        for (k, v) in m {
            let (Some(k), Some(v)) = (
                k.as_str(),
                match v {
                    serde_yaml::Value::String(s) => Some(s.clone()),
                    serde_yaml::Value::Number(x) => Some(x.to_string()),
                    serde_yaml::Value::Bool(x) => Some(x.to_string()),
                    _ => None,
                },
            ) else {
                continue;
            };
            env.insert(k.to_string(), v);
        }
    }
    env
}

fn build(gpath: &Path) -> anyhow::Result<InProcess> {
    let text = std::fs::read_to_string(gpath).with_context(|| gpath.display().to_string())?;
    let doc: serde_yaml::Value = serde_yaml::from_str(&text).with_context(|| gpath.display().to_string())?;
    let list = doc.get("nodes").and_then(|n| n.as_sequence()).context("derived graph: no 'nodes' list")?;
    let (mut nodes, mut sim, mut image_size, mut sim_inputs) = (Vec::new(), None, 128usize, Vec::new());
    for n in list {
        let id = n.get("id").and_then(|v| v.as_str()).context("derived graph: a node without 'id'")?.to_string();
        let path = n.get("path").and_then(|v| v.as_str()).unwrap_or_default();
        let env = env_map(n);
        let mut inputs = Vec::new();
        if let Some(m) = n.get("inputs").and_then(|i| i.as_mapping()) {
            for (port, src) in m {
                let src = src.as_str().or_else(|| src.get("source").and_then(|s| s.as_str())).unwrap_or_default();
                let (sn, so) = src.split_once('/').with_context(|| format!("node '{id}': input source '{src}'"))?;
                inputs.push((port.as_str().unwrap_or_default().to_string(), sn.to_string(), so.to_string()));
            }
        }
        if path.ends_with(".py") {
            if sim.replace(id.clone()).is_some() {
                bail!("{}: more than one Python node; the in-process bench replaces exactly one (the sim)", gpath.display());
            }
            image_size = env.get("IMAGE_SIZE").and_then(|s| s.parse().ok()).unwrap_or(128);
            sim_inputs = inputs.into_iter().map(|(_, s, o)| (s, o)).collect();
            continue;
        }
        let bin = Path::new(path).file_name().and_then(|s| s.to_str()).unwrap_or_default();
        let op =
            instantiate(bin, &env)?.with_context(|| format!("node '{id}': '{bin}' is not an operator this bench can run"))?;
        nodes.push(Node { id, op, inputs });
    }
    Ok(InProcess { nodes, sim: sim.context("derived graph: no sim (Python) node")?, sim_inputs, image_size })
}

fn ids(p: &mut MetadataParameters, episode: i64, step: i64, task: &str) {
    p.insert("episode".into(), Parameter::Integer(episode));
    p.insert("step".into(), Parameter::Integer(step));
    p.insert("task".into(), Parameter::String(task.into()));
    p.insert("task_index".into(), Parameter::Integer(0));
}

fn as_array(o: Outgoing) -> (MetadataParameters, ArrayRef) {
    match o {
        Outgoing::Array(m, a) => (m, a),
        Outgoing::Raw(m, b) => (m, Arc::new(UInt8Array::from(b))),
    }
}

impl InProcess {
    /// Delivers `msgs` from the sim and everything they cause; returns
    /// (an action reached the sim, a plan_request went out).
    fn run(&mut self, msgs: Vec<(String, MetadataParameters, ArrayRef)>) -> (bool, bool) {
        let mut queue: VecDeque<(String, String, MetadataParameters, ArrayRef)> =
            msgs.into_iter().map(|(port, m, a)| (self.sim.clone(), port, m, a)).collect();
        let (mut acted, mut planned) = (false, false);
        while let Some((src, out, meta, arr)) = queue.pop_front() {
            planned |= out == "plan_request";
            for n in self.nodes.iter_mut() {
                let ports: Vec<String> =
                    n.inputs.iter().filter(|(_, s, o)| *s == src && *o == out).map(|(p, _, _)| p.clone()).collect();
                for port in ports {
                    for (op, o) in n.op.handle(&port, arr.clone(), &meta) {
                        let (m, a) = as_array(o);
                        queue.push_back((n.id.clone(), op, m, a));
                    }
                }
            }
            // An action (or chunk) for the sim ends the control step.
            acted |= self.sim_inputs.iter().any(|(s, o)| *s == src && *o == out);
        }
        (acted, planned)
    }
}

/// The CPU model from /proc/cpuinfo.
pub(crate) fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into())
}

/// CPU model and core count, for the report.
fn machine() -> String {
    format!("{}, {} threads", cpu_model(), std::thread::available_parallelism().map_or(0, |n| n.get()))
}

/// One observation group, as the sim sends it.
fn observation(
    rng: &mut Rng,
    s: usize,
    e: i64,
    t: i64,
    task: &str,
) -> anyhow::Result<Vec<(String, MetadataParameters, ArrayRef)>> {
    let mut out = Vec::new();
    for port in ["image_corner4", "image_gripper"] {
        let px: Vec<u8> = rng.normals(s * s * 3).iter().map(|v| (128.0 + 40.0 * v).clamp(0.0, 255.0) as u8).collect();
        let (mut m, a) = ImageMsg::from_rgb8(s, s, px)?.encode();
        ids(&mut m, e, t, task);
        out.push((port.to_string(), m, a));
    }
    for (port, n) in [("state", 4usize), ("obs_full", 39)] {
        let v: Vec<f32> = rng.normals(n).iter().map(|x| 0.2 * x).collect();
        let tm = TensorMsg::from_vec(&[n], v)?;
        let mut m = tm.params();
        ids(&mut m, e, t, task);
        out.push((port.to_string(), m, tm.array().clone()));
    }
    Ok(out)
}

fn event(name: &str, e: i64, t: i64, task: &str) -> (String, MetadataParameters, ArrayRef) {
    let mut m = MetadataParameters::new();
    ids(&mut m, e, t, task);
    m.insert("event".into(), Parameter::String(name.into()));
    ("episode".to_string(), m, unimpa_msg::tensor::encode_text(&[name]))
}

#[derive(Debug, Default, Clone, serde::Serialize)]
struct Summary {
    steps: usize,
    mean_ms: f64,
    p50_ms: f64,
    p90_ms: f64,
}

fn summary(v: &[f64]) -> Summary {
    if v.is_empty() {
        return Summary::default();
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let q = |p: f64| s[((p * (s.len() - 1) as f64).round() as usize).min(s.len() - 1)];
    Summary { steps: v.len(), mean_ms: v.iter().sum::<f64>() / v.len() as f64, p50_ms: q(0.5), p90_ms: q(0.9) }
}

pub fn bench_step(a: &BenchStepArgs) -> anyhow::Result<()> {
    let work = std::env::temp_dir().join(format!("unimpa-bench-step-{}", std::process::id()));
    std::fs::create_dir_all(&work)?;
    let timings = work.join("timings.jsonl");
    let ev = EvalArgs {
        graph: a.graph.clone(),
        checkpoint: a.checkpoint.clone(),
        tasks: a.task.clone(),
        episodes: a.episodes,
        seed: 1,
        max_steps: Some(a.max_steps),
        json: None,
        set: a.set.iter().cloned().chain([format!("TIMINGS={}", timings.display())]).collect(),
    };
    // 1. Through dora.
    println!("through dora: {} x {} episodes of at most {} steps ...", a.task, a.episodes, a.max_steps);
    eval::eval(&ev)?;
    let rows: Vec<serde_json::Value> = std::fs::read_to_string(&timings)
        .with_context(|| {
            format!("{}: the sim wrote no timings (does the graph's sim have a TIMINGS env key?)", timings.display())
        })?
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect();
    let schedule: Vec<(i64, i64, f64)> = rows
        .iter()
        .filter_map(|r| Some((r.get("episode")?.as_i64()?, r.get("step")?.as_i64()?, r.get("latency_ms")?.as_f64()?)))
        .collect();
    if schedule.is_empty() {
        bail!("{}: no control steps recorded", timings.display());
    }
    // 2. The same operators in this process, on the same schedule.
    let (gpath, _) = eval::derive_eval_graph(&ev, &work, &work.join("unused-results.jsonl"))?;
    let mut g = build(&gpath)?;
    let mut rng = Rng::new(7);
    let mut local = Vec::with_capacity(schedule.len());
    let mut plan = Vec::with_capacity(schedule.len());
    let mut current = None;
    for &(e, t, _) in &schedule {
        if current != Some(e) {
            if let Some(prev) = current {
                g.run(vec![event("done", prev, t, &a.task)]);
            }
            let mut instr = MetadataParameters::new();
            ids(&mut instr, e, 0, &a.task);
            g.run(vec![
                event("reset", e, 0, &a.task),
                ("instruction".into(), instr, unimpa_msg::tensor::encode_text(&["reach the goal"])),
            ]);
            current = Some(e);
        }
        let msgs = observation(&mut rng, g.image_size, e, t, &a.task)?;
        let t0 = Instant::now();
        let (acted, planned) = g.run(msgs);
        local.push(1e3 * t0.elapsed().as_secs_f64());
        plan.push(planned);
        if !acted {
            bail!("in-process: no action came back for episode {e} step {t}");
        }
    }
    let dora_ms: Vec<f64> = schedule.iter().map(|s| s.2).collect();
    let pick =
        |v: &[f64], want: bool| -> Vec<f64> { v.iter().zip(&plan).filter(|(_, p)| **p == want).map(|(x, _)| *x).collect() };
    let table = [
        ("all steps", summary(&dora_ms), summary(&local)),
        ("plan steps", summary(&pick(&dora_ms, true)), summary(&pick(&local, true))),
        ("chunk steps", summary(&pick(&dora_ms, false)), summary(&pick(&local, false))),
    ];
    println!(
        "\nper-control-step latency, {} ({} steps; sim side for dora), profile {}",
        a.graph.display(),
        schedule.len(),
        unimpa_msg::build_profile()
    );
    println!("| steps       |     n | dora mean ms | dora p50 | dora p90 | in-process mean ms | p50 | p90 | dora / in-process (mean) |");
    println!("|-------------|------:|-------------:|---------:|---------:|-------------------:|----:|----:|-------------------------:|");
    let mut json_rows = Vec::new();
    for (name, d, l) in &table {
        let ratio = if l.mean_ms > 0.0 { d.mean_ms / l.mean_ms } else { f64::NAN };
        println!(
            "| {name:<11} | {:>5} | {:>12.2} | {:>8.2} | {:>8.2} | {:>18.2} | {:>.2} | {:>.2} | {ratio:>23.3}x |",
            d.steps, d.mean_ms, d.p50_ms, d.p90_ms, l.mean_ms, l.p50_ms, l.p90_ms
        );
        json_rows.push(serde_json::json!({"steps": name, "dora": d, "in_process": l, "ratio_mean": ratio}));
    }
    if let Some(p) = &a.json {
        let j = serde_json::json!({
            "graph": a.graph.display().to_string(),
            "checkpoint": a.checkpoint.as_ref().map(|c| c.display().to_string()),
            "task": a.task, "episodes": a.episodes, "max_steps": a.max_steps,
            "machine": machine(),
            "rows": json_rows,
        });
        std::fs::write(p, serde_json::to_string_pretty(&j)?).with_context(|| p.display().to_string())?;
        println!("wrote {}", p.display());
    }
    let _ = std::fs::remove_dir_all(&work);
    Ok(())
}
