//! Every matrix-product kernel of this CPU against faer's `matmul` (a customer-chosen crate, written apart from
//! ours): an independent oracle on the model's own shapes (paper config, with fewer rows), odd sizes and strided
//! operands, in both modes, and for the im2col operand against faer on the materialised im2col matrix.

use trajgraph::cpu::{model_shapes, CpuGemm, GemmKind};
use trajgraph_core::config::ModelConfig;
use trajgraph_core::kernels::gemm::{suite, Gemm, Im2col, Mat, MatMut, PAD};

/// Both sum `k` products of magnitude at most 1 in some order (FMA or not): a few ulps of `sqrt(k)` per element.
fn close(ours: f32, theirs: f32, k: usize) -> bool {
    (ours - theirs).abs() <= 1e-5 * (1.0 + theirs.abs()) * (1.0 + k as f32).sqrt()
}

/// `c (m x n, stride ldc) = a . b` (or `c += a . b`) by faer, sequential, from row-major operands.
#[allow(clippy::too_many_arguments)]
fn faer_product(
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
    let fa = faer::MatRef::from_row_major_slice_with_stride(a, m, k, lda);
    let fb = faer::MatRef::from_row_major_slice_with_stride(b, k, n, ldb);
    // faer 0.24's MatMut::from_row_major_slice_with_stride_mut builds a column-major view (row stride 1, column
    // stride ldc; the MatRef version transposes correctly): the transpose of a column-major n x m view instead.
    let fc = faer::MatMut::from_column_major_slice_with_stride_mut(c, n, m, ldc).transpose_mut();
    let accum = if accumulate {
        faer::Accum::Add
    } else {
        faer::Accum::Replace
    };
    faer::linalg::matmul::matmul(fc, accum, fa, fb, 1.0f32, faer::Par::Seq);
}

#[test]
fn every_kernel_agrees_with_faer_on_the_model_shapes() {
    let cfg = ModelConfig::paper();
    let mut next = suite::uniform(0x00fa_e0fa);
    let mut shapes: Vec<(usize, usize, usize)> = model_shapes(&cfg, 97)
        .into_iter()
        .map(|(m, k, n, _)| (m.min(300), k, n))
        .collect();
    shapes.extend([
        (1, 1, 1),
        (5, 3, 7),
        (13, 129, 33),
        (23, 256, 128),
        (7, 2048, 128),
    ]);
    for kind in GemmKind::all_supported() {
        let mut g = CpuGemm::new(kind, 2048);
        for &(m, k, n) in &shapes {
            // Strided operands: every leading dimension a few floats longer than the row.
            let (lda, ldb, ldc) = (k + 3, n + 5, n + 2);
            let a: Vec<f32> = (0..m * lda).map(|_| next()).collect();
            let b: Vec<f32> = (0..k * ldb).map(|_| next()).collect();
            for accumulate in [false, true] {
                let c0: Vec<f32> = (0..m * ldc).map(|_| next()).collect();
                let (mut ours, mut theirs) = (c0.clone(), c0.clone());
                g.matmul(
                    MatMut::new(&mut ours, m, n, ldc),
                    Mat::new(&a, m, k, lda).into(),
                    Mat::new(&b, k, n, ldb),
                    accumulate,
                );
                faer_product(m, n, k, &a, lda, &b, ldb, &mut theirs, ldc, accumulate);
                for i in 0..m {
                    for j in 0..ldc {
                        let (x, y) = (ours[i * ldc + j], theirs[i * ldc + j]);
                        if j >= n {
                            assert_eq!(
                                x.to_bits(),
                                c0[i * ldc + j].to_bits(),
                                "{} wrote past the row",
                                kind.name()
                            );
                        } else {
                            assert!(
                                close(x, y, k),
                                "{} m {m} k {k} n {n} acc {accumulate} at ({i}, {j}): {x} vs faer {y}",
                                kind.name()
                            );
                        }
                    }
                }
            }
        }
    }
}

#[test]
fn every_kernels_im2col_product_agrees_with_faer_on_the_materialised_matrix() {
    let cfg = ModelConfig::paper();
    let mut next = suite::uniform(0x1c01_fae0);
    // The paper encoder's second layer on one 32 x 32 x 32 input image, as the engine runs it: 4 x 4 taps of
    // 32 channels, stride 2, padding 1, a 16 x 16 output; offsets into the channels-last image.
    let l = cfg.map_encoder.layers()[1];
    let (px, ch, kk, out_px) = (
        l.in_px as usize,
        l.in_ch as usize,
        l.kernel as usize,
        l.out_px as usize,
    );
    let (stride, pad) = (l.stride as usize, l.padding as usize);
    let (rows, taps, n) = (out_px * out_px, kk * kk, l.out_ch as usize);
    let input: Vec<f32> = (0..px * px * ch).map(|_| next()).collect();
    let mut offsets = vec![PAD; rows * taps];
    for oy in 0..out_px {
        for ox in 0..out_px {
            for ky in 0..kk {
                for kx in 0..kk {
                    let (y, x) = (
                        (oy * stride + ky) as isize - pad as isize,
                        (ox * stride + kx) as isize - pad as isize,
                    );
                    if (0..px as isize).contains(&y) && (0..px as isize).contains(&x) {
                        offsets[(oy * out_px + ox) * taps + ky * kk + kx] =
                            ((y as usize * px + x as usize) * ch) as u32;
                    }
                }
            }
        }
    }
    let k = taps * ch;
    let mut cols = vec![0.0f32; rows * k];
    for r in 0..rows {
        for t in 0..taps {
            let o = offsets[r * taps + t];
            if o != PAD {
                cols[r * k + t * ch..r * k + (t + 1) * ch]
                    .copy_from_slice(&input[o as usize..o as usize + ch]);
            }
        }
    }
    let b: Vec<f32> = (0..k * n).map(|_| next()).collect();
    let mut theirs = vec![0.0f32; rows * n];
    faer_product(rows, n, k, &cols, k, &b, n, &mut theirs, n, false);
    for kind in GemmKind::all_supported() {
        let mut g = CpuGemm::new(kind, k);
        let mut ours = vec![0.0f32; rows * n];
        g.matmul(
            MatMut::dense(&mut ours, rows, n),
            Im2col::new(&input, &offsets, rows, taps, ch, rows, 0).into(),
            Mat::dense(&b, k, n),
            false,
        );
        for (q, (&x, &y)) in ours.iter().zip(&theirs).enumerate() {
            assert!(
                close(x, y, k),
                "{} im2col ({}, {}): {x} vs faer {y}",
                kind.name(),
                q / n,
                q % n
            );
        }
    }
}
