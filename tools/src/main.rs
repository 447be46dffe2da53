//! `trajgraph`: the command line of the trajgraph engine.

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use trajgraph::config::ConfigFile;
use trajgraph::graph::Graph;
use trajgraph::tensorfile::write_atomic;
use trajgraph::weights::Weights;
use trajgraph_core::format::Dtype;
use trajgraph_tools::{convert, inspect};

#[derive(Parser)]
#[command(name = "trajgraph", version, about = "trajgraph: trajectory prediction engine tools")]
struct Cli {
    #[command(subcommand)]
    cmd: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum DtypeArg {
    F32,
    F16,
    Bf16,
}

#[derive(Subcommand)]
enum Command {
    /// Convert a checkpoint (PyTorch .pt zip or .safetensors) into an engine weight file (.tgw).
    Convert {
        /// The checkpoint: a state dict saved by torch.save (zip format) or safetensors.
        checkpoint: PathBuf,
        /// The model configuration the checkpoint was trained with.
        #[arg(long)]
        config: PathBuf,
        /// Output weight file.
        #[arg(short, long)]
        output: PathBuf,
        /// Storage dtype of the weights (the engine computes in f32).
        #[arg(long, value_enum, default_value = "f32")]
        dtype: DtypeArg,
    },
    /// Print a weight file's configuration, tensor table, sizes and checksum, and whether it validates.
    Inspect {
        /// A .tgw weight file.
        file: PathBuf,
    },
    /// Validate a model configuration and print what it implies.
    Config {
        /// The JSON model configuration.
        config: PathBuf,
    },
    /// Graph interchange files.
    Graph {
        #[command(subcommand)]
        cmd: GraphCommand,
    },
}

#[derive(Subcommand)]
enum GraphCommand {
    /// Validate a graph file against a configuration and print node and edge counts.
    Inspect {
        /// The graph file (safetensors).
        graph: PathBuf,
        /// The model configuration the graph was built for.
        #[arg(long)]
        config: PathBuf,
    },
}

fn load_config(path: &Path) -> Result<ConfigFile> {
    ConfigFile::load(path).with_context(|| format!("loading {}", path.display()))
}

fn cmd_convert(checkpoint: &Path, config: &Path, output: &Path, dtype: DtypeArg) -> Result<()> {
    let cfg = load_config(config)?;
    let bytes = std::fs::read(checkpoint).with_context(|| format!("reading {}", checkpoint.display()))?;
    let dtype = match dtype {
        DtypeArg::F32 => Dtype::F32,
        DtypeArg::F16 => Dtype::F16,
        DtypeArg::Bf16 => Dtype::Bf16,
    };
    // A progress bar for checkpoints large enough to take a noticeable time, on a terminal only.
    let show = std::io::stderr().is_terminal() && bytes.len() > 8 << 20;
    let mut last = usize::MAX;
    let mut progress = |done: usize, total: usize| {
        let pct = done * 100 / total.max(1);
        if show && pct != last {
            last = pct;
            let bar = "#".repeat(pct / 4);
            eprint!("\rconverting [{bar:<25}] {pct:3}% ({done}/{total} tensors)");
            let _ = std::io::stderr().flush();
        }
    };
    let out = convert::convert(&bytes, &cfg, dtype, &convert::Limits::default(), &mut progress)
        .with_context(|| format!("converting {}", checkpoint.display()))?;
    if show {
        eprintln!();
    }
    // Validate what we are about to write, exactly as the engine will read it.
    let w = Weights::from_bytes(&out).context("the converted file does not validate (a converter bug)")?;
    write_atomic(output, &out).with_context(|| format!("writing {}", output.display()))?;
    println!(
        "{}: {} tensors, {} bytes, {}, checksum {:016x}",
        output.display(),
        w.len(),
        out.len(),
        dtype.name(),
        w.checksum()
    );
    Ok(())
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Command::Convert { checkpoint, config, output, dtype } => cmd_convert(&checkpoint, &config, &output, dtype)?,
        Command::Inspect { file } => {
            let bytes = std::fs::read(&file).with_context(|| format!("reading {}", file.display()))?;
            let (report, valid) = inspect::weights_report(&bytes);
            print!("{report}");
            if !valid {
                bail!("{} does not validate", file.display());
            }
        }
        Command::Config { config } => print!("{}", inspect::config_summary(&load_config(&config)?)),
        Command::Graph { cmd: GraphCommand::Inspect { graph, config } } => {
            let cfg = load_config(&config)?;
            let g = Graph::read(&graph, &cfg.config).with_context(|| format!("reading {}", graph.display()))?;
            print!("{}", inspect::graph_summary(&cfg, &g));
        }
    }
    Ok(())
}
