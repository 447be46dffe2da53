//! CPU kernel selection. The choice is made once, at engine init, from the CPU's features (or forced for tests
//! and benchmarks), so a given engine always runs the same code: results are bit-identical across runs.
//!
//! The ISA registry: each architecture module plugs its kernels into one table of [`IsaKernels`] (`x86::KERNELS`,
//! `neon::KERNELS`, and the portable ones here), fastest first. Detection, construction, scratch reporting and
//! the FMA peak all read the table, so a new instruction set is a [`GemmKind`] name and one entry in its module.
//! Default per CPU (measured by `benches/kernels.rs`, table in docs/performance.md): AVX-512F where available,
//! else AVX2 + FMA; NEON on aarch64; else the portable kernel. Every implementation passes the same test suite
//! (`trajgraph_core::kernels::gemm::suite`) against the reference triple loop.

pub mod fpmode;
#[cfg(target_arch = "aarch64")]
pub mod neon;
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
mod rows;
pub mod split;
#[cfg(target_arch = "x86_64")]
pub mod x86;

use std::fmt;

use trajgraph_core::kernels::gatv2::GatOperands;
use trajgraph_core::kernels::gemm::{Gemm, Lhs, Mat, MatMut, Portable, Reference};

/// The matrix-product implementations this build knows by name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GemmKind {
    /// The plain triple loop (tests only: slow).
    Reference,
    /// trajgraph-core's portable blocked kernel (the ECU path).
    Portable,
    /// x86_64 AVX2 + FMA, 6 x 16 tiles.
    Avx2,
    /// x86_64 AVX-512F, 12 x 32 tiles.
    Avx512,
    /// aarch64 NEON, 8 x 8 tiles.
    Neon,
}

/// A matrix-product implementation as the registry holds it: the products, and what its scratch costs.
pub(crate) trait CpuKernels: Gemm + Send + fmt::Debug {
    /// Bytes of packing scratch allocated at construction.
    fn scratch_bytes(&self) -> usize {
        0
    }
}

impl CpuKernels for Portable {}
impl CpuKernels for Reference {}

/// One instruction set's kernels in the registry.
pub(crate) struct IsaKernels {
    pub kind: GemmKind,
    /// Whether [`GemmKind::detect`] may choose it (the reference is for tests only).
    pub auto: bool,
    /// Whether this CPU runs it (asked at init).
    pub supported: fn() -> bool,
    /// The kernels, with packing scratch for inner dimensions up to `max_k`; `None` without CPU support.
    pub build: fn(max_k: usize) -> Option<Box<dyn CpuKernels>>,
    /// The measured FMA peak of one core, GFLOP/s (SIMD kernels only).
    pub peak: Option<fn() -> Option<f64>>,
}

const PORTABLE_KERNELS: [IsaKernels; 2] = [
    IsaKernels {
        kind: GemmKind::Portable,
        auto: true,
        supported: || true,
        build: |_| Some(Box::new(Portable)),
        peak: None,
    },
    IsaKernels {
        kind: GemmKind::Reference,
        auto: false,
        supported: || true,
        build: |_| Some(Box::new(Reference)),
        peak: None,
    },
];

#[cfg(target_arch = "aarch64")]
use neon::KERNELS as ARCH_KERNELS;
#[cfg(target_arch = "x86_64")]
use x86::KERNELS as ARCH_KERNELS;
#[cfg(not(any(target_arch = "x86_64", target_arch = "aarch64")))]
const ARCH_KERNELS: [IsaKernels; 0] = [];

/// Every instruction set this build has kernels for, fastest first.
fn registry() -> impl Iterator<Item = &'static IsaKernels> {
    ARCH_KERNELS.iter().chain(PORTABLE_KERNELS.iter())
}

fn entry(kind: GemmKind) -> Option<&'static IsaKernels> {
    registry().find(|e| e.kind == kind)
}

impl GemmKind {
    /// The fastest kind this CPU supports.
    pub fn detect() -> GemmKind {
        registry()
            .find(|e| e.auto && (e.supported)())
            .map_or(GemmKind::Portable, |e| e.kind)
    }

    /// Whether this CPU and build can run `self`.
    pub fn supported(self) -> bool {
        entry(self).is_some_and(|e| (e.supported)())
    }

    /// Every kind this CPU supports.
    pub fn all_supported() -> Vec<GemmKind> {
        GemmKind::ALL
            .into_iter()
            .filter(|k| k.supported())
            .collect()
    }

    pub const ALL: [GemmKind; 5] = [
        GemmKind::Reference,
        GemmKind::Portable,
        GemmKind::Avx2,
        GemmKind::Avx512,
        GemmKind::Neon,
    ];

    pub fn name(self) -> &'static str {
        match self {
            GemmKind::Reference => "reference",
            GemmKind::Portable => "portable",
            GemmKind::Avx2 => "avx2",
            GemmKind::Avx512 => "avx512",
            GemmKind::Neon => "neon",
        }
    }

    pub fn parse(s: &str) -> Option<GemmKind> {
        GemmKind::ALL.into_iter().find(|k| k.name() == s)
    }
}

/// A matrix-product implementation chosen at init.
pub struct CpuGemm {
    kind: GemmKind,
    imp: Box<dyn CpuKernels>,
}

impl fmt::Debug for CpuGemm {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("CpuGemm")
            .field("kind", &self.kind)
            .field("imp", &self.imp)
            .finish()
    }
}

impl CpuGemm {
    /// `kind` if this CPU supports it, else the best supported one. `max_k` bounds the inner dimension of the
    /// products to come (it sizes the packing scratch; larger products fall back to the portable kernel).
    pub fn new(kind: GemmKind, max_k: usize) -> CpuGemm {
        let kind = if kind.supported() {
            kind
        } else {
            GemmKind::detect()
        };
        match entry(kind).and_then(|e| (e.build)(max_k)) {
            Some(imp) => CpuGemm { kind, imp },
            None => CpuGemm {
                kind: GemmKind::Portable,
                imp: Box::new(Portable),
            },
        }
    }

    pub fn kind(&self) -> GemmKind {
        self.kind
    }

    /// Bytes of its packing scratch (allocated in [`CpuGemm::new`]).
    pub fn scratch_bytes(&self) -> usize {
        self.imp.scratch_bytes()
    }
}

impl Gemm for CpuGemm {
    #[inline]
    #[track_caller]
    fn matmul(&mut self, c: MatMut<'_>, a: Lhs<'_>, b: Mat<'_>, accumulate: bool) {
        self.imp.matmul(c, a, b, accumulate)
    }

    fn prefers_indirect(&self) -> bool {
        self.imp.prefers_indirect()
    }

    fn gat_aggregate(&mut self, out: &mut [f32], ops: &GatOperands<'_>, scratch: &mut [f32]) {
        self.imp.gat_aggregate(out, ops, scratch)
    }
}

/// Packs `B[.., j..j + w]` (`k` rows at stride `ldb`) into `pack` as `k` rows of `nr` floats, zero-padded past
/// `w`: the contiguous column panel the SIMD kernels stream (x86 and NEON alike).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) fn pack_panel(
    pack: &mut [f32],
    nr: usize,
    k: usize,
    b: &[f32],
    ldb: usize,
    j: usize,
    w: usize,
) {
    // Full panels of the kernels' widths copy fixed-size rows, which compile to a few vector moves; a
    // variable-length row is a `memcpy` call per row, which perf showed as 6% of a frame (the hetero layers'
    // products are many and small).
    if w == nr {
        match nr {
            8 => return pack_full::<8>(pack, k, b, ldb, j),
            16 => return pack_full::<16>(pack, k, b, ldb, j),
            32 => return pack_full::<32>(pack, k, b, ldb, j),
            _ => {}
        }
    }
    for (p, dst) in pack.chunks_exact_mut(nr).take(k).enumerate() {
        dst[..w].copy_from_slice(&b[p * ldb + j..p * ldb + j + w]);
        dst[w..].iter_mut().for_each(|v| *v = 0.0);
    }
}

/// [`pack_panel`] of a full panel of `NR` columns.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[inline]
fn pack_full<const NR: usize>(pack: &mut [f32], k: usize, b: &[f32], ldb: usize, j: usize) {
    for (p, dst) in pack.chunks_exact_mut(NR).take(k).enumerate() {
        let src: &[f32; NR] = b[p * ldb + j..p * ldb + j + NR]
            .try_into()
            .expect("a row of NR floats");
        let dst: &mut [f32; NR] = dst.try_into().expect("a chunk of NR floats");
        *dst = *src;
    }
}

/// The largest inner dimension of any product the forward pass of `cfg` runs.
pub fn max_inner_dim(cfg: &trajgraph_core::config::ModelConfig) -> usize {
    let h = cfg.hidden as usize;
    let conv = cfg
        .map_encoder
        .layers()
        .iter()
        .map(|l| (l.kernel * l.kernel * l.in_ch) as usize)
        .max()
        .unwrap_or(0);
    let latent = if cfg.map_ae { cfg.latent_dim() } else { 0 };
    h.max(conv).max(latent).max(8)
}

#[cfg(test)]
mod tests {
    use super::*;
    use trajgraph_core::kernels::gemm::suite;

    #[test]
    fn every_supported_kernel_passes_the_gemm_suite() {
        let mut buf = vec![0.0f32; suite::BUFFER];
        for kind in GemmKind::all_supported() {
            let mut g = CpuGemm::new(kind, 256);
            let exact = matches!(kind, GemmKind::Reference | GemmKind::Portable);
            let worst = suite::check(&mut g, exact, &mut buf);
            suite::check_indirect(&mut g, exact);
            suite::check_row_independence(&mut g, &mut buf);
            println!("{}: worst scaled error {worst:.2e}", kind.name());
        }
    }

    #[test]
    fn products_beyond_the_reserved_depth_fall_back_without_allocating() {
        let mut buf = vec![0.0f32; suite::BUFFER];
        let mut g = CpuGemm::new(GemmKind::detect(), 1);
        suite::check(&mut g, false, &mut buf);
    }
}

/// Measured FMA peak of one core for `kind` in GFLOP/s (`None` for the portable kernels or unsupported ones).
pub fn fma_peak_gflops(kind: GemmKind) -> Option<f64> {
    entry(kind)
        .filter(|e| (e.supported)())
        .and_then(|e| e.peak)
        .and_then(|peak| peak())
}

/// The matrix products of one forward pass of `cfg`, as (m per row count unit, k, n, label): the dense shapes
/// the engine spends its time in. `rows` stands for a typical node count.
pub fn model_shapes(
    cfg: &trajgraph_core::config::ModelConfig,
    rows: usize,
) -> Vec<(usize, usize, usize, String)> {
    let h = cfg.hidden as usize;
    let mut v = vec![(rows, h, h, format!("node projection, {rows} rows"))];
    if cfg.map_ae {
        for (i, l) in cfg.map_encoder.layers().iter().enumerate() {
            let (m, k, n) = (
                (l.out_px * l.out_px) as usize,
                (l.kernel * l.kernel * l.in_ch) as usize,
                l.out_ch as usize,
            );
            v.push((m, k, n, format!("map encoder layer {}", i + 1)));
        }
    }
    v
}
