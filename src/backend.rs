//! Which executor runs the forward pass's steps (`trajgraph_core::model::schedule`).
//!
//! [`Backend::Cpu`] is the engine's own executor (the core's `CpuSteps` over the CPU arena, with this CPU's
//! kernels). [`Backend::Wgpu`] runs the schedule lowered to a device program (`trajgraph_core::model::device`)
//! on a Vulkan adapter (src/gpu/, feature `wgpu`). Without the feature, [`Wgpu`] is a type without values and
//! [`open_wgpu`] says so with a typed error, so call sites carry no `cfg` switches (STYLE 9).

use std::fmt;

use trajgraph_core::model::{Model, Plan};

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
    /// No Vulkan adapter: no GPU driver and no software one such as Mesa's lavapipe.
    NoAdapter(String),
    /// The wgpu executor could not start (a device failure, a capacity beyond its limits).
    Gpu(GpuError),
}

impl fmt::Display for BackendError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            BackendError::NotBuilt { backend, instead } => write!(
                f,
                "the {} backend is not in this build; {instead}",
                backend.name()
            ),
            BackendError::NoAdapter(e) => write!(
                f,
                "no Vulkan adapter ({e}); install a GPU driver or Mesa's lavapipe (apt-get install mesa-vulkan-drivers)"
            ),
            BackendError::Gpu(e) => write!(f, "wgpu: {e}"),
        }
    }
}

impl std::error::Error for BackendError {}

/// Per device kernel: its name, launches and seconds (`Engine::kernel_times`).
pub type KernelTimes = Vec<(&'static str, usize, f64)>;

#[cfg(feature = "wgpu")]
pub use crate::gpu::{GpuError, Wgpu};

/// Starts the wgpu executor for a bound model and its plan (`flat`, `derived`: the buffers `m` is built over).
#[cfg(feature = "wgpu")]
pub fn open_wgpu(
    m: &Model<'_>,
    plan: &Plan,
    flat: &[f32],
    derived: &[f32],
) -> Result<Wgpu, BackendError> {
    Wgpu::new(m, plan, flat, derived)
}

/// Fails: this build has no GPU executor (build with `--features wgpu`).
#[cfg(not(feature = "wgpu"))]
pub fn open_wgpu(
    _m: &Model<'_>,
    _plan: &Plan,
    _flat: &[f32],
    _derived: &[f32],
) -> Result<Wgpu, BackendError> {
    Err(BackendError::NotBuilt {
        backend: Backend::Wgpu,
        instead: "rebuild with `--features wgpu` (cargo build --release -p trajgraph-tools --features wgpu), or use the cpu backend",
    })
}

#[cfg(not(feature = "wgpu"))]
pub use absent::{GpuError, Wgpu};

/// The wgpu executor as a build without the `wgpu` feature has it: none. [`Wgpu`] has no values, so
/// [`open_wgpu`] can only fail and every method is unreachable, which the compiler knows.
#[cfg(not(feature = "wgpu"))]
mod absent {
    use trajgraph_core::model::{
        ForwardError, GraphInput, Model, OutputBuffers, OutputCounts, Plan,
    };

    /// No wgpu executor in this build.
    #[derive(Debug)]
    pub enum Wgpu {}

    /// No wgpu executor, so no errors of its own.
    #[derive(Clone, Debug, PartialEq, Eq)]
    pub enum GpuError {}

    impl std::fmt::Display for GpuError {
        fn fmt(&self, _: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            match *self {}
        }
    }

    impl Wgpu {
        pub fn forward(
            &mut self,
            _m: &Model<'_>,
            _plan: &Plan,
            _g: &GraphInput<'_>,
            _iarena: &mut [u32],
            _out: &mut OutputBuffers<'_>,
        ) -> Result<OutputCounts, ForwardError> {
            match *self {}
        }

        pub fn encode_patches(
            &mut self,
            _m: &Model<'_>,
            _plan: &Plan,
            _patches: &[u8],
            _z: &mut [f32],
        ) -> Result<(), ForwardError> {
            match *self {}
        }

        pub fn adapter(&self) -> &str {
            match *self {}
        }

        pub fn kernel_times(
            &mut self,
            _m: &Model<'_>,
            _plan: &Plan,
            _g: &GraphInput<'_>,
            _iarena: &mut [u32],
            _out: &mut OutputBuffers<'_>,
        ) -> Result<super::KernelTimes, ForwardError> {
            match *self {}
        }

        pub fn device_bytes(&self) -> u64 {
            match *self {}
        }
    }
}
