//! CPU kernel selection. The choice is made once, at engine init, from the CPU's features (or forced for tests
//! and benchmarks), so a given engine always runs the same code: results are bit-identical across runs.
//!
//! The ISA registry: each architecture module plugs its kernels into one table of `IsaKernels` (`x86::KERNELS`,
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

use trajgraph_core::kernels::conv::ConvGeom;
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
    /// Bytes of packing scratch allocated at construction (and of the weight panel cache, once made).
    fn scratch_bytes(&self) -> usize {
        0
    }

    /// Keeps the packed panels of every `B` inside `regions` ([`CpuGemm::cache_weights`]); kernels that do not
    /// pack ignore it.
    fn cache_weights(&mut self, _regions: &[&[f32]]) {}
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

    /// Bytes of its packing scratch (allocated in [`CpuGemm::new`]) and of its weight panel cache (reserved in
    /// [`CpuGemm::cache_weights`]).
    pub fn scratch_bytes(&self) -> usize {
        self.imp.scratch_bytes()
    }

    /// Packs the column panels of every right operand `B` that lies inside `regions` once, on its first product,
    /// and reads them from there afterwards instead of packing `B` again for every product (`PackCache`).
    ///
    /// Contract: the floats of `regions` do not change while this kernel is used (the engine passes its bound and
    /// derived weights, which are immutable for its life). Only their addresses are kept: a `B` there whose
    /// values changed would be computed with the old ones. Storage for about the regions' size is reserved here,
    /// so that no later product allocates; products that no longer fit pack per product as before. The results
    /// are the same bits with or without the cache (the panels are copies).
    pub fn cache_weights(&mut self, regions: &[&[f32]]) {
        self.imp.cache_weights(regions)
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

    fn bit_conv(&mut self, out: &mut [f32], bits: &[u8], geom: &ConvGeom, tables: &[f32]) {
        self.imp.bit_conv(out, bits, geom, tables)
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

/// The packed column panels of the engine's weight matrices, made once (`CpuGemm::cache_weights`).
///
/// In the engine every product's right operand `B` is a weight: a bound tensor or a derived one (docs/model.md's folded
/// matrices), neither of which changes after init, yet a product used to pack its `B` afresh every time (5% of an
/// INTERACTION streaming frame in perf). The cache keeps, per `B` view (its address, rows, columns and stride), its
/// `ceil(n / nr)` panels of `k x nr` floats (zero-padded) in the layout [`pack_panel`] makes, packed on the view's
/// first product into storage reserved at init. A lookup is a binary search over the sorted entries; an insertion
/// stays within the reserved capacity (no allocation after init); a view outside the regions, or one that no
/// longer fits, is packed per product by the caller. The region addresses are only compared, never dereferenced.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[derive(Debug)]
pub(crate) struct PackCache {
    nr: usize,
    /// `[start, end)` byte addresses of the immutable regions.
    regions: Vec<(usize, usize)>,
    /// Sorted by key.
    entries: Vec<(PackKey, usize)>,
    data: Vec<f32>,
}

/// A `B` view: address of its first float, rows, columns, stride.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
struct PackKey(usize, usize, usize, usize);

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl PackCache {
    /// Entries reserved besides one per 4,096 floats of the regions (a model's matrices hold far more floats).
    const SPARE_ENTRIES: usize = 256;

    /// A cache for panels `nr` wide over `regions`: storage for their total length plus an eighth (zero padding
    /// of panels narrower than `nr`).
    pub(crate) fn new(nr: usize, regions: &[&[f32]]) -> PackCache {
        let floats: usize = regions.iter().map(|r| r.len()).sum();
        PackCache {
            nr,
            regions: regions
                .iter()
                .map(|r| {
                    let start = r.as_ptr() as usize;
                    (start, start + 4 * r.len())
                })
                .collect(),
            entries: Vec::with_capacity(floats / 4096 + Self::SPARE_ENTRIES),
            data: Vec::with_capacity(floats + floats / 8),
        }
    }

    /// Bytes reserved.
    pub(crate) fn bytes(&self) -> usize {
        4 * self.data.capacity() + std::mem::size_of::<(PackKey, usize)>() * self.entries.capacity()
    }

    /// Whether the floats `b` reads lie inside one of the regions.
    pub(crate) fn holds(&self, b: &Mat<'_>) -> bool {
        let span = match b.rows() {
            0 => 0,
            r => (r - 1) * b.ld() + b.cols(),
        };
        let start = b.data().as_ptr() as usize;
        let end = start + 4 * span;
        self.regions.iter().any(|&(s, e)| s <= start && end <= e)
    }

    /// The packed panels of `b` (panel `p`, columns `p * nr..`, at `p * k * nr`), packed now if this is its first
    /// product; `None` if `b` is not inside the regions or its panels no longer fit.
    pub(crate) fn panels(&mut self, b: Mat<'_>) -> Option<&[f32]> {
        if !self.holds(&b) {
            return None;
        }
        let (k, n, nr) = (b.rows(), b.cols(), self.nr);
        let key = PackKey(b.data().as_ptr() as usize, k, n, b.ld());
        let size = k * n.div_ceil(nr) * nr;
        let at = match self.entries.binary_search_by_key(&key, |e| e.0) {
            Ok(i) => self.entries[i].1,
            Err(i) => {
                let at = self.data.len();
                if self.entries.len() == self.entries.capacity() || self.data.capacity() - at < size
                {
                    return None;
                }
                // Within the reserved capacity: neither call allocates.
                self.data.resize(at + size, 0.0);
                for (p, j) in (0..n).step_by(nr).enumerate() {
                    let panel = &mut self.data[at + p * k * nr..at + (p + 1) * k * nr];
                    pack_panel(panel, nr, k, b.data(), b.ld(), j, nr.min(n - j));
                }
                self.entries.insert(i, (key, at));
                at
            }
        };
        Some(&self.data[at..at + size])
    }
}

/// Where a product's packed panels of `B` come from: the weight cache, or the product's packing scratch.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
pub(crate) struct Panels<'s, 'b> {
    cached: Option<&'s [f32]>,
    pack: &'s mut [f32],
    b: Mat<'b>,
    nr: usize,
}

#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
impl<'s, 'b> Panels<'s, 'b> {
    /// `cached`: `b`'s panels from [`PackCache::panels`], if it had them; else each panel is packed into `pack`
    /// (at least `k * nr` floats) when asked for.
    pub(crate) fn new(
        cached: Option<&'s [f32]>,
        pack: &'s mut [f32],
        b: Mat<'b>,
        nr: usize,
    ) -> Self {
        Panels {
            cached,
            pack,
            b,
            nr,
        }
    }

    /// The panel of columns `j..j + nr` (`j` a multiple of `nr`): `k` rows of `nr` floats, zero past `B`'s last
    /// column. Valid until the next call.
    pub(crate) fn panel(&mut self, j: usize) -> *const f32 {
        let (k, n, nr) = (self.b.rows(), self.b.cols(), self.nr);
        match self.cached {
            Some(p) => p[(j / nr) * k * nr..][..k * nr].as_ptr(),
            None => {
                pack_panel(
                    self.pack,
                    nr,
                    k,
                    self.b.data(),
                    self.b.ld(),
                    j,
                    nr.min(n - j),
                );
                self.pack.as_ptr()
            }
        }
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

/// Whether `a` and `b` hold the same bits, element by element over their common length (the kernels' tests).
#[cfg(test)]
pub(crate) fn same_bits(a: &[f32], b: &[f32]) -> bool {
    a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())
}

#[cfg(test)]
mod tests {
    use super::*;
    use trajgraph_core::kernels::gemm::suite;

    /// Every kernel set gives the reference's bits (one FMA chain per element), dense and im2col.
    #[test]
    fn every_supported_kernel_passes_the_gemm_suite() {
        let mut buf = vec![0.0f32; suite::BUFFER];
        for kind in GemmKind::all_supported() {
            let mut g = CpuGemm::new(kind, 256);
            suite::check(&mut g, &mut buf);
            suite::check_indirect(&mut g);
            suite::check_row_independence(&mut g, &mut buf);
            println!("{}: the reference's bits", kind.name());
        }
    }

    /// Deterministic values in [-1, 1).
    fn values(len: usize, seed: u64) -> Vec<f32> {
        let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..len)
            .map(|_| {
                x ^= x << 13;
                x ^= x >> 7;
                x ^= x << 17;
                ((x >> 40) as f32 / (1u64 << 23) as f32) - 1.0
            })
            .collect()
    }

    #[test]
    fn cached_weight_panels_give_the_same_bits_as_packing_per_product() {
        // One "weights" buffer holding the B operands at odd offsets and strides, as the engine's flat tensors do.
        let weights = values(1 << 18, 1);
        let a = values(40 * 600, 2);
        for kind in GemmKind::all_supported() {
            let mut plain = CpuGemm::new(kind, 600);
            let mut cached = CpuGemm::new(kind, 600);
            cached.cache_weights(&[&weights]);
            let mut at = 3;
            for &(k, n, extra) in &[
                (1, 1, 0),
                (5, 7, 2),
                (17, 16, 0),
                (128, 128, 0),
                (64, 24, 9),
                (300, 33, 1),
                (600, 128, 0),
            ] {
                let ld = n + extra;
                let b = Mat::new(&weights[at..], k, n, ld);
                at += k * ld + 5;
                for m in [1, 2, 4, 5, 6, 8, 13, 16, 17, 24, 40] {
                    let am = Mat::new(&a, m, k, k);
                    for accumulate in [false, true] {
                        // Twice: the first product packs into the cache, the second reads it.
                        for round in 0..2 {
                            let mut want = values(m * n, 3);
                            let mut got = want.clone();
                            plain.matmul(MatMut::dense(&mut want, m, n), am.into(), b, accumulate);
                            cached.matmul(MatMut::dense(&mut got, m, n), am.into(), b, accumulate);
                            assert!(
                                same_bits(&want, &got),
                                "{}: m {m} k {k} n {n} ld {ld} acc {accumulate} round {round}",
                                kind.name()
                            );
                        }
                    }
                }
            }
            // The im2col product of a 3 x 3 convolution (8 channels in, 16 out) over 2 images of 6 x 6 pixels.
            use trajgraph_core::kernels::conv::{tap_offsets, tap_offsets_len, ConvGeom};
            use trajgraph_core::kernels::gemm::Im2col;
            let geom = ConvGeom {
                in_px: 6,
                in_ch: 8,
                out_px: 6,
                out_ch: 16,
                k: 3,
                stride: 1,
                pad: 1,
            };
            let mut offsets = vec![0u32; tap_offsets_len(geom.out_px, geom.k)];
            tap_offsets(&mut offsets, &geom);
            let (img_len, img_rows) = (6 * 6 * 8, 36);
            let input = values(2 * img_len, 4);
            let b = Mat::dense(&weights[at..], 9 * 8, 16);
            for images in [1, 2] {
                let m = images * img_rows;
                let mut want = vec![0.0f32; m * 16];
                let mut got = want.clone();
                for round in 0..2 {
                    let lhs = |_: ()| Im2col::new(&input, &offsets, m, 9, 8, img_rows, img_len);
                    plain.matmul(MatMut::dense(&mut want, m, 16), lhs(()).into(), b, false);
                    cached.matmul(MatMut::dense(&mut got, m, 16), lhs(()).into(), b, false);
                    assert!(
                        same_bits(&want, &got),
                        "{}: indirect, {images} images, round {round}",
                        kind.name()
                    );
                }
            }
        }
    }

    #[test]
    fn every_kernels_bit_conv_gives_the_cores_bits() {
        // The x86 kernels compile the core's bit_conv with AVX2: additions only, so the same bits as the
        // portable build, on the paper's first layer and an odd geometry, at several densities.
        use trajgraph_core::kernels::conv::{
            bit_conv, bit_conv_tables, bit_conv_tables_len, ConvGeom,
        };
        let geoms = [
            ConvGeom {
                in_px: 128,
                in_ch: 10,
                out_px: 64,
                out_ch: 32,
                k: 4,
                stride: 2,
                pad: 1,
            },
            ConvGeom {
                in_px: 24,
                in_ch: 3,
                out_px: 12,
                out_ch: 13,
                k: 5,
                stride: 2,
                pad: 2,
            },
        ];
        for (gi, geom) in geoms.iter().enumerate() {
            let w = values(geom.k * geom.k * geom.in_ch * geom.out_ch, 7 + gi as u64);
            let b = values(geom.out_ch, 8);
            let mut tables = vec![0.0f32; bit_conv_tables_len(geom)];
            bit_conv_tables(&mut tables, geom, &w, &b);
            let noise = values(geom.in_ch * geom.in_px * geom.in_px, 9);
            for percent in [0.0f32, 3.0, 10.0, 60.0, 100.0] {
                let bits: Vec<u8> = noise
                    .chunks_exact(8)
                    .map(|c| {
                        c.iter().fold(0u8, |byte, &v| {
                            byte << 1 | u8::from((v + 1.0) * 50.0 < percent)
                        })
                    })
                    .collect();
                let mut want = vec![0.0f32; geom.out_px * geom.out_px * geom.out_ch];
                bit_conv(&mut want, &bits, geom, &tables);
                for kind in GemmKind::all_supported() {
                    let mut got = vec![f32::NAN; want.len()];
                    CpuGemm::new(kind, 64).bit_conv(&mut got, &bits, geom, &tables);
                    assert!(
                        same_bits(&want, &got),
                        "{}: geometry {gi}, {percent}% set",
                        kind.name()
                    );
                }
            }
        }
    }

    #[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
    #[test]
    fn the_pack_cache_holds_its_regions_operands_only_and_stops_when_full() {
        let weights = values(4096, 5);
        let other = values(4096, 6);
        let mut cache = PackCache::new(16, &[&weights[..1024]]);
        let inside = Mat::dense(&weights[10..], 16, 40);
        // The panels are pack_panel's, panel by panel (40 columns: 16, 16 and 8 zero-padded).
        let got = cache.panels(inside).expect("inside the region").to_vec();
        assert_eq!(got.len(), 16 * 48);
        for (p, j) in [0, 16, 32].into_iter().enumerate() {
            let mut want = vec![f32::NAN; 16 * 16];
            pack_panel(&mut want, 16, 16, inside.data(), 40, j, 16.min(40 - j));
            assert_eq!(&got[p * 256..(p + 1) * 256], &want[..], "panel {p}");
        }
        // A second lookup is the same entry; a different view of the same floats is another entry.
        assert_eq!(cache.panels(inside).expect("cached"), &got[..]);
        assert_eq!(cache.entries.len(), 1);
        assert!(cache.panels(Mat::new(&weights[10..], 8, 20, 40)).is_some());
        assert_eq!(cache.entries.len(), 2);
        // Outside the region (another buffer, or running past the region's end): not cached.
        assert!(cache.panels(Mat::dense(&other, 16, 40)).is_none());
        assert!(cache.panels(Mat::dense(&weights[1000..], 2, 16)).is_none());
        assert_eq!(cache.entries.len(), 2);
        // Storage is 1024 + 128 floats: 768 + 256 are used; a 16 x 16 panel (256) no longer fits.
        assert!(cache.panels(Mat::dense(&weights[100..], 16, 16)).is_none());
        let reserved = (cache.data.capacity(), cache.entries.capacity());
        assert!(cache.panels(Mat::dense(&weights[100..], 1, 16)).is_some());
        assert_eq!(
            (cache.data.capacity(), cache.entries.capacity()),
            reserved,
            "no growth"
        );
    }

    #[test]
    fn products_beyond_the_reserved_depth_fall_back_without_allocating() {
        let mut buf = vec![0.0f32; suite::BUFFER];
        let mut g = CpuGemm::new(GemmKind::detect(), 1);
        suite::check(&mut g, &mut buf);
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
