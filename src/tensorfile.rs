//! Reading and writing the safetensors files that trajgraph exchanges with the reference (graphs and outputs).
//!
//! Writing uses a canonical layout so that files are byte-reproducible and byte-identical to the reference's
//! writer (`trajgraph_ref.graphio.safetensors_bytes`): tensors in name order, header keys sorted, metadata keys
//! sorted, the JSON header padded with spaces to a multiple of 8 bytes. Reading goes through the `safetensors`
//! crate, which validates the header (size cap, offsets contiguous and in bounds, no trailing bytes).

use std::collections::BTreeMap;
use std::fmt;
use std::io::Write;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors};

/// Element types used by trajgraph's tensor files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ElemType {
    F32,
    F64,
    I64,
    U8,
}

impl ElemType {
    fn code(self) -> &'static str {
        match self {
            ElemType::F32 => "F32",
            ElemType::F64 => "F64",
            ElemType::I64 => "I64",
            ElemType::U8 => "U8",
        }
    }

    fn size(self) -> usize {
        match self {
            ElemType::F32 => 4,
            ElemType::F64 | ElemType::I64 => 8,
            ElemType::U8 => 1,
        }
    }

    fn from_dtype(d: Dtype) -> Option<ElemType> {
        match d {
            Dtype::F32 => Some(ElemType::F32),
            Dtype::F64 => Some(ElemType::F64),
            Dtype::I64 => Some(ElemType::I64),
            Dtype::U8 => Some(ElemType::U8),
            _ => None,
        }
    }
}

impl fmt::Display for ElemType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.code())
    }
}

/// Collects tensors and metadata, then serialises them in the canonical layout.
#[derive(Default)]
pub struct TensorFileWriter {
    tensors: BTreeMap<String, (ElemType, Vec<usize>, Vec<u8>)>,
    metadata: BTreeMap<String, String>,
}

impl TensorFileWriter {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn metadata(&mut self, key: &str, value: &str) -> &mut Self {
        self.metadata.insert(key.to_string(), value.to_string());
        self
    }

    /// Adds a tensor from little-endian element bytes.
    ///
    /// # Panics
    /// If the byte length does not match the shape (a programming error).
    #[track_caller]
    pub fn raw(&mut self, name: &str, ty: ElemType, shape: &[usize], bytes: Vec<u8>) -> &mut Self {
        let n: usize = shape.iter().product();
        assert_eq!(
            n * ty.size(),
            bytes.len(),
            "tensor {name}: {} bytes for shape {shape:?}",
            bytes.len()
        );
        self.tensors
            .insert(name.to_string(), (ty, shape.to_vec(), bytes));
        self
    }

    pub fn f32(&mut self, name: &str, shape: &[usize], v: &[f32]) -> &mut Self {
        self.raw(
            name,
            ElemType::F32,
            shape,
            v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        )
    }

    pub fn f64(&mut self, name: &str, shape: &[usize], v: &[f64]) -> &mut Self {
        self.raw(
            name,
            ElemType::F64,
            shape,
            v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        )
    }

    pub fn i64(
        &mut self,
        name: &str,
        shape: &[usize],
        v: impl IntoIterator<Item = i64>,
    ) -> &mut Self {
        self.raw(
            name,
            ElemType::I64,
            shape,
            v.into_iter().flat_map(|x| x.to_le_bytes()).collect(),
        )
    }

    pub fn u8(&mut self, name: &str, shape: &[usize], v: &[u8]) -> &mut Self {
        self.raw(name, ElemType::U8, shape, v.to_vec())
    }

    /// Copies every tensor and the metadata of a parsed file (for tools that rewrite files).
    pub fn from_file(f: &TensorFile<'_>) -> Self {
        let mut w = TensorFileWriter::new();
        for (k, v) in f.metadata() {
            w.metadata(k, v);
        }
        for name in f.names() {
            let view = f.st.tensor(&name).expect("listed tensor");
            if let Some(ty) = ElemType::from_dtype(view.dtype()) {
                w.raw(&name, ty, view.shape(), view.data().to_vec());
            }
        }
        w
    }

    /// Removes a tensor; returns whether it was present.
    pub fn remove(&mut self, name: &str) -> bool {
        self.tensors.remove(name).is_some()
    }

    /// The file contents.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut header = String::from("{\"__metadata__\":{");
        for (i, (k, v)) in self.metadata.iter().enumerate() {
            if i > 0 {
                header.push(',');
            }
            header.push_str(&json_string(k));
            header.push(':');
            header.push_str(&json_string(v));
        }
        header.push('}');
        let mut offset = 0usize;
        for (name, (ty, shape, bytes)) in &self.tensors {
            let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
            header.push_str(&format!(
                ",{}:{{\"dtype\":\"{}\",\"shape\":[{}],\"data_offsets\":[{},{}]}}",
                json_string(name),
                ty.code(),
                dims.join(","),
                offset,
                offset + bytes.len()
            ));
            offset += bytes.len();
        }
        header.push('}');
        while header.len() % 8 != 0 {
            header.push(' ');
        }
        let mut out = Vec::with_capacity(8 + header.len() + offset);
        out.extend_from_slice(&(header.len() as u64).to_le_bytes());
        out.extend_from_slice(header.as_bytes());
        for (_, _, bytes) in self.tensors.values() {
            out.extend_from_slice(bytes);
        }
        out
    }

    /// Writes the file to a temporary path beside `path`, syncs it and renames it into place.
    pub fn write(&self, path: &Path) -> std::io::Result<()> {
        write_atomic(path, &self.to_bytes())
    }
}

/// JSON string literal as Python's `json.dumps` writes it (ASCII only, `\uXXXX` escapes).
fn json_string(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            '\u{8}' => out.push_str("\\b"),
            '\u{c}' => out.push_str("\\f"),
            c if (c as u32) < 0x20 || (c as u32) > 0x7e => {
                let mut buf = [0u16; 2];
                for unit in c.encode_utf16(&mut buf) {
                    out.push_str(&format!("\\u{:04x}", unit));
                }
            }
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

/// Opens an input file, refusing anything but a regular file (after symlinks) before opening it: opening a FIFO
/// blocks until a writer comes (a map path naming one hung `tg_predictor_open` forever), and a device or a
/// directory is no input either. The error names the kind.
pub fn open_input(path: &Path) -> std::io::Result<std::fs::File> {
    let ft = std::fs::metadata(path)?.file_type();
    if !ft.is_file() {
        let kind = if ft.is_dir() {
            "a directory"
        } else {
            #[cfg(unix)]
            {
                use std::os::unix::fs::FileTypeExt as _;
                if ft.is_fifo() {
                    "a FIFO (named pipe)"
                } else if ft.is_socket() {
                    "a socket"
                } else if ft.is_char_device() || ft.is_block_device() {
                    "a device"
                } else {
                    "not a regular file"
                }
            }
            #[cfg(not(unix))]
            {
                "not a regular file"
            }
        };
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("{kind}, not a regular file: refused (reading it could block or never end)"),
        ));
    }
    std::fs::File::open(path)
}

/// Reads a whole file of at most `limit` bytes. The limit holds before anything is allocated (the file's length)
/// and while reading (a file that grows while it is read). Too large is an `InvalidData` error that states both
/// sizes; only regular files are read ([`open_input`]).
pub fn read_capped(path: &Path, limit: u64) -> std::io::Result<Vec<u8>> {
    use std::io::Read as _;
    let f = open_input(path)?;
    let len = f.metadata()?.len();
    let too_large = |n: u64, more: &str| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("{n} bytes{more} exceed the limit of {limit} bytes"),
        )
    };
    if len > limit {
        return Err(too_large(len, ""));
    }
    let mut buf = Vec::with_capacity(len as usize);
    f.take(limit.saturating_add(1)).read_to_end(&mut buf)?;
    if buf.len() as u64 > limit {
        return Err(too_large(buf.len() as u64, " or more"));
    }
    Ok(buf)
}

/// Writes `bytes` to `path` through a temporary file in the same directory and a rename, so that an interrupted
/// write never leaves a truncated file at `path` (the previous file, if any, stays intact).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => std::path::PathBuf::from("."),
    };
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// A problem with one tensor of a tensor file.
#[derive(Debug, Clone, PartialEq)]
pub enum TensorProblem {
    /// The tensor is absent.
    Missing,
    /// The element type differs.
    Dtype { found: String, expected: ElemType },
    /// The shape differs; `expected` uses `*` for free dimensions.
    Shape { found: Vec<usize>, expected: String },
    /// A floating-point element is NaN or infinite (flat element index).
    NonFinite { index: usize },
}

impl fmt::Display for TensorProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            TensorProblem::Missing => write!(f, "missing"),
            TensorProblem::Dtype { found, expected } => {
                write!(f, "dtype {found}, expected {expected}")
            }
            TensorProblem::Shape { found, expected } => {
                write!(f, "shape {found:?}, expected {expected}")
            }
            TensorProblem::NonFinite { index } => {
                write!(f, "non-finite value at flat index {index}")
            }
        }
    }
}

/// A parsed tensor file with typed, checked accessors.
pub struct TensorFile<'a> {
    st: SafeTensors<'a>,
    metadata: BTreeMap<String, String>,
}

/// `None` in an expected shape matches any size.
pub type ShapePattern<'s> = &'s [Option<usize>];

fn pattern_string(p: ShapePattern<'_>) -> String {
    let parts: Vec<String> = p
        .iter()
        .map(|d| d.map_or("*".to_string(), |v| v.to_string()))
        .collect();
    format!("[{}]", parts.join(", "))
}

impl<'a> TensorFile<'a> {
    /// Parses and validates the safetensors container (not the contents).
    pub fn parse(bytes: &'a [u8]) -> Result<Self, String> {
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
        let metadata = meta
            .metadata()
            .as_ref()
            .map(|m| m.iter().map(|(k, v)| (k.clone(), v.clone())).collect());
        let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
        Ok(TensorFile {
            st,
            metadata: metadata.unwrap_or_default(),
        })
    }

    pub fn metadata(&self) -> &BTreeMap<String, String> {
        &self.metadata
    }

    pub fn names(&self) -> Vec<String> {
        let mut v: Vec<String> = self.st.names().into_iter().map(|s| s.to_string()).collect();
        v.sort();
        v
    }

    pub fn contains(&self, name: &str) -> bool {
        self.st.tensor(name).is_ok()
    }

    /// Shape and raw little-endian bytes of `name`, checked against the element type and shape pattern.
    pub fn get(
        &self,
        name: &str,
        ty: ElemType,
        shape: ShapePattern<'_>,
    ) -> Result<(Vec<usize>, &'a [u8]), TensorProblem> {
        let view = self.st.tensor(name).map_err(|_| TensorProblem::Missing)?;
        match ElemType::from_dtype(view.dtype()) {
            Some(t) if t == ty => {}
            _ => {
                return Err(TensorProblem::Dtype {
                    found: format!("{:?}", view.dtype()),
                    expected: ty,
                })
            }
        }
        let found = view.shape().to_vec();
        let ok = found.len() == shape.len()
            && found
                .iter()
                .zip(shape)
                .all(|(f, p)| p.is_none_or(|p| p == *f));
        if !ok {
            return Err(TensorProblem::Shape {
                found,
                expected: pattern_string(shape),
            });
        }
        Ok((found, view.data()))
    }

    pub fn f32(
        &self,
        name: &str,
        shape: ShapePattern<'_>,
    ) -> Result<(Vec<usize>, Vec<f32>), TensorProblem> {
        let (s, b) = self.get(name, ElemType::F32, shape)?;
        let v: Vec<f32> = b
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        if let Some(index) = v.iter().position(|x| !x.is_finite()) {
            return Err(TensorProblem::NonFinite { index });
        }
        Ok((s, v))
    }

    pub fn f64(
        &self,
        name: &str,
        shape: ShapePattern<'_>,
    ) -> Result<(Vec<usize>, Vec<f64>), TensorProblem> {
        let (s, b) = self.get(name, ElemType::F64, shape)?;
        let v: Vec<f64> = b
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect();
        if let Some(index) = v.iter().position(|x| !x.is_finite()) {
            return Err(TensorProblem::NonFinite { index });
        }
        Ok((s, v))
    }

    pub fn i64(
        &self,
        name: &str,
        shape: ShapePattern<'_>,
    ) -> Result<(Vec<usize>, Vec<i64>), TensorProblem> {
        let (s, b) = self.get(name, ElemType::I64, shape)?;
        Ok((
            s,
            b.chunks_exact(8)
                .map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes")))
                .collect(),
        ))
    }

    pub fn u8(
        &self,
        name: &str,
        shape: ShapePattern<'_>,
    ) -> Result<(Vec<usize>, Vec<u8>), TensorProblem> {
        let (s, b) = self.get(name, ElemType::U8, shape)?;
        Ok((s, b.to_vec()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn json_strings_escape_like_python() {
        assert_eq!(json_string("a\"b\\c"), "\"a\\\"b\\\\c\"");
        assert_eq!(json_string("é"), "\"\\u00e9\"");
        assert_eq!(json_string("\u{1F600}"), "\"\\ud83d\\ude00\"");
    }

    #[test]
    fn written_files_read_back() {
        let mut w = TensorFileWriter::new();
        w.metadata("format", "x")
            .f32("b", &[2], &[1.0, 2.0])
            .i64("a", &[0, 2], []);
        let bytes = w.to_bytes();
        let header_len = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        assert_eq!(header_len % 8, 0);
        let f = TensorFile::parse(&bytes).unwrap();
        assert_eq!(f.metadata()["format"], "x");
        assert_eq!(f.f32("b", &[Some(2)]).unwrap().1, vec![1.0, 2.0]);
        assert_eq!(f.i64("a", &[None, Some(2)]).unwrap().0, vec![0, 2]);
        assert_eq!(
            f.f32("a", &[None]).unwrap_err(),
            TensorProblem::Dtype {
                found: "I64".into(),
                expected: ElemType::F32
            }
        );
        assert_eq!(f.f32("zz", &[None]).unwrap_err(), TensorProblem::Missing);
    }
}
