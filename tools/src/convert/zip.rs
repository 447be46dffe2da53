//! A defensive reader for the zip archives that `torch.save` writes.
//!
//! Every archive is treated as hostile. Checked: the end-of-central-directory record (and its ZIP64 form), every
//! central-directory entry against its local header (name, method), entry names (no absolute paths, `..`,
//! backslashes, drive letters, NUL, empty components or duplicates), data ranges in bounds and not overlapping
//! each other or the central directory (overlapping entries are how non-recursive zip bombs work), encryption
//! (rejected), methods (stored or deflate only), the CRC-32 of every entry read, and limits on the entry count, the
//! declared and actual uncompressed sizes, the compression ratio and the total bytes inflated.

use std::collections::BTreeMap;
use std::fmt;

/// Bounds applied while reading an archive.
#[derive(Clone, Copy, Debug)]
pub struct ZipLimits {
    /// Most entries in the central directory.
    pub max_entries: usize,
    /// Largest uncompressed entry.
    pub max_entry_bytes: u64,
    /// Largest total of uncompressed bytes over all entries read.
    pub max_total_bytes: u64,
    /// Largest uncompressed / compressed ratio of a deflated entry.
    pub max_ratio: u64,
}

impl Default for ZipLimits {
    fn default() -> Self {
        ZipLimits {
            max_entries: 1 << 20,
            max_entry_bytes: 16 << 30,
            max_total_bytes: 32 << 30,
            max_ratio: 100,
        }
    }
}

/// Why an archive was rejected.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ZipError {
    /// No end-of-central-directory record: not a zip file (or truncated).
    NoEndRecord,
    /// A structure runs past the end of the file or has a wrong signature; `what` names it.
    Malformed { what: &'static str, offset: u64 },
    /// Multi-disk archives are not supported.
    MultiDisk,
    /// More entries than the limit.
    TooManyEntries { count: u64, max: usize },
    /// An entry name that could escape a directory or is otherwise unsafe.
    UnsafeName { name: String },
    /// Two entries share a name.
    DuplicateName { name: String },
    /// The entry is encrypted.
    Encrypted { name: String },
    /// A compression method other than stored (0) or deflate (8).
    UnsupportedMethod { name: String, method: u16 },
    /// The local header disagrees with the central directory.
    HeaderMismatch { name: String },
    /// Two entries' data overlap, or an entry overlaps the central directory.
    Overlap { name: String },
    /// An entry's declared or actual size exceeds a limit (`limit` names which).
    TooLarge {
        name: String,
        bytes: u64,
        limit: &'static str,
    },
    /// A deflated entry expands more than the ratio limit.
    RatioExceeded {
        name: String,
        compressed: u64,
        uncompressed: u64,
        max_ratio: u64,
    },
    /// The deflate stream is corrupt or does not produce the declared size.
    Inflate { name: String },
    /// The data does not match the entry's CRC-32.
    Crc { name: String },
    /// No entry of that name.
    NotFound { name: String },
}

impl fmt::Display for ZipError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ZipError::NoEndRecord => write!(f, "not a zip archive (no end-of-central-directory record)"),
            ZipError::Malformed { what, offset } => write!(f, "malformed zip: {what} at byte {offset}"),
            ZipError::MultiDisk => write!(f, "multi-disk zip archives are not supported"),
            ZipError::TooManyEntries { count, max } => write!(f, "zip has {count} entries, the limit is {max}"),
            ZipError::UnsafeName { name } => write!(f, "zip entry name {name:?} is unsafe (absolute, '..', '\\\\' or empty part)"),
            ZipError::DuplicateName { name } => write!(f, "zip entry {name:?} appears twice"),
            ZipError::Encrypted { name } => write!(f, "zip entry {name:?} is encrypted"),
            ZipError::UnsupportedMethod { name, method } => {
                write!(f, "zip entry {name:?} uses compression method {method} (only stored and deflate are read)")
            }
            ZipError::HeaderMismatch { name } => write!(f, "zip entry {name:?}: local header disagrees with the central directory"),
            ZipError::Overlap { name } => write!(f, "zip entry {name:?} overlaps another entry or the central directory"),
            ZipError::TooLarge { name, bytes, limit } => write!(f, "zip entry {name:?}: {bytes} bytes exceed the {limit} limit"),
            ZipError::RatioExceeded { name, compressed, uncompressed, max_ratio } => write!(
                f,
                "zip entry {name:?} inflates {compressed} to {uncompressed} bytes, more than {max_ratio}:1 (zip bomb?)"
            ),
            ZipError::Inflate { name } => write!(f, "zip entry {name:?}: corrupt deflate data or wrong declared size"),
            ZipError::Crc { name } => write!(f, "zip entry {name:?}: CRC-32 mismatch"),
            ZipError::NotFound { name } => write!(f, "zip entry {name:?} not found"),
        }
    }
}

impl std::error::Error for ZipError {}

/// One central-directory entry.
#[derive(Clone, Debug)]
pub struct ZipEntry {
    pub name: String,
    pub method: u16,
    pub crc32: u32,
    pub compressed: u64,
    pub uncompressed: u64,
    /// Offset of the entry's data (after the local header).
    data_start: u64,
    header_start: u64,
}

/// A validated archive over borrowed bytes.
pub struct ZipArchive<'a> {
    bytes: &'a [u8],
    entries: Vec<ZipEntry>,
    by_name: BTreeMap<String, usize>,
    limits: ZipLimits,
    inflated: std::cell::Cell<u64>,
}

fn rd16(b: &[u8], o: usize) -> u16 {
    u16::from_le_bytes([b[o], b[o + 1]])
}
fn rd32(b: &[u8], o: usize) -> u32 {
    u32::from_le_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]])
}
fn rd64(b: &[u8], o: usize) -> u64 {
    u64::from_le_bytes(b[o..o + 8].try_into().expect("8 bytes"))
}

fn slice<'b>(b: &'b [u8], start: u64, len: u64, what: &'static str) -> Result<&'b [u8], ZipError> {
    let end = start
        .checked_add(len)
        .filter(|&e| e <= b.len() as u64)
        .ok_or(ZipError::Malformed {
            what,
            offset: start,
        })?;
    Ok(&b[start as usize..end as usize])
}

fn name_is_safe(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('/')
        && !name.contains('\\')
        && !name.contains('\0')
        && !(name.len() >= 2 && name.as_bytes()[1] == b':')
        && name.split('/').enumerate().all(|(i, part)| {
            let last = i == name.split('/').count() - 1;
            part != ".." && part != "." && (!part.is_empty() || (last && name.len() > 1))
        })
}

const EOCD_SIG: u32 = 0x0605_4b50;
const EOCD64_LOC_SIG: u32 = 0x0706_4b50;
const EOCD64_SIG: u32 = 0x0606_4b50;
const CDH_SIG: u32 = 0x0201_4b50;
const LFH_SIG: u32 = 0x0403_4b50;

impl<'a> ZipArchive<'a> {
    pub fn parse(bytes: &'a [u8], limits: ZipLimits) -> Result<ZipArchive<'a>, ZipError> {
        if bytes.len() < 22 {
            return Err(ZipError::NoEndRecord);
        }
        // The EOCD is the last 22 bytes plus a comment of at most 65535 bytes; its comment length must reach the
        // end of the file exactly.
        let lowest = bytes.len().saturating_sub(22 + 65_535);
        let mut eocd = None;
        let mut pos = bytes.len() - 22;
        loop {
            if rd32(bytes, pos) == EOCD_SIG
                && pos + 22 + rd16(bytes, pos + 20) as usize == bytes.len()
            {
                eocd = Some(pos);
                break;
            }
            if pos == lowest {
                break;
            }
            pos -= 1;
        }
        let eocd = eocd.ok_or(ZipError::NoEndRecord)?;
        let e = &bytes[eocd..];
        if rd16(e, 4) != 0 || rd16(e, 6) != 0 || rd16(e, 8) != rd16(e, 10) {
            return Err(ZipError::MultiDisk);
        }
        let mut count = u64::from(rd16(e, 10));
        let mut cd_size = u64::from(rd32(e, 12));
        let mut cd_off = u64::from(rd32(e, 16));
        let mut cd_end_limit = eocd as u64;
        if count == 0xFFFF || cd_size == 0xFFFF_FFFF || cd_off == 0xFFFF_FFFF {
            let loc = eocd.checked_sub(20).ok_or(ZipError::Malformed {
                what: "ZIP64 locator",
                offset: eocd as u64,
            })?;
            if rd32(bytes, loc) != EOCD64_LOC_SIG {
                return Err(ZipError::Malformed {
                    what: "ZIP64 locator",
                    offset: loc as u64,
                });
            }
            let rec_off = rd64(bytes, loc + 8);
            let rec = slice(bytes, rec_off, 56, "ZIP64 end record")?;
            if rd32(rec, 0) != EOCD64_SIG {
                return Err(ZipError::Malformed {
                    what: "ZIP64 end record",
                    offset: rec_off,
                });
            }
            if rd32(rec, 16) != 0 || rd32(rec, 20) != 0 || rd64(rec, 24) != rd64(rec, 32) {
                return Err(ZipError::MultiDisk);
            }
            count = rd64(rec, 32);
            cd_size = rd64(rec, 40);
            cd_off = rd64(rec, 48);
            cd_end_limit = rec_off;
        }
        if count > limits.max_entries as u64 {
            return Err(ZipError::TooManyEntries {
                count,
                max: limits.max_entries,
            });
        }
        let cd = slice(bytes, cd_off, cd_size, "central directory")?;
        if cd_off + cd_size > cd_end_limit {
            return Err(ZipError::Malformed {
                what: "central directory",
                offset: cd_off,
            });
        }
        let mut entries = Vec::with_capacity(count as usize);
        let mut by_name = BTreeMap::new();
        let mut p = 0usize;
        for _ in 0..count {
            let off = cd_off + p as u64;
            let h = slice(cd, p as u64, 46, "central directory entry")?;
            if rd32(h, 0) != CDH_SIG {
                return Err(ZipError::Malformed {
                    what: "central directory entry",
                    offset: off,
                });
            }
            let flags = rd16(h, 8);
            let method = rd16(h, 10);
            let crc32 = rd32(h, 16);
            let mut compressed = u64::from(rd32(h, 20));
            let mut uncompressed = u64::from(rd32(h, 24));
            let (n_len, x_len, c_len) =
                (rd16(h, 28) as u64, rd16(h, 30) as u64, rd16(h, 32) as u64);
            let disk = rd16(h, 34);
            let mut header_start = u64::from(rd32(h, 42));
            let name_bytes = slice(cd, p as u64 + 46, n_len, "entry name")?;
            let extra = slice(cd, p as u64 + 46 + n_len, x_len, "entry extra field")?;
            slice(cd, p as u64 + 46 + n_len + x_len, c_len, "entry comment")?;
            let name =
                String::from_utf8(name_bytes.to_vec()).map_err(|_| ZipError::UnsafeName {
                    name: String::from_utf8_lossy(name_bytes).into_owned(),
                })?;
            // ZIP64 extra field: the 0xFFFFFFFF fields follow in order.
            let mut x = 0usize;
            while x + 4 <= extra.len() {
                let (id, size) = (rd16(extra, x), rd16(extra, x + 2) as usize);
                let body = extra.get(x + 4..x + 4 + size).ok_or(ZipError::Malformed {
                    what: "extra field",
                    offset: off,
                })?;
                if id == 0x0001 {
                    let mut q = 0usize;
                    let mut next = |v: &mut u64| -> Result<(), ZipError> {
                        if *v == 0xFFFF_FFFF {
                            let b = body.get(q..q + 8).ok_or(ZipError::Malformed {
                                what: "ZIP64 extra field",
                                offset: off,
                            })?;
                            *v = u64::from_le_bytes(b.try_into().expect("8 bytes"));
                            q += 8;
                        }
                        Ok(())
                    };
                    next(&mut uncompressed)?;
                    next(&mut compressed)?;
                    next(&mut header_start)?;
                }
                x += 4 + size;
            }
            if disk != 0 && disk != 0xFFFF {
                return Err(ZipError::MultiDisk);
            }
            if !name_is_safe(&name) {
                return Err(ZipError::UnsafeName { name });
            }
            if flags & 0x1 != 0 || flags & 0x40 != 0 {
                return Err(ZipError::Encrypted { name });
            }
            if method != 0 && method != 8 {
                return Err(ZipError::UnsupportedMethod { name, method });
            }
            if uncompressed > limits.max_entry_bytes {
                return Err(ZipError::TooLarge {
                    name,
                    bytes: uncompressed,
                    limit: "entry size",
                });
            }
            if method == 0 && compressed != uncompressed {
                return Err(ZipError::HeaderMismatch { name });
            }
            if method == 8 && uncompressed > compressed.max(1).saturating_mul(limits.max_ratio) {
                return Err(ZipError::RatioExceeded {
                    name,
                    compressed,
                    uncompressed,
                    max_ratio: limits.max_ratio,
                });
            }
            let lfh = slice(bytes, header_start, 30, "local header")?;
            if rd32(lfh, 0) != LFH_SIG {
                return Err(ZipError::Malformed {
                    what: "local header",
                    offset: header_start,
                });
            }
            let (ln, lx) = (rd16(lfh, 26) as u64, rd16(lfh, 28) as u64);
            let lname = slice(bytes, header_start + 30, ln, "local header name")?;
            if lname != name.as_bytes() || rd16(lfh, 8) != method {
                return Err(ZipError::HeaderMismatch { name });
            }
            let data_start = header_start + 30 + ln + lx;
            slice(bytes, data_start, compressed, "entry data")?;
            if by_name.insert(name.clone(), entries.len()).is_some() {
                return Err(ZipError::DuplicateName { name });
            }
            entries.push(ZipEntry {
                name,
                method,
                crc32,
                compressed,
                uncompressed,
                data_start,
                header_start,
            });
            p += 46 + (n_len + x_len + c_len) as usize;
        }
        // Entries (local header through data) must not overlap each other or the central directory.
        let mut spans: Vec<(u64, u64, usize)> = entries
            .iter()
            .enumerate()
            .map(|(i, e)| (e.header_start, e.data_start + e.compressed, i))
            .collect();
        spans.push((cd_off, cd_off + cd_size.max(1), usize::MAX));
        spans.sort();
        for w in spans.windows(2) {
            if w[1].0 < w[0].1 {
                let i = if w[1].2 == usize::MAX { w[0].2 } else { w[1].2 };
                return Err(ZipError::Overlap {
                    name: entries[i].name.clone(),
                });
            }
        }
        Ok(ZipArchive {
            bytes,
            entries,
            by_name,
            limits,
            inflated: std::cell::Cell::new(0),
        })
    }

    pub fn entries(&self) -> &[ZipEntry] {
        &self.entries
    }

    pub fn entry(&self, name: &str) -> Option<&ZipEntry> {
        self.by_name.get(name).map(|&i| &self.entries[i])
    }

    /// The uncompressed bytes of `name`, CRC-checked. Borrowed for stored entries, inflated (within the limits)
    /// for deflated ones.
    pub fn read(&self, name: &str) -> Result<std::borrow::Cow<'a, [u8]>, ZipError> {
        let e = self.entry(name).ok_or_else(|| ZipError::NotFound {
            name: name.to_string(),
        })?;
        let raw = &self.bytes[e.data_start as usize..(e.data_start + e.compressed) as usize];
        let total = self.inflated.get().saturating_add(e.uncompressed);
        if total > self.limits.max_total_bytes {
            return Err(ZipError::TooLarge {
                name: e.name.clone(),
                bytes: total,
                limit: "total size",
            });
        }
        let data: std::borrow::Cow<'a, [u8]> = if e.method == 0 {
            std::borrow::Cow::Borrowed(raw)
        } else {
            // Inflate into a buffer bounded by the declared size: a stream that produces more is rejected.
            let out =
                miniz_oxide::inflate::decompress_to_vec_with_limit(raw, e.uncompressed as usize)
                    .map_err(|_| ZipError::Inflate {
                        name: e.name.clone(),
                    })?;
            if out.len() as u64 != e.uncompressed {
                return Err(ZipError::Inflate {
                    name: e.name.clone(),
                });
            }
            std::borrow::Cow::Owned(out)
        };
        if crc32(&data) != e.crc32 {
            return Err(ZipError::Crc {
                name: e.name.clone(),
            });
        }
        self.inflated.set(total);
        Ok(data)
    }
}

const fn crc32_table() -> [u32; 256] {
    let mut t = [0u32; 256];
    let mut i = 0;
    while i < 256 {
        let mut c = i as u32;
        let mut k = 0;
        while k < 8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
            k += 1;
        }
        t[i] = c;
        i += 1;
    }
    t
}

static CRC32: [u32; 256] = crc32_table();

/// CRC-32 (IEEE, as zip uses it).
pub fn crc32(data: &[u8]) -> u32 {
    let mut c = !0u32;
    for &b in data {
        c = CRC32[((c ^ u32::from(b)) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
    }

    #[test]
    fn unsafe_names() {
        for n in [
            "../x",
            "a/../b",
            "/etc/passwd",
            "a\\b",
            "C:x",
            "",
            "a//b",
            "./a",
            "a\0b",
        ] {
            assert!(!name_is_safe(n), "{n:?}");
        }
        for n in ["archive/data.pkl", "archive/data/0", "a/", "x"] {
            assert!(name_is_safe(n), "{n:?}");
        }
    }
}
