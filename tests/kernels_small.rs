//! Every CPU kernel this machine supports against the reference product on small odd shapes: dense and indirect
//! (im2col-free convolution) products, with and without accumulation, strided rows, every tile tail. Small enough
//! for Miri (tools/miri.sh runs it with AVX2 and FMA enabled, so the AVX2 tile bodies, their packing and their
//! raw-pointer loads and stores are interpreted); the full-size suite is `cpu::tests` in the library.

use trajgraph::cpu::{CpuGemm, GemmKind};
use trajgraph_core::kernels::gemm::{gemm_ref, Gemm, PAD};
use trajgraph_core::kernels::gemm::{Im2col, Mat, MatMut};

struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) - 0.5
    }
}

fn close(x: f32, y: f32, k: usize) -> bool {
    (x - y).abs() <= 1e-5 * (1.0 + y.abs()) * (1.0 + k as f32).sqrt()
}

#[test]
fn every_kernel_matches_the_reference_on_small_odd_shapes() {
    let mut r = Lcg(7);
    for kind in GemmKind::all_supported() {
        let mut g = CpuGemm::new(kind, 64);
        for &(m, n, k) in &[(1, 1, 1), (3, 17, 5), (9, 33, 7), (17, 16, 3), (2, 8, 0)] {
            for accumulate in [false, true] {
                let (lda, ldb, ldc) = (k + 2, n + 3, n + 1);
                let a: Vec<f32> = (0..m * lda).map(|_| r.next()).collect();
                let b: Vec<f32> = (0..k.max(1) * ldb).map(|_| r.next()).collect();
                let c0: Vec<f32> = (0..m * ldc).map(|_| r.next()).collect();
                let (mut c1, mut c2) = (c0.clone(), c0.clone());
                g.matmul(
                    MatMut::new(&mut c1, m, n, ldc),
                    Mat::new(&a, m, k, lda).into(),
                    Mat::new(&b, k, n, ldb),
                    accumulate,
                );
                gemm_ref(
                    MatMut::new(&mut c2, m, n, ldc),
                    Mat::new(&a, m, k, lda),
                    Mat::new(&b, k, n, ldb),
                    accumulate,
                );
                for i in 0..m {
                    for j in 0..ldc {
                        let (x, y) = (c1[i * ldc + j], c2[i * ldc + j]);
                        if j >= n {
                            assert_eq!(
                                x.to_bits(),
                                y.to_bits(),
                                "{} wrote past the row",
                                kind.name()
                            );
                        } else {
                            assert!(
                                close(x, y, k),
                                "{} m {m} n {n} k {k}: {x} vs {y}",
                                kind.name()
                            );
                        }
                    }
                }
            }
        }
        // Indirect: 5 rows of 3 taps over 4 channels, some taps padding, against materialised rows.
        let (m, n, taps, ch) = (5usize, 19usize, 3usize, 4usize);
        let input: Vec<f32> = (0..40).map(|_| r.next()).collect();
        let offsets: Vec<u32> = (0..m * taps)
            .map(|i| if i % 4 == 3 { PAD } else { (i * 5 % 36) as u32 })
            .collect();
        let k = taps * ch;
        let b: Vec<f32> = (0..k * n).map(|_| r.next()).collect();
        let mut rows = vec![0.0f32; m * k];
        for i in 0..m {
            for t in 0..taps {
                let o = offsets[i * taps + t];
                if o != PAD {
                    rows[i * k + t * ch..][..ch].copy_from_slice(&input[o as usize..][..ch]);
                }
            }
        }
        let (mut c1, mut c2) = (vec![0.0f32; m * n], vec![0.0f32; m * n]);
        g.matmul(
            MatMut::dense(&mut c1, m, n),
            Im2col::new(&input, &offsets, m, taps, ch, m, 0).into(),
            Mat::dense(&b, taps * ch, n),
            false,
        );
        gemm_ref(
            MatMut::dense(&mut c2, m, n),
            Mat::dense(&rows, m, k),
            Mat::dense(&b, k, n),
            false,
        );
        for (x, y) in c1.iter().zip(&c2) {
            assert!(close(*x, *y, k), "{} indirect: {x} vs {y}", kind.name());
        }
    }
}

/// An empty inner dimension (`k = 0`) with an empty `A`: `C = 0`, or `C` unchanged when accumulating, and no
/// kernel forms a row pointer into `A` (Miri checks the pointer arithmetic). 17 rows take the packed path on AVX2.
#[test]
fn an_empty_inner_dimension_gives_zeros_without_reading_a() {
    for kind in GemmKind::all_supported() {
        let mut g = CpuGemm::new(kind, 64);
        for accumulate in [false, true] {
            let (m, n, ldc) = (17, 20, 21);
            let mut c = vec![0.5f32; m * ldc];
            g.matmul(
                MatMut::new(&mut c, m, n, ldc),
                Mat::new(&[], m, 0, 5).into(),
                Mat::new(&[], 0, n, n),
                accumulate,
            );
            for i in 0..m {
                for j in 0..ldc {
                    let want = if j < n && !accumulate { 0.0 } else { 0.5 };
                    assert_eq!(
                        c[i * ldc + j],
                        want,
                        "{} acc {accumulate} at ({i}, {j})",
                        kind.name()
                    );
                }
            }
        }
    }
}

#[test]
fn cached_weight_panels_match_packing_per_product_on_small_odd_shapes() {
    // The engine's path: B is one of its weights, packed once into the kernel's weight cache and read from there
    // (a cache hit on the second round); the bits must be those of packing B per product.
    let mut r = Lcg(11);
    let weights: Vec<f32> = (0..4096).map(|_| r.next()).collect();
    for kind in GemmKind::all_supported() {
        let mut plain = CpuGemm::new(kind, 64);
        let mut cached = CpuGemm::new(kind, 64);
        cached.cache_weights(&[&weights]);
        let mut at = 1;
        for &(m, n, k) in &[(1, 1, 1), (7, 17, 5), (9, 33, 7), (17, 16, 3)] {
            let ldb = n + 2;
            let b = Mat::new(&weights[at..], k, n, ldb);
            at += k * ldb + 3;
            let a: Vec<f32> = (0..m * k).map(|_| r.next()).collect();
            for round in 0..2 {
                let mut want: Vec<f32> = (0..m * n).map(|_| r.next()).collect();
                let mut got = want.clone();
                plain.matmul(
                    MatMut::dense(&mut want, m, n),
                    Mat::dense(&a, m, k).into(),
                    b,
                    true,
                );
                cached.matmul(
                    MatMut::dense(&mut got, m, n),
                    Mat::dense(&a, m, k).into(),
                    b,
                    true,
                );
                assert!(
                    want.iter()
                        .zip(&got)
                        .all(|(x, y)| x.to_bits() == y.to_bits()),
                    "{}: m {m} n {n} k {k} round {round}",
                    kind.name()
                );
            }
        }
    }
}
