//! What a command was given. Every map argument takes a Lanelet2 OSM file or a map pack, every configuration
//! argument a JSON configuration or an engine weight file. They are told apart by their first bytes, not by the
//! file name, so that a file of the wrong kind gets a message saying what it is instead of a parse error from
//! the wrong reader ("map pack: header too large" for an OSM file, "not valid UTF-8" for a weight file).

use std::io::Read;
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

/// The kinds of file the commands read, as their first bytes say.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum FileKind {
    /// XML: a Lanelet2 map in OSM format.
    Osm,
    /// A safetensors file whose header names the map-pack format.
    MapPack,
    /// Another safetensors file: a graph, a model output or a checkpoint.
    Safetensors,
    /// An engine weight file (`TGWEIGHT` magic).
    Weights,
    /// A zip archive: a PyTorch checkpoint saved by `torch.save`.
    Zip,
    /// JSON text.
    Json,
    /// Nothing recognisable; holds the first bytes, escaped.
    Unknown(String),
}

impl FileKind {
    fn describe(&self) -> String {
        match self {
            FileKind::Osm => "a Lanelet2 OSM file (XML)".into(),
            FileKind::MapPack => "a map pack (.tgm)".into(),
            FileKind::Safetensors => {
                "a safetensors file (a graph, a model output or a checkpoint)".into()
            }
            FileKind::Weights => "an engine weight file (.tgw)".into(),
            FileKind::Zip => "a zip archive (a PyTorch checkpoint?)".into(),
            FileKind::Json => "a JSON file".into(),
            FileKind::Unknown(head) => format!("a file of unknown kind, beginning {head}"),
        }
    }
}

/// The kind of a file's contents, from its first 4 KiB.
pub fn sniff(path: &Path) -> Result<FileKind> {
    let mut head = Vec::with_capacity(4096);
    std::fs::File::open(path)
        .and_then(|f| f.take(4096).read_to_end(&mut head))
        .with_context(|| format!("reading {}", path.display()))?;
    Ok(sniff_bytes(&head))
}

/// [`sniff`] on bytes already read.
pub fn sniff_bytes(head: &[u8]) -> FileKind {
    if head.starts_with(&trajgraph_core::format::MAGIC) {
        return FileKind::Weights;
    }
    if head.starts_with(b"PK\x03\x04") {
        return FileKind::Zip;
    }
    // safetensors: an 8-byte little-endian header length, then the JSON header.
    if head.len() > 8 && head[8] == b'{' {
        let n = u64::from_le_bytes(head[..8].try_into().unwrap_or_default());
        if n >= 2 && n < 1 << 30 {
            let header = &head[8..head.len().min(8 + n as usize)];
            let needle = pack::PACK_FORMAT.as_bytes();
            if header.windows(needle.len()).any(|w| w == needle) {
                return FileKind::MapPack;
            }
            return FileKind::Safetensors;
        }
    }
    let text = head.strip_prefix("\u{feff}".as_bytes()).unwrap_or(head);
    match text.iter().find(|b| !b.is_ascii_whitespace()) {
        Some(b'<') => FileKind::Osm,
        Some(b'{') | Some(b'[') => FileKind::Json,
        _ => FileKind::Unknown(format!(
            "{:?}",
            String::from_utf8_lossy(&head[..head.len().min(16)])
        )),
    }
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
            other.describe()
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
            other.describe()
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
            other.describe()
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_are_told_apart_by_content() {
        assert_eq!(sniff_bytes(b"TGWEIGHT\x01\0\0\0"), FileKind::Weights);
        assert_eq!(sniff_bytes(b"PK\x03\x04rest"), FileKind::Zip);
        assert_eq!(sniff_bytes(b"\xef\xbb\xbf  <?xml version"), FileKind::Osm);
        assert_eq!(sniff_bytes(b"\n{\"name\": 1}"), FileKind::Json);
        let header = b"{\"__metadata__\":{\"format\":\"trajgraph.map\"}}";
        let mut st = (header.len() as u64).to_le_bytes().to_vec();
        st.extend_from_slice(header);
        assert_eq!(sniff_bytes(&st), FileKind::MapPack);
        let mut g = 16u64.to_le_bytes().to_vec();
        g.extend_from_slice(b"{\"a\":{\"dtype\":1}}");
        assert_eq!(sniff_bytes(&g), FileKind::Safetensors);
        assert!(matches!(sniff_bytes(b"x,y\n1,2"), FileKind::Unknown(h) if h.contains("x,y")));
        assert!(matches!(sniff_bytes(b""), FileKind::Unknown(_)));
    }
}
