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

/// A matrix-product implementation chosen once at init.
pub trait Gemm {
    /// See the module docs.
    ///
    /// # Panics
    /// If a slice is too short for its shape and stride, or a stride is smaller than the row length.
    #[allow(clippy::too_many_arguments)]
    fn gemm(&mut self, m: usize, n: usize, k: usize, a: &[f32], lda: usize, b: &[f32], ldb: usize, c: &mut [f32], ldc: usize, accumulate: bool);
}

/// Checks the shape contract shared by every implementation.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn check_shapes(m: usize, n: usize, k: usize, a: &[f32], lda: usize, b: &[f32], ldb: usize, c: &[f32], ldc: usize) {
    let need = |rows: usize, cols: usize, ld: usize| if rows == 0 || cols == 0 { 0 } else { (rows - 1) * ld + cols };
    assert!(lda >= k && ldb >= n && ldc >= n, "gemm: strides ({lda}, {ldb}, {ldc}) below row lengths ({k}, {n}, {n})");
    assert!(a.len() >= need(m, k, lda), "gemm: A has {} elements, needs {}", a.len(), need(m, k, lda));
    assert!(b.len() >= need(k, n, ldb), "gemm: B has {} elements, needs {}", b.len(), need(k, n, ldb));
    assert!(c.len() >= need(m, n, ldc), "gemm: C has {} elements, needs {}", c.len(), need(m, n, ldc));
}

/// The plain triple loop: the reference every implementation is tested against.
#[track_caller]
#[allow(clippy::too_many_arguments)]
pub fn gemm_ref(m: usize, n: usize, k: usize, a: &[f32], lda: usize, b: &[f32], ldb: usize, c: &mut [f32], ldc: usize, accumulate: bool) {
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
    fn gemm(&mut self, m: usize, n: usize, k: usize, a: &[f32], lda: usize, b: &[f32], ldb: usize, c: &mut [f32], ldc: usize, accumulate: bool) {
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
                        let brow: &[f32; NR] = b[p * ldb + j..p * ldb + j + NR].try_into().expect("NR elements");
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
    fn gemm(&mut self, m: usize, n: usize, k: usize, a: &[f32], lda: usize, b: &[f32], ldb: usize, c: &mut [f32], ldc: usize, accumulate: bool) {
        gemm_ref(m, n, k, a, lda, b, ldb, c, ldc, accumulate);
    }
}

/// Test suite shared by every [`Gemm`] implementation (the std crate runs it on its SIMD kernels too).
pub mod suite {
    use super::{gemm_ref, Gemm};

    /// Runs `g` against [`gemm_ref`] over odd sizes, strides and both modes; returns the largest relative error.
    /// `exact` demands bit-identical results.
    pub fn check<G: Gemm>(g: &mut G, exact: bool, buf: &mut [f32]) -> f32 {
        const SIZES: [usize; 8] = [0, 1, 7, 17, 33, 129, 16, 48];
        let mut worst = 0.0f32;
        let mut seed = 0x1234_5678u64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            ((seed >> 40) as f32 / (1u64 << 23) as f32) - 1.0
        };
        for &m in &SIZES {
            for &n in &[1usize, 7, 16, 17, 24, 32, 33, 128, 129] {
                for &k in &[0usize, 1, 3, 7, 128, 129] {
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
                                    assert_eq!(x.to_bits(), y.to_bits(), "gemm wrote outside the row (m {m} n {n} k {k})");
                                    continue;
                                }
                                if exact {
                                    assert_eq!(x.to_bits(), y.to_bits(), "m {m} n {n} k {k} acc {accumulate} at ({i}, {j})");
                                } else {
                                    let err = (x - y).abs() / (1.0 + y.abs());
                                    worst = worst.max(err);
                                    // Both sum k products of magnitude <= 1: a few ulps of sqrt(k) is generous.
                                    assert!(err <= 1e-5 * libm::sqrtf(1.0 + k as f32), "m {m} n {n} k {k}: {x} vs {y}");
                                }
                            }
                        }
                    }
                }
            }
        }
        worst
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
    }

    #[test]
    #[should_panic(expected = "gemm: C has")]
    fn short_output_is_a_contract_violation() {
        let a = [1.0f32; 4];
        let mut c = [0.0f32; 3];
        Portable.gemm(2, 2, 2, &a, 2, &a, 2, &mut c, 2, false);
    }
}
