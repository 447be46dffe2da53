//! The two-thread split (src/cpu/split.rs) on the smallest operands it still splits: one dense product, one
//! indirect (convolution) product and one GATv2 aggregation, each against the one-thread bits. Small enough for
//! Miri (tools/miri.sh), which checks the raw-pointer lending between the threads for data races and aliasing
//! violations (where the split thresholds are lowered, src/cpu/split.rs); the full-size tests are the library's
//! `cpu::split::tests` and tests/predictor.rs.

use trajgraph::cpu::split::{RowSplit, SplitGemm, GAT_SPLIT_MIN, SPLIT_MIN_MACS};
use trajgraph::cpu::{CpuGemm, GemmKind};
use trajgraph_core::kernels::gatv2::GatOperands;
use trajgraph_core::kernels::gemm::Gemm;
use trajgraph_core::kernels::gemm::{Im2col, Mat, MatMut};

fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        })
        .collect()
}

fn same(x: &[f32], y: &[f32]) -> bool {
    x.len() == y.len() && x.iter().zip(y).all(|(a, b)| a.to_bits() == b.to_bits())
}

#[test]
fn the_smallest_split_jobs_give_one_threads_bits() {
    let kind = GemmKind::detect();
    let (h, heads) = (32usize, 2usize);
    let max_deg = 8usize;
    let split = RowSplit::start(kind, 2048, max_deg * heads).expect("helper thread");
    let mut one = CpuGemm::new(kind, 2048);
    let mut inner = CpuGemm::new(kind, 2048);

    // Dense: 48 rows (two row quanta) x 16 columns over k so that m n k just reaches SPLIT_MIN_MACS.
    let (m, n) = (48usize, 16usize);
    let k = SPLIT_MIN_MACS.div_ceil(m * n);
    let (a, b) = (values(m * k, 1), values(k * n, 2));
    for accumulate in [false, true] {
        let c0 = values(m * n, 3);
        let (mut c1, mut c2) = (c0.clone(), c0.clone());
        one.matmul(
            MatMut::dense(&mut c1, m, n),
            Mat::dense(&a, m, k).into(),
            Mat::dense(&b, k, n),
            accumulate,
        );
        let before = split.stats().jobs;
        SplitGemm {
            gemm: &mut inner,
            split: Some(&split),
        }
        .matmul(
            MatMut::dense(&mut c2, m, n),
            Mat::dense(&a, m, k).into(),
            Mat::dense(&b, k, n),
            accumulate,
        );
        assert_eq!(
            split.stats().jobs,
            before + 1,
            "the dense product was split"
        );
        assert!(same(&c1, &c2), "dense, accumulate {accumulate}");
    }

    // Indirect: 2 images of 4 rows, 8 taps of 64 channels, some taps padding, columns enough to reach the
    // threshold.
    let (img_rows, taps, ch) = (4usize, 8usize, 64usize);
    let img = 2 * ch + 64;
    let offsets: Vec<u32> = (0..img_rows * taps)
        .map(|q| {
            if q % 5 == 3 {
                trajgraph_core::kernels::gemm::PAD
            } else {
                ((q * 13) % (img - ch)) as u32
            }
        })
        .collect();
    let m = 2 * img_rows;
    let n = SPLIT_MIN_MACS.div_ceil(m * taps * ch);
    let input = values(2 * img, 4);
    let b = values(taps * ch * n, 5);
    let (mut c1, mut c2) = (vec![0.0f32; m * n], vec![1.0f32; m * n]);
    one.matmul(
        MatMut::dense(&mut c1, m, n),
        Im2col::new(&input, &offsets, m, taps, ch, img_rows, img).into(),
        Mat::dense(&b, taps * ch, n),
        false,
    );
    let before = split.stats().jobs;
    SplitGemm {
        gemm: &mut inner,
        split: Some(&split),
    }
    .matmul(
        MatMut::dense(&mut c2, m, n),
        Im2col::new(&input, &offsets, m, taps, ch, img_rows, img).into(),
        Mat::dense(&b, taps * ch, n),
        false,
    );
    assert_eq!(
        split.stats().jobs,
        before + 1,
        "the indirect product was split"
    );
    assert!(same(&c1, &c2), "indirect");

    // GATv2: edges x H just reaching GAT_SPLIT_MIN, degrees 1..=8, some destinations without edges.
    let ne_min = GAT_SPLIT_MIN.div_ceil(h);
    let mut rowptr = vec![0u32];
    let mut i = 0usize;
    while (rowptr[i] as usize) < ne_min {
        let deg = if i % 4 == 3 { 0 } else { 1 + i % max_deg };
        rowptr.push(rowptr[i] + deg as u32);
        i += 1;
    }
    let n_dst = i;
    let ne = rowptr[n_dst] as usize;
    let n_src = 40usize;
    let col: Vec<u32> = (0..ne).map(|e| ((e * 31) % n_src) as u32).collect();
    let active: Vec<u32> = (0..n_dst as u32)
        .filter(|&d| rowptr[d as usize + 1] > rowptr[d as usize])
        .collect();
    let (xl, xr, ee, att) = (
        values(n_src * h, 6),
        values(active.len() * h, 7),
        values(ne * h, 8),
        values(h, 9),
    );
    let ops = GatOperands {
        xl: &xl,
        xr: &xr,
        ee: &ee,
        rowptr: &rowptr,
        col: &col,
        active: &active,
        att: &att,
        heads,
        slope: 0.2,
    };
    let out0 = values(n_dst * h, 10);
    let (mut o1, mut o2) = (out0.clone(), out0);
    let mut scratch = vec![0.0f32; max_deg * heads];
    one.gat_aggregate(&mut o1, &ops, &mut scratch);
    SplitGemm {
        gemm: &mut inner,
        split: Some(&split),
    }
    .gat_aggregate(&mut o2, &ops, &mut scratch);
    assert_eq!(split.stats().aggregations, 1, "the aggregation was split");
    assert!(same(&o1, &o2), "gatv2");
}
