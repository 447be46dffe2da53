//! aarch64 NEON matrix-product kernels: an 8 x 8 register tile (16 accumulators of 4 floats), for the dense and
//! the indirect (im2col-free convolution) products.
//!
//! Same contract as `trajgraph_core::kernels::gemm`. Loop nest: for each panel of 8 columns, pack that panel of `B`
//! (`k x 8`, zero-padded) contiguously; then for each block of 8 rows run the tile over all of `k`. The rows of
//! `A` come in segments: one segment of `k` floats per row for the dense product, `taps` segments of `ch` floats
//! (one per convolution tap, read straight from the input image or a zero vector) for the indirect one, so both
//! products share one tile body. Inside a segment four consecutive `A` values of each row are loaded as one vector
//! and multiplied by element (`FMLA v.4s, v.4s, v.s[lane]`): per four steps of `k`, 8 loads of `A`, 8 of `B` and 64
//! FMAs, against 8 + 2 loads per 16 FMAs with broadcasts.
//!
//! Determinism: every output element is one fused multiply-add chain over `k` in ascending order from zero (the
//! segment order is the tap order), then added to `C` when accumulating: the core's definition, so the same bits
//! as the portable kernel, the reference and the x86 kernels.
//!
//! Scratch: `k * 8` floats of packed panel and `max_k` zeros, reserved at init for the largest `k` the model
//! uses; a larger product falls back to the portable kernel (dense) or the reference (indirect) rather than
//! allocate. The engine's weights are packed once into the weight cache (`CpuGemm::cache_weights`, shared with
//! the x86 kernels: [`super::PackCache`]).

use core::arch::aarch64::*;

use trajgraph_core::kernels::gemm::{
    check_product, gemm_indirect_ref, Gemm, Lhs, Mat, MatMut, Portable,
};

use super::rows::{Dense, Indirect, Rows};
use super::{CpuKernels, GemmKind, IsaKernels, PackCache, Panels};

/// The NEON kernels in the ISA registry (`super::registry`).
pub(crate) const KERNELS: [IsaKernels; 1] = [IsaKernels {
    kind: GemmKind::Neon,
    auto: true,
    supported,
    build: |max_k| NeonGemm::new(max_k).map(|g| Box::new(g) as Box<dyn CpuKernels>),
    peak: None,
}];

const MR: usize = 8;
const NR: usize = 8;

/// Whether this CPU has NEON (architecturally always on AArch64 application cores; checked for completeness).
pub fn supported() -> bool {
    std::arch::is_aarch64_feature_detected!("neon")
}

/// The NEON matrix product with its packing scratch.
#[derive(Debug)]
pub struct NeonGemm {
    pack: Vec<f32>,
    /// Zero channel vector that padding taps of the indirect product point at.
    zeros: Vec<f32>,
    /// The weights' panels, packed once (`CpuGemm::cache_weights`).
    cache: Option<PackCache>,
}

impl NeonGemm {
    /// Bytes of its packing scratch and weight panel cache.
    pub fn scratch_bytes(&self) -> usize {
        4 * (self.pack.len() + self.zeros.len()) + self.cache.as_ref().map_or(0, PackCache::bytes)
    }

    /// `None` without NEON. `max_k` bounds the inner dimension of the products to come.
    pub fn new(max_k: usize) -> Option<NeonGemm> {
        supported().then(|| NeonGemm {
            pack: vec![0.0; max_k.max(1) * NR],
            zeros: vec![0.0; max_k.max(1)],
            cache: None,
        })
    }

    /// Every panel of 8 columns: packs it (or finds it in the weight cache), then runs its row blocks.
    ///
    /// # Safety
    /// `rows` is valid for rows `0..m` (`k` floats each over its segments); `c` holds rows `0..m` of `n` floats at
    /// stride `ldc`; `b` holds `k` rows of `n`; `k * NR <= pack.len()`.
    #[allow(clippy::too_many_arguments)]
    unsafe fn panels<R: Rows>(
        &mut self,
        m: usize,
        n: usize,
        k: usize,
        rows: &R,
        b: Mat<'_>,
        c: &mut [f32],
        ldc: usize,
        accumulate: bool,
    ) {
        debug_assert_eq!(b.rows(), k, "B holds k rows");
        let cached = self.cache.as_mut().and_then(|cache| cache.panels(b));
        let mut panels = Panels::new(cached, &mut self.pack, b, NR);
        let mut j = 0;
        while j < n {
            let w = NR.min(n - j);
            let bp = panels.panel(j);
            // SAFETY: forwarded from the caller; the panel holds k * NR floats.
            unsafe { panel(m, rows, bp, c.as_mut_ptr().add(j), ldc, w, accumulate) };
            j += NR;
        }
    }
}

impl CpuKernels for NeonGemm {
    fn scratch_bytes(&self) -> usize {
        NeonGemm::scratch_bytes(self)
    }

    fn cache_weights(&mut self, regions: &[&[f32]]) {
        self.cache = Some(PackCache::new(NR, regions));
    }
}

impl Gemm for NeonGemm {
    #[track_caller]
    fn matmul(&mut self, c: MatMut<'_>, a: Lhs<'_>, b: Mat<'_>, accumulate: bool) {
        check_product(&c, &a, &b, accumulate);
        let (m, n) = (c.rows(), c.cols());
        if m == 0 || n == 0 {
            return;
        }
        match a {
            Lhs::Strided(av) => {
                let k = av.cols();
                // k = 0 on the portable kernel: no row pointers into an empty A.
                if k == 0 || k * NR > self.pack.len() {
                    return Portable::strided(c, av, b, accumulate);
                }
                let rows = Dense {
                    a: av.data().as_ptr(),
                    lda: av.ld(),
                    k,
                };
                // SAFETY: the views and check_product guarantee rows 0..m of A (k floats at stride lda) and the
                // rows and columns of C are in bounds.
                let ldc = c.ld();
                unsafe { self.panels(m, n, k, &rows, b, c.into_data(), ldc, accumulate) };
            }
            Lhs::Im2col(av) => {
                let k = av.cols();
                if k == 0 || k * NR > self.pack.len() || av.ch() > self.zeros.len() {
                    return gemm_indirect_ref(c, av, b);
                }
                let rows = Indirect {
                    input: av.input().as_ptr(),
                    offsets: av.offsets().as_ptr(),
                    zeros: self.zeros.as_ptr(),
                    taps: av.taps(),
                    ch: av.ch(),
                    img_rows: av.img_rows(),
                    img_stride: av.img_stride(),
                };
                // SAFETY: Im2col::new guarantees every non-PAD offset has `ch` floats inside `input`, the C view
                // bounds its rows and columns; `zeros` holds at least `ch`.
                let ldc = c.ld();
                unsafe { self.panels(m, n, k, &rows, b, c.into_data(), ldc, false) };
            }
        }
    }

    fn prefers_indirect(&self) -> bool {
        true
    }
}

/// All row blocks of one packed panel: full 8-row tiles, then the remainder with its exact height.
///
/// # Safety
/// `rows` is valid for rows `0..m`; `bp` holds `segments * seg_len * 8` floats; `c` rows `0..m` of `w <= 8`
/// floats at stride `ldc`.
unsafe fn panel<R: Rows>(
    m: usize,
    rows: &R,
    bp: *const f32,
    c: *mut f32,
    ldc: usize,
    w: usize,
    accumulate: bool,
) {
    // SAFETY: forwarded from the caller's contract.
    unsafe {
        let mut i = 0;
        while i + MR <= m {
            tile::<MR, R>(i, rows, bp, c, ldc, w, accumulate);
            i += MR;
        }
        match m - i {
            0 => {}
            1 => tile::<1, R>(i, rows, bp, c, ldc, w, accumulate),
            2 => tile::<2, R>(i, rows, bp, c, ldc, w, accumulate),
            3 => tile::<3, R>(i, rows, bp, c, ldc, w, accumulate),
            4 => tile::<4, R>(i, rows, bp, c, ldc, w, accumulate),
            5 => tile::<5, R>(i, rows, bp, c, ldc, w, accumulate),
            6 => tile::<6, R>(i, rows, bp, c, ldc, w, accumulate),
            7 => tile::<7, R>(i, rows, bp, c, ldc, w, accumulate),
            _ => unreachable!("remainder below the tile height"),
        }
    }
}

/// One step of `k` (`LANE` of the loaded `A` vectors) over the tile.
macro_rules! lane_step {
    ($lane:literal, $bt:expr, $av:expr, $acc0:expr, $acc1:expr) => {{
        let b0 = vld1q_f32($bt);
        let b1 = vld1q_f32($bt.add(4));
        for r in 0..M {
            $acc0[r] = vfmaq_laneq_f32::<$lane>($acc0[r], b0, $av[r]);
            $acc1[r] = vfmaq_laneq_f32::<$lane>($acc1[r], b1, $av[r]);
        }
    }};
}

/// The `M` rows starting at `i` against one packed panel.
///
/// # Safety
/// As [`panel`], for rows `i..i + M`.
#[inline(always)]
unsafe fn tile<const M: usize, R: Rows>(
    i: usize,
    rows: &R,
    bp: *const f32,
    c: *mut f32,
    ldc: usize,
    w: usize,
    accumulate: bool,
) {
    // SAFETY (whole body): every pointer comes from the contract: segment `s` of row `i + r` holds `len` floats,
    // the panel `segments * len * 8`; partial panels are stored through a stack tile.
    unsafe {
        let mut acc0 = [vdupq_n_f32(0.0); M];
        let mut acc1 = [vdupq_n_f32(0.0); M];
        let mut row = [core::ptr::null::<f32>(); M];
        let len = rows.seg_len();
        for s in 0..rows.segments() {
            for (r, p) in row.iter_mut().enumerate() {
                *p = rows.row(i + r, s);
            }
            let bt = bp.add(s * len * NR);
            let mut p = 0;
            while p + 4 <= len {
                let mut av = [vdupq_n_f32(0.0); M];
                for r in 0..M {
                    av[r] = vld1q_f32(row[r].add(p));
                }
                let b = bt.add(p * NR);
                lane_step!(0, b, av, acc0, acc1);
                lane_step!(1, b.add(NR), av, acc0, acc1);
                lane_step!(2, b.add(2 * NR), av, acc0, acc1);
                lane_step!(3, b.add(3 * NR), av, acc0, acc1);
                p += 4;
            }
            while p < len {
                let b0 = vld1q_f32(bt.add(p * NR));
                let b1 = vld1q_f32(bt.add(p * NR + 4));
                for r in 0..M {
                    let a = *row[r].add(p);
                    acc0[r] = vfmaq_n_f32(acc0[r], b0, a);
                    acc1[r] = vfmaq_n_f32(acc1[r], b1, a);
                }
                p += 1;
            }
        }
        for r in 0..M {
            let crow = c.add((i + r) * ldc);
            if w == NR {
                let (mut v0, mut v1) = (acc0[r], acc1[r]);
                if accumulate {
                    v0 = vaddq_f32(vld1q_f32(crow), v0);
                    v1 = vaddq_f32(vld1q_f32(crow.add(4)), v1);
                }
                vst1q_f32(crow, v0);
                vst1q_f32(crow.add(4), v1);
            } else {
                let mut t = [0.0f32; NR];
                vst1q_f32(t.as_mut_ptr(), acc0[r]);
                vst1q_f32(t.as_mut_ptr().add(4), acc1[r]);
                for (col, &v) in t.iter().enumerate().take(w) {
                    let dst = crow.add(col);
                    *dst = if accumulate { *dst + v } else { v };
                }
            }
        }
    }
}
