unimpa_msg::global_allocator!();

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use unimpa::{bench_model, data, eval, graph, policy, vjepa};

#[derive(Parser)]
#[command(name = "unimpa", version, about = "UniMPA robot policy as typed, zero-copy dora operators")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Dataflow graphs.
    Graph {
        #[command(subcommand)]
        cmd: GraphCmd,
    },
    /// Ablation experiments (graphs/ablation/<table>/<row>.yml): run rows, report tables.
    Experiment {
        #[command(subcommand)]
        cmd: ExperimentCmd,
    },
    /// LeRobot datasets.
    Data {
        #[command(subcommand)]
        cmd: DataCmd,
    },
    /// Train the policy on a LeRobot dataset (resumes when --out holds a checkpoint);
    /// `unimpa train vjepa ...` pretrains the V-JEPA 2 encoder instead.
    #[command(args_conflicts_with_subcommands = true)]
    Train {
        #[command(subcommand)]
        what: Option<TrainCmd>,
        #[command(flatten)]
        args: TrainArgs,
    },
    /// Trigger gate: its evidence over a dataset and how often it fires.
    Gate {
        #[command(subcommand)]
        cmd: GateCmd,
    },
    /// Bidirectional memory bank: build bank files, evaluate alignment and retrieval.
    Memory {
        #[command(subcommand)]
        cmd: MemoryCmd,
    },
    /// V-JEPA 2 encoder: encode images, probe features, cache features of a dataset.
    Vjepa {
        #[command(subcommand)]
        cmd: VjepaCmd,
    },
    /// Success vs training steps (runs/curve/<name>.jsonl from scripts/success_curve.sh): table + PNG.
    Curve {
        /// NAME=FILE.jsonl[,STEP:EVAL.json...] (repeatable; one line per run)
        #[arg(long, required = true)]
        run: Vec<String>,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Run a deploy graph in closed loop under dora; print (and write) the success table.
    Eval {
        #[arg(long, default_value = "graphs/deploy/metaworld-baseline.yml")]
        graph: PathBuf,
        /// Run directory from `unimpa train` (config.yml + stats.json + checkpoint/);
        /// omit for graphs without a policy (nn-copy).
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        #[arg(long, default_value = data::DEFAULT_TASKS)]
        tasks: String,
        /// Episodes per task.
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        #[arg(long)]
        max_steps: Option<usize>,
        #[arg(long)]
        json: Option<PathBuf>,
        /// Env override for every node that has the key, e.g. --set VARIANT=nn-copy (repeatable).
        #[arg(long)]
        set: Vec<String>,
        /// Perturb the scene (issue M): camera,lighting,background,noise,robot,language or all;
        /// one seeded draw per episode (nodes/metaworld-sim/perturb.py).
        #[arg(long)]
        perturb: Option<String>,
        /// Scale of every perturbation (1 = the defaults in docs/robustness.md, 0 = clean).
        #[arg(long)]
        perturb_strength: Option<f64>,
        /// Write one GIF per episode here (both cameras, task, step, outcome; the sim's VIDEO_DIR).
        #[arg(long)]
        video: Option<PathBuf>,
    },
    /// Model presets.
    Model {
        #[command(subcommand)]
        cmd: ModelCmd,
    },
    /// A long closed-loop run watched: RSS of every process of the graph over time, the
    /// broker's plan accounting, failed nodes and the bank's growth (online memory growth
    /// appends to a copy of the bank in --out).
    Soak {
        #[arg(long, default_value = "graphs/deploy/metaworld.yml")]
        graph: PathBuf,
        #[arg(long, default_value = "checkpoints/unimpa-small-pix")]
        checkpoint: PathBuf,
        #[arg(long, default_value = data::DEFAULT_TASKS)]
        tasks: String,
        /// Episodes per task (500 in all for 100 per task over the 5 tasks).
        #[arg(long, default_value_t = 100)]
        episodes: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// The full bank the graph reads and grows (its BANK), copied into --out first
        /// (the shipped deploy bank is an action-side export that cannot grow).
        #[arg(long, default_value = "data/mw100/features/bank-memory-small.umb")]
        bank: PathBuf,
        /// Seconds between RSS samples.
        #[arg(long, default_value_t = 10.0)]
        every: f64,
        /// Seconds of warm-up before the RSS baseline.
        #[arg(long, default_value_t = 60.0)]
        warmup: f64,
        /// Extra env overrides KEY=VALUE (repeatable); GROW=1 is set for you.
        #[arg(long)]
        set: Vec<String>,
        #[arg(long, default_value = "runs/soak")]
        out: PathBuf,
    },
    /// Mutation fuzzing of every decoder of outside data (messages, schemas, graphs,
    /// experiment rows, configs, LeRobot datasets, bank files, checkpoints): counts of
    /// accepted / rejected inputs and panics (goal 0) per target.
    Fuzz {
        /// Targets to run (repeatable; default all): message, schema, graph, experiment,
        /// train-config, lerobot, bank, policy-checkpoint, vjepa-checkpoint.
        #[arg(long)]
        target: Vec<String>,
        /// Cases per target.
        #[arg(long, default_value_t = 10_000)]
        cases: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// First case number (`--start I --cases 1` replays case I).
        #[arg(long, default_value_t = 0)]
        start: u64,
        /// Directory for the inputs that made a decoder panic.
        #[arg(long)]
        crashes: Option<PathBuf>,
        /// Write the reports as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Benchmarks (tables printed to stdout).
    Bench {
        #[command(subcommand)]
        cmd: BenchCmd,
    },
}

#[derive(clap::Args)]
struct TrainArgs {
    #[arg(long)]
    config: Option<PathBuf>,
    #[arg(long)]
    data: Option<PathBuf>,
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override train.steps of the config (the length of the schedule).
    #[arg(long)]
    steps: Option<usize>,
    /// Stop (with a checkpoint) at this step without changing the schedule; run again to resume.
    #[arg(long)]
    until: Option<usize>,
    /// Override a config key, KEY=VALUE with a dotted KEY (e.g. data.augment.shift=0,
    /// train.ema=0.999); repeatable. Policy training only.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

impl TrainArgs {
    fn no_set(&self, what: &str) -> anyhow::Result<()> {
        if !self.set.is_empty() {
            anyhow::bail!("{what}: --set is for policy training only; edit the config file instead");
        }
        Ok(())
    }

    fn paths(&self) -> anyhow::Result<(&PathBuf, &PathBuf, &PathBuf)> {
        match (&self.config, &self.data, &self.out) {
            (Some(c), Some(d), Some(o)) => Ok((c, d, o)),
            _ => anyhow::bail!("train: --config, --data and --out are required"),
        }
    }
}

#[derive(Subcommand)]
enum TrainCmd {
    /// V-JEPA self-supervised pretraining of the encoder (configs/train/vjepa-small.yml).
    Vjepa {
        #[command(flatten)]
        args: TrainArgs,
    },
    /// Stage-1 bidirectional memory pretraining (configs/train/memory-small.yml);
    /// with --bank, then builds the bank of the training episodes.
    Memory {
        #[command(flatten)]
        args: TrainArgs,
        #[arg(long)]
        bank: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum GateCmd {
    /// Quantiles of r_lat (with the true future as F_hat) and of the chunk's motion, and the firing rate at the thresholds.
    Stats {
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value = "observation.images.corner4")]
        view: String,
        #[arg(long, default_value_t = 10)]
        chunk: usize,
        #[arg(long, default_value_t = 5)]
        horizon: usize,
        #[arg(long, default_value_t = 0.3)]
        eta_lat: f32,
        #[arg(long, default_value_t = 0.8)]
        eta_p: f32,
        #[arg(long, default_value_t = 0.8)]
        eta_r: f32,
        #[arg(long, default_value_t = 0.5)]
        eta_g: f32,
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write one gate-along-trajectory figure per task into this directory.
        #[arg(long)]
        plot: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum MemoryCmd {
    /// Parameter counts of a memory preset (paper, small, tiny) per part, without allocating weights.
    Info {
        #[arg(long, default_value = "small")]
        preset: String,
    },
    /// Build (or extend) a bank file from a dataset with a run's frozen encoders.
    Bank {
        /// Stage-1 run directory (`unimpa train memory --out`).
        #[arg(long)]
        run: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Include the held-out episodes too.
        #[arg(long)]
        all: bool,
        /// Values without Mamba state (the "w/o temporal modeling" bank).
        #[arg(long)]
        no_temporal: bool,
        /// Added to the dataset's episode indices: append recorded rollouts to an existing bank.
        #[arg(long, default_value_t = 0)]
        episode_offset: u64,
    },
    /// The deployment bank: a bank's entries without the visual side (only training reads it), ~12x smaller.
    DeployBank {
        #[arg(long)]
        bank: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Per-frame action priors of a dataset (own episode left out of the retrieval), for stage-2 training.
    Priors {
        #[arg(long)]
        run: PathBuf,
        #[arg(long)]
        bank: PathBuf,
        #[arg(long)]
        data: PathBuf,
        /// Default: <data>/features/prior-<memory id>.safetensors
        #[arg(long)]
        out: Option<PathBuf>,
        /// Retrieval mode, as the action-prior operator's RETRIEVAL: coarse-to-fine, local:<n>, global, nearest
        #[arg(long, default_value = "coarse-to-fine")]
        retrieval: String,
        /// The decoded prototype D_a(u_bar_a) without the Action Proposer (the "w/o Action Proposer" row)
        #[arg(long)]
        no_proposer: bool,
    },
    /// Alignment and retrieval on held-out episodes: one or more NAME=RUN_DIR:BANK_FILE; figures from the first.
    Eval {
        #[arg(long, required = true, num_args = 1..)]
        run: Vec<String>,
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
}

/// A V-JEPA 2 checkpoint.
#[derive(clap::Args)]
struct ModelArgs {
    /// HF-format directory (config.json + model.safetensors) or a .safetensors file.
    #[arg(long)]
    model: PathBuf,
    /// config.json or preset, for a bare .safetensors file.
    #[arg(long)]
    config: Option<String>,
}

#[derive(Subcommand)]
enum VjepaCmd {
    /// Parameter counts of a preset (vitl, vith, vitg, paper, small, tiny) or config.json, no weights allocated.
    Info {
        #[arg(long, default_value = "small")]
        preset: String,
        /// Also list every parameter name and shape (HF checkpoint keys).
        #[arg(long)]
        keys: bool,
    },
    /// Linear state probe of frozen features: this encoder vs a random one.
    Probe {
        #[command(flatten)]
        m: ModelArgs,
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value = "observation.images.corner4")]
        view: String,
        #[arg(long, default_value = "observation.state")]
        state: String,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Encode images or a preprocessed clip; writes last_hidden_state and pooled.
    Encode {
        #[command(flatten)]
        m: ModelArgs,
        /// PNG images, preprocessed like HF's VJEPA2VideoProcessor (each a 1-frame clip).
        #[arg(long, num_args = 1..)]
        image: Vec<PathBuf>,
        /// A safetensors file with `pixel_values_videos` [B, T, C, H, W].
        #[arg(long)]
        pixels: Option<PathBuf>,
        /// N_v of the pooled output.
        #[arg(long, default_value_t = 16)]
        tokens: usize,
        #[arg(long)]
        out: PathBuf,
    },
    /// Encode every frame of a dataset once into <dataset>/features/vjepa-<id>/ (resumable).
    Cache {
        #[command(flatten)]
        m: ModelArgs,
        #[arg(long)]
        data: PathBuf,
        /// Image features to encode (default: all of the dataset's).
        #[arg(long, value_delimiter = ',')]
        views: Vec<String>,
        #[arg(long, default_value_t = 16)]
        tokens: usize,
        /// Frames per forward.
        #[arg(long, default_value_t = 16)]
        batch: usize,
    },
}

#[derive(Subcommand)]
enum ModelCmd {
    /// Parameter counts of a preset (tiny, small, paper) or a model YAML, without allocating weights.
    Info {
        #[arg(long, default_value = "small")]
        preset: String,
        /// Also list every parameter name and shape (the checkpoint keys).
        #[arg(long)]
        keys: bool,
    },
    /// The privileged head (`data.privileged`) on another dataset: per task and value its RMSE, the
    /// training-mean predictor's, and the mean 3-D error of each position (a held-out probe).
    Probe {
        #[arg(long)]
        run: PathBuf,
        /// A dataset recorded with the run's privileged feature (a held-out seed).
        #[arg(long)]
        data: PathBuf,
        /// Probe every N-th frame.
        #[arg(long, default_value_t = 1)]
        every: usize,
        #[arg(long, default_value_t = 64)]
        batch: usize,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Predicted vs true future frames at the gate's frames of one demonstration (a stage-2 run with a pixel head).
    Future {
        #[arg(long)]
        run: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[arg(long, default_value_t = 20)]
        episode: usize,
        #[arg(long, default_value_t = 6)]
        rows: usize,
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Memory-bank retrieval (coarse-to-fine and nearest) over random banks; `--dump` feeds the faiss script.
    Retrieval {
        #[arg(long, value_delimiter = ',', default_value = "100000,1000000")]
        entries: Vec<usize>,
        #[arg(long, default_value_t = 512)]
        dim: usize,
        #[arg(long, default_value_t = 20)]
        queries: usize,
        #[arg(long)]
        dump: Option<PathBuf>,
    },
    /// V-JEPA 2 encoder throughput (images/s per view) at batch 1 and 8.
    Encode {
        #[arg(long, default_value = "small")]
        preset: String,
        #[arg(long, default_value_t = 11)]
        reps: usize,
    },
    /// Per-control-step latency of a deploy graph through dora vs its operators called in one process.
    Step {
        #[arg(long, default_value = "graphs/deploy/metaworld.yml")]
        graph: PathBuf,
        /// Run directory; default: the graph's CHECKPOINT.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        #[arg(long, default_value = "button-press-topdown")]
        task: String,
        #[arg(long, default_value_t = 2)]
        episodes: usize,
        #[arg(long, default_value_t = 60)]
        max_steps: usize,
        #[arg(long)]
        json: Option<PathBuf>,
        /// Env override for every node that has the key (as for `unimpa eval`).
        #[arg(long)]
        set: Vec<String>,
    },
    /// Batch assembly (gather + augmentation) for a training config against one training step.
    Loader {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        data: PathBuf,
        /// Config overrides, as `unimpa train --set`.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
        #[arg(long, default_value_t = 50)]
        batches: usize,
        /// Training steps to time (0 = the loader only).
        #[arg(long, default_value_t = 10)]
        steps: usize,
    },
    /// Cached 10-step sampling vs one uncached forward vs naive recompute.
    Denoise {
        #[arg(long, default_value = "small")]
        preset: String,
        #[arg(long, default_value_t = 11)]
        reps: usize,
    },
    /// One training step (fwd + bwd + AdamW) of the real policy, fused kernels vs composed ops
    /// (vs PyTorch with --reference: benches/pytorch_reference.py).
    TrainStep {
        /// small / tiny: full UniMPA (unimpa-small / unimpa-tiny); baseline-small / baseline-tiny: the pi0.5-style baseline
        #[arg(long, default_value = "small")]
        preset: String,
        #[arg(long, default_value_t = 32)]
        batch: usize,
        #[arg(long, default_value_t = 7)]
        reps: usize,
        #[arg(long)]
        reference: Option<PathBuf>,
        #[arg(long)]
        json: Option<PathBuf>,
        /// Write the weights, inputs and expected numbers for `benches/pytorch_reference.py --parity DIR`, then exit.
        #[arg(long)]
        export: Option<PathBuf>,
        /// Also time the step with the batch split over this many threads (`train.workers`, what `unimpa train` runs); 1: not
        #[arg(long, default_value_t = 2)]
        workers: usize,
    },
    /// One plan at batch 1 (prefix + World Expert + Euler steps), fused kernels vs composed ops.
    Infer {
        #[arg(long, default_value = "small")]
        preset: String,
        #[arg(long, default_value_t = 15)]
        reps: usize,
        #[arg(long)]
        reference: Option<PathBuf>,
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum ExperimentCmd {
    /// Train and evaluate rows (files or directories of row files) per training seed;
    /// every step is skipped when its output exists, so an interrupted run resumes.
    Run {
        #[arg(required = true, num_args = 1..)]
        paths: Vec<PathBuf>,
        #[arg(long, default_value = "small")]
        preset: String,
        /// Training seeds per row
        #[arg(long, default_value_t = 3)]
        seeds: u64,
        /// Closed-loop episodes per task
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        /// Where <table>.json and the work directory go
        #[arg(long, default_value = "results")]
        results: PathBuf,
        /// Override the stage-2 schedule length (train.steps), e.g. for a smoke run
        #[arg(long)]
        train_steps: Option<usize>,
    },
    /// Markdown tables (rows = variants, columns = tasks + average, the paper's LIBERO numbers
    /// alongside) and bar charts from <results>/*.json.
    Report {
        #[arg(long, default_value = "results")]
        results: PathBuf,
        #[arg(long, default_value = "results/REPORT.md")]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
enum GraphCmd {
    /// Check graphs against their nodes' port schemas (exit 0 when every file checks).
    Check {
        #[arg(required = true)]
        graphs: Vec<PathBuf>,
        /// Treat warnings as errors.
        #[arg(long)]
        strict: bool,
    },
    /// Print the port schema of a built-in operator.
    Schema { operator: String },
}

#[derive(Subcommand)]
enum DataCmd {
    /// Record scripted-expert demonstrations in Meta-World as a LeRobot v3.0 dataset.
    Generate(data::GenerateArgs),
    /// Print episodes, frames, tasks and features of a dataset.
    Info {
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Write the episodes of several datasets (same features, fps and robot) as one new
    /// dataset, in the order given; images are copied as their PNG bytes.
    Merge {
        /// The datasets, in order (at least two).
        #[arg(required = true, num_args = 2..)]
        inputs: Vec<PathBuf>,
        #[arg(long)]
        out: PathBuf,
    },
    /// Write the first N episodes of each task of a dataset as a new dataset (what
    /// `data.episodes_per_task: N` trains on, with its own statistics).
    Subset {
        dir: PathBuf,
        #[arg(long)]
        episodes_per_task: usize,
        #[arg(long)]
        out: PathBuf,
    },
}

fn main() -> anyhow::Result<()> {
    unimpa_msg::init_cpu_threads();
    unimpa_msg::node::init_tracing();
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Experiment { cmd: ExperimentCmd::Run { paths, preset, seeds, episodes, results, train_steps } } => {
            unimpa::experiment::run(&unimpa::experiment::RunArgs { paths, preset, seeds, episodes, results, train_steps })
        }
        Cmd::Experiment { cmd: ExperimentCmd::Report { results, out } } => unimpa::experiment::report(&results, &out),
        Cmd::Graph { cmd: GraphCmd::Check { graphs, strict } } => {
            let reg = graph::Registry::builtin();
            let (mut errors, mut warnings) = (0, 0);
            for g in &graphs {
                let diags = graph::check_file(g, &reg);
                for d in &diags {
                    eprintln!("{d}");
                }
                let e = diags.iter().filter(|d| d.level == graph::Level::Error).count();
                let w = diags.len() - e;
                errors += e;
                warnings += w;
                if e == 0 {
                    println!("ok: {} ({w} warning(s))", g.display());
                }
            }
            if errors > 0 || (strict && warnings > 0) {
                eprintln!("{errors} error(s), {warnings} warning(s) in {} file(s)", graphs.len());
                std::process::exit(1);
            }
            Ok(())
        }
        Cmd::Graph { cmd: GraphCmd::Schema { operator } } => {
            let reg = graph::Registry::builtin();
            let (s, _) = reg
                .lookup(&operator, std::path::Path::new("."))
                .map_err(|e| anyhow::anyhow!(e))?
                .with_context(|| format!("no built-in operator '{operator}' (have: {})", reg.names().join(", ")))?;
            print!("{}", s.to_yaml());
            Ok(())
        }
        Cmd::Data { cmd: DataCmd::Generate(args) } => data::generate(&args),
        Cmd::Curve { run, out } => eval::curve(&run, out.as_deref()),
        Cmd::Soak { graph, checkpoint, tasks, episodes, seed, bank, every, warmup, mut set, out } => {
            set.insert(0, "GROW=1".into());
            let eval =
                eval::EvalArgs { graph, checkpoint: Some(checkpoint), tasks, episodes, seed, max_steps: None, json: None, set };
            unimpa::soak::soak(&unimpa::soak::SoakArgs { eval, every_s: every, warmup_s: warmup, bank: Some(bank), out })
                .map(|_| ())
        }
        Cmd::Fuzz { target, cases, seed, start, crashes, json } => {
            let targets: Vec<String> =
                if target.is_empty() { unimpa::fuzz::TARGETS.iter().map(|s| s.to_string()).collect() } else { target };
            let repo = std::env::current_dir()?;
            let work = tempfile_dir("unimpa-fuzz")?;
            let mut reports = Vec::new();
            for t in &targets {
                let r = unimpa::fuzz::run_target(t, cases, seed, start, &repo, &work, crashes.as_deref())?;
                for (i, m) in &r.first_panics {
                    eprintln!("{t}: case {i} panicked: {m}");
                }
                reports.push(r);
            }
            let _ = std::fs::remove_dir_all(&work);
            print!("{}", unimpa::fuzz::table(&reports));
            if let Some(p) = json {
                std::fs::write(&p, serde_json::to_string_pretty(&reports)?).with_context(|| p.display().to_string())?;
            }
            let panics: u64 = reports.iter().map(|r| r.panics).sum();
            if panics > 0 {
                anyhow::bail!("{panics} panicking inputs (rerun one with --start CASE --cases 1 --target T)");
            }
            Ok(())
        }
        Cmd::Eval { graph, checkpoint, tasks, episodes, seed, max_steps, json, mut set, perturb, perturb_strength, video } => {
            if let Some(dir) = video {
                std::fs::create_dir_all(&dir).with_context(|| format!("--video {}: cannot create it", dir.display()))?;
                let abs = std::path::absolute(&dir).with_context(|| format!("--video {}", dir.display()))?;
                set.push(format!("VIDEO_DIR={}", abs.display()));
            }
            if let Some(p) = perturb {
                set.push(format!("PERTURB={p}"));
            }
            if let Some(s) = perturb_strength {
                set.push(format!("PERTURB_STRENGTH={s}"));
            }
            eval::eval(&eval::EvalArgs { graph, checkpoint, tasks, episodes, seed, max_steps, json, set }).map(|_| ())
        }
        Cmd::Train { what: None, args } => {
            let (c, d, o) = args.paths()?;
            policy::train(c, d, o, args.steps, args.until, &args.set)
        }
        Cmd::Train { what: Some(TrainCmd::Vjepa { args }), .. } => {
            let (c, d, o) = args.paths()?;
            args.no_set("train vjepa")?;
            vjepa::train(c, d, o, args.steps, args.until)
        }
        Cmd::Train { what: Some(TrainCmd::Memory { args, bank }), .. } => {
            let (c, d, o) = args.paths()?;
            args.no_set("train memory")?;
            unimpa::memory::train(c, d, o, args.steps, args.until, bank.as_deref())
        }
        Cmd::Memory { cmd: MemoryCmd::DeployBank { bank, out } } => {
            let full = unimpa_model::bank::Bank::open(&bank)?;
            let d = full.export_action_side(&out)?;
            let size = |p: &std::path::Path| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0);
            println!(
                "wrote {}: {} entries of {} episodes without the visual side ({:.1} MB, from {:.1} MB)",
                out.display(),
                d.len(),
                d.episode_ids().len(),
                size(&out) as f64 / 1e6,
                size(&bank) as f64 / 1e6
            );
            Ok(())
        }
        Cmd::Memory { cmd: MemoryCmd::Bank { run, data, out, all, no_temporal, episode_offset } } => {
            unimpa::memory::bank(&run, &data, &out, all, no_temporal, episode_offset)
        }
        Cmd::Gate { cmd: GateCmd::Stats { data, view, chunk, horizon, eta_lat, eta_p, eta_r, eta_g, json, plot } } => {
            let th = unimpa_model::trigger::Thresholds { eta_lat, eta_p, eta_r, eta_g, eta_q: 0.0 };
            let (json, plot) = (json.as_deref(), plot.as_deref());
            unimpa::gate::stats(&unimpa::gate::StatsArgs { data: &data, view: &view, chunk, horizon, th, json, plot })
        }
        Cmd::Memory { cmd: MemoryCmd::Priors { run, bank, data, out, retrieval, no_proposer } } => {
            unimpa::memory::priors(&run, &bank, &data, out.as_deref(), &retrieval, !no_proposer)
        }
        Cmd::Memory { cmd: MemoryCmd::Info { preset } } => unimpa::memory::info(&preset),
        Cmd::Memory { cmd: MemoryCmd::Eval { run, data, out } } => {
            let mut runs = Vec::new();
            for r in &run {
                let (name, rest) = r.split_once('=').with_context(|| format!("--run {r}: expected NAME=RUN_DIR:BANK_FILE"))?;
                let (dir, bank) = rest.rsplit_once(':').with_context(|| format!("--run {r}: expected NAME=RUN_DIR:BANK_FILE"))?;
                runs.push((name.to_string(), PathBuf::from(dir), PathBuf::from(bank)));
            }
            unimpa::memory::eval(&runs, &data, &out)
        }
        Cmd::Vjepa { cmd: VjepaCmd::Encode { m, image, pixels, tokens, out } } => {
            vjepa::encode(&m.model, m.config.as_deref(), &image, pixels.as_deref(), tokens, &out)
        }
        Cmd::Vjepa { cmd: VjepaCmd::Cache { m, data, views, tokens, batch } } => {
            vjepa::cache(&m.model, m.config.as_deref(), &data, &views, tokens, batch)
        }
        Cmd::Bench { cmd: BenchCmd::Encode { preset, reps } } => vjepa::bench_encode(&preset, reps),
        Cmd::Bench { cmd: BenchCmd::Retrieval { entries, dim, queries, dump } } => {
            unimpa::memory::bench_retrieval(&entries, dim, queries, dump.as_deref())
        }
        Cmd::Vjepa { cmd: VjepaCmd::Info { preset, keys } } => vjepa::info(&preset, keys),
        Cmd::Vjepa { cmd: VjepaCmd::Probe { m, data, view, state, json } } => {
            vjepa::probe(&m.model, m.config.as_deref(), &data, &view, &state, json.as_deref())
        }
        Cmd::Model { cmd: ModelCmd::Info { preset, keys } } => policy::model_info(&preset, keys),
        Cmd::Model { cmd: ModelCmd::Probe { run, data, every, batch, json } } => {
            unimpa::probe::probe(&run, &data, every, batch, json.as_deref())
        }
        Cmd::Model { cmd: ModelCmd::Future { run, data, episode, rows, out } } => {
            unimpa::future::future(&run, &data, episode, rows, &out)
        }
        Cmd::Bench { cmd: BenchCmd::Loader { config, data, set, batches, steps } } => {
            policy::bench_loader(&config, &data, &set, batches, steps)
        }
        Cmd::Bench { cmd: BenchCmd::Denoise { preset, reps } } => policy::bench_denoise(&preset, reps),
        Cmd::Bench { cmd: BenchCmd::TrainStep { preset, batch, reps, reference, json, export, workers } } => {
            let a = bench_model::BenchModelArgs { preset, batch, reps, reference, json, export, workers };
            bench_model::run(bench_model::Kind::TrainStep, &a)
        }
        Cmd::Bench { cmd: BenchCmd::Infer { preset, reps, reference, json } } => {
            let a = bench_model::BenchModelArgs { preset, batch: 1, reps, reference, json, export: None, workers: 1 };
            bench_model::run(bench_model::Kind::Infer, &a)
        }
        Cmd::Bench { cmd: BenchCmd::Step { graph, checkpoint, task, episodes, max_steps, json, set } } => {
            let a = unimpa::bench_step::BenchStepArgs { graph, checkpoint, task, episodes, max_steps, json, set };
            unimpa::bench_step::bench_step(&a)
        }
        Cmd::Data { cmd: DataCmd::Merge { inputs, out } } => data::merge(&inputs, &out),
        Cmd::Data { cmd: DataCmd::Subset { dir, episodes_per_task, out } } => data::subset(&dir, episodes_per_task, &out),
        Cmd::Data { cmd: DataCmd::Info { dir, json } } => {
            let ds = unimpa_datasets::LeRobotDataset::open(&dir)?;
            if json {
                println!("{}", serde_json::to_string_pretty(&data::info_json(&ds))?);
            } else {
                data::print_info(&ds);
            }
            Ok(())
        }
    }
}

/// A fresh scratch directory under the system's temporary directory, named after this process.
fn tempfile_dir(name: &str) -> anyhow::Result<PathBuf> {
    let d = std::env::temp_dir().join(format!("{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
    Ok(d)
}
