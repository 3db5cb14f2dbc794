//! `unimpa fuzz`: mutation fuzzing of every decoder that reads data from outside
//! the process (issue J item 3). Each target starts from valid inputs (the
//! shipped graphs and configs, a tiny dataset, bank and checkpoints written on
//! the spot), applies a few seeded byte- or token-level mutations per case and
//! runs the real decoder under `catch_unwind`. A decoder may accept or reject
//! an input; it may never panic. Case `i` of a run with seed `s` is a pure
//! function of `(s, target, i)`, so `--start i --cases 1` replays one case, and
//! each panicking input is written to `--crashes DIR` for a regression test.

use crate::graph::Registry;
use anyhow::Context;
use arrow::array::{ArrayRef, BooleanArray, Float32Array, Int64Array, StringArray, UInt16Array, UInt8Array};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use unimpa_model::Rng;
use unimpa_msg::{Bindings, DType, Dim, MetadataParameters, Parameter, PortSpec};

/// The targets, in the order `unimpa fuzz` runs them.
pub const TARGETS: [&str; 9] =
    ["message", "schema", "graph", "experiment", "train-config", "lerobot", "bank", "policy-checkpoint", "vjepa-checkpoint"];

/// What one case did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Accepted,
    Rejected,
}

/// The result of running one target.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Report {
    pub target: String,
    pub cases: u64,
    pub accepted: u64,
    pub rejected: u64,
    pub panics: u64,
    /// Cases in which a dependency panicked and our decoder caught it and
    /// returned an error (counted in `rejected` too): the panic is not ours to
    /// fix, the catch is what keeps the node alive.
    pub caught: u64,
    pub seconds: f64,
    /// (case, panic message) of the first few panics.
    pub first_panics: Vec<(u64, String)>,
}

/// One case: draws its input from the rng, keeps a copy of it (and, for a
/// directory target, the name of the file it mutated) for the crash report.
type Case = Box<dyn FnMut(&mut Rng, &mut Vec<u8>, &mut String) -> anyhow::Result<Outcome>>;

/// Byte-level mutations: bit flips, interesting bytes, insertions, deletions,
/// duplicated ranges and truncation; `focus` keeps most edits inside the first
/// `focus` bytes (a safetensors or bank header).
pub fn mutate(rng: &mut Rng, input: &[u8], focus: Option<usize>) -> Vec<u8> {
    let mut v = input.to_vec();
    let n_ops = 1 + (rng.next_u64() % 4) as usize + if rng.next_u64() % 8 == 0 { 4 } else { 0 };
    for _ in 0..n_ops {
        let len = v.len();
        let limit = match focus {
            Some(f) if rng.next_u64() % 5 != 0 => f.min(len).max(1),
            _ => len.max(1),
        };
        let pos = (rng.next_u64() % limit as u64) as usize;
        match rng.next_u64() % 8 {
            0 if len > 0 => v[pos.min(len - 1)] ^= 1 << (rng.next_u64() % 8),
            1 if len > 0 => v[pos.min(len - 1)] = [0u8, 0xff, 0x7f, 0x80, b'0', b'9', b'-', b'"'][(rng.next_u64() % 8) as usize],
            2 => {
                let k = 1 + (rng.next_u64() % 8) as usize;
                let bytes: Vec<u8> = (0..k).map(|_| rng.next_u64() as u8).collect();
                let at = pos.min(len);
                v.splice(at..at, bytes);
            }
            3 if len > 0 => {
                let at = pos.min(len - 1);
                let k = (1 + (rng.next_u64() % 16) as usize).min(len - at);
                v.drain(at..at + k);
            }
            4 if len > 0 => {
                let at = pos.min(len - 1);
                let k = (1 + (rng.next_u64() % 32) as usize).min(len - at);
                let chunk = v[at..at + k].to_vec();
                let to = (rng.next_u64() % (len as u64 + 1)) as usize;
                v.splice(to..to, chunk);
            }
            5 => v.truncate(pos),
            6 if len >= 4 => {
                // A little-endian integer field overwritten with an extreme value.
                let at = pos.min(len - 4);
                let x: u32 = [0, 1, u32::MAX, 0x7fff_ffff, 0x8000_0000, 255, 65536][(rng.next_u64() % 7) as usize];
                v[at..at + 4].copy_from_slice(&x.to_le_bytes());
            }
            _ if len > 0 => v[pos.min(len - 1)] = rng.next_u64() as u8,
            _ => v.push(rng.next_u64() as u8),
        }
    }
    v
}

/// Token-level mutations of YAML / JSON text: a token replaced by a value of
/// another type, an extreme number, a structural character, or a line dropped
/// or repeated, then (sometimes) a byte-level mutation on top.
pub fn mutate_text(rng: &mut Rng, text: &str) -> Vec<u8> {
    const TOKENS: [&str; 22] = [
        "-1",
        "0",
        "1e308",
        "-1e308",
        "nan",
        ".nan",
        ".inf",
        "18446744073709551616",
        "9223372036854775807",
        "[]",
        "{}",
        "null",
        "~",
        "true",
        "\"\"",
        "[",
        "{",
        ":",
        "- ",
        "&a",
        "*a",
        "!!binary AAAA",
    ];
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let n_ops = 1 + (rng.next_u64() % 3) as usize;
    for _ in 0..n_ops {
        if lines.is_empty() {
            lines.push(String::new());
        }
        let li = (rng.next_u64() % lines.len() as u64) as usize;
        match rng.next_u64() % 6 {
            0 => {
                lines.remove(li);
            }
            1 => {
                let l = lines[li].clone();
                lines.insert(li, l);
            }
            2 | 3 => {
                // Replace the value after a key (or a list item) with a token.
                let t = TOKENS[(rng.next_u64() % TOKENS.len() as u64) as usize];
                let l = &lines[li];
                lines[li] = match l.find(": ").or_else(|| l.find("- ")) {
                    Some(i) => format!("{}{t}", &l[..i + 2]),
                    None => format!("{l}{t}"),
                };
            }
            4 => {
                // Change the indentation of a line.
                let l = lines[li].trim_start().to_string();
                let indent = (rng.next_u64() % 7) as usize;
                lines[li] = format!("{}{l}", " ".repeat(indent));
            }
            _ => {
                // Rename a key.
                let l = &lines[li];
                if let Some(i) = l.find(':') {
                    lines[li] = format!("{}x{}", &l[..i], &l[i..]);
                }
            }
        }
    }
    let out = lines.join("\n").into_bytes();
    if rng.next_u64() % 4 == 0 {
        mutate(rng, &out, None)
    } else {
        out
    }
}

fn pick<'a, T>(rng: &mut Rng, v: &'a [T]) -> &'a T {
    &v[(rng.next_u64() % v.len() as u64) as usize]
}

fn outcome<T, E>(r: Result<T, E>) -> Outcome {
    if r.is_ok() {
        Outcome::Accepted
    } else {
        Outcome::Rejected
    }
}

fn files_with(dir: &Path, ext: &str) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let p = e?.path();
        if p.is_dir() {
            out.extend(files_with(&p, ext)?);
        } else if p.extension().is_some_and(|x| x == ext) {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

/// Structured messages: arrow arrays of every type the nodes receive, metadata
/// with the keys the decoders read (valid, wrong-typed and extreme values) and
/// port specs of every dtype and rank.
fn message_case() -> Case {
    Box::new(|rng, input, _| {
        let r = |rng: &mut Rng, n: u64| (rng.next_u64() % n) as usize;
        let len = r(rng, 64);
        let f = |rng: &mut Rng| match rng.next_u64() % 6 {
            0 => f32::NAN,
            1 => f32::INFINITY,
            2 => f32::from_bits(rng.next_u64() as u32),
            _ => (rng.uniform() * 4.0 - 2.0) as f32,
        };
        let array: ArrayRef = match rng.next_u64() % 7 {
            0 => Arc::new(Float32Array::from((0..len).map(|_| f(rng)).collect::<Vec<_>>())),
            1 => Arc::new(UInt8Array::from((0..len * 4).map(|_| rng.next_u64() as u8).collect::<Vec<_>>())),
            2 => Arc::new(Int64Array::from((0..len / 4).map(|_| rng.next_u64() as i64).collect::<Vec<_>>())),
            3 => Arc::new(UInt16Array::from((0..len / 2).map(|_| rng.next_u64() as u16).collect::<Vec<_>>())),
            4 => Arc::new(BooleanArray::from((0..len / 4).map(|_| rng.next_u64() % 2 == 0).collect::<Vec<_>>())),
            5 => Arc::new(StringArray::from((0..len / 16).map(|i| format!("s{i}")).collect::<Vec<_>>())),
            _ => Arc::new(Float32Array::from((0..len).map(|i| (i % 3 != 0).then(|| f(rng))).collect::<Vec<_>>())),
        };
        let int = |rng: &mut Rng| -> i64 {
            match rng.next_u64() % 5 {
                0 => rng.next_u64() as i64,
                1 => -(r(rng, 3) as i64),
                2 => i64::MAX,
                _ => r(rng, 70) as i64,
            }
        };
        let param = |rng: &mut Rng| -> Parameter {
            match rng.next_u64() % 6 {
                0 => Parameter::Bool(rng.next_u64() % 2 == 0),
                1 => Parameter::Integer(int(rng)),
                2 => Parameter::String(
                    pick(rng, &["float32", "uint8", "bfloat16", "float16", "rgb8", "bgr8", "png", "jpeg", "[2, 3]", "", "x"])
                        .to_string(),
                ),
                3 => Parameter::ListInt((0..r(rng, 5)).map(|_| int(rng)).collect()),
                4 => Parameter::Float(f(rng) as f64),
                _ => Parameter::ListString((0..r(rng, 4)).map(|_| pick(rng, &["float32", "uint8", "x"]).to_string()).collect()),
            }
        };
        const KEYS: [&str; 11] = [
            "dtype",
            "shape",
            "encoding",
            "width",
            "height",
            "bundle_names",
            "bundle_dtypes",
            "bundle_ranks",
            "bundle_dims",
            "bundle_offsets",
            "name",
        ];
        if rng.next_u64() % 3 == 0 {
            // A well-formed float32 tensor or rgb8 image with at most one thing wrong.
            let (h, w) = (1 + r(rng, 4), 1 + r(rng, 4));
            let image = rng.next_u64() % 2 == 0;
            let (array, spec, mut params): (ArrayRef, PortSpec, MetadataParameters) = if image {
                let a = Arc::new(UInt8Array::from((0..h * w * 3).map(|_| rng.next_u64() as u8).collect::<Vec<_>>()));
                let p = [
                    ("encoding".to_string(), Parameter::String("rgb8".into())),
                    ("width".to_string(), Parameter::Integer(w as i64)),
                    ("height".to_string(), Parameter::Integer(h as i64)),
                ];
                (a, PortSpec::image(Dim::Fixed(h), Dim::Sym("K".into())), p.into_iter().collect())
            } else {
                let a = Arc::new(Float32Array::from((0..h * w).map(|_| (rng.uniform() * 2.0 - 1.0) as f32).collect::<Vec<_>>()));
                let p = [
                    ("dtype".to_string(), Parameter::String("float32".into())),
                    ("shape".to_string(), Parameter::ListInt(vec![h as i64, w as i64])),
                ];
                (a, PortSpec::tensor(DType::Float32, &[Dim::Fixed(h), Dim::Sym("K".into())]), p.into_iter().collect())
            };
            if rng.next_u64() % 2 == 0 {
                let k = pick(rng, &KEYS).to_string();
                params.insert(k, param(rng));
            }
            let bindings: Bindings = [("K".to_string(), if rng.next_u64() % 4 == 0 { 1 + r(rng, 4) } else { w })].into();
            *input = format!("array {:?}\nparams {params:?}\nspec {spec:?}", array.to_data()).into_bytes();
            return Ok(outcome(unimpa_msg::node::decode_for(&spec, "x", array, &params, &bindings)));
        }
        let mut params = MetadataParameters::new();
        for _ in 0..r(rng, 8) {
            let k = pick(rng, &KEYS).to_string();
            params.insert(k, param(rng));
        }
        let dims: Vec<Dim> = (0..r(rng, 4))
            .map(|_| match rng.next_u64() % 3 {
                0 => Dim::Sym("K".into()),
                _ => Dim::Fixed(r(rng, 6)),
            })
            .collect();
        let mut spec = PortSpec::tensor(*pick(rng, &DType::ALL), &dims);
        if rng.next_u64() % 4 == 0 {
            spec.encoding = Some("rgb8".into());
        }
        spec.allow_nonfinite = rng.next_u64() % 4 == 0;
        let bindings: Bindings = [("K".to_string(), 1 + r(rng, 4))].into();
        *input = format!("array {:?}\nparams {params:?}\nspec {spec:?}", array.to_data()).into_bytes();
        Ok(outcome(unimpa_msg::node::decode_for(&spec, "x", array, &params, &bindings)))
    })
}

fn text_case(seeds: Vec<String>, mut f: impl FnMut(&str) -> Outcome + 'static) -> Case {
    Box::new(move |rng, input, _| {
        let seed: &String = pick(rng, &seeds);
        *input = mutate_text(rng, seed);
        Ok(match std::str::from_utf8(input) {
            Ok(t) => f(t),
            Err(_) => Outcome::Rejected,
        })
    })
}

/// Copies `src` into a scratch directory the target owns.
fn scratch(root: &Path, name: &str) -> anyhow::Result<PathBuf> {
    let d = root.join(name);
    if d.exists() {
        std::fs::remove_dir_all(&d)?;
    }
    std::fs::create_dir_all(&d)?;
    Ok(d)
}

/// A directory of valid files: each case mutates one of them in place, runs
/// `f` on the directory and restores the file.
fn dir_case(
    dir: PathBuf,
    files: Vec<(PathBuf, Option<usize>)>,
    mut f: impl FnMut(&Path) -> Outcome + 'static,
) -> anyhow::Result<Case> {
    let originals: Vec<(PathBuf, Vec<u8>, Option<usize>, bool)> = files
        .into_iter()
        .map(|(p, focus)| {
            let bytes = std::fs::read(&p).with_context(|| p.display().to_string())?;
            let text = matches!(p.extension().and_then(|e| e.to_str()), Some("json" | "jsonl" | "yml" | "yaml"));
            // A safetensors header: its 8-byte length plus the JSON it announces.
            let focus = focus.or_else(|| {
                (p.extension().is_some_and(|e| e == "safetensors") && bytes.len() >= 8)
                    .then(|| 8 + u64::from_le_bytes(bytes[..8].try_into().unwrap_or([0; 8])) as usize)
            });
            Ok((p, bytes, focus, text))
        })
        .collect::<anyhow::Result<_>>()?;
    Ok(Box::new(move |rng, input, label| {
        let (path, bytes, focus, text) = pick(rng, &originals);
        *label = path.strip_prefix(&dir).unwrap_or(path).display().to_string().replace('/', "__");
        *input = match (text, std::str::from_utf8(bytes)) {
            (true, Ok(t)) if rng.next_u64() % 2 == 0 => mutate_text(rng, t),
            _ => mutate(rng, bytes, *focus),
        };
        // Restored on the way out even when `f` panics, so one panic does not leave a
        // corrupt file behind for the cases after it.
        struct Restore<'a>(&'a Path, &'a [u8]);
        impl Drop for Restore<'_> {
            fn drop(&mut self) {
                let _ = std::fs::write(self.0, self.1);
            }
        }
        std::fs::write(path, &*input)?;
        let _restore = Restore(path, bytes);
        Ok(f(&dir))
    }))
}

fn build(target: &str, repo: &Path, work: &Path) -> anyhow::Result<Case> {
    let read = |p: &Path| std::fs::read_to_string(p).with_context(|| p.display().to_string());
    Ok(match target {
        "message" => message_case(),
        "schema" => {
            let seeds: Vec<String> = crate::operators::schemas().iter().map(|s| s.to_yaml()).collect();
            text_case(seeds, |t| {
                outcome(
                    unimpa_msg::NodeSchema::from_yaml(t)
                        .map_err(|e| e.to_string())
                        .and_then(|s| s.validate().map_err(|e| e.to_string())),
                )
            })
        }
        "graph" => {
            let dir = repo.join("graphs");
            let mut seeds = Vec::new();
            for f in files_with(&dir, "yml")? {
                let t = read(&f)?;
                if !crate::experiment::is_experiment(&t) {
                    seeds.push(t);
                }
            }
            let reg = Registry::builtin();
            let deploy = dir.join("deploy");
            let file = deploy.join("fuzz.yml");
            text_case(seeds, move |t| {
                let diags = crate::graph::check_text(t, &file, &deploy, &reg);
                if diags.iter().any(|d| matches!(d.level, crate::graph::Level::Error)) {
                    Outcome::Rejected
                } else {
                    Outcome::Accepted
                }
            })
        }
        "experiment" => {
            // Rows with their `extends` and relative paths made absolute, so the
            // mutated copy in the scratch directory resolves the real files.
            let graphs = repo.join("graphs");
            let mut seeds = Vec::new();
            for f in files_with(&graphs, "yml")? {
                let t = read(&f)?;
                if crate::experiment::is_experiment(&t) {
                    let dir = f.parent().context("parent")?;
                    let abs = t
                        .lines()
                        .map(|l| match l.find(": ../") {
                            Some(i) => format!("{}: {}", &l[..i], dir.join(l[i + 2..].trim()).display()),
                            None => l.to_string(),
                        })
                        .collect::<Vec<_>>()
                        .join("\n");
                    seeds.push(abs);
                }
            }
            let d = scratch(work, "experiment")?;
            let reg = Registry::builtin();
            let file = d.join("row.yml");
            text_case(seeds, move |t| {
                if std::fs::write(&file, t).is_err() {
                    return Outcome::Rejected;
                }
                let diags = crate::experiment::check(&file, &reg);
                if diags.iter().any(|d| matches!(d.level, crate::graph::Level::Error)) {
                    Outcome::Rejected
                } else {
                    Outcome::Accepted
                }
            })
        }
        "train-config" => {
            let mut seeds = Vec::new();
            for f in files_with(&repo.join("configs/train"), "yml")? {
                seeds.push(read(&f)?);
            }
            let d = scratch(work, "train-config")?;
            let file = d.join("config.yml");
            text_case(seeds, move |t| {
                // Every parser a config file meets: the policy trainer's, stage 1's and V-JEPA pretraining's.
                let a = unimpa_model::run::TrainConfig::from_yaml_str(t, "fuzz").and_then(|c| c.validate().map(|_| c));
                let b = memory_trainer::Stage1Config::from_yaml(t, "fuzz");
                let c = std::fs::write(&file, t)
                    .map_err(anyhow::Error::from)
                    .and_then(|_| vjepa_pretrainer::PretrainConfig::load(&file));
                if a.is_ok() || b.is_ok() || c.is_ok() {
                    Outcome::Accepted
                } else {
                    Outcome::Rejected
                }
            })
        }
        "lerobot" => {
            let d = scratch(work, "lerobot")?;
            unimpa_datasets::synthetic::moving_square(&d, 2, 3, 8)?;
            let files: Vec<(PathBuf, Option<usize>)> = ["parquet", "json", "jsonl"]
                .iter()
                .map(|e| files_with(&d, e))
                .collect::<anyhow::Result<Vec<_>>>()?
                .into_iter()
                .flatten()
                .map(|p| (p, None))
                .collect();
            dir_case(d, files, |root| {
                outcome(unimpa_datasets::reader::LeRobotDataset::open(root).and_then(|ds| {
                    // Touch what a loader touches: every row of every feature, every image.
                    for name in ["observation.state", "action"] {
                        for i in 0..ds.num_frames() {
                            let _ = ds.row(name, i);
                        }
                    }
                    for v in ds.image_features().into_iter().map(str::to_string).collect::<Vec<_>>() {
                        for i in 0..ds.num_frames() {
                            ds.image(&v, i)?;
                        }
                    }
                    for i in 0..ds.num_frames() {
                        let _ = ds.task_of(i);
                    }
                    Ok(())
                }))
            })?
        }
        "bank" => {
            use unimpa_model::bank::{Bank, BankLayout, Direction, Entry};
            let d = scratch(work, "bank")?;
            let layout = BankLayout { views: 2, d_m: 8, visual_tokens: 4, history: 3, chunk: 2, action_dim: 4 };
            let p = d.join("bank.umb");
            let mut b = Bank::create(&p, layout.clone(), "enc-1", &["main".into(), "wrist".into()])?;
            for e in 0..2u64 {
                let entries = (0..3u32)
                    .map(|t| {
                        let mut r = Rng::derive(7, e, t as u64);
                        Entry {
                            episode: e,
                            t,
                            keys_v: r.normals(layout.views * layout.d_m),
                            values_v: r.normals(layout.views * layout.value_v_len()),
                            key_a: r.normals(layout.d_m),
                            value_a: r.normals(layout.value_a_len()),
                            chunk: r.normals(layout.chunk_len()),
                        }
                    })
                    .collect();
                b.append(entries)?;
            }
            drop(b);
            let header = 256;
            dir_case(d, vec![(p.clone(), Some(header))], move |_| {
                outcome(Bank::open(&p).and_then(|b| {
                    let q = vec![0.5f32; b.header.layout.d_m];
                    for dir in [Direction::Action, Direction::Visual(0), Direction::Visual(1)] {
                        let mode = unimpa_model::retrieval::Mode::CoarseToFine {
                            tau: 0.1,
                            window: unimpa_model::retrieval::Window::Causal(4),
                        };
                        let w = b.retrieve(dir, &q, mode)?;
                        let _ = b.pool(dir, &w);
                    }
                    Ok(())
                }))
            })?
        }
        "policy-checkpoint" => {
            let d = scratch(work, "policy")?;
            let cfg = unimpa_model::run::tiny_train_config();
            let stats = unimpa_model::run::unit_stats_json(&[("observation.state", 4), ("action", 4)]);
            unimpa_model::run::init_run(&d, &cfg, 3, &stats)?;
            let files =
                vec![(d.join("checkpoint/model.safetensors"), None), (d.join("config.yml"), None), (d.join("stats.json"), None)];
            dir_case(d, files, |dir| {
                let dev = candle_core::Device::Cpu;
                let a = unimpa_model::run::load_run(dir, &dev);
                let b = unimpa_datasets::reader::read_stats_json(&dir.join("stats.json"));
                if a.is_ok() && b.is_ok() {
                    Outcome::Accepted
                } else {
                    Outcome::Rejected
                }
            })?
        }
        "vjepa-checkpoint" => {
            let d = scratch(work, "vjepa")?;
            let src = repo.join("tests/fixtures/vjepa2/tiny_a_seed1");
            for f in ["config.json", "model.safetensors"] {
                std::fs::copy(src.join(f), d.join(f)).with_context(|| src.join(f).display().to_string())?;
            }
            let files = vec![(d.join("model.safetensors"), None), (d.join("config.json"), None)];
            dir_case(d, files, |dir| outcome(unimpa_model::vjepa_ckpt::load(dir, None, &candle_core::Device::Cpu)))?
        }
        other => anyhow::bail!("unknown fuzz target '{other}': expected one of {}", TARGETS.join(", ")),
    })
}

static PANIC_MESSAGE: Mutex<Option<String>> = Mutex::new(None);

/// Runs `cases` cases of `target` (case numbers `start..start + cases`), with
/// `repo` the checkout (graphs, configs and fixtures are read from it) and
/// `work` a scratch directory. Panicking inputs go to `crashes` when given.
pub fn run_target(
    target: &str,
    cases: u64,
    seed: u64,
    start: u64,
    repo: &Path,
    work: &Path,
    crashes: Option<&Path>,
) -> anyhow::Result<Report> {
    let mut case = build(target, repo, work).with_context(|| format!("fuzz target '{target}': preparing its inputs"))?;
    let tag = target.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3));
    let prev = std::panic::take_hook();
    std::panic::set_hook(Box::new(|info| {
        let loc = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        let msg = info
            .payload()
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| info.payload().downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "panic".into());
        if let Ok(mut m) = PANIC_MESSAGE.lock() {
            *m = Some(format!("{msg}{loc}"));
        }
    }));
    let t0 = Instant::now();
    let mut rep = Report {
        target: target.into(),
        cases,
        accepted: 0,
        rejected: 0,
        panics: 0,
        caught: 0,
        seconds: 0.0,
        first_panics: Vec::new(),
    };
    let mut input = Vec::new();
    let mut label = String::new();
    let progress_every = (cases / 10).max(1);
    for i in start..start + cases {
        let mut rng = Rng::derive(seed, tag, i);
        label.clear();
        let result = catch_unwind(AssertUnwindSafe(|| case(&mut rng, &mut input, &mut label)));
        if result.is_ok() && PANIC_MESSAGE.lock().ok().and_then(|mut m| m.take()).is_some() {
            rep.caught += 1;
        }
        match result {
            Ok(Ok(Outcome::Accepted)) => rep.accepted += 1,
            Ok(Ok(Outcome::Rejected)) => rep.rejected += 1,
            Ok(Err(e)) => {
                std::panic::set_hook(prev);
                return Err(e.context(format!("fuzz target '{target}', case {i}: the harness itself failed")));
            }
            Err(_) => {
                rep.panics += 1;
                let msg = PANIC_MESSAGE.lock().ok().and_then(|mut m| m.take()).unwrap_or_default();
                tracing::error!(target, case = i, %msg, "panic");
                if rep.first_panics.len() < 10 {
                    rep.first_panics.push((i, msg));
                }
                if let Some(dir) = crashes {
                    std::fs::create_dir_all(dir)?;
                    let name = if label.is_empty() {
                        format!("{target}-{seed}-{i}.bin")
                    } else {
                        format!("{target}-{seed}-{i}-{label}")
                    };
                    std::fs::write(dir.join(name), &input)?;
                }
            }
        }
        if (i - start + 1) % progress_every == 0 {
            tracing::info!(
                target,
                done = i - start + 1,
                of = cases,
                panics = rep.panics,
                secs = t0.elapsed().as_secs_f64(),
                "fuzzing"
            );
        }
    }
    let _ = std::panic::take_hook();
    std::panic::set_hook(prev);
    rep.seconds = t0.elapsed().as_secs_f64();
    Ok(rep)
}

/// A markdown table of reports.
pub fn table(reports: &[Report]) -> String {
    let mut s = String::from(
        "| target | cases | accepted | rejected | panics | caught | seconds | cases/s |\n|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in reports {
        s += &format!(
            "| {} | {} | {} | {} | {} | {} | {:.1} | {:.0} |\n",
            r.target,
            r.cases,
            r.accepted,
            r.rejected,
            r.panics,
            r.caught,
            r.seconds,
            r.cases as f64 / r.seconds.max(1e-9)
        );
    }
    s
}
