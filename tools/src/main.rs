//! `trajgraph`: the command line of the trajgraph engine.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

mod inspect;

#[derive(Parser)]
#[command(name = "trajgraph", version, about = "trajgraph: trajectory prediction engine tools")]
struct Cli {
    #[command(subcommand)]
    cmd: Command,
}

#[derive(Subcommand)]
enum Command {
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

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Command::Config { config } => {
            let cfg = trajgraph::config::ConfigFile::load(&config).with_context(|| format!("loading {}", config.display()))?;
            print!("{}", inspect::config_summary(&cfg));
        }
        Command::Graph { cmd: GraphCommand::Inspect { graph, config } } => {
            let cfg = trajgraph::config::ConfigFile::load(&config).with_context(|| format!("loading {}", config.display()))?;
            let g = trajgraph::graph::Graph::read(&graph, &cfg.config).with_context(|| format!("reading {}", graph.display()))?;
            print!("{}", inspect::graph_summary(&cfg, &g));
        }
    }
    Ok(())
}
