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
        }
    }
}

impl std::error::Error for ConvertError {}

/// Largest checkpoint file read (the paper-sized model's `.pt` is 29 MB).
pub const MAX_CHECKPOINT_BYTES: u64 = 2 << 30;

/// Converts checkpoint bytes into weight-file bytes.
pub fn convert(
    ckpt: &[u8],
    config: &ConfigFile,
    dtype: Dtype,
    limits: &Limits,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Vec<u8>, ConvertError> {
    let ck = read_checkpoint(ckpt, limits).map_err(ConvertError::Checkpoint)?;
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
