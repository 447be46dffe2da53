//! Reading checkpoints into a plain name -> tensor map: PyTorch `.pt` (zip + pickle, read by our own defensive
//! readers; no Python involved) and `.safetensors` (read with the safetensors crate).

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::fmt;

use half::{bf16, f16};

use super::pickle::{self, PickleError, PickleLimits, StorageDtype, TensorDesc, Value};
use super::zip::{ZipArchive, ZipError, ZipLimits};

/// Tensor values, widened: floats to f32 (the engine's compute type), integers to i64.
#[derive(Clone, Debug, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    I64(Vec<i64>),
}

/// One checkpoint tensor, contiguous, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct CkptTensor {
    pub shape: Vec<u64>,
    pub values: Values,
    /// The dtype it was stored in (`f32`, `f16`, `i64`, ...).
    pub stored: &'static str,
}

/// A checkpoint's state dict.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Checkpoint {
    pub tensors: BTreeMap<String, CkptTensor>,
    pub metadata: BTreeMap<String, String>,
}

/// Bounds for reading a checkpoint.
#[derive(Clone, Copy, Debug)]
pub struct Limits {
    pub zip: ZipLimits,
    pub pickle: PickleLimits,
    /// Most tensors in a state dict.
    pub max_tensors: usize,
    /// Most elements of one materialised tensor (after applying strides).
    pub max_tensor_elements: u64,
    /// Most elements materialised over the whole checkpoint.
    pub max_total_elements: u64,
    /// Most elements a view may have per element of its storage: a stride-0 (expanded) view of a tiny storage
    /// would otherwise be materialised to gigabytes.
    pub max_view_expansion: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            zip: ZipLimits::default(),
            pickle: PickleLimits::default(),
            max_tensors: 1 << 16,
            max_tensor_elements: 1 << 30,
            max_total_elements: 4 << 30,
            max_view_expansion: 16,
        }
    }
}

/// Why a checkpoint could not be read.
#[derive(Debug)]
pub enum CheckpointError {
    /// The zip container is malformed or hostile.
    Zip(ZipError),
    /// The pickle is malformed or hostile.
    Pickle(PickleError),
    /// The archive does not have the layout torch.save writes.
    Layout(String),
    /// The pickle's result is not a state dict of tensors.
    NotAStateDict(String),
    /// A tensor's storage does not hold what the tensor claims (size mismatch, out-of-bounds view).
    Storage { tensor: String, detail: String },
    /// A limit was exceeded.
    TooLarge { what: String, limit: &'static str },
    /// The safetensors container is malformed.
    Safetensors(String),
    /// A dtype the converter does not read.
    Dtype { tensor: String, dtype: String },
    /// The format is not recognised (neither a torch zip archive nor safetensors).
    UnknownFormat(&'static str),
}

impl fmt::Display for CheckpointError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CheckpointError::Zip(e) => write!(f, "{e}"),
            CheckpointError::Pickle(e) => write!(f, "{e}"),
            CheckpointError::Layout(m) => write!(f, "not a torch.save archive: {m}"),
            CheckpointError::NotAStateDict(m) => write!(f, "not a state dict: {m}"),
            CheckpointError::Storage { tensor, detail } => write!(f, "tensor {tensor}: {detail}"),
            CheckpointError::TooLarge { what, limit } => {
                write!(f, "{what} exceeds the {limit} limit")
            }
            CheckpointError::Safetensors(m) => write!(f, "safetensors: {m}"),
            CheckpointError::Dtype { tensor, dtype } => {
                write!(f, "tensor {tensor}: dtype {dtype} is not supported")
            }
            CheckpointError::UnknownFormat(m) => write!(f, "{m}"),
        }
    }
}

impl std::error::Error for CheckpointError {}

impl From<ZipError> for CheckpointError {
    fn from(e: ZipError) -> Self {
        CheckpointError::Zip(e)
    }
}

impl From<PickleError> for CheckpointError {
    fn from(e: PickleError) -> Self {
        CheckpointError::Pickle(e)
    }
}

fn dtype_name(d: StorageDtype) -> &'static str {
    match d {
        StorageDtype::F32 => "f32",
        StorageDtype::F64 => "f64",
        StorageDtype::F16 => "f16",
        StorageDtype::Bf16 => "bf16",
        StorageDtype::I64 => "i64",
        StorageDtype::I32 => "i32",
        StorageDtype::I16 => "i16",
        StorageDtype::I8 => "i8",
        StorageDtype::U8 => "u8",
        StorageDtype::Bool => "bool",
    }
}

fn decode(d: StorageDtype, b: &[u8], n: usize, index: impl Fn(usize) -> usize) -> Values {
    let s = d.size();
    let at = |i: usize| &b[index(i) * s..index(i) * s + s];
    match d {
        StorageDtype::F32 => Values::F32(
            (0..n)
                .map(|i| f32::from_le_bytes(at(i).try_into().expect("4")))
                .collect(),
        ),
        StorageDtype::F64 => Values::F32(
            (0..n)
                .map(|i| f64::from_le_bytes(at(i).try_into().expect("8")) as f32)
                .collect(),
        ),
        StorageDtype::F16 => Values::F32(
            (0..n)
                .map(|i| f16::from_le_bytes(at(i).try_into().expect("2")).to_f32())
                .collect(),
        ),
        StorageDtype::Bf16 => Values::F32(
            (0..n)
                .map(|i| bf16::from_le_bytes(at(i).try_into().expect("2")).to_f32())
                .collect(),
        ),
        StorageDtype::I64 => Values::I64(
            (0..n)
                .map(|i| i64::from_le_bytes(at(i).try_into().expect("8")))
                .collect(),
        ),
        StorageDtype::I32 => Values::I64(
            (0..n)
                .map(|i| i64::from(i32::from_le_bytes(at(i).try_into().expect("4"))))
                .collect(),
        ),
        StorageDtype::I16 => Values::I64(
            (0..n)
                .map(|i| i64::from(i16::from_le_bytes(at(i).try_into().expect("2"))))
                .collect(),
        ),
        StorageDtype::I8 => Values::I64((0..n).map(|i| i64::from(at(i)[0] as i8)).collect()),
        StorageDtype::U8 | StorageDtype::Bool => {
            Values::I64((0..n).map(|i| i64::from(at(i)[0])).collect())
        }
    }
}

/// Materialises a strided view as a contiguous tensor after checking it lies inside its storage.
fn materialise(
    name: &str,
    t: &TensorDesc,
    storage: &[u8],
    limits: &Limits,
) -> Result<CkptTensor, CheckpointError> {
    let serr = |detail: String| CheckpointError::Storage {
        tensor: name.to_string(),
        detail,
    };
    let elem = t.storage.dtype.size() as u64;
    // CVE-2026-24747 was a storage smaller than the tensor read from it: the archive entry must hold exactly the
    // element count the persistent id declares.
    if storage.len() as u64
        != t.storage
            .numel
            .checked_mul(elem)
            .ok_or_else(|| serr("storage size overflows".into()))?
    {
        return Err(serr(format!(
            "storage {} has {} bytes, its declaration needs {} elements of {} bytes",
            t.storage.key,
            storage.len(),
            t.storage.numel,
            elem
        )));
    }
    let numel = t
        .size
        .iter()
        .try_fold(1u64, |a, &d| a.checked_mul(d))
        .ok_or_else(|| serr("element count overflows".into()))?;
    if numel > limits.max_tensor_elements {
        return Err(CheckpointError::TooLarge {
            what: format!("tensor {name} ({numel} elements)"),
            limit: "tensor elements",
        });
    }
    if numel > 0 {
        let span = t
            .size
            .iter()
            .zip(&t.stride)
            .try_fold(t.offset, |a, (&d, &s)| {
                (d - 1).checked_mul(s).and_then(|x| a.checked_add(x))
            })
            .ok_or_else(|| serr("view extent overflows".into()))?;
        if span >= t.storage.numel {
            return Err(serr(format!(
                "view (offset {}, size {:?}, stride {:?}) reaches element {span} of a {}-element storage",
                t.offset, t.size, t.stride, t.storage.numel
            )));
        }
    }
    if numel
        > t.storage
            .numel
            .max(1)
            .saturating_mul(limits.max_view_expansion)
    {
        return Err(CheckpointError::TooLarge {
            what: format!(
                "tensor {name}: a view of {numel} elements over a {}-element storage",
                t.storage.numel
            ),
            limit: "view expansion",
        });
    }
    let n = numel as usize;
    let rank = t.size.len();
    let mut contiguous_stride = vec![1u64; rank];
    for d in (0..rank.saturating_sub(1)).rev() {
        // Saturating: a stride that does not fit is not the contiguous one, whatever the view says.
        contiguous_stride[d] = contiguous_stride[d + 1].saturating_mul(t.size[d + 1]);
    }
    let contiguous = (0..rank).all(|d| t.size[d] <= 1 || t.stride[d] == contiguous_stride[d]);
    let values = if contiguous {
        let off = t.offset as usize;
        decode(t.storage.dtype, storage, n, |i| off + i)
    } else {
        // Non-contiguous (transposed or expanded) view: gather element by element in row-major order.
        let size: Vec<usize> = t.size.iter().map(|&d| d as usize).collect();
        let stride: Vec<usize> = t.stride.iter().map(|&d| d as usize).collect();
        let off = t.offset as usize;
        decode(t.storage.dtype, storage, n, |i| {
            let (mut rem, mut idx) = (i, off);
            for d in (0..rank).rev() {
                idx += (rem % size[d]) * stride[d];
                rem /= size[d];
            }
            idx
        })
    };
    Ok(CkptTensor {
        shape: t.size.clone(),
        values,
        stored: dtype_name(t.storage.dtype),
    })
}

/// Keys under which training code commonly nests the state dict beside its own entries
/// (`torch.save({"state_dict": model.state_dict(), "epoch": 3, ...})`), tried in this order.
pub const NESTED_STATE_DICT_KEYS: [&str; 3] = ["state_dict", "model", "model_state_dict"];

type DictNode = std::rc::Rc<pickle::Node<std::cell::RefCell<Vec<(Value, Value)>>>>;

/// The state dict inside a wrapping checkpoint: when some top-level value is not a tensor, the dict under the
/// first of [`NESTED_STATE_DICT_KEYS`] the checkpoint has (one level only). `None`: use the top level.
fn nested_state_dict(items: &[(Value, Value)]) -> Option<DictNode> {
    if items.iter().all(|(_, v)| matches!(v, Value::Tensor(_))) {
        return None;
    }
    NESTED_STATE_DICT_KEYS.iter().find_map(|want| {
        items.iter().find_map(|(k, v)| match (k, v) {
            (Value::Str(k), Value::Dict(d)) if &**k == *want => Some(d.clone()),
            _ => None,
        })
    })
}

/// Reads a `torch.save` zip archive holding a state dict, either at the top or nested under one of
/// [`NESTED_STATE_DICT_KEYS`].
pub fn read_pt(bytes: &[u8], limits: &Limits) -> Result<Checkpoint, CheckpointError> {
    let zip = ZipArchive::parse(bytes, limits.zip)?;
    let pkls: Vec<&str> = zip
        .entries()
        .iter()
        .map(|e| e.name.as_str())
        .filter(|n| n.ends_with("/data.pkl"))
        .collect();
    let [pkl] = pkls[..] else {
        return Err(CheckpointError::Layout(format!(
            "expected one <archive>/data.pkl, found {}",
            pkls.len()
        )));
    };
    let prefix = &pkl[..pkl.len() - "data.pkl".len()];
    if prefix.len() < 2 || prefix[..prefix.len() - 1].contains('/') {
        return Err(CheckpointError::Layout(format!(
            "data.pkl at {pkl:?} is not in a top-level folder"
        )));
    }
    if let Some(e) = zip.entries().iter().find(|e| !e.name.starts_with(prefix)) {
        return Err(CheckpointError::Layout(format!(
            "entry {:?} is outside the archive folder {prefix:?}",
            e.name
        )));
    }
    if zip.entry(&format!("{prefix}byteorder")).is_some() {
        let bo = zip.read(&format!("{prefix}byteorder"))?;
        if &bo[..] != b"little" {
            return Err(CheckpointError::Layout(format!(
                "byte order {:?} is not little",
                String::from_utf8_lossy(&bo)
            )));
        }
    }
    let pickle_bytes = zip.read(pkl)?;
    let top = pickle::load(&pickle_bytes, limits.pickle)?;
    let Value::Dict(top) = top else {
        return Err(CheckpointError::NotAStateDict(
            "the pickle's result is not a dict".into(),
        ));
    };
    let nested = nested_state_dict(&top.borrow());
    let items = nested.unwrap_or(top);
    let items = items.borrow();
    if items.len() > limits.max_tensors {
        return Err(CheckpointError::TooLarge {
            what: format!("{} tensors", items.len()),
            limit: "tensor count",
        });
    }
    let mut storages: HashMap<String, Cow<'_, [u8]>> = HashMap::new();
    let mut out = Checkpoint::default();
    let mut total = 0u64;
    for (k, v) in items.iter() {
        let Value::Str(name) = k else {
            return Err(CheckpointError::NotAStateDict(
                "a key is not a string".into(),
            ));
        };
        let Value::Tensor(t) = v else {
            return Err(CheckpointError::NotAStateDict(format!(
                "value of {name:?} is not a tensor"
            )));
        };
        if !storages.contains_key(&t.storage.key) {
            let data = zip
                .read(&format!("{prefix}data/{}", t.storage.key))
                .map_err(|e| match e {
                    ZipError::NotFound { name: entry } => CheckpointError::Storage {
                        tensor: name.to_string(),
                        detail: format!("storage entry {entry} is missing"),
                    },
                    other => CheckpointError::Zip(other),
                })?;
            storages.insert(t.storage.key.clone(), data);
        }
        let tensor = materialise(name, t, &storages[&t.storage.key], limits)?;
        total += tensor.shape.iter().product::<u64>();
        if total > limits.max_total_elements {
            return Err(CheckpointError::TooLarge {
                what: "the checkpoint's tensors".into(),
                limit: "total elements",
            });
        }
        if out.tensors.insert(name.to_string(), tensor).is_some() {
            return Err(CheckpointError::NotAStateDict(format!(
                "key {name:?} appears twice"
            )));
        }
    }
    Ok(out)
}

/// Reads a safetensors checkpoint.
pub fn read_safetensors(bytes: &[u8], limits: &Limits) -> Result<Checkpoint, CheckpointError> {
    use safetensors::tensor::{Dtype, SafeTensors};
    let err = |e: safetensors::SafeTensorError| CheckpointError::Safetensors(e.to_string());
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(err)?;
    let st = SafeTensors::deserialize(bytes).map_err(err)?;
    let names = st.names();
    if names.len() > limits.max_tensors {
        return Err(CheckpointError::TooLarge {
            what: format!("{} tensors", names.len()),
            limit: "tensor count",
        });
    }
    let mut out = Checkpoint::default();
    if let Some(m) = meta.metadata() {
        out.metadata = m.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    }
    for name in names {
        let v = st.tensor(name).map_err(err)?;
        let dt = match v.dtype() {
            Dtype::F32 => StorageDtype::F32,
            Dtype::F64 => StorageDtype::F64,
            Dtype::F16 => StorageDtype::F16,
            Dtype::BF16 => StorageDtype::Bf16,
            Dtype::I64 => StorageDtype::I64,
            Dtype::I32 => StorageDtype::I32,
            Dtype::I16 => StorageDtype::I16,
            Dtype::I8 => StorageDtype::I8,
            Dtype::U8 => StorageDtype::U8,
            Dtype::BOOL => StorageDtype::Bool,
            other => {
                return Err(CheckpointError::Dtype {
                    tensor: name.to_string(),
                    dtype: format!("{other:?}"),
                })
            }
        };
        let shape: Vec<u64> = v.shape().iter().map(|&d| d as u64).collect();
        let n = v.data().len() / dt.size();
        out.tensors.insert(
            name.to_string(),
            CkptTensor {
                shape,
                values: decode(dt, v.data(), n, |i| i),
                stored: dtype_name(dt),
            },
        );
    }
    Ok(out)
}

/// Reads either format, chosen by content: `PK\x03\x04` is a torch.save zip, otherwise safetensors.
pub fn read_checkpoint(bytes: &[u8], limits: &Limits) -> Result<Checkpoint, CheckpointError> {
    if bytes.starts_with(b"PK\x03\x04") {
        read_pt(bytes, limits)
    } else if bytes.len() >= 9 && bytes[8] == b'{' {
        read_safetensors(bytes, limits)
    } else if bytes.first() == Some(&0x80) {
        Err(CheckpointError::UnknownFormat(
            "legacy (non-zip) torch pickle; re-save it with torch.save's default zip format",
        ))
    } else {
        Err(CheckpointError::UnknownFormat(
            "neither a torch.save zip archive nor a safetensors file",
        ))
    }
}
