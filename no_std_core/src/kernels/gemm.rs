//! Dense matrix product, the engine's workhorse.
//!
//! `C[m x n] = A[m x k] . B[k x n]`, or `C += A . B` with `accumulate`. Row-major with row strides `lda`, `ldb`,
//! `ldc` (in elements). In the engine `B` is always a weight stored `[in, out]` and `A` a block of activations.
//!
//! Determinism: every element is accumulated over `k` in ascending order, starting from zero, and only then added
//! to `C` when accumulating. The blocking never changes that order, so [`Portable`] is bit-identical to
//! [`gemm_ref`]; faster implementations (the std crate's SIMD kernels) fix their own order per shape and CPU, chosen
//! once at init, so repeated runs stay bit-identical.
//!
//! Scratch: none for [`Portable`].

use super::gatv2::{gatv2_aggregate, GatOperands};

/// A matrix-product implementation chosen once at init (with the GATv2 aggregation, the other kernel a
/// multi-threaded implementation splits).
pub trait Gemm {
    /// See the module docs.
    ///
    /// # Panics
    /// If a slice is too short for its shape and stride, or a stride is smaller than the row length.
    #[allow(clippy::too_many_arguments)]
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
    );

    /// Whether [`Gemm::gemm_indirect`] is faster than materialising im2col and calling [`Gemm::gemm`].
    fn prefers_indirect(&self) -> bool {
        false
    }

    /// `C = A . B` where `A` is given indirectly (a convolution without materialising im2col), for a batch of
    /// images: row `r` belongs to image `r / img_rows` and is the concatenation over taps `t` of
    /// `input[(r / img_rows) * img_stride + offsets[(r % img_rows) * taps + t]..][..ch]`, or `ch` zeros where the
    /// offset is [`PAD`]. `k = taps * ch`; `B` is `[k x n]` (stride `ldb`). The default runs
    /// [`gemm_indirect_ref`]; implementations override it with a fast path that must give the same results as
    /// materialising the rows and calling [`Gemm::gemm`].
    ///
    /// # Panics
    /// On inconsistent shapes or an offset whose `ch` floats fall outside `input`.
    #[allow(clippy::too_many_arguments)]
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
        gemm_indirect_ref(
            m, n, taps, ch, input, offsets, img_rows, img_stride, b, ldb, c, ldc,
        );
    }

    /// GATv2's scores, per-destination softmax and weighted sum ([`gatv2_aggregate`]) into `out` (`n_dst x h`).
    /// The default runs it on this thread; the runtime's two-thread wrapper splits large ones over destinations,
    /// which gives the same bits (each destination is computed alone). `scratch`: [`super::gatv2::gatv2_scratch`]
    /// floats for the largest in-degree.
    fn gat_aggregate(&mut self, out: &mut [f32], ops: &GatOperands<'_>, scratch: &mut [f32]) {
        gatv2_aggregate(out, 0, ops, scratch)
    }
}

/// Offset marking a zero (padding) tap in [`Gemm::gemm_indirect`].
pub const PAD: u32 = u32::MAX;

/// Checks the indirect product's contract.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn check_indirect(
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
    c: &[f32],
    ldc: usize,
) {
    let k = taps * ch;
    if m == 0 {
        return;
    }
    assert!(
        img_rows > 0 && offsets.len() >= img_rows.min(m) * taps,
        "gemm_indirect: {} offsets for {img_rows} rows of {taps} taps",
        offsets.len()
    );
    let images = m.div_ceil(img_rows);
    assert!(ldb >= n && ldc >= n, "gemm_indirect: strides");
    assert!(
        k == 0 || n == 0 || b.len() >= (k - 1) * ldb + n,
        "gemm_indirect: B too short"
    );
    assert!(
        m == 0 || n == 0 || c.len() >= (m - 1) * ldc + n,
        "gemm_indirect: C too short"
    );
    let last_base = (images - 1) * img_stride;
    for &o in &offsets[..img_rows.min(m) * taps] {
        assert!(
            o == PAD || last_base + o as usize + ch <= input.len(),
            "gemm_indirect: offset {o} beyond the input"
        );
    }
}

/// Reference of [`Gemm::gemm_indirect`]: sums over `p = t * ch + c` in ascending order, like [`gemm_ref`] on the
/// materialised rows.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn gemm_indirect_ref(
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
    check_indirect(
        m, n, taps, ch, input, offsets, img_rows, img_stride, b, ldb, c, ldc,
    );
    for i in 0..m {
        let base = (i / img_rows) * img_stride;
        for j in 0..n {
            let mut acc = 0.0f32;
            for t in 0..taps {
                let o = offsets[(i % img_rows) * taps + t];
                for ci in 0..ch {
                    let a = if o == PAD {
                        0.0
                    } else {
                        input[base + o as usize + ci]
                    };
                    acc += a * b[(t * ch + ci) * ldb + j];
                }
            }
            c[i * ldc + j] = acc;
        }
    }
}

/// Checks the shape contract shared by every implementation.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn check_shapes(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
    c: &[f32],
    ldc: usize,
) {
    let need = |rows: usize, cols: usize, ld: usize| {
        if rows == 0 || cols == 0 {
            0
        } else {
            (rows - 1) * ld + cols
        }
    };
    assert!(
        lda >= k && ldb >= n && ldc >= n,
        "gemm: strides ({lda}, {ldb}, {ldc}) below row lengths ({k}, {n}, {n})"
    );
    assert!(
        a.len() >= need(m, k, lda),
        "gemm: A has {} elements, needs {}",
        a.len(),
        need(m, k, lda)
    );
    assert!(
        b.len() >= need(k, n, ldb),
        "gemm: B has {} elements, needs {}",
        b.len(),
        need(k, n, ldb)
    );
    assert!(
        c.len() >= need(m, n, ldc),
        "gemm: C has {} elements, needs {}",
        c.len(),
        need(m, n, ldc)
    );
}

/// The plain triple loop: the reference every implementation is tested against.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn gemm_ref(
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
    check_shapes(m, n, k, a, lda, b, ldb, c, ldc);
    for i in 0..m {
        for j in 0..n {
            let mut acc = 0.0f32;
            for p in 0..k {
                acc += a[i * lda + p] * b[p * ldb + j];
            }
            let dst = &mut c[i * ldc + j];
            *dst = if accumulate { *dst + acc } else { acc };
        }
    }
}

/// Portable blocked implementation (no `unsafe`, no target features): 4 x 16 register tiles that the compiler
/// vectorises for whatever the target offers. The ECU path, and the fallback everywhere.
#[derive(Clone, Copy, Debug, Default)]
pub struct Portable;

const MR: usize = 4;
const NR: usize = 16;

impl Gemm for Portable {
    #[track_caller]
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
        check_shapes(m, n, k, a, lda, b, ldb, c, ldc);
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
                                *x += av * bv;
                            }
                        }
                    }
                } else {
                    for p in 0..k {
                        let brow = &b[p * ldb + j..p * ldb + j + nr];
                        for (r, acc_r) in acc.iter_mut().enumerate().take(mr) {
                            let av = a[(i + r) * lda + p];
                            for (x, &bv) in acc_r.iter_mut().zip(brow) {
                                *x += av * bv;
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

/// The reference as a [`Gemm`] (for tests and as a last-resort fallback).
#[derive(Clone, Copy, Debug, Default)]
pub struct Reference;

impl Gemm for Reference {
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
        gemm_ref(m, n, k, a, lda, b, ldb, c, ldc, accumulate);
    }
}

/// Test suite shared by every [`Gemm`] implementation (the std crate runs it on its SIMD kernels too).
pub mod suite {
    use super::{gemm_ref, Gemm, PAD};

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

    /// Runs `g` against [`gemm_ref`] over odd sizes, strides and both modes; returns the largest relative error.
    /// `exact` demands bit-identical results.
    pub fn check<G: Gemm>(g: &mut G, exact: bool, buf: &mut [f32]) -> f32 {
        // Under Miri (hundreds of times slower) the sizes that still reach every tile body and tail.
        const SIZES: &[usize] = if cfg!(miri) {
            &[0, 1, 7, 17]
        } else {
            &[0, 1, 7, 17, 33, 129, 16, 48]
        };
        const NS: &[usize] = if cfg!(miri) {
            &[1, 7, 16, 17, 33]
        } else {
            &[1, 7, 16, 17, 24, 32, 33, 128, 129]
        };
        const KS: &[usize] = if cfg!(miri) {
            &[0, 1, 3, 7]
        } else {
            &[0, 1, 3, 7, 128, 129]
        };
        let mut worst = 0.0f32;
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
                        g.gemm(m, n, k, a, lda, b, ldb, c1, ldc, accumulate);
                        gemm_ref(m, n, k, a, lda, b, ldb, c2, ldc, accumulate);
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
                                if exact {
                                    assert_eq!(
                                        x.to_bits(),
                                        y.to_bits(),
                                        "m {m} n {n} k {k} acc {accumulate} at ({i}, {j})"
                                    );
                                } else {
                                    let err = (x - y).abs() / (1.0 + y.abs());
                                    worst = worst.max(err);
                                    // Both sum k products of magnitude <= 1: a few ulps of sqrt(k) is generous.
                                    assert!(
                                        err <= 1e-5 * libm::sqrtf(1.0 + k as f32),
                                        "m {m} n {n} k {k}: {x} vs {y}"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
        worst
    }

    /// Runs `g.gemm_indirect` against materialised rows through [`gemm_ref`], over odd shapes and padding.
    pub fn check_indirect<G: Gemm>(g: &mut G, exact: bool) {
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
            g.gemm_indirect(
                m,
                n,
                taps,
                ch,
                &input,
                &offsets,
                m.max(1),
                0,
                &b,
                40,
                &mut c1,
                40,
            );
            gemm_ref(m, n, k, &rows, k.max(1), &b, 40, &mut c2, 40, false);
            for i in 0..m {
                for j in 0..n {
                    let (x, y) = (c1[i * 40 + j], c2[i * 40 + j]);
                    if exact {
                        assert_eq!(
                            x.to_bits(),
                            y.to_bits(),
                            "indirect m {m} n {n} taps {taps} ch {ch} at ({i}, {j})"
                        );
                    } else {
                        assert!(
                            (x - y).abs() <= 1e-5 * (1.0 + y.abs()) * libm::sqrtf(1.0 + k as f32),
                            "indirect ({i}, {j}): {x} vs {y}"
                        );
                    }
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
                    g.gemm_indirect(
                        m, n, taps, ch, &input, &offsets, half, 10, &b, 40, &mut c1, 40,
                    );
                    gemm_ref(m, n, k, &rows, k.max(1), &b, 40, &mut c2, 40, false);
                    for i in 0..m {
                        for j in 0..n {
                            let (x, y) = (c1[i * 40 + j], c2[i * 40 + j]);
                            assert!(
                                (x - y).abs()
                                    <= 1e-5 * (1.0 + y.abs()) * libm::sqrtf(1.0 + k as f32),
                                "batched indirect ({i}, {j}): {x} vs {y}"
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
                    g.gemm(m, n, k, a, k, b, n, c_all, n, accumulate);
                    for w in [1usize, 4, 7] {
                        let mut i = 0;
                        while i < m {
                            let h = w.min(m - i);
                            g.gemm(
                                h,
                                n,
                                k,
                                &a[i * k..],
                                k,
                                b,
                                n,
                                &mut c_part[i * n..],
                                n,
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
            g.gemm_indirect(
                m, n, taps, ch, input, &offsets, img_rows, img_len, b, n, c_all, n,
            );
            for p in 0..nb {
                let img = &input[p * img_len..(p + 1) * img_len];
                g.gemm_indirect(
                    img_rows, n, taps, ch, img, &offsets, img_rows, 0, b, n, c_one, n,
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
        suite::check(&mut Portable, true, &mut buf);
        suite::check_indirect(&mut Portable, true);
    }

    #[test]
    #[should_panic(expected = "gemm: C has")]
    fn short_output_is_a_contract_violation() {
        let a = [1.0f32; 4];
        let mut c = [0.0f32; 3];
        Portable.gemm(2, 2, 2, &a, 2, &a, 2, &mut c, 2, false);
    }
}
