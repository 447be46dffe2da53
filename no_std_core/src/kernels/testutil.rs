//! Shared helpers for kernel tests: a deterministic generator and named tolerances.

use std::vec::Vec;

/// How close two results must be.
#[derive(Clone, Copy, Debug)]
pub enum Tol {
    /// Bit-identical.
    Exact,
    /// |a - b| <= abs + rel * |b|.
    Close { abs: f32, rel: f32 },
}

/// Sizes every kernel is tested over.
/// Under Miri (hundreds of times slower) the sizes stay below one 129-row block: every tail is still reached.
pub const ODD_SIZES: [usize; 5] = if cfg!(miri) {
    [0, 1, 2, 7, 17]
} else {
    [0, 1, 7, 17, 129]
};

/// xorshift64* generator; fixed seeds make every test reproducible.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in [-1, 1).
    pub fn f32(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 23) as f32) - 1.0
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }

    pub fn vec(&mut self, n: usize) -> Vec<f32> {
        (0..n).map(|_| self.f32()).collect()
    }
}

#[track_caller]
pub fn assert_close(got: &[f32], want: &[f32], tol: Tol, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (&g, &w)) in got.iter().zip(want).enumerate() {
        let ok = match tol {
            Tol::Exact => g.to_bits() == w.to_bits(),
            Tol::Close { abs, rel } => (g - w).abs() <= abs + rel * w.abs(),
        };
        assert!(ok, "{what}[{i}]: got {g}, want {w} ({tol:?})");
    }
}

/// Graph edge cases as (src, dst) lists: no edges; every source into destination 0 (one node takes all edges,
/// the others are isolated); five duplicate edges into the last destination; a random multigraph.
pub fn edge_cases(rng: &mut Rng, n_src: usize, n_dst: usize) -> Vec<(Vec<u32>, Vec<u32>)> {
    let mut gs = std::vec![(Vec::new(), Vec::new())];
    if n_src == 0 || n_dst == 0 {
        return gs;
    }
    gs.push(((0..n_src as u32).collect(), std::vec![0; n_src]));
    gs.push((std::vec![0; 5], std::vec![(n_dst - 1) as u32; 5]));
    let e = 3 * n_dst;
    let src = (0..e).map(|_| rng.below(n_src) as u32).collect();
    let dst = (0..e).map(|_| rng.below(n_dst) as u32).collect();
    gs.push((src, dst));
    gs
}
