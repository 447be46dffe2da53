//! Lanelet2 HD maps: OSM ingestion, projection, lanelets and their geometry, the routing graph, map segments,
//! raster layers, and the compiled, memory-mappable map pack.

pub mod anchor_paths;
pub mod anchor_table;
pub mod compiled;
pub mod geometry;
pub mod grid;
pub mod lanelet;
pub mod osm;
pub mod overlap;
pub mod pack;
pub mod projection;
pub mod raster;
pub mod routing;
pub mod rules;
pub mod xml;

pub use osm::MapError;

pub use compiled::{CompileOptions, CompiledMap};

/// Parses, loads and compiles an OSM map. `origin` selects the UTM frame; `None` uses the nodes'
/// `local_x`/`local_y` tags.
pub fn compile_osm(
    bytes: &[u8],
    origin: Option<(f64, f64)>,
    opts: &CompileOptions,
) -> Result<CompiledMap, MapError> {
    let doc = osm::OsmDoc::parse(bytes)?;
    let map = lanelet::LaneletMap::from_osm(&doc, origin)?;
    let graph = routing::RoutingGraph::build(&map)?;
    let mut c = CompiledMap::compile(&map, &graph, opts);
    if let Some(a) = &opts.anchors {
        c.anchors = anchor_table::AnchorTable::build(&c, a, opts.threads);
    }
    Ok(c)
}

/// [`compile_osm`] on a file; the size limit is checked before anything is read.
pub fn compile_osm_file(
    path: &std::path::Path,
    origin: Option<(f64, f64)>,
    opts: &CompileOptions,
) -> Result<CompiledMap, MapError> {
    let io = |source| MapError::Io {
        path: path.display().to_string(),
        source,
    };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > osm::MAX_OSM_BYTES as u64 {
        return Err(MapError::TooLarge {
            bytes: usize::try_from(len).unwrap_or(usize::MAX),
            limit: osm::MAX_OSM_BYTES,
        });
    }
    compile_osm(
        &crate::tensorfile::read_capped(path, osm::MAX_OSM_BYTES as u64).map_err(io)?,
        origin,
        opts,
    )
}

/// A map for a model: a pack (`.tgm`) as it is, or a Lanelet2 OSM file compiled in memory with the anchor table
/// for `anchors` (seconds on a large map; `trajgraph map compile` it once to start in milliseconds). Which one is
/// told by the file's first bytes, not its name; any other kind of file is a [`MapError::WrongKind`] naming it.
/// `origin` selects the UTM frame of an OSM file (`None`: the nodes' `local_x`/`local_y` tags).
pub fn open_for_model(
    path: &std::path::Path,
    origin: Option<(f64, f64)>,
    anchors: &trajgraph_core::config::AnchorConfig,
) -> Result<CompiledMap, MapError> {
    let kind = crate::filekind::sniff(path).map_err(|source| MapError::Io {
        path: path.display().to_string(),
        source,
    })?;
    if kind == crate::filekind::FileKind::Osm {
        let opts = CompileOptions {
            anchors: Some(*anchors),
            ..CompileOptions::default()
        };
        return compile_osm_file(path, origin, &opts);
    }
    pack::open(path).map_err(|e| match e {
        MapError::WrongKind { path, found, .. } => MapError::WrongKind {
            path,
            found,
            accepts: "a map pack (.tgm) or a Lanelet2 OSM file",
        },
        e => e,
    })
}
