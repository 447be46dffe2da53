use std::arch::x86_64::*;
use std::time::Instant;
#[target_feature(enable = "avx512f")]
unsafe fn run(iters: usize) -> f32 {
    let mut acc = [_mm512_set1_ps(0.0); 24];
    let a = _mm512_set1_ps(0.999999);
    let b = _mm512_set1_ps(1e-7);
    for _ in 0..iters {
        for r in 0..24 { acc[r] = _mm512_fmadd_ps(acc[r], a, b); }
    }
    let mut s = _mm512_setzero_ps();
    for r in 0..24 { s = _mm512_add_ps(s, acc[r]); }
    _mm512_reduce_add_ps(s)
}
fn main() {
    let iters = 50_000_000;
    for _ in 0..3 {
        let t = Instant::now();
        let v = unsafe { run(iters) };
        let s = t.elapsed().as_secs_f64();
        let flops = iters as f64 * 24.0 * 16.0 * 2.0;
        println!("{:.1} GFLOP/s (checksum {v})", flops / s / 1e9);
    }
}
