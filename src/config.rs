//! Loading the JSON model configuration (documented in `docs/model-config.md`).
//!
//! The rules match the PyTorch reference's parser exactly: every field required, unknown fields rejected, types
//! checked, then [`ModelConfig::validate`] for ranges. Errors name the JSON path. Which keys exist, where each
//! goes and with which type come from the core's one field list (`trajgraph_core::config::fields::FIELDS`).

use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;

use serde_json::{Map, Value};
use trajgraph_core::config::fields::{Slot, FIELDS};
use trajgraph_core::config::{
    conv_out_px, ConfigError, ConvLayer, MapEncoderConfig, ModelConfig, Social, MAX_CONV_LAYERS,
};
use trajgraph_core::schema::NodeType;

/// The `schema` field every configuration carries.
pub const SCHEMA: &str = "trajgraph.model-config";
/// The configuration layout version this build reads.
pub const SCHEMA_VERSION: i64 = 1;

/// Largest configuration file read (the shipped ones are under 4 KB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Why a configuration could not be loaded.
#[derive(Debug)]
pub enum ConfigFileError {
    /// The file could not be read.
    Io {
        path: String,
        source: std::io::Error,
    },
    /// The text is not JSON.
    Json {
        line: usize,
        column: usize,
        message: String,
    },
    /// A field is missing, unknown, of the wrong type or has an unsupported value; `path` is the JSON path.
    Field { path: String, message: String },
    /// The values violate the model contract's ranges.
    Invalid(ConfigError),
}

impl fmt::Display for ConfigFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConfigFileError::Io { path, source } => write!(f, "{path}: {source}"),
            ConfigFileError::Json {
                line,
                column,
                message,
            } => {
                write!(
                    f,
                    "not valid JSON at line {line}, column {column}: {message}"
                )
            }
            ConfigFileError::Field { path, message } => write!(f, "{path}: {message}"),
            ConfigFileError::Invalid(e) => write!(f, "{e}"),
        }
    }
}

impl std::error::Error for ConfigFileError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ConfigFileError::Io { source, .. } => Some(source),
            ConfigFileError::Invalid(e) => Some(e),
            _ => None,
        }
    }
}

/// Agent classes mapped to node types (D1); names not listed are dropped by the graph builder.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ClassTable {
    map: BTreeMap<String, NodeType>,
    /// The names in ascending order: a class's index is its position here.
    names: Vec<String>,
}

impl ClassTable {
    /// The index of a class name (its rank among the table's names), or `None` if it is not modelled.
    pub fn index_of(&self, class: &str) -> Option<u16> {
        self.names
            .binary_search_by(|n| n.as_str().cmp(class))
            .ok()
            .map(|i| i as u16)
    }

    /// The name of class `i` (see [`ClassTable::index_of`]); empty if out of range.
    pub fn name(&self, i: u16) -> &str {
        self.names.get(usize::from(i)).map_or("", String::as_str)
    }

    /// The node type of a class name (nuScenes or INTERACTION style), or `None` if the class is not modelled.
    pub fn node_type(&self, class: &str) -> Option<NodeType> {
        self.map.get(class).copied()
    }

    pub fn iter(&self) -> impl Iterator<Item = (&str, NodeType)> {
        self.map.iter().map(|(k, v)| (k.as_str(), *v))
    }
}

/// Training settings recorded with the model (used by the reference trainer, carried for provenance).
#[derive(Clone, Debug, PartialEq)]
pub struct TrainConfig {
    pub epochs: i64,
    pub lr: f64,
    pub lr_gamma: f64,
    pub lr_step_epochs: i64,
    pub batch: i64,
    pub weight_decay: f64,
}

/// A loaded configuration: the parsed numbers, the class table, and the exact JSON text.
#[derive(Clone, Debug)]
pub struct ConfigFile {
    pub name: String,
    pub config: ModelConfig,
    pub classes: ClassTable,
    pub train: TrainConfig,
    /// The JSON text as read; the weight file stores it verbatim.
    pub json: String,
}

impl ConfigFile {
    pub fn load(path: &Path) -> Result<ConfigFile, ConfigFileError> {
        let io = |source| ConfigFileError::Io {
            path: path.display().to_string(),
            source,
        };
        let bytes = crate::tensorfile::read_capped(path, MAX_CONFIG_BYTES).map_err(io)?;
        let text = String::from_utf8(bytes).map_err(|e| {
            io(std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!("not UTF-8 (byte {})", e.utf8_error().valid_up_to()),
            ))
        })?;
        Self::parse(&text)
    }

    pub fn parse(text: &str) -> Result<ConfigFile, ConfigFileError> {
        let v: Value = serde_json::from_str(text).map_err(|e| ConfigFileError::Json {
            line: e.line(),
            column: e.column(),
            message: e.to_string(),
        })?;
        parse_value(&v, text)
    }
}

struct Obj<'a> {
    path: String,
    map: &'a Map<String, Value>,
}

fn field_err(path: &str, message: impl Into<String>) -> ConfigFileError {
    ConfigFileError::Field {
        path: path.to_string(),
        message: message.into(),
    }
}

fn describe(v: &Value) -> String {
    let s = v.to_string();
    if s.len() > 40 {
        format!("{}...", &s[..40])
    } else {
        s
    }
}

impl<'a> Obj<'a> {
    /// Checks that `v` is an object with exactly `keys`.
    fn new(v: &'a Value, path: &str, keys: &[&str]) -> Result<Obj<'a>, ConfigFileError> {
        let map = v
            .as_object()
            .ok_or_else(|| field_err(path, format!("expected an object, got {}", describe(v))))?;
        let missing: Vec<&str> = keys
            .iter()
            .copied()
            .filter(|k| !map.contains_key(*k))
            .collect();
        if !missing.is_empty() {
            return Err(field_err(
                path,
                format!("missing field(s) {}", missing.join(", ")),
            ));
        }
        let extra: Vec<&str> = map
            .keys()
            .map(|k| k.as_str())
            .filter(|k| !keys.contains(k))
            .collect();
        if !extra.is_empty() {
            return Err(field_err(
                path,
                format!("unknown field(s) {}", extra.join(", ")),
            ));
        }
        Ok(Obj {
            path: path.to_string(),
            map,
        })
    }

    fn p(&self, k: &str) -> String {
        format!("{}.{}", self.path, k)
    }

    fn int(&self, k: &str) -> Result<i64, ConfigFileError> {
        let v = &self.map[k];
        match v {
            Value::Number(n) if n.is_i64() => Ok(n.as_i64().expect("is_i64")),
            _ => Err(field_err(
                &self.p(k),
                format!("expected an integer, got {}", describe(v)),
            )),
        }
    }

    fn uint(&self, k: &str) -> Result<u32, ConfigFileError> {
        let v = self.int(k)?;
        u32::try_from(v)
            .map_err(|_| field_err(&self.p(k), format!("{v} is outside [0, {}]", u32::MAX)))
    }

    fn num(&self, k: &str) -> Result<f64, ConfigFileError> {
        let v = &self.map[k];
        match v {
            Value::Number(n) => n
                .as_f64()
                .ok_or_else(|| field_err(&self.p(k), "expected a number")),
            _ => Err(field_err(
                &self.p(k),
                format!("expected a number, got {}", describe(v)),
            )),
        }
    }

    fn f32(&self, k: &str) -> Result<f32, ConfigFileError> {
        Ok(self.num(k)? as f32)
    }

    fn boolean(&self, k: &str) -> Result<bool, ConfigFileError> {
        self.map[k].as_bool().ok_or_else(|| {
            field_err(
                &self.p(k),
                format!("expected true or false, got {}", describe(&self.map[k])),
            )
        })
    }

    fn string(&self, k: &str) -> Result<&'a str, ConfigFileError> {
        self.map[k].as_str().ok_or_else(|| {
            field_err(
                &self.p(k),
                format!("expected a string, got {}", describe(&self.map[k])),
            )
        })
    }

    fn list(&self, k: &str) -> Result<&'a Vec<Value>, ConfigFileError> {
        self.map[k].as_array().ok_or_else(|| {
            field_err(
                &self.p(k),
                format!("expected a list, got {}", describe(&self.map[k])),
            )
        })
    }
}

/// JSON keys that are not fields of the model ([`FIELDS`]): (object, key), listed before and after the fields'
/// keys, so that "missing field(s)" lists keys in the order the reference's parser does.
const JSON_ONLY_FIRST: [(&str, &str); 3] =
    [("$", "schema"), ("$", "schema_version"), ("$", "name")];
const JSON_ONLY_LAST: [(&str, &str); 2] = [("$", "train"), ("$.graph", "classes")];
const CLASS_KEYS: [&str; 2] = ["rb", "nrb"];
const TRAIN_KEYS: [&str; 6] = [
    "epochs",
    "lr",
    "lr_gamma",
    "lr_step_epochs",
    "batch",
    "weight_decay",
];

/// The keys object `obj` must have: the next path segment of every field under it (in [`FIELDS`] order), between
/// its JSON-only keys.
fn keys_of(obj: &str) -> Vec<&'static str> {
    let only = |list: &[(&str, &'static str)]| -> Vec<&'static str> {
        list.iter()
            .filter(|(o, _)| *o == obj)
            .map(|(_, k)| *k)
            .collect()
    };
    let mut keys = only(&JSON_ONLY_FIRST);
    for f in &FIELDS {
        let under = f.path.strip_prefix(obj).and_then(|r| r.strip_prefix('.'));
        if let Some(k) = under.and_then(|r| r.split('.').next()) {
            if !keys.contains(&k) {
                keys.push(k);
            }
        }
    }
    keys.extend(only(&JSON_ONLY_LAST));
    keys
}

/// Every object the fields live in, parents first (`$`, `$.variant`, ..., `$.graph.anchors`, `$.loss`).
fn objects() -> Vec<&'static str> {
    let mut out: Vec<&'static str> = Vec::new();
    for f in FIELDS.iter().filter(|f| !f.path.is_empty()) {
        for (i, _) in f.path.match_indices('.') {
            let o = &f.path[..i];
            if !out.contains(&o) {
                out.push(o);
            }
        }
    }
    out
}

/// The value at a dotted path from `$` (objects checked beforehand, so every step exists).
fn lookup<'a>(root: &'a Value, path: &str) -> &'a Value {
    path.split('.').skip(1).fold(root, |v, k| &v[k])
}

fn parse_value(v: &Value, text: &str) -> Result<ConfigFile, ConfigFileError> {
    let top = Obj::new(v, "$", &keys_of("$"))?;
    let schema = top.string("schema")?;
    if schema != SCHEMA {
        return Err(field_err(
            "$.schema",
            format!("expected {SCHEMA:?}, got {schema:?}"),
        ));
    }
    let version = top.int("schema_version")?;
    if version != SCHEMA_VERSION {
        return Err(field_err(
            "$.schema_version",
            format!("this build reads version {SCHEMA_VERSION}, got {version}"),
        ));
    }
    // Every object holds exactly its keys before any value is read.
    for o in objects().into_iter().skip(1) {
        Obj::new(lookup(v, o), o, &keys_of(o))?;
    }
    let classes = parse_classes(&Obj::new(
        lookup(v, "$.graph.classes"),
        "$.graph.classes",
        &CLASS_KEYS,
    )?)?;
    let train = Obj::new(&v["train"], "$.train", &TRAIN_KEYS)?;

    // Every field is overwritten from the JSON below; the paper's values only give the struct its shape.
    let mut config = ModelConfig::paper();
    for f in FIELDS.iter().filter(|f| !f.path.is_empty()) {
        let (parent, key) = f.path.rsplit_once('.').expect("paths start with $.");
        // Its keys were checked above; this only reads.
        let o = Obj {
            path: parent.to_string(),
            map: lookup(v, parent)
                .as_object()
                .ok_or_else(|| field_err(parent, "expected an object"))?,
        };
        match (f.slot)(&mut config) {
            Slot::U32(x) => *x = o.uint(key)?,
            Slot::F32(x) => *x = o.f32(key)?,
            Slot::F64(x) => *x = o.num(key)?,
            Slot::Bool(x) => *x = o.boolean(key)?,
            Slot::Social(x) => {
                *x = match o.string(key)? {
                    "ssg" => Social::Ssg,
                    "full" => Social::Full,
                    other => {
                        return Err(field_err(
                            f.path,
                            format!("expected \"ssg\" or \"full\", got {other:?}"),
                        ))
                    }
                }
            }
            Slot::ConvLayers(m) => parse_conv_layers(&o, key, m)?,
            Slot::RecordPad => {}
        }
    }
    config.validate().map_err(ConfigFileError::Invalid)?;
    let train = TrainConfig {
        epochs: train.int("epochs")?,
        lr: train.num("lr")?,
        lr_gamma: train.num("lr_gamma")?,
        lr_step_epochs: train.int("lr_step_epochs")?,
        batch: train.int("batch")?,
        weight_decay: train.num("weight_decay")?,
    };
    Ok(ConfigFile {
        name: top.string("name")?.to_string(),
        config,
        classes,
        train,
        json: text.to_string(),
    })
}

/// The encoder's layer list `o[key]`: `{out, kernel, stride, padding}` per layer; channels and pixel counts follow
/// from `m.channels`, `m.patch_px` and the previous layer.
fn parse_conv_layers(
    o: &Obj<'_>,
    key: &str,
    m: &mut MapEncoderConfig,
) -> Result<(), ConfigFileError> {
    let path = o.p(key);
    let list = o.list(key)?;
    if list.is_empty() || list.len() > MAX_CONV_LAYERS {
        return Err(field_err(
            &path,
            format!("expected 1 to {MAX_CONV_LAYERS} layers"),
        ));
    }
    let mut conv = [ConvLayer::default(); MAX_CONV_LAYERS];
    let (mut in_ch, mut in_px) = (m.channels, m.patch_px);
    for (i, l) in list.iter().enumerate() {
        let o = Obj::new(
            l,
            &format!("{path}[{i}]"),
            &["out", "kernel", "stride", "padding"],
        )?;
        let (out_ch, kernel, stride, padding) = (
            o.uint("out")?,
            o.uint("kernel")?,
            o.uint("stride")?,
            o.uint("padding")?,
        );
        // Geometry is derived here; out-of-range values are reported by validate() with the same rules.
        let out_px = conv_out_px(
            in_px.min(1 << 16),
            kernel.min(1 << 16),
            stride.max(1).min(1 << 16),
            padding.min(1 << 16),
        )
        .unwrap_or(0);
        // out_px 0 marks a kernel that does not fit; validate() reports it after the range checks.
        conv[i] = ConvLayer {
            in_ch,
            out_ch,
            kernel,
            stride,
            padding,
            in_px,
            out_px,
        };
        in_ch = out_ch;
        in_px = out_px;
    }
    m.n_layers = list.len() as u32;
    m.layers = conv;
    Ok(())
}

fn parse_classes(o: &Obj<'_>) -> Result<ClassTable, ConfigFileError> {
    let mut map = BTreeMap::new();
    for (key, t) in [("rb", NodeType::Rb), ("nrb", NodeType::Nrb)] {
        for (i, name) in o.list(key)?.iter().enumerate() {
            let path = format!("$.graph.classes.{key}[{i}]");
            let name = name
                .as_str()
                .filter(|s| !s.is_empty())
                .ok_or_else(|| field_err(&path, "expected a non-empty string"))?;
            if let Some(prev) = map.insert(name.to_string(), t) {
                return Err(field_err(
                    &path,
                    format!("class {name:?} is already listed under {}", prev.name()),
                ));
            }
        }
    }
    let names = map.keys().cloned().collect();
    Ok(ClassTable { map, names })
}
