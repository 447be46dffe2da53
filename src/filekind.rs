//! What a file is, from its first bytes: every entry point that opens a map, a weight file or a configuration
//! (the Rust [`crate::predictor::Predictor::open`], the C ABI's `tg_predictor_open`, the CLI) names the file it
//! was given and the kind it expected, instead of a parse error from the wrong reader ("map pack: header too
//! large" for a weight file, "bad magic" for a PyTorch checkpoint). The file name is not consulted.

use std::fmt;
use std::io::Read;
use std::path::Path;

use crate::map::pack::PACK_FORMAT;

/// How many leading bytes [`sniff`] reads.
pub const SNIFF_BYTES: usize = 4096;

/// The kinds of file the engine and its tools read, as their first bytes say.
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

impl fmt::Display for FileKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FileKind::Osm => f.write_str("a Lanelet2 OSM file (XML)"),
            FileKind::MapPack => f.write_str("a map pack (.tgm)"),
            FileKind::Safetensors => {
                f.write_str("a safetensors file (a graph, a model output or a checkpoint)")
            }
            FileKind::Weights => f.write_str("an engine weight file (.tgw)"),
            FileKind::Zip => f.write_str("a zip archive (a PyTorch checkpoint?)"),
            FileKind::Json => f.write_str("a JSON file"),
            FileKind::Unknown(head) => write!(f, "a file of unknown kind, beginning {head}"),
        }
    }
}

impl FileKind {
    /// What to do with a file of this kind where a weight file was expected (empty when nothing applies).
    pub fn weights_hint(&self) -> &'static str {
        match self {
            FileKind::Zip | FileKind::Safetensors => {
                "; convert a checkpoint with `trajgraph convert CKPT --config C.json -o W.tgw`"
            }
            FileKind::Json => {
                "; a JSON configuration holds no weights: give the .tgw converted with it"
            }
            FileKind::MapPack | FileKind::Osm => {
                "; is the map where the weights belong (arguments swapped)?"
            }
            _ => "",
        }
    }

    /// What to do with a file of this kind where a map was expected (empty when nothing applies).
    pub fn map_hint(&self) -> &'static str {
        match self {
            FileKind::Weights => "; is the weight file where the map belongs (arguments swapped)?",
            _ => "",
        }
    }
}

/// The kind of a file's contents, from its first [`SNIFF_BYTES`] bytes.
pub fn sniff(path: &Path) -> std::io::Result<FileKind> {
    let mut head = Vec::with_capacity(SNIFF_BYTES);
    crate::tensorfile::open_input(path)?
        .take(SNIFF_BYTES as u64)
        .read_to_end(&mut head)?;
    Ok(sniff_bytes(&head))
}

/// [`sniff`] on bytes already read (the first [`SNIFF_BYTES`] are enough).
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
        if (2..1 << 30).contains(&n) {
            let header = &head[8..head.len().min(8 + n as usize)];
            let needle = PACK_FORMAT.as_bytes();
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kinds_are_told_apart_by_content() {
        assert_eq!(sniff_bytes(b"TGWEIGHT\x01\0\0\0"), FileKind::Weights);
        assert_eq!(sniff_bytes(b"PK\x03\x04rest"), FileKind::Zip);
        assert_eq!(sniff_bytes(b"\xef\xbb\xbf  <?xml version"), FileKind::Osm);
        assert_eq!(sniff_bytes(b"\n{\"name\": 1}"), FileKind::Json);
        let header = format!("{{\"__metadata__\":{{\"format\":\"{PACK_FORMAT}\"}}}}");
        let mut st = (header.len() as u64).to_le_bytes().to_vec();
        st.extend_from_slice(header.as_bytes());
        assert_eq!(sniff_bytes(&st), FileKind::MapPack);
        let header = b"{\"x\":{\"dtype\":\"F32\",\"shape\":[1],\"data_offsets\":[0,4]}}";
        let mut st = (header.len() as u64).to_le_bytes().to_vec();
        st.extend_from_slice(header);
        assert_eq!(sniff_bytes(&st), FileKind::Safetensors);
        assert!(matches!(
            sniff_bytes(b"\x00\x01garbage"),
            FileKind::Unknown(_)
        ));
        assert!(matches!(sniff_bytes(b""), FileKind::Unknown(_)));
    }
}
