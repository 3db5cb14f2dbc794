//! `unimpa experiment`: the paper's ablation tables as experiment files, a
//! resumable runner and the report.
//!
//! An experiment file is YAML with one top-level key `experiment`. The default
//! UniMPA experiment (`graphs/experiment/unimpa.yml`) names the stage-1 memory
//! config, the stage-2 training graph and its config, the closed-loop deploy
//! graph and the presets (`small`, `tiny`). A row file
//! (`graphs/ablation/<table>/<row>.yml`) `extends` it and states only what the
//! row changes:
//!
//! - `memory.set` / `train.set`: overlays (deep merge; `null` deletes a key)
//!   onto the stage-1 / stage-2 training configs; `train: null` = no policy;
//! - `bank.no_temporal`, `retrieval`: how the bank is built and searched (the
//!   priors for training and the deploy graph's `action-prior` alike);
//! - `eval.remove` (nodes; inputs fed by them go too), `eval.env`
//!   (`{node: {KEY: value}}`), `eval.inputs` (`{node: {port: source | null}}`):
//!   edits of the deploy graph.
//!
//! `run` executes, per row and training seed: stage-1 memory (shared by every
//! row that leaves stage 1 alone, cached by its config), the bank, the
//! priors, stage-2 training and the closed loop, each step skipped when its
//! output exists (so an interrupted run resumes), and writes
//! `<results>/<table>.json`. `report` turns those into Markdown tables and bar
//! charts.

use crate::graph::{self, Diagnostic, Level, Registry};
use anyhow::{bail, Context};
use serde_json::json;
use serde_yaml::{Mapping, Value};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// Paper LIBERO columns of the ablation tables.
pub const PAPER_COLUMNS: [&str; 5] = ["Spatial", "Object", "Goal", "Long", "Avg."];

/// True when the YAML text is an experiment file (top-level key `experiment`).
pub fn is_experiment(text: &str) -> bool {
    serde_yaml::from_str::<Value>(text).ok().and_then(|v| v.get("experiment").cloned()).is_some()
}

/// Deep merge: mappings merge key by key, `null` deletes, anything else replaces.
pub fn merge(base: &mut Value, over: &Value) {
    match (base, over) {
        (Value::Mapping(b), Value::Mapping(o)) => {
            for (k, v) in o {
                if v.is_null() {
                    b.remove(k);
                } else if let Some(bv) = b.get_mut(k) {
                    merge(bv, v);
                } else {
                    b.insert(k.clone(), v.clone());
                }
            }
        }
        (b, o) => *b = o.clone(),
    }
}

/// Path-valued keys of an experiment, made absolute relative to the file that names them.
const PATH_KEYS: [&[&str]; 5] =
    [&["memory", "config"], &["memory", "run"], &["train", "graph"], &["train", "config"], &["eval", "graph"]];

fn absolutize(exp: &mut Value, dir: &Path) {
    let abs = |v: &mut Value| {
        if let Value::String(s) = v {
            let p = dir.join(s.as_str());
            let p = std::fs::canonicalize(&p).or_else(|_| std::path::absolute(&p)).unwrap_or(p);
            *s = p.display().to_string();
        }
    };
    for keys in PATH_KEYS {
        let mut v = Some(&mut *exp);
        for k in keys {
            v = v.and_then(|x| x.get_mut(*k));
        }
        if let Some(v) = v {
            abs(v);
        }
    }
    if let Some(Value::Mapping(presets)) = exp.get_mut("presets") {
        for (_, p) in presets.iter_mut() {
            for k in ["data", "vjepa"] {
                if let Some(v) = p.get_mut(k) {
                    abs(v);
                }
            }
        }
    }
}

/// The `experiment` mapping of `file` with its `extends` chain merged in (paths absolute).
pub fn load(file: &Path) -> anyhow::Result<Value> {
    fn inner(file: &Path, depth: usize) -> anyhow::Result<Value> {
        if depth > 8 {
            bail!("{}: 'extends' nests deeper than 8 files (a cycle?)", file.display());
        }
        let text = std::fs::read_to_string(file).with_context(|| format!("cannot read {}", file.display()))?;
        let doc: Value = serde_yaml::from_str(&text).with_context(|| format!("{}: not valid YAML", file.display()))?;
        let Some(mut exp) = doc.get("experiment").cloned() else {
            bail!("{}: no top-level key 'experiment' (expected an experiment file)", file.display())
        };
        if !exp.is_mapping() {
            bail!("{}: key 'experiment': expected a mapping", file.display());
        }
        let dir = file.parent().unwrap_or(Path::new("."));
        absolutize(&mut exp, dir);
        let Some(parent) = exp.get("extends").and_then(Value::as_str).map(|s| dir.join(s)) else { return Ok(exp) };
        let mut base = inner(&parent, depth + 1).with_context(|| format!("{}: key 'extends'", file.display()))?;
        if let Value::Mapping(m) = &mut exp {
            m.remove("extends");
        }
        // The base's own row description never leaks into a row.
        if let Value::Mapping(m) = &mut base {
            m.remove("row");
            m.remove("missing");
        }
        merge(&mut base, &exp);
        Ok(base)
    }
    inner(file, 0)
}

/// One resolved experiment row.
#[derive(Debug, Clone)]
pub struct Row {
    pub file: PathBuf,
    pub table: String,
    /// File stem: the row's id.
    pub id: String,
    pub name: String,
    pub paper: Vec<f64>,
    /// Why the row cannot run yet (a switch the code does not have).
    pub missing: Option<String>,
    pub exp: Value,
}

fn str_at<'a>(v: &'a Value, keys: &[&str]) -> Option<&'a str> {
    let mut x = v;
    for k in keys {
        x = x.get(*k)?;
    }
    x.as_str()
}

impl Row {
    pub fn load(file: &Path) -> anyhow::Result<Self> {
        let exp = load(file)?;
        let f = file.display();
        let id = file.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        let row = exp.get("row").with_context(|| format!("{f}: key 'experiment.row' missing (table, name, paper)"))?;
        let table = str_at(row, &["table"]).with_context(|| format!("{f}: key 'experiment.row.table': expected a string"))?;
        let name = str_at(row, &["name"]).with_context(|| format!("{f}: key 'experiment.row.name': expected a string"))?;
        let paper: Vec<f64> = match row.get("paper") {
            None | Some(Value::Null) => Vec::new(),
            Some(p) => serde_yaml::from_value(p.clone())
                .with_context(|| format!("{f}: key 'experiment.row.paper': expected a list of 5 numbers (LIBERO columns)"))?,
        };
        if !paper.is_empty() && paper.len() != PAPER_COLUMNS.len() {
            bail!("{f}: key 'experiment.row.paper': {} numbers, expected {} ({})", paper.len(), 5, PAPER_COLUMNS.join(", "));
        }
        for keys in [&["eval", "graph"][..], &["memory", "config"]] {
            if str_at(&exp, keys).is_none() {
                bail!("{f}: key 'experiment.{}' missing (set it here or in the file it extends)", keys.join("."));
            }
        }
        if exp.get("train").is_some_and(|t| !t.is_null()) && str_at(&exp, &["train", "config"]).is_none() {
            bail!("{f}: key 'experiment.train.config' missing");
        }
        let missing = exp.get("missing").and_then(Value::as_str).map(str::to_string);
        Ok(Self { file: file.into(), table: table.into(), id, name: name.into(), paper, missing, exp })
    }

    pub fn trains(&self) -> bool {
        self.exp.get("train").is_some_and(|t| !t.is_null())
    }

    pub fn retrieval(&self) -> String {
        self.exp.get("retrieval").and_then(Value::as_str).unwrap_or("coarse-to-fine").to_string()
    }

    /// `proposer: false`: priors and the deploy graph's action prior without the Action Proposer.
    fn proposer(&self) -> bool {
        self.exp.get("proposer").and_then(Value::as_bool).unwrap_or(true)
    }

    fn no_temporal(&self) -> bool {
        self.exp.get("bank").and_then(|b| b.get("no_temporal")).and_then(Value::as_bool).unwrap_or(false)
    }

    fn preset(&self, name: &str) -> anyhow::Result<Value> {
        self.exp.get("presets").and_then(|p| p.get(name)).cloned().with_context(|| {
            let have: Vec<String> = self
                .exp
                .get("presets")
                .and_then(Value::as_mapping)
                .map(|m| m.keys().filter_map(|k| k.as_str().map(str::to_string)).collect())
                .unwrap_or_default();
            format!("{}: no preset '{name}' (have: {})", self.file.display(), have.join(", "))
        })
    }

    /// The deploy graph with the row's edits, as YAML text (paths as in the base graph).
    pub fn eval_graph_text(&self) -> anyhow::Result<(String, PathBuf)> {
        let f = self.file.display();
        let gpath = PathBuf::from(str_at(&self.exp, &["eval", "graph"]).unwrap_or_default());
        let text = std::fs::read_to_string(&gpath).with_context(|| format!("{f}: eval.graph {}", gpath.display()))?;
        let mut doc: Value = serde_yaml::from_str(&text).with_context(|| format!("{}: not valid YAML", gpath.display()))?;
        let eval = self.exp.get("eval").cloned().unwrap_or(Value::Null);
        let remove: Vec<String> = match eval.get("remove") {
            None | Some(Value::Null) => Vec::new(),
            Some(v) => serde_yaml::from_value(v.clone())
                .with_context(|| format!("{f}: key 'eval.remove': expected a list of node ids"))?,
        };
        let Some(nodes) = doc.get_mut("nodes").and_then(Value::as_sequence_mut) else {
            bail!("{}: no 'nodes' list", gpath.display())
        };
        let id_of = |n: &Value| n.get("id").and_then(Value::as_str).unwrap_or("").to_string();
        let ids: Vec<String> = nodes.iter().map(id_of).collect();
        for r in &remove {
            if !ids.contains(r) {
                bail!("{f}: key 'eval.remove': no node '{r}' in {} (nodes: {})", gpath.display(), ids.join(", "));
            }
        }
        nodes.retain(|n| !remove.contains(&id_of(n)));
        let fed_by_removed = |src: &Value| {
            let s = src.as_str().or_else(|| src.get("source").and_then(Value::as_str)).unwrap_or("");
            remove.iter().any(|r| s.split('/').next() == Some(r.as_str()))
        };
        for (key, what) in [("env", "{node: {KEY: value}}"), ("inputs", "{node: {port: source | null}}")] {
            let Some(edits) = eval.get(key) else { continue };
            let Some(edits) = edits.as_mapping() else { bail!("{f}: key 'eval.{key}': expected {what}") };
            for (node, kv) in edits {
                let node = node.as_str().unwrap_or("");
                let Some(n) = nodes.iter_mut().find(|n| id_of(n) == node) else {
                    bail!("{f}: key 'eval.{key}.{node}': no such node in the derived graph")
                };
                let Some(m) = n.as_mapping_mut() else { continue };
                let slot = m.entry(Value::from(key)).or_insert_with(|| Value::Mapping(Mapping::new()));
                merge(slot, kv);
            }
        }
        for n in nodes.iter_mut() {
            if let Some(Value::Mapping(inputs)) = n.get_mut("inputs") {
                inputs.retain(|_, src| !fed_by_removed(src));
            }
        }
        Ok((serde_yaml::to_string(&doc)?, gpath))
    }

    /// The `stage` ("train": stage 2, "memory": stage 1) config file with the
    /// preset's and then the row's overlay (`<stage>.set`) merged in.
    fn overlaid_config(&self, stage: &str, preset: &Value) -> anyhow::Result<Value> {
        let path = PathBuf::from(str_at(&self.exp, &[stage, "config"]).unwrap_or_default());
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("{}: {stage}.config {}", self.file.display(), path.display()))?;
        let mut cfg: Value = serde_yaml::from_str(&text).with_context(|| format!("{}: not valid YAML", path.display()))?;
        for o in [preset.get(stage), self.exp.get(stage).and_then(|t| t.get("set"))].into_iter().flatten() {
            merge(&mut cfg, o);
        }
        Ok(cfg)
    }

    /// The stage-2 training config (paths filled by `run`).
    fn train_config(&self, preset: &Value) -> anyhow::Result<Value> {
        self.overlaid_config("train", preset)
    }

    /// The stage-1 memory config.
    fn memory_config(&self, preset: &Value) -> anyhow::Result<Value> {
        self.overlaid_config("memory", preset)
    }

    fn changes_memory(&self) -> bool {
        self.exp.get("memory").and_then(|m| m.get("set")).is_some_and(|s| !s.is_null())
    }
}

/// `graph check` of an experiment file: the row resolves, its configs parse,
/// and the derived deploy graph (and the training graph) check.
pub fn check(file: &Path, reg: &Registry) -> Vec<Diagnostic> {
    let err = |msg: String| vec![Diagnostic { level: Level::Error, file: file.into(), node: None, msg }];
    let row = match Row::load(file) {
        Ok(r) => r,
        Err(e) => return err(format!("{e:#}")),
    };
    let mut diags = Vec::new();
    let presets: Vec<String> = row
        .exp
        .get("presets")
        .and_then(Value::as_mapping)
        .map(|m| m.keys().filter_map(|k| k.as_str().map(str::to_string)).collect())
        .unwrap_or_default();
    for p in &presets {
        let Ok(preset) = row.preset(p) else { continue };
        if row.trains() {
            match row.train_config(&preset).and_then(|c| {
                unimpa_model::run::TrainConfig::from_yaml_str(
                    &serde_yaml::to_string(&c)?,
                    &format!("{} (preset {p})", file.display()),
                )
            }) {
                Ok(_) => {}
                Err(e) => diags.extend(err(format!("preset {p}: the derived stage-2 config does not parse: {e:#}"))),
            }
        }
        match row.memory_config(&preset).and_then(|c| {
            memory_trainer::Stage1Config::from_yaml(&serde_yaml::to_string(&c)?, &format!("{} (preset {p})", file.display()))
        }) {
            Ok(_) => {}
            Err(e) => diags.extend(err(format!("preset {p}: the derived stage-1 config does not parse: {e:#}"))),
        }
    }
    if let Err(e) = action_prior::parse_mode(&row.retrieval(), 0.1, 8) {
        diags.extend(err(format!("key 'experiment.retrieval': {e:#}")));
    }
    match row.eval_graph_text() {
        Ok((text, gpath)) => {
            let dir = gpath.parent().unwrap_or(Path::new("."));
            diags.extend(graph::check_text(&text, file, dir, reg));
        }
        Err(e) => diags.extend(err(format!("{e:#}"))),
    }
    if let Some(t) = str_at(&row.exp, &["train", "graph"]) {
        diags.extend(graph::check_file(Path::new(t), reg).into_iter().filter(|d| d.level == Level::Error));
    }
    diags
}

/// Every experiment file under `path` (a file or a directory, recursively), sorted.
pub fn row_files(path: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    fn walk(p: &Path, out: &mut Vec<PathBuf>) -> anyhow::Result<()> {
        if p.is_dir() {
            for e in std::fs::read_dir(p)? {
                walk(&e?.path(), out)?;
            }
        } else if p.extension().is_some_and(|x| x == "yml" || x == "yaml") {
            out.push(p.to_path_buf());
        }
        Ok(())
    }
    walk(path, &mut out).with_context(|| format!("cannot list {}", path.display()))?;
    // Within a table the "(Ours)" row (full.yml) comes last, as in the paper.
    out.sort_by_key(|p| (p.parent().map(Path::to_path_buf), p.file_stem().is_some_and(|s| s == "full"), p.clone()));
    if out.is_empty() {
        bail!("{}: no experiment files", path.display());
    }
    Ok(out)
}

pub struct RunArgs {
    pub paths: Vec<PathBuf>,
    pub preset: String,
    pub seeds: u64,
    pub episodes: usize,
    pub results: PathBuf,
    /// Override of the stage-2 `train.steps` (e.g. 1 for a smoke run).
    pub train_steps: Option<usize>,
}

fn short_hash(s: &str) -> String {
    // FNV-1a, enough to key caches by config text.
    let mut h: u64 = 0xcbf29ce484222325;
    for b in s.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x100000001b3);
    }
    format!("{:012x}", h & 0xffff_ffff_ffff)
}

/// Runs `unimpa <args>` (this binary) and fails with its output.
fn unimpa(args: &[String]) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("cannot find the unimpa binary")?;
    // Progress on stdout, one line per step (the step's own output follows).
    println!("== unimpa {}", args.join(" "));
    let st = Command::new(exe).args(args).status().context("cannot start unimpa")?;
    if !st.success() {
        bail!("`unimpa {}` failed: {st}", args.join(" "));
    }
    Ok(())
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

/// Writes `text` to `path` through a temporary file (a crash leaves no half file).
fn write_atomic(path: &Path, text: &str) -> anyhow::Result<()> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot move {} into place", tmp.display()))
}

/// Data, V-JEPA cache, memory run, bank and priors of one row (shared across rows by cache keys).
struct Inputs {
    data: PathBuf,
    memory: PathBuf,
    bank: PathBuf,
    priors: PathBuf,
}

fn prepare(row: &Row, preset_name: &str, preset: &Value, work: &Path) -> anyhow::Result<Inputs> {
    let pwork = work.join(preset_name);
    std::fs::create_dir_all(&pwork)?;
    // Data: a dataset directory, or generated once per preset.
    let data = match (preset.get("data").and_then(Value::as_str), preset.get("generate")) {
        (Some(d), _) => PathBuf::from(d),
        (None, Some(g)) => {
            let d = pwork.join("data");
            if !d.join("meta/info.json").is_file() {
                let get = |k: &str, def: &str| {
                    g.get(k).map(|v| serde_yaml::to_string(v).unwrap_or_default().trim().to_string()).unwrap_or(def.into())
                };
                let _ = std::fs::remove_dir_all(&d);
                unimpa(&[
                    "data".into(),
                    "generate".into(),
                    "--tasks".into(),
                    get("tasks", "reach"),
                    "--episodes-per-task".into(),
                    get("episodes_per_task", "2"),
                    "--image-size".into(),
                    get("image_size", "32"),
                    "--max-steps".into(),
                    get("max_steps", "60"),
                    "--out".into(),
                    s(&d),
                ])?;
            }
            d
        }
        _ => bail!("{}: preset '{preset_name}' needs 'data' (a dataset) or 'generate'", row.file.display()),
    };
    if !data.join("meta/info.json").is_file() {
        bail!(
            "{}: preset '{preset_name}': {} is not a LeRobot dataset (docs/data.md: unimpa data generate)",
            row.file.display(),
            data.display()
        );
    }
    let has_cache = std::fs::read_dir(data.join("features"))
        .map(|rd| rd.flatten().any(|e| e.file_name().to_string_lossy().starts_with("vjepa-")))
        .unwrap_or(false);
    if !has_cache {
        let model = preset.get("vjepa").and_then(Value::as_str).with_context(|| {
            format!(
                "{}: preset '{preset_name}': no V-JEPA feature cache in {} and no 'vjepa' model",
                row.file.display(),
                data.display()
            )
        })?;
        let mut a = vec!["vjepa".into(), "cache".into(), "--model".into(), model.to_string(), "--data".into(), s(&data)];
        if let Some(t) = preset.get("vjepa_tokens").and_then(Value::as_u64) {
            a.extend(["--tokens".into(), t.to_string()]);
        }
        unimpa(&a)?;
    }
    // Stage 1: the base's run as is, or a run trained from the overlaid config (cached by its text).
    let shipped = str_at(&row.exp, &["memory", "run"]).map(PathBuf::from);
    let mem_cfg = row.memory_config(preset)?;
    let mem_text = serde_yaml::to_string(&mem_cfg)?;
    let (memory, mdir) = match shipped {
        Some(run) if !row.changes_memory() && preset.get("memory").is_none() => {
            let d = pwork.join(format!("memory-shipped-{}", short_hash(&s(&run))));
            (run, d)
        }
        _ => {
            let d = pwork.join(format!("memory-{}", short_hash(&mem_text)));
            let run = d.join("run");
            if !run.join(memory_trainer::files::CONFIG).is_file() || !d.join("done").is_file() {
                std::fs::create_dir_all(&d)?;
                let cfg = d.join("memory.yml");
                write_atomic(&cfg, &mem_text)?;
                unimpa(&[
                    "train".into(),
                    "memory".into(),
                    "--config".into(),
                    s(&cfg),
                    "--data".into(),
                    s(&data),
                    "--out".into(),
                    s(&run),
                ])?;
                std::fs::write(d.join("done"), "")?;
            }
            (run, d)
        }
    };
    std::fs::create_dir_all(&mdir)?;
    let nt = row.no_temporal();
    let bank = mdir.join(if nt { "bank-notemporal.umb" } else { "bank.umb" });
    if !bank.is_file() {
        let tmp = bank.with_extension("partial");
        let mut a =
            vec!["memory".into(), "bank".into(), "--run".into(), s(&memory), "--data".into(), s(&data), "--out".into(), s(&tmp)];
        if nt {
            a.push("--no-temporal".into());
        }
        unimpa(&a)?;
        std::fs::rename(&tmp, &bank)?;
    }
    let retrieval = row.retrieval();
    let priors = mdir.join(format!(
        "priors-{}{}{}.safetensors",
        retrieval.replace(':', "-"),
        if nt { "-notemporal" } else { "" },
        if row.proposer() { "" } else { "-noproposer" }
    ));
    if !priors.is_file() {
        let tmp = priors.with_extension("partial.safetensors");
        unimpa(
            &[
                "memory".into(),
                "priors".into(),
                "--run".into(),
                s(&memory),
                "--bank".into(),
                s(&bank),
                "--data".into(),
                s(&data),
                "--out".into(),
                s(&tmp),
                "--retrieval".into(),
                retrieval,
            ]
            .into_iter()
            .chain((!row.proposer()).then(|| "--no-proposer".to_string()))
            .collect::<Vec<_>>(),
        )?;
        std::fs::rename(&tmp, &priors)?;
    }
    Ok(Inputs { data, memory, bank, priors })
}

/// One (row, seed): stage-2 training (resumed when interrupted) and the closed loop.
fn run_seed(row: &Row, a: &RunArgs, preset: &Value, inputs: &Inputs, seed: u64, dir: &Path) -> anyhow::Result<serde_json::Value> {
    let eval_json = dir.join("eval.json");
    if let Ok(t) = std::fs::read_to_string(&eval_json) {
        if let Ok(v) = serde_json::from_str::<serde_json::Value>(&t) {
            println!("== {} seed {seed}: done before ({})", row.id, eval_json.display());
            return Ok(v);
        }
    }
    std::fs::create_dir_all(dir)?;
    let run = dir.join("run");
    if row.trains() {
        let mut cfg = row.train_config(preset)?;
        if let Some(s2) = cfg.get_mut("stage2").and_then(Value::as_mapping_mut) {
            for (k, p) in [("prior", &inputs.priors), ("memory", &inputs.memory), ("bank", &inputs.bank)] {
                if s2.contains_key(k) {
                    s2.insert(Value::from(k), Value::from(s(p)));
                }
            }
        }
        let t = cfg.get_mut("train").and_then(Value::as_mapping_mut).context("stage-2 config: no 'train' section")?;
        t.insert(Value::from("seed"), Value::from(seed));
        if let Some(n) = a.train_steps {
            t.insert(Value::from("steps"), Value::from(n as u64));
        }
        let cpath = dir.join("config.yml");
        write_atomic(&cpath, &serde_yaml::to_string(&cfg)?)?;
        unimpa(&["train".into(), "--config".into(), s(&cpath), "--data".into(), s(&inputs.data), "--out".into(), s(&run)])?;
    }
    let (text, gpath) = row.eval_graph_text()?;
    let gdir = gpath.parent().unwrap_or(Path::new("."));
    let derived = graph::derive_graph(&text, gdir, &[], &[]).map_err(|e| anyhow::anyhow!("{}: {e}", gpath.display()))?;
    let eval_graph = dir.join("eval.yml");
    write_atomic(&eval_graph, &derived)?;
    let ev = preset.get("eval").cloned().unwrap_or(Value::Null);
    let tasks = ev.get("tasks").and_then(Value::as_str).unwrap_or("reach,push,pick-place,drawer-open,button-press-topdown");
    let mut args: Vec<String> = vec![
        "eval".into(),
        "--graph".into(),
        s(&eval_graph),
        "--tasks".into(),
        tasks.into(),
        "--episodes".into(),
        a.episodes.to_string(),
        "--json".into(),
        s(&eval_json.with_extension("partial.json")),
        // Absolute: the graph's nodes run in dora's working directory, not ours.
        "--set".into(),
        format!("MEMORY={}", s(&absolute(&inputs.memory))),
        "--set".into(),
        format!("BANK={}", s(&absolute(&inputs.bank))),
        "--set".into(),
        format!("RETRIEVAL={}", row.retrieval()),
        "--set".into(),
        format!("PROPOSER={}", if row.proposer() { "on" } else { "off" }),
    ];
    if let Some(m) = ev.get("max_steps").and_then(Value::as_u64) {
        args.extend(["--max-steps".into(), m.to_string()]);
    }
    if let Some(Value::Mapping(set)) = ev.get("set") {
        for (k, v) in set {
            let v = match v {
                Value::String(x) => x.clone(),
                other => serde_yaml::to_string(other)?.trim().to_string(),
            };
            args.extend(["--set".into(), format!("{}={v}", k.as_str().unwrap_or(""))]);
        }
    }
    if row.trains() {
        args.extend(["--checkpoint".into(), s(&run)]);
    } else {
        // No policy: shapes and statistics come from the memory run and the dataset.
        let mem = memory_trainer::LoadedMemory::load(&inputs.memory, &candle_core::Device::Cpu)?;
        let chunk = mem.cfg.chunk;
        args.extend([
            "--set".into(),
            format!("CHUNK={chunk}"),
            "--set".into(),
            format!("REPLAN_STEPS={}", chunk.min(5)),
            "--set".into(),
            format!("STATS={}", s(&absolute(&inputs.data.join("meta/stats.json")))),
        ]);
    }
    unimpa(&args)?;
    std::fs::rename(eval_json.with_extension("partial.json"), &eval_json)?;
    Ok(serde_json::from_str(&std::fs::read_to_string(&eval_json)?)?)
}

/// `p` made absolute against the current directory (unchanged when that fails).
fn absolute(p: &Path) -> PathBuf {
    std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf())
}

fn mean_std(x: &[f64]) -> (f64, f64) {
    let n = x.len().max(1) as f64;
    let m = x.iter().sum::<f64>() / n;
    let v = if x.len() > 1 { x.iter().map(|a| (a - m).powi(2)).sum::<f64>() / (x.len() - 1) as f64 } else { 0.0 };
    (m, v.sqrt())
}

pub fn run(a: &RunArgs) -> anyhow::Result<()> {
    let mut rows = Vec::new();
    for p in &a.paths {
        for f in row_files(p)? {
            rows.push(Row::load(&f)?);
        }
    }
    let work = a.results.join("work");
    std::fs::create_dir_all(&work)?;
    let mut tables: BTreeMap<String, Vec<serde_json::Value>> = BTreeMap::new();
    let total = rows.len();
    let mut failed = Vec::new();
    for (i, row) in rows.iter().enumerate() {
        println!("== row {}/{total}: {} / {} ({})", i + 1, row.table, row.name, row.file.display());
        let mut entry = json!({"row": row.id, "name": row.name, "file": s(&row.file), "paper": row.paper});
        if let Some(m) = &row.missing {
            tracing::warn!(row = %row.id, "not run: {m}");
            entry["missing"] = json!(m);
            tables.entry(row.table.clone()).or_default().push(entry);
            continue;
        }
        let preset = row.preset(&a.preset)?;
        // A failing row is recorded and the next one runs (a rerun retries it).
        let seeds = (|| -> anyhow::Result<Vec<serde_json::Value>> {
            let inputs = prepare(row, &a.preset, &preset, &work)?;
            // Rows that derive the same training config and deploy graph on the same memory
            // (the "(Ours)" row of every table) share one run.
            let train_text = if row.trains() { serde_yaml::to_string(&row.train_config(&preset)?)? } else { "no policy".into() };
            let key = short_hash(&format!(
                "{train_text}\n{}\n{}\n{}\n{}\n{}\n{}\n{:?}\n{}",
                row.eval_graph_text()?.0,
                s(&inputs.memory),
                s(&inputs.bank),
                s(&inputs.priors),
                row.retrieval(),
                a.episodes,
                a.train_steps,
                serde_yaml::to_string(&preset.get("eval"))?,
            ));
            let mut seeds = Vec::new();
            let seed_count = if row.trains() { a.seeds } else { 1 };
            for seed in 0..seed_count {
                let dir = work.join(&a.preset).join("runs").join(&key).join(format!("seed{seed}"));
                tracing::info!(row = %row.id, seed, dir = %dir.display(), "run");
                let v = run_seed(row, a, &preset, &inputs, seed, &dir)?;
                seeds.push(json!({"seed": seed, "dir": s(&dir), "average_success": v["average_success"], "tasks": v["tasks"]}));
            }
            Ok(seeds)
        })();
        let seeds = match seeds {
            Ok(s) => s,
            Err(e) => {
                tracing::error!(row = %row.id, table = %row.table, "row failed: {e:#}");
                entry["error"] = json!(format!("{e:#}"));
                failed.push(format!("{}/{}", row.table, row.id));
                tables.entry(row.table.clone()).or_default().push(entry);
                write_tables(a, &tables)?;
                continue;
            }
        };
        let avg: Vec<f64> = seeds.iter().filter_map(|s| s["average_success"].as_f64()).collect();
        let (m, sd) = mean_std(&avg);
        let mut per_task = serde_json::Map::new();
        if let Some(tasks) = seeds.first().and_then(|s| s["tasks"].as_object()) {
            for t in tasks.keys() {
                let x: Vec<f64> = seeds.iter().filter_map(|s| s["tasks"][t]["success_rate"].as_f64()).collect();
                let (tm, ts) = mean_std(&x);
                per_task.insert(t.clone(), json!({"mean": tm, "std": ts}));
            }
        }
        entry["seeds"] = json!(seeds);
        entry["mean"] = json!(m);
        entry["std"] = json!(sd);
        entry["tasks"] = json!(per_task);
        tables.entry(row.table.clone()).or_default().push(entry);
        // Write as we go: an interrupted run keeps the finished rows' table.
        write_tables(a, &tables)?;
    }
    write_tables(a, &tables)?;
    if !failed.is_empty() {
        bail!("{} of {total} row(s) failed: {} (rerun to retry; finished steps are kept)", failed.len(), failed.join(", "));
    }
    Ok(())
}

fn write_tables(a: &RunArgs, tables: &BTreeMap<String, Vec<serde_json::Value>>) -> anyhow::Result<()> {
    for (table, rows) in tables {
        let path = a.results.join(format!("{table}.json"));
        // Rows run in another invocation stay in the file.
        let mut merged: Vec<serde_json::Value> = std::fs::read_to_string(&path)
            .ok()
            .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
            .filter(|v| v["preset"] == a.preset.as_str() && v["episodes"] == a.episodes)
            .and_then(|v| v["rows"].as_array().cloned())
            .unwrap_or_default();
        for r in rows {
            merged.retain(|m| m["row"] != r["row"]);
            merged.push(r.clone());
        }
        let doc = json!({
            "table": table, "preset": a.preset, "seeds": a.seeds, "episodes": a.episodes,
            "train_steps": a.train_steps,
            "command": std::env::args().skip(1).collect::<Vec<_>>().join(" "),
            "rows": merged,
        });
        write_atomic(&path, &serde_json::to_string_pretty(&doc)?)?;
    }
    Ok(())
}

/// Markdown report (and one bar chart per table) from `<results>/*.json`.
pub fn report(results: &Path, out: &Path) -> anyhow::Result<()> {
    let mut md = String::from("# Ablation results\n\n");
    md.push_str(
        "Success rate in Meta-World (5 tasks, held-out seeds), mean ± std over training seeds. \
         The paper's LIBERO numbers are alongside for reference (its setting, not ours). \
         Made by `unimpa experiment report`.\n\n",
    );
    let mut files: Vec<PathBuf> = std::fs::read_dir(results)
        .with_context(|| format!("cannot list {}", results.display()))?
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|x| x == "json"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("{}: no <table>.json (run `unimpa experiment run` first)", results.display());
    }
    let fig_dir = out.parent().unwrap_or(Path::new(".")).join("figures");
    std::fs::create_dir_all(&fig_dir)?;
    for f in &files {
        let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(f)?)
            .with_context(|| format!("{}: not a results table", f.display()))?;
        let table = v["table"].as_str().unwrap_or("?");
        let rows = v["rows"].as_array().cloned().unwrap_or_default();
        let mut tasks: Vec<String> = Vec::new();
        for r in &rows {
            if let Some(t) = r["tasks"].as_object() {
                for k in t.keys() {
                    if !tasks.contains(k) {
                        tasks.push(k.clone());
                    }
                }
            }
        }
        md.push_str(&format!(
            "## {table}\n\npreset `{}`, {} seed(s), {} episode(s) per task{}\n\n",
            v["preset"].as_str().unwrap_or("?"),
            v["seeds"],
            v["episodes"],
            v["train_steps"].as_u64().map(|n| format!(", {n} training steps")).unwrap_or_default()
        ));
        if let Some(c) = v["command"].as_str() {
            md.push_str(&format!("    unimpa {c}\n\n"));
        }
        md.push_str("| variant |");
        for t in &tasks {
            md.push_str(&format!(" {t} |"));
        }
        md.push_str(" **avg** |");
        for c in PAPER_COLUMNS {
            md.push_str(&format!(" paper {c} |"));
        }
        md.push('\n');
        md.push_str(&"|---".repeat(tasks.len() + 2 + PAPER_COLUMNS.len()));
        md.push_str("|\n");
        let pct = |m: f64, s: f64| format!("{:.0} ± {:.0}", 100.0 * m, 100.0 * s);
        let mut bars = Vec::new();
        for r in &rows {
            md.push_str(&format!("| {} |", r["name"].as_str().unwrap_or("?")));
            if let Some(m) = r["missing"]
                .as_str()
                .map(|m| format!("not run: {m}"))
                .or_else(|| r["error"].as_str().map(|e| format!("failed: {e}")))
            {
                for _ in &tasks {
                    md.push_str(" — |");
                }
                md.push_str(&format!(" {} |", m.replace('|', "/").replace('\n', " ")));
            } else {
                for t in &tasks {
                    let x = &r["tasks"][t];
                    md.push_str(&format!(" {} |", pct(x["mean"].as_f64().unwrap_or(0.0), x["std"].as_f64().unwrap_or(0.0))));
                }
                let (m, s) = (r["mean"].as_f64().unwrap_or(0.0), r["std"].as_f64().unwrap_or(0.0));
                md.push_str(&format!(" **{}** |", pct(m, s)));
                bars.push((r["name"].as_str().unwrap_or("?").to_string(), m, s));
            }
            let paper: Vec<f64> =
                r["paper"].as_array().map(|a| a.iter().filter_map(|x| x.as_f64()).collect()).unwrap_or_default();
            for i in 0..PAPER_COLUMNS.len() {
                md.push_str(&paper.get(i).map(|p| format!(" {p:.1} |")).unwrap_or(" |".into()));
            }
            md.push('\n');
        }
        let png = fig_dir.join(format!("{table}.png"));
        if !bars.is_empty() {
            unimpa_plot::bars(&png, table, &bars)?;
            let rel = png.strip_prefix(out.parent().unwrap_or(Path::new("."))).unwrap_or(&png);
            md.push_str(&format!("\n![{table}]({})\n", rel.display()));
        }
        md.push('\n');
    }
    std::fs::write(out, md).with_context(|| format!("cannot write {}", out.display()))?;
    println!("wrote {}", out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn root() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
    }

    #[test]
    fn merge_is_deep_and_null_deletes() {
        let mut base: Value = serde_yaml::from_str("a: {x: 1, y: {z: 2}}\nb: [1, 2]\nc: 3").unwrap();
        let over: Value = serde_yaml::from_str("a: {y: {z: 5, w: 6}}\nb: [9]\nc: null").unwrap();
        merge(&mut base, &over);
        let want: Value = serde_yaml::from_str("a: {x: 1, y: {z: 5, w: 6}}\nb: [9]").unwrap();
        assert_eq!(base, want);
    }

    #[test]
    fn a_row_changes_only_what_it_states() {
        let base = Row::load(&root().join("graphs/ablation/ablation_memory/full.yml")).unwrap();
        let row = Row::load(&root().join("graphs/ablation/ablation_memory/wo-memory.yml")).unwrap();
        assert_eq!((row.table.as_str(), row.name.as_str()), ("ablation_memory", "w/o Memory"));
        assert_eq!(row.paper, vec![97.0, 97.6, 95.2, 88.0, 94.5]);
        // Training config: exactly the three stage-2 keys differ.
        let preset = row.preset("small").unwrap();
        let (b, r) = (base.train_config(&preset).unwrap(), row.train_config(&preset).unwrap());
        assert_eq!(b["model"], r["model"]);
        assert_eq!(b["train"], r["train"]);
        assert!(b["stage2"].get("prior").is_some() && r["stage2"].get("prior").is_none());
        assert_eq!(r["stage2"]["lambda_p"], Value::from(0.0));
        assert_eq!(r["stage2"]["visual_memory"], Value::from(false));
        assert_eq!(b["stage2"]["lambda_pix"], r["stage2"]["lambda_pix"]);
        // Deploy graph: the two memory nodes are gone, with the inputs they fed; PRIOR is off.
        let g: Value = serde_yaml::from_str(&row.eval_graph_text().unwrap().0).unwrap();
        let nodes = g["nodes"].as_sequence().unwrap();
        let ids: Vec<&str> = nodes.iter().filter_map(|n| n["id"].as_str()).collect();
        assert!(!ids.contains(&"action-prior") && !ids.contains(&"memory-writer") && ids.contains(&"world-expert"), "{ids:?}");
        let fd = nodes.iter().find(|n| n["id"] == "flow-denoiser").unwrap();
        assert!(fd["inputs"].get("prior").is_none() && fd["inputs"].get("world").is_some());
        assert_eq!(fd["env"]["PRIOR"], Value::from("off"));
        assert_eq!(fd["env"]["WORLD"], Value::from("input"), "untouched keys stay");
        let full: Value = serde_yaml::from_str(&base.eval_graph_text().unwrap().0).unwrap();
        assert_eq!(full["nodes"].as_sequence().unwrap().len(), nodes.len() + 2);
    }

    #[test]
    fn nn_copy_has_no_policy_and_rewires_the_broker() {
        let row = Row::load(&root().join("graphs/ablation/ablation_action_prior/nn-action-copy.yml")).unwrap();
        assert!(!row.trains());
        let g: Value = serde_yaml::from_str(&row.eval_graph_text().unwrap().0).unwrap();
        let nodes = g["nodes"].as_sequence().unwrap();
        let broker = nodes.iter().find(|n| n["id"] == "broker").unwrap();
        assert_eq!(broker["inputs"]["action_chunk"], Value::from("action-prior/action_chunk"));
        let ap = nodes.iter().find(|n| n["id"] == "action-prior").unwrap();
        assert_eq!(ap["env"]["VARIANT"], Value::from("nn-copy"));
        assert!(nodes.iter().all(|n| n["id"] != "flow-denoiser" && n["id"] != "vlm-prefix"));
    }

    #[test]
    fn bad_rows_are_refused_with_the_file_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let base = root().join("graphs/experiment/unimpa.yml");
        let write = |name: &str, body: &str| {
            let p = dir.path().join(name);
            std::fs::write(&p, format!("experiment:\n  extends: {}\n{body}", base.display())).unwrap();
            p
        };
        let reg = Registry::builtin();
        let errors = |p: &Path| -> String {
            check(p, &reg).iter().filter(|d| d.level == Level::Error).map(|d| d.to_string()).collect::<Vec<_>>().join("\n")
        };
        let p = write("a.yml", "  row: {table: t, name: n}\n  eval: {remove: [no-such-node]}\n");
        let e = errors(&p);
        assert!(e.contains("a.yml") && e.contains("eval.remove") && e.contains("no-such-node"), "{e}");
        let p = write("b.yml", "  row: {table: t, name: n}\n  train: {set: {stage2: {lambda_pixx: 1.0}}}\n");
        assert!(errors(&p).contains("lambda_pixx"), "{}", errors(&p));
        let p = write("c.yml", "  row: {table: t, name: n}\n  memory: {set: {objective: {pairing: false}}}\n");
        assert!(errors(&p).contains("pairing"), "{}", errors(&p));
        let p = write("d.yml", "  row: {table: t, name: n}\n  retrieval: sideways\n");
        assert!(errors(&p).contains("sideways"), "{}", errors(&p));
        let p = write("e.yml", "  row: {table: t, name: n, paper: [1, 2]}\n");
        assert!(errors(&p).contains("experiment.row.paper"), "{}", errors(&p));
        let p = write(
            "f.yml",
            "  row: {table: t, name: n}\n  eval: {env: {flow-denoiser: {WORLD: input}}, remove: [flow-denoiser]}\n",
        );
        assert!(errors(&p).contains("eval.env.flow-denoiser"), "{}", errors(&p));
        let p = write("g.yml", "  row: {table: t, name: n}\n  eval: {inputs: {broker: {state: nowhere/state}}}\n");
        assert!(errors(&p).contains("nowhere"), "{}", errors(&p));
    }

    #[test]
    fn every_shipped_row_resolves_and_full_rows_are_identical() {
        let rows: Vec<Row> = row_files(&root().join("graphs/ablation")).unwrap().iter().map(|f| Row::load(f).unwrap()).collect();
        assert_eq!(rows.len(), 24, "4 + 4 + 4 + 3 + 5 + 4 rows of the paper's six ablation tables");
        let tables: std::collections::BTreeSet<&str> = rows.iter().map(|r| r.table.as_str()).collect();
        assert_eq!(tables.len(), 6);
        let preset = rows[0].preset("small").unwrap();
        let fulls: Vec<&Row> = rows.iter().filter(|r| r.id == "full").collect();
        assert_eq!(fulls.len(), 6);
        for f in &fulls {
            assert_eq!(f.train_config(&preset).unwrap(), fulls[0].train_config(&preset).unwrap());
            assert_eq!(f.eval_graph_text().unwrap().0, fulls[0].eval_graph_text().unwrap().0);
            assert_eq!(f.paper, vec![99.6, 99.8, 98.8, 96.0, 98.6]);
        }
        // "(Ours)" comes last in each table.
        for w in rows.windows(2) {
            if w[0].table == w[1].table {
                assert_ne!(w[0].id, "full", "{} before {}", w[0].file.display(), w[1].file.display());
            }
        }
        // Every other row differs from the full model in its config, graph, memory, retrieval or prior.
        for r in rows.iter().filter(|r| r.id != "full" && r.missing.is_none()) {
            let same = r.trains()
                && r.train_config(&preset).unwrap() == fulls[0].train_config(&preset).unwrap()
                && r.eval_graph_text().unwrap().0 == fulls[0].eval_graph_text().unwrap().0
                && !r.changes_memory()
                && r.retrieval() == fulls[0].retrieval()
                && r.proposer();
            assert!(!same, "{} changes nothing", r.file.display());
        }
    }
}
