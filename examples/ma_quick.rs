use std::time::Instant;
use trajgraph::cpu::{CpuGemm, GemmKind};
use trajgraph_core::config::ModelConfig;
use trajgraph_core::kernels::conv::{im2col, im2col_len, unpack_patch};
use trajgraph_core::kernels::gemm::Gemm;
fn main() {
    let cfg = ModelConfig::paper();
    let me = &cfg.map_encoder;
    let bits: Vec<u8> = (0..10 * 128 * 16).map(|i| (i * 37 % 251) as u8).collect();
    let mut patch = vec![0f32; 128 * 128 * 10];
    let mut g = CpuGemm::new(GemmKind::Avx512, 4096);
    let reps = 50;
    let t = Instant::now();
    for _ in 0..reps { unpack_patch(&mut patch, &bits, 10, 128); }
    println!("unpack {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / reps as f64);
    let mut input = patch.clone();
    for l in me.layers() {
        let (ip, ic, op, oc, k, s, p) = (l.in_px as usize, l.in_ch as usize, l.out_px as usize, l.out_ch as usize, l.kernel as usize, l.stride as usize, l.padding as usize);
        let mut cols = vec![0f32; im2col_len(op, k, ic)];
        let t = Instant::now();
        for _ in 0..reps { im2col(&mut cols, &input, ip, ic, k, s, p, op); }
        let t_i = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
        let w = vec![0.01f32; k * k * ic * oc];
        let mut out = vec![0f32; op * op * oc];
        let t = Instant::now();
        for _ in 0..reps { g.gemm(op * op, oc, k * k * ic, &cols, k * k * ic, &w, oc, &mut out, oc, false); }
        let t_g = t.elapsed().as_secs_f64() * 1e3 / reps as f64;
        let fl = 2.0 * (op * op * oc * k * k * ic) as f64;
        println!("layer {ip}->{op} {ic}->{oc}: im2col {t_i:.3} ms, gemm {t_g:.3} ms ({:.0} GFLOP/s)", fl / t_g / 1e6);
        input = out;
    }
}
