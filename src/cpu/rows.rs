//! Where a SIMD tile's rows of `A` come from, shared by the x86 and the NEON kernels: `segments()` runs of
//! `seg_len()` consecutive floats per row, read in order: one run of `k` floats for the strided product
//! ([`Dense`]), one run of `ch` per convolution tap for the im2col one ([`Indirect`]). So the dense and the
//! indirect products share each tile body and its reduction order (ascending `k`).

use trajgraph_core::kernels::gemm::PAD;

pub(crate) trait Rows {
    fn segments(&self) -> usize;
    fn seg_len(&self) -> usize;
    /// # Safety
    /// `row` is a row of the product and `seg < segments()`; the pointer is then valid for `seg_len()` floats.
    unsafe fn row(&self, row: usize, seg: usize) -> *const f32;
}

/// The rows of a strided `A`: `k` floats each, `lda` apart.
pub(crate) struct Dense {
    pub a: *const f32,
    pub lda: usize,
    pub k: usize,
}

impl Rows for Dense {
    #[inline(always)]
    fn segments(&self) -> usize {
        1
    }
    #[inline(always)]
    fn seg_len(&self) -> usize {
        self.k
    }
    #[inline(always)]
    unsafe fn row(&self, row: usize, _seg: usize) -> *const f32 {
        // SAFETY: forwarded from the caller (row inside A).
        unsafe { self.a.add(row * self.lda) }
    }
}

/// The rows of an im2col operand (`trajgraph_core::kernels::gemm::Im2col`), with a zero vector of at least `ch`
/// floats that padding taps point at.
pub(crate) struct Indirect {
    pub input: *const f32,
    pub offsets: *const u32,
    pub zeros: *const f32,
    pub taps: usize,
    pub ch: usize,
    pub img_rows: usize,
    pub img_stride: usize,
}

impl Rows for Indirect {
    #[inline(always)]
    fn segments(&self) -> usize {
        self.taps
    }
    #[inline(always)]
    fn seg_len(&self) -> usize {
        self.ch
    }
    #[inline(always)]
    unsafe fn row(&self, row: usize, t: usize) -> *const f32 {
        // SAFETY: forwarded from the caller; PAD taps read the zero vector.
        unsafe {
            let o = *self.offsets.add((row % self.img_rows) * self.taps + t);
            if o == PAD {
                self.zeros
            } else {
                self.input
                    .add((row / self.img_rows) * self.img_stride + o as usize)
            }
        }
    }
}
