//! `trajgraph`: the command line of the trajgraph engine.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand, ValueEnum};
use trajgraph::backend::Backend;
use trajgraph::config::ConfigFile;
use trajgraph::cpu::GemmKind;
use trajgraph::engine::{capacity_for, graph_input, Engine};
use trajgraph::graph::Graph;
use trajgraph::ranking::Ranking;
use trajgraph::tensorfile::write_atomic;
use trajgraph::timing::{StageTimer, STAGES};
use trajgraph::weights::Weights;
use trajgraph_core::format::Dtype;
use trajgraph_tools::output::{output_file, Intermediates};
use trajgraph_tools::{convert, inspect};

/// `print!` that returns an error instead of panicking when stdout is closed (`trajgraph inspect x | head -1`
/// panicked with "failed printing to stdout"); `main` ends quietly on a broken pipe, as `cat` does.
macro_rules! out {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($t)*)?
    }};
}

/// `println!` as [`out!`].
macro_rules! outln {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($t)*)?
    }};
}

mod dataset;
mod inputs;
mod mapcmd;
mod predict;
mod progress;
mod scenecmd;

use inputs::{CONFIG_HELP, MAP_HELP, ORIGIN_HELP};

#[derive(Parser)]
#[command(
    name = "trajgraph",
    version,
    about = "trajgraph: trajectory prediction engine tools"
)]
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
        /// The model configuration the checkpoint was trained with (JSON, or a .tgw whose configuration to use).
        #[arg(long)]
        config: PathBuf,
        /// Output weight file.
        #[arg(short, long)]
        output: PathBuf,
        /// Storage dtype of the weights (the engine computes in f32).
        #[arg(long, value_enum, default_value = "f32")]
        dtype: DtypeArg,
        #[command(flatten)]
        keys: KeyArgs,
    },
    /// Summarise a weight file (model, variant, sizes, fingerprint, whether it validates; then its configuration and
    /// tensor table), or list a checkpoint's tensors (.pt or .safetensors) without converting it.
    Inspect {
        /// A weight file (.tgw) or a checkpoint (.pt, .safetensors).
        file: PathBuf,
        /// Print JSON instead (schema in docs/cli-json.md).
        #[arg(long)]
        json: bool,
    },
    /// Run the engine on one graph file and write the predictions (the reference's output layout).
    Forward {
        /// The engine weight file.
        #[arg(long)]
        weights: PathBuf,
        /// A graph interchange file built for the weights' configuration.
        #[arg(long)]
        graph: PathBuf,
        /// Output file (safetensors).
        #[arg(short, long)]
        output: PathBuf,
        /// Also store every intermediate stage tensor (stage.*), for parity debugging (cpu backend).
        #[arg(long)]
        intermediates: bool,
        /// Matrix-product kernel (default: the fastest this CPU supports).
        #[arg(long)]
        kernels: Option<String>,
        #[command(flatten)]
        backend: BackendArg,
    },
    /// Time the engine on one graph file: warm-up, then median, p99 and max per stage and end to end.
    Bench {
        /// The engine weight file (.tgw).
        #[arg(long)]
        weights: PathBuf,
        /// A graph file (safetensors) built for the weights' configuration (`graph build` or `graph synth`).
        #[arg(long)]
        graph: PathBuf,
        /// Timed runs after the warm-up (at least 1).
        #[arg(long, default_value = "20", value_parser = clap::value_parser!(u64).range(1..))]
        runs: u64,
        /// Print JSON instead of a table (schema in docs/cli-json.md).
        #[arg(long)]
        json: bool,
        /// Matrix-product kernel (default: the fastest this CPU supports).
        #[arg(long)]
        kernels: Option<String>,
        /// 2: a helper thread computes the second part of each large product and GATv2 aggregation
        /// (`Engine::split_rows`, bit-identical to 1).
        #[arg(long, default_value = "1", value_parser = clap::value_parser!(u64).range(1..=2))]
        threads: u64,
        #[command(flatten)]
        backend: BackendArg,
        /// With --backend wgpu: also run each device kernel launch alone and print the time per kernel.
        #[arg(long)]
        kernel_times: bool,
    },
    /// Measure the matrix-product kernels on the model's shapes against this core's FMA peak.
    BenchKernels {
        /// Model configuration whose shapes to measure, JSON or .tgw (default: the paper-sized one).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// The memory one forward pass needs at a capacity (the arena a no_std build reserves; formula in
    /// no_std_core/src/model/footprint.rs), and what the std engine allocates for it.
    Plan {
        #[arg(long, help = CONFIG_HELP, alias = "weights")]
        config: PathBuf,
        /// Most agents per type (road-bound and non-road-bound each).
        #[arg(long, default_value_t = 64)]
        agents: u32,
        /// Most map segments in one graph.
        #[arg(long, default_value_t = 1500)]
        segments: u32,
        /// Most i-th successors of a segment (bounds the map relations; the map pack knows its own).
        #[arg(long, default_value_t = 2)]
        fanout: u32,
        /// Most segments of one anchor path (bounds the anchor relations).
        #[arg(long, default_value_t = 60)]
        anchor_segments: u32,
    },
    /// Validate a model configuration and print what it implies.
    Config {
        /// The model configuration: JSON, or a weight file (.tgw) whose stored configuration to check.
        config: PathBuf,
        /// Print the configuration's field description instead (JSON: every field's path, type and range, the
        /// ranges evaluated for this configuration), the list the JSON loader, the weight-file record and the
        /// validation share.
        #[arg(long)]
        fields: bool,
    },
    /// Lanelet2 maps.
    Map {
        #[command(subcommand)]
        cmd: MapCommand,
    },
    /// Anchor paths of a pose (matched to lanelets as lanelet2anchors does) or of a start lanelet.
    Anchors {
        #[arg(long, help = MAP_HELP)]
        map: PathBuf,
        #[arg(long, help = ORIGIN_HELP, allow_hyphen_values = true)]
        origin: Option<String>,
        /// X,Y,YAW in the map frame.
        #[arg(long, allow_hyphen_values = true)]
        pose: Option<String>,
        /// Vehicle size LENGTH,WIDTH for the matching hull.
        #[arg(long, default_value = "4.5,1.9")]
        size: String,
        /// A JSON file with many poses: [[x, y, yaw, length, width], ...].
        #[arg(long)]
        poses: Option<PathBuf>,
        /// A start lanelet id instead of a pose.
        #[arg(long)]
        lanelet: Option<i64>,
        /// Path length in metres (default: the configuration's, 100 m for the paper).
        #[arg(long)]
        length: Option<f64>,
        /// Take the anchor parameters from this model configuration, JSON or .tgw (default: the paper's).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Print JSON instead of text (schema in docs/cli-json.md).
        #[arg(long)]
        json: bool,
        /// Write to this file instead of standard output.
        #[arg(short, long)]
        output: Option<PathBuf>,
    },
    /// Simulate traffic on a map (IDM car following along routes, lane changes, turns; pedestrians and cyclists
    /// on their lanelets); writes an INTERACTION-layout track file.
    Simulate {
        #[arg(long, help = MAP_HELP)]
        map: PathBuf,
        #[arg(long, help = ORIGIN_HELP, allow_hyphen_values = true)]
        origin: Option<String>,
        /// Vehicles kept in the area.
        #[arg(long, default_value = "20")]
        vehicles: usize,
        /// Pedestrians kept in the area.
        #[arg(long, default_value = "8")]
        pedestrians: usize,
        /// Cyclists kept in the area.
        #[arg(long, default_value = "2")]
        cyclists: usize,
        /// Random seed (the same seed and map give the same traffic).
        #[arg(long, default_value = "1")]
        seed: u64,
        /// Centre of the area the agents start in, X,Y in the map frame (default: the point of a vehicle lane
        /// nearest the map's centre).
        #[arg(long, allow_hyphen_values = true)]
        center: Option<String>,
        /// Radius of that area, metres.
        #[arg(long, default_value = "60")]
        radius: f64,
        /// Seconds of traffic.
        #[arg(long, default_value = "10")]
        duration: f64,
        /// Frames per second.
        #[arg(long, default_value = "10")]
        rate: f64,
        /// Output track file (CSV, INTERACTION layout).
        #[arg(short, long)]
        output: PathBuf,
    },
    /// Predict the agents of a track file at one frame (summary, JSON, PNG/SVG picture), or stream a whole file
    /// frame by frame and print latencies. `--demo` runs the bundled scene with the shipped weights.
    Predict {
        /// The bundled demo: weights/demo.tgw on weights/demo-map.osm with weights/demo-tracks.csv.
        #[arg(long)]
        demo: bool,
        #[arg(long, required_unless_present = "demo", help = MAP_HELP)]
        map: Option<PathBuf>,
        #[arg(long, help = ORIGIN_HELP, allow_hyphen_values = true)]
        origin: Option<String>,
        /// The engine weight file (.tgw, from `trajgraph convert`).
        #[arg(long, required_unless_present = "demo")]
        weights: Option<PathBuf>,
        /// Track file(s) of one recording, comma-separated (vehicle_tracks_000.csv,pedestrian_tracks_000.csv).
        /// With --stream, repeat --tracks to stream several recordings of the map one after the other (the
        /// predictor is reset between them, as for a new drive; the statistics pool every frame).
        #[arg(long, required_unless_present = "demo")]
        tracks: Vec<PathBuf>,
        /// The frame to predict from: its timestamp in milliseconds, as in the track file's timestamp_ms column
        /// (the library's Predictor takes microseconds).
        #[arg(long)]
        at: Option<i64>,
        /// Every frame of the track file in order through the predictor, printing min/p50/p99/p99.9/max latency
        /// per stage (the first, cold frame apart).
        #[arg(long)]
        stream: bool,
        #[command(flatten)]
        capacity: Capacity,
        /// Write the forecasts (with --at) or the latency statistics (with --stream) as JSON to this file
        /// (schemas in docs/cli-json.md).
        #[arg(long)]
        json: Option<PathBuf>,
        /// Draw the map, histories, forecasts and anchors to this PNG file.
        #[arg(long)]
        png: Option<PathBuf>,
        /// The same picture as SVG.
        #[arg(long)]
        svg: Option<PathBuf>,
        /// No progress bar (with --stream).
        #[arg(long)]
        quiet: bool,
        /// 2: helper threads take half of each frame's new map patches (models with the map autoencoder) and
        /// part of the network's large matrix products (bit-identical forecasts). 1: the calling thread only.
        #[arg(long, default_value = "1", value_parser = clap::value_parser!(u64).range(1..=2))]
        threads: u64,
        #[command(flatten)]
        backend: BackendArg,
        #[command(flatten)]
        ranking: RankingArg,
    },
    /// minADE_k, minFDE_k, MR_2,k (k = 1, 5, 10) and off-road rate of weight files and a constant-velocity
    /// baseline, on samples built from a track file or written by `dataset build`.
    Eval {
        /// The map, with --tracks (it also gives the drivable mask): a Lanelet2 OSM file (projected with
        /// --origin) or a map pack (.tgm).
        #[arg(long)]
        map: Option<PathBuf>,
        #[arg(long, help = ORIGIN_HELP, allow_hyphen_values = true)]
        origin: Option<String>,
        /// Track files (repeatable; the samples of all of them are pooled); one recording's files comma-separated.
        #[arg(long, requires = "map")]
        tracks: Vec<PathBuf>,
        /// `dataset build` directories instead of --map/--tracks (repeatable; each one's drivable.safetensors
        /// gives its mask).
        #[arg(long, conflicts_with = "tracks")]
        samples: Vec<PathBuf>,
        /// Weight files to compare (repeatable), e.g. trained ablation variants.
        #[arg(long, required = true)]
        weights: Vec<PathBuf>,
        /// Time between samples with --tracks, ms.
        #[arg(long, default_value = "500")]
        every_ms: i64,
        /// Print JSON instead of a table (schema in docs/cli-json.md).
        #[arg(long)]
        json: bool,
        /// Per-agent metrics and mode orders (JSON), for comparison with the reference's evaluation.
        #[arg(long)]
        details: Option<PathBuf>,
        #[command(flatten)]
        capacity: Capacity,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        #[command(flatten)]
        ranking: RankingArg,
    },
    /// Training and evaluation samples.
    Dataset {
        #[command(subcommand)]
        cmd: DatasetCommand,
    },
    /// Graph interchange files.
    Graph {
        #[command(subcommand)]
        cmd: GraphCommand,
    },
}

#[derive(Subcommand)]
enum MapCommand {
    /// Compile a Lanelet2 OSM map into a map pack (.tgm): lanelets, centre lines, the vehicle routing graph, map
    /// segments with a spatial index, and the raster-layer primitives.
    Compile {
        /// The OSM file.
        osm: PathBuf,
        /// Output map pack.
        #[arg(short, long)]
        output: PathBuf,
        /// Origin LAT,LON of the local frame (UTM projection), default 49,8.4 as every other command's (the
        /// Lanelet2 example map's and `map synth`'s; INTERACTION maps use 0,0); `local`: the nodes' local_x/local_y
        /// tags instead.
        #[arg(long, allow_hyphen_values = true)]
        origin: Option<String>,
        /// Model configuration (.json) or weights (.tgw) whose anchor settings the stored anchor table uses
        /// (default: the paper configuration's).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Print a map pack's counts and extents; with --json every lanelet with its centre line, length and routing
    /// relations (docs/maps.md has the schema).
    Inspect {
        /// The map: a map pack (.tgm) or a Lanelet2 OSM file (projected with --origin).
        pack: PathBuf,
        #[arg(long, help = ORIGIN_HELP, allow_hyphen_values = true)]
        origin: Option<String>,
        /// Every lanelet as JSON instead of the summary.
        #[arg(long)]
        json: bool,
        /// Write to this file instead of standard output.
        #[arg(short, long)]
        output: Option<PathBuf>,
    },
    /// Draw a map as PNG or SVG (by the output's extension).
    Render {
        /// The map: a map pack (.tgm) or a Lanelet2 OSM file (projected with --origin).
        pack: PathBuf,
        #[arg(long, help = ORIGIN_HELP, allow_hyphen_values = true)]
        origin: Option<String>,
        /// The picture to write (.png or .svg).
        #[arg(short, long)]
        output: PathBuf,
        /// Draw the ten raster layers as a labelled image grid instead of the map (PNG only).
        #[arg(long)]
        layers: bool,
        /// Width of the picture in pixels (PNG).
        #[arg(long, default_value = "1600")]
        width: usize,
    },
    /// Write a procedural Lanelet2 map (valid OSM that the lanelet2 package loads).
    Synth {
        /// intersection, t-junction, roundabout or highway-merge.
        #[arg(long)]
        kind: String,
        /// Random seed (lane counts, angles, radii).
        #[arg(long, default_value = "1")]
        seed: u64,
        /// Origin the map is placed at, LAT,LON (default 49,8.4).
        #[arg(long, allow_hyphen_values = true)]
        origin: Option<String>,
        /// Output OSM file.
        #[arg(short, long)]
        output: PathBuf,
    },
}

/// The frame `predict --demo` predicts from, ms.
const DEMO_AT_MS: i64 = 12000;

/// Where the shipped demo files are: ./weights, and nowhere else (a path baked in at compile time would make a
/// binary copied elsewhere read files its user never named).
fn demo_dir() -> Result<PathBuf> {
    let here = PathBuf::from("weights");
    if here.join("demo.tgw").is_file() {
        return Ok(here);
    }
    bail!(
        "weights/demo.tgw not found in {} (run from the repository root, or name the files: predict --map M \
         --weights W --tracks T --at MS)",
        std::env::current_dir().map(|d| d.display().to_string()).unwrap_or_else(|_| ".".into())
    )
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Samples (2 s history, 6 s future, every 0.5 s) of a track file as graph files with ground truth.
    Build {
        #[arg(long, help = MAP_HELP)]
        map: PathBuf,
        #[arg(long, help = ORIGIN_HELP, allow_hyphen_values = true)]
        origin: Option<String>,
        /// Track file(s) of one recording, comma-separated (vehicle_tracks_000.csv,pedestrian_tracks_000.csv).
        #[arg(long)]
        tracks: PathBuf,
        #[arg(long, help = CONFIG_HELP)]
        config: PathBuf,
        /// Output directory.
        #[arg(short, long)]
        output: PathBuf,
        /// This machine's part, I/N: samples j with j mod N = I.
        #[arg(long, default_value = "0/1")]
        shard: String,
        /// Time between samples, ms.
        #[arg(long, default_value = "500")]
        every_ms: i64,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// Replace the files of an earlier build in the output directory (this shard's, or all of them when the
        /// earlier build had another shard count) instead of refusing the directory.
        #[arg(long)]
        force: bool,
        #[command(flatten)]
        capacity: Capacity,
    },
}

/// The graph builder's capacity, the same for every command that builds graphs from tracks.
#[derive(clap::Args, Clone, Copy)]
struct Capacity {
    /// Most agents per type (road-bound, non-road-bound) in one graph; more are left out, the farthest from the
    /// centre of all agents first (the predictor's policy). Memory grows about with its square.
    #[arg(long, default_value = "64")]
    max_agents: usize,
}

/// How a checkpoint's tensor names become the reference's (docs/weight-format.md, "Bringing a checkpoint").
#[derive(clap::Args, Clone)]
struct KeyArgs {
    /// Remove this prefix from every tensor name that has it, before renaming (repeatable; e.g. `module.` from
    /// DataParallel, `model.` from Lightning).
    #[arg(long)]
    strip_prefix: Vec<String>,
    /// A JSON object {"checkpoint name": "reference name", ...} applied after --strip-prefix.
    #[arg(long)]
    rename: Option<PathBuf>,
}

#[derive(Subcommand)]
enum GraphCommand {
    /// Validate a graph file against a configuration and print node and edge counts.
    Inspect {
        /// The graph file (safetensors).
        graph: PathBuf,
        /// The model configuration the graph was built for (JSON, or a .tgw whose configuration to use).
        #[arg(long)]
        config: PathBuf,
    },
    /// Build the graph of a frame from a track file (INTERACTION CSV layout) and a map pack; every earlier frame
    /// of the history window goes through the history buffer first. Future frames, when present, become the
    /// ground truth (t.gt_xy).
    Build {
        #[arg(long, help = MAP_HELP)]
        map: PathBuf,
        #[arg(long, help = ORIGIN_HELP, allow_hyphen_values = true)]
        origin: Option<String>,
        #[arg(long, help = CONFIG_HELP)]
        config: PathBuf,
        /// Track file(s) of one recording, comma-separated (vehicle_tracks_000.csv,pedestrian_tracks_000.csv).
        #[arg(long)]
        tracks: PathBuf,
        /// The frame's timestamp in milliseconds (the track file's timestamp_ms), which must be in the file.
        #[arg(long)]
        at: i64,
        /// Output graph file (safetensors, the interchange layout of docs/graph-format.md).
        #[arg(short, long)]
        output: PathBuf,
        #[command(flatten)]
        capacity: Capacity,
    },
    /// Draw a graph over its map (PNG): map nodes, edges by relation, agent nodes, anchors.
    Render {
        #[arg(long, help = MAP_HELP)]
        map: PathBuf,
        #[arg(long, help = ORIGIN_HELP, allow_hyphen_values = true)]
        origin: Option<String>,
        #[arg(long, help = CONFIG_HELP)]
        config: PathBuf,
        /// The graph file (safetensors) to draw.
        #[arg(long)]
        graph: PathBuf,
        /// The picture to write (PNG).
        #[arg(short, long)]
        output: PathBuf,
        /// Width of the picture in pixels.
        #[arg(long, default_value = "1400")]
        width: usize,
    },
    /// Write a synthetic graph (lanes, agents, every relation by the config's rules; no map needed) for
    /// benchmarks: the small/typical/capacity scenes are 8/300, 32/1500 and 128/6000 agents/segments.
    Synth {
        #[arg(long, help = CONFIG_HELP)]
        config: PathBuf,
        /// Agents (road-bound and non-road-bound together).
        #[arg(long)]
        agents: usize,
        /// Map segments.
        #[arg(long)]
        segments: usize,
        /// Random seed.
        #[arg(long, default_value = "1")]
        seed: u64,
        /// Output graph file (safetensors).
        #[arg(short, long)]
        output: PathBuf,
    },
}

fn load_config(path: &Path) -> Result<ConfigFile> {
    inputs::load_config(path)
}

fn cmd_convert(
    checkpoint: &Path,
    config: &Path,
    output: &Path,
    dtype: DtypeArg,
    keys: &KeyArgs,
) -> Result<()> {
    let cfg = load_config(config)?;
    let mut key_map = convert::KeyMap {
        strip_prefixes: keys.strip_prefix.clone(),
        ..convert::KeyMap::default()
    };
    if let Some(r) = &keys.rename {
        let bytes = trajgraph::tensorfile::read_capped(r, 16 << 20)
            .with_context(|| format!("reading {}", r.display()))?;
        key_map.renames = serde_json::from_slice(&bytes).with_context(|| {
            format!(
                "{}: expected a JSON object {{\"checkpoint name\": \"reference name\", ...}}",
                r.display()
            )
        })?;
    }
    let bytes = trajgraph::tensorfile::read_capped(checkpoint, convert::MAX_CHECKPOINT_BYTES)
        .with_context(|| format!("reading {}", checkpoint.display()))?;
    let dtype = match dtype {
        DtypeArg::F32 => Dtype::F32,
        DtypeArg::F16 => Dtype::F16,
        DtypeArg::Bf16 => Dtype::Bf16,
    };
    // A progress bar for checkpoints large enough to take a noticeable time (on a terminal only).
    let bar = progress::bar(0, "converting tensors", bytes.len() <= 8 << 20);
    let mut tick = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
    };
    let out = convert::convert(
        &bytes,
        &cfg,
        dtype,
        &convert::Limits::default(),
        &key_map,
        &mut tick,
    )
    .with_context(|| format!("converting {}", checkpoint.display()))?;
    bar.finish_and_clear();
    // Validate what we are about to write, exactly as the engine will read it.
    let w = Weights::from_bytes(&out)
        .context("the converted file does not validate (a converter bug)")?;
    write_atomic(output, &out).with_context(|| format!("writing {}", output.display()))?;
    outln!(
        "{}: {} tensors, {} bytes, {}, checksum {:016x}",
        output.display(),
        w.len(),
        out.len(),
        dtype.name(),
        w.checksum()
    );
    Ok(())
}

fn kernels(arg: &Option<String>) -> Result<GemmKind> {
    match arg {
        None => Ok(GemmKind::detect()),
        Some(s) => {
            let k = GemmKind::parse(s).with_context(|| {
                format!("unknown kernels {s:?} (reference, portable, avx2, avx512)")
            })?;
            if !k.supported() {
                bail!("this CPU does not support the {s} kernels");
            }
            Ok(k)
        }
    }
}

/// `--backend`, for every command that runs the network.
#[derive(clap::Args, Clone, Copy, Debug)]
struct BackendArg {
    /// The executor: cpu, or wgpu (a build with `--features wgpu` and a Vulkan adapter).
    #[arg(long = "backend", default_value = "cpu", value_parser = parse_backend)]
    backend: Backend,
}

/// `--ranking`, for the commands that report or judge ranked modes.
#[derive(clap::Args, Clone, Copy, Debug)]
struct RankingArg {
    /// The order of each agent's modes: probability (descending; the benchmarks' convention), or expected-ade
    /// (rank 1 the mode with the least expected displacement under the network's own mixture, then greedily the
    /// mode that most lowers the expected minimum; docs/predictor.md, "Ranking"). Only the k < K metrics change.
    #[arg(long = "ranking", default_value = "probability", value_parser = parse_ranking)]
    ranking: Ranking,
}

fn parse_ranking(s: &str) -> std::result::Result<Ranking, String> {
    Ranking::from_name(s)
        .ok_or_else(|| format!("unknown ranking {s:?} (probability, expected-ade)"))
}

fn parse_backend(s: &str) -> std::result::Result<Backend, String> {
    Backend::parse(s).ok_or_else(|| format!("unknown backend {s:?} (cpu, wgpu)"))
}

fn load_engine(
    weights: &Path,
    graph: &Path,
    kind: GemmKind,
    backend: Backend,
) -> Result<(Engine, Graph)> {
    let w = inputs::open_weights(weights)?;
    let cfg = *w.config();
    let g = inputs::read_graph(graph, w.config_file())?;
    let cap = capacity_for(&g, &cfg);
    let engine = match backend {
        Backend::Cpu => Engine::with_kernels(w, cap, kind)?,
        Backend::Wgpu => Engine::with_backend(w, cap, backend)?,
    };
    Ok((engine, g))
}

fn cmd_forward(
    weights: &Path,
    graph: &Path,
    output: &Path,
    intermediates: bool,
    kind: GemmKind,
    backend: Backend,
) -> Result<()> {
    if intermediates && backend != Backend::Cpu {
        bail!("--intermediates records the cpu backend's stages; drop it or use --backend cpu");
    }
    let (mut engine, g) = load_engine(weights, graph, kind, backend)?;
    let cfg = *engine.config();
    let name = engine.weights().config_file().name.clone();
    let input = graph_input(&g, &cfg);
    let mut inter = Intermediates::default();
    let file = if intermediates {
        let p = engine.forward_with(&input, &mut inter)?;
        output_file(&p, &cfg, &name, Some(&inter))
    } else {
        let p = engine.forward(&input)?;
        output_file(&p, &cfg, &name, None)
    };
    file.write(output)
        .with_context(|| format!("writing {}", output.display()))?;
    let p = engine.prediction();
    outln!(
        "{}: {} rb and {} nrb agents, {} modes",
        output.display(),
        p.rb.agents,
        p.nrb.agents,
        cfg.num_modes
    );
    Ok(())
}

/// `bench --kernel-times`: each device launch of one frame run alone, summed per kernel.
fn cmd_kernel_times(weights: &Path, graph: &Path, backend: Backend) -> Result<()> {
    let (mut engine, g) = load_engine(weights, graph, GemmKind::detect(), backend)?;
    let cfg = *engine.config();
    let Some(times) = engine.kernel_times(&graph_input(&g, &cfg)) else {
        bail!("--kernel-times times the device kernels of --backend wgpu");
    };
    let times = times?;
    let total: f64 = times.iter().map(|t| t.2).sum();
    outln!(
        "device kernels, each launch run and waited for alone ({:.1} ms in all):",
        total * 1e3
    );
    outln!(
        "{:<12} {:>9} {:>11} {:>7}",
        "kernel",
        "launches",
        "ms",
        "share"
    );
    for (name, n, s) in times.iter().filter(|t| t.1 > 0) {
        outln!(
            "{:<12} {:>9} {:>11.3} {:>6.1}%",
            name,
            n,
            s * 1e3,
            100.0 * s / total.max(1e-12)
        );
    }
    Ok(())
}

fn cmd_bench(
    weights: &Path,
    graph: &Path,
    runs: usize,
    json: bool,
    kind: GemmKind,
    threads: u64,
    backend: Backend,
) -> Result<()> {
    if threads == 2 && backend != Backend::Cpu {
        bail!(
            "--threads 2 splits the cpu backend's products; the {} backend runs on its device",
            backend.name()
        );
    }
    let (mut engine, g) = load_engine(weights, graph, kind, backend)?;
    if threads == 2 {
        engine
            .split_rows()
            .context("starting the row-split helper thread")?;
    }
    let cfg = *engine.config();
    let input = graph_input(&g, &cfg);
    let warmup = 3.min(runs.max(1));
    let mut timer = StageTimer::default();
    for _ in 0..warmup {
        engine.forward_with(&input, &mut timer)?;
    }
    let mut per_stage: Vec<Vec<f64>> = vec![Vec::with_capacity(runs); STAGES.len()];
    let mut total = Vec::with_capacity(runs);
    for _ in 0..runs {
        timer.reset();
        engine.forward_with(&input, &mut timer)?;
        let (stages, t) = timer.seconds();
        for (v, s) in per_stage.iter_mut().zip(stages) {
            v.push(s);
        }
        total.push(t);
    }
    // Notes beside the report: on standard output with it, on standard error when standard output is the JSON.
    let mut notes = Vec::new();
    if threads == 2 {
        let st = engine.split_stats();
        notes.push(format!(
            "two threads: {} jobs split ({} of them GATv2 aggregations); the calling thread took back {} that \
             the helper had not started",
            st.jobs, st.aggregations, st.taken_back
        ));
    }
    if let Some(macs) = engine.last_macs() {
        let median = trajgraph::timing::Stats::of(&mut total.clone()).median;
        let flops = 2.0 * macs.forward as f64 / median.max(1e-12) / 1e9;
        let peak = trajgraph::cpu::fma_peak_gflops(engine.kernels());
        notes.push(format!(
            "work: {:.1} M multiply-adds of matrix products per pass; {flops:.1} GFLOP/s at the median total{}",
            macs.forward as f64 / 1e6,
            peak.map_or(String::new(), |p| format!(
                ", {:.0}% of one core's measured FMA peak ({p:.1} GFLOP/s)",
                100.0 * flops / p
            ))
        ));
    }
    for n in &notes {
        if json {
            eprintln!("{n}");
        } else {
            outln!("{n}");
        }
    }
    let patches = if cfg.map_ae {
        g.rb.num_nodes() + g.nrb.num_nodes()
    } else {
        0
    };
    let edges: usize = g.edges.iter().map(|e| e.len()).sum();
    out!(
        "{}",
        inspect::bench_report(
            &per_stage,
            &mut total,
            json,
            &inspect::BenchInfo {
                engine: "trajgraph",
                detail: match engine.device() {
                    Some(d) => format!("wgpu: {}", d.adapter()),
                    None => engine.kernels().name().to_string(),
                },
                graph: graph.display().to_string(),
                runs,
                threads: threads as usize,
                agents: g.rb.num_agents() + g.nrb.num_agents(),
                nodes: g.rb.num_nodes() + g.nrb.num_nodes() + g.m.len(),
                edges,
                patches,
                staged: engine.device().is_none(),
            }
        )
    );
    Ok(())
}

fn parse_origin(s: &str) -> Result<(f64, f64)> {
    let parts: Vec<&str> = s.split(',').collect();
    let [lat, lon] = parts[..] else {
        bail!("origin {s:?}: expected LAT,LON")
    };
    let lat: f64 = lat
        .trim()
        .parse()
        .with_context(|| format!("origin latitude {lat:?}"))?;
    let lon: f64 = lon
        .trim()
        .parse()
        .with_context(|| format!("origin longitude {lon:?}"))?;
    if !lat.is_finite() || !lon.is_finite() {
        bail!("{s:?}: expected two finite numbers");
    }
    Ok((lat, lon))
}

fn main() -> std::process::ExitCode {
    quiet_vulkan_loader();
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        // The reader went away (`| head`): nothing left to tell anyone.
        Err(e) if broken_pipe(&e) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // The message and its causes, never a backtrace (`{e:?}` prints one under RUST_BACKTRACE=1): a user
            // error is not a crash. Bugs panic, and a panic still prints its backtrace.
            eprintln!("Error: {e}");
            for cause in e.chain().skip(1) {
                eprintln!("  caused by: {cause}");
            }
            std::process::ExitCode::FAILURE
        }
    }
}

/// Mesa's Vulkan drivers probe for a Wayland display when wgpu enumerates adapters, and libwayland prints
/// "error: XDG_RUNTIME_DIR is invalid or not set in the environment." for each probe when the variable is unset
/// (containers, CI, ssh sessions): six lines of noise on a successful run. Here, before any thread exists, an unset
/// or dangling XDG_RUNTIME_DIR is pointed at the temporary directory; no display is found there either, silently.
/// Without the wgpu feature nothing probes, and nothing is changed.
fn quiet_vulkan_loader() {
    if cfg!(feature = "wgpu")
        && std::env::var_os("XDG_RUNTIME_DIR").is_none_or(|d| !Path::new(&d).is_dir())
    {
        std::env::set_var("XDG_RUNTIME_DIR", std::env::temp_dir());
    }
}

fn broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

fn run() -> Result<()> {
    let cli = Cli::parse();
    match cli.cmd {
        Command::Convert {
            checkpoint,
            config,
            output,
            dtype,
            keys,
        } => cmd_convert(&checkpoint, &config, &output, dtype, &keys)?,
        Command::Forward {
            weights,
            graph,
            output,
            intermediates,
            kernels: k,
            backend: BackendArg { backend },
        } => cmd_forward(
            &weights,
            &graph,
            &output,
            intermediates,
            kernels(&k)?,
            backend,
        )?,
        Command::Bench {
            weights,
            graph,
            runs,
            json,
            kernels: k,
            threads,
            backend: BackendArg { backend },
            kernel_times,
        } => {
            cmd_bench(
                &weights,
                &graph,
                runs as usize,
                json,
                kernels(&k)?,
                threads,
                backend,
            )?;
            if kernel_times {
                cmd_kernel_times(&weights, &graph, backend)?;
            }
        }
        Command::BenchKernels { config, json } => {
            let cfg = match config {
                Some(p) => load_config(&p)?.config,
                None => trajgraph_core::config::ModelConfig::paper(),
            };
            out!("{}", inspect::kernel_report(&cfg, json));
        }
        Command::Inspect { file, json } => {
            let limit = match inputs::sniff(&file)? {
                inputs::FileKind::Weights => trajgraph::weights::MAX_WEIGHT_FILE_BYTES,
                _ => convert::MAX_CHECKPOINT_BYTES,
            };
            let bytes = trajgraph::tensorfile::read_capped(&file, limit)
                .with_context(|| format!("reading {}", file.display()))?;
            let (report, valid) = inspect::inspect_report(&bytes, json);
            out!("{report}");
            if !valid {
                bail!("{} does not validate", file.display());
            }
        }
        Command::Plan {
            config: weights,
            agents,
            segments,
            fanout,
            anchor_segments,
        } => {
            let cfg = load_config(&weights)?;
            let is_tgw = weights
                .extension()
                .is_some_and(|e| e.eq_ignore_ascii_case("tgw"));
            let bytes = is_tgw.then(|| std::fs::metadata(&weights).map(|m| m.len()).unwrap_or(0));
            out!(
                "{}",
                inspect::plan_summary(&cfg, bytes, agents, segments, fanout, anchor_segments)
            )
        }
        Command::Config { config, fields } => {
            let c = load_config(&config)?;
            if fields {
                outln!("{}", inspect::config_fields_json(&c.config));
            } else {
                out!("{}", inspect::config_summary(&c));
            }
        }
        Command::Map { cmd } => match cmd {
            MapCommand::Compile {
                osm,
                output,
                origin,
                config,
            } => mapcmd::compile(
                &osm,
                &output,
                match origin.as_deref() {
                    None => Some(trajgraph_tools::synth::DEFAULT_ORIGIN),
                    Some("local") => None,
                    Some(o) => Some(parse_origin(o)?),
                },
                config.as_deref(),
            )?,
            MapCommand::Inspect {
                pack,
                origin,
                json,
                output,
            } => {
                let origin = origin.as_deref().map(parse_origin).transpose()?;
                let text = mapcmd::inspect(&pack, origin, json)?;
                match output {
                    Some(o) => {
                        write_atomic(&o, text.as_bytes())
                            .with_context(|| format!("writing {}", o.display()))?;
                        outln!("wrote {} ({} bytes)", o.display(), text.len());
                    }
                    None => out!("{text}"),
                }
            }
            MapCommand::Render {
                pack,
                origin,
                output,
                layers,
                width,
            } => {
                let origin = origin.as_deref().map(parse_origin).transpose()?;
                mapcmd::render(&pack, origin, &output, layers, width)?
            }
            MapCommand::Synth {
                kind,
                seed,
                origin,
                output,
            } => {
                use trajgraph_tools::synth::{synth_osm, SynthKind, DEFAULT_ORIGIN};
                let k = SynthKind::parse(&kind).with_context(|| format!("unknown map kind {kind:?} (intersection, t-junction, roundabout, highway-merge)"))?;
                let origin = origin
                    .as_deref()
                    .map(parse_origin)
                    .transpose()?
                    .unwrap_or(DEFAULT_ORIGIN);
                write_atomic(&output, synth_osm(k, seed, origin).as_bytes())
                    .with_context(|| format!("writing {}", output.display()))?;
                outln!(
                    "{}: {} map, seed {seed}, origin {},{}",
                    output.display(),
                    k.name(),
                    origin.0,
                    origin.1
                );
            }
        },
        Command::Simulate {
            map,
            origin,
            vehicles,
            pedestrians,
            cyclists,
            seed,
            center,
            radius,
            duration,
            rate,
            output,
        } => {
            let m = inputs::load_map(&map, origin.as_deref().map(parse_origin).transpose()?)?;
            let center = match center {
                Some(c) => {
                    let (x, y) = parse_origin(&c).context("--center X,Y")?;
                    [x, y]
                }
                None => mapcmd::traffic_centre(&m).with_context(|| {
                    format!("{}: no lanelet vehicles may drive on", map.display())
                })?,
            };
            if !(duration > 0.0
                && duration <= 3600.0
                && rate > 0.0
                && rate <= 100.0
                && radius > 0.0)
            {
                bail!(
                    "--duration must be in (0, 3600] s, --rate in (0, 100] Hz, --radius positive"
                );
            }
            let mg = trajgraph::scene::mapgraph::MapGraph::new(&m, 1);
            let spec = trajgraph_tools::simulate::TrafficSpec {
                vehicles,
                pedestrians,
                cyclists,
                seed,
                duration_s: duration,
                rate_hz: rate,
                center,
                radius_m: radius,
            };
            let t = trajgraph_tools::simulate::simulate(&m, &mg, &spec);
            write_atomic(&output, t.to_csv().as_bytes())
                .with_context(|| format!("writing {}", output.display()))?;
            let per_class = |name: &str| {
                let mut ids: Vec<i64> = t
                    .rows
                    .iter()
                    .filter(|r| t.classes[r.class] == name)
                    .map(|r| r.id)
                    .collect();
                ids.sort_unstable();
                ids.dedup();
                ids.len()
            };
            let counts = [
                ("vehicles", "car", vehicles),
                ("pedestrians", "pedestrian", pedestrians),
                ("cyclists", "bicycle", cyclists),
            ]
            .map(|(what, class, asked)| (what, per_class(class), asked));
            outln!(
                "{}: {} rows, {} frames; {} around ({:.1}, {:.1}) within {radius} m",
                output.display(),
                t.rows.len(),
                t.timestamps().len(),
                counts
                    .iter()
                    .map(|(what, n, _)| format!("{n} {what}"))
                    .collect::<Vec<_>>()
                    .join(", "),
                center[0],
                center[1]
            );
            for (what, n, asked) in counts {
                if n == 0 && asked > 0 {
                    eprintln!(
                        "warning: no {what} could be placed within {radius} m of ({:.1}, {:.1}): the map has no \
                         lanelet for them there; try another --center (`trajgraph map inspect` shows the extent) \
                         or a larger --radius",
                        center[0], center[1]
                    );
                }
            }
        }
        Command::Predict {
            demo,
            map,
            origin,
            weights,
            tracks,
            at,
            stream,
            capacity,
            json,
            png,
            svg,
            quiet,
            threads,
            backend: BackendArg { backend },
            ranking: RankingArg { ranking },
        } => {
            let origin = origin.as_deref().map(parse_origin).transpose()?;
            let (map, weights, tracks, at, png, svg) = if demo {
                let dir = demo_dir()?;
                let at = if stream {
                    None
                } else {
                    Some(at.unwrap_or(DEMO_AT_MS))
                };
                let png = png.or_else(|| Some(PathBuf::from("demo.png")));
                let svg = svg.or_else(|| Some(PathBuf::from("demo.svg")));
                (
                    map.unwrap_or(dir.join("demo-map.osm")),
                    weights.unwrap_or(dir.join("demo.tgw")),
                    if tracks.is_empty() {
                        vec![dir.join("demo-tracks.csv")]
                    } else {
                        tracks
                    },
                    at,
                    png,
                    svg,
                )
            } else {
                let need = |v: Option<PathBuf>, what: &str| {
                    v.with_context(|| format!("--{what} is needed without --demo"))
                };
                (
                    need(map, "map")?,
                    need(weights, "weights")?,
                    tracks,
                    at,
                    png,
                    svg,
                )
            };
            if tracks.len() > 1 && !stream {
                bail!("several --tracks are for --stream; --at predicts from one recording");
            }
            let anchors = inputs::open_weights(&weights)?.config().graph.anchors;
            let t = std::time::Instant::now();
            let m = inputs::load_map_for_model(&map, origin, &anchors)?;
            predict::cmd_predict(predict::PredictArgs {
                map_load_s: t.elapsed().as_secs_f64(),
                map_path: &map,
                max_agents: capacity.max_agents,
                map: m,
                weights: &weights,
                tracks: &tracks[0],
                more_tracks: &tracks[1..],
                at_ms: at,
                json,
                png,
                svg,
                stream,
                quiet,
                threads: threads as usize,
                backend,
                ranking,
            })?;
        }
        Command::Eval {
            map,
            origin,
            tracks,
            samples,
            weights,
            every_ms,
            json,
            details,
            capacity,
            quiet,
            ranking: RankingArg { ranking },
        } => {
            let origin = origin.as_deref().map(parse_origin).transpose()?;
            let out = match (samples.is_empty(), tracks.is_empty()) {
                (false, _) => {
                    let masks = samples
                        .iter()
                        .map(|d| predict::read_mask(&d.join("drivable.safetensors")))
                        .collect::<Result<Vec<_>>>()?;
                    predict::cmd_eval(predict::EvalArgs {
                        input: predict::EvalInput::Samples {
                            dirs: &samples,
                            masks,
                        },
                        weights: &weights,
                        json,
                        details,
                        ranking,
                        quiet,
                    })?
                }
                (true, false) => {
                    let mpath = map.as_ref().context("--map is needed with --tracks")?;
                    let m = inputs::load_map(mpath, origin)?;
                    let mut masks = Vec::new();
                    for t in &tracks {
                        let tr = trajgraph_tools::tracks::Tracks::read_list(&t.to_string_lossy())
                            .with_context(|| format!("reading {}", t.display()))?;
                        mapcmd::check_tracks_on_map(&m, mpath, &tr, t)?;
                        masks.push(
                            dataset::drivable_mask(&m, &tr)
                                .with_context(|| format!("{}", t.display()))?,
                        );
                    }
                    predict::cmd_eval(predict::EvalArgs {
                        input: predict::EvalInput::Tracks {
                            map: &m,
                            tracks: &tracks,
                            every_ms,
                            max_agents: capacity.max_agents,
                            masks,
                        },
                        weights: &weights,
                        json,
                        details,
                        ranking,
                        quiet,
                    })?
                }
                (true, true) => bail!("eval needs --samples DIR or --map and --tracks"),
            };
            out!("{out}");
        }
        Command::Dataset {
            cmd:
                DatasetCommand::Build {
                    map,
                    origin,
                    tracks,
                    config,
                    output,
                    shard,
                    every_ms,
                    quiet,
                    force,
                    capacity,
                },
        } => {
            let m = inputs::load_map(&map, origin.as_deref().map(parse_origin).transpose()?)?;
            let name = map
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            dataset::cmd_build(
                m,
                &map,
                &name,
                &config,
                &tracks,
                &output,
                dataset::parse_shard(&shard)?,
                every_ms,
                capacity.max_agents,
                quiet,
                force,
            )?;
        }
        Command::Graph {
            cmd:
                GraphCommand::Build {
                    map,
                    origin,
                    config,
                    tracks,
                    at,
                    output,
                    capacity,
                },
        } => {
            let m = inputs::load_map(&map, origin.as_deref().map(parse_origin).transpose()?)?;
            scenecmd::cmd_build(m, &map, &config, &tracks, at, capacity.max_agents, &output)?
        }
        Command::Graph {
            cmd:
                GraphCommand::Render {
                    map,
                    origin,
                    config,
                    graph,
                    output,
                    width,
                },
        } => {
            let m = inputs::load_map(&map, origin.as_deref().map(parse_origin).transpose()?)?;
            scenecmd::cmd_render(m, &config, &graph, &output, width)?
        }
        Command::Anchors {
            map,
            origin,
            pose,
            size,
            poses,
            lanelet,
            length,
            config,
            json,
            output,
        } => {
            let nums = |s: &str, n: usize, what: &str| -> Result<Vec<f64>> {
                let v: Vec<f64> = s
                    .split(',')
                    .map(|x| x.trim().parse::<f64>())
                    .collect::<Result<_, _>>()
                    .with_context(|| format!("{what} {s:?}"))?;
                if v.len() != n || v.iter().any(|x| !x.is_finite()) {
                    bail!("{what} {s:?}: expected {n} finite numbers");
                }
                Ok(v)
            };
            let sz = nums(&size, 2, "--size")?;
            if sz.iter().any(|&x| x <= 0.0) {
                bail!("--size {size:?}: length and width must be positive");
            }
            let mut list: Vec<[f64; 5]> = Vec::new();
            if let Some(p) = pose {
                let v = nums(&p, 3, "--pose")?;
                let far = trajgraph::map::lanelet::MAX_EXTENT_M;
                if v[0].abs() > far || v[1].abs() > far {
                    bail!(
                        "--pose {p:?}: more than {far} m from the map's origin (poses are map-frame metres; \
                         `trajgraph map inspect` shows the map's extent)"
                    );
                }
                list.push([v[0], v[1], v[2], sz[0], sz[1]]);
            }
            if let Some(f) = poses {
                let bytes = trajgraph::tensorfile::read_capped(&f, 64 << 20)
                    .with_context(|| format!("reading {}", f.display()))?;
                let text = String::from_utf8_lossy(&bytes);
                let v: Vec<Vec<f64>> = serde_json::from_str(&text).with_context(|| {
                    format!(
                        "{}: expected [[x, y, yaw, length, width], ...]",
                        f.display()
                    )
                })?;
                for (i, p) in v.iter().enumerate() {
                    if p.len() != 5 || p.iter().any(|x| !x.is_finite()) {
                        bail!("{}: pose {i} is not 5 finite numbers", f.display());
                    }
                    if p[3] <= 0.0 || p[4] <= 0.0 {
                        bail!(
                            "{}: pose {i} has a length or width that is not positive",
                            f.display()
                        );
                    }
                    list.push([p[0], p[1], p[2], p[3], p[4]]);
                }
            }
            if list.is_empty() == lanelet.is_none() {
                bail!("give either --pose/--poses or --lanelet");
            }
            let m = inputs::load_map(&map, origin.as_deref().map(parse_origin).transpose()?)?;
            let text = scenecmd::cmd_anchors(m, &list, lanelet, config.as_deref(), length, json)?;
            match output {
                Some(o) => {
                    write_atomic(&o, text.as_bytes())
                        .with_context(|| format!("writing {}", o.display()))?;
                    outln!("wrote {} ({} bytes)", o.display(), text.len());
                }
                None => out!("{text}"),
            }
        }
        Command::Graph {
            cmd:
                GraphCommand::Synth {
                    config,
                    agents,
                    segments,
                    seed,
                    output,
                },
        } => {
            let cfg = load_config(&config)?;
            let g = trajgraph_tools::synthetic::synthetic_graph(
                &cfg.config,
                trajgraph_tools::synthetic::SceneSpec {
                    agents,
                    segments,
                    seed,
                },
            );
            g.write(&output, &cfg.config)
                .with_context(|| format!("writing {}", output.display()))?;
            outln!("{}:", output.display());
            out!("{}", inspect::graph_summary(&cfg, &g));
        }
        Command::Graph {
            cmd: GraphCommand::Inspect { graph, config },
        } => {
            let cfg = load_config(&config)?;
            let g = inputs::read_graph(&graph, &cfg)?;
            out!("{}", inspect::graph_summary(&cfg, &g));
        }
    }
    Ok(())
}
