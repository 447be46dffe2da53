//! x86_64 matrix-product kernels: AVX-512F (12 x 32 register tile) and AVX2 + FMA (6 x 16).
//!
//! Same contract as `trajgraph_core::kernels::gemm` (`C = A . B` or `C += A . B`, row-major with strides). The
//! loop nest is: for each column panel of `NR` columns, pack that panel of `B` (`k x NR`, zero-padded) into a
//! contiguous scratch buffer; then for each block of `MR` rows run the register-tile kernel over all `k`. Packing
//! keeps the panel in L1 for every row block (reading a 128-wide `B` with its natural 512-byte row stride would
//! map the panel onto a few cache sets). Each output element is accumulated with FMAs over `k` in ascending order
//! from zero, then added to `C` when accumulating: the core's definition (`trajgraph_core::kernels::gemm`), so the
//! results are the portable kernel's and the reference's bits, on every CPU.
//!
//! Scratch: `k * NR` floats, reserved at init for the largest `k` the model uses; a call with a larger `k` falls
//! back to the portable kernel rather than allocate. With the weight cache (`CpuGemm::cache_weights`, the
//! engine's kernels), a `B` that is one of the engine's weights is packed on its first product only and its panels
//! are read from the cache afterwards (`PackCache`); the arithmetic is the same, so are the bits.

use core::arch::x86_64::*;

use trajgraph_core::kernels::conv::ConvGeom;
use trajgraph_core::kernels::gemm::{
    check_product, gemm_indirect_ref, Gemm, Im2col, Lhs, Mat, MatMut, Portable, PAD,
};

use super::rows::{Dense, Indirect, Rows};
use super::{CpuKernels, GemmKind, IsaKernels, PackCache, Panels};

/// Which instruction set a [`X86Gemm`] uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Avx512,
    Avx2,
}

impl Isa {
    pub fn supported(self) -> bool {
        match self {
            Isa::Avx512 => is_x86_feature_detected!("avx512f"),
            Isa::Avx2 => is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"),
        }
    }

    fn nr(self) -> usize {
        match self {
            Isa::Avx512 => 32,
            Isa::Avx2 => 16,
        }
    }

    /// Whether an `m x k . k x n` product reads `B` in place rather than pack it (`cached`: its panels are in
    /// the weight cache, so the packed tiles cost no packing). AVX2 (measured with `trajgraph bench-kernels` on a
    /// Zen-class EPYC): up to 4 rows always (one pass over `B` in wide column chunks); up to 16 rows while `B`
    /// fits in half the L2 and is not cached, since the direct tiles pass over it once per 6 rows (with a 1 MB
    /// `B`, k = 2048, 16 direct rows ran at 37 GFLOP/s against about 50 packed).
    fn direct(self, m: usize, k: usize, n: usize, cached: bool) -> bool {
        match self {
            Isa::Avx512 => m <= SMALL_M,
            Isa::Avx2 => {
                m <= 4 || (!cached && m <= AVX2_DIRECT_M && k * n * 4 <= AVX2_DIRECT_B_BYTES)
            }
        }
    }
}

/// The x86 kernels in the ISA registry (`super::registry`), fastest first.
pub(crate) const KERNELS: [IsaKernels; 2] = [
    IsaKernels {
        kind: GemmKind::Avx512,
        auto: true,
        supported: || Isa::Avx512.supported(),
        build: |max_k| X86Gemm::new(Isa::Avx512, max_k).map(|g| Box::new(g) as Box<dyn CpuKernels>),
        peak: Some(|| fma_peak_gflops(Isa::Avx512)),
    },
    IsaKernels {
        kind: GemmKind::Avx2,
        auto: true,
        supported: || Isa::Avx2.supported(),
        build: |max_k| X86Gemm::new(Isa::Avx2, max_k).map(|g| Box::new(g) as Box<dyn CpuKernels>),
        peak: Some(|| fma_peak_gflops(Isa::Avx2)),
    },
];

/// A SIMD matrix product with its packing scratch.
#[derive(Debug)]
pub struct X86Gemm {
    isa: Isa,
    pack: Vec<f32>,
    /// Zero channel vector that padding taps of the indirect product point at.
    zeros: Vec<f32>,
    /// The weights' panels, packed once (`CpuGemm::cache_weights`).
    cache: Option<PackCache>,
    /// Whether this CPU has AVX2, for `bit_conv` (detected once here, not per patch; the AVX-512 kernels'
    /// check names AVX-512F only).
    avx2: bool,
}

impl X86Gemm {
    /// `None` if the CPU lacks the instruction set. `max_k` bounds the inner dimension of the products to come.
    pub fn new(isa: Isa, max_k: usize) -> Option<X86Gemm> {
        isa.supported().then(|| X86Gemm {
            isa,
            pack: vec![0.0; max_k.max(1) * isa.nr()],
            zeros: vec![0.0; max_k.max(1)],
            cache: None,
            avx2: is_x86_feature_detected!("avx2"),
        })
    }

    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Bytes of its packing scratch and weight panel cache.
    pub fn scratch_bytes(&self) -> usize {
        4 * (self.pack.len() + self.zeros.len()) + self.cache.as_ref().map_or(0, PackCache::bytes)
    }

    /// Whether `b` is an operand the weight cache holds (or will hold after its first product).
    fn cacheable(&self, b: &Mat<'_>) -> bool {
        self.cache.as_ref().is_some_and(|c| c.holds(b))
    }
}

impl CpuKernels for X86Gemm {
    fn scratch_bytes(&self) -> usize {
        X86Gemm::scratch_bytes(self)
    }

    fn cache_weights(&mut self, regions: &[&[f32]]) {
        self.cache = Some(PackCache::new(self.isa.nr(), regions));
    }
}

impl Gemm for X86Gemm {
    #[track_caller]
    fn matmul(&mut self, c: MatMut<'_>, a: Lhs<'_>, b: Mat<'_>, accumulate: bool) {
        check_product(&c, &a, &b, accumulate);
        match a {
            Lhs::Strided(a) => self.strided(c, a, b, accumulate),
            Lhs::Im2col(a) => self.indirect(c, a, b),
        }
    }

    fn prefers_indirect(&self) -> bool {
        true
    }

    fn bit_conv(&mut self, out: &mut [f32], bits: &[u8], geom: &ConvGeom, tables: &[f32]) {
        if self.avx2 {
            // SAFETY: AVX2 is present (detected in X86Gemm::new).
            unsafe { bit_conv_avx2(out, bits, geom, tables) }
        } else {
            trajgraph_core::kernels::conv::bit_conv(out, bits, geom, tables)
        }
    }
}

/// The core's `bit_conv` compiled with AVX2 (8-float additions instead of SSE2's 4; the same bits).
#[target_feature(enable = "avx2")]
unsafe fn bit_conv_avx2(out: &mut [f32], bits: &[u8], geom: &ConvGeom, tables: &[f32]) {
    trajgraph_core::kernels::conv::bit_conv(out, bits, geom, tables)
}

impl X86Gemm {
    /// The strided product (shapes checked by the caller).
    fn strided(&mut self, cv: MatMut<'_>, av: Mat<'_>, bv: Mat<'_>, accumulate: bool) {
        let (m, n, k) = (cv.rows(), cv.cols(), av.cols());
        if m == 0 || n == 0 {
            return;
        }
        let nr = self.isa.nr();
        // k = 0 (C = 0, or unchanged) on the portable kernel: no row pointers into an empty A.
        if k == 0 || k * nr > self.pack.len() {
            return Portable::strided(cv, av, bv, accumulate);
        }
        let (a, lda, b, ldb, ldc) = (av.data(), av.ld(), bv.data(), bv.ld(), cv.ld());
        let c = cv.into_data();
        if self.isa.direct(m, k, n, self.cacheable(&bv)) {
            // A few rows (decoder heads of a small scene, the last map-encoder layers): packing B would cost more
            // than the product, so stream B's rows in place. Same reduction order as the packed tiles.
            // SAFETY: as below; `b` holds k rows of n floats at stride ldb.
            unsafe {
                match self.isa {
                    Isa::Avx512 => avx512_small(
                        m,
                        n,
                        k,
                        a.as_ptr(),
                        lda,
                        b.as_ptr(),
                        ldb,
                        c.as_mut_ptr(),
                        ldc,
                        accumulate,
                    ),
                    Isa::Avx2 => avx2_direct(
                        m,
                        n,
                        k,
                        a.as_ptr(),
                        lda,
                        b.as_ptr(),
                        ldb,
                        c.as_mut_ptr(),
                        ldc,
                        accumulate,
                    ),
                }
            }
            return;
        }
        let cached = self.cache.as_mut().and_then(|cache| cache.panels(bv));
        let mut panels = Panels::new(cached, &mut self.pack, bv, nr);
        let mut j = 0;
        while j < n {
            let w = nr.min(n - j);
            // B[.., j..j+w] as k rows of nr floats, zero-padded: cached, or packed now.
            let bp = panels.panel(j);
            // SAFETY: the CPU supports the instruction set (checked in `new`); the views and check_product guarantee
            // that rows i..i+mr of A (k elements each, stride lda) and of C (columns j..j+w, stride ldc) are in
            // bounds, and the panel holds k * nr floats.
            unsafe {
                let rows = Dense {
                    a: a.as_ptr(),
                    lda,
                    k,
                };
                let cj = c.as_mut_ptr().add(j);
                match self.isa {
                    Isa::Avx512 => avx512_panel(m, &rows, bp, cj, ldc, w, accumulate),
                    Isa::Avx2 => avx2_panel(m, &rows, bp, cj, ldc, w, accumulate),
                }
            }
            j += nr;
        }
    }
}

/// Products with at most this many rows skip packing (AVX-512).
const SMALL_M: usize = 4;

/// Products with at most this many rows skip packing (AVX2). At most the packing buffer's `NR` (16) rows, so
/// that the indirect form can gather its rows into it.
const AVX2_DIRECT_M: usize = 16;

/// The largest `B` (bytes) AVX2 products of 5 to 16 rows read in place.
const AVX2_DIRECT_B_BYTES: usize = 256 * 1024;

/// # Safety
/// AVX-512F available; `a` valid for `m` rows of `k` floats at stride `lda`, `b` for `k` rows of `n` at stride
/// `ldb`, `c` for `m` rows of `n` at stride `ldc`.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn avx512_small(
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    // SAFETY (whole body): offsets stay inside the ranges of the contract; the last chunk of a row is masked.
    unsafe {
        for i in 0..m {
            let mut j = 0;
            while j < n {
                let w = 16.min(n - j);
                let mask: __mmask16 = if w == 16 {
                    0xFFFF
                } else {
                    ((1u32 << w) - 1) as u16
                };
                let mut acc = _mm512_setzero_ps();
                for p in 0..k {
                    let bv = _mm512_maskz_loadu_ps(mask, b.add(p * ldb + j));
                    acc = _mm512_fmadd_ps(_mm512_set1_ps(*a.add(i * lda + p)), bv, acc);
                }
                let dst = c.add(i * ldc + j);
                if accumulate {
                    acc = _mm512_add_ps(_mm512_maskz_loadu_ps(mask, dst), acc);
                }
                _mm512_mask_storeu_ps(dst, mask, acc);
                j += 16;
            }
        }
    }
}

/// # Safety
/// AVX2 and FMA available; as [`avx512_small`].
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn avx2_direct(
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
) {
    let args = Direct {
        n,
        k,
        a,
        lda,
        b,
        ldb,
        c,
        ldc,
        accumulate,
    };
    // Tiles of 6 rows x 16 columns as the packed kernel; a remainder of r rows widens its column chunk so that
    // about 12 independent accumulator chains hide the FMA latency.
    // SAFETY: forwarded from the caller's contract.
    unsafe {
        let mut i = 0;
        while i + 6 <= m {
            avx2_direct_rows::<6, 2>(i, &args);
            i += 6;
        }
        match m - i {
            0 => {}
            1 => avx2_direct_rows::<1, 8>(i, &args),
            2 => avx2_direct_rows::<2, 6>(i, &args),
            3 => avx2_direct_rows::<3, 4>(i, &args),
            4 => avx2_direct_rows::<4, 3>(i, &args),
            5 => avx2_direct_rows::<5, 2>(i, &args),
            _ => unreachable!("remainder below the tile height"),
        }
    }
}

/// The operands of a direct (unpacked) product.
struct Direct {
    n: usize,
    k: usize,
    a: *const f32,
    lda: usize,
    b: *const f32,
    ldb: usize,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
}

/// # Safety
/// As [`avx2_direct`], for rows `i..i + MR`; all `n` columns in chunks of `8 * NV`, the last one masked.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn avx2_direct_rows<const MR: usize, const NV: usize>(i: usize, d: &Direct) {
    let mut j = 0;
    while j < d.n {
        let w = (8 * NV).min(d.n - j);
        // SAFETY: forwarded; masked lanes are neither read nor written.
        unsafe {
            if w == 8 * NV {
                avx2_direct_chunk::<MR, NV, false>(i, j, w, d)
            } else {
                avx2_direct_chunk::<MR, NV, true>(i, j, w, d)
            }
        }
        j += 8 * NV;
    }
}

/// # Safety
/// As [`avx2_direct_rows`], for columns `j..j + w` (`w <= 8 * NV`; `w == 8 * NV` unless `MASKED`).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn avx2_direct_chunk<const MR: usize, const NV: usize, const MASKED: bool>(
    i: usize,
    j: usize,
    w: usize,
    d: &Direct,
) {
    // Lane l of vector v is live when 8 v + l < w.
    let mut masks = [_mm256_setzero_si256(); NV];
    for (v, mk) in masks.iter_mut().enumerate() {
        let live = (w as i32 - 8 * v as i32).clamp(0, 8);
        *mk = _mm256_cmpgt_epi32(
            _mm256_set1_epi32(live),
            _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
        );
    }
    // Vectors at or past `live` columns hold no live lane: they are neither loaded nor stored, and no pointer is
    // formed to them (an offset past the end of an operand is undefined behaviour even when fully masked).
    let live = if MASKED { w.div_ceil(8) } else { NV };
    // SAFETY (whole body): rows i..i+MR of A and C and rows 0..k of B are in bounds by the contract; columns
    // past w are masked.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); NV]; MR];
        for p in 0..d.k {
            let brow = d.b.add(p * d.ldb + j);
            let mut bv = [_mm256_setzero_ps(); NV];
            for (v, x) in bv.iter_mut().enumerate().take(live) {
                *x = if MASKED {
                    _mm256_maskload_ps(brow.add(8 * v), masks[v])
                } else {
                    _mm256_loadu_ps(brow.add(8 * v))
                };
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let av = _mm256_set1_ps(*d.a.add((i + r) * d.lda + p));
                for (x, bx) in row.iter_mut().zip(&bv) {
                    *x = _mm256_fmadd_ps(av, *bx, *x);
                }
            }
        }
        for (r, row) in acc.iter().enumerate() {
            let crow = d.c.add((i + r) * d.ldc + j);
            for (v, &x) in row.iter().enumerate().take(live) {
                let dst = crow.add(8 * v);
                if MASKED {
                    let x = if d.accumulate {
                        _mm256_add_ps(_mm256_maskload_ps(dst, masks[v]), x)
                    } else {
                        x
                    };
                    _mm256_maskstore_ps(dst, masks[v], x);
                } else {
                    let x = if d.accumulate {
                        _mm256_add_ps(_mm256_loadu_ps(dst), x)
                    } else {
                        x
                    };
                    _mm256_storeu_ps(dst, x);
                }
            }
        }
    }
}

impl X86Gemm {
    /// The im2col product (shapes checked by the caller).
    fn indirect(&mut self, cv: MatMut<'_>, av: Im2col<'_>, bv: Mat<'_>) {
        let (m, n) = (cv.rows(), cv.cols());
        let (input, offsets, taps, ch) = (av.input(), av.offsets(), av.taps(), av.ch());
        let (img_rows, img_stride) = (av.img_rows(), av.img_stride());
        let (b, ldb, ldc) = (bv.data(), bv.ld(), cv.ld());
        let k = taps * ch;
        let nr = self.isa.nr();
        if m == 0 || n == 0 {
            return;
        }
        if k == 0 || k * nr > self.pack.len() || ch > self.zeros.len() {
            return gemm_indirect_ref(cv, av, bv);
        }
        let c = cv.into_data();
        if self.isa.direct(m, k, n, self.cacheable(&bv)) {
            // Few rows (the last map-encoder layers): gather them (m * k <= k * nr floats fit the packing buffer)
            // and stream B directly, as the dense small-row path does.
            for r in 0..m {
                let base = (r / img_rows) * img_stride;
                for t in 0..taps {
                    let o = offsets[(r % img_rows) * taps + t];
                    let dst = &mut self.pack[r * k + t * ch..r * k + (t + 1) * ch];
                    if o == PAD {
                        dst.iter_mut().for_each(|v| *v = 0.0);
                    } else {
                        dst.copy_from_slice(&input[base + o as usize..base + o as usize + ch]);
                    }
                }
            }
            // SAFETY: the instruction set was checked in `new`; the gathered rows hold m * k floats; the views
            // bound B and C.
            unsafe {
                let f = match self.isa {
                    Isa::Avx512 => avx512_small,
                    Isa::Avx2 => avx2_direct,
                };
                f(
                    m,
                    n,
                    k,
                    self.pack.as_ptr(),
                    k,
                    b.as_ptr(),
                    ldb,
                    c.as_mut_ptr(),
                    ldc,
                    false,
                )
            };
            return;
        }
        let cached = self.cache.as_mut().and_then(|cache| cache.panels(bv));
        let mut panels = Panels::new(cached, &mut self.pack, bv, nr);
        let mut j = 0;
        while j < n {
            let w = nr.min(n - j);
            let bp = panels.panel(j);
            // SAFETY: the instruction set was checked in `new`; Im2col::new guarantees every non-PAD offset has
            // `ch` floats inside `input`, `zeros` holds at least `ch`, and the C view bounds its rows/columns.
            unsafe {
                let ind = Indirect {
                    input: input.as_ptr(),
                    offsets: offsets.as_ptr(),
                    zeros: self.zeros.as_ptr(),
                    taps,
                    ch,
                    img_rows,
                    img_stride,
                };
                let cj = c.as_mut_ptr().add(j);
                match self.isa {
                    Isa::Avx512 => avx512_panel(m, &ind, bp, cj, ldc, w, false),
                    Isa::Avx2 => avx2_panel(m, &ind, bp, cj, ldc, w, false),
                }
            }
            j += nr;
        }
    }
}

/// One register width's operations: the tile body ([`tile`]) is written once for AVX2 and AVX-512, whose only
/// difference there is the vector width (8 or 16 floats; the tile is `MR` rows by two vectors).
trait Simd: Copy {
    /// Floats per register.
    const W: usize;
    /// Rows per full tile (what the register file holds: 2 accumulators per row plus operands).
    const MR: usize;
    /// # Safety (every method)
    /// The instruction set is available; pointers are valid for the lanes used.
    unsafe fn zero() -> Self;
    unsafe fn splat(x: f32) -> Self;
    unsafe fn load(p: *const f32) -> Self;
    /// `a * b + acc`, one rounding.
    unsafe fn fma(a: Self, b: Self, acc: Self) -> Self;
    /// Writes lanes `0..w` (`1 <= w <= W`) of `v` to `p`, each added to the float there (`p + v`) when
    /// `accumulate`; touches nothing past lane `w`.
    unsafe fn store(p: *mut f32, v: Self, w: usize, accumulate: bool);
}

#[derive(Clone, Copy)]
struct V512(__m512);

impl Simd for V512 {
    const W: usize = 16;
    const MR: usize = 12;
    #[inline(always)]
    unsafe fn zero() -> Self {
        // SAFETY: AVX-512F is available (trait contract).
        V512(unsafe { _mm512_setzero_ps() })
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        // SAFETY: as above.
        V512(unsafe { _mm512_set1_ps(x) })
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: `p` holds 16 floats (trait contract).
        V512(unsafe { _mm512_loadu_ps(p) })
    }
    #[inline(always)]
    unsafe fn fma(a: Self, b: Self, acc: Self) -> Self {
        // SAFETY: as above.
        V512(unsafe { _mm512_fmadd_ps(a.0, b.0, acc.0) })
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: Self, w: usize, accumulate: bool) {
        let mask: __mmask16 = if w >= 16 {
            0xFFFF
        } else {
            ((1u32 << w) - 1) as u16
        };
        // SAFETY: masked loads and stores touch lanes 0..w only, which `p` holds (trait contract).
        unsafe {
            let mut x = v.0;
            if accumulate {
                x = _mm512_add_ps(_mm512_maskz_loadu_ps(mask, p), x);
            }
            _mm512_mask_storeu_ps(p, mask, x);
        }
    }
}

#[derive(Clone, Copy)]
struct V256(__m256);

impl Simd for V256 {
    const W: usize = 8;
    const MR: usize = 6;
    #[inline(always)]
    unsafe fn zero() -> Self {
        // SAFETY: AVX2 is available (trait contract).
        V256(unsafe { _mm256_setzero_ps() })
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        // SAFETY: as above.
        V256(unsafe { _mm256_set1_ps(x) })
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: `p` holds 8 floats (trait contract).
        V256(unsafe { _mm256_loadu_ps(p) })
    }
    #[inline(always)]
    unsafe fn fma(a: Self, b: Self, acc: Self) -> Self {
        // SAFETY: AVX2 and FMA are available (trait contract).
        V256(unsafe { _mm256_fmadd_ps(a.0, b.0, acc.0) })
    }
    #[inline(always)]
    unsafe fn store(p: *mut f32, v: Self, w: usize, accumulate: bool) {
        // SAFETY: `p` holds lanes 0..w (trait contract); a partial vector goes through a stack copy so that
        // nothing past lane w is touched.
        unsafe {
            if w == 8 {
                let mut x = v.0;
                if accumulate {
                    x = _mm256_add_ps(_mm256_loadu_ps(p), x);
                }
                _mm256_storeu_ps(p, x);
            } else {
                let mut lanes = [0.0f32; 8];
                _mm256_storeu_ps(lanes.as_mut_ptr(), v.0);
                for (col, &x) in lanes.iter().enumerate().take(w) {
                    let dst = p.add(col);
                    *dst = if accumulate { *dst + x } else { x };
                }
            }
        }
    }
}

/// The `MR` rows from `i` of one packed panel (`bp`: `k` rows of `2 * V::W` floats) into columns `0..w` of `c`.
/// Every output element is one FMA chain over `k` in ascending order from zero, then added to `c` when
/// accumulating.
///
/// # Safety
/// `V`'s instruction set is available; rows `i..i + MR` of `rows` are valid; `bp` holds `segments * seg_len`
/// packed rows of `2 * V::W` floats; `1 <= w <= 2 * V::W`; `c` holds rows `i..i + MR` of `w` floats at stride
/// `ldc`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn tile<V: Simd, R: Rows, const MR: usize>(
    i: usize,
    rows: &R,
    bp: *const f32,
    c: *mut f32,
    ldc: usize,
    w: usize,
    accumulate: bool,
) {
    let nr = 2 * V::W;
    // SAFETY (whole body): every pointer stays inside the ranges of the contract.
    unsafe {
        let mut acc0 = [V::zero(); MR];
        let mut acc1 = [V::zero(); MR];
        let mut ptr = [core::ptr::null::<f32>(); MR];
        let len = rows.seg_len();
        for s in 0..rows.segments() {
            for (r, p) in ptr.iter_mut().enumerate() {
                *p = rows.row(i + r, s);
            }
            let bs = bp.add(s * len * nr);
            for ci in 0..len {
                let b0 = V::load(bs.add(ci * nr));
                let b1 = V::load(bs.add(ci * nr + V::W));
                for r in 0..MR {
                    let av = V::splat(*ptr[r].add(ci));
                    acc0[r] = V::fma(av, b0, acc0[r]);
                    acc1[r] = V::fma(av, b1, acc1[r]);
                }
            }
        }
        for r in 0..MR {
            let crow = c.add((i + r) * ldc);
            V::store(crow, acc0[r], w.min(V::W), accumulate);
            if w > V::W {
                V::store(crow.add(V::W), acc1[r], w - V::W, accumulate);
            }
        }
    }
}

/// Every row block of one packed panel: full `V::MR`-row tiles, then the remainder with its exact height.
///
/// # Safety
/// As [`tile`], for rows `0..m`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn panel<V: Simd, R: Rows>(
    m: usize,
    rows: &R,
    bp: *const f32,
    c: *mut f32,
    ldc: usize,
    w: usize,
    accumulate: bool,
) {
    // The full-tile step below instantiates these two heights only.
    const { assert!(V::MR == 6 || V::MR == 12) };
    // SAFETY: forwarded; every tile's rows lie below m.
    unsafe {
        let mut i = 0;
        while i + V::MR <= m {
            if V::MR == 12 {
                tile::<V, R, 12>(i, rows, bp, c, ldc, w, accumulate);
            } else {
                tile::<V, R, 6>(i, rows, bp, c, ldc, w, accumulate);
            }
            i += V::MR;
        }
        let t = (i, rows, bp, c, ldc, w, accumulate);
        match m - i {
            0 => {}
            1 => tile::<V, R, 1>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            2 => tile::<V, R, 2>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            3 => tile::<V, R, 3>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            4 => tile::<V, R, 4>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            5 => tile::<V, R, 5>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            6 if V::MR > 6 => tile::<V, R, 6>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            7 if V::MR > 7 => tile::<V, R, 7>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            8 if V::MR > 8 => tile::<V, R, 8>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            9 if V::MR > 9 => tile::<V, R, 9>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            10 if V::MR > 10 => tile::<V, R, 10>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            11 if V::MR > 11 => tile::<V, R, 11>(t.0, t.1, t.2, t.3, t.4, t.5, t.6),
            _ => unreachable!("remainder below the tile height"),
        }
    }
}

/// [`panel`] with AVX-512F code generation.
///
/// # Safety
/// AVX-512F available; as [`tile`] for rows `0..m` with `2 * 16`-float panel rows and `w <= 32`.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn avx512_panel<R: Rows>(
    m: usize,
    rows: &R,
    bp: *const f32,
    c: *mut f32,
    ldc: usize,
    w: usize,
    accumulate: bool,
) {
    // SAFETY: forwarded; the instruction set is this function's.
    unsafe { panel::<V512, R>(m, rows, bp, c, ldc, w, accumulate) }
}

/// [`panel`] with AVX2 + FMA code generation.
///
/// # Safety
/// AVX2 and FMA available; as [`tile`] for rows `0..m` with `2 * 8`-float panel rows and `w <= 16`.
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn avx2_panel<R: Rows>(
    m: usize,
    rows: &R,
    bp: *const f32,
    c: *mut f32,
    ldc: usize,
    w: usize,
    accumulate: bool,
) {
    // SAFETY: forwarded; the instruction set is this function's.
    unsafe { panel::<V256, R>(m, rows, bp, c, ldc, w, accumulate) }
}

/// Independent FMA chains of the AVX2 peak loop: enough to cover the FMA latency on two pipes (4-5 cycles x 2),
/// few enough to stay in the 16 ymm registers with the two operands (24, as the AVX-512 loop uses with its 32
/// registers, spilled to the stack and measured about half the real peak).
const AVX2_PEAK_CHAINS: usize = 12;

/// Measured f32 FMA throughput of one core, in GFLOP/s: independent chains of `isa`-wide FMAs, no memory
/// traffic (the ceiling the matrix product is compared against; on AVX-512 it is 64 FLOP per cycle).
pub fn fma_peak_gflops(isa: Isa) -> Option<f64> {
    if !isa.supported() {
        return None;
    }
    let iters = 20_000_000usize;
    let mut best = 0.0f64;
    for _ in 0..3 {
        let t = std::time::Instant::now();
        // SAFETY: the instruction set was checked above.
        let v = unsafe {
            match isa {
                Isa::Avx512 => fma_loop_512(iters),
                Isa::Avx2 => fma_loop_256(iters),
            }
        };
        std::hint::black_box(v);
        let (lanes, chains) = match isa {
            Isa::Avx512 => (16.0, 24.0),
            Isa::Avx2 => (8.0, AVX2_PEAK_CHAINS as f64),
        };
        best = best.max(iters as f64 * chains * lanes * 2.0 / t.elapsed().as_secs_f64() / 1e9);
    }
    Some(best)
}

/// # Safety
/// AVX-512F available.
#[target_feature(enable = "avx512f")]
unsafe fn fma_loop_512(iters: usize) -> f32 {
    // Opaque inputs: the compiler must not see through the chain.
    let mut acc = [_mm512_set1_ps(std::hint::black_box(0.0)); 24];
    let (a, b) = (
        _mm512_set1_ps(std::hint::black_box(0.999_999)),
        _mm512_set1_ps(std::hint::black_box(1e-7)),
    );
    let iters = std::hint::black_box(iters);
    for _ in 0..iters {
        for r in acc.iter_mut() {
            *r = _mm512_fmadd_ps(*r, a, b);
        }
    }
    let mut s = _mm512_setzero_ps();
    for r in acc {
        s = _mm512_add_ps(s, r);
    }
    _mm512_reduce_add_ps(s)
}

/// # Safety
/// AVX2 and FMA available.
#[target_feature(enable = "avx2,fma")]
unsafe fn fma_loop_256(iters: usize) -> f32 {
    let mut acc = [_mm256_set1_ps(std::hint::black_box(0.0)); AVX2_PEAK_CHAINS];
    let (a, b) = (
        _mm256_set1_ps(std::hint::black_box(0.999_999)),
        _mm256_set1_ps(std::hint::black_box(1e-7)),
    );
    let iters = std::hint::black_box(iters);
    for _ in 0..iters {
        for r in acc.iter_mut() {
            *r = _mm256_fmadd_ps(*r, a, b);
        }
    }
    let mut out = [0.0f32; 8];
    let mut s = _mm256_setzero_ps();
    for r in acc {
        s = _mm256_add_ps(s, r);
    }
    // SAFETY: `out` holds 8 floats.
    unsafe { _mm256_storeu_ps(out.as_mut_ptr(), s) };
    out.iter().sum()
}
