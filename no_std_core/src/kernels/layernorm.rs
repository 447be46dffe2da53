//! LayerNorm over rows, and the hetero layer's residual update.
//!
//! `y = (x - mean) / sqrt(var + eps) * gamma + beta`, mean and biased variance over the row (PyTorch's
//! `nn.LayerNorm`). Two passes in f32: mean, then the sum of squared deviations, each summed in a fixed
//! 8-lane order. Scratch: none.
//!
//! [`residual_relu_norm`] is `h = LayerNorm(h + ReLU(delta))`, the update after every heterogeneous layer
//! (docs/model.md 4.5, D3).

use super::act::sqrt;

/// Sum with 8 interleaved partial sums combined in a fixed tree: a fixed order (so results are reproducible)
/// that the compiler can vectorise, unlike a sequential sum.
#[inline]
fn sum8(x: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; 8];
    let mut chunks = x.chunks_exact(8);
    for c in &mut chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f(v);
        }
    }
    for (a, &v) in acc.iter_mut().zip(chunks.remainder()) {
        *a += f(v);
    }
    ((acc[0] + acc[4]) + (acc[2] + acc[6])) + ((acc[1] + acc[5]) + (acc[3] + acc[7]))
}

/// Normalises one row in place.
#[inline]
fn norm_row(x: &mut [f32], gamma: &[f32], beta: &[f32], eps: f32) {
    let n = x.len();
    if n == 0 {
        return;
    }
    let mean = sum8(x, |v| v) / n as f32;
    let var = sum8(x, |v| (v - mean) * (v - mean)) / n as f32;
    let inv = 1.0 / sqrt(var + eps);
    for ((v, &g), &b) in x.iter_mut().zip(gamma).zip(beta) {
        *v = (*v - mean) * inv * g + b;
    }
}

/// LayerNorm of every row of `x` (`rows x w`, contiguous), in place.
///
/// # Panics
/// If `gamma`/`beta` are not `w` long or `x` is not `rows * w` long.
#[track_caller]
pub fn layer_norm(x: &mut [f32], rows: usize, w: usize, gamma: &[f32], beta: &[f32], eps: f32) {
    assert!(
        gamma.len() == w && beta.len() == w,
        "layer_norm: affine parameters of {} and {}, width {w}",
        gamma.len(),
        beta.len()
    );
    assert!(
        x.len() == rows * w,
        "layer_norm: {} elements for {rows} x {w}",
        x.len()
    );
    if w == 0 {
        return;
    }
    for row in x.chunks_exact_mut(w) {
        norm_row(row, gamma, beta, eps);
    }
}

/// `h = LayerNorm(h + ReLU(delta))` row by row.
///
/// # Panics
/// If the slices disagree with `rows x w`.
#[track_caller]
pub fn residual_relu_norm(
    h: &mut [f32],
    delta: &[f32],
    rows: usize,
    w: usize,
    gamma: &[f32],
    beta: &[f32],
    eps: f32,
) {
    assert!(
        h.len() == rows * w && delta.len() == rows * w,
        "residual_relu_norm: shapes"
    );
    for (hv, &d) in h.iter_mut().zip(delta) {
        *hv += if d < 0.0 { 0.0 } else { d };
    }
    layer_norm(h, rows, w, gamma, beta, eps);
}

/// Reference in f64.
pub fn layer_norm_ref(x: &mut [f32], rows: usize, w: usize, gamma: &[f32], beta: &[f32], eps: f32) {
    for r in 0..rows {
        let row = &mut x[r * w..(r + 1) * w];
        let mean = row.iter().map(|&v| f64::from(v)).sum::<f64>() / w as f64;
        let var = row
            .iter()
            .map(|&v| (f64::from(v) - mean) * (f64::from(v) - mean))
            .sum::<f64>()
            / w as f64;
        let inv = 1.0 / libm::sqrt(var + f64::from(eps));
        for (i, v) in row.iter_mut().enumerate() {
            *v = ((f64::from(*v) - mean) * inv * f64::from(gamma[i]) + f64::from(beta[i])) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::testutil::{assert_close, Rng, Tol, ODD_SIZES};

    #[test]
    fn matches_f64_reference() {
        let mut rng = Rng::new(3);
        for &rows in &ODD_SIZES {
            for &w in &[1usize, 7, 16, 128] {
                let mut x: std::vec::Vec<f32> =
                    rng.vec(rows * w).iter().map(|v| v * 10.0 + 3.0).collect();
                let g = rng.vec(w);
                let b = rng.vec(w);
                let mut y = x.clone();
                layer_norm(&mut x, rows, w, &g, &b, 1e-5);
                layer_norm_ref(&mut y, rows, w, &g, &b, 1e-5);
                assert_close(
                    &x,
                    &y,
                    Tol::Close {
                        abs: 2e-5,
                        rel: 2e-5,
                    },
                    "layer_norm",
                );
            }
        }
    }

    #[test]
    fn constant_row_gives_beta() {
        let mut x = [5.0f32; 8];
        let g = [2.0f32; 8];
        let b = [0.5f32; 8];
        layer_norm(&mut x, 1, 8, &g, &b, 1e-5);
        assert!(x.iter().all(|&v| v == 0.5));
    }
}
