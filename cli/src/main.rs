use anyhow::Context;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use unimpa::{data, graph};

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
    /// LeRobot datasets.
    Data {
        #[command(subcommand)]
        cmd: DataCmd,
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
    Generate {
        #[arg(long, default_value = data::DEFAULT_TASKS)]
        tasks: String,
        #[arg(long, default_value_t = 10)]
        episodes_per_task: usize,
        #[arg(long, default_value_t = 128)]
        image_size: usize,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long, default_value_t = 200)]
        max_steps: usize,
        /// Graph to run (default: the built-in graphs/data/generate.yml).
        #[arg(long)]
        graph: Option<PathBuf>,
    },
    /// Print episodes, frames, tasks and features of a dataset.
    Info {
        dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
}

fn main() -> anyhow::Result<()> {
    unimpa_msg::node::init_tracing();
    let cli = Cli::parse();
    match cli.cmd {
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
        Cmd::Data { cmd: DataCmd::Generate { tasks, episodes_per_task, image_size, out, seed, max_steps, graph } } => {
            data::generate(&data::GenerateArgs { tasks, episodes_per_task, image_size, out, seed, max_steps, graph })
        }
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
