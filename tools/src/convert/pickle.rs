//! A closed-world reader for the pickles inside PyTorch checkpoints.
//!
//! This is not a Python unpickler: nothing is imported and nothing is called. It understands a closed set of
//! opcodes (protocols 2 to 5) and a short allowlist of globals, exactly what `torch.save(model.state_dict())`
//! produces: `collections.OrderedDict`, `torch._utils._rebuild_tensor_v2`, `torch._utils._rebuild_parameter` and
//! the typed storage classes. A `REDUCE` of an allowlisted global is *interpreted* (it builds a tensor
//! description); any other global, and the object-building opcodes (`INST`, `OBJ`, `NEWOBJ`, `NEWOBJ_EX`, `EXT*`,
//! text `PERSID`), are errors at the point they appear. Lengths are checked against the remaining input before
//! anything is allocated, and the stack depth, mark depth, memo size and container sizes are bounded.

use std::cell::{Cell, RefCell};
use std::fmt;
use std::ops::Deref;
use std::rc::Rc;

/// Bounds applied while reading a pickle.
#[derive(Clone, Copy, Debug)]
pub struct PickleLimits {
    pub max_bytes: usize,
    pub max_stack: usize,
    pub max_marks: usize,
    pub max_memo: usize,
    pub max_string: usize,
    pub max_items: usize,
    pub max_depth: u32,
}

impl Default for PickleLimits {
    fn default() -> Self {
        PickleLimits {
            max_bytes: 256 << 20,
            max_stack: 1 << 16,
            max_marks: 1 << 10,
            max_memo: 1 << 20,
            max_string: 1 << 16,
            max_items: 1 << 20,
            // A state dict nests about 4 deep (dict, REDUCE arguments, persistent id tuple).
            max_depth: 32,
        }
    }
}

/// Storage element types of PyTorch's typed storages.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StorageDtype {
    F32,
    F64,
    F16,
    Bf16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl StorageDtype {
    pub fn size(self) -> usize {
        match self {
            StorageDtype::F64 | StorageDtype::I64 => 8,
            StorageDtype::F32 | StorageDtype::I32 => 4,
            StorageDtype::F16 | StorageDtype::Bf16 | StorageDtype::I16 => 2,
            StorageDtype::I8 | StorageDtype::U8 | StorageDtype::Bool => 1,
        }
    }

    fn from_class(name: &str) -> Option<StorageDtype> {
        Some(match name {
            "FloatStorage" => StorageDtype::F32,
            "DoubleStorage" => StorageDtype::F64,
            "HalfStorage" => StorageDtype::F16,
            "BFloat16Storage" => StorageDtype::Bf16,
            "LongStorage" => StorageDtype::I64,
            "IntStorage" => StorageDtype::I32,
            "ShortStorage" => StorageDtype::I16,
            "CharStorage" => StorageDtype::I8,
            "ByteStorage" => StorageDtype::U8,
            "BoolStorage" => StorageDtype::Bool,
            _ => return None,
        })
    }
}

/// The allowlisted globals.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Global {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    Storage(StorageDtype),
}

/// A storage reference from a persistent id: `('storage', StorageClass, key, location, numel)`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StorageRef {
    pub dtype: StorageDtype,
    pub key: String,
    pub numel: u64,
}

/// A tensor view over a storage: element offset, sizes and strides (elements), as `_rebuild_tensor_v2` receives.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorDesc {
    pub storage: StorageRef,
    pub offset: u64,
    pub size: Vec<u64>,
    pub stride: Vec<u64>,
}

/// A container with its nesting depth (1 + the deepest container inside it; scalars count 0).
///
/// A list or dict is *sealed* once it has been placed inside another container: adding to it afterwards is refused.
/// `torch.save` fills every container before it nests it, and sealing is what keeps the recorded depth exact (an
/// unsealed container only holds sealed ones, so its depth is the maximum over its items) and rules out cycles (a
/// container can only come to contain itself directly, which is refused). Depth is bounded by
/// [`PickleLimits::max_depth`], so dropping, printing or walking a value never recurses more than that.
#[derive(Debug)]
pub struct Node<T> {
    depth: Cell<u32>,
    sealed: Cell<bool>,
    items: T,
}

impl<T> Node<T> {
    fn new(items: T, depth: u32) -> Rc<Self> {
        Rc::new(Node {
            depth: Cell::new(depth),
            sealed: Cell::new(false),
            items,
        })
    }
}

impl<T> Deref for Node<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.items
    }
}

/// A value on the pickle stack.
#[derive(Clone, Debug)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    Tuple(Rc<Node<Vec<Value>>>),
    List(Rc<Node<RefCell<Vec<Value>>>>),
    Dict(Rc<Node<RefCell<Vec<(Value, Value)>>>>),
    Global(Global),
    Storage(Rc<StorageRef>),
    Tensor(Rc<TensorDesc>),
}

impl Value {
    fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::Tuple(_) => "tuple",
            Value::List(_) => "list",
            Value::Dict(_) => "dict",
            Value::Global(_) => "global",
            Value::Storage(_) => "storage",
            Value::Tensor(_) => "tensor",
        }
    }

    /// The nesting depth: 0 for scalars, 1 + the deepest item for containers.
    fn depth(&self) -> u32 {
        match self {
            Value::Tuple(n) => n.depth.get(),
            Value::List(n) => n.depth.get(),
            Value::Dict(n) => n.depth.get(),
            _ => 0,
        }
    }

    /// Marks a list or dict as placed inside `into` (sealed from then on); whether it is `into` itself.
    fn seal_into(&self, into: *const ()) -> bool {
        let (sealed, at) = match self {
            Value::List(n) => (&n.sealed, Rc::as_ptr(n) as *const ()),
            Value::Dict(n) => (&n.sealed, Rc::as_ptr(n) as *const ()),
            _ => return false,
        };
        sealed.set(true);
        at == into
    }
}

/// Why a pickle was rejected.
#[derive(Debug, Clone, PartialEq)]
pub enum PickleError {
    /// The input ended inside an opcode or before STOP.
    Truncated { offset: usize },
    /// An opcode outside the closed set (for example INST, OBJ, NEWOBJ).
    ForbiddenOpcode {
        opcode: u8,
        name: &'static str,
        offset: usize,
    },
    /// A global outside the allowlist (for example os.system, builtins.eval).
    ForbiddenGlobal {
        module: String,
        name: String,
        offset: usize,
    },
    /// A REDUCE/BUILD/persistent id whose arguments are not the expected form.
    BadCall {
        what: &'static str,
        detail: String,
        offset: usize,
    },
    /// A stack or container operation on the wrong value types, or an empty stack.
    BadStack { detail: String, offset: usize },
    /// A memo reference to an index never stored.
    BadMemo { index: u64, offset: usize },
    /// A limit was exceeded (`limit` names it).
    Limit { limit: &'static str, offset: usize },
    /// Bytes after STOP.
    TrailingData { offset: usize },
    /// Text that is not UTF-8.
    BadUtf8 { offset: usize },
    /// The protocol is above 5.
    UnsupportedProtocol { version: u8 },
}

impl fmt::Display for PickleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PickleError::Truncated { offset } => write!(f, "pickle truncated at byte {offset}"),
            PickleError::ForbiddenOpcode {
                opcode,
                name,
                offset,
            } => {
                write!(
                    f,
                    "pickle opcode {name} (0x{opcode:02x}) at byte {offset} is not allowed"
                )
            }
            PickleError::ForbiddenGlobal {
                module,
                name,
                offset,
            } => {
                write!(f, "pickle global {module}.{name} at byte {offset} is not allowed (nothing is imported)")
            }
            PickleError::BadCall {
                what,
                detail,
                offset,
            } => write!(f, "pickle {what} at byte {offset}: {detail}"),
            PickleError::BadStack { detail, offset } => {
                write!(f, "pickle at byte {offset}: {detail}")
            }
            PickleError::BadMemo { index, offset } => write!(
                f,
                "pickle at byte {offset}: memo entry {index} does not exist"
            ),
            PickleError::Limit { limit, offset } => {
                write!(f, "pickle at byte {offset} exceeds the {limit} limit")
            }
            PickleError::TrailingData { offset } => {
                write!(f, "pickle has data after STOP at byte {offset}")
            }
            PickleError::BadUtf8 { offset } => {
                write!(f, "pickle string at byte {offset} is not UTF-8")
            }
            PickleError::UnsupportedProtocol { version } => {
                write!(f, "pickle protocol {version} is not supported")
            }
        }
    }
}

impl std::error::Error for PickleError {}

fn forbidden_name(op: u8) -> &'static str {
    match op {
        b'i' => "INST",
        b'o' => "OBJ",
        0x81 => "NEWOBJ",
        0x92 => "NEWOBJ_EX",
        0x82 => "EXT1",
        0x83 => "EXT2",
        0x84 => "EXT4",
        b'P' => "PERSID",
        b'I' => "INT",
        b'L' => "LONG",
        b'F' => "FLOAT",
        b'S' => "STRING",
        b'V' => "UNICODE",
        b'g' => "GET",
        b'p' => "PUT",
        b'T' => "BINSTRING",
        b'U' => "SHORT_BINSTRING",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        0x8a => "LONG1",
        0x8b => "LONG4",
        0x90 => "ADDITEMS",
        0x8f => "EMPTY_SET",
        0x91 => "FROZENSET",
        _ => "unknown",
    }
}

struct Machine<'p> {
    data: &'p [u8],
    pos: usize,
    op_at: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: std::collections::HashMap<u64, Value>,
    limits: PickleLimits,
}

impl<'p> Machine<'p> {
    fn take(&mut self, n: usize) -> Result<&'p [u8], PickleError> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or(PickleError::Truncated { offset: self.pos })?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<u16, PickleError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Result<u32, PickleError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Result<u64, PickleError> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }

    fn string(&mut self, len: u64) -> Result<Value, PickleError> {
        if len > self.limits.max_string as u64 {
            return Err(PickleError::Limit {
                limit: "string length",
                offset: self.op_at,
            });
        }
        let at = self.pos;
        let b = self.take(len as usize)?;
        let s = std::str::from_utf8(b).map_err(|_| PickleError::BadUtf8 { offset: at })?;
        Ok(Value::Str(Rc::from(s)))
    }

    fn bytes(&mut self, len: u64) -> Result<Value, PickleError> {
        if len > self.limits.max_string as u64 {
            return Err(PickleError::Limit {
                limit: "bytes length",
                offset: self.op_at,
            });
        }
        Ok(Value::Bytes(Rc::from(self.take(len as usize)?)))
    }

    fn push(&mut self, v: Value) -> Result<(), PickleError> {
        if self.stack.len() >= self.limits.max_stack {
            return Err(PickleError::Limit {
                limit: "stack depth",
                offset: self.op_at,
            });
        }
        self.stack.push(v);
        Ok(())
    }

    fn pop(&mut self) -> Result<Value, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(PickleError::BadStack {
                detail: "pop from an empty stack (or past a mark)".into(),
                offset: self.op_at,
            });
        }
        Ok(self.stack.pop().expect("non-empty"))
    }

    fn top(&self) -> Result<&Value, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(PickleError::BadStack {
                detail: "empty stack".into(),
                offset: self.op_at,
            });
        }
        Ok(self.stack.last().expect("non-empty"))
    }

    fn pop_mark(&mut self) -> Result<Vec<Value>, PickleError> {
        let m = self.marks.pop().ok_or(PickleError::BadStack {
            detail: "no MARK to pop to".into(),
            offset: self.op_at,
        })?;
        Ok(self.stack.split_off(m))
    }

    fn memo_put(&mut self, index: u64) -> Result<(), PickleError> {
        let v = self.top()?.clone();
        if !self.memo.contains_key(&index) && self.memo.len() >= self.limits.max_memo {
            return Err(PickleError::Limit {
                limit: "memo size",
                offset: self.op_at,
            });
        }
        self.memo.insert(index, v);
        Ok(())
    }

    fn memo_get(&mut self, index: u64) -> Result<(), PickleError> {
        let v = self.memo.get(&index).cloned().ok_or(PickleError::BadMemo {
            index,
            offset: self.op_at,
        })?;
        self.push(v)
    }

    fn global(&self, module: &str, name: &str) -> Result<Global, PickleError> {
        let g = match (module, name) {
            ("collections", "OrderedDict") => Some(Global::OrderedDict),
            ("torch._utils", "_rebuild_tensor_v2") => Some(Global::RebuildTensorV2),
            ("torch._utils", "_rebuild_parameter") => Some(Global::RebuildParameter),
            ("torch", cls) => StorageDtype::from_class(cls).map(Global::Storage),
            _ => None,
        };
        g.ok_or_else(|| PickleError::ForbiddenGlobal {
            module: module.to_string(),
            name: name.to_string(),
            offset: self.op_at,
        })
    }

    fn bad_call(&self, what: &'static str, detail: impl Into<String>) -> PickleError {
        PickleError::BadCall {
            what,
            detail: detail.into(),
            offset: self.op_at,
        }
    }

    fn reduce(&mut self) -> Result<(), PickleError> {
        let args = self.pop()?;
        let callable = self.pop()?;
        let Value::Tuple(args) = args else {
            return Err(self.bad_call(
                "REDUCE",
                format!("arguments are a {}, not a tuple", args.kind()),
            ));
        };
        let v = match callable {
            Value::Global(Global::OrderedDict) => {
                if !args.is_empty() {
                    return Err(self.bad_call("REDUCE", "OrderedDict takes no arguments here"));
                }
                Value::Dict(Node::new(RefCell::new(Vec::new()), 1))
            }
            Value::Global(Global::RebuildTensorV2) => self.rebuild_tensor(&args)?,
            Value::Global(Global::RebuildParameter) => match args.first() {
                Some(Value::Tensor(t)) if args.len() == 3 => Value::Tensor(t.clone()),
                _ => {
                    return Err(self.bad_call(
                        "REDUCE",
                        "_rebuild_parameter expects (tensor, requires_grad, hooks)",
                    ))
                }
            },
            other => {
                return Err(
                    self.bad_call("REDUCE", format!("a {} is not callable here", other.kind()))
                )
            }
        };
        self.push(v)
    }

    fn uint_list(&self, v: &Value, what: &str) -> Result<Vec<u64>, PickleError> {
        let Value::Tuple(items) = v else {
            return Err(self.bad_call(
                "_rebuild_tensor_v2",
                format!("{what} is a {}, not a tuple", v.kind()),
            ));
        };
        if items.len() > 16 {
            return Err(self.bad_call(
                "_rebuild_tensor_v2",
                format!("{what} has {} dimensions", items.len()),
            ));
        }
        items
            .iter()
            .map(|x| match x {
                Value::Int(i) if *i >= 0 => Ok(*i as u64),
                Value::Int(i) => Err(self.bad_call(
                    "_rebuild_tensor_v2",
                    format!("{what} holds the negative integer {i}"),
                )),
                // The kind only: a value can contain itself (a list appended to itself), so printing it could
                // recurse without end.
                other => Err(self.bad_call(
                    "_rebuild_tensor_v2",
                    format!("{what} holds a {}, not an integer", other.kind()),
                )),
            })
            .collect()
    }

    fn rebuild_tensor(&self, args: &[Value]) -> Result<Value, PickleError> {
        if !(6..=7).contains(&args.len()) {
            return Err(self.bad_call(
                "_rebuild_tensor_v2",
                format!("{} arguments, expected 6 or 7", args.len()),
            ));
        }
        let Value::Storage(storage) = &args[0] else {
            return Err(self.bad_call("_rebuild_tensor_v2", "first argument is not a storage"));
        };
        let Value::Int(offset) = args[1] else {
            return Err(self.bad_call("_rebuild_tensor_v2", "storage offset is not an integer"));
        };
        if offset < 0 {
            return Err(self.bad_call("_rebuild_tensor_v2", "negative storage offset"));
        }
        let size = self.uint_list(&args[2], "size")?;
        let stride = self.uint_list(&args[3], "stride")?;
        if size.len() != stride.len() {
            return Err(self.bad_call("_rebuild_tensor_v2", "size and stride differ in length"));
        }
        Ok(Value::Tensor(Rc::new(TensorDesc {
            storage: (**storage).clone(),
            offset: offset as u64,
            size,
            stride,
        })))
    }

    fn persistent_load(&mut self) -> Result<(), PickleError> {
        let pid = self.pop()?;
        let Value::Tuple(t) = &pid else {
            return Err(self.bad_call("BINPERSID", format!("persistent id is a {}", pid.kind())));
        };
        let form = "expected ('storage', StorageType, key, location, numel) with a plain key";
        let [Value::Str(tag), Value::Global(Global::Storage(dtype)), Value::Str(key), _, Value::Int(numel)] =
            &t[..]
        else {
            return Err(self.bad_call("BINPERSID", form));
        };
        let plain = !key.is_empty()
            && key.len() <= 64
            && key.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_');
        if &**tag != "storage" || *numel < 0 || !plain {
            return Err(self.bad_call("BINPERSID", form));
        }
        let s = StorageRef {
            dtype: *dtype,
            key: key.to_string(),
            numel: *numel as u64,
        };
        self.push(Value::Storage(Rc::new(s)))
    }

    /// The depth of a container about to hold `items` (and seals the lists and dicts among them); `into` is the
    /// container itself, which may not be among them.
    fn nest(&self, items: &[Value], into: *const (), kind: &str) -> Result<u32, PickleError> {
        let mut depth = 0;
        for v in items {
            if v.seal_into(into) {
                return Err(PickleError::BadStack {
                    detail: format!("a {kind} cannot contain itself"),
                    offset: self.op_at,
                });
            }
            depth = depth.max(v.depth());
        }
        if depth >= self.limits.max_depth {
            return Err(PickleError::Limit {
                limit: "nesting depth",
                offset: self.op_at,
            });
        }
        Ok(depth + 1)
    }

    fn tuple(&self, items: Vec<Value>) -> Result<Value, PickleError> {
        let depth = self.nest(&items, std::ptr::null(), "tuple")?;
        Ok(Value::Tuple(Node::new(items, depth)))
    }

    fn add_items(
        &mut self,
        target: &Value,
        items: Vec<Value>,
        pairs: bool,
    ) -> Result<(), PickleError> {
        let (depth, sealed, at) = match target {
            Value::List(n) => (&n.depth, n.sealed.get(), Rc::as_ptr(n) as *const ()),
            Value::Dict(n) => (&n.depth, n.sealed.get(), Rc::as_ptr(n) as *const ()),
            other => {
                return Err(PickleError::BadStack {
                    detail: format!("cannot add items to a {}", other.kind()),
                    offset: self.op_at,
                })
            }
        };
        if sealed {
            return Err(PickleError::BadStack {
                detail: format!(
                    "items added to a {} after it was placed in another container",
                    target.kind()
                ),
                offset: self.op_at,
            });
        }
        depth.set(depth.get().max(self.nest(&items, at, target.kind())?));
        match (target, pairs) {
            (Value::List(l), false) => {
                let mut l = l.borrow_mut();
                if l.len() + items.len() > self.limits.max_items {
                    return Err(PickleError::Limit {
                        limit: "container size",
                        offset: self.op_at,
                    });
                }
                l.extend(items);
            }
            (Value::Dict(d), true) => {
                if items.len() % 2 != 0 {
                    return Err(PickleError::BadStack {
                        detail: "odd number of dict items".into(),
                        offset: self.op_at,
                    });
                }
                let mut d = d.borrow_mut();
                if d.len() + items.len() / 2 > self.limits.max_items {
                    return Err(PickleError::Limit {
                        limit: "container size",
                        offset: self.op_at,
                    });
                }
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
            }
            (other, _) => {
                return Err(PickleError::BadStack {
                    detail: format!("cannot add items to a {}", other.kind()),
                    offset: self.op_at,
                })
            }
        }
        Ok(())
    }

    fn run(&mut self) -> Result<Value, PickleError> {
        loop {
            self.op_at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let v = self.u8()?;
                    if v > 5 {
                        return Err(PickleError::UnsupportedProtocol { version: v });
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME: a length hint only
                }
                b'.' => {
                    let v = self.pop()?;
                    if !self.marks.is_empty() || !self.stack.is_empty() {
                        return Err(PickleError::BadStack {
                            detail: "values left on the stack at STOP".into(),
                            offset: self.op_at,
                        });
                    }
                    if self.pos != self.data.len() {
                        return Err(PickleError::TrailingData { offset: self.pos });
                    }
                    return Ok(v);
                }
                b'(' => {
                    if self.marks.len() >= self.limits.max_marks {
                        return Err(PickleError::Limit {
                            limit: "mark depth",
                            offset: self.op_at,
                        });
                    }
                    self.marks.push(self.stack.len());
                }
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'}' => self.push(Value::Dict(Node::new(RefCell::new(Vec::new()), 1)))?,
                b']' => self.push(Value::List(Node::new(RefCell::new(Vec::new()), 1)))?,
                b')' => self.push(Value::Tuple(Node::new(Vec::new(), 1)))?,
                b't' => {
                    let items = self.pop_mark()?;
                    let t = self.tuple(items)?;
                    self.push(t)?;
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    let t = self.tuple(items)?;
                    self.push(t)?;
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    let l = Value::List(Node::new(RefCell::new(Vec::new()), 1));
                    self.add_items(&l, items, false)?;
                    self.push(l)?;
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    let d = Value::Dict(Node::new(RefCell::new(Vec::new()), 1));
                    self.add_items(&d, items, true)?;
                    self.push(d)?;
                }
                b'a' => {
                    let v = self.pop()?;
                    let target = self.top()?.clone();
                    self.add_items(&target, vec![v], false)?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    let target = self.top()?.clone();
                    self.add_items(&target, items, false)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let target = self.top()?.clone();
                    self.add_items(&target, vec![k, v], true)?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let target = self.top()?.clone();
                    self.add_items(&target, items, true)?;
                }
                b'q' => {
                    let i = u64::from(self.u8()?);
                    self.memo_put(i)?;
                }
                b'r' => {
                    let i = u64::from(self.u32()?);
                    self.memo_put(i)?;
                }
                0x94 => {
                    let i = self.memo.len() as u64;
                    self.memo_put(i)?;
                }
                b'h' => {
                    let i = u64::from(self.u8()?);
                    self.memo_get(i)?;
                }
                b'j' => {
                    let i = u64::from(self.u32()?);
                    self.memo_get(i)?;
                }
                b'J' => {
                    let v = self.u32()? as i32;
                    self.push(Value::Int(i64::from(v)))?;
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(i64::from(v)))?;
                }
                b'M' => {
                    let v = self.u16()?;
                    self.push(Value::Int(i64::from(v)))?;
                }
                b'G' => {
                    let b = self.take(8)?;
                    self.push(Value::Float(f64::from_be_bytes(
                        b.try_into().expect("8 bytes"),
                    )))?;
                }
                b'N' => self.push(Value::None)?,
                0x88 => self.push(Value::Bool(true))?,
                0x89 => self.push(Value::Bool(false))?,
                b'X' => {
                    let n = u64::from(self.u32()?);
                    let v = self.string(n)?;
                    self.push(v)?;
                }
                0x8c => {
                    let n = u64::from(self.u8()?);
                    let v = self.string(n)?;
                    self.push(v)?;
                }
                0x8d => {
                    let n = self.u64()?;
                    let v = self.string(n)?;
                    self.push(v)?;
                }
                b'C' => {
                    let n = u64::from(self.u8()?);
                    let v = self.bytes(n)?;
                    self.push(v)?;
                }
                b'B' => {
                    let n = u64::from(self.u32()?);
                    let v = self.bytes(n)?;
                    self.push(v)?;
                }
                0x8e => {
                    let n = self.u64()?;
                    let v = self.bytes(n)?;
                    self.push(v)?;
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    let g = self.global(&module, &name)?;
                    self.push(Value::Global(g))?;
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Value::Str(m), Value::Str(n)) = (&module, &name) else {
                        return Err(
                            self.bad_call("STACK_GLOBAL", "module and name must be strings")
                        );
                    };
                    let g = self.global(m, n)?;
                    self.push(Value::Global(g))?;
                }
                b'R' => self.reduce()?,
                b'b' => {
                    let _state = self.pop()?;
                    // BUILD on the state dict's OrderedDict sets its `_metadata` attribute; it carries no weights
                    // and is dropped. BUILD on anything else would call __setstate__: refused.
                    if !matches!(self.top()?, Value::Dict(_)) {
                        return Err(self.bad_call(
                            "BUILD",
                            format!("target is a {}, not a dict", self.top()?.kind()),
                        ));
                    }
                }
                b'Q' => self.persistent_load()?,
                other => {
                    return Err(PickleError::ForbiddenOpcode {
                        opcode: other,
                        name: forbidden_name(other),
                        offset: self.op_at,
                    });
                }
            }
        }
    }

    /// A newline-terminated ASCII line (GLOBAL's operands), at most 256 bytes.
    fn line(&mut self) -> Result<String, PickleError> {
        let start = self.pos;
        let rest = &self.data[start..];
        let n = rest
            .iter()
            .take(257)
            .position(|&b| b == b'\n')
            .ok_or(if rest.len() < 257 {
                PickleError::Truncated { offset: start }
            } else {
                PickleError::Limit {
                    limit: "global name length",
                    offset: start,
                }
            })?;
        let s =
            std::str::from_utf8(&rest[..n]).map_err(|_| PickleError::BadUtf8 { offset: start })?;
        self.pos += n + 1;
        Ok(s.to_string())
    }
}

/// Runs the pickle in `data` and returns the top-level value.
pub fn load(data: &[u8], limits: PickleLimits) -> Result<Value, PickleError> {
    if data.len() > limits.max_bytes {
        return Err(PickleError::Limit {
            limit: "pickle size",
            offset: 0,
        });
    }
    let mut m = Machine {
        data,
        pos: 0,
        op_at: 0,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: std::collections::HashMap::new(),
        limits,
    };
    m.run()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(bytes: &[u8]) -> Result<Value, PickleError> {
        load(bytes, PickleLimits::default())
    }

    #[test]
    fn a_self_containing_list_is_refused_where_it_is_made() {
        // EMPTY_LIST, BINPUT 0, BINGET 0, APPEND, TUPLE1: the 413-byte crash's core, a list that contains itself
        // (whose Debug print recursed until the stack overflowed) inside a size tuple.
        let err = run(b"\x80\x02]q\x00h\x00a\x85.").unwrap_err();
        assert_eq!(
            err.to_string(),
            "pickle at byte 7: a list cannot contain itself"
        );
    }

    #[test]
    fn a_size_holding_a_list_is_named_not_printed() {
        // A 1-tuple holding an empty list, read as a size: the error names the item's kind.
        let Value::Tuple(t) = run(b"\x80\x02]\x85.").unwrap() else {
            panic!("not a tuple")
        };
        let vm = Machine {
            data: b"",
            pos: 0,
            op_at: 0,
            stack: Vec::new(),
            marks: Vec::new(),
            memo: std::collections::HashMap::new(),
            limits: PickleLimits::default(),
        };
        let err = vm.uint_list(&Value::Tuple(t), "size").unwrap_err();
        assert!(
            err.to_string()
                .contains("size holds a list, not an integer"),
            "{err}"
        );
    }

    /// One memo slot reused: EMPTY_LIST, BINGET 0, APPEND, BINPUT 0, POP wraps the previous list in a new one, 7
    /// bytes a level. A million levels overflowed the stack when the value was dropped.
    fn nested_lists(levels: usize) -> Vec<u8> {
        let mut p = b"\x80\x02]q\x000".to_vec();
        for _ in 0..levels {
            p.extend_from_slice(b"]h\x00aq\x000");
        }
        p.extend_from_slice(b"h\x00.");
        p
    }

    #[test]
    fn a_million_nested_lists_stop_at_the_nesting_depth_limit() {
        let err = run(&nested_lists(if cfg!(miri) { 10_000 } else { 1_000_000 })).unwrap_err();
        assert!(
            matches!(
                err,
                PickleError::Limit {
                    limit: "nesting depth",
                    ..
                }
            ),
            "{err}"
        );
        // The limit itself: max_depth levels of lists are accepted, one more is not.
        let max = PickleLimits::default().max_depth as usize;
        assert!(run(&nested_lists(max - 1)).is_ok());
        assert!(run(&nested_lists(max)).is_err());
    }

    #[test]
    fn a_list_cannot_grow_after_it_is_nested() {
        // EMPTY_LIST q0, EMPTY_LIST q1, BINGET 0 APPEND (list 0 now inside list 1), BINGET 0, K 1, APPEND: growing a
        // nested list would make its recorded depth (and its parent's) stale, and is how a cycle would be built.
        let err = run(b"\x80\x02]q\x00]q\x01h\x00ah\x00K\x01a0.").unwrap_err();
        assert!(
            err.to_string()
                .contains("items added to a list after it was placed in another container"),
            "{err}"
        );
    }

    #[test]
    fn forbidden_globals_are_refused_where_they_appear() {
        let p = b"\x80\x02cos\nsystem\nq\x00X\x05\x00\x00\x00touch\x85R.";
        match run(p) {
            Err(PickleError::ForbiddenGlobal {
                module,
                name,
                offset: 2,
            }) => assert_eq!((module.as_str(), name.as_str()), ("os", "system")),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn object_opcodes_are_refused() {
        for (op, name) in [(b'i', "INST"), (b'o', "OBJ"), (0x81u8, "NEWOBJ")] {
            let p = [0x80, 2, b'(', op, b'.'];
            match run(&p) {
                Err(PickleError::ForbiddenOpcode { name: n, .. }) => assert_eq!(n, name),
                other => panic!("{other:?}"),
            }
        }
    }

    #[test]
    fn huge_lengths_fail_before_allocating() {
        let p = b"\x80\x02X\xff\xff\xff\x7f";
        assert!(matches!(
            run(p),
            Err(PickleError::Limit {
                limit: "string length",
                ..
            })
        ));
        let p = b"\x80\x04\x8d\xff\xff\xff\xff\xff\xff\xff\xff";
        assert!(matches!(run(p), Err(PickleError::Limit { .. })));
    }

    #[test]
    fn small_values_and_containers() {
        let p = b"\x80\x02}q\x00(X\x01\x00\x00\x00aK\x07X\x01\x00\x00\x00b]q\x01(K\x01K\x02eu.";
        let Value::Dict(d) = run(p).unwrap() else {
            panic!()
        };
        let d = d.borrow();
        assert_eq!(d.len(), 2);
        assert!(matches!(d[0].1, Value::Int(7)));
        let Value::List(l) = &d[1].1 else { panic!() };
        assert_eq!(l.borrow().len(), 2);
    }
}
