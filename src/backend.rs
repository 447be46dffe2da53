//! Which executor runs the forward pass's steps (`trajgraph_core::model::schedule`).
//!
//! [`Backend::Cpu`] is the engine's own executor (the core's `CpuSteps` over the CPU arena, with this CPU's
//! kernels). A device backend implements the same steps over its own buffers; this build has none, and
//! [`Wgpu::new`] says so with a typed error instead of call sites carrying `cfg` switches (STYLE 9).

use std::fmt;

use trajgraph_core::config::ModelConfig;

/// The executor a predictor or engine is built for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Backend {
    /// The CPU executor with the fastest kernels of this CPU.
    #[default]
    Cpu,
    /// A wgpu (Vulkan, Metal, DX12) compute executor.
    Wgpu,
}

impl Backend {
    /// The name used on command lines and in reports: `cpu`, `wgpu`.
    pub fn name(self) -> &'static str {
        match self {
            Backend::Cpu => "cpu",
            Backend::Wgpu => "wgpu",
        }
    }

    /// The backend named `s` (`cpu`, `wgpu`).
    pub fn parse(s: &str) -> Option<Backend> {
        [Backend::Cpu, Backend::Wgpu]
            .into_iter()
            .find(|b| b.name() == s)
    }
}

/// Why a backend cannot run a model.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum BackendError {
    /// The backend is not part of this build.
    NotBuilt {
        backend: Backend,
        /// What the caller can do instead.
        instead: &'static str,
    },
}

impl fmt::Display for BackendError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BackendError::NotBuilt { backend, instead } => write!(
                f,
                "the {} backend is not in this build; {instead}",
                backend.name()
            ),
        }
    }
}

impl std::error::Error for BackendError {}

/// The wgpu executor as this build has it: none. The type has no values, so [`Wgpu::new`] can only return
/// [`BackendError::NotBuilt`] and the compiler knows it.
#[derive(Debug)]
pub enum Wgpu {}

impl Wgpu {
    /// Fails: this build has no GPU executor.
    pub fn new(_cfg: &ModelConfig) -> Result<Wgpu, BackendError> {
        Err(BackendError::NotBuilt {
            backend: Backend::Wgpu,
            instead: "no GPU executor is implemented yet; use the cpu backend",
        })
    }
}
