//! CPU kernel selection. The choice is made once, at engine init, from the CPU's features (or forced for tests
//! and benchmarks), so a given engine always runs the same code: results are bit-identical across runs.
//!
//! Default per CPU (measured by `benches/kernels.rs`, table in docs/performance.md): AVX-512F where available,
//! else AVX2 + FMA; NEON on aarch64; else the portable kernel. Every implementation passes the same test suite
//! (`trajgraph_core::kernels::gemm::suite`) against the reference triple loop.

pub mod fpmode;
#[cfg(target_arch = "aarch64")]
pub mod neon;
pub mod split;
#[cfg(target_arch = "x86_64")]
pub mod x86;

use trajgraph_core::kernels::gemm::{Gemm, Portable, Reference};

/// The matrix-product implementations this build offers.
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

impl GemmKind {
    /// The fastest kind this CPU supports.
    pub fn detect() -> GemmKind {
        for kind in [GemmKind::Avx512, GemmKind::Avx2, GemmKind::Neon] {
            if kind.supported() {
                return kind;
            }
        }
        GemmKind::Portable
    }

    /// Whether this CPU and build can run `self`.
    pub fn supported(self) -> bool {
        match self {
            GemmKind::Reference | GemmKind::Portable => true,
            #[cfg(target_arch = "x86_64")]
            GemmKind::Avx2 => x86::Isa::Avx2.supported(),
            #[cfg(target_arch = "x86_64")]
            GemmKind::Avx512 => x86::Isa::Avx512.supported(),
            #[cfg(target_arch = "aarch64")]
            GemmKind::Neon => neon::supported(),
            #[cfg(not(target_arch = "x86_64"))]
            GemmKind::Avx2 | GemmKind::Avx512 => false,
            #[cfg(not(target_arch = "aarch64"))]
            GemmKind::Neon => false,
        }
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

#[derive(Debug)]
enum Imp {
    Reference,
    Portable,
    #[cfg(target_arch = "x86_64")]
    X86(x86::X86Gemm),
    #[cfg(target_arch = "aarch64")]
    Neon(neon::NeonGemm),
}

/// A matrix-product implementation chosen at init.
#[derive(Debug)]
pub struct CpuGemm {
    kind: GemmKind,
    imp: Imp,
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
        let imp = match kind {
            GemmKind::Reference => Imp::Reference,
            GemmKind::Portable => Imp::Portable,
            #[cfg(target_arch = "x86_64")]
            GemmKind::Avx2 => {
                x86::X86Gemm::new(x86::Isa::Avx2, max_k).map_or(Imp::Portable, Imp::X86)
            }
            #[cfg(target_arch = "x86_64")]
            GemmKind::Avx512 => {
                x86::X86Gemm::new(x86::Isa::Avx512, max_k).map_or(Imp::Portable, Imp::X86)
            }
            #[cfg(target_arch = "aarch64")]
            GemmKind::Neon => neon::NeonGemm::new(max_k).map_or(Imp::Portable, Imp::Neon),
            #[allow(unreachable_patterns)]
            _ => Imp::Portable,
        };
        let _ = max_k;
        CpuGemm { kind, imp }
    }

    pub fn kind(&self) -> GemmKind {
        self.kind
    }

    /// Bytes of its packing scratch (allocated in [`CpuGemm::new`]).
    pub fn scratch_bytes(&self) -> usize {
        match &self.imp {
            Imp::Reference | Imp::Portable => 0,
            #[cfg(target_arch = "x86_64")]
            Imp::X86(g) => g.scratch_bytes(),
            #[cfg(target_arch = "aarch64")]
            Imp::Neon(g) => g.scratch_bytes(),
        }
    }
}

impl Gemm for CpuGemm {
    #[inline]
    fn gemm(
        &mut self,
        m: usize,
        n: usize,
        k: usize,
        a: &[f32],
        lda: usize,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
        accumulate: bool,
    ) {
        match &mut self.imp {
            Imp::Reference => Reference.gemm(m, n, k, a, lda, b, ldb, c, ldc, accumulate),
            Imp::Portable => Portable.gemm(m, n, k, a, lda, b, ldb, c, ldc, accumulate),
            #[cfg(target_arch = "x86_64")]
            Imp::X86(g) => g.gemm(m, n, k, a, lda, b, ldb, c, ldc, accumulate),
            #[cfg(target_arch = "aarch64")]
            Imp::Neon(g) => g.gemm(m, n, k, a, lda, b, ldb, c, ldc, accumulate),
        }
    }

    fn prefers_indirect(&self) -> bool {
        match &self.imp {
            #[cfg(target_arch = "x86_64")]
            Imp::X86(_) => true,
            #[cfg(target_arch = "aarch64")]
            Imp::Neon(_) => true,
            _ => false,
        }
    }

    fn gemm_indirect(
        &mut self,
        m: usize,
        n: usize,
        taps: usize,
        ch: usize,
        input: &[f32],
        offsets: &[u32],
        img_rows: usize,
        img_stride: usize,
        b: &[f32],
        ldb: usize,
        c: &mut [f32],
        ldc: usize,
    ) {
        match &mut self.imp {
            #[cfg(target_arch = "x86_64")]
            Imp::X86(g) => g.gemm_indirect(
                m, n, taps, ch, input, offsets, img_rows, img_stride, b, ldb, c, ldc,
            ),
            #[cfg(target_arch = "aarch64")]
            Imp::Neon(g) => g.gemm_indirect(
                m, n, taps, ch, input, offsets, img_rows, img_stride, b, ldb, c, ldc,
            ),
            _ => trajgraph_core::kernels::gemm::gemm_indirect_ref(
                m, n, taps, ch, input, offsets, img_rows, img_stride, b, ldb, c, ldc,
            ),
        }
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
    match kind {
        #[cfg(target_arch = "x86_64")]
        GemmKind::Avx512 => x86::fma_peak_gflops(x86::Isa::Avx512),
        #[cfg(target_arch = "x86_64")]
        GemmKind::Avx2 => x86::fma_peak_gflops(x86::Isa::Avx2),
        _ => None,
    }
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
