//! The engine's weight format (`.tgw`), zero-copy parsing and complete validation (docs/weight-format.md).
//!
//! ```text
//! offset  size  field
//! 0       8     magic "TGWEIGHT"
//! 8       4     format version (1)
//! 12      4     flags (0)
//! 16      8     file length in bytes, including the trailing checksum
//! 24      8     data offset (multiple of 64)
//! 32      8     data length
//! 40      4     tensor count
//! 44      4     config JSON length
//! 48      8     architecture fingerprint (manifest::fingerprint of the config)
//! 56      4     header length (bytes from 64 to the end of the config JSON)
//! 60      4     reserved (0)
//! 64            config record (CONFIG_RECORD_LEN bytes), tensor table (ENTRY_LEN bytes per tensor),
//!               names (UTF-8, concatenated), config JSON (UTF-8, verbatim), zero padding up to the data offset
//! data          tensors, each at a 64-byte aligned offset relative to the data offset, zero padding between
//! end - 8 8     CRC-64/XZ of every preceding byte
//! ```
//! Table entry: name offset u32 and length u16 (into the names), dtype u8 (0 f32, 1 f16, 2 bf16), rank u8 (1..4),
//! dims 4 x u32 (unused 0), data offset u64 (relative, multiple of 64), byte length u64, reserved u64 (0).
//!
//! [`WeightFile::parse`] checks everything before returning: lengths, magic, version, checksum, header
//! geometry, the config record (decoded and validated), every entry (name bounds and UTF-8, duplicate names, dtype,
//! rank, shape product with checked arithmetic, byte length, alignment, bounds, ascending non-overlapping data),
//! zero padding, the fingerprint, the exact tensor list the configuration implies, and the finiteness of every
//! weight. After that the views it hands out are trusted.

pub mod config_record;
pub mod crc64;

use core::fmt;

use half::{bf16, f16};

use crate::config::{ConfigError, ModelConfig};
use crate::manifest::{self, Shape, MAX_DIMS};
use crate::name::NameBuf;

pub use config_record::CONFIG_RECORD_LEN;

/// First bytes of every weight file.
pub const MAGIC: [u8; 8] = *b"TGWEIGHT";
/// Format version this build reads and writes.
pub const VERSION: u32 = 1;
/// Fixed preamble before the config record.
pub const PREAMBLE_LEN: usize = 64;
/// Bytes per tensor-table entry.
pub const ENTRY_LEN: usize = 48;
/// Alignment of the data section and of every tensor in it.
pub const ALIGN: usize = 64;
/// Trailing checksum bytes.
pub const CHECKSUM_LEN: usize = 8;
/// Most tensors a file may declare (the paper model has under 1,300).
pub const MAX_TENSORS: u32 = 1 << 16;
/// Largest config JSON accepted.
pub const MAX_JSON_LEN: u32 = 1 << 20;

/// Element type of a stored tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    F32 = 0,
    F16 = 1,
    Bf16 = 2,
}

impl Dtype {
    pub fn from_code(c: u8) -> Option<Dtype> {
        match c {
            0 => Some(Dtype::F32),
            1 => Some(Dtype::F16),
            2 => Some(Dtype::Bf16),
            _ => None,
        }
    }

    pub fn size(self) -> usize {
        match self {
            Dtype::F32 => 4,
            Dtype::F16 | Dtype::Bf16 => 2,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Dtype::F32 => "f32",
            Dtype::F16 => "f16",
            Dtype::Bf16 => "bf16",
        }
    }
}

/// What is wrong with one tensor-table entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EntryProblem {
    /// The name lies outside the names region.
    NameOutOfBounds,
    /// The name is empty, too long or not UTF-8.
    BadName,
    /// Unknown dtype code.
    BadDtype(u8),
    /// Rank 0 or above 4, or a non-zero unused dimension.
    BadRank(u8),
    /// The element count or byte size overflows.
    ShapeOverflow,
    /// Byte length differs from shape x dtype size.
    SizeMismatch { expected: u64, found: u64 },
    /// Data offset not a multiple of 64.
    Misaligned { offset: u64 },
    /// Data range beyond the data section.
    OutOfBounds {
        offset: u64,
        len: u64,
        data_len: u64,
    },
    /// Data range starts before the previous tensor's end (overlap or unsorted).
    Overlap { offset: u64, previous_end: u64 },
    /// The reserved field is not zero.
    ReservedNonZero,
}

/// How a file's tensors differ from what its configuration implies.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ArchMismatch {
    /// The stored fingerprint is not the configuration's.
    Fingerprint { stored: u64, computed: u64 },
    /// A different number of tensors.
    Count { expected: u64, found: u64 },
    /// Entry `index` has another name than expected.
    Name {
        index: u32,
        expected: NameBuf,
        found: NameBuf,
    },
    /// Entry `index` has another shape than expected.
    Shape {
        index: u32,
        name: NameBuf,
        expected: Shape,
        found: Shape,
    },
}

/// Why a weight file was rejected.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum FormatError {
    /// Shorter than the preamble and checksum.
    TooShort { len: u64 },
    /// The magic bytes are wrong: not a trajgraph weight file.
    BadMagic,
    /// A format version this build does not read.
    UnsupportedVersion { found: u32 },
    /// The recorded file length differs from the actual one (truncated or trailing bytes).
    LengthMismatch { recorded: u64, actual: u64 },
    /// The checksum does not match: the file is corrupted.
    ChecksumMismatch { stored: u64, computed: u64 },
    /// A preamble field is inconsistent; `field` names it.
    BadHeader { field: &'static str },
    /// The config record has an invalid flag byte.
    BadConfigRecord,
    /// The configuration violates the model contract.
    Config(ConfigError),
    /// The config JSON is not UTF-8.
    JsonNotUtf8,
    /// A tensor-table entry is malformed.
    Entry { index: u32, problem: EntryProblem },
    /// Two entries share a name.
    DuplicateName { index: u32, name: NameBuf },
    /// Padding bytes are not zero.
    PaddingNonZero { offset: u64 },
    /// The tensors are not those of the configuration's architecture.
    Architecture(ArchMismatch),
    /// A weight is NaN or infinite.
    NonFinite { tensor: NameBuf, element: u64 },
}

impl fmt::Display for EntryProblem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            EntryProblem::NameOutOfBounds => write!(f, "name lies outside the names region"),
            EntryProblem::BadName => write!(f, "name is empty, longer than 96 bytes or not UTF-8"),
            EntryProblem::BadDtype(c) => write!(f, "unknown dtype code {c}"),
            EntryProblem::BadRank(r) => {
                write!(f, "rank {r} (expected 1 to 4, unused dimensions 0)")
            }
            EntryProblem::ShapeOverflow => write!(f, "element count overflows"),
            EntryProblem::SizeMismatch { expected, found } => {
                write!(f, "{found} data bytes, shape and dtype need {expected}")
            }
            EntryProblem::Misaligned { offset } => {
                write!(f, "data offset {offset} is not a multiple of 64")
            }
            EntryProblem::OutOfBounds {
                offset,
                len,
                data_len,
            } => {
                write!(
                    f,
                    "data {offset}..{offset}+{len} exceeds the {data_len}-byte data section"
                )
            }
            EntryProblem::Overlap {
                offset,
                previous_end,
            } => {
                write!(
                    f,
                    "data offset {offset} overlaps the previous tensor (ends at {previous_end})"
                )
            }
            EntryProblem::ReservedNonZero => write!(f, "reserved field is not zero"),
        }
    }
}

impl fmt::Display for FormatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FormatError::TooShort { len } => write!(f, "file of {len} bytes is too short for a weight file"),
            FormatError::BadMagic => write!(f, "not a trajgraph weight file (bad magic)"),
            FormatError::UnsupportedVersion { found } => {
                write!(f, "weight format version {found}; this build reads version {VERSION}")
            }
            FormatError::LengthMismatch { recorded, actual } => {
                write!(f, "file is {actual} bytes but records {recorded} (truncated or trailing bytes)")
            }
            FormatError::ChecksumMismatch { stored, computed } => {
                write!(f, "checksum mismatch: stored {stored:016x}, computed {computed:016x} (file corrupted)")
            }
            FormatError::BadHeader { field } => write!(f, "inconsistent header field {field}"),
            FormatError::BadConfigRecord => write!(f, "config record has an invalid flag byte"),
            FormatError::Config(e) => write!(f, "config: {e}"),
            FormatError::JsonNotUtf8 => write!(f, "config JSON is not UTF-8"),
            FormatError::Entry { index, problem } => write!(f, "tensor entry {index}: {problem}"),
            FormatError::DuplicateName { index, name } => write!(f, "tensor entry {index}: duplicate name {name}"),
            FormatError::PaddingNonZero { offset } => write!(f, "padding byte at {offset} is not zero"),
            FormatError::Architecture(m) => match m {
                ArchMismatch::Fingerprint { stored, computed } => write!(
                    f,
                    "architecture fingerprint {stored:016x} does not match the config's {computed:016x}"
                ),
                ArchMismatch::Count { expected, found } => {
                    write!(f, "{found} tensors, the config's architecture has {expected}")
                }
                ArchMismatch::Name { index, expected, found } => {
                    write!(f, "tensor entry {index} is {found}, the config's architecture has {expected}")
                }
                ArchMismatch::Shape { index, name, expected, found } => {
                    write!(f, "tensor entry {index} ({name}) has shape {found}, the config's architecture has {expected}")
                }
            },
            FormatError::NonFinite { tensor, element } => write!(f, "tensor {tensor}: element {element} is not finite"),
        }
    }
}

impl core::error::Error for FormatError {}

/// The preamble fields.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Preamble {
    pub file_len: u64,
    pub data_offset: u64,
    pub data_len: u64,
    pub tensor_count: u32,
    pub json_len: u32,
    pub fingerprint: u64,
    pub header_len: u32,
}

impl Preamble {
    /// Serialises the preamble.
    pub fn encode(&self) -> [u8; PREAMBLE_LEN] {
        let mut b = [0u8; PREAMBLE_LEN];
        b[0..8].copy_from_slice(&MAGIC);
        b[8..12].copy_from_slice(&VERSION.to_le_bytes());
        b[16..24].copy_from_slice(&self.file_len.to_le_bytes());
        b[24..32].copy_from_slice(&self.data_offset.to_le_bytes());
        b[32..40].copy_from_slice(&self.data_len.to_le_bytes());
        b[40..44].copy_from_slice(&self.tensor_count.to_le_bytes());
        b[44..48].copy_from_slice(&self.json_len.to_le_bytes());
        b[48..56].copy_from_slice(&self.fingerprint.to_le_bytes());
        b[56..60].copy_from_slice(&self.header_len.to_le_bytes());
        b
    }
}

/// A tensor-table entry, decoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EntryRecord {
    pub name_off: u32,
    pub name_len: u16,
    pub dtype: u8,
    pub rank: u8,
    pub dims: [u32; MAX_DIMS],
    pub offset: u64,
    pub nbytes: u64,
    pub reserved: u64,
}

impl EntryRecord {
    pub fn encode(&self) -> [u8; ENTRY_LEN] {
        let mut b = [0u8; ENTRY_LEN];
        b[0..4].copy_from_slice(&self.name_off.to_le_bytes());
        b[4..6].copy_from_slice(&self.name_len.to_le_bytes());
        b[6] = self.dtype;
        b[7] = self.rank;
        for (i, d) in self.dims.iter().enumerate() {
            b[8 + 4 * i..12 + 4 * i].copy_from_slice(&d.to_le_bytes());
        }
        b[24..32].copy_from_slice(&self.offset.to_le_bytes());
        b[32..40].copy_from_slice(&self.nbytes.to_le_bytes());
        b[40..48].copy_from_slice(&self.reserved.to_le_bytes());
        b
    }

    pub fn decode(b: &[u8]) -> EntryRecord {
        let u32_at = |o: usize| u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
        let u64_at = |o: usize| {
            let mut a = [0u8; 8];
            a.copy_from_slice(&b[o..o + 8]);
            u64::from_le_bytes(a)
        };
        EntryRecord {
            name_off: u32_at(0),
            name_len: u16::from_le_bytes([b[4], b[5]]),
            dtype: b[6],
            rank: b[7],
            dims: [u32_at(8), u32_at(12), u32_at(16), u32_at(20)],
            offset: u64_at(24),
            nbytes: u64_at(32),
            reserved: u64_at(40),
        }
    }
}

/// One validated tensor.
#[derive(Clone, Copy, Debug)]
pub struct TensorRef<'a> {
    pub name: &'a str,
    pub dtype: Dtype,
    pub shape: Shape,
    /// Little-endian element bytes.
    pub bytes: &'a [u8],
}

impl<'a> TensorRef<'a> {
    /// The elements as `f32` without copying; `None` unless the dtype is f32 and the bytes are 4-byte aligned.
    pub fn as_f32(&self) -> Option<&'a [f32]> {
        if self.dtype != Dtype::F32 {
            return None;
        }
        bytemuck::try_cast_slice(self.bytes).ok()
    }

    /// Element `i` converted to `f32` (any dtype).
    ///
    /// # Panics
    /// If `i` is out of range.
    #[track_caller]
    pub fn get(&self, i: usize) -> f32 {
        let s = self.dtype.size();
        let b = &self.bytes[i * s..(i + 1) * s];
        match self.dtype {
            Dtype::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
            Dtype::F16 => f16::from_le_bytes([b[0], b[1]]).to_f32(),
            Dtype::Bf16 => bf16::from_le_bytes([b[0], b[1]]).to_f32(),
        }
    }

    /// Writes every element, converted to `f32`, into `out`.
    ///
    /// # Panics
    /// If `out.len()` differs from the element count.
    #[track_caller]
    pub fn to_f32(&self, out: &mut [f32]) {
        let s = self.dtype.size();
        assert_eq!(out.len() * s, self.bytes.len(), "output length");
        match self.dtype {
            Dtype::F32 => {
                for (o, b) in out.iter_mut().zip(self.bytes.chunks_exact(4)) {
                    *o = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                }
            }
            Dtype::F16 => {
                for (o, b) in out.iter_mut().zip(self.bytes.chunks_exact(2)) {
                    *o = f16::from_le_bytes([b[0], b[1]]).to_f32();
                }
            }
            Dtype::Bf16 => {
                for (o, b) in out.iter_mut().zip(self.bytes.chunks_exact(2)) {
                    *o = bf16::from_le_bytes([b[0], b[1]]).to_f32();
                }
            }
        }
    }

    pub fn numel(&self) -> usize {
        self.bytes.len() / self.dtype.size()
    }
}

/// A completely validated weight file borrowed from its bytes.
#[derive(Clone, Copy)]
pub struct WeightFile<'a> {
    bytes: &'a [u8],
    preamble: Preamble,
    config: ModelConfig,
    table: &'a [u8],
    names: &'a [u8],
    json: &'a str,
    data: &'a [u8],
    checksum: u64,
}

fn u32_at(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}

fn u64_at(b: &[u8], o: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[o..o + 8]);
    u64::from_le_bytes(a)
}

fn name_of(s: &str) -> NameBuf {
    let mut n = NameBuf::new();
    let _ = fmt::Write::write_str(&mut n, s);
    n
}

fn nonzero_at(bytes: &[u8], base: u64) -> Result<(), FormatError> {
    match bytes.iter().position(|&b| b != 0) {
        Some(i) => Err(FormatError::PaddingNonZero {
            offset: base + i as u64,
        }),
        None => Ok(()),
    }
}

impl<'a> WeightFile<'a> {
    /// Validates `bytes` completely (see the module docs) and returns the trusted view.
    pub fn parse(bytes: &'a [u8]) -> Result<WeightFile<'a>, FormatError> {
        let len = bytes.len() as u64;
        if bytes.len() < PREAMBLE_LEN + CHECKSUM_LEN {
            return Err(FormatError::TooShort { len });
        }
        if bytes[0..8] != MAGIC {
            return Err(FormatError::BadMagic);
        }
        let version = u32_at(bytes, 8);
        if version != VERSION {
            return Err(FormatError::UnsupportedVersion { found: version });
        }
        let file_len = u64_at(bytes, 16);
        if file_len != len {
            return Err(FormatError::LengthMismatch {
                recorded: file_len,
                actual: len,
            });
        }
        let body = &bytes[..bytes.len() - CHECKSUM_LEN];
        let stored = u64_at(bytes, bytes.len() - CHECKSUM_LEN);
        let computed = crc64::crc64(body);
        if stored != computed {
            return Err(FormatError::ChecksumMismatch { stored, computed });
        }
        if u32_at(bytes, 12) != 0 {
            return Err(FormatError::BadHeader { field: "flags" });
        }
        if u32_at(bytes, 60) != 0 {
            return Err(FormatError::BadHeader { field: "reserved" });
        }
        let p = Preamble {
            file_len,
            data_offset: u64_at(bytes, 24),
            data_len: u64_at(bytes, 32),
            tensor_count: u32_at(bytes, 40),
            json_len: u32_at(bytes, 44),
            fingerprint: u64_at(bytes, 48),
            header_len: u32_at(bytes, 56),
        };
        if p.tensor_count > MAX_TENSORS {
            return Err(FormatError::BadHeader {
                field: "tensor_count",
            });
        }
        if p.json_len > MAX_JSON_LEN {
            return Err(FormatError::BadHeader { field: "json_len" });
        }
        let body_len = len - CHECKSUM_LEN as u64;
        if p.data_offset % ALIGN as u64 != 0 || p.data_offset > body_len {
            return Err(FormatError::BadHeader {
                field: "data_offset",
            });
        }
        if p.data_offset.checked_add(p.data_len) != Some(body_len) {
            return Err(FormatError::BadHeader { field: "data_len" });
        }
        let header_end = PREAMBLE_LEN as u64 + u64::from(p.header_len);
        if header_end > p.data_offset {
            return Err(FormatError::BadHeader {
                field: "header_len",
            });
        }
        let table_len = u64::from(p.tensor_count) * ENTRY_LEN as u64;
        let fixed = CONFIG_RECORD_LEN as u64 + table_len + u64::from(p.json_len);
        if fixed > u64::from(p.header_len) {
            return Err(FormatError::BadHeader {
                field: "header_len",
            });
        }
        // Everything below indexes within the header, whose bounds were just checked.
        let header = &bytes[PREAMBLE_LEN..header_end as usize];
        let mut record = [0u8; CONFIG_RECORD_LEN];
        record.copy_from_slice(&header[..CONFIG_RECORD_LEN]);
        let config = config_record::decode(&record).ok_or(FormatError::BadConfigRecord)?;
        config.validate().map_err(FormatError::Config)?;
        let table = &header[CONFIG_RECORD_LEN..CONFIG_RECORD_LEN + table_len as usize];
        let names_len = header.len() - CONFIG_RECORD_LEN - table_len as usize - p.json_len as usize;
        let names_start = CONFIG_RECORD_LEN + table_len as usize;
        let names = &header[names_start..names_start + names_len];
        let json_bytes = &header[names_start + names_len..];
        let json = core::str::from_utf8(json_bytes).map_err(|_| FormatError::JsonNotUtf8)?;
        nonzero_at(
            &bytes[header_end as usize..p.data_offset as usize],
            header_end,
        )?;
        let data = &bytes[p.data_offset as usize..body_len as usize];

        let wf = WeightFile {
            bytes,
            preamble: p,
            config,
            table,
            names,
            json,
            data,
            checksum: stored,
        };
        wf.check_entries()?;
        wf.check_architecture()?;
        wf.check_finite()?;
        Ok(wf)
    }

    fn record(&self, i: usize) -> EntryRecord {
        EntryRecord::decode(&self.table[i * ENTRY_LEN..(i + 1) * ENTRY_LEN])
    }

    fn entry_name(&self, index: u32, r: &EntryRecord) -> Result<&'a str, FormatError> {
        let err = |problem| FormatError::Entry { index, problem };
        let start = r.name_off as usize;
        let end = start
            .checked_add(r.name_len as usize)
            .ok_or(err(EntryProblem::NameOutOfBounds))?;
        let b = self
            .names
            .get(start..end)
            .ok_or(err(EntryProblem::NameOutOfBounds))?;
        let s = core::str::from_utf8(b).map_err(|_| err(EntryProblem::BadName))?;
        if s.is_empty() || s.len() > crate::name::NAME_CAP {
            return Err(err(EntryProblem::BadName));
        }
        Ok(s)
    }

    fn check_entries(&self) -> Result<(), FormatError> {
        let n = self.preamble.tensor_count as usize;
        let data_len = self.data.len() as u64;
        let mut prev_end = 0u64;
        for i in 0..n {
            let index = i as u32;
            let err = |problem| FormatError::Entry { index, problem };
            let r = self.record(i);
            self.entry_name(index, &r)?;
            if r.reserved != 0 {
                return Err(err(EntryProblem::ReservedNonZero));
            }
            let dtype = Dtype::from_code(r.dtype).ok_or(err(EntryProblem::BadDtype(r.dtype)))?;
            let rank = r.rank as usize;
            if rank == 0 || rank > MAX_DIMS || r.dims[rank..].iter().any(|&d| d != 0) {
                return Err(err(EntryProblem::BadRank(r.rank)));
            }
            let numel = Shape::new(&r.dims[..rank])
                .numel()
                .ok_or(err(EntryProblem::ShapeOverflow))?;
            let expected = numel
                .checked_mul(dtype.size() as u64)
                .ok_or(err(EntryProblem::ShapeOverflow))?;
            if expected != r.nbytes {
                return Err(err(EntryProblem::SizeMismatch {
                    expected,
                    found: r.nbytes,
                }));
            }
            if r.offset % ALIGN as u64 != 0 {
                return Err(err(EntryProblem::Misaligned { offset: r.offset }));
            }
            let end = r
                .offset
                .checked_add(r.nbytes)
                .filter(|&e| e <= data_len)
                .ok_or(err(EntryProblem::OutOfBounds {
                    offset: r.offset,
                    len: r.nbytes,
                    data_len,
                }))?;
            if r.offset < prev_end {
                return Err(err(EntryProblem::Overlap {
                    offset: r.offset,
                    previous_end: prev_end,
                }));
            }
            nonzero_at(
                &self.data[prev_end as usize..r.offset as usize],
                self.preamble.data_offset + prev_end,
            )?;
            prev_end = end;
        }
        nonzero_at(
            &self.data[prev_end as usize..],
            self.preamble.data_offset + prev_end,
        )?;
        // Duplicate names; quadratic, but over at most a few thousand short names at load time.
        for i in 0..n {
            let a = self.entry_name(i as u32, &self.record(i))?;
            for j in 0..i {
                if self.entry_name(j as u32, &self.record(j))? == a {
                    return Err(FormatError::DuplicateName {
                        index: i as u32,
                        name: name_of(a),
                    });
                }
            }
        }
        Ok(())
    }

    fn check_architecture(&self) -> Result<(), FormatError> {
        let computed = manifest::fingerprint(&self.config);
        if computed != self.preamble.fingerprint {
            return Err(FormatError::Architecture(ArchMismatch::Fingerprint {
                stored: self.preamble.fingerprint,
                computed,
            }));
        }
        let expected = manifest::num_tensors(&self.config) as u64;
        let found = u64::from(self.preamble.tensor_count);
        if expected != found {
            return Err(FormatError::Architecture(ArchMismatch::Count {
                expected,
                found,
            }));
        }
        let mut i = 0usize;
        manifest::visit(&self.config, &mut |spec| {
            let r = self.record(i);
            let index = i as u32;
            let name = self.entry_name(index, &r)?;
            if spec.name.as_str() != name {
                return Err(FormatError::Architecture(ArchMismatch::Name {
                    index,
                    expected: spec.name,
                    found: name_of(name),
                }));
            }
            let found = Shape::new(&r.dims[..r.rank as usize]);
            if found != spec.shape {
                return Err(FormatError::Architecture(ArchMismatch::Shape {
                    index,
                    name: spec.name,
                    expected: spec.shape,
                    found,
                }));
            }
            i += 1;
            Ok(())
        })
    }

    fn check_finite(&self) -> Result<(), FormatError> {
        for i in 0..self.len() {
            let t = self.tensor(i);
            let bad = match t.dtype {
                Dtype::F32 => t
                    .bytes
                    .chunks_exact(4)
                    .position(|b| !f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite()),
                Dtype::F16 => t
                    .bytes
                    .chunks_exact(2)
                    .position(|b| !f16::from_le_bytes([b[0], b[1]]).is_finite()),
                Dtype::Bf16 => t
                    .bytes
                    .chunks_exact(2)
                    .position(|b| !bf16::from_le_bytes([b[0], b[1]]).is_finite()),
            };
            if let Some(e) = bad {
                return Err(FormatError::NonFinite {
                    tensor: name_of(t.name),
                    element: e as u64,
                });
            }
        }
        Ok(())
    }

    /// The validated configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    /// The configuration JSON as stored (verbatim from the converter's input).
    pub fn config_json(&self) -> &'a str {
        self.json
    }

    pub fn preamble(&self) -> &Preamble {
        &self.preamble
    }

    /// The stored (and verified) CRC-64 of the file.
    pub fn checksum(&self) -> u64 {
        self.checksum
    }

    /// The whole file.
    pub fn bytes(&self) -> &'a [u8] {
        self.bytes
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.preamble.tensor_count as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Tensor `i` in file (manifest) order.
    ///
    /// # Panics
    /// If `i >= self.len()`.
    #[track_caller]
    pub fn tensor(&self, i: usize) -> TensorRef<'a> {
        assert!(i < self.len(), "tensor index {i} out of range");
        let r = self.record(i);
        // Validated at parse time: name in bounds and UTF-8, dtype known, data in bounds.
        let name = core::str::from_utf8(
            &self.names[r.name_off as usize..r.name_off as usize + r.name_len as usize],
        )
        .unwrap_or("");
        let dtype = Dtype::from_code(r.dtype).unwrap_or(Dtype::F32);
        TensorRef {
            name,
            dtype,
            shape: Shape::new(&r.dims[..r.rank as usize]),
            bytes: &self.data[r.offset as usize..(r.offset + r.nbytes) as usize],
        }
    }

    /// The tensor called `name` (binary search is not possible: file order is the manifest's, so this is linear).
    pub fn find(&self, name: &str) -> Option<(usize, TensorRef<'a>)> {
        (0..self.len())
            .map(|i| (i, self.tensor(i)))
            .find(|(_, t)| t.name == name)
    }
}
