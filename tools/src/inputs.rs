//! What a command was given. Every map argument takes a Lanelet2 OSM file or a map pack, every configuration
//! argument a JSON configuration or an engine weight file. They are told apart by their first bytes, not by the
//! file name, so that a file of the wrong kind gets a message saying what it is instead of a parse error from
//! the wrong reader ("map pack: header too large" for an OSM file, "not valid UTF-8" for a weight file).

use std::path::Path;

use anyhow::{bail, Context, Result};
use trajgraph::config::ConfigFile;
use trajgraph::map::compiled::CompiledMap;
use trajgraph::map::{compile_osm_file, pack, CompileOptions};
use trajgraph_core::config::AnchorConfig;

/// Help text shared by every `--map`.
pub const MAP_HELP: &str =
    "The map: a Lanelet2 OSM file (projected with --origin) or a map pack (.tgm, from `trajgraph map compile`)";
/// Help text shared by every `--origin`.
pub const ORIGIN_HELP: &str =
    "Origin LAT,LON of the local frame an OSM map is projected to (default 49,8.4: the Lanelet2 example map's \
     and `map synth`'s; INTERACTION maps use 0,0). Ignored for a map pack, which stores its own";
/// Help text shared by every `--config` that takes a configuration or a weight file.
pub const CONFIG_HELP: &str =
    "The model configuration: a JSON file (tools/reference/configs/) or a weight file (.tgw), whose stored \
     configuration is used";

pub use trajgraph::filekind::FileKind;

/// The kind of a file's contents, from its first bytes ([`trajgraph::filekind::sniff`], which the library's own
/// entry points use too).
pub fn sniff(path: &Path) -> Result<FileKind> {
    trajgraph::filekind::sniff(path).with_context(|| format!("reading {}", path.display()))
}

/// A map argument: an OSM file compiled in memory (without the anchor table; `origin` defaults to the example
/// map's) or a map pack as stored.
pub fn load_map(path: &Path, origin: Option<(f64, f64)>) -> Result<CompiledMap> {
    load_map_with(path, origin, &CompileOptions::default())
}

/// A map for the predictor: a pack as stored, or an OSM file compiled in memory with its anchor table (seconds on
/// a large map; `map compile` it once to start in milliseconds).
pub fn load_map_for_model(
    path: &Path,
    origin: Option<(f64, f64)>,
    anchors: &AnchorConfig,
) -> Result<CompiledMap> {
    let opts = CompileOptions {
        anchors: Some(*anchors),
        ..CompileOptions::default()
    };
    load_map_with(path, origin, &opts)
}

fn load_map_with(
    path: &Path,
    origin: Option<(f64, f64)>,
    opts: &CompileOptions,
) -> Result<CompiledMap> {
    match sniff(path)? {
        FileKind::Osm => {
            let origin = origin.unwrap_or(trajgraph_tools::synth::DEFAULT_ORIGIN);
            let spin = crate::progress::spinner(format!(
                "compiling {} (`trajgraph map compile` it once to start in milliseconds)",
                path.display()
            ));
            let map = compile_osm_file(path, Some(origin), opts);
            spin.finish_and_clear();
            map.with_context(|| {
                format!(
                    "compiling {} projected around the origin {},{} (set it with --origin LAT,LON; it must be \
                     near the map: INTERACTION maps use 0,0, the Lanelet2 example map 49,8.4)",
                    path.display(),
                    origin.0,
                    origin.1
                )
            })
        }
        FileKind::MapPack => pack::open(path).with_context(|| format!("opening {}", path.display())),
        other => bail!(
            "{}: expected a map, a Lanelet2 OSM file or a map pack (.tgm, from `trajgraph map compile`); \
             this is {}",
            path.display(),
            other
        ),
    }
}

/// A configuration argument: a JSON model configuration, or the configuration stored in a weight file.
pub fn load_config(path: &Path) -> Result<ConfigFile> {
    match sniff(path)? {
        FileKind::Weights => {
            let w = trajgraph::weights::Weights::open(path)
                .with_context(|| format!("loading {}", path.display()))?;
            Ok(w.config_file().clone())
        }
        FileKind::Json => {
            ConfigFile::load(path).with_context(|| format!("loading {}", path.display()))
        }
        other => bail!(
            "{}: expected a model configuration, a JSON file (tools/reference/configs/) or a weight file \
             (.tgw); this is {}",
            path.display(),
            other
        ),
    }
}

/// A weight-file argument; anything else is named.
pub fn open_weights(path: &Path) -> Result<trajgraph::weights::Weights> {
    match sniff(path)? {
        FileKind::Weights => trajgraph::weights::Weights::open(path)
            .with_context(|| format!("loading {}", path.display())),
        other => bail!(
            "{}: expected an engine weight file (.tgw, from `trajgraph convert`); this is {}",
            path.display(),
            other
        ),
    }
}

/// The `model` metadata `graph build` and `dataset build` write into a graph file: the configuration's name and
/// variant (`demo (HG+SSG+AP)`), so that a graph given to another model can say what it was built for.
pub fn model_label(c: &ConfigFile) -> String {
    format!(
        "{} ({})",
        c.name,
        trajgraph_tools::inspect::variant_name(&c.config)
    )
}

/// Marks a graph as built for `c` ([`model_label`]).
pub fn stamp_model(g: &mut trajgraph::graph::Graph, c: &ConfigFile) {
    g.metadata.insert("model".into(), model_label(c));
}

/// A graph file for a model, validated against its configuration. A graph that does not fit (tensors missing or
/// unknown to the model) is refused with what it was built for, when the file says, and what to run instead of
/// the bare tensor names.
pub fn read_graph(path: &Path, model: &ConfigFile) -> Result<trajgraph::graph::Graph> {
    use trajgraph::graph::{Graph, GraphFileError};
    let e = match Graph::read(path, &model.config) {
        Ok(g) => return Ok(g),
        Err(e) => e,
    };
    if !matches!(
        e,
        GraphFileError::Tensor { .. } | GraphFileError::Unknown { .. }
    ) {
        return Err(anyhow::Error::new(e)).with_context(|| format!("reading {}", path.display()));
    }
    let given = model_label(model);
    let built_for = std::fs::read(path).ok().and_then(|b| {
        trajgraph::tensorfile::TensorFile::parse(&b)
            .ok()
            .and_then(|f| f.metadata().get("model").cloned())
    });
    let rebuild = "rebuild it for the model you run: `trajgraph graph build --config W.tgw ...`, or for samples \
                   `trajgraph dataset build --config W.tgw ...`";
    match built_for {
        Some(b) if b != given => bail!(
            "{}: built for the model {b}, not for {given}; {rebuild} ({e})",
            path.display()
        ),
        Some(_) => Err(anyhow::Error::new(e)).with_context(|| format!("reading {}", path.display())),
        None => bail!(
            "{}: does not fit the model {given}: {e}; a graph built for another model configuration? {rebuild}",
            path.display()
        ),
    }
}
