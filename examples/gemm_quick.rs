use std::time::Instant;
use trajgraph::cpu::{CpuGemm, GemmKind};
use trajgraph_core::kernels::gemm::Gemm;
fn main() {
    let kinds: Vec<GemmKind> = std::env::args().skip(1).filter_map(|a| GemmKind::parse(&a)).collect();
    let kinds = if kinds.is_empty() { vec![GemmKind::Avx512] } else { kinds };
    for &(m, k, n) in &[(1500usize, 128usize, 128usize), (4096, 160, 32), (1024, 512, 64), (256, 1024, 128), (64, 2048, 128), (160,128,128), (3000, 128, 128)] {
        let a: Vec<f32> = (0..m * k).map(|i| (i % 13) as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i % 7) as f32 * 0.1).collect();
        let mut c = vec![0.0f32; m * n];
        for &kind in &kinds {
            let mut g = CpuGemm::new(kind, 4096);
            let reps = (4e9 / (2.0 * (m * k * n) as f64)).max(3.0) as usize;
            g.gemm(m, n, k, &a, k, &b, n, &mut c, n, false);
            let mut best = f64::MAX;
            for _ in 0..5 {
                let t = Instant::now();
                for _ in 0..reps / 5 + 1 { g.gemm(m, n, k, &a, k, &b, n, &mut c, n, false); }
                best = best.min(t.elapsed().as_secs_f64() / (reps / 5 + 1) as f64);
            }
            println!("{m:>5}x{k:>4}x{n:>3} {:>8}: {:7.1} GFLOP/s", kind.name(), 2.0 * (m * k * n) as f64 / best / 1e9);
        }
    }
}
