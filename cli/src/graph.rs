//! `unimpa graph check`: verifies a dora YAML graph against the port schemas
//! of its nodes before launch.
//!
//! Schemas come from (1) the operators built into this binary, matched by the
//! node's executable name, (2) a `schema.yml` beside the node's `path`.
//! Checks: node ids, sources, declared outputs, unknown ports, dtype and
//! shape (after binding symbolic dims from each node's `env:`), required
//! inputs, dora `output_types`/`input_types` vs. the schema, and outputs that
//! nobody consumes (warning).

use serde_yaml::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::path::{Path, PathBuf};
use unimpa_msg::schema::unify;
use unimpa_msg::{Bindings, NodeSchema};

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    Error,
    Warning,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Diagnostic {
    pub level: Level,
    pub file: PathBuf,
    pub node: Option<String>,
    pub msg: String,
}

impl fmt::Display for Diagnostic {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let lvl = match self.level {
            Level::Error => "error",
            Level::Warning => "warning",
        };
        write!(f, "{lvl}: {}: ", self.file.display())?;
        if let Some(n) = &self.node {
            write!(f, "node '{n}': ")?;
        }
        f.write_str(&self.msg)
    }
}

/// One node of a dora graph, as far as the checker needs it.
#[derive(Debug, Clone, Default)]
pub struct GraphNode {
    pub id: String,
    pub path: Option<String>,
    pub env: BTreeMap<String, String>,
    /// input port -> (source node, source output); timers are skipped.
    pub inputs: BTreeMap<String, (String, String)>,
    pub timer_inputs: BTreeSet<String>,
    pub outputs: Vec<String>,
    pub output_types: BTreeMap<String, String>,
    pub input_types: BTreeMap<String, String>,
}

fn scalar_string(v: &Value) -> Option<String> {
    match v {
        Value::String(s) => Some(s.clone()),
        Value::Number(n) => Some(n.to_string()),
        Value::Bool(b) => Some(b.to_string()),
        _ => None,
    }
}

fn string_map(v: Option<&Value>, what: &str, node: &str) -> Result<BTreeMap<String, String>, String> {
    let mut out = BTreeMap::new();
    let Some(v) = v else { return Ok(out) };
    if v.is_null() {
        return Ok(out);
    }
    let m = v.as_mapping().ok_or_else(|| format!("node '{node}': '{what}' must be a mapping"))?;
    for (k, val) in m {
        let k = scalar_string(k).ok_or_else(|| format!("node '{node}': '{what}' has a non-string key"))?;
        let val = scalar_string(val).ok_or_else(|| format!("node '{node}': {what}.{k} must be a scalar value"))?;
        out.insert(k, val);
    }
    Ok(out)
}

/// Parses the parts of a dora graph the checker uses.
pub fn parse_graph(text: &str) -> Result<Vec<GraphNode>, String> {
    let doc: Value = serde_yaml::from_str(text).map_err(|e| format!("not valid YAML: {e}"))?;
    let nodes = doc
        .get("nodes")
        .ok_or("no 'nodes' list (expected a dora dataflow with 'nodes:')")?
        .as_sequence()
        .ok_or("'nodes' must be a list")?;
    let mut out = Vec::new();
    for (i, n) in nodes.iter().enumerate() {
        let id = n.get("id").and_then(scalar_string).ok_or_else(|| format!("nodes[{i}]: missing 'id'"))?;
        let mut g = GraphNode {
            id: id.clone(),
            path: n.get("path").and_then(scalar_string),
            env: string_map(n.get("env"), "env", &id)?,
            output_types: string_map(n.get("output_types"), "output_types", &id)?,
            input_types: string_map(n.get("input_types"), "input_types", &id)?,
            ..Default::default()
        };
        if let Some(outs) = n.get("outputs") {
            let seq = outs.as_sequence().ok_or_else(|| format!("node '{id}': 'outputs' must be a list"))?;
            for o in seq {
                g.outputs.push(scalar_string(o).ok_or_else(|| format!("node '{id}': outputs must be strings"))?);
            }
        }
        if let Some(ins) = n.get("inputs") {
            let m = ins.as_mapping().ok_or_else(|| format!("node '{id}': 'inputs' must be a mapping"))?;
            for (k, v) in m {
                let port = scalar_string(k).ok_or_else(|| format!("node '{id}': input names must be strings"))?;
                let src = match v {
                    Value::String(s) => s.clone(),
                    Value::Mapping(_) => v
                        .get("source")
                        .and_then(scalar_string)
                        .ok_or_else(|| format!("node '{id}': input '{port}' needs a 'source'"))?,
                    _ => return Err(format!("node '{id}': input '{port}' must be 'node/output' or a mapping with 'source'")),
                };
                if src.starts_with("dora/") {
                    g.timer_inputs.insert(port);
                    continue;
                }
                let (sn, so) = src
                    .split_once('/')
                    .ok_or_else(|| format!("node '{id}': input '{port}': source '{src}' is not of the form 'node/output'"))?;
                g.inputs.insert(port, (sn.to_string(), so.to_string()));
            }
        }
        out.push(g);
    }
    Ok(out)
}

/// Where schemas come from.
pub struct Registry {
    builtin: BTreeMap<String, NodeSchema>,
}

impl Registry {
    /// The schemas of every operator built into unimpa.
    pub fn builtin() -> Self {
        let mut builtin = BTreeMap::new();
        for s in crate::operators::schemas() {
            builtin.insert(s.node.clone(), s);
        }
        Self { builtin }
    }

    pub fn names(&self) -> Vec<&str> {
        self.builtin.keys().map(|s| s.as_str()).collect()
    }

    /// The schema for a node `path`, relative to the graph's directory.
    pub fn lookup(&self, path: &str, graph_dir: &Path) -> Result<Option<(NodeSchema, String)>, String> {
        let p = Path::new(path);
        let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("");
        if let Some(s) = self.builtin.get(stem) {
            return Ok(Some((s.clone(), format!("built-in operator '{stem}'"))));
        }
        let resolved = if p.is_absolute() { p.to_path_buf() } else { graph_dir.join(p) };
        if let Some(dir) = resolved.parent() {
            let f = dir.join("schema.yml");
            if f.exists() {
                let text = std::fs::read_to_string(&f).map_err(|e| format!("{}: {e}", f.display()))?;
                let s = NodeSchema::from_yaml(&text).map_err(|e| format!("{}: {e}", f.display()))?;
                s.validate().map_err(|e| format!("{}: {e}", f.display()))?;
                return Ok(Some((s, f.display().to_string())));
            }
        }
        Ok(None)
    }
}

/// Checks one graph file.
pub fn check_file(file: &Path, reg: &Registry) -> Vec<Diagnostic> {
    let text = match std::fs::read_to_string(file) {
        Ok(t) => t,
        Err(e) => {
            return vec![Diagnostic { level: Level::Error, file: file.into(), node: None, msg: format!("cannot read: {e}") }]
        }
    };
    if crate::experiment::is_experiment(&text) {
        return crate::experiment::check(file, reg);
    }
    let dir = file.parent().unwrap_or(Path::new("."));
    check_text(&text, file, dir, reg)
}

pub fn check_text(text: &str, file: &Path, dir: &Path, reg: &Registry) -> Vec<Diagnostic> {
    let mut diags = Vec::new();
    let mut err = |node: Option<&str>, msg: String| {
        diags.push(Diagnostic { level: Level::Error, file: file.into(), node: node.map(str::to_string), msg })
    };
    let nodes = match parse_graph(text) {
        Ok(n) => n,
        Err(e) => {
            err(None, e);
            return diags;
        }
    };
    let mut by_id: BTreeMap<&str, &GraphNode> = BTreeMap::new();
    for n in &nodes {
        if n.id.contains('/') {
            err(Some(&n.id), "node ids must not contain '/'".into());
        }
        if by_id.insert(n.id.as_str(), n).is_some() {
            err(Some(&n.id), "duplicate node id".into());
        }
    }
    // Schemas and bindings per node.
    let mut schemas: BTreeMap<&str, (NodeSchema, Bindings)> = BTreeMap::new();
    let mut warnings: Vec<(Option<String>, String)> = Vec::new();
    for n in &nodes {
        let Some(path) = &n.path else {
            warnings.push((Some(n.id.clone()), "no 'path' (operators/runtime node): connections not checked".into()));
            continue;
        };
        match reg.lookup(path, dir) {
            Ok(Some((s, _))) => {
                let env = |k: &str| n.env.get(k).cloned();
                match s.bind(&env) {
                    Ok(b) => {
                        schemas.insert(n.id.as_str(), (s, b));
                    }
                    Err(e) => err(Some(&n.id), e.to_string()),
                }
            }
            Ok(None) => warnings.push((
                Some(n.id.clone()),
                format!(
                    "no schema for path '{path}' (not a built-in operator, no schema.yml beside it): connections not checked"
                ),
            )),
            Err(e) => err(Some(&n.id), format!("bad schema: {e}")),
        }
    }
    let mut consumed: BTreeSet<(String, String)> = BTreeSet::new();
    for n in &nodes {
        let mine = schemas.get(n.id.as_str());
        if let Some((s, _)) = mine {
            for o in &n.outputs {
                if !s.outputs.contains_key(o) {
                    err(
                        Some(&n.id),
                        format!(
                            "output '{o}' is not a port of {} (outputs: {})",
                            s.node,
                            s.outputs.keys().cloned().collect::<Vec<_>>().join(", ")
                        ),
                    );
                }
            }
            for (o, urn) in &n.output_types {
                if let Some(spec) = s.outputs.get(o) {
                    if let Some(want) = spec.dtype.dora_type_urn() {
                        if urn != want {
                            err(Some(&n.id), format!("output_types.{o} is {urn}, but {} sends {} ({want})", s.node, spec.dtype));
                        }
                    }
                }
            }
        }
        for (port, (sn, so)) in &n.inputs {
            consumed.insert((sn.clone(), so.clone()));
            let Some(src) = by_id.get(sn.as_str()) else {
                err(
                    Some(&n.id),
                    format!(
                        "input '{port}': source node '{sn}' does not exist (nodes: {})",
                        by_id.keys().cloned().collect::<Vec<_>>().join(", ")
                    ),
                );
                continue;
            };
            if !src.outputs.iter().any(|o| o == so) {
                err(
                    Some(&n.id),
                    format!("input '{port}': '{sn}/{so}' is not an output of node '{sn}' (outputs: {})", src.outputs.join(", ")),
                );
                continue;
            }
            let in_spec = match mine {
                Some((s, _)) => match s.inputs.get(port) {
                    Some(spec) => Some(spec),
                    None => {
                        err(
                            Some(&n.id),
                            format!(
                                "input '{port}' is not a port of {} (inputs: {})",
                                s.node,
                                s.inputs.keys().cloned().collect::<Vec<_>>().join(", ")
                            ),
                        );
                        continue;
                    }
                },
                None => None,
            };
            if let (Some(urn), Some(spec)) = (n.input_types.get(port), in_spec) {
                if let Some(want) = spec.dtype.dora_type_urn() {
                    if urn != want {
                        err(Some(&n.id), format!("input_types.{port} is {urn}, but the port takes {} ({want})", spec.dtype));
                    }
                }
            }
            let out_spec = schemas.get(sn.as_str()).and_then(|(s, b)| s.outputs.get(so).map(|sp| (sp, b)));
            if let (Some(inp), Some((out, ob)), Some((_, ib))) = (in_spec, out_spec, mine) {
                if let Err(why) = unify(out, ob, inp, ib) {
                    err(Some(&n.id), format!("input '{port}' <- '{sn}/{so}': {why}"));
                }
            }
        }
        if let Some((s, _)) = mine {
            for (p, spec) in &s.inputs {
                if spec.required && !n.inputs.contains_key(p) && !n.timer_inputs.contains(p) {
                    err(Some(&n.id), format!("required input '{p}' of {} is not connected", s.node));
                }
            }
            for group in &s.required_one_of {
                if !group.iter().any(|p| n.inputs.contains_key(p)) {
                    err(Some(&n.id), format!("needs at least one of the inputs {} connected", group.join(", ")));
                }
            }
        }
    }
    for n in &nodes {
        for o in &n.outputs {
            if !consumed.contains(&(n.id.clone(), o.clone())) {
                warnings.push((Some(n.id.clone()), format!("output '{o}' is not consumed by any node")));
            }
        }
    }
    for (node, msg) in warnings {
        diags.push(Diagnostic { level: Level::Warning, file: file.into(), node, msg });
    }
    diags
}

/// Rewrites a graph for a run: relative `path`s become absolute (so the
/// graph can live anywhere), bare executable names are resolved on `PATH`
/// (with `extra_bin` first), env values that are relative paths (`./`,
/// `../`) are joined to the graph's directory, and `env` keys in
/// `overrides` are set on every node that already declares them.
pub fn derive_graph(
    text: &str,
    graph_dir: &Path,
    extra_bin: &[PathBuf],
    overrides: &[(String, String)],
) -> Result<String, String> {
    let mut doc: Value = serde_yaml::from_str(text).map_err(|e| format!("not valid YAML: {e}"))?;
    let nodes = doc.get_mut("nodes").and_then(|n| n.as_sequence_mut()).ok_or("no 'nodes' list")?;
    for n in nodes.iter_mut() {
        let Some(m) = n.as_mapping_mut() else { continue };
        if let Some(Value::String(p)) = m.get(Value::from("path")).cloned() {
            if p != "dynamic" {
                let abs = resolve_path(&p, graph_dir, extra_bin).ok_or_else(|| {
                    format!(
                        "node path '{p}' not found (relative to {} or on PATH; build with `cargo build --workspace`)",
                        graph_dir.display()
                    )
                })?;
                m.insert(Value::from("path"), Value::from(abs.to_string_lossy().to_string()));
            }
        }
        if let Some(Value::Mapping(env)) = m.get_mut(Value::from("env")) {
            // Relative file paths in env values are relative to the graph file.
            for (_, v) in env.iter_mut() {
                if let Value::String(s) = v {
                    if s.starts_with("../") || s.starts_with("./") {
                        let j = graph_dir.join(s.as_str());
                        let abs = std::path::absolute(&j).unwrap_or(j);
                        *v = Value::from(abs.to_string_lossy().to_string());
                    }
                }
            }
            for (k, v) in overrides {
                if env.contains_key(Value::from(k.as_str())) {
                    env.insert(Value::from(k.as_str()), Value::from(v.as_str()));
                }
            }
        }
    }
    serde_yaml::to_string(&doc).map_err(|e| e.to_string())
}

pub fn resolve_path(p: &str, graph_dir: &Path, extra_bin: &[PathBuf]) -> Option<PathBuf> {
    let path = Path::new(p);
    if path.is_absolute() {
        return path.exists().then(|| path.to_path_buf());
    }
    let rel = graph_dir.join(path);
    if p.contains('/') || rel.exists() {
        return rel.exists().then(|| rel.canonicalize().unwrap_or(rel));
    }
    let path_var = std::env::var_os("PATH").unwrap_or_default();
    extra_bin.iter().cloned().chain(std::env::split_paths(&path_var)).map(|d| d.join(p)).find(|c| c.is_file())
}
