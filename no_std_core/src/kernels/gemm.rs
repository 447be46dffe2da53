//! Dense matrix product, the engine's workhorse.
//!
//! `C = A . B`, or `C += A . B` with `accumulate`, over views: [`Mat`] / [`MatMut`] (data, rows, cols and the row
//! stride `ld`, in elements; row-major) and the left operand [`Lhs`], a strided matrix or the rows of an implicit
//! im2col matrix ([`Im2col`]: a convolution without materialising it). Destination first:
//! `g.matmul(c, a, b, accumulate)`. In the engine `B` is always a weight stored `[in, out]` and `A` a block of
//! activations. A view checks its own bounds when it is made; [`check_product`] checks that the three agree.
//!
//! Determinism, the same bits on every CPU: every element is one chain of fused multiply-adds ([`fma`]: `a * b + c`
//! rounded once, IEEE 754 fusedMultiplyAdd) over `k` in ascending order, starting from zero, and only then added
//! to `C` when accumulating. That sequence of IEEE operations is the definition ([`gemm_ref`]); every
//! implementation computes exactly it, whatever its blocking or vector width: [`Portable`] here, and the std crate's
//! AVX2, AVX-512 and NEON kernels (their lanes are independent chains of the same FMAs), so every kernel set gives
//! the same bits as the reference (`suite::check` demands it).
//!
//! Scratch: none for [`Portable`].

use super::conv::ConvGeom;
use super::gatv2::{gatv2_aggregate, GatOperands};

/// `a * b + c` rounded once (IEEE 754 fusedMultiplyAdd): the one operation every matrix-product kernel chains.
/// `libm::fmaf` is correctly rounded on every target (the CPU's FMA instruction where it has one: aarch64 always,
/// x86_64 when detected at run time; an exact software fallback otherwise), so its result is the same everywhere.
#[inline(always)]
pub fn fma(a: f32, b: f32, c: f32) -> f32 {
    libm::fmaf(a, b, c)
}

/// Elements a view of `rows x cols` at stride `ld` spans.
const fn span(rows: usize, cols: usize, ld: usize) -> usize {
    if rows == 0 || cols == 0 {
        0
    } else {
        (rows - 1) * ld + cols
    }
}

#[track_caller]
fn check_view(what: &str, len: usize, rows: usize, cols: usize, ld: usize) {
    assert!(
        ld >= cols,
        "{what}: stride {ld} below the row length {cols}"
    );
    assert!(
        len >= span(rows, cols, ld),
        "{what} has {len} elements, needs {} ({rows} x {cols} at stride {ld})",
        span(rows, cols, ld)
    );
}

/// A row-major matrix: `rows x cols`, row `i` at `data[i * ld..][..cols]`. The fields are private so that a view
/// always satisfies the bounds [`Mat::new`] checked: the SIMD kernels read through raw pointers on its word.
#[derive(Clone, Copy, Debug)]
pub struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    ld: usize,
}

impl<'a> Mat<'a> {
    /// # Panics
    /// If `ld < cols` or `data` is shorter than the view.
    #[track_caller]
    pub fn new(data: &'a [f32], rows: usize, cols: usize, ld: usize) -> Mat<'a> {
        check_view("matrix", data.len(), rows, cols, ld);
        Mat {
            data,
            rows,
            cols,
            ld,
        }
    }

    /// A matrix whose rows follow each other (`ld == cols`).
    #[track_caller]
    pub fn dense(data: &'a [f32], rows: usize, cols: usize) -> Mat<'a> {
        Mat::new(data, rows, cols, cols)
    }

    pub fn data(&self) -> &'a [f32] {
        self.data
    }
    pub fn rows(&self) -> usize {
        self.rows
    }
    pub fn cols(&self) -> usize {
        self.cols
    }
    pub fn ld(&self) -> usize {
        self.ld
    }

    /// The first `rows` rows (at most all).
    pub fn first_rows(self, rows: usize) -> Mat<'a> {
        Mat {
            rows: rows.min(self.rows),
            ..self
        }
    }

    /// Rows `from..` (at most `rows`).
    pub fn rows_from(self, from: usize) -> Mat<'a> {
        let from = from.min(self.rows);
        Mat {
            data: &self.data[(from * self.ld).min(self.data.len())..],
            rows: self.rows - from,
            ..self
        }
    }
}

/// A mutable row-major matrix (the destination of a product); fields private as [`Mat`]'s.
#[derive(Debug)]
pub struct MatMut<'a> {
    data: &'a mut [f32],
    rows: usize,
    cols: usize,
    ld: usize,
}

impl<'a> MatMut<'a> {
    /// # Panics
    /// If `ld < cols` or `data` is shorter than the view.
    #[track_caller]
    pub fn new(data: &'a mut [f32], rows: usize, cols: usize, ld: usize) -> MatMut<'a> {
        check_view("destination", data.len(), rows, cols, ld);
        MatMut {
            data,
            rows,
            cols,
            ld,
        }
    }

    /// A destination whose rows follow each other (`ld == cols`).
    #[track_caller]
    pub fn dense(data: &'a mut [f32], rows: usize, cols: usize) -> MatMut<'a> {
        MatMut::new(data, rows, cols, cols)
    }

    pub fn rows(&self) -> usize {
        self.rows
    }
    pub fn cols(&self) -> usize {
        self.cols
    }
    pub fn ld(&self) -> usize {
        self.ld
    }

    /// The underlying slice (at least the view's span long).
    pub fn into_data(self) -> &'a mut [f32] {
        self.data
    }

    /// The first `at` rows and the rest (`at <= rows`).
    pub fn split_rows(self, at: usize) -> (MatMut<'a>, MatMut<'a>) {
        let at = at.min(self.rows);
        let (top, bottom) = self.data.split_at_mut((at * self.ld).min(self.data.len()));
        (
            MatMut {
                data: top,
                rows: at,
                cols: self.cols,
                ld: self.ld,
            },
            MatMut {
                data: bottom,
                rows: self.rows - at,
                cols: self.cols,
                ld: self.ld,
            },
        )
    }

    /// The same view, borrowed again.
    pub fn rb(&mut self) -> MatMut<'_> {
        MatMut {
            data: self.data,
            rows: self.rows,
            cols: self.cols,
            ld: self.ld,
        }
    }
}

/// Offset marking a zero (padding) tap of an [`Im2col`] operand.
pub const PAD: u32 = u32::MAX;

/// The rows of an implicit im2col matrix, for a batch of images: row `r` belongs to image `r / img_rows` and is
/// the concatenation over taps `t` of `input[(r / img_rows) * img_stride + offsets[(r % img_rows) * taps + t]..]
/// [..ch]`, or `ch` zeros where the offset is [`PAD`]. It has `taps * ch` columns. Fields private as [`Mat`]'s.
#[derive(Clone, Copy, Debug)]
pub struct Im2col<'a> {
    input: &'a [f32],
    offsets: &'a [u32],
    rows: usize,
    taps: usize,
    ch: usize,
    img_rows: usize,
    img_stride: usize,
}

impl<'a> Im2col<'a> {
    /// # Panics
    /// If `offsets` does not cover `img_rows` rows of `taps`, or an offset's `ch` floats fall outside `input` for
    /// the last image.
    #[track_caller]
    pub fn new(
        input: &'a [f32],
        offsets: &'a [u32],
        rows: usize,
        taps: usize,
        ch: usize,
        img_rows: usize,
        img_stride: usize,
    ) -> Im2col<'a> {
        if rows > 0 {
            let taps_len = img_rows.min(rows).checked_mul(taps);
            assert!(
                img_rows > 0 && taps_len.is_some_and(|t| offsets.len() >= t),
                "im2col: {} offsets for {img_rows} rows of {taps} taps",
                offsets.len()
            );
            assert!(
                taps.checked_mul(ch).is_some(),
                "im2col: {taps} taps of {ch} channels"
            );
            let last_base = (rows.div_ceil(img_rows) - 1)
                .checked_mul(img_stride)
                .expect("im2col: the last image's offset overflows");
            for &o in &offsets[..img_rows.min(rows) * taps] {
                let end = last_base
                    .checked_add(o as usize)
                    .and_then(|e| e.checked_add(ch));
                assert!(
                    o == PAD || end.is_some_and(|e| e <= input.len()),
                    "im2col: offset {o} beyond the input"
                );
            }
        }
        Im2col {
            input,
            offsets,
            rows,
            taps,
            ch,
            img_rows,
            img_stride,
        }
    }

    /// Columns of the implicit matrix.
    pub fn cols(&self) -> usize {
        self.taps * self.ch
    }
    pub fn input(&self) -> &'a [f32] {
        self.input
    }
    pub fn offsets(&self) -> &'a [u32] {
        self.offsets
    }
    pub fn rows(&self) -> usize {
        self.rows
    }
    pub fn taps(&self) -> usize {
        self.taps
    }
    pub fn ch(&self) -> usize {
        self.ch
    }
    pub fn img_rows(&self) -> usize {
        self.img_rows
    }
    pub fn img_stride(&self) -> usize {
        self.img_stride
    }

    /// The first `rows` rows (at most all): fewer images, so every bound [`Im2col::new`] checked still holds.
    pub fn first_rows(self, rows: usize) -> Im2col<'a> {
        Im2col {
            rows: rows.min(self.rows),
            ..self
        }
    }

    /// The images `from..` (`from` a multiple of `img_rows`, at most `rows`).
    ///
    /// # Panics
    /// If `from` is not a multiple of `img_rows`.
    #[track_caller]
    pub fn images_from(self, from: usize) -> Im2col<'a> {
        let from = from.min(self.rows);
        assert!(
            self.img_rows == 0 || from % self.img_rows == 0,
            "im2col: {from} rows is not a whole number of {}-row images",
            self.img_rows
        );
        let skip = from.checked_div(self.img_rows).unwrap_or(0) * self.img_stride;
        Im2col {
            input: &self.input[skip.min(self.input.len())..],
            rows: self.rows - from,
            ..self
        }
    }
}

/// The left operand of a product: a strided matrix, or the rows of an implicit im2col matrix.
#[derive(Clone, Copy, Debug)]
pub enum Lhs<'a> {
    Strided(Mat<'a>),
    Im2col(Im2col<'a>),
}

impl Lhs<'_> {
    pub fn rows(&self) -> usize {
        match self {
            Lhs::Strided(a) => a.rows,
            Lhs::Im2col(a) => a.rows,
        }
    }

    /// The inner dimension `k`.
    pub fn cols(&self) -> usize {
        match self {
            Lhs::Strided(a) => a.cols,
            Lhs::Im2col(a) => a.cols(),
        }
    }
}

impl<'a> From<Mat<'a>> for Lhs<'a> {
    fn from(a: Mat<'a>) -> Lhs<'a> {
        Lhs::Strided(a)
    }
}

impl<'a> From<Im2col<'a>> for Lhs<'a> {
    fn from(a: Im2col<'a>) -> Lhs<'a> {
        Lhs::Im2col(a)
    }
}

/// Checks that the operands of `c = a . b` agree (each view checked its own bounds when made). `accumulate` is for
/// strided operands only: an im2col product overwrites `c` (the convolutions never accumulate).
///
/// # Panics
/// On disagreeing shapes, or `accumulate` with an im2col operand.
#[track_caller]
pub fn check_product(c: &MatMut<'_>, a: &Lhs<'_>, b: &Mat<'_>, accumulate: bool) {
    assert!(
        a.rows() == c.rows && a.cols() == b.rows && b.cols == c.cols,
        "matmul: {} x {} times {} x {} into {} x {}",
        a.rows(),
        a.cols(),
        b.rows,
        b.cols,
        c.rows,
        c.cols
    );
    assert!(
        !(accumulate && matches!(a, Lhs::Im2col(_))),
        "matmul: an im2col product cannot accumulate"
    );
}

/// A matrix-product implementation chosen once at init (with the GATv2 aggregation, the other kernel a
/// multi-threaded implementation splits).
pub trait Gemm {
    /// `c = a . b`, or `c += a . b` with `accumulate` (module docs).
    ///
    /// # Panics
    /// As [`check_product`].
    fn matmul(&mut self, c: MatMut<'_>, a: Lhs<'_>, b: Mat<'_>, accumulate: bool);

    /// Whether an [`Im2col`] operand is faster than materialising the im2col matrix and multiplying that.
    fn prefers_indirect(&self) -> bool {
        false
    }

    /// GATv2's scores, per-destination softmax and weighted sum ([`gatv2_aggregate`]) into `out` (`n_dst x h`).
    /// The default runs it on this thread; the runtime's two-thread wrapper splits large ones over destinations,
    /// which gives the same bits (each destination is computed alone). `scratch`: [`super::gatv2::gatv2_scratch`]
    /// floats for the largest in-degree.
    fn gat_aggregate(&mut self, out: &mut [f32], ops: &GatOperands<'_>, scratch: &mut [f32]) {
        gatv2_aggregate(out, 0, ops, scratch)
    }

    /// The map encoder's first layer from one bit-packed patch ([`super::conv::bit_conv`]). Additions only, so
    /// a kernel may run the same code compiled for wider vectors and give the same bits.
    fn bit_conv(
        &mut self,
        out: &mut [f32],
        bits: &[u8],
        geom: &super::conv::ConvGeom,
        tables: &[f32],
    ) {
        super::conv::bit_conv(out, bits, geom, tables)
    }
}

/// Reference of an [`Im2col`] product: sums over `p = t * ch + c` in ascending order, like [`gemm_ref`] on the
/// materialised rows.
#[track_caller]
pub fn gemm_indirect_ref(c: MatMut<'_>, a: Im2col<'_>, b: Mat<'_>) {
    check_product(&c, &Lhs::Im2col(a), &b, false);
    let (taps, ch) = (a.taps, a.ch);
    for i in 0..c.rows {
        let base = (i / a.img_rows) * a.img_stride;
        for j in 0..c.cols {
            let mut acc = 0.0f32;
            for t in 0..taps {
                let o = a.offsets[(i % a.img_rows) * taps + t];
                for ci in 0..ch {
                    let x = if o == PAD {
                        0.0
                    } else {
                        a.input[base + o as usize + ci]
                    };
                    acc = fma(x, b.data[(t * ch + ci) * b.ld + j], acc);
                }
            }
            c.data[i * c.ld + j] = acc;
        }
    }
}

/// The plain triple loop: the reference every implementation is tested against.
#[track_caller]
pub fn gemm_ref(c: MatMut<'_>, a: Mat<'_>, b: Mat<'_>, accumulate: bool) {
    check_product(&c, &Lhs::Strided(a), &b, accumulate);
    for i in 0..c.rows {
        for j in 0..c.cols {
            let mut acc = 0.0f32;
            for p in 0..a.cols {
                acc = fma(a.data[i * a.ld + p], b.data[p * b.ld + j], acc);
            }
            let dst = &mut c.data[i * c.ld + j];
            *dst = if accumulate { *dst + acc } else { acc };
        }
    }
}

/// [`gemm_ref`] or [`gemm_indirect_ref`], by operand.
#[track_caller]
pub fn matmul_ref(c: MatMut<'_>, a: Lhs<'_>, b: Mat<'_>, accumulate: bool) {
    match a {
        Lhs::Strided(a) => gemm_ref(c, a, b, accumulate),
        Lhs::Im2col(a) => {
            check_product(&c, &Lhs::Im2col(a), &b, accumulate);
            gemm_indirect_ref(c, a, b)
        }
    }
}

/// Portable blocked implementation (no `unsafe`, no target features): 4 x 16 register tiles of [`fma`] chains.
/// The ECU path, and the fallback everywhere. Im2col operands run [`gemm_indirect_ref`]. The FMA is a call the
/// compiler does not vectorise: correct and the same bits everywhere, but slower than a separate multiply and add
/// were (docs/performance.md, "The same bits on every CPU").
#[derive(Clone, Copy, Debug, Default)]
pub struct Portable;

const MR: usize = 4;
const NR: usize = 16;

impl Portable {
    /// The blocked strided product.
    #[track_caller]
    pub fn strided(c: MatMut<'_>, a: Mat<'_>, b: Mat<'_>, accumulate: bool) {
        check_product(&c, &Lhs::Strided(a), &b, accumulate);
        let (m, n, k) = (c.rows, c.cols, a.cols);
        let (a, lda, b, ldb, ldc) = (a.data, a.ld, b.data, b.ld, c.ld);
        let c = c.data;
        let mut i = 0;
        while i < m {
            let mr = MR.min(m - i);
            let mut j = 0;
            while j < n {
                let nr = NR.min(n - j);
                let mut acc = [[0.0f32; NR]; MR];
                if mr == MR && nr == NR {
                    for p in 0..k {
                        let brow: &[f32; NR] = b[p * ldb + j..p * ldb + j + NR]
                            .try_into()
                            .expect("NR elements");
                        for (r, acc_r) in acc.iter_mut().enumerate() {
                            let av = a[(i + r) * lda + p];
                            for (x, &bv) in acc_r.iter_mut().zip(brow) {
                                *x = fma(av, bv, *x);
                            }
                        }
                    }
                } else {
                    for p in 0..k {
                        let brow = &b[p * ldb + j..p * ldb + j + nr];
                        for (r, acc_r) in acc.iter_mut().enumerate().take(mr) {
                            let av = a[(i + r) * lda + p];
                            for (x, &bv) in acc_r.iter_mut().zip(brow) {
                                *x = fma(av, bv, *x);
                            }
                        }
                    }
                }
                for (r, acc_r) in acc.iter().enumerate().take(mr) {
                    let row = &mut c[(i + r) * ldc + j..(i + r) * ldc + j + nr];
                    if accumulate {
                        for (dst, &v) in row.iter_mut().zip(acc_r) {
                            *dst += v;
                        }
                    } else {
                        row.copy_from_slice(&acc_r[..nr]);
                    }
                }
                j += NR;
            }
            i += MR;
        }
    }
}

impl Gemm for Portable {
    #[track_caller]
    fn matmul(&mut self, c: MatMut<'_>, a: Lhs<'_>, b: Mat<'_>, accumulate: bool) {
        match a {
            Lhs::Strided(a) => Portable::strided(c, a, b, accumulate),
            Lhs::Im2col(_) => matmul_ref(c, a, b, accumulate),
        }
    }
}

/// The reference as a [`Gemm`] (for tests and as a last-resort fallback).
#[derive(Clone, Copy, Debug, Default)]
pub struct Reference;

impl Gemm for Reference {
    #[track_caller]
    fn matmul(&mut self, c: MatMut<'_>, a: Lhs<'_>, b: Mat<'_>, accumulate: bool) {
        matmul_ref(c, a, b, accumulate)
    }
}

/// A [`Gemm`] that counts the multiply-adds of the matrix products it passes on (`m * k * n` each, whatever
/// kernel runs them, split or not): the work of a pass, for comparing its time with the FMA peak. GATv2
/// aggregations and the first encoder layer's bit-packed additions ([`Gemm::bit_conv`]) are passed on
/// uncounted: they are not matrix products.
pub struct CountMacs<'a, G: Gemm> {
    pub inner: &'a mut G,
    pub macs: u64,
}

impl<'a, G: Gemm> CountMacs<'a, G> {
    pub fn new(inner: &'a mut G) -> Self {
        CountMacs { inner, macs: 0 }
    }
}

impl<G: Gemm> Gemm for CountMacs<'_, G> {
    #[inline]
    #[track_caller]
    fn matmul(&mut self, c: MatMut<'_>, a: Lhs<'_>, b: Mat<'_>, accumulate: bool) {
        self.macs += c.rows() as u64 * a.cols() as u64 * c.cols() as u64;
        self.inner.matmul(c, a, b, accumulate)
    }

    fn prefers_indirect(&self) -> bool {
        self.inner.prefers_indirect()
    }

    fn gat_aggregate(&mut self, out: &mut [f32], ops: &GatOperands<'_>, scratch: &mut [f32]) {
        self.inner.gat_aggregate(out, ops, scratch)
    }

    fn bit_conv(&mut self, out: &mut [f32], bits: &[u8], geom: &ConvGeom, tables: &[f32]) {
        self.inner.bit_conv(out, bits, geom, tables)
    }
}

/// Test suite shared by every [`Gemm`] implementation (the std crate runs it on its SIMD kernels too).
pub mod suite {
    use super::{gemm_ref, Gemm, Im2col, Mat, MatMut, PAD};

    /// A fixed xorshift sequence of floats in [-1, 1) from `seed`, for the suite's operands (and callers' own
    /// kernel tests): the same inputs on every run and target.
    pub fn uniform(mut seed: u64) -> impl FnMut() -> f32 {
        move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            ((seed >> 40) as f32 / (1u64 << 23) as f32) - 1.0
        }
    }

    /// Runs `g` against [`gemm_ref`] over odd sizes, strides and both modes, and demands the same bits: the
    /// module's determinism rule (one FMA chain per element) holds for every implementation.
    pub fn check<G: Gemm>(g: &mut G, buf: &mut [f32]) {
        // Under Miri (hundreds of times slower) the sizes that still reach every tile body and tail.
        const SIZES: &[usize] = if cfg!(miri) {
            &[0, 1, 7, 17]
        } else {
            &[0, 1, 7, 17, 33, 129, 16, 48]
        };
        const NS: &[usize] = if cfg!(miri) {
            &[1, 7, 16, 17, 33]
        } else {
            // 12 and 29: packed panels of 9-15 columns (a full and a partial vector on AVX2).
            &[1, 7, 12, 16, 17, 24, 29, 32, 33, 128, 129]
        };
        const KS: &[usize] = if cfg!(miri) {
            &[0, 1, 3, 7]
        } else {
            &[0, 1, 3, 7, 128, 129]
        };
        let mut next = uniform(0x1234_5678);
        for &m in SIZES {
            for &n in NS {
                for &k in KS {
                    for &accumulate in &[false, true] {
                        let (lda, ldb, ldc) = (k + 3, n + 5, n + 1);
                        let (la, lb, lc) = (m * lda, k.max(1) * ldb, m * ldc);
                        assert!(la + lb + 2 * lc <= buf.len(), "suite buffer too small");
                        let (a, rest) = buf.split_at_mut(la);
                        let (b, rest) = rest.split_at_mut(lb);
                        let (c1, rest) = rest.split_at_mut(lc);
                        let c2 = &mut rest[..lc];
                        a.iter_mut().for_each(|x| *x = next());
                        b.iter_mut().for_each(|x| *x = next());
                        c1.iter_mut().for_each(|x| *x = next());
                        c2.copy_from_slice(c1);
                        g.matmul(
                            MatMut::new(c1, m, n, ldc),
                            Mat::new(a, m, k, lda).into(),
                            Mat::new(b, k, n, ldb),
                            accumulate,
                        );
                        gemm_ref(
                            MatMut::new(c2, m, n, ldc),
                            Mat::new(a, m, k, lda),
                            Mat::new(b, k, n, ldb),
                            accumulate,
                        );
                        for i in 0..m {
                            for j in 0..ldc {
                                let (x, y) = (c1[i * ldc + j], c2[i * ldc + j]);
                                if j >= n {
                                    assert_eq!(
                                        x.to_bits(),
                                        y.to_bits(),
                                        "gemm wrote outside the row (m {m} n {n} k {k})"
                                    );
                                    continue;
                                }
                                assert_eq!(
                                    x.to_bits(),
                                    y.to_bits(),
                                    "m {m} n {n} k {k} acc {accumulate} at ({i}, {j}): {x} vs {y}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// Runs `g.matmul` on im2col operands against materialised rows through [`gemm_ref`], over odd shapes and padding.
    pub fn check_indirect<G: Gemm>(g: &mut G) {
        let mut seed = 0x5151_7777u64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        let mut input = [0.0f32; 700];
        let mut offsets = [0u32; 130 * 16];
        let mut rows = [0.0f32; 130 * 160];
        let mut b = [0.0f32; 160 * 40];
        let mut c1 = [0.0f32; 130 * 40];
        let mut c2 = [0.0f32; 130 * 40];
        for v in input.iter_mut().chain(b.iter_mut()) {
            *v = ((next() >> 40) as f32 / (1u64 << 23) as f32) - 1.0;
        }
        for &(m, n, taps, ch) in &[
            (0usize, 5usize, 4usize, 3usize),
            (1, 1, 1, 1),
            (7, 33, 16, 10),
            (17, 32, 9, 7),
            (129, 40, 4, 40),
            (13, 16, 16, 10),
        ] {
            if cfg!(miri) && m > 17 {
                continue;
            }
            for r in 0..m * taps {
                offsets[r] = if next() % 5 == 0 {
                    PAD
                } else {
                    (next() % (600 - ch as u64)) as u32
                };
            }
            let k = taps * ch;
            for i in 0..m {
                for t in 0..taps {
                    let o = offsets[i * taps + t];
                    for ci in 0..ch {
                        rows[i * k + t * ch + ci] = if o == PAD {
                            0.0
                        } else {
                            input[o as usize + ci]
                        };
                    }
                }
            }
            // As one image, and as images of `m / 2` rows stacked 10 floats apart.
            g.matmul(
                MatMut::new(&mut c1, m, n, 40),
                Im2col::new(&input, &offsets, m, taps, ch, m.max(1), 0).into(),
                Mat::new(&b, taps * ch, n, 40),
                false,
            );
            gemm_ref(
                MatMut::new(&mut c2, m, n, 40),
                Mat::new(&rows, m, k, k.max(1)),
                Mat::new(&b, k, n, 40),
                false,
            );
            for i in 0..m {
                for j in 0..n {
                    let (x, y) = (c1[i * 40 + j], c2[i * 40 + j]);
                    assert_eq!(
                        x.to_bits(),
                        y.to_bits(),
                        "indirect m {m} n {n} taps {taps} ch {ch} at ({i}, {j}): {x} vs {y}"
                    );
                }
            }
            if m >= 2 {
                let half = m / 2;
                for r in 0..m {
                    let (img, row) = (r / half, r % half);
                    for t in 0..taps {
                        let o = offsets[row * taps + t];
                        for ci in 0..ch {
                            rows[r * k + t * ch + ci] =
                                if o == PAD || img * 10 + o as usize + ci >= 700 {
                                    0.0
                                } else {
                                    input[img * 10 + o as usize + ci]
                                };
                        }
                    }
                }
                let fits = (0..half * taps).all(|q| {
                    offsets[q] == PAD
                        || (m.div_ceil(half) - 1) * 10 + offsets[q] as usize + ch <= 700
                });
                if fits {
                    g.matmul(
                        MatMut::new(&mut c1, m, n, 40),
                        Im2col::new(&input, &offsets, m, taps, ch, half, 10).into(),
                        Mat::new(&b, taps * ch, n, 40),
                        false,
                    );
                    gemm_ref(
                        MatMut::new(&mut c2, m, n, 40),
                        Mat::new(&rows, m, k, k.max(1)),
                        Mat::new(&b, k, n, 40),
                        false,
                    );
                    for i in 0..m {
                        for j in 0..n {
                            let (x, y) = (c1[i * 40 + j], c2[i * 40 + j]);
                            assert_eq!(
                                x.to_bits(),
                                y.to_bits(),
                                "batched indirect m {m} n {n} at ({i}, {j}): {x} vs {y}"
                            );
                        }
                    }
                }
            }
        }
    }

    /// A row's result must not depend on the rows computed with it: every output element is one reduction in a
    /// fixed order whatever `m` (the engine's frame-to-frame reuse and its patch batches rely on it). Compares,
    /// bit for bit, a product of `m` rows with the same rows computed alone and in windows, for every `m` up to 30
    /// (past every small-row threshold and tile height), both modes, dense and indirect.
    pub fn check_row_independence<G: Gemm>(g: &mut G, buf: &mut [f32]) {
        let mut next = uniform(0x0bad_cafe);
        let ms: &[usize] = if cfg!(miri) {
            &[1, 5, 13]
        } else {
            &[1, 2, 3, 4, 5, 6, 7, 8, 11, 12, 13, 16, 23, 24, 25, 30]
        };
        let (max_m, max_k, max_n) = (30, 300, 130);
        let (a, rest) = buf.split_at_mut(max_m * max_k);
        let (b, rest) = rest.split_at_mut(max_k * max_n);
        let (c_all, rest) = rest.split_at_mut(max_m * max_n);
        let c_part = &mut rest[..max_m * max_n];
        a.iter_mut().chain(b.iter_mut()).for_each(|x| *x = next());
        for &(n, k) in &[(7usize, 5usize), (33, 300), (128, 256), (130, 64)] {
            if cfg!(miri) && k > 64 {
                continue;
            }
            for &m in ms {
                for &accumulate in &[false, true] {
                    c_all[..m * n].iter_mut().for_each(|x| *x = next());
                    c_part[..m * n].copy_from_slice(&c_all[..m * n]);
                    g.matmul(
                        MatMut::dense(c_all, m, n),
                        Mat::dense(a, m, k).into(),
                        Mat::dense(b, k, n),
                        accumulate,
                    );
                    for w in [1usize, 4, 7] {
                        let mut i = 0;
                        while i < m {
                            let h = w.min(m - i);
                            g.matmul(
                                MatMut::dense(&mut c_part[i * n..], h, n),
                                Mat::dense(&a[i * k..], h, k).into(),
                                Mat::dense(b, k, n),
                                accumulate,
                            );
                            i += h;
                        }
                        for (q, (x, y)) in c_all[..m * n].iter().zip(&c_part[..m * n]).enumerate() {
                            assert_eq!(
                                x.to_bits(),
                                y.to_bits(),
                                "row {} of {m} (n {n} k {k} acc {accumulate}) differs when computed {w} rows at a time",
                                q / n
                            );
                        }
                        // Accumulating, the windows have already added into c_part: one window size only.
                        if accumulate {
                            break;
                        }
                    }
                }
            }
        }
        // Indirect: a batch of images against each image alone (the map encoder's batches of patches).
        let (taps, ch, img_rows, n) = (16usize, 10usize, 5usize, 33usize);
        let img_len = 60usize;
        let mut offsets = [0u32; 5 * 16];
        for (q, o) in offsets.iter_mut().enumerate() {
            *o = if q % 7 == 3 {
                PAD
            } else {
                ((q * 13) % (img_len - ch)) as u32
            };
        }
        let (input, rest) = buf.split_at_mut(8 * img_len);
        let (b, rest) = rest.split_at_mut(taps * ch * n);
        let (c_all, rest) = rest.split_at_mut(8 * img_rows * n);
        let c_one = &mut rest[..img_rows * n];
        input
            .iter_mut()
            .chain(b.iter_mut())
            .for_each(|x| *x = next());
        for nb in 1..=8usize {
            let m = nb * img_rows;
            g.matmul(
                MatMut::dense(c_all, m, n),
                Im2col::new(input, &offsets, m, taps, ch, img_rows, img_len).into(),
                Mat::dense(b, taps * ch, n),
                false,
            );
            for p in 0..nb {
                let img = &input[p * img_len..(p + 1) * img_len];
                g.matmul(
                    MatMut::dense(c_one, img_rows, n),
                    Im2col::new(img, &offsets, img_rows, taps, ch, img_rows, 0).into(),
                    Mat::dense(b, taps * ch, n),
                    false,
                );
                for (q, (x, y)) in c_all[p * img_rows * n..(p + 1) * img_rows * n]
                    .iter()
                    .zip(c_one.iter())
                    .enumerate()
                {
                    assert_eq!(
                        x.to_bits(),
                        y.to_bits(),
                        "indirect: image {p} of a batch of {nb}, row {}, differs from the image alone",
                        q / n
                    );
                }
            }
        }
    }

    /// Elements of scratch [`check`] needs.
    pub const BUFFER: usize = 129 * 132 + 129 * 134 + 2 * 129 * 130;
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::vec;

    #[test]
    fn portable_is_bit_identical_to_the_reference() {
        let mut buf = vec![0.0f32; suite::BUFFER];
        suite::check(&mut Portable, &mut buf);
        suite::check_indirect(&mut Portable);
    }

    #[test]
    fn count_macs_counts_m_k_n_and_passes_the_bits_through() {
        // Passing through: the suite's products give the reference's bits.
        let mut buf = vec![0.0f32; suite::BUFFER];
        let mut inner = Portable;
        suite::check(&mut CountMacs::new(&mut inner), &mut buf);
        // Counting: a 3 x 5 by 5 x 4 product, then an im2col one of 2 images x 2 rows, 3 taps of 2 channels
        // (k = 6) into 4 columns.
        let a: std::vec::Vec<f32> = (0..15).map(|i| i as f32).collect();
        let b: std::vec::Vec<f32> = (0..24).map(|i| i as f32 * 0.5).collect();
        let mut c = vec![0.0f32; 16];
        let mut g = CountMacs::new(&mut inner);
        g.matmul(
            MatMut::dense(&mut c[..12], 3, 4),
            Mat::dense(&a, 3, 5).into(),
            Mat::dense(&b[..20], 5, 4),
            false,
        );
        assert_eq!(g.macs, 3 * 5 * 4);
        let offsets = [0u32, 2, PAD, 4, 6, 8];
        let cols = Im2col::new(&a, &offsets, 4, 3, 2, 2, 4);
        g.matmul(
            MatMut::dense(&mut c, 4, 4),
            cols.into(),
            Mat::dense(&b, 6, 4),
            false,
        );
        assert_eq!(g.macs, 60 + 4 * 6 * 4);
    }

    #[test]
    #[should_panic(expected = "destination has 3 elements")]
    fn short_output_is_a_contract_violation() {
        let a = [1.0f32; 4];
        let mut c = [0.0f32; 3];
        Portable.matmul(
            MatMut::dense(&mut c, 2, 2),
            Mat::dense(&a, 2, 2).into(),
            Mat::dense(&a, 2, 2),
            false,
        );
    }
}
