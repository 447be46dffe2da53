//! Kernels on the model's real shapes, the reference implementation beside the optimised ones.

use std::time::Duration;
use trajgraph_core::kernels::gemm::{Mat, MatMut};

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use trajgraph::cpu::{CpuGemm, GemmKind};
use trajgraph_core::kernels::conv::{
    bit_conv_tables, bit_conv_tables_len, conv2d, im2col_len, tap_offsets, tap_offsets_len,
    unpack_patch, ConvGeom,
};
use trajgraph_core::kernels::gatv2::{gatv2_aggregate, GatOperands};
use trajgraph_core::kernels::gemm::Gemm;
use trajgraph_core::kernels::layernorm::layer_norm;

fn data(n: usize, seed: u32) -> Vec<f32> {
    (0..n)
        .map(|i| {
            ((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 9) as f32
                / (1 << 23) as f32
                - 0.5
        })
        .collect()
}

fn bench_gemm(c: &mut Criterion) {
    let mut group = c.benchmark_group("gemm");
    group.measurement_time(Duration::from_secs(4));
    // Node projection and eGCN product of the typical scene (1,500 map nodes, H = 128), map-encoder layers 3 to
    // 5, the decoder head of a small scene, with faer's matmul (sequential, the same row-major operands) beside
    // ours, and ours as the engine runs its weights ("cached": B's panels packed once, CpuGemm::cache_weights).
    for &(m, k, n) in &[
        (1500usize, 128usize, 128usize),
        (1500, 256, 128),
        (256, 1024, 128),
        (64, 2048, 128),
        (16, 2048, 128),
        (23, 256, 128),
    ] {
        let (a, b) = (data(m * k, 1), data(k * n, 2));
        let mut out = vec![0.0f32; m * n];
        group.throughput(Throughput::Elements((2 * m * k * n) as u64));
        for kind in GemmKind::all_supported() {
            let mut g = CpuGemm::new(kind, k);
            group.bench_with_input(
                BenchmarkId::new(kind.name(), format!("{m}x{k}x{n}")),
                &(),
                |bch, _| {
                    bch.iter(|| {
                        g.matmul(
                            MatMut::dense(&mut out, m, n),
                            Mat::dense(&a, m, k).into(),
                            Mat::dense(&b, k, n),
                            false,
                        )
                    })
                },
            );
        }
        let mut g = CpuGemm::new(GemmKind::detect(), k);
        g.cache_weights(&[&b]);
        group.bench_with_input(
            BenchmarkId::new(
                format!("{}+cached", GemmKind::detect().name()),
                format!("{m}x{k}x{n}"),
            ),
            &(),
            |bch, _| {
                bch.iter(|| {
                    g.matmul(
                        MatMut::dense(&mut out, m, n),
                        Mat::dense(&a, m, k).into(),
                        Mat::dense(&b, k, n),
                        false,
                    )
                })
            },
        );
        let (fa, fb) = (
            faer::MatRef::from_row_major_slice(&a, m, k),
            faer::MatRef::from_row_major_slice(&b, k, n),
        );
        group.bench_with_input(
            BenchmarkId::new("faer", format!("{m}x{k}x{n}")),
            &(),
            |bch, _| {
                bch.iter(|| {
                    faer::linalg::matmul::matmul(
                        faer::MatMut::from_row_major_slice_mut(&mut out, m, n),
                        faer::Accum::Replace,
                        fa,
                        fb,
                        1.0f32,
                        faer::Par::Seq,
                    )
                })
            },
        );
    }
    group.finish();
}

fn bench_conv(c: &mut Criterion) {
    // Map-encoder layer 2 of the paper config on one patch: indirect (no im2col) vs the reference.
    let geom = ConvGeom {
        in_px: 64,
        in_ch: 32,
        out_px: 32,
        out_ch: 64,
        k: 4,
        stride: 2,
        pad: 1,
    };
    let input = data(64 * 64 * 32, 3);
    let w = data(16 * 32 * 64, 4);
    let mut offs = vec![0u32; tap_offsets_len(32, 4)];
    tap_offsets(&mut offs, &geom);
    let mut out = vec![0.0f32; 32 * 32 * 64];
    let bias = data(64, 5);
    let mut cols = vec![0.0f32; im2col_len(32, 4, 32)];
    let mut group = c.benchmark_group("conv_layer2");
    group.measurement_time(Duration::from_secs(4));
    for kind in GemmKind::all_supported() {
        if kind == GemmKind::Reference {
            continue;
        }
        // conv2d picks the kernel's strategy: im2col + product (portable) or the indirect product (SIMD).
        let mut g = CpuGemm::new(kind, 2048);
        group.bench_function(kind.name(), |b| {
            b.iter(|| {
                conv2d(
                    &mut g, &mut out, &input, &geom, &w, &bias, 0.2, &mut cols, &offs,
                )
            })
        });
    }
    group.finish();
}

fn bench_first_layer(c: &mut Criterion) {
    // Map-encoder layer 1 of the paper config on one 128 px, 10-channel patch: the engine's two paths, the
    // dense one (unpack, then the indirect product with the weights' panels cached) and bit_conv, which
    // the engine takes for patches with at most a tenth of their bits set (`takes_bit_conv`), at several densities.
    let geom = ConvGeom {
        in_px: 128,
        in_ch: 10,
        out_px: 64,
        out_ch: 32,
        k: 4,
        stride: 2,
        pad: 1,
    };
    let w = data(16 * 10 * 32, 4);
    let bias = data(32, 5);
    let mut offs = vec![0u32; tap_offsets_len(64, 4)];
    tap_offsets(&mut offs, &geom);
    let mut tables = vec![0.0f32; bit_conv_tables_len(&geom)];
    bit_conv_tables(&mut tables, &geom, &w, &bias);
    let mut out = vec![0.0f32; 64 * 64 * 32];
    let mut img = vec![0.0f32; 128 * 128 * 10];
    let mut cols = vec![0.0f32; im2col_len(64, 4, 10)];
    let mut g = CpuGemm::new(GemmKind::detect(), 2048);
    g.cache_weights(&[&w]);
    let mut group = c.benchmark_group("first_layer");
    group.measurement_time(Duration::from_secs(4));
    for percent in [7u32, 25, 50] {
        let bits: Vec<u8> = (0..10 * 128 * 16u32)
            .map(|i| {
                (0..8u32).fold(0u8, |byte, j| {
                    let h = (i * 8 + j).wrapping_mul(2_654_435_761) >> 16;
                    byte | (u8::from(h % 100 < percent) << j)
                })
            })
            .collect();
        group.bench_function(BenchmarkId::new("bit_conv", format!("{percent}%")), |b| {
            b.iter(|| g.bit_conv(&mut out, &bits, &geom, &tables))
        });
        if percent == 7 {
            group.bench_function("unpack+dense", |b| {
                b.iter(|| {
                    unpack_patch(&mut img, &bits, 10, 128);
                    conv2d(
                        &mut g, &mut out, &img, &geom, &w, &bias, 0.2, &mut cols, &offs,
                    )
                })
            });
        }
    }
    group.finish();
}

fn bench_gat_and_norm(c: &mut Criterion) {
    // gives-traffic-info of the typical scene: ~3,000 edges into 137 agent nodes, H = 128, 4 heads.
    let (h, heads, nd, ns, e) = (128usize, 4usize, 137usize, 1500usize, 3000usize);
    let xl = data(ns * h, 5);
    let xr = data(nd * h, 6);
    let ee = data(e * h, 7);
    let att = data(h, 8);
    let rowptr: Vec<u32> = (0..=nd).map(|i| (i * e / nd) as u32).collect();
    let col: Vec<u32> = (0..e).map(|i| ((i * 7919) % ns) as u32).collect();
    let active: Vec<u32> = (0..nd as u32).collect();
    let mut out = vec![0.0f32; nd * h];
    let mut scratch = vec![0.0f32; e * heads];
    c.bench_function("gatv2_aggregate/traffic_info_typical", |b| {
        b.iter(|| {
            gatv2_aggregate(
                &mut out,
                0,
                &GatOperands {
                    xl: &xl,
                    xr: &xr,
                    ee: &ee,
                    rowptr: &rowptr,
                    col: &col,
                    active: &active,
                    att: &att,
                    heads,
                    slope: 0.2,
                },
                &mut scratch,
            )
        })
    });
    let mut x = data(1500 * h, 9);
    let (g, bb) = (data(h, 10), data(h, 11));
    c.bench_function("layer_norm/1500x128", |b| {
        b.iter(|| layer_norm(&mut x, 1500, h, &g, &bb, 1e-5))
    });
}

criterion_group!(
    benches,
    bench_gemm,
    bench_conv,
    bench_first_layer,
    bench_gat_and_norm
);
criterion_main!(benches);
