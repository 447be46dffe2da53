//! Weight files (`.tgw`): loading with complete validation, memory mapping, pre-faulting and locking, typed views;
//! and writing (used by the converter).
//!
//! All storage is a memory map: either of the file itself ([`Weights::map`]) or an anonymous one the file is read
//! into ([`Weights::open`]), so both paths are page-aligned and can be locked in RAM. f16/bf16 files are expanded
//! once to f32 at load (the kernels compute in f32), also into a lockable anonymous map.

use std::collections::BTreeMap;
use std::fmt;
use std::io::Read;
use std::path::Path;

use half::{bf16, f16};
use memmap2::{Mmap, MmapMut, MmapOptions};
use trajgraph_core::config::ModelConfig;
use trajgraph_core::format::{
    config_record, crc64::Crc64, Dtype, EntryRecord, FormatError, Preamble, WeightFile, ALIGN,
    CHECKSUM_LEN, CONFIG_RECORD_LEN, ENTRY_LEN, PREAMBLE_LEN,
};
use trajgraph_core::manifest::{self, Shape};

use crate::config::{ConfigFile, ConfigFileError};

/// Why a weight file could not be loaded.
#[derive(Debug)]
pub enum WeightsError {
    /// The file could not be opened, read or mapped.
    Io {
        path: String,
        source: std::io::Error,
    },
    /// The file failed validation.
    Format(FormatError),
    /// The stored config JSON does not parse.
    ConfigJson(ConfigFileError),
    /// The stored config JSON and the stored config record disagree.
    ConfigMismatch,
    /// The file is not a weight file but another kind the engine knows (a checkpoint, a map, a configuration):
    /// `found` is what its first bytes say ([`crate::filekind`]).
    WrongKind {
        path: String,
        found: crate::filekind::FileKind,
    },
}

impl fmt::Display for WeightsError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WeightsError::Io { path, source } => write!(f, "{path}: {source}"),
            WeightsError::Format(e) => write!(f, "{e}"),
            WeightsError::ConfigJson(e) => write!(f, "stored config JSON: {e}"),
            WeightsError::ConfigMismatch => {
                write!(f, "stored config JSON and config record disagree")
            }
            WeightsError::WrongKind { path, found } => write!(
                f,
                "{path}: expected an engine weight file (.tgw, from `trajgraph convert`); this is {found}{}",
                found.weights_hint()
            ),
        }
    }
}

impl std::error::Error for WeightsError {}

impl From<FormatError> for WeightsError {
    fn from(e: FormatError) -> Self {
        WeightsError::Format(e)
    }
}

/// Whether the pages of a weight file are locked in RAM.
#[derive(Debug)]
pub enum LockStatus {
    /// Not requested.
    NotRequested,
    /// Every mapping is locked.
    Locked,
    /// Locking failed (commonly RLIMIT_MEMLOCK); the weights are still usable, but may be paged out.
    Failed(std::io::Error),
}

/// One tensor, in f32, as the engine sees it.
#[derive(Clone, Copy, Debug)]
pub struct TensorView<'a> {
    pub name: &'a str,
    pub shape: Shape,
    pub data: &'a [f32],
}

struct Entry {
    name: String,
    shape: Shape,
    stored: Dtype,
    /// Range of f32 elements in the f32 storage.
    start: usize,
    len: usize,
}

/// A validated weight file held in memory.
pub struct Weights {
    file: Mmap,
    /// f32 copy of f16/bf16 files; `None` for f32 files, whose views point into `file`.
    expanded: Option<Mmap>,
    entries: Vec<Entry>,
    index: BTreeMap<String, usize>,
    config: ConfigFile,
    preamble: Preamble,
    checksum: u64,
    lock: LockStatus,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> WeightsError + '_ {
    move |source| WeightsError::Io {
        path: path.display().to_string(),
        source,
    }
}

const PAGE: usize = 4096;

/// Refuses a file that is recognisably of another kind (a PyTorch checkpoint, a map, a configuration) with a
/// [`WeightsError::WrongKind`] that names it; anything else goes to the format's own checks (a weight file with a
/// damaged magic is still reported by the format as such).
fn check_kind(bytes: &[u8], path: &Path) -> Result<(), WeightsError> {
    use crate::filekind::{sniff_bytes, FileKind};
    match sniff_bytes(&bytes[..bytes.len().min(crate::filekind::SNIFF_BYTES)]) {
        FileKind::Weights | FileKind::Unknown(_) => Ok(()),
        found => Err(WeightsError::WrongKind {
            path: path.display().to_string(),
            found,
        }),
    }
}

/// A page-aligned anonymous map of `len` bytes (at least one), pre-faulted (MAP_POPULATE): the kernel maps the
/// pages in one go instead of one fault per page while it is filled.
fn anon_map(len: usize, path: &Path) -> Result<MmapMut, WeightsError> {
    MmapOptions::new()
        .len(len.max(1))
        .populate()
        .map_anon()
        .map_err(io_err(path))
}

fn prefault(bytes: &[u8]) {
    let mut sum = 0u8;
    for i in (0..bytes.len()).step_by(PAGE) {
        sum = sum.wrapping_add(bytes[i]);
    }
    std::hint::black_box(sum);
}

impl Weights {
    /// Reads the file into an anonymous, page-aligned memory map and validates it. Safe: later changes to the
    /// file do not affect the loaded weights.
    pub fn open(path: &Path) -> Result<Weights, WeightsError> {
        let mut f = crate::tensorfile::open_input(path).map_err(io_err(path))?;
        let len = f.metadata().map_err(io_err(path))?.len();
        if len > MAX_WEIGHT_FILE_BYTES {
            return Err(WeightsError::Io {
                path: path.display().to_string(),
                source: std::io::Error::new(
                    std::io::ErrorKind::InvalidData,
                    format!("{len} bytes exceed the limit of {MAX_WEIGHT_FILE_BYTES} bytes"),
                ),
            });
        }
        let len = len as usize;
        let mut buf = anon_map(len, path)?;
        f.read_exact(&mut buf[..len]).map_err(io_err(path))?;
        let mut extra = [0u8; 1];
        if f.read(&mut extra).map_err(io_err(path))? != 0 {
            return Err(WeightsError::Io {
                path: path.display().to_string(),
                source: std::io::Error::other("file grew while being read"),
            });
        }
        let map = buf.make_read_only().map_err(io_err(path))?;
        check_kind(&map[..len], path)?;
        Self::from_map(map, len)
    }

    /// Maps the file itself (no copy; pages are pre-faulted) and validates it.
    ///
    /// # Safety
    /// The file must not be modified or truncated by anyone (this or another process) while the returned
    /// `Weights` lives. The validation is done once, at load: a later modification would change weights under
    /// views the engine trusts (undefined behaviour in Rust terms), and a truncation makes reads fault (SIGBUS).
    /// Use [`Weights::open`] when the file is not protected against writers (read-only filesystem, exclusive
    /// deployment directory).
    pub unsafe fn map(path: &Path) -> Result<Weights, WeightsError> {
        let f = crate::tensorfile::open_input(path).map_err(io_err(path))?;
        let len = f.metadata().map_err(io_err(path))?.len() as usize;
        // SAFETY: the caller guarantees that the file is not modified or truncated while mapped.
        let map = unsafe { MmapOptions::new().populate().map(&f) }.map_err(io_err(path))?;
        check_kind(&map[..len.min(map.len())], path)?;
        Self::from_map(map, len)
    }

    /// Validates a weight file held in memory (copied into an aligned map).
    pub fn from_bytes(bytes: &[u8]) -> Result<Weights, WeightsError> {
        let path = Path::new("<memory>");
        check_kind(bytes, path)?;
        let mut buf = anon_map(bytes.len(), path)?;
        buf[..bytes.len()].copy_from_slice(bytes);
        Self::from_map(buf.make_read_only().map_err(io_err(path))?, bytes.len())
    }

    fn from_map(file: Mmap, len: usize) -> Result<Weights, WeightsError> {
        prefault(&file[..len]);
        let wf = WeightFile::parse(&file[..len])?;
        let config = ConfigFile::parse(wf.config_json()).map_err(WeightsError::ConfigJson)?;
        if config.config != *wf.config() {
            return Err(WeightsError::ConfigMismatch);
        }
        let all_f32 = (0..wf.len()).all(|i| wf.tensor(i).dtype == Dtype::F32);
        let mut entries = Vec::with_capacity(wf.len());
        let mut total = 0usize;
        let data_base = wf.preamble().data_offset as usize;
        for i in 0..wf.len() {
            let t = wf.tensor(i);
            let n = t.numel();
            let start = if all_f32 {
                // Offset of the tensor in the file, in f32 elements; the file is page-aligned, offsets 64-aligned.
                (t.bytes.as_ptr() as usize - file.as_ptr() as usize) / 4
            } else {
                total
            };
            entries.push(Entry {
                name: t.name.to_string(),
                shape: t.shape,
                stored: t.dtype,
                start,
                len: n,
            });
            total += n;
        }
        let expanded = if all_f32 {
            None
        } else {
            let path = Path::new("<f32 expansion>");
            let mut buf = anon_map(total * 4, path)?;
            let out: &mut [f32] = bytemuck::cast_slice_mut(&mut buf[..total * 4]);
            for (i, e) in entries.iter().enumerate() {
                wf.tensor(i).to_f32(&mut out[e.start..e.start + e.len]);
            }
            Some(buf.make_read_only().map_err(io_err(path))?)
        };
        debug_assert_eq!(data_base % ALIGN, 0);
        let index = entries
            .iter()
            .enumerate()
            .map(|(i, e)| (e.name.clone(), i))
            .collect();
        let preamble = *wf.preamble();
        let checksum = wf.checksum();
        Ok(Weights {
            file,
            expanded,
            entries,
            index,
            config,
            preamble,
            checksum,
            lock: LockStatus::NotRequested,
        })
    }

    /// Locks every page of the weights in RAM (mlock), so that `predict()` never page-faults on them.
    pub fn lock(&mut self) -> &LockStatus {
        let r = self.file.lock().and_then(|_| match &self.expanded {
            Some(m) => m.lock(),
            None => Ok(()),
        });
        self.lock = match r {
            Ok(()) => LockStatus::Locked,
            Err(e) => LockStatus::Failed(e),
        };
        &self.lock
    }

    pub fn lock_status(&self) -> &LockStatus {
        &self.lock
    }

    /// The model configuration (parsed from the stored JSON, equal to the stored record).
    pub fn config(&self) -> &ModelConfig {
        &self.config.config
    }

    /// The stored configuration file, with the class table and the verbatim JSON.
    pub fn config_file(&self) -> &ConfigFile {
        &self.config
    }

    pub fn preamble(&self) -> &Preamble {
        &self.preamble
    }

    pub fn checksum(&self) -> u64 {
        self.checksum
    }

    /// Size of the weight file in bytes.
    pub fn file_len(&self) -> usize {
        self.preamble.file_len as usize
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// All tensors as one f32 storage (see [`Weights::flat`] for the ranges).
    pub fn flat_storage(&self) -> &[f32] {
        self.f32_storage()
    }

    fn f32_storage(&self) -> &[f32] {
        match &self.expanded {
            Some(m) => bytemuck::cast_slice(&m[..m.len() / 4 * 4]),
            None => bytemuck::cast_slice(&self.file[..self.file.len() / 4 * 4]),
        }
    }

    /// All tensors as one f32 storage, and each tensor's (start, length) in it, in manifest order.
    pub fn flat(&self) -> (&[f32], Vec<(usize, usize)>) {
        (
            self.f32_storage(),
            self.entries.iter().map(|e| (e.start, e.len)).collect(),
        )
    }

    /// Name of tensor `i`.
    pub fn name(&self, i: usize) -> &str {
        &self.entries[i].name
    }

    /// Tensor `i` in file (manifest) order.
    ///
    /// # Panics
    /// If `i >= self.len()`.
    #[track_caller]
    pub fn tensor_at(&self, i: usize) -> TensorView<'_> {
        let e = &self.entries[i];
        TensorView {
            name: &e.name,
            shape: e.shape,
            data: &self.f32_storage()[e.start..e.start + e.len],
        }
    }

    /// The tensor called `name`.
    pub fn tensor(&self, name: &str) -> Option<TensorView<'_>> {
        self.index.get(name).map(|&i| self.tensor_at(i))
    }

    /// The dtype tensor `i` is stored in.
    pub fn stored_dtype(&self, i: usize) -> Dtype {
        self.entries[i].stored
    }
}

/// A tensor for the writer, in engine layout.
#[derive(Clone, Debug, PartialEq)]
pub struct EngineTensor {
    pub name: String,
    pub shape: Vec<u32>,
    pub values: Vec<f32>,
}

/// Why a weight file could not be written.
#[derive(Debug)]
pub enum WriteError {
    /// The tensors are not exactly the configuration's manifest (first difference).
    Manifest {
        index: usize,
        expected: String,
        found: String,
    },
    /// A value is not finite, or does not fit the target dtype.
    Value {
        tensor: String,
        element: usize,
        value: f32,
        dtype: Dtype,
    },
    /// A finite value larger in magnitude than [`MAX_WEIGHT_MAGNITUDE`].
    Magnitude {
        tensor: String,
        element: usize,
        value: f32,
    },
    /// The output could not be written.
    Io {
        path: String,
        source: std::io::Error,
    },
}

/// Largest weight file opened (the paper-sized model is 28 MB in f32).
pub const MAX_WEIGHT_FILE_BYTES: u64 = 1 << 30;

/// Largest weight magnitude written. Trained weights of this model stay below 10 (the shipped ones below 2.4); a
/// finite but huge value (3e38) overflowed most outputs of a forward pass to infinity or NaN.
pub const MAX_WEIGHT_MAGNITUDE: f32 = 1e6;

impl fmt::Display for WriteError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            WriteError::Manifest {
                index,
                expected,
                found,
            } => {
                write!(f, "tensor {index}: expected {expected}, got {found}")
            }
            WriteError::Value {
                tensor,
                element,
                value,
                dtype,
            } => {
                write!(
                    f,
                    "tensor {tensor}: element {element} = {value} is not finite in {}",
                    dtype.name()
                )
            }
            WriteError::Magnitude {
                tensor,
                element,
                value,
            } => write!(
                f,
                "tensor {tensor}: element {element} = {value:e} exceeds the magnitude limit of \
                 {MAX_WEIGHT_MAGNITUDE:e} (no trained weight is that large; it would overflow the forward pass)"
            ),
            WriteError::Io { path, source } => write!(f, "{path}: {source}"),
        }
    }
}

impl std::error::Error for WriteError {}

fn round_up(v: usize, a: usize) -> usize {
    v.div_ceil(a) * a
}

fn encode_values(t: &EngineTensor, dtype: Dtype, out: &mut Vec<u8>) -> Result<(), WriteError> {
    let bad = |element: usize, value: f32| WriteError::Value {
        tensor: t.name.clone(),
        element,
        value,
        dtype,
    };
    for (i, &v) in t.values.iter().enumerate() {
        if v.is_finite() && v.abs() > MAX_WEIGHT_MAGNITUDE {
            return Err(WriteError::Magnitude {
                tensor: t.name.clone(),
                element: i,
                value: v,
            });
        }
        match dtype {
            Dtype::F32 => {
                if !v.is_finite() {
                    return Err(bad(i, v));
                }
                out.extend_from_slice(&v.to_le_bytes());
            }
            Dtype::F16 => {
                let h = f16::from_f32(v);
                if !h.is_finite() {
                    return Err(bad(i, v));
                }
                out.extend_from_slice(&h.to_le_bytes());
            }
            Dtype::Bf16 => {
                let h = bf16::from_f32(v);
                if !h.is_finite() {
                    return Err(bad(i, v));
                }
                out.extend_from_slice(&h.to_le_bytes());
            }
        }
    }
    Ok(())
}

/// Serialises a weight file. `tensors` must be exactly the manifest of `config.config`, in order.
pub fn encode_weight_file(
    config: &ConfigFile,
    tensors: &[EngineTensor],
    dtype: Dtype,
) -> Result<Vec<u8>, WriteError> {
    let cfg = &config.config;
    let mut idx = 0usize;
    manifest::visit(cfg, &mut |spec| {
        let found = match tensors.get(idx) {
            Some(t) => format!("{} {:?}", t.name, t.shape),
            None => "nothing".to_string(),
        };
        let ok = tensors.get(idx).is_some_and(|t| {
            t.name == spec.name.as_str()
                && t.shape == spec.shape.dims()
                && t.values.len() as u64 == spec.shape.numel().unwrap_or(0)
        });
        if !ok {
            return Err(WriteError::Manifest {
                index: idx,
                expected: format!("{} {}", spec.name, spec.shape),
                found,
            });
        }
        idx += 1;
        Ok(())
    })?;
    if idx != tensors.len() {
        return Err(WriteError::Manifest {
            index: idx,
            expected: "end of manifest".into(),
            found: tensors[idx].name.clone(),
        });
    }

    let mut names = Vec::new();
    let mut table = Vec::with_capacity(tensors.len() * ENTRY_LEN);
    let mut data = Vec::new();
    for t in tensors {
        let offset = round_up(data.len(), ALIGN);
        data.resize(offset, 0);
        encode_values(t, dtype, &mut data)?;
        let mut dims = [0u32; 4];
        dims[..t.shape.len()].copy_from_slice(&t.shape);
        let rec = EntryRecord {
            name_off: names.len() as u32,
            name_len: t.name.len() as u16,
            dtype: dtype as u8,
            rank: t.shape.len() as u8,
            dims,
            offset: offset as u64,
            nbytes: (data.len() - offset) as u64,
            reserved: 0,
        };
        names.extend_from_slice(t.name.as_bytes());
        table.extend_from_slice(&rec.encode());
    }
    let json = config.json.as_bytes();
    let header_len = CONFIG_RECORD_LEN + table.len() + names.len() + json.len();
    let data_offset = round_up(PREAMBLE_LEN + header_len, ALIGN);
    let file_len = data_offset + data.len() + CHECKSUM_LEN;
    let pre = Preamble {
        file_len: file_len as u64,
        data_offset: data_offset as u64,
        data_len: data.len() as u64,
        tensor_count: tensors.len() as u32,
        json_len: json.len() as u32,
        fingerprint: manifest::fingerprint(cfg),
        header_len: header_len as u32,
    };
    let mut out = Vec::with_capacity(file_len);
    out.extend_from_slice(&pre.encode());
    out.extend_from_slice(&config_record::encode(cfg));
    out.extend_from_slice(&table);
    out.extend_from_slice(&names);
    out.extend_from_slice(json);
    out.resize(data_offset, 0);
    out.extend_from_slice(&data);
    let mut crc = Crc64::new();
    crc.update(&out);
    out.extend_from_slice(&crc.finish().to_le_bytes());
    debug_assert_eq!(out.len(), file_len);
    Ok(out)
}
