//! CPU kernel selection. The choice is made once, at engine init, from the CPU's features (or forced for tests
//! and benchmarks), so a given engine always runs the same code: results are bit-identical across runs.

use trajgraph_core::kernels::gemm::{Gemm, Portable, Reference};

/// The matrix-product implementations this build offers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmKind {
    /// The plain triple loop (tests only: slow).
    Reference,
    /// trajgraph-core's portable blocked kernel (the ECU path).
    Portable,
}

impl GemmKind {
    /// The fastest kind this CPU supports.
    pub fn detect() -> GemmKind {
        GemmKind::Portable
    }

    pub fn name(self) -> &'static str {
        match self {
            GemmKind::Reference => "reference",
            GemmKind::Portable => "portable",
        }
    }
}

/// A matrix-product implementation chosen at init.
#[derive(Debug)]
pub struct CpuGemm {
    kind: GemmKind,
}

impl CpuGemm {
    pub fn new(kind: GemmKind) -> CpuGemm {
        CpuGemm { kind }
    }

    pub fn kind(&self) -> GemmKind {
        self.kind
    }
}

impl Gemm for CpuGemm {
    #[inline]
    fn gemm(&mut self, m: usize, n: usize, k: usize, a: &[f32], lda: usize, b: &[f32], ldb: usize, c: &mut [f32], ldc: usize, accumulate: bool) {
        match self.kind {
            GemmKind::Reference => Reference.gemm(m, n, k, a, lda, b, ldb, c, ldc, accumulate),
            GemmKind::Portable => Portable.gemm(m, n, k, a, lda, b, ldb, c, ldc, accumulate),
        }
    }
}
