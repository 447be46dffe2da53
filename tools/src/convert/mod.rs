//! Checkpoint conversion: a PyTorch `.pt` or `.safetensors` state dict -> the engine's `.tgw` weight file.
//!
//! The `.pt` path never runs Python: [`zip`] and [`pickle`] are defensive readers with a closed set of opcodes, an
//! allowlist of globals and limits on everything (see their module docs). [`mapping`] turns the reference's
//! state-dict names into engine tensors (transposes, eGCN weight split, BatchNorm folding).

pub mod checkpoint;
pub mod mapping;
pub mod pickle;
pub mod zip;

use std::fmt;

use trajgraph::config::ConfigFile;
use trajgraph::weights::{encode_weight_file, WriteError};
use trajgraph_core::format::Dtype;

pub use checkpoint::{read_checkpoint, Checkpoint, CheckpointError, Limits};
pub use mapping::MappingError;

/// Metadata key under which the reference stores its config JSON in safetensors checkpoints.
pub const CONFIG_METADATA_KEY: &str = "trajgraph.config";

/// Why a conversion failed.
#[derive(Debug)]
pub enum ConvertError {
    Checkpoint(CheckpointError),
    Mapping(MappingError),
    Write(WriteError),
    /// The checkpoint records a configuration that differs from the one given.
    ConfigDiffers {
        detail: String,
    },
    /// The key map could not be applied (two names map to one, or a rename names a tensor the checkpoint lacks).
    Keys(String),
}

impl fmt::Display for ConvertError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ConvertError::Checkpoint(e) => write!(f, "{e}"),
            ConvertError::Mapping(e) => write!(f, "{e}"),
            ConvertError::Write(e) => write!(f, "{e}"),
            ConvertError::ConfigDiffers { detail } => write!(
                f,
                "the checkpoint was saved with another configuration: {detail}"
            ),
            ConvertError::Keys(detail) => write!(f, "tensor names: {detail}"),
        }
    }
}

impl std::error::Error for ConvertError {}

/// Largest checkpoint file read (the paper-sized model's `.pt` is 29 MB).
pub const MAX_CHECKPOINT_BYTES: u64 = 2 << 30;

/// How a checkpoint's tensor names become the reference's state-dict names, for checkpoints saved by other
/// training code: first the first matching prefix of `strip_prefixes` is removed (`module.` from DataParallel,
/// `model.` from Lightning), then `renames` maps whole names (checkpoint name -> reference name). Names neither
/// touches stay as they are.
#[derive(Clone, Debug, Default)]
pub struct KeyMap {
    pub strip_prefixes: Vec<String>,
    pub renames: std::collections::BTreeMap<String, String>,
}

impl KeyMap {
    /// Renames `ck`'s tensors. Refused: two tensors that end up with one name, and a rename whose source the
    /// checkpoint (after prefix stripping) does not have, which is almost always a typo.
    pub fn apply(&self, ck: &mut Checkpoint) -> Result<(), ConvertError> {
        if self.strip_prefixes.is_empty() && self.renames.is_empty() {
            return Ok(());
        }
        let mut out = std::collections::BTreeMap::new();
        let mut from_of = std::collections::BTreeMap::<String, String>::new();
        let mut used = std::collections::BTreeSet::new();
        for (name, t) in std::mem::take(&mut ck.tensors) {
            let stripped = self
                .strip_prefixes
                .iter()
                .find_map(|p| name.strip_prefix(p.as_str()))
                .unwrap_or(&name)
                .to_string();
            let new = match self.renames.get(&stripped) {
                Some(r) => {
                    used.insert(stripped.clone());
                    r.clone()
                }
                None => stripped,
            };
            if let Some(first) = from_of.insert(new.clone(), name.clone()) {
                return Err(ConvertError::Keys(format!(
                    "{first:?} and {name:?} both become {new:?}"
                )));
            }
            out.insert(new, t);
        }
        if let Some(missing) = self.renames.keys().find(|k| !used.contains(*k)) {
            return Err(ConvertError::Keys(format!(
                "the rename map names {missing:?}, which the checkpoint does not have (after prefix stripping)"
            )));
        }
        ck.tensors = out;
        Ok(())
    }
}

/// Converts checkpoint bytes into weight-file bytes, with `keys` applied to the checkpoint's tensor names first.
pub fn convert(
    ckpt: &[u8],
    config: &ConfigFile,
    dtype: Dtype,
    limits: &Limits,
    keys: &KeyMap,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<u8>, ConvertError> {
    let mut ck = read_checkpoint(ckpt, limits).map_err(ConvertError::Checkpoint)?;
    keys.apply(&mut ck)?;
    if let Some(json) = ck.metadata.get(CONFIG_METADATA_KEY) {
        let recorded = ConfigFile::parse(json).map_err(|e| ConvertError::ConfigDiffers {
            detail: e.to_string(),
        })?;
        if recorded.config != config.config {
            return Err(ConvertError::ConfigDiffers {
                detail: format!("recorded config {:?} differs", recorded.name),
            });
        }
    }
    let tensors =
        mapping::build_engine_tensors(config, &ck, progress).map_err(ConvertError::Mapping)?;
    encode_weight_file(config, &tensors, dtype).map_err(ConvertError::Write)
}
