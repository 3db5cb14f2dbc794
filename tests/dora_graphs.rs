//! End-to-end tests through a real `dora run` with the Meta-World sim:
//! demonstrations are recorded frame-exactly even when malformed messages are
//! injected on the way, and the dataset is readable by the Rust reader and by
//! pyarrow/pandas in LeRobot's layout.
//!
//! Needs the dora CLI and the Python nodes' packages (`bash scripts/setup.sh`,
//! then `. .venv/bin/activate`).

use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use unimpa::graph::derive_graph;
use unimpa_datasets::LeRobotDataset;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn bin_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_unimpa")).parent().unwrap().to_path_buf()
}

fn require_dora() {
    let found = std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()).any(|d| d.join("dora").is_file());
    assert!(found, "the dora CLI is not on PATH: run `bash scripts/setup.sh` and `. .venv/bin/activate` first");
}

/// Starts `dora run [args] <graph>` in `work` on the graph with paths made absolute and env
/// overridden; its log goes to `work/dora.log`.
fn spawn_dora(graph: &Path, work: &Path, overrides: &[(&str, String)], args: &[&str]) -> std::process::Child {
    require_dora();
    let text = std::fs::read_to_string(graph).unwrap();
    let ov: Vec<(String, String)> = overrides.iter().map(|(k, v)| (k.to_string(), v.clone())).collect();
    let derived = derive_graph(&text, graph.parent().unwrap(), &[bin_dir()], &ov).unwrap();
    let g = work.join("graph.yml");
    std::fs::write(&g, derived).unwrap();
    let log = std::fs::File::create(work.join("dora.log")).unwrap();
    Command::new("dora")
        .arg("run")
        .args(args)
        .arg(&g)
        .current_dir(work)
        .stdin(Stdio::null())
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .unwrap()
}

/// Runs a graph (paths made absolute, env overridden) in `work`, with a time limit.
fn dora_run(graph: &Path, work: &Path, overrides: &[(&str, String)], limit: Duration) {
    let mut child = spawn_dora(graph, work, overrides, &[]);
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > limit {
            let _ = child.kill();
            panic!("dora run exceeded {limit:?}; log:\n{}", std::fs::read_to_string(work.join("dora.log")).unwrap_or_default());
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let log = std::fs::read_to_string(work.join("dora.log")).unwrap_or_default();
    assert!(status.success(), "dora run failed: {status}\n{}", &log[log.len().saturating_sub(4000)..]);
}

/// The reject log (`UNIMPA_REJECT_LOG`) as text and its error messages.
fn read_rejects(path: &Path) -> (String, Vec<String>) {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let errors = text
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["error"].as_str().unwrap().to_string())
        .collect();
    (text, errors)
}

#[derive(Default, Debug)]
struct Sent {
    state: Option<Vec<f32>>,
    action: Option<Vec<f32>>,
    corner4: Option<String>,
    gripper: Option<String>,
}

fn read_dump(path: &Path) -> BTreeMap<(i64, i64), Sent> {
    let mut out: BTreeMap<(i64, i64), Sent> = BTreeMap::new();
    for line in std::fs::read_to_string(path).unwrap().lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let key = (v["episode"].as_i64().unwrap(), v["step"].as_i64().unwrap());
        let floats = || v["values"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect::<Vec<f32>>();
        let e = out.entry(key).or_default();
        match v["port"].as_str().unwrap() {
            "state" => e.state = Some(floats()),
            "action" => e.action = Some(floats()),
            "image_corner4" => e.corner4 = v["sha256"].as_str().map(str::to_string),
            "image_gripper" => e.gripper = v["sha256"].as_str().map(str::to_string),
            other => panic!("unexpected port {other}"),
        }
    }
    out
}

fn sha(b: &[u8]) -> String {
    Sha256::digest(b).iter().map(|x| format!("{x:02x}")).collect()
}

#[test]
fn recorded_dataset_is_frame_exact_despite_injected_faults() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    dora_run(
        &root().join("tests/graphs/record-with-faults.yml"),
        w,
        &[
            ("OUT", w.join("dataset").display().to_string()),
            ("DUMP", w.join("frames.jsonl").display().to_string()),
            ("UNIMPA_REJECT_LOG", w.join("rejects.jsonl").display().to_string()),
        ],
        Duration::from_secs(180),
    );

    // Every malformed action was dropped with its own error, 4 per episode.
    let (rejects, errors) = read_rejects(&w.join("rejects.jsonl"));
    assert_eq!(errors.len(), 8, "{rejects}");
    for expected in [
        "port 'action': expected f32 [4], got f32 [7]",
        "port 'action': non-finite value NaN at flat index 0",
        "port 'action': expected f32 [4], got i64 [4]",
        "port 'action': expected f32 [4], got f32 [5]",
    ] {
        assert_eq!(errors.iter().filter(|e| *e == expected).count(), 2, "{expected}\n{rejects}");
    }

    // The dataset holds exactly what the sim and expert sent.
    let ds = LeRobotDataset::open(&w.join("dataset")).unwrap();
    let sent = read_dump(&w.join("frames.jsonl"));
    assert_eq!(ds.episodes.len(), 2);
    let mut checked = 0;
    for (ei, ep) in ds.episodes.iter().enumerate() {
        assert!(ep.length > 3, "episode {ei} too short to contain the faults");
        for g in ep.from..ep.to {
            let t = (g - ep.from) as i64;
            let s = &sent[&(ei as i64, t)];
            assert_eq!(ds.row("observation.state", g).unwrap(), s.state.as_deref().unwrap(), "state e{ei} t{t}");
            assert_eq!(ds.row("action", g).unwrap(), s.action.as_deref().unwrap(), "action e{ei} t{t}");
            let (w, h, px) = ds.image("observation.images.corner4", g).unwrap();
            assert_eq!((w, h), (64, 64));
            assert_eq!(&sha(&px), s.corner4.as_ref().unwrap(), "corner4 e{ei} t{t}");
            let (_, _, px) = ds.image("observation.images.gripper", g).unwrap();
            assert_eq!(&sha(&px), s.gripper.as_ref().unwrap(), "gripper e{ei} t{t}");
            checked += 1;
        }
        // No action was taken after the episode's last frame.
        assert!(sent.get(&(ei as i64, ep.length as i64)).is_none_or(|s| s.action.is_none()));
    }
    assert_eq!(checked, ds.num_frames());

    // Readable the way LeRobot reads it (pyarrow + pandas).
    let py = Command::new("python")
        .arg(root().join("tests/python/check_lerobot_layout.py"))
        .arg(w.join("dataset"))
        .args(["--expect-episodes", "2"])
        .output()
        .unwrap();
    assert!(py.status.success(), "{}\n{}", String::from_utf8_lossy(&py.stdout), String::from_utf8_lossy(&py.stderr));

    // `unimpa data info --json` agrees.
    let info =
        Command::new(env!("CARGO_BIN_EXE_unimpa")).args(["data", "info", "--json"]).arg(w.join("dataset")).output().unwrap();
    assert!(info.status.success());
    let v: serde_json::Value = serde_json::from_slice(&info.stdout).unwrap();
    assert_eq!(v["episodes"], 2);
    assert_eq!(v["frames"].as_u64().unwrap() as usize, ds.num_frames());
}

#[test]
fn data_generate_command_records_and_refuses_to_overwrite() {
    require_dora();
    let work = tempfile::tempdir().unwrap();
    let out = work.path().join("demo");
    let run = || {
        Command::new(env!("CARGO_BIN_EXE_unimpa"))
            .args([
                "data",
                "generate",
                "--tasks",
                "reach",
                "--episodes-per-task",
                "1",
                "--image-size",
                "32",
                "--max-steps",
                "100",
                "--out",
            ])
            .arg(&out)
            .output()
            .unwrap()
    };
    let first = run();
    let stdout = String::from_utf8_lossy(&first.stdout);
    assert!(first.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&first.stderr));
    assert!(stdout.contains("1 episodes run, 1 kept, 0 dropped"), "{stdout}");
    let ds = LeRobotDataset::open(&out).unwrap();
    assert_eq!(ds.episodes.len(), 1);
    assert_eq!(ds.info.feature("observation.images.corner4").unwrap().shape, vec![32, 32, 3]);
    assert_eq!(ds.tasks, vec!["move the gripper to the goal position".to_string()]);
    let second = run();
    assert!(!second.status.success());
    assert!(String::from_utf8_lossy(&second.stderr).contains("a dataset already exists there"));

    // Domain randomisation of the background: the same episode (same states and actions,
    // the expert reads the state) over a recoloured table and floor.
    let dr = work.path().join("dr");
    let gen_dr = |kinds: &str, out: &Path| {
        Command::new(env!("CARGO_BIN_EXE_unimpa"))
            .args(["data", "generate", "--tasks", "reach", "--episodes-per-task", "1", "--image-size", "32"])
            .args(["--max-steps", "100", "--randomize", kinds, "--out"])
            .arg(out)
            .env("RUST_BACKTRACE", "0")
            .output()
            .unwrap()
    };
    let o = gen_dr("background", &dr);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let dd = LeRobotDataset::open(&dr).unwrap();
    assert_eq!(dd.num_frames(), ds.num_frames());
    for f in ["observation.state", "action"] {
        assert_eq!(dd.column(f).unwrap(), ds.column(f).unwrap(), "{f} changed under background randomisation");
    }
    let (clean, tinted) =
        (ds.image("observation.images.corner4", 0).unwrap(), dd.image("observation.images.corner4", 0).unwrap());
    let changed = clean.2.iter().zip(&tinted.2).filter(|(a, b)| a.abs_diff(**b) > 8).count();
    assert!(changed * 4 > clean.2.len(), "only {changed} of {} bytes of the first frame changed", clean.2.len());
    let o = gen_dr("language", &work.path().join("lang"));
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("--randomize language: refused"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

/// Parallel generation: two workers, each recording every other episode, merged in
/// episode order, give the dataset one worker records, file for file and byte for byte.
#[test]
fn data_generate_with_two_workers_writes_the_one_worker_dataset() {
    require_dora();
    let work = tempfile::tempdir().unwrap();
    let gen = |out: &Path, workers: &str| {
        let o = Command::new(env!("CARGO_BIN_EXE_unimpa"))
            .args(["data", "generate", "--tasks", "reach,button-press-topdown", "--episodes-per-task", "2"])
            .args(["--image-size", "32", "--max-steps", "100", "--workers", workers, "--out"])
            .arg(out)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&o.stdout).to_string();
        assert!(o.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&o.stderr));
        stdout
    };
    let (one, two) = (work.path().join("one"), work.path().join("two"));
    gen(&one, "1");
    let stdout = gen(&two, "2");
    assert!(
        stdout.contains("4 episodes run") && stdout.contains("2 worker(s)") && stdout.contains("merged 2 shards"),
        "{stdout}"
    );
    assert!(stdout.contains("expert success at generation"), "{stdout}");
    assert!(!work.path().join("two.shards").exists(), "the shards are removed after the merge");
    fn files(root: &Path) -> Vec<PathBuf> {
        let mut out = Vec::new();
        for e in std::fs::read_dir(root).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                out.extend(files(&p));
            } else {
                out.push(p);
            }
        }
        out.sort();
        out
    }
    let (fa, fb) = (files(&one), files(&two));
    let rel = |v: &[PathBuf], r: &Path| v.iter().map(|p| p.strip_prefix(r).unwrap().to_path_buf()).collect::<Vec<_>>();
    assert_eq!(rel(&fa, &one), rel(&fb, &two));
    for (a, b) in fa.iter().zip(&fb) {
        assert!(std::fs::read(a).unwrap() == std::fs::read(b).unwrap(), "{} differs from {}", b.display(), a.display());
    }
    assert_eq!(LeRobotDataset::open(&two).unwrap().episodes.len(), 4);
}

#[test]
fn dora_validate_strict_types_accepts_every_shipped_graph() {
    require_dora();
    let mut files: Vec<PathBuf> = ["graphs/data", "graphs/deploy", "graphs/train"]
        .iter()
        .filter(|d| root().join(d).is_dir())
        .flat_map(|d| std::fs::read_dir(root().join(d)).unwrap().map(|e| e.unwrap().path()))
        .collect();
    files.push(root().join("tests/graphs/record-with-faults.yml"));
    for f in files.iter().filter(|p| p.extension().is_some_and(|x| x == "yml")) {
        let out = Command::new("dora").args(["validate", "--strict-types", "--offline"]).arg(f).output().unwrap();
        assert!(
            out.status.success(),
            "{}: {}{}",
            f.display(),
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

fn unimpa(args: &[&str], extra: &[&Path]) -> std::process::Output {
    let out = Command::new(env!("CARGO_BIN_EXE_unimpa")).args(args).args(extra).output().unwrap();
    assert!(
        out.status.success(),
        "unimpa {args:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The CI path of the baseline: record 2 demonstrations, train `tiny` (and
/// check that a resumed run ends bit-identical to an uninterrupted one), then
/// one closed-loop episode through the real deploy graph under dora.
#[test]
fn tiny_train_resume_and_one_closed_loop_episode() {
    require_dora();
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let data = w.join("demo");
    unimpa(
        &["data", "generate", "--tasks", "reach", "--episodes-per-task", "2", "--image-size", "32", "--max-steps", "60", "--out"],
        &[&data],
    );
    let cfg = root().join("configs/train/tiny.yml");
    let (a, b) = (w.join("run-a"), w.join("run-b"));
    let out = unimpa(&["train", "--steps", "20", "--config"], &[&cfg, Path::new("--data"), &data, Path::new("--out"), &a]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("steps 0..20") && stdout.contains("samples/s"), "{stdout}");
    unimpa(&["train", "--steps", "20", "--until", "10", "--config"], &[&cfg, Path::new("--data"), &data, Path::new("--out"), &b]);
    let out = unimpa(&["train", "--steps", "20", "--config"], &[&cfg, Path::new("--data"), &data, Path::new("--out"), &b]);
    assert!(String::from_utf8_lossy(&out.stdout).contains("steps 10..20"));
    let weights = |d: &Path| {
        let (w, meta) =
            unimpa_model::train::load_safetensors(&d.join("checkpoint/model.safetensors"), &candle_core::Device::Cpu).unwrap();
        assert_eq!(meta["step"], "20");
        let mut v: Vec<(String, Vec<f32>)> =
            w.into_iter().map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1().unwrap())).collect();
        v.sort_by(|x, y| x.0.cmp(&y.0));
        v
    };
    let same = |x: &Path, y: &Path, what: &str| {
        let (wx, wy) = (weights(x), weights(y));
        assert!(wx.len() > 30 && wx.len() == wy.len());
        for ((nx, vx), (ny, vy)) in wx.iter().zip(&wy) {
            assert_eq!(nx, ny);
            assert!(vx.iter().zip(vy).all(|(p, q)| p.to_bits() == q.to_bits()), "{nx}: {what}");
        }
    };
    same(&a, &b, "resumed run differs from the uninterrupted one");
    // The training graph (dataset-loader -> policy-trainer under dora) gives the same weights.
    let g = w.join("graph-run");
    std::fs::create_dir_all(&g).unwrap();
    let c = w.join("run-graph");
    dora_run(
        &root().join("graphs/train/baseline.yml"),
        &g,
        &[
            ("CONFIG", cfg.display().to_string()),
            ("DATA", data.display().to_string()),
            ("OUT", c.display().to_string()),
            ("STEPS", "20".into()),
        ],
        Duration::from_secs(120),
    );
    same(&a, &c, "the training graph differs from `unimpa train`");
    let metrics = std::fs::read_to_string(b.join("metrics.jsonl")).unwrap();
    assert_eq!(metrics.lines().count(), 4, "metrics: one line per 5 steps, none duplicated by the resume");
    assert!(b.join("loss.png").exists() && b.join("stats.json").exists());

    let json = w.join("eval.json");
    let graph = root().join("graphs/deploy/metaworld-baseline.yml");
    let out = unimpa(
        &["eval", "--tasks", "reach", "--episodes", "1", "--max-steps", "25", "--graph"],
        &[&graph, Path::new("--checkpoint"), &a, Path::new("--json"), &json],
    );
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("| reach") && stdout.contains("average"), "{stdout}");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["tasks"]["reach"]["episodes"], 1);
    let steps = v["episodes"][0]["steps"].as_u64().unwrap();
    assert!((1..=25).contains(&steps), "{v}");
    assert!(v["average_success"].as_f64().unwrap() >= 0.0);

    // A message lost between two nodes (seen once in CI, docs/reliability.md) must not stall
    // the lockstep loop: a link that drops the first plan's prefix sits between vlm-prefix and
    // the denoiser; the broker asks again after REASK_MS and the episode runs its 25 steps.
    let r = format!("{}/", root().display());
    let dropped = w.join("dropped.txt");
    let text = std::fs::read_to_string(&graph).unwrap().replace("../../", &r);
    let wired = "      prefix: vlm-prefix/prefix\n    outputs: [action_chunk]";
    assert!(text.contains(wired), "the denoiser's prefix input moved in {}", graph.display());
    let lossy = text.replacen(wired, "      prefix: lossy/output\n    outputs: [action_chunk]", 1)
        + &format!(
            "\n  - id: lossy\n    path: {r}tests/nodes/lossy_link.py\n    inputs:\n      input: vlm-prefix/prefix\n    \
             outputs: [output]\n    env:\n      STEP: 0\n      DROPPED: {}\n",
            dropped.display()
        );
    let lossy_graph = w.join("lossy.yml");
    std::fs::write(&lossy_graph, lossy).unwrap();
    let json = w.join("eval-lossy.json");
    unimpa(
        &["eval", "--tasks", "reach", "--episodes", "1", "--max-steps", "25", "--set", "REASK_MS=500", "--graph"],
        &[&lossy_graph, Path::new("--checkpoint"), &a, Path::new("--json"), &json],
    );
    assert_eq!(std::fs::read_to_string(&dropped).unwrap().lines().count(), 1, "the link dropped one prefix");
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["tasks"]["reach"]["episodes"], 1, "{v}");
    assert_eq!(v["episodes"][0]["steps"].as_u64(), Some(steps), "the same episode as without the loss: {v}");
}

#[test]
fn vjepa_encoder_drops_malformed_images_in_a_running_graph() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    dora_run(
        &root().join("tests/graphs/vjepa-faults.yml"),
        w,
        &[
            ("MODEL", root().join("tests/fixtures/vjepa2/tiny_a_seed1").display().to_string()),
            ("DUMP", w.join("features.jsonl").display().to_string()),
            ("UNIMPA_REJECT_LOG", w.join("rejects.jsonl").display().to_string()),
        ],
        Duration::from_secs(120),
    );
    let (rejects, errors) = read_rejects(&w.join("rejects.jsonl"));
    assert_eq!(errors.len(), 3, "three faults are decode errors:\n{rejects}");
    assert!(errors.iter().any(|e| e.contains("empty image")), "{rejects}");
    assert!(errors.iter().any(|e| e.contains("expected a UInt8 array")), "{rejects}");
    assert!(errors.iter().any(|e| e.contains("41")), "wrong width: {rejects}");
    // The fourth (no step metadata) fails in the operator and is logged; every good step still comes out.
    let log = std::fs::read_to_string(w.join("dora.log")).unwrap_or_default();
    let lines: Vec<serde_json::Value> =
        std::fs::read_to_string(w.join("features.jsonl")).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 3, "one features message per complete step: {lines:?}\n{}", &log[log.len().saturating_sub(3000)..]);
    for (t, l) in lines.iter().enumerate() {
        assert_eq!(l["step"], t as i64);
        assert_eq!(l["shape"], serde_json::json!([2, 4, 64]));
        assert_eq!(l["n"], 2 * 4 * 64);
        assert_eq!(l["finite"], true);
    }
}

#[test]
fn vjepa_pretraining_graph_equals_the_cli_run() {
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let data = w.join("ds");
    unimpa_datasets::synthetic::moving_square(&data, 5, 8, 32).unwrap();
    let cfg = w.join("vjepa-tiny.yml");
    std::fs::write(
        &cfg,
        "model: {preset: tiny}\n\
         data: {views: [observation.images.main, observation.images.wrist], max_gap: 2}\n\
         train: {steps: 8, batch: 4, warmup: 2, log_every: 2, save_every: 4}\n",
    )
    .unwrap();
    dora_run(
        &root().join("graphs/train/vjepa.yml"),
        w,
        &[
            ("CONFIG", cfg.display().to_string()),
            ("DATA", data.display().to_string()),
            ("OUT", w.join("graph-run").display().to_string()),
        ],
        Duration::from_secs(120),
    );
    let cli = w.join("cli-run");
    let out = unimpa(
        &[
            "train",
            "vjepa",
            "--config",
            &cfg.display().to_string(),
            "--data",
            &data.display().to_string(),
            "--out",
            &cli.display().to_string(),
        ],
        &[],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let a = std::fs::read(w.join("graph-run/model/model.safetensors")).unwrap();
    let b = std::fs::read(cli.join("model/model.safetensors")).unwrap();
    assert!(a == b, "the graph and the CLI trained different weights");
    let lines = std::fs::read_to_string(w.join("graph-run/metrics.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 4);
}

/// Stage 1 at `tiny` on two recorded demonstrations with a real V-JEPA
/// feature cache: the training graph gives the CLI's weights and builds the
/// bank; stage 2 trains a unimpa-tiny policy on the priors; then one
/// closed-loop episode each through the UniMPA deploy graph and the nn-copy
/// graph (the action prior alone drives the arm).
#[test]
fn stage1_memory_graph_equals_the_cli_then_stage2_and_both_memory_deploy_graphs_close_the_loop() {
    require_dora();
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let data = w.join("demo");
    unimpa(
        &["data", "generate", "--tasks", "reach", "--episodes-per-task", "2", "--image-size", "32", "--max-steps", "60", "--out"],
        &[&data],
    );
    let fx = root().join("tests/fixtures/vjepa2/tiny_a_seed1");
    unimpa(&["vjepa", "cache", "--tokens", "4", "--model"], &[&fx, Path::new("--data"), &data]);
    let cfg = w.join("memory-tiny.yml");
    std::fs::write(
        &cfg,
        "model: {preset: tiny, feature_dim: 64, chunk: 4, history: 10}\n\
         data: {views: [observation.images.corner4, observation.images.gripper], holdout_every: 0}\n\
         train: {steps: 6, lanes: 2, window: 4, lr: 1.0e-3, log_every: 2, save_every: 3}\n",
    )
    .unwrap();
    let (graph_run, cli_run) = (w.join("graph-run"), w.join("cli-run"));
    dora_run(
        &root().join("graphs/train/stage1-memory.yml"),
        w,
        &[
            ("CONFIG", cfg.display().to_string()),
            ("DATA", data.display().to_string()),
            ("OUT", graph_run.display().to_string()),
            ("BANK", graph_run.join("bank.umb").display().to_string()),
        ],
        Duration::from_secs(120),
    );
    let bank = cli_run.join("bank.umb");
    let out = unimpa(
        &["train", "memory", "--config"],
        &[&cfg, Path::new("--data"), &data, Path::new("--out"), &cli_run, Path::new("--bank"), &bank],
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("steps 0..6"), "{}", String::from_utf8_lossy(&out.stdout));
    // Tensors bit for bit (the files' metadata order is not fixed).
    let load = |d: &Path| {
        let (w, meta) = unimpa_model::train::load_safetensors(&d.join("memory.safetensors"), &candle_core::Device::Cpu).unwrap();
        let mut v: Vec<(String, Vec<u32>)> = w
            .into_iter()
            .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()))
            .collect();
        v.sort();
        (v, meta)
    };
    let ((wa, ma), (wb, mb)) = (load(&graph_run), load(&cli_run));
    assert!(wa.len() > 40 && wa == wb && ma == mb, "the stage-1 graph and the CLI trained different weights");
    assert_eq!(std::fs::read_to_string(graph_run.join("metrics.jsonl")).unwrap().lines().count(), 3);
    let gb = unimpa_model::bank::Bank::open(&graph_run.join("bank.umb")).unwrap();
    let cb = unimpa_model::bank::Bank::open(&bank).unwrap();
    assert!(gb.len() > 10 && gb.entries == cb.entries, "banks differ");

    // Stage 2 on the same data: priors (own episode left out), a unimpa-tiny
    // policy with L_lat and the biased source, then one episode through the
    // UniMPA deploy graph (World Expert + action prior + biased flow).
    let priors = w.join("priors.safetensors");
    unimpa(
        &["memory", "priors", "--run"],
        &[&cli_run, Path::new("--bank"), &bank, Path::new("--data"), &data, Path::new("--out"), &priors],
    );
    let pcfg = w.join("unimpa-tiny.yml");
    std::fs::write(
        &pcfg,
        format!(
            "model: {{preset: unimpa-tiny, world: {{pixel: {{world_width: 24, world_tokens: 4, memory_dim: 16, width: 16, layers: 1, heads: 2, image_size: 16, patch_size: 4}}}}}}\n\
             train: {{steps: 6, batch_size: 2, lr: 1.0e-3, log_every: 2, checkpoint_every: 6}}\n\
             stage2: {{lambda_lat: 1.0, horizon: 2, prior: {}, lambda_p: 1.0, lambda_pix: 1.0, memory: {}, bank: {},\n\
                      gate: {{variant: dense, thresholds: {{eta_lat: 0.05, eta_p: 0.5, eta_r: 0.8, eta_g: 0.5}}}}}}\n",
            priors.display(),
            cli_run.display(),
            bank.display()
        ),
    )
    .unwrap();
    let policy = w.join("policy");
    unimpa(&["train", "--config"], &[&pcfg, Path::new("--data"), &data, Path::new("--out"), &policy]);
    let metrics = std::fs::read_to_string(policy.join("metrics.jsonl")).unwrap();
    assert!(metrics.contains("\"l_lat\""), "{metrics}");
    // The stage-2 training graph gives the CLI's tensors (L_pix included).
    let graph_policy = w.join("graph-policy");
    dora_run(
        &root().join("graphs/train/stage2.yml"),
        w,
        &[
            ("CONFIG", pcfg.display().to_string()),
            ("DATA", data.display().to_string()),
            ("OUT", graph_policy.display().to_string()),
        ],
        Duration::from_secs(120),
    );
    let weights = |d: &Path| {
        let (t, _) =
            unimpa_model::train::load_safetensors(&d.join("checkpoint/model.safetensors"), &candle_core::Device::Cpu).unwrap();
        let mut v: Vec<(String, Vec<u32>)> = t
            .into_iter()
            .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|x| x.to_bits()).collect()))
            .collect();
        v.sort();
        v
    };
    let (gw, cw) = (weights(&graph_policy), weights(&policy));
    assert!(
        gw.iter().any(|(k, _)| k.starts_with("pixel_head.")) && gw == cw,
        "the stage-2 graph and the CLI trained different weights"
    );
    // L_pix on every frame (dense gate), with the pixel head's memory retrieved from the stage-1 bank.
    let last: serde_json::Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert_eq!(last["gate_rate"].as_f64(), Some(1.0), "{metrics}");
    assert!(last["l_pix"].as_f64().is_some_and(|l| l > 0.0 && l < 1.0), "{metrics}");
    assert!(last["retrieval_sim"].as_f64().is_some_and(|s| (-1.0..=1.0).contains(&s)), "{metrics}");
    // The predicted-vs-true future figure at the gate's frames (dense gate: every frame).
    let fig = w.join("future.png");
    let out = unimpa(
        &["model", "future", "--episode", "0", "--rows", "3", "--run"],
        &[&policy, Path::new("--data"), &data, Path::new("--out"), &fig],
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("gate open on"), "{}", String::from_utf8_lossy(&out.stdout));
    let (fw, fh, _) = unimpa_msg::image::decode_png(&std::fs::read(&fig).unwrap()).unwrap();
    assert_eq!((fw, fh), (3 * 32 + 8, 3 * (32 + 4)));
    let json = w.join("eval-unimpa.json");
    let graph = root().join("graphs/deploy/metaworld.yml");
    // GROW=1: the memory writer loads the encoders and appends a successful rollout to this test's bank.
    let sets = [
        format!("MEMORY={}", cli_run.display()),
        format!("BANK={}", bank.display()),
        "GROW=1".to_string(),
        format!("VJEPA={}", fx.display()),
    ];
    fn unimpa_graph<'a>(graph: &'a Path, policy: &'a Path, sets: &'a [String], out: &'a Path) -> Vec<&'a Path> {
        let mut v = vec![graph, Path::new("--checkpoint"), policy];
        for s in sets {
            v.extend([Path::new("--set"), Path::new(s.as_str())]);
        }
        v.extend([Path::new("--json"), out]);
        v
    }
    let out = unimpa(
        &["eval", "--tasks", "reach", "--episodes", "1", "--max-steps", "12", "--graph"],
        &unimpa_graph(&graph, &policy, &sets, &json),
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("| reach"));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!((1..=12).contains(&v["episodes"][0]["steps"].as_u64().unwrap()), "{v}");
    // The same graph's per-step latency through dora and in one process (world-expert node included).
    let bench = w.join("bench-step.json");
    unimpa(
        &["bench", "step", "--task", "reach", "--episodes", "1", "--max-steps", "8", "--graph"],
        &unimpa_graph(&graph, &policy, &sets, &bench),
    );
    let b: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&bench).unwrap()).unwrap();
    let plan = &b["rows"][1];
    assert_eq!(plan["steps"], "plan steps", "{b}");
    // reach succeeds or runs 8 steps; with REPLAN_STEPS 5 at least one step planned on each side.
    assert!(plan["dora"]["steps"].as_u64().unwrap() >= 1 && plan["dora"]["steps"] == plan["in_process"]["steps"], "{b}");
    assert!(plan["in_process"]["mean_ms"].as_f64().unwrap() > 0.0 && plan["dora"]["mean_ms"].as_f64().unwrap() > 0.0, "{b}");

    // The closed loop with the pixel head's predicted future in the video: the dense gate
    // opens at every plan, so the panel gets frames; the GIF is three 128-px panels wide.
    let json = w.join("eval-future.json");
    let videos = w.join("videos");
    let future_sets = [
        format!("MEMORY={}", cli_run.display()),
        format!("BANK={}", bank.display()),
        format!("VISUAL_BANK={}", bank.display()),
        format!("VJEPA={}", fx.display()),
    ];
    let future_graph = root().join("graphs/deploy/metaworld-future.yml");
    let mut args = unimpa_graph(&future_graph, &policy, &future_sets, &json);
    args.extend([Path::new("--video"), videos.as_path()]);
    unimpa(&["eval", "--tasks", "reach", "--episodes", "1", "--max-steps", "12", "--graph"], &args);
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let ep = &v["episodes"][0];
    let steps = ep["steps"].as_u64().unwrap();
    assert!((1..=12).contains(&steps), "{v}");
    assert!(ep["future_frames"].as_u64().is_some_and(|n| n >= 1 && n <= steps.div_ceil(4)), "one per plan at most: {v}");
    let gif = std::fs::read(ep["video"].as_str().unwrap()).unwrap();
    // GIF logical screen: width and height, little-endian u16 at bytes 6..10.
    let (gw, gh) = (u16::from_le_bytes([gif[6], gif[7]]), u16::from_le_bytes([gif[8], gif[9]]));
    assert_eq!((gw, gh), (3 * 128, 128 + 14), "corner | gripper | predicted future, under the caption bar");

    let json = w.join("eval.json");
    let out = unimpa(
        &["eval", "--tasks", "reach", "--episodes", "1", "--max-steps", "20", "--graph"],
        &[
            &root().join("graphs/deploy/metaworld-nn-copy.yml"),
            Path::new("--set"),
            Path::new("CHUNK=4"),
            Path::new("--set"),
            Path::new("REPLAN_STEPS=4"),
            Path::new("--set"),
            Path::new(&format!("MEMORY={}", cli_run.display())),
            Path::new("--set"),
            Path::new(&format!("BANK={}", bank.display())),
            Path::new("--set"),
            Path::new(&format!("STATS={}", data.join("meta/stats.json").display())),
            Path::new("--json"),
            &json,
        ],
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("| reach"));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let steps = v["episodes"][0]["steps"].as_u64().unwrap();
    assert!((1..=20).contains(&steps), "{v}");
}

/// The ablation suite at the `tiny` preset: every row file of graphs/ablation
/// and the baseline run end to end (stage 1 where a row changes it, bank,
/// priors, 2 training steps, one closed-loop episode); the six "(Ours)" rows
/// share one run; a second invocation finds every step done; a lost result is
/// redone alone; the report has every table.
#[test]
fn every_ablation_row_runs_end_to_end_at_tiny_and_resumes() {
    require_dora();
    let work = tempfile::tempdir().unwrap();
    let results = work.path().join("results");
    // `--results results`, relative, as a user types it: the runner must hand the graph's nodes
    // (which run in dora's working directory) absolute bank and memory paths.
    let run = |extra: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_unimpa"))
            .current_dir(work.path())
            .args(["experiment", "run"])
            .arg(root().join("graphs/ablation"))
            .arg(root().join("graphs/baseline"))
            .args(["--preset", "tiny", "--seeds", "1", "--episodes", "1", "--results", "results"])
            .args(extra)
            .output()
            .unwrap();
        let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        assert!(out.status.success(), "experiment run failed:\n{}", &text[text.len().saturating_sub(6000)..]);
        text
    };
    let first = run(&[]);
    let tables = [
        ("ablation_prediction", 4),
        ("ablation_trigger", 4),
        ("ablation_memory", 4),
        ("ablation_temporal_retrieval", 3),
        ("ablation_memory_pretraining", 5),
        ("ablation_action_prior", 4),
        ("baseline", 1),
    ];
    let mut ran = 0;
    for (t, n) in tables {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(results.join(format!("{t}.json"))).unwrap()).unwrap();
        let rows = v["rows"].as_array().unwrap();
        assert_eq!(rows.len(), n, "{t}: {v}");
        for r in rows {
            assert!(r.get("error").is_none(), "{t}/{}: {}", r["row"], r["error"]);
            if r.get("missing").is_some() {
                continue;
            }
            ran += 1;
            assert_eq!(r["seeds"].as_array().unwrap().len(), 1, "{r}");
            let m = r["mean"].as_f64().unwrap();
            assert!((0.0..=1.0).contains(&m) && r["tasks"]["reach"]["mean"].as_f64().is_some(), "{r}");
        }
    }
    assert_eq!(ran, 25, "every row of the six tables and the baseline");
    // "w/o Visual-Action Bank" trains the pixel head on a zero memory: nothing retrieved
    // (retrieval_sim 0), while the full model retrieves (cosine of the best key, != 0).
    let last_metrics = |table: &str, row: &str| -> serde_json::Value {
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(results.join(format!("{table}.json"))).unwrap()).unwrap();
        let r = v["rows"].as_array().unwrap().iter().find(|r| r["row"] == row).unwrap().clone();
        let dir = work.path().join(r["seeds"][0]["dir"].as_str().unwrap());
        let m = std::fs::read_to_string(dir.join("run/metrics.jsonl")).unwrap();
        serde_json::from_str(m.lines().last().unwrap()).unwrap()
    };
    let (wo, full) = (last_metrics("ablation_memory", "wo-visual-action-bank"), last_metrics("ablation_memory", "full"));
    assert_eq!(wo["retrieval_sim"].as_f64(), Some(0.0), "{wo}");
    assert!(full["retrieval_sim"].as_f64().is_some_and(|s| s != 0.0), "{full}");
    let runs = std::fs::read_dir(results.join("work/tiny/runs")).unwrap().count();
    assert_eq!(runs, 20, "25 rows, the six '(Ours)' rows sharing one run");
    assert!(first.matches("== unimpa eval ").count() == 20, "one closed loop per distinct run");
    // Everything is done: the second invocation runs no step.
    let second = run(&[]);
    assert!(!second.contains("== unimpa "), "{second}");
    assert_eq!(second.matches("done before").count(), 20 + 5, "{second}");
    // A lost result: only that run's training (already at its last step) and loop run again.
    let victim =
        std::fs::read_dir(results.join("work/tiny/runs")).unwrap().next().unwrap().unwrap().path().join("seed0/eval.json");
    std::fs::remove_file(&victim).unwrap();
    let third = run(&[]);
    assert!(third.matches("== unimpa eval ").count() == 1 && victim.is_file(), "{third}");
    assert!(!third.contains("== unimpa train memory"), "{third}");
    let report = work.path().join("report/REPORT.md");
    unimpa(&["experiment", "report", "--results"], &[&results, Path::new("--out"), &report]);
    let md = std::fs::read_to_string(&report).unwrap();
    for (t, _) in tables {
        assert!(md.contains(&format!("## {t}")), "{md}");
        assert!(work.path().join(format!("report/figures/{t}.png")).is_file());
    }
    assert!(md.contains("| NN Action Copy |") && md.contains("| Prior as Condition Only |") && md.contains("| 94.6 |"), "{md}");
    assert!(!md.contains("not run: "), "every row runs: {md}");
}

/// The robot-side Python (openpi-client + Meta-World, numpy < 2 as openpi-client pins it),
/// a separate environment from the graph's: `scripts/setup.sh` makes `.venv-robot`.
fn robot_python() -> PathBuf {
    std::env::var_os("UNIMPA_ROBOT_PYTHON").map(PathBuf::from).unwrap_or_else(|| root().join(".venv-robot/bin/python"))
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Waits (at most 60 s) for the graph to stop after the robot process left;
/// returns dora's exit status, the robot's JSON result line and the dora log.
fn robot_result(
    dora: &mut std::process::Child,
    robot: &std::process::Output,
    work: &Path,
) -> (std::process::ExitStatus, serde_json::Value, String) {
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = dora.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(60) {
            let _ = dora.kill();
            panic!(
                "the graph did not stop after the robot process left; robot: {}\n{}\nlog:\n{}",
                String::from_utf8_lossy(&robot.stdout),
                String::from_utf8_lossy(&robot.stderr),
                std::fs::read_to_string(work.join("dora.log")).unwrap()
            );
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let log = std::fs::read_to_string(work.join("dora.log")).unwrap_or_default();
    let stdout = String::from_utf8_lossy(&robot.stdout);
    assert!(robot.status.success(), "robot process failed:\n{}\n{}\n{log}", stdout, String::from_utf8_lossy(&robot.stderr));
    let r: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap_or(""))
        .unwrap_or_else(|e| panic!("robot process printed no JSON result ({e}):\n{stdout}\n{log}"));
    (status, r, log)
}

/// The policy graph behind openpi's websocket protocol: the real
/// `openpi-client` (PyPI 0.1.2) in a separate process steps Meta-World and
/// executes the chunks it gets; the shipped baseline solves the episode.
#[test]
fn openpi_client_drives_an_episode_through_the_policy_server() {
    require_dora();
    let py = robot_python();
    assert!(py.is_file(), "{} missing: run `bash scripts/setup.sh` (it makes .venv-robot with openpi-client)", py.display());
    let work = tempfile::tempdir().unwrap();
    let port = free_port();
    let graph = root().join("graphs/deploy/openpi-server.yml");
    let mut dora = spawn_dora(&graph, work.path(), &[("PORT", port.to_string()), ("EXIT_AFTER", "1".to_string())], &[]);
    // Seed 1, episode 0 of button-press-topdown: the shipped baseline presses the button (eval.json).
    let robot = Command::new(&py)
        .arg(root().join("tests/robot/openpi_episode.py"))
        .args(["--port", &port.to_string(), "--task", "button-press-topdown", "--seed", "1", "--max-steps", "200"])
        .output()
        .unwrap();
    let (status, r, log) = robot_result(&mut dora, &robot, work.path());
    eprintln!("openpi client episode: {r}");
    assert_eq!(r["success"], true, "{r}\n{log}");
    assert_eq!(r["metadata"]["protocol"], "openpi-websocket");
    assert!(r["plans"].as_u64().unwrap() >= 2 && r["server_infer_ms_mean"].as_f64().unwrap() > 0.0, "{r}");
    assert!(status.success(), "dora run: {status}\n{log}");
}

/// The policy graph behind iceoryx2 shared memory: a separate process that
/// does not run dora (PyPI `iceoryx2` 0.10 through
/// `operators/iceoryx2-bridge/python/unimpa_iceoryx2.py`, checked against the
/// bridge's `--layout`) steps Meta-World, writes both camera frames into the
/// loaned samples and applies the envelope's command for each step; full
/// UniMPA solves the episode (here in 59 steps, as many as the in-graph sim
/// takes: `unimpa eval --tasks button-press-topdown --episodes 1`).
#[test]
fn an_iceoryx2_robot_process_drives_an_episode_through_the_bridge() {
    require_dora();
    let py = robot_python();
    assert!(py.is_file(), "{} missing: run `bash scripts/setup.sh` (it makes .venv-robot with iceoryx2)", py.display());
    let work = tempfile::tempdir().unwrap();
    let layout = Command::new(bin_dir().join("iceoryx2-bridge")).arg("--layout").output().unwrap();
    assert!(layout.status.success());
    std::fs::write(work.path().join("layout.json"), &layout.stdout).unwrap();
    // A service name of its own, so parallel runs and leftovers never meet.
    let service = format!("unimpa-test-{}", std::process::id());
    let graph = root().join("graphs/deploy/iceoryx2.yml");
    let mut dora = spawn_dora(&graph, work.path(), &[("SERVICE", service.clone())], &[]);
    let robot = Command::new(&py)
        .arg(root().join("tests/robot/iceoryx2_episode.py"))
        .args(["--service", &service, "--task", "button-press-topdown", "--seed", "1", "--max-steps", "200"])
        .arg("--layout")
        .arg(work.path().join("layout.json"))
        .output()
        .unwrap();
    let (status, r, log) = robot_result(&mut dora, &robot, work.path());
    eprintln!("iceoryx2 robot episode: {r}");
    assert_eq!(r["success"], true, "{r}\n{log}");
    assert_eq!(r["holds"], 0, "{r}");
    assert!(r["max_abs_action"].as_f64().unwrap() <= 1.0, "{r}");
    assert!(status.success(), "dora run: {status}\n{log}");
}

/// Descendant processes of `pid` whose command line contains `needle`.
fn descendants_named(pid: u32, needle: &str) -> Vec<u32> {
    let mut parent: BTreeMap<u32, u32> = BTreeMap::new();
    let mut cmd: BTreeMap<u32, String> = BTreeMap::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(p) = e.file_name().to_string_lossy().parse::<u32>() else { continue };
        let Ok(stat) = std::fs::read_to_string(e.path().join("stat")) else { continue };
        let Some(rest) = stat.rsplit_once(") ").map(|(_, r)| r.to_string()) else { continue };
        let ppid = rest.split_whitespace().nth(1).and_then(|s| s.parse().ok()).unwrap_or(0);
        parent.insert(p, ppid);
        cmd.insert(p, std::fs::read_to_string(e.path().join("cmdline")).unwrap_or_default().replace('\0', " "));
    }
    let is_desc = |mut p: u32| {
        while let Some(&pp) = parent.get(&p) {
            if pp == pid {
                return true;
            }
            if pp <= 1 {
                return false;
            }
            p = pp;
        }
        false
    };
    cmd.iter().filter(|(p, c)| c.contains(needle) && is_desc(**p)).map(|(p, _)| *p).collect()
}

fn epoch_s() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64()
}

/// A robot without the sim: dora-hub style cameras (bgr8 and jpeg frames
/// exactly as opencv-video-capture sends them), a stand-in arm, the policy and
/// the safety envelope. Every command that reaches the arm is finite and in
/// limits. Then the flow denoiser is killed mid-run: the broker reports the
/// lost policy at once and the arm gets safety holds, the fault path ahead of
/// the watchdog, while the other nodes keep running.
///
/// Idle, the first hold comes about 25 ms after the kill and the bound is two
/// control periods (200 ms). CI runs this beside the training tests on 2 cores,
/// where one run measured 101 ms and another 261 ms (the daemon and the Python
/// arm starved). So the safety properties (nothing unsafe, a fault event,
/// only holds after it) must hold in every run, and the timing properties
/// (first hold and fault event within 200 ms, no watchdog trip before the
/// fault) in one of up to three runs: a broken fault path fails all three,
/// because then only the watchdog can stop the arm.
#[test]
fn robot_standin_runs_and_a_killed_policy_node_gives_holds_ahead_of_the_watchdog() {
    require_dora();
    let mut misses = Vec::new();
    for attempt in 1..=3 {
        match robot_standin_kill_trial() {
            Ok(()) => return,
            Err(why) => {
                eprintln!("attempt {attempt}: {why}");
                misses.push(why);
            }
        }
    }
    panic!("the fault path missed its timing in all three runs: {misses:#?}");
}

/// One run of the kill test: panics on a safety violation, returns `Err` on a
/// missed timing bound.
fn robot_standin_kill_trial() -> Result<(), String> {
    let work = tempfile::tempdir().unwrap();
    let mut dora = spawn_dora(&root().join("tests/graphs/robot-standin.yml"), work.path(), &[], &["--stop-after", "14s"]);
    std::thread::sleep(Duration::from_secs(8));
    let victims = descendants_named(dora.id(), "target/debug/flow-denoiser");
    assert_eq!(victims.len(), 1, "expected one flow-denoiser under this dora run, found {victims:?}");
    let killed_at = epoch_s();
    Command::new("kill").arg("-9").arg(victims[0].to_string()).status().unwrap();
    let t0 = Instant::now();
    let _status = loop {
        if let Some(s) = dora.try_wait().unwrap() {
            break s;
        }
        assert!(t0.elapsed() < Duration::from_secs(40), "dora run did not stop");
        std::thread::sleep(Duration::from_millis(100));
    };
    let log = std::fs::read_to_string(work.path().join("dora.log")).unwrap_or_default();
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(work.path().join("arm.json")).unwrap_or_else(|e| panic!("no arm summary ({e}); log:\n{log}")),
    )
    .unwrap();
    assert_eq!(summary["unsafe"], 0, "an unsafe command reached the arm");
    let actions = summary["actions"].as_array().unwrap();
    let before: Vec<_> = actions.iter().filter(|a| a["t"].as_f64().unwrap() < killed_at).collect();
    // On a loaded machine a slow plan may trip the 200 ms watchdog before the kill: those are holds
    // too (the envelope doing its job); the policy must still have driven the arm.
    let driven = before.iter().filter(|a| a["hold"] == false).count();
    assert!(driven >= 10, "{driven} policy commands before the kill ({} in all)", before.len());
    let first_hold = actions
        .iter()
        .filter(|a| a["t"].as_f64().unwrap() >= killed_at && a["hold"] == true)
        .map(|a| a["t"].as_f64().unwrap())
        .next()
        .unwrap_or_else(|| panic!("no hold after the kill; log:\n{log}"));
    // From the fault event on (the broker saw the policy's output close), only holds reach the arm.
    let events = summary["events"].as_array().unwrap();
    let fault_t = events
        .iter()
        .find(|e| e["kind"] == "fault")
        .and_then(|e| e["t"].as_f64())
        .unwrap_or_else(|| panic!("no fault event reached the arm; log:\n{log}"));
    assert!(fault_t >= killed_at, "fault event before the kill");
    let after: Vec<_> = actions.iter().filter(|a| a["t"].as_f64().unwrap() > fault_t).collect();
    assert!(!after.is_empty() && after.iter().all(|a| a["hold"] == true), "only holds after the fault");

    let latency_ms = 1e3 * (first_hold - killed_at);
    let fault_ms = 1e3 * (fault_t - killed_at);
    eprintln!(
        "kill -> first hold at the arm: {latency_ms:.1} ms, fault event {fault_ms:.1} ms ({driven} policy commands and {} \
         watchdog holds before the kill)",
        before.len() - driven
    );
    if latency_ms > 200.0 {
        return Err(format!("first hold {latency_ms:.1} ms after the kill (two control periods are 200 ms)"));
    }
    if fault_ms >= 200.0 {
        return Err(format!("fault event {fault_ms:.1} ms after the kill"));
    }
    // The fault path, not the watchdog's deadline, stopped the arm.
    let watchdog_first =
        events.iter().filter(|e| e["kind"] == "watchdog").filter_map(|e| e["t"].as_f64()).any(|t| t >= killed_at && t < fault_t);
    if watchdog_first {
        return Err("the watchdog tripped after the kill before the fault event arrived".into());
    }
    Ok(())
}

/// Kills the wrapped processes when dropped (coordinator and daemons of a test).
struct KillOnDrop(Vec<std::process::Child>);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// This host's address on its default route (no packet is sent: a UDP `connect` only picks the
/// route), loopback where there is none. dora 1.1 announces no zenoh endpoint of a daemon
/// listening on loopback to the other daemon, so every output with a consumer under the other
/// daemon is pinned to the daemon path (`build_daemon`: the routable address is the bind address
/// filtered by `!is_loopback()`).
fn routable_local_ip() -> String {
    let probe = || -> std::io::Result<std::net::IpAddr> {
        let s = std::net::UdpSocket::bind("0.0.0.0:0")?;
        s.connect("198.51.100.1:9")?;
        Ok(s.local_addr()?.ip())
    };
    match probe() {
        Ok(ip) if !ip.is_loopback() && !ip.is_unspecified() => ip.to_string(),
        _ => "127.0.0.1".to_string(),
    }
}

/// The UniMPA deploy graph split over two machines (`deploy: {machine: ...}`):
/// a coordinator and two daemons, `robot` and `policy`, on this machine; one episode
/// runs with the sim and broker on one daemon and the policy operators on the other.
///
/// The daemons form their zenoh link explicitly (`--zenoh-listen` / `--zenoh-connect`,
/// no multicast), as docs/robots.md tells a two-machine deployment to, on this host's
/// routable address: on loopback dora 1.1 pins every cross-daemon output to its daemon path.
///
/// It was `#[ignore]`d while a lost message could stall it: under load dora drops messages
/// between daemons (the daemon path's zenoh publisher drops under congestion, and so can the
/// direct path), and in the lockstep loop one lost observation stopped the episode (the
/// vlm-prefix log named it: the step's `state` never came). The broker re-asks a plan
/// (REASK_MS) and the sim re-sends an observation left without its action (RESEND_MS), so a
/// lost message now costs seconds; 10 of 10 runs passed beside two training runs.
#[test]
fn the_deploy_graph_runs_split_over_two_daemons() {
    require_dora();
    let work = tempfile::tempdir().unwrap();
    let w = work.path();
    let graph = root().join("graphs/deploy/metaworld-two-machines.yml");
    let results = w.join("results.jsonl");
    let ov: Vec<(String, String)> = [
        ("TASKS", "button-press-topdown".to_string()),
        ("EPISODES_PER_TASK", "1".to_string()),
        ("MAX_STEPS", "25".to_string()),
        ("RESULTS", results.display().to_string()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect();
    let derived = derive_graph(&std::fs::read_to_string(&graph).unwrap(), graph.parent().unwrap(), &[bin_dir()], &ov).unwrap();
    let g = w.join("graph.yml");
    std::fs::write(&g, derived).unwrap();
    let port = free_port().to_string();
    let spawn = |args: &[&str], log: &str| {
        let f = std::fs::File::create(w.join(log)).unwrap();
        Command::new("dora")
            .args(args)
            .current_dir(w)
            .stdin(Stdio::null())
            .stdout(f.try_clone().unwrap())
            .stderr(f)
            .spawn()
            .unwrap()
    };
    let mut procs = KillOnDrop(vec![spawn(&["coordinator", "--port", &port], "coordinator.log")]);
    std::thread::sleep(Duration::from_millis(800));
    // The daemons dial each other at known zenoh endpoints, without multicast scouting: since
    // zenoh 1.9 peers do not relay, and two daemons that never form a direct link exchange
    // nothing. Left to scouting beside other dataflows on the same host (the rest of this
    // suite), the sim's first cross-daemon image sometimes never arrived.
    let zenoh = [free_port(), free_port()];
    let ip = routable_local_ip();
    for (i, (id, log)) in [("robot", "robot.log"), ("policy", "policy.log")].into_iter().enumerate() {
        let listen = free_port().to_string();
        let (own, other) = (format!("{ip}:{}", zenoh[i]), format!("tcp/{ip}:{}", zenoh[1 - i]));
        procs.0.push(spawn(
            &[
                "daemon",
                "--machine-id",
                id,
                "--coordinator-port",
                &port,
                "--local-listen-port",
                &listen,
                "--zenoh-listen",
                &own,
                "--zenoh-connect",
                &other,
                "--zenoh-no-multicast",
            ],
            log,
        ));
    }
    std::thread::sleep(Duration::from_secs(3));
    let mut start = spawn(&["start", g.to_str().unwrap(), "--coordinator-port", &port, "--attach"], "start.log");
    let t0 = Instant::now();
    let status = loop {
        if let Some(s) = start.try_wait().unwrap() {
            break s;
        }
        if t0.elapsed() > Duration::from_secs(150) {
            let _ = start.kill();
            panic!("dora start did not finish; log:\n{}", std::fs::read_to_string(w.join("start.log")).unwrap_or_default());
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    let log = std::fs::read_to_string(w.join("start.log")).unwrap_or_default();
    assert!(status.success(), "dora start: {status}\n{log}");
    let resent = log.matches("sending its observation again").count();
    let reasked = log.matches("asking again").count();
    eprintln!("two daemons on {ip}: {resent} observation(s) sent again, {reasked} plan(s) asked again");
    for (node, daemon) in [("flow-denoiser", "policy"), ("vlm-prefix", "policy"), ("broker", "robot"), ("sim", "robot")] {
        assert!(log.contains(&format!("{node} on daemon `{daemon}`")), "{node} did not run on daemon {daemon}:\n{log}");
    }
    let rows = std::fs::read_to_string(&results).unwrap_or_default();
    let r: serde_json::Value =
        serde_json::from_str(rows.lines().next().unwrap_or_else(|| panic!("no episode result; log:\n{log}"))).unwrap();
    assert!((1..=25).contains(&r["steps"].as_u64().unwrap()), "{r}");
    drop(procs);
}
